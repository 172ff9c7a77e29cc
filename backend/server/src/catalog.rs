//! The datasets the episodes API serves (the recording first, then `--dataset` directories),
//! by name: opened on first use and reopened when their `meta/info.json` changes (the recorder
//! commits an episode). The routes in `api/episodes.rs` read through it; the state holds it.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::SystemTime;

use axum::http::StatusCode;
use surgmoe_models::dataset::{Dataset, INFO_FILE};
use surgmoe_shared::message::ErrorCode;
use surgmoe_shared::rest::{EpisodeOutcome, EpisodeSummary};

use crate::error::ApiFailure;
use crate::recording::{EpisodeNotes, POLICY_PHASE_PROBS, notes_path};

/// A dataset as opened, and the `info.json` time it was opened at.
type Opened = (Option<SystemTime>, Arc<Dataset>);

/// The datasets the API serves, by name, and the ones it has opened.
#[derive(Debug, Default)]
pub struct Catalog {
    dirs: Vec<(String, PathBuf)>,
    open: Mutex<BTreeMap<String, Opened>>,
}

fn changed_at(dir: &Path) -> Option<SystemTime> {
    std::fs::metadata(dir.join(INFO_FILE))
        .and_then(|m| m.modified())
        .ok()
}

pub(crate) fn not_found(message: &str) -> ApiFailure {
    ApiFailure::new(StatusCode::NOT_FOUND, ErrorCode::NotFound, message)
}

pub(crate) fn internal(message: &str) -> ApiFailure {
    ApiFailure::new(
        StatusCode::INTERNAL_SERVER_ERROR,
        ErrorCode::Internal,
        message,
    )
}

impl Catalog {
    /// Names are the directories' names (`-2`, `-3`… when two are alike).
    pub fn new(dirs: Vec<PathBuf>) -> Catalog {
        let mut named: Vec<(String, PathBuf)> = Vec::new();
        for dir in dirs {
            let base = dir.file_name().map_or_else(
                || "dataset".to_owned(),
                |n| n.to_string_lossy().into_owned(),
            );
            let mut name = base.clone();
            let mut n = 2;
            while named.iter().any(|(taken, _)| *taken == name) {
                name = format!("{base}-{n}");
                n += 1;
            }
            named.push((name, dir));
        }
        Catalog {
            dirs: named,
            open: Mutex::new(BTreeMap::new()),
        }
    }

    /// The names of the datasets, in the order they are served.
    pub fn names(&self) -> Vec<String> {
        self.dirs.iter().map(|(name, _)| name.clone()).collect()
    }

    /// The name the dataset at `dir` is served under.
    pub fn name_of(&self, dir: &Path) -> Option<&str> {
        self.dirs
            .iter()
            .find(|(_, d)| d == dir)
            .map(|(name, _)| name.as_str())
    }

    pub(crate) fn dir_of(&self, name: &str) -> Option<&Path> {
        self.dirs
            .iter()
            .find(|(n, _)| n == name)
            .map(|(_, d)| d.as_path())
    }

    /// The dataset, opened (or reopened after a change). `Ok(None)`: it holds no episode yet.
    pub(crate) fn dataset(&self, name: &str) -> Result<Option<Arc<Dataset>>, ApiFailure> {
        let dir = self
            .dir_of(name)
            .ok_or_else(|| not_found(&format!("no dataset {name:?}")))?;
        let stamp = changed_at(dir);
        if stamp.is_none() {
            return Ok(None);
        }
        let mut open = self
            .open
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        if let Some((seen, dataset)) = open.get(name)
            && *seen == stamp
        {
            return Ok(Some(dataset.clone()));
        }
        let dataset =
            Arc::new(Dataset::open(dir).map_err(|e| internal(&format!("dataset {name:?}: {e}")))?);
        open.insert(name.to_owned(), (stamp, dataset.clone()));
        Ok(Some(dataset))
    }

