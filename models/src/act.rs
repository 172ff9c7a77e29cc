//! The Action Chunking Transformer with either head: LeRobot's `ACT` module, vision only.
//!
//! Encoder tokens: [latent, left-eye tokens, right-eye tokens]; the latent takes the learned
//! `encoder_1d_feature_pos_embed`, image tokens the 2-D sine embedding. The decoder runs K zero
//! queries with `decoder_pos_embed`, then `decoder.norm`, then the head.

use candle_core::{D, DType, Tensor};

use crate::backbone::Backbone;
use crate::config::ModelConfig;
use crate::error::{ModelError, Result};
use crate::heads::{Head, HeadOutput};
use crate::layers::{LayerNorm, Linear, Mode};
use crate::params::{Builder, Init, ParamStore};
use crate::position;
use crate::transformer::{DecoderLayer, EncoderLayer};

/// The CVAE posterior encoder q(z | a*_{t:t+k}) (training only).
#[derive(Debug, Clone)]
struct VaeEncoder {
    cls: Tensor,
    action_proj: Linear,
    layers: Vec<EncoderLayer>,
    latent_out: Linear,
    /// (1, K+1, D) fixed sine table, stored as the `vae_encoder_pos_enc` buffer.
    pos: Tensor,
}

/// A training target chunk for the posterior encoder and the losses.
#[derive(Debug, Clone)]
pub struct ChunkTarget {
    /// Normalised Cartesian actions (B, K, action_dim).
    pub actions: Tensor,
    /// Gripper commands in {0, 1}: (B, K).
    pub gripper: Tensor,
    /// Phase ids: (B, K), u32.
    pub phases: Tensor,
    /// 1.0 where the step lies past the episode's end: (B, K).
    pub is_pad: Tensor,
}

/// The forward pass's results: the head's outputs plus the posterior's parameters.
#[derive(Debug, Clone)]
pub struct ModelOutput {
    pub head: HeadOutput,
    /// (mu, log sigma^2), each (B, latent); present when the posterior encoder ran.
    pub posterior: Option<(Tensor, Tensor)>,
}

#[derive(Debug, Clone)]
pub struct ActModel {
    config: ModelConfig,
    backbone: Backbone,
    img_proj: Linear,
    latent_proj: Linear,
    latent_pos: Tensor,
    encoder: Vec<EncoderLayer>,
    decoder: Vec<DecoderLayer>,
    decoder_norm: LayerNorm,
    decoder_pos: Tensor,
    vae: Option<VaeEncoder>,
    head: Head,
    /// (1, 2*h*w, D) image-token embeddings for both eyes (they are identical per eye, as in LeRobot).
    image_pos: Tensor,
    /// (2, D): added to the left and the right eye's tokens (`config.eye_embedding`).
    eye_embed: Option<Tensor>,
    /// Per-channel image statistics, the deviation with LeRobot's 1e-8 added.
    image_mean: Vec<f32>,
    image_std: Vec<f32>,
}

