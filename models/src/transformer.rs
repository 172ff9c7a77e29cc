//! LeRobot's post-norm `ACTEncoderLayer` and `ACTDecoderLayer` (pre_norm = False, ReLU).

use candle_core::Tensor;

use crate::config::ModelConfig;
use crate::error::Result;
use crate::fastconv::add_repeating;
use crate::layers::{LayerNorm, Linear, Mode, MultiHeadAttention, dropout};
use crate::params::Builder;

#[derive(Debug, Clone)]
struct FeedForward {
    linear1: Linear,
    linear2: Linear,
}

impl FeedForward {
    fn new(b: &mut Builder, name: &str, config: &ModelConfig, xavier: bool) -> Result<Self> {
        Ok(Self {
            linear1: Linear::new(
                b,
                &format!("{name}.linear1"),
                config.dim_model,
                config.dim_feedforward,
                xavier,
            )?,
            linear2: Linear::new(
                b,
                &format!("{name}.linear2"),
                config.dim_feedforward,
                config.dim_model,
                xavier,
            )?,
        })
    }

    fn forward(&self, x: &Tensor, p: f64, mode: &mut Mode) -> Result<Tensor> {
        let hidden = dropout(&self.linear1.forward_relu(x)?, p, mode)?;
        self.linear2.forward(&hidden)
    }

    /// `x + FFN(x)` at inference, the residual fused into the second layer's epilogue.
    fn forward_inference_residual(&self, x: &Tensor) -> Result<Tensor> {
        self.linear2
            .forward_residual(&self.linear1.forward_relu(x)?, x)
    }
}

/// The post-norm residual step: `norm(x + dropout(sublayer))`.
fn add_norm(
    norm: &LayerNorm,
    x: &Tensor,
    sublayer: &Tensor,
    p: f64,
    mode: &mut Mode,
) -> Result<Tensor> {
    norm.forward(&(x + dropout(sublayer, p, mode)?)?, mode.training)
}

/// `x = norm1(x + SelfAttn(x + pos, x + pos, x)); x = norm2(x + FFN(x))`.
#[derive(Debug, Clone)]
pub struct EncoderLayer {
    self_attn: MultiHeadAttention,
    ffn: FeedForward,
    norm1: LayerNorm,
    norm2: LayerNorm,
    dropout: f64,
}

impl EncoderLayer {
    pub fn new(b: &mut Builder, name: &str, config: &ModelConfig, xavier: bool) -> Result<Self> {
        let d = config.dim_model;
        Ok(Self {
            self_attn: MultiHeadAttention::new(
                b,
                &format!("{name}.self_attn"),
                d,
                config.n_heads,
                config.dropout,
                xavier,
            )?,
            ffn: FeedForward::new(b, name, config, xavier)?,
            norm1: LayerNorm::new(b, &format!("{name}.norm1"), d)?,
            norm2: LayerNorm::new(b, &format!("{name}.norm2"), d)?,
            dropout: config.dropout,
        })
    }

    /// x, pos: (B, S, D) (pos may broadcast over B); `key_padding` (B, S), 1.0 = padding.
    pub fn forward(
        &self,
        x: &Tensor,
        pos: &Tensor,
        key_padding: Option<&Tensor>,
        mode: &mut Mode,
    ) -> Result<Tensor> {
        if !mode.training && key_padding.is_none() {
            // The same maths without candle's elementwise passes (see `fastconv::add_repeating`).
            let qk = add_repeating(x, pos)?;
            let x = self.self_attn.forward_inference_residual(&qk, &qk, x, x)?;
            let x = self.norm1.forward(&x, false)?;
            let x = self.ffn.forward_inference_residual(&x)?;
            return self.norm2.forward(&x, false);
        }
        let qk = x.broadcast_add(pos)?;
        let attended = self.self_attn.forward(&qk, &qk, x, key_padding, mode)?;
        let x = add_norm(&self.norm1, x, &attended, self.dropout, mode)?;
        let fed = self.ffn.forward(&x, self.dropout, mode)?;
        add_norm(&self.norm2, &x, &fed, self.dropout, mode)
    }
}

/// Self-attention over the queries (query embedding on q and k), cross-attention to the encoder
/// memory (query embedding on q, memory embedding on k, raw memory as v), then the FFN.
#[derive(Debug, Clone)]
pub struct DecoderLayer {
    self_attn: MultiHeadAttention,
    cross_attn: MultiHeadAttention,
    ffn: FeedForward,
    norm1: LayerNorm,
    norm2: LayerNorm,
    norm3: LayerNorm,
    dropout: f64,
}

impl DecoderLayer {
    pub fn new(b: &mut Builder, name: &str, config: &ModelConfig) -> Result<Self> {
        let d = config.dim_model;
        Ok(Self {
            self_attn: MultiHeadAttention::new(
                b,
                &format!("{name}.self_attn"),
                d,
                config.n_heads,
                config.dropout,
                true,
            )?,
            cross_attn: MultiHeadAttention::new(
                b,
                &format!("{name}.multihead_attn"),
                d,
                config.n_heads,
                config.dropout,
                true,
            )?,
            ffn: FeedForward::new(b, name, config, true)?,
            norm1: LayerNorm::new(b, &format!("{name}.norm1"), d)?,
            norm2: LayerNorm::new(b, &format!("{name}.norm2"), d)?,
            norm3: LayerNorm::new(b, &format!("{name}.norm3"), d)?,
            dropout: config.dropout,
        })
    }

