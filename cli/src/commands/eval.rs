//! `surgmoe eval`, `surgmoe eval merge`, `surgmoe eval compare`, `surgmoe eval record`,
//! `surgmoe eval verify`: the evaluation protocol (`surgmoe_runtime::eval`) on the command line.

use std::io::IsTerminal as _;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context as _;
use indicatif::{ProgressBar, ProgressStyle};
use surgmoe_runtime::eval::{
    EvalOptions, Shard, Summary, compare as compare_runs, holm_end_to_end, merge as merge_runs,
    parse_gates, run_eval, verify as verify_run,
};
use surgmoe_runtime::policy::{ENSEMBLE_COEFF, PolicySource, checkpoint_exists};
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
    /// Temporal ensembling coefficient c (w_i = exp(-c i), i = 0 the oldest prediction; within
    /// [-1, 1], negative favours the newest). Part of the run's identity in run.json.
    #[arg(long, default_value_t = ENSEMBLE_COEFF, allow_negative_numbers = true)]
    pub(crate) ensemble_coeff: f64,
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
    /// Rerun chosen trials (they are deterministic) and keep them as episodes of a LeRobot
    /// dataset in the server's recording format, for `/review` (`surgmoe serve --dataset DIR`)
    /// and `surgmoe saliency`. Appends to an existing dataset.
    Record {
        /// A checkpoint directory (the expert renders no images, so it cannot be recorded).
        #[arg(long)]
        policy: PathBuf,
        #[arg(long, default_value = "id")]
        condition: String,
        #[arg(long, default_value_t = 7)]
        seed: u64,
        /// Trial numbers, comma-separated (e.g. failures picked from a run's trials.jsonl).
        #[arg(long)]
        trials: String,
        #[arg(long, default_value = "retract")]
        approval_phases: String,
        /// The temporal ensembling coefficient the trials were evaluated with.
        #[arg(long, default_value_t = ENSEMBLE_COEFF, allow_negative_numbers = true)]
        ensemble_coeff: f64,
        #[arg(long)]
        out: PathBuf,
    },
    /// Rerun the first trials of recorded evaluations (they are deterministic) and report every
    /// field that is not what the run recorded; fails when any differs. The policy must be the
    /// checkpoint the run was made with (its digest in run.json).
    Verify {
        /// Evaluation directories (each with run.json and trials.jsonl).
        #[arg(required = true)]
        dirs: Vec<PathBuf>,
        /// How many of each run's first trials to rerun.
        #[arg(long, default_value_t = 2)]
        trials: usize,
        /// The checkpoint, where it is no longer at the path run.json names (one directory only).
        #[arg(long)]
        policy: Option<PathBuf>,
    },
    /// Compare two evaluations: Fisher's exact and McNemar's paired p-values per sub-task.
    /// Given several pairs (`A1 B1 A2 B2 …`, e.g. one per out-of-distribution condition), also
    /// Holm's correction of the end-to-end p-values across the pairs.
    Compare {
        /// Evaluation directories, A then B for each pair.
        #[arg(required = true, num_args = 2.., value_name = "A B")]
        runs: Vec<PathBuf>,
        /// Also print the comparison as JSON.
        #[arg(long)]
        json: bool,
    },
}

pub(crate) fn eval(args: EvalArgs) -> anyhow::Result<()> {
    match args.command {
        Some(EvalCommand::Merge { dirs, out }) => merge(&dirs, &out),
        Some(EvalCommand::Compare { runs, json }) => compare(&runs, json),
        Some(EvalCommand::Verify {
            dirs,
            trials,
            policy,
        }) => verify(&dirs, trials, policy),
        Some(EvalCommand::Record {
            policy,
            condition,
            seed,
            trials,
            approval_phases,
            ensemble_coeff,
            out,
        }) => record(
            &policy,
            &condition,
            seed,
            &trials,
            &approval_phases,
            ensemble_coeff,
            &out,
        ),
        None => run(&args.run),
    }
}

