//! Approve as a deliberate act: the button must be held for [`HOLD_MS`] (its progress shown),
//! a release before then approves nothing, one hold sends one approval, and nothing more is sent
//! while it is in flight (until the server answers or the request it approved is gone). What
//! is approved is said in full: where it runs (the phantom or the real arm), the policy, and the
//! gate in the server's words.

use surgmoe_shared::Phase;
use surgmoe_shared::rest::StereoSourceKind;

/// How long Approve is held before it approves, ms.
pub const HOLD_MS: f64 = 1000.0;
/// An approval unanswered for this long may be sent again (a lost answer must not lock it), ms.
pub const IN_FLIGHT_MS: f64 = 5000.0;

/// The Approve control's state for one request for approval.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct HoldToApprove {
    /// The request for approval the control stands for (`approval_id` of the roll-out).
    request: Option<(String, u32)>,
    pressed_at_ms: Option<f64>,
    sent_at_ms: Option<f64>,
}

impl HoldToApprove {
    /// The request that awaits approval now (none: nothing to approve). A new request resets the
    /// control: a hold that began for one request never approves another.
    pub fn offer(&mut self, request: Option<(String, u32)>) {
        if self.request != request {
            *self = HoldToApprove {
                request,
                ..HoldToApprove::default()
            };
        }
    }

    /// Whether the control can be pressed.
    pub fn enabled(&self, now_ms: f64) -> bool {
        self.request.is_some() && !self.in_flight(now_ms)
    }

    pub fn in_flight(&self, now_ms: f64) -> bool {
        self.sent_at_ms.is_some_and(|at| now_ms - at < IN_FLIGHT_MS)
    }

    pub fn press(&mut self, now_ms: f64) {
        if self.enabled(now_ms) && self.pressed_at_ms.is_none() {
            self.pressed_at_ms = Some(now_ms);
        }
    }

    /// Released (or the pointer left, or the key came up): a hold that did not finish is void.
    pub fn release(&mut self) {
        self.pressed_at_ms = None;
    }

    /// The hold's progress, 0–1.
    pub fn progress(&self, now_ms: f64) -> f64 {
        self.pressed_at_ms
            .map_or(0.0, |at| ((now_ms - at) / HOLD_MS).clamp(0.0, 1.0))
    }

    /// Called every frame while pressed: the request to approve, once, when the hold completes.
    pub fn tick(&mut self, now_ms: f64) -> Option<(String, u32)> {
        if self.progress(now_ms) < 1.0 || self.in_flight(now_ms) {
            return None;
        }
        self.pressed_at_ms = None;
        self.sent_at_ms = Some(now_ms);
        self.request.clone()
    }

    /// The server answered (an ack or a refusal): the control may be used again.
    pub fn answered(&mut self) {
        self.sent_at_ms = None;
    }
}

/// What a request for approval asks for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Approving<'a> {
    /// The roll-out's start.
    Start,
    /// Entry into a gated phase: the phase (when known) and the supervisor's own words for the
    /// gate (its `phase_gate` event), which are preferred.
    Transition {
        phase: Option<Phase>,
        gate: Option<&'a str>,
    },
}

/// What the approval approves, in words: what, where it runs, and with which policy.
pub fn approval_text(
    source: Option<StereoSourceKind>,
    policy: &str,
    rollout_id: &str,
    approving: Approving<'_>,
) -> String {
    let place = match source {
        Some(StereoSourceKind::Sim) => "the phantom (simulated arm)",
        Some(StereoSourceKind::Replay) => "a replayed recording",
        Some(StereoSourceKind::Capture) => "THE REAL ARM (UR5e)",
        None => "the server's rig",
    };
    let what = match approving {
        Approving::Start => format!("the start of {rollout_id}"),
        Approving::Transition {
            gate: Some(gate), ..
        } => format!("the transition — {gate}"),
        Approving::Transition {
            phase: Some(phase),
            gate: None,
        } => format!(
            "the transition — {} needs the operator's approval",
            phase.name()
        ),
        Approving::Transition {
            phase: None,
            gate: None,
        } => "the transition into the next phase".to_owned(),
    };
    format!("Approve {what} · on {place} · policy {policy}")
}

#[cfg(test)]
mod tests {
    use super::*;

    fn request(id: u32) -> Option<(String, u32)> {
        Some(("r-000001".to_owned(), id))
    }

    #[test]
    fn a_short_press_approves_nothing_and_a_full_hold_approves_once() {
        let mut control = HoldToApprove::default();
        control.offer(request(1));
        control.press(0.0);
        assert_eq!(control.tick(400.0), None);
        assert!((control.progress(500.0) - 0.5).abs() < 1e-9);
        control.release();
        assert_eq!(
            control.tick(1500.0),
            None,
            "released before the second was up"
        );
        assert_eq!(control.progress(1500.0), 0.0);
        control.press(2000.0);
        assert_eq!(control.tick(2999.0), None);
        assert_eq!(control.tick(3000.0), request(1));
        // Held on: nothing more, and the control is disabled while the approval is in flight.
        assert_eq!(control.tick(3100.0), None);
        assert!(!control.enabled(3100.0));
        control.press(3200.0);
        assert_eq!(control.tick(4300.0), None, "no second send while in flight");
        control.answered();
        assert!(control.enabled(4400.0));
    }

    #[test]
    fn a_hold_for_one_request_never_approves_the_next() {
        let mut control = HoldToApprove::default();
        control.offer(request(1));
        control.press(0.0);
        // The start was approved elsewhere and the next gate opened mid-hold.
        control.offer(request(2));
        assert_eq!(control.tick(1500.0), None);
        control.offer(None);
        control.press(2000.0);
        assert_eq!(control.tick(3500.0), None, "nothing to approve");
        assert!(!control.enabled(3500.0));
    }

    #[test]
    fn a_lost_answer_does_not_lock_the_control() {
        let mut control = HoldToApprove::default();
        control.offer(request(1));
        control.press(0.0);
        assert!(control.tick(1000.0).is_some());
        assert!(!control.enabled(1000.0 + IN_FLIGHT_MS - 1.0));
        assert!(control.enabled(1000.0 + IN_FLIGHT_MS));
    }

    #[test]
    fn the_text_says_where_what_and_which_policy() {
        let start = approval_text(
            Some(StereoSourceKind::Capture),
            "moe-act-small",
            "r-000003",
            Approving::Start,
        );
        assert_eq!(
            start,
            "Approve the start of r-000003 · on THE REAL ARM (UR5e) · policy moe-act-small"
        );
        let gate = approval_text(
            Some(StereoSourceKind::Sim),
            "expert",
            "r-000003",
            Approving::Transition {
                phase: Some(Phase::Retract),
                gate: Some("Retract needs the operator's approval"),
            },
        );
        assert!(
            gate.contains("Retract needs the operator's approval"),
            "{gate}"
        );
        assert!(gate.contains("the phantom"), "{gate}");
        let phase_only = approval_text(
            None,
            "act",
            "r-1",
            Approving::Transition {
                phase: Some(Phase::Retract),
                gate: None,
            },
        );
        assert!(
            phase_only.contains("Retract needs the operator's approval"),
            "{phase_only}"
        );
    }
}
