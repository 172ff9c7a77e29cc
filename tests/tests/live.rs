//! The live server end to end: the real binary with `--sim` and the scripted expert, real
//! sockets, real tokens. Create → approve → deadman → the arm moves → release → Held → abort;
//! the lease; roles that must never move the arm; heartbeat loss and disconnects; the audit log.

use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{Context as _, bail, ensure};
use futures_util::{SinkExt as _, StreamExt as _};
use serde_json::{Value, json};
use surgmoe_e2e::{SurgmoeServer, TestUsers, audit_codes};
use surgmoe_shared::frame::StereoFrame;
use surgmoe_shared::rest::{RolloutList, RolloutStatus};
use tokio::net::TcpStream;
use tokio_tungstenite::tungstenite::client::IntoClientRequest as _;
use tokio_tungstenite::tungstenite::http::HeaderValue;
use tokio_tungstenite::tungstenite::{self, Message};
use tokio_tungstenite::{MaybeTlsStream, WebSocketStream};

type Ws = WebSocketStream<MaybeTlsStream<TcpStream>>;

/// Generous: an e2e bound on a loaded 2-core CI machine, not a performance claim.
const WAIT: Duration = Duration::from_secs(20);

#[derive(Clone, Copy)]
enum Auth<'a> {
    Header(&'a str),
    Subprotocol(&'a str),
    None,
}

async fn connect(
    server: &SurgmoeServer,
    path: &str,
    auth: Auth<'_>,
) -> Result<Ws, tungstenite::Error> {
    let mut request = server.ws_url(path).into_client_request()?;
    let headers = request.headers_mut();
    match auth {
        Auth::Header(token) => {
            headers.insert(
                "authorization",
                HeaderValue::from_str(&format!("Bearer {token}")).expect("token is a header value"),
            );
        }
        Auth::Subprotocol(token) => {
            headers.insert(
                "sec-websocket-protocol",
                HeaderValue::from_str(&format!("surgmoe.v1, bearer.{token}"))
                    .expect("token is a header value"),
            );
        }
        Auth::None => {}
    }
    let (ws, _) = tokio_tungstenite::connect_async(request).await?;
    Ok(ws)
}

/// The next JSON text message (binary frames are skipped and counted).
async fn next_json(ws: &mut Ws, frames: &mut u64) -> anyhow::Result<Value> {
    loop {
        let message = tokio::time::timeout(WAIT, ws.next())
            .await
            .context("no message in time")?
            .context("the socket closed")??;
        match message {
            Message::Text(text) => return Ok(serde_json::from_str(text.as_str())?),
            Message::Binary(bytes) => {
                StereoFrame::decode(&bytes).map_err(|e| anyhow::anyhow!("bad frame: {e}"))?;
                *frames += 1;
            }
            Message::Close(frame) => bail!("closed: {frame:?}"),
            _ => {}
        }
    }
}

/// A viewer's `/ws/stream`, read until a telemetry message satisfies `wanted`.
struct Watcher {
    ws: Ws,
    frames: u64,
    predictions: Vec<Value>,
    events: Vec<Value>,
}

impl Watcher {
    async fn open(server: &SurgmoeServer, token: &str) -> anyhow::Result<Watcher> {
        let mut ws = connect(server, "ws/stream", Auth::Subprotocol(token)).await?;
        let mut frames = 0;
        let hello = next_json(&mut ws, &mut frames).await?;
        ensure!(
            hello["type"] == "hello" && hello["role"] == "viewer",
            "{hello}"
        );
        Ok(Watcher {
            ws,
            frames,
            predictions: Vec::new(),
            events: Vec::new(),
        })
    }

    async fn telemetry_until(
        &mut self,
        what: &str,
        wanted: impl Fn(&Value) -> bool,
    ) -> anyhow::Result<Value> {
        let started = Instant::now();
        loop {
            ensure!(started.elapsed() < WAIT, "telemetry never showed {what}");
            let message = next_json(&mut self.ws, &mut self.frames).await?;
            match message["type"].as_str() {
                Some("telemetry") if wanted(&message) => return Ok(message),
                Some("prediction") => self.predictions.push(message),
                Some("supervisor_event") => self.events.push(message),
                _ => {}
            }
        }
    }

    /// The size of the next stereo frame on the stream, per eye.
    async fn next_frame_size(&mut self) -> anyhow::Result<(u16, u16)> {
        let started = Instant::now();
        loop {
            ensure!(started.elapsed() < WAIT, "no stereo frame on the stream");
            let message = tokio::time::timeout(WAIT, self.ws.next())
                .await
                .context("no message in time")?
                .context("the socket closed")??;
            if let Message::Binary(bytes) = message {
                let frame =
                    StereoFrame::decode(&bytes).map_err(|e| anyhow::anyhow!("bad frame: {e}"))?;
                self.frames += 1;
                return Ok((frame.width, frame.height));
            }
        }
    }

    /// Every telemetry message for `span`.
    async fn telemetry_for(&mut self, span: Duration) -> anyhow::Result<Vec<Value>> {
        let started = Instant::now();
        let mut seen = Vec::new();
        while started.elapsed() < span {
            let message = next_json(&mut self.ws, &mut self.frames).await?;
            if message["type"] == "telemetry" {
                seen.push(message);
            }
        }
        // A check over a span is only as good as what arrived in it: at 30 Hz, at least one
        // message per 100 ms, and the loop's cycles advancing (not a republished snapshot).
        let cycles = |t: &Value| t["timing"]["cycles"].as_u64();
        ensure!(
            seen.len() as u128 >= span.as_millis() / 100
                && seen.first().and_then(cycles) < seen.last().and_then(cycles),
            "only {} telemetry messages from a running loop in {span:?}",
            seen.len()
        );
        Ok(seen)
    }
}

fn state(telemetry: &Value) -> &str {
    telemetry["rollout"]["state"].as_str().unwrap_or("none")
}

fn tip(telemetry: &Value) -> [f64; 3] {
    let p = &telemetry["robot"]["tip_position_m"];
    [0, 1, 2].map(|i| p[i].as_f64().unwrap_or(f64::NAN))
}

fn distance(a: [f64; 3], b: [f64; 3]) -> f64 {
    (0..3).map(|i| (a[i] - b[i]).powi(2)).sum::<f64>().sqrt()
}

/// An operator's `/ws/control`: heartbeats every 50 ms in the background (pressed or not, or
/// none at all), requests in between.
struct Operator {
    /// The enabling position the heartbeats report (`None`: they stop).
    held: Arc<Mutex<Option<&'static str>>>,
    requests: tokio::sync::mpsc::UnboundedSender<Value>,
    replies: tokio::sync::mpsc::UnboundedReceiver<Value>,
    task: tokio::task::JoinHandle<()>,
    next_request: u64,
}

impl Operator {
    async fn open(server: &SurgmoeServer, token: &str) -> anyhow::Result<Operator> {
        let mut ws = connect(server, "ws/control", Auth::Header(token)).await?;
        let hello = next_json(&mut ws, &mut 0).await?;
        ensure!(
            hello["type"] == "hello" && hello["role"] == "operator",
            "{hello}"
        );
        let held = Arc::new(Mutex::new(Some("released")));
        let (requests, mut outgoing) = tokio::sync::mpsc::unbounded_channel::<Value>();
        let (replies_tx, replies) = tokio::sync::mpsc::unbounded_channel();
        let beat = Arc::clone(&held);
        let task = tokio::spawn(async move {
            let (mut sink, mut stream) = ws.split();
            let mut seq = 0u64;
            let mut tick = tokio::time::interval(Duration::from_millis(50));
            loop {
                tokio::select! {
                    _ = tick.tick() => {
                        let position = *beat.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
                        if let Some(position) = position {
                            seq += 1;
                            let held = position == "enabled";
                            let beat = json!({"v":1,"type":"deadman","seq":seq,"held":held,
                                              "position":position,"source":"enabling_device"});
                            if sink.send(Message::text(beat.to_string())).await.is_err() { break; }
                        }
                    }
                    request = outgoing.recv() => {
                        let Some(request) = request else { break };
                        if sink.send(Message::text(request.to_string())).await.is_err() { break; }
                    }
                    incoming = stream.next() => match incoming {
                        Some(Ok(Message::Text(text))) => {
                            if let Ok(value) = serde_json::from_str::<Value>(text.as_str()) {
                                let _ = replies_tx.send(value);
                            }
                        }
                        Some(Ok(_)) => {}
                        _ => break,
                    },
                }
            }
        });
        Ok(Operator {
            held,
            requests,
            replies,
            task,
            next_request: 1,
        })
    }

    /// `Some(true)`: pressed (enabled); `Some(false)`: released; `None`: heartbeats stop.
    fn set(&self, held: Option<bool>) {
        self.set_position(held.map(|h| if h { "enabled" } else { "released" }));
    }

    /// The enabling device's position: `released`, `enabled` or `over_pressed`.
    fn set_position(&self, position: Option<&'static str>) {
        *self
            .held
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner) = position;
    }

    async fn request(&mut self, mut message: Value) -> anyhow::Result<Value> {
        let id = self.next_request;
        self.next_request += 1;
        message["request_id"] = json!(id);
        self.requests.send(message)?;
        loop {
            let reply = tokio::time::timeout(WAIT, self.replies.recv())
                .await
                .context("no reply in time")?
                .context("the control socket closed")?;
            if reply["request_id"] == json!(id) {
                return Ok(reply);
            }
        }
    }

    /// Drops the connection without a close handshake (a browser tab that died).
    fn vanish(self) {
        self.task.abort();
    }
}

async fn create(server: &SurgmoeServer, token: &str) -> anyhow::Result<RolloutStatus> {
    let response = reqwest::Client::new()
        .post(server.at("api/rollouts"))
        .bearer_auth(token)
        .json(&json!({"source":"sim","note":"e2e"}))
        .send()
        .await?;
    ensure!(
        response.status() == 201,
        "create: {} {}",
        response.status(),
        response.text().await?
    );
    Ok(response.json().await?)
}

