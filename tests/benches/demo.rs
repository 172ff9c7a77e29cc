//! `cargo build --locked --workspace --bins && cargo bench -p surgmoe-e2e --bench demo --profile
//! dev` (after `scripts/build-frontend`): the demo as `scripts/demo` runs it — the debug build of
//! `surgmoe serve --sim` with the shipped MoE-ACT, recording — driven by an operator in headless
//! Chromium on the same machine for `SURGMOE_BENCH_SECONDS` (default 300): the page creates a
//! roll-out, holds Approve, holds the deadman with the mouse and starts the next roll-out when one
//! ends, as a person at the console would. From one `/ws/stream` socket it reads the loop's own
//! counters (servo cycles, missed deadlines, lateness) and the policy's rate and latency, and from
//! `/proc` the server's CPU time, and it keeps a screenshot of the page at 1920x1080 in
//! `target/e2e-screenshots/`. `SURGMOE_BENCH_DISPLAY` (default `320x240`, serve's) and
//! `SURGMOE_BENCH_REALTIME` (default `off`, serve's with `--sim`) vary the server;
//! `SURGMOE_BENCH_VIDEO` (`jpeg`, the default, or `h264-4000`, `h264-1000`, `h264-250`) is the
//! picture the page picks from its menu; `SURGMOE_BENCH_RIG=ur5e` films the phantom through the
//! UR5e path (`serve --sim-rig ur5e`: the emulated controller, RTDE at 500 Hz). Prints one JSON object; asserts nothing.

use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::Context as _;
use fantoccini::{Client, Locator};
use futures_util::StreamExt as _;
use serde_json::Value;
use surgmoe_e2e::operator::{hold_approve, press, release, shown_state, sign_in};
use surgmoe_e2e::{ChromeDriver, SurgmoeServer, TestUsers};
use tokio_tungstenite::tungstenite::Message;
use tokio_tungstenite::tungstenite::client::IntoClientRequest as _;
use tokio_tungstenite::tungstenite::http::HeaderValue;

/// What the stream said, sampled from every telemetry message.
#[derive(Debug, Default)]
struct Seen {
    /// (cycles, missed deadlines, late p99 µs, late max µs), first and latest.
    first_timing: Option<[u64; 4]>,
    timing: Option<[u64; 4]>,
    /// Policy rate and latency while a roll-out was running (one sample per telemetry message).
    running_rate_hz: Vec<f64>,
    running_latency_ms: Vec<f64>,
    /// Telemetry messages, and those while running.
    messages: u64,
    running: u64,
    /// Transitions running → held: the bench never releases a running roll-out, so each is a
    /// hold it did not ask for (a late heartbeat, a supervisor's hold).
    held_while_pressed: u64,
    last_state: Option<String>,
    frames_dropped_by_recorder: u64,
}

fn timing(telemetry: &Value) -> Option<[u64; 4]> {
    let t = telemetry.get("timing")?;
    Some([
        t["cycles"].as_u64()?,
        t["missed_deadlines"].as_u64()?,
        t["late_p99_us"].as_u64()?,
        t["late_max_us"].as_u64()?,
    ])
}

async fn watch(server_ws: String, token: String, seen: Arc<Mutex<Seen>>) -> anyhow::Result<()> {
    let mut request = server_ws.into_client_request()?;
    request.headers_mut().insert(
        "authorization",
        HeaderValue::from_str(&format!("Bearer {token}"))?,
    );
    let (mut ws, _) = tokio_tungstenite::connect_async(request).await?;
    while let Some(message) = ws.next().await {
        let Message::Text(text) = message? else {
            continue;
        };
        let value: Value = serde_json::from_str(text.as_str())?;
        if value["type"] != "telemetry" {
            continue;
        }
        let mut s = seen
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        s.messages += 1;
        if let Some(t) = timing(&value) {
            s.first_timing.get_or_insert(t);
            s.timing = Some(t);
        }
        let state = value["rollout"]["state"].as_str().map(str::to_owned);
        if state.as_deref() == Some("running") {
            s.running += 1;
            if let Some(policy) = value.get("policy").filter(|p| !p.is_null()) {
                s.running_rate_hz
                    .push(policy["rate_hz"].as_f64().unwrap_or(0.0));
                s.running_latency_ms
                    .push(policy["latency_ms"].as_f64().unwrap_or(0.0));
            }
        }
        if s.last_state.as_deref() == Some("running") && state.as_deref() == Some("held") {
            s.held_while_pressed += 1;
        }
        if let Some(dropped) = value["recording"]["frames_dropped"].as_u64() {
            s.frames_dropped_by_recorder = dropped;
        }
        s.last_state = state;
    }
    Ok(())
}

