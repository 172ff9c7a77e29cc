//! The safety supervisor: the one place that decides whether the arm may move this cycle.
//!
//! It is a pure state machine. It does no I/O, reads no clock and owns no channel: the servo stage
//! hands it the cycle's observations and `now`, and it returns a [`Decision`] (a [`Gate`] and
//! at most one event). Operator and supervisor actions arrive as [`Command`]s; a refused command
//! changes nothing ([`Supervisor::decide`] runs on `&self`, only an accepted one is applied). The
//! same inputs give the same decisions, so headless evaluation replays exactly and every rule is
//! tested without a socket.
//!
//! Motion ([`Gate::Move`]) needs every one of these at once; anything else holds the arm:
//! - the roll-out is `Running`: approved at the start and at every phase gate passed so far;
//! - the deadman is in the enabling position, its heartbeat is newer than the timeout, and it was
//!   pressed (a release → press edge) after the last stop, approval, hold or fault;
//! - no fault: camera frames and policy outputs are fresh, the policy's output is finite, the
//!   robot is in a normal mode and connected, the measured RCM error is under its limit, the last
//!   commands were not refused too many times in a row, the recorder is writing;
//! - the tool force is under the tissue-tension limit, and this cycle's command is within limits.
//!
//! A fault ends the roll-out (`Faulted`): it never resumes; a new roll-out and a fresh approval
//! are needed. An abort ends it as `Aborted`. [`Gate::default`] is a hold.

use std::time::Duration;

use serde::{Deserialize, Serialize};
use surgmoe_shared::message::{DeadmanStatus, RobotMode, Role};
use surgmoe_shared::rest::RolloutState;
use surgmoe_shared::{NUM_PHASES, Phase};

use crate::clock::Stamp;

/// `value` is at most `limit`; false for NaN, so a NaN measurement fails every limit.
fn within(value: f64, limit: f64) -> bool {
    value <= limit
}

/// Limits and timeouts of the supervisor (DESIGN.md §7; `docs/runtime.md` has the fault table).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SupervisorConfig {
    /// A deadman heartbeat older than this holds the arm, ms.
    pub heartbeat_timeout_ms: u64,
    /// No new camera frame for this long is a fault, ms.
    pub camera_stall_ms: u64,
    /// No new policy output for this long is a fault, ms.
    pub inference_stall_ms: u64,
    /// This many refused commands in a row is a fault.
    pub refusal_streak: u32,
    /// Measured distance of the shaft from the trocar above this is a fault, m.
    pub max_rcm_error_m: f64,
    /// Tool (tissue-tension) force above this (or not finite) holds the arm at once, N; for
    /// `force_fault_cycles` cycles in a row it faults the roll-out.
    pub max_tool_force_n: f64,
    /// Consecutive servo cycles over the force limit that fault the roll-out (a contact spike
    /// as the jaws close is not tissue tension; a sustained pull is).
    pub force_fault_cycles: u32,
    /// Largest tip displacement one policy step may ask for, m (the output-limit check).
    pub max_policy_step_m: f64,
    /// Phases whose entry needs the operator's approval, in phase id order.
    pub approval_phases: [bool; NUM_PHASES],
    /// Consecutive policy steps that must agree on a gated phase before the supervisor holds.
    pub phase_debounce: u32,
    /// Withdrawal of the tip from where the jaws closed, as the rig measures it, that is Retract
    /// whatever the policy estimates, m: the Retract gate fires for any policy (ACT's motion
    /// labeller almost never says Retract). The policy's estimate stays an earlier trigger.
    /// `None`: the policy's estimate alone (evaluations recorded before the measured gate).
    pub measured_retract_m: Option<f64>,
}

impl Default for SupervisorConfig {
    fn default() -> Self {
        let mut approval_phases = [false; NUM_PHASES];
        approval_phases[usize::from(Phase::Retract.id())] = true;
        SupervisorConfig {
            heartbeat_timeout_ms: 150,
            camera_stall_ms: Self::DEFAULT_CAMERA_STALL_MS,
            inference_stall_ms: Self::DEFAULT_INFERENCE_STALL_MS,
            refusal_streak: 5,
            force_fault_cycles: 3,
            max_rcm_error_m: 0.003,
            max_tool_force_n: 3.0,
            max_policy_step_m: 0.003,
            approval_phases,
            phase_debounce: 3,
            measured_retract_m: Some(Self::DEFAULT_MEASURED_RETRACT_M),
        }
    }
}

impl SupervisorConfig {
    /// The default camera-stall limit, ms (more than 7 frames at 30 fps).
    pub const DEFAULT_CAMERA_STALL_MS: u64 = 250;
    /// The default inference-stall limit, ms.
    pub const DEFAULT_INFERENCE_STALL_MS: u64 = 500;
    /// The default measured Retract trigger, m: under a frame of the expert's retraction (0.7 mm
    /// a frame), 2.5 times ACT's drift while it holds (0.2 mm in 2 s), and about half the
    /// smallest pull the phantom counted as a retraction (ACT, 0.92 mm in all: a grasp on a
    /// bowel the surgeon had already straightened). ACT retracts slowly (1–2 mm in 9 s), so a
    /// larger bound let some of its pulls go ungated (2 mm: 3 of 60; 1 mm: that one).
    pub const DEFAULT_MEASURED_RETRACT_M: f64 = 0.0005;

    fn heartbeat_timeout(&self) -> Duration {
        Duration::from_millis(self.heartbeat_timeout_ms)
    }

    /// The gated phases, by name, for display.
    pub fn gated_phases(&self) -> Vec<Phase> {
        Phase::ALL
            .into_iter()
            .filter(|p| self.approval_phases[usize::from(p.id())])
            .collect()
    }
}

/// The three positions of an enabling device (IEC 60204-1 §10.9): only the middle one enables.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DeadmanPosition {
    Released,
    Pressed,
    /// Squeezed past the enabling position (a panic grip): stops like a release.
    OverPressed,
}

/// What the supervisor knows of the deadman: the last accepted heartbeat and whether a fresh
/// press edge has happened since the last stop.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Deadman {
    /// Unknown until the first heartbeat of a connection: no edge can come from "unknown".
    position: Option<DeadmanPosition>,
    last_seq: Option<u64>,
    last_at: Option<Stamp>,
    /// A release → press edge was seen since the last disarm.
    armed: bool,
}

impl Deadman {
    const fn new() -> Deadman {
        Deadman {
            position: None,
            last_seq: None,
            last_at: None,
            armed: false,
        }
    }

    fn fresh(&self, now: Stamp, timeout: Duration) -> bool {
        self.last_at.is_some_and(|at| now.since(at) <= timeout)
    }

    fn enabling(&self, now: Stamp, timeout: Duration) -> bool {
        self.position == Some(DeadmanPosition::Pressed) && self.fresh(now, timeout)
    }

    /// The heartbeat as it would be accepted; `None` for an old or repeated sequence number.
    fn after_heartbeat(&self, seq: u64, position: DeadmanPosition, now: Stamp) -> Option<Deadman> {
        if self.last_seq.is_some_and(|last| seq <= last) {
            return None;
        }
        let edge = self.position == Some(DeadmanPosition::Released)
            && position == DeadmanPosition::Pressed;
        Some(Deadman {
            position: Some(position),
            last_seq: Some(seq),
            last_at: Some(now),
            armed: match position {
                DeadmanPosition::Pressed => self.armed || edge,
                DeadmanPosition::Released | DeadmanPosition::OverPressed => false,
            },
        })
    }
}

/// Why the arm holds while the roll-out is still live.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum HoldCause {
    /// Approved (or stopped and resumable): waiting for a release → press edge.
    AwaitingPressEdge,
    DeadmanReleased,
    DeadmanOverPressed,
    HeartbeatLost,
    /// The tool force is over the tissue-tension limit (a fault if it stays there).
    ForceOverLimit,
    /// The audit log cannot be written: nothing moves that the record would not show.
    AuditUnavailable,
}

impl HoldCause {
    pub const fn code(self) -> &'static str {
        match self {
            HoldCause::AwaitingPressEdge => "awaiting_press_edge",
            HoldCause::DeadmanReleased => "deadman_released",
            HoldCause::DeadmanOverPressed => "deadman_over_pressed",
            HoldCause::HeartbeatLost => "heartbeat_lost",
            HoldCause::ForceOverLimit => "force_over_limit",
            HoldCause::AuditUnavailable => "audit_unavailable",
        }
    }
}

/// What an approval is for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "kind", content = "phase")]
pub enum ApprovalGate {
    /// The start of the roll-out.
    Start,
    /// Entry into a phase that needs the operator.
    Phase(Phase),
}

/// A fault: the roll-out ends in `Faulted` and the arm stops.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "code")]
pub enum Fault {
    CameraStall {
        age_ms: f64,
        limit_ms: u64,
    },
    InferenceStall {
        age_ms: f64,
        limit_ms: u64,
    },
    /// The policy produced NaN/inf or failed outright.
    PolicyOutputInvalid,
    RefusalStreak {
        refusals: u32,
    },
    RcmError {
        error_mm: f64,
        limit_mm: f64,
    },
    DriverDisconnected,
    ProtectiveStop,
    EmergencyStop,
    /// The arm's servo program or driver latched a stop.
    ArmFault,
    /// The tool force is over the tissue-tension limit (or not finite).
    ToolForce {
        force_n: f64,
        limit_n: f64,
    },
    RecordingFailed,
}

