//! Stereo capture through GStreamer: the UR5e rig's endoscope.
//!
//! The user gives the source part of a pipeline (`v4l2src device=/dev/video0 ! …`, a capture
//! card, `videotestsrc` in CI); we append the conversion to RGB at the policy's size and an
//! `appsink` that keeps only the newest buffer (`max-buffers=1 drop=true`), so a slow consumer
//! never queues frames. With a display view, the converted capture is teed: one branch scaled to
//! the policy's size, one at the capture's own resolution for people (one capture, one
//! conversion, two branches). Two layouts:
//! - **side by side**: one source delivering left | right in one image, split here;
//! - **two sources**: one pipeline per eye; a frame is a pair of the newest buffers.
//!
//! Errors on the pipeline's bus (a device unplugged, a caps mismatch) end the capture with an
//! error; the live loop then stops getting frames and the supervisor's camera-stall rule faults
//! the roll-out.

use std::sync::Arc;
use std::time::Duration;

use gstreamer as gst;
use gstreamer::prelude::*;
use gstreamer_app::AppSink;
use image::RgbImage;

use crate::clock::Stamp;
use crate::frame::{Eyes, Frame};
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
    /// The full-resolution branch for people, where the camera has one.
    display: Option<AppSink>,
    width: u32,
    height: u32,
}

fn camera_error(what: impl std::fmt::Display) -> RigError {
    RigError::Camera(what.to_string())
}

/// An appsink that keeps only the newest buffer, so a slow consumer never queues frames.
const NEWEST_ONLY: &str = "max-buffers=1 drop=true sync=false";

