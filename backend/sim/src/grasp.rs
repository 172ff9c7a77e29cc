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

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Attachment {
    pub particle: usize,
    /// Arc length from the chain's first particle to the grasped one, at the moment of grasping.
    pub arc_position_m: f64,
    /// Offset from the jaw tip to the particle, kept while held.
    offset: Vector3<f64>,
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
}

impl Grasper {
    pub fn new(params: GraspParams) -> Self {
        Self {
            params,
            attached: None,
            armed: true,
        }
    }

    fn remove_anchor(chain: &mut Chain, particle: usize) {
        chain.anchors.retain(|a| a.particle != particle);
    }

    /// Call before each physics step with the jaw tip and closure; updates the grasp constraint.
    pub fn command(&mut self, chain: &mut Chain, tip: Vector3<f64>, closure: f64) -> GraspEvent {
        let p = self.params;
        if closure <= p.open_at {
            self.armed = true;
            if let Some(a) = self.attached.take() {
                Self::remove_anchor(chain, a.particle);
                return GraspEvent::Released;
            }
            return GraspEvent::None;
        }
        if let Some(a) = &self.attached {
            let target = tip + a.offset;
            if let Some(anchor) = chain.anchors.iter_mut().find(|x| x.particle == a.particle) {
                anchor.target = target;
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
                let offset = chain.positions[i] - tip;
                self.attached = Some(Attachment {
                    particle: i,
                    arc_position_m: chain.arc_length(0, i),
                    offset,
                });
                chain.anchors.push(Anchor {
                    particle: i,
                    target: tip + offset,
                    compliance: p.compliance,
                });
                self.armed = false;
                return GraspEvent::Attached;
            }
        }
        GraspEvent::None
    }

    /// The grasp constraint's force after a step, N (0 when nothing is held).
    pub fn force_n(&self, chain: &Chain) -> f64 {
        let Some(a) = &self.attached else { return 0.0 };
        chain
            .anchors
            .iter()
            .find(|x| x.particle == a.particle)
            .map_or(0.0, |anchor| {
                (chain.positions[a.particle] - anchor.target).norm() / anchor.compliance.max(1e-12)
            })
    }

    /// Call after each physics step: a grasp pulled harder than the slip force lets go.
    pub fn check_slip(&mut self, chain: &mut Chain) -> GraspEvent {
        if self.force_n(chain) > self.params.slip_force_n
            && let Some(a) = self.attached.take()
        {
            Self::remove_anchor(chain, a.particle);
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
        let mut g = Grasper::new(GraspParams::default());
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
        let mut g = Grasper::new(GraspParams {
            slip_force_n: 0.5,
            ..GraspParams::default()
        });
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
