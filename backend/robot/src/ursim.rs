//! `surgmoe ursim`: a UR e-Series controller stand-in on real sockets, so the RTDE driver and
//! independent clients (ur_rtde) are tested end to end without a robot.
//!
//! It runs a kinematic UR5e at 500 Hz that executes the register protocol of our URScript servo
//! program ([`crate::registers`]): joint targets from input doubles 24–29, a heartbeat in input
//! int 24 watched by a watchdog, a per-cycle joint step clamp, rejection of non-finite or
//! out-of-limit targets, and injectable protective stops that never clear by themselves.
//! The RTDE server speaks protocol v2 (V, v, O, I, S, P, U, M) with NOT_FOUND for unknown
//! fields, IN_USE for a second writer of an input, and outputs at each recipe's frequency.

use std::collections::HashMap;
use std::f64::consts::FRAC_PI_2;
use std::net::SocketAddr;
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::Duration;

use nalgebra::Vector3;
use tokio::io::{AsyncReadExt as _, AsyncWriteExt as _};
use tokio::net::{TcpListener, TcpStream};
use tokio::task::JoinHandle;

use crate::kinematics::{DhParameters, ELBOW_LIMIT, JOINT_LIMIT, Joints, UR5E};
use crate::registers::{self, Command, ProgramState};
use crate::rtde::{self, DataType, Recipe, Reply, Request, RtdeError, Value};

/// The controller version the emulator reports: an e-Series (major 5), so clients allow 500 Hz.
pub const CONTROLLER_VERSION: (u32, u32, u32, u32) = (5, 21, 0, 0);
/// Highest output frequency of an e-Series controller.
pub const MAX_FREQUENCY_HZ: f64 = 500.0;

/// `robot_mode` values (UR client library `datatypes.h`).
pub const ROBOT_MODE_POWER_OFF: i32 = 3;
pub const ROBOT_MODE_IDLE: i32 = 5;
pub const ROBOT_MODE_RUNNING: i32 = 7;
/// `safety_mode` values.
pub const SAFETY_MODE_NORMAL: i32 = 1;
pub const SAFETY_MODE_PROTECTIVE_STOP: i32 = 3;
/// `runtime_state`: program playing / stopped.
pub const RUNTIME_PLAYING: u32 = 2;
pub const RUNTIME_STOPPED: u32 = 1;
/// Largest program the secondary interface accepts.
const MAX_PROGRAM_BYTES: usize = 1 << 20;
/// `joint_mode` of a running joint.
const JOINT_MODE_RUNNING: i32 = 253;

/// What the emulator is started with.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct UrSimConfig {
    pub rtde_bind: SocketAddr,
    /// Secondary interface, where the driver sends our URScript program.
    pub secondary_bind: SocketAddr,
    /// Dashboard server (power, brakes, play/stop, modes, unlocking protective stops).
    pub dashboard_bind: SocketAddr,
    pub initial_joints: Joints,
    /// Servo cycle of the emulated controller.
    pub tick_s: f64,
    /// Heartbeat stall after which the program stops the arm.
    pub watchdog_s: f64,
    /// Largest joint change per cycle the program allows (its clamp), radians.
    pub max_joint_step_rad: f64,
}

impl Default for UrSimConfig {
    fn default() -> Self {
        UrSimConfig {
            rtde_bind: SocketAddr::from(([127, 0, 0, 1], 30004)),
            secondary_bind: SocketAddr::from(([127, 0, 0, 1], 30002)),
            dashboard_bind: SocketAddr::from(([127, 0, 0, 1], 29999)),
            initial_joints: [0.0, -FRAC_PI_2, FRAC_PI_2, -FRAC_PI_2, -FRAC_PI_2, 0.0],
            tick_s: 0.002,
            watchdog_s: 0.02,
            max_joint_step_rad: std::f64::consts::PI * 0.002,
        }
    }
}

/// Why the emulator could not start.
#[derive(Debug, thiserror::Error)]
pub enum UrSimError {
    #[error("cannot bind the port {addr}")]
    Bind {
        addr: SocketAddr,
        #[source]
        source: std::io::Error,
    },
    #[error("initial joints are not finite or outside the limits")]
    InvalidInitialJoints,
}

/// The emulated controller: arm state, registers and the running program.
#[derive(Debug, Clone)]
pub struct Controller {
    arm: DhParameters,
    pub time_s: f64,
    pub joints: Joints,
    pub joint_speeds: Joints,
    pub robot_mode: i32,
    pub safety_mode: i32,
    pub input_int: [i32; 48],
    pub input_double: [f64; 48],
    pub output_int: [i32; 48],
    pub output_double: [f64; 48],
    pub gripper_closed: bool,
    /// External load at the tool centre point as `actual_TCP_force` reports it: force (N) and
    /// torque (N m). Tests set it (tissue pulling on the grasper).
    pub tcp_force: [f64; 6],
    pub program: ProgramState,
    /// Our URScript program has been received (and can be played again after a stop).
    pub program_loaded: bool,
    /// Our program runs.
    pub program_running: bool,
    /// Heartbeat stall at the moment the last watchdog stop tripped, seconds.
    pub watchdog_tripped_after_s: Option<f64>,
    last_heartbeat: i32,
    heartbeat_changed_at_s: f64,
    config: UrSimConfig,
}

