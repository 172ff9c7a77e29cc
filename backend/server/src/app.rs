//! The HTTP application: REST API under `/api` and the console's static files.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use axum::extract::{FromRequestParts, OriginalUri, State};
use axum::http::request::Parts;
use axum::http::{Method, StatusCode, header};
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use axum::{Json, Router};
use surgmoe_shared::PROTOCOL_VERSION;
use surgmoe_shared::message::{ErrorCode, Role};
use surgmoe_shared::rest::{ApiError, HealthResponse, WhoAmIResponse};

use crate::users::ServerConfig;
use tower_http::services::{ServeDir, ServeFile};
use tower_http::trace::TraceLayer;

/// Pages of the single-page console; each is answered with `index.html` and routed in the browser.
pub const CONSOLE_PAGES: [&str; 3] = ["/", "/supervise", "/review"];

/// State shared by all handlers.
#[derive(Debug)]
pub struct AppState {
    started: Instant,
    static_dir: PathBuf,
    config: ServerConfig,
}

impl AppState {
    /// No users: only `/api/health` and the console's files answer.
    pub fn new(static_dir: impl Into<PathBuf>) -> Arc<AppState> {
        AppState::with_config(static_dir, ServerConfig::default())
    }

    pub fn with_config(static_dir: impl Into<PathBuf>, config: ServerConfig) -> Arc<AppState> {
        Arc::new(AppState {
            started: Instant::now(),
            static_dir: static_dir.into(),
            config,
        })
    }

    pub fn static_dir(&self) -> &Path {
        &self.static_dir
    }
}

/// The whole HTTP application.
pub fn router(state: Arc<AppState>) -> Router {
    let index = state.static_dir.join("index.html");
    let mut console = Router::new();
    for page in CONSOLE_PAGES {
        console = console.route_service(page, ServeFile::new(&index));
    }
    Router::new()
        .nest("/api", api_router())
        .merge(console)
        .fallback_service(ServeDir::new(&state.static_dir))
        .layer(TraceLayer::new_for_http())
        .with_state(state)
}

fn api_router() -> Router<Arc<AppState>> {
    Router::new()
        .route("/health", get(health))
        .route("/whoami", get(whoami))
        .fallback(api_not_found)
}

async fn whoami(caller: Caller) -> Json<WhoAmIResponse> {
    Json(WhoAmIResponse {
        user: caller.user,
        role: caller.role,
    })
}

/// The authenticated caller of a request (`Authorization: Bearer <token>`); handlers that take
/// it refuse anonymous requests with `401 unauthorized`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Caller {
    pub user: String,
    pub role: Role,
}

fn unauthorized(message: &str) -> ApiFailure {
    ApiFailure {
        status: StatusCode::UNAUTHORIZED,
        body: ApiError {
            code: ErrorCode::Unauthorized,
            message: message.to_owned(),
        },
    }
}

impl FromRequestParts<Arc<AppState>> for Caller {
    type Rejection = ApiFailure;

    async fn from_request_parts(
        parts: &mut Parts,
        state: &Arc<AppState>,
    ) -> Result<Caller, ApiFailure> {
        let token = parts
            .headers
            .get(header::AUTHORIZATION)
            .and_then(|v| v.to_str().ok())
            .and_then(|v| v.strip_prefix("Bearer "))
            .map(str::to_owned)
            .ok_or_else(|| {
                unauthorized("send `Authorization: Bearer <token>`; `surgmoe users add` issues one")
            })?;
        let state = Arc::clone(state);
        // argon2 is slow on purpose: verify off the async workers.
        let user = tokio::task::spawn_blocking(move || {
            state
                .config
                .verify(&token)
                .map(|u| (u.name.clone(), u.role))
        })
        .await
        .map_err(|_| ApiFailure {
            status: StatusCode::INTERNAL_SERVER_ERROR,
            body: ApiError {
                code: ErrorCode::Internal,
                message: "token verification failed".to_owned(),
            },
        })?;
        let (user, role) = user.ok_or_else(|| unauthorized("the token is not valid"))?;
        Ok(Caller { user, role })
    }
}

async fn health(State(state): State<Arc<AppState>>) -> Json<HealthResponse> {
    Json(HealthResponse {
        status: "ok".to_owned(),
        version: crate::VERSION.to_owned(),
        protocol_version: PROTOCOL_VERSION,
        uptime_s: state.started.elapsed().as_secs_f64(),
    })
}

/// An error answer of the REST API: a status and an [`ApiError`] body.
#[derive(Debug)]
pub struct ApiFailure {
    pub status: StatusCode,
    pub body: ApiError,
}

impl IntoResponse for ApiFailure {
    fn into_response(self) -> Response {
        (self.status, Json(self.body)).into_response()
    }
}

