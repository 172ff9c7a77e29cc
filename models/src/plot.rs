//! PNG figures for training and evaluation reports: the gate's confusion matrix (the paper's
//! fig. 6), expert utilisation against the phase frequencies (fig. 7) and line charts with
//! optional error bars (training curves, the data-scaling curve of fig. 5). Text is drawn with
//! the public-domain 8x8 bitmap font of `font8x8`; numbers inside cells with a 3x5 digit font.

use image::{Rgb, RgbImage};

const DIGITS: [[u8; 5]; 10] = [
    [0b111, 0b101, 0b101, 0b101, 0b111],
    [0b010, 0b110, 0b010, 0b010, 0b111],
    [0b111, 0b001, 0b111, 0b100, 0b111],
    [0b111, 0b001, 0b111, 0b001, 0b111],
    [0b101, 0b101, 0b111, 0b001, 0b001],
    [0b111, 0b100, 0b111, 0b001, 0b111],
    [0b111, 0b100, 0b111, 0b101, 0b111],
    [0b111, 0b001, 0b001, 0b001, 0b001],
    [0b111, 0b101, 0b111, 0b101, 0b111],
    [0b111, 0b101, 0b111, 0b001, 0b111],
];

fn fill(img: &mut RgbImage, x0: u32, y0: u32, w: u32, h: u32, colour: [u8; 3]) {
    for y in y0..(y0 + h).min(img.height()) {
        for x in x0..(x0 + w).min(img.width()) {
            img.put_pixel(x, y, Rgb(colour));
        }
    }
}

/// Draws a non-negative integer with its top-left corner at (x, y), `scale` pixels per font pixel.
fn number(img: &mut RgbImage, value: u32, x: u32, y: u32, scale: u32, colour: [u8; 3]) {
    for (i, ch) in value.to_string().bytes().enumerate() {
        let glyph = DIGITS[usize::from(ch - b'0')];
        for (row, bits) in glyph.iter().enumerate() {
            for col in 0..3u32 {
                if bits & (0b100 >> col) != 0 {
                    fill(
                        img,
                        x + i as u32 * 4 * scale + col * scale,
                        y + row as u32 * scale,
                        scale,
                        scale,
                        colour,
                    );
                }
            }
        }
    }
}

/// Short phase names for figure labels (the protocol's phase order).
const PHASE_LABELS: [&str; 5] = ["Idle", "Approach", "Hold", "Retract", "Tension"];
/// The same, short enough for a 48-pixel column.
const PHASE_ABBREVIATIONS: [&str; 5] = ["Idle", "Appr", "Hold", "Retr", "Tens"];
const INK: [u8; 3] = [30, 30, 40];
const GRID: [u8; 3] = [225, 225, 230];

/// The set pixels of `text` in the 8x8 font: (glyph index, row, column).
fn glyph_pixels(text: &str) -> impl Iterator<Item = (i64, i64, i64)> + '_ {
    text.chars().enumerate().flat_map(|(i, ch)| {
        let glyph = font8x8::legacy::BASIC_LEGACY[if ch.is_ascii() {
            ch as usize
        } else {
            b'?' as usize
        }];
        (0..8usize).flat_map(move |row| {
            (0..8i64)
                .filter(move |col| glyph[row] & (1 << col) != 0)
                .map(move |col| (i as i64, row as i64, col))
        })
    })
}

/// Draws ASCII `text` (anything else as '?') with its top-left corner at (x, y).
pub fn text(img: &mut RgbImage, text: &str, x: i64, y: i64, scale: u32, colour: [u8; 3]) {
    let s = i64::from(scale);
    for (i, row, col) in glyph_pixels(text) {
        fill_signed(img, x + (i * 8 + col) * s, y + row * s, s, s, colour);
    }
}

/// Text turned 90 degrees counter-clockwise (read bottom to top), its first glyph's bottom-left
/// corner at (x, y).
fn text_vertical(img: &mut RgbImage, text: &str, x: i64, y: i64, scale: u32, colour: [u8; 3]) {
    let s = i64::from(scale);
    for (i, row, col) in glyph_pixels(text) {
        fill_signed(img, x + row * s, y - (i * 8 + col + 1) * s, s, s, colour);
    }
}

