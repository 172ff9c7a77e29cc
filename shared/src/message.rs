//! Protocol v1 JSON messages carried as WebSocket text frames.
//!
//! Every message is one JSON object with a protocol version `"v"` and a `"type"` tag, the rest of
//! its fields beside them: `{"v":1,"type":"deadman","seq":42,"held":true}`. Decoding checks, in this
//! order, that the text is a JSON object, that `"v"` is the supported version, that `"type"` names a
//! known message of that direction, that the fields have the right shape, and that the values make
//! sense (finite numbers, probabilities in [0, 1], chunk arrays of one length). Each failure is its
//! own [`ProtocolError`] variant; nothing panics.
//!
//! Client→server messages reject unknown fields: a misspelt field in a safety message must not be
//! silently ignored.

use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};
use serde_json::{Map, Value};

use crate::PROTOCOL_VERSION;
use crate::phase::NUM_PHASES;
use crate::rest::{RolloutState, RolloutStatus};

/// Why a JSON message was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ProtocolError {
    /// The text is not JSON, or not a JSON object.
    #[error("malformed message: {detail}")]
    Malformed { detail: String },
    /// The object has no numeric `"v"` field.
    #[error("message has no protocol version field \"v\"")]
    MissingVersion,
    /// The peer speaks another protocol version.
    #[error("unsupported protocol version {got} (this build speaks version {supported})")]
    UnsupportedVersion { got: u64, supported: u32 },
    /// The object has no string `"type"` field.
    #[error("message has no \"type\" field")]
    MissingType,
    /// `"type"` names no message of this direction.
    #[error("unknown {direction} message type \"{type_name}\"")]
    UnknownType {
        direction: &'static str,
        type_name: String,
    },
    /// A known message whose fields have the wrong shape.
    #[error("invalid \"{type_name}\" message: {detail}")]
    InvalidMessage { type_name: String, detail: String },
    /// A well-formed message whose values are out of range (NaN, probabilities outside [0, 1], ...).
    #[error("invalid \"{type_name}\" message: {detail}")]
    InvalidValue {
        type_name: &'static str,
        detail: String,
    },
}

/// The role a WebSocket client was admitted with.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum Role {
    /// May approve, hold the deadman and abort; one control lease at a time.
    Operator,
    /// May watch and abort, never approve or move.
    Supervisor,
    /// May watch only.
    Viewer,
}

/// The robot's mode as reported by the arm driver.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RobotMode {
    /// No driver connection.
    Disconnected,
    /// Powered, brakes released, not moving.
    Idle,
    /// Executing motion commands.
    Moving,
    /// Stopped and holding position by request (deadman released, heartbeat lost, roll-out ended).
    Holding,
    /// Stopped by the controller's safety system; needs an explicit reset.
    ProtectiveStop,
    /// Emergency stop pressed.
    EmergencyStop,
    /// The servo program or the driver latched a stop (heartbeat or command stall, a refused
    /// target, a dead link, the program stopped); cleared only by an explicit acknowledge.
    Fault,
}

/// Joints, instrument tip and gripper of the robot at one instant.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RobotState {
    /// UR5e joint angles, base to wrist 3, radians.
    pub joints_rad: [f64; 6],
    /// Instrument tip position in the endoscope camera frame, metres.
    pub tip_position_m: [f64; 3],
    /// Instrument (tool frame) orientation in the camera frame, unit quaternion `[x, y, z, w]`.
    pub tip_orientation_xyzw: [f64; 4],
    /// Gripper jaws closed (measured).
    pub gripper_closed: bool,
    /// Distance of the shaft from the trocar point (RCM error), millimetres.
    pub rcm_error_mm: f64,
    pub mode: RobotMode,
}

/// What the server knows of the operator's deadman control.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DeadmanStatus {
    /// The last heartbeat said the control is held.
    pub held: bool,
    /// Heartbeats are arriving within the timeout.
    pub fresh: bool,
    /// Sequence number of the last accepted heartbeat.
    pub last_seq: u64,
    /// Milliseconds since the last accepted heartbeat; absent before the first one.
    pub age_ms: Option<f64>,
    /// The deadman is the arm's three-position enabling device, read by the rig every cycle
    /// (`held` is its enabling position); the console's control is not used.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub enabling_device: bool,
}

/// One active safety fault.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct SafetyFault {
    /// Stable machine code, e.g. `heartbeat_lost`, `rcm_error`, `joint_limit`.
    pub code: String,
    /// Human-readable explanation.
    pub message: String,
}

/// Safety gates of the motion path.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SafetyState {
    pub deadman: DeadmanStatus,
    /// All gates are open: approved roll-out, held deadman, fresh heartbeats, no fault.
    pub motion_permitted: bool,
    pub faults: Vec<SafetyFault>,
    /// Session id of the operator holding the control lease, if any.
    pub control_lease: Option<String>,
}

