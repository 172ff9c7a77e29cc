//! Remote-center-of-motion control of a straight laparoscopic grasper on the UR5e.
//!
//! The shaft must always pass through the trocar point c. Given a tip target p (and a roll about
//! the shaft), the shaft axis is u = (p − c)/|p − c|; the tool frame at the tip has z = u. It is
//! carried by the minimal rotation port axis → u from a reference frame fixed at the start of the
//! roll-out (the start tool frame swung onto the port axis), after rolling that reference by the
//! accumulated roll about the port axis. Carrying from a fixed reference rather than from the
//! previous cycle's frame makes the roll path-independent: frame-to-frame transport twists the
//! tool by the solid angle every closed loop of the shaft encloses, which winds wrist 3 into its
//! limit over a long roll-out (the benchmark's circling tip did exactly that). The carry is
//! singular only for a shaft opposite to the port axis, which the shaft-angle limit excludes.
//! Flange pose = tool frame · (flange → tip)⁻¹, then the closed-form IK on the branch locked for
//! the roll-out.
//!
//! Every limit is checked before anything is committed; a refused target returns its own
//! [`RcmError`] and leaves the controller exactly as it was, so the arm is never commanded.

use nalgebra::{Isometry3, Point3, Translation3, Unit, UnitQuaternion, Vector3};

use crate::kinematics::{Branch, DhParameters, IkSolution, Joints, unwrap_within_limits};

/// A straight grasper mounted on the flange. The tool frame sits at the jaw tip with z along the
/// shaft, pointing from the flange towards the tip.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GrasperTool {
    /// Flange → tool frame at the jaw tip.
    pub flange_to_tip: Isometry3<f64>,
}

impl GrasperTool {
    /// A shaft of `length_m` along the flange's z axis.
    pub fn straight(length_m: f64) -> GrasperTool {
        GrasperTool {
            flange_to_tip: Isometry3::translation(0.0, 0.0, length_m),
        }
    }

    pub fn tip_pose(&self, flange: &Isometry3<f64>) -> Isometry3<f64> {
        flange * self.flange_to_tip
    }

    pub fn flange_pose(&self, tip: &Isometry3<f64>) -> Isometry3<f64> {
        tip * self.flange_to_tip.inverse()
    }
}

/// The endoscope camera's pose in the robot base frame (from hand-eye calibration).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CameraFrame {
    pub base_from_camera: Isometry3<f64>,
}

impl CameraFrame {
    /// A camera-frame displacement (the policy's action) expressed in the base frame.
    pub fn delta_to_base(&self, delta_camera: &Vector3<f64>) -> Vector3<f64> {
        self.base_from_camera.rotation * delta_camera
    }

    pub fn point_to_camera(&self, point_base: &Point3<f64>) -> Point3<f64> {
        self.base_from_camera.inverse_transform_point(point_base)
    }
}

/// An axis-aligned box.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Aabb {
    pub min: Vector3<f64>,
    pub max: Vector3<f64>,
}

impl Aabb {
    pub fn contains(&self, point: &Point3<f64>) -> bool {
        (0..3).all(|i| point[i] >= self.min[i] && point[i] <= self.max[i])
    }
}

/// Which singularity a margin check refers to.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Singularity {
    Wrist,
    Shoulder,
    Elbow,
}

/// The limits the RCM controller enforces on every target.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RcmLimits {
    /// Insertion depth (trocar to tip) range, metres.
    pub depth_min_m: f64,
    pub depth_max_m: f64,
    /// Axis of the port, pointing into the patient (unit, base frame).
    pub port_axis: Unit<Vector3<f64>>,
    /// Largest angle between the shaft and the port axis, radians.
    pub max_shaft_angle_rad: f64,
    /// Largest tip speed, m/s.
    pub max_tip_speed_m_s: f64,
    /// Largest joint speed, rad/s (the hardware allows π; we stay well below).
    pub max_joint_speed_rad_s: f64,
    /// Largest joint change in one cycle, radians, whatever the cycle time.
    pub max_joint_step_rad: f64,
    /// Where the tip may go, in the camera frame.
    pub workspace_camera: Aabb,
    /// Smallest |sin θ5|.
    pub wrist_margin: f64,
    /// Smallest distance of the wrist centre from the shoulder singularity cylinder, metres.
    pub shoulder_margin_m: f64,
    /// Smallest 1 − |cos θ3|.
    pub elbow_margin: f64,
    /// Largest RCM error (distance of the trocar from the measured shaft line), metres.
    pub max_rcm_error_m: f64,
    /// Largest difference between measured and last commanded joint, radians: beyond it the arm
    /// is not following and streaming on would only pile up error.
    pub max_tracking_error_rad: f64,
}

