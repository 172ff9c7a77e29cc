//! `surgmoe`: the command line of the surgmoe system.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context as _;
use clap::{Parser, Subcommand};
use surgmoe_robot::ursim::UrSimConfig;

mod commands;

#[derive(Debug, Parser)]
#[command(
    name = "surgmoe",
    version,
    about = "Autonomous bowel grasping and retraction with MoE-ACT"
)]
struct Cli {
    /// Log lines on stderr: `text` for people, `json` (one object per line) for log collectors.
    #[arg(
        long,
        global = true,
        value_enum,
        default_value = "text",
        env = "SURGMOE_LOG_FORMAT"
    )]
    log_format: LogFormat,
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum LogFormat {
    Text,
    Json,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Serve the OR console, the REST API and the WebSockets, with the live loop on the phantom
    /// (--sim) or a UR5e (--robot).
    Serve(Box<commands::serve::ServeArgs>),
    /// Read the audit log, or (`surgmoe audit verify`) check its hash chain.
    Audit {
        #[command(subcommand)]
        check: Option<commands::audit::AuditCheck>,
        /// The server's data directory (its audit.sqlite), or the log file itself.
        #[arg(long, env = "SURGMOE_DATA_DIR", global = true)]
        data_dir: Option<PathBuf>,
        /// Only this roll-out's entries.
        #[arg(long)]
        rollout: Option<String>,
        /// Only entries at or after this time: Unix milliseconds, or RFC 3339-like
        /// `YYYY-MM-DDTHH:MM:SS` (UTC).
        #[arg(long)]
        since: Option<String>,
    },
    /// Users and their tokens in the server's config file.
    Users {
        #[command(subcommand)]
        command: UsersCommand,
    },
    /// Run the UR controller emulator (RTDE on port 30004 by default) until Ctrl-C.
    Ursim {
        /// Address of the RTDE server.
        #[arg(long, default_value = "127.0.0.1:30004")]
        bind: SocketAddr,
        /// Address of the secondary interface that accepts the servo program.
        #[arg(long, default_value = "127.0.0.1:30002")]
        secondary_bind: SocketAddr,
        /// Address of the dashboard server.
        #[arg(long, default_value = "127.0.0.1:29999")]
        dashboard_bind: SocketAddr,
        /// Write the calibration directory that matches the emulated arm's start pose here
        /// (trocar.json, hand_eye.json, setup.json), for `rig check` and `serve --robot`.
        #[arg(long)]
        calibration_out: Option<PathBuf>,
    },
    /// Calibrate the set-up from recordings (JSON in, JSON report on stdout).
    Calibrate {
        #[command(subcommand)]
        target: CalibrationTarget,
    },
    /// Inspect and create MoE-ACT / ACT checkpoints.
    Models {
        #[command(subcommand)]
        command: ModelsCommand,
    },
    /// Predict one action chunk from a stereo pair; prints the prediction as JSON.
    Infer {
        /// Checkpoint directory (config.json, model.safetensors, normaliser stats).
        #[arg(long)]
        checkpoint: PathBuf,
        /// Left-eye image (PNG or JPEG) at the model's input size.
        #[arg(long)]
        left: PathBuf,
        /// Right-eye image.
        #[arg(long)]
        right: PathBuf,
    },
    /// Train MoE-ACT (or the ACT baseline with --act) on a LeRobotDataset v3.0 directory.
    Train(TrainArgs),
    /// The small phase classifier that runs in the review page.
    Phasenet {
        #[command(subcommand)]
        command: PhasenetCommand,
    },
    /// LeRobotDataset v3.0 directories.
    Dataset {
        #[command(subcommand)]
        command: DatasetCommand,
    },
    /// Benchmarks that print measured numbers.
    Bench {
        #[command(subcommand)]
        command: BenchCommand,
    },
    /// Generate expert demonstrations in the phantom as a LeRobotDataset v3.0 directory
    /// (resumable: run the same command again after an interruption).
    Generate {
        #[arg(long)]
        episodes: usize,
        /// fixed (the paper's 120-episode set) or random (camera pose randomised, 50 episodes).
        #[arg(long, default_value = "fixed")]
        viewpoint: String,
        #[arg(long)]
        out: PathBuf,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Per-eye image size, WxH.
        #[arg(long, default_value = "128x96")]
        resolution: String,
        /// Write the expert's own phases instead of the automatic labeller's.
        #[arg(long)]
        truth_labels: bool,
    },
    /// Evaluate a policy in the phantom with the paper's protocol (headless closed loop);
    /// `eval merge` combines shards, `eval compare` tests two runs against each other.
    Eval(commands::eval::EvalArgs),
    /// AblationCAM saliency overlays (the paper's fig. 9) for frames of an episode.
    Saliency(commands::saliency::SaliencyArgs),
    /// Figures from training runs and evaluations: `plot training`, `plot scaling`, `plot gate`.
    Plot {
        #[command(subcommand)]
        command: commands::plot::PlotCommand,
    },
    /// The UR5e rig: `rig check` is the pre-flight (connection, servo program, calibration
    /// against the start pose, camera frames), without motion.
    Rig {
        #[command(subcommand)]
        command: RigCommand,
    },
    /// The simulated phantom: look at it, benchmark it, evaluate the scripted expert.
    Sim {
        #[command(subcommand)]
        command: SimCommand,
    },
}

