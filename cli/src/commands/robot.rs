//! `surgmoe ursim` (the UR controller emulator until Ctrl-C) and `surgmoe calibrate`
//! (trocar and hand-eye solves from recordings; JSON in, JSON report out).

use std::path::Path;

use anyhow::Context as _;
use surgmoe_robot::calibration::{HandEyeInput, TrocarInput};
use surgmoe_robot::ursim::{UrSim, UrSimConfig};

use crate::CalibrationTarget;
use crate::commands::shutdown_signal;

pub(crate) async fn ursim(
    config: UrSimConfig,
    calibration_out: Option<&Path>,
) -> anyhow::Result<()> {
    let sim = UrSim::start(config).await?;
    let state = sim.snapshot();
    if let Some(dir) = calibration_out {
        write_exact_calibration(dir, &state.joints)?;
    }
    // One JSON line that scripts and conformance checks read to know where and what the arm is.
    println!(
        "{}",
        serde_json::json!({
            "rtde": sim.rtde_addr.to_string(),
            "secondary": sim.secondary_addr.to_string(),
            "dashboard": sim.dashboard_addr.to_string(),
            "actual_q": state.joints,
            "actual_TCP_pose": state.tcp_pose(),
            "robot_mode": state.robot_mode,
            "safety_mode": state.safety_mode,
            "calibration": calibration_out.map(|d| d.display().to_string()),
        })
    );
    tracing::info!(addr = %sim.rtde_addr, "UR controller emulator running");
    shutdown_signal().await;
    Ok(())
}

/// The straight grasper the exact calibration assumes, m (the runtime's default tool length).
const EXACT_TOOL_LENGTH_M: f64 = 0.35;

/// The calibration directory for the emulated arm at `joints`, as `serve --robot --calibration`
/// reads it: the geometry is the emulator's own, so nothing is measured and the residuals are 0.
fn write_exact_calibration(dir: &Path, joints: &[f64; 6]) -> anyhow::Result<()> {
    let (trocar, hand_eye) = surgmoe_robot::calibration::exact_for_pose(
        &surgmoe_robot::kinematics::UR5E,
        joints,
        EXACT_TOOL_LENGTH_M,
    );
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    for (name, value) in [
        ("trocar.json", serde_json::to_value(trocar)?),
        ("hand_eye.json", serde_json::to_value(hand_eye)?),
        (
            "setup.json",
            serde_json::json!({ "tool_length_m": EXACT_TOOL_LENGTH_M }),
        ),
    ] {
        let path = dir.join(name);
        std::fs::write(&path, serde_json::to_string_pretty(&value)?)
            .with_context(|| format!("cannot write {}", path.display()))?;
    }
    Ok(())
}

pub(crate) fn calibrate(target: &CalibrationTarget) -> anyhow::Result<()> {
    let arm = surgmoe_robot::kinematics::UR5E;
    let report = match target {
        CalibrationTarget::Trocar { input } => {
            let recording: TrocarInput = read_json(input)?;
            serde_json::to_value(recording.solve(&arm)?)?
        }
        CalibrationTarget::HandEye { input } => {
            let recording: HandEyeInput = read_json(input)?;
            serde_json::to_value(recording.solve(&arm)?)?
        }
    };
    println!("{}", serde_json::to_string_pretty(&report)?);
    Ok(())
}

fn read_json<T: serde::de::DeserializeOwned>(path: &std::path::Path) -> anyhow::Result<T> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    serde_json::from_str(&text)
        .with_context(|| format!("{} is not a valid recording", path.display()))
}
