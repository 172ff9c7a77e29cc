//! REST resources under `/api`, one module per resource (DESIGN §9).

pub mod metrics;
pub mod rollouts;
