//! What the viewer column shows: the stereo picture with its display modes and its frozen and
//! stale banners, the phase timeline with its legend, and the gate's phase bars. The canvases
//! are drawn on animation frames by the live view (`draw.rs`); these components lay them out.

use super::*;

#[component]
pub(super) fn StereoView(
    eye_mode: RwSignal<EyeMode>,
    stereo_ref: NodeRef<leptos::html::Canvas>,
    summary: RwSignal<Summary>,
    video_choice: RwSignal<usize>,
    h264_offered: RwSignal<Option<bool>>,
    choose_video: impl Fn(usize, bool) + Clone + 'static,
) -> impl IntoView {
    let on_video = move |event: leptos::ev::Event| {
        let index = event
            .target()
            .and_then(|t| t.dyn_into::<web_sys::HtmlSelectElement>().ok())
            .and_then(|select| select.value().parse::<usize>().ok());
        if let Some(index) = index {
            // A person's choice: remembered in this browser.
            choose_video(index, true);
        }
    };
    view! {
        <div class="eye-modes" role="group" aria-label=words::STEREO_GROUP>
            <button class:active=move || eye_mode.get() == EyeMode::SideBySide
                aria-pressed=move || (eye_mode.get() == EyeMode::SideBySide).to_string()
                on:click=move |_| eye_mode.set(EyeMode::SideBySide)>{words::SIDE_BY_SIDE}</button>
            <button class:active=move || eye_mode.get() == EyeMode::Left
                aria-pressed=move || (eye_mode.get() == EyeMode::Left).to_string()
                on:click=move |_| eye_mode.set(EyeMode::Left)>{words::LEFT_EYE}</button>
            <button class:active=move || eye_mode.get() == EyeMode::Anaglyph
                aria-pressed=move || (eye_mode.get() == EyeMode::Anaglyph).to_string()
                on:click=move |_| eye_mode.set(EyeMode::Anaglyph)>{words::ANAGLYPH}</button>
            <span id="status-picture" class="picture-cost" data-video=move || video_code(summary.get().video)
                data-kbps=move || summary.get().received_kbps.unwrap_or(0)
                data-shown=move || summary.get().h264_shown
                data-decode-ms=move || { summary.get().decode_ms.map_or(String::new(), |ms| format!("{ms:.1}")) }>
                {move || words::picture(&summary.get())}
            </span>
            <label class="video-choice" title=move || if h264_offered.get() == Some(false) { words::VIDEO_NO_H264 } else { words::VIDEO_TITLE }>
                {words::VIDEO_LABEL}
                <select id="video-choice" on:change=on_video
                    prop:value=move || video_choice.get().to_string()>
                    {video::CHOICES.iter().enumerate().map(|(i, choice)| view! {
                        <option value=i.to_string() selected=move || video_choice.get() == i
                            disabled=move || { i > 0 && h264_offered.get() != Some(true) }>
                            {choice.label}
                        </option>
                    }).collect_view()}
                </select>
            </label>
        </div>
        <canvas id="stereo" node_ref=stereo_ref width="512" height="192"
            role="img" aria-label=words::STEREO_LABEL></canvas>
        <Show when=move || summary.get().frozen.is_some() && !summary.get().stale>
            <p id="frozen-banner" class="stale-banner" role="alert">
                {move || summary.get().frozen.unwrap_or_default()}
            </p>
        </Show>
        <Show when=move || summary.get().stale>
            <p id="stale-banner" class="stale-banner" role="alert">
                {words::NOT_LIVE}
            </p>
        </Show>
    }
}

/// The picture's kind as the page's data attribute says it (for whoever checks it: the tests).
fn video_code(video: Option<StreamVideo>) -> &'static str {
    match video {
        Some(StreamVideo::Jpeg) => "jpeg",
        Some(StreamVideo::H264 { .. }) => "h264",
        None => "",
    }
}

#[component]
pub(super) fn TimelineView(timeline_ref: NodeRef<leptos::html::Canvas>) -> impl IntoView {
    view! {
        <div class="timeline">
            <canvas id="timeline" node_ref=timeline_ref width="1200" height="56"
                role="img" aria-label=words::TIMELINE_LABEL></canvas>
            <div class="legend">
                {Phase::ALL.into_iter().map(|p| view! {
                    <span><i style=format!("background:{}", phase_colour(p.id()))></i>{p.name()}</span>
                }).collect_view()}
                {[Marker::Approval, Marker::Hold, Marker::Fault].into_iter().map(|m| view! {
                    <span><b class="marker" style=format!("color:{}", m.colour())>{m.glyph()}</b>{match m {
                        Marker::Approval => words::MARK_APPROVED,
                        Marker::Hold => words::MARK_HOLD,
                        Marker::Fault => words::MARK_FAULT,
                    }}</span>
                }).collect_view()}
                <span class="legend-note">{words::TIMELINE_NOTE}</span>
            </div>
        </div>
    }
}

/// The gate's five phase probabilities now, the chosen phase marked.
#[component]
pub(super) fn PhaseBars(summary: RwSignal<Summary>) -> impl IntoView {
    view! {
        <div id="phase-bars" class="phase-bars">
            {Phase::ALL.into_iter().map(|p| {
                let i = usize::from(p.id());
                let value = move || summary.get().policy.and_then(|x| x.phase_probs).map_or(0.0, |probs| probs[i]);
                let current = move || summary.get().policy.and_then(|x| x.phase) == Some(p);
            view! {
                    <div class="phase-bar" class:current=current>
                        <span class="name">{p.name()}</span>
                        <span class="bar"><i style=move || format!("width:{:.0}%;background:{}", value() * 100.0, phase_colour(p.id()))></i></span>
                        <span class="value">{move || format!("{:.0}%", value() * 100.0)}</span>
                    </div>
                }
            }).collect_view()}
        </div>
    }
}
