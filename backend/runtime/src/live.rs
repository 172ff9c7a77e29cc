//! The live loop: the policy stage and the servo stage on named threads, paced by the monotonic
//! clock, joined by latest-value channels (STYLE §1).
//!
//! ```text
//! camera (phantom: rendered in the servo cycle; UR5e: its own thread) ─watch<Frame>─▶ policy thread
//! policy thread ─watch<PolicyOutput>─▶ servo thread (rig rate) ─watch<Snapshot>, broadcast<Event>─▶ server
//! server ─sync_channel<Request> (bounded, try_send)─▶ servo thread (drained at the top of each
//!        cycle, and listened to while it waits for the next one)
//! ```
//!
//! A slow policy never builds a backlog: it always takes the newest frame, and the servo always
//! takes the newest output. Servo deadlines are absolute (last + period); the lateness of every
//! cycle goes into a fixed-bucket histogram in the snapshot, and a cycle that starts more than one
//! period late is a missed deadline. Between cycles the servo thread waits on its request queue,
//! so a release, an abort or a lost connection stops the arm as it arrives ([`Rig::hold_now`]),
//! and the next cycle holds as well. The servo thread does not log.
//!
//! Abort has a path of its own, the [`AbortSwitch`]: a latch any thread sets, read at the top of
//! every servo cycle and before every request the servo handles while it waits. It cannot be full,
//! never queues behind heartbeats, and aborts whatever roll-out is live when the servo reads it.

use std::io::Write as _;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU8, AtomicU64, Ordering};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use serde::Serialize;
use std::sync::mpsc::{SyncSender, TrySendError};
use surgmoe_shared::message::{DeadmanStatus, Role};
use surgmoe_shared::rest::RolloutState;

use tokio::sync::{broadcast, oneshot, watch};

use crate::clock::{MonotonicClock, Stamp};
use crate::engine::{ServoStage, ServoStats};
use crate::frame::Frame;
use crate::policy::{PolicyOutput, PolicyStage};
use crate::rig::{Camera, Rig, RigStatus, ServoOrder};
use crate::supervisor::{Command, Gate, Refusal, State, SupervisorConfig, SupervisorEvent};

/// Upper edges of the lateness histogram's buckets, µs (the last bucket is open).
pub const JITTER_BUCKETS_US: [u64; 10] = [
    50, 100, 250, 500, 1_000, 2_000, 5_000, 10_000, 33_000, 100_000,
];

/// How late servo cycles started against their absolute deadlines.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct JitterHistogram {
    pub counts: [u64; JITTER_BUCKETS_US.len() + 1],
    pub max_us: u64,
    /// Cycles that started more than one period late.
    pub missed: u64,
    pub cycles: u64,
}

impl JitterHistogram {
    fn record(&mut self, late: Duration, period: Duration) {
        let us = u64::try_from(late.as_micros()).unwrap_or(u64::MAX);
        let bucket = JITTER_BUCKETS_US
            .iter()
            .position(|&edge| us <= edge)
            .unwrap_or(JITTER_BUCKETS_US.len());
        self.counts[bucket] += 1;
        self.max_us = self.max_us.max(us);
        self.missed += u64::from(late > period);
        self.cycles += 1;
    }

    /// The smallest bucket edge at or below which `quantile` of the cycles started, µs.
    pub fn quantile_us(&self, quantile: f64) -> u64 {
        let wanted = (quantile * self.cycles as f64).ceil() as u64;
        let mut seen = 0;
        for (i, count) in self.counts.iter().enumerate() {
            seen += count;
            if seen >= wanted {
                return JITTER_BUCKETS_US.get(i).copied().unwrap_or(self.max_us);
            }
        }
        self.max_us
    }
}

/// What the servo thread publishes every cycle.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Snapshot {
    pub at: Stamp,
    pub cycle: u64,
    pub state: State,
    pub rollout: RolloutState,
    pub gate: Gate,
    pub order: ServoOrder,
    pub status: RigStatus,
    pub deadman: DeadmanSnapshot,
    pub stats: ServoStats,
    pub jitter: JitterHistogram,
    /// The newest frame the servo saw, and the newest policy output.
    pub frame_index: Option<u64>,
    pub output: Option<PolicyOutput>,
    /// Roll-outs started on this runtime (the current one included).
    pub rollout_number: u64,
    /// When the last stop ordered between cycles (a release, an abort) reached the rig.
    pub last_stop_at: Option<Stamp>,
    /// The rig's servo period: a snapshot older than two of them means the loop is not running.
    pub servo_period: Duration,
}

/// `DeadmanStatus` without the allocation-free-unfriendly parts (it is all `Copy`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DeadmanSnapshot {
    pub held: bool,
    pub fresh: bool,
    pub last_seq: u64,
    pub age_ms: Option<f64>,
}