/// Width in pixels of `text` drawn at `scale`.
fn text_width(text: &str, scale: u32) -> i64 {
    text.chars().count() as i64 * 8 * i64::from(scale)
}

fn fill_signed(img: &mut RgbImage, x0: i64, y0: i64, w: i64, h: i64, colour: [u8; 3]) {
    let (iw, ih) = (i64::from(img.width()), i64::from(img.height()));
    for y in y0.max(0)..(y0 + h).min(ih) {
        for x in x0.max(0)..(x0 + w).min(iw) {
            img.put_pixel(x as u32, y as u32, Rgb(colour));
        }
    }
}

/// A line `thickness` pixels wide from (x0, y0) to (x1, y1).
fn line(
    img: &mut RgbImage,
    (x0, y0): (f64, f64),
    (x1, y1): (f64, f64),
    thickness: i64,
    colour: [u8; 3],
) {
    if !(x0.is_finite() && y0.is_finite() && x1.is_finite() && y1.is_finite()) {
        return;
    }
    let steps = (x1 - x0).abs().max((y1 - y0).abs()).ceil().max(1.0) as i64;
    for i in 0..=steps {
        let t = i as f64 / steps as f64;
        let x = (x0 + (x1 - x0) * t).round() as i64 - thickness / 2;
        let y = (y0 + (y1 - y0) * t).round() as i64 - thickness / 2;
        fill_signed(img, x, y, thickness, thickness, colour);
    }
}

/// Row-normalised confusion matrix (rows: true phase, columns: predicted), percentages in cells,
/// phase names on both axes.
pub fn confusion_png(matrix: &[[u64; 5]; 5]) -> RgbImage {
    let cell = 48u32;
    let (left, top) = (84u32, 40u32);
    let mut img = RgbImage::from_pixel(
        left + cell * 5 + 8,
        top + cell * 5 + 28,
        Rgb([255, 255, 255]),
    );
    text(&mut img, "gate (predicted)", i64::from(left), 6, 1, INK);
    text(
        &mut img,
        "true phase: rows, % of row",
        i64::from(left),
        i64::from(top + cell * 5 + 12),
        1,
        INK,
    );
    for (c, name) in PHASE_ABBREVIATIONS.iter().enumerate() {
        let x = i64::from(left + c as u32 * cell) + (i64::from(cell) - text_width(name, 1)) / 2;
        text(&mut img, name, x, i64::from(top) - 14, 1, INK);
    }
    for (r, row) in matrix.iter().enumerate() {
        let total: u64 = row.iter().sum();
        text(
            &mut img,
            PHASE_LABELS[r],
            4,
            i64::from(top + r as u32 * cell + cell / 2 - 4),
            1,
            INK,
        );
        for (c, count) in row.iter().enumerate() {
            let share = if total == 0 {
                0.0
            } else {
                *count as f64 / total as f64
            };
            let shade = (255.0 - share * 200.0) as u8;
            let (x, y) = (left + c as u32 * cell, top + r as u32 * cell);
            fill(&mut img, x, y, cell - 2, cell - 2, [shade, shade, 255]);
            let text = if share > 0.6 {
                [255, 255, 255]
            } else {
                [20, 20, 60]
            };
            number(
                &mut img,
                (share * 100.0).round() as u32,
                x + 8,
                y + 16,
                3,
                text,
            );
        }
    }
    img
}

