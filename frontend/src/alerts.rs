//! When the console sounds, and what: four alerts, each with a tone pattern of its own so it is
//! told apart without looking (ISO/IEC 60601-1-8 gives each alarm its own melody, a rising
//! pattern for "attention" and a fast, repeating one for "danger"). Played with Web Audio
//! oscillators (no audio files to download) by the live view; the decisions are here, where they
//! test natively.
//!
//! An alert sounds when its condition starts (the edge, not the level), and the danger ones
//! repeat while their condition lasts. A mute silences everything for [`MUTE_MS`] and then ends
//! by itself, so a console is never left silent and forgotten; the mute is shown with the time it
//! has left.

/// How long a mute lasts, ms.
pub const MUTE_MS: f64 = 120_000.0;
/// A danger alert repeats this often while its condition lasts, ms.
pub const REPEAT_MS: f64 = 10_000.0;

/// What the console sounds for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Alert {
    /// The roll-out awaits the operator's approval (its start or a gated phase).
    AwaitingApproval,
    /// A fault, an abort, or a stop the arm latched.
    FaultOrStop,
    /// What is on screen is no longer live (stale telemetry, a stopped loop).
    StaleData,
    /// This console lost its control connection (or the lease).
    ControlLost,
}

impl Alert {
    pub const ALL: [Alert; 4] = [
        Alert::AwaitingApproval,
        Alert::FaultOrStop,
        Alert::StaleData,
        Alert::ControlLost,
    ];

    pub const fn code(self) -> &'static str {
        match self {
            Alert::AwaitingApproval => "awaiting_approval",
            Alert::FaultOrStop => "fault_or_stop",
            Alert::StaleData => "stale_data",
            Alert::ControlLost => "control_lost",
        }
    }

    /// The tones: (frequency Hz, duration ms, pause after ms).
    pub const fn tones(self) -> &'static [(f64, f64, f64)] {
        match self {
            // Two rising notes: attention, nothing wrong.
            Alert::AwaitingApproval => &[(660.0, 160.0, 60.0), (880.0, 220.0, 0.0)],
            // Three fast high notes twice: danger.
            Alert::FaultOrStop => &[
                (988.0, 110.0, 50.0),
                (988.0, 110.0, 50.0),
                (988.0, 110.0, 250.0),
                (988.0, 110.0, 50.0),
                (988.0, 110.0, 0.0),
            ],
            // One low long note: caution.
            Alert::StaleData => &[(392.0, 450.0, 0.0)],
            // Three falling notes: something was taken away.
            Alert::ControlLost => &[
                (784.0, 150.0, 40.0),
                (587.0, 150.0, 40.0),
                (392.0, 300.0, 0.0),
            ],
        }
    }

    /// Repeats while its condition lasts.
    pub const fn repeats(self) -> bool {
        matches!(self, Alert::FaultOrStop | Alert::ControlLost)
    }
}

/// The conditions the view derives from telemetry, once per tick.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Conditions {
    pub awaiting_approval: bool,
    pub fault_or_stop: bool,
    pub stale: bool,
    pub control_lost: bool,
}

impl Conditions {
    fn active(self, alert: Alert) -> bool {
        match alert {
            Alert::AwaitingApproval => self.awaiting_approval,
            Alert::FaultOrStop => self.fault_or_stop,
            Alert::StaleData => self.stale,
            Alert::ControlLost => self.control_lost,
        }
    }
}

/// The alerts' state: what was active, when each last sounded, the mute.
#[derive(Debug, Clone, Default)]
pub struct Alerts {
    previous: Conditions,
    last_sounded_ms: [Option<f64>; 4],
    muted_until_ms: Option<f64>,
    /// Alerts sounded so far, per kind (shown to tests in the page).
    pub sounded: [u64; 4],
}

impl Alerts {
    /// The alerts to sound now (at most one: the most urgent), given this tick's conditions.
    pub fn update(&mut self, now_ms: f64, conditions: Conditions) -> Option<Alert> {
        let mut due = None;
        for (i, alert) in Alert::ALL.into_iter().enumerate() {
            let active = conditions.active(alert);
            let started = active && !self.previous.active(alert);
            let repeat = active
                && alert.repeats()
                && self.last_sounded_ms[i].is_some_and(|at| now_ms - at >= REPEAT_MS);
            if started || repeat {
                // Marked as sounded even while muted: a mute ending does not replay the past.
                self.last_sounded_ms[i] = Some(now_ms);
                if !self.muted(now_ms) {
                    due = Some(due.map_or(alert, |d: Alert| d.max(alert)));
                }
            }
            if !active {
                self.last_sounded_ms[i] = None;
            }
        }
        self.previous = conditions;
        if let Some(alert) = due {
            self.sounded[alert as usize] += 1;
        }
        due
    }