impl Fault {
    pub const fn code(&self) -> &'static str {
        match self {
            Fault::CameraStall { .. } => "camera_stall",
            Fault::InferenceStall { .. } => "inference_stall",
            Fault::PolicyOutputInvalid => "policy_output_invalid",
            Fault::RefusalStreak { .. } => "refusal_streak",
            Fault::RcmError { .. } => "rcm_error",
            Fault::DriverDisconnected => "driver_disconnected",
            Fault::ProtectiveStop => "protective_stop",
            Fault::EmergencyStop => "emergency_stop",
            Fault::ArmFault => "arm_fault",
            Fault::ToolForce { .. } => "tool_force",
            Fault::RecordingFailed => "recording_failed",
        }
    }

    pub fn message(&self) -> String {
        match self {
            Fault::CameraStall { age_ms, limit_ms } => {
                format!("no camera frame for {age_ms:.0} ms (limit {limit_ms} ms)")
            }
            Fault::InferenceStall { age_ms, limit_ms } => {
                format!("no policy output for {age_ms:.0} ms (limit {limit_ms} ms)")
            }
            Fault::PolicyOutputInvalid => "the policy's output was not finite or it failed".into(),
            Fault::RefusalStreak { refusals } => {
                format!(
                    "{refusals} commands in a row were refused by the RCM controller or the arm"
                )
            }
            Fault::RcmError { error_mm, limit_mm } => {
                format!("RCM error {error_mm:.2} mm exceeds {limit_mm:.2} mm")
            }
            Fault::DriverDisconnected => "the arm driver is disconnected".into(),
            Fault::ProtectiveStop => "the robot is in a protective stop".into(),
            Fault::EmergencyStop => "the robot is in an emergency stop".into(),
            Fault::ToolForce { force_n, limit_n } => {
                // Three decimals below 0.1 N, so a small limit and a force just over it do not
                // read the same.
                let decimals = if limit_n.abs() < 0.1 { 3 } else { 2 };
                format!(
                    "the tool force {force_n:.decimals$} N is over the tissue-tension limit {limit_n:.decimals$} N"
                )
            }
            Fault::ArmFault => {
                "the arm's servo program or driver latched a stop (see the rig's fault)".into()
            }
            Fault::RecordingFailed => "the episode recorder cannot write (disk full?)".into(),
        }
    }
}

/// The roll-out state with the data each state carries.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
#[serde(rename_all = "snake_case", tag = "state")]
pub enum State {
    Idle,
    /// `approval_id` names this request for approval (1 for the start, then one more for every
    /// gate of the roll-out): an approval must name it, so it approves this gate and no later one.
    AwaitingApproval {
        since: Stamp,
        gate: ApprovalGate,
        approval_id: u32,
    },
    Running {
        since: Stamp,
    },
    Held {
        since: Stamp,
        cause: HoldCause,
    },
    Completed {
        at: Stamp,
    },
    Aborted {
        at: Stamp,
        by: Role,
    },
    Faulted {
        at: Stamp,
        fault: Fault,
    },
}

impl State {
    pub const fn rollout_state(&self) -> RolloutState {
        match self {
            State::Idle => RolloutState::Idle,
            State::AwaitingApproval { .. } => RolloutState::AwaitingApproval,
            State::Running { .. } => RolloutState::Running,
            State::Held { .. } => RolloutState::Held,
            State::Completed { .. } => RolloutState::Completed,
            State::Aborted { .. } => RolloutState::Aborted,
            State::Faulted { .. } => RolloutState::Faulted,
        }
    }

    pub const fn is_terminal(&self) -> bool {
        self.rollout_state().is_terminal()
    }
}

/// Why the supervisor did what it did: the cause of an event.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(rename_all = "snake_case", tag = "cause")]
pub enum Cause {
    Started,
    Approved {
        by: Role,
        gate: ApprovalGate,
    },
    PhaseGate {
        phase: Phase,
        trigger: GateTrigger,
    },
    DeadmanPressEdge,
    Hold {
        hold: HoldCause,
    },
    Fault {
        fault: Fault,
    },
    Aborted {
        by: Role,
        reason: String,
    },
    Stopped {
        reason: String,
    },
    /// A command was refused (by the output-limit check or by the rig); the state is unchanged.
    CommandRefused {
        streak: u32,
    },
}

impl Cause {
    /// Stable code for telemetry, the audit log and `docs/runtime.md`.
    pub fn code(&self) -> &'static str {
        match self {
            Cause::Started => "started",
            Cause::Approved { .. } => "approved",
            Cause::PhaseGate { .. } => "phase_gate",
            Cause::DeadmanPressEdge => "deadman_press_edge",
            Cause::Hold { hold } => hold.code(),
            Cause::Fault { fault } => fault.code(),
            Cause::Aborted { .. } => "aborted",
            Cause::Stopped { .. } => "stopped",
            Cause::CommandRefused { .. } => "command_refused",
        }
    }
    /// A sentence for the console and the audit log.
    pub fn message(&self) -> String {
        match self {
            Cause::Started => "the roll-out waits for approval to start".into(),
            Cause::Approved { by, gate } => match gate {
                ApprovalGate::Start => format!("{} approved the start", role_name(*by)),
                ApprovalGate::Phase(phase) => {
                    format!("{} approved entry into {}", role_name(*by), phase.name())
                }
            },
            Cause::PhaseGate { phase, trigger } => format!(
                "{} needs the operator's approval ({})",
                phase.name(),
                match trigger {
                    GateTrigger::PolicyEstimate => "the policy estimates it",
                    GateTrigger::MeasuredState => "the jaws are closed and the tip withdraws",
                }
            ),
            Cause::DeadmanPressEdge => "the deadman was pressed: motion resumes".into(),
            Cause::Hold { hold } => match hold {
                HoldCause::AwaitingPressEdge => "release and press the deadman to move".into(),
                HoldCause::DeadmanReleased => "the deadman was released".into(),
                HoldCause::DeadmanOverPressed => "the deadman was squeezed past enabling".into(),
                HoldCause::HeartbeatLost => "the deadman's heartbeats stopped".into(),
                HoldCause::ForceOverLimit => "the tool force is over the tension limit".into(),
                HoldCause::AuditUnavailable => "the audit log cannot be written".into(),
            },
            Cause::Fault { fault } => fault.message(),
            Cause::Aborted { by, reason } => format!("{} aborted: {reason}", role_name(*by)),
            Cause::Stopped { reason } => format!("stopped: {reason}"),
            Cause::CommandRefused { streak } => {
                format!("a command was refused ({streak} in a row)")
            }
        }
    }
}

/// What made a phase gate fire.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum GateTrigger {
    /// The policy's phase estimate, debounced (the early trigger).
    PolicyEstimate,
    /// The rig's measured state (the jaws closed and the tip withdrawing), for any policy.
    MeasuredState,
}

const fn role_name(role: Role) -> &'static str {
    match role {
        Role::Operator => "the operator",
        Role::Supervisor => "the supervisor",
        Role::Viewer => "a viewer",
    }
}

/// One decision of the supervisor: when, why, and the state before and after.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SupervisorEvent {
    pub at: Stamp,
    #[serde(flatten)]
    pub cause: Cause,
    pub from: RolloutState,
    pub to: RolloutState,
}

/// May the arm move this cycle?
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Gate {
    /// Controlled stop: hold the current position (and the gripper as it is).
    #[default]
    Hold,
    Move,
}

/// The result of one cycle.
#[derive(Debug, Clone, PartialEq)]
pub struct Decision {
    pub gate: Gate,
    pub state: RolloutState,
    pub event: Option<SupervisorEvent>,
}

/// What the servo stage observed this cycle.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Observations {
    /// Capture time of the newest camera frame.
    pub frame_at: Option<Stamp>,
    /// Time of the newest policy output.
    pub policy_at: Option<Stamp>,
    /// The newest policy output is finite and the policy did not fail.
    pub policy_ok: bool,
    /// The newest output's tip step (m) for this cycle's command, when it would move.
    pub policy_step_m: f64,
    /// The phase the policy is in: the gate's argmax, or the motion labeller's for ACT.
    pub phase: Option<Phase>,
    /// The policy output is new this cycle: the phase debounce counts policy steps, not the
    /// (faster) servo cycles.
    pub fresh_policy_output: bool,
    pub robot_mode: RobotMode,
    /// Measured distance of the shaft from the trocar, m.
    pub rcm_error_m: f64,
    /// Measured tool force, N, where the rig measures one.
    pub tool_force_n: Option<f64>,
    /// The rig's jaws hold tissue (measured: [`crate::rig::RigStatus::holding`]).
    pub gripper_closed: bool,
    /// The measured tip in the camera frame, m.
    pub tip_camera_m: [f64; 3],
    /// The rig refused the previous command.
    pub last_command_refused: bool,
    /// The recorder is keeping up (no write error).
    pub recording_ok: bool,
    /// The audit log can be written (the server's word; always true headless).
    pub audit_ok: bool,
}

/// Operator, supervisor and system actions.
#[derive(Debug, Clone, PartialEq)]
pub enum Command {
    /// Idle → AwaitingApproval.
    Start,
    /// Approves the request for approval named `approval_id` (`State::AwaitingApproval`).
    Approve {
        by: Role,
        approval_id: u32,
    },
    Abort {
        by: Role,
        reason: String,
    },
    /// A normal end (operator stop, episode finished, time limit).
    Stop {
        reason: String,
    },
    Deadman {
        seq: u64,
        position: DeadmanPosition,
    },
    /// The operator's control connection closed (or the lease moved): as a release, and the next
    /// connection's sequence numbers start afresh.
    DeadmanLost,
}

/// Why a command was refused. Nothing changed.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum Refusal {
    #[error("a {role:?} may not {action}")]
    Forbidden { role: Role, action: &'static str },
    #[error("the roll-out is {state:?}; {action} needs {needed}")]
    InvalidState {
        state: RolloutState,
        action: &'static str,
        needed: &'static str,
    },
    #[error("deadman heartbeat {seq} is not newer than {last}")]
    StaleHeartbeat { seq: u64, last: u64 },
    #[error("the rig cannot start a new episode: {detail}")]
    RigUnavailable { detail: String },
    #[error("the arm's fault is not cleared: {detail}")]
    AcknowledgeFailed { detail: String },
    /// The last roll-out faulted and no one has acknowledged it yet.
    #[error(
        "the last roll-out faulted ({fault}); acknowledge the fault with a reason before the next one"
    )]
    FaultNotAcknowledged { fault: &'static str },
    /// The rig's hardware enabling device is the deadman here; the console's is not taken.
    #[error("the deadman is the arm's three-position enabling device; the console's is not used")]
    DeadmanIsTheEnablingDevice,
    /// The command was for a roll-out that is no longer the loop's current one.
    #[error("roll-out {asked} is no longer current (the loop runs roll-out {current})")]
    OtherRollout { asked: u64, current: u64 },
    /// The approval names another request than the one pending (a late or retried approval
    /// must not approve a later gate).
    #[error(
        "approval {approval_id} is not the pending one: the roll-out awaits approval {pending_id} ({gate:?})"
    )]
    ApprovalMismatch {
        approval_id: u32,
        pending_id: u32,
        gate: ApprovalGate,
    },
}

/// What an accepted command does, computed before anything is changed.
#[derive(Debug, Clone, PartialEq)]
struct Next {
    state: State,
    deadman: Deadman,
    passed_gates: [bool; NUM_PHASES],
    measured_retract_passed: bool,
    approvals_granted: u32,
    event: Option<SupervisorEvent>,
}

