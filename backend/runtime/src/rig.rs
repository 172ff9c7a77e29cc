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
    /// Distance of the shaft from the trocar, m.
    pub rcm_error_m: f64,
    /// Tool (tissue) force, N, where the rig measures it.
    pub tool_force_n: Option<f64>,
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
    /// The rig's own camera, taken out to run on its own thread (live mode).
    fn take_camera(&mut self) -> Option<Box<dyn Camera>> {
        None
    }
    /// The simulated state, for the scripted expert and the success metrics; `None` on hardware.
    fn world(&self) -> Option<&World> {
        None
    }
    /// Releases the arm for good at the end of a run (stops servoing).
    fn shutdown(&mut self) {}
}
