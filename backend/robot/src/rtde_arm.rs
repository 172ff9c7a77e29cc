//! `RtdeArm`: the real UR5e (or `surgmoe ursim`) over RTDE, behind [`ArmDriver`].
//!
//! A background task owns the socket. After every output package it receives it writes one input
//! package: the next heartbeat and the desired command (hold or servo to the target registers).
//! A stop does not wait for the next output package: [`ArmDriver::stop`] wakes the task, which
//! writes the hold at once.
//! So the heartbeat advances only while this process reads and writes; a hung process or a dropped
//! socket stalls it and the robot-side program stops the arm (`rtde_set_watchdog` on the real
//! controller, the emulator's watchdog here). When several packages are queued only the newest is
//! used (stale ones are counted and dropped). A protective or emergency stop, and a reconnection,
//! latch in the driver: motion is refused until [`RtdeArm::acknowledge_stop`], even after the
//! controller has cleared the stop. [`RtdeArm::reconnect`] retries with exponential backoff and
//! never resumes motion by itself.

use std::net::SocketAddr;
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::Duration;

use surgmoe_shared::message::RobotMode;
use tokio::io::{AsyncReadExt as _, AsyncWriteExt as _};
use tokio::net::TcpStream;
use tokio::sync::watch;
use tokio::task::JoinHandle;

use crate::driver::{ArmDriver, ArmState, DriverError, check_joint_target};
use crate::kinematics::{DhParameters, Joints, UR5E};
use crate::registers::{self, Command, ProgramState};
use crate::rtde::{self, Recipe, Reply, Request, RtdeError, Value};

/// Output fields the driver reads every cycle.
const OUTPUTS: [&str; 10] = [
    "timestamp",
    "actual_q",
    "actual_qd",
    "robot_mode",
    "safety_mode",
    "output_int_register_24",
    "output_int_register_25",
    "actual_digital_output_bits",
    "runtime_state",
    "actual_TCP_force",
];

/// `runtime_state` of a playing program.
const RUNTIME_PLAYING: u32 = 2;

/// Input fields the driver writes every cycle.
fn input_fields() -> Vec<String> {
    let mut names = vec![
        format!("input_int_register_{}", registers::HEARTBEAT),
        format!("input_int_register_{}", registers::COMMAND),
        format!("input_int_register_{}", registers::GRIPPER),
    ];
    names.extend((0..6).map(|i| format!("input_double_register_{}", registers::JOINT_TARGET + i)));
    names
}

const SAFETY_MODE_NORMAL: i32 = 1;
const SAFETY_MODE_PROTECTIVE_STOP: i32 = 3;
const SAFETY_MODE_SYSTEM_EMERGENCY_STOP: i32 = 6;
const SAFETY_MODE_ROBOT_EMERGENCY_STOP: i32 = 7;

