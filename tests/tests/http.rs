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
    let response = reqwest::get(server.at("api/no/such/route")).await?;
    assert_eq!(response.status(), 404);
    let error: ApiError = response.json().await?;
    assert_eq!(error.code, ErrorCode::NotFound);
    Ok(())
}

#[tokio::test]
async fn a_token_from_users_add_authenticates_over_http_and_nothing_else_does() -> anyhow::Result<()>
{
    use surgmoe_shared::message::Role;
    use surgmoe_shared::rest::WhoAmIResponse;
    let dir = tempfile::tempdir()?;
    let config = dir.path().join("surgmoe.toml");
    let config_arg = config.to_string_lossy().into_owned();
    let add = |name: &str, role: &str| -> anyhow::Result<String> {
        let output = std::process::Command::new(surgmoe_e2e::surgmoe_binary()?)
            .args([
                "users",
                "add",
                name,
                "--role",
                role,
                "--config",
                &config_arg,
            ])
            .output()?;
        anyhow::ensure!(
            output.status.success(),
            "{}",
            String::from_utf8_lossy(&output.stderr)
        );
        Ok(String::from_utf8(output.stdout)?.trim().to_owned())
    };
    let operator = add("olivia", "operator")?;
    let viewer = add("victor", "viewer")?;
    let listed = std::process::Command::new(surgmoe_e2e::surgmoe_binary()?)
        .args(["users", "list", "--config", &config_arg])
        .output()?;
    let listed = String::from_utf8(listed.stdout)?;
    assert!(
        listed.contains("olivia\tOperator") && listed.contains("victor\tViewer"),
        "{listed}"
    );
    assert!(
        !std::fs::read_to_string(&config)?.contains(&operator),
        "the token is not stored"
    );

    let static_dir = surgmoe_e2e::repo_root().join("static");
    let server = SurgmoeServer::start_with(&[
        "--static-dir",
        &static_dir.to_string_lossy(),
        "--config",
        &config_arg,
    ])
    .await?;
    let client = reqwest::Client::new();
    for (token, user, role) in [
        (&operator, "olivia", Role::Operator),
        (&viewer, "victor", Role::Viewer),
    ] {
        let who: WhoAmIResponse = client
            .get(server.at("api/whoami"))
            .bearer_auth(token)
            .send()
            .await?
            .json()
            .await?;
        assert_eq!((who.user.as_str(), who.role), (user, role));
    }
    for bad in [None, Some("smt_olivia_0000"), Some("nonsense")] {
        let mut request = client.get(server.at("api/whoami"));
        if let Some(token) = bad {
            request = request.bearer_auth(token);
        }
        let response = request.send().await?;
        assert_eq!(response.status(), 401, "{bad:?}");
        let error: ApiError = response.json().await?;
        assert_eq!(error.code, ErrorCode::Unauthorized);
    }
    Ok(())
}

/// schemathesis (PyPI, in the test venv `scripts/setup` makes) generates requests from
/// `/api/openapi.json` and checks every answer against it: no 5xx, documented statuses and
/// content types, bodies matching their schemas, schema-valid requests accepted.
#[tokio::test]
async fn schemathesis_finds_nothing_against_the_openapi_document() -> anyhow::Result<()> {
    let venv = std::env::var_os("SURGMOE_VENV").map_or_else(
        || {
            std::path::PathBuf::from(std::env::var_os("HOME").unwrap_or_default())
                .join(".cache/surgmoe/venv")
        },
        std::path::PathBuf::from,
    );
    let schemathesis = venv.join("bin/schemathesis");
    anyhow::ensure!(
        schemathesis.is_file(),
        "{} is missing: run scripts/setup",
        schemathesis.display()
    );
    let users = surgmoe_e2e::TestUsers::create()?;
    // A small dataset for the episode routes to serve.
    let dataset = users.data_dir().join("synth");
    let made = std::process::Command::new(surgmoe_e2e::surgmoe_binary()?)
        .args([
            "dataset",
            "synth",
            "--episodes",
            "2",
            "--resolution",
            "48x32",
            "--out",
        ])
        .arg(&dataset)
        .output()?;
    anyhow::ensure!(
        made.status.success(),
        "{}",
        String::from_utf8_lossy(&made.stderr)
    );
    let dataset_arg = dataset.to_string_lossy().into_owned();
    let server = SurgmoeServer::start_sim(&users, &["--dataset", &dataset_arg]).await?;
    let reports = tempfile::tempdir()?;
    let output = tokio::process::Command::new(&schemathesis)
        .current_dir(reports.path())
        .args(["run", &server.at("api/openapi.json")])
        .args(["-H", &format!("Authorization: Bearer {}", users.operator)])
        .args([
            "--checks",
            "all",
            "--max-examples",
            "50",
            "--seed",
            "1",
            "--no-shrink",
        ])
        .args(["--workers", "1"])
        .output()
        .await?;
    let stdout = String::from_utf8_lossy(&output.stdout);
    anyhow::ensure!(
        output.status.success(),
        "schemathesis found problems:\n{stdout}\n{}",
        String::from_utf8_lossy(&output.stderr)
    );
    assert!(stdout.contains("passed"), "{stdout}");
    Ok(())
}
