//! The H.264 stereo stream of `/ws/stream`, chosen per viewer beside the per-eye JPEG frames of
//! [`crate::frame`]: one WebSocket binary message per access unit of one H.264 stream whose
//! pictures hold both eyes side by side (left half, right half).
//!
//! A viewer asks for it when it opens the socket: `/ws/stream?video=h264&max_kbps=N`. The server
//! encodes one stream per rung of [`H264_RUNGS_KBPS`] that somebody watches (viewers on the same
//! rung share it), the largest rung not above `N`, constant bitrate, no B-frames, a key frame
//! when a viewer joins and every two seconds.
//!
//! Layout (all integers little-endian), header of [`VIDEO_HEADER_LEN`] = 40 bytes, then the
//! access unit in Annex B byte-stream form (start codes, SPS and PPS in-band before every key
//! frame):
//!
//! | offset | size | field          | meaning                                                  |
//! |-------:|-----:|----------------|----------------------------------------------------------|
//! | 0      | 4    | magic          | `b"SMSV"` (surgmoe stereo video)                          |
//! | 4      | 1    | version        | [`VIDEO_VERSION`] (1)                                     |
//! | 5      | 1    | flags          | bit 0: key frame (decodable on its own); others 0         |
//! | 6      | 2    | header_len     | bytes before the access unit (40 in version 1)            |
//! | 8      | 8    | frame_index    | index of the display frame in its stream                  |
//! | 16     | 8    | timestamp_us   | capture time, microseconds since the Unix epoch           |
//! | 24     | 2    | width          | pixels per eye (the picture is twice as wide)             |
//! | 26     | 2    | height         | pixels per eye                                            |
//! | 28     | 4    | payload_len    | bytes of the access unit                                  |
//! | 32     | 4    | max_kbps       | the bitrate cap the stream is encoded at                  |
//! | 36     | 1    | codec          | 1: H.264 constrained baseline, Annex B                     |
//! | 37     | 3    | reserved       | 0                                                         |
//! | 40     | ...  | access unit    |                                                           |
//!
//! As for the JPEG frame, a decoder accepts a longer header and refuses anything whose lengths do
//! not add up to the message size exactly; a key frame must carry a sequence parameter set and
//! an IDR slice, so a decoder that starts on it can decode it.

use serde::{Deserialize, Serialize};

/// First four bytes of every video message.
pub const VIDEO_MAGIC: [u8; 4] = *b"SMSV";
/// Version of the video message layout.
pub const VIDEO_VERSION: u8 = 1;
/// Size of the version-1 header.
pub const VIDEO_HEADER_LEN: usize = 40;
/// The `codec` byte of an H.264 constrained-baseline Annex B stream.
pub const CODEC_H264: u8 = 1;
/// The WebCodecs codec string the console configures its decoder with: constrained baseline,
/// level 4.0 (up to 8 192 macroblocks a picture: two eyes of 1280×720 fit, 2×1920×1080 does not).
pub const H264_CODEC_STRING: &str = "avc1.42E028";
/// The largest picture (both eyes, in 16×16 macroblocks) level 4.0 allows.
pub const H264_MAX_MACROBLOCKS: u32 = 8192;
/// The bitrate caps a viewer may ask for, kbit/s: each is one encoder on the server, shared by
/// every viewer on it.
pub const H264_RUNGS_KBPS: [u32; 6] = [250, 500, 1000, 2000, 4000, 8000];
/// The cap a viewer gets when it asks for H.264 without saying how much.
pub const H264_DEFAULT_KBPS: u32 = 2000;

const FLAG_KEY: u8 = 1;

/// The picture a `/ws/stream` viewer asks for (the query of its upgrade request).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum VideoCodec {
    /// Both eyes as JPEG, every frame on its own (the default).
    #[default]
    Jpeg,
    /// One H.264 stream of both eyes side by side, under a bitrate cap.
    H264,
}

impl VideoCodec {
    pub fn as_str(self) -> &'static str {
        match self {
            VideoCodec::Jpeg => "jpeg",
            VideoCodec::H264 => "h264",
        }
    }
}

