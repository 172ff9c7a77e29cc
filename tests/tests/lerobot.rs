//! LeRobot itself reads what we write (when its virtualenv is installed; see
//! `surgmoe_e2e::lerobot_python`): our checkpoints' processors, and an ACT checkpoint exported
//! with `surgmoe models export-lerobot`, which `ACTPolicy.from_pretrained` loads and runs to the
//! chunk we predict.

use anyhow::ensure;

#[test]
fn lerobot_loads_the_processors_of_checkpoints_we_write() -> anyhow::Result<()> {
    let Some(python) = surgmoe_e2e::lerobot_python() else {
        eprintln!("LeRobot is not installed here: the processor round trip is not checked");
        return Ok(());
    };
    let dir = tempfile::tempdir()?;
    for (name, flags) in [("moe", &[][..]), ("act", &["--act"][..])] {
        let checkpoint = dir.path().join(name);
        let output = std::process::Command::new(surgmoe_e2e::surgmoe_binary()?)
            .args([
                "models",
                "init",
                "--preset",
                "tiny",
                "--action-std",
                "0.001",
            ])
            .args(flags)
            .arg("--out")
            .arg(&checkpoint)
            .output()?;
        ensure!(
            output.status.success(),
            "{}",
            String::from_utf8_lossy(&output.stderr)
        );
        let output = std::process::Command::new(&python)
            .arg(surgmoe_e2e::repo_root().join("scripts/check_lerobot_checkpoint.py"))
            .arg(&checkpoint)
            .output()?;
        let stdout = String::from_utf8_lossy(&output.stdout);
        ensure!(
            output.status.success() && stdout.starts_with("ok:"),
            "LeRobot cannot use the {name} checkpoint's processors: {stdout}{}",
            String::from_utf8_lossy(&output.stderr)
        );
    }
    Ok(())
}

#[test]
fn lerobot_act_policy_loads_an_act_checkpoint_we_export_and_predicts_what_we_do()
-> anyhow::Result<()> {
    use candle_core::{Device, Tensor};
    use surgmoe_models::act::ActModel;
    use surgmoe_models::checkpoint::{self, ActionStats};
    use surgmoe_models::config::{ModelConfig, Preset, Variant};
    use surgmoe_models::layers::Mode;

    let Some(python) = surgmoe_e2e::lerobot_python() else {
        eprintln!("LeRobot is not installed here: ACTPolicy.from_pretrained is not checked");
        return Ok(());
    };
    let dir = tempfile::tempdir()?;
    // ResNet-18's widths (what LeRobot builds) with a small transformer, random weights.
    let config = ModelConfig {
        dim_model: 32,
        n_heads: 4,
        dim_feedforward: 64,
        n_encoder_layers: 2,
        n_decoder_layers: 1,
        n_vae_encoder_layers: 1,
        latent_dim: 8,
        chunk_size: 6,
        image_height: 64,
        image_width: 96,
        ..ModelConfig::preset(Preset::Paper, Variant::Act)
    };
    let (_, store) = ActModel::init(&config, 4, &Device::Cpu)?;
    let ours = dir.path().join("ours");
    checkpoint::save(&ours, &config, &store, &ActionStats::identity(3))?;
    let model = checkpoint::load(&ours, &Device::Cpu)?.model;
    let left = Tensor::randn(0f32, 1.0, (2, 3, 64, 96), &Device::Cpu)?;
    let right = Tensor::randn(0f32, 1.0, (2, 3, 64, 96), &Device::Cpu)?;
    let head = model
        .forward(&left, &right, None, &mut Mode::inference())?
        .head;
    let logit = head
        .gripper_logit
        .ok_or_else(|| anyhow::anyhow!("ACT has a gripper logit"))?;
    let chunk = Tensor::cat(&[&head.actions, &logit.unsqueeze(2)?], 2)?;
    let nested = |t: &Tensor| -> anyhow::Result<serde_json::Value> {
        let (b, c, h, w) = t.dims4()?;
        let flat: Vec<f32> = t.flatten_all()?.to_vec1()?;
        let mut out = Vec::with_capacity(b);
        for i in 0..b {
            let mut channels = Vec::with_capacity(c);
            for j in 0..c {
                let rows: Vec<Vec<f32>> = (0..h)
                    .map(|y| {
                        let start = ((i * c + j) * h + y) * w;
                        flat[start..start + w].to_vec()
                    })
                    .collect();
                channels.push(rows);
            }
            out.push(channels);
        }
        Ok(serde_json::to_value(out)?)
    };
    let case = serde_json::json!({
        "left": nested(&left)?,
        "right": nested(&right)?,
        "chunk": chunk.to_vec3::<f32>()?,
    });
    let case_path = dir.path().join("case.json");
    std::fs::write(&case_path, serde_json::to_vec(&case)?)?;
    let exported = dir.path().join("lerobot");
    let output = std::process::Command::new(surgmoe_e2e::surgmoe_binary()?)
        .args(["models", "export-lerobot", "--checkpoint"])
        .arg(&ours)
        .arg("--out")
        .arg(&exported)
        .output()?;
    ensure!(
        output.status.success(),
        "{}",
        String::from_utf8_lossy(&output.stderr)
    );
    let output = std::process::Command::new(&python)
        .arg(surgmoe_e2e::repo_root().join("scripts/check_lerobot_act_load.py"))
        .arg(&exported)
        .arg(&case_path)
        .output()?;
    let stdout = String::from_utf8_lossy(&output.stdout);
    // LeRobot prints its own line ("Loading weights from local directory") first.
    let verdict = stdout.lines().find(|l| l.starts_with("ok:"));
    ensure!(
        output.status.success() && verdict.is_some(),
        "LeRobot: {stdout}{}",
        String::from_utf8_lossy(&output.stderr)
    );
    eprintln!("{}", verdict.unwrap_or_default());
    Ok(())
}
