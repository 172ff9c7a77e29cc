//! Checkpoint directories in LeRobot's layout:
//!
//! - `config.json`: every hyperparameter (`ModelConfig`), including preset, image size, phase names
//!   and the image normalisation mode;
//! - `model.safetensors`: every parameter and buffer under `model.`;
//! - `policy_preprocessor_step_3_normalizer_processor.safetensors`: flat `<feature>.<stat>` keys —
//!   `observation.images.{left,right}.{mean,std}` (3,1,1) and `action.{mean,std}` (4: dx, dy, dz,
//!   gripper; the gripper entry is the identity 0 / 1 because the gripper is a binary target);
//! - `policy_postprocessor_step_0_unnormalizer_processor.safetensors`: `action.{mean,std}`;
//! - `policy_preprocessor.json` / `policy_postprocessor.json`: the step lists that name those files.
//!
//! Loading checks every tensor's name and shape and reports all problems at once, naming the file.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};

use crate::act::ActModel;
use crate::config::{ModelConfig, Variant};
use crate::error::{ModelError, Result};
use crate::lerobot::import_act_tensors;
use crate::params::{Builder, ParamStore};

pub const CONFIG_FILE: &str = "config.json";
pub const MODEL_FILE: &str = "model.safetensors";
pub const PREPROCESSOR_STATS_FILE: &str =
    "policy_preprocessor_step_3_normalizer_processor.safetensors";
pub const POSTPROCESSOR_STATS_FILE: &str =
    "policy_postprocessor_step_0_unnormalizer_processor.safetensors";

/// Mean and std of the Cartesian action deltas (camera frame), per dimension.
#[derive(Debug, Clone, PartialEq)]
pub struct ActionStats {
    pub mean: Vec<f32>,
    pub std: Vec<f32>,
}

impl ActionStats {
    pub fn identity(dims: usize) -> Self {
        Self {
            mean: vec![0.0; dims],
            std: vec![1.0; dims],
        }
    }

    /// Zero mean and one std for every dimension: what a randomly initialised model's outputs
    /// are scaled by when it should move by `std` per step (tests and benches).
    pub fn zero_mean(dims: usize, std: f32) -> Self {
        Self {
            mean: vec![0.0; dims],
            std: vec![std; dims],
        }
    }

    pub fn validate(&self, dims: usize) -> std::result::Result<(), String> {
        if self.mean.len() != dims || self.std.len() != dims {
            return Err(format!(
                "action stats have {} / {} entries, expected {dims}",
                self.mean.len(),
                self.std.len()
            ));
        }
        if self.mean.iter().any(|m| !m.is_finite())
            || self.std.iter().any(|s| !s.is_finite() || *s < 0.0)
        {
            return Err("action stats must be finite with non-negative stds".into());
        }
        Ok(())
    }

    /// LeRobot MEAN_STD: (x - mean) / (std + 1e-8).
    pub fn normalize(&self, x: &[f32]) -> Vec<f32> {
        x.iter()
            .zip(&self.mean)
            .zip(&self.std)
            .map(|((x, m), s)| (x - m) / (s + 1e-8))
            .collect()
    }

    /// LeRobot's inverse: x * std + mean (no eps).
    pub fn unnormalize(&self, x: &[f32]) -> Vec<f32> {
        x.iter()
            .zip(&self.mean)
            .zip(&self.std)
            .map(|((x, m), s)| x * s + m)
            .collect()
    }
}

/// A model ready to use, with everything its checkpoint held.
#[derive(Debug)]
pub struct LoadedModel {
    pub config: ModelConfig,
    pub model: ActModel,
    pub store: ParamStore,
    pub stats: ActionStats,
}

fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let tmp = path.with_extension("tmp");
    std::fs::write(&tmp, bytes).map_err(|e| ModelError::io(&tmp, e))?;
    std::fs::rename(&tmp, path).map_err(|e| ModelError::io(path, e))
}

fn save_tensors(path: &Path, tensors: &HashMap<String, Tensor>) -> Result<()> {
    let tmp = path.with_extension("tmp");
    candle_core::safetensors::save(tensors, &tmp)?;
    std::fs::rename(&tmp, path).map_err(|e| ModelError::io(path, e))
}

