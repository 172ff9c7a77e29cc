//! `/ws/stream`: stereo frames (binary), telemetry, predictions, roll-out updates and supervisor
//! events (JSON text) for every authenticated role.
//!
//! Each value is encoded once by the hub and shared; this task only forwards. Frames, telemetry
//! and predictions come from watches, so a client whose socket is slow gets the newest value when
//! it is ready and skips the rest (the frame-index gap is its drop count); notices come from a
//! bounded broadcast, and a client that falls behind by more than its length loses the oldest
//! (counted) and carries on. Nothing a client does can slow the loop.

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};

use axum::extract::State;
use axum::extract::ws::{Message, Utf8Bytes, WebSocket, WebSocketUpgrade};
use axum::http::HeaderMap;
use axum::response::Response;
use futures_util::{SinkExt as _, StreamExt as _};
use surgmoe_shared::message::{ErrorCode, ErrorNotice, Hello, ServerMessage, WireMessage as _};
use tokio::sync::broadcast::error::RecvError;

use crate::audit::AuditKind;
use crate::auth::{Caller, WS_PROTOCOL};
use crate::hub::{Channel, ClientCounters, Hub, role_index};
use crate::state::AppState;

/// `GET /ws/stream`: authenticate, then upgrade.
pub(crate) async fn upgrade(
    State(state): State<Arc<AppState>>,
    headers: HeaderMap,
    axum::Extension(peer): axum::Extension<crate::auth::Peer>,
    ws: WebSocketUpgrade,
) -> Response {
    match super::admit(&state, &headers, "/ws/stream", peer).await {
        Ok((caller, hub, slot)) => ws
            .protocols([WS_PROTOCOL])
            .max_message_size(super::MAX_CLIENT_MESSAGE_BYTES)
            .max_frame_size(super::MAX_CLIENT_MESSAGE_BYTES)
            .on_upgrade(move |socket| async move {
                let _slot = slot;
                run(socket, state, hub, caller).await;
            }),
        Err(refused) => refused,
    }
}

async fn run(socket: WebSocket, state: Arc<AppState>, hub: Arc<Hub>, caller: Caller) {
    let (mut sink, mut stream) = socket.split();
    let session = hub.new_session_id();
    let counters = Arc::new(ClientCounters {
        role: caller.role,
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
        &format!("session {session}"),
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
    let hello = ServerMessage::Hello(Hello {
        server_version: crate::VERSION.to_owned(),
        protocol_version: surgmoe_shared::PROTOCOL_VERSION,
        role: caller.role,
        session: session.clone(),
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
                changed = frames.changed() => {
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
