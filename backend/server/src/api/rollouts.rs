//! `/api/rollouts`: how the console and other OR software create, approve, stop and abort
//! roll-outs, and read their state and the supervisor's events.
//!
//! Who may do what: create, approve and stop need an operator; abort an operator or a
//! supervisor; reading needs any valid token. Approving over REST also needs the control lease
//! when an operator's console holds it (the operator at the console must not be surprised by an
//! approval from elsewhere). Approval alone never moves the arm: the deadman must be pressed too.

use std::sync::Arc;

use axum::Json;
use axum::extract::{Path, State};
use axum::http::StatusCode;
use surgmoe_shared::message::{ErrorCode, Role};
use surgmoe_shared::rest::{
    ApproveRequest, EndRolloutRequest, RolloutEvents, RolloutList, RolloutStatus,
    StartRolloutRequest,
};
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use crate::access::require;
use crate::audit::AuditKind;
use crate::auth::Caller;
use crate::error::{ApiFailure, ApiJson};
use crate::state::AppState;
use surgmoe_shared::rest::ApiError;

/// The longest reason an abort or a stop may give.
pub const MAX_REASON_CHARS: usize = 500;

pub(crate) fn router() -> OpenApiRouter<Arc<AppState>> {
    OpenApiRouter::new()
        .routes(routes!(create, list))
        .routes(routes!(one))
        .routes(routes!(events))
        .routes(routes!(approve))
        .routes(routes!(abort))
        .routes(routes!(abort_current))
        .routes(routes!(stop))
}

pub(crate) fn action(
    state: &AppState,
    caller: &Caller,
    code: &str,
    rollout_id: Option<&str>,
    detail: &str,
) {
    state.audit().note(
        AuditKind::Action,
        code,
        rollout_id,
        Some(&caller.user),
        Some(caller.role),
        detail,
    );
}

pub(crate) fn refused(
    state: &AppState,
    caller: &Caller,
    rollout_id: Option<&str>,
    failure: ApiFailure,
) -> ApiFailure {
    state.audit().note(
        AuditKind::Refusal,
        code_name(failure.body.code),
        rollout_id,
        Some(&caller.user),
        Some(caller.role),
        &failure.body.message,
    );
    failure
}

pub(crate) const fn code_name(code: ErrorCode) -> &'static str {
    match code {
        ErrorCode::BadMessage => "bad_message",
        ErrorCode::Unauthorized => "unauthorized",
        ErrorCode::Forbidden => "forbidden",
        ErrorCode::LeaseHeld => "lease_held",
        ErrorCode::InvalidState => "invalid_state",
        ErrorCode::NotFound => "not_found",
        ErrorCode::InvalidRequest => "invalid_request",
        ErrorCode::Internal => "internal",
        ErrorCode::RateLimited => "rate_limited",
    }
}

/// The checked reason of a stop or abort body; a refusal is audited.
pub(crate) fn reason_of(
    state: &AppState,
    caller: &Caller,
    rollout_id: Option<&str>,
    body: Result<ApiJson<EndRolloutRequest>, ApiFailure>,
) -> Result<String, ApiFailure> {
    body.and_then(|ApiJson(request)| {
        check_reason(&request.reason)?;
        Ok(request.reason)
    })
    .map_err(|f| refused(state, caller, rollout_id, f))
}

fn check_reason(reason: &str) -> Result<(), ApiFailure> {
    if reason.trim().is_empty() || reason.chars().count() > MAX_REASON_CHARS {
        return Err(ApiFailure::new(
            StatusCode::BAD_REQUEST,
            ErrorCode::InvalidRequest,
            &format!("reason must be 1 to {MAX_REASON_CHARS} characters"),
        ));
    }
    Ok(())
}

