//! `surgmoe eval`: the paper's evaluation protocol, run headless through the real loop.
//!
//! Trial `t` of a condition is the phantom episode `EpisodeSpec::evaluation(condition, t, seed)`:
//! trial mod 20 picks the (start, grasp) combination exactly as `surgmoe sim expert` does, and
//! the episode depends only on (condition, seed, t). So two policies evaluated with one seed see
//! identical episodes (paired trials), and the first trials of a long run equal a short run.
//!
//! Each trial runs the policy stage and the servo stage in simulated time on one thread, with an
//! auto-approving supervisor and a virtual deadman ([`VirtualOperator`]): the code path of a live
//! roll-out, minus the threads. Results go to `DIR/trials.jsonl`, one line appended as each trial
//! finishes, so an interrupted run resumes where it stopped; `DIR/summary.json` and
//! `DIR/summary.md` are computed from the trial lines alone (no timings), so a resumed run, a
//! merge of shards and one uninterrupted run give byte-identical summaries.

use std::collections::BTreeMap;
use std::fs::{self, File, OpenOptions};
use std::io::{BufRead as _, BufReader, Read as _, Write as _};
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::time::Instant;

use serde::{Deserialize, Serialize};
use surgmoe_shared::Phase;
use surgmoe_shared::rest::RolloutState;
use surgmoe_sim::expert::ExpertParams;
use surgmoe_sim::render::Renderer;
use surgmoe_sim::scene::{Condition, EpisodeSpec, ID_COMBINATIONS};
use surgmoe_sim::success::{MAINTAIN_WINDOW_S, Success, SuccessMonitor};
use surgmoe_sim::truth::TruePhase;

use crate::clock::Stamp;
use crate::engine::{ServoStage, VirtualOperator};
use crate::frame::Frame;
use crate::phantom::{PhantomRig, frame_period};
use crate::policy::{ENSEMBLE_COEFF, PolicyError, PolicyOutput, PolicySource, PolicyStage};
use crate::rig::{Rig as _, RigError, RigStatus};
use crate::stats::{fisher_exact, holm, mcnemar_exact, wilson95};
use crate::supervisor::{Cause, Command, GateTrigger, State, SupervisorConfig};

/// A trial that has not finished after this long has failed, seconds of simulated time.
pub const MAX_TRIAL_S: f64 = 30.0;

/// The sub-tasks, in order, with their JSON keys.
pub const SUBTASKS: [&str; 5] = [
    "reaching",
    "grasping",
    "retracting",
    "maintaining",
    "end_to_end",
];

#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    #[error(transparent)]
    Policy(#[from] PolicyError),
    #[error("trial {trial}: {source}")]
    Rig { trial: usize, source: RigError },
    #[error("cannot create the renderer: {0}")]
    Renderer(#[from] surgmoe_sim::render::RenderError),
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path} line {line}: {reason}")]
    Corrupt {
        path: PathBuf,
        line: usize,
        reason: String,
    },
    #[error(
        "{dir} holds another evaluation ({existing}); use a new --out directory or the same policy, condition, seed and shard"
    )]
    DifferentRun { dir: PathBuf, existing: String },
    #[error("--shard {given:?} is not i/n with 0 <= i < n")]
    BadShard { given: String },
    #[error("cannot merge: {0}")]
    Merge(String),
    #[error("--trials must be at least 1")]
    NoTrials,
    #[error("cannot verify {dir}: {reason}")]
    Verify { dir: PathBuf, reason: String },
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> EvalError + '_ {
    move |source| EvalError::Io {
        path: path.to_owned(),
        source,
    }
}

/// Shard `index` of `count`: trials t with t mod count == index.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Shard {
    pub index: usize,
    pub count: usize,
}

impl Shard {
    pub const WHOLE: Shard = Shard { index: 0, count: 1 };

    pub fn parse(text: &str) -> Result<Shard, EvalError> {
        let bad = || EvalError::BadShard {
            given: text.to_owned(),
        };
        let (i, n) = text.split_once('/').ok_or_else(bad)?;
        let index: usize = i.trim().parse().map_err(|_| bad())?;
        let count: usize = n.trim().parse().map_err(|_| bad())?;
        if count == 0 || index >= count {
            return Err(bad());
        }
        Ok(Shard { index, count })
    }

    pub fn contains(self, trial: usize) -> bool {
        trial % self.count == self.index
    }
}

/// What identifies an evaluation run (`DIR/run.json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunSpec {
    pub policy: String,
    /// FNV-1a of the checkpoint's config and weights ("expert" for the expert).
    pub policy_digest: String,
    pub condition: String,
    pub seed: u64,
    pub trials: usize,
    pub shard: Shard,
    #[serde(deserialize_with = "recorded_supervisor")]
    pub supervisor: SupervisorConfig,
    /// The temporal ensembling coefficient (runs recorded before it was an option used the
    /// default).
    #[serde(default = "default_ensemble_coeff")]
    pub ensemble_coeff: f64,
}

/// A run's supervisor as it was recorded: runs recorded before the measured Retract gate have no
/// `measured_retract_m` and ran with the policy's estimate alone (a missing field elsewhere takes
/// the current default, as a config file's does).
fn recorded_supervisor<'de, D: serde::Deserializer<'de>>(
    deserializer: D,
) -> Result<SupervisorConfig, D::Error> {
    let mut value = serde_json::Value::deserialize(deserializer)?;
    if let Some(fields) = value.as_object_mut() {
        fields
            .entry("measured_retract_m")
            .or_insert(serde_json::Value::Null);
    }
    serde_json::from_value(value).map_err(serde::de::Error::custom)
}

fn default_ensemble_coeff() -> f64 {
    ENSEMBLE_COEFF
}

fn is_default_ensemble_coeff(coeff: &f64) -> bool {
    *coeff == ENSEMBLE_COEFF
}

impl RunSpec {
    /// The same policy, condition, seed, supervisor and ensembling: trials of the two are
    /// interchangeable.
    fn same_evaluation(&self, other: &RunSpec) -> bool {
        self.policy_digest == other.policy_digest
            && self.condition == other.condition
            && self.seed == other.seed
            && self.supervisor == other.supervisor
            && self.ensemble_coeff == other.ensemble_coeff
    }

    /// The same evaluation and shard: a resume may append to it.
    fn same_run(&self, other: &RunSpec) -> bool {
        self.same_evaluation(other) && self.shard == other.shard
    }

    fn describe(&self) -> String {
        format!(
            "policy {} ({}), condition {}, seed {}, shard {}/{}, ensembling coefficient {}",
            self.policy,
            self.policy_digest,
            self.condition,
            self.seed,
            self.shard.index,
            self.shard.count,
            self.ensemble_coeff
        )
    }
}

/// Seconds of simulated time to each sub-task, where reached.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct StageTimes {
    pub reaching: Option<f64>,
    pub grasping: Option<f64>,
    pub retracting: Option<f64>,
    pub maintaining: Option<f64>,
}

/// A phase gate that fired in a trial: which phase, what showed it, when, and the true phase then.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GateFiring {
    pub phase: Phase,
    pub trigger: GateTrigger,
    /// The trial's frame (servo cycle) it fired in.
    pub frame: usize,
    pub true_phase: Option<Phase>,
}

