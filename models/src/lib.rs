//! surgmoe-models: the MoE-ACT policy, its ACT baseline and the PhaseNet gating model, their losses,
//! checkpoints and inference API.

use surgmoe_shared::{NUM_PHASES, Phase};

pub mod act;
pub mod backbone;
pub mod checkpoint;
pub mod config;
#[cfg(not(target_arch = "wasm32"))]
pub mod dataset;
pub mod ensemble;
pub mod error;
pub mod fastconv;
pub mod hashinit;
pub mod heads;
pub mod layers;
pub mod lerobot;
pub mod loss;
pub mod params;
pub mod phasenet;
pub mod plot;
pub mod policy;
pub mod position;
pub use surgmoe_shared::rng;
#[cfg(not(target_arch = "wasm32"))]
pub mod synthetic;
#[cfg(not(target_arch = "wasm32"))]
pub mod train;
pub mod transformer;

pub use error::{ModelError, Result};

/// Number of experts in the phase-aware MoE block: one per task phase (H in the paper).
pub const NUM_EXPERTS: usize = NUM_PHASES;

/// Index of the largest value (the first on ties); 0 for an empty slice.
pub fn argmax(values: &[f32]) -> usize {
    let mut best = 0;
    for (i, v) in values.iter().enumerate() {
        if *v > values[best] {
            best = i;
        }
    }
    best
}

/// The phase each expert is supervised towards, in gate-output order.
pub fn expert_phases() -> [Phase; NUM_EXPERTS] {
    Phase::ALL
}

/// Largest absolute value of a tensor (test helper).
#[cfg(test)]
pub(crate) fn max_abs(t: &candle_core::Tensor) -> f32 {
    t.abs()
        .and_then(|t| t.max_all())
        .and_then(|t| t.to_scalar::<f32>())
        .unwrap_or(f32::INFINITY)
}

/// Largest absolute difference of two same-shaped tensors (test helper; infinite if they differ).
#[cfg(test)]
pub(crate) fn max_abs_diff(a: &candle_core::Tensor, b: &candle_core::Tensor) -> f32 {
    a.sub(b).map_or(f32::INFINITY, |d| max_abs(&d))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_expert_per_phase_in_id_order() {
        for (index, phase) in expert_phases().iter().enumerate() {
            assert_eq!(usize::from(phase.id()), index);
        }
    }
}