/// The query of `GET /ws/stream`: `?video=h264&max_kbps=500`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StreamQuery {
    #[serde(default)]
    pub video: VideoCodec,
    /// The most a viewer's H.264 stream may cost, kbit/s (only with `video=h264`).
    #[serde(default)]
    pub max_kbps: Option<u32>,
}

/// What a viewer's stream carries, as the server settled it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(tag = "video", rename_all = "snake_case")]
pub enum StreamVideo {
    Jpeg,
    H264 {
        /// The rung of [`H264_RUNGS_KBPS`] the stream is encoded at.
        kbps: u32,
    },
}

/// Why a stream query was refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum StreamQueryError {
    #[error(
        "max_kbps={0} is below the lowest H.264 bitrate the server encodes ({lowest} kbit/s)",
        lowest = H264_RUNGS_KBPS[0]
    )]
    BelowLowestRung(u32),
    #[error("max_kbps is a bitrate cap for video=h264; the JPEG stream has none")]
    CapWithoutH264,
}

impl StreamQuery {
    /// The stream this query asks for: the largest rung not above the cap.
    pub fn settle(self) -> Result<StreamVideo, StreamQueryError> {
        match (self.video, self.max_kbps) {
            (VideoCodec::Jpeg, None) => Ok(StreamVideo::Jpeg),
            (VideoCodec::Jpeg, Some(_)) => Err(StreamQueryError::CapWithoutH264),
            (VideoCodec::H264, cap) => {
                let cap = cap.unwrap_or(H264_DEFAULT_KBPS);
                H264_RUNGS_KBPS
                    .iter()
                    .rev()
                    .find(|&&rung| rung <= cap)
                    .map(|&kbps| StreamVideo::H264 { kbps })
                    .ok_or(StreamQueryError::BelowLowestRung(cap))
            }
        }
    }

    /// The query string (without `?`) that asks for `self`.
    pub fn to_query(self) -> String {
        match (self.video, self.max_kbps) {
            (VideoCodec::Jpeg, _) => "video=jpeg".to_owned(),
            (VideoCodec::H264, None) => "video=h264".to_owned(),
            (VideoCodec::H264, Some(kbps)) => format!("video=h264&max_kbps={kbps}"),
        }
    }
}

/// Why a video message was refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum VideoFrameError {
    #[error("video frame truncated: {len} bytes, the header alone needs {need}")]
    Truncated { len: usize, need: usize },
    #[error("not a video frame: magic {found:02x?}, expected \"SMSV\"")]
    BadMagic { found: [u8; 4] },
    #[error("unsupported video frame version {got} (this build reads version {supported})")]
    UnsupportedVersion { got: u8, supported: u8 },
    #[error("video frame header length {header_len} is shorter than the {min}-byte header")]
    BadHeaderLength { header_len: usize, min: usize },
    #[error("video frame is {actual} bytes but its header declares {declared}")]
    LengthMismatch { declared: u64, actual: usize },
    #[error("unknown video codec {0} (this build reads H.264, codec 1)")]
    UnknownCodec(u8),
    #[error("video frame flags {0:#04x} set reserved bits")]
    ReservedFlags(u8),
    #[error("the access unit is not an H.264 byte stream (no start code)")]
    NotAnnexB,
    #[error("a key frame without a sequence parameter set and an IDR slice cannot start a decoder")]
    KeyFrameIncomplete,
    #[error("the access unit is {0} bytes, more than a frame can carry")]
    PayloadTooLarge(usize),
    #[error("video frame has a zero picture size ({width}x{height})")]
    EmptyPicture { width: u16, height: u16 },
}

/// One access unit of a viewer's H.264 stream, borrowed from the message buffer.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StereoVideoFrame<'a> {
    pub frame_index: u64,
    pub timestamp_us: u64,
    /// Pixels per eye; the coded picture is `2 * width` wide.
    pub width: u16,
    pub height: u16,
    pub key: bool,
    pub max_kbps: u32,
    pub access_unit: &'a [u8],
}

