//! The RTDE driver against the UR controller emulator, over real sockets.
#![allow(clippy::unwrap_used, reason = "test set-up fails the test")]

use std::net::SocketAddr;
use std::time::Duration;

use surgmoe_robot::driver::{ArmDriver as _, DriverError};
use surgmoe_robot::registers::ProgramState;
use surgmoe_robot::rtde_arm::{ReconnectPolicy, RtdeArm, RtdeConnectError};
use surgmoe_robot::urscript::ServoParameters;
use surgmoe_robot::ursim::{UrSim, UrSimConfig};
use surgmoe_shared::message::RobotMode;

const TIMEOUT: Duration = Duration::from_secs(5);

async fn emulator() -> UrSim {
    UrSim::start(UrSimConfig {
        rtde_bind: SocketAddr::from(([127, 0, 0, 1], 0)),
        secondary_bind: SocketAddr::from(([127, 0, 0, 1], 0)),
        dashboard_bind: SocketAddr::from(([127, 0, 0, 1], 0)),
        ..UrSimConfig::default()
    })
    .await
    .unwrap()
}

/// The driver with our program uploaded and running.
async fn started(sim: &UrSim) -> RtdeArm {
    RtdeArm::start(
        sim.rtde_addr,
        sim.secondary_addr,
        &ServoParameters::default(),
        TIMEOUT,
    )
    .await
    .unwrap()
}

/// Waits (bounded) until `condition` holds on the driver's state.
async fn wait_for(
    arm: &mut RtdeArm,
    what: &str,
    condition: impl Fn(&surgmoe_robot::rtde_arm::RtdeState) -> bool,
) {
    let waited = tokio::time::timeout(TIMEOUT, async {
        loop {
            let state = arm.next_state().await;
            if condition(&state) {
                return;
            }
        }
    })
    .await;
    assert!(
        waited.is_ok(),
        "timed out waiting for {what}: {:?}",
        arm.rtde_state()
    );
}

#[tokio::test]
async fn handshake_and_streaming() {
    let sim = emulator().await;
    let mut arm = started(&sim).await;
    wait_for(&mut arm, "the first package", |s| s.packages > 0).await;
    assert_eq!(arm.state().joints, sim.snapshot().joints);
    let first = arm.rtde_state();
    tokio::time::sleep(Duration::from_millis(400)).await;
    let later = arm.rtde_state();
    // The packages keep coming and the controller's clock advances; how fast is a bench figure
    // (a busy machine lowers it), not an assertion.
    assert!(later.packages > first.packages, "packages keep arriving");
    assert!(later.arm.time_s > first.arm.time_s);
    assert!(
        later.heartbeat_echo > first.heartbeat_echo,
        "the program sees the heartbeat"
    );
    assert_eq!(later.program, Some(ProgramState::Holding));
}

#[tokio::test]
async fn servo_moves_the_emulated_arm() {
    let sim = emulator().await;
    let mut arm = started(&sim).await;
    wait_for(&mut arm, "the first package", |s| s.packages > 0).await;
    let mut target = arm.state().joints;
    target[0] += 0.1;
    arm.servo(&target).unwrap();
    wait_for(&mut arm, "the target", |s| {
        (s.arm.joints[0] - target[0]).abs() < 1e-6
    })
    .await;
    assert!((sim.snapshot().joints[0] - target[0]).abs() < 1e-6);
}

