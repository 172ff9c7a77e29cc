//! The scripted expert that demonstrates the task: closed loop (every action is recomputed from
//! the current simulated state), one controller per phase, switching on state conditions rather
//! than timers. DART-style noise (Laskey et al. 2017) perturbs the *executed* action while the
//! clean action is what gets recorded, so the demonstrations show how to recover from errors.

use nalgebra::Vector3;
use surgmoe_shared::Phase;
use surgmoe_shared::rng::Rng;

use crate::metrics::MAX_TURN_RAD;
use crate::world::{Action, SurgeonStage, World};

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ExpertParams {
    /// Largest tip displacement per frame while approaching, m (27 mm/s at 30 Hz).
    pub approach_step_m: f64,
    /// Tip displacement per frame while retracting, m.
    pub retract_step_m: f64,
    /// Tip displacement per frame while servoing tension, m (below the labeller's motion
    /// threshold: maintaining tension is "no further movement").
    pub tension_step_m: f64,
    /// Height of the pre-grasp point above the bowel surface, m.
    pub pregrasp_height_m: f64,
    /// How long the surgeon's cue must be steady before the robot moves, s.
    pub cue_dwell_s: f64,
    /// How long the surgeon must hold the other end before the robot retracts, s.
    pub surgeon_hold_dwell_s: f64,
    /// Retraction is done when chord/arc reaches this and the sharpest turn is below
    /// `retract_turn_rad`, with the tension at least `tension_min_n`.
    pub retract_chord_over_arc: f64,
    pub retract_turn_rad: f64,
    pub tension_min_n: f64,
    pub tension_max_n: f64,
    /// How long tension is maintained before the demonstration ends, s.
    pub maintain_s: f64,
    /// DART noise: per-axis standard deviation as a fraction of the step size.
    pub noise_fraction: f64,
    /// Chance per frame of a perturbation burst, and its per-frame push, m.
    pub burst_probability: f64,
    pub burst_step_m: f64,
    /// Largest executed displacement per frame, m.
    pub max_step_m: f64,
}

impl Default for ExpertParams {
    fn default() -> Self {
        Self {
            approach_step_m: 0.0009,
            retract_step_m: 0.0007,
            tension_step_m: 0.00015,
            pregrasp_height_m: 0.015,
            cue_dwell_s: 0.4,
            surgeon_hold_dwell_s: 0.3,
            retract_chord_over_arc: 0.975,
            retract_turn_rad: 0.5,
            tension_min_n: 0.3,
            tension_max_n: 1.5,
            maintain_s: 2.5,
            noise_fraction: 0.3,
            burst_probability: 0.01,
            burst_step_m: 0.0005,
            max_step_m: 0.0015,
        }
    }
}

impl ExpertParams {
    /// The expert without any noise (for tests and for clean evaluations of the world).
    pub fn noiseless() -> Self {
        Self {
            noise_fraction: 0.0,
            burst_probability: 0.0,
            ..Self::default()
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum ApproachStage {
    PreGrasp,
    Descend,
    Closing,
}

/// Why a demonstration was abandoned.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ExpertFailure {
    LostGrasp,
    RetractTimeout,
}

/// One frame of the expert: the clean action (the label), the executed one, and the phase.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ExpertStep {
    pub clean: Action,
    pub executed: Action,
    pub phase: Phase,
}

#[derive(Debug, Clone)]
pub struct Expert {
    pub params: ExpertParams,
    phase: Phase,
    stage: ApproachStage,
    phase_time_s: f64,
    stage_time_s: f64,
    rng: Rng,
    burst: Option<(usize, Vector3<f64>)>,
    pub failure: Option<ExpertFailure>,
    done: bool,
}

fn capped(v: Vector3<f64>, max: f64) -> Vector3<f64> {
    let n = v.norm();
    if n > max { v * (max / n) } else { v }
}

impl Expert {
    pub fn new(params: ExpertParams, seed: u64) -> Expert {
        Expert {
            params,
            phase: Phase::Idle,
            stage: ApproachStage::PreGrasp,
            phase_time_s: 0.0,
            stage_time_s: 0.0,
            rng: Rng::new(seed ^ 0xE0E0_E0E0),
            burst: None,
            failure: None,
            done: false,
        }
    }

    pub fn phase(&self) -> Phase {
        self.phase
    }

    /// True once tension has been maintained for `maintain_s`.
    pub fn done(&self) -> bool {
        self.done
    }

    fn enter(&mut self, phase: Phase) {
        self.phase = phase;
        self.phase_time_s = 0.0;
        self.stage = ApproachStage::PreGrasp;
        self.stage_time_s = 0.0;
    }

    /// Retraction direction: away from the surgeon's grasp, and up.
    fn retract_direction(world: &World) -> Vector3<f64> {
        let robot = world.robot.tip();
        let surgeon = world.surgeon.tip;
        let away = Vector3::new(robot.x - surgeon.x, robot.y - surgeon.y, 0.0)
            .try_normalize(1e-9)
            .unwrap_or_else(Vector3::x);
        (away + Vector3::new(0.0, 0.0, 0.5)).normalize()
    }