/// The roll-out's supervisor.
#[derive(Debug, Clone)]
pub struct Supervisor {
    config: SupervisorConfig,
    state: State,
    deadman: Deadman,
    /// Phase gates approved in this roll-out.
    passed_gates: [bool; NUM_PHASES],
    /// Retract was approved while the jaws held tissue (the measured trigger's own pass).
    measured_retract_passed: bool,
    /// Approvals granted in this roll-out: the next request for approval is this + 1.
    approvals_granted: u32,
    /// The phase estimate and for how many consecutive cycles it has been the same.
    phase_run: Option<(Phase, u32)>,
    refusals_in_a_row: u32,
    /// Consecutive cycles with the tool force over its limit.
    force_over_cycles: u32,
    /// Where the tip was when the jaws closed (measured), until they have stayed open for
    /// [`Supervisor::GRASP_RELEASE`].
    grasp_at_m: Option<[f64; 3]>,
    /// When the jaws last opened (`None` while closed).
    jaws_opened_at: Option<Stamp>,
    /// The tip's distance from `grasp_at_m` this cycle, m (NaN when the tip is not finite).
    withdrawal_m: f64,
    /// Where the age of an input never seen (no frame, no policy output yet) counts from: the
    /// supervisor's creation, then the roll-out's start (the policy only predicts while a
    /// roll-out is live, so an idle wait before the start is not an inference stall).
    inputs_since: Stamp,
}

impl Supervisor {
    /// Jaws open this long let the grasp go (the next closure is a new grasp point).
    pub const GRASP_RELEASE: Duration = Duration::from_millis(300);

    pub fn new(config: SupervisorConfig, now: Stamp) -> Supervisor {
        Supervisor {
            config,
            state: State::Idle,
            deadman: Deadman::new(),
            passed_gates: [false; NUM_PHASES],
            measured_retract_passed: false,
            approvals_granted: 0,
            phase_run: None,
            refusals_in_a_row: 0,
            force_over_cycles: 0,
            grasp_at_m: None,
            jaws_opened_at: None,
            withdrawal_m: 0.0,
            inputs_since: now,
        }
    }

    pub fn config(&self) -> &SupervisorConfig {
        &self.config
    }

    /// The request for approval pending now: its id and what it is for.
    pub fn pending_approval(&self) -> Option<(u32, ApprovalGate)> {
        match self.state {
            State::AwaitingApproval {
                gate, approval_id, ..
            } => Some((approval_id, gate)),
            _ => None,
        }
    }

    /// The id an approval must name now: the pending request's, or the next one's.
    pub fn next_approval_id(&self) -> u32 {
        self.pending_approval()
            .map_or(self.approvals_granted + 1, |(id, _)| id)
    }

    pub fn state(&self) -> State {
        self.state
    }

    /// The deadman as telemetry reports it.
    pub fn deadman_status(&self, now: Stamp) -> DeadmanStatus {
        DeadmanStatus {
            held: self.deadman.position == Some(DeadmanPosition::Pressed),
            fresh: self.deadman.fresh(now, self.config.heartbeat_timeout()),
            last_seq: self.deadman.last_seq.unwrap_or(0),
            age_ms: self
                .deadman
                .last_at
                .map(|at| now.since(at).as_secs_f64() * 1e3),
            enabling_device: false,
        }
    }

    /// How far the tip is from where the jaws took hold (0 while nothing is held), m.
    pub fn withdrawal_m(&self) -> f64 {
        self.withdrawal_m
    }

    /// A press edge has been seen since the last stop (what a virtual operator waits for).
    pub fn deadman_armed(&self) -> bool {
        self.deadman.armed
    }

    /// Applies a command, or refuses it and changes nothing.
    pub fn command(
        &mut self,
        command: &Command,
        now: Stamp,
    ) -> Result<Option<SupervisorEvent>, Refusal> {
        let next = self.decide(command, now)?;
        if matches!(command, Command::Start) {
            self.inputs_since = now;
        }
        self.state = next.state;
        self.deadman = next.deadman;
        self.passed_gates = next.passed_gates;
        self.measured_retract_passed = next.measured_retract_passed;
        self.approvals_granted = next.approvals_granted;
        Ok(next.event)
    }

    fn event(&self, now: Stamp, cause: Cause, to: &State) -> SupervisorEvent {
        SupervisorEvent {
            at: now,
            cause,
            from: self.state.rollout_state(),
            to: to.rollout_state(),
        }
    }

    fn next(&self, state: State, deadman: Deadman, event: Option<SupervisorEvent>) -> Next {
        Next {
            state,
            deadman,
            passed_gates: self.passed_gates,
            measured_retract_passed: self.measured_retract_passed,
            approvals_granted: self.approvals_granted,
            event,
        }
    }

    fn decide(&self, command: &Command, now: Stamp) -> Result<Next, Refusal> {
        let disarmed = Deadman {
            armed: false,
            ..self.deadman
        };
        let invalid = |action, needed| Refusal::InvalidState {
            state: self.state.rollout_state(),
            action,
            needed,
        };
        match command {
            Command::Start => match self.state {
                State::Idle => {
                    let to = State::AwaitingApproval {
                        since: now,
                        gate: ApprovalGate::Start,
                        approval_id: self.approvals_granted + 1,
                    };
                    let event = self.event(now, Cause::Started, &to);
                    Ok(self.next(to, disarmed, Some(event)))
                }
                _ => Err(invalid("start", "an idle roll-out")),
            },
            Command::Approve { by, approval_id } => {
                if *by != Role::Operator {
                    return Err(Refusal::Forbidden {
                        role: *by,
                        action: "approve",
                    });
                }
                if *approval_id >= 1 && *approval_id <= self.approvals_granted {
                    // A retry of an approval already granted: answered, and nothing changes
                    // (it never approves the request that is pending now).
                    return Ok(self.next(self.state, self.deadman, None));
                }
                let State::AwaitingApproval {
                    gate,
                    approval_id: pending_id,
                    ..
                } = self.state
                else {
                    return Err(invalid("approve", "a roll-out awaiting approval"));
                };
                if *approval_id != pending_id {
                    return Err(Refusal::ApprovalMismatch {
                        approval_id: *approval_id,
                        pending_id,
                        gate,
                    });
                }
                // Approval never moves the arm by itself: a fresh press edge must follow.
                let to = State::Held {
                    since: now,
                    cause: HoldCause::AwaitingPressEdge,
                };
                let event = self.event(now, Cause::Approved { by: *by, gate }, &to);
                let mut next = self.next(to, disarmed, Some(event));
                next.approvals_granted = pending_id;
                if let ApprovalGate::Phase(phase) = gate {
                    next.passed_gates[usize::from(phase.id())] = true;
                    // Retract approved while the jaws hold tissue covers the withdrawal of that
                    // hold; approved on an estimate with nothing held, it does not: the measured
                    // withdrawal still asks.
                    if phase == Phase::Retract && self.grasp_at_m.is_some() {
                        next.measured_retract_passed = true;
                    }
                }
                Ok(next)
            }
            Command::Abort { by, reason } => {
                if *by == Role::Viewer {
                    return Err(Refusal::Forbidden {
                        role: *by,
                        action: "abort",
                    });
                }
                if self.state.is_terminal() {
                    return Err(invalid("abort", "a roll-out that has not ended"));
                }
                let to = State::Aborted { at: now, by: *by };
                let cause = Cause::Aborted {
                    by: *by,
                    reason: reason.clone(),
                };
                let event = self.event(now, cause, &to);
                Ok(self.next(to, disarmed, Some(event)))
            }
            Command::Stop { reason } => {
                if self.state.is_terminal() {
                    return Err(invalid("stop", "a roll-out that has not ended"));
                }
                let to = State::Completed { at: now };
                let cause = Cause::Stopped {
                    reason: reason.clone(),
                };
                let event = self.event(now, cause, &to);
                Ok(self.next(to, disarmed, Some(event)))
            }
            Command::Deadman { seq, position } => {
                let deadman = self.deadman.after_heartbeat(*seq, *position, now).ok_or(
                    Refusal::StaleHeartbeat {
                        seq: *seq,
                        last: self.deadman.last_seq.unwrap_or(0),
                    },
                )?;
                // Release and over-press hold at once, not at the next tick.
                let hold = match position {
                    DeadmanPosition::Released => Some(HoldCause::DeadmanReleased),
                    DeadmanPosition::OverPressed => Some(HoldCause::DeadmanOverPressed),
                    DeadmanPosition::Pressed => None,
                };
                match (self.state, hold) {
                    (State::Running { .. }, Some(cause)) => {
                        let to = State::Held { since: now, cause };
                        let event = self.event(now, Cause::Hold { hold: cause }, &to);
                        Ok(self.next(to, deadman, Some(event)))
                    }
                    _ => Ok(self.next(self.state, deadman, None)),
                }
            }
            Command::DeadmanLost => {
                let deadman = Deadman {
                    position: None,
                    last_seq: None,
                    armed: false,
                    ..self.deadman
                };
                match self.state {
                    State::Running { .. } => {
                        let to = State::Held {
                            since: now,
                            cause: HoldCause::HeartbeatLost,
                        };
                        let event = self.event(
                            now,
                            Cause::Hold {
                                hold: HoldCause::HeartbeatLost,
                            },
                            &to,
                        );
                        Ok(self.next(to, deadman, Some(event)))
                    }
                    _ => Ok(self.next(self.state, deadman, None)),
                }
            }
        }
    }

