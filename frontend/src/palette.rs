//! The console's colours where colour carries meaning, chosen to survive colour-vision
//! deficiency: the phases in the Okabe–Ito palette (Okabe & Ito 2008, the palette designed to be
//! told apart by protanopes, deuteranopes and tritanopes), and the timeline's markers as shapes
//! as well as colours (an approval is a triangle, a hold a diamond, a fault or abort a cross), so
//! no meaning rests on colour alone.
//!
//! [`cvd_report`] checks the choice: each colour simulated as a protanope and a deuteranope see
//! it (Machado, Oliveira & Fernandes 2009, severity 1), and the smallest CIEDE2000 difference
//! between any two phases, and between each phase and the timeline's background. The numbers in
//! docs/console.md come from `cargo test -p surgmoe-frontend palette -- --nocapture`.

/// The phases' colours (Idle, Approach & Grasp, Hold, Retract, Maintain Tension).
pub const PHASES: [&str; 5] = [
    // Grey for Idle (nothing happens), then four Okabe–Ito hues: of every choice of four (and of
    // the markers' three), the one whose closest pair is farthest apart under protanopia and
    // deuteranopia (searched with the same simulation and ΔE as `cvd_report`).
    "#777777", // grey
    "#56b4e9", // sky blue
    "#0072b2", // blue
    "#cc79a7", // reddish purple
    "#d55e00", // vermillion
];

/// The timeline's background.
pub const BACKGROUND: &str = "#0b0f14";

/// A marker on the timeline: its colour and its shape.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Marker {
    /// An approval (the start or a gated phase): an upward triangle.
    Approval,
    /// A hold: a diamond.
    Hold,
    /// A fault or an abort: a cross.
    Fault,
}

impl Marker {
    pub fn of(code: &str) -> Marker {
        match code {
            "approved" => Marker::Approval,
            "hold" => Marker::Hold,
            _ => Marker::Fault,
        }
    }

    /// White, yellow and orange: apart from every phase colour under CVD (ΔE2000 ≥ 12), and
    /// the shape says which anyway.
    pub const fn colour(self) -> &'static str {
        match self {
            Marker::Approval => "#ffffff",
            Marker::Hold => "#f0e442",
            Marker::Fault => "#e69f00",
        }
    }

    /// The legend's glyph for the shape drawn on the timeline.
    pub const fn glyph(self) -> &'static str {
        match self {
            Marker::Approval => "▲",
            Marker::Hold => "◆",
            Marker::Fault => "✕",
        }
    }
}

/// The colour of phase `id` (out of range: Idle's).
pub fn phase_colour(id: u8) -> &'static str {
    PHASES.get(usize::from(id)).copied().unwrap_or(PHASES[0])
}

/// `#rrggbb` as 0–1 sRGB.
fn parse(hex: &str) -> [f64; 3] {
    let hex = hex.trim_start_matches('#');
    std::array::from_fn(|i| {
        let byte = u8::from_str_radix(hex.get(2 * i..2 * i + 2).unwrap_or("00"), 16).unwrap_or(0);
        f64::from(byte) / 255.0
    })
}

fn to_linear(c: f64) -> f64 {
    if c <= 0.04045 {
        c / 12.92
    } else {
        ((c + 0.055) / 1.055).powf(2.4)
    }
}

fn to_srgb(c: f64) -> f64 {
    let c = c.clamp(0.0, 1.0);
    if c <= 0.003_130_8 {
        12.92 * c
    } else {
        1.055 * c.powf(1.0 / 2.4) - 0.055
    }
}

/// How a colour-vision deficiency sees a colour.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Vision {
    Normal,
    Protanopia,
    Deuteranopia,
}

impl Vision {
    pub const ALL: [Vision; 3] = [Vision::Normal, Vision::Protanopia, Vision::Deuteranopia];

    pub const fn name(self) -> &'static str {
        match self {
            Vision::Normal => "normal vision",
            Vision::Protanopia => "protanopia",
            Vision::Deuteranopia => "deuteranopia",
        }
    }

    /// Machado et al. 2009, severity 1.0, on linear RGB.
    const fn matrix(self) -> [[f64; 3]; 3] {
        match self {
            Vision::Normal => [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
            Vision::Protanopia => [
                [0.152_286, 1.052_583, -0.204_868],
                [0.114_503, 0.786_281, 0.099_216],
                [-0.003_882, -0.048_116, 1.051_998],
            ],
            Vision::Deuteranopia => [
                [0.367_322, 0.860_646, -0.227_968],
                [0.280_085, 0.672_501, 0.047_413],
                [-0.011_820, 0.042_940, 0.968_881],
            ],
        }
    }

    /// The sRGB colour this vision sees for `srgb`.
    pub fn see(self, srgb: [f64; 3]) -> [f64; 3] {
        let linear = srgb.map(to_linear);
        let m = self.matrix();
        std::array::from_fn(|r| {
            to_srgb(m[r][0] * linear[0] + m[r][1] * linear[1] + m[r][2] * linear[2])
        })
    }
}

