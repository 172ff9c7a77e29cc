//! `surgmoe eval`, `surgmoe eval merge`, `surgmoe eval compare`: the evaluation protocol
//! (`surgmoe_runtime::eval`) on the command line.

use std::io::IsTerminal as _;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context as _;
use indicatif::{ProgressBar, ProgressStyle};
use surgmoe_runtime::eval::{
    EvalOptions, Shard, Summary, compare as compare_runs, merge as merge_runs, parse_gates,
    run_eval,
};
use surgmoe_runtime::policy::{PolicySource, checkpoint_exists};
use surgmoe_runtime::supervisor::SupervisorConfig;
use surgmoe_sim::scene::Condition;

#[derive(Debug, clap::Args)]
#[command(args_conflicts_with_subcommands = true, subcommand_negates_reqs = true)]
pub(crate) struct EvalArgs {
    #[command(subcommand)]
    pub(crate) command: Option<EvalCommand>,
    #[command(flatten)]
    pub(crate) run: EvalRunArgs,
}

#[derive(Debug, clap::Args)]
pub(crate) struct EvalRunArgs {
    /// A checkpoint directory (MoE-ACT or ACT), or `expert` for the phantom's scripted expert.
    #[arg(long, required = true)]
    pub(crate) policy: Option<String>,
    /// id, novel-grasp, low-light, occlusion, camera-angle, ex-vivo, unseen-viewpoint.
    #[arg(long, default_value = "id")]
    pub(crate) condition: String,
    #[arg(long, default_value_t = 20)]
    pub(crate) trials: usize,
    #[arg(long, default_value_t = 7)]
    pub(crate) seed: u64,
    /// Output directory: run.json, trials.jsonl (appended per trial), summary.json, summary.md.
    #[arg(long, required = true)]
    pub(crate) out: Option<PathBuf>,
    /// Run only trials t with t mod n == i (combine the shards with `surgmoe eval merge`).
    #[arg(long, default_value = "0/1")]
    pub(crate) shard: String,
    /// Trials run in parallel (each with its own renderer and model).
    #[arg(long, default_value_t = 1)]
    pub(crate) jobs: usize,
    /// Phases whose entry needs approval (comma-separated keys, or none).
    #[arg(long, default_value = "retract")]
    pub(crate) approval_phases: String,
}

#[derive(Debug, clap::Subcommand)]
pub(crate) enum EvalCommand {
    /// Combine shard (or partial) directories into one summary, identical to one run's.
    Merge {
        #[arg(required = true)]
        dirs: Vec<PathBuf>,
        #[arg(long)]
        out: PathBuf,
    },
    /// Compare two evaluations: Fisher's exact and McNemar's paired p-values per sub-task.
    Compare {
        a: PathBuf,
        b: PathBuf,
        /// Also print the comparison as JSON.
        #[arg(long)]
        json: bool,
    },
}

pub(crate) fn eval(args: EvalArgs) -> anyhow::Result<()> {
    match args.command {
        Some(EvalCommand::Merge { dirs, out }) => merge(&dirs, &out),
        Some(EvalCommand::Compare { a, b, json }) => compare(&a, &b, json),
        None => run(&args.run),
    }
}

fn run(args: &EvalRunArgs) -> anyhow::Result<()> {
    let (Some(policy), Some(out)) = (&args.policy, &args.out) else {
        anyhow::bail!("surgmoe eval needs --policy and --out");
    };
    let policy = PolicySource::parse(policy);
    if let PolicySource::Checkpoint(dir) = &policy {
        anyhow::ensure!(
            checkpoint_exists(dir),
            "{} is not a checkpoint directory (config.json and model.safetensors); use a checkpoint or `expert`",
            dir.display()
        );
    }
    let condition: Condition = args.condition.parse()?;
    let supervisor = SupervisorConfig {
        approval_phases: parse_gates(&args.approval_phases).map_err(anyhow::Error::msg)?,
        ..SupervisorConfig::default()
    };
    let options = EvalOptions {
        policy,
        condition,
        trials: args.trials,
        seed: args.seed,
        out: out.clone(),
        shard: Shard::parse(&args.shard)?,
        jobs: args.jobs.max(1),
        supervisor,
    };
    let bar = std::io::stderr().is_terminal().then(|| {
        let bar = ProgressBar::new(0);
        bar.set_style(
            ProgressStyle::with_template(
                "{elapsed_precise} [{bar:30}] {pos}/{len} trials, eta {eta} {msg}",
            )
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("#>."),
        );
        bar
    });
    let started = Instant::now();
    let (summary, ran) = run_eval(&options, |p| {
        let line = format!(
            "trial {}: {} ({}, {:.1} s, {:.0} Hz)",
            p.last.trial,
            if p.last.success.end_to_end {
                "success"
            } else {
                "failure"
            },
            p.last.end_cause,
            p.last.duration_s,
            p.last.inference_hz
        );
        match &bar {
            Some(bar) => {
                bar.set_length(p.total as u64);
                bar.set_position(p.done as u64);
                bar.set_message(line);
            }
            None => eprintln!("{}/{} {line}", p.done, p.total),
        }
    })
    .with_context(|| format!("evaluation into {} failed", out.display()))?;
    if let Some(bar) = bar {
        bar.finish_and_clear();
    }
    let elapsed = started.elapsed().as_secs_f64();
    print!("{}", summary.markdown());
    if ran > 0 {
        println!(
            "\n{ran} trials in {elapsed:.1} s: {:.1} episodes/min with --jobs {}",
            ran as f64 * 60.0 / elapsed,
            options.jobs
        );
    }
    Ok(())
}

fn merge(dirs: &[PathBuf], out: &Path) -> anyhow::Result<()> {
    let summary: Summary = merge_runs(dirs, out)?;
    print!("{}", summary.markdown());
    Ok(())
}

fn compare(a: &Path, b: &Path, json: bool) -> anyhow::Result<()> {
    let rows = compare_runs(a, b)?;
    println!("A = {}\nB = {}\n", a.display(), b.display());
    println!(
        "| sub-task | A | B | Fisher p | paired | only A | only B | McNemar p |\n|---|---:|---:|---:|---:|---:|---:|---:|"
    );
    for r in &rows {
        println!(
            "| {} | {}/{} | {}/{} | {:.4} | {} | {} | {} | {} |",
            r.subtask,
            r.a_successes,
            r.a_trials,
            r.b_successes,
            r.b_trials,
            r.fisher_p,
            r.paired,
            r.a_only,
            r.b_only,
            r.mcnemar_p.map_or("–".to_owned(), |p| format!("{p:.4}"))
        );
    }
    if json {
        println!("{}", serde_json::to_string_pretty(&rows)?);
    }
    Ok(())
}