#[tokio::test]
async fn a_heartbeat_stall_stops_within_one_watchdog_period_plus_one_cycle() {
    let sim = emulator().await;
    let config = UrSimConfig::default();
    let mut arm = started(&sim).await;
    wait_for(&mut arm, "the first package", |s| s.packages > 0).await;
    let mut target = arm.state().joints;
    target[1] += 1.0; // far: the arm is still moving when the heartbeat stops
    arm.servo(&target).unwrap();
    wait_for(&mut arm, "motion", |s| {
        s.program == Some(ProgramState::Servoing)
    })
    .await;
    arm.freeze_heartbeat();
    let frozen_echo = arm.rtde_state().heartbeat_echo;
    wait_for(&mut arm, "the watchdog stop", |s| {
        s.program == Some(ProgramState::WatchdogStop)
    })
    .await;
    let stall_s = sim.snapshot().watchdog_tripped_after_s.unwrap();
    assert!(
        stall_s <= config.watchdog_s + config.tick_s + 1e-9,
        "stopped {stall_s} s after the last heartbeat"
    );
    assert!(arm.rtde_state().heartbeat_echo <= frozen_echo + 1);
    let held = sim.snapshot().joints;
    tokio::time::sleep(Duration::from_millis(100)).await;
    assert_eq!(sim.snapshot().joints, held, "the arm stays stopped");
}

#[tokio::test]
async fn a_protective_stop_is_reported_and_refuses_motion_until_reset() {
    let sim = emulator().await;
    let mut arm = started(&sim).await;
    wait_for(&mut arm, "the first package", |s| s.packages > 0).await;
    let mut target = arm.state().joints;
    target[0] += 0.05;
    sim.inject_protective_stop();
    wait_for(&mut arm, "the protective stop", |s| {
        s.arm.mode == RobotMode::ProtectiveStop
    })
    .await;
    assert_eq!(
        arm.servo(&target),
        Err(DriverError::Stopped {
            mode: RobotMode::ProtectiveStop
        })
    );
    assert!(
        arm.acknowledge_stop().is_err(),
        "not while the controller is still stopped"
    );
    sim.unlock_protective_stop();
    wait_for(&mut arm, "the unlock", |s| s.safety_mode == 1).await;
    // The controller cleared it, but the driver still refuses until it is reset explicitly.
    assert!(matches!(
        arm.servo(&target),
        Err(DriverError::Stopped { .. })
    ));
    let before = sim.snapshot().joints;
    assert_eq!(before, arm.state().joints);
    arm.acknowledge_stop().unwrap();
    arm.servo(&target).unwrap();
    wait_for(&mut arm, "motion after reset", |s| {
        (s.arm.joints[0] - target[0]).abs() < 1e-6
    })
    .await;
}

#[tokio::test]
async fn a_dropped_socket_stops_the_arm() {
    let sim = emulator().await;
    let mut arm = started(&sim).await;
    wait_for(&mut arm, "the first package", |s| s.packages > 0).await;
    let mut target = arm.state().joints;
    target[2] -= 1.0;
    arm.servo(&target).unwrap();
    wait_for(&mut arm, "motion", |s| {
        s.program == Some(ProgramState::Servoing)
    })
    .await;
    drop(arm);
    tokio::time::sleep(Duration::from_millis(100)).await;
    let stopped = sim.snapshot();
    assert_eq!(stopped.program, ProgramState::WatchdogStop);
    tokio::time::sleep(Duration::from_millis(100)).await;
    assert_eq!(sim.snapshot().joints, stopped.joints);
    assert!(
        (stopped.joints[2] - target[2]).abs() > 0.5,
        "it stopped short of the target"
    );
}

