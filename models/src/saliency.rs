//! AblationCAM saliency for the action regression (the paper's fig. 9).
//!
//! Desai & Ramaswamy's AblationCAM, adapted as the paper describes: the score is the norm of the
//! predicted action chunk (normalised units), each channel k of the backbone's last feature map
//! is ablated (set to zero, in both eyes, since the eyes share the backbone), and its weight is
//! the relative drop of the score, w_k = (y - y_k) / y. The map of an eye is
//! ReLU(sum_k w_k A_k) over the feature grid (stride 32: 4 x 3 cells at 128 x 96), upsampled
//! for display. All C ablations run as one batch through the transformer.

use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use image::{Rgb, RgbImage};
use serde::{Deserialize, Serialize};

use crate::act::ActModel;
use crate::error::{ModelError, Result};
use crate::layers::Mode;

/// The index file of a saliency directory.
pub const INDEX_FILE: &str = "saliency.json";

/// `saliency.json`: what was computed, for which frames.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct SaliencyIndex {
    pub checkpoint: String,
    pub episode: usize,
    /// Feature grid (rows, columns) of the maps.
    pub grid: (usize, usize),
    pub frames: Vec<SaliencyFrame>,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct SaliencyFrame {
    /// Frame index within the episode.
    pub frame: usize,
    /// The dataset's phase label of the frame.
    pub label_phase: String,
    /// The gate's most probable phase (MoE-ACT only).
    pub gate_phase: Option<String>,
    pub gate_probs: Option<[f32; 5]>,
    /// Norm of the predicted chunk (the score AblationCAM explains).
    pub score: f32,
    /// The overlay, relative to the index.
    pub image: String,
    /// The maps (row-major over `grid`), both eyes.
    pub left: Vec<f32>,
    pub right: Vec<f32>,
}

/// The directory `surgmoe saliency` writes to by default for an episode of a dataset.
pub fn default_dir(dataset: &Path, episode: usize) -> PathBuf {
    dataset
        .join("meta/surgmoe/saliency")
        .join(format!("episode-{episode:06}"))
}

/// One frame's saliency.
#[derive(Debug, Clone, PartialEq)]
pub struct Saliency {
    /// Feature grid (rows, columns).
    pub grid: (usize, usize),
    /// Row-major maps over the grid, >= 0, in the score's units (no normalisation).
    pub left: Vec<f32>,
    pub right: Vec<f32>,
    /// The unablated score: the norm of the predicted chunk.
    pub score: f32,
    /// The gate's phase probabilities at the chunk's first step (MoE-ACT).
    pub gate_probs: Option<[f32; 5]>,
}

fn chunk_norm(actions: &Tensor) -> Result<Vec<f32>> {
    // (B, K, A) -> (B,)
    let squared = actions.sqr()?.sum_keepdim(2)?.sum_keepdim(1)?;
    Ok(squared.flatten_all()?.sqrt()?.to_vec1::<f32>()?)
}

/// The score with each channel k of one frame's features (2, C, h, w) zeroed in both eyes, for
/// every k: C copies of each eye's features through the transformer as one batch.
fn ablated_scores(model: &ActModel, features: &Tensor) -> Result<Vec<f32>> {
    let (_, c, h, w) = features.dims4()?;
    let dev = features.device();
    let keep = (Tensor::ones((c, c), DType::F32, dev)? - Tensor::eye(c, DType::F32, dev)?)?
        .reshape((c, c, 1, 1))?;
    let eye_features = |i: usize| -> Result<Tensor> {
        let f = features.narrow(0, i, 1)?;
        Ok(f.broadcast_as((c, c, h, w))?.broadcast_mul(&keep)?)
    };
    let ablated = Tensor::cat(&[eye_features(0)?, eye_features(1)?], 0)?;
    let out = model.forward_features(&ablated, None, &mut Mode::inference())?;
    chunk_norm(&out.head.actions)
}

