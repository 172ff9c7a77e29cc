//! `surgmoe rig check` against the real `surgmoe ursim` process over real sockets, with a
//! `videotestsrc` camera: the UR5e pre-flight passes on a matching calibration and refuses a
//! wrong one, an unreachable robot or a broken pipeline with one clear line.
#![allow(
    clippy::unwrap_used,
    reason = "test helpers fail the test on setup errors"
)]

mod common;

use std::io::{BufRead as _, BufReader};
use std::path::Path;
use std::process::{Child, Command, Stdio};

use common::{stdout, surgmoe};
use nalgebra::Vector3;
use surgmoe_robot::kinematics::UR5E;
use surgmoe_robot::rcm::GrasperTool;

/// The emulator as its own process; killed on drop.
struct Emulator {
    child: Child,
    rtde: String,
    secondary_port: String,
    joints: [f64; 6],
}

impl Drop for Emulator {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn emulator() -> Emulator {
    emulator_with(&[])
}

fn emulator_with(extra: &[&str]) -> Emulator {
    let mut child = Command::new(env!("CARGO_BIN_EXE_surgmoe"))
        .args([
            "ursim",
            "--bind",
            "127.0.0.1:0",
            "--secondary-bind",
            "127.0.0.1:0",
        ])
        .args(["--dashboard-bind", "127.0.0.1:0"])
        .args(extra)
        .env("RUST_LOG", "warn")
        .stdout(Stdio::piped())
        .spawn()
        .unwrap();
    let mut line = String::new();
    BufReader::new(child.stdout.take().unwrap())
        .read_line(&mut line)
        .unwrap();
    let info: serde_json::Value = serde_json::from_str(&line).unwrap();
    let joints: Vec<f64> = serde_json::from_value(info["actual_q"].clone()).unwrap();
    Emulator {
        rtde: info["rtde"].as_str().unwrap().to_owned(),
        secondary_port: info["secondary"]
            .as_str()
            .unwrap()
            .rsplit(':')
            .next()
            .unwrap()
            .to_owned(),
        joints: joints.try_into().unwrap(),
        child,
    }
}

/// Calibration files for the emulator's start pose: the trocar 8 cm up the shaft (plus
/// `trocar_offset_m` sideways), the endoscope 13 cm behind the tip looking along the shaft.
fn write_calibration(dir: &Path, joints: &[f64; 6], trocar_offset_m: f64) {
    let tip = GrasperTool::straight(0.35).tip_pose(&UR5E.forward(joints));
    let u = tip.rotation * Vector3::z();
    let side = u.cross(&Vector3::x()).normalize();
    let trocar = tip.translation.vector - 0.08 * u + trocar_offset_m * side;
    let camera = tip.translation.vector - 0.13 * u;
    let q = tip.rotation;
    std::fs::write(
        dir.join("trocar.json"),
        serde_json::json!({"point": [trocar.x, trocar.y, trocar.z], "rms_m": 0.0002, "max_m": 0.0004, "samples": 10}).to_string(),
    )
    .unwrap();
    std::fs::write(
        dir.join("hand_eye.json"),
        serde_json::json!({"translation": [camera.x, camera.y, camera.z], "rotation_xyzw": [q.i, q.j, q.k, q.w], "fre_rms_m": 0.0005, "tre_rms_m": 0.0007, "tre_max_m": 0.001, "pairs": 8}).to_string(),
    )
    .unwrap();
}

fn check(
    emulator: &Emulator,
    calibration: &Path,
    camera: &str,
    extra: &[&str],
) -> std::process::Output {
    let mut args = vec![
        "rig",
        "check",
        "--robot",
        &emulator.rtde,
        "--secondary-port",
        &emulator.secondary_port,
        "--camera",
        camera,
        "--calibration",
        calibration.to_str().unwrap(),
        "--size",
        "64x48",
        "--frames",
        "5",
    ];
    args.extend_from_slice(extra);
    surgmoe(&args)
}

#[test]
fn rig_check_passes_on_a_matching_set_up_and_moves_nothing() {
    let sim = emulator();
    let dir = tempfile::tempdir().unwrap();
    write_calibration(dir.path(), &sim.joints, 0.0);
    let pair = dir.path().join("pair.png");
    let text = stdout(&check(
        &sim,
        dir.path(),
        "videotestsrc pattern=smpte is-live=true",
        &["--save", pair.to_str().unwrap()],
    ));
    let report: serde_json::Value = serde_json::from_str(text.trim()).unwrap();
    assert_eq!(report["ready"], true, "{report}");
    assert!(report["rcm_error_mm"].as_f64().unwrap() < 0.01, "{report}");
    assert_eq!(report["camera_frames"], 5);
    let tip_z = report["tip_camera_m"][2].as_f64().unwrap();
    assert!(
        (tip_z - 0.13).abs() < 1e-6,
        "the tip 13 cm in front of the camera: {report}"
    );
    let joints: Vec<f64> = serde_json::from_value(report["joints_rad"].clone()).unwrap();
    let moved = joints
        .iter()
        .zip(sim.joints)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f64::max);
    assert!(moved < 1e-9, "the pre-flight moved the arm by {moved} rad");
    let image = image::open(&pair).unwrap();
    assert_eq!((image.width(), image.height()), (128, 48));
}

