//! What one episode looks like before it starts: the fixed geometry of the phantom (organ bed,
//! trocars, bowel segment), and everything that varies per episode (camera pose, light, tissue
//! appearance, fat, bowel layout and motion, grasp target, robot start), drawn from a seed for a
//! named condition.
//!
//! The world frame is the UR5e base frame (metres, z up); the organ bed is the plane z = 0.
//! Training ranges and the out-of-distribution ranges of each condition are disjoint, and both are
//! written down here and in `docs/sim.md`.

use std::f64::consts::PI;
use std::fmt;
use std::str::FromStr;

use nalgebra::{Isometry3, Point3, Rotation3, Translation3, UnitQuaternion, Vector3};
use surgmoe_shared::rng::Rng;

/// Control and recording rate, frames per second (the paper's policy ran at 27 Hz).
pub const FPS: u32 = 30;
/// Centre of the working area, on the organ bed.
pub const SCENE_CENTRE: Vector3<f64> = Vector3::new(0.47, 0.0, 0.0);
pub const BOWEL_RADIUS_M: f64 = 0.012;
pub const BOWEL_LENGTH_M: f64 = 0.20;
pub const BOWEL_PARTICLES: usize = 41;
/// The surgeon grasps this far along the bowel from the robot's grasp (the opposite end).
pub const SURGEON_GRASP_OFFSET_M: f64 = 0.08;

/// The robot's trocar (its RCM point) and the surgeon's, in the world frame.
pub fn robot_trocar() -> Point3<f64> {
    Point3::from(SCENE_CENTRE + Vector3::new(0.09, 0.03, 0.18))
}

pub fn surgeon_trocar() -> Point3<f64> {
    Point3::from(SCENE_CENTRE + Vector3::new(-0.10, 0.04, 0.17))
}

/// The paper's evaluation conditions (in-distribution and the out-of-distribution axes).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Condition {
    /// In distribution: the training ranges of everything.
    Id,
    /// Targets on a held-out bowel segment, at image positions not seen in training.
    NovelGrasp,
    /// Light intensity far below the training range.
    LowLight,
    /// Fat over part of the bowel (geometry, so the ID buffer measures it).
    Occlusion,
    /// Viewpoint orbited beyond the fixed-viewpoint training range.
    CameraAngle,
    /// Changed tissue appearance (colour, texture, specularity): the ex vivo stand-in.
    ExVivo,
    /// A viewpoint outside the random-viewpoint training range.
    UnseenViewpoint,
}

impl Condition {
    pub const ALL: [Condition; 7] = [
        Condition::Id,
        Condition::NovelGrasp,
        Condition::LowLight,
        Condition::Occlusion,
        Condition::CameraAngle,
        Condition::ExVivo,
        Condition::UnseenViewpoint,
    ];

    pub const fn name(self) -> &'static str {
        match self {
            Condition::Id => "id",
            Condition::NovelGrasp => "novel-grasp",
            Condition::LowLight => "low-light",
            Condition::Occlusion => "occlusion",
            Condition::CameraAngle => "camera-angle",
            Condition::ExVivo => "ex-vivo",
            Condition::UnseenViewpoint => "unseen-viewpoint",
        }
    }
}

impl fmt::Display for Condition {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown {what} {given:?}; expected one of {expected}")]
pub struct UnknownName {
    pub what: &'static str,
    pub given: String,
    pub expected: String,
}

impl FromStr for Condition {
    type Err = UnknownName;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Condition::ALL
            .into_iter()
            .find(|c| c.name() == s)
            .ok_or_else(|| UnknownName {
                what: "condition",
                given: s.to_owned(),
                expected: Condition::ALL.map(Condition::name).join(", "),
            })
    }
}

/// Which viewpoint set an episode belongs to (the paper's two datasets).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Viewpoint {
    Fixed,
    Random,
}

impl Viewpoint {
    pub const fn name(self) -> &'static str {
        match self {
            Viewpoint::Fixed => "fixed",
            Viewpoint::Random => "random",
        }
    }
}

impl FromStr for Viewpoint {
    type Err = UnknownName;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "fixed" => Ok(Viewpoint::Fixed),
            "random" => Ok(Viewpoint::Random),
            _ => Err(UnknownName {
                what: "viewpoint",
                given: s.to_owned(),
                expected: "fixed, random".into(),
            }),
        }
    }
}

