//! The building blocks shared by the networks: linear layers, layer norm, dropout and torch's
//! `nn.MultiheadAttention` (packed `in_proj_weight`, rows in q, k, v order).

use candle_core::{CpuStorage, D, InplaceOp1, Layout, Tensor};
use rayon::prelude::*;

use crate::error::Result;
use crate::params::{Builder, Init};
use crate::rng::Rng;

/// Training or inference, with the random stream for dropout.
#[derive(Debug)]
pub struct Mode {
    pub training: bool,
    pub rng: Rng,
}

impl Mode {
    pub fn inference() -> Self {
        Self {
            training: false,
            rng: Rng::new(0),
        }
    }

    pub fn training(seed: u64) -> Self {
        Self {
            training: true,
            rng: Rng::new(seed),
        }
    }
}

/// Inverted dropout with a mask from the seeded stream (identity at inference).
pub fn dropout(x: &Tensor, p: f64, mode: &mut Mode) -> Result<Tensor> {
    if !mode.training || p <= 0.0 {
        return Ok(x.clone());
    }
    let keep = 1.0 - p;
    let scale = (1.0 / keep) as f32;
    let mask: Vec<f32> = (0..x.elem_count())
        .map(|_| {
            if mode.rng.uniform() < keep {
                scale
            } else {
                0.0
            }
        })
        .collect();
    let mask = Tensor::from_vec(mask, x.dims(), x.device())?;
    Ok(x.mul(&mask)?)
}

/// Softmax over the last dimension: candle's fused kernel at inference, differentiable ops in training.
pub fn softmax_last(x: &Tensor, training: bool) -> Result<Tensor> {
    if training {
        Ok(candle_nn::ops::softmax(x, D::Minus1)?)
    } else {
        Ok(candle_nn::ops::softmax_last_dim(&x.contiguous()?)?)
    }
}

/// Differentiable convolution for training. candle 0.11's conv2d backward derives one output
/// padding from the height only, so a strided convolution whose input has an odd height and an even
/// width (or the reverse) fails in backward. Those cases run at stride 1 and keep every second
/// output (the same values torch's strided convolution produces).
pub fn conv2d_train(x: &Tensor, weight: &Tensor, stride: usize, padding: usize) -> Result<Tensor> {
    let (_, _, h, w) = x.dims4()?;
    if stride == 1 || h % 2 == w % 2 {
        return Ok(x.conv2d(weight, padding, stride, 1, 1)?);
    }
    let full = x.conv2d(weight, padding, 1, 1, 1)?;
    let keep_even = |t: &Tensor, axis: usize| -> Result<Tensor> {
        let size = t.dims()[axis];
        let t = if size % 2 == 1 {
            t.pad_with_zeros(axis, 0, 1)?
        } else {
            t.clone()
        };
        let mut shape = t.dims().to_vec();
        shape[axis] = size.div_ceil(2);
        shape.insert(axis + 1, 2);
        Ok(t.reshape(shape)?
            .narrow(axis + 1, 0, 1)?
            .squeeze(axis + 1)?)
    };
    let out = keep_even(&keep_even(&full, 2)?, 3)?;
    if stride == 2 {
        Ok(out)
    } else {
        Err(crate::error::ModelError::InvalidInput(format!(
            "stride {stride} with mixed-parity input is not supported"
        )))
    }
}

/// `nn.Linear`: weight [out, in], bias [out].
#[derive(Debug, Clone)]
pub struct Linear {
    pub weight: Tensor,
    pub bias: Option<Tensor>,
    /// Inference builders only: the contiguous transpose (the gemm runs ~25 % faster on it).
    weight_t: Option<Tensor>,
}

impl Linear {
    pub fn new(
        b: &mut Builder,
        name: &str,
        in_dim: usize,
        out_dim: usize,
        xavier: bool,
    ) -> Result<Self> {
        let weight_init = Init::matrix(in_dim, out_dim, xavier);
        let weight = b.param(&format!("{name}.weight"), &[out_dim, in_dim], weight_init)?;
        let bias = b.param(
            &format!("{name}.bias"),
            &[out_dim],
            Init::TorchDefault { fan_in: in_dim },
        )?;
        Self::from_tensors(b, weight, Some(bias))
    }

    pub fn from_tensors(b: &Builder, weight: Tensor, bias: Option<Tensor>) -> Result<Self> {
        let weight_t = if b.is_inference() {
            Some(weight.t()?.contiguous()?.detach())
        } else {
            None
        };
        Ok(Self {
            weight,
            bias,
            weight_t,
        })
    }

