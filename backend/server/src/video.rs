//! The H.264 encoder of `/ws/stream` (GStreamer's `x264enc`): both eyes side by side in one
//! picture, constant bitrate under a cap, no B-frames, zero-latency tuning (one access unit out
//! for each picture in, nothing held back), a key frame every two seconds and whenever a viewer
//! joins. One encoder per bitrate rung somebody watches (`hub.rs`); it runs on the blocking pool,
//! beside the JPEG encoding, never on the loop's threads.

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};

use bytes::Bytes;
use gstreamer as gst;
use gstreamer::prelude::*;
use gstreamer_app::{AppSink, AppSrc};
use image::RgbImage;
use surgmoe_shared::StereoVideoFrame;
use tokio::sync::broadcast;

/// How long one picture may take to come out of the encoder before the stream gives up on it.
const ENCODE_TIMEOUT_MS: u64 = 1000;

/// Why the encoder could not start or could not encode a picture.
#[derive(Debug, thiserror::Error)]
pub enum VideoError {
    #[error(
        "this server has no H.264 encoder: GStreamer's x264enc is missing (Debian: gstreamer1.0-plugins-ugly)"
    )]
    NoEncoder,
    #[error("this server streams JPEG only (serve --stream-h264 off)")]
    Disabled,
    #[error("{0}")]
    Unavailable(String),
    #[error("GStreamer does not initialise: {0}")]
    Init(String),
    #[error("the H.264 pipeline does not start: {0}")]
    Pipeline(String),
    #[error(
        "a stereo picture of {width}x{height} per eye is too large for the H.264 level the console decodes"
    )]
    TooLarge { width: u32, height: u32 },
    #[error("the eyes differ in size ({left:?} and {right:?})")]
    EyesDiffer { left: (u32, u32), right: (u32, u32) },
    #[error("the H.264 encoder failed: {0}")]
    Encode(String),
}

/// Whether this server can encode H.264 (GStreamer initialises and has `x264enc`).
pub fn h264_available() -> bool {
    gst::init().is_ok() && gst::ElementFactory::find("x264enc").is_some()
}

/// One encoded picture.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct AccessUnit {
    /// Annex B byte stream: SPS and PPS in-band before each key frame.
    pub bytes: Vec<u8>,
    pub key: bool,
    /// Per eye, as encoded (an odd size loses its last row or column).
    pub width: u32,
    pub height: u32,
}

/// An H.264 stream of stereo pictures of one size at one bitrate cap.
#[derive(Debug)]
pub struct H264Encoder {
    pipeline: gst::Pipeline,
    src: AppSrc,
    sink: AppSink,
    /// Per eye, even.
    width: u32,
    height: u32,
    fps: u32,
    kbps: u32,
    pictures: u64,
}

impl H264Encoder {
    /// A stream for eyes of `width` x `height` (odd sizes are cut to even) coming `fps` times a
    /// second, encoded at `kbps` kbit/s.
    pub fn new(width: u32, height: u32, fps: u32, kbps: u32) -> Result<H264Encoder, VideoError> {
        gst::init().map_err(|e| VideoError::Init(e.to_string()))?;
        if gst::ElementFactory::find("x264enc").is_none() {
            return Err(VideoError::NoEncoder);
        }
        let (width, height) = (width & !1, height & !1);
        if width == 0 || height == 0 || !surgmoe_shared::video::fits_h264_level(width, height) {
            return Err(VideoError::TooLarge { width, height });
        }
        let fps = fps.clamp(1, 60);
        // A cap the encoder keeps over any second: a VBV buffer of one second at the cap, and
        // key frames (the largest pictures) every two seconds.
        let description = format!(
            "appsrc name=src is-live=true format=time do-timestamp=false \
               caps=video/x-raw,format=RGB,width={w},height={height},framerate={fps}/1 \
             ! videoconvert ! video/x-raw,format=I420 \
             ! x264enc name=enc tune=zerolatency speed-preset=ultrafast threads=1 \
               bitrate={kbps} vbv-buf-capacity=1000 key-int-max={key} bframes=0 \
             ! video/x-h264,stream-format=byte-stream,alignment=au,profile=constrained-baseline \
             ! appsink name=sink sync=false max-buffers=8",
            w = 2 * width,
            key = 2 * fps,
        );
        let pipeline = gst::parse::launch(&description)
            .map_err(|e| VideoError::Pipeline(e.to_string()))?
            .downcast::<gst::Pipeline>()
            .map_err(|_| VideoError::Pipeline("not a pipeline".to_owned()))?;
        let element = |name: &str| {
            pipeline
                .by_name(name)
                .ok_or_else(|| VideoError::Pipeline(format!("no element {name}")))
        };
        let src = element("src")?
            .downcast::<AppSrc>()
            .map_err(|_| VideoError::Pipeline("src is not an appsrc".to_owned()))?;
        let sink = element("sink")?
            .downcast::<AppSink>()
            .map_err(|_| VideoError::Pipeline("sink is not an appsink".to_owned()))?;
        pipeline
            .set_state(gst::State::Playing)
            .map_err(|e| VideoError::Pipeline(e.to_string()))?;
        Ok(H264Encoder {
            pipeline,
            src,
            sink,
            width,
            height,
            fps,
            kbps,
            pictures: 0,
        })
    }

