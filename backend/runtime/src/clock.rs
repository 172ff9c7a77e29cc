//! One monotonic time base for everything the loop stamps: frames, predictions, servo cycles,
//! heartbeats and supervisor events.
//!
//! A [`Stamp`] is nanoseconds since the loop's origin. Live runs read it from
//! [`MonotonicClock`] (`Instant`, never the wall clock, which can jump); headless runs make it
//! from the frame counter, so a simulated episode is the same whatever the machine's speed.

use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};

/// A point on the loop's monotonic clock, nanoseconds since its origin.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Default, Serialize, Deserialize,
)]
pub struct Stamp(pub u64);

impl Stamp {
    pub const ZERO: Stamp = Stamp(0);

    pub fn from_secs_f64(seconds: f64) -> Stamp {
        Stamp((seconds.max(0.0) * 1e9).round() as u64)
    }

    pub fn as_secs_f64(self) -> f64 {
        self.0 as f64 * 1e-9
    }

    /// Time from `earlier` to `self`; zero when `earlier` is later.
    pub fn since(self, earlier: Stamp) -> Duration {
        Duration::from_nanos(self.0.saturating_sub(earlier.0))
    }

    pub fn after(self, duration: Duration) -> Stamp {
        Stamp(
            self.0
                .saturating_add(u64::try_from(duration.as_nanos()).unwrap_or(u64::MAX)),
        )
    }
}

/// The live clock: `Instant` since the loop started.
#[derive(Debug, Clone, Copy)]
pub struct MonotonicClock {
    origin: Instant,
}

impl MonotonicClock {
    pub fn start() -> MonotonicClock {
        MonotonicClock {
            origin: Instant::now(),
        }
    }

    pub fn now(&self) -> Stamp {
        self.stamp(Instant::now())
    }

    pub fn stamp(&self, instant: Instant) -> Stamp {
        Stamp(
            u64::try_from(instant.saturating_duration_since(self.origin).as_nanos())
                .unwrap_or(u64::MAX),
        )
    }

    pub fn instant(&self, stamp: Stamp) -> Instant {
        self.origin + Duration::from_nanos(stamp.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stamps_measure_forward_and_saturate_backwards() {
        let a = Stamp::from_secs_f64(1.5);
        let b = a.after(Duration::from_millis(20));
        assert_eq!(b.since(a), Duration::from_millis(20));
        assert_eq!(a.since(b), Duration::ZERO);
        assert!((b.as_secs_f64() - 1.52).abs() < 1e-12);
    }
}