#[tokio::test]
async fn approval_and_a_held_deadman_move_the_arm_release_holds_and_abort_ends_it()
-> anyhow::Result<()> {
    let users = TestUsers::create()?;
    let server = SurgmoeServer::start_sim(&users, &[]).await?;
    let mut watch = Watcher::open(&server, &users.viewer).await?;
    let idle = watch
        .telemetry_until("the first telemetry", |_| true)
        .await?;
    assert_eq!(idle["safety"]["motion_permitted"], false);

    let rollout = create(&server, &users.operator).await?;
    assert_eq!(rollout.id, "r-000001");
    let mut operator = Operator::open(&server, &users.operator).await?;

    // The lease: a second operator console is refused while the first is connected.
    let mut second = connect(&server, "ws/control", Auth::Header(&users.second_operator)).await?;
    let refusal = next_json(&mut second, &mut 0).await?;
    assert_eq!(refusal["type"], "error", "{refusal}");
    assert_eq!(refusal["code"], "lease_held", "{refusal}");

    let ack = operator
        .request(json!({"v":1,"type":"approve","rollout_id":rollout.id,"approval_id":1}))
        .await?;
    assert_eq!(ack["type"], "ack", "{ack}");
    let approved = watch
        .telemetry_until("the approved roll-out holding", |t| state(t) == "held")
        .await?;
    let start = tip(&approved);

    // Nobody but the lease holder can move it, whatever they send.
    for token in [&users.viewer, &users.supervisor] {
        let mut ws = connect(&server, "ws/control", Auth::Header(token)).await?;
        let _hello = next_json(&mut ws, &mut 0).await?;
        for (i, message) in [
            json!({"v":1,"type":"deadman","seq":1,"held":false}),
            json!({"v":1,"type":"deadman","seq":2,"held":true}),
            json!({"v":1,"type":"approve","request_id":7,"rollout_id":rollout.id,"approval_id":1}),
            json!({"v":1,"type":"deadman","seq":3,"held":true}),
        ]
        .into_iter()
        .enumerate()
        {
            ws.send(Message::text(message.to_string())).await?;
            let reply = next_json(&mut ws, &mut 0).await?;
            assert_eq!(reply["type"], "error", "message {i}: {reply}");
            assert_eq!(reply["code"], "forbidden", "message {i}: {reply}");
        }
    }
    for t in watch.telemetry_for(Duration::from_millis(500)).await? {
        assert_eq!(t["safety"]["motion_permitted"], false, "{t}");
    }

    // Press (after the release the heartbeats have been sending): the arm moves.
    operator.set(Some(true));
    let running = watch
        .telemetry_until("motion", |t| t["safety"]["motion_permitted"] == true)
        .await?;
    assert_eq!(state(&running), "running");
    watch
        .telemetry_until("the tip moving", |t| distance(tip(t), start) > 0.001)
        .await?;
    assert!(watch.frames > 0, "the stream carries stereo frames");
    let prediction = watch
        .predictions
        .last()
        .context("no prediction was streamed")?;
    assert_eq!(prediction["model"], "expert");
    assert!(prediction["pixels_left"].is_array(), "{prediction}");

    // Release: Held, and the arm stays where it is.
    let released = Instant::now();
    operator.set(Some(false));
    let held = watch
        .telemetry_until("the hold", |t| state(t) == "held")
        .await?;
    let hold_latency = released.elapsed();
    assert_eq!(held["safety"]["motion_permitted"], false);
    // Telemetry runs at 30 Hz and heartbeats every 50 ms: a hold shows within a few of each.
    // A figure, not an assertion (`surgmoe bench deadman` measures it): the wait above bounds it.
    eprintln!("held {hold_latency:?} after the release");
    let settled = watch.telemetry_for(Duration::from_millis(200)).await?;
    let at_rest = tip(settled.last().context("telemetry stopped")?);
    for t in watch.telemetry_for(Duration::from_millis(500)).await? {
        assert!(distance(tip(&t), at_rest) < 1e-4, "moved while held: {t}");
    }

    // The supervisor's abort ends it.
    let mut supervisor =
        connect(&server, "ws/control", Auth::Subprotocol(&users.supervisor)).await?;
    let _hello = next_json(&mut supervisor, &mut 0).await?;
    supervisor
        .send(Message::text(
            json!({"v":1,"type":"abort","request_id":9,"reason":"e2e abort"}).to_string(),
        ))
        .await?;
    let ack = next_json(&mut supervisor, &mut 0).await?;
    assert_eq!(ack["type"], "ack", "{ack}");
    let aborted = watch
        .telemetry_until("the abort", |t| state(t) == "aborted")
        .await?;
    assert!(
        aborted["rollout"]["end_reason"]
            .as_str()
            .is_some_and(|r| r.contains("e2e abort")),
        "{aborted}"
    );
    let list: RolloutList = reqwest::Client::new()
        .get(server.at("api/rollouts"))
        .bearer_auth(&users.viewer)
        .send()
        .await?
        .json()
        .await?;
    assert_eq!(list.rollouts.len(), 1);
    assert!(list.rollouts[0].approved_at_ms.is_some());
    let events: Value = reqwest::Client::new()
        .get(server.at(&format!("api/rollouts/{}/events", rollout.id)))
        .bearer_auth(&users.viewer)
        .send()
        .await?
        .json()
        .await?;
    let codes: Vec<&str> = events["events"]
        .as_array()
        .context("events")?
        .iter()
        .filter_map(|e| e["code"].as_str())
        .collect();
    for code in [
        "started",
        "approved",
        "deadman_press_edge",
        "deadman_released",
        "aborted",
    ] {
        assert!(codes.contains(&code), "{code} missing from {codes:?}");
    }

    // The audit log has every step (written behind the requests: the last rows are waited
    // for before the server is killed, which would lose what it had not written yet).
    drop(operator);
    surgmoe_e2e::wait_for_audit(&users, "the abort", |r| {
        r["kind"] == "action" && r["code"] == "abort"
    })
    .await?;
    server.kill().await?;
    let audit = audit_codes(&users)?;
    for (kind, code) in [
        ("server", "server_start"),
        ("login", "login"),
        ("action", "create"),
        ("action", "control_connect"),
        ("refusal", "lease_held"),
        ("refusal", "forbidden"),
        ("action", "approve"),
        ("transition", "approved"),
        ("action", "deadman_pressed"),
        ("transition", "deadman_press_edge"),
        ("action", "deadman_released"),
        ("transition", "deadman_released"),
        ("action", "abort"),
        ("transition", "aborted"),
    ] {
        assert!(
            audit.iter().any(|(k, c)| k == kind && c == code),
            "audit lacks {kind}/{code}: {audit:?}"
        );
    }
    Ok(())
}

/// A live server, a viewer's stream and a roll-out its operator has approved (it holds, waiting
/// for a press edge).
async fn approved_rollout(users: &TestUsers) -> anyhow::Result<(SurgmoeServer, Watcher, Operator)> {
    let server = SurgmoeServer::start_sim(users, &[]).await?;
    let mut watch = Watcher::open(&server, &users.viewer).await?;
    let rollout = create(&server, &users.operator).await?;
    let mut operator = Operator::open(&server, &users.operator).await?;
    let ack = operator
        .request(json!({"v":1,"type":"approve","rollout_id":rollout.id,"approval_id":1}))
        .await?;
    ensure!(ack["type"] == "ack", "{ack}");
    watch
        .telemetry_until("the approved roll-out holding", |t| state(t) == "held")
        .await?;
    Ok((server, watch, operator))
}

/// The id of the server's newest roll-out.
async fn server_rollout(server: &SurgmoeServer, users: &TestUsers) -> anyhow::Result<String> {
    let list = get_json(server, &users.viewer, "api/rollouts").await?;
    list["rollouts"]
        .as_array()
        .and_then(|r| r.last())
        .and_then(|r| r["id"].as_str())
        .map(str::to_owned)
        .context("no roll-out")
}

async fn abort_over_rest(
    server: &SurgmoeServer,
    token: &str,
    path: &str,
) -> anyhow::Result<(u16, Value)> {
    let response = reqwest::Client::new()
        .post(server.at(path))
        .bearer_auth(token)
        .json(&json!({"reason":"e2e abort"}))
        .send()
        .await?;
    Ok((response.status().as_u16(), response.json().await?))
}

#[tokio::test]
async fn an_abort_is_never_refused_for_a_stale_id_a_flooded_socket_or_a_dead_console()
-> anyhow::Result<()> {
    let users = TestUsers::create()?;
    let server = SurgmoeServer::start_sim(&users, &[]).await?;
    let (code, _) =
        abort_over_rest(&server, &users.supervisor, "api/rollouts/current/abort").await?;
    assert_eq!(code, 409, "nothing to abort yet");

    // The first roll-out, aborted by id, then again: the second abort answers its status.
    let first = create(&server, &users.operator).await?;
    let path = format!("api/rollouts/{}/abort", first.id);
    let (code, body) = abort_over_rest(&server, &users.supervisor, &path).await?;
    assert_eq!(
        (code, body["state"].as_str()),
        (200, Some("aborted")),
        "{body}"
    );
    let (code, body) = abort_over_rest(&server, &users.supervisor, &path).await?;
    assert_eq!(
        (code, body["state"].as_str()),
        (200, Some("aborted")),
        "idempotent: {body}"
    );

    // A stale id aborts the live roll-out instead of refusing.
    let second = create(&server, &users.operator).await?;
    let (code, body) = abort_over_rest(&server, &users.supervisor, &path).await?;
    assert_eq!(code, 200, "{body}");
    assert_eq!(body["id"].as_str(), Some(second.id.as_str()), "{body}");
    assert_eq!(body["state"], "aborted", "{body}");

    // An operator's socket flooded with heartbeats: an abort over it without an id still wins.
    let third = create(&server, &users.operator).await?;
    let mut flood = connect(&server, "ws/control", Auth::Header(&users.operator)).await?;
    let hello = next_json(&mut flood, &mut 0).await?;
    assert_eq!(hello["type"], "hello", "{hello}");
    for seq in 1..=2000u64 {
        let beat = json!({"v":1,"type":"deadman","seq":seq,"held":true});
        flood.send(Message::text(beat.to_string())).await?;
    }
    flood
        .send(Message::text(
            json!({"v":1,"type":"abort","request_id":7,"reason":"e2e flood"}).to_string(),
        ))
        .await?;
    let ack = loop {
        let reply = tokio::time::timeout(WAIT, next_json(&mut flood, &mut 0))
            .await
            .context("no answer to the abort")??;
        if reply["request_id"] == json!(7) {
            break reply;
        }
    };
    assert_eq!(ack["type"], "ack", "{ack}");
    let status: Value = get_json(
        &server,
        &users.viewer,
        &format!("api/rollouts/{}", third.id),
    )
    .await?;
    assert_eq!(status["state"], "aborted", "{status}");

    // The same console then hangs with its socket open (it neither reads nor sends): the REST
    // path, which the console uses beside the socket, aborts.
    let fourth = create(&server, &users.operator).await?;
    let (code, body) =
        abort_over_rest(&server, &users.operator, "api/rollouts/current/abort").await?;
    assert_eq!(code, 200, "{body}");
    assert_eq!(body["id"].as_str(), Some(fourth.id.as_str()), "{body}");
    assert_eq!(body["state"], "aborted", "{body}");
    // A bad body (no JSON, no reason) does not stop an abort: refused, noted, aborted.
    let fifth = create(&server, &users.operator).await?;
    let response = reqwest::Client::new()
        .post(server.at("api/rollouts/current/abort"))
        .bearer_auth(&users.supervisor)
        .header("content-type", "application/json")
        .body("not json")
        .send()
        .await?;
    assert_eq!(response.status(), 200);
    let body: Value = response.json().await?;
    assert_eq!(body["id"].as_str(), Some(fifth.id.as_str()), "{body}");
    assert_eq!(body["state"], "aborted", "{body}");
    let codes = audit_codes(&users)?;
    assert!(
        codes.iter().any(|(_, code)| code == "abort_redirected"),
        "the stale id is audited: {codes:?}"
    );
    drop(flood);
    Ok(())
}

