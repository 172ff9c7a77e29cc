//! WebSockets: `/ws/stream` (video, telemetry, predictions, events) and `/ws/control` (deadman,
//! approve, abort), one module each (DESIGN §9).

pub mod control;
pub mod stream;

use std::sync::Arc;

use axum::http::HeaderMap;
use axum::response::{IntoResponse, Response};

use crate::access::authenticate;
use crate::auth::Caller;
use crate::hub::Hub;
use crate::state::AppState;

/// The largest message a client may send on either socket: the protocol's largest client
/// message (an abort with its reason) is well under 1 KiB; axum's default would be 64 MiB. A
/// bigger one closes the connection (the transport refuses it before any parsing).
pub const MAX_CLIENT_MESSAGE_BYTES: usize = 16 * 1024;

/// WebSockets open at once, both channels together: a console uses two, the bench 32 viewers;
/// beyond it an upgrade is answered `503` (each socket costs the hub an encoder's attention).
pub const MAX_SOCKETS: usize = 128;

/// One of the [`MAX_SOCKETS`] places, given back when the socket's session ends (or its upgrade
/// never completes).
#[derive(Debug)]
pub struct SocketSlot(Arc<std::sync::atomic::AtomicUsize>);

impl Drop for SocketSlot {
    fn drop(&mut self) {
        self.0.fetch_sub(1, std::sync::atomic::Ordering::AcqRel);
    }
}

/// The caller, the live loop and a socket place for an upgrade request, or the refusal to
/// answer it with.
async fn admit(
    state: &Arc<AppState>,
    headers: &HeaderMap,
    path: &str,
    peer: crate::auth::Peer,
) -> Result<(Caller, Arc<Hub>, SocketSlot), Response> {
    let caller = authenticate(state, headers, path, peer)
        .await
        .map_err(IntoResponse::into_response)?;
    let hub = state.live().map_err(IntoResponse::into_response)?;
    let open = state.sockets();
    if open.fetch_add(1, std::sync::atomic::Ordering::AcqRel) >= MAX_SOCKETS {
        open.fetch_sub(1, std::sync::atomic::Ordering::AcqRel);
        return Err(crate::error::ApiFailure::new(
            axum::http::StatusCode::SERVICE_UNAVAILABLE,
            surgmoe_shared::message::ErrorCode::Internal,
            &format!("{MAX_SOCKETS} WebSockets are open; retry when one closes"),
        )
        .into_response());
    }
    Ok((caller, Arc::clone(hub), SocketSlot(Arc::clone(open))))
}
