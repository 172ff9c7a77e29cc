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

/// Failed authentications an address may make at once before it must wait, and how many more it
/// earns per second: bad tokens cost argon2 verifications, so one client can cost the server at
/// most this many per second (about 2 × 50 ms of one core).
pub const AUTH_BURST: f64 = 10.0;
pub const AUTH_REFILL_PER_S: f64 = 2.0;
/// The `Retry-After` of a rate-limited answer, s: the next allowance comes within 1 / refill.
pub const RETRY_AFTER_S: u64 = 1;
/// Addresses the limiter remembers; beyond it, the fullest buckets are forgotten first.
const LIMITER_ADDRESSES: usize = 4096;
/// argon2 verifications running at once (one core; the servo and the policy need the other).
pub const CONCURRENT_VERIFICATIONS: usize = 1;
/// How long a verification may wait for its turn before the answer is `503` (a queue of
/// requests behind a flood must not grow without bound).
/// How long a rate-limited request waits for its `429`.
pub const RATE_LIMITED_DELAY: std::time::Duration = std::time::Duration::from_millis(250);

pub const VERIFICATION_WAIT: std::time::Duration = std::time::Duration::from_secs(2);

/// The address a request came from (`None` in-process, without a socket).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub struct Peer(pub Option<std::net::IpAddr>);

/// A token bucket of failed authentications per client address.
#[derive(Debug, Default)]
pub struct AuthLimiter {
    buckets: Mutex<HashMap<Peer, (f64, std::time::Instant)>>,
}

impl AuthLimiter {
    fn allowance(tokens: f64, since: std::time::Instant, now: std::time::Instant) -> f64 {
        (tokens + now.duration_since(since).as_secs_f64() * AUTH_REFILL_PER_S).min(AUTH_BURST)
    }

    /// Takes one allowance for a verification from `peer`, before it runs (so concurrent
    /// requests cannot all pass); false when none is left. A token that verifies gives it back
    /// ([`AuthLimiter::refund`]).
    pub(crate) fn take(&self, peer: Peer) -> bool {
        let now = std::time::Instant::now();
        let mut buckets = self
            .buckets
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        let left = buckets
            .get(&peer)
            .map_or(AUTH_BURST, |&(tokens, at)| Self::allowance(tokens, at, now));
        if left < 1.0 {
            return false;
        }
        Self::make_room(&mut buckets, peer, now);
        buckets.insert(peer, (left - 1.0, now));
        true
    }

    /// The token verified: the allowance taken for it comes back.
    pub(crate) fn refund(&self, peer: Peer) {
        let now = std::time::Instant::now();
        let mut buckets = self
            .buckets
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        if let Some(&(tokens, at)) = buckets.get(&peer) {
            buckets.insert(
                peer,
                (
                    (Self::allowance(tokens, at, now) + 1.0).min(AUTH_BURST),
                    now,
                ),
            );
        }
    }

    fn make_room(
        buckets: &mut HashMap<Peer, (f64, std::time::Instant)>,
        peer: Peer,
        now: std::time::Instant,
    ) {
        if buckets.len() >= LIMITER_ADDRESSES && !buckets.contains_key(&peer) {
            // Forget the addresses with the most allowance left: they matter least.
            buckets.retain(|_, &mut (tokens, at)| Self::allowance(tokens, at, now) < AUTH_BURST);
            if buckets.len() >= LIMITER_ADDRESSES {
                buckets.clear();
            }
        }
    }
}

/// The authenticated caller of a request.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Caller {
    pub user: String,
    pub role: Role,
    /// Which token of the user it was (a digest of its stored hash): a user removed and added
    /// again has a new one, so the old token's sessions end.
    pub credential: u64,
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
    /// The caller and the token's expiry (Unix seconds; `None`: never), and the cache's
    /// generation (bumped at every clear).
    tokens: Mutex<(Remembered, u64)>,
}

/// Verified tokens: the caller and the token's expiry (Unix seconds; `None`: never).
type Remembered = HashMap<String, (Caller, Option<u64>)>;

impl VerifiedTokens {
    /// The caller of a token that verified, while it has not expired at `now_s`.
    pub(crate) fn get(&self, token: &str, now_s: u64) -> Option<Caller> {
        self.tokens
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
            .0
            .get(token)
            .filter(|(_, expiry)| expiry.is_none_or(|at| now_s < at))
            .map(|(caller, _)| caller.clone())
    }

    /// The generation a verification starts in: its result is remembered only if no clear came
    /// in between ([`VerifiedTokens::insert`]).
    pub(crate) fn generation(&self) -> u64 {
        self.tokens
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
            .1
    }

    /// Forgets every verified token (the users changed).
    pub(crate) fn clear(&self) {
        let mut tokens = self
            .tokens
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        tokens.0.clear();
        tokens.1 += 1;
    }

    pub(crate) fn insert(
        &self,
        token: String,
        caller: Caller,
        expires_at_s: Option<u64>,
        generation: u64,
    ) {
        let mut guard = self
            .tokens
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        if guard.1 != generation {
            // The users changed while this token was verified: not remembered.
            return;
        }
        let tokens = &mut guard.0;
        if tokens.len() >= VERIFIED_CACHE {
            tokens.clear();
        }
        tokens.insert(token, (caller, expires_at_s));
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
    fn a_remembered_token_is_forgotten_at_its_expiry() {
        let cache = VerifiedTokens::default();
        let caller = Caller {
            user: "alice".to_owned(),
            role: Role::Operator,
            credential: 1,
        };
        cache.insert(
            "t".to_owned(),
            caller.clone(),
            Some(1000),
            cache.generation(),
        );
        assert_eq!(cache.get("t", 999), Some(caller.clone()));
        assert_eq!(
            cache.get("t", 1000),
            None,
            "expired: verified afresh, and refused"
        );
        // A verification that began before a clear is not remembered after it.
        let before = cache.generation();
        cache.clear();
        cache.insert("u".to_owned(), caller, None, before);
        assert_eq!(cache.get("u", 0), None);
    }

    #[test]
    fn an_address_that_keeps_failing_waits_and_earns_its_allowance_back() {
        let limiter = AuthLimiter::default();
        let mallory = Peer(Some([10, 0, 0, 66].into()));
        let alice = Peer(Some([10, 0, 0, 1].into()));
        for _ in 0..AUTH_BURST as usize {
            assert!(limiter.take(mallory));
        }
        assert!(!limiter.take(mallory), "the burst is spent");
        assert!(limiter.take(alice), "another address is not limited");
        limiter.refund(alice);
        // One allowance back after 1 / refill seconds.
        std::thread::sleep(std::time::Duration::from_secs_f64(1.1 / AUTH_REFILL_PER_S));
        assert!(limiter.take(mallory));
        assert!(!limiter.take(mallory));
        // A verification that succeeds costs nothing.
        let bob = Peer(Some([10, 0, 0, 2].into()));
        for _ in 0..3 * AUTH_BURST as usize {
            assert!(limiter.take(bob));
            limiter.refund(bob);
        }
    }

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
