//! Who is calling: bearer tokens, roles and the tokens that verified. The checks that turn a
//! request into a [`Caller`] (and audit every refusal) are in `access.rs`, above the state.
//!
//! A token travels as `Authorization: Bearer <token>` (REST and WebSocket clients that can set
//! headers) or, from a browser, as a WebSocket subprotocol `bearer.<token>` offered beside
//! [`WS_PROTOCOL`] (browsers cannot set headers on a WebSocket). argon2 is slow on purpose, so a
//! token that verified once is remembered (in memory, for this server run); a wrong token pays
//! the full price every time. Every refusal is audited.

use std::collections::HashMap;
use std::sync::Mutex;

use axum::http::{HeaderMap, header};
use surgmoe_shared::message::Role;

/// The WebSocket subprotocol of protocol v1; the server selects it when offered.
pub const WS_PROTOCOL: &str = "surgmoe.v1";
/// Prefix of the subprotocol that carries a browser's token.
pub const WS_TOKEN_PREFIX: &str = "bearer.";
/// Verified tokens remembered at most (a server has a handful of users).
const VERIFIED_CACHE: usize = 256;

/// The authenticated caller of a request.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Caller {
    pub user: String,
    pub role: Role,
}

pub const fn role_name(role: Role) -> &'static str {
    match role {
        Role::Operator => "operator",
        Role::Supervisor => "supervisor",
        Role::Viewer => "viewer",
    }
}

/// Tokens that verified, so heartbeats of a reconnecting console do not pay argon2 each time.
#[derive(Debug, Default)]
pub struct VerifiedTokens {
    tokens: Mutex<HashMap<String, Caller>>,
}

impl VerifiedTokens {
    pub(crate) fn get(&self, token: &str) -> Option<Caller> {
        self.tokens
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
            .get(token)
            .cloned()
    }

    /// Forgets every verified token (the users changed).
    pub(crate) fn clear(&self) {
        self.tokens
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
            .clear();
    }

    pub(crate) fn insert(&self, token: String, caller: Caller) {
        let mut tokens = self
            .tokens
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        if tokens.len() >= VERIFIED_CACHE {
            tokens.clear();
        }
        tokens.insert(token, caller);
    }
}

/// The token of a request: the bearer header, else a `bearer.` WebSocket subprotocol.
pub fn token_of(headers: &HeaderMap) -> Option<String> {
    if let Some(value) = headers.get(header::AUTHORIZATION) {
        return value
            .to_str()
            .ok()
            .and_then(|v| v.strip_prefix("Bearer "))
            .map(|t| t.trim().to_owned());
    }
    headers
        .get_all(header::SEC_WEBSOCKET_PROTOCOL)
        .iter()
        .filter_map(|v| v.to_str().ok())
        .flat_map(|v| v.split(','))
        .map(str::trim)
        .find_map(|p| p.strip_prefix(WS_TOKEN_PREFIX))
        .map(str::to_owned)
}

#[cfg(test)]
mod tests {
    use super::*;
    use axum::http::HeaderValue;

    #[test]
    fn the_token_comes_from_the_header_or_the_subprotocol() {
        let mut headers = HeaderMap::new();
        assert_eq!(token_of(&headers), None);
        headers.insert(
            header::SEC_WEBSOCKET_PROTOCOL,
            HeaderValue::from_static("surgmoe.v1, bearer.smt_olivia_ab"),
        );
        assert_eq!(token_of(&headers).as_deref(), Some("smt_olivia_ab"));
        headers.insert(
            header::AUTHORIZATION,
            HeaderValue::from_static("Bearer smt_x_1"),
        );
        assert_eq!(token_of(&headers).as_deref(), Some("smt_x_1"));
        // A header that is not a bearer token is no token (the subprotocol is not a fallback
        // for a malformed header).
        headers.insert(header::AUTHORIZATION, HeaderValue::from_static("Basic abc"));
        assert_eq!(token_of(&headers), None);
    }
}
