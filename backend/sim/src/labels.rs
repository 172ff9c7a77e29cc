//! The paper's automatic phase labeller: phases from the gripper state and the magnitude of the
//! tip's motion, over a whole recorded episode.
//!
//! - before the gripper first closes: `Idle` until the tip starts moving, then `ApproachGrasp`;
//! - closed, before any sustained motion: `Hold`;
//! - closed and moving: `Retract`;
//! - closed and still again after the retraction: `MaintainTension`.
//!
//! Motion counts only when the speed stays above the threshold for `debounce` frames, so sensor
//! noise and single-frame corrections do not flip the label.

use surgmoe_shared::Phase;

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LabellerParams {
    /// Tip speed above which the tip is moving, m per frame.
    pub moving_m_per_frame: f64,
    /// Frames the speed must stay above (or below) the threshold to change the moving state.
    pub debounce: usize,
}

impl Default for LabellerParams {
    fn default() -> Self {
        Self {
            moving_m_per_frame: 0.0004,
            debounce: 3,
        }
    }
}

/// Labels every frame from the tip positions (metres, any fixed frame) and gripper states.
pub fn label_episode(
    tips: &[[f64; 3]],
    gripper_closed: &[bool],
    params: LabellerParams,
) -> Vec<Phase> {
    let n = tips.len().min(gripper_closed.len());
    let speed: Vec<f64> = (0..n)
        .map(|t| {
            if t == 0 {
                return 0.0;
            }
            let d: f64 = (0..3).map(|i| (tips[t][i] - tips[t - 1][i]).powi(2)).sum();
            d.sqrt()
        })
        .collect();
    // Debounced moving state: it changes only after `debounce` consistent frames, and the change is
    // dated back to the first of them.
    let mut moving = vec![false; n];
    let mut state = false;
    let mut t = 0;
    while t < n {
        let candidate = speed[t] > params.moving_m_per_frame;
        if candidate != state {
            let run = (t..n)
                .take_while(|&u| (speed[u] > params.moving_m_per_frame) == candidate)
                .count();
            if run >= params.debounce.max(1) {
                state = candidate;
            }
        }
        moving[t] = state;
        t += 1;
    }
    let mut labels = Vec::with_capacity(n);
    let mut started = false;
    let mut retracted = false;
    for t in 0..n {
        let phase = if !gripper_closed[t] {
            started |= moving[t];
            if started {
                Phase::ApproachGrasp
            } else {
                Phase::Idle
            }
        } else if moving[t] {
            retracted = true;
            Phase::Retract
        } else if retracted {
            Phase::MaintainTension
        } else {
            Phase::Hold
        };
        labels.push(phase);
    }
    labels
}

/// The same rules one frame at a time, for a live display: a change of the moving state is known
/// only once it has lasted `debounce` frames (the offline labeller dates it back to its first
/// frame), so the live label lags the offline one by up to `debounce - 1` frames at each change
/// and agrees with it everywhere else.
#[derive(Debug, Clone, PartialEq)]
pub struct LiveLabeller {
    params: LabellerParams,
    last_tip: Option<[f64; 3]>,
    moving: bool,
    /// Consecutive frames whose speed disagrees with `moving`.
    run: usize,
    /// The current motion began with the jaws closed: a retraction, not the approach's tail.
    moving_closed: bool,
    started: bool,
    retracted: bool,
}

impl LiveLabeller {
    pub fn new(params: LabellerParams) -> Self {
        LiveLabeller {
            params,
            last_tip: None,
            moving: false,
            run: 0,
            moving_closed: false,
            started: false,
            retracted: false,
        }
    }

    /// The label of the next frame.
    pub fn push(&mut self, tip: [f64; 3], gripper_closed: bool) -> Phase {
        let speed = self.last_tip.map_or(0.0, |last| {
            (0..3)
                .map(|i| (tip[i] - last[i]).powi(2))
                .sum::<f64>()
                .sqrt()
        });
        self.last_tip = Some(tip);
        // Written so that a NaN speed counts as not moving.
        let candidate = speed > self.params.moving_m_per_frame;
        if candidate == self.moving {
            self.run = 0;
        } else {
            self.run += 1;
            if self.run >= self.params.debounce.max(1) {
                self.moving = candidate;
                self.moving_closed = candidate && gripper_closed;
                self.run = 0;
            }
        }
        if !gripper_closed {
            self.started |= self.moving;
            if self.started {
                Phase::ApproachGrasp
            } else {
                Phase::Idle
            }
        } else if self.moving && self.moving_closed {
            self.retracted = true;
            Phase::Retract
        } else if self.retracted {
            Phase::MaintainTension
        } else {
            // Closed and still, or the approach's motion not yet seen to stop.
            Phase::Hold
        }
    }
}

/// Frame counts per (reference phase, label) pair, rows: reference, in `Phase::ALL` order.
pub type Confusion = [[u64; 5]; 5];

