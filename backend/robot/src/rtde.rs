//! The RTDE wire protocol (UR controller port 30004), version 2: framing, the messages of both
//! directions, recipes and typed values. Shared by the RTDE driver and the controller emulator.
//!
//! Every integer and float is big-endian. A frame is `u16 size` (including the 3 header bytes),
//! `u8 type`, payload. Decoders return [`RtdeError`] for anything malformed; they never panic and
//! never read past a frame.

/// The RTDE protocol version this crate speaks.
pub const RTDE_PROTOCOL_VERSION: u16 = 2;
/// Bytes of the frame header.
pub const HEADER_LEN: usize = 3;
/// Largest frame a u16 size can describe.
pub const MAX_FRAME_LEN: usize = u16::MAX as usize;

/// Message type codes.
pub mod code {
    pub const REQUEST_PROTOCOL_VERSION: u8 = b'V';
    pub const GET_URCONTROL_VERSION: u8 = b'v';
    pub const TEXT_MESSAGE: u8 = b'M';
    pub const DATA_PACKAGE: u8 = b'U';
    pub const CONTROL_PACKAGE_SETUP_OUTPUTS: u8 = b'O';
    pub const CONTROL_PACKAGE_SETUP_INPUTS: u8 = b'I';
    pub const CONTROL_PACKAGE_START: u8 = b'S';
    pub const CONTROL_PACKAGE_PAUSE: u8 = b'P';
}

/// Why bytes could not be read as RTDE.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RtdeError {
    #[error("frame size {size} is smaller than the {HEADER_LEN}-byte header")]
    BadFrameSize { size: usize },
    #[error("payload of {len} bytes does not fit in one frame")]
    FrameTooLarge { len: usize },
    #[error("unknown RTDE message type {code:#04x}")]
    UnknownMessage { code: u8 },
    #[error("{message} payload truncated: needs {need} bytes, has {got}")]
    Truncated {
        message: &'static str,
        need: usize,
        got: usize,
    },
    #[error("{message} payload has {extra} unexpected trailing bytes")]
    TrailingBytes { message: &'static str, extra: usize },
    #[error("{message} carries text that is not UTF-8")]
    NotUtf8 { message: &'static str },
    #[error("unknown RTDE data type \"{name}\"")]
    UnknownDataType { name: String },
    #[error("data package for recipe {got} where recipe {expected} was expected")]
    WrongRecipe { expected: u8, got: u8 },
    #[error("field {field} expects {expected:?}, got {got:?}")]
    ValueType {
        field: String,
        expected: DataType,
        got: DataType,
    },
    #[error("recipe has {expected} fields, {got} values were given")]
    ValueCount { expected: usize, got: usize },
}

/// An RTDE field type (the controller's type names).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum DataType {
    Bool,
    Uint8,
    Uint32,
    Uint64,
    Int32,
    Double,
    Vector3d,
    Vector6d,
    Vector6Int32,
    Vector6Uint32,
}

impl DataType {
    pub const fn name(self) -> &'static str {
        match self {
            DataType::Bool => "BOOL",
            DataType::Uint8 => "UINT8",
            DataType::Uint32 => "UINT32",
            DataType::Uint64 => "UINT64",
            DataType::Int32 => "INT32",
            DataType::Double => "DOUBLE",
            DataType::Vector3d => "VECTOR3D",
            DataType::Vector6d => "VECTOR6D",
            DataType::Vector6Int32 => "VECTOR6INT32",
            DataType::Vector6Uint32 => "VECTOR6UINT32",
        }
    }

    pub fn from_name(name: &str) -> Result<DataType, RtdeError> {
        const ALL: [DataType; 10] = [
            DataType::Bool,
            DataType::Uint8,
            DataType::Uint32,
            DataType::Uint64,
            DataType::Int32,
            DataType::Double,
            DataType::Vector3d,
            DataType::Vector6d,
            DataType::Vector6Int32,
            DataType::Vector6Uint32,
        ];
        ALL.into_iter()
            .find(|t| t.name() == name)
            .ok_or_else(|| RtdeError::UnknownDataType {
                name: name.to_owned(),
            })
    }

    /// Bytes on the wire.
    pub const fn size(self) -> usize {
        match self {
            DataType::Bool | DataType::Uint8 => 1,
            DataType::Uint32 | DataType::Int32 => 4,
            DataType::Uint64 | DataType::Double => 8,
            DataType::Vector3d | DataType::Vector6Int32 | DataType::Vector6Uint32 => 24,
            DataType::Vector6d => 48,
        }
    }
}

