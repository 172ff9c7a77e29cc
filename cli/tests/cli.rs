//! The `surgmoe` command line refuses to start with a clear message when it cannot work.
#![allow(
    clippy::unwrap_used,
    reason = "test helpers fail the test on setup errors"
)]

use std::net::TcpListener;
mod common;

use common::surgmoe;

fn built_static_dir() -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    std::fs::create_dir(dir.path().join("pkg")).unwrap();
    for file in surgmoe_server::serve::FRONTEND_FILES {
        std::fs::write(dir.path().join(file), b"x").unwrap();
    }
    dir
}

#[test]
fn refuses_to_serve_an_unbuilt_console() {
    let empty = tempfile::tempdir().unwrap();
    let output = surgmoe(&[
        "serve",
        "--bind",
        "127.0.0.1:0",
        "--static-dir",
        &empty.path().to_string_lossy(),
    ]);
    assert!(!output.status.success());
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(
        stderr.starts_with("surgmoe: error: the console is not built"),
        "{stderr}"
    );
    assert!(stderr.contains("scripts/build-frontend"), "{stderr}");
    assert_eq!(
        stderr.trim().lines().count(),
        1,
        "one line, no backtrace: {stderr}"
    );
    assert!(
        output.stdout.is_empty(),
        "no URL is printed for a server that is not running"
    );
}

#[test]
fn refuses_a_port_that_is_taken() {
    let holder = TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = holder.local_addr().unwrap().to_string();
    let dir = built_static_dir();
    let output = surgmoe(&[
        "serve",
        "--bind",
        &addr,
        "--static-dir",
        &dir.path().to_string_lossy(),
    ]);
    assert!(!output.status.success());
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(
        stderr.contains(&format!("address {addr} is already in use")),
        "{stderr}"
    );
    assert!(stderr.contains("--bind"), "{stderr}");
}

#[test]
fn rejects_a_malformed_bind_address() {
    let output = surgmoe(&["serve", "--bind", "localhost:notaport"]);
    assert!(!output.status.success());
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(stderr.contains("--bind"), "{stderr}");
}

#[test]
fn help_names_the_serve_command() {
    let output = surgmoe(&["--help"]);
    assert!(output.status.success());
    assert!(String::from_utf8_lossy(&output.stdout).contains("serve"));
}

/// Joint recordings of the reference set-up pivoting about its trocar, as a robot would log them.
fn pivot_recording() -> (surgmoe_robot::rcm::RcmSetup, Vec<[f64; 6]>) {
    use nalgebra::{Unit, Vector3};
    let setup = surgmoe_robot::rcm::RcmSetup::reference();
    let joints = (0..8)
        .map(|k| {
            let azimuth = f64::from(k) * std::f64::consts::FRAC_PI_4;
            let tilt = 12f64.to_radians();
            let axis = Unit::new_normalize(Vector3::new(
                tilt.sin() * azimuth.cos(),
                tilt.sin() * azimuth.sin(),
                -tilt.cos(),
            ));
            setup.joints_on_shaft(axis, 0.07).unwrap()
        })
        .collect();
    (setup, joints)
}

#[test]
fn calibrates_the_trocar_from_a_recording() {
    let (setup, joints) = pivot_recording();
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("pivot.json");
    let recording = serde_json::json!({ "tool_length_m": 0.35, "joints": joints });
    std::fs::write(&input, recording.to_string()).unwrap();
    let output = surgmoe(&["calibrate", "trocar", "--input", &input.to_string_lossy()]);
    assert!(
        output.status.success(),
        "{}",
        String::from_utf8_lossy(&output.stderr)
    );
    let report: serde_json::Value = serde_json::from_slice(&output.stdout).unwrap();
    let point: Vec<f64> = serde_json::from_value(report["point"].clone()).unwrap();
    for (got, want) in point.iter().zip(setup.trocar_base.iter()) {
        assert!((got - want).abs() < 1e-9, "{report}");
    }
    assert_eq!(report["samples"], 8);
}

#[test]
fn calibrates_the_camera_from_a_recording() {
    let (setup, joints) = pivot_recording();
    let pairs: Vec<serde_json::Value> = joints
        .iter()
        .map(|q| {
            let camera = setup.camera.point_to_camera(&setup.tip_base(q));
            serde_json::json!({ "camera": [camera.x, camera.y, camera.z], "joints": q })
        })
        .collect();
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("hand-eye.json");
    let recording = serde_json::json!({ "tool_length_m": 0.35, "pairs": pairs });
    std::fs::write(&input, recording.to_string()).unwrap();
    let output = surgmoe(&["calibrate", "hand-eye", "--input", &input.to_string_lossy()]);
    assert!(
        output.status.success(),
        "{}",
        String::from_utf8_lossy(&output.stderr)
    );
    let report: serde_json::Value = serde_json::from_slice(&output.stdout).unwrap();
    let translation: Vec<f64> = serde_json::from_value(report["translation"].clone()).unwrap();
    let truth = setup.camera.base_from_camera.translation.vector;
    for (got, want) in translation.iter().zip(truth.iter()) {
        assert!((got - want).abs() < 1e-9, "{report}");
    }
}

