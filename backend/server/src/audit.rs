//! The append-only audit log: every operator action, supervisor decision, fault, login and
//! refusal, in SQLite.
//!
//! Append-only is enforced by the database, not by convention: triggers abort every `UPDATE` and
//! `DELETE` on the table, and the server's writer holds one prepared `INSERT` and nothing else.
//! Entries carry both clocks: the loop's monotonic time (ordering, intervals) and wall time (what
//! a person reads). One writer thread owns the connection; handlers hand it entries through an
//! unbounded channel, so a request never waits for the disk, and every entry that was accepted is
//! written before the writer exits (`Audit::close`).

use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::sync::atomic::{AtomicU64, Ordering};
use std::thread::JoinHandle;

use rusqlite::{Connection, OpenFlags, params};
use serde::Serialize;

/// Why the audit log could not be opened, written or read.
#[derive(Debug, thiserror::Error)]
pub enum AuditError {
    #[error("cannot open the audit log {path}: {source}")]
    Open {
        path: PathBuf,
        source: rusqlite::Error,
    },
    #[error("the audit log {path} is not readable: {source}")]
    Query {
        path: PathBuf,
        source: rusqlite::Error,
    },
    #[error("cannot start the audit writer thread: {0}")]
    Thread(std::io::Error),
}

/// What kind of thing happened.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum AuditKind {
    /// An operator or supervisor asked for something (create, approve, abort, stop, deadman press).
    Action,
    /// The supervisor changed the roll-out's state, held, or refused a command.
    Transition,
    /// A fault ended a roll-out.
    Fault,
    /// A client authenticated (REST or WebSocket).
    Login,
    /// A request or message was refused (bad token, wrong role, lease held, bad message).
    Refusal,
    /// The server started or stopped.
    Server,
}

impl AuditKind {
    pub const fn as_str(self) -> &'static str {
        match self {
            AuditKind::Action => "action",
            AuditKind::Transition => "transition",
            AuditKind::Fault => "fault",
            AuditKind::Login => "login",
            AuditKind::Refusal => "refusal",
            AuditKind::Server => "server",
        }
    }
}

/// One audit entry.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct AuditEntry {
    /// Nanoseconds on the server's monotonic clock (since it started).
    pub mono_ns: u64,
    /// Milliseconds since the Unix epoch.
    pub wall_ms: u64,
    pub kind: AuditKind,
    /// Stable code: `approve`, `deadman_released`, `lease_held`, `bad_token`, …
    pub code: String,
    pub rollout_id: Option<String>,
    pub user: Option<String>,
    pub role: Option<String>,
    pub detail: String,
}

/// One row as `surgmoe audit` reads it back.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct AuditRow {
    pub id: i64,
    pub mono_ns: i64,
    pub wall_ms: i64,
    pub kind: String,
    pub code: String,
    pub rollout_id: Option<String>,
    pub user: Option<String>,
    pub role: Option<String>,
    pub detail: String,
}

const SCHEMA: &str = "
CREATE TABLE IF NOT EXISTS audit (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    mono_ns INTEGER NOT NULL,
    wall_ms INTEGER NOT NULL,
    kind TEXT NOT NULL,
    code TEXT NOT NULL,
    rollout_id TEXT,
    user TEXT,
    role TEXT,
    detail TEXT NOT NULL
);
CREATE INDEX IF NOT EXISTS audit_rollout ON audit (rollout_id);
CREATE INDEX IF NOT EXISTS audit_wall ON audit (wall_ms);
CREATE TRIGGER IF NOT EXISTS audit_no_update BEFORE UPDATE ON audit
BEGIN SELECT RAISE(ABORT, 'the audit log is append-only'); END;
CREATE TRIGGER IF NOT EXISTS audit_no_delete BEFORE DELETE ON audit
BEGIN SELECT RAISE(ABORT, 'the audit log is append-only'); END;
";

const INSERT: &str =
    "INSERT INTO audit (mono_ns, wall_ms, kind, code, rollout_id, user, role, detail)
                      VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8)";

/// Handle to the audit writer. Cheap to share (`Arc`); `record` never blocks.
#[derive(Debug)]
pub struct Audit {
    path: PathBuf,
    entries: Mutex<Option<std::sync::mpsc::Sender<AuditEntry>>>,
    writer: Mutex<Option<JoinHandle<()>>>,
    written: std::sync::Arc<AtomicU64>,
    failed: std::sync::Arc<AtomicU64>,
}

