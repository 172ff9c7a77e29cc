//! The stereo canvas and the phase timeline: decoding the stream's frames, and drawing the pair
//! (side by side, one eye or anaglyph) with the predicted trajectory and the stale veil, and the
//! timeline with its gaps and markers. Called on animation frames, only when what they show
//! changed (`redraw.rs`).

use super::*;

pub(super) async fn bitmap(jpeg: &[u8]) -> Result<web_sys::ImageBitmap, String> {
    let failed = |e: wasm_bindgen::JsValue| e.as_string().unwrap_or_else(|| format!("{e:?}"));
    let parts = js_sys::Array::of1(&js_sys::Uint8Array::from(jpeg));
    let options = web_sys::BlobPropertyBag::new();
    options.set_type("image/jpeg");
    let blob =
        web_sys::Blob::new_with_u8_array_sequence_and_options(&parts, &options).map_err(failed)?;
    let promise = web_sys::window()
        .ok_or("no window")?
        .create_image_bitmap_with_blob(&blob)
        .map_err(failed)?;
    wasm_bindgen_futures::JsFuture::from(promise)
        .await
        .map_err(|_| words::JPEG_DOES_NOT_DECODE.to_owned())?
        .dyn_into()
        .map_err(|_| words::NO_IMAGE.to_owned())
}

pub(super) async fn decode_pair(
    bytes: &[u8],
) -> Result<(web_sys::ImageBitmap, web_sys::ImageBitmap), String> {
    let frame = StereoFrame::decode(bytes).map_err(|e| words::not_a_stereo_frame(&e))?;
    let left = bitmap(frame.left_jpeg)
        .await
        .map_err(|e| words::eye_image("left", &e))?;
    let right = bitmap(frame.right_jpeg)
        .await
        .map_err(|e| words::eye_image("right", &e))?;
    Ok((left, right))
}

/// Draws the stereo pair, the predicted trajectory and the stale veil; returns how many of the
/// trajectory's points it drew (0: no overlay).
pub(super) fn draw_stereo(
    canvas: &web_sys::HtmlCanvasElement,
    store: &Store,
    mode: EyeMode,
) -> usize {
    let Some(ctx) = context(canvas) else { return 0 };
    let (Some(left), Some(right)) = (&store.left, &store.right) else {
        ctx.set_fill_style_str("#0b0f14");
        ctx.fill_rect(
            0.0,
            0.0,
            f64::from(canvas.width()),
            f64::from(canvas.height()),
        );
        ctx.set_fill_style_str("#8b98a5");
        ctx.set_font("20px system-ui");
        let _ = ctx.fill_text(words::WAITING_FOR_STREAM, 20.0, 40.0);
        return 0;
    };
    let (w, h) = (left.width(), left.height());
    let eyes = if mode == EyeMode::SideBySide { 2 } else { 1 };
    if canvas.width() != w * eyes || canvas.height() != h {
        canvas.set_width(w * eyes);
        canvas.set_height(h);
    }
    let (wf, hf) = (f64::from(w), f64::from(h));
    match mode {
        EyeMode::SideBySide => {
            let _ = ctx.draw_image_with_image_bitmap(left, 0.0, 0.0);
            let _ = ctx.draw_image_with_image_bitmap(right, wf, 0.0);
        }
        EyeMode::Left => {
            let _ = ctx.draw_image_with_image_bitmap(left, 0.0, 0.0);
        }
        EyeMode::Anaglyph => {
            // Red from the left eye, green and blue from the right.
            let _ = ctx.draw_image_with_image_bitmap(left, 0.0, 0.0);
            let l = ctx.get_image_data(0.0, 0.0, wf, hf).ok();
            let _ = ctx.draw_image_with_image_bitmap(right, 0.0, 0.0);
            if let (Some(l), Ok(r)) = (l, ctx.get_image_data(0.0, 0.0, wf, hf)) {
                let (lp, mut rp) = (l.data().0, r.data().0);
                for (i, px) in rp.chunks_exact_mut(4).enumerate() {
                    px[0] = lp[i * 4];
                }
                if let Ok(merged) = web_sys::ImageData::new_with_u8_clamped_array_and_sh(
                    wasm_bindgen::Clamped(&rp),
                    w,
                    h,
                ) {
                    let _ = ctx.put_image_data(&merged, 0.0, 0.0);
                }
            }
        }
    }
    let points = overlay(store).map_or(0, |prediction| draw_trajectory(&ctx, prediction, wf, hf));
    if veiled(store) {
        ctx.set_fill_style_str("rgba(40, 44, 52, 0.75)");
        ctx.fill_rect(0.0, 0.0, wf * f64::from(eyes), hf);
        ctx.set_fill_style_str("#f0b429");
        let unit = (hf / 96.0).max(1.0);
        let text = words::STALE_VEIL;
        // Sized to the picture's height, and shrunk to fit its width (one eye is half as wide).
        let mut size = 9.0 * unit;
        ctx.set_font(&format!("bold {size:.0}px system-ui"));
        let room = wf * f64::from(eyes) - 12.0 * unit;
        if let Ok(measured) = ctx.measure_text(text)
            && measured.width() > room
        {
            size *= room / measured.width();
            ctx.set_font(&format!("bold {size:.0}px system-ui"));
        }
        let _ = ctx.fill_text(text, 6.0 * unit, hf / 2.0);
    }
    points
}

