//! The UR5e rig: a stereo camera, the RTDE driver and the RCM controller, with the set-up's
//! calibration.
//!
//! A move is one RCM step from the last commanded tip (every limit of `RcmController`), streamed
//! as a joint target with the gripper command; a hold is the driver's stop (the arm holds where it
//! is; the gripper keeps its state). The camera runs on its own thread in live mode
//! ([`Rig::take_camera`]); the servo cycle only streams joint targets.
//!
//! The calibration directory holds what `surgmoe calibrate` prints: `trocar.json` (the trocar
//! point) and `hand_eye.json` (the endoscope's pose in the base frame); `setup.json` optionally
//! sets the tool length, the port axis and the camera-frame workspace.

use std::path::Path;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use nalgebra::{Isometry3, Point3, Quaternion, Translation3, Unit, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};
use surgmoe_robot::driver::ArmDriver;
use surgmoe_robot::kinematics::UR5E;
use surgmoe_robot::rcm::{Aabb, CameraFrame, GrasperTool, RcmController, RcmLimits, RcmSetup};
use surgmoe_robot::registers::SafetyMode;
use surgmoe_robot::rtde_arm::RtdeArm;
use surgmoe_shared::message::RobotMode;

use crate::clock::Stamp;
use crate::frame::Frame;
use crate::rig::{Camera, Rig, RigError, RigRefusal, RigStatus, ServoOrder, ServoReport};

/// The e-Series servo period over RTDE (500 Hz).
pub const RTDE_PERIOD: Duration = Duration::from_millis(2);

#[derive(Debug, Clone, Deserialize)]
struct TrocarFile {
    point: [f64; 3],
}

#[derive(Debug, Clone, Deserialize)]
struct HandEyeFile {
    translation: [f64; 3],
    rotation_xyzw: [f64; 4],
}

/// Optional `setup.json`.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SetupFile {
    #[serde(default = "default_tool_length")]
    pub tool_length_m: f64,
    /// Port axis into the patient, base frame; the shaft's direction at start-up when absent.
    #[serde(default)]
    pub port_axis: Option<[f64; 3]>,
    /// Where the tip may go, camera frame, m.
    #[serde(default)]
    pub workspace_camera_min: Option<[f64; 3]>,
    #[serde(default)]
    pub workspace_camera_max: Option<[f64; 3]>,
}

fn default_tool_length() -> f64 {
    0.35
}

/// Tool lengths a laparoscopic grasper on this flange can have, m: a typo (35 for 0.35, or
/// millimetres) would put the computed tip, and every RCM limit with it, somewhere else.
pub const TOOL_LENGTH_RANGE_M: std::ops::RangeInclusive<f64> = 0.1..=0.6;

/// The set-up calibration of a UR5e rig.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Calibration {
    pub trocar_base: Point3<f64>,
    pub base_from_camera: Isometry3<f64>,
    pub tool_length_m: f64,
    pub port_axis: Option<Unit<Vector3<f64>>>,
    pub workspace_camera: Aabb,
}

fn read_json<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T, RigError> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| RigError::Calibration(format!("cannot read {}: {e}", path.display())))?;
    serde_json::from_str(&text)
        .map_err(|e| RigError::Calibration(format!("{} is not valid: {e}", path.display())))
}