/// A typed RTDE value.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Value {
    Bool(bool),
    Uint8(u8),
    Uint32(u32),
    Uint64(u64),
    Int32(i32),
    Double(f64),
    Vector3d([f64; 3]),
    Vector6d([f64; 6]),
    Vector6Int32([i32; 6]),
    Vector6Uint32([u32; 6]),
}

impl Value {
    pub const fn data_type(&self) -> DataType {
        match self {
            Value::Bool(_) => DataType::Bool,
            Value::Uint8(_) => DataType::Uint8,
            Value::Uint32(_) => DataType::Uint32,
            Value::Uint64(_) => DataType::Uint64,
            Value::Int32(_) => DataType::Int32,
            Value::Double(_) => DataType::Double,
            Value::Vector3d(_) => DataType::Vector3d,
            Value::Vector6d(_) => DataType::Vector6d,
            Value::Vector6Int32(_) => DataType::Vector6Int32,
            Value::Vector6Uint32(_) => DataType::Vector6Uint32,
        }
    }

    fn write(&self, out: &mut Vec<u8>) {
        match self {
            Value::Bool(v) => out.push(u8::from(*v)),
            Value::Uint8(v) => out.push(*v),
            Value::Uint32(v) => out.extend_from_slice(&v.to_be_bytes()),
            Value::Uint64(v) => out.extend_from_slice(&v.to_be_bytes()),
            Value::Int32(v) => out.extend_from_slice(&v.to_be_bytes()),
            Value::Double(v) => out.extend_from_slice(&v.to_be_bytes()),
            Value::Vector3d(v) => v
                .iter()
                .for_each(|x| out.extend_from_slice(&x.to_be_bytes())),
            Value::Vector6d(v) => v
                .iter()
                .for_each(|x| out.extend_from_slice(&x.to_be_bytes())),
            Value::Vector6Int32(v) => v
                .iter()
                .for_each(|x| out.extend_from_slice(&x.to_be_bytes())),
            Value::Vector6Uint32(v) => {
                v.iter()
                    .for_each(|x| out.extend_from_slice(&x.to_be_bytes()));
            }
        }
    }

    fn read(data_type: DataType, reader: &mut Reader<'_>) -> Result<Value, RtdeError> {
        Ok(match data_type {
            DataType::Bool => Value::Bool(reader.u8()? != 0),
            DataType::Uint8 => Value::Uint8(reader.u8()?),
            DataType::Uint32 => Value::Uint32(reader.u32()?),
            DataType::Uint64 => Value::Uint64(u64::from_be_bytes(reader.array()?)),
            DataType::Int32 => Value::Int32(i32::from_be_bytes(reader.array()?)),
            DataType::Double => Value::Double(reader.f64()?),
            DataType::Vector3d => Value::Vector3d([reader.f64()?, reader.f64()?, reader.f64()?]),
            DataType::Vector6d => {
                let mut v = [0.0; 6];
                for x in &mut v {
                    *x = reader.f64()?;
                }
                Value::Vector6d(v)
            }
            DataType::Vector6Int32 => {
                let mut v = [0; 6];
                for x in &mut v {
                    *x = i32::from_be_bytes(reader.array()?);
                }
                Value::Vector6Int32(v)
            }
            DataType::Vector6Uint32 => {
                let mut v = [0; 6];
                for x in &mut v {
                    *x = reader.u32()?;
                }
                Value::Vector6Uint32(v)
            }
        })
    }
}

