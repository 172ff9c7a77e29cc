//! Reviewers' flags on episodes ("re-label this", "leave this out of training", with a note),
//! kept in the data directory's `review.sqlite` so that they outlive the server and the page.
//! The routes (`api/episodes.rs`) audit every change; this store only keeps them.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Mutex;

use rusqlite::{Connection, OptionalExtension as _, params};
use surgmoe_shared::rest::{EpisodeFlag, FlagReason};

/// Where a server's flags are kept.
pub fn flags_path(data_dir: &Path) -> PathBuf {
    data_dir.join("review.sqlite")
}

#[derive(Debug, thiserror::Error)]
pub enum FlagsError {
    #[error("cannot open the flags database {path}: {source}")]
    Open {
        path: PathBuf,
        source: rusqlite::Error,
    },
    #[error("the flags database: {0}")]
    Query(#[from] rusqlite::Error),
    #[error("the flags database holds an unknown reason {0:?}")]
    UnknownReason(String),
}

const SCHEMA: &str = "
CREATE TABLE IF NOT EXISTS episode_flags (
    dataset TEXT NOT NULL,
    episode INTEGER NOT NULL,
    reason TEXT NOT NULL,
    note TEXT NOT NULL,
    by_user TEXT NOT NULL,
    at_ms INTEGER NOT NULL,
    PRIMARY KEY (dataset, episode)
);
";

/// Flags by `(dataset, episode)`.
pub type FlagMap = HashMap<(String, u64), EpisodeFlag>;

/// The flags, one per episode (a new flag replaces the old one).
#[derive(Debug)]
pub struct Flags {
    connection: Mutex<Connection>,
}

fn reason_of(key: &str) -> Result<FlagReason, FlagsError> {
    FlagReason::ALL
        .into_iter()
        .find(|r| r.key() == key)
        .ok_or_else(|| FlagsError::UnknownReason(key.to_owned()))
}

// SQLite integers are i64 (rusqlite reads no u64 without a feature); ours are never negative.
type Row = (String, i64, String, String, String, i64);

/// The columns every read takes, in [`Row`]'s order.
const SELECT: &str = "SELECT dataset, episode, reason, note, by_user, at_ms FROM episode_flags";

fn read_row(r: &rusqlite::Row<'_>) -> rusqlite::Result<Row> {
    Ok((
        r.get(0)?,
        r.get(1)?,
        r.get(2)?,
        r.get(3)?,
        r.get(4)?,
        r.get(5)?,
    ))
}

fn flag_of(row: Row) -> Result<((String, u64), EpisodeFlag), FlagsError> {
    let (dataset, episode, reason, note, by, at_ms) = row;
    Ok((
        (dataset, u64::try_from(episode).unwrap_or(0)),
        EpisodeFlag {
            reason: reason_of(&reason)?,
            note,
            by,
            at_ms: u64::try_from(at_ms).unwrap_or(0),
        },
    ))
}

impl Flags {
    pub fn open(path: &Path) -> Result<Flags, FlagsError> {
        let open_error = |source| FlagsError::Open {
            path: path.to_owned(),
            source,
        };
        let connection = Connection::open(path).map_err(open_error)?;
        connection.execute_batch(SCHEMA).map_err(open_error)?;
        Ok(Flags {
            connection: Mutex::new(connection),
        })
    }

    fn connection(&self) -> std::sync::MutexGuard<'_, Connection> {
        // A panic mid-statement leaves SQLite consistent (the statement did not commit).
        self.connection
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
    }

    /// Flags `dataset`'s episode `episode`; returns the flag it replaced.
    pub fn set(
        &self,
        dataset: &str,
        episode: u64,
        flag: &EpisodeFlag,
    ) -> Result<Option<EpisodeFlag>, FlagsError> {
        let mut connection = self.connection();
        let transaction = connection.transaction()?;
        let previous = Self::get_in(&transaction, dataset, episode)?;
        transaction.execute(
            "INSERT INTO episode_flags (dataset, episode, reason, note, by_user, at_ms)
             VALUES (?1, ?2, ?3, ?4, ?5, ?6)
             ON CONFLICT (dataset, episode) DO UPDATE SET
                 reason = excluded.reason, note = excluded.note,
                 by_user = excluded.by_user, at_ms = excluded.at_ms",
            params![
                dataset,
                episode as i64,
                flag.reason.key(),
                flag.note,
                flag.by,
                flag.at_ms as i64
            ],
        )?;
        transaction.commit()?;
        Ok(previous)
    }

