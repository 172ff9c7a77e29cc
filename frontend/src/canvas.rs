//! Drawing helpers the live view and the review page share.

use wasm_bindgen::JsCast as _;

/// The 2-D context of a canvas.
pub fn context(canvas: &web_sys::HtmlCanvasElement) -> Option<web_sys::CanvasRenderingContext2d> {
    canvas.get_context("2d").ok()??.dyn_into().ok()
}
