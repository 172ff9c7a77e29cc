//! surgmoe-robot: UR5e kinematics, RCM control and drivers.
//!
//! UR5e kinematics with fixed-size IK (`kinematics`), the RCM controller and its limits (`rcm`),
//! set-up calibration (`calibration`), the driver interface with the in-process arm (`driver`),
//! the RTDE protocol and driver (`rtde`, `rtde_arm`, `registers`, `urscript`) and the UR controller
//! emulator (`ursim`). The RTDE port and the input-register window that the driver and the emulator
//! agree on are fixed here so both sides are written against one definition.

pub mod calibration;
pub mod driver;
pub mod kinematics;
pub mod rcm;
pub mod registers;
pub mod rtde;
pub mod rtde_arm;
pub mod urscript;
pub mod urscript_vm;
pub mod ursim;

/// TCP port of the UR controller's RTDE interface.
pub const RTDE_PORT: u16 = 30004;

/// First and last general-purpose input registers (int and double) reserved for external
/// controllers such as ours; registers 0–23 belong to fieldbus adapters.
pub const RTDE_REGISTER_RANGE: std::ops::RangeInclusive<u8> = 24..=47;
