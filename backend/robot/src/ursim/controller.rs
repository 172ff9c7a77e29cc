//! The emulated controller: a kinematic UR5e, its registers and safety mode, and the URScript
//! program it was sent, executed by [`crate::urscript_vm`] one 2 ms cycle at a time. Nothing
//! of our servo program is re-implemented here: the register protocol comes from the script.

use std::collections::VecDeque;

use nalgebra::Vector3;

use crate::driver::check_joint_target;
use crate::kinematics::{DhParameters, Joints, MAX_JOINT_SPEED_RAD_S, UR5E};
use crate::registers::{
    self, ProgramState, ROBOT_MODE_POWER_OFF, ROBOT_MODE_RUNNING, RUNTIME_PAUSED, RUNTIME_PLAYING,
    RUNTIME_STOPPED, SafetyMode,
};
use crate::rtde::{DataType, Value as RtdeValue};
use crate::urscript_vm::{self, Called, Program, ScriptHost, Value, VmError};

use super::{UrSimConfig, UrSimError};

/// `joint_mode` of a running joint.
const JOINT_MODE_RUNNING: i32 = 253;
/// Text messages kept for inspection (they are also logged).
const MESSAGES_KEPT: usize = 200;
/// Stop times kept.
const STOPS_KEPT: usize = 1000;

/// Whether the controller runs a program.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Runtime {
    Stopped,
    Playing,
    /// Paused by the safety system (protective stop and the like) or the dashboard; `play`
    /// resumes where it was.
    Paused,
}

/// What `rtde_set_watchdog` does when its input is not updated in time.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum WatchdogAction {
    Ignore,
    Pause,
    Stop,
}

/// An armed `rtde_set_watchdog`.
#[derive(Debug, Clone, PartialEq)]
pub struct RtdeWatchdog {
    pub input: String,
    pub min_frequency_hz: f64,
    pub action: WatchdogAction,
    armed_at_s: f64,
}

/// The emulated controller.
#[derive(Debug, Clone)]
pub struct Controller {
    arm: DhParameters,
    pub time_s: f64,
    pub joints: Joints,
    pub joint_speeds: Joints,
    /// Where the program last sent the arm (`target_q`, `get_target_joint_positions()`).
    pub target_joints: Joints,
    pub robot_mode: i32,
    pub safety_mode: SafetyMode,
    pub input_int: [i32; 48],
    pub input_double: [f64; 48],
    pub output_int: [i32; 48],
    pub output_double: [f64; 48],
    pub gripper_closed: bool,
    /// External load at the tool centre point as `actual_TCP_force` reports it: force (N) and
    /// torque (N m). Tests set it (tissue pulling on the grasper).
    pub tcp_force: [f64; 6],
    pub runtime: Runtime,
    /// The last program received (the dashboard's `play` starts it again after a stop).
    program_text: Option<String>,
    vm: Option<Program>,
    pub watchdog: Option<RtdeWatchdog>,
    /// Controller time of the last RTDE write of each input int and double register.
    input_int_written_s: [f64; 48],
    input_double_written_s: [f64; 48],
    /// Controller time at which the heartbeat register last changed value (an RTDE input).
    pub heartbeat_changed_at_s: f64,
    /// Controller times at which the program issued a stop (`stopj`'s first cycle).
    pub stops_issued_s: VecDeque<f64>,
    /// A `stopj` is decelerating the arm.
    stopping: bool,
    /// The program moved the arm this cycle (servoj).
    moved: bool,
    /// `textmsg` output and the controller's own messages, newest last.
    pub messages: VecDeque<String>,
    /// The runtime error that stopped the last program.
    pub program_error: Option<String>,
    config: UrSimConfig,
}

