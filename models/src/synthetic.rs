//! A synthetic stereo dataset, made in seconds, for exercising training in tests (the phantom of
//! `backend/sim` writes the real demonstrations).
//!
//! It is not the phantom: a flat 2-D drawing of the task with the right structure. A pinkish tissue
//! background, a bowel band across the view, the surgeon's instrument entering from the right and
//! pointing at the target, the robot's grasper entering from the upper left (jaws drawn open or
//! closed), a pinhole stereo pair (baseline 5 mm) so that depth shows as disparity. A scripted
//! expert moves the tip in the camera frame through the five phases, switching on simulated state
//! (arrival, grasp, the surgeon's grasp, the lift), and its commands are the recorded actions.

use image::{Rgb, RgbImage};

use crate::dataset::{DatasetWriter, FrameRecord};
use crate::error::Result;
use crate::rng::Rng;

/// Focal length in pixels at 128 px width; scales with the resolution.
const FOCAL_AT_128: f64 = 110.0;
const BASELINE_M: f64 = 0.005;
const SPEED_M_PER_FRAME: f64 = 0.0015;
const LIFT_M: f64 = 0.03;

#[derive(Debug, Clone, Copy)]
struct Scene {
    width: u32,
    height: u32,
    focal: f64,
    light: f64,
    tint: [f64; 3],
    bowel_v: f64,
    bowel_phase: f64,
}

impl Scene {
    fn project(&self, p: [f64; 3], eye: f64) -> (f64, f64) {
        let z = p[2].max(0.02);
        let u = self.focal * (p[0] - eye * BASELINE_M / 2.0) / z + f64::from(self.width) / 2.0;
        let v = self.focal * p[1] / z + f64::from(self.height) / 2.0;
        (u, v)
    }

    fn bowel_centre(&self, u: f64, t: f64) -> f64 {
        self.bowel_v + 6.0 * (u / 18.0 + self.bowel_phase + 0.05 * t).sin()
    }
}

fn blend(img: &mut RgbImage, x: i64, y: i64, colour: [f64; 3]) {
    if x >= 0 && y >= 0 && (x as u32) < img.width() && (y as u32) < img.height() {
        img.put_pixel(
            x as u32,
            y as u32,
            Rgb(colour.map(|c| c.clamp(0.0, 255.0) as u8)),
        );
    }
}

fn line(img: &mut RgbImage, a: (f64, f64), b: (f64, f64), width: f64, colour: [f64; 3]) {
    let steps = ((b.0 - a.0).abs().max((b.1 - a.1).abs()) * 2.0)
        .ceil()
        .max(1.0) as usize;
    let r = (width / 2.0).ceil() as i64;
    for i in 0..=steps {
        let t = i as f64 / steps as f64;
        let (x, y) = (a.0 + (b.0 - a.0) * t, a.1 + (b.1 - a.1) * t);
        for dy in -r..=r {
            for dx in -r..=r {
                if ((dx * dx + dy * dy) as f64) <= (width / 2.0).powi(2) {
                    blend(img, x.round() as i64 + dx, y.round() as i64 + dy, colour);
                }
            }
        }
    }
}

#[derive(Debug, Clone, Copy)]
struct State {
    tip: [f64; 3],
    gripper_closed: bool,
    surgeon_tip: Option<[f64; 3]>,
    lifted: f64,
}

fn render(scene: &Scene, state: &State, target: [f64; 3], eye: f64, t: f64) -> RgbImage {
    let (w, h) = (scene.width, scene.height);
    let mut img = RgbImage::new(w, h);
    for y in 0..h {
        for x in 0..w {
            // Endoscope light: bright centre, vignetting to the corners.
            let (dx, dy) = (
                f64::from(x) / f64::from(w) - 0.5,
                f64::from(y) / f64::from(h) - 0.5,
            );
            let light = scene.light * (1.0 - 1.2 * (dx * dx + dy * dy));
            let u = f64::from(x);
            let centre = scene.bowel_centre(u, t)
                - state.lifted * scene.focal / target[2]
                    * (-((u - scene.project(target, eye).0) / 25.0).powi(2)).exp();
            let on_bowel = (f64::from(y) - centre).abs() < 9.0;
            let base = if on_bowel {
                [200.0, 90.0, 85.0]
            } else {
                [215.0, 150.0, 140.0]
            };
            // No per-pixel sensor noise here: it would make the embedded PNGs incompressible.
            let c = [0, 1, 2].map(|i| base[i] * scene.tint[i] * light);
            blend(&mut img, i64::from(x), i64::from(y), c);
        }
    }
    // Surgeon's instrument from the right edge.
    if let Some(s) = state.surgeon_tip {
        let tip = scene.project(s, eye);
        line(
            &mut img,
            (f64::from(w) + 10.0, tip.1 - 25.0),
            tip,
            3.0,
            [120.0, 120.0, 130.0],
        );
    }
    // Robot grasper from the upper left, jaws at the tip.
    let tip = scene.project(state.tip, eye);
    line(&mut img, (-10.0, -10.0), tip, 3.0, [40.0, 40.0, 45.0]);
    let spread = if state.gripper_closed { 0.0 } else { 4.0 };
    line(
        &mut img,
        tip,
        (tip.0 + 4.0, tip.1 + 3.0 - spread),
        1.5,
        [230.0, 230.0, 235.0],
    );
    line(
        &mut img,
        tip,
        (tip.0 + 4.0, tip.1 + 3.0 + spread),
        1.5,
        [230.0, 230.0, 235.0],
    );
    img
}

