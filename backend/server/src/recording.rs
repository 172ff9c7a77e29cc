//! The recorder: every roll-out, from its first approval to its end, becomes an episode of the
//! LeRobot v3.0 dataset under `--record-dir`.
//!
//! Columns: both eyes (the stream's JPEGs, so nothing is encoded twice), `action` (the tip's
//! executed displacement to the next frame in the camera frame, and the gripper state it led to),
//! `observation.state` (tip position, gripper), `phase` (the motion labeller's, over the whole
//! episode when it ends) and the extras below (what the policy predicted and what the supervisor
//! did). Frames are staged in batches of [`BATCH_FRAMES`] and an episode is committed atomically
//! by the dataset writer; a server killed mid-roll-out commits what was staged when it next
//! starts, losing at most the last batch.
//!
//! The recorder never slows the loop: the hub hands it frames through a bounded queue and a full
//! queue drops the frame (counted). A write error faults the roll-out (the supervisor's
//! `recording_failed`) and is shown in telemetry.

use std::path::{Path, PathBuf};
use std::sync::mpsc::{Receiver, SyncSender, TrySendError, sync_channel};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;

use bytes::Bytes;
use serde::{Deserialize, Serialize};
use surgmoe_models::dataset::{
    DatasetWriter, EncodedFrame as DatasetFrame, ExtraFeature, RecoveredEpisode, WriterOptions,
};
use surgmoe_runtime::live::Request;
use surgmoe_runtime::policy::MAX_CHUNK;
use surgmoe_shared::message::RecordingTelemetry;
use surgmoe_shared::{NUM_PHASES, StereoFrame};
use surgmoe_sim::labels::{LabellerParams, label_episode};

/// Frames per staged batch: what a crash may lose (one second at 30 fps).
pub const BATCH_FRAMES: usize = 30;
/// Frames the hub may queue for the writer before it drops them.
const QUEUE: usize = 120;
pub const TASK: &str = "grasp the bowel where the surgeon points and retract it";

pub const POLICY_ACTION: &str = "policy.action";
pub const POLICY_CHUNK: &str = "policy.chunk";
pub const POLICY_CHUNK_LEN: &str = "policy.chunk_len";
pub const POLICY_GRIPPER: &str = "policy.gripper";
pub const POLICY_PHASE_PROBS: &str = "policy.phase_probs";
pub const SUPERVISOR: &str = "supervisor.state";

/// The extra columns of a recording, in the order [`RecordedFrame::extras`] writes them.
pub fn extra_features() -> Vec<ExtraFeature> {
    vec![
        ExtraFeature::new(
            POLICY_ACTION,
            ["dx", "dy", "dz", "close"].map(str::to_owned),
        ),
        ExtraFeature::new(
            POLICY_CHUNK,
            (0..MAX_CHUNK).flat_map(|j| ["dx", "dy", "dz"].map(|a| format!("{a}{j}"))),
        ),
        ExtraFeature::new(POLICY_CHUNK_LEN, ["steps".to_owned()]),
        ExtraFeature::new(POLICY_GRIPPER, ["prob".to_owned(), "close".to_owned()]),
        ExtraFeature::new(
            POLICY_PHASE_PROBS,
            surgmoe_shared::Phase::ALL.map(|p| p.key().to_owned()),
        ),
        ExtraFeature::new(
            SUPERVISOR,
            ["rollout_state".to_owned(), "events".to_owned()],
        ),
    ]
}

/// One frame as the hub hands it over.
#[derive(Debug, Clone)]
pub struct RecordedFrame {
    /// The stream's binary stereo frame (both JPEGs).
    pub stereo: Bytes,
    /// The display view as the stream showed it last (a stereo frame), for a recording that
    /// keeps it.
    pub display: Option<Bytes>,
    pub tip_camera_m: [f64; 3],
    pub gripper_closed: bool,
    /// The policy's ensembled action for now and its gripper command.
    pub policy_action: [f32; 4],
    /// The raw chunk's per-step deltas (up to [`MAX_CHUNK`]) and their count.
    pub chunk: Vec<[f32; 3]>,
    pub gripper_prob: f32,
    pub gripper_close: bool,
    pub phase_probs: [f32; NUM_PHASES],
    /// The roll-out's state (its index in the protocol's order) and the supervisor events since
    /// the previous frame.
    pub rollout_state: u8,
    pub events: u32,
}