/// Why the driver could not connect.
#[derive(Debug, thiserror::Error)]
pub enum RtdeConnectError {
    #[error("cannot connect to the controller at {addr}")]
    Connect {
        addr: SocketAddr,
        #[source]
        source: std::io::Error,
    },
    #[error("the controller did not answer the {step} in time")]
    Timeout { step: &'static str },
    #[error("the connection closed during the {step}")]
    Closed { step: &'static str },
    #[error("socket error during the {step}")]
    Io {
        step: &'static str,
        #[source]
        source: std::io::Error,
    },
    #[error("the controller refused RTDE protocol version {version}")]
    ProtocolRefused { version: u16 },
    #[error("the controller does not know the field {field}")]
    NotFound { field: String },
    #[error("another client already writes {field}")]
    InUse { field: String },
    #[error("the controller refused the recipe (id 0) although it knows every field")]
    RecipeRefused,
    #[error("the controller refused to start streaming")]
    StartRefused,
    #[error("unexpected answer to the {step}: {reply:?}")]
    Unexpected {
        step: &'static str,
        reply: Box<Reply>,
    },
    #[error("malformed RTDE")]
    Protocol(#[from] RtdeError),
    #[error("the servo program cannot be rendered")]
    Script(#[from] crate::urscript::ScriptError),
    #[error("cannot send the servo program to {addr}")]
    Upload {
        addr: SocketAddr,
        #[source]
        source: std::io::Error,
    },
    #[error("the controller did not start the servo program")]
    ProgramNotStarted,
    #[error("this driver was connected without its program endpoint and cannot reconnect")]
    NotReconnectable,
}

/// What the driver wants the program to do.
#[derive(Debug, Clone, Copy)]
struct Desired {
    command: Command,
    target: Joints,
    gripper_closed: bool,
}

#[derive(Debug)]
struct Shared {
    desired: Mutex<Desired>,
    /// A protective or emergency stop was seen and not yet reset by the driver's user.
    stop_latched: Mutex<bool>,
    /// Test hook for the heartbeat watchdog: when set, input packages stop going out.
    heartbeat_frozen: std::sync::atomic::AtomicBool,
    stale_packages: std::sync::atomic::AtomicU64,
    /// Wakes the cycle to send a hold at once instead of with the next output package: a stop
    /// then reaches the controller within the socket's latency, not up to one RTDE period later.
    stop_now: tokio::sync::Notify,
}

impl Shared {
    fn desired(&self) -> MutexGuard<'_, Desired> {
        self.desired
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
    }

    fn latched(&self) -> MutexGuard<'_, bool> {
        self.stop_latched
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
    }
}

/// Measured state plus what the program reports.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RtdeState {
    pub arm: ArmState,
    pub safety_mode: i32,
    pub robot_mode: i32,
    pub heartbeat_echo: i32,
    pub program: Option<ProgramState>,
    /// `runtime_state` (2 = our program is playing).
    pub runtime_state: u32,
    /// `actual_TCP_force`: force (N) and torque (N m) at the tool centre point, base frame.
    pub tcp_force: [f64; 6],
    /// Output packages received.
    pub packages: u64,
}

/// How [`RtdeArm::reconnect`] retries.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ReconnectPolicy {
    pub attempts: u32,
    pub initial_backoff: Duration,
    pub max_backoff: Duration,
}

impl Default for ReconnectPolicy {
    fn default() -> Self {
        ReconnectPolicy {
            attempts: 5,
            initial_backoff: Duration::from_millis(100),
            max_backoff: Duration::from_secs(2),
        }
    }
}

/// Where and how the driver connected, kept for reconnecting.
#[derive(Debug, Clone, Copy)]
struct Endpoint {
    rtde: SocketAddr,
    secondary: SocketAddr,
    parameters: crate::urscript::ServoParameters,
    timeout: Duration,
}

/// The UR5e over RTDE.
#[derive(Debug)]
pub struct RtdeArm {
    shared: Arc<Shared>,
    state: watch::Receiver<RtdeState>,
    task: JoinHandle<()>,
    endpoint: Option<Endpoint>,
}

impl RtdeArm {
    /// Sends our servo program on the secondary interface, connects over RTDE and waits until
    /// the controller runs the program. The arm holds until the first servo command.
    pub async fn start(
        rtde_addr: SocketAddr,
        secondary_addr: SocketAddr,
        parameters: &crate::urscript::ServoParameters,
        timeout: Duration,
    ) -> Result<RtdeArm, RtdeConnectError> {
        let program = crate::urscript::render(parameters)?;
        upload_program(secondary_addr, &program, timeout).await?;
        let mut arm = RtdeArm::connect(rtde_addr, timeout).await?;
        arm.endpoint = Some(Endpoint {
            rtde: rtde_addr,
            secondary: secondary_addr,
            parameters: *parameters,
            timeout,
        });
        let started = tokio::time::timeout(timeout, async {
            while arm.rtde_state().runtime_state != RUNTIME_PLAYING {
                if arm.task.is_finished() {
                    return false;
                }
                arm.next_state().await;
            }
            true
        })
        .await;
        match started {
            Ok(true) => Ok(arm),
            _ => Err(RtdeConnectError::ProgramNotStarted),
        }
    }

