//! The dashboard server (port 29999): power, brakes, play / pause / stop, modes and unlocking
//! protective stops, in the e-Series wording.

use tokio::io::{AsyncReadExt as _, AsyncWriteExt as _};
use tokio::net::TcpStream;

use super::Shared;
use super::controller::{Controller, Runtime};
use crate::registers::{ROBOT_MODE_IDLE, ROBOT_MODE_POWER_OFF, ROBOT_MODE_RUNNING};

/// The dashboard's answer to one command line.
pub fn dashboard_reply(controller: &mut Controller, command: &str) -> String {
    let robot_mode_name = |mode: i32| match mode {
        ROBOT_MODE_POWER_OFF => "POWER_OFF",
        ROBOT_MODE_IDLE => "IDLE",
        ROBOT_MODE_RUNNING => "RUNNING",
        _ => "DISCONNECTED",
    };
    match command.trim() {
        "power on" => {
            if controller.robot_mode == ROBOT_MODE_POWER_OFF {
                controller.robot_mode = ROBOT_MODE_IDLE;
            }
            "Powering on".to_owned()
        }
        "power off" => {
            controller.robot_mode = ROBOT_MODE_POWER_OFF;
            controller.stop_program("power off");
            "Powering off".to_owned()
        }
        "brake release" => {
            if controller.robot_mode == ROBOT_MODE_IDLE {
                controller.robot_mode = ROBOT_MODE_RUNNING;
            }
            "Brake releasing".to_owned()
        }
        "play" if controller.play() => "Starting program".to_owned(),
        "play" => "Failed to execute: play".to_owned(),
        "pause" => {
            controller.pause_program();
            "Pausing program".to_owned()
        }
        "stop" => {
            controller.stop_program("dashboard stop");
            "Stopped".to_owned()
        }
        "programState" => format!(
            "{} surgmoe_servo",
            match controller.runtime {
                Runtime::Playing => "PLAYING",
                Runtime::Paused => "PAUSED",
                Runtime::Stopped => "STOPPED",
            }
        ),
        "robotmode" => format!("Robotmode: {}", robot_mode_name(controller.robot_mode)),
        "safetymode" => format!("Safetymode: {}", controller.safety_mode.name()),
        "safetystatus" => format!("Safetystatus: {}", controller.safety_mode.name()),
        "unlock protective stop" if controller.unlock_protective_stop() => {
            "Protective stop releasing".to_owned()
        }
        "unlock protective stop" => "Cannot unlock protective stop".to_owned(),
        "close safety popup" => "closing safety popup".to_owned(),
        "is in remote control" => "true".to_owned(),
        other => format!("could not understand: '{other}'"),
    }
}

pub(super) async fn serve_dashboard(stream: TcpStream, shared: &Shared) -> std::io::Result<()> {
    use tokio::io::AsyncBufReadExt as _;
    let (read, mut write) = stream.into_split();
    write
        .write_all(b"Connected: Universal Robots Dashboard Server\n")
        .await?;
    let mut lines = tokio::io::BufReader::new(read.take(1 << 16)).lines();
    while let Some(line) = lines.next_line().await? {
        if line.trim() == "quit" {
            write.write_all(b"Disconnected\n").await?;
            return Ok(());
        }
        let reply = dashboard_reply(&mut shared.controller(), &line);
        write.write_all(format!("{reply}\n").as_bytes()).await?;
    }
    Ok(())
}
