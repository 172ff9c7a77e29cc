//! The binary stereo frame of `/ws/stream`: one WebSocket binary message per stereo pair.
//!
//! Layout (all integers little-endian), header of [`HEADER_LEN`] = 40 bytes, then the two JPEGs:
//!
//! | offset | size | field          | meaning                                             |
//! |-------:|-----:|----------------|-----------------------------------------------------|
//! | 0      | 4    | magic          | `b"SMSF"` (surgmoe stereo frame)                     |
//! | 4      | 1    | version        | [`FRAME_VERSION`] (1)                                |
//! | 5      | 1    | flags          | reserved, 0                                          |
//! | 6      | 2    | header_len     | bytes before the left JPEG (40 in version 1)         |
//! | 8      | 8    | frame_index    | index of the frame in its stream                     |
//! | 16     | 8    | timestamp_us   | capture time, microseconds since the Unix epoch      |
//! | 24     | 2    | width          | pixels per eye                                       |
//! | 26     | 2    | height         | pixels per eye                                       |
//! | 28     | 4    | left_len       | bytes of the left JPEG                               |
//! | 32     | 4    | right_len      | bytes of the right JPEG                              |
//! | 36     | 4    | reserved       | 0                                                    |
//! | 40     | ...  | left, right    | the JPEGs, back to back                              |
//!
//! A decoder accepts a `header_len` larger than 40 (later versions may append fields) and refuses
//! anything whose lengths do not add up to the message size exactly.

/// First four bytes of every frame.
pub const FRAME_MAGIC: [u8; 4] = *b"SMSF";
/// Version of the binary frame layout.
pub const FRAME_VERSION: u8 = 1;
/// Size of the version-1 header.
pub const HEADER_LEN: usize = 40;

/// JPEG start-of-image marker: every image payload must begin with it.
const JPEG_SOI: [u8; 2] = [0xFF, 0xD8];

/// Why a binary frame was refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum FrameError {
    #[error("stereo frame truncated: {len} bytes, the header alone needs {need}")]
    Truncated { len: usize, need: usize },
    #[error("not a stereo frame: magic {found:02x?}, expected \"SMSF\"")]
    BadMagic { found: [u8; 4] },
    #[error("unsupported stereo frame version {got} (this build reads version {supported})")]
    UnsupportedVersion { got: u8, supported: u8 },
    #[error("stereo frame header length {header_len} is shorter than the {min}-byte header")]
    BadHeaderLength { header_len: usize, min: usize },
    #[error("stereo frame is {actual} bytes but its header declares {declared}")]
    LengthMismatch { declared: u64, actual: usize },
    #[error("the {eye} image of the stereo frame is not a JPEG")]
    NotJpeg { eye: &'static str },
    #[error("the {eye} image is {len} bytes, more than a frame can carry")]
    ImageTooLarge { eye: &'static str, len: usize },
    #[error("stereo frame has a zero image size ({width}x{height})")]
    EmptyImage { width: u16, height: u16 },
}

/// One stereo pair: two JPEG images of the same size, borrowed from the message buffer.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StereoFrame<'a> {
    pub frame_index: u64,
    pub timestamp_us: u64,
    pub width: u16,
    pub height: u16,
    pub left_jpeg: &'a [u8],
    pub right_jpeg: &'a [u8],
}

impl<'a> StereoFrame<'a> {
    /// Checks the payloads and writes the frame; the same checks as [`StereoFrame::decode`], so
    /// the server never sends what a client would refuse.
    pub fn encode(&self) -> Result<Vec<u8>, FrameError> {
        let left_len = image_len("left", self.left_jpeg)?;
        let right_len = image_len("right", self.right_jpeg)?;
        self.check_images()?;
        let mut out = Vec::with_capacity(HEADER_LEN + self.left_jpeg.len() + self.right_jpeg.len());
        out.extend_from_slice(&FRAME_MAGIC);
        out.push(FRAME_VERSION);
        out.push(0);
        out.extend_from_slice(&(HEADER_LEN as u16).to_le_bytes());
        out.extend_from_slice(&self.frame_index.to_le_bytes());
        out.extend_from_slice(&self.timestamp_us.to_le_bytes());
        out.extend_from_slice(&self.width.to_le_bytes());
        out.extend_from_slice(&self.height.to_le_bytes());
        out.extend_from_slice(&left_len.to_le_bytes());
        out.extend_from_slice(&right_len.to_le_bytes());
        out.extend_from_slice(&0u32.to_le_bytes());
        out.extend_from_slice(self.left_jpeg);
        out.extend_from_slice(self.right_jpeg);
        Ok(out)
    }

