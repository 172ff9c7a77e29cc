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

/// A reviewer's flag over the real API: kept in the data directory across a restart, shown in the
/// list and the episode, replaced and cleared, audited; refused to a viewer, for a bad note or
/// reason, for an episode that does not exist, and on a server that keeps no data directory.
#[tokio::test]
async fn episode_flags_are_kept_listed_audited_and_refused_where_they_must_be() -> anyhow::Result<()>
{
    use serde_json::json;
    use surgmoe_e2e::{TestUsers, audit_rows, repo_root, surgmoe_binary};
    use surgmoe_shared::rest::{EpisodeDetail, EpisodeFlag, EpisodeList, FlagReason};

    let users = TestUsers::create()?;
    let dataset = users.data_dir().with_file_name("synth");
    let output = std::process::Command::new(surgmoe_binary()?)
        .args(["dataset", "synth", "--episodes", "2", "--out"])
        .arg(&dataset)
        .output()?;
    anyhow::ensure!(
        output.status.success(),
        "{}",
        String::from_utf8_lossy(&output.stderr)
    );
    let static_dir = repo_root().join("static").to_string_lossy().into_owned();
    let (config, data, dataset_arg) = (
        users.config.to_string_lossy().into_owned(),
        users.data_dir().to_string_lossy().into_owned(),
        dataset.to_string_lossy().into_owned(),
    );
    let args = [
        "--static-dir",
        &static_dir,
        "--config",
        &config,
        "--data-dir",
        &data,
        "--dataset",
        &dataset_arg,
    ];
    let server = SurgmoeServer::start_with(&args).await?;
    let client = reqwest::Client::new();
    let put = |token: &str, episode: &str, body: serde_json::Value| {
        client
            .put(server.at(&format!("api/episodes/{episode}/flag")))
            .bearer_auth(token)
            .json(&body)
            .send()
    };
    let flag = put(
        &users.supervisor,
        "synth/1",
        json!({"reason": "relabel", "note": "  the grasp is labelled late  "}),
    )
    .await?;
    assert_eq!(flag.status(), 200);
    let flag: EpisodeFlag = flag.json().await?;
    assert_eq!(flag.reason, FlagReason::Relabel);
    assert_eq!(flag.note, "the grasp is labelled late", "trimmed");
    assert_eq!(flag.by, "sam");

    // Refusals: a viewer, an empty or overlong note, an unknown reason or field, no such
    // episode; none of them changes the flag.
    for (token, episode, body, status) in [
        (
            users.viewer.as_str(),
            "synth/1",
            json!({"reason": "exclude", "note": "x"}),
            403,
        ),
        (
            users.operator.as_str(),
            "synth/1",
            json!({"reason": "exclude", "note": "  "}),
            400,
        ),
        (
            users.operator.as_str(),
            "synth/1",
            json!({"reason": "exclude", "note": "x".repeat(501)}),
            400,
        ),
        (
            users.operator.as_str(),
            "synth/1",
            json!({"reason": "delete", "note": "x"}),
            400,
        ),
        (
            users.operator.as_str(),
            "synth/1",
            json!({"reason": "exclude", "note": "x", "by": "eve"}),
            400,
        ),
        (
            users.operator.as_str(),
            "synth/9",
            json!({"reason": "exclude", "note": "x"}),
            404,
        ),
        (
            users.operator.as_str(),
            "nope/0",
            json!({"reason": "exclude", "note": "x"}),
            404,
        ),
        (
            "not-a-token",
            "synth/1",
            json!({"reason": "exclude", "note": "x"}),
            401,
        ),
    ] {
        let response = put(token, episode, body.clone()).await?;
        assert_eq!(response.status(), status, "{episode} {body}");
        let error: ApiError = response.json().await?;
        assert!(!error.message.is_empty());
    }
    let list: EpisodeList = client
        .get(server.at("api/episodes"))
        .bearer_auth(&users.viewer)
        .send()
        .await?
        .json()
        .await?;
    let flags: Vec<_> = list.episodes.iter().map(|e| e.flag.clone()).collect();
    assert_eq!(
        flags,
        vec![None, Some(flag.clone())],
        "a viewer sees the flag"
    );

    // It outlives the server; an operator replaces it, then clears it.
    surgmoe_e2e::wait_for_audit(&users, "episode_flagged", |r| {
        r["code"] == "episode_flagged"
    })
    .await?;
    server.kill().await?;
    let server = SurgmoeServer::start_with(&args).await?;
    let detail: EpisodeDetail = client
        .get(server.at("api/episodes/synth/1"))
        .bearer_auth(&users.viewer)
        .send()
        .await?
        .json()
        .await?;
    assert_eq!(detail.summary.flag, Some(flag));
    let replaced = client
        .put(server.at("api/episodes/synth/1/flag"))
        .bearer_auth(&users.operator)
        .json(&json!({"reason": "exclude", "note": "the grasp slipped twice"}))
        .send()
        .await?;
    assert_eq!(replaced.status(), 200);
    let delete = |token: &str| {
        client
            .delete(server.at("api/episodes/synth/1/flag"))
            .bearer_auth(token)
            .send()
    };
    assert_eq!(delete(&users.viewer).await?.status(), 403);
    let cleared = delete(&users.operator).await?;
    assert_eq!(cleared.status(), 200);
    let cleared: EpisodeFlag = cleared.json().await?;
    assert_eq!(
        (cleared.reason, cleared.by.as_str()),
        (FlagReason::Exclude, "olivia")
    );
    assert_eq!(
        delete(&users.operator).await?.status(),
        404,
        "nothing left to clear"
    );
    surgmoe_e2e::wait_for_audit(&users, "episode_unflagged", |r| {
        r["code"] == "episode_unflagged"
    })
    .await?;
    server.kill().await?;

    let rows = audit_rows(&users)?;
    let detail_of = |code: &str| -> Vec<String> {
        rows.iter()
            .filter(|r| r["code"] == code)
            .map(|r| {
                format!(
                    "{} {}",
                    r["user"].as_str().unwrap_or(""),
                    r["detail"].as_str().unwrap_or("")
                )
            })
            .collect()
    };
    let flagged = detail_of("episode_flagged");
    assert_eq!(flagged.len(), 2, "{flagged:?}");
    assert!(
        flagged[0]
            .starts_with("sam synth/1 flagged to re-label its phases: the grasp is labelled late"),
        "{flagged:?}"
    );
    assert!(
        flagged[1].contains("olivia synth/1 flagged to leave it out of training: the grasp slipped twice (replacing sam's flag"),
        "{flagged:?}"
    );
    assert_eq!(detail_of("episode_unflagged").len(), 1);
    assert!(
        rows.iter().any(|r| r["code"] == "forbidden"
            && r["detail"]
                .as_str()
                .is_some_and(|d| d.contains("flag an episode"))),
        "the viewer's refusal is audited"
    );

    // Without a data directory there is nowhere to keep a flag: said, not lost.
    let bare = SurgmoeServer::start_with(&[
        "--static-dir",
        &static_dir,
        "--config",
        &config,
        "--dataset",
        &dataset_arg,
    ])
    .await?;
    let refused = client
        .put(bare.at("api/episodes/synth/0/flag"))
        .bearer_auth(&users.operator)
        .json(&json!({"reason": "exclude", "note": "x"}))
        .send()
        .await?;
    assert_eq!(refused.status(), 503);
    let error: ApiError = refused.json().await?;
    assert!(error.message.contains("--data-dir"), "{}", error.message);
    Ok(())
}