impl ActModel {
    /// Builds the network; with a loading `Builder` every tensor comes from the checkpoint.
    pub fn build(config: &ModelConfig, b: &mut Builder) -> Result<Self> {
        config.validate()?;
        let d = config.dim_model;
        let k = config.chunk_size;
        let device = b.device().clone();
        let backbone = Backbone::new(
            b,
            "model.backbone",
            config.backbone_widths,
            config.train_batch_norm,
        )?;
        let c4 = backbone.out_channels();
        // A 1x1 conv is a linear map over channels; stored with torch's conv shape.
        let proj_w = b.param(
            "model.encoder_img_feat_input_proj.weight",
            &[d, c4, 1, 1],
            Init::TorchDefault { fan_in: c4 },
        )?;
        let proj_b = b.param(
            "model.encoder_img_feat_input_proj.bias",
            &[d],
            Init::TorchDefault { fan_in: c4 },
        )?;
        let img_proj = Linear::from_tensors(b, proj_w.reshape((d, c4))?, Some(proj_b))?;
        let latent_proj = Linear::new(
            b,
            "model.encoder_latent_input_proj",
            config.latent_dim,
            d,
            false,
        )?;
        let latent_pos = b.param(
            "model.encoder_1d_feature_pos_embed.weight",
            &[1, d],
            Init::StandardNormal,
        )?;
        let encoder = (0..config.n_encoder_layers)
            .map(|i| EncoderLayer::new(b, &format!("model.encoder.layers.{i}"), config, true))
            .collect::<Result<Vec<_>>>()?;
        let decoder = (0..config.n_decoder_layers)
            .map(|i| DecoderLayer::new(b, &format!("model.decoder.layers.{i}"), config))
            .collect::<Result<Vec<_>>>()?;
        let decoder_norm = LayerNorm::new(b, "model.decoder.norm", d)?;
        let decoder_pos = b.param(
            "model.decoder_pos_embed.weight",
            &[k, d],
            Init::StandardNormal,
        )?;
        let vae = if config.use_vae {
            let cls = b.param(
                "model.vae_encoder_cls_embed.weight",
                &[1, d],
                Init::StandardNormal,
            )?;
            let action_proj = Linear::new(
                b,
                "model.vae_encoder_action_input_proj",
                config.vae_action_dim(),
                d,
                false,
            )?;
            let layers = (0..config.n_vae_encoder_layers)
                .map(|i| {
                    EncoderLayer::new(b, &format!("model.vae_encoder.layers.{i}"), config, false)
                })
                .collect::<Result<Vec<_>>>()?;
            let latent_out = Linear::new(
                b,
                "model.vae_encoder_latent_output_proj",
                d,
                2 * config.latent_dim,
                false,
            )?;
            let pos = b.computed_buffer(
                "model.vae_encoder_pos_enc",
                position::sine_1d(k + 1, d, &device)?.unsqueeze(0)?,
            )?;
            Some(VaeEncoder {
                cls,
                action_proj,
                layers,
                latent_out,
                pos,
            })
        } else {
            None
        };
        let head = Head::new(b, config)?;
        let eye_embed = if config.eye_embedding {
            Some(b.param("model.eye_embed", &[2, d], Init::StandardNormal)?)
        } else {
            None
        };
        let (h, w) = config.feature_map_size();
        let eye = position::sine_2d(h, w, d, &device)?;
        let image_pos = Tensor::cat(&[&eye, &eye], 0)?.unsqueeze(0)?;
        let norm = &config.image_normalization;
        let image_mean = norm.mean.to_vec();
        let image_std = norm.std.iter().map(|s| s + 1e-8).collect();
        Ok(Self {
            config: config.clone(),
            backbone,
            img_proj,
            latent_proj,
            latent_pos,
            encoder,
            decoder,
            decoder_norm,
            decoder_pos,
            vae,
            head,
            image_pos,
            eye_embed,
            image_mean,
            image_std,
        })
    }

    /// An inference copy of a model's current parameters (fast layouts precomputed).
    pub fn snapshot(config: &ModelConfig, store: &ParamStore) -> Result<Self> {
        let device = candle_core::Device::Cpu;
        let mut b = Builder::load(store.tensors(), &device).for_inference();
        let model = Self::build(config, &mut b)?;
        b.finish().map_err(|problems| ModelError::TensorMismatch {
            path: "<snapshot>".into(),
            problems,
        })?;
        Ok(model)
    }

    /// A randomly initialised model (for training) and its tensors.
    pub fn init(
        config: &ModelConfig,
        seed: u64,
        device: &candle_core::Device,
    ) -> Result<(Self, ParamStore)> {
        let mut b = Builder::init(seed, device);
        let model = Self::build(config, &mut b)?;
        let store = b.finish().map_err(|problems| ModelError::TensorMismatch {
            path: "<init>".into(),
            problems,
        })?;
        Ok((model, store))
    }

    pub fn config(&self) -> &ModelConfig {
        &self.config
    }

