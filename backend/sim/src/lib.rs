//! surgmoe-sim: the simulated laparoscopic phantom.
//!
//! The XPBD bowel (`xpbd`), the world with its instruments (`world`, `grasp`), the wgpu stereo
//! endoscope (`render`), the scripted expert (`expert`, `episode`), the per-sub-task success
//! monitor (`success`), the automatic labeller (`labels`) and the true phase read off the state
//! (`truth`). The runtime (`surgmoe-runtime`) drives all of it as the phantom rig.

pub mod episode;
pub mod evaluate;
pub mod expert;
pub mod grasp;
pub mod labels;
pub mod metrics;
pub mod render;
pub mod scene;
pub mod success;
pub mod truth;
pub mod world;
pub mod xpbd;

/// Distance between the two camera centres of the stereo endoscope, metres.
pub const STEREO_BASELINE_M: f64 = 0.005;
