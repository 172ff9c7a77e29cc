//! surgmoe-sim: the simulated laparoscopic phantom.
//!
//! Physics, rendering, the scripted expert and the success metrics arrive with the phantom issue.
//! The stereo endoscope's nominal geometry (DESIGN.md §5) is fixed here already.

/// Distance between the two camera centres of the stereo endoscope, metres.
pub const STEREO_BASELINE_M: f64 = 0.005;