impl Controller {
    pub fn new(config: UrSimConfig) -> Result<Controller, UrSimError> {
        check_joint_target(&config.initial_joints).map_err(|_| UrSimError::InvalidInitialJoints)?;
        Ok(Controller {
            arm: UR5E,
            time_s: 0.0,
            joints: config.initial_joints,
            joint_speeds: [0.0; 6],
            target_joints: config.initial_joints,
            robot_mode: ROBOT_MODE_RUNNING,
            safety_mode: SafetyMode::Normal,
            input_int: [0; 48],
            input_double: [0.0; 48],
            output_int: [0; 48],
            output_double: [0.0; 48],
            gripper_closed: false,
            tcp_force: [0.0; 6],
            runtime: Runtime::Stopped,
            program_text: None,
            vm: None,
            watchdog: None,
            input_int_written_s: [0.0; 48],
            input_double_written_s: [0.0; 48],
            heartbeat_changed_at_s: 0.0,
            stops_issued_s: VecDeque::new(),
            stopping: false,
            moved: false,
            messages: VecDeque::new(),
            program_error: None,
            config,
        })
    }

    /// Loads and starts a program received on the secondary interface; it replaces a running
    /// one, as on the controller. A program outside the emulator's URScript subset is refused.
    pub fn load_program(&mut self, text: &str) -> Result<(), VmError> {
        let program = Program::load(text)?;
        self.program_text = Some(text.to_owned());
        self.start(program);
        Ok(())
    }

    /// The dashboard's `play`: resumes a paused program, or starts the last one again.
    pub fn play(&mut self) -> bool {
        if self.robot_mode != ROBOT_MODE_RUNNING || !self.safety_mode.allows_motion() {
            return false;
        }
        match (self.runtime, &self.program_text) {
            (Runtime::Paused, _) if self.vm.is_some() => {
                self.runtime = Runtime::Playing;
                true
            }
            (_, Some(text)) => match Program::load(text) {
                Ok(program) => {
                    self.start(program);
                    true
                }
                Err(_) => false,
            },
            (_, None) => false,
        }
    }

    fn start(&mut self, program: Program) {
        self.vm = Some(program);
        self.runtime = Runtime::Playing;
        self.watchdog = None;
        self.stopping = false;
        self.program_error = None;
    }

    /// The dashboard's `stop` (or a runtime error, or a watchdog): the program ends.
    pub fn stop_program(&mut self, why: &str) {
        if self.runtime != Runtime::Stopped {
            self.message(format!("program stopped: {why}"));
        }
        self.runtime = Runtime::Stopped;
        self.vm = None;
        self.watchdog = None;
        self.halt();
    }

    pub fn pause_program(&mut self) {
        if self.runtime == Runtime::Playing {
            self.runtime = Runtime::Paused;
        }
        self.halt();
    }

    /// Our program's state register, while a program is loaded.
    pub fn program_state(&self) -> Option<ProgramState> {
        self.vm.as_ref().and(ProgramState::from_register(
            self.output_int[registers::PROGRAM_STATE],
        ))
    }

    /// The program (or what it stopped with) is loaded, playing or not.
    pub fn program_loaded(&self) -> bool {
        self.program_text.is_some()
    }

    /// Any safety mode the RTDE interface reports, as the safety system would enter it (tests
    /// and drills): the arm stops; an emergency stop ends the program, a three-position
    /// enabling stop (category 2: drives powered) holds the arm while the program runs on, the
    /// others pause it.
    pub fn set_safety_mode(&mut self, mode: SafetyMode) {
        self.safety_mode = mode;
        if !mode.allows_motion() {
            self.halt();
            if mode.is_emergency_stop() {
                self.stop_program("emergency stop");
            } else if !mode.is_three_position_stop() {
                self.pause_program();
            }
        }
    }

    /// The cell's three-position enabling device on the safety inputs: in its enabling
    /// position the safety system is normal; released or squeezed past it, it stops the arm.
    pub fn set_enabling_device(&mut self, enabling: bool) {
        match (enabling, self.safety_mode) {
            (true, SafetyMode::SystemThreePositionEnablingStop) => {
                self.safety_mode = SafetyMode::Normal;
            }
            (false, SafetyMode::Normal | SafetyMode::Reduced) => {
                self.set_safety_mode(SafetyMode::SystemThreePositionEnablingStop);
            }
            _ => {}
        }
    }

