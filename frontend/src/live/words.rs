//! The live page's words, in one place (its message catalogue): the names of the roll-out's
//! states and the arm's modes, and every sentence of the status bar, the lease, the deadman, the
//! banners, Approve, the roll-out's controls and the answers to an abort. The words the deadman's
//! and the alerts' logic choose are beside that logic (`deadman.rs`, `alerts.rs`, `notices.rs`),
//! where their tests read them.

use super::*;

pub(super) fn state_name(state: RolloutState) -> &'static str {
    match state {
        RolloutState::Idle => "idle",
        RolloutState::AwaitingApproval => "awaiting approval",
        RolloutState::Running => "running",
        RolloutState::Held => "held",
        RolloutState::Completed => "completed",
        RolloutState::Aborted => "aborted",
        RolloutState::Faulted => "faulted",
    }
}

pub(super) fn mode_name(mode: RobotMode) -> &'static str {
    match mode {
        RobotMode::Disconnected => "disconnected",
        RobotMode::Idle => "idle",
        RobotMode::Moving => "moving",
        RobotMode::Holding => "holding",
        RobotMode::ProtectiveStop => "PROTECTIVE STOP",
        RobotMode::EmergencyStop => "EMERGENCY STOP",
        RobotMode::Fault => "ARM FAULT",
    }
}

// The status bar.

pub(super) const NO_ROBOT: &str = "robot —";

pub(super) fn stream(s: &Summary) -> String {
    match (s.stream_open, s.connected_s, &s.stream_refused) {
        (true, Some(age), _) => format!("stream connected {age} s"),
        (false, _, Some(why)) => format!("stream refused: {why}"),
        _ => "stream disconnected; reconnecting".to_owned(),
    }
}

pub(super) fn telemetry_age(s: &Summary) -> String {
    s.telemetry_age_ms.map_or("telemetry —".to_owned(), |a| {
        format!("telemetry {a} ms old")
    })
}

pub(super) fn policy(s: &Summary) -> String {
    s.policy.as_ref().map_or("policy —".to_owned(), |p| {
        format!("latency {:.0} ms · {:.0} Hz", p.latency_ms, p.rate_hz)
    })
}

pub(super) fn safety(s: &Summary) -> String {
    if !s.faults.is_empty() {
        format!("FAULT: {}", s.faults.join("; "))
    } else if s.motion_permitted {
        "motion permitted".to_owned()
    } else {
        "motion blocked".to_owned()
    }
}

pub(super) fn rcm(s: &Summary) -> String {
    s.rcm_error_mm
        .map_or("RCM —".to_owned(), |e| format!("RCM {e:.2} mm"))
}

/// Which deadman the server obeys; a software deadman on the real arm is said loudly.
pub(super) fn deadman_source(
    kind: Option<DeadmanKind>,
    source: Option<StereoSourceKind>,
) -> &'static str {
    match kind {
        Some(DeadmanKind::EnablingDevice) => "deadman: the arm's enabling device",
        Some(DeadmanKind::Software) if source == Some(StereoSourceKind::Capture) => {
            "deadman: SOFTWARE (console) on the robot, by config"
        }
        Some(DeadmanKind::Software) => "deadman: console (software)",
        None => "",
    }
}

pub(super) fn recording(recording: Option<RecordingTelemetry>) -> String {
    match recording {
        Some(r) if r.error.is_some() => {
            format!("recording FAILED: {}", r.error.unwrap_or_default())
        }
        Some(r) if r.active => format!(
            "● recording episode {} ({})",
            r.episode_index.unwrap_or(0),
            crate::text::count(r.frames, "frame", "frames")
        ),
        Some(r) => format!(
            "recording idle ({})",
            crate::text::count(r.episodes, "episode", "episodes")
        ),
        None => "not recording".to_owned(),
    }
}

pub(super) fn missed_deadlines(s: &Summary) -> String {
    s.missed_deadlines
        .map_or(String::new(), |m| format!("missed deadlines {m}"))
}

pub(super) fn screen(s: &Summary) -> String {
    format!(
        "screen {} fps · {} skipped",
        s.client_fps.unwrap_or(0),
        s.frames_skipped
    )
}

// The control lease.

pub(super) fn lease_state(control: &ControlState) -> &'static str {
    match control {
        ControlState::Holding(_) => "CONTROL: HERE",
        ControlState::Connecting => "CONNECTING",
        ControlState::Lost(_) => "CONTROL LOST",
        ControlState::LeaseHeld(_) | ControlState::None => "NO CONTROL",
    }
}

