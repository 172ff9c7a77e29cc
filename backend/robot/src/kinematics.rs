//! UR5e forward and inverse kinematics from the official (standard) DH table, in DH frames:
//! frame 0 is the controller's Base, frame 6 the tool flange (`tool0`).
//!
//! The closed-form IK follows the structure of Hawkins' UR analysis, re-derived here directly in
//! DH frames (no ROS `base_link` / `ee_link` rotations):
//! * θ1 from the wrist centre p05 = p06 − d6·z6: ρ·sin(θ1 − ψ) = d4, two shoulder branches;
//! * in frame 1 the rotation is R16 = Rz(θ2+θ3+θ4)·Ry(−θ5)·Rz(θ6), so cos θ5 = R16[2,2] (two wrist
//!   branches) and θ6 = atan2(−R16[2,1]/sin θ5, R16[2,0]/sin θ5);
//! * θ2, θ3 from the planar two-link problem on the frame-4 origin (two elbow branches), θ4 from
//!   the sum θ2+θ3+θ4 read off R16.

use std::f64::consts::{PI, TAU};

use nalgebra::{
    Isometry3, Matrix3, Matrix6, Point3, Rotation3, Translation3, UnitQuaternion, Vector3,
};

/// Six joint angles, base to wrist 3, radians.
pub type Joints = [f64; 6];

/// Standard DH parameters of a six-joint UR arm.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DhParameters {
    pub a: [f64; 6],
    pub d: [f64; 6],
    pub alpha: [f64; 6],
}

/// The UR5e's official DH table (Universal Robots, "DH parameters for calculations of kinematics
/// and dynamics"). Individual arms deviate by 1–2 mm from it; see the calibration module.
pub const UR5E: DhParameters = DhParameters {
    a: [0.0, -0.425, -0.3922, 0.0, 0.0, 0.0],
    d: [0.1625, 0.0, 0.0, 0.1333, 0.0997, 0.0996],
    alpha: [PI / 2.0, 0.0, 0.0, PI / 2.0, -PI / 2.0, 0.0],
};

/// Joint position limits of the UR5e: ±2π on every joint; the elbow cannot physically pass ±π.
pub const JOINT_LIMIT: f64 = TAU;
pub const ELBOW_LIMIT: f64 = PI;
/// The UR5e's hardware joint speed limit, rad/s (every joint).
pub const MAX_JOINT_SPEED_RAD_S: f64 = PI;

/// Joint `joint`'s position limit, radians (±).
pub fn joint_limit(joint: usize) -> f64 {
    if joint == 2 { ELBOW_LIMIT } else { JOINT_LIMIT }
}

/// The three binary choices that separate the (up to) eight IK solutions.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Branch {
    /// Which side of the base axis the arm plane passes (sign of cos(θ1 − ψ)).
    pub shoulder_positive: bool,
    /// Sign of sin θ5.
    pub wrist_positive: bool,
    /// Sign of sin θ3.
    pub elbow_positive: bool,
}

impl Branch {
    /// All eight branches.
    pub fn all() -> impl Iterator<Item = Branch> {
        (0..8u8).map(|bits| Branch {
            shoulder_positive: bits & 1 != 0,
            wrist_positive: bits & 2 != 0,
            elbow_positive: bits & 4 != 0,
        })
    }
}

/// One IK solution, each angle in (−π, π], with the branch it belongs to.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IkSolution {
    pub joints: Joints,
    pub branch: Branch,
}

/// At most eight IK solutions in a fixed array: the RCM controller solves IK every servo cycle,
/// and the servo cycle allocates nothing.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IkSolutions {
    items: [IkSolution; 8],
    len: usize,
}

impl IkSolutions {
    const fn new() -> IkSolutions {
        IkSolutions {
            items: [IkSolution {
                joints: [0.0; 6],
                branch: Branch {
                    shoulder_positive: true,
                    wrist_positive: true,
                    elbow_positive: true,
                },
            }; 8],
            len: 0,
        }
    }

    fn push(&mut self, solution: IkSolution) {
        if let Some(slot) = self.items.get_mut(self.len) {
            *slot = solution;
            self.len += 1;
        }
    }
}

impl std::ops::Deref for IkSolutions {
    type Target = [IkSolution];
    fn deref(&self) -> &[IkSolution] {
        &self.items[..self.len]
    }
}

impl IntoIterator for IkSolutions {
    type Item = IkSolution;
    type IntoIter = std::iter::Take<std::array::IntoIter<IkSolution, 8>>;
    fn into_iter(self) -> Self::IntoIter {
        self.items.into_iter().take(self.len)
    }
}

impl<'a> IntoIterator for &'a IkSolutions {
    type Item = &'a IkSolution;
    type IntoIter = std::slice::Iter<'a, IkSolution>;
    fn into_iter(self) -> Self::IntoIter {
        self.iter()
    }
}

