//! The review page's plotted series as CSV, one row per frame: what a researcher takes to a
//! notebook or a spreadsheet; and the plots' hover readout of one frame. Pure, so their columns
//! and words are tested natively.

use surgmoe_shared::rest::EpisodeSeries;
use surgmoe_shared::{NUM_PHASES, Phase};

/// The CSV of `series`, with PhaseNet's probabilities where this page computed them. Empty
/// cells where a frame has no value (no prediction in a demonstration, PhaseNet not run).
pub fn series_csv(series: &EpisodeSeries, phasenet: &[Option<[f32; NUM_PHASES]>]) -> String {
    let phase_columns = |prefix: &str| {
        Phase::ALL
            .iter()
            .map(|p| format!("{prefix}_{}", p.key()))
            .collect::<Vec<_>>()
    };
    let mut header = vec![
        "frame".to_owned(),
        "timestamp_s".to_owned(),
        "tip_x_m".to_owned(),
        "tip_y_m".to_owned(),
        "tip_z_m".to_owned(),
        "gripper_closed".to_owned(),
        "action_dx_m".to_owned(),
        "action_dy_m".to_owned(),
        "action_dz_m".to_owned(),
        "action_gripper".to_owned(),
        "phase_label".to_owned(),
    ];
    header.extend(phase_columns("predicted"));
    header.push("predicted_gripper_prob".to_owned());
    header.extend(phase_columns("phasenet"));
    let mut out = header.join(",");
    out.push('\n');
    let probs = |row: Option<[f32; NUM_PHASES]>| -> Vec<String> {
        match row {
            Some(p) => p.iter().map(ToString::to_string).collect(),
            None => vec![String::new(); NUM_PHASES],
        }
    };
    for frame in 0..series.phase.len() {
        let mut row = vec![frame.to_string()];
        let number = |v: Option<f32>| v.map(|v| v.to_string()).unwrap_or_default();
        row.push(number(series.timestamp_s.get(frame).copied()));
        let tip = series.tip_m.get(frame);
        row.extend((0..3).map(|i| number(tip.map(|t| t[i]))));
        row.push(
            series
                .gripper_closed
                .get(frame)
                .map(|c| u8::from(*c).to_string())
                .unwrap_or_default(),
        );
        let action = series.action.get(frame);
        row.extend((0..4).map(|i| number(action.map(|a| a[i]))));
        let label = Phase::from_id(i64::from(series.phase[frame]))
            .map(|p| p.key().to_owned())
            .unwrap_or_default();
        row.push(label);
        row.extend(probs(
            series
                .predicted_phase_probs
                .as_ref()
                .and_then(|p| p.get(frame).copied()),
        ));
        row.push(number(
            series
                .predicted_gripper_prob
                .as_ref()
                .and_then(|p| p.get(frame).copied()),
        ));
        row.extend(probs(phasenet.get(frame).copied().flatten()));
        out.push_str(&row.join(","));
        out.push('\n');
    }
    out
}

/// The file name of an episode's export: its id with the dataset's `/` made safe.
/// The plots' values at frame `t`, as the hover readout says them: time, tip (mm), the recorded
/// action (mm), the gripper, and for a recording the gripper probability, the gate's
/// probabilities and the supervisor's events there.
pub fn readout(series: &EpisodeSeries, t: usize) -> String {
    let mm = |v: f32| format!("{:.1}", v * 1e3).replace('-', "−");
    let mut parts = vec![format!(
        "{:.2} s (frame {t})",
        series.timestamp_s.get(t).copied().unwrap_or(0.0)
    )];
    if let Some(tip) = series.tip_m.get(t) {
        parts.push(format!(
            "tip {}, {}, {} mm",
            mm(tip[0]),
            mm(tip[1]),
            mm(tip[2])
        ));
    }
    if let Some(action) = series.action.get(t) {
        parts.push(format!(
            "step {}, {}, {} mm",
            mm(action[0]),
            mm(action[1]),
            mm(action[2])
        ));
    }
    if let Some(closed) = series.gripper_closed.get(t) {
        parts.push(format!(
            "gripper {}",
            if *closed { "closed" } else { "open" }
        ));
    }
    if let Some(p) = series
        .predicted_gripper_prob
        .as_ref()
        .and_then(|g| g.get(t))
    {
        parts.push(format!("grip p {p:.2}"));
    }
    if let Some(row) = series.predicted_phase_probs.as_ref().and_then(|p| p.get(t)) {
        let gate: Vec<String> = Phase::ALL
            .iter()
            .map(|ph| format!("{} {:.0} %", ph.name(), row[usize::from(ph.id())] * 100.0))
            .collect();
        parts.push(format!("gate: {}", gate.join(", ")));
    }
    if let Some(n) = series
        .supervisor_events
        .as_ref()
        .and_then(|e| e.get(t))
        .filter(|n| **n > 0)
    {
        parts.push(if *n == 1 {
            "a supervisor event".to_owned()
        } else {
            format!("{n} supervisor events")
        });
    }
    parts.join(" · ")
}