#[test]
fn bad_calibration_input_is_a_clear_error() {
    let dir = tempfile::tempdir().unwrap();
    let missing = dir.path().join("missing.json");
    let output = surgmoe(&["calibrate", "trocar", "--input", &missing.to_string_lossy()]);
    assert!(!output.status.success());
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(
        stderr.starts_with("surgmoe: error: cannot read"),
        "{stderr}"
    );

    let corrupt = dir.path().join("corrupt.json");
    std::fs::write(&corrupt, r#"{"tool_length_m": 0.35, "joints": [[0, 1, 2"#).unwrap();
    let output = surgmoe(&["calibrate", "trocar", "--input", &corrupt.to_string_lossy()]);
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(!output.status.success());
    assert!(stderr.contains("is not a valid recording"), "{stderr}");

    let parallel = dir.path().join("parallel.json");
    let (_, joints) = pivot_recording();
    let same = vec![joints[0]; 5];
    std::fs::write(
        &parallel,
        serde_json::json!({ "tool_length_m": 0.35, "joints": same }).to_string(),
    )
    .unwrap();
    let output = surgmoe(&[
        "calibrate",
        "trocar",
        "--input",
        &parallel.to_string_lossy(),
    ]);
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(!output.status.success());
    assert!(
        stderr.contains("pivot the instrument more widely"),
        "{stderr}"
    );
    assert!(output.stdout.is_empty());
}

/// candle looks up its thread count on every product, and without RAYON_NUM_THREADS that lookup
/// parses /proc/cpuinfo; the binary re-executes itself once with the variable set
/// (`surgmoe_models::threads`). The same process (same pid) must carry it and still serve.
#[cfg(target_os = "linux")]
#[test]
fn the_binary_runs_with_its_thread_count_in_the_environment() {
    use std::io::{BufRead, BufReader};
    use std::process::{Command, Stdio};

    let dir = built_static_dir();
    let mut child = Command::new(env!("CARGO_BIN_EXE_surgmoe"))
        .args(["serve", "--bind", "127.0.0.1:0", "--static-dir"])
        .arg(dir.path())
        .env_remove("RAYON_NUM_THREADS")
        .env("RUST_LOG", "warn")
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let mut line = String::new();
    BufReader::new(child.stdout.take().unwrap())
        .read_line(&mut line)
        .unwrap();
    let environ = std::fs::read(format!("/proc/{}/environ", child.id())).unwrap();
    child.kill().unwrap();
    child.wait().unwrap();
    assert!(line.contains("http://127.0.0.1:"), "serving: {line}");
    let threads = environ
        .split(|&b| b == 0)
        .filter_map(|entry| entry.strip_prefix(b"RAYON_NUM_THREADS="))
        .map(|value| String::from_utf8_lossy(value).parse::<usize>().unwrap())
        .next();
    assert!(
        threads.is_some_and(|n| n >= 1),
        "RAYON_NUM_THREADS not set after the re-exec: {threads:?}"
    );
}

#[test]
fn audit_verify_passes_an_intact_log_and_names_the_first_edited_row() {
    use surgmoe_server::audit::{Audit, AuditEntry, AuditKind};
    let dir = tempfile::tempdir().unwrap();
    let path = surgmoe_server::serve::audit_path(dir.path());
    let audit = Audit::open(&path).unwrap();
    for i in 1..=3u64 {
        audit.record(AuditEntry {
            mono_ns: i,
            wall_ms: 1_765_000_000_000 + i,
            kind: AuditKind::Action,
            code: "approve".to_owned(),
            rollout_id: Some("r-000001".to_owned()),
            user: Some("olivia".to_owned()),
            role: Some("operator".to_owned()),
            detail: format!("approval-{i}"),
        });
    }
    audit.close();
    drop(audit);
    let data_dir = dir.path().to_string_lossy().into_owned();
    let intact = surgmoe(&["audit", "verify", "--data-dir", &data_dir]);
    let stdout = String::from_utf8_lossy(&intact.stdout);
    assert!(intact.status.success(), "{stdout}");
    assert!(
        stdout.contains("3 rows on an intact hash chain"),
        "{stdout}"
    );
    // An editor that bypasses SQLite: the second row's detail changed in the file's bytes.
    let mut bytes = std::fs::read(&path).unwrap();
    let at = bytes
        .windows(10)
        .position(|w| w == b"approval-2")
        .expect("the row's text is in the file");
    bytes[at..at + 10].copy_from_slice(b"APPROVAL-2");
    std::fs::write(&path, bytes).unwrap();
    let tampered = surgmoe(&["audit", "verify", "--data-dir", &data_dir]);
    let stderr = String::from_utf8_lossy(&tampered.stderr);
    assert!(!tampered.status.success());
    assert!(stderr.contains("audit row 2 is broken"), "{stderr}");
    // Reading it still works: verify is the check, not a gate on reading.
    assert!(
        surgmoe(&["audit", "--data-dir", &data_dir])
            .status
            .success()
    );
}
