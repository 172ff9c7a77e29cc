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

pub mod audit;
pub mod bench_stream;
pub mod eval;
pub mod models;
pub mod plot;
pub mod rig;
pub mod saliency;
pub mod serve;
pub mod sim;