/// A negotiated recipe: the id the controller assigned and the fields with their types.
#[derive(Debug, Clone, PartialEq)]
pub struct Recipe {
    pub id: u8,
    pub fields: Vec<(String, DataType)>,
}

impl Recipe {
    /// The payload of a DATA_PACKAGE for this recipe (recipe id first).
    pub fn pack(&self, values: &[Value]) -> Result<Vec<u8>, RtdeError> {
        if values.len() != self.fields.len() {
            return Err(RtdeError::ValueCount {
                expected: self.fields.len(),
                got: values.len(),
            });
        }
        let mut out = vec![self.id];
        for ((field, expected), value) in self.fields.iter().zip(values) {
            if value.data_type() != *expected {
                return Err(RtdeError::ValueType {
                    field: field.clone(),
                    expected: *expected,
                    got: value.data_type(),
                });
            }
            value.write(&mut out);
        }
        Ok(out)
    }

    /// The values of a DATA_PACKAGE payload for this recipe.
    pub fn unpack(&self, payload: &[u8]) -> Result<Vec<Value>, RtdeError> {
        let mut reader = Reader::new("data package", payload);
        let id = reader.u8()?;
        if id != self.id {
            return Err(RtdeError::WrongRecipe {
                expected: self.id,
                got: id,
            });
        }
        let values = self
            .fields
            .iter()
            .map(|(_, data_type)| Value::read(*data_type, &mut reader))
            .collect::<Result<Vec<_>, _>>()?;
        reader.finish()?;
        Ok(values)
    }
}

/// Severity of a TEXT_MESSAGE.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TextLevel {
    Exception = 0,
    Error = 1,
    Warning = 2,
    Info = 3,
}

/// Client → controller.
#[derive(Debug, Clone, PartialEq)]
pub enum Request {
    ProtocolVersion(u16),
    ControllerVersion,
    SetupOutputs {
        frequency_hz: f64,
        names: Vec<String>,
    },
    SetupInputs {
        names: Vec<String>,
    },
    Start,
    Pause,
    /// Input recipe id first, then the values.
    Data(Vec<u8>),
    Text {
        message: String,
        source: String,
        level: u8,
    },
}

/// Controller → client.
#[derive(Debug, Clone, PartialEq)]
pub enum Reply {
    ProtocolVersion {
        accepted: bool,
    },
    ControllerVersion {
        major: u32,
        minor: u32,
        bugfix: u32,
        build: u32,
    },
    /// `types` holds a type name, `NOT_FOUND` or (inputs) `IN_USE` per requested field.
    SetupOutputs {
        recipe_id: u8,
        types: Vec<String>,
    },
    SetupInputs {
        recipe_id: u8,
        types: Vec<String>,
    },
    Start {
        accepted: bool,
    },
    Pause {
        accepted: bool,
    },
    /// Output recipe id first, then the values.
    Data(Vec<u8>),
    Text {
        message: String,
        source: String,
        level: u8,
    },
}

/// One frame: header plus payload.
pub fn frame(code: u8, payload: &[u8]) -> Result<Vec<u8>, RtdeError> {
    let size = HEADER_LEN + payload.len();
    let size_u16 =
        u16::try_from(size).map_err(|_| RtdeError::FrameTooLarge { len: payload.len() })?;
    let mut out = Vec::with_capacity(size);
    out.extend_from_slice(&size_u16.to_be_bytes());
    out.push(code);
    out.extend_from_slice(payload);
    Ok(out)
}

/// One frame found in a byte stream.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RawFrame<'a> {
    pub code: u8,
    pub payload: &'a [u8],
    /// Bytes the frame occupies in the stream, header included.
    pub len: usize,
}