/// Reads a safetensors file; any IO or format problem names the file. Half-precision tensors
/// (a shipped checkpoint stored as f16 or bf16) are converted to f32, the precision the model
/// computes in.
pub fn read_tensors(path: &Path, device: &Device) -> Result<HashMap<String, Tensor>> {
    let bytes = std::fs::read(path).map_err(|e| ModelError::io(path, e))?;
    let tensors = candle_core::safetensors::load_buffer(&bytes, device).map_err(|e| {
        ModelError::CorruptTensors {
            path: path.to_owned(),
            reason: e.to_string(),
        }
    })?;
    tensors
        .into_iter()
        .map(|(name, tensor)| {
            let tensor = match tensor.dtype() {
                DType::F16 | DType::BF16 => tensor.to_dtype(DType::F32)?,
                _ => tensor,
            };
            Ok((name, tensor))
        })
        .collect()
}

/// Copies checkpoint `src` to `dst` with `model.safetensors` stored as f16 (half the size; the
/// loader converts back). The normaliser files stay f32.
pub fn write_half(src: &Path, dst: &Path) -> Result<()> {
    std::fs::create_dir_all(dst).map_err(|e| ModelError::io(dst, e))?;
    for entry in std::fs::read_dir(src).map_err(|e| ModelError::io(src, e))? {
        let entry = entry.map_err(|e| ModelError::io(src, e))?;
        let name = entry.file_name();
        let from = entry.path();
        if !from.is_file()
            || name == MODEL_FILE
            || name == "policy_preprocessor.json"
            || name == "policy_postprocessor.json"
        {
            continue;
        }
        std::fs::copy(&from, dst.join(&name)).map_err(|e| ModelError::io(&from, e))?;
    }
    let tensors = read_tensors(&src.join(MODEL_FILE), &Device::Cpu)?
        .into_iter()
        .map(|(name, tensor)| {
            let tensor = if tensor.dtype() == DType::F32 {
                tensor.to_dtype(DType::F16)?
            } else {
                tensor
            };
            Ok((name, tensor))
        })
        .collect::<Result<HashMap<_, _>>>()?;
    save_tensors(&dst.join(MODEL_FILE), &tensors)?;
    // The processor files as this version writes them (older checkpoints lack what LeRobot needs).
    write_processor_files(dst, &read_config(src)?)
}

/// LeRobot's ACT builds torchvision's ResNet-18, so only these backbone widths export.
const RESNET18_WIDTHS: [usize; 4] = [64, 128, 256, 512];

/// LeRobot 0.4.4's `ACTConfig` for an ACT checkpoint of ours, as `save_pretrained` writes it.
fn lerobot_act_config(config: &ModelConfig) -> serde_json::Value {
    let image = serde_json::json!({
        "type": "VISUAL",
        "shape": [3, config.image_height, config.image_width]
    });
    serde_json::json!({
        "type": "act",
        "n_obs_steps": 1,
        "input_features": {
            "observation.images.left": image,
            "observation.images.right": image
        },
        "output_features": {
            "action": { "type": "ACTION", "shape": [config.action_dim + 1] }
        },
        "device": "cpu",
        "use_amp": false,
        "use_peft": false,
        "push_to_hub": false,
        "repo_id": null,
        "private": null,
        "tags": null,
        "license": null,
        "pretrained_path": null,
        "chunk_size": config.chunk_size,
        "n_action_steps": config.chunk_size,
        "normalization_mapping": { "VISUAL": "MEAN_STD", "STATE": "MEAN_STD", "ACTION": "MEAN_STD" },
        "vision_backbone": "resnet18",
        "pretrained_backbone_weights": null,
        "replace_final_stride_with_dilation": false,
        "pre_norm": false,
        "dim_model": config.dim_model,
        "n_heads": config.n_heads,
        "dim_feedforward": config.dim_feedforward,
        "feedforward_activation": "relu",
        "n_encoder_layers": config.n_encoder_layers,
        "n_decoder_layers": config.n_decoder_layers,
        "use_vae": config.use_vae,
        "latent_dim": config.latent_dim,
        "n_vae_encoder_layers": config.n_vae_encoder_layers,
        "temporal_ensemble_coeff": null,
        "dropout": config.dropout,
        "kl_weight": config.loss_weights.kl,
        "optimizer_lr": 1e-5,
        "optimizer_weight_decay": 1e-4,
        "optimizer_lr_backbone": 1e-5
    })
}