/// One finished trial (a line of `trials.jsonl`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrialRecord {
    pub trial: usize,
    pub condition: String,
    pub seed: u64,
    /// The (start, grasp) combination, trial mod 20.
    pub combination: usize,
    pub success: Success,
    pub time_to_s: StageTimes,
    pub frames: usize,
    pub duration_s: f64,
    /// How the roll-out ended: completed, aborted or faulted, and why.
    pub end_state: RolloutState,
    pub end_cause: String,
    pub max_rcm_error_mm: f64,
    pub refusals: u64,
    pub holds: u64,
    pub approvals: u32,
    /// Share of frames whose phase estimate (the gate's argmax, the labeller's for ACT) equals the
    /// true phase.
    pub phase_gate_accuracy: Option<f64>,
    /// Frames by true phase (rows) and estimated phase (columns); absent in runs recorded before
    /// it was kept.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub phase_confusion: Option<[[u32; 5]; 5]>,
    pub policy_steps: u64,
    /// Policy steps per second of wall time (the only wall-clock figure; not in the summary).
    pub inference_hz: f64,
    /// Why the rig refused the last refused move (RCM limit or arm), for failure analysis.
    #[serde(default)]
    pub last_refusal: Option<String>,
    /// Every phase gate that fired, in order; absent in runs recorded before it was kept.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub phase_gates: Option<Vec<GateFiring>>,
    /// The farthest the tip got from where the jaws took hold, while holding, mm (the measured
    /// Retract trigger's quantity); absent in runs recorded before it was kept.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_withdrawal_mm: Option<f64>,
}

/// One cycle of a trial, as `surgmoe eval record` keeps it: the frame the policy saw, what it
/// answered, the rig after the cycle, and the roll-out's state.
#[derive(Debug)]
pub struct TrialFrame<'a> {
    pub frame: &'a Frame,
    pub output: &'a PolicyOutput,
    pub status: RigStatus,
    pub rollout_state: RolloutState,
    /// Supervisor events this cycle (0 or 1).
    pub events: u32,
    /// The camera's left eye (`None` without images), to draw the chunk over the picture.
    pub left_eye: Option<crate::rig::LeftEye>,
}

/// Everything a worker reuses between trials.
#[derive(Debug)]
pub struct TrialRunner {
    stage: PolicyStage,
    source: PolicySource,
    renderer: Option<Renderer>,
    supervisor: SupervisorConfig,
}

impl TrialRunner {
    pub fn new(
        source: &PolicySource,
        supervisor: SupervisorConfig,
    ) -> Result<TrialRunner, EvalError> {
        let stage = PolicyStage::new(source, 0)?;
        let renderer = match stage.image_size() {
            Some((w, h)) => Some(Renderer::new(w, h)?),
            None => None,
        };
        Ok(TrialRunner {
            stage,
            source: source.clone(),
            renderer,
            supervisor,
        })
    }

    /// The runner with temporal ensembling coefficient `coeff` instead of [`ENSEMBLE_COEFF`].
    pub fn with_ensemble_coeff(mut self, coeff: f64) -> Result<TrialRunner, EvalError> {
        self.stage.set_ensemble_coeff(coeff)?;
        Ok(self)
    }

    /// Runs trial `trial` of `condition` with `seed`.
    pub fn run(
        &mut self,
        condition: Condition,
        seed: u64,
        trial: usize,
    ) -> Result<TrialRecord, EvalError> {
        self.run_observed(condition, seed, trial, &mut |_| {})
    }