impl From<DeadmanStatus> for DeadmanSnapshot {
    fn from(d: DeadmanStatus) -> Self {
        DeadmanSnapshot {
            held: d.held,
            fresh: d.fresh,
            last_seq: d.last_seq,
            age_ms: d.age_ms,
        }
    }
}

/// A request to the servo thread.
#[derive(Debug)]
pub enum Request {
    /// A supervisor command, answered with its event or its refusal.
    Command {
        command: Command,
        reply: Option<oneshot::Sender<Result<Option<SupervisorEvent>, Refusal>>>,
    },
    /// A fresh roll-out (allowed when the current one is idle or has ended): a new supervisor, the
    /// policy's ensemble forgotten, the rig's next episode (the phantom resets its world).
    /// Answered with the new roll-out's number.
    NewRollout {
        reply: Option<oneshot::Sender<Result<u64, Refusal>>>,
    },
    /// The operator's acknowledge of the last roll-out's fault and of a stop the arm latched
    /// (only between roll-outs). Answered with the number of the faulted roll-out it
    /// acknowledged (`None`: there was none, only the arm's latch).
    AcknowledgeFault {
        reply: Option<oneshot::Sender<Result<Option<u64>, Refusal>>>,
    },
    /// The cycle log's health (a write failure faults the roll-out; it stays failed).
    RecordingOk(bool),
    /// The server's episode recorder's health: a write failure faults the roll-out, and the
    /// recorder says when it can write again (its stranded episode committed).
    EpisodesRecordingOk(bool),
    /// The audit log's health (while it cannot be written the arm holds; it survives a new
    /// roll-out).
    AuditOk(bool),
    /// A supervisor command for roll-out `rollout_number` only: refused when another roll-out
    /// is current (a late approval of an ended roll-out never reaches the next one).
    CommandFor {
        rollout_number: u64,
        command: Command,
        reply: Option<oneshot::Sender<Result<Option<SupervisorEvent>, Refusal>>>,
    },
}

/// The abort's own path (STYLE §4, "Abort is a one-way latch with its own path"): a counter of
/// abort requests that any thread increases and the servo thread compares with the last it acted
/// on, at the top of every cycle and before every request it handles between cycles. Unlike the
/// bounded request queue it cannot be full, so heartbeats flooding the queue, or a rig that is
/// slow to drain it, never delay or refuse an abort; the servo aborts whatever roll-out is live
/// when it reads the switch (an abort with nothing live changes nothing).
#[derive(Debug, Default)]
pub struct AbortSwitch {
    requested: AtomicU64,
    by: AtomicU8,
    /// The roll-out the newest request aims at (0: whatever is live).
    target: AtomicU64,
    /// The newest request's reason. Writers hold the lock only to copy a string; the servo takes
    /// it with `try_lock` and never waits for it (it falls back to [`AbortSwitch::FALLBACK_REASON`]).
    reason: std::sync::Mutex<String>,
}

impl AbortSwitch {
    /// The reason the servo records when a writer holds the reason at that instant.
    pub const FALLBACK_REASON: &'static str = "abort requested";

    /// Latches an abort of roll-out `target` (its number; `None`: whatever is live, and an idle
    /// loop has nothing live); returns the request's number (1, 2, …). A named roll-out is
    /// aborted in any state before its end, `Idle` included: the server creates a roll-out
    /// before its start reaches the loop, and an abort in between must not be lost.
    pub fn request(&self, by: Role, reason: &str, target: Option<u64>) -> u64 {
        {
            let mut slot = self
                .reason
                .lock()
                .unwrap_or_else(std::sync::PoisonError::into_inner);
            reason.clone_into(&mut slot);
        }
        self.by.store(role_code(by), Ordering::Release);
        self.target.store(target.unwrap_or(0), Ordering::Release);
        self.requested.fetch_add(1, Ordering::AcqRel) + 1
    }

    /// The newest request when it is newer than `seen`: (its number, who, why, which roll-out).
    fn newer_than(&self, seen: u64) -> Option<(u64, Role, String, Option<u64>)> {
        let requested = self.requested.load(Ordering::Acquire);
        if requested == seen {
            return None;
        }
        let by = role_of(self.by.load(Ordering::Acquire));
        let target = Some(self.target.load(Ordering::Acquire)).filter(|&n| n != 0);
        let reason = self
            .reason
            .try_lock()
            .map_or_else(|_| Self::FALLBACK_REASON.to_owned(), |slot| slot.clone());
        Some((requested, by, reason, target))
    }
}

const fn role_code(role: Role) -> u8 {
    match role {
        Role::Operator => 0,
        Role::Supervisor => 1,
        Role::Viewer => 2,
    }
}

const fn role_of(code: u8) -> Role {
    match code {
        0 => Role::Operator,
        2 => Role::Viewer,
        // Never written; an abort is never dropped for an unreadable role.
        _ => Role::Supervisor,
    }
}