async fn api_not_found(method: Method, OriginalUri(uri): OriginalUri) -> ApiFailure {
    ApiFailure {
        status: StatusCode::NOT_FOUND,
        body: ApiError {
            code: ErrorCode::NotFound,
            message: format!("no API route {method} {uri}"),
        },
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use axum::body::Body;
    use axum::http::{Request, header};
    use http_body_util::BodyExt as _;
    use tower::ServiceExt as _;

    fn static_dir() -> tempfile::TempDir {
        crate::serve::fake_built_console()
    }

    async fn get(app: &Router, uri: &str) -> (StatusCode, String, Vec<u8>) {
        let response = app
            .clone()
            .oneshot(Request::get(uri).body(Body::empty()).unwrap())
            .await
            .unwrap();
        let status = response.status();
        let content_type = response
            .headers()
            .get(header::CONTENT_TYPE)
            .map(|v| v.to_str().unwrap().to_owned())
            .unwrap_or_default();
        let body = response.into_body().collect().await.unwrap().to_bytes();
        (status, content_type, body.to_vec())
    }

    #[tokio::test]
    async fn health_reports_version_protocol_and_uptime() {
        let dir = static_dir();
        let app = router(AppState::new(dir.path()));
        let (status, content_type, body) = get(&app, "/api/health").await;
        assert_eq!(status, StatusCode::OK);
        assert_eq!(content_type, "application/json");
        let health: HealthResponse = serde_json::from_slice(&body).unwrap();
        assert_eq!(health.status, "ok");
        assert_eq!(health.version, crate::VERSION);
        assert_eq!(health.protocol_version, 1);
        assert!(health.uptime_s >= 0.0 && health.uptime_s < 60.0);
    }

    #[tokio::test]
    async fn whoami_needs_a_valid_token_and_names_its_user_and_role() {
        let dir = static_dir();
        let mut config = ServerConfig::default();
        let token = config.add("olivia", Role::Operator).unwrap();
        let app = router(AppState::with_config(dir.path(), config));
        let ask = |auth: Option<String>| {
            let app = app.clone();
            async move {
                let mut request = Request::get("/api/whoami");
                if let Some(auth) = auth {
                    request = request.header(header::AUTHORIZATION, auth);
                }
                let response = app
                    .oneshot(request.body(Body::empty()).unwrap())
                    .await
                    .unwrap();
                let status = response.status();
                let body = response.into_body().collect().await.unwrap().to_bytes();
                (status, body)
            }
        };
        let (status, body) = ask(Some(format!("Bearer {token}"))).await;
        assert_eq!(status, StatusCode::OK);
        let who: WhoAmIResponse = serde_json::from_slice(&body).unwrap();
        assert_eq!((who.user.as_str(), who.role), ("olivia", Role::Operator));
        for auth in [
            None,
            Some("Bearer smt_olivia_00".to_owned()),
            Some(token.clone()),
        ] {
            let (status, body) = ask(auth.clone()).await;
            assert_eq!(status, StatusCode::UNAUTHORIZED, "{auth:?}");
            let error: ApiError = serde_json::from_slice(&body).unwrap();
            assert_eq!(error.code, ErrorCode::Unauthorized);
        }
        // Health stays public.
        let (status, _, _) = get(&app, "/api/health").await;
        assert_eq!(status, StatusCode::OK);
    }

    #[tokio::test]
    async fn unknown_api_routes_are_json_404s() {
        let dir = static_dir();
        let app = router(AppState::new(dir.path()));
        let (status, _, body) = get(&app, "/api/nothing/here").await;
        assert_eq!(status, StatusCode::NOT_FOUND);
        let error: ApiError = serde_json::from_slice(&body).unwrap();
        assert_eq!(error.code, ErrorCode::NotFound);
        assert!(
            error.message.contains("GET /api/nothing/here"),
            "{}",
            error.message
        );
    }

    #[tokio::test]
    async fn console_pages_and_assets_are_served() {
        let dir = static_dir();
        let app = router(AppState::new(dir.path()));
        for page in CONSOLE_PAGES {
            let (status, content_type, body) = get(&app, page).await;
            assert_eq!(status, StatusCode::OK, "{page}");
            assert!(
                content_type.starts_with("text/html"),
                "{page}: {content_type}"
            );
            assert!(String::from_utf8(body).unwrap().contains("<title>console"));
        }
        let (status, content_type, _) = get(&app, "/pkg/surgmoe_frontend_bg.wasm").await;
        assert_eq!(status, StatusCode::OK);
        assert_eq!(content_type, "application/wasm");
        let (status, content_type, _) = get(&app, "/pkg/surgmoe_frontend.js").await;
        assert_eq!(status, StatusCode::OK);
        assert!(content_type.contains("javascript"), "{content_type}");
        let (status, _, _) = get(&app, "/pkg/missing.js").await;
        assert_eq!(status, StatusCode::NOT_FOUND);
    }
}
