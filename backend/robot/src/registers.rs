//! The register protocol between the driver and our URScript servo program (and the emulator
//! that executes it). Only registers 24–47 are used: 0–23 belong to fieldbus adapters.

/// Input int: heartbeat counter, incremented by the driver every cycle. The program stops the
/// arm when it stops advancing for longer than the watchdog period.
pub const HEARTBEAT: usize = 24;
/// Input int: what the driver asks for ([`Command`]).
pub const COMMAND: usize = 25;
/// Input int: grasper, 0 open, 1 closed.
pub const GRIPPER: usize = 26;
/// Input doubles 24–29: the joint target, radians.
pub const JOINT_TARGET: usize = 24;
/// Output int: the last heartbeat the program saw (echo).
pub const HEARTBEAT_ECHO: usize = 24;
/// Output int: the program's state ([`ProgramState`]).
pub const PROGRAM_STATE: usize = 25;

/// Values of the [`COMMAND`] register.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Command {
    /// Hold the current position; also clears a latched watchdog or rejection stop.
    Hold = 0,
    /// Servo to the joint target registers.
    Servo = 1,
}

/// Values of the [`PROGRAM_STATE`] register.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ProgramState {
    Holding = 0,
    Servoing = 1,
    /// The heartbeat stalled: stopped, latched until a Hold command.
    WatchdogStop = 2,
    /// A target was not finite or outside the joint limits: stopped, latched until Hold.
    RejectedTarget = 3,
    /// The controller's safety system stopped the arm; needs an explicit unlock.
    ProtectiveStop = 4,
}

impl ProgramState {
    pub fn from_register(value: i32) -> Option<ProgramState> {
        [
            ProgramState::Holding,
            ProgramState::Servoing,
            ProgramState::WatchdogStop,
            ProgramState::RejectedTarget,
            ProgramState::ProtectiveStop,
        ]
        .into_iter()
        .find(|state| *state as i32 == value)
    }
}