impl RecordedFrame {
    /// A frame of the loop: the stereo bytes, the rig after the cycle, the policy's output (a
    /// failed one counts as none), the roll-out's state and the supervisor events since the last
    /// frame.
    pub fn of_cycle(
        stereo: Bytes,
        status: &surgmoe_runtime::rig::RigStatus,
        output: Option<&surgmoe_runtime::policy::PolicyOutput>,
        rollout_state: u8,
        events: u32,
    ) -> RecordedFrame {
        let output = output.filter(|o| o.ok);
        RecordedFrame {
            stereo,
            display: None,
            tip_camera_m: status.tip_camera_m,
            gripper_closed: status.gripper_closed,
            policy_action: output.map_or([0.0; 4], |o| {
                let d = o.delta_camera_m.map(|v| v as f32);
                [d[0], d[1], d[2], f32::from(u8::from(o.close))]
            }),
            chunk: output.map_or_else(Vec::new, |o| o.chunk.deltas().to_vec()),
            gripper_prob: output.map_or(0.0, |o| o.gripper_prob),
            gripper_close: output.is_some_and(|o| o.close),
            phase_probs: output.and_then(|o| o.phase_probs).unwrap_or_default(),
            rollout_state,
            events,
        }
    }

    /// The extra columns' values, in [`extra_features`]' order (non-finite values as 0).
    pub fn extras(&self) -> Vec<f32> {
        let mut out = Vec::with_capacity(4 + MAX_CHUNK * 3 + 1 + 2 + NUM_PHASES + 2);
        out.extend(self.policy_action);
        for j in 0..MAX_CHUNK {
            out.extend(self.chunk.get(j).copied().unwrap_or([0.0; 3]));
        }
        out.push(self.chunk.len().min(MAX_CHUNK) as f32);
        out.extend([self.gripper_prob, f32::from(u8::from(self.gripper_close))]);
        out.extend(self.phase_probs);
        out.extend([f32::from(self.rollout_state), self.events as f32]);
        out.iter_mut()
            .filter(|v| !v.is_finite())
            .for_each(|v| *v = 0.0);
        out
    }
}

/// What the server keeps beside each episode: `meta/surgmoe/episode-NNNNNN.json`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct EpisodeNotes {
    pub episode_index: u64,
    pub rollout_id: Option<String>,
    pub policy: Option<String>,
    pub started_at_ms: Option<u64>,
    pub ended_at_ms: Option<u64>,
    /// How the roll-out ended (`completed`, `aborted`, `faulted`), and why.
    pub end_state: Option<String>,
    pub end_reason: Option<String>,
    /// The supervisor's decisions during the recording, as the protocol sends them.
    pub events: Vec<serde_json::Value>,
    /// Frames the recorder dropped during it.
    pub frames_dropped: u64,
    /// Committed when the server next started, after a crash (the last batch may be missing).
    pub recovered: bool,
    /// A write failed during the recording: the episode holds the frames staged before it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub write_error: Option<String>,
    /// Evaluation trials (`surgmoe eval record`): whether the task succeeded end to end.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub task_success: Option<bool>,
    /// The camera's left eye, so that review can draw the recorded chunks over the picture.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub left_eye: Option<surgmoe_runtime::rig::LeftEye>,
}

pub fn notes_path(root: &Path, episode: u64) -> PathBuf {
    root.join(format!("meta/surgmoe/episode-{episode:06}.json"))
}

enum Message {
    Begin(EpisodeNotes),
    Frame(Box<RecordedFrame>),
    End(EpisodeNotes),
    Shutdown(EpisodeNotes),
}

#[derive(Debug, thiserror::Error)]
pub enum RecordError {
    #[error("recording to {dir}: {source}")]
    Dataset {
        dir: PathBuf,
        source: surgmoe_models::ModelError,
    },
    #[error("cannot start the recorder thread: {0}")]
    Thread(std::io::Error),
}

