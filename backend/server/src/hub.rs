//! The hub: the server's side of the live loop (DESIGN §7, STYLE §3).
//!
//! It holds the runtime's handles (the request queue, the snapshot, frame and output watches, the
//! event broadcast) and turns what the loop publishes into protocol messages, each encoded once
//! and shared by every client:
//!
//! ```text
//! frames watch ──JPEG per eye (blocking pool)──▶ watch<Bytes>       ─┐
//! outputs watch ──prediction JSON──────────────▶ watch<Utf8Bytes>   ─┼─▶ each /ws/stream client
//! snapshots watch ──telemetry JSON at 30 Hz────▶ watch<Utf8Bytes>   ─┤   (newest only; gaps are
//! events broadcast ──registry, audit───────────▶ broadcast<Utf8Bytes>┘    counted as drops)
//! ```
//!
//! A slow client never slows any of this: watches keep only the newest value and the broadcast
//! drops the oldest. The hub decides nothing about motion: commands go to the supervisor, which
//! accepts or refuses them; the hub only checks what the API adds (roll-out ids, the lease).

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicI64, AtomicU64, Ordering};
use std::sync::mpsc::{SyncSender, TrySendError};
use std::sync::{Arc, Mutex};
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use axum::extract::ws::Utf8Bytes;
use bytes::Bytes;
use surgmoe_runtime::clock::{MonotonicClock, Stamp};
use surgmoe_runtime::frame::Frame;
use surgmoe_runtime::live::{
    AbortSwitch, CommandError, LiveRuntime, Request, RolloutEvent, Snapshot,
};
use surgmoe_runtime::policy::PolicyOutput;
use surgmoe_runtime::rig::LeftEye;
use surgmoe_runtime::supervisor::{
    ApprovalGate, Cause, Command, DeadmanPosition, Gate, Refusal, State, SupervisorEvent,
};
use surgmoe_shared::frame::StereoFrame;
use surgmoe_shared::message::{
    DeadmanStatus, EnablingPosition, LoopTiming, PolicyTelemetry, Prediction, RobotState, Role,
    RolloutUpdate, SafetyFault, SafetyState, ServerMessage, SupervisorEventNotice, Telemetry,
    WireMessage as _,
};
use surgmoe_shared::rest::{
    FaultAcknowledgement, PendingApproval, RolloutState, RolloutStatus, StartRolloutRequest,
    StereoSourceKind,
};
use surgmoe_shared::video::StreamVideo;
use tokio::sync::{broadcast, oneshot, watch};

use crate::audit::{AuditKind, AuditTrail};
use crate::auth::Caller;
use crate::recording::{EpisodeNotes, RecordedFrame, Recorder};
use crate::rollouts::{NewRollout, Registry, RolloutRecord};
use crate::video::VideoStreams;
use surgmoe_sim::labels::{LabellerParams, LiveLabeller};

/// Telemetry rate: the frame rate of the phantom and of the paper's policy.
pub const TELEMETRY_PERIOD: Duration = Duration::from_millis(33);
/// JPEG quality of the streamed eyes (the policy sees the raw images, not these).
pub const STREAM_JPEG_QUALITY: u8 = 85;
/// Ordered notices (roll-out updates, supervisor events) a client may fall behind by before it
/// starts losing the oldest.
const NOTICE_QUEUE: usize = 1024;
/// The longest time limit a roll-out may ask for.
pub const MAX_DURATION_LIMIT_S: f64 = 3600.0;
/// How long an abort waits for the loop to show the roll-out ended before it answers 503 (the
/// servo reads the abort within one cycle, 2–8 ms; this is for a loop that hangs).
pub const ABORT_CONFIRM: Duration = Duration::from_secs(1);
/// How long the answer to a retried approval waits for the loop's next snapshot (one servo
/// cycle is 2-33 ms).
const APPROVE_SETTLE: Duration = Duration::from_millis(100);

/// What the server runs, for the API and the telemetry.
#[derive(Debug, Clone)]
pub struct LiveSetup {
    pub source: StereoSourceKind,
    /// Name of the loaded policy (`expert` or the checkpoint's name).
    pub policy: String,
    /// `expert`, `moe_act` or `act`.
    pub policy_kind: String,
    /// The checkpoint directory (absent for the expert and random-weight presets).
    pub policy_path: Option<String>,
    /// The left eye's pinhole, to project the predicted trajectory (phantom; unknown on hardware).
    pub left_eye: Option<LeftEye>,
    /// What enables motion (the console's control, or the arm's enabling device).
    pub deadman: surgmoe_shared::rest::DeadmanKind,
    /// How many pictures a second the stream shows (the display view's rate): the H.264
    /// encoders' frame rate, which their bitrate control spends the cap over.
    pub stream_fps: u32,
    /// Whether viewers may ask for H.264 (`serve --stream-h264`; it also needs an encoder).
    pub stream_h264: bool,
}

/// One stereo frame as it goes on the wire.
#[derive(Debug, Clone)]
pub struct EncodedFrame {
    pub index: u64,
    /// Counts encoded frames: a client's gaps in it are frames it skipped (gaps in `index` also
    /// count frames the encoder itself skipped).
    pub seq: u64,
    pub bytes: Bytes,
}

/// The operator who holds the control lease.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Lease {
    pub session: String,
    pub user: String,
}

/// Why the hub refused a request (before or after the supervisor).
#[derive(Debug, thiserror::Error)]
pub enum HubError {
    #[error("there is no roll-out {id}")]
    NotFound { id: String },
    #[error("{0}")]
    InvalidRequest(String),
    #[error("{0}")]
    InvalidState(String),
    /// A valid request that this server's setup (its rig, its policy) cannot serve.
    #[error("{0}")]
    Conflict(String),
    #[error("{holder} holds the control lease; only that operator may {action}")]
    LeaseHeld {
        holder: String,
        action: &'static str,
    },
    #[error(transparent)]
    Command(#[from] CommandError),
    /// The audit log cannot be written: nothing starts and nothing is approved (fail closed).
    #[error(
        "the audit log cannot be written ({detail}); nothing is started or approved until it can, and a live roll-out holds"
    )]
    AuditUnavailable { detail: String },
    /// The abort is latched but the loop did not show the roll-out ended in time (a hung loop):
    /// it aborts when the loop next runs a cycle.
    #[error(
        "abort of roll-out {id} requested; the loop has not confirmed it within {waited_ms} ms (the abort stays latched)"
    )]
    AbortUnconfirmed { id: String, waited_ms: u64 },
}

