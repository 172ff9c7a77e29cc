//! `/review`: the recorded roll-outs and datasets the server serves, and one episode with a cursor
//! over its frames, its labelled phases and (recordings) the phases the policy predicted, and the
//! AblationCAM overlays `surgmoe saliency` made for it, when there are any.
//! Deep links: `/review?episode=DATASET/INDEX&t=FRAME`. ← and → step the cursor, Shift a second
//! at a time, Home and End jump to the ends, and a click or drag on the plots scrubs
//! (`scrub.rs`); the plotted series download as CSV (`export.rs`) and the episode as parquet.

use std::rc::Rc;

use leptos::ev;
use leptos::prelude::*;
use leptos::task::spawn_local;
use surgmoe_shared::Phase;
use surgmoe_shared::message::Role;
use surgmoe_shared::rest::{EpisodeList, EpisodeSaliency, EpisodeSeries};
use wasm_bindgen::JsCast as _;

use crate::api;
use crate::canvas::context;
use crate::frames::Frames;
use crate::palette::phase_colour;
use crate::playback::{TICK_MS, frames_per_tick, prefetch_window, step as playback_step};
use crate::scrub::{KeyPress, frame_at, key_target};

pub(crate) use crate::review_words as words;

use words::{empty_text, flag_word, outcome_name};

fn query(name: &str) -> Option<String> {
    let search = web_sys::window()?.location().search().ok()?;
    web_sys::UrlSearchParams::new_with_str(&search)
        .ok()?
        .get(name)
}

/// Rewrites the address bar's query, so the view can be linked to.
fn set_query(episode: &str, frame: usize, compare: Option<&str>) {
    if let Some(history) = web_sys::window().and_then(|w| w.history().ok()) {
        let url = match compare {
            Some(other) => format!("/review?episode={episode}&t={frame}&compare={other}"),
            None => format!("/review?episode={episode}&t={frame}"),
        };
        let _ = history.replace_state_with_url(&wasm_bindgen::JsValue::NULL, "", Some(&url));
    }
}

/// Hands `bytes` to the browser as a file download named `name`.
fn save_file(bytes: &[u8], mime: &str, name: &str) -> Result<(), String> {
    let failed = |e: wasm_bindgen::JsValue| format!("{e:?}");
    let parts = js_sys::Array::of1(&js_sys::Uint8Array::from(bytes));
    let options = web_sys::BlobPropertyBag::new();
    options.set_type(mime);
    let blob =
        web_sys::Blob::new_with_u8_array_sequence_and_options(&parts, &options).map_err(failed)?;
    let url = web_sys::Url::create_object_url_with_blob(&blob).map_err(failed)?;
    let document = web_sys::window()
        .and_then(|w| w.document())
        .ok_or("no document")?;
    let link: web_sys::HtmlAnchorElement = document
        .create_element("a")
        .map_err(failed)?
        .dyn_into()
        .map_err(|_| "not a link".to_owned())?;
    link.set_href(&url);
    link.set_download(name);
    link.click();
    // The click has started the download; the URL is not needed after it.
    let _ = web_sys::Url::revoke_object_url(&url);
    Ok(())
}

/// The tag of the element a keyboard event is aimed at (`INPUT`, `BUTTON`, …), if any.
fn target_tag(event: &web_sys::KeyboardEvent) -> Option<String> {
    event
        .target()
        .and_then(|t| t.dyn_into::<web_sys::Element>().ok())
        .map(|e| e.tag_name())
}

/// An authenticated image as an object URL.
async fn image_url(token: &str, path: &str) -> Option<String> {
    let bytes = api::get_bytes(path, token).await.ok()?;
    let parts = js_sys::Array::of1(&js_sys::Uint8Array::from(bytes.as_slice()));
    let blob = web_sys::Blob::new_with_u8_array_sequence(&parts).ok()?;
    web_sys::Url::create_object_url_with_blob(&blob).ok()
}

/// A policy as the compare menu shows it: a checkpoint's directory name, not its whole path.
fn short_policy(policy: &str) -> &str {
    policy
        .trim_end_matches('/')
        .rsplit('/')
        .next()
        .unwrap_or(policy)
}

#[component]
pub fn Review(token: String, role: Role) -> impl IntoView {
    let episodes = RwSignal::new(None::<Result<EpisodeList, String>>);
    let selected = RwSignal::new(query("episode"));
    // Bumped to read the list again (a flag changed).
    let reload = RwSignal::new(0u64);
    {
        let token = token.clone();
        Effect::new(move |_| {
            reload.track();
            let token = token.clone();
            spawn_local(async move {
                let list = api::get::<EpisodeList>("/api/episodes", &token).await;
                // A failed reread keeps the list it had (a flag's own notice says what failed).
                if list.is_ok() || episodes.get_untracked().is_none() {
                    episodes.set(Some(list));
                }
            });
        });
    }
    let others = Signal::derive(move || {
        episodes
            .get()
            .and_then(Result::ok)
            .map(|list| {
                list.episodes
                    .iter()
                    .map(|e| {
                        let label = match &e.policy {
                            Some(policy) => format!("{} · {}", e.id, short_policy(policy)),
                            None => e.id.clone(),
                        };
                        (e.id.clone(), label)
                    })
                    .collect()
            })
            .unwrap_or_default()
    });
    let on_flag_change = Callback::new(move |()| reload.update(|r| *r += 1));
    view! {
        <div class="review">
            <section class="episode-list" tabindex="0" aria-label=words::EPISODES>
                <h2>{words::EPISODES}</h2>
                {move || match episodes.get() {
                    None => view! { <p class="placeholder">{words::LOADING}</p> }.into_any(),
                    Some(Err(e)) => view! { <p class="notice" role="alert">{e}</p> }.into_any(),
                    Some(Ok(list)) if list.episodes.is_empty() && list.recording.is_none() => view! {
                        <p class="placeholder" id="episodes-empty">{empty_text(&list)}</p>
                    }.into_any(),
                    Some(Ok(list)) => view! {
                        <table id="episodes">
                            <thead><tr><th>{words::COL_EPISODE}</th><th>{words::COL_ROLLOUT}</th><th>{words::COL_OUTCOME}</th><th>{words::COL_FRAMES}</th><th>{words::COL_SECONDS}</th><th>{words::COL_FLAG}</th></tr></thead>
                            <tbody>
                            {list.recording.clone().map(|open| view! {
                                <tr class="recording" id="episode-recording">
                                    <td>{format!("{}/{}", open.dataset, open.index)}</td>
                                    <td>{open.rollout_id.clone().unwrap_or_default()}</td>
                                    <td>{words::RECORDING}</td>
                                    <td>{open.frames}</td>
                                    <td></td>
                                    <td></td>
                                </tr>
                            })}
                            {list.episodes.into_iter().map(|e| {
                                let id = e.id.clone();
                                let current = { let id = id.clone(); move || selected.get().as_deref() == Some(id.as_str()) };
                                view! {
                                    <tr class:current=current on:click=move |_| selected.set(Some(id.clone()))>
                                        <td>{e.id.clone()}</td>
                                        <td>{e.rollout_id.clone().unwrap_or_default()}</td>
                                        <td>{outcome_name(e.outcome)}</td>
                                        <td>{e.frames}</td>
                                        <td>{format!("{:.1}", e.duration_s)}</td>
                                        <td class="flag-cell" title=e.flag.as_ref().map(|f| f.note.clone())>
                                            {e.flag.as_ref().map(|f| format!("⚑ {}", flag_word(f.reason)))}
                                        </td>
                                    </tr>
                                }
                            }).collect_view()}
                            </tbody>
                        </table>
                    }.into_any(),
                }}
            </section>
            {move || selected.get().map(|id| {
                let token = token.clone();
                view! { <EpisodeView id=id token=token role=role others=others on_flag_change=on_flag_change/> }
            })}
        </div>
    }
}

