//! The evaluation protocol applied to the scripted expert: seeded trials of one condition,
//! cumulative success per sub-task, and the labeller's agreement with the ground truth.

use serde::{Deserialize, Serialize};

use crate::episode::run_expert;
use crate::expert::ExpertParams;
use crate::labels::{Confusion, add_confusion, diagonal_share};
use crate::scene::{Condition, EpisodeSpec};
use crate::world::WorldError;

/// Success counts of one condition (cumulative: denominator = all trials).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ConditionReport {
    pub condition: String,
    pub trials: usize,
    pub reaching: usize,
    pub grasping: usize,
    pub retracting: usize,
    pub maintaining: usize,
    pub end_to_end: usize,
    /// Share of frames where the automatic labeller matches the expert's phase.
    pub label_agreement: f64,
    /// Rows: ground truth, columns: labeller; phase order of `Phase::ALL`.
    pub label_confusion: Confusion,
    /// Actions the RCM controller refused, over all trials.
    pub refusals: usize,
    pub frames: usize,
}

impl ConditionReport {
    pub fn rate(&self, count: usize) -> f64 {
        count as f64 / self.trials.max(1) as f64
    }
}

/// Runs `trials` seeded evaluation episodes of `condition` with the expert (physics only).
pub fn evaluate_expert(
    condition: Condition,
    trials: usize,
    seed: u64,
    params: ExpertParams,
) -> Result<ConditionReport, WorldError> {
    let mut report = ConditionReport {
        condition: condition.name().to_owned(),
        trials,
        reaching: 0,
        grasping: 0,
        retracting: 0,
        maintaining: 0,
        end_to_end: 0,
        label_agreement: 0.0,
        label_confusion: [[0; 5]; 5],
        refusals: 0,
        frames: 0,
    };
    for trial in 0..trials {
        let episode = run_expert::<WorldError>(
            EpisodeSpec::evaluation(condition, trial, seed),
            params,
            |_| Ok(()),
        )?;
        let s = episode.success;
        report.reaching += usize::from(s.reaching);
        report.grasping += usize::from(s.grasping);
        report.retracting += usize::from(s.retracting);
        report.maintaining += usize::from(s.maintaining);
        report.end_to_end += usize::from(s.end_to_end);
        report.refusals += episode.refusals;
        report.frames += episode.frames.len();
        add_confusion(&mut report.label_confusion, &episode.label_confusion);
    }
    report.label_agreement = diagonal_share(&report.label_confusion);
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_expert_succeeds_in_distribution_and_the_labeller_agrees() {
        // The acceptance figure is measured over 100 trials by `surgmoe sim expert`; 40 here
        // keep the unit test short while still failing on a real regression.
        let report = evaluate_expert(Condition::Id, 40, 7, ExpertParams::default()).expect("runs");
        assert!(report.rate(report.end_to_end) >= 0.95, "{report:?}");
        assert!(report.label_agreement >= 0.95, "{report:?}");
        assert!(report.reaching >= report.grasping && report.grasping >= report.end_to_end);
    }
}
