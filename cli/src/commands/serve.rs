//! `surgmoe serve`: the console, the REST API and the WebSockets, with the live loop on the
//! phantom (`--sim`) or on a UR5e (`--robot`), or on nothing (the console only).

use std::net::SocketAddr;
use std::path::PathBuf;

use anyhow::Context as _;
use surgmoe_runtime::capture::{GstCamera, StereoLayout};
use surgmoe_runtime::live::{LiveOptions, LiveRuntime};
use surgmoe_runtime::phantom::{LiveEpisodes, PhantomRig, realtime_renderer};
use surgmoe_runtime::rig::Rig;
use surgmoe_runtime::supervisor::SupervisorConfig;
use surgmoe_runtime::ur5e::{Calibration, Ur5eRig};
use surgmoe_server::hub::LiveSetup;
use surgmoe_server::serve::Live;
use surgmoe_server::users::ServeSettings;
use surgmoe_server::{ServeOptions, Server};
use surgmoe_shared::rest::{DeadmanKind, StereoSourceKind};
use surgmoe_sim::render::Renderer;
use surgmoe_sim::scene::Condition;

use crate::commands::rig::{policy_for, start_arm};

#[derive(Debug, clap::Args)]
pub(crate) struct ServeArgs {
    /// Address to listen on [default: 127.0.0.1:8080]; port 0 picks a free port (the URL is printed).
    #[arg(long)]
    pub(crate) bind: Option<SocketAddr>,
    /// Directory with index.html and the built console (static/pkg) [default: static].
    #[arg(long, env = "SURGMOE_STATIC_DIR")]
    pub(crate) static_dir: Option<PathBuf>,
    /// The server's TOML config: users and token hashes (`surgmoe users add` writes them) and a
    /// `[serve]` table with any of these flags (`data_dir = "…"`); flags override it.
    #[arg(long, env = "SURGMOE_CONFIG")]
    pub(crate) config: Option<PathBuf>,
    /// Where the audit log (audit.sqlite) and recordings are kept; nothing is kept without it.
    #[arg(long, env = "SURGMOE_DATA_DIR")]
    pub(crate) data_dir: Option<PathBuf>,
    /// Where `GET /api/models` looks for checkpoints [default: models/pretrained].
    #[arg(long)]
    pub(crate) models_dir: Option<PathBuf>,
    /// Serve HTTPS and WSS with this PEM certificate chain (needs --tls-key).
    #[arg(long)]
    pub(crate) tls_cert: Option<PathBuf>,
    /// The PEM private key of --tls-cert.
    #[arg(long)]
    pub(crate) tls_key: Option<PathBuf>,
    /// Run the live loop on the simulated phantom.
    #[arg(long)]
    pub(crate) sim: bool,
    /// With --sim, the arm the phantom is filmed with: `phantom` (its own simulated arm, in the
    /// cycle) or `ur5e` (the UR5e path: an emulated controller started in this process running
    /// our servo program over RTDE at 500 Hz, the RCM controller and the phantom's calibration,
    /// the phantom as its camera on the camera thread) [default: phantom].
    #[arg(long)]
    pub(crate) sim_rig: Option<String>,
    /// The policy: a checkpoint directory (`…/pretrained_model`), `expert` (the phantom's
    /// scripted expert; --sim only) or `preset:NAME` (random weights, for timing) [default: expert].
    #[arg(long)]
    pub(crate) policy: Option<String>,
    /// The phantom's evaluation condition (id, novel-grasp, low-light, occlusion, camera-angle,
    /// ex-vivo, unseen-viewpoint); roll-out n plays its trial n − 1 [default: id].
    #[arg(long)]
    pub(crate) condition: Option<String>,
    /// Seed of the phantom's episodes [default: 0].
    #[arg(long)]
    pub(crate) seed: Option<u64>,
    /// Per-eye size of the phantom's rendered view when the policy does not fix it (the expert)
    /// [default: 256x192].
    #[arg(long)]
    pub(crate) view_size: Option<String>,
    /// What the console shows, for people, apart from the policy's input (`off`: the console
    /// shows the policy's input). --sim: the per-eye size of the phantom's display view,
    /// rendered only while someone watches, in the aspect of the policy's input (the policy
    /// keeps its own render at its input size). --robot: any size turns on the camera's
    /// full-resolution branch (the capture's own size; the policy's branch is scaled from the
    /// same buffers) [default: 320x240].
    #[arg(long)]
    pub(crate) display_size: Option<String>,
    /// Frames per second of the phantom's display view, at most the loop's 30 (the display is
    /// rendered for every (30 / N)-th frame) [default: 15].
    #[arg(long)]
    pub(crate) display_fps: Option<u32>,
    /// Offer `/ws/stream` viewers H.264 (GStreamer's x264enc, where installed) beside per-eye
    /// JPEG: `on` or `off` (a site whose rules allow only the JPEG stream) [default: on].
    #[arg(long, value_parser = parse_on_off)]
    pub(crate) stream_h264: Option<bool>,
    /// Run the live loop on a UR5e: its controller, HOST or HOST:PORT (RTDE, default 30004).
    #[arg(long)]
    pub(crate) robot: Option<String>,
    /// Port of the controller's secondary interface (the servo program is sent there) [default: 30002].
    #[arg(long)]
    pub(crate) secondary_port: Option<u16>,
    /// The stereo capture's GStreamer source (side by side), or the left eye's with --camera-right.
    #[arg(long)]
    pub(crate) camera: Option<String>,
    #[arg(long)]
    pub(crate) camera_right: Option<String>,
    /// The calibration directory (trocar.json, hand_eye.json; `surgmoe calibrate` writes them).
    #[arg(long)]
    pub(crate) calibration: Option<PathBuf>,
    /// Record every roll-out as an episode of the LeRobot v3.0 dataset in this directory
    /// (created, or appended to; an episode a crash left staged is committed at start).
    #[arg(long)]
    pub(crate) record_dir: Option<PathBuf>,
    /// Size at which the recording's data files are split, MB [default: 100, as LeRobot].
    #[arg(long)]
    pub(crate) record_file_mb: Option<u64>,
    /// Record the display view as well as the policy's input (two more image features,
    /// `observation.images.display_left` / `_right`, at the display's size; the display view is
    /// rendered while a roll-out is live, watched or not). Needs --record-dir and a display view.
    #[arg(long)]
    pub(crate) record_display: bool,
    /// A dataset the review API serves besides the recording (repeatable).
    #[arg(long = "dataset")]
    pub(crate) datasets: Vec<PathBuf>,
    /// The tissue-tension limit: a force at the tool over this holds the arm (the controller's
    /// `actual_TCP_force` on the UR5e, tared at each roll-out's start; the grasp force in the
    /// phantom), N [default: 3]. On the robot at most 5 N unless --tool-force-above-ceiling.
    #[arg(long)]
    pub(crate) max_tool_force_n: Option<f64>,
    /// Accept a --max-tool-force-n above the robot's 5 N ceiling (a warning in the log).
    #[arg(long)]
    pub(crate) tool_force_above_ceiling: bool,
    /// The phantom arm's safety force limit, N [default: off]: a pull at the jaws over it while
    /// the arm moves trips the arm's protective stop, as a force limit in a UR5e's safety
    /// configuration does (the roll-out faults; acknowledging unlocks the stop). Below
    /// --max-tool-force-n it is the arm, not the supervisor, that stops first: the way to see
    /// and rehearse a protective stop without a robot. --sim only.
    #[arg(long)]
    pub(crate) sim_safety_force_n: Option<f64>,
    /// Serve --robot on a non-loopback address without TLS (tokens and patient video in the
    /// clear): only on an isolated network, and only said explicitly.
    #[arg(long)]
    pub(crate) plain_http: bool,
    /// Run the servo and policy threads at real-time priority (SCHED_FIFO; where the OS refuses,
    /// normal priority and a warning): `on` or `off` [default: on with --robot, off with --sim,
    /// where a debug build's policy thread would crowd out the rest of a small machine].
    #[arg(long, value_parser = parse_on_off)]
    pub(crate) realtime: Option<bool>,
    /// What enables motion: `enabling-device` (a three-position enabling device on the UR5e's
    /// safety inputs, read every RTDE cycle; it takes precedence and the console's control is
    /// not used) or `software` (the console's control, deadman key or foot switch). --robot
    /// needs it named; --sim uses `software`.
    #[arg(long, value_parser = parse_deadman)]
    pub(crate) deadman: Option<DeadmanKind>,
    /// No new camera frame for this long faults the roll-out, ms [default: 250]. Lower anywhere;
    /// higher (up to 1000) only with --sim, for the phantom on a machine too busy to render it
    /// in time.
    #[arg(long)]
    pub(crate) camera_stall_ms: Option<u64>,
    /// No new policy output for this long faults the roll-out, ms [default: 500]. Lower anywhere;
    /// higher (up to 2000) only with --sim.
    #[arg(long)]
    pub(crate) inference_stall_ms: Option<u64>,
}

