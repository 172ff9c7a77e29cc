//! Starting the server: checks before binding, binding, running until shutdown.

use std::future::Future;
use std::io;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};

use axum::serve::ListenerExt as _;
use tokio::net::TcpListener;

use crate::app::{AppState, router};

/// The files `scripts/build-frontend` produces; without them the console cannot load.
pub const FRONTEND_FILES: [&str; 3] = [
    "index.html",
    "pkg/surgmoe_frontend.js",
    "pkg/surgmoe_frontend_bg.wasm",
];

/// Why the server could not start.
#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    #[error(
        "the console is not built: {missing} is missing; run scripts/build-frontend (or scripts/demo)"
    )]
    FrontendNotBuilt { missing: PathBuf },
    #[error(
        "address {addr} is already in use; stop the other server or choose another with --bind"
    )]
    AddressInUse { addr: SocketAddr },
    #[error("cannot bind {addr}")]
    Bind {
        addr: SocketAddr,
        #[source]
        source: io::Error,
    },
    #[error("the server failed")]
    Run(#[source] io::Error),
    #[error(transparent)]
    Config(#[from] crate::users::UsersError),
    #[error(transparent)]
    Audit(#[from] crate::audit::AuditError),
    #[error(transparent)]
    Tls(#[from] crate::tls::TlsError),
    #[error("cannot create the data directory {path}: {source}")]
    DataDir { path: PathBuf, source: io::Error },
    #[error(transparent)]
    Recording(#[from] crate::recording::RecordError),
}

/// The kernel's send buffer per connection. Linux grows it to megabytes for a reader that
/// stalls, which would hold seconds of video before the hub's newest-frame-wins could drop any;
/// bounded, a slow viewer falls behind in frames the hub skips, not in stale frames queued.
pub const SEND_BUFFER_BYTES: usize = 256 * 1024;

/// Socket options of an accepted connection: no Nagle delay (deadman heartbeats and their
/// answers are small) and a bounded send buffer.
pub fn tune_connection(tcp: &tokio::net::TcpStream) {
    if let Err(error) = tcp.set_nodelay(true) {
        tracing::debug!(%error, "cannot set TCP_NODELAY");
    }
    if let Err(error) = socket2::SockRef::from(tcp).set_send_buffer_size(SEND_BUFFER_BYTES) {
        tracing::debug!(%error, "cannot bound the send buffer");
    }
}

/// What `surgmoe serve` was asked to do.
#[derive(Debug, Clone)]
pub struct ServeOptions {
    pub bind: SocketAddr,
    /// Directory holding `index.html` and the built console under `pkg/`.
    pub static_dir: PathBuf,
    /// The TOML config (users and their token hashes); without one, no token is valid.
    pub config: Option<PathBuf>,
    /// Where the audit log (`audit.sqlite`) and the recordings go; `None`: nothing is kept.
    pub data_dir: Option<PathBuf>,
    /// Where `GET /api/models` looks for checkpoints.
    pub models_dir: Option<PathBuf>,
    /// Serve HTTPS and WSS with this certificate; plain HTTP without.
    pub tls: Option<crate::tls::TlsFiles>,
    /// Where roll-outs are recorded (a LeRobot v3.0 dataset); `None`: not recorded.
    pub record_dir: Option<PathBuf>,
    /// Size at which the recording's data files are split, MB.
    pub record_file_mb: u64,
    /// Further datasets the episodes API serves.
    pub datasets: Vec<PathBuf>,
}

/// The live loop a server runs: the started runtime and what it is.
#[derive(Debug)]
pub struct Live {
    pub runtime: surgmoe_runtime::live::LiveRuntime,
    pub setup: crate::hub::LiveSetup,
}

/// The audit log's file in a data directory.
pub fn audit_path(data_dir: &Path) -> PathBuf {
    data_dir.join("audit.sqlite")
}

/// A server that has checked its inputs and bound its socket, ready to run.
#[derive(Debug)]
pub struct Server {
    listener: TcpListener,
    tls: Option<std::sync::Arc<rustls::ServerConfig>>,
    state: std::sync::Arc<AppState>,
    _stop: StopOnDrop,
}

/// Stops the loop when the server goes away, run or not: the arm holds, the loop's threads are
/// joined, and the audit log is flushed.
#[derive(Debug)]
struct StopOnDrop(std::sync::Arc<AppState>);

impl Drop for StopOnDrop {
    fn drop(&mut self) {
        if let Some(hub) = self.0.hub() {
            hub.shutdown();
        }
        self.0.audit().note(
            crate::audit::AuditKind::Server,
            "server_stop",
            None,
            None,
            None,
            "stopped",
        );
        if let Some(audit) = self.0.audit().audit() {
            audit.close();
        }
    }
}

impl Server {
    /// Checks that the console is built, then binds the address (port 0 picks a free port).
    /// With `live`, the server runs that loop (the rig); without, it serves the console only.
    pub async fn bind(options: &ServeOptions, live: Option<Live>) -> Result<Server, ServeError> {
        check_frontend_built(&options.static_dir)?;
        let tls = options
            .tls
            .as_ref()
            .map(crate::tls::server_config)
            .transpose()?;
        let config = match &options.config {
            Some(path) if !path.is_file() => {
                return Err(ServeError::Config(crate::users::UsersError::Read {
                    path: path.clone(),
                    source: io::Error::new(io::ErrorKind::NotFound, "no such file"),
                }));
            }
            Some(path) => crate::users::ServerConfig::load(path)?,
            None => crate::users::ServerConfig::default(),
        };
        let listener =
            TcpListener::bind(options.bind)
                .await
                .map_err(|source| match source.kind() {
                    io::ErrorKind::AddrInUse => ServeError::AddressInUse { addr: options.bind },
                    _ => ServeError::Bind {
                        addr: options.bind,
                        source,
                    },
                })?;
        let audit = match &options.data_dir {
            Some(dir) => {
                std::fs::create_dir_all(dir).map_err(|source| ServeError::DataDir {
                    path: dir.clone(),
                    source,
                })?;
                Some(std::sync::Arc::new(crate::audit::Audit::open(
                    &audit_path(dir),
                )?))
            }
            None => None,
        };
        let trail = crate::audit::AuditTrail::new(audit);
        trail.note(
            crate::audit::AuditKind::Server,
            "server_start",
            None,
            None,
            None,
            &format!(
                "surgmoe {} on {}{}",
                crate::VERSION,
                options.bind,
                live.as_ref().map_or(String::from(" (no rig)"), |l| format!(
                    ", {:?} source, policy {}",
                    l.setup.source, l.setup.policy
                ))
            ),
        );
        let recorder = match (&options.record_dir, &live) {
            (Some(dir), Some(live)) => {
                let (recorder, recovered) = crate::recording::Recorder::open(
                    dir,
                    options.record_file_mb,
                    live.runtime.requests(),
                )?;
                for episode in recovered {
                    trail.note(
                        crate::audit::AuditKind::Server,
                        "episode_recovered",
                        None,
                        None,
                        None,
                        &format!(
                            "episode {} ({} frames) committed from what a crash left staged",
                            episode.episode_index, episode.frames
                        ),
                    );
                }
                Some(std::sync::Arc::new(recorder))
            }
            _ => None,
        };
        let hub = live
            .map(|live| crate::hub::Hub::start(live.runtime, live.setup, trail.clone(), recorder));
        let mut datasets = options.datasets.clone();
        if let Some(dir) = &options.record_dir {
            datasets.insert(0, dir.clone());
        }
        let state = AppState::with_parts(&options.static_dir, config, trail, hub)
            .with_models_dir(options.models_dir.clone())
            .with_datasets(datasets);
        Ok(Server {
            listener,
            tls,
            _stop: StopOnDrop(std::sync::Arc::clone(&state)),
            state,
        })
    }

    /// `https` with a certificate, `http` without.
    pub fn scheme(&self) -> &'static str {
        if self.tls.is_some() { "https" } else { "http" }
    }

    /// The address actually bound.
    pub fn local_addr(&self) -> Result<SocketAddr, ServeError> {
        self.listener.local_addr().map_err(ServeError::Run)
    }

    /// Serves until `shutdown` resolves, then finishes the requests in flight.
    pub async fn run(
        self,
        shutdown: impl Future<Output = ()> + Send + 'static,
    ) -> Result<(), ServeError> {
        let Server {
            listener,
            tls,
            state,
            _stop,
        } = self;
        match tls {
            Some(config) => {
                let listener =
                    crate::tls::TlsListener::new(listener, config).map_err(ServeError::Run)?;
                axum::serve(listener, router(state))
                    .with_graceful_shutdown(shutdown)
                    .await
                    .map_err(ServeError::Run)
            }
            None => axum::serve(listener.tap_io(|tcp| tune_connection(tcp)), router(state))
                .with_graceful_shutdown(shutdown)
                .await
                .map_err(ServeError::Run),
        }
    }

    /// The application state (for in-process tests).
    pub fn state(&self) -> &std::sync::Arc<AppState> {
        &self.state
    }
}

/// The console's files must exist before the server answers anyone: a page that loads without its
/// code would look alive to the OR staff while doing nothing.
pub fn check_frontend_built(static_dir: &Path) -> Result<(), ServeError> {
    match FRONTEND_FILES
        .iter()
        .map(|file| static_dir.join(file))
        .find(|path| !path.is_file())
    {
        Some(missing) => Err(ServeError::FrontendNotBuilt { missing }),
        None => Ok(()),
    }
}

/// A static directory that passes [`check_frontend_built`], for the unit tests of this crate.
#[cfg(test)]
pub(crate) fn fake_built_console() -> tempfile::TempDir {
    let dir = tempfile::tempdir().expect("temporary directory");
    std::fs::create_dir(dir.path().join("pkg")).expect("pkg directory");
    for (file, content) in FRONTEND_FILES.iter().zip([
        "<!doctype html><title>console</title>",
        "export default function init() {}",
        "\0asm",
    ]) {
        std::fs::write(dir.path().join(file), content).expect("console file");
    }
    dir
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_missing_frontend_file_is_named() {
        let dir = fake_built_console();
        assert!(check_frontend_built(dir.path()).is_ok());
        std::fs::remove_file(dir.path().join("pkg/surgmoe_frontend_bg.wasm")).unwrap();
        let error = check_frontend_built(dir.path()).unwrap_err();
        assert!(
            matches!(&error, ServeError::FrontendNotBuilt { missing } if missing.ends_with("pkg/surgmoe_frontend_bg.wasm"))
        );
        assert!(error.to_string().contains("scripts/build-frontend"));
    }

    #[tokio::test]
    async fn a_taken_port_is_a_clear_error() {
        let dir = fake_built_console();
        let first = Server::bind(
            &ServeOptions {
                bind: "127.0.0.1:0".parse().unwrap(),
                static_dir: dir.path().to_owned(),
                config: None,
                data_dir: None,
                models_dir: None,
                tls: None,
                record_dir: None,
                record_file_mb: 100,
                datasets: Vec::new(),
            },
            None,
        )
        .await
        .unwrap();
        let taken = first.local_addr().unwrap();
        let error = Server::bind(
            &ServeOptions {
                bind: taken,
                static_dir: dir.path().to_owned(),
                config: None,
                data_dir: None,
                models_dir: None,
                tls: None,
                record_dir: None,
                record_file_mb: 100,
                datasets: Vec::new(),
            },
            None,
        )
        .await
        .unwrap_err();
        assert!(matches!(error, ServeError::AddressInUse { addr } if addr == taken));
        assert!(error.to_string().contains("already in use"));
        let missing = dir.path().join("nope.toml");
        let error = Server::bind(
            &ServeOptions {
                bind: "127.0.0.1:0".parse().unwrap(),
                static_dir: dir.path().to_owned(),
                config: Some(missing),
                data_dir: None,
                models_dir: None,
                tls: None,
                record_dir: None,
                record_file_mb: 100,
                datasets: Vec::new(),
            },
            None,
        )
        .await
        .unwrap_err();
        assert!(error.to_string().contains("nope.toml"), "{error}");
    }
}