/// The recorder's handle in the hub.
#[derive(Debug)]
pub struct Recorder {
    dir: PathBuf,
    record_display: bool,
    queue: SyncSender<Message>,
    status: Arc<Mutex<RecordingTelemetry>>,
    thread: Mutex<Option<JoinHandle<()>>>,
}

fn lock<T>(mutex: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    mutex
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner)
}

/// The display view's image features, in a recording that keeps it.
pub const DISPLAY_LEFT: &str = "observation.images.display_left";
pub const DISPLAY_RIGHT: &str = "observation.images.display_right";

fn writer_options(data_file_mb: u64, record_display: bool) -> WriterOptions {
    let mut options = WriterOptions::new(30, TASK);
    if record_display {
        options.extra_images = vec![DISPLAY_LEFT.to_owned(), DISPLAY_RIGHT.to_owned()];
    }
    options.batch_frames = BATCH_FRAMES;
    options.data_file_bytes = data_file_mb.max(1) * 1024 * 1024;
    // The JPEGs are decoded for statistics one frame in ten (LeRobot samples too).
    options.image_stats_every = 10;
    options.extras = extra_features();
    options
}

/// Opens the dataset, committing (and noting as recovered) an episode a crash or a failed
/// commit left staged.
fn open_writer(
    dir: &Path,
    options: &WriterOptions,
) -> Result<(DatasetWriter, Vec<RecoveredEpisode>), surgmoe_models::ModelError> {
    let mut relabel = |states: &[[f32; 4]]| labels(states);
    let (writer, recovered) = DatasetWriter::open(dir, options.clone(), &mut relabel)?;
    for episode in &recovered {
        let path = notes_path(dir, episode.episode_index as u64);
        let mut notes: EpisodeNotes = std::fs::read(&path)
            .ok()
            .and_then(|b| serde_json::from_slice(&b).ok())
            .unwrap_or_default();
        notes.episode_index = episode.episode_index as u64;
        notes.recovered = true;
        if let Err(error) = write_notes(&path, &notes) {
            tracing::warn!(path = %path.display(), %error, "cannot write the episode's notes");
        }
        tracing::warn!(
            episode = episode.episode_index,
            frames = episode.frames,
            "committed an episode a crash or a failed write left staged"
        );
    }
    Ok((writer, recovered))
}

