//! Model hyperparameters, the three presets, and their `config.json` form.

use serde::{Deserialize, Serialize};
use surgmoe_shared::Phase;

use crate::error::ModelError;

/// Which head sits on the decoder: the paper's phase-aware mixture, or ACT's single heads.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Variant {
    /// ACT + supervised MoE (the paper's policy).
    MoeAct,
    /// The ACT baseline: one action head (D->3) and one gripper head (D->1).
    Act,
}

impl Variant {
    pub fn name(self) -> &'static str {
        match self {
            Self::MoeAct => "moe_act",
            Self::Act => "act",
        }
    }
}

/// The named size presets.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Preset {
    /// The paper's sizes (LeRobot ACT defaults, full-width ResNet-18, 2x240x320 input).
    Paper,
    /// Trainable on 2 CPU cores; fast enough for the 30 Hz closed loop with headroom.
    Small,
    /// For unit tests.
    Tiny,
}

impl Preset {
    pub const ALL: [Self; 3] = [Self::Paper, Self::Small, Self::Tiny];

    pub fn name(self) -> &'static str {
        match self {
            Self::Paper => "paper",
            Self::Small => "small",
            Self::Tiny => "tiny",
        }
    }

    pub fn parse(name: &str) -> Result<Self, ModelError> {
        Self::ALL
            .into_iter()
            .find(|p| p.name() == name)
            .ok_or_else(|| {
                ModelError::InvalidConfig(format!(
                    "unknown preset {name:?} (expected paper, small or tiny)"
                ))
            })
    }
}

/// Image normalisation: LeRobot's MEAN_STD on images already scaled to [0, 1].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ImageNormalization {
    /// Always "mean_std" today; written so that readers can check it.
    pub mode: String,
    pub mean: [f32; 3],
    pub std: [f32; 3],
}

impl ImageNormalization {
    /// LeRobot's IMAGENET_STATS (its default for every camera).
    pub fn imagenet() -> Self {
        Self {
            mode: "mean_std".into(),
            mean: [0.485, 0.456, 0.406],
            std: [0.229, 0.224, 0.225],
        }
    }
}

/// Weights of the four loss terms of the paper's eq. 1.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct LossWeights {
    /// alpha: L1 on the mixture action.
    pub action_l1: f64,
    /// gamma: cross-entropy of the gate against the phase label (MoE only).
    pub phase_ce: f64,
    /// delta: binary cross-entropy of the mixture gripper probability.
    pub gripper_bce: f64,
    /// beta: KL of the posterior against N(0, I).
    pub kl: f64,
}

impl Default for LossWeights {
    fn default() -> Self {
        Self {
            action_l1: 1.0,
            phase_ce: 1.0,
            gripper_bce: 1.0,
            kl: 10.0,
        }
    }
}

/// Every hyperparameter of a model; serialised as the checkpoint's `config.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelConfig {
    /// "moe_act" or "act".
    #[serde(rename = "type")]
    pub variant: Variant,
    pub preset: Preset,
    /// Channels of the ResNet-18 stages (64, 128, 256, 512 at full width).
    pub backbone_widths: [usize; 4],
    pub dim_model: usize,
    pub n_heads: usize,
    pub dim_feedforward: usize,
    pub n_encoder_layers: usize,
    pub n_decoder_layers: usize,
    pub n_vae_encoder_layers: usize,
    pub use_vae: bool,
    pub latent_dim: usize,
    pub chunk_size: usize,
    pub dropout: f64,
    /// Input image size (each eye), height x width.
    pub image_height: usize,
    pub image_width: usize,
    /// Number of Cartesian action dimensions (dx, dy, dz in the camera frame).
    pub action_dim: usize,
    /// Phase names in expert / gate-output order.
    pub phase_names: Vec<String>,
    pub image_normalization: ImageNormalization,
    pub loss_weights: LossWeights,
    /// A learned embedding per eye added to its image tokens (`model.eye_embed`, 2 x dim_model),
    /// so the model can tell the eyes apart and use disparity. LeRobot's ACT has none (it is
    /// invariant to swapping the cameras), nor do the shipped models; absent from their
    /// config.json, which keeps it LeRobot's.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub eye_embedding: bool,
    /// Train the backbone's batch norm (batch statistics in training, running statistics folded
    /// for inference) instead of keeping it frozen at its initial values. Frozen is LeRobot's
    /// choice for a pretrained backbone; ours is trained from scratch. Absent when false.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub train_batch_norm: bool,
}