/// The server's CPU time so far, seconds (user + system, from `/proc/PID/stat`).
fn cpu_s(pid: u32) -> anyhow::Result<f64> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat"))?;
    // The fields after the command name, which is in parentheses and may hold spaces.
    let fields: Vec<&str> = stat
        .rsplit_once(')')
        .context("no command name in /proc/PID/stat")?
        .1
        .split_whitespace()
        .collect();
    let ticks = |i: usize| -> anyhow::Result<f64> { Ok(fields[i].parse::<f64>()?) };
    // utime and stime are fields 14 and 15 of the whole line: 11 and 12 after the name.
    Ok((ticks(11)? + ticks(12)?) / 100.0)
}

fn quantile(values: &[f64], q: f64) -> f64 {
    if values.is_empty() {
        return 0.0;
    }
    let mut sorted = values.to_vec();
    sorted.sort_by(f64::total_cmp);
    sorted[((sorted.len() - 1) as f64 * q).round() as usize]
}

/// One step of the operator: whatever the page shows, do what a person would to keep the arm
/// working. Returns what it did, for the count.
async fn operate(browser: &Client, pressed: &mut bool) -> anyhow::Result<&'static str> {
    let shown = shown_state(browser).await?.to_lowercase();
    Ok(match shown.as_str() {
        "running" => "watched",
        "awaiting approval" => {
            // The start, or a gated phase (Retract) mid-roll-out: the mouse leaves the deadman
            // for Approve, as a hand would.
            if *pressed {
                release(browser).await?;
                *pressed = false;
            }
            hold_approve(browser, Duration::from_millis(1300)).await?;
            "approved"
        }
        "held" => {
            // Held: just approved, or held by the supervisor (a late heartbeat); press afresh.
            if *pressed {
                release(browser).await?;
                tokio::time::sleep(Duration::from_millis(300)).await;
            }
            press(browser).await?;
            *pressed = true;
            "pressed"
        }
        "faulted" => {
            if *pressed {
                release(browser).await?;
                *pressed = false;
            }
            browser
                .find(Locator::Css("#acknowledge-reason"))
                .await?
                .send_keys("demo bench")
                .await?;
            browser
                .find(Locator::Css("#acknowledge-fault"))
                .await?
                .click()
                .await?;
            "acknowledged a fault"
        }
        _ => {
            if *pressed {
                release(browser).await?;
                *pressed = false;
            }
            match browser
                .find(Locator::Css("#create-rollout:not([disabled])"))
                .await
            {
                Ok(create) => {
                    create.click().await?;
                    "created"
                }
                Err(_) => "waited",
            }
        }
    })
}

