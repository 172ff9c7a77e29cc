//! The review page's words, in one place (its message catalogue): the episode list's, the
//! player's, the plots' legends, the exports', PhaseNet's, the flag's and the compare pane's.
//! The CSV's column names and the plots' readout are in `export.rs`. Builds on every target, so
//! its tests run natively.

use surgmoe_shared::rest::{EpisodeList, EpisodeOutcome, FlagReason};

/// A flag's reason in the list's one word.
pub fn flag_word(reason: FlagReason) -> &'static str {
    match reason {
        FlagReason::Relabel => "re-label",
        FlagReason::Exclude => "exclude",
    }
}

pub fn outcome_name(outcome: EpisodeOutcome) -> &'static str {
    match outcome {
        EpisodeOutcome::Completed => "completed",
        EpisodeOutcome::Aborted => "aborted",
        EpisodeOutcome::Faulted => "faulted",
        EpisodeOutcome::Interrupted => "interrupted",
        EpisodeOutcome::Demonstration => "demonstration",
        EpisodeOutcome::TaskFailed => "task failed",
    }
}

/// Why the list is empty, as true for this server as the list itself.
pub fn empty_text(list: &EpisodeList) -> String {
    match (list.records_rollouts, list.datasets.len()) {
        (true, _) => "No episodes yet: this server records every roll-out; an episode is listed \
                      here when its roll-out ends."
            .to_owned(),
        (false, 0) => "No episodes: this server was started without --record-dir (roll-outs) or \
                       --dataset DIR."
            .to_owned(),
        (false, _) => format!(
            "No episodes: the datasets this server serves ({}) hold none.",
            list.datasets.join(", ")
        ),
    }
}

// The episode list.

pub const EPISODES: &str = "Episodes";
pub const COL_EPISODE: &str = "episode";
pub const COL_ROLLOUT: &str = "roll-out";
pub const COL_OUTCOME: &str = "outcome";
pub const COL_FRAMES: &str = "frames";
pub const COL_SECONDS: &str = "s";
pub const COL_FLAG: &str = "flag";
pub const RECORDING: &str = "recording…";
pub const LOADING: &str = "loading…";

// The picture and its predicted path.

pub const NO_PATH: &str = "No predicted path to draw: the episode is a demonstration, or a recording made without its camera's geometry.";
pub const PATH_HIDDEN: &str = "The predicted path is hidden.";
pub const LEFT_EYE: &str = "left eye";
pub const RIGHT_EYE: &str = "right eye";

// The player.

pub const CURSOR_LABEL: &str = "frame of the episode";
pub const PAUSE: &str = "Pause (Space)";
pub const PLAY: &str = "Play (Space)";
pub const SPEED: &str = "speed ";
pub const LOOP: &str = " loop";
pub const SHOW_PATH: &str = " predicted path";
pub const COMPARE_WITH: &str = "compare with ";
pub const NO_COMPARE: &str = "—";

// The plots.

pub const HOVER_HINT: &str =
    "Hover over a plot to read its values; click or drag to move the cursor.";
pub const GATE_LEGEND: &str = "the gate's phase probabilities (in the phases' colours) and the gripper probability (white; 0.5 dashed)";
pub const GATE_NONE: &str = "no gate or gripper probabilities: a demonstration has no policy";
pub const ACTION_LEGEND: &str =
    "the recorded action: the tip's step each frame, mm (x, y, z as above)";
pub const BANDS_LEGEND: &str = "rows: the labeller's phases · the policy's predicted phases (recordings) · PhaseNet in this browser";

// PhaseNet and the exports.

pub const RUN_PHASENET: &str = "Run PhaseNet in the browser";
pub const CANCEL: &str = "Cancel";
pub const CSV_TITLE: &str =
    "The plotted series, one row per frame (with PhaseNet's probabilities where it ran)";
pub const DOWNLOAD_CSV: &str = "Download CSV";
pub const PARQUET_TITLE: &str =
    "The episode's frames and series as the dataset stores them (LeRobot v3.0 parquet)";
pub const DOWNLOAD_PARQUET: &str = "Download parquet";
pub const PHASENET_NOT_RUN: &str = "PhaseNet has not run on this episode";

