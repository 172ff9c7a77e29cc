//! The page's connections to the server: the stream socket (telemetry, predictions, frames; any
//! role) and the control socket (the operator's lease, heartbeats and commands), each opened by
//! an opener the 10 Hz tick calls again after a close (with its back-off); why a socket was
//! refused, asked over REST; and what the server runs, asked until it answers.

use super::*;
use crate::reconnect::{Every, SocketPhase};

/// What the server runs (its picture's source and its deadman), asked until it answers (a first
/// request lost in a blip must not leave the page saying "this server runs no rig" for good).
pub(super) fn ask_what_the_server_runs(
    alive: Rc<std::cell::Cell<bool>>,
    source: RwSignal<Option<StereoSourceKind>>,
    deadman_kind: RwSignal<Option<DeadmanKind>>,
    h264_offered: RwSignal<Option<bool>>,
) {
    spawn_local(async move {
        while alive.get() {
            if let Ok(health) = api::health().await {
                // `try_`: the page may have gone while the request was out.
                let _ = source.try_set(health.source);
                let _ = deadman_kind.try_set(health.deadman);
                let served = health
                    .video_codecs
                    .contains(&surgmoe_shared::video::VideoCodec::H264);
                let offered = served && super::video::browser_decodes_h264().await;
                let _ = h264_offered.try_set(Some(offered));
                return;
            }
            api::sleep_ms(1000).await;
        }
    });
}

/// Opens the stream socket into `store` (its messages, its refusal's reason).
pub(super) fn stream_opener(
    store: Shared,
    token: String,
    sockets: Sockets,
    alive: Rc<std::cell::Cell<bool>>,
    h264_offered: RwSignal<Option<bool>>,
) -> Rc<dyn Fn()> {
    Rc::new(move || {
        if !alive.get() {
            return;
        }
        let handler_store = Rc::clone(&store);
        let probe_token = token.clone();
        // H.264 only once it is known to be served here (a refused upgrade would say nothing).
        let query = {
            let s = store.borrow();
            let choice = if s.h264_offered == Some(true) {
                s.video_choice
            } else {
                0
            };
            super::video::CHOICES
                .get(choice)
                .map_or_else(String::new, |choice| choice.query.to_query())
        };
        let path = format!("/ws/stream?{query}");
        match Socket::open(&path, &token, move |incoming| {
            if let Incoming::Text(text) = &incoming
                && let Ok(ServerMessage::Hello(hello)) = ServerMessage::decode(text)
            {
                let mut s = handler_store.borrow_mut();
                s.video = hello.video;
                // A new socket's stream starts on a key frame, with a decoder of its own.
                s.h264 = None;
                s.stream_open = true;
                s.stream_since_ms = Some(now_ms());
                s.stream_refused = None;
                s.stream_backoff.connected();
            }
            if let Incoming::Closed {
                was_open: false, ..
            } = &incoming
            {
                // Refused before it opened: the browser does not say why; the server does.
                let (store, token) = (Rc::clone(&handler_store), probe_token.clone());
                let asked_h264 = query.starts_with("video=h264");
                spawn_local(async move {
                    // H.264 refused: the server may no longer offer it (its picture outgrew
                    // the level the console decodes); then the page falls back to JPEG.
                    if asked_h264
                        && let Ok(health) = api::health().await
                        && !health
                            .video_codecs
                            .contains(&surgmoe_shared::video::VideoCodec::H264)
                    {
                        let _ = h264_offered.try_set(Some(false));
                        return;
                    }
                    let why = refusal_reason(&token).await;
                    store.borrow_mut().stream_refused = Some(why);
                });
            }
            on_stream_message(&handler_store, incoming);
        }) {
            Ok(socket) => {
                sockets.borrow_mut().0 = Some(socket);
                store.borrow_mut().notices.clear(Source::Stream);
            }
            Err(error) => store.borrow_mut().notices.show(Source::Stream, error),
        }
    })
}

