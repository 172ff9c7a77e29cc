//! The HTTP application: REST API under `/api` and the console's static files.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use axum::extract::{OriginalUri, State};
use axum::http::{Method, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use axum::{Json, Router};
use surgmoe_shared::PROTOCOL_VERSION;
use surgmoe_shared::message::ErrorCode;
use surgmoe_shared::rest::{ApiError, HealthResponse};
use tower_http::services::{ServeDir, ServeFile};
use tower_http::trace::TraceLayer;

/// Pages of the single-page console; each is answered with `index.html` and routed in the browser.
pub const CONSOLE_PAGES: [&str; 3] = ["/", "/supervise", "/review"];

/// State shared by all handlers.
#[derive(Debug)]
pub struct AppState {
    started: Instant,
    static_dir: PathBuf,
}

impl AppState {
    pub fn new(static_dir: impl Into<PathBuf>) -> Arc<AppState> {
        Arc::new(AppState {
            started: Instant::now(),
            static_dir: static_dir.into(),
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
        .fallback(api_not_found)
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