impl RcmLimits {
    /// Conservative defaults around a downward port; the workspace box must come from the setup.
    pub fn new(port_axis: Unit<Vector3<f64>>, workspace_camera: Aabb) -> RcmLimits {
        RcmLimits {
            depth_min_m: 0.03,
            depth_max_m: 0.25,
            port_axis,
            max_shaft_angle_rad: 50f64.to_radians(),
            max_tip_speed_m_s: 0.05,
            max_joint_speed_rad_s: 45f64.to_radians(),
            max_joint_step_rad: MAX_JOINT_STEP_RAD,
            workspace_camera,
            wrist_margin: 0.15,
            shoulder_margin_m: 0.05,
            elbow_margin: 0.02,
            max_rcm_error_m: 0.002,
            max_tracking_error_rad: 0.05,
        }
    }
}

/// Largest joint change in one control cycle: the RCM controller never commands more, and the
/// servo program on the controller refuses (latches a stop on) any target further than this
/// from its last one, so a caller bug cannot become a sweep. One definition for both.
pub const MAX_JOINT_STEP_RAD: f64 = 0.02;

/// The longest cycle a step may span, s: a longer `dt` would loosen every speed limit (the
/// phantom's frame is 1/30 s, RTDE's 2 ms).
pub const MAX_CYCLE_S: f64 = 0.05;

/// Largest tip or RCM error of an IK solution checked by forward kinematics, m.
pub const IK_TOLERANCE_M: f64 = 1e-6;

/// Why a target was refused. Nothing was commanded.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RcmError {
    #[error("{what} is not finite")]
    NonFinite { what: &'static str },
    #[error("cycle time {dt_s} s is not positive, finite and at most {max_s} s")]
    InvalidTimeStep { dt_s: f64, max_s: f64 },
    #[error(
        "the IK solution misses the target by {error_m:.2e} m (or the trocar by that much): not commanded"
    )]
    IkMismatch { error_m: f64 },
    #[error("insertion depth {depth_m:.4} m is below the minimum {min_m:.4} m")]
    InsertionTooShallow { depth_m: f64, min_m: f64 },
    #[error("insertion depth {depth_m:.4} m exceeds the maximum {max_m:.4} m")]
    InsertionTooDeep { depth_m: f64, max_m: f64 },
    #[error("shaft angle {angle_rad:.3} rad from the port axis exceeds {max_rad:.3} rad")]
    ShaftAngle { angle_rad: f64, max_rad: f64 },
    #[error("tip target {point_camera:?} (camera frame, m) is outside the workspace")]
    OutsideWorkspace { point_camera: [f64; 3] },
    #[error("tip speed {speed_m_s:.4} m/s exceeds {max_m_s:.4} m/s")]
    TipSpeed { speed_m_s: f64, max_m_s: f64 },
    #[error("the flange pose for this target is out of the arm's reach")]
    Unreachable,
    #[error("the locked IK branch {locked:?} has no solution for this target")]
    BranchUnavailable { locked: Branch },
    #[error("joint {joint} would leave its position limits")]
    JointLimit { joint: usize },
    #[error("{kind:?} singularity margin {margin:.4} is below {min:.4}")]
    NearSingularity {
        kind: Singularity,
        margin: f64,
        min: f64,
    },
    #[error("joint {joint} speed {speed_rad_s:.3} rad/s exceeds {max_rad_s:.3} rad/s")]
    JointSpeed {
        joint: usize,
        speed_rad_s: f64,
        max_rad_s: f64,
    },
    #[error("joint {joint} step {step_rad:.4} rad exceeds {max_rad:.4} rad per cycle")]
    JointStep {
        joint: usize,
        step_rad: f64,
        max_rad: f64,
    },
    #[error("RCM error {error_m:.5} m exceeds {max_m:.5} m: the shaft is not through the trocar")]
    RcmViolation { error_m: f64, max_m: f64 },
    #[error(
        "joint {joint} is {error_rad:.4} rad from its last command (max {max_rad:.4}): the arm is not following"
    )]
    TrackingError {
        joint: usize,
        error_rad: f64,
        max_rad: f64,
    },
}

/// Fixed geometry of one set-up.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RcmSetup {
    pub arm: DhParameters,
    pub tool: GrasperTool,
    /// Trocar (fulcrum) point in the base frame.
    pub trocar_base: Point3<f64>,
    pub camera: CameraFrame,
    pub limits: RcmLimits,
}