    fn fault(&self, obs: &Observations, now: Stamp) -> Option<Fault> {
        let age_ms =
            |at: Option<Stamp>| now.since(at.unwrap_or(self.inputs_since)).as_secs_f64() * 1e3;
        match obs.robot_mode {
            RobotMode::Disconnected => return Some(Fault::DriverDisconnected),
            RobotMode::ProtectiveStop => return Some(Fault::ProtectiveStop),
            RobotMode::EmergencyStop => return Some(Fault::EmergencyStop),
            RobotMode::Fault => return Some(Fault::ArmFault),
            RobotMode::Idle | RobotMode::Moving | RobotMode::Holding => {}
        }
        if !within(obs.rcm_error_m, self.config.max_rcm_error_m) {
            return Some(Fault::RcmError {
                error_mm: obs.rcm_error_m * 1e3,
                limit_mm: self.config.max_rcm_error_m * 1e3,
            });
        }
        if let Some(force_n) = obs.tool_force_n
            && self.force_over_cycles >= self.config.force_fault_cycles.max(1)
        {
            return Some(Fault::ToolForce {
                force_n,
                limit_n: self.config.max_tool_force_n,
            });
        }
        let camera_age = age_ms(obs.frame_at);
        if camera_age > self.config.camera_stall_ms as f64 {
            return Some(Fault::CameraStall {
                age_ms: camera_age,
                limit_ms: self.config.camera_stall_ms,
            });
        }
        if !obs.policy_ok {
            return Some(Fault::PolicyOutputInvalid);
        }
        let policy_age = age_ms(obs.policy_at);
        if policy_age > self.config.inference_stall_ms as f64 {
            return Some(Fault::InferenceStall {
                age_ms: policy_age,
                limit_ms: self.config.inference_stall_ms,
            });
        }
        if !obs.recording_ok {
            return Some(Fault::RecordingFailed);
        }
        None
    }

    /// One servo cycle: faults first, then the phase gate, then the deadman and the force limit,
    /// then the command check. Returns the gate for this cycle.
    pub fn tick(&mut self, obs: &Observations, now: Stamp) -> Decision {
        self.track_grasp(obs, now);
        let decision = self.tick_inner(obs, now);
        if let Some(event) = &decision.event
            && event.from != event.to
            && event.to != RolloutState::Running
        {
            // Every stop, hold and fault needs a fresh press edge before the next motion.
            self.deadman.armed = false;
        }
        decision
    }

    fn tick_inner(&mut self, obs: &Observations, now: Stamp) -> Decision {
        if self.state.is_terminal() || self.state == State::Idle {
            return self.stay(None);
        }
        if obs.last_command_refused {
            self.refusals_in_a_row += 1;
        }
        let force_over = obs
            .tool_force_n
            .is_some_and(|f| !within(f, self.config.max_tool_force_n));
        self.force_over_cycles = if force_over {
            self.force_over_cycles + 1
        } else {
            0
        };
        if obs.fresh_policy_output {
            self.track_phase(obs.phase);
        }
        let fault = self.fault(obs, now).or_else(|| {
            (self.refusals_in_a_row >= self.config.refusal_streak).then_some(Fault::RefusalStreak {
                refusals: self.refusals_in_a_row,
            })
        });
        if let Some(fault) = fault {
            let to = State::Faulted { at: now, fault };
            return self.go(to, Cause::Fault { fault }, now);
        }
        if let Some((phase, trigger)) = self.gated_phase()
            && matches!(self.state, State::Running { .. } | State::Held { .. })
        {
            let to = State::AwaitingApproval {
                since: now,
                gate: ApprovalGate::Phase(phase),
                approval_id: self.approvals_granted + 1,
            };
            return self.go(to, Cause::PhaseGate { phase, trigger }, now);
        }
        let timeout = self.config.heartbeat_timeout();
        let hold_cause = if !obs.audit_ok {
            Some(HoldCause::AuditUnavailable)
        } else if !self.deadman.fresh(now, timeout) {
            Some(HoldCause::HeartbeatLost)
        } else {
            match self.deadman.position {
                Some(DeadmanPosition::Pressed) if force_over => Some(HoldCause::ForceOverLimit),
                Some(DeadmanPosition::Pressed) => None,
                Some(DeadmanPosition::OverPressed) => Some(HoldCause::DeadmanOverPressed),
                Some(DeadmanPosition::Released) | None => Some(HoldCause::DeadmanReleased),
            }
        };
        match (self.state, hold_cause) {
            (State::Running { .. }, Some(cause)) => {
                let to = State::Held { since: now, cause };
                self.go(to, Cause::Hold { hold: cause }, now)
            }
            (State::Running { .. }, None) => self.check_command(obs, now),
            (State::Held { .. }, None) if self.deadman.armed => {
                debug_assert!(self.deadman.enabling(now, timeout));
                let to = State::Running { since: now };
                let decision = self.go(to, Cause::DeadmanPressEdge, now);
                // The cycle that resumes may move only with a command that passes the check.
                match self.check_command(obs, now) {
                    Decision {
                        gate: Gate::Move, ..
                    } => Decision {
                        gate: Gate::Move,
                        ..decision
                    },
                    refused => Decision {
                        event: decision.event.or(refused.event),
                        ..refused
                    },
                }
            }
            (State::Held { since, cause }, Some(new_cause)) if cause != new_cause => {
                // Still held, for another reason now (e.g. a release after a heartbeat loss).
                self.state = State::Held {
                    since,
                    cause: new_cause,
                };
                self.stay(None)
            }
            (State::Held { .. } | State::AwaitingApproval { .. }, _) => self.stay(None),
            (
                State::Idle
                | State::Completed { .. }
                | State::Aborted { .. }
                | State::Faulted { .. },
                _,
            ) => self.stay(None),
        }
    }

    /// The output-limit check of a cycle that may move: a step over the limit (or not finite)
    /// holds this cycle and counts as a refusal.
    fn check_command(&mut self, obs: &Observations, now: Stamp) -> Decision {
        if obs.policy_step_m <= self.config.max_policy_step_m {
            if !obs.last_command_refused {
                self.refusals_in_a_row = 0;
            }
            return Decision {
                gate: Gate::Move,
                state: self.state.rollout_state(),
                event: None,
            };
        }
        self.refusals_in_a_row += 1;
        if self.refusals_in_a_row >= self.config.refusal_streak {
            let fault = Fault::RefusalStreak {
                refusals: self.refusals_in_a_row,
            };
            let to = State::Faulted { at: now, fault };
            return self.go(to, Cause::Fault { fault }, now);
        }
        let event = self.event(
            now,
            Cause::CommandRefused {
                streak: self.refusals_in_a_row,
            },
            &self.state,
        );
        self.stay(Some(event))
    }

    fn track_phase(&mut self, phase: Option<Phase>) {
        self.phase_run = match (self.phase_run, phase) {
            (_, None) => None,
            (Some((last, n)), Some(p)) if last == p => Some((p, n.saturating_add(1))),
            (_, Some(p)) => Some((p, 1)),
        };
    }

    /// Follows the jaws and the tip every cycle, whatever the state: where the tip was when the
    /// jaws closed, and how far it is from there now. The grasp is let go only once the jaws have
    /// stayed open for [`Supervisor::GRASP_RELEASE`]: a gripper command that flickers (ACT's
    /// head near 0.5) must not restart the measurement every few frames while the tissue is held.
    fn track_grasp(&mut self, obs: &Observations, now: Stamp) {
        if obs.gripper_closed {
            self.jaws_opened_at = None;
        } else {
            let opened = *self.jaws_opened_at.get_or_insert(now);
            if now.since(opened) >= Self::GRASP_RELEASE {
                self.grasp_at_m = None;
                self.withdrawal_m = 0.0;
            }
        }
        let Some(at) = self
            .grasp_at_m
            .or_else(|| obs.gripper_closed.then_some(obs.tip_camera_m))
        else {
            return;
        };
        self.grasp_at_m = Some(at);
        let d = std::array::from_fn::<f64, 3, _>(|i| obs.tip_camera_m[i] - at[i]);
        self.withdrawal_m = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
    }

    /// The phase the rig's measured state shows, where it shows one: Retract once the tip has
    /// withdrawn from where the jaws closed (a tip that is not finite counts as withdrawn).
    fn measured_phase(&self) -> Option<Phase> {
        let limit = self.config.measured_retract_m?;
        (self.grasp_at_m.is_some() && !within(self.withdrawal_m, limit)).then_some(Phase::Retract)
    }

    /// A phase whose entry needs approval and has not been approved yet, and what showed it:
    /// the policy's debounced estimate (early), else the measured state.
    fn gated_phase(&self) -> Option<(Phase, GateTrigger)> {
        let open = |phase: Phase| {
            let index = usize::from(phase.id());
            self.config.approval_phases[index] && !self.passed_gates[index]
        };
        let estimated = self
            .phase_run
            .filter(|&(phase, run)| run >= self.config.phase_debounce.max(1) && open(phase))
            .map(|(phase, _)| (phase, GateTrigger::PolicyEstimate));
        let measured = self.measured_phase().filter(|&phase| {
            let index = usize::from(phase.id());
            self.config.approval_phases[index] && !self.measured_retract_passed
        });
        estimated.or(measured.map(|phase| (phase, GateTrigger::MeasuredState)))
    }

    fn go(&mut self, to: State, cause: Cause, now: Stamp) -> Decision {
        let event = self.event(now, cause, &to);
        self.state = to;
        Decision {
            gate: Gate::Hold,
            state: to.rollout_state(),
            event: Some(event),
        }
    }