    pub fn muted(&self, now_ms: f64) -> bool {
        self.muted_until_ms.is_some_and(|until| now_ms < until)
    }

    /// Mutes for [`MUTE_MS`], or unmutes a console that is muted.
    pub fn toggle_mute(&mut self, now_ms: f64) {
        self.muted_until_ms = if self.muted(now_ms) {
            None
        } else {
            Some(now_ms + MUTE_MS)
        };
    }

    /// Whole seconds of mute left (0 when not muted).
    pub fn mute_left_s(&self, now_ms: f64) -> u64 {
        self.muted_until_ms
            .map_or(0.0, |until| ((until - now_ms) / 1000.0).ceil().max(0.0)) as u64
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fault() -> Conditions {
        Conditions {
            fault_or_stop: true,
            ..Conditions::default()
        }
    }

    #[test]
    fn an_alert_sounds_when_its_condition_starts_and_not_again_while_it_lasts() {
        let mut alerts = Alerts::default();
        let waiting = Conditions {
            awaiting_approval: true,
            ..Conditions::default()
        };
        assert_eq!(alerts.update(0.0, waiting), Some(Alert::AwaitingApproval));
        assert_eq!(alerts.update(100.0, waiting), None);
        assert_eq!(
            alerts.update(60_000.0, waiting),
            None,
            "attention does not repeat"
        );
        assert_eq!(alerts.update(60_100.0, Conditions::default()), None);
        assert_eq!(
            alerts.update(60_200.0, waiting),
            Some(Alert::AwaitingApproval)
        );
        assert_eq!(alerts.sounded[Alert::AwaitingApproval as usize], 2);
    }

    #[test]
    fn danger_repeats_while_it_lasts_and_the_most_urgent_wins() {
        let mut alerts = Alerts::default();
        let both = Conditions {
            awaiting_approval: true,
            fault_or_stop: true,
            ..Conditions::default()
        };
        assert_eq!(alerts.update(0.0, both), Some(Alert::FaultOrStop));
        assert_eq!(alerts.update(REPEAT_MS - 1.0, fault()), None);
        assert_eq!(alerts.update(REPEAT_MS, fault()), Some(Alert::FaultOrStop));
        let lost = Conditions {
            control_lost: true,
            stale: true,
            ..Conditions::default()
        };
        assert_eq!(
            alerts.update(REPEAT_MS + 1.0, lost),
            Some(Alert::ControlLost)
        );
    }

    #[test]
    fn a_mute_silences_everything_and_ends_by_itself() {
        let mut alerts = Alerts::default();
        alerts.toggle_mute(0.0);
        assert!(alerts.muted(1.0));
        assert_eq!(alerts.mute_left_s(1.0), 120);
        assert_eq!(alerts.update(10.0, fault()), None, "muted");
        // The fault goes on past the mute's end: its next repeat sounds.
        assert_eq!(alerts.update(MUTE_MS - 1.0, fault()), None);
        assert!(!alerts.muted(MUTE_MS));
        assert_eq!(alerts.mute_left_s(MUTE_MS), 0);
        assert_eq!(
            alerts.update(MUTE_MS + 1.0, fault()),
            None,
            "the past is not replayed"
        );
        assert_eq!(
            alerts.update(MUTE_MS - 1.0 + REPEAT_MS, fault()),
            Some(Alert::FaultOrStop)
        );
        // A second press unmutes at once.
        alerts.toggle_mute(200_000.0);
        alerts.toggle_mute(200_001.0);
        assert!(!alerts.muted(200_002.0));
    }

    #[test]
    fn every_alert_has_a_pattern_of_its_own() {
        let patterns: std::collections::BTreeSet<String> = Alert::ALL
            .iter()
            .map(|a| format!("{:?}", a.tones()))
            .collect();
        assert_eq!(patterns.len(), Alert::ALL.len());
    }
}