impl RcmSetup {
    /// Distance of the trocar from the shaft line at joints `q` (the RCM error), metres:
    /// e = |(I − u uᵀ)(c − p_tip)|.
    pub fn rcm_error_m(&self, q: &Joints) -> f64 {
        let tip = self.tool.tip_pose(&self.arm.forward(q));
        let u = tip.rotation * Vector3::z();
        let offset = self.trocar_base - Point3::from(tip.translation.vector);
        (offset - u * u.dot(&offset)).norm()
    }

    /// The reference set-up of the simulated phantom: a trocar 45 cm in front of the base with
    /// the port pointing down, a 35 cm straight grasper, and the endoscope 5 cm above the port
    /// level looking down at the tip region.
    pub fn reference() -> RcmSetup {
        let camera = CameraFrame {
            base_from_camera: Isometry3::from_parts(
                Translation3::new(0.5, 0.05, 0.2),
                UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI),
            ),
        };
        RcmSetup {
            arm: crate::kinematics::UR5E,
            tool: GrasperTool::straight(0.35),
            trocar_base: Point3::new(0.45, 0.0, 0.15),
            camera,
            limits: RcmLimits::new(
                -Vector3::z_axis(),
                Aabb {
                    min: Vector3::new(-0.12, -0.12, 0.03),
                    max: Vector3::new(0.12, 0.12, 0.30),
                },
            ),
        }
    }

    /// Joints that put the tip `depth_m` through the trocar along the port axis, on a
    /// well-conditioned branch; `None` if the set-up offers none.
    pub fn joints_at_depth(&self, depth_m: f64) -> Option<Joints> {
        self.joints_on_shaft(self.limits.port_axis, depth_m)
    }

    /// Joints that put the tip `depth_m` through the trocar along `axis` (into the patient), on
    /// a well-conditioned branch (shoulder lifted, wide singularity margins).
    pub fn joints_on_shaft(&self, axis: Unit<Vector3<f64>>, depth_m: f64) -> Option<Joints> {
        let tip_position = self.trocar_base + depth_m * axis.into_inner();
        // Antiparallel vectors have no unique minimal rotation: a half turn about x then.
        let rotation =
            UnitQuaternion::rotation_between(&Vector3::z(), &axis).unwrap_or_else(|| {
                UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI)
            });
        let tip = Isometry3::from_parts(Translation3::from(tip_position.coords), rotation);
        self.arm
            .inverse(&self.tool.flange_pose(&tip), 0.0)
            .into_iter()
            .find(|s| {
                let m = self.arm.margins(&s.joints);
                s.joints[1] < 0.0 && m.wrist > 0.5 && m.elbow > 0.1 && m.shoulder_m > 0.1
            })
            .map(|s| s.joints)
    }

    /// Tip position in the base frame at joints `q`.
    pub fn tip_base(&self, q: &Joints) -> Point3<f64> {
        Point3::from(self.tool.tip_pose(&self.arm.forward(q)).translation.vector)
    }
}

/// What the controller commands for one cycle.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RcmCommand {
    pub joints: Joints,
    pub tip_base: Point3<f64>,
    pub depth_m: f64,
    pub shaft_angle_rad: f64,
}

/// The per-roll-out RCM controller: branch locked at creation, roll accumulated across cycles.
#[derive(Debug, Clone)]
pub struct RcmController {
    setup: RcmSetup,
    branch: Branch,
    /// The start tool frame swung by the minimal rotation onto the port axis.
    port_reference: UnitQuaternion<f64>,
    /// Roll about the shaft commanded since the start, radians.
    roll_rad: f64,
    /// The last commanded joints and tip: steps and speeds are limited between commands, so
    /// the arm's tracking lag never reads as a fast move.
    last_joints: Joints,
    last_tip: Point3<f64>,
}

impl RcmController {
    /// Starts from the measured joints: they must already put the shaft through the trocar, and
    /// their IK branch is locked for the roll-out.
    pub fn new(setup: RcmSetup, current: &Joints) -> Result<RcmController, RcmError> {
        if current.iter().any(|q| !q.is_finite()) {
            return Err(RcmError::NonFinite {
                what: "measured joints",
            });
        }
        let error_m = setup.rcm_error_m(current);
        if error_m > setup.limits.max_rcm_error_m {
            return Err(RcmError::RcmViolation {
                error_m,
                max_m: setup.limits.max_rcm_error_m,
            });
        }
        let tool_rotation = setup.tool.tip_pose(&setup.arm.forward(current)).rotation;
        let shaft = tool_rotation * Vector3::z();
        let onto_port = UnitQuaternion::rotation_between(&shaft, &setup.limits.port_axis).ok_or(
            RcmError::ShaftAngle {
                angle_rad: std::f64::consts::PI,
                max_rad: setup.limits.max_shaft_angle_rad,
            },
        )?;
        Ok(RcmController {
            branch: setup.arm.branch_of(current),
            port_reference: onto_port * tool_rotation,
            roll_rad: 0.0,
            last_joints: *current,
            last_tip: setup.tip_base(current),
            setup,
        })
    }