impl Recorder {
    /// Opens (or creates) the dataset in `dir`, committing an episode a crash left staged, and
    /// starts the writer thread. `runtime` is where a write error is reported (it faults the
    /// roll-out).
    pub fn open(
        dir: &Path,
        data_file_mb: u64,
        record_display: bool,
        runtime: SyncSender<Request>,
    ) -> Result<(Recorder, Vec<RecoveredEpisode>), RecordError> {
        let options = writer_options(data_file_mb, record_display);
        let (writer, recovered) =
            open_writer(dir, &options).map_err(|source| RecordError::Dataset {
                dir: dir.to_owned(),
                source,
            })?;
        let status = Arc::new(Mutex::new(RecordingTelemetry {
            active: false,
            episode_index: writer.episodes().checked_sub(1).map(|e| e as u64),
            frames: 0,
            frames_handed: 0,
            frames_dropped: 0,
            episodes: writer.episodes() as u64,
            error: None,
        }));
        let (queue, messages) = sync_channel(QUEUE);
        let thread_status = Arc::clone(&status);
        let thread = std::thread::Builder::new()
            .name("surgmoe-episodes".into())
            .spawn(move || write_loop(writer, &options, &messages, &thread_status, &runtime))
            .map_err(RecordError::Thread)?;
        Ok((
            Recorder {
                dir: dir.to_owned(),
                record_display,
                queue,
                status,
                thread: Mutex::new(Some(thread)),
            },
            recovered,
        ))
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// Whether the recording keeps the display view as well as the policy's input.
    pub fn records_display(&self) -> bool {
        self.record_display
    }

    pub fn status(&self) -> RecordingTelemetry {
        lock(&self.status).clone()
    }

    /// Starts an episode; answers its index. Blocks only on the queue (never in the loop).
    pub fn begin(&self, notes: EpisodeNotes) -> Option<u64> {
        let index = {
            let mut status = lock(&self.status);
            let index = status.episodes;
            status.active = true;
            status.episode_index = Some(index);
            status.frames = 0;
            status.frames_handed = 0;
            index
        };
        self.queue.send(Message::Begin(notes)).ok()?;
        Some(index)
    }

    /// The episode being recorded, as the writer began it (`None`: the roll-out is not being
    /// recorded, its start failed); before the writer has taken the start, the index `begin`
    /// answered.
    pub fn current_episode(&self) -> Option<u64> {
        let status = lock(&self.status);
        status.episode_index.filter(|_| status.active)
    }

    /// Queues a frame of the open episode; a full queue drops it (counted).
    pub fn frame(&self, frame: RecordedFrame) {
        lock(&self.status).frames_handed += 1;
        match self.queue.try_send(Message::Frame(Box::new(frame))) {
            Ok(()) => {}
            Err(TrySendError::Full(_) | TrySendError::Disconnected(_)) => {
                lock(&self.status).frames_dropped += 1;
            }
        }
    }

    /// Ends the open episode; the writer labels and commits it.
    pub fn end(&self, notes: EpisodeNotes) {
        lock(&self.status).active = false;
        let _ = self.queue.send(Message::End(notes));
    }

    /// Commits the open episode (if any) and stops the writer thread.
    pub fn shutdown(&self, notes: EpisodeNotes) {
        let _ = self.queue.send(Message::Shutdown(notes));
        if let Some(thread) = lock(&self.thread).take() {
            let _ = thread.join();
        }
        lock(&self.status).active = false;
    }
}

/// The motion labeller's phases for a recorded episode's states.
pub fn labels(states: &[[f32; 4]]) -> Vec<u8> {
    let tips: Vec<[f64; 3]> = states
        .iter()
        .map(|s| [f64::from(s[0]), f64::from(s[1]), f64::from(s[2])])
        .collect();
    let closed: Vec<bool> = states.iter().map(|s| s[3] > 0.5).collect();
    label_episode(&tips, &closed, LabellerParams::default())
        .into_iter()
        .map(surgmoe_shared::Phase::id)
        .collect()
}

/// Writes an episode's notes atomically.
pub fn write_notes(path: &Path, notes: &EpisodeNotes) -> std::io::Result<()> {
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir)?;
    }
    let tmp = path.with_extension("json.tmp");
    std::fs::write(&tmp, serde_json::to_vec_pretty(notes)?)?;
    std::fs::rename(&tmp, path)
}

/// The episode being written: one frame is held back until the next shows where the tip went.
struct Open {
    index: u64,
    notes: EpisodeNotes,
    held_back: Option<DatasetFrame>,
    states: Vec<[f32; 4]>,
    dropped_at_start: u64,
    /// A write failed: the rest of the episode is ignored and what was staged is kept.
    write_error: Option<String>,
    /// The writer began it (false: its start failed and the roll-out goes unrecorded).
    begun: bool,
}

impl Open {
    fn begun(index: u64, notes: EpisodeNotes, dropped_at_start: u64) -> Open {
        Open {
            index,
            notes,
            held_back: None,
            states: Vec::new(),
            dropped_at_start,
            write_error: None,
            begun: true,
        }
    }

    /// A roll-out the recorder could not begin: held as open so that its failure lasts until
    /// the roll-out ends.
    fn not_recorded(notes: EpisodeNotes, error: String) -> Open {
        Open {
            index: 0,
            notes,
            held_back: None,
            states: Vec::new(),
            dropped_at_start: 0,
            write_error: Some(error),
            begun: false,
        }
    }
}

