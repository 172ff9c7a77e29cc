//! The console in a real browser against the real server.

use fantoccini::Locator;
use surgmoe_e2e::{ChromeDriver, SurgmoeServer, repo_root};
use surgmoe_shared::PROTOCOL_VERSION;
use surgmoe_shared::rest::HealthResponse;

use surgmoe_e2e::operator::UI_TIMEOUT;

#[tokio::test]
async fn console_shows_the_server_version_loses_the_connection_when_the_server_stops_and_reconnects_when_it_is_back()
-> anyhow::Result<()> {
    let server = SurgmoeServer::start().await?;
    let health: HealthResponse = reqwest::get(server.at("api/health")).await?.json().await?;
    assert_eq!(health.status, "ok");
    assert_eq!(health.protocol_version, PROTOCOL_VERSION);

    let driver = ChromeDriver::start().await?;
    let profile = tempfile::tempdir()?;
    let browser = driver.browser(profile.path()).await?;
    let outcome = async {
        browser.goto(&server.url).await?;
        let indicator = browser
            .wait()
            .at_most(UI_TIMEOUT)
            .for_element(Locator::Css("#connection.connected"))
            .await?;
        assert_eq!(indicator.text().await?.to_lowercase(), "connected");
        let version = browser.find(Locator::Css("#server-version")).await?;
        assert_eq!(version.text().await?, health.version);
        assert_eq!(browser.title().await?, "surgmoe console");

        let screenshot = browser.screenshot().await?;
        let path = repo_root().join("target/e2e-console.png");
        if std::fs::create_dir_all(repo_root().join("target")).is_ok() {
            // A picture of what the operator saw, for people reviewing a failure; not asserted.
            let _ = std::fs::write(&path, screenshot);
        }

        // The other console pages load the same application.
        for page in ["supervise", "review"] {
            browser.goto(&server.at(page)).await?;
            browser
                .wait()
                .at_most(UI_TIMEOUT)
                .for_element(Locator::Css("#connection.connected"))
                .await?;
        }

        // When the server goes away the indicator says so and the last version stays visible.
        let port = server.port()?;
        server.kill().await?;
        browser
            .wait()
            .at_most(UI_TIMEOUT)
            .for_element(Locator::Css("#connection.disconnected"))
            .await?;
        let version = browser.find(Locator::Css("#server-version")).await?;
        assert_eq!(version.text().await?, health.version);

        // Back on the same address, it is found again without a reload (the reconnect backs
        // off to at most 15 s between tries).
        let restarted = SurgmoeServer::start_on(port).await?;
        browser
            .wait()
            .at_most(UI_TIMEOUT)
            .for_element(Locator::Css("#connection.connected"))
            .await?;
        drop(restarted);
        anyhow::Ok(())
    }
    .await;
    browser.close().await?;
    outcome
}

mod live {
    use std::time::{Duration, Instant};

    use anyhow::{Context as _, ensure};
    use fantoccini::actions::{InputSource as _, MOUSE_BUTTON_LEFT, MouseActions, PointerAction};
    use fantoccini::{Client, Locator};
    use futures_util::StreamExt as _;
    use serde_json::Value;
    use surgmoe_e2e::{ChromeDriver, SurgmoeServer, TestUsers, repo_root};
    use tokio_tungstenite::tungstenite::Message;
    use tokio_tungstenite::tungstenite::client::IntoClientRequest as _;
    use tokio_tungstenite::tungstenite::http::HeaderValue;

    use super::UI_TIMEOUT;
    use surgmoe_e2e::operator::{
        hold_approve, press, press_to_run, release, shown_state, shows_state, sign_in,
    };

    /// The newest telemetry, read on a fresh `/ws/stream` connection.
    async fn telemetry(server: &SurgmoeServer, token: &str) -> anyhow::Result<Value> {
        let mut request = server.ws_url("ws/stream").into_client_request()?;
        request.headers_mut().insert(
            "authorization",
            HeaderValue::from_str(&format!("Bearer {token}"))?,
        );
        let (mut ws, _) = tokio_tungstenite::connect_async(request).await?;
        let deadline = Instant::now() + UI_TIMEOUT;
        while Instant::now() < deadline {
            if let Some(Ok(Message::Text(text))) = ws.next().await {
                let value: Value = serde_json::from_str(text.as_str())?;
                if value["type"] == "telemetry" {
                    return Ok(value);
                }
            }
        }
        anyhow::bail!("no telemetry")
    }

    fn tip(telemetry: &Value) -> [f64; 3] {
        std::array::from_fn(|i| {
            telemetry["robot"]["tip_position_m"][i]
                .as_f64()
                .unwrap_or(0.0)
        })
    }

    async fn screenshots(browser: &Client, page: &str) -> anyhow::Result<()> {
        shoot(browser, page, false).await
    }

    /// [`screenshots`], and each compared with its stored reference (pictures hidden;
    /// `surgmoe_e2e::screens`): a layout regression fails the test. For pages whose state the
    /// test holds still.
    async fn screenshots_checked(browser: &Client, page: &str) -> anyhow::Result<()> {
        shoot(browser, page, true).await
    }

    async fn shoot(browser: &Client, page: &str, checked: bool) -> anyhow::Result<()> {
        let dir = repo_root().join("target/e2e-screenshots");
        std::fs::create_dir_all(&dir)?;
        for (w, h) in [(1920, 1080), (1280, 800)] {
            browser.set_window_size(w, h).await?;
            tokio::time::sleep(Duration::from_millis(400)).await;
            std::fs::write(
                dir.join(format!("{page}-{w}x{h}.png")),
                browser.screenshot().await?,
            )?;
            // A transient (a notice that comes and goes on a loaded machine) settles within
            // a few seconds; a layout regression does not.
            let mut tries = 0;
            while checked && tries < 3 {
                browser
                    .execute(
                        "const s = document.createElement('style'); s.id = 'hide-pictures';
                         s.textContent = arguments[0]; document.head.appendChild(s);",
                        vec![serde_json::json!(surgmoe_e2e::screens::HIDE_PICTURES)],
                    )
                    .await?;
                let shot = browser.screenshot().await;
                browser
                    .execute(
                        "document.getElementById('hide-pictures')?.remove();",
                        vec![],
                    )
                    .await?;
                match surgmoe_e2e::screens::check(&format!("{page}-{w}x{h}"), &shot?) {
                    Ok(()) => break,
                    Err(e) if tries == 2 => return Err(e),
                    Err(_) => tries += 1,
                }
                tokio::time::sleep(Duration::from_secs(1)).await;
            }
        }
        browser.set_window_size(1280, 800).await?;
        Ok(())
    }

    /// A synthetic Space key event on the window, as the page's listeners receive it.
    async fn key(browser: &Client, kind: &str, repeat: bool) -> anyhow::Result<()> {
        browser
            .execute(
                &format!(
                    "window.dispatchEvent(new KeyboardEvent('{kind}', {{code: 'Space', key: ' ', repeat: {repeat}}}));"
                ),
                vec![],
            )
            .await?;
        Ok(())
    }

    /// The bounding box of the element `css`: (x, y, width, height) in CSS pixels, and the
    /// window's inner size.
    async fn rect(browser: &Client, css: &str) -> anyhow::Result<([f64; 4], [f64; 2])> {
        let value = browser
            .execute(
                "const r = document.querySelector(arguments[0]).getBoundingClientRect();
                 return [r.x, r.y, r.width, r.height, window.innerWidth, window.innerHeight];",
                vec![Value::String(css.to_owned())],
            )
            .await?;
        let n: Vec<f64> = value
            .as_array()
            .context("a rect")?
            .iter()
            .filter_map(Value::as_f64)
            .collect();
        ensure!(n.len() == 6, "{value}");
        Ok(([n[0], n[1], n[2], n[3]], [n[4], n[5]]))
    }

    /// Abort at this window size: inside the window, the largest control, and in the same place
    /// after the page scrolls.
    async fn abort_is_fixed_and_largest(
        browser: &Client,
        size: (u32, u32),
    ) -> anyhow::Result<[f64; 4]> {
        browser.set_window_size(size.0, size.1).await?;
        tokio::time::sleep(Duration::from_millis(400)).await;
        let (abort, window) = rect(browser, "#abort").await?;
        ensure!(
            abort[0] >= 0.0
                && abort[1] >= 0.0
                && abort[0] + abort[2] <= window[0]
                && abort[1] + abort[3] <= window[1],
            "Abort {abort:?} is not inside the {window:?} window at {size:?}"
        );
        let largest = browser
            .execute(
                "let best = 0, id = '';
                 for (const b of document.querySelectorAll('button')) {
                   const r = b.getBoundingClientRect();
                   if (b.id !== 'abort' && r.width * r.height > best) { best = r.width * r.height; id = b.id; }
                 }
                 return [best, id];",
                vec![],
            )
            .await?;
        let other = largest[0].as_f64().unwrap_or(0.0);
        ensure!(
            abort[2] * abort[3] > other,
            "Abort ({:.0} px²) is not the largest control: {largest} at {size:?}",
            abort[2] * abort[3]
        );
        browser
            .execute("window.scrollTo(0, document.body.scrollHeight);", vec![])
            .await?;
        tokio::time::sleep(Duration::from_millis(100)).await;
        let (scrolled, _) = rect(browser, "#abort").await?;
        ensure!(
            scrolled == abort,
            "Abort moved when the page scrolled: {abort:?} → {scrolled:?}"
        );
        browser.execute("window.scrollTo(0, 0);", vec![]).await?;
        Ok(abort)
    }

