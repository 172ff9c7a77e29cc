//! The true task phase of a running episode, read off the simulated state: what the phase *is*,
//! whoever drives the robot (the scripted expert, a checkpoint, a person).
//!
//! The transitions are the scripted expert's own switching conditions, so under the expert the
//! oracle and the expert agree frame for frame (a test checks it); under a learned policy the
//! oracle is the reference that the gate's phase probabilities are scored against.
//!
//! - `Idle` → `ApproachGrasp`: the surgeon has pointed at the target for the cue dwell;
//! - `ApproachGrasp` → `Hold`: the robot's jaws hold the bowel;
//! - `Hold` → `Retract`: the surgeon has held the opposite end for the hold dwell;
//! - `Retract` → `MaintainTension`: the span is straight and taut, or the tension is at its
//!   upper bound;
//! - from `Hold`, `Retract` or `MaintainTension` back to `ApproachGrasp` when the robot's grasp is
//!   lost (the task is to grasp again).

use surgmoe_shared::Phase;

use crate::expert::ExpertParams;
use crate::metrics::MAX_TURN_RAD;
use crate::world::{SurgeonStage, World};

/// Tracks the true phase frame by frame; call [`TruePhase::observe`] after every step.
#[derive(Debug, Clone)]
pub struct TruePhase {
    params: ExpertParams,
    phase: Phase,
}

impl TruePhase {
    /// The oracle with the thresholds of the scripted expert.
    pub fn new(params: ExpertParams) -> TruePhase {
        TruePhase {
            params,
            phase: Phase::Idle,
        }
    }

    pub fn phase(&self) -> Phase {
        self.phase
    }

    /// Updates the phase from the world's state and returns it.
    pub fn observe(&mut self, world: &World) -> Phase {
        let p = &self.params;
        let holding = world.robot.grasper.attached.is_some();
        self.phase = match self.phase {
            Phase::Idle => {
                let cue = world.surgeon.stage == SurgeonStage::Pointing
                    && world.surgeon.stage_time_s >= p.cue_dwell_s;
                if cue {
                    Phase::ApproachGrasp
                } else {
                    Phase::Idle
                }
            }
            Phase::ApproachGrasp => {
                if holding {
                    Phase::Hold
                } else {
                    Phase::ApproachGrasp
                }
            }
            _ if !holding => Phase::ApproachGrasp,
            Phase::Hold => {
                let surgeon_holds = world.surgeon.stage == SurgeonStage::Holding
                    && world.surgeon.stage_time_s >= p.surgeon_hold_dwell_s;
                if surgeon_holds {
                    Phase::Retract
                } else {
                    Phase::Hold
                }
            }
            Phase::Retract => {
                let tension = world.span_tension_n().unwrap_or(0.0);
                let straight = world.span_straightness().is_some_and(|s| {
                    s.chord_over_arc >= p.retract_chord_over_arc
                        && s.max_turn_rad <= p.retract_turn_rad.min(MAX_TURN_RAD)
                });
                if straight && tension >= p.tension_min_n || tension >= p.tension_max_n {
                    Phase::MaintainTension
                } else {
                    Phase::Retract
                }
            }
            Phase::MaintainTension => Phase::MaintainTension,
        };
        self.phase
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::expert::Expert;
    use crate::scene::{Condition, EpisodeSpec};

    #[test]
    fn under_the_expert_the_oracle_and_the_expert_agree_on_almost_every_frame() {
        let params = ExpertParams::default();
        let mut world = World::new(EpisodeSpec::evaluation(Condition::Id, 3, 7)).expect("starts");
        let mut expert = Expert::new(params, 7);
        let mut oracle = TruePhase::new(params);
        let (mut frames, mut agree, mut seen_maintain) = (0, 0, false);
        while !expert.done() && expert.failure.is_none() && frames < 900 {
            // The expert decides its phase from the state before it acts; so does the oracle.
            let truth = oracle.observe(&world);
            let step = expert.act(&world);
            agree += usize::from(truth == step.phase);
            seen_maintain |= truth == Phase::MaintainTension;
            world.step(&step.executed);
            frames += 1;
        }
        assert!(expert.done(), "the expert finished");
        assert!(seen_maintain);
        // The expert switches inside `act`, the oracle one frame later at most at each boundary.
        assert!(agree + 5 >= frames, "{agree} of {frames} frames agree");
    }
}