impl<'a> StereoVideoFrame<'a> {
    /// Checks the access unit and writes the message; the same checks as
    /// [`StereoVideoFrame::decode`].
    pub fn encode(&self) -> Result<Vec<u8>, VideoFrameError> {
        self.check()?;
        let len = u32::try_from(self.access_unit.len())
            .map_err(|_| VideoFrameError::PayloadTooLarge(self.access_unit.len()))?;
        let mut out = Vec::with_capacity(VIDEO_HEADER_LEN + self.access_unit.len());
        out.extend_from_slice(&VIDEO_MAGIC);
        out.push(VIDEO_VERSION);
        out.push(if self.key { FLAG_KEY } else { 0 });
        out.extend_from_slice(&(VIDEO_HEADER_LEN as u16).to_le_bytes());
        out.extend_from_slice(&self.frame_index.to_le_bytes());
        out.extend_from_slice(&self.timestamp_us.to_le_bytes());
        out.extend_from_slice(&self.width.to_le_bytes());
        out.extend_from_slice(&self.height.to_le_bytes());
        out.extend_from_slice(&len.to_le_bytes());
        out.extend_from_slice(&self.max_kbps.to_le_bytes());
        out.push(CODEC_H264);
        out.extend_from_slice(&[0; 3]);
        out.extend_from_slice(self.access_unit);
        Ok(out)
    }

    /// Reads a message without copying the access unit.
    pub fn decode(bytes: &'a [u8]) -> Result<StereoVideoFrame<'a>, VideoFrameError> {
        let header = bytes
            .get(..VIDEO_HEADER_LEN)
            .ok_or(VideoFrameError::Truncated {
                len: bytes.len(),
                need: VIDEO_HEADER_LEN,
            })?;
        let field = |at: usize, n: usize| &header[at..at + n];
        let u16_at = |at| u16::from_le_bytes([header[at], header[at + 1]]);
        let u32_at = |at| {
            let mut b = [0; 4];
            b.copy_from_slice(field(at, 4));
            u32::from_le_bytes(b)
        };
        let u64_at = |at| {
            let mut b = [0; 8];
            b.copy_from_slice(field(at, 8));
            u64::from_le_bytes(b)
        };
        let mut magic = [0; 4];
        magic.copy_from_slice(field(0, 4));
        if magic != VIDEO_MAGIC {
            return Err(VideoFrameError::BadMagic { found: magic });
        }
        if header[4] != VIDEO_VERSION {
            return Err(VideoFrameError::UnsupportedVersion {
                got: header[4],
                supported: VIDEO_VERSION,
            });
        }
        let flags = header[5];
        if flags & !FLAG_KEY != 0 {
            return Err(VideoFrameError::ReservedFlags(flags));
        }
        let header_len = usize::from(u16_at(6));
        if header_len < VIDEO_HEADER_LEN {
            return Err(VideoFrameError::BadHeaderLength {
                header_len,
                min: VIDEO_HEADER_LEN,
            });
        }
        let payload_len = u64::from(u32_at(28));
        let declared = header_len as u64 + payload_len;
        if declared != bytes.len() as u64 {
            return Err(VideoFrameError::LengthMismatch {
                declared,
                actual: bytes.len(),
            });
        }
        if header[36] != CODEC_H264 {
            return Err(VideoFrameError::UnknownCodec(header[36]));
        }
        let frame = StereoVideoFrame {
            frame_index: u64_at(8),
            timestamp_us: u64_at(16),
            width: u16_at(24),
            height: u16_at(26),
            key: flags & FLAG_KEY != 0,
            max_kbps: u32_at(32),
            access_unit: &bytes[header_len..],
        };
        frame.check()?;
        Ok(frame)
    }

    fn check(&self) -> Result<(), VideoFrameError> {
        if self.width == 0 || self.height == 0 {
            return Err(VideoFrameError::EmptyPicture {
                width: self.width,
                height: self.height,
            });
        }
        let mut types = nal_unit_types(self.access_unit).peekable();
        if types.peek().is_none() {
            return Err(VideoFrameError::NotAnnexB);
        }
        if self.key {
            let (mut sps, mut idr) = (false, false);
            for nal_type in types {
                sps |= nal_type == NAL_SPS;
                idr |= nal_type == NAL_IDR_SLICE;
            }
            if !(sps && idr) {
                return Err(VideoFrameError::KeyFrameIncomplete);
            }
        }
        Ok(())
    }
}

/// NAL unit type of an IDR slice.
const NAL_IDR_SLICE: u8 = 5;
/// NAL unit type of a sequence parameter set.
const NAL_SPS: u8 = 7;

/// The types of the NAL units of an Annex B byte stream, in order: the byte after each
/// `00 00 01` start code (a four-byte `00 00 00 01` contains one). Empty when the stream does not
/// begin with a start code.
pub fn nal_unit_types(stream: &[u8]) -> impl Iterator<Item = u8> + '_ {
    let starts_with_code = stream.starts_with(&[0, 0, 1]) || stream.starts_with(&[0, 0, 0, 1]);
    let mut at = 0;
    std::iter::from_fn(move || {
        if !starts_with_code {
            return None;
        }
        while at + 3 < stream.len() {
            if stream[at] == 0 && stream[at + 1] == 0 && stream[at + 2] == 1 {
                let header = stream[at + 3];
                at += 3;
                return Some(header & 0x1F);
            }
            at += 1;
        }
        None
    })
}

