//! XPBD particle chain for the bowel segment (Macklin et al., "XPBD", 2016): substeps with one
//! constraint iteration each, distance constraints for stretch, distance constraints over two
//! segments for bending, compliant anchors, a floor (the organ bed), gravity and damping.
//!
//! Each constraint C with compliance alpha (m/N) gets, per substep h, the multiplier update
//! dlambda = (-C - alpha~ lambda) / (sum w_i |grad C_i|^2 + alpha~), alpha~ = alpha / h^2, which
//! makes the static stretch under a load F equal to alpha * F, independent of the time step.

use nalgebra::Vector3;

/// One distance constraint between particles `a` and `b`.
#[derive(Debug, Clone, Copy)]
struct Distance {
    a: usize,
    b: usize,
    rest: f64,
    compliance: f64,
}

/// A rigid capsule (an instrument's shaft and jaws) that pushes the bowel out of its way.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Capsule {
    pub a: Vector3<f64>,
    pub b: Vector3<f64>,
    /// Distance from the capsule axis to the bowel centreline at contact: tool radius plus the
    /// compressed bowel radius.
    pub contact_radius_m: f64,
}

impl Capsule {
    /// Closest point on the axis segment to `p`.
    pub fn closest_point(&self, p: &Vector3<f64>) -> Vector3<f64> {
        let ab = self.b - self.a;
        let len2 = ab.norm_squared();
        let t = if len2 > 0.0 {
            ((p - self.a).dot(&ab) / len2).clamp(0.0, 1.0)
        } else {
            0.0
        };
        self.a + ab * t
    }
}

/// The tag of anchors that belong to the tissue itself (mesentery, continuing bowel); every
/// other tag is a grasp.
pub const TISSUE_TAG: u32 = 0;

/// A compliant attachment of a particle to a target point (mesentery, continuing bowel, a grasp).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Anchor {
    pub particle: usize,
    pub target: Vector3<f64>,
    pub compliance: f64,
    /// Who owns the anchor (tissue, or which grasper), so owners remove only their own.
    pub tag: u32,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ChainParams {
    /// Number of particles.
    pub particles: usize,
    pub length_m: f64,
    pub mass_kg: f64,
    /// Stretch compliance per segment, m/N.
    pub stretch_compliance: f64,
    /// Bending compliance (distance over two segments), m/N.
    pub bend_compliance: f64,
    /// Velocity damping per second (fraction of velocity removed).
    pub damping_per_s: f64,
    pub gravity: Vector3<f64>,
    pub substeps: usize,
    /// Height of the organ bed (z, camera-independent world frame); particles stay above it.
    pub floor_z: f64,
    /// Share of a resting particle's sliding on the bed undone each substep (Coulomb-like
    /// friction of wet serosa on the organ bed; 0 = frictionless).
    pub floor_friction: f64,
}

impl Default for ChainParams {
    fn default() -> Self {
        Self {
            particles: 21,
            length_m: 0.20,
            mass_kg: 0.06,
            stretch_compliance: 2e-4,
            bend_compliance: 5e-2,
            damping_per_s: 2.0,
            gravity: Vector3::new(0.0, 0.0, -9.81),
            substeps: 20,
            floor_z: 0.0,
            floor_friction: 0.0,
        }
    }
}

#[derive(Debug, Clone)]
pub struct Chain {
    pub params: ChainParams,
    pub positions: Vec<Vector3<f64>>,
    velocities: Vec<Vector3<f64>>,
    inv_mass: Vec<f64>,
    distances: Vec<Distance>,
    pub anchors: Vec<Anchor>,
    /// Instruments in the scene this step; particles are projected out of them.
    pub capsules: Vec<Capsule>,
}

impl Chain {
    /// A straight chain from `start` along `direction`, resting at its rest lengths.
    pub fn straight(params: ChainParams, start: Vector3<f64>, direction: Vector3<f64>) -> Self {
        let n = params.particles.max(2);
        let segment = params.length_m / (n - 1) as f64;
        let dir = direction.try_normalize(1e-12).unwrap_or_else(Vector3::x);
        let positions: Vec<Vector3<f64>> =
            (0..n).map(|i| start + dir * (segment * i as f64)).collect();
        let mut distances: Vec<Distance> = (0..n - 1)
            .map(|i| Distance {
                a: i,
                b: i + 1,
                rest: segment,
                compliance: params.stretch_compliance,
            })
            .collect();
        distances.extend((0..n.saturating_sub(2)).map(|i| Distance {
            a: i,
            b: i + 2,
            rest: 2.0 * segment,
            compliance: params.bend_compliance,
        }));
        Self {
            params,
            velocities: vec![Vector3::zeros(); n],
            inv_mass: vec![(n as f64) / params.mass_kg; n],
            positions,
            distances,
            anchors: Vec::new(),
            capsules: Vec::new(),
        }
    }

