//! The servo stage: one body for every servo cycle, live or headless.
//!
//! Each cycle: read the rig's measured state, take the newest policy output (interpolated to the
//! servo rate: an action is a tip delta over one policy period, spread over the servo cycles in
//! it and never extrapolated past it), ask the supervisor, and send the rig either that move or a
//! hold. The cycle allocates nothing and waits on nothing; the clock is an argument, so headless
//! evaluation calls it in simulated time and gets the same result on any machine.
//!
//! [`VirtualOperator`] is the auto-approving operator with a virtual deadman that `surgmoe eval`
//! uses: it drives the very same supervisor through the same commands a person would send.

use std::time::Duration;

use surgmoe_shared::message::Role;
use surgmoe_shared::rest::RolloutState;

use crate::clock::Stamp;
use crate::policy::PolicyOutput;
use crate::rig::{Rig, RigRefusal, RigStatus, ServoOrder};
use crate::supervisor::{
    Cause, Command, DeadmanPosition, Decision, Gate, Observations, Refusal, State, Supervisor,
    SupervisorConfig, SupervisorEvent,
};

/// Spreads one policy action over the servo cycles of its period.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Interpolator {
    frame_index: Option<u64>,
    per_cycle_m: [f64; 3],
    remaining: Duration,
    close: Option<bool>,
}

impl Interpolator {
    const fn new() -> Interpolator {
        Interpolator {
            frame_index: None,
            per_cycle_m: [0.0; 3],
            remaining: Duration::ZERO,
            close: None,
        }
    }

    /// Loads a new output; returns true when it is new.
    fn load(&mut self, output: &PolicyOutput, servo: Duration, policy: Duration) -> bool {
        if self.frame_index == Some(output.frame_index) {
            return false;
        }
        let share = servo.as_secs_f64() / policy.as_secs_f64();
        self.frame_index = Some(output.frame_index);
        self.per_cycle_m = output.delta_camera_m.map(|d| d * share);
        self.remaining = policy;
        self.close = Some(output.close);
        true
    }

    /// This cycle's delta; zero once the action's period is used up.
    fn take(&mut self, servo: Duration) -> [f64; 3] {
        // Half a cycle of slack: 1/30 s is not a whole number of nanosecond cycles.
        if self.remaining > servo / 2 {
            self.remaining = self.remaining.saturating_sub(servo);
            self.per_cycle_m
        } else {
            [0.0; 3]
        }
    }
}

/// Counters of a run, published with every snapshot.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ServoStats {
    pub cycles: u64,
    pub moves: u64,
    pub holds: u64,
    /// Moves refused by the rig (RCM controller or arm) plus outputs refused by the limit check.
    pub refusals: u64,
    /// Entries into Held or AwaitingApproval after the start.
    pub hold_events: u64,
    pub max_rcm_error_m: f64,
}

/// What one cycle did.
#[derive(Debug, Clone, PartialEq)]
pub struct CycleReport {
    pub decision: Decision,
    pub order: ServoOrder,
    /// The state measured before the order.
    pub status: RigStatus,
    pub refused: Option<RigRefusal>,
}

/// The servo stage.
#[derive(Debug, Clone)]
pub struct ServoStage {
    supervisor: Supervisor,
    interpolator: Interpolator,
    policy_period: Duration,
    last_refused: bool,
    recording_ok: bool,
    episodes_recording_ok: bool,
    audit_ok: bool,
    stats: ServoStats,
    /// The rig's enabling device is the deadman: the console's heartbeats are refused and the
    /// rig's reading becomes one heartbeat per cycle.
    deadman_from_rig: bool,
    rig_deadman_seq: u64,
}

impl ServoStage {
    /// `policy_period` is the time one action spans (the training data's frame period).
    pub fn new(config: SupervisorConfig, policy_period: Duration, now: Stamp) -> ServoStage {
        ServoStage {
            supervisor: Supervisor::new(config, now),
            interpolator: Interpolator::new(),
            policy_period,
            last_refused: false,
            recording_ok: true,
            episodes_recording_ok: true,
            audit_ok: true,
            stats: ServoStats::default(),
            deadman_from_rig: false,
            rig_deadman_seq: 0,
        }
    }