    /// [`TrialRunner::run`], showing `observe` every cycle (the trial is the same either way).
    pub fn run_observed(
        &mut self,
        condition: Condition,
        seed: u64,
        trial: usize,
        observe: &mut dyn FnMut(&TrialFrame<'_>),
    ) -> Result<TrialRecord, EvalError> {
        let spec = EpisodeSpec::evaluation(condition, trial, seed);
        let expert_seed = spec.seed;
        if self.source == PolicySource::Expert {
            // Seeded as `surgmoe sim expert` seeds it, so the two agree trial by trial.
            self.stage = PolicyStage::expert(ExpertParams::default(), expert_seed);
        } else {
            self.stage.reset();
        }
        let share_world = self.source == PolicySource::Expert;
        let mut rig = PhantomRig::new(spec, self.renderer.take(), share_world)
            .map_err(|source| EvalError::Rig { trial, source })?;
        let result = self.episode(&mut rig, condition, seed, trial, observe);
        self.renderer = rig.into_renderer();
        result
    }

    fn episode(
        &mut self,
        rig: &mut PhantomRig,
        condition: Condition,
        seed: u64,
        trial: usize,
        observe: &mut dyn FnMut(&TrialFrame<'_>),
    ) -> Result<TrialRecord, EvalError> {
        let period = frame_period();
        let dt = period.as_secs_f64();
        let maintain_s = ExpertParams::default().maintain_s;
        let mut servo = ServoStage::new(self.supervisor, period, Stamp::ZERO);
        let mut operator = VirtualOperator::default();
        let mut monitor = SuccessMonitor::new();
        let mut truth = TruePhase::new(ExpertParams::default());
        let mut times = StageTimes::default();
        let (mut agree, mut estimated) = (0usize, 0usize);
        let mut confusion = [[0u32; 5]; 5];
        let mut policy_wall_s = 0.0;
        let max_frames = (MAX_TRIAL_S / dt) as usize;
        // Starting a fresh roll-out cannot be refused.
        let _ = servo.command(&Command::Start, Stamp::ZERO);
        let mut frames = 0;
        let mut end_cause = "time_limit".to_owned();
        let mut last_refusal = None;
        let mut phase_gates = Vec::new();
        let mut max_withdrawal_m = 0.0f64;
        while frames < max_frames {
            let now = Stamp::from_secs_f64(frames as f64 * dt);
            operator.act(&mut servo, now);
            let true_phase = rig.world().map(|w| truth.observe(w));
            let frame = rig
                .capture(frames as u64, now)
                .map_err(|source| EvalError::Rig { trial, source })?
                .ok_or_else(|| EvalError::Rig {
                    trial,
                    source: RigError::Camera("the phantom gave no frame".into()),
                })?;
            let started = Instant::now();
            let output = self.stage.step(&frame, || now);
            policy_wall_s += started.elapsed().as_secs_f64();
            if let (Some(estimate), Some(true_phase)) = (output.phase, true_phase) {
                estimated += 1;
                agree += usize::from(estimate == true_phase);
                confusion[usize::from(true_phase.id())][usize::from(estimate.id())] += 1;
            } else if true_phase.is_some() {
                estimated += 1;
            }
            let report = servo.cycle(rig, Some(&output), Some(frame.at), now);
            max_withdrawal_m = max_withdrawal_m.max(servo.supervisor().withdrawal_m());
            if let Some(Cause::PhaseGate { phase, trigger }) =
                report.decision.event.as_ref().map(|e| &e.cause)
            {
                phase_gates.push(GateFiring {
                    phase: *phase,
                    trigger: *trigger,
                    frame: frames,
                    true_phase,
                });
            }
            observe(&TrialFrame {
                frame: &frame,
                output: &output,
                status: rig.status(),
                rollout_state: servo.state().rollout_state(),
                events: u32::from(report.decision.event.is_some()),
                left_eye: rig.left_eye(),
            });
            if let Some(refusal) = &report.refused {
                last_refusal = Some(refusal.to_string());
            } else if report
                .decision
                .event
                .as_ref()
                .is_some_and(|e| matches!(e.cause, Cause::CommandRefused { .. }))
            {
                last_refusal = Some(format!(
                    "the policy's step of {:.2} mm is over the {:.2} mm limit",
                    output.step_m() * 1e3,
                    self.supervisor.max_policy_step_m * 1e3
                ));
            }
            frames += 1;
            let Some(world) = rig.world() else { break };
            monitor.observe(world);
            let t = frames as f64 * dt;
            let so_far = monitor.verdict(dt);
            let mark = |slot: &mut Option<f64>, reached: bool| {
                if reached && slot.is_none() {
                    *slot = Some(t);
                }
            };
            mark(&mut times.reaching, so_far.reaching);
            mark(&mut times.grasping, so_far.grasping);
            mark(&mut times.retracting, so_far.retracting);
            mark(
                &mut times.maintaining,
                monitor.maintained_s(dt) >= MAINTAIN_WINDOW_S - 1e-9 && so_far.retracting,
            );
            if servo.state().is_terminal() {
                end_cause = match servo.state() {
                    State::Faulted { fault, .. } => fault.code().to_owned(),
                    State::Aborted { .. } => "aborted".to_owned(),
                    _ => "completed".to_owned(),
                };
                break;
            }
            if self.stage.gave_up() {
                end_cause = "expert_gave_up".to_owned();
                break;
            }
            if self.stage.done() || monitor.maintained_s(dt) >= maintain_s - 1e-9 {
                end_cause = "finished".to_owned();
                break;
            }
        }
        if !servo.state().is_terminal() {
            let now = Stamp::from_secs_f64(frames as f64 * dt);
            let _ = servo.command(
                &Command::Stop {
                    reason: end_cause.clone(),
                },
                now,
            );
        }
        let mut success = monitor.verdict(dt);
        let completed = servo.state().rollout_state() == RolloutState::Completed;
        // A roll-out that faulted or was aborted has not maintained anything for the surgeon.
        success.maintaining &= completed;
        success.end_to_end &= completed;
        let stats = servo.stats();
        let policy_steps = frames as u64;
        Ok(TrialRecord {
            trial,
            condition: condition.name().to_owned(),
            seed,
            combination: trial % ID_COMBINATIONS,
            success,
            time_to_s: times,
            frames,
            duration_s: frames as f64 * dt,
            end_state: servo.state().rollout_state(),
            end_cause,
            max_rcm_error_mm: stats.max_rcm_error_m * 1e3,
            refusals: stats.refusals,
            holds: stats.hold_events,
            approvals: operator.approvals,
            phase_gate_accuracy: (estimated > 0).then(|| agree as f64 / estimated as f64),
            phase_confusion: confusion
                .iter()
                .flatten()
                .any(|&n| n > 0)
                .then_some(confusion),
            policy_steps,
            inference_hz: if policy_wall_s > 0.0 {
                policy_steps as f64 / policy_wall_s
            } else {
                0.0
            },
            last_refusal,
            phase_gates: Some(phase_gates),
            max_withdrawal_mm: Some(max_withdrawal_m * 1e3),
        })
    }
}

/// FNV-1a 64 over the bytes of a checkpoint's config and weights.
pub fn policy_digest(source: &PolicySource) -> Result<String, EvalError> {
    let PolicySource::Checkpoint(dir) = source else {
        return Ok("expert".to_owned());
    };
    let mut hash: u64 = 0xcbf2_9ce4_8422_2325;
    for name in ["config.json", "model.safetensors"] {
        let path = dir.join(name);
        let mut file = File::open(&path).map_err(io(&path))?;
        let mut buffer = vec![0u8; 1 << 20];
        loop {
            let n = file.read(&mut buffer).map_err(io(&path))?;
            if n == 0 {
                break;
            }
            for &byte in &buffer[..n] {
                hash ^= u64::from(byte);
                hash = hash.wrapping_mul(0x0000_0100_0000_01b3);
            }
        }
    }
    Ok(format!("fnv1a64:{hash:016x}"))
}

/// Reads `trials.jsonl`; a torn last line (an interrupted write) is dropped, any other bad line is
/// an error naming it.
pub fn read_trials(path: &Path) -> Result<Vec<TrialRecord>, EvalError> {
    let file = match File::open(path) {
        Ok(f) => f,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => return Err(io(path)(e)),
    };
    let lines: Vec<String> = BufReader::new(file)
        .lines()
        .collect::<Result<_, _>>()
        .map_err(io(path))?;
    let mut trials = Vec::with_capacity(lines.len());
    let last = lines.len();
    for (i, line) in lines.iter().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        match serde_json::from_str::<TrialRecord>(line) {
            Ok(t) => trials.push(t),
            Err(_) if i + 1 == last => {
                tracing::warn!(path = %path.display(), "dropping a torn last line");
            }
            Err(e) => {
                return Err(EvalError::Corrupt {
                    path: path.to_owned(),
                    line: i + 1,
                    reason: e.to_string(),
                });
            }
        }
    }
    Ok(trials)
}

fn write_atomically(path: &Path, bytes: &[u8]) -> Result<(), EvalError> {
    let tmp = path.with_extension("tmp");
    fs::write(&tmp, bytes).map_err(io(&tmp))?;
    fs::rename(&tmp, path).map_err(io(path))
}

fn read_run(dir: &Path) -> Result<Option<RunSpec>, EvalError> {
    let path = dir.join("run.json");
    match fs::read_to_string(&path) {
        Ok(text) => serde_json::from_str(&text)
            .map(Some)
            .map_err(|e| EvalError::Corrupt {
                path: path.clone(),
                line: e.line(),
                reason: e.to_string(),
            }),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(e) => Err(io(&path)(e)),
    }
}

/// The options of one `surgmoe eval` run.
#[derive(Debug, Clone)]
pub struct EvalOptions {
    pub policy: PolicySource,
    pub condition: Condition,
    pub trials: usize,
    pub seed: u64,
    pub out: PathBuf,
    pub shard: Shard,
    pub jobs: usize,
    pub supervisor: SupervisorConfig,
    /// Temporal ensembling coefficient ([`ENSEMBLE_COEFF`] unless studying it).
    pub ensemble_coeff: f64,
}

/// Progress of a run, for the caller's progress bar.
#[derive(Debug, Clone, Copy)]
pub struct Progress<'a> {
    pub done: usize,
    pub total: usize,
    pub last: &'a TrialRecord,
}

/// Runs (or resumes) an evaluation and writes its summary. Returns the summary and the trials run
/// now (for throughput figures).
pub fn run_eval(
    options: &EvalOptions,
    mut progress: impl FnMut(Progress<'_>) + Send,
) -> Result<(Summary, usize), EvalError> {
    if options.trials == 0 {
        return Err(EvalError::NoTrials);
    }
    let dir = &options.out;
    fs::create_dir_all(dir).map_err(io(dir))?;
    let spec = RunSpec {
        policy: options.policy.name(),
        policy_digest: policy_digest(&options.policy)?,
        condition: options.condition.name().to_owned(),
        seed: options.seed,
        trials: options.trials,
        shard: options.shard,
        supervisor: options.supervisor,
        ensemble_coeff: options.ensemble_coeff,
    };
    if let Some(existing) = read_run(dir)?
        && !existing.same_run(&spec)
    {
        return Err(EvalError::DifferentRun {
            dir: dir.clone(),
            existing: existing.describe(),
        });
    }
    // One worker's runner is made before run.json is written, so a policy that cannot load or a
    // coefficient out of range leaves the directory as it was.
    let first_runner = Mutex::new(Some(
        TrialRunner::new(&options.policy, options.supervisor)?
            .with_ensemble_coeff(options.ensemble_coeff)?,
    ));
    let run_bytes = serde_json::to_vec_pretty(&spec).unwrap_or_default();
    write_atomically(&dir.join("run.json"), &run_bytes)?;
    let trials_path = dir.join("trials.jsonl");
    let existing = read_trials(&trials_path)?;
    // Rewrite without a torn line, so appends start on a clean line.
    let mut clean = String::new();
    for t in &existing {
        clean.push_str(&serde_json::to_string(t).unwrap_or_default());
        clean.push('\n');
    }
    write_atomically(&trials_path, clean.as_bytes())?;
    let done: std::collections::BTreeSet<usize> = existing.iter().map(|t| t.trial).collect();
    let todo: Vec<usize> = (0..options.trials)
        .filter(|&t| options.shard.contains(t) && !done.contains(&t))
        .collect();
    let total = (0..options.trials)
        .filter(|&t| options.shard.contains(t))
        .count();
    let file = OpenOptions::new()
        .append(true)
        .open(&trials_path)
        .map_err(io(&trials_path))?;
    let shared = Mutex::new((file, done.len(), &mut progress, None::<EvalError>));
    let next = std::sync::atomic::AtomicUsize::new(0);
    let jobs = options.jobs.clamp(1, todo.len().max(1));
    std::thread::scope(|scope| {
        for _ in 0..jobs {
            scope.spawn(|| {
                let made = first_runner.lock().ok().and_then(|mut r| r.take());
                let runner = match made {
                    Some(runner) => Ok(runner),
                    None => TrialRunner::new(&options.policy, options.supervisor)
                        .and_then(|r| r.with_ensemble_coeff(options.ensemble_coeff)),
                };
                let mut runner = match runner {
                    Ok(r) => r,
                    Err(e) => {
                        if let Ok(mut s) = shared.lock() {
                            s.3.get_or_insert(e);
                        }
                        return;
                    }
                };
                loop {
                    let i = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                    let Some(&trial) = todo.get(i) else { break };
                    let result = runner.run(options.condition, options.seed, trial);
                    let Ok(mut s) = shared.lock() else { break };
                    if s.3.is_some() {
                        break;
                    }
                    match result {
                        Ok(record) => {
                            let mut line = serde_json::to_string(&record).unwrap_or_default();
                            line.push('\n');
                            if let Err(e) =
                                s.0.write_all(line.as_bytes()).and_then(|()| s.0.flush())
                            {
                                s.3 = Some(io(&trials_path)(e));
                                break;
                            }
                            s.1 += 1;
                            let done = s.1;
                            (s.2)(Progress {
                                done,
                                total,
                                last: &record,
                            });
                        }
                        Err(e) => {
                            s.3 = Some(e);
                            break;
                        }
                    }
                }
            });
        }
    });
    let (_, _, _, error) = shared
        .into_inner()
        .map_err(|_| EvalError::Merge("a worker panicked".into()))?;
    if let Some(error) = error {
        return Err(error);
    }
    let trials = read_trials(&trials_path)?;
    let summary = Summary::of(&spec, &trials);
    write_summary(dir, &summary)?;
    Ok((summary, todo.len()))
}

/// Successes of one sub-task.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Rate {
    pub successes: usize,
    pub trials: usize,
    pub rate: f64,
    pub wilson95: [f64; 2],
    /// Trials that passed this sub-task and every earlier one (cumulative success), of all.
    pub cumulative: usize,
    pub cumulative_rate: f64,
    /// Trials that passed every earlier sub-task; `cumulative / given_previous` is the
    /// conditional success of this one.
    pub given_previous: usize,
    pub conditional_rate: f64,
    /// Mean simulated time to reach it, over the trials that did, s.
    pub mean_time_s: Option<f64>,
}