/// Whether a stereo picture of `width` per eye by `height` fits the level the console decodes.
pub fn fits_h264_level(width: u32, height: u32) -> bool {
    let macroblocks = (2 * width).div_ceil(16) * height.div_ceil(16);
    macroblocks <= H264_MAX_MACROBLOCKS
}

#[cfg(test)]
mod tests {
    use super::*;
    #[cfg(target_arch = "wasm32")]
    use wasm_bindgen_test::wasm_bindgen_test as test;

    /// SPS, PPS and an IDR slice, as an encoder writes a key frame (payload bytes are filler).
    const KEY_AU: &[u8] = &[
        0, 0, 0, 1, 0x67, 0x42, 0xC0, 0x1E, 0, 0, 0, 1, 0x68, 0xCE, 0x3C, 0x80, 0, 0, 1, 0x65,
        0x88, 0x84,
    ];
    /// One non-IDR slice.
    const DELTA_AU: &[u8] = &[0, 0, 0, 1, 0x41, 0x9A, 0x02];

    fn frame(key: bool) -> StereoVideoFrame<'static> {
        StereoVideoFrame {
            frame_index: 77,
            timestamp_us: 1_765_000_000_123_456,
            width: 320,
            height: 240,
            key,
            max_kbps: 1000,
            access_unit: if key { KEY_AU } else { DELTA_AU },
        }
    }

    #[test]
    fn round_trips_with_the_documented_layout() {
        for key in [true, false] {
            let bytes = frame(key).encode().unwrap();
            assert_eq!(&bytes[..4], b"SMSV");
            assert_eq!(bytes[4], 1);
            assert_eq!(bytes[5], u8::from(key));
            assert_eq!(u16::from_le_bytes([bytes[6], bytes[7]]), 40);
            assert_eq!(u64::from_le_bytes(bytes[8..16].try_into().unwrap()), 77);
            assert_eq!(u16::from_le_bytes([bytes[24], bytes[25]]), 320);
            assert_eq!(
                u32::from_le_bytes(bytes[28..32].try_into().unwrap()) as usize,
                frame(key).access_unit.len()
            );
            assert_eq!(u32::from_le_bytes(bytes[32..36].try_into().unwrap()), 1000);
            assert_eq!(bytes[36], CODEC_H264);
            assert_eq!(StereoVideoFrame::decode(&bytes).unwrap(), frame(key));
        }
    }

    #[test]
    fn the_nal_units_of_an_annex_b_stream_are_found_after_three_and_four_byte_start_codes() {
        assert_eq!(nal_unit_types(KEY_AU).collect::<Vec<_>>(), vec![7, 8, 5]);
        assert_eq!(nal_unit_types(DELTA_AU).collect::<Vec<_>>(), vec![1]);
        assert_eq!(nal_unit_types(&[0xFF, 0xD8, 0, 0, 1, 0x65]).count(), 0);
        assert_eq!(nal_unit_types(&[]).count(), 0);
    }

    #[test]
    fn every_truncation_and_bad_header_is_a_typed_error() {
        let bytes = frame(true).encode().unwrap();
        for len in 0..bytes.len() {
            let error = StereoVideoFrame::decode(&bytes[..len]).unwrap_err();
            if len < VIDEO_HEADER_LEN {
                assert_eq!(
                    error,
                    VideoFrameError::Truncated {
                        len,
                        need: VIDEO_HEADER_LEN
                    }
                );
            } else {
                assert!(
                    matches!(error, VideoFrameError::LengthMismatch { .. }),
                    "{len}: {error}"
                );
            }
        }
        let with = |at: usize, value: u8| {
            let mut b = bytes.clone();
            b[at] = value;
            StereoVideoFrame::decode(&b).unwrap_err()
        };
        assert!(matches!(with(0, b'X'), VideoFrameError::BadMagic { .. }));
        assert!(matches!(
            with(4, 2),
            VideoFrameError::UnsupportedVersion { got: 2, .. }
        ));
        assert_eq!(with(5, 0x81), VideoFrameError::ReservedFlags(0x81));
        assert!(matches!(
            with(6, 8),
            VideoFrameError::BadHeaderLength { .. }
        ));
        assert_eq!(with(36, 9), VideoFrameError::UnknownCodec(9));
        let mut huge = bytes.clone();
        huge[28..32].copy_from_slice(&u32::MAX.to_le_bytes());
        assert!(matches!(
            StereoVideoFrame::decode(&huge),
            Err(VideoFrameError::LengthMismatch { .. })
        ));
    }

    #[test]
    fn a_key_frame_must_be_able_to_start_a_decoder_and_the_payload_must_be_annex_b() {
        let mut f = frame(true);
        f.access_unit = DELTA_AU;
        assert_eq!(f.encode(), Err(VideoFrameError::KeyFrameIncomplete));
        let mut f = frame(false);
        f.access_unit = &[0xFF, 0xD8, 0xFF, 0xE0];
        assert_eq!(f.encode(), Err(VideoFrameError::NotAnnexB));
        let mut f = frame(false);
        f.height = 0;
        assert!(matches!(
            f.encode(),
            Err(VideoFrameError::EmptyPicture { .. })
        ));
        // A delta frame marked key on the wire is refused by the reader as well.
        let mut bytes = frame(false).encode().unwrap();
        bytes[5] = 1;
        assert_eq!(
            StereoVideoFrame::decode(&bytes),
            Err(VideoFrameError::KeyFrameIncomplete)
        );
    }

    #[test]
    fn a_query_settles_on_the_largest_rung_under_its_cap() {
        let q = |video, max_kbps| StreamQuery { video, max_kbps }.settle();
        assert_eq!(q(VideoCodec::Jpeg, None), Ok(StreamVideo::Jpeg));
        assert_eq!(
            q(VideoCodec::H264, None),
            Ok(StreamVideo::H264 {
                kbps: H264_DEFAULT_KBPS
            })
        );
        assert_eq!(
            q(VideoCodec::H264, Some(999)),
            Ok(StreamVideo::H264 { kbps: 500 })
        );
        assert_eq!(
            q(VideoCodec::H264, Some(1000)),
            Ok(StreamVideo::H264 { kbps: 1000 })
        );
        assert_eq!(
            q(VideoCodec::H264, Some(1_000_000)),
            Ok(StreamVideo::H264 { kbps: 8000 })
        );
        assert_eq!(
            q(VideoCodec::H264, Some(100)),
            Err(StreamQueryError::BelowLowestRung(100))
        );
        assert_eq!(
            q(VideoCodec::Jpeg, Some(500)),
            Err(StreamQueryError::CapWithoutH264)
        );
        for query in [
            StreamQuery::default(),
            StreamQuery {
                video: VideoCodec::H264,
                max_kbps: Some(250),
            },
        ] {
            assert!(!query.to_query().is_empty());
        }
    }

    #[test]
    fn the_level_bounds_the_picture_the_console_decodes() {
        assert!(fits_h264_level(320, 240));
        assert!(fits_h264_level(1280, 720));
        assert!(!fits_h264_level(1920, 1080));
    }
}