impl Eye {
    /// One capture, converted to RGB once; with `display`, a tee splits it into the policy's
    /// branch (scaled to its input size) and the display branch (the capture's own resolution).
    /// Each branch has a one-buffer leaky queue, so the slower one never holds up the other.
    fn open(source: &str, width: u32, height: u32, display: bool) -> Result<Eye, RigError> {
        if source.contains("appsink") {
            return Err(camera_error(
                "give only the source part of the pipeline; surgmoe appends the conversion and the appsink",
            ));
        }
        let policy_branch = format!(
            "videoscale ! video/x-raw,format=RGB,width={width},height={height} ! appsink name=surgmoe_sink {NEWEST_ONLY}"
        );
        let description = if display {
            format!(
                "{source} ! videoconvert ! video/x-raw,format=RGB ! tee name=surgmoe_tee \
                 surgmoe_tee. ! queue leaky=downstream max-size-buffers=1 ! {policy_branch} \
                 surgmoe_tee. ! queue leaky=downstream max-size-buffers=1 ! appsink name=surgmoe_display {NEWEST_ONLY}"
            )
        } else {
            format!("{source} ! videoconvert ! {policy_branch}")
        };
        let element = gst::parse::launch(&description)
            .map_err(|e| camera_error(format!("the pipeline {source:?} does not parse: {e}")))?;
        let pipeline = element
            .downcast::<gst::Pipeline>()
            .map_err(|_| camera_error("the description is not a pipeline"))?;
        let sink_named = |name: &str| {
            pipeline
                .by_name(name)
                .and_then(|e| e.downcast::<AppSink>().ok())
                .ok_or_else(|| camera_error(format!("the appsink {name} is missing")))
        };
        let sink = sink_named("surgmoe_sink")?;
        let display = if display {
            Some(sink_named("surgmoe_display")?)
        } else {
            None
        };
        pipeline
            .set_state(gst::State::Playing)
            .map_err(|e| camera_error(format!("the pipeline {source:?} does not start: {e}")))?;
        Ok(Eye {
            pipeline,
            sink,
            display,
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

    /// The newest image at the policy's size, waiting up to `timeout`.
    fn pull(&self, timeout: Duration) -> Result<Option<RgbImage>, RigError> {
        if let Some(error) = self.bus_error() {
            return Err(error);
        }
        pull_rgb(&self.sink, timeout, Some((self.width, self.height)))
    }

    /// The newest image of the display branch at the capture's resolution, waiting up to
    /// `timeout`; `None` without a display branch or when none came in time.
    fn pull_display(&self, timeout: Duration) -> Result<Option<RgbImage>, RigError> {
        match &self.display {
            Some(sink) => pull_rgb(sink, timeout, None),
            None => Ok(None),
        }
    }
}

/// The newest RGB sample of `sink` as an image: of `size`, or of the size its caps say.
fn pull_rgb(
    sink: &AppSink,
    timeout: Duration,
    size: Option<(u32, u32)>,
) -> Result<Option<RgbImage>, RigError> {
    let nanos = u64::try_from(timeout.as_nanos()).unwrap_or(u64::MAX);
    let Some(sample) = sink.try_pull_sample(gst::ClockTime::from_nseconds(nanos)) else {
        if sink.is_eos() {
            return Err(camera_error("the capture reached its end of stream"));
        }
        return Ok(None);
    };
    let (width, height) = match size {
        Some(size) => size,
        None => sample
            .caps()
            .and_then(|caps| caps.structure(0))
            .and_then(|s| {
                let side = |name: &str| u32::try_from(s.get::<i32>(name).ok()?).ok();
                Some((side("width")?, side("height")?))
            })
            .ok_or_else(|| camera_error("a display sample without a width and height"))?,
    };
    let buffer = sample
        .buffer()
        .ok_or_else(|| camera_error("a sample without a buffer"))?;
    let map = buffer
        .map_readable()
        .map_err(|_| camera_error("cannot read a captured buffer"))?;
    let (w, h) = (width as usize, height as usize);
    let row = w * 3;
    // RGB rows may be padded to 4 bytes; the stride is what the buffer holds per row.
    let stride = map.len() / h.max(1);
    if stride < row || h == 0 {
        return Err(camera_error(format!(
            "a captured buffer of {} bytes is too small for {w}x{h} RGB",
            map.len()
        )));
    }
    let mut pixels = Vec::with_capacity(row * h);
    for y in 0..h {
        pixels.extend_from_slice(&map[y * stride..y * stride + row]);
    }
    Ok(RgbImage::from_raw(width, height, pixels))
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
    /// The newest display pair: a frame whose display buffer has not arrived yet shows this one
    /// (the stream keeps its size), and the policy's frame never waits for it.
    last_display: Option<Arc<Eyes>>,
}

#[derive(Debug)]
enum Layout {
    SideBySide(Eye),
    Two { left: Eye, right: Eye },
}

impl GstCamera {
    /// Starts the pipelines; frames come at `width` x `height` per eye for the policy and, with
    /// `display`, at the capture's own resolution for people as well (one capture, two
    /// branches).
    pub fn open(
        layout: &StereoLayout,
        width: u32,
        height: u32,
        display: bool,
    ) -> Result<GstCamera, RigError> {
        gst::init().map_err(|e| camera_error(format!("GStreamer does not initialise: {e}")))?;
        let layout = match layout {
            StereoLayout::SideBySide(source) => {
                Layout::SideBySide(Eye::open(source, 2 * width, height, display)?)
            }
            StereoLayout::TwoSources { left, right } => Layout::Two {
                left: Eye::open(left, width, height, display)?,
                right: Eye::open(right, width, height, display)?,
            },
        };
        Ok(GstCamera {
            layout,
            next: 0,
            last_display: None,
        })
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
        let at = now();
        // The display branch carries the same buffers; it is taken as it is now, without
        // waiting, so the policy's frame is never held up by it.
        let display = match &self.layout {
            Layout::SideBySide(eye) => eye.pull_display(Duration::ZERO)?.map(|image| split(&image)),
            Layout::Two { left, right } => match left.pull_display(Duration::ZERO)? {
                Some(l) => right.pull_display(Duration::ZERO)?.map(|r| (l, r)),
                None => None,
            },
        };
        if let Some((left, right)) = display {
            self.last_display = Some(Arc::new(Eyes {
                index: self.next,
                at,
                left,
                right,
            }));
        }
        let mut frame = Frame::stereo(self.next, at, left, right);
        frame.display = self.last_display.clone();
        self.next += 1;
        Ok(Some(frame))
    }
}
