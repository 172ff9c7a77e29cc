//! The phantom rig: the simulated world and its wgpu stereo endoscope, stepped in simulated time.
//!
//! One servo cycle is one control frame of the world (1/FPS s): a move goes through the world's
//! RCM controller and simulated UR5e, a hold stops the arm where it is. The camera is part of
//! the cycle: [`Rig::capture`] renders the world as it is after the step. Rendering only happens
//! when the policy needs images; the scripted expert reads the state instead.
//!
//! Headless, nothing here reads a clock, so an episode is a function of its spec and the policy
//! (the tests run one twice and compare). Live mode paces the same cycle by the wall clock.

use std::sync::{Arc, Mutex, PoisonError};
use std::time::Duration;

use nalgebra::{UnitQuaternion, Vector3};
use surgmoe_robot::driver::ArmDriver as _;
use surgmoe_sim::render::Renderer;
use surgmoe_sim::scene::{Condition, EpisodeSpec, FPS};
use surgmoe_sim::world::{Action, Refusal, World};

use crate::clock::Stamp;
use crate::frame::{Eyes, Frame};
use crate::rig::{LeftEye, Rig, RigError, RigRefusal, RigStatus, ServoOrder, ServoReport};

/// The phantom's frame period, which is also its servo period.
pub fn frame_period() -> Duration {
    Duration::from_secs_f64(1.0 / f64::from(FPS))
}

/// `SCHED_FIFO` priority of the renderer's rasteriser threads: below the servo cycle, which waits
/// for them, above the policy and every normal thread.
pub const RENDER_PRIORITY: u8 = 70;

/// A renderer whose rasteriser threads run at real-time priority ([`RENDER_PRIORITY`]) where the
/// OS allows it, and whether they do. The phantom renders inside the servo cycle, and lavapipe
/// rasterises on threads of its own (`llvmpipe-N`): at normal priority they share the cores with
/// the server's, so a flood of connections made the real-time servo cycle wait on them and miss
/// its deadline. Threads inherit their creator's scheduling, and lavapipe starts its threads when
/// the device is created, so the renderer is created on a short-lived real-time thread.
pub fn realtime_renderer(width: u32, height: u32) -> Result<(Renderer, bool), RigError> {
    std::thread::scope(|scope| {
        let created = std::thread::Builder::new()
            .name("surgmoe-render".into())
            .spawn_scoped(scope, || {
                let realtime = crate::live::make_realtime("renderer", RENDER_PRIORITY);
                Renderer::new(width, height).map(|renderer| (renderer, realtime))
            })
            .map_err(|e| RigError::Thread(e.to_string()))?;
        match created.join() {
            Ok(result) => Ok(result?),
            Err(panic) => std::panic::resume_unwind(panic),
        }
    })
}

/// The phantom as a rig.
#[derive(Debug)]
pub struct PhantomRig {
    world: World,
    renderer: Option<Renderer>,
    /// Whether frames carry the world's state (for the scripted expert).
    share_world: bool,
    /// Where a live session's next episodes come from (`None`: the world stays as it is).
    episodes: Option<LiveEpisodes>,
    /// The arm's safety force limit, N, kept across episodes (see
    /// [`surgmoe_sim::world::RobotInstrument::safety_force_limit_n`]).
    safety_force_limit_n: Option<f64>,
    /// The display view for people, rendered at its own size (larger than the policy's input)
    /// on its own thread while `display_wanted`.
    display: Option<DisplayThread>,
    display_wanted: bool,
    /// The display view is rendered for every this-many frames (1: every frame).
    display_every: u64,
}