/// Creates a roll-out on the server's rig and policy; it waits for approval (nothing moves).
#[utoipa::path(post, path = "/rollouts", tag = "rollouts", security(("bearer" = [])),
    request_body = StartRolloutRequest,
    responses(
        (status = 201, description = "created, awaiting approval", body = RolloutStatus),
        (status = 400, description = "malformed body or refused values", body = ApiError),
        (status = 401, description = "no valid token", body = ApiError),
        (status = 403, description = "not an operator", body = ApiError),
        (status = 409, description = "a roll-out is still live, or the server runs another source or policy", body = ApiError),
        (status = 413, description = "body over 64 KiB", body = ApiError),
        (status = 415, description = "not application/json", body = ApiError),
        (status = 503, description = "no rig, or the loop is busy", body = ApiError),
    ))]
async fn create(
    State(state): State<Arc<AppState>>,
    caller: Caller,
    body: Result<ApiJson<StartRolloutRequest>, ApiFailure>,
) -> Result<(StatusCode, Json<RolloutStatus>), ApiFailure> {
    require(&state, &caller, &[Role::Operator], "create a roll-out")?;
    let ApiJson(request) = body.map_err(|f| refused(&state, &caller, None, f))?;
    let hub = state.live()?;
    let status = hub
        .create(&request, &caller)
        .await
        .map_err(|e| refused(&state, &caller, None, e.into()))?;
    action(
        &state,
        &caller,
        "create",
        Some(&status.id),
        &format!(
            "created (time limit {:?} s, note {:?})",
            request.max_duration_s, request.note
        ),
    );
    Ok((StatusCode::CREATED, Json(status)))
}

/// Every roll-out of this server run, oldest first.
#[utoipa::path(get, path = "/rollouts", tag = "rollouts", security(("bearer" = [])),
    responses(
        (status = 200, description = "the roll-outs", body = RolloutList),
        (status = 401, description = "no valid token", body = ApiError),
        (status = 503, description = "no rig", body = ApiError),
    ))]
async fn list(
    State(state): State<Arc<AppState>>,
    _caller: Caller,
) -> Result<Json<RolloutList>, ApiFailure> {
    Ok(Json(RolloutList {
        rollouts: state.live()?.list(),
    }))
}

/// One roll-out; the current one's state as the loop has it now.
#[utoipa::path(get, path = "/rollouts/{rollout_id}", tag = "rollouts", security(("bearer" = [])),
    params(("rollout_id" = String, Path, description = "`r-000001`, …")),
    responses(
        (status = 200, description = "the roll-out", body = RolloutStatus),
        (status = 401, description = "no valid token", body = ApiError),
        (status = 404, description = "no such roll-out", body = ApiError),
        (status = 503, description = "no rig", body = ApiError),
    ))]
async fn one(
    State(state): State<Arc<AppState>>,
    _caller: Caller,
    Path(rollout_id): Path<String>,
) -> Result<Json<RolloutStatus>, ApiFailure> {
    Ok(Json(state.live()?.status(&rollout_id)?))
}

/// The supervisor's decisions in a roll-out, oldest first.
#[utoipa::path(get, path = "/rollouts/{rollout_id}/events", tag = "rollouts", security(("bearer" = [])),
    params(("rollout_id" = String, Path, description = "`r-000001`, …")),
    responses(
        (status = 200, description = "the events", body = RolloutEvents),
        (status = 401, description = "no valid token", body = ApiError),
        (status = 404, description = "no such roll-out", body = ApiError),
        (status = 503, description = "no rig", body = ApiError),
    ))]
async fn events(
    State(state): State<Arc<AppState>>,
    _caller: Caller,
    Path(rollout_id): Path<String>,
) -> Result<Json<RolloutEvents>, ApiFailure> {
    let (events, dropped) = state.live()?.events(&rollout_id)?;
    Ok(Json(RolloutEvents {
        rollout_id,
        events,
        dropped,
    }))
}

