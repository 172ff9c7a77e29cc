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
use surgmoe_shared::rest::{EpisodeList, EpisodeOutcome, EpisodeSaliency, EpisodeSeries};
use wasm_bindgen::JsCast as _;

use crate::api;
use crate::canvas::context;
use crate::palette::phase_colour;
use crate::scrub::{KeyPress, frame_at, key_target};

fn query(name: &str) -> Option<String> {
    let search = web_sys::window()?.location().search().ok()?;
    web_sys::UrlSearchParams::new_with_str(&search)
        .ok()?
        .get(name)
}

/// Rewrites the address bar's query, so the view can be linked to.
fn set_query(episode: &str, frame: usize) {
    if let Some(history) = web_sys::window().and_then(|w| w.history().ok()) {
        let url = format!("/review?episode={episode}&t={frame}");
        let _ = history.replace_state_with_url(&wasm_bindgen::JsValue::NULL, "", Some(&url));
    }
}

/// A frame's image as an object URL (an `<img>` cannot send the bearer header itself), or why
/// there is none (a viewer may not have the images of a recorded roll-out).
async fn frame_url(token: &str, episode: &str, frame: usize, eye: &str) -> Result<String, String> {
    let bytes = api::get_bytes(
        &format!("/api/episodes/{episode}/frames/{frame}?eye={eye}"),
        token,
    )
    .await?;
    let parts = js_sys::Array::of1(&js_sys::Uint8Array::from(bytes.as_slice()));
    let blob = web_sys::Blob::new_with_u8_array_sequence(&parts).map_err(|e| format!("{e:?}"))?;
    web_sys::Url::create_object_url_with_blob(&blob).map_err(|e| format!("{e:?}"))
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

fn outcome_name(outcome: EpisodeOutcome) -> &'static str {
    match outcome {
        EpisodeOutcome::Completed => "completed",
        EpisodeOutcome::Aborted => "aborted",
        EpisodeOutcome::Faulted => "faulted",
        EpisodeOutcome::Interrupted => "interrupted",
        EpisodeOutcome::Demonstration => "demonstration",
        EpisodeOutcome::TaskFailed => "task failed",
    }
}

/// Why the list is empty, as true for this server as the list itself.
pub fn empty_text(list: &EpisodeList) -> String {
    match (list.records_rollouts, list.datasets.len()) {
        (true, _) => "No episodes yet: this server records every roll-out; an episode is listed \
                      here when its roll-out ends."
            .to_owned(),
        (false, 0) => "No episodes: this server was started without --record-dir (roll-outs) or \
                       --dataset DIR."
            .to_owned(),
        (false, _) => format!(
            "No episodes: the datasets this server serves ({}) hold none.",
            list.datasets.join(", ")
        ),
    }
}