#[component]
fn EpisodeView(
    id: String,
    token: String,
    role: Role,
    /// The other episodes to compare with: id and label.
    others: Signal<Vec<(String, String)>>,
    /// A flag was set or cleared (the list shows flags).
    on_flag_change: Callback<()>,
) -> impl IntoView {
    let series = RwSignal::new(None::<Result<std::sync::Arc<EpisodeSeries>, String>>);
    let compare = RwSignal::new(
        query("compare").filter(|_| query("episode").as_deref() == Some(id.as_str())),
    );
    let show_path = RwSignal::new(true);
    let path_canvas = NodeRef::<leptos::html::Canvas>::new();
    let id_for_compare = id.clone();
    let start = query("t")
        .filter(|_| query("episode").as_deref() == Some(id.as_str()))
        .and_then(|t| t.parse().ok())
        .unwrap_or(0usize);
    let cursor = RwSignal::new(start);
    let images = RwSignal::new((None::<String>, None::<String>));
    // The frame whose images are shown (the cursor's, once they are in hand).
    let shown = RwSignal::new(None::<usize>);
    // Why the frame's images are not shown (said, not left blank).
    let image_error = RwSignal::new(None::<String>);
    let frames = Frames::new(token.clone(), id.clone());
    {
        // Cleanups must be Send: the store is reached through a local stored value.
        let kept = StoredValue::new_local(Some(Rc::clone(&frames)));
        on_cleanup(move || {
            kept.try_update_value(|f| {
                if let Some(f) = f.take() {
                    f.close();
                }
            });
        });
    }
    let (frames_held, frames_in_flight) = (frames.held, frames.in_flight);
    // The address names the episode compared with, too.
    {
        let id = id.clone();
        Effect::new(move |previous: Option<()>| {
            let other = compare.get();
            if previous.is_some() {
                set_query(&id, cursor.get_untracked(), other.as_deref());
            }
        });
    }
    // The policy's chunk at the shown frame, over the left image.
    Effect::new(move |_| {
        let (Some(Ok(s)), Some(canvas)) = (series.get(), path_canvas.get()) else {
            return;
        };
        let frame = shown.get().filter(|_| show_path.get());
        draw_path(&canvas, &s, frame);
    });
    let path_text = move || {
        let s = series.get().and_then(Result::ok)?;
        let Some(paths) = &s.predicted_path_left else {
            return Some(words::NO_PATH.to_owned());
        };
        let frame = shown.get()?;
        let steps = paths.get(frame).map_or(0, Vec::len);
        Some(if !show_path.get() {
            words::PATH_HIDDEN.to_owned()
        } else if steps == 0 {
            words::no_chunk(frame)
        } else {
            words::chunk_drawn(frame, steps)
        })
    };
    {
        let (token, id) = (token.clone(), id.clone());
        spawn_local(async move {
            let result =
                api::get::<EpisodeSeries>(&format!("/api/episodes/{id}/series"), &token).await;
            if let Ok(s) = &result {
                cursor.update(|c| *c = (*c).min(s.phase.len().saturating_sub(1)));
            }
            series.set(Some(result.map(std::sync::Arc::new)));
        });
    }
    let len = move || {
        series
            .get()
            .and_then(Result::ok)
            .map_or(0, |s| s.phase.len())
    };
    let fps = move || series.get().and_then(Result::ok).map_or(30.0, |s| s.fps);
    let playing = RwSignal::new(false);
    let speed = RwSignal::new(1.0f64);
    let looping = RwSignal::new(false);
    // The player's fraction of a frame carried between ticks.
    let carry = StoredValue::new(0.0f64);
    // Show the cursor's frame once its images are in hand, and keep the next ones coming
    // (those the player will show at this speed); a fetch the cursor left behind is cancelled.
    {
        let (frames, id) = (Rc::clone(&frames), id.clone());
        let last_cursor = StoredValue::new(usize::MAX);
        Effect::new(move |_| {
            let frame = cursor.get();
            frames.version.track();
            let n = len();
            let moved = last_cursor.get_value() != frame;
            last_cursor.set_value(frame);
            if moved {
                set_query(&id, frame, compare.get_untracked().as_deref());
            }
            if n == 0 {
                return;
            }
            let per_tick = frames_per_tick(fps(), speed.get());
            frames.want(
                &prefetch_window(frame, n, carry.get_value(), per_tick, looping.get()),
                moved,
            );
            if let Some((left, right)) = frames.ready(frame) {
                images.set((Some(left), Some(right)));
                shown.set(Some(frame));
                image_error.set(None);
            } else if let Some(why) = frames.failure(frame) {
                image_error.set(Some(why));
            }
        });
    }
    let keys = window_event_listener(ev::keydown, move |event: web_sys::KeyboardEvent| {
        let n = len();
        let key = event.key();
        let tag = target_tag(&event);
        let press = KeyPress {
            key: &key,
            shift: event.shift_key(),
            other_modifier: event.ctrl_key() || event.alt_key() || event.meta_key(),
            // Fields and menus use the arrows, Home and End; a button (focused after a click)
            // does not, and keeps only Space.
            in_control: matches!(tag.as_deref(), Some("INPUT" | "SELECT" | "TEXTAREA")),
        };
        let on_button = tag.as_deref() == Some("BUTTON");
        if let Some(target) = key_target(press, cursor.get_untracked(), n) {
            event.prevent_default();
            cursor.set(target);
        } else if key == " " && n > 0 && !press.in_control && !on_button && !press.other_modifier {
            // A focused button takes Space itself (a second toggle would undo it).
            event.prevent_default();
            playing.update(|p| *p = !*p);
        }
    });
    // A click or drag on a plot puts the cursor on the frame under the pointer; hovering
    // reads the values there out.
    let hover = RwSignal::new(None::<usize>);
    let scrub = move |event: web_sys::PointerEvent| {
        let Some(canvas) = event
            .target()
            .and_then(|t| t.dyn_into::<web_sys::HtmlCanvasElement>().ok())
        else {
            return;
        };
        let (area_left, area_width) = crate::plot::css_area(&canvas);
        let x = f64::from(event.client_x()) - canvas.get_bounding_client_rect().left() - area_left;
        let frame = frame_at(x, area_width, len());
        if event.buttons() & 1 == 0 {
            hover.set(frame);
            return;
        }
        if event.type_() == "pointerdown" {
            let _ = canvas.set_pointer_capture(event.pointer_id());
            playing.set(false);
        }
        if let Some(frame) = frame {
            cursor.set(frame);
        }
    };
    let unhover = move |_: web_sys::PointerEvent| hover.set(None);
    // Playback: the cursor advances at the episode's rate times the speed, but only onto a
    // frame whose images are in hand (or that has none to wait for): it waits for the picture
    // rather than run ahead of it, so the image and the text name the same frame.
    let player = {
        let frames = Rc::clone(&frames);
        set_interval_with_handle(
            move || {
                if !playing.get_untracked() {
                    return;
                }
                let per_tick = frames_per_tick(fps(), speed.get_untracked());
                let s = playback_step(
                    cursor.get_untracked(),
                    len(),
                    carry.get_value(),
                    per_tick,
                    looping.get_untracked(),
                );
                let Some(next) = s.next else {
                    carry.set_value(s.carry);
                    return;
                };
                if frames.ready(next).is_none() && frames.failure(next).is_none() {
                    // Not in hand yet: ask for it first (the window follows the carry), and wait.
                    let window = prefetch_window(
                        cursor.get_untracked(),
                        len(),
                        carry.get_value(),
                        per_tick,
                        looping.get_untracked(),
                    );
                    frames.want(&window, false);
                    return;
                }
                carry.set_value(s.carry);
                cursor.set(next);
                if s.ended {
                    playing.set(false);
                }
            },
            std::time::Duration::from_millis(TICK_MS as u64),
        )
        .ok()
    };
    on_cleanup(move || {
        keys.remove();
        if let Some(p) = player {
            p.clear();
        }
    });
    let phasenet = RwSignal::new(PhaseNetRun::default());
    let worker = StoredValue::new_local(None::<Rc<RunningWorker>>);
    on_cleanup(move || {
        worker.try_update_value(|w| {
            if let Some(w) = w.take() {
                w.stop();
            }
        });
    });
    let run_phasenet = {
        let (token, id) = (token.clone(), id.clone());
        move |_| {
            let frames = len();
            if frames == 0 || phasenet.get_untracked().status == RunStatus::Running {
                return;
            }
            // A new run ends the last one's worker: none is left running behind the page.
            worker.update_value(|w| {
                if let Some(w) = w.take() {
                    w.stop();
                }
            });
            let generation = phasenet.get_untracked().generation + 1;
            phasenet.set(PhaseNetRun {
                status: RunStatus::Running,
                probs: vec![None; frames],
                generation,
                ..PhaseNetRun::default()
            });
            match start_worker(&token, &id, frames, phasenet, generation) {
                Ok(running) => worker.set_value(Some(running)),
                Err(e) => phasenet.update(|p| p.status = RunStatus::Failed(e)),
            }
        }
    };
    // A run that has finished or failed needs its worker no more.
    Effect::new(move |_| {
        let ended = phasenet.with(|p| matches!(p.status, RunStatus::Done | RunStatus::Failed(_)));
        if ended {
            worker.update_value(|w| {
                if let Some(w) = w.take() {
                    w.stop();
                }
            });
        }
    });
    let cancel_phasenet = move |_| {
        worker.update_value(|w| {
            if let Some(w) = w.take() {
                w.stop();
            }
        });
        phasenet.update(|p| {
            if p.status == RunStatus::Running {
                p.status = RunStatus::Cancelled;
                // Whatever a chunk still in flight brings belongs to no run.
                p.generation += 1;
            }
        });
    };
    // Exports: the plotted series as CSV (with PhaseNet's where it ran), the episode's parquet.
    let export_error = RwSignal::new(None::<String>);
    let export_csv = {
        let id = id.clone();
        move |_| {
            let Some(Ok(s)) = series.get_untracked() else {
                return;
            };
            let csv = phasenet.with_untracked(|p| crate::export::series_csv(&s, &p.probs));
            export_error.set(
                save_file(
                    csv.as_bytes(),
                    "text/csv",
                    &crate::export::file_name(&id, "csv"),
                )
                .err(),
            );
        }
    };
    let export_parquet = {
        let (token, id) = (token.clone(), id.clone());
        move |_| {
            let (token, id) = (token.clone(), id.clone());
            spawn_local(async move {
                let result = api::get_bytes(&format!("/api/episodes/{id}/download"), &token)
                    .await
                    .and_then(|bytes| {
                        save_file(
                            &bytes,
                            "application/vnd.apache.parquet",
                            &crate::export::file_name(&id, "parquet"),
                        )
                    });
                export_error.set(result.err());
            });
        }
    };
    let band = NodeRef::<leptos::html::Canvas>::new();
    let plot = NodeRef::<leptos::html::Canvas>::new();
    let gate_plot = NodeRef::<leptos::html::Canvas>::new();
    let action_plot = NodeRef::<leptos::html::Canvas>::new();
    Effect::new(move |_| {
        let (Some(Ok(s)), Some(canvas)) = (series.get(), band.get()) else {
            return;
        };
        let at = cursor.get();
        phasenet.with(|p| draw_band(&canvas, &s, &p.probs, at, s.phase.len()));
        if let Some(canvas) = plot.get() {
            draw_tip(&canvas, &s, at);
        }
        if let Some(canvas) = action_plot.get() {
            draw_actions(&canvas, &s, at);
        }
        if let Some(canvas) = gate_plot.get() {
            draw_gate(&canvas, &s, at);
        }
    });
    let readout = move || {
        let s = series.get().and_then(Result::ok)?;
        let t = hover.get()?;
        Some(crate::export::readout(&s, t))
    };
    let analysis = Memo::new(move |_| {
        let s = series.get().and_then(Result::ok)?;
        phasenet.with(|p| (p.status == RunStatus::Done).then(|| analyse(&s, &p.probs)))
    });
    let at_cursor = move || {
        let s = series.get().and_then(Result::ok)?;
        let t = cursor.get();
        let label = Phase::from_id(i64::from(*s.phase.get(t)?)).ok()?;
        let predicted = s
            .predicted_phase_probs
            .as_ref()
            .and_then(|p| p.get(t))
            .and_then(Phase::argmax);
        let tip = s.tip_m.get(t)?;
        Some(words::at_cursor(
            t,
            s.timestamp_s.get(t).copied().unwrap_or(0.0),
            label.name(),
            predicted.map_or("—", Phase::name),
            *tip,
            s.gripper_closed.get(t).copied().unwrap_or(false),
        ))
    };
    view! {
        <section class="episode" id="episode-view">
            <h2>{id.clone()}</h2>
            {move || match series.get() {
                None => view! { <p class="placeholder">{words::LOADING}</p> }.into_any(),
                Some(Err(e)) => view! { <p class="notice" role="alert">{e}</p> }.into_any(),
                Some(Ok(_)) => view! {
                    <div class="frames">
                        <Show when=move || image_error.get().is_some()>
                            <p id="review-image-error" class="notice" role="alert">
                                {move || words::no_images(&image_error.get().unwrap_or_default())}
                            </p>
                        </Show>
                        <div class="eye">
                            <img id="review-left" alt=words::LEFT_EYE src=move || images.get().0.unwrap_or_default()
                                data-frame=move || shown.get().map(|f| f.to_string())/>
                            <canvas id="review-path" node_ref=path_canvas class="path-overlay"
                                aria-hidden="true" hidden=move || !show_path.get()></canvas>
                        </div>
                        <img id="review-right" alt=words::RIGHT_EYE src=move || images.get().1.unwrap_or_default()
                            data-frame=move || shown.get().map(|f| f.to_string())/>
                        {
                            let token = token.clone();
                            move || compare.get().map(|other| view! {
                                <crate::compare::ComparePane id=other token=token.clone() cursor=cursor
                                    fps=Signal::derive(fps) len=Signal::derive(len) show_path=show_path
                                    per_tick=Signal::derive(move || frames_per_tick(fps(), speed.get()))/>
                            })
                        }
                    </div>
                    <p id="review-frames-status" class="legend-text"
                        data-held=move || frames_held.get().to_string()
                        data-in-flight=move || frames_in_flight.get().to_string()>
                        {move || path_text()}
                    </p>
                    <input id="cursor" type="range" aria-label=words::CURSOR_LABEL min="0" max=move || len().saturating_sub(1)
                        prop:value=move || cursor.get().to_string()
                        on:input=move |event| {
                            let value = event.target()
                                .and_then(|t| t.dyn_into::<web_sys::HtmlInputElement>().ok())
                                .and_then(|i| i.value().parse().ok());
                            if let Some(v) = value { cursor.set(v); }
                        }/>
                    <div class="player">
                        <button id="play" on:click=move |_| playing.update(|p| *p = !*p)>
                            {move || if playing.get() { words::PAUSE } else { words::PLAY }}
                        </button>
                        <label>{words::SPEED}
                            <select id="speed" on:change=move |event| {
                                let value = event.target()
                                    .and_then(|t| t.dyn_into::<web_sys::HtmlSelectElement>().ok())
                                    .and_then(|s| s.value().parse().ok());
                                if let Some(v) = value { speed.set(v); }
                            }>
                                {[0.25, 0.5, 1.0, 2.0, 4.0].map(|v| view! {
                                    <option value=v.to_string() selected=v == 1.0>{format!("{v}×")}</option>
                                }).collect_view()}
                            </select>
                        </label>
                        <label><input id="loop" type="checkbox" prop:checked=move || looping.get()
                            on:change=move |_| looping.update(|l| *l = !*l)/>{words::LOOP}</label>
                        <label><input id="show-path" type="checkbox" prop:checked=move || show_path.get()
                            on:change=move |_| show_path.update(|s| *s = !*s)/>{words::SHOW_PATH}</label>
                        <label>{words::COMPARE_WITH}
                            <select id="compare" on:change=move |event| {
                                let value = event.target()
                                    .and_then(|t| t.dyn_into::<web_sys::HtmlSelectElement>().ok())
                                    .map(|s| s.value());
                                compare.set(value.filter(|v| !v.is_empty()));
                            }>
                                <option value="" selected=move || compare.get().is_none()>{words::NO_COMPARE}</option>
                                {
                                    let id_for_compare = id_for_compare.clone();
                                    move || others.get().into_iter().filter(|(other, _)| *other != id_for_compare).map(|(other, label)| {
                                        let chosen = { let other = other.clone(); move || compare.get().as_deref() == Some(other.as_str()) };
                                        view! { <option value=other.clone() selected=chosen>{label}</option> }
                                    }).collect_view()
                                }
                            </select>
                        </label>
                    </div>
                    <p id="cursor-info" class="cursor-info">{move || at_cursor().unwrap_or_default()}</p>
                    <p id="plot-readout" class="cursor-info readout" aria-live="off">
                        {move || readout().unwrap_or_else(|| words::HOVER_HINT.to_owned())}
                    </p>
                    <canvas id="tip-plot" node_ref=plot width="1200" height="150"
                        on:pointerdown=scrub on:pointermove=scrub on:pointerleave=unhover
                        role="img" aria-label=words::TIP_PLOT_LABEL></canvas>
                    <p class="legend-text">
                        <span class="swatch" style="background:#d55e00"></span>" x · "
                        <span class="swatch" style="background:#009e73"></span>" y · "
                        <span class="swatch" style="background:#56b4e9"></span>" z: the tip in the camera frame, mm · grey band: the gripper closed · ▼ a supervisor event"
                    </p>
                    <canvas id="action-plot" node_ref=action_plot width="1200" height="110"
                        on:pointerdown=scrub on:pointermove=scrub on:pointerleave=unhover
                        role="img" aria-label=words::ACTION_PLOT_LABEL></canvas>
                    <p class="legend-text">{words::ACTION_LEGEND}</p>
                    <canvas id="gate-plot" node_ref=gate_plot width="1200" height="110"
                        on:pointerdown=scrub on:pointermove=scrub on:pointerleave=unhover
                        role="img" aria-label=words::GATE_PLOT_LABEL></canvas>
                    <p class="legend-text">{move || if series.get().and_then(Result::ok).is_some_and(|s| s.predicted_phase_probs.is_some()) {
                        words::GATE_LEGEND
                    } else {
                        words::GATE_NONE
                    }}</p>
                    <canvas id="phase-band" node_ref=band width="1200" height="90"
                        on:pointerdown=scrub on:pointermove=scrub on:pointerleave=unhover
                        role="img" aria-label=words::BANDS_LABEL></canvas>
                    <p class="legend-text">{words::BANDS_LEGEND}</p>
                    <div class="phasenet">
                        <button id="run-phasenet" on:click=run_phasenet.clone()
                            disabled=move || phasenet.get().status == RunStatus::Running>{words::RUN_PHASENET}</button>
                        <Show when=move || phasenet.get().status == RunStatus::Running>
                            <button id="cancel-phasenet" on:click=cancel_phasenet>{words::CANCEL}</button>
                        </Show>
                        <span id="phasenet-status">{move || phasenet.get().describe()}</span>
                    </div>
                    <div class="export">
                        <button id="export-csv" on:click=export_csv.clone()
                            title=words::CSV_TITLE>{words::DOWNLOAD_CSV}</button>
                        <button id="export-parquet" on:click=export_parquet.clone()
                            title=words::PARQUET_TITLE>{words::DOWNLOAD_PARQUET}</button>
                        <Show when=move || export_error.get().is_some()>
                            <span class="notice" role="alert">{move || words::export_failed(&export_error.get().unwrap_or_default())}</span>
                        </Show>
                    </div>
                    <p id="phasenet-at-cursor" class="cursor-info">{move || {
                        let t = cursor.get();
                        phasenet.with(|p| p.probs.get(t).copied().flatten()).map(|probs| {
                            Phase::ALL.iter().map(|ph| format!("{} {:.0}%", ph.name(), probs[usize::from(ph.id())] * 100.0))
                                .collect::<Vec<_>>().join(" · ")
                        }).map(|text| words::phasenet_at_cursor(&text)).unwrap_or_default()
                    }}</p>
                    <crate::flagging::FlagPanel id=id.clone() token=token.clone() role=role on_change=on_flag_change/>
                    {move || analysis.get().map(|a| view! { <Analysis analysis=a cursor=cursor/> })}
                    <Saliency id=id.clone() token=token.clone() cursor=cursor/>
                }.into_any(),
            }}
        </section>
    }
}

