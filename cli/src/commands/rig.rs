//! `surgmoe bench loop` and `surgmoe bench deadman`: the live loop's numbers (policy rate, servo
//! jitter, missed deadlines; deadman release → hold at the driver), printed, never asserted.

use std::net::SocketAddr;
use std::time::{Duration, Instant};

use anyhow::Context as _;
use candle_core::Device;
use surgmoe_models::act::ActModel;
use surgmoe_models::checkpoint::ActionStats;
use surgmoe_models::policy::Policy;
use surgmoe_robot::rcm::RcmSetup;
use surgmoe_robot::rtde_arm::RtdeArm;
use surgmoe_robot::urscript::ServoParameters;
use surgmoe_robot::ursim::{UrSim, UrSimConfig};
use surgmoe_runtime::capture::{GstCamera, StereoLayout};
use surgmoe_runtime::clock::Stamp;
use surgmoe_runtime::live::{JITTER_BUCKETS_US, LiveOptions, LiveRuntime, Request, Snapshot};
use surgmoe_runtime::phantom::PhantomRig;
use surgmoe_runtime::policy::{PolicySource, PolicyStage};
use surgmoe_runtime::rig::Rig;
use surgmoe_runtime::supervisor::{Command, DeadmanPosition, Gate, State};
use surgmoe_runtime::ur5e::{Calibration, Ur5eRig};
use surgmoe_shared::message::Role;
use surgmoe_sim::render::Renderer;
use surgmoe_sim::scene::{Condition, EpisodeSpec};

use crate::commands::models::preset_config;

/// A randomly initialised preset whose actions are `std * output` (zero mean): it moves a little,
/// which is all a timing bench needs.
fn preset_policy(preset: &str, std_m: f32) -> anyhow::Result<PolicyStage> {
    let config = preset_config(preset, false)?;
    let (_, store) = ActModel::init(&config, 0, &Device::Cpu)?;
    let policy = Policy::new(
        ActModel::snapshot(&config, &store)?,
        ActionStats::zero_mean(config.action_dim, std_m),
    )?;
    Ok(PolicyStage::from_policy(policy, preset)?)
}

pub(crate) fn policy_for(policy: &str) -> anyhow::Result<PolicyStage> {
    match policy.strip_prefix("preset:") {
        Some(preset) => preset_policy(preset, 0.0002),
        None => Ok(PolicyStage::new(&PolicySource::parse(policy), 7)?),
    }
}

fn phantom_rig(stage: &PolicyStage) -> anyhow::Result<PhantomRig> {
    let renderer = match stage.image_size() {
        Some((w, h)) => Some(Renderer::new(w, h)?),
        None => None,
    };
    Ok(PhantomRig::new(
        EpisodeSpec::evaluation(Condition::Id, 0, 7),
        renderer,
        stage.kind() == "expert",
    )?)
}