/// Counters for `/metrics`.
#[derive(Debug, Default)]
pub struct Metrics {
    pub frames_encoded: AtomicU64,
    /// H.264 access units encoded, all rungs, and pictures a rung failed to encode.
    pub video_units_encoded: AtomicU64,
    pub video_encode_failures: AtomicU64,
    /// Pictures the H.264 encoders skipped because the previous was still being encoded.
    pub video_pictures_skipped: AtomicU64,
    /// Time spent encoding the display view for the stream: both eyes as JPEG, and one picture
    /// for every H.264 rung.
    pub jpeg_encode: Durations,
    pub h264_encode: Durations,
    /// Rendered or captured frames the encoder skipped because a newer one had arrived.
    pub frames_not_encoded: AtomicU64,
    pub frame_encode_failures: AtomicU64,
    /// Frames a stream client never got because a newer one replaced it.
    pub frames_dropped: AtomicU64,
    pub frames_sent: AtomicU64,
    /// Notices a lagging client lost.
    pub notices_dropped: AtomicU64,
    /// Supervisor events the hub itself lost (reconciled from the snapshot).
    pub events_lagged: AtomicU64,
    pub telemetry_invalid: AtomicU64,
    pub predictions_invalid: AtomicU64,
    /// Connected clients: [stream, control] × [operator, supervisor, viewer].
    pub clients: [[AtomicI64; 3]; 2],
    /// Holds and faults by cause code.
    pub causes: Mutex<BTreeMap<&'static str, u64>>,
    /// Each connected stream client's counters, by session.
    pub stream_clients: Mutex<BTreeMap<String, Arc<ClientCounters>>>,
    /// Forward-pass latency histogram (ms edges below) and its sum.
    pub inference: Mutex<LatencyHistogram>,
}

/// A count of timed operations and their total time.
#[derive(Debug, Default)]
pub struct Durations {
    pub count: AtomicU64,
    pub total_ns: AtomicU64,
}

impl Durations {
    pub fn add(&self, took: Duration) {
        self.count.fetch_add(1, Ordering::Relaxed);
        self.total_ns.fetch_add(
            u64::try_from(took.as_nanos()).unwrap_or(u64::MAX),
            Ordering::Relaxed,
        );
    }
}

/// One stream client's counters.
#[derive(Debug)]
pub struct ClientCounters {
    pub role: Role,
    /// The picture this client's stream carries.
    pub video: StreamVideo,
    pub frames_sent: AtomicU64,
    pub frames_dropped: AtomicU64,
    /// The encoder sequence number of the last frame handed to this client's socket.
    pub last_seq: AtomicU64,
}

impl ClientCounters {
    /// Encoded frames this client has not been given yet: 0 or 1 for a client that keeps up;
    /// growing while its socket is stalled (its skip count is only known once it drains).
    /// `encoded`: the JPEG frames encoded, or for an H.264 client its rung's access units.
    pub fn behind(&self, encoded: u64) -> u64 {
        encoded.saturating_sub(self.last_seq.load(Ordering::Relaxed))
    }
}

/// Upper edges of the inference latency histogram, ms.
pub const INFERENCE_BUCKETS_MS: [f64; 10] =
    [1.0, 2.0, 5.0, 10.0, 20.0, 33.0, 50.0, 100.0, 250.0, 1000.0];

#[derive(Debug, Clone, Default, PartialEq)]
pub struct LatencyHistogram {
    pub counts: [u64; INFERENCE_BUCKETS_MS.len() + 1],
    pub sum_ms: f64,
    pub count: u64,
}

impl LatencyHistogram {
    fn record(&mut self, ms: f64) {
        let bucket = INFERENCE_BUCKETS_MS
            .iter()
            .position(|edge| ms <= *edge)
            .unwrap_or(INFERENCE_BUCKETS_MS.len());
        self.counts[bucket] += 1;
        self.sum_ms += ms;
        self.count += 1;
    }
}

/// Which counter of [`Metrics::clients`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Channel {
    Stream = 0,
    Control = 1,
}

pub fn role_index(role: Role) -> usize {
    match role {
        Role::Operator => 0,
        Role::Supervisor => 1,
        Role::Viewer => 2,
    }
}

/// Outputs per second, from the spacing of the last outputs (an EWMA).
#[derive(Debug, Default)]
struct RateMeter {
    last: Option<Stamp>,
    period_s: Option<f64>,
}

impl RateMeter {
    fn tick(&mut self, at: Stamp) {
        if let Some(last) = self.last {
            let dt = at.since(last).as_secs_f64();
            if dt > 0.0 {
                self.period_s = Some(match self.period_s {
                    Some(p) => 0.9 * p + 0.1 * dt,
                    None => dt,
                });
            }
        }
        self.last = Some(at);
    }

    fn hz(&self) -> f32 {
        self.period_s.map_or(0.0, |p| (1.0 / p) as f32)
    }
}

/// The server's side of the live loop.
#[derive(Debug)]
pub struct Hub {
    setup: LiveSetup,
    runtime: Mutex<Option<LiveRuntime>>,
    /// Which of the loop's threads got real-time priority (`/metrics`).
    pub realtime: Arc<surgmoe_runtime::live::RealtimeThreads>,
    requests: SyncSender<Request>,
    /// The abort's own path into the servo loop (never full, never behind the queue).
    abort_switch: Arc<AbortSwitch>,
    /// Tells the loop a viewer wants frames (the phantom rests when nobody does).
    frames_wanted: Arc<std::sync::atomic::AtomicBool>,
    snapshots: watch::Receiver<Snapshot>,
    stereo: watch::Receiver<Option<Arc<Frame>>>,
    clock: MonotonicClock,
    /// Unix time of the clock's zero, ms.
    epoch_ms: f64,
    registry: Mutex<Registry>,
    /// Creating a roll-out is two requests to the loop; one creation at a time.
    create_lock: tokio::sync::Mutex<()>,
    lease: Mutex<Option<Lease>>,
    next_session: AtomicU64,
    /// The stream's frames: what people see (the display view where the rig makes one).
    frames: watch::Sender<Option<EncodedFrame>>,
    /// The H.264 streams viewers asked for (one encoder per bitrate rung).
    pub video: VideoStreams,
    /// The policy's input, encoded for the recorder: what the policy saw is what is recorded
    /// (the same frames as `frames` where the rig makes no display view).
    policy_frames: watch::Sender<Option<EncodedFrame>>,
    telemetry: watch::Sender<Option<Utf8Bytes>>,
    predictions: watch::Sender<Option<Utf8Bytes>>,
    notices: broadcast::Sender<Utf8Bytes>,
    policy_rate: Mutex<RateMeter>,
    pub metrics: Metrics,
    audit: AuditTrail,
    recorder: Option<Arc<Recorder>>,
    /// The motion labeller over the current roll-out's frames: (roll-out number, labeller, label).
    live_label: Mutex<(u64, LiveLabeller, Option<surgmoe_shared::Phase>)>,
}

/// The shortest snapshot age that counts as a stopped loop: the telemetry task samples on a tokio
/// worker, and its own scheduling delay (a few ms under load) is not the loop's.
pub const LOOP_STALE_FLOOR: Duration = Duration::from_millis(20);

/// A snapshot older than two servo periods (and than [`LOOP_STALE_FLOOR`]) means the servo loop
/// has stopped publishing: it is hung or dead.
pub fn loop_is_stale(age: Duration, servo_period: Duration) -> bool {
    age > (servo_period * 2).max(LOOP_STALE_FLOOR)
}

/// The request for approval the supervisor's state waits at, as the API reports it.
fn pending_approval(state: &State) -> Option<PendingApproval> {
    match *state {
        State::AwaitingApproval {
            gate, approval_id, ..
        } => Some(PendingApproval {
            approval_id,
            phase: match gate {
                ApprovalGate::Start => None,
                ApprovalGate::Phase(phase) => Some(phase),
            },
        }),
        _ => None,
    }
}

fn lock<T>(mutex: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    // A panic elsewhere must not take the control path down with it.
    mutex
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner)
}