    /// The bitrate cap, kbit/s.
    pub fn kbps(&self) -> u32 {
        self.kbps
    }

    /// Whether eyes of this size (before the cut to even) go into this stream.
    pub fn takes(&self, width: u32, height: u32) -> bool {
        (width & !1, height & !1) == (self.width, self.height)
    }

    /// The next picture is a key frame (a viewer joined, or one fell behind and lost frames).
    pub fn force_key_frame(&self) {
        let structure = gst::Structure::builder("GstForceKeyUnit")
            .field("all-headers", true)
            .build();
        // Serialized: it reaches the encoder ahead of the next picture.
        self.src
            .send_event(gst::event::CustomDownstream::new(structure));
    }

    /// Encodes one stereo pair into one access unit.
    pub fn encode(&mut self, left: &RgbImage, right: &RgbImage) -> Result<AccessUnit, VideoError> {
        if left.dimensions() != right.dimensions() {
            return Err(VideoError::EyesDiffer {
                left: left.dimensions(),
                right: right.dimensions(),
            });
        }
        if !self.takes(left.width(), left.height()) {
            return Err(VideoError::Encode(format!(
                "a {}x{} pair in a {}x{} stream",
                left.width(),
                left.height(),
                self.width,
                self.height
            )));
        }
        let (w, h) = (self.width as usize, self.height as usize);
        // GStreamer's RGB rows are padded to four bytes.
        let row = 2 * w * 3;
        let stride = row.div_ceil(4) * 4;
        let mut pixels = vec![0u8; stride * h];
        for y in 0..h {
            let out = &mut pixels[y * stride..y * stride + row];
            let (l, r) = out.split_at_mut(w * 3);
            let from = |image: &RgbImage| {
                let start = y * image.width() as usize * 3;
                start..start + w * 3
            };
            l.copy_from_slice(&left.as_raw()[from(left)]);
            r.copy_from_slice(&right.as_raw()[from(right)]);
        }
        let mut buffer = gst::Buffer::from_mut_slice(pixels);
        {
            let buffer = buffer
                .get_mut()
                .ok_or_else(|| VideoError::Encode("a shared buffer".to_owned()))?;
            let period = 1_000_000_000 / u64::from(self.fps);
            buffer.set_pts(gst::ClockTime::from_nseconds(self.pictures * period));
            buffer.set_duration(gst::ClockTime::from_nseconds(period));
        }
        self.pictures += 1;
        self.src
            .push_buffer(buffer)
            .map_err(|e| VideoError::Encode(format!("the encoder refused a picture: {e:?}")))?;
        let Some(sample) = self
            .sink
            .try_pull_sample(gst::ClockTime::from_mseconds(ENCODE_TIMEOUT_MS))
        else {
            return Err(VideoError::Encode(self.bus_error().unwrap_or_else(|| {
                format!("no access unit within {ENCODE_TIMEOUT_MS} ms")
            })));
        };
        let buffer = sample
            .buffer()
            .ok_or_else(|| VideoError::Encode("a sample without a buffer".to_owned()))?;
        let key = !buffer.flags().contains(gst::BufferFlags::DELTA_UNIT);
        let map = buffer
            .map_readable()
            .map_err(|_| VideoError::Encode("an unreadable access unit".to_owned()))?;
        Ok(AccessUnit {
            bytes: map.as_slice().to_vec(),
            key,
            width: self.width,
            height: self.height,
        })
    }

