//! Calibration of the set-up: where the trocar is, and where the endoscope is.
//!
//! * Trocar registration by pivoting: with the shaft through the port in N poses, each pose gives
//!   a line (point p_i, axis u_i); the trocar is their least-squares intersection
//!   c = (Σ (I − u_i u_iᵀ))⁻¹ Σ (I − u_i u_iᵀ) p_i. It needs angular spread: with nearly parallel
//!   shafts the system is ill-conditioned and is refused.
//! * Hand-eye for the static endoscope by point registration: the tool tip triangulated in the
//!   camera frame and the same tip from FK in the base frame; the rigid transform by SVD (Kabsch,
//!   with the reflection case corrected). Reported with the fiducial registration error (FRE) and
//!   the leave-one-out target registration error (TRE).

use nalgebra::{
    Isometry3, Matrix3, Point3, Rotation3, Translation3, Unit, UnitQuaternion, Vector3,
};
use serde::{Deserialize, Serialize};

use crate::kinematics::{DhParameters, Joints};
use crate::rcm::GrasperTool;

/// Why a calibration could not be computed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CalibrationError {
    #[error("{what}: {got} samples, at least {need} are needed")]
    TooFewSamples {
        what: &'static str,
        got: usize,
        need: usize,
    },
    #[error("sample {index} is not finite")]
    NonFinite { index: usize },
    #[error(
        "the shaft poses are nearly parallel (spread {spread:.2e}, need {min:.2e}): pivot the instrument more widely"
    )]
    IllConditioned { spread: f64, min: f64 },
    #[error("the points are (nearly) collinear: a rotation about their line is not determined")]
    Degenerate,
    #[error("tool_length_m {length_m} is not a tool length (expected {min_m}..={max_m} m)")]
    InvalidToolLength {
        length_m: f64,
        min_m: f64,
        max_m: f64,
    },
}

/// Plausible instrument lengths from the flange to the tip, m (laparoscopic graspers are
/// 0.3–0.45 m; a wrong unit or a typo gives a wrong trocar and a wrong camera pose).
const TOOL_LENGTH_RANGE_M: (f64, f64) = (0.05, 1.0);

fn check_tool_length(length_m: f64) -> Result<GrasperTool, CalibrationError> {
    let (min_m, max_m) = TOOL_LENGTH_RANGE_M;
    if !(length_m >= min_m && length_m <= max_m) {
        return Err(CalibrationError::InvalidToolLength {
            length_m,
            min_m,
            max_m,
        });
    }
    Ok(GrasperTool::straight(length_m))
}

/// Least-squares trocar point and how well the shaft lines meet there.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct TrocarFit {
    pub point: [f64; 3],
    /// RMS distance of the shaft lines from the point, metres.
    pub rms_m: f64,
    /// Largest distance of a shaft line from the point, metres.
    pub max_m: f64,
    pub samples: usize,
}

/// Smallest eigenvalue of Σ(I − u uᵀ)/N accepted: about (5°)² of angular spread.
const MIN_PIVOT_SPREAD: f64 = 0.0076;

/// The least-squares intersection of lines given as (point on line, direction).
pub fn register_trocar(
    lines: &[(Point3<f64>, Unit<Vector3<f64>>)],
) -> Result<TrocarFit, CalibrationError> {
    if lines.len() < 3 {
        return Err(CalibrationError::TooFewSamples {
            what: "trocar pivoting",
            got: lines.len(),
            need: 3,
        });
    }
    let mut normal = Matrix3::zeros();
    let mut rhs = Vector3::zeros();
    for (index, (point, axis)) in lines.iter().enumerate() {
        if point.iter().chain(axis.iter()).any(|v| !v.is_finite()) {
            return Err(CalibrationError::NonFinite { index });
        }
        let projector = Matrix3::identity() - axis.into_inner() * axis.transpose();
        normal += projector;
        rhs += projector * point.coords;
    }
    let spread = normal.symmetric_eigenvalues().min() / lines.len() as f64;
    if spread < MIN_PIVOT_SPREAD {
        return Err(CalibrationError::IllConditioned {
            spread,
            min: MIN_PIVOT_SPREAD,
        });
    }
    let point = normal
        .try_inverse()
        .ok_or(CalibrationError::IllConditioned {
            spread,
            min: MIN_PIVOT_SPREAD,
        })?
        * rhs;
    let distances: Vec<f64> = lines
        .iter()
        .map(|(p, u)| {
            let offset = point - p.coords;
            (offset - u.into_inner() * u.dot(&offset)).norm()
        })
        .collect();
    Ok(TrocarFit {
        point: point.into(),
        rms_m: rms(&distances),
        max_m: distances.iter().copied().fold(0.0, f64::max),
        samples: lines.len(),
    })
}