    pub fn inject_protective_stop(&mut self) {
        self.set_safety_mode(SafetyMode::ProtectiveStop);
    }

    /// The dashboard's "unlock protective stop": the program stays paused until played.
    pub fn unlock_protective_stop(&mut self) -> bool {
        if self.safety_mode == SafetyMode::ProtectiveStop {
            self.safety_mode = SafetyMode::Normal;
            true
        } else {
            false
        }
    }

    fn halt(&mut self) {
        self.joint_speeds = [0.0; 6];
        self.target_joints = self.joints;
        self.stopping = false;
    }

    fn message(&mut self, text: String) {
        tracing::info!(target: "ursim", "{text}");
        if self.messages.len() == MESSAGES_KEPT {
            self.messages.pop_front();
        }
        self.messages.push_back(text);
    }

    /// One 2 ms controller cycle: the safety system, the RTDE watchdog, then one cycle of the
    /// program.
    pub fn tick(&mut self) {
        self.time_s += self.config.tick_s;
        if self.runtime != Runtime::Playing || self.robot_mode != ROBOT_MODE_RUNNING {
            self.halt();
            return;
        }
        if !self.safety_mode.allows_motion() && !self.safety_mode.is_three_position_stop() {
            let mode = self.safety_mode;
            self.set_safety_mode(mode);
            return;
        }
        if let Some(watchdog) = &self.watchdog {
            let last = self
                .input_written_s(&watchdog.input)
                .unwrap_or(0.0)
                .max(watchdog.armed_at_s);
            if self.time_s - last > 1.0 / watchdog.min_frequency_hz + 1e-9 {
                let (input, action) = (watchdog.input.clone(), watchdog.action);
                let why = format!("RTDE watchdog: {input} not updated in time");
                match action {
                    WatchdogAction::Stop => return self.stop_program(&why),
                    WatchdogAction::Pause => {
                        self.message(why);
                        return self.pause_program();
                    }
                    WatchdogAction::Ignore => {}
                }
            }
        }
        let Some(mut vm) = self.vm.take() else {
            return self.stop_program("no program");
        };
        self.moved = false;
        let result = vm.cycle(self);
        if !self.moved && !self.stopping {
            // Nothing commanded motion this cycle: the arm stands.
            self.joint_speeds = [0.0; 6];
        }
        match result {
            Err(error) => {
                self.program_error = Some(error.to_string());
                self.stop_program(&error.to_string());
            }
            Ok(()) if vm.finished() => self.stop_program("the program ended"),
            Ok(()) => {
                if self.runtime == Runtime::Playing || self.runtime == Runtime::Paused {
                    self.vm = Some(vm);
                }
            }
        }
    }

    fn input_written_s(&self, name: &str) -> Option<f64> {
        register_index(name, "input_int_register_")
            .map(|i| self.input_int_written_s[i])
            .or_else(|| {
                register_index(name, "input_double_register_")
                    .map(|i| self.input_double_written_s[i])
            })
    }

    /// TCP pose as RTDE reports it: position and rotation vector, base frame (TCP = flange).
    pub fn tcp_pose(&self) -> [f64; 6] {
        let flange = self.arm.forward(&self.joints);
        let p = flange.translation.vector;
        let r = flange.rotation.scaled_axis();
        [p.x, p.y, p.z, r.x, r.y, r.z]
    }

    fn tcp_speed(&self) -> [f64; 6] {
        let twist = self.arm.jacobian(&self.joints, &nalgebra::Point3::origin())
            * nalgebra::Vector6::from_column_slice(&self.joint_speeds);
        std::array::from_fn(|i| twist[i])
    }

    /// The flange position of the emulated arm, base frame.
    pub fn flange_position(&self) -> Vector3<f64> {
        self.arm.forward(&self.joints).translation.vector
    }