/// The predicted trajectory, while it is the policy's current word: fresh, for a roll-out that
/// has not ended, over a picture that is not frozen (an old prediction over a live picture, or a
/// new one over an old picture, would mislead).
pub(super) fn overlay(store: &Store) -> Option<&Prediction> {
    let frozen = crate::picture::frozen_image(
        now_ms(),
        store
            .telemetry
            .as_ref()
            .and_then(|t| t.timing.as_ref())
            .and_then(|timing| timing.frame_age_ms),
        store.frame_changed_at_ms,
    )
    .is_some();
    let live_rollout = store
        .telemetry
        .as_ref()
        .and_then(|t| t.rollout.as_ref())
        .is_some_and(|r| !r.state.is_terminal());
    let fresh = store
        .prediction_at_ms
        .is_some_and(|at| now_ms() - at <= STALE_AFTER_MS);
    store
        .prediction
        .as_ref()
        .filter(|_| live_rollout && fresh && !frozen)
}

/// The stale veil: no telemetry for over half a second.
pub(super) fn veiled(store: &Store) -> bool {
    store
        .telemetry_at_ms
        .is_none_or(|at| now_ms() - at > STALE_AFTER_MS)
}

/// What the stereo canvas would show now, to redraw it only when that changes.
pub(super) fn stereo_key(
    store: &Store,
    mode: EyeMode,
    canvas: &web_sys::HtmlCanvasElement,
) -> StereoKey {
    StereoKey {
        frames_shown: store.frames_shown,
        mode: mode as u8,
        overlay: overlay(store).and(store.prediction_at_ms.map(f64::to_bits)),
        stale: veiled(store),
        size: (canvas.width(), canvas.height()),
    }
}

pub(super) fn draw_trajectory(
    ctx: &web_sys::CanvasRenderingContext2d,
    prediction: &Prediction,
    w: f64,
    h: f64,
) -> usize {
    let Some(pixels) = &prediction.pixels_left else {
        return 0;
    };
    // Sizes in canvas pixels, which the page scales: relative to the image.
    let unit = (h / 96.0).max(1.0);
    ctx.set_line_width(1.5 * unit);
    let mut previous: Option<(f64, f64)> = None;
    for (j, pixel) in pixels.iter().enumerate() {
        let Some([u, v]) = pixel else {
            previous = None;
            continue;
        };
        let point = (f64::from(*u) * w, f64::from(*v) * h);
        let phase = prediction.phase_probs.get(j).map_or(0, argmax);
        if let Some((x, y)) = previous {
            ctx.set_stroke_style_str(phase_colour(phase));
            ctx.begin_path();
            ctx.move_to(x, y);
            ctx.line_to(point.0, point.1);
            ctx.stroke();
        }
        previous = Some(point);
    }
    // The gripper prediction beside the tip (the chunk's first point).
    if let (Some(Some([u, v])), Some(p)) = (pixels.first(), prediction.gripper_prob.first()) {
        let (x, y) = (f64::from(*u) * w, f64::from(*v) * h);
        ctx.set_fill_style_str(if *p > 0.5 { "#f85149" } else { "#e6edf3" });
        ctx.begin_path();
        let _ = ctx.arc(x, y, 2.5 * unit, 0.0, std::f64::consts::TAU);
        ctx.fill();
        ctx.set_font(&format!("bold {:.0}px system-ui", 7.0 * unit));
        let _ = ctx.fill_text(&words::grip(*p), x + 4.0 * unit, y - 3.0 * unit);
    }
    pixels.iter().flatten().count()
}