/// The stereo endoscope: a parallel pinhole pair looking from `eye` at `look_at`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CameraSpec {
    /// Scope tip (midpoint between the two eyes), world frame.
    pub eye: Point3<f64>,
    pub look_at: Point3<f64>,
    /// Horizontal field of view, radians.
    pub hfov_rad: f64,
    pub baseline_m: f64,
}

/// Spherical placement of the scope around the working area: azimuth about world z (0 = the
/// scope on the +y side), elevation above the bed, distance to the look-at point.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Orbit {
    pub azimuth_rad: f64,
    pub elevation_rad: f64,
    pub distance_m: f64,
}

impl Orbit {
    pub const NOMINAL: Orbit = Orbit {
        azimuth_rad: 0.0,
        elevation_rad: 55.0 * PI / 180.0,
        distance_m: 0.13,
    };

    pub fn camera(self, look_at: Point3<f64>) -> CameraSpec {
        let horizontal = Vector3::new(self.azimuth_rad.sin(), self.azimuth_rad.cos(), 0.0);
        let direction =
            horizontal * self.elevation_rad.cos() + Vector3::z() * self.elevation_rad.sin();
        CameraSpec {
            eye: look_at + direction * self.distance_m,
            look_at,
            hfov_rad: 70f64.to_radians(),
            baseline_m: crate::STEREO_BASELINE_M,
        }
    }
}

impl CameraSpec {
    /// World ← camera (OpenCV convention: x right, y down, z forward) at the scope tip.
    pub fn world_from_camera(&self) -> Isometry3<f64> {
        let forward = (self.look_at - self.eye).normalize();
        let mut right = forward.cross(&Vector3::z());
        if right.norm() < 1e-6 {
            right = Vector3::x();
        }
        let right = right.normalize();
        let down = forward.cross(&right);
        let rotation = Rotation3::from_basis_unchecked(&[right, down, forward]);
        Isometry3::from_parts(
            Translation3::from(self.eye.coords),
            UnitQuaternion::from_rotation_matrix(&rotation),
        )
    }

    /// World ← camera of one eye: the scope tip shifted by ∓ half the baseline along x.
    pub fn world_from_eye(&self, eye: Eye) -> Isometry3<f64> {
        let centre = self.world_from_camera();
        let shift = match eye {
            Eye::Left => -0.5 * self.baseline_m,
            Eye::Right => 0.5 * self.baseline_m,
        };
        centre * Translation3::new(shift, 0.0, 0.0)
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Eye {
    Left,
    Right,
}

/// The scope's light (one fibre bundle at the tip) and the camera's response.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Lighting {
    /// Radiant intensity scale: 1 is the nominal light at the nominal gain.
    pub intensity: f64,
    /// cos^m falloff away from the optical axis.
    pub spot_exponent: f64,
    pub ambient: f64,
    /// Light colour (multiplies every channel).
    pub tint: [f64; 3],
    /// Radial darkening at the image corners (0 = none).
    pub vignetting: f64,
    /// Standard deviation of the sensor noise, in [0, 1] output units.
    pub noise_sigma: f64,
}

/// Tissue appearance: base and secondary albedo, specular strength and sharpness, texture scale.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Material {
    pub albedo: [f64; 3],
    pub secondary: [f64; 3],
    pub specular: f64,
    pub shininess: f64,
    /// Texture frequency, cycles per metre.
    pub texture_per_m: f64,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Appearance {
    pub bowel: Material,
    pub bed: Material,
    pub fat: Material,
}

impl Appearance {
    pub const NOMINAL: Appearance = Appearance {
        bowel: Material {
            albedo: [0.85, 0.45, 0.42],
            secondary: [0.70, 0.25, 0.30],
            specular: 0.45,
            shininess: 90.0,
            texture_per_m: 260.0,
        },
        bed: Material {
            albedo: [0.55, 0.22, 0.20],
            secondary: [0.80, 0.55, 0.40],
            specular: 0.25,
            shininess: 40.0,
            texture_per_m: 90.0,
        },
        fat: Material {
            albedo: [0.95, 0.82, 0.45],
            secondary: [0.90, 0.70, 0.35],
            specular: 0.15,
            shininess: 20.0,
            texture_per_m: 180.0,
        },
    };