    /// The next action for the current state of `world`.
    pub fn act(&mut self, world: &World) -> ExpertStep {
        let p = self.params;
        let dt = world.dt();
        self.phase_time_s += dt;
        self.stage_time_s += dt;
        let tip = world.robot.tip();
        let holding = world.robot.grasper.attached.is_some();
        if matches!(
            self.phase,
            Phase::Hold | Phase::Retract | Phase::MaintainTension
        ) && !holding
        {
            self.failure = Some(ExpertFailure::LostGrasp);
        }
        // World-frame displacement and gripper command of the clean action.
        let (delta, close) = match self.phase {
            Phase::Idle => {
                let cue = world.surgeon.stage == SurgeonStage::Pointing
                    && world.surgeon.stage_time_s >= p.cue_dwell_s;
                if cue {
                    self.enter(Phase::ApproachGrasp);
                }
                (Vector3::zeros(), false)
            }
            Phase::ApproachGrasp => {
                let surface = world.target_surface();
                match self.stage {
                    ApproachStage::PreGrasp => {
                        let goal = surface + Vector3::new(0.0, 0.0, p.pregrasp_height_m);
                        if (goal - tip).norm() < 0.002 {
                            self.stage = ApproachStage::Descend;
                            self.stage_time_s = 0.0;
                        }
                        (capped((goal - tip) * 0.5, p.approach_step_m), false)
                    }
                    ApproachStage::Descend => {
                        let goal = surface - Vector3::new(0.0, 0.0, 0.001);
                        if (goal - tip).norm() < 0.0015 {
                            self.stage = ApproachStage::Closing;
                            self.stage_time_s = 0.0;
                        }
                        (capped((goal - tip) * 0.5, p.approach_step_m), false)
                    }
                    ApproachStage::Closing => {
                        if holding {
                            self.enter(Phase::Hold);
                            (Vector3::zeros(), true)
                        } else if self.stage_time_s > 0.5 {
                            // The jaws closed on nothing: open and come in again.
                            self.stage = ApproachStage::PreGrasp;
                            self.stage_time_s = 0.0;
                            (Vector3::zeros(), false)
                        } else {
                            (Vector3::zeros(), true)
                        }
                    }
                }
            }
            Phase::Hold => {
                if world.surgeon.stage == SurgeonStage::Holding
                    && world.surgeon.stage_time_s >= p.surgeon_hold_dwell_s
                {
                    self.enter(Phase::Retract);
                }
                (Vector3::zeros(), true)
            }
            Phase::Retract => {
                let straight = world.span_straightness();
                let tension = world.span_tension_n().unwrap_or(0.0);
                let done = straight.is_some_and(|s| {
                    s.chord_over_arc >= p.retract_chord_over_arc
                        && s.max_turn_rad <= p.retract_turn_rad.min(MAX_TURN_RAD)
                }) && tension >= p.tension_min_n
                    || tension >= p.tension_max_n;
                if done {
                    self.enter(Phase::MaintainTension);
                    (Vector3::zeros(), true)
                } else {
                    if self.phase_time_s > 8.0 {
                        self.failure = Some(ExpertFailure::RetractTimeout);
                    }
                    (Self::retract_direction(world) * p.retract_step_m, true)
                }
            }
            Phase::MaintainTension => {
                if self.phase_time_s >= p.maintain_s {
                    self.done = true;
                }
                let tension = world.span_tension_n().unwrap_or(0.0);
                let chord = world.span_straightness().map_or(0.0, |s| s.chord_over_arc);
                let direction = Self::retract_direction(world);
                let step = if tension > p.tension_max_n {
                    -direction * p.tension_step_m
                } else if tension < p.tension_min_n || chord < p.retract_chord_over_arc - 0.01 {
                    direction * p.tension_step_m
                } else {
                    Vector3::zeros()
                };
                (step, true)
            }
        };
        let clean_world = capped(delta, p.max_step_m);
        let moving =
            matches!(self.phase, Phase::ApproachGrasp | Phase::Retract) && clean_world.norm() > 0.0;
        let mut noise = Vector3::zeros();
        if moving {
            let sigma = p.noise_fraction * clean_world.norm();
            noise = Vector3::new(self.rng.normal(), self.rng.normal(), self.rng.normal()) * sigma;
            // Bursts only while approaching: with tissue in the jaws a shove into the bed
            // tears it out, which no demonstration should show.
            if self.burst.is_none()
                && self.phase == Phase::ApproachGrasp
                && self.rng.uniform() < p.burst_probability
            {
                let d = Vector3::new(self.rng.normal(), self.rng.normal(), self.rng.normal())
                    .try_normalize(1e-9)
                    .unwrap_or_else(Vector3::x);
                self.burst = Some((8 + self.rng.below(13), d * p.burst_step_m));
            }
        }
        let approaching = moving && self.phase == Phase::ApproachGrasp;
        if let Some((frames, push)) = self.burst {
            if approaching {
                noise += push;
            }
            self.burst = (frames > 1 && approaching).then_some((frames - 1, push));
        }
        let executed_world = capped(clean_world + noise, p.max_step_m);
        let to_action = |d: Vector3<f64>| Action {
            delta_camera: world.to_camera(&d),
            close,
        };
        ExpertStep {
            clean: to_action(clean_world),
            executed: to_action(executed_world),
            phase: self.phase,
        }
    }
}
