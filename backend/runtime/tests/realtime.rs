//! Real-time scheduling of the loop's threads, read back from the kernel. Its own test binary:
//! the threads are found by name in `/proc/self/task`, so no other test's loop may run beside it.
#![allow(clippy::unwrap_used, reason = "test set-up fails the test")]

mod common;

use std::time::{Duration, Instant};

use common::{phantom, tiny_stage};
use surgmoe_runtime::live::{LiveOptions, LiveRuntime, Snapshot};
use surgmoe_runtime::supervisor::SupervisorConfig;

fn options(supervisor: SupervisorConfig) -> LiveOptions {
    LiveOptions {
        supervisor,
        ..LiveOptions::default()
    }
}

fn wait_for(runtime: &LiveRuntime, what: &str, condition: impl Fn(&Snapshot) -> bool) {
    let mut snapshots = runtime.snapshots();
    let started = Instant::now();
    while !condition(&snapshots.borrow_and_update()) {
        assert!(
            started.elapsed() < Duration::from_secs(10),
            "waited for {what}"
        );
        std::thread::sleep(Duration::from_millis(5));
    }
}

/// The scheduling policy of this process's thread named `name`, from `/proc` (field 41 of its
/// `stat`: 0 normal, 1 FIFO, 2 round robin), and its real-time priority (field 40).
fn thread_policy(name: &str) -> Option<(u32, u32)> {
    for task in std::fs::read_dir("/proc/self/task").ok()?.flatten() {
        let comm = std::fs::read_to_string(task.path().join("comm")).unwrap_or_default();
        if comm.trim() != name {
            continue;
        }
        let stat = std::fs::read_to_string(task.path().join("stat")).ok()?;
        let (_, after) = stat.rsplit_once(')')?;
        let fields: Vec<&str> = after.split_whitespace().collect();
        // After the name, field 3 of stat is index 0 here: rt_priority (40) is 37, policy (41) 38.
        return Some((fields.get(38)?.parse().ok()?, fields.get(37)?.parse().ok()?));
    }
    None
}

#[test]
fn the_servo_and_policy_threads_run_at_real_time_priority_where_the_os_allows_it() {
    let runtime = LiveRuntime::start(
        Box::new(phantom()),
        tiny_stage([0.0003, 0.0, 0.0], [0.0; 3]),
        &LiveOptions {
            realtime: true,
            ..options(SupervisorConfig::default())
        },
    )
    .unwrap();
    wait_for(&runtime, "the loop runs", |s| s.cycle > 10);
    let realtime = runtime.realtime();
    let servo = realtime.servo.load(std::sync::atomic::Ordering::Acquire);
    let policy = realtime.policy.load(std::sync::atomic::Ordering::Acquire);
    // What the kernel says, not what the loop believes.
    let (servo_policy, servo_priority) = thread_policy("surgmoe-servo").unwrap();
    let (policy_policy, policy_priority) = thread_policy("surgmoe-policy").unwrap();
    assert_eq!(
        servo,
        servo_policy == 1,
        "servo: SCHED policy {servo_policy}"
    );
    assert_eq!(
        policy,
        policy_policy == 1,
        "policy: SCHED policy {policy_policy}"
    );
    if servo {
        assert!(
            servo_priority > policy_priority,
            "the servo cycle above the policy"
        );
    } else {
        eprintln!("this machine refuses SCHED_FIFO: both threads run at normal priority");
    }
    // Root may always (this is how CI runs): then it must have worked.
    let root = std::fs::read_to_string("/proc/self/status")
        .unwrap_or_default()
        .lines()
        .any(|l| l.starts_with("Uid:") && l.split_whitespace().nth(1) == Some("0"));
    let allowed = std::process::Command::new("chrt")
        .args(["-f", "1", "true"])
        .status()
        .is_ok_and(|s| s.success());
    if root && allowed {
        assert!(servo && policy, "allowed here, so both are real-time");
    }
    drop(runtime);
    // Off by default: a loop started without it runs its threads at normal priority.
    let runtime = LiveRuntime::start(
        Box::new(phantom()),
        tiny_stage([0.0003, 0.0, 0.0], [0.0; 3]),
        &options(SupervisorConfig::default()),
    )
    .unwrap();
    wait_for(&runtime, "the loop runs", |s| s.cycle > 10);
    assert_eq!(thread_policy("surgmoe-servo").map(|p| p.0), Some(0));
}

/// How many of this process's rasteriser threads (lavapipe's `llvmpipe-N`) run at `SCHED_FIFO`.
fn realtime_rasterisers() -> usize {
    std::fs::read_dir("/proc/self/task")
        .unwrap()
        .flatten()
        .filter(|task| {
            let comm = std::fs::read_to_string(task.path().join("comm")).unwrap_or_default();
            if !comm.starts_with("llvmpipe-") {
                return false;
            }
            let stat = std::fs::read_to_string(task.path().join("stat")).unwrap_or_default();
            stat.rsplit_once(')')
                .and_then(|(_, after)| after.split_whitespace().nth(38).map(str::to_owned))
                .is_some_and(|policy| policy == "1")
        })
        .count()
}

#[test]
fn a_realtime_renderers_rasteriser_threads_run_at_real_time_priority() {
    // The other test's renderers rasterise at normal priority, so only this one adds any.
    let before = realtime_rasterisers();
    let (renderer, realtime) = surgmoe_runtime::phantom::realtime_renderer(32, 24).unwrap();
    let after = realtime_rasterisers();
    if realtime {
        assert!(
            after > before,
            "lavapipe's threads inherit the renderer thread's SCHED_FIFO ({before} → {after})"
        );
    } else {
        // Where the OS allows it (root, as CI runs), a refusal is a failure, not a skip.
        let allowed = std::process::Command::new("chrt")
            .args(["-f", "1", "true"])
            .status()
            .is_ok_and(|s| s.success());
        assert!(
            !allowed,
            "SCHED_FIFO is allowed here, yet the renderer did not get it"
        );
        eprintln!(
            "skipped: this machine refuses SCHED_FIFO, so the renderer runs at normal priority"
        );
    }
    drop(renderer);
}
