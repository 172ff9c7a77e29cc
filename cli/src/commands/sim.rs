//! The phantom's commands: `generate`, `sim render`, `sim bench`, `sim expert`.

use std::path::Path;
use std::time::Instant;

use anyhow::Context as _;
use surgmoe_runtime::generate::{GenerateOptions, LabelSource, Progress, generate, phase_names};
use surgmoe_sim::expert::{Expert, ExpertParams};
use surgmoe_sim::labels::Confusion;
use surgmoe_sim::render::{Renderer, occluded_fraction};
use surgmoe_sim::scene::{Condition, EpisodeSpec};
use surgmoe_sim::world::World;

use crate::commands::models::parse_resolution;

fn progress_line(p: Progress, started: Instant) {
    let width = 30;
    let done = (p.done * width / p.total.max(1)).min(width);
    let fresh = p.done - p.resumed;
    let elapsed = started.elapsed().as_secs_f64();
    let per_episode = if fresh > 0 {
        elapsed / fresh as f64
    } else {
        0.0
    };
    eprint!(
        "\r[{}{}] {}/{} episodes ({} resumed), {} frames, {} attempts, eta {:.0}s ",
        "#".repeat(done),
        ".".repeat(width - done),
        p.done,
        p.total,
        p.resumed,
        p.frames,
        p.attempts,
        per_episode * (p.total - p.done) as f64
    );
}

pub fn generate_dataset(
    episodes: usize,
    viewpoint: &str,
    out: &Path,
    seed: u64,
    resolution: &str,
    truth_labels: bool,
) -> anyhow::Result<()> {
    anyhow::ensure!(episodes > 0, "--episodes must be at least 1");
    let (width, height) = parse_resolution(resolution)?;
    let options = GenerateOptions {
        episodes,
        viewpoint: viewpoint.to_owned(),
        seed,
        width,
        height,
        labels: if truth_labels {
            LabelSource::Truth
        } else {
            LabelSource::Auto
        },
    };
    let started = Instant::now();
    let summary = generate(&options, out, |p| {
        progress_line(p, started);
        std::ops::ControlFlow::Continue(())
    })?;
    eprintln!();
    println!(
        "{}: {} episodes, {} frames, expert success {:.1} % of attempts, labeller agreement {:.2} % ({:.0} s, {})",
        out.display(),
        summary.episodes,
        summary.frames,
        100.0 * summary.expert_success_rate,
        100.0 * summary.label_agreement,
        started.elapsed().as_secs_f64(),
        summary.adapter
    );
    print_confusion(&summary.label_confusion);
    Ok(())
}

fn print_confusion(confusion: &Confusion) {
    let names = phase_names();
    println!("labeller confusion (rows: expert phase, columns: labeller):");
    for (name, row) in names.iter().zip(confusion) {
        let cells: Vec<String> = row.iter().map(|n| format!("{n:>7}")).collect();
        println!("  {name:<17}{}", cells.join(""));
    }
}

/// Runs the expert without noise to `frame` and writes the stereo pair side by side.
pub fn render(
    condition: &str,
    seed: u64,
    frame: usize,
    resolution: &str,
    out: &Path,
) -> anyhow::Result<()> {
    let condition: Condition = condition.parse()?;
    let (width, height) = parse_resolution(resolution)?;
    let spec = EpisodeSpec::evaluation(condition, 0, seed);
    let mut world = World::new(spec)?;
    let mut expert = Expert::new(ExpertParams::noiseless(), seed);
    for _ in 0..frame {
        if expert.done() {
            break;
        }
        let step = expert.act(&world);
        world.step(&step.executed);
    }
    let mut renderer = Renderer::new(width, height)?;
    let stereo = renderer.render(&world)?;
    stereo
        .side_by_side()
        .save(out)
        .with_context(|| format!("cannot write {}", out.display()))?;
    let mut report = serde_json::json!({
        "out": out.display().to_string(),
        "condition": condition.name(),
        "seed": seed,
        "frame": world.frame,
        "phase": expert.phase().name(),
        "bowel_coverage": stereo.coverage(surgmoe_sim::render::mesh::OBJECT_BOWEL),
        "adapter": renderer.adapter_name(),
    });
    if !world.spec.fat.is_empty() {
        let mut without = world.clone();
        without.spec.fat.clear();
        let clear = renderer.render(&without)?;
        report["occluded_bowel_fraction"] = occluded_fraction(&stereo, &clear).into();
    }
    println!("{report}");
    Ok(())
}