    /// The rig's hardware enabling device is the deadman (it takes precedence over the
    /// console's): see [`crate::rig::Rig::has_enabling_device`].
    #[must_use]
    pub fn with_deadman_from_rig(mut self, from_rig: bool) -> ServoStage {
        self.deadman_from_rig = from_rig;
        self
    }

    /// The deadman is the rig's enabling device.
    pub fn deadman_from_rig(&self) -> bool {
        self.deadman_from_rig
    }

    pub fn supervisor(&self) -> &Supervisor {
        &self.supervisor
    }

    pub fn state(&self) -> State {
        self.supervisor.state()
    }

    pub fn stats(&self) -> ServoStats {
        self.stats
    }

    /// The recorder reports whether it keeps up; a failure faults the roll-out.
    pub fn set_recording_ok(&mut self, ok: bool) {
        self.recording_ok = ok;
    }

    /// The server's episode recorder, reported apart from the cycle log so that one recovering
    /// never clears the other's failure.
    pub fn set_episodes_recording_ok(&mut self, ok: bool) {
        self.episodes_recording_ok = ok;
    }

    /// The server reports whether its audit log can be written; while it cannot, the arm holds.
    pub fn set_audit_ok(&mut self, ok: bool) {
        self.audit_ok = ok;
    }

    /// An operator, supervisor or system command.
    pub fn command(
        &mut self,
        command: &Command,
        now: Stamp,
    ) -> Result<Option<SupervisorEvent>, Refusal> {
        // The console's heartbeats are not the deadman here; losing the console (its lease) still
        // holds the arm, and the device must then be released and pressed again.
        if self.deadman_from_rig && matches!(command, Command::Deadman { .. }) {
            return Err(Refusal::DeadmanIsTheEnablingDevice);
        }
        self.supervisor.command(command, now)
    }

    /// One servo cycle. `latest` is the newest policy output, `frame_at` the capture time of the
    /// newest frame.
    pub fn cycle(
        &mut self,
        rig: &mut dyn Rig,
        latest: Option<&PolicyOutput>,
        frame_at: Option<Stamp>,
        now: Stamp,
    ) -> CycleReport {
        let servo = rig.servo_period();
        let status = rig.status();
        let before = self.supervisor.state().rollout_state();
        // The rig's enabling device, read this cycle, is this cycle's heartbeat: a device out
        // of its middle position holds at once, its return is the press edge. A rig that says
        // it has one and reports none this cycle counts as released.
        self.deadman_from_rig |= status.enabling_device.is_some();
        let rig_deadman_event = if self.deadman_from_rig {
            self.rig_deadman_seq += 1;
            let position = if status.enabling_device == Some(true) {
                DeadmanPosition::Pressed
            } else {
                DeadmanPosition::Released
            };
            self.supervisor
                .command(
                    &Command::Deadman {
                        seq: self.rig_deadman_seq,
                        position,
                    },
                    now,
                )
                .ok()
                .flatten()
        } else {
            None
        };
        let fresh = latest.is_some_and(|o| self.interpolator.load(o, servo, self.policy_period));
        let delta = self.interpolator.take(servo);
        let observations = Observations {
            frame_at,
            policy_at: latest.map(|o| o.at),
            policy_ok: latest.is_none_or(|o| o.ok),
            policy_step_m: latest.map_or(0.0, PolicyOutput::step_m),
            phase: latest.and_then(|o| o.phase),
            fresh_policy_output: fresh,
            robot_mode: status.mode,
            rcm_error_m: status.rcm_error_m,
            tool_force_n: status.tool_force_n,
            gripper_closed: status.holding,
            tip_camera_m: status.tip_camera_m,
            last_command_refused: self.last_refused,
            recording_ok: self.recording_ok && self.episodes_recording_ok,
            audit_ok: self.audit_ok,
        };
        let mut decision = self.supervisor.tick(&observations, now);
        if decision.event.is_none() {
            decision.event = rig_deadman_event;
        }
        let order = match (decision.gate, self.interpolator.close) {
            (Gate::Move, Some(close)) => ServoOrder::Move {
                delta_camera_m: delta,
                close,
            },
            _ => ServoOrder::Hold,
        };
        let report = rig.servo(order);
        self.last_refused = report.refused.is_some();
        self.count(&decision, before, &status, report.refused.is_some());
        CycleReport {
            decision,
            order,
            status,
            refused: report.refused,
        }
    }

