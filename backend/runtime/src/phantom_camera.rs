//! The phantom as the camera of a real arm's rig: the UR5e path (`Ur5eRig` over RTDE, our
//! servo program in the controller, the calibration) closed through the phantom instead of a
//! patient. On the camera's own thread, as a capture would be, every frame it reads the joints
//! and the gripper the controller reports ([`ArmReadout`]), steps the phantom's world with its
//! arm there (`World::step_following`: the tissue, the grasp and the surgeon respond as to the
//! phantom's own arm), hands the controller the pull at the jaws to report as its TCP force, and
//! renders the stereo pair.
//!
//! The rig's calibration must be the phantom's set-up ([`phantom_calibration`]) and the
//! controller must start at the world's start joints: then the policy's camera-frame deltas mean
//! the same to the UR5e path's RCM controller as to the phantom's own.

use std::fmt::Debug;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use surgmoe_robot::kinematics::Joints;
use surgmoe_robot::rcm::RcmSetup;
use surgmoe_robot::ursim::UrSim;
use surgmoe_sim::render::Renderer;
use surgmoe_sim::world::World;

use crate::clock::Stamp;
use crate::frame::{Eyes, Frame};
use crate::rig::{Camera, RigError};
use crate::ur5e::Calibration;

/// What the phantom camera reads of the arm it films, and tells it back.
pub trait ArmReadout: Send + Debug {
    /// The joints the controller measures now, and whether its gripper output is closed.
    fn read(&mut self) -> Result<(Joints, bool), RigError>;
    /// The pull at the jaws the phantom computed, N, for the controller to report as its TCP
    /// force (a real arm's force sensor would measure it).
    fn report_force(&mut self, force_n: f64);
}

/// The in-process controller emulator (`surgmoe ursim`'s), read directly: the same state its
/// RTDE outputs carry.
#[derive(Debug, Clone)]
pub struct EmulatorReadout(pub Arc<UrSim>);

impl ArmReadout for EmulatorReadout {
    fn read(&mut self) -> Result<(Joints, bool), RigError> {
        let controller = self.0.snapshot();
        Ok((controller.joints, controller.gripper_closed))
    }

    fn report_force(&mut self, force_n: f64) {
        // Along the base's x axis: the rig reads the force's magnitude.
        let force = if force_n.is_finite() { force_n } else { 0.0 };
        self.0.set_tcp_force([force, 0.0, 0.0, 0.0, 0.0, 0.0]);
    }
}

/// The calibration of the phantom's set-up (its trocar, its endoscope, its tool and limits),
/// for the rig whose camera the phantom is.
pub fn phantom_calibration(setup: &RcmSetup) -> Calibration {
    Calibration {
        trocar_base: setup.trocar_base,
        base_from_camera: setup.camera.base_from_camera,
        // The phantom's grasper is straight: its length is the flange-to-tip distance.
        tool_length_m: setup.tool.flange_to_tip.translation.vector.norm(),
        port_axis: Some(setup.limits.port_axis),
        workspace_camera: setup.limits.workspace_camera,
    }
}

/// When the frame after one begun at `started` is due: a period after this one was due (the
/// camera keeps its rate), or, after a stall of more than a period, a period from now (no burst
/// of frames to catch up).
fn next_due(due: Option<Instant>, started: Instant, period: Duration) -> Instant {
    match due {
        Some(due) if due + period >= started => due + period,
        _ => started + period,
    }
}

/// The phantom's stereo renderer as a camera, its world following a measured arm.
#[derive(Debug)]
pub struct PhantomCamera {
    world: World,
    renderer: Renderer,
    readout: Box<dyn ArmReadout>,
    period: Duration,
    next_due: Option<Instant>,
    next: u64,
    /// Frames carry the world's state (for the scripted expert and the tests).
    share_world: bool,
    /// The display view for people: its renderer and every how many frames it is rendered,
    /// while the rig says someone wants it; the newest one rendered.
    display: Option<(Renderer, u64)>,
    display_wanted: Arc<AtomicBool>,
    last_display: Option<Arc<Eyes>>,
}

impl PhantomCamera {
    /// A camera on `world` (its arm is moved only by the readout), rendered by `renderer`, at
    /// the world's frame rate.
    pub fn new(
        world: World,
        renderer: Renderer,
        readout: Box<dyn ArmReadout>,
        share_world: bool,
    ) -> PhantomCamera {
        let period = Duration::from_secs_f64(world.dt());
        PhantomCamera {
            world,
            renderer,
            readout,
            period,
            next_due: None,
            next: 0,
            share_world,
            display: None,
            display_wanted: Arc::new(AtomicBool::new(false)),
            last_display: None,
        }
    }

    /// Renders a display view for people with `renderer` (its own size) every `every` frames
    /// while the returned flag is set (the rig sets it from [`crate::rig::Rig::want_display`]).
    /// On the camera thread, after the policy's picture: the loop never waits for it.
    #[must_use]
    pub fn with_display(
        mut self,
        renderer: Renderer,
        every: u64,
    ) -> (PhantomCamera, Arc<AtomicBool>) {
        self.display = Some((renderer, every.max(1)));
        let flag = Arc::clone(&self.display_wanted);
        (self, flag)
    }

    pub fn world(&self) -> &World {
        &self.world
    }
}

impl Camera for PhantomCamera {
    fn next_frame(
        &mut self,
        timeout: Duration,
        now: &dyn Fn() -> Stamp,
    ) -> Result<Option<Frame>, RigError> {
        // A camera's frames come at its rate, whoever asks.
        if let Some(due) = self.next_due {
            let wait = due.saturating_duration_since(Instant::now());
            if wait > timeout {
                std::thread::sleep(timeout);
                return Ok(None);
            }
            std::thread::sleep(wait);
        }
        self.next_due = Some(next_due(self.next_due, Instant::now(), self.period));
        let (joints, close) = self.readout.read()?;
        self.world
            .step_following(&joints, close)
            .map_err(|e| RigError::Camera(format!("the arm's reported joints: {e}")))?;
        self.readout
            .report_force(self.world.robot.grasper.force_n(&self.world.chain));
        let rendered = self.renderer.render(&self.world)?;
        let at = now();
        match &mut self.display {
            Some((renderer, every)) if self.display_wanted.load(Ordering::Acquire) => {
                if self.next.is_multiple_of(*every) {
                    let view = renderer.render(&self.world)?;
                    self.last_display = Some(Arc::new(Eyes {
                        index: self.next,
                        at,
                        left: view.left,
                        right: view.right,
                    }));
                }
            }
            // Nobody watches: a viewer who comes later sees a fresh picture.
            _ => self.last_display = None,
        }
        let frame = Frame {
            index: self.next,
            at,
            left: Some(rendered.left),
            right: Some(rendered.right),
            display: self.last_display.clone(),
            world: self.share_world.then(|| Box::new(self.world.clone())),
        };
        self.next += 1;
        Ok(Some(frame))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frames_keep_the_cameras_rate_and_a_stall_is_not_caught_up_in_a_burst() {
        let period = Duration::from_millis(33);
        let t0 = Instant::now();
        // The first frame: the next one a period later.
        assert_eq!(next_due(None, t0, period), t0 + period);
        // On time, or a little late: a period after the last was due (30 a second, not 15).
        let due = t0 + period;
        assert_eq!(next_due(Some(due), due, period), due + period);
        assert_eq!(
            next_due(Some(due), due + Duration::from_millis(5), period),
            due + period
        );
        // After a stall of more than a period: one period from now.
        let late = due + Duration::from_millis(100);
        assert_eq!(next_due(Some(due), late, period), late + period);
    }
}
