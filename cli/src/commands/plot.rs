//! `surgmoe plot training|scaling|gate`: the figures of docs/results.md, drawn from what the
//! training runs and evaluations wrote (`surgmoe_models::plot`), so every figure can be redrawn
//! from the shipped files.

use std::path::{Path, PathBuf};

use anyhow::{Context as _, bail};
use surgmoe_models::plot::{self, Chart, PALETTE, Series};
use surgmoe_models::train::{StepReport, ValidationReport, read_step_log, read_validation_reports};
use surgmoe_runtime::eval::Summary;

#[derive(Debug, clap::Subcommand)]
pub(crate) enum PlotCommand {
    /// Training curves of one or more runs: validation action L1 (mm), gate phase accuracy,
    /// gripper accuracy and, where the run logged it, the training loss (moving average).
    Training {
        /// LABEL=RUN_DIR (a `surgmoe train --out` directory), once per curve.
        #[arg(long = "run", required = true)]
        runs: Vec<String>,
        /// Writes training-action-l1.png, training-phase-accuracy.png, training-gripper.png and
        /// training-loss.png here.
        #[arg(long)]
        out_dir: PathBuf,
    },
    /// End-to-end success against the share of training episodes, with Wilson 95 % intervals
    /// (the paper's fig. 5).
    Scaling {
        /// FRACTION=EVAL_DIR (a `surgmoe eval --out` directory), once per point.
        #[arg(long = "point", required_unless_present = "series")]
        points: Vec<String>,
        /// The series' name in the legend.
        #[arg(long, default_value = "MoE-ACT (phantom)")]
        label: String,
        /// Another measured series: LABEL=F:EVAL_DIR,F:EVAL_DIR (e.g. ACT on the same shares).
        #[arg(long)]
        series: Vec<String>,
        /// A reference series without intervals: LABEL=F:R,F:R (fraction: success rate), e.g.
        /// the paper's "paper MoE-ACT=0.25:0.45,0.5:0.6,1:0.85".
        #[arg(long)]
        reference: Vec<String>,
        #[arg(long)]
        out: PathBuf,
    },
    /// The gate's confusion matrix and expert utilisation (the paper's figs. 6 and 7) from a
    /// validation report (RUN/validation/step-N.json), or the closed loop's from an evaluation
    /// (its summary.json: the phase estimate on every frame against the true phase).
    Gate {
        #[arg(long, required_unless_present = "eval", conflicts_with = "eval")]
        validation: Option<PathBuf>,
        /// An evaluation directory (`surgmoe eval --out`).
        #[arg(long)]
        eval: Option<PathBuf>,
        /// Writes confusion.png and experts.png here.
        #[arg(long)]
        out_dir: PathBuf,
    },
}

pub(crate) fn plot(command: &PlotCommand) -> anyhow::Result<()> {
    match command {
        PlotCommand::Training { runs, out_dir } => training(runs, out_dir),
        PlotCommand::Scaling {
            points,
            label,
            series,
            reference,
            out,
        } => scaling(&measured_series(points, label, series)?, reference, out),
        PlotCommand::Gate {
            validation,
            eval,
            out_dir,
        } => match (validation, eval) {
            (Some(validation), _) => gate(validation, out_dir),
            (None, Some(eval)) => closed_loop_gate(eval, out_dir),
            (None, None) => bail!("plot gate needs --validation FILE or --eval DIR"),
        },
    }
}

/// Splits `LABEL=VALUE`, naming the flag in the error.
fn labelled<'a>(text: &'a str, flag: &str) -> anyhow::Result<(&'a str, &'a str)> {
    match text.split_once('=') {
        Some((label, value)) if !label.is_empty() && !value.is_empty() => Ok((label, value)),
        _ => bail!("--{flag} {text:?}: expected LABEL=VALUE"),
    }
}

