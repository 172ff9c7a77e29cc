//! surgmoe-server: the service behind `surgmoe serve` (the binary is `cli/`).
//!
//! Modules in layers, each importing only those below it (no import circles):
//!
//! * leaves: [`users`] (the config file: users, token hashes, `[serve]` settings), [`auth`]
//!   (tokens, roles, the [`auth::Caller`]), [`rollouts`] (the roll-out registry), [`recording`]
//!   (every roll-out as a LeRobot v3.0 episode, crash-safe), [`connection`] (socket options),
//!   [`video`] (the H.264 encoder of the stream);
//! * [`audit`] (the append-only SQLite log) and [`hub::Hub`], the server's side of the live loop
//!   (encoding once, fanning out, following the supervisor's events into the registry, the
//!   recorder and the audit log);
//! * [`error`] (the one error answer, [`error::ApiFailure`]), [`catalog`] (the datasets the
//!   episodes API serves) and [`state::AppState`] (handles, not logic);
//! * [`access`] (who may call: the extractors and role checks);
//! * the routes: [`api`] (REST under `/api` with its OpenAPI document) and [`ws`] (the
//!   WebSockets);
//! * [`app::router`], which assembles them; [`tls`] and [`serve::Server`], which check the
//!   console is built, bind the address and run the router until shutdown.
//!
//! Control decisions live in `surgmoe-runtime`.

pub mod access;
pub mod api;
pub mod app;
pub mod audit;
pub mod auth;
pub mod catalog;
pub mod connection;
pub mod error;
pub mod flags;
pub mod hub;
pub mod recording;
pub mod rollouts;
pub mod serve;
pub mod state;
pub mod tls;
pub mod users;
pub mod video;
pub mod ws;

pub use app::router;
pub use serve::{ServeError, ServeOptions, Server};
pub use state::AppState;

/// Version of the `surgmoe` binary, reported by `/api/health`.
pub const VERSION: &str = env!("CARGO_PKG_VERSION");
