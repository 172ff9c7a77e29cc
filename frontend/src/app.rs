//! The console's root component: header with connection indicator and server version.

use std::cell::Cell;
use std::rc::Rc;
use std::time::Duration;

use gloo_net::http::Request;
use leptos::prelude::*;
use leptos::task::spawn_local;
use surgmoe_shared::PROTOCOL_VERSION;
use surgmoe_shared::rest::HealthResponse;

/// How often the console asks the server whether it is alive.
const HEALTH_POLL: Duration = Duration::from_secs(2);

/// A health request unanswered for this long means the connection is lost, even if the socket
/// is still open: a hung server must not look alive.
const HEALTH_TIMEOUT_MS: f64 = 5_000.0;

/// What the console knows of its server.
#[derive(Debug, Clone, PartialEq)]
enum Connection {
    /// No answer yet.
    Connecting,
    /// The last health request succeeded.
    Connected(HealthResponse),
    /// The last health request failed; the text says why.
    Disconnected(String),
}

impl Connection {
    fn label(&self) -> &'static str {
        match self {
            Connection::Connecting => "connecting",
            Connection::Connected(_) => "connected",
            Connection::Disconnected(_) => "disconnected",
        }
    }
}

async fn fetch_health() -> Result<HealthResponse, String> {
    let response = Request::get("/api/health")
        .send()
        .await
        .map_err(|e| format!("server unreachable: {e}"))?;
    if !response.ok() {
        return Err(format!("server answered {}", response.status()));
    }
    response
        .json::<HealthResponse>()
        .await
        .map_err(|e| format!("unexpected health answer: {e}"))
}

#[component]
pub fn App() -> impl IntoView {
    let (connection, set_connection) = signal(Connection::Connecting);
    // The version stays on screen while the server is away, so staff can tell what they ran.
    let (server_version, set_server_version) = signal(None::<String>);

    // Start time (ms) of the health request in flight: one at a time, so a slow server is not
    // buried under requests.
    let in_flight_since = Rc::new(Cell::new(None::<f64>));
    let poll = move || {
        let now = js_sys::Date::now();
        if let Some(started) = in_flight_since.get() {
            if now - started > HEALTH_TIMEOUT_MS {
                set_connection.set(Connection::Disconnected(format!(
                    "no answer from the server for {:.0} s",
                    (now - started) / 1000.0
                )));
            }
            return;
        }
        in_flight_since.set(Some(now));
        let in_flight_since = Rc::clone(&in_flight_since);
        spawn_local(async move {
            let result = fetch_health().await;
            in_flight_since.set(None);
            match result {
                Ok(health) => {
                    set_server_version.set(Some(health.version.clone()));
                    set_connection.set(Connection::Connected(health));
                }
                Err(reason) => set_connection.set(Connection::Disconnected(reason)),
            }
        });
    };
    poll();
    set_interval(poll, HEALTH_POLL);

    let protocol_warning = move || match connection.get() {
        Connection::Connected(health) if health.protocol_version != PROTOCOL_VERSION => {
            Some(format!(
                "server speaks protocol v{}, this console v{PROTOCOL_VERSION}: reload the page",
                health.protocol_version
            ))
        }
        _ => None,
    };

    view! {
        <header class="topbar">
            <h1>"surgmoe"</h1>
            <span class="subtitle">"OR console"</span>
            <span
                id="connection"
                class=move || format!("indicator {}", connection.get().label())
                title=move || match connection.get() {
                    Connection::Disconnected(reason) => reason,
                    Connection::Connected(health) => format!("up {:.0} s", health.uptime_s),
                    Connection::Connecting => "waiting for the server".to_owned(),
                }
            >
                {move || connection.get().label()}
            </span>
            <span class="version">
                "server "
                <span id="server-version">
                    {move || server_version.get().unwrap_or_else(|| "—".to_owned())}
                </span>
            </span>
        </header>
        <main>
            {move || protocol_warning().map(|text| view! { <p class="warning" role="alert">{text}</p> })}
            <p class="placeholder">"No roll-out. The live view appears here when one starts."</p>
        </main>
    }
}