/// `summary.json`: per sub-task rates with Wilson 95 % intervals (cumulative: denominator = all
/// trials) and conditional rates.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    pub policy: String,
    pub policy_digest: String,
    pub condition: String,
    pub seed: u64,
    pub trials: usize,
    /// The temporal ensembling coefficient, written only where it is not the default.
    #[serde(
        default = "default_ensemble_coeff",
        skip_serializing_if = "is_default_ensemble_coeff"
    )]
    pub ensemble_coeff: f64,
    pub reaching: Rate,
    pub grasping: Rate,
    pub retracting: Rate,
    pub maintaining: Rate,
    pub end_to_end: Rate,
    /// Mean share of frames whose phase estimate matched the true phase.
    pub phase_gate_accuracy: Option<f64>,
    /// The trials' phase confusion summed (rows: true phase, columns: the estimate), over the
    /// trials that kept one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub phase_confusion: Option<[[u64; 5]; 5]>,
    pub mean_max_rcm_error_mm: f64,
    pub refusals: u64,
    pub holds: u64,
    /// Trials per end cause ("finished", "time_limit", fault codes).
    pub end_causes: BTreeMap<String, usize>,
    /// How often the Retract gate fired, over the trials that kept their gates.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub retract_gate: Option<RetractGateCounts>,
}

/// How often the Retract gate fired in an evaluation, and what made it fire.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct RetractGateCounts {
    /// Trials that kept their gates (runs recorded since the measured gate).
    pub trials: usize,
    /// Trials in which it fired.
    pub fired: usize,
    /// ... first on the policy's estimate.
    pub by_policy_estimate: usize,
    /// ... first on the measured state.
    pub by_measured_state: usize,
    /// Trials that succeeded at retracting.
    pub retracted: usize,
    /// Of those, trials in which the gate fired.
    pub retracted_and_gated: usize,
    /// Trials whose tip withdrew a held grasp farther than the measured trigger (the robot
    /// pulled): the gate must have fired in every one of them.
    #[serde(default)]
    pub withdrew: usize,
    #[serde(default)]
    pub withdrew_and_gated: usize,
}

impl RetractGateCounts {
    /// `bound_m`: the run's own measured trigger (a pull is what that run would have gated).
    fn of(trials: &[&TrialRecord], bound_m: f64) -> Option<RetractGateCounts> {
        let mut counts = RetractGateCounts {
            trials: 0,
            fired: 0,
            by_policy_estimate: 0,
            by_measured_state: 0,
            retracted: 0,
            retracted_and_gated: 0,
            withdrew: 0,
            withdrew_and_gated: 0,
        };
        for t in trials {
            let Some(gates) = &t.phase_gates else {
                continue;
            };
            counts.trials += 1;
            let first = gates.iter().find(|g| g.phase == Phase::Retract);
            counts.fired += usize::from(first.is_some());
            counts.by_policy_estimate +=
                usize::from(first.is_some_and(|g| g.trigger == GateTrigger::PolicyEstimate));
            counts.by_measured_state +=
                usize::from(first.is_some_and(|g| g.trigger == GateTrigger::MeasuredState));
            counts.retracted += usize::from(t.success.retracting);
            counts.retracted_and_gated += usize::from(t.success.retracting && first.is_some());
            let withdrew = t.max_withdrawal_mm.is_some_and(|mm| mm > 1e3 * bound_m);
            counts.withdrew += usize::from(withdrew);
            counts.withdrew_and_gated += usize::from(withdrew && first.is_some());
        }
        (counts.trials > 0).then_some(counts)
    }
}

fn stage_flags(s: &Success) -> [bool; 5] {
    [
        s.reaching,
        s.grasping,
        s.retracting,
        s.maintaining,
        s.end_to_end,
    ]
}

fn stage_time(t: &StageTimes, stage: usize) -> Option<f64> {
    match stage {
        0 => t.reaching,
        1 => t.grasping,
        2 => t.retracting,
        3 => t.maintaining,
        _ => t.maintaining,
    }
}

