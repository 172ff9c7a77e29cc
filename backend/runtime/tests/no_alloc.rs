//! The UR5e servo cycle allocates nothing: thousands of cycles (supervisor, interpolation, RCM
//! step with IK, RTDE command) under `assert_no_alloc`, against the emulator over real sockets.
//! The policy thread may allocate (candle does); it runs outside the checked closure.
#![allow(clippy::unwrap_used, reason = "test set-up fails the test")]

mod common;

use assert_no_alloc::{AllocDisabler, assert_no_alloc, reset_violation_count, violation_count};
use common::{emulator_and_calibration, replay_dataset, rtde_rig, tiny_stage};
use surgmoe_runtime::clock::Stamp;
use surgmoe_runtime::engine::ServoStage;
use surgmoe_runtime::phantom::frame_period;
use surgmoe_runtime::replay::ReplayCamera;
use surgmoe_runtime::rig::{Rig as _, ServoOrder};
use surgmoe_runtime::supervisor::{Command, DeadmanPosition, SupervisorConfig};
use surgmoe_shared::message::Role;

#[global_allocator]
static ALLOCATOR: AllocDisabler = AllocDisabler;

#[test]
fn the_ur5e_servo_cycle_allocates_nothing() {
    let rt = tokio::runtime::Runtime::new().unwrap();
    let dir = tempfile::tempdir().unwrap();
    let (sim, calibration) = emulator_and_calibration(&rt, dir.path());
    let root = replay_dataset(dir.path());
    let mut camera = ReplayCamera::open(&root, 0, true).unwrap();
    let mut rig = rtde_rig(
        &rt,
        &sim,
        &calibration,
        Box::new(ReplayCamera::open(&root, 0, true).unwrap()),
    );
    // One real policy output (0.2 mm per step along camera x), computed outside the closure.
    let mut stage = tiny_stage([0.0002, 0.0, 0.0], [0.0; 3]);
    let frame = surgmoe_runtime::rig::Camera::next_frame(
        &mut camera,
        std::time::Duration::from_secs(1),
        &|| Stamp::ZERO,
    )
    .unwrap()
    .unwrap();
    let template = stage.step(&frame, || Stamp::ZERO);
    assert!(template.ok);

    let period = rig.servo_period();
    let mut servo = ServoStage::new(SupervisorConfig::default(), frame_period(), Stamp::ZERO);
    let at = |cycle: u64| Stamp(cycle * u64::try_from(period.as_nanos()).unwrap());
    servo.command(&Command::Start, at(0)).unwrap();
    servo
        .command(
            &Command::Approve {
                by: Role::Operator,
                approval_id: 1,
            },
            at(0),
        )
        .unwrap();
    let beat = |servo: &mut ServoStage, seq: u64, position, now| {
        let _ = servo.command(&Command::Deadman { seq, position }, now);
    };
    beat(&mut servo, 1, DeadmanPosition::Released, at(0));
    beat(&mut servo, 2, DeadmanPosition::Pressed, at(0));
    reset_violation_count();
    let moves = assert_no_alloc(|| {
        let mut moves = 0;
        for cycle in 1..3000u64 {
            let now = at(cycle);
            if cycle % 20 == 0 {
                beat(&mut servo, 2 + cycle, DeadmanPosition::Pressed, now);
            }
            // A new policy output every 1/30 s, as the policy thread would publish it.
            let mut output = template;
            output.frame_index = cycle * 2 / 33;
            output.at = now;
            output.frame_at = now;
            let report = servo.cycle(&mut rig, Some(&output), Some(now), now);
            moves += u32::from(matches!(report.order, ServoOrder::Move { .. }));
            // Real time for the emulator to follow (a sleep does not allocate).
            std::thread::sleep(period);
        }
        moves
    });
    assert_eq!(violation_count(), 0, "allocations inside the servo cycle");
    assert!(moves > 2500, "the cycles moved the arm: {moves} moves");
    rig.shutdown();
}
