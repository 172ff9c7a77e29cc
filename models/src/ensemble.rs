//! Temporal ensembling (ACT's Algorithm 2) as LeRobot's online `ACTTemporalEnsembler` computes it.
//!
//! Every control step a new chunk covering t..t+K-1 arrives; the action executed at t is the
//! weighted mean of every prediction made for t, with w_i = exp(-c i) and i = 0 the **oldest**
//! prediction (c = 0.01 in the original ACT: older predictions weigh slightly more).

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
    pub fn new(coeff: f64, chunk_size: usize) -> Self {
        let weights: Vec<f64> = (0..chunk_size).map(|i| (-coeff * i as f64).exp()).collect();
        let cumulative = weights
            .iter()
            .scan(0.0, |sum, w| {
                *sum += w;
                Some(*sum)
            })
            .collect();
        Self {
            chunk_size,
            weights,
            cumulative,
            ensembled: Vec::new(),
            counts: Vec::new(),
        }
    }

    pub fn reset(&mut self) {
        self.ensembled.clear();
        self.counts.clear();
    }

    /// Feeds the chunk predicted at this step (exactly `chunk_size` rows) and returns the action to
    /// execute now.
    pub fn update(&mut self, chunk: &[Vec<f32>]) -> Vec<f32> {
        assert_eq!(
            chunk.len(),
            self.chunk_size,
            "a chunk must have chunk_size steps"
        );
        let rows = |c: &[Vec<f32>]| {
            c.iter()
                .map(|r| r.iter().map(|&v| f64::from(v)).collect())
                .collect::<Vec<Vec<f64>>>()
        };
        if self.ensembled.is_empty() {
            self.ensembled = rows(chunk);
            self.counts = vec![1; self.chunk_size];
        } else {
            let k = self.chunk_size;
            for (j, (mean, count)) in self
                .ensembled
                .iter_mut()
                .zip(self.counts.iter_mut())
                .enumerate()
            {
                let c = *count;
                let (old_w, new_w, total) = (
                    self.cumulative[c - 1],
                    self.weights[c.min(k - 1)],
                    self.cumulative[c.min(k - 1)],
                );
                for (m, x) in mean.iter_mut().zip(&chunk[j]) {
                    *m = (*m * old_w + f64::from(*x) * new_w) / total;
                }
                *count = (c + 1).min(k);
            }
            self.ensembled.push(rows(&chunk[k - 1..]).remove(0));
            self.counts.push(1);
        }
        let now = self.ensembled.remove(0);
        self.counts.remove(0);
        now.into_iter().map(|v| v as f32).collect()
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
    fn online_equals_offline_weighted_average() {
        for coeff in [0.01, 0.5, -0.1, 0.0] {
            let (k, width, steps) = (6, 4, 20);
            let mut rng = Rng::new(4);
            let chunks: Vec<Vec<Vec<f32>>> = (0..steps)
                .map(|_| (0..k).map(|_| rng.uniform_vec(width, -1.0, 1.0)).collect())
                .collect();
            let mut ens = TemporalEnsembler::new(coeff, k);
            for t in 0..steps {
                let online = ens.update(&chunks[t]);
                let expected = offline(&chunks, coeff, t);
                for (o, e) in online.iter().zip(&expected) {
                    assert!(
                        (f64::from(*o) - e).abs() < 1e-6,
                        "t {t} c {coeff}: {o} vs {e}"
                    );
                }
            }
            ens.reset();
            assert_eq!(ens.update(&chunks[3]), chunks[3][0]);
        }
    }
}
