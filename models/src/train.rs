//! Training MoE-ACT and the ACT baseline on a LeRobotDataset v3.0 directory.
//!
//! LeRobot's recipe where the paper is silent: AdamW (betas 0.9/0.999, eps 1e-8, weight decay 1e-4)
//! with the backbone in its own parameter group (`--lr-backbone`), gradient clipping at norm 10,
//! uniform sampling over training frames, chunk targets `a[t..t+K]` with the last action repeated past
//! the episode's end and those steps masked out of every loss term. 10 % of the episodes (at least
//! one) are held out for validation; `--episodes-fraction` keeps a share of the rest for the
//! paper's 25 / 50 / 100 % ablation. Everything random comes from the seed.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use candle_core::{Device, Tensor, Var};
use serde::{Deserialize, Serialize};

use crate::act::{ActModel, ChunkTarget};
use crate::checkpoint::{self, ActionStats};
use crate::config::ModelConfig;
use crate::dataset::Dataset;
use crate::error::{ModelError, Result};
use crate::layers::Mode;
use crate::loss::chunk_loss;
use crate::params::{Builder, ParamStore};
use crate::plot;
use crate::policy::image_chw;
use crate::rng::Rng;
#[cfg(test)]
use image::RgbImage;

#[derive(Debug, Clone)]
pub struct TrainOptions {
    pub config: ModelConfig,
    /// One dataset, or several trained on as one (same frame rate, image size and features).
    pub datasets: Vec<PathBuf>,
    pub out: PathBuf,
    pub steps: usize,
    pub batch: usize,
    pub lr: f64,
    pub lr_backbone: f64,
    pub weight_decay: f64,
    pub grad_clip: f64,
    pub seed: u64,
    pub episodes_fraction: f64,
    pub validation_fraction: f64,
    pub validate_every: usize,
    pub checkpoint_every: usize,
    /// Frames per validation pass (evenly spaced over the held-out episodes).
    pub validation_frames: usize,
    pub resume: bool,
    /// Image augmentation of the training batches (never of validation).
    pub augment: Augment,
}

/// Image augmentation applied to training batches.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Augment {
    /// The images as recorded (the shipped `small` models were trained so).
    #[default]
    None,
    /// Per sample, the same for both eyes (one light source lights both): brightness
    /// log-uniform in [0.25, 1.5], per-channel gain in [0.9, 1.1], contrast in [0.7, 1.3],
    /// saturation in [0.6, 1.4]; then sensor noise (sigma up to 0.02) drawn per eye; clamped to
    /// [0, 1]. Geometry is left alone: the actions are camera-frame deltas and a shifted or
    /// flipped image would need a changed action.
    Photometric,
}

impl Augment {
    pub fn name(self) -> &'static str {
        match self {
            Augment::None => "none",
            Augment::Photometric => "photometric",
        }
    }
}

impl std::str::FromStr for Augment {
    type Err = String;
    fn from_str(text: &str) -> std::result::Result<Self, String> {
        match text {
            "none" => Ok(Augment::None),
            "photometric" => Ok(Augment::Photometric),
            other => Err(format!(
                "unknown augmentation {other:?} (none, photometric)"
            )),
        }
    }
}

/// One sample's photometric transform (see [`Augment::Photometric`]).
#[derive(Debug, Clone, Copy, PartialEq)]
struct Photometric {
    gain: [f32; 3],
    contrast: f32,
    saturation: f32,
    noise_sigma: f32,
}

impl Photometric {
    fn draw(rng: &mut Rng) -> Self {
        let brightness = rng.uniform_range(0.25f64.ln(), 1.5f64.ln()).exp();
        let mut gain = [0f32; 3];
        for g in &mut gain {
            *g = (brightness * rng.uniform_range(0.9, 1.1)) as f32;
        }
        Photometric {
            gain,
            contrast: rng.uniform_range(0.7, 1.3) as f32,
            saturation: rng.uniform_range(0.6, 1.4) as f32,
            noise_sigma: rng.uniform_range(0.0, 0.02) as f32,
        }
    }

    /// Transforms a (3, H, W) image in [0, 1] in place.
    fn apply(&self, chw: &mut [f32], noise: &mut Rng) {
        let hw = chw.len() / 3;
        if hw == 0 {
            return;
        }
        for (c, g) in self.gain.iter().enumerate() {
            for v in &mut chw[c * hw..(c + 1) * hw] {
                *v *= g;
            }
        }
        let mean = chw.iter().sum::<f32>() / chw.len() as f32;
        for v in chw.iter_mut() {
            *v = (*v - mean) * self.contrast + mean;
        }
        for i in 0..hw {
            let (r, g, b) = (chw[i], chw[hw + i], chw[2 * hw + i]);
            let grey = 0.299 * r + 0.587 * g + 0.114 * b;
            for c in 0..3 {
                let v = &mut chw[c * hw + i];
                *v = grey + (*v - grey) * self.saturation;
            }
        }
        for v in chw.iter_mut() {
            *v = (*v + noise.normal() as f32 * self.noise_sigma).clamp(0.0, 1.0);
        }
    }
}

/// One step's numbers, for the progress display and `OUT/train_log.jsonl`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct StepReport {
    pub step: usize,
    pub total: f32,
    pub action_l1: f32,
    pub phase_ce: Option<f32>,
    pub gripper_bce: f32,
    pub kl: Option<f32>,
    pub grad_norm: f32,
    pub steps_per_s: f64,
}

/// A validation pass (written as JSON next to its figures).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ValidationReport {
    pub step: usize,
    pub frames: usize,
    /// Mean |a - a*| over valid chunk steps, in normalised units and in millimetres.
    pub action_l1: f64,
    pub action_l1_mm: f64,
    /// Gate argmax at the chunk's first step against the frame's phase label (MoE only).
    pub phase_accuracy: Option<f64>,
    /// Rows: true phase; columns: predicted.
    pub confusion: Option<[[u64; 5]; 5]>,
    /// Share of valid chunk steps whose gate argmax is each expert.
    pub expert_utilisation: Option<[f64; 5]>,
    pub gripper_accuracy: f64,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
struct TrainingState {
    step: usize,
    train_episodes: Vec<usize>,
    validation_episodes: Vec<usize>,
    rng_state: u64,
    /// Older runs have none recorded: they were trained without.
    #[serde(default)]
    augment: Augment,
    /// The datasets trained on, in order (the episode split indexes their union). Older runs
    /// recorded none.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    datasets: Vec<String>,
}

/// AdamW with two parameter groups, its moments saved for `--resume`.
#[derive(Debug)]
struct AdamW {
    params: Vec<(String, Var, f64)>,
    m: HashMap<String, Tensor>,
    v: HashMap<String, Tensor>,
    t: usize,
    weight_decay: f64,
}

impl AdamW {
    const BETA1: f64 = 0.9;
    const BETA2: f64 = 0.999;
    const EPS: f64 = 1e-8;

