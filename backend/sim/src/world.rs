//! The running phantom: the bowel chain on the organ bed with its soft anchors, the robot's
//! grasper driven through the UR5e RCM controller and the simulated arm, and the surgeon's
//! scripted grasper. One [`World::step`] is one control frame (1/FPS s).
//!
//! The robot only moves through [`RcmController`]: a camera-frame delta it refuses (workspace,
//! depth, speed, singularity, non-finite input) leaves the arm where it was, and the refusal is
//! reported in the step's result.

use nalgebra::{Point3, Unit, Vector3};
use surgmoe_robot::driver::{ArmDriver, DriverError, SimArm};
use surgmoe_robot::kinematics::Joints;
use surgmoe_robot::rcm::{Aabb, CameraFrame, RcmController, RcmError, RcmLimits, RcmSetup};

use crate::grasp::{GraspEvent, GraspParams, Grasper};
use crate::metrics::{Straightness, straightness};
use crate::scene::{
    BOWEL_LENGTH_M, BOWEL_PARTICLES, BOWEL_RADIUS_M, EpisodeSpec, FPS, robot_trocar, surgeon_trocar,
};
use crate::xpbd::{Anchor, Capsule, Chain, ChainParams, TISSUE_TAG};

/// Radius of both graspers' shafts (a 5 mm instrument).
pub const TOOL_RADIUS_M: f64 = 0.0025;
/// Jaw length: the shaft's capsule stops this far behind the jaw tip.
pub const JAW_LENGTH_M: f64 = 0.012;
/// How fast the jaws open or close, closure units per second (fully in ~0.2 s).
const JAW_RATE_PER_S: f64 = 5.0;
/// Compliance of the anchors holding the two ends (continuing bowel), m/N.
const END_ANCHOR_COMPLIANCE: f64 = 4e-3;
/// Compliance of the mesentery attachments along the segment, m/N.
const MESENTERY_COMPLIANCE: f64 = 0.5;
/// Anchor tags: which constraint belongs to whom, so a grasper only ever removes its own.
const ROBOT_GRASP_TAG: u32 = 1;
const SURGEON_GRASP_TAG: u32 = 2;

#[derive(Debug, thiserror::Error)]
pub enum WorldError {
    #[error(
        "no joint configuration puts the robot's tip at the start {start:?} through its trocar"
    )]
    UnreachableStart { start: [f64; 3] },
    #[error("the RCM controller refused the start: {0}")]
    Controller(#[from] RcmError),
    #[error("the simulated arm refused the start: {0}")]
    Arm(#[from] DriverError),
}

/// One control action: a camera-frame tip displacement and the gripper command.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Action {
    pub delta_camera: Vector3<f64>,
    pub close: bool,
}

impl Action {
    pub const HOLD_OPEN: Action = Action {
        delta_camera: Vector3::new(0.0, 0.0, 0.0),
        close: false,
    };
}

/// The robot's grasper: RCM controller, simulated UR5e and jaws.
#[derive(Debug, Clone)]
pub struct RobotInstrument {
    pub controller: RcmController,
    pub arm: SimArm,
    /// Jaw closure, 0 open .. 1 closed.
    pub closure: f64,
    pub close_command: bool,
    pub grasper: Grasper,
    /// The arm's safety force limit, N (`None`: off): a pull at the jaws over it during a
    /// commanded move trips the arm's protective stop, as a force limit in a UR5e's safety
    /// configuration does. Checked on moves only, so tissue an acknowledged, halted arm still
    /// holds does not trip it again before the arm is next commanded.
    pub safety_force_limit_n: Option<f64>,
}

impl RobotInstrument {
    /// Measured tip position, world frame.
    pub fn tip(&self) -> Vector3<f64> {
        self.controller
            .setup()
            .tip_base(&self.arm.state().joints)
            .coords
    }

    pub fn joints(&self) -> Joints {
        self.arm.state().joints
    }
}