#[derive(Debug, Subcommand)]
enum UsersCommand {
    /// Add a user; prints its token once (only a hash is stored).
    Add {
        name: String,
        /// operator, supervisor or viewer.
        #[arg(long)]
        role: String,
        #[arg(long)]
        config: PathBuf,
        /// Days the token works; then the server refuses it (`token_expired`).
        #[arg(long, default_value_t = surgmoe_server::users::DEFAULT_TOKEN_LIFETIME_DAYS)]
        lifetime_days: u64,
    },
    /// List the users and their roles.
    List {
        #[arg(long)]
        config: PathBuf,
    },
    /// Remove a user: a running server reloads its config and refuses the token within a
    /// second (and closes the user's open connections).
    Remove {
        name: String,
        #[arg(long)]
        config: PathBuf,
    },
}

#[derive(Debug, Subcommand)]
enum RigCommand {
    /// Connect, check the set-up and the camera, hold the arm; prints a JSON report.
    Check(commands::rig::RigCheckArgs),
}

#[derive(Debug, Subcommand)]
enum SimCommand {
    /// Render one stereo frame (left | right side by side) of a condition's first trial.
    Render {
        /// id, novel-grasp, low-light, occlusion, camera-angle, ex-vivo, unseen-viewpoint.
        #[arg(long, default_value = "id")]
        condition: String,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Control frame to render (the expert runs up to it).
        #[arg(long, default_value_t = 150)]
        frame: usize,
        #[arg(long, default_value = "320x240")]
        resolution: String,
        #[arg(long)]
        out: PathBuf,
    },
    /// Physics steps per second and rendered stereo frames per second (with physics).
    Bench {
        #[arg(long, default_value = "128x96")]
        resolution: String,
        #[arg(long, default_value_t = 600)]
        frames: usize,
    },
    /// Success of the scripted expert per sub-task under the evaluation protocol.
    Expert {
        /// A condition name, or all.
        #[arg(long, default_value = "all")]
        condition: String,
        #[arg(long, default_value_t = 100)]
        episodes: usize,
        #[arg(long, default_value_t = 7)]
        seed: u64,
        /// Also write the reports as JSON.
        #[arg(long)]
        json: Option<PathBuf>,
    },
}

