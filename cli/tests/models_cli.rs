//! `surgmoe models info|init`, `surgmoe infer` on real files, and their errors.
#![allow(
    clippy::unwrap_used,
    reason = "test helpers fail the test on setup errors"
)]

use std::path::Path;
mod common;

use common::{stdout, surgmoe};
use std::process::Output;

fn total(text: &str) -> f64 {
    let line = text
        .lines()
        .find(|l| l.contains("total (trainable)"))
        .unwrap();
    line.split_whitespace().last().unwrap().parse().unwrap()
}

#[test]
fn paper_preset_parameter_counts_are_within_two_percent_of_the_paper() {
    let moe = total(&stdout(&surgmoe(&["models", "info", "--preset", "paper"])));
    let act = total(&stdout(&surgmoe(&[
        "models", "info", "--preset", "paper", "--act",
    ])));
    assert!((moe / 53.3e6 - 1.0).abs() < 0.02, "ACT+MoE {moe}");
    assert!((act / 52.0e6 - 1.0).abs() < 0.02, "ACT {act}");
    // LeRobot's own ACT at the same sizes (vision only, action 4) has exactly this many.
    assert_eq!(act, 51_587_460.0);
}

/// `surgmoe infer` on a checkpoint and a stereo pair.
fn infer(checkpoint: &str, left: &Path, right: &Path) -> Output {
    surgmoe(&[
        "infer",
        "--checkpoint",
        checkpoint,
        "--left",
        &left.to_string_lossy(),
        "--right",
        &right.to_string_lossy(),
    ])
}

fn write_png(path: &Path, width: u32, height: u32, seed: u8) {
    let img = image::RgbImage::from_fn(width, height, |x, y| {
        image::Rgb([
            (x as u8).wrapping_mul(seed),
            (y as u8).wrapping_add(seed),
            seed,
        ])
    });
    img.save(path).unwrap();
}

#[test]
fn init_then_infer_prints_a_full_prediction() {
    let dir = tempfile::tempdir().unwrap();
    let ckpt = dir.path().join("ckpt");
    let ckpt_s = ckpt.to_string_lossy().into_owned();
    let out = stdout(&surgmoe(&[
        "models", "init", "--preset", "tiny", "--seed", "3", "--out", &ckpt_s,
    ]));
    assert!(out.contains("tiny moe_act"), "{out}");
    for file in [
        "config.json",
        "model.safetensors",
        "policy_preprocessor_step_3_normalizer_processor.safetensors",
    ] {
        assert!(ckpt.join(file).is_file(), "{file}");
    }
    let (left, right) = (dir.path().join("l.png"), dir.path().join("r.png"));
    write_png(&left, 64, 64, 3);
    write_png(&right, 64, 64, 7);
    let json = stdout(&infer(&ckpt_s, &left, &right));
    let value: serde_json::Value = serde_json::from_str(json.trim()).unwrap();
    assert_eq!(value["actions"].as_array().unwrap().len(), 5);
    assert_eq!(value["actions"][0].as_array().unwrap().len(), 3);
    assert_eq!(value["gripper"].as_array().unwrap().len(), 5);
    let phases = value["phases"].as_array().unwrap();
    assert_eq!(phases.len(), 5);
    let sum: f64 = phases[0]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| p.as_f64().unwrap())
        .sum();
    assert!((sum - 1.0).abs() < 1e-4);
    assert!(value["latency_ms"].as_f64().unwrap() > 0.0);
    assert_eq!(value["model"], "moe_act");

    // Wrong image size: refused with the sizes named.
    let small = dir.path().join("small.png");
    write_png(&small, 32, 40, 1);
    let output = infer(&ckpt_s, &small, &right);
    assert!(!output.status.success());
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(stderr.contains("left image is 32x40"), "{stderr}");

    // A truncated model file: one line naming the file.
    let model = ckpt.join("model.safetensors");
    let bytes = std::fs::read(&model).unwrap();
    std::fs::write(&model, &bytes[..100]).unwrap();
    let output = infer(&ckpt_s, &left, &right);
    assert!(!output.status.success());
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(stderr.starts_with("surgmoe: error: "), "{stderr}");
    assert!(stderr.contains("model.safetensors"), "{stderr}");
    assert_eq!(stderr.trim().lines().count(), 1, "{stderr}");

    // Not an image at all (with the checkpoint intact again).
    std::fs::write(&model, &bytes).unwrap();
    std::fs::write(&left, b"not a png").unwrap();
    let output = infer(&ckpt_s, &left, &right);
    assert!(!output.status.success());
    assert!(String::from_utf8_lossy(&output.stderr).contains("l.png"));
}

