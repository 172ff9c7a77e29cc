//! `surgmoe eval` through the real binary: the expert reproduces `sim expert` through the loop,
//! resume and shard merge give the summary of one uninterrupted run, `eval verify` finds a
//! recorded trial the loop does not give, a checkpoint's trials do not
//! depend on the thread count, and bad input is one clear line.
#![allow(
    clippy::unwrap_used,
    reason = "test helpers fail the test on setup errors"
)]

mod common;

use std::path::Path;
use std::process::Command;

use common::{stdout, surgmoe};

fn eval(out: &Path, extra: &[&str]) -> String {
    let mut args = vec!["eval", "--out", out.to_str().unwrap()];
    args.extend_from_slice(extra);
    stdout(&surgmoe(&args))
}

fn summary(dir: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(dir.join("summary.json")).unwrap()).unwrap()
}

#[test]
fn the_expert_through_the_loop_succeeds_and_resume_and_merge_reproduce_one_run() {
    let dir = tempfile::tempdir().unwrap();
    let whole = dir.path().join("whole");
    let text = eval(
        &whole,
        &["--policy", "expert", "--condition", "id", "--trials", "20"],
    );
    assert!(text.contains("| end_to_end |"), "{text}");
    let s = summary(&whole);
    let e2e = &s["end_to_end"];
    assert_eq!(e2e["trials"], 20);
    assert!(e2e["rate"].as_f64().unwrap() >= 0.95, "{s}");
    let [lo, hi] = [
        e2e["wilson95"][0].as_f64().unwrap(),
        e2e["wilson95"][1].as_f64().unwrap(),
    ];
    assert!(lo < e2e["rate"].as_f64().unwrap() && hi <= 1.0);
    for key in ["reaching", "grasping", "retracting", "maintaining"] {
        assert_eq!(s[key]["trials"], 20, "{key}");
    }
    let lines = std::fs::read_to_string(whole.join("trials.jsonl")).unwrap();
    assert_eq!(lines.lines().count(), 20);
    // The phase estimate against the true phase, summed over the trials: mostly diagonal.
    let confusion: Vec<Vec<u64>> = serde_json::from_value(s["phase_confusion"].clone()).unwrap();
    let total: u64 = confusion.iter().flatten().sum();
    let diagonal: u64 = (0..5).map(|i| confusion[i][i]).sum();
    assert!(total > 20 * 100, "{confusion:?}");
    assert!(diagonal as f64 > 0.9 * total as f64, "{confusion:?}");
    let figures = dir.path().join("figures");
    stdout(&surgmoe(&[
        "plot",
        "gate",
        "--eval",
        whole.to_str().unwrap(),
        "--out-dir",
        figures.to_str().unwrap(),
    ]));
    assert!(figures.join("confusion.png").is_file() && figures.join("experts.png").is_file());

    // Interrupted after 7 trials with a torn eighth line, then resumed.
    let resumed = dir.path().join("resumed");
    std::fs::create_dir(&resumed).unwrap();
    std::fs::copy(whole.join("run.json"), resumed.join("run.json")).unwrap();
    let mut partial: String = lines.lines().take(7).map(|l| format!("{l}\n")).collect();
    partial.push_str(&lines.lines().nth(7).unwrap()[..40]);
    std::fs::write(resumed.join("trials.jsonl"), partial).unwrap();
    eval(&resumed, &["--policy", "expert", "--trials", "20"]);
    let bytes = |d: &Path| std::fs::read(d.join("summary.json")).unwrap();
    assert_eq!(
        bytes(&resumed),
        bytes(&whole),
        "resume gives the same summary"
    );

    // Three shards, merged.
    let mut shards = Vec::new();
    for i in 0..3 {
        let shard = dir.path().join(format!("shard{i}"));
        eval(
            &shard,
            &[
                "--policy",
                "expert",
                "--trials",
                "20",
                "--shard",
                &format!("{i}/3"),
            ],
        );
        shards.push(shard);
    }
    let merged = dir.path().join("merged");
    let mut args = vec!["eval", "merge"];
    args.extend(shards.iter().map(|p| p.to_str().unwrap()));
    args.extend(["--out", merged.to_str().unwrap()]);
    stdout(&surgmoe(&args));
    assert_eq!(
        bytes(&merged),
        bytes(&whole),
        "merge gives the same summary"
    );
    // A missing shard is named.
    let out = surgmoe(&[
        "eval",
        "merge",
        shards[0].to_str().unwrap(),
        "--out",
        dir.path().join("bad").to_str().unwrap(),
    ]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("are missing"));

    // The first trials of a long run equal a short run with the same seed.
    let short = dir.path().join("short");
    eval(&short, &["--policy", "expert", "--trials", "5"]);
    let short_lines = std::fs::read_to_string(short.join("trials.jsonl")).unwrap();
    let strip = |line: &str| {
        let mut v: serde_json::Value = serde_json::from_str(line).unwrap();
        v["inference_hz"] = serde_json::Value::Null;
        v
    };
    for (a, b) in short_lines.lines().zip(lines.lines()) {
        assert_eq!(strip(a), strip(b));
    }

    // `eval verify` reruns recorded trials; an outcome the loop does not give fails it, named.
    let (w, sh) = (whole.to_str().unwrap(), short.to_str().unwrap());
    let text = stdout(&surgmoe(&["eval", "verify", w, sh, "--trials", "3"]));
    assert_eq!(
        text.matches("trials 0, 1, 2 reproduce").count(),
        2,
        "{text}"
    );
    let tampered: String = short_lines
        .lines()
        .enumerate()
        .map(|(i, l)| {
            let mut v: serde_json::Value = serde_json::from_str(l).unwrap();
            if i == 2 {
                v["end_cause"] = "operator_abort".into();
            }
            format!("{v}\n")
        })
        .collect();
    std::fs::write(short.join("trials.jsonl"), tampered).unwrap();
    let output = surgmoe(&["eval", "verify", w, sh, "--trials", "3"]);
    assert!(!output.status.success());
    let text = String::from_utf8_lossy(&output.stdout);
    assert!(
        text.contains("trial 2 end_cause: recorded operator_abort"),
        "{text}"
    );
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(stderr.contains("1 of 2 runs do not reproduce"), "{stderr}");
    assert_eq!(stderr.trim().lines().count(), 1, "{stderr}");

    // Compare prints both tests; a run against itself is not different.
    let text = stdout(&surgmoe(&[
        "eval",
        "compare",
        whole.to_str().unwrap(),
        merged.to_str().unwrap(),
        "--json",
    ]));
    assert!(
        text.contains("Fisher p") && text.contains("McNemar p"),
        "{text}"
    );
    assert!(text.contains("\"mcnemar_p\": 1.0"), "{text}");
    assert!(
        !text.contains("Holm across"),
        "one pair has no family: {text}"
    );

    // Two pairs (as two conditions would be) add Holm's correction of the end-to-end tests;
    // an odd number of directories is not a list of pairs.
    let (w, m) = (whole.to_str().unwrap(), merged.to_str().unwrap());
    let text = stdout(&surgmoe(&["eval", "compare", w, m, m, w, "--json"]));
    assert!(text.contains("Holm across the 2 pairs"), "{text}");
    assert!(text.contains("\"fisher_holm\": 1.0"), "{text}");
    let output = surgmoe(&["eval", "compare", w, m, w]);
    assert!(!output.status.success());
    assert!(
        String::from_utf8_lossy(&output.stderr).contains("pairs of evaluation directories"),
        "{}",
        String::from_utf8_lossy(&output.stderr)
    );
}