#[derive(Debug, Subcommand)]
enum ModelsCommand {
    /// Print the parameter count per block and in total.
    Info {
        /// paper, small or tiny.
        #[arg(long, default_value = "paper")]
        preset: String,
        /// The ACT baseline instead of ACT + MoE.
        #[arg(long)]
        act: bool,
    },
    /// Write a randomly initialised checkpoint (LeRobot's init: Xavier inside the transformer).
    Init {
        #[arg(long, default_value = "small")]
        preset: String,
        #[arg(long)]
        act: bool,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Std of the action normaliser, metres per step (1 = identity). A small value makes
        /// the random weights move the arm by millimetres, as loop tests and benches want.
        #[arg(long, default_value_t = 1.0)]
        action_std: f32,
        #[arg(long)]
        out: PathBuf,
    },
    /// Copy a checkpoint with its weights stored as f16 (half the size, for shipping; loading
    /// converts back to f32).
    Half {
        #[arg(long)]
        checkpoint: PathBuf,
        #[arg(long)]
        out: PathBuf,
    },
    /// Write an ACT checkpoint as LeRobot's `ACTPolicy.from_pretrained` reads one (its
    /// config.json, the head joined into one action_head of dx, dy, dz and the gripper logit).
    /// Only ACT with ResNet-18's widths (the paper preset) can be built by LeRobot.
    ExportLerobot {
        #[arg(long)]
        checkpoint: PathBuf,
        #[arg(long)]
        out: PathBuf,
    },
}

#[derive(Debug, clap::Args)]
pub(crate) struct TrainArgs {
    #[arg(long, default_value = "small")]
    pub(crate) preset: String,
    #[arg(long)]
    pub(crate) act: bool,
    /// A LeRobot dataset; repeat to train on several as one (e.g. the fixed- and the
    /// random-viewpoint sets).
    #[arg(long, required = true)]
    pub(crate) dataset: Vec<PathBuf>,
    #[arg(long)]
    pub(crate) out: PathBuf,
    #[arg(long, default_value_t = 2000)]
    pub(crate) steps: usize,
    #[arg(long, default_value_t = 8)]
    pub(crate) batch: usize,
    #[arg(long, default_value_t = 1e-4)]
    pub(crate) lr: f64,
    #[arg(long, default_value_t = 1e-4)]
    pub(crate) lr_backbone: f64,
    #[arg(long, default_value_t = 1000)]
    pub(crate) seed: u64,
    /// Share of the training episodes to use (the paper's 0.25 / 0.5 / 1.0 ablation).
    #[arg(long, default_value_t = 1.0)]
    pub(crate) episodes_fraction: f64,
    #[arg(long, default_value_t = 200)]
    pub(crate) validate_every: usize,
    #[arg(long, default_value_t = 500)]
    pub(crate) checkpoint_every: usize,
    #[arg(long, default_value_t = 512)]
    pub(crate) validation_frames: usize,
    /// Continue from OUT/checkpoints/last.
    #[arg(long)]
    pub(crate) resume: bool,
    /// Loss weight α: L1 on the mixture action [default: the preset's, 1].
    #[arg(long)]
    pub(crate) alpha: Option<f64>,
    /// Loss weight γ: cross-entropy of the gate against the phase label (MoE-ACT) [default: 1].
    #[arg(long)]
    pub(crate) gamma: Option<f64>,
    /// Loss weight δ: binary cross-entropy of the gripper probability [default: 1].
    #[arg(long)]
    pub(crate) delta: Option<f64>,
    /// Loss weight β: KL of the CVAE posterior [default: 10, as LeRobot's ACT].
    #[arg(long)]
    pub(crate) beta: Option<f64>,
    /// Image augmentation of training batches: none, or photometric (brightness, colour,
    /// contrast, saturation, noise; both eyes alike). A resume must keep the run's.
    #[arg(long, default_value = "none")]
    pub(crate) augment: surgmoe_models::train::Augment,
    /// Add a learned per-eye embedding to the image tokens (the model can then use disparity;
    /// LeRobot's ACT has none). Goes into the run's config.json.
    #[arg(long)]
    pub(crate) eye_embedding: bool,
    /// Train the backbone's batch norm (batch statistics, running statistics for inference)
    /// instead of keeping it frozen. Goes into the run's config.json.
    #[arg(long)]
    pub(crate) train_batch_norm: bool,
    /// Steps per predicted action chunk [default: the preset's, 30 for small]; at most the
    /// runtime's 100. Goes into the run's config.json; a resume must keep the run's.
    #[arg(long)]
    pub(crate) chunk_size: Option<usize>,
}