    /// The instruments: a dark shaft and polished steel jaws (the same in every condition).
    pub const SHAFT: Material = Material {
        albedo: [0.05, 0.05, 0.06],
        secondary: [0.08, 0.08, 0.09],
        specular: 0.5,
        shininess: 60.0,
        texture_per_m: 10.0,
    };
    pub const JAW: Material = Material {
        albedo: [0.55, 0.56, 0.58],
        secondary: [0.45, 0.46, 0.48],
        specular: 0.9,
        shininess: 120.0,
        texture_per_m: 10.0,
    };

    /// Ex vivo porcine bowel: paler, greyer, drier (weaker, broader highlights), finer texture.
    pub const EX_VIVO_BOWEL: Material = Material {
        albedo: [0.80, 0.62, 0.58],
        secondary: [0.62, 0.48, 0.50],
        specular: 0.15,
        shininess: 25.0,
        texture_per_m: 520.0,
    };
}

/// A fat deposit: an ellipsoid lying on the bowel and bed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FatBlob {
    pub centre: Point3<f64>,
    pub radii: Vector3<f64>,
}

/// How the bowel segment lies on the bed: it runs from the robot's side (+x, arc 0) to the
/// surgeon's side, with a lateral wave.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BowelLayout {
    pub offset: Vector3<f64>,
    pub amplitude_m: f64,
    pub waves: f64,
    pub phase_rad: f64,
    pub yaw_rad: f64,
}

/// Number of bowel layouts in the training set; layout `TRAINING_LAYOUTS` is the held-out one.
pub const TRAINING_LAYOUTS: usize = 6;

impl BowelLayout {
    /// The fixed training set of bowel segments (index 0..TRAINING_LAYOUTS) and, past it, the
    /// held-out segment of the `novel-grasp` condition, shifted to image positions no training
    /// layout covers.
    pub fn numbered(index: usize) -> BowelLayout {
        if index >= TRAINING_LAYOUTS {
            return BowelLayout {
                offset: Vector3::new(0.0, -0.042, 0.0),
                amplitude_m: 0.012,
                waves: 1.2,
                phase_rad: 2.2,
                yaw_rad: -0.20,
            };
        }
        let mut rng = Rng::new(0xB0E1 + index as u64);
        BowelLayout {
            offset: Vector3::new(
                rng.uniform_range(-0.006, 0.006),
                rng.uniform_range(-0.012, 0.012),
                0.0,
            ),
            amplitude_m: rng.uniform_range(0.004, 0.016),
            waves: rng.uniform_range(0.5, 1.4),
            phase_rad: rng.uniform_range(0.0, 2.0 * PI),
            yaw_rad: rng.uniform_range(-0.12, 0.12),
        }
    }

    /// Centreline points at arc positions 0..length, resting on the bed.
    pub fn centreline(&self, particles: usize) -> Vec<Vector3<f64>> {
        let rotation = Rotation3::from_axis_angle(&Vector3::z_axis(), self.yaw_rad);
        let raw: Vec<Vector3<f64>> = (0..particles)
            .map(|i| {
                let u = i as f64 / (particles - 1) as f64;
                let x = 0.10 - BOWEL_LENGTH_M * u;
                let y = self.amplitude_m * (2.0 * PI * self.waves * u + self.phase_rad).sin();
                Vector3::new(x, y, 0.0)
            })
            .collect();
        // Rescale along the path so the arc length equals the rest length (no initial stretch).
        let arc: f64 = raw.windows(2).map(|w| (w[1] - w[0]).norm()).sum();
        let scale = BOWEL_LENGTH_M / arc;
        raw.iter()
            .map(|p| {
                SCENE_CENTRE
                    + self.offset
                    + rotation * (p * scale)
                    + Vector3::new(0.0, 0.0, BOWEL_RADIUS_M)
            })
            .collect()
    }
}

/// Slow drift of the bowel's anchors ("slight movements of the bowel").
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BowelMotion {
    pub amplitude_m: f64,
    pub frequency_hz: f64,
    pub phase_rad: f64,
    pub direction: Vector3<f64>,
}

impl BowelMotion {
    pub fn displacement(&self, time_s: f64) -> Vector3<f64> {
        self.direction
            * (self.amplitude_m * (2.0 * PI * self.frequency_hz * time_s + self.phase_rad).sin())
    }
}

