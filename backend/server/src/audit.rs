//! The append-only audit log: every operator action, supervisor decision, fault, login and
//! refusal, in SQLite.
//!
//! Append-only is enforced by the database, not by convention: triggers abort every `UPDATE` and
//! `DELETE` on the table, and the server's writer holds one prepared `INSERT` and nothing else.
//! Editing the file around the database is evident: every row carries a hash chained to the row
//! before it (SHA-256 over the previous row's hash and this row's fields), and [`verify`]
//! (`surgmoe audit verify`) names the first row that does not follow. Writes are durable when
//! committed (`synchronous = FULL`: the WAL is synced at every commit, one per burst of entries).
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

/// The first row whose hash does not follow from the row before it.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error(
    "audit row {id} is broken: {why} (the rows from it on were edited, inserted or a row before it deleted)"
)]
pub struct BrokenChain {
    pub id: i64,
    pub why: String,
}

/// What [`verify`] found in an intact log.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ChainReport {
    /// Rows on the chain.
    pub chained: usize,
    /// Rows written before the log kept a chain (a log from an earlier version), before the first
    /// chained row.
    pub unchained: usize,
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
    detail TEXT NOT NULL,
    hash TEXT
);
CREATE INDEX IF NOT EXISTS audit_rollout ON audit (rollout_id);
CREATE INDEX IF NOT EXISTS audit_wall ON audit (wall_ms);
CREATE TRIGGER IF NOT EXISTS audit_no_update BEFORE UPDATE ON audit
BEGIN SELECT RAISE(ABORT, 'the audit log is append-only'); END;
CREATE TRIGGER IF NOT EXISTS audit_no_delete BEFORE DELETE ON audit
BEGIN SELECT RAISE(ABORT, 'the audit log is append-only'); END;
";

const INSERT: &str =
    "INSERT INTO audit (mono_ns, wall_ms, kind, code, rollout_id, user, role, detail, hash)
                      VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8, ?9)";

/// Entries of failed bursts kept for the next try; beyond it the oldest are lost (counted).
const UNWRITTEN_KEPT: usize = 10_000;

/// The chain's start: the "previous hash" of the first chained row.
const GENESIS: &str = "surgmoe-audit-v1";

