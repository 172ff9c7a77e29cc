//! Screenshots compared against stored references, so that a layout regression fails a test.
//!
//! A reference is the page's screenshot with its pictures hidden (canvases, images and the gate's
//! bars: the phantom's video, the plots and the probabilities change from run to run), in grey,
//! reduced 8× on each side (a 1920×1080 screenshot is kept as 240×135): small enough to keep in
//! git (`tests/screenshots/`), detailed enough that a moved, resized, added or missing control or
//! banner changes many of its pixels.
//! A screenshot matches when it has the reference's size and at most [`TOLERANCE`] of its pixels
//! differ by more than [`PIXEL_DELTA`] grey levels: enough slack for text whose numbers change
//! (times, rates, ids) and for font rendering, not for a layout change.
//! `SURGMOE_UPDATE_SCREENSHOTS=1` writes the references anew (review the PNGs before committing).

use std::path::PathBuf;

use anyhow::{Context as _, ensure};
use image::{GrayImage, ImageFormat, imageops};

/// How much smaller a reference is than the screenshot, on each side.
pub const SCALE: u32 = 8;
/// Grey levels (of 255) by which a pixel may differ and still match.
pub const PIXEL_DELTA: u8 = 40;
/// The share of pixels that may differ by more.
pub const TOLERANCE: f64 = 0.0025;

/// The CSS that hides the pages' pictures for a compared screenshot (layout unchanged): the
/// canvases and images, the gate's phase bars, whose lengths are live values, and what the
/// picture costs (a rate and a decode time that change with every second).
pub const HIDE_PICTURES: &str =
    "canvas, img, .phase-bars .bar i, .picture-cost { visibility: hidden !important; }";

/// Where the references are kept.
pub fn reference_dir() -> PathBuf {
    crate::repo_root().join("tests/screenshots")
}

/// A screenshot (PNG) as it is compared: grey, reduced [`SCALE`]×.
pub fn reduced(png: &[u8]) -> anyhow::Result<GrayImage> {
    let image = image::load_from_memory_with_format(png, ImageFormat::Png)
        .context("the screenshot is not a PNG")?
        .to_luma8();
    let (w, h) = image.dimensions();
    Ok(imageops::resize(
        &image,
        (w / SCALE).max(1),
        (h / SCALE).max(1),
        imageops::FilterType::Triangle,
    ))
}

/// The share of pixels of `a` and `b` (of one size) that differ by more than [`PIXEL_DELTA`].
pub fn differing_share(a: &GrayImage, b: &GrayImage) -> f64 {
    let differing = a
        .pixels()
        .zip(b.pixels())
        .filter(|(p, q)| p.0[0].abs_diff(q.0[0]) > PIXEL_DELTA)
        .count();
    differing as f64 / f64::from((a.width() * a.height()).max(1))
}

/// Compares the screenshot `png` of `name` (`operator-idle-1280x800`, …) with its reference;
/// fails on a different size or more than [`TOLERANCE`] of differing pixels, leaving the
/// reduced screenshot and a difference image in `target/e2e-screenshots/` to look at. Writes the
/// reference instead under `SURGMOE_UPDATE_SCREENSHOTS=1`.
pub fn check(name: &str, png: &[u8]) -> anyhow::Result<()> {
    let shot = reduced(png)?;
    let reference_path = reference_dir().join(format!("{name}.png"));
    if std::env::var_os("SURGMOE_UPDATE_SCREENSHOTS").is_some_and(|v| v == "1") {
        std::fs::create_dir_all(reference_dir())?;
        shot.save(&reference_path)
            .with_context(|| format!("cannot write {}", reference_path.display()))?;
        return Ok(());
    }
    let reference = image::open(&reference_path)
        .with_context(|| {
            format!(
                "no reference screenshot {} (record it with SURGMOE_UPDATE_SCREENSHOTS=1)",
                reference_path.display()
            )
        })?
        .to_luma8();
    let out = crate::repo_root().join("target/e2e-screenshots");
    std::fs::create_dir_all(&out)?;
    let keep = |image: &GrayImage, suffix: &str| {
        let _ = image.save(out.join(format!("{name}-{suffix}.png")));
    };
    if shot.dimensions() != reference.dimensions() {
        keep(&shot, "reduced");
        anyhow::bail!(
            "{name}: the screenshot reduces to {:?}, its reference is {:?}",
            shot.dimensions(),
            reference.dimensions()
        );
    }
    keep(&shot, "reduced");
    let share = differing_share(&shot, &reference);
    eprintln!(
        "screenshot {name}: {:.2} % of the pixels differ from the reference",
        share * 100.0
    );
    if share > TOLERANCE {
        let diff = GrayImage::from_fn(shot.width(), shot.height(), |x, y| {
            let d = shot.get_pixel(x, y).0[0].abs_diff(reference.get_pixel(x, y).0[0]);
            image::Luma([if d > PIXEL_DELTA { 255 } else { d }])
        });
        keep(&diff, "diff");
    }
    ensure!(
        share <= TOLERANCE,
        "{name}: {:.2} % of the pixels differ from the reference (at most {:.2} %); see \
         target/e2e-screenshots/{name}-diff.png",
        share * 100.0,
        TOLERANCE * 100.0
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn png(image: &GrayImage) -> Vec<u8> {
        let mut bytes = std::io::Cursor::new(Vec::new());
        image.write_to(&mut bytes, ImageFormat::Png).unwrap();
        bytes.into_inner()
    }

    /// A dark 1920×1080 page with a light 200×60 button at `x`.
    fn page(x: u32) -> GrayImage {
        GrayImage::from_fn(1920, 1080, |px, py| {
            let inside = (x..x + 200).contains(&px) && (400..460).contains(&py);
            image::Luma([if inside { 230 } else { 20 }])
        })
    }

    #[test]
    fn a_moved_control_differs_beyond_the_tolerance_and_a_changed_word_does_not() {
        let reference = reduced(&png(&page(400))).unwrap();
        assert_eq!(reference.dimensions(), (240, 135));
        // The same page: nothing differs.
        assert_eq!(
            differing_share(&reference, &reduced(&png(&page(400))).unwrap()),
            0.0
        );
        // The button 80 px to the right: a layout change.
        let moved = reduced(&png(&page(480))).unwrap();
        let share = differing_share(&reference, &moved);
        assert!(share > TOLERANCE, "{share}");
        // A changed word of text (60×16 px: a rate's digits, a time): within it.
        let mut word = page(400);
        for x in 1000..1060 {
            for y in 800..816 {
                word.put_pixel(x, y, image::Luma([230]));
            }
        }
        let word = reduced(&png(&word)).unwrap();
        let share = differing_share(&reference, &word);
        assert!(share <= TOLERANCE, "{share}");
    }
}
