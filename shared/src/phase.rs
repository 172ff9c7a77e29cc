//! The task phases of bowel grasping and retraction (the paper's table 1).

use serde::{Deserialize, Serialize};

/// Number of phases, H in the paper; also the number of experts in the MoE block.
pub const NUM_PHASES: usize = 5;

/// One task phase. The numeric id (0–4) is stable: it is the `phase` column of datasets, the index
/// of the gate's and the experts' outputs, and the position in every phase-probability array.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Phase {
    /// Robotic instrument visible; the surgeon's instrument may or may not be present.
    Idle = 0,
    /// Surgeon indicates the target; robot opens the grasper, moves to the target and grasps.
    ApproachGrasp = 1,
    /// Robot holds the bowel stationary until the surgeon grasps the opposite end.
    Hold = 2,
    /// Robot retracts the bowel until it is visually straight and free of folds.
    Retract = 3,
    /// Robot maintains tension with no further movement while the surgeon operates.
    MaintainTension = 4,
}

/// An id outside 0–4.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("phase id {0} is out of range (expected 0..={max})", max = NUM_PHASES - 1)]
pub struct InvalidPhaseId(pub i64);

impl Phase {
    /// All phases in task order (= id order).
    pub const ALL: [Phase; NUM_PHASES] = [
        Phase::Idle,
        Phase::ApproachGrasp,
        Phase::Hold,
        Phase::Retract,
        Phase::MaintainTension,
    ];

    /// The stable numeric id, 0–4.
    pub const fn id(self) -> u8 {
        self as u8
    }

    /// The phase with this id.
    pub fn from_id(id: i64) -> Result<Phase, InvalidPhaseId> {
        usize::try_from(id)
            .ok()
            .and_then(|index| Phase::ALL.get(index).copied())
            .ok_or(InvalidPhaseId(id))
    }

    /// The name used in the paper and shown to people.
    pub const fn name(self) -> &'static str {
        match self {
            Phase::Idle => "Idle",
            Phase::ApproachGrasp => "Approach & Grasp",
            Phase::Hold => "Hold",
            Phase::Retract => "Retract",
            Phase::MaintainTension => "Maintain Tension",
        }
    }

    /// The machine key used in JSON (`"approach_grasp"`).
    pub const fn key(self) -> &'static str {
        match self {
            Phase::Idle => "idle",
            Phase::ApproachGrasp => "approach_grasp",
            Phase::Hold => "hold",
            Phase::Retract => "retract",
            Phase::MaintainTension => "maintain_tension",
        }
    }

    /// The phase with the highest probability; ties go to the earlier phase. `None` when any entry
    /// is not finite, so a NaN from a model never turns into a phase.
    pub fn argmax(probabilities: &[f32; NUM_PHASES]) -> Option<Phase> {
        if probabilities.iter().any(|p| !p.is_finite()) {
            return None;
        }
        let mut best = 0;
        for (index, p) in probabilities.iter().enumerate() {
            if *p > probabilities[best] {
                best = index;
            }
        }
        Some(Phase::ALL[best])
    }
}

impl std::fmt::Display for Phase {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl TryFrom<i64> for Phase {
    type Error = InvalidPhaseId;
    fn try_from(id: i64) -> Result<Self, Self::Error> {
        Phase::from_id(id)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    #[cfg(target_arch = "wasm32")]
    use wasm_bindgen_test::wasm_bindgen_test as test;

    #[test]
    fn ids_are_stable_and_in_task_order() {
        let ids: Vec<u8> = Phase::ALL.iter().map(|p| p.id()).collect();
        assert_eq!(ids, vec![0, 1, 2, 3, 4]);
        for phase in Phase::ALL {
            assert_eq!(Phase::from_id(i64::from(phase.id())), Ok(phase));
        }
    }

    #[test]
    fn names_follow_the_paper() {
        let names: Vec<&str> = Phase::ALL.iter().map(|p| p.name()).collect();
        assert_eq!(
            names,
            [
                "Idle",
                "Approach & Grasp",
                "Hold",
                "Retract",
                "Maintain Tension"
            ]
        );
    }

    #[test]
    fn out_of_range_ids_are_errors() {
        assert_eq!(Phase::from_id(5), Err(InvalidPhaseId(5)));
        assert_eq!(Phase::from_id(-1), Err(InvalidPhaseId(-1)));
        assert_eq!(
            InvalidPhaseId(7).to_string(),
            "phase id 7 is out of range (expected 0..=4)"
        );
    }

    #[test]
    fn json_uses_the_snake_case_key() {
        for phase in Phase::ALL {
            let json = serde_json::to_string(&phase).unwrap();
            assert_eq!(json, format!("\"{}\"", phase.key()));
            assert_eq!(serde_json::from_str::<Phase>(&json).unwrap(), phase);
        }
        assert!(serde_json::from_str::<Phase>("\"grasping\"").is_err());
    }

    #[test]
    fn argmax_picks_the_most_likely_phase_and_rejects_nan() {
        assert_eq!(
            Phase::argmax(&[0.1, 0.2, 0.05, 0.6, 0.05]),
            Some(Phase::Retract)
        );
        assert_eq!(Phase::argmax(&[0.2; 5]), Some(Phase::Idle));
        assert_eq!(Phase::argmax(&[0.1, f32::NAN, 0.3, 0.3, 0.3]), None);
    }
}
