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

/// The caller and the live loop of an upgrade request, or the refusal to answer it with.
async fn admit(
    state: &Arc<AppState>,
    headers: &HeaderMap,
    path: &str,
) -> Result<(Caller, Arc<Hub>), Response> {
    let caller = authenticate(state, headers, path)
        .await
        .map_err(IntoResponse::into_response)?;
    let hub = state.live().map_err(IntoResponse::into_response)?;
    Ok((caller, Arc::clone(hub)))
}