impl Hub {
    /// Takes over a started runtime and spawns the hub's tasks (needs a tokio runtime).
    pub fn start(
        runtime: LiveRuntime,
        setup: LiveSetup,
        audit: AuditTrail,
        recorder: Option<Arc<Recorder>>,
    ) -> Arc<Hub> {
        let clock = runtime.clock();
        let now_unix_ms = SystemTime::now()
            .duration_since(UNIX_EPOCH)
            .map_or(0.0, |d| d.as_secs_f64() * 1e3);
        let epoch_ms = now_unix_ms - clock.now().as_secs_f64() * 1e3;
        let events = runtime.events();
        let outputs = runtime.outputs();
        let video = VideoStreams::new(setup.stream_fps, setup.stream_h264);
        let hub = Arc::new(Hub {
            video,
            setup,
            requests: runtime.requests(),
            abort_switch: runtime.abort_switch(),
            frames_wanted: runtime.frames_wanted(),
            realtime: runtime.realtime(),
            snapshots: runtime.snapshots(),
            stereo: runtime.frames(),
            clock,
            epoch_ms,
            runtime: Mutex::new(Some(runtime)),
            registry: Mutex::new(Registry::default()),
            create_lock: tokio::sync::Mutex::new(()),
            lease: Mutex::new(None),
            next_session: AtomicU64::new(1),
            frames: watch::channel(None).0,
            policy_frames: watch::channel(None).0,
            telemetry: watch::channel(None).0,
            predictions: watch::channel(None).0,
            notices: broadcast::channel(NOTICE_QUEUE).0,
            policy_rate: Mutex::new(RateMeter::default()),
            metrics: Metrics::default(),
            audit,
            recorder: recorder.clone(),
            live_label: Mutex::new((0, LiveLabeller::new(LabellerParams::default()), None)),
        });
        if let Some(recorder) = recorder {
            tokio::spawn(Arc::clone(&hub).record_frames(recorder, outputs.clone()));
        }
        tokio::spawn(Arc::clone(&hub).follow_events(events));
        tokio::spawn(Arc::clone(&hub).publish_telemetry());
        tokio::spawn(Arc::clone(&hub).follow_audit());
        tokio::spawn(Arc::clone(&hub).publish_predictions(outputs));
        tokio::spawn(Arc::clone(&hub).encode_frames());
        hub
    }

    pub fn setup(&self) -> &LiveSetup {
        &self.setup
    }

    pub fn snapshot(&self) -> Snapshot {
        *self.snapshots.borrow()
    }

    /// Stops the loop and joins its threads; the arm holds. The episode being recorded is
    /// committed.
    pub fn shutdown(&self) {
        if let Some(runtime) = lock(&self.runtime).take() {
            runtime.shutdown();
        }
        if let Some(recorder) = &self.recorder {
            let number = self.snapshot().rollout_number;
            recorder.shutdown(self.episode_notes(number));
        }
    }

    pub fn recorder(&self) -> Option<&Arc<Recorder>> {
        self.recorder.as_ref()
    }

    /// What the registry knows of roll-out `number`, for its episode's notes.
    fn episode_notes(&self, number: u64) -> EpisodeNotes {
        let registry = lock(&self.registry);
        let Some(record) = registry.by_number(number) else {
            return EpisodeNotes::default();
        };
        EpisodeNotes {
            rollout_id: Some(record.status.id.clone()),
            policy: Some(record.status.policy.clone()),
            started_at_ms: record.status.approved_at_ms,
            ended_at_ms: record.status.ended_at_ms,
            end_state: record
                .status
                .state
                .is_terminal()
                .then(|| format!("{:?}", record.status.state).to_lowercase()),
            end_reason: record.status.end_reason.clone(),
            events: record
                .events
                .iter()
                .filter_map(|e| serde_json::to_value(e).ok())
                .collect(),
            left_eye: self.setup.left_eye,
            ..EpisodeNotes::default()
        }
    }

    /// Hands every encoded frame of the policy's input of an approved roll-out to the recorder,
    /// from its first approval (running or held) until it ends.
    async fn record_frames(
        self: Arc<Self>,
        recorder: Arc<Recorder>,
        outputs: watch::Receiver<Option<PolicyOutput>>,
    ) {
        let mut frames = self.policy_frames.subscribe();
        let mut recording: Option<u64> = None;
        let mut events_seen = 0u64;
        while frames.changed().await.is_ok() {
            let Some(encoded) = frames.borrow_and_update().clone() else {
                continue;
            };
            let snapshot = self.snapshot();
            if let Some(number) = recording {
                if number != snapshot.rollout_number {
                    // A new roll-out without the old one's end seen (its event was lost).
                    recorder.end(self.episode_notes(number));
                    recording = None;
                } else if snapshot.rollout.is_terminal() {
                    // The end's event commits the episode (`on_event`), with its reason.
                    recording = None;
                }
            }
            let active = matches!(snapshot.rollout, RolloutState::Running | RolloutState::Held);
            if recording.is_none() && active {
                let number = snapshot.rollout_number;
                let index = recorder.begin(self.episode_notes(number));
                let mut registry = lock(&self.registry);
                if let Some(record) = registry.by_number_mut(number) {
                    record.status.episode_index = index;
                    events_seen = record.events.len() as u64 + record.events_dropped;
                }
                recording = Some(number);
            }
            let Some(number) = recording else {
                continue;
            };
            // The index `begin` answered is the writer's guess until it takes the start (a
            // failed one, or an episode committed late, changes it): kept true in the registry.
            // Not once the roll-out has ended: its end has committed the episode (the recorder is
            // no longer active then, which must not erase the index it committed).
            let actual = recorder.current_episode();
            if let Some(record) = lock(&self.registry).by_number_mut(number)
                && !record.status.state.is_terminal()
                && record.status.episode_index != actual
            {
                record.status.episode_index = actual;
            }
            let events_now = lock(&self.registry)
                .by_number(number)
                .map_or(events_seen, |r| r.events.len() as u64 + r.events_dropped);
            let output = *outputs.borrow();
            let mut frame = RecordedFrame::of_cycle(
                encoded.bytes.clone(),
                &snapshot.status,
                output.as_ref(),
                snapshot.rollout as u8,
                u32::try_from(events_now.saturating_sub(events_seen)).unwrap_or(u32::MAX),
            );
            if recorder.records_display() {
                // The newest display view the stream showed (rendered at its own rate: a
                // picture repeats over the policy's frames in between).
                frame.display = self.frames.borrow().as_ref().map(|f| f.bytes.clone());
            }
            recorder.frame(frame);
            events_seen = events_now;
        }
    }

    /// Wall time of a loop stamp, ms since the Unix epoch.
    pub fn wall_ms(&self, at: Stamp) -> u64 {
        (self.epoch_ms + at.as_secs_f64() * 1e3).max(0.0) as u64
    }

    fn now_ms(&self) -> u64 {
        self.wall_ms(self.clock.now())
    }

    pub fn new_session_id(&self) -> String {
        format!("s-{:06}", self.next_session.fetch_add(1, Ordering::Relaxed))
    }

    // ---- subscriptions -------------------------------------------------------------------

    pub fn frames(&self) -> watch::Receiver<Option<EncodedFrame>> {
        self.frames.subscribe()
    }