/// Periodic state of robot, safety gates and roll-out.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Telemetry {
    /// Monotonic message counter of this stream.
    pub seq: u64,
    /// Server time, seconds since the Unix epoch.
    pub time_s: f64,
    pub robot: RobotState,
    pub safety: SafetyState,
    /// The current roll-out; absent when none exists.
    pub rollout: Option<RolloutStatus>,
    /// The policy's latest output; absent before the first one.
    #[serde(default)]
    pub policy: Option<PolicyTelemetry>,
    /// How the loop keeps time; absent when no loop runs.
    #[serde(default)]
    pub timing: Option<LoopTiming>,
    /// The recorder; absent when the server records nothing (no `--record-dir`).
    #[serde(default)]
    pub recording: Option<RecordingTelemetry>,
    /// The motion labeller's phase for the roll-out so far (frame by frame, so it lags a phase
    /// change by its debounce); absent without a roll-out.
    #[serde(default)]
    pub labelled_phase: Option<crate::Phase>,
}

/// What the recorder is doing.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RecordingTelemetry {
    /// An episode is being recorded now (a roll-out is running or held).
    pub active: bool,
    /// The episode being recorded, or the last one committed.
    pub episode_index: Option<u64>,
    /// Frames of the episode so far (written by the recorder).
    pub frames: u64,
    /// Frames of the episode the server handed to the recorder (kept, queued or dropped): what
    /// a crash is measured against.
    #[serde(default)]
    pub frames_handed: u64,
    /// Frames the recorder could not keep up with since the server started.
    pub frames_dropped: u64,
    /// Episodes committed to the dataset.
    pub episodes: u64,
    /// The last write error; a write error faults the roll-out.
    pub error: Option<String>,
}

/// The policy's latest output as telemetry (the whole chunk travels in `prediction`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PolicyTelemetry {
    pub model: String,
    /// Index of the stereo frame it was computed from.
    pub frame_index: u64,
    /// The phase the supervisor's gates see (the gate's argmax; ACT: the motion labeller's).
    pub phase: Option<crate::Phase>,
    /// The gate's distribution for the current step; absent for a model without a gate.
    pub phase_probs: Option<[f32; NUM_PHASES]>,
    /// Probability that the gripper is closed now, and the command after hysteresis.
    pub gripper_prob: f32,
    pub gripper_close: bool,
    /// Forward pass, milliseconds, and policy outputs per second.
    pub latency_ms: f32,
    pub rate_hz: f32,
}

/// Timing of the servo loop since the server started.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LoopTiming {
    /// Servo cycles run, and those that started more than one period late.
    pub cycles: u64,
    pub missed_deadlines: u64,
    /// Lateness of cycle starts against their deadlines, microseconds (histogram bucket edge).
    pub late_p99_us: u64,
    pub late_max_us: u64,
    /// Age of the newest stereo frame against the servo loop's own clock, milliseconds: a
    /// frozen image shows here even while telemetry flows.
    pub frame_age_ms: Option<f64>,
    /// Age of the servo loop's newest snapshot when this telemetry was sent, milliseconds (the
    /// loop's own stamps, not the arrival time).
    #[serde(default)]
    pub loop_age_ms: f64,
    /// The servo loop has not published for longer than two of its periods (at least 20 ms): it
    /// is hung or dead, and nothing this telemetry says about the arm is current.
    #[serde(default)]
    pub loop_stale: bool,
}

/// One output of the policy: a chunk of k future steps.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Prediction {
    /// Index of the stereo frame the prediction was made from.
    pub frame_index: u64,
    /// Server time of the prediction, seconds since the Unix epoch.
    pub time_s: f64,
    /// Predicted tip positions in the camera frame, metres (current tip plus cumulative deltas).
    pub positions_m: Vec<[f32; 3]>,
    /// Predicted per-step tip deltas in the camera frame, metres (the policy's actions).
    pub deltas_m: Vec<[f32; 3]>,
    /// Per-step probability that the gripper is closed.
    pub gripper_prob: Vec<f32>,
    /// Per-step phase probabilities (the MoE gate), ordered by phase id.
    pub phase_probs: Vec<[f32; NUM_PHASES]>,
    /// Wall time of the forward pass, milliseconds.
    pub latency_ms: f32,
    /// Name of the checkpoint that produced it.
    pub model: String,
    /// `positions_m` projected into the left image, normalised coordinates (`[u, v]`, 0..1 from
    /// the top-left corner, u right, v down); absent when the camera's intrinsics are unknown.
    /// A point behind the camera is `null`.
    #[serde(default)]
    pub pixels_left: Option<Vec<Option<[f32; 2]>>>,
}

/// First message on every WebSocket: who the server is and how it admitted the client.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Hello {
    pub server_version: String,
    pub protocol_version: u32,
    pub role: Role,
    /// Id of this connection, used for the control lease and the audit log.
    pub session: String,
    /// On `/ws/stream`: the picture this connection carries, as the server settled the query.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub video: Option<crate::video::StreamVideo>,
}

