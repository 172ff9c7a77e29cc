//! Shared set-up of the runtime's tests: real tiny checkpoints, the phantom rig, and a headless
//! driver of the real policy and servo stages.
#![allow(
    dead_code,
    reason = "each test binary uses its own part of the helpers"
)]
#![allow(clippy::unwrap_used, reason = "test set-up fails the test")]

use std::net::SocketAddr;
use std::path::Path;
use std::time::{Duration, Instant};

use candle_core::Device;
use surgmoe_models::dataset::{DatasetWriter, FrameRecord};
use surgmoe_robot::rcm::RcmSetup;
use surgmoe_robot::rtde_arm::RtdeArm;
use surgmoe_robot::urscript::ServoParameters;
use surgmoe_robot::ursim::{UrSim, UrSimConfig};
use surgmoe_runtime::rig::Camera;
use surgmoe_runtime::ur5e::{Calibration, Ur5eRig};

/// How long a test waits for something that should take milliseconds.
pub const WAIT: Duration = Duration::from_secs(10);
use surgmoe_models::act::ActModel;
use surgmoe_models::checkpoint::ActionStats;
use surgmoe_models::config::{ModelConfig, Preset, Variant};
use surgmoe_models::policy::Policy;
use surgmoe_runtime::clock::Stamp;
use surgmoe_runtime::engine::{CycleReport, ServoStage};
use surgmoe_runtime::phantom::{PhantomRig, frame_period};
use surgmoe_runtime::policy::PolicyStage;
use surgmoe_runtime::rig::Rig as _;
use surgmoe_runtime::supervisor::{Command, DeadmanPosition, SupervisorConfig};
use surgmoe_shared::message::Role;
use surgmoe_sim::render::Renderer;
use surgmoe_sim::scene::{Condition, EpisodeSpec};

/// A randomly initialised tiny MoE-ACT whose actions are `mean + std * output`.
pub fn tiny_policy(mean: [f32; 3], std: [f32; 3]) -> Policy {
    tiny_policy_of(Variant::MoeAct, mean, std)
}

/// The same for either variant (the ACT baseline has no gate).
pub fn tiny_policy_of(variant: Variant, mean: [f32; 3], std: [f32; 3]) -> Policy {
    let config = ModelConfig::preset(Preset::Tiny, variant);
    let (model, _) = ActModel::init(&config, 3, &Device::Cpu).unwrap();
    Policy::new(
        model,
        ActionStats {
            mean: mean.to_vec(),
            std: std.to_vec(),
        },
    )
    .unwrap()
}

pub fn tiny_stage(mean: [f32; 3], std: [f32; 3]) -> PolicyStage {
    PolicyStage::from_policy(tiny_policy(mean, std), "tiny").unwrap()
}

/// The phantom rig for trial 0 of `id`, rendering at the tiny preset's 64x64.
pub fn phantom() -> PhantomRig {
    let renderer = Renderer::new(64, 64).unwrap();
    PhantomRig::new(
        EpisodeSpec::evaluation(Condition::Id, 0, 7),
        Some(renderer),
        false,
    )
    .unwrap()
}

/// The real stages stepped headless, with an operator the test controls.
pub struct Headless {
    pub rig: PhantomRig,
    pub stage: PolicyStage,
    pub servo: ServoStage,
    pub frame: u64,
    pub seq: u64,
}

impl Headless {
    pub fn new(rig: PhantomRig, stage: PolicyStage, config: SupervisorConfig) -> Headless {
        let mut servo = ServoStage::new(config, frame_period(), Stamp::ZERO);
        servo.command(&Command::Start, Stamp::ZERO).unwrap();
        Headless {
            rig,
            stage,
            servo,
            frame: 0,
            seq: 0,
        }
    }

    pub fn now(&self) -> Stamp {
        Stamp(self.frame * u64::try_from(frame_period().as_nanos()).unwrap())
    }

    pub fn deadman(&mut self, position: DeadmanPosition) {
        self.seq += 1;
        let now = self.now();
        self.servo
            .command(
                &Command::Deadman {
                    seq: self.seq,
                    position,
                },
                now,
            )
            .unwrap();
    }

    pub fn approve(&mut self) {
        let now = self.now();
        let approval_id = self.servo.supervisor().next_approval_id();
        self.servo
            .command(
                &Command::Approve {
                    by: Role::Operator,
                    approval_id,
                },
                now,
            )
            .unwrap();
    }