/// The phase bands of `series` (the labeller's, the policy's, PhaseNet's) with the cursor, over
/// a width that spans `span` frames (the episode's own length, or the one it is compared with).
pub(crate) fn draw_band(
    canvas: &web_sys::HtmlCanvasElement,
    series: &EpisodeSeries,
    phasenet: &[Option<[f32; 5]>],
    cursor: usize,
    span: usize,
) {
    let Some(ctx) = context(canvas) else {
        return;
    };
    let (w, h) = (f64::from(canvas.width()), f64::from(canvas.height()));
    ctx.set_fill_style_str("#0b0f14");
    ctx.fill_rect(0.0, 0.0, w, h);
    let frames = span.max(1);
    let step = (w - crate::plot::LEFT - crate::plot::RIGHT) / frames as f64;
    let x = |t: usize| crate::plot::x_of(t as f64, w, frames);
    let rows = 3.0;
    let row = (h - 10.0) / rows;
    let top = 10.0;
    ctx.set_font("12px system-ui, sans-serif");
    ctx.set_fill_style_str("#9aa7b4");
    for (i, name) in ["labels", "policy", "PhaseNet"].iter().enumerate() {
        let _ = ctx.fill_text(name, 4.0, top + row * i as f64 + row / 2.0 + 4.0);
    }
    for (t, phase) in series.phase.iter().enumerate() {
        ctx.set_fill_style_str(phase_colour(*phase));
        ctx.fill_rect(x(t), top + 2.0, step.max(1.0), row - 4.0);
    }
    if let Some(predicted) = &series.predicted_phase_probs {
        for (t, probs) in predicted.iter().enumerate() {
            let phase = Phase::argmax(probs).map_or(0, Phase::id);
            ctx.set_fill_style_str(phase_colour(phase));
            ctx.fill_rect(x(t), top + row + 2.0, step.max(1.0), row - 4.0);
        }
    }
    for (t, probs) in phasenet.iter().enumerate() {
        if let Some(probs) = probs {
            let phase = Phase::argmax(probs).map_or(0, Phase::id);
            ctx.set_fill_style_str(phase_colour(phase));
            ctx.fill_rect(x(t), top + 2.0 * row + 2.0, step.max(1.0), row - 4.0);
        }
    }
    crate::plot::draw_events(&ctx, &event_frames(series), w, h, frames);
    crate::plot::draw_cursor(&ctx, cursor, w, h, frames);
}