    /// The value of an output field, or `None` for a field this controller does not know.
    pub fn output(&self, name: &str) -> Option<RtdeValue> {
        if let Some(value) = register_field(name, "output_int_register_", &self.output_int)
            .or_else(|| register_field(name, "input_int_register_", &self.input_int))
        {
            return Some(RtdeValue::Int32(value));
        }
        if let Some(value) = register_field(name, "output_double_register_", &self.output_double)
            .or_else(|| register_field(name, "input_double_register_", &self.input_double))
        {
            return Some(RtdeValue::Double(value));
        }
        let power_on = self.robot_mode != ROBOT_MODE_POWER_OFF;
        let status_bits = u32::from(power_on) | (u32::from(self.runtime == Runtime::Playing) << 1);
        Some(match name {
            "timestamp" => RtdeValue::Double(self.time_s),
            "actual_q" => RtdeValue::Vector6d(self.joints),
            "target_q" => RtdeValue::Vector6d(self.target_joints),
            "actual_qd" | "target_qd" => RtdeValue::Vector6d(self.joint_speeds),
            "target_qdd" | "actual_current" | "target_current" => RtdeValue::Vector6d([0.0; 6]),
            "actual_TCP_force" => RtdeValue::Vector6d(self.tcp_force),
            "actual_TCP_pose" | "target_TCP_pose" => RtdeValue::Vector6d(self.tcp_pose()),
            "actual_TCP_speed" | "target_TCP_speed" => RtdeValue::Vector6d(self.tcp_speed()),
            "tcp_offset" => RtdeValue::Vector6d([0.0; 6]),
            "joint_temperatures" => RtdeValue::Vector6d([30.0; 6]),
            "robot_mode" => RtdeValue::Int32(self.robot_mode),
            "safety_mode" | "safety_status" => RtdeValue::Int32(self.safety_mode as i32),
            "joint_mode" => RtdeValue::Vector6Int32([JOINT_MODE_RUNNING; 6]),
            "runtime_state" => RtdeValue::Uint32(match self.runtime {
                Runtime::Stopped => RUNTIME_STOPPED,
                Runtime::Playing => RUNTIME_PLAYING,
                Runtime::Paused => RUNTIME_PAUSED,
            }),
            "robot_status_bits" => RtdeValue::Uint32(status_bits),
            "safety_status_bits" => RtdeValue::Uint32(safety_status_bits(self.safety_mode)),
            "speed_scaling" | "target_speed_fraction" => RtdeValue::Double(1.0),
            "actual_execution_time" => RtdeValue::Double(0.1),
            "actual_digital_input_bits" => RtdeValue::Uint64(0),
            "actual_digital_output_bits" => RtdeValue::Uint64(u64::from(self.gripper_closed)),
            "actual_tool_accelerometer" => RtdeValue::Vector3d([0.0, 0.0, -9.81]),
            _ => return None,
        })
    }

    /// The type of an input field a client may write, or `None` if there is no such input.
    pub fn input_type(name: &str) -> Option<DataType> {
        if register_index(name, "input_int_register_").is_some() {
            Some(DataType::Int32)
        } else if register_index(name, "input_double_register_").is_some() {
            Some(DataType::Double)
        } else {
            match name {
                "speed_slider_mask" => Some(DataType::Uint32),
                "speed_slider_fraction" => Some(DataType::Double),
                _ => None,
            }
        }
    }

    /// An RTDE input package wrote `name`.
    pub fn write_input(&mut self, name: &str, value: RtdeValue) {
        match value {
            RtdeValue::Int32(v) => {
                if let Some(i) = register_index(name, "input_int_register_") {
                    if i == registers::HEARTBEAT && self.input_int[i] != v {
                        self.heartbeat_changed_at_s = self.time_s;
                    }
                    self.input_int[i] = v;
                    self.input_int_written_s[i] = self.time_s;
                }
            }
            RtdeValue::Double(v) => {
                if let Some(i) = register_index(name, "input_double_register_") {
                    self.input_double[i] = v;
                    self.input_double_written_s[i] = self.time_s;
                }
            }
            _ => {} // the speed slider is accepted and has no effect on the emulated arm
        }
    }

