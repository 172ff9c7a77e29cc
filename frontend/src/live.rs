//! The live view shared by `/` (operator) and `/supervise`: the stereo canvas with the predicted
//! trajectory, phase probabilities and timeline, the status bar, and — by role and page — Approve,
//! Abort, the deadman and the roll-out controls.
//!
//! High-rate data (30 Hz frames, telemetry, predictions) lands in a non-reactive [`Store`]; the
//! canvases redraw from it on `requestAnimationFrame`, and a 10 Hz tick derives the [`Summary`]
//! signal the DOM shows (STYLE §4). Sockets, timers and listeners are stopped on cleanup, which
//! also releases the deadman.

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
use surgmoe_shared::{NUM_PHASES, Phase, StereoFrame};
use wasm_bindgen::JsCast as _;

use crate::api::{self, Incoming, Socket};
use crate::deadman::{DeadmanControl, HEARTBEAT_MS, Input, STALE_AFTER_MS, Shown};

/// Seconds of history the phase timeline shows.
const TIMELINE_S: f64 = 180.0;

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

pub fn phase_colour(phase: u8) -> &'static str {
    match phase {
        0 => "#8b98a5",
        1 => "#58a6ff",
        2 => "#d29922",
        3 => "#bc8cff",
        _ => "#3fb950",
    }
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
    /// (time, predicted phase, labelled phase) samples, newest last.
    timeline: VecDeque<(f64, Option<u8>, Option<u8>)>,
    /// (time, event code) of approvals, holds, faults and aborts.
    markers: VecDeque<(f64, String)>,
    stream_open: bool,
    stream_since_ms: Option<f64>,
    control: ControlState,
    notice: Option<String>,
    /// The supervisor's words for the phase that waits for approval (its `phase_gate` event).
    gate_message: Option<String>,
    /// (time, frames shown) a second ago, and the rate since.
    rate_mark: Option<(f64, u64)>,
    shown_per_s: Option<u64>,
    /// The newest frame's (index, capture stamp) and when a frame with a new stamp last came.
    last_frame: Option<(u64, u64)>,
    frame_changed_at_ms: Option<f64>,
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
    notice: Option<String>,
    gate_message: Option<String>,
}

