//! The arm driver interface and the in-process simulated UR5e.
//!
//! Every driver refuses, with a typed error and without moving, a target that is not finite or
//! outside the joint limits, and any motion while the arm is in a protective or emergency stop;
//! after such a stop the arm only moves again after an explicit reset.

use nalgebra::Isometry3;
use surgmoe_shared::message::RobotMode;

use crate::kinematics::{DhParameters, Joints, MAX_JOINT_SPEED_RAD_S, joint_limit};
use crate::registers::SafetyMode;

/// What a driver reports each cycle.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ArmState {
    /// Driver time, seconds since the driver started.
    pub time_s: f64,
    pub joints: Joints,
    pub joint_speeds: Joints,
    /// Base → flange from the measured joints.
    pub flange_base: Isometry3<f64>,
    pub gripper_closed: bool,
    pub mode: RobotMode,
}

/// A stop the arm's program or driver latched. Motion stays refused until the driver's user
/// acknowledges it, even after the cause is gone.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum ArmFault {
    #[error("the controller's safety system is in {mode:?}")]
    Safety { mode: SafetyMode },
    #[error("the servo program stopped the arm: the heartbeat stalled")]
    WatchdogStop,
    #[error(
        "the servo program refused a target (joint {joint}): not finite, outside the limits or too far from the last one"
    )]
    RejectedTarget { joint: i32 },
    #[error("the servo program stopped the arm: no new target while servoing")]
    StaleCommand,
    #[error("no package from the controller for {waited_ms} ms: the link is dead")]
    LinkLost { waited_ms: u64 },
    #[error("the servo program stopped echoing the heartbeat")]
    ProgramUnresponsive,
    #[error("the servo program stopped running")]
    ProgramStopped,
    #[error("the driver reconnected to the controller")]
    Reconnected,
}

impl ArmFault {
    /// The robot mode this fault reports as.
    pub fn robot_mode(self) -> RobotMode {
        match self {
            ArmFault::Safety { mode } if mode.is_emergency_stop() => RobotMode::EmergencyStop,
            ArmFault::Safety { .. } => RobotMode::ProtectiveStop,
            _ => RobotMode::Fault,
        }
    }
}

/// Why a driver refused a command. Nothing moved.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DriverError {
    #[error("joint target {joints:?} is not finite")]
    NonFiniteTarget { joints: Joints },
    #[error("joint {joint} target {angle_rad:.4} rad is outside its limit ±{limit_rad:.4} rad")]
    OutsideJointLimits {
        joint: usize,
        angle_rad: f64,
        limit_rad: f64,
    },
    #[error("the arm is in {mode:?}; reset it before commanding motion")]
    Stopped { mode: RobotMode },
    #[error("the arm is not connected")]
    Disconnected,
    #[error("the servo program is not running on the controller")]
    ProgramNotRunning,
    #[error("{fault}; acknowledge it before commanding motion")]
    Faulted { fault: ArmFault },
}

/// One interface for the simulated arm and the real UR5e.
pub trait ArmDriver {
    /// The latest measured state.
    fn state(&self) -> ArmState;
    /// Streams a joint target for the next servo cycle.
    fn servo(&mut self, target: &Joints) -> Result<(), DriverError>;
    /// Opens or closes the grasper.
    fn set_gripper(&mut self, closed: bool) -> Result<(), DriverError>;
    /// Stops and holds the current position. Never fails: a stop must always be possible.
    fn stop(&mut self);
}

/// Checks a joint target against finiteness and the UR5e's position limits.
pub fn check_joint_target(target: &Joints) -> Result<(), DriverError> {
    if target.iter().any(|q| !q.is_finite()) {
        return Err(DriverError::NonFiniteTarget { joints: *target });
    }
    for (joint, angle_rad) in target.iter().enumerate() {
        let limit_rad = joint_limit(joint);
        if angle_rad.abs() > limit_rad {
            return Err(DriverError::OutsideJointLimits {
                joint,
                angle_rad: *angle_rad,
                limit_rad,
            });
        }
    }
    Ok(())
}

/// The in-process UR5e of the phantom and the demo: first-order tracking of the last servo
/// target with a per-joint speed limit, advanced by the caller's clock (125 Hz by default).
#[derive(Debug, Clone)]
pub struct SimArm {
    arm: DhParameters,
    /// Servo period, seconds.
    pub period_s: f64,
    /// Time constant of the first-order joint tracking, seconds.
    pub tracking_time_constant_s: f64,
    /// Hardware joint speed limit, rad/s.
    pub max_joint_speed_rad_s: f64,
    time_s: f64,
    joints: Joints,
    joint_speeds: Joints,
    target: Joints,
    gripper_closed: bool,
    mode: RobotMode,
}

