//! `cargo bench -p surgmoe-e2e --bench console` (after `cargo build --release -p surgmoe-cli
//! --bins` and `scripts/build-frontend`): the console in headless Chromium against a live
//! `surgmoe serve --sim` (2×256×192, `SURGMOE_BENCH_POLICY`, default `expert`) for
//! `SURGMOE_BENCH_SECONDS` (default 60): frames the page received per second and frames it
//! skipped, against the frames the server encoded; how often it redrew the stereo canvas and the
//! timeline; and the share of the wall time the page's main thread was busy (all its tasks, and
//! the script among them, from the Chrome DevTools Protocol's `Performance.getMetrics`); then
//! PhaseNet over a synthetic episode in the review page's worker. Prints one JSON object; asserts
//! nothing.

use std::time::{Duration, Instant};

use anyhow::{Context as _, ensure};
use fantoccini::{Client, Locator};
use surgmoe_e2e::operator::sign_in;
use surgmoe_e2e::{ChromeDriver, SurgmoeServer, TestUsers};

const UI_TIMEOUT: Duration = Duration::from_secs(60);

/// A `data-` attribute of the status bar's screen counter (0 until the page shows it).
async fn attr(browser: &Client, name: &str) -> anyhow::Result<u64> {
    let value = browser
        .execute(
            "const e = document.getElementById('status-client'); return e ? e.getAttribute(arguments[0]) : null;",
            vec![serde_json::json!(name)],
        )
        .await?;
    Ok(value.as_str().and_then(|v| v.parse().ok()).unwrap_or(0))
}

async fn text_of(browser: &Client, id: &str) -> anyhow::Result<String> {
    let value = browser
        .execute(
            "const e = document.getElementById(arguments[0]); return e ? e.textContent : '';",
            vec![serde_json::json!(id)],
        )
        .await?;
    Ok(value.as_str().unwrap_or_default().to_owned())
}

/// A canvas's `data-draws` (how many times the page redrew it).
async fn draws(browser: &Client, id: &str) -> anyhow::Result<u64> {
    let value = browser
        .execute(
            "const e = document.getElementById(arguments[0]); return e ? e.getAttribute('data-draws') : null;",
            vec![serde_json::json!(id)],
        )
        .await?;
    Ok(value.as_str().and_then(|v| v.parse().ok()).unwrap_or(0))
}