/// Opens the control socket (operator page only): the lease, acknowledgements and refusals of
/// commands, and a close, which releases the deadman.
pub(super) fn control_opener(
    operator: bool,
    store: Shared,
    token: String,
    sockets: Sockets,
    control: Rc<RefCell<DeadmanControl>>,
    approval: Rc<RefCell<HoldToApprove>>,
    alive: Rc<std::cell::Cell<bool>>,
) -> Rc<dyn Fn()> {
    Rc::new(move || {
        if !operator || !alive.get() {
            return;
        }
        {
            // A refused console asks again; it keeps saying who holds the lease meanwhile.
            let mut s = store.borrow_mut();
            if !matches!(s.control, ControlState::LeaseHeld(_)) {
                s.control = ControlState::Connecting;
            }
        }
        let handler_store = Rc::clone(&store);
        let handler_control = Rc::clone(&control);
        let handler_approval = Rc::clone(&approval);
        let probe_token = token.clone();
        match Socket::open("/ws/control", &token, move |incoming| match incoming {
            Incoming::Text(text) => match ServerMessage::decode(&text) {
                Ok(ServerMessage::Hello(hello)) => {
                    let mut s = handler_store.borrow_mut();
                    s.control = ControlState::Holding(hello.session);
                    s.control_backoff.connected();
                }
                Ok(ServerMessage::Error(error)) if error.code == ErrorCode::LeaseHeld => {
                    handler_store.borrow_mut().control = ControlState::LeaseHeld(error.message);
                }
                Ok(ServerMessage::Error(error)) => {
                    handler_approval.borrow_mut().answered();
                    handler_store
                        .borrow_mut()
                        .notices
                        .show(Source::Control, error.message);
                }
                Ok(ServerMessage::Ack(_)) => {
                    handler_approval.borrow_mut().answered();
                    handler_store.borrow_mut().notices.clear(Source::Control);
                }
                _ => {}
            },
            Incoming::Binary(_) => {}
            Incoming::Closed { reason, was_open } => {
                handler_control.borrow_mut().apply(Input::SocketClosed);
                let mut s = handler_store.borrow_mut();
                if !matches!(s.control, ControlState::LeaseHeld(_)) {
                    s.control = ControlState::Lost(if reason.is_empty() {
                        words::CONTROL_CLOSED.to_owned()
                    } else {
                        reason
                    });
                    if !was_open {
                        let (store, token) = (Rc::clone(&handler_store), probe_token.clone());
                        spawn_local(async move {
                            let why = refusal_reason(&token).await;
                            let mut s = store.borrow_mut();
                            if matches!(s.control, ControlState::Lost(_)) {
                                s.control = ControlState::Lost(why);
                            }
                        });
                    }
                }
            }
        }) {
            Ok(socket) => sockets.borrow_mut().1 = Some(socket),
            Err(error) => store.borrow_mut().control = ControlState::Lost(error),
        }
    })
}

/// Which closed sockets the tick opens again now: a lost connection backs off (1, 2, 4 … 15 s);
/// a console refused the lease asks every second (`lease_retry`), so it takes the lease as soon
/// as it frees; a socket still in its handshake is left alone (`reconnect.rs`).
pub(super) fn reconnect_due(
    store: &Shared,
    sockets: &Sockets,
    lease_retry: &RefCell<Every>,
) -> (bool, bool) {
    let now = now_ms();
    let (stream_phase, control_phase) = {
        let s = sockets.borrow();
        (phase(s.0.as_ref()), phase(s.1.as_ref()))
    };
    let mut s = store.borrow_mut();
    // A stream the store still counts as open is alive, whatever its socket says.
    let stream_phase = if s.stream_open {
        SocketPhase::Open
    } else {
        stream_phase
    };
    let stream_due = s.stream_backoff.reopen_now(stream_phase, true, now);
    // Lost, or refused while another console held the lease: ask again, but never from a
    // hidden page (it gave the lease up).
    let wanted = matches!(
        s.control,
        ControlState::Lost(_) | ControlState::LeaseHeld(_)
    ) && !page_hidden();
    let control_due = if matches!(s.control, ControlState::LeaseHeld(_)) {
        lease_retry
            .borrow_mut()
            .reopen_now(control_phase, wanted, now)
    } else {
        s.control_backoff.reopen_now(control_phase, wanted, now)
    };
    (stream_due, control_due)
}

fn phase(socket: Option<&Socket>) -> SocketPhase {
    socket.map_or(SocketPhase::Absent, Socket::phase)
}

/// Why the server refused a socket, asked over REST (the browser reports a refused upgrade as
/// a bare close): the token, the protocol, or the server itself.
pub(super) async fn refusal_reason(token: &str) -> String {
    let found = match api::health().await {
        Err(reason) => words::Refusal::Unreachable(reason),
        Ok(health) if health.protocol_version != surgmoe_shared::PROTOCOL_VERSION => {
            words::Refusal::Protocol {
                server: health.protocol_version,
            }
        }
        Ok(_) => match api::whoami(token).await {
            Err(api::WhoAmIError::Refused(reason)) => words::Refusal::Token(reason),
            Err(api::WhoAmIError::Unreachable(reason)) => words::Refusal::NoAnswer(reason),
            Ok(_) => words::Refusal::AtLimit,
        },
    };
    words::refusal(&found)
}