/// Two bars per phase: the share of chunk steps the gate routed to that phase's expert (blue)
/// and the share of frames labelled with the phase (grey), the paper's fig. 7 claim being that
/// the first follows the second. Shares in percent above the bars.
pub fn utilisation_png(shares: &[f64; 5], phase_shares: &[f64; 5]) -> RgbImage {
    let (bar, gap, height, top) = (30u32, 24u32, 200u32, 56u32);
    let group = 2 * bar + gap;
    let width = 5 * group + gap;
    let mut img = RgbImage::from_pixel(width, top + height + 40, Rgb([255, 255, 255]));
    // The tallest bar takes 90 % of the height (the shares are far below 100 % each).
    let largest = shares
        .iter()
        .chain(phase_shares)
        .filter(|v| v.is_finite())
        .fold(0.0f64, |a, &b| a.max(b))
        .max(0.05);
    let scale = 0.9 / largest.min(1.0);
    fill(&mut img, gap, 8, 10, 10, [70, 110, 200]);
    text(
        &mut img,
        "expert utilisation",
        i64::from(gap + 16),
        9,
        1,
        INK,
    );
    fill(&mut img, gap, 24, 10, 10, [170, 170, 175]);
    text(
        &mut img,
        "phase frequency (labels)",
        i64::from(gap + 16),
        25,
        1,
        INK,
    );
    for i in 0..5 {
        let x = gap + i as u32 * group;
        for (j, (share, colour)) in [
            (shares[i], [70, 110, 200]),
            (phase_shares[i], [170, 170, 175]),
        ]
        .into_iter()
        .enumerate()
        {
            let share = if share.is_finite() {
                share.clamp(0.0, 1.0)
            } else {
                0.0
            };
            let h = (share * scale * f64::from(height)).min(f64::from(height)) as u32;
            let bx = x + j as u32 * bar;
            fill(&mut img, bx, top + height - h, bar - 2, h.max(1), colour);
            number(
                &mut img,
                (share * 100.0).round() as u32,
                bx + 2,
                (top + height - h).saturating_sub(14),
                2,
                INK,
            );
        }
        let name = PHASE_LABELS[i];
        let cx = i64::from(x + bar) - text_width(name, 1) / 2;
        text(&mut img, name, cx, i64::from(top + height + 10), 1, INK);
    }
    img
}

/// Share of each row's total in a confusion matrix: the true phases' frequencies.
pub fn row_shares(matrix: &[[u64; 5]; 5]) -> [f64; 5] {
    let total: u64 = matrix.iter().flatten().sum();
    let mut out = [0.0; 5];
    for (o, row) in out.iter_mut().zip(matrix) {
        *o = row.iter().sum::<u64>() as f64 / (total as f64).max(1.0);
    }
    out
}

/// Colours for chart series, in order.
pub const PALETTE: [[u8; 3]; 6] = [
    [40, 90, 200],
    [220, 90, 40],
    [40, 150, 70],
    [150, 60, 170],
    [120, 120, 120],
    [200, 160, 20],
];

/// One line of a [`Chart`].
#[derive(Debug, Clone, PartialEq)]
pub struct Series {
    pub name: String,
    pub colour: [u8; 3],
    /// (x, y) points in drawing order; non-finite points are skipped.
    pub points: Vec<(f64, f64)>,
    /// Empty, or one (low, high) interval per point, drawn as an error bar.
    pub intervals: Vec<(f64, f64)>,
    /// Draw a marker at every point.
    pub markers: bool,
}

/// A line chart: axes with round-number ticks, a legend, a title and axis labels.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Chart {
    pub title: String,
    pub x_label: String,
    pub y_label: String,
    /// Fixed axis ranges; the data's (padded) otherwise.
    pub x_range: Option<(f64, f64)>,
    pub y_range: Option<(f64, f64)>,
    pub series: Vec<Series>,
}

/// A round tick spacing giving about `target` ticks over `span`.
fn tick_step(span: f64, target: f64) -> f64 {
    let raw = (span / target).max(f64::MIN_POSITIVE);
    let magnitude = 10f64.powf(raw.log10().floor());
    let n = raw / magnitude;
    let m = if n < 1.5 {
        1.0
    } else if n < 3.0 {
        2.0
    } else if n < 7.0 {
        5.0
    } else {
        10.0
    };
    m * magnitude
}

fn tick_label(value: f64, step: f64) -> String {
    let decimals = (-step.log10().floor()).max(0.0) as usize;
    let text = format!("{value:.decimals$}");
    if text == "-0" { "0".to_owned() } else { text }
}

/// The data's range along one axis (points and intervals), padded by 5 %, never empty.
fn data_range(values: impl Iterator<Item = f64>) -> (f64, f64) {
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for v in values.filter(|v| v.is_finite()) {
        lo = lo.min(v);
        hi = hi.max(v);
    }
    if !lo.is_finite() {
        return (0.0, 1.0);
    }
    if hi - lo < 1e-12 {
        let pad = if lo.abs() > 1e-12 {
            lo.abs() * 0.5
        } else {
            1.0
        };
        return (lo - pad, hi + pad);
    }
    let pad = (hi - lo) * 0.05;
    (lo - pad, hi + pad)
}

