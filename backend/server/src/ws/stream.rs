//! `/ws/stream`: stereo frames (binary), telemetry, predictions, roll-out updates and supervisor
//! events (JSON text) for every authenticated role.
//!
//! Each value is encoded once by the hub and shared; this task only forwards. Frames, telemetry
//! and predictions come from watches, so a client whose socket is slow gets the newest value when
//! it is ready and skips the rest (the frame-index gap is its drop count); notices come from a
//! bounded broadcast, and a client that falls behind by more than its length loses the oldest
//! (counted) and carries on. Nothing a client does can slow the loop.
//!
//! A viewer that asks for H.264 (`?video=h264&max_kbps=N`) gets the access units of its rung
//! instead of the JPEG frames, from a bounded broadcast: a viewer that falls behind by more than
//! its length loses frames, and since a lost access unit breaks the pictures after it, it then
//! skips to the next key frame (and asks the encoder for one).

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};

use axum::extract::rejection::QueryRejection;
use axum::extract::ws::{Message, Utf8Bytes, WebSocket, WebSocketUpgrade};
use axum::extract::{Query, State};
use axum::http::HeaderMap;
use axum::response::Response;
use futures_util::{SinkExt as _, StreamExt as _};
use surgmoe_shared::message::{ErrorCode, ErrorNotice, Hello, ServerMessage, WireMessage as _};
use tokio::sync::broadcast::error::RecvError;

use crate::audit::AuditKind;
use crate::auth::{Caller, WS_PROTOCOL};
use crate::error::ApiFailure;
use crate::hub::{Channel, ClientCounters, Hub, role_index};
use crate::state::AppState;
use crate::video::{VideoMessage, VideoSubscription};
use axum::http::StatusCode;
use axum::response::IntoResponse as _;
use surgmoe_shared::video::{StreamQuery, StreamVideo};

/// `GET /ws/stream`: authenticate, read the query, then upgrade.
pub(crate) async fn upgrade(
    State(state): State<Arc<AppState>>,
    headers: HeaderMap,
    axum::Extension(peer): axum::Extension<crate::auth::Peer>,
    query: Result<Query<StreamQuery>, QueryRejection>,
    ws: WebSocketUpgrade,
) -> Response {
    // The token first: an unauthenticated caller learns nothing about the query.
    let (caller, hub, slot) = match super::admit(&state, &headers, "/ws/stream", peer).await {
        Ok(admitted) => admitted,
        Err(refused) => return refused,
    };
    let video = match query
        .map_err(|e| e.body_text())
        .and_then(|Query(q)| q.settle().map_err(|e| e.to_string()))
    {
        Ok(video) => video,
        Err(message) => {
            return ApiFailure::new(
                StatusCode::BAD_REQUEST,
                ErrorCode::InvalidRequest,
                &format!("/ws/stream: {message}"),
            )
            .into_response();
        }
    };
    // Refused before the upgrade, so the client hears why (a browser's WebSocket does not show
    // the body; the console asks the health route what the server encodes).
    let (subscription, rung) = match video {
        StreamVideo::Jpeg => (None, None),
        StreamVideo::H264 { kbps } => match hub.video.join(kbps) {
            // The place is given back when the guard goes: with the session, or with the
            // callback of an upgrade that never completes.
            Ok(subscription) => (Some(subscription), Some(Rung(Arc::clone(&hub), kbps))),
            Err(error) => {
                return ApiFailure::new(
                    StatusCode::NOT_IMPLEMENTED,
                    ErrorCode::InvalidRequest,
                    &error.to_string(),
                )
                .into_response();
            }
        },
    };
    ws.protocols([WS_PROTOCOL])
        .max_message_size(super::MAX_CLIENT_MESSAGE_BYTES)
        .max_frame_size(super::MAX_CLIENT_MESSAGE_BYTES)
        .on_upgrade(move |socket| async move {
            let _slot = slot;
            let _rung = rung;
            run(socket, state, hub, caller, video, subscription).await;
        })
}

/// A viewer's place on an H.264 rung, given back however the session ends.
struct Rung(Arc<Hub>, u32);

impl Drop for Rung {
    fn drop(&mut self) {
        self.0.video.leave(self.1);
    }
}