/// Writes the ACT checkpoint `src` as a LeRobot ACT checkpoint in `dst`, for
/// `ACTPolicy.from_pretrained`: LeRobot's `config.json`, the weights with our split head joined
/// into its one `action_head` (D -> 4: dx, dy, dz and the gripper logit, which LeRobot's
/// postprocessor passes through unchanged: mean 0, std 1), and our processor files (already
/// LeRobot's). Refused for what LeRobot cannot build: a MoE-ACT, a backbone other than
/// ResNet-18's widths (only the `paper` preset's), a per-eye embedding.
pub fn export_lerobot_act(src: &Path, dst: &Path) -> Result<()> {
    let config = read_config(src)?;
    if config.variant != Variant::Act {
        return Err(ModelError::InvalidInput(
            "LeRobot has no mixture-of-experts policy: only an ACT checkpoint (surgmoe train --act) exports".into(),
        ));
    }
    if config.backbone_widths != RESNET18_WIDTHS {
        return Err(ModelError::InvalidInput(format!(
            "LeRobot's ACT builds torchvision's ResNet-18 ({RESNET18_WIDTHS:?} channels); this checkpoint's backbone has {:?} (the paper preset's widths export, the small and tiny presets' do not)",
            config.backbone_widths
        )));
    }
    if config.eye_embedding {
        return Err(ModelError::InvalidInput(
            "LeRobot's ACT has no per-eye embedding; this checkpoint was trained with one".into(),
        ));
    }
    let model_path = src.join(MODEL_FILE);
    let mut tensors = read_tensors(&model_path, &Device::Cpu)?;
    for part in ["weight", "bias"] {
        let take = |tensors: &mut HashMap<String, Tensor>, name: String| {
            tensors
                .remove(&name)
                .ok_or_else(|| ModelError::TensorMismatch {
                    path: model_path.clone(),
                    problems: vec![crate::error::TensorProblem::Missing {
                        name,
                        expected: Vec::new(),
                    }],
                })
        };
        let action = take(&mut tensors, format!("model.action_head.{part}"))?;
        let gripper = take(&mut tensors, format!("model.gripper_head.{part}"))?;
        tensors.insert(
            format!("model.action_head.{part}"),
            Tensor::cat(&[&action, &gripper], 0)?,
        );
    }
    std::fs::create_dir_all(dst).map_err(|e| ModelError::io(dst, e))?;
    let json = serde_json::to_vec_pretty(&lerobot_act_config(&config))
        .map_err(|e| ModelError::InvalidConfig(e.to_string()))?;
    write_atomic(&dst.join(CONFIG_FILE), &json)?;
    save_tensors(&dst.join(MODEL_FILE), &tensors)?;
    for file in [PREPROCESSOR_STATS_FILE, POSTPROCESSOR_STATS_FILE] {
        let bytes = std::fs::read(src.join(file)).map_err(|e| ModelError::io(src.join(file), e))?;
        write_atomic(&dst.join(file), &bytes)?;
    }
    write_processor_files(dst, &config)
}

fn write_processor_files(dir: &Path, config: &ModelConfig) -> Result<()> {
    for (file, preprocessor) in [
        ("policy_preprocessor.json", true),
        ("policy_postprocessor.json", false),
    ] {
        let text = serde_json::to_vec_pretty(&processor_json(config, preprocessor))
            .map_err(|e| ModelError::InvalidConfig(e.to_string()))?;
        write_atomic(&dir.join(file), &text)?;
    }
    Ok(())
}

fn stats_tensors(
    config: &ModelConfig,
    stats: &ActionStats,
    with_images: bool,
    device: &Device,
) -> Result<HashMap<String, Tensor>> {
    let mut map = HashMap::new();
    let mut mean = stats.mean.clone();
    let mut std = stats.std.clone();
    mean.push(0.0);
    std.push(1.0);
    let n = mean.len();
    map.insert("action.mean".to_owned(), Tensor::from_vec(mean, n, device)?);
    map.insert("action.std".to_owned(), Tensor::from_vec(std, n, device)?);
    if with_images {
        let norm = &config.image_normalization;
        for eye in ["left", "right"] {
            map.insert(
                format!("observation.images.{eye}.mean"),
                Tensor::from_slice(&norm.mean, (3, 1, 1), device)?,
            );
            map.insert(
                format!("observation.images.{eye}.std"),
                Tensor::from_slice(&norm.std, (3, 1, 1), device)?,
            );
        }
    }
    Ok(map)
}