    pub fn setup(&self) -> &RcmSetup {
        &self.setup
    }

    pub fn branch(&self) -> Branch {
        self.branch
    }

    /// The last commanded joints (the measured joints at creation).
    pub fn last_joints(&self) -> &Joints {
        &self.last_joints
    }

    /// One cycle driven by a camera-frame tip delta (the policy's action) from the last
    /// commanded tip.
    pub fn step_camera_delta(
        &mut self,
        delta_camera: &Vector3<f64>,
        roll_rad: f64,
        current: &Joints,
        dt_s: f64,
    ) -> Result<RcmCommand, RcmError> {
        if delta_camera.iter().any(|v| !v.is_finite()) {
            return Err(RcmError::NonFinite { what: "tip delta" });
        }
        let target = self.last_tip + self.setup.camera.delta_to_base(delta_camera);
        self.step(&target, roll_rad, current, dt_s)
    }

    /// One cycle towards a base-frame tip target with a roll increment about the shaft;
    /// `current` are the measured joints. On error nothing changes.
    pub fn step(
        &mut self,
        target_base: &Point3<f64>,
        roll_rad: f64,
        current: &Joints,
        dt_s: f64,
    ) -> Result<RcmCommand, RcmError> {
        let (command, roll_total) = self.solve(target_base, roll_rad, current, dt_s)?;
        self.roll_rad = roll_total;
        self.last_joints = command.joints;
        self.last_tip = command.tip_base;
        Ok(command)
    }

