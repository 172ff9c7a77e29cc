//! Batch norm with batch statistics (training), as one fused operation with its own backward.
//!
//! The same normalisation written with candle's generic operations (three means, a broadcast
//! subtract, square, divide, multiply and add, each with its own backward) made a training step
//! with trained batch norm twice as slow as one with the norm frozen; here the forward is one pass
//! for the statistics and one for the output, the backward one reduction and one pass for the
//! input's gradient, each over channel planes in parallel.
//!
//! For `x` (N, C, H, W), per channel over the M = N·H·W values: `x̂ = (x - μ) / sqrt(σ² + ε)` with
//! the biased variance σ², `y = γ x̂ + β`; backward
//! `dβ = Σ dy`, `dγ = Σ dy x̂`, `dx = γ / sqrt(σ² + ε) · (dy - dβ / M - x̂ dγ / M)`.

use std::sync::Arc;

use candle_core::{CpuStorage, CustomOp3, Layout, Shape, Tensor};
use rayon::prelude::*;

use crate::error::{ModelError, Result};

/// The batch's per-channel statistics, which the caller folds into its running ones.
#[derive(Debug, Clone)]
pub struct BatchStatistics {
    pub mean: Vec<f32>,
    /// Biased (divided by M), as the normalisation uses it.
    pub variance: Vec<f32>,
    /// M: the values per channel.
    pub count: usize,
}

/// Normalises `x` (N, C, H, W, f32) with its own per-channel statistics, scales by `gamma` and
/// shifts by `beta` (both (C)); differentiable in all three.
pub fn batch_norm_train(
    x: &Tensor,
    gamma: &Tensor,
    beta: &Tensor,
    eps: f64,
) -> Result<(Tensor, BatchStatistics)> {
    let (n, c, h, w) = x.dims4()?;
    if gamma.dims() != [c] || beta.dims() != [c] {
        return Err(ModelError::InvalidInput(format!(
            "batch norm over {c} channels got weight {:?} and bias {:?}",
            gamma.dims(),
            beta.dims()
        )));
    }
    let x = x.contiguous()?;
    let values = x.flatten_all()?.to_vec1::<f32>()?;
    let plane = h * w;
    let count = n * plane;
    let (mean, variance): (Vec<f32>, Vec<f32>) = (0..c)
        .into_par_iter()
        .map(|ch| {
            let planes = || (0..n).map(|i| &values[(i * c + ch) * plane..][..plane]);
            let sum: f64 = planes().flatten().map(|&v| f64::from(v)).sum();
            let mean = sum / count as f64;
            let squares: f64 = planes()
                .flatten()
                .map(|&v| (f64::from(v) - mean).powi(2))
                .sum();
            (mean as f32, (squares / count as f64) as f32)
        })
        .unzip();
    let inv_std = variance
        .iter()
        .map(|&v| (1.0 / (f64::from(v) + eps).sqrt()) as f32)
        .collect();
    let op = BatchNormTrain {
        mean: Arc::new(mean.clone()),
        inv_std: Arc::new(inv_std),
        channels: c,
        plane,
    };
    let y = x.apply_op3(&gamma.contiguous()?, &beta.contiguous()?, op)?;
    Ok((
        y,
        BatchStatistics {
            mean,
            variance,
            count,
        },
    ))
}

/// The forward operation; holds the batch's statistics for its backward.
struct BatchNormTrain {
    mean: Arc<Vec<f32>>,
    inv_std: Arc<Vec<f32>>,
    channels: usize,
    plane: usize,
}

fn contiguous_f32<'a>(
    storage: &'a CpuStorage,
    layout: &Layout,
    what: &str,
) -> candle_core::Result<&'a [f32]> {
    let CpuStorage::F32(values) = storage else {
        candle_core::bail!("batch norm: {what} must be f32")
    };
    let Some((start, end)) = layout.contiguous_offsets() else {
        candle_core::bail!("batch norm: {what} must be contiguous")
    };
    Ok(&values[start..end])
}

