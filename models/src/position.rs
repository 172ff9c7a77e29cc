//! Fixed position embeddings, exactly as LeRobot/DETR compute them.

use candle_core::{Device, Tensor};

use crate::error::Result;

/// LeRobot's `ACTSinusoidalPositionEmbedding2d` for an h x w map and model width `dim`, flattened
/// row-major (h outer, w inner) to (h*w, dim). Channels are [y part (dim/2), x part (dim/2)], each
/// with sin/cos interleaved; indices start at 1 and are normalised to (0, 2pi]. Computed in f32 in
/// the same order of operations as torch, for parity.
pub fn sine_2d(h: usize, w: usize, dim: usize, device: &Device) -> Result<Tensor> {
    let half = dim / 2;
    let two_pi = std::f32::consts::TAU;
    let eps = 1e-6f32;
    let inverse_frequency: Vec<f32> = (0..half)
        .map(|j| 10000f32.powf((2 * (j / 2)) as f32 / half as f32))
        .collect();
    let mut table = vec![0f32; h * w * dim];
    for y in 0..h {
        let y_norm = (y + 1) as f32 / (h as f32 + eps) * two_pi;
        for x in 0..w {
            let x_norm = (x + 1) as f32 / (w as f32 + eps) * two_pi;
            let row = &mut table[(y * w + x) * dim..(y * w + x + 1) * dim];
            for j in 0..half {
                let (yv, xv) = (y_norm / inverse_frequency[j], x_norm / inverse_frequency[j]);
                let (ye, xe) = if j % 2 == 0 {
                    (yv.sin(), xv.sin())
                } else {
                    (yv.cos(), xv.cos())
                };
                row[j] = ye;
                row[half + j] = xe;
            }
        }
    }
    Ok(Tensor::from_vec(table, (h * w, dim), device)?)
}

/// LeRobot's `create_sinusoidal_pos_embedding(n, dim)`: angle p / 10000^(2 floor(j/2) / dim), sin on
/// even channels and cos on odd ones, computed in f64 and stored as f32. Shape (n, dim).
pub fn sine_1d(n: usize, dim: usize, device: &Device) -> Result<Tensor> {
    let mut table = Vec::with_capacity(n * dim);
    for p in 0..n {
        for j in 0..dim {
            let angle = p as f64 / 10000f64.powf((2 * (j / 2)) as f64 / dim as f64);
            table.push(if j % 2 == 0 { angle.sin() } else { angle.cos() } as f32);
        }
    }
    Ok(Tensor::from_vec(table, (n, dim), device)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sine_2d_matches_hand_values() {
        let dev = Device::Cpu;
        let table = sine_2d(2, 3, 8, &dev).unwrap();
        assert_eq!(table.dims(), &[6, 8]);
        let rows: Vec<Vec<f32>> = table.to_vec2().unwrap();
        // Token (y=1, x=2) is row 1*3+2 = 5; its y index is 2 of 2 -> 2pi, x index 3 of 3 -> 2pi.
        let tau = std::f32::consts::TAU;
        let y = 2.0 / (2.0 + 1e-6) * tau;
        let x = 3.0 / (3.0 + 1e-6) * tau;
        let f1 = 10000f32.powf(2.0 / 4.0);
        let expected = [
            y.sin(),
            y.cos(),
            (y / f1).sin(),
            (y / f1).cos(),
            x.sin(),
            x.cos(),
            (x / f1).sin(),
            (x / f1).cos(),
        ];
        for (a, e) in rows[5].iter().zip(expected) {
            assert!((a - e).abs() < 1e-6, "{a} vs {e}");
        }
        // Token (0, 0): y = 1/2 of the way, x = 1/3.
        let y0 = 1.0 / (2.0 + 1e-6) * tau;
        assert!((rows[0][0] - y0.sin()).abs() < 1e-6);
        let x0 = 1.0 / (3.0 + 1e-6) * tau;
        assert!((rows[0][4] - x0.sin()).abs() < 1e-6);
        // Row-major: token 1 is (y=0, x=1), so it shares the y part with token 0.
        assert_eq!(rows[0][..4], rows[1][..4]);
    }

    #[test]
    fn sine_1d_matches_hand_values() {
        let table: Vec<Vec<f32>> = sine_1d(3, 4, &Device::Cpu).unwrap().to_vec2().unwrap();
        assert_eq!(table[0], vec![0.0, 1.0, 0.0, 1.0]);
        let f = 100f64; // 10000^(2/4)
        let expected = [2f64.sin(), 2f64.cos(), (2.0 / f).sin(), (2.0 / f).cos()];
        for (a, e) in table[2].iter().zip(expected) {
            assert!((*a as f64 - e).abs() < 1e-7);
        }
    }
}
