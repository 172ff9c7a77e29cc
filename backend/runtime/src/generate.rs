//! `surgmoe generate`: demonstrations from the phantom's scripted expert, written as a
//! LeRobotDataset v3.0 directory.
//!
//! Episode slot k draws its scene from the seed; only successful demonstrations are kept, so a
//! slot retries with the next attempt's seed until the expert succeeds. Each finished slot is
//! staged under `OUT/.generate/` (written to a temporary name, then renamed), so an interrupted
//! run resumes where it stopped with the same options, and the result is identical to an
//! uninterrupted run. When every slot is done the dataset is assembled and the staging removed.

use std::fs;
use std::io::Read as _;
use std::ops::ControlFlow;
use std::path::{Path, PathBuf};

use image::RgbImage;
use serde::{Deserialize, Serialize};
use surgmoe_models::dataset::{DatasetWriter, FrameRecord, INFO_FILE};
use surgmoe_shared::Phase;
use surgmoe_sim::episode::{ExpertEpisode, run_expert};
use surgmoe_sim::expert::ExpertParams;
use surgmoe_sim::labels::{Confusion, add_confusion, diagonal_share};
use surgmoe_sim::render::{RenderError, Renderer};
use surgmoe_sim::scene::{EpisodeSpec, FPS, Viewpoint};
use surgmoe_sim::world::WorldError;

pub const TASK: &str =
    "Grasp the bowel where the surgeon points, then retract it and hold the tension";
const STAGING: &str = ".generate";
const MANIFEST: &str = "manifest.json";
/// Written last: a dataset with it is complete.
const REPORT: &str = "meta/generation.json";
/// Attempts per slot before generation gives up (the expert succeeds ~99 % of the time).
const MAX_ATTEMPTS: u32 = 50;

#[derive(Debug, thiserror::Error)]
pub enum GenerateError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error(transparent)]
    InvalidOption(#[from] surgmoe_sim::scene::UnknownName),
    #[error("{0} already holds a finished dataset")]
    AlreadyComplete(PathBuf),
    #[error(
        "{path} was started with other options ({found}); resume with the same options or use another directory"
    )]
    OptionsMismatch { path: PathBuf, found: String },
    #[error(
        "staged episode {path} is corrupt ({reason}); delete it and run again to regenerate it"
    )]
    CorruptStage { path: PathBuf, reason: String },
    #[error("interrupted after {done} of {total} episodes; run the same command again to resume")]
    Interrupted { done: usize, total: usize },
    #[error("slot {slot}: no successful demonstration in {MAX_ATTEMPTS} attempts")]
    NoSuccess { slot: usize },
    #[error(transparent)]
    Render(#[from] RenderError),
    #[error(transparent)]
    World(#[from] WorldError),
    #[error("cannot encode a frame: {0}")]
    Encode(String),
    #[error(transparent)]
    Dataset(#[from] surgmoe_models::error::ModelError),
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> GenerateError + '_ {
    move |source| GenerateError::Io {
        path: path.to_owned(),
        source,
    }
}

/// Which phase labels go into the dataset's `phase` column.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LabelSource {
    /// The paper's automatic labeller (gripper state + tip motion), as the real pipeline does.
    Auto,
    /// The expert's own phase (the simulator's ground truth).
    Truth,
}

#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct GenerateOptions {
    pub episodes: usize,
    pub viewpoint: String,
    pub seed: u64,
    pub width: u32,
    pub height: u32,
    pub labels: LabelSource,
}

/// What one staged slot records besides its frames.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct SlotSummary {
    pub slot: usize,
    pub attempts: u32,
    pub spec_seed: u64,
    pub frames: usize,
    pub label_agreement: f64,
    pub label_confusion: Confusion,
    /// Ground-truth phase per frame, one digit each.
    pub true_phases: String,
}

/// The report written to `meta/generation.json` and printed at the end.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct GenerateSummary {
    pub options: GenerateOptions,
    pub episodes: usize,
    pub frames: usize,
    pub attempts: u32,
    /// Share of attempted demonstrations that succeeded.
    pub expert_success_rate: f64,
    pub label_agreement: f64,
    pub label_confusion: Confusion,
    pub adapter: String,
    pub slots: Vec<SlotSummary>,
}

/// Progress after each slot.
#[derive(Debug, Clone, Copy)]
pub struct Progress {
    pub done: usize,
    pub total: usize,
    pub resumed: usize,
    pub frames: usize,
    pub attempts: u32,
}