impl Summary {
    /// The summary of a set of trials (order does not matter; duplicates count once).
    pub fn of(spec: &RunSpec, trials: &[TrialRecord]) -> Summary {
        let mut by_trial: BTreeMap<usize, &TrialRecord> = BTreeMap::new();
        for t in trials {
            by_trial.entry(t.trial).or_insert(t);
        }
        let sorted: Vec<&TrialRecord> = by_trial.into_values().collect();
        let n = sorted.len();
        let rate = |stage: usize| {
            let successes = sorted
                .iter()
                .filter(|t| stage_flags(&t.success)[stage])
                .count();
            // Passed every sub-task up to `last` (end to end is the fifth "sub-task": all four).
            let passed_up_to = |last: usize| {
                sorted
                    .iter()
                    .filter(|t| stage_flags(&t.success)[..=last].iter().all(|&ok| ok))
                    .count()
            };
            let cumulative = passed_up_to(stage);
            let given_previous = stage.checked_sub(1).map_or(n, passed_up_to);
            let times: Vec<f64> = sorted
                .iter()
                .filter(|t| stage_flags(&t.success)[stage])
                .filter_map(|t| stage_time(&t.time_to_s, stage))
                .collect();
            Rate {
                successes,
                trials: n,
                rate: successes as f64 / n.max(1) as f64,
                wilson95: wilson95(successes, n),
                cumulative,
                cumulative_rate: cumulative as f64 / n.max(1) as f64,
                given_previous,
                conditional_rate: cumulative as f64 / given_previous.max(1) as f64,
                mean_time_s: (!times.is_empty())
                    .then(|| times.iter().sum::<f64>() / times.len() as f64),
            }
        };
        let accuracies: Vec<f64> = sorted
            .iter()
            .filter_map(|t| t.phase_gate_accuracy)
            .collect();
        let mut confusion: Option<[[u64; 5]; 5]> = None;
        for matrix in sorted.iter().filter_map(|t| t.phase_confusion) {
            let sum = confusion.get_or_insert([[0; 5]; 5]);
            for (row, counts) in sum.iter_mut().zip(matrix) {
                for (cell, n) in row.iter_mut().zip(counts) {
                    *cell += u64::from(n);
                }
            }
        }
        let mut end_causes = BTreeMap::new();
        for t in &sorted {
            *end_causes.entry(t.end_cause.clone()).or_insert(0) += 1;
        }
        Summary {
            policy: spec.policy.clone(),
            policy_digest: spec.policy_digest.clone(),
            condition: spec.condition.clone(),
            seed: spec.seed,
            trials: n,
            ensemble_coeff: spec.ensemble_coeff,
            reaching: rate(0),
            grasping: rate(1),
            retracting: rate(2),
            maintaining: rate(3),
            end_to_end: rate(4),
            phase_gate_accuracy: (!accuracies.is_empty())
                .then(|| accuracies.iter().sum::<f64>() / accuracies.len() as f64),
            phase_confusion: confusion,
            mean_max_rcm_error_mm: sorted.iter().map(|t| t.max_rcm_error_mm).sum::<f64>()
                / n.max(1) as f64,
            refusals: sorted.iter().map(|t| t.refusals).sum(),
            holds: sorted.iter().map(|t| t.holds).sum(),
            end_causes,
            retract_gate: RetractGateCounts::of(
                &sorted,
                spec.supervisor
                    .measured_retract_m
                    .unwrap_or(SupervisorConfig::DEFAULT_MEASURED_RETRACT_M),
            ),
        }
    }

    pub fn rates(&self) -> [(&'static str, &Rate); 5] {
        [
            ("reaching", &self.reaching),
            ("grasping", &self.grasping),
            ("retracting", &self.retracting),
            ("maintaining", &self.maintaining),
            ("end_to_end", &self.end_to_end),
        ]
    }

    /// The Markdown table of `summary.md`.
    pub fn markdown(&self) -> String {
        let ensembling = if is_default_ensemble_coeff(&self.ensemble_coeff) {
            String::new()
        } else {
            format!(", ensembling coefficient {}", self.ensemble_coeff)
        };
        let mut out = format!(
            "# Evaluation: {} on `{}` (seed {}, {} trials{ensembling})\n\n| sub-task | successes | rate | Wilson 95 % | cumulative | conditional | mean time (s) |\n|---|---:|---:|---|---:|---:|---:|\n",
            self.policy, self.condition, self.seed, self.trials
        );
        for (name, r) in self.rates() {
            out.push_str(&format!(
                "| {name} | {}/{} | {:.1} % | {:.1}–{:.1} % | {}/{} = {:.1} % | {}/{} = {:.1} % | {} |\n",
                r.successes,
                r.trials,
                100.0 * r.rate,
                100.0 * r.wilson95[0],
                100.0 * r.wilson95[1],
                r.cumulative,
                r.trials,
                100.0 * r.cumulative_rate,
                r.cumulative,
                r.given_previous,
                100.0 * r.conditional_rate,
                r.mean_time_s.map_or("–".to_owned(), |t| format!("{t:.2}")),
            ));
        }
        out.push_str(&format!(
            "\nPhase-gate accuracy against the true phase: {}. Mean max RCM error {:.3} mm; {} refusals, {} holds. End causes: {}.\n",
            self.phase_gate_accuracy
                .map_or("n/a".to_owned(), |a| format!("{:.1} %", 100.0 * a)),
            self.mean_max_rcm_error_mm,
            self.refusals,
            self.holds,
            self.end_causes
                .iter()
                .map(|(k, v)| format!("{k} {v}"))
                .collect::<Vec<_>>()
                .join(", ")
        ));
        if let Some(g) = &self.retract_gate {
            out.push_str(&format!(
                "\nRetract gate: fired in {}/{} trials ({} on the policy's estimate, {} on the measured state); in {}/{} of the trials whose tip withdrew a held grasp; in {}/{} of the trials that retracted.\n",
                g.fired,
                g.trials,
                g.by_policy_estimate,
                g.by_measured_state,
                g.withdrew_and_gated,
                g.withdrew,
                g.retracted_and_gated,
                g.retracted
            ));
        }
        out
    }
}

fn write_summary(dir: &Path, summary: &Summary) -> Result<(), EvalError> {
    let mut json = serde_json::to_vec_pretty(summary).unwrap_or_default();
    json.push(b'\n');
    write_atomically(&dir.join("summary.json"), &json)?;
    write_atomically(&dir.join("summary.md"), summary.markdown().as_bytes())
}

/// Combines shard directories (or interrupted partial runs) into `out`: every trial 0..trials must
/// be present exactly once in content; the summary equals that of one uninterrupted run.
pub fn merge(dirs: &[PathBuf], out: &Path) -> Result<Summary, EvalError> {
    let mut spec: Option<RunSpec> = None;
    let mut trials: BTreeMap<usize, TrialRecord> = BTreeMap::new();
    for dir in dirs {
        let run = read_run(dir)?.ok_or_else(|| {
            EvalError::Merge(format!(
                "{} has no run.json (not an eval directory)",
                dir.display()
            ))
        })?;
        match &spec {
            None => spec = Some(run.clone()),
            Some(first) => {
                if !(first.same_evaluation(&run) && first.trials == run.trials) {
                    return Err(EvalError::Merge(format!(
                        "{} is another evaluation ({}) than the first ({})",
                        dir.display(),
                        run.describe(),
                        first.describe()
                    )));
                }
            }
        }
        for t in read_trials(&dir.join("trials.jsonl"))? {
            if let Some(seen) = trials.get(&t.trial) {
                let mut a = seen.clone();
                a.inference_hz = t.inference_hz;
                if a != t {
                    return Err(EvalError::Merge(format!(
                        "trial {} differs between directories",
                        t.trial
                    )));
                }
            } else {
                trials.insert(t.trial, t);
            }
        }
    }
    let mut spec = spec.ok_or_else(|| EvalError::Merge("no directories given".into()))?;
    let missing: Vec<usize> = (0..spec.trials)
        .filter(|t| !trials.contains_key(t))
        .collect();
    if !missing.is_empty() {
        return Err(EvalError::Merge(format!(
            "trials {missing:?} are missing (run the remaining shards or resume them)"
        )));
    }
    spec.shard = Shard::WHOLE;
    fs::create_dir_all(out).map_err(io(out))?;
    write_atomically(
        &out.join("run.json"),
        &serde_json::to_vec_pretty(&spec).unwrap_or_default(),
    )?;
    let mut lines = String::new();
    for t in trials.values() {
        lines.push_str(&serde_json::to_string(t).unwrap_or_default());
        lines.push('\n');
    }
    write_atomically(&out.join("trials.jsonl"), lines.as_bytes())?;
    let records: Vec<TrialRecord> = trials.into_values().collect();
    let summary = Summary::of(&spec, &records);
    write_summary(out, &summary)?;
    Ok(summary)
}

/// A field of a rerun trial that is not what the run recorded.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Difference {
    pub trial: usize,
    pub field: &'static str,
    pub recorded: String,
    pub rerun: String,
}

/// What `surgmoe eval verify DIR` found: the run it checked, the trials it reran and every field
/// that differs (none when the run reproduces).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Verification {
    pub spec: RunSpec,
    pub trials: Vec<usize>,
    pub differences: Vec<Difference>,
}

/// Floats of a rerun equal the recorded ones to this relative tolerance: runs written before
/// `float_roundtrip` can be one unit off in the last digit.
const VERIFY_RELATIVE_TOLERANCE: f64 = 1e-9;