    /// Images in [0, 1], (B, 3, H, W) per eye -> MEAN_STD normalised, as LeRobot's preprocessor.
    /// Images need no gradient, so this is one pass outside candle's graph in every mode.
    pub fn normalize_images(&self, images: &Tensor) -> Result<Tensor> {
        crate::fastconv::normalize_channels_nchw(images, &self.image_mean, &self.image_std)
    }

    fn check_images(&self, left: &Tensor, right: &Tensor) -> Result<()> {
        let expected = [3, self.config.image_height, self.config.image_width];
        for (eye, t) in [("left", left), ("right", right)] {
            if t.rank() != 4 || t.dims()[1..] != expected {
                return Err(ModelError::InvalidInput(format!(
                    "{eye} image batch has shape {:?}, the model expects (B, {}, {}, {})",
                    t.dims(),
                    expected[0],
                    expected[1],
                    expected[2]
                )));
            }
        }
        if left.dims()[0] != right.dims()[0] {
            return Err(ModelError::InvalidInput(
                "left and right batches differ in size".into(),
            ));
        }
        Ok(())
    }

    fn posterior(&self, target: &ChunkTarget, mode: &mut Mode) -> Result<Option<(Tensor, Tensor)>> {
        let Some(vae) = &self.vae else {
            return Ok(None);
        };
        let batch = target.actions.dims()[0];
        let d = self.config.dim_model;
        let action = Tensor::cat(
            &[&target.actions, &target.gripper.unsqueeze(D::Minus1)?],
            D::Minus1,
        )?;
        let action_tokens = vae.action_proj.forward(&action)?;
        let cls = vae.cls.unsqueeze(0)?.broadcast_as((batch, 1, d))?;
        let mut x = Tensor::cat(&[&cls, &action_tokens], 1)?;
        let pad = Tensor::cat(
            &[
                &Tensor::zeros((batch, 1), DType::F32, x.device())?,
                &target.is_pad,
            ],
            1,
        )?;
        for layer in &vae.layers {
            x = layer.forward(&x, &vae.pos, Some(&pad), mode)?;
        }
        let stats = vae.latent_out.forward(&x.narrow(1, 0, 1)?.squeeze(1)?)?;
        let l = self.config.latent_dim;
        Ok(Some((stats.narrow(1, 0, l)?, stats.narrow(1, l, l)?)))
    }

    /// Normalised images (B, 3, H, W) per eye; `target` drives the posterior in training.
    pub fn forward(
        &self,
        left: &Tensor,
        right: &Tensor,
        target: Option<&ChunkTarget>,
        mode: &mut Mode,
    ) -> Result<ModelOutput> {
        self.check_images(left, right)?;
        // Both eyes go through the shared backbone as one batch.
        let eyes = Tensor::cat(&[left, right], 0)?;
        let features = self.backbone.forward(&eyes, mode.training)?;
        self.forward_features(&features, target, mode)
    }

    /// The backbone's feature maps of both eyes for inference: (2B, C, h, w), the left eyes
    /// first (what [`ActModel::forward_features`] takes).
    pub fn image_features(&self, left: &Tensor, right: &Tensor) -> Result<Tensor> {
        self.check_images(left, right)?;
        let eyes = Tensor::cat(&[left, right], 0)?;
        self.backbone.forward(&eyes, false)
    }

