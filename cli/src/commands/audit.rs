//! `surgmoe audit`: the audit log, one line per entry, oldest first; `surgmoe audit verify`:
//! its hash chain checked, naming the first broken row.

use std::path::{Path, PathBuf};

use anyhow::Context as _;
use surgmoe_server::audit::{AuditQuery, read};

#[derive(Debug, Clone, Copy, clap::Subcommand)]
pub(crate) enum AuditCheck {
    /// Check that no row was edited, inserted or deleted since it was written (the hash chain);
    /// exits non-zero naming the first broken row.
    Verify,
}

/// The log file: the data directory's audit.sqlite, or the path itself.
fn log_path(data_dir: &Path) -> anyhow::Result<PathBuf> {
    let path = if data_dir.is_dir() {
        surgmoe_server::serve::audit_path(data_dir)
    } else {
        data_dir.to_owned()
    };
    anyhow::ensure!(
        path.is_file(),
        "there is no audit log at {}: is this the server's --data-dir?",
        path.display()
    );
    Ok(path)
}

pub(crate) fn verify(data_dir: &Path) -> anyhow::Result<()> {
    let path = log_path(data_dir)?;
    let report = surgmoe_server::audit::verify(&path)?
        .with_context(|| format!("{} has been tampered with", path.display()))?;
    println!(
        "{}: {} rows on an intact hash chain{}",
        path.display(),
        report.chained,
        if report.unchained > 0 {
            format!(
                " (the first {} rows predate the chain and are not covered)",
                report.unchained
            )
        } else {
            String::new()
        }
    );
    Ok(())
}

pub(crate) fn audit(
    data_dir: &Path,
    rollout: Option<String>,
    since: Option<&str>,
) -> anyhow::Result<()> {
    let path = log_path(data_dir)?;
    let since_ms = since.map(parse_since).transpose()?;
    let rows = read(
        &path,
        &AuditQuery {
            rollout_id: rollout,
            since_ms,
        },
    )?;
    for row in rows {
        println!(
            "{}",
            serde_json::to_string(&row).context("cannot print an entry")?
        );
    }
    Ok(())
}

/// Unix milliseconds, or `YYYY-MM-DDTHH:MM:SS[Z]` in UTC.
fn parse_since(text: &str) -> anyhow::Result<u64> {
    if let Ok(ms) = text.parse::<u64>() {
        return Ok(ms);
    }
    let bad = || {
        anyhow::anyhow!("--since {text:?}: expected Unix milliseconds or YYYY-MM-DDTHH:MM:SS (UTC)")
    };
    let text = text.trim_end_matches('Z');
    let (date, time) = text.split_once('T').ok_or_else(bad)?;
    let numbers = |s: &str, sep: char| -> Option<Vec<i64>> {
        s.split(sep).map(|p| p.parse::<i64>().ok()).collect()
    };
    let (Some(d), Some(t)) = (numbers(date, '-'), numbers(time, ':')) else {
        return Err(bad());
    };
    let ([y, m, day], [hh, mm, ss]) = (d.as_slice(), t.as_slice()) else {
        return Err(bad());
    };
    if !(1..=12).contains(m) || !(1..=31).contains(day) || *hh > 23 || *mm > 59 || *ss > 60 {
        return Err(bad());
    }
    // Days from the civil date (Howard Hinnant's algorithm).
    let (y, m) = if *m <= 2 { (y - 1, m + 9) } else { (*y, m - 3) };
    let era = y.div_euclid(400);
    let yoe = y - era * 400;
    let doy = (153 * m + 2) / 5 + day - 1;
    let doe = yoe * 365 + yoe / 4 - yoe / 100 + doy;
    let days = era * 146_097 + doe - 719_468;
    let seconds = days * 86_400 + hh * 3600 + mm * 60 + ss;
    u64::try_from(seconds * 1000).map_err(|_| bad())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn since_reads_milliseconds_and_utc_times() {
        assert_eq!(parse_since("1765000000000").unwrap(), 1_765_000_000_000);
        assert_eq!(parse_since("1970-01-01T00:00:00").unwrap(), 0);
        assert_eq!(
            parse_since("2026-12-16T14:30:00Z").unwrap(),
            1_797_431_400_000
        );
        for bad in [
            "yesterday",
            "2026-13-01T00:00:00",
            "2026-12-16",
            "2026-12-16T25:00:00",
        ] {
            assert!(parse_since(bad).is_err(), "{bad}");
        }
    }
}
