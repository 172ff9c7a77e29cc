//! Helpers shared by the tests that run the real `surgmoe` binary.
#![allow(
    dead_code,
    reason = "each test binary compiles this module and uses only part of it"
)]

use std::process::{Command, Output};

/// Runs `surgmoe ARGS` with backtraces on: operator-facing errors must stay one clear line
/// even then.
pub fn surgmoe(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_surgmoe"))
        .args(args)
        .env("RUST_LOG", "warn")
        .env("RUST_BACKTRACE", "1")
        .output()
        .expect("the surgmoe binary runs")
}

/// The standard output of a run that must have succeeded (its stderr otherwise).
pub fn stdout(output: &Output) -> String {
    assert!(
        output.status.success(),
        "{}",
        String::from_utf8_lossy(&output.stderr)
    );
    String::from_utf8_lossy(&output.stdout).into_owned()
}
