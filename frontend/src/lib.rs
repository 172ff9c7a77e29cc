//! The surgmoe OR console. Browser-only (see `scripts/build-frontend`), except the logic that
//! decides what it shows and sends — the deadman, the frozen-picture check, Approve's hold, the
//! alerts, the notices, the palette, the reconnect schedule, when to redraw, the review's keys,
//! its playback and prefetch, its plots' axes, its words, its readout and CSV export — which
//! builds everywhere so its tests run natively.

pub mod alerts;
pub mod app_words;
pub mod approval;
pub mod axes;
pub mod deadman;
pub mod export;
pub mod notices;
pub mod palette;
pub mod picture;
pub mod playback;
pub mod reconnect;
pub mod redraw;
pub mod review_words;
pub mod scrub;
pub mod text;

#[cfg(target_arch = "wasm32")]
mod api;
#[cfg(target_arch = "wasm32")]
mod app;
#[cfg(target_arch = "wasm32")]
mod canvas;
#[cfg(target_arch = "wasm32")]
mod compare;
#[cfg(target_arch = "wasm32")]
mod flagging;
#[cfg(target_arch = "wasm32")]
mod frames;
#[cfg(target_arch = "wasm32")]
mod live;
#[cfg(target_arch = "wasm32")]
mod plot;
#[cfg(target_arch = "wasm32")]
mod review;

/// Entry point called by the wasm-bindgen glue when `static/index.html` loads the module.
#[cfg(target_arch = "wasm32")]
#[wasm_bindgen::prelude::wasm_bindgen(start)]
pub fn start() {
    console_error_panic_hook::set_once();
    leptos::mount::mount_to_body(app::App);
}