    /// Connects, negotiates the recipes (v2, 500 Hz) and starts the cycle. Motion needs our
    /// program running on the controller (see [`RtdeArm::start`]).
    pub async fn connect(addr: SocketAddr, timeout: Duration) -> Result<RtdeArm, RtdeConnectError> {
        let mut stream = tokio::time::timeout(timeout, TcpStream::connect(addr))
            .await
            .map_err(|_| RtdeConnectError::Timeout { step: "connection" })?
            .map_err(|source| RtdeConnectError::Connect { addr, source })?;
        let _ = stream.set_nodelay(true);
        let mut buffer = Vec::new();
        let mut ask =
            async |request: Request, step: &'static str| -> Result<Reply, RtdeConnectError> {
                stream
                    .write_all(&request.encode()?)
                    .await
                    .map_err(|source| RtdeConnectError::Io { step, source })?;
                tokio::time::timeout(timeout, read_reply(&mut stream, &mut buffer, step))
                    .await
                    .map_err(|_| RtdeConnectError::Timeout { step })?
            };
        match ask(
            Request::ProtocolVersion(rtde::RTDE_PROTOCOL_VERSION),
            "protocol version",
        )
        .await?
        {
            Reply::ProtocolVersion { accepted: true } => {}
            Reply::ProtocolVersion { accepted: false } => {
                return Err(RtdeConnectError::ProtocolRefused {
                    version: rtde::RTDE_PROTOCOL_VERSION,
                });
            }
            reply => return Err(unexpected("protocol version", reply)),
        }
        let outputs: Vec<String> = OUTPUTS.iter().map(|s| (*s).to_owned()).collect();
        let output_recipe = match ask(
            Request::SetupOutputs {
                frequency_hz: 500.0,
                names: outputs.clone(),
            },
            "output setup",
        )
        .await?
        {
            Reply::SetupOutputs { recipe_id, types } => recipe_from(recipe_id, &outputs, &types)?,
            reply => return Err(unexpected("output setup", reply)),
        };
        let inputs = input_fields();
        let input_recipe = match ask(
            Request::SetupInputs {
                names: inputs.clone(),
            },
            "input setup",
        )
        .await?
        {
            Reply::SetupInputs { recipe_id, types } => recipe_from(recipe_id, &inputs, &types)?,
            reply => return Err(unexpected("input setup", reply)),
        };
        match ask(Request::Start, "start").await? {
            Reply::Start { accepted: true } => {}
            Reply::Start { accepted: false } => return Err(RtdeConnectError::StartRefused),
            reply => return Err(unexpected("start", reply)),
        }

