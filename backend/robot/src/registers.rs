//! The register protocol between the driver and our URScript servo program (which the emulator
//! executes). Only registers 24–47 are used: 0–23 belong to fieldbus adapters.

/// Input int: heartbeat counter, incremented by the driver with every input package. The
/// program stops the arm when it stops advancing for longer than the watchdog period.
pub const HEARTBEAT: usize = 24;
/// Input int: what the driver asks for ([`Command`]).
pub const COMMAND: usize = 25;
/// Input int: grasper, 0 open, 1 closed.
pub const GRIPPER: usize = 26;
/// Input int: target counter, advanced by the driver with every new servo target. While
/// servoing, a counter that stops advancing (a hung planner behind a live RTDE task) stops the
/// arm within the watchdog period.
pub const TARGET_COUNTER: usize = 27;
/// Input doubles 24–29: the joint target, radians.
pub const JOINT_TARGET: usize = 24;
/// Output int: the last heartbeat the program saw (echo).
pub const HEARTBEAT_ECHO: usize = 24;
/// Output int: the program's state ([`ProgramState`]).
pub const PROGRAM_STATE: usize = 25;
/// Output int: the joint a rejected target failed on (−1 when none).
pub const REJECTED_JOINT: usize = 26;

/// Values of the [`COMMAND`] register.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Command {
    /// Hold the current position. Does not clear a latched stop.
    Hold = 0,
    /// Servo to the joint target registers.
    Servo = 1,
    /// Clears a latched watchdog, rejection or stale-command stop (the arm then holds).
    Acknowledge = 2,
}

/// Values of the [`PROGRAM_STATE`] register.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ProgramState {
    Holding = 0,
    Servoing = 1,
    /// The heartbeat stalled: stopped, latched until acknowledged.
    WatchdogStop = 2,
    /// A target was not finite, outside the joint limits or too far from the last one: stopped,
    /// latched until acknowledged.
    RejectedTarget = 3,
    /// The target counter stopped advancing while servoing: stopped, latched until acknowledged.
    StaleCommand = 4,
    /// Just started: waits for a heartbeat change and a Hold from the driver before anything
    /// (the grasper included) follows the registers.
    Starting = 5,
}

impl ProgramState {
    pub fn from_register(value: i32) -> Option<ProgramState> {
        [
            ProgramState::Holding,
            ProgramState::Servoing,
            ProgramState::WatchdogStop,
            ProgramState::RejectedTarget,
            ProgramState::StaleCommand,
            ProgramState::Starting,
        ]
        .into_iter()
        .find(|state| *state as i32 == value)
    }

    /// A stop the program latched (cleared only by [`Command::Acknowledge`]).
    pub fn is_latched_stop(self) -> bool {
        matches!(
            self,
            ProgramState::WatchdogStop | ProgramState::RejectedTarget | ProgramState::StaleCommand
        )
    }
}

/// `safety_mode` as the RTDE interface reports it (UR client library `datatypes.h`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SafetyMode {
    Normal = 1,
    Reduced = 2,
    ProtectiveStop = 3,
    Recovery = 4,
    SafeguardStop = 5,
    SystemEmergencyStop = 6,
    RobotEmergencyStop = 7,
    Violation = 8,
    Fault = 9,
    ValidateJointId = 10,
    Undefined = 11,
    AutomaticModeSafeguardStop = 12,
    SystemThreePositionEnablingStop = 13,
    TpThreePositionEnablingStop = 14,
}

impl SafetyMode {
    pub const ALL: [SafetyMode; 14] = [
        SafetyMode::Normal,
        SafetyMode::Reduced,
        SafetyMode::ProtectiveStop,
        SafetyMode::Recovery,
        SafetyMode::SafeguardStop,
        SafetyMode::SystemEmergencyStop,
        SafetyMode::RobotEmergencyStop,
        SafetyMode::Violation,
        SafetyMode::Fault,
        SafetyMode::ValidateJointId,
        SafetyMode::Undefined,
        SafetyMode::AutomaticModeSafeguardStop,
        SafetyMode::SystemThreePositionEnablingStop,
        SafetyMode::TpThreePositionEnablingStop,
    ];

    /// The mode of a reported value; an unknown value reads as [`SafetyMode::Undefined`], which
    /// stops like every other mode that is not normal.
    pub fn from_register(value: i32) -> SafetyMode {
        SafetyMode::ALL
            .into_iter()
            .find(|mode| *mode as i32 == value)
            .unwrap_or(SafetyMode::Undefined)
    }

    /// The arm may move: normal, or reduced (slower limits, still under the safety system).
    pub fn allows_motion(self) -> bool {
        matches!(self, SafetyMode::Normal | SafetyMode::Reduced)
    }

    /// A three-position enabling device is not in its enabling position (released, or squeezed
    /// past it): a category 2 stop the device itself ends when it returns to the middle
    /// position (the device, not software, makes the return from over-press no edge).
    pub fn is_three_position_stop(self) -> bool {
        matches!(
            self,
            SafetyMode::SystemThreePositionEnablingStop | SafetyMode::TpThreePositionEnablingStop
        )
    }

    /// An emergency stop (power to the arm is cut).
    pub fn is_emergency_stop(self) -> bool {
        matches!(
            self,
            SafetyMode::SystemEmergencyStop | SafetyMode::RobotEmergencyStop
        )
    }

    /// The dashboard's wording.
    pub fn name(self) -> &'static str {
        match self {
            SafetyMode::Normal => "NORMAL",
            SafetyMode::Reduced => "REDUCED",
            SafetyMode::ProtectiveStop => "PROTECTIVE_STOP",
            SafetyMode::Recovery => "RECOVERY",
            SafetyMode::SafeguardStop => "SAFEGUARD_STOP",
            SafetyMode::SystemEmergencyStop => "SYSTEM_EMERGENCY_STOP",
            SafetyMode::RobotEmergencyStop => "ROBOT_EMERGENCY_STOP",
            SafetyMode::Violation => "VIOLATION",
            SafetyMode::Fault => "FAULT",
            SafetyMode::ValidateJointId => "VALIDATE_JOINT_ID",
            SafetyMode::Undefined => "UNDEFINED_SAFETY_MODE",
            SafetyMode::AutomaticModeSafeguardStop => "AUTOMATIC_MODE_SAFEGUARD_STOP",
            SafetyMode::SystemThreePositionEnablingStop => "SYSTEM_THREE_POSITION_ENABLING_STOP",
            SafetyMode::TpThreePositionEnablingStop => "TP_THREE_POSITION_ENABLING_STOP",
        }
    }
}

/// `robot_mode` values (UR client library `datatypes.h`).
pub const ROBOT_MODE_POWER_OFF: i32 = 3;
pub const ROBOT_MODE_IDLE: i32 = 5;
pub const ROBOT_MODE_RUNNING: i32 = 7;

/// `runtime_state` values (UR client library `data_package.h`).
pub const RUNTIME_STOPPED: u32 = 1;
pub const RUNTIME_PLAYING: u32 = 2;
pub const RUNTIME_PAUSED: u32 = 4;