pub(super) fn lease_here(control: ControlState) -> String {
    match control {
        ControlState::Holding(session) => {
            format!("this console holds the control lease ({session})")
        }
        ControlState::LeaseHeld(message) => format!("control refused: {message}"),
        ControlState::Connecting => "connecting for control…".to_owned(),
        ControlState::Lost(reason) => format!("control lost: {reason}; reconnecting"),
        ControlState::None => String::new(),
    }
}

pub(super) fn lease_anywhere(session: Option<String>) -> String {
    match session {
        Some(session) => format!("control lease: {session}"),
        None => "no console holds the control lease".to_owned(),
    }
}

// The deadman.

/// Why this console's control is not the deadman.
pub(super) fn no_control(control: &ControlState, lease: Option<&str>) -> String {
    match (control, lease) {
        (ControlState::LeaseHeld(message), _) => format!("NO CONTROL: {message}"),
        (_, Some(session)) => format!("NO CONTROL: console {session} holds the lease"),
        _ => "NO CONTROL: connecting…".to_owned(),
    }
}

pub(super) fn deadman_title(owner: &DeadmanOwner) -> &'static str {
    match owner {
        DeadmanOwner::EnablingDevice => "DEADMAN: THE ARM'S ENABLING DEVICE",
        _ => "DEADMAN",
    }
}

/// The deadman's state in one or two words (held while the roll-out blocks motion is "HELD",
/// not "go"; a console without the lease shows no deadman state at all).
pub(super) fn deadman_state(
    owner: &DeadmanOwner,
    shown: Shown,
    motion_permitted: bool,
) -> &'static str {
    match (owner, shown) {
        (DeadmanOwner::Elsewhere(_), _) => "NO CONTROL",
        (DeadmanOwner::EnablingDevice, Shown::Held) => "ENABLED",
        (DeadmanOwner::EnablingDevice, Shown::Stale) => "STALE",
        (DeadmanOwner::EnablingDevice, _) => "RELEASED",
        (_, Shown::Held) if !motion_permitted => "HELD",
        (_, shown) => shown.short(),
    }
}

pub(super) fn deadman_detail(owner: DeadmanOwner, shown: Shown, motion_permitted: bool) -> String {
    match (owner, shown) {
        (DeadmanOwner::Elsewhere(text), _) => text,
        (DeadmanOwner::EnablingDevice, Shown::Held) => "ENABLED on the arm's device".to_owned(),
        (DeadmanOwner::EnablingDevice, Shown::Stale) => Shown::Stale.label().to_owned(),
        (DeadmanOwner::EnablingDevice, _) => "RELEASED on the arm's device".to_owned(),
        // Held is not permission: the roll-out's state may still block motion.
        (_, Shown::Held) if !motion_permitted => {
            "HELD: motion blocked by the roll-out's state".to_owned()
        }
        (_, shown) => shown.label().to_owned(),
    }
}

pub(super) fn deadman_hint(owner: &DeadmanOwner) -> &'static str {
    match owner {
        DeadmanOwner::EnablingDevice => "the console's control is not used",
        DeadmanOwner::Elsewhere(_) => "this console does not hold the control lease",
        DeadmanOwner::ThisConsole => "press and hold, or hold Space or the foot switch",
    }
}

// The banner.

/// The banner for what stops the arm or takes control away, one at a time, the gravest first:
/// its kind (`stop`, `fault`, `control-lost`: a CSS class and `data-kind`, not words), title
/// and detail.
pub(super) fn banner(s: &Summary, operator: bool) -> Option<(&'static str, String, String)> {
    if arm_stopped(s.mode) {
        let (title, detail) = match s.mode {
            Some(RobotMode::EmergencyStop) => (
                "EMERGENCY STOP",
                "the cell's emergency stop is pressed; release it, then acknowledge",
            ),
            Some(RobotMode::ProtectiveStop) => (
                "PROTECTIVE STOP",
                "the arm stopped itself; acknowledge once its cause is gone",
            ),
            _ => (
                "ARM FAULT",
                "the controller faulted; acknowledge once its cause is gone",
            ),
        };
        return Some(("stop", title.to_owned(), detail.to_owned()));
    }
    if let Some(rollout) = s
        .rollout
        .as_ref()
        .filter(|r| r.state == RolloutState::Faulted && r.fault_acknowledged.is_none())
    {
        let reason = rollout.end_reason.clone().unwrap_or_default();
        return Some(("fault", format!("FAULT: {} stopped", rollout.id), reason));
    }
    // The supervisor's fault belongs to the newest roll-out: acknowledged there, it is dealt
    // with.
    let acknowledged = s
        .rollout
        .as_ref()
        .is_some_and(|r| r.fault_acknowledged.is_some());
    if !s.faults.is_empty() && !acknowledged {
        return Some(("fault", "FAULT".to_owned(), s.faults.join("; ")));
    }
    if let (true, ControlState::Lost(reason)) = (operator, &s.control) {
        return Some((
            "control-lost",
            "CONTROL LOST".to_owned(),
            format!("{reason}: the arm holds; reconnecting"),
        ));
    }
    None
}

