//! The deadman control's logic, without the browser: what counts as pressed, what every release
//! path does, the heartbeat it sends, and what the control shows. Built on every target so its
//! tests run natively; the page only feeds it events (STYLE §4).
//!
//! Pressed means a pointer is down on the control or the deadman key is held. A pointer up or
//! cancel, the key's release, the window losing focus, the page being hidden and the control
//! socket closing all release it; the server additionally needs a new press edge after every
//! stop (three-position semantics), so a press that began before a release never moves the arm.
//! What the control shows follows the server's deadman state, not only the local press.
//!
//! Key events are edges, not levels (STYLE §4, "Safety inputs are edges with provenance"): an
//! auto-repeated keydown is never a press, and after the key is released by anything but its own
//! keyup (a blur, a hidden page, a closed socket), it presses again only after a real keyup, so
//! the OS's key repeat after a refocus cannot resume motion. Every change of the press is sent at
//! once ([`DeadmanControl::apply`] says when); heartbeats go out between edges.

use surgmoe_shared::message::{Deadman, DeadmanSource, DeadmanStatus};

/// Heartbeat period while the page is open (the protocol's ceiling is 100 ms; the server's
/// supervisor holds after 150 ms of silence).
pub const HEARTBEAT_MS: u32 = 50;

/// Telemetry older than this makes the server's deadman state unknown (the live view greys).
pub const STALE_AFTER_MS: f64 = 500.0;

/// Everything that can press or release the control.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Input {
    PointerDown,
    PointerUp,
    PointerCancel,
    /// A keydown of the deadman key; `repeat` is the browser's `KeyboardEvent.repeat`.
    KeyDown {
        repeat: bool,
    },
    KeyUp,
    /// A keydown of the foot switch's key (a USB foot switch that types a key; the key is set
    /// per console), with the same repeat rules as the deadman key.
    FootDown {
        repeat: bool,
    },
    FootUp,
    /// The window lost focus.
    Blur,
    /// The page was hidden (another tab, a minimised window, a locked screen).
    Hidden,
    /// The control socket closed.
    SocketClosed,
}

/// A key that holds the deadman while it is down.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
struct HeldKey {
    down: bool,
    /// Released by something other than its keyup while still down: it must come up before it
    /// can press again.
    needs_keyup: bool,
}

impl HeldKey {
    fn key_down(&mut self, repeat: bool) {
        if !repeat && !self.needs_keyup {
            self.down = true;
        }
    }

    fn key_up(&mut self) {
        self.down = false;
        self.needs_keyup = false;
    }

    /// Released by a blur, a hidden page or a closed socket.
    fn released(&mut self) {
        if self.down {
            self.needs_keyup = true;
        }
        self.down = false;
    }
}

/// The local press and the heartbeat counter.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct DeadmanControl {
    pointer: bool,
    key: HeldKey,
    foot_switch: HeldKey,
    seq: u64,
}

impl DeadmanControl {
    /// What the heartbeat says produced it: the foot switch or the key while one holds it, else
    /// the pointer. All are two-position controls: the console never reports an over-press.
    fn source(&self) -> DeadmanSource {
        if self.foot_switch.down {
            DeadmanSource::FootSwitch
        } else if self.key.down {
            DeadmanSource::Key
        } else {
            DeadmanSource::Pointer
        }
    }
}

impl DeadmanControl {
    /// Applies an input; answers whether the press changed (the page then sends a heartbeat at
    /// once, so an edge never waits for the next tick).
    pub fn apply(&mut self, input: Input) -> bool {
        let before = self.pressed();
        match input {
            Input::PointerDown => self.pointer = true,
            Input::PointerUp | Input::PointerCancel => self.pointer = false,
            Input::KeyDown { repeat } => self.key.key_down(repeat),
            Input::KeyUp => self.key.key_up(),
            Input::FootDown { repeat } => self.foot_switch.key_down(repeat),
            Input::FootUp => self.foot_switch.key_up(),
            Input::Blur | Input::Hidden | Input::SocketClosed => {
                self.pointer = false;
                self.key.released();
                self.foot_switch.released();
            }
        }
        before != self.pressed()
    }