/// What the surgeon's instrument is doing.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SurgeonStage {
    /// Outside the view, waiting to come in.
    Waiting,
    /// Moving to the pointing pose over the target.
    Entering,
    /// Hovering over the target: the visual cue for the robot.
    Pointing,
    /// The robot has grasped: going to the opposite end.
    GoingToEnd,
    /// Closing the jaws on the opposite end.
    Grasping,
    /// Holding the opposite end.
    Holding,
}

/// The surgeon's grasper, scripted.
#[derive(Debug, Clone)]
pub struct SurgeonInstrument {
    pub tip: Vector3<f64>,
    pub closure: f64,
    pub stage: SurgeonStage,
    /// Time spent in the current stage, seconds.
    pub stage_time_s: f64,
    pub grasper: Grasper,
    hold_point: Vector3<f64>,
}

/// Speed of the surgeon's instrument, m/s.
const SURGEON_SPEED_M_S: f64 = 0.05;

/// The state of the phantom that the expert, the success metrics and the renderer read.
#[derive(Debug, Clone)]
pub struct World {
    pub spec: EpisodeSpec,
    pub chain: Chain,
    anchor_rest: Vec<(usize, Vector3<f64>)>,
    pub robot: RobotInstrument,
    pub surgeon: SurgeonInstrument,
    pub frame: usize,
    pub time_s: f64,
}

/// Why an action did not move the arm.
#[derive(Debug, Clone, PartialEq)]
pub enum Refusal {
    /// The RCM controller refused the target (a limit, or input it must reject).
    Controller(RcmError),
    /// The arm refused the joint command (e.g. it is in a protective stop).
    Arm(DriverError),
}

/// What one step did.
#[derive(Debug, Clone, PartialEq)]
pub struct StepReport {
    /// Why the action was refused (the arm did not move), if it was.
    pub refused: Option<Refusal>,
    pub robot_event: GraspEvent,
    pub surgeon_event: GraspEvent,
    /// False when the physics rejected the step (a non-finite state): the chain stayed put.
    pub physics_ok: bool,
}

/// The RCM set-up of an episode: the phantom's trocar and the episode's camera.
pub fn rcm_setup(spec: &EpisodeSpec) -> RcmSetup {
    let mut setup = RcmSetup::reference();
    setup.trocar_base = robot_trocar();
    setup.camera = CameraFrame {
        base_from_camera: spec.camera.world_from_camera(),
    };
    setup.limits = RcmLimits::new(
        -Vector3::z_axis(),
        Aabb {
            min: Vector3::new(-0.15, -0.15, 0.02),
            max: Vector3::new(0.15, 0.15, 0.30),
        },
    );
    setup
}

fn approach(from: Vector3<f64>, to: Vector3<f64>, max_step: f64) -> (Vector3<f64>, bool) {
    let d = to - from;
    let n = d.norm();
    if n <= max_step {
        (to, true)
    } else {
        (from + d * (max_step / n), false)
    }
}

