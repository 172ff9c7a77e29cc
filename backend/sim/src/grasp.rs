//! Grasping the bowel: jaws that close within reach of the bowel surface attach the nearest chain
//! particle with a compliant constraint (hysteresis between closing and opening), and the grasp slips
//! when the constraint's force exceeds a threshold. The grasp's arc-length position is recorded.

use nalgebra::Vector3;

use crate::xpbd::{Anchor, Chain};

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GraspParams {
    /// Bowel radius: the chain is the centreline, the surface is this far from it.
    pub bowel_radius_m: f64,
    /// How far from the surface closing jaws still catch tissue.
    pub reach_m: f64,
    /// Closure (0 open .. 1 closed) at which the jaws grip, and below which they let go.
    pub close_at: f64,
    pub open_at: f64,
    /// Compliance of the grasp constraint, m/N.
    pub compliance: f64,
    /// Force above which tissue slips out of the jaws, N.
    pub slip_force_n: f64,
}

impl Default for GraspParams {
    fn default() -> Self {
        Self {
            bowel_radius_m: 0.012,
            reach_m: 0.004,
            close_at: 0.8,
            open_at: 0.3,
            compliance: 1e-4,
            slip_force_n: 3.0,
        }
    }
}

/// Consecutive overloaded checks (frames) before the tissue slips out.
pub const SLIP_CHECKS: u32 = 3;

