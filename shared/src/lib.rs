//! The surgmoe wire contract, shared by the backend (native) and the console (wasm32).
//!
//! * [`phase`]: the five task phases of the paper, with stable ids 0–4.
//! * [`message`]: protocol v1 JSON messages on the WebSockets, tagged by `"type"` and versioned by `"v"`.
//! * [`rest`]: request and response bodies of the REST API under `/api`.
//! * [`frame`]: the binary stereo-JPEG frame sent on `/ws/stream`.
//! * [`video`]: the H.264 stream a viewer may ask for instead, and the query that asks for it.
//! * [`rng`]: the seeded random stream every reproducible run draws from.
//!
//! Decoders never panic on bad input: they return [`ProtocolError`] or [`FrameError`].

pub mod frame;
pub mod message;
pub mod phase;
pub mod rest;
pub mod rng;
pub mod video;

pub use frame::{FrameError, StereoFrame};
pub use message::{ClientMessage, ProtocolError, ServerMessage};
pub use phase::{NUM_PHASES, Phase};
pub use video::{StereoVideoFrame, VideoFrameError};

/// Version of the JSON message protocol and the binary frame format described in `docs/protocol.md`.
/// A peer that sends another version is refused with [`ProtocolError::UnsupportedVersion`].
pub const PROTOCOL_VERSION: u32 = 1;

/// Version of the surgmoe crates, shown by the console next to the server's.
pub const CRATE_VERSION: &str = env!("CARGO_PKG_VERSION");

#[cfg(all(test, target_arch = "wasm32"))]
wasm_bindgen_test::wasm_bindgen_test_configure!(run_in_browser);
