//! The emulated controller executing our servo program (the rendered script itself). Each rule
//! of the program has a test here that fails when the rule is removed from the script.

use std::net::SocketAddr;

use tokio::net::TcpStream;

use super::*;
use crate::registers::{self, Command, ProgramState};
use crate::rtde::{DataType, Value};
use crate::urscript::{ServoParameters, render};

fn config() -> UrSimConfig {
    UrSimConfig {
        rtde_bind: SocketAddr::from(([127, 0, 0, 1], 0)),
        secondary_bind: SocketAddr::from(([127, 0, 0, 1], 0)),
        dashboard_bind: SocketAddr::from(([127, 0, 0, 1], 0)),
        ..UrSimConfig::default()
    }
}

/// Drives the controller's registers as the RTDE driver does: one input package per cycle.
struct Bench {
    c: Controller,
    beat: i32,
    counter: i32,
}

impl Bench {
    fn with_program(text: &str) -> Bench {
        let mut c = Controller::new(config()).unwrap();
        c.load_program(text).unwrap();
        Bench {
            c,
            beat: 0,
            counter: 0,
        }
    }

    fn new() -> Bench {
        Bench::with_program(&render(&ServoParameters::default()).unwrap())
    }

    fn int(&mut self, register: usize, value: i32) {
        self.c.write_input(
            &format!("input_int_register_{register}"),
            Value::Int32(value),
        );
    }

    fn target(&mut self, q: &Joints) {
        for (i, v) in q.iter().enumerate() {
            self.c.write_input(
                &format!("input_double_register_{}", registers::JOINT_TARGET + i),
                Value::Double(*v),
            );
        }
    }

    /// One cycle: a fresh heartbeat, `command`, and (when given) a new target.
    fn cycle(&mut self, command: Command, target: Option<&Joints>) {
        self.beat += 1;
        self.int(registers::HEARTBEAT, self.beat);
        self.int(registers::COMMAND, command as i32);
        if let Some(q) = target {
            self.counter += 1;
            self.int(registers::TARGET_COUNTER, self.counter);
            self.target(q);
        }
        self.c.tick();
    }

    /// A cycle in which the driver wrote nothing (a hung process).
    fn silent_cycle(&mut self) {
        self.c.tick();
    }

    /// Holds until the program has armed.
    fn armed(mut self) -> Bench {
        for _ in 0..3 {
            self.cycle(Command::Hold, None);
        }
        assert_eq!(self.c.program_state(), Some(ProgramState::Holding));
        self
    }

    fn state(&self) -> Option<ProgramState> {
        self.c.program_state()
    }
}

fn step_rad() -> f64 {
    ServoParameters::default().max_step_rad
}

#[test]
fn the_program_follows_targets_and_echoes_the_heartbeat() {
    let mut b = Bench::new().armed();
    let start = b.c.joints;
    for k in 1..=10 {
        let mut q = start;
        q[0] += 0.001 * f64::from(k);
        b.cycle(Command::Servo, Some(&q));
        assert_eq!(b.c.joints, q, "cycle {k}");
    }
    assert_eq!(b.state(), Some(ProgramState::Servoing));
    assert_eq!(b.c.output_int[registers::HEARTBEAT_ECHO], b.beat);
    assert!((b.c.joint_speeds[0] - 0.001 / 0.002).abs() < 1e-9);
    assert!(
        b.c.messages.iter().any(|m| m.contains("armed")),
        "textmsg is kept"
    );
}

#[test]
fn at_start_stale_registers_are_ignored_until_a_fresh_heartbeat_and_hold() {
    let mut c = Controller::new(config()).unwrap();
    // What an earlier driver left behind: servo to a target, grasper closed.
    let start = c.joints;
    let mut stale_target = start;
    stale_target[0] += 0.01;
    c.write_input("input_int_register_24", Value::Int32(41));
    c.write_input("input_int_register_25", Value::Int32(Command::Servo as i32));
    c.write_input("input_int_register_26", Value::Int32(1));
    for (i, v) in stale_target.iter().enumerate() {
        c.write_input(
            &format!("input_double_register_{}", 24 + i),
            Value::Double(*v),
        );
    }
    c.load_program(&render(&ServoParameters::default()).unwrap())
        .unwrap();
    for _ in 0..20 {
        c.tick();
    }
    assert_eq!(c.program_state(), Some(ProgramState::Starting));
    assert_eq!(c.joints, start);
    assert!(
        !c.gripper_closed,
        "the grasper register is ignored until armed"
    );
    // A new heartbeat that still asks to servo does not arm it either.
    c.write_input("input_int_register_24", Value::Int32(1));
    c.tick();
    c.tick();
    assert_eq!(c.program_state(), Some(ProgramState::Starting));
    assert_eq!(c.joints, start);
    // A fresh Hold does.
    c.write_input("input_int_register_25", Value::Int32(Command::Hold as i32));
    c.write_input("input_int_register_24", Value::Int32(2));
    c.tick();
    assert_eq!(c.program_state(), Some(ProgramState::Holding));
    c.write_input("input_int_register_24", Value::Int32(3));
    c.tick();
    assert!(c.gripper_closed, "armed: the grasper follows its register");
}

