//! The real loop on the phantom, headless: a tiny checkpoint drives the arm through the RCM
//! controller and the supervisor, and every fault the phantom can produce for real reaches the
//! safe state within its bound.
#![allow(clippy::unwrap_used, reason = "test set-up fails the test")]

mod common;

use common::{Headless, phantom, tiny_stage};
use nalgebra::Vector3;
use surgmoe_robot::rcm::RcmController;
use surgmoe_runtime::eval::TrialRunner;
use surgmoe_runtime::policy::PolicySource;
use surgmoe_runtime::rig::{Rig as _, ServoOrder};
use surgmoe_runtime::supervisor::{DeadmanPosition, Gate, SupervisorConfig};
use surgmoe_shared::rest::RolloutState;
use surgmoe_sim::scene::Condition;

const PRESSED: Option<DeadmanPosition> = Some(DeadmanPosition::Pressed);

fn tip(h: &Headless) -> Vector3<f64> {
    Vector3::from(h.rig.status().tip_camera_m)
}

#[test]
fn a_tiny_checkpoint_drives_the_phantom_arm_only_when_approved_and_pressed() {
    // Zero std: every action is exactly the mean, 0.5 mm along camera x per frame.
    let mut h = Headless::new(
        phantom(),
        tiny_stage([0.0005, 0.0, 0.0], [0.0; 3]),
        SupervisorConfig::default(),
    );
    let start = h.joints();
    for _ in 0..10 {
        let report = h.cycle(PRESSED);
        assert_eq!(report.decision.gate, Gate::Hold);
        assert_eq!(report.order, ServoOrder::Hold);
    }
    assert_eq!(h.joints(), start, "nothing moved before approval");
    h.approve();
    for _ in 0..5 {
        h.cycle(PRESSED);
    }
    assert_eq!(h.joints(), start, "approved, but no press edge yet");
    let before = tip(&h);
    h.cycle(Some(DeadmanPosition::Released));
    for _ in 0..20 {
        let report = h.cycle(PRESSED);
        assert_eq!(report.decision.gate, Gate::Move, "{report:?}");
        assert!(report.refused.is_none(), "{report:?}");
    }
    let moved = tip(&h) - before;
    assert!(
        (moved.x - 0.010).abs() < 0.001 && moved.yz().norm() < 0.001,
        "20 frames of 0.5 mm along x: moved {moved:?}"
    );
    // Releasing holds on that very cycle, and the arm stays put.
    let report = h.cycle(Some(DeadmanPosition::Released));
    assert_eq!(report.order, ServoOrder::Hold);
    let held = h.joints();
    for _ in 0..10 {
        h.cycle(Some(DeadmanPosition::Released));
    }
    let drift: f64 = h
        .joints()
        .iter()
        .zip(held)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f64::max);
    assert!(drift < 1e-4, "held still: {drift} rad");
}

#[test]
fn a_protective_stop_faults_within_one_cycle_and_nothing_moves_after() {
    let mut h = Headless::new(
        phantom(),
        tiny_stage([0.0005, 0.0, 0.0], [0.0; 3]),
        SupervisorConfig::default(),
    );
    h.enter_running();
    assert_eq!(h.cycle(PRESSED).decision.gate, Gate::Move);
    h.rig.world_mut().robot.arm.inject_protective_stop();
    let report = h.cycle(PRESSED);
    assert_eq!(report.decision.state, RolloutState::Faulted);
    assert_eq!(report.order, ServoOrder::Hold);
    assert_eq!(
        report.decision.event.unwrap().cause.code(),
        "protective_stop"
    );
    // Even after the stop clears, the roll-out never resumes.
    h.rig.world_mut().robot.arm.reset_protective_stop();
    let joints = h.joints();
    h.cycle(Some(DeadmanPosition::Released));
    for _ in 0..5 {
        assert_eq!(h.cycle(PRESSED).order, ServoOrder::Hold);
    }
    assert_eq!(h.joints(), joints);
}