/// The grasp points of the in-distribution design (arc positions from the robot's end).
pub const ID_GRASPS_M: [f64; 8] = [0.050, 0.057, 0.064, 0.071, 0.079, 0.086, 0.093, 0.100];
/// Grasp points on the held-out segment, between and beside the training ones.
pub const NOVEL_GRASPS_M: [f64; 4] = [0.046, 0.061, 0.082, 0.097];
/// The paper's in-distribution design: 20 (start, grasp) combinations.
pub const ID_COMBINATIONS: usize = 20;

/// Start i of the 20 evaluation starts, spread over 12 angular sectors of the view: a point
/// above the bed around the scene centre (world frame).
pub fn evaluation_start(i: usize) -> Vector3<f64> {
    let sector = i % 12;
    let ring = (i / 12) as f64;
    let angle = (sector as f64 + 0.5 + 0.35 * ring) * (2.0 * PI / 12.0);
    let radius = 0.030 + 0.012 * ring;
    SCENE_CENTRE
        + Vector3::new(
            radius * angle.cos(),
            radius * angle.sin(),
            0.045 + 0.01 * ring,
        )
}

/// Everything that makes one episode what it is.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeSpec {
    pub seed: u64,
    pub condition: Condition,
    pub viewpoint: Viewpoint,
    pub camera: CameraSpec,
    pub lighting: Lighting,
    pub appearance: Appearance,
    pub fat: Vec<FatBlob>,
    pub layout: BowelLayout,
    pub layout_index: usize,
    /// Arc position of the robot's target grasp, metres from the robot's end.
    pub target_arc_m: f64,
    pub surgeon_arc_m: f64,
    /// Robot tip start, world frame.
    pub robot_start: Vector3<f64>,
    pub motion: BowelMotion,
    /// How long the surgeon takes before pointing, seconds.
    pub surgeon_delay_s: f64,
}

/// The fixed-viewpoint training jitter and the random-viewpoint training range.
const FIXED_JITTER_RAD: f64 = 0.035;
const RANDOM_AZIMUTH_RAD: f64 = 0.35;
const RANDOM_ELEVATION_RAD: (f64, f64) = (0.80, 1.10);

impl EpisodeSpec {
    /// A demonstration episode for training: every variable drawn from its training range.
    pub fn training(viewpoint: Viewpoint, seed: u64) -> EpisodeSpec {
        let mut rng = Rng::new(seed);
        let layout_index = rng.below(TRAINING_LAYOUTS);
        let target = ID_GRASPS_M[rng.below(ID_GRASPS_M.len())] + rng.uniform_range(-0.003, 0.003);
        let angle = rng.uniform_range(0.0, 2.0 * PI);
        let radius = rng.uniform_range(0.025, 0.05);
        let start = SCENE_CENTRE
            + Vector3::new(
                radius * angle.cos(),
                radius * angle.sin(),
                rng.uniform_range(0.04, 0.06),
            );
        Self::assemble(
            &mut rng,
            seed,
            Condition::Id,
            viewpoint,
            layout_index,
            target,
            start,
        )
    }

    /// Evaluation trial `trial` of `condition` (the paper's design: trial mod 20 picks the
    /// (start, grasp) combination; the seed varies everything else).
    pub fn evaluation(condition: Condition, trial: usize, seed: u64) -> EpisodeSpec {
        let mut rng = Rng::new(seed ^ (trial as u64).wrapping_mul(0x9E37_79B9));
        let combination = trial % ID_COMBINATIONS;
        let start = evaluation_start(combination);
        let viewpoint = if condition == Condition::UnseenViewpoint {
            Viewpoint::Random
        } else {
            Viewpoint::Fixed
        };
        let (layout_index, target) = if condition == Condition::NovelGrasp {
            (
                TRAINING_LAYOUTS,
                NOVEL_GRASPS_M[combination % NOVEL_GRASPS_M.len()],
            )
        } else {
            (
                trial % TRAINING_LAYOUTS,
                ID_GRASPS_M[combination % ID_GRASPS_M.len()],
            )
        };
        Self::assemble(
            &mut rng,
            seed,
            condition,
            viewpoint,
            layout_index,
            target,
            start,
        )
    }