fn save(image: &image::RgbImage, path: &Path) -> anyhow::Result<()> {
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    image
        .save(path)
        .with_context(|| format!("writing {}", path.display()))?;
    println!("wrote {}", path.display());
    Ok(())
}

/// Moving average of the training loss over `window` steps, one point per `window / 2` steps.
fn smoothed_loss(log: &[StepReport], window: usize) -> Vec<(f64, f64)> {
    let window = window.max(1);
    let stride = (window / 2).max(1);
    let mut out = Vec::new();
    let mut end = window.min(log.len());
    while end <= log.len() && end > 0 {
        let slice = &log[end - window.min(end)..end];
        let mean = slice.iter().map(|r| f64::from(r.total)).sum::<f64>() / slice.len() as f64;
        out.push((slice[slice.len() - 1].step as f64, mean));
        if end == log.len() {
            break;
        }
        end = (end + stride).min(log.len());
    }
    out
}

fn training(runs: &[String], out_dir: &Path) -> anyhow::Result<()> {
    struct Run {
        label: String,
        validation: Vec<ValidationReport>,
        log: Vec<StepReport>,
    }
    let mut loaded = Vec::new();
    for text in runs {
        let (label, dir) = labelled(text, "run")?;
        let dir = Path::new(dir);
        let validation = read_validation_reports(dir)
            .with_context(|| format!("reading the validation reports of {}", dir.display()))?;
        if validation.is_empty() {
            bail!(
                "{} has no validation reports (validation/step-*.json)",
                dir.display()
            );
        }
        let log = read_step_log(&dir.join("train_log.jsonl"))?;
        loaded.push(Run {
            label: label.to_owned(),
            validation,
            log,
        });
    }
    let series = |pick: &dyn Fn(&ValidationReport) -> Option<f64>| -> Vec<Series> {
        loaded
            .iter()
            .enumerate()
            .filter_map(|(i, run)| {
                let points: Vec<(f64, f64)> = run
                    .validation
                    .iter()
                    .filter_map(|v| pick(v).map(|y| (v.step as f64, y)))
                    .collect();
                (!points.is_empty()).then(|| Series {
                    name: run.label.clone(),
                    colour: PALETTE[i % PALETTE.len()],
                    points,
                    intervals: Vec::new(),
                    markers: false,
                })
            })
            .collect()
    };
    /// File, title, y label, fixed y range, curves.
    type Figure = (
        &'static str,
        &'static str,
        &'static str,
        Option<(f64, f64)>,
        Vec<Series>,
    );
    let figures: [Figure; 3] = [
        (
            "training-action-l1.png",
            "Validation action L1 (mm per step of the chunk)",
            "mm",
            None,
            series(&|v| Some(v.action_l1_mm)),
        ),
        (
            "training-phase-accuracy.png",
            "Validation gate phase accuracy (MoE-ACT)",
            "accuracy",
            Some((0.0, 1.0)),
            series(&|v| v.phase_accuracy),
        ),
        (
            "training-gripper.png",
            "Validation gripper accuracy",
            "accuracy",
            None,
            series(&|v| Some(v.gripper_accuracy)),
        ),
    ];
    for (file, title, y_label, y_range, series) in figures {
        if series.is_empty() {
            continue;
        }
        let chart = Chart {
            title: title.to_owned(),
            x_label: "training step".to_owned(),
            y_label: y_label.to_owned(),
            x_range: None,
            y_range,
            series,
        };
        save(&plot::line_chart_png(&chart, 640, 400), &out_dir.join(file))?;
    }
    let losses: Vec<Series> = loaded
        .iter()
        .enumerate()
        .filter(|(_, run)| !run.log.is_empty())
        .map(|(i, run)| Series {
            name: run.label.clone(),
            colour: PALETTE[i % PALETTE.len()],
            points: smoothed_loss(&run.log, 100),
            intervals: Vec::new(),
            markers: false,
        })
        .collect();
    if !losses.is_empty() {
        let chart = Chart {
            title: "Training loss (moving average over 100 steps)".to_owned(),
            x_label: "training step".to_owned(),
            y_label: "loss".to_owned(),
            series: losses,
            ..Chart::default()
        };
        save(
            &plot::line_chart_png(&chart, 640, 400),
            &out_dir.join("training-loss.png"),
        )?;
    }
    Ok(())
}

