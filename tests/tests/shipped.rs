//! The shipped checkpoints are what their checksums say, load, and reproduce the first trials of
//! their shipped evaluations (the evaluation is deterministic: same seed, same trials).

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

/// `surgmoe eval verify RUN --trials N` in the repository; its output, or its report as the error.
fn verify(root: &Path, run: &str, trials: usize) -> anyhow::Result<String> {
    let output = std::process::Command::new(surgmoe_e2e::surgmoe_binary()?)
        .current_dir(root)
        .args(["eval", "verify", run, "--trials", &trials.to_string()])
        .output()?;
    let stdout = String::from_utf8_lossy(&output.stdout).into_owned();
    ensure!(
        output.status.success(),
        "{stdout}{}",
        String::from_utf8_lossy(&output.stderr)
    );
    Ok(stdout)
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

    // The first trials rerun with today's code give every field the run recorded (the
    // evaluation is deterministic), for the shipped ACT as well.
    let text = verify(&root, "docs/results/moe-act-small-id", 2)?;
    assert!(text.contains("trials 0, 1 reproduce"), "{text}");
    let text = verify(&root, "docs/results/act-small-id", 1)?;
    assert!(text.contains("trials 0 reproduce"), "{text}");
    Ok(())
}