    fn bus_error(&self) -> Option<String> {
        let bus = self.pipeline.bus()?;
        while let Some(message) = bus.pop() {
            if let gst::MessageView::Error(error) = message.view() {
                return Some(format!(
                    "{} ({})",
                    error.error(),
                    error.debug().unwrap_or_default()
                ));
            }
        }
        None
    }
}

impl Drop for H264Encoder {
    fn drop(&mut self) {
        let _ = self.pipeline.set_state(gst::State::Null);
    }
}

/// Access units a viewer may fall behind by before it loses frames (then it waits for the next
/// key frame, which it asks for).
pub const VIDEO_QUEUE: usize = 16;

/// One access unit as it goes on the wire, to every viewer of its rung.
#[derive(Debug, Clone)]
pub struct VideoMessage {
    /// Counts the rung's access units: a viewer's gap in it is a lost frame.
    pub seq: u64,
    pub key: bool,
    pub bytes: Bytes,
}

/// A viewer's place on a rung: its access units, from the next key frame on.
#[derive(Debug)]
pub struct VideoSubscription {
    pub kbps: u32,
    pub units: broadcast::Receiver<VideoMessage>,
}

/// A lagging viewer asks for a key frame at most this often per rung: one chronically slow
/// viewer must not turn everybody's stream into key frames.
pub const KEY_REQUEST_INTERVAL: std::time::Duration = std::time::Duration::from_secs(1);

/// One bitrate rung: its encoder (locked only while it encodes) and its viewers' queue.
#[derive(Debug)]
struct Rung {
    kbps: u32,
    units: broadcast::Sender<VideoMessage>,
    /// A viewer joined or lost frames: the next picture is a key frame.
    key_wanted: AtomicBool,
    /// When a lagging viewer last asked for one.
    key_asked_at: Mutex<Option<std::time::Instant>>,
    encoder: Mutex<Option<H264Encoder>>,
    /// Access units handed to the viewers so far.
    seq: AtomicU64,
}

#[derive(Debug, Default)]
struct Rungs {
    by_kbps: BTreeMap<u32, (Arc<Rung>, usize)>,
}

/// The H.264 streams somebody watches: one encoder per bitrate rung, shared by its viewers,
/// started by the first viewer and stopped with the last. The map's lock is held only to join,
/// leave or list the rungs, never while a picture is encoded.
#[derive(Debug)]
pub struct VideoStreams {
    /// Why viewers cannot have H.264 here, if they cannot (set at start, or when the picture
    /// turns out too large for the level the console decodes).
    unavailable: Mutex<Option<String>>,
    fps: u32,
    rungs: Mutex<Rungs>,
}

impl VideoStreams {
    /// The streams of a server whose display frames come `fps` times a second; `enabled`:
    /// whether it offers H.264 at all.
    pub fn new(fps: u32, enabled: bool) -> VideoStreams {
        let unavailable = if !enabled {
            Some(VideoError::Disabled.to_string())
        } else if !h264_available() {
            Some(VideoError::NoEncoder.to_string())
        } else {
            None
        };
        VideoStreams {
            unavailable: Mutex::new(unavailable),
            fps,
            rungs: Mutex::new(Rungs::default()),
        }
    }

    /// The frame rate the encoders spend their caps over.
    pub fn fps(&self) -> u32 {
        self.fps
    }

    /// Whether viewers may have H.264 here.
    pub fn available(&self) -> bool {
        lock(&self.unavailable).is_none()
    }

