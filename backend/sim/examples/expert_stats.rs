//! Scratch: expert success over many episodes (physics only).
use surgmoe_sim::episode::run_expert;
use surgmoe_sim::expert::ExpertParams;
use surgmoe_sim::scene::{Condition, EpisodeSpec};
use surgmoe_sim::world::WorldError;

fn main() {
    let n: usize = std::env::args().nth(1).and_then(|s| s.parse().ok()).unwrap_or(20);
    let cond: Condition = std::env::args().nth(2).unwrap_or("id".into()).parse().unwrap();
    let mut ok = 0;
    let mut agree = 0.0;
    let mut frames = 0;
    for trial in 0..n {
        let spec = EpisodeSpec::evaluation(cond, trial, 7);
        match run_expert::<WorldError>(spec, ExpertParams::default(), |_| Ok(())) {
            Ok(e) => {
                if e.accepted() { ok += 1; } else {
                    println!("trial {trial}: {:?} {:?} refusals {} frames {}", e.failure, e.success, e.refusals, e.frames.len());
                }
                agree += e.label_agreement;
                frames += e.frames.len();
            }
            Err(err) => println!("trial {trial}: {err}"),
        }
    }
    println!("{cond}: {ok}/{n} accepted, agreement {:.3}, mean frames {}", agree / n as f64, frames / n);
}
