//! When the console opens a closed socket again: at once after a drop, then after 1, 2, 4, 8
//! and at most 15 s while the server stays away, so a console never hammers a server that is
//! coming up (or refusing it); back to the first delay once a connection works.

/// The first retry's delay, ms.
pub const FIRST_MS: f64 = 1000.0;
/// The longest delay between tries, ms.
pub const MAX_MS: f64 = 15_000.0;

/// One socket's retry schedule.
#[derive(Debug, Clone, PartialEq)]
pub struct Backoff {
    delay_ms: f64,
    next_at_ms: f64,
}

impl Default for Backoff {
    fn default() -> Self {
        Backoff {
            delay_ms: FIRST_MS,
            next_at_ms: 0.0,
        }
    }
}

impl Backoff {
    /// A try may start now.
    pub fn due(&self, now_ms: f64) -> bool {
        now_ms >= self.next_at_ms
    }

    /// A try starts now: the next one waits the current delay, which then doubles.
    pub fn tried(&mut self, now_ms: f64) {
        self.next_at_ms = now_ms + self.delay_ms;
        self.delay_ms = (self.delay_ms * 2.0).min(MAX_MS);
    }

    /// The connection works: the next drop is retried at once.
    pub fn connected(&mut self) {
        *self = Backoff::default();
    }

    /// The delay the next failed try will wait, ms.
    pub fn delay_ms(&self) -> f64 {
        self.delay_ms
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tries_back_off_to_a_ceiling_and_start_over_once_connected() {
        let mut backoff = Backoff::default();
        let mut now = 0.0;
        let mut waits = Vec::new();
        for _ in 0..7 {
            assert!(backoff.due(now));
            backoff.tried(now);
            let next = backoff.next_at_ms;
            assert!(!backoff.due(next - 1.0));
            waits.push(next - now);
            now = next;
        }
        assert_eq!(
            waits,
            [1000.0, 2000.0, 4000.0, 8000.0, 15_000.0, 15_000.0, 15_000.0]
        );
        backoff.connected();
        assert!(backoff.due(now));
        assert_eq!(backoff.delay_ms(), FIRST_MS);
    }
}