/// A roll-out changed state.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RolloutUpdate {
    pub rollout: RolloutStatus,
    /// State before the change; absent for a new roll-out.
    pub previous: Option<RolloutState>,
}

/// One decision of the roll-out's supervisor (a state change, a hold, a fault, a refusal), as
/// the audit log records it.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct SupervisorEventNotice {
    pub rollout_id: String,
    /// Milliseconds since the Unix epoch.
    pub at_ms: u64,
    /// Stable cause code (docs/runtime.md, fault table), e.g. `approved`, `deadman_released`.
    pub code: String,
    pub message: String,
    pub from: RolloutState,
    pub to: RolloutState,
}

/// The server accepted a client request.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Ack {
    pub request_id: u64,
}

/// Stable error codes of [`ErrorNotice`] and of REST error bodies.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum ErrorCode {
    /// The message could not be decoded.
    BadMessage,
    /// No valid token was presented (REST `401`).
    Unauthorized,
    /// The client's role may not do this.
    Forbidden,
    /// Another operator holds the control lease.
    LeaseHeld,
    /// The request does not fit the roll-out's current state.
    InvalidState,
    /// No such roll-out, episode or model.
    NotFound,
    /// The request was well-formed but its values were refused.
    InvalidRequest,
    /// Something failed on the server.
    Internal,
    /// Too many failed authentications from this address: wait (REST `429` with `Retry-After`).
    RateLimited,
}

/// The server refused a client request or message.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ErrorNotice {
    /// The refused request, when it carried an id.
    pub request_id: Option<u64>,
    pub code: ErrorCode,
    pub message: String,
}

/// Messages from the server to WebSocket clients.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case")]
pub enum ServerMessage {
    Hello(Hello),
    Telemetry(Box<Telemetry>),
    Prediction(Prediction),
    RolloutUpdate(RolloutUpdate),
    SupervisorEvent(SupervisorEventNotice),
    Ack(Ack),
    Error(ErrorNotice),
}

/// The three positions of an enabling device (IEC 60204-1 §10.9, IEC 60947-5-8): only the
/// middle one enables; squeezing past it (a panic grip) stops like letting go.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EnablingPosition {
    Released,
    Enabled,
    OverPressed,
}

/// What produced a deadman message. A browser's pointer and its deadman key have two positions
/// only (`released`, `enabled`), and so does a foot switch at the console (it presents as a
/// keyboard key, with the same repeat rules); only an enabling device bridged to the console
/// reports `over_pressed`. A hardware enabling device on the robot's safety inputs is read by the
/// rig every cycle, not sent over this socket.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DeadmanSource {
    /// The on-screen control, held with a pointer (mouse, touch, pen).
    Pointer,
    /// The console's deadman key (Space).
    Key,
    /// A USB foot switch that presents as a keyboard key.
    FootSwitch,
    /// A three-position enabling device bridged to the console (it reports all three).
    EnablingDevice,
}

impl DeadmanSource {
    /// Whether this source can report an over-press (a third position).
    pub const fn has_three_positions(self) -> bool {
        match self {
            DeadmanSource::Pointer | DeadmanSource::Key | DeadmanSource::FootSwitch => false,
            DeadmanSource::EnablingDevice => true,
        }
    }
}

/// Operator heartbeat of the deadman control, sent on every change of its position and at least
/// every 100 ms between changes while the page is open.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Deadman {
    /// Strictly increasing per connection; an old or repeated number is ignored.
    pub seq: u64,
    /// The control is in the enabling position (protocol v1). When `position` is sent as well,
    /// the two must agree: `held` is true exactly when `position` is `enabled`.
    pub held: bool,
    /// The enabling device's position; absent: `enabled` when `held`, else `released`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub position: Option<EnablingPosition>,
    /// What produced it; absent: unknown (an older client).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub source: Option<DeadmanSource>,
}

impl Deadman {
    /// A heartbeat from a two-position source (the browser): `held` and its position agree.
    pub fn two_position(seq: u64, held: bool, source: DeadmanSource) -> Deadman {
        Deadman {
            seq,
            held,
            position: Some(if held {
                EnablingPosition::Enabled
            } else {
                EnablingPosition::Released
            }),
            source: Some(source),
        }
    }

    /// The position this heartbeat reports (`held` alone for an older client).
    pub fn reported_position(&self) -> EnablingPosition {
        match self.position {
            Some(position) => position,
            None if self.held => EnablingPosition::Enabled,
            None => EnablingPosition::Released,
        }
    }
}

/// Operator approves a roll-out that awaits approval.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Approve {
    pub request_id: u64,
    pub rollout_id: String,
    /// The request for approval being approved (`rollout.pending_approval.approval_id`).
    pub approval_id: u32,
}

/// Operator or supervisor aborts a roll-out: the robot stops.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Abort {
    pub request_id: u64,
    /// The roll-out to abort; absent means whichever is active.
    #[serde(default)]
    pub rollout_id: Option<String>,
    pub reason: String,
}