    /// A new viewer of the `kbps` rung; its first access unit is a key frame.
    pub fn join(&self, kbps: u32) -> Result<VideoSubscription, VideoError> {
        if let Some(why) = lock(&self.unavailable).clone() {
            return Err(VideoError::Unavailable(why));
        }
        let mut rungs = lock(&self.rungs);
        let (rung, viewers) = rungs.by_kbps.entry(kbps).or_insert_with(|| {
            (
                Arc::new(Rung {
                    kbps,
                    units: broadcast::channel(VIDEO_QUEUE).0,
                    key_wanted: AtomicBool::new(true),
                    key_asked_at: Mutex::new(None),
                    encoder: Mutex::new(None),
                    seq: AtomicU64::new(0),
                }),
                0,
            )
        });
        *viewers += 1;
        rung.key_wanted.store(true, Ordering::Release);
        Ok(VideoSubscription {
            kbps,
            units: rung.units.subscribe(),
        })
    }

    /// A viewer of the `kbps` rung left; the last one stops its encoder (when the picture
    /// being encoded, if any, is done).
    pub fn leave(&self, kbps: u32) {
        let mut rungs = lock(&self.rungs);
        if let Some((_, viewers)) = rungs.by_kbps.get_mut(&kbps) {
            *viewers = viewers.saturating_sub(1);
            if *viewers == 0 {
                rungs.by_kbps.remove(&kbps);
            }
        }
    }

    /// A viewer of the `kbps` rung lost frames: a key frame soon (at most one asked for per
    /// [`KEY_REQUEST_INTERVAL`]; until then it waits for the stream's own).
    pub fn want_key_frame(&self, kbps: u32) {
        let Some(rung) = self.rung(kbps) else { return };
        let mut asked = lock(&rung.key_asked_at);
        let now = std::time::Instant::now();
        if asked.is_none_or(|at| now.duration_since(at) >= KEY_REQUEST_INTERVAL) {
            *asked = Some(now);
            rung.key_wanted.store(true, Ordering::Release);
        }
    }

    /// Access units the `kbps` rung has handed out (a viewer's lag is this less its last).
    pub fn seq(&self, kbps: u32) -> u64 {
        self.rung(kbps).map_or(0, |r| r.seq.load(Ordering::Relaxed))
    }

    fn rung(&self, kbps: u32) -> Option<Arc<Rung>> {
        lock(&self.rungs)
            .by_kbps
            .get(&kbps)
            .map(|(r, _)| Arc::clone(r))
    }

    /// Whether anybody watches an H.264 stream.
    pub fn watched(&self) -> bool {
        !lock(&self.rungs).by_kbps.is_empty()
    }

    /// Encodes one stereo pair for every rung somebody watches and hands it to its viewers;
    /// returns the rungs encoded and the errors of those that failed (a failed rung starts afresh
    /// on the next pair, with a key frame). A picture too large for the console's level turns
    /// H.264 off for good on this server: its viewers' streams end, and it is no longer offered.
    pub fn encode(
        &self,
        index: u64,
        timestamp_us: u64,
        left: &RgbImage,
        right: &RgbImage,
    ) -> (usize, Vec<VideoError>) {
        let rungs: Vec<Arc<Rung>> = lock(&self.rungs)
            .by_kbps
            .values()
            .map(|(r, _)| Arc::clone(r))
            .collect();
        let (mut encoded, mut errors) = (0, Vec::new());
        for rung in rungs {
            match self.encode_rung(&rung, index, timestamp_us, left, right) {
                Ok(()) => encoded += 1,
                Err(error @ VideoError::TooLarge { .. }) => {
                    *lock(&self.unavailable) = Some(error.to_string());
                    // Dropping the rungs closes their queues: the viewers' sessions end.
                    lock(&self.rungs).by_kbps.clear();
                    errors.push(error);
                    break;
                }
                Err(error) => {
                    *lock(&rung.encoder) = None;
                    rung.key_wanted.store(true, Ordering::Release);
                    errors.push(error);
                }
            }
        }
        (encoded, errors)
    }

