//! Inference convolution on NHWC activations: im2col (parallel over output rows) followed by one
//! gemm for the whole batch.
//!
//! candle 0.11's CPU conv2d (tiled im2col via NHWC) took 281 ms for the paper backbone's two eyes
//! at 240x320 on 2 cores. Here every patch row is k*k contiguous channel runs, and the product
//! patches (B*OH*OW, k*k*C) x weights (k*k*C, O) is already NHWC, so layers chain without
//! transposes (backbone 100-111 ms).

use candle_core::{Storage, Tensor};
use rayon::prelude::*;

use crate::error::{ModelError, Result};

/// Runs `f` on the tensor's contiguous f32 data without copying it.
fn with_f32<R>(t: &Tensor, f: impl FnOnce(&[f32]) -> R) -> Result<R> {
    let t = t.contiguous()?;
    let (storage, layout) = t.storage_and_layout();
    let Storage::Cpu(cpu) = &*storage else {
        return Err(ModelError::InvalidInput(
            "the fast convolution runs on the CPU only".into(),
        ));
    };
    let data = cpu.as_slice::<f32>()?;
    let (start, end) = layout
        .contiguous_offsets()
        .ok_or_else(|| ModelError::InvalidInput("tensor is not contiguous".into()))?;
    Ok(f(&data[start..end]))
}

/// The epilogue of an inference layer in one pass and one allocation: `y + bias` (bias along the
/// last dimension), plus `residual` (same shape as `y`) if given, then ReLU if asked. candle would
/// take one pass and one buffer per step, and its broadcast add is the slowest of them.
pub fn bias_epilogue(
    y: &Tensor,
    bias: &Tensor,
    residual: Option<&Tensor>,
    relu: bool,
) -> Result<Tensor> {
    let dims = y.dims().to_vec();
    let n = dims.last().copied().unwrap_or(1).max(1);
    if bias.elem_count() != n || residual.is_some_and(|r| r.dims() != dims.as_slice()) {
        return Err(ModelError::InvalidInput(format!(
            "epilogue shapes: y {dims:?}, bias {:?}, residual {:?}",
            bias.dims(),
            residual.map(Tensor::dims)
        )));
    }
    // Rows per parallel task: enough work to amortise the scheduling.
    let rows_per_task = (16_384 / n).max(1);
    let out = with_f32(y, |y| {
        with_f32(bias, |bias| {
            let apply = |residual: Option<&[f32]>| {
                let mut out = vec![0f32; y.len()];
                out.par_chunks_mut(rows_per_task * n)
                    .enumerate()
                    .for_each(|(task, chunk)| {
                        let start = task * rows_per_task * n;
                        let src = &y[start..start + chunk.len()];
                        for (r, (dst, row)) in chunk.chunks_mut(n).zip(src.chunks(n)).enumerate() {
                            for ((d, v), b) in dst.iter_mut().zip(row).zip(bias) {
                                *d = v + b;
                            }
                            if let Some(res) = residual {
                                let at = start + r * n;
                                for (d, x) in dst.iter_mut().zip(&res[at..at + n]) {
                                    *d += x;
                                }
                            }
                            if relu {
                                for d in dst.iter_mut() {
                                    *d = d.max(0.0);
                                }
                            }
                        }
                    });
                out
            };
            match residual {
                Some(r) => with_f32(r, |r| apply(Some(r))),
                None => Ok(apply(None)),
            }
        })
    })???;
    Ok(Tensor::from_vec(out, dims, y.device())?)
}

/// A torch-layout conv weight (O, C, k, k) as the (k*k*C, O) matrix `conv2d_nhwc` multiplies by.
pub fn nhwc_weight(weight: &Tensor) -> Result<Tensor> {
    let (out_c, in_c, k, _) = weight.dims4()?;
    Ok(weight
        .detach()
        .permute((2, 3, 1, 0))?
        .contiguous()?
        .reshape((k * k * in_c, out_c))?)
}

/// Output size of a convolution (torch's floor formula).
pub fn conv_out(size: usize, kernel: usize, stride: usize, padding: usize) -> usize {
    (size + 2 * padding - kernel) / stride + 1
}

/// NHWC inference convolution: each patch row is k*k runs of C contiguous values, and the product
/// patches (B*OH*OW, k*k*C) x weight (k*k*C, O) is already NHWC, so nothing is transposed.
/// The rest of an inference layer after its product: see [`bias_epilogue`].
#[derive(Debug, Clone, Copy, Default)]
pub struct Epilogue<'a> {
    pub residual: Option<&'a Tensor>,
    pub relu: bool,
}

pub fn conv2d_nhwc(
    x: &Tensor,
    weight_kkc_o: &Tensor,
    bias: &Tensor,
    kernel: usize,
    stride: usize,
    padding: usize,
    epilogue: Epilogue<'_>,
) -> Result<Tensor> {
    let (batch, h, w, channels) = x.dims4()?;
    let out_c = weight_kkc_o.dims()[1];
    let (oh, ow) = (
        conv_out(h, kernel, stride, padding),
        conv_out(w, kernel, stride, padding),
    );
    let rows = batch * oh * ow;
    let y = if kernel == 1 && stride == 1 && padding == 0 {
        x.reshape((rows, channels))?.matmul(weight_kkc_o)?
    } else {
        let row_len = kernel * kernel * channels;
        let cols = with_f32(x, |data| {
            let mut cols = vec![0f32; rows * row_len];
            // One parallel task per output image row.
            cols.par_chunks_mut(ow * row_len)
                .enumerate()
                .for_each(|(r, out_row)| {
                    let (b, oy) = (r / oh, r % oh);
                    for ox in 0..ow {
                        let dst = &mut out_row[ox * row_len..(ox + 1) * row_len];
                        for ky in 0..kernel {
                            let iy = (oy * stride + ky) as isize - padding as isize;
                            if iy < 0 || iy >= h as isize {
                                continue;
                            }
                            for kx in 0..kernel {
                                let ix = (ox * stride + kx) as isize - padding as isize;
                                if ix < 0 || ix >= w as isize {
                                    continue;
                                }
                                let src = ((b * h + iy as usize) * w + ix as usize) * channels;
                                let at = (ky * kernel + kx) * channels;
                                dst[at..at + channels].copy_from_slice(&data[src..src + channels]);
                            }
                        }
                    }
                });
            cols
        })?;
        Tensor::from_vec(cols, (rows, row_len), x.device())?.matmul(weight_kkc_o)?
    };
    let residual = epilogue
        .residual
        .map(|r| r.reshape((rows, out_c)))
        .transpose()?;
    Ok(bias_epilogue(&y, bias, residual.as_ref(), epilogue.relu)?
        .reshape((batch, oh, ow, out_c))?)
}

