//! Review playback: which frame the player shows next, which frames to fetch ahead of it and
//! which to let go. Pure, so its rules are tested natively; `frames.rs` fetches and keeps the
//! images, `review.rs` runs the player.
//!
//! The player only moves to a frame whose images are in hand (it waits rather than run ahead of
//! the picture), so at any speed the image shown and the cursor's text name the same frame.

/// The player's tick, ms.
pub const TICK_MS: f64 = 40.0;
/// Frames fetched ahead of the cursor: about a second of playback at the chosen speed, capped.
pub const PREFETCH_MAX: usize = 32;
/// Frames kept in hand (two eyes each); the farthest from the cursor go first.
pub const KEEP_MAX: usize = 96;
/// Fetches in flight at once.
pub const IN_FLIGHT_MAX: usize = 6;

/// Where one tick of playback goes.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Step {
    /// The frame to show (`None`: not a whole frame yet).
    pub next: Option<usize>,
    /// The fraction of a frame carried to the next tick.
    pub carry: f64,
    /// Playback reached the end and stops (without looping).
    pub ended: bool,
}

/// Frames one tick moves at `fps` times `speed`.
pub fn frames_per_tick(fps: f64, speed: f64) -> f64 {
    (fps * speed * TICK_MS / 1e3).max(0.0)
}

/// One tick of playback from `cursor` in an episode of `len` frames.
pub fn step(cursor: usize, len: usize, carry: f64, per_tick: f64, looping: bool) -> Step {
    if len == 0 {
        return Step {
            next: None,
            carry: 0.0,
            ended: true,
        };
    }
    let total = carry + per_tick;
    let whole = total.floor();
    let carry = total - whole;
    if whole < 1.0 {
        return Step {
            next: None,
            carry,
            ended: false,
        };
    }
    let last = len - 1;
    let target = cursor.saturating_add(whole as usize);
    if target <= last {
        return Step {
            next: Some(target),
            carry,
            ended: false,
        };
    }
    if looping {
        // Past the end, round again from the start.
        Step {
            next: Some((target - last - 1) % len),
            carry,
            ended: false,
        }
    } else {
        Step {
            next: Some(last),
            carry: 0.0,
            ended: true,
        }
    }
}

/// The frames to have in hand: the cursor's, then those the player will show next from it with
/// its `carry` (up to a second of them, at most [`PREFETCH_MAX`]), in the order it will show
/// them.
pub fn prefetch_window(
    cursor: usize,
    len: usize,
    carry: f64,
    per_tick: f64,
    looping: bool,
) -> Vec<usize> {
    if len == 0 {
        return Vec::new();
    }
    let cursor = cursor.min(len - 1);
    let mut out = vec![cursor];
    let (mut at, mut carry) = (cursor, carry);
    let ticks = (1e3 / TICK_MS) as usize;
    for _ in 0..ticks {
        if out.len() >= PREFETCH_MAX {
            break;
        }
        let s = step(at, len, carry, per_tick.max(1e-3), looping);
        carry = s.carry;
        if let Some(next) = s.next {
            if out.contains(&next) {
                break;
            }
            out.push(next);
            at = next;
        }
        if s.ended {
            break;
        }
    }
    out
}

/// Which of the frames in hand to let go so that at most [`KEEP_MAX`] stay: never one of
/// `wanted`; the farthest from the cursor first.
pub fn evictions(held: &[usize], wanted: &[usize], cursor: usize) -> Vec<usize> {
    let excess = held.len().saturating_sub(KEEP_MAX);
    let mut candidates: Vec<usize> = held
        .iter()
        .copied()
        .filter(|f| !wanted.contains(f))
        .collect();
    candidates.sort_by_key(|f| std::cmp::Reverse(f.abs_diff(cursor)));
    candidates.truncate(excess);
    candidates
}

/// Frame of an episode at `fps_b` shown beside frame `frame_a` of one at `fps_a` (the same time
/// from each start), or `None` past its end.
pub fn frame_at_same_time(frame_a: usize, fps_a: f64, fps_b: f64, len_b: usize) -> Option<usize> {
    if fps_a <= 0.0 || fps_b <= 0.0 {
        return None;
    }
    let t = frame_a as f64 / fps_a;
    let frame = (t * fps_b).round() as usize;
    (frame < len_b).then_some(frame)
}

#[cfg(test)]
mod tests {
    use super::*;
    #[cfg(target_arch = "wasm32")]
    use wasm_bindgen_test::wasm_bindgen_test as test;