struct ServoThread {
    rig: Box<dyn Rig>,
    servo: ServoStage,
    events: broadcast::Sender<RolloutEvent>,
    policy_generation: Arc<AtomicU64>,
    policy_period: Duration,
    rollout_number: u64,
    /// When a stop last reached the rig outside the cycle (release, abort, heartbeat loss).
    last_stop_at: Option<Stamp>,
    abort: Arc<AbortSwitch>,
    /// The last abort request acted on.
    aborts_seen: u64,
    /// Whether the policy thread should predict: only while a roll-out is live (awaiting
    /// approval, running or held), so an idle server costs little.
    policy_active: Arc<AtomicBool>,
    /// When the policy was last woken: outputs from before it (computed before a pause) are not
    /// the policy's current word and are not passed to the supervisor.
    policy_resumed_at: Stamp,
    /// Someone outside the loop wants camera frames (a viewer of the stream): the phantom renders
    /// in its cycle while this or the policy wants them, and rests otherwise.
    frames_wanted: Arc<AtomicBool>,
    /// The faulted roll-out's fault was acknowledged: only then may the next one be created.
    fault_acknowledged: bool,
    /// The server's audit log can be written (kept across roll-outs).
    audit_ok: bool,
    /// The cycle log's and the episode recorder's health, carried into every new roll-out (a
    /// recorder that failed is still failed until it says otherwise).
    recording_ok: bool,
    episodes_recording_ok: bool,
}

impl ServoThread {
    /// Wakes or pauses the policy thread with the roll-out: it predicts while one is live.
    fn pace_policy(&mut self, now: Stamp) {
        let state = self.servo.state();
        let live = !(state.is_terminal() || state == State::Idle);
        let was = self.policy_active.swap(live, Ordering::AcqRel);
        if live && !was {
            self.policy_resumed_at = now;
        }
    }

    /// Acts on an abort latched since the last look: whatever roll-out is live is aborted.
    fn check_abort(&mut self, now: Stamp, clock: MonotonicClock) {
        let Some((number, by, reason, target)) = self.abort.newer_than(self.aborts_seen) else {
            return;
        };
        self.aborts_seen = number;
        let state = self.servo.state();
        let nothing_live = match target {
            // A named roll-out: aborted until it ends, in `Idle` too (created, not yet started).
            Some(rollout_number) => rollout_number != self.rollout_number || state.is_terminal(),
            None => state.is_terminal() || state == State::Idle,
        };
        if nothing_live {
            return;
        }
        self.handle(
            Request::Command {
                command: Command::Abort { by, reason },
                reply: None,
            },
            now,
            clock,
        );
    }

    fn handle(&mut self, request: Request, now: Stamp, clock: MonotonicClock) {
        match request {
            Request::Command { command, reply } => {
                let result =
                    if matches!(command, Command::Start) && self.servo.state() == State::Idle {
                        // The rig prepares the start (the UR5e tares its force sensor) or refuses it.
                        self.rig
                            .start_rollout()
                            .map_err(|error| Refusal::RigUnavailable {
                                detail: error.to_string(),
                            })
                            .and_then(|()| self.servo.command(&command, now))
                    } else {
                        self.servo.command(&command, now)
                    };
                if let Ok(Some(event)) = &result {
                    if event.from == RolloutState::Running && event.to != RolloutState::Running {
                        // The arm stops now; the next cycle holds as well.
                        self.rig.hold_now();
                        self.last_stop_at = Some(clock.now());
                    }
                    let _ = self.events.send(RolloutEvent {
                        rollout_number: self.rollout_number,
                        event: event.clone(),
                    });
                }
                if let Some(reply) = reply {
                    let _ = reply.send(result);
                }
            }
            Request::NewRollout { reply } => {
                let state = self.servo.state();
                let result = if let State::Faulted { fault, .. } = state
                    && !self.fault_acknowledged
                {
                    // A fault is understood before anything runs again (like an arm's stop).
                    Err(Refusal::FaultNotAcknowledged {
                        fault: fault.code(),
                    })
                } else if state.is_terminal() || state == State::Idle {
                    let number = self.rollout_number + 1;
                    match self.rig.new_episode(number) {
                        Ok(()) => {
                            self.servo = ServoStage::new(
                                *self.servo.supervisor().config(),
                                self.policy_period,
                                now,
                            )
                            .with_deadman_from_rig(self.rig.has_enabling_device());
                            self.servo.set_audit_ok(self.audit_ok);
                            self.servo.set_recording_ok(self.recording_ok);
                            self.servo
                                .set_episodes_recording_ok(self.episodes_recording_ok);
                            // The last roll-out's outputs and frames are not this one's.
                            self.policy_resumed_at = now;
                            self.policy_generation.fetch_add(1, Ordering::Release);
                            self.rollout_number = number;
                            self.fault_acknowledged = false;
                            Ok(number)
                        }
                        Err(error) => Err(Refusal::RigUnavailable {
                            detail: error.to_string(),
                        }),
                    }
                } else {
                    Err(Refusal::InvalidState {
                        state: state.rollout_state(),
                        action: "start a new roll-out",
                        needed: "the current one to have ended",
                    })
                };
                if let Some(reply) = reply {
                    let _ = reply.send(result);
                }
            }
            Request::AcknowledgeFault { reply } => {
                let state = self.servo.state();
                let result = if state.is_terminal() || state == State::Idle {
                    // The arm's latch first: while its cause is present nothing is acknowledged.
                    self.rig
                        .acknowledge_fault()
                        .map_err(|error| Refusal::AcknowledgeFailed {
                            detail: error.to_string(),
                        })
                        .map(|()| {
                            matches!(state, State::Faulted { .. }).then(|| {
                                self.fault_acknowledged = true;
                                self.rollout_number
                            })
                        })
                } else {
                    Err(Refusal::InvalidState {
                        state: state.rollout_state(),
                        action: "acknowledge a fault",
                        needed: "no roll-out in progress",
                    })
                };
                if let Some(reply) = reply {
                    let _ = reply.send(result);
                }
            }
            Request::RecordingOk(ok) => {
                self.recording_ok = ok;
                self.servo.set_recording_ok(ok);
            }
            Request::EpisodesRecordingOk(ok) => {
                self.episodes_recording_ok = ok;
                self.servo.set_episodes_recording_ok(ok);
            }
            Request::AuditOk(ok) => {
                self.audit_ok = ok;
                self.servo.set_audit_ok(ok);
            }
            Request::CommandFor {
                rollout_number,
                command,
                reply,
            } => {
                if rollout_number == self.rollout_number {
                    self.handle(Request::Command { command, reply }, now, clock);
                } else if let Some(reply) = reply {
                    let _ = reply.send(Err(Refusal::OtherRollout {
                        asked: rollout_number,
                        current: self.rollout_number,
                    }));
                }
            }
        }
    }
}

