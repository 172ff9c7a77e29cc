//! The training objective of the paper's eq. 1, over the valid (non-padded) steps of a chunk:
//!
//!   L = alpha * L1(a_j, a*_j) + gamma * CE(pi_j, psi*_j) + delta * BCE(g_j, g*_j) + beta * KL(q || N(0, I))
//!
//! Each term is averaged the way LeRobot averages its L1 (sum over valid entries / their count),
//! which is the paper's sum over j up to a constant factor that the weights absorb. The BCE is on
//! the mixture probability g_j, never on one expert's logit; the CE supervises the gate (MoE only).

use candle_core::{D, Tensor};

use crate::act::{ChunkTarget, ModelOutput};
use crate::config::LossWeights;
use crate::error::{ModelError, Result};

/// Probabilities are clamped to [EPS, 1 - EPS] before the log so that a saturated gripper keeps a
/// finite loss and finite gradients.
pub const BCE_EPS: f64 = 1e-7;

/// The differentiable total and each term's value.
#[derive(Debug, Clone)]
pub struct Losses {
    pub total: Tensor,
    pub action_l1: f32,
    pub phase_ce: Option<f32>,
    pub gripper_bce: f32,
    pub kl: Option<f32>,
}

fn valid_mask(target: &ChunkTarget) -> Result<(Tensor, Tensor)> {
    let valid = (1.0 - &target.is_pad)?;
    let count = valid.sum_all()?.maximum(1.0)?;
    Ok((valid, count))
}

/// Mean absolute error over valid steps and action dimensions.
pub fn action_l1(actions: &Tensor, target: &ChunkTarget) -> Result<Tensor> {
    let (valid, count) = valid_mask(target)?;
    let dims = actions.dims()[2] as f64;
    let err = (actions - &target.actions)?
        .abs()?
        .broadcast_mul(&valid.unsqueeze(D::Minus1)?)?;
    Ok(err.sum_all()?.broadcast_div(&(count * dims)?)?)
}

/// Cross-entropy of the gate's logits (B, K, H) against the phase labels, over valid steps.
pub fn phase_cross_entropy(gate_logits: &Tensor, target: &ChunkTarget) -> Result<Tensor> {
    let (valid, count) = valid_mask(target)?;
    let log_probs = candle_nn::ops::log_softmax(gate_logits, D::Minus1)?;
    let picked = log_probs
        .gather(
            &target.phases.unsqueeze(D::Minus1)?.contiguous()?,
            D::Minus1,
        )?
        .squeeze(D::Minus1)?;
    Ok(picked
        .neg()?
        .mul(&valid)?
        .sum_all()?
        .broadcast_div(&count)?)
}

/// Binary cross-entropy of the mixture probability (B, K) against gripper commands in {0, 1}.
pub fn gripper_bce(prob: &Tensor, target: &ChunkTarget) -> Result<Tensor> {
    let (valid, count) = valid_mask(target)?;
    let p = prob.clamp(BCE_EPS, 1.0 - BCE_EPS)?;
    let g = &target.gripper;
    let per_step = ((g * p.log()?)? + (1.0 - g)?.mul(&(1.0 - &p)?.log()?)?)?.neg()?;
    Ok(per_step.mul(&valid)?.sum_all()?.broadcast_div(&count)?)
}

/// KL(N(mu, sigma^2) || N(0, I)), summed over the latent, averaged over the batch (LeRobot).
pub fn kl_divergence(mu: &Tensor, log_var: &Tensor) -> Result<Tensor> {
    let batch = mu.dims()[0] as f64;
    let per = ((1.0 + log_var)? - mu.sqr()? - log_var.exp()?)?;
    Ok(((per.sum_all()? * -0.5)? / batch)?)
}

