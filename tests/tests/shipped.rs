//! The shipped checkpoints are what their checksums say, load, and reproduce the first trials of
//! their shipped evaluation (the evaluation is deterministic: same seed, same trials).

use std::path::Path;

use anyhow::{Context as _, ensure};
use serde_json::Value;
use sha2::{Digest as _, Sha256};

fn verify_sums(dir: &Path) -> anyhow::Result<usize> {
    let sums = std::fs::read_to_string(dir.join("SHA256SUMS")).context("SHA256SUMS")?;
    let mut files = 0;
    for line in sums.lines().filter(|l| !l.trim().is_empty()) {
        let (hash, name) = line.split_once("  ").context("a `HASH  FILE` line")?;
        let bytes = std::fs::read(dir.join(name)).with_context(|| name.to_owned())?;
        let actual: String = Sha256::digest(&bytes)
            .iter()
            .map(|b| format!("{b:02x}"))
            .collect();
        ensure!(
            actual == hash,
            "{name}: sha256 {actual}, SHA256SUMS says {hash}"
        );
        files += 1;
    }
    Ok(files)
}

fn trials(path: &Path) -> anyhow::Result<Vec<Value>> {
    let mut rows: Vec<Value> = std::fs::read_to_string(path)?
        .lines()
        .map(serde_json::from_str)
        .collect::<Result<_, _>>()?;
    rows.sort_by_key(|r| r["trial"].as_u64());
    Ok(rows)
}

#[test]
fn the_shipped_moe_act_matches_its_sums_and_reproduces_its_first_trials() -> anyhow::Result<()> {
    let root = surgmoe_e2e::repo_root();
    let checkpoint = root.join("models/pretrained/moe-act-small");
    assert_eq!(
        verify_sums(&checkpoint)?,
        6,
        "every file of the checkpoint is summed"
    );
    assert_eq!(
        verify_sums(&root.join("models/pretrained/act-small"))?,
        6,
        "every file of the ACT checkpoint is summed"
    );
    assert_eq!(
        verify_sums(&root.join("models/pretrained/phasenet"))?,
        2,
        "PhaseNet's config and weights are summed"
    );

    let shipped = root.join("docs/results/moe-act-small-id");
    let command = std::fs::read_to_string(shipped.join("command.txt"))?;
    ensure!(
        command.contains("--policy models/pretrained/moe-act-small")
            && command.contains("--condition id")
            && command.contains("--seed 7"),
        "{command}"
    );
    let recorded = trials(&shipped.join("trials.jsonl"))?;
    ensure!(recorded.len() == 100, "{} trials shipped", recorded.len());

    // The same command with fewer trials gives the same first trials.
    let out = tempfile::tempdir()?;
    let output = std::process::Command::new(surgmoe_e2e::surgmoe_binary()?)
        .current_dir(&root)
        .args([
            "eval",
            "--policy",
            "models/pretrained/moe-act-small",
            "--condition",
            "id",
            "--trials",
            "2",
            "--seed",
            "7",
            "--out",
        ])
        .arg(out.path())
        .output()?;
    ensure!(
        output.status.success(),
        "{}",
        String::from_utf8_lossy(&output.stderr)
    );
    let again = trials(&out.path().join("trials.jsonl"))?;
    ensure!(again.len() == 2);
    for (new, old) in again.iter().zip(&recorded) {
        for field in [
            "trial",
            "combination",
            "success",
            "frames",
            "end_cause",
            "end_state",
        ] {
            assert_eq!(new[field], old[field], "trial {}: {field}", old["trial"]);
        }
        for stage in ["reaching", "grasping", "retracting", "maintaining"] {
            let (a, b) = (&new["time_to_s"][stage], &old["time_to_s"][stage]);
            match (a.as_f64(), b.as_f64()) {
                (Some(a), Some(b)) => assert!((a - b).abs() < 1e-6, "{stage}: {a} vs {b}"),
                _ => assert_eq!(a, b, "{stage}"),
            }
        }
    }
    Ok(())
}