// Approve.

pub(super) const NOTHING_AWAITS: &str = "Nothing awaits approval";
pub(super) const APPROVE: &str = "APPROVE";
pub(super) const APPROVE_HOW: &str = "press and hold 1 s";

// The foot switch.

pub(super) const FOOT_SWITCH_NONE: &str = "no foot switch set";
pub(super) const FOOT_SWITCH_SET_TITLE: &str =
    "Press this, then the foot switch: the key it types holds the deadman on this console";
pub(super) const FOOT_SWITCH_LEARNING: &str = "press the foot switch…";
pub(super) const FOOT_SWITCH_SET: &str = "Set foot switch";
pub(super) const FOOT_SWITCH_CLEAR: &str = "Clear";

// The roll-out and its controls.

pub(super) const NO_ROLLOUT: &str = "no roll-out";
pub(super) const MUTE_TITLE: &str =
    "Silence the console's alerts for two minutes (they come back by themselves)";
pub(super) const SOUND_ON: &str = "sound on";
pub(super) const NEW_ROLLOUT: &str = "New roll-out";
pub(super) const NEW_ROLLOUT_HOW: &str = "awaits approval";
pub(super) const STOP_TITLE: &str =
    "End the roll-out normally: the arm holds and the recording is kept";
pub(super) const STOP: &str = "Stop";
pub(super) const STOP_HOW: &str = "end normally, keep recording";
pub(super) const ACKNOWLEDGE_TITLE: &str = "Acknowledge the fault (and clear a stop the arm latched, once its cause is gone) with a reason; nothing moves";
pub(super) const ACKNOWLEDGE: &str = "Acknowledge fault";
pub(super) const ACKNOWLEDGE_HOW: &str = "with a reason";
pub(super) const ACKNOWLEDGE_LABEL: &str = "why it is safe to go on";
pub(super) const ACKNOWLEDGE_PLACEHOLDER: &str =
    "Why is it safe to go on? (needed to acknowledge the fault)";
pub(super) const DISMISS_TITLE: &str = "Dismiss this notice (only this one)";
pub(super) const DISMISS_LABEL: &str = "dismiss";

// Abort.

pub(super) const ABORT_TITLE: &str =
    "Stop now: the arm holds and the roll-out ends for good (Escape does the same)";
pub(super) const ABORT: &str = "ABORT";
pub(super) const ABORT_HOW: &str = "stop now, terminal · Esc";

// The picture and the timeline.

pub(super) const STEREO_GROUP: &str = "stereo display";
pub(super) const SIDE_BY_SIDE: &str = "Side by side";
pub(super) const LEFT_EYE: &str = "Left eye";
pub(super) const ANAGLYPH: &str = "Anaglyph";
pub(super) const VIDEO_LABEL: &str = "Picture";
pub(super) const VIDEO_TITLE: &str = "What the stream sends this screen: JPEG keeps each picture whole; H.264 costs the link far less (for remote supervision over a thin link) under the cap chosen, and shows a picture a little softer";
pub(super) const VIDEO_JPEG: &str = "JPEG";
pub(super) const VIDEO_H264_4000: &str = "H.264 · 4 Mbit/s";
pub(super) const VIDEO_H264_1000: &str = "H.264 · 1 Mbit/s";
pub(super) const VIDEO_H264_250: &str = "H.264 · 250 kbit/s";
pub(super) const VIDEO_NO_H264: &str =
    "H.264 is not offered: the server has no encoder or this browser no decoder";
pub(super) const STEREO_LABEL: &str =
    "the endoscope's stereo picture with the predicted trajectory";
pub(super) const NOT_LIVE: &str =
    "Not live: telemetry is older than 0.5 s, or the servo loop has stopped";
pub(super) const TIMELINE_LABEL: &str = "phase timeline of the last three minutes";
pub(super) const MARK_APPROVED: &str = "approved";
pub(super) const MARK_HOLD: &str = "hold";
pub(super) const MARK_FAULT: &str = "fault / abort";
pub(super) const TIMELINE_NOTE: &str = "top: predicted by the gate · beneath: the motion labeller";
pub(super) const ABORT_SENT: &str = "abort sent; waiting for the server";

/// The reason the console gives for an abort.
pub(super) const ABORT_REASON: &str = "aborted at the console";