    pub(crate) fn episode(
        &self,
        name: &str,
        index: u64,
    ) -> Result<(Arc<Dataset>, usize), ApiFailure> {
        let dataset = self
            .dataset(name)?
            .ok_or_else(|| not_found(&format!("dataset {name:?} holds no episode yet")))?;
        let index = usize::try_from(index)
            .ok()
            .filter(|i| *i < dataset.episodes.len())
            .ok_or_else(|| {
                not_found(&format!(
                    "dataset {name:?} has {} episodes; there is no episode {index}",
                    dataset.episodes.len()
                ))
            })?;
        Ok((dataset, index))
    }

    /// [`Catalog::episode`] and the directory of its dataset.
    pub(crate) fn episode_in(
        &self,
        name: &str,
        index: u64,
    ) -> Result<(Arc<Dataset>, usize, &Path), ApiFailure> {
        let (dataset, index) = self.episode(name, index)?;
        let dir = self
            .dir_of(name)
            .ok_or_else(|| not_found(&format!("no dataset {name:?}")))?;
        Ok((dataset, index, dir))
    }

    pub(crate) fn summaries(&self) -> Result<Vec<EpisodeSummary>, ApiFailure> {
        let mut out = Vec::new();
        for (name, dir) in &self.dirs {
            let Some(dataset) = self.dataset(name)? else {
                continue;
            };
            for index in 0..dataset.episodes.len() {
                out.push(summary(name, dir, &dataset, index).0);
            }
        }
        Ok(out)
    }
}

pub(crate) fn read_notes(dir: &Path, index: usize) -> Option<EpisodeNotes> {
    let bytes = std::fs::read(notes_path(dir, index as u64)).ok()?;
    serde_json::from_slice(&bytes).ok()
}

/// An episode's outcome from its notes: how the roll-out ended, and for an evaluation trial that
/// ran to its end, whether the task succeeded.
fn outcome_of(notes: Option<&EpisodeNotes>) -> EpisodeOutcome {
    match notes {
        None => EpisodeOutcome::Demonstration,
        Some(n) if n.recovered || n.end_state.is_none() => EpisodeOutcome::Interrupted,
        Some(n) => match n.end_state.as_deref() {
            Some("aborted") => EpisodeOutcome::Aborted,
            Some("faulted") => EpisodeOutcome::Faulted,
            _ if n.task_success == Some(false) => EpisodeOutcome::TaskFailed,
            _ => EpisodeOutcome::Completed,
        },
    }
}

pub(crate) fn summary(
    name: &str,
    dir: &Path,
    dataset: &Dataset,
    index: usize,
) -> (EpisodeSummary, Option<EpisodeNotes>) {
    let (from, to) = dataset.episodes[index];
    let fps = f64::from(dataset.info.fps.max(1));
    let notes = read_notes(dir, index);
    let outcome = outcome_of(notes.as_ref());
    let summary = EpisodeSummary {
        id: format!("{name}/{index}"),
        dataset: name.to_owned(),
        index: index as u64,
        frames: (to - from) as u64,
        fps,
        duration_s: (to - from) as f64 / fps,
        rollout_id: notes.as_ref().and_then(|n| n.rollout_id.clone()),
        policy: notes.as_ref().and_then(|n| n.policy.clone()),
        started_at_ms: notes.as_ref().and_then(|n| n.started_at_ms),
        outcome,
        has_predictions: dataset.info.features.contains_key(POLICY_PHASE_PROBS),
        flag: None,
    };
    (summary, notes)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_evaluation_trial_that_failed_its_task_is_not_shown_as_completed() {
        let notes = |end: &str, task_success: Option<bool>| EpisodeNotes {
            end_state: Some(end.to_owned()),
            task_success,
            ..EpisodeNotes::default()
        };
        assert_eq!(
            outcome_of(Some(&notes("completed", Some(false)))),
            EpisodeOutcome::TaskFailed
        );
        assert_eq!(
            outcome_of(Some(&notes("completed", Some(true)))),
            EpisodeOutcome::Completed
        );
        // A live roll-out has no task verdict: its outcome is how it ended.
        assert_eq!(
            outcome_of(Some(&notes("completed", None))),
            EpisodeOutcome::Completed
        );
        assert_eq!(
            outcome_of(Some(&notes("faulted", Some(false)))),
            EpisodeOutcome::Faulted
        );
        assert_eq!(outcome_of(None), EpisodeOutcome::Demonstration);
    }
}
