//! The REST API of the real binary over a real socket.

use surgmoe_e2e::SurgmoeServer;
use surgmoe_shared::message::ErrorCode;
use surgmoe_shared::rest::{ApiError, HealthResponse};

#[tokio::test]
async fn health_answers_over_http() -> anyhow::Result<()> {
    let server = SurgmoeServer::start().await?;
    let response = reqwest::get(server.at("api/health")).await?;
    assert_eq!(response.status(), 200);
    let health: HealthResponse = response.json().await?;
    assert_eq!(health.status, "ok");
    assert_eq!(health.version, env!("CARGO_PKG_VERSION"));
    assert!(health.uptime_s >= 0.0);

    let second: HealthResponse = reqwest::get(server.at("api/health")).await?.json().await?;
    assert!(
        second.uptime_s >= health.uptime_s,
        "uptime does not go backwards"
    );
    Ok(())
}

#[tokio::test]
async fn unknown_api_routes_answer_json_errors() -> anyhow::Result<()> {
    let server = SurgmoeServer::start().await?;
    let response = reqwest::get(server.at("api/rollouts/none")).await?;
    assert_eq!(response.status(), 404);
    let error: ApiError = response.json().await?;
    assert_eq!(error.code, ErrorCode::NotFound);
    Ok(())
}