#[derive(Debug, Subcommand)]
enum PhasenetCommand {
    /// Train PhaseNet on a dataset's phase labels; writes phasenet.json + phasenet.safetensors.
    Train {
        #[arg(long)]
        dataset: PathBuf,
        #[arg(long)]
        out: PathBuf,
        #[arg(long, default_value_t = 1500)]
        steps: usize,
        #[arg(long, default_value_t = 32)]
        batch: usize,
        #[arg(long, default_value_t = 1e-3)]
        lr: f64,
        #[arg(long, default_value_t = 1000)]
        seed: u64,
        #[arg(long, default_value_t = 250)]
        validate_every: usize,
    },
}

#[derive(Debug, Subcommand)]
enum DatasetCommand {
    /// Write a synthetic 2-D stand-in dataset: seconds to make, for tests and quick training checks
    /// (`surgmoe generate` writes the phantom's demonstrations).
    Synth {
        #[arg(long, default_value_t = 40)]
        episodes: usize,
        #[arg(long)]
        out: PathBuf,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Image size as WxH.
        #[arg(long, default_value = "128x96")]
        resolution: String,
    },
    /// Summarise a dataset: episodes, frames, phase counts.
    Info { dir: PathBuf },
}

#[derive(Debug, Subcommand)]
enum BenchCommand {
    /// Latency of one stereo prediction (p50 / p99, Hz) on this CPU.
    Infer {
        #[arg(long, default_value = "small")]
        preset: String,
        #[arg(long)]
        act: bool,
        /// Benchmark this checkpoint instead of a randomly initialised preset.
        #[arg(long)]
        checkpoint: Option<PathBuf>,
        #[arg(long, default_value_t = 50)]
        iterations: usize,
    },
    /// The live closed loop on the phantom: policy rate, servo jitter, missed deadlines.
    Loop {
        /// A checkpoint directory, `expert`, or `preset:NAME` (random weights, small motions).
        #[arg(long, default_value = "preset:small")]
        policy: String,
        #[arg(long, default_value_t = 60.0)]
        duration_s: f64,
        /// `phantom` (its own arm, 30 Hz) or `ur5e-phantom` (the UR5e path through an emulated
        /// controller at 500 Hz, the phantom as its camera).
        #[arg(long, default_value = "phantom")]
        rig: String,
        /// The servo and policy threads at real-time priority (`serve --realtime`).
        #[arg(long)]
        realtime: bool,
    },
    /// Many /ws/stream viewers on a live `serve --sim` (a child process): frames per second per
    /// viewer, missed servo deadlines, the server's CPU share.
    Stream {
        #[arg(long, default_value_t = 32)]
        viewers: usize,
        #[arg(long, default_value_t = 60.0)]
        duration_s: f64,
        /// A checkpoint directory, `expert`, or `preset:NAME` (random weights).
        #[arg(long, default_value = "preset:small")]
        policy: String,
        #[arg(long, default_value = "static", env = "SURGMOE_STATIC_DIR")]
        static_dir: PathBuf,
        /// Meanwhile, attack the server: this many concurrent clients send REST requests with
        /// bad tokens (a real user's name, a wrong secret) as fast as the server answers them,
        /// over loopback, for the whole run.
        #[arg(long, default_value_t = 0)]
        auth_flood: usize,
        /// The picture every viewer asks for: `jpeg` (per-eye JPEG) or `h264`.
        #[arg(long, default_value = "jpeg")]
        video: String,
        /// The H.264 viewers' bitrate cap, kbit/s (the largest rung under it is used).
        #[arg(long)]
        max_kbps: Option<u32>,
        /// The phantom's display view (`serve --display-size`); the server's default when absent.
        #[arg(long)]
        display_size: Option<String>,
    },
    /// What the durable audit log costs: entries per second back to back and the latency of
    /// single entries, with `synchronous = FULL` (the server's) and `NORMAL`. Prints JSON.
    Audit {
        /// Where the scratch log is written: the disk of the server's `--data-dir`.
        #[arg(long, default_value = ".")]
        dir: PathBuf,
        #[arg(long, default_value_t = 100_000)]
        entries: u64,
        /// Single entries, one at a time at `--rate-hz`.
        #[arg(long, default_value_t = 500)]
        singles: u64,
        #[arg(long, default_value_t = 50.0)]
        rate_hz: f64,
    },
    /// The RTDE driver against the emulator running the servo program (in-process, real
    /// sockets): packages per second received, stale packages dropped, the controller's cycles
    /// per second, while servoing a slow sweep. Prints JSON.
    Rtde {
        #[arg(long, default_value_t = 10.0)]
        seconds: f64,
    },
    /// Deadman release -> hold command at the driver, over many trials.
    Deadman {
        /// phantom, or rtde (the UR controller emulator in-process, over real sockets).
        #[arg(long, default_value = "phantom")]
        rig: String,
        #[arg(long, default_value_t = 1000)]
        trials: usize,
    },
}