    #[tokio::test]
    async fn the_operator_approves_holds_the_deadman_to_move_and_every_release_holds()
    -> anyhow::Result<()> {
        let users = TestUsers::create()?;
        // The phantom's stall limits relaxed (`--sim` allows it): with the suite's other servers
        // and browsers on 2 cores, a render can come later than the rig's 250 ms, which faults
        // the roll-out as it should (the supervisor's tests check that); this test is about the
        // console's approve, deadman and hold.
        let server = SurgmoeServer::start_sim(
            &users,
            &["--camera-stall-ms", "1000", "--inference-stall-ms", "2000"],
        )
        .await?;
        let driver = ChromeDriver::start().await?;
        let profile = tempfile::tempdir()?;
        let browser = driver.browser(profile.path()).await?;
        let outcome = async {
            sign_in(&browser, &server.url, &users.operator).await?;
            shows_state(&browser, "no roll-out").await?;
            browser
                .find(Locator::Css("#create-rollout"))
                .await?
                .click()
                .await?;
            shows_state(&browser, "awaiting approval").await?;
            let prompt = browser
                .find(Locator::Css(".approve-prompt"))
                .await?
                .text()
                .await?;
            ensure!(
                prompt.contains("start")
                    && prompt.contains("the phantom")
                    && prompt.contains("policy expert"),
                "the prompt says what waits, where and with which policy: {prompt}"
            );
            hold_approve(&browser, Duration::from_millis(1300)).await?;
            shows_state(&browser, "held").await?;
            let lease = browser.find(Locator::Css("#lease")).await?.text().await?;
            ensure!(lease.contains("holds the control lease"), "{lease}");
            let before = tip(&telemetry(&server, &users.viewer).await?);

            // Press and hold: the arm moves, and the control shows the server's state.
            tokio::time::sleep(Duration::from_millis(300)).await;
            press_to_run(&browser).await?;
            browser
                .wait()
                .at_most(UI_TIMEOUT)
                .for_element(Locator::Css("#deadman.held"))
                .await?;
            let deadline = Instant::now() + UI_TIMEOUT;
            loop {
                let moved = tip(&telemetry(&server, &users.viewer).await?);
                let distance: f64 = (0..3)
                    .map(|i| (moved[i] - before[i]).powi(2))
                    .sum::<f64>()
                    .sqrt();
                if distance > 0.001 {
                    break;
                }
                ensure!(Instant::now() < deadline, "the tip moved only {distance} m");
                if shown_state(&browser).await?.eq_ignore_ascii_case("held") {
                    // A late heartbeat held it (see press_to_run): press afresh.
                    release(&browser).await?;
                    tokio::time::sleep(Duration::from_millis(300)).await;
                    press_to_run(&browser).await?;
                }
                tokio::time::sleep(Duration::from_millis(200)).await;
            }

            // Releasing the pointer holds. (Released at once: every moment spent running here
            // carries the expert towards the Retract gate, which the checks below must not find
            // yet; the pictures of a running console are taken on the last hold.)
            release(&browser).await?;
            shows_state(&browser, "held").await?;

            // The window losing focus releases a held deadman.
            tokio::time::sleep(Duration::from_millis(300)).await;
            press_to_run(&browser).await?;
            browser
                .execute("window.dispatchEvent(new Event('blur'));", vec![])
                .await?;
            shows_state(&browser, "held").await?;
            release(&browser).await?;

            // The browser cancelling the pointer (a touch turned into a scroll, a palm) or taking
            // its capture away releases it too.
            for event in ["pointercancel", "lostpointercapture"] {
                tokio::time::sleep(Duration::from_millis(300)).await;
                press_to_run(&browser).await?;
                browser
                    .execute(
                        &format!(
                            "document.getElementById('deadman').dispatchEvent(new PointerEvent('{event}', {{bubbles: true}}));"
                        ),
                        vec![],
                    )
                    .await?;
                shows_state(&browser, "held")
                    .await
                    .with_context(|| format!("after {event}"))?;
                release(&browser).await?;
            }

            // Space: the OS's key repeat after a blur is never a press. Press Space (a real
            // keydown), blur the window (a release), then the repeats a still-held key sends, and
            // even a fresh keydown without a keyup: the deadman stays released. Checked after the
            // server has counted heartbeats that followed them, not after a bare sleep.
            tokio::time::sleep(Duration::from_millis(300)).await;
            key(&browser, "keydown", false).await?;
            browser
                .execute("window.dispatchEvent(new Event('blur'));", vec![])
                .await?;
            for _ in 0..10 {
                key(&browser, "keydown", true).await?;
            }
            key(&browser, "keydown", false).await?;
            let after_repeats = telemetry(&server, &users.viewer).await?;
            let seq_after = after_repeats["safety"]["deadman"]["last_seq"]
                .as_u64()
                .context("the deadman's last heartbeat")?;
            let deadline = Instant::now() + UI_TIMEOUT;
            let later = loop {
                let later = telemetry(&server, &users.viewer).await?;
                if later["safety"]["deadman"]["last_seq"].as_u64() > Some(seq_after + 3) {
                    break later;
                }
                ensure!(Instant::now() < deadline, "no heartbeats after the repeats");
                tokio::time::sleep(Duration::from_millis(50)).await;
            };
            ensure!(
                later["safety"]["deadman"]["held"] == false,
                "a repeated keydown pressed the deadman: {}",
                later["safety"]
            );
            ensure!(
                !shown_state(&browser).await?.eq_ignore_ascii_case("running"),
                "a repeated keydown resumed motion"
            );
            key(&browser, "keyup", false).await?;

            // Held long enough, the expert reaches the gated phase: the roll-out waits again and
            // the prompt names the phase (the supervisor's default gates Retract). On a loaded
            // machine the earlier holds can already have carried it there, so the press may find
            // it waiting rather than running.
            tokio::time::sleep(Duration::from_millis(300)).await;
            press(&browser).await?;
            screenshots(&browser, "console-running").await?;
            let deadline = Instant::now() + UI_TIMEOUT * 3;
            loop {
                let shown = browser
                    .find(Locator::Css("#rollout-state"))
                    .await?
                    .text()
                    .await?;
                if shown.eq_ignore_ascii_case("awaiting approval") {
                    break;
                }
                ensure!(
                    Instant::now() < deadline,
                    "no phase gate: the page shows {shown:?}"
                );
                if shown.eq_ignore_ascii_case("held") {
                    // A starved browser's heartbeats can arrive late (the screenshots above
                    // block its page for a while); the supervisor then holds until the deadman is
                    // pressed afresh, and the operator presses again.
                    release(&browser).await?;
                    tokio::time::sleep(Duration::from_millis(300)).await;
                    press(&browser).await?;
                }
                tokio::time::sleep(Duration::from_millis(200)).await;
            }
            let prompt = browser
                .wait()
                .at_most(UI_TIMEOUT)
                .for_element(Locator::Css(".approve-prompt"))
                .await?
                .text()
                .await?;
            ensure!(
                prompt.contains("Retract"),
                "the prompt names the gated phase: {prompt}"
            );
            screenshots(&browser, "console-phase-gate").await?;
            release(&browser).await?;
            // The policy's current chunk is drawn over the left eye while the roll-out is live.
            let overlay_points = async || -> anyhow::Result<u64> {
                let points = browser
                    .execute(
                        "return document.getElementById('stereo').getAttribute('data-overlay-points');",
                        vec![],
                    )
                    .await?;
                Ok(points.as_str().and_then(|p| p.parse().ok()).unwrap_or(0))
            };
            let deadline = Instant::now() + UI_TIMEOUT;
            while overlay_points().await? == 0 {
                ensure!(Instant::now() < deadline, "no trajectory drawn over the picture");
                tokio::time::sleep(Duration::from_millis(100)).await;
            }

            // Abort is one press (Escape works too); the ended roll-out's trajectory is cleared.
            browser.find(Locator::Css("#abort")).await?.click().await?;
            shows_state(&browser, "aborted").await?;
            let deadline = Instant::now() + UI_TIMEOUT;
            while overlay_points().await? != 0 {
                ensure!(
                    Instant::now() < deadline,
                    "the ended roll-out's trajectory is still drawn"
                );
                tokio::time::sleep(Duration::from_millis(100)).await;
            }
            anyhow::Ok(())
        }
        .await;
        browser.close().await?;
        outcome
    }

    /// The audit rows `code` of kind action.
    fn actions(users: &TestUsers, code: &str) -> anyhow::Result<usize> {
        Ok(surgmoe_e2e::audit_codes(users)?
            .iter()
            .filter(|(kind, c)| kind == "action" && c == code)
            .count())
    }

    #[tokio::test]
    async fn abort_is_fixed_and_largest_approve_needs_a_held_second_and_escape_aborts_from_anywhere()
    -> anyhow::Result<()> {
        let users = TestUsers::create()?;
        let server = SurgmoeServer::start_sim(
            &users,
            &["--camera-stall-ms", "1000", "--inference-stall-ms", "2000"],
        )
        .await?;
        let driver = ChromeDriver::start().await?;
        let profile = tempfile::tempdir()?;
        let browser = driver.browser(profile.path()).await?;
        let outcome = async {
            browser.goto(&server.url).await?;
            browser
                .wait()
                .at_most(UI_TIMEOUT)
                .for_element(Locator::Css("#token-input"))
                .await?;
            accessible(&browser, "sign-in").await?;
            sign_in(&browser, &server.url, &users.operator).await?;
            shows_state(&browser, "no roll-out").await?;
            accessible(&browser, "operator, no roll-out").await?;
            abort_is_fixed_and_largest(&browser, (1920, 1080)).await?;
            let abort_before = abort_is_fixed_and_largest(&browser, (1280, 800)).await?;
            let (approve_before, _) = rect(&browser, "#approve").await?;
            let (deadman_before, _) = rect(&browser, "#deadman").await?;
            let idle_prompt = browser.find(Locator::Css(".approve-prompt")).await?.text().await?;
            ensure!(idle_prompt.contains("Nothing awaits"), "{idle_prompt}");
            ensure!(
                browser.find(Locator::Css("#approve")).await?.attr("disabled").await?.is_some(),
                "Approve is disabled while nothing awaits"
            );

            // A request for approval: nothing moves on the page, and it sounds.
            browser.find(Locator::Css("#create-rollout")).await?.click().await?;
            shows_state(&browser, "awaiting approval").await?;
            for (css, before) in [("#abort", abort_before), ("#approve", approve_before), ("#deadman", deadman_before)] {
                let (now, _) = rect(&browser, css).await?;
                ensure!(now == before, "{css} moved when the request for approval came: {before:?} → {now:?}");
            }
            let deadline = Instant::now() + UI_TIMEOUT;
            loop {
                let sounded = browser.find(Locator::Css("#mute")).await?.attr("data-sounded").await?.unwrap_or_default();
                if sounded.contains("awaiting_approval:1") {
                    break;
                }
                ensure!(Instant::now() < deadline, "no alert for the request for approval: {sounded}");
                tokio::time::sleep(Duration::from_millis(100)).await;
            }
            screenshots(&browser, "console-awaiting-approval").await?;
            accessible(&browser, "operator, awaiting approval").await?;

            // A press shorter than a second approves nothing.
            hold_approve(&browser, Duration::from_millis(300)).await?;
            tokio::time::sleep(Duration::from_millis(1500)).await;
            ensure!(
                shown_state(&browser).await?.eq_ignore_ascii_case("awaiting approval"),
                "a short press approved"
            );
            ensure!(actions(&users, "approve")? == 0, "a short press sent an approval");
            // Held well past the second: one approval, not one per frame of the hold.
            hold_approve(&browser, Duration::from_millis(2500)).await?;
            shows_state(&browser, "held").await?;
            ensure!(actions(&users, "approve")? == 1, "one hold, one approval");

            // The mute is visible and says how long it lasts.
            let mute = browser.find(Locator::Css("#mute")).await?;
            mute.click().await?;
            let deadline = Instant::now() + UI_TIMEOUT;
            loop {
                let mute = browser.find(Locator::Css("#mute")).await?;
                let (pressed, text) = (mute.attr("aria-pressed").await?, mute.text().await?);
                if pressed.as_deref() == Some("true") && text.starts_with("MUTED") {
                    break;
                }
                ensure!(Instant::now() < deadline, "the mute does not show: {text}");
                tokio::time::sleep(Duration::from_millis(100)).await;
            }

            // Escape aborts wherever focus is, a text field too; its key repeat does not.
            browser
                .execute(
                    "const field = document.createElement('input');
                     field.id = 'scratch'; document.body.appendChild(field); field.focus();
                     field.dispatchEvent(new KeyboardEvent('keydown', {key: 'Escape', code: 'Escape', repeat: true, bubbles: true}));",
                    vec![],
                )
                .await?;
            tokio::time::sleep(Duration::from_millis(800)).await;
            ensure!(
                shown_state(&browser).await?.eq_ignore_ascii_case("held"),
                "a repeated Escape aborted"
            );
            browser
                .execute(
                    "document.getElementById('scratch').dispatchEvent(new KeyboardEvent('keydown', {key: 'Escape', code: 'Escape', bubbles: true}));",
                    vec![],
                )
                .await?;
            shows_state(&browser, "aborted").await?;

            // The server goes away: CONTROL LOST, as a banner.
            let port = server.port()?;
            server.kill().await?;
            let banner = browser
                .wait()
                .at_most(UI_TIMEOUT)
                .for_element(Locator::Css("#banner[data-kind='control-lost']"))
                .await?
                .text()
                .await?;
            ensure!(banner.contains("CONTROL LOST"), "{banner}");
            screenshots_checked(&browser, "console-control-lost").await?;

            // Restarted where it was, the server is found again without a reload: both sockets
            // reconnect (backing off to at most 15 s), the banner goes, the lease is taken anew.
            let restarted = SurgmoeServer::start_sim_on(&users, port, &[]).await?;
            shows_state(&browser, "no roll-out").await?;
            wait_text(&browser, "#banner", "the banner after the restart", |t| {
                t.is_none()
            })
            .await?;
            wait_text(&browser, "#lease", "the lease after the restart", |t| {
                t.is_some_and(|t| t.contains("holds the control lease"))
            })
            .await?;
            drop(restarted);
            anyhow::Ok(())
        }
        .await;
        browser.close().await?;
        outcome
    }

