//! The RTDE driver against the UR controller emulator, over real sockets.
#![allow(clippy::unwrap_used, reason = "test set-up fails the test")]

use std::net::SocketAddr;
use std::time::Duration;

use surgmoe_robot::driver::{ArmDriver as _, ArmFault, DriverError};
use surgmoe_robot::kinematics::Joints;
use surgmoe_robot::registers::{ProgramState, SafetyMode};
use surgmoe_robot::rtde_arm::{AcknowledgeError, ReconnectPolicy, RtdeArm, RtdeConnectError};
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

/// Streams targets towards `goal` in steps an RCM controller would send (1 mrad per package).
async fn servo_to(arm: &mut RtdeArm, goal: &Joints) -> Result<(), DriverError> {
    let mut command = arm.state().joints;
    tokio::time::timeout(TIMEOUT, async {
        loop {
            let mut done = true;
            for (q, g) in command.iter_mut().zip(goal) {
                let step = (g - *q).clamp(-0.001, 0.001);
                *q += step;
                done &= (g - *q).abs() < 1e-12;
            }
            arm.servo(&command)?;
            arm.next_state().await;
            if done && (arm.state().joints[0] - goal[0]).abs() < 1e-9 {
                return Ok(());
            }
        }
    })
    .await
    .unwrap_or(Err(DriverError::Disconnected))
}

/// Waits for the driver to latch a fault.
async fn fault_of(arm: &mut RtdeArm) -> ArmFault {
    wait_for(arm, "a latched fault", |s| s.fault.is_some()).await;
    arm.fault().unwrap()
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
        "the program echoes the heartbeat"
    );
    assert_eq!(later.program, Some(ProgramState::Holding));
    assert_eq!(later.fault, None);
    let messages = sim.snapshot().messages;
    assert!(
        messages.iter().any(|m| m.contains("armed")),
        "the program's textmsg output is kept: {messages:?}"
    );
}

#[tokio::test]
async fn servo_moves_the_emulated_arm() {
    let sim = emulator().await;
    let mut arm = started(&sim).await;
    let mut target = arm.state().joints;
    target[0] += 0.05;
    servo_to(&mut arm, &target).await.unwrap();
    assert!((sim.snapshot().joints[0] - target[0]).abs() < 1e-9);
}

#[tokio::test]
async fn a_heartbeat_stall_stops_within_the_programs_watchdog_and_latches() {
    let sim = emulator().await;
    let mut arm = started(&sim).await;
    let mut command = arm.state().joints;
    for _ in 0..50 {
        command[1] += 0.001;
        arm.servo(&command).unwrap();
        arm.next_state().await;
    }
    assert_eq!(arm.rtde_state().program, Some(ProgramState::Servoing));
    arm.freeze_heartbeat();
    assert_eq!(fault_of(&mut arm).await, ArmFault::WatchdogStop);
    assert_eq!(arm.state().mode, RobotMode::Fault);
    // Measured by the controller, outside the program that decides: from the last heartbeat
    // change its RTDE input saw to the stopj the interpreted program issued, in 2 ms cycles.
    let (stop_s, beat_s) =
        sim.with_controller(|c| (c.stops_issued_s.back().copied(), c.heartbeat_changed_at_s));
    let cycles = (stop_s.expect("the program issued a stop") - beat_s) / 0.002;
    let limit = f64::from(ServoParameters::default().watchdog_cycles) + 2.0;
    eprintln!(
        "heartbeat stall: stop issued {cycles:.0} controller cycles after the last heartbeat"
    );
    assert!(
        cycles <= limit + 1e-6,
        "stop {cycles} cycles after the last heartbeat"
    );
    assert!(matches!(
        arm.servo(&command),
        Err(DriverError::Faulted {
            fault: ArmFault::WatchdogStop
        })
    ));
}

#[tokio::test]
async fn a_hung_planner_behind_a_live_link_stops_the_arm() {
    let sim = emulator().await;
    let mut arm = started(&sim).await;
    let mut command = arm.state().joints;
    for _ in 0..20 {
        command[0] += 0.001;
        arm.servo(&command).unwrap();
        arm.next_state().await;
    }
    // No more targets; the RTDE task keeps the heartbeat going.
    assert_eq!(fault_of(&mut arm).await, ArmFault::StaleCommand);
    assert_eq!(
        sim.snapshot().program_state(),
        Some(ProgramState::StaleCommand)
    );
    assert!(arm.rtde_state().heartbeat_echo > 0);
}