/// How close a configuration is to each of the UR's singularities (larger is safer).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SingularityMargins {
    /// |sin θ5|: 0 when wrist axes 4 and 6 are parallel.
    pub wrist: f64,
    /// Distance of the wrist centre from the cylinder of radius d4 about the base axis, metres.
    pub shoulder_m: f64,
    /// 1 − |cos θ3|: 0 with the arm fully stretched or folded.
    pub elbow: f64,
}

/// Below this |sin θ5| the IK takes θ6 from the caller (the wrist singularity leaves it free).
const WRIST_DEGENERATE: f64 = 1e-10;
/// Tolerance for clamping cosines that rounding pushed just past ±1.
const COSINE_SLACK: f64 = 1e-9;

impl DhParameters {
    /// Transform of one DH link: Rz(θ) · Tz(d) · Tx(a) · Rx(α).
    fn link(&self, index: usize, theta: f64) -> Isometry3<f64> {
        let (st, ct) = theta.sin_cos();
        let (sa, ca) = self.alpha[index].sin_cos();
        let rotation = Matrix3::new(ct, -st * ca, st * sa, st, ct * ca, -ct * sa, 0.0, sa, ca);
        Isometry3::from_parts(
            Translation3::new(self.a[index] * ct, self.a[index] * st, self.d[index]),
            // Closed form; `from_matrix` would iterate, and this runs six times per FK.
            UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(rotation)),
        )
    }

    /// Base → flange.
    pub fn forward(&self, q: &Joints) -> Isometry3<f64> {
        (0..6).fold(Isometry3::identity(), |t, i| t * self.link(i, q[i]))
    }

    /// Base → frame i for i = 0..=6 (frame 0 is the identity).
    pub fn frames(&self, q: &Joints) -> [Isometry3<f64>; 7] {
        let mut frames = [Isometry3::identity(); 7];
        for i in 0..6 {
            frames[i + 1] = frames[i] * self.link(i, q[i]);
        }
        frames
    }

    /// Geometric Jacobian of a point rigidly attached to the flange (`flange_point` in flange
    /// coordinates), in the base frame: rows 0–2 linear velocity, rows 3–5 angular velocity.
    pub fn jacobian(&self, q: &Joints, flange_point: &Point3<f64>) -> Matrix6<f64> {
        let frames = self.frames(q);
        let point = frames[6] * flange_point;
        let mut jacobian = Matrix6::zeros();
        for (i, frame) in frames.iter().take(6).enumerate() {
            let axis = frame.rotation * Vector3::z();
            let origin = frame.translation.vector;
            let linear = axis.cross(&(point.coords - origin));
            jacobian.fixed_view_mut::<3, 1>(0, i).copy_from(&linear);
            jacobian.fixed_view_mut::<3, 1>(3, i).copy_from(&axis);
        }
        jacobian
    }

    /// The branch a configuration lies on.
    pub fn branch_of(&self, q: &Joints) -> Branch {
        let wrist_centre = self.wrist_centre(&self.forward(q));
        let (s1, c1) = q[0].sin_cos();
        Branch {
            shoulder_positive: wrist_centre.x * c1 + wrist_centre.y * s1 >= 0.0,
            wrist_positive: q[4].sin() >= 0.0,
            elbow_positive: q[2].sin() >= 0.0,
        }
    }

    /// Singularity margins of a configuration.
    pub fn margins(&self, q: &Joints) -> SingularityMargins {
        let wrist_centre = self.wrist_centre(&self.forward(q));
        SingularityMargins {
            wrist: q[4].sin().abs(),
            shoulder_m: wrist_centre.xy().norm() - self.d[3],
            elbow: 1.0 - q[2].cos().abs(),
        }
    }

    fn wrist_centre(&self, flange: &Isometry3<f64>) -> Vector3<f64> {
        flange.translation.vector - self.d[5] * (flange.rotation * Vector3::z())
    }

    /// Every IK solution of a flange pose (up to 8), angles in (−π, π]. `q6_hint` is used for θ6
    /// at the wrist singularity, where it is not determined. Empty when the pose is out of reach
    /// or not finite.
    pub fn inverse(&self, flange: &Isometry3<f64>, q6_hint: f64) -> IkSolutions {
        let [_, a2, a3, ..] = self.a;
        let d4 = self.d[3];
        let rotation = flange.rotation.to_rotation_matrix();
        let p05 = self.wrist_centre(flange);
        let rho = p05.xy().norm();
        if !rho.is_finite() || !rotation.matrix().iter().all(|v| v.is_finite()) || rho < d4 {
            return IkSolutions::new();
        }
        let psi = p05.y.atan2(p05.x);
        let spread = (d4 / rho).clamp(-1.0, 1.0).acos();
        let mut solutions = IkSolutions::new();
        for shoulder_positive in [true, false] {
            let q1 = psi + PI / 2.0 + if shoulder_positive { -spread } else { spread };
            let frame1 = self.link(0, q1);
            let t16 = frame1.inverse() * flange;
            let r16 = t16.rotation.to_rotation_matrix();
            let c5 = r16[(2, 2)];
            if c5.abs() > 1.0 + COSINE_SLACK {
                continue;
            }
            let acos5 = c5.clamp(-1.0, 1.0).acos();
            for wrist_positive in [true, false] {
                let q5 = if wrist_positive { acos5 } else { -acos5 };
                let s5 = q5.sin();
                let q6 = if s5.abs() < WRIST_DEGENERATE {
                    q6_hint
                } else {
                    (-r16[(2, 1)] / s5).atan2(r16[(2, 0)] / s5)
                };
                // R16 = Rz(q234) · Ry(−q5) · Rz(q6)  =>  Rz(q234) = R16 · (Ry(−q5) Rz(q6))ᵀ
                let wrist = Rotation3::from_axis_angle(&Vector3::y_axis(), -q5)
                    * Rotation3::from_axis_angle(&Vector3::z_axis(), q6);
                let r234 = r16 * wrist.inverse();
                let q234 = r234[(1, 0)].atan2(r234[(0, 0)]);
                // Frame-4 origin in frame 1: p16 minus the wrist's own offsets.
                let t56 = self.link(4, q5) * self.link(5, q6);
                let p14 = (t16 * t56.inverse()).translation.vector;
                let (x, y) = (p14.x, p14.y);
                let c3 = (x * x + y * y - a2 * a2 - a3 * a3) / (2.0 * a2 * a3);
                if c3.abs() > 1.0 + COSINE_SLACK {
                    continue;
                }
                let acos3 = c3.clamp(-1.0, 1.0).acos();
                for elbow_positive in [true, false] {
                    let q3 = if elbow_positive { acos3 } else { -acos3 };
                    let q2 = y.atan2(x) - (a3 * q3.sin()).atan2(a2 + a3 * q3.cos());
                    let q4 = q234 - q2 - q3;
                    solutions.push(IkSolution {
                        joints: [q1, q2, q3, q4, q5, q6].map(wrap_to_pi),
                        branch: Branch {
                            shoulder_positive,
                            wrist_positive,
                            elbow_positive,
                        },
                    });
                }
            }
        }
        solutions
    }
}