/// The chunk the policy predicted at `frame` (recordings with their camera), drawn over the
/// left image as the live console drew it: the path in the colour of the phase the gate chose,
/// a dot where it starts. The canvas says how many points it drew (`data-points`).
pub(crate) fn draw_path(
    canvas: &web_sys::HtmlCanvasElement,
    series: &EpisodeSeries,
    frame: Option<usize>,
) {
    let ratio = web_sys::window().map_or(1.0, |w| w.device_pixel_ratio());
    let (cw, ch) = (
        (f64::from(canvas.client_width()) * ratio).round() as u32,
        (f64::from(canvas.client_height()) * ratio).round() as u32,
    );
    if (canvas.width(), canvas.height()) != (cw.max(1), ch.max(1)) {
        canvas.set_width(cw.max(1));
        canvas.set_height(ch.max(1));
    }
    let Some(ctx) = context(canvas) else {
        return;
    };
    let (w, h) = (f64::from(canvas.width()), f64::from(canvas.height()));
    ctx.clear_rect(0.0, 0.0, w, h);
    let path = frame.and_then(|f| {
        series
            .predicted_path_left
            .as_ref()
            .and_then(|p| p.get(f))
            .map(|path| (f, path))
    });
    let mut drawn = 0usize;
    if let Some((f, path)) = path {
        let phase = series
            .predicted_phase_probs
            .as_ref()
            .and_then(|p| p.get(f))
            .and_then(Phase::argmax)
            .map_or(0, Phase::id);
        let unit = (h / 120.0).max(1.0);
        ctx.set_line_width(2.0 * unit);
        ctx.set_stroke_style_str(phase_colour(phase));
        ctx.begin_path();
        let mut pen_down = false;
        for point in path {
            match point {
                Some([u, v]) => {
                    let (x, y) = (f64::from(*u) * w, f64::from(*v) * h);
                    if pen_down {
                        ctx.line_to(x, y);
                    } else {
                        ctx.move_to(x, y);
                    }
                    pen_down = true;
                    drawn += 1;
                }
                None => pen_down = false,
            }
        }
        ctx.stroke();
        if let Some(Some([u, v])) = path.first() {
            ctx.set_fill_style_str("#e6edf3");
            ctx.begin_path();
            let _ = ctx.arc(
                f64::from(*u) * w,
                f64::from(*v) * h,
                3.0 * unit,
                0.0,
                std::f64::consts::TAU,
            );
            ctx.fill();
        }
    }
    let _ = canvas.set_attribute("data-points", &drawn.to_string());
}