/// A row's hash: SHA-256 over the previous row's hash and the row's fields, as a JSON array (one
/// unambiguous encoding), in hex.
#[allow(clippy::too_many_arguments)]
fn row_hash(
    previous: &str,
    mono_ns: i64,
    wall_ms: i64,
    kind: &str,
    code: &str,
    rollout_id: Option<&str>,
    user: Option<&str>,
    role: Option<&str>,
    detail: &str,
) -> String {
    use sha2::Digest as _;
    let fields = serde_json::json!([
        previous, mono_ns, wall_ms, kind, code, rollout_id, user, role, detail
    ]);
    sha2::Sha256::digest(fields.to_string().as_bytes())
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

/// Adds the hash column to a log from before the chain (its rows stay unchained).
fn migrate(connection: &Connection) -> rusqlite::Result<()> {
    let has_hash = connection
        .prepare("SELECT 1 FROM pragma_table_info('audit') WHERE name = 'hash'")?
        .exists([])?;
    if !has_hash {
        connection.execute_batch("ALTER TABLE audit ADD COLUMN hash TEXT")?;
    }
    Ok(())
}

/// The newest row's hash (the chain's end), or the genesis.
fn chain_end(connection: &Connection) -> rusqlite::Result<String> {
    let last: Option<Option<String>> = connection
        .query_row(
            "SELECT hash FROM audit ORDER BY id DESC LIMIT 1",
            [],
            |row| row.get(0),
        )
        .map(Some)
        .or_else(|e| match e {
            rusqlite::Error::QueryReturnedNoRows => Ok(None),
            other => Err(other),
        })?;
    Ok(last.flatten().unwrap_or_else(|| GENESIS.to_owned()))
}

/// Handle to the audit writer. Cheap to share (`Arc`); `record` never blocks.
#[derive(Debug)]
pub struct Audit {
    path: PathBuf,
    entries: Mutex<Option<std::sync::mpsc::Sender<AuditEntry>>>,
    writer: Mutex<Option<JoinHandle<()>>>,
    written: std::sync::Arc<AtomicU64>,
    failed: std::sync::Arc<AtomicU64>,
    /// The last burst was written (false after a failed one, true again after one that is).
    writable: std::sync::Arc<std::sync::atomic::AtomicBool>,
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
            .execute_batch("PRAGMA journal_mode = WAL; PRAGMA synchronous = FULL;")
            .map_err(open_error)?;
        connection.execute_batch(SCHEMA).map_err(open_error)?;
        migrate(&connection).map_err(open_error)?;
        let end = chain_end(&connection).map_err(open_error)?;
        // Fail now, not in the writer, if the statement cannot be prepared.
        connection.prepare_cached(INSERT).map_err(open_error)?;
        let (entries, queue) = std::sync::mpsc::channel::<AuditEntry>();
        let written = std::sync::Arc::new(AtomicU64::new(0));
        let failed = std::sync::Arc::new(AtomicU64::new(0));
        let writable = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(true));
        let writer = {
            let (written, failed, ok, path) = (
                std::sync::Arc::clone(&written),
                std::sync::Arc::clone(&failed),
                std::sync::Arc::clone(&writable),
                path.to_owned(),
            );
            std::thread::Builder::new()
                .name("surgmoe-audit".to_owned())
                .spawn(move || {
                    write_loop(&connection, &queue, end, &written, &failed, &ok, &path);
                })
                .map_err(AuditError::Thread)?
        };
        Ok(Audit {
            path: path.to_owned(),
            entries: Mutex::new(Some(entries)),
            writer: Mutex::new(Some(writer)),
            written,
            failed,
            writable,
        })
    }

    /// The log is being written: its last burst was committed and its writer runs. While it is
    /// not, the server starts and approves nothing and the arm holds (fail closed).
    pub fn writable(&self) -> bool {
        self.writable.load(Ordering::Acquire)
            && self
                .writer
                .lock()
                .unwrap_or_else(std::sync::PoisonError::into_inner)
                .as_ref()
                .is_some_and(|w| !w.is_finished())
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
    mut end: String,
    written: &AtomicU64,
    failed: &AtomicU64,
    writable: &std::sync::atomic::AtomicBool,
    path: &Path,
) {
    // Entries of bursts that could not be written, retried (first) with the next burst, up to
    // a bound: a disk that fills and empties loses nothing it can keep.
    let mut unwritten: Vec<AuditEntry> = Vec::new();
    let write = |batch: Vec<AuditEntry>, end: &mut String| -> Vec<AuditEntry> {
        match write_batch(connection, &batch, end) {
            Ok(new_end) => {
                // The chain moves on only with what was committed.
                *end = new_end;
                written.fetch_add(batch.len() as u64, Ordering::Relaxed);
                writable.store(true, Ordering::Release);
                Vec::new()
            }
            Err(error) => {
                writable.store(false, Ordering::Release);
                let mut batch = batch;
                let lost = batch.len().saturating_sub(UNWRITTEN_KEPT);
                failed.fetch_add(lost as u64, Ordering::Relaxed);
                tracing::error!(path = %path.display(), %error, kept = batch.len() - lost, lost, "cannot write the audit log; retrying with the next entries");
                // The newest are kept (they say what is happening now).
                batch.split_off(lost)
            }
        }
    };
    while let Ok(first) = queue.recv() {
        // One transaction per burst: a deadman flurry costs one fsync, not one per entry.
        let mut batch = std::mem::take(&mut unwritten);
        batch.push(first);
        while let Ok(more) = queue.try_recv() {
            batch.push(more);
        }
        unwritten = write(batch, &mut end);
    }
    // Closing: one last try for what could not be written.
    if !unwritten.is_empty() {
        let left = write(unwritten, &mut end);
        failed.fetch_add(left.len() as u64, Ordering::Relaxed);
    }
}

