//! The stereo renderer on the machine's Vulkan adapter (lavapipe here): a golden image with a
//! tolerance, determinism, stereo geometry, the ID buffer, and the conditions' visual effects.
//!
//! Regenerate the golden image after an intended change with
//! `SURGMOE_WRITE_GOLDEN=1 cargo test -p surgmoe-sim --test render` and look at it.

use std::path::PathBuf;

use image::RgbImage;
use surgmoe_sim::expert::{Expert, ExpertParams};
use surgmoe_sim::render::mesh::{OBJECT_BOWEL, OBJECT_ROBOT, OBJECT_SURGEON};
use surgmoe_sim::render::{RenderError, Renderer, StereoFrame, occluded_fraction};
use surgmoe_sim::scene::{Condition, EpisodeSpec};
use surgmoe_sim::world::World;

const WIDTH: u32 = 128;
const HEIGHT: u32 = 96;

/// The first trial of `condition`, advanced by the noiseless expert to `frames`.
fn world_at(condition: Condition, frames: usize) -> World {
    let mut world = World::new(EpisodeSpec::evaluation(condition, 0, 3)).expect("world");
    let mut expert = Expert::new(ExpertParams::noiseless(), 3);
    for _ in 0..frames {
        let step = expert.act(&world);
        world.step(&step.executed);
    }
    world
}

fn renderer() -> Renderer {
    Renderer::new(WIDTH, HEIGHT).expect("a Vulkan adapter (lavapipe: scripts/setup installs it)")
}

fn mean_brightness(image: &RgbImage) -> f64 {
    image.pixels().flat_map(|p| p.0).map(f64::from).sum::<f64>() / (image.len() as f64)
}

fn centroid_x(ids: &[u32], id: u32) -> f64 {
    let (sum, n) = ids
        .iter()
        .enumerate()
        .filter(|(_, i)| **i == id)
        .fold((0.0, 0usize), |(s, n), (i, _)| {
            (s + (i % WIDTH as usize) as f64, n + 1)
        });
    sum / n.max(1) as f64
}

#[test]
fn matches_the_golden_image() {
    let frame = renderer()
        .render(&world_at(Condition::Id, 150))
        .expect("render");
    let image = frame.side_by_side();
    let path =
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/golden/id_frame150_128x96.png");
    if std::env::var_os("SURGMOE_WRITE_GOLDEN").is_some() {
        std::fs::create_dir_all(path.parent().expect("parent")).expect("dir");
        image.save(&path).expect("write golden");
    }
    let golden = image::open(&path).expect("golden image present").to_rgb8();
    assert_eq!(golden.dimensions(), image.dimensions());
    // Drivers may round differently (lavapipe vs a GPU): compare with a tolerance.
    let diffs: Vec<u8> = golden
        .as_raw()
        .iter()
        .zip(image.as_raw())
        .map(|(a, b)| a.abs_diff(*b))
        .collect();
    let mean = diffs.iter().map(|&d| f64::from(d)).sum::<f64>() / diffs.len() as f64;
    let large = diffs.iter().filter(|&&d| d > 40).count() as f64 / diffs.len() as f64;
    assert!(
        mean < 2.0 && large < 0.01,
        "mean diff {mean:.2}, share > 40: {large:.4}"
    );
}

#[test]
fn rendering_is_deterministic_and_shows_the_scene() {
    let world = world_at(Condition::Id, 150);
    let mut r = renderer();
    let a = r.render(&world).expect("render");
    let b = r.render(&world).expect("render");
    assert_eq!(a.left, b.left);
    assert_eq!(a.ids_right, b.ids_right);
    assert_eq!(a.left.dimensions(), (WIDTH, HEIGHT));
    assert_eq!(a.ids_left.len(), (WIDTH * HEIGHT) as usize);
    let bowel = a.coverage(OBJECT_BOWEL);
    assert!(bowel > 0.05 && bowel < 0.6, "bowel covers {bowel}");
    assert!(a.coverage(OBJECT_ROBOT) > 0.0 && a.coverage(OBJECT_SURGEON) > 0.0);
    // Bowel pixels know which chain particle they show.
    assert!(
        a.ids_left
            .iter()
            .filter(|id| *id & 0xff == OBJECT_BOWEL)
            .all(|id| (id >> 8) < 41)
    );
}

#[test]
fn the_right_eye_sees_the_scene_shifted_left_by_the_stereo_disparity() {
    let frame: StereoFrame = renderer()
        .render(&world_at(Condition::Id, 0))
        .expect("render");
    // The middle of the bowel (particle 20): a small patch both eyes see whole.
    let patch = OBJECT_BOWEL | (20 << 8);
    let disparity = centroid_x(&frame.ids_left, patch) - centroid_x(&frame.ids_right, patch);
    // f = 64 px / tan(35 deg) = 91 px, baseline 5 mm, bowel at ~12-14 cm: 3-4 px.
    assert!(
        (2.0..6.0).contains(&disparity),
        "disparity {disparity:.2} px"
    );
}

#[test]
fn conditions_change_what_the_camera_sees() {
    let mut r = renderer();
    let id = r.render(&world_at(Condition::Id, 0)).expect("render");
    let dark = r.render(&world_at(Condition::LowLight, 0)).expect("render");
    assert!(mean_brightness(&dark.left) < 0.75 * mean_brightness(&id.left));

    let fat = world_at(Condition::Occlusion, 0);
    let mut clear = fat.clone();
    clear.spec.fat.clear();
    let occluded = occluded_fraction(
        &r.render(&fat).expect("render"),
        &r.render(&clear).expect("render"),
    );
    assert!((0.05..0.7).contains(&occluded), "occluded {occluded:.3}");

    let ex_vivo = r.render(&world_at(Condition::ExVivo, 0)).expect("render");
    let bowel_colour = |f: &StereoFrame| {
        let (mut rg, mut n) = (0.0, 0.0);
        for (p, id) in f.left.pixels().zip(&f.ids_left) {
            if id & 0xff == OBJECT_BOWEL {
                rg += f64::from(p.0[0]) - f64::from(p.0[1]);
                n += 1.0;
            }
        }
        rg / n
    };
    assert!(
        bowel_colour(&ex_vivo) < bowel_colour(&id) - 10.0,
        "ex vivo tissue is less red"
    );
}

#[test]
fn unsupported_sizes_are_refused() {
    assert!(matches!(
        Renderer::new(4, 96),
        Err(RenderError::InvalidSize { .. })
    ));
    assert!(matches!(
        Renderer::new(128, 5000),
        Err(RenderError::InvalidSize { .. })
    ));
}
