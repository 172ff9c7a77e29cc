//! `Policy::predict`: one stereo pair in, one un-normalised action chunk out. This is what the
//! runtime calls; nothing it returns is allowed to be NaN.

use std::path::Path;
use std::time::Instant;

use candle_core::{Device, Tensor};
use image::RgbImage;
use serde::Serialize;

use crate::NUM_EXPERTS;
use crate::act::ActModel;
use crate::checkpoint::{self, ActionStats};
use crate::config::ModelConfig;
use crate::error::{ModelError, Result};
use crate::layers::Mode;

/// One prediction: a chunk of k steps.
#[derive(Debug, Clone, Serialize)]
pub struct Prediction {
    /// Tip deltas in the camera frame, metres (un-normalised), k x 3.
    pub actions: Vec<[f32; 3]>,
    /// Probability that the gripper should be closed, per step.
    pub gripper: Vec<f32>,
    /// Gate probabilities per step (k x 5, phase id order); None for the ACT baseline.
    pub phases: Option<Vec<[f32; NUM_EXPERTS]>>,
    /// Wall time of the prediction, milliseconds.
    pub latency_ms: f64,
    /// "moe_act" or "act".
    pub model: String,
}

#[derive(Debug)]
pub struct Policy {
    model: ActModel,
    stats: ActionStats,
    device: Device,
}

/// u8 HWC RGB -> f32 (1, 3, H, W) in [0, 1], as LeRobot's `prepare_observation_for_inference`.
pub fn image_tensor(image: &RgbImage, device: &Device) -> Result<Tensor> {
    let (w, h) = (image.width() as usize, image.height() as usize);
    Ok(Tensor::from_vec(image_chw(image), (1, 3, h, w), device)?)
}

/// An RGB image as channel-major floats in [0, 1] (the layout of [`image_tensor`]).
pub fn image_chw(image: &RgbImage) -> Vec<f32> {
    let (w, h) = (image.width() as usize, image.height() as usize);
    let mut chw = vec![0f32; 3 * h * w];
    for (i, px) in image.as_raw().chunks_exact(3).enumerate() {
        for c in 0..3 {
            chw[c * h * w + i] = f32::from(px[c]) / 255.0;
        }
    }
    chw
}

/// Reads a PNG or JPEG as RGB, naming the file on failure.
pub fn read_image(path: &Path) -> Result<RgbImage> {
    let reader = image::ImageReader::open(path).map_err(|e| ModelError::io(path, e))?;
    let reader = reader
        .with_guessed_format()
        .map_err(|e| ModelError::io(path, e))?;
    let decoded = reader.decode().map_err(|e| ModelError::Image {
        path: path.to_owned(),
        reason: e.to_string(),
    })?;
    Ok(decoded.to_rgb8())
}

fn finite(values: &[f32], what: &'static str) -> Result<()> {
    if values.iter().all(|v| v.is_finite()) {
        Ok(())
    } else {
        Err(ModelError::NonFinite(what))
    }
}

impl Policy {
    pub fn new(model: ActModel, stats: ActionStats) -> Result<Self> {
        stats
            .validate(model.config().action_dim)
            .map_err(ModelError::InvalidConfig)?;
        Ok(Self {
            model,
            stats,
            device: Device::Cpu,
        })
    }

    pub fn load(dir: &Path) -> Result<Self> {
        let loaded = checkpoint::load(dir, &Device::Cpu)?;
        Self::new(loaded.model, loaded.stats)
    }

    pub fn config(&self) -> &ModelConfig {
        self.model.config()
    }

    pub fn predict(&self, left: &RgbImage, right: &RgbImage) -> Result<Prediction> {
        let started = Instant::now();
        let config = self.model.config();
        for (eye, image) in [("left", left), ("right", right)] {
            if (image.height() as usize, image.width() as usize)
                != (config.image_height, config.image_width)
            {
                return Err(ModelError::InvalidInput(format!(
                    "{eye} image is {}x{} (WxH); the model was trained on {}x{}",
                    image.width(),
                    image.height(),
                    config.image_width,
                    config.image_height
                )));
            }
        }
        let l = self
            .model
            .normalize_images(&image_tensor(left, &self.device)?)?;
        let r = self
            .model
            .normalize_images(&image_tensor(right, &self.device)?)?;
        let out = self
            .model
            .forward(&l, &r, None, &mut Mode::inference())?
            .head;
        let raw: Vec<Vec<f32>> = out.actions.squeeze(0)?.to_vec2()?;
        let gripper: Vec<f32> = out.gripper_prob.squeeze(0)?.to_vec1()?;
        let phases = match &out.gate_probs {
            Some(p) => {
                let rows: Vec<Vec<f32>> = p.squeeze(0)?.to_vec2()?;
                for row in &rows {
                    finite(row, "the phase probabilities")?;
                }
                Some(
                    rows.into_iter()
                        .map(|r| std::array::from_fn(|h| r[h]))
                        .collect(),
                )
            }
            None => None,
        };
        let mut actions = Vec::with_capacity(raw.len());
        for step in &raw {
            let a = self.stats.unnormalize(step);
            finite(&a, "the action chunk")?;
            actions.push([a[0], a[1], a[2]]);
        }
        finite(&gripper, "the gripper probabilities")?;
        Ok(Prediction {
            actions,
            gripper,
            phases,
            latency_ms: started.elapsed().as_secs_f64() * 1e3,
            model: config.variant.name().to_owned(),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::{Preset, Variant};

    #[test]
    fn predicts_unnormalised_chunks_and_refuses_wrong_sizes() {
        let config = ModelConfig::preset(Preset::Tiny, Variant::MoeAct);
        let (model, _) = ActModel::init(&config, 2, &Device::Cpu).unwrap();
        let stats = ActionStats {
            mean: vec![1.0, 2.0, 3.0],
            std: vec![0.0, 0.0, 0.0],
        };
        let policy = Policy::new(model, stats).unwrap();
        let img = RgbImage::from_fn(
            config.image_width as u32,
            config.image_height as u32,
            |x, y| image::Rgb([(x * 3) as u8, (y * 5) as u8, 128]),
        );
        let p = policy.predict(&img, &img).unwrap();
        assert_eq!(p.actions.len(), config.chunk_size);
        // With zero std the un-normalised actions are exactly the means.
        assert!(p.actions.iter().all(|a| *a == [1.0, 2.0, 3.0]));
        let phases = p.phases.unwrap();
        assert!(
            phases
                .iter()
                .all(|row| (row.iter().sum::<f32>() - 1.0).abs() < 1e-5)
        );
        assert!(p.gripper.iter().all(|g| (0.0..=1.0).contains(g)));
        let small = RgbImage::new(10, 10);
        let err = policy.predict(&small, &img).unwrap_err().to_string();
        assert!(err.contains("left image is 10x10"), "{err}");
    }

    #[test]
    fn image_tensor_is_chw_in_unit_range() {
        let img = RgbImage::from_fn(2, 1, |x, _| {
            image::Rgb([255, 0, if x == 0 { 51 } else { 102 }])
        });
        let t: Vec<f32> = image_tensor(&img, &Device::Cpu)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        assert_eq!(t, vec![1.0, 1.0, 0.0, 0.0, 0.2, 0.4]);
    }
}