/// The UR5e path closed through the phantom: a controller emulator started in this process at
/// `spec`'s start pose (RTDE at 500 Hz, our servo program), the UR5e rig on it with the
/// phantom's set-up as its calibration, and the phantom (rendering `width` x `height`) as its
/// camera, its world following the joints the emulator reports. Returns the rig, the emulator
/// (it runs while this handle or the camera's lives) and the left eye's pinhole. `display`: a
/// display view for people at (width, height), rendered every n-th frame while someone watches.
pub(crate) fn ur5e_phantom_rig(
    stage: &PolicyStage,
    spec: EpisodeSpec,
    (width, height): (u32, u32),
    display: Option<(u32, u32, u64)>,
    tokio: &tokio::runtime::Runtime,
) -> anyhow::Result<(
    Ur5eRig,
    std::sync::Arc<UrSim>,
    surgmoe_runtime::rig::LeftEye,
)> {
    use surgmoe_runtime::phantom_camera::{EmulatorReadout, PhantomCamera, phantom_calibration};
    let world = surgmoe_sim::world::World::new(spec)?;
    let loopback = SocketAddr::from(([127, 0, 0, 1], 0));
    let sim = tokio
        .block_on(UrSim::start(UrSimConfig {
            rtde_bind: loopback,
            secondary_bind: loopback,
            dashboard_bind: loopback,
            initial_joints: world.robot.joints(),
            ..UrSimConfig::default()
        }))
        .context("cannot start the emulated UR5e controller")?;
    let (robot, secondary_port) = (sim.rtde_addr.to_string(), sim.secondary_addr.port());
    let sim = std::sync::Arc::new(sim);
    let (arm, _) = start_arm(&robot, secondary_port, tokio)?;
    let calibration = phantom_calibration(world.robot.controller.setup());
    let left_eye = surgmoe_runtime::rig::LeftEye {
        hfov_rad: world.spec.camera.hfov_rad,
        baseline_m: world.spec.camera.baseline_m,
        aspect: f64::from(width) / f64::from(height),
    };
    let renderer = Renderer::new(width, height).context("cannot start the phantom's renderer")?;
    let camera = PhantomCamera::new(
        world,
        renderer,
        Box::new(EmulatorReadout(std::sync::Arc::clone(&sim))),
        stage.kind() == "expert",
    );
    let (camera, display_flag) = match display {
        Some((w, h, every)) => {
            let renderer =
                Renderer::new(w, h).context("cannot start the phantom's display renderer")?;
            let (camera, flag) = camera.with_display(renderer, every);
            (camera, Some(flag))
        }
        None => (camera, None),
    };
    let mut rig = Ur5eRig::new(arm, tokio.handle().clone(), &calibration, Box::new(camera))?;
    if let Some(flag) = display_flag {
        rig = rig.with_display_flag(flag);
    }
    Ok((rig, sim, left_eye))
}

/// Heartbeats and approvals on behalf of an operator, from the bench's own loop.
struct BenchOperator {
    seq: u64,
    last_beat: Instant,
    position: DeadmanPosition,
    /// The servo cycle of the last change of position: the next change waits until a later
    /// cycle has seen it (snapshots lag the requests by up to a cycle).
    changed_at_cycle: u64,
    /// The last cycle whose snapshot was acted on: one request per state, not one per poll.
    acted_at_cycle: u64,
}

impl BenchOperator {
    fn new() -> BenchOperator {
        BenchOperator {
            seq: 0,
            last_beat: Instant::now() - Duration::from_secs(1),
            position: DeadmanPosition::Released,
            changed_at_cycle: 0,
            acted_at_cycle: 0,
        }
    }

    fn send(&mut self, runtime: &LiveRuntime, position: DeadmanPosition) {
        self.seq += 1;
        self.position = position;
        self.last_beat = Instant::now();
        let _ = runtime.requests().try_send(Request::Command {
            command: Command::Deadman {
                seq: self.seq,
                position,
            },
            reply: None,
        });
    }

    /// Keeps the roll-out running: approves, gives press edges, starts a new roll-out after an
    /// end. Call every millisecond or so.
    fn keep_running(&mut self, runtime: &LiveRuntime, snapshot: &Snapshot) {
        let fresh = snapshot.cycle > self.acted_at_cycle;
        self.acted_at_cycle = self.acted_at_cycle.max(snapshot.cycle);
        match snapshot.state {
            _ if !fresh => {}
            State::Idle => {
                let _ = runtime.command_blocking(Command::Start);
            }
            State::AwaitingApproval { approval_id, .. } => {
                let _ = runtime.command_blocking(Command::Approve {
                    by: Role::Operator,
                    approval_id,
                });
            }
            State::Completed { .. } | State::Aborted { .. } | State::Faulted { .. } => {
                let _ = runtime.new_rollout_blocking();
            }
            State::Running { .. } | State::Held { .. } => {}
        }
        let wanted = if matches!(snapshot.state, State::Held { .. })
            && self.position == DeadmanPosition::Pressed
        {
            DeadmanPosition::Released
        } else {
            DeadmanPosition::Pressed
        };
        let settled = snapshot.cycle > self.changed_at_cycle + 1;
        if wanted != self.position && settled {
            self.changed_at_cycle = snapshot.cycle;
            self.send(runtime, wanted);
        } else if self.last_beat.elapsed() >= Duration::from_millis(30) {
            self.send(runtime, self.position);
        }
    }
}

fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    sorted[((q * (sorted.len() - 1) as f64).round() as usize).min(sorted.len() - 1)]
}

fn print_distribution(what: &str, unit: &str, values: &mut [f64]) {
    values.sort_by(f64::total_cmp);
    let mean = values.iter().sum::<f64>() / values.len().max(1) as f64;
    println!(
        "{what}: n {} mean {mean:.3} p50 {:.3} p90 {:.3} p99 {:.3} max {:.3} {unit}",
        values.len(),
        percentile(values, 0.5),
        percentile(values, 0.9),
        percentile(values, 0.99),
        values.last().copied().unwrap_or(f64::NAN),
    );
}

/// `surgmoe bench loop`: the live phantom loop for `duration`.
pub fn bench_loop(
    policy: &str,
    duration_s: f64,
    rig_name: &str,
    realtime: bool,
) -> anyhow::Result<()> {
    let stage = policy_for(policy)?;
    let kind = stage.kind();
    let tokio = tokio::runtime::Runtime::new().context("cannot start the async runtime")?;
    let (rig, emulator): (Box<dyn Rig>, _) = match rig_name {
        "phantom" => (Box::new(phantom_rig(&stage)?), None),
        "ur5e-phantom" => {
            let size = stage.image_size().unwrap_or((256, 192));
            let (rig, sim, _) = ur5e_phantom_rig(
                &stage,
                EpisodeSpec::evaluation(Condition::Id, 0, 7),
                size,
                None,
                &tokio,
            )?;
            (Box::new(rig), Some(sim))
        }
        other => anyhow::bail!("--rig {other}: phantom or ur5e-phantom"),
    };
    let period = rig.servo_period();
    let controller_start = emulator.as_ref().map(|sim| sim.snapshot().time_s);
    let options = LiveOptions {
        realtime,
        ..LiveOptions::default()
    };
    let runtime = LiveRuntime::start(rig, stage, &options)?;
    let threads = runtime.realtime();
    let mut snapshots = runtime.snapshots();
    let mut outputs = runtime.outputs();
    let mut events = runtime.events();
    let mut endings: std::collections::BTreeMap<&'static str, u64> = Default::default();
    let mut operator = BenchOperator::new();
    let mut latencies = Vec::new();
    let mut output_frames = 0u64;
    let mut last_output: Option<u64> = None;
    let (mut moving_cycles, mut rollouts) = (0u64, 1u64);
    let mut last_cycle = 0;
    let started = Instant::now();
    let deadline = started + Duration::from_secs_f64(duration_s);
    let mut next_report = started + Duration::from_secs(60);
    while Instant::now() < deadline {
        let snapshot = *snapshots.borrow_and_update();
        operator.keep_running(&runtime, &snapshot);
        if snapshot.cycle != last_cycle {
            last_cycle = snapshot.cycle;
            moving_cycles += u64::from(snapshot.gate == Gate::Move);
            rollouts = snapshot.rollout_number;
        }
        if let Some(output) = *outputs.borrow_and_update()
            && last_output != Some(output.frame_index)
        {
            last_output = Some(output.frame_index);
            output_frames += 1;
            latencies.push(f64::from(output.latency_ms));
        }
        while let Ok(event) = events.try_recv() {
            if event.event.to.is_terminal() {
                *endings.entry(event.event.cause.code()).or_insert(0) += 1;
            }
        }
        if Instant::now() >= next_report {
            next_report += Duration::from_secs(60);
            eprintln!(
                "{:.0} s: {} cycles, {} missed, max lateness {} µs",
                started.elapsed().as_secs_f64(),
                snapshot.jitter.cycles,
                snapshot.jitter.missed,
                snapshot.jitter.max_us
            );
        }
        std::thread::sleep(Duration::from_millis(1));
    }
    let wall = started.elapsed().as_secs_f64();
    let last = *runtime.snapshots().borrow();
    runtime.shutdown();
    println!(
        "live loop, {rig_name} rig, policy {policy} ({kind}), {wall:.0} s, servo period {:.2} ms, real-time priority asked: {realtime} (got it: servo {}, policy {})",
        period.as_secs_f64() * 1e3,
        threads.servo.load(std::sync::atomic::Ordering::Relaxed),
        threads.policy.load(std::sync::atomic::Ordering::Relaxed)
    );
    if let (Some(sim), Some(start)) = (&emulator, controller_start) {
        // The emulated controller's own clock against the wall: its 2 ms cycles kept.
        let controller = sim.snapshot();
        println!(
            "emulated controller: {:.1} s of controller time in {wall:.1} s ({:.1} % of its 500 Hz cycles)",
            controller.time_s - start,
            100.0 * (controller.time_s - start) / wall
        );
    }
    println!(
        "policy: {output_frames} outputs = {:.1} Hz (temporal ensembling on)",
        output_frames as f64 / wall
    );
    print_distribution("policy step latency", "ms", &mut latencies);
    let j = last.jitter;
    println!(
        "servo: {} cycles = {:.1} Hz, {} missed deadlines (started > one period late), max lateness {} µs, p99 ≤ {} µs",
        j.cycles,
        j.cycles as f64 / wall,
        j.missed,
        j.max_us,
        j.quantile_us(0.99)
    );
    let mut line = String::from("lateness histogram (µs):");
    let mut lower = 0;
    for (i, count) in j.counts.iter().enumerate() {
        match JITTER_BUCKETS_US.get(i) {
            Some(edge) => line.push_str(&format!(" {lower}-{edge}: {count};")),
            None => line.push_str(&format!(" >{lower}: {count}")),
        }
        lower = JITTER_BUCKETS_US.get(i).copied().unwrap_or(lower);
    }
    println!("{line}");
    println!(
        "moving cycles {moving_cycles} ({:.0} %), roll-outs {rollouts}, ended by {endings:?}",
        100.0 * moving_cycles as f64 / j.cycles.max(1) as f64
    );
    Ok(())
}

