//! Winograd F(2x2, 3x3) for the inference backbone's 3x3 stride-1 convolutions (NHWC): each 2x2
//! block of outputs comes from a 4x4 input tile with 16 products of channel vectors instead of 36,
//! so the products shrink 2.25x. The input and output transforms are additions of contiguous
//! channel runs, and the products are 16 gemms of (tiles, C) x (C, O).
//!
//! Transforms (Lavin & Gray, "Fast Algorithms for Convolutional Neural Networks", 2016):
//!   V = Bt d B (input tile d, 4x4), U = G g Gt (kernel g, 3x3), Y = At (U . V) A (2x2 outputs)
//!   Bt = [1 0 -1 0; 0 1 1 0; 0 -1 1 0; 0 1 0 -1], G = [1 0 0; .5 .5 .5; .5 -.5 .5; 0 0 1],
//!   At = [1 1 1 0; 0 1 -1 -1].

use candle_core::{CpuStorage, InplaceOp1, Layout, Tensor};
use rayon::prelude::*;

use crate::error::{ModelError, Result};
use crate::fastconv::{
    Epilogue, contiguous_f32_mut, finish_row, scratch_give, scratch_take, with_f32,
};

/// A torch-layout 3x3 weight (O, C, 3, 3) transformed to U, laid out (16, C, O).
pub fn winograd_weight(weight: &Tensor) -> Result<Tensor> {
    let (out_c, in_c, kh, kw) = weight.dims4()?;
    if (kh, kw) != (3, 3) {
        return Err(ModelError::InvalidInput(format!(
            "Winograd F(2x2, 3x3) needs a 3x3 kernel, not {kh}x{kw}"
        )));
    }
    let g = Tensor::new(
        &[
            [1f32, 0.0, 0.0],
            [0.5, 0.5, 0.5],
            [0.5, -0.5, 0.5],
            [0.0, 0.0, 1.0],
        ],
        weight.device(),
    )?;
    let kernels = weight.detach().reshape((out_c * in_c, 3, 3))?;
    let u = g
        .broadcast_matmul(&kernels)?
        .broadcast_matmul(&g.t()?)?
        .reshape((out_c, in_c, 16))?
        .permute((2, 1, 0))?
        .contiguous()?;
    Ok(u)
}

#[derive(Debug, Clone, Copy)]
struct Tiles {
    batch: usize,
    h: usize,
    w: usize,
    channels: usize,
    rows: usize,
    cols: usize,
}

impl Tiles {
    fn count(&self) -> usize {
        self.batch * self.rows * self.cols
    }
}

/// 3x3 convolution, stride 1, padding 1, on NHWC `x` with the transformed weight `u` (16, C, O),
/// then `bias`, the optional residual and ReLU, as [`crate::fastconv::conv2d_nhwc`] does.
pub fn conv3x3_winograd_nhwc(
    x: &Tensor,
    u: &Tensor,
    bias: &Tensor,
    epilogue: Epilogue<'_>,
) -> Result<Tensor> {
    let (batch, h, w, channels) = x.dims4()?;
    let (positions, u_channels, out_c) = u.dims3()?;
    if positions != 16 || u_channels != channels || bias.elem_count() != out_c {
        return Err(ModelError::InvalidInput(format!(
            "Winograd shapes: x {:?}, u {:?}, bias {:?}",
            x.dims(),
            u.dims(),
            bias.dims()
        )));
    }
    if epilogue
        .residual
        .is_some_and(|r| r.dims() != [batch, h, w, out_c])
    {
        return Err(ModelError::InvalidInput(
            "the residual must have the output's shape".into(),
        ));
    }
    let tiles = Tiles {
        batch,
        h,
        w,
        channels,
        rows: h.div_ceil(2),
        cols: w.div_ceil(2),
    };
    let count = tiles.count();
    // V, laid out (tile, 16, C) so that each tile row is one contiguous parallel task; the gemm
    // reads it as 16 strided (tiles, C) matrices.
    let buffer = scratch_take(count * 16 * channels, x.device())?;
    let v = buffer
        .narrow(0, 0, count * 16 * channels)?
        .reshape((count, 16, channels))?;
    with_f32(x, |data| v.inplace_op1(&InputTransform { data, tiles }))??;
    let m = v.transpose(0, 1)?.matmul(u);
    drop(v);
    scratch_give(buffer);
    let m = m?;
    let out = with_f32(&m, |m| {
        with_f32(bias, |bias| match epilogue.residual {
            Some(r) => with_f32(r, |r| {
                output_transform(m, tiles, out_c, bias, Some(r), epilogue.relu)
            }),
            None => Ok(output_transform(m, tiles, out_c, bias, None, epilogue.relu)),
        })
    })???;
    Ok(Tensor::from_vec(out, (batch, h, w, out_c), x.device())?)
}

