//! One module per command family; `main.rs` only parses and dispatches.
//!
//! * [`models`]: `models info|init`, `infer`, `train`, `phasenet train`, `dataset`, `bench infer`.
//! * [`sim`]: `generate`, `sim render|bench|expert`.
//! * [`eval`]: `eval`, `eval merge`, `eval compare`.
//! * [`plot`]: `plot training|scaling|gate` (the figures of docs/results.md); [`saliency`]:
//!   `saliency` (AblationCAM overlays for `/review`).
//! * [`rig`]: `rig check`, `bench loop`, `bench deadman` (the live loop on a rig).
//! * [`serve`]: `serve` (console, API and the live loop); [`audit`]: `audit`.
//! * [`bench_stream`]: `bench stream` (many viewers on a live server, measured from outside).
//! * [`users`]: `users add|list|remove`; [`robot`]: `ursim`, `calibrate`.

pub mod audit;
pub mod bench_audit;
pub mod bench_stream;
pub mod eval;
pub mod models;
pub mod plot;
pub mod rig;
pub mod robot;
pub mod saliency;
pub mod serve;
pub mod sim;
pub mod users;

/// Resolves on Ctrl-C or SIGTERM.
pub(crate) async fn shutdown_signal() {
    let ctrl_c = async {
        if let Err(error) = tokio::signal::ctrl_c().await {
            tracing::error!(%error, "cannot listen for Ctrl-C");
            std::future::pending::<()>().await;
        }
    };
    #[cfg(unix)]
    let terminate = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut signal) => {
                signal.recv().await;
            }
            Err(error) => {
                tracing::error!(%error, "cannot listen for SIGTERM");
                std::future::pending::<()>().await;
            }
        }
    };
    #[cfg(not(unix))]
    let terminate = std::future::pending::<()>();
    tokio::select! {
        () = ctrl_c => {}
        () = terminate => {}
    }
}