async fn run() -> anyhow::Result<Value> {
    let seconds: u64 = std::env::var("SURGMOE_BENCH_SECONDS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(300);
    let policy = std::env::var("SURGMOE_BENCH_POLICY").unwrap_or_else(|_| {
        surgmoe_e2e::repo_root()
            .join("models/pretrained/moe-act-small")
            .to_string_lossy()
            .into_owned()
    });
    let users = TestUsers::create()?;
    // The demo's display view (serve's default) unless said otherwise.
    let display = std::env::var("SURGMOE_BENCH_DISPLAY").unwrap_or_else(|_| "320x240".to_owned());
    let display_fps =
        std::env::var("SURGMOE_BENCH_DISPLAY_FPS").unwrap_or_else(|_| "15".to_owned());
    // `serve --sim`'s default unless said otherwise (`SURGMOE_BENCH_REALTIME=on`).
    let realtime = std::env::var("SURGMOE_BENCH_REALTIME").unwrap_or_else(|_| "off".to_owned());
    let recordings = users.data_dir().join("recordings");
    let rig = std::env::var("SURGMOE_BENCH_RIG").unwrap_or_else(|_| "phantom".to_owned());
    let server = SurgmoeServer::start_sim(
        &users,
        &[
            "--sim-rig",
            &rig,
            "--policy",
            &policy,
            "--record-dir",
            &recordings.to_string_lossy(),
            "--display-size",
            &display,
            "--display-fps",
            &display_fps,
            "--realtime",
            &realtime,
        ],
    )
    .await?;
    let pid = server.pid().context("the server has no pid")?;
    let driver = ChromeDriver::start().await?;
    let profile = tempfile::tempdir()?;
    let browser = driver.browser(profile.path()).await?;
    let seen = Arc::new(Mutex::new(Seen::default()));
    let watcher = tokio::spawn(watch(
        server.ws_url("ws/stream"),
        users.viewer.clone(),
        seen.clone(),
    ));
    let video = std::env::var("SURGMOE_BENCH_VIDEO").unwrap_or_else(|_| "jpeg".to_owned());
    let choice = match video.as_str() {
        "jpeg" => 0,
        "h264-4000" => 1,
        "h264-1000" => 2,
        "h264-250" => 3,
        other => {
            anyhow::bail!("SURGMOE_BENCH_VIDEO={other}: jpeg, h264-4000, h264-1000 or h264-250")
        }
    };
    let outcome = async {
        sign_in(&browser, &server.url, &users.operator).await?;
        if choice > 0 {
            browser
                .wait()
                .at_most(surgmoe_e2e::operator::UI_TIMEOUT)
                .for_element(Locator::Css(&format!(
                    "#video-choice option[value='{choice}']:not([disabled])"
                )))
                .await
                .context("the page offers no H.264")?
                .click()
                .await?;
        }
        let (cpu0, t0) = (cpu_s(pid)?, Instant::now());
        let mut pressed = false;
        let mut actions: std::collections::BTreeMap<&str, u64> = Default::default();
        while t0.elapsed() < Duration::from_secs(seconds) {
            *actions.entry(operate(&browser, &mut pressed).await?).or_default() += 1;
            tokio::time::sleep(Duration::from_millis(250)).await;
        }
        let wall = t0.elapsed().as_secs_f64();
        let cpu = cpu_s(pid)? - cpu0;
        // What the operator saw at the end, at 1920x1080 (the picture is the display view).
        let shots = surgmoe_e2e::repo_root().join("target/e2e-screenshots");
        std::fs::create_dir_all(&shots)?;
        browser.set_window_size(1920, 1080).await?;
        tokio::time::sleep(Duration::from_secs(1)).await;
        let shot = shots.join(format!("demo-{rig}-{display}-{video}-1920x1080.png"));
        std::fs::write(&shot, browser.screenshot().await?)?;
        if pressed {
            release(&browser).await?;
        }
        let fps = browser
            .execute(
                "const e = document.getElementById('status-client'); return e ? e.getAttribute('data-fps') : null;",
                vec![],
            )
            .await?;
        let picture = browser
            .execute(
                "const e = document.getElementById('status-picture');
                 return e ? [e.textContent, e.getAttribute('data-kbps'), e.getAttribute('data-decode-ms')] : null;",
                vec![],
            )
            .await?;
        let s = seen.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
        let (first, last) = (
            s.first_timing.context("no loop timing in the telemetry")?,
            s.timing.context("no loop timing")?,
        );
        anyhow::Ok(serde_json::json!({
            "policy": policy,
            "build": "debug (the dev profile scripts/demo builds)",
            "rig": rig,
            "display_per_eye": display,
            "display_fps": display_fps,
            "realtime": realtime,
            "seconds": wall,
            "servo_cycles": last[0] - first[0],
            "servo_cycles_per_s": (last[0] - first[0]) as f64 / wall,
            "missed_deadlines": last[1] - first[1],
            "late_p99_us_since_start": last[2],
            "late_max_us_since_start": last[3],
            "running_share_of_telemetry": s.running as f64 / s.messages.max(1) as f64,
            "policy_rate_hz_while_running": {
                "p10": quantile(&s.running_rate_hz, 0.1),
                "p50": quantile(&s.running_rate_hz, 0.5),
                "min": quantile(&s.running_rate_hz, 0.0),
            },
            "policy_latency_ms_while_running": {
                "p50": quantile(&s.running_latency_ms, 0.5),
                "p99": quantile(&s.running_latency_ms, 0.99),
                "max": quantile(&s.running_latency_ms, 1.0),
            },
            "holds_while_the_deadman_was_pressed": s.held_while_pressed,
            "recorder_frames_dropped": s.frames_dropped_by_recorder,
            "server_cpu_cores": cpu / wall,
            "page_frames_per_s": fps,
            "page_picture_kbit_per_s_decode_ms": picture,
            "operator_actions": actions,
            "screenshot": shot.to_string_lossy(),
        }))
    }
    .await;
    watcher.abort();
    browser.close().await?;
    outcome
}

fn main() -> anyhow::Result<()> {
    let report = tokio::runtime::Runtime::new()?.block_on(run())?;
    println!("{}", serde_json::to_string_pretty(&report)?);
    Ok(())
}