fn summarize(store: &Store) -> Summary {
    let now = now_ms();
    let age = store.telemetry_at_ms.map(|at| (now - at).max(0.0));
    let t = store.telemetry.as_ref();
    Summary {
        stream_open: store.stream_open,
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
        notice: store.notice.clone(),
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
                store.borrow_mut().prediction = Some(prediction);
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
    {
        let mut s = store.borrow_mut();
        s.frames_received += 1;
        // A frame counts as new when its capture stamp moves (a server re-sending the same
        // capture is a frozen picture too).
        if let Ok(frame) = StereoFrame::decode(&bytes) {
            let id = (frame.frame_index, frame.timestamp_us);
            if s.last_frame.is_none_or(|(_, stamp)| stamp != id.1) {
                s.frame_changed_at_ms = Some(now_ms());
            }
            s.last_frame = Some(id);
        }
        if s.decoding {
            s.frames_skipped += 1;
            return;
        }
        s.decoding = true;
    }
    let store = Rc::clone(store);
    spawn_local(async move {
        let decoded = decode_pair(&bytes).await;
        let mut s = store.borrow_mut();
        s.decoding = false;
        if let Some((left, right)) = decoded {
            s.left = Some(left);
            s.right = Some(right);
            s.frames_shown += 1;
        }
    });
}

async fn bitmap(jpeg: &[u8]) -> Option<web_sys::ImageBitmap> {
    let parts = js_sys::Array::of1(&js_sys::Uint8Array::from(jpeg));
    let options = web_sys::BlobPropertyBag::new();
    options.set_type("image/jpeg");
    let blob = web_sys::Blob::new_with_u8_array_sequence_and_options(&parts, &options).ok()?;
    let promise = web_sys::window()?
        .create_image_bitmap_with_blob(&blob)
        .ok()?;
    wasm_bindgen_futures::JsFuture::from(promise)
        .await
        .ok()?
        .dyn_into()
        .ok()
}

async fn decode_pair(bytes: &[u8]) -> Option<(web_sys::ImageBitmap, web_sys::ImageBitmap)> {
    let frame = StereoFrame::decode(bytes).ok()?;
    Some((
        bitmap(frame.left_jpeg).await?,
        bitmap(frame.right_jpeg).await?,
    ))
}

/// The 2-D context of a canvas.
pub fn context(canvas: &web_sys::HtmlCanvasElement) -> Option<web_sys::CanvasRenderingContext2d> {
    canvas.get_context("2d").ok()??.dyn_into().ok()
}

/// Draws the stereo pair, the predicted trajectory and the stale veil.
fn draw_stereo(canvas: &web_sys::HtmlCanvasElement, store: &Store, mode: EyeMode) {
    let Some(ctx) = context(canvas) else { return };
    let (Some(left), Some(right)) = (&store.left, &store.right) else {
        ctx.set_fill_style_str("#0b0f14");
        ctx.fill_rect(
            0.0,
            0.0,
            f64::from(canvas.width()),
            f64::from(canvas.height()),
        );
        ctx.set_fill_style_str("#8b98a5");
        ctx.set_font("20px system-ui");
        let _ = ctx.fill_text("waiting for the stereo stream", 20.0, 40.0);
        return;
    };
    let (w, h) = (left.width(), left.height());
    let eyes = if mode == EyeMode::SideBySide { 2 } else { 1 };
    if canvas.width() != w * eyes || canvas.height() != h {
        canvas.set_width(w * eyes);
        canvas.set_height(h);
    }
    let (wf, hf) = (f64::from(w), f64::from(h));
    match mode {
        EyeMode::SideBySide => {
            let _ = ctx.draw_image_with_image_bitmap(left, 0.0, 0.0);
            let _ = ctx.draw_image_with_image_bitmap(right, wf, 0.0);
        }
        EyeMode::Left => {
            let _ = ctx.draw_image_with_image_bitmap(left, 0.0, 0.0);
        }
        EyeMode::Anaglyph => {
            // Red from the left eye, green and blue from the right.
            let _ = ctx.draw_image_with_image_bitmap(left, 0.0, 0.0);
            let l = ctx.get_image_data(0.0, 0.0, wf, hf).ok();
            let _ = ctx.draw_image_with_image_bitmap(right, 0.0, 0.0);
            if let (Some(l), Ok(r)) = (l, ctx.get_image_data(0.0, 0.0, wf, hf)) {
                let (lp, mut rp) = (l.data().0, r.data().0);
                for (i, px) in rp.chunks_exact_mut(4).enumerate() {
                    px[0] = lp[i * 4];
                }
                if let Ok(merged) = web_sys::ImageData::new_with_u8_clamped_array_and_sh(
                    wasm_bindgen::Clamped(&rp),
                    w,
                    h,
                ) {
                    let _ = ctx.put_image_data(&merged, 0.0, 0.0);
                }
            }
        }
    }
    if let Some(prediction) = &store.prediction {
        draw_trajectory(&ctx, prediction, wf, hf);
    }
    let stale = store
        .telemetry_at_ms
        .is_none_or(|at| now_ms() - at > STALE_AFTER_MS);
    if stale {
        ctx.set_fill_style_str("rgba(40, 44, 52, 0.75)");
        ctx.fill_rect(0.0, 0.0, wf * f64::from(eyes), hf);
        ctx.set_fill_style_str("#f0b429");
        let unit = (hf / 96.0).max(1.0);
        ctx.set_font(&format!("bold {:.0}px system-ui", 9.0 * unit));
        let _ = ctx.fill_text("STALE: no telemetry for over 0.5 s", 6.0 * unit, hf / 2.0);
    }
}

fn draw_trajectory(
    ctx: &web_sys::CanvasRenderingContext2d,
    prediction: &Prediction,
    w: f64,
    h: f64,
) {
    let Some(pixels) = &prediction.pixels_left else {
        return;
    };
    // Sizes in canvas pixels, which the page scales: relative to the image.
    let unit = (h / 96.0).max(1.0);
    ctx.set_line_width(1.5 * unit);
    let mut previous: Option<(f64, f64)> = None;
    for (j, pixel) in pixels.iter().enumerate() {
        let Some([u, v]) = pixel else {
            previous = None;
            continue;
        };
        let point = (f64::from(*u) * w, f64::from(*v) * h);
        let phase = prediction.phase_probs.get(j).map_or(0, argmax);
        if let Some((x, y)) = previous {
            ctx.set_stroke_style_str(phase_colour(phase));
            ctx.begin_path();
            ctx.move_to(x, y);
            ctx.line_to(point.0, point.1);
            ctx.stroke();
        }
        previous = Some(point);
    }
    // The gripper prediction beside the tip (the chunk's first point).
    if let (Some(Some([u, v])), Some(p)) = (pixels.first(), prediction.gripper_prob.first()) {
        let (x, y) = (f64::from(*u) * w, f64::from(*v) * h);
        ctx.set_fill_style_str(if *p > 0.5 { "#f85149" } else { "#e6edf3" });
        ctx.begin_path();
        let _ = ctx.arc(x, y, 2.5 * unit, 0.0, std::f64::consts::TAU);
        ctx.fill();
        ctx.set_font(&format!("bold {:.0}px system-ui", 7.0 * unit));
        let _ = ctx.fill_text(
            &format!("grip {:.0}%", p * 100.0),
            x + 4.0 * unit,
            y - 3.0 * unit,
        );
    }
}

fn draw_timeline(canvas: &web_sys::HtmlCanvasElement, store: &Store) {
    let Some(ctx) = context(canvas) else { return };
    let (w, h) = (f64::from(canvas.width()), f64::from(canvas.height()));
    ctx.set_fill_style_str("#0b0f14");
    ctx.fill_rect(0.0, 0.0, w, h);
    let now = now_ms();
    let x_of = |t: f64| w - (now - t) / (TIMELINE_S * 1e3) * w;
    // Top: the phase the gate predicts; beneath it, the labeller's.
    let samples: Vec<&(f64, Option<u8>, Option<u8>)> = store.timeline.iter().collect();
    let band = |x0: f64, x1: f64, predicted: Option<u8>, labelled: Option<u8>| {
        if let Some(p) = predicted {
            ctx.set_fill_style_str(phase_colour(p));
            ctx.fill_rect(x0, 3.0, (x1 - x0).max(1.0), h * 0.42);
        }
        if let Some(l) = labelled {
            ctx.set_fill_style_str(phase_colour(l));
            ctx.fill_rect(x0, h * 0.5, (x1 - x0).max(1.0), h * 0.22);
        }
    };
    for pair in samples.windows(2) {
        let (a, b) = (pair[0], pair[1]);
        band(x_of(a.0), x_of(b.0), a.1, a.2);
    }
    if let Some(last) = samples.last() {
        band(x_of(last.0), w, last.1, last.2);
    }
    for (t, code) in &store.markers {
        let colour = match code.as_str() {
            "approved" => "#3fb950",
            "hold" => "#d29922",
            _ => "#f85149",
        };
        ctx.set_fill_style_str(colour);
        ctx.fill_rect(x_of(*t) - 1.5, 0.0, 3.0, h);
    }
    ctx.set_fill_style_str("#8b98a5");
    ctx.set_font("12px system-ui");
    let _ = ctx.fill_text(&format!("−{TIMELINE_S:.0} s"), 4.0, h - 4.0);
    let _ = ctx.fill_text("now", w - 30.0, h - 4.0);
}

fn state_name(state: RolloutState) -> &'static str {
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

fn mode_name(mode: RobotMode) -> &'static str {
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

/// The live view; `role` is the signed-in user's.
#[component]
pub fn LiveView(page: Page, role: Role, token: String) -> impl IntoView {
    let store: Shared = Rc::new(RefCell::new(Store::default()));
    let summary = RwSignal::new(Summary::default());
    let eye_mode = RwSignal::new(EyeMode::SideBySide);
    let operator = page == Page::Operator && role == Role::Operator;
    let can_abort = matches!(role, Role::Operator | Role::Supervisor);
    let store_sv = StoredValue::new_local(Rc::clone(&store));
    let control = StoredValue::new_local(Rc::new(RefCell::new(DeadmanControl::default())));
    let sockets = StoredValue::new_local(Rc::new(RefCell::new((None::<Socket>, None::<Socket>))));
    let alive = StoredValue::new_local(Rc::new(std::cell::Cell::new(true)));
    let next_request = StoredValue::new_local(Rc::new(std::cell::Cell::new(1u64)));
    let source = RwSignal::new(None::<StereoSourceKind>);
    let deadman_kind = RwSignal::new(None::<DeadmanKind>);
    spawn_local(async move {
        if let Ok(health) = api::health().await {
            source.set(health.source);
            deadman_kind.set(health.deadman);
        }
    });

    // The stream socket, reopened a second after it closes.
    let open_stream: Rc<dyn Fn()> = {
        let store = Rc::clone(&store);
        let token = token.clone();
        let sockets = sockets.get_value();
        let alive = alive.get_value();
        Rc::new(move || {
            if !alive.get() {
                return;
            }
            let handler_store = Rc::clone(&store);
            match Socket::open("/ws/stream", &token, move |incoming| {
                if let Incoming::Text(text) = &incoming
                    && let Ok(ServerMessage::Hello(_)) = ServerMessage::decode(text)
                {
                    let mut s = handler_store.borrow_mut();
                    s.stream_open = true;
                    s.stream_since_ms = Some(now_ms());
                }
                on_stream_message(&handler_store, incoming);
            }) {
                Ok(socket) => sockets.borrow_mut().0 = Some(socket),
                Err(error) => store.borrow_mut().notice = Some(error),
            }
        })
    };
    open_stream();

    // The control socket (operator page only), likewise reopened.
    let open_control: Rc<dyn Fn()> = {
        let store = Rc::clone(&store);
        let token = token.clone();
        let sockets = sockets.get_value();
        let control = control.get_value();
        let alive = alive.get_value();
        Rc::new(move || {
            if !operator || !alive.get() {
                return;
            }
            {
                // A refused console asks again; it keeps saying who holds the lease meanwhile.
                let mut s = store.borrow_mut();
                if !matches!(s.control, ControlState::LeaseHeld(_)) {
                    s.control = ControlState::Connecting;
                }
            }
            let handler_store = Rc::clone(&store);
            let handler_control = Rc::clone(&control);
            match Socket::open("/ws/control", &token, move |incoming| match incoming {
                Incoming::Text(text) => match ServerMessage::decode(&text) {
                    Ok(ServerMessage::Hello(hello)) => {
                        handler_store.borrow_mut().control = ControlState::Holding(hello.session);
                    }
                    Ok(ServerMessage::Error(error)) if error.code == ErrorCode::LeaseHeld => {
                        handler_store.borrow_mut().control = ControlState::LeaseHeld(error.message);
                    }
                    Ok(ServerMessage::Error(error)) => {
                        handler_store.borrow_mut().notice = Some(error.message);
                    }
                    Ok(ServerMessage::Ack(_)) => handler_store.borrow_mut().notice = None,
                    _ => {}
                },
                Incoming::Binary(_) => {}
                Incoming::Closed { reason, .. } => {
                    handler_control.borrow_mut().apply(Input::SocketClosed);
                    let mut s = handler_store.borrow_mut();
                    if !matches!(s.control, ControlState::LeaseHeld(_)) {
                        s.control = ControlState::Lost(if reason.is_empty() {
                            "the control connection closed".to_owned()
                        } else {
                            reason
                        });
                    }
                }
            }) {
                Ok(socket) => sockets.borrow_mut().1 = Some(socket),
                Err(error) => store.borrow_mut().control = ControlState::Lost(error),
            }
        })
    };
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
        let last_retry = Rc::new(std::cell::Cell::new(0.0f64));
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
                }
                let next = summarize(&store.borrow());
                if summary.get_untracked() != next {
                    summary.set(next);
                }
                let now = now_ms();
                if now - last_retry.get() < 1000.0 {
                    return;
                }
                last_retry.set(now);
                let (stream_dead, control_dead) = {
                    let s = sockets.borrow();
                    let control_state = store.borrow().control.clone();
                    (
                        s.0.as_ref().is_none_or(|s| !s.is_open()) && !store.borrow().stream_open,
                        // Lost, or refused while another console held the lease: ask again,
                        // but never from a hidden page (it gave the lease up).
                        matches!(
                            control_state,
                            ControlState::Lost(_) | ControlState::LeaseHeld(_)
                        ) && s.1.as_ref().is_none_or(|s| !s.is_open())
                            && !page_hidden(),
                    )
                };
                if stream_dead {
                    open_stream();
                }
                if control_dead {
                    open_control();
                }
            },
            Duration::from_millis(100),
        )
        .ok()
    };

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
        ) {
            request_animation_frame(move || {
                if !alive.get() {
                    return;
                }
                let s = store.borrow();
                if let Some(canvas) = stereo.get_untracked() {
                    draw_stereo(&canvas, &s, mode.get_untracked());
                }
                if let Some(canvas) = timeline.get_untracked() {
                    draw_timeline(&canvas, &s);
                }
                drop(s);
                schedule(store, alive, stereo, timeline, mode);
            });
        }
        schedule(store, alive, stereo_ref, timeline_ref, eye_mode);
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
                        s.borrow_mut().control =
                            ControlState::Lost("the page was hidden: control given up".into());
                    });
                }
            }),
            window_event_listener(ev::keydown, move |event: web_sys::KeyboardEvent| {
                if typing(&event) {
                    return;
                }
                let code = event.code();
                if event.key() == "Escape" {
                    learning_foot_switch.set(false);
                    abort_now(sockets, store_sv, &abort_token);
                } else if learning_foot_switch.get_untracked() {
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
                if event.key() == "Escape" && !typing(&event) {
                    abort_now(sockets, store_sv, &token);
                }
            },
        )]
    } else {
        Vec::new()
    };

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

    let approve = move |_| {
        let Some(rollout) = summary.get_untracked().rollout else {
            return;
        };
        // The approval names the request it approves, as the server issued it: a click that
        // arrives late can never approve a later gate.
        let Some(pending) = rollout.pending_approval else {
            store_sv.with_value(|s| {
                s.borrow_mut().notice = Some("nothing awaits approval".into());
            });
            return;
        };
        let id = next_request.with_value(|n| {
            let id = n.get();
            n.set(id + 1);
            id
        });
        let message = ClientMessage::Approve(Approve {
            request_id: id,
            rollout_id: rollout.id,
            approval_id: pending.approval_id,
        });
        let sent = sockets.with_value(|s| {
            s.borrow()
                .1
                .as_ref()
                .is_some_and(|s| s.send(&message.encode()))
        });
        if !sent {
            store_sv.with_value(|s| {
                s.borrow_mut().notice = Some("not connected for control: cannot approve".into());
            });
        }
    };
    let abort_token = token.clone();
    let abort_click = move |_| abort_now(sockets, store_sv, &abort_token);
    let create = {
        let token = token.clone();
        move |_| {
            let Some(source) = source.get_untracked() else {
                store_sv
                    .with_value(|s| s.borrow_mut().notice = Some("this server runs no rig".into()));
                return;
            };
            let store = store_sv.get_value();
            let token = token.clone();
            spawn_local(async move {
                let request = StartRolloutRequest {
                    source,
                    policy: None,
                    max_duration_s: None,
                    note: Some("from the OR console".into()),
                };
                let result = api::create_rollout(&token, &request).await;
                store.borrow_mut().notice = result.err();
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
                let result = api::stop_rollout(&token, &rollout.id, "stopped at the console").await;
                store.borrow_mut().notice = result.err();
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
                }
                store.borrow_mut().notice = result.err();
            });
        }
    };
    // A faulted roll-out, or a stop the arm latched, and nothing in progress.
    let needs_acknowledge = move || {
        let s = summary.get();
        let ended = s.rollout.as_ref().is_none_or(|r| r.state.is_terminal());
        ended
            && (arm_stopped(s.mode)
                || s.rollout
                    .as_ref()
                    .is_some_and(|r| r.state == RolloutState::Faulted))
    };

    let deadman_down = move |event: web_sys::PointerEvent| {
        event.prevent_default();
        if let Some(target) = event
            .target()
            .and_then(|t| t.dyn_into::<web_sys::Element>().ok())
        {
            let _ = target.set_pointer_capture(event.pointer_id());
        }
        press(Input::PointerDown);
    };
    let (up, cancel, leave) = (press, press, press);
    let deadman_shown = move || {
        let s = summary.get();
        let age = s.telemetry_age_ms.map(|a| a as f64);
        let pressed = control.with_value(|c| c.borrow().pressed());
        Shown::of(pressed, s.deadman.as_ref(), age)
    };
    // Whose deadman the control shows: this console's only while it holds the lease; the arm's
    // enabling device where the cell has one.
    let deadman_owner = move || {
        let s = summary.get();
        if s.deadman.as_ref().is_some_and(|d| d.enabling_device) {
            DeadmanOwner::EnablingDevice
        } else if matches!(s.control, ControlState::Holding(_)) {
            DeadmanOwner::ThisConsole
        } else {
            DeadmanOwner::Elsewhere(match (&s.control, &s.lease) {
                (ControlState::LeaseHeld(message), _) => format!("NO CONTROL: {message}"),
                (_, Some(session)) => format!("NO CONTROL: console {session} holds the lease"),
                _ => "NO CONTROL: connecting…".to_owned(),
            })
        }
    };

    let state = move || summary.get().rollout.map(|r| r.state);
    let approve_prompt = move || {
        let s = summary.get();
        let rollout = s.rollout?;
        (rollout.state == RolloutState::AwaitingApproval).then(|| {
            if let Some(phase) = rollout.pending_approval.and_then(|p| p.phase) {
                format!(
                    "Approve the transition: {} needs the operator's approval",
                    phase.name()
                )
            } else if rollout.approved_at_ms.is_none() {
                format!("Approve the start of {}", rollout.id)
            } else {
                // The supervisor names the gated phase ("Retract needs the operator's approval").
                let next = s.gate_message.unwrap_or_else(|| {
                    let phase = s
                        .policy
                        .and_then(|p| p.phase)
                        .map_or("the next phase", Phase::name);
                    format!("{phase} needs the operator's approval")
                });
                format!("Approve the transition: {next}")
            }
        })
    };

    view! {
        <div class="live" class:stale=move || summary.get().stale>
            <section class="viewer">
                <div class="eye-modes" role="group" aria-label="stereo display">
                    <button class:active=move || eye_mode.get() == EyeMode::SideBySide
                        on:click=move |_| eye_mode.set(EyeMode::SideBySide)>"Side by side"</button>
                    <button class:active=move || eye_mode.get() == EyeMode::Left
                        on:click=move |_| eye_mode.set(EyeMode::Left)>"Left eye"</button>
                    <button class:active=move || eye_mode.get() == EyeMode::Anaglyph
                        on:click=move |_| eye_mode.set(EyeMode::Anaglyph)>"Anaglyph"</button>
                </div>
                <canvas id="stereo" node_ref=stereo_ref width="512" height="192"></canvas>
                <Show when=move || summary.get().frozen.is_some() && !summary.get().stale>
                    <p id="frozen-banner" class="stale-banner" role="alert">
                        {move || summary.get().frozen.unwrap_or_default()}
                    </p>
                </Show>
                <Show when=move || summary.get().stale>
                    <p id="stale-banner" class="stale-banner" role="alert">
                        "Not live: telemetry is older than 0.5 s, or the servo loop has stopped"
                    </p>
                </Show>
                <div class="timeline">
                    <canvas id="timeline" node_ref=timeline_ref width="1200" height="56"></canvas>
                    <div class="legend">
                        {Phase::ALL.into_iter().map(|p| view! {
                            <span><i style=format!("background:{}", phase_colour(p.id()))></i>{p.name()}</span>
                        }).collect_view()}
                        <span><i class="marker approved"></i>"approved"</span>
                        <span><i class="marker hold"></i>"hold"</span>
                        <span><i class="marker fault"></i>"fault / abort"</span>
                        <span class="legend-note">"top: predicted by the gate · beneath: the motion labeller"</span>
                    </div>
                </div>
            </section>
            <aside class="controls">
                <div id="rollout-state" class=move || format!("rollout-state {}", state_class(state()))>
                    {move || state().map_or("no roll-out", state_name)}
                </div>
                <div class="rollout-id">
                    {move || summary.get().rollout.map(|r| r.id).unwrap_or_default()}
                </div>
                // Starting, stopping and acknowledging come first, so they are on screen at
                // 1280 x 800 without scrolling; the phase bars below them are for reading.
                {operator.then(|| view! {
                    <div class="rollout-controls">
                        <button id="create-rollout" on:click=create.clone()
                            disabled=move || state().is_some_and(|s| !s.is_terminal())>"New roll-out"</button>
                        <button id="stop-rollout" on:click=stop.clone()
                            disabled=move || state().is_none_or(RolloutState::is_terminal)>"Stop"</button>
                        <button id="acknowledge-fault" on:click=acknowledge.clone()
                            title="Acknowledge the fault (and clear a stop the arm latched, once its cause is gone) with a reason; nothing moves"
                            disabled=move || !needs_acknowledge() || acknowledge_reason.get().trim().is_empty()>"Acknowledge fault"</button>
                    </div>
                    <Show when=needs_acknowledge>
                        <input id="acknowledge-reason" class="acknowledge-reason" type="text"
                            placeholder="Why is it safe to go on? (needed to acknowledge the fault)"
                            prop:value=move || acknowledge_reason.get()
                            on:input=move |event| acknowledge_reason.set(event_target_value(&event))/>
                    </Show>
                })}
                <Show when=move || summary.get().notice.is_some()>
                    <p class="notice" role="alert">{move || summary.get().notice.unwrap_or_default()}</p>
                </Show>
                {operator.then(|| view! {
                    <Show when=move || approve_prompt().is_some()>
                        <p class="approve-prompt">{move || approve_prompt().unwrap_or_default()}</p>
                        <button id="approve" class="big approve" on:click=approve>"Approve"</button>
                    </Show>
                    <button
                        id="deadman"
                        data-owner=move || deadman_owner().code()
                        disabled=move || deadman_owner() != DeadmanOwner::ThisConsole
                        class=move || {
                            // Held while the roll-out blocks motion is not shown as "go"; a
                            // console without the lease shows no deadman state at all.
                            let shown = match (deadman_owner(), deadman_shown()) {
                                (DeadmanOwner::Elsewhere(_), _) => Shown::NotHeld,
                                (_, Shown::Held) if !summary.get().motion_permitted => Shown::Pressing,
                                (_, shown) => shown,
                            };
                            format!("big deadman {}", shown.class())
                        }
                        on:pointerdown=deadman_down
                        on:pointerup=move |_| up(Input::PointerUp)
                        on:pointercancel=move |_| cancel(Input::PointerCancel)
                        on:lostpointercapture=move |_| leave(Input::PointerUp)
                        on:contextmenu=|event: web_sys::MouseEvent| event.prevent_default()
                    >
                        <span class="deadman-title">{move || match deadman_owner() {
                            DeadmanOwner::EnablingDevice => "DEADMAN: THE ARM'S ENABLING DEVICE",
                            _ => "DEADMAN",
                        }}</span>
                        <span class="deadman-state">{move || match (deadman_owner(), deadman_shown()) {
                            (DeadmanOwner::Elsewhere(text), _) => text,
                            (DeadmanOwner::EnablingDevice, Shown::Held) => "ENABLED on the arm's device".to_owned(),
                            (DeadmanOwner::EnablingDevice, Shown::Stale) => Shown::Stale.label().to_owned(),
                            (DeadmanOwner::EnablingDevice, _) => "RELEASED on the arm's device".to_owned(),
                            // Held is not permission: the roll-out's state may still block motion.
                            (_, Shown::Held) if !summary.get().motion_permitted => "HELD: motion blocked by the roll-out's state".to_owned(),
                            (_, shown) => shown.label().to_owned(),
                        }}</span>
                        <span class="deadman-hint">{move || match deadman_owner() {
                            DeadmanOwner::EnablingDevice => "the console's control is not used",
                            DeadmanOwner::Elsewhere(_) => "this console does not hold the control lease",
                            DeadmanOwner::ThisConsole => "press and hold, or hold Space or the foot switch",
                        }}</span>
                    </button>
                })}
                {can_abort.then(|| view! {
                    <button id="abort" class="big abort" on:click=abort_click.clone()>"ABORT (Esc)"</button>
                })}
                // Set-up, not operation: below Abort, so it never pushes Abort down.
                {operator.then(|| view! {
                    <p class="foot-switch">
                        <span id="foot-switch-key">{move || match foot_switch.get() {
                            Some(code) => format!("foot switch: {code}"),
                            None => "no foot switch set".to_owned(),
                        }}</span>
                        <button id="foot-switch-set"
                            title="Press this, then the foot switch: the key it types holds the deadman on this console"
                            on:click=move |_| learning_foot_switch.set(true)>
                            {move || if learning_foot_switch.get() { "press the foot switch…" } else { "Set foot switch" }}
                        </button>
                        <button id="foot-switch-clear"
                            disabled=move || foot_switch.get().is_none()
                            on:click=move |_| {
                                api::store_foot_switch_key(None);
                                foot_switch.set(None);
                            }>"Clear"</button>
                    </p>
                })}
                <div id="phase-bars" class="phase-bars">
                    {Phase::ALL.into_iter().map(|p| {
                        let i = usize::from(p.id());
                        let value = move || summary.get().policy.and_then(|x| x.phase_probs).map_or(0.0, |probs| probs[i]);
                        let current = move || summary.get().policy.and_then(|x| x.phase) == Some(p);
                        view! {
                            <div class="phase-bar" class:current=current>
                                <span class="name">{p.name()}</span>
                                <span class="bar"><i style=move || format!("width:{:.0}%;background:{}", value() * 100.0, phase_colour(p.id()))></i></span>
                                <span class="value">{move || format!("{:.0}%", value() * 100.0)}</span>
                            </div>
                        }
                    }).collect_view()}
                </div>
                {operator.then(|| view! {
                    <p id="lease" class="lease">{move || match summary.get().control {
                        ControlState::Holding(session) => format!("this console holds the control lease ({session})"),
                        ControlState::LeaseHeld(message) => format!("control refused: {message}"),
                        ControlState::Connecting => "connecting for control…".to_owned(),
                        ControlState::Lost(reason) => format!("control lost: {reason}; reconnecting"),
                        ControlState::None => String::new(),
                    }}</p>
                })}
                {(!operator).then(|| view! {
                    <p id="lease" class="lease">{move || match summary.get().lease {
                        Some(session) => format!("control lease: {session}"),
                        None => "no console holds the control lease".to_owned(),
                    }}</p>
                })}
            </aside>
            <footer class="statusbar">
                <span id="status-connection" class:bad=move || !summary.get().stream_open>
                    {move || { let s = summary.get(); match (s.stream_open, s.connected_s) {
                        (true, Some(age)) => format!("stream connected {age} s"),
                        _ => "stream disconnected".to_owned(),
                    }}}
                </span>
                <span id="status-age">{move || summary.get().telemetry_age_ms.map_or("telemetry —".to_owned(), |a| format!("telemetry {a} ms old"))}</span>
                <span>{move || summary.get().policy.map_or("policy —".to_owned(), |p| format!("latency {:.0} ms · {:.0} Hz", p.latency_ms, p.rate_hz))}</span>
                <span id="status-robot" class:bad=move || matches!(summary.get().mode, Some(RobotMode::ProtectiveStop | RobotMode::EmergencyStop | RobotMode::Fault | RobotMode::Disconnected))>
                    {move || summary.get().mode.map_or("robot —", mode_name)}
                </span>
                <span id="status-safety" class:ok=move || summary.get().motion_permitted>
                    {move || { let s = summary.get(); if !s.faults.is_empty() { format!("FAULT: {}", s.faults.join("; ")) } else if s.motion_permitted { "motion permitted".to_owned() } else { "motion blocked".to_owned() } }}
                </span>
                <span>{move || summary.get().rcm_error_mm.map_or("RCM —".to_owned(), |e| format!("RCM {e:.2} mm"))}</span>
                <span id="status-deadman" class:bad=move || deadman_kind.get() == Some(DeadmanKind::Software) && source.get() == Some(StereoSourceKind::Capture)>
                    {move || match deadman_kind.get() {
                        Some(DeadmanKind::EnablingDevice) => "deadman: the arm's enabling device".to_owned(),
                        Some(DeadmanKind::Software) if source.get() == Some(StereoSourceKind::Capture) => "deadman: SOFTWARE (console) on the robot, by config".to_owned(),
                        Some(DeadmanKind::Software) => "deadman: console (software)".to_owned(),
                        None => String::new(),
                    }}
                </span>
                <span id="status-recording">{move || match summary.get().recording {
                    Some(r) if r.error.is_some() => format!("recording FAILED: {}", r.error.unwrap_or_default()),
                    Some(r) if r.active => format!("● recording episode {} ({} frames)", r.episode_index.unwrap_or(0), r.frames),
                    Some(r) => format!("recording idle ({} episodes)", r.episodes),
                    None => "not recording".to_owned(),
                }}</span>
                <span>{move || summary.get().missed_deadlines.map_or(String::new(), |m| format!("missed deadlines {m}"))}</span>
                <span id="status-client" data-fps=move || summary.get().client_fps.unwrap_or(0) data-skipped=move || summary.get().frames_skipped data-received=move || summary.get().frames_received>
                    {move || { let s = summary.get(); format!("screen {} fps · {} skipped", s.client_fps.unwrap_or(0), s.frames_skipped) }}
                </span>
            </footer>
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
/// console says "abort acknowledged" only when the server answers that the roll-out has ended.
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
        reason: ABORT_REASON.into(),
    });
    if let Some(socket) = sockets.borrow().1.as_ref() {
        socket.send(&message.encode());
    }
    store.borrow_mut().notice = Some("abort sent; waiting for the server".into());
    let token = token.to_owned();
    spawn_local(async move {
        let result = api::abort_current(&token, ABORT_REASON).await;
        store.borrow_mut().notice = Some(abort_notice(&result));
    });
}

/// The reason the console gives for an abort.
const ABORT_REASON: &str = "aborted at the console";

/// What the console says once the server has answered an abort.
pub fn abort_notice(result: &Result<RolloutStatus, String>) -> String {
    match result {
        Ok(status) if status.state.is_terminal() => {
            format!(
                "abort acknowledged: roll-out {} is {}",
                status.id,
                state_name(status.state)
            )
        }
        Ok(status) => format!(
            "abort not confirmed: roll-out {} is still {}",
            status.id,
            state_name(status.state)
        ),
        Err(error) => format!("abort not confirmed: {error}"),
    }
}