#[tokio::test]
async fn stop_then_servo_does_not_clear_a_latch_and_the_grasper_stays() {
    let sim = emulator().await;
    let mut arm = started(&sim).await;
    let start = arm.state().joints;
    let mut far = start;
    far[2] += 0.5; // a caller bug: the program refuses it, never sweeps towards it
    arm.servo(&far).unwrap();
    assert_eq!(
        fault_of(&mut arm).await,
        ArmFault::RejectedTarget { joint: 2 }
    );
    assert_eq!(sim.snapshot().joints, start);
    arm.stop();
    let mut near = start;
    near[2] += 0.001;
    assert!(matches!(arm.servo(&near), Err(DriverError::Faulted { .. })));
    assert!(matches!(
        arm.set_gripper(true),
        Err(DriverError::Faulted { .. })
    ));
    tokio::time::sleep(Duration::from_millis(50)).await;
    let state = sim.snapshot();
    assert_eq!(state.joints, start);
    assert!(!state.gripper_closed);
    assert_eq!(state.program_state(), Some(ProgramState::RejectedTarget));
    // The explicit acknowledge clears it.
    arm.acknowledge_fault().await.unwrap();
    servo_to(&mut arm, &near).await.unwrap();
}

#[tokio::test]
async fn every_stopping_safety_mode_latches_a_typed_fault_until_acknowledged() {
    let sim = emulator().await;
    let mut arm = started(&sim).await;
    for mode in SafetyMode::ALL {
        // A three-position enabling stop is the enabling device's, not a latched fault (below).
        if mode.allows_motion() || mode.is_three_position_stop() {
            continue;
        }
        sim.set_safety_mode(mode);
        assert_eq!(
            fault_of(&mut arm).await,
            ArmFault::Safety { mode },
            "{mode:?}"
        );
        let expected = if mode.is_emergency_stop() {
            RobotMode::EmergencyStop
        } else {
            RobotMode::ProtectiveStop
        };
        assert_eq!(arm.state().mode, expected, "{mode:?}");
        assert!(
            matches!(
                arm.acknowledge_fault().await,
                Err(AcknowledgeError::StillPresent(_))
            ),
            "{mode:?}: not while the controller still stops"
        );
        sim.set_safety_mode(SafetyMode::Normal);
        wait_for(&mut arm, "normal again", |s| s.safety_mode == 1).await;
        assert!(
            arm.fault().is_some(),
            "{mode:?}: cleared by the controller, still latched here"
        );
        arm.acknowledge_fault().await.unwrap();
        assert_eq!(arm.fault(), None);
    }
    let mut target = arm.state().joints;
    target[0] += 0.01;
    servo_to(&mut arm, &target).await.unwrap();
}

#[tokio::test]
async fn an_enabling_device_stop_holds_without_latching_and_ends_with_the_device() {
    let sim = emulator().await;
    let mut arm = started(&sim).await;
    sim.set_enabling_device(false);
    wait_for(&mut arm, "the 3PE stop", |s| {
        s.safety_mode == SafetyMode::SystemThreePositionEnablingStop as i32
    })
    .await;
    let stopped = arm.rtde_state();
    assert_eq!(
        stopped.arm.mode,
        RobotMode::Holding,
        "held, not a protective stop"
    );
    // Many packages later: still no latched fault.
    let later = stopped.packages + 50;
    wait_for(&mut arm, "50 more packages", |s| s.packages >= later).await;
    assert_eq!(arm.fault(), None, "a 3PE stop is not latched");
    sim.set_enabling_device(true);
    wait_for(&mut arm, "normal again", |s| s.safety_mode == 1).await;
    let mut target = arm.state().joints;
    target[0] += 0.01;
    servo_to(&mut arm, &target).await.unwrap();
}

#[tokio::test]
async fn a_protective_stop_is_reported_and_refuses_motion_until_acknowledged() {
    let sim = emulator().await;
    let mut arm = started(&sim).await;
    let mut target = arm.state().joints;
    target[0] += 0.02;
    sim.inject_protective_stop();
    assert_eq!(
        fault_of(&mut arm).await,
        ArmFault::Safety {
            mode: SafetyMode::ProtectiveStop
        }
    );
    assert_eq!(arm.state().mode, RobotMode::ProtectiveStop);
    assert!(matches!(
        arm.servo(&target),
        Err(DriverError::Faulted { .. })
    ));
    assert!(sim.unlock_protective_stop());
    wait_for(&mut arm, "the unlock", |s| s.safety_mode == 1).await;
    // The controller cleared it (its program is paused), the driver still refuses.
    assert!(matches!(
        arm.servo(&target),
        Err(DriverError::Faulted { .. })
    ));
    let before = sim.snapshot().joints;
    assert_eq!(before, arm.state().joints);
    // Acknowledging sends the program again rather than resuming the paused one.
    arm.acknowledge_fault().await.unwrap();
    servo_to(&mut arm, &target).await.unwrap();
}

