//! The review page's flag: a reviewer marks an episode for re-labelling or for leaving out of
//! training, with a note; the server keeps it (`--data-dir`) and audits it. Viewers see flags but
//! may not set them.

use leptos::prelude::*;
use leptos::task::spawn_local;
use surgmoe_shared::message::Role;
use surgmoe_shared::rest::{
    EpisodeDetail, EpisodeFlag, FlagReason, FlagRequest, MAX_FLAG_NOTE_CHARS,
};
use wasm_bindgen::JsCast as _;

use crate::api;
use crate::review::words;

/// When, in the reader's own time zone.
fn local_time(at_ms: u64) -> String {
    let date = js_sys::Date::new(&wasm_bindgen::JsValue::from_f64(at_ms as f64));
    String::from(date.to_locale_string("en-GB", &wasm_bindgen::JsValue::UNDEFINED))
}

fn describe(flag: &EpisodeFlag) -> String {
    words::flagged(&flag.by, &local_time(flag.at_ms), flag.reason, &flag.note)
}

#[component]
pub fn FlagPanel(
    id: String,
    token: String,
    role: Role,
    /// A flag was set or cleared.
    on_change: Callback<()>,
) -> impl IntoView {
    let flag = RwSignal::new(None::<EpisodeFlag>);
    let loaded = RwSignal::new(false);
    let error = RwSignal::new(None::<String>);
    let busy = RwSignal::new(false);
    let reason = RwSignal::new(FlagReason::Relabel);
    let note = RwSignal::new(String::new());
    let may_flag = matches!(role, Role::Operator | Role::Supervisor);
    {
        let (token, id) = (token.clone(), id.clone());
        spawn_local(async move {
            match api::get::<EpisodeDetail>(&format!("/api/episodes/{id}"), &token).await {
                Ok(detail) => flag.set(detail.summary.flag),
                Err(e) => error.set(Some(words::flag_unreadable(&e))),
            }
            loaded.set(true);
        });
    }
    let submit = {
        let (token, id) = (token.clone(), id.clone());
        move |event: leptos::ev::SubmitEvent| {
            event.prevent_default();
            if busy.get_untracked() {
                return;
            }
            let request = FlagRequest {
                reason: reason.get_untracked(),
                note: note.get_untracked(),
            };
            if let Err(why) = request.checked_note() {
                error.set(Some(why));
                return;
            }
            busy.set(true);
            let (token, id) = (token.clone(), id.clone());
            spawn_local(async move {
                match api::flag_episode(&token, &id, &request).await {
                    Ok(kept) => {
                        flag.set(Some(kept));
                        note.set(String::new());
                        error.set(None);
                        on_change.run(());
                    }
                    Err(e) => error.set(Some(words::not_flagged(&e))),
                }
                busy.set(false);
            });
        }
    };
    let clear = {
        let (token, id) = (token.clone(), id.clone());
        move |_| {
            if busy.get_untracked() {
                return;
            }
            busy.set(true);
            let (token, id) = (token.clone(), id.clone());
            spawn_local(async move {
                match api::unflag_episode(&token, &id).await {
                    Ok(_) => {
                        flag.set(None);
                        error.set(None);
                        on_change.run(());
                    }
                    Err(e) => error.set(Some(words::flag_stays(&e))),
                }
                busy.set(false);
            });
        }
    };
    view! {
        <section class="flag" id="flag-panel" aria-labelledby="flag-heading">
            <h3 id="flag-heading">{words::FLAG}</h3>
            <Show when=move || loaded.get() fallback=|| view! { <p class="placeholder">"loading…"</p> }>
                {
                    let clear = clear.clone();
                    move || match flag.get() {
                        Some(f) => view! {
                            <p id="flag-text" class="flagged">{describe(&f)}</p>
                            {may_flag.then(|| view! {
                                <button id="flag-clear" type="button" on:click=clear.clone()
                                    disabled=move || busy.get()>{words::CLEAR_FLAG}</button>
                            })}
                        }.into_any(),
                        None => view! { <p id="flag-text">{words::NOT_FLAGGED}</p> }.into_any(),
                    }
                }
                {if may_flag {
                    view! {
                        <form id="flag-form" on:submit=submit.clone()>
                            <label>{words::FLAG_TO}
                                <select id="flag-reason" on:change=move |event| {
                                    let value = event.target()
                                        .and_then(|t| t.dyn_into::<web_sys::HtmlSelectElement>().ok())
                                        .map(|s| s.value());
                                    if let Some(r) = FlagReason::ALL.into_iter().find(|r| value.as_deref() == Some(r.key())) {
                                        reason.set(r);
                                    }
                                }>
                                    {FlagReason::ALL.map(|r| view! {
                                        <option value=r.key() selected=move || reason.get() == r>{r.describe()}</option>
                                    }).collect_view()}
                                </select>
                            </label>
                            <label class="flag-note">{words::NOTE}
                                <textarea id="flag-note" rows="2" maxlength=MAX_FLAG_NOTE_CHARS.to_string()
                                    placeholder=words::NOTE_PLACEHOLDER
                                    prop:value=move || note.get()
                                    on:input=move |event| {
                                        let value = event.target()
                                            .and_then(|t| t.dyn_into::<web_sys::HtmlTextAreaElement>().ok())
                                            .map(|t| t.value());
                                        if let Some(v) = value { note.set(v); }
                                    }></textarea>
                            </label>
                            <button id="flag-submit" type="submit" disabled=move || busy.get()>
                                {move || if flag.get().is_some() { words::REPLACE_FLAG } else { words::FLAG_EPISODE }}
                            </button>
                        </form>
                    }.into_any()
                } else {
                    view! { <p class="legend-text">{words::VIEWER_FLAGS}</p> }.into_any()
                }}
            </Show>
            <Show when=move || error.get().is_some()>
                <p id="flag-error" class="notice" role="alert">{move || error.get().unwrap_or_default()}</p>
            </Show>
        </section>
    }
}