/// A supervisor event and the roll-out it belongs to (the number the snapshots carry).
#[derive(Debug, Clone, PartialEq)]
pub struct RolloutEvent {
    pub rollout_number: u64,
    pub event: SupervisorEvent,
}

/// Why the live runtime could not start.
#[derive(Debug, thiserror::Error)]
pub enum LiveError {
    #[error("cannot start the {name} thread: {source}")]
    Thread {
        name: &'static str,
        source: std::io::Error,
    },
}

/// Options of the live loop.
#[derive(Debug, Clone)]
pub struct LiveOptions {
    pub supervisor: SupervisorConfig,
    /// Time one policy action spans (the training data's frame period).
    pub policy_period: Duration,
    /// Where the servo cycles are recorded as JSON lines (`None`: not recorded). A write error
    /// (a full disk) faults the roll-out.
    pub record_to: Option<PathBuf>,
    /// Run the servo and policy threads at real-time priority (`SCHED_FIFO`) where the OS
    /// allows it; where it does not, they run at normal priority and a warning says why.
    pub realtime: bool,
}

/// `SCHED_FIFO` priorities (1–99): the servo cycle above the policy, both above every normal
/// thread (the server, the viewers' encoders, the recorder).
pub const SERVO_PRIORITY: u8 = 80;
pub const POLICY_PRIORITY: u8 = 40;

/// Which of the loop's threads got real-time priority.
#[derive(Debug, Default)]
pub struct RealtimeThreads {
    pub servo: AtomicBool,
    pub policy: AtomicBool,
}

/// Lowers the calling thread to nice 10 (`SCHED_OTHER`), and with it the threads it creates
/// (they inherit it): work for people, such as the phantom's display view, then runs on the
/// time the loop, the policy and the server leave, and is what slows down when the machine is
/// short of time. Raising one's own nice value needs no privilege; where it fails anyway the
/// thread stays at normal priority (a warning). Returns whether it was lowered.
pub fn make_background(thread: &str) -> bool {
    use thread_priority::{
        NormalThreadSchedulePolicy, ThreadPriority, ThreadPriorityValue, ThreadSchedulePolicy,
        set_thread_priority_and_policy, thread_native_id,
    };
    // The crate maps 0..=99 onto nice 19..=-20: 22 is nice 10.
    let result = ThreadPriorityValue::try_from(22u8)
        .map_err(|e| e.to_owned())
        .and_then(|value| {
            set_thread_priority_and_policy(
                thread_native_id(),
                ThreadPriority::Crossplatform(value),
                ThreadSchedulePolicy::Normal(NormalThreadSchedulePolicy::Other),
            )
            .map_err(|e| format!("{e:?}"))
        });
    match result {
        Ok(()) => true,
        Err(why) => {
            tracing::warn!(thread, %why, "cannot lower the thread's priority; running at normal priority");
            false
        }
    }
}