impl ModelConfig {
    pub fn preset(preset: Preset, variant: Variant) -> Self {
        let phase_names = Phase::ALL.iter().map(|p| p.name().to_owned()).collect();
        let base = Self {
            variant,
            preset,
            backbone_widths: [64, 128, 256, 512],
            dim_model: 512,
            n_heads: 8,
            dim_feedforward: 3200,
            n_encoder_layers: 4,
            n_decoder_layers: 1,
            n_vae_encoder_layers: 4,
            use_vae: true,
            latent_dim: 32,
            chunk_size: 100,
            dropout: 0.1,
            image_height: 240,
            image_width: 320,
            action_dim: 3,
            phase_names,
            image_normalization: ImageNormalization::imagenet(),
            loss_weights: LossWeights::default(),
            eye_embedding: false,
            train_batch_norm: false,
        };
        match preset {
            Preset::Paper => base,
            Preset::Small => Self {
                backbone_widths: [16, 32, 64, 128],
                dim_model: 128,
                n_heads: 4,
                dim_feedforward: 512,
                n_encoder_layers: 2,
                n_vae_encoder_layers: 2,
                chunk_size: 30,
                image_height: 96,
                image_width: 128,
                ..base
            },
            Preset::Tiny => Self {
                backbone_widths: [4, 8, 8, 16],
                dim_model: 16,
                n_heads: 2,
                dim_feedforward: 32,
                n_encoder_layers: 1,
                n_vae_encoder_layers: 1,
                latent_dim: 4,
                chunk_size: 5,
                dropout: 0.0,
                image_height: 64,
                image_width: 64,
                ..base
            },
        }
    }

    /// Rejects configurations the network cannot be built from.
    pub fn validate(&self) -> Result<(), ModelError> {
        let fail = |why: String| Err(ModelError::InvalidConfig(why));
        if self.dim_model == 0 || self.n_heads == 0 || !self.dim_model.is_multiple_of(self.n_heads)
        {
            return fail(format!(
                "dim_model {} must be a positive multiple of n_heads {}",
                self.dim_model, self.n_heads
            ));
        }
        if !self.dim_model.is_multiple_of(4) {
            return fail(format!(
                "dim_model {} must be divisible by 4 (2-D sine embedding)",
                self.dim_model
            ));
        }
        if self.chunk_size == 0 || self.latent_dim == 0 {
            return fail("chunk_size and latent_dim must be positive".into());
        }
        if self.action_dim != 3 {
            // The policy predicts camera-frame tip deltas (x, y, z); the gripper is its own head.
            return fail(format!(
                "action_dim {} is not 3 (the camera-frame tip delta)",
                self.action_dim
            ));
        }
        if self.n_encoder_layers == 0 || self.n_decoder_layers == 0 {
            return fail("at least one encoder and one decoder layer are needed".into());
        }
        if self.use_vae && self.n_vae_encoder_layers == 0 {
            return fail("use_vae needs at least one VAE encoder layer".into());
        }
        if self.backbone_widths.contains(&0) || self.dim_feedforward == 0 {
            return fail("backbone widths and dim_feedforward must be positive".into());
        }
        if self.image_height < 32 || self.image_width < 32 {
            return fail(format!(
                "images of {}x{} are smaller than the backbone's stride of 32",
                self.image_height, self.image_width
            ));
        }
        if !(0.0..1.0).contains(&self.dropout) {
            return fail(format!("dropout {} is not in [0, 1)", self.dropout));
        }
        if self.phase_names.len() != surgmoe_shared::NUM_PHASES {
            return fail(format!(
                "{} phase names, expected {}",
                self.phase_names.len(),
                surgmoe_shared::NUM_PHASES
            ));
        }
        let norm = &self.image_normalization;
        if norm.mode != "mean_std"
            || norm.std.iter().any(|s| !s.is_finite() || *s <= 0.0)
            || norm.mean.iter().any(|m| !m.is_finite())
        {
            return fail(
                "image normalisation must be mean_std with finite means and positive stds".into(),
            );
        }
        Ok(())
    }

    /// Tokens per eye after the backbone (ceil at every stride-2 stage).
    pub fn feature_map_size(&self) -> (usize, usize) {
        (
            crate::backbone::output_size(self.image_height),
            crate::backbone::output_size(self.image_width),
        )
    }

    pub fn head_dim(&self) -> usize {
        self.dim_model / self.n_heads
    }

    /// Width of the action vector the VAE encoder reads: the Cartesian deltas plus the gripper.
    pub fn vae_action_dim(&self) -> usize {
        self.action_dim + 1
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_are_valid_and_round_trip_through_json() {
        for preset in Preset::ALL {
            for variant in [Variant::MoeAct, Variant::Act] {
                let config = ModelConfig::preset(preset, variant);
                config.validate().unwrap();
                let json = serde_json::to_string(&config).unwrap();
                let back: ModelConfig = serde_json::from_str(&json).unwrap();
                assert_eq!(back, config);
            }
        }
        assert_eq!(Preset::parse("small").unwrap(), Preset::Small);
        assert!(Preset::parse("huge").is_err());
    }

    #[test]
    fn invalid_configs_are_refused() {
        let mut config = ModelConfig::preset(Preset::Tiny, Variant::MoeAct);
        config.n_heads = 3;
        assert!(config.validate().is_err());
        let mut config = ModelConfig::preset(Preset::Tiny, Variant::MoeAct);
        config.image_height = 16;
        assert!(config.validate().is_err());
        for dims in [0, 2, 4] {
            let mut config = ModelConfig::preset(Preset::Tiny, Variant::Act);
            config.action_dim = dims;
            let error = config.validate().unwrap_err();
            assert!(error.to_string().contains("action_dim"), "{error}");
        }
    }
}