impl Calibration {
    /// Reads `DIR/trocar.json`, `DIR/hand_eye.json` and the optional `DIR/setup.json`.
    pub fn load(dir: &Path) -> Result<Calibration, RigError> {
        let trocar: TrocarFile = read_json(&dir.join("trocar.json"))?;
        let hand_eye: HandEyeFile = read_json(&dir.join("hand_eye.json"))?;
        let setup_path = dir.join("setup.json");
        let setup: SetupFile = if setup_path.exists() {
            read_json(&setup_path)?
        } else {
            SetupFile {
                tool_length_m: default_tool_length(),
                port_axis: None,
                workspace_camera_min: None,
                workspace_camera_max: None,
            }
        };
        let finite = |v: &[f64]| v.iter().all(|x| x.is_finite());
        if !finite(&trocar.point)
            || !finite(&hand_eye.translation)
            || !finite(&hand_eye.rotation_xyzw)
        {
            return Err(RigError::Calibration(format!(
                "{} holds a non-finite value",
                dir.display()
            )));
        }
        if !TOOL_LENGTH_RANGE_M.contains(&setup.tool_length_m) {
            return Err(RigError::Calibration(format!(
                "setup.json tool_length_m {} m is outside {:.1}..={:.1} m",
                setup.tool_length_m,
                TOOL_LENGTH_RANGE_M.start(),
                TOOL_LENGTH_RANGE_M.end()
            )));
        }
        let [x, y, z, w] = hand_eye.rotation_xyzw;
        let q = Quaternion::new(w, x, y, z);
        if (q.norm() - 1.0).abs() > 1e-3 {
            return Err(RigError::Calibration(format!(
                "hand_eye.json rotation_xyzw has norm {:.4}, not a unit quaternion",
                q.norm()
            )));
        }
        let port_axis =
            match setup.port_axis {
                Some(a) => Some(Unit::try_new(Vector3::from(a), 1e-9).ok_or_else(|| {
                    RigError::Calibration("setup.json port_axis is zero".to_owned())
                })?),
                None => None,
            };
        let reference = RcmSetup::reference().limits.workspace_camera;
        Ok(Calibration {
            trocar_base: Point3::from(trocar.point),
            base_from_camera: Isometry3::from_parts(
                Translation3::from(Vector3::from(hand_eye.translation)),
                UnitQuaternion::from_quaternion(q),
            ),
            tool_length_m: setup.tool_length_m,
            port_axis,
            workspace_camera: Aabb {
                min: setup
                    .workspace_camera_min
                    .map_or(reference.min, Vector3::from),
                max: setup
                    .workspace_camera_max
                    .map_or(reference.max, Vector3::from),
            },
        })
    }

    /// The calibration of the reference set-up (`RcmSetup::reference`): what `surgmoe ursim`
    /// emulates, for benches and demos without a robot.
    pub fn reference() -> Calibration {
        let setup = RcmSetup::reference();
        Calibration {
            trocar_base: setup.trocar_base,
            base_from_camera: setup.camera.base_from_camera,
            tool_length_m: 0.35,
            port_axis: Some(setup.limits.port_axis),
            workspace_camera: setup.limits.workspace_camera,
        }
    }

    /// The RCM set-up for the arm at `joints` (the port axis defaults to the current shaft).
    pub fn setup(&self, joints: &[f64; 6]) -> RcmSetup {
        let tool = GrasperTool::straight(self.tool_length_m);
        let shaft = tool.tip_pose(&UR5E.forward(joints)).rotation * Vector3::z_axis();
        RcmSetup {
            arm: UR5E,
            tool,
            trocar_base: self.trocar_base,
            camera: CameraFrame {
                base_from_camera: self.base_from_camera,
            },
            limits: RcmLimits::new(self.port_axis.unwrap_or(shaft), self.workspace_camera),
        }
    }
}

/// The UR5e as a rig.
#[derive(Debug)]
pub struct Ur5eRig {
    arm: RtdeArm,
    /// The runtime the driver's task runs on (the acknowledge awaits it).
    tokio: tokio::runtime::Handle,
    controller: RcmController,
    camera: Option<Box<dyn Camera>>,
    gripper_closed: bool,
    /// The cell has a three-position enabling device on the controller's safety inputs: its
    /// stop is the deadman. Without one, such a stop is a protective stop like any other.
    enabling_device: bool,
    /// The force the controller reported at the roll-out's start (the instrument's weight, the
    /// sensor's offset), taken off every reading of the roll-out, N.
    force_tare_n: [f64; 3],
    /// Tells a camera that makes a display view whether people want it.
    display_wanted: Option<Arc<AtomicBool>>,
}

/// The largest force a tare at the roll-out's start may take off, N: more than this before
/// anything is grasped is a pull already on the tissue, or a sensor to fix, not an offset.
pub const MAX_FORCE_TARE_N: f64 = 1.5;

