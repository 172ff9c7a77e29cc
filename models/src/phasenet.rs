//! PhaseNet: the small gating model of the review page — a compact phase classifier on a
//! low-resolution stereo pair (well under 1 M parameters), trained on the same phase labels as the
//! MoE gate. It runs natively and in the browser (wasm32) with the same code, so both give the same
//! probabilities.
//!
//! Each eye goes through a shared trunk of four 3x3 stride-2 convolutions with ReLU, then global
//! average pooling; the two 64-vectors are concatenated and classified by a two-layer MLP.

use candle_core::{D, Device, Tensor};
use image::RgbImage;
use serde::{Deserialize, Serialize};

use crate::NUM_EXPERTS;
use crate::config::ImageNormalization;
use crate::error::{ModelError, Result};
use crate::layers::{Linear, softmax_last};
use crate::params::{Builder, Init, ParamStore};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PhaseNetConfig {
    pub image_height: usize,
    pub image_width: usize,
    pub widths: [usize; 4],
    pub hidden: usize,
    pub image_normalization: ImageNormalization,
    pub phase_names: Vec<String>,
}

impl Default for PhaseNetConfig {
    fn default() -> Self {
        Self {
            image_height: 48,
            image_width: 64,
            widths: [16, 32, 64, 64],
            hidden: 64,
            image_normalization: ImageNormalization::imagenet(),
            phase_names: surgmoe_shared::Phase::ALL
                .iter()
                .map(|p| p.name().to_owned())
                .collect(),
        }
    }
}

#[derive(Debug, Clone)]
struct Conv {
    weight: Tensor,
    bias: Tensor,
    /// (9*C, O) for the NHWC im2col convolution at inference.
    weight_nhwc: Tensor,
}

#[derive(Debug, Clone)]
pub struct PhaseNet {
    config: PhaseNetConfig,
    convs: Vec<Conv>,
    fc1: Linear,
    fc2: Linear,
    mean: Tensor,
    std: Tensor,
}

impl PhaseNet {
    pub fn build(config: &PhaseNetConfig, b: &mut Builder) -> Result<Self> {
        if config.image_height < 16
            || config.image_width < 16
            || config.widths.contains(&0)
            || config.hidden == 0
        {
            return Err(ModelError::InvalidConfig(
                "PhaseNet needs images of at least 16x16 and positive widths".into(),
            ));
        }
        let mut convs = Vec::new();
        let mut in_c = 3;
        for (i, &out_c) in config.widths.iter().enumerate() {
            let fan_in = in_c * 9;
            let weight = b.param(
                &format!("phasenet.trunk.{i}.weight"),
                &[out_c, in_c, 3, 3],
                Init::KaimingNormalFanOut { fan_out: out_c * 9 },
            )?;
            let bias = b.param(
                &format!("phasenet.trunk.{i}.bias"),
                &[out_c],
                Init::TorchDefault { fan_in },
            )?;
            let weight_nhwc = crate::fastconv::nhwc_weight(&weight)?;
            convs.push(Conv {
                weight,
                bias,
                weight_nhwc,
            });
            in_c = out_c;
        }
        let fc1 = Linear::new(b, "phasenet.head.0", 2 * in_c, config.hidden, false)?;
        let fc2 = Linear::new(b, "phasenet.head.2", config.hidden, NUM_EXPERTS, false)?;
        let dev = b.device().clone();
        let n = &config.image_normalization;
        Ok(Self {
            config: config.clone(),
            convs,
            fc1,
            fc2,
            mean: Tensor::from_slice(&n.mean, (1, 3, 1, 1), &dev)?,
            std: (Tensor::from_slice(&n.std, (1, 3, 1, 1), &dev)? + 1e-8)?,
        })
    }

    pub fn init(config: &PhaseNetConfig, seed: u64, device: &Device) -> Result<(Self, ParamStore)> {
        let mut b = Builder::init(seed, device);
        let net = Self::build(config, &mut b)?;
        let store = b.finish().map_err(|problems| ModelError::TensorMismatch {
            path: "<init>".into(),
            problems,
        })?;
        Ok((net, store))
    }

    pub fn config(&self) -> &PhaseNetConfig {
        &self.config
    }

