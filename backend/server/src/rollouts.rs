//! The roll-outs the server has run, as the API reports them.
//!
//! Bookkeeping only: the supervisor in `surgmoe-runtime` decides every state; this registry
//! follows its events (tagged with the runtime's roll-out number) and adds what the API shows:
//! ids, who created it, the wall times of creation, approval and end, and the end reason. The
//! snapshot's state is the truth for the current roll-out: an event lost to a lagging channel is
//! reconciled from it.

use surgmoe_shared::message::SupervisorEventNotice;
use surgmoe_shared::rest::{FaultAcknowledgement, RolloutState, RolloutStatus, StereoSourceKind};

/// Events kept per roll-out for `GET /api/rollouts/{id}/events` (the audit log keeps all).
pub const EVENTS_KEPT: usize = 10_000;

/// One roll-out.
#[derive(Debug, Clone, PartialEq)]
pub struct RolloutRecord {
    pub status: RolloutStatus,
    /// The runtime's roll-out number.
    pub number: u64,
    pub max_duration_s: Option<f64>,
    pub note: Option<String>,
    pub created_by: String,
    /// The supervisor's decisions, oldest first (the last [`EVENTS_KEPT`]).
    pub events: std::collections::VecDeque<SupervisorEventNotice>,
    /// Events dropped from the front of `events`.
    pub events_dropped: u64,
    /// A stop for the time limit has been sent.
    pub time_limit_sent: bool,
}

/// What a new roll-out is made of.
#[derive(Debug, Clone, PartialEq)]
pub struct NewRollout {
    pub number: u64,
    pub source: StereoSourceKind,
    pub policy: String,
    pub created_at_ms: u64,
    pub max_duration_s: Option<f64>,
    pub note: Option<String>,
    pub created_by: String,
}

/// Every roll-out of this server run, in creation order.
#[derive(Debug, Default)]
pub struct Registry {
    records: Vec<RolloutRecord>,
}

/// Ids read `r-000001`, in creation order.
pub fn rollout_id(ordinal: usize) -> String {
    format!("r-{ordinal:06}")
}

impl Registry {
    /// Registers a roll-out created in the runtime (it is in `awaiting_approval`).
    pub fn create(&mut self, new: NewRollout) -> RolloutStatus {
        let status = RolloutStatus {
            id: rollout_id(self.records.len() + 1),
            state: RolloutState::AwaitingApproval,
            source: new.source,
            policy: new.policy,
            created_at_ms: new.created_at_ms,
            approved_at_ms: None,
            ended_at_ms: None,
            end_reason: None,
            episode_index: None,
            frames: 0,
            // What is pending comes from the loop's state (the hub fills it in).
            pending_approval: None,
            fault_acknowledged: None,
        };
        self.records.push(RolloutRecord {
            status: status.clone(),
            number: new.number,
            max_duration_s: new.max_duration_s,
            note: new.note,
            created_by: new.created_by,
            events: std::collections::VecDeque::new(),
            events_dropped: 0,
            time_limit_sent: false,
        });
        status
    }

    pub fn get(&self, id: &str) -> Option<&RolloutRecord> {
        self.records.iter().find(|r| r.status.id == id)
    }

    pub fn by_number(&self, number: u64) -> Option<&RolloutRecord> {
        self.records.iter().rev().find(|r| r.number == number)
    }

    pub fn by_number_mut(&mut self, number: u64) -> Option<&mut RolloutRecord> {
        self.records.iter_mut().rev().find(|r| r.number == number)
    }

    /// The newest roll-out.
    pub fn current(&self) -> Option<&RolloutRecord> {
        self.records.last()
    }

    pub fn current_mut(&mut self) -> Option<&mut RolloutRecord> {
        self.records.last_mut()
    }

    pub fn list(&self) -> Vec<RolloutStatus> {
        self.records.iter().map(|r| r.status.clone()).collect()
    }

    /// Follows one supervisor event of roll-out `number`; the new status and the state before
    /// when the state changed. Events of an unknown number (the runtime's initial idle roll-out)
    /// are ignored.
    pub fn apply(
        &mut self,
        number: u64,
        notice: SupervisorEventNotice,
        approved_start: bool,
    ) -> Option<(RolloutStatus, RolloutState)> {
        let record = self.by_number_mut(number)?;
        let previous = record.status.state;
        if approved_start && record.status.approved_at_ms.is_none() {
            record.status.approved_at_ms = Some(notice.at_ms);
        }
        record.status.state = notice.to;
        if notice.to.is_terminal() && record.status.ended_at_ms.is_none() {
            record.status.ended_at_ms = Some(notice.at_ms);
            record.status.end_reason = Some(notice.message.clone());
        }
        if record.events.len() == EVENTS_KEPT {
            record.events.pop_front();
            record.events_dropped += 1;
        }
        record.events.push_back(notice);
        (previous != record.status.state).then(|| (record.status.clone(), previous))
    }

    /// Records the operator's acknowledgement of the fault roll-out `number` ended in (the loop
    /// says which one faulted; its fault event may not have been applied here yet, so the state
    /// is set too): its new status, or `None` for an unknown roll-out or one acknowledged already.
    pub fn acknowledge(
        &mut self,
        number: u64,
        acknowledgement: FaultAcknowledgement,
    ) -> Option<RolloutStatus> {
        let record = self.by_number_mut(number)?;
        if record.status.fault_acknowledged.is_some() {
            return None;
        }
        record.status.state = RolloutState::Faulted;
        record.status.fault_acknowledged = Some(acknowledgement);
        Some(record.status.clone())
    }