#[test]
fn the_emulator_writes_the_calibration_of_its_start_pose_and_rig_check_passes_on_it() {
    let dir = tempfile::tempdir().unwrap();
    let calibration = dir.path().join("calibration");
    let sim = emulator_with(&["--calibration-out", calibration.to_str().unwrap()]);
    for file in ["trocar.json", "hand_eye.json", "setup.json"] {
        assert!(calibration.join(file).is_file(), "{file} written");
    }
    let text = stdout(&check(
        &sim,
        &calibration,
        "videotestsrc pattern=smpte is-live=true",
        &[],
    ));
    let report: serde_json::Value = serde_json::from_str(text.trim()).unwrap();
    assert_eq!(report["ready"], true, "{report}");
    assert!(report["rcm_error_mm"].as_f64().unwrap() < 1e-3, "{report}");
    let tip_z = report["tip_camera_m"][2].as_f64().unwrap();
    assert!(
        (tip_z - 0.13).abs() < 1e-6,
        "the tip 13 cm in front of the camera: {report}"
    );
}

#[test]
fn rig_check_refuses_a_wrong_set_up_with_one_clear_line() {
    let sim = emulator();
    let dir = tempfile::tempdir().unwrap();
    // The trocar 1 cm off the shaft: the start pose does not fit the calibration.
    write_calibration(dir.path(), &sim.joints, 0.01);
    let out = check(&sim, dir.path(), "videotestsrc is-live=true", &[]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        stderr.contains("start pose") && stderr.contains("RCM error"),
        "{stderr}"
    );
    assert_eq!(stderr.trim().lines().count(), 1, "{stderr}");

    write_calibration(dir.path(), &sim.joints, 0.0);
    let out = check(&sim, dir.path(), "nosuchelement", &[]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(stderr.contains("does not parse"), "{stderr}");

    std::fs::write(
        dir.path().join("hand_eye.json"),
        "{\"translation\": [0, 0]}",
    )
    .unwrap();
    let out = check(&sim, dir.path(), "videotestsrc", &[]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("hand_eye.json is not valid"), "{stderr}");

    drop(sim);
    let dir2 = tempfile::tempdir().unwrap();
    write_calibration(dir2.path(), &[0.0, -1.57, 1.57, -1.57, -1.57, 0.0], 0.0);
    let out = surgmoe(&[
        "rig",
        "check",
        "--robot",
        "127.0.0.1:1",
        "--secondary-port",
        "2",
        "--camera",
        "videotestsrc",
        "--calibration",
        dir2.path().to_str().unwrap(),
    ]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        stderr.contains("cannot start the servo program on 127.0.0.1:1"),
        "{stderr}"
    );
}