#[test]
fn synth_dataset_then_train_then_infer_with_the_trained_checkpoint() {
    let dir = tempfile::tempdir().unwrap();
    let ds = dir.path().join("ds");
    let ds_s = ds.to_string_lossy().into_owned();
    let info = stdout(&surgmoe(&[
        "dataset",
        "synth",
        "--episodes",
        "3",
        "--out",
        &ds_s,
        "--resolution",
        "64x48",
    ]));
    assert!(info.contains("3 episodes"), "{info}");
    assert!(info.contains("images 64x48"), "{info}");
    // Never overwrites an existing dataset.
    let again = surgmoe(&["dataset", "synth", "--episodes", "3", "--out", &ds_s]);
    assert!(!again.status.success());

    let run = dir.path().join("run");
    let output = surgmoe(&[
        "train",
        "--preset",
        "tiny",
        "--dataset",
        &ds_s,
        "--out",
        &run.to_string_lossy(),
        "--steps",
        "3",
        "--batch",
        "2",
        "--validate-every",
        "0",
        "--checkpoint-every",
        "0",
        "--validation-frames",
        "8",
    ]);
    let summary: serde_json::Value = serde_json::from_str(&stdout(&output)).unwrap();
    assert_eq!(summary["steps"], 3);
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(stderr.contains("3/3 loss"), "progress bar: {stderr}");
    assert!(stderr.contains("validation at step 3"), "{stderr}");
    let checkpoint = summary["checkpoint"].as_str().unwrap().to_owned();
    assert!(Path::new(&checkpoint).join("model.safetensors").is_file());
    assert_eq!(
        std::fs::read_to_string(run.join("checkpoints/last"))
            .unwrap()
            .trim(),
        "000003"
    );
    assert_eq!(
        std::fs::read_to_string(run.join("train_log.jsonl"))
            .unwrap()
            .lines()
            .count(),
        3
    );

    // The run's figures redraw from what it wrote.
    let figures = dir.path().join("figures");
    let figures_s = figures.to_string_lossy().into_owned();
    let run_s = run.to_string_lossy().into_owned();
    stdout(&surgmoe(&[
        "plot",
        "training",
        "--run",
        &format!("tiny={run_s}"),
        "--out-dir",
        &figures_s,
    ]));
    stdout(&surgmoe(&[
        "plot",
        "gate",
        "--validation",
        &run.join("validation/step-000003.json").to_string_lossy(),
        "--out-dir",
        &figures_s,
    ]));
    for name in [
        "training-action-l1.png",
        "training-phase-accuracy.png",
        "training-gripper.png",
        "training-loss.png",
        "confusion.png",
        "experts.png",
    ] {
        let img = image::open(figures.join(name)).unwrap();
        assert!(img.width() >= 200, "{name}");
    }
    // Saliency overlays for one episode, into the dataset where /review finds them.
    let listing = stdout(&surgmoe(&[
        "saliency",
        "--checkpoint",
        &checkpoint,
        "--dataset",
        &ds_s,
        "--episode",
        "1",
    ]));
    let index_path = ds.join("meta/surgmoe/saliency/episode-000001/saliency.json");
    assert!(listing.contains("saliency.json"), "{listing}");
    let index: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&index_path).unwrap()).unwrap();
    let frames = index["frames"].as_array().unwrap();
    assert!(!frames.is_empty());
    for f in frames {
        let png = index_path.with_file_name(f["image"].as_str().unwrap());
        assert!(image::open(png).unwrap().width() > 64);
        assert!(f["gate_phase"].is_string(), "MoE-ACT has a gate: {f}");
    }
    let output = surgmoe(&[
        "saliency",
        "--checkpoint",
        &checkpoint,
        "--dataset",
        &ds_s,
        "--episode",
        "9",
    ]);
    assert!(!output.status.success());
    assert!(String::from_utf8_lossy(&output.stderr).contains("there is no episode 9"));

    let output = surgmoe(&["plot", "training", "--run", &run_s, "--out-dir", &figures_s]);
    assert!(!output.status.success());
    assert!(String::from_utf8_lossy(&output.stderr).contains("expected LABEL=VALUE"));
    let output = surgmoe(&[
        "train",
        "--dataset",
        &ds_s,
        "--out",
        &run_s,
        "--augment",
        "flip",
    ]);
    assert!(!output.status.success());
    assert!(String::from_utf8_lossy(&output.stderr).contains("none, photometric"));
    // A chunk the runtime cannot execute is refused before anything is written.
    let chunked = dir.path().join("chunked");
    for chunk in ["0", "101"] {
        let output = surgmoe(&[
            "train",
            "--preset",
            "tiny",
            "--dataset",
            &ds_s,
            "--out",
            &chunked.to_string_lossy(),
            "--chunk-size",
            chunk,
        ]);
        assert!(!output.status.success());
        let stderr = String::from_utf8_lossy(&output.stderr);
        assert!(stderr.contains("outside 1..=100"), "{stderr}");
        assert!(!chunked.exists());
    }

    let (left, right) = (dir.path().join("l.png"), dir.path().join("r.png"));
    write_png(&left, 64, 48, 2);
    write_png(&right, 64, 48, 5);
    let json = stdout(&infer(&checkpoint, &left, &right));
    let value: serde_json::Value = serde_json::from_str(json.trim()).unwrap();
    assert_eq!(value["actions"].as_array().unwrap().len(), 5);

    // A directory that is not a dataset: one line naming the file.
    let output = surgmoe(&[
        "train",
        "--preset",
        "tiny",
        "--dataset",
        &dir.path().to_string_lossy(),
        "--out",
        &run.to_string_lossy(),
    ]);
    assert!(!output.status.success());
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(
        stderr.contains("meta/info.json") && stderr.trim().lines().count() == 1,
        "{stderr}"
    );
}