/// Moves the calling thread to `SCHED_FIFO` at `priority`; false (with a logged warning) where
/// the OS refuses (no `CAP_SYS_NICE`, no `RLIMIT_RTPRIO`, a container that forbids it).
pub fn make_realtime(thread: &str, priority: u8) -> bool {
    use thread_priority::{
        RealtimeThreadSchedulePolicy, ThreadPriority, ThreadPriorityValue, ThreadSchedulePolicy,
        set_thread_priority_and_policy, thread_native_id,
    };
    let result = ThreadPriorityValue::try_from(priority)
        .map_err(|e| e.to_owned())
        .and_then(|value| {
            set_thread_priority_and_policy(
                thread_native_id(),
                ThreadPriority::Crossplatform(value),
                ThreadSchedulePolicy::Realtime(RealtimeThreadSchedulePolicy::Fifo),
            )
            .map_err(|e| format!("{e:?}"))
        });
    match result {
        Ok(()) => {
            tracing::info!(
                thread,
                priority,
                "running at real-time priority (SCHED_FIFO)"
            );
            true
        }
        Err(why) => {
            tracing::warn!(
                thread,
                %why,
                "cannot run at real-time priority (needs CAP_SYS_NICE or an rtprio limit); running at normal priority"
            );
            false
        }
    }
}

impl Default for LiveOptions {
    /// The default supervisor, actions spanning the phantom's (and the training data's) frame
    /// period, nothing recorded.
    fn default() -> Self {
        LiveOptions {
            supervisor: SupervisorConfig::default(),
            policy_period: crate::phantom::frame_period(),
            record_to: None,
            realtime: false,
        }
    }
}

/// One servo cycle as the recorder writes it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct CycleRecord {
    pub at_s: f64,
    pub cycle: u64,
    pub rollout: RolloutState,
    pub moving: bool,
    pub tip_camera_m: [f64; 3],
    pub gripper_closed: bool,
    pub rcm_error_mm: f64,
    pub frame_index: Option<u64>,
    pub commanded_delta_m: Option<[f64; 3]>,
}

/// Queue of the recorder: the servo never waits for the disk; a full queue drops a record.
const RECORD_QUEUE: usize = 4096;

fn recorder_loop(
    path: &std::path::Path,
    records: &std::sync::mpsc::Receiver<CycleRecord>,
    requests: &SyncSender<Request>,
) {
    let fail = |error: &dyn std::fmt::Display| {
        tracing::error!(path = %path.display(), %error, "the recorder cannot write; faulting the roll-out");
        // Retried until the servo takes it: losing this message would hide the failure.
        let mut message = Request::RecordingOk(false);
        loop {
            match requests.try_send(message) {
                Ok(()) => break,
                Err(TrySendError::Full(m)) => {
                    message = m;
                    std::thread::sleep(Duration::from_millis(1));
                }
                Err(TrySendError::Disconnected(_)) => break,
            }
        }
    };
    let file = match std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(path)
    {
        Ok(f) => f,
        Err(e) => return fail(&e),
    };
    let mut out = std::io::BufWriter::new(file);
    let write = |record: &CycleRecord, out: &mut std::io::BufWriter<std::fs::File>| {
        serde_json::to_writer(&mut *out, record)
            .map_err(std::io::Error::from)
            .and_then(|()| out.write_all(b"\n"))
    };
    while let Ok(record) = records.recv() {
        // Everything queued is written, then flushed: a full disk shows within a cycle or two.
        let mut result = write(&record, &mut out);
        while result.is_ok() {
            match records.try_recv() {
                Ok(more) => result = write(&more, &mut out),
                Err(_) => break,
            }
        }
        if let Err(error) = result.and_then(|()| out.flush()) {
            return fail(&error);
        }
    }
    if let Err(error) = out.flush() {
        fail(&error);
    }
}

/// The running loop; dropping it stops and joins its threads (the arm holds).
#[derive(Debug)]
pub struct LiveRuntime {
    requests: SyncSender<Request>,
    snapshots: watch::Receiver<Snapshot>,
    frames: watch::Receiver<Option<Arc<Frame>>>,
    outputs: watch::Receiver<Option<PolicyOutput>>,
    events: broadcast::Sender<RolloutEvent>,
    clock: MonotonicClock,
    stop: Arc<AtomicBool>,
    abort: Arc<AbortSwitch>,
    frames_wanted: Arc<AtomicBool>,
    realtime: Arc<RealtimeThreads>,
    threads: Vec<JoinHandle<()>>,
}

/// Queue length of the request channel: a producer that finds it full is told "busy".
const REQUEST_QUEUE: usize = 64;