    pub fn forward(
        &self,
        x: &Tensor,
        memory: &Tensor,
        query_pos: &Tensor,
        memory_pos: &Tensor,
        mode: &mut Mode,
    ) -> Result<Tensor> {
        if !mode.training {
            let qk = add_repeating(x, query_pos)?;
            let x = self.self_attn.forward_inference_residual(&qk, &qk, x, x)?;
            let x = self.norm1.forward(&x, false)?;
            return self.cross_and_feed_forward(&x, memory, query_pos, memory_pos);
        }
        let qk = x.broadcast_add(query_pos)?;
        let attended = self.self_attn.forward(&qk, &qk, x, None, mode)?;
        let x = add_norm(&self.norm1, x, &attended, self.dropout, mode)?;
        let q = x.broadcast_add(query_pos)?;
        let k = memory.broadcast_add(memory_pos)?;
        let crossed = self.cross_attn.forward(&q, &k, memory, None, mode)?;
        let x = add_norm(&self.norm2, &x, &crossed, self.dropout, mode)?;
        let fed = self.ffn.forward(&x, self.dropout, mode)?;
        add_norm(&self.norm3, &x, &fed, self.dropout, mode)
    }

    /// [`Self::forward`] at inference for the first layer, whose input is ACT's zero queries.
    /// Self-attention over zeros has the value projection's bias as every value, and attention
    /// weights sum to one, so its output is `out_proj(v_bias)` for every query whatever the
    /// scores: the same vector, computed once instead of two (k x D x D) products and k x k scores.
    pub fn forward_from_zeros(
        &self,
        batch: usize,
        queries: usize,
        memory: &Tensor,
        query_pos: &Tensor,
        memory_pos: &Tensor,
    ) -> Result<Tensor> {
        let d = memory.dims()[2];
        let x = self
            .norm1
            .forward(&self.self_attn.output_for_zero_values()?, false)?
            .broadcast_as((batch, queries, d))?
            .contiguous()?;
        self.cross_and_feed_forward(&x, memory, query_pos, memory_pos)
    }

    /// Inference: cross-attention to the memory and the FFN, each with its residual and norm.
    fn cross_and_feed_forward(
        &self,
        x: &Tensor,
        memory: &Tensor,
        query_pos: &Tensor,
        memory_pos: &Tensor,
    ) -> Result<Tensor> {
        let q = add_repeating(x, query_pos)?;
        let k = add_repeating(memory, memory_pos)?;
        let x = self
            .cross_attn
            .forward_inference_residual(&q, &k, memory, x)?;
        let x = self.norm2.forward(&x, false)?;
        let x = self.ffn.forward_inference_residual(&x)?;
        self.norm3.forward(&x, false)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::{Preset, Variant};
    use candle_core::Device;

    /// The inference paths (fused residuals, parallel heads, in-place softmax) compute the same
    /// layers as the differentiable ones; with dropout off the two must agree.
    #[test]
    fn inference_layers_equal_the_differentiable_layers() {
        let dev = Device::Cpu;
        let mut config = ModelConfig::preset(Preset::Tiny, Variant::Act);
        config.dropout = 0.0;
        let d = config.dim_model;
        let mut b = Builder::init(5, &dev);
        let _ = EncoderLayer::new(&mut b, "e", &config, true).unwrap();
        let _ = DecoderLayer::new(&mut b, "d", &config).unwrap();
        let store = b.finish().unwrap();
        let mut b = Builder::load(store.tensors(), &dev).for_inference();
        let encoder = EncoderLayer::new(&mut b, "e", &config, true).unwrap();
        let decoder = DecoderLayer::new(&mut b, "d", &config).unwrap();
        let x = Tensor::randn(0f32, 1.0, (2, 7, d), &dev).unwrap();
        let pos = Tensor::randn(0f32, 1.0, (1, 7, d), &dev).unwrap();
        let queries = Tensor::randn(0f32, 1.0, (2, 5, d), &dev).unwrap();
        let query_pos = Tensor::randn(0f32, 1.0, (1, 5, d), &dev).unwrap();
        let fast = encoder
            .forward(&x, &pos, None, &mut Mode::inference())
            .unwrap();
        let reference = encoder
            .forward(&x, &pos, None, &mut Mode::training(1))
            .unwrap();
        let diff = crate::max_abs_diff(&fast, &reference);
        assert!(diff < 1e-5, "encoder: {diff}");
        let fast = decoder
            .forward(&queries, &x, &query_pos, &pos, &mut Mode::inference())
            .unwrap();
        let reference = decoder
            .forward(&queries, &x, &query_pos, &pos, &mut Mode::training(1))
            .unwrap();
        let diff = crate::max_abs_diff(&fast, &reference);
        assert!(diff < 1e-5, "decoder: {diff}");
        assert_eq!(fast.dims(), &[2, 5, d]);
        // ACT's first decoder layer sees zero queries: the shortcut equals the full layer.
        let zeros = queries.zeros_like().unwrap();
        let shortcut = decoder
            .forward_from_zeros(2, 5, &x, &query_pos, &pos)
            .unwrap();
        let full = decoder
            .forward(&zeros, &x, &query_pos, &pos, &mut Mode::training(1))
            .unwrap();
        let diff = crate::max_abs_diff(&shortcut, &full);
        assert!(diff < 1e-5, "zero queries: {diff}");
    }
}
