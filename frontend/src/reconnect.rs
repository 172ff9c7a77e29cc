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

/// Where a socket is, as the reconnect tick sees it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SocketPhase {
    /// None was opened yet (or it was dropped).
    Absent,
    /// Opened, the handshake not answered yet: alive, however long the server takes.
    Handshaking,
    Open,
    /// Closed or closing.
    Closed,
}

impl SocketPhase {
    fn dead(self) -> bool {
        matches!(self, SocketPhase::Absent | SocketPhase::Closed)
    }
}

impl Backoff {
    /// Whether the tick opens the socket now, and if so records the try. Only a socket that is
    /// wanted and dead (neither open nor in its handshake) is opened again: a handshake slower
    /// than the tick is never replaced by a new one.
    pub fn reopen_now(&mut self, phase: SocketPhase, wanted: bool, now_ms: f64) -> bool {
        let due = wanted && phase.dead() && self.due(now_ms);
        if due {
            self.tried(now_ms);
        }
        due
    }
}

/// A fixed retry period: a console refused the lease while another holds it asks again every
/// period, so it takes the lease as soon as it frees (the server answers such a refusal at once,
/// so there is nothing to back off from).
#[derive(Debug, Clone, PartialEq)]
pub struct Every {
    pub period_ms: f64,
    last_at_ms: f64,
}

impl Every {
    pub fn new(period_ms: f64) -> Every {
        Every {
            period_ms,
            last_at_ms: f64::NEG_INFINITY,
        }
    }

    /// As [`Backoff::reopen_now`], on the fixed period.
    pub fn reopen_now(&mut self, phase: SocketPhase, wanted: bool, now_ms: f64) -> bool {
        let due = wanted && phase.dead() && now_ms - self.last_at_ms >= self.period_ms;
        if due {
            self.last_at_ms = now_ms;
        }
        due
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

    #[test]
    fn a_handshake_slower_than_the_tick_is_left_alone_and_only_a_dead_socket_is_reopened() {
        let mut retry = Backoff::default();
        // A tick every 250 ms for 20 s while the server takes its time to answer the handshake.
        let mut now = 0.0;
        assert!(retry.reopen_now(SocketPhase::Absent, true, now));
        while now < 20_000.0 {
            now += 250.0;
            assert!(
                !retry.reopen_now(SocketPhase::Handshaking, true, now),
                "a handshake was replaced at {now} ms"
            );
            assert!(!retry.reopen_now(SocketPhase::Open, true, now));
        }
        // It fails: the next try waits out the back-off from the last try, not from now.
        assert!(retry.reopen_now(SocketPhase::Closed, true, now));
        assert!(!retry.reopen_now(SocketPhase::Closed, true, now + 250.0));
        assert!(retry.reopen_now(SocketPhase::Closed, true, now + 2000.0));
        // Not wanted (a hidden page gave the lease up): never reopened.
        assert!(!retry.reopen_now(SocketPhase::Closed, false, now + 60_000.0));
    }

    #[test]
    fn a_console_refused_the_lease_asks_again_every_period_while_its_socket_is_dead() {
        let mut retry = Every::new(1000.0);
        let opened: Vec<f64> = (0..=12)
            .map(|tick| f64::from(tick) * 250.0)
            .filter(|&now| retry.reopen_now(SocketPhase::Closed, true, now))
            .collect();
        assert_eq!(opened, [0.0, 1000.0, 2000.0, 3000.0]);
        assert!(!retry.reopen_now(SocketPhase::Handshaking, true, 10_000.0));
    }
}
