//! The review page's plots on one time axis: a left margin for the value axis, a bottom one for
//! the time axis, the cursor, supervisor events as marked ticks, and a shaded span (the gripper
//! closed). Every plot and the phase bands share [`LEFT`] and [`RIGHT`], so a frame sits at the
//! same x in all of them and a click on any one scrubs to the same frame.

use crate::axes::{label, ticks};
use crate::canvas::context;

/// Canvas pixels left of the plotting area (the value axis' labels).
pub const LEFT: f64 = 64.0;
/// Canvas pixels right of it.
pub const RIGHT: f64 = 12.0;
/// Canvas pixels below it (the time axis' labels), on plots that show the time axis.
const BOTTOM: f64 = 18.0;
const TOP: f64 = 8.0;
const BACKGROUND: &str = "#0b0f14";
const GRID: &str = "#26303b";
const TEXT: &str = "#9aa7b4";

/// One line of a plot.
pub struct Line<'a> {
    pub values: &'a [f64],
    pub colour: &'a str,
}

/// What a plot shows.
pub struct Plot<'a> {
    pub lines: &'a [Line<'a>],
    /// The value axis' unit, written at its top ("mm", "p").
    pub unit: &'a str,
    /// A fixed value range (probabilities: 0..1); `None`: the lines' own.
    pub range: Option<(f64, f64)>,
    /// Frames the width spans, and their rate (for the time axis).
    pub frames: usize,
    pub fps: f64,
    pub cursor: usize,
    /// Frames shaded from top to bottom (the gripper closed).
    pub shaded: Option<&'a [bool]>,
    /// Frames with a supervisor event (drawn as ▼ ticks).
    pub events: &'a [usize],
    /// A horizontal reference line (the gripper's 0.5 threshold).
    pub reference: Option<f64>,
}

/// The x of frame `t` on a canvas `w` wide spanning `frames`.
pub fn x_of(t: f64, w: f64, frames: usize) -> f64 {
    LEFT + t / frames.max(1) as f64 * (w - LEFT - RIGHT)
}

/// The plotting area's left edge and width in CSS pixels of a canvas shown `client_width` wide
/// (for scrubbing).
pub fn css_area(canvas: &web_sys::HtmlCanvasElement) -> (f64, f64) {
    let scale = f64::from(canvas.client_width()) / f64::from(canvas.width().max(1));
    (
        LEFT * scale,
        (f64::from(canvas.width()) - LEFT - RIGHT) * scale,
    )
}

/// Draws the events' ticks: a ▼ at the top of each, a thin line down.
pub fn draw_events(
    ctx: &web_sys::CanvasRenderingContext2d,
    events: &[usize],
    w: f64,
    h: f64,
    frames: usize,
) {
    ctx.set_fill_style_str("#f0e442");
    ctx.set_stroke_style_str("rgba(240, 228, 66, 0.6)");
    ctx.set_line_width(1.0);
    for t in events {
        let x = x_of(*t as f64, w, frames);
        ctx.begin_path();
        ctx.move_to(x - 5.0, 0.0);
        ctx.line_to(x + 5.0, 0.0);
        ctx.line_to(x, 8.0);
        ctx.close_path();
        ctx.fill();
        ctx.begin_path();
        ctx.move_to(x, 8.0);
        ctx.line_to(x, h);
        ctx.stroke();
    }
}

/// Draws the cursor.
pub fn draw_cursor(
    ctx: &web_sys::CanvasRenderingContext2d,
    cursor: usize,
    w: f64,
    h: f64,
    frames: usize,
) {
    ctx.set_fill_style_str("#ffffff");
    ctx.fill_rect(x_of(cursor as f64, w, frames) - 1.0, 0.0, 2.0, h);
}

