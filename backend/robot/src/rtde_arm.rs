//! `RtdeArm`: the real UR5e (or `surgmoe ursim`) over RTDE, behind [`ArmDriver`].
//!
//! A background task owns the socket. After every output package it receives it writes one input
//! package: the next heartbeat and the desired command (hold or servo to the target registers).
//! A stop does not wait for the next output package: [`ArmDriver::stop`] wakes the task, which
//! writes the hold at once.
//! So the heartbeat advances only while this process reads and writes; a hung process or a dropped
//! socket stalls it and the robot-side program stops the arm (its own cycle counter, and
//! `rtde_set_watchdog` on the controller). Every new target advances a counter the program checks
//! too, so a hung planner behind a live RTDE task also stops the arm. When several packages are
//! queued only the newest is used (stale ones are counted and dropped).
//!
//! Faults latch ([`ArmFault`]): a stop the program latched (watchdog, rejected target, stale
//! command), every safety mode that is not normal or reduced, a dead link (no package within
//! [`LINK_TIMEOUT`]: a half-open connection), a program that stops echoing the heartbeat or stops
//! running, and a reconnection. The state then reports the fault, motion and the grasper are
//! refused, and only [`RtdeArm::acknowledge_fault`] clears it, once the cause is gone; `stop()`
//! never does. [`RtdeArm::reconnect`] retries with exponential backoff and never resumes motion
//! by itself.

use std::net::SocketAddr;
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::Duration;

use surgmoe_shared::message::RobotMode;
use tokio::io::{AsyncReadExt as _, AsyncWriteExt as _};
use tokio::net::TcpStream;
use tokio::sync::watch;
use tokio::task::JoinHandle;

use crate::driver::{ArmDriver, ArmFault, ArmState, DriverError, check_joint_target};
use crate::kinematics::{DhParameters, Joints, UR5E};
use crate::registers::{self, Command, ProgramState, RUNTIME_PLAYING, SafetyMode};
use crate::rtde::{self, Recipe, Reply, Request, RtdeError, Value};

/// A package must arrive within this: two controller periods (2 ms each) plus a margin for the
/// control PC's scheduler. Past it the link is dead (a half-open connection) and the driver
/// faults.
pub const LINK_TIMEOUT: Duration = Duration::from_millis(2 * 2 + 46);
/// Heartbeats the program's echo may lag behind the last one sent before the driver faults.
const MAX_ECHO_LAG: i32 = 25;

/// Output fields the driver reads every cycle.
const OUTPUTS: [&str; 11] = [
    "timestamp",
    "actual_q",
    "actual_qd",
    "robot_mode",
    "safety_mode",
    "output_int_register_24",
    "output_int_register_25",
    "output_int_register_26",
    "actual_digital_output_bits",
    "runtime_state",
    "actual_TCP_force",
];

/// Input fields the driver writes every cycle.
fn input_fields() -> Vec<String> {
    let mut names = vec![
        format!("input_int_register_{}", registers::HEARTBEAT),
        format!("input_int_register_{}", registers::COMMAND),
        format!("input_int_register_{}", registers::GRIPPER),
        format!("input_int_register_{}", registers::TARGET_COUNTER),
    ];
    names.extend((0..6).map(|i| format!("input_double_register_{}", registers::JOINT_TARGET + i)));
    names
}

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

/// Why a fault could not be acknowledged. The fault stays latched.
#[derive(Debug, thiserror::Error)]
pub enum AcknowledgeError {
    #[error("the cause is still present: {0}")]
    StillPresent(ArmFault),
    #[error("the arm is not connected")]
    Disconnected,
    #[error("the servo program could not be restarted")]
    Restart(#[source] RtdeConnectError),
    #[error("the servo program did not report holding in time")]
    Timeout,
}

/// What the driver wants the program to do.
#[derive(Debug, Clone, Copy)]
struct Desired {
    command: Command,
    target: Joints,
    gripper_closed: bool,
    /// Advanced with every new target (the program's command-freshness deadman).
    target_counter: i32,
}

/// The command and the latch, under one lock: a servo call checks the latch and writes the
/// target atomically, so a fault found between the two cannot let a target through.
#[derive(Debug, Clone, Copy)]
struct Control {
    desired: Desired,
    fault: Option<ArmFault>,
}

#[derive(Debug)]
struct Shared {
    control: Mutex<Control>,
    /// Test hook for the heartbeat watchdog: when set, input packages stop going out.
    heartbeat_frozen: std::sync::atomic::AtomicBool,
    stale_packages: std::sync::atomic::AtomicU64,
    /// Wakes the cycle to send a hold at once instead of with the next output package: a stop
    /// then reaches the controller within the socket's latency, not up to one RTDE period later.
    stop_now: tokio::sync::Notify,
}

impl Shared {
    fn control(&self) -> MutexGuard<'_, Control> {
        self.control
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
    }

