//! What sits on the decoder tokens h_j: the paper's phase-aware MoE block, or ACT's single heads.
//!
//! MoE (H = 5 experts, one per phase):
//!   mu_{h,j} = W2_h relu(W1_h h_j + b1_h) + b2_h        action expert h (D -> D -> 3)
//!   nu_{h,j} = w_h . h_j + c_h                           gripper expert h (D -> 1, a logit)
//!   pi_{.,j} = softmax(G2 relu(G1 h_j + g1) + g2)        gating network (D -> D -> H)
//!   a_j = sum_h pi_{h,j} mu_{h,j},   g_j = sum_h pi_{h,j} sigmoid(nu_{h,j})
//! The gripper mixture is a mixture of Bernoulli probabilities, so the BCE is taken on g_j itself.

use candle_core::{D, Tensor};

use crate::NUM_EXPERTS;
use crate::config::{ModelConfig, Variant};
use crate::error::Result;
use crate::layers::{Linear, softmax_last};
use crate::params::Builder;

#[derive(Debug, Clone)]
pub struct Mlp {
    first: Linear,
    second: Linear,
}

impl Mlp {
    /// Named like torch's `nn.Sequential(Linear, ReLU, Linear)`: `{name}.0` and `{name}.2`.
    fn new(b: &mut Builder, name: &str, dims: (usize, usize, usize)) -> Result<Self> {
        Ok(Self {
            first: Linear::new(b, &format!("{name}.0"), dims.0, dims.1, false)?,
            second: Linear::new(b, &format!("{name}.2"), dims.1, dims.2, false)?,
        })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.second.forward(&self.first.forward(x)?.relu()?)
    }
}

/// Everything a head produces for a batch of decoder outputs (B, K, D).
#[derive(Debug, Clone)]
pub struct HeadOutput {
    /// Mixture action a_j, normalised units: (B, K, action_dim).
    pub actions: Tensor,
    /// Mixture gripper probability g_j: (B, K).
    pub gripper_prob: Tensor,
    /// Gate logits and probabilities pi_j: (B, K, H); MoE only.
    pub gate_logits: Option<Tensor>,
    pub gate_probs: Option<Tensor>,
    /// Per-expert actions mu_{h,j}: (B, K, H, action_dim); MoE only.
    pub expert_actions: Option<Tensor>,
    /// The gripper head's logit (B, K); ACT only (LeRobot's fourth action channel).
    pub gripper_logit: Option<Tensor>,
}

#[derive(Debug, Clone)]
pub enum Head {
    Moe {
        action_experts: Vec<Mlp>,
        gripper_experts: Vec<Linear>,
        gate: Mlp,
    },
    Act {
        action: Linear,
        gripper: Linear,
    },
}

impl Head {
    pub fn new(b: &mut Builder, config: &ModelConfig) -> Result<Self> {
        let d = config.dim_model;
        let a = config.action_dim;
        match config.variant {
            Variant::MoeAct => {
                let action_experts = (0..NUM_EXPERTS)
                    .map(|h| Mlp::new(b, &format!("model.moe.action_experts.{h}"), (d, d, a)))
                    .collect::<Result<Vec<_>>>()?;
                let gripper_experts = (0..NUM_EXPERTS)
                    .map(|h| Linear::new(b, &format!("model.moe.gripper_experts.{h}"), d, 1, false))
                    .collect::<Result<Vec<_>>>()?;
                let gate = Mlp::new(b, "model.moe.gate", (d, d, NUM_EXPERTS))?;
                Ok(Self::Moe {
                    action_experts,
                    gripper_experts,
                    gate,
                })
            }
            Variant::Act => Ok(Self::Act {
                action: Linear::new(b, "model.action_head", d, a, false)?,
                gripper: Linear::new(b, "model.gripper_head", d, 1, false)?,
            }),
        }
    }