    pub fn out_dim(&self) -> usize {
        self.weight.dims()[0]
    }

    /// x: (..., in) -> (..., out); flattened to 2-D so that the gemm sees one large product.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.forward_then(x, false, None)
    }

    /// `relu(forward(x))`; in an inference build the bias and the ReLU are one fused pass.
    pub fn forward_relu(&self, x: &Tensor) -> Result<Tensor> {
        self.forward_then(x, true, None)
    }

    /// `forward(x) + residual` (residual shaped like the output); fused in an inference build.
    pub fn forward_residual(&self, x: &Tensor, residual: &Tensor) -> Result<Tensor> {
        self.forward_then(x, false, Some(residual))
    }

    fn forward_then(&self, x: &Tensor, relu: bool, residual: Option<&Tensor>) -> Result<Tensor> {
        let dims = x.dims().to_vec();
        let in_dim = dims[dims.len() - 1];
        let rows: usize = dims[..dims.len() - 1].iter().product();
        let flat = x.reshape((rows, in_dim))?;
        let flat_residual = residual
            .map(|r| r.reshape((rows, self.out_dim())))
            .transpose()?;
        let y = match (&self.weight_t, &self.bias) {
            // Inference build: no gradients needed, so the epilogue may leave candle's graph.
            (Some(t), Some(bias)) => {
                crate::fastconv::bias_epilogue(flat.matmul(t)?, bias, flat_residual.as_ref(), relu)?
            }
            (weight_t, bias) => {
                let y = match weight_t {
                    Some(t) => flat.matmul(t)?,
                    None => flat.matmul(&self.weight.t()?)?,
                };
                let y = match bias {
                    Some(bias) => y.broadcast_add(bias)?,
                    None => y,
                };
                let y = match &flat_residual {
                    Some(r) => (y + r)?,
                    None => y,
                };
                Self::maybe_relu(y, relu)?
            }
        };
        let mut out_dims = dims;
        let last = out_dims.len() - 1;
        out_dims[last] = self.out_dim();
        Ok(y.reshape(out_dims)?)
    }

    fn maybe_relu(y: Tensor, relu: bool) -> Result<Tensor> {
        Ok(if relu { y.relu()? } else { y })
    }
}

/// `nn.LayerNorm` over the last dimension, eps 1e-5.
#[derive(Debug, Clone)]
pub struct LayerNorm {
    weight: Tensor,
    bias: Tensor,
}

pub const LAYER_NORM_EPS: f64 = 1e-5;

impl LayerNorm {
    pub fn new(b: &mut Builder, name: &str, dim: usize) -> Result<Self> {
        Ok(Self {
            weight: b.param(&format!("{name}.weight"), &[dim], Init::Constant(1.0))?,
            bias: b.param(&format!("{name}.bias"), &[dim], Init::Constant(0.0))?,
        })
    }

    pub fn forward(&self, x: &Tensor, training: bool) -> Result<Tensor> {
        if training {
            let mean = x.mean_keepdim(D::Minus1)?;
            let centred = x.broadcast_sub(&mean)?;
            let var = centred.sqr()?.mean_keepdim(D::Minus1)?;
            let normed = centred.broadcast_div(&(var + LAYER_NORM_EPS)?.sqrt()?)?;
            Ok(normed
                .broadcast_mul(&self.weight)?
                .broadcast_add(&self.bias)?)
        } else {
            Ok(candle_nn::ops::layer_norm(
                &x.contiguous()?,
                &self.weight,
                &self.bias,
                LAYER_NORM_EPS as f32,
            )?)
        }
    }
}

/// torch `nn.MultiheadAttention(D, heads)`, batch-first here (the maths is the same).
#[derive(Debug, Clone)]
pub struct MultiHeadAttention {
    q: Linear,
    k: Linear,
    v: Linear,
    out: Linear,
    heads: usize,
    dropout: f64,
}