async fn approve_over_rest(
    server: &SurgmoeServer,
    token: &str,
    rollout_id: &str,
    approval_id: u32,
) -> anyhow::Result<(u16, Value)> {
    let response = reqwest::Client::new()
        .post(server.at(&format!("api/rollouts/{rollout_id}/approve")))
        .bearer_auth(token)
        .json(&json!({ "approval_id": approval_id }))
        .send()
        .await?;
    Ok((response.status().as_u16(), response.json().await?))
}

#[tokio::test]
async fn a_rest_approval_needs_the_control_lease_and_the_pending_approval_id() -> anyhow::Result<()>
{
    let users = TestUsers::create()?;
    let server = SurgmoeServer::start_sim(&users, &[]).await?;
    let rollout = create(&server, &users.operator).await?;
    let pending = rollout
        .pending_approval
        .context("a new roll-out awaits approval")?;
    assert_eq!(pending.approval_id, 1, "{rollout:?}");
    // No console holds the lease: nobody's deadman could follow the approval.
    let (code, body) = approve_over_rest(&server, &users.operator, &rollout.id, 1).await?;
    assert_eq!(
        (code, body["code"].as_str()),
        (409, Some("lease_held")),
        "{body}"
    );
    // Another operator's console holds it: only that operator may approve.
    let operator = Operator::open(&server, &users.operator).await?;
    let (code, body) = approve_over_rest(&server, &users.second_operator, &rollout.id, 1).await?;
    assert_eq!(
        (code, body["code"].as_str()),
        (409, Some("lease_held")),
        "{body}"
    );
    // The lease holder, naming another request than the pending one: refused.
    let (code, body) = approve_over_rest(&server, &users.operator, &rollout.id, 2).await?;
    assert_eq!(
        (code, body["code"].as_str()),
        (409, Some("invalid_state")),
        "{body}"
    );
    assert!(
        body["message"]
            .as_str()
            .is_some_and(|m| m.contains("awaits approval 1")),
        "{body}"
    );
    let status = get_json(
        &server,
        &users.viewer,
        &format!("api/rollouts/{}", rollout.id),
    )
    .await?;
    assert_eq!(
        status["state"], "awaiting_approval",
        "nothing approved: {status}"
    );
    // The pending one: approved; a retry of it is answered and changes nothing.
    let (code, body) = approve_over_rest(&server, &users.operator, &rollout.id, 1).await?;
    assert_eq!(
        (code, body["state"].as_str()),
        (200, Some("held")),
        "{body}"
    );
    let (code, body) = approve_over_rest(&server, &users.operator, &rollout.id, 1).await?;
    assert_eq!(
        (code, body["state"].as_str()),
        (200, Some("held")),
        "{body}"
    );
    drop(operator);
    Ok(())
}

#[tokio::test]
async fn an_over_pressed_enabling_device_holds_and_only_release_then_enable_moves_again()
-> anyhow::Result<()> {
    let users = TestUsers::create()?;
    let (_server, mut watch, operator) = approved_rollout(&users).await?;
    operator.set_position(Some("enabled"));
    watch
        .telemetry_until("motion", |t| t["safety"]["motion_permitted"] == true)
        .await?;

    // A panic grip squeezes past enabling: the arm holds like a release.
    operator.set_position(Some("over_pressed"));
    let squeezed = watch
        .telemetry_until("the over-press hold", |t| state(t) == "held")
        .await?;
    assert_eq!(squeezed["safety"]["deadman"]["held"], false, "{squeezed}");

    // Back from over-press to enabled is not a press edge: the server counts the enabled
    // heartbeats and still holds.
    operator.set_position(Some("enabled"));
    let enabled = watch
        .telemetry_until("enabled heartbeats", |t| {
            t["safety"]["deadman"]["held"] == true
        })
        .await?;
    let seq = enabled["safety"]["deadman"]["last_seq"]
        .as_u64()
        .context("last_seq")?;
    let later = watch
        .telemetry_until("four more heartbeats", |t| {
            t["safety"]["deadman"]["last_seq"].as_u64() >= Some(seq + 4)
        })
        .await?;
    assert_eq!(state(&later), "held", "{later}");
    assert_eq!(later["safety"]["motion_permitted"], false, "{later}");

    // Released, then enabled: a press edge, and the arm moves again.
    operator.set_position(Some("released"));
    watch
        .telemetry_until("the release", |t| t["safety"]["deadman"]["held"] == false)
        .await?;
    operator.set_position(Some("enabled"));
    watch
        .telemetry_until("motion again", |t| t["safety"]["motion_permitted"] == true)
        .await?;
    operator.set(Some(false));
    watch
        .telemetry_until("the final hold", |t| state(t) == "held")
        .await?;
    let codes = audit_codes(&users)?;
    assert!(
        codes.iter().any(|(_, code)| code == "deadman_over_pressed"),
        "the over-press is audited: {codes:?}"
    );
    Ok(())
}

#[tokio::test]
async fn lost_heartbeats_and_a_vanished_console_hold_the_arm_and_free_the_lease()
-> anyhow::Result<()> {
    let users = TestUsers::create()?;
    let (server, mut watch, operator) = approved_rollout(&users).await?;
    let rollout_id = server_rollout(&server, &users).await?;
    // The approval needs a release → press edge after it: let released heartbeats reach the
    // supervisor first (a press right after the approval is, correctly, no edge).
    tokio::time::sleep(Duration::from_millis(150)).await;
    operator.set(Some(true));
    watch
        .telemetry_until("motion", |t| state(t) == "running")
        .await?;

    // Heartbeats stop (a hung page): the supervisor holds.
    operator.set(None);
    let held = watch
        .telemetry_until("the hold", |t| state(t) == "held")
        .await?;
    assert_eq!(held["safety"]["deadman"]["fresh"], false, "{held}");
    // Heartbeats return pressed: no motion without a new press edge (checked once they have
    // reached the server).
    operator.set(Some(true));
    watch
        .telemetry_until("the pressed heartbeats", |t| {
            t["safety"]["deadman"]["held"] == true && t["safety"]["deadman"]["fresh"] == true
        })
        .await?;
    for t in watch.telemetry_for(Duration::from_millis(400)).await? {
        assert_eq!(t["safety"]["motion_permitted"], false, "{t}");
    }
    operator.set(Some(false));
    tokio::time::sleep(Duration::from_millis(150)).await;
    operator.set(Some(true));
    watch
        .telemetry_until("motion again", |t| state(t) == "running")
        .await?;

    // The console vanishes mid-motion: the hold comes with the disconnect.
    operator.vanish();
    let held = watch
        .telemetry_until("the hold", |t| state(t) == "held")
        .await?;
    assert_eq!(held["safety"]["motion_permitted"], false);
    watch
        .telemetry_until("the lease freed", |t| {
            t["safety"]["control_lease"].is_null()
        })
        .await?;
    // Another operator can take over; its first press is a fresh edge.
    let next = Operator::open(&server, &users.second_operator).await?;
    next.set(Some(false));
    tokio::time::sleep(Duration::from_millis(150)).await;
    next.set(Some(true));
    watch
        .telemetry_until("motion under the new operator", |t| state(t) == "running")
        .await?;
    let stop = reqwest::Client::new()
        .post(server.at(&format!("api/rollouts/{rollout_id}/stop")))
        .bearer_auth(&users.second_operator)
        .json(&json!({"reason":"done"}))
        .send()
        .await?;
    assert_eq!(stop.status(), 200);
    watch
        .telemetry_until("completion", |t| state(t) == "completed")
        .await?;
    Ok(())
}

#[tokio::test]
async fn a_lease_holder_that_answers_pings_but_sends_no_heartbeat_loses_the_lease()
-> anyhow::Result<()> {
    // A frozen tab: its socket stays open and the client library answers every ping, but the
    // page's own heartbeats have stopped.
    let users = TestUsers::create()?;
    let (server, mut watch, operator) = approved_rollout(&users).await?;
    watch
        .telemetry_until("the lease taken", |t| {
            t["safety"]["control_lease"].is_string()
        })
        .await?;
    operator.set(None);
    let stopped = std::time::Instant::now();
    watch
        .telemetry_until("the lease freed", |t| {
            t["safety"]["control_lease"].is_null()
        })
        .await?;
    let after = stopped.elapsed();
    eprintln!("the silent lease holder lost the lease after {after:?}");
    assert!(
        after >= Duration::from_millis(900),
        "freed before the 1 s limit: {after:?}"
    );
    // Another console takes it at once.
    let next = Operator::open(&server, &users.second_operator).await?;
    watch
        .telemetry_until("the lease taken again", |t| {
            t["safety"]["control_lease"].is_string()
        })
        .await?;
    drop(next);
    drop(operator);
    Ok(())
}

