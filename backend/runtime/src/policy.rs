//! The policy stage: the newest stereo frame in, one [`PolicyOutput`] out.
//!
//! Two sources behind one type:
//! - a **checkpoint** (MoE-ACT or the ACT baseline): `Policy::predict` on the frame, ACT's
//!   temporal ensembling over the chunks (dx, dy, dz and the gripper probability, as LeRobot
//!   ensembles the whole action), the gripper threshold with hysteresis, and the gate's phase
//!   probabilities of the current step. The ACT baseline has no gate, so its phase comes from the
//!   gripper/motion labeller run online over its own commands;
//! - the phantom's **scripted expert**, acting on the simulated state that the frame carries:
//!   the reference, and the demo's policy until a trained checkpoint ships.
//!
//! The stage only proposes. Whether a proposal moves the arm is the supervisor's decision; a
//! policy error (NaN, wrong image size, a failed forward pass) becomes an output with
//! `ok == false`, which the supervisor turns into a fault.

use std::path::{Path, PathBuf};
use std::time::Instant;

use nalgebra::Vector3;
use surgmoe_models::ensemble::TemporalEnsembler;
use surgmoe_models::policy::Policy;
use surgmoe_shared::{NUM_PHASES, Phase};
use surgmoe_sim::expert::{Expert, ExpertParams};

use crate::clock::Stamp;
use crate::frame::Frame;

/// Longest chunk the fixed-size output carries (the `paper` preset's k).
pub const MAX_CHUNK: usize = 100;

/// ACT's temporal ensembling coefficient (w_i = exp(-c i), oldest prediction first).
pub const ENSEMBLE_COEFF: f64 = 0.01;

/// The coefficients [`PolicyStage::set_ensemble_coeff`] accepts: beyond ±1 one end of a 30-step
/// chunk outweighs the other by more than e^29, the same as using one prediction alone.
pub const ENSEMBLE_COEFF_RANGE: std::ops::RangeInclusive<f64> = -1.0..=1.0;

/// Gripper hysteresis: close above `close_above`, open below `open_below`, else keep.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GripperHysteresis {
    pub close_above: f32,
    pub open_below: f32,
    closed: bool,
}

impl GripperHysteresis {
    pub const fn new(close_above: f32, open_below: f32) -> GripperHysteresis {
        GripperHysteresis {
            close_above,
            open_below,
            closed: false,
        }
    }

    /// The command for this probability; a non-finite one keeps the last command.
    pub fn update(&mut self, probability: f32) -> bool {
        if probability > self.close_above {
            self.closed = true;
        } else if probability < self.open_below {
            self.closed = false;
        }
        self.closed
    }
}

impl Default for GripperHysteresis {
    fn default() -> Self {
        GripperHysteresis::new(0.6, 0.4)
    }
}

/// The paper's gripper/motion labeller, online and causal: the phase of the ACT baseline, which
/// has no gate (the offline version is `surgmoe_sim::labels`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MotionLabeller {
    /// Commanded tip step above which the tip is moving, m per policy step.
    pub moving_m: f64,
    /// Consecutive steps needed to change the moving state.
    pub debounce: u32,
    moving: bool,
    run: u32,
    started: bool,
    retracted: bool,
    was_closed: bool,
}

impl MotionLabeller {
    pub const fn new(moving_m: f64, debounce: u32) -> MotionLabeller {
        MotionLabeller {
            moving_m,
            debounce,
            moving: false,
            run: 0,
            started: false,
            retracted: false,
            was_closed: false,
        }
    }

    pub fn update(&mut self, step_m: f64, closed: bool) -> Phase {
        if closed && !self.was_closed {
            // The approach's motion ends at the grasp: without this, the debounce would carry
            // it into the first closed frames and label them Retract (the offline labeller dates
            // changes back instead, which a causal one cannot).
            self.moving = false;
            self.run = 0;
        }
        self.was_closed = closed;
        let candidate = step_m > self.moving_m;
        if candidate == self.moving {
            self.run = 0;
        } else {
            self.run += 1;
            if self.run >= self.debounce.max(1) {
                self.moving = candidate;
                self.run = 0;
            }
        }
        if !closed {
            self.started |= self.moving;
            if self.started {
                Phase::ApproachGrasp
            } else {
                Phase::Idle
            }
        } else if self.moving {
            self.retracted = true;
            Phase::Retract
        } else if self.retracted {
            Phase::MaintainTension
        } else {
            Phase::Hold
        }
    }
}

impl Default for MotionLabeller {
    fn default() -> Self {
        // The offline labeller's threshold (0.4 mm per 30 Hz frame) and debounce.
        MotionLabeller::new(0.0004, 3)
    }
}