impl MultiHeadAttention {
    /// `xavier_out`: LeRobot re-initialises every matrix inside its transformer with Xavier, the
    /// output projection included; elsewhere torch's default applies.
    pub fn new(
        b: &mut Builder,
        name: &str,
        dim: usize,
        heads: usize,
        dropout: f64,
        xavier_out: bool,
    ) -> Result<Self> {
        // torch: xavier_uniform_ on the packed [3D, D] weight, zero biases.
        let in_w = b.param(
            &format!("{name}.in_proj_weight"),
            &[3 * dim, dim],
            Init::XavierUniform {
                fan_in: dim,
                fan_out: 3 * dim,
            },
        )?;
        let in_b = b.param(
            &format!("{name}.in_proj_bias"),
            &[3 * dim],
            Init::Constant(0.0),
        )?;
        let out_init = Init::matrix(dim, dim, xavier_out);
        let out_w = b.param(&format!("{name}.out_proj.weight"), &[dim, dim], out_init)?;
        let out_b = b.param(
            &format!("{name}.out_proj.bias"),
            &[dim],
            Init::Constant(0.0),
        )?;
        let part = |t: &Tensor, i: usize| t.narrow(0, i * dim, dim);
        Ok(Self {
            q: Linear::from_tensors(b, part(&in_w, 0)?, Some(part(&in_b, 0)?))?,
            k: Linear::from_tensors(b, part(&in_w, 1)?, Some(part(&in_b, 1)?))?,
            v: Linear::from_tensors(b, part(&in_w, 2)?, Some(part(&in_b, 2)?))?,
            out: Linear::from_tensors(b, out_w, Some(out_b))?,
            heads,
            dropout,
        })
    }

    /// query (B, Sq, D), key/value (B, Sk, D); `key_padding` (B, Sk) holds 1.0 where a key is padding.
    pub fn forward(
        &self,
        query: &Tensor,
        key: &Tensor,
        value: &Tensor,
        key_padding: Option<&Tensor>,
        mode: &mut Mode,
    ) -> Result<Tensor> {
        self.out
            .forward(&self.attend(query, key, value, key_padding, mode)?)
    }

    /// `residual + forward(..)` at inference (no dropout in between), the addition fused into the
    /// output projection's epilogue.
    pub fn forward_inference_residual(
        &self,
        query: &Tensor,
        key: &Tensor,
        value: &Tensor,
        residual: &Tensor,
    ) -> Result<Tensor> {
        self.out.forward_residual(
            &self.attend(query, key, value, None, &mut Mode::inference())?,
            residual,
        )
    }

    /// The output for values that are all zero before the value projection: each head's
    /// context is then the value bias (attention weights sum to one), so the result is
    /// `out_proj(v_bias)`, (1, 1, D), whatever the queries and keys.
    pub fn output_for_zero_values(&self) -> Result<Tensor> {
        let dim = self.out.out_dim();
        let context = match &self.v.bias {
            Some(bias) => bias.reshape((1, 1, dim))?,
            None => Tensor::zeros(
                (1, 1, dim),
                candle_core::DType::F32,
                self.out.weight.device(),
            )?,
        };
        self.out.forward(&context)
    }

    /// Everything up to the output projection: the heads' contexts side by side, (B, Sq, D).
    fn attend(
        &self,
        query: &Tensor,
        key: &Tensor,
        value: &Tensor,
        key_padding: Option<&Tensor>,
        mode: &mut Mode,
    ) -> Result<Tensor> {
        let (batch, q_len, dim) = query.dims3()?;
        let k_len = key.dims()[1];
        let head_dim = dim / self.heads;
        let scale = 1.0 / (head_dim as f64).sqrt();
        if !mode.training && key_padding.is_none() {
            // Three independent products: side by side on the two cores, each product keeps
            // one core busier than one product split over both (measured 15-25 % faster).
            let (q, (k, v)) = rayon::join(
                || self.q.forward(query),
                || rayon::join(|| self.k.forward(key), || self.v.forward(value)),
            );
            let (q, k, v) = (q?, k?, v?);
            return attend_inference(&q, &k, &v, self.heads, scale as f32);
        }
        let split = |x: Tensor, len: usize| -> Result<Tensor> {
            Ok(x.reshape((batch, len, self.heads, head_dim))?
                .transpose(1, 2)?
                .contiguous()?)
        };
        let q = split((self.q.forward(query)? * scale)?, q_len)?;
        let k = split(self.k.forward(key)?, k_len)?;
        let v = split(self.v.forward(value)?, k_len)?;
        let mut scores = q.matmul(&k.t()?)?;
        if let Some(pad) = key_padding {
            // A large negative bias instead of -inf: identical after softmax, and gradients stay finite.
            let bias = (pad.reshape((batch, 1, 1, k_len))? * -1e9)?;
            scores = scores.broadcast_add(&bias)?;
        }
        let probs = softmax_last(&scores, mode.training)?;
        let probs = dropout(&probs, self.dropout, mode)?;
        let context = probs
            .matmul(&v)?
            .transpose(1, 2)?
            .reshape((batch, q_len, dim))?;
        Ok(context)
    }
}

