//! PhaseNet's probabilities on hashed weights and images stay those of the committed fixture
//! (tolerance 1e-4): a change to the network shows here. The browser gives the native ones on the
//! module the review page ships (tests/tests/console.rs, `phasenet_in_the_browser_matches_native`).
//! Regenerate with `SURGMOE_WRITE_FIXTURE=1 cargo test -p surgmoe-models --test
//! phasenet_parity`.
#![allow(clippy::unwrap_used, reason = "test code")]

use candle_core::{Device, Tensor};
use image::RgbImage;
use surgmoe_models::hashinit::{hash_tensor, hash_uniform};
use surgmoe_models::params::Builder;
use surgmoe_models::phasenet::{PhaseNet, PhaseNetConfig};

const FIXTURE: &str = include_str!("fixtures/phasenet_probs.json");

fn hashed_image(name: &str, w: u32, h: u32) -> RgbImage {
    let u = hash_uniform(name, (w * h * 3) as usize);
    RgbImage::from_fn(w, h, |x, y| {
        let i = ((y * w + x) * 3) as usize;
        image::Rgb([
            (u[i] * 255.0) as u8,
            (u[i + 1] * 255.0) as u8,
            (u[i + 2] * 255.0) as u8,
        ])
    })
}

fn probabilities() -> Vec<[f32; 5]> {
    let config = PhaseNetConfig::default();
    let (_, shapes) = PhaseNet::init(&config, 0, &Device::Cpu).unwrap();
    let tensors = shapes
        .tensors()
        .into_iter()
        .map(|(name, t)| {
            let values = hash_tensor(&name, t.dims());
            let tensor = Tensor::from_vec(values, t.dims(), &Device::Cpu).unwrap();
            (name, tensor)
        })
        .collect();
    let mut b = Builder::load(tensors, &Device::Cpu);
    let net = PhaseNet::build(&config, &mut b).unwrap();
    b.finish().unwrap();
    [(128, 96), (64, 48), (200, 150)]
        .iter()
        .enumerate()
        .map(|(i, &(w, h))| {
            net.predict(
                &hashed_image(&format!("left.{i}"), w, h),
                &hashed_image(&format!("right.{i}"), w, h),
            )
            .unwrap()
        })
        .collect()
}

#[test]
fn phasenet_matches_the_fixture() {
    let ours = probabilities();
    if std::env::var_os("SURGMOE_WRITE_FIXTURE").is_some() {
        let path = concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/tests/fixtures/phasenet_probs.json"
        );
        std::fs::write(path, serde_json::to_string_pretty(&ours).unwrap() + "\n").unwrap();
    }
    let expected: Vec<[f32; 5]> = serde_json::from_str(FIXTURE).unwrap();
    assert_eq!(ours.len(), expected.len());
    let mut max_err = 0f32;
    for (a, e) in ours.iter().zip(&expected) {
        for (x, y) in a.iter().zip(e) {
            max_err = max_err.max((x - y).abs());
        }
        assert!((a.iter().sum::<f32>() - 1.0).abs() < 1e-5);
    }
    assert!(
        max_err <= 1e-4,
        "max abs error {max_err} against the fixture"
    );
    // The probabilities are not degenerate: the cases differ.
    assert!(
        ours[0]
            .iter()
            .zip(&ours[1])
            .any(|(a, b)| (a - b).abs() > 1e-4)
    );
}
