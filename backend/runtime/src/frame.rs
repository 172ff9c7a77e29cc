//! A stereo frame as the policy stage receives it.

use std::sync::Arc;

use image::RgbImage;
use surgmoe_sim::world::World;

use crate::clock::Stamp;

/// Both eyes of the display view, at its own size.
#[derive(Debug, Clone)]
pub struct Eyes {
    /// The index of the frame they show (a display rendered on its own thread may be a frame
    /// behind the policy's, and may be repeated while the next is rendered).
    pub index: u64,
    /// When the world or the capture they show was taken, on the loop's clock.
    pub at: Stamp,
    pub left: RgbImage,
    pub right: RgbImage,
}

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
    /// The view for people, at the display size (the console's stream): where the rig makes
    /// one (the phantom's display thread while someone watches, the camera's full-resolution
    /// branch); absent otherwise, and then people see the policy's input.
    pub display: Option<Arc<Eyes>>,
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
            display: None,
            world: None,
        }
    }

    /// The eyes people see: the display view where there is one, the policy's input otherwise.
    pub fn shown_eyes(&self) -> Option<(&RgbImage, &RgbImage)> {
        match &self.display {
            Some(display) => Some((&display.left, &display.right)),
            None => Some((self.left.as_ref()?, self.right.as_ref()?)),
        }
    }

    /// The policy's input, where the frame has images.
    pub fn policy_eyes(&self) -> Option<(&RgbImage, &RgbImage)> {
        Some((self.left.as_ref()?, self.right.as_ref()?))
    }
}

/// One image as JPEG at `quality` (1-100).
///
/// Here rather than at the callers: the encoder is generic, so it is compiled where it is
/// instantiated, and this crate is optimised in the dev profile the demo and the tests run
/// (instantiated in the server, unoptimised, a 320x240 pair took 35 ms instead of a few).
pub fn encode_jpeg(image: &RgbImage, quality: u8) -> Result<Vec<u8>, image::ImageError> {
    let mut out = Vec::with_capacity(16 * 1024);
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, quality).encode_image(image)?;
    Ok(out)
}
