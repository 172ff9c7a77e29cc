//! The live loop on its threads: the phantom rig paced by the wall clock, and the UR5e rig over
//! real RTDE sockets against the controller emulator, with GStreamer (`videotestsrc`) and replayed
//! cameras. Bounds are asserted in servo cycles where the rule is about cycles; wall-clock waits
//! are generous and say what they waited for.
#![allow(clippy::unwrap_used, reason = "test set-up fails the test")]

mod common;

use std::time::{Duration, Instant};

use common::{
    emulator_and_calibration, phantom, replay_dataset, rtde_rig, tiny_policy, tiny_stage,
};
use surgmoe_runtime::capture::{GstCamera, StereoLayout};
use surgmoe_runtime::live::{CommandError, LiveOptions, LiveRuntime, Snapshot};
use surgmoe_runtime::policy::PolicyStage;
use surgmoe_runtime::replay::ReplayCamera;
use surgmoe_runtime::rig::ServoOrder;
use surgmoe_runtime::supervisor::{Command, DeadmanPosition, Gate, Refusal, SupervisorConfig};
use surgmoe_shared::message::Role;
use surgmoe_shared::rest::RolloutState;

const WAIT: Duration = Duration::from_secs(10);

fn options(supervisor: SupervisorConfig) -> LiveOptions {
    LiveOptions {
        supervisor,
        ..LiveOptions::default()
    }
}

/// Waits (bounded) for a snapshot that satisfies `condition`.
fn wait_for(runtime: &LiveRuntime, what: &str, condition: impl Fn(&Snapshot) -> bool) -> Snapshot {
    let mut snapshots = runtime.snapshots();
    let started = Instant::now();
    loop {
        let snapshot = *snapshots.borrow_and_update();
        if condition(&snapshot) {
            return snapshot;
        }
        assert!(
            started.elapsed() < WAIT,
            "timed out after {WAIT:?} waiting for {what}; last snapshot: {snapshot:?}"
        );
        std::thread::sleep(Duration::from_millis(1));
    }
}

