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
//! a person reads). One writer thread owns the connection; handlers hand it entries through a
//! bounded queue ([`QUEUE`]), so a request never waits for the disk, and every entry that was
//! accepted is written before the writer exits (`Audit::close`). A flood cannot crowd the record
//! out: refusals and logins are shed (counted) once the queue is half full, and an entry that
//! finds the queue full is lost (counted) and makes the log unwritable until the writer catches
//! up, as does a writer stuck on one burst for [`HUNG_AFTER`] (a disk that hangs): both fail
//! closed.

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

/// Entries that may wait for the writer.
pub const QUEUE: usize = 16_384;

/// A burst that takes longer than this to commit means the disk is hung: the log reads
/// unwritable (the arm holds, nothing is approved) until the burst is done.
pub const HUNG_AFTER: std::time::Duration = std::time::Duration::from_secs(2);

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
    entries: Mutex<Option<std::sync::mpsc::SyncSender<AuditEntry>>>,
    writer: Mutex<Option<JoinHandle<()>>>,
    progress: std::sync::Arc<Progress>,
}

/// What the writer thread and the handles share.
#[derive(Debug)]
struct Progress {
    written: AtomicU64,
    failed: AtomicU64,
    /// Refusals and logins not queued because the queue was half full.
    shed: AtomicU64,
    /// Entries in the queue.
    queued: std::sync::atomic::AtomicUsize,
    /// The last burst was written and no entry found the queue full since (false after a
    /// failed burst or an overflow, true again after a burst that is written).
    writable: std::sync::atomic::AtomicBool,
    /// When the burst being written began (ms on `clock`, plus one), 0 when the writer waits.
    busy_since_ms: AtomicU64,
    clock: std::time::Instant,
}

impl Progress {
    fn now_ms(&self) -> u64 {
        u64::try_from(self.clock.elapsed().as_millis()).unwrap_or(u64::MAX)
    }
}

/// How a commit reaches the disk. The server always runs [`Durability::Full`]; the other is
/// there so `surgmoe bench audit` can say what durability costs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Durability {
    /// `synchronous = FULL`: the WAL is synced at every commit; a committed entry survives a
    /// power cut.
    Full,
    /// `synchronous = NORMAL`: synced at checkpoints only; the last commits can be lost.
    Normal,
}

impl Audit {
    /// Opens (creating if needed) the log at `path` and starts its writer.
    pub fn open(path: &Path) -> Result<Audit, AuditError> {
        Self::open_with(path, Durability::Full)
    }

    /// [`Audit::open`] with the durability given (the bench's comparison).
    pub fn open_with(path: &Path, durability: Durability) -> Result<Audit, AuditError> {
        let open_error = |source| AuditError::Open {
            path: path.to_owned(),
            source,
        };
        let connection = Connection::open(path).map_err(open_error)?;
        connection
            .execute_batch(match durability {
                Durability::Full => "PRAGMA journal_mode = WAL; PRAGMA synchronous = FULL;",
                Durability::Normal => "PRAGMA journal_mode = WAL; PRAGMA synchronous = NORMAL;",
            })
            .map_err(open_error)?;
        connection.execute_batch(SCHEMA).map_err(open_error)?;
        migrate(&connection).map_err(open_error)?;
        let end = chain_end(&connection).map_err(open_error)?;
        // Fail now, not in the writer, if the statement cannot be prepared.
        connection.prepare_cached(INSERT).map_err(open_error)?;
        let (entries, queue) = std::sync::mpsc::sync_channel::<AuditEntry>(QUEUE);
        let progress = std::sync::Arc::new(Progress {
            written: AtomicU64::new(0),
            failed: AtomicU64::new(0),
            shed: AtomicU64::new(0),
            queued: std::sync::atomic::AtomicUsize::new(0),
            writable: std::sync::atomic::AtomicBool::new(true),
            busy_since_ms: AtomicU64::new(0),
            clock: std::time::Instant::now(),
        });
        let writer = {
            let (progress, path) = (std::sync::Arc::clone(&progress), path.to_owned());
            std::thread::Builder::new()
                .name("surgmoe-audit".to_owned())
                .spawn(move || {
                    write_loop(&connection, &queue, end, &progress, &path);
                })
                .map_err(AuditError::Thread)?
        };
        Ok(Audit {
            path: path.to_owned(),
            entries: Mutex::new(Some(entries)),
            writer: Mutex::new(Some(writer)),
            progress,
        })
    }

