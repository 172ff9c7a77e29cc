//! Running one demonstration: the expert acts on the world frame by frame, every frame is logged
//! (clean action, robot state, true phase), the automatic labeller labels the whole episode
//! afterwards, and the success monitor judges it.

use surgmoe_shared::Phase;

use crate::expert::{Expert, ExpertFailure, ExpertParams};
use crate::labels::{Confusion, LabellerParams, agreement, label_episode};
use crate::scene::EpisodeSpec;
use crate::success::{Success, SuccessMonitor};
use crate::world::{World, WorldError};

/// A demonstration that does not finish within this time has failed, seconds.
pub const MAX_EPISODE_S: f64 = 30.0;
/// Jaw closure above which the labeller counts the gripper as closed.
pub const CLOSED_AT: f64 = 0.75;

/// One recorded frame (its images, if any, are the caller's).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrameLog {
    /// Clean camera-frame tip delta (m) and gripper command (0 open, 1 closed): the label.
    pub action: [f64; 4],
    /// Measured tip in the camera frame (m) and jaw closure: `observation.state`.
    pub state: [f64; 4],
    /// The expert's phase: the ground truth.
    pub phase: Phase,
    /// The automatic labeller's phase.
    pub label: Phase,
}

#[derive(Debug, Clone)]
pub struct ExpertEpisode {
    pub spec: EpisodeSpec,
    pub frames: Vec<FrameLog>,
    pub success: Success,
    pub failure: Option<ExpertFailure>,
    /// Actions the RCM controller refused (the arm stayed put on those frames).
    pub refusals: usize,
    /// Share of frames where the labeller agrees with the ground truth, and the confusion
    /// (rows: ground truth).
    pub label_agreement: f64,
    pub label_confusion: Confusion,
}

impl ExpertEpisode {
    /// A demonstration is kept when the expert finished and every sub-task succeeded.
    pub fn accepted(&self) -> bool {
        self.failure.is_none() && self.success.end_to_end
    }
}

/// Runs the expert on `spec`. `observe` is called with the world before each action (render and
/// keep the frame there); it can stop the episode by returning an error.
pub fn run_expert<E>(
    spec: EpisodeSpec,
    params: ExpertParams,
    mut observe: impl FnMut(&World) -> Result<(), E>,
) -> Result<ExpertEpisode, E>
where
    E: From<WorldError>,
{
    let seed = spec.seed;
    let mut world = World::new(spec)?;
    let mut expert = Expert::new(params, seed);
    let mut monitor = SuccessMonitor::new();
    let mut frames = Vec::new();
    let mut refusals = 0;
    let max_frames = (MAX_EPISODE_S / world.dt()) as usize;
    while frames.len() < max_frames && !expert.done() && expert.failure.is_none() {
        observe(&world)?;
        let step = expert.act(&world);
        let d = step.clean.delta_camera;
        frames.push(FrameLog {
            action: [d.x, d.y, d.z, f64::from(u8::from(step.clean.close))],
            state: world.robot_state(),
            phase: step.phase,
            label: step.phase,
        });
        let report = world.step(&step.executed);
        refusals += usize::from(report.refused.is_some());
        monitor.observe(&world);
    }
    let tips: Vec<[f64; 3]> = frames
        .iter()
        .map(|f| [f.state[0], f.state[1], f.state[2]])
        .collect();
    let closed: Vec<bool> = frames.iter().map(|f| f.state[3] >= CLOSED_AT).collect();
    let labels = label_episode(&tips, &closed, LabellerParams::default());
    for (frame, label) in frames.iter_mut().zip(&labels) {
        frame.label = *label;
    }
    let truth: Vec<Phase> = frames.iter().map(|f| f.phase).collect();
    let (label_agreement, label_confusion) = agreement(&truth, &labels);
    let failure = expert
        .failure
        .or((!expert.done()).then_some(ExpertFailure::RetractTimeout));
    Ok(ExpertEpisode {
        success: monitor.verdict(world.dt()),
        spec: world.spec,
        frames,
        failure,
        refusals,
        label_agreement,
        label_confusion,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::{Condition, Viewpoint};

    fn physics_only(spec: EpisodeSpec) -> ExpertEpisode {
        run_expert::<WorldError>(spec, ExpertParams::default(), |_| Ok(())).expect("episode runs")
    }

    #[test]
    fn same_seed_same_episode() {
        let a = physics_only(EpisodeSpec::training(Viewpoint::Fixed, 11));
        let b = physics_only(EpisodeSpec::training(Viewpoint::Fixed, 11));
        assert_eq!(a.frames, b.frames);
        assert_eq!(a.success, b.success);
    }

    #[test]
    fn the_expert_completes_an_in_distribution_episode_in_phase_order() {
        let episode = physics_only(EpisodeSpec::evaluation(Condition::Id, 0, 1));
        assert!(
            episode.accepted(),
            "{:?} {:?}",
            episode.failure,
            episode.success
        );
        let mut last = 0;
        for frame in &episode.frames {
            assert!(frame.phase.id() >= last, "phases go forward");
            last = frame.phase.id();
        }
        assert_eq!(last, Phase::MaintainTension.id());
        assert!(
            episode.label_agreement >= 0.9,
            "{}",
            episode.label_agreement
        );
    }
}