#[tokio::test]
async fn reconnecting_after_a_lost_controller_never_resumes_motion_by_itself() {
    let sim = emulator().await;
    let (rtde, secondary, dashboard) = (sim.rtde_addr, sim.secondary_addr, sim.dashboard_addr);
    let mut arm = started(&sim).await;
    wait_for(&mut arm, "the first package", |s| s.packages > 0).await;
    let mut target = arm.state().joints;
    target[0] += 0.05;
    drop(sim); // the controller goes away
    wait_for(&mut arm, "the disconnection", |s| {
        s.arm.mode == RobotMode::Disconnected
    })
    .await;
    assert!(arm.is_disconnected());
    assert_eq!(arm.servo(&target), Err(DriverError::Disconnected));

    // Nothing listens: the policy gives up with the connect error.
    let quick = ReconnectPolicy {
        attempts: 2,
        initial_backoff: Duration::from_millis(10),
        max_backoff: Duration::from_millis(20),
    };
    assert!(matches!(
        arm.reconnect(&quick).await,
        Err(RtdeConnectError::Upload { .. } | RtdeConnectError::Connect { .. })
    ));

    // The controller is back on the same ports.
    let sim = UrSim::start(UrSimConfig {
        rtde_bind: rtde,
        secondary_bind: secondary,
        dashboard_bind: dashboard,
        ..UrSimConfig::default()
    })
    .await
    .unwrap();
    arm.reconnect(&ReconnectPolicy::default()).await.unwrap();
    wait_for(&mut arm, "packages again", |s| s.packages > 0).await;
    assert!(
        matches!(arm.servo(&target), Err(DriverError::Stopped { .. })),
        "latched"
    );
    let before = sim.snapshot().joints;
    tokio::time::sleep(Duration::from_millis(50)).await;
    assert_eq!(
        sim.snapshot().joints,
        before,
        "the arm holds after reconnecting"
    );
    arm.acknowledge_stop().unwrap();
    arm.servo(&target).unwrap();
    wait_for(&mut arm, "motion after acknowledging", |s| {
        (s.arm.joints[0] - target[0]).abs() < 1e-6
    })
    .await;
}

#[tokio::test]
async fn non_finite_targets_are_rejected_before_they_are_sent() {
    let sim = emulator().await;
    let mut arm = started(&sim).await;
    wait_for(&mut arm, "the first package", |s| s.packages > 0).await;
    let mut target = arm.state().joints;
    target[4] = f64::NAN;
    assert!(matches!(
        arm.servo(&target),
        Err(DriverError::NonFiniteTarget { .. })
    ));
    tokio::time::sleep(Duration::from_millis(50)).await;
    let state = sim.snapshot();
    assert_eq!(
        state.program,
        ProgramState::Holding,
        "no servo command went out"
    );
    assert!(state.input_double[24..30].iter().all(|v| v.is_finite()));
}

#[tokio::test]
async fn without_our_program_the_driver_refuses_motion() {
    let sim = emulator().await;
    let mut arm = RtdeArm::connect(sim.rtde_addr, TIMEOUT).await.unwrap();
    wait_for(&mut arm, "the first package", |s| s.packages > 0).await;
    let target = arm.state().joints;
    assert_eq!(arm.servo(&target), Err(DriverError::ProgramNotRunning));
    // A script that is not ours is not started.
    let mut foreign = tokio::net::TcpStream::connect(sim.secondary_addr)
        .await
        .unwrap();
    tokio::io::AsyncWriteExt::write_all(
        &mut foreign,
        b"def other():\n  movej([0,0,0,0,0,0])\nend\n",
    )
    .await
    .unwrap();
    drop(foreign);
    tokio::time::sleep(Duration::from_millis(100)).await;
    assert!(!sim.snapshot().program_running);
    assert_eq!(arm.servo(&target), Err(DriverError::ProgramNotRunning));
}

#[tokio::test]
async fn a_second_writer_is_refused_with_in_use() {
    let sim = emulator().await;
    let _first = RtdeArm::connect(sim.rtde_addr, TIMEOUT).await.unwrap();
    let second = RtdeArm::connect(sim.rtde_addr, TIMEOUT).await;
    assert!(
        matches!(&second, Err(RtdeConnectError::InUse { field }) if field == "input_int_register_24"),
        "{second:?}"
    );
}

#[tokio::test]
async fn an_unreachable_controller_is_a_clear_error() {
    let closed = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap();
    let result = RtdeArm::connect(closed, TIMEOUT).await;
    assert!(
        matches!(result, Err(RtdeConnectError::Connect { .. })),
        "{result:?}"
    );
}