/// The episodes of a live phantom session: roll-out n plays evaluation trial n − 1 of the
/// condition, so a served session replays the evaluation protocol's starts and grasps in order.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LiveEpisodes {
    pub condition: Condition,
    pub seed: u64,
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
            episodes: None,
            safety_force_limit_n: None,
            display: None,
            display_wanted: false,
            display_every: 1,
        })
    }

    /// A live session's rig: it starts in trial 0 of `episodes` and every new roll-out starts
    /// the next trial in a fresh world.
    pub fn live(
        episodes: LiveEpisodes,
        renderer: Option<Renderer>,
        share_world: bool,
    ) -> Result<PhantomRig, RigError> {
        let mut rig = PhantomRig::new(
            EpisodeSpec::evaluation(episodes.condition, 0, episodes.seed),
            renderer,
            share_world,
        )?;
        rig.episodes = Some(episodes);
        Ok(rig)
    }

    /// Gives the arm a safety force limit, N (`None`: off): a pull over it during a move trips
    /// the arm's protective stop, in this episode and every later one.
    #[must_use]
    pub fn with_safety_force_limit(mut self, limit_n: Option<f64>) -> PhantomRig {
        self.safety_force_limit_n = limit_n;
        self.world.robot.safety_force_limit_n = limit_n;
        self
    }

    /// Gives the rig a display view for people, `width` x `height` per eye (the aspect of the
    /// policy's input), rendered on a thread of its own at nice 10 while someone watches
    /// ([`Rig::want_display`]); frames carry the newest it has rendered. The policy's input stays
    /// the policy renderer's own render in the cycle, so what the policy sees is what it was
    /// trained on, and the display never lengthens the cycle; where the machine is short of time
    /// it is the display that drops frames.
    pub fn with_display(mut self, width: u32, height: u32) -> Result<PhantomRig, RigError> {
        if let Some(policy) = &self.renderer {
            let (w, h) = policy.size();
            if u64::from(w) * u64::from(height) != u64::from(h) * u64::from(width) {
                return Err(RigError::Camera(format!(
                    "the display view {width}x{height} must have the aspect of the policy's input {w}x{h}"
                )));
            }
        }
        self.display = Some(DisplayThread::start(width, height)?);
        Ok(self)
    }

    /// Renders the display view for one frame in `every` (at least 1): at half the loop's rate
    /// it costs half as much, where the machine has no time to spare for people's picture.
    #[must_use]
    pub fn with_display_every(mut self, every: u64) -> PhantomRig {
        self.display_every = every.max(1);
        self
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
            holding: w.robot.grasper.attached.is_some(),
            rcm_error_m: setup.rcm_error_m(&state.joints),
            tool_force_n: Some(w.robot.grasper.force_n(&w.chain)),
            enabling_device: None,
        }
    }

    fn acknowledge_fault(&mut self) -> Result<(), RigError> {
        self.world.robot.arm.reset_protective_stop();
        Ok(())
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

    fn want_display(&mut self, wanted: bool) {
        if !wanted && let Some(thread) = &self.display {
            // A viewer who comes back later sees a fresh picture, not the one from before.
            thread.clear();
        }
        self.display_wanted = wanted;
    }

    fn capture(&mut self, index: u64, at: Stamp) -> Result<Option<Frame>, RigError> {
        let (left, right) = match &mut self.renderer {
            Some(renderer) => {
                let frame = renderer.render(&self.world)?;
                (Some(frame.left), Some(frame.right))
            }
            None => (None, None),
        };
        let display = match (&self.display, self.display_wanted) {
            (Some(thread), true) => {
                if index.is_multiple_of(self.display_every) {
                    thread.offer(index, at, &self.world);
                }
                thread.latest()
            }
            _ => None,
        };
        Ok(Some(Frame {
            index,
            at,
            left,
            right,
            display,
            world: self.share_world.then(|| Box::new(self.world.clone())),
        }))
    }

    fn world(&self) -> Option<&World> {
        Some(&self.world)
    }

    fn left_eye(&self) -> Option<LeftEye> {
        let (width, height) = self.renderer.as_ref()?.size();
        let camera = &self.world.spec.camera;
        Some(LeftEye {
            hfov_rad: camera.hfov_rad,
            baseline_m: camera.baseline_m,
            aspect: f64::from(width) / f64::from(height),
        })
    }

    fn new_episode(&mut self, number: u64) -> Result<(), RigError> {
        if let Some(episodes) = self.episodes {
            let trial = usize::try_from(number.saturating_sub(1)).unwrap_or(usize::MAX);
            self.world = World::new(EpisodeSpec::evaluation(
                episodes.condition,
                trial,
                episodes.seed,
            ))?;
            self.world.robot.safety_force_limit_n = self.safety_force_limit_n;
        }
        Ok(())
    }

    fn shutdown(&mut self) {
        self.world.robot.arm.stop();
    }
}