#[derive(Debug, Subcommand)]
enum CalibrationTarget {
    /// Trocar point from joint configurations recorded while pivoting the instrument in the port:
    /// {"tool_length_m": 0.35, "joints": [[q1..q6], ...]}.
    Trocar {
        #[arg(long)]
        input: PathBuf,
    },
    /// Camera pose in the base frame from the tool tip triangulated by the endoscope:
    /// {"tool_length_m": 0.35, "pairs": [{"camera": [x, y, z], "joints": [q1..q6]}, ...]}.
    HandEye {
        #[arg(long)]
        input: PathBuf,
    },
}

fn main() -> ExitCode {
    // Before anything else runs: see `surgmoe_models::threads`.
    let reexec_error = surgmoe_models::threads::reexec_with_thread_count().err();
    let cli = Cli::parse();
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    let logs = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr);
    match cli.log_format {
        LogFormat::Text => logs.init(),
        LogFormat::Json => logs.json().init(),
    }
    if let Some(error) = reexec_error {
        tracing::warn!(%error, "could not re-execute with RAYON_NUM_THREADS set; products run slower");
    }
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(error) => {
            // The cause chain on one line: these are operator-facing errors, not crash reports.
            eprintln!("surgmoe: error: {error:#}");
            ExitCode::FAILURE
        }
    }
}

