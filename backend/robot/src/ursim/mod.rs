//! `surgmoe ursim`: a UR e-Series controller stand-in on real sockets, so the RTDE driver and
//! independent clients (ur_rtde) are tested end to end without a robot.
//!
//! The controller ([`controller`]) runs a kinematic UR5e at 500 Hz and **executes the URScript
//! program it is sent** ([`crate::urscript_vm`]): our servo program's register protocol, its
//! watchdog, its refusals and its `stopj` deceleration are the script's, not a copy. The safety
//! system can be put in any mode the RTDE interface reports ([`Controller::set_safety_mode`]).
//! One file per server: [`rtde_server`] (30004), [`secondary`] (30002, programs),
//! [`dashboard`] (29999).

pub mod controller;
pub mod dashboard;
mod rtde_server;
mod secondary;

use std::collections::HashMap;
use std::f64::consts::FRAC_PI_2;
use std::net::SocketAddr;
use std::sync::atomic::AtomicBool;
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::Duration;

use tokio::net::TcpListener;
use tokio::task::JoinHandle;

pub use controller::{Controller, Runtime};
pub use dashboard::dashboard_reply;

use crate::kinematics::Joints;
use crate::registers::SafetyMode;

/// The controller version the emulator reports: an e-Series (major 5), so clients allow 500 Hz.
pub const CONTROLLER_VERSION: (u32, u32, u32, u32) = (5, 21, 0, 0);
/// Highest output frequency of an e-Series controller.
pub const MAX_FREQUENCY_HZ: f64 = 500.0;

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
}

impl Default for UrSimConfig {
    fn default() -> Self {
        UrSimConfig {
            rtde_bind: SocketAddr::from(([127, 0, 0, 1], 30004)),
            secondary_bind: SocketAddr::from(([127, 0, 0, 1], 30002)),
            dashboard_bind: SocketAddr::from(([127, 0, 0, 1], 29999)),
            initial_joints: [0.0, -FRAC_PI_2, FRAC_PI_2, -FRAC_PI_2, -FRAC_PI_2, 0.0],
            tick_s: 0.002,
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
    /// Fault injection: no output packages go out while set (a half-open link).
    outputs_frozen: AtomicBool,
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
            outputs_frozen: AtomicBool::new(false),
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
                        if let Err(error) = rtde_server::serve_rtde(stream, &shared, id).await {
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
                    tokio::spawn(async move { secondary::receive_program(stream, &shared).await });
                }
            })
        };
        let dashboards = {
            let shared = Arc::clone(&shared);
            tokio::spawn(async move {
                while let Ok((stream, _)) = dashboard.accept().await {
                    let shared = Arc::clone(&shared);
                    tokio::spawn(async move {
                        if let Err(error) = dashboard::serve_dashboard(stream, &shared).await {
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

    pub fn unlock_protective_stop(&self) -> bool {
        self.shared.controller().unlock_protective_stop()
    }

    /// Puts the safety system in `mode` (any mode the RTDE interface reports).
    pub fn set_safety_mode(&self, mode: SafetyMode) {
        self.shared.controller().set_safety_mode(mode);
    }

    /// Puts the cell's three-position enabling device in (`true`) or out of its enabling
    /// position ([`Controller::set_enabling_device`]).
    pub fn set_enabling_device(&self, enabling: bool) {
        self.shared.controller().set_enabling_device(enabling);
    }

    /// The dashboard's `play`.
    pub fn play(&self) -> bool {
        self.shared.controller().play()
    }

    /// Stops (or resumes) sending output packages while every socket stays open: the driver
    /// sees a half-open link.
    pub fn freeze_outputs(&self, frozen: bool) {
        self.shared
            .outputs_frozen
            .store(frozen, std::sync::atomic::Ordering::Relaxed);
    }

    /// Runs `f` on the controller under its lock (tests).
    pub fn with_controller<T>(&self, f: impl FnOnce(&mut Controller) -> T) -> T {
        f(&mut self.shared.controller())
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

#[cfg(test)]
mod program_tests;
