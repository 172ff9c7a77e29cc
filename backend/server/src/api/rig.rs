//! `/api/rig`: the arm itself. A stop the arm latched — the controller's safety system, the
//! servo program's watchdog, a refused target, a dead link (docs/robot.md has the table) —
//! faults the roll-out and stays latched: every new roll-out faults again until an operator
//! acknowledges it here, once its cause is gone. Acknowledging moves nothing.

use std::sync::Arc;

use axum::extract::State;
use axum::http::StatusCode;
use surgmoe_shared::message::Role;
use surgmoe_shared::rest::{ApiError, EndRolloutRequest};
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use crate::access::require;
use crate::api::rollouts::{action, reason_of, refused};
use crate::auth::Caller;
use crate::error::{ApiFailure, ApiJson};
use crate::hub::HubError;
use crate::state::AppState;

pub(crate) fn router() -> OpenApiRouter<Arc<AppState>> {
    OpenApiRouter::new().routes(routes!(acknowledge))
}

/// Clears a stop the arm latched, once its cause is gone (between roll-outs; nothing moves).
#[utoipa::path(post, path = "/rig/acknowledge", tag = "rig", security(("bearer" = [])),
    request_body = EndRolloutRequest,
    responses(
        (status = 204, description = "acknowledged: the arm holds, and the next approved roll-out may move it"),
        (status = 400, description = "malformed body or empty reason", body = ApiError),
        (status = 401, description = "no valid token", body = ApiError),
        (status = 403, description = "not an operator", body = ApiError),
        (status = 409, description = "a roll-out is in progress, or the cause is still present", body = ApiError),
        (status = 413, description = "body over 64 KiB", body = ApiError),
        (status = 415, description = "not application/json", body = ApiError),
        (status = 503, description = "no rig, or the loop is busy", body = ApiError),
    ))]
async fn acknowledge(
    State(state): State<Arc<AppState>>,
    caller: Caller,
    body: Result<ApiJson<EndRolloutRequest>, ApiFailure>,
) -> Result<StatusCode, ApiFailure> {
    require(
        &state,
        &caller,
        &[Role::Operator],
        "acknowledge an arm fault",
    )?;
    let reason = reason_of(&state, &caller, None, body)?;
    let hub = state.live()?;
    // Acknowledging a fault goes on the record with its reason, or not at all.
    hub.audit_writable()
        .map_err(|e| refused(&state, &caller, None, e.into()))?;
    hub.acknowledge_fault(&caller.user, &reason)
        .await
        .map_err(|e| refused(&state, &caller, None, HubError::Command(e).into()))?;
    action(&state, &caller, "fault_acknowledged", None, &reason);
    Ok(StatusCode::NO_CONTENT)
}