impl LiveRuntime {
    /// Starts the loop on `rig` with `policy`. The first roll-out is created in `Idle`; send
    /// [`Command::Start`] to ask for approval.
    pub fn start(
        mut rig: Box<dyn Rig>,
        mut policy: PolicyStage,
        options: &LiveOptions,
    ) -> Result<LiveRuntime, LiveError> {
        let clock = MonotonicClock::start();
        let stop = Arc::new(AtomicBool::new(false));
        let abort = Arc::new(AbortSwitch::default());
        let policy_active = Arc::new(AtomicBool::new(false));
        let frames_wanted = Arc::new(AtomicBool::new(false));
        let policy_generation = Arc::new(AtomicU64::new(0));
        let (requests_tx, requests_rx) = std::sync::mpsc::sync_channel(REQUEST_QUEUE);
        let (frames_tx, frames_rx) = watch::channel::<Option<Arc<Frame>>>(None);
        let (outputs_tx, outputs_rx) = watch::channel::<Option<PolicyOutput>>(None);
        let (events_tx, _) = broadcast::channel(256);
        let now = clock.now();
        let servo = ServoStage::new(options.supervisor, options.policy_period, now)
            .with_deadman_from_rig(rig.has_enabling_device());
        let policy_period = options.policy_period;
        let initial = Snapshot {
            at: now,
            cycle: 0,
            state: servo.state(),
            rollout: servo.state().rollout_state(),
            gate: Gate::Hold,
            order: ServoOrder::Hold,
            status: rig.status(),
            deadman: servo.supervisor().deadman_status(now).into(),
            stats: servo.stats(),
            jitter: JitterHistogram::default(),
            frame_index: None,
            output: None,
            rollout_number: 1,
            last_stop_at: None,
            servo_period: rig.servo_period(),
        };
        let (snapshots_tx, snapshots_rx) = watch::channel(initial);
        let realtime = Arc::new(RealtimeThreads::default());
        let mut threads = Vec::new();
        let records = match &options.record_to {
            Some(path) => {
                let (records_tx, records_rx) = std::sync::mpsc::sync_channel(RECORD_QUEUE);
                let (path, requests) = (path.clone(), requests_tx.clone());
                threads.push(spawn("surgmoe-recorder", move || {
                    recorder_loop(&path, &records_rx, &requests);
                })?);
                Some(records_tx)
            }
            None => None,
        };

        if let Some(mut camera) = rig.take_camera() {
            let (stop, frames_tx) = (Arc::clone(&stop), frames_tx.clone());
            threads.push(spawn("surgmoe-camera", move || {
                camera_loop(camera.as_mut(), &frames_tx, &stop, clock);
            })?);
        }
        {
            let stop = Arc::clone(&stop);
            let generation = Arc::clone(&policy_generation);
            let active = Arc::clone(&policy_active);
            let mut frames = frames_rx.clone();
            let (realtime, wanted) = (Arc::clone(&realtime), options.realtime);
            if options.realtime {
                // Threads inherit their creator's scheduling: the policy's rayon workers are
                // started here, on a normal thread, so a FIFO policy thread cannot hand its
                // priority to a worker per core (which would starve the server's other threads
                // through every forward pass).
                let _ = rayon::current_num_threads();
            }
            threads.push(spawn("surgmoe-policy", move || {
                if wanted {
                    realtime
                        .policy
                        .store(make_realtime("policy", POLICY_PRIORITY), Ordering::Release);
                }
                let mut seen_generation = 0;
                while !stop.load(Ordering::Relaxed) {
                    if !active.load(Ordering::Acquire) {
                        // No roll-out is live: nothing to predict for (the servo wakes us).
                        std::thread::sleep(Duration::from_millis(5));
                        continue;
                    }
                    let wanted = generation.load(Ordering::Acquire);
                    if wanted != seen_generation {
                        policy.reset();
                        seen_generation = wanted;
                    }
                    if !frames.has_changed().unwrap_or(false) {
                        std::thread::sleep(Duration::from_millis(1));
                        continue;
                    }
                    let frame = frames.borrow_and_update().clone();
                    let Some(frame) = frame else { continue };
                    let output = policy.step(&frame, || clock.now());
                    outputs_tx.send_replace(Some(output));
                }
            })?);
        }
        {
            let stop = Arc::clone(&stop);
            let events = events_tx.clone();
            let mut outputs = outputs_rx.clone();
            let frames = frames_rx.clone();
            let abort = Arc::clone(&abort);
            let policy_active = Arc::clone(&policy_active);
            let frames_wanted = Arc::clone(&frames_wanted);
            let (realtime, wanted) = (Arc::clone(&realtime), options.realtime);
            threads.push(spawn("surgmoe-servo", move || {
                if wanted {
                    realtime
                        .servo
                        .store(make_realtime("servo", SERVO_PRIORITY), Ordering::Release);
                }
                let mut thread = ServoThread {
                    rig,
                    servo,
                    events,
                    policy_generation,
                    policy_period,
                    rollout_number: 1,
                    last_stop_at: None,
                    abort,
                    aborts_seen: 0,
                    policy_active,
                    policy_resumed_at: now,
                    frames_wanted,
                    fault_acknowledged: false,
                    audit_ok: true,
                    recording_ok: true,
                    episodes_recording_ok: true,
                };
                let period = thread.rig.servo_period();
                let mut jitter = JitterHistogram::default();
                let mut deadline = Instant::now();
                let mut cycle = 0u64;
                let mut frame_at: Option<Stamp> = None;
                let mut frame_index: Option<u64> = None;
                while !stop.load(Ordering::Relaxed) {
                    let started = Instant::now();
                    jitter.record(started.saturating_duration_since(deadline), period);
                    let now = clock.stamp(started);
                    // The abort first: it must not wait behind the queue.
                    thread.check_abort(now, clock);
                    while let Ok(request) = requests_rx.try_recv() {
                        thread.handle(request, now, clock);
                    }
                    thread.pace_policy(now);
                    let resumed_at = thread.policy_resumed_at;
                    // An output counts only if its input frame was captured after the wake-up.
                    let latest =
                        (*outputs.borrow_and_update()).filter(|o| o.frame_at >= resumed_at);
                    if let Some(frame) = frames.borrow().as_ref() {
                        frame_at = Some(frame.at);
                        frame_index = Some(frame.index);
                    }
                    // Like outputs, frames from before the wake-up are not the camera's word now.
                    let fresh_frame_at = frame_at.filter(|&at| at >= resumed_at);
                    let report = thread.servo.cycle(
                        thread.rig.as_mut(),
                        latest.as_ref(),
                        fresh_frame_at,
                        now,
                    );
                    if let Some(event) = &report.decision.event {
                        let _ = thread.events.send(RolloutEvent {
                            rollout_number: thread.rollout_number,
                            event: event.clone(),
                        });
                    }
                    // The phantom's camera is part of its cycle: render the world it just stepped,
                    // when the policy or a viewer wants to see it (an idle server rests).
                    let index = frame_index.map_or(0, |i| i + 1);
                    let watched = thread.frames_wanted.load(Ordering::Acquire);
                    let wanted = thread.policy_active.load(Ordering::Acquire) || watched;
                    thread.rig.want_display(watched);
                    if wanted && let Ok(Some(frame)) = thread.rig.capture(index, clock.now()) {
                        frame_at = Some(frame.at);
                        frame_index = Some(frame.index);
                        frames_tx.send_replace(Some(Arc::new(frame)));
                    }
                    cycle += 1;
                    if let Some(records) = &records {
                        let _ = records.try_send(CycleRecord {
                            at_s: now.as_secs_f64(),
                            cycle,
                            rollout: report.decision.state,
                            moving: report.decision.gate == Gate::Move,
                            tip_camera_m: report.status.tip_camera_m,
                            gripper_closed: report.status.gripper_closed,
                            rcm_error_mm: report.status.rcm_error_m * 1e3,
                            frame_index,
                            commanded_delta_m: match report.order {
                                ServoOrder::Move { delta_camera_m, .. } => Some(delta_camera_m),
                                ServoOrder::Hold => None,
                            },
                        });
                    }
                    snapshots_tx.send_replace(Snapshot {
                        at: now,
                        cycle,
                        state: thread.servo.state(),
                        rollout: report.decision.state,
                        gate: report.decision.gate,
                        order: report.order,
                        status: report.status,
                        deadman: thread.servo.supervisor().deadman_status(now).into(),
                        stats: thread.servo.stats(),
                        jitter,
                        frame_index,
                        output: latest,
                        rollout_number: thread.rollout_number,
                        last_stop_at: thread.last_stop_at,
                        servo_period: period,
                    });
                    deadline += period;
                    // The wait for the next cycle listens for requests: a release, an abort or a
                    // fault reaches the rig at once, not at the next cycle.
                    loop {
                        let after = Instant::now();
                        if deadline <= after {
                            if after - deadline > period * 4 {
                                // Far behind (the machine stalled): start afresh, no burst.
                                deadline = after;
                            }
                            break;
                        }
                        match requests_rx.recv_timeout(deadline - after) {
                            Ok(request) => {
                                let at = clock.now();
                                thread.check_abort(at, clock);
                                thread.handle(request, at, clock);
                            }
                            Err(std::sync::mpsc::RecvTimeoutError::Timeout) => break,
                            Err(std::sync::mpsc::RecvTimeoutError::Disconnected) => {
                                std::thread::sleep(deadline - after);
                                break;
                            }
                        }
                    }
                }
                thread.rig.shutdown();
                // Dropping the record sender ends the recorder after it has written everything.
                drop(records);
            })?);
        }
        Ok(LiveRuntime {
            requests: requests_tx,
            snapshots: snapshots_rx,
            frames: frames_rx,
            outputs: outputs_rx,
            events: events_tx,
            clock,
            stop,
            abort,
            frames_wanted,
            realtime,
            threads,
        })
    }