/// The angle in (−π, π].
pub fn wrap_to_pi(angle: f64) -> f64 {
    let wrapped = (angle + PI).rem_euclid(TAU) - PI;
    if wrapped <= -PI {
        wrapped + TAU
    } else {
        wrapped
    }
}

/// The representative of `angle` (mod 2π) nearest to `reference`.
pub fn unwrap_near(angle: f64, reference: f64) -> f64 {
    reference + wrap_to_pi(angle - reference)
}

/// `joints` with each angle moved to its representative nearest `reference`; `Err(joint)` names
/// the first joint whose representative is outside the UR5e's limits (±2π, elbow ±π).
pub fn unwrap_within_limits(joints: &Joints, reference: &Joints) -> Result<Joints, usize> {
    let mut out = [0.0; 6];
    for i in 0..6 {
        let angle = unwrap_near(joints[i], reference[i]);
        let limit = joint_limit(i);
        if angle.abs() > limit + 1e-12 {
            return Err(i);
        }
        out[i] = angle;
    }
    Ok(out)
}

/// Position error (m) and rotation error (rad) between two poses.
pub fn pose_error(a: &Isometry3<f64>, b: &Isometry3<f64>) -> (f64, f64) {
    (
        (a.translation.vector - b.translation.vector).norm(),
        a.rotation.angle_to(&b.rotation),
    )
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    pub(crate) use surgmoe_shared::rng::Rng;

    #[test]
    fn zero_configuration_matches_the_dh_table() {
        // All joints at zero: the arm is stretched along −x of the base.
        let flange = UR5E.forward(&[0.0; 6]);
        let p = flange.translation.vector;
        let expected = Vector3::new(-0.425 - 0.3922, -(0.1333 + 0.0996), 0.1625 - 0.0997);
        assert!((p - expected).norm() < 1e-12, "{p}");
    }

    #[test]
    fn ik_round_trips_on_ten_thousand_random_configurations() {
        let mut rng = Rng::new(7);
        let mut checked = 0;
        let mut worst_position = 0.0f64;
        let mut worst_rotation = 0.0f64;
        let mut branch_counts = std::collections::HashMap::new();
        while checked < 10_000 {
            let q: Joints = std::array::from_fn(|_| rng.uniform_range(-PI, PI));
            let margins = UR5E.margins(&q);
            if margins.wrist < 1e-3 || margins.shoulder_m < 1e-3 || margins.elbow < 1e-6 {
                continue;
            }
            checked += 1;
            let flange = UR5E.forward(&q);
            let solutions = UR5E.inverse(&flange, q[5]);
            assert!(!solutions.is_empty(), "no solution for {q:?}");
            // Every solution reaches the pose.
            for solution in &solutions {
                let (position, rotation) = pose_error(&UR5E.forward(&solution.joints), &flange);
                worst_position = worst_position.max(position);
                worst_rotation = worst_rotation.max(rotation);
                assert_eq!(
                    UR5E.branch_of(&solution.joints),
                    solution.branch,
                    "{solution:?}"
                );
                *branch_counts.entry(solution.branch).or_insert(0usize) += 1;
            }
            // The original configuration is among them, on its own branch.
            let branch = UR5E.branch_of(&q);
            let same = solutions
                .iter()
                .find(|s| s.branch == branch)
                .expect("own branch");
            let delta = (0..6)
                .map(|i| wrap_to_pi(same.joints[i] - q[i]).abs())
                .fold(0.0, f64::max);
            assert!(delta < 1e-6, "{q:?} came back as {:?}", same.joints);
        }
        assert!(
            worst_position <= 1e-9,
            "worst position error {worst_position} m"
        );
        assert!(
            worst_rotation <= 1e-9,
            "worst rotation error {worst_rotation} rad"
        );
        assert_eq!(
            branch_counts.len(),
            8,
            "every branch was exercised: {branch_counts:?}"
        );
    }

    #[test]
    fn unreachable_and_non_finite_poses_have_no_solution() {
        let far = Isometry3::translation(2.0, 0.0, 0.3);
        assert!(UR5E.inverse(&far, 0.0).is_empty());
        let nan = Isometry3::translation(f64::NAN, 0.0, 0.3);
        assert!(UR5E.inverse(&nan, 0.0).is_empty());
        // Inside the shoulder cylinder (wrist centre within d4 of the base axis).
        let inside = Isometry3::translation(0.02, 0.01, 0.4);
        assert!(UR5E.inverse(&inside, 0.0).is_empty());
    }

    #[test]
    fn wrist_singularity_uses_the_hint_for_q6() {
        let q = [0.3, -1.2, 1.4, -0.5, 0.0, 0.7];
        let flange = UR5E.forward(&q);
        for solution in UR5E.inverse(&flange, 0.7) {
            let (position, rotation) = pose_error(&UR5E.forward(&solution.joints), &flange);
            assert!(position < 1e-9 && rotation < 1e-9, "{solution:?}");
        }
    }

    #[test]
    fn jacobian_matches_finite_differences() {
        let q = [0.4, -1.1, 1.3, -1.7, -1.4, 0.2];
        let tip = Point3::new(0.0, 0.0, 0.35);
        let jacobian = UR5E.jacobian(&q, &tip);
        let h = 1e-7;
        for i in 0..6 {
            let mut plus = q;
            let mut minus = q;
            plus[i] += h;
            minus[i] -= h;
            let numeric = (UR5E.forward(&plus) * tip - UR5E.forward(&minus) * tip) / (2.0 * h);
            let analytic = jacobian.fixed_view::<3, 1>(0, i);
            assert!(
                (numeric - analytic).norm() < 1e-6,
                "joint {i}: {numeric} vs {analytic}"
            );
            let rotation = UR5E.forward(&plus).rotation * UR5E.forward(&minus).rotation.inverse();
            let omega = rotation.scaled_axis() / (2.0 * h);
            assert!(
                (omega - jacobian.fixed_view::<3, 1>(3, i)).norm() < 1e-6,
                "joint {i}"
            );
        }
    }

    #[test]
    fn unwrapping_picks_the_nearest_representative_within_limits() {
        assert!((unwrap_near(-PI + 0.1, PI - 0.1) - (PI + 0.1)).abs() < 1e-12);
        assert!((wrap_to_pi(3.0 * PI) - PI).abs() < 1e-12);
        let reference = [6.0, 0.0, 0.0, 0.0, 0.0, 0.0];
        let unwrapped = unwrap_within_limits(&[-0.2, 0.0, 0.0, 0.0, 0.0, 0.0], &reference).unwrap();
        assert!((unwrapped[0] - (TAU - 0.2)).abs() < 1e-12);
        // Nearest representative beyond +2π is refused, not silently wrapped the long way.
        assert_eq!(
            unwrap_within_limits(&[0.2, 0.0, 0.0, 0.0, 0.0, 0.0], &reference),
            Err(0)
        );
        // The elbow may not pass ±π.
        assert_eq!(
            unwrap_within_limits(
                &[0.0, 0.0, -3.0, 0.0, 0.0, 0.0],
                &[0.0, 0.0, 3.0, 0.0, 0.0, 0.0]
            ),
            Err(2)
        );
    }
}