/// Messages from WebSocket clients to the server.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case")]
pub enum ClientMessage {
    Deadman(Deadman),
    Approve(Approve),
    Abort(Abort),
}

/// A message family with a `"type"` tag: both directions implement it.
pub trait WireMessage: Serialize + DeserializeOwned + Sized {
    /// `"server"` or `"client"`, for error messages.
    const DIRECTION: &'static str;
    /// Every `"type"` value of this family.
    const TYPES: &'static [&'static str];

    /// The `"type"` of this message.
    fn type_name(&self) -> &'static str;

    /// Checks values that serde's shapes cannot express.
    fn validate(&self) -> Result<(), ProtocolError>;

    /// The message as protocol v1 JSON text.
    fn encode(&self) -> String {
        encode_value(self).to_string()
    }

    /// Decodes protocol v1 JSON text; see the module documentation for the checks.
    fn decode(text: &str) -> Result<Self, ProtocolError> {
        let value: Value = serde_json::from_str(text).map_err(|e| ProtocolError::Malformed {
            detail: e.to_string(),
        })?;
        let Value::Object(mut object) = value else {
            return Err(ProtocolError::Malformed {
                detail: "expected a JSON object".to_owned(),
            });
        };
        check_version(&mut object)?;
        let type_name = match object.get("type") {
            Some(Value::String(name)) => name.clone(),
            _ => return Err(ProtocolError::MissingType),
        };
        if !Self::TYPES.contains(&type_name.as_str()) {
            return Err(ProtocolError::UnknownType {
                direction: Self::DIRECTION,
                type_name,
            });
        }
        let message: Self = serde_json::from_value(Value::Object(object)).map_err(|e| {
            ProtocolError::InvalidMessage {
                type_name,
                detail: e.to_string(),
            }
        })?;
        message.validate()?;
        Ok(message)
    }
}

fn encode_value<M: Serialize>(message: &M) -> Value {
    // Serialising these types cannot fail: every map key is a string and no Serialize impl is
    // fallible. Should it ever, the peer gets an object without "v", which it refuses.
    let mut value = serde_json::to_value(message).unwrap_or(Value::Null);
    if let Value::Object(object) = &mut value {
        object.insert("v".to_owned(), Value::from(PROTOCOL_VERSION));
    }
    value
}

/// Removes `"v"` from the object after checking it, so the remaining fields are the message's own.
fn check_version(object: &mut Map<String, Value>) -> Result<(), ProtocolError> {
    match object.remove("v") {
        None => Err(ProtocolError::MissingVersion),
        Some(Value::Number(n)) => match n.as_u64() {
            Some(got) if got == u64::from(PROTOCOL_VERSION) => Ok(()),
            Some(got) => Err(ProtocolError::UnsupportedVersion {
                got,
                supported: PROTOCOL_VERSION,
            }),
            None => Err(ProtocolError::Malformed {
                detail: format!("protocol version must be a non-negative integer, got {n}"),
            }),
        },
        Some(other) => Err(ProtocolError::Malformed {
            detail: format!("protocol version must be a number, got {other}"),
        }),
    }
}

impl WireMessage for ServerMessage {
    const DIRECTION: &'static str = "server";
    const TYPES: &'static [&'static str] = &[
        "hello",
        "telemetry",
        "prediction",
        "rollout_update",
        "supervisor_event",
        "ack",
        "error",
    ];

    fn type_name(&self) -> &'static str {
        match self {
            ServerMessage::Hello(_) => "hello",
            ServerMessage::Telemetry(_) => "telemetry",
            ServerMessage::Prediction(_) => "prediction",
            ServerMessage::RolloutUpdate(_) => "rollout_update",
            ServerMessage::SupervisorEvent(_) => "supervisor_event",
            ServerMessage::Ack(_) => "ack",
            ServerMessage::Error(_) => "error",
        }
    }

    fn validate(&self) -> Result<(), ProtocolError> {
        match self {
            ServerMessage::Telemetry(telemetry) => telemetry.validate(),
            ServerMessage::Prediction(prediction) => prediction.validate(),
            ServerMessage::Hello(_)
            | ServerMessage::RolloutUpdate(_)
            | ServerMessage::SupervisorEvent(_)
            | ServerMessage::Ack(_)
            | ServerMessage::Error(_) => Ok(()),
        }
    }
}