impl SimArm {
    /// A powered arm at rest at `joints`.
    pub fn new(arm: DhParameters, joints: Joints) -> Result<SimArm, DriverError> {
        check_joint_target(&joints)?;
        Ok(SimArm {
            arm,
            period_s: 1.0 / 125.0,
            tracking_time_constant_s: 0.02,
            max_joint_speed_rad_s: MAX_JOINT_SPEED_RAD_S,
            time_s: 0.0,
            joints,
            joint_speeds: [0.0; 6],
            target: joints,
            gripper_closed: false,
            mode: RobotMode::Idle,
        })
    }

    /// Advances the simulation by one servo period.
    pub fn tick(&mut self) {
        let dt = self.period_s;
        let gain = 1.0 - (-dt / self.tracking_time_constant_s).exp();
        let max_step = self.max_joint_speed_rad_s * dt;
        for joint in 0..6 {
            let step =
                ((self.target[joint] - self.joints[joint]) * gain).clamp(-max_step, max_step);
            self.joints[joint] += step;
            self.joint_speeds[joint] = step / dt;
        }
        if self.mode == RobotMode::Moving && self.joint_speeds.iter().all(|v| v.abs() < 1e-9) {
            self.mode = RobotMode::Holding;
        }
        self.time_s += dt;
    }

    /// Puts the arm where another controller measured it (the UR5e path's emulator), at rest
    /// there: the phantom's world then follows that arm instead of this one's own servo.
    /// Refuses joints that are not finite or outside the limits, and leaves the arm as it was.
    pub fn follow(&mut self, joints: &Joints) -> Result<(), DriverError> {
        check_joint_target(joints)?;
        self.joints = *joints;
        self.halt();
        Ok(())
    }

    /// Trips a protective stop, as the controller's safety system would: the arm halts where it
    /// is and refuses motion until [`SimArm::reset_protective_stop`].
    pub fn inject_protective_stop(&mut self) {
        self.halt();
        self.mode = RobotMode::ProtectiveStop;
    }

    /// Clears a protective stop; the arm stays where it is.
    pub fn reset_protective_stop(&mut self) {
        if self.mode == RobotMode::ProtectiveStop {
            self.mode = RobotMode::Idle;
        }
    }

    fn halt(&mut self) {
        self.target = self.joints;
        self.joint_speeds = [0.0; 6];
    }

    fn check_can_move(&self) -> Result<(), DriverError> {
        match self.mode {
            RobotMode::ProtectiveStop | RobotMode::EmergencyStop | RobotMode::Fault => {
                Err(DriverError::Stopped { mode: self.mode })
            }
            RobotMode::Disconnected => Err(DriverError::Disconnected),
            RobotMode::Idle | RobotMode::Moving | RobotMode::Holding => Ok(()),
        }
    }
}

impl ArmDriver for SimArm {
    fn state(&self) -> ArmState {
        ArmState {
            time_s: self.time_s,
            joints: self.joints,
            joint_speeds: self.joint_speeds,
            flange_base: self.arm.forward(&self.joints),
            gripper_closed: self.gripper_closed,
            mode: self.mode,
        }
    }

    fn servo(&mut self, target: &Joints) -> Result<(), DriverError> {
        self.check_can_move()?;
        check_joint_target(target)?;
        self.target = *target;
        self.mode = RobotMode::Moving;
        Ok(())
    }

    fn set_gripper(&mut self, closed: bool) -> Result<(), DriverError> {
        self.check_can_move()?;
        self.gripper_closed = closed;
        Ok(())
    }

