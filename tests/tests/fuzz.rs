//! Bad input over real sockets: 10 000 mutated WebSocket messages, 10 000 mutated REST bodies
//! and 2 000 mutated approvals of a live roll-out from a seeded generator, sent to the real
//! binary. Every one is answered with an error
//! (never a panic, a 5xx or silence), nothing moves, and the server still works afterwards.

use std::time::Duration;

use anyhow::{Context as _, ensure};
use futures_util::{SinkExt as _, StreamExt as _};
use serde_json::{Value, json};
use surgmoe_e2e::{SurgmoeServer, TestUsers};
use surgmoe_shared::ClientMessage;
use surgmoe_shared::message::WireMessage as _;
use surgmoe_shared::rest::{ApiError, ApproveRequest, EndRolloutRequest, StartRolloutRequest};
use surgmoe_shared::rng::Rng;
use tokio_tungstenite::tungstenite::Message;
use tokio_tungstenite::tungstenite::client::IntoClientRequest as _;
use tokio_tungstenite::tungstenite::http::HeaderValue;

const CASES: usize = 10_000;

/// Valid messages and bodies the mutations start from.
fn seeds() -> Vec<Value> {
    vec![
        json!({"v":1,"type":"deadman","seq":42,"held":true}),
        json!({"v":1,"type":"approve","request_id":1,"rollout_id":"r-000001","approval_id":1}),
        json!({"v":1,"type":"abort","request_id":2,"rollout_id":null,"reason":"bleeding"}),
        json!({"source":"sim","policy":"expert","max_duration_s":120.0,"note":"demo"}),
        json!({"reason":"tension reached"}),
    ]
}

fn random_value(rng: &mut Rng, depth: usize) -> Value {
    match rng.below(if depth > 2 { 9 } else { 11 }) {
        0 => Value::Null,
        1 => json!(rng.below(2) == 0),
        2 => json!(-(rng.next_u64() as i64 >> 1)),
        3 => json!(rng.next_u64()),
        4 => json!(rng.normal() * 1e300),
        5 => json!(""),
        6 => json!("x".repeat(rng.below(2000))),
        7 => json!("r-000001"),
        8 => json!(rng.uniform()),
        9 => Value::Array(
            (0..rng.below(4))
                .map(|_| random_value(rng, depth + 1))
                .collect(),
        ),
        _ => {
            let mut object = serde_json::Map::new();
            for i in 0..rng.below(4) {
                object.insert(format!("k{i}"), random_value(rng, depth + 1));
            }
            Value::Object(object)
        }
    }
}

/// One mutated text: usually JSON close to a valid message, sometimes not JSON at all.
fn mutate(rng: &mut Rng, seeds: &[Value]) -> String {
    let mut value = seeds[rng.below(seeds.len())].clone();
    let keys: Vec<String> = value
        .as_object()
        .map(|o| o.keys().cloned().collect())
        .unwrap_or_default();
    let key = keys[rng.below(keys.len())].clone();
    match rng.below(10) {
        0 => {
            let bytes: Vec<u8> = (0..rng.below(64)).map(|_| rng.next_u64() as u8).collect();
            return String::from_utf8_lossy(&bytes).into_owned();
        }
        1 => {
            let text = value.to_string();
            let cut = rng.below(text.len());
            return text.chars().take(cut).collect();
        }
        2 => {
            value.as_object_mut().map(|o| o.remove(&key));
        }
        3 | 4 => value[&key] = random_value(rng, 0),
        5 => value["unexpected"] = random_value(rng, 0),
        6 => value["v"] = random_value(rng, 0),
        7 => value["type"] = json!(["deadman", "telemetry", "hello", "", "DEADMAN"][rng.below(5)]),
        8 => return format!("{}{}", "[".repeat(1 + rng.below(5000)), "1"),
        _ => {
            value[&key] = random_value(rng, 0);
            value["extra"] = random_value(rng, 0);
        }
    }
    value.to_string()
}