fn same_float(a: f64, b: f64) -> bool {
    a == b || (a - b).abs() <= VERIFY_RELATIVE_TOLERANCE * a.abs().max(b.abs()).max(1.0)
}

fn same_optional_float(a: Option<f64>, b: Option<f64>) -> bool {
    match (a, b) {
        (Some(a), Some(b)) => same_float(a, b),
        (a, b) => a == b,
    }
}

/// Collects the fields in which two records of one trial differ.
struct Differences {
    trial: usize,
    found: Vec<Difference>,
}

impl Differences {
    fn push(&mut self, field: &'static str, recorded: String, rerun: String) {
        self.found.push(Difference {
            trial: self.trial,
            field,
            recorded,
            rerun,
        });
    }

    fn exact<T: PartialEq + std::fmt::Debug>(&mut self, field: &'static str, a: &T, b: &T) {
        // Debug without the quotes of a string, so a message reads `recorded time_limit`.
        let show = |v: &T| format!("{v:?}").trim_matches('"').to_owned();
        if a != b {
            self.push(field, show(a), show(b));
        }
    }

    fn close(&mut self, field: &'static str, a: Option<f64>, b: Option<f64>) {
        if !same_optional_float(a, b) {
            self.push(field, format!("{a:?}"), format!("{b:?}"));
        }
    }
}

/// The fields in which `rerun` differs from `recorded`. Everything a trial records is compared
/// except the wall-clock inference rate, and the phase confusion where the run predates it.
pub fn trial_differences(recorded: &TrialRecord, rerun: &TrialRecord) -> Vec<Difference> {
    let (a, b) = (recorded, rerun);
    let mut d = Differences {
        trial: a.trial,
        found: Vec::new(),
    };
    d.exact("condition", &a.condition, &b.condition);
    d.exact("seed", &a.seed, &b.seed);
    d.exact("combination", &a.combination, &b.combination);
    let stages = [
        "success.reaching",
        "success.grasping",
        "success.retracting",
        "success.maintaining",
        "success.end_to_end",
    ];
    let (flags_a, flags_b) = (stage_flags(&a.success), stage_flags(&b.success));
    for (i, field) in stages.into_iter().enumerate() {
        d.exact(field, &flags_a[i], &flags_b[i]);
    }
    let times = [
        "time_to_s.reaching",
        "time_to_s.grasping",
        "time_to_s.retracting",
        "time_to_s.maintaining",
    ];
    for (i, field) in times.into_iter().enumerate() {
        d.close(
            field,
            stage_time(&a.time_to_s, i),
            stage_time(&b.time_to_s, i),
        );
    }
    d.exact("frames", &a.frames, &b.frames);
    d.close("duration_s", Some(a.duration_s), Some(b.duration_s));
    d.exact("end_state", &a.end_state, &b.end_state);
    d.exact("end_cause", &a.end_cause, &b.end_cause);
    d.close(
        "max_rcm_error_mm",
        Some(a.max_rcm_error_mm),
        Some(b.max_rcm_error_mm),
    );
    d.exact("refusals", &a.refusals, &b.refusals);
    d.exact("holds", &a.holds, &b.holds);
    d.exact("approvals", &a.approvals, &b.approvals);
    d.close(
        "phase_gate_accuracy",
        a.phase_gate_accuracy,
        b.phase_gate_accuracy,
    );
    if a.phase_confusion.is_some() {
        d.exact("phase_confusion", &a.phase_confusion, &b.phase_confusion);
    }
    d.exact("policy_steps", &a.policy_steps, &b.policy_steps);
    d.exact("last_refusal", &a.last_refusal, &b.last_refusal);
    if a.phase_gates.is_some() {
        d.exact("phase_gates", &a.phase_gates, &b.phase_gates);
    }
    if a.max_withdrawal_mm.is_some() {
        d.close(
            "max_withdrawal_mm",
            a.max_withdrawal_mm,
            b.max_withdrawal_mm,
        );
    }
    d.found
}

/// `surgmoe eval verify DIR`: reruns the first `trials` recorded trials of the evaluation in
/// `dir` with its condition, seed and supervisor, and reports every field that differs. The
/// policy is the run's own (`policy`, when given, replaces its path); it must be the checkpoint
/// the run was made with, byte for byte (its digest), or nothing is rerun.
pub fn verify(
    dir: &Path,
    policy: Option<PolicySource>,
    trials: usize,
) -> Result<Verification, EvalError> {
    let refuse = |reason: String| EvalError::Verify {
        dir: dir.to_owned(),
        reason,
    };
    if trials == 0 {
        return Err(EvalError::NoTrials);
    }
    let spec = read_run(dir)?
        .ok_or_else(|| refuse("it has no run.json (not an evaluation directory)".into()))?;
    let source = policy.unwrap_or_else(|| PolicySource::parse(&spec.policy));
    if let PolicySource::Checkpoint(path) = &source
        && !crate::policy::checkpoint_exists(path)
    {
        return Err(refuse(format!(
            "its policy {} is not a checkpoint here; pass --policy with the checkpoint it was made with",
            path.display()
        )));
    }
    let digest = policy_digest(&source)?;
    if digest != spec.policy_digest {
        return Err(refuse(format!(
            "{} is another policy ({digest}) than the run's ({})",
            source.name(),
            spec.policy_digest
        )));
    }
    let condition: Condition = spec
        .condition
        .parse()
        .map_err(|e| refuse(format!("run.json: {e}")))?;
    let mut recorded = read_trials(&dir.join("trials.jsonl"))?;
    recorded.sort_by_key(|t| t.trial);
    recorded.truncate(trials);
    if recorded.is_empty() {
        return Err(refuse("it has no trials".into()));
    }
    let mut runner =
        TrialRunner::new(&source, spec.supervisor)?.with_ensemble_coeff(spec.ensemble_coeff)?;
    let mut differences = Vec::new();
    for old in &recorded {
        if old.condition != spec.condition || old.seed != spec.seed {
            return Err(refuse(format!(
                "trial {} was recorded with condition {} seed {}, the run says {} seed {}",
                old.trial, old.condition, old.seed, spec.condition, spec.seed
            )));
        }
        let new = runner.run(condition, spec.seed, old.trial)?;
        differences.extend(trial_differences(old, &new));
    }
    Ok(Verification {
        trials: recorded.iter().map(|t| t.trial).collect(),
        spec,
        differences,
    })
}

/// One sub-task compared between two runs.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SubtaskComparison {
    pub subtask: &'static str,
    pub a_successes: usize,
    pub a_trials: usize,
    pub b_successes: usize,
    pub b_trials: usize,
    /// Two-sided Fisher's exact test (independent samples).
    pub fisher_p: f64,
    /// Paired trials (same condition, seed and trial index) and their discordant counts.
    pub paired: usize,
    pub a_only: usize,
    pub b_only: usize,
    /// McNemar's exact test on the pairs; absent when nothing is paired.
    pub mcnemar_p: Option<f64>,
}