    fn solve(
        &self,
        target: &Point3<f64>,
        roll_rad: f64,
        current: &Joints,
        dt_s: f64,
    ) -> Result<(RcmCommand, f64), RcmError> {
        let RcmSetup {
            arm,
            tool,
            trocar_base,
            camera,
            limits,
        } = &self.setup;
        if !(dt_s.is_finite() && dt_s > 0.0 && dt_s <= MAX_CYCLE_S) {
            return Err(RcmError::InvalidTimeStep {
                dt_s,
                max_s: MAX_CYCLE_S,
            });
        }
        if target.iter().any(|v| !v.is_finite()) {
            return Err(RcmError::NonFinite { what: "tip target" });
        }
        if !roll_rad.is_finite() {
            return Err(RcmError::NonFinite { what: "roll" });
        }
        if current.iter().any(|q| !q.is_finite()) {
            return Err(RcmError::NonFinite {
                what: "measured joints",
            });
        }
        // The measured shaft must pass through the trocar on every cycle, not only at start-up.
        let measured_rcm_m = self.setup.rcm_error_m(current);
        if measured_rcm_m.is_nan() || measured_rcm_m > limits.max_rcm_error_m {
            return Err(RcmError::RcmViolation {
                error_m: measured_rcm_m,
                max_m: limits.max_rcm_error_m,
            });
        }
        for (joint, (measured, commanded)) in current.iter().zip(&self.last_joints).enumerate() {
            let error_rad = (measured - commanded).abs();
            if error_rad > limits.max_tracking_error_rad {
                return Err(RcmError::TrackingError {
                    joint,
                    error_rad,
                    max_rad: limits.max_tracking_error_rad,
                });
            }
        }

        let point_camera = camera.point_to_camera(target);
        if !limits.workspace_camera.contains(&point_camera) {
            return Err(RcmError::OutsideWorkspace {
                point_camera: point_camera.coords.into(),
            });
        }
        let shaft = target - trocar_base;
        let depth_m = shaft.norm();
        if depth_m < limits.depth_min_m {
            return Err(RcmError::InsertionTooShallow {
                depth_m,
                min_m: limits.depth_min_m,
            });
        }
        if depth_m > limits.depth_max_m {
            return Err(RcmError::InsertionTooDeep {
                depth_m,
                max_m: limits.depth_max_m,
            });
        }
        let u = Unit::new_normalize(shaft);
        let shaft_angle_rad = u.dot(&limits.port_axis).clamp(-1.0, 1.0).acos();
        if shaft_angle_rad > limits.max_shaft_angle_rad {
            return Err(RcmError::ShaftAngle {
                angle_rad: shaft_angle_rad,
                max_rad: limits.max_shaft_angle_rad,
            });
        }
        let speed_m_s = (target - self.last_tip).norm() / dt_s;
        if speed_m_s > limits.max_tip_speed_m_s {
            return Err(RcmError::TipSpeed {
                speed_m_s,
                max_m_s: limits.max_tip_speed_m_s,
            });
        }

        // Roll the port reference about the port axis, then carry it onto the shaft.
        let roll_total = self.roll_rad + roll_rad;
        let carry = UnitQuaternion::rotation_between(&limits.port_axis, &u).ok_or(
            RcmError::ShaftAngle {
                angle_rad: shaft_angle_rad,
                max_rad: limits.max_shaft_angle_rad,
            },
        )?;
        let tool_rotation = carry
            * UnitQuaternion::from_axis_angle(&limits.port_axis, roll_total)
            * self.port_reference;
        let tip = Isometry3::from_parts(Translation3::from(target.coords), tool_rotation);
        let flange = tool.flange_pose(&tip);

        let solutions = arm.inverse(&flange, self.last_joints[5]);
        let joints = select_on_branch(&solutions, self.branch, &self.last_joints)?;
        // Forward kinematics of what would be commanded: the tip on the target and the shaft
        // through the trocar, or nothing is commanded.
        let ik_error_m = (self.setup.tip_base(&joints) - target)
            .norm()
            .max(self.setup.rcm_error_m(&joints));
        if ik_error_m.is_nan() || ik_error_m > IK_TOLERANCE_M {
            return Err(RcmError::IkMismatch {
                error_m: ik_error_m,
            });
        }

        let margins = arm.margins(&joints);
        for (kind, margin, min) in [
            (Singularity::Wrist, margins.wrist, limits.wrist_margin),
            (
                Singularity::Shoulder,
                margins.shoulder_m,
                limits.shoulder_margin_m,
            ),
            (Singularity::Elbow, margins.elbow, limits.elbow_margin),
        ] {
            if margin < min {
                return Err(RcmError::NearSingularity { kind, margin, min });
            }
        }
        for (joint, (next, last)) in joints.iter().zip(&self.last_joints).enumerate() {
            let step_rad = (next - last).abs();
            if step_rad > limits.max_joint_step_rad {
                return Err(RcmError::JointStep {
                    joint,
                    step_rad,
                    max_rad: limits.max_joint_step_rad,
                });
            }
            let speed_rad_s = step_rad / dt_s;
            if speed_rad_s > limits.max_joint_speed_rad_s {
                return Err(RcmError::JointSpeed {
                    joint,
                    speed_rad_s,
                    max_rad_s: limits.max_joint_speed_rad_s,
                });
            }
        }
        Ok((
            RcmCommand {
                joints,
                tip_base: *target,
                depth_m,
                shaft_angle_rad,
            },
            roll_total,
        ))
    }
}

