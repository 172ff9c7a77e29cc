//! Per-episode success of each sub-task, judged from the simulated state (definitions in
//! `docs/sim.md`):
//!
//! - **reaching**: the open jaws came within [`REACH_TOLERANCE_M`] of the target grasp point, or
//!   closed on the bowel within the grasp's tolerance of it (a grasp on target has reached it,
//!   however it approached: the sub-tasks are cumulative, as in the paper's tables);
//! - **grasping**: the robot held the bowel within [`GRASP_ARC_TOLERANCE_M`] (arc length) of the
//!   target for at least [`GRASP_HOLD_S`] without interruption;
//! - **retracting**: with both graspers holding and the robot's first grasp kept, the segment
//!   between them became straight and fold-free (chord/arc >= 0.95, no turn sharper than 45°);
//! - **maintaining tension**: over the final [`MAINTAIN_WINDOW_S`] of the episode, every frame has
//!   both grasps held, the segment straight and the tension within the band;
//! - **end to end**: all four.

use serde::{Deserialize, Serialize};

use crate::world::World;

pub const REACH_TOLERANCE_M: f64 = 0.005;
pub const GRASP_ARC_TOLERANCE_M: f64 = 0.01;
pub const GRASP_HOLD_S: f64 = 0.5;
pub const MAINTAIN_WINDOW_S: f64 = 1.5;
/// Tension band of a maintained retraction, N: taut, and far below tearing.
pub const TENSION_BAND_N: (f64, f64) = (0.15, 2.5);

#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct Success {
    pub reaching: bool,
    pub grasping: bool,
    pub retracting: bool,
    pub maintaining: bool,
    pub end_to_end: bool,
}

impl Success {
    /// The sub-tasks in order, with their names.
    pub fn stages(&self) -> [(&'static str, bool); 5] {
        [
            ("reaching", self.reaching),
            ("grasping", self.grasping),
            ("retracting", self.retracting),
            ("maintaining", self.maintaining),
            ("end_to_end", self.end_to_end),
        ]
    }
}

/// Watches an episode frame by frame and decides each sub-task's success at the end.
#[derive(Debug, Clone, Default)]
pub struct SuccessMonitor {
    reached: bool,
    grasp_held_s: f64,
    grasped: bool,
    /// The robot's grasp has been interrupted since `grasped` (a later retraction does not count).
    grasp_lost: bool,
    retracted: bool,
    /// Per frame: were the maintain-tension criteria met?
    maintain_ok: Vec<bool>,
    /// Closest approach of the open jaws to the target, m.
    pub closest_approach_m: f64,
}

impl SuccessMonitor {
    pub fn new() -> Self {
        Self {
            closest_approach_m: f64::INFINITY,
            ..Self::default()
        }
    }

    /// Call after every step.
    pub fn observe(&mut self, world: &World) {
        let dt = world.dt();
        let attached = world.robot.grasper.attached;
        if !self.grasped && attached.is_none() {
            let d = (world.robot.tip() - world.target_surface()).norm();
            self.closest_approach_m = self.closest_approach_m.min(d);
            self.reached |= d <= REACH_TOLERANCE_M;
        }
        let on_target = attached.is_some_and(|a| {
            (a.arc_position_m - world.spec.target_arc_m).abs() <= GRASP_ARC_TOLERANCE_M
        });
        if on_target {
            self.reached = true;
            self.grasp_held_s += dt;
            if self.grasp_held_s >= GRASP_HOLD_S - 1e-9 {
                self.grasped = true;
            }
        } else {
            self.grasp_held_s = 0.0;
            if self.grasped {
                self.grasp_lost = true;
            }
        }
        let straight = world.span_straightness().is_some_and(|s| s.is_straight());
        if self.grasped && !self.grasp_lost && straight {
            self.retracted = true;
        }
        let tension_ok = world
            .span_tension_n()
            .is_some_and(|t| (TENSION_BAND_N.0..=TENSION_BAND_N.1).contains(&t));
        self.maintain_ok
            .push(self.grasped && !self.grasp_lost && straight && tension_ok);
    }

    /// How long, up to the last observed frame, the maintain-tension criteria have held without a
    /// break, seconds.
    pub fn maintained_s(&self, dt: f64) -> f64 {
        self.maintain_ok.iter().rev().take_while(|&&ok| ok).count() as f64 * dt
    }

    /// The verdict, with the final window counted back from the last observed frame. Called
    /// mid-episode it says which sub-tasks are reached so far (callers time them this way).
    pub fn verdict(&self, dt: f64) -> Success {
        let window = ((MAINTAIN_WINDOW_S / dt).round() as usize).max(1);
        let maintaining = self.retracted
            && self.maintain_ok.len() >= window
            && self.maintain_ok[self.maintain_ok.len() - window..]
                .iter()
                .all(|&ok| ok);
        let (reaching, grasping, retracting) = (self.reached, self.grasped, self.retracted);
        Success {
            reaching,
            grasping,
            retracting,
            maintaining,
            end_to_end: reaching && grasping && retracting && maintaining,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::grasp::Attachment;
    use crate::scene::{Condition, EpisodeSpec};

    #[test]
    fn a_grasp_on_the_target_counts_as_reaching_it() {
        let mut world = World::new(EpisodeSpec::evaluation(Condition::Id, 0, 7)).unwrap();
        let mut monitor = SuccessMonitor::new();
        monitor.observe(&world);
        assert!(
            !monitor.verdict(world.dt()).reaching,
            "the start is far away"
        );
        // Jaws closed 8 mm (arc) from the target: within the grasp's tolerance, outside reach's.
        let arc = world.spec.target_arc_m + 0.008;
        world.robot.grasper.attached = Some(Attachment::at_arc(0, arc));
        for _ in 0..30 {
            monitor.observe(&world);
        }
        let verdict = monitor.verdict(world.dt());
        assert!(verdict.grasping, "{verdict:?}");
        assert!(verdict.reaching, "{verdict:?}");
    }
}
