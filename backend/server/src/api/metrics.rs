//! `GET /metrics`: Prometheus text exposition of the loop's timing, the policy's latency, holds,
//! faults and the connected clients. Any valid token may read it (Prometheus sends one with
//! `authorization: {credentials: …}`); the numbers name no patient and no user.

use std::fmt::Write as _;
use std::sync::Arc;
use std::sync::atomic::Ordering;

use axum::extract::State;
use axum::http::header;
use axum::response::IntoResponse;
use surgmoe_runtime::live::JITTER_BUCKETS_US;

use crate::auth::Caller;
use crate::error::ApiFailure;
use crate::hub::{INFERENCE_BUCKETS_MS, Metrics};
use crate::state::AppState;

pub(crate) async fn metrics(
    State(state): State<Arc<AppState>>,
    _caller: Caller,
) -> Result<impl IntoResponse, ApiFailure> {
    let mut out = String::with_capacity(4096);
    gauge(
        &mut out,
        "surgmoe_up",
        "1 while the server answers; rig 1 when a live loop runs",
        &[(String::new(), 1.0)],
    );
    if let Some(audit) = state.audit().audit() {
        let (written, failed) = audit.counts();
        counter(
            &mut out,
            "surgmoe_audit_entries_total",
            "audit entries written",
            written,
        );
        counter(
            &mut out,
            "surgmoe_audit_failures_total",
            "audit entries that could not be written",
            failed,
        );
        counter(
            &mut out,
            "surgmoe_audit_shed_total",
            "refusals and logins not audited because the audit queue was half full (a flood)",
            audit.shed(),
        );
    }
    counter(
        &mut out,
        "surgmoe_auth_rate_limited_total",
        "authentications answered 429 (an address with too many failures)",
        state
            .rate_limited
            .load(std::sync::atomic::Ordering::Relaxed),
    );
    if let Some(hub) = state.hub() {
        render_live(&mut out, hub);
    }
    Ok((
        [(
            header::CONTENT_TYPE,
            "text/plain; version=0.0.4; charset=utf-8",
        )],
        out,
    ))
}

