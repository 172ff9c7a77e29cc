//! The H.264 picture: the stream's access units decoded by the browser's WebCodecs
//! `VideoDecoder` (hardware where the browser has it), each decoded picture cut into the two eyes
//! as bitmaps, so everything that draws the JPEG pair draws this one too.
//!
//! A decoder starts on a key frame (the server sends one when the socket opens and every two
//! seconds) and is replaced after an error, waiting for the next key frame; the store says what
//! went wrong meanwhile. Which picture a console gets is its own choice (`Choice`), remembered in
//! the browser, beside what the server offers.

use std::collections::VecDeque;
use std::rc::Weak;

use surgmoe_shared::video::{H264_CODEC_STRING, StreamQuery, VideoCodec};
use wasm_bindgen::prelude::*;

use super::*;

#[wasm_bindgen]
extern "C" {
    /// WebCodecs' decoder (bound here: web-sys has it only behind its unstable-API flag).
    #[derive(Debug, Clone)]
    type VideoDecoder;
    #[wasm_bindgen(constructor, catch)]
    fn new(init: &js_sys::Object) -> Result<VideoDecoder, JsValue>;
    #[wasm_bindgen(method, catch)]
    fn configure(this: &VideoDecoder, config: &js_sys::Object) -> Result<(), JsValue>;
    #[wasm_bindgen(method, catch)]
    fn decode(this: &VideoDecoder, chunk: &EncodedVideoChunk) -> Result<(), JsValue>;
    #[wasm_bindgen(method, catch)]
    fn close(this: &VideoDecoder) -> Result<(), JsValue>;
    #[wasm_bindgen(method, getter, js_name = decodeQueueSize)]
    fn decode_queue_size(this: &VideoDecoder) -> u32;
    #[wasm_bindgen(static_method_of = VideoDecoder, js_name = isConfigSupported, catch)]
    fn is_config_supported(config: &js_sys::Object) -> Result<js_sys::Promise, JsValue>;

    type EncodedVideoChunk;
    #[wasm_bindgen(constructor, catch)]
    fn new(init: &js_sys::Object) -> Result<EncodedVideoChunk, JsValue>;

    type VideoFrame;
    #[wasm_bindgen(method, getter, js_name = displayWidth)]
    fn display_width(this: &VideoFrame) -> u32;
    #[wasm_bindgen(method, getter, js_name = displayHeight)]
    fn display_height(this: &VideoFrame) -> u32;
    /// The chunk's timestamp: the frame's capture time, µs since the Unix epoch (as f64).
    #[wasm_bindgen(method, getter)]
    fn timestamp(this: &VideoFrame) -> f64;
    #[wasm_bindgen(method)]
    fn close(this: &VideoFrame);

    /// `createImageBitmap(image, sx, sy, sw, sh)` for any image source (a `VideoFrame` here).
    #[wasm_bindgen(js_name = createImageBitmap, catch)]
    fn create_image_bitmap_of(
        image: &JsValue,
        sx: i32,
        sy: i32,
        sw: i32,
        sh: i32,
    ) -> Result<js_sys::Promise, JsValue>;
}

/// localStorage key of this browser's choice of picture.
const CHOICE_KEY: &str = "surgmoe.video";
/// Access units waiting in the decoder beyond which it is behind: the decoder is replaced and
/// the picture waits for the next key frame (a skipped access unit would break the pictures
/// after it, so catching up means starting afresh), instead of showing an ever older picture.
const QUEUE_BEHIND: u32 = 8;

/// A choice of picture the console offers: its query and its words.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) struct Choice {
    pub(super) query: StreamQuery,
    pub(super) label: &'static str,
}

/// What the picture menu offers, JPEG first.
pub(super) const CHOICES: [Choice; 4] = [
    Choice {
        query: StreamQuery {
            video: VideoCodec::Jpeg,
            max_kbps: None,
        },
        label: words::VIDEO_JPEG,
    },
    Choice {
        query: StreamQuery {
            video: VideoCodec::H264,
            max_kbps: Some(4000),
        },
        label: words::VIDEO_H264_4000,
    },
    Choice {
        query: StreamQuery {
            video: VideoCodec::H264,
            max_kbps: Some(1000),
        },
        label: words::VIDEO_H264_1000,
    },
    Choice {
        query: StreamQuery {
            video: VideoCodec::H264,
            max_kbps: Some(250),
        },
        label: words::VIDEO_H264_250,
    },
];