    fn servoj(&mut self, args: &[Value]) -> Result<Called, String> {
        let q = args
            .first()
            .and_then(Value::as_vector)
            .filter(|q| q.len() == 6)
            .ok_or("servoj needs a list of 6 joint positions")?;
        let q: Joints = std::array::from_fn(|i| q[i]);
        check_joint_target(&q).map_err(|e| format!("servoj: {e}"))?;
        let time_s = number(args, 3, "servoj t")?;
        let lookahead = number(args, 4, "servoj lookahead_time")?;
        let gain = number(args, 5, "servoj gain")?;
        if !(time_s > 0.0 && (0.03..=0.2).contains(&lookahead) && (100.0..=2000.0).contains(&gain))
        {
            return Err(format!(
                "servoj: t {time_s}, lookahead_time {lookahead} or gain {gain} out of range"
            ));
        }
        if self.safety_mode.is_three_position_stop() {
            // The safety system holds the arm; the program runs on and its targets are ignored.
            self.halt();
            return Ok(Called::EndOfCycle(Value::None));
        }
        let dt = self.config.tick_s;
        let max_step = MAX_JOINT_SPEED_RAD_S * dt * (1.0 + 1e-9);
        if let Some(joint) = (0..6).find(|&i| (q[i] - self.joints[i]).abs() > max_step) {
            // Faster than the hardware allows: the safety system's joint speed limit.
            self.message(format!("C153: joint {joint} speed limit exceeded"));
            self.set_safety_mode(SafetyMode::ProtectiveStop);
            return Ok(Called::EndOfCycle(Value::None));
        }
        self.joint_speeds = std::array::from_fn(|i| (q[i] - self.joints[i]) / dt);
        self.joints = q;
        self.target_joints = q;
        self.moved = true;
        self.stopping = false;
        Ok(Called::EndOfCycle(Value::None))
    }

    /// `stopj(a)`: decelerates every joint at `a` rad/s² until it stands, one cycle per call.
    fn stopj(&mut self, args: &[Value]) -> Result<Called, String> {
        let deceleration = number(args, 0, "stopj a")?;
        if !(deceleration.is_finite() && deceleration > 0.0) {
            return Err(format!(
                "stopj: deceleration {deceleration} must be positive"
            ));
        }
        if !self.stopping {
            if self.stops_issued_s.len() == STOPS_KEPT {
                self.stops_issued_s.pop_front();
            }
            self.stops_issued_s.push_back(self.time_s);
            self.stopping = true;
        }
        let dt = self.config.tick_s;
        let slower = deceleration * dt;
        for i in 0..6 {
            let v = self.joint_speeds[i];
            let next = v - v.signum() * slower.min(v.abs());
            self.joints[i] += 0.5 * (v + next) * dt;
            self.joint_speeds[i] = next;
        }
        self.target_joints = self.joints;
        if self.joint_speeds.iter().all(|v| *v == 0.0) {
            self.stopping = false;
            Ok(Called::EndOfCycle(Value::None))
        } else {
            Ok(Called::Blocked)
        }
    }

    fn set_watchdog(&mut self, args: &[Value]) -> Result<Called, String> {
        let input = match args.first() {
            Some(urscript_vm::Value::Str(name)) if self.input_written_s(name).is_some() => {
                name.clone()
            }
            other => return Err(format!("rtde_set_watchdog: {other:?} is not an RTDE input")),
        };
        let min_frequency_hz = number(args, 1, "rtde_set_watchdog min_frequency")?;
        if !(min_frequency_hz.is_finite() && min_frequency_hz > 0.0) {
            return Err("rtde_set_watchdog: the frequency must be positive".into());
        }
        let action = match args.get(2) {
            Some(urscript_vm::Value::Str(a)) if a == "ignore" => WatchdogAction::Ignore,
            Some(urscript_vm::Value::Str(a)) if a == "pause" => WatchdogAction::Pause,
            Some(urscript_vm::Value::Str(a)) if a == "stop" => WatchdogAction::Stop,
            other => return Err(format!("rtde_set_watchdog: unknown action {other:?}")),
        };
        self.watchdog = Some(RtdeWatchdog {
            input,
            min_frequency_hz,
            action,
            armed_at_s: self.time_s,
        });
        Ok(Called::Value(Value::None))
    }
}