/// The shaft line (tip, axis towards the tip) of the tool at joints `q`.
pub fn shaft_line(
    arm: &DhParameters,
    tool: &GrasperTool,
    q: &Joints,
) -> (Point3<f64>, Unit<Vector3<f64>>) {
    let tip = tool.tip_pose(&arm.forward(q));
    (
        Point3::from(tip.translation.vector),
        Unit::new_normalize(tip.rotation * Vector3::z()),
    )
}

/// A rigid registration and its errors.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RigidFit {
    /// Maps camera-frame points to base-frame points.
    pub base_from_camera: Isometry3<f64>,
    /// RMS residual over the points used (FRE), metres.
    pub fre_rms_m: f64,
}

/// The rigid transform that best maps `camera` points onto `base` points (least squares).
pub fn register_points(
    camera: &[Point3<f64>],
    base: &[Point3<f64>],
) -> Result<RigidFit, CalibrationError> {
    let n = camera.len().min(base.len());
    if n < 3 || camera.len() != base.len() {
        return Err(CalibrationError::TooFewSamples {
            what: "hand-eye point pairs",
            got: n,
            need: 3,
        });
    }
    for (index, (c, b)) in camera.iter().zip(base).enumerate() {
        if c.iter().chain(b.iter()).any(|v| !v.is_finite()) {
            return Err(CalibrationError::NonFinite { index });
        }
    }
    let centroid = |points: &[Point3<f64>]| {
        points
            .iter()
            .fold(Vector3::zeros(), |sum, p| sum + p.coords)
            / points.len() as f64
    };
    let (camera_centre, base_centre) = (centroid(camera), centroid(base));
    let covariance = camera
        .iter()
        .zip(base)
        .fold(Matrix3::zeros(), |sum, (c, b)| {
            sum + (b.coords - base_centre) * (c.coords - camera_centre).transpose()
        });
    let svd = covariance.svd(true, true);
    let (Some(u), Some(v_t)) = (svd.u, svd.v_t) else {
        return Err(CalibrationError::Degenerate);
    };
    // Two vanishing singular values: the points lie on a line.
    let mut singular = svd.singular_values;
    singular.as_mut_slice().sort_by(|a, b| b.total_cmp(a));
    if singular[1] <= 1e-12 * singular[0].max(1e-300) {
        return Err(CalibrationError::Degenerate);
    }
    let mut correction = Matrix3::identity();
    if (u * v_t).determinant() < 0.0 {
        correction[(2, 2)] = -1.0; // the best orthogonal map is a reflection: take the rotation
    }
    let rotation = Rotation3::from_matrix_unchecked(u * correction * v_t);
    let translation = base_centre - rotation * camera_centre;
    let base_from_camera = Isometry3::from_parts(
        Translation3::from(translation),
        UnitQuaternion::from_rotation_matrix(&rotation),
    );
    let residuals: Vec<f64> = camera
        .iter()
        .zip(base)
        .map(|(c, b)| (base_from_camera * c - b).norm())
        .collect();
    Ok(RigidFit {
        base_from_camera,
        fre_rms_m: rms(&residuals),
    })
}

/// Leave-one-out target registration error: each point predicted by a fit of all the others.
pub fn leave_one_out_tre(
    camera: &[Point3<f64>],
    base: &[Point3<f64>],
) -> Result<Vec<f64>, CalibrationError> {
    (0..camera.len())
        .map(|left_out| {
            let keep = |points: &[Point3<f64>]| -> Vec<Point3<f64>> {
                points
                    .iter()
                    .enumerate()
                    .filter(|(i, _)| *i != left_out)
                    .map(|(_, p)| *p)
                    .collect()
            };
            let fit = register_points(&keep(camera), &keep(base))?;
            Ok((fit.base_from_camera * camera[left_out] - base[left_out]).norm())
        })
        .collect()
}

fn rms(values: &[f64]) -> f64 {
    (values.iter().map(|v| v * v).sum::<f64>() / values.len().max(1) as f64).sqrt()
}