    fn count(
        &mut self,
        decision: &Decision,
        before: RolloutState,
        status: &RigStatus,
        refused: bool,
    ) {
        let s = &mut self.stats;
        s.cycles += 1;
        match decision.gate {
            Gate::Move => s.moves += 1,
            Gate::Hold => s.holds += 1,
        }
        let limit_refusal = decision
            .event
            .as_ref()
            .is_some_and(|e| matches!(e.cause, Cause::CommandRefused { .. }));
        s.refusals += u64::from(refused) + u64::from(limit_refusal);
        let held_now = matches!(
            decision.state,
            RolloutState::Held | RolloutState::AwaitingApproval
        );
        if held_now && before == RolloutState::Running {
            s.hold_events += 1;
        }
        if status.rcm_error_m.is_finite() {
            s.max_rcm_error_m = s.max_rcm_error_m.max(status.rcm_error_m);
        }
    }
}

/// The auto-approving operator of headless evaluation, with a virtual deadman.
///
/// It approves whatever awaits approval and holds the deadman, giving the release → press edge the
/// supervisor asks for after every stop, one heartbeat per cycle. The gates therefore cost
/// evaluation the same cycles they would cost an attentive operator at minimum.
#[derive(Debug, Clone, Default)]
pub struct VirtualOperator {
    seq: u64,
    last: Option<DeadmanPosition>,
    pub approvals: u32,
}

impl VirtualOperator {
    pub fn act(&mut self, servo: &mut ServoStage, now: Stamp) {
        if let State::AwaitingApproval { approval_id, .. } = servo.state()
            && servo
                .command(
                    &Command::Approve {
                        by: Role::Operator,
                        approval_id,
                    },
                    now,
                )
                .is_ok()
        {
            self.approvals += 1;
        }
        let position = if !servo.supervisor().deadman_armed()
            && self.last != Some(DeadmanPosition::Released)
        {
            DeadmanPosition::Released
        } else {
            DeadmanPosition::Pressed
        };
        self.seq += 1;
        // A virtual heartbeat is never stale: its sequence number only grows.
        let _ = servo.command(
            &Command::Deadman {
                seq: self.seq,
                position,
            },
            now,
        );
        self.last = Some(position);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::policy::ChunkBuf;

    fn output(index: u64, delta: [f64; 3]) -> PolicyOutput {
        PolicyOutput {
            frame_index: index,
            frame_at: Stamp::ZERO,
            at: Stamp::ZERO,
            ok: true,
            delta_camera_m: delta,
            close: false,
            gripper_prob: 0.0,
            phase_probs: None,
            phase: None,
            chunk: ChunkBuf::EMPTY,
            latency_ms: 0.0,
        }
    }

    #[test]
    fn an_action_is_spread_over_its_period_and_never_extrapolated() {
        let servo = Duration::from_millis(2);
        let policy = Duration::from_secs_f64(1.0 / 30.0);
        let mut i = Interpolator::new();
        assert!(i.load(&output(0, [0.0017, 0.0, 0.0]), servo, policy));
        assert!(
            !i.load(&output(0, [0.0017, 0.0, 0.0]), servo, policy),
            "same output"
        );
        let mut total = 0.0;
        for _ in 0..40 {
            total += i.take(servo)[0];
        }
        assert!((total - 0.0017).abs() < 0.0017 / 16.0, "moved {total}");
        // Equal rates: exactly the action, once.
        let mut i = Interpolator::new();
        i.load(&output(3, [0.001, 0.002, 0.0]), policy, policy);
        assert_eq!(i.take(policy), [0.001, 0.002, 0.0]);
        assert_eq!(i.take(policy), [0.0; 3]);
    }
}