impl World {
    pub fn new(spec: EpisodeSpec) -> Result<World, WorldError> {
        let centreline = spec.layout.centreline(BOWEL_PARTICLES);
        let params = ChainParams {
            particles: BOWEL_PARTICLES,
            length_m: BOWEL_LENGTH_M,
            mass_kg: 0.05,
            stretch_compliance: 1.5e-4,
            bend_compliance: 8e-2,
            damping_per_s: 4.0,
            substeps: 16,
            floor_z: BOWEL_RADIUS_M,
            floor_friction: 0.35,
            ..ChainParams::default()
        };
        let mut chain = Chain::straight(params, centreline[0], Vector3::x());
        chain.positions.clone_from(&centreline);
        // The two ends continue into the rest of the bowel; the mesentery holds the segment from
        // below the bed every few particles.
        let mut anchor_rest = Vec::new();
        for (particle, compliance) in [
            (0, END_ANCHOR_COMPLIANCE),
            (BOWEL_PARTICLES - 1, END_ANCHOR_COMPLIANCE),
        ]
        .into_iter()
        .chain(
            (5..BOWEL_PARTICLES - 5)
                .step_by(5)
                .map(|i| (i, MESENTERY_COMPLIANCE)),
        ) {
            let target = if compliance == END_ANCHOR_COMPLIANCE {
                centreline[particle]
            } else {
                centreline[particle] - Vector3::new(0.0, 0.0, 0.02)
            };
            anchor_rest.push((particle, target));
            chain.anchors.push(Anchor {
                particle,
                target,
                compliance,
                tag: TISSUE_TAG,
            });
        }

        let setup = rcm_setup(&spec);
        let start = Point3::from(spec.robot_start);
        let shaft = start - setup.trocar_base;
        let joints = Unit::try_new(shaft, 1e-9)
            .and_then(|axis| setup.joints_on_shaft(axis, shaft.norm()))
            .ok_or(WorldError::UnreachableStart {
                start: spec.robot_start.into(),
            })?;
        let controller = RcmController::new(setup, &joints)?;
        let arm = SimArm::new(setup.arm, joints)?;
        let grasp = GraspParams {
            bowel_radius_m: BOWEL_RADIUS_M,
            ..GraspParams::default()
        };
        let surgeon_start = surgeon_trocar().coords + Vector3::new(0.04, -0.05, -0.11);
        Ok(World {
            robot: RobotInstrument {
                controller,
                arm,
                closure: 0.0,
                close_command: false,
                grasper: Grasper::new(grasp, ROBOT_GRASP_TAG),
                safety_force_limit_n: None,
            },
            surgeon: SurgeonInstrument {
                tip: surgeon_start,
                closure: 0.0,
                stage: SurgeonStage::Waiting,
                stage_time_s: 0.0,
                grasper: Grasper::new(grasp, SURGEON_GRASP_TAG),
                hold_point: surgeon_start,
            },
            spec,
            chain,
            anchor_rest,
            frame: 0,
            time_s: 0.0,
        })
    }

    pub fn dt(&self) -> f64 {
        1.0 / f64::from(FPS)
    }

    /// Particle index nearest an arc position.
    pub fn particle_at(arc_m: f64) -> usize {
        let spacing = BOWEL_LENGTH_M / (BOWEL_PARTICLES - 1) as f64;
        ((arc_m / spacing).round().max(0.0) as usize).min(BOWEL_PARTICLES - 1)
    }

    /// Where the robot should grasp now: the top of the bowel over the target arc position.
    pub fn target_surface(&self) -> Vector3<f64> {
        self.chain.positions[Self::particle_at(self.spec.target_arc_m)]
            + Vector3::new(0.0, 0.0, BOWEL_RADIUS_M)
    }

    pub fn surgeon_surface(&self) -> Vector3<f64> {
        self.chain.positions[Self::particle_at(self.spec.surgeon_arc_m)]
            + Vector3::new(0.0, 0.0, BOWEL_RADIUS_M)
    }

    /// A world-frame vector in the camera frame (the frame of the policy's actions).
    pub fn to_camera(&self, world: &Vector3<f64>) -> Vector3<f64> {
        self.robot
            .controller
            .setup()
            .camera
            .base_from_camera
            .inverse_transform_vector(world)
    }

    /// A world point in the camera frame.
    pub fn point_to_camera(&self, world: &Vector3<f64>) -> Vector3<f64> {
        self.robot
            .controller
            .setup()
            .camera
            .point_to_camera(&Point3::from(*world))
            .coords
    }

    /// The grasped particles of the robot and the surgeon, if both hold the bowel.
    pub fn grasped_span(&self) -> Option<(usize, usize)> {
        let a = self.robot.grasper.attached?.particle;
        let b = self.surgeon.grasper.attached?.particle;
        Some((a.min(b), a.max(b)))
    }