#[component]
pub fn Review(token: String) -> impl IntoView {
    let episodes = RwSignal::new(None::<Result<EpisodeList, String>>);
    let selected = RwSignal::new(query("episode"));
    {
        let token = token.clone();
        spawn_local(async move {
            let list = api::get::<EpisodeList>("/api/episodes", &token).await;
            episodes.set(Some(list));
        });
    }
    view! {
        <div class="review">
            <section class="episode-list">
                <h2>"Episodes"</h2>
                {move || match episodes.get() {
                    None => view! { <p class="placeholder">"loading…"</p> }.into_any(),
                    Some(Err(e)) => view! { <p class="notice" role="alert">{e}</p> }.into_any(),
                    Some(Ok(list)) if list.episodes.is_empty() && list.recording.is_none() => view! {
                        <p class="placeholder" id="episodes-empty">{empty_text(&list)}</p>
                    }.into_any(),
                    Some(Ok(list)) => view! {
                        <table id="episodes">
                            <thead><tr><th>"episode"</th><th>"roll-out"</th><th>"outcome"</th><th>"frames"</th><th>"s"</th></tr></thead>
                            <tbody>
                            {list.recording.clone().map(|open| view! {
                                <tr class="recording" id="episode-recording">
                                    <td>{format!("{}/{}", open.dataset, open.index)}</td>
                                    <td>{open.rollout_id.clone().unwrap_or_default()}</td>
                                    <td>"recording…"</td>
                                    <td>{open.frames}</td>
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
                view! { <EpisodeView id=id token=token/> }
            })}
        </div>
    }
}

#[component]
fn EpisodeView(id: String, token: String) -> impl IntoView {
    let series = RwSignal::new(None::<Result<EpisodeSeries, String>>);
    let start = query("t")
        .filter(|_| query("episode").as_deref() == Some(id.as_str()))
        .and_then(|t| t.parse().ok())
        .unwrap_or(0usize);
    let cursor = RwSignal::new(start);
    let images = RwSignal::new((None::<String>, None::<String>));
    // Why the frame's images are not shown (said, not left blank).
    let image_error = RwSignal::new(None::<String>);
    {
        let (token, id) = (token.clone(), id.clone());
        spawn_local(async move {
            let result =
                api::get::<EpisodeSeries>(&format!("/api/episodes/{id}/series"), &token).await;
            if let Ok(s) = &result {
                cursor.update(|c| *c = (*c).min(s.phase.len().saturating_sub(1)));
            }
            series.set(Some(result));
        });
    }
    // Load the cursor's frame (newest request wins).
    {
        let (token, id) = (token.clone(), id.clone());
        Effect::new(move |_| {
            let frame = cursor.get();
            set_query(&id, frame);
            let (token, id) = (token.clone(), id.clone());
            spawn_local(async move {
                let left = frame_url(&token, &id, frame, "left").await;
                let right = frame_url(&token, &id, frame, "right").await;
                if cursor.get_untracked() == frame {
                    let (old_l, old_r) = images.get_untracked();
                    for url in [old_l, old_r].into_iter().flatten() {
                        let _ = web_sys::Url::revoke_object_url(&url);
                    }
                    image_error.set(left.as_ref().err().or(right.as_ref().err()).cloned());
                    images.set((left.ok(), right.ok()));
                }
            });
        });
    }
    let len = move || {
        series
            .get()
            .and_then(Result::ok)
            .map_or(0, |s| s.phase.len())
    };
    let playing = RwSignal::new(false);
    let speed = RwSignal::new(1.0f64);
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
    // A click or drag on a plot puts the cursor on the frame under the pointer.
    let scrub = move |event: web_sys::PointerEvent| {
        if event.buttons() & 1 == 0 {
            return;
        }
        let Some(canvas) = event
            .target()
            .and_then(|t| t.dyn_into::<web_sys::HtmlCanvasElement>().ok())
        else {
            return;
        };
        if event.type_() == "pointerdown" {
            let _ = canvas.set_pointer_capture(event.pointer_id());
            playing.set(false);
        }
        let left = canvas.get_bounding_client_rect().left();
        let width = f64::from(canvas.client_width());
        if let Some(frame) = frame_at(f64::from(event.client_x()) - left, width, len()) {
            cursor.set(frame);
        }
    };
    // Playback: the cursor advances at the episode's rate times the speed.
    let fps = move || series.get().and_then(Result::ok).map_or(30.0, |s| s.fps);
    let carry = StoredValue::new(0.0f64);
    let player = set_interval_with_handle(
        move || {
            if !playing.get_untracked() {
                return;
            }
            let n = len();
            let step = carry.get_value() + fps() * speed.get_untracked() * 0.04;
            let whole = step.floor();
            carry.set_value(step - whole);
            if whole >= 1.0 {
                let next = cursor.get_untracked() + whole as usize;
                if next + 1 >= n {
                    cursor.set(n.saturating_sub(1));
                    playing.set(false);
                } else {
                    cursor.set(next);
                }
            }
        },
        std::time::Duration::from_millis(40),
    )
    .ok();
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
    Effect::new(move |_| {
        let (Some(Ok(s)), Some(canvas)) = (series.get(), band.get()) else {
            return;
        };
        let at = cursor.get();
        phasenet.with(|p| draw_band(&canvas, &s, &p.probs, at));
        if let Some(canvas) = plot.get() {
            draw_tip(&canvas, &s, at);
        }
    });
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
        Some(format!(
            "frame {t} · {:.2} s · label {} · predicted {} · tip ({:.1}, {:.1}, {:.1}) mm · gripper {}",
            s.timestamp_s.get(t).copied().unwrap_or(0.0),
            label.name(),
            predicted.map_or("—", Phase::name),
            tip[0] * 1e3,
            tip[1] * 1e3,
            tip[2] * 1e3,
            if s.gripper_closed.get(t).copied().unwrap_or(false) {
                "closed"
            } else {
                "open"
            },
        ))
    };
    view! {
        <section class="episode" id="episode-view">
            <h2>{id.clone()}</h2>
            {move || match series.get() {
                None => view! { <p class="placeholder">"loading…"</p> }.into_any(),
                Some(Err(e)) => view! { <p class="notice" role="alert">{e}</p> }.into_any(),
                Some(Ok(_)) => view! {
                    <div class="frames">
                        <Show when=move || image_error.get().is_some()>
                            <p id="review-image-error" class="notice" role="alert">
                                {move || format!("No images: {}", image_error.get().unwrap_or_default())}
                            </p>
                        </Show>
                        <img id="review-left" alt="left eye" src=move || images.get().0.unwrap_or_default()/>
                        <img id="review-right" alt="right eye" src=move || images.get().1.unwrap_or_default()/>
                    </div>
                    <input id="cursor" type="range" aria-label="frame of the episode" min="0" max=move || len().saturating_sub(1)
                        prop:value=move || cursor.get().to_string()
                        on:input=move |event| {
                            let value = event.target()
                                .and_then(|t| t.dyn_into::<web_sys::HtmlInputElement>().ok())
                                .and_then(|i| i.value().parse().ok());
                            if let Some(v) = value { cursor.set(v); }
                        }/>
                    <div class="player">
                        <button id="play" on:click=move |_| playing.update(|p| *p = !*p)>
                            {move || if playing.get() { "Pause (Space)" } else { "Play (Space)" }}
                        </button>
                        <label>"speed "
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
                    </div>
                    <p id="cursor-info" class="cursor-info">{move || at_cursor().unwrap_or_default()}</p>
                    <canvas id="tip-plot" node_ref=plot width="1200" height="140"
                        on:pointerdown=scrub on:pointermove=scrub
                        role="img" aria-label="plot of the tip's x, y and z in the camera frame over the episode, with the gripper closed as a grey band"></canvas>
                    <p class="legend-text">"the tip in the camera frame (x red, y green, z blue, each scaled to its range) · the gripper closed (grey band)"</p>
                    <canvas id="phase-band" node_ref=band width="1200" height="90"
                        on:pointerdown=scrub on:pointermove=scrub
                        role="img" aria-label="phase bands over the episode: the labeller's, the policy's and PhaseNet's"></canvas>
                    <p class="legend-text">"rows: the labeller's phases · the policy's predicted phases (recordings) · PhaseNet in this browser"</p>
                    <div class="phasenet">
                        <button id="run-phasenet" on:click=run_phasenet.clone()
                            disabled=move || phasenet.get().status == RunStatus::Running>"Run PhaseNet in the browser"</button>
                        <Show when=move || phasenet.get().status == RunStatus::Running>
                            <button id="cancel-phasenet" on:click=cancel_phasenet>"Cancel"</button>
                        </Show>
                        <span id="phasenet-status">{move || phasenet.get().describe()}</span>
                    </div>
                    <div class="export">
                        <button id="export-csv" on:click=export_csv.clone()
                            title="The plotted series, one row per frame (with PhaseNet's probabilities where it ran)">"Download CSV"</button>
                        <button id="export-parquet" on:click=export_parquet.clone()
                            title="The episode's frames and series as the dataset stores them (LeRobot v3.0 parquet)">"Download parquet"</button>
                        <Show when=move || export_error.get().is_some()>
                            <span class="notice" role="alert">{move || format!("export failed: {}", export_error.get().unwrap_or_default())}</span>
                        </Show>
                    </div>
                    <p id="phasenet-at-cursor" class="cursor-info">{move || {
                        let t = cursor.get();
                        phasenet.with(|p| p.probs.get(t).copied().flatten()).map(|probs| {
                            Phase::ALL.iter().map(|ph| format!("{} {:.0}%", ph.name(), probs[usize::from(ph.id())] * 100.0))
                                .collect::<Vec<_>>().join(" · ")
                        }).map(|text| format!("PhaseNet at the cursor: {text}")).unwrap_or_default()
                    }}</p>
                    {move || analysis.get().map(|a| view! { <Analysis analysis=a cursor=cursor/> })}
                    <Saliency id=id.clone() token=token.clone() cursor=cursor/>
                }.into_any(),
            }}
        </section>
    }
}

fn draw_band(
    canvas: &web_sys::HtmlCanvasElement,
    series: &EpisodeSeries,
    phasenet: &[Option<[f32; 5]>],
    cursor: usize,
) {
    let Some(ctx) = context(canvas) else {
        return;
    };
    let (w, h) = (f64::from(canvas.width()), f64::from(canvas.height()));
    ctx.set_fill_style_str("#0b0f14");
    ctx.fill_rect(0.0, 0.0, w, h);
    let n = series.phase.len().max(1) as f64;
    let step = w / n;
    let row = h / 3.0;
    for (t, phase) in series.phase.iter().enumerate() {
        ctx.set_fill_style_str(phase_colour(*phase));
        ctx.fill_rect(t as f64 * step, 2.0, step.max(1.0), row - 4.0);
    }
    if let Some(predicted) = &series.predicted_phase_probs {
        for (t, probs) in predicted.iter().enumerate() {
            let phase = Phase::argmax(probs).map_or(0, Phase::id);
            ctx.set_fill_style_str(phase_colour(phase));
            ctx.fill_rect(t as f64 * step, row + 2.0, step.max(1.0), row - 4.0);
        }
    }
    for (t, probs) in phasenet.iter().enumerate() {
        if let Some(probs) = probs {
            let phase = Phase::argmax(probs).map_or(0, Phase::id);
            ctx.set_fill_style_str(phase_colour(phase));
            ctx.fill_rect(t as f64 * step, 2.0 * row + 2.0, step.max(1.0), row - 4.0);
        }
    }
    ctx.set_fill_style_str("#ffffff");
    ctx.fill_rect(cursor as f64 * step, 0.0, 2.0, h);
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
            RunStatus::NotRun => "PhaseNet has not run on this episode".to_owned(),
            RunStatus::Running => format!(
                "PhaseNet: {} of {}{rate}",
                self.done,
                crate::text::count(self.probs.len() as u64, "frame", "frames")
            ),
            RunStatus::Done => format!(
                "PhaseNet: {}{rate}",
                crate::text::count(self.done as u64, "frame", "frames")
            ),
            RunStatus::Cancelled => format!(
                "PhaseNet cancelled at {} of {}",
                self.done,
                crate::text::count(self.probs.len() as u64, "frame", "frames")
            ),
            RunStatus::Failed(e) => format!("PhaseNet failed: {e}"),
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
        .map_err(|e| format!("cannot start the worker: {e:?}"))?;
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
            let message = if message.is_empty() {
                "the worker could not load or stopped".to_owned()
            } else {
                format!("the worker stopped: {message}")
            };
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
        Some(gate) => (gate.clone(), "the policy's gate"),
        None => (
            phasenet.iter().map(|p| p.unwrap_or([0.0; 5])).collect(),
            "PhaseNet",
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
                <h3>{format!("Confusion: labels × PhaseNet (accuracy {:.1} %)", analysis.accuracy * 100.0)}</h3>
                <table id="confusion" class="matrix">
                    <thead><tr><th>"label \\ PhaseNet"</th>{names.iter().map(|n| view! { <th>{*n}</th> }).collect_view()}</tr></thead>
                    <tbody>{analysis.confusion.iter().enumerate().map(|(l, row)| view! {
                        <tr><th>{names[l]}</th>{row.iter().enumerate().map(|(p, n)| view! { <td class:diag=l == p>{*n}</td> }).collect_view()}</tr>
                    }).collect_view()}</tbody>
                </table>
            </div>
            <div>
                <h3>{format!("Utilisation: mean distribution of {} per labelled phase", analysis.utilisation_of)}</h3>
                <table id="utilisation" class="matrix">
                    <thead><tr><th>"label \\ expert"</th>{names.iter().map(|n| view! { <th>{*n}</th> }).collect_view()}</tr></thead>
                    <tbody>{analysis.utilisation.iter().enumerate().map(|(l, row)| view! {
                        <tr><th>{names[l]}</th>{row.iter().map(|v| view! {
                            <td style=format!("background: rgba(88, 166, 255, {:.2})", v)>{format!("{:.2}", v)}</td>
                        }).collect_view()}</tr>
                    }).collect_view()}</tbody>
                </table>
            </div>
            <div>
                <h3>{format!("Where PhaseNet and the labels disagree ({} segments)", analysis.disagreements.len())}</h3>
                <ul id="disagreements" class="disagreements">
                    {analysis.disagreements.iter().map(|&(a, b, label, guess)| view! {
                        <li><button class="link" on:click=move |_| cursor.set(a)>
                            {format!("frames {a}–{b}: label {}, PhaseNet {}", names[usize::from(label).min(4)], names[usize::from(guess).min(4)])}
                        </button></li>
                    }).collect_view()}
                </ul>
            </div>
        </div>
    }
}

fn draw_tip(canvas: &web_sys::HtmlCanvasElement, series: &EpisodeSeries, cursor: usize) {
    let Some(ctx) = context(canvas) else {
        return;
    };
    let (w, h) = (f64::from(canvas.width()), f64::from(canvas.height()));
    ctx.set_fill_style_str("#0b0f14");
    ctx.fill_rect(0.0, 0.0, w, h);
    let n = series.tip_m.len();
    if n == 0 {
        return;
    }
    let step = w / n as f64;
    ctx.set_fill_style_str("rgba(139, 152, 165, 0.25)");
    for (t, closed) in series.gripper_closed.iter().enumerate() {
        if *closed {
            ctx.fill_rect(t as f64 * step, 0.0, step.max(1.0), h);
        }
    }
    for (axis, colour) in [(0, "#f85149"), (1, "#3fb950"), (2, "#58a6ff")] {
        let values: Vec<f64> = series.tip_m.iter().map(|p| f64::from(p[axis])).collect();
        let (lo, hi) = values
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| {
                (a.min(*v), b.max(*v))
            });
        let span = (hi - lo).max(1e-6);
        ctx.set_stroke_style_str(colour);
        ctx.set_line_width(2.0);
        ctx.begin_path();
        for (t, v) in values.iter().enumerate() {
            let (x, y) = (t as f64 * step, h - 6.0 - (v - lo) / span * (h - 12.0));
            if t == 0 {
                ctx.move_to(x, y);
            } else {
                ctx.line_to(x, y);
            }
        }
        ctx.stroke();
    }
    ctx.set_fill_style_str("#ffffff");
    ctx.fill_rect(cursor as f64 * step, 0.0, 2.0, h);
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
            view! { <p class="notice" role="alert">{format!("saliency: {e}")}</p> }.into_any()
        }
        Some(Ok(l)) if l.frames.is_empty() => ().into_any(),
        Some(Ok(l)) => {
            let buttons = l
                .frames
                .iter()
                .map(|f| {
                    let frame = f.frame;
                    let show = show.clone();
                    let label = format!(
                        "frame {frame} · {}{}",
                        f.label_phase,
                        f.gate_phase
                            .as_ref()
                            .map(|g| format!(" (gate: {g})"))
                            .unwrap_or_default()
                    );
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
                    <h3>"Saliency (AblationCAM)"</h3>
                    <p class="legend-text">{format!(
                        "where the policy's predicted motion depends on the image, both eyes (blue: not at all, red: most) · {}",
                        l.checkpoint.clone().unwrap_or_default()
                    )}</p>
                    <div class="saliency-frames">{buttons}</div>
                    <img id="saliency-image" alt="saliency overlay"
                        src=move || shown.get().map(|(_, url)| url).unwrap_or_default()/>
                </section>
            }
            .into_any()
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn list(records_rollouts: bool, datasets: &[&str]) -> EpisodeList {
        EpisodeList {
            episodes: Vec::new(),
            recording: None,
            records_rollouts,
            datasets: datasets.iter().map(|d| (*d).to_owned()).collect(),
        }
    }

    #[test]
    fn the_empty_list_says_what_this_server_serves() {
        assert!(empty_text(&list(true, &["recordings"])).contains("records every roll-out"));
        assert!(empty_text(&list(false, &[])).contains("started without --record-dir"));
        let datasets = empty_text(&list(false, &["demos", "ex-vivo"]));
        assert!(datasets.contains("demos, ex-vivo"), "{datasets}");
        assert!(!datasets.contains("--record-dir"), "{datasets}");
    }
}
