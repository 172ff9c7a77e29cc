//! `/ws/control`: deadman heartbeats, approve and abort (protocol v1, docs/protocol.md).
//!
//! [`ControlSession`] is the protocol without I/O: a text message in, the steps it allows out
//! (replies, a heartbeat for the supervisor, an approval, an abort), with the role and lease
//! rules applied and no `.await`. [`run`] is the transport around it. Rules:
//!
//! - One operator connection holds the control lease until it disconnects; a second operator
//!   connection is refused with `lease_held` and closed.
//! - Deadman heartbeats and approvals come only from the lease holder. A supervisor may abort; a
//!   viewer may do nothing. Every refused message is answered with an `error` and audited, and
//!   changes nothing.
//! - The holder's disconnect (or a connection that stops answering pings, or a lease holder that
//!   sends no application message for [`LEASE_SILENCE_LIMIT`]) releases the deadman and the
//!   lease: the arm holds at once.

use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use axum::extract::State;
use axum::extract::ws::{CloseFrame, Message, Utf8Bytes, WebSocket, WebSocketUpgrade};
use axum::http::HeaderMap;
use axum::response::Response;
use futures_util::{SinkExt as _, StreamExt as _};
use surgmoe_shared::message::{
    Ack, ClientMessage, EnablingPosition, ErrorCode, ErrorNotice, Hello, Role, ServerMessage,
    WireMessage as _,
};

use crate::audit::AuditKind;
use crate::auth::{Caller, WS_PROTOCOL, role_name};
use crate::hub::{Channel, Hub, HubError, role_index};
use crate::state::AppState;

/// A connection that has sent nothing (not even a pong) for this long is gone.
pub const SILENCE_LIMIT: Duration = Duration::from_secs(3);
/// The lease holder's console sends a heartbeat every 50 ms while its page runs; one that has
/// sent no application message for this long is frozen or gone and loses the lease. Pongs do not
/// count: a browser answers pings for a frozen or hidden tab.
pub const LEASE_SILENCE_LIMIT: Duration = Duration::from_secs(1);
/// How often the server pings a control connection.
const PING_PERIOD: Duration = Duration::from_millis(250);
/// Close code for a refused connection (RFC 6455 §7.4.1: policy violation).
const CLOSE_POLICY: u16 = 1008;

/// What a client message asks the transport to do.
#[derive(Debug, Clone, PartialEq)]
pub enum Step {
    Reply(ServerMessage),
    Heartbeat {
        seq: u64,
        position: EnablingPosition,
    },
    Approve {
        request_id: u64,
        rollout_id: String,
        approval_id: u32,
    },
    Abort {
        request_id: u64,
        rollout_id: Option<String>,
        reason: String,
    },
    /// A refusal to audit (its `error` reply is a separate step).
    Refused {
        code: ErrorCode,
        detail: String,
    },
}

/// The protocol state of one control connection.
#[derive(Debug, Clone)]
pub struct ControlSession {
    pub session: String,
    pub caller: Caller,
    pub holds_lease: bool,
}

fn error(request_id: Option<u64>, code: ErrorCode, message: String) -> Vec<Step> {
    vec![
        Step::Refused {
            code,
            detail: message.clone(),
        },
        Step::Reply(ServerMessage::Error(ErrorNotice {
            request_id,
            code,
            message,
        })),
    ]
}