/// The choice this browser made last, or JPEG (also when the remembered one is no longer
/// offered).
pub(super) fn remembered_choice() -> usize {
    let stored = web_sys::window()
        .and_then(|w| w.local_storage().ok().flatten())
        .and_then(|s| s.get_item(CHOICE_KEY).ok().flatten());
    stored
        .and_then(|q| CHOICES.iter().position(|c| c.query.to_query() == q))
        .unwrap_or(0)
}

pub(super) fn remember_choice(index: usize) {
    if let (Some(choice), Some(storage)) = (
        CHOICES.get(index),
        web_sys::window().and_then(|w| w.local_storage().ok().flatten()),
    ) {
        let _ = storage.set_item(CHOICE_KEY, &choice.query.to_query());
    }
}

fn decoder_config() -> js_sys::Object {
    let config = js_sys::Object::new();
    let set = |key: &str, value: &JsValue| {
        let _ = js_sys::Reflect::set(&config, &JsValue::from_str(key), value);
    };
    set("codec", &JsValue::from_str(H264_CODEC_STRING));
    set("optimizeForLatency", &JsValue::TRUE);
    config
}

/// Whether this browser decodes the stream's H.264 (WebCodecs present, the codec supported).
pub(super) async fn browser_decodes_h264() -> bool {
    let has_webcodecs = web_sys::window().is_some_and(|w| {
        js_sys::Reflect::has(&w, &JsValue::from_str("VideoDecoder")).unwrap_or(false)
    });
    if !has_webcodecs {
        return false;
    }
    let Ok(promise) = VideoDecoder::is_config_supported(&decoder_config()) else {
        return false;
    };
    match wasm_bindgen_futures::JsFuture::from(promise).await {
        Ok(support) => js_sys::Reflect::get(&support, &JsValue::from_str("supported"))
            .ok()
            .and_then(|v| v.as_bool())
            .unwrap_or(false),
        Err(_) => false,
    }
}

/// The decoder of one stream socket's H.264 access units into the store's two eye bitmaps.
pub(super) struct H264Picture {
    store: Weak<RefCell<Store>>,
    decoder: Option<Decoder>,
    /// Fed access units waiting for their picture: (capture stamp µs, frame index, when it was
    /// fed, ms).
    pending: Rc<RefCell<VecDeque<(u64, u64, f64)>>>,
}

struct Decoder {
    decoder: VideoDecoder,
    broken: Rc<std::cell::Cell<bool>>,
    _output: Closure<dyn FnMut(JsValue)>,
    _error: Closure<dyn FnMut(JsValue)>,
}

impl Drop for Decoder {
    fn drop(&mut self) {
        // Closed before its callbacks go: a closed decoder calls neither.
        let _ = self.decoder.close();
    }
}

impl H264Picture {
    pub(super) fn new(store: &Shared) -> H264Picture {
        H264Picture {
            store: Rc::downgrade(store),
            decoder: None,
            pending: Rc::new(RefCell::new(VecDeque::new())),
        }
    }

    /// Decodes one access unit (its header already checked): starts a decoder on a key frame,
    /// skips what comes before one (returns `Ok(false)` for a skipped one). Returns why it could
    /// not, for the store to show. Never touches the store (its caller holds it).
    pub(super) fn feed(
        &mut self,
        frame: &surgmoe_shared::StereoVideoFrame<'_>,
    ) -> Result<bool, String> {
        if self.decoder.as_ref().is_some_and(|d| d.broken.get()) {
            self.decoder = None;
        }
        if self.decoder.is_none() {
            if !frame.key {
                return Ok(false);
            }
            self.pending.borrow_mut().clear();
            self.decoder = Some(self.start()?);
        }
        let Some(decoder) = &self.decoder else {
            return Ok(false);
        };
        if decoder.decoder.decode_queue_size() > QUEUE_BEHIND {
            // Behind: start afresh on the next key frame.
            self.decoder = None;
            return Ok(false);
        }
        let init = js_sys::Object::new();
        let set = |key: &str, value: &JsValue| {
            let _ = js_sys::Reflect::set(&init, &JsValue::from_str(key), value);
        };
        set(
            "type",
            &JsValue::from_str(if frame.key { "key" } else { "delta" }),
        );
        set("timestamp", &JsValue::from_f64(frame.timestamp_us as f64));
        set("data", &js_sys::Uint8Array::from(frame.access_unit).into());
        let chunk = EncodedVideoChunk::new(&init).map_err(|e| {
            decoder.broken.set(true);
            words::h264_does_not_decode(&js_error(&e))
        })?;
        {
            let mut pending = self.pending.borrow_mut();
            pending.push_back((frame.timestamp_us, frame.frame_index, now_ms()));
            while pending.len() > 64 {
                pending.pop_front();
            }
        }
        decoder.decoder.decode(&chunk).map_err(|e| {
            decoder.broken.set(true);
            words::h264_does_not_decode(&js_error(&e))
        })?;
        Ok(true)
    }