impl Ur5eRig {
    /// Builds the rig on a connected, started driver: the RCM controller locks the IK branch of
    /// the arm's current joints, which must already put the shaft through the trocar.
    pub fn new(
        arm: RtdeArm,
        tokio: tokio::runtime::Handle,
        calibration: &Calibration,
        camera: Box<dyn Camera>,
    ) -> Result<Ur5eRig, RigError> {
        let state = arm.state();
        let setup = calibration.setup(&state.joints);
        let controller = RcmController::new(setup, &state.joints)
            .map_err(|e| RigError::Calibration(format!("the arm's start pose: {e}")))?;
        Ok(Ur5eRig {
            gripper_closed: state.gripper_closed,
            arm,
            tokio,
            controller,
            camera: Some(camera),
            enabling_device: false,
            force_tare_n: [0.0; 3],
            display_wanted: None,
        })
    }

    /// The camera makes a display view for people while `flag` is set: the rig sets it from
    /// [`Rig::want_display`].
    #[must_use]
    pub fn with_display_flag(mut self, flag: Arc<AtomicBool>) -> Ur5eRig {
        self.display_wanted = Some(flag);
        self
    }

    /// The cell has a three-position enabling device on the controller's safety inputs: it is
    /// the deadman, read every RTDE cycle.
    #[must_use]
    pub fn with_enabling_device(mut self) -> Ur5eRig {
        self.enabling_device = true;
        self
    }

    pub fn arm(&self) -> &RtdeArm {
        &self.arm
    }
}

impl Rig for Ur5eRig {
    fn servo_period(&self) -> Duration {
        RTDE_PERIOD
    }

    fn status(&self) -> RigStatus {
        let rtde = self.arm.rtde_state();
        let state = rtde.arm;
        let setup = self.controller.setup();
        let tip = setup.tool.tip_pose(&state.flange_base);
        let tip_camera = setup
            .camera
            .point_to_camera(&Point3::from(tip.translation.vector));
        let q = setup.camera.base_from_camera.rotation.inverse() * tip.rotation;
        let enabling_stop = SafetyMode::from_register(rtde.safety_mode).is_three_position_stop();
        let force = Vector3::from_row_slice(&rtde.tcp_force[..3])
            - Vector3::from_row_slice(&self.force_tare_n);
        RigStatus {
            // Without an enabling device in the cell's design, its stop is a protective stop.
            mode: if enabling_stop && !self.enabling_device {
                RobotMode::ProtectiveStop
            } else {
                state.mode
            },
            joints: state.joints,
            tip_camera_m: tip_camera.coords.into(),
            tip_orientation_xyzw: [q.i, q.j, q.k, q.w],
            gripper_closed: state.gripper_closed,
            holding: state.gripper_closed,
            rcm_error_m: setup.rcm_error_m(&state.joints),
            // The magnitude of the TCP force the controller reports (the tissue's pull), less
            // the roll-out's tare.
            tool_force_n: Some(force.norm()),
            enabling_device: self.enabling_device.then_some(!enabling_stop),
        }
    }

    fn servo(&mut self, order: ServoOrder) -> ServoReport {
        match order {
            ServoOrder::Hold => {
                self.arm.stop();
                ServoReport::default()
            }
            ServoOrder::Move {
                delta_camera_m,
                close,
            } => {
                let joints = self.arm.state().joints;
                let command = match self.controller.step_camera_delta(
                    &Vector3::from(delta_camera_m),
                    0.0,
                    &joints,
                    RTDE_PERIOD.as_secs_f64(),
                ) {
                    Ok(c) => c,
                    Err(error) => {
                        self.arm.stop();
                        return ServoReport {
                            refused: Some(RigRefusal::Controller(error)),
                        };
                    }
                };
                if let Err(error) = self.arm.servo(&command.joints) {
                    self.arm.stop();
                    return ServoReport {
                        refused: Some(RigRefusal::Arm(error)),
                    };
                }
                if close != self.gripper_closed {
                    if let Err(error) = self.arm.set_gripper(close) {
                        return ServoReport {
                            refused: Some(RigRefusal::Arm(error)),
                        };
                    }
                    self.gripper_closed = close;
                }
                ServoReport::default()
            }
        }
    }