pub fn file_name(episode: &str, extension: &str) -> String {
    let safe: String = episode
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '-' {
                c
            } else {
                '_'
            }
        })
        .collect();
    format!("episode-{safe}.{extension}")
}

#[cfg(test)]
mod tests {
    use super::*;

    fn series(predicted: bool) -> EpisodeSeries {
        EpisodeSeries {
            fps: 30.0,
            timestamp_s: vec![0.0, 1.0 / 30.0],
            tip_m: vec![[0.001, -0.002, 0.08], [0.0015, -0.002, 0.079]],
            gripper_closed: vec![false, true],
            action: vec![[0.0005, 0.0, -0.001, 0.0], [0.0, 0.0, 0.0, 1.0]],
            phase: vec![1, 2],
            predicted_phase_probs: predicted.then(|| vec![[0.0, 0.9, 0.1, 0.0, 0.0]; 2]),
            predicted_gripper_prob: predicted.then(|| vec![0.1, 0.95]),
            supervisor_events: predicted.then(|| vec![0, 1]),
            predicted_path_left: None,
        }
    }

    #[test]
    fn the_readout_names_every_plotted_value_at_the_frame_with_units() {
        let text = readout(&series(true), 1);
        assert!(
            text.starts_with("0.03 s (frame 1) · tip 1.5, −2.0, 79.0 mm"),
            "{text}"
        );
        assert!(
            text.contains("step 0.0, 0.0, 0.0 mm · gripper closed · grip p 0.95"),
            "{text}"
        );
        assert!(
            text.contains("gate: Idle 0 %, Approach & Grasp 90 %"),
            "{text}"
        );
        assert!(text.ends_with("a supervisor event"), "{text}");
        // A demonstration: no probabilities, no events; a frame past the end: only its number.
        let demo = readout(&series(false), 0);
        assert!(!demo.contains("gate") && !demo.contains("grip p"), "{demo}");
        assert_eq!(readout(&series(false), 9), "0.00 s (frame 9)");
    }

    #[test]
    fn one_row_per_frame_with_a_named_column_for_every_series() {
        let csv = series_csv(&series(true), &[Some([0.2, 0.2, 0.2, 0.2, 0.2]), None]);
        let lines: Vec<&str> = csv.lines().collect();
        assert_eq!(lines.len(), 3, "a header and two frames:\n{csv}");
        let header: Vec<&str> = lines[0].split(',').collect();
        assert_eq!(header.len(), 11 + 5 + 1 + 5);
        assert_eq!(header[0], "frame");
        assert!(header.contains(&"predicted_retract"), "{header:?}");
        assert!(header.contains(&"phasenet_maintain_tension"), "{header:?}");
        for line in &lines[1..] {
            assert_eq!(line.split(',').count(), header.len(), "{line}");
        }
        let first: Vec<&str> = lines[1].split(',').collect();
        assert_eq!(first[0], "0");
        assert_eq!(first[2], "0.001");
        assert_eq!(first[5], "0", "gripper open");
        assert_eq!(first[10], "approach_grasp");
        assert_eq!(first[16], "0.1", "the predicted gripper probability");
        assert_eq!(first[17], "0.2", "PhaseNet ran on frame 0");
        let second: Vec<&str> = lines[2].split(',').collect();
        assert_eq!(second[5], "1", "gripper closed");
        assert_eq!(second[17], "", "PhaseNet did not reach frame 1");
    }

    #[test]
    fn a_demonstration_has_empty_prediction_cells() {
        let csv = series_csv(&series(false), &[]);
        let first: Vec<&str> = csv.lines().nth(1).unwrap().split(',').collect();
        assert!(first[11..].iter().all(|c| c.is_empty()), "{first:?}");
        assert_eq!(file_name("synth/0", "csv"), "episode-synth_0.csv");
    }
}