/// An operator: heartbeats every 30 ms in the position the test sets, on its own thread.
struct Operator {
    position: std::sync::Arc<std::sync::Mutex<Option<DeadmanPosition>>>,
    stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Operator {
    fn start(runtime: &LiveRuntime) -> Operator {
        let position = std::sync::Arc::new(std::sync::Mutex::new(Some(DeadmanPosition::Released)));
        let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
        let requests = runtime.requests();
        let thread = {
            let (position, stop) = (position.clone(), stop.clone());
            std::thread::spawn(move || {
                let mut seq = 0;
                while !stop.load(std::sync::atomic::Ordering::Relaxed) {
                    let current = *position.lock().unwrap();
                    if let Some(p) = current {
                        seq += 1;
                        let _ = requests.try_send(surgmoe_runtime::live::Request::Command {
                            command: Command::Deadman { seq, position: p },
                            reply: None,
                        });
                    }
                    std::thread::sleep(Duration::from_millis(30));
                }
            })
        };
        Operator {
            position,
            stop,
            thread: Some(thread),
        }
    }

    /// `None` stops the heartbeats (a frozen browser tab).
    fn set(&self, position: Option<DeadmanPosition>) {
        *self.position.lock().unwrap() = position;
        // Two heartbeat periods, so the servo has seen it.
        std::thread::sleep(Duration::from_millis(70));
    }
}

impl Drop for Operator {
    fn drop(&mut self) {
        self.stop.store(true, std::sync::atomic::Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

fn start_and_approve(runtime: &LiveRuntime, operator: &Operator) {
    runtime.command_blocking(Command::Start).unwrap();
    operator.set(Some(DeadmanPosition::Released));
    runtime
        // The start is always the roll-out's first request for approval.
        .command_blocking(Command::Approve {
            by: Role::Operator,
            approval_id: 1,
        })
        .unwrap();
    operator.set(Some(DeadmanPosition::Released));
    operator.set(Some(DeadmanPosition::Pressed));
}

#[test]
fn live_phantom_moves_when_pressed_and_a_release_stops_the_arm_before_the_next_cycle() {
    let rig = Box::new(phantom());
    let runtime = LiveRuntime::start(
        rig,
        tiny_stage([0.0005, 0.0, 0.0], [0.0; 3]),
        &options(SupervisorConfig::default()),
    )
    .unwrap();
    let operator = Operator::start(&runtime);
    start_and_approve(&runtime, &operator);
    let moving = wait_for(&runtime, "motion", |s| s.gate == Gate::Move);
    let start_tip = moving.status.tip_camera_m[0];
    wait_for(&runtime, "10 mm of travel", |s| {
        s.status.tip_camera_m[0] - start_tip > 0.01
    });
    // Release between two cycles: the stop reaches the arm as the release arrives, before the
    // next cycle starts, and that cycle holds.
    *operator.position.lock().unwrap() = Some(DeadmanPosition::Released);
    let before = runtime.clock().now();
    runtime
        .command_blocking(Command::Deadman {
            seq: 1_000_000,
            position: DeadmanPosition::Released,
        })
        .unwrap();
    let stop_at = wait_for(&runtime, "the stop", |s| {
        s.last_stop_at.is_some_and(|t| t >= before)
    })
    .last_stop_at
    .unwrap();
    let next = wait_for(&runtime, "the next cycle", |s| s.at > stop_at);
    assert_eq!(next.order, ServoOrder::Hold);
    assert_eq!(next.rollout, RolloutState::Held);
    // How fast in wall time is `surgmoe bench deadman`'s figure; the rule is that the stop is
    // applied as the release arrives, before the next cycle (which holds too).
    assert!(
        stop_at >= before && stop_at < next.at,
        "{stop_at:?} {before:?} {:?}",
        next.at
    );
    let held = next.status.joints;
    // 25 more cycles (200 ms at the phantom's rate), counted, not slept.
    let later = wait_cycles(&runtime, 25);
    let drift = held
        .iter()
        .zip(later.status.joints)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f64::max);
    assert!(drift < 1e-4, "held still: {drift} rad");
    assert_eq!(later.jitter.missed, 0, "{:?}", later.jitter);
    drop(operator);
    runtime.shutdown();
}

#[test]
fn live_heartbeat_loss_holds_and_abort_ends_the_rollout() {
    let runtime = moving_phantom();
    let mut events = runtime.events();
    let operator = Operator::start(&runtime);
    start_and_approve(&runtime, &operator);
    wait_for(&runtime, "motion", |s| s.gate == Gate::Move);
    operator.set(None);
    let held = wait_for(&runtime, "the hold", |s| s.rollout == RolloutState::Held);
    assert_eq!(held.order, ServoOrder::Hold);
    let age = held.deadman.age_ms.unwrap();
    // It holds on the first cycle that finds the heartbeat stale (150 ms; one 33 ms cycle later
    // at most, plus scheduling slack on a loaded machine).
    assert!(
        age > 150.0 && age < 150.0 + 33.4 + 100.0,
        "held at heartbeat age {age} ms"
    );
    let mut causes = Vec::new();
    while let Ok(event) = events.try_recv() {
        causes.push(event.event.cause.code());
    }
    assert!(causes.contains(&"heartbeat_lost"), "{causes:?}");
    // Heartbeats come back pressed: no motion without a release first.
    operator.set(Some(DeadmanPosition::Pressed));
    // Checked once the pressed heartbeats have reached the supervisor, over 20 more cycles.
    let pressed = wait_for(&runtime, "the pressed heartbeats", |s| {
        s.deadman.held && s.deadman.fresh
    });
    let later = wait_cycles(&runtime, 20);
    assert_eq!(later.gate, Gate::Hold);
    assert_eq!(
        later.stats.moves, pressed.stats.moves,
        "no move without a release first"
    );
    runtime
        .command_blocking(Command::Abort {
            by: Role::Supervisor,
            reason: "test".into(),
        })
        .unwrap();
    let ended = wait_for(&runtime, "the abort", |s| {
        s.rollout == RolloutState::Aborted
    });
    assert_eq!(ended.order, ServoOrder::Hold);
    // A fresh roll-out may start after the end, never before.
    runtime.new_rollout_blocking().unwrap();
    assert!(
        runtime.new_rollout_blocking().is_ok(),
        "idle may be replaced too"
    );
    runtime.command_blocking(Command::Start).unwrap();
    assert!(
        runtime.new_rollout_blocking().is_err(),
        "a live roll-out is not replaced"
    );
}

/// The live loop on the phantom with a policy that moves the tip 0.3 mm per step in x.
fn moving_phantom() -> LiveRuntime {
    LiveRuntime::start(
        Box::new(phantom()),
        tiny_stage([0.0003, 0.0, 0.0], [0.0; 3]),
        &options(SupervisorConfig::default()),
    )
    .unwrap()
}

/// Waits for `cycles` more servo cycles.
fn wait_cycles(runtime: &LiveRuntime, cycles: u64) -> Snapshot {
    let from = runtime.snapshots().borrow().cycle;
    wait_for(runtime, "servo cycles", |s| s.cycle >= from + cycles)
}

#[test]
fn an_abort_wins_over_a_full_request_queue_within_one_servo_cycle() {
    use std::sync::Arc;
    use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
    let runtime = moving_phantom();
    let mut events = runtime.events();
    let operator = Operator::start(&runtime);
    start_and_approve(&runtime, &operator);
    wait_for(&runtime, "motion", |s| s.gate == Gate::Move);
    // A client floods the request queue with (valid, pressed) heartbeats.
    let (stop, refused) = (
        Arc::new(AtomicBool::new(false)),
        Arc::new(AtomicU64::new(0)),
    );
    let flood = {
        let (stop, refused, requests) = (stop.clone(), refused.clone(), runtime.requests());
        std::thread::spawn(move || {
            let mut seq = 1_000_000;
            while !stop.load(Ordering::Relaxed) {
                seq += 1;
                let sent = requests.try_send(surgmoe_runtime::live::Request::Command {
                    command: Command::Deadman {
                        seq,
                        position: DeadmanPosition::Pressed,
                    },
                    reply: None,
                });
                if sent.is_err() {
                    refused.fetch_add(1, Ordering::Relaxed);
                }
            }
        })
    };
    let started = Instant::now();
    while refused.load(Ordering::Relaxed) == 0 {
        assert!(started.elapsed() < WAIT, "the flood never filled the queue");
        std::thread::yield_now();
    }
    assert!(
        matches!(
            runtime.send(Command::Deadman {
                seq: 1,
                position: DeadmanPosition::Released
            }),
            Err(CommandError::Busy) | Ok(())
        ),
        "the queue path is the one that can be full"
    );
    let requested_at = runtime.snapshots().borrow().cycle;
    runtime.request_abort(Role::Supervisor, "abort through a flood");
    let ended = wait_for(&runtime, "the abort", |s| {
        s.rollout == RolloutState::Aborted
    });
    stop.store(true, Ordering::Relaxed);
    flood.join().unwrap();
    // The snapshot read before the request may be one cycle old; the abort lands in the next.
    assert!(
        ended.cycle <= requested_at + 2,
        "aborted at cycle {}, requested after cycle {requested_at}",
        ended.cycle
    );
    assert_eq!(ended.order, ServoOrder::Hold);
    let mut aborted = None;
    while let Ok(event) = events.try_recv() {
        if event.event.to == RolloutState::Aborted {
            aborted = Some(event.event);
        }
    }
    let aborted = aborted.expect("an abort event");
    assert_eq!(aborted.cause.code(), "aborted", "{aborted:?}");
    let described = format!("{:?}", aborted.cause);
    assert!(
        described.contains("abort through a flood") && described.contains("Supervisor"),
        "{described}"
    );
}

#[test]
fn an_abort_of_a_named_rollout_lands_even_before_its_start_reaches_the_loop() {
    let runtime = moving_phantom();
    wait_cycles(&runtime, 2);
    // The server registers a roll-out before its start reaches the loop: an abort aimed at it
    // in between is not "nothing live".
    let number = runtime.snapshots().borrow().rollout_number;
    runtime
        .abort_switch()
        .request(Role::Supervisor, "before the start", Some(number));
    let ended = wait_for(&runtime, "the abort of the idle roll-out", |s| {
        s.rollout == RolloutState::Aborted
    });
    assert_eq!(ended.rollout_number, number);
    // The start that follows is refused: the roll-out has ended.
    assert!(runtime.command_blocking(Command::Start).is_err());
    // An abort aimed at an older roll-out never touches the current one.
    runtime.new_rollout_blocking().unwrap();
    runtime.command_blocking(Command::Start).unwrap();
    runtime
        .abort_switch()
        .request(Role::Supervisor, "stale", Some(number));
    let later = wait_cycles(&runtime, 3);
    assert_eq!(later.rollout, RolloutState::AwaitingApproval);
}

#[test]
fn a_command_for_another_rollout_is_refused_by_the_loop() {
    let runtime = moving_phantom();
    runtime.command_blocking(Command::Start).unwrap();
    let current = runtime.snapshots().borrow().rollout_number;
    let (reply, answer) = tokio::sync::oneshot::channel();
    runtime
        .requests()
        .try_send(surgmoe_runtime::live::Request::CommandFor {
            rollout_number: current + 7,
            command: Command::Approve {
                by: Role::Operator,
                approval_id: 1,
            },
            reply: Some(reply),
        })
        .unwrap();
    let refused = answer.blocking_recv().unwrap();
    assert!(
        matches!(refused, Err(Refusal::OtherRollout { .. })),
        "{refused:?}"
    );
    let now = wait_cycles(&runtime, 2);
    assert_eq!(
        now.rollout,
        RolloutState::AwaitingApproval,
        "nothing approved"
    );
}

#[test]
fn an_abort_with_nothing_live_changes_nothing_and_does_not_carry_over() {
    let runtime = moving_phantom();
    wait_cycles(&runtime, 2);
    runtime.request_abort(Role::Operator, "nothing is live");
    wait_cycles(&runtime, 3);
    assert_eq!(runtime.snapshots().borrow().rollout, RolloutState::Idle);
    // The roll-out that starts afterwards is not aborted by the old request.
    runtime.command_blocking(Command::Start).unwrap();
    let later = wait_cycles(&runtime, 3);
    assert_eq!(later.rollout, RolloutState::AwaitingApproval);
}

#[test]
fn an_idle_phantom_renders_only_for_a_viewer_or_a_live_rollout() {
    use std::sync::atomic::Ordering;
    let runtime = moving_phantom();
    let rendered = |runtime: &LiveRuntime| runtime.frames().borrow().as_ref().map(|f| f.index);
    wait_cycles(&runtime, 10);
    assert_eq!(
        rendered(&runtime),
        None,
        "nobody wants frames: nothing is rendered"
    );
    // A viewer connects: frames flow; it leaves: they stop.
    runtime.frames_wanted().store(true, Ordering::Release);
    wait_for(&runtime, "frames for a viewer", |s| s.frame_index.is_some());
    runtime.frames_wanted().store(false, Ordering::Release);
    wait_cycles(&runtime, 2);
    let last = rendered(&runtime);
    wait_cycles(&runtime, 10);
    assert_eq!(rendered(&runtime), last, "the viewer left: no more frames");
    // A live roll-out: the policy wants frames, and the stale ones from before are not its
    // camera's word (no camera-stall fault at the start).
    runtime.command_blocking(Command::Start).unwrap();
    let seen = wait_for(&runtime, "frames and a prediction for the roll-out", |s| {
        s.output.is_some() && s.frame_index > last
    });
    assert_eq!(seen.rollout, RolloutState::AwaitingApproval, "{seen:?}");
}

#[test]
fn the_policy_predicts_only_while_a_rollout_is_live() {
    let runtime = moving_phantom();
    wait_cycles(&runtime, 10);
    assert!(
        runtime.outputs().borrow().is_none(),
        "an idle loop predicts nothing"
    );
    runtime.command_blocking(Command::Start).unwrap();
    // The operator sees the prediction before approving.
    wait_for(&runtime, "a prediction while awaiting approval", |s| {
        s.rollout == RolloutState::AwaitingApproval && s.output.is_some()
    });
    runtime
        .command_blocking(Command::Abort {
            by: Role::Operator,
            reason: "test".into(),
        })
        .unwrap();
    // One prediction may still be in flight when the roll-out ends.
    wait_cycles(&runtime, 3);
    let last = runtime.outputs().borrow().map(|o| o.at);
    wait_cycles(&runtime, 10);
    assert_eq!(
        runtime.outputs().borrow().map(|o| o.at),
        last,
        "an ended roll-out predicts nothing"
    );
}

#[test]
fn a_full_disk_faults_the_rollout() {
    let runtime = LiveRuntime::start(
        Box::new(phantom()),
        tiny_stage([0.0003, 0.0, 0.0], [0.0; 3]),
        &LiveOptions {
            record_to: Some("/dev/full".into()),
            ..options(SupervisorConfig::default())
        },
    )
    .unwrap();
    let operator = Operator::start(&runtime);
    runtime.command_blocking(Command::Start).unwrap();
    let faulted = wait_for(&runtime, "the recording fault", |s| {
        s.rollout == RolloutState::Faulted
    });
    assert_eq!(faulted.state.rollout_state(), RolloutState::Faulted);
    assert!(
        matches!(
            faulted.state,
            surgmoe_runtime::supervisor::State::Faulted {
                fault: surgmoe_runtime::supervisor::Fault::RecordingFailed,
                ..
            }
        ),
        "{:?}",
        faulted.state
    );
    drop(operator);
}

#[test]
fn outputs_older_than_the_inference_bound_fault() {
    // The bound below one phantom frame: every output is older than it when the servo reads it,
    // as with a policy that cannot keep up.
    let config = SupervisorConfig {
        inference_stall_ms: 5,
        ..SupervisorConfig::default()
    };
    let runtime = LiveRuntime::start(
        Box::new(phantom()),
        tiny_stage([0.0; 3], [0.0; 3]),
        &options(config),
    )
    .unwrap();
    runtime.command_blocking(Command::Start).unwrap();
    let faulted = wait_for(&runtime, "the stall", |s| {
        s.rollout == RolloutState::Faulted
    });
    assert!(
        matches!(
            faulted.state,
            surgmoe_runtime::supervisor::State::Faulted {
                fault: surgmoe_runtime::supervisor::Fault::InferenceStall { .. },
                ..
            }
        ),
        "{:?}",
        faulted.state
    );
    // A supervisor fault is acknowledged, with a reason (the server audits it), before the next
    // roll-out; an abort is not a fault and needs none.
    let refused = runtime.new_rollout_blocking();
    assert!(
        matches!(
            refused,
            Err(CommandError::Refused(Refusal::FaultNotAcknowledged {
                fault: "inference_stall"
            }))
        ),
        "{refused:?}"
    );
    runtime.acknowledge_fault_blocking().unwrap();
    let second = runtime.new_rollout_blocking().unwrap();
    runtime.command_blocking(Command::Start).unwrap();
    runtime
        .command_blocking(Command::Abort {
            by: Role::Operator,
            reason: "test".into(),
        })
        .unwrap();
    wait_for(&runtime, "the abort", |s| {
        s.rollout_number == second && s.rollout == RolloutState::Aborted
    });
    runtime
        .new_rollout_blocking()
        .expect("an abort needs no acknowledge");
}

#[test]
fn the_camera_tees_one_capture_into_the_policys_input_and_its_own_resolution_for_people() {
    use surgmoe_runtime::clock::Stamp;
    use surgmoe_runtime::rig::Camera as _;

    // A side-by-side capture of 640x240: each eye is 320x240 for people and 64x48 for the
    // policy, both from the same buffers.
    let source = "videotestsrc pattern=smpte is-live=true ! video/x-raw,width=640,height=240";
    let mut teed = GstCamera::open(&StereoLayout::SideBySide(source.into()), 64, 48, true).unwrap();
    let mut plain =
        GstCamera::open(&StereoLayout::SideBySide(source.into()), 64, 48, false).unwrap();
    let now = || Stamp::ZERO;
    // The display pair of a frame is the newest the display branch had (the first frames may
    // come before it has one).
    let frame = (0..50)
        .filter_map(|_| teed.next_frame(WAIT, &now).unwrap())
        .find(|f| f.display.is_some())
        .expect("a teed frame with its display view");
    let display = frame.display.as_ref().expect("the display branch");
    assert_eq!(display.left.dimensions(), (320, 240));
    assert_eq!(display.right.dimensions(), (320, 240));
    let left = frame.left.as_ref().unwrap();
    assert_eq!(left.dimensions(), (64, 48));
    // The same picture: the display view scaled down is the policy's input, within scaling's
    // rounding (SMPTE bars: the mean colour of each eye agrees).
    let mean = |image: &image::RgbImage| {
        let n = f64::from(image.width() * image.height());
        let mut sum = [0.0; 3];
        for p in image.pixels() {
            for c in 0..3 {
                sum[c] += f64::from(p[c]);
            }
        }
        sum.map(|v| v / n)
    };
    let (shown, policy) = (mean(&display.left), mean(left));
    for c in 0..3 {
        assert!(
            (shown[c] - policy[c]).abs() < 12.0,
            "{shown:?} vs {policy:?}"
        );
    }
    // Without the display branch, frames carry the policy's input only.
    let frame = (0..50)
        .find_map(|_| plain.next_frame(WAIT, &now).unwrap())
        .expect("a frame");
    assert!(frame.display.is_none());
    assert_eq!(frame.left.as_ref().unwrap().dimensions(), (64, 48));
}

#[test]
fn the_rtde_rig_completes_a_short_rollout_against_the_emulator_with_a_videotestsrc_camera() {
    let rt = tokio::runtime::Runtime::new().unwrap();
    let dir = tempfile::tempdir().unwrap();
    let (sim, calibration) = emulator_and_calibration(&rt, dir.path());
    // Teed as `serve --robot` runs it: the policy's 64x64 and the capture's own resolution.
    let camera = GstCamera::open(
        &StereoLayout::SideBySide("videotestsrc pattern=ball is-live=true".into()),
        64,
        64,
        true,
    )
    .unwrap();
    let rig = rtde_rig(&rt, &sim, &calibration, Box::new(camera));
    let start_joints = sim.snapshot().joints;
    // 0.3 mm per 1/30 s along camera x: 9 mm/s at the tip.
    let stage =
        PolicyStage::from_policy(tiny_policy([0.0003, 0.0, 0.0], [0.0; 3]), "tiny").unwrap();
    let runtime =
        LiveRuntime::start(Box::new(rig), stage, &options(SupervisorConfig::default())).unwrap();
    // The policy predicts once a roll-out is live (start_and_approve).
    wait_for(&runtime, "camera frames", |s| s.frame_index.is_some());
    let operator = Operator::start(&runtime);
    start_and_approve(&runtime, &operator);
    let moving = wait_for(&runtime, "motion", |s| s.gate == Gate::Move);
    let x0 = moving.status.tip_camera_m[0];
    let far = wait_for(&runtime, "5 mm of travel at the tip", |s| {
        s.status.tip_camera_m[0] - x0 > 0.005
    });
    assert!(
        far.status.rcm_error_m < 0.001,
        "the shaft stays in the trocar: {far:?}"
    );
    let moved = sim
        .snapshot()
        .joints
        .iter()
        .zip(start_joints)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f64::max);
    assert!(moved > 1e-3, "the emulated arm moved {moved} rad");
    runtime
        .command_blocking(Command::Stop {
            reason: "done".into(),
        })
        .unwrap();
    let done = wait_for(&runtime, "completion", |s| {
        s.rollout == RolloutState::Completed
    });
    assert_eq!(done.order, ServoOrder::Hold);
    // The emulator sees the hold command register (0).
    let started = Instant::now();
    while sim.snapshot().input_int[surgmoe_robot::registers::COMMAND] != 0 {
        assert!(started.elapsed() < WAIT, "the emulator never saw the hold");
        std::thread::sleep(Duration::from_millis(1));
    }
    drop(operator);
    runtime.shutdown();
}

#[test]
fn a_camera_that_stops_faults_as_a_camera_stall_and_a_lost_controller_as_a_disconnect() {
    let rt = tokio::runtime::Runtime::new().unwrap();
    let dir = tempfile::tempdir().unwrap();
    let (sim, calibration) = emulator_and_calibration(&rt, dir.path());
    let root = replay_dataset(dir.path());

    // The replayed episode ends after 12 frames (0.4 s): then no frame comes any more.
    let camera = ReplayCamera::open(&root, 0, false).unwrap();
    let rig = rtde_rig(&rt, &sim, &calibration, Box::new(camera));
    let stage = PolicyStage::from_policy(tiny_policy([0.0; 3], [0.0; 3]), "tiny").unwrap();
    let runtime =
        LiveRuntime::start(Box::new(rig), stage, &options(SupervisorConfig::default())).unwrap();
    runtime.command_blocking(Command::Start).unwrap();
    let faulted = wait_for(&runtime, "the camera stall", |s| {
        s.rollout == RolloutState::Faulted
    });
    match faulted.state {
        surgmoe_runtime::supervisor::State::Faulted {
            fault: surgmoe_runtime::supervisor::Fault::CameraStall { age_ms, limit_ms },
            ..
        } => {
            // How late past the limit is a figure (a busy machine delays the loop).
            eprintln!("camera stall faulted at {age_ms:.1} ms (limit {limit_ms} ms)");
            assert!(age_ms > limit_ms as f64, "{age_ms}");
        }
        other => panic!("expected a camera stall, got {other:?}"),
    }
    runtime.shutdown();

    // A looping replay keeps the camera alive; the controller goes away.
    let camera = ReplayCamera::open(&root, 0, true).unwrap();
    let rig = rtde_rig(&rt, &sim, &calibration, Box::new(camera));
    let stage = PolicyStage::from_policy(tiny_policy([0.0; 3], [0.0; 3]), "tiny").unwrap();
    let runtime =
        LiveRuntime::start(Box::new(rig), stage, &options(SupervisorConfig::default())).unwrap();
    runtime.command_blocking(Command::Start).unwrap();
    assert_eq!(
        wait_cycles(&runtime, 50).rollout,
        RolloutState::AwaitingApproval
    );
    drop(sim);
    let faulted = wait_for(&runtime, "the disconnect", |s| {
        s.rollout == RolloutState::Faulted
    });
    assert!(
        matches!(
            faulted.state,
            surgmoe_runtime::supervisor::State::Faulted {
                fault: surgmoe_runtime::supervisor::Fault::DriverDisconnected,
                ..
            }
        ),
        "{:?}",
        faulted.state
    );
}

/// The UR5e rig on the emulator with a looping replayed camera and a still policy, its roll-out
/// approved and moving. The runtime and the temporary directory must outlive the test's use.
struct MovingRtdeRig {
    sim: surgmoe_robot::ursim::UrSim,
    runtime: LiveRuntime,
    operator: Operator,
    _rt: tokio::runtime::Runtime,
    _dir: tempfile::TempDir,
}

fn moving_rtde_rig() -> MovingRtdeRig {
    let rt = tokio::runtime::Runtime::new().unwrap();
    let dir = tempfile::tempdir().unwrap();
    let (sim, calibration) = emulator_and_calibration(&rt, dir.path());
    let root = replay_dataset(dir.path());
    let camera = surgmoe_runtime::replay::ReplayCamera::open(&root, 0, true).unwrap();
    let rig = rtde_rig(&rt, &sim, &calibration, Box::new(camera));
    let stage = PolicyStage::from_policy(tiny_policy([0.0; 3], [0.0; 3]), "tiny").unwrap();
    let runtime =
        LiveRuntime::start(Box::new(rig), stage, &options(SupervisorConfig::default())).unwrap();
    let operator = Operator::start(&runtime);
    start_and_approve(&runtime, &operator);
    wait_for(&runtime, "motion", |s| s.gate == Gate::Move);
    MovingRtdeRig {
        sim,
        runtime,
        operator,
        _rt: rt,
        _dir: dir,
    }
}

#[test]
fn the_ur5e_force_signal_faults_the_rollout_over_the_tissue_limit() {
    // Named bindings keep the emulator's runtime and directory alive (`..` would drop them).
    let MovingRtdeRig {
        sim,
        runtime,
        operator,
        _rt,
        _dir,
    } = moving_rtde_rig();
    // The tissue pulls 4 N on the grasper (limit 3 N): the controller reports it, the roll-out
    // faults and the arm stops where it is.
    sim.set_tcp_force([0.0, 2.4, 3.2, 0.0, 0.0, 0.0]);
    let faulted = wait_for(&runtime, "the force fault", |s| {
        s.rollout == RolloutState::Faulted
    });
    match faulted.state {
        surgmoe_runtime::supervisor::State::Faulted {
            fault: surgmoe_runtime::supervisor::Fault::ToolForce { force_n, limit_n },
            ..
        } => {
            assert!((force_n - 4.0).abs() < 1e-9, "{force_n}");
            assert_eq!(limit_n, 3.0);
        }
        other => panic!("expected a tool-force fault, got {other:?}"),
    }
    assert!((faulted.status.tool_force_n.unwrap() - 4.0).abs() < 1e-9);
    // The pull eases: the roll-out stays faulted, nothing moves.
    sim.set_tcp_force([0.0; 6]);
    operator.set(Some(DeadmanPosition::Released));
    operator.set(Some(DeadmanPosition::Pressed));
    let pressed = wait_for(&runtime, "the pressed heartbeats", |s| {
        s.deadman.held && s.deadman.fresh
    });
    let now = wait_cycles(&runtime, 50);
    assert_eq!(now.gate, Gate::Hold);
    assert_eq!(now.rollout, RolloutState::Faulted);
    assert_eq!(now.stats.moves, pressed.stats.moves);
}

#[test]
fn a_latched_arm_fault_allows_no_new_rollout_until_its_cause_is_gone_and_it_is_acknowledged() {
    // Named bindings keep the emulator's runtime and directory alive (`..` would drop them).
    let MovingRtdeRig {
        sim,
        runtime,
        operator,
        _rt,
        _dir,
    } = moving_rtde_rig();
    assert!(
        matches!(
            runtime.acknowledge_fault_blocking(),
            Err(CommandError::Refused(
                surgmoe_runtime::supervisor::Refusal::InvalidState { .. }
            ))
        ),
        "not while a roll-out runs"
    );

    sim.inject_protective_stop();
    let faulted = wait_for(&runtime, "the protective stop", |s| {
        s.rollout == RolloutState::Faulted
    });
    assert!(
        matches!(
            faulted.state,
            surgmoe_runtime::supervisor::State::Faulted {
                fault: surgmoe_runtime::supervisor::Fault::ProtectiveStop,
                ..
            }
        ),
        "{:?}",
        faulted.state
    );
    // No new roll-out before the acknowledge; no acknowledge while the controller still
    // reports the stop.
    assert!(matches!(
        runtime.new_rollout_blocking(),
        Err(CommandError::Refused(Refusal::FaultNotAcknowledged {
            fault: "protective_stop"
        }))
    ));
    assert!(matches!(
        runtime.acknowledge_fault_blocking(),
        Err(CommandError::Refused(Refusal::AcknowledgeFailed { .. }))
    ));
    assert!(
        runtime.new_rollout_blocking().is_err(),
        "still not acknowledged"
    );
    // The controller clears it; the driver's latch stays until the acknowledge.
    assert!(sim.unlock_protective_stop());
    let held = sim.snapshot().joints;

    // The driver learns that the stop was cleared from the controller's next output packages; an
    // acknowledge before that is refused as the operator's would be ("the cause is still
    // present"), and pressing again once it has arrived succeeds.
    let deadline = Instant::now() + Duration::from_secs(5);
    loop {
        match runtime.acknowledge_fault_blocking() {
            Ok(_) => break,
            Err(CommandError::Refused(
                surgmoe_runtime::supervisor::Refusal::AcknowledgeFailed { detail },
            )) if detail.contains("still present") && Instant::now() < deadline => {
                std::thread::sleep(Duration::from_millis(20));
            }
            Err(other) => panic!("acknowledge: {other:?}"),
        }
    }
    std::thread::sleep(Duration::from_millis(50));
    assert_eq!(sim.snapshot().joints, held, "acknowledging moves nothing");
    let third = runtime.new_rollout_blocking().unwrap();
    start_and_approve(&runtime, &operator);
    wait_for(&runtime, "motion after the acknowledge", |s| {
        s.rollout_number == third && s.gate == Gate::Move && s.rollout == RolloutState::Running
    });
}

/// The UR5e rig with a three-position enabling device in the cell, on the emulator, with a
/// looping replayed camera and a policy that moves the tip.
fn enabling_device_rig() -> (
    surgmoe_robot::ursim::UrSim,
    LiveRuntime,
    tokio::runtime::Runtime,
    tempfile::TempDir,
) {
    let rt = tokio::runtime::Runtime::new().unwrap();
    let dir = tempfile::tempdir().unwrap();
    let (sim, calibration) = emulator_and_calibration(&rt, dir.path());
    let root = replay_dataset(dir.path());
    let camera = surgmoe_runtime::replay::ReplayCamera::open(&root, 0, true).unwrap();
    let rig = rtde_rig(&rt, &sim, &calibration, Box::new(camera)).with_enabling_device();
    let stage =
        PolicyStage::from_policy(tiny_policy([0.0002, 0.0, 0.0], [0.0; 3]), "tiny").unwrap();
    let runtime =
        LiveRuntime::start(Box::new(rig), stage, &options(SupervisorConfig::default())).unwrap();
    (sim, runtime, rt, dir)
}

#[test]
fn the_arms_enabling_device_is_the_deadman_and_the_console_cannot_enable_it() {
    let (sim, runtime, _rt, _dir) = enabling_device_rig();
    // The console's heartbeats are refused: the enabling device takes precedence.
    {
        let command = Command::Deadman {
            seq: 1_000_000,
            position: DeadmanPosition::Pressed,
        };
        assert!(
            matches!(
                runtime.command_blocking(command),
                Err(CommandError::Refused(
                    surgmoe_runtime::supervisor::Refusal::DeadmanIsTheEnablingDevice
                ))
            ),
            "a console heartbeat with an enabling device in the cell"
        );
    }
    runtime.command_blocking(Command::Start).unwrap();
    runtime
        .command_blocking(Command::Approve {
            by: Role::Operator,
            approval_id: 1,
        })
        .unwrap();
    // Approved with the device held all along: no press edge yet, so 100 cycles hold.
    let from = wait_cycles(&runtime, 1).cycle;
    let snapshot = wait_cycles(&runtime, 100);
    assert_eq!(snapshot.status.enabling_device, Some(true));
    assert!(snapshot.deadman.held && snapshot.deadman.fresh);
    assert_eq!(snapshot.stats.moves, 0, "cycles {from}..{}", snapshot.cycle);
    assert_eq!(snapshot.rollout, RolloutState::Held);

    // Released, then back to the middle position: the press edge; the arm moves.
    sim.set_enabling_device(false);
    wait_for(&runtime, "the device's release", |s| {
        s.status.enabling_device == Some(false) && !s.deadman.held
    });
    sim.set_enabling_device(true);
    wait_for(&runtime, "motion on the device's press", |s| {
        s.gate == Gate::Move && s.rollout == RolloutState::Running
    });

    // Released (or squeezed past the middle: the controller reports the same stop): held at
    // once, not faulted; the arm stays where it stopped.
    sim.set_enabling_device(false);
    let held = wait_for(&runtime, "the hold on the device's release", |s| {
        s.rollout == RolloutState::Held
    });
    assert!(
        matches!(
            held.state,
            surgmoe_runtime::supervisor::State::Held {
                cause: surgmoe_runtime::supervisor::HoldCause::DeadmanReleased,
                ..
            }
        ),
        "{:?}",
        held.state
    );
    let stopped = sim.snapshot().joints;
    let later = wait_cycles(&runtime, 50);
    assert_eq!(later.rollout, RolloutState::Held);
    assert_eq!(
        sim.snapshot().joints,
        stopped,
        "nothing moves while released"
    );
    // Pressed again: motion resumes, the roll-out never faulted.
    sim.set_enabling_device(true);
    wait_for(&runtime, "motion again", |s| {
        s.gate == Gate::Move && s.rollout == RolloutState::Running
    });
    // The console that held the lease goes away: the arm holds although the device is still
    // held, and moves again only after the device is released and pressed.
    runtime
        .command_blocking(Command::DeadmanLost)
        .expect("losing the console is taken");
    let lost = wait_for(&runtime, "the hold on the lost console", |s| {
        s.rollout == RolloutState::Held
    });
    let later = wait_cycles(&runtime, 50);
    assert_eq!(
        later.stats.moves, lost.stats.moves,
        "held with the device still pressed"
    );
    sim.set_enabling_device(false);
    wait_for(&runtime, "the release", |s| !s.deadman.held);
    sim.set_enabling_device(true);
    wait_for(&runtime, "motion after a fresh press", |s| {
        s.gate == Gate::Move && s.rollout == RolloutState::Running
    });
}

#[test]
fn without_an_enabling_device_in_the_cell_its_stop_faults_like_a_protective_stop() {
    let MovingRtdeRig {
        sim,
        runtime,
        operator: _operator,
        _rt,
        _dir,
    } = moving_rtde_rig();
    sim.set_enabling_device(false);
    let faulted = wait_for(&runtime, "the fault", |s| {
        s.rollout == RolloutState::Faulted
    });
    assert!(
        matches!(
            faulted.state,
            surgmoe_runtime::supervisor::State::Faulted {
                fault: surgmoe_runtime::supervisor::Fault::ProtectiveStop,
                ..
            }
        ),
        "{:?}",
        faulted.state
    );
}

#[test]
fn the_ur5e_force_is_tared_at_the_start_and_a_large_offset_refuses_the_start() {
    let rt = tokio::runtime::Runtime::new().unwrap();
    let dir = tempfile::tempdir().unwrap();
    let (sim, calibration) = emulator_and_calibration(&rt, dir.path());
    let root = replay_dataset(dir.path());
    let camera = surgmoe_runtime::replay::ReplayCamera::open(&root, 0, true).unwrap();
    let rig = rtde_rig(&rt, &sim, &calibration, Box::new(camera));
    let stage = PolicyStage::from_policy(tiny_policy([0.0; 3], [0.0; 3]), "tiny").unwrap();
    let runtime =
        LiveRuntime::start(Box::new(rig), stage, &options(SupervisorConfig::default())).unwrap();
    // 2 N before anything is grasped: more than a tare may take off; the start is refused.
    sim.set_tcp_force([0.0, 0.0, 2.0, 0.0, 0.0, 0.0]);
    wait_cycles(&runtime, 20);
    let refused = runtime.command_blocking(Command::Start);
    assert!(
        matches!(
            &refused,
            Err(CommandError::Refused(
                surgmoe_runtime::supervisor::Refusal::RigUnavailable { detail }
            )) if detail.contains("tare")
        ),
        "{refused:?}"
    );
    assert_eq!(runtime.snapshots().borrow().rollout, RolloutState::Idle);
    // A 1 N offset (the instrument's weight) is tared: the reading starts at zero.
    sim.set_tcp_force([0.0, 0.0, 1.0, 0.0, 0.0, 0.0]);
    wait_cycles(&runtime, 20);
    let operator = Operator::start(&runtime);
    start_and_approve(&runtime, &operator);
    let moving = wait_for(&runtime, "motion", |s| s.gate == Gate::Move);
    assert!(moving.status.tool_force_n.unwrap() < 1e-9, "{moving:?}");
    // 2.5 N of pull on top: 3.5 N raw, 2.5 N tared — under the 3 N limit, still moving.
    sim.set_tcp_force([0.0, 0.0, 3.5, 0.0, 0.0, 0.0]);
    let pulled = wait_for(&runtime, "the pull", |s| {
        s.status.tool_force_n.is_some_and(|f| f > 2.0)
    });
    assert!((pulled.status.tool_force_n.unwrap() - 2.5).abs() < 1e-9);
    let still = wait_cycles(&runtime, 20);
    assert_eq!(still.rollout, RolloutState::Running);
    // 3.5 N of pull on top: over the limit once tared, the roll-out faults.
    sim.set_tcp_force([0.0, 0.0, 4.5, 0.0, 0.0, 0.0]);
    wait_for(&runtime, "the force fault", |s| {
        s.rollout == RolloutState::Faulted
    });
}

#[test]
fn the_ur5e_refuses_to_start_a_rollout_with_the_gripper_closed() {
    use surgmoe_runtime::rig::Rig as _;
    let rt = tokio::runtime::Runtime::new().unwrap();
    let dir = tempfile::tempdir().unwrap();
    let (sim, calibration) = emulator_and_calibration(&rt, dir.path());
    let root = replay_dataset(dir.path());
    let camera = ReplayCamera::open(&root, 0, true).unwrap();
    let mut rig = rtde_rig(&rt, &sim, &calibration, Box::new(camera));
    assert!(rig.start_rollout().is_ok(), "open jaws, no force: tared");
    // The jaws close (still on tissue from an earlier roll-out, say): no tare over it.
    rig.servo(ServoOrder::Move {
        delta_camera_m: [0.0; 3],
        close: true,
    });
    let started = Instant::now();
    while !rig.status().gripper_closed {
        assert!(
            started.elapsed() < Duration::from_secs(5),
            "the gripper never closed"
        );
        std::thread::sleep(Duration::from_millis(5));
    }
    let refused = rig.start_rollout().unwrap_err().to_string();
    assert!(refused.contains("gripper is closed"), "{refused}");
    drop(sim);
}

/// The UR5e path with the phantom as its world and camera: the emulator started where the first
/// trial's arm starts, the rig's calibration the phantom's set-up, the phantom (64x64, sharing
/// its world in the frames) as the camera. Returns the rig, the emulator, the phantom's set-up
/// and its tip at the start.
fn ur5e_through_phantom(
    rt: &tokio::runtime::Runtime,
) -> (
    surgmoe_runtime::ur5e::Ur5eRig,
    std::sync::Arc<surgmoe_robot::ursim::UrSim>,
    surgmoe_robot::rcm::RcmSetup,
    nalgebra::Vector3<f64>,
) {
    use std::net::SocketAddr;
    use surgmoe_robot::ursim::{UrSim, UrSimConfig};
    use surgmoe_runtime::phantom_camera::{EmulatorReadout, PhantomCamera, phantom_calibration};
    use surgmoe_sim::scene::{Condition, EpisodeSpec};
    let world =
        surgmoe_sim::world::World::new(EpisodeSpec::evaluation(Condition::Id, 0, 0)).unwrap();
    let (setup, start_tip) = (*world.robot.controller.setup(), world.robot.tip());
    let sim = rt
        .block_on(UrSim::start(UrSimConfig {
            rtde_bind: SocketAddr::from(([127, 0, 0, 1], 0)),
            secondary_bind: SocketAddr::from(([127, 0, 0, 1], 0)),
            dashboard_bind: SocketAddr::from(([127, 0, 0, 1], 0)),
            initial_joints: world.robot.joints(),
            ..UrSimConfig::default()
        }))
        .unwrap();
    let sim = std::sync::Arc::new(sim);
    let calibration = phantom_calibration(&setup);
    let camera = PhantomCamera::new(
        world,
        surgmoe_sim::render::Renderer::new(64, 64).unwrap(),
        Box::new(EmulatorReadout(std::sync::Arc::clone(&sim))),
        true,
    );
    let rig = rtde_rig(rt, &sim, &calibration, Box::new(camera));
    (rig, sim, setup, start_tip)
}

#[test]
fn a_policy_closes_the_loop_through_the_emulated_ur5e_with_the_phantom_as_its_camera() {
    let rt = tokio::runtime::Runtime::new().unwrap();
    let (rig, sim, setup, start_tip) = ur5e_through_phantom(&rt);
    // 0.3 mm per 1/30 s along camera x: 9 mm/s at the tip.
    let stage =
        PolicyStage::from_policy(tiny_policy([0.0003, 0.0, 0.0], [0.0; 3]), "tiny").unwrap();
    let runtime =
        LiveRuntime::start(Box::new(rig), stage, &options(SupervisorConfig::default())).unwrap();
    let frames = runtime.frames();
    wait_for(&runtime, "camera frames", |s| s.frame_index.is_some());
    let operator = Operator::start(&runtime);
    start_and_approve(&runtime, &operator);
    let moving = wait_for(&runtime, "motion", |s| s.gate == Gate::Move);
    let x0 = moving.status.tip_camera_m[0];
    wait_for(&runtime, "5 mm of travel at the tip", |s| {
        s.status.tip_camera_m[0] - x0 > 0.005
    });
    // The tip the phantom renders is where the joints the emulator reports put it: the world's
    // arm, in the newest frame, against the emulator's joints now (the arm moves ~0.3 mm a
    // frame, so a frame apart they agree to a few tenths of a millimetre).
    let frame = frames.borrow().clone().expect("a frame");
    let phantom_tip = frame.world.as_ref().expect("the frame's world").robot.tip();
    let emulator_tip = setup.tip_base(&sim.snapshot().joints).coords;
    let apart = (phantom_tip - emulator_tip).norm();
    assert!(
        apart < 0.002,
        "the phantom's tip is {apart} m from the emulator's ({phantom_tip:?} against {emulator_tip:?})"
    );
    // And it moved with the arm.
    let moved = (phantom_tip - start_tip).norm();
    assert!(moved > 0.004, "the phantom's tip moved {moved} m");
    runtime
        .command_blocking(Command::Stop {
            reason: "done".into(),
        })
        .unwrap();
    wait_for(&runtime, "completion", |s| {
        s.rollout == RolloutState::Completed
    });
    runtime.shutdown();
}

#[test]
fn the_scripted_expert_grasps_the_bowel_through_the_emulated_ur5e_and_the_phantom_camera() {
    use surgmoe_sim::expert::ExpertParams;
    let rt = tokio::runtime::Runtime::new().unwrap();
    // The expert reads the phantom's state from the frames (its privileged view); what it
    // commands goes the UR5e way: the RCM controller, RTDE at 500 Hz, our servo program.
    let (rig, sim, setup, _) = ur5e_through_phantom(&rt);
    let stage = PolicyStage::expert(ExpertParams::noiseless(), 1);
    let runtime =
        LiveRuntime::start(Box::new(rig), stage, &options(SupervisorConfig::default())).unwrap();
    let frames = runtime.frames();
    wait_for(&runtime, "camera frames", |s| s.frame_index.is_some());
    let operator = Operator::start(&runtime);
    start_and_approve(&runtime, &operator);
    let started = Instant::now();
    let grasped = loop {
        let frame = frames.borrow().clone();
        if let Some(world) = frame.as_ref().and_then(|f| f.world.as_ref())
            && world.robot.grasper.attached.is_some()
        {
            break world.clone();
        }
        assert!(
            started.elapsed() < Duration::from_secs(40),
            "no grasp through the UR5e path: {:?}",
            *runtime.snapshots().borrow()
        );
        std::thread::sleep(Duration::from_millis(50));
    };
    // The jaws closed on the controller (the command went over RTDE) and the phantom's tip is
    // where the controller's joints put it.
    assert!(
        sim.snapshot().gripper_closed,
        "the emulator's gripper output"
    );
    let apart = (grasped.robot.tip() - setup.tip_base(&sim.snapshot().joints).coords).norm();
    assert!(
        apart < 0.003,
        "the phantom's tip is {apart} m from the emulator's"
    );
    runtime
        .command_blocking(Command::Abort {
            by: Role::Operator,
            reason: "done".into(),
        })
        .unwrap();
    runtime.shutdown();
}
