//! `surgmoe models ...`, `surgmoe infer` and `surgmoe bench infer`.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context as _;
use candle_core::Device;
use surgmoe_models::act::ActModel;
use surgmoe_models::checkpoint::{self, ActionStats};
use surgmoe_models::config::{ModelConfig, Preset, Variant};
use surgmoe_models::policy::{Policy, read_image};

/// The paper's table 2 counts, for comparison in `models info`.
const PAPER_ACT_PARAMS: f64 = 52.0e6;
const PAPER_MOE_PARAMS: f64 = 53.3e6;

pub fn variant(act: bool) -> Variant {
    if act { Variant::Act } else { Variant::MoeAct }
}

pub fn preset_config(preset: &str, act: bool) -> anyhow::Result<ModelConfig> {
    Ok(ModelConfig::preset(Preset::parse(preset)?, variant(act)))
}

pub fn info(preset: &str, act: bool) -> anyhow::Result<()> {
    let config = preset_config(preset, act)?;
    let (_, store) = ActModel::init(&config, 0, &Device::Cpu)?;
    println!(
        "{} preset {}: D {}, {} heads, FF {}, {} encoder / {} decoder / {} VAE layers, latent {}, chunk {}, input 2x{}x{}",
        config.variant.name(),
        config.preset.name(),
        config.dim_model,
        config.n_heads,
        config.dim_feedforward,
        config.n_encoder_layers,
        config.n_decoder_layers,
        config.n_vae_encoder_layers,
        config.latent_dim,
        config.chunk_size,
        config.image_height,
        config.image_width
    );
    for (block, count) in store.count_by_block() {
        println!("  {block:<40} {count:>12}");
    }
    let total = store.trainable_count();
    println!("  {:<40} {total:>12}", "total (trainable)");
    let buffers: usize = store
        .buffers()
        .values()
        .map(candle_core::Tensor::elem_count)
        .sum();
    println!(
        "  {:<40} {buffers:>12}",
        "buffers (frozen BN, VAE position table)"
    );
    if config.preset == Preset::Paper {
        let paper = if act {
            PAPER_ACT_PARAMS
        } else {
            PAPER_MOE_PARAMS
        };
        println!(
            "  paper: {:.1} M; this model {:.2} M ({:+.2} %)",
            paper / 1e6,
            total as f64 / 1e6,
            (total as f64 / paper - 1.0) * 100.0
        );
    }
    Ok(())
}

pub fn init(
    preset: &str,
    act: bool,
    seed: u64,
    action_std_m: f32,
    out: &Path,
) -> anyhow::Result<()> {
    anyhow::ensure!(
        action_std_m.is_finite() && action_std_m > 0.0,
        "--action-std must be a positive number of metres"
    );
    let config = preset_config(preset, act)?;
    let (_, store) = ActModel::init(&config, seed, &Device::Cpu)?;
    let stats = ActionStats::zero_mean(config.action_dim, action_std_m);
    checkpoint::save(out, &config, &store, &stats)?;
    println!(
        "wrote a randomly initialised {} {} checkpoint ({} parameters, seed {seed}) to {}",
        config.preset.name(),
        config.variant.name(),
        store.trainable_count(),
        out.display()
    );
    Ok(())
}

pub fn infer(checkpoint_dir: &Path, left: &Path, right: &Path) -> anyhow::Result<()> {
    let policy = Policy::load(checkpoint_dir)?;
    let (left, right) = (read_image(left)?, read_image(right)?);
    let prediction = policy.predict(&left, &right)?;
    println!("{}", serde_json::to_string(&prediction)?);
    Ok(())
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    let index = ((sorted.len() as f64 - 1.0) * p).round() as usize;
    sorted[index.min(sorted.len() - 1)]
}