/// The first complete frame in `buffer`, or `None` if more bytes are needed.
pub fn split_frame(buffer: &[u8]) -> Result<Option<RawFrame<'_>>, RtdeError> {
    let Some(header) = buffer.get(..HEADER_LEN) else {
        return Ok(None);
    };
    let size = usize::from(u16::from_be_bytes([header[0], header[1]]));
    if size < HEADER_LEN {
        return Err(RtdeError::BadFrameSize { size });
    }
    Ok(buffer.get(HEADER_LEN..size).map(|payload| RawFrame {
        code: header[2],
        payload,
        len: size,
    }))
}

impl Request {
    pub fn encode(&self) -> Result<Vec<u8>, RtdeError> {
        match self {
            Request::ProtocolVersion(version) => {
                frame(code::REQUEST_PROTOCOL_VERSION, &version.to_be_bytes())
            }
            Request::ControllerVersion => frame(code::GET_URCONTROL_VERSION, &[]),
            Request::SetupOutputs {
                frequency_hz,
                names,
            } => {
                let mut payload = frequency_hz.to_be_bytes().to_vec();
                payload.extend_from_slice(names.join(",").as_bytes());
                frame(code::CONTROL_PACKAGE_SETUP_OUTPUTS, &payload)
            }
            Request::SetupInputs { names } => frame(
                code::CONTROL_PACKAGE_SETUP_INPUTS,
                names.join(",").as_bytes(),
            ),
            Request::Start => frame(code::CONTROL_PACKAGE_START, &[]),
            Request::Pause => frame(code::CONTROL_PACKAGE_PAUSE, &[]),
            Request::Data(payload) => frame(code::DATA_PACKAGE, payload),
            Request::Text {
                message,
                source,
                level,
            } => frame(code::TEXT_MESSAGE, &text_payload(message, source, *level)?),
        }
    }

    pub fn decode(code: u8, payload: &[u8]) -> Result<Request, RtdeError> {
        Ok(match code {
            code::REQUEST_PROTOCOL_VERSION => {
                let mut reader = Reader::new("protocol version request", payload);
                let version = u16::from_be_bytes(reader.array()?);
                reader.finish()?;
                Request::ProtocolVersion(version)
            }
            code::GET_URCONTROL_VERSION => {
                Reader::new("controller version request", payload).finish()?;
                Request::ControllerVersion
            }
            code::CONTROL_PACKAGE_SETUP_OUTPUTS => {
                let mut reader = Reader::new("setup outputs request", payload);
                let frequency_hz = reader.f64()?;
                Request::SetupOutputs {
                    frequency_hz,
                    names: split_names(reader.rest_utf8()?),
                }
            }
            code::CONTROL_PACKAGE_SETUP_INPUTS => Request::SetupInputs {
                names: split_names(Reader::new("setup inputs request", payload).rest_utf8()?),
            },
            code::CONTROL_PACKAGE_START => {
                Reader::new("start request", payload).finish()?;
                Request::Start
            }
            code::CONTROL_PACKAGE_PAUSE => {
                Reader::new("pause request", payload).finish()?;
                Request::Pause
            }
            code::DATA_PACKAGE => {
                Reader::new("data package", payload).u8()?;
                Request::Data(payload.to_vec())
            }
            code::TEXT_MESSAGE => {
                let (message, source, level) = read_text(payload)?;
                Request::Text {
                    message,
                    source,
                    level,
                }
            }
            other => return Err(RtdeError::UnknownMessage { code: other }),
        })
    }
}