// Saliency.

pub const SALIENCY: &str = "Saliency (AblationCAM)";

// The flag.

pub const FLAG: &str = "Flag";
pub const NOT_FLAGGED: &str = "Not flagged.";
pub const CLEAR_FLAG: &str = "Clear the flag";
pub const FLAG_TO: &str = "flag to ";
pub const NOTE: &str = "note ";
pub const NOTE_PLACEHOLDER: &str = "why (required)";
pub const REPLACE_FLAG: &str = "Replace the flag";
pub const FLAG_EPISODE: &str = "Flag the episode";
pub const VIEWER_FLAGS: &str =
    "Operators and supervisors flag episodes; a viewer sees their flags.";

// Compare.

pub const COMPARE_LOADING: &str = "loading the episode to compare…";

pub const TIP_PLOT_LABEL: &str = "plot of the tip's x, y and z in the camera frame in millimetres over the episode's seconds, with the gripper closed as a grey band and the supervisor's events as ticks";
pub const ACTION_PLOT_LABEL: &str =
    "plot of the recorded action, the tip's step per frame in x, y and z in millimetres";
pub const GATE_PLOT_LABEL: &str =
    "plot of the gate's five phase probabilities and the gripper probability, recordings only";
pub const BANDS_LABEL: &str =
    "phase bands over the episode: the labeller's, the policy's and PhaseNet's";

pub fn no_chunk(frame: usize) -> String {
    format!("No chunk at frame {frame} (the policy had not answered yet).")
}

pub fn chunk_drawn(frame: usize, steps: usize) -> String {
    format!(
        "The chunk the policy predicted at frame {frame}: {} over the left image.",
        crate::text::count(steps as u64, "step", "steps")
    )
}

pub fn no_images(why: &str) -> String {
    format!("No images: {why}")
}

pub fn export_failed(why: &str) -> String {
    format!("export failed: {why}")
}

pub fn phasenet_at_cursor(probabilities: &str) -> String {
    format!("PhaseNet at the cursor: {probabilities}")
}

pub fn phasenet_failed(why: &str) -> String {
    format!("PhaseNet failed: {why}")
}

pub fn confusion_heading(accuracy: f64) -> String {
    format!(
        "Confusion: labels × PhaseNet (accuracy {:.1} %)",
        accuracy * 100.0
    )
}

pub fn utilisation_heading(of: &str) -> String {
    format!("Utilisation: mean distribution of {of} per labelled phase")
}

pub fn disagreements_heading(segments: usize) -> String {
    format!(
        "Where PhaseNet and the labels disagree ({})",
        crate::text::count(segments as u64, "segment", "segments")
    )
}

/// The corner cells of the analysis tables.
pub const CONFUSION_CORNER: &str = "label \\ PhaseNet";
pub const UTILISATION_CORNER: &str = "label \\ expert";
/// Whose distribution the utilisation table shows: the policy's gate where the recording has
/// it, PhaseNet's otherwise.
pub const OF_THE_GATE: &str = "the policy's gate";
pub const OF_PHASENET: &str = "PhaseNet";

pub fn disagreement(first: usize, last: usize, label: &str, guess: &str) -> String {
    format!("frames {first}–{last}: label {label}, PhaseNet {guess}")
}

// The worker.

pub fn worker_cannot_start(why: &str) -> String {
    format!("cannot start the worker: {why}")
}

/// A worker's error event: a script that fails to load carries no message.
pub fn worker_stopped(message: &str) -> String {
    if message.is_empty() {
        "the worker could not load or stopped".to_owned()
    } else {
        format!("the worker stopped: {message}")
    }
}

// Saliency.

pub const SALIENCY_ALT: &str = "saliency overlay";

pub fn saliency_failed(why: &str) -> String {
    format!("saliency: {why}")
}

pub fn saliency_frame(frame: u64, label_phase: &str, gate_phase: Option<&str>) -> String {
    match gate_phase {
        Some(gate) => format!("frame {frame} · {label_phase} (gate: {gate})"),
        None => format!("frame {frame} · {label_phase}"),
    }
}