fn render_live(out: &mut String, hub: &crate::hub::Hub) {
    let snapshot = hub.snapshot();
    let jitter = snapshot.jitter;
    // The servo loop's lateness against its absolute deadlines, as a Prometheus histogram.
    let _ = writeln!(
        out,
        "# HELP surgmoe_servo_lateness_seconds how late servo cycles started against their deadlines"
    );
    let _ = writeln!(out, "# TYPE surgmoe_servo_lateness_seconds histogram");
    let mut cumulative = 0u64;
    for (edge_us, count) in JITTER_BUCKETS_US.iter().zip(jitter.counts.iter()) {
        cumulative += count;
        let _ = writeln!(
            out,
            "surgmoe_servo_lateness_seconds_bucket{{le=\"{}\"}} {cumulative}",
            *edge_us as f64 / 1e6
        );
    }
    let _ = writeln!(
        out,
        "surgmoe_servo_lateness_seconds_bucket{{le=\"+Inf\"}} {}",
        jitter.cycles
    );
    let _ = writeln!(
        out,
        "surgmoe_servo_lateness_seconds_count {}",
        jitter.cycles
    );
    counter(
        out,
        "surgmoe_servo_cycles_total",
        "servo cycles run",
        jitter.cycles,
    );
    counter(
        out,
        "surgmoe_servo_deadline_misses_total",
        "servo cycles that started more than one period late",
        jitter.missed,
    );
    let realtime = |flag: &std::sync::atomic::AtomicBool| {
        f64::from(u8::from(flag.load(std::sync::atomic::Ordering::Acquire)))
    };
    gauge(
        out,
        "surgmoe_thread_realtime",
        "1 where the loop's thread runs at real-time priority (SCHED_FIFO)",
        &[
            (
                "{thread=\"servo\"}".to_owned(),
                realtime(&hub.realtime.servo),
            ),
            (
                "{thread=\"policy\"}".to_owned(),
                realtime(&hub.realtime.policy),
            ),
        ],
    );
    gauge(
        out,
        "surgmoe_servo_lateness_max_seconds",
        "the largest lateness of a servo cycle start seen",
        &[(String::new(), jitter.max_us as f64 / 1e6)],
    );
    let inference = hub
        .metrics
        .inference
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner)
        .clone();
    let _ = writeln!(
        out,
        "# HELP surgmoe_inference_latency_seconds forward pass of the policy"
    );
    let _ = writeln!(out, "# TYPE surgmoe_inference_latency_seconds histogram");
    let mut cumulative = 0u64;
    for (edge_ms, count) in INFERENCE_BUCKETS_MS.iter().zip(inference.counts.iter()) {
        cumulative += count;
        let _ = writeln!(
            out,
            "surgmoe_inference_latency_seconds_bucket{{le=\"{}\"}} {cumulative}",
            edge_ms / 1e3
        );
    }
    let _ = writeln!(
        out,
        "surgmoe_inference_latency_seconds_bucket{{le=\"+Inf\"}} {}",
        inference.count
    );
    let _ = writeln!(
        out,
        "surgmoe_inference_latency_seconds_sum {}",
        inference.sum_ms / 1e3
    );
    let _ = writeln!(
        out,
        "surgmoe_inference_latency_seconds_count {}",
        inference.count
    );
    let stats = snapshot.stats;
    counter(
        out,
        "surgmoe_servo_moves_total",
        "servo cycles that commanded motion (this roll-out)",
        stats.moves,
    );
    counter(
        out,
        "surgmoe_servo_refusals_total",
        "moves refused by the limits, the RCM controller or the arm (this roll-out)",
        stats.refusals,
    );
    let causes = hub
        .metrics
        .causes
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner)
        .clone();
    let _ = writeln!(
        out,
        "# HELP surgmoe_supervisor_events_total holds and faults by cause"
    );
    let _ = writeln!(out, "# TYPE surgmoe_supervisor_events_total counter");
    for (cause, count) in causes {
        let _ = writeln!(
            out,
            "surgmoe_supervisor_events_total{{cause=\"{cause}\"}} {count}"
        );
    }
    if let Some(recorder) = hub.recorder() {
        let status = recorder.status();
        counter(
            out,
            "surgmoe_recording_episodes_total",
            "episodes committed to the recording",
            status.episodes,
        );
        counter(
            out,
            "surgmoe_recording_frames_dropped_total",
            "frames the recorder could not keep up with",
            status.frames_dropped,
        );
        gauge(
            out,
            "surgmoe_recording_write_failed",
            "1 after a recording write failed (the roll-out was faulted)",
            &[(String::new(), f64::from(u8::from(status.error.is_some())))],
        );
    }
    render_clients(out, &hub.metrics, &hub.video);
}

