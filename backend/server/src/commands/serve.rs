//! `surgmoe serve`: the console, the REST API and the WebSockets, with the live loop on the
//! phantom (`--sim`) or on a UR5e (`--robot`), or on nothing (the console only).

use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::Context as _;
use surgmoe_robot::rtde_arm::RtdeArm;
use surgmoe_robot::urscript::ServoParameters;
use surgmoe_runtime::capture::{GstCamera, StereoLayout};
use surgmoe_runtime::live::{LiveOptions, LiveRuntime};
use surgmoe_runtime::phantom::{LiveEpisodes, PhantomRig};
use surgmoe_runtime::rig::Rig;
use surgmoe_runtime::ur5e::{Calibration, Ur5eRig};
use surgmoe_server::hub::LiveSetup;
use surgmoe_server::serve::Live;
use surgmoe_server::{ServeOptions, Server};
use surgmoe_shared::rest::StereoSourceKind;
use surgmoe_sim::render::Renderer;
use surgmoe_sim::scene::Condition;

use crate::commands::rig::{policy_for, resolve};

#[derive(Debug, clap::Args)]
pub(crate) struct ServeArgs {
    /// Address to listen on; port 0 picks a free port (the URL is printed).
    #[arg(long, default_value = "127.0.0.1:8080")]
    pub(crate) bind: SocketAddr,
    /// Directory with index.html and the built console (static/pkg).
    #[arg(long, default_value = "static", env = "SURGMOE_STATIC_DIR")]
    pub(crate) static_dir: PathBuf,
    /// The server's TOML config (users and token hashes; `surgmoe users add` writes it).
    #[arg(long, env = "SURGMOE_CONFIG")]
    pub(crate) config: Option<PathBuf>,
    /// Where the audit log (audit.sqlite) and recordings are kept; nothing is kept without it.
    #[arg(long, env = "SURGMOE_DATA_DIR")]
    pub(crate) data_dir: Option<PathBuf>,
    /// Run the live loop on the simulated phantom.
    #[arg(long, conflicts_with = "robot")]
    pub(crate) sim: bool,
    /// The policy: a checkpoint directory (`…/pretrained_model`), `expert` (the phantom's
    /// scripted expert; --sim only) or `preset:NAME` (random weights, for timing).
    #[arg(long, default_value = "expert")]
    pub(crate) policy: String,
    /// The phantom's evaluation condition (id, novel-grasp, low-light, occlusion, camera-angle,
    /// ex-vivo, unseen-viewpoint); roll-out n plays its trial n − 1.
    #[arg(long, default_value = "id")]
    pub(crate) condition: String,
    #[arg(long, default_value_t = 0)]
    pub(crate) seed: u64,
    /// Per-eye size of the phantom's rendered view when the policy does not fix it (the expert).
    #[arg(long, default_value = "256x192")]
    pub(crate) view_size: String,
    /// Run the live loop on a UR5e: its controller, HOST or HOST:PORT (RTDE, default 30004).
    #[arg(long, requires_all = ["camera", "calibration"])]
    pub(crate) robot: Option<String>,
    /// Port of the controller's secondary interface (the servo program is sent there).
    #[arg(long, default_value_t = 30002)]
    pub(crate) secondary_port: u16,
    /// The stereo capture's GStreamer source (side by side), or the left eye's with --camera-right.
    #[arg(long)]
    pub(crate) camera: Option<String>,
    #[arg(long)]
    pub(crate) camera_right: Option<String>,
    /// The calibration directory (trocar.json, hand_eye.json; `surgmoe calibrate` writes them).
    #[arg(long)]
    pub(crate) calibration: Option<PathBuf>,
}

pub(crate) fn serve(args: &ServeArgs) -> anyhow::Result<()> {
    let tokio = tokio::runtime::Runtime::new().context("cannot start the async runtime")?;
    let live = if args.sim {
        Some(phantom_live(args)?)
    } else if let Some(robot) = &args.robot {
        Some(robot_live(args, robot, &tokio)?)
    } else {
        None
    };
    let options = ServeOptions {
        bind: args.bind,
        static_dir: args.static_dir.clone(),
        config: args.config.clone(),
        data_dir: args.data_dir.clone(),
    };
    tokio.block_on(async move {
        let described = live
            .as_ref()
            .map(|l| (l.setup.source, l.setup.policy.clone()));
        let server = Server::bind(&options, live).await?;
        let addr = server.local_addr()?;
        // One line on stdout that scripts and tests read to find the console.
        println!("surgmoe console: http://{addr}/");
        match described {
            Some((source, policy)) => {
                tracing::info!(%addr, ?source, %policy, "serving with the live loop");
            }
            None => tracing::info!(%addr, "serving the console only (no --sim or --robot)"),
        }
        server.run(crate::shutdown_signal()).await?;
        tracing::info!("stopped");
        anyhow::Ok(())
    })
}

fn phantom_live(args: &ServeArgs) -> anyhow::Result<Live> {
    let stage = policy_for(&args.policy)?;
    let condition: Condition = args.condition.parse()?;
    let (width, height) = match stage.image_size() {
        Some(size) => size,
        None => crate::commands::models::parse_resolution(&args.view_size)?,
    };
    let renderer = Renderer::new(width, height).context("cannot start the phantom's renderer")?;
    let rig = PhantomRig::live(
        LiveEpisodes {
            condition,
            seed: args.seed,
        },
        Some(renderer),
        stage.kind() == "expert",
    )?;
    let left_eye = rig.left_eye();
    let policy = stage.name().to_owned();
    let runtime = LiveRuntime::start(Box::new(rig), stage, &LiveOptions::default())?;
    Ok(Live {
        runtime,
        setup: LiveSetup {
            source: StereoSourceKind::Sim,
            policy,
            left_eye,
        },
    })
}

fn robot_live(
    args: &ServeArgs,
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
    let rtde = resolve(robot, surgmoe_robot::RTDE_PORT)?;
    let secondary = SocketAddr::new(rtde.ip(), args.secondary_port);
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
    let layout = StereoLayout::from_args(camera, args.camera_right.as_deref());
    let camera = GstCamera::open(&layout, width, height)?;
    let rig = Ur5eRig::new(arm, &calibration, Box::new(camera))?;
    let policy = stage.name().to_owned();
    let runtime = LiveRuntime::start(Box::new(rig), stage, &LiveOptions::default())?;
    Ok(Live {
        runtime,
        setup: LiveSetup {
            source: StereoSourceKind::Capture,
            policy,
            left_eye: None,
        },
    })
}