    pub fn forward(&self, hidden: &Tensor, training: bool) -> Result<HeadOutput> {
        match self {
            Self::Act { action, gripper } => {
                let logit = gripper.forward(hidden)?.squeeze(D::Minus1)?;
                Ok(HeadOutput {
                    actions: action.forward(hidden)?,
                    gripper_prob: candle_nn::ops::sigmoid(&logit)?,
                    gate_logits: None,
                    gate_probs: None,
                    expert_actions: None,
                    gripper_logit: Some(logit),
                })
            }
            Self::Moe {
                action_experts,
                gripper_experts,
                gate,
            } => {
                let gate_logits = gate.forward(hidden)?;
                let gate_probs = softmax_last(&gate_logits, training)?;
                // (B, K, H, A): every expert's action for every step.
                let mus = action_experts
                    .iter()
                    .map(|e| e.forward(hidden))
                    .collect::<Result<Vec<_>>>()?;
                let expert_actions = Tensor::stack(&mus, 2)?;
                // (B, K, H): every expert's gripper logit.
                let nus = gripper_experts
                    .iter()
                    .map(|e| e.forward(hidden))
                    .collect::<Result<Vec<_>>>()?;
                let expert_logits = Tensor::cat(&nus, D::Minus1)?;
                let actions = expert_actions
                    .broadcast_mul(&gate_probs.unsqueeze(D::Minus1)?)?
                    .sum(2)?;
                let gripper_prob = candle_nn::ops::sigmoid(&expert_logits)?
                    .mul(&gate_probs)?
                    .sum(D::Minus1)?;
                Ok(HeadOutput {
                    actions,
                    gripper_prob,
                    gate_logits: Some(gate_logits),
                    gate_probs: Some(gate_probs),
                    expert_actions: Some(expert_actions),
                    gripper_logit: None,
                })
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Preset;
    use candle_core::Device;

    /// The mixture equations recomputed by hand from the experts' own outputs.
    #[test]
    fn moe_outputs_are_the_paper_mixtures() {
        let dev = Device::Cpu;
        let config = ModelConfig::preset(Preset::Tiny, Variant::MoeAct);
        let mut b = Builder::init(11, &dev);
        let head = Head::new(&mut b, &config).unwrap();
        let hidden = Tensor::randn(0f32, 1.0, (2, 3, config.dim_model), &dev).unwrap();
        let out = head.forward(&hidden, false).unwrap();
        assert_eq!(out.actions.dims(), &[2, 3, 3]);
        assert_eq!(out.gripper_prob.dims(), &[2, 3]);
        let Head::Moe {
            action_experts,
            gripper_experts,
            gate,
        } = &head
        else {
            panic!("not MoE")
        };
        let probs: Vec<Vec<Vec<f32>>> = out.gate_probs.unwrap().to_vec3().unwrap();
        let logits: Vec<Vec<Vec<f32>>> = gate.forward(&hidden).unwrap().to_vec3().unwrap();
        let actions: Vec<Vec<Vec<f32>>> = out.actions.to_vec3().unwrap();
        let grip: Vec<Vec<f32>> = out.gripper_prob.to_vec2().unwrap();
        let mus: Vec<Vec<Vec<Vec<f32>>>> = action_experts
            .iter()
            .map(|e| e.forward(&hidden).unwrap().to_vec3().unwrap())
            .collect();
        let nus: Vec<Vec<Vec<Vec<f32>>>> = gripper_experts
            .iter()
            .map(|e| e.forward(&hidden).unwrap().to_vec3().unwrap())
            .collect();
        for bi in 0..2 {
            for j in 0..3 {
                let max = logits[bi][j].iter().cloned().fold(f32::MIN, f32::max);
                let z: f32 = logits[bi][j].iter().map(|l| (l - max).exp()).sum();
                let mut mix = [0f32; 3];
                let mut g = 0f32;
                for h in 0..NUM_EXPERTS {
                    let pi = (logits[bi][j][h] - max).exp() / z;
                    assert!((probs[bi][j][h] - pi).abs() < 1e-6);
                    for (a, m) in mix.iter_mut().zip(&mus[h][bi][j]) {
                        *a += pi * m;
                    }
                    g += pi / (1.0 + (-nus[h][bi][j][0]).exp());
                }
                for (a, e) in actions[bi][j].iter().zip(mix) {
                    assert!((a - e).abs() < 1e-5);
                }
                assert!((grip[bi][j] - g).abs() < 1e-6);
                assert!((probs[bi][j].iter().sum::<f32>() - 1.0).abs() < 1e-5);
            }
        }
    }
}