    pub fn telemetry(&self) -> watch::Receiver<Option<Utf8Bytes>> {
        self.telemetry.subscribe()
    }

    pub fn predictions(&self) -> watch::Receiver<Option<Utf8Bytes>> {
        self.predictions.subscribe()
    }

    pub fn notices(&self) -> broadcast::Receiver<Utf8Bytes> {
        self.notices.subscribe()
    }

    // ---- the control lease ---------------------------------------------------------------

    /// Takes the lease for `session`; the holder when another session has it.
    pub fn take_lease(&self, session: &str, user: &str) -> Result<(), Lease> {
        let mut lease = lock(&self.lease);
        match lease.as_ref() {
            Some(holder) if holder.session != session => Err(holder.clone()),
            _ => {
                *lease = Some(Lease {
                    session: session.to_owned(),
                    user: user.to_owned(),
                });
                Ok(())
            }
        }
    }

    /// Tells the loop whenever the audit log stops (or starts again) being writable: while it
    /// cannot be written the arm holds (checked every 20 ms; sent until the queue takes it).
    async fn follow_audit(self: Arc<Self>) {
        let mut told = true;
        let mut tick = tokio::time::interval(Duration::from_millis(20));
        let mut probed = std::time::Instant::now();
        loop {
            tick.tick().await;
            let writable = self.audit.writable();
            // Writability is learned from writes: while the log fails, a probe entry every
            // second finds out when it can be written again, even if nobody acts meanwhile.
            if !writable && probed.elapsed() >= Duration::from_secs(1) {
                probed = std::time::Instant::now();
                self.audit.note(
                    AuditKind::Server,
                    "audit_probe",
                    None,
                    None,
                    None,
                    "the audit log could not be written; checking whether it can be again",
                );
            }
            if writable != told {
                let hub = Arc::clone(&self);
                let taken = tokio::task::spawn_blocking(move || {
                    hub.send_request_until_taken(Request::AuditOk(writable))
                })
                .await
                .unwrap_or(false);
                // Not taken (a queue full for a second): told again at the next tick.
                if taken {
                    told = writable;
                }
            }
        }
    }

    /// Gives the lease back if `session` holds it; the deadman counts as released.
    pub fn release_lease(&self, session: &str) {
        let mut lease = lock(&self.lease);
        if lease.as_ref().is_some_and(|l| l.session == session) {
            *lease = None;
            drop(lease);
            // Lost, not merely released: the next holder's sequence numbers start afresh. Sent
            // until the queue takes it: dropping this would leave a held deadman behind.
            self.send_until_taken(Command::DeadmanLost);
        }
    }

    /// A `/ws/stream` viewer came or went: the loop renders for viewers while there are any.
    pub fn viewers_changed(&self) {
        // A recording that keeps the display view wants it rendered while a roll-out is live,
        // watched or not (from its creation: by its approval the view is there).
        let recorded = self.recorder.as_ref().is_some_and(|r| r.records_display()) && {
            let snapshot = self.snapshot();
            snapshot.rollout_number > 0 && !snapshot.rollout.is_terminal()
        };
        // Read and stored under the lock, so a viewer arriving as another leaves cannot leave
        // the flag at the older answer.
        let clients = lock(&self.metrics.stream_clients);
        self.frames_wanted
            .store(!clients.is_empty() || recorded, Ordering::Release);
    }

    /// The newest roll-out's id.
    pub fn current_rollout_id(&self) -> Option<String> {
        lock(&self.registry).current().map(|r| r.status.id.clone())
    }

    pub fn lease(&self) -> Option<Lease> {
        lock(&self.lease).clone()
    }

    fn send_until_taken(&self, command: Command) {
        self.send_request_until_taken(Request::Command {
            command,
            reply: None,
        });
    }

    /// Sends a request, waiting up to a second for room in the queue; false when it stayed full.
    fn send_request_until_taken(&self, request: Request) -> bool {
        let mut request = request;
        for _ in 0..1000 {
            match self.requests.try_send(request) {
                Ok(()) | Err(TrySendError::Disconnected(_)) => return true,
                Err(TrySendError::Full(r)) => {
                    request = r;
                    std::thread::sleep(Duration::from_millis(1));
                }
            }
        }
        false
    }

    // ---- commands ------------------------------------------------------------------------

    /// Puts a request on the loop's bounded queue; `Busy` when it is full.
    fn queue(&self, request: Request) -> Result<(), CommandError> {
        self.requests.try_send(request).map_err(|e| match e {
            TrySendError::Full(_) => CommandError::Busy,
            TrySendError::Disconnected(_) => CommandError::Stopped,
        })
    }

    /// Acknowledges the fault the last roll-out ended in and clears a stop the arm latched
    /// (between roll-outs; the cause must be gone). Every console is told who acknowledged it
    /// and why, so none keeps sounding a fault that has been dealt with.
    pub async fn acknowledge_fault(&self, by: &str, reason: &str) -> Result<(), CommandError> {
        let (reply, answer) = oneshot::channel();
        self.queue(Request::AcknowledgeFault { reply: Some(reply) })?;
        let faulted = answer
            .await
            .map_err(|_| CommandError::Stopped)?
            .map_err(CommandError::Refused)?;
        // The loop says which roll-out's fault it acknowledged; the registry may not have
        // applied that roll-out's fault event yet, so it is not asked what state it holds.
        let Some(number) = faulted else {
            return Ok(());
        };
        let acknowledged = lock(&self.registry).acknowledge(
            number,
            FaultAcknowledgement {
                by: by.to_owned(),
                reason: reason.to_owned(),
                at_ms: self.now_ms(),
            },
        );
        if let Some(status) = acknowledged {
            let previous = status.state;
            self.notify(&ServerMessage::RolloutUpdate(RolloutUpdate {
                rollout: status,
                previous: Some(previous),
            }));
        }
        Ok(())
    }

    /// Sends a command and waits for the supervisor's answer.
    pub async fn command(&self, command: Command) -> Result<Option<SupervisorEvent>, CommandError> {
        let (reply, answer) = oneshot::channel();
        self.queue(Request::Command {
            command,
            reply: Some(reply),
        })?;
        answer
            .await
            .map_err(|_| CommandError::Stopped)?
            .map_err(CommandError::Refused)
    }

    /// A deadman heartbeat (fire and forget: the next one follows within 100 ms). All three
    /// positions reach the supervisor: an over-press holds like a release.
    pub fn heartbeat(&self, seq: u64, reported: EnablingPosition) -> Result<(), CommandError> {
        let position = match reported {
            EnablingPosition::Enabled => DeadmanPosition::Pressed,
            EnablingPosition::Released => DeadmanPosition::Released,
            EnablingPosition::OverPressed => DeadmanPosition::OverPressed,
        };
        self.queue(Request::Command {
            command: Command::Deadman { seq, position },
            reply: None,
        })
    }

    async fn new_rollout_number(&self) -> Result<u64, CommandError> {
        let (reply, answer) = oneshot::channel();
        self.queue(Request::NewRollout { reply: Some(reply) })?;
        answer
            .await
            .map_err(|_| CommandError::Stopped)?
            .map_err(CommandError::Refused)
    }