impl ScriptHost for Controller {
    fn call(&mut self, name: &str, args: &[Value]) -> Result<Called, String> {
        let register = |args: &[Value]| -> Result<usize, String> {
            args.first()
                .and_then(Value::as_i64)
                .and_then(|i| usize::try_from(i).ok())
                .filter(|i| *i < 48)
                .ok_or_else(|| format!("{name}: register index {:?} out of 0..48", args.first()))
        };
        Ok(match name {
            "read_input_integer_register" => {
                Called::Value(Value::Int(i64::from(self.input_int[register(args)?])))
            }
            "read_input_float_register" => {
                Called::Value(Value::Float(self.input_double[register(args)?]))
            }
            "write_output_integer_register" => {
                let i = register(args)?;
                let v = args
                    .get(1)
                    .and_then(Value::as_i64)
                    .and_then(|v| i32::try_from(v).ok())
                    .ok_or("write_output_integer_register needs a 32-bit integer")?;
                self.output_int[i] = v;
                Called::Value(Value::None)
            }
            "write_output_float_register" => {
                let i = register(args)?;
                self.output_double[i] = number(args, 1, "write_output_float_register value")?;
                Called::Value(Value::None)
            }
            "set_tool_digital_out" => {
                let closed = match args.get(1) {
                    Some(Value::Bool(b)) => *b,
                    other => return Err(format!("set_tool_digital_out: {other:?} is not a bool")),
                };
                if register(args)? == 0 {
                    self.gripper_closed = closed;
                }
                Called::Value(Value::None)
            }
            "get_target_joint_positions" => Called::Value(joint_list(&self.target_joints)),
            "get_actual_joint_positions" => Called::Value(joint_list(&self.joints)),
            "servoj" => self.servoj(args)?,
            "stopj" => self.stopj(args)?,
            "sync" => Called::EndOfCycle(Value::None),
            "rtde_set_watchdog" => self.set_watchdog(args)?,
            "textmsg" => {
                let text: Vec<String> = args
                    .iter()
                    .map(|a| match a {
                        Value::Str(s) => s.clone(),
                        other => format!("{other:?}"),
                    })
                    .collect();
                self.message(text.join(""));
                Called::Value(Value::None)
            }
            other => return Err(format!("`{other}()` is not a controller function")),
        })
    }
}

fn joint_list(q: &Joints) -> Value {
    Value::List(q.iter().map(|v| Value::Float(*v)).collect())
}

fn number(args: &[Value], at: usize, what: &str) -> Result<f64, String> {
    args.get(at)
        .and_then(Value::as_f64)
        .ok_or_else(|| format!("{what} must be a number"))
}

/// `safety_status_bits`: b0 normal … b9 fault in mode order, b7 any emergency stop, b10
/// stopped by the safety system.
fn safety_status_bits(mode: SafetyMode) -> u32 {
    let value = mode as u32;
    let mut bits = if (1..=9).contains(&value) {
        1 << (value - 1)
    } else {
        0
    };
    if mode.is_emergency_stop() {
        bits |= 1 << 7;
    }
    if !mode.allows_motion() {
        bits |= 1 << 10;
    }
    bits
}

pub(super) fn register_index(name: &str, prefix: &str) -> Option<usize> {
    name.strip_prefix(prefix)?
        .parse::<usize>()
        .ok()
        .filter(|i| *i < 48)
}

fn register_field<T: Copy>(name: &str, prefix: &str, registers: &[T; 48]) -> Option<T> {
    register_index(name, prefix).map(|i| registers[i])
}