    #[test]
    fn at_4x_a_30fps_episode_moves_4_8_frames_a_tick_carrying_the_fraction() {
        let per_tick = frames_per_tick(30.0, 4.0);
        assert!((per_tick - 4.8).abs() < 1e-9);
        let s = step(10, 100, 0.0, per_tick, false);
        assert_eq!(s.next, Some(14));
        assert!((s.carry - 0.8).abs() < 1e-9);
        let s = step(14, 100, s.carry, per_tick, false);
        assert_eq!(s.next, Some(19), "0.8 + 4.8 = 5.6 frames");
        // A quarter speed waits for a whole frame.
        let slow = frames_per_tick(30.0, 0.25);
        assert_eq!(step(3, 100, 0.0, slow, false).next, None);
    }

    #[test]
    fn the_end_stops_playback_or_loops_to_the_start() {
        let s = step(98, 100, 0.0, 4.8, false);
        assert_eq!((s.next, s.ended), (Some(99), true));
        let s = step(98, 100, 0.0, 4.8, true);
        assert_eq!((s.next, s.ended), (Some(2), false), "98 + 4 = 102 → 2");
        assert_eq!(step(99, 100, 0.0, 1.0, true).next, Some(0));
        assert!(step(0, 0, 0.0, 1.0, true).ended);
    }

    #[test]
    fn prefetch_covers_the_frames_the_player_will_show_and_no_more_than_its_cap() {
        let window = prefetch_window(10, 1000, 0.0, 4.8, false);
        assert_eq!(&window[..4], &[10, 14, 19, 24]);
        assert_eq!(window.len(), 26, "the cursor's and a second's 25 ticks");
        // The player's carry decides where it lands: the window follows it.
        let window = prefetch_window(10, 1000, 0.8, 4.8, false);
        assert_eq!(
            &window[..3],
            &[10, 15, 20],
            "0.8 + 4.8 = 5.6, then 0.6 + 4.8 = 5.4"
        );
        assert_eq!(step(10, 1000, 0.8, 4.8, false).next, Some(window[1]));
        // At 1×: the frames of the next second's 25 ticks (a 25 Hz player over a 30 fps
        // episode skips every fifth frame), the cursor's first.
        let window = prefetch_window(0, 1000, 0.0, 1.2, false);
        assert_eq!(&window[..4], &[0, 1, 2, 3]);
        assert_eq!(window.len(), 26);
        assert!(
            window.windows(2).all(|w| w[1] > w[0] && w[1] - w[0] <= 2),
            "{window:?}"
        );
        assert!((29..=30).contains(window.last().unwrap()), "{window:?}");
        // At a quarter speed, still a second's worth: ticks that move no whole frame add none.
        assert_eq!(prefetch_window(0, 1000, 0.0, 0.3, false).len(), 8);
        // Near the end: stop there, or go round when looping.
        assert_eq!(prefetch_window(97, 100, 0.0, 1.2, false), vec![97, 98, 99]);
        let looped = prefetch_window(97, 100, 0.0, 1.2, true);
        assert_eq!(&looped[..5], &[97, 98, 99, 0, 1]);
        // A short looping episode is fetched whole, once.
        let mut short = prefetch_window(1, 3, 0.0, 1.2, true);
        short.sort_unstable();
        assert_eq!(short, vec![0, 1, 2]);
        assert_eq!(prefetch_window(5, 3, 0.0, 1.2, false), vec![2]);
    }

    #[test]
    fn eviction_keeps_what_is_wanted_and_lets_the_farthest_go_first() {
        let held: Vec<usize> = (0..KEEP_MAX + 3).collect();
        let wanted = [0, 1, 2];
        let dropped = evictions(&held, &wanted, 50);
        assert_eq!(dropped.len(), 3);
        assert!(dropped.iter().all(|f| !wanted.contains(f)), "{dropped:?}");
        assert_eq!(dropped, vec![98, 3, 97], "distances 48, 47, 47");
        assert!(evictions(&held[..KEEP_MAX], &wanted, 50).is_empty());
    }

    #[test]
    fn two_episodes_meet_at_the_same_time_from_their_starts() {
        assert_eq!(frame_at_same_time(30, 30.0, 30.0, 100), Some(30));
        assert_eq!(frame_at_same_time(30, 30.0, 15.0, 100), Some(15));
        assert_eq!(frame_at_same_time(150, 30.0, 30.0, 100), None);
        assert_eq!(frame_at_same_time(1, 0.0, 30.0, 100), None);
    }
}