/// How much softer the hold on the particles beside the jaw tip is than on the nearest one.
const NEIGHBOUR_COMPLIANCE_FACTOR: f64 = 30.0;

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Attachment {
    pub particle: usize,
    /// Arc length from the chain's first particle to the grasped one, at the moment of grasping.
    pub arc_position_m: f64,
    /// The particles between the jaws (the nearest one and its neighbours: the jaws hold a
    /// length of bowel, not a point) with their offsets from the jaw tip, kept while held.
    held: [Option<(usize, Vector3<f64>)>; 3],
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum GraspEvent {
    None,
    Attached,
    Released,
    Slipped,
}

#[derive(Debug, Clone)]
pub struct Grasper {
    pub params: GraspParams,
    pub attached: Option<Attachment>,
    /// The jaws must open past `open_at` before they can grip again (after a slip or a release).
    armed: bool,
    /// Tag of this grasper's anchors in the chain.
    tag: u32,
    /// Consecutive checks with the force above the slip threshold.
    overloaded: u32,
}

#[cfg(test)]
impl Attachment {
    /// A grasp of `particle` at `arc_position_m`, for tests of what judges grasps.
    pub(crate) fn at_arc(particle: usize, arc_position_m: f64) -> Attachment {
        Attachment {
            particle,
            arc_position_m,
            held: [None; 3],
        }
    }
}

impl Grasper {
    /// A grasper whose constraints carry `tag` (distinct per grasper and from the tissue's).
    pub fn new(params: GraspParams, tag: u32) -> Self {
        Self {
            params,
            attached: None,
            armed: true,
            tag,
            overloaded: 0,
        }
    }

    fn remove_anchor(&self, chain: &mut Chain) {
        chain.anchors.retain(|a| a.tag != self.tag);
    }

    /// Call before each physics step with the jaw tip and closure; updates the grasp constraint.
    pub fn command(&mut self, chain: &mut Chain, tip: Vector3<f64>, closure: f64) -> GraspEvent {
        let p = self.params;
        if closure <= p.open_at {
            self.armed = true;
            if self.attached.take().is_some() {
                self.remove_anchor(chain);
                return GraspEvent::Released;
            }
            return GraspEvent::None;
        }
        if let Some(a) = &self.attached {
            let tag = self.tag;
            for (particle, offset) in a.held.iter().flatten() {
                if let Some(anchor) = chain
                    .anchors
                    .iter_mut()
                    .find(|x| x.tag == tag && x.particle == *particle)
                {
                    anchor.target = tip + offset;
                }
            }
            return GraspEvent::None;
        }
        if closure >= p.close_at && self.armed {
            let nearest = chain
                .positions
                .iter()
                .enumerate()
                .map(|(i, x)| (i, (x - tip).norm()))
                .min_by(|a, b| a.1.total_cmp(&b.1));
            if let Some((i, d)) = nearest
                && d <= p.bowel_radius_m + p.reach_m
            {
                let mut held = [None; 3];
                let neighbours = [Some(i), i.checked_sub(1), Some(i + 1)];
                for (slot, j) in held.iter_mut().zip(neighbours) {
                    let Some(j) = j.filter(|&j| j < chain.positions.len()) else {
                        continue;
                    };
                    let offset = chain.positions[j] - tip;
                    *slot = Some((j, offset));
                    // The tissue beside the jaw tip pivots in the jaws: those constraints are soft.
                    let compliance = if j == i {
                        p.compliance
                    } else {
                        p.compliance * NEIGHBOUR_COMPLIANCE_FACTOR
                    };
                    chain.anchors.push(Anchor {
                        particle: j,
                        target: tip + offset,
                        compliance,
                        tag: self.tag,
                    });
                }
                self.attached = Some(Attachment {
                    particle: i,
                    arc_position_m: chain.arc_length(0, i),
                    held,
                });
                self.armed = false;
                return GraspEvent::Attached;
            }
        }
        GraspEvent::None
    }

    /// The force the jaws exert on the tissue after a step, N (0 when nothing is held): the
    /// resultant of the grasp constraints (XPBD: f = -C / alpha at convergence).
    pub fn force_n(&self, chain: &Chain) -> f64 {
        if self.attached.is_none() {
            return 0.0;
        }
        chain
            .anchors
            .iter()
            .filter(|a| a.tag == self.tag)
            .map(|a| (a.target - chain.positions[a.particle]) / a.compliance.max(1e-12))
            .sum::<Vector3<f64>>()
            .norm()
    }

    /// Call after each physics step: a grasp pulled harder than the slip force for
    /// [`SLIP_CHECKS`] consecutive checks lets go (one contact spike does not pull tissue out
    /// of the jaws; a sustained overload does).
    pub fn check_slip(&mut self, chain: &mut Chain) -> GraspEvent {
        if self.force_n(chain) <= self.params.slip_force_n {
            self.overloaded = 0;
            return GraspEvent::None;
        }
        self.overloaded += 1;
        if self.overloaded >= SLIP_CHECKS && self.attached.take().is_some() {
            self.overloaded = 0;
            self.remove_anchor(chain);
            return GraspEvent::Slipped;
        }
        GraspEvent::None
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::xpbd::ChainParams;

    fn bowel() -> Chain {
        let params = ChainParams {
            floor_z: -1.0,
            gravity: Vector3::zeros(),
            ..ChainParams::default()
        };
        let mut chain = Chain::straight(params, Vector3::zeros(), Vector3::x());
        chain.pin(0);
        chain.pin(20);
        chain
    }

    #[test]
    fn attaches_within_reach_holds_with_hysteresis_and_releases() {
        let mut chain = bowel();
        let mut g = Grasper::new(GraspParams::default(), 1);
        let far = Vector3::new(0.1, 0.0, 0.03);
        assert_eq!(
            g.command(&mut chain, far, 1.0),
            GraspEvent::None,
            "out of reach"
        );
        assert_eq!(g.command(&mut chain, far, 0.0), GraspEvent::None);
        let near = Vector3::new(0.1, 0.0, 0.014);
        assert_eq!(
            g.command(&mut chain, near, 0.5),
            GraspEvent::None,
            "not closed enough"
        );
        assert_eq!(g.command(&mut chain, near, 0.9), GraspEvent::Attached);
        let a = g.attached.unwrap();
        assert_eq!(a.particle, 10);
        assert!((a.arc_position_m - 0.1).abs() < 1e-9);
        // Hysteresis: opening to 0.5 keeps the grasp; below 0.3 lets go.
        assert_eq!(g.command(&mut chain, near, 0.5), GraspEvent::None);
        assert!(g.attached.is_some());
        // Lifting 1 cm pulls the grasped particle along.
        let lifted = near + Vector3::new(0.0, 0.0, 0.01);
        for _ in 0..120 {
            g.command(&mut chain, lifted, 1.0);
            chain.step(1.0 / 60.0);
            assert_eq!(g.check_slip(&mut chain), GraspEvent::None);
        }
        assert!(
            chain.positions[10].z > 0.008,
            "held and lifted: {}",
            chain.positions[10].z
        );
        assert_eq!(g.command(&mut chain, lifted, 0.2), GraspEvent::Released);
        assert!(chain.anchors.is_empty());
    }

    #[test]
    fn slips_when_pulled_beyond_the_threshold() {
        let mut chain = bowel();
        let mut g = Grasper::new(
            GraspParams {
                slip_force_n: 0.5,
                ..GraspParams::default()
            },
            1,
        );
        let near = Vector3::new(0.1, 0.0, 0.013);
        assert_eq!(g.command(&mut chain, near, 1.0), GraspEvent::Attached);
        // Pinned ends: pulling 10 cm straight up stretches the bowel beyond what the jaws can hold.
        let mut slipped = false;
        for step in 0..240 {
            let tip = near + Vector3::new(0.0, 0.0, 0.1 * (f64::from(step) / 60.0).min(1.0));
            g.command(&mut chain, tip, 1.0);
            chain.step(1.0 / 60.0);
            if g.check_slip(&mut chain) == GraspEvent::Slipped {
                slipped = true;
                break;
            }
        }
        assert!(slipped);
        assert!(g.attached.is_none() && chain.anchors.is_empty());
        // Still closed: no re-grip until the jaws open first.
        assert_eq!(g.command(&mut chain, near, 1.0), GraspEvent::None);
        g.command(&mut chain, near, 0.0);
        for _ in 0..120 {
            chain.step(1.0 / 60.0);
        }
        assert_eq!(
            g.command(&mut chain, Vector3::new(0.1, 0.0, 0.014), 1.0),
            GraspEvent::Attached
        );
    }
}