#[tokio::test]
async fn a_half_open_link_becomes_a_fault() {
    let sim = emulator().await;
    let mut arm = started(&sim).await;
    let frozen = std::time::Instant::now();
    sim.freeze_outputs(true);
    let fault = fault_of(&mut arm).await;
    let after = frozen.elapsed();
    assert!(matches!(fault, ArmFault::LinkLost { .. }), "{fault:?}");
    // A figure, not an assertion (a busy machine delays the reader): the bound is LINK_TIMEOUT.
    eprintln!(
        "half-open link detected after {:.1} ms (LINK_TIMEOUT {} ms)",
        after.as_secs_f64() * 1e3,
        surgmoe_robot::rtde_arm::LINK_TIMEOUT.as_millis()
    );
    sim.freeze_outputs(false);
    wait_for(&mut arm, "packages again", |s| s.packages > 0).await;
    assert!(arm.fault().is_some(), "latched after the link came back");
    arm.acknowledge_fault().await.unwrap();
    let mut target = arm.state().joints;
    target[3] += 0.005;
    servo_to(&mut arm, &target).await.unwrap();
}

#[tokio::test]
async fn a_program_that_stops_echoing_the_heartbeat_is_a_fault() {
    let sim = emulator().await;
    let mut arm = started(&sim).await;
    wait_for(&mut arm, "echo", |s| s.heartbeat_echo > 5).await;
    // Replace the program with one that never echoes (the echo thread removed).
    let text = surgmoe_robot::urscript::render(&ServoParameters::default()).unwrap();
    let mutant = text.replace(
        "write_output_integer_register(24, read_input_integer_register(HEARTBEAT))",
        "x = 0",
    );
    assert_ne!(mutant, text);
    let mut upload = tokio::net::TcpStream::connect(sim.secondary_addr)
        .await
        .unwrap();
    tokio::io::AsyncWriteExt::write_all(&mut upload, mutant.as_bytes())
        .await
        .unwrap();
    drop(upload);
    assert_eq!(fault_of(&mut arm).await, ArmFault::ProgramUnresponsive);
}

#[tokio::test]
async fn a_dropped_socket_stops_the_arm() {
    let sim = emulator().await;
    let mut arm = started(&sim).await;
    let mut command = arm.state().joints;
    for _ in 0..50 {
        command[2] -= 0.001;
        arm.servo(&command).unwrap();
        arm.next_state().await;
    }
    drop(arm);
    tokio::time::sleep(Duration::from_millis(150)).await;
    let stopped = sim.snapshot();
    assert_eq!(stopped.output_int[25], ProgramState::WatchdogStop as i32);
    assert_eq!(
        stopped.runtime,
        surgmoe_robot::ursim::Runtime::Stopped,
        "the controller's RTDE watchdog ended the program too"
    );
    tokio::time::sleep(Duration::from_millis(100)).await;
    assert_eq!(sim.snapshot().joints, stopped.joints);
}

#[tokio::test]
async fn reconnecting_after_a_lost_controller_never_resumes_motion_by_itself() {
    let sim = emulator().await;
    let (rtde, secondary, dashboard) = (sim.rtde_addr, sim.secondary_addr, sim.dashboard_addr);
    let mut arm = started(&sim).await;
    let mut target = arm.state().joints;
    target[0] += 0.01;
    drop(sim); // the controller goes away
    wait_for(&mut arm, "the disconnection", |s| {
        s.arm.mode == RobotMode::Disconnected
    })
    .await;
    assert!(arm.is_disconnected());
    assert!(arm.servo(&target).is_err());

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
    assert_eq!(arm.fault(), Some(ArmFault::Reconnected));
    assert!(matches!(
        arm.servo(&target),
        Err(DriverError::Faulted { .. })
    ));
    let before = sim.snapshot().joints;
    tokio::time::sleep(Duration::from_millis(50)).await;
    assert_eq!(
        sim.snapshot().joints,
        before,
        "the arm holds after reconnecting"
    );
    arm.acknowledge_fault().await.unwrap();
    servo_to(&mut arm, &target).await.unwrap();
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
        state.program_state(),
        Some(ProgramState::Holding),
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
    assert!(!sim.snapshot().program_loaded());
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