    fn encode_rung(
        &self,
        rung: &Rung,
        index: u64,
        timestamp_us: u64,
        left: &RgbImage,
        right: &RgbImage,
    ) -> Result<(), VideoError> {
        let mut slot = lock(&rung.encoder);
        if !slot
            .as_ref()
            .is_some_and(|e| e.takes(left.width(), left.height()))
        {
            *slot = Some(H264Encoder::new(
                left.width(),
                left.height(),
                self.fps,
                rung.kbps,
            )?);
        }
        let Some(encoder) = slot.as_mut() else {
            return Err(VideoError::NoEncoder);
        };
        if rung.key_wanted.swap(false, Ordering::AcqRel) {
            encoder.force_key_frame();
        }
        let unit = encoder.encode(left, right)?;
        let size = |side: u32| {
            u16::try_from(side).map_err(|_| VideoError::TooLarge {
                width: unit.width,
                height: unit.height,
            })
        };
        let bytes = StereoVideoFrame {
            frame_index: index,
            timestamp_us,
            width: size(unit.width)?,
            height: size(unit.height)?,
            key: unit.key,
            max_kbps: rung.kbps,
            access_unit: &unit.bytes,
        }
        .encode()
        .map_err(|e| VideoError::Encode(e.to_string()))?;
        let seq = rung.seq.fetch_add(1, Ordering::AcqRel) + 1;
        // No receiver left (the last viewer is leaving) is not an error.
        let _ = rung.units.send(VideoMessage {
            seq,
            key: unit.key,
            bytes: Bytes::from(bytes),
        });
        Ok(())
    }
}

fn lock<T>(mutex: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    mutex
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner)
}

#[cfg(test)]
mod tests {
    use super::*;
    use surgmoe_shared::video::nal_unit_types;

    /// Whether the encoder is here; `scripts/test` installs it and sets `SURGMOE_REQUIRE_H264`,
    /// so there a missing encoder fails the test instead of skipping it.
    pub(crate) fn h264_here() -> bool {
        if h264_available() {
            return true;
        }
        assert!(
            std::env::var_os("SURGMOE_REQUIRE_H264").is_none(),
            "SURGMOE_REQUIRE_H264 is set but x264enc is missing"
        );
        eprintln!("skipped: no x264enc here (gstreamer1.0-plugins-ugly)");
        false
    }

    fn eyes(t: u32, width: u32, height: u32) -> (RgbImage, RgbImage) {
        let eye = |shift: u32| {
            RgbImage::from_fn(width, height, |x, y| {
                image::Rgb([
                    ((x + t * 3 + shift) % 256) as u8,
                    ((y * 2 + t) % 256) as u8,
                    ((x ^ y) % 256) as u8,
                ])
            })
        };
        (eye(0), eye(5))
    }

    #[test]
    fn the_stream_starts_on_a_key_frame_and_gives_one_when_asked() {
        if !h264_here() {
            return;
        }
        let mut encoder = H264Encoder::new(160, 120, 15, 500).unwrap();
        let mut keys = Vec::new();
        for t in 0..10 {
            if t == 6 {
                encoder.force_key_frame();
            }
            let (l, r) = eyes(t, 160, 120);
            let unit = encoder.encode(&l, &r).unwrap();
            let types: Vec<u8> = nal_unit_types(&unit.bytes).collect();
            assert!(!types.is_empty(), "picture {t} is not Annex B");
            // Key frames carry the parameter sets in-band, so a viewer can start on any of them.
            assert_eq!(unit.key, types.contains(&5), "picture {t}: {types:?}");
            if unit.key {
                assert!(types.contains(&7) && types.contains(&8), "{types:?}");
            }
            keys.push(unit.key);
        }
        assert!(keys[0], "the first picture is a key frame");
        assert!(keys[6], "a key frame when asked");
        assert_eq!(keys.iter().filter(|&&k| k).count(), 2, "{keys:?}");
    }

    #[test]
    fn the_encoder_keeps_its_bitrate_cap() {
        if !h264_here() {
            return;
        }
        // Four seconds of a busy picture at 15 frames/s under a 250 kbit/s cap.
        let mut encoder = H264Encoder::new(320, 240, 15, 250).unwrap();
        let mut bytes = 0usize;
        for t in 0..60 {
            let (l, r) = eyes(t * 7, 320, 240);
            bytes += encoder.encode(&l, &r).unwrap().bytes.len();
        }
        let kbps = bytes as f64 * 8.0 / 4.0 / 1000.0;
        assert!(
            kbps < 250.0 * 1.3,
            "{kbps:.0} kbit/s under a 250 kbit/s cap"
        );
    }

