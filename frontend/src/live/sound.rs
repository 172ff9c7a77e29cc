//! The console's alerts as sound: Web Audio oscillators, nothing downloaded.

use super::*;

/// Opens (or resumes) the page's audio context: browsers allow it only after a gesture.
pub(super) fn unlock_audio(audio: &Rc<RefCell<Option<web_sys::AudioContext>>>) {
    let mut slot = audio.borrow_mut();
    if slot.is_none() {
        *slot = web_sys::AudioContext::new().ok();
    }
    if let Some(context) = slot.as_ref()
        && context.state() != web_sys::AudioContextState::Running
    {
        let _ = context.resume();
    }
}

/// Sounds `alert`'s tones with oscillators (nothing to download). Before the page's first
/// gesture the context may still be suspended: the tones are then scheduled and silent, which
/// the status bar's sound indicator shows.
pub(super) fn play(audio: &Rc<RefCell<Option<web_sys::AudioContext>>>, alert: Alert) {
    unlock_audio(audio);
    let slot = audio.borrow();
    let Some(context) = slot.as_ref() else {
        return;
    };
    let mut at = context.current_time() + 0.02;
    for &(frequency, duration_ms, pause_ms) in alert.tones() {
        let (Ok(oscillator), Ok(gain)) = (context.create_oscillator(), context.create_gain())
        else {
            return;
        };
        oscillator.set_type(web_sys::OscillatorType::Triangle);
        oscillator.frequency().set_value(frequency as f32);
        let end = at + duration_ms / 1000.0;
        let level = gain.gain();
        let _ = level.set_value_at_time(0.0, at);
        let _ = level.linear_ramp_to_value_at_time(0.3, at + 0.01);
        let _ = level.set_value_at_time(0.3, (end - 0.02).max(at + 0.01));
        let _ = level.linear_ramp_to_value_at_time(0.0, end);
        let _ = oscillator.connect_with_audio_node(&gain);
        let _ = gain.connect_with_audio_node(&context.destination());
        let _ = oscillator.start_with_when(at);
        let _ = oscillator.stop_with_when(end + 0.01);
        at = end + pause_ms / 1000.0;
    }
}