pub fn bench_infer(
    preset: &str,
    act: bool,
    checkpoint_dir: Option<PathBuf>,
    iterations: usize,
) -> anyhow::Result<()> {
    let policy = match checkpoint_dir {
        Some(dir) => Policy::load(&dir)?,
        None => {
            let config = preset_config(preset, act)?;
            let (_, store) = ActModel::init(&config, 0, &Device::Cpu)?;
            Policy::new(
                ActModel::snapshot(&config, &store)?,
                ActionStats::identity(config.action_dim),
            )?
        }
    };
    let config = policy.config().clone();
    let (w, h) = (config.image_width as u32, config.image_height as u32);
    let left = image::RgbImage::from_fn(w, h, |x, y| {
        image::Rgb([(x % 251) as u8, (y % 241) as u8, ((x + y) % 239) as u8])
    });
    let right = image::RgbImage::from_fn(w, h, |x, y| {
        image::Rgb([(y % 251) as u8, (x % 241) as u8, ((x * y) % 239) as u8])
    });
    for _ in 0..3 {
        policy
            .predict(&left, &right)
            .context("warm-up prediction failed")?;
    }
    let mut times = Vec::with_capacity(iterations);
    let started = Instant::now();
    for _ in 0..iterations.max(1) {
        let t = Instant::now();
        policy.predict(&left, &right)?;
        times.push(t.elapsed().as_secs_f64() * 1e3);
    }
    let wall = started.elapsed().as_secs_f64();
    times.sort_by(f64::total_cmp);
    let mean = times.iter().sum::<f64>() / times.len() as f64;
    let threads = std::thread::available_parallelism().map_or(1, std::num::NonZero::get);
    println!(
        "bench infer: {} {} 2x{}x{} chunk {}, {} iterations on {threads} threads",
        config.preset.name(),
        config.variant.name(),
        config.image_height,
        config.image_width,
        config.chunk_size,
        times.len()
    );
    println!(
        "  latency p50 {:.2} ms  p99 {:.2} ms  mean {mean:.2} ms  ->  {:.1} Hz (p50), {:.1} Hz (sustained)",
        percentile(&times, 0.5),
        percentile(&times, 0.99),
        1e3 / percentile(&times, 0.5),
        times.len() as f64 / wall
    );
    Ok(())
}

/// "128x96" -> (128, 96).
/// `--alpha`, `--gamma`, `--delta`, `--beta` over the preset's loss weights.
fn set_loss_weights(
    weights: &mut surgmoe_models::config::LossWeights,
    [alpha, gamma, delta, beta]: [Option<f64>; 4],
) -> anyhow::Result<()> {
    for (name, value, slot) in [
        ("--alpha", alpha, &mut weights.action_l1),
        ("--gamma", gamma, &mut weights.phase_ce),
        ("--delta", delta, &mut weights.gripper_bce),
        ("--beta", beta, &mut weights.kl),
    ] {
        if let Some(value) = value {
            anyhow::ensure!(
                value.is_finite() && value >= 0.0,
                "{name} must be a non-negative number, not {value}"
            );
            *slot = value;
        }
    }
    Ok(())
}

/// Largest image side a command accepts (a typo must not become a 40 GB allocation).
pub const MAX_SIDE: u32 = 4096;

pub fn parse_resolution(text: &str) -> anyhow::Result<(u32, u32)> {
    let parsed = text
        .split_once('x')
        .and_then(|(w, h)| Some((w.parse().ok()?, h.parse().ok()?)));
    match parsed {
        Some((w, h)) if (32..=MAX_SIDE).contains(&w) && (32..=MAX_SIDE).contains(&h) => Ok((w, h)),
        _ => anyhow::bail!("resolution {text:?} is not WxH with both sides in 32..={MAX_SIDE}"),
    }
}

pub fn synth_dataset(
    episodes: usize,
    out: &Path,
    seed: u64,
    resolution: &str,
) -> anyhow::Result<()> {
    let size = parse_resolution(resolution)?;
    surgmoe_models::synthetic::write_dataset(out, episodes, seed, size, |done| {
        eprint!("\rsynthetic episodes {done}/{episodes}");
    })?;
    eprintln!();
    dataset_info(out)
}

pub fn dataset_info(dir: &Path) -> anyhow::Result<()> {
    let ds = surgmoe_models::dataset::Dataset::open(dir)?;
    let mut counts = [0usize; surgmoe_shared::NUM_PHASES];
    for p in &ds.phases {
        counts[usize::from(*p)] += 1;
    }
    let (h, w) = ds.image_size().unwrap_or((0, 0));
    // Decoding the first and the last frame checks that the embedded images are really there.
    let ends = if ds.is_empty() {
        vec![]
    } else {
        vec![0, ds.len() - 1]
    };
    for i in ends {
        let (left, right) = ds.images(i)?;
        if left.dimensions() != (w as u32, h as u32) || right.dimensions() != left.dimensions() {
            anyhow::bail!(
                "frame {i}: images are {:?}, info.json declares {w}x{h}",
                left.dimensions()
            );
        }
    }
    println!(
        "{}: {} episodes, {} frames at {} fps, images {w}x{h}, frames per phase {counts:?}",
        dir.display(),
        ds.episodes.len(),
        ds.len(),
        ds.info.fps
    );
    Ok(())
}

