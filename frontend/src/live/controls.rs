//! Approve, held for a second with its progress shown, for the request that waits now; and the
//! deadman control: whose it is (this console while it holds the lease, the arm's enabling
//! device where the cell has one, or nobody here), what it shows, and its pointer edges, which go
//! to the live view's deadman (`deadman.rs` decides; the view sends the heartbeats).

use super::*;

#[component]
pub(super) fn DeadmanButton(
    summary: RwSignal<Summary>,
    control: StoredValue<Rc<RefCell<DeadmanControl>>, LocalStorage>,
    /// A pointer edge on the control.
    on_input: Callback<Input>,
) -> impl IntoView {
    let deadman_down = move |event: web_sys::PointerEvent| {
        event.prevent_default();
        if let Some(target) = event
            .target()
            .and_then(|t| t.dyn_into::<web_sys::Element>().ok())
        {
            let _ = target.set_pointer_capture(event.pointer_id());
        }
        on_input.run(Input::PointerDown);
    };
    let deadman_shown = move || {
        let s = summary.get();
        let age = s.telemetry_age_ms.map(|a| a as f64);
        let pressed = control.with_value(|c| c.borrow().pressed());
        Shown::of(pressed, s.deadman.as_ref(), age)
    };
    // Whose deadman the control shows: this console's only while it holds the lease; the arm's
    // enabling device where the cell has one.
    let deadman_owner = move || {
        let s = summary.get();
        if s.deadman.as_ref().is_some_and(|d| d.enabling_device) {
            DeadmanOwner::EnablingDevice
        } else if matches!(s.control, ControlState::Holding(_)) {
            DeadmanOwner::ThisConsole
        } else {
            DeadmanOwner::Elsewhere(words::no_control(&s.control, s.lease.as_deref()))
        }
    };
    view! {
        <button
            id="deadman"
            data-owner=move || deadman_owner().code()
            disabled=move || deadman_owner() != DeadmanOwner::ThisConsole
            class=move || {
                // Held while the roll-out blocks motion is not shown as "go"; a
                // console without the lease shows no deadman state at all.
                let shown = match (deadman_owner(), deadman_shown()) {
                    (DeadmanOwner::Elsewhere(_), _) => Shown::NotHeld,
                    (_, Shown::Held) if !summary.get().motion_permitted => Shown::Pressing,
                    (_, shown) => shown,
                };
                format!("big deadman {}", shown.class())
            }
            on:pointerdown=deadman_down
            on:pointerup=move |_| on_input.run(Input::PointerUp)
            on:pointercancel=move |_| on_input.run(Input::PointerCancel)
            on:lostpointercapture=move |_| on_input.run(Input::PointerUp)
            on:contextmenu=|event: web_sys::MouseEvent| event.prevent_default()
        >
            <span class="deadman-title">{move || words::deadman_title(&deadman_owner())}</span>
            <span class="deadman-state" aria-live="polite">
                {move || words::deadman_state(&deadman_owner(), deadman_shown(), summary.get().motion_permitted)}
            </span>
            <span class="deadman-detail">
                {move || words::deadman_detail(deadman_owner(), deadman_shown(), summary.get().motion_permitted)}
            </span>
            <span class="deadman-hint">{move || words::deadman_hint(&deadman_owner())}</span>
        </button>
    }
}