    #[tokio::test]
    async fn review_lists_episodes_scrubs_with_keys_and_clicks_and_exports_csv_and_parquet()
    -> anyhow::Result<()> {
        let users = TestUsers::create()?;
        let (dataset, models) = surgmoe_e2e::review_fixtures(&users.data_dir())?;
        let dataset_arg = dataset.to_string_lossy().into_owned();
        let models_arg = models.to_string_lossy().into_owned();
        let server = SurgmoeServer::start_sim(
            &users,
            &["--dataset", &dataset_arg, "--models-dir", &models_arg],
        )
        .await?;
        let driver = ChromeDriver::start().await?;
        let profile = tempfile::tempdir()?;
        let browser = driver.browser(profile.path()).await?;
        let outcome = async {
            browser.goto(&server.at("review")).await?;
            let input = browser
                .wait()
                .at_most(UI_TIMEOUT)
                .for_element(Locator::Css("#token-input"))
                .await?;
            input.send_keys(&users.viewer).await?;
            browser
                .find(Locator::Css("#token-submit"))
                .await?
                .click()
                .await?;
            let row = browser
                .wait()
                .at_most(UI_TIMEOUT)
                .for_element(Locator::Css("#episodes tbody tr"))
                .await?;
            ensure!(
                row.text().await?.contains("synth/0"),
                "{}",
                row.text().await?
            );
            row.click().await?;
            let info = browser
                .wait()
                .at_most(UI_TIMEOUT)
                .for_element(Locator::Css("#cursor-info"))
                .await?;
            let deadline = Instant::now() + UI_TIMEOUT;
            while !info.text().await?.starts_with("frame 0") {
                ensure!(Instant::now() < deadline, "cursor: {}", info.text().await?);
                tokio::time::sleep(Duration::from_millis(100)).await;
            }
            browser
                .execute(
                    "window.dispatchEvent(new KeyboardEvent('keydown', {key: 'ArrowRight'}));",
                    vec![],
                )
                .await?;
            while !info.text().await?.starts_with("frame 1") {
                ensure!(Instant::now() < deadline, "cursor: {}", info.text().await?);
                tokio::time::sleep(Duration::from_millis(100)).await;
            }
            // The frame is shown, and the address links to it.
            loop {
                let src = browser
                    .find(Locator::Css("#review-left"))
                    .await?
                    .attr("src")
                    .await?
                    .unwrap_or_default();
                if src.starts_with("blob:") {
                    break;
                }
                ensure!(Instant::now() < deadline, "the left frame is {src:?}");
                tokio::time::sleep(Duration::from_millis(100)).await;
            }
            let url = browser.current_url().await?;
            ensure!(url.as_str().ends_with("episode=synth/0&t=1"), "{url}");

            // The review's keys: End, Home, Shift+→ a second at a time; a focused control keeps
            // its keys; a click on a plot puts the cursor under the pointer.
            let frames: usize = row.text().await?.split_whitespace().nth(2).unwrap_or("0").parse()?;
            // More than Shift+→'s 30 frames, so that step and the focused menu's End are told
            // apart from the episode's end.
            ensure!(frames > 31, "the synthetic episode has {frames} frames");
            let key = |key: &'static str, shift: bool| {
                let browser = browser.clone();
                async move {
                    browser
                        .execute(
                            &format!("window.dispatchEvent(new KeyboardEvent('keydown', {{key: '{key}', shiftKey: {shift}}}));"),
                            vec![],
                        )
                        .await
                }
            };
            let at_frame = |frame: usize| {
                let info = info.clone();
                async move {
                    let deadline = Instant::now() + UI_TIMEOUT;
                    while !info.text().await?.starts_with(&format!("frame {frame} ")) {
                        ensure!(Instant::now() < deadline, "expected frame {frame}: {}", info.text().await?);
                        tokio::time::sleep(Duration::from_millis(50)).await;
                    }
                    anyhow::Ok(())
                }
            };
            key("End", false).await?;
            at_frame(frames - 1).await?;
            key("Home", false).await?;
            at_frame(0).await?;
            key("ArrowRight", true).await?;
            at_frame(30.min(frames - 1)).await?;
            browser
                .execute(
                    "const s = document.getElementById('speed'); s.focus();
                     s.dispatchEvent(new KeyboardEvent('keydown', {key: 'End', bubbles: true}));",
                    vec![],
                )
                .await?;
            tokio::time::sleep(Duration::from_millis(300)).await;
            at_frame(30.min(frames - 1)).await?;
            // The plots' time axis starts right of their value axis (64 of 1200 canvas pixels)
            // and ends 12 short of the right edge: its middle is 26 canvas pixels right of the
            // canvas's.
            let scale = browser
                .execute("return document.getElementById('phase-band').clientWidth / 1200;", vec![])
                .await?
                .as_f64()
                .context("the band's width")?;
            let mid = 26.0 * scale;
            // Hovering reads the values out where the pointer is, without moving the cursor.
            let tip_plot = browser.find(Locator::Css("#tip-plot")).await?;
            browser
                .perform_actions(
                    MouseActions::new("mouse".into())
                        .then(PointerAction::MoveToElement { element: tip_plot, duration: None, x: mid, y: 0.0 }),
                )
                .await?;
            wait_text(&browser, "#plot-readout", "the hover readout", |t| {
                t.and_then(|t| t.split("(frame ").nth(1)).and_then(|f| f.split(')').next()).and_then(|f| f.parse::<usize>().ok())
                    .is_some_and(|f| f.abs_diff(frames / 2) <= 1 + frames / 600)
            })
            .await?;
            let readout = text_of(&browser, "#plot-readout").await?.unwrap_or_default();
            ensure!(readout.contains(" mm · step ") && readout.contains(" · gripper "), "{readout}");
            at_frame(30.min(frames - 1)).await?;
            let band = browser.find(Locator::Css("#phase-band")).await?;
            browser
                .perform_actions(
                    MouseActions::new("mouse".into())
                        .then(PointerAction::MoveToElement { element: band, duration: None, x: mid, y: 0.0 })
                        .then(PointerAction::Down { button: MOUSE_BUTTON_LEFT })
                        .then(PointerAction::Up { button: MOUSE_BUTTON_LEFT }),
                )
                .await?;
            let deadline = Instant::now() + UI_TIMEOUT;
            loop {
                let shown: usize = info
                    .text()
                    .await?
                    .split_whitespace()
                    .nth(1)
                    .and_then(|f| f.parse().ok())
                    .unwrap_or(usize::MAX);
                // The middle of the plot, give or take a pixel's frame.
                if shown.abs_diff(frames / 2) <= 1 + frames / 600 {
                    break;
                }
                ensure!(Instant::now() < deadline, "a click mid-plot shows frame {shown} of {frames}");
                tokio::time::sleep(Duration::from_millis(50)).await;
            }

            // Exports: the CSV has a row per frame, the parquet is a parquet file. The page's
            // downloads are caught as they start (their blob URLs kept for the test to read).
            browser
                .execute(
                    "window.__downloads = [];
                     HTMLAnchorElement.prototype.click = function () { window.__downloads.push({href: this.href, name: this.download}); };
                     URL.revokeObjectURL = function () {};",
                    vec![],
                )
                .await?;
            browser.find(Locator::Css("#export-csv")).await?.click().await?;
            browser.find(Locator::Css("#export-parquet")).await?.click().await?;
            let deadline = Instant::now() + UI_TIMEOUT;
            let downloads = loop {
                let found = browser
                    .execute("return window.__downloads.map(d => d.name);", vec![])
                    .await?;
                if found.as_array().is_some_and(|a| a.len() == 2) {
                    break found;
                }
                if let Ok(error) = browser.find(Locator::Css(".export .notice")).await {
                    anyhow::bail!("export failed: {}", error.text().await?);
                }
                ensure!(Instant::now() < deadline, "downloads started: {found}");
                tokio::time::sleep(Duration::from_millis(100)).await;
            };
            ensure!(
                downloads == serde_json::json!(["episode-synth_0.csv", "episode-synth_0.parquet"]),
                "{downloads}"
            );
            let csv = browser
                .execute_async(
                    "const done = arguments[arguments.length - 1];
                     fetch(window.__downloads[0].href).then(r => r.text()).then(done);",
                    vec![],
                )
                .await?;
            let csv = csv.as_str().context("the CSV")?;
            ensure!(csv.starts_with("frame,timestamp_s,tip_x_m"), "{}", &csv[..csv.len().min(200)]);
            ensure!(csv.lines().count() == frames + 1, "{} lines for {frames} frames", csv.lines().count());
            let magic = browser
                .execute_async(
                    "const done = arguments[arguments.length - 1];
                     fetch(window.__downloads[1].href).then(r => r.arrayBuffer())
                        .then(b => done(String.fromCharCode(...new Uint8Array(b.slice(0, 4)))));",
                    vec![],
                )
                .await?;
            ensure!(magic == "PAR1", "the parquet download starts with {magic}");

            // A worker that cannot load says so (its onerror), and the run can be started again.
            browser
                .execute(
                    "const Real = window.Worker;
                     window.Worker = function (url, options) {
                         window.Worker = Real;
                         return new Real('/no-such-worker.js', options);
                     };",
                    vec![],
                )
                .await?;
            browser.find(Locator::Css("#run-phasenet")).await?.click().await?;
            wait_text(&browser, "#phasenet-status", "the worker's failure", |t| {
                t.is_some_and(|t| t.starts_with("PhaseNet failed: the worker"))
            })
            .await?;

            // PhaseNet in the worker over every frame, then the episode's analysis.
            browser.find(Locator::Css("#run-phasenet")).await?.click().await?;
            let status = browser.find(Locator::Css("#phasenet-status")).await?;
            let frames = row.text().await?.split_whitespace().nth(2).unwrap_or("").to_owned();
            let deadline = Instant::now() + UI_TIMEOUT * 2;
            loop {
                let text = status.text().await?;
                ensure!(!text.contains("failed"), "{text}");
                if text.starts_with(&format!("PhaseNet: {frames} frames")) {
                    // A figure for people (docs/performance.md), not an assertion.
                    eprintln!("review: {text}");
                    break;
                }
                ensure!(Instant::now() < deadline, "PhaseNet: {text}");
                tokio::time::sleep(Duration::from_millis(100)).await;
            }
            let confusion = browser.find(Locator::Css("#confusion")).await?.text().await?;
            ensure!(confusion.contains("Maintain Tension"), "{confusion}");
            let cells: u64 = browser
                .execute(
                    "return [...document.querySelectorAll('#confusion td')].reduce((s, td) => s + Number(td.textContent), 0);",
                    vec![],
                )
                .await?
                .as_u64()
                .unwrap_or(0);
            ensure!(cells.to_string() == frames, "the confusion matrix counts {cells} of {frames} frames");
            let probs = browser.find(Locator::Css("#phasenet-at-cursor")).await?.text().await?;
            ensure!(probs.contains("PhaseNet at the cursor"), "{probs}");
            accessible(&browser, "review, an episode analysed").await?;
            if let Ok(segment) = browser.find(Locator::Css("#disagreements button")).await {
                let label = segment.text().await?;
                segment.click().await?;
                let first = label
                    .trim_start_matches("frames ")
                    .split('–')
                    .next()
                    .unwrap_or_default()
                    .to_owned();
                let deadline = Instant::now() + UI_TIMEOUT;
                while !info.text().await?.starts_with(&format!("frame {first} ")) {
                    ensure!(Instant::now() < deadline, "{label}: {}", info.text().await?);
                    tokio::time::sleep(Duration::from_millis(100)).await;
                }
            }
            // The saliency overlays: the first is shown; a button moves the cursor to its frame.
            let overlay = browser
                .wait()
                .at_most(UI_TIMEOUT)
                .for_element(Locator::Css("#saliency-image"))
                .await?;
            let deadline = Instant::now() + UI_TIMEOUT;
            while !overlay.attr("src").await?.unwrap_or_default().starts_with("blob:") {
                ensure!(Instant::now() < deadline, "no saliency overlay shown");
                tokio::time::sleep(Duration::from_millis(100)).await;
            }
            let buttons = browser.find_all(Locator::Css("#saliency button")).await?;
            ensure!(buttons.len() == 2, "{} saliency buttons", buttons.len());
            ensure!(buttons[1].text().await?.starts_with("frame 5"), "{}", buttons[1].text().await?);
            buttons[1].click().await?;
            while !info.text().await?.starts_with("frame 5 ") {
                ensure!(Instant::now() < deadline, "cursor: {}", info.text().await?);
                tokio::time::sleep(Duration::from_millis(100)).await;
            }
            browser
                .execute("document.getElementById('saliency').scrollIntoView();", vec![])
                .await?;
            screenshots_checked(&browser, "review").await?;
            anyhow::Ok(())
        }
        .await;
        browser.close().await?;
        outcome
    }

    /// Review of two recorded trials: the chunk the policy predicted drawn over the left image at
    /// the shown frame; frames fetched ahead so that 4× playback keeps the picture and the text
    /// on the same frame; loop; a second episode compared on the same time axis (deep-linked);
    /// a flag with a note set, shown in the list, audited and cleared.
    #[tokio::test]
    async fn review_draws_the_predicted_path_plays_in_step_at_4x_loops_compares_and_flags()
    -> anyhow::Result<()> {
        let users = TestUsers::create()?;
        let trials = surgmoe_e2e::trial_recordings(&users.data_dir().with_file_name("fixtures"))?;
        let static_dir = repo_root().join("static").to_string_lossy().into_owned();
        let (config, data, dataset) = (
            users.config.to_string_lossy().into_owned(),
            users.data_dir().to_string_lossy().into_owned(),
            trials.to_string_lossy().into_owned(),
        );
        let server = SurgmoeServer::start_with(&[
            "--static-dir",
            &static_dir,
            "--config",
            &config,
            "--data-dir",
            &data,
            "--dataset",
            &dataset,
        ])
        .await?;
        let driver = ChromeDriver::start().await?;
        let profile = tempfile::tempdir()?;
        let browser = driver.browser(profile.path()).await?;
        let outcome = async {
            browser.goto(&server.at("review?episode=trials/0&t=30")).await?;
            let input = browser.wait().at_most(UI_TIMEOUT).for_element(Locator::Css("#token-input")).await?;
            input.send_keys(&users.operator).await?;
            browser.find(Locator::Css("#token-submit")).await?.click().await?;
            // The deep link's frame, its images and the chunk over them.
            let attr = |css: &'static str, name: &'static str| {
                let browser = browser.clone();
                async move {
                    Ok::<_, anyhow::Error>(match browser.find(Locator::Css(css)).await {
                        Ok(e) => e.attr(name).await?,
                        Err(e) if e.is_no_such_element() => None,
                        Err(e) => return Err(e.into()),
                    })
                }
            };
            let deadline = Instant::now() + UI_TIMEOUT;
            loop {
                let frame = attr("#review-left", "data-frame").await?;
                let points: usize = attr("#review-path", "data-points").await?.and_then(|p| p.parse().ok()).unwrap_or(0);
                if frame.as_deref() == Some("30") && points > 1 {
                    break;
                }
                ensure!(Instant::now() < deadline, "frame 30 with its path: frame {frame:?}, {points} points");
                tokio::time::sleep(Duration::from_millis(50)).await;
            }
            wait_text(&browser, "#review-frames-status", "the path's caption", |t| {
                t.is_some_and(|t| t.contains("The chunk the policy predicted at frame 30") && t.contains("steps over the left image"))
            }).await?;
            // Frames ahead of the cursor are fetched before they are asked for.
            let deadline = Instant::now() + UI_TIMEOUT;
            loop {
                let held: usize = attr("#review-frames-status", "data-held").await?.and_then(|h| h.parse().ok()).unwrap_or(0);
                if held >= 10 {
                    break;
                }
                ensure!(Instant::now() < deadline, "{held} frames in hand at the cursor");
                tokio::time::sleep(Duration::from_millis(50)).await;
            }
            // A recording plots the gate and the gripper probability, and reads them out.
            wait_text(&browser, "#gate-plot + p", "the gate plot's legend", |t| {
                t.is_some_and(|t| t.starts_with("the gate's phase probabilities"))
            })
            .await?;
            let gate_plot = browser.find(Locator::Css("#gate-plot")).await?;
            browser
                .perform_actions(MouseActions::new("mouse".into()).then(PointerAction::MoveToElement {
                    element: gate_plot, duration: None, x: 0.0, y: 0.0,
                }))
                .await?;
            wait_text(&browser, "#plot-readout", "the gate's readout", |t| {
                t.is_some_and(|t| t.contains(" · grip p ") && t.contains(" · gate: Idle "))
            })
            .await?;
            screenshots(&browser, "review-path").await?;
            // The path can be hidden, and comes back.
            browser.find(Locator::Css("#show-path")).await?.click().await?;
            wait_text(&browser, "#review-frames-status", "the hidden path", |t| t == Some("The predicted path is hidden.")).await?;
            ensure!(attr("#review-path", "data-points").await?.as_deref() == Some("0"), "nothing is drawn while hidden");
            browser.find(Locator::Css("#show-path")).await?.click().await?;

            // 4×: the picture and the text name the same frame at every sample.
            let len: usize = browser
                .execute("return document.getElementById('cursor').max;", vec![]).await?
                .as_str().and_then(|m| m.parse().ok()).map(|m: usize| m + 1).context("the slider's max")?;
            ensure!(len > 120, "trial 0 has {len} frames");
            browser.execute(
                "const s = document.getElementById('speed'); s.value = '4'; s.dispatchEvent(new Event('change'));",
                vec![],
            ).await?;
            browser.execute("window.dispatchEvent(new KeyboardEvent('keydown', {key: 'Home'}));", vec![]).await?;
            wait_text(&browser, "#cursor-info", "frame 0", |t| t.is_some_and(|t| t.starts_with("frame 0 "))).await?;
            let deadline = Instant::now() + UI_TIMEOUT;
            while attr("#review-left", "data-frame").await?.as_deref() != Some("0") {
                ensure!(Instant::now() < deadline, "frame 0's picture");
                tokio::time::sleep(Duration::from_millis(50)).await;
            }
            browser.find(Locator::Css("#play")).await?.click().await?;
            let sample = "const img = document.getElementById('review-left');
                          const info = document.getElementById('cursor-info').textContent;
                          return [img.dataset.frame || null, info.split(' ')[1]];";
            let mut last = 0usize;
            for _ in 0..30 {
                let pair = browser.execute(sample, vec![]).await?;
                let shown = pair[0].as_str().map(str::to_owned);
                let text = pair[1].as_str().map(str::to_owned);
                ensure!(shown == text, "the picture shows frame {shown:?}, the text says {text:?}");
                last = text.and_then(|t| t.parse().ok()).unwrap_or(last);
                tokio::time::sleep(Duration::from_millis(40)).await;
            }
            ensure!(last >= 30, "at 4× the cursor reached only frame {last} in 1.2 s");
            browser.find(Locator::Css("#play")).await?.click().await?;

            // Loop: from the end, playback goes round to the start and keeps playing.
            browser.find(Locator::Css("#loop")).await?.click().await?;
            browser.execute("window.dispatchEvent(new KeyboardEvent('keydown', {key: 'End'}));", vec![]).await?;
            wait_text(&browser, "#cursor-info", "the last frame", |t| t.is_some_and(|t| t.starts_with(&format!("frame {} ", len - 1)))).await?;
            browser.find(Locator::Css("#play")).await?.click().await?;
            wait_text(&browser, "#cursor-info", "playback round to the start", |t| {
                t.and_then(|t| t.split(' ').nth(1)).and_then(|f| f.parse::<usize>().ok()).is_some_and(|f| f > 0 && f < len / 2)
            }).await?;
            ensure!(browser.find(Locator::Css("#play")).await?.text().await?.starts_with("Pause"), "still playing after the loop");
            browser.find(Locator::Css("#play")).await?.click().await?;

            // Compare with the same trial under ACT: its frame at the same time, its own path,
            // and the address that opens both again.
            browser.execute(
                "const s = document.getElementById('compare'); s.value = 'trials/1'; s.dispatchEvent(new Event('change'));",
                vec![],
            ).await?;
            browser.execute("window.dispatchEvent(new KeyboardEvent('keydown', {key: 'Home'}));", vec![]).await?;
            browser.execute("for (let i = 0; i < 2; i++) window.dispatchEvent(new KeyboardEvent('keydown', {key: 'ArrowRight', shiftKey: true}));", vec![]).await?;
            wait_text(&browser, "#compare-info", "the compared frame", |t| t.is_some_and(|t| t.starts_with("trials/1: frame 60 · 2.00 s"))).await?;
            let deadline = Instant::now() + UI_TIMEOUT;
            while attr("#compare-left", "data-frame").await?.as_deref() != Some("60") {
                ensure!(Instant::now() < deadline, "the compared picture: {:?}", attr("#compare-left", "data-frame").await?);
                tokio::time::sleep(Duration::from_millis(50)).await;
            }
            let url = browser.current_url().await?;
            ensure!(url.as_str().ends_with("episode=trials/0&t=60&compare=trials/1"), "{url}");
            // The top of the page: both pictures and the player, as the reviewer sees them.
            browser.execute("window.scrollTo(0, 0);", vec![]).await?;
            screenshots(&browser, "review-compare").await?;
            accessible(&browser, "review (compare)").await?;
            browser.refresh().await?;
            wait_text(&browser, "#compare-info", "the compared frame after a reload", |t| t.is_some_and(|t| t.starts_with("trials/1: frame 60 "))).await?;

            // Flag the episode with a note: shown on the page and in the list, audited, cleared.
            wait_text(&browser, "#flag-text", "the flag", |t| t == Some("Not flagged.")).await?;
            browser.execute(
                "const s = document.getElementById('flag-reason'); s.value = 'exclude'; s.dispatchEvent(new Event('change'));",
                vec![],
            ).await?;
            browser.find(Locator::Css("#flag-submit")).await?.click().await?;
            wait_text(&browser, "#flag-error", "the empty note refused", |t| t == Some("a flag needs a note saying why")).await?;
            browser.find(Locator::Css("#flag-note")).await?.send_keys("the grasp slipped twice").await?;
            browser.find(Locator::Css("#flag-submit")).await?.click().await?;
            wait_text(&browser, "#flag-text", "the flag", |t| {
                t.is_some_and(|t| t.starts_with("Flagged by olivia on ") && t.ends_with("to leave it out of training: the grasp slipped twice"))
            }).await?;
            ensure!(text_of(&browser, "#flag-error").await?.is_none(), "the refusal's notice went with the flag");
            wait_text(&browser, "#episodes tbody tr:first-child .flag-cell", "the list's flag", |t| t == Some("⚑ exclude")).await?;
            surgmoe_e2e::wait_for_audit(&users, "the flag", |r| {
                r["code"] == "episode_flagged" && r["user"] == "olivia"
                    && r["detail"].as_str().is_some_and(|d| d.starts_with("trials/0 flagged to leave it out of training: the grasp slipped twice"))
            })
            .await?;
            screenshots(&browser, "review-flagged").await?;
            browser.find(Locator::Css("#flag-clear")).await?.click().await?;
            wait_text(&browser, "#flag-text", "the flag cleared", |t| t == Some("Not flagged.")).await?;
            wait_text(&browser, "#episodes tbody tr:first-child .flag-cell", "the list's flag cleared", |t| t == Some("")).await?;
            anyhow::Ok(())
        }
        .await;
        browser.close().await?;
        outcome
    }

    /// Waits until the deadman control stands for `owner` (`data-owner`).
    async fn deadman_owner(browser: &Client, owner: &str) -> anyhow::Result<String> {
        let deadline = Instant::now() + UI_TIMEOUT;
        loop {
            let deadman = browser.find(Locator::Css("#deadman")).await?;
            let shown = deadman.attr("data-owner").await?.unwrap_or_default();
            if shown == owner {
                return Ok(deadman.text().await?);
            }
            ensure!(
                Instant::now() < deadline,
                "the deadman stands for {shown:?}, not {owner:?}: {}",
                deadman.text().await?
            );
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
    }

    #[tokio::test]
    async fn a_console_without_the_lease_shows_no_deadman_state_asks_again_and_a_hidden_page_gives_it_up()
    -> anyhow::Result<()> {
        let users = TestUsers::create()?;
        let server = SurgmoeServer::start_sim(&users, &[]).await?;
        let holder = surgmoe_e2e::hold_control_lease(&server, &users.operator).await?;
        let driver = ChromeDriver::start().await?;
        let profile = tempfile::tempdir()?;
        let browser = driver.browser(profile.path()).await?;
        let outcome = async {
            sign_in(&browser, &server.url, &users.second_operator).await?;
            // Another console holds the lease: no deadman state here, and the control is off.
            let text = deadman_owner(&browser, "elsewhere").await?;
            ensure!(text.contains("NO CONTROL"), "{text}");
            let deadman = browser.find(Locator::Css("#deadman")).await?;
            ensure!(
                deadman.attr("disabled").await?.is_some(),
                "the control is disabled without the lease"
            );
            let class = deadman.attr("class").await?.unwrap_or_default();
            ensure!(
                class.split_whitespace().any(|c| c == "not-held"),
                "a console without the lease never glows held: {class}"
            );
            screenshots(&browser, "console-no-lease").await?;
            // The holder goes away: this console asks again and gets the lease.
            holder.abort();
            let text = deadman_owner(&browser, "this_console").await?;
            ensure!(!text.contains("NO CONTROL"), "{text}");
            let lease = browser.find(Locator::Css("#lease")).await?.text().await?;
            ensure!(lease.contains("holds the control lease"), "{lease}");
            // The page is hidden: it gives the lease up at once, and asks again when shown.
            let set_hidden = |hidden: bool| {
                format!(
                    "Object.defineProperty(document, 'hidden', {{value: {hidden}, configurable: true}});
                     document.dispatchEvent(new Event('visibilitychange', {{bubbles: true}}));"
                )
            };
            // The server's telemetry says so too before the page is hidden (it can lag the page).
            let lease_is = |held: bool| {
                let (server, token) = (&server, users.viewer.clone());
                async move {
                    let deadline = Instant::now() + UI_TIMEOUT;
                    loop {
                        let t = telemetry(server, &token).await?;
                        if t["safety"]["control_lease"].is_string() == held {
                            return anyhow::Ok(());
                        }
                        ensure!(Instant::now() < deadline, "the lease is not held={held}: {t}");
                        tokio::time::sleep(Duration::from_millis(100)).await;
                    }
                }
            };
            lease_is(true).await?;
            browser.execute(&set_hidden(true), vec![]).await?;
            // The page says it gave the lease up (its text changes at 10 Hz), and the server
            // freed it.
            let deadline = Instant::now() + UI_TIMEOUT;
            loop {
                let lease = browser.find(Locator::Css("#lease")).await?.text().await?;
                if lease.contains("hidden") {
                    break;
                }
                ensure!(Instant::now() < deadline, "{lease}");
                tokio::time::sleep(Duration::from_millis(50)).await;
            }
            lease_is(false).await?;
            browser.execute(&set_hidden(false), vec![]).await?;
            deadman_owner(&browser, "this_console").await?;
            anyhow::Ok(())
        }
        .await
        .context("lease");
        browser.close().await?;
        outcome
    }

    /// A synthetic key event with this `code` on the window.
    async fn key_code(
        browser: &Client,
        kind: &str,
        code: &str,
        repeat: bool,
    ) -> anyhow::Result<()> {
        browser
            .execute(
                &format!(
                    "window.dispatchEvent(new KeyboardEvent('{kind}', {{code: '{code}', key: '{code}', repeat: {repeat}}}));"
                ),
                vec![],
            )
            .await?;
        Ok(())
    }

    /// Waits for telemetry whose deadman says `held`, and returns its heartbeat number.
    async fn server_deadman(
        server: &SurgmoeServer,
        token: &str,
        held: bool,
    ) -> anyhow::Result<u64> {
        let deadline = Instant::now() + UI_TIMEOUT;
        loop {
            let t = telemetry(server, token).await?;
            let deadman = &t["safety"]["deadman"];
            if deadman["held"] == held && deadman["fresh"] == true {
                return Ok(deadman["last_seq"].as_u64().unwrap_or(0));
            }
            ensure!(Instant::now() < deadline, "the server's deadman: {deadman}");
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    }

    #[tokio::test]
    async fn a_foot_switch_key_set_at_the_console_holds_the_deadman_with_the_keys_repeat_rules()
    -> anyhow::Result<()> {
        let users = TestUsers::create()?;
        let server = SurgmoeServer::start_sim(&users, &[]).await?;
        let driver = ChromeDriver::start().await?;
        let profile = tempfile::tempdir()?;
        let browser = driver.browser(profile.path()).await?;
        let outcome = async {
            sign_in(&browser, &server.url, &users.operator).await?;
            deadman_owner(&browser, "this_console").await?;
            // Set: the next key the switch types (F13 here) is the foot switch's.
            browser
                .find(Locator::Css("#foot-switch-set"))
                .await?
                .click()
                .await?;
            key_code(&browser, "keydown", "F13", false).await?;
            key_code(&browser, "keyup", "F13", false).await?;
            let shown = browser
                .find(Locator::Css("#foot-switch-key"))
                .await?
                .text()
                .await?;
            ensure!(shown.contains("F13"), "{shown}");
            server_deadman(&server, &users.viewer, false).await?;
            // Down: held at the server; up: released.
            key_code(&browser, "keydown", "F13", false).await?;
            server_deadman(&server, &users.viewer, true).await?;
            key_code(&browser, "keyup", "F13", false).await?;
            server_deadman(&server, &users.viewer, false).await?;
            // Down, then the window loses focus: released; the OS's repeat and a fresh keydown
            // without a keyup never press again (checked over 20 more heartbeats).
            key_code(&browser, "keydown", "F13", false).await?;
            server_deadman(&server, &users.viewer, true).await?;
            browser
                .execute("window.dispatchEvent(new Event('blur'));", vec![])
                .await?;
            let from = server_deadman(&server, &users.viewer, false).await?;
            key_code(&browser, "keydown", "F13", true).await?;
            key_code(&browser, "keydown", "F13", false).await?;
            let deadline = Instant::now() + UI_TIMEOUT;
            loop {
                let t = telemetry(&server, &users.viewer).await?;
                let deadman = &t["safety"]["deadman"];
                ensure!(
                    deadman["held"] == false,
                    "pressed without a keyup: {deadman}"
                );
                if deadman["last_seq"].as_u64().unwrap_or(0) >= from + 20 {
                    break;
                }
                ensure!(Instant::now() < deadline, "heartbeats stopped: {deadman}");
                tokio::time::sleep(Duration::from_millis(50)).await;
            }
            key_code(&browser, "keyup", "F13", false).await?;
            key_code(&browser, "keydown", "F13", false).await?;
            server_deadman(&server, &users.viewer, true).await?;
            key_code(&browser, "keyup", "F13", false).await?;
            // The setting stays with this console.
            browser.refresh().await?;
            let shown = browser
                .wait()
                .at_most(UI_TIMEOUT)
                .for_element(Locator::Css("#foot-switch-key"))
                .await?
                .text()
                .await?;
            ensure!(shown.contains("F13"), "after a reload: {shown}");
            anyhow::Ok(())
        }
        .await
        .context("foot switch");
        browser.close().await?;
        outcome
    }

    #[tokio::test]
    async fn a_revoked_token_says_why_the_stream_is_refused_instead_of_reconnecting_forever()
    -> anyhow::Result<()> {
        let users = TestUsers::create()?;
        let server = SurgmoeServer::start_sim(&users, &[]).await?;
        let driver = ChromeDriver::start().await?;
        let profile = tempfile::tempdir()?;
        let browser = driver.browser(profile.path()).await?;
        let outcome = async {
            sign_in(&browser, &server.at("supervise"), &users.viewer).await?;
            let connection = || async {
                browser
                    .find(Locator::Css("#status-connection"))
                    .await?
                    .text()
                    .await
                    .map_err(anyhow::Error::from)
            };
            let deadline = Instant::now() + UI_TIMEOUT;
            while !connection().await?.starts_with("stream connected") {
                ensure!(Instant::now() < deadline, "the stream never connected");
                tokio::time::sleep(Duration::from_millis(100)).await;
            }
            // The viewer is removed on the running server: its stream is closed, and the
            // reconnect is refused (401); the page asks why and says so.
            let removed = std::process::Command::new(surgmoe_e2e::surgmoe_binary()?)
                .args(["users", "remove", "vic", "--config"])
                .arg(&users.config)
                .output()?;
            ensure!(removed.status.success(), "users remove");
            let deadline = Instant::now() + UI_TIMEOUT;
            loop {
                let text = connection().await?;
                if text.contains("refused this console's token") {
                    break;
                }
                ensure!(
                    Instant::now() < deadline,
                    "the page does not say why: {text}"
                );
                tokio::time::sleep(Duration::from_millis(100)).await;
            }
            anyhow::Ok(())
        }
        .await;
        browser.close().await?;
        outcome
    }

    /// axe-core on the page as it is: no serious or critical violation.
    async fn accessible(browser: &Client, page: &str) -> anyhow::Result<()> {
        let violations = surgmoe_e2e::accessibility_violations(browser).await?;
        ensure!(
            violations.is_empty(),
            "{page}: {} serious or critical accessibility violations:\n{}",
            violations.len(),
            violations.join("\n")
        );
        Ok(())
    }

    /// The text of `css`, or `None` while the page has no such element.
    async fn text_of(browser: &Client, css: &str) -> anyhow::Result<Option<String>> {
        match browser.find(Locator::Css(css)).await {
            Ok(element) => match element.text().await {
                Ok(text) => Ok(Some(text)),
                // Removed between the find and the read.
                Err(e) if e.is_stale_element_reference() => Ok(None),
                Err(e) => Err(e.into()),
            },
            Err(e) if e.is_no_such_element() => Ok(None),
            Err(e) => Err(e.into()),
        }
    }

    /// Waits until `check` holds for the text of `css` (`None`: absent).
    async fn wait_text(
        browser: &Client,
        css: &str,
        what: &str,
        check: impl Fn(Option<&str>) -> bool,
    ) -> anyhow::Result<()> {
        let deadline = Instant::now() + UI_TIMEOUT;
        loop {
            let text = text_of(browser, css).await?;
            if check(text.as_deref()) {
                return Ok(());
            }
            ensure!(Instant::now() < deadline, "{what}: {css} is {text:?}");
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
    }

    /// Presses the deadman and holds it, as the operator would, until the roll-out faults, then
    /// lets go: a late heartbeat's hold is pressed afresh, and Retract (a gated phase) is
    /// approved when the supervisor asks. On a loaded machine the approach can take a minute.
    async fn hold_until_faulted(operator: &Client) -> anyhow::Result<()> {
        press_to_run(operator).await?;
        let deadline = Instant::now() + UI_TIMEOUT * 4;
        loop {
            let shown = shown_state(operator).await?;
            if shown.eq_ignore_ascii_case("faulted") {
                break;
            }
            ensure!(
                Instant::now() < deadline,
                "the roll-out never faulted: {shown}"
            );
            if shown.eq_ignore_ascii_case("held") {
                release(operator).await?;
                tokio::time::sleep(Duration::from_millis(300)).await;
                press(operator).await?;
            } else if shown.eq_ignore_ascii_case("awaiting approval") {
                release(operator).await?;
                hold_approve(operator, Duration::from_millis(1300)).await?;
                tokio::time::sleep(Duration::from_millis(300)).await;
                press(operator).await?;
            }
            tokio::time::sleep(Duration::from_millis(200)).await;
        }
        release(operator).await
    }

    #[tokio::test]
    async fn a_fault_is_a_banner_until_acknowledged_with_a_reason_which_every_console_sees()
    -> anyhow::Result<()> {
        let users = TestUsers::create()?;
        // A tissue-tension limit of 0.01 N faults the roll-out as soon as the expert's grasp
        // pulls (3 cycles over the limit): a real supervisor fault, on demand. The stall limits
        // are relaxed as in the other roll-out tests (2 busy cores).
        let server = SurgmoeServer::start_sim(
            &users,
            &[
                "--max-tool-force-n",
                "0.01",
                "--camera-stall-ms",
                "1000",
                "--inference-stall-ms",
                "2000",
            ],
        )
        .await?;
        let driver = ChromeDriver::start().await?;
        let (operator_profile, supervisor_profile) = (tempfile::tempdir()?, tempfile::tempdir()?);
        let operator = driver.browser(operator_profile.path()).await?;
        let supervisor = driver.browser(supervisor_profile.path()).await?;
        let outcome = async {
            sign_in(&operator, &server.url, &users.operator).await?;
            sign_in(&supervisor, &server.at("supervise"), &users.supervisor).await?;
            shows_state(&operator, "no roll-out").await?;
            operator
                .find(Locator::Css("#create-rollout"))
                .await?
                .click()
                .await?;
            shows_state(&operator, "awaiting approval").await?;
            // Where the deadman is: a fault, its banner, the reason's field and notices must not move it.
            let (deadman_at, _) = rect(&operator, "#deadman").await?;
            hold_approve(&operator, Duration::from_millis(1300)).await?;
            shows_state(&operator, "held").await?;
            tokio::time::sleep(Duration::from_millis(300)).await;
            hold_until_faulted(&operator).await?;
            for browser in [&operator, &supervisor] {
                wait_text(browser, "#banner", "the fault's banner", |t| {
                    t.is_some_and(|t| t.contains("FAULT") && t.contains("tension"))
                })
                .await?;
                let kind = browser
                    .find(Locator::Css("#banner"))
                    .await?
                    .attr("data-kind")
                    .await?;
                ensure!(kind.as_deref() == Some("fault"), "{kind:?}");
            }
            screenshots(&operator, "console-fault").await?;
            accessible(&operator, "operator, a fault's banner").await?;
            let (now, _) = rect(&operator, "#deadman").await?;
            ensure!(now[..2] == deadman_at[..2], "the fault moved the deadman: {deadman_at:?} → {now:?}");

            // Until acknowledged with a reason, nothing starts: the button needs the reason,
            // and the server refuses a new roll-out.
            let acknowledge = operator.find(Locator::Css("#acknowledge-fault")).await?;
            ensure!(
                acknowledge.attr("disabled").await?.is_some(),
                "Acknowledge is enabled with no reason typed"
            );
            let refused = reqwest::Client::new()
                .post(server.at("api/rollouts"))
                .bearer_auth(&users.operator)
                .json(&serde_json::json!({"source":"sim"}))
                .send()
                .await?;
            ensure!(refused.status() == 409, "{}", refused.status());

            // Errors reach the screen, each with its own dismiss: the console's own New roll-out
            // is refused (a request notice), an abort finds nothing live (an abort notice);
            // dismissing the first leaves the second.
            operator
                .find(Locator::Css("#create-rollout"))
                .await?
                .click()
                .await?;
            wait_text(
                &operator,
                ".notice[data-source='request'] span",
                "the refused request's notice",
                |t| t.is_some_and(|t| t.contains("acknowledge")),
            )
            .await?;
            operator
                .execute(
                    "document.body.dispatchEvent(new KeyboardEvent('keydown', {key: 'Escape', code: 'Escape', bubbles: true}));",
                    vec![],
                )
                .await?;
            wait_text(
                &operator,
                ".notice[data-source='abort'] span",
                "the abort's answer",
                |t| t.is_some_and(|t| t.starts_with("nothing to abort") && t.contains("faulted")),
            )
            .await?;
            screenshots(&operator, "console-notices").await?;
            operator
                .find(Locator::Css(".notice[data-source='request'] button.dismiss"))
                .await?
                .click()
                .await?;
            wait_text(
                &operator,
                ".notice[data-source='request']",
                "the dismissed notice",
                |t| t.is_none(),
            )
            .await?;
            ensure!(
                text_of(&operator, ".notice[data-source='abort'] span")
                    .await?
                    .is_some(),
                "dismissing one notice cleared another"
            );
            let (now, _) = rect(&operator, "#deadman").await?;
            ensure!(now[..2] == deadman_at[..2], "a notice moved the deadman: {deadman_at:?} → {now:?}");
            let reason = "stall limit set for this test, policy checked";
            operator
                .find(Locator::Css("#acknowledge-reason"))
                .await?
                .send_keys(reason)
                .await?;
            ensure!(
                acknowledge.attr("disabled").await?.is_none(),
                "Acknowledge stays disabled with a reason typed"
            );
            acknowledge.click().await?;

            // Both consoles: the banner ends and they say who acknowledged it and why.
            for browser in [&operator, &supervisor] {
                wait_text(browser, "#banner", "the banner after the acknowledge", |t| {
                    t.is_none()
                })
                .await?;
                wait_text(
                    browser,
                    "#fault-acknowledged",
                    "the acknowledgement",
                    |t| t.is_some_and(|t| t.contains("olivia") && t.contains(reason)),
                )
                .await?;
            }
            ensure!(
                text_of(&operator, "#acknowledge-reason").await?.is_none(),
                "the reason field is gone once acknowledged"
            );
            let (now, _) = rect(&operator, "#deadman").await?;
            ensure!(now[..2] == deadman_at[..2], "the acknowledgement moved the deadman: {deadman_at:?} → {now:?}");
            let rows = surgmoe_e2e::audit_rows(&users)?;
            ensure!(
                rows.iter().any(|row| row["code"] == "fault_acknowledged"
                    && row["detail"].as_str().is_some_and(|d| d.contains(reason))),
                "the acknowledge and its reason are on the record"
            );
            let created = reqwest::Client::new()
                .post(server.at("api/rollouts"))
                .bearer_auth(&users.operator)
                .json(&serde_json::json!({"source":"sim"}))
                .send()
                .await?;
            ensure!(created.status() == 201, "{}", created.status());

            // Stop ends it normally: completed, and the record says who stopped it.
            shows_state(&operator, "awaiting approval").await?;
            operator
                .find(Locator::Css("#stop-rollout"))
                .await?
                .click()
                .await?;
            shows_state(&operator, "completed").await?;
            ensure!(
                text_of(&operator, "#banner").await?.is_none(),
                "a normal stop is not a banner"
            );
            anyhow::Ok(())
        }
        .await
        .context("fault banner and acknowledge");
        operator.close().await?;
        supervisor.close().await?;
        outcome
    }

    #[tokio::test]
    async fn a_protective_stop_of_the_arm_is_a_stop_banner_on_every_console_until_acknowledged()
    -> anyhow::Result<()> {
        let users = TestUsers::create()?;
        // The phantom arm's safety force limit at 0.1 N trips its protective stop as soon as the
        // expert's grasp pulls, well below the supervisor's 3 N tissue limit: the arm, not the
        // supervisor, stops first, as a UR5e's safety system would.
        let server = SurgmoeServer::start_sim(
            &users,
            &[
                "--sim-safety-force-n",
                "0.1",
                "--camera-stall-ms",
                "1000",
                "--inference-stall-ms",
                "2000",
            ],
        )
        .await?;
        let driver = ChromeDriver::start().await?;
        let (operator_profile, supervisor_profile) = (tempfile::tempdir()?, tempfile::tempdir()?);
        let operator = driver.browser(operator_profile.path()).await?;
        let supervisor = driver.browser(supervisor_profile.path()).await?;
        let outcome = async {
            sign_in(&operator, &server.url, &users.operator).await?;
            sign_in(&supervisor, &server.at("supervise"), &users.supervisor).await?;
            shows_state(&operator, "no roll-out").await?;
            operator
                .find(Locator::Css("#create-rollout"))
                .await?
                .click()
                .await?;
            shows_state(&operator, "awaiting approval").await?;
            hold_approve(&operator, Duration::from_millis(1300)).await?;
            shows_state(&operator, "held").await?;
            tokio::time::sleep(Duration::from_millis(300)).await;
            hold_until_faulted(&operator).await?;
            // Every console: the stop's banner (the gravest first: the arm's stop before the
            // roll-out's fault), in capitals, with what to do.
            for browser in [&operator, &supervisor] {
                wait_text(browser, "#banner", "the protective stop's banner", |t| {
                    t.is_some_and(|t| t.contains("PROTECTIVE STOP"))
                })
                .await?;
                let banner = text_of(browser, "#banner").await?.unwrap_or_default();
                ensure!(
                    banner.contains("acknowledge"),
                    "the banner says what to do: {banner}"
                );
                let kind = browser
                    .find(Locator::Css("#banner"))
                    .await?
                    .attr("data-kind")
                    .await?;
                ensure!(kind.as_deref() == Some("stop"), "{kind:?}");
            }
            screenshots(&operator, "console-protective-stop").await?;
            accessible(&operator, "operator, a protective stop's banner").await?;
            let telemetry = telemetry(&server, &users.operator).await?;
            ensure!(
                telemetry.to_string().contains("protective"),
                "the server reports the stop: {telemetry}"
            );
            let refused = reqwest::Client::new()
                .post(server.at("api/rollouts"))
                .bearer_auth(&users.operator)
                .json(&serde_json::json!({"source":"sim"}))
                .send()
                .await?;
            ensure!(refused.status() == 409, "{}", refused.status());

            // Acknowledged with a reason: the stop is unlocked, the banner goes on both consoles,
            // and a new roll-out may start.
            let reason = "safety force limit set low for this test";
            operator
                .find(Locator::Css("#acknowledge-reason"))
                .await?
                .send_keys(reason)
                .await?;
            operator
                .find(Locator::Css("#acknowledge-fault"))
                .await?
                .click()
                .await?;
            for browser in [&operator, &supervisor] {
                wait_text(
                    browser,
                    "#banner",
                    "the banner after the acknowledge",
                    |t| t.is_none(),
                )
                .await?;
            }
            surgmoe_e2e::wait_for_audit(&users, "the acknowledge and its reason", |row| {
                row["code"] == "fault_acknowledged"
                    && row["detail"].as_str().is_some_and(|d| d.contains(reason))
            })
            .await?;
            let created = reqwest::Client::new()
                .post(server.at("api/rollouts"))
                .bearer_auth(&users.operator)
                .json(&serde_json::json!({"source":"sim"}))
                .send()
                .await?;
            ensure!(created.status() == 201, "{}", created.status());
            anyhow::Ok(())
        }
        .await
        .context("protective stop banner and acknowledge");
        operator.close().await?;
        supervisor.close().await?;
        outcome
    }

    #[tokio::test]
    async fn a_picture_that_stops_while_telemetry_flows_is_flagged_frozen_not_redrawn_and_clears_when_it_moves()
    -> anyhow::Result<()> {
        let users = TestUsers::create()?;
        // The stall limits relaxed as in the other roll-out tests (2 busy cores).
        let server = SurgmoeServer::start_sim(
            &users,
            &["--camera-stall-ms", "1000", "--inference-stall-ms", "2000"],
        )
        .await?;
        // The console talks to the server through a proxy that can stop the frames alone.
        let proxy = surgmoe_e2e::FreezingProxy::start(&server).await?;
        let driver = ChromeDriver::start().await?;
        let profile = tempfile::tempdir()?;
        let browser = driver.browser(profile.path()).await?;
        let outcome = async {
            let created = reqwest::Client::new()
                .post(server.at("api/rollouts"))
                .bearer_auth(&users.operator)
                .json(&serde_json::json!({"source":"sim"}))
                .send()
                .await?;
            ensure!(created.status() == 201, "{}", created.status());
            sign_in(&browser, &proxy.url, &users.operator).await?;
            shows_state(&browser, "awaiting approval").await?;
            let deadline = Instant::now() + UI_TIMEOUT;
            loop {
                let width = browser
                    .execute("return document.getElementById('stereo').width;", vec![])
                    .await?;
                if width.as_u64() == Some(512) {
                    break;
                }
                ensure!(Instant::now() < deadline, "the stereo canvas is {width}");
                tokio::time::sleep(Duration::from_millis(100)).await;
            }
            ensure!(
                text_of(&browser, "#frozen-banner").await?.is_none(),
                "a live picture is flagged frozen"
            );

            // Frames stop; telemetry goes on (the state stays shown, nothing reads stale).
            proxy.set_frozen(true);
            wait_text(&browser, "#frozen-banner", "the frozen banner", |t| {
                t.is_some_and(|t| t.contains("FROZEN IMAGE") && t.contains("no new frame"))
            })
            .await?;
            ensure!(proxy.dropped() > 0, "no frame was held back");
            ensure!(
                shown_state(&browser)
                    .await?
                    .eq_ignore_ascii_case("awaiting approval"),
                "telemetry still flows"
            );
            // Nothing new to show: the picture is not redrawn (telemetry still arrives).
            let draws = async || -> anyhow::Result<u64> {
                Ok(browser
                    .find(Locator::Css("#stereo"))
                    .await?
                    .attr("data-draws")
                    .await?
                    .unwrap_or_default()
                    .parse()?)
            };
            let before = draws().await?;
            tokio::time::sleep(Duration::from_secs(1)).await;
            let after = draws().await?;
            ensure!(
                after == before,
                "a frozen picture was redrawn {} times in 1 s",
                after - before
            );
            screenshots(&browser, "console-frozen").await?;

            // Frames again: the flag clears by itself, and the picture is drawn again.
            proxy.set_frozen(false);
            wait_text(
                &browser,
                "#frozen-banner",
                "the banner after frames return",
                |t| t.is_none(),
            )
            .await?;
            ensure!(draws().await? > after, "new frames were not drawn");
            anyhow::Ok(())
        }
        .await
        .context("frozen picture");
        browser.close().await?;
        outcome
    }

    #[tokio::test]
    async fn a_bad_token_is_refused_a_viewer_only_watches_the_veil_covers_stale_telemetry_and_sign_out_forgets()
    -> anyhow::Result<()> {
        let users = TestUsers::create()?;
        let server = SurgmoeServer::start_sim(&users, &[]).await?;
        let driver = ChromeDriver::start().await?;
        let profile = tempfile::tempdir()?;
        let browser = driver.browser(profile.path()).await?;
        let pid = server.pid().context("the server's pid")?.to_string();
        let signal = |name: &str| {
            std::process::Command::new("kill")
                .args([name, pid.as_str()])
                .status()
                .map_err(anyhow::Error::from)
                .and_then(|s| {
                    ensure!(s.success(), "kill {name} {pid}");
                    Ok(())
                })
        };
        let outcome = async {
            // A token the server does not know: refused, said so, still signed out.
            browser.goto(&server.url).await?;
            browser
                .wait()
                .at_most(UI_TIMEOUT)
                .for_element(Locator::Css("#token-input"))
                .await?
                .send_keys("smt_vic_not-a-real-secret")
                .await?;
            browser
                .find(Locator::Css("#token-submit"))
                .await?
                .click()
                .await?;
            wait_text(&browser, "#sign-in .notice", "the refusal", |t| t.is_some()).await?;
            ensure!(
                browser.find(Locator::Css("#token-input")).await.is_ok(),
                "a bad token signed in"
            );

            // A viewer on the operator page watches: no control at all.
            sign_in(&browser, &server.url, &users.viewer).await?;
            shows_state(&browser, "no roll-out").await?;
            for absent in ["#approve", "#deadman", "#create-rollout", "#abort"] {
                match browser.find(Locator::Css(absent)).await {
                    Err(e) if e.is_no_such_element() => {}
                    Err(e) => return Err(e.into()),
                    Ok(_) => anyhow::bail!("a viewer has {absent}"),
                }
            }
            // Anaglyph: one eye's width on the canvas (both eyes merged); the eyes are the
            // display view's 256x192.
            let width = async || -> anyhow::Result<u64> {
                browser
                    .execute("return document.getElementById('stereo').width;", vec![])
                    .await?
                    .as_u64()
                    .context("the canvas width")
            };
            let deadline = Instant::now() + UI_TIMEOUT;
            while width().await? != 512 {
                ensure!(
                    Instant::now() < deadline,
                    "side by side: {}",
                    width().await?
                );
                tokio::time::sleep(Duration::from_millis(100)).await;
            }
            browser
                .find(Locator::XPath("//button[text()='Anaglyph']"))
                .await?
                .click()
                .await?;
            let deadline = Instant::now() + UI_TIMEOUT;
            while width().await? != 256 {
                ensure!(Instant::now() < deadline, "anaglyph: {}", width().await?);
                tokio::time::sleep(Duration::from_millis(100)).await;
            }

            // The server stops answering (SIGSTOP): the veil and the stale banner; back
            // (SIGCONT): they go.
            let draws = async || -> anyhow::Result<u64> {
                Ok(browser
                    .find(Locator::Css("#stereo"))
                    .await?
                    .attr("data-draws")
                    .await?
                    .unwrap_or_default()
                    .parse()?)
            };
            signal("-STOP")?;
            // Frames stop with the server: past its last ones, a redraw can only be the veil.
            tokio::time::sleep(Duration::from_millis(250)).await;
            let before_veil = draws().await;
            let stale = wait_text(&browser, "#stale-banner", "the stale banner", |t| {
                t.is_some_and(|t| t.contains("Not live"))
            })
            .await;
            tokio::time::sleep(Duration::from_millis(200)).await;
            let veiled = draws().await;
            screenshots_checked(&browser, "console-stale").await?;
            signal("-CONT")?;
            stale?;
            let (before_veil, veiled) = (before_veil?, veiled?);
            ensure!(
                veiled > before_veil,
                "the picture was not redrawn with the veil ({before_veil} → {veiled} draws)"
            );
            wait_text(&browser, "#stale-banner", "the banner after SIGCONT", |t| {
                t.is_none()
            })
            .await?;

            // Sign out forgets the token: a reload asks for one.
            browser
                .find(Locator::XPath("//button[text()='sign out']"))
                .await?
                .click()
                .await?;
            browser
                .wait()
                .at_most(UI_TIMEOUT)
                .for_element(Locator::Css("#token-input"))
                .await?;
            browser.refresh().await?;
            browser
                .wait()
                .at_most(UI_TIMEOUT)
                .for_element(Locator::Css("#token-input"))
                .await?;
            tokio::time::sleep(Duration::from_millis(500)).await;
            ensure!(
                browser.find(Locator::Css("#rollout-state")).await.is_err(),
                "signed in again after a sign-out and a reload"
            );
            anyhow::Ok(())
        }
        .await
        .context("viewer, bad token, stale, sign out");
        // Never leave the server stopped.
        let _ = signal("-CONT");
        browser.close().await?;
        outcome
    }

    /// The stereo canvas's mean colour and spread of grey (a decoded picture, not a blank or a
    /// garbled one).
    async fn canvas_picture(browser: &Client) -> anyhow::Result<([f64; 3], f64)> {
        let value = browser
            .execute(
                "const c = document.getElementById('stereo');
                 const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
                 let sum = [0, 0, 0], sq = 0, n = 0;
                 for (let i = 0; i < d.length; i += 16) {
                     sum[0] += d[i]; sum[1] += d[i + 1]; sum[2] += d[i + 2];
                     const g = (d[i] + d[i + 1] + d[i + 2]) / 3; sq += g * g; n++;
                 }
                 const mean = sum.map(v => v / n);
                 const grey = (mean[0] + mean[1] + mean[2]) / 3;
                 return [mean, Math.sqrt(Math.max(sq / n - grey * grey, 0))];",
                vec![],
            )
            .await?;
        let (mean, spread): ([f64; 3], f64) = serde_json::from_value(value)?;
        Ok((mean, spread))
    }

    async fn picture_attr(browser: &Client, name: &str) -> anyhow::Result<String> {
        Ok(browser
            .wait()
            .at_most(UI_TIMEOUT)
            .for_element(Locator::Css("#status-picture"))
            .await?
            .attr(name)
            .await?
            .unwrap_or_default())
    }

    /// Waits until the page shows `video` pictures at a few frames a second, on a 512-wide
    /// canvas (the 256x192 display view side by side).
    async fn shows_picture(browser: &Client, video: &str) -> anyhow::Result<()> {
        let deadline = Instant::now() + UI_TIMEOUT;
        loop {
            let shown = picture_attr(browser, "data-video").await?;
            let fps = browser
                .find(Locator::Css("#status-client"))
                .await?
                .attr("data-fps")
                .await?
                .and_then(|f| f.parse::<u64>().ok())
                .unwrap_or(0);
            let width = browser
                .execute("return document.getElementById('stereo').width;", vec![])
                .await?;
            // H.264 pictures decoded and drawn on this socket, not bytes arriving.
            let decoded = video != "h264"
                || picture_attr(browser, "data-shown")
                    .await?
                    .parse::<u64>()
                    .is_ok_and(|n| n >= 10);
            if shown == video && fps >= 3 && width.as_u64() == Some(512) && decoded {
                return Ok(());
            }
            ensure!(
                Instant::now() < deadline,
                "the page shows {shown:?} at {fps} fps on a {width}-wide canvas, not {video}"
            );
            tokio::time::sleep(Duration::from_millis(200)).await;
        }
    }

    #[tokio::test]
    async fn a_console_chooses_h264_under_a_cap_decodes_it_in_the_browser_and_remembers_it()
    -> anyhow::Result<()> {
        let users = TestUsers::create()?;
        let server = SurgmoeServer::start_sim(&users, &[]).await?;
        let health: Value = reqwest::get(server.at("api/health")).await?.json().await?;
        if !health["video_codecs"].to_string().contains("h264") {
            ensure!(
                std::env::var_os("SURGMOE_REQUIRE_H264").is_none(),
                "SURGMOE_REQUIRE_H264 is set but the server offers {health}"
            );
            eprintln!("skipped: the server has no H.264 encoder here");
            return Ok(());
        }
        let driver = ChromeDriver::start().await?;
        let profile = tempfile::tempdir()?;
        let browser = driver.browser(profile.path()).await?;
        let outcome = async {
            sign_in(&browser, &server.at("supervise"), &users.supervisor).await?;
            // JPEG first: every picture whole.
            shows_picture(&browser, "jpeg").await?;
            let (jpeg_mean, jpeg_spread) = canvas_picture(&browser).await?;
            ensure!(jpeg_spread > 5.0, "a flat JPEG picture ({jpeg_spread:.1})");

            // The thin-link choice, as a person picks it from the menu.
            browser
                .wait()
                .at_most(UI_TIMEOUT)
                .for_element(Locator::Css(
                    "#video-choice option[value='3']:not([disabled])",
                ))
                .await?
                .click()
                .await?;
            shows_picture(&browser, "h264").await?;
            let text = browser
                .find(Locator::Css("#status-picture"))
                .await?
                .text()
                .await?;
            ensure!(text.contains("H.264 ≤ 250 kbit/s"), "{text}");
            // The decoded picture is the scene: the same colours as its JPEG, not a blank.
            let (mean, spread) = canvas_picture(&browser).await?;
            ensure!(spread > 5.0, "a flat H.264 picture ({spread:.1})");
            for c in 0..3 {
                ensure!(
                    (mean[c] - jpeg_mean[c]).abs() < 25.0,
                    "channel {c}: H.264 mean {:.0} against JPEG {:.0}",
                    mean[c],
                    jpeg_mean[c]
                );
            }
            // What it costs the link, as the page measures it, stays near the cap.
            tokio::time::sleep(Duration::from_secs(3)).await;
            let kbps: f64 = picture_attr(&browser, "data-kbps").await?.parse()?;
            ensure!(
                kbps > 0.0 && kbps < 250.0 * 1.5,
                "{kbps} kbit/s on a 250 kbit/s stream"
            );
            let decode_ms = picture_attr(&browser, "data-decode-ms").await?;
            ensure!(
                decode_ms.parse::<f64>().is_ok_and(|ms| ms >= 0.0),
                "decode time {decode_ms:?}"
            );
            let dir = repo_root().join("target/e2e-screenshots");
            std::fs::create_dir_all(&dir)?;
            browser.set_window_size(1920, 1080).await?;
            tokio::time::sleep(Duration::from_millis(400)).await;
            std::fs::write(
                dir.join("supervise-h264-1920x1080.png"),
                browser.screenshot().await?,
            )?;

            // The browser remembers the choice: a reload asks for H.264 again.
            browser.refresh().await?;
            shows_picture(&browser, "h264").await?;
            let value = browser
                .execute(
                    "return document.getElementById('video-choice').value;",
                    vec![],
                )
                .await?;
            ensure!(value == "3", "the menu shows choice {value}");
            // And back to JPEG.
            browser
                .find(Locator::Css("#video-choice option[value='0']"))
                .await?
                .click()
                .await?;
            shows_picture(&browser, "jpeg").await?;
            anyhow::Ok(())
        }
        .await
        .context("H.264 in the console");
        browser.close().await?;
        outcome
    }

    #[tokio::test]
    async fn a_remembered_h264_choice_falls_back_to_jpeg_on_a_server_that_streams_only_jpeg()
    -> anyhow::Result<()> {
        let users = TestUsers::create()?;
        let server = SurgmoeServer::start_sim(&users, &["--stream-h264", "off"]).await?;
        let health: Value = reqwest::get(server.at("api/health")).await?.json().await?;
        ensure!(
            health["video_codecs"] == serde_json::json!(["jpeg"]),
            "{health}"
        );
        // The server refuses H.264 before the upgrade, and says why.
        let mut request = server
            .ws_url("ws/stream?video=h264&max_kbps=1000")
            .into_client_request()?;
        request.headers_mut().insert(
            "authorization",
            HeaderValue::from_str(&format!("Bearer {}", users.viewer))?,
        );
        match tokio_tungstenite::connect_async(request).await {
            Err(tokio_tungstenite::tungstenite::Error::Http(response)) => {
                ensure!(response.status() == 501, "{}", response.status());
                let body = String::from_utf8_lossy(response.body().as_deref().unwrap_or_default())
                    .into_owned();
                ensure!(body.contains("--stream-h264 off"), "{body}");
            }
            other => anyhow::bail!(
                "H.264 on a JPEG-only server: {:?}",
                other.map(|_| "accepted")
            ),
        }
        let driver = ChromeDriver::start().await?;
        let profile = tempfile::tempdir()?;
        let browser = driver.browser(profile.path()).await?;
        let outcome = async {
            // This browser chose H.264 on another server.
            browser.goto(&server.url).await?;
            browser
                .execute(
                    "localStorage.setItem('surgmoe.video', 'video=h264&max_kbps=1000');",
                    vec![],
                )
                .await?;
            sign_in(&browser, &server.at("supervise"), &users.supervisor).await?;
            shows_picture(&browser, "jpeg").await?;
            let menu = browser
                .execute(
                    "const s = document.getElementById('video-choice');
                     return [s.value, [...s.options].filter(o => o.disabled).length,
                             s.parentElement.title];",
                    vec![],
                )
                .await?;
            ensure!(menu[0] == "0", "the menu shows {menu}");
            ensure!(
                menu[1] == 3,
                "the H.264 choices are not all disabled: {menu}"
            );
            ensure!(
                menu[2].as_str().is_some_and(|t| t.contains("not offered")),
                "the menu does not say why: {menu}"
            );
            // Still remembered, for the servers that serve it.
            let stored = browser
                .execute("return localStorage.getItem('surgmoe.video');", vec![])
                .await?;
            ensure!(stored == "video=h264&max_kbps=1000", "remembered {stored}");
            anyhow::Ok(())
        }
        .await
        .context("H.264 refused");
        browser.close().await?;
        outcome
    }

    #[tokio::test]
    async fn supervise_has_no_approve_or_deadman_and_its_abort_ends_the_roll_out()
    -> anyhow::Result<()> {
        let users = TestUsers::create()?;
        let server = SurgmoeServer::start_sim(&users, &[]).await?;
        let driver = ChromeDriver::start().await?;
        let profile = tempfile::tempdir()?;
        let browser = driver.browser(profile.path()).await?;
        let outcome = async {
            let created = reqwest::Client::new()
                .post(server.at("api/rollouts"))
                .bearer_auth(&users.operator)
                .json(&serde_json::json!({"source":"sim"}))
                .send()
                .await?;
            ensure!(created.status() == 201, "{}", created.status());
            sign_in(&browser, &server.at("supervise"), &users.supervisor).await?;
            shows_state(&browser, "awaiting approval").await?;
            for absent in ["#approve", "#deadman", "#create-rollout"] {
                ensure!(
                    browser.find(Locator::Css(absent)).await.is_err(),
                    "{absent} is on the supervision page"
                );
            }
            // The stream draws: wait until the canvas has the frames' size.
            let deadline = Instant::now() + UI_TIMEOUT;
            loop {
                let width = browser
                    .execute("return document.getElementById('stereo').width;", vec![])
                    .await?;
                if width.as_u64() == Some(512) {
                    break;
                }
                ensure!(Instant::now() < deadline, "the stereo canvas is {width}");
                tokio::time::sleep(Duration::from_millis(100)).await;
            }
            screenshots_checked(&browser, "supervise").await?;
            accessible(&browser, "supervise").await?;
            // Abort is fixed and the largest control here too.
            abort_is_fixed_and_largest(&browser, (1920, 1080)).await?;
            abort_is_fixed_and_largest(&browser, (1280, 800)).await?;
            browser.find(Locator::Css("#abort")).await?.click().await?;
            shows_state(&browser, "aborted").await?;
            let status = reqwest::Client::new()
                .get(server.at("api/rollouts/r-000001"))
                .bearer_auth(&users.viewer)
                .send()
                .await?
                .json::<Value>()
                .await?;
            ensure!(status["state"] == "aborted", "{status}");
            anyhow::Ok(())
        }
        .await
        .context("supervise");
        browser.close().await?;
        outcome
    }
}

/// The review worker's module (the wasm-release build the page ships) gives PhaseNet's native
/// probabilities, on hashed weights and images (tolerance 1e-4).
#[tokio::test]
async fn phasenet_in_the_browser_matches_native() -> anyhow::Result<()> {
    use candle_core::{Device, Tensor};
    use surgmoe_models::hashinit::{hash_tensor, hash_uniform};
    use surgmoe_models::params::Builder;
    use surgmoe_models::phasenet::{PhaseNet, PhaseNetConfig};

    let config = PhaseNetConfig::default();
    let (_, shapes) = PhaseNet::init(&config, 0, &Device::Cpu)?;
    let tensors: std::collections::HashMap<String, Tensor> = shapes
        .tensors()
        .into_iter()
        .map(|(name, t)| {
            let values = hash_tensor(&name, t.dims());
            Ok((name, Tensor::from_vec(values, t.dims(), &Device::Cpu)?))
        })
        .collect::<anyhow::Result<_>>()?;
    let dir = tempfile::tempdir()?;
    let weights_path = dir.path().join("phasenet.safetensors");
    candle_core::safetensors::save(&tensors, &weights_path)?;
    let mut builder = Builder::load(tensors, &Device::Cpu);
    let net = PhaseNet::build(&config, &mut builder)?;
    builder.finish().map_err(|p| anyhow::anyhow!("{p:?}"))?;
    let (w, h) = (128u32, 96u32);
    let image = |name: &str| {
        let u = hash_uniform(name, (w * h * 3) as usize);
        image::RgbImage::from_fn(w, h, |x, y| {
            let i = ((y * w + x) * 3) as usize;
            image::Rgb([
                (u[i] * 255.0) as u8,
                (u[i + 1] * 255.0) as u8,
                (u[i + 2] * 255.0) as u8,
            ])
        })
    };
    let (left, right) = (image("left.0"), image("right.0"));
    let native = net.predict(&left, &right)?;
    let hex = |bytes: &[u8]| bytes.iter().map(|b| format!("{b:02x}")).collect::<String>();
    let rgba = |img: &image::RgbImage| -> Vec<u8> {
        img.pixels().flat_map(|p| [p[0], p[1], p[2], 255]).collect()
    };
    let args = vec![
        serde_json::json!(hex(serde_json::to_string(&config)?.as_bytes())),
        serde_json::json!(hex(&std::fs::read(&weights_path)?)),
        serde_json::json!(hex(&rgba(&left))),
        serde_json::json!(hex(&rgba(&right))),
        serde_json::json!(w),
        serde_json::json!(h),
    ];
    let server = SurgmoeServer::start().await?;
    let driver = ChromeDriver::start().await?;
    let profile = tempfile::tempdir()?;
    let browser = driver.browser(profile.path()).await?;
    let outcome = async {
        browser.goto(&server.url).await?;
        let answer = browser
            .execute_async(
                r#"const [config, weights, left, right, w, h, done] = arguments;
                const bytes = (hex) => Uint8Array.from(hex.match(/../g), (b) => parseInt(b, 16));
                import("/pkg/worker/surgmoe_review_worker.js").then(async (m) => {
                    await m.default();
                    const runner = new m.PhaseNetRunner(bytes(config), bytes(weights));
                    done(Array.from(runner.predict_rgba(bytes(left), bytes(right), w, h)));
                }).catch((e) => done(String(e)));"#,
                args,
            )
            .await?;
        let browser_probs: Vec<f32> = serde_json::from_value(answer.clone())
            .map_err(|_| anyhow::anyhow!("the module answered {answer}"))?;
        anyhow::ensure!(browser_probs.len() == 5, "{answer}");
        let err = native
            .iter()
            .zip(&browser_probs)
            .map(|(a, b)| (a - b).abs())
            .fold(0f32, f32::max);
        anyhow::ensure!(
            err <= 1e-4,
            "native {native:?}, browser {browser_probs:?}: {err}"
        );
        anyhow::Ok(())
    }
    .await;
    browser.close().await?;
    outcome
}