struct InputTransform<'a> {
    data: &'a [f32],
    tiles: Tiles,
}

impl InplaceOp1 for InputTransform<'_> {
    fn name(&self) -> &'static str {
        "winograd-input"
    }

    fn cpu_fwd(&self, storage: &mut CpuStorage, layout: &Layout) -> candle_core::Result<()> {
        let v = contiguous_f32_mut(storage, layout, "the Winograd input transform")?;
        let t = self.tiles;
        let c = t.channels;
        if v.len() != t.count() * 16 * c {
            candle_core::bail!("Winograd buffer size");
        }
        let zeros = vec![0f32; c];
        v.par_chunks_mut(t.cols * 16 * c)
            .enumerate()
            .for_each(|(tile_row, out)| {
                let (b, ty) = (tile_row / t.rows, tile_row % t.rows);
                let mut rows = vec![0f32; 16 * c];
                for tx in 0..t.cols {
                    let pixel = |a: usize, bx: usize| -> &[f32] {
                        let (y, x) = ((2 * ty + a).wrapping_sub(1), (2 * tx + bx).wrapping_sub(1));
                        if y >= t.h || x >= t.w {
                            &zeros
                        } else {
                            let at = ((b * t.h + y) * t.w + x) * c;
                            &self.data[at..at + c]
                        }
                    };
                    // Row transform d B: u[a][j] for the 4 input rows.
                    for a in 0..4 {
                        let (p0, p1, p2, p3) = (pixel(a, 0), pixel(a, 1), pixel(a, 2), pixel(a, 3));
                        let row = &mut rows[a * 4 * c..(a + 1) * 4 * c];
                        let (u0, rest) = row.split_at_mut(c);
                        let (u1, rest) = rest.split_at_mut(c);
                        let (u2, u3) = rest.split_at_mut(c);
                        sub(u0, p0, p2);
                        add(u1, p1, p2);
                        sub(u2, p2, p1);
                        sub(u3, p1, p3);
                    }
                    // Column transform Bt (d B) into the tile's 16 vectors.
                    let dst = &mut out[tx * 16 * c..(tx + 1) * 16 * c];
                    let u = |a: usize, j: usize| &rows[(a * 4 + j) * c..(a * 4 + j + 1) * c];
                    for j in 0..4 {
                        sub(&mut dst[j * c..(j + 1) * c], u(0, j), u(2, j));
                        add(&mut dst[(4 + j) * c..(5 + j) * c], u(1, j), u(2, j));
                        sub(&mut dst[(8 + j) * c..(9 + j) * c], u(2, j), u(1, j));
                        sub(&mut dst[(12 + j) * c..(13 + j) * c], u(1, j), u(3, j));
                    }
                }
            });
        Ok(())
    }
}

fn add(dst: &mut [f32], a: &[f32], b: &[f32]) {
    for ((d, x), y) in dst.iter_mut().zip(a).zip(b) {
        *d = x + y;
    }
}

fn sub(dst: &mut [f32], a: &[f32], b: &[f32]) {
    for ((d, x), y) in dst.iter_mut().zip(a).zip(b) {
        *d = x - y;
    }
}