/// Approves the request for approval the roll-out waits at (the start, or a phase gate), named
/// by its `approval_id`. Only the operator whose console holds the control lease (whose deadman
/// it is) may approve. The arm moves only while that deadman is pressed as well.
#[utoipa::path(post, path = "/rollouts/{rollout_id}/approve", tag = "rollouts", security(("bearer" = [])),
    params(("rollout_id" = String, Path, description = "`r-000001`, …")),
    request_body = ApproveRequest,
    responses(
        (status = 200, description = "approved (or a retry of an approval already granted)", body = RolloutStatus),
        (status = 400, description = "malformed body", body = ApiError),
        (status = 401, description = "no valid token", body = ApiError),
        (status = 403, description = "not an operator", body = ApiError),
        (status = 404, description = "no such roll-out", body = ApiError),
        (status = 409, description = "nothing to approve, another request for approval is pending, or the caller does not hold the control lease", body = ApiError),
        (status = 413, description = "body over 64 KiB", body = ApiError),
        (status = 415, description = "not application/json", body = ApiError),
        (status = 503, description = "no rig, or the loop is busy", body = ApiError),
    ))]
async fn approve(
    State(state): State<Arc<AppState>>,
    caller: Caller,
    Path(rollout_id): Path<String>,
    body: Result<ApiJson<ApproveRequest>, ApiFailure>,
) -> Result<Json<RolloutStatus>, ApiFailure> {
    require(&state, &caller, &[Role::Operator], "approve a roll-out")?;
    let ApiJson(request) = body.map_err(|f| refused(&state, &caller, Some(&rollout_id), f))?;
    let hub = state.live()?;
    let lease_refusal = match hub.lease() {
        Some(lease) if lease.user == caller.user => None,
        Some(lease) => Some(format!(
            "{} holds the control lease at the console; only that operator may approve",
            lease.user
        )),
        None => Some(
            "no console holds the control lease, so no deadman can follow the approval; approve from the console that holds it"
                .to_owned(),
        ),
    };
    if let Some(message) = lease_refusal {
        return Err(refused(
            &state,
            &caller,
            Some(&rollout_id),
            ApiFailure::new(StatusCode::CONFLICT, ErrorCode::LeaseHeld, &message),
        ));
    }
    let status = hub
        .approve(&rollout_id, request.approval_id, &caller)
        .await
        .map_err(|e| refused(&state, &caller, Some(&rollout_id), e.into()))?;
    action(
        &state,
        &caller,
        "approve",
        Some(&rollout_id),
        "approved over REST",
    );
    Ok(Json(status))
}

/// Aborts the live roll-out: the arm stops and the roll-out ends. Never refused for naming a
/// roll-out that has ended (the live one is aborted), for a busy loop or for a bad body (the
/// reason is then noted as refused); aborting a roll-out that has already ended answers its
/// status.
#[utoipa::path(post, path = "/rollouts/{rollout_id}/abort", tag = "rollouts", security(("bearer" = [])),
    params(("rollout_id" = String, Path, description = "`r-000001`, …; any id aborts the live roll-out")),
    request_body(content = Option<serde_json::Value>, content_type = "application/json",
        description = "`{\"reason\": \"...\"}` (EndRolloutRequest); any body is accepted: a missing or bad one is noted as refused and the abort goes ahead"),
    responses(
        (status = 200, description = "aborted (or had already ended)", body = RolloutStatus),
        (status = 401, description = "no valid token", body = ApiError),
        (status = 403, description = "a viewer", body = ApiError),
        (status = 409, description = "there is no roll-out", body = ApiError),
        (status = 503, description = "no rig, or the loop did not confirm within 1 s (the abort stays latched)", body = ApiError),
    ))]
async fn abort(
    State(state): State<Arc<AppState>>,
    caller: Caller,
    Path(rollout_id): Path<String>,
    body: Result<ApiJson<EndRolloutRequest>, ApiFailure>,
) -> Result<Json<RolloutStatus>, ApiFailure> {
    abort_live(&state, &caller, Some(&rollout_id), body).await
}

