//! The live view shared by `/` (operator) and `/supervise`: the stereo canvas with the predicted
//! trajectory, phase probabilities and timeline, the status bar, and — by role and page — Approve,
//! Abort, the deadman and the roll-out controls.
//!
//! High-rate data (30 Hz frames, telemetry, predictions) lands in a non-reactive [`Store`]; the
//! canvases redraw from it on `requestAnimationFrame`, and a 10 Hz tick derives the [`Summary`]
//! signal the DOM shows (STYLE §4). Sockets, timers and listeners are stopped on cleanup, which
//! also releases the deadman.
//!
//! This file holds the state, the heartbeats, the 10 Hz tick, the animation-frame loop and the
//! keys, and lays the page out. The sockets and their reconnection are `connection.rs`; the
//! parts it lays out are components of their own: the stereo picture, the timeline and the
//! phase bars (`view.rs`), Approve, the roll-out's controls and the deadman (`controls.rs`), the
//! notices, the status bar and the lease (`status.rs`); drawing is `draw.rs`, sound `sound.rs`, the page's words `words.rs`.

use std::cell::RefCell;
use std::collections::VecDeque;
use std::rc::Rc;
use std::time::Duration;

use leptos::ev;
use leptos::prelude::*;
use leptos::task::spawn_local;
use surgmoe_shared::message::{
    Abort, Approve, ClientMessage, DeadmanStatus, ErrorCode, PolicyTelemetry, Prediction,
    RecordingTelemetry, RobotMode, Role, ServerMessage, Telemetry, WireMessage as _,
};
use surgmoe_shared::rest::{
    DeadmanKind, RolloutState, RolloutStatus, StartRolloutRequest, StereoSourceKind,
};
use surgmoe_shared::video::{StreamVideo, VIDEO_MAGIC};
use surgmoe_shared::{NUM_PHASES, Phase, StereoFrame, StereoVideoFrame};
use wasm_bindgen::JsCast as _;

use crate::alerts::{Alert, Alerts, Conditions};
use crate::api::{self, Incoming, Socket};
use crate::approval::{Approving, HoldToApprove, approval_text};
use crate::canvas::context;
use crate::deadman::{DeadmanControl, HEARTBEAT_MS, Input, STALE_AFTER_MS, Shown};
use crate::notices::{Notice, Notices, Source};
use crate::palette::{Marker, phase_colour};
use crate::redraw::{Redraw, StereoKey, TimelineKey};

mod connection;
mod controls;
mod draw;
mod sound;
mod status;
mod video;
mod view;
mod words;

use draw::*;
use sound::*;
use words::{mode_name, state_name};

/// Seconds of history the phase timeline shows.
const TIMELINE_S: f64 = 180.0;
/// Telemetry comes several times a second: a longer silence is drawn as a gap, ms.
const TIMELINE_GAP_MS: f64 = 1000.0;

/// Which page the view is on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Page {
    Operator,
    Supervise,
}

/// How the stereo pair is drawn.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum EyeMode {
    SideBySide,
    Left,
    Anaglyph,
}

/// The page's monotonic clock, ms (`performance.now()`: the wall clock can jump, which would
/// make old telemetry look fresh or fresh telemetry stale).
fn now_ms() -> f64 {
    crate::app::monotonic_ms()
}

fn argmax(row: &[f32; NUM_PHASES]) -> u8 {
    Phase::argmax(row).map_or(0, Phase::id)
}

/// The newest of everything, outside the reactive graph.
#[derive(Default)]
struct Store {
    left: Option<web_sys::ImageBitmap>,
    right: Option<web_sys::ImageBitmap>,
    decoding: bool,
    frames_received: u64,
    frames_shown: u64,
    /// Frames that arrived while the previous one was still being decoded.
    frames_skipped: u64,
    telemetry: Option<Telemetry>,
    telemetry_at_ms: Option<f64>,
    prediction: Option<Prediction>,
    prediction_at_ms: Option<f64>,
    /// (time, predicted phase, labelled phase) samples, newest last.
    timeline: VecDeque<(f64, Option<u8>, Option<u8>)>,
    /// (time, event code) of approvals, holds, faults and aborts.
    markers: VecDeque<(f64, String)>,
    stream_open: bool,
    stream_since_ms: Option<f64>,
    /// Why the stream socket cannot connect, when the server refused it (asked over REST).
    stream_refused: Option<String>,
    stream_backoff: crate::reconnect::Backoff,
    control_backoff: crate::reconnect::Backoff,
    control: ControlState,
    notices: Notices,
    /// Which canvases need drawing, and how often they were drawn.
    redraw: Redraw,
    /// The supervisor's words for the phase that waits for approval (its `phase_gate` event).
    gate_message: Option<String>,
    /// (time, frames shown) a second ago, and the rate since.
    rate_mark: Option<(f64, u64)>,
    shown_per_s: Option<u64>,
    /// The newest frame's (index, capture stamp) and when a frame with a new stamp last came.
    last_frame: Option<(u64, u64)>,
    frame_changed_at_ms: Option<f64>,
    /// The picture this console asks for (an index into `video::CHOICES`) and what the server
    /// settled on for the open socket.
    video_choice: usize,
    /// Whether H.264 is offered (the server encodes it, this browser decodes it); `None` until
    /// both are known.
    h264_offered: Option<bool>,
    video: Option<StreamVideo>,
    /// The open socket's H.264 decoder, where it carries H.264.
    h264: Option<video::H264Picture>,
    /// How long the last pictures took from their bytes to bitmaps, ms.
    decode_ms: video::DecodeTimes,
    /// H.264 pictures shown since the stream socket opened.
    h264_shown: u64,
    /// Bytes of pictures received, and (time, bytes) a second ago with the rate since, kbit/s.
    bytes_received: u64,
    bytes_mark: Option<(f64, u64)>,
    received_kbps: Option<u64>,
}