pub fn draw(canvas: &web_sys::HtmlCanvasElement, plot: &Plot<'_>) {
    let Some(ctx) = context(canvas) else {
        return;
    };
    let (w, h) = (f64::from(canvas.width()), f64::from(canvas.height()));
    ctx.set_fill_style_str(BACKGROUND);
    ctx.fill_rect(0.0, 0.0, w, h);
    let (top, bottom) = (TOP, h - BOTTOM);
    let frames = plot.frames.max(1);
    if let Some(shaded) = plot.shaded {
        ctx.set_fill_style_str("rgba(139, 152, 165, 0.25)");
        let step = (w - LEFT - RIGHT) / frames as f64;
        for (t, on) in shaded.iter().enumerate() {
            if *on {
                ctx.fill_rect(x_of(t as f64, w, frames), top, step.max(1.0), bottom - top);
            }
        }
    }
    let (lo, hi) = plot.range.unwrap_or_else(|| {
        plot.lines
            .iter()
            .flat_map(|l| l.values.iter().copied())
            .filter(|v| v.is_finite())
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| {
                (a.min(v), b.max(v))
            })
    });
    let marks = ticks(lo, hi, 4);
    let (lo, hi) = match (marks.first(), marks.last()) {
        (Some(a), Some(b)) if b > a => (*a, *b),
        _ => (0.0, 1.0),
    };
    let y_of = |v: f64| bottom - (v - lo) / (hi - lo) * (bottom - top);
    let step = marks.get(1).zip(marks.first()).map_or(1.0, |(b, a)| b - a);
    ctx.set_font("12px system-ui, sans-serif");
    ctx.set_line_width(1.0);
    for mark in &marks {
        let y = y_of(*mark);
        ctx.set_stroke_style_str(GRID);
        ctx.begin_path();
        ctx.move_to(LEFT, y);
        ctx.line_to(w - RIGHT, y);
        ctx.stroke();
        ctx.set_fill_style_str(TEXT);
        let _ = ctx.fill_text(&label(*mark, step), 4.0, y + 4.0);
    }
    // The unit sits in the corner below the value axis, where no tick label goes.
    ctx.set_fill_style_str(TEXT);
    let _ = ctx.fill_text(plot.unit, 4.0, h - 4.0);
    // The time axis: seconds from the episode's start.
    let duration = frames as f64 / plot.fps.max(1e-9);
    let seconds = ticks(0.0, duration, 8);
    let second_step = seconds.get(1).copied().unwrap_or(1.0);
    for s in seconds.iter().filter(|s| **s <= duration + 1e-9) {
        let x = x_of(s * plot.fps, w, frames);
        ctx.set_stroke_style_str(GRID);
        ctx.begin_path();
        ctx.move_to(x, top);
        ctx.line_to(x, bottom);
        ctx.stroke();
        ctx.set_fill_style_str(TEXT);
        let _ = ctx.fill_text(&format!("{} s", label(*s, second_step)), x + 2.0, h - 4.0);
    }
    if let Some(reference) = plot.reference {
        ctx.set_stroke_style_str("#6e7b88");
        let _ = ctx.set_line_dash(&js_sys::Array::of2(&4.0.into(), &4.0.into()));
        ctx.begin_path();
        ctx.move_to(LEFT, y_of(reference));
        ctx.line_to(w - RIGHT, y_of(reference));
        ctx.stroke();
        let _ = ctx.set_line_dash(&js_sys::Array::new());
    }
    ctx.set_line_width(2.0);
    for line in plot.lines {
        ctx.set_stroke_style_str(line.colour);
        ctx.begin_path();
        let mut pen_down = false;
        for (t, v) in line.values.iter().enumerate() {
            if !v.is_finite() {
                pen_down = false;
                continue;
            }
            let (x, y) = (x_of(t as f64, w, frames), y_of(*v));
            if pen_down {
                ctx.line_to(x, y);
            } else {
                ctx.move_to(x, y);
            }
            pen_down = true;
        }
        ctx.stroke();
    }
    draw_events(&ctx, plot.events, w, h, frames);
    draw_cursor(&ctx, plot.cursor, w, h, frames);
}