#[tokio::test]
async fn ten_thousand_bad_control_messages_are_each_refused_and_move_nothing() -> anyhow::Result<()>
{
    let users = TestUsers::create()?;
    let server = SurgmoeServer::start_sim(&users, &[]).await?;
    let rollout: Value = reqwest::Client::new()
        .post(server.at("api/rollouts"))
        .bearer_auth(&users.operator)
        .json(&json!({"source":"sim"}))
        .send()
        .await?
        .json()
        .await?;
    ensure!(rollout["state"] == "awaiting_approval", "{rollout}");
    let mut request = server.ws_url("ws/control").into_client_request()?;
    request.headers_mut().insert(
        "authorization",
        HeaderValue::from_str(&format!("Bearer {}", users.operator))?,
    );
    let (mut ws, _) = tokio_tungstenite::connect_async(request).await?;
    let _hello = ws.next().await.context("no hello")??;
    let seeds = seeds();
    let mut rng = Rng::new(20_261_216);
    let (mut sent, mut skipped_valid) = (0, 0);
    while sent < CASES {
        let text = mutate(&mut rng, &seeds);
        // A mutation that is still a valid message is not bad input: skip it.
        if ClientMessage::decode(&text).is_ok() {
            skipped_valid += 1;
            continue;
        }
        ws.send(Message::text(text.clone())).await?;
        sent += 1;
        let reply = loop {
            let message = tokio::time::timeout(Duration::from_secs(10), ws.next())
                .await
                .with_context(|| format!("no answer to {text:.200}"))?
                .context("the server closed the control socket")??;
            if let Message::Text(reply) = message {
                break reply;
            }
        };
        let reply: Value = serde_json::from_str(reply.as_str())?;
        ensure!(
            reply["type"] == "error" && reply["code"] == "bad_message",
            "{text:.200} was answered with {reply}"
        );
    }
    // Nothing moved, nothing was approved, and the server still answers a valid request.
    let status: Value = reqwest::Client::new()
        .get(server.at("api/rollouts/r-000001"))
        .bearer_auth(&users.viewer)
        .send()
        .await?
        .json()
        .await?;
    assert_eq!(status["state"], "awaiting_approval", "{status}");
    assert!(status["approved_at_ms"].is_null(), "{status}");
    ws.send(Message::text(
        json!({"v":1,"type":"approve","request_id":99,"rollout_id":"r-000001","approval_id":1})
            .to_string(),
    ))
    .await?;
    let ack = loop {
        if let Message::Text(t) = ws.next().await.context("closed")?? {
            break serde_json::from_str::<Value>(t.as_str())?;
        }
    };
    assert_eq!(ack["type"], "ack", "{ack}");
    eprintln!("fuzzed {sent} control messages ({skipped_valid} mutations were still valid)");
    Ok(())
}

#[tokio::test]
async fn ten_thousand_bad_rest_bodies_are_each_a_4xx_api_error() -> anyhow::Result<()> {
    let users = TestUsers::create()?;
    let server = SurgmoeServer::start_sim(&users, &[]).await?;
    let client = reqwest::Client::new();
    let seeds = seeds();
    let mut rng = Rng::new(7_261_216);
    let routes = [
        "api/rollouts",
        "api/rollouts/r-000001/abort",
        "api/rollouts/r-000001/stop",
        "api/rollouts/r-000001/approve",
    ];
    let mut sent = 0;
    while sent < CASES {
        let body = mutate(&mut rng, &seeds);
        let route = routes[rng.below(routes.len())];
        // Bodies that are valid requests for that route are not bad input.
        let valid = match route {
            "api/rollouts" => serde_json::from_str::<StartRolloutRequest>(&body).is_ok(),
            "api/rollouts/r-000001/approve" => {
                serde_json::from_str::<ApproveRequest>(&body).is_ok()
            }
            _ => serde_json::from_str::<EndRolloutRequest>(&body).is_ok(),
        };
        if valid {
            continue;
        }
        sent += 1;
        let response = client
            .post(server.at(route))
            .bearer_auth(&users.operator)
            .header("content-type", "application/json")
            .body(body.clone())
            .send()
            .await?;
        let status = response.status();
        ensure!(status.is_client_error(), "{route} {body:.200}: {status}");
        let text = response.text().await?;
        let error: ApiError = serde_json::from_str(&text).with_context(|| {
            format!(
                "{route} {body:.200}: {status} with a body that is not an ApiError: {text:.200}"
            )
        })?;
        ensure!(!error.message.is_empty());
    }
    // A body over the limit is refused as such (stop; an abort goes ahead whatever its body).
    let huge = json!({"reason": "x".repeat(100_000)}).to_string();
    let response = client
        .post(server.at("api/rollouts/r-000001/stop"))
        .bearer_auth(&users.operator)
        .header("content-type", "application/json")
        .body(huge)
        .send()
        .await?;
    assert_eq!(response.status(), 413);
    let _: ApiError = response.json().await?;
    // Still alive, and nothing was created by the noise.
    let list: Value = client
        .get(server.at("api/rollouts"))
        .bearer_auth(&users.viewer)
        .send()
        .await?
        .json()
        .await?;
    assert_eq!(list["rollouts"], json!([]), "{list}");
    Ok(())
}

