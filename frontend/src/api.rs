//! Every call the console makes: the REST API (shared-crate types in and out) and the two
//! WebSockets. The token lives in the browser's local storage; it is sent as a bearer header on
//! REST and as the `bearer.<token>` subprotocol on WebSockets (browsers cannot set headers there).

use gloo_net::http::{Request, Response};
use serde::Serialize;
use serde::de::DeserializeOwned;
use surgmoe_shared::rest::{
    ApiError, EndRolloutRequest, HealthResponse, RolloutStatus, StartRolloutRequest, WhoAmIResponse,
};
use wasm_bindgen::JsCast as _;
use wasm_bindgen::prelude::*;

const TOKEN_KEY: &str = "surgmoe.token";

fn storage() -> Option<web_sys::Storage> {
    web_sys::window()?.local_storage().ok()?
}

pub fn stored_token() -> Option<String> {
    storage()?
        .get_item(TOKEN_KEY)
        .ok()?
        .filter(|t| !t.trim().is_empty())
}

pub fn store_token(token: Option<&str>) {
    if let Some(storage) = storage() {
        let _ = match token {
            Some(token) => storage.set_item(TOKEN_KEY, token.trim()),
            None => storage.remove_item(TOKEN_KEY),
        };
    }
}

const FOOT_SWITCH_KEY: &str = "surgmoe.foot_switch_key";

/// The `KeyboardEvent.code` this console's foot switch types (set per console: the switch is
/// plugged into this machine).
pub fn stored_foot_switch_key() -> Option<String> {
    storage()?
        .get_item(FOOT_SWITCH_KEY)
        .ok()?
        .filter(|k| !k.trim().is_empty())
}

pub fn store_foot_switch_key(code: Option<&str>) {
    if let Some(storage) = storage() {
        let _ = match code {
            Some(code) => storage.set_item(FOOT_SWITCH_KEY, code),
            None => storage.remove_item(FOOT_SWITCH_KEY),
        };
    }
}

async fn answer<T: DeserializeOwned>(response: Response) -> Result<T, String> {
    if response.ok() {
        return response
            .json::<T>()
            .await
            .map_err(|e| format!("unexpected answer: {e}"));
    }
    Err(failure(response).await)
}

/// The server's error message of a failed answer.
async fn failure(response: Response) -> String {
    let status = response.status();
    match response.json::<ApiError>().await {
        Ok(error) => error.message,
        Err(_) => format!("the server answered {status}"),
    }
}

async fn send_get(
    path: &str,
    token: &str,
    signal: Option<&web_sys::AbortSignal>,
) -> Result<Response, String> {
    Request::get(path)
        .header("Authorization", &format!("Bearer {token}"))
        .abort_signal(signal)
        .send()
        .await
        .map_err(|e| format!("server unreachable: {e}"))
}

/// A JSON resource, or the server's error message.
pub async fn get<T: DeserializeOwned>(path: &str, token: &str) -> Result<T, String> {
    answer(send_get(path, token, None).await?).await
}

/// A binary resource (a frame, PhaseNet's weights), or the server's error message.
pub async fn get_bytes(path: &str, token: &str) -> Result<Vec<u8>, String> {
    get_bytes_until(path, token, None).await
}

/// [`get_bytes`] that `signal` can cancel (a prefetch the cursor has left behind).
pub async fn get_bytes_until(
    path: &str,
    token: &str,
    signal: Option<&web_sys::AbortSignal>,
) -> Result<Vec<u8>, String> {
    let response = send_get(path, token, signal).await?;
    if response.ok() {
        return response.binary().await.map_err(|e| e.to_string());
    }
    let status = response.status();
    match response.json::<ApiError>().await {
        Ok(error) => Err(error.message),
        Err(_) => Err(format!("{path}: the server answered {status}")),
    }
}

async fn post<B: Serialize, T: DeserializeOwned>(
    path: &str,
    token: &str,
    body: Option<&B>,
) -> Result<T, String> {
    let request = Request::post(path).header("Authorization", &format!("Bearer {token}"));
    let request = match body {
        Some(body) => request.json(body).map_err(|e| e.to_string())?,
        None => request.build().map_err(|e| e.to_string())?,
    };
    let response = request
        .send()
        .await
        .map_err(|e| format!("server unreachable: {e}"))?;
    answer(response).await
}