/// Physics steps per second, and stereo frames per second with physics and rendering.
pub fn bench(resolution: &str, frames: usize) -> anyhow::Result<()> {
    let (width, height) = parse_resolution(resolution)?;
    let frames = frames.max(10);
    let run = |mut renderer: Option<&mut Renderer>| -> anyhow::Result<(usize, f64)> {
        let mut stepped = 0;
        let started = Instant::now();
        let mut trial = 0;
        while stepped < frames {
            let mut world = World::new(EpisodeSpec::evaluation(Condition::Id, trial, 1))?;
            let mut expert = Expert::new(ExpertParams::default(), trial as u64);
            while stepped < frames && !expert.done() && expert.failure.is_none() {
                if let Some(r) = renderer.as_deref_mut() {
                    r.render(&world)?;
                }
                let step = expert.act(&world);
                world.step(&step.executed);
                stepped += 1;
            }
            trial += 1;
        }
        Ok((stepped, started.elapsed().as_secs_f64()))
    };
    let (physics_frames, physics_s) = run(None)?;
    let mut renderer = Renderer::new(width, height)?;
    renderer.render(&World::new(EpisodeSpec::evaluation(Condition::Id, 0, 1))?)?;
    let (rendered_frames, rendered_s) = run(Some(&mut renderer))?;
    let physics_rate = physics_frames as f64 / physics_s;
    let stereo_rate = rendered_frames as f64 / rendered_s;
    println!(
        "physics (bowel, arm, RCM, expert): {physics_rate:.0} control frames/s ({:.3} ms each)",
        1e3 / physics_rate
    );
    println!(
        "rendered stereo {width}x{height}x2 with physics: {stereo_rate:.0} frames/s ({:.2} ms each) on {}",
        1e3 / stereo_rate,
        renderer.adapter_name()
    );
    // A new roll-out builds its world on the servo thread: how long that takes, worst case.
    let mut build_ms: Vec<f64> = (0..50)
        .map(|trial| {
            let started = Instant::now();
            World::new(EpisodeSpec::evaluation(Condition::Id, trial, 1))
                .map(|_| started.elapsed().as_secs_f64() * 1e3)
        })
        .collect::<Result<_, _>>()?;
    build_ms.sort_by(f64::total_cmp);
    println!(
        "a new episode's world: median {:.2} ms, max {:.2} ms (50 trials)",
        build_ms[25], build_ms[49]
    );
    Ok(())
}

/// The scripted expert under the evaluation protocol, per condition.
pub fn expert(
    condition: &str,
    episodes: usize,
    seed: u64,
    json: Option<&Path>,
) -> anyhow::Result<()> {
    let conditions: Vec<Condition> = if condition == "all" {
        Condition::ALL.to_vec()
    } else {
        vec![condition.parse()?]
    };
    let mut reports = Vec::new();
    println!("condition          trials  reach  grasp  retract  maintain  end-to-end  labeller");
    for c in conditions {
        let report =
            surgmoe_sim::evaluate::evaluate_expert(c, episodes, seed, ExpertParams::default())?;
        let pct = |n| 100.0 * report.rate(n);
        println!(
            "{:<18} {:>6} {:>5.0}% {:>5.0}% {:>7.0}% {:>8.0}% {:>10.0}% {:>8.1}%",
            report.condition,
            report.trials,
            pct(report.reaching),
            pct(report.grasping),
            pct(report.retracting),
            pct(report.maintaining),
            pct(report.end_to_end),
            100.0 * report.label_agreement
        );
        reports.push(report);
    }
    if let [only] = reports.as_slice() {
        print_confusion(&only.label_confusion);
    }
    if let Some(path) = json {
        std::fs::write(path, serde_json::to_vec_pretty(&reports)?)
            .with_context(|| format!("cannot write {}", path.display()))?;
    }
    Ok(())
}
