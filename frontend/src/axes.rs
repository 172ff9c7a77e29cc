//! Axes for the review page's plots: round tick values a reader can use ("−20, −10, 0, 10 mm"),
//! and how a value is written at a tick. Pure, so its rules are tested natively.

/// Round tick values covering `lo..=hi`, about `wanted` of them (at least two): steps of 1, 2 or
/// 5 times a power of ten, the first and last ticks outside or on the range.
pub fn ticks(lo: f64, hi: f64, wanted: usize) -> Vec<f64> {
    if !lo.is_finite() || !hi.is_finite() {
        return Vec::new();
    }
    let (lo, hi) = if hi - lo < 1e-12 {
        (lo - 0.5, hi + 0.5)
    } else {
        (lo, hi)
    };
    let raw = (hi - lo) / wanted.max(2) as f64;
    let magnitude = 10f64.powf(raw.log10().floor());
    let step = [1.0, 2.0, 5.0, 10.0]
        .into_iter()
        .map(|m| m * magnitude)
        .find(|s| *s >= raw)
        .unwrap_or(10.0 * magnitude);
    let first = (lo / step).floor() as i64;
    let last = (hi / step).ceil() as i64;
    (first..=last).map(|i| i as f64 * step).collect()
}

/// A tick's label: as many decimals as the step needs, no "−0".
pub fn label(value: f64, step: f64) -> String {
    let decimals = if step >= 1.0 {
        0
    } else {
        (-step.log10()).ceil().max(0.0) as usize
    };
    let text = format!("{value:.decimals$}");
    if text
        .trim_start_matches('-')
        .chars()
        .all(|c| c == '0' || c == '.')
    {
        text.trim_start_matches('-').to_owned()
    } else {
        text.replace('-', "−")
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    #[cfg(target_arch = "wasm32")]
    use wasm_bindgen_test::wasm_bindgen_test as test;

    #[test]
    fn ticks_are_round_and_cover_the_range() {
        assert_eq!(ticks(-18.0, 12.0, 4), vec![-20.0, -10.0, 0.0, 10.0, 20.0]);
        assert_eq!(ticks(0.0, 1.0, 4), vec![0.0, 0.5, 1.0]);
        let t = ticks(0.0, 0.9, 5);
        assert!((t[1] - 0.2).abs() < 1e-12, "{t:?}");
        assert_eq!(*t.last().unwrap(), 1.0);
        // A flat series still gets an axis; a broken one none.
        assert_eq!(ticks(3.0, 3.0, 4), vec![2.5, 3.0, 3.5]);
        assert!(ticks(f64::NAN, 1.0, 4).is_empty());
    }

    #[test]
    fn labels_carry_the_decimals_the_step_needs_and_a_true_minus() {
        assert_eq!(label(-20.0, 10.0), "−20");
        assert_eq!(label(0.5, 0.5), "0.5");
        assert_eq!(label(0.25, 0.05), "0.25");
        assert_eq!(label(-0.0, 1.0), "0");
        assert_eq!(label(-1e-17, 0.2), "0.0");
    }
}
