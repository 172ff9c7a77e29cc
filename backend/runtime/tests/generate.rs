//! `surgmoe generate` as a library: the dataset it writes, resuming after an interruption, and
//! the errors for reused, mismatched or corrupt output directories.

use std::ops::ControlFlow;
use std::path::Path;

use surgmoe_models::dataset::Dataset;
use surgmoe_runtime::generate::{GenerateError, GenerateOptions, LabelSource, generate};

fn options(seed: u64) -> GenerateOptions {
    GenerateOptions {
        episodes: 2,
        viewpoint: "fixed".into(),
        seed,
        width: 64,
        height: 48,
        labels: LabelSource::Auto,
    }
}

fn interrupted_after_one(options: &GenerateOptions, out: &Path) {
    let result = generate(options, out, |p| {
        if p.done == 1 {
            ControlFlow::Break(())
        } else {
            ControlFlow::Continue(())
        }
    });
    assert!(
        matches!(
            result,
            Err(GenerateError::Interrupted { done: 1, total: 2 })
        ),
        "{result:?}"
    );
}

#[test]
fn a_resumed_run_writes_the_same_dataset_as_an_uninterrupted_one() {
    let dir = tempfile::tempdir().expect("tempdir");
    let (whole, resumed) = (dir.path().join("whole"), dir.path().join("resumed"));
    let summary = generate(&options(5), &whole, |_| ControlFlow::Continue(())).expect("generate");
    assert_eq!(summary.episodes, 2);
    assert!(
        summary.label_agreement >= 0.9,
        "{}",
        summary.label_agreement
    );
    assert!(!whole.join(".generate").exists(), "staging is removed");
    assert!(whole.join("meta/generation.json").exists());

    interrupted_after_one(&options(5), &resumed);
    let mut saw_resume = false;
    generate(&options(5), &resumed, |p| {
        saw_resume |= p.resumed == 1;
        ControlFlow::Continue(())
    })
    .expect("resume");
    assert!(saw_resume, "the staged episode was reused");

    let (a, b) = (
        Dataset::open(&whole).expect("open"),
        Dataset::open(&resumed).expect("open"),
    );
    assert_eq!(a.len(), summary.frames);
    assert_eq!(a.episodes, b.episodes);
    assert_eq!(a.actions, b.actions);
    assert_eq!(a.states, b.states);
    assert_eq!(a.phases, b.phases);
    for i in [0, a.len() / 2, a.len() - 1] {
        assert_eq!(
            a.images(i).expect("images").0,
            b.images(i).expect("images").0
        );
    }
    assert_eq!(a.image_size(), Some((48, 64)));
    // Every phase of the task appears, in order, in every episode.
    for &(from, to) in &a.episodes {
        let phases = &a.phases[from..to];
        assert!(phases.windows(2).all(|w| w[0] <= w[1]), "phases go forward");
        assert_eq!((phases[0], phases[phases.len() - 1]), (0, 4));
    }
    // The clean actions are small camera-frame steps; the gripper closes once.
    assert!(
        a.actions
            .iter()
            .all(|x| x[..3].iter().all(|v| v.abs() <= 0.0015))
    );

    let again = generate(&options(5), &whole, |_| ControlFlow::Continue(()));
    assert!(
        matches!(again, Err(GenerateError::AlreadyComplete(_))),
        "{again:?}"
    );
}

#[test]
fn other_options_or_a_corrupt_staged_episode_are_clear_errors() {
    let dir = tempfile::tempdir().expect("tempdir");
    let out = dir.path().join("ds");
    let sideways = GenerateOptions {
        viewpoint: "sideways".into(),
        ..options(9)
    };
    let refused = generate(&sideways, &out, |_| ControlFlow::Continue(()));
    match refused {
        Err(e @ GenerateError::InvalidOption(_)) => {
            assert!(e.to_string().contains("fixed, random"), "{e}");
        }
        other => panic!("expected an invalid-option error, got {other:?}"),
    }
    assert!(!out.exists(), "a refused run writes nothing");
    interrupted_after_one(&options(9), &out);
    let mismatch = generate(&options(10), &out, |_| ControlFlow::Continue(()));
    assert!(
        matches!(mismatch, Err(GenerateError::OptionsMismatch { .. })),
        "{mismatch:?}"
    );

    let staged = out.join(".generate/episode-000000.bin");
    let bytes = std::fs::read(&staged).expect("staged");
    std::fs::write(&staged, &bytes[..bytes.len() / 2]).expect("truncate");
    let corrupt = generate(&options(9), &out, |_| ControlFlow::Continue(()));
    match corrupt {
        Err(e @ GenerateError::CorruptStage { .. }) => {
            assert!(e.to_string().contains("episode-000000.bin"), "{e}");
        }
        other => panic!("expected a corrupt-stage error, got {other:?}"),
    }
}