/// What the console says once the server has answered an abort.
pub(super) fn abort_notice(result: &Result<RolloutStatus, String>) -> String {
    match result {
        Ok(status) if status.state == RolloutState::Aborted => {
            format!(
                "abort acknowledged: roll-out {} is {}",
                status.id,
                state_name(status.state)
            )
        }
        // Ended some other way (completed, faulted) before the abort reached it: it is stopped,
        // but the abort did not stop it, and the operator should not read that it did.
        Ok(status) if status.state.is_terminal() => format!(
            "nothing to abort: roll-out {} had already ended ({})",
            status.id,
            state_name(status.state)
        ),
        Ok(status) => format!(
            "abort not confirmed: roll-out {} is still {}",
            status.id,
            state_name(status.state)
        ),
        Err(error) => format!("abort not confirmed: {error}"),
    }
}

// What the page says of its own requests, and the reasons it gives the server.

pub(super) const CANNOT_APPROVE: &str = "not connected for control: cannot approve";
pub(super) const HIDDEN_GAVE_UP: &str = "the page was hidden: control given up";
pub(super) const NO_RIG: &str = "this server runs no rig";
pub(super) const CREATE_NOTE: &str = "from the OR console";
pub(super) const STOP_REASON: &str = "stopped at the console";

pub(super) fn foot_switch(code: &str) -> String {
    format!("foot switch: {code}")
}

pub(super) fn fault_acknowledged(by: &str, reason: &str) -> String {
    format!("Fault acknowledged by {by}: {reason}")
}

/// The mute button while muted: the time left.
pub(super) fn muted(left_s: u64) -> String {
    format!("MUTED {}:{:02}", left_s / 60, left_s % 60)
}

// The stereo canvas and the timeline.

pub(super) const WAITING_FOR_STREAM: &str = "waiting for the stereo stream";
pub(super) const STALE_VEIL: &str = "STALE: no telemetry for over 0.5 s";
pub(super) const TIMELINE_NOW: &str = "now";

pub(super) fn timeline_start(span_s: f64) -> String {
    format!("−{span_s:.0} s")
}

/// The label beside the predicted trajectory's last point.
pub(super) fn grip(probability: f32) -> String {
    format!("grip {:.0}%", probability * 100.0)
}

// Frames that do not decode.

pub(super) const JPEG_DOES_NOT_DECODE: &str = "its JPEG image does not decode";
pub(super) const NO_IMAGE: &str = "the browser gave no image";

pub(super) fn not_a_video_frame(error: &dyn std::fmt::Display) -> String {
    format!("an H.264 frame from the server is not a stereo video frame: {error}")
}

pub(super) fn h264_does_not_decode(error: &str) -> String {
    format!("the H.264 picture does not decode ({error}); waiting for the next key frame")
}

/// The picture the stream carries, what it costs the link and this screen.
pub(super) fn picture(s: &Summary) -> String {
    let kind = match s.video {
        Some(StreamVideo::H264 { kbps }) => format!("H.264 ≤ {kbps} kbit/s"),
        Some(StreamVideo::Jpeg) => "JPEG".to_owned(),
        None => return String::new(),
    };
    let link = s
        .received_kbps
        .map_or(String::new(), |k| format!(" · {k} kbit/s"));
    let decode = s
        .decode_ms
        .map_or(String::new(), |ms| format!(" · decode {ms:.1} ms"));
    format!("{kind}{link}{decode}")
}

pub(super) fn not_a_stereo_frame(error: &dyn std::fmt::Display) -> String {
    format!("a video frame from the server is not a stereo frame: {error}")
}

pub(super) fn eye_image(eye: &str, error: &str) -> String {
    format!("a video frame's {eye} image: {error}")
}

// Why a socket closed or was refused.

pub(super) const CONTROL_CLOSED: &str = "the control connection closed";

/// What the console found when it asked the server why a socket was refused.
pub(super) enum Refusal {
    Unreachable(String),
    Protocol { server: u32 },
    Token(String),
    NoAnswer(String),
    AtLimit,
}

pub(super) fn refusal(found: &Refusal) -> String {
    match found {
        Refusal::Unreachable(reason) => {
            format!("the server cannot be reached ({reason}); retrying")
        }
        Refusal::Protocol { server } => format!(
            "the server speaks protocol v{server}, this console v{}: reload the page",
            surgmoe_shared::PROTOCOL_VERSION
        ),
        Refusal::Token(reason) => format!("the server refused this console's token: {reason}"),
        Refusal::NoAnswer(reason) => format!("the server did not answer ({reason}); retrying"),
        Refusal::AtLimit => {
            "the server refused the connection (it may be at its connection limit); retrying"
                .to_owned()
        }
    }
}