    fn stop(&mut self) {
        self.halt();
        if matches!(self.mode, RobotMode::Moving | RobotMode::Idle) {
            self.mode = RobotMode::Holding;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kinematics::tests::Rng;
    use crate::rcm::{RcmController, RcmError, RcmSetup};
    use nalgebra::Vector3;

    fn arm_at_start() -> (SimArm, RcmSetup) {
        let setup = RcmSetup::reference();
        let start = setup.joints_at_depth(0.08).unwrap();
        (SimArm::new(setup.arm, start).unwrap(), setup)
    }

    #[test]
    fn tracks_a_target_with_first_order_lag_and_speed_limit() {
        let (mut arm, _) = arm_at_start();
        let start = arm.state().joints;
        let mut target = start;
        target[0] += 1.0;
        arm.servo(&target).unwrap();
        arm.tick();
        let moved = arm.state().joints[0] - start[0];
        assert!(
            (moved - std::f64::consts::PI / 125.0).abs() < 1e-12,
            "speed-limited: {moved}"
        );
        for _ in 0..500 {
            arm.tick();
        }
        assert!((arm.state().joints[0] - target[0]).abs() < 1e-6);
        assert_eq!(
            arm.state().mode,
            RobotMode::Holding,
            "settled on the target"
        );
    }

    #[test]
    fn rcm_error_stays_below_a_tenth_of_a_millimetre_while_tracking() {
        let (mut arm, setup) = arm_at_start();
        let mut controller = RcmController::new(setup, &arm.state().joints).unwrap();
        let mut rng = Rng::new(11);
        let mut worst_rcm = 0.0f64;
        let mut velocity = Vector3::zeros();
        let home = setup.trocar_base + 0.09 * setup.limits.port_axis.into_inner();
        for _ in 0..20 * 125 {
            // A smooth random tip walk at up to 3 cm/s in the camera frame, pulled towards home.
            let state = arm.state();
            let tip = setup.tip_base(&state.joints);
            velocity = velocity * 0.9
                + Vector3::new(
                    rng.uniform_range(-1.0, 1.0),
                    rng.uniform_range(-1.0, 1.0),
                    rng.uniform_range(-1.0, 1.0),
                ) * 0.006
                + (home - tip) * 0.1;
            if velocity.norm() > 0.03 {
                velocity = velocity.normalize() * 0.03;
            }
            let delta_camera =
                setup.camera.base_from_camera.inverse().rotation * (velocity * arm.period_s);
            let command = controller
                .step_camera_delta(&delta_camera, 0.0, &state.joints, arm.period_s)
                .unwrap();
            arm.servo(&command.joints).unwrap();
            arm.tick();
            worst_rcm = worst_rcm.max(setup.rcm_error_m(&arm.state().joints));
        }
        eprintln!(
            "worst RCM error while SimArm tracks: {:.5} mm",
            worst_rcm * 1e3
        );
        assert!(
            worst_rcm < 1e-4,
            "RCM error while tracking: {} mm",
            worst_rcm * 1e3
        );
    }

    #[test]
    fn refused_targets_move_nothing() {
        let (mut arm, setup) = arm_at_start();
        let before = arm.state();
        let mut nan = before.joints;
        nan[2] = f64::NAN;
        assert!(matches!(
            arm.servo(&nan),
            Err(DriverError::NonFiniteTarget { .. })
        ));
        let mut far = before.joints;
        far[2] = 3.5;
        assert!(matches!(
            arm.servo(&far),
            Err(DriverError::OutsideJointLimits { joint: 2, .. })
        ));
        // A target the RCM controller refuses is never sent: the arm stays put.
        let mut controller = RcmController::new(setup, &before.joints).unwrap();
        let jump = setup.tip_base(&before.joints) + Vector3::new(0.02, 0.0, 0.0);
        let refused = controller.step(&jump, 0.0, &before.joints, arm.period_s);
        assert!(matches!(refused, Err(RcmError::TipSpeed { .. })));
        for _ in 0..50 {
            arm.tick();
        }
        assert_eq!(arm.state().joints, before.joints);
    }

    #[test]
    fn a_protective_stop_halts_and_refuses_motion_until_reset() {
        let (mut arm, _) = arm_at_start();
        let start = arm.state().joints;
        let mut target = start;
        target[1] += 0.5;
        arm.servo(&target).unwrap();
        for _ in 0..5 {
            arm.tick();
        }
        arm.inject_protective_stop();
        let stopped_at = arm.state().joints;
        assert_eq!(arm.state().mode, RobotMode::ProtectiveStop);
        assert_eq!(
            arm.servo(&target),
            Err(DriverError::Stopped {
                mode: RobotMode::ProtectiveStop
            })
        );
        assert!(arm.set_gripper(true).is_err());
        for _ in 0..50 {
            arm.tick();
        }
        assert_eq!(arm.state().joints, stopped_at, "it never resumes by itself");
        arm.reset_protective_stop();
        assert_eq!(arm.state().mode, RobotMode::Idle);
        arm.servo(&target).unwrap();
        arm.tick();
        assert_ne!(arm.state().joints, stopped_at);
    }

    #[test]
    fn stop_holds_the_current_position() {
        let (mut arm, _) = arm_at_start();
        let mut target = arm.state().joints;
        target[0] += 0.3;
        arm.servo(&target).unwrap();
        for _ in 0..3 {
            arm.tick();
        }
        arm.stop();
        let held = arm.state().joints;
        for _ in 0..50 {
            arm.tick();
        }
        assert_eq!(arm.state().joints, held);
        assert_eq!(arm.state().mode, RobotMode::Holding);
    }
}