fn write_loop(
    mut writer: DatasetWriter,
    options: &WriterOptions,
    messages: &Receiver<Message>,
    status: &Mutex<RecordingTelemetry>,
    runtime: &SyncSender<Request>,
) {
    // Retried until the loop takes it: losing a report would hide a failure (or a recovery).
    let report = |ok: bool| {
        let mut message = Request::EpisodesRecordingOk(ok);
        loop {
            match runtime.try_send(message) {
                Ok(()) => break,
                Err(TrySendError::Full(m)) => {
                    message = m;
                    std::thread::sleep(std::time::Duration::from_millis(1));
                }
                Err(TrySendError::Disconnected(_)) => break,
            }
        }
    };
    // A write failed: the roll-out faulted, and the loop keeps faulting new ones (it carries the
    // flag into each) until the recorder says it can write again, which it says only between
    // roll-outs, after the failed roll-out's End, with nothing left staged.
    let failed = std::cell::Cell::new(false);
    let fail = |error: &dyn std::fmt::Display| {
        tracing::error!(%error, "the recorder cannot write; faulting the roll-out");
        lock(status).error = Some(error.to_string());
        failed.set(true);
        report(false);
    };
    let root = writer.root().to_owned();
    let mut open: Option<Open> = None;
    // A failed commit (or a failed start) left the writer in doubt: it is opened again (which
    // commits a staged episode, as after a crash) before it writes anything else. Retried at
    // most once a second, so the recorder recovers by itself once the disk has room.
    let mut stranded = false;
    let last_reopen = std::cell::Cell::new(None::<std::time::Instant>);
    let try_reopen = |writer: &mut DatasetWriter, stranded: &mut bool| {
        if last_reopen
            .get()
            .is_some_and(|at| at.elapsed() < std::time::Duration::from_secs(1))
        {
            return;
        }
        last_reopen.set(Some(std::time::Instant::now()));
        if let Some(reopened) = reopen(&root, options, status) {
            *writer = reopened;
            *stranded = false;
        }
    };
    loop {
        let message = if stranded && open.is_none() {
            match messages.recv_timeout(std::time::Duration::from_secs(1)) {
                Ok(message) => Some(message),
                Err(std::sync::mpsc::RecvTimeoutError::Timeout) => None,
                Err(std::sync::mpsc::RecvTimeoutError::Disconnected) => return,
            }
        } else {
            match messages.recv() {
                Ok(message) => Some(message),
                Err(_) => break,
            }
        };
        match message {
            None => {}
            Some(Message::Begin(notes)) => {
                if let Some(previous) = open.take() {
                    stranded |= !finish(
                        &mut writer,
                        previous,
                        EpisodeNotes::default(),
                        status,
                        &fail,
                    );
                }
                if stranded {
                    last_reopen.set(None);
                    try_reopen(&mut writer, &mut stranded);
                }
                let begun = if stranded {
                    Err("an earlier episode is still staged and cannot be committed".to_owned())
                } else {
                    writer.begin_episode().map_err(|e| e.to_string())
                };
                match begun {
                    Ok(index) => {
                        // Written now as well, so an episode recovered after a crash knows its
                        // roll-out.
                        let mut started = notes.clone();
                        started.episode_index = index as u64;
                        let path = notes_path(writer.root(), index as u64);
                        if let Err(error) = write_notes(&path, &started) {
                            tracing::warn!(path = %path.display(), %error, "cannot write the episode's notes");
                        }
                        let mut status = lock(status);
                        // What the hub guessed at `begin`, made true.
                        status.episode_index = Some(index as u64);
                        open = Some(Open::begun(index as u64, notes, status.frames_dropped));
                    }
                    Err(error) => {
                        fail(&error);
                        // Checked again (by opening the writer afresh) before it is trusted,
                        // and held open as unrecorded until this roll-out's End, so the
                        // failure cannot be cleared while the roll-out runs.
                        stranded = true;
                        open = Some(Open::not_recorded(notes, error));
                        lock(status).episode_index = None;
                    }
                }
            }
            Some(Message::Frame(frame)) => {
                let Some(episode) = open.as_mut().filter(|o| o.write_error.is_none()) else {
                    continue;
                };
                let Some(current) = dataset_frame(&frame, !options.extra_images.is_empty()) else {
                    lock(status).frames_dropped += 1;
                    continue;
                };
                if let Some(mut previous) = episode.held_back.take() {
                    previous.action = executed(&previous.state, &current.state);
                    if let Err(error) = writer.push_encoded(previous) {
                        episode.write_error = Some(error.to_string());
                        fail(&error);
                        continue;
                    }
                }
                episode.states.push(current.state);
                episode.held_back = Some(current);
                lock(status).frames = episode.states.len() as u64;
            }
            Some(Message::End(notes)) => {
                if let Some(episode) = open.take() {
                    stranded |= !finish(&mut writer, episode, notes, status, &fail);
                }
            }
            Some(Message::Shutdown(notes)) => {
                if let Some(episode) = open.take() {
                    finish(&mut writer, episode, notes, status, &fail);
                }
                return;
            }
        }
        if stranded && open.is_none() {
            try_reopen(&mut writer, &mut stranded);
        }
        // Between roll-outs, with nothing left staged: the next roll-out may record again.
        if failed.get() && !stranded && open.is_none() {
            failed.set(false);
            lock(status).error = None;
            tracing::info!("the recorder can write again");
            report(true);
        }
    }
    if let Some(episode) = open.take() {
        finish(&mut writer, episode, EpisodeNotes::default(), status, &fail);
    }
}