#[tokio::test]
async fn bad_approvals_of_a_live_rollout_are_each_refused_and_approve_nothing() -> anyhow::Result<()>
{
    const APPROVALS: usize = 2_000;
    let users = TestUsers::create()?;
    let server = SurgmoeServer::start_sim(&users, &[]).await?;
    let client = reqwest::Client::new();
    let rollout: Value = client
        .post(server.at("api/rollouts"))
        .bearer_auth(&users.operator)
        .json(&json!({"source":"sim"}))
        .send()
        .await?
        .json()
        .await?;
    ensure!(rollout["state"] == "awaiting_approval", "{rollout}");
    let id = rollout["id"].as_str().context("an id")?.to_owned();
    // The operator holds the control lease, so a REST approval is judged on its body alone.
    let lease = surgmoe_e2e::hold_control_lease(&server, &users.operator).await?;
    let route = format!("api/rollouts/{id}/approve");
    let seeds = vec![
        json!({"approval_id": 1}),
        json!({"approval_id": 1, "note": "ok"}),
    ];
    let mut rng = Rng::new(20_261_218);
    let (mut sent, mut wrong_ids) = (0, 0);
    while sent < APPROVALS {
        // One in ten: a well-formed approval of another request (a retry of an earlier one, a
        // guess at a later one).
        let body = if rng.below(10) == 0 {
            let other = [0u64, 2, 3, 4_294_967_295][rng.below(4)];
            json!({ "approval_id": other }).to_string()
        } else {
            mutate(&mut rng, &seeds)
        };
        let parsed = serde_json::from_str::<ApproveRequest>(&body).ok();
        // The one body that approves (the pending request's id) is not bad input.
        if parsed.as_ref().is_some_and(|a| a.approval_id == 1) {
            continue;
        }
        sent += 1;
        let response = client
            .post(server.at(&route))
            .bearer_auth(&users.operator)
            .header("content-type", "application/json")
            .body(body.clone())
            .send()
            .await?;
        let status = response.status();
        let text = response.text().await?;
        let error: ApiError = serde_json::from_str(&text)
            .with_context(|| format!("{body:.200}: {status} {text:.200}"))?;
        if parsed.is_some() {
            // Well-formed, for another request than the pending one: refused as such.
            wrong_ids += 1;
            ensure!(status == 409, "{body:.200}: {status} {text:.200}");
            ensure!(error.message.contains("not the pending one"), "{text}");
        } else {
            ensure!(
                status.is_client_error(),
                "{body:.200}: {status} {text:.200}"
            );
        }
    }
    let status: Value = client
        .get(server.at(&format!("api/rollouts/{id}")))
        .bearer_auth(&users.viewer)
        .send()
        .await?
        .json()
        .await?;
    assert_eq!(status["state"], "awaiting_approval", "{status}");
    assert!(status["approved_at_ms"].is_null(), "{status}");
    // The pending approval still goes through.
    let approved = client
        .post(server.at(&route))
        .bearer_auth(&users.operator)
        .json(&json!({"approval_id": 1}))
        .send()
        .await?;
    assert_eq!(approved.status(), 200, "{}", approved.text().await?);
    eprintln!(
        "fuzzed {sent} approvals of a live roll-out ({wrong_ids} well-formed with a wrong id)"
    );
    lease.abort();
    Ok(())
}