    fn hold_now(&mut self) {
        self.arm.stop();
    }

    fn want_display(&mut self, wanted: bool) {
        if let Some(flag) = &self.display_wanted {
            flag.store(wanted, Ordering::Release);
        }
    }

    fn has_enabling_device(&self) -> bool {
        self.enabling_device
    }

    /// The roll-out starts: the force sensor is tared where it reads (the arm holds, nothing is
    /// grasped yet), up to [`MAX_FORCE_TARE_N`].
    fn start_rollout(&mut self) -> Result<(), RigError> {
        let rtde = self.arm.rtde_state();
        if rtde.arm.gripper_closed {
            // A tare with tissue in the jaws would zero a pull that is already there.
            return Err(RigError::Arm(
                "the gripper is closed: open it (release any tissue) before a roll-out starts, so the force can be tared".to_owned(),
            ));
        }
        let reading = rtde.tcp_force;
        let force = Vector3::from_row_slice(&reading[..3]);
        // Written so that a NaN reading refuses too.
        if !matches!(
            force.norm().partial_cmp(&MAX_FORCE_TARE_N),
            Some(std::cmp::Ordering::Less | std::cmp::Ordering::Equal)
        ) {
            return Err(RigError::Arm(format!(
                "the tool force reads {:.2} N before the roll-out; a tare takes off at most {MAX_FORCE_TARE_N} N (is something already pulling?)",
                force.norm()
            )));
        }
        self.force_tare_n = [force.x, force.y, force.z];
        Ok(())
    }

    fn acknowledge_fault(&mut self) -> Result<(), RigError> {
        if self.arm.fault().is_none() {
            return Ok(());
        }
        self.tokio
            .block_on(self.arm.acknowledge_fault())
            .map_err(|e| RigError::Arm(e.to_string()))?;
        // A stop may have ended away from the last command: start the RCM controller afresh
        // from where the arm is (its shaft must still pass through the trocar).
        let state = self.arm.state();
        self.controller = RcmController::new(*self.controller.setup(), &state.joints)
            .map_err(|e| RigError::Calibration(format!("after the acknowledge: {e}")))?;
        self.gripper_closed = state.gripper_closed;
        Ok(())
    }

    fn capture(&mut self, index: u64, at: Stamp) -> Result<Option<Frame>, RigError> {
        // Headless use: poll the camera in the loop (live mode takes it to its own thread).
        match &mut self.camera {
            Some(camera) => {
                let now = move || at;
                camera
                    .next_frame(Duration::ZERO, &now)
                    .map(|f| f.map(|frame| Frame { index, ..frame }))
            }
            None => Ok(None),
        }
    }

    fn take_camera(&mut self) -> Option<Box<dyn Camera>> {
        self.camera.take()
    }

    fn shutdown(&mut self) {
        self.arm.stop();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write_calibration(dir: &Path, setup: Option<&str>) {
        std::fs::write(dir.join("trocar.json"), r#"{"point": [-0.4, -0.1, 0.2]}"#).unwrap();
        std::fs::write(
            dir.join("hand_eye.json"),
            r#"{"translation": [-0.3, -0.2, 0.5], "rotation_xyzw": [1.0, 0.0, 0.0, 0.0]}"#,
        )
        .unwrap();
        if let Some(setup) = setup {
            std::fs::write(dir.join("setup.json"), setup).unwrap();
        }
    }

    #[test]
    fn a_tool_length_outside_the_graspers_range_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        write_calibration(dir.path(), None);
        assert_eq!(
            Calibration::load(dir.path()).unwrap().tool_length_m,
            default_tool_length()
        );
        for (length, ok) in [
            (0.35, true),
            (0.6, true),
            (35.0, false),
            (0.0, false),
            (-0.3, false),
        ] {
            write_calibration(
                dir.path(),
                Some(&format!(r#"{{"tool_length_m": {length}}}"#)),
            );
            let loaded = Calibration::load(dir.path());
            assert_eq!(loaded.is_ok(), ok, "{length}: {loaded:?}");
            if let Err(error) = loaded {
                assert!(error.to_string().contains("tool_length_m"), "{error}");
            }
        }
    }
}