    /// Makes particle `i` immovable (infinite mass).
    pub fn pin(&mut self, i: usize) {
        self.inv_mass[i] = 0.0;
    }

    pub fn set_particle_mass(&mut self, i: usize, mass_kg: f64) {
        self.inv_mass[i] = if mass_kg > 0.0 { 1.0 / mass_kg } else { 0.0 };
    }

    /// Advances by `dt` seconds. Non-finite inputs never enter the state: a step that would produce
    /// them leaves the chain where it was and returns false.
    pub fn step(&mut self, dt: f64) -> bool {
        if !(dt.is_finite() && dt > 0.0)
            || self
                .anchors
                .iter()
                .any(|a| !a.target.iter().all(|v| v.is_finite()))
        {
            return false;
        }
        let saved = (self.positions.clone(), self.velocities.clone());
        let mut held = vec![false; self.positions.len()];
        for anchor in self.anchors.iter().filter(|a| a.tag != TISSUE_TAG) {
            held[anchor.particle] = true;
        }
        let n_sub = self.params.substeps.max(1);
        let h = dt / n_sub as f64;
        let keep = (1.0 - self.params.damping_per_s * h).clamp(0.0, 1.0);
        for _ in 0..n_sub {
            let previous = self.positions.clone();
            for i in 0..self.positions.len() {
                if self.inv_mass[i] > 0.0 {
                    self.velocities[i] += self.params.gravity * h;
                    self.positions[i] += self.velocities[i] * h;
                }
            }
            let h2 = h * h;
            for d in &self.distances {
                let (wa, wb) = (self.inv_mass[d.a], self.inv_mass[d.b]);
                let delta = self.positions[d.a] - self.positions[d.b];
                let len = delta.norm();
                if wa + wb == 0.0 || len < 1e-12 {
                    continue;
                }
                let grad = delta / len;
                let c = len - d.rest;
                // One iteration per substep: lambda starts at zero each substep.
                let dlambda = -c / (wa + wb + d.compliance / h2);
                self.positions[d.a] += grad * (dlambda * wa);
                self.positions[d.b] -= grad * (dlambda * wb);
            }
            for anchor in &self.anchors {
                let w = self.inv_mass[anchor.particle];
                let delta = self.positions[anchor.particle] - anchor.target;
                let len = delta.norm();
                if w == 0.0 || len < 1e-12 {
                    continue;
                }
                let dlambda = -len / (w + anchor.compliance / h2);
                self.positions[anchor.particle] += delta / len * (dlambda * w);
            }
            for (i, p) in self.positions.iter_mut().enumerate() {
                // Tissue held in jaws moves with the jaws, not against the shafts.
                if self.inv_mass[i] == 0.0 || held[i] {
                    continue;
                }
                for capsule in &self.capsules {
                    let closest = capsule.closest_point(p);
                    let away = *p - closest;
                    let d = away.norm();
                    if d < capsule.contact_radius_m {
                        // On the axis itself any perpendicular will do; pick one deterministically.
                        let direction = away.try_normalize(1e-9).unwrap_or_else(|| {
                            let axis = capsule.b - capsule.a;
                            axis.cross(&Vector3::z())
                                .try_normalize(1e-9)
                                .unwrap_or_else(Vector3::x)
                        });
                        *p = closest + direction * capsule.contact_radius_m;
                    }
                }
            }
            let (floor, friction) = (self.params.floor_z, self.params.floor_friction);
            for (p, before) in self.positions.iter_mut().zip(&previous) {
                if p.z <= floor {
                    p.z = floor;
                    p.x -= (p.x - before.x) * friction;
                    p.y -= (p.y - before.y) * friction;
                }
            }
            for ((v, p), before) in self
                .velocities
                .iter_mut()
                .zip(&self.positions)
                .zip(&previous)
            {
                *v = (p - before) / h * keep;
            }
        }
        let finite = self
            .positions
            .iter()
            .chain(&self.velocities)
            .all(|v| v.iter().all(|x| x.is_finite()));
        if !finite {
            (self.positions, self.velocities) = saved;
        }
        finite
    }

