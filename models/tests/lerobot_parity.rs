//! Our ACT baseline reproduces LeRobot's ACT on the same weights (fixture from
//! `scripts/lerobot_act_parity.py`; weights come from the shared integer-hash formula).
#![allow(clippy::unwrap_used, reason = "test code")]

use std::collections::{BTreeSet, HashMap};

use candle_core::{Device, Tensor};
use serde::Deserialize;
use surgmoe_models::act::ActModel;
use surgmoe_models::config::{ModelConfig, Preset, Variant};
use surgmoe_models::hashinit::{hash_tensor, hash_uniform};
use surgmoe_models::layers::Mode;
use surgmoe_models::lerobot::import_act_tensors;
use surgmoe_models::params::Builder;

#[derive(Deserialize)]
struct FixtureConfig {
    dim_model: usize,
    n_heads: usize,
    dim_feedforward: usize,
    n_encoder_layers: usize,
    n_decoder_layers: usize,
    n_vae_encoder_layers: usize,
    latent_dim: usize,
    chunk_size: usize,
    image_height: usize,
    image_width: usize,
    batch: usize,
}

#[derive(Deserialize)]
struct Fixture {
    config: FixtureConfig,
    parameter_count: usize,
    tensor_names: Vec<String>,
    actions: Vec<Vec<Vec<f64>>>,
}

#[test]
fn act_baseline_reproduces_lerobot_act_chunk() {
    let text = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/fixtures/lerobot_act_parity.json"
    ))
    .unwrap();
    let fixture: Fixture = serde_json::from_str(&text).unwrap();
    let c = &fixture.config;
    let config = ModelConfig {
        dim_model: c.dim_model,
        n_heads: c.n_heads,
        dim_feedforward: c.dim_feedforward,
        n_encoder_layers: c.n_encoder_layers,
        n_decoder_layers: c.n_decoder_layers,
        n_vae_encoder_layers: c.n_vae_encoder_layers,
        latent_dim: c.latent_dim,
        chunk_size: c.chunk_size,
        image_height: c.image_height,
        image_width: c.image_width,
        dropout: 0.0,
        ..ModelConfig::preset(Preset::Paper, Variant::Act)
    };
    let dev = Device::Cpu;

    // LeRobot's tensors, by LeRobot's names, from the shared formula.
    let (_, shapes) = ActModel::init(&config, 0, &dev).unwrap();
    let mut lerobot: HashMap<String, Tensor> = HashMap::new();
    for (name, tensor) in shapes.tensors() {
        let (name, shape) = match name.as_str() {
            "model.gripper_head.weight" | "model.gripper_head.bias" => continue,
            "model.action_head.weight" => (name.clone(), vec![4, c.dim_model]),
            "model.action_head.bias" => (name.clone(), vec![4]),
            _ => (name.clone(), tensor.dims().to_vec()),
        };
        let value = if name == "model.vae_encoder_pos_enc" {
            tensor
        } else {
            Tensor::from_vec(hash_tensor(&name, &shape), shape.as_slice(), &dev).unwrap()
        };
        lerobot.insert(name, value);
    }
    // The names we produce are exactly LeRobot's state_dict keys.
    let ours: BTreeSet<&String> = lerobot.keys().collect();
    let theirs: BTreeSet<&String> = fixture.tensor_names.iter().collect();
    assert_eq!(ours, theirs);

    // The deployment path: BN folded into the convs, im2col convolution, transposed matrices.
    let mut builder = Builder::load(import_act_tensors(lerobot).unwrap(), &dev).for_inference();
    let model = ActModel::build(&config, &mut builder).unwrap();
    let store = builder.finish().unwrap();
    // Frozen BN tensors are buffers on both sides, so the trainable counts agree exactly.
    assert_eq!(store.trainable_count(), fixture.parameter_count);

    let shape = (c.batch, 3, c.image_height, c.image_width);
    let n = c.batch * 3 * c.image_height * c.image_width;
    let eye = |name: &str| {
        let raw: Vec<f32> = hash_uniform(name, n)
            .into_iter()
            .map(|u| u as f32)
            .collect();
        model
            .normalize_images(&Tensor::from_vec(raw, shape, &dev).unwrap())
            .unwrap()
    };
    let out = model
        .forward(
            &eye("input.left"),
            &eye("input.right"),
            None,
            &mut Mode::inference(),
        )
        .unwrap();
    let actions: Vec<Vec<Vec<f32>>> = out.head.actions.to_vec3().unwrap();
    let gripper: Vec<Vec<f32>> = out.head.gripper_logit.unwrap().to_vec2().unwrap();
    let mut max_err = 0f64;
    for (b, chunk) in fixture.actions.iter().enumerate() {
        for (j, step) in chunk.iter().enumerate() {
            let ours = [
                actions[b][j][0],
                actions[b][j][1],
                actions[b][j][2],
                gripper[b][j],
            ];
            for (o, t) in ours.iter().zip(step) {
                max_err = max_err.max((f64::from(*o) - t).abs());
            }
        }
    }
    println!("max abs error against LeRobot: {max_err:.3e}");
    assert!(max_err <= 1e-4, "max abs error {max_err}");
}