        // Until the first package arrives the arm is reported disconnected, so nothing moves.
        let initial = RtdeState {
            arm: ArmState {
                time_s: 0.0,
                joints: [0.0; 6],
                joint_speeds: [0.0; 6],
                flange_base: UR5E.forward(&[0.0; 6]),
                gripper_closed: false,
                mode: RobotMode::Disconnected,
            },
            safety_mode: 0,
            robot_mode: 0,
            heartbeat_echo: 0,
            program: None,
            runtime_state: 0,
            tcp_force: [0.0; 6],
            packages: 0,
        };
        let (state_tx, state_rx) = watch::channel(initial);
        let shared = Arc::new(Shared {
            desired: Mutex::new(Desired {
                command: Command::Hold,
                target: [0.0; 6],
                gripper_closed: false,
            }),
            stop_latched: Mutex::new(false),
            heartbeat_frozen: std::sync::atomic::AtomicBool::new(false),
            stale_packages: std::sync::atomic::AtomicU64::new(0),
            stop_now: tokio::sync::Notify::new(),
        });
        let task = tokio::spawn(run_cycle(
            stream,
            buffer,
            output_recipe,
            input_recipe,
            Arc::clone(&shared),
            state_tx,
            UR5E,
        ));
        Ok(RtdeArm {
            shared,
            state: state_rx,
            task,
            endpoint: None,
        })
    }

    /// The connection to the controller is gone (socket closed or failed).
    pub fn is_disconnected(&self) -> bool {
        self.task.is_finished() || self.rtde_state().arm.mode == RobotMode::Disconnected
    }

    /// After a lost connection: uploads the program and connects again, retrying with
    /// exponential backoff. The arm holds afterwards and motion stays refused until
    /// [`RtdeArm::acknowledge_stop`]: a reconnection never resumes motion by itself.
    pub async fn reconnect(&mut self, policy: &ReconnectPolicy) -> Result<(), RtdeConnectError> {
        let endpoint = self.endpoint.ok_or(RtdeConnectError::NotReconnectable)?;
        let mut backoff = policy.initial_backoff;
        let mut last_error = RtdeConnectError::ProgramNotStarted;
        for attempt in 0..policy.attempts.max(1) {
            if attempt > 0 {
                tokio::time::sleep(backoff).await;
                backoff = (backoff * 2).min(policy.max_backoff);
            }
            match RtdeArm::start(
                endpoint.rtde,
                endpoint.secondary,
                &endpoint.parameters,
                endpoint.timeout,
            )
            .await
            {
                Ok(fresh) => {
                    *fresh.shared.latched() = true;
                    // Replacing self drops the old connection's task.
                    *self = fresh;
                    return Ok(());
                }
                Err(error) => {
                    tracing::warn!(%error, attempt, "reconnect failed");
                    last_error = error;
                }
            }
        }
        Err(last_error)
    }

    /// The latest state with the program's registers.
    pub fn rtde_state(&self) -> RtdeState {
        *self.state.borrow()
    }

    /// Waits until a package newer than the current one arrives (or the connection ends).
    pub async fn next_state(&mut self) -> RtdeState {
        let _ = self.state.changed().await;
        *self.state.borrow_and_update()
    }

    /// Output packages dropped because a newer one was already queued.
    pub fn stale_packages(&self) -> u64 {
        self.shared
            .stale_packages
            .load(std::sync::atomic::Ordering::Relaxed)
    }

    /// Acknowledges a protective stop (once the controller has cleared it) or a reconnection;
    /// the arm then holds until the next servo command.
    pub fn acknowledge_stop(&mut self) -> Result<(), DriverError> {
        let state = self.rtde_state();
        if state.safety_mode != SAFETY_MODE_NORMAL {
            return Err(DriverError::Stopped {
                mode: state.arm.mode,
            });
        }
        let mut desired = self.shared.desired();
        desired.command = Command::Hold;
        desired.target = state.arm.joints;
        drop(desired);
        *self.shared.latched() = false;
        Ok(())
    }

    /// Fault injection for tests and drills: stops sending heartbeats (and commands) while the
    /// socket stays open, as a hung control PC would.
    pub fn freeze_heartbeat(&self) {
        self.shared
            .heartbeat_frozen
            .store(true, std::sync::atomic::Ordering::Relaxed);
    }

    fn check_can_move(&self) -> Result<(), DriverError> {
        let state = self.rtde_state();
        if state.arm.mode == RobotMode::Disconnected || self.task.is_finished() {
            return Err(DriverError::Disconnected);
        }
        if state.runtime_state != RUNTIME_PLAYING {
            return Err(DriverError::ProgramNotRunning);
        }
        if *self.shared.latched() {
            return Err(DriverError::Stopped {
                mode: RobotMode::ProtectiveStop,
            });
        }
        match state.arm.mode {
            RobotMode::ProtectiveStop | RobotMode::EmergencyStop => Err(DriverError::Stopped {
                mode: state.arm.mode,
            }),
            _ => Ok(()),
        }
    }
}

impl Drop for RtdeArm {
    fn drop(&mut self) {
        // Closing the socket stalls the heartbeat: the program stops the arm.
        self.task.abort();
    }
}

impl ArmDriver for RtdeArm {
    fn state(&self) -> ArmState {
        self.rtde_state().arm
    }

    fn servo(&mut self, target: &Joints) -> Result<(), DriverError> {
        self.check_can_move()?;
        check_joint_target(target)?;
        let mut desired = self.shared.desired();
        desired.command = Command::Servo;
        desired.target = *target;
        Ok(())
    }

    fn set_gripper(&mut self, closed: bool) -> Result<(), DriverError> {
        self.check_can_move()?;
        self.shared.desired().gripper_closed = closed;
        Ok(())
    }