/// AblationCAM of one stereo frame: `left`, `right` are normalised (1, 3, H, W) images.
pub fn ablation_cam(model: &ActModel, left: &Tensor, right: &Tensor) -> Result<Saliency> {
    if left.dims()[0] != 1 {
        return Err(ModelError::InvalidInput(
            "saliency takes one frame at a time".into(),
        ));
    }
    let features = model.image_features(left, right)?;
    let (_, c, h, w) = features.dims4()?;
    let base = model.forward_features(&features, None, &mut Mode::inference())?;
    let score = chunk_norm(&base.head.actions)?[0];
    if !score.is_finite() {
        return Err(ModelError::InvalidInput(
            "the model's prediction is not finite".into(),
        ));
    }
    let gate_probs = match &base.head.gate_probs {
        Some(p) => {
            let first: Vec<f32> = p.narrow(1, 0, 1)?.flatten_all()?.to_vec1()?;
            let mut out = [0f32; 5];
            for (o, v) in out.iter_mut().zip(first) {
                *o = v;
            }
            Some(out)
        }
        None => None,
    };
    let ablated_scores = ablated_scores(model, &features)?;
    let weights: Vec<f32> = ablated_scores
        .iter()
        .map(|&y_k| {
            if score > 0.0 && y_k.is_finite() {
                (score - y_k) / score
            } else {
                0.0
            }
        })
        .collect();
    let activations: Vec<f32> = features.flatten_all()?.to_vec1()?;
    let cells = h * w;
    let map = |eye: usize| -> Vec<f32> {
        let base = eye * c * cells;
        (0..cells)
            .map(|p| {
                let sum: f32 = (0..c)
                    .map(|k| weights[k] * activations[base + k * cells + p])
                    .sum();
                sum.max(0.0)
            })
            .collect()
    };
    Ok(Saliency {
        grid: (h, w),
        left: map(0),
        right: map(1),
        score,
        gate_probs,
    })
}

/// Bilinear sample of a row-major `grid` map at image pixel (x, y) of a `width` x `height` image
/// (cell centres at the cells' middles, clamped at the borders).
fn sample(
    map: &[f32],
    (rows, cols): (usize, usize),
    x: f32,
    y: f32,
    width: u32,
    height: u32,
) -> f32 {
    let gx = ((x + 0.5) / width as f32 * cols as f32 - 0.5).clamp(0.0, (cols - 1) as f32);
    let gy = ((y + 0.5) / height as f32 * rows as f32 - 0.5).clamp(0.0, (rows - 1) as f32);
    let (x0, y0) = (gx.floor() as usize, gy.floor() as usize);
    let (x1, y1) = ((x0 + 1).min(cols - 1), (y0 + 1).min(rows - 1));
    let (fx, fy) = (gx - x0 as f32, gy - y0 as f32);
    let at = |r: usize, c: usize| map[r * cols + c];
    let top = at(y0, x0) * (1.0 - fx) + at(y0, x1) * fx;
    let bottom = at(y1, x0) * (1.0 - fx) + at(y1, x1) * fx;
    top * (1.0 - fy) + bottom * fy
}

/// Blue (0) through green and yellow to red (1).
fn heat_colour(v: f32) -> [f32; 3] {
    let v = v.clamp(0.0, 1.0);
    let r = (4.0 * v - 2.0).clamp(0.0, 1.0);
    let g = (2.0 - (4.0 * v - 2.0).abs()).clamp(0.0, 1.0);
    let b = (2.0 - 4.0 * v).clamp(0.0, 1.0);
    [r * 255.0, g * 255.0, b * 255.0]
}

/// `image` with the map blended over it (half opacity where the map is at `max`, none at 0).
pub fn overlay(image: &RgbImage, map: &[f32], grid: (usize, usize), max: f32) -> RgbImage {
    let (width, height) = image.dimensions();
    let mut out = image.clone();
    if grid.0 == 0 || grid.1 == 0 || map.len() != grid.0 * grid.1 {
        return out;
    }
    let max = if max > 0.0 && max.is_finite() {
        max
    } else {
        1.0
    };
    for y in 0..height {
        for x in 0..width {
            let v = (sample(map, grid, x as f32, y as f32, width, height) / max).clamp(0.0, 1.0);
            let heat = heat_colour(v);
            let alpha = 0.25 + 0.35 * v;
            let px = out.get_pixel_mut(x, y);
            for (channel, hot) in px.0.iter_mut().zip(heat) {
                *channel = (f32::from(*channel) * (1.0 - alpha) + hot * alpha).round() as u8;
            }
        }
    }
    out
}

