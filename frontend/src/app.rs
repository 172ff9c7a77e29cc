//! The console's root component: header with connection indicator and server version.

use std::time::Duration;

use gloo_net::http::Request;
use leptos::prelude::*;
use leptos::task::spawn_local;
use surgmoe_shared::PROTOCOL_VERSION;
use surgmoe_shared::rest::HealthResponse;

/// How often the console asks the server whether it is alive.
const HEALTH_POLL: Duration = Duration::from_secs(2);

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

    let poll = move || {
        spawn_local(async move {
            match fetch_health().await {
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