/// The seed of slot `slot`'s attempt `attempt`.
pub fn attempt_seed(seed: u64, slot: usize, attempt: u32) -> u64 {
    let mut rng = surgmoe_shared::rng::Rng::new(
        seed ^ (slot as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ u64::from(attempt) << 48,
    );
    rng.next_u64()
}

struct StagedFrame {
    action: [f32; 4],
    state: [f32; 4],
    phase: u8,
    left_png: Vec<u8>,
    right_png: Vec<u8>,
}

#[derive(Serialize, Deserialize)]
struct StagedHeader {
    actions: Vec<[f32; 4]>,
    states: Vec<[f32; 4]>,
    phases: Vec<u8>,
    png_lengths: Vec<(usize, usize)>,
}

fn png(image: &RgbImage) -> Result<Vec<u8>, GenerateError> {
    let mut bytes = Vec::new();
    image
        .write_to(
            &mut std::io::Cursor::new(&mut bytes),
            image::ImageFormat::Png,
        )
        .map_err(|e| GenerateError::Encode(e.to_string()))?;
    Ok(bytes)
}

fn write_atomically(path: &Path, bytes: &[u8]) -> Result<(), GenerateError> {
    let tmp = path.with_extension("tmp");
    fs::write(&tmp, bytes).map_err(io(&tmp))?;
    fs::rename(&tmp, path).map_err(io(path))
}

fn stage_path(staging: &Path, slot: usize, extension: &str) -> PathBuf {
    staging.join(format!("episode-{slot:06}.{extension}"))
}

fn write_stage(path: &Path, frames: &[StagedFrame]) -> Result<(), GenerateError> {
    let header = StagedHeader {
        actions: frames.iter().map(|f| f.action).collect(),
        states: frames.iter().map(|f| f.state).collect(),
        phases: frames.iter().map(|f| f.phase).collect(),
        png_lengths: frames
            .iter()
            .map(|f| (f.left_png.len(), f.right_png.len()))
            .collect(),
    };
    let header = serde_json::to_vec(&header).map_err(|e| GenerateError::Encode(e.to_string()))?;
    let mut bytes = Vec::with_capacity(header.len() + 8);
    bytes.extend_from_slice(&(header.len() as u64).to_le_bytes());
    bytes.extend_from_slice(&header);
    for f in frames {
        bytes.extend_from_slice(&f.left_png);
        bytes.extend_from_slice(&f.right_png);
    }
    write_atomically(path, &bytes)
}

fn read_stage(path: &Path) -> Result<Vec<FrameRecord>, GenerateError> {
    let corrupt = |reason: String| GenerateError::CorruptStage {
        path: path.to_owned(),
        reason,
    };
    let mut bytes = Vec::new();
    fs::File::open(path)
        .and_then(|mut f| f.read_to_end(&mut bytes))
        .map_err(io(path))?;
    let header_len = bytes
        .get(..8)
        .map(|b| u64::from_le_bytes(b.try_into().unwrap_or([0; 8])) as usize)
        .ok_or_else(|| corrupt("shorter than its header length".into()))?;
    let header: StagedHeader = bytes
        .get(8..8 + header_len)
        .ok_or_else(|| corrupt("truncated header".into()))
        .and_then(|h| serde_json::from_slice(h).map_err(|e| corrupt(e.to_string())))?;
    let n = header.phases.len();
    if header.actions.len() != n || header.states.len() != n || header.png_lengths.len() != n {
        return Err(corrupt("column lengths differ".into()));
    }
    let mut offset = 8 + header_len;
    let mut take = |len: usize| -> Result<RgbImage, GenerateError> {
        let slice = bytes
            .get(offset..offset + len)
            .ok_or_else(|| corrupt("truncated image data".into()))?;
        offset += len;
        image::load_from_memory_with_format(slice, image::ImageFormat::Png)
            .map(|i| i.to_rgb8())
            .map_err(|e| corrupt(e.to_string()))
    };
    let mut frames = Vec::with_capacity(n);
    for i in 0..n {
        let (l, r) = header.png_lengths[i];
        let left = take(l)?;
        let right = take(r)?;
        frames.push(FrameRecord {
            left,
            right,
            action: header.actions[i],
            state: header.states[i],
            phase: header.phases[i],
        });
    }
    Ok(frames)
}

fn to_f32(v: [f64; 4]) -> [f32; 4] {
    v.map(|x| x as f32)
}

/// Runs slot `slot`: physics-only attempts until the expert succeeds, then the same attempt
/// again with the renderer (the world is deterministic, so the rendered run is the accepted one).
fn run_slot(
    options: &GenerateOptions,
    viewpoint: Viewpoint,
    renderer: &mut Renderer,
    slot: usize,
) -> Result<(Vec<StagedFrame>, SlotSummary), GenerateError> {
    let params = ExpertParams::default();
    for attempt in 0..MAX_ATTEMPTS {
        let spec_seed = attempt_seed(options.seed, slot, attempt);
        let spec = EpisodeSpec::training(viewpoint, spec_seed);
        let dry = run_expert::<GenerateError>(spec.clone(), params, |_| Ok(()))?;
        if !dry.accepted() {
            continue;
        }
        let mut images = Vec::with_capacity(dry.frames.len());
        let episode: ExpertEpisode = run_expert::<GenerateError>(spec, params, |world| {
            let frame = renderer.render(world)?;
            images.push((png(&frame.left)?, png(&frame.right)?));
            Ok(())
        })?;
        let frames = episode
            .frames
            .iter()
            .zip(images)
            .map(|(f, (left_png, right_png))| StagedFrame {
                action: to_f32(f.action),
                state: to_f32(f.state),
                phase: match options.labels {
                    LabelSource::Auto => f.label.id(),
                    LabelSource::Truth => f.phase.id(),
                },
                left_png,
                right_png,
            })
            .collect();
        let summary = SlotSummary {
            slot,
            attempts: attempt + 1,
            spec_seed,
            frames: episode.frames.len(),
            label_agreement: episode.label_agreement,
            label_confusion: episode.label_confusion,
            true_phases: episode
                .frames
                .iter()
                .map(|f| char::from(b'0' + f.phase.id()))
                .collect(),
        };
        return Ok((frames, summary));
    }
    Err(GenerateError::NoSuccess { slot })
}

/// Generates (or resumes generating) the dataset in `out`. `progress` is told after every slot
/// and may stop the run (what is staged stays; the next run resumes from it).
pub fn generate(
    options: &GenerateOptions,
    out: &Path,
    mut progress: impl FnMut(Progress) -> ControlFlow<()>,
) -> Result<GenerateSummary, GenerateError> {
    let viewpoint: Viewpoint = options.viewpoint.parse()?;
    if out.join(REPORT).exists() {
        return Err(GenerateError::AlreadyComplete(out.to_owned()));
    }
    if out.join(INFO_FILE).exists() && !out.join(STAGING).exists() {
        // A dataset some other tool wrote: never touched.
        return Err(GenerateError::AlreadyComplete(out.to_owned()));
    }
    let staging = out.join(STAGING);
    fs::create_dir_all(&staging).map_err(io(&staging))?;
    let manifest = staging.join(MANIFEST);
    if manifest.exists() {
        let text = fs::read_to_string(&manifest).map_err(io(&manifest))?;
        let found: GenerateOptions =
            serde_json::from_str(&text).map_err(|e| GenerateError::CorruptStage {
                path: manifest.clone(),
                reason: e.to_string(),
            })?;
        if &found != options {
            return Err(GenerateError::OptionsMismatch {
                path: out.to_owned(),
                found: text.trim().to_owned(),
            });
        }
    } else {
        let text =
            serde_json::to_vec_pretty(options).map_err(|e| GenerateError::Encode(e.to_string()))?;
        write_atomically(&manifest, &text)?;
    }

    let mut renderer = Renderer::new(options.width, options.height)?;
    let mut slots = Vec::with_capacity(options.episodes);
    let mut resumed = 0;
    let mut frames = 0;
    let mut attempts = 0;
    for slot in 0..options.episodes {
        let data = stage_path(&staging, slot, "bin");
        let meta = stage_path(&staging, slot, "json");
        let summary = if data.exists() && meta.exists() {
            resumed += 1;
            let text = fs::read_to_string(&meta).map_err(io(&meta))?;
            serde_json::from_str::<SlotSummary>(&text).map_err(|e| GenerateError::CorruptStage {
                path: meta.clone(),
                reason: e.to_string(),
            })?
        } else {
            let (staged, summary) = run_slot(options, viewpoint, &mut renderer, slot)?;
            write_stage(&data, &staged)?;
            let text =
                serde_json::to_vec(&summary).map_err(|e| GenerateError::Encode(e.to_string()))?;
            write_atomically(&meta, &text)?;
            summary
        };
        frames += summary.frames;
        attempts += summary.attempts;
        slots.push(summary);
        let report = Progress {
            done: slot + 1,
            total: options.episodes,
            resumed,
            frames,
            attempts,
        };
        if progress(report).is_break() && slot + 1 < options.episodes {
            return Err(GenerateError::Interrupted {
                done: slot + 1,
                total: options.episodes,
            });
        }
    }

    // Assembly, one staged episode in memory at a time. An assembly that was interrupted starts
    // over from the staged episodes (they are removed only once the report is written).
    for partial in ["data", "meta"] {
        let dir = out.join(partial);
        if dir.exists() {
            fs::remove_dir_all(&dir).map_err(io(&dir))?;
        }
    }
    let _ = fs::remove_dir_all(out.join(surgmoe_models::dataset::STAGING_DIR));
    let mut writer = DatasetWriter::create(out, FPS, TASK)?;
    for slot in 0..options.episodes {
        writer.add_episode(&read_stage(&stage_path(&staging, slot, "bin"))?)?;
    }
    let mut confusion = [[0u64; 5]; 5];
    for s in &slots {
        add_confusion(&mut confusion, &s.label_confusion);
    }
    let summary = GenerateSummary {
        options: options.clone(),
        episodes: options.episodes,
        frames,
        attempts,
        expert_success_rate: options.episodes as f64 / f64::from(attempts.max(1)),
        label_agreement: diagonal_share(&confusion),
        label_confusion: confusion,
        adapter: renderer.adapter_name().to_owned(),
        slots,
    };
    let root = writer.finish()?;
    let report = root.join(REPORT);
    let text =
        serde_json::to_vec_pretty(&summary).map_err(|e| GenerateError::Encode(e.to_string()))?;
    write_atomically(&report, &text)?;
    fs::remove_dir_all(&staging).map_err(io(&staging))?;
    Ok(summary)
}

/// Names of the phases in confusion-matrix order, for reports.
pub fn phase_names() -> [&'static str; 5] {
    Phase::ALL.map(Phase::name)
}
