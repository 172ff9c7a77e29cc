//! surgmoe-runtime: the one closed loop behind the live server, `surgmoe eval`, the benches and
//! the tests (DESIGN.md §7, `docs/runtime.md`).
//!
//! * [`clock`]: the monotonic [`clock::Stamp`] everything is stamped with.
//! * [`supervisor`]: the pure safety state machine that gates every servo cycle.
//! * [`policy`]: the policy stage (a checkpoint with temporal ensembling and gripper hysteresis,
//!   or the phantom's scripted expert).
//! * [`engine`]: the servo stage (one cycle body for live and headless runs) and the virtual
//!   operator of evaluation.
//! * [`rig`]: what the loop commands; [`phantom`] is the simulated rig, [`ur5e`] the real one
//!   (RTDE, RCM, calibration); [`capture`] is its GStreamer stereo camera, [`replay`] plays a
//!   recorded episode as the camera, [`phantom_camera`] makes the phantom the camera of the
//!   UR5e path (its world following the arm the controller reports).
//! * [`live`]: the same stages on named threads, paced by the monotonic clock.
//! * [`eval`] and [`stats`]: the paper's evaluation protocol, resumable and shardable.
//! * [`generate`]: the phantom's expert demonstrations written as LeRobot v3.0 datasets.

pub mod capture;
pub mod clock;
pub mod engine;
pub mod eval;
pub mod frame;
pub mod generate;
pub mod live;
pub mod phantom;
pub mod phantom_camera;
pub mod policy;
pub mod replay;
pub mod rig;
pub mod stats;
pub mod supervisor;
pub mod ur5e;