async fn run(
    socket: WebSocket,
    state: Arc<AppState>,
    hub: Arc<Hub>,
    caller: Caller,
    video: StreamVideo,
    mut subscription: Option<VideoSubscription>,
) {
    let (mut sink, mut stream) = socket.split();
    let session = hub.new_session_id();
    let counters = Arc::new(ClientCounters {
        role: caller.role,
        video,
        frames_sent: AtomicU64::new(0),
        frames_dropped: AtomicU64::new(0),
        last_seq: AtomicU64::new(0),
    });
    hub.metrics
        .stream_clients
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner)
        .insert(session.clone(), Arc::clone(&counters));
    hub.viewers_changed();
    let gauge = &hub.metrics.clients[Channel::Stream as usize][role_index(caller.role)];
    gauge.fetch_add(1, Ordering::Relaxed);
    state.audit().note(
        AuditKind::Action,
        "stream_connect",
        None,
        Some(&caller.user),
        Some(caller.role),
        &format!("session {session}, {}", describe(video)),
    );

    let mut frames = hub.frames();
    let mut telemetry = hub.telemetry();
    let mut predictions = hub.predictions();
    let mut notices = hub.notices();
    // What is already there goes out first; after that, only changes.
    frames.mark_changed();
    telemetry.mark_changed();
    predictions.mark_changed();
    let mut last_frame: Option<u64> = None;
    // H.264: the last access unit handed on, and whether the viewer waits for a key frame (at
    // the start, and after it lost frames).
    let mut last_unit: Option<u64> = None;
    let mut awaiting_key = true;
    let hello = ServerMessage::Hello(Hello {
        server_version: crate::VERSION.to_owned(),
        protocol_version: surgmoe_shared::PROTOCOL_VERSION,
        role: caller.role,
        session: session.clone(),
        video: Some(video),
    });
    let text = |m: &ServerMessage| Message::Text(Utf8Bytes::from(m.encode()));
    'session: {
        if sink.send(text(&hello)).await.is_err() {
            break 'session;
        }
        loop {
            let outgoing = tokio::select! {
                incoming = stream.next() => match incoming {
                    Some(Ok(Message::Text(_) | Message::Binary(_))) => text(&ServerMessage::Error(ErrorNotice {
                        request_id: None,
                        code: ErrorCode::BadMessage,
                        message: "/ws/stream is read-only; send control messages on /ws/control".to_owned(),
                    })),
                    Some(Ok(Message::Ping(_) | Message::Pong(_))) => continue,
                    Some(Ok(Message::Close(_)) | Err(_)) | None => break 'session,
                },
                notice = notices.recv() => match notice {
                    Ok(notice) => Message::Text(notice),
                    Err(RecvError::Lagged(lost)) => {
                        // A slow viewer: skip what it missed, never block the loop.
                        hub.metrics.notices_dropped.fetch_add(lost, Ordering::Relaxed);
                        continue;
                    }
                    Err(RecvError::Closed) => break 'session,
                },
                changed = telemetry.changed() => {
                    // A user removed from the config is gone within a telemetry period.
                    if changed.is_err() || !state.session_valid(&caller) { break 'session; }
                    match telemetry.borrow_and_update().clone() {
                        Some(t) => Message::Text(t),
                        None => continue,
                    }
                },
                changed = predictions.changed() => {
                    if changed.is_err() { break 'session; }
                    match predictions.borrow_and_update().clone() {
                        Some(p) => Message::Text(p),
                        None => continue,
                    }
                },
                unit = next_unit(&mut subscription) => match unit {
                    Ok(unit) => {
                        let lost = last_unit.map_or(0, |last| unit.seq.saturating_sub(last + 1));
                        last_unit = Some(unit.seq);
                        if lost > 0 {
                            awaiting_key = true;
                        }
                        if awaiting_key && !unit.key {
                            counters.frames_dropped.fetch_add(1, Ordering::Relaxed);
                            hub.metrics.frames_dropped.fetch_add(1, Ordering::Relaxed);
                            continue;
                        }
                        awaiting_key = false;
                        counters.last_seq.store(unit.seq, Ordering::Relaxed);
                        counters.frames_sent.fetch_add(1, Ordering::Relaxed);
                        hub.metrics.frames_sent.fetch_add(1, Ordering::Relaxed);
                        Message::Binary(unit.bytes)
                    }
                    Err(RecvError::Lagged(lost)) => {
                        counters.frames_dropped.fetch_add(lost, Ordering::Relaxed);
                        hub.metrics.frames_dropped.fetch_add(lost, Ordering::Relaxed);
                        awaiting_key = true;
                        if let Some(s) = &subscription {
                            hub.video.want_key_frame(s.kbps);
                        }
                        continue;
                    }
                    Err(RecvError::Closed) => break 'session,
                },
                changed = frames.changed(), if subscription.is_none() => {
                    if changed.is_err() { break 'session; }
                    let Some(frame) = frames.borrow_and_update().clone() else { continue };
                    if let Some(last) = last_frame
                        && frame.seq > last + 1
                    {
                        let skipped = frame.seq - last - 1;
                        counters.frames_dropped.fetch_add(skipped, Ordering::Relaxed);
                        hub.metrics.frames_dropped.fetch_add(skipped, Ordering::Relaxed);
                    }
                    last_frame = Some(frame.seq);
                    counters.frames_sent.fetch_add(1, Ordering::Relaxed);
                    counters.last_seq.store(frame.seq, Ordering::Relaxed);
                    hub.metrics.frames_sent.fetch_add(1, Ordering::Relaxed);
                    Message::Binary(frame.bytes)
                },
            };
            if sink.send(outgoing).await.is_err() {
                break 'session;
            }
        }
    }
    drop(subscription);
    gauge.fetch_sub(1, Ordering::Relaxed);
    hub.metrics
        .stream_clients
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner)
        .remove(&session);
    hub.viewers_changed();
    state.audit().note(
        AuditKind::Action,
        "stream_disconnect",
        None,
        Some(&caller.user),
        Some(caller.role),
        &format!(
            "session {session}: {} frames sent, {} skipped",
            counters.frames_sent.load(Ordering::Relaxed),
            counters.frames_dropped.load(Ordering::Relaxed)
        ),
    );
}

/// The next access unit of an H.264 viewer; never ready for a JPEG viewer.
async fn next_unit(
    subscription: &mut Option<VideoSubscription>,
) -> Result<VideoMessage, RecvError> {
    match subscription {
        Some(subscription) => subscription.units.recv().await,
        None => std::future::pending().await,
    }
}

fn describe(video: StreamVideo) -> String {
    match video {
        StreamVideo::Jpeg => "JPEG".to_owned(),
        StreamVideo::H264 { kbps } => format!("H.264 at {kbps} kbit/s"),
    }
}