/// Flags an episode (`PUT /api/episodes/{id}/flag`); the answer is the flag as kept.
pub async fn flag_episode(
    token: &str,
    episode: &str,
    request: &surgmoe_shared::rest::FlagRequest,
) -> Result<surgmoe_shared::rest::EpisodeFlag, String> {
    let response = Request::put(&format!("/api/episodes/{episode}/flag"))
        .header("Authorization", &format!("Bearer {token}"))
        .json(request)
        .map_err(|e| e.to_string())?
        .send()
        .await
        .map_err(|e| format!("server unreachable: {e}"))?;
    answer(response).await
}

/// Clears an episode's flag (`DELETE /api/episodes/{id}/flag`).
pub async fn unflag_episode(
    token: &str,
    episode: &str,
) -> Result<surgmoe_shared::rest::EpisodeFlag, String> {
    let response = Request::delete(&format!("/api/episodes/{episode}/flag"))
        .header("Authorization", &format!("Bearer {token}"))
        .send()
        .await
        .map_err(|e| format!("server unreachable: {e}"))?;
    answer(response).await
}

pub async fn health() -> Result<HealthResponse, String> {
    let response = Request::get("/api/health")
        .send()
        .await
        .map_err(|e| format!("server unreachable: {e}"))?;
    answer(response).await
}

/// Why a sign-in could not be checked: the server refused the token (it is wrong, expired or
/// revoked: forget it), or it could not be asked (an outage: keep it and ask again).
#[derive(Debug, Clone, PartialEq)]
pub enum WhoAmIError {
    Refused(String),
    Unreachable(String),
}

pub async fn whoami(token: &str) -> Result<WhoAmIResponse, WhoAmIError> {
    let response = send_get("/api/whoami", token, None)
        .await
        .map_err(WhoAmIError::Unreachable)?;
    let status = response.status();
    let refused = status == 401 || status == 403;
    answer(response).await.map_err(|message| {
        if refused {
            WhoAmIError::Refused(message)
        } else {
            WhoAmIError::Unreachable(message)
        }
    })
}

pub async fn create_rollout(
    token: &str,
    request: &StartRolloutRequest,
) -> Result<RolloutStatus, String> {
    post("/api/rollouts", token, Some(request)).await
}

pub async fn stop_rollout(token: &str, id: &str, reason: &str) -> Result<RolloutStatus, String> {
    let body = EndRolloutRequest {
        reason: reason.to_owned(),
    };
    post(&format!("/api/rollouts/{id}/stop"), token, Some(&body)).await
}

/// Aborts whatever roll-out is live (`/api/rollouts/current/abort`); the answer is its status.
pub async fn abort_current(token: &str, reason: &str) -> Result<RolloutStatus, String> {
    let body = EndRolloutRequest {
        reason: reason.to_owned(),
    };
    post("/api/rollouts/current/abort", token, Some(&body)).await
}

/// Acknowledges the last roll-out's fault and clears a stop the arm latched (`204 No Content`
/// on success); the reason is audited.
pub async fn acknowledge_fault(token: &str, reason: &str) -> Result<(), String> {
    let body = EndRolloutRequest {
        reason: reason.to_owned(),
    };
    let response = Request::post("/api/rig/acknowledge")
        .header("Authorization", &format!("Bearer {token}"))
        .json(&body)
        .map_err(|e| e.to_string())?
        .send()
        .await
        .map_err(|e| format!("server unreachable: {e}"))?;
    if response.ok() {
        Ok(())
    } else {
        Err(failure(response).await)
    }
}

/// `ws://` or `wss://` of this page's server.
fn ws_url(path: &str) -> Result<String, String> {
    let location = web_sys::window().ok_or("no window")?.location();
    let scheme = match location.protocol().map_err(|_| "no protocol")?.as_str() {
        "https:" => "wss",
        _ => "ws",
    };
    let host = location.host().map_err(|_| "no host")?;
    Ok(format!("{scheme}://{host}{path}"))
}