    /// Creates a roll-out; it waits for approval.
    pub async fn create(
        &self,
        request: &StartRolloutRequest,
        caller: &Caller,
    ) -> Result<RolloutStatus, HubError> {
        if request.source != self.setup.source {
            return Err(HubError::Conflict(format!(
                "this server runs the {:?} source; restart it to use {:?}",
                self.setup.source, request.source
            )));
        }
        if let Some(policy) = &request.policy
            && *policy != self.setup.policy
        {
            return Err(HubError::Conflict(format!(
                "this server has the policy {:?} loaded, not {policy:?}; restart it with --policy",
                self.setup.policy
            )));
        }
        if let Some(limit) = request.max_duration_s
            && !(limit > 0.0 && limit <= MAX_DURATION_LIMIT_S)
        {
            return Err(HubError::InvalidRequest(format!(
                "max_duration_s must be in (0, {MAX_DURATION_LIMIT_S}] s, got {limit}"
            )));
        }
        self.audit_writable()?;
        let _one_at_a_time = self.create_lock.lock().await;
        // The loop's word on the current roll-out, not the registry's: the registry learns of an
        // end from the event a moment later, and an abort that the loop has confirmed (and
        // answered as aborted) must not make the next create a conflict.
        let current = lock(&self.registry).current().cloned();
        if let Some(current) = current {
            let state = self.live_status(&current).state;
            if !state.is_terminal() {
                return Err(HubError::InvalidState(format!(
                    "roll-out {} is {state:?}; stop or abort it first",
                    current.status.id
                )));
            }
        }
        let number = self.new_rollout_number().await?;
        let status = lock(&self.registry).create(NewRollout {
            number,
            source: self.setup.source,
            policy: self.setup.policy.clone(),
            created_at_ms: self.now_ms(),
            max_duration_s: request.max_duration_s,
            note: request.note.clone(),
            created_by: caller.user.clone(),
        });
        self.command(Command::Start).await?;
        let mut status = status;
        status.state = RolloutState::AwaitingApproval;
        // A fresh supervisor per roll-out: its start is always request 1 (the supervisor's
        // `an_approval_approves_only_the_request_it_names`).
        status.pending_approval = Some(PendingApproval {
            approval_id: 1,
            phase: None,
        });
        self.notify(&ServerMessage::RolloutUpdate(RolloutUpdate {
            rollout: status.clone(),
            previous: None,
        }));
        Ok(status)
    }

    /// Refuses what must be on the record while the record cannot be written.
    pub fn audit_writable(&self) -> Result<(), HubError> {
        if self.audit.writable() {
            return Ok(());
        }
        let detail = self.audit.audit().map_or_else(String::new, |a| {
            let (written, failed) = a.counts();
            format!(
                "{} entries lost, {written} written to {}",
                failed,
                a.path().display()
            )
        });
        Err(HubError::AuditUnavailable { detail })
    }

    /// The newest roll-out, when its id is `id` (only the newest can be acted on).
    fn current_is(&self, id: &str) -> Result<RolloutRecord, HubError> {
        let registry = lock(&self.registry);
        match registry.current() {
            Some(current) if current.status.id == id => Ok(current.clone()),
            _ if registry.get(id).is_some() => Err(HubError::InvalidState(format!(
                "roll-out {id} has ended; a newer one exists"
            ))),
            _ => Err(HubError::NotFound { id: id.to_owned() }),
        }
    }

    /// Approves the request for approval `approval_id` of roll-out `id`: both must be the ones
    /// pending (a retry of an approval already granted is answered and changes nothing).
    pub async fn approve(
        &self,
        id: &str,
        approval_id: u32,
        caller: &Caller,
    ) -> Result<RolloutStatus, HubError> {
        let record = self.current_is(id)?;
        self.audit_writable()?;
        let mut snapshots = self.snapshots.clone();
        snapshots.borrow_and_update();
        // Bound to the roll-out in the loop too: between the check above and the loop, another
        // roll-out may have begun, and every roll-out's start is approval 1.
        let (reply, answer) = oneshot::channel();
        self.queue(Request::CommandFor {
            rollout_number: record.number,
            command: Command::Approve {
                by: caller.role,
                approval_id,
            },
            reply: Some(reply),
        })?;
        let event = answer
            .await
            .map_err(|_| CommandError::Stopped)?
            .map_err(CommandError::Refused)?;
        if event.is_none() {
            // A retry changed nothing, so no event says the state: the next snapshot does (the
            // one now may be a cycle older than the approval it repeats).
            let _ = tokio::time::timeout(APPROVE_SETTLE, snapshots.changed()).await;
        }
        self.status_after(id, event.as_ref())
    }

    /// Aborts whatever roll-out is live, over the abort's own path ([`AbortSwitch`]): never
    /// refused for a full request queue or for naming a roll-out that is not the live one (`named`
    /// is only reported back in the audit). Idempotent: when the newest roll-out has already ended
    /// its status is the answer. Answers once the loop shows the roll-out ended.
    pub async fn abort(
        &self,
        named: Option<&str>,
        caller: &Caller,
        reason: &str,
    ) -> Result<RolloutStatus, HubError> {
        let current = lock(&self.registry)
            .current()
            .cloned()
            .ok_or_else(|| HubError::InvalidState("there is no roll-out to abort".to_owned()))?;
        let status = self.live_status(&current);
        // Only an end is final: an `idle` here is a snapshot from before the roll-out's start
        // reached the loop (a created roll-out is live), so it is aborted like any other.
        if status.state.is_terminal() {
            return Ok(status);
        }
        if let Some(named) = named
            && named != current.status.id
        {
            self.audit.note(
                AuditKind::Action,
                "abort_redirected",
                Some(&current.status.id),
                Some(&caller.user),
                Some(caller.role),
                &format!("the abort named {named}; the live roll-out is aborted"),
            );
        }
        self.abort_switch
            .request(caller.role, reason, Some(current.number));
        let number = current.number;
        let mut snapshots = self.snapshots.clone();
        let ended = tokio::time::timeout(
            ABORT_CONFIRM,
            // A snapshot of an older roll-out (published before this one's first cycle) is not
            // an answer; a newer roll-out means this one has ended.
            snapshots.wait_for(|s| {
                s.rollout_number > number || (s.rollout_number == number && s.rollout.is_terminal())
            }),
        )
        .await;
        match ended {
            Ok(Ok(_)) => self.status(&current.status.id),
            Ok(Err(_)) => Err(HubError::Command(CommandError::Stopped)),
            Err(_) => Err(HubError::AbortUnconfirmed {
                id: current.status.id,
                waited_ms: u64::try_from(ABORT_CONFIRM.as_millis()).unwrap_or(u64::MAX),
            }),
        }
    }

    pub async fn stop(&self, id: &str, reason: &str) -> Result<RolloutStatus, HubError> {
        self.current_is(id)?;
        let event = self
            .command(Command::Stop {
                reason: reason.to_owned(),
            })
            .await?;
        self.status_after(id, event.as_ref())
    }

    /// A roll-out's status; the current one's state as the loop has it now.
    pub fn status(&self, id: &str) -> Result<RolloutStatus, HubError> {
        let registry = lock(&self.registry);
        let record = registry
            .get(id)
            .ok_or_else(|| HubError::NotFound { id: id.to_owned() })?;
        Ok(self.live_status(record))
    }