fn towards(from: [f64; 3], to: [f64; 3], speed: f64) -> [f64; 3] {
    let d = [to[0] - from[0], to[1] - from[1], to[2] - from[2]];
    let n = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
    if n <= speed {
        d
    } else {
        d.map(|v| v * speed / n)
    }
}

/// One scripted episode.
pub fn episode(seed: u64, width: u32, height: u32) -> Vec<FrameRecord> {
    let mut rng = Rng::new(seed);
    let scene = Scene {
        width,
        height,
        focal: FOCAL_AT_128 * f64::from(width) / 128.0,
        light: rng.uniform_range(0.85, 1.1),
        tint: [
            rng.uniform_range(0.92, 1.05),
            rng.uniform_range(0.92, 1.05),
            rng.uniform_range(0.92, 1.05),
        ],
        bowel_v: f64::from(height) * rng.uniform_range(0.55, 0.7),
        bowel_phase: rng.uniform_range(0.0, 6.0),
    };
    let depth = 0.1;
    let target_u = f64::from(width) * rng.uniform_range(0.35, 0.65);
    let target_v = scene.bowel_centre(target_u, 0.0);
    let target = [
        (target_u - f64::from(width) / 2.0) * depth / scene.focal,
        (target_v - f64::from(height) / 2.0) * depth / scene.focal,
        depth,
    ];
    let start = [
        target[0] - rng.uniform_range(0.01, 0.03),
        target[1] - rng.uniform_range(0.015, 0.03),
        depth - rng.uniform_range(0.0, 0.02),
    ];
    let other_end = [target[0] + 0.03, target[1], depth];
    let mut state = State {
        tip: start,
        gripper_closed: false,
        surgeon_tip: None,
        lifted: 0.0,
    };
    let idle = 5 + rng.below(6);
    let hold = 8 + rng.below(8);
    let mut phase = 0u8;
    let mut in_phase = 0usize;
    let mut frames = Vec::new();
    for step in 0..400 {
        let t = step as f64;
        // Phase switching on simulated state (not timers, except the surgeon's own pace).
        let arrived = towards(state.tip, target, 1.0)
            .iter()
            .map(|v| v * v)
            .sum::<f64>()
            .sqrt()
            < 0.0015;
        let next = match phase {
            0 if in_phase >= idle => 1,
            1 if arrived && state.gripper_closed => 2,
            2 if in_phase >= hold => 3,
            3 if state.lifted >= LIFT_M - 1e-6 => 4,
            4 if in_phase >= 15 => 5,
            p => p,
        };
        if next == 5 {
            break;
        }
        if next != phase {
            phase = next;
            in_phase = 0;
        }
        let mut delta = [0.0; 3];
        let mut close = state.gripper_closed;
        match phase {
            0 => {}
            1 => {
                state.surgeon_tip = Some([target[0], target[1] - 0.004, depth]);
                if arrived {
                    close = true;
                } else {
                    delta = towards(state.tip, target, SPEED_M_PER_FRAME);
                }
            }
            2 => state.surgeon_tip = Some([other_end[0], other_end[1] - 0.002, depth]),
            3 => {
                let step = (LIFT_M - state.lifted).min(SPEED_M_PER_FRAME);
                delta = [0.0, -step, 0.0];
                state.lifted += step;
            }
            _ => {}
        }
        let left = render(&scene, &state, target, -1.0, t);
        let right = render(&scene, &state, target, 1.0, t);
        let action = [
            delta[0] as f32,
            delta[1] as f32,
            delta[2] as f32,
            f32::from(u8::from(close)),
        ];
        let obs = [
            state.tip[0] as f32,
            state.tip[1] as f32,
            state.tip[2] as f32,
            f32::from(u8::from(state.gripper_closed)),
        ];
        frames.push(FrameRecord {
            left,
            right,
            action,
            state: obs,
            phase,
        });
        // The executed motion carries DART-style noise; the label is the clean command.
        let noise = if phase == 1 { 0.0003 } else { 0.0 };
        for (i, d) in delta.iter().enumerate() {
            state.tip[i] += d + rng.normal() * noise;
        }
        state.gripper_closed = close;
        in_phase += 1;
    }
    frames
}

/// Writes `episodes` synthetic episodes to a new LeRobotDataset v3.0 directory.
pub fn write_dataset(
    root: &std::path::Path,
    episodes: usize,
    seed: u64,
    (width, height): (u32, u32),
    mut progress: impl FnMut(usize),
) -> Result<()> {
    let mut writer = DatasetWriter::create(
        root,
        30,
        "grasp the bowel where the surgeon points and retract it",
    )?;
    for e in 0..episodes {
        writer.add_episode(&episode(
            seed.wrapping_mul(1_000_003).wrapping_add(e as u64),
            width,
            height,
        ))?;
        progress(e + 1);
    }
    writer.finish()?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn episodes_visit_every_phase_in_order_and_are_deterministic() {
        let frames = episode(4, 64, 48);
        let phases: Vec<u8> = frames.iter().map(|f| f.phase).collect();
        assert!(phases.windows(2).all(|w| w[1] == w[0] || w[1] == w[0] + 1));
        assert_eq!(phases.first(), Some(&0));
        assert_eq!(phases.last(), Some(&4));
        assert!(frames.len() > 30 && frames.len() < 200, "{}", frames.len());
        let again = episode(4, 64, 48);
        assert_eq!(frames[20].left, again[20].left);
        assert_eq!(frames[20].action, again[20].action);
        // Stereo: the two eyes differ.
        assert_ne!(frames[20].left, frames[20].right);
    }
}
