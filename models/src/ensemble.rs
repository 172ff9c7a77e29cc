//! Temporal ensembling (ACT's Algorithm 2) as LeRobot's online `ACTTemporalEnsembler` computes it.
//!
//! Every control step a new chunk covering t..t+K-1 arrives; the action executed at t is the
//! weighted mean of every prediction made for t, with w_i = exp(-c i) and i = 0 the **oldest**
//! prediction (c = 0.01 in the original ACT: older predictions weigh slightly more).

use crate::error::{ModelError, Result};

/// Online weighted mean over overlapping chunks; each step is a vector of any fixed width.
#[derive(Debug, Clone)]
pub struct TemporalEnsembler {
    chunk_size: usize,
    weights: Vec<f64>,
    cumulative: Vec<f64>,
    /// Running means for the next steps, oldest first.
    ensembled: Vec<Vec<f64>>,
    counts: Vec<usize>,
}

impl TemporalEnsembler {
    /// Refuses an empty chunk or a non-finite coefficient.
    pub fn new(coeff: f64, chunk_size: usize) -> Result<Self> {
        if chunk_size == 0 || !coeff.is_finite() {
            return Err(ModelError::InvalidConfig(format!(
                "temporal ensembling needs chunk_size > 0 and a finite coefficient (got {chunk_size}, {coeff})"
            )));
        }
        let weights: Vec<f64> = (0..chunk_size).map(|i| (-coeff * i as f64).exp()).collect();
        let cumulative = weights
            .iter()
            .scan(0.0, |sum, w| {
                *sum += w;
                Some(*sum)
            })
            .collect();
        Ok(Self {
            chunk_size,
            weights,
            cumulative,
            ensembled: Vec::new(),
            counts: Vec::new(),
        })
    }

    pub fn reset(&mut self) {
        self.ensembled.clear();
        self.counts.clear();
    }

    /// Feeds the chunk predicted at this step (exactly `chunk_size` rows of one width, all finite)
    /// and returns the action to execute now. A chunk that breaks those rules is refused and leaves
    /// the running means untouched.
    pub fn update(&mut self, chunk: &[Vec<f32>]) -> Result<Vec<f32>> {
        let k = self.chunk_size;
        let width = self
            .ensembled
            .first()
            .map_or_else(|| chunk.first().map_or(0, Vec::len), Vec::len);
        if chunk.len() != k
            || chunk
                .iter()
                .any(|r| r.len() != width || r.iter().any(|v| !v.is_finite()))
        {
            return Err(ModelError::InvalidInput(format!(
                "a chunk for temporal ensembling must have {k} finite rows of width {width}"
            )));
        }
        let row = |r: &[f32]| r.iter().map(|&v| f64::from(v)).collect::<Vec<f64>>();
        if self.ensembled.is_empty() {
            self.ensembled = chunk.iter().map(|r| row(r)).collect();
            self.counts = vec![1; k];
        } else {
            for ((mean, count), new) in self
                .ensembled
                .iter_mut()
                .zip(self.counts.iter_mut())
                .zip(chunk)
            {
                let c = *count;
                let (old_w, new_w, total) = (
                    self.cumulative[c - 1],
                    self.weights[c.min(k - 1)],
                    self.cumulative[c.min(k - 1)],
                );
                for (m, x) in mean.iter_mut().zip(new) {
                    *m = (*m * old_w + f64::from(*x) * new_w) / total;
                }
                *count = (c + 1).min(k);
            }
            self.ensembled.push(row(&chunk[k - 1]));
            self.counts.push(1);
        }
        let now = self.ensembled.remove(0);
        self.counts.remove(0);
        Ok(now.into_iter().map(|v| v as f32).collect())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Rng;

    /// The offline definition: a_t = sum_i w_i a_t^(i) / sum_i w_i over every chunk that covers t,
    /// oldest first.
    fn offline(chunks: &[Vec<Vec<f32>>], coeff: f64, t: usize) -> Vec<f64> {
        let k = chunks[0].len();
        let width = chunks[0][0].len();
        let covering: Vec<&Vec<f32>> = (t.saturating_sub(k - 1)..=t)
            .map(|start| &chunks[start][t - start])
            .collect();
        let mut num = vec![0.0; width];
        let mut den = 0.0;
        for (i, row) in covering.iter().enumerate() {
            let w = (-coeff * i as f64).exp();
            den += w;
            for (n, v) in num.iter_mut().zip(row.iter()) {
                *n += w * f64::from(*v);
            }
        }
        num.into_iter().map(|n| n / den).collect()
    }

    #[test]
    fn invalid_settings_are_refused() {
        assert!(TemporalEnsembler::new(0.01, 0).is_err());
        assert!(TemporalEnsembler::new(f64::NAN, 4).is_err());
    }

    #[test]
    fn online_equals_offline_weighted_average() {
        for coeff in [0.01, 0.5, -0.1, 0.0] {
            let (k, width, steps) = (6, 4, 20);
            let mut rng = Rng::new(4);
            let chunks: Vec<Vec<Vec<f32>>> = (0..steps)
                .map(|_| (0..k).map(|_| rng.uniform_vec(width, -1.0, 1.0)).collect())
                .collect();
            let mut ens = TemporalEnsembler::new(coeff, k).unwrap();
            for t in 0..steps {
                let online = ens.update(&chunks[t]).unwrap();
                let expected = offline(&chunks, coeff, t);
                for (o, e) in online.iter().zip(&expected) {
                    assert!(
                        (f64::from(*o) - e).abs() < 1e-6,
                        "t {t} c {coeff}: {o} vs {e}"
                    );
                }
            }
            ens.reset();
            assert_eq!(ens.update(&chunks[3]).unwrap(), chunks[3][0]);
            // Bad chunks are refused without touching the state.
            assert!(ens.update(&chunks[3][..k - 1]).is_err());
            let mut nan = chunks[4].clone();
            nan[2][1] = f32::NAN;
            assert!(ens.update(&nan).is_err());
            let narrow: Vec<Vec<f32>> = chunks[4].iter().map(|r| r[..2].to_vec()).collect();
            assert!(ens.update(&narrow).is_err());
            let mut fresh = TemporalEnsembler::new(coeff, k).unwrap();
            fresh.update(&chunks[3]).unwrap();
            assert_eq!(
                ens.update(&chunks[4]).unwrap(),
                fresh.update(&chunks[4]).unwrap()
            );
        }
    }
}