/// A predicted chunk in a fixed-size buffer (cross-thread messages stay `Copy`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ChunkBuf {
    pub len: usize,
    /// Per-step tip deltas in the camera frame, m.
    pub deltas_m: [[f32; 3]; MAX_CHUNK],
    pub gripper_prob: [f32; MAX_CHUNK],
    /// Per-step phase distributions: the MoE gate's rows; for a model without a gate (ACT) and
    /// for the expert, the phase the supervisor sees, one-hot, on every step.
    pub phase_probs: [[f32; NUM_PHASES]; MAX_CHUNK],
}

impl ChunkBuf {
    pub const EMPTY: ChunkBuf = ChunkBuf {
        len: 0,
        deltas_m: [[0.0; 3]; MAX_CHUNK],
        gripper_prob: [0.0; MAX_CHUNK],
        phase_probs: [[0.0; NUM_PHASES]; MAX_CHUNK],
    };

    pub fn deltas(&self) -> &[[f32; 3]] {
        &self.deltas_m[..self.len]
    }

    pub fn gripper(&self) -> &[f32] {
        &self.gripper_prob[..self.len]
    }

    pub fn phases(&self) -> &[[f32; NUM_PHASES]] {
        &self.phase_probs[..self.len]
    }
}

/// One output of the policy stage.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PolicyOutput {
    /// The frame it was computed from, and when that frame was captured.
    pub frame_index: u64,
    pub frame_at: Stamp,
    /// When the output was ready.
    pub at: Stamp,
    /// False when the policy failed or produced a non-finite value: the supervisor faults.
    pub ok: bool,
    /// The action for now (ensembled), camera frame, m per policy step.
    pub delta_camera_m: [f64; 3],
    /// Gripper command after hysteresis, and the probability it came from.
    pub close: bool,
    pub gripper_prob: f32,
    /// The gate's phase probabilities for the current step (MoE-ACT; one-hot for the expert).
    pub phase_probs: Option<[f32; NUM_PHASES]>,
    /// The phase the supervisor's gates see.
    pub phase: Option<Phase>,
    /// The raw chunk predicted from this frame (for the predicted trajectory on the console).
    pub chunk: ChunkBuf,
    pub latency_ms: f32,
}

impl PolicyOutput {
    /// The output of a failed step: nothing to execute, and a fault for the supervisor.
    pub fn failed(frame: &Frame, at: Stamp) -> PolicyOutput {
        PolicyOutput {
            frame_index: frame.index,
            frame_at: frame.at,
            at,
            ok: false,
            delta_camera_m: [0.0; 3],
            close: false,
            gripper_prob: f32::NAN,
            phase_probs: None,
            phase: None,
            chunk: ChunkBuf::EMPTY,
            latency_ms: 0.0,
        }
    }

    /// Length of the proposed tip step, m (NaN stays NaN, so the limit check refuses it).
    pub fn step_m(&self) -> f64 {
        Vector3::from(self.delta_camera_m).norm()
    }
}

/// Where the policy comes from.
#[derive(Debug, Clone, PartialEq)]
pub enum PolicySource {
    Checkpoint(PathBuf),
    Expert,
}

impl PolicySource {
    /// `expert` or a checkpoint directory.
    pub fn parse(text: &str) -> PolicySource {
        if text == "expert" {
            PolicySource::Expert
        } else {
            PolicySource::Checkpoint(PathBuf::from(text))
        }
    }

    pub fn name(&self) -> String {
        match self {
            PolicySource::Expert => "expert".to_owned(),
            PolicySource::Checkpoint(path) => path.display().to_string(),
        }
    }
}

/// Why a policy could not be set up.
#[derive(Debug, thiserror::Error)]
pub enum PolicyError {
    #[error("cannot load the checkpoint {path}: {source}")]
    Load {
        path: PathBuf,
        source: surgmoe_models::ModelError,
    },
    #[error("the checkpoint's chunk size {chunk} exceeds the runtime's maximum {max}")]
    ChunkTooLong { chunk: usize, max: usize },
    #[error("the scripted expert needs the phantom's state; this rig has none (use a checkpoint)")]
    ExpertNeedsPhantom,
    #[error("the temporal ensembling coefficient {0} is not within [-1, 1]")]
    EnsembleCoeff(f64),
}

/// A learned policy with its ensembling state.
#[derive(Debug)]
pub struct CheckpointPolicy {
    policy: Policy,
    ensembler: TemporalEnsembler,
    gripper: GripperHysteresis,
    labeller: MotionLabeller,
    name: String,
}

/// The policy stage.
#[derive(Debug)]
pub enum PolicyStage {
    Checkpoint(Box<CheckpointPolicy>),
    Expert(Box<Expert>),
}