/// What a socket delivers.
pub enum Incoming {
    Text(String),
    Binary(Vec<u8>),
    /// The socket closed; `was_open` is false when it never opened (the server refused the
    /// upgrade: a bad token, a full server, or no server at all; the browser does not say
    /// which, so the page asks over REST).
    Closed {
        reason: String,
        was_open: bool,
    },
}

/// An open WebSocket and the callbacks keeping it alive; dropping it closes the socket.
pub struct Socket {
    ws: web_sys::WebSocket,
    _on_message: Closure<dyn FnMut(web_sys::MessageEvent)>,
    _on_close: Closure<dyn FnMut(web_sys::CloseEvent)>,
    _on_open: Closure<dyn FnMut(web_sys::Event)>,
}

impl Socket {
    /// Opens `path` (`/ws/stream` or `/ws/control`) with the token as a subprotocol.
    pub fn open(
        path: &str,
        token: &str,
        on: impl Fn(Incoming) + 'static,
    ) -> Result<Socket, String> {
        let protocols = js_sys::Array::of2(
            &JsValue::from_str("surgmoe.v1"),
            &JsValue::from_str(&format!("bearer.{token}")),
        );
        let ws = web_sys::WebSocket::new_with_str_sequence(&ws_url(path)?, &protocols)
            .map_err(|e| format!("cannot open {path}: {e:?}"))?;
        ws.set_binary_type(web_sys::BinaryType::Arraybuffer);
        let on = std::rc::Rc::new(on);
        let on_text = std::rc::Rc::clone(&on);
        let on_message = Closure::<dyn FnMut(web_sys::MessageEvent)>::new(
            move |event: web_sys::MessageEvent| {
                let data = event.data();
                if let Some(text) = data.as_string() {
                    on_text(Incoming::Text(text));
                } else if let Ok(buffer) = data.dyn_into::<js_sys::ArrayBuffer>() {
                    on_text(Incoming::Binary(js_sys::Uint8Array::new(&buffer).to_vec()));
                }
            },
        );
        let opened = std::rc::Rc::new(std::cell::Cell::new(false));
        let on_open = {
            let opened = std::rc::Rc::clone(&opened);
            Closure::<dyn FnMut(web_sys::Event)>::new(move |_| opened.set(true))
        };
        let on_close =
            Closure::<dyn FnMut(web_sys::CloseEvent)>::new(move |event: web_sys::CloseEvent| {
                on(Incoming::Closed {
                    reason: event.reason(),
                    was_open: opened.get(),
                });
            });
        ws.set_onmessage(Some(on_message.as_ref().unchecked_ref()));
        ws.set_onclose(Some(on_close.as_ref().unchecked_ref()));
        ws.set_onopen(Some(on_open.as_ref().unchecked_ref()));
        Ok(Socket {
            ws,
            _on_message: on_message,
            _on_close: on_close,
            _on_open: on_open,
        })
    }

    /// Where the socket is: one still in its handshake is alive (a slow server is given its
    /// time, not replaced every tick).
    pub fn phase(&self) -> crate::reconnect::SocketPhase {
        use crate::reconnect::SocketPhase;
        match self.ws.ready_state() {
            web_sys::WebSocket::CONNECTING => SocketPhase::Handshaking,
            web_sys::WebSocket::OPEN => SocketPhase::Open,
            _ => SocketPhase::Closed,
        }
    }

    /// Sends a text message; false when the socket is not open.
    pub fn send(&self, text: &str) -> bool {
        self.ws.ready_state() == web_sys::WebSocket::OPEN && self.ws.send_with_str(text).is_ok()
    }

    pub fn is_open(&self) -> bool {
        self.ws.ready_state() == web_sys::WebSocket::OPEN
    }
}

impl Drop for Socket {
    fn drop(&mut self) {
        self.ws.set_onmessage(None);
        self.ws.set_onclose(None);
        self.ws.set_onopen(None);
        let _ = self.ws.close();
    }
}

/// Waits `ms` milliseconds (a timer promise; the page goes on meanwhile).
pub async fn sleep_ms(ms: i32) {
    let promise = js_sys::Promise::new(&mut |resolve, _| {
        if let Some(window) = web_sys::window() {
            let _ = window.set_timeout_with_callback_and_timeout_and_arguments_0(&resolve, ms);
        }
    });
    let _ = wasm_bindgen_futures::JsFuture::from(promise).await;
}