/// `surgmoe bench deadman`: release → hold at the driver, `trials` times.
/// `surgmoe bench rtde`: what the driver receives from the emulator executing our program while
/// it streams a slow joint sweep (a bench figure; a busy machine lowers it).
pub fn bench_rtde(seconds: f64) -> anyhow::Result<()> {
    use surgmoe_robot::driver::ArmDriver as _;
    anyhow::ensure!(
        seconds.is_finite() && (0.5..=3600.0).contains(&seconds),
        "--seconds must be 0.5 to 3600"
    );
    let tokio = tokio::runtime::Runtime::new().context("cannot start the async runtime")?;
    let any = SocketAddr::from(([127, 0, 0, 1], 0));
    let sim = tokio.block_on(UrSim::start(UrSimConfig {
        rtde_bind: any,
        secondary_bind: any,
        dashboard_bind: any,
        ..UrSimConfig::default()
    }))?;
    let mut arm = tokio.block_on(RtdeArm::start(
        sim.rtde_addr,
        sim.secondary_addr,
        &ServoParameters::default(),
        Duration::from_secs(5),
    ))?;
    let start = arm.rtde_state();
    let (time0, stale0) = (start.arm.time_s, arm.stale_packages());
    let mut target = start.arm.joints;
    let began = Instant::now();
    let mut servo_calls = 0u64;
    while began.elapsed().as_secs_f64() < seconds {
        // 0.5 mrad per package on the base joint: well inside every limit.
        target[0] += 0.0005
            * if (servo_calls / 2000).is_multiple_of(2) {
                1.0
            } else {
                -1.0
            };
        arm.servo(&target)
            .map_err(|e| anyhow::anyhow!("the driver refused the sweep: {e}"))?;
        servo_calls += 1;
        tokio.block_on(arm.next_state());
    }
    let wall_s = began.elapsed().as_secs_f64();
    let end = arm.rtde_state();
    arm.stop();
    let report = serde_json::json!({
        "seconds": wall_s,
        "packages_per_s": (end.packages - start.packages) as f64 / wall_s,
        "stale_packages": arm.stale_packages() - stale0,
        "controller_cycles_per_s": (end.arm.time_s - time0) / 0.002 / wall_s,
        "servo_calls": servo_calls,
        "fault": end.fault.map(|f| f.to_string()),
        "nominal_hz": 500,
    });
    println!("{}", serde_json::to_string_pretty(&report)?);
    Ok(())
}