    fn stop(&mut self) {
        let joints = self.rtde_state().arm.joints;
        let mut desired = self.shared.desired();
        let was_moving = desired.command != Command::Hold;
        desired.command = Command::Hold;
        desired.target = joints;
        drop(desired);
        if was_moving {
            self.shared.stop_now.notify_one();
        }
    }
}

/// Sends a script on the secondary interface and closes, which tells the controller it is whole.
async fn upload_program(
    addr: SocketAddr,
    program: &str,
    timeout: Duration,
) -> Result<(), RtdeConnectError> {
    let send = async {
        let mut stream = TcpStream::connect(addr).await?;
        stream.write_all(program.as_bytes()).await?;
        stream.write_all(b"\n").await?;
        stream.shutdown().await
    };
    tokio::time::timeout(timeout, send)
        .await
        .map_err(|_| RtdeConnectError::Timeout {
            step: "program upload",
        })?
        .map_err(|source| RtdeConnectError::Upload { addr, source })
}

fn unexpected(step: &'static str, reply: Reply) -> RtdeConnectError {
    RtdeConnectError::Unexpected {
        step,
        reply: Box::new(reply),
    }
}

fn recipe_from(
    recipe_id: u8,
    names: &[String],
    types: &[String],
) -> Result<Recipe, RtdeConnectError> {
    let mut fields = Vec::with_capacity(names.len());
    for (name, type_name) in names.iter().zip(types) {
        match type_name.as_str() {
            "NOT_FOUND" => {
                return Err(RtdeConnectError::NotFound {
                    field: name.clone(),
                });
            }
            "IN_USE" => {
                return Err(RtdeConnectError::InUse {
                    field: name.clone(),
                });
            }
            _ => fields.push((name.clone(), rtde::DataType::from_name(type_name)?)),
        }
    }
    if let Some(missing) = names.get(types.len()) {
        // Fewer types than names: the reply does not cover the field.
        return Err(RtdeConnectError::NotFound {
            field: missing.clone(),
        });
    }
    if recipe_id == 0 {
        return Err(RtdeConnectError::RecipeRefused);
    }
    Ok(Recipe {
        id: recipe_id,
        fields,
    })
}

/// Reads frames until a reply that is not a text message arrives.
async fn read_reply(
    stream: &mut TcpStream,
    buffer: &mut Vec<u8>,
    step: &'static str,
) -> Result<Reply, RtdeConnectError> {
    let mut chunk = [0u8; 4096];
    loop {
        if let Some(frame) = rtde::split_frame(buffer)? {
            let reply = Reply::decode(frame.code, frame.payload)?;
            let len = frame.len;
            buffer.drain(..len);
            if !matches!(reply, Reply::Text { .. }) {
                return Ok(reply);
            }
            continue;
        }
        let n = stream
            .read(&mut chunk)
            .await
            .map_err(|source| RtdeConnectError::Io { step, source })?;
        if n == 0 {
            return Err(RtdeConnectError::Closed { step });
        }
        buffer.extend_from_slice(&chunk[..n]);
    }
}

fn robot_mode(safety_mode: i32, program: Option<ProgramState>, speeds: &Joints) -> RobotMode {
    match safety_mode {
        SAFETY_MODE_PROTECTIVE_STOP => RobotMode::ProtectiveStop,
        SAFETY_MODE_SYSTEM_EMERGENCY_STOP | SAFETY_MODE_ROBOT_EMERGENCY_STOP => {
            RobotMode::EmergencyStop
        }
        _ if program == Some(ProgramState::Servoing) && speeds.iter().any(|v| v.abs() > 1e-9) => {
            RobotMode::Moving
        }
        _ if program == Some(ProgramState::Holding) => RobotMode::Idle,
        _ => RobotMode::Holding,
    }
}

