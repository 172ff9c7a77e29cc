//! `surgmoe ursim` (the UR controller emulator until Ctrl-C) and `surgmoe calibrate`
//! (trocar and hand-eye solves from recordings; JSON in, JSON report out).

use anyhow::Context as _;
use surgmoe_robot::calibration::{HandEyeInput, TrocarInput};
use surgmoe_robot::ursim::{UrSim, UrSimConfig};

use crate::CalibrationTarget;
use crate::commands::shutdown_signal;

pub(crate) async fn ursim(config: UrSimConfig) -> anyhow::Result<()> {
    let sim = UrSim::start(config).await?;
    let state = sim.snapshot();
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
        })
    );
    tracing::info!(addr = %sim.rtde_addr, "UR controller emulator running");
    shutdown_signal().await;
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