pub fn bench_deadman(rig_name: &str, trials: usize) -> anyhow::Result<()> {
    let stage = preset_policy("tiny", 0.0)?;
    match rig_name {
        "phantom" => {
            let rig = phantom_rig(&stage)?;
            deadman_trials(Box::new(rig), stage, trials, None)
        }
        "rtde" => {
            let tokio = tokio::runtime::Runtime::new().context("cannot start the async runtime")?;
            let setup = RcmSetup::reference();
            let joints = setup
                .joints_at_depth(0.08)
                .context("the reference set-up has no start pose")?;
            let any = SocketAddr::from(([127, 0, 0, 1], 0));
            let sim = tokio.block_on(UrSim::start(UrSimConfig {
                rtde_bind: any,
                secondary_bind: any,
                dashboard_bind: any,
                initial_joints: joints,
                ..UrSimConfig::default()
            }))?;
            let arm = tokio.block_on(RtdeArm::start(
                sim.rtde_addr,
                sim.secondary_addr,
                &ServoParameters::default(),
                Duration::from_secs(5),
            ))?;
            let waiting = Instant::now();
            while arm.rtde_state().packages == 0 {
                anyhow::ensure!(
                    waiting.elapsed() < Duration::from_secs(5),
                    "no RTDE package"
                );
                std::thread::sleep(Duration::from_millis(2));
            }
            let camera = GstCamera::open(
                &StereoLayout::SideBySide("videotestsrc pattern=ball is-live=true".into()),
                64,
                64,
                false,
            )?;
            let rig = Ur5eRig::new(
                arm,
                tokio.handle().clone(),
                &Calibration::reference(),
                Box::new(camera),
            )?;
            let result = deadman_trials(Box::new(rig), stage, trials, Some(&sim));
            drop(tokio);
            result
        }
        other => anyhow::bail!("unknown rig {other:?}; expected phantom or rtde"),
    }
}