impl PolicyStage {
    /// Loads a checkpoint, or makes the expert seeded like the episode (`seed`).
    pub fn new(source: &PolicySource, seed: u64) -> Result<PolicyStage, PolicyError> {
        match source {
            PolicySource::Expert => Ok(PolicyStage::expert(ExpertParams::default(), seed)),
            PolicySource::Checkpoint(path) => {
                let policy = Policy::load(path).map_err(|source| PolicyError::Load {
                    path: path.clone(),
                    source,
                })?;
                PolicyStage::from_policy(policy, &path.display().to_string())
            }
        }
    }

    pub fn expert(params: ExpertParams, seed: u64) -> PolicyStage {
        PolicyStage::Expert(Box::new(Expert::new(params, seed)))
    }

    pub fn from_policy(policy: Policy, name: &str) -> Result<PolicyStage, PolicyError> {
        let chunk = policy.config().chunk_size;
        if chunk > MAX_CHUNK {
            return Err(PolicyError::ChunkTooLong {
                chunk,
                max: MAX_CHUNK,
            });
        }
        let ensembler =
            TemporalEnsembler::new(ENSEMBLE_COEFF, chunk).map_err(|source| PolicyError::Load {
                path: PathBuf::from(name),
                source,
            })?;
        Ok(PolicyStage::Checkpoint(Box::new(CheckpointPolicy {
            policy,
            ensembler,
            gripper: GripperHysteresis::default(),
            labeller: MotionLabeller::default(),
            name: name.to_owned(),
        })))
    }

    /// Sets the temporal ensembling coefficient (default [`ENSEMBLE_COEFF`]; negative weighs the
    /// newest predictions more) and forgets the running ensemble. The expert has none to set.
    pub fn set_ensemble_coeff(&mut self, coeff: f64) -> Result<(), PolicyError> {
        if !ENSEMBLE_COEFF_RANGE.contains(&coeff) {
            return Err(PolicyError::EnsembleCoeff(coeff));
        }
        if let PolicyStage::Checkpoint(c) = self {
            let chunk = c.policy.config().chunk_size;
            c.ensembler =
                TemporalEnsembler::new(coeff, chunk).map_err(|source| PolicyError::Load {
                    path: PathBuf::from(&c.name),
                    source,
                })?;
        }
        Ok(())
    }

    /// Per-eye image size the policy needs, (width, height); `None` for the expert (no images).
    pub fn image_size(&self) -> Option<(u32, u32)> {
        match self {
            PolicyStage::Checkpoint(c) => {
                let config = c.policy.config();
                Some((config.image_width as u32, config.image_height as u32))
            }
            PolicyStage::Expert(_) => None,
        }
    }

    /// "expert", or the checkpoint's variant ("moe_act", "act").
    pub fn kind(&self) -> &'static str {
        match self {
            PolicyStage::Checkpoint(c) => c.policy.config().variant.name(),
            PolicyStage::Expert(_) => "expert",
        }
    }

    pub fn name(&self) -> &str {
        match self {
            PolicyStage::Checkpoint(c) => &c.name,
            PolicyStage::Expert(_) => "expert",
        }
    }

    /// The phantom's expert has finished its demonstration (never true for a checkpoint).
    pub fn done(&self) -> bool {
        match self {
            PolicyStage::Checkpoint(_) => false,
            PolicyStage::Expert(expert) => expert.done(),
        }
    }

    /// The phantom's expert has given up (it lost the grasp or timed out retracting).
    pub fn gave_up(&self) -> bool {
        match self {
            PolicyStage::Checkpoint(_) => false,
            PolicyStage::Expert(expert) => expert.failure.is_some(),
        }
    }

    /// Forgets the running ensemble (a new roll-out).
    pub fn reset(&mut self) {
        if let PolicyStage::Checkpoint(c) = self {
            c.ensembler.reset();
            c.gripper = GripperHysteresis::default();
            c.labeller = MotionLabeller::default();
        }
    }

    /// One step on `frame`; `ready_at` stamps the output (the caller's clock).
    pub fn step(&mut self, frame: &Frame, ready_at: impl FnOnce() -> Stamp) -> PolicyOutput {
        match self {
            PolicyStage::Checkpoint(c) => c.step(frame, ready_at),
            PolicyStage::Expert(expert) => {
                let Some(world) = frame.world.as_deref() else {
                    return PolicyOutput::failed(frame, ready_at());
                };
                let started = Instant::now();
                let step = expert.act(world);
                let d = step.executed.delta_camera;
                let mut probs = [0.0; NUM_PHASES];
                probs[usize::from(step.phase.id())] = 1.0;
                let mut chunk = ChunkBuf::EMPTY;
                chunk.len = 1;
                chunk.deltas_m[0] = [d.x as f32, d.y as f32, d.z as f32];
                chunk.gripper_prob[0] = f32::from(u8::from(step.executed.close));
                chunk.phase_probs[0] = probs;
                PolicyOutput {
                    frame_index: frame.index,
                    frame_at: frame.at,
                    ok: true,
                    delta_camera_m: [d.x, d.y, d.z],
                    close: step.executed.close,
                    gripper_prob: chunk.gripper_prob[0],
                    phase_probs: Some(probs),
                    phase: Some(step.phase),
                    chunk,
                    latency_ms: started.elapsed().as_secs_f32() * 1e3,
                    at: ready_at(),
                }
            }
        }
    }
}