    /// Latches `fault` and holds; while a fault is latched the first one stays (and an
    /// acknowledgement in progress keeps its command).
    fn latch(&self, fault: ArmFault, joints: &Joints) {
        let mut control = self.control();
        if control.fault.is_none() {
            tracing::warn!(%fault, "arm fault latched");
            control.fault = Some(fault);
            control.desired.command = Command::Hold;
            control.desired.target = *joints;
        }
    }

    fn fault(&self) -> Option<ArmFault> {
        self.control().fault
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
    /// The joint a rejected target failed on (−1 none).
    pub rejected_joint: i32,
    /// The latched fault, if any.
    pub fault: Option<ArmFault>,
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
        if arm.wait_until_holding(timeout).await {
            // The controller may report the program it replaced stopping: that is ours starting.
            let mut control = arm.shared.control();
            if control.fault == Some(ArmFault::ProgramStopped) {
                control.fault = None;
            }
            drop(control);
            Ok(arm)
        } else {
            Err(RtdeConnectError::ProgramNotStarted)
        }
    }

    /// Waits until the program plays and has armed (it reports Holding).
    async fn wait_until_holding(&mut self, timeout: Duration) -> bool {
        tokio::time::timeout(timeout, async {
            loop {
                let state = self.rtde_state();
                if state.runtime_state == RUNTIME_PLAYING
                    && state.program == Some(ProgramState::Holding)
                {
                    return true;
                }
                if self.task.is_finished() {
                    return false;
                }
                self.next_state().await;
            }
        })
        .await
        .unwrap_or(false)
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
            rejected_joint: -1,
            fault: None,
            packages: 0,
        };
        let (state_tx, state_rx) = watch::channel(initial);
        let shared = Arc::new(Shared {
            control: Mutex::new(Control {
                desired: Desired {
                    command: Command::Hold,
                    target: [0.0; 6],
                    gripper_closed: false,
                    target_counter: 0,
                },
                fault: None,
            }),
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
                    fresh
                        .shared
                        .latch(ArmFault::Reconnected, &fresh.state().joints);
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

    /// The latched fault, if any.
    pub fn fault(&self) -> Option<ArmFault> {
        self.shared.fault()
    }

    /// Clears a latched fault once its cause is gone: the safety system must be normal (or
    /// reduced); a program the controller paused or stopped is sent again (the controller
    /// resumes a paused program where it was, which is never what a stop should lead to); a
    /// stop the program latched is acknowledged through its command register. The arm then
    /// holds until the next servo command.
    pub async fn acknowledge_fault(&mut self) -> Result<(), AcknowledgeError> {
        let timeout = self.endpoint.map_or(Duration::from_secs(5), |e| e.timeout);
        if self.is_disconnected() {
            return Err(AcknowledgeError::Disconnected);
        }
        let state = self.rtde_state();
        let mode = SafetyMode::from_register(state.safety_mode);
        if !mode.allows_motion() {
            return Err(AcknowledgeError::StillPresent(ArmFault::Safety { mode }));
        }
        self.set_command(Command::Hold, &state.arm.joints);
        if state.runtime_state != RUNTIME_PLAYING {
            let endpoint = self.endpoint.ok_or(AcknowledgeError::Restart(
                RtdeConnectError::NotReconnectable,
            ))?;
            let program = crate::urscript::render(&endpoint.parameters)
                .map_err(|e| AcknowledgeError::Restart(e.into()))?;
            upload_program(endpoint.secondary, &program, timeout)
                .await
                .map_err(AcknowledgeError::Restart)?;
        } else if state.program.is_some_and(ProgramState::is_latched_stop) {
            self.set_command(Command::Acknowledge, &state.arm.joints);
        }
        let held = self.wait_until_holding(timeout).await;
        let joints = self.rtde_state().arm.joints;
        self.set_command(Command::Hold, &joints);
        if !held {
            return Err(AcknowledgeError::Timeout);
        }
        self.shared.control().fault = None;
        tracing::info!("arm fault acknowledged");
        Ok(())
    }

    fn set_command(&self, command: Command, joints: &Joints) {
        let mut control = self.shared.control();
        control.desired.command = command;
        control.desired.target = *joints;
    }

    /// Fault injection for tests and drills: stops sending heartbeats (and commands) while the
    /// socket stays open, as a hung control PC would.
    pub fn freeze_heartbeat(&self) {
        self.shared
            .heartbeat_frozen
            .store(true, std::sync::atomic::Ordering::Relaxed);
    }

    /// Everything but the latch, which the caller checks under the command lock.
    fn check_link(&self, state: &RtdeState) -> Result<(), DriverError> {
        if state.arm.mode == RobotMode::Disconnected || self.task.is_finished() {
            return Err(DriverError::Disconnected);
        }
        if state.runtime_state != RUNTIME_PLAYING {
            return Err(DriverError::ProgramNotRunning);
        }
        Ok(())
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
        check_joint_target(target)?;
        let state = self.rtde_state();
        let mut control = self.shared.control();
        if let Some(fault) = control.fault {
            return Err(DriverError::Faulted { fault });
        }
        self.check_link(&state)?;
        control.desired.command = Command::Servo;
        control.desired.target = *target;
        control.desired.target_counter = control.desired.target_counter.wrapping_add(1);
        Ok(())
    }

    fn set_gripper(&mut self, closed: bool) -> Result<(), DriverError> {
        let state = self.rtde_state();
        let mut control = self.shared.control();
        if let Some(fault) = control.fault {
            return Err(DriverError::Faulted { fault });
        }
        self.check_link(&state)?;
        control.desired.gripper_closed = closed;
        Ok(())
    }

    fn stop(&mut self) {
        let joints = self.rtde_state().arm.joints;
        let mut control = self.shared.control();
        let was_moving = control.desired.command == Command::Servo;
        control.desired.command = Command::Hold;
        control.desired.target = joints;
        drop(control);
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
    let mode = SafetyMode::from_register(safety_mode);
    if mode.is_emergency_stop() {
        return RobotMode::EmergencyStop;
    }
    if mode.is_three_position_stop() {
        // The enabling device holds the arm and ends the stop itself: not a latched fault (the
        // rig decides what it means: the deadman where the cell has one, a stop otherwise).
        return RobotMode::Holding;
    }
    if !mode.allows_motion() {
        return RobotMode::ProtectiveStop;
    }
    match program {
        Some(ProgramState::Servoing) if speeds.iter().any(|v| v.abs() > 1e-9) => RobotMode::Moving,
        Some(ProgramState::Holding) => RobotMode::Idle,
        Some(state) if state.is_latched_stop() => RobotMode::Fault,
        _ => RobotMode::Holding,
    }
}

/// What one package says is wrong, if anything. `fresh_program`: the program has reported a
/// state of its own since this connection began (before that its registers may be an earlier
/// run's); `was_playing`: the program played on an earlier package.
fn package_fault(state: &RtdeState, fresh_program: bool, was_playing: bool) -> Option<ArmFault> {
    let mode = SafetyMode::from_register(state.safety_mode);
    if !mode.allows_motion() && !mode.is_three_position_stop() {
        return Some(ArmFault::Safety { mode });
    }
    if was_playing && state.runtime_state != RUNTIME_PLAYING {
        return Some(ArmFault::ProgramStopped);
    }
    if !fresh_program {
        return None;
    }
    match state.program {
        Some(ProgramState::WatchdogStop) => Some(ArmFault::WatchdogStop),
        Some(ProgramState::RejectedTarget) => Some(ArmFault::RejectedTarget {
            joint: state.rejected_joint,
        }),
        Some(ProgramState::StaleCommand) => Some(ArmFault::StaleCommand),
        _ => None,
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
    let mut fresh_program = false;
    let mut was_playing = false;
    // The echo has followed this driver's heartbeat (before that it may hold an earlier
    // driver's); losing it afterwards is a fault.
    let mut echo_synced = false;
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
                let mut state =
                    decode_state(&values, &arm, packages).ok_or("unexpected output types")?;
                let playing = state.runtime_state == RUNTIME_PLAYING;
                if !playing {
                    fresh_program = false;
                    echo_synced = false;
                } else if matches!(
                    state.program,
                    Some(ProgramState::Starting | ProgramState::Holding | ProgramState::Servoing)
                ) {
                    fresh_program = true;
                }
                let echo_follows =
                    (0..=MAX_ECHO_LAG).contains(&heartbeat.wrapping_sub(state.heartbeat_echo));
                let fault = package_fault(&state, fresh_program, was_playing)
                    .or((echo_synced && !echo_follows).then_some(ArmFault::ProgramUnresponsive));
                echo_synced |= playing && echo_follows;
                was_playing = playing;
                if let Some(fault) = fault {
                    shared.latch(fault, &state.arm.joints);
                }
                state.fault = shared.fault();
                if let Some(fault) = state.fault {
                    state.arm.mode = fault.robot_mode();
                }
                state_tx.send_replace(state);
                write_inputs(&mut stream, &inputs, &shared, &mut heartbeat).await?;
            }
            // `read` is cancel-safe: a stop that wins the race loses no received bytes.
            let n = tokio::select! {
                read = tokio::time::timeout(LINK_TIMEOUT, stream.read(&mut chunk)) => match read {
                    Ok(read) => read?,
                    Err(_) => {
                        // A half-open link: the socket is open and nothing arrives.
                        let joints = state_tx.borrow().arm.joints;
                        shared.latch(
                            ArmFault::LinkLost {
                                waited_ms: LINK_TIMEOUT.as_millis() as u64,
                            },
                            &joints,
                        );
                        state_tx.send_modify(|state| {
                            state.fault = shared.fault();
                            if let Some(fault) = state.fault {
                                state.arm.mode = fault.robot_mode();
                            }
                        });
                        continue;
                    }
                },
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
    let desired = shared.control().desired;
    let mut values = vec![
        Value::Int32(*heartbeat),
        Value::Int32(desired.command as i32),
        Value::Int32(i32::from(desired.gripper_closed)),
        Value::Int32(desired.target_counter),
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
        Value::Int32(rejected_joint),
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
        rejected_joint: *rejected_joint,
        fault: None,
        packages,
    })
}