/// `surgmoe calibrate trocar --input FILE`: joint configurations recorded while the instrument
/// pivots in the port.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrocarInput {
    /// Flange to jaw tip along the flange z axis, metres.
    pub tool_length_m: f64,
    pub joints: Vec<Joints>,
}

/// `surgmoe calibrate hand-eye --input FILE`: the tool tip triangulated in the camera frame at
/// recorded joint configurations.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HandEyeInput {
    pub tool_length_m: f64,
    pub pairs: Vec<HandEyePair>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HandEyePair {
    /// Tip position in the camera frame, metres.
    pub camera: [f64; 3],
    pub joints: Joints,
}

/// The hand-eye result as the CLI prints it.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct HandEyeReport {
    /// Camera origin in the base frame, metres.
    pub translation: [f64; 3],
    /// Camera orientation in the base frame, unit quaternion [x, y, z, w].
    pub rotation_xyzw: [f64; 4],
    pub fre_rms_m: f64,
    pub tre_rms_m: f64,
    pub tre_max_m: f64,
    pub pairs: usize,
}

/// How far up the shaft from the tip the trocar of [`exact_for_pose`] is, metres.
pub const EXACT_TROCAR_DEPTH_M: f64 = 0.08;
/// How far behind the tip, along the shaft, the endoscope of [`exact_for_pose`] is, metres.
pub const EXACT_CAMERA_BACK_M: f64 = 0.13;

/// The calibration of a set-up whose geometry is known exactly instead of measured (the UR
/// controller emulator's): for an arm at `joints` with a straight tool of `tool_length_m`, the
/// trocar [`EXACT_TROCAR_DEPTH_M`] up the shaft from the tip and the endoscope
/// [`EXACT_CAMERA_BACK_M`] behind the tip looking along the shaft (its z axis the tool's), as
/// `surgmoe calibrate` reports them, with zero residuals (nothing was measured).
pub fn exact_for_pose(
    arm: &DhParameters,
    joints: &Joints,
    tool_length_m: f64,
) -> (TrocarFit, HandEyeReport) {
    let tip = GrasperTool::straight(tool_length_m).tip_pose(&arm.forward(joints));
    let along = tip.rotation * Vector3::z();
    let trocar = tip.translation.vector - EXACT_TROCAR_DEPTH_M * along;
    let camera = tip.translation.vector - EXACT_CAMERA_BACK_M * along;
    let q = tip.rotation;
    (
        TrocarFit {
            point: [trocar.x, trocar.y, trocar.z],
            rms_m: 0.0,
            max_m: 0.0,
            samples: 0,
        },
        HandEyeReport {
            translation: [camera.x, camera.y, camera.z],
            rotation_xyzw: [q.i, q.j, q.k, q.w],
            fre_rms_m: 0.0,
            tre_rms_m: 0.0,
            tre_max_m: 0.0,
            pairs: 0,
        },
    )
}

impl TrocarInput {
    pub fn solve(&self, arm: &DhParameters) -> Result<TrocarFit, CalibrationError> {
        let tool = check_tool_length(self.tool_length_m)?;
        let lines: Vec<_> = self
            .joints
            .iter()
            .map(|q| shaft_line(arm, &tool, q))
            .collect();
        register_trocar(&lines)
    }
}

