//! LeRobotDataset v3.0: the reader and the writer (`meta/info.json`, `meta/stats.json`,
//! `meta/tasks.parquet`, `meta/episodes/chunk-000/file-000.parquet`,
//! `data/chunk-XXX/file-YYY.parquet`).
//!
//! Features: `observation.images.left` / `.right` (dtype image: a struct {bytes, path} with the PNG
//! or JPEG embedded), `action` (dx, dy, dz, gripper), `observation.state` (tip position in the
//! camera frame, gripper), `phase` (0..4), LeRobot's `timestamp`, `frame_index`, `episode_index`,
//! `index`, `task_index`, and any extra float vectors a writer declares (a recording's predicted
//! chunk, gripper and phase probabilities). Every problem with a directory names the file it is in.
//!
//! Both sides work in bounded memory: the writer stages an episode in batches of frames and
//! splits data files by size as LeRobot does; the reader keeps the per-frame numbers in memory
//! and reads images one row group at a time.

mod read;
mod write;

use std::collections::BTreeMap;
use std::path::Path;

use image::RgbImage;
use serde::{Deserialize, Serialize};
use serde_json::{Value, json};

use crate::error::{ModelError, Result};

pub use read::{Dataset, EpisodeMeta};
pub use write::{
    DatasetWriter, EncodedFrame, ExtraFeature, RecoveredEpisode, WriterOptions, encode_png,
};

pub const CODEBASE_VERSION: &str = "v3.0";
pub const LEFT: &str = "observation.images.left";
pub const RIGHT: &str = "observation.images.right";
pub const ACTION: &str = "action";
pub const STATE: &str = "observation.state";
pub const PHASE: &str = "phase";
pub const EPISODES_FILE: &str = "meta/episodes/chunk-000/file-000.parquet";
pub const TASKS_FILE: &str = "meta/tasks.parquet";
pub const INFO_FILE: &str = "meta/info.json";
pub const STATS_FILE: &str = "meta/stats.json";
/// Where the writer stages the episode it is recording (LeRobot reads `data/` only).
pub const STAGING_DIR: &str = ".staging";
/// Data files per chunk directory (LeRobot's `chunks_size`).
pub const CHUNKS_SIZE: usize = 1000;
/// (dx, dy, dz, gripper)
pub const ACTION_DIM: usize = 4;

/// A data file's path inside the dataset, as `info.json`'s `data_path` template names it.
pub fn data_file(chunk: usize, file: usize) -> String {
    format!("data/chunk-{chunk:03}/file-{file:03}.parquet")
}

fn bad(path: &Path, reason: impl Into<String>) -> ModelError {
    ModelError::Dataset {
        path: path.to_owned(),
        reason: reason.into(),
    }
}

/// One recorded frame.
#[derive(Debug, Clone)]
pub struct FrameRecord {
    pub left: RgbImage,
    pub right: RgbImage,
    /// Commanded tip delta in the camera frame (m) and gripper command (0 open, 1 closed).
    pub action: [f32; ACTION_DIM],
    /// Tip position in the camera frame (m) and gripper state; recorded, never fed to the policy.
    pub state: [f32; ACTION_DIM],
    pub phase: u8,
}

/// The parts of `meta/info.json` the reader needs.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct DatasetInfo {
    pub codebase_version: String,
    pub fps: u32,
    pub total_episodes: usize,
    pub total_frames: usize,
    #[serde(default)]
    pub total_tasks: usize,
    pub features: BTreeMap<String, Value>,
}

/// Per-feature statistics as in `meta/stats.json` (vectors; images per channel).
#[derive(Debug, Clone, Default)]
pub struct FeatureStats {
    pub mean: Vec<f64>,
    pub std: Vec<f64>,
    pub min: Vec<f64>,
    pub max: Vec<f64>,
    pub count: u64,
}

/// Running sums behind a [`FeatureStats`]; rebuilt from a saved one when a dataset is appended to.
#[derive(Debug, Clone, Default)]
struct Accumulator {
    sum: Vec<f64>,
    sum_sq: Vec<f64>,
    min: Vec<f64>,
    max: Vec<f64>,
    count: u64,
}

impl Accumulator {
    fn ensure(&mut self, n: usize) {
        if self.sum.is_empty() {
            (self.sum, self.sum_sq) = (vec![0.0; n], vec![0.0; n]);
            (self.min, self.max) = (vec![f64::INFINITY; n], vec![f64::NEG_INFINITY; n]);
        }
    }

    fn add(&mut self, values: &[f64]) {
        self.ensure(values.len());
        for (i, v) in values.iter().enumerate().take(self.sum.len()) {
            self.sum[i] += v;
            self.sum_sq[i] += v * v;
            self.min[i] = self.min[i].min(*v);
            self.max[i] = self.max[i].max(*v);
        }
        self.count += 1;
    }