/// The weighted sum of every term that applies to this output.
pub fn chunk_loss(
    output: &ModelOutput,
    target: &ChunkTarget,
    weights: &LossWeights,
) -> Result<Losses> {
    let head = &output.head;
    let scalar = |t: &Tensor| -> Result<f32> {
        let v = t.to_scalar::<f32>()?;
        if v.is_finite() {
            Ok(v)
        } else {
            Err(ModelError::NonFinite("the loss"))
        }
    };
    let l1 = action_l1(&head.actions, target)?;
    let bce = gripper_bce(&head.gripper_prob, target)?;
    let mut total = ((&l1 * weights.action_l1)? + (&bce * weights.gripper_bce)?)?;
    let phase_ce = match &head.gate_logits {
        Some(logits) => {
            let ce = phase_cross_entropy(logits, target)?;
            total = (total + (&ce * weights.phase_ce)?)?;
            Some(scalar(&ce)?)
        }
        None => None,
    };
    let kl = match &output.posterior {
        Some((mu, log_var)) => {
            let kl = kl_divergence(mu, log_var)?;
            total = (total + (&kl * weights.kl)?)?;
            Some(scalar(&kl)?)
        }
        None => None,
    };
    Ok(Losses {
        action_l1: scalar(&l1)?,
        phase_ce,
        gripper_bce: scalar(&bce)?,
        kl,
        total,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::heads::HeadOutput;
    use candle_core::{DType, Device};

    fn target() -> ChunkTarget {
        let dev = Device::Cpu;
        ChunkTarget {
            // B = 1, K = 3, last step padded.
            actions: Tensor::new(
                &[[[1f32, 0.0, -1.0], [0.5, 0.5, 0.5], [9.0, 9.0, 9.0]]],
                &dev,
            )
            .unwrap(),
            gripper: Tensor::new(&[[1f32, 0.0, 1.0]], &dev).unwrap(),
            phases: Tensor::new(&[[1u32, 3, 0]], &dev).unwrap(),
            is_pad: Tensor::new(&[[0f32, 0.0, 1.0]], &dev).unwrap(),
        }
    }

    fn value(t: &Tensor) -> f64 {
        t.to_scalar::<f32>().unwrap() as f64
    }

    #[test]
    fn l1_is_the_mean_over_valid_entries() {
        let pred = Tensor::new(
            &[[[0f32, 0.0, 0.0], [0.0, 1.0, 0.5], [0.0, 0.0, 0.0]]],
            &Device::Cpu,
        )
        .unwrap();
        // |1|+0+|-1| + 0.5+0.5+0 = 3 over 2 valid steps x 3 dims; the padded step's error of 27 is ignored.
        assert!((value(&action_l1(&pred, &target()).unwrap()) - 0.5).abs() < 1e-6);
    }

    #[test]
    fn cross_entropy_matches_hand_values() {
        let logits = Tensor::new(
            &[[
                [0f32, 1.0, 0.0, 0.0, 0.0],
                [2.0, 0.0, 0.0, 0.0, 0.0],
                [0.0, 0.0, 0.0, 0.0, 50.0],
            ]],
            &Device::Cpu,
        )
        .unwrap();
        let z1 = 4.0 + std::f64::consts::E;
        let z2 = 4.0 + (2.0f64).exp();
        let expected = (-(std::f64::consts::E / z1).ln() - (1.0 / z2).ln()) / 2.0;
        assert!((value(&phase_cross_entropy(&logits, &target()).unwrap()) - expected).abs() < 1e-5);
    }

    #[test]
    fn bce_is_on_the_mixture_probability() {
        let prob = Tensor::new(&[[0.8f32, 0.25, 0.0]], &Device::Cpu).unwrap();
        let expected = (-(0.8f64).ln() - (0.75f64).ln()) / 2.0;
        assert!((value(&gripper_bce(&prob, &target()).unwrap()) - expected).abs() < 1e-6);
        // A saturated wrong prediction stays finite.
        let wrong = Tensor::new(&[[0.0f32, 1.0, 0.5]], &Device::Cpu).unwrap();
        let v = value(&gripper_bce(&wrong, &target()).unwrap());
        // Both valid steps are fully wrong: about ln(1 / eps) each (f32 rounds 1 - eps slightly).
        assert!(
            v.is_finite() && (v - (1.0 / BCE_EPS).ln()).abs() < 0.2,
            "{v}"
        );
    }

    #[test]
    fn kl_matches_the_closed_form() {
        let dev = Device::Cpu;
        let mu = Tensor::new(&[[1f32, 0.0], [0.0, 2.0]], &dev).unwrap();
        let log_var = Tensor::new(&[[0f32, 1.0], [-1.0, 0.0]], &dev).unwrap();
        let e = std::f64::consts::E;
        let sample1 = -0.5 * ((1.0 - 1.0 - 1.0) + (1.0 + 1.0 - 0.0 - e));
        let sample2 = -0.5 * ((1.0 - 1.0 - 0.0 - 1.0 / e) + (1.0 + 0.0 - 4.0 - 1.0));
        assert!(
            (value(&kl_divergence(&mu, &log_var).unwrap()) - (sample1 + sample2) / 2.0).abs()
                < 1e-5
        );
        // At the prior the KL is zero.
        let zeros = Tensor::zeros((3, 4), DType::F32, &dev).unwrap();
        assert!(value(&kl_divergence(&zeros, &zeros).unwrap()).abs() < 1e-7);
    }

    #[test]
    fn weighted_total_combines_every_term() {
        let dev = Device::Cpu;
        let logits = Tensor::zeros((1, 3, 5), DType::F32, &dev).unwrap();
        let output = ModelOutput {
            head: HeadOutput {
                actions: Tensor::zeros((1, 3, 3), DType::F32, &dev).unwrap(),
                gripper_prob: Tensor::new(&[[0.5f32, 0.5, 0.5]], &dev).unwrap(),
                gate_logits: Some(logits.clone()),
                gate_probs: None,
                expert_actions: None,
                gripper_logit: None,
            },
            posterior: Some((
                Tensor::ones((1, 2), DType::F32, &dev).unwrap(),
                Tensor::zeros((1, 2), DType::F32, &dev).unwrap(),
            )),
        };
        let weights = LossWeights {
            action_l1: 2.0,
            phase_ce: 3.0,
            gripper_bce: 5.0,
            kl: 7.0,
        };
        let losses = chunk_loss(&output, &target(), &weights).unwrap();
        let l1 = 3.5 / 6.0; // (2 + 1.5) / 6
        let ce = (5f64).ln();
        let bce = (2f64).ln();
        let kl = 1.0; // 0.5 * (1 + 1)
        let expected = 2.0 * l1 + 3.0 * ce + 5.0 * bce + 7.0 * kl;
        assert!(
            (value(&losses.total) - expected).abs() < 1e-4,
            "{} vs {expected}",
            value(&losses.total)
        );
        assert!((losses.phase_ce.unwrap() as f64 - ce).abs() < 1e-5);
        assert!((losses.kl.unwrap() as f64 - kl).abs() < 1e-6);
    }
}