fn read_summary(dir: &Path) -> anyhow::Result<Summary> {
    let path = dir.join("summary.json");
    let text = std::fs::read_to_string(&path).with_context(|| {
        format!(
            "reading {} (is it a finished eval directory?)",
            path.display()
        )
    })?;
    serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))
}

fn fraction(text: &str, flag: &str) -> anyhow::Result<f64> {
    let value: f64 = text
        .parse()
        .with_context(|| format!("--{flag}: {text:?} is not a number"))?;
    if !(value > 0.0 && value <= 1.0) {
        bail!("--{flag}: the fraction {value} must be in (0, 1]");
    }
    Ok(value)
}

/// The measured series of the scaling figure: `--label` with its `--point`s, then each
/// `--series LABEL=F:DIR,F:DIR` as points `F=DIR`.
fn measured_series(
    points: &[String],
    label: &str,
    series: &[String],
) -> anyhow::Result<Vec<(String, Vec<String>)>> {
    let mut measured = Vec::new();
    if !points.is_empty() {
        measured.push((label.to_owned(), points.to_vec()));
    }
    for text in series {
        let (name, values) = labelled(text, "series")?;
        let points = values
            .split(',')
            .map(|pair| match pair.split_once(':') {
                Some((share, dir)) => Ok(format!("{share}={dir}")),
                None => {
                    bail!("--series {text:?}: expected FRACTION:EVAL_DIR pairs separated by commas")
                }
            })
            .collect::<anyhow::Result<Vec<_>>>()?;
        measured.push((name.to_owned(), points));
    }
    Ok(measured)
}

/// The data-scaling figure: measured series (a name and its FRACTION=EVAL_DIR points, drawn with
/// their Wilson intervals), then the reference series without intervals.
fn scaling(
    measured_series: &[(String, Vec<String>)],
    references: &[String],
    out: &Path,
) -> anyhow::Result<()> {
    let mut series = Vec::new();
    for (name, points) in measured_series {
        let mut measured = Vec::new();
        for text in points {
            let (share, dir) = labelled(text, "point")?;
            let share = fraction(share, "point")?;
            let summary = read_summary(Path::new(dir))?;
            let e2e = &summary.end_to_end;
            println!(
                "{name} {share}: {}/{} end to end ({:.0} %, Wilson 95 % {:.0}-{:.0} %) from {dir}",
                e2e.successes,
                e2e.trials,
                e2e.rate * 100.0,
                e2e.wilson95[0] * 100.0,
                e2e.wilson95[1] * 100.0
            );
            measured.push((share, e2e.rate, (e2e.wilson95[0], e2e.wilson95[1])));
        }
        measured.sort_by(|a, b| a.0.total_cmp(&b.0));
        series.push(Series {
            name: name.clone(),
            colour: PALETTE[series.len() % PALETTE.len()],
            points: measured
                .iter()
                .map(|m| (m.0 * 100.0, m.1 * 100.0))
                .collect(),
            intervals: measured
                .iter()
                .map(|m| (m.2.0 * 100.0, m.2.1 * 100.0))
                .collect(),
            markers: true,
        });
    }
    let first_reference = series.len();
    for (i, text) in references.iter().enumerate() {
        let (name, values) = labelled(text, "reference")?;
        let mut points = Vec::new();
        for pair in values.split(',') {
            let Some((share, rate)) = pair.split_once(':') else {
                bail!("--reference {text:?}: expected FRACTION:RATE pairs separated by commas");
            };
            let share = fraction(share, "reference")?;
            let rate = fraction(rate, "reference")?;
            points.push((share * 100.0, rate * 100.0));
        }
        points.sort_by(|a, b| a.0.total_cmp(&b.0));
        series.push(Series {
            name: name.to_owned(),
            colour: PALETTE[(first_reference + i) % PALETTE.len()],
            points,
            intervals: Vec::new(),
            markers: true,
        });
    }
    let chart = Chart {
        title: "End-to-end success against training data".to_owned(),
        x_label: "share of the training episodes (%)".to_owned(),
        y_label: "end-to-end success (%)".to_owned(),
        x_range: Some((0.0, 105.0)),
        y_range: Some((0.0, 100.0)),
        series,
    };
    save(&plot::line_chart_png(&chart, 640, 400), out)
}