#[test]
fn a_shifted_trocar_is_an_rcm_error_fault() {
    let config = SupervisorConfig {
        max_rcm_error_m: 0.001,
        ..SupervisorConfig::default()
    };
    let mut h = Headless::new(phantom(), tiny_stage([0.0; 3], [0.0; 3]), config);
    h.enter_running();
    assert_eq!(h.cycle(PRESSED).decision.gate, Gate::Move);
    // The port slipped 1.5 mm: the measured shaft now misses the trocar by that much.
    let joints = h.joints();
    let mut setup = *h.rig.world_mut().robot.controller.setup();
    setup.trocar_base.x += 0.0015;
    h.rig.world_mut().robot.controller = RcmController::new(setup, &joints).unwrap();
    let report = h.cycle(PRESSED);
    assert_eq!(report.decision.state, RolloutState::Faulted);
    assert_eq!(report.decision.event.unwrap().cause.code(), "rcm_error");
}

#[test]
fn a_streak_of_rcm_refusals_faults() {
    // 2.5 mm per frame straight along the camera's z: within the output limit, but the RCM
    // controller refuses it (tip speed 75 mm/s > 50 mm/s), so nothing moves and the streak faults.
    let mut h = Headless::new(
        phantom(),
        tiny_stage([0.0, 0.0, 0.0025], [0.0; 3]),
        SupervisorConfig::default(),
    );
    h.enter_running();
    let joints = h.joints();
    let mut faulted_at = None;
    for i in 0..10 {
        let report = h.cycle(PRESSED);
        if report.decision.state == RolloutState::Faulted {
            faulted_at = Some(i);
            assert_eq!(
                report.decision.event.unwrap().cause.code(),
                "refusal_streak"
            );
            break;
        }
        assert!(report.refused.is_some(), "{report:?}");
    }
    assert_eq!(
        faulted_at,
        Some(5),
        "the fifth refusal in a row faults at the next cycle"
    );
    assert_eq!(h.joints(), joints, "refused moves never moved the arm");
}

#[test]
fn a_policy_step_beyond_the_output_limit_never_reaches_the_arm() {
    let mut h = Headless::new(
        phantom(),
        tiny_stage([0.0, 0.004, 0.0], [0.0; 3]),
        SupervisorConfig::default(),
    );
    h.enter_running();
    let joints = h.joints();
    for _ in 0..4 {
        let report = h.cycle(PRESSED);
        assert_eq!(report.order, ServoOrder::Hold);
        assert_eq!(report.decision.state, RolloutState::Running);
    }
    assert_eq!(h.cycle(PRESSED).decision.state, RolloutState::Faulted);
    assert_eq!(h.joints(), joints);
}

#[test]
fn a_checkpoint_that_overflows_to_infinity_faults_and_never_moves() {
    // The normaliser turns every positive output into +inf: `Policy::predict` refuses it.
    let mut h = Headless::new(
        phantom(),
        tiny_stage([f32::MAX; 3], [f32::MAX; 3]),
        SupervisorConfig::default(),
    );
    let joints = h.joints();
    let report = h.cycle(PRESSED);
    assert_eq!(report.decision.state, RolloutState::Faulted);
    assert_eq!(
        report.decision.event.unwrap().cause.code(),
        "policy_output_invalid"
    );
    assert_eq!(h.joints(), joints);
}

#[test]
fn headless_trials_are_deterministic() {
    let dir = tempfile::tempdir().unwrap();
    let checkpoint = dir.path().join("tiny");
    common::save_tiny_checkpoint(&checkpoint, [0.0002, 0.0, -0.0002], [0.0003; 3]);
    let source = PolicySource::Checkpoint(checkpoint);
    let mut a = TrialRunner::new(&source, SupervisorConfig::default()).unwrap();
    let mut b = TrialRunner::new(&source, SupervisorConfig::default()).unwrap();
    let mut first = a.run(Condition::Id, 3, 1).unwrap();
    // The same runner again (renderer and model reused) and a fresh one agree.
    let mut again = a.run(Condition::Id, 3, 1).unwrap();
    let mut fresh = b.run(Condition::Id, 3, 1).unwrap();
    for r in [&mut first, &mut again, &mut fresh] {
        r.inference_hz = 0.0;
    }
    assert_eq!(first, again);
    assert_eq!(first, fresh);
    assert!(first.frames > 10, "{first:?}");
}

