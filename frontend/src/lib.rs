//! The surgmoe OR console. Browser-only (see `scripts/build-frontend`), except the deadman's
//! logic and the frozen-picture check, which build everywhere so their tests run natively.

pub mod deadman;
pub mod picture;

#[cfg(target_arch = "wasm32")]
mod api;
#[cfg(target_arch = "wasm32")]
mod app;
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
