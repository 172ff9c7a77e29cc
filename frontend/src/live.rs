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

use crate::alerts::{Alert, Alerts, Conditions};
use crate::api::{self, Incoming, Socket};
use crate::approval::{Approving, HoldToApprove, approval_text};
use crate::canvas::context;
use crate::deadman::{DeadmanControl, HEARTBEAT_MS, Input, STALE_AFTER_MS, Shown};
use crate::notices::{Notice, Notices, Source};
use crate::palette::{Marker, phase_colour};
use crate::redraw::{Redraw, StereoKey, TimelineKey};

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

async fn bitmap(jpeg: &[u8]) -> Result<web_sys::ImageBitmap, String> {
    let failed = |e: wasm_bindgen::JsValue| e.as_string().unwrap_or_else(|| format!("{e:?}"));
    let parts = js_sys::Array::of1(&js_sys::Uint8Array::from(jpeg));
    let options = web_sys::BlobPropertyBag::new();
    options.set_type("image/jpeg");
    let blob =
        web_sys::Blob::new_with_u8_array_sequence_and_options(&parts, &options).map_err(failed)?;
    let promise = web_sys::window()
        .ok_or("no window")?
        .create_image_bitmap_with_blob(&blob)
        .map_err(failed)?;
    wasm_bindgen_futures::JsFuture::from(promise)
        .await
        .map_err(|_| "its JPEG image does not decode".to_owned())?
        .dyn_into()
        .map_err(|_| "the browser gave no image".to_owned())
}

async fn decode_pair(bytes: &[u8]) -> Result<(web_sys::ImageBitmap, web_sys::ImageBitmap), String> {
    let frame = StereoFrame::decode(bytes)
        .map_err(|e| format!("a video frame from the server is not a stereo frame: {e}"))?;
    let left = bitmap(frame.left_jpeg)
        .await
        .map_err(|e| format!("a video frame's left image: {e}"))?;
    let right = bitmap(frame.right_jpeg)
        .await
        .map_err(|e| format!("a video frame's right image: {e}"))?;
    Ok((left, right))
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
    if let Some(prediction) = overlay(store) {
        draw_trajectory(&ctx, prediction, wf, hf);
    }
    if veiled(store) {
        ctx.set_fill_style_str("rgba(40, 44, 52, 0.75)");
        ctx.fill_rect(0.0, 0.0, wf * f64::from(eyes), hf);
        ctx.set_fill_style_str("#f0b429");
        let unit = (hf / 96.0).max(1.0);
        let text = "STALE: no telemetry for over 0.5 s";
        // Sized to the picture's height, and shrunk to fit its width (one eye is half as wide).
        let mut size = 9.0 * unit;
        ctx.set_font(&format!("bold {size:.0}px system-ui"));
        let room = wf * f64::from(eyes) - 12.0 * unit;
        if let Ok(measured) = ctx.measure_text(text)
            && measured.width() > room
        {
            size *= room / measured.width();
            ctx.set_font(&format!("bold {size:.0}px system-ui"));
        }
        let _ = ctx.fill_text(text, 6.0 * unit, hf / 2.0);
    }
}

/// The predicted trajectory, while it is the policy's current word: fresh, for a roll-out that
/// has not ended, over a picture that is not frozen (an old prediction over a live picture, or a
/// new one over an old picture, would mislead).
fn overlay(store: &Store) -> Option<&Prediction> {
    let frozen = crate::picture::frozen_image(
        now_ms(),
        store
            .telemetry
            .as_ref()
            .and_then(|t| t.timing.as_ref())
            .and_then(|timing| timing.frame_age_ms),
        store.frame_changed_at_ms,
    )
    .is_some();
    let live_rollout = store
        .telemetry
        .as_ref()
        .and_then(|t| t.rollout.as_ref())
        .is_some_and(|r| !r.state.is_terminal());
    let fresh = store
        .prediction_at_ms
        .is_some_and(|at| now_ms() - at <= STALE_AFTER_MS);
    store
        .prediction
        .as_ref()
        .filter(|_| live_rollout && fresh && !frozen)
}

/// The stale veil: no telemetry for over half a second.
fn veiled(store: &Store) -> bool {
    store
        .telemetry_at_ms
        .is_none_or(|at| now_ms() - at > STALE_AFTER_MS)
}

