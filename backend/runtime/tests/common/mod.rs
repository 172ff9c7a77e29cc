//! Shared set-up of the runtime's tests: real tiny checkpoints, the phantom rig, and a headless
//! driver of the real policy and servo stages.
#![allow(
    dead_code,
    reason = "each test binary uses its own part of the helpers"
)]
#![allow(clippy::unwrap_used, reason = "test set-up fails the test")]

use candle_core::Device;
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
    let config = ModelConfig::preset(Preset::Tiny, Variant::MoeAct);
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
        self.servo
            .command(&Command::Approve { by: Role::Operator }, now)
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
