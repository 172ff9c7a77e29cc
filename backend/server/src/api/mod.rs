//! REST resources under `/api`, one module per resource (DESIGN §9), and the OpenAPI 3.1
//! document generated from their handlers (`GET /api/openapi.json`).
//!
//! Each module's `router()` is an `OpenApiRouter` whose handlers carry `#[utoipa::path]`; this
//! module nests them and splits the result into the axum router and the document, so the two
//! cannot disagree. Only the JSON is served: Swagger UI would download assets at build time.

use std::sync::Arc;

use axum::Json;
use axum::extract::State;
use surgmoe_shared::PROTOCOL_VERSION;
use surgmoe_shared::rest::{ApiError, HealthResponse, WhoAmIResponse};
use surgmoe_shared::video::VideoCodec;
use utoipa::openapi::security::{HttpAuthScheme, HttpBuilder, SecurityScheme};
use utoipa::{Modify, OpenApi};
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use crate::auth::Caller;
use crate::state::AppState;

pub mod episodes;
pub mod metrics;
pub mod models;
pub mod rig;
pub mod rollouts;

/// The name of the bearer-token security scheme in the document.
pub const BEARER: &str = "bearer";

#[derive(OpenApi)]
#[openapi(
    info(
        title = "surgmoe",
        description = "Roll-outs of the MoE-ACT grasp-and-retract policy under the safety supervisor. \
                       Every request but /api/health needs `Authorization: Bearer <token>` \
                       (`surgmoe users add`). The WebSockets /ws/stream and /ws/control are \
                       described in docs/protocol.md.",
        license(name = "MIT OR Apache-2.0")
    ),
    modifiers(&BearerAuth),
    tags(
        (name = "server", description = "health and identity"),
        (name = "rollouts", description = "create, approve, stop, abort and read roll-outs"),
        (name = "episodes", description = "recorded roll-outs and datasets: metadata, frames, series, download"),
        (name = "rig", description = "the arm: acknowledge a stop it latched")
    )
)]
struct ApiDoc;

struct BearerAuth;

impl Modify for BearerAuth {
    fn modify(&self, openapi: &mut utoipa::openapi::OpenApi) {
        openapi
            .components
            .get_or_insert_with(Default::default)
            .add_security_scheme(
                BEARER,
                SecurityScheme::Http(
                    HttpBuilder::new()
                        .scheme(HttpAuthScheme::Bearer)
                        .bearer_format("smt_<user>_<64 hex digits>")
                        .build(),
                ),
            );
    }
}

/// The API's router and its OpenAPI document (paths without the `/api` prefix added here).
pub(crate) fn router() -> (axum::Router<Arc<AppState>>, utoipa::openapi::OpenApi) {
    let (router, mut document) = OpenApiRouter::with_openapi(ApiDoc::openapi())
        .routes(routes!(health))
        .routes(routes!(whoami))
        .merge(rollouts::router())
        .merge(models::router())
        .merge(episodes::router())
        .merge(rig::router())
        .split_for_parts();
    // Served under /api: the document says so, so a client can use the paths as they are.
    document.servers = Some(vec![utoipa::openapi::Server::new("/api")]);
    (router, document)
}

/// Whether the server answers; the only route without a token.
#[utoipa::path(get, path = "/health", tag = "server",
    responses((status = 200, description = "the server answers", body = HealthResponse)))]
async fn health(State(state): State<Arc<AppState>>) -> Json<HealthResponse> {
    Json(HealthResponse {
        status: "ok".to_owned(),
        version: crate::VERSION.to_owned(),
        protocol_version: PROTOCOL_VERSION,
        uptime_s: state.uptime_s(),
        source: state.hub().map(|hub| hub.setup().source),
        deadman: state.hub().map(|hub| hub.setup().deadman),
        video_codecs: match state.hub() {
            Some(hub) if hub.video.available() => vec![VideoCodec::Jpeg, VideoCodec::H264],
            _ => vec![VideoCodec::Jpeg],
        },
    })
}

/// Who the bearer token belongs to.
#[utoipa::path(get, path = "/whoami", tag = "server", security(("bearer" = [])),
    responses(
        (status = 200, description = "the caller", body = WhoAmIResponse),
        (status = 401, description = "no valid token", body = ApiError),
    ))]
async fn whoami(caller: Caller) -> Json<WhoAmIResponse> {
    Json(WhoAmIResponse {
        user: caller.user,
        role: caller.role,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Each `curl` command of docs/api.md as (method, path), continuation lines joined.
    fn curl_examples(markdown: &str) -> Vec<(String, String)> {
        let joined = markdown.replace("\\\n", " ");
        joined
            .lines()
            .filter(|line| line.trim_start().starts_with("curl "))
            .filter_map(|line| {
                let method = if line.contains("-X POST") {
                    "post"
                } else {
                    "get"
                };
                let url = line
                    .split_whitespace()
                    .map(|w| w.trim_start_matches(['\'', '"']))
                    .find(|w| w.starts_with("http://"))?;
                let path = url.split_once("/api").map(|(_, p)| p)?;
                let path = path.split(['?', '\'', '"']).next()?;
                Some((method.to_owned(), path.to_owned()))
            })
            .collect()
    }

    #[test]
    fn docs_api_md_has_a_curl_example_for_every_operation() {
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../../docs/api.md");
        let markdown = std::fs::read_to_string(path).expect("docs/api.md");
        let examples = curl_examples(&markdown);
        let (_, document) = router();
        let mut operations = 0;
        for (path, item) in &document.paths.paths {
            let item = serde_json::to_value(item).expect("path item");
            for method in ["get", "post"] {
                if item.get(method).is_none() {
                    continue;
                }
                operations += 1;
                let concrete = path
                    .replace("{rollout_id}", "r-000001")
                    .replace("{dataset}", "recordings")
                    .replace("{index}", "0")
                    .replace("{frame}", "12")
                    .replace("{file}", "weights");
                assert!(
                    examples.iter().any(|(m, p)| m == method && *p == concrete),
                    "docs/api.md has no curl example of {method} /api{path}"
                );
            }
        }
        assert!(operations >= 14, "only {operations} operations");
        assert!(examples.iter().any(|(_, p)| p == "/openapi.json"));
    }
}