    fn stay(&self, event: Option<SupervisorEvent>) -> Decision {
        Decision {
            gate: Gate::Hold,
            state: self.state.rollout_state(),
            event,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const CYCLE: Duration = Duration::from_millis(8);

    /// A supervisor with a clock, cycling with healthy observations unless a test changes them.
    struct Bench {
        sup: Supervisor,
        now: Stamp,
        seq: u64,
        obs: Observations,
    }

    fn healthy() -> Observations {
        Observations {
            frame_at: None,
            policy_at: None,
            policy_ok: true,
            policy_step_m: 0.001,
            phase: Some(Phase::ApproachGrasp),
            fresh_policy_output: true,
            robot_mode: RobotMode::Idle,
            rcm_error_m: 0.0001,
            tool_force_n: Some(0.5),
            gripper_closed: false,
            tip_camera_m: [0.0, 0.0, 0.08],
            last_command_refused: false,
            recording_ok: true,
            audit_ok: true,
        }
    }

    impl Bench {
        fn new() -> Bench {
            Bench::with(SupervisorConfig::default())
        }

        fn with(config: SupervisorConfig) -> Bench {
            Bench {
                sup: Supervisor::new(config, Stamp::ZERO),
                now: Stamp::ZERO,
                seq: 0,
                obs: healthy(),
            }
        }

        fn cmd(&mut self, command: &Command) -> Result<Option<SupervisorEvent>, Refusal> {
            self.sup.command(command, self.now)
        }

        /// An approval of what the supervisor awaits now (or of the next request, when none).
        fn approve(&self, by: Role) -> Command {
            Command::Approve {
                by,
                approval_id: self.sup.next_approval_id(),
            }
        }

        fn deadman(&mut self, position: DeadmanPosition) {
            self.seq += 1;
            self.cmd(&Command::Deadman {
                seq: self.seq,
                position,
            })
            .expect("heartbeat accepted");
        }

        /// One servo cycle with fresh frames and policy outputs and a heartbeat in `position`.
        fn cycle(&mut self, position: Option<DeadmanPosition>) -> Decision {
            self.now = self.now.after(CYCLE);
            if let Some(position) = position {
                self.deadman(position);
            }
            self.obs.frame_at = Some(self.now);
            self.obs.policy_at = Some(self.now);
            self.sup.tick(&self.obs, self.now)
        }

        /// Started, approved and pressed: running.
        fn running() -> Bench {
            let mut b = Bench::new();
            b.enter_running();
            b
        }

        fn enter_running(&mut self) {
            self.cmd(&Command::Start).expect("start");
            self.cycle(Some(DeadmanPosition::Released));
            self.cmd(&self.approve(Role::Operator)).expect("approve");
            self.cycle(Some(DeadmanPosition::Released));
            let d = self.cycle(Some(DeadmanPosition::Pressed));
            assert_eq!(d.gate, Gate::Move, "{d:?}");
            assert_eq!(self.sup.state().rollout_state(), RolloutState::Running);
        }

        fn assert_holds(&mut self, decision: &Decision, state: RolloutState) {
            assert_eq!(decision.gate, Gate::Hold, "{decision:?}");
            assert_eq!(decision.state, state, "{decision:?}");
        }
    }

    #[test]
    fn hold_is_the_default_gate() {
        assert_eq!(Gate::default(), Gate::Hold);
    }

    #[test]
    fn nothing_moves_before_approval_even_with_the_deadman_pressed() {
        let mut b = Bench::new();
        b.cmd(&Command::Start).unwrap();
        b.cycle(Some(DeadmanPosition::Released));
        for _ in 0..20 {
            let d = b.cycle(Some(DeadmanPosition::Pressed));
            b.assert_holds(&d, RolloutState::AwaitingApproval);
        }
    }

    #[test]
    fn inputs_never_seen_age_from_the_start_not_from_an_idle_wait() {
        let mut b = Bench::new();
        let mut never_seen = b.obs;
        never_seen.policy_at = None;
        never_seen.frame_at = None;
        // Idle for a minute (the policy does not predict while idle), then started.
        b.now = b.now.after(Duration::from_secs(60));
        b.cmd(&Command::Start).unwrap();
        b.now = b.now.after(CYCLE);
        let d = b.sup.tick(&never_seen, b.now);
        b.assert_holds(&d, RolloutState::AwaitingApproval);
        // No output for longer than the bound after the start: that is a stall.
        b.now = b.now.after(Duration::from_millis(600));
        let d = b.sup.tick(&never_seen, b.now);
        assert_eq!(d.state, RolloutState::Faulted, "{d:?}");
    }

    #[test]
    fn an_approval_approves_only_the_request_it_names() {
        let mut b = Bench::new();
        b.cmd(&Command::Start).unwrap();
        assert_eq!(
            b.sup.pending_approval(),
            Some((1, ApprovalGate::Start)),
            "the start is request 1"
        );
        let before = b.sup.clone();
        for wrong in [0, 2, 7] {
            assert!(
                matches!(
                    b.cmd(&Command::Approve {
                        by: Role::Operator,
                        approval_id: wrong,
                    }),
                    Err(Refusal::ApprovalMismatch {
                        pending_id: 1,
                        gate: ApprovalGate::Start,
                        ..
                    })
                ),
                "approval {wrong}"
            );
        }
        assert_eq!(b.sup.state(), before.state(), "a mismatch changes nothing");
        let approved = b.cmd(&b.approve(Role::Operator)).unwrap();
        assert!(approved.is_some());
        // A retry of the same approval is answered and changes nothing.
        let held = b.sup.state();
        assert_eq!(
            b.cmd(&Command::Approve {
                by: Role::Operator,
                approval_id: 1
            }),
            Ok(None)
        );
        assert_eq!(b.sup.state(), held);
        assert_eq!(b.sup.next_approval_id(), 2, "the next gate is request 2");
    }

    #[test]
    fn a_late_start_approval_does_not_approve_a_phase_gate() {
        let mut b = Bench::running();
        // Retract gates by default: the policy settles into it.
        let mut waiting = None;
        for _ in 0..20 {
            b.obs.phase = Some(Phase::Retract);
            b.obs.fresh_policy_output = true;
            let d = b.cycle(Some(DeadmanPosition::Pressed));
            if d.state == RolloutState::AwaitingApproval {
                waiting = b.sup.pending_approval();
                break;
            }
        }
        assert_eq!(waiting, Some((2, ApprovalGate::Phase(Phase::Retract))));
        // The start's approval, retried late (a slow network, a double click), arrives now.
        assert_eq!(
            b.cmd(&Command::Approve {
                by: Role::Operator,
                approval_id: 1
            }),
            Ok(None)
        );
        assert_eq!(
            b.sup.state().rollout_state(),
            RolloutState::AwaitingApproval
        );
        let approved = b.cmd(&b.approve(Role::Operator)).unwrap().unwrap();
        assert_eq!(approved.to, RolloutState::Held);
    }

    #[test]
    fn approval_needs_a_fresh_press_edge_before_motion() {
        let mut b = Bench::new();
        b.cmd(&Command::Start).unwrap();
        b.cycle(Some(DeadmanPosition::Released));
        b.cycle(Some(DeadmanPosition::Pressed));
        // Pressed through the approval: no edge after it, so no motion.
        b.cmd(&b.approve(Role::Operator)).unwrap();
        for _ in 0..5 {
            let d = b.cycle(Some(DeadmanPosition::Pressed));
            b.assert_holds(&d, RolloutState::Held);
        }
        b.cycle(Some(DeadmanPosition::Released));
        let d = b.cycle(Some(DeadmanPosition::Pressed));
        assert_eq!(d.gate, Gate::Move);
        assert_eq!(
            d.event.map(|e| e.cause),
            Some(Cause::DeadmanPressEdge),
            "resuming is an event"
        );
    }

    #[test]
    fn only_the_operator_approves_and_a_viewer_cannot_abort() {
        let mut b = Bench::new();
        b.cmd(&Command::Start).unwrap();
        for role in [Role::Supervisor, Role::Viewer] {
            assert!(matches!(
                b.cmd(&b.approve(role)),
                Err(Refusal::Forbidden { .. })
            ));
        }
        assert_eq!(
            b.sup.state().rollout_state(),
            RolloutState::AwaitingApproval
        );
        assert!(matches!(
            b.cmd(&Command::Abort {
                by: Role::Viewer,
                reason: "x".into()
            }),
            Err(Refusal::Forbidden { .. })
        ));
        assert_eq!(
            b.sup.state().rollout_state(),
            RolloutState::AwaitingApproval
        );
        // The supervisor role may abort.
        b.cmd(&Command::Abort {
            by: Role::Supervisor,
            reason: "watching remotely".into(),
        })
        .unwrap();
        assert_eq!(b.sup.state().rollout_state(), RolloutState::Aborted);
    }

    #[test]
    fn a_refused_command_changes_nothing() {
        let mut b = Bench::running();
        let before = b.sup.clone();
        assert!(b.cmd(&b.approve(Role::Operator)).is_err());
        assert!(b.cmd(&Command::Start).is_err());
        assert!(matches!(
            b.cmd(&Command::Deadman {
                seq: b.seq,
                position: DeadmanPosition::Released
            }),
            Err(Refusal::StaleHeartbeat { .. })
        ));
        assert_eq!(b.sup.state(), before.state());
        assert_eq!(b.sup.deadman, before.deadman);
        let d = b.cycle(Some(DeadmanPosition::Pressed));
        assert_eq!(d.gate, Gate::Move, "a repeated heartbeat did not release");
    }

    #[test]
    fn deadman_release_holds_at_once_and_resuming_needs_a_new_press() {
        let mut b = Bench::running();
        b.seq += 1;
        let event = b
            .cmd(&Command::Deadman {
                seq: b.seq,
                position: DeadmanPosition::Released,
            })
            .unwrap()
            .expect("release is an event");
        assert_eq!(event.to, RolloutState::Held);
        let d = b.cycle(None);
        b.assert_holds(&d, RolloutState::Held);
        let d = b.cycle(Some(DeadmanPosition::Pressed));
        assert_eq!(d.gate, Gate::Move, "release → press resumes");
    }

    #[test]
    fn over_press_holds_and_needs_release_then_press() {
        let mut b = Bench::running();
        let d = b.cycle(Some(DeadmanPosition::OverPressed));
        b.assert_holds(&d, RolloutState::Held);
        // Coming back from over-press to the middle position is not a press edge.
        let d = b.cycle(Some(DeadmanPosition::Pressed));
        b.assert_holds(&d, RolloutState::Held);
        b.cycle(Some(DeadmanPosition::Released));
        let d = b.cycle(Some(DeadmanPosition::Pressed));
        assert_eq!(d.gate, Gate::Move);
    }

    #[test]
    fn heartbeat_loss_holds_and_resumed_heartbeats_alone_do_not_move() {
        let mut b = Bench::running();
        // Heartbeats stop; the cycles go on.
        let mut held_after = None;
        for i in 0..40 {
            let d = b.cycle(None);
            if d.gate == Gate::Hold {
                held_after = Some(i);
                break;
            }
        }
        let held_after = held_after.expect("held");
        assert!(
            CYCLE * (held_after + 1) <= Duration::from_millis(150) + CYCLE,
            "held within one cycle of the timeout"
        );
        assert_eq!(b.sup.state().rollout_state(), RolloutState::Held);
        let d = b.cycle(Some(DeadmanPosition::Pressed));
        b.assert_holds(&d, RolloutState::Held);
        b.cycle(Some(DeadmanPosition::Released));
        assert_eq!(b.cycle(Some(DeadmanPosition::Pressed)).gate, Gate::Move);
    }

    #[test]
    fn a_lost_control_connection_holds_and_sequence_numbers_restart() {
        let mut b = Bench::running();
        let event = b.cmd(&Command::DeadmanLost).unwrap().expect("event");
        assert_eq!(event.to, RolloutState::Held);
        // A new connection starts at seq 1 and must release then press.
        b.seq = 0;
        b.cycle(Some(DeadmanPosition::Pressed));
        assert_eq!(b.sup.state().rollout_state(), RolloutState::Held);
        b.cycle(Some(DeadmanPosition::Released));
        assert_eq!(b.cycle(Some(DeadmanPosition::Pressed)).gate, Gate::Move);
    }

    #[test]
    fn abort_stops_at_once_and_never_resumes() {
        let mut b = Bench::running();
        let event = b
            .cmd(&Command::Abort {
                by: Role::Operator,
                reason: "surgeon asked".into(),
            })
            .unwrap()
            .expect("event");
        assert_eq!(
            (event.from, event.to),
            (RolloutState::Running, RolloutState::Aborted)
        );
        for position in [DeadmanPosition::Released, DeadmanPosition::Pressed] {
            let d = b.cycle(Some(position));
            b.assert_holds(&d, RolloutState::Aborted);
        }
        assert!(b.cmd(&b.approve(Role::Operator)).is_err());
        assert!(b.cmd(&Command::Start).is_err());
    }

    #[test]
    fn the_retract_gate_holds_at_the_boundary_until_approved() {
        let mut b = Bench::running();
        b.obs.phase = Some(Phase::Retract);
        let mut gated = false;
        for _ in 0..3 {
            let d = b.cycle(Some(DeadmanPosition::Pressed));
            if d.state == RolloutState::AwaitingApproval {
                gated = true;
                assert_eq!(d.gate, Gate::Hold);
                assert_eq!(
                    d.event.map(|e| e.cause),
                    Some(Cause::PhaseGate {
                        phase: Phase::Retract,
                        trigger: GateTrigger::PolicyEstimate,
                    })
                );
            } else {
                assert_eq!(d.gate, Gate::Move, "debounce: not yet");
            }
        }
        assert!(gated, "the third consecutive Retract estimate gates");
        for _ in 0..10 {
            let d = b.cycle(Some(DeadmanPosition::Pressed));
            b.assert_holds(&d, RolloutState::AwaitingApproval);
        }
        b.cmd(&b.approve(Role::Operator)).unwrap();
        b.cycle(Some(DeadmanPosition::Released));
        assert_eq!(b.cycle(Some(DeadmanPosition::Pressed)).gate, Gate::Move);
        // Once approved, the same phase does not gate again in this roll-out.
        for _ in 0..10 {
            assert_eq!(b.cycle(Some(DeadmanPosition::Pressed)).gate, Gate::Move);
        }
    }

    /// Closes the jaws at the bench's tip and moves the tip `withdraw_m` along +y, one cycle.
    fn grasp_and_withdraw(b: &mut Bench, withdraw_m: f64) -> Decision {
        b.obs.gripper_closed = true;
        b.obs.tip_camera_m[1] += withdraw_m;
        b.cycle(Some(DeadmanPosition::Pressed))
    }

    #[test]
    fn the_retract_gate_fires_from_the_measured_state_whatever_the_policy_estimates() {
        // ACT's labeller may never say Retract: the policy says ApproachGrasp throughout.
        let mut b = Bench::running();
        b.obs.phase = Some(Phase::ApproachGrasp);
        // The jaws close: Hold by measurement, not gated; the tip moves up to the limit.
        let limit = SupervisorConfig::DEFAULT_MEASURED_RETRACT_M;
        assert_eq!(grasp_and_withdraw(&mut b, 0.0).gate, Gate::Move);
        assert_eq!(grasp_and_withdraw(&mut b, 0.75 * limit).gate, Gate::Move);
        assert_eq!(
            grasp_and_withdraw(&mut b, 0.25 * limit).gate,
            Gate::Move,
            "at the limit"
        );
        let d = grasp_and_withdraw(&mut b, 0.05 * limit);
        b.assert_holds(&d, RolloutState::AwaitingApproval);
        assert_eq!(
            d.event.map(|e| e.cause),
            Some(Cause::PhaseGate {
                phase: Phase::Retract,
                trigger: GateTrigger::MeasuredState,
            })
        );
        assert_eq!(
            b.sup.pending_approval(),
            Some((2, ApprovalGate::Phase(Phase::Retract)))
        );
        b.cmd(&b.approve(Role::Operator)).unwrap();
        b.cycle(Some(DeadmanPosition::Released));
        for _ in 0..10 {
            assert_eq!(grasp_and_withdraw(&mut b, 0.5 * limit).gate, Gate::Move);
        }
    }

    #[test]
    fn an_open_grasper_moving_far_is_not_retract_and_reclosing_measures_from_the_new_grasp() {
        let mut b = Bench::running();
        // Open jaws travel anywhere: approach, not retraction.
        for _ in 0..10 {
            b.obs.tip_camera_m[0] += 0.002;
            assert_eq!(b.cycle(Some(DeadmanPosition::Pressed)).gate, Gate::Move);
        }
        // Closed, moved 3/4 of the limit, opened for good (a missed grasp), closed again: measured from
        // the new grasp.
        let limit = SupervisorConfig::DEFAULT_MEASURED_RETRACT_M;
        assert_eq!(grasp_and_withdraw(&mut b, 0.75 * limit).gate, Gate::Move);
        b.obs.gripper_closed = false;
        let open_cycles = Supervisor::GRASP_RELEASE.as_millis() / CYCLE.as_millis() + 1;
        for _ in 0..open_cycles {
            assert_eq!(b.cycle(Some(DeadmanPosition::Pressed)).gate, Gate::Move);
        }
        assert_eq!(grasp_and_withdraw(&mut b, 0.0).gate, Gate::Move);
        assert_eq!(grasp_and_withdraw(&mut b, 0.75 * limit).gate, Gate::Move);
        let d = grasp_and_withdraw(&mut b, 0.5 * limit);
        assert_eq!(
            d.state,
            RolloutState::AwaitingApproval,
            "1.25 limits from the new grasp"
        );
    }

    #[test]
    fn jaws_that_flicker_open_keep_the_grasp_point_so_the_withdrawal_still_gates() {
        let mut b = Bench::running();
        assert_eq!(grasp_and_withdraw(&mut b, 0.0).gate, Gate::Move);
        // The command flickers open for a cycle in every three while the tip withdraws 0.5 mm a
        // cycle: 2 mm from the first closure is still Retract.
        let mut gated = false;
        for i in 0..12 {
            b.obs.gripper_closed = i % 3 != 2;
            b.obs.tip_camera_m[1] += 0.0005;
            if b.cycle(Some(DeadmanPosition::Pressed)).state == RolloutState::AwaitingApproval {
                gated = true;
                break;
            }
        }
        assert!(
            gated,
            "a flickering grasp withdrawn 6 mm never asked for Retract"
        );
    }

    #[test]
    fn a_retract_approved_on_an_estimate_with_nothing_held_does_not_cover_a_later_withdrawal() {
        let mut b = Bench::running();
        // A false Retract estimate before any grasp: gated and approved.
        b.obs.phase = Some(Phase::Retract);
        for _ in 0..3 {
            b.cycle(Some(DeadmanPosition::Pressed));
        }
        assert_eq!(
            b.sup.state().rollout_state(),
            RolloutState::AwaitingApproval
        );
        b.cmd(&b.approve(Role::Operator)).unwrap();
        b.cycle(Some(DeadmanPosition::Released));
        b.obs.phase = Some(Phase::Hold);
        assert_eq!(grasp_and_withdraw(&mut b, 0.0).gate, Gate::Move);
        // The real withdrawal later asks again.
        let limit = SupervisorConfig::DEFAULT_MEASURED_RETRACT_M;
        let d = grasp_and_withdraw(&mut b, 1.5 * limit);
        b.assert_holds(&d, RolloutState::AwaitingApproval);
        assert_eq!(
            b.sup.pending_approval(),
            Some((3, ApprovalGate::Phase(Phase::Retract)))
        );
    }

    #[test]
    fn a_tip_that_is_not_finite_with_closed_jaws_asks_for_the_retract_approval() {
        let mut b = Bench::running();
        assert_eq!(grasp_and_withdraw(&mut b, 0.0).gate, Gate::Move);
        b.obs.tip_camera_m = [f64::NAN; 3];
        let d = b.cycle(Some(DeadmanPosition::Pressed));
        b.assert_holds(&d, RolloutState::AwaitingApproval);
    }

    #[test]
    fn without_the_measured_trigger_only_the_estimate_gates() {
        // Evaluations recorded before the measured gate replay with the estimate alone.
        let mut b = Bench::with(SupervisorConfig {
            measured_retract_m: None,
            ..SupervisorConfig::default()
        });
        b.enter_running();
        for _ in 0..10 {
            assert_eq!(grasp_and_withdraw(&mut b, 0.001).gate, Gate::Move);
        }
    }

    #[test]
    fn a_flickering_phase_estimate_does_not_gate() {
        let mut b = Bench::running();
        for i in 0..20 {
            b.obs.phase = Some(if i % 2 == 0 {
                Phase::Retract
            } else {
                Phase::Hold
            });
            assert_eq!(b.cycle(Some(DeadmanPosition::Pressed)).gate, Gate::Move);
        }
    }

    #[test]
    fn the_phase_debounce_counts_policy_steps_not_servo_cycles() {
        let mut b = Bench::running();
        b.obs.phase = Some(Phase::Retract);
        assert_eq!(b.cycle(Some(DeadmanPosition::Pressed)).gate, Gate::Move);
        b.obs.fresh_policy_output = false;
        for _ in 0..10 {
            assert_eq!(b.cycle(Some(DeadmanPosition::Pressed)).gate, Gate::Move);
        }
        b.obs.fresh_policy_output = true;
        assert_eq!(b.cycle(Some(DeadmanPosition::Pressed)).gate, Gate::Move);
        let d = b.cycle(Some(DeadmanPosition::Pressed));
        assert_eq!(d.state, RolloutState::AwaitingApproval);
    }

    #[test]
    fn ungated_phases_pass_without_approval() {
        let config = SupervisorConfig {
            approval_phases: [false; NUM_PHASES],
            ..SupervisorConfig::default()
        };
        let mut b = Bench::with(config);
        b.enter_running();
        b.obs.phase = Some(Phase::Retract);
        for _ in 0..10 {
            assert_eq!(b.cycle(Some(DeadmanPosition::Pressed)).gate, Gate::Move);
        }
    }

    #[test]
    fn force_over_the_tissue_limit_holds_at_once_and_faults_when_it_stays() {
        let mut b = Bench::running();
        b.obs.tool_force_n = Some(2.9);
        assert_eq!(b.cycle(Some(DeadmanPosition::Pressed)).gate, Gate::Move);
        // A spike: held that very cycle; it drops, and a new press edge moves again.
        b.obs.tool_force_n = Some(3.5);
        let d = b.cycle(Some(DeadmanPosition::Pressed));
        b.assert_holds(&d, RolloutState::Held);
        b.obs.tool_force_n = Some(1.0);
        b.cycle(Some(DeadmanPosition::Released));
        assert_eq!(b.cycle(Some(DeadmanPosition::Pressed)).gate, Gate::Move);
        // Over the limit (or not finite) for force_fault_cycles cycles in a row: a fault.
        for bad in [3.5, f64::NAN] {
            let mut b = Bench::running();
            b.obs.tool_force_n = Some(bad);
            let cycles = SupervisorConfig::default().force_fault_cycles;
            for _ in 1..cycles {
                let d = b.cycle(Some(DeadmanPosition::Pressed));
                b.assert_holds(&d, RolloutState::Held);
            }
            let d = b.cycle(Some(DeadmanPosition::Pressed));
            b.assert_holds(&d, RolloutState::Faulted);
            assert_eq!(d.event.expect("an event").cause.code(), "tool_force");
        }
    }

    #[test]
    fn a_policy_step_over_the_limit_holds_that_cycle_and_a_streak_faults() {
        let mut b = Bench::running();
        b.obs.policy_step_m = 0.01;
        let d = b.cycle(Some(DeadmanPosition::Pressed));
        assert_eq!(d.gate, Gate::Hold);
        assert_eq!(d.state, RolloutState::Running, "one refusal is not a fault");
        b.obs.policy_step_m = 0.001;
        assert_eq!(b.cycle(Some(DeadmanPosition::Pressed)).gate, Gate::Move);
        b.obs.policy_step_m = f64::NAN;
        for _ in 0..4 {
            assert_eq!(b.cycle(Some(DeadmanPosition::Pressed)).gate, Gate::Hold);
        }
        let d = b.cycle(Some(DeadmanPosition::Pressed));
        b.assert_holds(&d, RolloutState::Faulted);
    }

    fn assert_fault(mut b: Bench, setup: impl FnOnce(&mut Observations), code: &str) {
        setup(&mut b.obs);
        b.now = b.now.after(CYCLE);
        b.deadman(DeadmanPosition::Pressed);
        let d = b.sup.tick(&b.obs, b.now);
        b.assert_holds(&d, RolloutState::Faulted);
        let event = d.event.expect("the fault is an event");
        assert_eq!(event.cause.code(), code);
        // Never auto-resumes, whatever happens next.
        b.obs = healthy();
        b.cycle(Some(DeadmanPosition::Released));
        let d = b.cycle(Some(DeadmanPosition::Pressed));
        b.assert_holds(&d, RolloutState::Faulted);
        assert!(b.cmd(&b.approve(Role::Operator)).is_err());
    }

    #[test]
    fn camera_stall_faults() {
        let mut b = Bench::running();
        let stale = b.now;
        b.now = b.now.after(Duration::from_millis(300));
        b.deadman(DeadmanPosition::Pressed);
        b.obs.frame_at = Some(stale);
        b.obs.policy_at = Some(b.now);
        let d = b.sup.tick(&b.obs, b.now);
        b.assert_holds(&d, RolloutState::Faulted);
        assert_eq!(d.event.unwrap().cause.code(), "camera_stall");
    }

    #[test]
    fn inference_stall_faults() {
        let mut b = Bench::running();
        let stale = b.now;
        b.now = b.now.after(Duration::from_millis(600));
        b.deadman(DeadmanPosition::Pressed);
        b.obs.frame_at = Some(b.now);
        b.obs.policy_at = Some(stale);
        let d = b.sup.tick(&b.obs, b.now);
        b.assert_holds(&d, RolloutState::Faulted);
        assert_eq!(d.event.unwrap().cause.code(), "inference_stall");
    }

    #[test]
    fn a_non_finite_policy_output_faults() {
        assert_fault(
            Bench::running(),
            |o| o.policy_ok = false,
            "policy_output_invalid",
        );
    }

    #[test]
    fn rcm_error_over_its_limit_faults() {
        assert_fault(Bench::running(), |o| o.rcm_error_m = 0.004, "rcm_error");
        assert_fault(Bench::running(), |o| o.rcm_error_m = f64::NAN, "rcm_error");
    }

    #[test]
    fn driver_disconnect_faults() {
        assert_fault(
            Bench::running(),
            |o| o.robot_mode = RobotMode::Disconnected,
            "driver_disconnected",
        );
    }

    #[test]
    fn protective_and_emergency_stops_and_latched_arm_faults_fault() {
        assert_fault(
            Bench::running(),
            |o| o.robot_mode = RobotMode::Fault,
            "arm_fault",
        );
        assert_fault(
            Bench::running(),
            |o| o.robot_mode = RobotMode::ProtectiveStop,
            "protective_stop",
        );
        assert_fault(
            Bench::running(),
            |o| o.robot_mode = RobotMode::EmergencyStop,
            "emergency_stop",
        );
    }

    #[test]
    fn a_recording_failure_faults() {
        assert_fault(
            Bench::running(),
            |o| o.recording_ok = false,
            "recording_failed",
        );
    }

    #[test]
    fn a_streak_of_rig_refusals_faults_and_an_accepted_command_resets_it() {
        let mut b = Bench::running();
        for _ in 0..4 {
            b.obs.last_command_refused = true;
            b.cycle(Some(DeadmanPosition::Pressed));
        }
        b.obs.last_command_refused = false;
        assert_eq!(b.cycle(Some(DeadmanPosition::Pressed)).gate, Gate::Move);
        for _ in 0..4 {
            b.obs.last_command_refused = true;
            assert_ne!(
                b.cycle(Some(DeadmanPosition::Pressed)).state,
                RolloutState::Faulted,
                "the streak restarted"
            );
        }
        b.obs.last_command_refused = true;
        let d = b.cycle(Some(DeadmanPosition::Pressed));
        b.assert_holds(&d, RolloutState::Faulted);
        assert_eq!(d.event.unwrap().cause.code(), "refusal_streak");
    }

    #[test]
    fn faults_are_caught_while_awaiting_approval_too() {
        let mut b = Bench::new();
        b.cmd(&Command::Start).unwrap();
        b.obs.robot_mode = RobotMode::ProtectiveStop;
        let d = b.cycle(Some(DeadmanPosition::Released));
        b.assert_holds(&d, RolloutState::Faulted);
    }

    #[test]
    fn stop_completes_and_holds() {
        let mut b = Bench::running();
        let event = b
            .cmd(&Command::Stop {
                reason: "done".into(),
            })
            .unwrap()
            .unwrap();
        assert_eq!(event.to, RolloutState::Completed);
        let d = b.cycle(Some(DeadmanPosition::Pressed));
        b.assert_holds(&d, RolloutState::Completed);
    }

    /// Random operators, heartbeats, clocks and observations, 1000 roll-outs: whenever the gate
    /// says Move, every condition of the module doc holds, checked here independently of the
    /// supervisor's own bookkeeping; and the gate is Move often enough that the check means
    /// something. The model covers every rule: approval, the deadman's position, freshness and
    /// press edge, each fault (once seen while live, nothing moves again: the policy output's age,
    /// the camera's, a failed output, the robot's mode, the RCM error, the recorder, a force over
    /// the limit for 3 cycles, a streak of 5 refused commands), the force and output limits of
    /// the cycle, and the Retract gate (3 fresh Retract estimates in a row need its approval).
    /// Refusals, stale outputs and force come in bursts, so each rule is exercised.
    #[test]
    fn a_move_only_ever_happens_when_every_condition_holds() {
        let mut rng = surgmoe_shared::rng::Rng::new(2026);
        let config = SupervisorConfig::default();
        let timeout = Duration::from_millis(config.heartbeat_timeout_ms);
        let mut moves = 0;
        for episode in 0..1000 {
            let mut sup = Supervisor::new(config, Stamp::ZERO);
            let mut now = Stamp::ZERO;
            let mut seq = 0u64;
            // The test's own model of the deadman: last accepted position and time, and whether
            // a release → press edge came after the last stop.
            let mut position: Option<DeadmanPosition> = None;
            let mut last_beat: Option<Stamp> = None;
            let mut edge_since_stop = false;
            let mut approved_start = false;
            // The model of the faults, the refusal streak, the force count and the Retract gate.
            let mut fault_seen = false;
            let mut refused_in_a_row = 0u32;
            let mut force_over_in_a_row = 0u32;
            let mut retract_run = 0u32;
            let mut retract_approved = false;
            // The model of the measured Retract trigger: the jaws, the tip, where they closed.
            let mut closed = false;
            let mut tip = [0.0f64, 0.0, 0.08];
            let mut grasp_at: Option<[f64; 3]> = None;
            let mut opened_at: Option<Stamp> = None;
            let mut retract_approved_holding = false;
            let retract_heavy = rng.below(5) == 0;
            let (mut refuse_burst, mut force_burst, mut stale_burst) = (0u32, 0u32, 0u32);
            let mut camera_burst = 0u32;
            let mut audit_burst = 0u32;
            for _ in 0..1000 {
                now = now.after(Duration::from_millis(1 + rng.below(60) as u64));
                let roll = rng.uniform();
                let command = if roll < 0.02 {
                    Some(Command::Start)
                } else if roll < 0.06 {
                    let by = [Role::Operator, Role::Supervisor, Role::Viewer][rng.below(3)];
                    // Mostly the pending id; sometimes a retry of an earlier one or a later one.
                    let approval_id = match rng.below(6) {
                        0 => sup.next_approval_id().saturating_sub(1),
                        1 => sup.next_approval_id() + 1,
                        _ => sup.next_approval_id(),
                    };
                    Some(Command::Approve { by, approval_id })
                } else if roll < 0.062 {
                    Some(Command::Abort {
                        by: [Role::Operator, Role::Supervisor, Role::Viewer][rng.below(3)],
                        reason: "random".into(),
                    })
                } else if roll < 0.07 {
                    Some(Command::DeadmanLost)
                } else if roll < 0.6 {
                    // Mostly pressed, sometimes released or over-pressed, sometimes stale seq.
                    let p = match rng.below(10) {
                        0 | 1 => DeadmanPosition::Released,
                        2 => DeadmanPosition::OverPressed,
                        _ => DeadmanPosition::Pressed,
                    };
                    if rng.below(20) != 0 {
                        seq += 1;
                    }
                    Some(Command::Deadman { seq, position: p })
                } else {
                    None
                };
                let before = sup.state();
                if let Some(command) = &command
                    && let Ok(event) = sup.command(command, now)
                {
                    match command {
                        Command::Deadman { position: p, .. } => {
                            if *p == DeadmanPosition::Pressed
                                && position == Some(DeadmanPosition::Released)
                            {
                                edge_since_stop = true;
                            }
                            if *p != DeadmanPosition::Pressed {
                                edge_since_stop = false;
                            }
                            position = Some(*p);
                            last_beat = Some(now);
                        }
                        Command::DeadmanLost => {
                            position = None;
                            edge_since_stop = false;
                        }
                        // A retried approval (no event) changes nothing.
                        Command::Approve { .. } if event.is_none() => {}
                        Command::Approve { .. } => {
                            edge_since_stop = false;
                            match before {
                                State::AwaitingApproval {
                                    gate: ApprovalGate::Start,
                                    ..
                                } => approved_start = true,
                                State::AwaitingApproval {
                                    gate: ApprovalGate::Phase(Phase::Retract),
                                    ..
                                } => {
                                    retract_approved = true;
                                    retract_approved_holding |= grasp_at.is_some();
                                }
                                _ => {}
                            }
                        }
                        Command::Start | Command::Abort { .. } | Command::Stop { .. } => {
                            edge_since_stop = false;
                        }
                    }
                    let _ = event;
                }
                let bad = rng.below(400) == 0;
                // Bursts: a run of refused commands, of force over the limit, of old outputs.
                if refuse_burst == 0 && rng.below(150) == 0 {
                    refuse_burst = 2 + rng.below(6) as u32;
                }
                if force_burst == 0 && rng.below(150) == 0 {
                    force_burst = 1 + rng.below(4) as u32;
                }
                if stale_burst == 0 && rng.below(300) == 0 {
                    stale_burst = 1 + rng.below(3) as u32;
                }
                if camera_burst == 0 && rng.below(200) == 0 {
                    camera_burst = 1 + rng.below(3) as u32;
                }
                let camera_age_ms = if camera_burst > 0 {
                    150 + rng.below(300) as u64
                } else {
                    0
                };
                camera_burst = camera_burst.saturating_sub(1);
                // Now and then one fault alone, so that each one-cycle fault rule is exercised
                // by itself (a tick where several are bad does not tell them apart).
                let single = if rng.below(120) == 0 {
                    1 + rng.below(5)
                } else {
                    0
                };
                if audit_burst == 0 && rng.below(250) == 0 {
                    audit_burst = 1 + rng.below(4) as u32;
                }
                let audit_ok = audit_burst == 0;
                audit_burst = audit_burst.saturating_sub(1);
                let refused = refuse_burst > 0 || rng.below(25) == 0;
                let force_over = force_burst > 0 || (bad && rng.below(5) == 0);
                let policy_age_ms = if stale_burst > 0 {
                    400 + rng.below(400) as u64
                } else {
                    rng.below(40) as u64
                };
                refuse_burst = refuse_burst.saturating_sub(1);
                force_burst = force_burst.saturating_sub(1);
                stale_burst = stale_burst.saturating_sub(1);
                // The jaws toggle now and then; the tip walks up to 0.3 of the measured trigger's
                // bound a cycle, now and then a jump of twice the bound.
                if rng.below(40) == 0 {
                    closed = !closed;
                }
                let bound = config.measured_retract_m.unwrap();
                let walk = if rng.below(50) == 0 {
                    4.0 * bound
                } else {
                    0.6 * bound
                };
                for axis in &mut tip {
                    *axis += walk * (rng.uniform() - 0.5);
                }
                // The model's grasp: set on closure, kept until the jaws stay open 300 ms.
                if closed {
                    opened_at = None;
                } else if now.since(*opened_at.get_or_insert(now)) >= Duration::from_millis(300) {
                    grasp_at = None;
                }
                if grasp_at.is_none() && closed {
                    grasp_at = Some(tip);
                }
                let withdrawn = grasp_at.is_some_and(|at| {
                    let d: f64 = (0..3).map(|i| (tip[i] - at[i]).powi(2)).sum();
                    d.sqrt() > config.measured_retract_m.unwrap()
                });
                let obs = Observations {
                    frame_at: Some(if bad && rng.below(2) == 0 {
                        Stamp(now.0.saturating_sub(400_000_000))
                    } else {
                        Stamp(now.0.saturating_sub(camera_age_ms * 1_000_000))
                    }),
                    policy_at: Some(Stamp(now.0.saturating_sub(policy_age_ms * 1_000_000))),
                    policy_ok: !(single == 1 || bad && rng.below(3) == 0),
                    policy_step_m: if rng.below(30) == 0 { 0.01 } else { 0.001 },
                    // Some episodes' estimates say Retract most of the time (a policy that
                    // believes it early): approvals on the estimate, held or not, happen often.
                    phase: Some(if retract_heavy && rng.below(5) != 0 {
                        Phase::Retract
                    } else {
                        Phase::ALL[rng.below(5)]
                    }),
                    fresh_policy_output: rng.below(2) == 0,
                    robot_mode: match single {
                        2 => RobotMode::ProtectiveStop,
                        3 => RobotMode::EmergencyStop,
                        4 => RobotMode::Fault,
                        _ if bad && rng.below(4) == 0 => RobotMode::ProtectiveStop,
                        _ => RobotMode::Moving,
                    },
                    rcm_error_m: if bad && rng.below(4) == 0 {
                        0.01
                    } else {
                        0.0001
                    },
                    tool_force_n: Some(if force_over { 5.0 } else { 1.0 }),
                    gripper_closed: closed,
                    tip_camera_m: tip,
                    last_command_refused: refused,
                    recording_ok: !(single == 5 || bad && rng.below(5) == 0),
                    audit_ok,
                };
                let state_before_tick = sup.state();
                let live = !(state_before_tick.is_terminal() || state_before_tick == State::Idle);
                if live {
                    // The model's own reading of the observations: a fault once seen while live
                    // ends the roll-out, so nothing may move after it.
                    refused_in_a_row = if obs.last_command_refused {
                        refused_in_a_row + 1
                    } else {
                        refused_in_a_row
                    };
                    force_over_in_a_row = if force_over {
                        force_over_in_a_row + 1
                    } else {
                        0
                    };
                    let age = |at: Option<Stamp>| now.since(at.unwrap()).as_secs_f64() * 1e3;
                    fault_seen |= !obs.policy_ok
                        || !obs.recording_ok
                        || obs.robot_mode != RobotMode::Moving
                        || obs.rcm_error_m > config.max_rcm_error_m
                        || age(obs.frame_at) > config.camera_stall_ms as f64
                        || age(obs.policy_at) > config.inference_stall_ms as f64
                        || force_over_in_a_row >= config.force_fault_cycles
                        || refused_in_a_row >= config.refusal_streak;
                    if obs.fresh_policy_output {
                        retract_run = if obs.phase == Some(Phase::Retract) {
                            retract_run + 1
                        } else {
                            0
                        };
                    }
                }
                let decision = sup.tick(&obs, now);
                if decision.gate == Gate::Move {
                    moves += 1;
                    let fresh = last_beat.is_some_and(|at| now.since(at) <= timeout);
                    assert!(
                        approved_start,
                        "episode {episode}: moved without the start's approval"
                    );
                    assert_eq!(decision.state, RolloutState::Running);
                    assert_eq!(
                        position,
                        Some(DeadmanPosition::Pressed),
                        "episode {episode}"
                    );
                    assert!(fresh, "episode {episode}: moved on a stale heartbeat");
                    assert!(
                        edge_since_stop,
                        "episode {episode}: moved without a fresh press edge"
                    );
                    assert!(obs.policy_ok && obs.recording_ok);
                    assert_eq!(obs.robot_mode, RobotMode::Moving);
                    assert!(obs.rcm_error_m <= config.max_rcm_error_m);
                    assert!(obs.policy_step_m <= config.max_policy_step_m);
                    assert!(
                        obs.tool_force_n
                            .is_some_and(|f| f <= config.max_tool_force_n)
                    );
                    assert!(now.since(obs.frame_at.unwrap()) <= Duration::from_millis(250));
                    assert!(matches!(
                        state_before_tick,
                        State::Running { .. } | State::Held { .. }
                    ));
                    assert!(!fault_seen, "episode {episode}: moved after a fault");
                    assert!(
                        now.since(obs.policy_at.unwrap()).as_secs_f64() * 1e3
                            <= config.inference_stall_ms as f64,
                        "episode {episode}: moved on an old policy output"
                    );
                    assert!(!force_over, "episode {episode}: moved over the force limit");
                    assert!(
                        obs.audit_ok,
                        "episode {episode}: moved while the audit log could not be written"
                    );
                    assert!(
                        retract_run < config.phase_debounce.max(1) || retract_approved,
                        "episode {episode}: moved into Retract without its approval"
                    );
                    assert!(
                        !withdrawn || retract_approved_holding,
                        "episode {episode}: withdrew a grasp without a Retract approval given while holding"
                    );
                    if !obs.last_command_refused {
                        refused_in_a_row = 0;
                    }
                }
                if decision
                    .event
                    .as_ref()
                    .is_some_and(|e| e.from != e.to && e.to != RolloutState::Running)
                {
                    edge_since_stop = false;
                }
                if sup.state().is_terminal() {
                    break;
                }
            }
        }
        eprintln!("{moves} moves checked");
        assert!(
            moves > 1000,
            "only {moves} moves: the random operator rarely got the arm moving"
        );
    }

    #[test]
    fn every_transition_is_an_event_with_its_states() {
        let mut b = Bench::new();
        let started = b.cmd(&Command::Start).unwrap().unwrap();
        assert_eq!(
            (started.from, started.to, started.cause.code()),
            (
                RolloutState::Idle,
                RolloutState::AwaitingApproval,
                "started"
            )
        );
        let approved = b.cmd(&b.approve(Role::Operator)).unwrap().unwrap();
        assert_eq!(
            (approved.from, approved.to, approved.cause.code()),
            (
                RolloutState::AwaitingApproval,
                RolloutState::Held,
                "approved"
            )
        );
        let json = serde_json::to_value(&approved).unwrap();
        assert_eq!(json["cause"], "approved");
        assert_eq!(json["from"], "awaiting_approval");
    }
}