    /// The status right after a command: its event's state (the next snapshot is a cycle away).
    fn status_after(
        &self,
        id: &str,
        event: Option<&SupervisorEvent>,
    ) -> Result<RolloutStatus, HubError> {
        let mut status = self.status(id)?;
        if let Some(event) = event {
            status.state = event.to;
            if event.to != RolloutState::AwaitingApproval {
                status.pending_approval = None;
            }
            if matches!(
                event.cause,
                Cause::Approved {
                    gate: ApprovalGate::Start,
                    ..
                }
            ) && status.approved_at_ms.is_none()
            {
                status.approved_at_ms = Some(self.wall_ms(event.at));
            }
        }
        Ok(status)
    }

    fn live_status(&self, record: &RolloutRecord) -> RolloutStatus {
        let mut status = record.status.clone();
        let snapshot = self.snapshots.borrow();
        if snapshot.rollout_number == record.number {
            status.state = snapshot.rollout;
            status.pending_approval = pending_approval(&snapshot.state);
        }
        status
    }

    pub fn list(&self) -> Vec<RolloutStatus> {
        let registry = lock(&self.registry);
        let mut list = registry.list();
        if let (Some(last), Some(current)) = (list.last_mut(), registry.current()) {
            *last = self.live_status(current);
        }
        list
    }

    pub fn events(&self, id: &str) -> Result<(Vec<SupervisorEventNotice>, u64), HubError> {
        let registry = lock(&self.registry);
        let record = registry
            .get(id)
            .ok_or_else(|| HubError::NotFound { id: id.to_owned() })?;
        Ok((
            record.events.iter().cloned().collect(),
            record.events_dropped,
        ))
    }

    fn notify(&self, message: &ServerMessage) {
        let _ = self.notices.send(Utf8Bytes::from(message.encode()));
    }

    // ---- the tasks -------------------------------------------------------------------------

    async fn follow_events(self: Arc<Self>, mut events: broadcast::Receiver<RolloutEvent>) {
        loop {
            match events.recv().await {
                Ok(RolloutEvent {
                    rollout_number,
                    event,
                }) => self.on_event(rollout_number, &event),
                Err(broadcast::error::RecvError::Lagged(lost)) => {
                    self.metrics
                        .events_lagged
                        .fetch_add(lost, Ordering::Relaxed);
                    let snapshot = self.snapshot();
                    // The record says what it missed and where the roll-out stood after it.
                    self.audit.note(
                        AuditKind::Transition,
                        "events_lagged",
                        None,
                        None,
                        None,
                        &format!(
                            "{lost} supervisor events were not received; roll-out {} is {:?} now",
                            snapshot.rollout_number, snapshot.rollout
                        ),
                    );
                    let update = lock(&self.registry).reconcile(
                        snapshot.rollout_number,
                        snapshot.rollout,
                        self.wall_ms(snapshot.at),
                    );
                    if let Some((status, previous)) = update {
                        self.notify(&ServerMessage::RolloutUpdate(RolloutUpdate {
                            rollout: status,
                            previous: Some(previous),
                        }));
                    }
                }
                Err(broadcast::error::RecvError::Closed) => break,
            }
        }
    }

    fn on_event(&self, number: u64, event: &SupervisorEvent) {
        let code = event.cause.code();
        if matches!(event.cause, Cause::Hold { .. } | Cause::Fault { .. }) {
            *lock(&self.metrics.causes).entry(code).or_insert(0) += 1;
        }
        let mut registry = lock(&self.registry);
        let Some(rollout_id) = registry.by_number_mut(number).map(|r| r.status.id.clone()) else {
            return;
        };
        let notice = SupervisorEventNotice {
            rollout_id: rollout_id.clone(),
            at_ms: self.wall_ms(event.at),
            code: code.to_owned(),
            message: event.cause.message(),
            from: event.from,
            to: event.to,
        };
        let approved_start = matches!(
            event.cause,
            Cause::Approved {
                gate: ApprovalGate::Start,
                ..
            }
        );
        let update = registry.apply(number, notice.clone(), approved_start);
        drop(registry);
        if event.to.is_terminal()
            && let Some(recorder) = &self.recorder
        {
            // Now the registry has the end: the episode is committed with it.
            recorder.end(self.episode_notes(number));
        }
        let (kind, role) = match &event.cause {
            Cause::Fault { .. } => (AuditKind::Fault, None),
            Cause::Approved { by, .. } | Cause::Aborted { by, .. } => {
                (AuditKind::Transition, Some(*by))
            }
            _ => (AuditKind::Transition, None),
        };
        self.audit.note(
            kind,
            code,
            Some(&rollout_id),
            None,
            role,
            &format!("{} ({:?} → {:?})", notice.message, event.from, event.to),
        );
        self.notify(&ServerMessage::SupervisorEvent(notice));
        if let Some((status, previous)) = update {
            self.notify(&ServerMessage::RolloutUpdate(RolloutUpdate {
                rollout: status,
                previous: Some(previous),
            }));
        }
    }

    async fn publish_telemetry(self: Arc<Self>) {
        let mut tick = tokio::time::interval(TELEMETRY_PERIOD);
        tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
        let mut seq = 0u64;
        loop {
            tick.tick().await;
            seq += 1;
            let snapshot = self.snapshot();
            self.enforce_time_limit(&snapshot);
            if self.recorder.as_ref().is_some_and(|r| r.records_display()) {
                // Whether a roll-out is live changes with the loop's snapshot: the display view
                // a recording keeps is wanted from the creation on.
                self.viewers_changed();
            }
            let telemetry = self.telemetry_of(&snapshot, seq);
            let message = ServerMessage::Telemetry(Box::new(telemetry));
            if message.validate().is_err() {
                self.metrics
                    .telemetry_invalid
                    .fetch_add(1, Ordering::Relaxed);
                continue;
            }
            self.telemetry
                .send_replace(Some(Utf8Bytes::from(message.encode())));
        }
    }

    fn enforce_time_limit(&self, snapshot: &Snapshot) {
        let mut registry = lock(&self.registry);
        let Some(record) = registry.current_mut() else {
            return;
        };
        let (Some(limit_s), Some(approved_ms)) =
            (record.max_duration_s, record.status.approved_at_ms)
        else {
            return;
        };
        if record.number != snapshot.rollout_number
            || snapshot.rollout.is_terminal()
            || record.time_limit_sent
        {
            return;
        }
        let elapsed_s = (self.wall_ms(snapshot.at).saturating_sub(approved_ms)) as f64 / 1e3;
        if elapsed_s >= limit_s {
            record.time_limit_sent = true;
            drop(registry);
            self.send_until_taken(Command::Stop {
                reason: format!("time limit of {limit_s} s reached"),
            });
        }
    }