#[test]
fn a_far_target_is_refused_and_latched_never_clamped() {
    let mut b = Bench::new().armed();
    let start = b.c.joints;
    let mut far = start;
    far[1] += 1.5 * step_rad();
    b.cycle(Command::Servo, Some(&far));
    assert_eq!(b.state(), Some(ProgramState::RejectedTarget));
    assert_eq!(b.c.output_int[registers::REJECTED_JOINT], 1);
    assert_eq!(b.c.joints, start, "not one step towards it");
    // A reasonable target afterwards does not move it either: the stop is latched.
    let mut near = start;
    near[1] += 0.001;
    for _ in 0..5 {
        b.cycle(Command::Servo, Some(&near));
    }
    assert_eq!(b.c.joints, start);
}

#[test]
fn non_finite_and_out_of_limit_targets_are_rejected_without_moving() {
    for (joint, bad) in [(3, f64::NAN), (4, f64::INFINITY), (0, 7.0), (2, 3.2)] {
        let mut b = Bench::new().armed();
        let start = b.c.joints;
        let mut target = start;
        target[joint] = bad;
        b.cycle(Command::Servo, Some(&target));
        assert_eq!(b.state(), Some(ProgramState::RejectedTarget), "{bad}");
        assert_eq!(b.c.output_int[registers::REJECTED_JOINT], joint as i32);
        assert_eq!(b.c.joints, start);
    }
}

/// Servoes at speed, then stops writing heartbeats; returns the cycles from the last heartbeat
/// change (as the RTDE input path recorded it) to the first `stopj` the program issued, measured
/// on the controller's clock by the controller, not by the script.
fn cycles_from_last_heartbeat_to_stop(text: &str) -> Option<f64> {
    let mut b = Bench::with_program(text).armed();
    let mut q = b.c.joints;
    for _ in 0..20 {
        q[0] += 0.005;
        b.cycle(Command::Servo, Some(&q));
    }
    let stops_before = b.c.stops_issued_s.len();
    for _ in 0..200 {
        // The counter keeps advancing (the driver writes targets), the heartbeat does not.
        b.counter += 1;
        let counter = b.counter;
        b.int(registers::TARGET_COUNTER, counter);
        b.c.tick();
        if b.c.stops_issued_s.len() > stops_before {
            let stop = b.c.stops_issued_s.back().copied()?;
            return Some((stop - b.c.heartbeat_changed_at_s) / config().tick_s);
        }
    }
    None
}

#[test]
fn a_stalled_heartbeat_stops_the_arm_within_the_watchdog_cycles() {
    let text = render(&ServoParameters::default()).unwrap();
    let cycles = cycles_from_last_heartbeat_to_stop(&text).expect("the program stops");
    let limit = f64::from(ServoParameters::default().watchdog_cycles) + 2.0;
    assert!(
        cycles <= limit + 1e-6,
        "stop issued {cycles} cycles after the last heartbeat"
    );

    // The same measurement on a mutant without the program's own watchdog finds no stop (only
    // the controller's RTDE watchdog would end the program, 100 ms later, without stopj).
    let mutant = text.replace("elif stalled > WATCHDOG_CYCLES:", "elif stalled > 1000000:");
    assert_ne!(mutant, text);
    assert_eq!(cycles_from_last_heartbeat_to_stop(&mutant), None);
}