impl ControlSession {
    /// Decodes one text message and applies the role and lease rules.
    pub fn on_text(&self, text: &str) -> Vec<Step> {
        let message = match ClientMessage::decode(text) {
            Ok(message) => message,
            Err(e) => return error(None, ErrorCode::BadMessage, e.to_string()),
        };
        let role = self.caller.role;
        match message {
            ClientMessage::Deadman(deadman) => {
                if role != Role::Operator {
                    return error(
                        None,
                        ErrorCode::Forbidden,
                        format!("a {} has no deadman", role_name(role)),
                    );
                }
                if !self.holds_lease {
                    return error(
                        None,
                        ErrorCode::LeaseHeld,
                        "this connection does not hold the control lease".to_owned(),
                    );
                }
                vec![Step::Heartbeat {
                    seq: deadman.seq,
                    position: deadman.reported_position(),
                }]
            }
            ClientMessage::Approve(approve) => {
                if role != Role::Operator {
                    return error(
                        Some(approve.request_id),
                        ErrorCode::Forbidden,
                        format!("a {} may not approve", role_name(role)),
                    );
                }
                if !self.holds_lease {
                    return error(
                        Some(approve.request_id),
                        ErrorCode::LeaseHeld,
                        "only the operator holding the control lease may approve".to_owned(),
                    );
                }
                vec![Step::Approve {
                    request_id: approve.request_id,
                    rollout_id: approve.rollout_id,
                    approval_id: approve.approval_id,
                }]
            }
            ClientMessage::Abort(abort) => {
                if role == Role::Viewer {
                    return error(
                        Some(abort.request_id),
                        ErrorCode::Forbidden,
                        "a viewer may not abort".to_owned(),
                    );
                }
                vec![Step::Abort {
                    request_id: abort.request_id,
                    rollout_id: abort.rollout_id,
                    reason: abort.reason,
                }]
            }
        }
    }
}

/// `GET /ws/control`: authenticate, then upgrade.
pub(crate) async fn upgrade(
    State(state): State<Arc<AppState>>,
    headers: HeaderMap,
    axum::Extension(peer): axum::Extension<crate::auth::Peer>,
    ws: WebSocketUpgrade,
) -> Response {
    match super::admit(&state, &headers, "/ws/control", peer).await {
        Ok((caller, hub, slot)) => ws
            .protocols([WS_PROTOCOL])
            .max_message_size(super::MAX_CLIENT_MESSAGE_BYTES)
            .max_frame_size(super::MAX_CLIENT_MESSAGE_BYTES)
            .on_upgrade(move |socket| async move {
                let _slot = slot;
                run(socket, state, hub, caller).await;
            }),
        Err(refused) => refused,
    }
}

fn text(message: &ServerMessage) -> Message {
    Message::Text(Utf8Bytes::from(message.encode()))
}