/// The solution on `branch`, unwrapped to the representatives nearest `current`.
pub fn select_on_branch(
    solutions: &[IkSolution],
    branch: Branch,
    current: &Joints,
) -> Result<Joints, RcmError> {
    if solutions.is_empty() {
        return Err(RcmError::Unreachable);
    }
    let solution = solutions
        .iter()
        .find(|s| s.branch == branch)
        .ok_or(RcmError::BranchUnavailable { locked: branch })?;
    unwrap_within_limits(&solution.joints, current).map_err(|joint| RcmError::JointLimit { joint })
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::kinematics::tests::Rng;
    use nalgebra::Rotation3;
    use std::f64::consts::PI;

    pub(crate) fn setup() -> RcmSetup {
        RcmSetup::reference()
    }

    pub(crate) fn start_joints(setup: &RcmSetup) -> Joints {
        setup
            .joints_at_depth(0.08)
            .expect("a well-conditioned start")
    }

    fn controller() -> (RcmController, Joints) {
        let setup = setup();
        let q = start_joints(&setup);
        (RcmController::new(setup, &q).unwrap(), q)
    }

    const DT: f64 = 0.008;

    #[test]
    fn the_start_puts_the_shaft_through_the_trocar() {
        let setup = setup();
        let q = start_joints(&setup);
        assert!(setup.rcm_error_m(&q) < 1e-9);
    }

    #[test]
    fn random_trajectories_keep_the_shaft_through_the_trocar() {
        let (mut controller, mut q) = controller();
        let setup = *controller.setup();
        let mut rng = Rng::new(3);
        let mut worst_rcm = 0.0f64;
        let mut worst_tip = 0.0f64;
        let mut velocity = Vector3::zeros();
        let mut path_m = 0.0;
        for _ in 0..5_000 {
            // A smooth random walk at up to 3 cm/s, kept inside the workspace by steering back.
            let tip = setup.tip_base(&q);
            let home = setup.trocar_base + 0.09 * setup.limits.port_axis.into_inner();
            let pull = (home - tip) * 2.0;
            velocity = velocity * 0.95
                + Vector3::new(
                    rng.uniform_range(-1.0, 1.0),
                    rng.uniform_range(-1.0, 1.0),
                    rng.uniform_range(-1.0, 1.0),
                ) * 0.004
                + pull * 0.05;
            if velocity.norm() > 0.03 {
                velocity = velocity.normalize() * 0.03;
            }
            let target = tip + velocity * DT;
            let command = controller
                .step(&target, rng.uniform_range(-0.002, 0.002), &q, DT)
                .unwrap();
            path_m += (command.tip_base - tip).norm();
            q = command.joints;
            worst_rcm = worst_rcm.max(setup.rcm_error_m(&q));
            worst_tip = worst_tip.max((setup.tip_base(&q) - target).norm());
        }
        assert!(path_m > 0.3, "the tip travelled only {path_m} m");
        assert!(worst_rcm < 1e-9, "RCM error {worst_rcm} m");
        assert!(worst_tip < 1e-9, "tip error {worst_tip} m");
        assert_eq!(
            setup.arm.branch_of(&q),
            controller.branch(),
            "the branch never flips"
        );
    }

    #[test]
    fn the_roll_does_not_drift_around_closed_loops() {
        let (mut controller, start) = controller();
        let setup = *controller.setup();
        let centre = setup.tip_base(&start);
        let mut q = start;
        // 20 laps of a 1 cm circle at 2 cm/s: frame-to-frame transport would twist the tool by
        // about 0.05 rad per lap here.
        let steps_per_lap = (2.0 * PI / (2.0 * DT)).round() as usize;
        for step in 1..=20 * steps_per_lap {
            let angle = 2.0 * PI * step as f64 / steps_per_lap as f64;
            let target = centre + Vector3::new(0.01 * angle.cos() - 0.01, 0.01 * angle.sin(), 0.0);
            q = controller.step(&target, 0.0, &q, DT).unwrap().joints;
        }
        let (position, rotation) =
            crate::kinematics::pose_error(&setup.arm.forward(&q), &setup.arm.forward(&start));
        assert!(position < 1e-9, "back at the start: {position} m");
        assert!(rotation < 1e-9, "no twist after 20 laps: {rotation} rad");
        assert!((q[5] - start[5]).abs() < 1e-9, "wrist 3 did not wind up");
    }

    #[test]
    fn roll_turns_the_tool_about_the_shaft() {
        let (mut controller, q) = controller();
        let setup = *controller.setup();
        let tip = setup.tip_base(&q);
        let command = controller.step(&tip, 0.005, &q, DT).unwrap();
        let before = setup.tool.tip_pose(&setup.arm.forward(&q));
        let after = setup.tool.tip_pose(&setup.arm.forward(&command.joints));
        let turn = before.rotation.inverse() * after.rotation;
        assert!((turn.angle() - 0.005).abs() < 1e-9);
        let axis = turn.axis().unwrap().into_inner();
        assert!(
            (axis - Vector3::z()).norm() < 1e-6,
            "about the shaft: {axis}"
        );
        assert!(setup.rcm_error_m(&command.joints) < 1e-9);
    }

    #[test]
    fn camera_deltas_move_the_tip_in_the_camera_frame() {
        let (mut controller, q) = controller();
        let setup = *controller.setup();
        let before = setup.camera.point_to_camera(&setup.tip_base(&q));
        let delta = Vector3::new(0.0002, -0.0001, 0.0001);
        let command = controller.step_camera_delta(&delta, 0.0, &q, DT).unwrap();
        let after = setup
            .camera
            .point_to_camera(&setup.tip_base(&command.joints));
        assert!(((after - before) - delta).norm() < 1e-12);
    }

    /// Asserts that `target` is refused with `expected` and that the controller is unchanged.
    fn assert_refused(
        controller: &mut RcmController,
        q: &Joints,
        target: Point3<f64>,
        dt: f64,
        expected: impl Fn(&RcmError) -> bool,
    ) {
        let before = controller.clone();
        let error = controller.step(&target, 0.1, q, dt).unwrap_err();
        assert!(expected(&error), "unexpected error: {error}");
        assert_eq!(
            controller.roll_rad, before.roll_rad,
            "state changed on refusal"
        );
        assert_eq!(controller.port_reference, before.port_reference);
        assert_eq!(controller.last_joints, before.last_joints);
        assert_eq!(controller.last_tip, before.last_tip);
    }

    /// A refusal leaves the controller usable: a small valid move still works.
    fn assert_still_moves(controller: &RcmController, q: &Joints) {
        let mut controller = controller.clone();
        let tip = controller.setup().tip_base(q);
        controller
            .step(&(tip + Vector3::new(0.0001, 0.0, 0.0)), 0.0, q, DT)
            .unwrap();
    }

    #[test]
    fn a_long_cycle_and_a_measured_shaft_off_the_trocar_are_refused() {
        let (mut c, q) = controller();
        let tip = c.setup().tip_base(&q) + Vector3::new(0.0001, 0.0, 0.0);
        // A 0.2 s cycle would allow 5x the speed per step.
        assert_refused(
            &mut c,
            &q,
            tip,
            0.2,
            |e| matches!(e, RcmError::InvalidTimeStep { max_s, .. } if *max_s == MAX_CYCLE_S),
        );
        assert_still_moves(&c, &q);
        // The port slipped: the same joints now miss the trocar by 3 mm.
        let mut setup = *c.setup();
        setup.trocar_base.x += 0.003;
        let mut slipped = RcmController { setup, ..c.clone() };
        assert_refused(&mut slipped, &q, tip, DT, |e| {
            matches!(e, RcmError::RcmViolation { .. })
        });
    }

    #[test]
    fn an_ik_solution_that_misses_the_target_is_refused_not_commanded() {
        // An arm that is not quite the UR geometry the closed-form IK assumes (0.5 mm offset at
        // the wrist): every solution misses, and forward kinematics of the commanded joints
        // catches it before anything is commanded.
        let (c, q) = controller();
        let tip = c.setup().tip_base(&q) + Vector3::new(0.0001, 0.0, 0.0);
        let mut setup = *c.setup();
        setup.arm.a[3] = 0.0005;
        assert!(setup.rcm_error_m(&q) < setup.limits.max_rcm_error_m);
        let mut skewed = RcmController { setup, ..c.clone() };
        assert_refused(
            &mut skewed,
            &q,
            tip,
            DT,
            |e| matches!(e, RcmError::IkMismatch { error_m } if *error_m > IK_TOLERANCE_M),
        );
    }

    #[test]
    fn every_limit_refuses_with_its_typed_error() {
        let (mut c, q) = controller();
        let setup = *c.setup();
        let tip = setup.tip_base(&q);
        let trocar = setup.trocar_base;
        let down = setup.limits.port_axis.into_inner();

        assert_refused(&mut c, &q, Point3::new(f64::NAN, 0.0, 0.0), DT, |e| {
            matches!(e, RcmError::NonFinite { what: "tip target" })
        });
        assert_refused(&mut c, &q, tip, 0.0, |e| {
            matches!(e, RcmError::InvalidTimeStep { .. })
        });
        assert_refused(&mut c, &q, tip, f64::NAN, |e| {
            matches!(e, RcmError::InvalidTimeStep { .. })
        });
        assert_refused(&mut c, &q, tip + Vector3::new(0.5, 0.0, 0.0), DT, |e| {
            matches!(e, RcmError::OutsideWorkspace { .. })
        });
        assert_still_moves(&c, &q);

        // From here on the speed limits are out of the way so that each geometric limit fires.
        let mut loose = setup;
        loose.limits.max_tip_speed_m_s = 1e6;
        loose.limits.max_joint_speed_rad_s = 1e6;
        loose.limits.max_joint_step_rad = 1e6;
        loose.limits.workspace_camera = Aabb {
            min: Vector3::repeat(-10.0),
            max: Vector3::repeat(10.0),
        };
        let mut c = RcmController::new(loose, &q).unwrap();
        assert_refused(&mut c, &q, trocar + 0.01 * down, DT, |e| {
            matches!(e, RcmError::InsertionTooShallow { .. })
        });
        assert_refused(&mut c, &q, trocar + 0.3 * down, DT, |e| {
            matches!(e, RcmError::InsertionTooDeep { .. })
        });
        let sideways = Rotation3::from_axis_angle(&Vector3::y_axis(), 70f64.to_radians()) * down;
        assert_refused(&mut c, &q, trocar + 0.08 * sideways, DT, |e| {
            matches!(e, RcmError::ShaftAngle { .. })
        });
        assert_still_moves(&c, &q);
        let mut singular = loose;
        singular.limits.shoulder_margin_m = 5.0;
        let mut c = RcmController::new(singular, &q).unwrap();
        assert_refused(&mut c, &q, tip + Vector3::new(0.0001, 0.0, 0.0), DT, |e| {
            matches!(
                e,
                RcmError::NearSingularity {
                    kind: Singularity::Shoulder,
                    ..
                }
            )
        });
        // A set-up whose trocar is not on the measured shaft is refused before any motion.
        let mut moved = loose;
        moved.trocar_base = Point3::new(0.6, 0.0, 0.15);
        assert!(matches!(
            RcmController::new(moved, &q),
            Err(RcmError::RcmViolation { .. })
        ));

        // Speeds, with the default limits.
        let (mut c, q) = controller();
        assert_refused(&mut c, &q, tip + Vector3::new(0.01, 0.0, 0.0), DT, |e| {
            matches!(e, RcmError::TipSpeed { .. })
        });
        let mut fast_tip = setup;
        fast_tip.limits.max_tip_speed_m_s = 10.0;
        let mut c = RcmController::new(fast_tip, &q).unwrap();
        assert_refused(&mut c, &q, tip + Vector3::new(0.01, 0.0, 0.0), DT, |e| {
            matches!(e, RcmError::JointStep { .. })
        });
        let mut big_steps = fast_tip;
        big_steps.limits.max_joint_step_rad = 1.0;
        let mut c = RcmController::new(big_steps, &q).unwrap();
        assert_refused(&mut c, &q, tip + Vector3::new(0.01, 0.0, 0.0), DT, |e| {
            matches!(e, RcmError::JointSpeed { .. })
        });
        assert_still_moves(&c, &q);
    }

    #[test]
    fn an_arm_that_does_not_follow_is_refused() {
        let (mut c, q) = controller();
        let tip = c.setup().tip_base(&q);
        let mut stuck = q;
        stuck[1] += 0.06;
        assert_refused(&mut c, &stuck, tip, DT, |e| {
            matches!(e, RcmError::TrackingError { joint: 1, .. })
        });
        assert_still_moves(&c, &q);
    }

    #[test]
    fn a_start_off_the_trocar_or_with_nan_joints_is_refused() {
        let setup = setup();
        let mut q = start_joints(&setup);
        q[0] += 0.02; // swings the shaft about 1 cm off the trocar
        assert!(matches!(
            RcmController::new(setup, &q),
            Err(RcmError::RcmViolation { .. })
        ));
        q[0] = f64::NAN;
        assert!(matches!(
            RcmController::new(setup, &q),
            Err(RcmError::NonFinite { .. })
        ));
    }

    #[test]
    fn the_rcm_monitor_measures_the_shaft_offset() {
        let mut shifted = setup();
        let q = start_joints(&shifted);
        // Move the trocar 3 mm sideways (perpendicular to the vertical shaft).
        shifted.trocar_base += Vector3::new(0.003, 0.0, 0.0);
        assert!((shifted.rcm_error_m(&q) - 0.003).abs() < 1e-9);
        // Moving it along the shaft changes nothing.
        let mut along = setup();
        along.trocar_base += Vector3::new(0.0, 0.0, 0.01);
        assert!(along.rcm_error_m(&q) < 1e-9);
    }

    #[test]
    fn branch_selection_refuses_missing_branches_and_joint_limits() {
        let setup = setup();
        let q = start_joints(&setup);
        let solutions = setup.arm.inverse(&setup.arm.forward(&q), q[5]);
        let branch = setup.arm.branch_of(&q);
        assert_eq!(
            select_on_branch(&[], branch, &q),
            Err(RcmError::Unreachable)
        );
        let others: Vec<_> = solutions
            .iter()
            .copied()
            .filter(|s| s.branch != branch)
            .collect();
        assert_eq!(
            select_on_branch(&others, branch, &q),
            Err(RcmError::BranchUnavailable { locked: branch })
        );
        // Measured wrist 1 just below +2π: the solution's nearest representative is beyond it.
        let mut wound = q;
        wound[3] = 2.0 * PI - 1e-3;
        let mut beyond = wound;
        beyond[3] = 0.5; // ≡ 2π + 0.5 near the measured angle
        let fake = IkSolution {
            joints: beyond,
            branch,
        };
        assert_eq!(
            select_on_branch(&[fake], branch, &wound),
            Err(RcmError::JointLimit { joint: 3 })
        );
    }
}
