//! The notices (each dismissed on its own), the status bar (the stream, telemetry, policy, arm, safety, RCM, deadman source, recording
//! and the screen's own rate) and the control lease's state, from the 10 Hz summary.

use super::*;

#[component]
pub(super) fn StatusBar(
    summary: RwSignal<Summary>,
    deadman_kind: RwSignal<Option<DeadmanKind>>,
    source: RwSignal<Option<StereoSourceKind>>,
) -> impl IntoView {
    view! {
        <footer class="statusbar">
            <span id="status-connection" class:bad=move || !summary.get().stream_open>
                {move || words::stream(&summary.get())}
            </span>
            <span id="status-age">{move || words::telemetry_age(&summary.get())}</span>
            <span>{move || words::policy(&summary.get())}</span>
            <span id="status-robot" class:bad=move || matches!(summary.get().mode, Some(RobotMode::ProtectiveStop | RobotMode::EmergencyStop | RobotMode::Fault | RobotMode::Disconnected))>
                {move || summary.get().mode.map_or(words::NO_ROBOT, mode_name)}
            </span>
            <span id="status-safety" class:ok=move || summary.get().motion_permitted>
                {move || words::safety(&summary.get())}
            </span>
            <span>{move || words::rcm(&summary.get())}</span>
            <span id="status-deadman" class:bad=move || deadman_kind.get() == Some(DeadmanKind::Software) && source.get() == Some(StereoSourceKind::Capture)>
                {move || words::deadman_source(deadman_kind.get(), source.get())}
            </span>
            <span id="status-recording">{move || words::recording(summary.get().recording)}</span>
            <span>{move || words::missed_deadlines(&summary.get())}</span>
            <span id="status-client" data-fps=move || summary.get().client_fps.unwrap_or(0) data-skipped=move || summary.get().frames_skipped data-received=move || summary.get().frames_received>
                {move || words::screen(&summary.get())}
            </span>
        </footer>
    }
}

/// Who holds the control lease: this console (operator page), or any (supervise, viewers).
#[component]
pub(super) fn Lease(operator: bool, summary: RwSignal<Summary>) -> impl IntoView {
    view! {
        {operator.then(|| view! {
            <p id="lease-state" role="status"
                class=move || match summary.get().control {
                    ControlState::Holding(_) => "lease-state here",
                    _ => "lease-state elsewhere",
                }>
                {move || words::lease_state(&summary.get().control)}
            </p>
            <p id="lease" class="lease">{move || words::lease_here(summary.get().control)}</p>
        })}
        {(!operator).then(|| view! {
            <p id="lease" class="lease">{move || words::lease_anywhere(summary.get().lease)}</p>
        })}
    }
}

/// The notices, keyed by notice (and its count): the 10 Hz summary does not rebuild the list, so
/// a press on a ✕ is not lost to a replaced button and alerts are not re-read.
#[component]
pub(super) fn NoticeList(
    notices: Memo<Vec<Notice>>,
    store: StoredValue<Shared, LocalStorage>,
) -> impl IntoView {
    let store_sv = store;
    view! {
        <ul class="notices" aria-label="notices">
            <For each=move || notices.get()
                key=|notice| (notice.id, notice.repeats)
                children=move |notice| {
                    let id = notice.id;
                    let dismiss = move |_| {
                        store_sv.with_value(|s| s.borrow_mut().notices.dismiss(id));
                    };
                    view! {
                        <li class="notice" role="alert" data-source=notice.source.code()>
                            <span>{notice.shown()}</span>
                            <button class="dismiss" title=words::DISMISS_TITLE
                                aria-label=words::DISMISS_LABEL on:click=dismiss>"✕"</button>
                        </li>
                    }
                }/>
        </ul>
    }
}