#[tokio::test]
async fn a_user_removed_on_a_running_server_is_refused_within_a_second_and_loses_the_lease()
-> anyhow::Result<()> {
    let users = TestUsers::create()?;
    let (server, mut watch, _operator) = approved_rollout(&users).await?;
    let whoami = |token: String| {
        let url = server.at("api/whoami");
        async move {
            reqwest::Client::new()
                .get(url)
                .bearer_auth(token)
                .send()
                .await
                .map(|r| r.status().as_u16())
        }
    };
    assert_eq!(
        whoami(users.operator.clone()).await?,
        200,
        "verified (and cached)"
    );
    watch
        .telemetry_until("the lease taken", |t| {
            t["safety"]["control_lease"].is_string()
        })
        .await?;
    let removed = std::process::Command::new(surgmoe_e2e::surgmoe_binary()?)
        .args(["users", "remove", "olivia", "--config"])
        .arg(&users.config)
        .output()?;
    ensure!(
        removed.status.success(),
        "{}",
        String::from_utf8_lossy(&removed.stderr)
    );
    let at = Instant::now();
    loop {
        if whoami(users.operator.clone()).await? == 401 {
            break;
        }
        ensure!(at.elapsed() < WAIT, "the removed user's token still works");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let refused_after = at.elapsed();
    eprintln!("the removed user's token was refused {refused_after:?} after `users remove`");
    assert!(refused_after < Duration::from_secs(1), "{refused_after:?}");
    // Their open control connection is closed: the lease is free, the arm holds.
    watch
        .telemetry_until("the lease freed", |t| {
            t["safety"]["control_lease"].is_null()
        })
        .await?;
    // Everyone else still gets in, and the removal is on the record.
    assert_eq!(whoami(users.viewer.clone()).await?, 200);
    drop(server);
    let codes = audit_codes(&users)?;
    assert!(
        codes.contains(&("server".to_owned(), "user_removed".to_owned())),
        "{codes:?}"
    );
    Ok(())
}

#[tokio::test]
async fn a_user_removed_and_added_again_at_once_ends_the_old_tokens_sessions() -> anyhow::Result<()>
{
    let users = TestUsers::create()?;
    let (server, mut watch, _operator) = approved_rollout(&users).await?;
    watch
        .telemetry_until("the lease taken", |t| {
            t["safety"]["control_lease"].is_string()
        })
        .await?;
    // Both within one poll of the config: the name and the role are the same, the token is not.
    let binary = surgmoe_e2e::surgmoe_binary()?;
    let run = |args: &[&str]| {
        std::process::Command::new(&binary)
            .args(args)
            .arg("--config")
            .arg(&users.config)
            .output()
    };
    ensure!(run(&["users", "remove", "olivia"])?.status.success());
    let added = run(&["users", "add", "olivia", "--role", "operator"])?;
    ensure!(added.status.success());
    let new_token = String::from_utf8(added.stdout)?.trim().to_owned();
    watch
        .telemetry_until("the old token's lease freed", |t| {
            t["safety"]["control_lease"].is_null()
        })
        .await?;
    let status = |token: String| {
        let request = reqwest::Client::new()
            .get(server.at("api/whoami"))
            .bearer_auth(token);
        async move { request.send().await.map(|r| r.status().as_u16()) }
    };
    assert_eq!(status(users.operator.clone()).await?, 401, "the old token");
    // The lease frees on the reload that saw the removal; when the two commands straddle a
    // poll of the config, the addition is the next reload's (within the second the contract
    // gives), so the new token is waited for, not asked once.
    let at = Instant::now();
    while status(new_token.clone()).await? != 200 {
        ensure!(
            at.elapsed() < Duration::from_secs(2),
            "the new token is still refused 2 s after the lease freed"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    assert_eq!(
        status(users.operator.clone()).await?,
        401,
        "the old token, still"
    );
    Ok(())
}

#[tokio::test]
async fn websockets_beyond_the_cap_are_refused_until_one_closes() -> anyhow::Result<()> {
    let users = TestUsers::create()?;
    let server = SurgmoeServer::start_sim(&users, &[]).await?;
    let mut open = Vec::new();
    for _ in 0..128 {
        // Viewers on /ws/control: they may do nothing, and get no video.
        open.push(connect(&server, "ws/control", Auth::Header(&users.viewer)).await?);
    }
    match connect(&server, "ws/control", Auth::Header(&users.viewer)).await {
        Err(tungstenite::Error::Http(response)) => assert_eq!(response.status(), 503),
        other => anyhow::bail!("the 129th socket: {:?}", other.map(|_| "accepted")),
    }
    // One closes: its place is given back.
    drop(open.pop());
    let deadline = Instant::now() + WAIT;
    loop {
        match connect(&server, "ws/control", Auth::Header(&users.viewer)).await {
            Ok(ws) => {
                open.push(ws);
                break;
            }
            Err(_) if Instant::now() < deadline => {
                tokio::time::sleep(Duration::from_millis(20)).await;
            }
            Err(error) => anyhow::bail!("no place came back: {error}"),
        }
    }
    Ok(())
}

#[tokio::test]
async fn a_client_message_over_the_size_limit_closes_the_socket_and_changes_nothing()
-> anyhow::Result<()> {
    let users = TestUsers::create()?;
    let (server, mut watch, _operator) = approved_rollout(&users).await?;
    for path in ["ws/control", "ws/stream"] {
        // A supervisor's socket: an abort is the largest message the protocol has.
        let mut ws = connect(&server, path, Auth::Header(&users.supervisor)).await?;
        let _hello = next_json(&mut ws, &mut 0).await?;
        let huge = json!({"v":1,"type":"abort","request_id":1,"rollout_id":null,
                          "reason":"x".repeat(100_000)});
        let _ = ws.send(Message::text(huge.to_string())).await;
        let closed = tokio::time::timeout(WAIT, async {
            loop {
                match ws.next().await {
                    Some(Ok(Message::Close(_))) | None | Some(Err(_)) => return,
                    Some(Ok(_)) => {}
                }
            }
        })
        .await;
        assert!(closed.is_ok(), "{path}: the socket stayed open");
    }
    // The oversized abort was never read: the roll-out is as it was.
    let t = watch
        .telemetry_until("telemetry", |t| t["rollout"].is_object())
        .await?;
    assert_eq!(state(&t), "held", "{t}");
    Ok(())
}

#[tokio::test]
async fn bad_tokens_from_one_address_are_rate_limited_with_retry_after() -> anyhow::Result<()> {
    let users = TestUsers::create()?;
    let server = SurgmoeServer::start_sim(&users, &[]).await?;
    let client = reqwest::Client::new();
    let whoami = |token: String| {
        let request = client.get(server.at("api/whoami")).bearer_auth(token);
        async move { request.send().await }
    };
    assert_eq!(whoami(users.operator.clone()).await?.status(), 200);
    // A real user's name with wrong secrets, as fast as one client sends them.
    let (mut unauthorized, mut limited) = (0, 0);
    let started = Instant::now();
    for i in 0..30 {
        let asked = Instant::now();
        let response = whoami(format!("smt_olivia_{i:064x}")).await?;
        match response.status().as_u16() {
            401 => unauthorized += 1,
            429 => {
                limited += 1;
                // Answered late, so a flood is slowed to a few requests a second.
                assert!(
                    asked.elapsed() >= Duration::from_millis(200),
                    "a 429 after {:?}",
                    asked.elapsed()
                );
                assert_eq!(
                    response
                        .headers()
                        .get("retry-after")
                        .map(|v| v.to_str().ok()),
                    Some(Some("1"))
                );
                let body: Value = response.json().await?;
                assert_eq!(body["code"], "rate_limited", "{body}");
            }
            other => anyhow::bail!("bad token {i}: {other}"),
        }
    }
    let elapsed = started.elapsed().as_secs_f64();
    eprintln!(
        "30 bad tokens in {elapsed:.1} s: {unauthorized} verified and refused, {limited} rate limited"
    );
    // The burst (10) is verified, then the address earns 2 a second back, no more.
    let allowed = 10 + (2.0 * elapsed).ceil() as usize + 1;
    assert!(
        (10..=allowed).contains(&unauthorized),
        "{unauthorized} verified in {elapsed:.1} s (at most {allowed})"
    );
    assert!(limited >= 10, "{limited} limited");
    assert_eq!(unauthorized + limited, 30);
    // A token that already verified is not held up, and the allowance comes back.
    assert_eq!(whoami(users.operator.clone()).await?.status(), 200);
    tokio::time::sleep(Duration::from_millis(1100)).await;
    assert_eq!(whoami("smt_olivia_00".to_owned()).await?.status(), 401);
    Ok(())
}

#[tokio::test]
async fn websockets_refuse_missing_and_wrong_tokens_and_rest_refuses_wrong_roles()
-> anyhow::Result<()> {
    let users = TestUsers::create()?;
    let server = SurgmoeServer::start_sim(&users, &[]).await?;
    for path in ["ws/stream", "ws/control"] {
        for auth in [
            Auth::None,
            Auth::Header("smt_olivia_00"),
            Auth::Subprotocol("smt_vic_0123"),
        ] {
            match connect(&server, path, auth).await {
                Err(tungstenite::Error::Http(response)) => {
                    assert_eq!(response.status(), 401, "{path}");
                }
                other => bail!("{path}: expected a 401, got {other:?}"),
            }
        }
    }
    let client = reqwest::Client::new();
    for token in [&users.viewer, &users.supervisor] {
        let response = client
            .post(server.at("api/rollouts"))
            .bearer_auth(token)
            .json(&json!({"source":"sim"}))
            .send()
            .await?;
        assert_eq!(response.status(), 403);
    }
    let response = client.get(server.at("api/rollouts")).send().await?;
    assert_eq!(response.status(), 401);
    // Acknowledging an arm fault is the operator's, needs a reason, and never during a roll-out.
    let acknowledge = |token: &str, body: Value| {
        client
            .post(server.at("api/rig/acknowledge"))
            .bearer_auth(token)
            .json(&body)
            .send()
    };
    for token in [&users.viewer, &users.supervisor] {
        let response = acknowledge(token, json!({"reason": "clear"})).await?;
        assert_eq!(response.status(), 403);
    }
    let response = acknowledge(&users.operator, json!({"reason": " "})).await?;
    assert_eq!(response.status(), 400);
    let response = acknowledge(&users.operator, json!({"reason": "nothing latched"})).await?;
    assert_eq!(response.status(), 204);
    create(&server, &users.operator).await?;
    let response = acknowledge(&users.operator, json!({"reason": "mid roll-out"})).await?;
    assert_eq!(response.status(), 409);
    let codes = audit_codes(&users)?;
    assert!(
        codes.contains(&("action".to_owned(), "fault_acknowledged".to_owned())),
        "{codes:?}"
    );
    let response = client.get(server.at("metrics")).send().await?;
    assert_eq!(response.status(), 401);
    let metrics = client
        .get(server.at("metrics"))
        .bearer_auth(&users.viewer)
        .send()
        .await?
        .text()
        .await?;
    assert!(
        metrics.contains("surgmoe_servo_deadline_misses_total"),
        "{metrics}"
    );
    Ok(())
}

/// Approves the current roll-out, presses the deadman and waits until `frames` frames of it are
/// recorded (telemetry says so).
async fn record_frames(
    watch: &mut Watcher,
    operator: &mut Operator,
    rollout_id: &str,
    frames: u64,
) -> anyhow::Result<Value> {
    operator.set(Some(false));
    let ack = operator
        .request(json!({"v":1,"type":"approve","rollout_id":rollout_id,"approval_id":1}))
        .await?;
    ensure!(ack["type"] == "ack", "{ack}");
    watch
        .telemetry_until("the approved roll-out holding", |t| state(t) == "held")
        .await?;
    watch.telemetry_for(Duration::from_millis(150)).await?;
    operator.set(Some(true));
    watch
        .telemetry_until("motion", |t| t["safety"]["motion_permitted"] == true)
        .await?;
    let started = Instant::now();
    loop {
        let t = watch
            .telemetry_until("recording", |t| t["recording"]["active"] == true)
            .await?;
        if t["recording"]["frames"].as_u64().unwrap_or(0) >= frames {
            return Ok(t);
        }
        ensure!(
            started.elapsed() < WAIT * 2,
            "the recording stalled: {}",
            t["recording"]
        );
    }
}

async fn get_json(server: &SurgmoeServer, token: &str, path: &str) -> anyhow::Result<Value> {
    let response = reqwest::Client::new()
        .get(server.at(path))
        .bearer_auth(token)
        .send()
        .await?;
    ensure!(response.status() == 200, "{path}: {}", response.status());
    Ok(response.json().await?)
}

/// LeRobot's own loader, when its virtualenv is installed (dev machines; CI has no PyTorch).
fn lerobot_loads(dir: &std::path::Path) -> anyhow::Result<Option<String>> {
    let Some(python) = surgmoe_e2e::lerobot_python() else {
        eprintln!("LeRobot is not installed here: only surgmoe's reader checks the recording");
        return Ok(None);
    };
    let output = std::process::Command::new(python)
        .arg(surgmoe_e2e::repo_root().join("scripts/check_lerobot_dataset.py"))
        .arg(dir)
        .output()?;
    let text = String::from_utf8_lossy(&output.stdout).into_owned();
    ensure!(
        output.status.success(),
        "LeRobot cannot load {}: {text}{}",
        dir.display(),
        String::from_utf8_lossy(&output.stderr)
    );
    Ok(Some(text))
}

/// A small file system that fills up: a tmpfs of `size` mounted on `dir`, unmounted on drop.
struct SmallDisk(std::path::PathBuf);

impl SmallDisk {
    /// `None` (and why) where this machine cannot mount one (it needs root).
    fn mount(dir: &std::path::Path, size: &str) -> Result<SmallDisk, String> {
        let output = std::process::Command::new("mount")
            .args(["-t", "tmpfs", "-o", &format!("size={size}"), "tmpfs"])
            .arg(dir)
            .output()
            .map_err(|e| e.to_string())?;
        if output.status.success() {
            Ok(SmallDisk(dir.to_owned()))
        } else {
            Err(String::from_utf8_lossy(&output.stderr).trim().to_owned())
        }
    }
}

impl SmallDisk {
    /// Grows the file system to `size` (a disk that was full gets room again).
    fn grow(&self, size: &str) -> anyhow::Result<()> {
        let status = std::process::Command::new("mount")
            .args(["-o", &format!("remount,size={size}")])
            .arg(&self.0)
            .status()?;
        ensure!(status.success(), "remount {}: {status}", self.0.display());
        Ok(())
    }
}

impl Drop for SmallDisk {
    fn drop(&mut self) {
        let _ = std::process::Command::new("umount")
            .arg("-l")
            .arg(&self.0)
            .status();
    }
}

#[tokio::test]
async fn the_servers_recorder_on_a_full_disk_faults_the_rollout_and_says_why() -> anyhow::Result<()>
{
    let users = TestUsers::create()?;
    let record = users.data_dir().join("small-disk");
    std::fs::create_dir_all(&record)?;
    // 1 MiB: the dataset's metadata and a few batches of frames, then ENOSPC.
    let disk = match SmallDisk::mount(&record, "1m") {
        Ok(disk) => disk,
        Err(why) => {
            eprintln!("skipped: cannot mount a 1 MiB tmpfs for the full disk here ({why})");
            return Ok(());
        }
    };
    let record_arg = record.to_string_lossy().into_owned();
    let server = SurgmoeServer::start_sim(&users, &["--record-dir", record_arg.as_str()]).await?;
    let mut watch = Watcher::open(&server, &users.viewer).await?;
    let mut operator = Operator::open(&server, &users.operator).await?;
    let rollout = create(&server, &users.operator).await?;
    let ack = operator
        .request(json!({"v":1,"type":"approve","rollout_id":rollout.id,"approval_id":1}))
        .await?;
    ensure!(ack["type"] == "ack", "{ack}");
    tokio::time::sleep(Duration::from_millis(150)).await;
    operator.set(Some(true));
    let faulted = watch
        .telemetry_until("the recording fault", |t| state(t) == "faulted")
        .await?;
    let status = get_json(
        &server,
        &users.viewer,
        &format!("api/rollouts/{}", rollout.id),
    )
    .await?;
    assert_eq!(status["state"], "faulted", "{status}");
    assert!(
        status["end_reason"]
            .as_str()
            .is_some_and(|r| r.contains("recorder cannot write")),
        "the roll-out ended on the recorder: {status}"
    );
    assert_eq!(
        faulted["safety"]["faults"][0]["code"], "recording_failed",
        "{faulted}"
    );
    assert!(
        faulted["recording"]["error"]
            .as_str()
            .is_some_and(|e| e.contains("No space left on device")),
        "telemetry says why the recorder failed: {}",
        faulted["recording"]
    );
    assert_eq!(faulted["safety"]["motion_permitted"], false);
    let handed = faulted["recording"]["frames_handed"].as_u64().unwrap_or(0);
    let refused = reqwest::Client::new()
        .post(server.at("api/rollouts"))
        .bearer_auth(&users.operator)
        .json(&json!({"source":"sim"}))
        .send()
        .await?;
    assert_eq!(refused.status(), 409);
    let body: Value = refused.json().await?;
    assert!(
        body["message"]
            .as_str()
            .is_some_and(|m| m.contains("acknowledge")),
        "{body}"
    );

    // The faulted episode keeps what it staged before the disk filled: once there is room, it
    // is in the dataset (committed then, or kept staged and committed before the next episode).
    disk.grow("64m")?;
    // The recorder says when it can write again (the status bar's "recording FAILED" clears),
    // as the operator sees before going on; a roll-out started before then faults as well.
    watch
        .telemetry_until("the recorder recovered", |t| {
            t["recording"]["error"].is_null() && t["recording"]["active"] == false
        })
        .await?;
    let acknowledged = reqwest::Client::new()
        .post(server.at("api/rig/acknowledge"))
        .bearer_auth(&users.operator)
        .json(&json!({"reason":"the recording disk was grown"}))
        .send()
        .await?;
    ensure!(
        acknowledged.status().is_success(),
        "acknowledge: {}",
        acknowledged.text().await?
    );
    let next = create(&server, &users.operator).await?;
    let ack = operator
        .request(json!({"v":1,"type":"approve","rollout_id":next.id,"approval_id":1}))
        .await?;
    ensure!(ack["type"] == "ack", "{ack}");
    let listed = wait_for_episodes(&server, &users.viewer, 1).await?;
    let episode = &listed["episodes"][0];
    assert_eq!(episode["rollout_id"], rollout.id.as_str(), "{listed}");
    let kept = episode["frames"].as_u64().unwrap_or(0);
    assert!(
        kept >= 30 && kept <= handed,
        "the faulted episode keeps its staged frames: {kept} of {handed} handed: {listed}"
    );
    assert!(
        matches!(episode["outcome"].as_str(), Some("faulted" | "interrupted")),
        "{listed}"
    );
    // The next roll-out records instead of faulting.
    let recording = watch
        .telemetry_until("the next roll-out recording", |t| {
            t["rollout"]["id"] == next.id.as_str()
                && t["recording"]["active"] == true
                && t["recording"]["frames_handed"].as_u64() >= Some(30)
                && t["recording"]["frames"].as_u64() >= Some(30)
        })
        .await?;
    assert_ne!(state(&recording), "faulted", "{recording}");
    assert_eq!(recording["recording"]["error"], Value::Null, "{recording}");
    drop(server);
    drop(disk);
    Ok(())
}

/// Polls the episodes list until it holds `count` episodes (at most 20 s).
async fn wait_for_episodes(
    server: &SurgmoeServer,
    token: &str,
    count: usize,
) -> anyhow::Result<Value> {
    let deadline = tokio::time::Instant::now() + Duration::from_secs(20);
    loop {
        let listed = get_json(server, token, "api/episodes").await?;
        if listed["episodes"].as_array().map_or(0, Vec::len) >= count {
            return Ok(listed);
        }
        ensure!(
            tokio::time::Instant::now() < deadline,
            "no {count} episodes listed: {listed}"
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

/// Fills the file system under `dir` with one file, until it is full; returns its path.
fn fill(dir: &std::path::Path) -> std::path::PathBuf {
    use std::io::Write as _;
    let path = dir.join("filler");
    let mut file = std::fs::File::create(&path).expect("filler");
    let chunk = vec![0u8; 64 * 1024];
    while file.write_all(&chunk).is_ok() {}
    let _ = file.sync_all();
    path
}

#[tokio::test]
async fn an_audit_log_that_cannot_be_written_holds_the_arm_and_refuses_starts_until_it_can()
-> anyhow::Result<()> {
    let users = TestUsers::create()?;
    let data = users.data_dir();
    std::fs::create_dir_all(&data)?;
    let disk = match SmallDisk::mount(&data, "2m") {
        Ok(disk) => disk,
        Err(why) => {
            eprintln!("skipped: cannot mount a small tmpfs for the audit log here ({why})");
            return Ok(());
        }
    };
    let (server, mut watch, operator) = approved_rollout(&users).await?;
    let rollout_id = server_rollout(&server, &users).await?;
    tokio::time::sleep(Duration::from_millis(150)).await;
    operator.set(Some(true));
    watch
        .telemetry_until("motion", |t| state(t) == "running")
        .await?;
    // The disk fills; the next entry (a refused request, audited) cannot be written.
    let filler = fill(&data);
    let client = reqwest::Client::new();
    let refused = client
        .post(server.at("api/rollouts"))
        .bearer_auth(&users.viewer)
        .json(&json!({"source":"sim"}))
        .send()
        .await?;
    assert_eq!(refused.status(), 403);
    let held = watch
        .telemetry_until("the hold on the audit", |t| state(t) == "held")
        .await?;
    assert_eq!(
        held["safety"]["deadman"]["held"], true,
        "held with the deadman pressed: {held}"
    );
    assert_eq!(held["safety"]["motion_permitted"], false);
    // Nothing starts while the record cannot be written.
    let start = client
        .post(server.at("api/rollouts"))
        .bearer_auth(&users.operator)
        .json(&json!({"source":"sim"}))
        .send()
        .await?;
    assert_eq!(start.status(), 503);
    let body: Value = start.json().await?;
    assert!(
        body["message"]
            .as_str()
            .is_some_and(|m| m.contains("audit log cannot be written")),
        "{body}"
    );
    // Room again: the server's own probe finds the log writable (nobody needs to act), and a
    // fresh press moves the arm again.
    std::fs::remove_file(&filler)?;
    // Nothing else writes for 1.5 s: the hub's probe (or SQLite reusing its WAL's space) finds
    // the log writable again.
    tokio::time::sleep(Duration::from_millis(1500)).await;
    operator.set(Some(false));
    tokio::time::sleep(Duration::from_millis(150)).await;
    operator.set(Some(true));
    watch
        .telemetry_until("motion after the audit came back", |t| {
            state(t) == "running"
        })
        .await?;
    let stop = client
        .post(server.at(&format!("api/rollouts/{rollout_id}/stop")))
        .bearer_auth(&users.operator)
        .json(&json!({"reason":"done"}))
        .send()
        .await?;
    assert_eq!(stop.status(), 200);
    drop(server);
    let codes = audit_codes(&users)?;
    assert!(
        codes.contains(&("refusal".to_owned(), "forbidden".to_owned())),
        "the refusal audited while the disk was full was kept and written afterwards: {codes:?}"
    );
    // What was written is an intact chain (the lost entries were never written).
    let verify = std::process::Command::new(surgmoe_e2e::surgmoe_binary()?)
        .args(["audit", "verify", "--data-dir"])
        .arg(&data)
        .output()?;
    assert!(
        verify.status.success(),
        "{}{}",
        String::from_utf8_lossy(&verify.stdout),
        String::from_utf8_lossy(&verify.stderr)
    );
    drop(disk);
    Ok(())
}

/// `--record-dir DIR` and `more`, with the phantom's stall limits relaxed (`--sim` allows it):
/// with the suite's other servers and browsers on 2 cores a render can come later than the
/// rig's 250 ms, which faults the roll-out as it should (the supervisor's tests check that);
/// these tests are about recording.
fn recording_flags<'a>(record_dir: &'a str, more: &[&'a str]) -> Vec<&'a str> {
    let mut flags = vec![
        "--record-dir",
        record_dir,
        "--camera-stall-ms",
        "1000",
        "--inference-stall-ms",
        "2000",
    ];
    flags.extend_from_slice(more);
    flags
}

/// Records one roll-out nobody watches: created, approved, pressed until the recording holds
/// `frames` frames, stopped; returns its id and the episodes list once its episode is committed.
async fn record_unwatched(
    server: &SurgmoeServer,
    users: &TestUsers,
    frames: u64,
) -> anyhow::Result<(String, Value)> {
    let mut operator = Operator::open(server, &users.operator).await?;
    let rollout = create(server, &users.operator).await?;
    operator.set(Some(false));
    let ack = operator
        .request(json!({"v":1,"type":"approve","rollout_id":rollout.id,"approval_id":1}))
        .await?;
    ensure!(ack["type"] == "ack", "{ack}");
    tokio::time::sleep(Duration::from_millis(300)).await;
    operator.set(Some(true));
    let started = Instant::now();
    loop {
        let list = get_json(server, &users.viewer, "api/episodes").await?;
        if list["recording"]["frames"].as_u64().unwrap_or(0) >= frames {
            break;
        }
        if started.elapsed() >= WAIT * 2 {
            let status = get_json(
                server,
                &users.viewer,
                &format!("api/rollouts/{}", rollout.id),
            )
            .await?;
            bail!("nothing recorded without a viewer: {list}; the roll-out: {status}");
        }
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
    operator.set(Some(false));
    let stop = reqwest::Client::new()
        .post(server.at(&format!("api/rollouts/{}/stop", rollout.id)))
        .bearer_auth(&users.operator)
        .json(&json!({"reason":"enough for the test"}))
        .send()
        .await?;
    ensure!(stop.status() == 200, "stop: {}", stop.status());
    let started = Instant::now();
    loop {
        let list = get_json(server, &users.viewer, "api/episodes").await?;
        if list["episodes"].as_array().map(Vec::len) == Some(1) {
            return Ok((rollout.id, list));
        }
        ensure!(
            started.elapsed() < WAIT,
            "the episode was never committed: {list}"
        );
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
}

#[tokio::test]
async fn a_roll_out_nobody_watches_is_recorded_all_the_same() -> anyhow::Result<()> {
    // No `/ws/stream` viewer: the server encodes frames for the recorder alone (an idle server
    // encodes nothing, but an approved roll-out is recorded whether anyone watches or not).
    let users = TestUsers::create()?;
    let record = users.data_dir().join("recordings");
    let record_arg = record.to_string_lossy().into_owned();
    let server = SurgmoeServer::start_sim(&users, &recording_flags(&record_arg, &[])).await?;
    let (rollout, list) = record_unwatched(&server, &users, 30).await?;
    ensure!(
        list["episodes"][0]["rollout_id"] == rollout.as_str(),
        "{list}"
    );
    Ok(())
}

#[tokio::test]
async fn roll_outs_are_recorded_and_a_killed_server_loses_at_most_the_last_batch()
-> anyhow::Result<()> {
    use surgmoe_models::dataset::Dataset;
    let users = TestUsers::create()?;
    let record = users.data_dir().join("recordings");
    let record_arg = record.to_string_lossy().into_owned();
    // 1 MB data files: the two episodes end up in more than one.
    let flags = ["--record-dir", record_arg.as_str(), "--record-file-mb", "1"];
    let server = SurgmoeServer::start_sim(&users, &flags).await?;
    let mut watch = Watcher::open(&server, &users.viewer).await?;
    let mut operator = Operator::open(&server, &users.operator).await?;

    // A roll-out that ends normally: recorded, labelled and committed.
    let first = create(&server, &users.operator).await?;
    record_frames(&mut watch, &mut operator, &first.id, 90).await?;
    // While it records, the episodes list says so (the review page shows "recording…").
    let open = get_json(&server, &users.viewer, "api/episodes").await?;
    assert_eq!(open["records_rollouts"], true, "{open}");
    assert_eq!(open["recording"]["rollout_id"], first.id.as_str(), "{open}");
    assert_eq!(open["recording"]["dataset"], "recordings", "{open}");
    assert!(open["recording"]["frames"].as_u64() >= Some(90), "{open}");
    assert_eq!(open["episodes"].as_array().map(Vec::len), Some(0), "{open}");
    operator.set(Some(false));
    let stop = reqwest::Client::new()
        .post(server.at(&format!("api/rollouts/{}/stop", first.id)))
        .bearer_auth(&users.operator)
        .json(&json!({"reason":"enough for the test"}))
        .send()
        .await?;
    ensure!(stop.status() == 200, "stop: {}", stop.status());
    watch
        .telemetry_until("the episode committed", |t| {
            t["recording"]["episodes"] == 1 && t["recording"]["active"] == false
        })
        .await?;
    let list = get_json(&server, &users.viewer, "api/episodes").await?;
    let episode = &list["episodes"][0];
    assert_eq!(episode["id"], "recordings/0", "{list}");
    assert_eq!(episode["rollout_id"], first.id.as_str());
    assert_eq!(episode["outcome"], "completed", "{episode}");
    let status = get_json(
        &server,
        &users.viewer,
        &format!("api/rollouts/{}", first.id),
    )
    .await?;
    assert_eq!(status["episode_index"], 0, "{status}");

    // The episode's routes. The viewer watched the phantom's display view (256×192 per eye in
    // the tests' servers) while the recording kept what the policy saw (its 128×96 input).
    assert_eq!(watch.next_frame_size().await?, (256, 192));
    let detail = get_json(&server, &users.viewer, "api/episodes/recordings/0").await?;
    assert_eq!(detail["image_format"], "jpeg", "{detail}");
    assert_eq!(
        (detail["width"].as_u64(), detail["height"].as_u64()),
        (Some(128), Some(96))
    );
    assert!(
        detail["events"].as_array().is_some_and(|e| !e.is_empty()),
        "the supervisor's events are kept: {detail}"
    );
    let series = get_json(&server, &users.viewer, "api/episodes/recordings/0/series").await?;
    let frames = series["phase"].as_array().map_or(0, Vec::len);
    assert!(frames >= 90, "{frames} frames");
    assert_eq!(
        series["predicted_phase_probs"].as_array().map(Vec::len),
        Some(frames)
    );
    assert_eq!(series["tip_m"].as_array().map(Vec::len), Some(frames));
    let client = reqwest::Client::new();
    // Patient video: a viewer may review the series, not have the images.
    for path in [
        "api/episodes/recordings/0/frames/3",
        "api/episodes/recordings/0/download",
        "api/episodes/recordings/0/saliency/3",
    ] {
        let refused = client
            .get(server.at(path))
            .bearer_auth(&users.viewer)
            .send()
            .await?;
        assert_eq!(refused.status(), 403, "{path}");
    }
    let png = client
        .get(server.at("api/episodes/recordings/0/frames/3?eye=right&format=png"))
        .bearer_auth(&users.supervisor)
        .send()
        .await?;
    assert_eq!(png.headers()["content-type"], "image/png");
    let image = image::load_from_memory(&png.bytes().await?)?;
    assert_eq!((image.width(), image.height()), (128, 96));
    for (path, status) in [
        ("api/episodes/recordings/0/frames/100000", 404),
        ("api/episodes/recordings/9", 404),
        ("api/episodes/nothing/0", 404),
        ("api/episodes/recordings/x", 400),
        ("api/episodes/recordings/0/frames/0?eye=middle", 400),
    ] {
        let response = client
            .get(server.at(path))
            .bearer_auth(&users.supervisor)
            .send()
            .await?;
        assert_eq!(response.status(), status, "{path}");
        let body: Value = response.json().await?;
        assert!(body["message"].is_string(), "{path}: {body}");
    }
    let download = client
        .get(server.at("api/episodes/recordings/0/download"))
        .bearer_auth(&users.operator)
        .send()
        .await?;
    assert_eq!(download.status(), 200);
    let bytes = download.bytes().await?;
    assert!(
        bytes.starts_with(b"PAR1") && bytes.len() > 10_000,
        "a parquet file"
    );

    // Saliency overlays of the recording, made offline, served to the review page.
    let saliency = |path: &str| {
        client
            .get(server.at(path))
            .bearer_auth(&users.supervisor)
            .send()
    };
    let none: Value = saliency("api/episodes/recordings/0/saliency")
        .await?
        .json()
        .await?;
    assert_eq!(none["frames"], json!([]), "{none}");
    let mut saliency_command = std::process::Command::new(surgmoe_e2e::surgmoe_binary()?);
    saliency_command
        .arg("saliency")
        .arg("--checkpoint")
        .arg(surgmoe_e2e::repo_root().join("models/pretrained/moe-act-small"))
        .arg("--dataset")
        .arg(&record)
        .args(["--episode", "0", "--frames", "0,3"]);
    // Off the test's runtime: the operator's heartbeats must keep going while it runs (a lease
    // holder silent for a second loses the lease).
    let output = tokio::task::spawn_blocking(move || saliency_command.output()).await??;
    ensure!(
        output.status.success(),
        "saliency: {}",
        String::from_utf8_lossy(&output.stderr)
    );
    let listed: Value = saliency("api/episodes/recordings/0/saliency")
        .await?
        .json()
        .await?;
    let frames_listed: Vec<u64> = listed["frames"]
        .as_array()
        .map(|f| f.iter().filter_map(|f| f["frame"].as_u64()).collect())
        .unwrap_or_default();
    assert_eq!(frames_listed, vec![0, 3], "{listed}");
    assert!(listed["frames"][1]["gate_phase"].is_string(), "{listed}");
    let overlay = saliency("api/episodes/recordings/0/saliency/3").await?;
    assert_eq!(overlay.headers()["content-type"], "image/png");
    let overlay = image::load_from_memory(&overlay.bytes().await?)?;
    assert!(overlay.width() > 2 * 128, "both eyes, upscaled");
    let missing = saliency("api/episodes/recordings/0/saliency/2").await?;
    assert_eq!(missing.status(), 404);
    // A corrupt index is a clear server error, not a panic or an empty list.
    let index = record.join("meta/surgmoe/saliency/episode-000000/saliency.json");
    std::fs::write(&index, b"{not json")?;
    let corrupt = saliency("api/episodes/recordings/0/saliency").await?;
    assert_eq!(corrupt.status(), 500);
    let body: Value = corrupt.json().await?;
    assert!(
        body["message"]
            .as_str()
            .is_some_and(|m| m.contains("not a saliency index")),
        "{body}"
    );
    std::fs::remove_dir_all(index.parent().unwrap_or(&index))?;

    // A second roll-out, killed with SIGKILL mid-way after two batches were staged.
    let second = create(&server, &users.operator).await?;
    let recording = record_frames(&mut watch, &mut operator, &second.id, 75).await?;
    // Measured against what the server handed the recorder, not the writer's own count: a
    // recorder that dropped or sat on frames would look whole by its own count.
    let handed = recording["recording"]["frames_handed"]
        .as_u64()
        .unwrap_or(0);
    let written = recording["recording"]["frames"].as_u64().unwrap_or(0);
    assert_eq!(
        recording["recording"]["frames_dropped"], 0,
        "{}",
        recording["recording"]
    );
    let queued = handed.saturating_sub(written);
    assert!(
        handed >= 75 && queued <= 3,
        "the writer keeps up: {}",
        recording["recording"]
    );
    server.kill().await?;
    drop(operator);
    let before = Dataset::open(&record)?;
    assert_eq!(
        before.episodes.len(),
        1,
        "the committed dataset reads after kill -9"
    );
    lerobot_loads(&record)?;

    // The next start commits what was staged.
    let server = SurgmoeServer::start_sim(&users, &flags).await?;
    let after = Dataset::open(&record)?;
    assert_eq!(after.episodes.len(), 2);
    let (from, to) = after.episodes[1];
    let kept = (to - from) as u64;
    // Lost at most: the unstaged part of the last batch (29), the frame held back for its
    // action (1), and what was still queued when telemetry was read.
    assert!(
        kept >= 60 && kept + 30 + queued >= handed,
        "kept {kept} of the {handed} frames handed to the recorder ({queued} queued): at most the last batch may be lost"
    );
    assert!(
        after.meta.iter().any(|m| m.file > 0),
        "more than one data file: {:?}",
        after.meta
    );
    let list = get_json(&server, &users.viewer, "api/episodes").await?;
    assert_eq!(list["episodes"][1]["outcome"], "interrupted", "{list}");
    assert_eq!(
        list["episodes"][1]["rollout_id"],
        second.id.as_str(),
        "{list}"
    );
    if let Some(report) = lerobot_loads(&record)? {
        assert!(report.contains("2 episodes"), "{report}");
    }
    let codes = audit_codes(&users)?;
    assert!(
        codes.iter().any(|(_, code)| code == "episode_recovered"),
        "{codes:?}"
    );

    // A recording is training data as it is.
    let trained = users.data_dir().join("trained");
    let output = std::process::Command::new(surgmoe_e2e::surgmoe_binary()?)
        .args(["train", "--preset", "tiny", "--steps", "2", "--batch", "2"])
        .args([
            "--validate-every",
            "2",
            "--checkpoint-every",
            "2",
            "--dataset",
        ])
        .arg(&record)
        .arg("--out")
        .arg(&trained)
        .output()?;
    ensure!(
        output.status.success(),
        "train on the recording: {}",
        String::from_utf8_lossy(&output.stderr)
    );
    Ok(())
}

#[tokio::test]
async fn a_stalled_viewer_drops_frames_and_slows_neither_the_loop_nor_other_viewers()
-> anyhow::Result<()> {
    let users = TestUsers::create()?;
    let server = SurgmoeServer::start_sim(&users, &[]).await?;
    // A viewer that never reads, behind a 4 KiB receive window: its socket stalls at once.
    let addr: std::net::SocketAddr = server
        .url
        .trim_start_matches("http://")
        .trim_end_matches('/')
        .parse()?;
    let socket = tokio::net::TcpSocket::new_v4()?;
    socket.set_recv_buffer_size(4096)?;
    let stream = socket.connect(addr).await?;
    let mut request = server.ws_url("ws/stream").into_client_request()?;
    request.headers_mut().insert(
        "authorization",
        HeaderValue::from_str(&format!("Bearer {}", users.viewer))?,
    );
    let (stalled, _) = tokio_tungstenite::client_async(request, stream).await?;

    let mut healthy = Watcher::open(&server, &users.viewer).await?;
    let first = healthy.telemetry_until("telemetry", |_| true).await?;
    let (frames_before, started) = (healthy.frames, Instant::now());
    let span = Duration::from_secs(8);
    let seen = healthy.telemetry_for(span).await?;
    let elapsed = started.elapsed().as_secs_f64();
    let received = healthy.frames - frames_before;
    let cycles = |t: &Value| t["timing"]["cycles"].as_u64().unwrap_or(0);
    let last = seen.last().context("telemetry during the stall")?;
    let produced = cycles(last) - cycles(&first);
    // Rates are figures (a busy machine lowers them); the checks compare counts with each
    // other: the phantom renders one frame per servo cycle, and the healthy viewer gets most of
    // them while the stalled one is stuck, and the loop keeps cycling.
    eprintln!(
        "during the stall: healthy viewer {:.1} frames/s, servo loop {:.1} cycles/s (30 nominal)",
        received as f64 / elapsed,
        produced as f64 / elapsed
    );
    assert!(
        produced as f64 > 5.0 * elapsed,
        "the servo loop ran {produced} cycles in {elapsed:.1} s"
    );
    assert!(
        received as f64 >= 0.5 * produced as f64,
        "the healthy viewer got {received} of {produced} frames"
    );

    let metrics = reqwest::Client::new()
        .get(server.at("metrics"))
        .bearer_auth(&users.viewer)
        .send()
        .await?
        .text()
        .await?;
    let per_client = |name: &str| -> Vec<u64> {
        metrics
            .lines()
            .filter(|l| l.starts_with(name) && l.contains("role=\"viewer\""))
            .filter_map(|l| l.rsplit(' ').next()?.parse().ok())
            .collect()
    };
    let behind = per_client("surgmoe_stream_client_frames_behind");
    let sent = per_client("surgmoe_stream_client_frames_sent_total");
    assert_eq!(behind.len(), 2, "{metrics}");
    assert!(
        behind.iter().any(|b| *b > 100) && sent.iter().any(|s| *s > 100),
        "one viewer stalled far behind while the other kept up: behind {behind:?}, sent {sent:?}"
    );
    drop(stalled);
    Ok(())
}

/// Whether this machine's server can encode H.264; where `scripts/test` installed the encoder
/// (`SURGMOE_REQUIRE_H264`), a missing one fails instead of skipping.
async fn server_encodes_h264(server: &SurgmoeServer) -> anyhow::Result<bool> {
    let health: Value = reqwest::get(server.at("api/health")).await?.json().await?;
    let h264 = health["video_codecs"]
        .as_array()
        .is_some_and(|codecs| codecs.iter().any(|c| c == "h264"));
    ensure!(
        h264 || std::env::var_os("SURGMOE_REQUIRE_H264").is_none(),
        "SURGMOE_REQUIRE_H264 is set but the server offers {health}"
    );
    if !h264 {
        eprintln!("skipped: the server has no H.264 encoder here (gstreamer1.0-plugins-ugly)");
    }
    Ok(h264)
}

#[tokio::test]
async fn a_viewer_may_ask_for_h264_under_a_cap_and_starts_on_a_key_frame_beside_jpeg_viewers()
-> anyhow::Result<()> {
    use surgmoe_shared::video::StereoVideoFrame;
    let users = TestUsers::create()?;
    let server = SurgmoeServer::start_sim(&users, &[]).await?;
    if !server_encodes_h264(&server).await? {
        return Ok(());
    }
    // Queries the server cannot serve are refused before the upgrade, with the reason.
    for (query, says) in [
        ("video=h265", "video"),
        ("video=jpeg&max_kbps=500", "max_kbps"),
        ("video=h264&max_kbps=100", "lowest"),
        ("video=h264&colour=blue", "colour"),
    ] {
        match connect(
            &server,
            &format!("ws/stream?{query}"),
            Auth::Header(&users.viewer),
        )
        .await
        {
            Err(tungstenite::Error::Http(response)) => {
                assert_eq!(response.status(), 400, "{query}");
                let body = String::from_utf8_lossy(response.body().as_deref().unwrap_or_default())
                    .into_owned();
                assert!(body.contains(says), "{query}: {body}");
            }
            other => bail!("{query}: {:?}", other.map(|_| "accepted")),
        }
    }

    let mut jpeg = Watcher::open(&server, &users.viewer).await?;
    // 999 kbit/s asked: the largest rung under it is 500.
    let mut h264 = connect(
        &server,
        "ws/stream?video=h264&max_kbps=999",
        Auth::Subprotocol(&users.supervisor),
    )
    .await?;
    let mut ignored = 0;
    let hello = next_json(&mut h264, &mut ignored).await?;
    assert_eq!(hello["type"], "hello", "{hello}");
    assert_eq!(
        hello["video"],
        json!({"video": "h264", "kbps": 500}),
        "{hello}"
    );

    let started = Instant::now();
    let (mut units, mut keys, mut bytes) = (Vec::new(), 0usize, 0usize);
    let mut sizes = Vec::new();
    while started.elapsed() < Duration::from_secs(5) {
        let message = tokio::time::timeout(WAIT, h264.next())
            .await
            .context("no message in time")?
            .context("the socket closed")??;
        let Message::Binary(payload) = message else {
            continue;
        };
        let frame = StereoVideoFrame::decode(&payload)
            .map_err(|e| anyhow::anyhow!("not a video frame: {e}"))?;
        if sizes.is_empty() {
            assert!(frame.key, "the first access unit starts a decoder");
        }
        // The display view starts a moment after its first viewer (until then the stream shows
        // the policy's input): a new size is a new stream, so it starts on a key frame.
        let size = (frame.width, frame.height);
        if sizes.last() != Some(&size) {
            assert!(frame.key, "a change of size to {size:?} on a delta frame");
            sizes.push(size);
            // The display view counts its own frames.
            units.clear();
        }
        assert_eq!(frame.max_kbps, 500);
        keys += usize::from(frame.key);
        bytes += frame.access_unit.len();
        units.push(frame.frame_index);
    }
    assert_eq!(
        sizes.last(),
        Some(&(256, 192)),
        "the display view: {sizes:?}"
    );
    // 15 display frames a second; a key frame every two seconds.
    assert!(
        units.len() >= 30,
        "{} display access units in 5 s",
        units.len()
    );
    assert!(units.windows(2).all(|w| w[0] < w[1]), "{units:?}");
    assert!(keys >= 2, "{keys} key frames in 5 s");
    let kbps = bytes as f64 * 8.0 / started.elapsed().as_secs_f64() / 1000.0;
    assert!(
        kbps < 500.0 * 1.5,
        "{kbps:.0} kbit/s on a 500 kbit/s stream"
    );
    // The JPEG viewer beside it gets JPEG frames of the same view (past what its socket
    // buffered while this test read the other).
    let mut jpeg_sizes = Vec::new();
    while jpeg_sizes.last() != Some(&(256, 192)) {
        ensure!(jpeg_sizes.len() < 200, "JPEG frames {jpeg_sizes:?}");
        jpeg_sizes.push(jpeg.next_frame_size().await?);
    }
    // The audit log says who watches what.
    surgmoe_e2e::wait_for_audit(&users, "the H.264 viewer's connection", |row| {
        row["code"] == "stream_connect"
            && row["detail"]
                .as_str()
                .is_some_and(|d| d.contains("H.264 at 500 kbit/s"))
    })
    .await?;
    Ok(())
}

/// (frame index, key frame, size per eye) of every H.264 access unit `ws` brings within `span`,
/// each checked by the shared decoder; stops early once `enough` of them came.
async fn read_units<S>(
    ws: &mut WebSocketStream<S>,
    span: Duration,
    enough: usize,
) -> anyhow::Result<Vec<(u64, bool, (u16, u16))>>
where
    S: tokio::io::AsyncRead + tokio::io::AsyncWrite + Unpin,
{
    use surgmoe_shared::video::StereoVideoFrame;
    let started = Instant::now();
    let mut units = Vec::new();
    while started.elapsed() < span && units.len() < enough {
        let Ok(message) = tokio::time::timeout(Duration::from_millis(200), ws.next()).await else {
            continue;
        };
        if let Message::Binary(payload) = message.context("the socket closed")?? {
            let frame = StereoVideoFrame::decode(&payload)
                .map_err(|e| anyhow::anyhow!("not a video frame: {e}"))?;
            units.push((frame.frame_index, frame.key, (frame.width, frame.height)));
        }
    }
    Ok(units)
}

#[tokio::test]
async fn a_viewer_joining_an_h264_stream_gets_a_key_frame_at_once_not_at_the_next_periodic_one()
-> anyhow::Result<()> {
    let users = TestUsers::create()?;
    let server = SurgmoeServer::start_sim(&users, &[]).await?;
    if !server_encodes_h264(&server).await? {
        return Ok(());
    }
    let path = "ws/stream?video=h264&max_kbps=500";
    let mut first = connect(&server, path, Auth::Header(&users.viewer)).await?;
    // Into the display view's stream (it starts a moment after the first viewer).
    let mut seen = Vec::new();
    while seen
        .iter()
        .filter(|(_, _, size)| *size == (256, 192))
        .count()
        < 5
    {
        ensure!(seen.len() < 200, "no display view in {seen:?}");
        seen.extend(read_units(&mut first, WAIT, 1).await?);
    }
    let mut second = connect(&server, path, Auth::Header(&users.supervisor)).await?;
    let joined = read_units(&mut second, WAIT, 1).await?;
    let &[(joined_at, key, _)] = &joined[..] else {
        bail!("the second viewer got {joined:?}");
    };
    assert!(key, "the second viewer starts on a key frame");
    seen.extend(read_units(&mut first, Duration::from_secs(3), usize::MAX).await?);
    // In the first viewer's stream (the same encoder), that key frame comes after fewer
    // pictures since the one before than the stream's own key interval (30 pictures): it was
    // made for the joiner.
    let at = seen
        .iter()
        .position(|(index, _, _)| *index == joined_at)
        .with_context(|| format!("the joiner's first picture {joined_at} is not in {seen:?}"))?;
    assert!(seen[at].1, "the first viewer got it as a key frame too");
    let previous_key = seen[..at]
        .iter()
        .rposition(|(_, key, _)| *key)
        .context("no key frame before")?;
    let since = at - previous_key;
    assert!(
        since < 28,
        "the joiner's key frame came {since} pictures after the previous one: {seen:?}"
    );
    Ok(())
}

#[tokio::test]
async fn a_lagging_h264_viewer_skips_to_a_key_frame_and_never_gets_a_broken_stream()
-> anyhow::Result<()> {
    let users = TestUsers::create()?;
    let server = SurgmoeServer::start_sim(&users, &[]).await?;
    if !server_encodes_h264(&server).await? {
        return Ok(());
    }
    // The largest pictures, behind a 4 KiB receive window, not read for 4 s: the server's queue
    // for it overflows and frames are lost.
    let addr: std::net::SocketAddr = server
        .url
        .trim_start_matches("http://")
        .trim_end_matches('/')
        .parse()?;
    let socket = tokio::net::TcpSocket::new_v4()?;
    socket.set_recv_buffer_size(4096)?;
    let stream = socket.connect(addr).await?;
    let mut request = server
        .ws_url("ws/stream?video=h264&max_kbps=8000")
        .into_client_request()?;
    request.headers_mut().insert(
        "authorization",
        HeaderValue::from_str(&format!("Bearer {}", users.viewer))?,
    );
    let (mut slow, _) = tokio_tungstenite::client_async(request, stream).await?;
    tokio::time::sleep(Duration::from_secs(4)).await;
    let units = read_units(&mut slow, Duration::from_secs(4), usize::MAX).await?;
    ensure!(units.len() > 10, "{units:?}");
    assert!(units[0].1, "the stream starts on a key frame");
    // Consecutive pictures of one stream are a step apart; the lost ones leave a gap, and the
    // picture after a gap must be a key frame (a delta frame after a lost one cannot decode).
    let steps: Vec<u64> = units
        .windows(2)
        .map(|w| w[1].0.saturating_sub(w[0].0))
        .collect();
    let step = steps.iter().copied().filter(|s| *s > 0).min().unwrap_or(1);
    let gaps: Vec<usize> = (1..units.len())
        .filter(|&i| units[i].0 > units[i - 1].0 + 2 * step && units[i].2 == units[i - 1].2)
        .collect();
    ensure!(
        !gaps.is_empty(),
        "no frames were lost, nothing to check: {units:?}"
    );
    for i in gaps {
        assert!(
            units[i].1,
            "picture {} after a gap is a delta frame: {units:?}",
            units[i].0
        );
    }
    let metrics = reqwest::Client::new()
        .get(server.at("metrics"))
        .bearer_auth(&users.viewer)
        .send()
        .await?
        .text()
        .await?;
    let dropped: u64 = metrics
        .lines()
        .filter(|l| l.starts_with("surgmoe_stream_client_frames_dropped_total"))
        .filter_map(|l| l.rsplit(' ').next()?.parse::<u64>().ok())
        .sum();
    assert!(dropped > 0, "{metrics}");
    Ok(())
}

#[tokio::test]
async fn a_recording_keeps_the_display_view_beside_the_policys_input_when_asked()
-> anyhow::Result<()> {
    use surgmoe_models::dataset::Dataset;
    // No viewer: the display view a recording keeps is rendered for the roll-out all the same.
    let users = TestUsers::create()?;
    let record = users.data_dir().join("recordings");
    let record_arg = record.to_string_lossy().into_owned();
    let server =
        SurgmoeServer::start_sim(&users, &recording_flags(&record_arg, &["--record-display"]))
            .await?;
    let (_, list) = record_unwatched(&server, &users, 45).await?;
    // Every frame kept (none dropped for want of a display view).
    ensure!(list["episodes"][0]["frames"].as_u64() >= Some(45), "{list}");
    let dataset = Dataset::open(&record)?;
    let info = &dataset.info.features;
    // The policy's input as always, and the display view at its own size.
    assert_eq!(
        info["observation.images.left"]["shape"],
        json!([96, 128, 3])
    );
    for eye in ["display_left", "display_right"] {
        let name = format!("observation.images.{eye}");
        assert_eq!(info[&name]["dtype"], "image", "{info:?}");
        assert_eq!(info[&name]["shape"], json!([192, 256, 3]), "{name}");
        assert_eq!(dataset.stats[&name].mean.len(), 3, "{name}'s statistics");
        for frame in [0, dataset.len() - 1] {
            let bytes = dataset
                .extra_image_bytes(frame, &name)?
                .with_context(|| format!("no {name}"))?;
            let image = image::load_from_memory(&bytes)?;
            assert_eq!(
                (image.width(), image.height()),
                (256, 192),
                "{name} {frame}"
            );
        }
    }
    let (left, _) = dataset.images(0)?;
    assert_eq!(
        left.dimensions(),
        (128, 96),
        "the policy's input is what it saw"
    );
    if let Some(text) = lerobot_loads(&record)? {
        eprintln!("LeRobot: {text}");
    }
    Ok(())
}

#[tokio::test]
async fn serve_drives_the_emulated_ur5e_with_the_phantom_as_its_camera_and_a_release_holds()
-> anyhow::Result<()> {
    // `serve --sim --sim-rig ur5e`: the console's roll-out goes the UR5e way (an emulated
    // controller in the server's process, our servo program over RTDE at 500 Hz), filmed by the
    // phantom that follows the emulator's joints.
    let users = TestUsers::create()?;
    // The expert sees 256x192 (its default view); people get a larger display view.
    let server =
        SurgmoeServer::start_sim(&users, &["--sim-rig", "ur5e", "--display-size", "320x240"])
            .await?;
    let mut watch = Watcher::open(&server, &users.viewer).await?;
    let idle = watch
        .telemetry_until("the first telemetry", |_| true)
        .await?;
    assert_eq!(idle["safety"]["motion_permitted"], false);
    let rollout = create(&server, &users.operator).await?;
    let mut operator = Operator::open(&server, &users.operator).await?;
    let ack = operator
        .request(json!({"v":1,"type":"approve","rollout_id":rollout.id,"approval_id":1}))
        .await?;
    assert_eq!(ack["type"], "ack", "{ack}");
    let approved = watch
        .telemetry_until("the approved roll-out holding", |t| state(t) == "held")
        .await?;
    let start = tip(&approved);
    operator.set(Some(true));
    let moving = watch
        .telemetry_until("the tip moving", |t| distance(tip(t), start) > 0.002)
        .await?;
    assert_eq!(state(&moving), "running");
    // The loop runs at the controller's 500 Hz, not the phantom's 30.
    let before = moving["timing"]["cycles"].as_u64().unwrap_or(0);
    let later = watch.telemetry_for(Duration::from_secs(1)).await?;
    let cycles = later.last().context("telemetry")?["timing"]["cycles"]
        .as_u64()
        .unwrap_or(0)
        - before;
    assert!(cycles > 200, "{cycles} servo cycles in a second");
    assert!(watch.frames > 0, "the phantom's pictures on the stream");
    // The stream shows the display view, rendered on the camera thread while someone watches;
    // the policy keeps its own input.
    let mut sizes = Vec::new();
    while sizes.last() != Some(&(320, 240)) {
        ensure!(sizes.len() < 200, "stream frames {sizes:?}");
        sizes.push(watch.next_frame_size().await?);
    }
    // A release holds the emulated arm where it is.
    operator.set(Some(false));
    watch
        .telemetry_until("the hold", |t| state(t) == "held")
        .await?;
    let settled = watch.telemetry_for(Duration::from_millis(300)).await?;
    let at_rest = tip(settled.last().context("telemetry stopped")?);
    for t in watch.telemetry_for(Duration::from_millis(500)).await? {
        assert!(distance(tip(&t), at_rest) < 2e-4, "moved while held: {t}");
    }
    Ok(())
}
