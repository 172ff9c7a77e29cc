//! Who may call: [`authenticate`] turns a request's token into a [`Caller`] (argon2 on the
//! blocking pool, verified tokens remembered), the [`Caller`] extractor does it for handlers, and
//! [`require`] refuses a role that may not act. Every refusal is audited.

use std::sync::Arc;

use axum::extract::FromRequestParts;
use axum::http::request::Parts;
use axum::http::{HeaderMap, StatusCode};
use surgmoe_shared::message::{ErrorCode, Role};
use surgmoe_shared::rest::ApiError;

use crate::audit::AuditKind;
use crate::auth::{Caller, Peer, role_name, token_of};
use crate::error::ApiFailure;
use crate::state::AppState;

pub(crate) fn unauthorized(message: &str) -> ApiFailure {
    ApiFailure::new(StatusCode::UNAUTHORIZED, ErrorCode::Unauthorized, message)
}

/// Authenticates the request's token; refusals are audited with the path.
pub async fn authenticate(
    state: &Arc<AppState>,
    headers: &HeaderMap,
    path: &str,
    peer: Peer,
) -> Result<Caller, ApiFailure> {
    let Some(token) = token_of(headers) else {
        state.audit().note(
            AuditKind::Refusal,
            "no_token",
            None,
            None,
            None,
            &format!("{path}: no token"),
        );
        return Err(unauthorized(
            "send `Authorization: Bearer <token>` (browsers: the WebSocket subprotocol `bearer.<token>`); `surgmoe users add` issues one",
        ));
    };
    if let Some(caller) = state.verified().get(&token, crate::users::unix_now_s()) {
        return Ok(caller);
    }
    // An address that keeps failing waits: its bad tokens would each cost an argon2
    // verification. Not audited one by one (the flood would be the audit's), counted instead.
    if !state.limiter().take(peer) {
        state
            .rate_limited
            .fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        // Answered late: a client that asks again at once (a flood) is held to a few requests
        // a second per connection instead of thousands, each costing the loop's machine a
        // request's handling. The wait is a timer, not work, and the connection caps bound
        // how many can wait.
        tokio::time::sleep(crate::auth::RATE_LIMITED_DELAY).await;
        return Err(ApiFailure::new(
            StatusCode::TOO_MANY_REQUESTS,
            ErrorCode::RateLimited,
            "too many failed authentications from this address; retry later",
        ));
    }
    let config = state.config();
    let generation = state.verified().generation();
    let checked = token.clone();
    let busy = || {
        ApiFailure::new(
            StatusCode::SERVICE_UNAVAILABLE,
            ErrorCode::Internal,
            "the server is busy verifying tokens; retry",
        )
    };
    let _permit = tokio::time::timeout(
        crate::auth::VERIFICATION_WAIT,
        state.verifications().acquire(),
    )
    .await
    .map_err(|_| busy())?
    .map_err(|_| busy())?;
    // argon2 is slow on purpose: verify off the async workers.
    let user = tokio::task::spawn_blocking(move || {
        config
            .verify_at(&checked, crate::users::unix_now_s())
            .map(|u| (u.name.clone(), u.role, u.expires_at_s, u.credential()))
    })
    .await
    .map_err(|_| ApiFailure {
        status: StatusCode::INTERNAL_SERVER_ERROR,
        body: ApiError {
            code: ErrorCode::Internal,
            message: "token verification failed".to_owned(),
        },
    })?;
    // The users may have been reloaded while argon2 ran: a removed user is not let in.
    let user = user.and_then(|(user, role, expiry, credential)| {
        let caller = Caller {
            user,
            role,
            credential,
        };
        if state.session_valid(&caller) {
            Ok((caller, expiry))
        } else {
            Err(crate::users::TokenRefusal::Invalid)
        }
    });
    match user {
        Ok((caller, expiry)) => {
            state.limiter().refund(peer);
            let role = caller.role;
            state.audit().note(
                AuditKind::Login,
                "login",
                None,
                Some(&caller.user),
                Some(role),
                path,
            );
            state
                .verified()
                .insert(token, caller.clone(), expiry, generation);
            Ok(caller)
        }
        Err(crate::users::TokenRefusal::Expired) => {
            state.audit().note(
                AuditKind::Refusal,
                "token_expired",
                None,
                None,
                None,
                &format!("{path}: a token past its expiry"),
            );
            Err(unauthorized(
                "the token has expired; `surgmoe users add` issues a new one (`users remove` the old user first)",
            ))
        }
        Err(crate::users::TokenRefusal::Invalid) => {
            // The name part of a wrong token says who it claims to be, not who it is.
            state.audit().note(
                AuditKind::Refusal,
                "bad_token",
                None,
                None,
                None,
                &format!("{path}: a token that does not verify"),
            );
            Err(unauthorized("the token is not valid"))
        }
    }
}

impl FromRequestParts<Arc<AppState>> for Caller {
    type Rejection = ApiFailure;

    async fn from_request_parts(
        parts: &mut Parts,
        state: &Arc<AppState>,
    ) -> Result<Caller, ApiFailure> {
        let peer = parts.extensions.get::<Peer>().copied().unwrap_or_default();
        authenticate(state, &parts.headers, parts.uri.path(), peer).await
    }
}

/// Refuses `caller` unless its role is one of `allowed`; audited.
pub fn require(
    state: &AppState,
    caller: &Caller,
    allowed: &[Role],
    action: &str,
) -> Result<(), ApiFailure> {
    if allowed.contains(&caller.role) {
        return Ok(());
    }
    state.audit().note(
        AuditKind::Refusal,
        "forbidden",
        None,
        Some(&caller.user),
        Some(caller.role),
        &format!("a {} may not {action}", role_name(caller.role)),
    );
    Err(ApiFailure::new(
        StatusCode::FORBIDDEN,
        ErrorCode::Forbidden,
        &format!("a {} may not {action}", role_name(caller.role)),
    ))
}
