//! `surgmoe bench audit`: what the durable audit log costs. The server's log commits with
//! `synchronous = FULL` (the WAL synced at every commit, one per burst of entries); the bench
//! writes through the same `Audit` (its writer thread, queue and hash chain) once with that and
//! once with `synchronous = NORMAL`, in a fresh file under `--dir` (the disk that matters is the
//! one the server's `--data-dir` is on), and prints JSON:
//!
//! - `throughput_per_s`: entries written per second when they come back to back (bursts);
//! - `latency_ms`: from `record` to written, for single entries at `--rate-hz` (each its own
//!   burst, so each one a commit and, with FULL, a sync).

use std::path::Path;
use std::time::{Duration, Instant};

use anyhow::Context as _;
use serde_json::json;
use surgmoe_server::audit::{Audit, AuditEntry, AuditKind, Durability, QUEUE};

fn entry(i: u64) -> AuditEntry {
    AuditEntry {
        mono_ns: i,
        wall_ms: 1_765_000_000_000 + i,
        kind: AuditKind::Transition,
        code: "deadman_released".to_owned(),
        rollout_id: Some("r-000001".to_owned()),
        user: Some("olivia".to_owned()),
        role: Some("operator".to_owned()),
        detail: "the deadman was released (running → held)".to_owned(),
    }
}

/// Waits until `audit` has written `n` entries; false when one failed or it took over 60 s.
fn wait_written(audit: &Audit, n: u64) -> bool {
    let started = Instant::now();
    loop {
        let (written, failed) = audit.counts();
        if failed > 0 || started.elapsed() > Duration::from_secs(60) {
            return false;
        }
        if written >= n {
            return true;
        }
        std::thread::sleep(Duration::from_micros(50));
    }
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let rank = (p / 100.0 * (sorted.len() - 1) as f64).round() as usize;
    sorted[rank.min(sorted.len() - 1)]
}

fn measure(
    dir: &Path,
    durability: Durability,
    entries: u64,
    singles: u64,
    rate_hz: f64,
) -> anyhow::Result<serde_json::Value> {
    let scratch = tempfile::tempdir_in(dir)
        .with_context(|| format!("cannot make a scratch directory in {}", dir.display()))?;
    let audit = Audit::open_with(&scratch.path().join("audit.sqlite"), durability)?;

    // Back to back, never more than half the queue ahead of the writer (nothing is lost).
    let started = Instant::now();
    for i in 0..entries {
        while i.saturating_sub(audit.counts().0) >= (QUEUE / 2) as u64 {
            std::thread::sleep(Duration::from_micros(100));
        }
        audit.record(entry(i));
    }
    anyhow::ensure!(wait_written(&audit, entries), "the burst was not written");
    let burst_s = started.elapsed().as_secs_f64();

    // One at a time: each entry its own commit.
    let period = Duration::from_secs_f64(1.0 / rate_hz.max(1e-3));
    let mut latencies = Vec::new();
    for i in 0..singles {
        let at = Instant::now();
        audit.record(entry(entries + i));
        anyhow::ensure!(
            wait_written(&audit, entries + i + 1),
            "entry {i} was not written"
        );
        latencies.push(at.elapsed().as_secs_f64() * 1e3);
        std::thread::sleep(period.saturating_sub(at.elapsed()));
    }
    audit.close();
    latencies.sort_by(f64::total_cmp);
    Ok(json!({
        "synchronous": match durability {
            Durability::Full => "FULL",
            Durability::Normal => "NORMAL",
        },
        "entries": entries,
        "throughput_per_s": entries as f64 / burst_s,
        "singles": singles,
        "rate_hz": rate_hz,
        "latency_ms": {
            "p50": percentile(&latencies, 50.0),
            "p99": percentile(&latencies, 99.0),
            "max": latencies.last().copied().unwrap_or(f64::NAN),
        },
    }))
}

pub fn bench_audit(dir: &Path, entries: u64, singles: u64, rate_hz: f64) -> anyhow::Result<()> {
    let mut runs = Vec::new();
    for durability in [Durability::Full, Durability::Normal] {
        runs.push(measure(dir, durability, entries, singles, rate_hz)?);
    }
    println!(
        "{}",
        serde_json::to_string_pretty(&json!({ "dir": dir, "runs": runs }))?
    );
    Ok(())
}
