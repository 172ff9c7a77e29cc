//! LeRobot itself reads what we write (when its virtualenv is installed; see
//! `surgmoe_e2e::lerobot_python`).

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