impl Reply {
    pub fn encode(&self) -> Result<Vec<u8>, RtdeError> {
        match self {
            Reply::ProtocolVersion { accepted } => {
                frame(code::REQUEST_PROTOCOL_VERSION, &[u8::from(*accepted)])
            }
            Reply::ControllerVersion {
                major,
                minor,
                bugfix,
                build,
            } => {
                let mut payload = Vec::with_capacity(16);
                for part in [major, minor, bugfix, build] {
                    payload.extend_from_slice(&part.to_be_bytes());
                }
                frame(code::GET_URCONTROL_VERSION, &payload)
            }
            Reply::SetupOutputs { recipe_id, types } => frame(
                code::CONTROL_PACKAGE_SETUP_OUTPUTS,
                &setup_reply(*recipe_id, types),
            ),
            Reply::SetupInputs { recipe_id, types } => frame(
                code::CONTROL_PACKAGE_SETUP_INPUTS,
                &setup_reply(*recipe_id, types),
            ),
            Reply::Start { accepted } => frame(code::CONTROL_PACKAGE_START, &[u8::from(*accepted)]),
            Reply::Pause { accepted } => frame(code::CONTROL_PACKAGE_PAUSE, &[u8::from(*accepted)]),
            Reply::Data(payload) => frame(code::DATA_PACKAGE, payload),
            Reply::Text {
                message,
                source,
                level,
            } => frame(code::TEXT_MESSAGE, &text_payload(message, source, *level)?),
        }
    }

    pub fn decode(code: u8, payload: &[u8]) -> Result<Reply, RtdeError> {
        let accepted = |what: &'static str| -> Result<bool, RtdeError> {
            let mut reader = Reader::new(what, payload);
            let flag = reader.u8()? != 0;
            reader.finish()?;
            Ok(flag)
        };
        Ok(match code {
            code::REQUEST_PROTOCOL_VERSION => Reply::ProtocolVersion {
                accepted: accepted("protocol version reply")?,
            },
            code::GET_URCONTROL_VERSION => {
                let mut reader = Reader::new("controller version reply", payload);
                let reply = Reply::ControllerVersion {
                    major: reader.u32()?,
                    minor: reader.u32()?,
                    bugfix: reader.u32()?,
                    build: reader.u32()?,
                };
                reader.finish()?;
                reply
            }
            code::CONTROL_PACKAGE_SETUP_OUTPUTS => {
                let mut reader = Reader::new("setup outputs reply", payload);
                Reply::SetupOutputs {
                    recipe_id: reader.u8()?,
                    types: split_names(reader.rest_utf8()?),
                }
            }
            code::CONTROL_PACKAGE_SETUP_INPUTS => {
                let mut reader = Reader::new("setup inputs reply", payload);
                Reply::SetupInputs {
                    recipe_id: reader.u8()?,
                    types: split_names(reader.rest_utf8()?),
                }
            }
            code::CONTROL_PACKAGE_START => Reply::Start {
                accepted: accepted("start reply")?,
            },
            code::CONTROL_PACKAGE_PAUSE => Reply::Pause {
                accepted: accepted("pause reply")?,
            },
            code::DATA_PACKAGE => {
                Reader::new("data package", payload).u8()?;
                Reply::Data(payload.to_vec())
            }
            code::TEXT_MESSAGE => {
                let (message, source, level) = read_text(payload)?;
                Reply::Text {
                    message,
                    source,
                    level,
                }
            }
            other => return Err(RtdeError::UnknownMessage { code: other }),
        })
    }
}

fn setup_reply(recipe_id: u8, types: &[String]) -> Vec<u8> {
    let mut payload = vec![recipe_id];
    payload.extend_from_slice(types.join(",").as_bytes());
    payload
}

/// Comma-separated names; empty entries are dropped because ur_rtde ends its lists with a comma.
fn split_names(text: &str) -> Vec<String> {
    text.split(',')
        .filter(|name| !name.is_empty())
        .map(str::to_owned)
        .collect()
}

