//! The CPU kernels of an inference build, around candle's gemm.
//!
//! - NHWC convolution: im2col (parallel over output rows, into a reused buffer) followed by one
//!   gemm for the whole batch. candle 0.11's CPU conv2d took 281 ms for the paper backbone's two
//!   eyes at 240x320 on 2 cores. Here every patch row is k*k contiguous channel runs, and the
//!   product patches (B*OH*OW, k*k*C) x weights (k*k*C, O) is already NHWC, so layers chain
//!   without transposes. The 3x3 stride-1 layers use `winograd` instead.
//! - The layer epilogue (bias, residual, ReLU) in place on the product.
//! - Elementwise passes (position-embedding additions, image normalisation) that stay out of
//!   candle's barrier pool.

use std::sync::{Mutex, PoisonError};

use candle_core::{CpuStorage, DType, Device, InplaceOp1, Layout, Storage, Tensor};
use rayon::prelude::*;

use crate::error::{ModelError, Result};

/// Runs `f` on the tensor's contiguous f32 data without copying it.
pub(crate) fn with_f32<R>(t: &Tensor, f: impl FnOnce(&[f32]) -> R) -> Result<R> {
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

/// The epilogue of an inference layer in one pass and in place: `y + bias` (bias along the last
/// dimension), plus `residual` (same shape as `y`) if given, then ReLU if asked. candle would take
/// one pass and one fresh buffer per step, and its broadcast add is the slowest of them.
///
/// `y` is overwritten: pass a tensor that nothing else reads, such as the product just computed
/// (a clone or a reshape of `y` shares its storage and would see the change).
pub(crate) fn bias_epilogue(
    y: Tensor,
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
    let y = if y.is_contiguous() {
        y
    } else {
        y.contiguous()?
    };
    with_f32(bias, |bias| match residual {
        Some(r) => with_f32(r, |residual| {
            y.inplace_op1(&EpilogueOp {
                bias,
                residual: Some(residual),
                relu,
            })
        }),
        None => Ok(y.inplace_op1(&EpilogueOp {
            bias,
            residual: None,
            relu,
        })),
    })???;
    Ok(y)
}

/// One output row of an inference layer after its product: `+ bias`, `+ residual`, ReLU.
pub(crate) fn finish_row(row: &mut [f32], bias: &[f32], residual: Option<&[f32]>, relu: bool) {
    for (d, b) in row.iter_mut().zip(bias) {
        *d += b;
    }
    if let Some(res) = residual {
        for (d, x) in row.iter_mut().zip(res) {
            *d += x;
        }
    }
    if relu {
        for d in row.iter_mut() {
            *d = d.max(0.0);
        }
    }
}

/// The values an in-place op may write: the contiguous f32 run that `layout` describes. `op`
/// names the operation in the error.
pub(crate) fn contiguous_f32_mut<'a>(
    storage: &'a mut CpuStorage,
    layout: &Layout,
    op: &str,
) -> candle_core::Result<&'a mut [f32]> {
    let CpuStorage::F32(values) = storage else {
        candle_core::bail!("{op} needs f32 values");
    };
    let Some((start, end)) = layout.contiguous_offsets() else {
        candle_core::bail!("{op} needs contiguous values, not {layout:?}");
    };
    values.get_mut(start..end).ok_or_else(|| {
        candle_core::Error::Msg(format!("{op}: layout {layout:?} outside its buffer"))
    })
}

struct EpilogueOp<'a> {
    bias: &'a [f32],
    residual: Option<&'a [f32]>,
    relu: bool,
}

impl InplaceOp1 for EpilogueOp<'_> {
    fn name(&self) -> &'static str {
        "bias-residual-relu"
    }

    fn cpu_fwd(&self, storage: &mut CpuStorage, layout: &Layout) -> candle_core::Result<()> {
        let y = contiguous_f32_mut(storage, layout, "the epilogue")?;
        let n = self.bias.len();
        if self.residual.is_some_and(|r| r.len() != y.len()) || y.len() % n != 0 {
            candle_core::bail!("epilogue sizes");
        }
        // Rows per parallel task: enough work to amortise the scheduling.
        let rows_per_task = (16_384 / n).max(1);
        y.par_chunks_mut(rows_per_task * n)
            .enumerate()
            .for_each(|(task, chunk)| {
                let start = task * rows_per_task * n;
                for (r, row) in chunk.chunks_mut(n).enumerate() {
                    let at = start + r * n;
                    let residual = self.residual.map(|res| &res[at..at + n]);
                    finish_row(row, self.bias, residual, self.relu);
                }
            });
        Ok(())
    }
}