pub fn train(args: &crate::TrainArgs) -> anyhow::Result<()> {
    use surgmoe_models::train::{TrainOptions, train as run};
    let mut config = preset_config(&args.preset, args.act)?;
    // The weights go into the run's config.json (and so into every checkpoint it writes).
    set_loss_weights(
        &mut config.loss_weights,
        [args.alpha, args.gamma, args.delta, args.beta],
    )?;
    config.eye_embedding = args.eye_embedding;
    config.train_batch_norm = args.train_batch_norm;
    if let Some(chunk_size) = args.chunk_size {
        let max = surgmoe_runtime::policy::MAX_CHUNK;
        anyhow::ensure!(
            (1..=max).contains(&chunk_size),
            "--chunk-size {chunk_size} is outside 1..={max} (the runtime executes chunks of at most {max} steps)"
        );
        config.chunk_size = chunk_size;
    }
    let options = TrainOptions {
        config,
        datasets: args.dataset.clone(),
        out: args.out.clone(),
        steps: args.steps,
        batch: args.batch,
        lr: args.lr,
        lr_backbone: args.lr_backbone,
        weight_decay: 1e-4,
        grad_clip: 10.0,
        seed: args.seed,
        episodes_fraction: args.episodes_fraction,
        validation_fraction: 0.1,
        validate_every: args.validate_every,
        checkpoint_every: args.checkpoint_every,
        validation_frames: args.validation_frames,
        resume: args.resume,
        augment: args.augment,
    };
    let steps = args.steps;
    let summary = run(
        &options,
        |r| {
            let width = 30;
            let done = (r.step * width / steps.max(1)).min(width);
            let eta = (steps - r.step.min(steps)) as f64 / r.steps_per_s.max(1e-9);
            let opt = |v: Option<f32>| v.map_or("-".to_owned(), |v| format!("{v:.3}"));
            eprint!(
                "\r[{}{}] {}/{steps} loss {:.3} (l1 {:.3} ce {} bce {:.3} kl {}) |g| {:.2}  {:.2} it/s  eta {:.0}s ",
                "#".repeat(done),
                ".".repeat(width - done),
                r.step,
                r.total,
                r.action_l1,
                opt(r.phase_ce),
                r.gripper_bce,
                opt(r.kl),
                r.grad_norm,
                r.steps_per_s,
                eta
            );
        },
        |v| {
            eprintln!();
            eprintln!(
                "validation at step {}: L1 {:.3} ({:.3} mm), phase accuracy {}, gripper accuracy {:.3}",
                v.step,
                v.action_l1,
                v.action_l1_mm,
                v.phase_accuracy
                    .map_or("-".to_owned(), |a| format!("{a:.3}")),
                v.gripper_accuracy
            );
        },
    )?;
    eprintln!();
    println!("{}", serde_json::to_string_pretty(&summary)?);
    Ok(())
}

pub fn train_phasenet(options: &surgmoe_models::train::PhaseNetTrainOptions) -> anyhow::Result<()> {
    let steps = options.steps;
    let summary = surgmoe_models::train::train_phasenet(
        options,
        |step, loss, rate| eprint!("\rphasenet {step}/{steps} loss {loss:.3}  {rate:.1} it/s "),
        |r| {
            eprintln!();
            eprintln!(
                "validation at step {}: phase accuracy {:.3} on {} frames",
                r.step, r.accuracy, r.frames
            );
        },
    )?;
    println!("{}", serde_json::to_string_pretty(&summary)?);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn loss_weights_come_from_the_flags_and_bad_ones_are_refused() {
        let mut weights = surgmoe_models::config::LossWeights::default();
        let kl = weights.kl;
        set_loss_weights(&mut weights, [Some(2.0), None, Some(0.5), None]).unwrap();
        assert_eq!(
            (weights.action_l1, weights.gripper_bce, weights.kl),
            (2.0, 0.5, kl)
        );
        for bad in [-1.0, f64::NAN, f64::INFINITY] {
            assert!(set_loss_weights(&mut weights, [None, None, None, Some(bad)]).is_err());
        }
        assert_eq!(weights.kl, kl, "a refused flag changes nothing");
    }

    #[test]
    fn resolutions_are_bounded_on_both_sides() {
        assert_eq!(parse_resolution("320x240").unwrap(), (320, 240));
        assert_eq!(parse_resolution("4096x32").unwrap(), (4096, 32));
        for bad in ["31x240", "320x4097", "100000x100000", "320", "x240", "-1x5"] {
            assert!(parse_resolution(bad).is_err(), "{bad}");
        }
    }
}