#[test]
fn a_checkpoints_trials_do_not_depend_on_the_thread_count() {
    let dir = tempfile::tempdir().unwrap();
    let checkpoint = dir.path().join("tiny");
    stdout(&surgmoe(&[
        "models",
        "init",
        "--preset",
        "tiny",
        "--seed",
        "5",
        "--action-std",
        "0.0003",
        "--out",
        checkpoint.to_str().unwrap(),
    ]));
    let run = |threads: &str, out: &Path| {
        let output = Command::new(env!("CARGO_BIN_EXE_surgmoe"))
            .args([
                "eval",
                "--policy",
                checkpoint.to_str().unwrap(),
                "--trials",
                "1",
            ])
            .args(["--out", out.to_str().unwrap()])
            .env("RAYON_NUM_THREADS", threads)
            .env("RUST_LOG", "warn")
            .output()
            .unwrap();
        stdout(&output);
        std::fs::read_to_string(out.join("trials.jsonl"))
            .unwrap()
            .lines()
            .map(|l| {
                let mut v: serde_json::Value = serde_json::from_str(l).unwrap();
                v["inference_hz"] = serde_json::Value::Null;
                v
            })
            .collect::<Vec<_>>()
    };
    let one = run("1", &dir.path().join("one"));
    let two = run("2", &dir.path().join("two"));
    assert_eq!(one.len(), 1);
    assert!(
        one.iter().all(|t| t["frames"].as_u64().unwrap() > 30),
        "long enough to mean something: {one:?}"
    );
    assert_eq!(one, two);

    // The same trial kept as a recording: every frame, the policy's outputs, the outcome.
    let recorded = dir.path().join("recorded");
    let record = |trials: &str| {
        surgmoe(&[
            "eval",
            "record",
            "--policy",
            checkpoint.to_str().unwrap(),
            "--trials",
            trials,
            "--out",
            recorded.to_str().unwrap(),
        ])
    };
    let text = stdout(&record("0"));
    assert!(text.contains("episode 0: trial 0"), "{text}");
    let dataset = surgmoe_models::dataset::Dataset::open(&recorded).unwrap();
    assert_eq!(dataset.episodes.len(), 1);
    let (from, to) = dataset.episodes[0];
    assert_eq!((to - from) as u64, one[0]["frames"].as_u64().unwrap());
    assert!(dataset.info.features.contains_key("policy.phase_probs"));
    let notes: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(recorded.join("meta/surgmoe/episode-000000.json")).unwrap(),
    )
    .unwrap();
    assert!(
        notes["end_reason"]
            .as_str()
            .unwrap()
            .starts_with("eval trial 0 (id, seed 7)"),
        "{notes}"
    );
    assert_eq!(notes["end_state"], one[0]["end_state"]);
    // The camera's geometry, so that review draws the recorded chunks over the picture.
    assert!(
        notes["left_eye"]["hfov_rad"]
            .as_f64()
            .is_some_and(|h| h > 0.0),
        "{notes}"
    );
    // Whether the task succeeded is kept beside how the roll-out ended (/review shows a failed
    // trial as `task failed`, not `completed`).
    assert_eq!(
        notes["task_success"], one[0]["success"]["end_to_end"],
        "{notes}"
    );
    // A second call appends; a bad trial list is refused and adds nothing.
    stdout(&record("0"));
    let output = record("0,x");
    assert!(!output.status.success());
    assert!(String::from_utf8_lossy(&output.stderr).contains("\"x\" is not a trial number"));
    assert_eq!(
        surgmoe_models::dataset::Dataset::open(&recorded)
            .unwrap()
            .episodes
            .len(),
        2
    );
}