    fn new(store: &ParamStore, lr: f64, lr_backbone: f64, weight_decay: f64) -> Self {
        let params = store
            .trainable()
            .map(|(name, var)| {
                let lr = if name.starts_with("model.backbone") {
                    lr_backbone
                } else {
                    lr
                };
                (name.clone(), var.clone(), lr)
            })
            .collect();
        Self {
            params,
            m: HashMap::new(),
            v: HashMap::new(),
            t: 0,
            weight_decay,
        }
    }

    /// Clips the global gradient norm to `clip` and applies one update; returns the norm before clipping.
    fn step(&mut self, grads: &candle_core::backprop::GradStore, clip: f64) -> Result<f32> {
        let mut sq = 0f64;
        for (_, var, _) in &self.params {
            if let Some(g) = grads.get(var.as_tensor()) {
                sq += f64::from(g.sqr()?.sum_all()?.to_scalar::<f32>()?);
            }
        }
        let norm = sq.sqrt();
        if !norm.is_finite() {
            return Err(ModelError::NonFinite("the gradients"));
        }
        let scale = if norm > clip {
            clip / (norm + 1e-6)
        } else {
            1.0
        };
        self.t += 1;
        let t = self.t as i32;
        let (c1, c2) = (1.0 - Self::BETA1.powi(t), 1.0 - Self::BETA2.powi(t));
        for (name, var, lr) in &self.params {
            let Some(g) = grads.get(var.as_tensor()) else {
                continue;
            };
            // candle does not detach a variable's own gradient: where the variable enters an op
            // directly beside a tracked tensor (a convolution's weight over the previous layer's
            // activations) the gradient still points at the whole step's graph, and moments built
            // from it would keep every step's graph alive (trained batch norm grew ~130 MB/step).
            let g = (g.detach() * scale)?;
            let m = match self.m.get(name) {
                Some(m) => ((m * Self::BETA1)? + (&g * (1.0 - Self::BETA1))?)?,
                None => (&g * (1.0 - Self::BETA1))?,
            };
            let v = match self.v.get(name) {
                Some(v) => ((v * Self::BETA2)? + (g.sqr()? * (1.0 - Self::BETA2))?)?,
                None => (g.sqr()? * (1.0 - Self::BETA2))?,
            };
            let update = ((&m / c1)? / ((&v / c2)?.sqrt()? + Self::EPS)?)?;
            let theta = ((var.as_tensor() * (1.0 - lr * self.weight_decay))? - (update * *lr)?)?;
            var.set(&theta)?;
            self.m.insert(name.clone(), m);
            self.v.insert(name.clone(), v);
        }
        Ok(norm as f32)
    }

    fn save(&self, path: &Path) -> Result<()> {
        let mut map = HashMap::new();
        for (name, m) in &self.m {
            map.insert(format!("m.{name}"), m.clone());
        }
        for (name, v) in &self.v {
            map.insert(format!("v.{name}"), v.clone());
        }
        map.insert("t".into(), Tensor::new(&[self.t as u32], &Device::Cpu)?);
        candle_core::safetensors::save(&map, path)?;
        Ok(())
    }

    fn load(&mut self, path: &Path) -> Result<()> {
        let map = checkpoint::read_tensors(path, &Device::Cpu)?;
        for (key, tensor) in map {
            if key == "t" {
                self.t = tensor.to_vec1::<u32>()?.first().copied().unwrap_or(0) as usize;
            } else if let Some(name) = key.strip_prefix("m.") {
                self.m.insert(name.to_owned(), tensor);
            } else if let Some(name) = key.strip_prefix("v.") {
                self.v.insert(name.to_owned(), tensor);
            }
        }
        Ok(())
    }
}

/// Shuffles the episodes with the seed's stream, holds out `validation_fraction` of them (at least
/// one) and keeps `episodes_fraction` of the rest for training.
fn split_episodes(
    count: usize,
    validation_fraction: f64,
    episodes_fraction: f64,
    rng: &mut Rng,
) -> Result<(Vec<usize>, Vec<usize>)> {
    if count < 2 {
        return Err(ModelError::InvalidInput(format!(
            "the dataset has {count} episode(s); training needs at least 2 (one is held out)"
        )));
    }
    if !(episodes_fraction > 0.0 && episodes_fraction <= 1.0) {
        return Err(ModelError::InvalidInput(format!(
            "--episodes-fraction {episodes_fraction} is not in (0, 1]"
        )));
    }
    let mut order: Vec<usize> = (0..count).collect();
    rng.shuffle(&mut order);
    let held = ((count as f64 * validation_fraction).round() as usize).clamp(1, count - 1);
    let mut validation = order[..held].to_vec();
    let rest = &order[held..];
    let keep = ((rest.len() as f64 * episodes_fraction).ceil() as usize).clamp(1, rest.len());
    let mut train = rest[..keep].to_vec();
    train.sort_unstable();
    validation.sort_unstable();
    Ok((train, validation))
}

fn action_stats(ds: &Dataset, episodes: &[usize], dims: usize) -> ActionStats {
    let mut sum = vec![0f64; dims];
    let mut sq = vec![0f64; dims];
    let mut n = 0f64;
    for &e in episodes {
        let (from, to) = ds.episodes[e];
        for a in &ds.actions[from..to] {
            for d in 0..dims {
                sum[d] += f64::from(a[d]);
                sq[d] += f64::from(a[d]).powi(2);
            }
            n += 1.0;
        }
    }
    let mean: Vec<f64> = sum.iter().map(|s| s / n.max(1.0)).collect();
    // A constant dimension keeps std 1 so that normalising it cannot blow up.
    let std = sq
        .iter()
        .zip(&mean)
        .map(|(s, m)| (s / n.max(1.0) - m * m).max(0.0).sqrt())
        .map(|s| if s < 1e-6 { 1.0 } else { s });
    ActionStats {
        mean: mean.iter().map(|m| *m as f32).collect(),
        std: std.map(|s| s as f32).collect(),
    }
}

/// Builds the chunk target for frame `t` of its episode.
fn chunk_target(
    ds: &Dataset,
    t: usize,
    k: usize,
    stats: &ActionStats,
) -> (Vec<f32>, Vec<f32>, Vec<u32>, Vec<f32>) {
    let (_, end) = ds.episodes[ds.episode_of[t]];
    let dims = stats.mean.len();
    let mut actions = Vec::with_capacity(k * dims);
    let mut gripper = Vec::with_capacity(k);
    let mut phases = Vec::with_capacity(k);
    let mut pad = Vec::with_capacity(k);
    for j in 0..k {
        let idx = (t + j).min(end - 1);
        let a = &ds.actions[idx];
        actions.extend(stats.normalize(&a[..dims]));
        gripper.push(if a[3] > 0.5 { 1.0 } else { 0.0 });
        phases.push(u32::from(ds.phases[idx]));
        pad.push(if t + j >= end { 1.0 } else { 0.0 });
    }
    (actions, gripper, phases, pad)
}

