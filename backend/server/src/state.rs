//! The state every handler shares: handles, not logic (STYLE §3). The users and their verified
//! tokens, the audit trail, the live loop's hub (none: console only), the models directory and
//! the episodes catalog. Routes import it; the router (`app.rs`) is assembled above them.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use axum::http::StatusCode;
use surgmoe_shared::message::ErrorCode;

use crate::audit::AuditTrail;
use crate::auth::VerifiedTokens;
use crate::catalog::Catalog;
use crate::error::ApiFailure;
use crate::hub::Hub;
use crate::users::ServerConfig;

/// State shared by all handlers: handles, not logic (STYLE §3).
#[derive(Debug)]
pub struct AppState {
    started: Instant,
    static_dir: PathBuf,
    /// The users as last loaded: replaced whole when the config file changes (`users remove`
    /// on a running server), so a request sees one version or the next, never a mix.
    config: std::sync::RwLock<Arc<ServerConfig>>,
    verified: VerifiedTokens,
    limiter: crate::auth::AuthLimiter,
    /// WebSockets open now ([`crate::ws::MAX_SOCKETS`]).
    sockets: Arc<std::sync::atomic::AtomicUsize>,
    /// Authentications answered `429` (for `/metrics`).
    pub(crate) rate_limited: std::sync::atomic::AtomicU64,
    /// At most this many argon2 verifications at once ([`crate::auth::CONCURRENT_VERIFICATIONS`]).
    verifications: tokio::sync::Semaphore,
    audit: AuditTrail,
    hub: Option<Arc<Hub>>,
    models_dir: Option<PathBuf>,
    episodes: Catalog,
    /// Reviewers' flags on episodes (`None`: no `--data-dir`, nowhere to keep them).
    flags: Option<crate::flags::Flags>,
}

impl AppState {
    /// No users: only `/api/health` and the console's files answer.
    pub fn new(static_dir: impl Into<PathBuf>) -> Arc<AppState> {
        AppState::with_config(static_dir, ServerConfig::default())
    }

    pub fn with_config(static_dir: impl Into<PathBuf>, config: ServerConfig) -> Arc<AppState> {
        AppState::with_parts(static_dir, config, AuditTrail::new(None), None)
    }

    /// Everything: users, the audit log and the live loop's hub (`None`: no rig, console only).
    pub fn with_parts(
        static_dir: impl Into<PathBuf>,
        config: ServerConfig,
        audit: AuditTrail,
        hub: Option<Arc<Hub>>,
    ) -> Arc<AppState> {
        Arc::new(AppState {
            started: Instant::now(),
            static_dir: static_dir.into(),
            config: std::sync::RwLock::new(Arc::new(config)),
            verified: VerifiedTokens::default(),
            limiter: crate::auth::AuthLimiter::default(),
            sockets: Arc::new(std::sync::atomic::AtomicUsize::new(0)),
            rate_limited: std::sync::atomic::AtomicU64::new(0),
            verifications: tokio::sync::Semaphore::new(crate::auth::CONCURRENT_VERIFICATIONS),
            audit,
            hub,
            models_dir: None,
            episodes: Catalog::default(),
            flags: None,
        })
    }

    pub fn uptime_s(&self) -> f64 {
        self.started.elapsed().as_secs_f64()
    }

    pub fn static_dir(&self) -> &Path {
        &self.static_dir
    }

    pub fn config(&self) -> Arc<ServerConfig> {
        Arc::clone(
            &self
                .config
                .read()
                .unwrap_or_else(std::sync::PoisonError::into_inner),
        )
    }

    /// Replaces the users (the config file changed): tokens that verified are forgotten, so a
    /// removed user's token is refused from the next request on; the changes are audited.
    pub fn replace_config(&self, config: ServerConfig) {
        let old = self.config();
        let names = |c: &ServerConfig| -> Vec<(String, surgmoe_shared::message::Role)> {
            c.users.iter().map(|u| (u.name.clone(), u.role)).collect()
        };
        let (before, after) = (names(&old), names(&config));
        *self
            .config
            .write()
            .unwrap_or_else(std::sync::PoisonError::into_inner) = Arc::new(config);
        self.verified.clear();
        for (name, role) in after.iter().filter(|u| !before.contains(u)) {
            self.audit.note(
                crate::audit::AuditKind::Server,
                "user_added",
                None,
                Some(name),
                Some(*role),
                &format!(
                    "{name} ({}) is in the reloaded config",
                    crate::auth::role_name(*role)
                ),
            );
        }
        for (name, role) in before.iter().filter(|u| !after.contains(u)) {
            self.audit.note(
                crate::audit::AuditKind::Server,
                "user_removed",
                None,
                Some(name),
                Some(*role),
                &format!("{name} is no longer in the reloaded config: their token is refused"),
            );
        }
    }

    /// The caller's user still exists with this role and the same token (an open connection of
    /// a removed, or removed and added again, user is closed).
    pub fn session_valid(&self, caller: &crate::auth::Caller) -> bool {
        self.config().users.iter().any(|u| {
            u.name == caller.user && u.role == caller.role && u.credential() == caller.credential
        })
    }

    pub(crate) fn verified(&self) -> &VerifiedTokens {
        &self.verified
    }

    pub(crate) fn sockets(&self) -> &Arc<std::sync::atomic::AtomicUsize> {
        &self.sockets
    }

    pub(crate) fn limiter(&self) -> &crate::auth::AuthLimiter {
        &self.limiter
    }

    pub(crate) fn verifications(&self) -> &tokio::sync::Semaphore {
        &self.verifications
    }

    pub fn audit(&self) -> &AuditTrail {
        &self.audit
    }

    /// Where `GET /api/models` looks for checkpoints.
    pub fn with_models_dir(mut self: Arc<Self>, dir: Option<PathBuf>) -> Arc<AppState> {
        if let Some(state) = Arc::get_mut(&mut self) {
            state.models_dir = dir;
        }
        self
    }

    /// The datasets the episodes API serves (the recording first).
    pub fn with_datasets(mut self: Arc<Self>, dirs: Vec<PathBuf>) -> Arc<AppState> {
        if let Some(state) = Arc::get_mut(&mut self) {
            state.episodes = Catalog::new(dirs);
        }
        self
    }

    /// Where reviewers' flags are kept.
    pub fn with_flags(mut self: Arc<Self>, flags: Option<crate::flags::Flags>) -> Arc<AppState> {
        if let Some(state) = Arc::get_mut(&mut self) {
            state.flags = flags;
        }
        self
    }

    /// The flags, or the error that says how to keep them.
    pub fn flags(&self) -> Result<&crate::flags::Flags, ApiFailure> {
        self.flags.as_ref().ok_or_else(|| {
            ApiFailure::new(
                StatusCode::SERVICE_UNAVAILABLE,
                ErrorCode::InvalidState,
                "this server keeps no flags; start it with `--data-dir DIR`",
            )
        })
    }

    pub fn episodes(&self) -> &Catalog {
        &self.episodes
    }

    pub fn models_dir(&self) -> Option<&Path> {
        self.models_dir.as_deref()
    }

    pub fn hub(&self) -> Option<&Arc<Hub>> {
        self.hub.as_ref()
    }

    /// The live loop, or the error that says how to start one.
    pub fn live(&self) -> Result<&Arc<Hub>, ApiFailure> {
        self.hub.as_ref().ok_or_else(|| {
            ApiFailure::new(
                StatusCode::SERVICE_UNAVAILABLE,
                ErrorCode::InvalidState,
                "this server runs no rig; start it with `surgmoe serve --sim` or `--robot HOST`",
            )
        })
    }
}