#[test]
fn bad_eval_input_is_one_clear_line() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("e");
    for (args, expected) in [
        (
            vec!["--policy", "expert", "--condition", "mars"],
            "unknown condition",
        ),
        (vec!["--policy", "expert", "--shard", "3/3"], "--shard"),
        (vec!["--policy", "expert", "--trials", "0"], "at least 1"),
        (
            vec!["--policy", "/no/such/checkpoint"],
            "not a checkpoint directory",
        ),
        (
            vec!["--policy", "expert", "--approval-phases", "lunch"],
            "unknown phase",
        ),
        (
            vec!["--policy", "expert", "--ensemble-coeff", "2"],
            "not within [-1, 1]",
        ),
    ] {
        let mut full = vec!["eval", "--out", out.to_str().unwrap()];
        full.extend(args);
        let output = surgmoe(&full);
        assert!(!output.status.success(), "{full:?}");
        let stderr = String::from_utf8_lossy(&output.stderr);
        assert!(stderr.contains(expected), "{full:?}: {stderr}");
        assert_eq!(stderr.trim().lines().count(), 1, "{stderr}");
    }
    // A negative ensembling coefficient (the newest predictions first) is a run of its own.
    let newest = dir.path().join("newest");
    let text = eval(
        &newest,
        &[
            "--policy",
            "expert",
            "--trials",
            "1",
            "--ensemble-coeff",
            "-0.1",
        ],
    );
    assert!(text.contains("ensembling coefficient -0.1"), "{text}");
    assert_eq!(summary(&newest)["ensemble_coeff"], -0.1);
    // `eval verify` of what is no evaluation, or one checkpoint for several runs.
    let nowhere = dir.path().join("nowhere");
    std::fs::create_dir(&nowhere).unwrap();
    let n = nowhere.to_str().unwrap();
    for (args, expected) in [
        (vec!["eval", "verify", n], "no run.json"),
        (
            vec!["eval", "verify", n, n, "--policy", "/no/such/checkpoint"],
            "give one directory",
        ),
    ] {
        let output = surgmoe(&args);
        assert!(!output.status.success(), "{args:?}");
        let stderr = String::from_utf8_lossy(&output.stderr);
        assert!(stderr.contains(expected), "{args:?}: {stderr}");
        assert_eq!(stderr.trim().lines().count(), 1, "{stderr}");
    }
    // A directory of another run is refused, not overwritten.
    stdout(&surgmoe(&[
        "eval",
        "--out",
        out.to_str().unwrap(),
        "--policy",
        "expert",
        "--trials",
        "1",
    ]));
    let output = surgmoe(&[
        "eval",
        "--out",
        out.to_str().unwrap(),
        "--policy",
        "expert",
        "--trials",
        "1",
        "--seed",
        "99",
    ]);
    assert!(String::from_utf8_lossy(&output.stderr).contains("holds another evaluation"));
    // A corrupt trial line (not the last) is named, and nothing is lost.
    let lines = std::fs::read_to_string(out.join("trials.jsonl")).unwrap();
    std::fs::write(out.join("trials.jsonl"), format!("{{not json\n{lines}")).unwrap();
    let output = surgmoe(&[
        "eval",
        "--out",
        out.to_str().unwrap(),
        "--policy",
        "expert",
        "--trials",
        "2",
    ]);
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(stderr.contains("line 1"), "{stderr}");
    assert!(
        std::fs::read_to_string(out.join("trials.jsonl"))
            .unwrap()
            .contains(lines.trim())
    );
}
