//! The phantom rig: the simulated world and its wgpu stereo endoscope, stepped in simulated time.
//!
//! One servo cycle is one control frame of the world (1/FPS s): a move goes through the world's
//! RCM controller and simulated UR5e, a hold stops the arm where it is. The camera is part of
//! the cycle: [`Rig::capture`] renders the world as it is after the step. Rendering only happens
//! when the policy needs images; the scripted expert reads the state instead.
//!
//! Headless, nothing here reads a clock, so an episode is a function of its spec and the policy
//! (the tests run one twice and compare). Live mode paces the same cycle by the wall clock.

use std::time::Duration;

use nalgebra::{UnitQuaternion, Vector3};
use surgmoe_robot::driver::ArmDriver as _;
use surgmoe_sim::render::Renderer;
use surgmoe_sim::scene::{EpisodeSpec, FPS};
use surgmoe_sim::world::{Action, Refusal, World};

use crate::clock::Stamp;
use crate::frame::Frame;
use crate::rig::{Rig, RigError, RigRefusal, RigStatus, ServoOrder, ServoReport};

/// The phantom's frame period, which is also its servo period.
pub fn frame_period() -> Duration {
    Duration::from_secs_f64(1.0 / f64::from(FPS))
}

/// The phantom as a rig.
#[derive(Debug)]
pub struct PhantomRig {
    world: World,
    renderer: Option<Renderer>,
    /// Whether frames carry the world's state (for the scripted expert).
    share_world: bool,
}

impl PhantomRig {
    /// A rig for `spec`. With a renderer, frames carry images at the renderer's size; with
    /// `share_world`, they carry the world's state for the scripted expert.
    pub fn new(
        spec: EpisodeSpec,
        renderer: Option<Renderer>,
        share_world: bool,
    ) -> Result<PhantomRig, RigError> {
        Ok(PhantomRig {
            world: World::new(spec)?,
            renderer,
            share_world,
        })
    }

    /// Gives the renderer back for the next episode (creating one costs a device).
    pub fn into_renderer(self) -> Option<Renderer> {
        self.renderer
    }

    pub fn world_mut(&mut self) -> &mut World {
        &mut self.world
    }
}

impl Rig for PhantomRig {
    fn servo_period(&self) -> Duration {
        frame_period()
    }

    fn status(&self) -> RigStatus {
        let w = &self.world;
        let state = w.robot.arm.state();
        let setup = w.robot.controller.setup();
        let tip = w.robot_state();
        let tool = setup.tool.tip_pose(&state.flange_base).rotation;
        let camera = setup.camera.base_from_camera.rotation;
        let q: UnitQuaternion<f64> = camera.inverse() * tool;
        RigStatus {
            mode: state.mode,
            joints: state.joints,
            tip_camera_m: [tip[0], tip[1], tip[2]],
            tip_orientation_xyzw: [q.i, q.j, q.k, q.w],
            gripper_closed: w.robot.closure >= surgmoe_sim::episode::CLOSED_AT,
            rcm_error_m: setup.rcm_error_m(&state.joints),
            tool_force_n: Some(w.robot.grasper.force_n(&w.chain)),
        }
    }

    fn servo(&mut self, order: ServoOrder) -> ServoReport {
        let report = match order {
            ServoOrder::Move {
                delta_camera_m,
                close,
            } => self.world.step(&Action {
                delta_camera: Vector3::from(delta_camera_m),
                close,
            }),
            ServoOrder::Hold => self.world.step_holding(),
        };
        ServoReport {
            refused: report.refused.map(|r| match r {
                Refusal::Controller(e) => RigRefusal::Controller(e),
                Refusal::Arm(e) => RigRefusal::Arm(e),
            }),
        }
    }

    fn hold_now(&mut self) {
        self.world.robot.arm.stop();
    }

    fn capture(&mut self, index: u64, at: Stamp) -> Result<Option<Frame>, RigError> {
        let (left, right) = match &mut self.renderer {
            Some(renderer) => {
                let frame = renderer.render(&self.world)?;
                (Some(frame.left), Some(frame.right))
            }
            None => (None, None),
        };
        Ok(Some(Frame {
            index,
            at,
            left,
            right,
            world: self.share_world.then(|| Box::new(self.world.clone())),
        }))
    }

    fn world(&self) -> Option<&World> {
        Some(&self.world)
    }

    fn shutdown(&mut self) {
        self.world.robot.arm.stop();
    }
}