/// Writes one burst in one transaction, chained to `end`; returns the new chain end.
fn write_batch(
    connection: &Connection,
    batch: &[AuditEntry],
    end: &str,
) -> rusqlite::Result<String> {
    let transaction = connection.unchecked_transaction()?;
    let mut previous = end.to_owned();
    {
        let mut insert = transaction.prepare_cached(INSERT)?;
        for e in batch {
            let mono_ns = i64::try_from(e.mono_ns).unwrap_or(i64::MAX);
            let wall_ms = i64::try_from(e.wall_ms).unwrap_or(i64::MAX);
            let hash = row_hash(
                &previous,
                mono_ns,
                wall_ms,
                e.kind.as_str(),
                &e.code,
                e.rollout_id.as_deref(),
                e.user.as_deref(),
                e.role.as_deref(),
                &e.detail,
            );
            insert.execute(params![
                mono_ns,
                wall_ms,
                e.kind.as_str(),
                e.code,
                e.rollout_id,
                e.user,
                e.role,
                e.detail,
                hash,
            ])?;
            previous = hash;
        }
    }
    transaction.commit()?;
    Ok(previous)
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

    /// Entries can be written (a server without a log has nothing to fail: `--robot` needs one).
    pub fn writable(&self) -> bool {
        self.audit.as_ref().is_none_or(|a| a.writable())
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

/// Checks the log's hash chain: every chained row's hash must follow from the row before it and
/// its own fields, and no unchained row may come after the chain began.
pub fn verify(path: &Path) -> Result<Result<ChainReport, BrokenChain>, AuditError> {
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
            "SELECT id, mono_ns, wall_ms, kind, code, rollout_id, user, role, detail, hash
             FROM audit ORDER BY id",
        )
        .map_err(query_error)?;
    let mut rows = statement.query([]).map_err(query_error)?;
    let mut report = ChainReport {
        chained: 0,
        unchained: 0,
    };
    let mut previous: Option<String> = None;
    while let Some(row) = rows.next().map_err(query_error)? {
        let get = |i| -> Result<Option<String>, AuditError> { row.get(i).map_err(query_error) };
        let id: i64 = row.get(0).map_err(query_error)?;
        let stored = get(9)?;
        let Some(stored) = stored else {
            if previous.is_some() {
                return Ok(Err(BrokenChain {
                    id,
                    why: "it has no hash, after the chain began".to_owned(),
                }));
            }
            report.unchained += 1;
            continue;
        };
        let expected = row_hash(
            previous.as_deref().unwrap_or(GENESIS),
            row.get(1).map_err(query_error)?,
            row.get(2).map_err(query_error)?,
            &get(3)?.unwrap_or_default(),
            &get(4)?.unwrap_or_default(),
            get(5)?.as_deref(),
            get(6)?.as_deref(),
            get(7)?.as_deref(),
            &get(8)?.unwrap_or_default(),
        );
        if expected != stored {
            return Ok(Err(BrokenChain {
                id,
                why: "its hash does not follow from the row before it and its own fields"
                    .to_owned(),
            }));
        }
        report.chained += 1;
        previous = Some(stored);
    }
    Ok(Ok(report))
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
    fn the_hash_chain_names_the_first_edited_or_deleted_row() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("audit.sqlite");
        let audit = Audit::open(&path).unwrap();
        for (i, code) in ["create", "approve", "deadman_pressed", "abort", "stop"]
            .into_iter()
            .enumerate()
        {
            audit.record(entry(code, Some("r-000001"), 1000 * (i as u64 + 1)));
        }
        audit.close();
        // Reopened, the chain goes on from the last row.
        let again = Audit::open(&path).unwrap();
        again.record(entry("create", Some("r-000002"), 9000));
        again.close();
        assert_eq!(
            verify(&path).unwrap(),
            Ok(ChainReport {
                chained: 6,
                unchained: 0
            })
        );
        // Someone with the file drops the trigger and edits row 3: verify names it.
        // A copy of the log edited around the server (triggers dropped first).
        let edited = |name: &str, sql: &str| {
            let copy = dir.path().join(name);
            std::fs::copy(&path, &copy).unwrap();
            Connection::open(&copy).unwrap().execute_batch(sql).unwrap();
            copy
        };
        let tampered = edited(
            "tampered.sqlite",
            "DROP TRIGGER audit_no_update; UPDATE audit SET user = 'mallory' WHERE id = 3;",
        );
        let broken = verify(&tampered).unwrap().unwrap_err();
        assert_eq!(broken.id, 3, "{broken}");
        // ... or deletes row 2: the row after it no longer follows.
        let deleted = edited(
            "deleted.sqlite",
            "DROP TRIGGER audit_no_delete; DELETE FROM audit WHERE id = 2;",
        );
        assert_eq!(verify(&deleted).unwrap().unwrap_err().id, 3);
    }

    #[test]
    fn a_log_from_before_the_chain_gets_one_from_its_next_row_on() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("audit.sqlite");
        // The schema an earlier version wrote: no hash column.
        let connection = Connection::open(&path).unwrap();
        connection
            .execute_batch(
                "CREATE TABLE audit (id INTEGER PRIMARY KEY AUTOINCREMENT, mono_ns INTEGER NOT NULL,
                 wall_ms INTEGER NOT NULL, kind TEXT NOT NULL, code TEXT NOT NULL, rollout_id TEXT,
                 user TEXT, role TEXT, detail TEXT NOT NULL);
                 INSERT INTO audit (mono_ns, wall_ms, kind, code, detail)
                 VALUES (1, 1, 'server', 'server_start', 'old');",
            )
            .unwrap();
        drop(connection);
        let audit = Audit::open(&path).unwrap();
        audit.record(entry("create", Some("r-000001"), 2000));
        audit.close();
        assert_eq!(
            verify(&path).unwrap(),
            Ok(ChainReport {
                chained: 1,
                unchained: 1
            })
        );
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
