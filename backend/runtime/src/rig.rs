//! What the loop observes and commands: a rig (DESIGN.md §7).
//!
//! A rig takes one order per servo cycle: move the instrument tip by a camera-frame delta (through
//! the RCM controller and every limit) with a gripper command, or hold still. It reports the
//! measured state and gives stereo frames. Two rigs implement it: the phantom
//! ([`crate::phantom::PhantomRig`]) and the UR5e ([`crate::ur5e::Ur5eRig`]).

use std::time::Duration;

use surgmoe_robot::kinematics::Joints;
use surgmoe_shared::message::RobotMode;
use surgmoe_sim::world::World;

use crate::clock::Stamp;
use crate::frame::Frame;

/// One servo cycle's order.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ServoOrder {
    /// Move the tip by this camera-frame delta this cycle (m) and set the gripper.
    Move {
        delta_camera_m: [f64; 3],
        close: bool,
    },
    /// Controlled stop: stay where the arm is, and keep the gripper as it is (opening the jaws
    /// would drop the tissue).
    Hold,
}

/// Why a rig refused a move (the arm did not move). Typed, not text: the servo cycle allocates
/// nothing, refusals included.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RigRefusal {
    #[error("the RCM controller refused the target: {0}")]
    Controller(surgmoe_robot::rcm::RcmError),
    #[error("the arm refused the command: {0}")]
    Arm(surgmoe_robot::driver::DriverError),
}

/// What the rig did with the order.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct ServoReport {
    /// The RCM controller or the arm refused the move (the arm did not move): why.
    pub refused: Option<RigRefusal>,
}

/// Measured state of the rig.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RigStatus {
    pub mode: RobotMode,
    pub joints: Joints,
    /// Instrument tip in the camera frame, m.
    pub tip_camera_m: [f64; 3],
    /// Tool orientation in the camera frame, unit quaternion [x, y, z, w].
    pub tip_orientation_xyzw: [f64; 4],
    pub gripper_closed: bool,
    /// The jaws hold tissue, as the rig can tell: the phantom's grasp itself (its jaws closed on
    /// the bowel, until they open past the release point); the UR5e's gripper closed (it has no
    /// tissue sensor). The measured Retract gate follows it.
    pub holding: bool,
    /// Distance of the shaft from the trocar, m.
    pub rcm_error_m: f64,
    /// Tool (tissue) force, N, where the rig measures it.
    pub tool_force_n: Option<f64>,
    /// The cell's three-position enabling device is in its enabling position, where the rig has
    /// one (the UR5e's safety inputs): then it, not the console, is the deadman.
    pub enabling_device: Option<bool>,
}

/// The left eye of a parallel stereo pinhole pair, enough to draw camera-frame points over the
/// left image (the console's predicted trajectory).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct LeftEye {
    pub hfov_rad: f64,
    /// The camera frame sits midway between the eyes; the left eye is half this to its −x.
    pub baseline_m: f64,
    /// Image width over height.
    pub aspect: f64,
}

impl LeftEye {
    /// `point_camera_m` (OpenCV camera frame: x right, y down, z forward) in normalised left-image
    /// coordinates `[u, v]` (0..1 from the top-left corner); `None` behind or at the eye.
    pub fn project(&self, point_camera_m: [f64; 3]) -> Option<[f32; 2]> {
        let [x, y, z] = point_camera_m;
        // Written so that NaN is refused too.
        if z.partial_cmp(&1e-6) != Some(std::cmp::Ordering::Greater) {
            return None;
        }
        let x_eye = x + 0.5 * self.baseline_m;
        let tan = (0.5 * self.hfov_rad).tan();
        let u = 0.5 + 0.5 * x_eye / (z * tan);
        let v = 0.5 + 0.5 * self.aspect * y / (z * tan);
        (u.is_finite() && v.is_finite()).then_some([u as f32, v as f32])
    }
}