#[test]
fn a_stop_decelerates_and_then_stands_still() {
    let mut b = Bench::new().armed();
    let mut q = b.c.joints;
    for _ in 0..20 {
        q[0] += 0.005; // 2.5 rad/s
        b.cycle(Command::Servo, Some(&q));
    }
    b.cycle(Command::Hold, None);
    let mut speeds = vec![b.c.joint_speeds[0]];
    for _ in 0..400 {
        b.cycle(Command::Hold, None);
        speeds.push(b.c.joint_speeds[0]);
    }
    assert!(
        speeds[0] > 0.0,
        "still moving right after the hold: {speeds:?}"
    );
    assert!(
        speeds.windows(2).all(|w| w[1] <= w[0]),
        "monotone deceleration"
    );
    assert_eq!(*speeds.last().unwrap(), 0.0);
    // 2.5 rad/s at 4 rad/s²: about 0.625 s, i.e. ~312 cycles, and ~0.78 rad of travel.
    let moving = speeds.iter().filter(|v| **v > 0.0).count();
    assert!((250..=330).contains(&moving), "{moving} cycles to stand");
    let standing = b.c.joints;
    b.cycle(Command::Hold, None);
    assert_eq!(b.c.joints, standing);
}

#[test]
fn latched_stops_clear_only_through_an_acknowledge() {
    let mut b = Bench::new().armed();
    let start = b.c.joints;
    let mut far = start;
    far[0] += 0.5;
    b.cycle(Command::Servo, Some(&far));
    assert_eq!(b.state(), Some(ProgramState::RejectedTarget));
    // Hold then servo (what `stop()` then `servo()` write) does not clear it.
    let mut near = start;
    near[0] += 0.001;
    b.cycle(Command::Hold, None);
    b.cycle(Command::Servo, Some(&near));
    assert_eq!(b.state(), Some(ProgramState::RejectedTarget));
    assert_eq!(b.c.joints, start);
    b.cycle(Command::Acknowledge, None);
    assert_eq!(b.state(), Some(ProgramState::Holding));
    b.cycle(Command::Servo, Some(&near));
    assert_eq!(b.state(), Some(ProgramState::Servoing));
    assert_eq!(b.c.joints, near);
}

#[test]
fn the_grasper_does_not_move_while_latched() {
    let mut b = Bench::new().armed();
    let mut far = b.c.joints;
    far[0] += 0.5;
    b.cycle(Command::Servo, Some(&far));
    assert_eq!(b.state(), Some(ProgramState::RejectedTarget));
    b.int(registers::GRIPPER, 1);
    for _ in 0..5 {
        b.cycle(Command::Hold, None);
    }
    assert!(!b.c.gripper_closed);
}

#[test]
fn a_target_counter_that_stops_advancing_stops_the_arm() {
    let mut b = Bench::new().armed();
    let mut q = b.c.joints;
    q[0] += 0.001;
    b.cycle(Command::Servo, Some(&q));
    let watchdog = ServoParameters::default().watchdog_cycles;
    let mut cycles = 0;
    // A live RTDE task (heartbeat advancing) behind a hung planner (no new targets).
    while b.state() == Some(ProgramState::Servoing) {
        b.cycle(Command::Servo, None);
        cycles += 1;
        assert!(cycles < 100);
    }
    assert_eq!(b.state(), Some(ProgramState::StaleCommand));
    assert!(cycles <= watchdog + 1, "{cycles} cycles");
    assert!(b.c.stops_issued_s.back().is_some());
}

#[test]
fn the_rtde_watchdog_stops_the_program_without_input_updates() {
    let mut b = Bench::new().armed();
    let armed_at = b.c.time_s;
    let mut cycles = 0;
    while b.c.runtime == Runtime::Playing {
        b.silent_cycle();
        cycles += 1;
        assert!(cycles < 1000);
    }
    let stalled_s = b.c.time_s - armed_at;
    // rtde_set_watchdog("input_int_register_24", 10, "stop"): 100 ms at 10 Hz.
    assert!((0.1..=0.104).contains(&stalled_s), "{stalled_s} s");
    assert!(b.c.messages.iter().any(|m| m.contains("RTDE watchdog")));

    // Without the call in the script the program runs on.
    let text = render(&ServoParameters::default()).unwrap();
    let mutant = text.replace(
        "rtde_set_watchdog(\"input_int_register_24\", 10, \"stop\")",
        "sync()",
    );
    assert_ne!(mutant, text);
    let mut b = Bench::with_program(&mutant).armed();
    for _ in 0..200 {
        b.silent_cycle();
    }
    assert_eq!(b.c.runtime, Runtime::Playing);
}

#[test]
fn commanding_faster_than_the_hardware_is_a_protective_stop() {
    // Within the program's step limit but above π rad/s for one 2 ms cycle.
    let mut b = Bench::new().armed();
    let start = b.c.joints;
    let mut q = start;
    q[0] += 0.01;
    assert!(0.01 <= step_rad());
    b.cycle(Command::Servo, Some(&q));
    assert_eq!(b.c.safety_mode, SafetyMode::ProtectiveStop);
    assert_eq!(b.c.runtime, Runtime::Paused);
    assert_eq!(b.c.joints, start);
}