    fn trunk(&self, x: &Tensor, training: bool) -> Result<Tensor> {
        if training {
            let mut x = x.clone();
            for conv in &self.convs {
                x = crate::layers::conv2d_train(&x, &conv.weight, 2, 1)?
                    .broadcast_add(&conv.bias.reshape((1, (), 1, 1))?)?
                    .relu()?;
            }
            // Global average pool: (B, C, h, w) -> (B, C).
            return Ok(x.flatten_from(2)?.mean(D::Minus1)?);
        }
        let mut x = x.permute((0, 2, 3, 1))?.contiguous()?;
        for conv in &self.convs {
            let relu = crate::fastconv::Epilogue {
                residual: None,
                relu: true,
            };
            x = crate::fastconv::conv2d_nhwc(&x, &conv.weight_nhwc, &conv.bias, 3, 2, 1, relu)?;
        }
        // Global average pool: (B, h, w, C) -> (B, C).
        Ok(x.flatten(1, 2)?.mean(1)?)
    }

    /// Logits (B, 5) for images in [0, 1], (B, 3, H, W) per eye.
    pub fn logits(&self, left: &Tensor, right: &Tensor, training: bool) -> Result<Tensor> {
        let normalize = |x: &Tensor| -> Result<Tensor> {
            Ok(x.broadcast_sub(&self.mean)?.broadcast_div(&self.std)?)
        };
        let features = Tensor::cat(
            &[
                self.trunk(&normalize(left)?, training)?,
                self.trunk(&normalize(right)?, training)?,
            ],
            1,
        )?;
        self.fc2.forward(&self.fc1.forward(&features)?.relu()?)
    }

    /// Phase probabilities for one stereo pair of any size (resized to the model's input).
    pub fn predict(&self, left: &RgbImage, right: &RgbImage) -> Result<[f32; NUM_EXPERTS]> {
        let l = self.input(left)?;
        let r = self.input(right)?;
        let probs: Vec<f32> = softmax_last(&self.logits(&l, &r, false)?, false)?
            .squeeze(0)?
            .to_vec1()?;
        if probs.iter().any(|p| !p.is_finite()) {
            return Err(ModelError::NonFinite("the phase probabilities"));
        }
        Ok(std::array::from_fn(|i| probs[i]))
    }

    /// Resizes (bilinear) and converts to (1, 3, H, W) in [0, 1].
    pub fn input(&self, image: &RgbImage) -> Result<Tensor> {
        let (w, h) = (
            self.config.image_width as u32,
            self.config.image_height as u32,
        );
        let resized = if image.dimensions() == (w, h) {
            image.clone()
        } else {
            image::imageops::resize(image, w, h, image::imageops::FilterType::Triangle)
        };
        crate::policy::image_tensor(&resized, &Device::Cpu)
    }

    /// Loads `phasenet.json` + `phasenet.safetensors` from bytes (the browser fetches both).
    pub fn from_bytes(config_json: &[u8], weights: &[u8]) -> Result<Self> {
        let config: PhaseNetConfig =
            serde_json::from_slice(config_json).map_err(|e| ModelError::BadConfigFile {
                path: "phasenet.json".into(),
                reason: e.to_string(),
            })?;
        let tensors =
            candle_core::safetensors::load_buffer(weights, &Device::Cpu).map_err(|e| {
                ModelError::CorruptTensors {
                    path: "phasenet.safetensors".into(),
                    reason: e.to_string(),
                }
            })?;
        let mut b = Builder::load(tensors, &Device::Cpu);
        let net = Self::build(&config, &mut b)?;
        b.finish().map_err(|problems| ModelError::TensorMismatch {
            path: "phasenet.safetensors".into(),
            problems,
        })?;
        Ok(net)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn phasenet_is_small_and_outputs_probabilities() {
        let config = PhaseNetConfig::default();
        let (net, store) = PhaseNet::init(&config, 1, &Device::Cpu).unwrap();
        assert!(
            store.trainable_count() < 1_000_000,
            "{}",
            store.trainable_count()
        );
        let img = RgbImage::from_fn(128, 96, |x, y| image::Rgb([x as u8, y as u8, 100]));
        let p = net.predict(&img, &img).unwrap();
        assert!((p.iter().sum::<f32>() - 1.0).abs() < 1e-5);
        // Training and inference convolutions agree.
        let x = net.input(&img).unwrap();
        let a = net.logits(&x, &x, false).unwrap();
        let b = net.logits(&x, &x, true).unwrap();
        let diff = crate::max_abs_diff(&a, &b);
        assert!(diff < 1e-4, "{diff}");
    }
}