/// The phantom's display view, per eye: the paper's 320×240. On a 2-core machine with the
/// console open, 640×480 left the page 6 frames/s against 13 at 320×240 (docs/performance.md,
/// "The demo"); a larger view is for a machine with cores or a GPU to spare.
pub(crate) const DEFAULT_DISPLAY_SIZE: &str = "320x240";

/// The display view's rate: half the loop's, so that the policy keeps the frame rate on 2 cores
/// with the console open (docs/performance.md, "The demo").
pub(crate) const DEFAULT_DISPLAY_FPS: u32 = 15;

/// `size`'s height with the width of `aspect` (rounded to an even number of pixels).
pub(crate) fn in_aspect_of(size: (u32, u32), aspect: (u32, u32)) -> (u32, u32) {
    let width = (u64::from(size.1) * u64::from(aspect.0)).div_ceil(u64::from(aspect.1.max(1)));
    let even = u32::try_from(width.div_ceil(2) * 2).unwrap_or(size.0);
    (even, size.1)
}

/// The largest tissue-tension limit `--robot` takes without `--tool-force-above-ceiling`, N:
/// retraction of bowel pulls ~1–3 N; 5 N leaves headroom without allowing a tearing pull.
pub(crate) const ROBOT_TOOL_FORCE_CEILING_N: f64 = 5.0;

fn parse_on_off(text: &str) -> Result<bool, String> {
    match text {
        "on" | "true" => Ok(true),
        "off" | "false" => Ok(false),
        other => Err(format!("`{other}`: `on` or `off`")),
    }
}

fn parse_deadman(text: &str) -> Result<DeadmanKind, String> {
    match text {
        "software" => Ok(DeadmanKind::Software),
        "enabling-device" | "enabling_device" => Ok(DeadmanKind::EnablingDevice),
        other => Err(format!(
            "`{other}` is no deadman: `enabling-device` or `software`"
        )),
    }
}

/// A stall limit's bounds: `floor` anywhere, at most the supervisor's default on a real arm and
/// at most `sim_ceiling` in the phantom.
struct StallLimit {
    flag: &'static str,
    floor: u64,
    default: u64,
    sim_ceiling: u64,
}

impl StallLimit {
    fn check(&self, value: u64, sim: bool) -> anyhow::Result<u64> {
        let ceiling = if sim { self.sim_ceiling } else { self.default };
        anyhow::ensure!(
            value >= self.floor,
            "{} must be at least {} ms",
            self.flag,
            self.floor
        );
        anyhow::ensure!(
            value <= ceiling,
            "{} must be at most {ceiling} ms{}",
            self.flag,
            if sim {
                ""
            } else {
                " (only the phantom, --sim, may relax it beyond the default)"
            }
        );
        Ok(value)
    }
}

