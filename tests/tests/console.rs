//! The console in a real browser against the real server.

use std::time::Duration;

use fantoccini::Locator;
use surgmoe_e2e::{ChromeDriver, SurgmoeServer, repo_root};
use surgmoe_shared::PROTOCOL_VERSION;
use surgmoe_shared::rest::HealthResponse;

/// Long enough for a cold Chromium to fetch and compile the wasm bundle on 2 busy cores.
const UI_TIMEOUT: Duration = Duration::from_secs(30);

#[tokio::test]
async fn console_shows_the_server_version_and_loses_the_connection_when_the_server_stops()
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
        server.kill().await?;
        browser
            .wait()
            .at_most(UI_TIMEOUT)
            .for_element(Locator::Css("#connection.disconnected"))
            .await?;
        let version = browser.find(Locator::Css("#server-version")).await?;
        assert_eq!(version.text().await?, health.version);
        anyhow::Ok(())
    }
    .await;
    browser.close().await?;
    outcome
}