impl CheckpointPolicy {
    fn step(&mut self, frame: &Frame, ready_at: impl FnOnce() -> Stamp) -> PolicyOutput {
        let (Some(left), Some(right)) = (&frame.left, &frame.right) else {
            return PolicyOutput::failed(frame, ready_at());
        };
        let prediction = match self.policy.predict(left, right) {
            Ok(p) => p,
            Err(error) => {
                tracing::warn!(%error, frame = frame.index, "policy step failed");
                return PolicyOutput::failed(frame, ready_at());
            }
        };
        let rows: Vec<Vec<f32>> = prediction
            .actions
            .iter()
            .zip(&prediction.gripper)
            .map(|(a, g)| vec![a[0], a[1], a[2], *g])
            .collect();
        let now = match self.ensembler.update(&rows) {
            Ok(now) => now,
            Err(error) => {
                tracing::warn!(%error, frame = frame.index, "ensembling refused the chunk");
                return PolicyOutput::failed(frame, ready_at());
            }
        };
        let delta = [f64::from(now[0]), f64::from(now[1]), f64::from(now[2])];
        let close = self.gripper.update(now[3]);
        let phase_probs = prediction
            .phases
            .as_ref()
            .and_then(|rows| rows.first().copied());
        let phase = match &phase_probs {
            Some(probs) => Phase::argmax(probs),
            None => Some(self.labeller.update(Vector3::from(delta).norm(), close)),
        };
        let mut chunk = ChunkBuf::EMPTY;
        chunk.len = prediction.actions.len().min(MAX_CHUNK);
        for (i, (a, g)) in prediction
            .actions
            .iter()
            .zip(&prediction.gripper)
            .take(MAX_CHUNK)
            .enumerate()
        {
            chunk.deltas_m[i] = *a;
            chunk.gripper_prob[i] = *g;
            chunk.phase_probs[i] = match (&prediction.phases, phase) {
                (Some(rows), _) => rows.get(i).copied().unwrap_or([0.0; NUM_PHASES]),
                (None, Some(phase)) => one_hot(phase),
                (None, None) => [0.0; NUM_PHASES],
            };
        }
        PolicyOutput {
            frame_index: frame.index,
            frame_at: frame.at,
            ok: delta.iter().all(|v| v.is_finite()) && now[3].is_finite(),
            delta_camera_m: delta,
            close,
            gripper_prob: now[3],
            phase_probs,
            phase,
            chunk,
            latency_ms: prediction.latency_ms as f32,
            at: ready_at(),
        }
    }
}

fn one_hot(phase: Phase) -> [f32; NUM_PHASES] {
    let mut probs = [0.0; NUM_PHASES];
    probs[usize::from(phase.id())] = 1.0;
    probs
}

/// Checks that `path` looks like a checkpoint directory before anything heavier runs.
pub fn checkpoint_exists(path: &Path) -> bool {
    path.join("config.json").is_file() && path.join("model.safetensors").is_file()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gripper_hysteresis_keeps_its_command_between_the_thresholds() {
        let mut g = GripperHysteresis::default();
        assert!(!g.update(0.55), "starts open; 0.55 is not enough to close");
        assert!(g.update(0.7));
        assert!(g.update(0.45), "stays closed above the open threshold");
        assert!(g.update(f32::NAN), "NaN keeps the last command");
        assert!(!g.update(0.3));
        assert!(!g.update(0.59));
    }

    #[test]
    fn the_online_labeller_follows_the_task_order() {
        let mut l = MotionLabeller::default();
        let mut phases = Vec::new();
        let script: &[(f64, bool, usize)] = &[
            (0.0, false, 5),
            (0.001, false, 10),
            (0.0, true, 10),
            (0.0008, true, 10),
            (0.0, true, 10),
        ];
        for &(step, closed, n) in script {
            for _ in 0..n {
                phases.push(l.update(step, closed));
            }
        }
        assert_eq!(phases[0], Phase::Idle);
        assert_eq!(phases[14], Phase::ApproachGrasp);
        assert_eq!(phases[24], Phase::Hold);
        assert_eq!(phases[34], Phase::Retract);
        assert_eq!(phases[44], Phase::MaintainTension);
        // A single-step blip does not count as motion.
        let mut l = MotionLabeller::default();
        l.update(0.0, true);
        assert_eq!(l.update(0.002, true), Phase::Hold);
        assert_eq!(l.update(0.0, true), Phase::Hold);
    }
}