impl Audit {
    /// Opens (creating if needed) the log at `path` and starts its writer.
    pub fn open(path: &Path) -> Result<Audit, AuditError> {
        let open_error = |source| AuditError::Open {
            path: path.to_owned(),
            source,
        };
        let connection = Connection::open(path).map_err(open_error)?;
        connection
            .execute_batch("PRAGMA journal_mode = WAL; PRAGMA synchronous = NORMAL;")
            .map_err(open_error)?;
        connection.execute_batch(SCHEMA).map_err(open_error)?;
        // Fail now, not in the writer, if the statement cannot be prepared.
        connection.prepare_cached(INSERT).map_err(open_error)?;
        let (entries, queue) = std::sync::mpsc::channel::<AuditEntry>();
        let written = std::sync::Arc::new(AtomicU64::new(0));
        let failed = std::sync::Arc::new(AtomicU64::new(0));
        let writer = {
            let (written, failed, path) = (
                std::sync::Arc::clone(&written),
                std::sync::Arc::clone(&failed),
                path.to_owned(),
            );
            std::thread::Builder::new()
                .name("surgmoe-audit".to_owned())
                .spawn(move || write_loop(&connection, &queue, &written, &failed, &path))
                .map_err(AuditError::Thread)?
        };
        Ok(Audit {
            path: path.to_owned(),
            entries: Mutex::new(Some(entries)),
            writer: Mutex::new(Some(writer)),
            written,
            failed,
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Queues an entry; written in order by the writer thread.
    pub fn record(&self, entry: AuditEntry) {
        let sender = self
            .entries
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        let sent = sender.as_ref().is_some_and(|s| s.send(entry).is_ok());
        if !sent {
            self.failed.fetch_add(1, Ordering::Relaxed);
        }
    }

    /// Entries written so far, and entries that could not be written.
    pub fn counts(&self) -> (u64, u64) {
        (
            self.written.load(Ordering::Relaxed),
            self.failed.load(Ordering::Relaxed),
        )
    }

    /// Writes everything queued and stops the writer.
    pub fn close(&self) {
        self.entries
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
            .take();
        if let Some(writer) = self
            .writer
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
            .take()
        {
            let _ = writer.join();
        }
    }
}

impl Drop for Audit {
    fn drop(&mut self) {
        self.close();
    }
}

fn write_loop(
    connection: &Connection,
    queue: &std::sync::mpsc::Receiver<AuditEntry>,
    written: &AtomicU64,
    failed: &AtomicU64,
    path: &Path,
) {
    while let Ok(first) = queue.recv() {
        // One transaction per burst: a deadman flurry costs one fsync, not one per entry.
        let mut batch = vec![first];
        while let Ok(more) = queue.try_recv() {
            batch.push(more);
        }
        let result = (|| -> rusqlite::Result<()> {
            let transaction = connection.unchecked_transaction()?;
            {
                let mut insert = transaction.prepare_cached(INSERT)?;
                for e in &batch {
                    insert.execute(params![
                        i64::try_from(e.mono_ns).unwrap_or(i64::MAX),
                        i64::try_from(e.wall_ms).unwrap_or(i64::MAX),
                        e.kind.as_str(),
                        e.code,
                        e.rollout_id,
                        e.user,
                        e.role,
                        e.detail,
                    ])?;
                }
            }
            transaction.commit()
        })();
        match result {
            Ok(()) => {
                written.fetch_add(batch.len() as u64, Ordering::Relaxed);
            }
            Err(error) => {
                failed.fetch_add(batch.len() as u64, Ordering::Relaxed);
                tracing::error!(path = %path.display(), %error, lost = batch.len(), "cannot write the audit log");
            }
        }
    }
}

/// The server's way into the audit log: stamps entries with both clocks. Without a log (a
/// server started without `--data-dir`), entries go nowhere.
#[derive(Debug, Clone)]
pub struct AuditTrail {
    audit: Option<std::sync::Arc<Audit>>,
    started: std::time::Instant,
}

impl AuditTrail {
    pub fn new(audit: Option<std::sync::Arc<Audit>>) -> AuditTrail {
        AuditTrail {
            audit,
            started: std::time::Instant::now(),
        }
    }

    pub fn audit(&self) -> Option<&Audit> {
        self.audit.as_deref()
    }

    /// Records one entry. `user` and `role` say who acted, when someone did.
    pub fn note(
        &self,
        kind: AuditKind,
        code: &str,
        rollout_id: Option<&str>,
        user: Option<&str>,
        role: Option<surgmoe_shared::message::Role>,
        detail: &str,
    ) {
        let Some(audit) = &self.audit else { return };
        let wall_ms = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| u64::try_from(d.as_millis()).unwrap_or(u64::MAX));
        audit.record(AuditEntry {
            mono_ns: u64::try_from(self.started.elapsed().as_nanos()).unwrap_or(u64::MAX),
            wall_ms,
            kind,
            code: code.to_owned(),
            rollout_id: rollout_id.map(str::to_owned),
            user: user.map(str::to_owned),
            role: role.map(|r| crate::auth::role_name(r).to_owned()),
            detail: detail.to_owned(),
        });
    }
}

/// What `surgmoe audit` selects.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct AuditQuery {
    pub rollout_id: Option<String>,
    /// Wall time, milliseconds since the Unix epoch.
    pub since_ms: Option<u64>,
}

/// Reads entries from the log at `path` (opened read-only), oldest first.
pub fn read(path: &Path, query: &AuditQuery) -> Result<Vec<AuditRow>, AuditError> {
    let query_error = |source| AuditError::Query {
        path: path.to_owned(),
        source,
    };
    let connection = Connection::open_with_flags(
        path,
        OpenFlags::SQLITE_OPEN_READ_ONLY | OpenFlags::SQLITE_OPEN_NO_MUTEX,
    )
    .map_err(|source| AuditError::Open {
        path: path.to_owned(),
        source,
    })?;
    let mut statement = connection
        .prepare(
            "SELECT id, mono_ns, wall_ms, kind, code, rollout_id, user, role, detail FROM audit
             WHERE (?1 IS NULL OR rollout_id = ?1) AND (?2 IS NULL OR wall_ms >= ?2)
             ORDER BY id",
        )
        .map_err(query_error)?;
    let since = query
        .since_ms
        .map(|ms| i64::try_from(ms).unwrap_or(i64::MAX));
    let rows = statement
        .query_map(params![query.rollout_id, since], |row| {
            Ok(AuditRow {
                id: row.get(0)?,
                mono_ns: row.get(1)?,
                wall_ms: row.get(2)?,
                kind: row.get(3)?,
                code: row.get(4)?,
                rollout_id: row.get(5)?,
                user: row.get(6)?,
                role: row.get(7)?,
                detail: row.get(8)?,
            })
        })
        .map_err(query_error)?;
    rows.collect::<Result<Vec<_>, _>>().map_err(query_error)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn entry(code: &str, rollout: Option<&str>, wall_ms: u64) -> AuditEntry {
        AuditEntry {
            mono_ns: wall_ms * 1_000_000,
            wall_ms,
            kind: AuditKind::Action,
            code: code.to_owned(),
            rollout_id: rollout.map(str::to_owned),
            user: Some("olivia".to_owned()),
            role: Some("operator".to_owned()),
            detail: format!("{code} detail"),
        }
    }

    #[test]
    fn entries_are_written_in_order_and_read_back_by_rollout_and_time() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("audit.sqlite");
        let audit = Audit::open(&path).unwrap();
        audit.record(entry("create", Some("r-000001"), 1000));
        audit.record(entry("approve", Some("r-000001"), 2000));
        audit.record(entry("create", Some("r-000002"), 3000));
        audit.close();
        assert_eq!(audit.counts(), (3, 0));
        let all = read(&path, &AuditQuery::default()).unwrap();
        let codes: Vec<_> = all.iter().map(|r| r.code.as_str()).collect();
        assert_eq!(codes, ["create", "approve", "create"]);
        let first = read(
            &path,
            &AuditQuery {
                rollout_id: Some("r-000001".to_owned()),
                since_ms: None,
            },
        )
        .unwrap();
        assert_eq!(first.len(), 2);
        let late = read(
            &path,
            &AuditQuery {
                rollout_id: None,
                since_ms: Some(2000),
            },
        )
        .unwrap();
        assert_eq!(late.len(), 2);
        // Reopening appends to the same log.
        let again = Audit::open(&path).unwrap();
        again.record(entry("abort", Some("r-000002"), 4000));
        again.close();
        assert_eq!(read(&path, &AuditQuery::default()).unwrap().len(), 4);
    }

    #[test]
    fn the_database_refuses_updates_and_deletes() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("audit.sqlite");
        let audit = Audit::open(&path).unwrap();
        audit.record(entry("approve", Some("r-000001"), 1000));
        audit.close();
        // Even a connection that is not the server's cannot rewrite history.
        let connection = Connection::open(&path).unwrap();
        for statement in ["UPDATE audit SET user = 'mallory'", "DELETE FROM audit"] {
            let error = connection.execute(statement, []).unwrap_err();
            assert!(
                error.to_string().contains("append-only"),
                "{statement}: {error}"
            );
        }
        let rows = read(&path, &AuditQuery::default()).unwrap();
        assert_eq!(rows.len(), 1);
        assert_eq!(rows[0].user.as_deref(), Some("olivia"));
    }

    #[test]
    fn a_log_that_cannot_be_created_is_a_clear_error() {
        let error = Audit::open(Path::new("/nonexistent-dir/audit.sqlite")).unwrap_err();
        assert!(
            error.to_string().contains("/nonexistent-dir/audit.sqlite"),
            "{error}"
        );
    }
}