/// The tip's displacement from `from` to `to` and the gripper state it led to.
pub fn executed(from: &[f32; 4], to: &[f32; 4]) -> [f32; 4] {
    [to[0] - from[0], to[1] - from[1], to[2] - from[2], to[3]]
}

/// The writer's frame; `None` (the frame is dropped, counted) for one it cannot take: a bad
/// stereo frame, a non-finite state, or no display view where the recording keeps it.
fn dataset_frame(frame: &RecordedFrame, with_display: bool) -> Option<DatasetFrame> {
    let stereo = StereoFrame::decode(&frame.stereo).ok()?;
    let extra_images = if with_display {
        let display = StereoFrame::decode(frame.display.as_ref()?).ok()?;
        let size = (u32::from(display.width), u32::from(display.height));
        vec![
            (display.left_jpeg.to_vec(), size),
            (display.right_jpeg.to_vec(), size),
        ]
    } else {
        Vec::new()
    };
    let tip = frame.tip_camera_m.map(|v| v as f32);
    let state = [
        tip[0],
        tip[1],
        tip[2],
        f32::from(u8::from(frame.gripper_closed)),
    ];
    if state.iter().any(|v| !v.is_finite()) {
        return None;
    }
    Some(DatasetFrame {
        left: stereo.left_jpeg.to_vec(),
        right: stereo.right_jpeg.to_vec(),
        size: (u32::from(stereo.width), u32::from(stereo.height)),
        action: [0.0, 0.0, 0.0, state[3]],
        state,
        phase: 0,
        extras: frame.extras(),
        extra_images,
    })
}

/// Opens the writer afresh after a failure (committing what a failed commit left staged, its
/// notes as `finish` wrote them); `None` while it still cannot (the error is in the status,
/// logged once per distinct error).
fn reopen(
    root: &Path,
    options: &WriterOptions,
    status: &Mutex<RecordingTelemetry>,
) -> Option<DatasetWriter> {
    let mut relabel = |states: &[[f32; 4]]| labels(states);
    match DatasetWriter::open(root, options.clone(), &mut relabel) {
        Ok((writer, committed)) => {
            for episode in committed {
                tracing::warn!(
                    episode = episode.episode_index,
                    frames = episode.frames,
                    "committed the frames an episode staged before its write failed"
                );
            }
            let mut status = lock(status);
            status.episodes = writer.episodes() as u64;
            status.episode_index = writer.episodes().checked_sub(1).map(|e| e as u64);
            Some(writer)
        }
        Err(error) => {
            let error = error.to_string();
            let mut status = lock(status);
            if status.error.as_deref() != Some(error.as_str()) {
                tracing::warn!(%error, "the recorder cannot open its dataset yet; retried every second");
                status.error = Some(error);
            }
            None
        }
    }
}

