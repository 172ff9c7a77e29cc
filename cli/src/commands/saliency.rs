//! `surgmoe saliency`: AblationCAM overlays (`surgmoe_models::saliency`) for frames of a recorded
//! or generated episode, one PNG per frame and an index, `saliency.json`, that `/review` reads.

use std::path::PathBuf;

use anyhow::{Context as _, bail};
use surgmoe_models::checkpoint;
use surgmoe_models::dataset::Dataset;
use surgmoe_models::saliency::{
    INDEX_FILE, SaliencyFrame, SaliencyIndex, ablation_cam, default_dir, frame_tensors,
    stereo_overlay,
};
use surgmoe_shared::Phase;

#[derive(Debug, clap::Args)]
pub(crate) struct SaliencyArgs {
    /// A checkpoint directory (MoE-ACT or ACT).
    #[arg(long)]
    pub(crate) checkpoint: PathBuf,
    /// A LeRobot dataset directory (`surgmoe generate` output or a server's --record-dir).
    #[arg(long)]
    pub(crate) dataset: PathBuf,
    /// Episode index in the dataset.
    #[arg(long)]
    pub(crate) episode: usize,
    /// Frames of the episode (0-based, comma-separated), or `auto`: the middle frame of each
    /// labelled phase, so there is one overlay per phase.
    #[arg(long, default_value = "auto")]
    pub(crate) frames: String,
    /// Output directory [default: DATASET/meta/surgmoe/saliency/episode-NNNNNN, where the
    /// review page finds it].
    #[arg(long)]
    pub(crate) out: Option<PathBuf>,
    /// Upscaling of the overlays (the phantom's frames are 128 x 96).
    #[arg(long, default_value_t = 3)]
    pub(crate) scale: u32,
}

fn phase_name(id: u8) -> String {
    Phase::from_id(i64::from(id)).map_or_else(|_| format!("phase {id}"), |p| p.name().to_owned())
}

/// The frames to explain: a list, or the middle frame of each labelled phase.
fn choose_frames(spec: &str, phases: &[u8]) -> anyhow::Result<Vec<usize>> {
    if spec == "auto" {
        let mut frames = Vec::new();
        for phase in 0..5u8 {
            let of_phase: Vec<usize> = (0..phases.len()).filter(|&i| phases[i] == phase).collect();
            if let Some(&middle) = of_phase.get(of_phase.len() / 2) {
                frames.push(middle);
            }
        }
        frames.sort_unstable();
        return Ok(frames);
    }
    let mut frames = Vec::new();
    for part in spec.split(',') {
        let frame: usize = part
            .trim()
            .parse()
            .with_context(|| format!("--frames: {part:?} is not a frame index"))?;
        if frame >= phases.len() {
            bail!(
                "--frames: frame {frame} is past the episode's end ({} frames)",
                phases.len()
            );
        }
        frames.push(frame);
    }
    Ok(frames)
}

pub(crate) fn saliency(args: &SaliencyArgs) -> anyhow::Result<()> {
    if !(1..=8).contains(&args.scale) {
        bail!("--scale must be 1..=8");
    }
    let loaded = checkpoint::load(&args.checkpoint, &candle_core::Device::Cpu)
        .with_context(|| format!("loading the checkpoint {}", args.checkpoint.display()))?;
    let ds = Dataset::open(&args.dataset)
        .with_context(|| format!("opening the dataset {}", args.dataset.display()))?;
    let Some(&(start, end)) = ds.episodes.get(args.episode) else {
        bail!(
            "the dataset has {} episodes; there is no episode {}",
            ds.episodes.len(),
            args.episode
        );
    };
    let frames = choose_frames(&args.frames, &ds.phases[start..end])?;
    let out = args
        .out
        .clone()
        .unwrap_or_else(|| default_dir(&args.dataset, args.episode));
    std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
    let mut index = SaliencyIndex {
        checkpoint: args.checkpoint.display().to_string(),
        episode: args.episode,
        grid: (0, 0),
        frames: Vec::new(),
    };
    for frame in frames {
        let (left, right) = ds.images(start + frame)?;
        let (l, r) = frame_tensors(&loaded.model, &left, &right)?;
        let map = ablation_cam(&loaded.model, &l, &r).with_context(|| format!("frame {frame}"))?;
        let label_phase = phase_name(ds.phases[start + frame]);
        let gate_phase = map
            .gate_probs
            .and_then(|p| Phase::argmax(&p))
            .map(|p| p.name().to_owned());
        let caption = format!(
            "frame {frame}  label: {label_phase}  gate: {}",
            gate_phase.as_deref().unwrap_or("- (ACT)")
        );
        let image = format!("frame-{frame:06}.png");
        let path = out.join(&image);
        stereo_overlay(&left, &right, &map, &caption, args.scale)
            .save(&path)
            .with_context(|| format!("writing {}", path.display()))?;
        println!("{caption}: {}", path.display());
        index.grid = map.grid;
        index.frames.push(SaliencyFrame {
            frame,
            label_phase,
            gate_phase,
            gate_probs: map.gate_probs,
            score: map.score,
            image,
            left: map.left,
            right: map.right,
        });
    }
    let path = out.join(INDEX_FILE);
    std::fs::write(&path, serde_json::to_vec_pretty(&index)?)
        .with_context(|| format!("writing {}", path.display()))?;
    println!("wrote {}", path.display());
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn auto_takes_the_middle_of_each_labelled_phase() {
        let phases = [0, 0, 0, 1, 1, 3, 3, 3, 3, 4];
        assert_eq!(choose_frames("auto", &phases).unwrap(), vec![1, 4, 7, 9]);
        assert_eq!(choose_frames("2, 0", &phases).unwrap(), vec![2, 0]);
        let err = choose_frames("10", &phases).unwrap_err().to_string();
        assert!(err.contains("past the episode's end (10 frames)"), "{err}");
        assert!(choose_frames("x", &phases).is_err());
    }
}