    /// Arc length of the chain between particles `a` and `b`.
    pub fn arc_length(&self, a: usize, b: usize) -> f64 {
        let (a, b) = (a.min(b), a.max(b));
        (a..b)
            .map(|i| (self.positions[i + 1] - self.positions[i]).norm())
            .sum()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn static_stretch_under_a_known_load_matches_the_compliance() {
        // One segment hanging from a pinned particle with a 0.1 kg load: extension = alpha * m g.
        let params = ChainParams {
            particles: 2,
            length_m: 0.05,
            stretch_compliance: 1e-3,
            bend_compliance: 1e-3,
            damping_per_s: 20.0,
            floor_z: -10.0,
            ..ChainParams::default()
        };
        let mut chain = Chain::straight(params, Vector3::zeros(), Vector3::new(0.0, 0.0, -1.0));
        chain.pin(0);
        chain.set_particle_mass(1, 0.1);
        for _ in 0..2000 {
            assert!(chain.step(0.01));
        }
        let extension = chain.arc_length(0, 1) - 0.05;
        let expected = 1e-3 * 0.1 * 9.81;
        assert!(
            (extension - expected).abs() < 0.03 * expected,
            "extension {extension}, expected {expected}"
        );
    }

    #[test]
    fn the_chain_drapes_onto_the_bed_and_stays_finite_under_extreme_commands() {
        let mut chain = Chain::straight(
            ChainParams::default(),
            Vector3::new(0.0, 0.0, 0.05),
            Vector3::x(),
        );
        for _ in 0..300 {
            assert!(chain.step(1.0 / 60.0));
        }
        assert!(
            chain.positions.iter().all(|p| p.z >= 0.0 && p.z < 0.01),
            "draped on the bed"
        );
        // Yank one end 1 km away in one step through a stiff anchor: no NaN, no explosion.
        chain.anchors.push(Anchor {
            particle: 20,
            target: Vector3::new(1000.0, 0.0, 0.0),
            compliance: 0.0,
            tag: 0,
        });
        for _ in 0..10 {
            assert!(chain.step(1.0 / 60.0));
        }
        assert!(
            chain
                .positions
                .iter()
                .all(|p| p.iter().all(|v| v.is_finite()))
        );
        // A NaN target is refused and changes nothing.
        let before = chain.positions.clone();
        chain.anchors[0].target = Vector3::new(f64::NAN, 0.0, 0.0);
        assert!(!chain.step(1.0 / 60.0));
        assert_eq!(chain.positions, before);
        assert!(!chain.step(f64::NAN));
    }

    #[test]
    fn same_inputs_same_trajectory() {
        let run = || {
            let mut chain = Chain::straight(
                ChainParams::default(),
                Vector3::new(0.0, 0.0, 0.03),
                Vector3::x(),
            );
            chain.anchors.push(Anchor {
                particle: 0,
                target: Vector3::new(0.0, 0.0, 0.03),
                compliance: 1e-4,
                tag: 0,
            });
            for _ in 0..100 {
                chain.step(1.0 / 60.0);
            }
            chain.positions
        };
        assert_eq!(run(), run());
    }

    #[test]
    fn instruments_push_the_bowel_aside_but_not_tissue_they_hold() {
        let params = ChainParams {
            gravity: Vector3::zeros(),
            floor_z: -1.0,
            ..ChainParams::default()
        };
        let mut chain = Chain::straight(params, Vector3::zeros(), Vector3::x());
        // A vertical shaft through the middle of the chain.
        chain.capsules.push(Capsule {
            a: Vector3::new(0.1, 0.0, -0.05),
            b: Vector3::new(0.1, 0.0, 0.05),
            contact_radius_m: 0.01,
        });
        for _ in 0..30 {
            assert!(chain.step(1.0 / 60.0));
        }
        for p in &chain.positions {
            let d = (p - chain.capsules[0].closest_point(p)).norm();
            assert!(d >= 0.01 - 1e-9, "inside the shaft: {d}");
        }
        // A particle held by a grasp is left where the grasp puts it.
        let mut held = Chain::straight(params, Vector3::zeros(), Vector3::x());
        held.capsules = chain.capsules.clone();
        held.anchors.push(Anchor {
            particle: 10,
            target: Vector3::new(0.1, 0.0, 0.0),
            compliance: 0.0,
            tag: 1,
        });
        assert!(held.step(1.0 / 60.0));
        assert!((held.positions[10] - Vector3::new(0.1, 0.0, 0.0)).norm() < 1e-6);
    }
}