/// LeRobot's ACT processor pipelines (`make_act_pre_post_processors` in LeRobot 0.4.4, as its
/// `save_pretrained` writes them), so `PolicyProcessorPipeline.from_pretrained` loads ours:
/// the preprocessor renames nothing, adds the batch dimension, moves to the device and
/// normalises (step 3, whose state file holds the statistics); the postprocessor un-normalises
/// the action (step 0) and moves it back.
fn processor_json(config: &ModelConfig, preprocessor: bool) -> serde_json::Value {
    let image = serde_json::json!({
        "type": "VISUAL",
        "shape": [3, config.image_height, config.image_width]
    });
    let action = serde_json::json!({ "type": "ACTION", "shape": [config.action_dim + 1] });
    let norm_map =
        serde_json::json!({ "VISUAL": "MEAN_STD", "STATE": "MEAN_STD", "ACTION": "MEAN_STD" });
    let device = serde_json::json!({
        "registry_name": "device_processor",
        "config": { "device": "cpu", "float_dtype": null }
    });
    if preprocessor {
        serde_json::json!({
            "name": "policy_preprocessor",
            "steps": [
                { "registry_name": "rename_observations_processor", "config": { "rename_map": {} } },
                { "registry_name": "to_batch_processor", "config": {} },
                device,
                {
                    "registry_name": "normalizer_processor",
                    "config": {
                        "eps": 1e-8,
                        "features": {
                            "observation.images.left": image,
                            "observation.images.right": image,
                            "action": action
                        },
                        "norm_map": norm_map
                    },
                    "state_file": PREPROCESSOR_STATS_FILE
                }
            ]
        })
    } else {
        serde_json::json!({
            "name": "policy_postprocessor",
            "steps": [
                {
                    "registry_name": "unnormalizer_processor",
                    "config": { "eps": 1e-8, "features": { "action": action }, "norm_map": norm_map },
                    "state_file": POSTPROCESSOR_STATS_FILE
                },
                device
            ]
        })
    }
}

/// Writes a checkpoint directory (created if needed); files are replaced atomically.
pub fn save(
    dir: &Path,
    config: &ModelConfig,
    store: &ParamStore,
    stats: &ActionStats,
) -> Result<()> {
    config.validate()?;
    stats
        .validate(config.action_dim)
        .map_err(ModelError::InvalidConfig)?;
    std::fs::create_dir_all(dir).map_err(|e| ModelError::io(dir, e))?;
    let json =
        serde_json::to_vec_pretty(config).map_err(|e| ModelError::InvalidConfig(e.to_string()))?;
    write_atomic(&dir.join(CONFIG_FILE), &json)?;
    save_tensors(&dir.join(MODEL_FILE), &store.tensors())?;
    let device = Device::Cpu;
    save_tensors(
        &dir.join(PREPROCESSOR_STATS_FILE),
        &stats_tensors(config, stats, true, &device)?,
    )?;
    save_tensors(
        &dir.join(POSTPROCESSOR_STATS_FILE),
        &stats_tensors(config, stats, false, &device)?,
    )?;
    write_processor_files(dir, config)
}

pub fn read_config(dir: &Path) -> Result<ModelConfig> {
    let path = dir.join(CONFIG_FILE);
    let text = std::fs::read_to_string(&path).map_err(|e| ModelError::io(&path, e))?;
    let config: ModelConfig =
        serde_json::from_str(&text).map_err(|e| ModelError::BadConfigFile {
            path: path.clone(),
            reason: e.to_string(),
        })?;
    config.validate().map_err(|e| ModelError::BadConfigFile {
        path,
        reason: e.to_string(),
    })?;
    Ok(config)
}

