//! The surgmoe OR console. Browser-only (see `scripts/build-frontend`), except the logic that
//! decides what it shows and sends — the deadman, the frozen-picture check, Approve's hold, the
//! alerts, the notices, the palette, the reconnect schedule, when to redraw, the review's keys
//! and its CSV export — which builds everywhere so its tests run natively.

pub mod alerts;
pub mod approval;
pub mod deadman;
pub mod export;
pub mod notices;
pub mod palette;
pub mod picture;
pub mod reconnect;
pub mod redraw;
pub mod scrub;
pub mod text;

#[cfg(target_arch = "wasm32")]
mod api;
#[cfg(target_arch = "wasm32")]
mod app;
#[cfg(target_arch = "wasm32")]
mod canvas;
#[cfg(target_arch = "wasm32")]
mod live;
#[cfg(target_arch = "wasm32")]
mod review;

/// Entry point called by the wasm-bindgen glue when `static/index.html` loads the module.
#[cfg(target_arch = "wasm32")]
#[wasm_bindgen::prelude::wasm_bindgen(start)]
pub fn start() {
    console_error_panic_hook::set_once();
    leptos::mount::mount_to_body(app::App);
}