fn text_payload(message: &str, source: &str, level: u8) -> Result<Vec<u8>, RtdeError> {
    let mut payload = Vec::with_capacity(message.len() + source.len() + 3);
    for part in [message, source] {
        let len =
            u8::try_from(part.len()).map_err(|_| RtdeError::FrameTooLarge { len: part.len() })?;
        payload.push(len);
        payload.extend_from_slice(part.as_bytes());
    }
    payload.push(level);
    Ok(payload)
}

fn read_text(payload: &[u8]) -> Result<(String, String, u8), RtdeError> {
    let mut reader = Reader::new("text message", payload);
    let message_len = usize::from(reader.u8()?);
    let message = reader.utf8(message_len)?.to_owned();
    let source_len = usize::from(reader.u8()?);
    let source = reader.utf8(source_len)?.to_owned();
    let level = reader.u8()?;
    reader.finish()?;
    Ok((message, source, level))
}

/// Bounds-checked big-endian reads from one payload.
struct Reader<'a> {
    message: &'static str,
    bytes: &'a [u8],
    at: usize,
}

impl<'a> Reader<'a> {
    fn new(message: &'static str, bytes: &'a [u8]) -> Reader<'a> {
        Reader {
            message,
            bytes,
            at: 0,
        }
    }

    fn take(&mut self, n: usize) -> Result<&'a [u8], RtdeError> {
        let slice = self
            .bytes
            .get(self.at..self.at + n)
            .ok_or(RtdeError::Truncated {
                message: self.message,
                need: self.at + n,
                got: self.bytes.len(),
            })?;
        self.at += n;
        Ok(slice)
    }

    fn array<const N: usize>(&mut self) -> Result<[u8; N], RtdeError> {
        let mut out = [0; N];
        out.copy_from_slice(self.take(N)?);
        Ok(out)
    }

    fn u8(&mut self) -> Result<u8, RtdeError> {
        Ok(self.take(1)?[0])
    }

    fn u32(&mut self) -> Result<u32, RtdeError> {
        Ok(u32::from_be_bytes(self.array()?))
    }

    fn f64(&mut self) -> Result<f64, RtdeError> {
        Ok(f64::from_be_bytes(self.array()?))
    }

    fn utf8(&mut self, n: usize) -> Result<&'a str, RtdeError> {
        std::str::from_utf8(self.take(n)?).map_err(|_| RtdeError::NotUtf8 {
            message: self.message,
        })
    }

    fn rest_utf8(&mut self) -> Result<&'a str, RtdeError> {
        let n = self.bytes.len() - self.at;
        self.utf8(n)
    }

    fn finish(&self) -> Result<(), RtdeError> {
        match self.bytes.len() - self.at {
            0 => Ok(()),
            extra => Err(RtdeError::TrailingBytes {
                message: self.message,
                extra,
            }),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn names(list: &[&str]) -> Vec<String> {
        list.iter().map(|s| (*s).to_owned()).collect()
    }

    #[test]
    fn the_protocol_version_request_is_byte_exact() {
        assert_eq!(
            Request::ProtocolVersion(2).encode().unwrap(),
            vec![0x00, 0x05, b'V', 0x00, 0x02]
        );
        assert_eq!(
            Reply::ProtocolVersion { accepted: true }.encode().unwrap(),
            vec![0x00, 0x04, b'V', 0x01]
        );
    }

    #[test]
    fn setup_outputs_carries_the_frequency_then_the_names() {
        let request = Request::SetupOutputs {
            frequency_hz: 500.0,
            names: names(&["timestamp", "actual_q"]),
        };
        let bytes = request.encode().unwrap();
        assert_eq!(&bytes[..3], &[0x00, (3 + 8 + 18) as u8, b'O']);
        assert_eq!(&bytes[3..11], &500f64.to_be_bytes());
        assert_eq!(&bytes[11..], b"timestamp,actual_q");
    }

    #[test]
    fn a_trailing_comma_as_ur_rtde_sends_it_is_ignored() {
        let mut payload = 500f64.to_be_bytes().to_vec();
        payload.extend_from_slice(b"actual_q,actual_TCP_pose,robot_mode,safety_mode,timestamp,");
        assert_eq!(
            Request::decode(b'O', &payload).unwrap(),
            Request::SetupOutputs {
                frequency_hz: 500.0,
                names: names(&[
                    "actual_q",
                    "actual_TCP_pose",
                    "robot_mode",
                    "safety_mode",
                    "timestamp"
                ]),
            }
        );
    }

    #[test]
    fn every_message_round_trips() {
        let requests = vec![
            Request::ProtocolVersion(2),
            Request::ControllerVersion,
            Request::SetupOutputs {
                frequency_hz: 125.0,
                names: names(&["actual_q", "robot_mode", "safety_mode"]),
            },
            Request::SetupInputs {
                names: names(&["input_int_register_24", "input_double_register_24"]),
            },
            Request::Start,
            Request::Pause,
            Request::Data(vec![2, 0, 0, 0, 7]),
            Request::Text {
                message: "hello".to_owned(),
                source: "surgmoe".to_owned(),
                level: TextLevel::Info as u8,
            },
        ];
        for request in requests {
            let bytes = request.encode().unwrap();
            let frame = split_frame(&bytes).unwrap().unwrap();
            assert_eq!(frame.len, bytes.len());
            assert_eq!(Request::decode(frame.code, frame.payload).unwrap(), request);
        }
        let replies = vec![
            Reply::ProtocolVersion { accepted: false },
            Reply::ControllerVersion {
                major: 5,
                minor: 21,
                bugfix: 0,
                build: 1234,
            },
            Reply::SetupOutputs {
                recipe_id: 1,
                types: names(&["VECTOR6D", "INT32", "NOT_FOUND"]),
            },
            Reply::SetupInputs {
                recipe_id: 0,
                types: names(&["IN_USE"]),
            },
            Reply::Start { accepted: true },
            Reply::Pause { accepted: true },
            Reply::Data(vec![1, 1, 2, 3]),
            Reply::Text {
                message: "watchdog".to_owned(),
                source: "controller".to_owned(),
                level: TextLevel::Warning as u8,
            },
        ];
        for reply in replies {
            let bytes = reply.encode().unwrap();
            let frame = split_frame(&bytes).unwrap().unwrap();
            assert_eq!(Reply::decode(frame.code, frame.payload).unwrap(), reply);
        }
    }

    #[test]
    fn framing_waits_for_whole_frames_and_refuses_bad_sizes() {
        let bytes = Request::Start.encode().unwrap();
        let mut two = bytes.clone();
        two.extend(Request::Pause.encode().unwrap());
        let first = split_frame(&two).unwrap().unwrap();
        assert_eq!((first.code, first.len), (b'S', 3));
        assert_eq!(split_frame(&two[first.len..]).unwrap().unwrap().code, b'P');
        for cut in 0..bytes.len() {
            assert_eq!(split_frame(&bytes[..cut]).unwrap(), None);
        }
        let setup = Request::SetupInputs {
            names: names(&["input_int_register_24"]),
        }
        .encode()
        .unwrap();
        for cut in 0..setup.len() {
            assert_eq!(split_frame(&setup[..cut]).unwrap(), None, "cut at {cut}");
        }
        assert_eq!(
            split_frame(&[0x00, 0x02, b'V']),
            Err(RtdeError::BadFrameSize { size: 2 })
        );
        assert!(matches!(
            frame(b'U', &vec![0; MAX_FRAME_LEN]),
            Err(RtdeError::FrameTooLarge { .. })
        ));
    }

    #[test]
    fn malformed_payloads_are_typed_errors() {
        assert_eq!(
            Request::decode(b'V', &[0x00]),
            Err(RtdeError::Truncated {
                message: "protocol version request",
                need: 2,
                got: 1
            })
        );
        assert!(matches!(
            Request::decode(b'V', &[0, 2, 9]),
            Err(RtdeError::TrailingBytes { extra: 1, .. })
        ));
        assert_eq!(
            Request::decode(b'Z', &[]),
            Err(RtdeError::UnknownMessage { code: b'Z' })
        );
        assert!(matches!(
            Request::decode(b'O', &[0; 4]),
            Err(RtdeError::Truncated { .. })
        ));
        assert!(matches!(
            Request::decode(b'I', &[0xFF, 0xFE]),
            Err(RtdeError::NotUtf8 { .. })
        ));
        assert!(matches!(
            Reply::decode(b'v', &[0; 12]),
            Err(RtdeError::Truncated { .. })
        ));
        assert!(matches!(
            Reply::decode(b'U', &[]),
            Err(RtdeError::Truncated { .. })
        ));
        assert!(matches!(
            Reply::decode(b'M', &[10, b'a']),
            Err(RtdeError::Truncated { .. })
        ));
    }

    #[test]
    fn recipes_pack_and_unpack_typed_values() {
        let recipe = Recipe {
            id: 3,
            fields: vec![
                ("timestamp".to_owned(), DataType::Double),
                ("actual_q".to_owned(), DataType::Vector6d),
                ("robot_mode".to_owned(), DataType::Int32),
                ("robot_status_bits".to_owned(), DataType::Uint32),
                ("joint_mode".to_owned(), DataType::Vector6Int32),
                ("input_bit_register_64".to_owned(), DataType::Bool),
            ],
        };
        let values = vec![
            Value::Double(12.5),
            Value::Vector6d([0.1, -1.2, 1.3, -1.4, -1.5, 0.6]),
            Value::Int32(7),
            Value::Uint32(0b11),
            Value::Vector6Int32([253; 6]),
            Value::Bool(true),
        ];
        let payload = recipe.pack(&values).unwrap();
        assert_eq!(payload.len(), 1 + 8 + 48 + 4 + 4 + 24 + 1);
        assert_eq!(payload[0], 3);
        assert_eq!(&payload[1..9], &12.5f64.to_be_bytes());
        assert_eq!(recipe.unpack(&payload).unwrap(), values);

        assert!(matches!(
            recipe.unpack(&payload[..payload.len() - 1]),
            Err(RtdeError::Truncated { .. })
        ));
        let mut longer = payload.clone();
        longer.push(0);
        assert!(matches!(
            recipe.unpack(&longer),
            Err(RtdeError::TrailingBytes { .. })
        ));
        let mut other = payload.clone();
        other[0] = 4;
        assert_eq!(
            recipe.unpack(&other),
            Err(RtdeError::WrongRecipe {
                expected: 3,
                got: 4
            })
        );
        let mut wrong = values.clone();
        wrong[2] = Value::Double(7.0);
        assert!(matches!(
            recipe.pack(&wrong),
            Err(RtdeError::ValueType {
                expected: DataType::Int32,
                ..
            })
        ));
        assert!(matches!(
            recipe.pack(&values[..2]),
            Err(RtdeError::ValueCount {
                expected: 6,
                got: 2
            })
        ));
    }

    #[test]
    fn type_names_match_the_controller() {
        for (name, size) in [
            ("BOOL", 1),
            ("UINT8", 1),
            ("UINT32", 4),
            ("UINT64", 8),
            ("INT32", 4),
            ("DOUBLE", 8),
            ("VECTOR3D", 24),
            ("VECTOR6D", 48),
            ("VECTOR6INT32", 24),
            ("VECTOR6UINT32", 24),
        ] {
            let data_type = DataType::from_name(name).unwrap();
            assert_eq!(data_type.name(), name);
            assert_eq!(data_type.size(), size);
        }
        assert!(matches!(
            DataType::from_name("NOT_FOUND"),
            Err(RtdeError::UnknownDataType { .. })
        ));
    }
}
