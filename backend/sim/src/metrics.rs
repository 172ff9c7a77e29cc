//! Shape metrics for the success criteria: how straight and fold-free the bowel segment between the
//! two graspers is (chord / arc length, and the sharpest turning angle along the polyline).

use nalgebra::Vector3;

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Straightness {
    /// |p_last - p_first| / sum |p_{i+1} - p_i|: 1 for a straight segment.
    pub chord_over_arc: f64,
    /// The largest angle between consecutive segment directions, radians (0 = straight).
    pub max_turn_rad: f64,
}

/// A retraction counts as straight when chord/arc >= 0.95 and no turn is sharper than this.
pub const MAX_TURN_RAD: f64 = std::f64::consts::FRAC_PI_4;
pub const MIN_CHORD_OVER_ARC: f64 = 0.95;

pub fn straightness(points: &[Vector3<f64>]) -> Straightness {
    if points.len() < 2 {
        return Straightness {
            chord_over_arc: 1.0,
            max_turn_rad: 0.0,
        };
    }
    let segments: Vec<Vector3<f64>> = points.windows(2).map(|w| w[1] - w[0]).collect();
    let arc: f64 = segments.iter().map(Vector3::norm).sum();
    let chord = (points[points.len() - 1] - points[0]).norm();
    let max_turn_rad = segments
        .windows(2)
        .filter_map(|w| {
            let (a, b) = (w[0].try_normalize(1e-12)?, w[1].try_normalize(1e-12)?);
            Some(a.dot(&b).clamp(-1.0, 1.0).acos())
        })
        .fold(0.0, f64::max);
    Straightness {
        chord_over_arc: if arc > 0.0 { chord / arc } else { 1.0 },
        max_turn_rad,
    }
}

impl Straightness {
    pub fn is_straight(&self) -> bool {
        self.chord_over_arc >= MIN_CHORD_OVER_ARC && self.max_turn_rad <= MAX_TURN_RAD
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::PI;

    #[test]
    fn constructed_curves_give_their_known_values() {
        let line: Vec<Vector3<f64>> = (0..10)
            .map(|i| Vector3::new(i as f64 * 0.01, 0.0, 0.0))
            .collect();
        let s = straightness(&line);
        assert!((s.chord_over_arc - 1.0).abs() < 1e-12 && s.max_turn_rad < 1e-9 && s.is_straight());

        // A semicircle sampled finely: chord/arc -> 2r / (pi r) = 2 / pi.
        let n = 2000;
        let arc: Vec<Vector3<f64>> = (0..=n)
            .map(|i| {
                let t = PI * i as f64 / n as f64;
                Vector3::new(t.cos(), t.sin(), 0.0)
            })
            .collect();
        let s = straightness(&arc);
        assert!(
            (s.chord_over_arc - 2.0 / PI).abs() < 1e-5,
            "{}",
            s.chord_over_arc
        );
        assert!(!s.is_straight());

        // A right-angle fold: chord/arc = sqrt(2)/2, turning angle pi/2.
        let fold = [
            Vector3::zeros(),
            Vector3::new(1.0, 0.0, 0.0),
            Vector3::new(1.0, 1.0, 0.0),
        ];
        let s = straightness(&fold);
        assert!((s.chord_over_arc - 2f64.sqrt() / 2.0).abs() < 1e-12);
        assert!((s.max_turn_rad - PI / 2.0).abs() < 1e-12);

        // Nearly straight but with one sharp kink: chord/arc passes, the angle test fails.
        let mut kink: Vec<Vector3<f64>> =
            (0..50).map(|i| Vector3::new(i as f64, 0.0, 0.0)).collect();
        kink[25].y = 0.9;
        let s = straightness(&kink);
        assert!(s.chord_over_arc > 0.95 && s.max_turn_rad > MAX_TURN_RAD && !s.is_straight());
    }
}
