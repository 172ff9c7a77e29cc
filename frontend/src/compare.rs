//! Compare: a second episode beside the first on one time axis (e.g. the same evaluation trial
//! under MoE-ACT and ACT from `surgmoe eval record`). The first episode's cursor drives both:
//! the second shows its frame at the same time from its start, its predicted path, and its phase
//! bands drawn on the first's time scale.

use leptos::prelude::*;
use leptos::task::spawn_local;
use surgmoe_shared::Phase;
use surgmoe_shared::rest::EpisodeSeries;

use crate::api;
use crate::frames::Frames;
use crate::playback::{frame_at_same_time, prefetch_window};
use crate::review::words;
use crate::review::{draw_band, draw_path};

#[component]
pub fn ComparePane(
    id: String,
    token: String,
    /// The first episode's cursor, its rate and its length.
    cursor: RwSignal<usize>,
    fps: Signal<f64>,
    len: Signal<usize>,
    show_path: RwSignal<bool>,
    /// Frames a tick of the first episode's player moves (its fetches ahead follow it).
    per_tick: Signal<f64>,
) -> impl IntoView {
    let series = RwSignal::new(None::<Result<std::sync::Arc<EpisodeSeries>, String>>);
    {
        let (token, id) = (token.clone(), id.clone());
        spawn_local(async move {
            let result =
                api::get::<EpisodeSeries>(&format!("/api/episodes/{id}/series"), &token).await;
            series.set(Some(result.map(std::sync::Arc::new)));
        });
    }
    let frames = Frames::new(token, id.clone());
    {
        let kept = StoredValue::new_local(Some(std::rc::Rc::clone(&frames)));
        on_cleanup(move || {
            kept.try_update_value(|f| {
                if let Some(f) = f.take() {
                    f.close();
                }
            });
        });
    }
    // The second episode's frame at the cursor's time (`None`: it has ended by then).
    let at = Memo::new(move |_| {
        let s = series.get().and_then(Result::ok)?;
        frame_at_same_time(cursor.get(), fps.get(), s.fps, s.phase.len())
    });
    let image = RwSignal::new(None::<String>);
    let shown = RwSignal::new(None::<usize>);
    let failure = RwSignal::new(None::<String>);
    {
        let frames = std::rc::Rc::clone(&frames);
        Effect::new(move |_| {
            frames.version.track();
            let Some(frame) = at.get() else {
                return;
            };
            let n = series.with(|s| {
                s.as_ref()
                    .and_then(|s| s.as_ref().ok())
                    .map_or(0, |s| s.phase.len())
            });
            // The frames ahead too, at the player's speed in this episode's frames (the player
            // waits for the first episode's pictures only: this one may lag at high speed).
            let scale = series.with(|s| {
                s.as_ref()
                    .and_then(|s| s.as_ref().ok())
                    .map_or(1.0, |s| s.fps / fps.get_untracked().max(1e-9))
            });
            frames.want(
                &prefetch_window(frame, n, 0.0, per_tick.get() * scale, false),
                false,
            );
            if let Some((left, _)) = frames.ready(frame) {
                image.set(Some(left));
                shown.set(Some(frame));
                failure.set(None);
            } else if let Some(why) = frames.failure(frame) {
                failure.set(Some(why));
            }
        });
    }
    let path_canvas = NodeRef::<leptos::html::Canvas>::new();
    Effect::new(move |_| {
        let (Some(Ok(s)), Some(canvas)) = (series.get(), path_canvas.get()) else {
            return;
        };
        draw_path(&canvas, &s, shown.get().filter(|_| show_path.get()));
    });
    let band = NodeRef::<leptos::html::Canvas>::new();
    Effect::new(move |_| {
        let (Some(Ok(s)), Some(canvas)) = (series.get(), band.get()) else {
            return;
        };
        // On the first episode's time scale: its length in the second's frames.
        let span = (len.get() as f64 / fps.get().max(1e-9) * s.fps).round() as usize;
        let cursor_b = (cursor.get() as f64 / fps.get().max(1e-9) * s.fps).round() as usize;
        draw_band(&canvas, &s, &[], cursor_b, span);
    });
    let id_for_text = {
        let id = id.clone();
        move || id.clone()
    };
    let info = move || {
        let s = series.get().and_then(Result::ok)?;
        Some(match at.get() {
            None => words::compared_ended(&id_for_text(), s.phase.len() as f64 / s.fps.max(1e-9)),
            Some(t) => {
                let label = s
                    .phase
                    .get(t)
                    .and_then(|p| Phase::from_id(i64::from(*p)).ok())
                    .map_or("—", Phase::name);
                let predicted = s
                    .predicted_phase_probs
                    .as_ref()
                    .and_then(|p| p.get(t))
                    .and_then(Phase::argmax)
                    .map_or("—", Phase::name);
                words::compared_at(
                    &id_for_text(),
                    t,
                    t as f64 / s.fps.max(1e-9),
                    label,
                    predicted,
                )
            }
        })
    };
    let (alt, band_label) = (words::compared_eye(&id), words::compared_bands(&id));
    view! {
        <div class="compare" id="compare-pane">
            {move || match series.get() {
                None => view! { <p class="placeholder">{words::COMPARE_LOADING}</p> }.into_any(),
                Some(Err(e)) => view! { <p class="notice" role="alert">{words::cannot_compare(&e)}</p> }.into_any(),
                Some(Ok(_)) => view! {
                    <div class="eye">
                        <img id="compare-left" alt=alt.clone()
                            src=move || image.get().unwrap_or_default()
                            data-frame=move || shown.get().map(|f| f.to_string())/>
                        <canvas id="compare-path" node_ref=path_canvas class="path-overlay"
                            aria-hidden="true" hidden=move || !show_path.get()></canvas>
                    </div>
                }.into_any(),
            }}
            <p id="compare-info" class="cursor-info">{info}</p>
            <Show when=move || failure.get().is_some()>
                <p class="notice" role="alert">{move || words::no_images(&failure.get().unwrap_or_default())}</p>
            </Show>
            <canvas id="compare-band" node_ref=band width="320" height="48"
                role="img" aria-label=band_label></canvas>
        </div>
    }
}