impl Controller {
    pub fn new(config: UrSimConfig) -> Result<Controller, UrSimError> {
        if !within_limits(&config.initial_joints) {
            return Err(UrSimError::InvalidInitialJoints);
        }
        Ok(Controller {
            arm: UR5E,
            time_s: 0.0,
            joints: config.initial_joints,
            joint_speeds: [0.0; 6],
            robot_mode: ROBOT_MODE_RUNNING,
            safety_mode: SAFETY_MODE_NORMAL,
            input_int: [0; 48],
            input_double: [0.0; 48],
            output_int: [0; 48],
            output_double: [0.0; 48],
            gripper_closed: false,
            tcp_force: [0.0; 6],
            program: ProgramState::Holding,
            program_loaded: false,
            program_running: false,
            watchdog_tripped_after_s: None,
            last_heartbeat: 0,
            heartbeat_changed_at_s: 0.0,
            config,
        })
    }

    /// Starts our program (it arrived on the secondary interface): it holds until commanded.
    pub fn start_program(&mut self) {
        self.program_loaded = true;
        self.program_running = true;
        self.program = ProgramState::Holding;
        self.last_heartbeat = self.input_int[registers::HEARTBEAT];
        self.heartbeat_changed_at_s = self.time_s;
    }

    /// One servo cycle of the program.
    pub fn tick(&mut self) {
        let dt = self.config.tick_s;
        self.time_s += dt;
        if !self.program_running || self.robot_mode != ROBOT_MODE_RUNNING {
            // No program, or no power / brakes: the arm holds and no register is served.
            self.joint_speeds = [0.0; 6];
            return;
        }
        let heartbeat = self.input_int[registers::HEARTBEAT];
        if heartbeat != self.last_heartbeat {
            self.last_heartbeat = heartbeat;
            self.heartbeat_changed_at_s = self.time_s;
        }
        let command = self.input_int[registers::COMMAND];
        self.program = if self.safety_mode != SAFETY_MODE_NORMAL {
            ProgramState::ProtectiveStop
        } else if command == Command::Servo as i32 {
            match self.program {
                // Latched stops clear only through a Hold command.
                ProgramState::WatchdogStop | ProgramState::RejectedTarget => self.program,
                _ if self.time_s - self.heartbeat_changed_at_s > self.config.watchdog_s => {
                    self.watchdog_tripped_after_s = Some(self.time_s - self.heartbeat_changed_at_s);
                    ProgramState::WatchdogStop
                }
                _ => {
                    let mut target = [0.0; 6];
                    target.copy_from_slice(
                        &self.input_double[registers::JOINT_TARGET..registers::JOINT_TARGET + 6],
                    );
                    if within_limits(&target) {
                        self.servo_towards(&target, dt);
                        ProgramState::Servoing
                    } else {
                        ProgramState::RejectedTarget
                    }
                }
            }
        } else {
            ProgramState::Holding
        };
        if self.program != ProgramState::Servoing {
            self.joint_speeds = [0.0; 6];
        }
        if self.safety_mode == SAFETY_MODE_NORMAL {
            self.gripper_closed = self.input_int[registers::GRIPPER] == 1;
        }
        self.output_int[registers::HEARTBEAT_ECHO] = self.last_heartbeat;
        self.output_int[registers::PROGRAM_STATE] = self.program as i32;
    }

    fn servo_towards(&mut self, target: &Joints, dt: f64) {
        let max_step = self.config.max_joint_step_rad;
        for ((joint, speed), goal) in self
            .joints
            .iter_mut()
            .zip(&mut self.joint_speeds)
            .zip(target)
        {
            let step = (goal - *joint).clamp(-max_step, max_step);
            *joint += step;
            *speed = step / dt;
        }
    }

    pub fn inject_protective_stop(&mut self) {
        self.safety_mode = SAFETY_MODE_PROTECTIVE_STOP;
        self.joint_speeds = [0.0; 6];
    }