fn render_clients(out: &mut String, metrics: &Metrics, video: &crate::video::VideoStreams) {
    let _ = writeln!(
        out,
        "# HELP surgmoe_clients connected WebSocket clients by channel and role"
    );
    let _ = writeln!(out, "# TYPE surgmoe_clients gauge");
    for (channel, name) in [(0, "stream"), (1, "control")] {
        for (role, role_name) in [(0, "operator"), (1, "supervisor"), (2, "viewer")] {
            let _ = writeln!(
                out,
                "surgmoe_clients{{channel=\"{name}\",role=\"{role_name}\"}} {}",
                metrics.clients[channel][role].load(Ordering::Relaxed)
            );
        }
    }
    let _ = writeln!(
        out,
        "# HELP surgmoe_stream_client_frames_dropped_total frames a stream client skipped, per connection"
    );
    let _ = writeln!(
        out,
        "# TYPE surgmoe_stream_client_frames_dropped_total counter"
    );
    let clients = metrics
        .stream_clients
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner)
        .clone();
    for (session, client) in &clients {
        let _ = writeln!(
            out,
            "surgmoe_stream_client_frames_dropped_total{{session=\"{session}\",role=\"{}\"}} {}",
            crate::auth::role_name(client.role),
            client.frames_dropped.load(Ordering::Relaxed)
        );
    }
    let _ = writeln!(
        out,
        "# HELP surgmoe_stream_client_frames_sent_total frames sent to a stream client, per connection"
    );
    let _ = writeln!(
        out,
        "# TYPE surgmoe_stream_client_frames_sent_total counter"
    );
    for (session, client) in &clients {
        let _ = writeln!(
            out,
            "surgmoe_stream_client_frames_sent_total{{session=\"{session}\",role=\"{}\"}} {}",
            crate::auth::role_name(client.role),
            client.frames_sent.load(Ordering::Relaxed)
        );
    }
    let _ = writeln!(
        out,
        "# HELP surgmoe_stream_client_frames_behind encoded frames a stream client has not been given yet (a stalled socket grows it)"
    );
    let _ = writeln!(out, "# TYPE surgmoe_stream_client_frames_behind gauge");
    let encoded = metrics.frames_encoded.load(Ordering::Relaxed);
    for (session, client) in &clients {
        let _ = writeln!(
            out,
            "surgmoe_stream_client_frames_behind{{session=\"{session}\",role=\"{}\"}} {}",
            crate::auth::role_name(client.role),
            client.behind(match client.video {
                surgmoe_shared::video::StreamVideo::Jpeg => encoded,
                surgmoe_shared::video::StreamVideo::H264 { kbps } => video.seq(kbps),
            })
        );
    }
    let _ = writeln!(
        out,
        "# HELP surgmoe_stream_encode_seconds time spent encoding the stream's display view (jpeg: both eyes; h264: one picture for every bitrate rung)"
    );
    let _ = writeln!(out, "# TYPE surgmoe_stream_encode_seconds summary");
    for (codec, durations) in [
        ("jpeg", &metrics.jpeg_encode),
        ("h264", &metrics.h264_encode),
    ] {
        let _ = writeln!(
            out,
            "surgmoe_stream_encode_seconds_sum{{codec=\"{codec}\"}} {}",
            durations.total_ns.load(Ordering::Relaxed) as f64 / 1e9
        );
        let _ = writeln!(
            out,
            "surgmoe_stream_encode_seconds_count{{codec=\"{codec}\"}} {}",
            durations.count.load(Ordering::Relaxed)
        );
    }
    for (name, help, value) in [
        (
            "surgmoe_stream_frames_encoded_total",
            "stereo frames encoded for the stream",
            &metrics.frames_encoded,
        ),
        (
            "surgmoe_stream_video_units_encoded_total",
            "H.264 access units encoded for the stream, all bitrate rungs",
            &metrics.video_units_encoded,
        ),
        (
            "surgmoe_stream_video_encode_failures_total",
            "H.264 pictures a rung could not encode",
            &metrics.video_encode_failures,
        ),
        (
            "surgmoe_stream_video_pictures_skipped_total",
            "pictures the H.264 encoders skipped (the previous still being encoded)",
            &metrics.video_pictures_skipped,
        ),
        (
            "surgmoe_stream_frames_sent_total",
            "stereo frames sent, all clients",
            &metrics.frames_sent,
        ),
        (
            "surgmoe_stream_frames_not_encoded_total",
            "frames the encoder skipped for a newer one",
            &metrics.frames_not_encoded,
        ),
        (
            "surgmoe_stream_frames_dropped_total",
            "stereo frames a slow client skipped, all clients",
            &metrics.frames_dropped,
        ),
        (
            "surgmoe_stream_notices_dropped_total",
            "ordered notices a lagging client lost",
            &metrics.notices_dropped,
        ),
        (
            "surgmoe_stream_frame_encode_failures_total",
            "frames that could not be encoded",
            &metrics.frame_encode_failures,
        ),
        (
            "surgmoe_hub_events_lagged_total",
            "supervisor events the hub lost and reconciled",
            &metrics.events_lagged,
        ),
        (
            "surgmoe_telemetry_invalid_total",
            "telemetry ticks skipped because a value was not finite",
            &metrics.telemetry_invalid,
        ),
    ] {
        counter(out, name, help, value.load(Ordering::Relaxed));
    }
}

fn counter(out: &mut String, name: &str, help: &str, value: u64) {
    let _ = writeln!(out, "# HELP {name} {help}");
    let _ = writeln!(out, "# TYPE {name} counter");
    let _ = writeln!(out, "{name} {value}");
}

fn gauge(out: &mut String, name: &str, help: &str, values: &[(String, f64)]) {
    let _ = writeln!(out, "# HELP {name} {help}");
    let _ = writeln!(out, "# TYPE {name} gauge");
    for (labels, value) in values {
        let _ = writeln!(out, "{name}{labels} {value}");
    }
}