/// Scaled dot-product attention at inference on projected q (B, Sq, D), k and v (B, Sk, D).
/// Every (batch, head) pair is its own parallel task on strided views of the projections, so there
/// are no head-split copies, and the scale is folded into an in-place softmax. candle's batched
/// matmul would run the heads one after another, each too small to keep both cores busy.
fn attend_inference(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    heads: usize,
    scale: f32,
) -> Result<Tensor> {
    let (batch, _, dim) = q.dims3()?;
    let head_dim = dim / heads;
    let contexts = (0..batch * heads)
        .into_par_iter()
        .map(|pair| -> Result<Tensor> {
            let (b, h) = (pair / heads, pair % heads);
            let head = |t: &Tensor| t.get(b)?.narrow(1, h * head_dim, head_dim);
            let scores = head(q)?.matmul(&head(k)?.t()?)?;
            scores.inplace_op1(&ScaledSoftmax { scale })?;
            Ok(scores.matmul(&head(v)?)?)
        })
        .collect::<Result<Vec<_>>>()?;
    let rows = contexts
        .chunks(heads)
        .map(|per_head| Tensor::cat(per_head, 1))
        .collect::<candle_core::Result<Vec<_>>>()?;
    Ok(Tensor::stack(&rows, 0)?)
}

/// `softmax(scale * x)` over the rows of a fresh, contiguous score matrix, in place.
struct ScaledSoftmax {
    scale: f32,
}

impl InplaceOp1 for ScaledSoftmax {
    fn name(&self) -> &'static str {
        "scaled-softmax"
    }

    fn cpu_fwd(&self, storage: &mut CpuStorage, layout: &Layout) -> candle_core::Result<()> {
        let scores = crate::fastconv::contiguous_f32_mut(storage, layout, "the softmax")?;
        let row_len = layout.dims().last().copied().unwrap_or(1).max(1);
        for row in scores.chunks_mut(row_len) {
            let max = eight_lanes(row, f32::NEG_INFINITY, f32::max);
            for x in row.iter_mut() {
                *x = exp_non_positive((*x - max) * self.scale);
            }
            let inv = 1.0 / eight_lanes(row, 0.0, |a, b| a + b);
            for x in row.iter_mut() {
                *x *= inv;
            }
        }
        Ok(())
    }
}

/// A reduction over eight independent lanes, then across them: an ordered fold is one long
/// dependency chain that the compiler may not reorder (floating point), eight lanes vectorise.
fn eight_lanes(values: &[f32], init: f32, op: impl Fn(f32, f32) -> f32) -> f32 {
    let mut lanes = [init; 8];
    let chunks = values.chunks_exact(8);
    let rest = chunks.remainder();
    for chunk in chunks {
        for (lane, &x) in lanes.iter_mut().zip(chunk) {
            *lane = op(*lane, x);
        }
    }
    rest.iter()
        .fold(lanes.into_iter().fold(init, &op), |acc, &x| op(acc, x))
}