impl WireMessage for ClientMessage {
    const DIRECTION: &'static str = "client";
    const TYPES: &'static [&'static str] = &["deadman", "approve", "abort"];

    fn type_name(&self) -> &'static str {
        match self {
            ClientMessage::Deadman(_) => "deadman",
            ClientMessage::Approve(_) => "approve",
            ClientMessage::Abort(_) => "abort",
        }
    }

    fn validate(&self) -> Result<(), ProtocolError> {
        match self {
            ClientMessage::Deadman(deadman)
                if deadman
                    .position
                    .is_some_and(|p| (p == EnablingPosition::Enabled) != deadman.held) =>
            {
                Err(ProtocolError::InvalidValue {
                    type_name: "deadman",
                    detail: format!(
                        "held is {} but position is {:?}; held must be true exactly when the position is enabled",
                        deadman.held,
                        deadman.reported_position()
                    ),
                })
            }
            ClientMessage::Deadman(Deadman {
                position: Some(EnablingPosition::OverPressed),
                source: Some(source),
                ..
            }) if !source.has_three_positions() => Err(ProtocolError::InvalidValue {
                type_name: "deadman",
                detail: format!(
                    "a {source:?} control has two positions; it cannot be over-pressed"
                ),
            }),
            ClientMessage::Approve(approve) if approve.rollout_id.trim().is_empty() => {
                Err(ProtocolError::InvalidValue {
                    type_name: "approve",
                    detail: "rollout_id is empty".to_owned(),
                })
            }
            _ => Ok(()),
        }
    }
}

fn invalid(type_name: &'static str, detail: String) -> ProtocolError {
    ProtocolError::InvalidValue { type_name, detail }
}

fn check_finite(
    type_name: &'static str,
    field: &str,
    values: impl IntoIterator<Item = f64>,
) -> Result<(), ProtocolError> {
    match values.into_iter().position(|v| !v.is_finite()) {
        Some(index) => Err(invalid(
            type_name,
            format!("{field}[{index}] is not a finite number"),
        )),
        None => Ok(()),
    }
}

fn check_phase_row(
    type_name: &'static str,
    field: &str,
    row: &[f32; NUM_PHASES],
) -> Result<(), ProtocolError> {
    for (phase, p) in row.iter().enumerate() {
        check_probability(type_name, &format!("{field}[{phase}]"), *p)?;
    }
    let sum: f32 = row.iter().sum();
    if (sum - 1.0).abs() > PHASE_SUM_TOLERANCE {
        return Err(invalid(type_name, format!("{field} sums to {sum}, not 1")));
    }
    Ok(())
}

fn check_probability(type_name: &'static str, field: &str, p: f32) -> Result<(), ProtocolError> {
    if p.is_finite() && (0.0..=1.0).contains(&p) {
        Ok(())
    } else {
        Err(invalid(
            type_name,
            format!("{field} = {p} is not a probability"),
        ))
    }
}

impl Telemetry {
    fn validate(&self) -> Result<(), ProtocolError> {
        const T: &str = "telemetry";
        check_finite(T, "robot.joints_rad", self.robot.joints_rad)?;
        check_finite(T, "robot.tip_position_m", self.robot.tip_position_m)?;
        check_finite(
            T,
            "robot.tip_orientation_xyzw",
            self.robot.tip_orientation_xyzw,
        )?;
        let norm = self
            .robot
            .tip_orientation_xyzw
            .iter()
            .map(|q| q * q)
            .sum::<f64>()
            .sqrt();
        if (norm - 1.0).abs() > QUATERNION_NORM_TOLERANCE {
            return Err(invalid(
                T,
                format!("robot.tip_orientation_xyzw has norm {norm}, not 1"),
            ));
        }
        check_finite(T, "robot.rcm_error_mm", [self.robot.rcm_error_mm])?;
        if let Some(policy) = &self.policy {
            check_probability(T, "policy.gripper_prob", policy.gripper_prob)?;
            check_finite(
                T,
                "policy.latency_ms",
                [f64::from(policy.latency_ms), f64::from(policy.rate_hz)],
            )?;
            if let Some(row) = &policy.phase_probs {
                check_phase_row(T, "policy.phase_probs", row)?;
            }
        }
        check_finite(T, "time_s", [self.time_s])
    }
}

/// Largest deviation of an orientation quaternion's norm from 1 that is accepted.
const QUATERNION_NORM_TOLERANCE: f64 = 1e-6;

/// Largest deviation of a phase distribution's sum from 1 that is accepted (f32 rounding).
const PHASE_SUM_TOLERANCE: f32 = 1e-3;

impl Prediction {
    /// Number of steps in the chunk.
    pub fn chunk_len(&self) -> usize {
        self.deltas_m.len()
    }