const CAMERA_STALL: StallLimit = StallLimit {
    flag: "--camera-stall-ms",
    floor: 50,
    default: SupervisorConfig::DEFAULT_CAMERA_STALL_MS,
    sim_ceiling: 1000,
};
const INFERENCE_STALL: StallLimit = StallLimit {
    flag: "--inference-stall-ms",
    floor: 100,
    default: SupervisorConfig::DEFAULT_INFERENCE_STALL_MS,
    sim_ceiling: 2000,
};

/// The flags with the config's `[serve]` table under them and the defaults under both.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct ServeSettingsResolved {
    pub(crate) bind: SocketAddr,
    pub(crate) static_dir: PathBuf,
    pub(crate) data_dir: Option<PathBuf>,
    pub(crate) models_dir: PathBuf,
    pub(crate) tls: Option<surgmoe_server::tls::TlsFiles>,
    pub(crate) sim: bool,
    /// `--sim-rig ur5e`: the phantom filmed through the emulated UR5e path.
    pub(crate) sim_ur5e: bool,
    pub(crate) policy: String,
    pub(crate) condition: String,
    pub(crate) seed: u64,
    pub(crate) view_size: String,
    pub(crate) display_size: Option<(u32, u32)>,
    /// The display size was given (a flag or the config), not the default: then it is taken
    /// as it is, and the default takes the policy's aspect.
    pub(crate) display_size_given: bool,
    pub(crate) display_fps: u32,
    pub(crate) stream_h264: bool,
    pub(crate) robot: Option<String>,
    pub(crate) secondary_port: u16,
    pub(crate) camera: Option<String>,
    pub(crate) camera_right: Option<String>,
    pub(crate) calibration: Option<PathBuf>,
    pub(crate) record_dir: Option<PathBuf>,
    pub(crate) record_file_mb: u64,
    pub(crate) record_display: bool,
    pub(crate) max_tool_force_n: f64,
    pub(crate) tool_force_above_ceiling: bool,
    pub(crate) sim_safety_force_n: Option<f64>,
    pub(crate) plain_http: bool,
    pub(crate) realtime: bool,
    pub(crate) deadman: DeadmanKind,
    pub(crate) camera_stall_ms: u64,
    pub(crate) inference_stall_ms: u64,
    pub(crate) datasets: Vec<PathBuf>,
}