/// The phantom's display view, rendered on a thread of its own: people's picture never lengthens
/// the servo cycle. The queue holds one world: one handed while another already waits is
/// dropped, so where rendering is slower than the loop the display shows fewer frames, each at
/// most a frame behind the one it was handed.
#[derive(Debug)]
struct DisplayThread {
    jobs: Option<std::sync::mpsc::SyncSender<(u64, Stamp, Box<World>)>>,
    latest: Arc<Mutex<Option<Arc<Eyes>>>>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl DisplayThread {
    fn start(width: u32, height: u32) -> Result<DisplayThread, RigError> {
        let (jobs, queue) = std::sync::mpsc::sync_channel::<(u64, Stamp, Box<World>)>(1);
        let (started_tx, started) = std::sync::mpsc::channel();
        let latest = Arc::new(Mutex::new(None));
        let shown = Arc::clone(&latest);
        let thread = std::thread::Builder::new()
            .name("surgmoe-display".into())
            .spawn(move || {
                // Lowered before the renderer exists: lavapipe's rasteriser threads, started
                // with the device, inherit it.
                crate::live::make_background("display");
                let mut renderer = match Renderer::new(width, height) {
                    Ok(renderer) => {
                        let _ = started_tx.send(Ok(()));
                        renderer
                    }
                    Err(error) => {
                        let _ = started_tx.send(Err(error));
                        return;
                    }
                };
                while let Ok((index, at, world)) = queue.recv() {
                    match renderer.render(&world) {
                        Ok(frame) => {
                            *shown.lock().unwrap_or_else(PoisonError::into_inner) =
                                Some(Arc::new(Eyes {
                                    index,
                                    at,
                                    left: frame.left,
                                    right: frame.right,
                                }));
                        }
                        // The display is for people: a failed render costs the stream a frame,
                        // never the policy its input.
                        Err(error) => {
                            tracing::warn!(%error, "the phantom's display view did not render");
                        }
                    }
                }
            })
            .map_err(|e| RigError::Thread(e.to_string()))?;
        match started.recv() {
            Ok(Ok(())) => {}
            Ok(Err(error)) => return Err(error.into()),
            Err(_) => return Err(RigError::Thread("the display thread ended".into())),
        }
        Ok(DisplayThread {
            jobs: Some(jobs),
            latest,
            thread: Some(thread),
        })
    }

    /// Hands the world of frame `index` (taken `at`) to the thread, unless it already has one
    /// waiting.
    fn offer(&self, index: u64, at: Stamp, world: &World) {
        if let Some(jobs) = &self.jobs {
            let _ = jobs.try_send((index, at, Box::new(world.clone())));
        }
    }

    /// The newest display view rendered.
    fn latest(&self) -> Option<Arc<Eyes>> {
        self.latest
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .clone()
    }

    fn clear(&self) {
        *self.latest.lock().unwrap_or_else(PoisonError::into_inner) = None;
    }
}

impl Drop for DisplayThread {
    fn drop(&mut self) {
        // Closing the queue ends the thread's loop.
        self.jobs = None;
        if let Some(thread) = self.thread.take() {
            let _ = thread.join();
        }
    }
}
