//! Moving the review cursor: the keys a reviewer expects from video and log tools (Rerun,
//! Foxglove), and a click or drag on the plots. Pure, so its rules are tested natively.

/// A key press as the review page sees it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct KeyPress<'a> {
    /// `KeyboardEvent.key`.
    pub key: &'a str,
    pub shift: bool,
    /// Ctrl, Alt or Meta held: the browser's or the system's shortcut, not ours.
    pub other_modifier: bool,
    /// Focus is in a control that uses these keys itself (a text field, a select, the slider,
    /// a button), which keeps them.
    pub in_control: bool,
}

/// Frames a Shift+arrow moves: one second of a 30 fps episode.
pub const LARGE_STEP: usize = 30;

/// The frame the cursor moves to for `press`, or `None` when the key is not the review's (the
/// event is then left to the browser).
pub fn key_target(press: KeyPress<'_>, cursor: usize, len: usize) -> Option<usize> {
    if len == 0 || press.other_modifier || press.in_control {
        return None;
    }
    let last = len - 1;
    let step = if press.shift { LARGE_STEP } else { 1 };
    let target = match press.key {
        "ArrowRight" => cursor.saturating_add(step),
        "ArrowLeft" => cursor.saturating_sub(step),
        "Home" => 0,
        "End" => last,
        _ => return None,
    };
    Some(target.min(last))
}

/// The frame under horizontal position `x` (CSS pixels from the plot's left edge) of a plot
/// `width` wide that spans frames `0..len` evenly; clamped to the episode.
pub fn frame_at(x: f64, width: f64, len: usize) -> Option<usize> {
    // A NaN width is refused with the rest: only a positive width spans frames.
    if len == 0 || width.partial_cmp(&0.0) != Some(std::cmp::Ordering::Greater) || !x.is_finite() {
        return None;
    }
    let fraction = (x / width).clamp(0.0, 1.0);
    Some(((fraction * len as f64).floor() as usize).min(len - 1))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn press(key: &str) -> KeyPress<'_> {
        KeyPress {
            key,
            shift: false,
            other_modifier: false,
            in_control: false,
        }
    }

    #[test]
    fn arrows_step_shift_steps_a_second_and_home_and_end_jump() {
        assert_eq!(key_target(press("ArrowRight"), 5, 100), Some(6));
        assert_eq!(key_target(press("ArrowLeft"), 5, 100), Some(4));
        assert_eq!(key_target(press("ArrowLeft"), 0, 100), Some(0));
        let shift = |key| KeyPress {
            shift: true,
            ..press(key)
        };
        assert_eq!(key_target(shift("ArrowRight"), 5, 100), Some(35));
        assert_eq!(key_target(shift("ArrowRight"), 90, 100), Some(99));
        assert_eq!(key_target(shift("ArrowLeft"), 5, 100), Some(0));
        assert_eq!(key_target(press("Home"), 50, 100), Some(0));
        assert_eq!(key_target(press("End"), 50, 100), Some(99));
        assert_eq!(key_target(press("x"), 50, 100), None);
        assert_eq!(key_target(press("End"), 0, 0), None, "no episode");
    }

    #[test]
    fn modifiers_and_focused_controls_keep_their_keys() {
        let ctrl = KeyPress {
            other_modifier: true,
            ..press("ArrowRight")
        };
        assert_eq!(
            key_target(ctrl, 5, 100),
            None,
            "Ctrl/Alt/Meta+arrow is the browser's"
        );
        let in_select = KeyPress {
            in_control: true,
            ..press("End")
        };
        assert_eq!(
            key_target(in_select, 5, 100),
            None,
            "a focused control keeps End"
        );
    }

    #[test]
    fn a_click_on_a_plot_picks_the_frame_under_it() {
        assert_eq!(frame_at(0.0, 600.0, 300), Some(0));
        assert_eq!(frame_at(300.0, 600.0, 300), Some(150));
        assert_eq!(frame_at(599.9, 600.0, 300), Some(299));
        assert_eq!(
            frame_at(700.0, 600.0, 300),
            Some(299),
            "dragged past the end"
        );
        assert_eq!(
            frame_at(-5.0, 600.0, 300),
            Some(0),
            "dragged past the start"
        );
        assert_eq!(frame_at(10.0, 0.0, 300), None);
        assert_eq!(frame_at(f64::NAN, 600.0, 300), None);
        assert_eq!(frame_at(10.0, 600.0, 0), None);
    }
}
