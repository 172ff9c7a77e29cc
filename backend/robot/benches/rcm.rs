//! RCM + IK cost per control cycle: `cargo bench -p surgmoe-robot --bench rcm`.
//! Goal: ≤ 20 µs, so a 500 Hz servo loop spends under 1 % of its period on it.

use std::hint::black_box;
use std::time::{Duration, Instant};

use nalgebra::{Point3, Vector3};
use surgmoe_robot::kinematics::UR5E;
use surgmoe_robot::rcm::{RcmController, RcmSetup};

const CYCLES: usize = 200_000;
const DT_S: f64 = 0.002;

fn percentile(sorted: &[Duration], fraction: f64) -> Duration {
    sorted[((sorted.len() - 1) as f64 * fraction) as usize]
}

fn report(name: &str, mut samples: Vec<Duration>) {
    samples.sort_unstable();
    let mean = samples.iter().sum::<Duration>() / samples.len() as u32;
    println!(
        "{name:<28} mean {:>6.2} us  p50 {:>6.2} us  p99 {:>6.2} us  max {:>7.2} us  ({} cycles)",
        mean.as_secs_f64() * 1e6,
        percentile(&samples, 0.5).as_secs_f64() * 1e6,
        percentile(&samples, 0.99).as_secs_f64() * 1e6,
        samples.last().map_or(0.0, |d| d.as_secs_f64() * 1e6),
        samples.len()
    );
}

fn main() {
    let setup = RcmSetup::reference();
    let start = setup.joints_at_depth(0.08).expect("reference start pose");
    let mut controller = RcmController::new(setup, &start).expect("start on the trocar");
    let centre = setup.tip_base(&start);

    // A 1 cm circle at 2 cm/s, one RCM step per 2 ms cycle.
    let mut q = start;
    let mut rcm_samples = Vec::with_capacity(CYCLES);
    for cycle in 0..CYCLES {
        let angle = cycle as f64 * DT_S * 2.0;
        let target = centre + Vector3::new(0.01 * angle.cos() - 0.01, 0.01 * angle.sin(), 0.0);
        let began = Instant::now();
        let command = controller.step(black_box(&target), 0.0, black_box(&q), DT_S);
        rcm_samples.push(began.elapsed());
        q = command.expect("the circle stays within the limits").joints;
    }
    report("RCM step (checks + IK)", rcm_samples);

    let flange = UR5E.forward(&q);
    let mut ik_samples = Vec::with_capacity(CYCLES);
    for _ in 0..CYCLES {
        let began = Instant::now();
        black_box(UR5E.inverse(black_box(&flange), q[5]));
        ik_samples.push(began.elapsed());
    }
    report("IK, all 8 solutions", ik_samples);

    let mut fk_samples = Vec::with_capacity(CYCLES);
    for _ in 0..CYCLES {
        let began = Instant::now();
        black_box(UR5E.forward(black_box(&q)));
        fk_samples.push(began.elapsed());
    }
    report("FK", fk_samples);

    let trocar = Point3::from(setup.trocar_base.coords);
    let mut monitor_samples = Vec::with_capacity(CYCLES);
    for _ in 0..CYCLES {
        let began = Instant::now();
        black_box(setup.rcm_error_m(black_box(&q)));
        monitor_samples.push(began.elapsed());
    }
    report("RCM error monitor", monitor_samples);
    black_box(trocar);
}
