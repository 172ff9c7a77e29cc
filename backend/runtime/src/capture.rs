//! Stereo capture through GStreamer: the UR5e rig's endoscope.
//!
//! The user gives the source part of a pipeline (`v4l2src device=/dev/video0 ! …`, a capture
//! card, `videotestsrc` in CI); we append the conversion to RGB at the policy's size and an
//! `appsink` that keeps only the newest buffer (`max-buffers=1 drop=true`), so a slow consumer
//! never queues frames. Two layouts:
//! - **side by side**: one source delivering left | right in one image, split here;
//! - **two sources**: one pipeline per eye; a frame is a pair of the newest buffers.
//!
//! Errors on the pipeline's bus (a device unplugged, a caps mismatch) end the capture with an
//! error; the live loop then stops getting frames and the supervisor's camera-stall rule faults
//! the roll-out.

use std::time::Duration;

use gstreamer as gst;
use gstreamer::prelude::*;
use gstreamer_app::AppSink;
use image::RgbImage;

use crate::clock::Stamp;
use crate::frame::Frame;
use crate::rig::{Camera, RigError};

/// How the two eyes arrive.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum StereoLayout {
    /// One source, left | right side by side.
    SideBySide(String),
    /// One source per eye.
    TwoSources { left: String, right: String },
}

impl StereoLayout {
    /// From the command line: `--camera` alone is side by side, with `--camera-right` it is
    /// the left eye's pipeline.
    pub fn from_args(camera: &str, camera_right: Option<&str>) -> StereoLayout {
        match camera_right {
            Some(right) => StereoLayout::TwoSources {
                left: camera.to_owned(),
                right: right.to_owned(),
            },
            None => StereoLayout::SideBySide(camera.to_owned()),
        }
    }
}

#[derive(Debug)]
struct Eye {
    pipeline: gst::Pipeline,
    sink: AppSink,
    width: u32,
    height: u32,
}

fn camera_error(what: impl std::fmt::Display) -> RigError {
    RigError::Camera(what.to_string())
}

impl Eye {
    fn open(source: &str, width: u32, height: u32) -> Result<Eye, RigError> {
        if source.contains("appsink") {
            return Err(camera_error(
                "give only the source part of the pipeline; surgmoe appends the conversion and the appsink",
            ));
        }
        let description = format!(
            "{source} ! videoconvert ! videoscale ! video/x-raw,format=RGB,width={width},height={height} ! appsink name=surgmoe_sink max-buffers=1 drop=true sync=false"
        );
        let element = gst::parse::launch(&description)
            .map_err(|e| camera_error(format!("the pipeline {source:?} does not parse: {e}")))?;
        let pipeline = element
            .downcast::<gst::Pipeline>()
            .map_err(|_| camera_error("the description is not a pipeline"))?;
        let sink = pipeline
            .by_name("surgmoe_sink")
            .and_then(|e| e.downcast::<AppSink>().ok())
            .ok_or_else(|| camera_error("the appsink is missing"))?;
        pipeline
            .set_state(gst::State::Playing)
            .map_err(|e| camera_error(format!("the pipeline {source:?} does not start: {e}")))?;
        Ok(Eye {
            pipeline,
            sink,
            width,
            height,
        })
    }

    /// The bus's first error, if any.
    fn bus_error(&self) -> Option<RigError> {
        let bus = self.pipeline.bus()?;
        while let Some(message) = bus.pop() {
            if let gst::MessageView::Error(error) = message.view() {
                return Some(camera_error(format!(
                    "capture failed: {} ({})",
                    error.error(),
                    error.debug().unwrap_or_default()
                )));
            }
        }
        None
    }

    /// The newest image, waiting up to `timeout`.
    fn pull(&self, timeout: Duration) -> Result<Option<RgbImage>, RigError> {
        if let Some(error) = self.bus_error() {
            return Err(error);
        }
        let nanos = u64::try_from(timeout.as_nanos()).unwrap_or(u64::MAX);
        let Some(sample) = self
            .sink
            .try_pull_sample(gst::ClockTime::from_nseconds(nanos))
        else {
            if self.sink.is_eos() {
                return Err(camera_error("the capture reached its end of stream"));
            }
            return Ok(None);
        };
        let buffer = sample
            .buffer()
            .ok_or_else(|| camera_error("a sample without a buffer"))?;
        let map = buffer
            .map_readable()
            .map_err(|_| camera_error("cannot read a captured buffer"))?;
        let (w, h) = (self.width as usize, self.height as usize);
        let row = w * 3;
        // RGB rows may be padded to 4 bytes; the stride is what the buffer holds per row.
        let stride = map.len() / h.max(1);
        if stride < row {
            return Err(camera_error(format!(
                "a captured buffer of {} bytes is too small for {w}x{h} RGB",
                map.len()
            )));
        }
        let mut pixels = Vec::with_capacity(row * h);
        for y in 0..h {
            pixels.extend_from_slice(&map[y * stride..y * stride + row]);
        }
        Ok(RgbImage::from_raw(self.width, self.height, pixels))
    }
}

impl Drop for Eye {
    fn drop(&mut self) {
        let _ = self.pipeline.set_state(gst::State::Null);
    }
}

/// The GStreamer stereo camera.
#[derive(Debug)]
pub struct GstCamera {
    layout: Layout,
    next: u64,
}

#[derive(Debug)]
enum Layout {
    SideBySide(Eye),
    Two { left: Eye, right: Eye },
}

impl GstCamera {
    /// Starts the pipelines; frames come at `width` x `height` per eye.
    pub fn open(layout: &StereoLayout, width: u32, height: u32) -> Result<GstCamera, RigError> {
        gst::init().map_err(|e| camera_error(format!("GStreamer does not initialise: {e}")))?;
        let layout = match layout {
            StereoLayout::SideBySide(source) => {
                Layout::SideBySide(Eye::open(source, 2 * width, height)?)
            }
            StereoLayout::TwoSources { left, right } => Layout::Two {
                left: Eye::open(left, width, height)?,
                right: Eye::open(right, width, height)?,
            },
        };
        Ok(GstCamera { layout, next: 0 })
    }
}

fn split(image: &RgbImage) -> (RgbImage, RgbImage) {
    let (w, h) = (image.width() / 2, image.height());
    let left = image::imageops::crop_imm(image, 0, 0, w, h).to_image();
    let right = image::imageops::crop_imm(image, w, 0, w, h).to_image();
    (left, right)
}

impl Camera for GstCamera {
    fn next_frame(
        &mut self,
        timeout: Duration,
        now: &dyn Fn() -> Stamp,
    ) -> Result<Option<Frame>, RigError> {
        let pair = match &self.layout {
            Layout::SideBySide(eye) => eye.pull(timeout)?.map(|image| split(&image)),
            Layout::Two { left, right } => match left.pull(timeout)? {
                Some(l) => right.pull(timeout)?.map(|r| (l, r)),
                None => None,
            },
        };
        let Some((left, right)) = pair else {
            return Ok(None);
        };
        let frame = Frame::stereo(self.next, now(), left, right);
        self.next += 1;
        Ok(Some(frame))
    }
}