fn run(cli: Cli) -> anyhow::Result<()> {
    let runtime = tokio::runtime::Runtime::new().context("cannot start the async runtime")?;
    match cli.command {
        Command::Serve(args) => {
            drop(runtime);
            commands::serve::serve(&args)
        }
        Command::Audit {
            check,
            data_dir,
            rollout,
            since,
        } => {
            let data_dir = data_dir.context("--data-dir DIR (or SURGMOE_DATA_DIR) is needed")?;
            match check {
                Some(commands::audit::AuditCheck::Verify) => commands::audit::verify(&data_dir),
                None => commands::audit::audit(&data_dir, rollout, since.as_deref()),
            }
        }
        Command::Users { command } => commands::users::users(&command),
        Command::Ursim {
            bind,
            secondary_bind,
            dashboard_bind,
            calibration_out,
        } => runtime.block_on(commands::robot::ursim(
            UrSimConfig {
                rtde_bind: bind,
                secondary_bind,
                dashboard_bind,
                ..UrSimConfig::default()
            },
            calibration_out.as_deref(),
        )),
        Command::Calibrate { target } => commands::robot::calibrate(&target),
        Command::Models { command } => match command {
            ModelsCommand::Info { preset, act } => commands::models::info(&preset, act),
            ModelsCommand::Init {
                preset,
                act,
                seed,
                action_std,
                out,
            } => commands::models::init(&preset, act, seed, action_std, &out),
            ModelsCommand::Half { checkpoint, out } => {
                surgmoe_models::checkpoint::write_half(&checkpoint, &out)?;
                println!("wrote {} (f16 weights)", out.display());
                Ok(())
            }
            ModelsCommand::ExportLerobot { checkpoint, out } => {
                surgmoe_models::checkpoint::export_lerobot_act(&checkpoint, &out)?;
                println!(
                    "wrote {} (LeRobot ACT: config.json, model.safetensors, processors)",
                    out.display()
                );
                Ok(())
            }
        },
        Command::Train(args) => commands::models::train(&args),
        Command::Phasenet { command } => match command {
            PhasenetCommand::Train {
                dataset,
                out,
                steps,
                batch,
                lr,
                seed,
                validate_every,
            } => commands::models::train_phasenet(&surgmoe_models::train::PhaseNetTrainOptions {
                dataset,
                out,
                steps,
                batch,
                lr,
                seed,
                validate_every,
            }),
        },
        Command::Dataset { command } => match command {
            DatasetCommand::Synth {
                episodes,
                out,
                seed,
                resolution,
            } => commands::models::synth_dataset(episodes, &out, seed, &resolution),
            DatasetCommand::Info { dir } => commands::models::dataset_info(&dir),
        },
        Command::Infer {
            checkpoint,
            left,
            right,
        } => commands::models::infer(&checkpoint, &left, &right),
        Command::Bench { command } => match command {
            BenchCommand::Infer {
                preset,
                act,
                checkpoint,
                iterations,
            } => commands::models::bench_infer(&preset, act, checkpoint, iterations),
            BenchCommand::Loop {
                policy,
                duration_s,
                rig,
                realtime,
            } => commands::rig::bench_loop(&policy, duration_s, &rig, realtime),
            BenchCommand::Deadman { rig, trials } => commands::rig::bench_deadman(&rig, trials),
            BenchCommand::Rtde { seconds } => commands::rig::bench_rtde(seconds),
            BenchCommand::Audit {
                dir,
                entries,
                singles,
                rate_hz,
            } => commands::bench_audit::bench_audit(&dir, entries, singles, rate_hz),
            BenchCommand::Stream {
                viewers,
                duration_s,
                policy,
                static_dir,
                auth_flood,
                video,
                max_kbps,
                display_size,
            } => commands::bench_stream::bench_stream(&commands::bench_stream::StreamBench {
                viewers,
                duration_s,
                policy,
                static_dir,
                auth_flood,
                video,
                max_kbps,
                display_size,
            }),
        },
        Command::Generate {
            episodes,
            viewpoint,
            out,
            seed,
            resolution,
            truth_labels,
        } => commands::sim::generate_dataset(
            episodes,
            &viewpoint,
            &out,
            seed,
            &resolution,
            truth_labels,
        ),
        Command::Eval(args) => commands::eval::eval(args),
        Command::Plot { command } => commands::plot::plot(&command),
        Command::Saliency(args) => commands::saliency::saliency(&args),
        Command::Rig {
            command: RigCommand::Check(args),
        } => commands::rig::rig_check(&args),
        Command::Sim { command } => match command {
            SimCommand::Render {
                condition,
                seed,
                frame,
                resolution,
                out,
            } => commands::sim::render(&condition, seed, frame, &resolution, &out),
            SimCommand::Bench { resolution, frames } => commands::sim::bench(&resolution, frames),
            SimCommand::Expert {
                condition,
                episodes,
                seed,
                json,
            } => commands::sim::expert(&condition, episodes, seed, json.as_deref()),
        },
    }
}