/// Where the legend goes: the plot corner (top right, top left, bottom right, bottom left, the
/// first on a tie) whose legend box covers the fewest samples of the drawn data (points,
/// interval ends and points along each line). Returns the legend's text column and first row.
fn legend_corner(
    chart: &Chart,
    to_px: &dyn Fn(f64, f64) -> (f64, f64),
    (left, top, pw, ph): (f64, f64, f64, f64),
    (width, height): (f64, f64),
) -> (i64, i64) {
    let mut samples = Vec::new();
    for series in &chart.series {
        let finite = |&(x, y): &(f64, f64)| x.is_finite() && y.is_finite();
        samples.extend(
            series
                .points
                .iter()
                .filter(|p| finite(p))
                .map(|&(x, y)| to_px(x, y)),
        );
        // Along the lines as drawn: a non-finite point breaks its line.
        for pair in series.points.windows(2) {
            if !(finite(&pair[0]) && finite(&pair[1])) {
                continue;
            }
            let (a, b) = (to_px(pair[0].0, pair[0].1), to_px(pair[1].0, pair[1].1));
            for k in 1..16 {
                let t = f64::from(k) / 16.0;
                samples.push((a.0 + (b.0 - a.0) * t, a.1 + (b.1 - a.1) * t));
            }
        }
        for (i, &(lo, hi)) in series.intervals.iter().enumerate() {
            if let Some(&(x, _)) = series.points.get(i)
                && x.is_finite()
                && lo.is_finite()
                && hi.is_finite()
            {
                samples.push(to_px(x, lo));
                samples.push(to_px(x, hi));
            }
        }
    }
    // Box corners (x0, y0) of the legend, 6 px inside the plot's edges.
    let (x_right, x_left) = (left + pw - 6.0 - width, left + 10.0);
    let (y_top, y_bottom) = (top + 3.0, top + ph - 6.0 - height);
    let corners = [
        (x_right, y_top),
        (x_left, y_top),
        (x_right, y_bottom),
        (x_left, y_bottom),
    ];
    let covered = |(x0, y0): (f64, f64)| {
        samples
            .iter()
            .filter(|(x, y)| {
                *x >= x0 - 4.0
                    && *x <= x0 + width + 4.0
                    && *y >= y0 - 4.0
                    && *y <= y0 + height + 4.0
            })
            .count()
    };
    // `min_by_key` keeps the first of equal minima: the order above breaks ties.
    let best = corners
        .into_iter()
        .min_by_key(|&corner| covered(corner))
        .unwrap_or(corners[0]);
    // The text column sits 4 px right of the box's left edge, the first row 3 px below its top.
    (best.0 as i64 + 4, best.1 as i64 + 3)
}

