//! Starting the server: checks before binding, binding, running until shutdown.

use std::future::Future;
use std::io;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};

use tokio::net::TcpListener;

use crate::app::router;
use crate::state::AppState;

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
    Flags(#[from] crate::flags::FlagsError),
    #[error(transparent)]
    Tls(#[from] crate::tls::TlsError),
    #[error("cannot create the data directory {path}: {source}")]
    DataDir { path: PathBuf, source: io::Error },
    #[error(transparent)]
    Recording(#[from] crate::recording::RecordError),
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
    /// The recording keeps the display view as well as the policy's input.
    pub record_display: bool,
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
        let (audit, flags) = match &options.data_dir {
            Some(dir) => {
                std::fs::create_dir_all(dir).map_err(|source| ServeError::DataDir {
                    path: dir.clone(),
                    source,
                })?;
                (
                    Some(std::sync::Arc::new(crate::audit::Audit::open(
                        &audit_path(dir),
                    )?)),
                    Some(crate::flags::Flags::open(&crate::flags::flags_path(dir))?),
                )
            }
            None => (None, None),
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
                    ", {:?} source, policy {}, deadman {}",
                    l.setup.source,
                    l.setup.policy,
                    l.setup.deadman.name()
                ))
            ),
        );
        let recorder = match (&options.record_dir, &live) {
            (Some(dir), Some(live)) => {
                let (recorder, recovered) = crate::recording::Recorder::open(
                    dir,
                    options.record_file_mb,
                    options.record_display,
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
            .with_datasets(datasets)
            .with_flags(flags);
        if let Some(path) = &options.config {
            tokio::spawn(follow_config(std::sync::Arc::clone(&state), path.clone()));
        }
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
        crate::connection::serve(
            listener,
            tls,
            router(state),
            crate::connection::ConnectionLimits::default(),
            shutdown,
        )
        .await;
        Ok(())
    }

    /// The application state (for in-process tests).
    pub fn state(&self) -> &std::sync::Arc<AppState> {
        &self.state
    }
}

/// How often the config file is checked for a change (`users add`/`remove` on a running server).
pub const CONFIG_POLL: std::time::Duration = std::time::Duration::from_millis(250);

/// Reloads the users when the config file changes (its modification time, size or inode): a
/// removed user's token is refused within [`CONFIG_POLL`] plus a load. A file that no longer
/// loads keeps the users as they were (audited), so a half-written edit locks no one out.
async fn follow_config(state: std::sync::Arc<AppState>, path: PathBuf) {
    let stamp = |path: &Path| {
        std::fs::metadata(path).ok().map(|m| {
            use std::os::unix::fs::MetadataExt as _;
            (m.modified().ok(), m.len(), m.ino())
        })
    };
    let mut seen = stamp(&path);
    let mut tick = tokio::time::interval(CONFIG_POLL);
    loop {
        tick.tick().await;
        let now = stamp(&path);
        if now == seen {
            continue;
        }
        seen = now;
        let loaded = {
            let path = path.clone();
            tokio::task::spawn_blocking(move || crate::users::ServerConfig::load(&path)).await
        };
        match loaded {
            Ok(Ok(config)) => {
                state.replace_config(config);
                state.audit().note(
                    crate::audit::AuditKind::Server,
                    "config_reloaded",
                    None,
                    None,
                    None,
                    &path.display().to_string(),
                );
            }
            Ok(Err(error)) => {
                tracing::error!(%error, "the changed config does not load; the users stay as they were");
                state.audit().note(
                    crate::audit::AuditKind::Server,
                    "config_reload_failed",
                    None,
                    None,
                    None,
                    &error.to_string(),
                );
            }
            Err(_) => {}
        }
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
                record_display: false,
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
                record_display: false,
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
                record_display: false,
                datasets: Vec::new(),
            },
            None,
        )
        .await
        .unwrap_err();
        assert!(error.to_string().contains("nope.toml"), "{error}");
    }
}

/// HTTPS and WSS through [`Server`] with a configured certificate (the TLS layer's own checks
/// are in `tls.rs`).
#[cfg(test)]
mod tls_tests {
    use std::net::SocketAddr;
    use std::sync::Arc;
    use std::time::Duration;

    use tokio::net::TcpStream;

    use super::*;
    use crate::tls::{TlsFiles, provider};
    use futures_util::StreamExt as _;
    use surgmoe_runtime::live::{LiveOptions, LiveRuntime};
    use surgmoe_runtime::phantom::{LiveEpisodes, PhantomRig};
    use surgmoe_runtime::policy::{PolicySource, PolicyStage};
    use surgmoe_shared::message::Role;
    use tokio::io::{AsyncReadExt as _, AsyncWriteExt as _};
    use tokio_tungstenite::tungstenite::client::IntoClientRequest as _;
    use tokio_tungstenite::tungstenite::http::HeaderValue;