#[derive(Debug, Clone, PartialEq, Default)]
enum RunStatus {
    #[default]
    NotRun,
    Running,
    Done,
    Cancelled,
    Failed(String),
}

/// PhaseNet's run over the episode: per-frame probabilities as they arrive.
#[derive(Debug, Clone, PartialEq, Default)]
struct PhaseNetRun {
    status: RunStatus,
    probs: Vec<Option<[f32; 5]>>,
    done: usize,
    /// Inference time in the worker, milliseconds, over `done` frames.
    inference_ms: f64,
    /// Which run this is: a worker's messages update only the run it was started for.
    generation: u64,
}

impl PhaseNetRun {
    fn describe(&self) -> String {
        let rate = if self.inference_ms > 0.0 {
            format!(
                ", {:.0} frames/s in the worker",
                self.done as f64 * 1e3 / self.inference_ms
            )
        } else {
            String::new()
        };
        match &self.status {
            RunStatus::NotRun => words::PHASENET_NOT_RUN.to_owned(),
            RunStatus::Running => words::phasenet_running(self.done, self.probs.len(), &rate),
            RunStatus::Done => words::phasenet_done(self.done, &rate),
            RunStatus::Cancelled => words::phasenet_cancelled(self.done, self.probs.len()),
            RunStatus::Failed(e) => words::phasenet_failed(e),
        }
    }
}