    /// Reads a frame without copying the images.
    pub fn decode(bytes: &'a [u8]) -> Result<StereoFrame<'a>, FrameError> {
        let header = bytes.get(..HEADER_LEN).ok_or(FrameError::Truncated {
            len: bytes.len(),
            need: HEADER_LEN,
        })?;
        let reader = HeaderReader(header);
        let magic = reader.array::<4>(0);
        if magic != FRAME_MAGIC {
            return Err(FrameError::BadMagic { found: magic });
        }
        let version = header[4];
        if version != FRAME_VERSION {
            return Err(FrameError::UnsupportedVersion {
                got: version,
                supported: FRAME_VERSION,
            });
        }
        let header_len = usize::from(u16::from_le_bytes(reader.array(6)));
        if header_len < HEADER_LEN {
            return Err(FrameError::BadHeaderLength {
                header_len,
                min: HEADER_LEN,
            });
        }
        let left_len = u64::from(u32::from_le_bytes(reader.array(28)));
        let right_len = u64::from(u32::from_le_bytes(reader.array(32)));
        // In u64: two u32 lengths plus a u16 cannot overflow it, while on wasm32 usize they can.
        let declared = header_len as u64 + left_len + right_len;
        if declared != bytes.len() as u64 {
            return Err(FrameError::LengthMismatch {
                declared,
                actual: bytes.len(),
            });
        }
        // The sum equals the buffer length, so each part fits in usize and inside the buffer.
        let (left_jpeg, right_jpeg) = bytes[header_len..].split_at(left_len as usize);
        let frame = StereoFrame {
            frame_index: u64::from_le_bytes(reader.array(8)),
            timestamp_us: u64::from_le_bytes(reader.array(16)),
            width: u16::from_le_bytes(reader.array(24)),
            height: u16::from_le_bytes(reader.array(26)),
            left_jpeg,
            right_jpeg,
        };
        image_len("left", left_jpeg)?;
        image_len("right", right_jpeg)?;
        frame.check_images()?;
        Ok(frame)
    }

    fn check_images(&self) -> Result<(), FrameError> {
        if self.width == 0 || self.height == 0 {
            return Err(FrameError::EmptyImage {
                width: self.width,
                height: self.height,
            });
        }
        Ok(())
    }
}

/// The payload's length as the header stores it, after checking it is a JPEG.
fn image_len(eye: &'static str, jpeg: &[u8]) -> Result<u32, FrameError> {
    if !jpeg.starts_with(&JPEG_SOI) {
        return Err(FrameError::NotJpeg { eye });
    }
    u32::try_from(jpeg.len()).map_err(|_| FrameError::ImageTooLarge {
        eye,
        len: jpeg.len(),
    })
}

/// Fixed-offset reads from a header already known to be [`HEADER_LEN`] bytes long.
struct HeaderReader<'a>(&'a [u8]);