    /// Sets the current roll-out's state from the runtime's snapshot (after lost events).
    pub fn reconcile(
        &mut self,
        number: u64,
        state: RolloutState,
        at_ms: u64,
    ) -> Option<(RolloutStatus, RolloutState)> {
        let record = self.by_number_mut(number)?;
        let previous = record.status.state;
        if previous == state {
            return None;
        }
        record.status.state = state;
        if state.is_terminal() && record.status.ended_at_ms.is_none() {
            record.status.ended_at_ms = Some(at_ms);
            record.status.end_reason = Some("ended (events were lost; see the audit log)".into());
        }
        Some((record.status.clone(), previous))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn new(number: u64) -> NewRollout {
        NewRollout {
            number,
            source: StereoSourceKind::Sim,
            policy: "expert".to_owned(),
            created_at_ms: 1000,
            max_duration_s: None,
            note: None,
            created_by: "olivia".to_owned(),
        }
    }

    fn notice(
        code: &str,
        from: RolloutState,
        to: RolloutState,
        at_ms: u64,
    ) -> SupervisorEventNotice {
        SupervisorEventNotice {
            rollout_id: String::new(),
            at_ms,
            code: code.to_owned(),
            message: format!("{code} happened"),
            from,
            to,
        }
    }

    #[test]
    fn a_faulted_roll_out_takes_one_acknowledgement_even_before_its_fault_event() {
        let acknowledgement = |reason: &str| FaultAcknowledgement {
            by: "olivia".to_owned(),
            reason: reason.to_owned(),
            at_ms: 5000,
        };
        let mut registry = Registry::default();
        assert!(
            registry
                .acknowledge(2, acknowledgement("no roll-out"))
                .is_none(),
            "an unknown roll-out"
        );
        registry.create(new(2));
        // The loop faulted it and has acknowledged the fault; the fault event is on its way.
        let status = registry
            .acknowledge(2, acknowledgement("the policy restarted"))
            .unwrap();
        assert_eq!(status.state, RolloutState::Faulted);
        assert_eq!(
            status
                .fault_acknowledged
                .as_ref()
                .map(|a| a.reason.as_str()),
            Some("the policy restarted")
        );
        assert!(
            registry.acknowledge(2, acknowledgement("again")).is_none(),
            "the first acknowledgement stands"
        );
        // The late fault event changes nothing of it.
        registry.apply(
            2,
            notice(
                "inference_stall",
                RolloutState::AwaitingApproval,
                RolloutState::Faulted,
                4000,
            ),
            false,
        );
        assert_eq!(
            registry.current().unwrap().status.fault_acknowledged,
            Some(acknowledgement("the policy restarted"))
        );
        assert_eq!(
            registry.current().unwrap().status.state,
            RolloutState::Faulted
        );
    }

    #[test]
    fn events_move_the_status_and_the_end_is_stamped_once() {
        let mut registry = Registry::default();
        let first = registry.create(new(2));
        assert_eq!(first.id, "r-000001");
        assert_eq!(first.state, RolloutState::AwaitingApproval);
        let (status, previous) = registry
            .apply(
                2,
                notice(
                    "approved",
                    RolloutState::AwaitingApproval,
                    RolloutState::Held,
                    2000,
                ),
                true,
            )
            .unwrap();
        assert_eq!(
            (status.state, previous),
            (RolloutState::Held, RolloutState::AwaitingApproval)
        );
        assert_eq!(status.approved_at_ms, Some(2000));
        // A refusal keeps the state: no update, but the event is kept.
        assert!(
            registry
                .apply(
                    2,
                    notice(
                        "command_refused",
                        RolloutState::Held,
                        RolloutState::Held,
                        2500
                    ),
                    false
                )
                .is_none()
        );
        let (status, _) = registry
            .apply(
                2,
                notice("aborted", RolloutState::Held, RolloutState::Aborted, 3000),
                false,
            )
            .unwrap();
        assert_eq!(status.ended_at_ms, Some(3000));
        assert_eq!(status.end_reason.as_deref(), Some("aborted happened"));
        assert_eq!(registry.get("r-000001").unwrap().events.len(), 3);
        // The runtime's initial roll-out (number 1) was never created through the API.
        assert!(
            registry
                .apply(
                    1,
                    notice(
                        "started",
                        RolloutState::Idle,
                        RolloutState::AwaitingApproval,
                        1
                    ),
                    false
                )
                .is_none()
        );
        let second = registry.create(new(3));
        assert_eq!(second.id, "r-000002");
        assert_eq!(registry.current().unwrap().status.id, "r-000002");
        assert_eq!(registry.list().len(), 2);
    }

    #[test]
    fn a_lost_event_is_reconciled_from_the_snapshot() {
        let mut registry = Registry::default();
        registry.create(new(1));
        let (status, previous) = registry.reconcile(1, RolloutState::Faulted, 5000).unwrap();
        assert_eq!(previous, RolloutState::AwaitingApproval);
        assert_eq!(status.ended_at_ms, Some(5000));
        assert!(registry.reconcile(1, RolloutState::Faulted, 6000).is_none());
    }

    #[test]
    fn only_the_newest_events_are_kept() {
        let mut registry = Registry::default();
        registry.create(new(1));
        for i in 0..(EVENTS_KEPT as u64 + 5) {
            registry.apply(
                1,
                notice(
                    "command_refused",
                    RolloutState::AwaitingApproval,
                    RolloutState::AwaitingApproval,
                    i,
                ),
                false,
            );
        }
        let record = registry.get("r-000001").unwrap();
        assert_eq!(record.events.len(), EVENTS_KEPT);
        assert_eq!(record.events_dropped, 5);
        assert_eq!(record.events.front().unwrap().at_ms, 5);
    }
}
