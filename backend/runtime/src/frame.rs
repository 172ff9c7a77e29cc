//! A stereo frame as the policy stage receives it.

use image::RgbImage;
use surgmoe_sim::world::World;

use crate::clock::Stamp;

/// One stereo pair, stamped with its capture time on the loop's clock.
#[derive(Debug, Clone)]
pub struct Frame {
    /// Frame counter of the source, from 0.
    pub index: u64,
    /// When the pair was captured (rendered, grabbed or replayed).
    pub at: Stamp,
    /// The two eyes at the policy's input size; absent when the policy needs no images (the
    /// scripted expert), so evaluation of the expert does not pay for rendering.
    pub left: Option<RgbImage>,
    pub right: Option<RgbImage>,
    /// The phantom's state at capture: privileged information that only the scripted expert
    /// reads (a learned policy sees the images only).
    pub world: Option<Box<World>>,
}

impl Frame {
    /// A camera's stereo pair (no simulated state).
    pub fn stereo(index: u64, at: Stamp, left: RgbImage, right: RgbImage) -> Frame {
        Frame {
            index,
            at,
            left: Some(left),
            right: Some(right),
            world: None,
        }
    }
}