impl CustomOp3 for BatchNormTrain {
    fn name(&self) -> &'static str {
        "batch-norm-train"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let x = contiguous_f32(s1, l1, "the input")?;
        let gamma = contiguous_f32(s2, l2, "the weight")?;
        let beta = contiguous_f32(s3, l3, "the bias")?;
        let mut y = vec![0f32; x.len()];
        y.par_chunks_mut(self.plane)
            .zip(x.par_chunks(self.plane))
            .enumerate()
            .for_each(|(block, (out, input))| {
                let ch = block % self.channels;
                let scale = gamma[ch] * self.inv_std[ch];
                let shift = beta[ch] - self.mean[ch] * scale;
                for (o, &v) in out.iter_mut().zip(input) {
                    *o = v * scale + shift;
                }
            });
        Ok((CpuStorage::F32(y), l1.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        gamma: &Tensor,
        _beta: &Tensor,
        _y: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let c = self.channels;
        let packed = x.apply_op3_no_bwd(
            &grad.contiguous()?,
            gamma,
            &BatchNormBackward {
                mean: self.mean.clone(),
                inv_std: self.inv_std.clone(),
                channels: c,
                plane: self.plane,
            },
        )?;
        let len = x.elem_count();
        let dx = packed.narrow(0, 0, len)?.reshape(x.shape())?;
        let dgamma = packed.narrow(0, len, c)?;
        let dbeta = packed.narrow(0, len + c, c)?;
        Ok((Some(dx), Some(dgamma), Some(dbeta)))
    }
}

/// The backward: (x, dy, γ) → [dx (flattened), dγ (C), dβ (C)] in one buffer.
struct BatchNormBackward {
    mean: Arc<Vec<f32>>,
    inv_std: Arc<Vec<f32>>,
    channels: usize,
    plane: usize,
}

impl CustomOp3 for BatchNormBackward {
    fn name(&self) -> &'static str {
        "batch-norm-train-backward"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let x = contiguous_f32(s1, l1, "the input")?;
        let dy = contiguous_f32(s2, l2, "the gradient")?;
        let gamma = contiguous_f32(s3, l3, "the weight")?;
        let (c, plane) = (self.channels, self.plane);
        let n = x.len() / (c * plane);
        let count = (n * plane) as f64;
        // Per channel: Σ dy x̂ and Σ dy.
        let (dgamma, dbeta): (Vec<f32>, Vec<f32>) = (0..c)
            .into_par_iter()
            .map(|ch| {
                let (mut dg, mut db) = (0f64, 0f64);
                for i in 0..n {
                    let at = (i * c + ch) * plane;
                    for (&v, &g) in x[at..at + plane].iter().zip(&dy[at..at + plane]) {
                        let normalised = (v - self.mean[ch]) * self.inv_std[ch];
                        dg += f64::from(g * normalised);
                        db += f64::from(g);
                    }
                }
                (dg as f32, db as f32)
            })
            .unzip();
        let mut out = vec![0f32; x.len() + 2 * c];
        let (dx, sums) = out.split_at_mut(x.len());
        dx.par_chunks_mut(plane)
            .enumerate()
            .for_each(|(block, grad_x)| {
                let ch = block % c;
                let at = block * plane;
                let k = gamma[ch] * self.inv_std[ch];
                let mean_dy = (f64::from(dbeta[ch]) / count) as f32;
                let mean_dy_xhat = (f64::from(dgamma[ch]) / count) as f32;
                for ((o, &v), &g) in grad_x
                    .iter_mut()
                    .zip(&x[at..at + plane])
                    .zip(&dy[at..at + plane])
                {
                    let normalised = (v - self.mean[ch]) * self.inv_std[ch];
                    *o = k * (g - mean_dy - normalised * mean_dy_xhat);
                }
            });
        sums[..c].copy_from_slice(&dgamma);
        sums[c..].copy_from_slice(&dbeta);
        Ok((CpuStorage::F32(out), Shape::from(x.len() + 2 * c)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    /// The normalisation from candle's generic operations: the reference.
    fn reference(x: &Tensor, gamma: &Tensor, beta: &Tensor) -> Tensor {
        let c = gamma.dims1().unwrap();
        let mean_of = |t: &Tensor| {
            t.mean_keepdim(0)
                .unwrap()
                .mean_keepdim(2)
                .unwrap()
                .mean_keepdim(3)
                .unwrap()
        };
        let centred = x.broadcast_sub(&mean_of(x)).unwrap();
        let var = mean_of(&centred.sqr().unwrap());
        centred
            .broadcast_div(&(var + 1e-5).unwrap().sqrt().unwrap())
            .unwrap()
            .broadcast_mul(&gamma.reshape((1, c, 1, 1)).unwrap())
            .unwrap()
            .broadcast_add(&beta.reshape((1, c, 1, 1)).unwrap())
            .unwrap()
    }

    fn max_difference(a: &Tensor, b: &Tensor) -> f32 {
        (a - b)
            .unwrap()
            .abs()
            .unwrap()
            .flatten_all()
            .unwrap()
            .max(0)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap()
    }

    #[test]
    fn the_fused_norm_and_its_gradients_equal_the_generic_one() {
        let dev = Device::Cpu;
        let x = Var::from_tensor(
            &Tensor::randn(0f32, 1., (3, 4, 5, 6), &dev)
                .unwrap()
                .affine(3.0, 1.5)
                .unwrap(),
        )
        .unwrap();
        let gamma = Var::from_tensor(&Tensor::randn(1f32, 0.3, 4, &dev).unwrap()).unwrap();
        let beta = Var::from_tensor(&Tensor::randn(0f32, 0.3, 4, &dev).unwrap()).unwrap();
        // A loss whose gradient differs per element, so every term of the backward matters.
        let weights = Tensor::randn(0f32, 1., (3, 4, 5, 6), &dev).unwrap();
        let loss = |y: &Tensor| (y * &weights).unwrap().sqr().unwrap().sum_all().unwrap();
        let (fused, stats) = batch_norm_train(&x, &gamma, &beta, 1e-5).unwrap();
        let generic = reference(&x, &gamma, &beta);
        assert!(max_difference(&fused, &generic) < 1e-5);
        let (fused_grads, generic_grads) = (
            loss(&fused).backward().unwrap(),
            loss(&generic).backward().unwrap(),
        );
        for var in [&x, &gamma, &beta] {
            let (a, b) = (
                fused_grads.get(var).unwrap(),
                generic_grads.get(var).unwrap(),
            );
            let scale = b
                .abs()
                .unwrap()
                .max_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap();
            assert!(
                max_difference(a, b) < 1e-4 * scale.max(1.0),
                "gradient differs"
            );
        }
        // The statistics are the batch's: per channel over batch and space, biased variance.
        let plane: Vec<f32> = x
            .narrow(1, 2, 1)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let mean = plane.iter().sum::<f32>() / plane.len() as f32;
        let var = plane.iter().map(|v| (v - mean).powi(2)).sum::<f32>() / plane.len() as f32;
        assert_eq!(stats.count, 3 * 5 * 6);
        assert!((stats.mean[2] - mean).abs() < 1e-5 && (stats.variance[2] - var).abs() < 1e-4);
    }

    #[test]
    fn mismatched_weights_are_refused() {
        let dev = Device::Cpu;
        let x = Tensor::zeros((1, 3, 2, 2), candle_core::DType::F32, &dev).unwrap();
        let two = Tensor::ones(2, candle_core::DType::F32, &dev).unwrap();
        let err = batch_norm_train(&x, &two, &two, 1e-5)
            .unwrap_err()
            .to_string();
        assert!(err.contains("3 channels"), "{err}");
    }
}