    fn telemetry_of(&self, snapshot: &Snapshot, seq: u64) -> Telemetry {
        let status = &snapshot.status;
        // The hub republishes the newest snapshot on its own clock: a hung loop would look live.
        let loop_age = self.clock.now().since(snapshot.at);
        let faults = match snapshot.state {
            State::Faulted { fault, .. } => vec![SafetyFault {
                code: fault.code().to_owned(),
                message: fault.message(),
            }],
            _ => Vec::new(),
        };
        let rollout = {
            let registry = lock(&self.registry);
            registry.current().map(|record| {
                let mut status = record.status.clone();
                if record.number == snapshot.rollout_number {
                    status.state = snapshot.rollout;
                    status.pending_approval = pending_approval(&snapshot.state);
                }
                status
            })
        };
        let labelled_phase = rollout.as_ref().and(lock(&self.live_label).2);
        let frame_age_ms = self
            .stereo
            .borrow()
            .as_ref()
            .map(|frame| snapshot.at.since(frame.at).as_secs_f64() * 1e3);
        Telemetry {
            seq,
            time_s: self.wall_ms(snapshot.at) as f64 / 1e3,
            robot: RobotState {
                joints_rad: status.joints,
                tip_position_m: status.tip_camera_m,
                tip_orientation_xyzw: status.tip_orientation_xyzw,
                gripper_closed: status.gripper_closed,
                rcm_error_mm: status.rcm_error_m * 1e3,
                mode: status.mode,
            },
            safety: SafetyState {
                deadman: DeadmanStatus {
                    held: snapshot.deadman.held,
                    fresh: snapshot.deadman.fresh,
                    last_seq: snapshot.deadman.last_seq,
                    age_ms: snapshot.deadman.age_ms,
                    enabling_device: status.enabling_device.is_some(),
                },
                motion_permitted: snapshot.gate == Gate::Move,
                faults,
                control_lease: self.lease().map(|l| l.session),
            },
            rollout,
            policy: snapshot.output.filter(|o| o.ok).map(|o| PolicyTelemetry {
                model: self.setup.policy.clone(),
                frame_index: o.frame_index,
                phase: o.phase,
                phase_probs: o.phase_probs,
                gripper_prob: o.gripper_prob.clamp(0.0, 1.0),
                gripper_close: o.close,
                latency_ms: o.latency_ms,
                rate_hz: lock(&self.policy_rate).hz(),
            }),
            timing: Some(LoopTiming {
                cycles: snapshot.jitter.cycles,
                missed_deadlines: snapshot.jitter.missed,
                late_p99_us: snapshot.jitter.quantile_us(0.99),
                late_max_us: snapshot.jitter.max_us,
                frame_age_ms,
                loop_age_ms: loop_age.as_secs_f64() * 1e3,
                loop_stale: loop_is_stale(loop_age, snapshot.servo_period),
            }),
            recording: self.recorder.as_ref().map(|r| r.status()),
            labelled_phase,
        }
    }

    async fn publish_predictions(
        self: Arc<Self>,
        mut outputs: watch::Receiver<Option<PolicyOutput>>,
    ) {
        while outputs.changed().await.is_ok() {
            let Some(output) = *outputs.borrow_and_update() else {
                continue;
            };
            lock(&self.policy_rate).tick(output.at);
            lock(&self.metrics.inference).record(f64::from(output.latency_ms));
            if !output.ok {
                continue;
            }
            let snapshot = self.snapshot();
            {
                let mut registry = lock(&self.registry);
                if let Some(record) = registry.current_mut()
                    && record.number == snapshot.rollout_number
                    && !snapshot.rollout.is_terminal()
                {
                    record.status.frames += 1;
                }
            }
            let message = ServerMessage::Prediction(self.prediction_of(&output, &snapshot));
            if message.validate().is_err() {
                self.metrics
                    .predictions_invalid
                    .fetch_add(1, Ordering::Relaxed);
                continue;
            }
            self.predictions
                .send_replace(Some(Utf8Bytes::from(message.encode())));
        }
    }

    fn prediction_of(&self, output: &PolicyOutput, snapshot: &Snapshot) -> Prediction {
        let mut tip = snapshot.status.tip_camera_m;
        let mut positions = Vec::with_capacity(output.chunk.len);
        for delta in output.chunk.deltas() {
            for (axis, d) in tip.iter_mut().zip(delta) {
                *axis += f64::from(*d);
            }
            positions.push(tip);
        }
        let pixels_left = self
            .setup
            .left_eye
            .map(|eye| positions.iter().map(|p| eye.project(*p)).collect());
        Prediction {
            frame_index: output.frame_index,
            time_s: self.wall_ms(output.at) as f64 / 1e3,
            positions_m: positions
                .iter()
                .map(|p| [p[0] as f32, p[1] as f32, p[2] as f32])
                .collect(),
            deltas_m: output.chunk.deltas().to_vec(),
            gripper_prob: output
                .chunk
                .gripper()
                .iter()
                .map(|g| g.clamp(0.0, 1.0))
                .collect(),
            phase_probs: output.chunk.phases().to_vec(),
            latency_ms: output.latency_ms,
            model: self.setup.policy.clone(),
            pixels_left,
        }
    }