    /// The model after the backbone, from both eyes' feature maps (2B, C, h, w), the left eyes
    /// first: [`ActModel::forward`] minus the backbone, so saliency can ablate the features.
    pub fn forward_features(
        &self,
        features: &Tensor,
        target: Option<&ChunkTarget>,
        mode: &mut Mode,
    ) -> Result<ModelOutput> {
        let (eyes, c, h, w) = features.dims4()?;
        let expected_tokens = self.image_pos.dims()[1];
        if eyes % 2 != 0 || eyes == 0 || 2 * h * w != expected_tokens {
            return Err(ModelError::InvalidInput(format!(
                "feature maps of shape {:?}: expected (2B, C, h, w) with 2hw = {expected_tokens}",
                features.dims()
            )));
        }
        let batch = eyes / 2;
        let d = self.config.dim_model;
        let l = self.config.latent_dim;
        let posterior = match target {
            Some(target) if mode.training => self.posterior(target, mode)?,
            _ => None,
        };
        let z = match &posterior {
            Some((mu, log_var)) => {
                let noise =
                    Tensor::from_vec(mode.rng.normal_vec(batch * l, 1.0), (batch, l), mu.device())?;
                (mu + (log_var * 0.5)?.exp()?.mul(&noise)?)?
            }
            None => Tensor::zeros((batch, l), DType::F32, features.device())?,
        };
        let latent = self.latent_proj.forward(&z)?.unsqueeze(1)?;
        let tokens = features.reshape((2 * batch, c, h * w))?.transpose(1, 2)?;
        let tokens = self.img_proj.forward(&tokens.contiguous()?)?;
        let mut left_tokens = tokens.narrow(0, 0, batch)?;
        let mut right_tokens = tokens.narrow(0, batch, batch)?;
        if let Some(eyes) = &self.eye_embed {
            left_tokens = left_tokens.broadcast_add(&eyes.narrow(0, 0, 1)?)?;
            right_tokens = right_tokens.broadcast_add(&eyes.narrow(0, 1, 1)?)?;
        }
        let mut memory = Tensor::cat(&[&latent, &left_tokens, &right_tokens], 1)?;
        let memory_pos = Tensor::cat(&[&self.latent_pos.unsqueeze(0)?, &self.image_pos], 1)?;
        for layer in &self.encoder {
            memory = layer.forward(&memory, &memory_pos, None, mode)?;
        }
        let k = self.config.chunk_size;
        let query_pos = self.decoder_pos.unsqueeze(0)?;
        let mut x = Tensor::zeros((batch, k, d), DType::F32, features.device())?;
        for (i, layer) in self.decoder.iter().enumerate() {
            x = if i == 0 && !mode.training {
                layer.forward_from_zeros(batch, k, &memory, &query_pos, &memory_pos)?
            } else {
                layer.forward(&x, &memory, &query_pos, &memory_pos, mode)?
            };
        }
        let hidden = self.decoder_norm.forward(&x, mode.training)?;
        Ok(ModelOutput {
            head: self.head.forward(&hidden, mode.training)?,
            posterior,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::{Preset, Variant};
    use candle_core::Device;

    fn images(config: &ModelConfig, batch: usize, seed: u64) -> Tensor {
        let mut rng = crate::rng::Rng::new(seed);
        let n = batch * 3 * config.image_height * config.image_width;
        Tensor::from_vec(
            rng.uniform_vec(n, 0.0, 1.0),
            (batch, 3, config.image_height, config.image_width),
            &Device::Cpu,
        )
        .unwrap()
    }

    #[test]
    fn every_block_has_the_expected_shapes() {
        for variant in [Variant::MoeAct, Variant::Act] {
            let config = ModelConfig::preset(Preset::Tiny, variant);
            let (model, store) = ActModel::init(&config, 5, &Device::Cpu).unwrap();
            let left = model.normalize_images(&images(&config, 2, 1)).unwrap();
            let right = model.normalize_images(&images(&config, 2, 2)).unwrap();
            let out = model
                .forward(&left, &right, None, &mut Mode::inference())
                .unwrap();
            let k = config.chunk_size;
            assert_eq!(out.head.actions.dims(), &[2, k, 3]);
            assert_eq!(out.head.gripper_prob.dims(), &[2, k]);
            assert!(out.posterior.is_none());
            match variant {
                Variant::MoeAct => {
                    assert_eq!(out.head.gate_probs.unwrap().dims(), &[2, k, 5]);
                    assert_eq!(out.head.expert_actions.unwrap().dims(), &[2, k, 5, 3]);
                    assert!(store.params().contains_key("model.moe.gate.2.weight"));
                }
                Variant::Act => {
                    assert!(out.head.gate_probs.is_none());
                    assert!(store.params().contains_key("model.action_head.weight"));
                }
            }
            assert_eq!(
                store.buffers()["model.vae_encoder_pos_enc"].dims(),
                &[1, k + 1, config.dim_model]
            );
        }
    }

    #[test]
    fn training_runs_the_posterior_and_eyes_order_does_not_matter() {
        let config = ModelConfig::preset(Preset::Tiny, Variant::MoeAct);
        let (model, _) = ActModel::init(&config, 9, &Device::Cpu).unwrap();
        let k = config.chunk_size;
        let dev = Device::Cpu;
        let target = ChunkTarget {
            actions: Tensor::randn(0f32, 1.0, (1, k, 3), &dev).unwrap(),
            gripper: Tensor::ones((1, k), DType::F32, &dev).unwrap(),
            phases: Tensor::zeros((1, k), DType::U32, &dev).unwrap(),
            is_pad: Tensor::zeros((1, k), DType::F32, &dev).unwrap(),
        };
        let left = images(&config, 1, 3);
        let right = images(&config, 1, 4);
        let out = model
            .forward(&left, &right, Some(&target), &mut Mode::training(1))
            .unwrap();
        let (mu, log_var) = out.posterior.unwrap();
        assert_eq!(mu.dims(), &[1, config.latent_dim]);
        assert_eq!(log_var.dims(), &[1, config.latent_dim]);
        // No camera embedding (as in LeRobot): swapping the eyes leaves the prediction unchanged.
        let a = model
            .forward(&left, &right, None, &mut Mode::inference())
            .unwrap()
            .head
            .actions;
        let b = model
            .forward(&right, &left, None, &mut Mode::inference())
            .unwrap()
            .head
            .actions;
        let diff = crate::max_abs_diff(&a, &b);
        assert!(diff < 1e-5, "{diff}");
    }

    #[test]
    fn the_eye_embedding_tells_the_eyes_apart() {
        let mut config = ModelConfig::preset(Preset::Tiny, Variant::MoeAct);
        config.eye_embedding = true;
        let (model, store) = ActModel::init(&config, 9, &Device::Cpu).unwrap();
        assert_eq!(
            store.params()["model.eye_embed"].dims(),
            &[2, config.dim_model]
        );
        let left = images(&config, 1, 3);
        let right = images(&config, 1, 4);
        let predict = |a: &Tensor, b: &Tensor| {
            model
                .forward(a, b, None, &mut Mode::inference())
                .unwrap()
                .head
                .actions
        };
        let diff = crate::max_abs_diff(&predict(&left, &right), &predict(&right, &left));
        assert!(diff > 1e-4, "swapping the eyes changed nothing: {diff}");
        // Off, the parameter does not exist and the config keeps LeRobot's keys.
        let plain = ModelConfig::preset(Preset::Tiny, Variant::MoeAct);
        let (_, store) = ActModel::init(&plain, 9, &Device::Cpu).unwrap();
        assert!(!store.params().contains_key("model.eye_embed"));
        assert!(
            !serde_json::to_string(&plain)
                .unwrap()
                .contains("eye_embedding")
        );
        let back: ModelConfig =
            serde_json::from_str(&serde_json::to_string(&config).unwrap()).unwrap();
        assert!(back.eye_embedding);
    }

    #[test]
    fn wrong_image_size_is_a_clear_error() {
        let config = ModelConfig::preset(Preset::Tiny, Variant::Act);
        let (model, _) = ActModel::init(&config, 1, &Device::Cpu).unwrap();
        let bad = Tensor::zeros((1, 3, 40, 64), DType::F32, &Device::Cpu).unwrap();
        let good = images(&config, 1, 1);
        let err = model
            .forward(&bad, &good, None, &mut Mode::inference())
            .unwrap_err();
        assert!(
            err.to_string()
                .contains("left image batch has shape [1, 3, 40, 64]"),
            "{err}"
        );
    }
}