    fn assemble(
        rng: &mut Rng,
        seed: u64,
        condition: Condition,
        viewpoint: Viewpoint,
        layout_index: usize,
        target_arc_m: f64,
        robot_start: Vector3<f64>,
    ) -> EpisodeSpec {
        let look_at = Point3::from(SCENE_CENTRE + Vector3::new(0.0, 0.0, 0.01));
        let jitter = |rng: &mut Rng, r: f64| rng.uniform_range(-r, r);
        let mut orbit = Orbit::NOMINAL;
        match (viewpoint, condition) {
            (_, Condition::UnseenViewpoint) => {
                // Beyond the random set's azimuth range, on either side.
                let side = if rng.uniform() < 0.5 { -1.0 } else { 1.0 };
                orbit.azimuth_rad = side * rng.uniform_range(0.50, 0.65);
                orbit.elevation_rad =
                    rng.uniform_range(RANDOM_ELEVATION_RAD.0, RANDOM_ELEVATION_RAD.1);
            }
            (_, Condition::CameraAngle) => {
                let side = if rng.uniform() < 0.5 { -1.0 } else { 1.0 };
                orbit.azimuth_rad = side * rng.uniform_range(0.26, 0.40);
                orbit.elevation_rad += jitter(rng, FIXED_JITTER_RAD);
            }
            (Viewpoint::Fixed, _) => {
                orbit.azimuth_rad += jitter(rng, FIXED_JITTER_RAD);
                orbit.elevation_rad += jitter(rng, FIXED_JITTER_RAD);
                orbit.distance_m += jitter(rng, 0.003);
            }
            (Viewpoint::Random, _) => {
                orbit.azimuth_rad = jitter(rng, RANDOM_AZIMUTH_RAD);
                orbit.elevation_rad =
                    rng.uniform_range(RANDOM_ELEVATION_RAD.0, RANDOM_ELEVATION_RAD.1);
                orbit.distance_m = rng.uniform_range(0.115, 0.145);
            }
        }
        let camera = orbit.camera(look_at);
        let intensity = if condition == Condition::LowLight {
            rng.uniform_range(0.12, 0.25)
        } else {
            rng.uniform_range(0.85, 1.15)
        };
        let tint = [
            1.0 + jitter(rng, 0.05),
            1.0 + jitter(rng, 0.05),
            1.0 + jitter(rng, 0.05),
        ];
        let lighting = Lighting {
            intensity,
            spot_exponent: 2.0,
            ambient: 0.04,
            tint,
            vignetting: 0.35,
            noise_sigma: 0.012,
        };
        let mut appearance = Appearance::NOMINAL;
        for c in &mut appearance.bowel.albedo {
            *c = (*c * (1.0 + jitter(rng, 0.06))).clamp(0.0, 1.0);
        }
        if condition == Condition::ExVivo {
            appearance.bowel = Appearance::EX_VIVO_BOWEL;
        }
        let layout = BowelLayout::numbered(layout_index);
        let surgeon_arc_m = target_arc_m + SURGEON_GRASP_OFFSET_M;
        let fat = if condition == Condition::Occlusion {
            occluding_fat(rng, &layout, target_arc_m)
        } else {
            Vec::new()
        };
        let motion_angle = rng.uniform_range(0.0, 2.0 * PI);
        let motion = BowelMotion {
            amplitude_m: rng.uniform_range(0.001, 0.003),
            frequency_hz: rng.uniform_range(0.1, 0.3),
            phase_rad: rng.uniform_range(0.0, 2.0 * PI),
            direction: Vector3::new(motion_angle.cos(), motion_angle.sin(), 0.0),
        };
        EpisodeSpec {
            seed,
            condition,
            viewpoint,
            camera,
            lighting,
            appearance,
            fat,
            layout,
            layout_index,
            target_arc_m,
            surgeon_arc_m,
            robot_start,
            motion,
            surgeon_delay_s: rng.uniform_range(0.3, 0.8),
        }
    }
}