fn deadman_trials(
    rig: Box<dyn Rig>,
    stage: PolicyStage,
    trials: usize,
    emulator: Option<&UrSim>,
) -> anyhow::Result<()> {
    let period = rig.servo_period();
    let runtime = LiveRuntime::start(rig, stage, &LiveOptions::default())?;
    let clock = runtime.clock();
    let mut snapshots = runtime.snapshots();
    let mut operator = BenchOperator::new();
    let mut latencies_ms = Vec::with_capacity(trials);
    let mut rng = surgmoe_shared::rng::Rng::new(11);
    let wait = |operator: &mut BenchOperator,
                snapshots: &mut tokio::sync::watch::Receiver<Snapshot>,
                what: &str,
                done: &dyn Fn(&Snapshot) -> bool|
     -> anyhow::Result<()> {
        let started = Instant::now();
        loop {
            let snapshot = *snapshots.borrow_and_update();
            if done(&snapshot) {
                return Ok(());
            }
            operator.keep_running(&runtime, &snapshot);
            anyhow::ensure!(
                started.elapsed() < Duration::from_secs(10),
                "timed out waiting for {what}: {snapshot:?}"
            );
            std::thread::sleep(Duration::from_micros(200));
        }
    };
    let command_register =
        |sim: &UrSim| sim.snapshot().input_int[surgmoe_robot::registers::COMMAND];
    for _ in 0..trials {
        wait(&mut operator, &mut snapshots, "motion", &|s: &Snapshot| {
            s.gate == Gate::Move && emulator.is_none_or(|sim| command_register(sim) == 1)
        })?;
        // Release at a random point of the servo period.
        std::thread::sleep(Duration::from_secs_f64(
            rng.uniform() * period.as_secs_f64(),
        ));
        let sent = Instant::now();
        let sent_at: Stamp = clock.stamp(sent);
        operator.send(&runtime, DeadmanPosition::Released);
        let latency = match emulator {
            Some(sim) => {
                while command_register(sim) != 0 {
                    anyhow::ensure!(
                        sent.elapsed() < Duration::from_secs(5),
                        "the emulator never saw the hold"
                    );
                    // Polling the emulator takes its lock: a short sleep keeps the poll from
                    // starving the emulator it measures.
                    std::thread::sleep(Duration::from_micros(20));
                }
                sent.elapsed()
            }
            None => loop {
                let snapshot = *snapshots.borrow_and_update();
                if let Some(at) = snapshot.last_stop_at
                    && at >= sent_at
                {
                    break at.since(sent_at);
                }
                anyhow::ensure!(
                    sent.elapsed() < Duration::from_secs(5),
                    "the stop never reached the rig (released at {sent_at:?}): {snapshot:?}"
                );
                std::thread::sleep(Duration::from_micros(50));
            },
        };
        latencies_ms.push(latency.as_secs_f64() * 1e3);
    }
    runtime.shutdown();
    let where_measured = if emulator.is_some() {
        "the emulator's command register reads Hold"
    } else {
        "the phantom's simulated arm is stopped"
    };
    println!(
        "deadman release -> hold at the driver ({where_measured}), servo period {:.3} ms",
        period.as_secs_f64() * 1e3
    );
    let within = latencies_ms
        .iter()
        .filter(|&&l| l <= period.as_secs_f64() * 1e3)
        .count();
    print_distribution("latency", "ms", &mut latencies_ms);
    println!(
        "{within} of {} trials within one servo cycle",
        latencies_ms.len()
    );
    Ok(())
}

/// Connects to the controller at `robot` (RTDE), uploads and starts the servo program through
/// the secondary interface, and waits for the first RTDE package; the arm and its RTDE address.
pub(crate) fn start_arm(
    robot: &str,
    secondary_port: u16,
    tokio: &tokio::runtime::Runtime,
) -> anyhow::Result<(RtdeArm, SocketAddr)> {
    let rtde = resolve(robot, surgmoe_robot::RTDE_PORT)?;
    let secondary = SocketAddr::new(rtde.ip(), secondary_port);
    let arm = tokio
        .block_on(RtdeArm::start(
            rtde,
            secondary,
            &ServoParameters::default(),
            Duration::from_secs(5),
        ))
        .with_context(|| format!("cannot start the servo program on {rtde}"))?;
    let waiting = Instant::now();
    while arm.rtde_state().packages == 0 {
        anyhow::ensure!(
            waiting.elapsed() < Duration::from_secs(5),
            "the controller at {rtde} sends no RTDE data"
        );
        std::thread::sleep(Duration::from_millis(2));
    }
    Ok((arm, rtde))
}

