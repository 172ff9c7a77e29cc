//! PhaseNet in the review page's Web Worker: weights in from bytes once, then the phase
//! probabilities of one stereo pair at a time from RGBA pixels (the worker decodes the JPEGs with
//! the browser's decoder). Errors come back as JavaScript errors the worker turns into messages.

#[cfg(target_arch = "wasm32")]
mod wasm {
    use image::RgbImage;
    use surgmoe_models::phasenet::PhaseNet;
    use wasm_bindgen::prelude::*;

    /// A loaded PhaseNet.
    #[wasm_bindgen]
    #[derive(Debug)]
    pub struct PhaseNetRunner {
        net: PhaseNet,
    }

    fn rgb(rgba: &[u8], width: u32, height: u32) -> Result<RgbImage, JsError> {
        let pixels = (width as usize) * (height as usize);
        if width == 0 || height == 0 || rgba.len() != pixels * 4 {
            return Err(JsError::new(&format!(
                "{} bytes are not {width}x{height} RGBA pixels",
                rgba.len()
            )));
        }
        let data = rgba
            .chunks_exact(4)
            .flat_map(|p| [p[0], p[1], p[2]])
            .collect();
        RgbImage::from_raw(width, height, data).ok_or_else(|| JsError::new("bad image"))
    }

    #[wasm_bindgen]
    impl PhaseNetRunner {
        /// `phasenet.json` and `phasenet.safetensors`, as fetched.
        #[wasm_bindgen(constructor)]
        pub fn new(config_json: &[u8], weights: &[u8]) -> Result<PhaseNetRunner, JsError> {
            let net = PhaseNet::from_bytes(config_json, weights)
                .map_err(|e| JsError::new(&e.to_string()))?;
            Ok(PhaseNetRunner { net })
        }

        /// The five phase probabilities of one stereo pair (both eyes `width`x`height` RGBA).
        pub fn predict_rgba(
            &self,
            left: &[u8],
            right: &[u8],
            width: u32,
            height: u32,
        ) -> Result<Vec<f32>, JsError> {
            let (left, right) = (rgb(left, width, height)?, rgb(right, width, height)?);
            let probabilities = self
                .net
                .predict(&left, &right)
                .map_err(|e| JsError::new(&e.to_string()))?;
            Ok(probabilities.to_vec())
        }
    }
}