/// The operator's control connection.
#[derive(Debug, Clone, Default, PartialEq)]
enum ControlState {
    #[default]
    None,
    Connecting,
    /// Connected; this connection's session id.
    Holding(String),
    /// Refused: another console holds the lease.
    LeaseHeld(String),
    Lost(String),
}

/// What the DOM shows, derived from the store ten times a second.
#[derive(Debug, Clone, PartialEq, Default)]
struct Summary {
    stream_open: bool,
    stream_refused: Option<String>,
    connected_s: Option<u64>,
    telemetry_age_ms: Option<u64>,
    stale: bool,
    /// The picture is not live although telemetry is: what to say.
    frozen: Option<String>,
    rollout: Option<RolloutStatus>,
    mode: Option<RobotMode>,
    rcm_error_mm: Option<f64>,
    deadman: Option<DeadmanStatus>,
    motion_permitted: bool,
    faults: Vec<String>,
    lease: Option<String>,
    policy: Option<PolicyTelemetry>,
    recording: Option<RecordingTelemetry>,
    missed_deadlines: Option<u64>,
    control: ControlState,
    /// Frames drawn per second on this screen over the last second, and frames skipped so far
    /// (one arrived while the previous was still being decoded).
    client_fps: Option<u64>,
    frames_received: u64,
    frames_skipped: u64,
    /// The picture the stream carries, what it costs the link (kbit/s) and this screen (ms a
    /// picture to decode).
    video: Option<StreamVideo>,
    received_kbps: Option<u64>,
    decode_ms: Option<f64>,
    h264_shown: u64,
    notices: Vec<Notice>,
    gate_message: Option<String>,
}

fn summarize(store: &Store) -> Summary {
    let now = now_ms();
    let age = store.telemetry_at_ms.map(|at| (now - at).max(0.0));
    let t = store.telemetry.as_ref();
    Summary {
        stream_open: store.stream_open,
        stream_refused: store.stream_refused.clone(),
        connected_s: store
            .stream_since_ms
            .filter(|_| store.stream_open)
            .map(|since| ((now - since) / 1000.0) as u64),
        telemetry_age_ms: age.map(|a| (a / 100.0).round() as u64 * 100),
        // Stale when telemetry stops arriving, and also when it arrives but the server says its
        // servo loop has stopped publishing (a hung loop republished looks fresh on arrival).
        stale: age.is_none_or(|a| a > STALE_AFTER_MS)
            || t.and_then(|t| t.timing.as_ref())
                .is_some_and(|t| t.loop_stale),
        frozen: crate::picture::frozen_image(
            now,
            t.and_then(|t| t.timing.as_ref())
                .and_then(|timing| timing.frame_age_ms),
            store.frame_changed_at_ms,
        ),
        rollout: t.and_then(|t| t.rollout.clone()),
        mode: t.map(|t| t.robot.mode),
        rcm_error_mm: t.map(|t| (t.robot.rcm_error_mm * 100.0).round() / 100.0),
        deadman: t.map(|t| t.safety.deadman.clone()),
        motion_permitted: t.is_some_and(|t| t.safety.motion_permitted),
        faults: t.map_or_else(Vec::new, |t| {
            t.safety.faults.iter().map(|f| f.message.clone()).collect()
        }),
        lease: t.and_then(|t| t.safety.control_lease.clone()),
        policy: t.and_then(|t| t.policy.clone()).map(|mut p| {
            // Rounded: the DOM changes at human speed.
            p.latency_ms = p.latency_ms.round();
            p.rate_hz = p.rate_hz.round();
            p.gripper_prob = (p.gripper_prob * 100.0).round() / 100.0;
            if let Some(probs) = p.phase_probs.as_mut() {
                probs
                    .iter_mut()
                    .for_each(|v| *v = (*v * 100.0).round() / 100.0);
            }
            p.frame_index = 0;
            p
        }),
        recording: t.and_then(|t| t.recording.clone()),
        missed_deadlines: t
            .and_then(|t| t.timing.as_ref())
            .map(|t| t.missed_deadlines),
        control: store.control.clone(),
        client_fps: store.shown_per_s,
        frames_received: store.frames_received,
        frames_skipped: store.frames_skipped,
        video: store.video.filter(|_| store.stream_open),
        received_kbps: store.received_kbps,
        decode_ms: store.decode_ms.mean().map(|ms| (ms * 10.0).round() / 10.0),
        h264_shown: store.h264_shown,
        notices: store.notices.items().to_vec(),
        gate_message: store.gate_message.clone(),
    }
}

type Shared = Rc<RefCell<Store>>;

