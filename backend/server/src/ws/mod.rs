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

/// The caller and the live loop of an upgrade request, or the refusal to answer it with.
async fn admit(
    state: &Arc<AppState>,
    headers: &HeaderMap,
    path: &str,
    peer: crate::auth::Peer,
) -> Result<(Caller, Arc<Hub>), Response> {
    let caller = authenticate(state, headers, path, peer)
        .await
        .map_err(IntoResponse::into_response)?;
    let hub = state.live().map_err(IntoResponse::into_response)?;
    Ok((caller, Arc::clone(hub)))
}