/// A Chrome DevTools Protocol command through ChromeDriver (`goog/cdp/execute`).
#[derive(Debug)]
struct Cdp(&'static str);

impl fantoccini::wd::WebDriverCompatibleCommand for Cdp {
    fn endpoint(
        &self,
        base_url: &url::Url,
        session_id: Option<&str>,
    ) -> Result<url::Url, url::ParseError> {
        base_url.join(&format!(
            "session/{}/goog/cdp/execute",
            session_id.unwrap_or_default()
        ))
    }

    fn method_and_body(&self, _: &url::Url) -> (http::Method, Option<String>) {
        (
            http::Method::POST,
            Some(serde_json::json!({ "cmd": self.0, "params": {} }).to_string()),
        )
    }
}

/// The page's main-thread time so far, s: all its tasks and the script among them (CDP
/// `Performance.getMetrics`' `TaskDuration` and `ScriptDuration`).
async fn main_thread_s(browser: &Client) -> anyhow::Result<(f64, f64)> {
    let metrics = browser.issue_cmd(Cdp("Performance.getMetrics")).await?;
    let value = |name: &str| {
        metrics["metrics"]
            .as_array()
            .and_then(|m| m.iter().find(|e| e["name"] == name))
            .and_then(|e| e["value"].as_f64())
            .with_context(|| format!("no {name} in {metrics}"))
    };
    Ok((value("TaskDuration")?, value("ScriptDuration")?))
}

async fn metric(server: &SurgmoeServer, token: &str, name: &str) -> anyhow::Result<f64> {
    let text = reqwest::Client::new()
        .get(server.at("metrics"))
        .bearer_auth(token)
        .send()
        .await?
        .text()
        .await?;
    text.lines()
        .find_map(|l| l.strip_prefix(&format!("{name} "))?.parse().ok())
        .with_context(|| format!("no {name}"))
}

async fn run() -> anyhow::Result<serde_json::Value> {
    let seconds: u64 = std::env::var("SURGMOE_BENCH_SECONDS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(60);
    let policy = std::env::var("SURGMOE_BENCH_POLICY").unwrap_or_else(|_| "expert".to_owned());
    let users = TestUsers::create()?;
    let (dataset, models) = surgmoe_e2e::review_fixtures(&users.data_dir())?;
    let (dataset_arg, models_arg) = (
        dataset.to_string_lossy().into_owned(),
        models.to_string_lossy().into_owned(),
    );
    let server = SurgmoeServer::start_with(&[
        "--static-dir",
        &surgmoe_e2e::repo_root().join("static").to_string_lossy(),
        "--sim",
        "--policy",
        &policy,
        "--view-size",
        "256x192",
        "--config",
        &users.config.to_string_lossy(),
        "--dataset",
        &dataset_arg,
        "--models-dir",
        &models_arg,
    ])
    .await?;
    let driver = ChromeDriver::start().await?;
    let profile = tempfile::tempdir()?;
    let browser = driver.browser(profile.path()).await?;
    let outcome = async {
        sign_in(&browser, &server.at("supervise"), &users.viewer).await?;
        let started = Instant::now();
        while attr(&browser, "data-fps").await? == 0 {
            ensure!(started.elapsed() < UI_TIMEOUT, "the page draws no frames");
            tokio::time::sleep(Duration::from_millis(200)).await;
        }
        tokio::time::sleep(Duration::from_secs(2)).await;
        let (received0, skipped0) = (
            attr(&browser, "data-received").await?,
            attr(&browser, "data-skipped").await?,
        );
        let (stereo0, timeline0) = (
            draws(&browser, "stereo").await?,
            draws(&browser, "timeline").await?,
        );
        browser.issue_cmd(Cdp("Performance.enable")).await?;
        let (task0, script0) = main_thread_s(&browser).await?;
        let encoded0 = metric(
            &server,
            &users.viewer,
            "surgmoe_stream_frames_encoded_total",
        )
        .await?;
        let t0 = Instant::now();
        tokio::time::sleep(Duration::from_secs(seconds)).await;
        let wall = t0.elapsed().as_secs_f64();
        let (task1, script1) = main_thread_s(&browser).await?;
        let (received1, skipped1) = (
            attr(&browser, "data-received").await?,
            attr(&browser, "data-skipped").await?,
        );
        let (stereo1, timeline1) = (
            draws(&browser, "stereo").await?,
            draws(&browser, "timeline").await?,
        );
        let encoded1 = metric(
            &server,
            &users.viewer,
            "surgmoe_stream_frames_encoded_total",
        )
        .await?;
        let received = (received1 - received0) as f64;
        let skipped = skipped1 - skipped0;

        // Signed in already (the token is kept in the browser).
        browser
            .goto(&server.at("review?episode=synth/0&t=0"))
            .await?;
        let run = browser
            .wait()
            .at_most(UI_TIMEOUT)
            .for_element(Locator::Css("#run-phasenet"))
            .await?;
        tokio::time::sleep(Duration::from_millis(500)).await;
        run.click().await?;
        let started = Instant::now();
        let phasenet = loop {
            let text = text_of(&browser, "phasenet-status").await?;
            if text.contains("frames/s in the worker") && !text.contains(" of ") {
                break text;
            }
            ensure!(
                started.elapsed() < UI_TIMEOUT && !text.contains("failed"),
                "{text}"
            );
            tokio::time::sleep(Duration::from_millis(100)).await;
        };
        let phasenet_fps: f64 = phasenet
            .split(", ")
            .nth(1)
            .and_then(|t| t.split_whitespace().next())
            .and_then(|v| v.parse().ok())
            .unwrap_or(0.0);
        anyhow::Ok(serde_json::json!({
            "policy": policy,
            "eyes": "2x256x192",
            "seconds": wall,
            "server_frames_encoded_per_s": (encoded1 - encoded0) / wall,
            "page_frames_received_per_s": received / wall,
            "page_frames_decoded_per_s": (received - skipped as f64) / wall,
            "page_frames_skipped": skipped,
            "stereo_canvas_draws_per_s": (stereo1 - stereo0) as f64 / wall,
            "timeline_draws_per_s": (timeline1 - timeline0) as f64 / wall,
            "main_thread_busy_share": (task1 - task0) / wall,
            "main_thread_script_share": (script1 - script0) / wall,
            "phasenet": phasenet,
            "phasenet_frames_per_s_in_worker": phasenet_fps,
        }))
    }
    .await;
    browser.close().await?;
    outcome
}

fn main() -> anyhow::Result<()> {
    let report = tokio::runtime::Runtime::new()?.block_on(run())?;
    println!("{}", serde_json::to_string_pretty(&report)?);
    Ok(())
}
