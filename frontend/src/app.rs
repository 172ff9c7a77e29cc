//! The console's root: the header (connection indicator, server version, who is signed in, page
//! links), the token prompt, and the page for the path (`/`, `/supervise`, `/review`).

use std::cell::Cell;
use std::rc::Rc;
use std::time::Duration;

use leptos::prelude::*;
use leptos::task::spawn_local;
use surgmoe_shared::PROTOCOL_VERSION;
use surgmoe_shared::rest::{HealthResponse, WhoAmIResponse};

use crate::api;
use crate::app_words as words;
use crate::live::{LiveView, Page};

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

#[component]
pub fn App() -> impl IntoView {
    let (connection, set_connection) = signal(Connection::Connecting);
    // The version stays on screen while the server is away, so staff can tell what they ran.
    let (server_version, set_server_version) = signal(None::<String>);

    // Start time (ms) of the health request in flight: one at a time, so a slow server is not
    // buried under requests.
    let in_flight_since = Rc::new(Cell::new(None::<f64>));
    let poll = move || {
        let now = monotonic_ms();
        if let Some(started) = in_flight_since.get() {
            if now - started > HEALTH_TIMEOUT_MS {
                set_connection.set(Connection::Disconnected(words::no_answer(
                    (now - started) / 1000.0,
                )));
            }
            return;
        }
        in_flight_since.set(Some(now));
        let in_flight_since = Rc::clone(&in_flight_since);
        spawn_local(async move {
            let result = api::health().await;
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
            Some(words::protocol_mismatch(health.protocol_version))
        }
        _ => None,
    };

    // Who is signed in: the stored token, checked against the server.
    let (session, set_session) = signal(None::<(String, WhoAmIResponse)>);
    let (sign_in_error, set_sign_in_error) = signal(None::<String>);
    // Only the server's refusal forgets a token: an outage (no answer, a 5xx) keeps it and asks
    // again, so a blip never signs the OR out.
    fn check(
        token: String,
        set_session: WriteSignal<Option<(String, WhoAmIResponse)>>,
        set_sign_in_error: WriteSignal<Option<String>>,
    ) {
        spawn_local(async move {
            match api::whoami(&token).await {
                Ok(me) => {
                    api::store_token(Some(&token));
                    set_sign_in_error.set(None);
                    set_session.set(Some((token, me)));
                }
                Err(api::WhoAmIError::Refused(reason)) => {
                    api::store_token(None);
                    set_sign_in_error.set(Some(reason));
                }
                Err(api::WhoAmIError::Unreachable(reason)) => {
                    set_sign_in_error.set(Some(words::cannot_check_sign_in(&reason)));
                    let retry = move || check(token, set_session, set_sign_in_error);
                    set_timeout(retry, HEALTH_POLL);
                }
            }
        });
    }
    let check = move |token: String| check(token, set_session, set_sign_in_error);
    if let Some(token) = api::stored_token() {
        check(token);
    }
    let token_input = NodeRef::<leptos::html::Input>::new();
    let submit = move |event: leptos::ev::SubmitEvent| {
        event.prevent_default();
        if let Some(input) = token_input.get() {
            check(input.value());
        }
    };
    let sign_out = move |_| {
        api::store_token(None);
        set_session.set(None);
    };
    let path = web_sys::window()
        .and_then(|w| w.location().pathname().ok())
        .unwrap_or_else(|| "/".to_owned());
    let page = match path.trim_end_matches('/') {
        "/supervise" => "supervise",
        "/review" => "review",
        _ => "console",
    };

    view! {
        <header class="topbar">
            <h1>"surgmoe"</h1>
            <nav class="pages">
                <a href="/" class:current=page == "console">{words::CONSOLE}</a>
                <a href="/supervise" class:current=page == "supervise">{words::SUPERVISE}</a>
                <a href="/review" class:current=page == "review">{words::REVIEW}</a>
            </nav>
            <span id="user" class="user">
                {move || session.get().map(|(_, me)| view! {
                    <span>{words::signed_in(&me.user, &format!("{:?}", me.role))}</span>
                    <button class="link" on:click=sign_out>{words::SIGN_OUT}</button>
                })}
            </span>
            <span
                id="connection"
                class=move || format!("indicator {}", connection.get().label())
                title=move || match connection.get() {
                    Connection::Disconnected(reason) => reason,
                    Connection::Connected(health) => words::up_for(health.uptime_s),
                    Connection::Connecting => words::WAITING_FOR_SERVER.to_owned(),
                }
            >
                {move || connection.get().label()}
            </span>
            <span class="version">
                {words::SERVER}
                <span id="server-version">
                    {move || server_version.get().unwrap_or_else(|| "—".to_owned())}
                </span>
            </span>
        </header>
        <main>
            {move || protocol_warning().map(|text| view! { <p class="warning" role="alert">{text}</p> })}
            {move || match session.get() {
                None => view! {
                    <form id="sign-in" class="sign-in" on:submit=submit>
                        <label for="token-input">{words::ACCESS_TOKEN}</label>
                        <input id="token-input" type="password" autocomplete="off" node_ref=token_input
                            placeholder=words::TOKEN_PLACEHOLDER/>
                        <button id="token-submit" class="big" type="submit">{words::SIGN_IN}</button>
                        {move || sign_in_error.get().map(|e| view! { <p class="notice" role="alert">{e}</p> })}
                    </form>
                }.into_any(),
                Some((token, me)) => match page {
                    "supervise" => view! { <LiveView page=Page::Supervise role=me.role token=token/> }.into_any(),
                    "review" => view! { <crate::review::Review token=token role=me.role/> }.into_any(),
                    _ => view! { <LiveView page=Page::Operator role=me.role token=token/> }.into_any(),
                },
            }}
        </main>
    }
}

/// The page's monotonic clock, milliseconds since the page loaded (`performance.now()`), for
/// every age the console shows or acts on; the wall clock can jump.
pub fn monotonic_ms() -> f64 {
    web_sys::window()
        .and_then(|w| w.performance())
        .map_or_else(js_sys::Date::now, |p| p.now())
}