    /// Per-channel mean, mean square and range of one image, in [0, 1].
    fn add_image(&mut self, image: &RgbImage) {
        let mut sum = [0f64; 3];
        let mut sum_sq = [0f64; 3];
        let mut min = [f64::INFINITY; 3];
        let mut max = [f64::NEG_INFINITY; 3];
        for px in image.pixels() {
            for c in 0..3 {
                let v = f64::from(px[c]) / 255.0;
                sum[c] += v;
                sum_sq[c] += v * v;
                min[c] = min[c].min(v);
                max[c] = max[c].max(v);
            }
        }
        let n = f64::from(image.width() * image.height()).max(1.0);
        self.ensure(3);
        for c in 0..3 {
            self.sum[c] += sum[c] / n;
            self.sum_sq[c] += sum_sq[c] / n;
            self.min[c] = self.min[c].min(min[c]);
            self.max[c] = self.max[c].max(max[c]);
        }
        self.count += 1;
    }

    fn merge(&mut self, other: &Accumulator) {
        if other.count == 0 {
            return;
        }
        self.ensure(other.sum.len());
        for i in 0..self.sum.len().min(other.sum.len()) {
            self.sum[i] += other.sum[i];
            self.sum_sq[i] += other.sum_sq[i];
            self.min[i] = self.min[i].min(other.min[i]);
            self.max[i] = self.max[i].max(other.max[i]);
        }
        self.count += other.count;
    }

    fn from_stats(stats: &FeatureStats) -> Accumulator {
        let n = stats.count as f64;
        Accumulator {
            sum: stats.mean.iter().map(|m| m * n).collect(),
            sum_sq: stats
                .mean
                .iter()
                .zip(&stats.std)
                .map(|(m, s)| (s * s + m * m) * n)
                .collect(),
            min: stats.min.clone(),
            max: stats.max.clone(),
            count: stats.count,
        }
    }

    fn finish(&self) -> FeatureStats {
        let n = (self.count as f64).max(1.0);
        let mean: Vec<f64> = self.sum.iter().map(|s| s / n).collect();
        let std = self
            .sum_sq
            .iter()
            .zip(&mean)
            .map(|(sq, m)| (sq / n - m * m).max(0.0).sqrt())
            .collect();
        FeatureStats {
            mean,
            std,
            min: self.min.clone(),
            max: self.max.clone(),
            count: self.count,
        }
    }
}

fn stats_json(stats: &FeatureStats, image: bool) -> Value {
    let wrap = |v: &[f64]| -> Value {
        if image {
            json!(v.iter().map(|x| json!([[x]])).collect::<Vec<_>>())
        } else {
            json!(v)
        }
    };
    json!({ "mean": wrap(&stats.mean), "std": wrap(&stats.std), "min": wrap(&stats.min), "max": wrap(&stats.max), "count": [stats.count] })
}

fn flatten_numbers(value: &Value, out: &mut Vec<f64>) {
    match value {
        Value::Array(items) => items.iter().for_each(|v| flatten_numbers(v, out)),
        Value::Number(n) => out.extend(n.as_f64()),
        _ => {}
    }
}

/// `meta/stats.json`, or nothing when the file is absent.
fn read_stats(root: &Path) -> Result<BTreeMap<String, FeatureStats>> {
    let mut stats = BTreeMap::new();
    let path = root.join(STATS_FILE);
    let Ok(text) = std::fs::read_to_string(&path) else {
        return Ok(stats);
    };
    let value: Value = serde_json::from_str(&text).map_err(|e| bad(&path, e.to_string()))?;
    if let Value::Object(map) = value {
        for (feature, s) in map {
            let get = |k: &str| {
                let mut v = Vec::new();
                flatten_numbers(&s[k], &mut v);
                v
            };
            let count = get("count").first().copied().unwrap_or(0.0) as u64;
            stats.insert(
                feature,
                FeatureStats {
                    mean: get("mean"),
                    std: get("std"),
                    min: get("min"),
                    max: get("max"),
                    count,
                },
            );
        }
    }
    Ok(stats)
}

fn read_info(root: &Path) -> Result<DatasetInfo> {
    let path = root.join(INFO_FILE);
    let text = std::fs::read_to_string(&path).map_err(|e| ModelError::io(&path, e))?;
    let info: DatasetInfo = serde_json::from_str(&text).map_err(|e| bad(&path, e.to_string()))?;
    if info.codebase_version != CODEBASE_VERSION {
        return Err(bad(
            &path,
            format!(
                "codebase_version {} is not {CODEBASE_VERSION}",
                info.codebase_version
            ),
        ));
    }
    Ok(info)
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    pub(crate) fn frames(episode: usize, len: usize) -> Vec<FrameRecord> {
        (0..len)
            .map(|t| {
                let shade = (t * 20 + episode * 7) as u8;
                FrameRecord {
                    left: RgbImage::from_pixel(8, 6, image::Rgb([shade, 10, 20])),
                    right: RgbImage::from_pixel(8, 6, image::Rgb([10, shade, 30])),
                    action: [
                        t as f32 * 0.001,
                        -0.002,
                        0.0005 * episode as f32,
                        f32::from(t > 2),
                    ],
                    state: [0.01, 0.02, 0.1 + t as f32 * 0.001, f32::from(t > 2)],
                    phase: (t * 5 / len) as u8,
                }
            })
            .collect()
    }
}