    fn start(&self) -> Result<Decoder, String> {
        let broken = Rc::new(std::cell::Cell::new(false));
        let store = self.store.clone();
        let pending = Rc::clone(&self.pending);
        let output = Closure::<dyn FnMut(JsValue)>::new(move |frame: JsValue| {
            let frame: VideoFrame = frame.unchecked_into();
            show(store.clone(), Rc::clone(&pending), frame);
        });
        let store = self.store.clone();
        let error_broken = Rc::clone(&broken);
        let error = Closure::<dyn FnMut(JsValue)>::new(move |error: JsValue| {
            error_broken.set(true);
            if let Some(store) = store.upgrade() {
                store.borrow_mut().notices.show(
                    Source::Frames,
                    words::h264_does_not_decode(&js_error(&error)),
                );
            }
        });
        let init = js_sys::Object::new();
        let _ = js_sys::Reflect::set(&init, &JsValue::from_str("output"), output.as_ref());
        let _ = js_sys::Reflect::set(&init, &JsValue::from_str("error"), error.as_ref());
        let decoder =
            VideoDecoder::new(&init).map_err(|e| words::h264_does_not_decode(&js_error(&e)))?;
        decoder
            .configure(&decoder_config())
            .map_err(|e| words::h264_does_not_decode(&js_error(&e)))?;
        Ok(Decoder {
            decoder,
            broken,
            _output: output,
            _error: error,
        })
    }
}

/// Cuts a decoded picture into the two eyes and puts them in the store.
fn show(
    store: Weak<RefCell<Store>>,
    pending: Rc<RefCell<VecDeque<(u64, u64, f64)>>>,
    frame: VideoFrame,
) {
    spawn_local(async move {
        let (w, h) = (frame.display_width() / 2, frame.display_height());
        let stamp = frame.timestamp() as u64;
        let eye = |x: u32| {
            let promise = create_image_bitmap_of(&frame, x as i32, 0, w as i32, h as i32);
            async move {
                let bitmap =
                    wasm_bindgen_futures::JsFuture::from(promise.map_err(|e| js_error(&e))?)
                        .await
                        .map_err(|e| js_error(&e))?;
                bitmap
                    .dyn_into::<web_sys::ImageBitmap>()
                    .map_err(|_| words::NO_IMAGE.to_owned())
            }
        };
        let (left, right) = (eye(0).await, eye(w).await);
        // The bitmaps are copies: the decoder's picture goes back to it now.
        frame.close();
        let Some(store) = store.upgrade() else { return };
        let mut s = store.borrow_mut();
        match (left, right) {
            (Ok(left), Ok(right)) => {
                for old in [s.left.replace(left), s.right.replace(right)]
                    .into_iter()
                    .flatten()
                {
                    old.close();
                }
                s.frames_shown += 1;
                s.h264_shown += 1;
                let mut pending = pending.borrow_mut();
                while let Some(&(at, index, fed_ms)) = pending.front() {
                    pending.pop_front();
                    if at == stamp {
                        s.decode_ms.push(now_ms() - fed_ms);
                        // The picture is live when a new capture is shown, not when its bytes
                        // came: a decoder that stalls or waits for a key frame shows as frozen.
                        note_capture(&mut s, index, stamp);
                        break;
                    }
                }
                s.notices.clear(Source::Frames);
            }
            (Err(error), _) | (_, Err(error)) => s.notices.show(Source::Frames, error),
        }
    });
}

fn js_error(e: &JsValue) -> String {
    e.as_string()
        .or_else(|| {
            js_sys::Reflect::get(e, &JsValue::from_str("message"))
                .ok()
                .and_then(|m| m.as_string())
        })
        .unwrap_or_else(|| format!("{e:?}"))
}

/// The mean of the last few decode times, ms: what the picture costs this screen.
#[derive(Debug, Default, Clone)]
pub(super) struct DecodeTimes(VecDeque<f64>);

impl DecodeTimes {
    const KEEP: usize = 30;

    pub(super) fn push(&mut self, ms: f64) {
        self.0.push_back(ms);
        while self.0.len() > Self::KEEP {
            self.0.pop_front();
        }
    }

    pub(super) fn mean(&self) -> Option<f64> {
        (!self.0.is_empty()).then(|| self.0.iter().sum::<f64>() / self.0.len() as f64)
    }
}