    /// The log is being written: its last burst was committed and its writer runs. While it is
    /// not, the server starts and approves nothing and the arm holds (fail closed).
    pub fn writable(&self) -> bool {
        let busy_since = self.progress.busy_since_ms.load(Ordering::Acquire);
        let hung = busy_since != 0
            && self.progress.now_ms().saturating_sub(busy_since - 1)
                > HUNG_AFTER.as_millis() as u64;
        !hung
            && self.progress.writable.load(Ordering::Acquire)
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

    /// Queues an entry; written in order by the writer thread. Never blocks.
    pub fn record(&self, entry: AuditEntry) {
        let progress = &self.progress;
        if matches!(entry.kind, AuditKind::Refusal | AuditKind::Login)
            && progress.queued.load(Ordering::Acquire) >= QUEUE / 2
        {
            // What a flood brings: the other half stays free for what the record must hold.
            progress.shed.fetch_add(1, Ordering::Relaxed);
            return;
        }
        let sender = self
            .entries
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        // Counted before the send, so the writer's decrement never comes first.
        progress.queued.fetch_add(1, Ordering::AcqRel);
        let sent = match sender.as_ref() {
            Some(sender) => match sender.try_send(entry) {
                Ok(()) => true,
                Err(std::sync::mpsc::TrySendError::Full(_)) => {
                    // An entry the record should hold is lost: nothing more may be approved
                    // until the writer has caught up.
                    progress.writable.store(false, Ordering::Release);
                    tracing::error!(path = %self.path.display(), "the audit queue is full; an entry was lost");
                    false
                }
                Err(std::sync::mpsc::TrySendError::Disconnected(_)) => false,
            },
            None => false,
        };
        if !sent {
            progress.queued.fetch_sub(1, Ordering::AcqRel);
            progress.failed.fetch_add(1, Ordering::Relaxed);
        }
    }

    /// Entries written so far, and entries that could not be written.
    pub fn counts(&self) -> (u64, u64) {
        (
            self.progress.written.load(Ordering::Relaxed),
            self.progress.failed.load(Ordering::Relaxed),
        )
    }

    /// Refusals and logins shed because the queue was half full (a flood).
    pub fn shed(&self) -> u64 {
        self.progress.shed.load(Ordering::Relaxed)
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
    progress: &Progress,
    path: &Path,
) {
    let (written, failed, writable) = (&progress.written, &progress.failed, &progress.writable);
    // Entries of bursts that could not be written, retried (first) with the next burst, up to
    // a bound: a disk that fills and empties loses nothing it can keep.
    let mut unwritten: Vec<AuditEntry> = Vec::new();
    let write = |batch: Vec<AuditEntry>, end: &mut String| -> Vec<AuditEntry> {
        progress
            .busy_since_ms
            .store(progress.now_ms() + 1, Ordering::Release);
        let result = write_batch(connection, &batch, end);
        progress.busy_since_ms.store(0, Ordering::Release);
        match result {
            Ok(new_end) => {
                // The chain moves on only with what was committed.
                *end = new_end;
                written.fetch_add(batch.len() as u64, Ordering::Relaxed);
                // Caught up, unless the queue overflowed again meanwhile.
                writable.store(
                    progress.queued.load(Ordering::Acquire) < QUEUE,
                    Ordering::Release,
                );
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
        let retried = batch.len();
        batch.push(first);
        while let Ok(more) = queue.try_recv() {
            batch.push(more);
        }
        progress
            .queued
            .fetch_sub(batch.len() - retried, Ordering::AcqRel);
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

    /// Another connection holds the database's write lock: the writer's next burst waits on it
    /// (a disk that hangs, as far as the writer can tell) until `release` is dropped.
    fn hold_write_lock(path: &Path) -> Connection {
        let other = Connection::open(path).unwrap();
        other.execute_batch("BEGIN EXCLUSIVE").unwrap();
        other
    }

    fn wait_until(what: &str, mut done: impl FnMut() -> bool) {
        let deadline = std::time::Instant::now() + std::time::Duration::from_secs(10);
        while !done() {
            assert!(std::time::Instant::now() < deadline, "{what}");
            std::thread::sleep(std::time::Duration::from_millis(20));
        }
    }

    #[test]
    fn a_writer_stuck_on_a_burst_reads_unwritable_until_it_is_done() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("audit.sqlite");
        let audit = Audit::open(&path).unwrap();
        audit.record(entry("create", Some("r-000001"), 1000));
        wait_until("the first entry is written", || audit.counts().0 == 1);
        let lock = hold_write_lock(&path);
        audit.record(entry("approve", Some("r-000001"), 2000));
        std::thread::sleep(std::time::Duration::from_millis(300));
        assert!(
            audit.writable(),
            "a burst shorter than HUNG_AFTER is not a hang"
        );
        wait_until("the stuck burst reads unwritable", || !audit.writable());
        lock.execute_batch("ROLLBACK").unwrap();
        drop(lock);
        wait_until("the burst is written once the disk answers", || {
            audit.writable() && audit.counts().0 == 2
        });
        audit.close();
        let rows = read(&path, &AuditQuery::default()).unwrap();
        assert_eq!(rows.len(), 2);
        assert!(verify(&path).unwrap().is_ok());
    }

    #[test]
    fn a_flood_of_refusals_is_shed_at_half_the_queue_and_an_overflow_fails_closed() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("audit.sqlite");
        let audit = Audit::open(&path).unwrap();
        let lock = hold_write_lock(&path);
        // The writer takes one entry into its (stuck) burst; the rest queue behind it.
        audit.record(entry("create", Some("r-000001"), 1000));
        wait_until("the writer is in its burst", || {
            audit.progress.busy_since_ms.load(Ordering::Acquire) != 0
        });
        let refusal = |i: u64| AuditEntry {
            kind: AuditKind::Refusal,
            ..entry("bad_token", None, 2000 + i)
        };
        for i in 0..QUEUE as u64 {
            audit.record(refusal(i));
        }
        assert_eq!(
            audit.shed(),
            (QUEUE - QUEUE / 2) as u64,
            "refusals past half the queue"
        );
        // What the record must hold still fits in the other half.
        for i in 0..(QUEUE / 2) as u64 {
            audit.record(entry("deadman_pressed", Some("r-000001"), 50_000 + i));
        }
        assert_eq!(audit.counts().1, 0, "nothing lost yet");
        assert!(audit.progress.writable.load(Ordering::Acquire));
        // One more finds the queue full: lost, counted, and the log fails closed.
        audit.record(entry("approve", Some("r-000001"), 90_000));
        assert_eq!(audit.counts().1, 1);
        assert!(!audit.writable());
        lock.execute_batch("ROLLBACK").unwrap();
        drop(lock);
        wait_until(
            "the writer catches up and the log is writable again",
            || audit.writable() && audit.counts().0 == 1 + QUEUE as u64,
        );
        audit.close();
        assert!(verify(&path).unwrap().is_ok());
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