    async fn encode_frames(self: Arc<Self>) {
        let mut stereo = self.stereo.clone();
        let mut seq = 0u64;
        let mut last_index: Option<u64> = None;
        // The display view a frame carries may be one already sent (rendered on its own thread,
        // it can lag the loop): it is sent once.
        let mut last_display: Option<u64> = None;
        let mut last_video_at: Option<Stamp> = None;
        let video_busy = Arc::new(std::sync::atomic::AtomicBool::new(false));
        while stereo.changed().await.is_ok() {
            let Some(frame) = stereo.borrow_and_update().clone() else {
                continue;
            };
            if frame.shown_eyes().is_none() {
                continue;
            }
            self.label_frame();
            if !self.frame_wanted() {
                // Nobody watches and nothing records: an idle server does not encode. The gap
                // this leaves is not a frame the encoder missed.
                last_index = None;
                continue;
            }
            if let Some(last) = last_index
                && frame.index > last + 1
            {
                self.metrics
                    .frames_not_encoded
                    .fetch_add(frame.index - last - 1, Ordering::Relaxed);
            }
            last_index = Some(frame.index);
            let epoch_ms = self.epoch_ms;
            let wall_us =
                move |at: Stamp| (epoch_ms * 1e3 + at.as_secs_f64() * 1e6).max(0.0) as u64;
            let timestamp_us = wall_us(frame.at);
            // The stream shows the display view where the frame has one, and the recorder keeps
            // the policy's input: each is encoded only when it has a use (the policy's first, so
            // the recorder never waits on the larger display). Without a display view one
            // encoding serves both.
            let recording = self.recording();
            let new_display = frame
                .display
                .as_ref()
                .is_some_and(|d| Some(d.index) != last_display);
            if let Some(display) = &frame.display {
                last_display = Some(display.index);
            }
            // A recording that keeps the display view needs it as JPEG, watched or not.
            let jpeg_watched = self.jpeg_watched()
                || (recording && self.recorder.as_ref().is_some_and(|r| r.records_display()));
            // The H.264 viewers see the same picture, once per new one, at most at the
            // encoders' frame rate (their caps are spent over it), on a task of its own: the
            // recorder and the JPEG viewers never wait for it, and a picture that comes while
            // the previous is still being encoded is skipped (counted).
            let picture_at = frame.display.as_ref().map_or(frame.at, |d| d.at);
            let picture_new = frame.display.is_none() || new_display;
            let spacing = Duration::from_secs_f64(0.8 / f64::from(self.video.fps().max(1)));
            if self.video.watched()
                && picture_new
                && last_video_at.is_none_or(|last: Stamp| picture_at.since(last) >= spacing)
            {
                if video_busy.swap(true, Ordering::AcqRel) {
                    self.metrics
                        .video_pictures_skipped
                        .fetch_add(1, Ordering::Relaxed);
                } else {
                    last_video_at = Some(picture_at);
                    let (hub, frame, busy) = (
                        Arc::clone(&self),
                        Arc::clone(&frame),
                        Arc::clone(&video_busy),
                    );
                    tokio::task::spawn_blocking(move || {
                        if let Some((left, right)) = frame.shown_eyes() {
                            let index = frame.display.as_ref().map_or(frame.index, |d| d.index);
                            let started = std::time::Instant::now();
                            let (encoded, errors) =
                                hub.video.encode(index, wall_us(picture_at), left, right);
                            if encoded > 0 {
                                hub.metrics.h264_encode.add(started.elapsed());
                            }
                            hub.metrics
                                .video_units_encoded
                                .fetch_add(encoded as u64, Ordering::Relaxed);
                            hub.metrics
                                .video_encode_failures
                                .fetch_add(errors.len() as u64, Ordering::Relaxed);
                            for error in &errors {
                                tracing::warn!(%error, "an H.264 stream lost a picture");
                            }
                        }
                        busy.store(false, Ordering::Release);
                    });
                }
            }
            let hub = Arc::clone(&self);
            let encoded = tokio::task::spawn_blocking(move || {
                let encode = |(left, right): (&image::RgbImage, &image::RgbImage)| {
                    encode_stereo(frame.index, left, right, timestamp_us)
                };
                let wanted_jpeg = jpeg_watched && (frame.display.is_none() || new_display);
                let policy = match frame.policy_eyes() {
                    Some(eyes) if recording || (frame.display.is_none() && jpeg_watched) => {
                        Some(encode(eyes)?)
                    }
                    _ => None,
                };
                let started = std::time::Instant::now();
                let shown = match &frame.display {
                    Some(display) if wanted_jpeg => Some(encode_stereo(
                        display.index,
                        &display.left,
                        &display.right,
                        wall_us(display.at),
                    )?),
                    Some(_) => None,
                    None => policy.clone(),
                };
                if frame.display.is_some() && shown.is_some() {
                    hub.metrics.jpeg_encode.add(started.elapsed());
                }
                Some((shown, policy))
            })
            .await;
            match encoded {
                Ok(Some((shown, policy))) => {
                    // `seq` counts the stream's frames (a viewer's gaps in it are its skips).
                    if shown.is_some() {
                        seq += 1;
                    }
                    if let Some(mut policy) = policy {
                        policy.seq = seq;
                        self.policy_frames.send_replace(Some(policy));
                    }
                    if let Some(mut shown) = shown {
                        shown.seq = seq;
                        self.metrics.frames_encoded.fetch_add(1, Ordering::Relaxed);
                        self.frames.send_replace(Some(shown));
                    }
                }
                _ => {
                    self.metrics
                        .frame_encode_failures
                        .fetch_add(1, Ordering::Relaxed);
                }
            }
        }
    }
}

impl Hub {
    /// Whether an encoded frame has a use: a `/ws/stream` viewer, or an episode being recorded.
    fn frame_wanted(&self) -> bool {
        self.watched() || self.recording()
    }

    /// A `/ws/stream` viewer is connected.
    fn watched(&self) -> bool {
        !lock(&self.metrics.stream_clients).is_empty()
    }

    /// A `/ws/stream` viewer of the JPEG frames is connected.
    fn jpeg_watched(&self) -> bool {
        lock(&self.metrics.stream_clients)
            .values()
            .any(|client| client.video == StreamVideo::Jpeg)
    }

    /// An episode is being recorded, or is about to be: the recorder begins an episode on the
    /// first frame of an approved roll-out, so such a roll-out's frames are wanted before the
    /// recorder is active (without a viewer, nothing else would encode the frame it begins on).
    fn recording(&self) -> bool {
        self.recorder.as_ref().is_some_and(|r| {
            r.status().active
                || matches!(
                    self.snapshot().rollout,
                    RolloutState::Running | RolloutState::Held
                )
        })
    }

    /// Feeds the live labeller the frame's tip and gripper (a new roll-out starts it afresh).
    fn label_frame(&self) {
        let snapshot = self.snapshot();
        let mut live = lock(&self.live_label);
        if live.0 != snapshot.rollout_number {
            *live = (
                snapshot.rollout_number,
                LiveLabeller::new(LabellerParams::default()),
                None,
            );
        }
        if snapshot.rollout_number == 0 || snapshot.rollout.is_terminal() {
            return;
        }
        let status = &snapshot.status;
        live.2 = Some(live.1.push(status.tip_camera_m, status.gripper_closed));
    }
}

/// Both eyes as JPEG in one protocol frame; `None` when the encoder refuses them.
pub fn encode_stereo(
    index: u64,
    left: &image::RgbImage,
    right: &image::RgbImage,
    timestamp_us: u64,
) -> Option<EncodedFrame> {
    let jpeg = |image: &image::RgbImage| {
        surgmoe_runtime::frame::encode_jpeg(image, STREAM_JPEG_QUALITY).ok()
    };
    let (left_jpeg, right_jpeg) = (jpeg(left)?, jpeg(right)?);
    let bytes = StereoFrame {
        frame_index: index,
        timestamp_us,
        width: u16::try_from(left.width()).ok()?,
        height: u16::try_from(left.height()).ok()?,
        left_jpeg: &left_jpeg,
        right_jpeg: &right_jpeg,
    }
    .encode()
    .ok()?;
    Some(EncodedFrame {
        index,
        seq: 0,
        bytes: Bytes::from(bytes),
    })
}

impl From<Refusal> for HubError {
    fn from(refusal: Refusal) -> Self {
        HubError::Command(CommandError::Refused(refusal))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_client_is_behind_by_the_frames_encoded_since_its_last() {
        let client = ClientCounters {
            video: StreamVideo::Jpeg,
            role: Role::Viewer,
            frames_sent: AtomicU64::new(0),
            frames_dropped: AtomicU64::new(0),
            last_seq: AtomicU64::new(0),
        };
        assert_eq!(client.behind(0), 0);
        assert_eq!(client.behind(3), 3);
        client.last_seq.store(3, Ordering::Relaxed);
        assert_eq!(client.behind(3), 0);
        assert_eq!(client.behind(40), 37);
    }

    #[test]
    fn a_snapshot_older_than_two_servo_periods_is_a_stale_loop() {
        let phantom = Duration::from_micros(33_333);
        assert!(!loop_is_stale(Duration::from_millis(40), phantom));
        assert!(loop_is_stale(Duration::from_millis(70), phantom));
        // At 500 Hz two periods are 4 ms; the floor keeps the telemetry task's own jitter out.
        let ur5e = Duration::from_millis(2);
        assert!(!loop_is_stale(Duration::from_millis(15), ur5e));
        assert!(loop_is_stale(Duration::from_millis(25), ur5e));
        assert!(loop_is_stale(Duration::from_secs(5), ur5e), "a hung loop");
    }

    #[test]
    fn the_rate_meter_follows_the_spacing_of_outputs() {
        let mut meter = RateMeter::default();
        assert_eq!(meter.hz(), 0.0);
        for i in 0..50u64 {
            meter.tick(Stamp(i * 33_333_333));
        }
        assert!((meter.hz() - 30.0).abs() < 0.1, "{}", meter.hz());
    }
}