/// At M A for every tile (M laid out (16, tiles, O)), then bias, residual and ReLU, into NHWC.
fn output_transform(
    m: &[f32],
    t: Tiles,
    out_c: usize,
    bias: &[f32],
    residual: Option<&[f32]>,
    relu: bool,
) -> Vec<f32> {
    let plane = t.count() * out_c;
    let row_len = t.w * out_c;
    let mut out = vec![0f32; t.batch * t.h * row_len];
    // One task per tile row: output rows 2 ty and 2 ty + 1 (the second may not exist, so the
    // rows are split per image first).
    out.par_chunks_mut(t.h * row_len)
        .enumerate()
        .flat_map(|(b, image)| {
            image
                .par_chunks_mut(2 * row_len)
                .enumerate()
                .map(move |(ty, rows_out)| (b, ty, rows_out))
        })
        .for_each(|(b, ty, rows_out)| {
            let mut tmp = vec![0f32; 8 * out_c];
            let mut y = vec![0f32; 4 * out_c];
            for tx in 0..t.cols {
                let tile = (b * t.rows + ty) * t.cols + tx;
                let mv = |p: usize| &m[p * plane + tile * out_c..p * plane + (tile + 1) * out_c];
                // At M: two rows of four vectors.
                for j in 0..4 {
                    let (t0, t1) = tmp.split_at_mut(4 * out_c);
                    let (m0, m1, m2, m3) = (mv(j), mv(4 + j), mv(8 + j), mv(12 + j));
                    for ((((d0, d1), a), (b1, b2)), b3) in t0[j * out_c..(j + 1) * out_c]
                        .iter_mut()
                        .zip(&mut t1[j * out_c..(j + 1) * out_c])
                        .zip(m0)
                        .zip(m1.iter().zip(m2))
                        .zip(m3)
                    {
                        *d0 = a + b1 + b2;
                        *d1 = b1 - b2 - b3;
                    }
                }
                // (At M) A: the 2x2 outputs.
                for i in 0..2 {
                    let tv = |j: usize| &tmp[(i * 4 + j) * out_c..(i * 4 + j + 1) * out_c];
                    let (y0, y1) = y[i * 2 * out_c..(i + 1) * 2 * out_c].split_at_mut(out_c);
                    for ((((d0, d1), a), (b1, b2)), b3) in y0
                        .iter_mut()
                        .zip(y1)
                        .zip(tv(0))
                        .zip(tv(1).iter().zip(tv(2)))
                        .zip(tv(3))
                    {
                        *d0 = a + b1 + b2;
                        *d1 = b1 - b2 - b3;
                    }
                }
                for i in 0..2 {
                    let oy = 2 * ty + i;
                    if oy >= t.h {
                        continue;
                    }
                    for j in 0..2 {
                        let ox = 2 * tx + j;
                        if ox >= t.w {
                            continue;
                        }
                        let dst = &mut rows_out[i * row_len + ox * out_c..][..out_c];
                        dst.copy_from_slice(&y[(i * 2 + j) * out_c..(i * 2 + j + 1) * out_c]);
                        let at = ((b * t.h + oy) * t.w + ox) * out_c;
                        let residual = residual.map(|res| &res[at..at + out_c]);
                        finish_row(dst, bias, residual, relu);
                    }
                }
            }
        });
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn winograd_equals_direct_convolution_on_odd_and_even_sizes() {
        let dev = Device::Cpu;
        for (batch, h, w, c, o) in [
            (2, 9, 7, 5, 4),
            (1, 8, 10, 16, 8),
            (3, 1, 1, 3, 2),
            (2, 15, 20, 8, 6),
        ] {
            let x = Tensor::randn(0f32, 1.0, (batch, c, h, w), &dev).unwrap();
            let weight = Tensor::randn(0f32, 1.0, (o, c, 3, 3), &dev).unwrap();
            let bias = Tensor::randn(0f32, 1.0, o, &dev).unwrap();
            let residual = Tensor::randn(0f32, 1.0, (batch, h, w, o), &dev).unwrap();
            let direct = x
                .conv2d(&weight, 1, 1, 1, 1)
                .unwrap()
                .broadcast_add(&bias.reshape((1, o, 1, 1)).unwrap())
                .unwrap()
                .permute((0, 2, 3, 1))
                .unwrap();
            let x_nhwc = x.permute((0, 2, 3, 1)).unwrap().contiguous().unwrap();
            let u = winograd_weight(&weight).unwrap();
            let plain = conv3x3_winograd_nhwc(&x_nhwc, &u, &bias, Epilogue::default()).unwrap();
            let diff = crate::max_abs_diff(&plain, &direct);
            assert!(diff < 1e-4, "{batch}x{h}x{w}x{c}->{o}: {diff}");
            let fused = conv3x3_winograd_nhwc(
                &x_nhwc,
                &u,
                &bias,
                Epilogue {
                    residual: Some(&residual),
                    relu: true,
                },
            )
            .unwrap();
            let expected = (&direct + &residual).unwrap().relu().unwrap();
            let diff = crate::max_abs_diff(&fused, &expected);
            assert!(diff < 1e-4, "fused {batch}x{h}x{w}: {diff}");
        }
    }

    #[test]
    fn mismatched_shapes_are_errors() {
        let dev = Device::Cpu;
        let x = Tensor::zeros((1, 4, 4, 3), candle_core::DType::F32, &dev).unwrap();
        let u =
            winograd_weight(&Tensor::zeros((2, 3, 3, 3), candle_core::DType::F32, &dev).unwrap())
                .unwrap();
        let wrong_bias = Tensor::zeros(3, candle_core::DType::F32, &dev).unwrap();
        assert!(conv3x3_winograd_nhwc(&x, &u, &wrong_bias, Epilogue::default()).is_err());
        let five = Tensor::zeros((2, 3, 5, 5), candle_core::DType::F32, &dev).unwrap();
        assert!(winograd_weight(&five).is_err());
        let bias = Tensor::zeros(2, candle_core::DType::F32, &dev).unwrap();
        let wrong_residual = Tensor::zeros((1, 4, 4, 3), candle_core::DType::F32, &dev).unwrap();
        let epilogue = Epilogue {
            residual: Some(&wrong_residual),
            relu: false,
        };
        assert!(conv3x3_winograd_nhwc(&x, &u, &bias, epilogue).is_err());
    }
}