impl HeaderReader<'_> {
    fn array<const N: usize>(&self, offset: usize) -> [u8; N] {
        let mut out = [0; N];
        out.copy_from_slice(&self.0[offset..offset + N]);
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    #[cfg(target_arch = "wasm32")]
    use wasm_bindgen_test::wasm_bindgen_test as test;

    const LEFT: &[u8] = &[0xFF, 0xD8, 0xFF, 0xE0, 1, 2, 3, 0xFF, 0xD9];
    const RIGHT: &[u8] = &[0xFF, 0xD8, 0xFF, 0xDB, 9, 8, 0xFF, 0xD9];

    fn frame() -> StereoFrame<'static> {
        StereoFrame {
            frame_index: 1234,
            timestamp_us: 1_765_000_000_123_456,
            width: 320,
            height: 240,
            left_jpeg: LEFT,
            right_jpeg: RIGHT,
        }
    }

    #[test]
    fn round_trips_with_the_documented_layout() {
        let bytes = frame().encode().unwrap();
        assert_eq!(bytes.len(), HEADER_LEN + LEFT.len() + RIGHT.len());
        assert_eq!(&bytes[..4], b"SMSF");
        assert_eq!(bytes[4], 1);
        assert_eq!(u16::from_le_bytes([bytes[6], bytes[7]]), 40);
        assert_eq!(u64::from_le_bytes(bytes[8..16].try_into().unwrap()), 1234);
        assert_eq!(u16::from_le_bytes([bytes[24], bytes[25]]), 320);
        assert_eq!(u32::from_le_bytes(bytes[28..32].try_into().unwrap()), 9);
        assert_eq!(&bytes[40..49], LEFT);
        assert_eq!(StereoFrame::decode(&bytes).unwrap(), frame());
    }

    #[test]
    fn every_truncation_is_a_typed_error() {
        let bytes = frame().encode().unwrap();
        for len in 0..bytes.len() {
            let error = StereoFrame::decode(&bytes[..len]).unwrap_err();
            let expected = if len < HEADER_LEN {
                FrameError::Truncated {
                    len,
                    need: HEADER_LEN,
                }
            } else {
                FrameError::LengthMismatch {
                    declared: bytes.len() as u64,
                    actual: len,
                }
            };
            assert_eq!(error, expected, "truncated to {len} bytes");
        }
        let mut longer = bytes.clone();
        longer.push(0);
        assert!(matches!(
            StereoFrame::decode(&longer),
            Err(FrameError::LengthMismatch { .. })
        ));
    }

    #[test]
    fn bad_headers_are_refused() {
        let bytes = frame().encode().unwrap();
        let mut bad_magic = bytes.clone();
        bad_magic[0] = b'X';
        assert!(matches!(
            StereoFrame::decode(&bad_magic),
            Err(FrameError::BadMagic { .. })
        ));
        let mut bad_version = bytes.clone();
        bad_version[4] = 2;
        assert_eq!(
            StereoFrame::decode(&bad_version),
            Err(FrameError::UnsupportedVersion {
                got: 2,
                supported: 1
            })
        );
        let mut short_header = bytes.clone();
        short_header[6] = 8;
        assert!(matches!(
            StereoFrame::decode(&short_header),
            Err(FrameError::BadHeaderLength { header_len: 8, .. })
        ));
        // Lengths that overflow the buffer never index out of bounds.
        let mut huge = bytes.clone();
        huge[28..32].copy_from_slice(&u32::MAX.to_le_bytes());
        huge[32..36].copy_from_slice(&u32::MAX.to_le_bytes());
        assert_eq!(
            StereoFrame::decode(&huge),
            Err(FrameError::LengthMismatch {
                declared: 40 + 2 * u64::from(u32::MAX),
                actual: bytes.len()
            })
        );
    }

    #[test]
    fn payloads_must_be_jpegs_of_nonzero_size() {
        let png = [0x89, b'P', b'N', b'G'];
        let mut f = frame();
        f.right_jpeg = &png;
        assert_eq!(f.encode(), Err(FrameError::NotJpeg { eye: "right" }));
        let mut f = frame();
        f.height = 0;
        assert!(matches!(f.encode(), Err(FrameError::EmptyImage { .. })));
        // A frame whose left/right split falls inside the wrong image is caught too.
        let mut bytes = frame().encode().unwrap();
        bytes[28..32].copy_from_slice(&3u32.to_le_bytes());
        bytes[32..36].copy_from_slice(&((LEFT.len() + RIGHT.len() - 3) as u32).to_le_bytes());
        assert_eq!(
            StereoFrame::decode(&bytes),
            Err(FrameError::NotJpeg { eye: "right" })
        );
    }

    #[test]
    fn a_longer_header_from_a_later_revision_is_skipped() {
        let mut bytes = frame().encode().unwrap();
        bytes[6..8].copy_from_slice(&48u16.to_le_bytes());
        bytes.splice(HEADER_LEN..HEADER_LEN, [0u8; 8]);
        assert_eq!(StereoFrame::decode(&bytes).unwrap(), frame());
    }
}