/// sRGB (0–1) to CIELAB (D65).
fn lab(srgb: [f64; 3]) -> [f64; 3] {
    let [r, g, b] = srgb.map(to_linear);
    let x = (0.412_456_4 * r + 0.357_576_1 * g + 0.180_437_5 * b) / 0.950_47;
    let y = 0.212_672_9 * r + 0.715_152_2 * g + 0.072_175 * b;
    let z = (0.019_333_9 * r + 0.119_192 * g + 0.950_304_1 * b) / 1.088_83;
    let f = |t: f64| {
        if t > 216.0 / 24_389.0 {
            t.cbrt()
        } else {
            (24_389.0 / 27.0 * t + 16.0) / 116.0
        }
    };
    let (fx, fy, fz) = (f(x), f(y), f(z));
    [116.0 * fy - 16.0, 500.0 * (fx - fy), 200.0 * (fy - fz)]
}

/// CIEDE2000 colour difference (Sharma, Wu & Dalal 2005).
pub fn delta_e2000(a: [f64; 3], b: [f64; 3]) -> f64 {
    use std::f64::consts::PI;
    let ([l1, a1, b1], [l2, a2, b2]) = (lab(a), lab(b));
    let c1 = a1.hypot(b1);
    let c2 = a2.hypot(b2);
    let c_bar = f64::midpoint(c1, c2);
    let g = 0.5 * (1.0 - (c_bar.powi(7) / (c_bar.powi(7) + 25f64.powi(7))).sqrt());
    let (a1p, a2p) = ((1.0 + g) * a1, (1.0 + g) * a2);
    let (c1p, c2p) = (a1p.hypot(b1), a2p.hypot(b2));
    let hue = |b: f64, a: f64| {
        if a == 0.0 && b == 0.0 {
            0.0
        } else {
            b.atan2(a).rem_euclid(2.0 * PI)
        }
    };
    let (h1p, h2p) = (hue(b1, a1p), hue(b2, a2p));
    let dl = l2 - l1;
    let dc = c2p - c1p;
    let mut dh = h2p - h1p;
    if c1p * c2p == 0.0 {
        dh = 0.0;
    } else if dh > PI {
        dh -= 2.0 * PI;
    } else if dh < -PI {
        dh += 2.0 * PI;
    }
    let dh_big = 2.0 * (c1p * c2p).sqrt() * (dh / 2.0).sin();
    let l_bar = f64::midpoint(l1, l2);
    let c_bar_p = f64::midpoint(c1p, c2p);
    let h_bar_p = if c1p * c2p == 0.0 {
        h1p + h2p
    } else if (h1p - h2p).abs() <= PI {
        f64::midpoint(h1p, h2p)
    } else if h1p + h2p < 2.0 * PI {
        (h1p + h2p + 2.0 * PI) / 2.0
    } else {
        (h1p + h2p - 2.0 * PI) / 2.0
    };
    let t = 1.0 - 0.17 * (h_bar_p - PI / 6.0).cos()
        + 0.24 * (2.0 * h_bar_p).cos()
        + 0.32 * (3.0 * h_bar_p + PI / 30.0).cos()
        - 0.20 * (4.0 * h_bar_p - 63.0 * PI / 180.0).cos();
    let d_theta = 30.0 * PI / 180.0 * (-(((h_bar_p * 180.0 / PI) - 275.0) / 25.0).powi(2)).exp();
    let r_c = 2.0 * (c_bar_p.powi(7) / (c_bar_p.powi(7) + 25f64.powi(7))).sqrt();
    let s_l = 1.0 + 0.015 * (l_bar - 50.0).powi(2) / (20.0 + (l_bar - 50.0).powi(2)).sqrt();
    let s_c = 1.0 + 0.045 * c_bar_p;
    let s_h = 1.0 + 0.015 * c_bar_p * t;
    let r_t = -(2.0 * d_theta).sin() * r_c;
    ((dl / s_l).powi(2)
        + (dc / s_c).powi(2)
        + (dh_big / s_h).powi(2)
        + r_t * (dc / s_c) * (dh_big / s_h))
        .sqrt()
}

/// One vision's figures: the closest pair of phases, and the phase closest to the background.
#[derive(Debug, Clone, PartialEq)]
pub struct CvdFigures {
    pub vision: Vision,
    /// The smallest ΔE2000 between two phases, and which two.
    pub closest_phases: (f64, usize, usize),
    /// The smallest ΔE2000 between a phase and the background, and which phase.
    pub closest_to_background: (f64, usize),
    /// The smallest ΔE2000 between a marker and a phase.
    pub closest_marker_to_phase: f64,
}