/// Renders `chart` into a `width` x `height` image.
pub fn line_chart_png(chart: &Chart, width: u32, height: u32) -> RgbImage {
    let mut img = RgbImage::from_pixel(width.max(200), height.max(150), Rgb([255, 255, 255]));
    let (w, h) = (f64::from(img.width()), f64::from(img.height()));
    let (left, right, top, bottom) = (76.0, 16.0, 34.0, 48.0);
    let (pw, ph) = (w - left - right, h - top - bottom);
    let x_range = chart.x_range.unwrap_or_else(|| {
        data_range(
            chart
                .series
                .iter()
                .flat_map(|s| s.points.iter().map(|p| p.0)),
        )
    });
    let y_range = chart.y_range.unwrap_or_else(|| {
        data_range(chart.series.iter().flat_map(|s| {
            s.points
                .iter()
                .map(|p| p.1)
                .chain(s.intervals.iter().flat_map(|i| [i.0, i.1]))
        }))
    });
    let to_px = |x: f64, y: f64| {
        (
            left + (x - x_range.0) / (x_range.1 - x_range.0) * pw,
            top + ph - (y - y_range.0) / (y_range.1 - y_range.0) * ph,
        )
    };
    // Grid and ticks.
    let x_step = tick_step(x_range.1 - x_range.0, 6.0);
    let mut x = (x_range.0 / x_step).ceil() * x_step;
    while x <= x_range.1 + x_step * 1e-9 {
        let (px, _) = to_px(x, y_range.0);
        line(&mut img, (px, top), (px, top + ph), 1, GRID);
        let label = tick_label(x, x_step);
        text(
            &mut img,
            &label,
            px as i64 - text_width(&label, 1) / 2,
            (top + ph + 6.0) as i64,
            1,
            INK,
        );
        x += x_step;
    }
    let y_step = tick_step(y_range.1 - y_range.0, 5.0);
    let mut y = (y_range.0 / y_step).ceil() * y_step;
    while y <= y_range.1 + y_step * 1e-9 {
        let (_, py) = to_px(x_range.0, y);
        line(&mut img, (left, py), (left + pw, py), 1, GRID);
        let label = tick_label(y, y_step);
        text(
            &mut img,
            &label,
            left as i64 - 6 - text_width(&label, 1),
            py as i64 - 4,
            1,
            INK,
        );
        y += y_step;
    }
    line(&mut img, (left, top + ph), (left + pw, top + ph), 1, INK);
    line(&mut img, (left, top), (left, top + ph), 1, INK);
    text(&mut img, &chart.title, left as i64, 10, 1, INK);
    text(
        &mut img,
        &chart.x_label,
        (left + pw / 2.0) as i64 - text_width(&chart.x_label, 1) / 2,
        (h - 18.0) as i64,
        1,
        INK,
    );
    text_vertical(
        &mut img,
        &chart.y_label,
        8,
        (top + ph / 2.0) as i64 + text_width(&chart.y_label, 1) / 2,
        1,
        INK,
    );
    // Series.
    let inside = |(px, py): (f64, f64)| {
        px >= left - 1.0 && px <= left + pw + 1.0 && py >= top - 1.0 && py <= top + ph + 1.0
    };
    for series in &chart.series {
        let mut previous: Option<(f64, f64)> = None;
        for (i, &(x, y)) in series.points.iter().enumerate() {
            if !(x.is_finite() && y.is_finite()) {
                previous = None;
                continue;
            }
            let p = to_px(x, y);
            if let Some(q) = previous
                && inside(p)
                && inside(q)
            {
                line(&mut img, q, p, 2, series.colour);
            }
            if let Some(&(lo, hi)) = series.intervals.get(i)
                && lo.is_finite()
                && hi.is_finite()
            {
                let (a, b) = (to_px(x, lo), to_px(x, hi));
                line(&mut img, a, b, 1, series.colour);
                line(
                    &mut img,
                    (a.0 - 5.0, a.1),
                    (a.0 + 5.0, a.1),
                    1,
                    series.colour,
                );
                line(
                    &mut img,
                    (b.0 - 5.0, b.1),
                    (b.0 + 5.0, b.1),
                    1,
                    series.colour,
                );
            }
            if series.markers && inside(p) {
                fill_signed(
                    &mut img,
                    p.0 as i64 - 3,
                    p.1 as i64 - 3,
                    7,
                    7,
                    series.colour,
                );
            }
            previous = Some(p);
        }
    }
    // Legend inside the plot, in the corner where it hides the least of the data.
    let legend_width = chart
        .series
        .iter()
        .map(|s| text_width(&s.name, 1))
        .max()
        .unwrap_or(0)
        + 28;
    let legend_height = chart.series.len() as i64 * 14;
    let (lx, top_y) = legend_corner(
        chart,
        &to_px,
        (left, top, pw, ph),
        (legend_width as f64 + 4.0, legend_height as f64),
    );
    for (i, series) in chart.series.iter().enumerate() {
        let ly = top_y + i as i64 * 14;
        fill_signed(
            &mut img,
            lx - 4,
            ly - 3,
            legend_width + 4,
            14,
            [255, 255, 255],
        );
        fill_signed(&mut img, lx, ly + 2, 14, 4, series.colour);
        text(&mut img, &series.name, lx + 20, ly, 1, INK);
    }
    img
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn figures_have_the_expected_layout() {
        let mut m = [[0u64; 5]; 5];
        m[0][0] = 9;
        m[0][1] = 1;
        let img = confusion_png(&m);
        assert_eq!(img.dimensions(), (84 + 48 * 5 + 8, 40 + 48 * 5 + 28));
        // A 90 % cell is dark, an empty one is white-blue.
        assert!(img.get_pixel(84 + 2, 40 + 2)[0] < 100);
        assert_eq!(img.get_pixel(84 + 48 * 2 + 2, 40 + 2)[0], 255);
        // The phase names are drawn in the left margin.
        assert!((0..80).any(|x| img.get_pixel(x, 40 + 20)[0] < 100));
        let bars = utilisation_png(&[0.5, 0.1, 0.1, 0.2, 0.1], &row_shares(&m));
        assert_eq!(bars.height(), 56 + 200 + 40);
        // Idle: all of the labelled frames, so its grey bar is the tallest (90 % of the height).
        assert_eq!(
            *bars.get_pixel(24 + 30 + 5, 56 + 200 - 178),
            Rgb([170, 170, 175])
        );
        assert_eq!(
            *bars.get_pixel(24 + 30 + 5, 56 + 200 - 182),
            Rgb([255, 255, 255])
        );
    }

    #[test]
    fn ticks_are_round_numbers() {
        assert_eq!(tick_step(4000.0, 6.0), 500.0);
        assert_eq!(tick_step(1.0, 5.0), 0.2);
        assert_eq!(tick_label(0.30000000000000004, 0.1), "0.3");
        assert_eq!(tick_label(-0.0, 1.0), "0");
        assert_eq!(data_range([2.0, 2.0].into_iter()), (1.0, 3.0));
        assert_eq!(data_range([f64::NAN].into_iter()), (0.0, 1.0));
    }

    /// A chart of one series over x 0..10, y 0..1, in `PALETTE[1]`.
    fn one_series_chart(name: &str, points: Vec<(f64, f64)>, markers: bool) -> Chart {
        Chart {
            title: "t".into(),
            x_label: "x".into(),
            y_label: "y".into(),
            x_range: Some((0.0, 10.0)),
            y_range: Some((0.0, 1.0)),
            series: vec![Series {
                name: name.into(),
                colour: PALETTE[1],
                points,
                intervals: vec![],
                markers,
            }],
        }
    }

    #[test]
    fn a_chart_draws_its_series_where_the_data_is() {
        let chart = one_series_chart("a", vec![(0.0, 0.0), (5.0, f64::NAN), (10.0, 1.0)], true);
        let img = line_chart_png(&chart, 400, 300);
        assert_eq!(img.dimensions(), (400, 300));
        // The last point's marker sits at the plot's top-right corner (x = 400 - 16, y = 34).
        assert_eq!(*img.get_pixel(400 - 16, 34), Rgb(PALETTE[1]));
        // The first point's marker at the bottom-left corner (x = 76, y = 300 - 48).
        assert_eq!(*img.get_pixel(76 + 1, 300 - 48 - 1), Rgb(PALETTE[1]));
        // The NaN breaks the line: nothing drawn halfway between the points' pixels.
        let mid = (76.0 + (400.0 - 16.0 - 76.0) * 0.5) as u32;
        assert_ne!(*img.get_pixel(mid, (34 + 300 - 48) / 2), Rgb(PALETTE[1]));
    }

    #[test]
    fn the_legend_goes_to_the_corner_the_data_leaves_free() {
        let chart = |points| one_series_chart("a long series name", points, false);
        // The legend's colour swatch: 14 x 4 px, 4 px into the box, 5 px below its top; the box
        // 10 px from the plot's left edge (76) or 6 px from its right (400 - 16) and 3 px below
        // its top (34).
        let swatch_top_left = (76 + 10 + 4 + 7, 34 + 3 + 3 + 3);
        let box_width = text_width("a long series name", 1) + 28 + 4;
        let swatch_top_right = (400 - 16 - 6 - box_width as u32 + 4 + 7, 34 + 3 + 3 + 3);
        // Rising to the top right: the legend moves to the top left.
        let rising = line_chart_png(&chart(vec![(0.0, 0.0), (10.0, 1.0)]), 400, 300);
        assert_eq!(
            *rising.get_pixel(swatch_top_left.0, swatch_top_left.1),
            Rgb(PALETTE[1])
        );
        assert_ne!(
            *rising.get_pixel(swatch_top_right.0, swatch_top_right.1),
            Rgb(PALETTE[1])
        );
        // Falling from the top left: it stays top right, the first choice.
        let falling = line_chart_png(&chart(vec![(0.0, 1.0), (10.0, 0.0)]), 400, 300);
        assert_eq!(
            *falling.get_pixel(swatch_top_right.0, swatch_top_right.1),
            Rgb(PALETTE[1])
        );
    }
}