/// The stereo pair side by side, each with its map, under a caption line.
pub fn stereo_overlay(
    left: &RgbImage,
    right: &RgbImage,
    saliency: &Saliency,
    caption: &str,
    scale: u32,
) -> RgbImage {
    let max = saliency
        .left
        .iter()
        .chain(&saliency.right)
        .fold(0.0f32, |a, &b| a.max(b));
    let up = |img: &RgbImage| {
        image::imageops::resize(
            img,
            img.width() * scale,
            img.height() * scale,
            image::imageops::FilterType::Triangle,
        )
    };
    let (l, r) = (
        overlay(&up(left), &saliency.left, saliency.grid, max),
        overlay(&up(right), &saliency.right, saliency.grid, max),
    );
    let caption_height = 20;
    let mut out = RgbImage::from_pixel(
        l.width() + r.width() + 4,
        l.height().max(r.height()) + caption_height,
        Rgb([255, 255, 255]),
    );
    image::imageops::replace(&mut out, &l, 0, i64::from(caption_height));
    image::imageops::replace(
        &mut out,
        &r,
        i64::from(l.width() + 4),
        i64::from(caption_height),
    );
    crate::plot::text(&mut out, caption, 4, 6, 1, [30, 30, 40]);
    out
}

/// Normalised images for [`ablation_cam`] from RGB frames.
pub fn frame_tensors(
    model: &ActModel,
    left: &RgbImage,
    right: &RgbImage,
) -> Result<(Tensor, Tensor)> {
    let dev = Device::Cpu;
    let l = model.normalize_images(&crate::policy::image_tensor(left, &dev)?)?;
    let r = model.normalize_images(&crate::policy::image_tensor(right, &dev)?)?;
    Ok((l, r))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::{ModelConfig, Preset, Variant};

    fn frame(config: &ModelConfig, seed: u8) -> RgbImage {
        RgbImage::from_fn(
            config.image_width as u32,
            config.image_height as u32,
            |x, y| Rgb([(x * 3) as u8 ^ seed, (y * 5) as u8, seed.wrapping_mul(7)]),
        )
    }

    #[test]
    fn ablation_weights_come_from_the_score_drop_and_the_map_is_non_negative() {
        for variant in [Variant::MoeAct, Variant::Act] {
            let config = ModelConfig::preset(Preset::Tiny, variant);
            let (model, _) = ActModel::init(&config, 3, &Device::Cpu).unwrap();
            let (l, r) = frame_tensors(&model, &frame(&config, 1), &frame(&config, 9)).unwrap();
            let s = ablation_cam(&model, &l, &r).unwrap();
            let (h, w) = s.grid;
            assert_eq!(s.left.len(), h * w);
            assert!(
                s.left
                    .iter()
                    .chain(&s.right)
                    .all(|v| v.is_finite() && *v >= 0.0)
            );
            assert!(s.score > 0.0);
            assert_eq!(s.gate_probs.is_some(), variant == Variant::MoeAct);
            // The batched ablation equals ablating one channel by itself.
            let features = model.image_features(&l, &r).unwrap();
            let c = features.dims()[1];
            let batched = ablated_scores(&model, &features).unwrap();
            assert_eq!(batched.len(), c);
            for k in [0, c / 2, c - 1] {
                let mut mask = vec![1f32; c];
                mask[k] = 0.0;
                let mask = Tensor::from_vec(mask, (1, c, 1, 1), &Device::Cpu).unwrap();
                let one = model
                    .forward_features(
                        &features.broadcast_mul(&mask).unwrap(),
                        None,
                        &mut Mode::inference(),
                    )
                    .unwrap();
                let direct = chunk_norm(&one.head.actions).unwrap()[0];
                assert!(
                    (direct - batched[k]).abs() < 1e-4,
                    "{k}: {direct} vs {}",
                    batched[k]
                );
            }
            // Ablating changes the score (the weights are not all zero).
            assert!(batched.iter().any(|y| (y - s.score).abs() > 1e-6));
            // forward == image_features + forward_features.
            let full = model.forward(&l, &r, None, &mut Mode::inference()).unwrap();
            assert!((chunk_norm(&full.head.actions).unwrap()[0] - s.score).abs() < 1e-5);
        }
    }

    #[test]
    fn the_overlay_is_hottest_where_the_map_is() {
        let image = RgbImage::from_pixel(40, 30, Rgb([128, 128, 128]));
        // 3 x 4 grid, hot in the top-left cell only.
        let mut map = vec![0f32; 12];
        map[0] = 2.0;
        let out = overlay(&image, &map, (3, 4), 2.0);
        let hot = out.get_pixel(2, 2);
        let cold = out.get_pixel(37, 27);
        assert!(
            hot[0] > hot[2] + 60 && hot[0] > cold[0] + 40,
            "{hot:?} vs {cold:?}"
        );
        assert!(cold[2] > cold[0], "cold is blue: {cold:?}");
        // A wrong-sized map leaves the image alone.
        assert_eq!(overlay(&image, &map[..5], (3, 4), 1.0), image);
    }
}