pub(crate) fn resolve_settings(
    args: &ServeArgs,
    file: &ServeSettings,
) -> anyhow::Result<ServeSettingsResolved> {
    let resolved = ServeSettingsResolved {
        bind: args
            .bind
            .or(file.bind)
            .unwrap_or_else(|| SocketAddr::from(([127, 0, 0, 1], 8080))),
        static_dir: args
            .static_dir
            .clone()
            .or_else(|| file.static_dir.clone())
            .unwrap_or_else(|| PathBuf::from("static")),
        data_dir: args.data_dir.clone().or_else(|| file.data_dir.clone()),
        models_dir: args
            .models_dir
            .clone()
            .or_else(|| file.models_dir.clone())
            .unwrap_or_else(|| PathBuf::from("models/pretrained")),
        tls: match (
            args.tls_cert.clone().or_else(|| file.tls_cert.clone()),
            args.tls_key.clone().or_else(|| file.tls_key.clone()),
        ) {
            (Some(cert), Some(key)) => Some(surgmoe_server::tls::TlsFiles { cert, key }),
            (None, None) => None,
            _ => anyhow::bail!("--tls-cert and --tls-key go together"),
        },
        sim: args.sim || file.sim.unwrap_or(false),
        sim_ur5e: match args.sim_rig.as_deref().or(file.sim_rig.as_deref()) {
            None | Some("phantom") => false,
            Some("ur5e") => true,
            Some(other) => anyhow::bail!("--sim-rig {other}: phantom or ur5e"),
        },
        policy: args
            .policy
            .clone()
            .or_else(|| file.policy.clone())
            .unwrap_or_else(|| "expert".to_owned()),
        condition: args
            .condition
            .clone()
            .or_else(|| file.condition.clone())
            .unwrap_or_else(|| "id".to_owned()),
        seed: args.seed.or(file.seed).unwrap_or(0),
        view_size: args
            .view_size
            .clone()
            .or_else(|| file.view_size.clone())
            .unwrap_or_else(|| "256x192".to_owned()),
        display_size: match args
            .display_size
            .as_deref()
            .or(file.display_size.as_deref())
            .unwrap_or(DEFAULT_DISPLAY_SIZE)
        {
            "off" => None,
            size => Some(
                crate::commands::models::parse_resolution(size)
                    .with_context(|| format!("--display-size {size}: WIDTHxHEIGHT or off"))?,
            ),
        },
        display_size_given: args.display_size.is_some() || file.display_size.is_some(),
        display_fps: args
            .display_fps
            .or(file.display_fps)
            .unwrap_or(DEFAULT_DISPLAY_FPS),
        stream_h264: args.stream_h264.or(file.stream_h264).unwrap_or(true),
        robot: args.robot.clone().or_else(|| file.robot.clone()),
        secondary_port: args.secondary_port.or(file.secondary_port).unwrap_or(30002),
        camera: args.camera.clone().or_else(|| file.camera.clone()),
        camera_right: args
            .camera_right
            .clone()
            .or_else(|| file.camera_right.clone()),
        calibration: args
            .calibration
            .clone()
            .or_else(|| file.calibration.clone()),
        record_dir: args.record_dir.clone().or_else(|| file.record_dir.clone()),
        record_file_mb: args.record_file_mb.or(file.record_file_mb).unwrap_or(100),
        record_display: args.record_display || file.record_display.unwrap_or(false),
        max_tool_force_n: args
            .max_tool_force_n
            .or(file.max_tool_force_n)
            .unwrap_or(SupervisorConfig::default().max_tool_force_n),
        tool_force_above_ceiling: args.tool_force_above_ceiling
            || file.tool_force_above_ceiling.unwrap_or(false),
        sim_safety_force_n: args.sim_safety_force_n.or(file.sim_safety_force_n),
        plain_http: args.plain_http || file.plain_http.unwrap_or(false),
        realtime: args
            .realtime
            .or(file.realtime)
            .unwrap_or(args.robot.is_some() || file.robot.is_some()),
        deadman: args
            .deadman
            .or(file.deadman)
            .unwrap_or(DeadmanKind::Software),
        camera_stall_ms: args
            .camera_stall_ms
            .or(file.camera_stall_ms)
            .unwrap_or(CAMERA_STALL.default),
        inference_stall_ms: args
            .inference_stall_ms
            .or(file.inference_stall_ms)
            .unwrap_or(INFERENCE_STALL.default),
        datasets: if args.datasets.is_empty() {
            file.datasets.clone().unwrap_or_default()
        } else {
            args.datasets.clone()
        },
    };
    anyhow::ensure!(
        resolved.record_file_mb >= 1,
        "--record-file-mb must be at least 1"
    );
    anyhow::ensure!(
        !(resolved.sim_ur5e && resolved.sim_safety_force_n.is_some()),
        "--sim-safety-force-n is the phantom's own arm's limit; the emulated UR5e (--sim-rig ur5e) has none (its tissue-tension limit is --max-tool-force-n)"
    );
    anyhow::ensure!(
        !resolved.record_display
            || (resolved.record_dir.is_some() && resolved.display_size.is_some()),
        "--record-display records the display view beside the policy's input: it needs --record-dir and a display view (--display-size, not off)"
    );
    anyhow::ensure!(
        resolved.max_tool_force_n.is_finite() && resolved.max_tool_force_n > 0.0,
        "--max-tool-force-n must be a positive number of newtons"
    );
    if let Some(limit_n) = resolved.sim_safety_force_n {
        anyhow::ensure!(
            resolved.sim,
            "--sim-safety-force-n needs --sim (a UR5e's force limit is set in its own safety configuration)"
        );
        anyhow::ensure!(
            limit_n.is_finite() && limit_n > 0.0,
            "--sim-safety-force-n must be a positive number of newtons"
        );
    }
    anyhow::ensure!(
        (1..=30).contains(&resolved.display_fps),
        "--display-fps must be 1 to 30 (the phantom's loop runs at 30 frames per second)"
    );
    CAMERA_STALL.check(resolved.camera_stall_ms, resolved.sim)?;
    INFERENCE_STALL.check(resolved.inference_stall_ms, resolved.sim)?;
    anyhow::ensure!(
        !(resolved.sim && resolved.robot.is_some()),
        "--sim and --robot exclude each other (check the config's [serve] table too)"
    );
    anyhow::ensure!(
        !(resolved.sim && resolved.deadman == DeadmanKind::EnablingDevice),
        "--deadman enabling-device needs --robot (the phantom has no safety inputs)"
    );
    if resolved.robot.is_some() {
        anyhow::ensure!(
            resolved.max_tool_force_n <= ROBOT_TOOL_FORCE_CEILING_N
                || resolved.tool_force_above_ceiling,
            "--max-tool-force-n {} N is above the robot's {ROBOT_TOOL_FORCE_CEILING_N} N ceiling; add --tool-force-above-ceiling to accept it",
            resolved.max_tool_force_n
        );
        anyhow::ensure!(resolved.camera.is_some(), "--robot needs --camera PIPELINE");
        anyhow::ensure!(
            resolved.calibration.is_some(),
            "--robot needs --calibration DIR"
        );
        anyhow::ensure!(
            resolved.tls.is_some() || resolved.bind.ip().is_loopback() || resolved.plain_http,
            "--robot on {} (not loopback) needs --tls-cert and --tls-key: tokens and patient video would cross the network in the clear; --plain-http (or `plain_http = true` in [serve]) accepts that explicitly",
            resolved.bind
        );
        anyhow::ensure!(
            resolved.data_dir.is_some(),
            "--robot needs --data-dir DIR: on the robot the audit log is required (and the server starts and approves nothing while it cannot be written)"
        );
        anyhow::ensure!(
            args.deadman.or(file.deadman).is_some(),
            "--robot needs the deadman named: --deadman enabling-device (a three-position enabling device on the controller's safety inputs) or, explicitly, --deadman software (the console's control; `deadman = \"software\"` in the config's [serve] table)"
        );
    }
    Ok(resolved)
}

pub(crate) fn serve(args: &ServeArgs) -> anyhow::Result<()> {
    let file = match &args.config {
        Some(path) if path.is_file() => surgmoe_server::users::ServerConfig::load(path)?.serve,
        _ => ServeSettings::default(),
    };
    let settings = resolve_settings(args, &file)?;
    let tokio = tokio::runtime::Runtime::new().context("cannot start the async runtime")?;
    let live = if settings.sim && settings.sim_ur5e {
        Some(phantom_ur5e_live(&settings, &tokio)?)
    } else if settings.sim {
        Some(phantom_live(&settings)?)
    } else if let Some(robot) = &settings.robot {
        Some(robot_live(&settings, robot, &tokio)?)
    } else {
        None
    };
    let options = ServeOptions {
        bind: settings.bind,
        static_dir: settings.static_dir.clone(),
        config: args.config.clone(),
        data_dir: settings.data_dir.clone(),
        models_dir: Some(settings.models_dir.clone()),
        tls: settings.tls.clone(),
        record_dir: settings.record_dir.clone(),
        record_file_mb: settings.record_file_mb,
        record_display: settings.record_display,
        datasets: settings.datasets.clone(),
    };
    tokio.block_on(async move {
        let described = live
            .as_ref()
            .map(|l| (l.setup.source, l.setup.policy.clone()));
        let server = Server::bind(&options, live).await?;
        let addr = server.local_addr()?;
        // One line on stdout that scripts and tests read to find the console.
        println!("surgmoe console: {}://{addr}/", server.scheme());
        match described {
            Some((source, policy)) => {
                tracing::info!(%addr, ?source, %policy, "serving with the live loop");
            }
            None => tracing::info!(%addr, "serving the console only (no --sim or --robot)"),
        }
        server.run(crate::commands::shutdown_signal()).await?;
        tracing::info!("stopped");
        anyhow::Ok(())
    })
}