fn verify(dirs: &[PathBuf], trials: usize, policy: Option<PathBuf>) -> anyhow::Result<()> {
    anyhow::ensure!(
        policy.is_none() || dirs.len() == 1,
        "--policy replaces one run's checkpoint; give one directory with it"
    );
    let policy = policy.map(PolicySource::Checkpoint);
    let mut failed = Vec::new();
    let mut unverified = Vec::new();
    for dir in dirs {
        let checked = match verify_run(dir, policy.clone(), trials) {
            Ok(checked) => checked,
            // One directory: its error is the answer. Several: the others are still checked.
            Err(e) if dirs.len() == 1 => return Err(e.into()),
            Err(e) => {
                println!("{}: not rerun: {e}", dir.display());
                unverified.push(dir.display().to_string());
                continue;
            }
        };
        let listed = checked
            .trials
            .iter()
            .map(ToString::to_string)
            .collect::<Vec<_>>()
            .join(", ");
        if checked.differences.is_empty() {
            println!(
                "{}: trials {listed} reproduce ({}, {}, seed {})",
                dir.display(),
                checked.spec.policy,
                checked.spec.condition,
                checked.spec.seed
            );
        } else {
            println!(
                "{}: {} differences in trials {listed}",
                dir.display(),
                checked.differences.len()
            );
            for d in &checked.differences {
                println!(
                    "  trial {} {}: recorded {}, rerun {}",
                    d.trial, d.field, d.recorded, d.rerun
                );
            }
            failed.push(dir.display().to_string());
        }
    }
    let problems: Vec<String> = [
        (&unverified, "could not be rerun"),
        (&failed, "do not reproduce"),
    ]
    .into_iter()
    .filter(|(runs, _)| !runs.is_empty())
    .map(|(runs, what)| {
        format!(
            "{} of {} runs {what} ({})",
            runs.len(),
            dirs.len(),
            runs.join(", ")
        )
    })
    .collect();
    anyhow::ensure!(problems.is_empty(), "{}", problems.join("; "));
    Ok(())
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
        ensemble_coeff: args.ensemble_coeff,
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

fn jpeg(image: &image::RgbImage) -> anyhow::Result<Vec<u8>> {
    Ok(surgmoe_runtime::frame::encode_jpeg(image, 90)?)
}

fn record(
    policy: &Path,
    condition: &str,
    seed: u64,
    trials: &str,
    approval_phases: &str,
    ensemble_coeff: f64,
    out: &Path,
) -> anyhow::Result<()> {
    use surgmoe_models::dataset::{DatasetWriter, EncodedFrame, WriterOptions};
    use surgmoe_runtime::eval::{TrialFrame, TrialRunner};
    use surgmoe_server::recording::{
        EpisodeNotes, RecordedFrame, TASK, executed, extra_features, labels, notes_path,
        write_notes,
    };

    anyhow::ensure!(
        checkpoint_exists(policy),
        "{} is not a checkpoint directory (config.json and model.safetensors)",
        policy.display()
    );
    let condition_parsed: Condition = condition.parse()?;
    let trials: Vec<usize> = trials
        .split(',')
        .map(|t| {
            t.trim()
                .parse()
                .with_context(|| format!("--trials: {t:?} is not a trial number"))
        })
        .collect::<anyhow::Result<_>>()?;
    let supervisor = SupervisorConfig {
        approval_phases: parse_gates(approval_phases).map_err(anyhow::Error::msg)?,
        ..SupervisorConfig::default()
    };
    let source = PolicySource::Checkpoint(policy.to_owned());
    let mut runner = TrialRunner::new(&source, supervisor)?.with_ensemble_coeff(ensemble_coeff)?;
    let mut options = WriterOptions::new(30, TASK);
    options.extras = extra_features();
    options.image_stats_every = 10;
    let mut relabel = |states: &[[f32; 4]]| labels(states);
    let (mut writer, _) = DatasetWriter::open(out, options, &mut relabel)
        .with_context(|| format!("opening the dataset {}", out.display()))?;
    for trial in trials {
        let index = writer.begin_episode()?;
        let mut states: Vec<[f32; 4]> = Vec::new();
        let mut held: Option<EncodedFrame> = None;
        let mut failure: Option<anyhow::Error> = None;
        let mut left_eye = None;
        let mut keep = |f: &TrialFrame<'_>| -> anyhow::Result<()> {
            left_eye = left_eye.or(f.left_eye);
            let (Some(left), Some(right)) = (&f.frame.left, &f.frame.right) else {
                anyhow::bail!("the trial's frames have no images");
            };
            // The images go in as JPEGs below; the stream's stereo bytes are not needed.
            let recorded = RecordedFrame::of_cycle(
                bytes::Bytes::new(),
                &f.status,
                Some(f.output),
                f.rollout_state as u8,
                f.events,
            );
            let tip = f.status.tip_camera_m.map(|v| v as f32);
            let state = [
                tip[0],
                tip[1],
                tip[2],
                f32::from(u8::from(f.status.gripper_closed)),
            ];
            anyhow::ensure!(
                state.iter().all(|v| v.is_finite()),
                "the rig reported a non-finite tip"
            );
            let current = EncodedFrame {
                left: jpeg(left)?,
                right: jpeg(right)?,
                size: left.dimensions(),
                action: [0.0, 0.0, 0.0, state[3]],
                state,
                phase: 0,
                extras: recorded.extras(),
                extra_images: Vec::new(),
            };
            if let Some(mut previous) = held.take() {
                previous.action = executed(&previous.state, &current.state);
                writer.push_encoded(previous)?;
            }
            states.push(state);
            held = Some(current);
            Ok(())
        };
        let result = runner.run_observed(condition_parsed, seed, trial, &mut |f| {
            if failure.is_none()
                && let Err(e) = keep(f)
            {
                failure = Some(e);
            }
        });
        let outcome = match (result, failure) {
            (Ok(outcome), None) => outcome,
            (Err(e), _) => {
                writer.discard_episode()?;
                return Err(e).with_context(|| format!("trial {trial}"));
            }
            (Ok(_), Some(e)) => {
                writer.discard_episode()?;
                return Err(e.context(format!("recording trial {trial}")));
            }
        };
        if let Some(last) = held.take() {
            writer.push_encoded(last)?;
        }
        let committed = writer.end_episode(Some(&labels(&states)))?;
        debug_assert_eq!(committed, index);
        let verdict = if outcome.success.end_to_end {
            "success".to_owned()
        } else {
            let s = &outcome.success;
            let failed_at = [
                (s.reaching, "reaching"),
                (s.grasping, "grasping"),
                (s.retracting, "retracting"),
                (s.maintaining, "maintaining tension"),
            ]
            .iter()
            .find(|(ok, _)| !ok)
            .map_or("end to end", |(_, name)| name);
            format!("failed at {failed_at}")
        };
        let notes = EpisodeNotes {
            episode_index: committed as u64,
            rollout_id: Some(format!("eval:{condition}:seed{seed}:trial{trial}")),
            policy: Some(policy.display().to_string()),
            end_state: Some(
                serde_json::to_value(outcome.end_state)?
                    .as_str()
                    .unwrap_or("completed")
                    .to_owned(),
            ),
            end_reason: Some(format!(
                "eval trial {trial} ({condition}, seed {seed}): {verdict}, {} after {:.1} s",
                outcome.end_cause, outcome.duration_s
            )),
            task_success: Some(outcome.success.end_to_end),
            left_eye,
            ..EpisodeNotes::default()
        };
        let path = notes_path(out, committed as u64);
        write_notes(&path, &notes).with_context(|| format!("writing {}", path.display()))?;
        println!(
            "episode {committed}: trial {trial}, {verdict} ({}, {} frames)",
            outcome.end_cause, outcome.frames
        );
    }
    writer.finish()?;
    Ok(())
}