    /// Shape of the bowel between the two graspers.
    pub fn span_straightness(&self) -> Option<Straightness> {
        let (a, b) = self.grasped_span()?;
        Some(straightness(&self.chain.positions[a..=b]))
    }

    /// Tension of the retracted segment, N: the mean of the two jaws' pulls (each is the
    /// resultant of its grasp constraints, so it is exact at convergence, unlike the strain of a
    /// long chain solved with one iteration per substep).
    pub fn span_tension_n(&self) -> Option<f64> {
        self.grasped_span()?;
        Some(
            0.5 * (self.robot.grasper.force_n(&self.chain)
                + self.surgeon.grasper.force_n(&self.chain)),
        )
    }

    /// Shaft capsule of a grasper whose tip is at `tip` and whose shaft passes `trocar`.
    pub fn shaft(trocar: Vector3<f64>, tip: Vector3<f64>) -> Capsule {
        let u = (tip - trocar)
            .try_normalize(1e-9)
            .unwrap_or_else(|| -Vector3::z());
        Capsule {
            a: trocar,
            b: tip - u * JAW_LENGTH_M,
            contact_radius_m: TOOL_RADIUS_M + 0.75 * BOWEL_RADIUS_M,
        }
    }

    /// Advances one control frame with the robot's action.
    pub fn step(&mut self, action: &Action) -> StepReport {
        let dt = self.dt();
        let joints = self.robot.joints();
        let refused =
            match self
                .robot
                .controller
                .step_camera_delta(&action.delta_camera, 0.0, &joints, dt)
            {
                Ok(command) => self
                    .robot
                    .arm
                    .servo(&command.joints)
                    .err()
                    .map(Refusal::Arm),
                Err(error) => Some(Refusal::Controller(error)),
            };
        self.robot.close_command = action.close;
        self.advance(refused, true)
    }

    /// Advances one control frame with the robot's arm where another controller measured it at
    /// the frame's end (the UR5e path: the emulator's joints, read by the camera) and its jaws
    /// commanded `close`: the tissue, the grasp and the surgeon respond as they do to the
    /// phantom's own arm. Joints the arm cannot have are refused and the world does not advance.
    /// (The arm's safety force limit is that controller's to enforce, not checked here.)
    pub fn step_following(
        &mut self,
        joints: &Joints,
        close: bool,
    ) -> Result<StepReport, surgmoe_robot::driver::DriverError> {
        let end_time = self.time_s + self.dt();
        self.robot.arm.follow(joints)?;
        // The arm's clock to the frame's start: `advance` ticks it (at rest) to the frame's end.
        while self.robot.arm.state().time_s < self.time_s - 1e-9 {
            self.robot.arm.tick();
        }
        debug_assert!(self.robot.arm.state().time_s < end_time);
        self.robot.close_command = close;
        Ok(self.advance(None, false))
    }

    /// Advances one control frame with the robot holding still: the arm stops where it is
    /// (a controlled stop, as the supervisor orders) and the jaws keep their last command, so
    /// held tissue stays held. The surgeon, the bowel and its drift go on.
    pub fn step_holding(&mut self) -> StepReport {
        self.robot.arm.stop();
        self.advance(None, false)
    }