    /// Which of the loop's threads run at real-time priority (set once each thread started).
    pub fn realtime(&self) -> Arc<RealtimeThreads> {
        Arc::clone(&self.realtime)
    }

    /// Says whether anyone outside the loop (a stream viewer) wants camera frames while no
    /// roll-out is live; the phantom renders only while the policy or a viewer wants them.
    pub fn frames_wanted(&self) -> Arc<AtomicBool> {
        Arc::clone(&self.frames_wanted)
    }

    /// The abort's own path; [`LiveRuntime::request_abort`] sets it.
    pub fn abort_switch(&self) -> Arc<AbortSwitch> {
        Arc::clone(&self.abort)
    }

    /// Aborts whatever roll-out is live at the servo's next look (within one servo cycle), however
    /// full the request queue is; returns the request's number.
    pub fn request_abort(&self, by: Role, reason: &str) -> u64 {
        self.abort.request(by, reason, None)
    }

    pub fn clock(&self) -> MonotonicClock {
        self.clock
    }

    /// The request queue (bounded: `try_send` and answer "busy" when it is full).
    pub fn requests(&self) -> SyncSender<Request> {
        self.requests.clone()
    }

    pub fn snapshots(&self) -> watch::Receiver<Snapshot> {
        self.snapshots.clone()
    }