/// Commits the episode; answers false when a failed commit left it staged (the writer must be
/// opened again before it writes anything else). The notes are written first, with how the
/// roll-out ended, so an episode that a later open commits keeps them.
fn finish(
    writer: &mut DatasetWriter,
    mut episode: Open,
    end: EpisodeNotes,
    status: &Mutex<RecordingTelemetry>,
    fail: &dyn Fn(&dyn std::fmt::Display),
) -> bool {
    let mut write_error = episode.write_error.take();
    if !episode.begun {
        // Never recorded: nothing staged, no notes.
        return true;
    }
    if write_error.is_none()
        && let Some(last) = episode.held_back.take()
    {
        // The last frame: nothing followed it.
        if let Err(error) = writer.push_encoded(last) {
            fail(&error);
            write_error = Some(error.to_string());
        }
    }
    let path = notes_path(writer.root(), episode.index);
    let mut notes = episode.notes;
    notes.episode_index = episode.index;
    notes.ended_at_ms = end.ended_at_ms;
    notes.end_state = end.end_state;
    notes.end_reason = end.end_reason;
    notes.events = end.events;
    notes.frames_dropped = lock(status).frames_dropped - episode.dropped_at_start;
    notes.write_error.clone_from(&write_error);
    let save = |notes: &EpisodeNotes| {
        if let Err(error) = write_notes(&path, notes) {
            tracing::warn!(path = %path.display(), %error, "cannot write the episode's notes");
        }
    };
    save(&notes);
    let committed = if write_error.is_some() {
        // A write failed: what reached the disk is kept, and the notes say why it is short.
        let mut relabel = |states: &[[f32; 4]]| labels(states);
        match writer.end_episode_staged(&mut relabel) {
            Ok(kept) => kept.map(|k| (k.episode_index, k.frames)),
            Err(error) => {
                tracing::error!(%error, "cannot commit what the episode staged; kept staged for the next open");
                // The episode will exist once the writer is opened again: the next one's index
                // counts it.
                lock(status).episodes += 1;
                return false;
            }
        }
    } else if episode.states.is_empty() {
        let _ = writer.discard_episode();
        None
    } else {
        let phases = labels(&episode.states);
        match writer.end_episode(Some(&phases)) {
            Ok(index) => Some((index, episode.states.len())),
            Err(error) => {
                fail(&error);
                notes.write_error = Some(error.to_string());
                save(&notes);
                lock(status).episodes += 1;
                return false;
            }
        }
    };
    let Some((index, frames)) = committed else {
        // Nothing was kept: no notes for an episode that does not exist.
        let _ = std::fs::remove_file(&path);
        return true;
    };
    if index as u64 != episode.index {
        notes.episode_index = index as u64;
        let moved = notes_path(writer.root(), index as u64);
        if let Err(error) = write_notes(&moved, &notes) {
            tracing::warn!(path = %moved.display(), %error, "cannot write the episode's notes");
        }
    }
    let mut status = lock(status);
    status.episodes = writer.episodes() as u64;
    status.episode_index = Some(index as u64);
    tracing::info!(episode = index, frames, "episode recorded");
    true
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn extras_match_the_declared_features() {
        let frame = RecordedFrame {
            stereo: Bytes::new(),
            display: None,
            tip_camera_m: [0.0; 3],
            gripper_closed: false,
            policy_action: [0.001, 0.0, 0.0, 1.0],
            chunk: vec![[0.001, 0.0, 0.0]; 7],
            gripper_prob: f32::NAN,
            gripper_close: true,
            phase_probs: [0.2; NUM_PHASES],
            rollout_state: 2,
            events: 1,
        };
        let extras = frame.extras();
        let width: usize = extra_features().iter().map(ExtraFeature::width).sum();
        assert_eq!(extras.len(), width);
        assert!(extras.iter().all(|v| v.is_finite()), "a NaN is stored as 0");
        assert_eq!(extras[4 + MAX_CHUNK * 3], 7.0, "the chunk's length");
    }

    #[test]
    fn the_action_is_what_the_tip_did() {
        assert_eq!(
            executed(&[0.0, 0.0, 0.1, 0.0], &[0.001, -0.002, 0.1, 1.0]),
            [0.001, -0.002, 0.0, 1.0]
        );
    }
}