fn read_stats(dir: &Path, config: &ModelConfig, device: &Device) -> Result<ActionStats> {
    let path: PathBuf = dir.join(PREPROCESSOR_STATS_FILE);
    let tensors = read_tensors(&path, device)?;
    let bad = |reason: String| ModelError::BadConfigFile {
        path: path.clone(),
        reason,
    };
    let get = |key: &str| -> Result<Vec<f32>> {
        let t = tensors
            .get(key)
            .ok_or_else(|| bad(format!("no {key} tensor")))?;
        t.flatten_all()?
            .to_vec1::<f32>()
            .map_err(|e| bad(format!("{key}: {e}")))
    };
    let (mean, std) = (get("action.mean")?, get("action.std")?);
    let dims = config.action_dim;
    if mean.len() < dims || std.len() < dims {
        return Err(bad(format!(
            "action stats have {} entries, the model needs {dims}",
            mean.len().min(std.len())
        )));
    }
    let stats = ActionStats {
        mean: mean[..dims].to_vec(),
        std: std[..dims].to_vec(),
    };
    stats.validate(dims).map_err(bad)?;
    Ok(stats)
}

/// Loads a checkpoint directory; every failure names the file (and the tensor).
pub fn load(dir: &Path, device: &Device) -> Result<LoadedModel> {
    load_built(dir, device, true)
}

/// Loads a checkpoint to continue training it (no inference caches that would go stale).
pub fn load_for_training(dir: &Path, device: &Device) -> Result<LoadedModel> {
    load_built(dir, device, false)
}

