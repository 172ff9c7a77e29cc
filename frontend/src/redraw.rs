//! When the live view's canvases are redrawn: only when what they show has changed. Every
//! animation frame used to redraw the video, the anaglyph merge and ~5 400 timeline rectangles
//! even with nothing new; on an OR workstation that is the main thread's time taken from input.

/// What the stereo canvas shows: redrawn when any of it changes.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StereoKey {
    /// Frames decoded so far (a new frame is a new picture).
    pub frames_shown: u64,
    /// The eye mode's index (side by side, left, anaglyph).
    pub mode: u8,
    /// The prediction drawn over the picture (its arrival time), while one is drawn.
    pub overlay: Option<u64>,
    /// The stale veil is over it.
    pub stale: bool,
    /// The canvas's size in pixels (a resize clears it).
    pub size: (u32, u32),
}

/// What the timeline shows: its newest sample and marker. The timeline also scrolls with time.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct TimelineKey {
    pub samples: usize,
    /// The newest sample's time, ms (its bits: compared exactly).
    pub newest_at_ms: Option<u64>,
    /// Approval, hold and fault markers, and the newest one's time (bits).
    pub markers: usize,
    pub newest_marker_at_ms: Option<u64>,
}

/// Decides, frame by frame, which canvas needs drawing; counts the draws (the page shows them
/// as `data-draws`, the tests and the console bench read them).
#[derive(Debug, Clone, Default)]
pub struct Redraw {
    stereo: Option<StereoKey>,
    timeline: Option<(TimelineKey, f64)>,
    pub stereo_draws: u64,
    pub timeline_draws: u64,
}

impl Redraw {
    /// Whether the stereo canvas must be drawn for `key` (and it is counted as drawn).
    pub fn stereo_due(&mut self, key: StereoKey) -> bool {
        if self.stereo == Some(key) {
            return false;
        }
        self.stereo = Some(key);
        self.stereo_draws += 1;
        true
    }

    /// Whether the timeline must be drawn: a new sample, or time has scrolled it by at least
    /// `scroll_ms` (the time one pixel of it spans) since it was last drawn.
    pub fn timeline_due(&mut self, key: TimelineKey, now_ms: f64, scroll_ms: f64) -> bool {
        if let Some((last, drawn_at)) = self.timeline
            && last == key
            && now_ms - drawn_at < scroll_ms
        {
            return false;
        }
        self.timeline = Some((key, now_ms));
        self.timeline_draws += 1;
        true
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn key(frames_shown: u64) -> StereoKey {
        StereoKey {
            frames_shown,
            mode: 0,
            overlay: None,
            stale: false,
            size: (256, 96),
        }
    }

    #[test]
    fn the_picture_is_drawn_once_per_change_of_what_it_shows() {
        let mut redraw = Redraw::default();
        assert!(redraw.stereo_due(key(1)));
        assert!(!redraw.stereo_due(key(1)), "nothing new: no draw");
        assert!(redraw.stereo_due(key(2)), "a new frame");
        assert!(
            redraw.stereo_due(StereoKey { mode: 2, ..key(2) }),
            "the eye mode"
        );
        assert!(
            redraw.stereo_due(StereoKey {
                mode: 2,
                stale: true,
                ..key(2)
            }),
            "the veil"
        );
        assert!(
            redraw.stereo_due(StereoKey {
                mode: 2,
                stale: true,
                overlay: Some(7),
                ..key(2)
            }),
            "a prediction over it"
        );
        assert_eq!(redraw.stereo_draws, 5);
    }

    #[test]
    fn the_timeline_is_drawn_on_a_sample_or_once_it_has_scrolled_a_pixel() {
        let mut redraw = Redraw::default();
        let k = TimelineKey {
            samples: 10,
            newest_at_ms: Some(1000),
            ..TimelineKey::default()
        };
        assert!(redraw.timeline_due(k, 0.0, 150.0));
        assert!(!redraw.timeline_due(k, 100.0, 150.0));
        assert!(redraw.timeline_due(k, 150.0, 150.0), "scrolled a pixel");
        let newer = TimelineKey {
            samples: 11,
            newest_at_ms: Some(1033),
            ..TimelineKey::default()
        };
        assert!(redraw.timeline_due(newer, 160.0, 150.0), "a new sample");
        let marked = TimelineKey {
            markers: 1,
            newest_marker_at_ms: Some(1040),
            ..newer
        };
        assert!(
            redraw.timeline_due(marked, 170.0, 150.0),
            "a marker between samples"
        );
        assert_eq!(redraw.timeline_draws, 4);
    }
}