/// Name, kind and checkpoint path of the loaded policy.
fn describe(
    stage: &surgmoe_runtime::policy::PolicyStage,
    given: &str,
) -> (String, String, Option<String>) {
    let path = (given != "expert" && !given.starts_with("preset:")).then(|| given.to_owned());
    (stage.name().to_owned(), stage.kind().to_owned(), path)
}

fn phantom_live(args: &ServeSettingsResolved) -> anyhow::Result<Live> {
    let stage = policy_for(&args.policy)?;
    let condition: Condition = args.condition.parse()?;
    let (width, height) = match stage.image_size() {
        Some(size) => size,
        None => crate::commands::models::parse_resolution(&args.view_size)?,
    };
    let renderer = if args.realtime {
        realtime_renderer(width, height)
            .context("cannot start the phantom's renderer")?
            .0
    } else {
        Renderer::new(width, height).context("cannot start the phantom's renderer")?
    };
    let rig = PhantomRig::live(
        LiveEpisodes {
            condition,
            seed: args.seed,
        },
        Some(renderer),
        stage.kind() == "expert",
    )?
    .with_safety_force_limit(args.sim_safety_force_n);
    // A display view only where it shows more than the policy's input; the default one in the
    // policy's aspect.
    let display_size = args.display_size.map(|size| {
        if args.display_size_given {
            size
        } else {
            in_aspect_of(size, (width, height))
        }
    });
    let display_every = 30u32.div_ceil(args.display_fps);
    let (rig, stream_fps) = match display_size {
        Some((w, h)) if u64::from(w) * u64::from(h) > u64::from(width) * u64::from(height) => (
            rig.with_display(w, h)
                .context("cannot start the phantom's display view (--display-size)")?
                .with_display_every(u64::from(display_every)),
            30 / display_every,
        ),
        _ => (rig, 30),
    };
    let left_eye = rig.left_eye();
    let (policy, policy_kind, policy_path) = describe(&stage, &args.policy);
    let runtime = LiveRuntime::start(Box::new(rig), stage, &live_options(args))?;
    Ok(Live {
        runtime,
        setup: LiveSetup {
            source: StereoSourceKind::Sim,
            policy,
            policy_kind,
            policy_path,
            left_eye,
            deadman: DeadmanKind::Software,
            stream_fps,
            stream_h264: args.stream_h264,
        },
    })
}

/// `--sim --sim-rig ur5e`: the UR5e path closed through the phantom. The emulator starts at the
/// first trial's start pose, the rig takes the phantom's set-up as its calibration, and the
/// phantom is the camera (its world following the joints the emulator reports). The world is
/// the session's: a new roll-out goes on from where the last one left the arm and the tissue.
fn phantom_ur5e_live(
    args: &ServeSettingsResolved,
    tokio: &tokio::runtime::Runtime,
) -> anyhow::Result<Live> {
    let stage = policy_for(&args.policy)?;
    let condition: Condition = args.condition.parse()?;
    let size = match stage.image_size() {
        Some(size) => size,
        None => crate::commands::models::parse_resolution(&args.view_size)?,
    };
    let spec = surgmoe_sim::scene::EpisodeSpec::evaluation(condition, 0, args.seed);
    // The display view as on the phantom's own rig: larger than the policy's input, in its
    // aspect unless given, at --display-fps.
    let display_every = u64::from(30u32.div_ceil(args.display_fps));
    let display = args
        .display_size
        .map(|given| {
            if args.display_size_given {
                given
            } else {
                in_aspect_of(given, size)
            }
        })
        .filter(|(w, h)| u64::from(*w) * u64::from(*h) > u64::from(size.0) * u64::from(size.1))
        .map(|(w, h)| (w, h, display_every));
    let stream_fps = if display.is_some() {
        (30 / display_every) as u32
    } else {
        30
    };
    let (rig, sim, left_eye) =
        crate::commands::rig::ur5e_phantom_rig(&stage, spec, size, display, tokio)?;
    tracing::info!(
        rtde = %sim.rtde_addr,
        "the UR5e path with the phantom as its camera: an emulated controller in this process"
    );
    let (policy, policy_kind, policy_path) = describe(&stage, &args.policy);
    let runtime = LiveRuntime::start(Box::new(rig), stage, &live_options(args))?;
    Ok(Live {
        runtime,
        setup: LiveSetup {
            source: StereoSourceKind::Sim,
            policy,
            policy_kind,
            policy_path,
            left_eye: Some(left_eye),
            deadman: DeadmanKind::Software,
            stream_fps,
            stream_h264: args.stream_h264,
        },
    })
}

fn robot_live(
    args: &ServeSettingsResolved,
    robot: &str,
    tokio: &tokio::runtime::Runtime,
) -> anyhow::Result<Live> {
    let stage = policy_for(&args.policy)?;
    let (width, height) = stage.image_size().context(
        "the scripted expert needs the phantom's state; on the robot, --policy must be a checkpoint",
    )?;
    let calibration_dir = args
        .calibration
        .as_ref()
        .context("--robot needs --calibration DIR")?;
    let calibration = Calibration::load(calibration_dir)?;
    let camera = args
        .camera
        .as_deref()
        .context("--robot needs --camera PIPELINE")?;
    let (arm, _) = start_arm(robot, args.secondary_port, tokio)?;
    let layout = StereoLayout::from_args(camera, args.camera_right.as_deref());
    let camera = GstCamera::open(&layout, width, height, args.display_size.is_some())?;
    let mut rig = Ur5eRig::new(arm, tokio.handle().clone(), &calibration, Box::new(camera))?;
    if args.deadman == DeadmanKind::EnablingDevice {
        rig = rig.with_enabling_device();
    }
    if args.max_tool_force_n > ROBOT_TOOL_FORCE_CEILING_N {
        tracing::warn!(
            limit_n = args.max_tool_force_n,
            ceiling_n = ROBOT_TOOL_FORCE_CEILING_N,
            "the tissue-tension limit is above the robot's ceiling (--tool-force-above-ceiling)"
        );
    }
    let (policy, policy_kind, policy_path) = describe(&stage, &args.policy);
    let runtime = LiveRuntime::start(Box::new(rig), stage, &live_options(args))?;
    Ok(Live {
        runtime,
        setup: LiveSetup {
            source: StereoSourceKind::Capture,
            policy,
            policy_kind,
            policy_path,
            left_eye: None,
            deadman: args.deadman,
            // The capture's rate is the camera's; 30 is what the rigs we know deliver.
            stream_fps: 30,
            stream_h264: args.stream_h264,
        },
    })
}