impl HandEyeInput {
    pub fn solve(&self, arm: &DhParameters) -> Result<HandEyeReport, CalibrationError> {
        let tool = check_tool_length(self.tool_length_m)?;
        let camera: Vec<Point3<f64>> = self.pairs.iter().map(|p| Point3::from(p.camera)).collect();
        let base: Vec<Point3<f64>> = self
            .pairs
            .iter()
            .map(|p| Point3::from(tool.tip_pose(&arm.forward(&p.joints)).translation.vector))
            .collect();
        let fit = register_points(&camera, &base)?;
        let tre = if camera.len() > 3 {
            leave_one_out_tre(&camera, &base)?
        } else {
            Vec::new()
        };
        let q = fit.base_from_camera.rotation;
        Ok(HandEyeReport {
            translation: fit.base_from_camera.translation.vector.into(),
            rotation_xyzw: [q.i, q.j, q.k, q.w],
            fre_rms_m: fit.fre_rms_m,
            tre_rms_m: rms(&tre),
            tre_max_m: tre.iter().copied().fold(0.0, f64::max),
            pairs: camera.len(),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kinematics::tests::Rng;
    use crate::rcm::RcmSetup;

    fn gaussian(rng: &mut Rng) -> f64 {
        // Box–Muller
        let u1 = rng.uniform_range(1e-12, 1.0);
        let u2 = rng.uniform_range(0.0, 1.0);
        (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
    }

    fn noisy(rng: &mut Rng, sigma: f64) -> Vector3<f64> {
        Vector3::new(gaussian(rng), gaussian(rng), gaussian(rng)) * sigma
    }

    /// Shaft lines through `trocar`, pivoting up to 25° off vertical, tip points with noise.
    fn pivot_lines(
        rng: &mut Rng,
        trocar: Point3<f64>,
        n: usize,
        sigma: f64,
    ) -> Vec<(Point3<f64>, Unit<Vector3<f64>>)> {
        (0..n)
            .map(|_| {
                let tilt = rng.uniform_range(0.0, 25f64.to_radians());
                let azimuth = rng.uniform_range(0.0, 2.0 * std::f64::consts::PI);
                let axis = Unit::new_normalize(Vector3::new(
                    tilt.sin() * azimuth.cos(),
                    tilt.sin() * azimuth.sin(),
                    -tilt.cos(),
                ));
                let depth = rng.uniform_range(0.04, 0.12);
                (trocar + axis.into_inner() * depth + noisy(rng, sigma), axis)
            })
            .collect()
    }

    #[test]
    fn trocar_registration_recovers_the_port_from_noisy_pivoting() {
        let mut rng = Rng::new(5);
        let trocar = Point3::new(0.45, 0.01, 0.15);
        let exact = register_trocar(&pivot_lines(&mut rng, trocar, 20, 0.0)).unwrap();
        assert!((Point3::from(exact.point) - trocar).norm() < 1e-12);
        assert!(exact.rms_m < 1e-12);
        // 0.5 mm of tip noise, 20 poses.
        let fit = register_trocar(&pivot_lines(&mut rng, trocar, 20, 0.0005)).unwrap();
        let error = (Point3::from(fit.point) - trocar).norm();
        eprintln!(
            "trocar registration, 0.5 mm noise, 20 poses: error {:.3} mm, line RMS {:.3} mm",
            error * 1e3,
            fit.rms_m * 1e3
        );
        assert!(error < 0.002, "trocar error {error} m");
        assert!(fit.rms_m > 0.0002 && fit.rms_m < 0.001);
    }

    #[test]
    fn parallel_shafts_and_too_few_poses_are_refused() {
        let trocar = Point3::new(0.45, 0.0, 0.15);
        let down = -Vector3::z_axis();
        let parallel: Vec<_> = (0..10)
            .map(|i| (trocar + Vector3::new(0.0, 0.0, -0.01 * i as f64), down))
            .collect();
        assert!(matches!(
            register_trocar(&parallel),
            Err(CalibrationError::IllConditioned { .. })
        ));
        assert!(matches!(
            register_trocar(&parallel[..2]),
            Err(CalibrationError::TooFewSamples { got: 2, .. })
        ));
        let mut with_nan = pivot_lines(&mut Rng::new(1), trocar, 5, 0.0);
        with_nan[3].0.x = f64::NAN;
        assert_eq!(
            register_trocar(&with_nan),
            Err(CalibrationError::NonFinite { index: 3 })
        );
    }

    #[test]
    fn hand_eye_registration_recovers_the_camera_pose() {
        let truth = RcmSetup::reference().camera.base_from_camera;
        let mut rng = Rng::new(9);
        let camera: Vec<Point3<f64>> = (0..15)
            .map(|_| {
                Point3::new(
                    rng.uniform_range(-0.05, 0.05),
                    rng.uniform_range(-0.05, 0.05),
                    rng.uniform_range(0.05, 0.15),
                )
            })
            .collect();
        let base: Vec<Point3<f64>> = camera.iter().map(|c| truth * c).collect();
        let exact = register_points(&camera, &base).unwrap();
        let (position, rotation) = crate::kinematics::pose_error(&exact.base_from_camera, &truth);
        assert!(
            position < 1e-12 && rotation < 1e-10,
            "{position} {rotation}"
        );

        // 0.3 mm triangulation noise on the camera points.
        let noisy_camera: Vec<Point3<f64>> =
            camera.iter().map(|c| c + noisy(&mut rng, 0.0003)).collect();
        let fit = register_points(&noisy_camera, &base).unwrap();
        let tre = leave_one_out_tre(&noisy_camera, &base).unwrap();
        let (position, rotation) = crate::kinematics::pose_error(&fit.base_from_camera, &truth);
        eprintln!(
            "hand-eye, 0.3 mm noise, 15 pairs: FRE {:.3} mm, LOO TRE {:.3} mm, pose error {:.3} mm / {:.3}°",
            fit.fre_rms_m * 1e3,
            rms(&tre) * 1e3,
            position * 1e3,
            rotation.to_degrees()
        );
        assert!(fit.fre_rms_m < 0.0006);
        assert!(rms(&tre) < 0.001);
        assert!(position < 0.002 && rotation < 1f64.to_radians());
    }

    #[test]
    fn degenerate_point_sets_are_refused() {
        let line: Vec<Point3<f64>> = (0..5)
            .map(|i| Point3::new(0.01 * i as f64, 0.0, 0.1))
            .collect();
        assert_eq!(
            register_points(&line, &line),
            Err(CalibrationError::Degenerate)
        );
        assert!(matches!(
            register_points(&line[..2], &line[..2]),
            Err(CalibrationError::TooFewSamples { .. })
        ));
        assert!(matches!(
            register_points(&line, &line[..4]),
            Err(CalibrationError::TooFewSamples { .. })
        ));
    }

    #[test]
    fn a_mirrored_point_set_still_gives_a_rotation() {
        // Coplanar points mapped by a reflection: the SVD's best orthogonal map has det −1.
        let camera = [
            Point3::new(0.0, 0.0, 0.0),
            Point3::new(0.1, 0.0, 0.0),
            Point3::new(0.0, 0.1, 0.0),
            Point3::new(0.1, 0.1, 0.0),
        ];
        let base: Vec<Point3<f64>> = camera.iter().map(|p| Point3::new(p.x, p.y, -p.z)).collect();
        let fit = register_points(&camera, &base).unwrap();
        assert!(
            (fit.base_from_camera
                .rotation
                .to_rotation_matrix()
                .matrix()
                .determinant()
                - 1.0)
                .abs()
                < 1e-12
        );
    }

    #[test]
    fn the_input_files_solve_from_joint_recordings() {
        let setup = RcmSetup::reference();
        // Eight shaft directions 15° off the port axis, tip 8 cm in.
        let joints: Vec<Joints> = (0..8)
            .map(|k| {
                let azimuth = k as f64 * std::f64::consts::PI / 4.0;
                let tilt = 15f64.to_radians();
                let axis = Unit::new_normalize(Vector3::new(
                    tilt.sin() * azimuth.cos(),
                    tilt.sin() * azimuth.sin(),
                    -tilt.cos(),
                ));
                setup
                    .joints_on_shaft(axis, 0.08)
                    .expect("reachable pivot pose")
            })
            .collect();
        let input = TrocarInput {
            tool_length_m: 0.35,
            joints,
        };
        let parsed: TrocarInput =
            serde_json::from_str(&serde_json::to_string(&input).unwrap()).unwrap();
        let fit = parsed.solve(&setup.arm).unwrap();
        assert!(
            (Point3::from(fit.point) - setup.trocar_base).norm() < 1e-9,
            "{fit:?}"
        );
        // A tool length in millimetres (or NaN) is refused, not solved.
        for length_m in [350.0, 0.0, f64::NAN, -0.35] {
            let wrong = TrocarInput {
                tool_length_m: length_m,
                joints: input.joints.clone(),
            };
            assert!(
                matches!(
                    wrong.solve(&setup.arm),
                    Err(CalibrationError::InvalidToolLength { .. })
                ),
                "{length_m}"
            );
        }

        let pairs = input
            .joints
            .iter()
            .map(|q| HandEyePair {
                camera: setup
                    .camera
                    .point_to_camera(&setup.tip_base(q))
                    .coords
                    .into(),
                joints: *q,
            })
            .collect();
        let report = HandEyeInput {
            tool_length_m: 0.35,
            pairs,
        }
        .solve(&setup.arm)
        .unwrap();
        let truth = setup.camera.base_from_camera.translation.vector;
        assert!(
            (Vector3::from(report.translation) - truth).norm() < 1e-9,
            "{report:?}"
        );
        assert!(report.tre_max_m < 1e-9);
        assert!(
            serde_json::from_str::<TrocarInput>(r#"{"tool_length_m":0.35,"joints":[[1,2]]}"#)
                .is_err()
        );
    }
}
