//! WebSockets: `/ws/stream` (video, telemetry, predictions, events) and `/ws/control` (deadman,
//! approve, abort), one module each (DESIGN §9).

pub mod control;
pub mod stream;