    fn validate(&self) -> Result<(), ProtocolError> {
        const T: &str = "prediction";
        let k = self.deltas_m.len();
        if k == 0 {
            return Err(invalid(T, "the chunk is empty".to_owned()));
        }
        for (field, len) in [
            ("positions_m", self.positions_m.len()),
            ("gripper_prob", self.gripper_prob.len()),
            ("phase_probs", self.phase_probs.len()),
        ] {
            if len != k {
                return Err(invalid(
                    T,
                    format!("{field} has {len} steps but deltas_m has {k}"),
                ));
            }
        }
        let flat = |rows: &[[f32; 3]]| {
            rows.iter()
                .flatten()
                .map(|v| f64::from(*v))
                .collect::<Vec<_>>()
        };
        check_finite(T, "positions_m", flat(&self.positions_m))?;
        check_finite(T, "deltas_m", flat(&self.deltas_m))?;
        check_finite(T, "time_s", [self.time_s])?;
        check_finite(T, "latency_ms", [f64::from(self.latency_ms)])?;
        for (step, p) in self.gripper_prob.iter().enumerate() {
            check_probability(T, &format!("gripper_prob[{step}]"), *p)?;
        }
        for (step, row) in self.phase_probs.iter().enumerate() {
            check_phase_row(T, &format!("phase_probs[{step}]"), row)?;
        }
        if let Some(pixels) = &self.pixels_left {
            if pixels.len() != k {
                return Err(invalid(
                    T,
                    format!(
                        "pixels_left has {} steps but deltas_m has {k}",
                        pixels.len()
                    ),
                ));
            }
            check_finite(
                T,
                "pixels_left",
                pixels.iter().flatten().flatten().map(|v| f64::from(*v)),
            )?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rest::{RolloutState, StereoSourceKind};
    #[cfg(target_arch = "wasm32")]
    use wasm_bindgen_test::wasm_bindgen_test as test;

    fn rollout() -> RolloutStatus {
        RolloutStatus {
            id: "r-000001".to_owned(),
            state: RolloutState::Running,
            source: StereoSourceKind::Sim,
            policy: "moe-act-small".to_owned(),
            created_at_ms: 1_765_000_000_000,
            approved_at_ms: Some(1_765_000_001_000),
            ended_at_ms: None,
            end_reason: None,
            episode_index: Some(3),
            frames: 120,
            pending_approval: None,
            fault_acknowledged: None,
        }
    }

    fn telemetry() -> Telemetry {
        Telemetry {
            seq: 7,
            time_s: 1_765_000_002.5,
            robot: RobotState {
                joints_rad: [0.0, -1.57, 1.2, -1.2, -1.57, 0.3],
                tip_position_m: [0.01, -0.02, 0.11],
                tip_orientation_xyzw: [0.0, 0.0, 0.0, 1.0],
                gripper_closed: false,
                rcm_error_mm: 0.04,
                mode: RobotMode::Moving,
            },
            safety: SafetyState {
                deadman: DeadmanStatus {
                    held: true,
                    fresh: true,
                    last_seq: 41,
                    age_ms: Some(12.5),
                    enabling_device: false,
                },
                motion_permitted: true,
                faults: vec![],
                control_lease: Some("s-abc".to_owned()),
            },
            rollout: Some(rollout()),
            policy: Some(PolicyTelemetry {
                model: "moe-act-small".to_owned(),
                frame_index: 99,
                phase: Some(crate::Phase::Retract),
                phase_probs: Some([0.0, 0.0, 0.1, 0.9, 0.0]),
                gripper_prob: 0.97,
                gripper_close: true,
                latency_ms: 21.0,
                rate_hz: 30.0,
            }),
            timing: Some(LoopTiming {
                cycles: 9000,
                missed_deadlines: 0,
                late_p99_us: 250,
                late_max_us: 1200,
                frame_age_ms: Some(12.0),
                loop_age_ms: 1.5,
                loop_stale: false,
            }),
            recording: Some(RecordingTelemetry {
                active: true,
                episode_index: Some(3),
                frames: 120,
                frames_handed: 121,
                frames_dropped: 0,
                episodes: 3,
                error: None,
            }),
            labelled_phase: Some(crate::Phase::Retract),
        }
    }

    fn prediction() -> Prediction {
        Prediction {
            frame_index: 99,
            time_s: 1_765_000_002.5,
            positions_m: vec![[0.01, -0.02, 0.11], [0.011, -0.02, 0.109]],
            deltas_m: vec![[0.0, 0.0, 0.0], [0.001, 0.0, -0.001]],
            gripper_prob: vec![0.1, 0.75],
            phase_probs: vec![[0.0, 0.9, 0.1, 0.0, 0.0], [0.0, 0.5, 0.5, 0.0, 0.0]],
            latency_ms: 21.0,
            model: "moe-act-small".to_owned(),
            pixels_left: Some(vec![Some([0.5, 0.52]), None]),
        }
    }

    fn every_server_message() -> Vec<ServerMessage> {
        vec![
            ServerMessage::Hello(Hello {
                server_version: "0.1.0".to_owned(),
                protocol_version: 1,
                role: Role::Supervisor,
                session: "s-1".to_owned(),
                video: Some(crate::video::StreamVideo::H264 { kbps: 500 }),
            }),
            ServerMessage::Telemetry(Box::new(telemetry())),
            ServerMessage::Prediction(prediction()),
            ServerMessage::SupervisorEvent(SupervisorEventNotice {
                rollout_id: "r-000001".to_owned(),
                at_ms: 1_765_000_001_000,
                code: "approved".to_owned(),
                message: "operator approved the start".to_owned(),
                from: RolloutState::AwaitingApproval,
                to: RolloutState::Held,
            }),
            ServerMessage::RolloutUpdate(RolloutUpdate {
                rollout: rollout(),
                previous: Some(RolloutState::AwaitingApproval),
            }),
            ServerMessage::Ack(Ack { request_id: 5 }),
            ServerMessage::Error(ErrorNotice {
                request_id: Some(5),
                code: ErrorCode::LeaseHeld,
                message: "another operator holds the control lease".to_owned(),
            }),
        ]
    }

    fn every_client_message() -> Vec<ClientMessage> {
        vec![
            ClientMessage::Deadman(Deadman {
                seq: 42,
                held: true,
                position: None,
                source: None,
            }),
            ClientMessage::Deadman(Deadman::two_position(43, false, DeadmanSource::Key)),
            ClientMessage::Deadman(Deadman {
                seq: 44,
                held: false,
                position: Some(EnablingPosition::OverPressed),
                source: Some(DeadmanSource::EnablingDevice),
            }),
            ClientMessage::Approve(Approve {
                request_id: 1,
                rollout_id: "r-000001".to_owned(),
                approval_id: 1,
            }),
            ClientMessage::Abort(Abort {
                request_id: 2,
                rollout_id: None,
                reason: "bleeding".to_owned(),
            }),
        ]
    }

    fn round_trip<M: WireMessage + PartialEq + std::fmt::Debug>(messages: Vec<M>) {
        let mut seen = Vec::new();
        for message in messages {
            let text = message.encode();
            let value: Value = serde_json::from_str(&text).unwrap();
            assert_eq!(value["v"], 1, "{text}");
            assert_eq!(value["type"], message.type_name(), "{text}");
            assert_eq!(M::decode(&text).unwrap(), message);
            seen.push(message.type_name());
        }
        seen.sort_unstable();
        seen.dedup();
        let mut all = M::TYPES.to_vec();
        all.sort_unstable();
        assert_eq!(seen, all, "the tests cover every message type");
    }

    #[test]
    fn every_server_message_round_trips() {
        round_trip(every_server_message());
    }

    #[test]
    fn every_client_message_round_trips() {
        round_trip(every_client_message());
    }

    #[test]
    fn the_documented_deadman_example_decodes() {
        let message = ClientMessage::decode(r#"{"v":1,"type":"deadman","seq":42,"held":true}"#);
        assert_eq!(
            message,
            Ok(ClientMessage::Deadman(Deadman {
                seq: 42,
                held: true,
                position: None,
                source: None,
            }))
        );
    }

    #[test]
    fn a_deadman_position_must_agree_with_held_and_its_source() {
        let decode = |text: &str| ClientMessage::decode(text);
        let ok = decode(
            r#"{"v":1,"type":"deadman","seq":1,"held":true,"position":"enabled","source":"pointer"}"#,
        );
        assert!(
            matches!(&ok, Ok(ClientMessage::Deadman(d)) if d.reported_position() == EnablingPosition::Enabled),
            "{ok:?}"
        );
        for text in [
            // held and position disagree
            r#"{"v":1,"type":"deadman","seq":1,"held":true,"position":"released"}"#,
            r#"{"v":1,"type":"deadman","seq":1,"held":false,"position":"enabled"}"#,
            r#"{"v":1,"type":"deadman","seq":1,"held":true,"position":"over_pressed"}"#,
            // a two-position control cannot be over-pressed
            r#"{"v":1,"type":"deadman","seq":1,"held":false,"position":"over_pressed","source":"pointer"}"#,
            r#"{"v":1,"type":"deadman","seq":1,"held":false,"position":"over_pressed","source":"key"}"#,
            r#"{"v":1,"type":"deadman","seq":1,"held":false,"position":"over_pressed","source":"foot_switch"}"#,
        ] {
            assert!(
                matches!(
                    decode(text),
                    Err(ProtocolError::InvalidValue {
                        type_name: "deadman",
                        ..
                    })
                ),
                "{text}"
            );
        }
        for text in [
            r#"{"v":1,"type":"deadman","seq":1,"held":false,"position":"squeezed"}"#,
            r#"{"v":1,"type":"deadman","seq":1,"held":false,"source":"telepathy"}"#,
        ] {
            assert!(
                matches!(decode(text), Err(ProtocolError::InvalidMessage { .. })),
                "{text}"
            );
        }
        let over = decode(
            r#"{"v":1,"type":"deadman","seq":2,"held":false,"position":"over_pressed","source":"enabling_device"}"#,
        );
        assert!(
            matches!(&over, Ok(ClientMessage::Deadman(d)) if d.reported_position() == EnablingPosition::OverPressed),
            "{over:?}"
        );
    }

    #[test]
    fn malformed_json_is_a_typed_error() {
        for text in ["", "{", "not json", r#"{"v":1,"type":"deadman""#] {
            assert!(
                matches!(
                    ClientMessage::decode(text),
                    Err(ProtocolError::Malformed { .. })
                ),
                "{text:?}"
            );
        }
        for text in ["[1,2]", "42", "\"deadman\"", "null"] {
            assert!(
                matches!(
                    ServerMessage::decode(text),
                    Err(ProtocolError::Malformed { .. })
                ),
                "{text:?}"
            );
        }
    }

    #[test]
    fn missing_or_wrong_version_is_refused() {
        assert_eq!(
            ClientMessage::decode(r#"{"type":"deadman","seq":1,"held":true}"#),
            Err(ProtocolError::MissingVersion)
        );
        assert_eq!(
            ClientMessage::decode(r#"{"v":2,"type":"deadman","seq":1,"held":true}"#),
            Err(ProtocolError::UnsupportedVersion {
                got: 2,
                supported: 1
            })
        );
        for bad in [r#""1""#, "-1", "1.5", "null"] {
            let text = format!(r#"{{"v":{bad},"type":"deadman","seq":1,"held":true}}"#);
            assert!(
                matches!(
                    ClientMessage::decode(&text),
                    Err(ProtocolError::Malformed { .. })
                ),
                "{text}"
            );
        }
    }

    #[test]
    fn missing_or_unknown_type_is_refused() {
        assert_eq!(
            ClientMessage::decode(r#"{"v":1,"seq":1}"#),
            Err(ProtocolError::MissingType)
        );
        assert_eq!(
            ClientMessage::decode(r#"{"v":1,"type":7}"#),
            Err(ProtocolError::MissingType)
        );
        assert_eq!(
            ClientMessage::decode(r#"{"v":1,"type":"move_robot","x":1}"#),
            Err(ProtocolError::UnknownType {
                direction: "client",
                type_name: "move_robot".to_owned()
            })
        );
        // A server message sent the wrong way is unknown to the server.
        assert!(matches!(
            ClientMessage::decode(&ServerMessage::Ack(Ack { request_id: 1 }).encode()),
            Err(ProtocolError::UnknownType { .. })
        ));
    }

    #[test]
    fn wrong_fields_are_refused() {
        for text in [
            r#"{"v":1,"type":"deadman","seq":1}"#,
            r#"{"v":1,"type":"deadman","seq":-1,"held":true}"#,
            r#"{"v":1,"type":"deadman","seq":1,"held":"yes"}"#,
            r#"{"v":1,"type":"deadman","seq":1,"held":true,"hled":false}"#,
            r#"{"v":1,"type":"abort","request_id":1}"#,
        ] {
            let error = ClientMessage::decode(text).unwrap_err();
            assert!(
                matches!(&error, ProtocolError::InvalidMessage { .. }),
                "{text}: {error:?}"
            );
        }
        assert!(matches!(
            ClientMessage::decode(
                r#"{"v":1,"type":"approve","request_id":1,"rollout_id":" ","approval_id":1}"#
            ),
            Err(ProtocolError::InvalidValue { .. })
        ));
    }

    #[test]
    fn nan_and_out_of_range_predictions_are_refused() {
        let check = |mutate: &dyn Fn(&mut Prediction), expect: &str| {
            let mut p = prediction();
            mutate(&mut p);
            let error = ServerMessage::Prediction(p).validate().unwrap_err();
            assert!(error.to_string().contains(expect), "{error}");
        };
        check(
            &|p| p.deltas_m[1][0] = f32::NAN,
            "deltas_m[3] is not a finite",
        );
        check(&|p| p.positions_m[0][2] = f32::INFINITY, "positions_m[2]");
        check(&|p| p.gripper_prob[0] = 1.5, "gripper_prob[0] = 1.5");
        check(
            &|p| p.phase_probs[1] = [0.5; 5],
            "phase_probs[1] sums to 2.5",
        );
        check(&|p| p.phase_probs[0][3] = -0.1, "phase_probs[0][3]");
        check(
            &|p| {
                p.gripper_prob.pop();
            },
            "gripper_prob has 1 steps",
        );
        check(
            &|p| {
                p.deltas_m.clear();
                p.positions_m.clear();
                p.gripper_prob.clear();
                p.phase_probs.clear();
            },
            "empty",
        );
        // NaN serialises to JSON null, which the decoder refuses as a wrong shape.
        let mut p = prediction();
        p.latency_ms = f32::NAN;
        assert!(matches!(
            ServerMessage::decode(&ServerMessage::Prediction(p).encode()),
            Err(ProtocolError::InvalidMessage { .. })
        ));
    }

    #[test]
    fn a_non_unit_orientation_is_refused() {
        let mut t = telemetry();
        t.robot.tip_orientation_xyzw = [0.0, 0.0, 0.0, 0.5];
        let error = ServerMessage::Telemetry(Box::new(t))
            .validate()
            .unwrap_err();
        assert!(error.to_string().contains("norm 0.5"), "{error}");
    }

    #[test]
    fn non_finite_telemetry_is_refused() {
        let mut t = telemetry();
        t.robot.joints_rad[4] = f64::NAN;
        assert_eq!(
            ServerMessage::Telemetry(Box::new(t)).validate(),
            Err(ProtocolError::InvalidValue {
                type_name: "telemetry",
                detail: "robot.joints_rad[4] is not a finite number".to_owned()
            })
        );
    }
}