fn on_stream_message(store: &Shared, incoming: Incoming) {
    match incoming {
        Incoming::Binary(bytes) => on_frame(store, bytes),
        Incoming::Text(text) => match ServerMessage::decode(&text) {
            Ok(ServerMessage::Telemetry(telemetry)) => {
                let mut s = store.borrow_mut();
                let now = now_ms();
                let predicted = telemetry
                    .policy
                    .as_ref()
                    .and_then(|p| p.phase)
                    .map(Phase::id);
                let labelled = telemetry.labelled_phase.map(Phase::id);
                if predicted.is_some() || labelled.is_some() {
                    s.timeline.push_back((now, predicted, labelled));
                }
                while s
                    .timeline
                    .front()
                    .is_some_and(|(t, _, _)| now - t > TIMELINE_S * 1e3)
                {
                    s.timeline.pop_front();
                }
                s.telemetry = Some(*telemetry);
                s.telemetry_at_ms = Some(now);
            }
            Ok(ServerMessage::Prediction(prediction)) => {
                let mut s = store.borrow_mut();
                s.prediction = Some(prediction);
                s.prediction_at_ms = Some(now_ms());
            }
            Ok(ServerMessage::SupervisorEvent(event)) => {
                let mut s = store.borrow_mut();
                let now = now_ms();
                if event.code == "phase_gate" {
                    s.gate_message = Some(event.message.clone());
                }
                if matches!(
                    event.code.as_str(),
                    "approved" | "aborted" | "stopped" | "finished"
                ) || event.to == RolloutState::Held
                    || event.to == RolloutState::Faulted
                {
                    let code = if event.to == RolloutState::Faulted {
                        "fault".to_owned()
                    } else if event.to == RolloutState::Held {
                        "hold".to_owned()
                    } else {
                        event.code.clone()
                    };
                    s.markers.push_back((now, code));
                }
                while s
                    .markers
                    .front()
                    .is_some_and(|(t, _)| now - t > TIMELINE_S * 1e3)
                {
                    s.markers.pop_front();
                }
            }
            _ => {}
        },
        Incoming::Closed { .. } => {
            let mut s = store.borrow_mut();
            s.stream_open = false;
            s.stream_since_ms = None;
        }
    }
}

fn on_frame(store: &Shared, bytes: Vec<u8>) {
    if bytes.starts_with(&VIDEO_MAGIC) {
        on_video(store, &bytes);
        return;
    }
    {
        let mut s = store.borrow_mut();
        s.frames_received += 1;
        s.bytes_received += bytes.len() as u64;
        // A frame counts as new when its capture stamp moves (a server re-sending the same
        // capture is a frozen picture too).
        if let Ok(frame) = StereoFrame::decode(&bytes) {
            note_capture(&mut s, frame.frame_index, frame.timestamp_us);
        }
        if s.decoding {
            s.frames_skipped += 1;
            return;
        }
        s.decoding = true;
    }
    let store = Rc::clone(store);
    spawn_local(async move {
        let started = now_ms();
        let decoded = decode_pair(&bytes).await;
        let mut s = store.borrow_mut();
        s.decoding = false;
        if decoded.is_ok() {
            s.decode_ms.push(now_ms() - started);
        }
        match decoded {
            Ok((left, right)) => {
                // A replaced bitmap's memory is given back now, not when the collector runs.
                for old in [s.left.replace(left), s.right.replace(right)]
                    .into_iter()
                    .flatten()
                {
                    old.close();
                }
                s.frames_shown += 1;
                // The picture decodes again: what was said about it is over.
                s.notices.clear(Source::Frames);
            }
            // On screen, counted: a picture that stops updating says why.
            Err(error) => s.notices.show(Source::Frames, error),
        }
    });
}

/// Closes the stream socket and opens a new one (a new choice of picture): what the old one
/// showed and measured is forgotten, so nothing of it passes for the new picture.
fn reopen_stream(store: &Shared, sockets: &Sockets, open_stream: &Rc<dyn Fn()>) {
    {
        let mut s = store.borrow_mut();
        s.stream_open = false;
        s.video = None;
        s.h264 = None;
        s.h264_shown = 0;
        s.decode_ms = video::DecodeTimes::default();
        s.bytes_mark = None;
        s.received_kbps = None;
        s.rate_mark = None;
        s.shown_per_s = None;
        for old in [s.left.take(), s.right.take()].into_iter().flatten() {
            old.close();
        }
    }
    sockets.borrow_mut().0 = None;
    open_stream();
}

/// The capture stamp of a frame that came: the picture is live while it moves.
fn note_capture(s: &mut Store, index: u64, stamp: u64) {
    if s.last_frame.is_none_or(|(_, last)| last != stamp) {
        s.frame_changed_at_ms = Some(now_ms());
    }
    s.last_frame = Some((index, stamp));
}

/// An H.264 access unit: checked, then decoded (every one: a skipped access unit would break
/// the pictures after it).
fn on_video(store: &Shared, bytes: &[u8]) {
    let mut s = store.borrow_mut();
    s.frames_received += 1;
    s.bytes_received += bytes.len() as u64;
    let frame = match StereoVideoFrame::decode(bytes) {
        Ok(frame) => frame,
        Err(error) => {
            s.notices
                .show(Source::Frames, words::not_a_video_frame(&error));
            return;
        }
    };
    if s.h264.is_none() {
        s.h264 = Some(video::H264Picture::new(store));
    }
    match s.h264.as_mut().map(|picture| picture.feed(&frame)) {
        Some(Ok(true)) => {}
        Some(Ok(false)) | None => s.frames_skipped += 1,
        Some(Err(error)) => s.notices.show(Source::Frames, error),
    }
}

/// The roll-out state's CSS class (not words).
fn state_class(state: Option<RolloutState>) -> &'static str {
    match state {
        Some(RolloutState::Running) => "running",
        Some(RolloutState::Held | RolloutState::AwaitingApproval) => "waiting",
        Some(RolloutState::Faulted | RolloutState::Aborted) => "ended-bad",
        Some(_) => "ended",
        None => "none",
    }
}

