//! `surgmoe sim render|expert|bench` through the real binary, and their errors.
#![allow(
    clippy::unwrap_used,
    reason = "test helpers fail the test on setup errors"
)]

mod common;

use common::{stdout, surgmoe};

#[test]
fn render_writes_the_stereo_pair_and_measures_the_occlusion() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("frame.png");
    let text = stdout(&surgmoe(&[
        "sim",
        "render",
        "--condition",
        "occlusion",
        "--frame",
        "30",
        "--resolution",
        "64x48",
        "--out",
        out.to_str().unwrap(),
    ]));
    let report: serde_json::Value = serde_json::from_str(text.trim()).unwrap();
    assert_eq!(report["condition"], "occlusion");
    assert_eq!(report["frame"], 30);
    let occluded = report["occluded_bowel_fraction"].as_f64().unwrap();
    assert!(occluded > 0.0 && occluded < 1.0, "{occluded}");
    let image = image::open(&out).unwrap();
    assert_eq!(
        (image.width(), image.height()),
        (128, 48),
        "left | right side by side"
    );
}

#[test]
fn expert_and_bench_print_their_figures() {
    let table = stdout(&surgmoe(&[
        "sim",
        "expert",
        "--condition",
        "id",
        "--episodes",
        "3",
    ]));
    let row = table.lines().find(|l| l.starts_with("id ")).unwrap();
    assert!(row.contains("100%"), "{table}");
    assert!(table.contains("labeller confusion"), "{table}");
    let bench = stdout(&surgmoe(&[
        "sim",
        "bench",
        "--frames",
        "20",
        "--resolution",
        "64x48",
    ]));
    assert!(
        bench.contains("control frames/s") && bench.contains("stereo 64x48x2"),
        "{bench}"
    );
}

#[test]
fn unknown_conditions_and_bad_sizes_are_one_line_errors() {
    for args in [
        &[
            "sim",
            "render",
            "--condition",
            "sideways",
            "--out",
            "/tmp/never.png",
        ][..],
        &[
            "sim",
            "render",
            "--resolution",
            "4x4",
            "--out",
            "/tmp/never.png",
        ][..],
        &["sim", "expert", "--condition", "sideways"][..],
    ] {
        let output = surgmoe(args);
        assert!(!output.status.success(), "{args:?} must fail");
        let stderr = String::from_utf8_lossy(&output.stderr);
        assert!(stderr.starts_with("surgmoe: error:"), "{stderr}");
        assert_eq!(stderr.trim().lines().count(), 1, "one line: {stderr}");
    }
}