fn merge(dirs: &[PathBuf], out: &Path) -> anyhow::Result<()> {
    let summary: Summary = merge_runs(dirs, out)?;
    print!("{}", summary.markdown());
    Ok(())
}

fn compare(runs: &[PathBuf], json: bool) -> anyhow::Result<()> {
    anyhow::ensure!(
        runs.len().is_multiple_of(2),
        "surgmoe eval compare takes pairs of evaluation directories (A B [A B …]); {} given",
        runs.len()
    );
    let pairs: Vec<(&PathBuf, &PathBuf)> = runs.chunks_exact(2).map(|p| (&p[0], &p[1])).collect();
    let mut comparisons = Vec::with_capacity(pairs.len());
    for &(a, b) in &pairs {
        let rows = compare_runs(a, b)?;
        println!("A = {}\nB = {}\n", a.display(), b.display());
        println!(
            "| sub-task | A | B | Fisher p | paired | only A | only B | McNemar p |\n|---|---:|---:|---:|---:|---:|---:|---:|"
        );
        for r in &rows {
            println!(
                "| {} | {}/{} | {}/{} | {} | {} | {} | {} | {} |",
                r.subtask,
                r.a_successes,
                r.a_trials,
                r.b_successes,
                r.b_trials,
                shown_p(r.fisher_p),
                r.paired,
                r.a_only,
                r.b_only,
                r.mcnemar_p.map_or("–".to_owned(), shown_p)
            );
        }
        println!();
        comparisons.push(rows);
    }
    let holm_rows = (pairs.len() > 1).then(|| holm_end_to_end(&comparisons));
    if let Some(holm_rows) = &holm_rows {
        println!(
            "Holm across the {} pairs, end to end:\n\n| A | B | Fisher p | Holm | McNemar p | Holm |\n|---|---|---:|---:|---:|---:|",
            holm_rows.len()
        );
        let shown = |p: Option<f64>| p.map_or("–".to_owned(), shown_p);
        for ((a, b), h) in pairs.iter().zip(holm_rows) {
            println!(
                "| {} | {} | {} | {} | {} | {} |",
                a.display(),
                b.display(),
                shown_p(h.fisher_p),
                shown_p(h.fisher_holm),
                shown(h.mcnemar_p),
                shown(h.mcnemar_holm)
            );
        }
    }
    if json {
        let value = serde_json::json!({
            "pairs": pairs
                .iter()
                .zip(&comparisons)
                .map(|((a, b), rows)| serde_json::json!({ "a": a, "b": b, "subtasks": rows }))
                .collect::<Vec<_>>(),
            "holm_end_to_end": holm_rows.map(|rows| {
                pairs
                    .iter()
                    .zip(rows)
                    .map(|((a, b), h)| serde_json::json!({ "a": a, "b": b, "p": h }))
                    .collect::<Vec<_>>()
            }),
        });
        println!("{}", serde_json::to_string_pretty(&value)?);
    }
    Ok(())
}

/// A p-value for a table: four decimals, or two significant digits below 1e-4 (where four
/// decimals would print a p of 3e-6 as 0).
fn shown_p(p: f64) -> String {
    if p < 1e-4 {
        format!("{p:.1e}")
    } else {
        format!("{p:.4}")
    }
}

#[cfg(test)]
mod tests {
    use super::shown_p;

    #[test]
    fn small_p_values_keep_their_digits() {
        assert_eq!(shown_p(0.0012), "0.0012");
        assert_eq!(shown_p(1.0), "1.0000");
        assert_eq!(shown_p(3.2e-6), "3.2e-6");
    }
}
