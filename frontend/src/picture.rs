//! Whether the live picture is live: a frozen camera or stream is flagged even while telemetry
//! flows (docs/runtime.md, "display state"). Built on every target so its tests run natively.

/// The camera's newest frame older than this (the server's word), or no frame with a new capture
/// stamp at the console for this long, is a frozen picture, ms.
pub const FROZEN_AFTER_MS: f64 = 500.0;

/// What to say when the picture is not live: the server's newest frame is old (the camera froze),
/// or frames stopped changing here (the stream froze), while telemetry still flows. Ages are
/// shown to the half second, so the page changes at human speed.
pub fn frozen_image(
    now_ms: f64,
    server_frame_age_ms: Option<f64>,
    frame_changed_at_ms: Option<f64>,
) -> Option<String> {
    let half_seconds = |ms: f64| (ms / 500.0).floor() * 0.5;
    // NaN counts as old: an age that is not a number says nothing is live.
    if let Some(age) = server_frame_age_ms.filter(|a| a.is_nan() || *a > FROZEN_AFTER_MS) {
        return Some(if age.is_finite() {
            format!(
                "FROZEN IMAGE: the camera's newest frame is {:.1} s old",
                half_seconds(age)
            )
        } else {
            "FROZEN IMAGE: the camera's newest frame has no valid time".to_owned()
        });
    }
    let since = now_ms - frame_changed_at_ms?;
    (since > 2.0 * FROZEN_AFTER_MS).then(|| {
        format!(
            "FROZEN IMAGE: no new frame for {:.1} s",
            half_seconds(since)
        )
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_frozen_picture_is_flagged_from_the_servers_frame_age_or_from_frames_that_stop_changing() {
        // Live: a fresh frame at the server and a new one here 100 ms ago.
        assert_eq!(frozen_image(10_000.0, Some(20.0), Some(9_900.0)), None);
        // The camera froze: the server's newest frame is 1.2 s old while telemetry flows.
        assert_eq!(
            frozen_image(10_000.0, Some(1_200.0), Some(9_990.0)).as_deref(),
            Some("FROZEN IMAGE: the camera's newest frame is 1.0 s old")
        );
        assert!(frozen_image(10_000.0, Some(f64::NAN), Some(9_990.0)).is_some());
        // The stream froze: no frame with a new capture stamp here for 1.6 s.
        assert_eq!(
            frozen_image(10_000.0, Some(20.0), Some(8_400.0)).as_deref(),
            Some("FROZEN IMAGE: no new frame for 1.5 s")
        );
        // No picture yet (no rig, or the stream just opened): nothing to call frozen.
        assert_eq!(frozen_image(10_000.0, None, None), None);
    }
}
