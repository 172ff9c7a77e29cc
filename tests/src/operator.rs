//! The operator's hands in the console, for the browser tests and the benches: signing in,
//! reading the roll-out state the page shows, holding Approve and the deadman with the mouse
//! (WebDriver pointer actions, as a person's press reaches the page).

use std::time::{Duration, Instant};

use fantoccini::actions::{InputSource as _, MOUSE_BUTTON_LEFT, MouseActions, PointerAction};
use fantoccini::{Client, Locator};

/// Long enough for a cold Chromium to fetch and compile the wasm bundle on 2 busy cores.
pub const UI_TIMEOUT: Duration = Duration::from_secs(30);

pub async fn sign_in(browser: &Client, url: &str, token: &str) -> anyhow::Result<()> {
    browser.goto(url).await?;
    let input = browser
        .wait()
        .at_most(UI_TIMEOUT)
        .for_element(Locator::Css("#token-input"))
        .await?;
    input.send_keys(token).await?;
    browser
        .find(Locator::Css("#token-submit"))
        .await?
        .click()
        .await?;
    browser
        .wait()
        .at_most(UI_TIMEOUT)
        .for_element(Locator::Css("#rollout-state"))
        .await?;
    Ok(())
}

/// The roll-out state the page shows.
pub async fn shown_state(browser: &Client) -> anyhow::Result<String> {
    Ok(browser
        .find(Locator::Css("#rollout-state"))
        .await?
        .text()
        .await?)
}

/// The status bar's safety field: it names a fault's cause, for whoever reads a failure.
pub async fn shown_safety(browser: &Client) -> String {
    match browser.find(Locator::Css("#status-safety")).await {
        Ok(safety) => safety.text().await.unwrap_or_default(),
        Err(_) => String::new(),
    }
}

/// Waits until the roll-out state the page shows is `text`.
pub async fn shows_state(browser: &Client, text: &str) -> anyhow::Result<()> {
    let deadline = Instant::now() + UI_TIMEOUT;
    loop {
        let shown = shown_state(browser).await?;
        if shown.eq_ignore_ascii_case(text) {
            return Ok(());
        }
        if Instant::now() >= deadline {
            let safety = shown_safety(browser).await;
            anyhow::bail!("the page shows {shown:?}, not {text:?} ({safety})");
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

/// Presses the deadman until the roll-out runs. A starved browser's heartbeat can reach the
/// server late; the supervisor then holds until the deadman is pressed afresh (the deadman
/// rule), so the test, like the operator, releases and presses again. Anything but held or
/// running is an error.
pub async fn press_to_run(browser: &Client) -> anyhow::Result<()> {
    let deadline = Instant::now() + UI_TIMEOUT;
    loop {
        press(browser).await?;
        let pressed = Instant::now();
        let shown = loop {
            let shown = shown_state(browser).await?;
            if shown.eq_ignore_ascii_case("running") {
                return Ok(());
            }
            if !shown.eq_ignore_ascii_case("held") || pressed.elapsed() > Duration::from_secs(2) {
                break shown;
            }
            tokio::time::sleep(Duration::from_millis(100)).await;
        };
        if !shown.eq_ignore_ascii_case("held") || Instant::now() >= deadline {
            let safety = shown_safety(browser).await;
            anyhow::bail!("the page shows {shown:?}, not \"running\" ({safety})");
        }
        release(browser).await?;
        tokio::time::sleep(Duration::from_millis(300)).await;
    }
}

pub async fn press(browser: &Client) -> anyhow::Result<()> {
    let deadman = browser.find(Locator::Css("#deadman")).await?;
    let actions = MouseActions::new("mouse".into())
        .then(PointerAction::MoveToElement {
            element: deadman,
            duration: None,
            x: 0.0,
            y: 0.0,
        })
        .then(PointerAction::Down {
            button: MOUSE_BUTTON_LEFT,
        });
    browser.perform_actions(actions).await?;
    Ok(())
}

/// Holds Approve with the mouse for `hold`, then lets go.
pub async fn hold_approve(browser: &Client, hold: Duration) -> anyhow::Result<()> {
    let approve = browser
        .wait()
        .at_most(UI_TIMEOUT)
        .for_element(Locator::Css("#approve:not([disabled])"))
        .await?;
    let actions = MouseActions::new("mouse".into())
        .then(PointerAction::MoveToElement {
            element: approve,
            duration: None,
            x: 0.0,
            y: 0.0,
        })
        .then(PointerAction::Down {
            button: MOUSE_BUTTON_LEFT,
        })
        .then(PointerAction::Pause { duration: hold })
        .then(PointerAction::Up {
            button: MOUSE_BUTTON_LEFT,
        });
    browser.perform_actions(actions).await?;
    Ok(())
}

pub async fn release(browser: &Client) -> anyhow::Result<()> {
    let actions = MouseActions::new("mouse".into()).then(PointerAction::Up {
        button: MOUSE_BUTTON_LEFT,
    });
    browser.perform_actions(actions).await?;
    Ok(())
}