/// Share of frames where two labelings agree, and the confusion (rows: reference).
pub fn agreement(reference: &[Phase], labels: &[Phase]) -> (f64, Confusion) {
    let mut confusion = [[0u64; 5]; 5];
    for (r, l) in reference.iter().zip(labels) {
        confusion[usize::from(r.id())][usize::from(l.id())] += 1;
    }
    (diagonal_share(&confusion), confusion)
}

/// Adds one episode's confusion to a running total.
pub fn add_confusion(total: &mut Confusion, more: &Confusion) {
    for (row, counts) in total.iter_mut().zip(more) {
        for (t, n) in row.iter_mut().zip(counts) {
            *t += n;
        }
    }
}

/// Share of the counted frames on the diagonal (where the labelings agree); 0 when empty.
pub fn diagonal_share(confusion: &Confusion) -> f64 {
    let total: u64 = confusion.iter().flatten().sum();
    let same: u64 = (0..5).map(|i| confusion[i][i]).sum();
    same as f64 / total.max(1) as f64
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A constructed episode: 10 idle, 30 approach at 1.5 mm/frame, close, 15 hold, 20 retract at
    /// 1.5 mm/frame, 15 maintain; +-0.1 mm of jitter everywhere.
    fn episode() -> (Vec<[f64; 3]>, Vec<bool>, Vec<Phase>) {
        let mut tips = Vec::new();
        let mut closed = Vec::new();
        let mut truth = Vec::new();
        let mut p = [0.0f64, 0.0, 0.1];
        let mut jitter = 0u64;
        let mut push = |p: [f64; 3], c: bool, ph: Phase, tips: &mut Vec<[f64; 3]>| {
            jitter = jitter
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            let j = ((jitter >> 33) as f64 / (1u64 << 31) as f64 - 0.5) * 0.0001;
            tips.push([p[0] + j, p[1] - j, p[2]]);
            closed.push(c);
            truth.push(ph);
        };
        for _ in 0..10 {
            push(p, false, Phase::Idle, &mut tips);
        }
        for _ in 0..30 {
            p[0] += 0.0015;
            push(p, false, Phase::ApproachGrasp, &mut tips);
        }
        for _ in 0..15 {
            push(p, true, Phase::Hold, &mut tips);
        }
        for _ in 0..20 {
            p[1] -= 0.0015;
            push(p, true, Phase::Retract, &mut tips);
        }
        for _ in 0..15 {
            push(p, true, Phase::MaintainTension, &mut tips);
        }
        (tips, closed, truth)
    }

    #[test]
    fn labels_a_constructed_episode_with_the_ground_truth() {
        let (tips, closed, truth) = episode();
        let labels = label_episode(&tips, &closed, LabellerParams::default());
        let (share, confusion) = agreement(&truth, &labels);
        assert!(share >= 0.97, "agreement {share}, confusion {confusion:?}");
        assert_eq!(labels[0], Phase::Idle);
        assert_eq!(*labels.last().unwrap(), Phase::MaintainTension);
        // Phases never go backwards.
        assert!(labels.windows(2).all(|w| w[1].id() >= w[0].id()));
    }

    #[test]
    fn a_single_frame_twitch_does_not_flip_the_label() {
        let (mut tips, closed, _) = episode();
        tips[50][2] += 0.003; // one-frame jump during Hold
        let labels = label_episode(&tips, &closed, LabellerParams::default());
        assert!(
            labels[45..55].iter().all(|p| *p == Phase::Hold),
            "{:?}",
            &labels[45..55]
        );
    }

    #[test]
    fn the_live_labeller_agrees_with_the_offline_one_but_for_its_debounce_lag() {
        // Still, approach, grasp and hold, retract, hold the tension.
        let mut tips = Vec::new();
        let mut closed = Vec::new();
        let mut at = [0.0, 0.0, 0.1];
        for (frames, step, grip) in [
            (10, 0.0, false),
            (20, 0.002, false),
            (10, 0.0, true),
            (20, 0.002, true),
            (15, 0.0, true),
        ] {
            for _ in 0..frames {
                at[0] += step;
                tips.push(at);
                closed.push(grip);
            }
        }
        let params = LabellerParams::default();
        let offline = label_episode(&tips, &closed, params);
        let mut live = LiveLabeller::new(params);
        let online: Vec<Phase> = tips
            .iter()
            .zip(&closed)
            .map(|(t, c)| live.push(*t, *c))
            .collect();
        let differ: Vec<usize> = (0..tips.len())
            .filter(|&t| offline[t] != online[t])
            .collect();
        // Three changes of the moving state, each late by debounce - 1 frames.
        assert_eq!(differ.len(), 3 * (params.debounce - 1), "{differ:?}");
        assert_eq!(online.last(), Some(&Phase::MaintainTension));
        assert!(online.contains(&Phase::Hold) && online.contains(&Phase::Retract));
    }
}
