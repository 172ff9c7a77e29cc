//! surgmoe-sim: the simulated laparoscopic phantom.
//!
//! The XPBD chain the bowel is made of is here (`xpbd`); rendering, the instruments, the scripted
//! expert and the success metrics arrive with the rest of the phantom issue. The stereo
//! endoscope's nominal geometry (DESIGN.md §5) is fixed here already.

pub mod episode;
pub mod evaluate;
pub mod expert;
pub mod grasp;
pub mod labels;
pub mod metrics;
pub mod render;
pub mod scene;
pub mod success;
pub mod world;
pub mod xpbd;

/// Distance between the two camera centres of the stereo endoscope, metres.
pub const STEREO_BASELINE_M: f64 = 0.005;