pub(super) fn draw_timeline(canvas: &web_sys::HtmlCanvasElement, store: &Store) {
    let Some(ctx) = context(canvas) else { return };
    let (w, h) = (f64::from(canvas.width()), f64::from(canvas.height()));
    ctx.set_fill_style_str("#0b0f14");
    ctx.fill_rect(0.0, 0.0, w, h);
    let now = now_ms();
    let x_of = |t: f64| w - (now - t) / (TIMELINE_S * 1e3) * w;
    // Top: the phase the gate predicts; beneath it, the labeller's.
    let samples: Vec<&(f64, Option<u8>, Option<u8>)> = store.timeline.iter().collect();
    let band = |x0: f64, x1: f64, predicted: Option<u8>, labelled: Option<u8>| {
        if let Some(p) = predicted {
            ctx.set_fill_style_str(phase_colour(p));
            ctx.fill_rect(x0, 3.0, (x1 - x0).max(1.0), h * 0.42);
        }
        if let Some(l) = labelled {
            ctx.set_fill_style_str(phase_colour(l));
            ctx.fill_rect(x0, h * 0.5, (x1 - x0).max(1.0), h * 0.22);
        }
    };
    // A sample stands for the time until the next one, but not across an outage: a gap in
    // telemetry stays a gap (hatched), not a phase painted over time nobody saw.
    let gap = |x0: f64, x1: f64| {
        ctx.set_fill_style_str("#2a3440");
        let mut x = x0;
        while x < x1 {
            ctx.fill_rect(x, 3.0, 2.0_f64.min(x1 - x), h * 0.72);
            x += 6.0;
        }
    };
    for pair in samples.windows(2) {
        let (a, b) = (pair[0], pair[1]);
        if b.0 - a.0 > TIMELINE_GAP_MS {
            band(x_of(a.0), x_of(a.0 + TIMELINE_GAP_MS / 2.0), a.1, a.2);
            gap(x_of(a.0 + TIMELINE_GAP_MS / 2.0), x_of(b.0));
        } else {
            band(x_of(a.0), x_of(b.0), a.1, a.2);
        }
    }
    if let Some(last) = samples.last() {
        if now - last.0 > TIMELINE_GAP_MS {
            band(
                x_of(last.0),
                x_of(last.0 + TIMELINE_GAP_MS / 2.0),
                last.1,
                last.2,
            );
            gap(x_of(last.0 + TIMELINE_GAP_MS / 2.0), w);
        } else {
            band(x_of(last.0), w, last.1, last.2);
        }
    }
    // Markers: a thin line through the bands and a shape at the top, so colour is not the
    // only thing that tells an approval (triangle) from a hold (diamond) and a fault (cross).
    for (t, code) in &store.markers {
        let marker = Marker::of(code);
        let x = x_of(*t);
        ctx.set_fill_style_str(marker.colour());
        ctx.set_stroke_style_str(marker.colour());
        ctx.fill_rect(x - 1.0, 0.0, 2.0, h);
        let r = 7.0;
        ctx.begin_path();
        match marker {
            Marker::Approval => {
                ctx.move_to(x, 1.0);
                ctx.line_to(x + r, 1.0 + 2.0 * r);
                ctx.line_to(x - r, 1.0 + 2.0 * r);
                ctx.close_path();
                ctx.fill();
            }
            Marker::Hold => {
                ctx.move_to(x, 1.0);
                ctx.line_to(x + r, 1.0 + r);
                ctx.line_to(x, 1.0 + 2.0 * r);
                ctx.line_to(x - r, 1.0 + r);
                ctx.close_path();
                ctx.fill();
            }
            Marker::Fault => {
                ctx.set_line_width(3.0);
                ctx.move_to(x - r, 1.0);
                ctx.line_to(x + r, 1.0 + 2.0 * r);
                ctx.move_to(x + r, 1.0);
                ctx.line_to(x - r, 1.0 + 2.0 * r);
                ctx.stroke();
            }
        }
    }
    ctx.set_fill_style_str("#8b98a5");
    ctx.set_font("12px system-ui");
    let _ = ctx.fill_text(&words::timeline_start(TIMELINE_S), 4.0, h - 4.0);
    let _ = ctx.fill_text(words::TIMELINE_NOW, w - 30.0, h - 4.0);
}
