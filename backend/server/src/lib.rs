//! surgmoe-server: the axum application behind the `surgmoe` binary.
//!
//! [`app::router`] builds the HTTP application (console assets, REST API under [`api`],
//! WebSockets under [`ws`]); [`hub::Hub`] is the server's side of the live loop (encoding once,
//! fanning out, following the supervisor's events into the [`rollouts`] registry and the
//! [`audit`] log); [`auth`] says who is calling; [`serve::Server`] checks the console is built,
//! binds the address and runs it until shutdown; [`generate`] turns the phantom's expert
//! demonstrations into LeRobot datasets. Control decisions live in `surgmoe-runtime`.

pub mod api;
pub mod app;
pub mod audit;
pub mod auth;
pub mod generate;
pub mod hub;
pub mod recording;
pub mod rollouts;
pub mod serve;
pub mod tls;
pub mod users;
pub mod ws;

pub use app::{AppState, router};
pub use serve::{ServeError, ServeOptions, Server};

/// Version of the `surgmoe` binary, reported by `/api/health`.
pub const VERSION: &str = env!("CARGO_PKG_VERSION");