/// `surgmoe eval compare A B`.
pub fn compare(a: &Path, b: &Path) -> Result<Vec<SubtaskComparison>, EvalError> {
    let load = |dir: &Path| -> Result<BTreeMap<usize, TrialRecord>, EvalError> {
        let trials = read_trials(&dir.join("trials.jsonl"))?;
        if trials.is_empty() {
            return Err(EvalError::Merge(format!("{} has no trials", dir.display())));
        }
        Ok(trials.into_iter().map(|t| (t.trial, t)).collect())
    };
    let (ta, tb) = (load(a)?, load(b)?);
    let mut out = Vec::new();
    for (stage, subtask) in SUBTASKS.into_iter().enumerate() {
        let ok = |t: &TrialRecord| stage_flags(&t.success)[stage];
        let a_successes = ta.values().filter(|t| ok(t)).count();
        let b_successes = tb.values().filter(|t| ok(t)).count();
        let pairs: Vec<(&TrialRecord, &TrialRecord)> = ta
            .iter()
            .filter_map(|(k, x)| tb.get(k).map(|y| (x, y)))
            .filter(|(x, y)| x.condition == y.condition && x.seed == y.seed)
            .collect();
        let a_only = pairs.iter().filter(|(x, y)| ok(x) && !ok(y)).count();
        let b_only = pairs.iter().filter(|(x, y)| !ok(x) && ok(y)).count();
        out.push(SubtaskComparison {
            subtask,
            a_successes,
            a_trials: ta.len(),
            b_successes,
            b_trials: tb.len(),
            fisher_p: fisher_exact(
                a_successes,
                ta.len() - a_successes,
                b_successes,
                tb.len() - b_successes,
            ),
            paired: pairs.len(),
            a_only,
            b_only,
            mcnemar_p: (!pairs.is_empty()).then(|| mcnemar_exact(a_only, b_only)),
        });
    }
    Ok(out)
}

/// One pair's end-to-end p-values, raw and with Holm's correction across the pairs compared
/// together (`surgmoe eval compare A1 B1 A2 B2 …`).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EndToEndHolm {
    pub fisher_p: f64,
    pub fisher_holm: f64,
    pub mcnemar_p: Option<f64>,
    /// Adjusted across the pairs that have paired trials; absent where this one has none.
    pub mcnemar_holm: Option<f64>,
}

/// Holm's correction of the end-to-end tests across several comparisons (one per condition),
/// in their order.
pub fn holm_end_to_end(comparisons: &[Vec<SubtaskComparison>]) -> Vec<EndToEndHolm> {
    let end_to_end: Vec<(f64, Option<f64>)> = comparisons
        .iter()
        .map(|rows| {
            rows.iter()
                .find(|r| r.subtask == "end_to_end")
                .map_or((1.0, None), |r| (r.fisher_p, r.mcnemar_p))
        })
        .collect();
    let fisher = holm(&end_to_end.iter().map(|(f, _)| *f).collect::<Vec<_>>());
    let paired: Vec<f64> = end_to_end.iter().filter_map(|(_, m)| *m).collect();
    let mut mcnemar = holm(&paired).into_iter();
    end_to_end
        .into_iter()
        .zip(fisher)
        .map(|((fisher_p, mcnemar_p), fisher_holm)| EndToEndHolm {
            fisher_p,
            fisher_holm,
            mcnemar_p,
            mcnemar_holm: mcnemar_p.and_then(|_| mcnemar.next()),
        })
        .collect()
}