/// Fat over part of the bowel, away from the two grasp sites so the task stays possible: one
/// or two deposits beyond the robot's grasp and one between or beyond the grasps.
fn occluding_fat(rng: &mut Rng, layout: &BowelLayout, target_arc_m: f64) -> Vec<FatBlob> {
    let centreline = layout.centreline(BOWEL_PARTICLES);
    let spacing = BOWEL_LENGTH_M / (BOWEL_PARTICLES - 1) as f64;
    let at = |arc: f64| centreline[((arc / spacing).round() as usize).min(BOWEL_PARTICLES - 1)];
    let mut sites = vec![
        (target_arc_m - 0.035).max(0.005),
        target_arc_m + 0.5 * SURGEON_GRASP_OFFSET_M + rng.uniform_range(-0.006, 0.006),
    ];
    if rng.uniform() < 0.5 {
        sites.push((target_arc_m + SURGEON_GRASP_OFFSET_M + 0.035).min(BOWEL_LENGTH_M));
    }
    sites
        .into_iter()
        .map(|arc| {
            let c = at(arc);
            FatBlob {
                centre: Point3::new(
                    c.x,
                    c.y + rng.uniform_range(-0.004, 0.004),
                    BOWEL_RADIUS_M * 1.3,
                ),
                radii: Vector3::new(
                    rng.uniform_range(0.018, 0.026),
                    rng.uniform_range(0.018, 0.024),
                    rng.uniform_range(0.011, 0.015),
                ),
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_camera_looks_at_the_scene_and_the_eyes_are_a_baseline_apart() {
        let camera = Orbit::NOMINAL.camera(Point3::from(SCENE_CENTRE));
        let pose = camera.world_from_camera();
        let centre_in_camera = pose.inverse_transform_point(&Point3::from(SCENE_CENTRE));
        assert!(centre_in_camera.x.abs() < 1e-9 && centre_in_camera.y.abs() < 1e-9);
        assert!((centre_in_camera.z - 0.13).abs() < 1e-9);
        // Image "down" points towards the bed's near side, i.e. the world's -z tilts into +y_cam.
        let up_in_camera = pose.inverse_transform_vector(&Vector3::z());
        assert!(up_in_camera.y < 0.0, "world up is image up: {up_in_camera}");
        let l = camera.world_from_eye(Eye::Left).translation.vector;
        let r = camera.world_from_eye(Eye::Right).translation.vector;
        assert!(((r - l).norm() - crate::STEREO_BASELINE_M).abs() < 1e-12);
    }

    #[test]
    fn layouts_have_the_rest_length_and_the_held_out_one_is_elsewhere() {
        for index in 0..=TRAINING_LAYOUTS {
            let line = BowelLayout::numbered(index).centreline(BOWEL_PARTICLES);
            let arc: f64 = line.windows(2).map(|w| (w[1] - w[0]).norm()).sum();
            assert!((arc - BOWEL_LENGTH_M).abs() < 1e-9);
            assert!(line.iter().all(|p| (p.z - BOWEL_RADIUS_M).abs() < 1e-12));
        }
        let held_out = BowelLayout::numbered(TRAINING_LAYOUTS).offset.y;
        for index in 0..TRAINING_LAYOUTS {
            assert!((BowelLayout::numbered(index).offset.y - held_out).abs() > 0.025);
        }
    }

    #[test]
    fn specs_are_reproducible_and_conditions_leave_the_training_ranges() {
        assert_eq!(
            EpisodeSpec::training(Viewpoint::Fixed, 5),
            EpisodeSpec::training(Viewpoint::Fixed, 5)
        );
        assert_ne!(
            EpisodeSpec::training(Viewpoint::Fixed, 5),
            EpisodeSpec::training(Viewpoint::Fixed, 6)
        );
        for trial in 0..40 {
            let low = EpisodeSpec::evaluation(Condition::LowLight, trial, 1);
            assert!(low.lighting.intensity < 0.5);
            let id = EpisodeSpec::evaluation(Condition::Id, trial, 1);
            assert!(id.lighting.intensity >= 0.85 && id.fat.is_empty());
            assert!(
                !EpisodeSpec::evaluation(Condition::Occlusion, trial, 1)
                    .fat
                    .is_empty()
            );
            let novel = EpisodeSpec::evaluation(Condition::NovelGrasp, trial, 1);
            assert_eq!(novel.layout_index, TRAINING_LAYOUTS);
        }
        assert_eq!(
            "camera-angle".parse::<Condition>(),
            Ok(Condition::CameraAngle)
        );
        assert!("sideways".parse::<Condition>().is_err());
    }
}