    /// Clears the episode's flag; returns it (`None`: there was none).
    pub fn clear(&self, dataset: &str, episode: u64) -> Result<Option<EpisodeFlag>, FlagsError> {
        let mut connection = self.connection();
        let transaction = connection.transaction()?;
        let previous = Self::get_in(&transaction, dataset, episode)?;
        transaction.execute(
            "DELETE FROM episode_flags WHERE dataset = ?1 AND episode = ?2",
            params![dataset, episode as i64],
        )?;
        transaction.commit()?;
        Ok(previous)
    }

    pub fn get(&self, dataset: &str, episode: u64) -> Result<Option<EpisodeFlag>, FlagsError> {
        Self::get_in(&self.connection(), dataset, episode)
    }

    fn get_in(
        connection: &Connection,
        dataset: &str,
        episode: u64,
    ) -> Result<Option<EpisodeFlag>, FlagsError> {
        let row: Option<Row> = connection
            .query_row(
                &format!("{SELECT} WHERE dataset = ?1 AND episode = ?2"),
                params![dataset, episode as i64],
                read_row,
            )
            .optional()?;
        row.map(|row| flag_of(row).map(|(_, flag)| flag))
            .transpose()
    }

    /// Every flag, by `(dataset, episode)`, and why any row could not be read (one bad row
    /// must not hide every other flag, nor the episodes).
    pub fn all(&self) -> Result<(FlagMap, Vec<FlagsError>), FlagsError> {
        let connection = self.connection();
        let mut statement = connection.prepare(SELECT)?;
        let rows = statement.query_map([], read_row)?;
        let (mut flags, mut unreadable) = (HashMap::new(), Vec::new());
        for row in rows {
            match row.map_err(FlagsError::from).and_then(flag_of) {
                Ok((key, flag)) => {
                    flags.insert(key, flag);
                }
                Err(e) => unreadable.push(e),
            }
        }
        Ok((flags, unreadable))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn flag(reason: FlagReason, note: &str) -> EpisodeFlag {
        EpisodeFlag {
            reason,
            note: note.to_owned(),
            by: "alice".to_owned(),
            at_ms: 1_700_000_000_000,
        }
    }

    #[test]
    fn a_flag_outlives_the_store_and_a_new_one_replaces_it_until_cleared() {
        let dir = tempfile::tempdir().unwrap();
        let path = flags_path(dir.path());
        {
            let flags = Flags::open(&path).unwrap();
            assert_eq!(flags.get("recordings", 3).unwrap(), None);
            let first = flag(FlagReason::Relabel, "labels late at the grasp");
            assert_eq!(flags.set("recordings", 3, &first).unwrap(), None);
            let second = flag(FlagReason::Exclude, "the grasp slipped");
            assert_eq!(flags.set("recordings", 3, &second).unwrap(), Some(first));
            flags
                .set("synth", 3, &flag(FlagReason::Relabel, "other dataset"))
                .unwrap();
        }
        let flags = Flags::open(&path).unwrap();
        let (all, unreadable) = flags.all().unwrap();
        assert!(unreadable.is_empty());
        assert_eq!(all.len(), 2);
        assert_eq!(
            all[&("recordings".to_owned(), 3)],
            flag(FlagReason::Exclude, "the grasp slipped")
        );
        assert_eq!(
            flags.clear("recordings", 3).unwrap(),
            Some(flag(FlagReason::Exclude, "the grasp slipped"))
        );
        assert_eq!(flags.clear("recordings", 3).unwrap(), None);
        assert_eq!(flags.get("recordings", 3).unwrap(), None);
        assert!(flags.get("synth", 3).unwrap().is_some());
    }

    #[test]
    fn a_corrupt_row_is_an_error_not_a_guess_and_hides_no_other_flag() {
        let dir = tempfile::tempdir().unwrap();
        let path = flags_path(dir.path());
        let flags = Flags::open(&path).unwrap();
        flags
            .connection()
            .execute(
                "INSERT INTO episode_flags VALUES ('d', 0, 'burn', 'n', 'u', 0)",
                [],
            )
            .unwrap();
        flags
            .set("d", 1, &flag(FlagReason::Relabel, "fine"))
            .unwrap();
        assert!(matches!(
            flags.get("d", 0),
            Err(FlagsError::UnknownReason(r)) if r == "burn"
        ));
        let (all, unreadable) = flags.all().unwrap();
        assert_eq!(all.len(), 1);
        assert!(all.contains_key(&("d".to_owned(), 1)));
        assert!(matches!(&unreadable[..], [FlagsError::UnknownReason(r)] if r == "burn"));
    }

    #[test]
    fn a_file_that_is_not_a_database_is_refused_at_open() {
        let dir = tempfile::tempdir().unwrap();
        let path = flags_path(dir.path());
        std::fs::write(
            &path,
            b"this is not sqlite, it is long enough to be a header",
        )
        .unwrap();
        assert!(matches!(Flags::open(&path), Err(FlagsError::Open { .. })));
    }
}