/// `exp(x)` for x <= 0 (softmax arguments after the maximum is subtracted), within 2e-7 relative
/// of `f32::exp` and free of branches and library calls, so that a loop over it vectorises (libm's
/// `expf` was a third of the attention's softmax). Cephes' single-precision method: x = n ln 2 + r
/// with |r| <= ln 2 / 2, a degree-6 polynomial for exp(r), and 2^n put into the exponent bits.
pub fn exp_non_positive(x: f32) -> f32 {
    const LOG2_E: f32 = std::f32::consts::LOG2_E;
    // ln 2 in two parts, so that n * LN2_HI is exact.
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    // Adding and subtracting 1.5 * 2^23 rounds to the nearest integer without `round()`.
    const ROUNDER: f32 = 12_582_912.0;
    let x = x.clamp(-87.0, 0.0);
    let n = (x * LOG2_E + ROUNDER) - ROUNDER;
    let r = x - n * LN2_HI - n * LN2_LO;
    // Plain multiply-adds: `mul_add` is a library call without FMA in the target features.
    let p = 1.987_569_2e-4_f32;
    let p = p * r + 1.398_2e-3;
    let p = p * r + 8.333_452e-3;
    let p = p * r + 4.166_579_6e-2;
    let p = p * r + 1.666_666_5e-1;
    let p = p * r + 0.5;
    let p = p * r * r + r + 1.0;
    // 2^n from its biased exponent n + 127 in [1, 127], taken from the mantissa of
    // 2^23 + (n + 127) by bit operations only (an `as` cast saturates, which does not vectorise).
    let biased = (n + 127.0 + 8_388_608.0).to_bits() - 0x4B00_0000;
    f32::from_bits(biased << 23) * p
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn linear_and_layer_norm_match_hand_values() {
        let dev = Device::Cpu;
        let w = Tensor::new(&[[1f32, 2.0], [0.0, -1.0], [0.5, 0.5]], &dev).unwrap();
        let b = Tensor::new(&[0.1f32, 0.2, 0.3], &dev).unwrap();
        let lin = Linear::from_tensors(&Builder::init(0, &dev), w, Some(b)).unwrap();
        let y = lin
            .forward(&Tensor::new(&[[[1f32, 1.0]]], &dev).unwrap())
            .unwrap();
        assert_eq!(y.dims(), &[1, 1, 3]);
        let y: Vec<f32> = y.flatten_all().unwrap().to_vec1().unwrap();
        assert_eq!(y, vec![3.1, -0.8, 1.3]);

        let mut builder = Builder::init(0, &dev);
        let norm = LayerNorm::new(&mut builder, "n", 4).unwrap();
        let x = Tensor::new(&[[1f32, 2.0, 3.0, 4.0]], &dev).unwrap();
        for training in [false, true] {
            let y: Vec<f32> = norm
                .forward(&x, training)
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1()
                .unwrap();
            let std = (1.25f32 + 1e-5).sqrt();
            let expected = [-1.5 / std, -0.5 / std, 0.5 / std, 1.5 / std];
            for (a, e) in y.iter().zip(expected) {
                assert!((a - e).abs() < 1e-5);
            }
        }
    }

    #[test]
    fn training_convolution_matches_torch_strides_and_differentiates() {
        let dev = Device::Cpu;
        for (h, w, k, p) in [(3, 4, 3, 1), (7, 6, 7, 3), (5, 8, 1, 0), (6, 6, 3, 1)] {
            let x = candle_core::Var::from_tensor(
                &Tensor::randn(0f32, 1.0, (2, 3, h, w), &dev).unwrap(),
            )
            .unwrap();
            let weight = Tensor::randn(0f32, 1.0, (4, 3, k, k), &dev).unwrap();
            let ours = conv2d_train(x.as_tensor(), &weight, 2, p).unwrap();
            let reference = x.as_tensor().conv2d(&weight, p, 2, 1, 1).unwrap();
            assert_eq!(ours.dims(), reference.dims());
            let diff = crate::max_abs_diff(&ours, &reference);
            assert!(diff < 1e-4, "{h}x{w} k{k}: {diff}");
            let grads = ours.sum_all().unwrap().backward().unwrap();
            assert_eq!(grads.get(x.as_tensor()).unwrap().dims(), &[2, 3, h, w]);
        }
    }

    #[test]
    fn fast_exponential_matches_the_library_one() {
        let mut worst = 0f32;
        for i in 0..=200_000 {
            let x = -90.0 * i as f32 / 200_000.0;
            let (ours, exact) = (exp_non_positive(x), x.exp());
            if exact > 1e-30 {
                worst = worst.max((ours - exact).abs() / exact);
            } else {
                assert!(ours < 1e-30, "{x}: {ours}");
            }
        }
        assert!(worst < 3e-7, "relative error {worst}");
        assert_eq!(exp_non_positive(0.0), 1.0);
        assert!(exp_non_positive(f32::NEG_INFINITY) < 1e-37);
    }

    #[test]
    fn attention_ignores_padded_keys_and_keeps_shapes() {
        let dev = Device::Cpu;
        let mut builder = Builder::init(3, &dev);
        let attn = MultiHeadAttention::new(&mut builder, "a", 8, 2, 0.0, false).unwrap();
        let mut mode = Mode::inference();
        let q = Tensor::randn(0f32, 1.0, (2, 3, 8), &dev).unwrap();
        let kv = Tensor::randn(0f32, 1.0, (2, 5, 8), &dev).unwrap();
        let out = attn.forward(&q, &kv, &kv, None, &mut mode).unwrap();
        assert_eq!(out.dims(), &[2, 3, 8]);
        // Changing a padded key must not change the output.
        let pad = Tensor::new(
            &[[0f32, 0.0, 0.0, 1.0, 1.0], [0.0, 0.0, 0.0, 1.0, 1.0]],
            &dev,
        )
        .unwrap();
        let base = attn.forward(&q, &kv, &kv, Some(&pad), &mut mode).unwrap();
        let noise = Tensor::randn(0f32, 5.0, (2, 2, 8), &dev).unwrap();
        let kv2 = Tensor::cat(&[kv.narrow(1, 0, 3).unwrap(), noise], 1).unwrap();
        let other = attn.forward(&q, &kv2, &kv2, Some(&pad), &mut mode).unwrap();
        let diff = crate::max_abs_diff(&base, &other);
        assert!(diff < 1e-6, "{diff}");
    }
}