fn load_built(dir: &Path, device: &Device, inference: bool) -> Result<LoadedModel> {
    let config = read_config(dir)?;
    let model_path = dir.join(MODEL_FILE);
    let mut tensors = read_tensors(&model_path, device)?;
    if config.variant == Variant::Act {
        tensors = import_act_tensors(tensors)?;
    }
    let mut builder = Builder::load(tensors, device);
    if inference {
        builder = builder.for_inference();
    }
    let model = ActModel::build(&config, &mut builder)?;
    let store = builder
        .finish()
        .map_err(|problems| ModelError::TensorMismatch {
            path: model_path,
            problems,
        })?;
    let stats = read_stats(dir, &config, device)?;
    Ok(LoadedModel {
        config,
        model,
        store,
        stats,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Preset;
    use crate::layers::Mode;

    fn saved(variant: Variant) -> (tempfile::TempDir, ModelConfig, ActModel) {
        let dir = tempfile::tempdir().unwrap();
        let config = ModelConfig::preset(Preset::Tiny, variant);
        let (_, store) = ActModel::init(&config, 21, &Device::Cpu).unwrap();
        let model = ActModel::snapshot(&config, &store).unwrap();
        let stats = ActionStats {
            mean: vec![0.1, -0.2, 0.3],
            std: vec![0.5, 1.5, 2.0],
        };
        save(dir.path(), &config, &store, &stats).unwrap();
        (dir, config, model)
    }

    /// An ACT with ResNet-18's widths and a small transformer (LeRobot can build it).
    pub(crate) fn exportable_act() -> ModelConfig {
        ModelConfig {
            dim_model: 32,
            n_heads: 4,
            dim_feedforward: 64,
            n_encoder_layers: 2,
            n_decoder_layers: 1,
            n_vae_encoder_layers: 1,
            latent_dim: 8,
            chunk_size: 6,
            image_height: 64,
            image_width: 96,
            ..ModelConfig::preset(Preset::Paper, Variant::Act)
        }
    }

    #[test]
    fn an_act_checkpoint_exports_in_lerobots_layout_and_imports_back_unchanged() {
        let dir = tempfile::tempdir().unwrap();
        let config = exportable_act();
        let (_, store) = ActModel::init(&config, 4, &Device::Cpu).unwrap();
        let src = dir.path().join("ours");
        save(&src, &config, &store, &ActionStats::identity(3)).unwrap();
        let dst = dir.path().join("lerobot");
        export_lerobot_act(&src, &dst).unwrap();
        let json: serde_json::Value =
            serde_json::from_slice(&std::fs::read(dst.join(CONFIG_FILE)).unwrap()).unwrap();
        assert_eq!(json["type"], "act");
        assert_eq!(
            json["output_features"]["action"]["shape"],
            serde_json::json!([4])
        );
        assert_eq!(json["vision_backbone"], "resnet18");
        let exported = read_tensors(&dst.join(MODEL_FILE), &Device::Cpu).unwrap();
        assert_eq!(exported["model.action_head.weight"].dims(), &[4, 32]);
        assert!(!exported.contains_key("model.gripper_head.weight"));
        // LeRobot's layout read back by our importer is the checkpoint we exported.
        let back = import_act_tensors(exported).unwrap();
        let original = read_tensors(&src.join(MODEL_FILE), &Device::Cpu).unwrap();
        assert_eq!(back.len(), original.len());
        for (name, tensor) in &original {
            assert_eq!(crate::max_abs_diff(tensor, &back[name]), 0.0, "{name}");
        }
        for file in [
            PREPROCESSOR_STATS_FILE,
            POSTPROCESSOR_STATS_FILE,
            "policy_preprocessor.json",
        ] {
            assert!(dst.join(file).is_file(), "{file}");
        }
        // What LeRobot cannot build is refused, naming why.
        for (variant, preset, why) in [
            (
                Variant::MoeAct,
                Preset::Paper,
                "no mixture-of-experts policy",
            ),
            (Variant::Act, Preset::Tiny, "torchvision's ResNet-18"),
        ] {
            let config = ModelConfig::preset(preset, variant);
            let (_, store) = ActModel::init(&config, 4, &Device::Cpu).unwrap();
            let src = dir
                .path()
                .join(format!("{}-{}", variant.name(), preset.name()));
            save(&src, &config, &store, &ActionStats::identity(3)).unwrap();
            let err = export_lerobot_act(&src, &dir.path().join("refused"))
                .unwrap_err()
                .to_string();
            assert!(err.contains(why), "{err}");
        }
    }

    /// Both models' action chunks for one random stereo input, flattened.
    fn predictions(config: &ModelConfig, a: &ActModel, b: &ActModel) -> (Vec<f32>, Vec<f32>) {
        let x = Tensor::randn(
            0f32,
            1.0,
            (1, 3, config.image_height, config.image_width),
            &Device::Cpu,
        )
        .unwrap();
        let run = |m: &ActModel| {
            m.forward(&x, &x, None, &mut Mode::inference())
                .unwrap()
                .head
                .actions
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap()
        };
        (run(a), run(b))
    }

    #[test]
    fn round_trip_gives_the_same_predictions() {
        for variant in [Variant::MoeAct, Variant::Act] {
            let (dir, config, model) = saved(variant);
            let loaded = load(dir.path(), &Device::Cpu).unwrap();
            assert_eq!(loaded.config, config);
            assert_eq!(loaded.stats.std, vec![0.5, 1.5, 2.0]);
            let (a, b) = predictions(&config, &model, &loaded.model);
            assert_eq!(a, b);
        }
    }

    #[test]
    fn a_half_precision_copy_is_half_the_size_and_predicts_within_f16_rounding() {
        let (dir, config, model) = saved(Variant::MoeAct);
        let half = tempfile::tempdir().unwrap();
        write_half(dir.path(), half.path()).unwrap();
        let size = |d: &Path| std::fs::metadata(d.join(MODEL_FILE)).unwrap().len() as f64;
        let ratio = size(half.path()) / size(dir.path());
        assert!((0.45..0.6).contains(&ratio), "{ratio}");
        let stored =
            candle_core::safetensors::load(half.path().join(MODEL_FILE), &Device::Cpu).unwrap();
        assert!(stored.values().all(|t| t.dtype() == DType::F16));
        let loaded = load(half.path(), &Device::Cpu).unwrap();
        assert_eq!(loaded.config, config);
        let (a, b) = predictions(&config, &model, &loaded.model);
        let scale = a.iter().fold(0f32, |m, v| m.max(v.abs()));
        let worst = a
            .iter()
            .zip(&b)
            .fold(0f32, |m, (x, y)| m.max((x - y).abs()));
        assert!(worst <= 0.02 * scale, "worst {worst} of scale {scale}");
    }

    fn rewrite_model(dir: &Path, edit: impl FnOnce(&mut HashMap<String, Tensor>)) {
        let path = dir.join(MODEL_FILE);
        let mut tensors = read_tensors(&path, &Device::Cpu).unwrap();
        edit(&mut tensors);
        candle_core::safetensors::save(&tensors, &path).unwrap();
    }

    #[test]
    fn missing_unexpected_and_mismatched_tensors_are_named() {
        let (dir, _, _) = saved(Variant::MoeAct);
        rewrite_model(dir.path(), |t| {
            t.remove("model.moe.gate.0.weight");
            t.insert(
                "model.extra".into(),
                Tensor::zeros(2, candle_core::DType::F32, &Device::Cpu).unwrap(),
            );
            t.insert(
                "model.decoder.norm.bias".into(),
                Tensor::zeros(3, candle_core::DType::F32, &Device::Cpu).unwrap(),
            );
        });
        let err = load(dir.path(), &Device::Cpu).unwrap_err().to_string();
        assert!(err.contains("model.safetensors"), "{err}");
        assert!(
            err.contains("missing tensor model.moe.gate.0.weight"),
            "{err}"
        );
        assert!(err.contains("unexpected tensor model.extra"), "{err}");
        assert!(
            err.contains("tensor model.decoder.norm.bias has shape [3], expected [16]"),
            "{err}"
        );
    }

    #[test]
    fn a_scalar_act_head_is_a_named_error_not_a_panic() {
        let (dir, _, _) = saved(Variant::Act);
        rewrite_model(dir.path(), |t| {
            t.remove("model.gripper_head.weight");
            t.remove("model.gripper_head.bias");
            t.insert(
                "model.action_head.weight".into(),
                Tensor::new(1f32, &Device::Cpu).unwrap(),
            );
        });
        let err = load(dir.path(), &Device::Cpu).unwrap_err().to_string();
        assert!(
            err.contains("tensor model.action_head.weight has shape []"),
            "{err}"
        );
        assert!(
            err.contains("missing tensor model.gripper_head.weight"),
            "{err}"
        );
    }

    #[test]
    fn truncated_and_corrupt_files_are_clear_errors() {
        let (dir, _, _) = saved(Variant::Act);
        let path = dir.path().join(MODEL_FILE);
        let bytes = std::fs::read(&path).unwrap();
        std::fs::write(&path, &bytes[..bytes.len() / 2]).unwrap();
        let err = load(dir.path(), &Device::Cpu).unwrap_err().to_string();
        assert!(err.contains("not a readable safetensors file"), "{err}");
        std::fs::write(&path, b"\xff\xff\xff\xff\xff\xff\xff\x7fgarbage").unwrap();
        assert!(
            load(dir.path(), &Device::Cpu)
                .unwrap_err()
                .to_string()
                .contains("model.safetensors")
        );
        std::fs::write(&path, b"").unwrap();
        assert!(load(dir.path(), &Device::Cpu).is_err());

        let (dir, _, _) = saved(Variant::Act);
        std::fs::write(dir.path().join(CONFIG_FILE), b"{\"type\": \"act\"").unwrap();
        let err = load(dir.path(), &Device::Cpu).unwrap_err().to_string();
        assert!(err.contains("config.json"), "{err}");

        let (dir, _, _) = saved(Variant::Act);
        std::fs::remove_file(dir.path().join(PREPROCESSOR_STATS_FILE)).unwrap();
        let err = load(dir.path(), &Device::Cpu).unwrap_err().to_string();
        assert!(err.contains(PREPROCESSOR_STATS_FILE), "{err}");

        let missing = load(Path::new("/nonexistent/checkpoint"), &Device::Cpu)
            .unwrap_err()
            .to_string();
        assert!(
            missing.contains("/nonexistent/checkpoint/config.json"),
            "{missing}"
        );
    }

    #[test]
    fn action_stats_follow_lerobot_formulas() {
        let stats = ActionStats {
            mean: vec![1.0, 2.0],
            std: vec![2.0, 0.0],
        };
        let n = stats.normalize(&[3.0, 2.0]);
        assert!((n[0] - 1.0).abs() < 1e-6 && n[1].abs() < 1e-6);
        assert_eq!(stats.unnormalize(&[1.0, 5.0]), vec![3.0, 2.0]);
    }
}