async fn run(socket: WebSocket, state: Arc<AppState>, hub: Arc<Hub>, caller: Caller) {
    let (mut sink, mut stream) = socket.split();
    let session = hub.new_session_id();
    let audit = state.audit();
    let who = (Some(caller.user.as_str()), Some(caller.role));
    let holds_lease = caller.role == Role::Operator;
    if holds_lease && let Err(holder) = hub.take_lease(&session, &caller.user) {
        let message = format!(
            "{} holds the control lease (session {})",
            holder.user, holder.session
        );
        audit.note(
            AuditKind::Refusal,
            "lease_held",
            None,
            who.0,
            who.1,
            &message,
        );
        let _ = sink
            .send(text(&ServerMessage::Error(ErrorNotice {
                request_id: None,
                code: ErrorCode::LeaseHeld,
                message: message.clone(),
            })))
            .await;
        let _ = sink
            .send(Message::Close(Some(CloseFrame {
                code: CLOSE_POLICY,
                reason: Utf8Bytes::from("lease_held"),
            })))
            .await;
        return;
    }
    let control = ControlSession {
        session: session.clone(),
        caller: caller.clone(),
        holds_lease,
    };
    let counter = &hub.metrics.clients[Channel::Control as usize][role_index(caller.role)];
    counter.fetch_add(1, Ordering::Relaxed);
    audit.note(
        AuditKind::Action,
        "control_connect",
        None,
        who.0,
        who.1,
        &format!(
            "session {session}{}",
            if holds_lease { " holds the lease" } else { "" }
        ),
    );
    let hello = ServerMessage::Hello(Hello {
        server_version: crate::VERSION.to_owned(),
        protocol_version: surgmoe_shared::PROTOCOL_VERSION,
        role: caller.role,
        session: session.clone(),
        video: None,
    });
    let mut last_heard = Instant::now();
    let mut last_message = Instant::now();
    let mut last_position = EnablingPosition::Released;
    let mut ping = tokio::time::interval(PING_PERIOD);
    let end = 'session: {
        if sink.send(text(&hello)).await.is_err() {
            break 'session "send failed";
        }
        loop {
            tokio::select! {
                incoming = stream.next() => {
                    let Some(Ok(message)) = incoming else { break 'session "disconnected" };
                    last_heard = Instant::now();
                    if matches!(message, Message::Text(_) | Message::Binary(_)) {
                        last_message = Instant::now();
                    }
                    let steps = match message {
                        Message::Text(body) => control.on_text(body.as_str()),
                        Message::Binary(_) => error(None, ErrorCode::BadMessage, "control messages are JSON text".to_owned()),
                        Message::Close(_) => break 'session "closed by the client",
                        Message::Ping(_) | Message::Pong(_) => continue,
                    };
                    for step in steps {
                        let reply = match step {
                            Step::Reply(reply) => Some(reply),
                            Step::Refused { code, detail } => {
                                audit.note(AuditKind::Refusal, crate::api::rollouts::code_name(code), None, who.0, who.1, &detail);
                                None
                            }
                            Step::Heartbeat { seq, position } => {
                                if position != last_position {
                                    let code = match position {
                                        EnablingPosition::Enabled => "deadman_pressed",
                                        EnablingPosition::Released => "deadman_released",
                                        EnablingPosition::OverPressed => "deadman_over_pressed",
                                    };
                                    audit.note(AuditKind::Action, code, None, who.0, who.1, &format!("heartbeat {seq}"));
                                    last_position = position;
                                }
                                hub.heartbeat(seq, position).err().map(|e| ServerMessage::Error(ErrorNotice {
                                    request_id: None,
                                    code: ErrorCode::Internal,
                                    message: e.to_string(),
                                }))
                            }
                            Step::Approve { request_id, rollout_id, approval_id } => {
                                let result = hub.approve(&rollout_id, approval_id, &caller).await;
                                Some(answer(audit, &caller, request_id, Some(&rollout_id), "approve", result.map(|_| ())))
                            }
                            Step::Abort { request_id, rollout_id, reason } => {
                                // Whatever is live is aborted: a stale or missing id never refuses it.
                                let result = hub.abort(rollout_id.as_deref(), &caller, &reason).await.map(|status| status.id);
                                match result {
                                    Ok(id) => Some(answer(audit, &caller, request_id, Some(&id), "abort", Ok(()))),
                                    Err(e) => Some(answer(audit, &caller, request_id, rollout_id.as_deref(), "abort", Err(e))),
                                }
                            }
                        };
                        if let Some(reply) = reply
                            && sink.send(text(&reply)).await.is_err()
                        {
                            break 'session "send failed";
                        }
                    }
                }
                _ = ping.tick() => {
                    if last_heard.elapsed() > SILENCE_LIMIT {
                        break 'session "silent (no pong)";
                    }
                    if holds_lease && last_message.elapsed() > LEASE_SILENCE_LIMIT {
                        break 'session "no heartbeat from the lease holder (a frozen or hidden page)";
                    }
                    if !state.session_valid(&caller) {
                        break 'session "the user was removed from the config";
                    }
                    if sink.send(Message::Ping(bytes::Bytes::new())).await.is_err() {
                        break 'session "send failed";
                    }
                }
            }
        }
    };
    if holds_lease {
        // The deadman is released with the connection: the arm holds now.
        hub.release_lease(&session);
    }
    counter.fetch_sub(1, Ordering::Relaxed);
    audit.note(
        AuditKind::Action,
        "control_disconnect",
        None,
        who.0,
        who.1,
        &format!("session {session}: {end}"),
    );
}