fn gate(validation: &Path, out_dir: &Path) -> anyhow::Result<()> {
    let text = std::fs::read_to_string(validation)
        .with_context(|| format!("reading {}", validation.display()))?;
    let report: ValidationReport =
        serde_json::from_str(&text).with_context(|| format!("parsing {}", validation.display()))?;
    let (Some(confusion), Some(shares)) = (&report.confusion, &report.expert_utilisation) else {
        bail!(
            "{} has no gate figures: it is an ACT run (no gate)",
            validation.display()
        );
    };
    save(
        &plot::confusion_png(confusion),
        &out_dir.join("confusion.png"),
    )?;
    save(
        &plot::utilisation_png(shares, &plot::row_shares(confusion)),
        &out_dir.join("experts.png"),
    )
}

/// The closed loop's confusion of the phase estimate (the gate's argmax for MoE-ACT, the
/// labeller's for ACT) against the true phase, and how often each phase was estimated.
fn closed_loop_gate(eval: &Path, out_dir: &Path) -> anyhow::Result<()> {
    let summary = read_summary(eval)?;
    let Some(confusion) = summary.phase_confusion else {
        bail!(
            "{} has no phase confusion (its trials were run before it was kept; run them again)",
            eval.join("summary.json").display()
        );
    };
    let total: u64 = confusion.iter().flatten().sum();
    let mut estimated = [0.0; 5];
    for row in &confusion {
        for (share, n) in estimated.iter_mut().zip(row) {
            *share += *n as f64 / (total as f64).max(1.0);
        }
    }
    save(
        &plot::confusion_png(&confusion),
        &out_dir.join("confusion.png"),
    )?;
    save(
        &plot::utilisation_png(&estimated, &plot::row_shares(&confusion)),
        &out_dir.join("experts.png"),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    fn report(step: usize, total: f32) -> StepReport {
        StepReport {
            step,
            total,
            action_l1: 0.0,
            phase_ce: None,
            gripper_bce: 0.0,
            kl: None,
            grad_norm: 0.0,
            steps_per_s: 1.0,
        }
    }

    #[test]
    fn the_loss_is_averaged_over_its_window() {
        let log: Vec<StepReport> = (1..=10).map(|s| report(s, s as f32)).collect();
        let points = smoothed_loss(&log, 4);
        // Windows ending at steps 4, 6, 8 and 10.
        assert_eq!(
            points,
            vec![(4.0, 2.5), (6.0, 4.5), (8.0, 6.5), (10.0, 8.5)]
        );
        assert_eq!(smoothed_loss(&log[..2], 4), vec![(2.0, 1.5)]);
        assert!(smoothed_loss(&[], 4).is_empty());
    }

    #[test]
    fn labels_and_fractions_are_checked() {
        assert_eq!(labelled("a=b=c", "run").unwrap(), ("a", "b=c"));
        assert!(labelled("nolabel", "run").is_err());
        assert!(labelled("=dir", "run").is_err());
        assert!(fraction("0", "point").is_err());
        assert!(fraction("1.5", "point").is_err());
        assert!(fraction("NaN", "point").is_err());
        assert_eq!(fraction("0.25", "point").unwrap(), 0.25);
    }
}