#[test]
fn every_safety_mode_can_be_raised_and_only_normal_and_reduced_move() {
    for mode in SafetyMode::ALL {
        let mut b = Bench::new().armed();
        b.c.set_safety_mode(mode);
        let start = b.c.joints;
        let mut q = start;
        q[0] += 0.001;
        b.cycle(Command::Servo, Some(&q));
        assert_eq!(
            b.c.output("safety_mode"),
            Some(Value::Int32(mode as i32)),
            "{mode:?}"
        );
        let Some(Value::Uint32(bits)) = b.c.output("safety_status_bits") else {
            panic!("bits");
        };
        if mode.allows_motion() {
            assert_eq!(b.c.joints, q, "{mode:?} moves");
            assert_eq!(bits & (1 << 10), 0);
        } else {
            assert_eq!(b.c.joints, start, "{mode:?} stands");
            assert_ne!(bits & (1 << 10), 0, "{mode:?}: stopped due to safety");
            let expected = if mode.is_emergency_stop() {
                Runtime::Stopped
            } else if mode.is_three_position_stop() {
                // Category 2: the program runs on, the safety system holds the arm.
                Runtime::Playing
            } else {
                Runtime::Paused
            };
            assert_eq!(b.c.runtime, expected, "{mode:?}");
        }
    }
}

#[test]
fn the_enabling_device_holds_the_arm_while_out_of_its_middle_position_and_the_program_runs_on() {
    let mut b = Bench::new().armed();
    let start = b.c.joints;
    let mut q = start;
    q[0] += 0.001;
    b.c.set_enabling_device(false);
    for _ in 0..5 {
        b.cycle(Command::Servo, Some(&q));
        assert_eq!(b.c.joints, start, "released: the arm stands");
    }
    assert_eq!(
        b.c.output("safety_mode"),
        Some(Value::Int32(
            SafetyMode::SystemThreePositionEnablingStop as i32
        ))
    );
    assert_eq!(b.c.runtime, Runtime::Playing);
    // Back in the middle position: the safety system is normal and the next target moves.
    b.c.set_enabling_device(true);
    b.cycle(Command::Servo, Some(&q));
    assert_eq!(b.c.joints, q);
    // The device never clears a stop of another kind.
    b.c.inject_protective_stop();
    b.c.set_enabling_device(true);
    assert_eq!(b.c.safety_mode, SafetyMode::ProtectiveStop);
}

#[test]
fn a_protective_stop_pauses_the_program_until_unlocked_and_played() {
    let mut b = Bench::new().armed();
    let mut q = b.c.joints;
    q[0] += 0.001;
    b.cycle(Command::Servo, Some(&q));
    b.c.inject_protective_stop();
    let stopped_at = b.c.joints;
    for _ in 0..10 {
        q[0] += 0.001;
        b.cycle(Command::Servo, Some(&q));
    }
    assert_eq!(b.c.joints, stopped_at);
    assert_eq!(b.c.runtime, Runtime::Paused);
    assert!(!b.c.play(), "not while the safety system stops the arm");
    assert!(b.c.unlock_protective_stop());
    b.cycle(Command::Servo, Some(&q));
    assert_eq!(b.c.joints, stopped_at, "unlocked but still paused");
    assert!(b.c.play());
    assert_eq!(b.c.runtime, Runtime::Playing);
}

#[test]
fn without_a_program_nothing_moves_and_foreign_scripts_are_refused() {
    let mut c = Controller::new(config()).unwrap();
    let start = c.joints;
    for _ in 0..20 {
        c.tick();
    }
    assert_eq!(c.joints, start);
    assert_eq!(
        c.output("runtime_state"),
        Some(Value::Uint32(registers::RUNTIME_STOPPED))
    );
    let err = c
        .load_program("def other():\n  movej([0,0,0,0,0,0])\nend\n")
        .unwrap_err();
    assert!(err.to_string().contains("movej"), "{err}");
    assert_eq!(c.runtime, Runtime::Stopped);
    assert!(!c.program_loaded());
}