#[allow(clippy::needless_pass_by_value)]
async fn run_cycle(
    mut stream: TcpStream,
    mut buffer: Vec<u8>,
    outputs: Recipe,
    inputs: Recipe,
    shared: Arc<Shared>,
    state_tx: watch::Sender<RtdeState>,
    arm: DhParameters,
) {
    let mut chunk = vec![0u8; 8192];
    let mut heartbeat: i32 = 0;
    let mut packages = 0u64;
    let result: Result<(), Box<dyn std::error::Error + Send + Sync>> = async {
        loop {
            // The newest complete data package in the buffer; older ones are stale.
            let mut newest = None;
            while let Some(frame) = rtde::split_frame(&buffer)? {
                if let Reply::Data(payload) = Reply::decode(frame.code, frame.payload)?
                    && newest.replace(payload).is_some()
                {
                    shared
                        .stale_packages
                        .fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                }
                let len = frame.len;
                buffer.drain(..len);
            }
            if let Some(payload) = newest {
                let values = outputs.unpack(&payload)?;
                packages += 1;
                let state =
                    decode_state(&values, &arm, packages).ok_or("unexpected output types")?;
                if matches!(
                    state.arm.mode,
                    RobotMode::ProtectiveStop | RobotMode::EmergencyStop
                ) {
                    *shared.latched() = true;
                    let mut desired = shared.desired();
                    desired.command = Command::Hold;
                    desired.target = state.arm.joints;
                }
                state_tx.send_replace(state);
                write_inputs(&mut stream, &inputs, &shared, &mut heartbeat).await?;
            }
            // `read` is cancel-safe: a stop that wins the race loses no received bytes.
            let n = tokio::select! {
                read = stream.read(&mut chunk) => read?,
                () = shared.stop_now.notified() => {
                    write_inputs(&mut stream, &inputs, &shared, &mut heartbeat).await?;
                    continue;
                }
            };
            if n == 0 {
                return Ok(());
            }
            buffer.extend_from_slice(&chunk[..n]);
        }
    }
    .await;
    if let Err(error) = result {
        tracing::warn!(%error, "RTDE connection lost");
    }
    // Whatever ended the cycle, the arm is no longer under our control.
    state_tx.send_modify(|state| state.arm.mode = RobotMode::Disconnected);
}

/// Writes one input package: the next heartbeat and the desired command (unless a test froze
/// the heartbeat).
async fn write_inputs(
    stream: &mut TcpStream,
    inputs: &Recipe,
    shared: &Shared,
    heartbeat: &mut i32,
) -> Result<(), Box<dyn std::error::Error + Send + Sync>> {
    if shared
        .heartbeat_frozen
        .load(std::sync::atomic::Ordering::Relaxed)
    {
        return Ok(());
    }
    *heartbeat = heartbeat.wrapping_add(1);
    let desired = *shared.desired();
    let mut values = vec![
        Value::Int32(*heartbeat),
        Value::Int32(desired.command as i32),
        Value::Int32(i32::from(desired.gripper_closed)),
    ];
    values.extend(desired.target.iter().map(|q| Value::Double(*q)));
    stream
        .write_all(&Request::Data(inputs.pack(&values)?).encode()?)
        .await?;
    Ok(())
}

fn decode_state(values: &[Value], arm: &DhParameters, packages: u64) -> Option<RtdeState> {
    let [
        Value::Double(time_s),
        Value::Vector6d(joints),
        Value::Vector6d(joint_speeds),
        Value::Int32(robot_mode_value),
        Value::Int32(safety_mode),
        Value::Int32(heartbeat_echo),
        Value::Int32(program),
        Value::Uint64(digital_outputs),
        Value::Uint32(runtime_state),
        Value::Vector6d(tcp_force),
    ] = values
    else {
        return None;
    };
    let program = ProgramState::from_register(*program);
    Some(RtdeState {
        arm: ArmState {
            time_s: *time_s,
            joints: *joints,
            joint_speeds: *joint_speeds,
            flange_base: arm.forward(joints),
            gripper_closed: digital_outputs & 1 == 1,
            mode: robot_mode(*safety_mode, program, joint_speeds),
        },
        safety_mode: *safety_mode,
        robot_mode: *robot_mode_value,
        heartbeat_echo: *heartbeat_echo,
        program,
        runtime_state: *runtime_state,
        tcp_force: *tcp_force,
        packages,
    })
}
