//! An episode's frame images in hand for review: fetched ahead of the cursor
//! ([`crate::playback::prefetch_window`]), at most a few at once, kept as object URLs (an `<img>`
//! cannot send the bearer header itself) and revoked when let go. A fetch the cursor has left
//! behind is cancelled. `version` ticks whenever a frame arrives or fails, so the page can react.

use std::cell::RefCell;
use std::collections::HashMap;
use std::rc::Rc;

use leptos::prelude::*;
use leptos::task::spawn_local;

use crate::api;
use crate::playback::{IN_FLIGHT_MAX, evictions};

enum Slot {
    Loading(web_sys::AbortController),
    Ready { left: String, right: String },
    Failed(String),
}

/// One episode's frames; dropped with the page, which revokes and cancels everything.
pub struct Frames {
    token: String,
    episode: String,
    slots: RefCell<HashMap<usize, Slot>>,
    /// Bumped when a frame becomes ready or fails.
    pub version: RwSignal<u64>,
    /// Frames in hand, and fetches under way (the page's `data-` attributes, which the tests
    /// read).
    pub held: RwSignal<usize>,
    pub in_flight: RwSignal<usize>,
}

/// A frame's image as an object URL, or why there is none (a viewer may not have the images of
/// a recorded roll-out).
async fn frame_url(
    token: &str,
    episode: &str,
    frame: usize,
    eye: &str,
    signal: &web_sys::AbortSignal,
) -> Result<String, String> {
    let bytes = api::get_bytes_until(
        &format!("/api/episodes/{episode}/frames/{frame}?eye={eye}"),
        token,
        Some(signal),
    )
    .await?;
    let parts = js_sys::Array::of1(&js_sys::Uint8Array::from(bytes.as_slice()));
    let blob = web_sys::Blob::new_with_u8_array_sequence(&parts).map_err(|e| format!("{e:?}"))?;
    web_sys::Url::create_object_url_with_blob(&blob).map_err(|e| format!("{e:?}"))
}

fn revoke(slot: Slot) {
    match slot {
        Slot::Loading(controller) => controller.abort(),
        Slot::Ready { left, right } => {
            let _ = web_sys::Url::revoke_object_url(&left);
            let _ = web_sys::Url::revoke_object_url(&right);
        }
        Slot::Failed(_) => {}
    }
}

impl Frames {
    pub fn new(token: String, episode: String) -> Rc<Frames> {
        Rc::new(Frames {
            token,
            episode,
            slots: RefCell::new(HashMap::new()),
            version: RwSignal::new(0),
            held: RwSignal::new(0),
            in_flight: RwSignal::new(0),
        })
    }

    /// The frame's two images, when in hand.
    pub fn ready(&self, frame: usize) -> Option<(String, String)> {
        match self.slots.borrow().get(&frame) {
            Some(Slot::Ready { left, right }) => Some((left.clone(), right.clone())),
            _ => None,
        }
    }

    /// Why the frame has no images, when its fetch failed.
    pub fn failure(&self, frame: usize) -> Option<String> {
        match self.slots.borrow().get(&frame) {
            Some(Slot::Failed(why)) => Some(why.clone()),
            _ => None,
        }
    }

    /// Makes `wanted` (the cursor's frame first) the frames to have: cancels fetches of any
    /// other, starts fetches in `wanted`'s order up to [`IN_FLIGHT_MAX`] at once, and lets the
    /// farthest frames go past the cap. A failed frame is fetched again when asked for anew
    /// (`retry`: the cursor moved onto it).
    pub fn want(self: &Rc<Self>, wanted: &[usize], retry: bool) {
        let cursor = wanted.first().copied().unwrap_or(0);
        let mut slots = self.slots.borrow_mut();
        let cancelled: Vec<usize> = slots
            .iter()
            .filter(|(f, s)| matches!(s, Slot::Loading(_)) && !wanted.contains(f))
            .map(|(f, _)| *f)
            .collect();
        for frame in cancelled {
            if let Some(slot) = slots.remove(&frame) {
                revoke(slot);
            }
        }
        if retry && matches!(slots.get(&cursor), Some(Slot::Failed(_))) {
            slots.remove(&cursor);
        }
        let mut in_flight = slots
            .values()
            .filter(|s| matches!(s, Slot::Loading(_)))
            .count();
        for &frame in wanted {
            if in_flight >= IN_FLIGHT_MAX {
                break;
            }
            if slots.contains_key(&frame) {
                continue;
            }
            let Ok(controller) = web_sys::AbortController::new() else {
                break;
            };
            let signal = controller.signal();
            slots.insert(frame, Slot::Loading(controller));
            in_flight += 1;
            let this = Rc::clone(self);
            spawn_local(async move {
                let left = frame_url(&this.token, &this.episode, frame, "left", &signal).await;
                let right = match &left {
                    Ok(_) => frame_url(&this.token, &this.episode, frame, "right", &signal).await,
                    Err(e) => Err(e.clone()),
                };
                this.arrived(frame, left, right, signal.aborted());
            });
        }
        let held: Vec<usize> = slots.keys().copied().collect();
        for frame in evictions(&held, wanted, cursor) {
            if let Some(slot) = slots.remove(&frame) {
                revoke(slot);
            }
        }
        drop(slots);
        self.publish();
    }

    /// Says how many frames are in hand and fetches under way (the page may have gone).
    fn publish(&self) {
        let (held, in_flight) = {
            let slots = self.slots.borrow();
            (
                slots
                    .values()
                    .filter(|s| matches!(s, Slot::Ready { .. }))
                    .count(),
                slots
                    .values()
                    .filter(|s| matches!(s, Slot::Loading(_)))
                    .count(),
            )
        };
        let _ = self.held.try_set(held);
        let _ = self.in_flight.try_set(in_flight);
    }

    fn arrived(
        &self,
        frame: usize,
        left: Result<String, String>,
        right: Result<String, String>,
        aborted: bool,
    ) {
        let still_wanted =
            !aborted && matches!(self.slots.borrow().get(&frame), Some(Slot::Loading(_)));
        if !still_wanted {
            // Cancelled or let go meanwhile: nobody shows these.
            for url in [left, right].into_iter().flatten() {
                let _ = web_sys::Url::revoke_object_url(&url);
            }
            return;
        }
        let slot = match (left, right) {
            (Ok(left), Ok(right)) => Slot::Ready { left, right },
            (Ok(url), Err(e)) | (Err(e), Ok(url)) => {
                let _ = web_sys::Url::revoke_object_url(&url);
                Slot::Failed(e)
            }
            (Err(e), Err(_)) => Slot::Failed(e),
        };
        self.slots.borrow_mut().insert(frame, slot);
        self.publish();
        // The page may have gone meanwhile (then nothing is listening).
        let _ = self.version.try_update(|v| *v += 1);
    }

    /// Cancels every fetch and revokes every image: the page is leaving (fetches still under
    /// way hold the store until they settle, and their images are then revoked at once).
    pub fn close(&self) {
        let slots: Vec<Slot> = self.slots.borrow_mut().drain().map(|(_, s)| s).collect();
        slots.into_iter().for_each(revoke);
        self.publish();
    }
}

impl Drop for Frames {
    fn drop(&mut self) {
        self.close();
    }
}
