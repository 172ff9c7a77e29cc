//! Every JSON example in `docs/protocol.md` decodes with the real types, and every message type
//! of both directions has an example there.
#![cfg(not(target_arch = "wasm32"))]
#![allow(
    clippy::unwrap_used,
    reason = "test helpers fail the test on setup errors"
)]

use std::collections::BTreeSet;

use serde::de::DeserializeOwned;
use surgmoe_shared::message::WireMessage;
use surgmoe_shared::rest::{
    ApiError, ApproveRequest, EndRolloutRequest, EpisodeList, HealthResponse, RolloutList,
    RolloutStatus, StartRolloutRequest,
};
use surgmoe_shared::{ClientMessage, ServerMessage};

/// `(info string after "json ", block text)` of every fenced `json ...` block.
fn json_blocks(markdown: &str) -> Vec<(String, String)> {
    let mut blocks = Vec::new();
    let mut current: Option<(String, String)> = None;
    for line in markdown.lines() {
        if let Some((info, text)) = current.as_mut() {
            if line.starts_with("```") {
                blocks.push((std::mem::take(info), std::mem::take(text)));
                current = None;
            } else {
                text.push_str(line);
                text.push('\n');
            }
        } else if let Some(info) = line.strip_prefix("```json ") {
            current = Some((info.trim().to_owned(), String::new()));
        }
    }
    assert!(current.is_none(), "unterminated code block");
    blocks
}

fn decode_rest<T: DeserializeOwned>(name: &str, text: &str) {
    if let Err(error) = serde_json::from_str::<T>(text) {
        panic!("docs/protocol.md example of {name} does not decode: {error}\n{text}");
    }
}

#[test]
fn every_example_decodes_and_every_type_has_one() {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../docs/protocol.md");
    let markdown = std::fs::read_to_string(path).unwrap();
    let blocks = json_blocks(&markdown);
    assert!(blocks.len() >= 15, "found only {} examples", blocks.len());

    let mut server_types = BTreeSet::new();
    let mut client_types = BTreeSet::new();
    let mut rest_types = BTreeSet::new();
    for (info, text) in &blocks {
        match info.as_str() {
            "server" => match ServerMessage::decode(text) {
                Ok(message) => _ = server_types.insert(message.type_name()),
                Err(error) => panic!("server example does not decode: {error}\n{text}"),
            },
            "client" => match ClientMessage::decode(text) {
                Ok(message) => _ = client_types.insert(message.type_name()),
                Err(error) => panic!("client example does not decode: {error}\n{text}"),
            },
            rest => {
                let name = rest.strip_prefix("rest:").unwrap_or_else(|| {
                    panic!("unknown example kind {rest:?}: use server, client or rest:<Type>")
                });
                match name {
                    "HealthResponse" => decode_rest::<HealthResponse>(name, text),
                    "ApiError" => decode_rest::<ApiError>(name, text),
                    "StartRolloutRequest" => decode_rest::<StartRolloutRequest>(name, text),
                    "EndRolloutRequest" => decode_rest::<EndRolloutRequest>(name, text),
                    "ApproveRequest" => decode_rest::<ApproveRequest>(name, text),
                    "RolloutStatus" => decode_rest::<RolloutStatus>(name, text),
                    "RolloutList" => decode_rest::<RolloutList>(name, text),
                    "EpisodeList" => decode_rest::<EpisodeList>(name, text),
                    other => panic!("docs/protocol.md names an unknown REST type {other}"),
                }
                rest_types.insert(name.to_owned());
            }
        }
    }
    assert_eq!(
        server_types,
        ServerMessage::TYPES.iter().copied().collect(),
        "every server message has an example"
    );
    assert_eq!(
        client_types,
        ClientMessage::TYPES.iter().copied().collect(),
        "every client message has an example"
    );
    assert_eq!(rest_types.len(), 8, "every REST body has an example");
}