    fn advance(&mut self, refused: Option<Refusal>, commanded: bool) -> StepReport {
        let dt = self.dt();
        let end_time = self.time_s + dt;
        while self.robot.arm.state().time_s < end_time - 1e-9 {
            self.robot.arm.tick();
        }
        let jaw_step = JAW_RATE_PER_S * dt;
        let wanted = if self.robot.close_command { 1.0 } else { 0.0 };
        self.robot.closure += (wanted - self.robot.closure).clamp(-jaw_step, jaw_step);
        self.script_surgeon(dt);

        // The tissue anchors come first in the chain's list; grasps are appended after them.
        let drift = self.spec.motion.displacement(end_time);
        for (anchor, (_, rest)) in self.chain.anchors.iter_mut().zip(&self.anchor_rest) {
            anchor.target = rest + drift;
        }
        let robot_tip = self.robot.tip();
        let robot_event =
            self.robot
                .grasper
                .command(&mut self.chain, robot_tip, self.robot.closure);
        let surgeon_event =
            self.surgeon
                .grasper
                .command(&mut self.chain, self.surgeon.tip, self.surgeon.closure);
        self.chain.capsules = vec![
            Self::shaft(robot_trocar().coords, robot_tip),
            Self::shaft(surgeon_trocar().coords, self.surgeon.tip),
        ];
        let physics_ok = self.chain.step(dt);
        let robot_slip = self.robot.grasper.check_slip(&mut self.chain);
        let surgeon_slip = self.surgeon.grasper.check_slip(&mut self.chain);
        if commanded
            && refused.is_none()
            && let Some(limit_n) = self.robot.safety_force_limit_n
            && self.robot.grasper.force_n(&self.chain) > limit_n
        {
            self.robot.arm.inject_protective_stop();
        }
        self.time_s = end_time;
        self.frame += 1;
        StepReport {
            refused,
            robot_event: if robot_slip == GraspEvent::None {
                robot_event
            } else {
                robot_slip
            },
            surgeon_event: if surgeon_slip == GraspEvent::None {
                surgeon_event
            } else {
                surgeon_slip
            },
            physics_ok,
        }
    }

    fn script_surgeon(&mut self, dt: f64) {
        let max_step = SURGEON_SPEED_M_S * dt;
        let pointing_pose = self.target_surface() + Vector3::new(-0.018, 0.0, 0.022);
        let surface = self.surgeon_surface();
        let robot_holds = self.robot.grasper.attached.is_some();
        let s = &mut self.surgeon;
        s.stage_time_s += dt;
        let next = match s.stage {
            SurgeonStage::Waiting if s.stage_time_s >= self.spec.surgeon_delay_s => {
                Some(SurgeonStage::Entering)
            }
            SurgeonStage::Entering => {
                let (tip, arrived) = approach(s.tip, pointing_pose, max_step);
                s.tip = tip;
                arrived.then_some(SurgeonStage::Pointing)
            }
            SurgeonStage::Pointing => {
                // Follow the target as the bowel drifts; move on once the robot holds it.
                s.tip = approach(s.tip, pointing_pose, max_step).0;
                (robot_holds && s.stage_time_s > 0.3).then_some(SurgeonStage::GoingToEnd)
            }
            SurgeonStage::GoingToEnd => {
                // Over the end first, then down onto it.
                let above = surface + Vector3::new(0.0, 0.0, 0.015);
                let goal = if (s.tip - above).xy().norm() > 0.003 {
                    above
                } else {
                    surface
                };
                let (tip, arrived) = approach(s.tip, goal, max_step);
                s.tip = tip;
                (arrived && goal == surface).then_some(SurgeonStage::Grasping)
            }
            SurgeonStage::Grasping => {
                s.closure = (s.closure + JAW_RATE_PER_S * dt).min(1.0);
                if s.grasper.attached.is_some() {
                    s.hold_point = s.tip + Vector3::new(0.0, 0.0, 0.008);
                    Some(SurgeonStage::Holding)
                } else if s.closure >= 1.0 && s.stage_time_s > 0.6 {
                    // Missed: open and try again from above.
                    s.closure = 0.0;
                    Some(SurgeonStage::GoingToEnd)
                } else {
                    None
                }
            }
            SurgeonStage::Holding => {
                s.tip = approach(s.tip, s.hold_point, 0.4 * max_step).0;
                None
            }
            SurgeonStage::Waiting => None,
        };
        if let Some(stage) = next {
            s.stage = stage;
            s.stage_time_s = 0.0;
        }
    }