#[test]
fn the_dashboard_drives_power_brakes_program_and_protective_stops() {
    let mut b = Bench::new().armed();
    let c = &mut b.c;
    assert_eq!(dashboard_reply(c, "robotmode"), "Robotmode: RUNNING");
    assert_eq!(dashboard_reply(c, "power off"), "Powering off");
    assert_eq!(dashboard_reply(c, "robotmode"), "Robotmode: POWER_OFF");
    assert_eq!(dashboard_reply(c, "programState"), "STOPPED surgmoe_servo");
    assert_eq!(dashboard_reply(c, "play"), "Failed to execute: play");
    assert_eq!(dashboard_reply(c, "power on"), "Powering on");
    assert_eq!(dashboard_reply(c, "robotmode"), "Robotmode: IDLE");
    assert_eq!(dashboard_reply(c, "brake release"), "Brake releasing");
    assert_eq!(dashboard_reply(c, "play"), "Starting program");
    assert_eq!(dashboard_reply(c, "programState"), "PLAYING surgmoe_servo");
    c.inject_protective_stop();
    assert_eq!(
        dashboard_reply(c, "safetymode"),
        "Safetymode: PROTECTIVE_STOP"
    );
    assert_eq!(dashboard_reply(c, "programState"), "PAUSED surgmoe_servo");
    assert_eq!(
        dashboard_reply(c, "unlock protective stop"),
        "Protective stop releasing"
    );
    assert_eq!(dashboard_reply(c, "safetystatus"), "Safetystatus: NORMAL");
    c.set_safety_mode(SafetyMode::SafeguardStop);
    assert_eq!(
        dashboard_reply(c, "unlock protective stop"),
        "Cannot unlock protective stop"
    );
    assert_eq!(
        dashboard_reply(c, "safetymode"),
        "Safetymode: SAFEGUARD_STOP"
    );
    assert_eq!(dashboard_reply(c, "stop"), "Stopped");
    assert_eq!(dashboard_reply(c, "programState"), "STOPPED surgmoe_servo");
    assert_eq!(dashboard_reply(c, "jump"), "could not understand: 'jump'");
}

#[tokio::test]
async fn the_dashboard_answers_over_tcp() {
    use tokio::io::{AsyncBufReadExt as _, AsyncWriteExt as _};
    let sim = UrSim::start(config()).await.unwrap();
    let stream = TcpStream::connect(sim.dashboard_addr).await.unwrap();
    let (read, mut write) = stream.into_split();
    let mut lines = tokio::io::BufReader::new(read).lines();
    assert_eq!(
        lines.next_line().await.unwrap().unwrap(),
        "Connected: Universal Robots Dashboard Server"
    );
    sim.inject_protective_stop();
    write
        .write_all(b"safetymode\nunlock protective stop\nsafetymode\nquit\n")
        .await
        .unwrap();
    let mut replies = Vec::new();
    while let Some(line) = lines.next_line().await.unwrap() {
        replies.push(line);
    }
    assert_eq!(
        replies,
        [
            "Safetymode: PROTECTIVE_STOP",
            "Protective stop releasing",
            "Safetymode: NORMAL",
            "Disconnected"
        ]
    );
}

#[test]
fn output_fields_have_the_controllers_types() {
    let controller = Controller::new(config()).unwrap();
    for (name, data_type) in [
        ("timestamp", DataType::Double),
        ("actual_q", DataType::Vector6d),
        ("target_q", DataType::Vector6d),
        ("actual_TCP_pose", DataType::Vector6d),
        ("robot_mode", DataType::Int32),
        ("safety_mode", DataType::Int32),
        ("runtime_state", DataType::Uint32),
        ("joint_mode", DataType::Vector6Int32),
        ("output_int_register_24", DataType::Int32),
        ("output_double_register_47", DataType::Double),
        ("input_double_register_24", DataType::Double),
    ] {
        assert_eq!(
            controller.output(name).map(|v| v.data_type()),
            Some(data_type),
            "{name}"
        );
    }
    assert_eq!(controller.output("output_int_register_48"), None);
    assert_eq!(controller.output("no_such_field"), None);
    // The reported pose is the FK of the reported joints.
    let pose = controller.tcp_pose();
    let flange = controller.flange_position();
    assert!((nalgebra::Vector3::new(pose[0], pose[1], pose[2]) - flange).norm() < 1e-12);
}

#[tokio::test]
async fn binds_a_free_port_and_refuses_a_taken_one() {
    let sim = UrSim::start(config()).await.unwrap();
    let taken = UrSimConfig {
        rtde_bind: sim.rtde_addr,
        ..config()
    };
    assert!(matches!(
        UrSim::start(taken).await,
        Err(UrSimError::Bind { .. })
    ));
}