/// The arm latched a stop that only an acknowledge clears.
fn arm_stopped(mode: Option<RobotMode>) -> bool {
    matches!(
        mode,
        Some(RobotMode::Fault | RobotMode::ProtectiveStop | RobotMode::EmergencyStop)
    )
}

/// The live view; `role` is the signed-in user's.
#[component]
pub fn LiveView(page: Page, role: Role, token: String) -> impl IntoView {
    let store: Shared = Rc::new(RefCell::new(Store {
        video_choice: video::remembered_choice(),
        ..Store::default()
    }));
    let summary = RwSignal::new(Summary::default());
    let eye_mode = RwSignal::new(EyeMode::SideBySide);
    // The picture: this browser's choice, and whether H.264 is offered (the server encodes it
    // and this browser decodes it).
    let video_choice = RwSignal::new(store.borrow().video_choice);
    let h264_offered = RwSignal::new(None::<bool>);
    let operator = page == Page::Operator && role == Role::Operator;
    let can_abort = matches!(role, Role::Operator | Role::Supervisor);
    let store_sv = StoredValue::new_local(Rc::clone(&store));
    let control = StoredValue::new_local(Rc::new(RefCell::new(DeadmanControl::default())));
    let sockets = StoredValue::new_local(Rc::new(RefCell::new((None::<Socket>, None::<Socket>))));
    let alive = StoredValue::new_local(Rc::new(std::cell::Cell::new(true)));
    let next_request = StoredValue::new_local(Rc::new(std::cell::Cell::new(1u64)));
    let source = RwSignal::new(None::<StereoSourceKind>);
    // Sounds, Approve's hold, and what the page shows of both.
    let alerts = StoredValue::new_local(Rc::new(RefCell::new(Alerts::default())));
    let audio = StoredValue::new_local(Rc::new(RefCell::new(None::<web_sys::AudioContext>)));
    let approval = StoredValue::new_local(Rc::new(RefCell::new(HoldToApprove::default())));
    let approve_progress = RwSignal::new(0.0f64);
    let approve_enabled = RwSignal::new(false);
    let mute_left_s = RwSignal::new(0u64);
    let sounded = RwSignal::new(String::new());
    // The faulted roll-out this console acknowledged: its alarm stops.
    let acknowledged = RwSignal::new(None::<String>);
    let deadman_kind = RwSignal::new(None::<DeadmanKind>);
    connection::ask_what_the_server_runs(alive.get_value(), source, deadman_kind, h264_offered);

    // The stream socket, reopened a second after it closes.
    let open_stream = connection::stream_opener(
        Rc::clone(&store),
        token.clone(),
        sockets.get_value(),
        alive.get_value(),
        h264_offered,
    );
    open_stream();
    // A new choice of picture is a new stream socket, opened now.
    let choose_video = {
        let store = Rc::clone(&store);
        let sockets = sockets.get_value();
        let open_stream = Rc::clone(&open_stream);
        move |index: usize, remember: bool| {
            if index >= video::CHOICES.len() || index == store.borrow().video_choice {
                return;
            }
            if remember {
                video::remember_choice(index);
            }
            video_choice.set(index);
            store.borrow_mut().video_choice = index;
            reopen_stream(&store, &sockets, &open_stream);
        }
    };
    // Until the server and this browser are known to serve H.264, the stream opens with JPEG;
    // then a remembered H.264 choice is opened as chosen, or falls back to JPEG (and says so in
    // the menu) where either cannot serve it.
    Effect::new({
        let choose_video = choose_video.clone();
        let store = Rc::clone(&store);
        let sockets = sockets.get_value();
        let open_stream = Rc::clone(&open_stream);
        move |_| {
            let offered = h264_offered.get();
            store.borrow_mut().h264_offered = offered;
            match offered {
                // Shown as JPEG here, still remembered for a server that serves it.
                Some(false) if video_choice.get_untracked() != 0 => choose_video(0, false),
                Some(true) if video_choice.get_untracked() != 0 => {
                    // The socket opened before this was known carries JPEG: open it again.
                    reopen_stream(&store, &sockets, &open_stream);
                }
                _ => {}
            }
        }
    });

    // The control socket (operator page only), likewise reopened.
    let open_control = connection::control_opener(
        operator,
        Rc::clone(&store),
        token.clone(),
        sockets.get_value(),
        control.get_value(),
        approval.get_value(),
        alive.get_value(),
    );
    open_control();

    // Heartbeats while the page is open (held or not: silence is itself a release).
    let heartbeat = {
        let sockets = sockets.get_value();
        let control = control.get_value();
        set_interval_with_handle(
            move || {
                let sockets = sockets.borrow();
                if let Some(socket) = sockets.1.as_ref().filter(|s| s.is_open()) {
                    let beat = control.borrow_mut().heartbeat();
                    socket.send(&ClientMessage::Deadman(beat).encode());
                }
            },
            Duration::from_millis(u64::from(HEARTBEAT_MS)),
        )
        .ok()
    };

    // The 10 Hz tick: the summary, and reconnection of closed sockets.
    let tick = {
        let store = Rc::clone(&store);
        let sockets = sockets.get_value();
        let open_stream = Rc::clone(&open_stream);
        let open_control = Rc::clone(&open_control);
        let lease_retry = Rc::new(RefCell::new(crate::reconnect::Every::new(1000.0)));
        set_interval_with_handle(
            move || {
                {
                    let mut s = store.borrow_mut();
                    let now = now_ms();
                    match s.rate_mark {
                        Some((at, shown)) if now - at >= 1000.0 => {
                            s.shown_per_s = Some(
                                ((s.frames_shown - shown) as f64 * 1000.0 / (now - at)).round()
                                    as u64,
                            );
                            s.rate_mark = Some((now, s.frames_shown));
                        }
                        None => s.rate_mark = Some((now, s.frames_shown)),
                        _ => {}
                    }
                    match s.bytes_mark {
                        Some((at, bytes)) if now - at >= 1000.0 => {
                            s.received_kbps = Some(
                                ((s.bytes_received - bytes) as f64 * 8.0 / (now - at)).round()
                                    as u64,
                            );
                            s.bytes_mark = Some((now, s.bytes_received));
                        }
                        None => s.bytes_mark = Some((now, s.bytes_received)),
                        _ => {}
                    }
                }
                let next = summarize(&store.borrow());
                let now = now_ms();
                let rollout = next.rollout.as_ref();
                let conditions = Conditions {
                    awaiting_approval: rollout
                        .is_some_and(|r| r.state == RolloutState::AwaitingApproval),
                    fault_or_stop: arm_stopped(next.mode)
                        || rollout.is_some_and(|r| {
                            r.state == RolloutState::Faulted
                                && r.fault_acknowledged.is_none()
                                && acknowledged.get_untracked().as_deref() != Some(r.id.as_str())
                        }),
                    stale: next.stale,
                    control_lost: operator && matches!(next.control, ControlState::Lost(_)),
                };
                let due = alerts.with_value(|a| a.borrow_mut().update(now, conditions));
                if let Some(alert) = due {
                    audio.with_value(|audio| play(audio, alert));
                }
                alerts.with_value(|a| {
                    let a = a.borrow();
                    mute_left_s.set(a.mute_left_s(now));
                    let counts = Alert::ALL
                        .iter()
                        .map(|alert| format!("{}:{}", alert.code(), a.sounded[*alert as usize]))
                        .collect::<Vec<_>>()
                        .join(",");
                    if sounded.get_untracked() != counts {
                        sounded.set(counts);
                    }
                });
                // Approve stands for the request that waits now, and only for it.
                approval.with_value(|a| {
                    let mut a = a.borrow_mut();
                    a.offer(rollout.and_then(|r| {
                        let pending = r.pending_approval.as_ref()?;
                        (r.state == RolloutState::AwaitingApproval)
                            .then(|| (r.id.clone(), pending.approval_id))
                    }));
                    let enabled = a.enabled(now);
                    if approve_enabled.get_untracked() != enabled {
                        approve_enabled.set(enabled);
                    }
                });
                if summary.get_untracked() != next {
                    summary.set(next);
                }
                let (stream_due, control_due) =
                    connection::reconnect_due(&store, &sockets, &lease_retry);
                if stream_due {
                    open_stream();
                }
                if control_due {
                    open_control();
                }
            },
            Duration::from_millis(100),
        )
        .ok()
    };

    // Approve's hold, advanced every animation frame while pressed: one approval when it
    // completes, for the request it stood for.
    let send_approval = move |rollout_id: String, approval_id: u32| {
        let id = next_request.with_value(|n| {
            let id = n.get();
            n.set(id + 1);
            id
        });
        let message = ClientMessage::Approve(Approve {
            request_id: id,
            rollout_id,
            approval_id,
        });
        let sent = sockets.with_value(|s| {
            s.borrow()
                .1
                .as_ref()
                .is_some_and(|s| s.send(&message.encode()))
        });
        if !sent {
            approval.with_value(|a| a.borrow_mut().answered());
            store_sv.with_value(|s| {
                s.borrow_mut()
                    .notices
                    .show(Source::Control, words::CANNOT_APPROVE);
            });
        }
    };
    let approval_frame: Rc<dyn Fn()> = Rc::new(move || {
        let Some(control) = approval.try_get_value() else {
            return;
        };
        let now = now_ms();
        let (progress, due) = {
            let mut control = control.borrow_mut();
            let due = control.tick(now);
            (control.progress(now), due)
        };
        if (approve_progress.get_untracked() - progress).abs() > 0.005
            || (progress == 0.0 && approve_progress.get_untracked() != 0.0)
        {
            approve_progress.set(progress);
        }
        if let Some((rollout_id, approval_id)) = due {
            approve_enabled.set(false);
            send_approval(rollout_id, approval_id);
        }
    });

    // Drawing on animation frames.
    let stereo_ref = NodeRef::<leptos::html::Canvas>::new();
    let timeline_ref = NodeRef::<leptos::html::Canvas>::new();
    {
        let store = Rc::clone(&store);
        let alive = alive.get_value();
        fn schedule(
            store: Shared,
            alive: Rc<std::cell::Cell<bool>>,
            stereo: NodeRef<leptos::html::Canvas>,
            timeline: NodeRef<leptos::html::Canvas>,
            mode: RwSignal<EyeMode>,
            on_frame: Rc<dyn Fn()>,
        ) {
            request_animation_frame(move || {
                if !alive.get() {
                    return;
                }
                let mut s = store.borrow_mut();
                let mut redraw = std::mem::take(&mut s.redraw);
                if let Some(canvas) = stereo.get_untracked() {
                    let mode = mode.get_untracked();
                    if redraw.stereo_due(stereo_key(&s, mode, &canvas)) {
                        let points = draw_stereo(&canvas, &s, mode);
                        let _ =
                            canvas.set_attribute("data-draws", &redraw.stereo_draws.to_string());
                        // What is drawn over the picture, for whoever checks it (the tests).
                        let _ = canvas.set_attribute("data-overlay-points", &points.to_string());
                    }
                }
                if let Some(canvas) = timeline.get_untracked() {
                    let key = TimelineKey {
                        samples: s.timeline.len(),
                        newest_at_ms: s.timeline.back().map(|(t, _, _)| t.to_bits()),
                        markers: s.markers.len(),
                        newest_marker_at_ms: s.markers.back().map(|(t, _)| t.to_bits()),
                    };
                    // One pixel of the timeline spans this long: scrolling it by less is not seen.
                    let scroll_ms = TIMELINE_S * 1e3 / f64::from(canvas.width().max(1));
                    if redraw.timeline_due(key, now_ms(), scroll_ms) {
                        draw_timeline(&canvas, &s);
                        let _ =
                            canvas.set_attribute("data-draws", &redraw.timeline_draws.to_string());
                    }
                }
                s.redraw = redraw;
                drop(s);
                on_frame();
                schedule(store, alive, stereo, timeline, mode, on_frame);
            });
        }
        schedule(
            store,
            alive,
            stereo_ref,
            timeline_ref,
            eye_mode,
            Rc::clone(&approval_frame),
        );
    }

    // The deadman's release paths that are not on the control itself.
    // An edge goes out at once; heartbeats fill the time between edges.
    let press = move |input: Input| {
        control.with_value(|c| {
            let changed = c.borrow_mut().apply(input);
            if changed {
                send_heartbeat_now(sockets, c);
            }
        });
    };
    let foot_switch = RwSignal::new(api::stored_foot_switch_key());
    let learning_foot_switch = RwSignal::new(false);
    let listeners = if operator {
        let (p1, p2, p3, p4) = (press, press, press, press);
        let abort_token = token.clone();
        vec![
            window_event_listener(ev::blur, move |_| p1(Input::Blur)),
            window_event_listener(ev::visibilitychange, move |_| {
                if page_hidden() {
                    p2(Input::Hidden);
                    // A hidden page gives the control lease up (the release went out first);
                    // it asks again when it is shown.
                    sockets.with_value(|s| s.borrow_mut().1 = None);
                    store_sv.with_value(|s| {
                        s.borrow_mut().control = ControlState::Lost(words::HIDDEN_GAVE_UP.into());
                    });
                }
            }),
            window_event_listener(ev::keydown, move |event: web_sys::KeyboardEvent| {
                if event.key() == "Escape" {
                    // Wherever focus is, a text field too; a held key's repeats are not more
                    // aborts.
                    learning_foot_switch.set(false);
                    if !event.repeat() {
                        abort_now(sockets, store_sv, &abort_token);
                    }
                    return;
                }
                if typing(&event) {
                    return;
                }
                let code = event.code();
                if learning_foot_switch.get_untracked() {
                    // The next key (not Space, not Escape) is the foot switch's.
                    event.prevent_default();
                    if code != "Space" && !code.is_empty() && !event.repeat() {
                        api::store_foot_switch_key(Some(&code));
                        foot_switch.set(Some(code));
                        learning_foot_switch.set(false);
                    }
                } else if code == "Space" {
                    event.prevent_default();
                    p3(Input::KeyDown {
                        repeat: event.repeat(),
                    });
                } else if foot_switch.get_untracked().as_deref() == Some(code.as_str()) {
                    event.prevent_default();
                    p3(Input::FootDown {
                        repeat: event.repeat(),
                    });
                }
            }),
            window_event_listener(ev::keyup, move |event: web_sys::KeyboardEvent| {
                let code = event.code();
                if code == "Space" {
                    p4(Input::KeyUp);
                } else if foot_switch.get_untracked().as_deref() == Some(code.as_str()) {
                    p4(Input::FootUp);
                }
            }),
        ]
    } else if can_abort {
        let token = token.clone();
        vec![window_event_listener(
            ev::keydown,
            move |event: web_sys::KeyboardEvent| {
                if event.key() == "Escape" && !event.repeat() {
                    abort_now(sockets, store_sv, &token);
                }
            },
        )]
    } else {
        Vec::new()
    };
    // Browsers start sound only after a gesture on the page: the first press or key opens it.
    let mut listeners = listeners;
    for kind in ["pointerdown", "keydown"] {
        let audio = audio.get_value();
        listeners.push(window_event_listener_untyped(kind, move |_| {
            unlock_audio(&audio)
        }));
    }

    on_cleanup(move || {
        alive.with_value(|a| a.set(false));
        control.with_value(|c| {
            c.borrow_mut().apply(Input::SocketClosed);
        });
        if let Some(h) = heartbeat {
            h.clear();
        }
        if let Some(h) = tick {
            h.clear();
        }
        for listener in listeners {
            listener.remove();
        }
        sockets.with_value(|s| {
            let mut s = s.borrow_mut();
            s.0 = None;
            s.1 = None;
        });
    });

    let abort_token = token.clone();
    let abort_click = move |_| abort_now(sockets, store_sv, &abort_token);
    let create = {
        let token = token.clone();
        move |_| {
            let Some(source) = source.get_untracked() else {
                store_sv.with_value(|s| {
                    s.borrow_mut().notices.show(Source::Rig, words::NO_RIG);
                });
                return;
            };
            let store = store_sv.get_value();
            let token = token.clone();
            spawn_local(async move {
                let request = StartRolloutRequest {
                    source,
                    policy: None,
                    max_duration_s: None,
                    note: Some(words::CREATE_NOTE.into()),
                };
                let result = api::create_rollout(&token, &request).await;
                store
                    .borrow_mut()
                    .notices
                    .show_result(Source::Request, &result);
            });
        }
    };
    let stop = {
        let token = token.clone();
        move |_| {
            let Some(rollout) = summary.get_untracked().rollout else {
                return;
            };
            let store = store_sv.get_value();
            let token = token.clone();
            spawn_local(async move {
                let result = api::stop_rollout(&token, &rollout.id, words::STOP_REASON).await;
                store
                    .borrow_mut()
                    .notices
                    .show_result(Source::Request, &result);
            });
        }
    };
    // A fault is acknowledged with the operator's reason (audited), before the next roll-out.
    let acknowledge_reason = RwSignal::new(String::new());
    let acknowledge = {
        let token = token.clone();
        move |_| {
            let reason = acknowledge_reason.get_untracked().trim().to_owned();
            if reason.is_empty() {
                return;
            }
            let store = store_sv.get_value();
            let token = token.clone();
            spawn_local(async move {
                let result = api::acknowledge_fault(&token, &reason).await;
                if result.is_ok() {
                    acknowledge_reason.set(String::new());
                    // Its alarm stops; the next roll-out starts afresh.
                    acknowledged.set(summary.get_untracked().rollout.map(|r| r.id));
                }
                store
                    .borrow_mut()
                    .notices
                    .show_result(Source::Request, &result);
            });
        }
    };
    // A faulted roll-out, or a stop the arm latched, and nothing in progress.
    let needs_acknowledge = move || {
        let s = summary.get();
        let ended = s.rollout.as_ref().is_none_or(|r| r.state.is_terminal());
        ended
            && (arm_stopped(s.mode)
                || s.rollout.as_ref().is_some_and(|r| {
                    r.state == RolloutState::Faulted && r.fault_acknowledged.is_none()
                }))
    };
    let notices = Memo::new(move |_| summary.get().notices);
    // Who acknowledged the last roll-out's fault and why, as the server recorded it (every
    // console shows it, not only the one that sent it).
    let fault_acknowledged = move || {
        summary.get().rollout.and_then(|r| {
            r.fault_acknowledged
                .map(|a| words::fault_acknowledged(&a.by, &a.reason))
        })
    };

    let state = move || summary.get().rollout.map(|r| r.state);
    // What Approve approves, in full; `None` while nothing awaits.
    let approve_prompt = move || {
        let s = summary.get();
        let rollout = s.rollout?;
        (rollout.state == RolloutState::AwaitingApproval).then(|| {
            let phase = rollout.pending_approval.as_ref().and_then(|p| p.phase);
            let approving = if phase.is_none() && rollout.approved_at_ms.is_none() {
                Approving::Start
            } else {
                Approving::Transition {
                    phase: phase.or_else(|| s.policy.as_ref().and_then(|p| p.phase)),
                    gate: s.gate_message.as_deref(),
                }
            };
            approval_text(source.get(), &rollout.policy, &rollout.id, approving)
        })
    };
    // The banner for what stops the arm or takes control away: one at a time, the gravest.
    let banner = move || words::banner(&summary.get(), operator);

    // Approve's hold: pointer, touch or Enter held on the button; anything that ends the hold
    // before the second is up voids it.
    let mute_click = move |_| {
        let now = now_ms();
        alerts.with_value(|a| {
            let mut a = a.borrow_mut();
            a.toggle_mute(now);
            mute_left_s.set(a.mute_left_s(now));
        });
    };

    view! {
        <div class="live" class:stale=move || summary.get().stale>
            <section class="viewer">
                {operator.then(|| view! {
                    <controls::ApprovalPanel prompt=Signal::derive(approve_prompt)
                        enabled=approve_enabled progress=approve_progress approval=approval/>
                })}
                {move || banner().map(|(kind, title, detail)| view! {
                    <p id="banner" class=format!("banner {kind}") role="alert" data-kind=kind>
                        {title}<small>{detail}</small>
                    </p>
                })}
                <view::StereoView eye_mode=eye_mode stereo_ref=stereo_ref summary=summary
                    video_choice=video_choice h264_offered=h264_offered choose_video=choose_video/>
                <view::TimelineView timeline_ref=timeline_ref/>
                <div class="below-view">
                // For reading and set-up, not operation: beside the picture, so the controls
                // column holds only what is operated and fits 1280 x 800 above Abort.
                {operator.then(|| view! {
                    <p class="foot-switch">
                        <span id="foot-switch-key">{move || match foot_switch.get() {
                            Some(code) => words::foot_switch(&code),
                            None => words::FOOT_SWITCH_NONE.to_owned(),
                        }}</span>
                        <button id="foot-switch-set"
                            title=words::FOOT_SWITCH_SET_TITLE
                            on:click=move |_| learning_foot_switch.set(true)>
                            {move || if learning_foot_switch.get() { words::FOOT_SWITCH_LEARNING } else { words::FOOT_SWITCH_SET }}
                        </button>
                        <button id="foot-switch-clear"
                            disabled=move || foot_switch.get().is_none()
                            on:click=move |_| {
                                api::store_foot_switch_key(None);
                                foot_switch.set(None);
                            }>{words::FOOT_SWITCH_CLEAR}</button>
                    </p>
                })}
                <view::PhaseBars summary=summary/>
                </div>
            </section>
            <aside class="controls">
                <div id="rollout-state" role="status" aria-live="polite"
                    class=move || format!("rollout-state {}", state_class(state()))>
                    // Lines break between words only ("NO / ROLL-OUT", never "ROLL- / OUT").
                    {move || {
                        let name = state().map_or(words::NO_ROLLOUT, state_name);
                        let words: Vec<_> = name.split(' ').collect();
                        let last = words.len().saturating_sub(1);
                        words.into_iter().enumerate().map(|(i, word)| view! {
                            <span class="word">{word}</span>{(i < last).then_some(" ")}
                        }).collect_view()
                    }}
                </div>
                <div class="rollout-id">
                    <span>{move || summary.get().rollout.map(|r| r.id).unwrap_or_default()}</span>
                    <button id="mute" class="mute"
                        aria-pressed=move || (mute_left_s.get() > 0).to_string()
                        data-sounded=move || sounded.get()
                        title=words::MUTE_TITLE
                        on:click=mute_click>
                        {move || match mute_left_s.get() {
                            0 => words::SOUND_ON.to_owned(),
                            left => words::muted(left),
                        }}
                    </button>
                </div>
                // Starting, stopping and acknowledging come first, so they are on screen at
                // 1280 x 800 without scrolling; the phase bars below them are for reading.
                <controls::RolloutControls operator=operator state=Signal::derive(state)
                    on_create=Callback::new(create) on_stop=Callback::new(stop)
                    on_acknowledge=Callback::new(acknowledge)
                    needs_acknowledge=Signal::derive(needs_acknowledge)
                    reason=acknowledge_reason
                    acknowledged_by=Signal::derive(fault_acknowledged)/>
                <status::NoticeList notices=notices store=store_sv/>
                {operator.then(|| view! { <controls::DeadmanButton summary=summary control=control on_input=Callback::new(press)/> })}
                <status::Lease operator=operator summary=summary/>
            </aside>
            // Fixed to the window: never scrolls, never moves, whatever the page shows.
            {can_abort.then(|| view! {
                <button id="abort" class="abort" on:click=abort_click.clone()
                    title=words::ABORT_TITLE>
                    {words::ABORT}<small>{words::ABORT_HOW}</small>
                </button>
            })}
            <status::StatusBar summary=summary deadman_kind=deadman_kind source=source/>
        </div>
    }
}