/// Approve's reserved place: what it would approve, and the button held for a second
/// (pointer, touch or Enter; anything that ends the hold before the second is up voids it).
#[component]
pub(super) fn ApprovalPanel(
    /// What Approve approves, in full; `None` while nothing awaits.
    prompt: Signal<Option<String>>,
    enabled: RwSignal<bool>,
    /// The hold's progress, 0..1.
    progress: RwSignal<f64>,
    approval: StoredValue<Rc<RefCell<HoldToApprove>>, LocalStorage>,
) -> impl IntoView {
    let approve_down = move |event: web_sys::PointerEvent| {
        event.prevent_default();
        if let Some(target) = event
            .target()
            .and_then(|t| t.dyn_into::<web_sys::Element>().ok())
        {
            let _ = target.set_pointer_capture(event.pointer_id());
        }
        approval.with_value(|a| a.borrow_mut().press(now_ms()));
    };
    let approve_up = move || approval.with_value(|a| a.borrow_mut().release());
    view! {
        <div id="approval" class="approval" class:waiting=move || prompt.get().is_some()>
            <p class="approve-prompt" aria-live="assertive">
                {move || prompt.get().unwrap_or_else(|| words::NOTHING_AWAITS.to_owned())}
            </p>
            <button id="approve" class="approve"
                disabled=move || !enabled.get()
                data-progress=move || format!("{:.2}", progress.get())
                on:pointerdown=approve_down
                on:pointerup=move |_| approve_up()
                on:pointercancel=move |_| approve_up()
                on:lostpointercapture=move |_| approve_up()
                on:keydown=move |event: web_sys::KeyboardEvent| {
                    if event.key() == "Enter" {
                        event.prevent_default();
                        if !event.repeat() {
                            approval.with_value(|a| a.borrow_mut().press(now_ms()));
                        }
                    }
                }
                on:keyup=move |event: web_sys::KeyboardEvent| {
                    if event.key() == "Enter" {
                        approve_up();
                    }
                }
                on:contextmenu=|event: web_sys::MouseEvent| event.prevent_default()
            >
                <i class="progress" style=move || format!("width:{:.0}%", progress.get() * 100.0)></i>
                <span class="label">{words::APPROVE}<small>{words::APPROVE_HOW}</small></span>
            </button>
        </div>
    }
}

/// New roll-out, Stop and Acknowledge fault (operator page), and one reserved line for the
/// acknowledgement: the reason's field, or who acknowledged and why (every console shows it).
/// Whichever shows, nothing below it moves.
#[component]
pub(super) fn RolloutControls(
    operator: bool,
    state: Signal<Option<RolloutState>>,
    on_create: Callback<()>,
    on_stop: Callback<()>,
    on_acknowledge: Callback<()>,
    /// A faulted roll-out, or a stop the arm latched, and nothing in progress.
    needs_acknowledge: Signal<bool>,
    /// The reason typed for the acknowledgement.
    reason: RwSignal<String>,
    /// Who acknowledged the last roll-out's fault and why, as the server recorded it.
    acknowledged_by: Signal<Option<String>>,
) -> impl IntoView {
    view! {
        {operator.then(|| view! {
            <div class="rollout-controls">
                <button id="create-rollout" on:click=move |_| on_create.run(())
                    disabled=move || state.get().is_some_and(|s| !s.is_terminal())>{words::NEW_ROLLOUT}<small>{words::NEW_ROLLOUT_HOW}</small></button>
                <button id="stop-rollout" on:click=move |_| on_stop.run(())
                    title=words::STOP_TITLE
                    disabled=move || state.get().is_none_or(RolloutState::is_terminal)>{words::STOP}<small>{words::STOP_HOW}</small></button>
                <button id="acknowledge-fault" on:click=move |_| on_acknowledge.run(())
                    title=words::ACKNOWLEDGE_TITLE
                    disabled=move || !needs_acknowledge.get() || reason.get().trim().is_empty()>{words::ACKNOWLEDGE}<small>{words::ACKNOWLEDGE_HOW}</small></button>
            </div>
        })}
        // One reserved line for the acknowledgement (the reason's field, or who
        // acknowledged and why): whichever shows, nothing below it moves.
        <div class="acknowledge-slot">
            {operator.then(|| view! {
                <Show when=move || needs_acknowledge.get()>
                    <input id="acknowledge-reason" class="acknowledge-reason" type="text"
                        aria-label=words::ACKNOWLEDGE_LABEL
                        placeholder=words::ACKNOWLEDGE_PLACEHOLDER
                        prop:value=move || reason.get()
                        on:input=move |event| reason.set(event_target_value(&event))/>
                </Show>
            })}
            <Show when=move || acknowledged_by.get().is_some() && !needs_acknowledge.get()>
                <p id="fault-acknowledged" class="fault-acknowledged"
                    title=move || acknowledged_by.get().unwrap_or_default()>
                    {move || acknowledged_by.get().unwrap_or_default()}
                </p>
            </Show>
        </div>
    }
}
