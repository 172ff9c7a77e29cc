//! The `surgmoe` command line refuses to start with a clear message when it cannot work.
#![allow(
    clippy::unwrap_used,
    reason = "test helpers fail the test on setup errors"
)]

use std::net::TcpListener;
use std::process::{Command, Output};

fn surgmoe(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_surgmoe"))
        .args(args)
        .env("RUST_LOG", "warn")
        // Operator-facing errors stay one clear line even where backtraces are switched on.
        .env("RUST_BACKTRACE", "1")
        .output()
        .expect("the surgmoe binary runs")
}

fn built_static_dir() -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    std::fs::create_dir(dir.path().join("pkg")).unwrap();
    for file in surgmoe_server::serve::FRONTEND_FILES {
        std::fs::write(dir.path().join(file), b"x").unwrap();
    }
    dir
}

#[test]
fn refuses_to_serve_an_unbuilt_console() {
    let empty = tempfile::tempdir().unwrap();
    let output = surgmoe(&[
        "serve",
        "--bind",
        "127.0.0.1:0",
        "--static-dir",
        &empty.path().to_string_lossy(),
    ]);
    assert!(!output.status.success());
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(
        stderr.starts_with("surgmoe: error: the console is not built"),
        "{stderr}"
    );
    assert!(stderr.contains("scripts/build-frontend"), "{stderr}");
    assert_eq!(
        stderr.trim().lines().count(),
        1,
        "one line, no backtrace: {stderr}"
    );
    assert!(
        output.stdout.is_empty(),
        "no URL is printed for a server that is not running"
    );
}

#[test]
fn refuses_a_port_that_is_taken() {
    let holder = TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = holder.local_addr().unwrap().to_string();
    let dir = built_static_dir();
    let output = surgmoe(&[
        "serve",
        "--bind",
        &addr,
        "--static-dir",
        &dir.path().to_string_lossy(),
    ]);
    assert!(!output.status.success());
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(
        stderr.contains(&format!("address {addr} is already in use")),
        "{stderr}"
    );
    assert!(stderr.contains("--bind"), "{stderr}");
}

#[test]
fn rejects_a_malformed_bind_address() {
    let output = surgmoe(&["serve", "--bind", "localhost:notaport"]);
    assert!(!output.status.success());
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(stderr.contains("--bind"), "{stderr}");
}

#[test]
fn help_names_the_serve_command() {
    let output = surgmoe(&["--help"]);
    assert!(output.status.success());
    assert!(String::from_utf8_lossy(&output.stdout).contains("serve"));
}