/// `surgmoe rig check`: the UR5e rig's pre-flight, without motion. Connects, starts the servo
/// program, checks that the start pose fits the calibration (the shaft through the trocar, the
/// tip in the workspace), grabs camera frames, and holds the arm.
pub fn rig_check(args: &RigCheckArgs) -> anyhow::Result<()> {
    let calibration = Calibration::load(&args.calibration)?;
    let (width, height) = crate::commands::models::parse_resolution(&args.size)?;
    let tokio = tokio::runtime::Runtime::new().context("cannot start the async runtime")?;
    let (arm, rtde) = start_arm(&args.robot, args.secondary_port, &tokio)?;
    let layout = StereoLayout::from_args(&args.camera, args.camera_right.as_deref());
    let mut camera = GstCamera::open(&layout, width, height, false)?;
    let started = Instant::now();
    let mut frames = 0;
    let mut first = None;
    let clock = surgmoe_runtime::clock::MonotonicClock::start();
    while frames < args.frames {
        anyhow::ensure!(
            started.elapsed() < Duration::from_secs(10),
            "the camera gave {frames} of {} frames in 10 s",
            args.frames
        );
        if let Some(frame) = surgmoe_runtime::rig::Camera::next_frame(
            &mut camera,
            Duration::from_millis(200),
            &|| clock.now(),
        )? {
            frames += 1;
            first.get_or_insert(frame);
        }
    }
    let fps = f64::from(frames) / started.elapsed().as_secs_f64();
    let rig = Ur5eRig::new(arm, tokio.handle().clone(), &calibration, Box::new(camera))?;
    let status = rig.status();
    let rtde_state = rig.arm().rtde_state();
    if let (Some(path), Some(frame)) = (&args.save, &first)
        && let (Some(left), Some(right)) = (&frame.left, &frame.right)
    {
        let mut pair = image::RgbImage::new(2 * width, height);
        image::imageops::replace(&mut pair, left, 0, 0);
        image::imageops::replace(&mut pair, right, i64::from(width), 0);
        pair.save(path)
            .with_context(|| format!("cannot write {}", path.display()))?;
    }
    let mut rig = rig;
    rig.shutdown();
    println!(
        "{}",
        serde_json::json!({
            "robot": rtde.to_string(),
            "mode": status.mode,
            "program": format!("{:?}", rtde_state.program),
            "joints_rad": status.joints,
            "rcm_error_mm": status.rcm_error_m * 1e3,
            "tip_camera_m": status.tip_camera_m,
            "camera_frames": frames,
            "camera_fps": fps,
            "image_size": [width, height],
            "ready": true,
        })
    );
    drop(tokio);
    Ok(())
}

/// `HOST` or `HOST:PORT` (the default port when absent), resolved.
pub(crate) fn resolve(text: &str, default_port: u16) -> anyhow::Result<SocketAddr> {
    use std::net::ToSocketAddrs as _;
    let with_port = if text.contains(':') {
        text.to_owned()
    } else {
        format!("{text}:{default_port}")
    };
    with_port
        .to_socket_addrs()
        .with_context(|| format!("cannot resolve the robot address {text:?}"))?
        .next()
        .with_context(|| format!("the robot address {text:?} resolves to nothing"))
}

#[derive(Debug, clap::Args)]
pub(crate) struct RigCheckArgs {
    /// The UR controller: HOST or HOST:PORT (RTDE, default port 30004).
    #[arg(long)]
    pub(crate) robot: String,
    /// Port of the controller's secondary interface (the servo program is sent there).
    #[arg(long, default_value_t = 30002)]
    pub(crate) secondary_port: u16,
    /// The stereo capture's source pipeline (side by side), or the left eye's with --camera-right.
    #[arg(long)]
    pub(crate) camera: String,
    #[arg(long)]
    pub(crate) camera_right: Option<String>,
    /// Calibration directory: trocar.json, hand_eye.json (as `surgmoe calibrate` prints them),
    /// optional setup.json.
    #[arg(long)]
    pub(crate) calibration: std::path::PathBuf,
    /// Per-eye image size the policy will get, WxH.
    #[arg(long, default_value = "128x96")]
    pub(crate) size: String,
    #[arg(long, default_value_t = 30)]
    pub(crate) frames: u32,
    /// Write the first stereo pair (left | right) as a PNG.
    #[arg(long)]
    pub(crate) save: Option<std::path::PathBuf>,
}