/// `x + y` where `y` repeats over the leading dimensions of `x` (a position embedding over the
/// batch), in one pass into a fresh buffer. candle's elementwise ops hand tensors of 64K values or
/// more to its barrier pool, whose helper thread then spins for a while on one of the two cores
/// that the next product needs.
pub fn add_repeating(x: &Tensor, y: &Tensor) -> Result<Tensor> {
    let (n, period) = (x.elem_count(), y.elem_count());
    let leading_ones = y.dims().iter().take_while(|&&d| d == 1).count();
    if period == 0 || !x.dims().ends_with(&y.dims()[leading_ones..]) {
        return Err(ModelError::InvalidInput(format!(
            "cannot add {:?} repeating over {:?}",
            y.dims(),
            x.dims()
        )));
    }
    let out = with_f32(x, |x| {
        with_f32(y, |y| {
            let mut out = Vec::with_capacity(n);
            for chunk in x.chunks(period) {
                out.extend(chunk.iter().zip(y).map(|(a, b)| a + b));
            }
            out
        })
    })??;
    Ok(Tensor::from_vec(out, x.dims(), x.device())?)
}

/// `(x - mean[c]) / std[c]` over the channels of NCHW images, in one pass (see [`add_repeating`]
/// for why not candle's broadcast ops).
pub fn normalize_channels_nchw(images: &Tensor, mean: &[f32], std: &[f32]) -> Result<Tensor> {
    let (_, c, h, w) = images.dims4()?;
    if mean.len() != c || std.len() != c {
        return Err(ModelError::InvalidInput(format!(
            "{c} channels but {} means and {} deviations",
            mean.len(),
            std.len()
        )));
    }
    let plane = h * w;
    let out = with_f32(images, |x| {
        let mut out = Vec::with_capacity(x.len());
        for (i, chunk) in x.chunks(plane).enumerate() {
            let (m, s) = (mean[i % c], std[i % c]);
            out.extend(chunk.iter().map(|v| (v - m) / s));
        }
        out
    })?;
    Ok(Tensor::from_vec(out, images.dims(), images.device())?)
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
        let geometry = Im2col {
            h,
            w,
            channels,
            oh,
            ow,
            kernel,
            stride,
            padding,
        };
        let row_len = kernel * kernel * channels;
        let buffer = scratch_take(rows * row_len, x.device())?;
        let patches = buffer
            .narrow(0, 0, rows * row_len)?
            .reshape((rows, row_len))?;
        with_f32(x, |data| {
            patches.inplace_op1(&Im2colFill { data, geometry })
        })??;
        let y = patches.matmul(weight_kkc_o);
        drop(patches);
        scratch_give(buffer);
        y?
    };
    let residual = epilogue
        .residual
        .map(|r| r.reshape((rows, out_c)))
        .transpose()?;
    Ok(
        bias_epilogue(y, bias, residual.as_ref(), epilogue.relu)?
            .reshape((batch, oh, ow, out_c))?,
    )
}

/// Patch buffers kept between calls. Allocating the patch matrix afresh costs a full zeroing pass
/// (glibc's calloc on reused memory) over ~170 MB per `paper` prediction, on one thread. One
/// buffer per concurrent forward pass is kept, grown to the largest patch matrix seen (23 MB for
/// the `paper` stem); at most [`SCRATCH_KEEP`] are held.
static SCRATCH: Mutex<Vec<Tensor>> = Mutex::new(Vec::new());
const SCRATCH_KEEP: usize = 4;

pub(crate) fn scratch_take(len: usize, device: &Device) -> Result<Tensor> {
    let reused = SCRATCH
        .lock()
        .unwrap_or_else(PoisonError::into_inner)
        .pop()
        .filter(|t| t.elem_count() >= len && t.device().same_device(device));
    match reused {
        Some(t) => Ok(t),
        None => Ok(Tensor::zeros(len, DType::F32, device)?),
    }
}

pub(crate) fn scratch_give(buffer: Tensor) {
    let mut pool = SCRATCH.lock().unwrap_or_else(PoisonError::into_inner);
    if pool.len() < SCRATCH_KEEP {
        pool.push(buffer);
    }
}

#[derive(Debug, Clone, Copy)]
struct Im2col {
    h: usize,
    w: usize,
    channels: usize,
    oh: usize,
    ow: usize,
    kernel: usize,
    stride: usize,
    padding: usize,
}