/// The worker and the callbacks that keep it answering.
struct RunningWorker {
    worker: web_sys::Worker,
    _on_message: wasm_bindgen::closure::Closure<dyn FnMut(web_sys::MessageEvent)>,
    _on_error: wasm_bindgen::closure::Closure<dyn FnMut(web_sys::Event)>,
}

impl RunningWorker {
    /// Ends the worker. Its handlers are unset first: an event it had already queued must not
    /// reach callbacks that are about to be dropped.
    fn stop(&self) {
        self.worker.set_onmessage(None);
        self.worker.set_onerror(None);
        self.worker.terminate();
    }
}

/// Frames per message to the worker.
const CHUNK: usize = 16;

fn js_object(entries: &[(&str, &wasm_bindgen::JsValue)]) -> js_sys::Object {
    let object = js_sys::Object::new();
    for (key, value) in entries {
        let _ = js_sys::Reflect::set(&object, &(*key).into(), value);
    }
    object
}

fn buffer(bytes: &[u8]) -> wasm_bindgen::JsValue {
    js_sys::Uint8Array::from(bytes).buffer().into()
}

/// Starts the worker: loads PhaseNet, then feeds it the episode's frames a chunk at a time.
fn start_worker(
    token: &str,
    episode: &str,
    frames: usize,
    run: RwSignal<PhaseNetRun>,
    generation: u64,
) -> Result<Rc<RunningWorker>, String> {
    // Updates the run only while it is still the one this worker was started for.
    let update = move |f: &dyn Fn(&mut PhaseNetRun)| {
        let _ = run.try_update(|r| {
            if r.generation == generation {
                f(r);
            }
        });
    };
    let options = web_sys::WorkerOptions::new();
    options.set_type(web_sys::WorkerType::Module);
    let worker = web_sys::Worker::new_with_options("/review-worker.js", &options)
        .map_err(|e| words::worker_cannot_start(&format!("{e:?}")))?;
    let (token, episode) = (token.to_owned(), episode.to_owned());
    // Sends chunk k; the worker's "done" for it asks for the next.
    let send_chunk: Rc<dyn Fn(usize)> = {
        let worker = worker.clone();
        let (token, episode) = (token.clone(), episode.clone());
        Rc::new(move |chunk: usize| {
            let (worker, token, episode) = (worker.clone(), token.clone(), episode.clone());
            spawn_local(async move {
                let first = chunk * CHUNK;
                let list = js_sys::Array::new();
                for frame in first..(first + CHUNK).min(frames) {
                    let fetch = |eye: &'static str| {
                        let path =
                            format!("/api/episodes/{episode}/frames/{frame}?eye={eye}&format=jpeg");
                        let token = token.clone();
                        async move { api::get_bytes(&path, &token).await }
                    };
                    match (fetch("left").await, fetch("right").await) {
                        (Ok(left), Ok(right)) => {
                            list.push(&js_object(&[
                                ("left", &buffer(&left)),
                                ("right", &buffer(&right)),
                            ]));
                        }
                        (Err(e), _) | (_, Err(e)) => {
                            update(&|r| r.status = RunStatus::Failed(e.clone()));
                            return;
                        }
                    }
                }
                let message = js_object(&[
                    ("type", &"run".into()),
                    ("first", &(first as f64).into()),
                    ("frames", &list),
                ]);
                let _ = worker.post_message(&message);
            });
        })
    };
    let next_chunk = Rc::new(std::cell::Cell::new(0usize));
    let on_message = {
        let send_chunk = Rc::clone(&send_chunk);
        wasm_bindgen::closure::Closure::<dyn FnMut(web_sys::MessageEvent)>::new(
            move |event: web_sys::MessageEvent| {
                let data = event.data();
                let get = |key: &str| js_sys::Reflect::get(&data, &key.into()).ok();
                let kind = get("type").and_then(|v| v.as_string()).unwrap_or_default();
                match kind.as_str() {
                    "loaded" => send_chunk(0),
                    "result" => {
                        let index = get("index").and_then(|v| v.as_f64()).unwrap_or(-1.0);
                        let probs: Vec<f32> = get("probs")
                            .map(|v| {
                                js_sys::Array::from(&v)
                                    .iter()
                                    .filter_map(|x| x.as_f64())
                                    .map(|x| x as f32)
                                    .collect()
                            })
                            .unwrap_or_default();
                        if index >= 0.0 && probs.len() == 5 {
                            update(&|r| {
                                if let Some(slot) = r.probs.get_mut(index as usize) {
                                    *slot =
                                        Some([probs[0], probs[1], probs[2], probs[3], probs[4]]);
                                    r.done += 1;
                                }
                            });
                        }
                    }
                    "done" => {
                        let ms = get("ms").and_then(|v| v.as_f64()).unwrap_or(0.0);
                        let finished = run
                            .try_update(|r| {
                                if r.generation != generation || r.status != RunStatus::Running {
                                    return true;
                                }
                                r.inference_ms += ms;
                                if r.done >= r.probs.len() {
                                    r.status = RunStatus::Done;
                                }
                                r.status == RunStatus::Done
                            })
                            .unwrap_or(true);
                        if !finished {
                            next_chunk.set(next_chunk.get() + 1);
                            send_chunk(next_chunk.get());
                        }
                    }
                    "error" => {
                        let message = get("message")
                            .and_then(|v| v.as_string())
                            .unwrap_or_default();
                        update(&|r| r.status = RunStatus::Failed(message.clone()));
                    }
                    _ => {}
                }
            },
        )
    };
    use wasm_bindgen::JsCast as _;
    worker.set_onmessage(Some(on_message.as_ref().unchecked_ref()));
    // A worker that fails to load or dies says so instead of leaving the run "running".
    // A script that fails to load fires a plain `Event`; an error inside it an `ErrorEvent`.
    let on_error = wasm_bindgen::closure::Closure::<dyn FnMut(web_sys::Event)>::new(
        move |event: web_sys::Event| {
            event.prevent_default();
            let message = event
                .dyn_ref::<web_sys::ErrorEvent>()
                .map(web_sys::ErrorEvent::message)
                .unwrap_or_default();
            let message = words::worker_stopped(&message);
            update(&|r| r.status = RunStatus::Failed(message.clone()));
        },
    );
    worker.set_onerror(Some(on_error.as_ref().unchecked_ref()));
    {
        let worker = worker.clone();
        spawn_local(async move {
            let config = api::get_bytes("/api/models/phasenet/config", &token).await;
            let weights = api::get_bytes("/api/models/phasenet/weights", &token).await;
            match (config, weights) {
                (Ok(config), Ok(weights)) => {
                    let message = js_object(&[
                        ("type", &"load".into()),
                        ("config", &buffer(&config)),
                        ("weights", &buffer(&weights)),
                    ]);
                    let _ = worker.post_message(&message);
                }
                (Err(e), _) | (_, Err(e)) => {
                    update(&|r| r.status = RunStatus::Failed(e.clone()));
                }
            }
        });
    }
    Ok(Rc::new(RunningWorker {
        worker,
        _on_message: on_message,
        _on_error: on_error,
    }))
}