    /// The robot's tip in the camera frame and the jaw closure: `observation.state`.
    pub fn robot_state(&self) -> [f64; 4] {
        let p = self.point_to_camera(&self.robot.tip());
        [p.x, p.y, p.z, self.robot.closure]
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::{Condition, EpisodeSpec};
    use surgmoe_shared::message::RobotMode;

    fn world() -> World {
        World::new(EpisodeSpec::evaluation(Condition::Id, 0, 1)).expect("reachable start")
    }

    #[test]
    fn the_robot_starts_where_the_spec_says_with_its_shaft_through_the_trocar() {
        let w = world();
        assert!((w.robot.tip() - w.spec.robot_start).norm() < 1e-9);
        let setup = w.robot.controller.setup();
        assert!(setup.rcm_error_m(&w.robot.joints()) < 1e-9);
    }

    #[test]
    fn actions_the_controller_refuses_do_not_move_the_arm() {
        let mut w = world();
        let joints = w.robot.joints();
        for delta in [
            Vector3::new(f64::NAN, 0.0, 0.0),
            Vector3::new(0.0, 0.0, 0.05),
            Vector3::new(0.3, 0.0, 0.0),
        ] {
            let report = w.step(&Action {
                delta_camera: delta,
                close: false,
            });
            assert!(
                matches!(report.refused, Some(Refusal::Controller(_))),
                "{delta:?} must be refused"
            );
            assert_eq!(w.robot.joints(), joints, "the arm stayed put");
        }
        // A stopped arm refuses even a valid command, and the report says it was the arm.
        let mut stopped = world();
        stopped.robot.arm.inject_protective_stop();
        let before = stopped.robot.joints();
        let report = stopped.step(&Action {
            delta_camera: Vector3::new(0.001, 0.0, 0.0),
            close: false,
        });
        assert!(
            matches!(report.refused, Some(Refusal::Arm(_))),
            "{report:?}"
        );
        assert_eq!(stopped.robot.joints(), before);
        // A small move is accepted and moves the tip by that much (after the arm settles).
        let delta = Vector3::new(0.001, 0.0, 0.0);
        let start = w.point_to_camera(&w.robot.tip());
        assert!(
            w.step(&Action {
                delta_camera: delta,
                close: false
            })
            .refused
            .is_none()
        );
        for _ in 0..10 {
            w.step(&Action::HOLD_OPEN);
        }
        let moved = w.point_to_camera(&w.robot.tip()) - start;
        assert!((moved - delta).norm() < 1e-5, "moved {moved:?}");
    }

    #[test]
    fn the_surgeon_points_at_the_target_then_waits_for_the_robot() {
        let mut w = world();
        for _ in 0..300 {
            w.step(&Action::HOLD_OPEN);
        }
        assert_eq!(
            w.surgeon.stage,
            SurgeonStage::Pointing,
            "still pointing: the robot never grasped"
        );
        let over = w.surgeon.tip - w.target_surface();
        assert!(
            over.z > 0.01 && over.xy().norm() < 0.03,
            "hovering over the target: {over:?}"
        );
        assert!(w.surgeon.grasper.attached.is_none());
    }

    /// Runs the noiseless expert until the arm leaves normal modes or the episode ends; returns
    /// the arm's mode and the largest pull at the robot's jaws seen on the way.
    fn expert_run(world: &mut World, frames: usize) -> (RobotMode, f64) {
        let mut expert = crate::expert::Expert::new(crate::expert::ExpertParams::noiseless(), 1);
        let mut peak_n: f64 = 0.0;
        for _ in 0..frames {
            let step = expert.act(world);
            world.step(&step.executed);
            peak_n = peak_n.max(world.robot.grasper.force_n(&world.chain));
            if world.robot.arm.state().mode == RobotMode::ProtectiveStop || expert.done() {
                break;
            }
        }
        (world.robot.arm.state().mode, peak_n)
    }

    #[test]
    fn a_world_following_measured_joints_is_the_world_its_own_arm_made() {
        // The expert drives one world with its own arm; a second world of the same episode is
        // given only that arm's joints after each frame and its jaw command, as the UR5e path's
        // camera gives the phantom the emulator's: the same tissue, grasp and surgeon follow.
        let mut driven = world();
        let mut following = world();
        let mut expert = crate::expert::Expert::new(crate::expert::ExpertParams::noiseless(), 1);
        let mut grasped_at = None;
        for frame in 0..900 {
            let step = expert.act(&driven);
            let own = driven.step(&step.executed);
            let followed = following
                .step_following(&driven.robot.joints(), driven.robot.close_command)
                .unwrap();
            assert_eq!(own.robot_event, followed.robot_event, "frame {frame}");
            assert_eq!(own.surgeon_event, followed.surgeon_event, "frame {frame}");
            assert_eq!(driven.robot.tip(), following.robot.tip(), "frame {frame}");
            assert_eq!(
                driven.robot.closure, following.robot.closure,
                "frame {frame}"
            );
            let apart = driven
                .chain
                .positions
                .iter()
                .zip(&following.chain.positions)
                .map(|(a, b)| (a - b).norm())
                .fold(0.0, f64::max);
            assert!(
                apart < 1e-9,
                "frame {frame}: the bowels are {apart} m apart"
            );
            if grasped_at.is_none() && driven.robot.grasper.attached.is_some() {
                grasped_at = Some(frame);
            }
            if expert.done() {
                break;
            }
        }
        assert!(grasped_at.is_some(), "the run reaches the grasp");
        assert!(expert.done(), "and the end of the episode");
        // Joints no arm can have are refused, and the world stays where it was.
        let (time, tip) = (following.time_s, following.robot.tip());
        assert!(following.step_following(&[f64::NAN; 6], false).is_err());
        assert_eq!((following.time_s, following.robot.tip()), (time, tip));
    }

    #[test]
    fn a_pull_over_the_arms_safety_force_limit_trips_its_protective_stop_and_holding_does_not() {
        // Without a limit the expert's retraction pulls and the arm never stops.
        let (mode, peak_n) = expert_run(&mut world(), 2_000);
        assert_ne!(mode, RobotMode::ProtectiveStop);
        assert!(peak_n > 0.2, "the retraction pulls: {peak_n} N");

        let mut limited = world();
        limited.robot.safety_force_limit_n = Some(0.1);
        let (mode, _) = expert_run(&mut limited, 2_000);
        assert_eq!(mode, RobotMode::ProtectiveStop, "tripped by the pull");
        let stopped_at = limited.robot.joints();
        assert!(
            limited.robot.grasper.force_n(&limited.chain) > 0.1,
            "still pulling when it stopped"
        );
        // A stopped arm refuses moves; acknowledged and held, the tissue it holds does not trip
        // it again; the next commanded move with the pull still over the limit does.
        let report = limited.step(&Action {
            delta_camera: Vector3::new(0.0, 0.0, -0.001),
            close: true,
        });
        assert!(
            matches!(report.refused, Some(Refusal::Arm(_))),
            "{report:?}"
        );
        assert_eq!(limited.robot.joints(), stopped_at);
        limited.robot.arm.reset_protective_stop();
        for _ in 0..10 {
            limited.step_holding();
        }
        assert_ne!(limited.robot.arm.state().mode, RobotMode::ProtectiveStop);
        // The next commanded move with the pull over the limit trips it again (the limit is set
        // under the pull the held tissue has settled to).
        let held_n = limited.robot.grasper.force_n(&limited.chain);
        assert!(held_n > 0.0, "the jaws still hold the tissue");
        limited.robot.safety_force_limit_n = Some(0.5 * held_n);
        limited.step(&Action {
            delta_camera: Vector3::zeros(),
            close: true,
        });
        assert_eq!(limited.robot.arm.state().mode, RobotMode::ProtectiveStop);
    }
}