    #[test]
    fn viewers_of_a_rung_share_one_stream_and_a_joiner_starts_on_a_key_frame() {
        if !h264_here() {
            return;
        }
        let streams = VideoStreams::new(15, true);
        assert!(!streams.watched());
        let mut first = streams.join(500).unwrap();
        let (l, r) = eyes(0, 160, 120);
        for t in 0..4 {
            assert_eq!(streams.encode(t, 1000 + t, &l, &r).0, 1);
        }
        let mut second = streams.join(500).unwrap();
        let mut thin = streams.join(250).unwrap();
        assert_eq!(streams.encode(4, 1004, &l, &r).0, 2, "one encoder per rung");
        let keys = |sub: &mut VideoSubscription| {
            let mut out = Vec::new();
            while let Ok(unit) = sub.units.try_recv() {
                let frame = StereoVideoFrame::decode(&unit.bytes).unwrap();
                assert_eq!(frame.max_kbps, sub.kbps);
                assert_eq!((frame.width, frame.height), (160, 120));
                out.push((frame.frame_index, unit.key));
            }
            out
        };
        assert_eq!(
            keys(&mut first),
            vec![(0, true), (1, false), (2, false), (3, false), (4, true)]
        );
        assert_eq!(keys(&mut second), vec![(4, true)]);
        assert_eq!(keys(&mut thin), vec![(4, true)]);
        streams.leave(500);
        streams.leave(500);
        streams.leave(250);
        assert!(!streams.watched(), "the last viewer stops the encoders");
        let off = VideoStreams::new(15, false);
        assert!(!off.available());
        let refused = off.join(500).unwrap_err().to_string();
        assert!(refused.contains("--stream-h264 off"), "{refused}");
    }

    #[test]
    fn a_lagging_viewer_asks_for_a_key_frame_at_most_once_a_second() {
        if !h264_here() {
            return;
        }
        let streams = VideoStreams::new(15, true);
        let mut viewer = streams.join(500).unwrap();
        let (l, r) = eyes(0, 160, 120);
        let mut keys = Vec::new();
        for t in 0..8 {
            // Asked for twice in a row, then again: only the first is forced.
            if t == 3 || t == 4 || t == 6 {
                streams.want_key_frame(500);
            }
            streams.encode(t, t, &l, &r);
            keys.push(viewer.units.try_recv().unwrap().key);
        }
        assert_eq!(
            keys,
            vec![true, false, false, true, false, false, false, false]
        );
        assert_eq!(streams.seq(500), 8);
    }

    #[test]
    fn a_picture_too_large_for_the_consoles_level_ends_h264_on_this_server() {
        if !h264_here() {
            return;
        }
        let streams = VideoStreams::new(15, true);
        let mut viewer = streams.join(500).unwrap();
        let (l, r) = eyes(0, 1920, 1080);
        let (encoded, errors) = streams.encode(0, 0, &l, &r);
        assert_eq!(encoded, 0);
        assert!(
            matches!(errors[..], [VideoError::TooLarge { .. }]),
            "{errors:?}"
        );
        assert!(!streams.available());
        assert!(matches!(
            viewer.units.try_recv(),
            Err(broadcast::error::TryRecvError::Closed)
        ));
        let refused = streams.join(500).unwrap_err().to_string();
        assert!(refused.contains("too large"), "{refused}");
    }

    #[test]
    fn odd_sizes_are_cut_to_even_and_mismatched_eyes_are_refused() {
        if !h264_here() {
            return;
        }
        let mut encoder = H264Encoder::new(161, 121, 15, 500).unwrap();
        let (l, r) = eyes(0, 161, 121);
        let unit = encoder.encode(&l, &r).unwrap();
        assert_eq!((unit.width, unit.height), (160, 120));
        let (l2, _) = eyes(0, 160, 120);
        assert!(matches!(
            encoder.encode(&l2, &r),
            Err(VideoError::EyesDiffer { .. })
        ));
        assert!(matches!(
            H264Encoder::new(1920, 1080, 15, 500),
            Err(VideoError::TooLarge { .. })
        ));
    }
}
