//! surgmoe-models: the MoE-ACT policy, its ACT baseline and the PhaseNet gating model, their losses,
//! checkpoints and inference API.

use surgmoe_shared::{NUM_PHASES, Phase};

pub mod act;
pub mod backbone;
pub mod batchnorm;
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
pub mod saliency;
pub use surgmoe_shared::rng;
#[cfg(not(target_arch = "wasm32"))]
pub mod synthetic;
pub mod threads;
#[cfg(not(target_arch = "wasm32"))]
pub mod train;
pub mod transformer;
pub mod winograd;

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

/// candle's own 3x3 stride-2 max pool with padding 1 on non-negative NCHW values: the reference
/// both of our pools are checked against (test helper).
#[cfg(test)]
pub(crate) fn reference_max_pool_3x3_s2(x: &candle_core::Tensor) -> candle_core::Tensor {
    x.pad_with_zeros(2, 1, 1)
        .and_then(|x| x.pad_with_zeros(3, 1, 1))
        .and_then(|x| x.max_pool2d_with_stride(3, 2))
        .expect("candle pools a padded 4-D tensor")
}

/// A non-negative (post-ReLU) random NCHW tensor (test helper).
#[cfg(test)]
pub(crate) fn random_relu_nchw(dims: (usize, usize, usize, usize)) -> candle_core::Tensor {
    candle_core::Tensor::randn(0f32, 1.0, dims, &candle_core::Device::Cpu)
        .and_then(|x| x.relu())
        .expect("a random tensor")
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