    /// One frame: capture, policy step, servo cycle; a heartbeat first when `position` is given.
    pub fn cycle(&mut self, position: Option<DeadmanPosition>) -> CycleReport {
        if let Some(p) = position {
            self.deadman(p);
        }
        let now = self.now();
        let frame = self.rig.capture(self.frame, now).unwrap().unwrap();
        let output = self.stage.step(&frame, || now);
        let report = self
            .servo
            .cycle(&mut self.rig, Some(&output), Some(frame.at), now);
        self.frame += 1;
        report
    }

    /// Approved and pressed: the next cycles may move.
    pub fn enter_running(&mut self) {
        self.cycle(Some(DeadmanPosition::Released));
        self.approve();
        self.cycle(Some(DeadmanPosition::Released));
    }

    pub fn joints(&self) -> [f64; 6] {
        self.rig.status().joints
    }
}

/// Writes a tiny MoE-ACT checkpoint (LeRobot layout) with the given action statistics.
pub fn save_tiny_checkpoint(dir: &std::path::Path, mean: [f32; 3], std: [f32; 3]) {
    let config = ModelConfig::preset(Preset::Tiny, Variant::MoeAct);
    let (_, store) = ActModel::init(&config, 3, &Device::Cpu).unwrap();
    let stats = ActionStats {
        mean: mean.to_vec(),
        std: std.to_vec(),
    };
    surgmoe_models::checkpoint::save(dir, &config, &store, &stats).unwrap();
}

/// The emulator with the arm 8 cm through the reference trocar, and that set-up's calibration
/// files as `surgmoe calibrate` prints them.
pub fn emulator_and_calibration(rt: &tokio::runtime::Runtime, dir: &Path) -> (UrSim, Calibration) {
    let setup = RcmSetup::reference();
    let joints = setup.joints_at_depth(0.08).unwrap();
    let sim = rt
        .block_on(UrSim::start(UrSimConfig {
            rtde_bind: SocketAddr::from(([127, 0, 0, 1], 0)),
            secondary_bind: SocketAddr::from(([127, 0, 0, 1], 0)),
            dashboard_bind: SocketAddr::from(([127, 0, 0, 1], 0)),
            initial_joints: joints,
            ..UrSimConfig::default()
        }))
        .unwrap();
    let q = setup.camera.base_from_camera.rotation;
    let t = setup.camera.base_from_camera.translation.vector;
    std::fs::write(
        dir.join("trocar.json"),
        serde_json::json!({"point": [setup.trocar_base.x, setup.trocar_base.y, setup.trocar_base.z], "rms_m": 0.0001, "max_m": 0.0002, "samples": 12}).to_string(),
    )
    .unwrap();
    std::fs::write(
        dir.join("hand_eye.json"),
        serde_json::json!({"translation": [t.x, t.y, t.z], "rotation_xyzw": [q.i, q.j, q.k, q.w], "fre_rms_m": 0.0005, "tre_rms_m": 0.0008, "tre_max_m": 0.001, "pairs": 10}).to_string(),
    )
    .unwrap();
    (sim, Calibration::load(dir).unwrap())
}

pub fn rtde_rig(
    rt: &tokio::runtime::Runtime,
    sim: &UrSim,
    calibration: &Calibration,
    camera: Box<dyn Camera>,
) -> Ur5eRig {
    let arm = rt
        .block_on(RtdeArm::start(
            sim.rtde_addr,
            sim.secondary_addr,
            &ServoParameters::default(),
            Duration::from_secs(5),
        ))
        .unwrap();
    // The first package must have arrived before the rig reads the start pose.
    let started = Instant::now();
    while arm.rtde_state().packages == 0 {
        assert!(started.elapsed() < WAIT, "no RTDE package");
        std::thread::sleep(Duration::from_millis(2));
    }
    Ur5eRig::new(arm, rt.handle().clone(), calibration, camera).unwrap()
}

/// A 12-frame episode written as a LeRobot dataset, to be replayed as the camera.
pub fn replay_dataset(dir: &Path) -> std::path::PathBuf {
    let root = dir.join("replay");
    let mut writer = DatasetWriter::create(&root, 30, "grasp and retract").unwrap();
    let frames: Vec<FrameRecord> = (0..12u8)
        .map(|i| FrameRecord {
            left: image::RgbImage::from_pixel(64, 64, image::Rgb([i * 10, 80, 90])),
            right: image::RgbImage::from_pixel(64, 64, image::Rgb([i * 10, 90, 80])),
            action: [0.0; 4],
            state: [0.0; 4],
            phase: 0,
        })
        .collect();
    writer.add_episode(&frames).unwrap();
    writer.finish().unwrap();
    root
}
