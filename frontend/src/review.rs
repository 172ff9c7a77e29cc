//! `/review`: the recorded roll-outs and datasets the server serves, and one episode with a cursor
//! over its frames, its labelled phases and (recordings) the phases the policy predicted.
//! Deep links: `/review?episode=DATASET/INDEX&t=FRAME`; ← and → step the cursor.

use leptos::ev;
use leptos::prelude::*;
use leptos::task::spawn_local;
use surgmoe_shared::Phase;
use surgmoe_shared::rest::{EpisodeList, EpisodeOutcome, EpisodeSeries, EpisodeSummary};
use wasm_bindgen::JsCast as _;

use crate::live::phase_colour;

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

async fn fetch_json<T: serde::de::DeserializeOwned>(path: &str, token: &str) -> Result<T, String> {
    let response = gloo_net::http::Request::get(path)
        .header("Authorization", &format!("Bearer {token}"))
        .send()
        .await
        .map_err(|e| e.to_string())?;
    if !response.ok() {
        return Err(format!("{path}: the server answered {}", response.status()));
    }
    response.json::<T>().await.map_err(|e| e.to_string())
}

/// A frame's image as an object URL (an `<img>` cannot send the bearer header itself).
async fn frame_url(token: &str, episode: &str, frame: usize, eye: &str) -> Option<String> {
    let path = format!("/api/episodes/{episode}/frames/{frame}?eye={eye}");
    let response = gloo_net::http::Request::get(&path)
        .header("Authorization", &format!("Bearer {token}"))
        .send()
        .await
        .ok()?;
    if !response.ok() {
        return None;
    }
    let bytes = response.binary().await.ok()?;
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
    }
}

#[component]
pub fn Review(token: String) -> impl IntoView {
    let episodes = RwSignal::new(None::<Result<Vec<EpisodeSummary>, String>>);
    let selected = RwSignal::new(query("episode"));
    {
        let token = token.clone();
        spawn_local(async move {
            let list = fetch_json::<EpisodeList>("/api/episodes", &token)
                .await
                .map(|l| l.episodes);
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
                    Some(Ok(list)) if list.is_empty() => view! {
                        <p class="placeholder">"No episodes: start the server with --record-dir (roll-outs) or --dataset DIR."</p>
                    }.into_any(),
                    Some(Ok(list)) => view! {
                        <table id="episodes">
                            <thead><tr><th>"episode"</th><th>"roll-out"</th><th>"outcome"</th><th>"frames"</th><th>"s"</th></tr></thead>
                            <tbody>
                            {list.into_iter().map(|e| {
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
    {
        let (token, id) = (token.clone(), id.clone());
        spawn_local(async move {
            let result =
                fetch_json::<EpisodeSeries>(&format!("/api/episodes/{id}/series"), &token).await;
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
                    images.set((left, right));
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
    let keys = window_event_listener(ev::keydown, move |event: web_sys::KeyboardEvent| {
        let n = len();
        if n == 0 {
            return;
        }
        match event.key().as_str() {
            "ArrowRight" => cursor.update(|c| *c = (*c + 1).min(n - 1)),
            "ArrowLeft" => cursor.update(|c| *c = c.saturating_sub(1)),
            _ => {}
        }
    });
    on_cleanup(move || keys.remove());
    let band = NodeRef::<leptos::html::Canvas>::new();
    Effect::new(move |_| {
        let (Some(Ok(s)), Some(canvas)) = (series.get(), band.get()) else {
            return;
        };
        let at = cursor.get();
        draw_band(&canvas, &s, at);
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
                        <img id="review-left" alt="left eye" src=move || images.get().0.unwrap_or_default()/>
                        <img id="review-right" alt="right eye" src=move || images.get().1.unwrap_or_default()/>
                    </div>
                    <input id="cursor" type="range" min="0" max=move || len().saturating_sub(1)
                        prop:value=move || cursor.get().to_string()
                        on:input=move |event| {
                            let value = event.target()
                                .and_then(|t| t.dyn_into::<web_sys::HtmlInputElement>().ok())
                                .and_then(|i| i.value().parse().ok());
                            if let Some(v) = value { cursor.set(v); }
                        }/>
                    <p id="cursor-info" class="cursor-info">{move || at_cursor().unwrap_or_default()}</p>
                    <canvas id="phase-band" node_ref=band width="1200" height="60"></canvas>
                    <p class="legend-text">"top: the labeller's phases · bottom: the policy's predicted phases (recordings)"</p>
                }.into_any(),
            }}
        </section>
    }
}

fn draw_band(canvas: &web_sys::HtmlCanvasElement, series: &EpisodeSeries, cursor: usize) {
    let Some(ctx) = canvas
        .get_context("2d")
        .ok()
        .flatten()
        .and_then(|c| c.dyn_into::<web_sys::CanvasRenderingContext2d>().ok())
    else {
        return;
    };
    let (w, h) = (f64::from(canvas.width()), f64::from(canvas.height()));
    ctx.set_fill_style_str("#0b0f14");
    ctx.fill_rect(0.0, 0.0, w, h);
    let n = series.phase.len().max(1) as f64;
    let step = w / n;
    for (t, phase) in series.phase.iter().enumerate() {
        ctx.set_fill_style_str(phase_colour(*phase));
        ctx.fill_rect(t as f64 * step, 2.0, step.max(1.0), h / 2.0 - 4.0);
    }
    if let Some(predicted) = &series.predicted_phase_probs {
        for (t, row) in predicted.iter().enumerate() {
            let phase = Phase::argmax(row).map_or(0, Phase::id);
            ctx.set_fill_style_str(phase_colour(phase));
            ctx.fill_rect(t as f64 * step, h / 2.0 + 2.0, step.max(1.0), h / 2.0 - 4.0);
        }
    }
    ctx.set_fill_style_str("#ffffff");
    ctx.fill_rect(cursor as f64 * step, 0.0, 2.0, h);
}