pub fn saliency_legend(checkpoint: &str) -> String {
    format!(
        "where the policy's predicted motion depends on the image, both eyes (blue: not at all, red: most) · {checkpoint}"
    )
}

// The flag's sentences.

pub fn flagged(by: &str, when: &str, reason: FlagReason, note: &str) -> String {
    format!("Flagged by {by} on {when} to {}: {note}", reason.describe())
}

pub fn flag_unreadable(why: &str) -> String {
    format!("cannot read the episode's flag: {why}")
}

pub fn not_flagged(why: &str) -> String {
    format!("not flagged: {why}")
}

pub fn flag_stays(why: &str) -> String {
    format!("the flag stays: {why}")
}

// The compare pane's sentences.

pub fn compared_ended(id: &str, duration_s: f64) -> String {
    format!("{id}: ended at {duration_s:.2} s")
}

pub fn compared_at(id: &str, frame: usize, time_s: f64, label: &str, predicted: &str) -> String {
    format!("{id}: frame {frame} · {time_s:.2} s · label {label} · predicted {predicted}")
}

pub fn compared_eye(id: &str) -> String {
    format!("left eye of {id}")
}

pub fn compared_bands(id: &str) -> String {
    format!("phase bands of {id} on the first episode's time axis: the labeller's and the policy's")
}

pub fn cannot_compare(why: &str) -> String {
    format!("cannot compare: {why}")
}

// The cursor's line and PhaseNet's progress.

pub fn at_cursor(
    frame: usize,
    time_s: f32,
    label: &str,
    predicted: &str,
    tip_m: [f32; 3],
    gripper_closed: bool,
) -> String {
    format!(
        "frame {frame} · {time_s:.2} s · label {label} · predicted {predicted} · tip ({:.1}, {:.1}, {:.1}) mm · gripper {}",
        tip_m[0] * 1e3,
        tip_m[1] * 1e3,
        tip_m[2] * 1e3,
        if gripper_closed { "closed" } else { "open" },
    )
}

pub fn phasenet_running(done: usize, frames: usize, rate: &str) -> String {
    format!(
        "PhaseNet: {done} of {}{rate}",
        crate::text::count(frames as u64, "frame", "frames")
    )
}

pub fn phasenet_done(frames: usize, rate: &str) -> String {
    format!(
        "PhaseNet: {}{rate}",
        crate::text::count(frames as u64, "frame", "frames")
    )
}

pub fn phasenet_cancelled(done: usize, frames: usize) -> String {
    format!(
        "PhaseNet cancelled at {done} of {}",
        crate::text::count(frames as u64, "frame", "frames")
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    fn list(records_rollouts: bool, datasets: &[&str]) -> EpisodeList {
        EpisodeList {
            episodes: Vec::new(),
            recording: None,
            records_rollouts,
            datasets: datasets.iter().map(|d| (*d).to_owned()).collect(),
        }
    }

    #[cfg(target_arch = "wasm32")]
    use wasm_bindgen_test::wasm_bindgen_test as test;

    #[test]
    fn the_empty_list_says_what_this_server_serves() {
        assert!(empty_text(&list(true, &["recordings"])).contains("records every roll-out"));
        assert!(empty_text(&list(false, &[])).contains("started without --record-dir"));
        let datasets = empty_text(&list(false, &["demos", "ex-vivo"]));
        assert!(datasets.contains("demos, ex-vivo"), "{datasets}");
        assert!(!datasets.contains("--record-dir"), "{datasets}");
    }

    #[test]
    fn a_worker_that_never_loaded_says_so_and_one_that_stopped_says_why() {
        assert_eq!(worker_stopped(""), "the worker could not load or stopped");
        assert_eq!(
            worker_stopped("out of memory"),
            "the worker stopped: out of memory"
        );
    }

    #[test]
    fn a_saliency_button_names_the_gates_phase_only_where_there_is_one() {
        assert_eq!(
            saliency_frame(12, "grasp", Some("approach")),
            "frame 12 · grasp (gate: approach)"
        );
        assert_eq!(saliency_frame(3, "reach", None), "frame 3 · reach");
    }
}