#[test]
fn an_act_checkpoint_drives_the_same_loop_with_the_labellers_phase() {
    use surgmoe_models::config::Variant;
    let policy = common::tiny_policy_of(Variant::Act, [0.0006, 0.0, 0.0], [0.0; 3]);
    let stage = surgmoe_runtime::policy::PolicyStage::from_policy(policy, "tiny-act").unwrap();
    assert_eq!(stage.kind(), "act");
    let mut h = Headless::new(phantom(), stage, SupervisorConfig::default());
    h.enter_running();
    let before = tip(&h);
    for _ in 0..10 {
        let report = h.cycle(PRESSED);
        assert_eq!(report.decision.gate, Gate::Move, "{report:?}");
    }
    // No gate: no phase probabilities, and the phase is the motion labeller's (moving, open).
    let now = h.now();
    let frame = h.rig.capture(h.frame, now).unwrap().unwrap();
    let output = h.stage.step(&frame, || now);
    assert!(output.phase_probs.is_none());
    assert_eq!(output.phase, Some(surgmoe_shared::Phase::ApproachGrasp));
    assert!((tip(&h) - before).x > 0.004, "moved {:?}", tip(&h) - before);
}

#[test]
fn the_display_view_is_rendered_for_people_only_while_watched_and_the_policy_keeps_its_own_render()
{
    use surgmoe_runtime::clock::Stamp;

    let mut plain = phantom();
    let mut shown = phantom().with_display(192, 192).unwrap();
    for rig in [&mut plain, &mut shown] {
        for _ in 0..5 {
            rig.servo(ServoOrder::Hold);
        }
    }
    // Nobody watches: no display render, the frame is what it was without one.
    let unwatched = shown.capture(0, Stamp::ZERO).unwrap().unwrap();
    assert!(unwatched.display.is_none());
    // Watched: the display thread renders the world it is handed; the frames carry the newest.
    shown.want_display(true);
    let reference = plain.capture(1, Stamp::ZERO).unwrap().unwrap();
    let started = std::time::Instant::now();
    let watched = loop {
        let frame = shown.capture(1, Stamp::ZERO).unwrap().unwrap();
        if frame.display.is_some() {
            break frame;
        }
        assert!(started.elapsed().as_secs() < 10, "no display view rendered");
        std::thread::sleep(std::time::Duration::from_millis(5));
    };
    let display = watched.display.as_ref().unwrap();
    assert_eq!(display.index, 1);
    assert_eq!(display.left.dimensions(), (192, 192));
    assert_eq!(display.right.dimensions(), (192, 192));
    // The policy's input is its own render at its own size, pixel for pixel what a rig without
    // a display view gives it (what it was trained on), not a copy scaled from the display.
    assert_eq!(watched.left, reference.left);
    assert_eq!(watched.right, reference.right);
    assert_eq!(watched.left.as_ref().unwrap().dimensions(), (64, 64));
    let (left, _) = watched.shown_eyes().unwrap();
    assert_eq!(left.dimensions(), (192, 192), "people see the display view");
    // The viewer leaves: no display, and none left over for the next one.
    shown.want_display(false);
    assert!(
        shown
            .capture(2, Stamp::ZERO)
            .unwrap()
            .unwrap()
            .display
            .is_none()
    );
    // At half the loop's rate it is rendered only for every other frame.
    let mut halved = phantom()
        .with_display(192, 192)
        .unwrap()
        .with_display_every(2);
    halved.want_display(true);
    let mut shown_indices = std::collections::BTreeSet::new();
    for index in 0..60 {
        if let Some(display) = halved.capture(index, Stamp::ZERO).unwrap().unwrap().display {
            shown_indices.insert(display.index);
        }
        std::thread::sleep(std::time::Duration::from_millis(10));
    }
    assert!(!shown_indices.is_empty(), "no display view at half rate");
    assert!(
        shown_indices.iter().all(|i| i % 2 == 0),
        "rendered for odd frames: {shown_indices:?}"
    );
    // A display of another aspect than the policy's input is refused.
    let error = phantom().with_display(256, 192).unwrap_err();
    assert!(error.to_string().contains("aspect"), "{error}");
}