struct Batch {
    left: Tensor,
    right: Tensor,
    target: ChunkTarget,
}

fn make_batch(
    ds: &Dataset,
    frames: &[usize],
    model: &ActModel,
    stats: &ActionStats,
    mut augment: Option<&mut Rng>,
) -> Result<Batch> {
    let config = model.config();
    let (k, dims) = (config.chunk_size, config.action_dim);
    let dev = Device::Cpu;
    let (mut lefts, mut rights) = (Vec::new(), Vec::new());
    let (mut actions, mut gripper, mut phases, mut pad) =
        (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for &t in frames {
        let (l, r) = ds.images(t)?;
        let (h, w) = (l.height() as usize, l.width() as usize);
        let (mut l, mut r) = (image_chw(&l), image_chw(&r));
        if let Some(rng) = augment.as_deref_mut() {
            let transform = Photometric::draw(rng);
            transform.apply(&mut l, rng);
            transform.apply(&mut r, rng);
        }
        lefts.push(Tensor::from_vec(l, (1, 3, h, w), &dev)?);
        rights.push(Tensor::from_vec(r, (1, 3, h, w), &dev)?);
        let (a, g, p, m) = chunk_target(ds, t, k, stats);
        actions.extend(a);
        gripper.extend(g);
        phases.extend(p);
        pad.extend(m);
    }
    let b = frames.len();
    Ok(Batch {
        left: model.normalize_images(&Tensor::cat(&lefts, 0)?)?,
        right: model.normalize_images(&Tensor::cat(&rights, 0)?)?,
        target: ChunkTarget {
            actions: Tensor::from_vec(actions, (b, k, dims), &dev)?,
            gripper: Tensor::from_vec(gripper, (b, k), &dev)?,
            phases: Tensor::from_vec(phases, (b, k), &dev)?,
            is_pad: Tensor::from_vec(pad, (b, k), &dev)?,
        },
    })
}

/// `OUT/train_log.jsonl`: every step's [`StepReport`], one JSON line each. On resume the lines
/// past the checkpoint's step (written after it, before an interruption) are dropped, so the log
/// matches the run that continues.
struct StepLog {
    path: PathBuf,
    writer: std::io::BufWriter<std::fs::File>,
}

impl StepLog {
    const FILE: &'static str = "train_log.jsonl";

    fn open(out: &Path, keep_through: usize) -> Result<Self> {
        std::fs::create_dir_all(out).map_err(|e| ModelError::io(out, e))?;
        let path = out.join(Self::FILE);
        let kept: Vec<StepReport> = read_step_log(&path)?
            .into_iter()
            .filter(|r| r.step <= keep_through)
            .collect();
        let mut text = String::new();
        for r in &kept {
            text.push_str(
                &serde_json::to_string(r).map_err(|e| ModelError::InvalidInput(e.to_string()))?,
            );
            text.push('\n');
        }
        std::fs::write(&path, text).map_err(|e| ModelError::io(&path, e))?;
        let file = std::fs::OpenOptions::new()
            .append(true)
            .open(&path)
            .map_err(|e| ModelError::io(&path, e))?;
        Ok(StepLog {
            path,
            writer: std::io::BufWriter::new(file),
        })
    }

    fn append(&mut self, report: &StepReport) -> Result<()> {
        use std::io::Write;
        let line =
            serde_json::to_string(report).map_err(|e| ModelError::InvalidInput(e.to_string()))?;
        writeln!(self.writer, "{line}").map_err(|e| ModelError::io(&self.path, e))
    }

    fn flush(&mut self) -> Result<()> {
        use std::io::Write;
        self.writer
            .flush()
            .map_err(|e| ModelError::io(&self.path, e))
    }
}

impl Drop for StepLog {
    fn drop(&mut self) {
        // Best effort on an early return; the normal path flushes at every checkpoint.
        let _ = std::io::Write::flush(&mut self.writer);
    }
}

/// Reads a run's `train_log.jsonl` (empty when there is none). A torn last line (an interrupted
/// write) is dropped; any other bad line is an error naming it.
pub fn read_step_log(path: &Path) -> Result<Vec<StepReport>> {
    let text = match std::fs::read_to_string(path) {
        Ok(text) => text,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => return Err(ModelError::io(path, e)),
    };
    let lines: Vec<&str> = text.lines().filter(|l| !l.trim().is_empty()).collect();
    let mut out = Vec::with_capacity(lines.len());
    for (i, line) in lines.iter().enumerate() {
        match serde_json::from_str::<StepReport>(line) {
            Ok(r) => out.push(r),
            Err(_) if i + 1 == lines.len() && !text.ends_with('\n') => {}
            Err(e) => {
                return Err(ModelError::BadConfigFile {
                    path: path.to_owned(),
                    reason: format!("line {}: {e}", i + 1),
                });
            }
        }
    }
    Ok(out)
}

/// A run's validation reports (`OUT/validation/step-*.json`), in step order.
pub fn read_validation_reports(out: &Path) -> Result<Vec<ValidationReport>> {
    let dir = out.join("validation");
    let entries = std::fs::read_dir(&dir).map_err(|e| ModelError::io(&dir, e))?;
    let mut reports = Vec::new();
    for entry in entries {
        let path = entry.map_err(|e| ModelError::io(&dir, e))?.path();
        let is_report = path
            .file_name()
            .and_then(|n| n.to_str())
            .is_some_and(|n| n.starts_with("step-") && n.ends_with(".json"));
        if !is_report {
            continue;
        }
        let text = std::fs::read_to_string(&path).map_err(|e| ModelError::io(&path, e))?;
        let report: ValidationReport =
            serde_json::from_str(&text).map_err(|e| ModelError::BadConfigFile {
                path: path.clone(),
                reason: e.to_string(),
            })?;
        reports.push(report);
    }
    reports.sort_by_key(|r| r.step);
    Ok(reports)
}

/// Runs the validation metrics on an inference snapshot.
pub fn validate(
    model: &ActModel,
    ds: &Dataset,
    episodes: &[usize],
    stats: &ActionStats,
    max_frames: usize,
    step: usize,
) -> Result<ValidationReport> {
    let frames = ds.frames_of(episodes);
    let stride = frames.len().div_ceil(max_frames.max(1)).max(1);
    let chosen: Vec<usize> = frames.iter().step_by(stride).copied().collect();
    let k = model.config().chunk_size;
    let dims = model.config().action_dim;
    let (mut l1_sum, mut l1_mm_sum, mut valid) = (0f64, 0f64, 0f64);
    let (mut correct, mut grip_ok) = (0u64, 0u64);
    let mut confusion = [[0u64; 5]; 5];
    let mut used = [0u64; 5];
    let mut has_gate = false;
    for batch in chosen.chunks(16) {
        let b = make_batch(ds, batch, model, stats, None)?;
        let out = model
            .forward(&b.left, &b.right, None, &mut Mode::inference())?
            .head;
        let pred: Vec<Vec<Vec<f32>>> = out.actions.to_vec3()?;
        let truth: Vec<Vec<Vec<f32>>> = b.target.actions.to_vec3()?;
        let pad: Vec<Vec<f32>> = b.target.is_pad.to_vec2()?;
        let grip: Vec<Vec<f32>> = out.gripper_prob.to_vec2()?;
        let grip_truth: Vec<Vec<f32>> = b.target.gripper.to_vec2()?;
        let gate: Option<Vec<Vec<Vec<f32>>>> =
            out.gate_probs.as_ref().map(Tensor::to_vec3).transpose()?;
        for (i, &t) in batch.iter().enumerate() {
            for j in 0..k {
                if pad[i][j] > 0.5 {
                    continue;
                }
                valid += 1.0;
                for d in 0..dims {
                    let err = f64::from((pred[i][j][d] - truth[i][j][d]).abs());
                    l1_sum += err;
                    l1_mm_sum += err * f64::from(stats.std[d]) * 1e3;
                }
                if (grip[i][j] > 0.5) == (grip_truth[i][j] > 0.5) {
                    grip_ok += 1;
                }
                if let Some(gate) = &gate {
                    let arg = crate::argmax(&gate[i][j]);
                    used[arg] += 1;
                    if j == 0 {
                        has_gate = true;
                        let truth = usize::from(ds.phases[t]);
                        confusion[truth][arg] += 1;
                        if arg == truth {
                            correct += 1;
                        }
                    }
                }
            }
        }
    }
    let n = chosen.len() as f64;
    let total_used: u64 = used.iter().sum();
    Ok(ValidationReport {
        step,
        frames: chosen.len(),
        action_l1: l1_sum / (valid * dims as f64).max(1.0),
        action_l1_mm: l1_mm_sum / (valid * dims as f64).max(1.0),
        phase_accuracy: has_gate.then(|| correct as f64 / n.max(1.0)),
        confusion: has_gate.then_some(confusion),
        expert_utilisation: has_gate.then(|| used.map(|u| u as f64 / (total_used as f64).max(1.0))),
        gripper_accuracy: grip_ok as f64 / valid.max(1.0),
    })
}

fn write_validation(out: &Path, report: &ValidationReport) -> Result<()> {
    let dir = out.join("validation");
    std::fs::create_dir_all(&dir).map_err(|e| ModelError::io(&dir, e))?;
    let path = dir.join(format!("step-{:06}.json", report.step));
    let text = serde_json::to_string_pretty(report)
        .map_err(|e| ModelError::InvalidInput(e.to_string()))?;
    std::fs::write(&path, text).map_err(|e| ModelError::io(&path, e))?;
    if let (Some(confusion), Some(shares)) = (&report.confusion, &report.expert_utilisation) {
        for (name, img) in [
            ("confusion", plot::confusion_png(confusion)),
            (
                "experts",
                plot::utilisation_png(shares, &plot::row_shares(confusion)),
            ),
        ] {
            let path = dir.join(format!("{name}-{:06}.png", report.step));
            img.save(&path).map_err(|e| ModelError::Image {
                path: path.clone(),
                reason: e.to_string(),
            })?;
        }
    }
    Ok(())
}

fn save_checkpoint(
    out: &Path,
    step: usize,
    config: &ModelConfig,
    store: &ParamStore,
    stats: &ActionStats,
    optimizer: &AdamW,
    state: &TrainingState,
) -> Result<PathBuf> {
    let dir = out.join("checkpoints").join(format!("{step:06}"));
    checkpoint::save(&dir.join("pretrained_model"), config, store, stats)?;
    let training = dir.join("training_state");
    std::fs::create_dir_all(&training).map_err(|e| ModelError::io(&training, e))?;
    optimizer.save(&training.join("optimizer_state.safetensors"))?;
    let path = training.join("training_step.json");
    let text =
        serde_json::to_string_pretty(state).map_err(|e| ModelError::InvalidInput(e.to_string()))?;
    std::fs::write(&path, text).map_err(|e| ModelError::io(&path, e))?;
    // `last` names the newest checkpoint (a file, not a link, so it works on every filesystem).
    let last = out.join("checkpoints").join("last");
    std::fs::write(&last, format!("{step:06}\n")).map_err(|e| ModelError::io(&last, e))?;
    Ok(dir)
}

/// What a finished run reports.
#[derive(Debug, Clone, Serialize)]
pub struct TrainSummary {
    pub steps: usize,
    pub first_loss: Option<f32>,
    pub last_loss: Option<f32>,
    pub validation: Option<ValidationReport>,
    pub checkpoint: PathBuf,
    pub seconds: f64,
}

pub fn train(
    options: &TrainOptions,
    mut on_step: impl FnMut(&StepReport),
    mut on_validation: impl FnMut(&ValidationReport),
) -> Result<TrainSummary> {
    let started = Instant::now();
    let ds = Dataset::concat(
        options
            .datasets
            .iter()
            .map(|d| Dataset::open(d))
            .collect::<Result<Vec<_>>>()?,
    )?;
    let dataset_names: Vec<String> = options
        .datasets
        .iter()
        .map(|d| d.display().to_string())
        .collect();
    let mut config = options.config.clone();
    if let Some((h, w)) = ds.image_size() {
        // The model takes the dataset's resolution (LeRobot does not resize either).
        config.image_height = h;
        config.image_width = w;
    }
    config.validate()?;
    if options.batch == 0 || options.steps == 0 {
        return Err(ModelError::InvalidInput(
            "--steps and --batch must be positive".into(),
        ));
    }
    let mut rng = Rng::new(options.seed);
    let dev = Device::Cpu;
    let last = options.out.join("checkpoints").join("last");
    let (model, store, mut state, stats, mut optimizer) = if options.resume && last.exists() {
        let name = std::fs::read_to_string(&last).map_err(|e| ModelError::io(&last, e))?;
        let dir = options.out.join("checkpoints").join(name.trim());
        let loaded = checkpoint::load_for_training(&dir.join("pretrained_model"), &dev)?;
        let state_path = dir.join("training_state").join("training_step.json");
        let text =
            std::fs::read_to_string(&state_path).map_err(|e| ModelError::io(&state_path, e))?;
        let state: TrainingState =
            serde_json::from_str(&text).map_err(|e| ModelError::BadConfigFile {
                path: state_path,
                reason: e.to_string(),
            })?;
        let mut optimizer = AdamW::new(
            &loaded.store,
            options.lr,
            options.lr_backbone,
            options.weight_decay,
        );
        optimizer.load(
            &dir.join("training_state")
                .join("optimizer_state.safetensors"),
        )?;
        for (name, theirs, ours) in [
            (
                "the per-eye embedding",
                loaded.config.eye_embedding,
                options.config.eye_embedding,
            ),
            (
                "trained batch norm",
                loaded.config.train_batch_norm,
                options.config.train_batch_norm,
            ),
        ] {
            if theirs != ours {
                return Err(ModelError::InvalidInput(format!(
                    "the run in {} was trained {} {name}; resume it the same way",
                    options.out.display(),
                    if theirs { "with" } else { "without" }
                )));
            }
        }
        if loaded.config.chunk_size != options.config.chunk_size {
            return Err(ModelError::InvalidInput(format!(
                "the run in {} predicts chunks of {} steps; resume it with --chunk-size {}",
                options.out.display(),
                loaded.config.chunk_size,
                loaded.config.chunk_size
            )));
        }
        if !state.datasets.is_empty() && state.datasets.len() != dataset_names.len() {
            return Err(ModelError::InvalidInput(format!(
                "the run in {} was trained on {} dataset(s) ({}); resume it with the same --dataset list",
                options.out.display(),
                state.datasets.len(),
                state.datasets.join(", ")
            )));
        }
        if state.augment != options.augment {
            return Err(ModelError::InvalidInput(format!(
                "the run in {} was trained with --augment {}; resume it with the same",
                options.out.display(),
                state.augment.name()
            )));
        }
        rng = Rng::from_state(state.rng_state);
        config = loaded.config;
        (loaded.model, loaded.store, state, loaded.stats, optimizer)
    } else {
        let (train_eps, val_eps) = split_episodes(
            ds.episodes.len(),
            options.validation_fraction,
            options.episodes_fraction,
            &mut rng,
        )?;
        let stats = action_stats(&ds, &train_eps, config.action_dim);
        let (model, store) = ActModel::init(&config, options.seed, &dev)?;
        let optimizer = AdamW::new(
            &store,
            options.lr,
            options.lr_backbone,
            options.weight_decay,
        );
        let state = TrainingState {
            step: 0,
            train_episodes: train_eps,
            validation_episodes: val_eps,
            rng_state: 0,
            augment: options.augment,
            datasets: if dataset_names.len() > 1 {
                dataset_names.clone()
            } else {
                Vec::new()
            },
        };
        (model, store, state, stats, optimizer)
    };
    let train_frames = ds.frames_of(&state.train_episodes);
    let mut first_loss = None;
    let mut last_loss = None;
    let mut last_validation = None;
    let mut checkpoint_dir = options.out.clone();
    let window = Instant::now();
    let start_step = state.step;
    let mut step_log = StepLog::open(&options.out, start_step)?;
    while state.step < options.steps {
        let frames: Vec<usize> = (0..options.batch)
            .map(|_| train_frames[rng.below(train_frames.len())])
            .collect();
        // Drawn from the main stream only when augmenting, so a run without augmentation
        // samples exactly what it did before the option existed.
        let mut augment_rng =
            (options.augment == Augment::Photometric).then(|| Rng::new(rng.next_u64()));
        let batch = make_batch(&ds, &frames, &model, &stats, augment_rng.as_mut())?;
        let mut mode = Mode::training(rng.next_u64());
        let out = model.forward(&batch.left, &batch.right, Some(&batch.target), &mut mode)?;
        let losses = chunk_loss(&out, &batch.target, &config.loss_weights)?;
        let grads = losses.total.backward()?;
        let grad_norm = optimizer.step(&grads, options.grad_clip)?;
        state.step += 1;
        let total = losses.total.to_scalar::<f32>()?;
        first_loss.get_or_insert(total);
        last_loss = Some(total);
        let report = StepReport {
            step: state.step,
            total,
            action_l1: losses.action_l1,
            phase_ce: losses.phase_ce,
            gripper_bce: losses.gripper_bce,
            kl: losses.kl,
            grad_norm,
            steps_per_s: (state.step - start_step) as f64
                / window.elapsed().as_secs_f64().max(1e-9),
        };
        step_log.append(&report)?;
        on_step(&report);
        let finished = state.step == options.steps;
        if finished || (options.validate_every > 0 && state.step % options.validate_every == 0) {
            let snapshot = ActModel::snapshot(&config, &store)?;
            let report = validate(
                &snapshot,
                &ds,
                &state.validation_episodes,
                &stats,
                options.validation_frames,
                state.step,
            )?;
            write_validation(&options.out, &report)?;
            on_validation(&report);
            last_validation = Some(report);
        }
        if finished || (options.checkpoint_every > 0 && state.step % options.checkpoint_every == 0)
        {
            state.rng_state = rng.state();
            step_log.flush()?;
            checkpoint_dir = save_checkpoint(
                &options.out,
                state.step,
                &config,
                &store,
                &stats,
                &optimizer,
                &state,
            )?;
        }
    }
    Ok(TrainSummary {
        steps: state.step,
        first_loss,
        last_loss,
        validation: last_validation,
        checkpoint: checkpoint_dir.join("pretrained_model"),
        seconds: started.elapsed().as_secs_f64(),
    })
}

/// PhaseNet training: cross-entropy on each frame's phase label, same split rule and optimiser.
#[derive(Debug, Clone)]
pub struct PhaseNetTrainOptions {
    pub dataset: PathBuf,
    pub out: PathBuf,
    pub steps: usize,
    pub batch: usize,
    pub lr: f64,
    pub seed: u64,
    pub validate_every: usize,
}

#[derive(Debug, Clone, Serialize)]
pub struct PhaseNetReport {
    pub step: usize,
    pub accuracy: f64,
    pub confusion: [[u64; 5]; 5],
    pub frames: usize,
}

#[derive(Debug, Clone, Serialize)]
pub struct PhaseNetSummary {
    pub steps: usize,
    pub parameters: usize,
    pub validation: PhaseNetReport,
    pub weights: PathBuf,
    pub seconds: f64,
}

pub const PHASENET_WEIGHTS: &str = "phasenet.safetensors";
pub const PHASENET_CONFIG: &str = "phasenet.json";

fn phasenet_inputs(
    net: &crate::phasenet::PhaseNet,
    ds: &Dataset,
    frames: &[usize],
) -> Result<(Tensor, Tensor)> {
    let (mut ls, mut rs) = (Vec::new(), Vec::new());
    for &t in frames {
        let (l, r) = ds.images(t)?;
        ls.push(net.input(&l)?);
        rs.push(net.input(&r)?);
    }
    Ok((Tensor::cat(&ls, 0)?, Tensor::cat(&rs, 0)?))
}

fn phasenet_validate(
    net: &crate::phasenet::PhaseNet,
    ds: &Dataset,
    frames: &[usize],
    step: usize,
) -> Result<PhaseNetReport> {
    let mut confusion = [[0u64; 5]; 5];
    let mut correct = 0;
    for chunk in frames.chunks(32) {
        let (l, r) = phasenet_inputs(net, ds, chunk)?;
        let logits: Vec<Vec<f32>> = net.logits(&l, &r, false)?.to_vec2()?;
        for (row, &t) in logits.iter().zip(chunk) {
            let (truth, pred) = (usize::from(ds.phases[t]), crate::argmax(row));
            confusion[truth][pred] += 1;
            correct += usize::from(truth == pred);
        }
    }
    Ok(PhaseNetReport {
        step,
        accuracy: correct as f64 / frames.len().max(1) as f64,
        confusion,
        frames: frames.len(),
    })
}

pub fn train_phasenet(
    options: &PhaseNetTrainOptions,
    mut on_step: impl FnMut(usize, f32, f64),
    mut on_validation: impl FnMut(&PhaseNetReport),
) -> Result<PhaseNetSummary> {
    use crate::phasenet::{PhaseNet, PhaseNetConfig};
    let started = Instant::now();
    let ds = Dataset::open(&options.dataset)?;
    let mut rng = Rng::new(options.seed);
    let (train_eps, val_eps) = split_episodes(ds.episodes.len(), 0.1, 1.0, &mut rng)?;
    let (train_frames, val_frames) = (ds.frames_of(&train_eps), ds.frames_of(&val_eps));
    let config = PhaseNetConfig::default();
    let (net, store) = PhaseNet::init(&config, options.seed, &Device::Cpu)?;
    let mut optimizer = AdamW::new(&store, options.lr, options.lr, 1e-4);
    let window = Instant::now();
    let mut report = None;
    for step in 1..=options.steps {
        let batch: Vec<usize> = (0..options.batch)
            .map(|_| train_frames[rng.below(train_frames.len())])
            .collect();
        let (l, r) = phasenet_inputs(&net, &ds, &batch)?;
        let labels = Tensor::from_vec(
            batch
                .iter()
                .map(|&t| u32::from(ds.phases[t]))
                .collect::<Vec<_>>(),
            batch.len(),
            &Device::Cpu,
        )?;
        let log_probs =
            candle_nn::ops::log_softmax(&net.logits(&l, &r, true)?, candle_core::D::Minus1)?;
        let loss = log_probs
            .gather(&labels.unsqueeze(1)?, 1)?
            .neg()?
            .mean_all()?;
        let grads = loss.backward()?;
        optimizer.step(&grads, 10.0)?;
        on_step(
            step,
            loss.to_scalar::<f32>()?,
            step as f64 / window.elapsed().as_secs_f64().max(1e-9),
        );
        if step == options.steps
            || (options.validate_every > 0 && step % options.validate_every == 0)
        {
            let mut b = Builder::load(store.tensors(), &Device::Cpu);
            let snapshot = PhaseNet::build(&config, &mut b)?;
            let r = phasenet_validate(&snapshot, &ds, &val_frames, step)?;
            on_validation(&r);
            report = Some(r);
        }
    }
    std::fs::create_dir_all(&options.out).map_err(|e| ModelError::io(&options.out, e))?;
    let weights = options.out.join(PHASENET_WEIGHTS);
    candle_core::safetensors::save(&store.tensors(), &weights)?;
    let config_path = options.out.join(PHASENET_CONFIG);
    let text = serde_json::to_string_pretty(&config)
        .map_err(|e| ModelError::InvalidInput(e.to_string()))?;
    std::fs::write(&config_path, text).map_err(|e| ModelError::io(&config_path, e))?;
    let validation =
        report.ok_or_else(|| ModelError::InvalidInput("--steps must be positive".into()))?;
    Ok(PhaseNetSummary {
        steps: options.steps,
        parameters: store.trainable_count(),
        validation,
        weights,
        seconds: started.elapsed().as_secs_f64(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::{Preset, Variant};
    use crate::params::Init;

    fn dataset(dir: &Path) -> PathBuf {
        let root = dir.join("ds");
        crate::synthetic::write_dataset(&root, 4, 7, (64, 48), |_| {}).unwrap();
        root
    }

    #[test]
    fn optimiser_moments_keep_no_graph_of_the_step() {
        let mut b = Builder::init(1, &Device::Cpu);
        let w = b.param("model.w", &[2, 2], Init::StandardNormal).unwrap();
        let a = b.param("model.a", &[2, 2], Init::StandardNormal).unwrap();
        let store = b.finish().unwrap();
        let mut adam = AdamW::new(&store, 1e-3, 1e-3, 0.0);
        // `w` enters the product directly beside a tracked tensor, so candle's gradient of `w`
        // is itself tracked.
        let loss = w.mul(&(&a * 2.0).unwrap()).unwrap().sum_all().unwrap();
        let grads = loss.backward().unwrap();
        assert!(grads.get(&w).unwrap().track_op());
        adam.step(&grads, 10.0).unwrap();
        for moment in adam.m.values().chain(adam.v.values()) {
            assert!(!moment.track_op(), "a moment keeps the step's graph");
        }
    }

    fn options(ds: &Path, out: &Path, steps: usize) -> TrainOptions {
        TrainOptions {
            config: ModelConfig::preset(Preset::Tiny, Variant::MoeAct),
            datasets: vec![ds.to_owned()],
            out: out.to_owned(),
            steps,
            batch: 2,
            lr: 1e-3,
            lr_backbone: 1e-3,
            weight_decay: 1e-4,
            grad_clip: 10.0,
            seed: 5,
            episodes_fraction: 1.0,
            validation_fraction: 0.1,
            validate_every: 0,
            checkpoint_every: 3,
            validation_frames: 16,
            resume: false,
            augment: Augment::None,
        }
    }

    fn final_weights(out: &Path, step: usize) -> HashMap<String, Vec<f32>> {
        let path = out
            .join("checkpoints")
            .join(format!("{step:06}"))
            .join("pretrained_model")
            .join(checkpoint::MODEL_FILE);
        checkpoint::read_tensors(&path, &Device::Cpu)
            .unwrap()
            .into_iter()
            .map(|(k, t)| (k, t.flatten_all().unwrap().to_vec1().unwrap()))
            .collect()
    }

    #[test]
    fn training_lowers_the_loss_and_writes_reports() {
        let dir = tempfile::tempdir().unwrap();
        let ds = dataset(dir.path());
        let out = dir.path().join("run");
        let mut losses = Vec::new();
        let mut opts = options(&ds, &out, 40);
        opts.checkpoint_every = 0;
        let summary = train(&opts, |r| losses.push(r.total), |_| {}).unwrap();
        let head: f32 = losses[..5].iter().sum::<f32>() / 5.0;
        let tail: f32 = losses[35..].iter().sum::<f32>() / 5.0;
        assert!(tail < head, "loss went from {head} to {tail}");
        let v = summary.validation.unwrap();
        assert!(v.phase_accuracy.is_some() && v.confusion.is_some());
        assert!(out.join("validation/step-000040.json").is_file());
        assert!(out.join("validation/confusion-000040.png").is_file());
        assert!(out.join("validation/experts-000040.png").is_file());
        // The final checkpoint loads for inference.
        let loaded = checkpoint::load(&summary.checkpoint, &Device::Cpu).unwrap();
        assert_eq!(loaded.config.image_width, 64);
    }

    #[test]
    fn same_seed_same_weights_and_resume_continues_exactly() {
        let dir = tempfile::tempdir().unwrap();
        let ds = dataset(dir.path());
        let straight = dir.path().join("a");
        train(&options(&ds, &straight, 6), |_| {}, |_| {}).unwrap();
        let again = dir.path().join("b");
        train(&options(&ds, &again, 6), |_| {}, |_| {}).unwrap();
        assert_eq!(
            final_weights(&straight, 6),
            final_weights(&again, 6),
            "not deterministic for a seed"
        );

        let resumed = dir.path().join("c");
        train(&options(&ds, &resumed, 3), |_| {}, |_| {}).unwrap();
        let mut opts = options(&ds, &resumed, 6);
        opts.resume = true;
        let mut first_step = None;
        train(
            &opts,
            |r| {
                first_step.get_or_insert(r.step);
            },
            |_| {},
        )
        .unwrap();
        assert_eq!(
            first_step,
            Some(4),
            "resume starts after the last checkpoint"
        );
        assert_eq!(
            final_weights(&straight, 6),
            final_weights(&resumed, 6),
            "resume diverged"
        );
        // The step log has every step once, as the straight run's does.
        let log = read_step_log(&resumed.join("train_log.jsonl")).unwrap();
        assert_eq!(
            log.iter().map(|r| r.step).collect::<Vec<_>>(),
            (1..=6).collect::<Vec<_>>()
        );
        let straight_log = read_step_log(&straight.join("train_log.jsonl")).unwrap();
        let totals = |l: &[StepReport]| l.iter().map(|r| r.total).collect::<Vec<_>>();
        assert_eq!(totals(&log), totals(&straight_log));
    }

    #[test]
    fn a_torn_step_log_line_is_dropped_and_lines_past_the_checkpoint_are_rewritten() {
        let dir = tempfile::tempdir().unwrap();
        let ds = dataset(dir.path());
        let out = dir.path().join("run");
        train(&options(&ds, &out, 3), |_| {}, |_| {}).unwrap();
        // An interrupted run wrote steps 4 and 5 (and half of 6) after the step-3 checkpoint.
        let path = out.join("train_log.jsonl");
        let mut text = std::fs::read_to_string(&path).unwrap();
        let line = text.lines().last().unwrap().to_owned();
        for step in [4, 5] {
            text.push_str(&line.replace("\"step\":3", &format!("\"step\":{step}")));
            text.push('\n');
        }
        text.push_str("{\"step\":6,\"tot");
        std::fs::write(&path, &text).unwrap();
        assert_eq!(read_step_log(&path).unwrap().len(), 5);
        let mut opts = options(&ds, &out, 4);
        opts.resume = true;
        train(&opts, |_| {}, |_| {}).unwrap();
        let steps: Vec<usize> = read_step_log(&path)
            .unwrap()
            .iter()
            .map(|r| r.step)
            .collect();
        assert_eq!(steps, vec![1, 2, 3, 4]);
        // A bad line in the middle is an error naming its line.
        std::fs::write(&path, "{}\n{\"step\":2}\n").unwrap();
        let err = read_step_log(&path).unwrap_err().to_string();
        assert!(err.contains("line 1"), "{err}");
    }

    #[test]
    fn augmentation_changes_the_run_and_a_resume_must_keep_it() {
        let dir = tempfile::tempdir().unwrap();
        let ds = dataset(dir.path());
        let plain = dir.path().join("plain");
        train(&options(&ds, &plain, 3), |_| {}, |_| {}).unwrap();
        let augmented = dir.path().join("aug");
        let mut opts = options(&ds, &augmented, 3);
        opts.augment = Augment::Photometric;
        train(&opts, |_| {}, |_| {}).unwrap();
        assert_ne!(final_weights(&plain, 3), final_weights(&augmented, 3));
        // Augmented runs are deterministic too.
        let again = dir.path().join("aug2");
        opts.out = again.clone();
        train(&opts, |_| {}, |_| {}).unwrap();
        assert_eq!(final_weights(&augmented, 3), final_weights(&again, 3));
        let mut resume = options(&ds, &augmented, 4);
        resume.resume = true;
        let err = train(&resume, |_| {}, |_| {}).unwrap_err().to_string();
        assert!(err.contains("--augment photometric"), "{err}");
    }

    #[test]
    fn a_run_with_the_eye_embedding_saves_it_and_a_resume_must_keep_it() {
        let dir = tempfile::tempdir().unwrap();
        let ds = dataset(dir.path());
        let out = dir.path().join("eyes");
        let mut opts = options(&ds, &out, 3);
        opts.config.eye_embedding = true;
        let summary = train(&opts, |_| {}, |_| {}).unwrap();
        let loaded = checkpoint::load(&summary.checkpoint, &Device::Cpu).unwrap();
        assert!(loaded.config.eye_embedding);
        assert!(loaded.store.params().contains_key("model.eye_embed"));
        let mut resume = options(&ds, &out, 4);
        resume.resume = true;
        let err = train(&resume, |_| {}, |_| {}).unwrap_err().to_string();
        assert!(err.contains("with the per-eye embedding"), "{err}");
    }

    #[test]
    fn a_run_with_another_chunk_size_predicts_such_chunks_and_a_resume_must_keep_it() {
        let dir = tempfile::tempdir().unwrap();
        let ds = dataset(dir.path());
        let out = dir.path().join("chunk");
        let mut opts = options(&ds, &out, 3);
        let preset_chunk = opts.config.chunk_size;
        opts.config.chunk_size = preset_chunk + 2;
        let summary = train(&opts, |_| {}, |_| {}).unwrap();
        let loaded = checkpoint::load(&summary.checkpoint, &Device::Cpu).unwrap();
        assert_eq!(loaded.config.chunk_size, preset_chunk + 2);
        let mut resume = options(&ds, &out, 4);
        resume.resume = true;
        let err = train(&resume, |_| {}, |_| {}).unwrap_err().to_string();
        assert!(
            err.contains(&format!("--chunk-size {}", preset_chunk + 2)),
            "{err}"
        );
        resume.config.chunk_size = preset_chunk + 2;
        train(&resume, |_| {}, |_| {}).unwrap();
    }

    #[test]
    fn trained_batch_norm_keeps_its_statistics_in_the_checkpoint() {
        let dir = tempfile::tempdir().unwrap();
        let ds = dataset(dir.path());
        let out = dir.path().join("bn");
        let mut opts = options(&ds, &out, 3);
        opts.config.train_batch_norm = true;
        let summary = train(&opts, |_| {}, |_| {}).unwrap();
        let weights = final_weights(&out, 3);
        let mean = &weights["model.backbone.bn1.running_mean"];
        assert!(
            mean.iter().any(|m| m.abs() > 1e-4),
            "running mean unchanged: {mean:?}"
        );
        let gamma = &weights["model.backbone.layer1.0.bn1.weight"];
        assert!(
            gamma.iter().any(|g| (g - 1.0).abs() > 1e-6),
            "the norm's weight was not trained"
        );
        // The checkpoint loads for inference and predicts finite actions.
        let loaded = checkpoint::load(&summary.checkpoint, &Device::Cpu).unwrap();
        assert!(loaded.config.train_batch_norm);
        assert!(summary.validation.unwrap().action_l1.is_finite());
        let mut resume = options(&ds, &out, 4);
        resume.resume = true;
        let err = train(&resume, |_| {}, |_| {}).unwrap_err().to_string();
        assert!(err.contains("with trained batch norm"), "{err}");
        // Frozen (the default) leaves the norm at its initial values.
        let frozen = dir.path().join("frozen");
        train(&options(&ds, &frozen, 3), |_| {}, |_| {}).unwrap();
        let weights = final_weights(&frozen, 3);
        assert!(
            weights["model.backbone.bn1.running_mean"]
                .iter()
                .all(|m| *m == 0.0)
        );
    }

    #[test]
    fn several_datasets_train_as_one_and_a_resume_must_name_them_all() {
        let dir = tempfile::tempdir().unwrap();
        let a = dataset(dir.path());
        let b = dir.path().join("ds-b");
        crate::synthetic::write_dataset(&b, 3, 11, (64, 48), |_| {}).unwrap();
        let both =
            Dataset::concat(vec![Dataset::open(&a).unwrap(), Dataset::open(&b).unwrap()]).unwrap();
        let (one, other) = (Dataset::open(&a).unwrap(), Dataset::open(&b).unwrap());
        assert_eq!(
            both.episodes.len(),
            one.episodes.len() + other.episodes.len()
        );
        assert_eq!(both.len(), one.len() + other.len());
        // The second dataset's first frame, read through the union.
        let first_of_b = one.len();
        assert_eq!(both.images(first_of_b).unwrap(), other.images(0).unwrap());
        assert_eq!(both.episode_of[first_of_b], one.episodes.len());
        assert_eq!(both.phases[first_of_b..], other.phases[..]);
        // Different image sizes cannot be combined.
        let small = dir.path().join("ds-small");
        crate::synthetic::write_dataset(&small, 2, 3, (32, 24), |_| {}).unwrap();
        let err = Dataset::concat(vec![
            Dataset::open(&a).unwrap(),
            Dataset::open(&small).unwrap(),
        ])
        .unwrap_err()
        .to_string();
        assert!(err.contains("differ in image size"), "{err}");

        let out = dir.path().join("run");
        let mut opts = options(&a, &out, 3);
        opts.datasets.push(b.clone());
        train(&opts, |_| {}, |_| {}).unwrap();
        let mut resume = options(&a, &out, 4);
        resume.resume = true;
        let err = train(&resume, |_| {}, |_| {}).unwrap_err().to_string();
        assert!(err.contains("trained on 2 dataset(s)"), "{err}");
        resume.datasets.push(b);
        train(&resume, |_| {}, |_| {}).unwrap();
    }

    #[test]
    fn the_photometric_transform_is_bounded_and_treats_both_eyes_alike() {
        let identity = Photometric {
            gain: [1.0; 3],
            contrast: 1.0,
            saturation: 1.0,
            noise_sigma: 0.0,
        };
        let image: Vec<f32> = (0..3 * 64).map(|i| (i % 17) as f32 / 16.0).collect();
        let mut same = image.clone();
        identity.apply(&mut same, &mut Rng::new(1));
        for (a, b) in same.iter().zip(&image) {
            assert!((a - b).abs() < 1e-5);
        }
        let mut rng = Rng::new(3);
        let mut darkest = f32::MAX;
        for _ in 0..200 {
            let mut t = Photometric::draw(&mut rng);
            assert!(t.gain.iter().all(|g| (0.2..=1.7).contains(g)), "{t:?}");
            t.noise_sigma = 0.0;
            let (mut left, mut right) = (image.clone(), image.clone());
            t.apply(&mut left, &mut rng);
            t.apply(&mut right, &mut rng);
            assert_eq!(left, right, "the eyes got different transforms");
            assert!(left.iter().all(|v| (0.0..=1.0).contains(v)));
            darkest = darkest.min(left.iter().sum::<f32>() / left.len() as f32);
        }
        // Some draws darken the image to about a quarter (the low end of the brightness range).
        let mean = image.iter().sum::<f32>() / image.len() as f32;
        assert!(darkest < 0.4 * mean, "{darkest} vs {mean}");
        assert_eq!("photometric".parse::<Augment>(), Ok(Augment::Photometric));
        assert!("flip".parse::<Augment>().is_err());
    }

    #[test]
    fn bad_options_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        let ds = dataset(dir.path());
        let mut opts = options(&ds, &dir.path().join("x"), 2);
        opts.episodes_fraction = 0.0;
        assert!(
            train(&opts, |_| {}, |_| {})
                .unwrap_err()
                .to_string()
                .contains("episodes-fraction")
        );
        let err = train(
            &options(&dir.path().join("missing"), &dir.path().join("y"), 2),
            |_| {},
            |_| {},
        )
        .unwrap_err();
        assert!(err.to_string().contains("missing/meta/info.json"), "{err}");
    }

    #[test]
    fn episode_fraction_keeps_a_share_and_validation_is_disjoint() {
        let (train, val) = split_episodes(41, 0.1, 0.25, &mut Rng::new(1)).unwrap();
        assert_eq!(val.len(), 4);
        assert_eq!(train.len(), 10); // ceil(37 * 0.25)
        assert!(train.iter().all(|e| !val.contains(e)));
    }

    #[test]
    fn phasenet_trains_and_saves_loadable_weights() {
        let dir = tempfile::tempdir().unwrap();
        let ds = dataset(dir.path());
        let out = dir.path().join("pn");
        let opts = PhaseNetTrainOptions {
            dataset: ds,
            out: out.clone(),
            steps: 4,
            batch: 4,
            lr: 1e-3,
            seed: 1,
            validate_every: 0,
        };
        let summary = train_phasenet(&opts, |_, _, _| {}, |_| {}).unwrap();
        assert!(summary.parameters < 1_000_000);
        let net = crate::phasenet::PhaseNet::from_bytes(
            &std::fs::read(out.join(PHASENET_CONFIG)).unwrap(),
            &std::fs::read(out.join(PHASENET_WEIGHTS)).unwrap(),
        )
        .unwrap();
        let img = RgbImage::new(64, 48);
        assert!((net.predict(&img, &img).unwrap().iter().sum::<f32>() - 1.0).abs() < 1e-5);
        assert!(crate::phasenet::PhaseNet::from_bytes(b"{}", b"").is_err());
    }
}