/// The live loop's options from the settings.
fn live_options(args: &ServeSettingsResolved) -> LiveOptions {
    LiveOptions {
        supervisor: SupervisorConfig {
            max_tool_force_n: args.max_tool_force_n,
            camera_stall_ms: args.camera_stall_ms,
            inference_stall_ms: args.inference_stall_ms,
            ..SupervisorConfig::default()
        },
        realtime: args.realtime,
        ..LiveOptions::default()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser as _;

    #[derive(Debug, clap::Parser)]
    struct Wrapper {
        #[command(flatten)]
        args: ServeArgs,
    }

    fn args(flags: &[&str]) -> ServeArgs {
        Wrapper::parse_from(std::iter::once("serve").chain(flags.iter().copied())).args
    }

    /// `--robot` with its camera and calibration, then `extra`.
    fn robot_flags<'a>(extra: &[&'a str]) -> Vec<&'a str> {
        let mut flags = vec![
            "--robot",
            "10.0.0.2",
            "--camera",
            "videotestsrc",
            "--calibration",
            "c",
        ];
        flags.extend_from_slice(extra);
        flags
    }

    #[test]
    fn flags_override_the_config_which_overrides_the_defaults() {
        let file = ServeSettings {
            sim: Some(true),
            seed: Some(4),
            policy: Some("expert".to_owned()),
            data_dir: Some(PathBuf::from("/var/lib/surgmoe")),
            ..ServeSettings::default()
        };
        let resolved = resolve_settings(&args(&["--seed", "9"]), &file).unwrap();
        assert!(resolved.sim);
        assert_eq!(resolved.seed, 9);
        assert_eq!(
            resolved.data_dir.as_deref(),
            Some(std::path::Path::new("/var/lib/surgmoe"))
        );
        assert_eq!(resolved.bind, SocketAddr::from(([127, 0, 0, 1], 8080)));
        let plain = resolve_settings(&args(&[]), &ServeSettings::default()).unwrap();
        assert!(!plain.sim);
        assert_eq!(plain.policy, "expert");
        assert_eq!(plain.condition, "id");
    }

    #[test]
    fn contradictions_and_missing_robot_parts_are_errors() {
        let file = ServeSettings {
            sim: Some(true),
            ..ServeSettings::default()
        };
        let error = resolve_settings(
            &args(&["--robot", "10.0.0.2", "--camera", "x", "--calibration", "c"]),
            &file,
        )
        .unwrap_err();
        assert!(error.to_string().contains("exclude"), "{error}");
        let error = resolve_settings(&args(&["--robot", "10.0.0.2"]), &ServeSettings::default())
            .unwrap_err();
        assert!(error.to_string().contains("--camera"), "{error}");
    }

    #[test]
    fn the_robot_needs_its_deadman_named_and_software_only_explicitly() {
        let robot = robot_flags(&["--data-dir", "/var/lib/surgmoe"]);
        let error = resolve_settings(&args(&robot), &ServeSettings::default()).unwrap_err();
        assert!(error.to_string().contains("--deadman"), "{error}");
        for (flag, kind) in [
            ("software", DeadmanKind::Software),
            ("enabling-device", DeadmanKind::EnablingDevice),
        ] {
            let resolved = resolve_settings(
                &args(&[&robot[..], &["--deadman", flag]].concat()),
                &ServeSettings::default(),
            )
            .unwrap();
            assert_eq!(resolved.deadman, kind);
        }
        // The config says it as `deadman = "software"` in [serve].
        let file: ServeSettings = toml::from_str("deadman = \"software\"").unwrap();
        assert_eq!(
            resolve_settings(&args(&robot), &file).unwrap().deadman,
            DeadmanKind::Software
        );
        assert!(toml::from_str::<ServeSettings>("deadman = \"pedal\"").is_err());
        // The phantom has no safety inputs.
        let error = resolve_settings(
            &args(&["--sim", "--deadman", "enabling-device"]),
            &ServeSettings::default(),
        )
        .unwrap_err();
        assert!(error.to_string().contains("--robot"), "{error}");
        assert_eq!(
            resolve_settings(&args(&["--sim"]), &ServeSettings::default())
                .unwrap()
                .deadman,
            DeadmanKind::Software
        );
    }

    #[test]
    fn the_robot_off_loopback_needs_tls_unless_plain_http_is_said() {
        let robot = robot_flags(&[
            "--deadman",
            "enabling-device",
            "--data-dir",
            "/var/lib/surgmoe",
            "--bind",
            "0.0.0.0:8443",
        ]);
        let error = resolve_settings(&args(&robot), &ServeSettings::default()).unwrap_err();
        assert!(error.to_string().contains("--tls-cert"), "{error}");
        let tls = [&robot[..], &["--tls-cert", "c.pem", "--tls-key", "k.pem"]].concat();
        assert!(resolve_settings(&args(&tls), &ServeSettings::default()).is_ok());
        let plain = [&robot[..], &["--plain-http"]].concat();
        assert!(
            resolve_settings(&args(&plain), &ServeSettings::default())
                .unwrap()
                .plain_http
        );
        let file: ServeSettings = toml::from_str("plain_http = true").unwrap();
        assert!(resolve_settings(&args(&robot), &file).is_ok());
        // The phantom may serve anywhere in the clear (no patient, no arm).
        assert!(
            resolve_settings(
                &args(&["--sim", "--bind", "0.0.0.0:8080"]),
                &ServeSettings::default()
            )
            .is_ok()
        );
    }

    #[test]
    fn the_robots_loop_runs_at_real_time_priority_unless_said_otherwise() {
        let robot = robot_flags(&[
            "--deadman",
            "enabling-device",
            "--data-dir",
            "/var/lib/surgmoe",
        ]);
        let resolved = |flags: &[&str], file: &ServeSettings| {
            resolve_settings(&args(flags), file).unwrap().realtime
        };
        assert!(resolved(&robot, &ServeSettings::default()));
        assert!(!resolved(
            &[&robot[..], &["--realtime", "off"]].concat(),
            &ServeSettings::default()
        ));
        assert!(!resolved(&["--sim"], &ServeSettings::default()));
        assert!(resolved(
            &["--sim", "--realtime", "on"],
            &ServeSettings::default()
        ));
        let file: ServeSettings = toml::from_str("realtime = false").unwrap();
        assert!(!resolved(&robot, &file));
        assert!(
            live_options(&resolve_settings(&args(&robot), &ServeSettings::default()).unwrap())
                .realtime
        );
    }

    #[test]
    fn the_robot_needs_the_audit_log() {
        let error = resolve_settings(
            &args(&robot_flags(&["--deadman", "enabling-device"])),
            &ServeSettings::default(),
        )
        .unwrap_err();
        assert!(error.to_string().contains("--data-dir"), "{error}");
    }

    #[test]
    fn the_robots_tissue_limit_is_capped_unless_overridden() {
        let robot = robot_flags(&[
            "--deadman",
            "enabling-device",
            "--data-dir",
            "/var/lib/surgmoe",
        ]);
        let ok = resolve_settings(
            &args(&[&robot[..], &["--max-tool-force-n", "5"]].concat()),
            &ServeSettings::default(),
        );
        assert!(ok.is_ok(), "{ok:?}");
        let error = resolve_settings(
            &args(&[&robot[..], &["--max-tool-force-n", "5.5"]].concat()),
            &ServeSettings::default(),
        )
        .unwrap_err();
        assert!(error.to_string().contains("ceiling"), "{error}");
        let overridden = resolve_settings(
            &args(
                &[
                    &robot[..],
                    &["--max-tool-force-n", "8", "--tool-force-above-ceiling"],
                ]
                .concat(),
            ),
            &ServeSettings::default(),
        )
        .unwrap();
        assert_eq!(live_options(&overridden).supervisor.max_tool_force_n, 8.0);
        // The phantom is not capped (its grasp force is simulated).
        assert!(
            resolve_settings(
                &args(&["--sim", "--max-tool-force-n", "8"]),
                &ServeSettings::default()
            )
            .is_ok()
        );
    }

    #[test]
    fn the_phantom_is_filmed_with_its_own_arm_unless_the_ur5e_path_is_asked_for() {
        let resolve = |flags: &[&str]| resolve_settings(&args(flags), &ServeSettings::default());
        assert!(!resolve(&["--sim"]).unwrap().sim_ur5e);
        assert!(
            !resolve(&["--sim", "--sim-rig", "phantom"])
                .unwrap()
                .sim_ur5e
        );
        assert!(resolve(&["--sim", "--sim-rig", "ur5e"]).unwrap().sim_ur5e);
        let error = resolve(&["--sim", "--sim-rig", "kuka"])
            .unwrap_err()
            .to_string();
        assert!(error.contains("phantom or ur5e"), "{error}");
        let error = resolve(&["--sim", "--sim-rig", "ur5e", "--sim-safety-force-n", "2"])
            .unwrap_err()
            .to_string();
        assert!(error.contains("--sim-safety-force-n"), "{error}");
    }

    #[test]
    fn recording_the_display_view_needs_a_recording_and_a_display_view() {
        let resolve = |flags: &[&str]| resolve_settings(&args(flags), &ServeSettings::default());
        assert!(
            resolve(&["--sim", "--record-dir", "r", "--record-display"])
                .unwrap()
                .record_display
        );
        for flags in [
            &["--sim", "--record-display"][..],
            &[
                "--sim",
                "--record-dir",
                "r",
                "--record-display",
                "--display-size",
                "off",
            ],
        ] {
            let error = resolve(flags).unwrap_err().to_string();
            assert!(error.contains("--record-display"), "{flags:?}: {error}");
        }
        assert!(
            !resolve(&["--sim", "--record-dir", "r"])
                .unwrap()
                .record_display
        );
    }

    #[test]
    fn h264_is_offered_unless_the_flag_or_the_config_turns_it_off() {
        let resolved = |flags: &[&str], file: &ServeSettings| {
            resolve_settings(&args(flags), file).unwrap().stream_h264
        };
        assert!(resolved(&["--sim"], &ServeSettings::default()));
        assert!(!resolved(
            &["--sim", "--stream-h264", "off"],
            &ServeSettings::default()
        ));
        let off = ServeSettings {
            stream_h264: Some(false),
            ..ServeSettings::default()
        };
        assert!(!resolved(&["--sim"], &off));
        assert!(
            resolved(&["--sim", "--stream-h264", "on"], &off),
            "the flag wins"
        );
    }

    #[test]
    fn the_display_view_runs_at_15_fps_unless_set_within_the_loops_30() {
        let default = resolve_settings(&args(&["--sim"]), &ServeSettings::default()).unwrap();
        assert_eq!(default.display_fps, 15);
        let full = resolve_settings(
            &args(&["--sim", "--display-fps", "30"]),
            &ServeSettings::default(),
        )
        .unwrap();
        assert_eq!(full.display_fps, 30);
        for bad in ["0", "31"] {
            let error = resolve_settings(
                &args(&["--sim", "--display-fps", bad]),
                &ServeSettings::default(),
            )
            .unwrap_err();
            assert!(error.to_string().contains("1 to 30"), "{bad}: {error}");
        }
    }

    #[test]
    fn the_default_display_view_takes_the_policys_aspect() {
        assert_eq!(in_aspect_of((320, 240), (128, 96)), (320, 240));
        assert_eq!(in_aspect_of((320, 240), (96, 64)), (360, 240));
        assert_eq!(in_aspect_of((320, 240), (64, 64)), (240, 240));
        let given = resolve_settings(
            &args(&["--sim", "--display-size", "640x480"]),
            &ServeSettings::default(),
        )
        .unwrap();
        assert!(given.display_size_given);
        let default = resolve_settings(&args(&["--sim"]), &ServeSettings::default()).unwrap();
        assert!(!default.display_size_given);
    }

    #[test]
    fn the_display_view_is_320x240_unless_sized_or_off() {
        let default = resolve_settings(&args(&["--sim"]), &ServeSettings::default()).unwrap();
        assert_eq!(default.display_size, Some((320, 240)));
        let off = resolve_settings(
            &args(&["--sim", "--display-size", "off"]),
            &ServeSettings::default(),
        )
        .unwrap();
        assert_eq!(off.display_size, None);
        let sized = resolve_settings(
            &args(&["--sim", "--display-size", "640x480"]),
            &ServeSettings::default(),
        )
        .unwrap();
        assert_eq!(sized.display_size, Some((640, 480)));
        let error = resolve_settings(
            &args(&["--sim", "--display-size", "big"]),
            &ServeSettings::default(),
        )
        .unwrap_err();
        assert!(
            format!("{error:#}").contains("WIDTHxHEIGHT or off"),
            "{error:#}"
        );
    }

    #[test]
    fn the_phantom_arms_safety_force_limit_is_for_the_phantom_and_positive() {
        let resolved = resolve_settings(
            &args(&["--sim", "--sim-safety-force-n", "0.5"]),
            &ServeSettings::default(),
        )
        .unwrap();
        assert_eq!(resolved.sim_safety_force_n, Some(0.5));
        let off = resolve_settings(&args(&["--sim"]), &ServeSettings::default()).unwrap();
        assert_eq!(off.sim_safety_force_n, None);
        let error = resolve_settings(
            &args(&["--sim-safety-force-n", "0.5"]),
            &ServeSettings::default(),
        )
        .unwrap_err();
        assert!(error.to_string().contains("needs --sim"), "{error}");
        for bad in ["0", "-1", "NaN", "inf"] {
            let flag = format!("--sim-safety-force-n={bad}");
            let error =
                resolve_settings(&args(&["--sim", flag.as_str()]), &ServeSettings::default())
                    .unwrap_err();
            assert!(error.to_string().contains("positive"), "{bad}: {error}");
        }
    }

    #[test]
    fn the_tissue_tension_limit_reaches_the_supervisor() {
        let resolved = resolve_settings(
            &args(&["--max-tool-force-n", "1.5"]),
            &ServeSettings::default(),
        )
        .unwrap();
        assert_eq!(live_options(&resolved).supervisor.max_tool_force_n, 1.5);
        let default = resolve_settings(&args(&[]), &ServeSettings::default()).unwrap();
        assert_eq!(
            live_options(&default).supervisor.max_tool_force_n,
            SupervisorConfig::default().max_tool_force_n
        );
        for bad in ["0", "-2.0", "NaN"] {
            assert!(
                resolve_settings(
                    &args(&[&format!("--max-tool-force-n={bad}")]),
                    &ServeSettings::default()
                )
                .is_err(),
                "{bad}"
            );
        }
    }

    #[test]
    fn stall_limits_reach_the_supervisor_and_only_the_phantom_may_relax_them() {
        let sim = ServeSettings {
            sim: Some(true),
            ..ServeSettings::default()
        };
        let relaxed = resolve_settings(
            &args(&["--camera-stall-ms", "1000", "--inference-stall-ms", "2000"]),
            &sim,
        )
        .unwrap();
        let supervisor = live_options(&relaxed).supervisor;
        assert_eq!(supervisor.camera_stall_ms, 1000);
        assert_eq!(supervisor.inference_stall_ms, 2000);
        let default = live_options(&resolve_settings(&args(&[]), &sim).unwrap()).supervisor;
        assert_eq!(
            default.camera_stall_ms,
            SupervisorConfig::default().camera_stall_ms
        );
        assert_eq!(
            default.inference_stall_ms,
            SupervisorConfig::default().inference_stall_ms
        );
        // Tightening is allowed on the arm; relaxing is not.
        let robot = robot_flags(&["--deadman", "software", "--data-dir", "/var/lib/surgmoe"]);
        let tight = [&robot[..], &["--camera-stall-ms", "100"]].concat();
        let tight = resolve_settings(&args(&tight), &ServeSettings::default()).unwrap();
        assert_eq!(live_options(&tight).supervisor.camera_stall_ms, 100);
        for flag in ["--camera-stall-ms=251", "--inference-stall-ms=501"] {
            let error = resolve_settings(
                &args(&[&robot[..], &[flag]].concat()),
                &ServeSettings::default(),
            )
            .unwrap_err();
            assert!(error.to_string().contains("--sim"), "{flag}: {error}");
        }
        for flag in [
            "--camera-stall-ms=49",
            "--camera-stall-ms=1001",
            "--inference-stall-ms=99",
            "--inference-stall-ms=2001",
        ] {
            assert!(resolve_settings(&args(&[flag]), &sim).is_err(), "{flag}");
        }
        // The config's [serve] table sets them too, and is checked the same way.
        let file = ServeSettings {
            camera_stall_ms: Some(600),
            ..ServeSettings::default()
        };
        assert!(resolve_settings(&args(&[]), &file).is_err());
        let file = ServeSettings {
            sim: Some(true),
            ..file
        };
        assert_eq!(
            resolve_settings(&args(&[]), &file).unwrap().camera_stall_ms,
            600
        );
    }
}