/// 3x3 stride-2 max pool with padding 1 on NHWC values that are >= 0 (after a ReLU).
pub fn max_pool_3x3_s2_nhwc(x: &Tensor) -> Result<Tensor> {
    let (batch, h, w, c) = x.dims4()?;
    let (oh, ow) = (conv_out(h, 3, 2, 1), conv_out(w, 3, 2, 1));
    let out = with_f32(x, |data| {
        let mut out = vec![0f32; batch * oh * ow * c];
        out.par_chunks_mut(ow * c).enumerate().for_each(|(r, row)| {
            let (b, oy) = (r / oh, r % oh);
            for ox in 0..ow {
                let dst = &mut row[ox * c..(ox + 1) * c];
                for iy in (oy * 2).saturating_sub(1)..(oy * 2 + 2).min(h) {
                    for ix in (ox * 2).saturating_sub(1)..(ox * 2 + 2).min(w) {
                        let src = &data[((b * h + iy) * w + ix) * c..][..c];
                        for (d, s) in dst.iter_mut().zip(src) {
                            *d = d.max(*s);
                        }
                    }
                }
            }
        });
        out
    })?;
    Ok(Tensor::from_vec(out, (batch, oh, ow, c), x.device())?)
}

#[cfg(test)]
mod nhwc_tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn the_fused_epilogue_equals_bias_residual_relu_step_by_step() {
        let dev = Device::Cpu;
        // More rows than one parallel task takes, so the task boundaries are exercised too.
        let y = Tensor::randn(0f32, 1.0, (3000, 7), &dev).unwrap();
        let bias = Tensor::randn(0f32, 1.0, 7, &dev).unwrap();
        let residual = Tensor::randn(0f32, 1.0, (3000, 7), &dev).unwrap();
        let plain = y.broadcast_add(&bias).unwrap();
        let fused = bias_epilogue(&y, &bias, None, false).unwrap();
        assert_eq!(crate::max_abs_diff(&fused, &plain), 0.0);
        let expected = (&plain + &residual).unwrap().relu().unwrap();
        let fused = bias_epilogue(&y, &bias, Some(&residual), true).unwrap();
        assert_eq!(crate::max_abs_diff(&fused, &expected), 0.0);
        let wrong = Tensor::zeros((3000, 6), candle_core::DType::F32, &dev).unwrap();
        assert!(bias_epilogue(&y, &bias, Some(&wrong), true).is_err());
        assert!(bias_epilogue(&y, &wrong.narrow(0, 0, 1).unwrap(), None, true).is_err());
    }

    #[test]
    fn nhwc_convolution_and_pool_match_candle() {
        let dev = Device::Cpu;
        for (k, stride, pad, h, w) in [
            (3, 1, 1, 9, 7),
            (3, 2, 1, 10, 13),
            (7, 2, 3, 17, 12),
            (1, 2, 0, 8, 9),
            (1, 1, 0, 5, 4),
        ] {
            let x = Tensor::randn(0f32, 1.0, (2, 5, h, w), &dev).unwrap();
            let weight = Tensor::randn(0f32, 1.0, (4, 5, k, k), &dev).unwrap();
            let bias = Tensor::randn(0f32, 1.0, 4, &dev).unwrap();
            let expected = x
                .conv2d(&weight, pad, stride, 1, 1)
                .unwrap()
                .broadcast_add(&bias.reshape((1, 4, 1, 1)).unwrap())
                .unwrap();
            let w_kkc_o = weight
                .permute((2, 3, 1, 0))
                .unwrap()
                .contiguous()
                .unwrap()
                .reshape((k * k * 5, 4))
                .unwrap();
            let x_nhwc = x.permute((0, 2, 3, 1)).unwrap().contiguous().unwrap();
            let ours = conv2d_nhwc(
                &x_nhwc,
                &w_kkc_o,
                &bias,
                k,
                stride,
                pad,
                Epilogue::default(),
            )
            .unwrap()
            .permute((0, 3, 1, 2))
            .unwrap();
            assert_eq!(ours.dims(), expected.dims());
            let diff = crate::max_abs_diff(&ours, &expected);
            assert!(diff < 1e-4, "k {k} s {stride}: {diff}");
        }
        for (h, w) in [(8, 8), (9, 7), (5, 6)] {
            let x = crate::random_relu_nchw((2, 3, h, w));
            let expected = crate::reference_max_pool_3x3_s2(&x);
            let ours =
                max_pool_3x3_s2_nhwc(&x.permute((0, 2, 3, 1)).unwrap().contiguous().unwrap())
                    .unwrap()
                    .permute((0, 3, 1, 2))
                    .unwrap();
            let diff = crate::max_abs_diff(&ours, &expected);
            assert_eq!(diff, 0.0);
        }
    }
}