/// What the stereo canvas would show now, to redraw it only when that changes.
fn stereo_key(store: &Store, mode: EyeMode, canvas: &web_sys::HtmlCanvasElement) -> StereoKey {
    StereoKey {
        frames_shown: store.frames_shown,
        mode: mode as u8,
        overlay: overlay(store).and(store.prediction_at_ms.map(f64::to_bits)),
        stale: veiled(store),
        size: (canvas.width(), canvas.height()),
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
    // A sample stands for the time until the next one, but not across an outage: a gap in
    // telemetry stays a gap (hatched), not a phase painted over time nobody saw.
    let gap = |x0: f64, x1: f64| {
        ctx.set_fill_style_str("#2a3440");
        let mut x = x0;
        while x < x1 {
            ctx.fill_rect(x, 3.0, 2.0_f64.min(x1 - x), h * 0.72);
            x += 6.0;
        }
    };
    for pair in samples.windows(2) {
        let (a, b) = (pair[0], pair[1]);
        if b.0 - a.0 > TIMELINE_GAP_MS {
            band(x_of(a.0), x_of(a.0 + TIMELINE_GAP_MS / 2.0), a.1, a.2);
            gap(x_of(a.0 + TIMELINE_GAP_MS / 2.0), x_of(b.0));
        } else {
            band(x_of(a.0), x_of(b.0), a.1, a.2);
        }
    }
    if let Some(last) = samples.last() {
        if now - last.0 > TIMELINE_GAP_MS {
            band(
                x_of(last.0),
                x_of(last.0 + TIMELINE_GAP_MS / 2.0),
                last.1,
                last.2,
            );
            gap(x_of(last.0 + TIMELINE_GAP_MS / 2.0), w);
        } else {
            band(x_of(last.0), w, last.1, last.2);
        }
    }
    // Markers: a thin line through the bands and a shape at the top, so colour is not the
    // only thing that tells an approval (triangle) from a hold (diamond) and a fault (cross).
    for (t, code) in &store.markers {
        let marker = Marker::of(code);
        let x = x_of(*t);
        ctx.set_fill_style_str(marker.colour());
        ctx.set_stroke_style_str(marker.colour());
        ctx.fill_rect(x - 1.0, 0.0, 2.0, h);
        let r = 7.0;
        ctx.begin_path();
        match marker {
            Marker::Approval => {
                ctx.move_to(x, 1.0);
                ctx.line_to(x + r, 1.0 + 2.0 * r);
                ctx.line_to(x - r, 1.0 + 2.0 * r);
                ctx.close_path();
                ctx.fill();
            }
            Marker::Hold => {
                ctx.move_to(x, 1.0);
                ctx.line_to(x + r, 1.0 + r);
                ctx.line_to(x, 1.0 + 2.0 * r);
                ctx.line_to(x - r, 1.0 + r);
                ctx.close_path();
                ctx.fill();
            }
            Marker::Fault => {
                ctx.set_line_width(3.0);
                ctx.move_to(x - r, 1.0);
                ctx.line_to(x + r, 1.0 + 2.0 * r);
                ctx.move_to(x + r, 1.0);
                ctx.line_to(x - r, 1.0 + 2.0 * r);
                ctx.stroke();
            }
        }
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
    // What the server runs, asked until it answers (a first request lost in a blip must not
    // leave the page saying "this server runs no rig" for good).
    let page_alive = alive.get_value();
    spawn_local(async move {
        while page_alive.get() {
            if let Ok(health) = api::health().await {
                // `try_`: the page may have gone while the request was out.
                let _ = source.try_set(health.source);
                let _ = deadman_kind.try_set(health.deadman);
                return;
            }
            api::sleep_ms(1000).await;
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
            let probe_token = token.clone();
            match Socket::open("/ws/stream", &token, move |incoming| {
                if let Incoming::Text(text) = &incoming
                    && let Ok(ServerMessage::Hello(_)) = ServerMessage::decode(text)
                {
                    let mut s = handler_store.borrow_mut();
                    s.stream_open = true;
                    s.stream_since_ms = Some(now_ms());
                    s.stream_refused = None;
                    s.stream_backoff.connected();
                }
                if let Incoming::Closed {
                    was_open: false, ..
                } = &incoming
                {
                    // Refused before it opened: the browser does not say why; the server does.
                    let (store, token) = (Rc::clone(&handler_store), probe_token.clone());
                    spawn_local(async move {
                        let why = refusal_reason(&token).await;
                        store.borrow_mut().stream_refused = Some(why);
                    });
                }
                on_stream_message(&handler_store, incoming);
            }) {
                Ok(socket) => {
                    sockets.borrow_mut().0 = Some(socket);
                    store.borrow_mut().notices.clear(Source::Stream);
                }
                Err(error) => store.borrow_mut().notices.show(Source::Stream, error),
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
            let handler_approval = approval.get_value();
            let probe_token = token.clone();
            match Socket::open("/ws/control", &token, move |incoming| match incoming {
                Incoming::Text(text) => match ServerMessage::decode(&text) {
                    Ok(ServerMessage::Hello(hello)) => {
                        let mut s = handler_store.borrow_mut();
                        s.control = ControlState::Holding(hello.session);
                        s.control_backoff.connected();
                    }
                    Ok(ServerMessage::Error(error)) if error.code == ErrorCode::LeaseHeld => {
                        handler_store.borrow_mut().control = ControlState::LeaseHeld(error.message);
                    }
                    Ok(ServerMessage::Error(error)) => {
                        handler_approval.borrow_mut().answered();
                        handler_store
                            .borrow_mut()
                            .notices
                            .show(Source::Control, error.message);
                    }
                    Ok(ServerMessage::Ack(_)) => {
                        handler_approval.borrow_mut().answered();
                        handler_store.borrow_mut().notices.clear(Source::Control);
                    }
                    _ => {}
                },
                Incoming::Binary(_) => {}
                Incoming::Closed { reason, was_open } => {
                    handler_control.borrow_mut().apply(Input::SocketClosed);
                    let mut s = handler_store.borrow_mut();
                    if !matches!(s.control, ControlState::LeaseHeld(_)) {
                        s.control = ControlState::Lost(if reason.is_empty() {
                            "the control connection closed".to_owned()
                        } else {
                            reason
                        });
                        if !was_open {
                            let (store, token) = (Rc::clone(&handler_store), probe_token.clone());
                            spawn_local(async move {
                                let why = refusal_reason(&token).await;
                                let mut s = store.borrow_mut();
                                if matches!(s.control, ControlState::Lost(_)) {
                                    s.control = ControlState::Lost(why);
                                }
                            });
                        }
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
                let now = now_ms();
                // A socket in its handshake is alive: a slow server gets its time.
                let (stream_dead, control_dead, lease_held) = {
                    let s = sockets.borrow();
                    let control_state = store.borrow().control.clone();
                    (
                        s.0.as_ref().is_none_or(Socket::is_closed) && !store.borrow().stream_open,
                        // Lost, or refused while another console held the lease: ask again,
                        // but never from a hidden page (it gave the lease up).
                        matches!(
                            control_state,
                            ControlState::Lost(_) | ControlState::LeaseHeld(_)
                        ) && s.1.as_ref().is_none_or(Socket::is_closed)
                            && !page_hidden(),
                        matches!(control_state, ControlState::LeaseHeld(_)),
                    )
                };
                // Lost connections back off (1, 2, 4 … 15 s); a console refused the lease asks
                // every second, so it takes the lease as soon as it frees.
                let stream_due = stream_dead && {
                    let mut s = store.borrow_mut();
                    let due = s.stream_backoff.due(now);
                    if due {
                        s.stream_backoff.tried(now);
                    }
                    due
                };
                let control_due = control_dead && {
                    let mut s = store.borrow_mut();
                    if lease_held {
                        let due = now - last_retry.get() >= 1000.0;
                        if due {
                            last_retry.set(now);
                        }
                        due
                    } else {
                        let due = s.control_backoff.due(now);
                        if due {
                            s.control_backoff.tried(now);
                        }
                        due
                    }
                };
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
                    .show(Source::Control, "not connected for control: cannot approve");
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
                        draw_stereo(&canvas, &s, mode);
                        let _ =
                            canvas.set_attribute("data-draws", &redraw.stereo_draws.to_string());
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
                        s.borrow_mut().control =
                            ControlState::Lost("the page was hidden: control given up".into());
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
                    s.borrow_mut()
                        .notices
                        .show(Source::Rig, "this server runs no rig");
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
                    note: Some("from the OR console".into()),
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
                let result = api::stop_rollout(&token, &rollout.id, "stopped at the console").await;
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
                .map(|a| format!("Fault acknowledged by {}: {}", a.by, a.reason))
        })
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
    let banner = move || {
        let s = summary.get();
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
    };

    // Approve's hold: pointer, touch or Enter held on the button; anything that ends the hold
    // before the second is up voids it.
    let approve_down = move |event: web_sys::PointerEvent| {
        event.prevent_default();
        if let Some(target) = event
            .target()
            .and_then(|t| t.dyn_into::<web_sys::Element>().ok())
        {
            let _ = target.set_pointer_capture(event.pointer_id());
        }
        approval.with_value(|a| a.borrow_mut().press(now_ms()));
    };
    let approve_up = move || approval.with_value(|a| a.borrow_mut().release());
    let (approve_up1, approve_up2, approve_up3, approve_up4) =
        (approve_up, approve_up, approve_up, approve_up);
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
                    <div id="approval" class="approval" class:waiting=move || approve_prompt().is_some()>
                        <p class="approve-prompt" aria-live="assertive">
                            {move || approve_prompt().unwrap_or_else(|| "Nothing awaits approval".to_owned())}
                        </p>
                        <button id="approve" class="approve"
                            disabled=move || !approve_enabled.get()
                            data-progress=move || format!("{:.2}", approve_progress.get())
                            on:pointerdown=approve_down
                            on:pointerup=move |_| approve_up1()
                            on:pointercancel=move |_| approve_up2()
                            on:lostpointercapture=move |_| approve_up3()
                            on:keydown=move |event: web_sys::KeyboardEvent| {
                                if event.key() == "Enter" {
                                    event.prevent_default();
                                    if !event.repeat() {
                                        approval.with_value(|a| a.borrow_mut().press(now_ms()));
                                    }
                                }
                            }
                            on:keyup=move |event: web_sys::KeyboardEvent| {
                                if event.key() == "Enter" {
                                    approve_up4();
                                }
                            }
                            on:contextmenu=|event: web_sys::MouseEvent| event.prevent_default()
                        >
                            <i class="progress" style=move || format!("width:{:.0}%", approve_progress.get() * 100.0)></i>
                            <span class="label">"APPROVE"<small>"press and hold 1 s"</small></span>
                        </button>
                    </div>
                })}
                {move || banner().map(|(kind, title, detail)| view! {
                    <p id="banner" class=format!("banner {kind}") role="alert" data-kind=kind>
                        {title}<small>{detail}</small>
                    </p>
                })}
                <div class="eye-modes" role="group" aria-label="stereo display">
                    <button class:active=move || eye_mode.get() == EyeMode::SideBySide
                        aria-pressed=move || (eye_mode.get() == EyeMode::SideBySide).to_string()
                        on:click=move |_| eye_mode.set(EyeMode::SideBySide)>"Side by side"</button>
                    <button class:active=move || eye_mode.get() == EyeMode::Left
                        aria-pressed=move || (eye_mode.get() == EyeMode::Left).to_string()
                        on:click=move |_| eye_mode.set(EyeMode::Left)>"Left eye"</button>
                    <button class:active=move || eye_mode.get() == EyeMode::Anaglyph
                        aria-pressed=move || (eye_mode.get() == EyeMode::Anaglyph).to_string()
                        on:click=move |_| eye_mode.set(EyeMode::Anaglyph)>"Anaglyph"</button>
                </div>
                <canvas id="stereo" node_ref=stereo_ref width="512" height="192"
                    role="img" aria-label="the endoscope's stereo picture with the predicted trajectory"></canvas>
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
                    <canvas id="timeline" node_ref=timeline_ref width="1200" height="56"
                        role="img" aria-label="phase timeline of the last three minutes"></canvas>
                    <div class="legend">
                        {Phase::ALL.into_iter().map(|p| view! {
                            <span><i style=format!("background:{}", phase_colour(p.id()))></i>{p.name()}</span>
                        }).collect_view()}
                        {[Marker::Approval, Marker::Hold, Marker::Fault].into_iter().map(|m| view! {
                            <span><b class="marker" style=format!("color:{}", m.colour())>{m.glyph()}</b>{match m {
                                Marker::Approval => "approved",
                                Marker::Hold => "hold",
                                Marker::Fault => "fault / abort",
                            }}</span>
                        }).collect_view()}
                        <span class="legend-note">"top: predicted by the gate · beneath: the motion labeller"</span>
                    </div>
                </div>
                <div class="below-view">
                // For reading and set-up, not operation: beside the picture, so the controls
                // column holds only what is operated and fits 1280 x 800 above Abort.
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
                </div>
            </section>
            <aside class="controls">
                <div id="rollout-state" role="status" aria-live="polite"
                    class=move || format!("rollout-state {}", state_class(state()))>
                    // Lines break between words only ("NO / ROLL-OUT", never "ROLL- / OUT").
                    {move || {
                        let name = state().map_or("no roll-out", state_name);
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
                        title="Silence the console's alerts for two minutes (they come back by themselves)"
                        on:click=mute_click>
                        {move || match mute_left_s.get() {
                            0 => "sound on".to_owned(),
                            left => format!("MUTED {}:{:02}", left / 60, left % 60),
                        }}
                    </button>
                </div>
                // Starting, stopping and acknowledging come first, so they are on screen at
                // 1280 x 800 without scrolling; the phase bars below them are for reading.
                {operator.then(|| view! {
                    <div class="rollout-controls">
                        <button id="create-rollout" on:click=create.clone()
                            disabled=move || state().is_some_and(|s| !s.is_terminal())>"New roll-out"<small>"awaits approval"</small></button>
                        <button id="stop-rollout" on:click=stop.clone()
                            title="End the roll-out normally: the arm holds and the recording is kept"
                            disabled=move || state().is_none_or(RolloutState::is_terminal)>"Stop"<small>"end normally, keep recording"</small></button>
                        <button id="acknowledge-fault" on:click=acknowledge.clone()
                            title="Acknowledge the fault (and clear a stop the arm latched, once its cause is gone) with a reason; nothing moves"
                            disabled=move || !needs_acknowledge() || acknowledge_reason.get().trim().is_empty()>"Acknowledge fault"<small>"with a reason"</small></button>
                    </div>
                })}
                // One reserved line for the acknowledgement (the reason's field, or who
                // acknowledged and why): whichever shows, nothing below it moves.
                <div class="acknowledge-slot">
                    {operator.then(|| view! {
                        <Show when=needs_acknowledge>
                            <input id="acknowledge-reason" class="acknowledge-reason" type="text"
                                aria-label="why it is safe to go on"
                                placeholder="Why is it safe to go on? (needed to acknowledge the fault)"
                                prop:value=move || acknowledge_reason.get()
                                on:input=move |event| acknowledge_reason.set(event_target_value(&event))/>
                        </Show>
                    })}
                    <Show when=move || fault_acknowledged().is_some() && !needs_acknowledge()>
                        <p id="fault-acknowledged" class="fault-acknowledged"
                            title=move || fault_acknowledged().unwrap_or_default()>
                            {move || fault_acknowledged().unwrap_or_default()}
                        </p>
                    </Show>
                </div>
                // Keyed by notice (and its count): the 10 Hz summary does not rebuild the list,
                // so a press on a ✕ is not lost to a replaced button and alerts are not re-read.
                <ul class="notices" aria-label="notices">
                    <For each=move || notices.get()
                        key=|notice| (notice.id, notice.repeats)
                        children=move |notice| {
                            let id = notice.id;
                            let dismiss = move |_| {
                                store_sv.with_value(|s| s.borrow_mut().notices.dismiss(id));
                            };
                            view! {
                                <li class="notice" role="alert" data-source=notice.source.code()>
                                    <span>{notice.shown()}</span>
                                    <button class="dismiss" title="Dismiss this notice (only this one)"
                                        aria-label="dismiss" on:click=dismiss>"✕"</button>
                                </li>
                            }
                        }/>
                </ul>
                {operator.then(|| view! {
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
                        <span class="deadman-state" aria-live="polite">{move || match (deadman_owner(), deadman_shown()) {
                            (DeadmanOwner::Elsewhere(_), _) => "NO CONTROL".to_owned(),
                            (DeadmanOwner::EnablingDevice, Shown::Held) => "ENABLED".to_owned(),
                            (DeadmanOwner::EnablingDevice, Shown::Stale) => "STALE".to_owned(),
                            (DeadmanOwner::EnablingDevice, _) => "RELEASED".to_owned(),
                            (_, Shown::Held) if !summary.get().motion_permitted => "HELD".to_owned(),
                            (_, shown) => shown.short().to_owned(),
                        }}</span>
                        <span class="deadman-detail">{move || match (deadman_owner(), deadman_shown()) {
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
                {operator.then(|| view! {
                    <p id="lease-state" role="status"
                        class=move || match summary.get().control {
                            ControlState::Holding(_) => "lease-state here",
                            _ => "lease-state elsewhere",
                        }>
                        {move || match summary.get().control {
                            ControlState::Holding(_) => "CONTROL: HERE",
                            ControlState::Connecting => "CONNECTING",
                            ControlState::Lost(_) => "CONTROL LOST",
                            ControlState::LeaseHeld(_) | ControlState::None => "NO CONTROL",
                        }}
                    </p>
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
            // Fixed to the window: never scrolls, never moves, whatever the page shows.
            {can_abort.then(|| view! {
                <button id="abort" class="abort" on:click=abort_click.clone()
                    title="Stop now: the arm holds and the roll-out ends for good (Escape does the same)">
                    "ABORT"<small>"stop now, terminal · Esc"</small>
                </button>
            })}
            <footer class="statusbar">
                <span id="status-connection" class:bad=move || !summary.get().stream_open>
                    {move || { let s = summary.get(); match (s.stream_open, s.connected_s, s.stream_refused) {
                        (true, Some(age), _) => format!("stream connected {age} s"),
                        (false, _, Some(why)) => format!("stream refused: {why}"),
                        _ => "stream disconnected; reconnecting".to_owned(),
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
                    Some(r) if r.active => format!("● recording episode {} ({})", r.episode_index.unwrap_or(0), crate::text::count(r.frames, "frame", "frames")),
                    Some(r) => format!("recording idle ({})", crate::text::count(r.episodes, "episode", "episodes")),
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

/// Why the server refused a socket, asked over REST (the browser reports a refused upgrade as
/// a bare close): the token, the protocol, or the server itself.
async fn refusal_reason(token: &str) -> String {
    match api::health().await {
        Err(reason) => return format!("the server cannot be reached ({reason}); retrying"),
        Ok(health) if health.protocol_version != surgmoe_shared::PROTOCOL_VERSION => {
            return format!(
                "the server speaks protocol v{}, this console v{}: reload the page",
                health.protocol_version,
                surgmoe_shared::PROTOCOL_VERSION
            );
        }
        Ok(_) => {}
    }
    match api::whoami(token).await {
        Err(api::WhoAmIError::Refused(reason)) => {
            format!("the server refused this console's token: {reason}")
        }
        Err(api::WhoAmIError::Unreachable(reason)) => {
            format!("the server did not answer ({reason}); retrying")
        }
        Ok(_) => "the server refused the connection (it may be at its connection limit); retrying"
            .to_owned(),
    }
}

/// Opens (or resumes) the page's audio context: browsers allow it only after a gesture.
fn unlock_audio(audio: &Rc<RefCell<Option<web_sys::AudioContext>>>) {
    let mut slot = audio.borrow_mut();
    if slot.is_none() {
        *slot = web_sys::AudioContext::new().ok();
    }
    if let Some(context) = slot.as_ref()
        && context.state() != web_sys::AudioContextState::Running
    {
        let _ = context.resume();
    }
}

/// Sounds `alert`'s tones with oscillators (nothing to download). Before the page's first
/// gesture the context may still be suspended: the tones are then scheduled and silent, which
/// the status bar's sound indicator shows.
fn play(audio: &Rc<RefCell<Option<web_sys::AudioContext>>>, alert: Alert) {
    unlock_audio(audio);
    let slot = audio.borrow();
    let Some(context) = slot.as_ref() else {
        return;
    };
    let mut at = context.current_time() + 0.02;
    for &(frequency, duration_ms, pause_ms) in alert.tones() {
        let (Ok(oscillator), Ok(gain)) = (context.create_oscillator(), context.create_gain())
        else {
            return;
        };
        oscillator.set_type(web_sys::OscillatorType::Triangle);
        oscillator.frequency().set_value(frequency as f32);
        let end = at + duration_ms / 1000.0;
        let level = gain.gain();
        let _ = level.set_value_at_time(0.0, at);
        let _ = level.linear_ramp_to_value_at_time(0.3, at + 0.01);
        let _ = level.set_value_at_time(0.3, (end - 0.02).max(at + 0.01));
        let _ = level.linear_ramp_to_value_at_time(0.0, end);
        let _ = oscillator.connect_with_audio_node(&gain);
        let _ = gain.connect_with_audio_node(&context.destination());
        let _ = oscillator.start_with_when(at);
        let _ = oscillator.stop_with_when(end + 0.01);
        at = end + pause_ms / 1000.0;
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
    store
        .borrow_mut()
        .notices
        .show(Source::Abort, "abort sent; waiting for the server");
    let token = token.to_owned();
    spawn_local(async move {
        let result = api::abort_current(&token, ABORT_REASON).await;
        store
            .borrow_mut()
            .notices
            .show(Source::Abort, abort_notice(&result));
    });
}

/// The reason the console gives for an abort.
const ABORT_REASON: &str = "aborted at the console";

/// What the console says once the server has answered an abort.
pub fn abort_notice(result: &Result<RolloutStatus, String>) -> String {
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
