//! Where the time of one `paper` prediction goes: backbone (both eyes), the rest, and the whole.
//! `cargo bench -p surgmoe-models --bench infer_parts [-- paper|small]`

use std::time::Instant;

use candle_core::{Device, Tensor};
use surgmoe_models::act::ActModel;
use surgmoe_models::backbone::Backbone;
use surgmoe_models::config::{ModelConfig, Preset, Variant};
use surgmoe_models::layers::Mode;
use surgmoe_models::params::Builder;

fn time_ms(iterations: usize, mut f: impl FnMut()) -> (f64, f64) {
    f();
    let mut times: Vec<f64> = (0..iterations)
        .map(|_| {
            let t = Instant::now();
            f();
            t.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    times.sort_by(f64::total_cmp);
    (
        times[times.len() / 2],
        times[(times.len() * 99 / 100).min(times.len() - 1)],
    )
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    surgmoe_models::threads::reexec_with_thread_count()?;
    let preset = std::env::args()
        .skip(1)
        .find(|a| !a.starts_with('-'))
        .unwrap_or_else(|| "paper".into());
    let preset = Preset::parse(&preset)?;
    let config = ModelConfig::preset(preset, Variant::MoeAct);
    let dev = Device::Cpu;
    let iterations = if preset == Preset::Paper { 10 } else { 50 };
    let (h, w) = (config.image_height, config.image_width);
    let eyes = Tensor::randn(0f32, 1.0, (2, 3, h, w), &dev)?;
    let mut b = Builder::init(0, &dev);
    let _ = Backbone::new(
        &mut b,
        "model.backbone",
        config.backbone_widths,
        config.train_batch_norm,
    )?;
    let store = b.finish().map_err(|p| format!("{p:?}"))?;
    let mut b = Builder::load(store.tensors(), &dev).for_inference();
    let backbone = Backbone::new(
        &mut b,
        "model.backbone",
        config.backbone_widths,
        config.train_batch_norm,
    )?;
    let (p50, p99) = time_ms(iterations, || {
        backbone
            .forward(&eyes, false)
            .map(drop)
            .unwrap_or_else(|e| panic!("{e}"));
    });
    println!(
        "{} backbone, both eyes 2x3x{h}x{w}: p50 {p50:.2} ms, p99 {p99:.2} ms",
        preset.name()
    );
    // Transformer layers alone, on the paper's token counts.
    let tokens = 1 + 2 * config.image_height.div_ceil(32) * config.image_width.div_ceil(32);
    let d = config.dim_model;
    let mut b = Builder::init(0, &dev);
    let _ = surgmoe_models::transformer::EncoderLayer::new(&mut b, "e", &config, true)?;
    let _ = surgmoe_models::transformer::DecoderLayer::new(&mut b, "d", &config)?;
    let store = b.finish().map_err(|p| format!("{p:?}"))?;
    let mut b = Builder::load(store.tensors(), &dev).for_inference();
    let enc = surgmoe_models::transformer::EncoderLayer::new(&mut b, "e", &config, true)?;
    let dec = surgmoe_models::transformer::DecoderLayer::new(&mut b, "d", &config)?;
    let memory = Tensor::randn(0f32, 1.0, (1, tokens, d), &dev)?;
    let pos = Tensor::randn(0f32, 1.0, (1, tokens, d), &dev)?;
    let (p50, p99) = time_ms(iterations * 3, || {
        enc.forward(&memory, &pos, None, &mut Mode::inference())
            .map(drop)
            .unwrap_or_else(|e| panic!("{e}"));
    });
    println!(
        "{} encoder layer, {tokens} tokens: p50 {p50:.2} ms, p99 {p99:.2} ms",
        preset.name()
    );
    let k = config.chunk_size;
    let queries = Tensor::randn(0f32, 1.0, (1, k, d), &dev)?;
    let qpos = Tensor::randn(0f32, 1.0, (1, k, d), &dev)?;
    let (p50, p99) = time_ms(iterations * 3, || {
        dec.forward(&queries, &memory, &qpos, &pos, &mut Mode::inference())
            .map(drop)
            .unwrap_or_else(|e| panic!("{e}"));
    });
    println!(
        "{} decoder layer, {k} queries: p50 {p50:.2} ms, p99 {p99:.2} ms",
        preset.name()
    );
    let (_, store) = ActModel::init(&config, 0, &dev)?;
    let model = ActModel::snapshot(&config, &store)?;
    let left = eyes.narrow(0, 0, 1)?;
    let right = eyes.narrow(0, 1, 1)?;
    let (p50, p99) = time_ms(iterations, || {
        model
            .forward(&left, &right, None, &mut Mode::inference())
            .map(drop)
            .unwrap_or_else(|e| panic!("{e}"));
    });
    println!(
        "{} full forward (MoE): p50 {p50:.2} ms, p99 {p99:.2} ms",
        preset.name()
    );
    Ok(())
}