/// Whose deadman the console's control stands for.
#[derive(Debug, Clone, PartialEq)]
enum DeadmanOwner {
    /// This console holds the control lease: its own control.
    ThisConsole,
    /// The arm's three-position enabling device (the console's control is not used).
    EnablingDevice,
    /// Another console holds the lease, or none yet: what to say instead of a state.
    Elsewhere(String),
}

impl DeadmanOwner {
    fn code(&self) -> &'static str {
        match self {
            DeadmanOwner::ThisConsole => "this_console",
            DeadmanOwner::EnablingDevice => "enabling_device",
            DeadmanOwner::Elsewhere(_) => "elsewhere",
        }
    }
}

fn page_hidden() -> bool {
    web_sys::window()
        .and_then(|w| w.document())
        .is_some_and(|d| d.hidden())
}

/// A key typed into a text field is not a console shortcut.
fn typing(event: &web_sys::KeyboardEvent) -> bool {
    event
        .target()
        .and_then(|t| t.dyn_into::<web_sys::Element>().ok())
        .is_some_and(|e| matches!(e.tag_name().as_str(), "INPUT" | "TEXTAREA"))
}

type Sockets = Rc<RefCell<(Option<Socket>, Option<Socket>)>>;

/// Sends a heartbeat now (an edge of the deadman), when the control socket is open.
fn send_heartbeat_now(
    sockets: StoredValue<Sockets, LocalStorage>,
    control: &Rc<RefCell<DeadmanControl>>,
) {
    let Some(sockets) = sockets.try_get_value() else {
        return;
    };
    let sockets = sockets.borrow();
    if let Some(socket) = sockets.1.as_ref().filter(|s| s.is_open()) {
        let beat = control.borrow_mut().heartbeat();
        socket.send(&ClientMessage::Deadman(beat).encode());
    }
}

/// Abort at once over both paths: the control socket (when open) and REST's
/// `/api/rollouts/current/abort` (a socket the server no longer reads must not swallow it). The
/// console says "abort acknowledged" only when the server answers that the roll-out is aborted
/// ("nothing to abort" when it had ended another way).
fn abort_now(
    sockets: StoredValue<Sockets, LocalStorage>,
    store: StoredValue<Shared, LocalStorage>,
    token: &str,
) {
    let (Some(sockets), Some(store)) = (sockets.try_get_value(), store.try_get_value()) else {
        return;
    };
    let message = ClientMessage::Abort(Abort {
        request_id: 0,
        // No id: the server aborts whatever is live, so a stale id cannot refuse it.
        rollout_id: None,
        reason: words::ABORT_REASON.into(),
    });
    if let Some(socket) = sockets.borrow().1.as_ref() {
        socket.send(&message.encode());
    }
    store
        .borrow_mut()
        .notices
        .show(Source::Abort, words::ABORT_SENT);
    let token = token.to_owned();
    spawn_local(async move {
        let result = api::abort_current(&token, words::ABORT_REASON).await;
        store
            .borrow_mut()
            .notices
            .show(Source::Abort, words::abort_notice(&result));
    });
}