    fn client_config(cert: &rcgen::Certificate) -> Arc<rustls::ClientConfig> {
        let mut roots = rustls::RootCertStore::empty();
        roots.add(cert.der().clone()).unwrap();
        let provider = provider();
        Arc::new(
            rustls::ClientConfig::builder_with_provider(provider)
                .with_safe_default_protocol_versions()
                .unwrap()
                .with_root_certificates(roots)
                .with_no_client_auth(),
        )
    }

    async fn connect(
        addr: SocketAddr,
        config: &Arc<rustls::ClientConfig>,
    ) -> tokio_rustls::client::TlsStream<TcpStream> {
        let tcp = TcpStream::connect(addr).await.unwrap();
        tokio_rustls::TlsConnector::from(Arc::clone(config))
            .connect("localhost".try_into().unwrap(), tcp)
            .await
            .unwrap()
    }

    #[tokio::test]
    async fn https_and_wss_work_with_a_configured_certificate() {
        let dir = fake_built_console();
        let certified = rcgen::generate_simple_self_signed(vec!["localhost".to_owned()]).unwrap();
        let files = TlsFiles {
            cert: dir.path().join("cert.pem"),
            key: dir.path().join("key.pem"),
        };
        std::fs::write(&files.cert, certified.cert.pem()).unwrap();
        std::fs::write(&files.key, certified.signing_key.serialize_pem()).unwrap();
        let mut config = crate::users::ServerConfig::default();
        let token = config.add("vic", Role::Viewer).unwrap();
        let config_path = dir.path().join("surgmoe.toml");
        config.save(&config_path).unwrap();
        // The phantom with the scripted expert: the stream has a live loop behind it.
        let stage = PolicyStage::new(&PolicySource::Expert, 7).unwrap();
        let rig = PhantomRig::live(
            LiveEpisodes {
                condition: surgmoe_sim::scene::Condition::Id,
                seed: 0,
            },
            None,
            true,
        )
        .unwrap();
        let runtime = LiveRuntime::start(Box::new(rig), stage, &LiveOptions::default()).unwrap();
        let live = Live {
            runtime,
            setup: crate::hub::LiveSetup {
                source: surgmoe_shared::rest::StereoSourceKind::Sim,
                policy: "expert".to_owned(),
                policy_kind: "expert".to_owned(),
                policy_path: None,
                left_eye: None,
                deadman: surgmoe_shared::rest::DeadmanKind::Software,
                stream_fps: 30,
                stream_h264: true,
            },
        };
        let server = Server::bind(
            &ServeOptions {
                bind: "127.0.0.1:0".parse().unwrap(),
                static_dir: dir.path().to_owned(),
                config: Some(config_path),
                data_dir: None,
                models_dir: None,
                tls: Some(files.clone()),
                record_dir: None,
                record_file_mb: 100,
                record_display: false,
                datasets: Vec::new(),
            },
            Some(live),
        )
        .await
        .unwrap();
        assert_eq!(server.scheme(), "https");
        let addr = server.local_addr().unwrap();
        let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
        let serving = tokio::spawn(server.run(async {
            let _ = stopped.await;
        }));
        let client = client_config(&certified.cert);

        // HTTPS.
        let mut tls = connect(addr, &client).await;
        tls.write_all(b"GET /api/health HTTP/1.1\r\nhost: localhost\r\nconnection: close\r\n\r\n")
            .await
            .unwrap();
        let mut response = String::new();
        tls.read_to_string(&mut response).await.unwrap();
        assert!(response.starts_with("HTTP/1.1 200"), "{response}");
        assert!(response.contains("\"status\":\"ok\""), "{response}");

        // WSS: the upgrade and the first message travel through TLS.
        let tls = connect(addr, &client).await;
        let mut request = "wss://localhost/ws/stream".into_client_request().unwrap();
        request.headers_mut().insert(
            "authorization",
            HeaderValue::from_str(&format!("Bearer {token}")).unwrap(),
        );
        let (mut ws, _) = tokio_tungstenite::client_async(request, tls).await.unwrap();
        let hello = ws.next().await.unwrap().unwrap();
        assert!(
            hello.to_text().unwrap().contains("\"type\":\"hello\""),
            "{hello}"
        );

        // Plain HTTP to the TLS port gets no answer, and the server keeps serving.
        let mut plain = TcpStream::connect(addr).await.unwrap();
        plain
            .write_all(b"GET /api/health HTTP/1.1\r\nhost: x\r\n\r\n")
            .await
            .unwrap();
        let mut buf = [0u8; 64];
        let read = tokio::time::timeout(Duration::from_secs(5), plain.read(&mut buf)).await;
        assert!(
            !matches!(read, Ok(Ok(n)) if buf[..n].starts_with(b"HTTP/1.1 200")),
            "plain HTTP was answered"
        );
        let mut again = connect(addr, &client).await;
        again
            .write_all(b"GET /api/health HTTP/1.1\r\nhost: localhost\r\nconnection: close\r\n\r\n")
            .await
            .unwrap();
        let mut response = String::new();
        again.read_to_string(&mut response).await.unwrap();
        assert!(response.starts_with("HTTP/1.1 200"), "{response}");
        drop(ws);
        let _ = stop.send(());
        serving.await.unwrap().unwrap();
    }
}