/// Which phases the supervisor gates, parsed from names (`retract,hold`) or `none`.
pub fn parse_gates(text: &str) -> Result<[bool; surgmoe_shared::NUM_PHASES], String> {
    let mut gates = [false; surgmoe_shared::NUM_PHASES];
    if text.trim() == "none" {
        return Ok(gates);
    }
    for name in text.split(',').map(str::trim).filter(|s| !s.is_empty()) {
        let phase = Phase::ALL
            .into_iter()
            .find(|p| p.key() == name || p.key().replace('_', "-") == name)
            .ok_or_else(|| {
                format!(
                    "unknown phase {name:?}; expected none or a list of {}",
                    Phase::ALL.map(Phase::key).join(", ")
                )
            })?;
        gates[usize::from(phase.id())] = true;
    }
    Ok(gates)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn end_to_end(fisher_p: f64, mcnemar_p: Option<f64>) -> Vec<SubtaskComparison> {
        vec![SubtaskComparison {
            subtask: "end_to_end",
            a_successes: 0,
            a_trials: 0,
            b_successes: 0,
            b_trials: 0,
            fisher_p,
            paired: 0,
            a_only: 0,
            b_only: 0,
            mcnemar_p,
        }]
    }

    #[test]
    fn holm_adjusts_the_end_to_end_tests_across_the_pairs() {
        let rows = holm_end_to_end(&[
            end_to_end(0.01, Some(0.02)),
            end_to_end(0.04, None),
            end_to_end(0.03, Some(0.5)),
        ]);
        let fisher: Vec<f64> = rows.iter().map(|r| r.fisher_holm).collect();
        assert!((fisher[0] - 0.03).abs() < 1e-12, "{fisher:?}");
        assert!((fisher[1] - 0.06).abs() < 1e-12, "{fisher:?}");
        assert!((fisher[2] - 0.06).abs() < 1e-12, "{fisher:?}");
        // McNemar over the two pairs that have paired trials only.
        assert!((rows[0].mcnemar_holm.unwrap() - 0.04).abs() < 1e-12);
        assert_eq!(rows[1].mcnemar_holm, None);
        assert!((rows[2].mcnemar_holm.unwrap() - 0.5).abs() < 1e-12);
        assert_eq!(rows[1].fisher_p, 0.04);
    }

    fn trial(index: usize, flags: [bool; 5]) -> TrialRecord {
        TrialRecord {
            trial: index,
            condition: "id".into(),
            seed: 7,
            combination: index % ID_COMBINATIONS,
            success: Success {
                reaching: flags[0],
                grasping: flags[1],
                retracting: flags[2],
                maintaining: flags[3],
                end_to_end: flags[4],
            },
            time_to_s: StageTimes::default(),
            frames: 10,
            duration_s: 1.0,
            end_state: RolloutState::Completed,
            end_cause: "finished".into(),
            max_rcm_error_mm: 0.0,
            refusals: 0,
            holds: 0,
            approvals: 1,
            phase_gate_accuracy: None,
            phase_confusion: None,
            policy_steps: 10,
            inference_hz: 1.0,
            last_refusal: None,
            phase_gates: None,
            max_withdrawal_mm: None,
        }
    }

    #[test]
    fn cumulative_and_conditional_rates_count_only_trials_that_passed_every_earlier_sub_task() {
        let spec = RunSpec {
            policy: "p".into(),
            policy_digest: "d".into(),
            condition: "id".into(),
            seed: 7,
            trials: 4,
            shard: Shard::WHOLE,
            supervisor: SupervisorConfig::default(),
            ensemble_coeff: ENSEMBLE_COEFF,
        };
        let trials = [
            trial(0, [true, true, true, true, true]),
            // Grasped without the open jaws reaching the target first.
            trial(1, [false, true, true, false, false]),
            trial(2, [true, true, false, false, false]),
            trial(3, [true, false, false, false, false]),
        ];
        let s = Summary::of(&spec, &trials);
        assert_eq!((s.grasping.successes, s.grasping.cumulative), (3, 2));
        assert_eq!(s.grasping.given_previous, 3);
        assert!((s.grasping.conditional_rate - 2.0 / 3.0).abs() < 1e-12);
        assert_eq!(
            (
                s.retracting.successes,
                s.retracting.cumulative,
                s.retracting.given_previous
            ),
            (2, 1, 2)
        );
        assert_eq!(
            (s.end_to_end.cumulative, s.end_to_end.given_previous),
            (1, 1)
        );
        assert!(s.rates().iter().all(|(_, r)| r.conditional_rate <= 1.0));
    }

    #[test]
    fn the_summary_sums_the_trials_phase_confusion_and_omits_it_when_none_kept_one() {
        let spec = RunSpec {
            policy: "p".into(),
            policy_digest: "d".into(),
            condition: "id".into(),
            seed: 7,
            trials: 3,
            shard: Shard::WHOLE,
            supervisor: SupervisorConfig::default(),
            ensemble_coeff: ENSEMBLE_COEFF,
        };
        let mut a = trial(0, [true; 5]);
        let mut m = [[0u32; 5]; 5];
        m[0][0] = 10;
        m[3][4] = 2;
        a.phase_confusion = Some(m);
        let mut b = trial(1, [true; 5]);
        m[3][4] = 5;
        b.phase_confusion = Some(m);
        let old = trial(2, [true; 5]);
        let s = Summary::of(&spec, &[a, b, old.clone()]);
        let sum = s.phase_confusion.unwrap();
        assert_eq!((sum[0][0], sum[3][4], sum[1][1]), (20, 7, 0));
        let none = Summary::of(&spec, &[old]);
        assert!(none.phase_confusion.is_none());
        assert!(
            !serde_json::to_string(&none)
                .unwrap()
                .contains("phase_confusion")
        );
    }

    #[test]
    fn trials_read_back_exactly_so_a_resume_rewrites_them_unchanged() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("trials.jsonl");
        let mut record = trial(0, [true; 5]);
        // A value the default float parser reads one unit in the last place off.
        record.max_rcm_error_mm = 4.606097620533834e-08;
        let line = serde_json::to_string(&record).unwrap();
        std::fs::write(&path, format!("{line}\n")).unwrap();
        let back = read_trials(&path).unwrap();
        assert_eq!(back, vec![record]);
        assert_eq!(serde_json::to_string(&back[0]).unwrap(), line);
    }

    #[test]
    fn a_rerun_trial_differs_only_where_its_outcome_does() {
        let recorded = trial(3, [true, true, false, false, false]);
        let mut rerun = recorded.clone();
        rerun.inference_hz = 99.0;
        rerun.max_rcm_error_mm += 1e-12;
        assert!(
            trial_differences(&recorded, &rerun).is_empty(),
            "the wall-clock rate and a last-digit float are not differences"
        );
        rerun.success.retracting = true;
        rerun.end_cause = "abort".into();
        rerun.phase_confusion = Some([[1; 5]; 5]);
        let fields: Vec<&str> = trial_differences(&recorded, &rerun)
            .iter()
            .map(|d| d.field)
            .collect();
        assert_eq!(
            fields,
            ["success.retracting", "end_cause"],
            "a run without the confusion matrix is not checked on it"
        );
        let mut kept = recorded.clone();
        kept.phase_confusion = Some([[0; 5]; 5]);
        assert_eq!(
            trial_differences(&kept, &rerun)
                .iter()
                .map(|d| d.field)
                .collect::<Vec<_>>(),
            ["success.retracting", "end_cause", "phase_confusion"]
        );
    }

    fn expert_options(out: &Path, trials: usize) -> EvalOptions {
        EvalOptions {
            policy: PolicySource::Expert,
            condition: Condition::Id,
            trials,
            seed: 7,
            out: out.to_owned(),
            shard: Shard::WHOLE,
            jobs: 1,
            supervisor: SupervisorConfig::default(),
            ensemble_coeff: ENSEMBLE_COEFF,
        }
    }

    fn expert_run(out: &Path, trials: usize) {
        run_eval(&expert_options(out, trials), |_| {}).unwrap();
    }

    #[test]
    fn the_ensembling_coefficient_is_part_of_the_run_and_checked() {
        let dir = tempfile::tempdir().unwrap();
        let mut options = expert_options(dir.path(), 1);
        options.ensemble_coeff = 0.1;
        run_eval(&options, |_| {}).unwrap();
        let spec = read_run(dir.path()).unwrap().unwrap();
        assert_eq!(spec.ensemble_coeff, 0.1);
        // Resuming with another coefficient is another run; verify reruns with the recorded one.
        options.ensemble_coeff = ENSEMBLE_COEFF;
        let other = run_eval(&options, |_| {}).unwrap_err().to_string();
        assert!(other.contains("ensembling coefficient 0.1"), "{other}");
        assert!(verify(dir.path(), None, 1).unwrap().differences.is_empty());
        // A run.json from before the option reads as the default.
        let path = dir.path().join("run.json");
        let mut json: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
        json.as_object_mut().unwrap().remove("ensemble_coeff");
        std::fs::write(&path, json.to_string()).unwrap();
        assert_eq!(
            read_run(dir.path()).unwrap().unwrap().ensemble_coeff,
            ENSEMBLE_COEFF
        );
        let bad = tempfile::tempdir().unwrap();
        let mut options = expert_options(bad.path(), 1);
        options.ensemble_coeff = 2.0;
        let error = run_eval(&options, |_| {}).unwrap_err().to_string();
        assert!(error.contains("not within [-1, 1]"), "{error}");
        assert!(
            !bad.path().join("run.json").exists(),
            "a refused run leaves its directory as it was"
        );
    }

    #[test]
    fn the_retract_gate_fires_in_every_trial_that_retracts_and_old_runs_replay_without_it() {
        let dir = tempfile::tempdir().unwrap();
        expert_run(dir.path(), 2);
        let spec = read_run(dir.path()).unwrap().unwrap();
        assert_eq!(
            spec.supervisor.measured_retract_m,
            Some(SupervisorConfig::DEFAULT_MEASURED_RETRACT_M)
        );
        let trials = read_trials(&dir.path().join("trials.jsonl")).unwrap();
        let summary = Summary::of(&spec, &trials);
        let gate = summary.retract_gate.expect("the trials kept their gates");
        assert_eq!(gate.trials, 2);
        assert!(gate.retracted > 0, "the expert retracts: {summary:?}");
        assert_eq!(gate.retracted_and_gated, gate.retracted, "{gate:?}");
        for t in &trials {
            let gates = t.phase_gates.as_ref().unwrap();
            assert_eq!(
                t.approvals as usize,
                1 + gates.len(),
                "one approval per gate"
            );
        }
        // A run.json from before the measured gate replays with the policy's estimate alone.
        let path = dir.path().join("run.json");
        let mut json: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
        let supervisor = json["supervisor"].as_object_mut().unwrap();
        supervisor.remove("measured_retract_m").unwrap();
        std::fs::write(&path, json.to_string()).unwrap();
        assert_eq!(
            read_run(dir.path())
                .unwrap()
                .unwrap()
                .supervisor
                .measured_retract_m,
            None
        );
    }

    #[test]
    fn verify_reruns_the_first_trials_and_names_what_differs() {
        let dir = tempfile::tempdir().unwrap();
        expert_run(dir.path(), 3);
        let checked = verify(dir.path(), None, 2).unwrap();
        assert_eq!(checked.trials, [0, 1]);
        assert!(checked.differences.is_empty(), "{:?}", checked.differences);

        // A recorded outcome the loop does not give is found.
        let path = dir.path().join("trials.jsonl");
        let mut trials = read_trials(&path).unwrap();
        trials[1].frames += 1;
        let lines: String = trials
            .iter()
            .map(|t| serde_json::to_string(t).unwrap() + "\n")
            .collect();
        std::fs::write(&path, lines).unwrap();
        let checked = verify(dir.path(), None, 5).unwrap();
        assert_eq!(checked.trials, [0, 1, 2], "at most the trials recorded");
        assert_eq!(checked.differences.len(), 1, "{:?}", checked.differences);
        assert_eq!(
            (checked.differences[0].trial, checked.differences[0].field),
            (1, "frames")
        );
    }

    #[test]
    fn verify_refuses_another_policy_and_a_directory_that_is_no_run() {
        let dir = tempfile::tempdir().unwrap();
        let empty = verify(dir.path(), None, 1).unwrap_err().to_string();
        assert!(empty.contains("no run.json"), "{empty}");
        expert_run(dir.path(), 1);
        let run = dir.path().join("run.json");
        let text = std::fs::read_to_string(&run).unwrap();
        std::fs::write(
            &run,
            text.replace(
                "\"policy_digest\": \"expert\"",
                "\"policy_digest\": \"fnv1a64:0000000000000000\"",
            ),
        )
        .unwrap();
        let other = verify(dir.path(), None, 1).unwrap_err().to_string();
        assert!(other.contains("another policy"), "{other}");
        let missing = verify(
            dir.path(),
            Some(PolicySource::Checkpoint(dir.path().join("nowhere"))),
            1,
        )
        .unwrap_err()
        .to_string();
        assert!(missing.contains("not a checkpoint here"), "{missing}");
    }
}