/// The episode's confusion matrix (labels × PhaseNet), utilisation (mean predicted distribution
/// per labelled phase: the policy's gate for recordings, PhaseNet otherwise) and the segments where
/// PhaseNet and the labels disagree.
#[derive(Debug, Clone, PartialEq)]
struct EpisodeAnalysis {
    confusion: [[u32; 5]; 5],
    accuracy: f64,
    utilisation: [[f32; 5]; 5],
    utilisation_of: &'static str,
    disagreements: Vec<(usize, usize, u8, u8)>,
}

fn analyse(series: &EpisodeSeries, phasenet: &[Option<[f32; 5]>]) -> EpisodeAnalysis {
    let mut confusion = [[0u32; 5]; 5];
    let predicted: Vec<Option<u8>> = phasenet
        .iter()
        .map(|p| p.as_ref().and_then(Phase::argmax).map(Phase::id))
        .collect();
    for (label, guess) in series.phase.iter().zip(&predicted) {
        if let Some(guess) = guess {
            confusion[usize::from(*label).min(4)][usize::from(*guess).min(4)] += 1;
        }
    }
    let total: u32 = confusion.iter().flatten().sum();
    let right: u32 = (0..5).map(|i| confusion[i][i]).sum();
    let (rows, utilisation_of): (Vec<[f32; 5]>, &'static str) = match &series.predicted_phase_probs
    {
        Some(gate) => (gate.clone(), words::OF_THE_GATE),
        None => (
            phasenet.iter().map(|p| p.unwrap_or([0.0; 5])).collect(),
            words::OF_PHASENET,
        ),
    };
    let mut utilisation = [[0f32; 5]; 5];
    let mut counts = [0f32; 5];
    for (label, row) in series.phase.iter().zip(&rows) {
        let l = usize::from(*label).min(4);
        counts[l] += 1.0;
        for e in 0..5 {
            utilisation[l][e] += row[e];
        }
    }
    for l in 0..5 {
        if counts[l] > 0.0 {
            utilisation[l].iter_mut().for_each(|v| *v /= counts[l]);
        }
    }
    let mut disagreements = Vec::new();
    let mut t = 0;
    while t < series.phase.len() {
        match predicted.get(t).copied().flatten() {
            Some(guess) if guess != series.phase[t] => {
                let start = t;
                while t < series.phase.len()
                    && predicted.get(t).copied().flatten() == Some(guess)
                    && series.phase[t] == series.phase[start]
                {
                    t += 1;
                }
                disagreements.push((start, t - 1, series.phase[start], guess));
            }
            _ => t += 1,
        }
    }
    EpisodeAnalysis {
        confusion,
        accuracy: if total > 0 {
            f64::from(right) / f64::from(total)
        } else {
            0.0
        },
        utilisation,
        utilisation_of,
        disagreements,
    }
}

#[component]
fn Analysis(analysis: EpisodeAnalysis, cursor: RwSignal<usize>) -> impl IntoView {
    let names = Phase::ALL.map(Phase::name);
    view! {
        <div class="analysis">
            <div>
                <h3>{words::confusion_heading(analysis.accuracy)}</h3>
                <table id="confusion" class="matrix">
                    <thead><tr><th>{words::CONFUSION_CORNER}</th>{names.iter().map(|n| view! { <th>{*n}</th> }).collect_view()}</tr></thead>
                    <tbody>{analysis.confusion.iter().enumerate().map(|(l, row)| view! {
                        <tr><th>{names[l]}</th>{row.iter().enumerate().map(|(p, n)| view! { <td class:diag=l == p>{*n}</td> }).collect_view()}</tr>
                    }).collect_view()}</tbody>
                </table>
            </div>
            <div>
                <h3>{words::utilisation_heading(analysis.utilisation_of)}</h3>
                <table id="utilisation" class="matrix">
                    <thead><tr><th>{words::UTILISATION_CORNER}</th>{names.iter().map(|n| view! { <th>{*n}</th> }).collect_view()}</tr></thead>
                    <tbody>{analysis.utilisation.iter().enumerate().map(|(l, row)| view! {
                        <tr><th>{names[l]}</th>{row.iter().map(|v| view! {
                            <td style=format!("background: rgba(88, 166, 255, {:.2})", v)>{format!("{:.2}", v)}</td>
                        }).collect_view()}</tr>
                    }).collect_view()}</tbody>
                </table>
            </div>
            <div>
                <h3>{words::disagreements_heading(analysis.disagreements.len())}</h3>
                <ul id="disagreements" class="disagreements">
                    {analysis.disagreements.iter().map(|&(a, b, label, guess)| view! {
                        <li><button class="link" on:click=move |_| cursor.set(a)>
                            {words::disagreement(a, b, names[usize::from(label).min(4)], names[usize::from(guess).min(4)])}
                        </button></li>
                    }).collect_view()}
                </ul>
            </div>
        </div>
    }
}

/// Frames at which the supervisor decided something (recordings).
fn event_frames(series: &EpisodeSeries) -> Vec<usize> {
    series
        .supervisor_events
        .as_ref()
        .map(|events| {
            events
                .iter()
                .enumerate()
                .filter(|(_, n)| **n > 0)
                .map(|(t, _)| t)
                .collect()
        })
        .unwrap_or_default()
}

/// The line colours of x, y and z (Okabe–Ito vermillion, bluish green, sky blue).
const TIP_COLOURS: [&str; 3] = ["#d55e00", "#009e73", "#56b4e9"];

/// A plot of x, y and z per frame in mm (`rows`' first three values, m), with the events.
fn draw_xyz<const N: usize>(
    canvas: &web_sys::HtmlCanvasElement,
    series: &EpisodeSeries,
    rows: &[[f32; N]],
    unit: &str,
    shaded: Option<&[bool]>,
    cursor: usize,
) {
    let axes: [Vec<f64>; 3] =
        std::array::from_fn(|i| rows.iter().map(|r| f64::from(r[i]) * 1e3).collect());
    let lines: Vec<crate::plot::Line<'_>> = axes
        .iter()
        .zip(TIP_COLOURS)
        .map(|(values, colour)| crate::plot::Line { values, colour })
        .collect();
    let events = event_frames(series);
    crate::plot::draw(
        canvas,
        &crate::plot::Plot {
            lines: &lines,
            unit,
            range: None,
            frames: rows.len(),
            fps: series.fps,
            cursor,
            shaded,
            events: &events,
            reference: None,
        },
    );
}

/// The tip's x, y and z in the camera frame, mm, with the gripper's closed spans shaded.
fn draw_tip(canvas: &web_sys::HtmlCanvasElement, series: &EpisodeSeries, cursor: usize) {
    draw_xyz(
        canvas,
        series,
        &series.tip_m,
        "mm",
        Some(&series.gripper_closed),
        cursor,
    );
}

/// The recorded action: the tip's step each frame in the camera frame, mm.
fn draw_actions(canvas: &web_sys::HtmlCanvasElement, series: &EpisodeSeries, cursor: usize) {
    draw_xyz(canvas, series, &series.action, "mm/frame", None, cursor);
}

/// The gate's five phase probabilities (in the phases' colours) and the gripper probability
/// (white, with its 0.5 threshold dashed); a demonstration has neither and says so.
fn draw_gate(canvas: &web_sys::HtmlCanvasElement, series: &EpisodeSeries, cursor: usize) {
    let n = series.phase.len();
    let phases: Vec<Vec<f64>> = (0..surgmoe_shared::NUM_PHASES)
        .map(|i| {
            series
                .predicted_phase_probs
                .as_ref()
                .map_or_else(Vec::new, |rows| {
                    rows.iter().map(|r| f64::from(r[i])).collect()
                })
        })
        .collect();
    let gripper: Vec<f64> = series
        .predicted_gripper_prob
        .as_ref()
        .map_or_else(Vec::new, |g| g.iter().map(|p| f64::from(*p)).collect());
    let colours: Vec<&str> = (0..surgmoe_shared::NUM_PHASES as u8)
        .map(phase_colour)
        .collect();
    let mut lines: Vec<crate::plot::Line<'_>> = phases
        .iter()
        .zip(&colours)
        .map(|(values, colour)| crate::plot::Line { values, colour })
        .collect();
    lines.push(crate::plot::Line {
        values: &gripper,
        colour: "#ffffff",
    });
    let events = event_frames(series);
    crate::plot::draw(
        canvas,
        &crate::plot::Plot {
            lines: &lines,
            unit: "p",
            range: Some((0.0, 1.0)),
            frames: n,
            fps: series.fps,
            cursor,
            shaded: None,
            events: &events,
            reference: Some(0.5),
        },
    );
}

/// The episode's AblationCAM overlays (`surgmoe saliency`): one button per overlaid frame, which
/// moves the cursor there and shows that overlay. Nothing at all when there are none.
#[component]
fn Saliency(id: String, token: String, cursor: RwSignal<usize>) -> impl IntoView {
    let list = RwSignal::new(None::<Result<EpisodeSaliency, String>>);
    let shown = RwSignal::new(None::<(u64, String)>);
    let show = {
        let (token, id) = (token.clone(), id.clone());
        move |frame: u64| {
            let (token, id) = (token.clone(), id.clone());
            spawn_local(async move {
                let url = image_url(&token, &format!("/api/episodes/{id}/saliency/{frame}")).await;
                if let Some(url) = url {
                    if let Some((_, old)) = shown.get_untracked() {
                        let _ = web_sys::Url::revoke_object_url(&old);
                    }
                    shown.set(Some((frame, url)));
                }
            });
        }
    };
    {
        let (token, id, show) = (token.clone(), id.clone(), show.clone());
        spawn_local(async move {
            let result =
                api::get::<EpisodeSaliency>(&format!("/api/episodes/{id}/saliency"), &token).await;
            if let Some(first) = result.as_ref().ok().and_then(|l| l.frames.first()) {
                show(first.frame);
            }
            list.set(Some(result));
        });
    }
    on_cleanup(move || {
        if let Some((_, url)) = shown.get_untracked() {
            let _ = web_sys::Url::revoke_object_url(&url);
        }
    });
    move || match list.get() {
        None => ().into_any(),
        Some(Err(e)) => {
            view! { <p class="notice" role="alert">{words::saliency_failed(&e)}</p> }.into_any()
        }
        Some(Ok(l)) if l.frames.is_empty() => ().into_any(),
        Some(Ok(l)) => {
            let buttons = l
                .frames
                .iter()
                .map(|f| {
                    let frame = f.frame;
                    let show = show.clone();
                    let label =
                        words::saliency_frame(frame, &f.label_phase, f.gate_phase.as_deref());
                    view! {
                        <button class:current=move || shown.get().is_some_and(|(at, _)| at == frame)
                            on:click=move |_| {
                                cursor.set(usize::try_from(frame).unwrap_or(0));
                                show(frame);
                            }>{label}</button>
                    }
                })
                .collect_view();
            view! {
                <section id="saliency" class="saliency">
                    <h3>{words::SALIENCY}</h3>
                    <p class="legend-text">{words::saliency_legend(l.checkpoint.as_deref().unwrap_or_default())}</p>
                    <div class="saliency-frames">{buttons}</div>
                    <img id="saliency-image" alt=words::SALIENCY_ALT
                        src=move || shown.get().map(|(_, url)| url).unwrap_or_default()/>
                </section>
            }
            .into_any()
        }
    }
}