/// The `ack` or `error` for an approve or abort, audited.
fn answer(
    audit: &crate::audit::AuditTrail,
    caller: &Caller,
    request_id: u64,
    rollout_id: Option<&str>,
    action: &str,
    result: Result<(), HubError>,
) -> ServerMessage {
    match result {
        Ok(()) => {
            audit.note(
                AuditKind::Action,
                action,
                rollout_id,
                Some(&caller.user),
                Some(caller.role),
                "over /ws/control",
            );
            ServerMessage::Ack(Ack { request_id })
        }
        Err(error) => {
            let failure = crate::error::ApiFailure::from(error);
            audit.note(
                AuditKind::Refusal,
                crate::api::rollouts::code_name(failure.body.code),
                rollout_id,
                Some(&caller.user),
                Some(caller.role),
                &failure.body.message,
            );
            ServerMessage::Error(ErrorNotice {
                request_id: Some(request_id),
                code: failure.body.code,
                message: failure.body.message,
            })
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn session(role: Role, holds_lease: bool) -> ControlSession {
        ControlSession {
            session: "s-1".to_owned(),
            caller: Caller {
                user: "u".to_owned(),
                role,
                credential: 0,
            },
            holds_lease,
        }
    }

    const DEADMAN: &str = r#"{"v":1,"type":"deadman","seq":1,"held":true}"#;
    const APPROVE: &str =
        r#"{"v":1,"type":"approve","request_id":1,"rollout_id":"r-000001","approval_id":1}"#;
    const ABORT: &str = r#"{"v":1,"type":"abort","request_id":2,"reason":"test"}"#;

    fn moves(steps: &[Step]) -> bool {
        steps
            .iter()
            .any(|s| matches!(s, Step::Heartbeat { .. } | Step::Approve { .. }))
    }

    fn refused_with(steps: &[Step]) -> Option<ErrorCode> {
        steps.iter().find_map(|s| match s {
            Step::Reply(ServerMessage::Error(e)) => Some(e.code),
            _ => None,
        })
    }

    #[test]
    fn only_the_lease_holding_operator_can_send_what_moves_the_arm() {
        let holder = session(Role::Operator, true);
        assert_eq!(
            holder.on_text(DEADMAN),
            [Step::Heartbeat {
                seq: 1,
                position: EnablingPosition::Enabled
            }]
        );
        assert!(matches!(
            holder.on_text(APPROVE).as_slice(),
            [Step::Approve { .. }]
        ));
        for (who, code) in [
            (session(Role::Operator, false), ErrorCode::LeaseHeld),
            (session(Role::Supervisor, false), ErrorCode::Forbidden),
            (session(Role::Viewer, false), ErrorCode::Forbidden),
        ] {
            for message in [DEADMAN, APPROVE] {
                let steps = who.on_text(message);
                assert!(!moves(&steps), "{:?} {message}", who.caller.role);
                assert_eq!(
                    refused_with(&steps),
                    Some(code),
                    "{:?} {message}",
                    who.caller.role
                );
            }
        }
    }

    #[test]
    fn supervisors_may_abort_and_viewers_may_not() {
        assert!(matches!(
            session(Role::Supervisor, false).on_text(ABORT).as_slice(),
            [Step::Abort { .. }]
        ));
        assert!(matches!(
            session(Role::Operator, true).on_text(ABORT).as_slice(),
            [Step::Abort { .. }]
        ));
        assert_eq!(
            refused_with(&session(Role::Viewer, false).on_text(ABORT)),
            Some(ErrorCode::Forbidden)
        );
    }

    #[test]
    fn malformed_messages_are_refused_and_change_nothing() {
        let holder = session(Role::Operator, true);
        for bad in [
            "",
            "not json",
            "[]",
            r#"{"type":"deadman","seq":1,"held":true}"#,
            r#"{"v":2,"type":"deadman","seq":1,"held":true}"#,
            r#"{"v":1,"type":"deadman","seq":1,"held":true,"extra":1}"#,
            r#"{"v":1,"type":"deadman","seq":-1,"held":true}"#,
            r#"{"v":1,"type":"deadman","seq":1,"held":"yes"}"#,
            r#"{"v":1,"type":"approve","request_id":1,"rollout_id":"","approval_id":1}"#,
            r#"{"v":1,"type":"telemetry"}"#,
        ] {
            let steps = holder.on_text(bad);
            assert!(!moves(&steps), "{bad}");
            assert_eq!(refused_with(&steps), Some(ErrorCode::BadMessage), "{bad}");
        }
    }
}
