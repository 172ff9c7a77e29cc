//! surgmoe-robot: UR5e kinematics, RCM control and drivers.
//!
//! Kinematics, the RCM solver, limits, the RTDE driver and the controller emulator arrive with the
//! robot issue. The RTDE port and the input-register window that the driver and the emulator agree
//! on are fixed here so both sides are written against one definition.

pub mod calibration;
pub mod driver;
pub mod kinematics;
pub mod rcm;
pub mod registers;
pub mod rtde;
pub mod rtde_arm;
pub mod urscript;
pub mod ursim;

/// TCP port of the UR controller's RTDE interface.
pub const RTDE_PORT: u16 = 30004;

/// First and last general-purpose input registers (int and double) reserved for external
/// controllers such as ours; registers 0–23 belong to fieldbus adapters.
pub const RTDE_REGISTER_RANGE: std::ops::RangeInclusive<u8> = 24..=47;