#[test]
fn the_data_scaling_figure_draws_from_eval_summaries_and_names_a_missing_one() {
    let dir = tempfile::tempdir().unwrap();
    let shipped = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../docs/results/moe-act-small-id"
    );
    let out = dir.path().join("scaling.png");
    let text = stdout(&surgmoe(&[
        "plot",
        "scaling",
        "--point",
        &format!("1={shipped}"),
        "--reference",
        "paper=0.25:0.45,0.5:0.6,1:0.85",
        "--out",
        &out.to_string_lossy(),
    ]));
    assert!(
        text.contains("MoE-ACT (phantom) 1: 67/100 end to end"),
        "{text}"
    );
    assert_eq!(image::open(&out).unwrap().width(), 640);
    // A second measured series (ACT on the same shares) beside the first.
    let act = shipped.replace("moe-act-small-id", "act-small-id");
    let text = stdout(&surgmoe(&[
        "plot",
        "scaling",
        "--point",
        &format!("1={shipped}"),
        "--series",
        &format!("ACT (phantom)=1:{act}"),
        "--out",
        &out.to_string_lossy(),
    ]));
    assert!(
        text.contains("ACT (phantom) 1: 41/100 end to end"),
        "{text}"
    );
    let output = surgmoe(&[
        "plot",
        "scaling",
        "--series",
        &format!("ACT=1={act}"),
        "--out",
        &out.to_string_lossy(),
    ]);
    assert!(
        String::from_utf8_lossy(&output.stderr).contains("FRACTION:EVAL_DIR pairs"),
        "{}",
        String::from_utf8_lossy(&output.stderr)
    );
    let missing = dir.path().join("nothing");
    let output = surgmoe(&[
        "plot",
        "scaling",
        "--point",
        &format!("0.5={}", missing.display()),
        "--out",
        &out.to_string_lossy(),
    ]);
    assert!(!output.status.success());
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(
        stderr.contains("summary.json") && stderr.contains("finished eval directory"),
        "{stderr}"
    );
    let output = surgmoe(&["plot", "scaling", "--point", "2=x", "--out", "y.png"]);
    assert!(String::from_utf8_lossy(&output.stderr).contains("must be in (0, 1]"));
}
