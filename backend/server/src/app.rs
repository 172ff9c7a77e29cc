//! The HTTP application: the router over the REST API under `/api`, the WebSockets, `/metrics`
//! and the console's static files. It is assembled here, above the routes, which import only the
//! shared state (`state.rs`) and error (`error.rs`) modules.

use std::sync::Arc;

use axum::extract::{DefaultBodyLimit, OriginalUri};
use axum::http::{Method, StatusCode};
use axum::routing::get;
use axum::{Json, Router};
use surgmoe_shared::message::ErrorCode;
use tower_http::services::{ServeDir, ServeFile};
use tower_http::trace::TraceLayer;

use crate::error::ApiFailure;
use crate::state::AppState;

/// Pages of the single-page console; each is answered with `index.html` and routed in the browser.
pub const CONSOLE_PAGES: [&str; 3] = ["/", "/supervise", "/review"];

/// Largest request body the API reads (its bodies are a few hundred bytes).
pub const BODY_LIMIT_BYTES: usize = 64 * 1024;

/// A request is handled within this or answered `408` (a body trickled a byte at a time holds
/// no connection for long). A WebSocket's upgrade answers at once; the socket then runs apart.
pub const REQUEST_TIMEOUT: std::time::Duration = std::time::Duration::from_secs(30);

/// Tags every request with the address it came from (the authentication limiter's key); `None`
/// where no socket carried it (in-process tests).
async fn tag_peer(
    mut request: axum::extract::Request,
    next: axum::middleware::Next,
) -> axum::response::Response {
    let peer = request
        .extensions()
        .get::<axum::extract::ConnectInfo<std::net::SocketAddr>>()
        .map(|info| info.0.ip());
    request.extensions_mut().insert(crate::auth::Peer(peer));
    next.run(request).await
}

/// The whole HTTP application.
pub fn router(state: Arc<AppState>) -> Router {
    let index = state.static_dir().join("index.html");
    let mut console = Router::new();
    for page in CONSOLE_PAGES {
        console = console.route_service(page, ServeFile::new(&index));
    }
    Router::new()
        .nest("/api", api_router())
        .route("/metrics", get(crate::api::metrics::metrics))
        .route("/ws/stream", get(crate::ws::stream::upgrade))
        .route("/ws/control", get(crate::ws::control::upgrade))
        .merge(console)
        .fallback_service(ServeDir::new(state.static_dir()))
        .layer(DefaultBodyLimit::max(BODY_LIMIT_BYTES))
        .layer(tower_http::timeout::TimeoutLayer::with_status_code(
            axum::http::StatusCode::REQUEST_TIMEOUT,
            REQUEST_TIMEOUT,
        ))
        .layer(axum::middleware::from_fn(tag_peer))
        .layer(TraceLayer::new_for_http())
        .with_state(state)
}

fn api_router() -> Router<Arc<AppState>> {
    let (api, document) = crate::api::router();
    let document = Arc::new(document);
    api.route(
        "/openapi.json",
        get(move || {
            let document = Arc::clone(&document);
            async move { Json(document.as_ref().clone()) }
        }),
    )
    .fallback(api_not_found)
}

async fn api_not_found(method: Method, OriginalUri(uri): OriginalUri) -> ApiFailure {
    ApiFailure::new(
        StatusCode::NOT_FOUND,
        ErrorCode::NotFound,
        &format!("no API route {method} {uri}"),
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::users::ServerConfig;
    use axum::body::Body;
    use axum::http::{Request, header};
    use http_body_util::BodyExt as _;
    use surgmoe_shared::message::Role;
    use surgmoe_shared::rest::ApiError;
    use surgmoe_shared::rest::{HealthResponse, WhoAmIResponse};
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
    async fn the_openapi_document_describes_every_api_route_with_bearer_auth() {
        let dir = static_dir();
        let app = router(AppState::new(dir.path()));
        let (status, content_type, body) = get(&app, "/api/openapi.json").await;
        assert_eq!(status, StatusCode::OK);
        assert_eq!(content_type, "application/json");
        let document: serde_json::Value = serde_json::from_slice(&body).unwrap();
        assert_eq!(document["openapi"], "3.1.0");
        assert_eq!(document["servers"][0]["url"], "/api");
        for (path, method) in [
            ("/health", "get"),
            ("/whoami", "get"),
            ("/rollouts", "get"),
            ("/rollouts", "post"),
            ("/rollouts/{rollout_id}", "get"),
            ("/rollouts/{rollout_id}/events", "get"),
            ("/rollouts/{rollout_id}/approve", "post"),
            ("/rollouts/{rollout_id}/abort", "post"),
            ("/rollouts/{rollout_id}/stop", "post"),
        ] {
            let operation = &document["paths"][path][method];
            assert!(operation.is_object(), "{method} {path} is not documented");
            let secured = operation["security"][0]["bearer"].is_array();
            assert_eq!(secured, path != "/health", "{method} {path}: security");
            assert!(
                operation["responses"]["200"].is_object()
                    || operation["responses"]["201"].is_object()
            );
        }
        assert_eq!(
            document["components"]["securitySchemes"]["bearer"]["scheme"],
            "bearer"
        );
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