    pub fn pressed(&self) -> bool {
        self.pointer || self.key.down || self.foot_switch.down
    }

    /// The next heartbeat (its sequence number always advances).
    pub fn heartbeat(&mut self) -> Deadman {
        self.seq += 1;
        Deadman::two_position(self.seq, self.pressed(), self.source())
    }
}

/// What the control shows.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Shown {
    /// The server holds the deadman as pressed with fresh heartbeats.
    Held,
    /// Pressed here, not (yet) held at the server: a press without a new edge, or in flight.
    Pressing,
    /// Not held.
    NotHeld,
    /// No fresh word from the server: nothing shown can be trusted.
    Stale,
}

impl Shown {
    pub fn of(
        pressed: bool,
        server: Option<&DeadmanStatus>,
        telemetry_age_ms: Option<f64>,
    ) -> Shown {
        let fresh = telemetry_age_ms.is_some_and(|age| age <= STALE_AFTER_MS);
        match server {
            _ if !fresh => Shown::Stale,
            None => Shown::Stale,
            Some(status) if status.held && status.fresh => Shown::Held,
            Some(_) if pressed => Shown::Pressing,
            Some(_) => Shown::NotHeld,
        }
    }

    /// CSS class and text of the control.
    pub fn class(self) -> &'static str {
        match self {
            Shown::Held => "held",
            Shown::Pressing => "pressing",
            Shown::NotHeld => "not-held",
            Shown::Stale => "stale",
        }
    }

    /// The state in one or two words, in capitals large enough to read across the room.
    pub fn short(self) -> &'static str {
        match self {
            Shown::Held => "HELD",
            Shown::Pressing => "WAITING",
            Shown::NotHeld => "NOT HELD",
            Shown::Stale => "STALE",
        }
    }

    pub fn label(self) -> &'static str {
        match self {
            Shown::Held => "HELD: the arm may move",
            Shown::Pressing => "pressed, waiting for the server",
            Shown::NotHeld => "not held: press and hold to move",
            Shown::Stale => "no fresh state from the server",
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn status(held: bool, fresh: bool) -> DeadmanStatus {
        DeadmanStatus {
            held,
            fresh,
            last_seq: 1,
            age_ms: Some(10.0),
            enabling_device: false,
        }
    }

    #[test]
    fn every_release_path_releases_a_pointer_and_a_key_press() {
        for release in [Input::Blur, Input::Hidden, Input::SocketClosed] {
            let mut control = DeadmanControl::default();
            control.apply(Input::PointerDown);
            control.apply(Input::KeyDown { repeat: false });
            assert!(control.apply(release), "{release:?} changes the press");
            assert!(!control.pressed(), "{release:?} releases");
        }
        let mut control = DeadmanControl::default();
        control.apply(Input::PointerDown);
        control.apply(Input::PointerCancel);
        assert!(!control.pressed(), "a cancelled pointer releases");
        control.apply(Input::KeyDown { repeat: false });
        control.apply(Input::KeyUp);
        assert!(!control.pressed(), "the key's release releases");
    }

    #[test]
    fn a_repeated_keydown_is_never_a_press() {
        let mut control = DeadmanControl::default();
        assert!(!control.apply(Input::KeyDown { repeat: true }));
        assert!(!control.pressed(), "a repeat without a press is nothing");
        assert!(control.apply(Input::KeyDown { repeat: false }));
        assert!(
            !control.apply(Input::KeyDown { repeat: true }),
            "repeats change nothing"
        );
        assert!(control.apply(Input::KeyUp));
        assert!(!control.pressed());
    }

    #[test]
    fn after_a_release_by_blur_the_key_presses_again_only_after_a_real_keyup() {
        for release in [Input::Blur, Input::Hidden, Input::SocketClosed] {
            let mut control = DeadmanControl::default();
            control.apply(Input::KeyDown { repeat: false });
            assert!(control.apply(release));
            // The OS keeps repeating the still-held key after the refocus; some browsers even
            // report a fresh keydown for it. Neither presses.
            assert!(
                !control.apply(Input::KeyDown { repeat: true }),
                "{release:?}: repeat"
            );
            assert!(
                !control.apply(Input::KeyDown { repeat: false }),
                "{release:?}: keydown"
            );
            assert!(!control.pressed());
            // A deliberate press: up, then down.
            control.apply(Input::KeyUp);
            assert!(
                control.apply(Input::KeyDown { repeat: false }),
                "{release:?}: re-armed"
            );
            assert!(control.pressed());
        }
    }

    #[test]
    fn the_foot_switch_holds_it_with_the_keys_repeat_rules_and_says_so() {
        let mut control = DeadmanControl::default();
        assert!(
            !control.apply(Input::FootDown { repeat: true }),
            "a repeat is no press"
        );
        assert!(control.apply(Input::FootDown { repeat: false }));
        assert_eq!(control.heartbeat().source, Some(DeadmanSource::FootSwitch));
        for release in [Input::Blur, Input::Hidden, Input::SocketClosed] {
            assert!(
                control.apply(release),
                "{release:?} releases the foot switch"
            );
            assert!(!control.apply(Input::FootDown { repeat: true }));
            assert!(
                !control.apply(Input::FootDown { repeat: false }),
                "{release:?}"
            );
            control.apply(Input::FootUp);
            assert!(control.apply(Input::FootDown { repeat: false }), "re-armed");
        }
        // The foot switch and Space are separate keys: one's keyup does not release the other.
        control.apply(Input::KeyDown { repeat: false });
        assert!(
            !control.apply(Input::KeyUp),
            "the foot switch still holds it"
        );
        assert!(control.apply(Input::FootUp));
    }

    #[test]
    fn every_change_of_the_press_is_reported_so_it_is_sent_at_once() {
        let mut control = DeadmanControl::default();
        assert!(control.apply(Input::PointerDown), "press edge");
        assert!(
            !control.apply(Input::KeyDown { repeat: false }),
            "already pressed"
        );
        assert!(!control.apply(Input::PointerUp), "the key still holds it");
        assert!(control.apply(Input::KeyUp), "release edge");
    }

    #[test]
    fn the_key_and_the_pointer_each_hold_it() {
        let mut control = DeadmanControl::default();
        control.apply(Input::PointerDown);
        control.apply(Input::KeyDown { repeat: false });
        control.apply(Input::PointerUp);
        assert!(control.pressed(), "the key still holds it");
        control.apply(Input::KeyUp);
        assert!(!control.pressed());
    }

    #[test]
    fn heartbeats_carry_the_press_and_always_advance() {
        let mut control = DeadmanControl::default();
        let first = control.heartbeat();
        control.apply(Input::PointerDown);
        let second = control.heartbeat();
        assert!(!first.held && second.held);
        assert!(second.seq > first.seq);
        assert_eq!(second.source, Some(DeadmanSource::Pointer));
        control.apply(Input::PointerUp);
        control.apply(Input::KeyDown { repeat: false });
        let third = control.heartbeat();
        assert_eq!(
            (third.position, third.source),
            (
                Some(surgmoe_shared::message::EnablingPosition::Enabled),
                Some(DeadmanSource::Key)
            ),
            "the console reports two positions and its source"
        );
    }

    #[test]
    fn the_control_shows_the_servers_state_not_the_local_press() {
        let fresh = Some(20.0);
        assert_eq!(
            Shown::of(true, Some(&status(true, true)), fresh),
            Shown::Held
        );
        assert_eq!(
            Shown::of(true, Some(&status(false, true)), fresh),
            Shown::Pressing,
            "pressed here is not held there"
        );
        assert_eq!(
            Shown::of(false, Some(&status(true, true)), fresh),
            Shown::Held
        );
        assert_eq!(
            Shown::of(false, Some(&status(true, false)), fresh),
            Shown::NotHeld
        );
        assert_eq!(
            Shown::of(true, Some(&status(true, true)), Some(900.0)),
            Shown::Stale,
            "old telemetry is not trusted"
        );
        assert_eq!(Shown::of(true, None, fresh), Shown::Stale);
    }
}