    pub fn frames(&self) -> watch::Receiver<Option<Arc<Frame>>> {
        self.frames.clone()
    }

    pub fn outputs(&self) -> watch::Receiver<Option<PolicyOutput>> {
        self.outputs.clone()
    }

    pub fn events(&self) -> broadcast::Receiver<RolloutEvent> {
        self.events.subscribe()
    }

    /// Sends a command without waiting for its answer (heartbeats); `Busy` when the queue is full.
    pub fn send(&self, command: Command) -> Result<(), CommandError> {
        self.requests
            .try_send(Request::Command {
                command,
                reply: None,
            })
            .map_err(|e| match e {
                TrySendError::Full(_) => CommandError::Busy,
                TrySendError::Disconnected(_) => CommandError::Stopped,
            })
    }

    /// Sends a command and waits for its answer (blocking; for tests, benches and the CLI).
    pub fn command_blocking(
        &self,
        command: Command,
    ) -> Result<Option<SupervisorEvent>, CommandError> {
        let (reply, answer) = oneshot::channel();
        self.requests
            .try_send(Request::Command {
                command,
                reply: Some(reply),
            })
            .map_err(|_| CommandError::Busy)?;
        answer
            .blocking_recv()
            .map_err(|_| CommandError::Stopped)?
            .map_err(CommandError::Refused)
    }

    /// Asks for a fresh roll-out (blocking); its number.
    pub fn new_rollout_blocking(&self) -> Result<u64, CommandError> {
        let (reply, answer) = oneshot::channel();
        self.requests
            .try_send(Request::NewRollout { reply: Some(reply) })
            .map_err(|_| CommandError::Busy)?;
        answer
            .blocking_recv()
            .map_err(|_| CommandError::Stopped)?
            .map_err(CommandError::Refused)
    }

    /// Acknowledges the last roll-out's fault and a stop the arm latched (blocking; for tests
    /// and the CLI). The server audits it with the operator's reason.
    pub fn acknowledge_fault_blocking(&self) -> Result<Option<u64>, CommandError> {
        let (reply, answer) = oneshot::channel();
        self.requests
            .try_send(Request::AcknowledgeFault { reply: Some(reply) })
            .map_err(|_| CommandError::Busy)?;
        answer
            .blocking_recv()
            .map_err(|_| CommandError::Stopped)?
            .map_err(CommandError::Refused)
    }

    /// Stops the threads and joins them; the servo thread holds the arm on its way out.
    pub fn shutdown(mut self) {
        self.stop_threads();
    }

    fn stop_threads(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        for thread in self.threads.drain(..) {
            let _ = thread.join();
        }
    }
}

impl Drop for LiveRuntime {
    fn drop(&mut self) {
        self.stop_threads();
    }
}

/// Why a blocking command did not get an answer.
#[derive(Debug, thiserror::Error)]
pub enum CommandError {
    #[error("the servo loop is busy (request queue full); try again")]
    Busy,
    #[error("the servo loop has stopped")]
    Stopped,
    #[error(transparent)]
    Refused(Refusal),
}

fn spawn(
    name: &'static str,
    body: impl FnOnce() + Send + 'static,
) -> Result<JoinHandle<()>, LiveError> {
    std::thread::Builder::new()
        .name(name.to_owned())
        .spawn(body)
        .map_err(|source| LiveError::Thread { name, source })
}

fn camera_loop(
    camera: &mut dyn Camera,
    frames: &watch::Sender<Option<Arc<Frame>>>,
    stop: &AtomicBool,
    clock: MonotonicClock,
) {
    let now = move || clock.now();
    while !stop.load(Ordering::Relaxed) {
        match camera.next_frame(Duration::from_millis(100), &now) {
            Ok(Some(frame)) => {
                frames.send_replace(Some(Arc::new(frame)));
            }
            Ok(None) => {}
            Err(error) => {
                // The frames stop; the supervisor's camera-stall rule faults the roll-out.
                tracing::error!(%error, "the camera failed; no more frames");
                break;
            }
        }
    }
}