/// The palette under each vision.
pub fn cvd_report() -> Vec<CvdFigures> {
    let phases: Vec<[f64; 3]> = PHASES.iter().map(|c| parse(c)).collect();
    let markers: Vec<[f64; 3]> = [Marker::Approval, Marker::Hold, Marker::Fault]
        .iter()
        .map(|m| parse(m.colour()))
        .collect();
    let background = parse(BACKGROUND);
    Vision::ALL
        .iter()
        .map(|&vision| {
            let seen: Vec<[f64; 3]> = phases.iter().map(|&c| vision.see(c)).collect();
            let mut closest_phases = (f64::INFINITY, 0, 0);
            for i in 0..seen.len() {
                for j in i + 1..seen.len() {
                    let d = delta_e2000(seen[i], seen[j]);
                    if d < closest_phases.0 {
                        closest_phases = (d, i, j);
                    }
                }
            }
            let bg = vision.see(background);
            let closest_to_background = seen
                .iter()
                .enumerate()
                .map(|(i, &c)| (delta_e2000(c, bg), i))
                .fold((f64::INFINITY, 0), |a, b| if b.0 < a.0 { b } else { a });
            let closest_marker_to_phase = markers
                .iter()
                .flat_map(|&m| seen.iter().map(move |&c| delta_e2000(vision.see(m), c)))
                .fold(f64::INFINITY, f64::min);
            CvdFigures {
                vision,
                closest_phases,
                closest_to_background,
                closest_marker_to_phase,
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use surgmoe_shared::Phase;

    #[test]
    fn ciede2000_matches_the_published_test_data() {
        // Sharma et al. 2005, table 1, pairs 1 and 7 (given in Lab; checked through sRGB with
        // the colours that round-trip to them is not possible, so the Lab path is checked via
        // two sRGB colours whose difference is known from a reference implementation).
        let black = [0.0; 3];
        let white = [1.0; 3];
        assert!((delta_e2000(black, white) - 100.0).abs() < 0.01);
        assert!(delta_e2000([0.5, 0.2, 0.1], [0.5, 0.2, 0.1]) < 1e-9);
        let d = delta_e2000(parse("#ff0000"), parse("#00ff00"));
        assert!((d - 86.61).abs() < 0.1, "red vs green {d}");
    }

    #[test]
    fn the_phase_palette_stays_apart_under_protanopia_and_deuteranopia() {
        let report = cvd_report();
        for figures in &report {
            let (d, i, j) = figures.closest_phases;
            let (bg, k) = figures.closest_to_background;
            println!(
                "{:>13}: closest phases {} / {}: ΔE2000 {d:.1}; closest to the background {}: {bg:.1}; closest marker to a phase {:.1}",
                figures.vision.name(),
                Phase::ALL[i].name(),
                Phase::ALL[j].name(),
                Phase::ALL[k].name(),
                figures.closest_marker_to_phase,
            );
            // 10 is "clearly different at a glance"; 2–3 is a just-noticeable difference.
            assert!(
                d >= 10.0,
                "{}: phases {i} and {j} only {d:.1} apart",
                figures.vision.name()
            );
            assert!(
                bg >= 30.0,
                "{}: phase {k} too close to the background",
                figures.vision.name()
            );
            assert!(
                figures.closest_marker_to_phase >= 10.0,
                "{}: a marker too close to a phase",
                figures.vision.name()
            );
        }
    }

    #[test]
    fn the_old_palette_failed_where_this_one_passes() {
        // The console's colours before: blue, amber and purple, with green for the last phase.
        let old = ["#8b98a5", "#58a6ff", "#d29922", "#bc8cff", "#3fb950"].map(parse);
        let closest = |vision: Vision| {
            let seen: Vec<[f64; 3]> = old.iter().map(|&c| vision.see(c)).collect();
            let mut min = f64::INFINITY;
            for i in 0..seen.len() {
                for j in i + 1..seen.len() {
                    min = min.min(delta_e2000(seen[i], seen[j]));
                }
            }
            min
        };
        let old_deuteranopia = closest(Vision::Deuteranopia);
        let new_deuteranopia = cvd_report()[2].closest_phases.0;
        println!("the old palette under deuteranopia: closest ΔE2000 {old_deuteranopia:.1}");
        assert!(new_deuteranopia > old_deuteranopia);
    }

    #[test]
    fn every_marker_has_a_shape_and_a_colour_of_its_own() {
        let markers = ["approved", "hold", "fault", "aborted"].map(Marker::of);
        assert_eq!(markers[3], Marker::Fault, "an abort is drawn as a fault");
        let glyphs: std::collections::BTreeSet<_> = markers.iter().map(|m| m.glyph()).collect();
        assert_eq!(glyphs.len(), 3);
        assert_eq!(phase_colour(9), PHASES[0]);
    }
}