/// Why a rig could not give a frame or be set up.
#[derive(Debug, thiserror::Error)]
pub enum RigError {
    #[error("rendering failed: {0}")]
    Render(#[from] surgmoe_sim::render::RenderError),
    #[error("the phantom cannot start this episode: {0}")]
    World(#[from] surgmoe_sim::world::WorldError),
    #[error("camera: {0}")]
    Camera(String),
    #[error("arm: {0}")]
    Arm(String),
    #[error("calibration: {0}")]
    Calibration(String),
    #[error("cannot start a thread: {0}")]
    Thread(String),
}

/// A source of stereo frames that runs on its own thread in live mode (the UR5e's capture or a
/// replayed episode).
pub trait Camera: Send + std::fmt::Debug {
    /// Blocks until the next frame (or `timeout`); `Ok(None)` on timeout, an error when the
    /// source has failed for good. `at` is the capture time on the loop's clock.
    fn next_frame(
        &mut self,
        timeout: Duration,
        now: &dyn Fn() -> Stamp,
    ) -> Result<Option<Frame>, RigError>;
}

/// A rig: one arm, one stereo view.
pub trait Rig: Send {
    /// The servo period: the phantom's frame period, 2 ms on an e-Series over RTDE.
    fn servo_period(&self) -> Duration;
    fn status(&self) -> RigStatus;
    /// One servo cycle.
    fn servo(&mut self, order: ServoOrder) -> ServoReport;
    /// Stops the arm at once, between cycles, without advancing anything (a release or an
    /// abort arriving mid-period). Never fails: a stop must always be possible.
    fn hold_now(&mut self);
    /// The frame of this cycle when the camera is part of the loop (the phantom renders the
    /// world it just stepped); `None` when frames come from a [`Camera`] thread.
    fn capture(&mut self, index: u64, at: Stamp) -> Result<Option<Frame>, RigError>;
    /// Whether people want the display view (a stream viewer): a rig that makes one (the
    /// phantom's display renderer) renders it into its frames only while they do.
    fn want_display(&mut self, wanted: bool) {
        let _ = wanted;
    }
    /// The rig's own camera, taken out to run on its own thread (live mode).
    fn take_camera(&mut self) -> Option<Box<dyn Camera>> {
        None
    }
    /// The simulated state, for the scripted expert and the success metrics; `None` on hardware.
    fn world(&self) -> Option<&World> {
        None
    }
    /// The rig reads a hardware three-position enabling device every cycle
    /// ([`RigStatus::enabling_device`]): it is the deadman, and the console's is not.
    fn has_enabling_device(&self) -> bool {
        false
    }
    /// The left eye's pinhole, when the rig knows its camera's intrinsics.
    fn left_eye(&self) -> Option<LeftEye> {
        None
    }
    /// Prepares episode `number` of a live session (a new roll-out): the phantom starts a fresh
    /// world; hardware stays where it is.
    fn new_episode(&mut self, number: u64) -> Result<(), RigError> {
        let _ = number;
        Ok(())
    }
    /// The roll-out is about to start (before its approval is asked): the UR5e tares its force
    /// sensor. An error refuses the start.
    fn start_rollout(&mut self) -> Result<(), RigError> {
        Ok(())
    }
    /// Clears a stop the arm latched (a protective stop, the driver's faults), once its cause is
    /// gone: the explicit acknowledge that is the only way out of a latched stop. Called only
    /// between roll-outs; the arm holds afterwards.
    fn acknowledge_fault(&mut self) -> Result<(), RigError> {
        Ok(())
    }
    /// Releases the arm for good at the end of a run (stops servoing).
    fn shutdown(&mut self) {}
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_left_eye_sees_the_optical_axis_right_of_its_centre_and_nothing_behind_it() {
        let eye = LeftEye {
            hfov_rad: 90f64.to_radians(),
            baseline_m: 0.004,
            aspect: 4.0 / 3.0,
        };
        // On the left eye's own axis: the image centre.
        let [u, v] = eye.project([-0.002, 0.0, 0.1]).unwrap();
        assert!((u - 0.5).abs() < 1e-6 && (v - 0.5).abs() < 1e-6, "{u} {v}");
        // At 45° right (tan = 1): the right edge; 45°·(3/4) down: the bottom edge.
        let [u, v] = eye.project([0.1 - 0.002, 0.075, 0.1]).unwrap();
        assert!((u - 1.0).abs() < 1e-5 && (v - 1.0).abs() < 1e-5, "{u} {v}");
        assert_eq!(eye.project([0.0, 0.0, -0.1]), None);
        assert_eq!(eye.project([0.0, 0.0, f64::NAN]), None);
    }
}
