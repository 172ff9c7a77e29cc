//! surgmoe-server: the axum application behind the `surgmoe` binary.
//!
//! [`app::router`] builds the HTTP application (console assets, REST API); [`serve::Server`]
//! checks the console is built, binds the address and runs it until shutdown; [`generate`] turns
//! the phantom's expert demonstrations into LeRobot datasets.

pub mod app;
pub mod generate;
pub mod serve;
pub mod users;

pub use app::{AppState, router};
pub use serve::{ServeError, ServeOptions, Server};

/// Version of the `surgmoe` binary, reported by `/api/health`.
pub const VERSION: &str = env!("CARGO_PKG_VERSION");