impl Im2col {
    /// Writes the patch rows of output image row `r` (batch-major) into `out`: for every kernel
    /// row, the in-image pixels are one contiguous NHWC run, copied at once; padding is zeroed
    /// explicitly because the buffer is reused.
    fn fill_row(&self, data: &[f32], r: usize, out: &mut [f32]) {
        let &Self {
            h,
            w,
            channels: c,
            oh,
            ow,
            kernel: k,
            stride,
            padding,
        } = self;
        let (b, oy) = (r / oh, r % oh);
        let row_len = k * k * c;
        for ox in 0..ow {
            let dst = &mut out[ox * row_len..(ox + 1) * row_len];
            // Kernel columns that land inside the image: kx in [kx0, kx1).
            let left = ox * stride;
            let kx0 = padding.saturating_sub(left).min(k);
            let kx1 = (w + padding).saturating_sub(left).min(k).max(kx0);
            for ky in 0..k {
                let seg = &mut dst[ky * k * c..(ky + 1) * k * c];
                let iy = (oy * stride + ky).wrapping_sub(padding);
                if iy >= h || kx0 == kx1 {
                    seg.fill(0.0);
                    continue;
                }
                seg[..kx0 * c].fill(0.0);
                seg[kx1 * c..].fill(0.0);
                let ix0 = left + kx0 - padding;
                let src = ((b * h + iy) * w + ix0) * c;
                seg[kx0 * c..kx1 * c].copy_from_slice(&data[src..src + (kx1 - kx0) * c]);
            }
        }
    }
}

/// Fills a patch matrix in place (see [`Im2col::fill_row`]), one parallel task per output row.
struct Im2colFill<'a> {
    data: &'a [f32],
    geometry: Im2col,
}

impl InplaceOp1 for Im2colFill<'_> {
    fn name(&self) -> &'static str {
        "im2col-nhwc"
    }

    fn cpu_fwd(&self, storage: &mut CpuStorage, layout: &Layout) -> candle_core::Result<()> {
        let patches = contiguous_f32_mut(storage, layout, "im2col")?;
        let g = self.geometry;
        let row_len = g.kernel * g.kernel * g.channels;
        if !patches.len().is_multiple_of(g.ow * row_len) {
            candle_core::bail!("im2col buffer layout {layout:?}");
        }
        patches
            .par_chunks_mut(g.ow * row_len)
            .enumerate()
            .for_each(|(r, out)| g.fill_row(self.data, r, out));
        Ok(())
    }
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
        let fresh = || y.copy().unwrap();
        let fused = bias_epilogue(fresh(), &bias, None, false).unwrap();
        assert_eq!(crate::max_abs_diff(&fused, &plain), 0.0);
        let expected = (&plain + &residual).unwrap().relu().unwrap();
        let fused = bias_epilogue(fresh(), &bias, Some(&residual), true).unwrap();
        assert_eq!(crate::max_abs_diff(&fused, &expected), 0.0);
        // A strided input is made contiguous first and still gets the right values.
        let strided = fresh().t().unwrap().contiguous().unwrap().t().unwrap();
        let fused = bias_epilogue(strided, &bias, None, false).unwrap();
        assert_eq!(crate::max_abs_diff(&fused, &plain), 0.0);
        let wrong = Tensor::zeros((3000, 6), candle_core::DType::F32, &dev).unwrap();
        assert!(bias_epilogue(fresh(), &bias, Some(&wrong), true).is_err());
        assert!(bias_epilogue(fresh(), &wrong.narrow(0, 0, 1).unwrap(), None, true).is_err());
    }

    #[test]
    fn repeating_add_and_channel_normalisation_equal_candle_broadcasts() {
        let dev = Device::Cpu;
        let x = Tensor::randn(0f32, 1.0, (3, 4, 5), &dev).unwrap();
        let pos = Tensor::randn(0f32, 1.0, (1, 4, 5), &dev).unwrap();
        let ours = add_repeating(&x, &pos).unwrap();
        assert_eq!(
            crate::max_abs_diff(&ours, &x.broadcast_add(&pos).unwrap()),
            0.0
        );
        let row = pos.narrow(1, 0, 1).unwrap().squeeze(1).unwrap();
        assert!(add_repeating(&x, &row).is_ok());
        assert!(add_repeating(&x, &pos.narrow(1, 0, 3).unwrap()).is_err());
        let images = Tensor::rand(0f32, 1.0, (2, 3, 4, 6), &dev).unwrap();
        let (mean, std) = ([0.485f32, 0.456, 0.406], [0.229f32, 0.224, 0.225]);
        let expected = images
            .broadcast_sub(
                &Tensor::new(&mean, &dev)
                    .unwrap()
                    .reshape((1, 3, 1, 1))
                    .unwrap(),
            )
            .unwrap()
            .broadcast_div(
                &Tensor::new(&std, &dev)
                    .unwrap()
                    .reshape((1, 3, 1, 1))
                    .unwrap(),
            )
            .unwrap();
        let ours = normalize_channels_nchw(&images, &mean, &std).unwrap();
        assert_eq!(crate::max_abs_diff(&ours, &expected), 0.0);
        assert!(normalize_channels_nchw(&images, &mean[..2], &std).is_err());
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