    /// The dashboard's "unlock protective stop": the program then holds until commanded.
    pub fn unlock_protective_stop(&mut self) {
        if self.safety_mode == SAFETY_MODE_PROTECTIVE_STOP {
            self.safety_mode = SAFETY_MODE_NORMAL;
        }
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

    /// The value of an output field, or `None` for a field this controller does not know.
    pub fn output(&self, name: &str) -> Option<Value> {
        if let Some(value) = register_field(name, "output_int_register_", &self.output_int)
            .or_else(|| register_field(name, "input_int_register_", &self.input_int))
        {
            return Some(Value::Int32(value));
        }
        if let Some(value) = register_field(name, "output_double_register_", &self.output_double)
            .or_else(|| register_field(name, "input_double_register_", &self.input_double))
        {
            return Some(Value::Double(value));
        }
        let status_bits = 0b11; // power on, program running
        Some(match name {
            "timestamp" => Value::Double(self.time_s),
            "actual_q" | "target_q" => Value::Vector6d(self.joints),
            "actual_qd" | "target_qd" => Value::Vector6d(self.joint_speeds),
            "target_qdd" | "actual_current" | "target_current" => Value::Vector6d([0.0; 6]),
            "actual_TCP_force" => Value::Vector6d(self.tcp_force),
            "actual_TCP_pose" | "target_TCP_pose" => Value::Vector6d(self.tcp_pose()),
            "actual_TCP_speed" | "target_TCP_speed" => Value::Vector6d(self.tcp_speed()),
            "tcp_offset" => Value::Vector6d([0.0; 6]),
            "joint_temperatures" => Value::Vector6d([30.0; 6]),
            "robot_mode" => Value::Int32(self.robot_mode),
            "safety_mode" | "safety_status" => Value::Int32(self.safety_mode),
            "joint_mode" => Value::Vector6Int32([JOINT_MODE_RUNNING; 6]),
            "runtime_state" => Value::Uint32(if self.program_running {
                RUNTIME_PLAYING
            } else {
                RUNTIME_STOPPED
            }),
            "robot_status_bits" => Value::Uint32(status_bits),
            "safety_status_bits" => Value::Uint32(1 << (self.safety_mode - 1).clamp(0, 31)),
            "speed_scaling" | "target_speed_fraction" => Value::Double(1.0),
            "actual_execution_time" => Value::Double(0.1),
            "actual_digital_input_bits" => Value::Uint64(0),
            "actual_digital_output_bits" => Value::Uint64(u64::from(self.gripper_closed)),
            "actual_tool_accelerometer" => Value::Vector3d([0.0, 0.0, -9.81]),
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

    fn write_input(&mut self, name: &str, value: Value) {
        match value {
            Value::Int32(v) => {
                if let Some(i) = register_index(name, "input_int_register_") {
                    self.input_int[i] = v;
                }
            }
            Value::Double(v) => {
                if let Some(i) = register_index(name, "input_double_register_") {
                    self.input_double[i] = v;
                }
            }
            _ => {} // the speed slider is accepted and has no effect on the emulated arm
        }
    }
}

fn within_limits(joints: &Joints) -> bool {
    joints
        .iter()
        .enumerate()
        .all(|(i, q)| q.is_finite() && q.abs() <= if i == 2 { ELBOW_LIMIT } else { JOINT_LIMIT })
}

fn register_index(name: &str, prefix: &str) -> Option<usize> {
    name.strip_prefix(prefix)?
        .parse::<usize>()
        .ok()
        .filter(|i| *i < 48)
}

fn register_field<T: Copy>(name: &str, prefix: &str, registers: &[T; 48]) -> Option<T> {
    register_index(name, prefix).map(|i| registers[i])
}

/// Shared between the physics task, the RTDE connections and the test handle.
#[derive(Debug)]
struct Shared {
    controller: Mutex<Controller>,
    /// Input field → connection that owns it.
    input_owners: Mutex<HashMap<String, u64>>,
    /// Controller cycle counter: outputs go out on controller cycles, one package per due
    /// recipe, each with a fresh timestamp, as on the real controller.
    cycle: tokio::sync::watch::Sender<u64>,
    /// Set when the emulator stops: open connections close, as when a controller goes away.
    shutdown: tokio::sync::watch::Sender<bool>,
}

impl Shared {
    fn controller(&self) -> MutexGuard<'_, Controller> {
        // A panic while holding the lock would be a bug in this module; the state is still
        // usable for an emulator, so keep serving rather than cascade.
        self.controller
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
    }

    fn owners(&self) -> MutexGuard<'_, HashMap<String, u64>> {
        self.input_owners
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
    }
}

/// A running emulator. Dropping it stops its tasks.
#[derive(Debug)]
pub struct UrSim {
    pub rtde_addr: SocketAddr,
    pub secondary_addr: SocketAddr,
    pub dashboard_addr: SocketAddr,
    shared: Arc<Shared>,
    tasks: Vec<JoinHandle<()>>,
}

impl UrSim {
    /// Binds the RTDE port and starts the controller.
    pub async fn start(config: UrSimConfig) -> Result<UrSim, UrSimError> {
        let controller = Controller::new(config)?;
        let (listener, rtde_addr) = bind(config.rtde_bind).await?;
        let (secondary, secondary_addr) = bind(config.secondary_bind).await?;
        let (dashboard, dashboard_addr) = bind(config.dashboard_bind).await?;
        let shared = Arc::new(Shared {
            controller: Mutex::new(controller),
            input_owners: Mutex::new(HashMap::new()),
            cycle: tokio::sync::watch::channel(0).0,
            shutdown: tokio::sync::watch::channel(false).0,
        });
        let physics = {
            let shared = Arc::clone(&shared);
            tokio::spawn(async move {
                let mut interval = tokio::time::interval(Duration::from_secs_f64(config.tick_s));
                interval.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
                loop {
                    interval.tick().await;
                    shared.controller().tick();
                    shared.cycle.send_modify(|cycle| *cycle += 1);
                }
            })
        };
        let accept = {
            let shared = Arc::clone(&shared);
            tokio::spawn(async move {
                let mut next_id = 0u64;
                while let Ok((stream, _)) = listener.accept().await {
                    next_id += 1;
                    let shared = Arc::clone(&shared);
                    let id = next_id;
                    tokio::spawn(async move {
                        let _ = stream.set_nodelay(true);
                        if let Err(error) = serve_rtde(stream, &shared, id).await {
                            tracing::debug!(%error, connection = id, "RTDE connection ended");
                        }
                        shared.owners().retain(|_, owner| *owner != id);
                    });
                }
            })
        };
        let programs = {
            let shared = Arc::clone(&shared);
            tokio::spawn(async move {
                while let Ok((stream, _)) = secondary.accept().await {
                    let shared = Arc::clone(&shared);
                    tokio::spawn(async move { receive_program(stream, &shared).await });
                }
            })
        };
        let dashboards = {
            let shared = Arc::clone(&shared);
            tokio::spawn(async move {
                while let Ok((stream, _)) = dashboard.accept().await {
                    let shared = Arc::clone(&shared);
                    tokio::spawn(async move {
                        if let Err(error) = serve_dashboard(stream, &shared).await {
                            tracing::debug!(%error, "dashboard connection ended");
                        }
                    });
                }
            })
        };
        Ok(UrSim {
            rtde_addr,
            secondary_addr,
            dashboard_addr,
            shared,
            tasks: vec![physics, accept, programs, dashboards],
        })
    }

    /// A copy of the controller state.
    pub fn snapshot(&self) -> Controller {
        self.shared.controller().clone()
    }

    pub fn inject_protective_stop(&self) {
        self.shared.controller().inject_protective_stop();
    }

    pub fn unlock_protective_stop(&self) {
        self.shared.controller().unlock_protective_stop();
    }

    /// Sets the load the controller reports as `actual_TCP_force`.
    pub fn set_tcp_force(&self, force: [f64; 6]) {
        self.shared.controller().tcp_force = force;
    }
}

impl Drop for UrSim {
    fn drop(&mut self) {
        self.shared.shutdown.send_replace(true);
        for task in &self.tasks {
            task.abort();
        }
    }
}

/// Binds one of the emulator's ports; port 0 picks a free one, hence the returned address.
async fn bind(addr: SocketAddr) -> Result<(TcpListener, SocketAddr), UrSimError> {
    let bound = async {
        let listener = TcpListener::bind(addr).await?;
        let local = listener.local_addr()?;
        Ok((listener, local))
    };
    bound
        .await
        .map_err(|source| UrSimError::Bind { addr, source })
}

/// Reads one script from a secondary-interface connection (the sender closes when done) and
/// starts it if it is our complete program; anything else is ignored, as the robot would refuse
/// to run it.
async fn receive_program(mut stream: TcpStream, shared: &Shared) {
    let mut text = Vec::new();
    let read = tokio::time::timeout(
        Duration::from_secs(5),
        (&mut stream)
            .take(MAX_PROGRAM_BYTES as u64)
            .read_to_end(&mut text),
    )
    .await;
    match (read, std::str::from_utf8(&text)) {
        (Ok(Ok(_)), Ok(program)) if crate::urscript::is_complete_program(program) => {
            shared.controller().start_program();
            tracing::info!(bytes = text.len(), "program received and started");
        }
        _ => tracing::warn!(
            bytes = text.len(),
            "secondary interface: not our complete program, ignored"
        ),
    }
}

/// The dashboard's answer to one command line (UR e-Series wording).
pub fn dashboard_reply(controller: &mut Controller, command: &str) -> String {
    let robot_mode_name = |mode: i32| match mode {
        ROBOT_MODE_POWER_OFF => "POWER_OFF",
        ROBOT_MODE_IDLE => "IDLE",
        ROBOT_MODE_RUNNING => "RUNNING",
        _ => "DISCONNECTED",
    };
    let safety_mode_name = |mode: i32| match mode {
        SAFETY_MODE_NORMAL => "NORMAL",
        SAFETY_MODE_PROTECTIVE_STOP => "PROTECTIVE_STOP",
        _ => "FAULT",
    };
    match command.trim() {
        "power on" => {
            if controller.robot_mode == ROBOT_MODE_POWER_OFF {
                controller.robot_mode = ROBOT_MODE_IDLE;
            }
            "Powering on".to_owned()
        }
        "power off" => {
            controller.robot_mode = ROBOT_MODE_POWER_OFF;
            controller.program_running = false;
            "Powering off".to_owned()
        }
        "brake release" => {
            if controller.robot_mode == ROBOT_MODE_IDLE {
                controller.robot_mode = ROBOT_MODE_RUNNING;
            }
            "Brake releasing".to_owned()
        }
        "play" if controller.program_loaded && controller.robot_mode == ROBOT_MODE_RUNNING => {
            controller.start_program();
            "Starting program".to_owned()
        }
        "play" => "Failed to execute: play".to_owned(),
        "stop" => {
            controller.program_running = false;
            "Stopped".to_owned()
        }
        "programState" => format!(
            "{} surgmoe_servo",
            if controller.program_running {
                "PLAYING"
            } else {
                "STOPPED"
            }
        ),
        "robotmode" => format!("Robotmode: {}", robot_mode_name(controller.robot_mode)),
        "safetymode" => format!("Safetymode: {}", safety_mode_name(controller.safety_mode)),
        "safetystatus" => format!("Safetystatus: {}", safety_mode_name(controller.safety_mode)),
        "unlock protective stop" => {
            controller.unlock_protective_stop();
            "Protective stop releasing".to_owned()
        }
        "close safety popup" => "closing safety popup".to_owned(),
        "is in remote control" => "true".to_owned(),
        other => format!("could not understand: '{other}'"),
    }
}

async fn serve_dashboard(stream: TcpStream, shared: &Shared) -> std::io::Result<()> {
    use tokio::io::AsyncBufReadExt as _;
    let (read, mut write) = stream.into_split();
    write
        .write_all(b"Connected: Universal Robots Dashboard Server\n")
        .await?;
    let mut lines = tokio::io::BufReader::new(read.take(1 << 16)).lines();
    while let Some(line) = lines.next_line().await? {
        if line.trim() == "quit" {
            write.write_all(b"Disconnected\n").await?;
            return Ok(());
        }
        let reply = dashboard_reply(&mut shared.controller(), &line);
        write.write_all(format!("{reply}\n").as_bytes()).await?;
    }
    Ok(())
}

/// Why an RTDE connection ended.
#[derive(Debug, thiserror::Error)]
enum ConnectionError {
    #[error("socket")]
    Io(#[from] std::io::Error),
    #[error("protocol")]
    Protocol(#[from] RtdeError),
}

struct OutputRecipe {
    recipe: Recipe,
    /// Controller cycles between packages (500 Hz / frequency).
    every_cycles: f64,
    next_due_cycle: f64,
}

async fn serve_rtde(
    mut stream: TcpStream,
    shared: &Shared,
    connection: u64,
) -> Result<(), ConnectionError> {
    let mut buffer = Vec::with_capacity(4096);
    let mut read_chunk = vec![0u8; 4096];
    let mut outputs: Vec<OutputRecipe> = Vec::new();
    let mut inputs: Vec<Recipe> = Vec::new();
    let mut next_recipe_id = 1u8;
    let mut streaming = false;
    let mut cycles = shared.cycle.subscribe();
    let mut shutdown = shared.shutdown.subscribe();
    loop {
        let now_cycle = *cycles.borrow() as f64;
        tokio::select! {
            read = stream.read(&mut read_chunk) => {
                let n = read?;
                if n == 0 {
                    return Ok(());
                }
                buffer.extend_from_slice(&read_chunk[..n]);
                while let Some(frame) = rtde::split_frame(&buffer)? {
                    let len = frame.len;
                    let request = Request::decode(frame.code, frame.payload);
                    let reply = match request {
                        Ok(request) => handle_request(
                            request,
                            shared,
                            connection,
                            &mut outputs,
                            &mut inputs,
                            &mut next_recipe_id,
                            &mut streaming,
                            now_cycle,
                        ),
                        Err(error) => Some(text(&format!("malformed request: {error}"))),
                    };
                    buffer.drain(..len);
                    if let Some(reply) = reply {
                        stream.write_all(&reply.encode()?).await?;
                    }
                }
            }
            _ = shutdown.changed() => return Ok(()),
            changed = cycles.changed(), if streaming => {
                if changed.is_err() {
                    return Ok(()); // the controller stopped
                }
                let now = *cycles.borrow_and_update() as f64;
                let mut packet = Vec::new();
                {
                    let controller = shared.controller();
                    for output in &mut outputs {
                        if now + 1e-9 < output.next_due_cycle {
                            continue;
                        }
                        // Late packages are skipped, as the controller does, never queued.
                        while output.next_due_cycle <= now + 1e-9 {
                            output.next_due_cycle += output.every_cycles;
                        }
                        let values: Option<Vec<Value>> = output
                            .recipe
                            .fields
                            .iter()
                            .map(|(name, _)| controller.output(name))
                            .collect();
                        if let Some(values) = values {
                            packet.extend(Reply::Data(output.recipe.pack(&values)?).encode()?);
                        }
                    }
                }
                if !packet.is_empty() {
                    stream.write_all(&packet).await?;
                }
            }
        }
    }
}

fn text(message: &str) -> Reply {
    Reply::Text {
        message: message.to_owned(),
        source: "ursim".to_owned(),
        level: rtde::TextLevel::Error as u8,
    }
}

#[allow(clippy::too_many_arguments)]
fn handle_request(
    request: Request,
    shared: &Shared,
    connection: u64,
    outputs: &mut Vec<OutputRecipe>,
    inputs: &mut Vec<Recipe>,
    next_recipe_id: &mut u8,
    streaming: &mut bool,
    now_cycle: f64,
) -> Option<Reply> {
    match request {
        Request::ProtocolVersion(version) => Some(Reply::ProtocolVersion {
            accepted: version == rtde::RTDE_PROTOCOL_VERSION,
        }),
        Request::ControllerVersion => {
            let (major, minor, bugfix, build) = CONTROLLER_VERSION;
            Some(Reply::ControllerVersion {
                major,
                minor,
                bugfix,
                build,
            })
        }
        Request::SetupOutputs {
            frequency_hz,
            names,
        } => {
            let controller = shared.controller();
            let types: Vec<String> = names
                .iter()
                .map(|name| {
                    controller
                        .output(name)
                        .map_or("NOT_FOUND", |value| value.data_type().name())
                        .to_owned()
                })
                .collect();
            let valid = frequency_hz > 0.0 && frequency_hz <= MAX_FREQUENCY_HZ;
            if !valid || names.is_empty() || types.iter().any(|t| t == "NOT_FOUND") || *streaming {
                return Some(Reply::SetupOutputs {
                    recipe_id: 0,
                    types,
                });
            }
            let recipe = Recipe {
                id: *next_recipe_id,
                fields: names
                    .into_iter()
                    .zip(types.iter().map(|t| DataType::from_name(t)))
                    .filter_map(|(name, data_type)| data_type.ok().map(|t| (name, t)))
                    .collect(),
            };
            *next_recipe_id = next_recipe_id.wrapping_add(1).max(1);
            let id = recipe.id;
            outputs.push(OutputRecipe {
                recipe,
                every_cycles: MAX_FREQUENCY_HZ / frequency_hz,
                next_due_cycle: now_cycle,
            });
            Some(Reply::SetupOutputs {
                recipe_id: id,
                types,
            })
        }
        Request::SetupInputs { names } => {
            let mut owners = shared.owners();
            let types: Vec<String> = names
                .iter()
                .map(|name| match Controller::input_type(name) {
                    None => "NOT_FOUND".to_owned(),
                    Some(_) if owners.get(name).is_some_and(|owner| *owner != connection) => {
                        "IN_USE".to_owned()
                    }
                    Some(data_type) => data_type.name().to_owned(),
                })
                .collect();
            if names.is_empty() || types.iter().any(|t| t == "NOT_FOUND" || t == "IN_USE") {
                return Some(Reply::SetupInputs {
                    recipe_id: 0,
                    types,
                });
            }
            for name in &names {
                owners.insert(name.clone(), connection);
            }
            let recipe = Recipe {
                id: *next_recipe_id,
                fields: names
                    .into_iter()
                    .filter_map(|name| Controller::input_type(&name).map(|t| (name, t)))
                    .collect(),
            };
            *next_recipe_id = next_recipe_id.wrapping_add(1).max(1);
            let id = recipe.id;
            inputs.push(recipe);
            Some(Reply::SetupInputs {
                recipe_id: id,
                types,
            })
        }
        Request::Start => {
            *streaming = !outputs.is_empty() || !inputs.is_empty();
            for output in outputs.iter_mut() {
                output.next_due_cycle = now_cycle;
            }
            Some(Reply::Start {
                accepted: *streaming,
            })
        }
        Request::Pause => {
            *streaming = false;
            Some(Reply::Pause { accepted: true })
        }
        Request::Data(payload) => {
            let recipe = payload
                .first()
                .and_then(|id| inputs.iter().find(|r| r.id == *id));
            match recipe.map(|recipe| (recipe, recipe.unpack(&payload))) {
                Some((recipe, Ok(values))) => {
                    let mut controller = shared.controller();
                    for ((name, _), value) in recipe.fields.iter().zip(values) {
                        controller.write_input(name, value);
                    }
                    None
                }
                Some((_, Err(error))) => Some(text(&format!("bad data package: {error}"))),
                None => Some(text("data package for an unknown input recipe")),
            }
        }
        Request::Text { .. } => None,
    }
}

/// The tool tip of the emulated arm (flange position), for tests.
pub fn flange_position(controller: &Controller) -> Vector3<f64> {
    controller
        .arm
        .forward(&controller.joints)
        .translation
        .vector
}

#[cfg(test)]
mod tests {
    use super::*;

    fn config() -> UrSimConfig {
        UrSimConfig {
            rtde_bind: SocketAddr::from(([127, 0, 0, 1], 0)),
            secondary_bind: SocketAddr::from(([127, 0, 0, 1], 0)),
            dashboard_bind: SocketAddr::from(([127, 0, 0, 1], 0)),
            ..UrSimConfig::default()
        }
    }

    /// A controller running our program.
    fn running() -> Controller {
        let mut controller = Controller::new(config()).unwrap();
        controller.start_program();
        controller
    }

    fn servo(controller: &mut Controller, target: &Joints, heartbeat: i32) {
        controller.input_int[registers::COMMAND] = Command::Servo as i32;
        controller.input_int[registers::HEARTBEAT] = heartbeat;
        controller.input_double[registers::JOINT_TARGET..registers::JOINT_TARGET + 6]
            .copy_from_slice(target);
        controller.tick();
    }

    #[test]
    fn the_program_servoes_with_a_step_clamp_while_the_heartbeat_advances() {
        let mut controller = running();
        let start = controller.joints;
        let mut target = start;
        target[0] += 0.5;
        for beat in 1..=10 {
            servo(&mut controller, &target, beat);
        }
        assert_eq!(controller.program, ProgramState::Servoing);
        let moved = controller.joints[0] - start[0];
        assert!(
            (moved - 10.0 * config().max_joint_step_rad).abs() < 1e-12,
            "{moved}"
        );
        assert_eq!(controller.output_int[registers::HEARTBEAT_ECHO], 10);
    }

    #[test]
    fn a_stalled_heartbeat_stops_within_one_watchdog_period_plus_a_cycle() {
        let mut controller = running();
        let mut target = controller.joints;
        target[1] += 1.0;
        servo(&mut controller, &target, 1);
        let mut stalled_cycles = 0;
        while controller.program == ProgramState::Servoing {
            servo(&mut controller, &target, 1); // same heartbeat
            stalled_cycles += 1;
            assert!(stalled_cycles < 100);
        }
        assert_eq!(controller.program, ProgramState::WatchdogStop);
        let limit = (config().watchdog_s / config().tick_s).round() as i32 + 1;
        assert!(
            stalled_cycles <= limit,
            "stopped after {stalled_cycles} cycles"
        );
        let stopped_at = controller.joints;
        // A fresh heartbeat does not resume by itself: the stop is latched until Hold.
        servo(&mut controller, &target, 2);
        assert_eq!(controller.joints, stopped_at);
        controller.input_int[registers::COMMAND] = Command::Hold as i32;
        controller.tick();
        servo(&mut controller, &target, 3);
        assert_eq!(controller.program, ProgramState::Servoing);
    }

    #[test]
    fn non_finite_and_out_of_limit_targets_are_rejected_without_moving() {
        for bad in [f64::NAN, f64::INFINITY, 7.0] {
            let mut controller = running();
            let start = controller.joints;
            let mut target = start;
            target[3] = bad;
            servo(&mut controller, &target, 1);
            assert_eq!(controller.program, ProgramState::RejectedTarget);
            assert_eq!(controller.joints, start);
        }
    }

    #[test]
    fn a_protective_stop_holds_until_unlocked() {
        let mut controller = running();
        let mut target = controller.joints;
        target[0] += 0.3;
        servo(&mut controller, &target, 1);
        controller.inject_protective_stop();
        let stopped_at = controller.joints;
        for beat in 2..20 {
            servo(&mut controller, &target, beat);
        }
        assert_eq!(controller.program, ProgramState::ProtectiveStop);
        assert_eq!(controller.joints, stopped_at);
        controller.unlock_protective_stop();
        servo(&mut controller, &target, 30);
        assert_eq!(controller.program, ProgramState::Servoing);
    }

    #[test]
    fn without_the_program_nothing_moves() {
        let mut controller = Controller::new(config()).unwrap();
        let start = controller.joints;
        let mut target = start;
        target[0] += 0.3;
        for beat in 1..20 {
            servo(&mut controller, &target, beat);
        }
        assert_eq!(controller.joints, start);
        assert_eq!(
            controller.output("runtime_state"),
            Some(Value::Uint32(RUNTIME_STOPPED))
        );
        controller.start_program();
        servo(&mut controller, &target, 21);
        assert_ne!(controller.joints, start);
        assert_eq!(
            controller.output("runtime_state"),
            Some(Value::Uint32(RUNTIME_PLAYING))
        );
    }

    #[test]
    fn the_dashboard_drives_power_brakes_program_and_protective_stops() {
        let mut c = running();
        assert_eq!(dashboard_reply(&mut c, "robotmode"), "Robotmode: RUNNING");
        assert_eq!(dashboard_reply(&mut c, "power off"), "Powering off");
        assert_eq!(dashboard_reply(&mut c, "robotmode"), "Robotmode: POWER_OFF");
        let start = c.joints;
        let mut target = start;
        target[0] += 0.2;
        servo(&mut c, &target, 1);
        assert_eq!(c.joints, start, "no motion without power");
        assert_eq!(dashboard_reply(&mut c, "play"), "Failed to execute: play");
        assert_eq!(dashboard_reply(&mut c, "power on"), "Powering on");
        assert_eq!(dashboard_reply(&mut c, "robotmode"), "Robotmode: IDLE");
        assert_eq!(dashboard_reply(&mut c, "brake release"), "Brake releasing");
        assert_eq!(dashboard_reply(&mut c, "play"), "Starting program");
        assert_eq!(
            dashboard_reply(&mut c, "programState"),
            "PLAYING surgmoe_servo"
        );
        servo(&mut c, &target, 2);
        assert_ne!(c.joints, start);
        c.inject_protective_stop();
        assert_eq!(
            dashboard_reply(&mut c, "safetymode"),
            "Safetymode: PROTECTIVE_STOP"
        );
        assert_eq!(
            dashboard_reply(&mut c, "unlock protective stop"),
            "Protective stop releasing"
        );
        assert_eq!(
            dashboard_reply(&mut c, "safetystatus"),
            "Safetystatus: NORMAL"
        );
        assert_eq!(dashboard_reply(&mut c, "stop"), "Stopped");
        assert_eq!(
            dashboard_reply(&mut c, "programState"),
            "STOPPED surgmoe_servo"
        );
        assert_eq!(
            dashboard_reply(&mut c, "jump"),
            "could not understand: 'jump'"
        );
    }

    #[tokio::test]
    async fn the_dashboard_answers_over_tcp() {
        use tokio::io::{AsyncBufReadExt as _, AsyncWriteExt as _};
        let sim = UrSim::start(config()).await.unwrap();
        let stream = TcpStream::connect(sim.dashboard_addr).await.unwrap();
        let (read, mut write) = stream.into_split();
        let mut lines = tokio::io::BufReader::new(read).lines();
        assert_eq!(
            lines.next_line().await.unwrap().unwrap(),
            "Connected: Universal Robots Dashboard Server"
        );
        sim.inject_protective_stop();
        write
            .write_all(b"safetymode\nunlock protective stop\nsafetymode\nquit\n")
            .await
            .unwrap();
        let mut replies = Vec::new();
        while let Some(line) = lines.next_line().await.unwrap() {
            replies.push(line);
        }
        assert_eq!(
            replies,
            [
                "Safetymode: PROTECTIVE_STOP",
                "Protective stop releasing",
                "Safetymode: NORMAL",
                "Disconnected"
            ]
        );
    }

    #[test]
    fn output_fields_have_the_controllers_types() {
        let controller = Controller::new(config()).unwrap();
        for (name, data_type) in [
            ("timestamp", DataType::Double),
            ("actual_q", DataType::Vector6d),
            ("actual_TCP_pose", DataType::Vector6d),
            ("robot_mode", DataType::Int32),
            ("safety_mode", DataType::Int32),
            ("runtime_state", DataType::Uint32),
            ("joint_mode", DataType::Vector6Int32),
            ("output_int_register_24", DataType::Int32),
            ("output_double_register_47", DataType::Double),
            ("input_double_register_24", DataType::Double),
        ] {
            assert_eq!(
                controller.output(name).map(|v| v.data_type()),
                Some(data_type),
                "{name}"
            );
        }
        assert_eq!(controller.output("output_int_register_48"), None);
        assert_eq!(controller.output("no_such_field"), None);
        // The reported pose is the FK of the reported joints.
        let pose = controller.tcp_pose();
        let flange = flange_position(&controller);
        assert!((Vector3::new(pose[0], pose[1], pose[2]) - flange).norm() < 1e-12);
    }

    #[tokio::test]
    async fn binds_a_free_port_and_refuses_a_taken_one() {
        let sim = UrSim::start(config()).await.unwrap();
        let taken = UrSimConfig {
            rtde_bind: sim.rtde_addr,
            ..config()
        };
        assert!(matches!(
            UrSim::start(taken).await,
            Err(UrSimError::Bind { .. })
        ));
    }
}