/// Aborts whatever roll-out is live, without naming it (the console's and OR software's panic
/// path); the same rules as the abort by id.
#[utoipa::path(post, path = "/rollouts/current/abort", tag = "rollouts", security(("bearer" = [])),
    request_body(content = Option<serde_json::Value>, content_type = "application/json",
        description = "`{\"reason\": \"...\"}` (EndRolloutRequest); any body is accepted: a missing or bad one is noted as refused and the abort goes ahead"),
    responses(
        (status = 200, description = "aborted (or had already ended)", body = RolloutStatus),
        (status = 401, description = "no valid token", body = ApiError),
        (status = 403, description = "a viewer", body = ApiError),
        (status = 409, description = "there is no roll-out", body = ApiError),
        (status = 503, description = "no rig, or the loop did not confirm within 1 s (the abort stays latched)", body = ApiError),
    ))]
async fn abort_current(
    State(state): State<Arc<AppState>>,
    caller: Caller,
    body: Result<ApiJson<EndRolloutRequest>, ApiFailure>,
) -> Result<Json<RolloutStatus>, ApiFailure> {
    abort_live(&state, &caller, None, body).await
}

async fn abort_live(
    state: &AppState,
    caller: &Caller,
    named: Option<&str>,
    body: Result<ApiJson<EndRolloutRequest>, ApiFailure>,
) -> Result<Json<RolloutStatus>, ApiFailure> {
    require(
        state,
        caller,
        &[Role::Operator, Role::Supervisor],
        "abort a roll-out",
    )?;
    let hub = state.live()?;
    // A body that is missing, malformed or has a bad reason does not stop the abort: it is
    // refused (audited) and the roll-out is aborted with a note saying so.
    let reason = reason_of(state, caller, named, body).unwrap_or_else(|refusal| {
        format!(
            "aborted over REST; its reason was refused: {}",
            refusal.body.message
        )
    });
    let status = hub
        .abort(named, caller, &reason)
        .await
        .map_err(|e| refused(state, caller, named, e.into()))?;
    action(state, caller, "abort", Some(&status.id), &reason);
    Ok(Json(status))
}

/// Ends the roll-out normally (completed): the arm stops.
#[utoipa::path(post, path = "/rollouts/{rollout_id}/stop", tag = "rollouts", security(("bearer" = [])),
    params(("rollout_id" = String, Path, description = "`r-000001`, …")),
    request_body = EndRolloutRequest,
    responses(
        (status = 200, description = "stopped", body = RolloutStatus),
        (status = 400, description = "malformed body or empty reason", body = ApiError),
        (status = 401, description = "no valid token", body = ApiError),
        (status = 403, description = "not an operator", body = ApiError),
        (status = 404, description = "no such roll-out", body = ApiError),
        (status = 409, description = "the roll-out has ended", body = ApiError),
        (status = 413, description = "body over 64 KiB", body = ApiError),
        (status = 415, description = "not application/json", body = ApiError),
        (status = 503, description = "no rig, or the loop is busy", body = ApiError),
    ))]
async fn stop(
    State(state): State<Arc<AppState>>,
    caller: Caller,
    Path(rollout_id): Path<String>,
    body: Result<ApiJson<EndRolloutRequest>, ApiFailure>,
) -> Result<Json<RolloutStatus>, ApiFailure> {
    require(&state, &caller, &[Role::Operator], "stop a roll-out")?;
    let reason = reason_of(&state, &caller, Some(&rollout_id), body)?;
    let hub = state.live()?;
    let status = hub
        .stop(&rollout_id, &reason)
        .await
        .map_err(|e| refused(&state, &caller, Some(&rollout_id), e.into()))?;
    action(&state, &caller, "stop", Some(&rollout_id), &reason);
    Ok(Json(status))
}
