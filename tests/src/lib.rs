//! Harness of the end-to-end tests: the real `surgmoe` binary and a real headless Chromium.

pub mod operator;
pub mod screens;

use std::net::TcpListener;
use std::path::{Path, PathBuf};
use std::process::Stdio;
use std::time::Duration;

use anyhow::{Context as _, bail, ensure};
use fantoccini::{Client, ClientBuilder};
use serde_json::json;
use tokio::io::{AsyncBufReadExt as _, BufReader};
use tokio::process::{Child, Command};

/// Chromium flags for this machine: no sandbox as root, no GPU, and nothing that phones home
/// (the network is closed, and background connections slow every start).
pub const CHROMIUM_FLAGS: &[&str] = &[
    "--headless=new",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-dev-shm-usage",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--disable-quic",
    "--no-first-run",
    "--window-size=1280,800",
    // The console's alerts sound without a gesture first (a test cannot make a real one).
    "--autoplay-policy=no-user-gesture-required",
];

/// How long a process gets to come up before the test fails.
const STARTUP_TIMEOUT: Duration = Duration::from_secs(30);

/// The repository root (this crate lives in `tests/`).
pub fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .map_or_else(|| PathBuf::from(".."), Path::to_path_buf)
}

/// LeRobot's Python, when its virtualenv is installed (`$SURGMOE_LEROBOT_PYTHON`, or
/// `~/.cache/surgmoe/lerobot-venv`): dev machines have it; CI does not (PyTorch with CUDA from
/// PyPI is 8 GB), and the checks that need it say so on stderr instead.
pub fn lerobot_python() -> Option<PathBuf> {
    std::env::var_os("SURGMOE_LEROBOT_PYTHON")
        .map(PathBuf::from)
        .or_else(|| {
            let home = std::env::var_os("HOME")?;
            Some(PathBuf::from(home).join(".cache/surgmoe/lerobot-venv/bin/python"))
        })
        .filter(|p| p.is_file())
}

/// The `surgmoe` binary of this build: `$SURGMOE_BIN`, or the one next to the test executable's
/// directory (`target/<profile>/surgmoe`), which `cargo test --workspace` builds.
pub fn surgmoe_binary() -> anyhow::Result<PathBuf> {
    if let Some(path) = std::env::var_os("SURGMOE_BIN") {
        return Ok(PathBuf::from(path));
    }
    let exe = std::env::current_exe().context("cannot locate the test executable")?;
    let profile_dir = exe
        .parent()
        .and_then(Path::parent)
        .context("test executable has no target/<profile> directory")?;
    let binary = profile_dir.join(format!("surgmoe{}", std::env::consts::EXE_SUFFIX));
    ensure!(
        binary.is_file(),
        "{} does not exist: build it with `cargo build -p surgmoe-cli` (`cargo test --workspace` does)",
        binary.display()
    );
    Ok(binary)
}

/// A free loopback port (released before it is returned, so another process can bind it).
pub fn free_port() -> anyhow::Result<u16> {
    let listener = TcpListener::bind("127.0.0.1:0").context("cannot bind a loopback port")?;
    Ok(listener.local_addr()?.port())
}

/// A running `surgmoe serve`, killed on drop.
#[derive(Debug)]
pub struct SurgmoeServer {
    child: Child,
    /// `http://127.0.0.1:PORT/`, as the server printed it.
    pub url: String,
}

impl SurgmoeServer {
    /// Starts `surgmoe serve --bind 127.0.0.1:0` on the repository's `static/` directory.
    pub async fn start() -> anyhow::Result<SurgmoeServer> {
        let static_dir = repo_root().join("static");
        ensure!(
            static_dir.join("pkg/surgmoe_frontend_bg.wasm").is_file(),
            "the console is not built: run scripts/build-frontend first"
        );
        Self::start_with(&["--static-dir", &static_dir.to_string_lossy()]).await
    }

    /// Starts `surgmoe serve --bind 127.0.0.1:0` with extra arguments, and waits for its URL.
    pub async fn start_with(args: &[&str]) -> anyhow::Result<SurgmoeServer> {
        Self::start_bound("127.0.0.1:0", args).await
    }

    /// [`SurgmoeServer::start`] on a given loopback port (a server restarted where the console
    /// knew it).
    pub async fn start_on(port: u16) -> anyhow::Result<SurgmoeServer> {
        let static_dir = repo_root().join("static");
        Self::start_bound(
            &format!("127.0.0.1:{port}"),
            &["--static-dir", &static_dir.to_string_lossy()],
        )
        .await
    }

    /// The port it listens on.
    pub fn port(&self) -> anyhow::Result<u16> {
        Ok(self
            .url
            .trim_end_matches('/')
            .rsplit(':')
            .next()
            .context("no port in the URL")?
            .parse()?)
    }

    async fn start_bound(bind: &str, args: &[&str]) -> anyhow::Result<SurgmoeServer> {
        let mut child = Command::new(surgmoe_binary()?)
            .args(["serve", "--bind", bind])
            .args(args)
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .kill_on_drop(true)
            .spawn()
            .context("cannot start surgmoe")?;
        let stdout = child.stdout.take().context("surgmoe has no stdout")?;
        let mut lines = BufReader::new(stdout).lines();
        let url = tokio::time::timeout(STARTUP_TIMEOUT, async {
            while let Some(line) = lines.next_line().await? {
                if let Some(url) = line.strip_prefix("surgmoe console: ") {
                    return Ok(url.trim().to_owned());
                }
            }
            bail!("surgmoe exited before printing its URL")
        })
        .await
        .context("surgmoe did not print its URL in time")??;
        // Keep draining stdout so the server never blocks on a full pipe.
        tokio::spawn(async move { while let Ok(Some(_)) = lines.next_line().await {} });
        Ok(SurgmoeServer { child, url })
    }

    /// `url` joined with a path such as `api/health`.
    pub fn at(&self, path: &str) -> String {
        format!("{}{}", self.url, path.trim_start_matches('/'))
    }

    /// Kills the server and waits for it to exit.
    pub async fn kill(mut self) -> anyhow::Result<()> {
        self.child.kill().await.context("cannot kill surgmoe")
    }
}

/// A running chromedriver, killed on drop.
#[derive(Debug)]
pub struct ChromeDriver {
    _child: Child,
    pub url: String,
}

impl ChromeDriver {
    /// Starts Debian's chromedriver (`$CHROMEDRIVER` or `/usr/bin/chromedriver`) on a free port.
    pub async fn start() -> anyhow::Result<ChromeDriver> {
        let program =
            std::env::var("CHROMEDRIVER").unwrap_or_else(|_| "/usr/bin/chromedriver".to_owned());
        let port = free_port()?;
        let child = Command::new(&program)
            .arg(format!("--port={port}"))
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .kill_on_drop(true)
            .spawn()
            .with_context(|| {
                format!("cannot start {program} (scripts/setup installs chromium-driver)")
            })?;
        let url = format!("http://127.0.0.1:{port}");
        let http = reqwest::Client::new();
        let ready = tokio::time::timeout(STARTUP_TIMEOUT, async {
            loop {
                if let Ok(response) = http.get(format!("{url}/status")).send().await
                    && response.status().is_success()
                {
                    return;
                }
                tokio::time::sleep(Duration::from_millis(100)).await;
            }
        })
        .await;
        ensure!(ready.is_ok(), "chromedriver did not come up on port {port}");
        Ok(ChromeDriver { _child: child, url })
    }

    /// Opens a headless Chromium session with [`CHROMIUM_FLAGS`] and a fresh profile.
    pub async fn browser(&self, profile: &Path) -> anyhow::Result<Client> {
        let binary = std::env::var("CHROMIUM").unwrap_or_else(|_| "/usr/bin/chromium".to_owned());
        let mut args: Vec<String> = CHROMIUM_FLAGS
            .iter()
            .map(|flag| (*flag).to_owned())
            .collect();
        args.push(format!("--user-data-dir={}", profile.display()));
        let capabilities = json!({
            "browserName": "chrome",
            "goog:chromeOptions": { "binary": binary, "args": args },
        });
        let serde_json::Value::Object(capabilities) = capabilities else {
            bail!("capabilities must be a JSON object");
        };
        ClientBuilder::new(hyper_util::client::legacy::connect::HttpConnector::new())
            .capabilities(capabilities)
            .connect(&self.url)
            .await
            .context("cannot open a Chromium session")
    }
}

/// Users of a test server, one per role (and a second operator), with their tokens.
#[derive(Debug)]
pub struct TestUsers {
    pub dir: tempfile::TempDir,
    pub config: PathBuf,
    pub operator: String,
    pub second_operator: String,
    pub supervisor: String,
    pub viewer: String,
}

impl TestUsers {
    /// Adds the users with the real `surgmoe users add` into a fresh config.
    pub fn create() -> anyhow::Result<TestUsers> {
        let dir = tempfile::tempdir()?;
        let config = dir.path().join("surgmoe.toml");
        let add = |name: &str, role: &str| -> anyhow::Result<String> {
            let output = std::process::Command::new(surgmoe_binary()?)
                .args(["users", "add", name, "--role", role, "--config"])
                .arg(&config)
                .output()?;
            ensure!(
                output.status.success(),
                "users add {name}: {}",
                String::from_utf8_lossy(&output.stderr)
            );
            Ok(String::from_utf8(output.stdout)?.trim().to_owned())
        };
        Ok(TestUsers {
            operator: add("olivia", "operator")?,
            second_operator: add("oscar", "operator")?,
            supervisor: add("sam", "supervisor")?,
            viewer: add("vic", "viewer")?,
            config,
            dir,
        })
    }

    pub fn data_dir(&self) -> PathBuf {
        self.dir.path().join("data")
    }
}

impl SurgmoeServer {
    /// `surgmoe serve --sim` with the scripted expert, `users`' config and a data directory.
    pub async fn start_sim(users: &TestUsers, extra: &[&str]) -> anyhow::Result<SurgmoeServer> {
        Self::start_sim_bound(users, "127.0.0.1:0", extra).await
    }

    /// [`SurgmoeServer::start_sim`] on a given loopback port (restarted where the console knew it).
    pub async fn start_sim_on(
        users: &TestUsers,
        port: u16,
        extra: &[&str],
    ) -> anyhow::Result<SurgmoeServer> {
        Self::start_sim_bound(users, &format!("127.0.0.1:{port}"), extra).await
    }

    async fn start_sim_bound(
        users: &TestUsers,
        bind: &str,
        extra: &[&str],
    ) -> anyhow::Result<SurgmoeServer> {
        let static_dir = repo_root().join("static");
        ensure!(
            static_dir.join("pkg/surgmoe_frontend_bg.wasm").is_file(),
            "the console is not built: run scripts/build-frontend first"
        );
        let mut args = vec![
            "--static-dir".to_owned(),
            static_dir.to_string_lossy().into_owned(),
            "--sim".to_owned(),
            "--config".to_owned(),
            users.config.to_string_lossy().into_owned(),
            "--data-dir".to_owned(),
            users.data_dir().to_string_lossy().into_owned(),
            // Small frames: several servers render at once on a 2-core CI machine.
            "--view-size".to_owned(),
            "128x96".to_owned(),
        ];
        // A display view for people, kept small for the same reason (twice the policy's side).
        if !extra.contains(&"--display-size") {
            args.extend(["--display-size".to_owned(), "256x192".to_owned()]);
        }
        args.extend(extra.iter().map(|a| (*a).to_owned()));
        let args: Vec<&str> = args.iter().map(String::as_str).collect();
        Self::start_bound(bind, &args).await
    }

    /// `ws://127.0.0.1:PORT/<path>`.
    pub fn ws_url(&self, path: &str) -> String {
        format!(
            "{}{}",
            self.url.replacen("http://", "ws://", 1),
            path.trim_start_matches('/')
        )
    }

    /// The server's process id (for `kill -9` tests).
    pub fn pid(&self) -> Option<u32> {
        self.child.id()
    }
}

/// What the review page needs to work on: a two-episode synthetic dataset (`surgmoe dataset
/// synth`) and a PhaseNet trained on it for a few steps (`surgmoe phasenet train`), under `dir`.
/// Returns (dataset directory, models directory holding `phasenet/`).
pub fn review_fixtures(dir: &Path) -> anyhow::Result<(PathBuf, PathBuf)> {
    let run = |args: &[&str]| -> anyhow::Result<()> {
        let output = std::process::Command::new(surgmoe_binary()?)
            .args(args)
            .output()
            .context("cannot run surgmoe")?;
        ensure!(
            output.status.success(),
            "surgmoe {}: {}",
            args.join(" "),
            String::from_utf8_lossy(&output.stderr)
        );
        Ok(())
    };
    let dataset = dir.join("synth");
    let models = dir.join("models");
    let (d, p) = (
        dataset.to_string_lossy().into_owned(),
        models.join("phasenet").to_string_lossy().into_owned(),
    );
    run(&["dataset", "synth", "--episodes", "2", "--out", &d])?;
    // A few steps: the browser tests are about the browser, not PhaseNet's accuracy.
    run(&[
        "phasenet",
        "train",
        "--steps",
        "3",
        "--batch",
        "4",
        "--validate-every",
        "3",
        "--dataset",
        &d,
        "--out",
        &p,
    ])?;
    // Saliency overlays of two frames of episode 0 by the shipped MoE-ACT, for /review.
    let checkpoint = repo_root()
        .join("models/pretrained/moe-act-small")
        .to_string_lossy()
        .into_owned();
    run(&[
        "saliency",
        "--checkpoint",
        &checkpoint,
        "--dataset",
        &d,
        "--episode",
        "0",
        "--frames",
        "2,5",
    ])?;
    Ok((dataset, models))
}

/// Evaluation trial 0 recorded under the shipped MoE-ACT and then ACT (`surgmoe eval record`):
/// a two-episode dataset `trials` under `dir` in the server's recording format, with the
/// policies' chunks and the camera's geometry, for review's predicted path and compare.
pub fn trial_recordings(dir: &Path) -> anyhow::Result<PathBuf> {
    let out = dir.join("trials");
    for policy in ["moe-act-small", "act-small"] {
        let checkpoint = repo_root().join("models/pretrained").join(policy);
        // At the lowest priority: the servers of the tests beside it run in real time.
        let output = std::process::Command::new("nice")
            .args(["-n", "19"])
            .arg(surgmoe_binary()?)
            .args(["eval", "record", "--trials", "0", "--policy"])
            .arg(&checkpoint)
            .arg("--out")
            .arg(&out)
            .output()
            .context("cannot run surgmoe")?;
        ensure!(
            output.status.success(),
            "surgmoe eval record {policy}: {}",
            String::from_utf8_lossy(&output.stderr)
        );
    }
    Ok(out)
}

/// An operator console outside the browser: holds the control lease with released heartbeats
/// every 50 ms (a lease holder silent for a second loses it) until the task is aborted.
pub async fn hold_control_lease(
    server: &SurgmoeServer,
    token: &str,
) -> anyhow::Result<tokio::task::JoinHandle<()>> {
    use futures_util::{SinkExt as _, StreamExt as _};
    use tokio_tungstenite::tungstenite::Message;
    use tokio_tungstenite::tungstenite::client::IntoClientRequest as _;
    use tokio_tungstenite::tungstenite::http::HeaderValue;
    let mut request = server.ws_url("ws/control").into_client_request()?;
    request.headers_mut().insert(
        "authorization",
        HeaderValue::from_str(&format!("Bearer {token}"))?,
    );
    let (ws, _) = tokio_tungstenite::connect_async(request).await?;
    let (mut sink, mut stream) = ws.split();
    Ok(tokio::spawn(async move {
        let mut tick = tokio::time::interval(Duration::from_millis(50));
        let mut seq = 0u64;
        loop {
            tokio::select! {
                _ = tick.tick() => {
                    seq += 1;
                    let beat = json!({"v":1,"type":"deadman","seq":seq,"held":false}).to_string();
                    if sink.send(Message::text(beat)).await.is_err() { break; }
                }
                incoming = stream.next() => if incoming.is_none() { break },
            }
        }
    }))
}

/// The audit log's rows as JSON, read with the real `surgmoe audit`.
pub fn audit_rows(users: &TestUsers) -> anyhow::Result<Vec<serde_json::Value>> {
    let output = std::process::Command::new(surgmoe_binary()?)
        .args(["audit", "--data-dir"])
        .arg(users.data_dir())
        .output()?;
    ensure!(
        output.status.success(),
        "{}",
        String::from_utf8_lossy(&output.stderr)
    );
    String::from_utf8(output.stdout)?
        .lines()
        .map(|line| Ok(serde_json::from_str(line)?))
        .collect()
}

/// Waits (10 s at most) until a row of the audit log satisfies `wanted`: the log is written
/// behind the requests, and a server killed before it wrote a row loses it.
pub async fn wait_for_audit(
    users: &TestUsers,
    what: &str,
    wanted: impl Fn(&serde_json::Value) -> bool,
) -> anyhow::Result<()> {
    let deadline = std::time::Instant::now() + Duration::from_secs(10);
    while !audit_rows(users)?.iter().any(&wanted) {
        ensure!(
            std::time::Instant::now() < deadline,
            "{what} is not in the audit log"
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    Ok(())
}

/// The audit log's (kind, code) rows.
pub fn audit_codes(users: &TestUsers) -> anyhow::Result<Vec<(String, String)>> {
    Ok(audit_rows(users)?
        .iter()
        .map(|row| {
            (
                row["kind"].as_str().unwrap_or_default().to_owned(),
                row["code"].as_str().unwrap_or_default().to_owned(),
            )
        })
        .collect())
}

/// A TCP proxy in front of a server that can freeze the picture while everything else flows: on
/// a WebSocket it passes through, it drops the server's binary messages (the stereo frames)
/// while frozen and passes every text message (telemetry, events) and everything the browser
/// sends. What a stalled video path between the server and a console looks like: the telemetry
/// stays live, the picture stops.
#[derive(Debug)]
pub struct FreezingProxy {
    /// `http://127.0.0.1:PORT/`, to open in the browser instead of the server's.
    pub url: String,
    frozen: std::sync::Arc<std::sync::atomic::AtomicBool>,
    /// Binary messages dropped so far.
    dropped: std::sync::Arc<std::sync::atomic::AtomicU64>,
    accept: tokio::task::JoinHandle<()>,
}

impl FreezingProxy {
    /// Listens on a free loopback port and forwards every connection to `server`'s address.
    pub async fn start(server: &SurgmoeServer) -> anyhow::Result<FreezingProxy> {
        let upstream = server
            .url
            .strip_prefix("http://")
            .context("the proxy speaks plain HTTP")?
            .trim_end_matches('/')
            .to_owned();
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await?;
        let url = format!("http://{}/", listener.local_addr()?);
        let frozen = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
        let dropped = std::sync::Arc::new(std::sync::atomic::AtomicU64::new(0));
        let (f, d) = (frozen.clone(), dropped.clone());
        let accept = tokio::spawn(async move {
            // The relays live in the accept task's set: aborting it (the drop) ends them all.
            let mut relays = tokio::task::JoinSet::new();
            while let Ok((client, _)) = listener.accept().await {
                let (upstream, frozen, dropped) = (upstream.clone(), f.clone(), d.clone());
                relays.spawn(async move {
                    if let Ok(server) = tokio::net::TcpStream::connect(&upstream).await {
                        let _ = Self::relay(client, server, &frozen, &dropped).await;
                    }
                });
            }
        });
        Ok(FreezingProxy {
            url,
            frozen,
            dropped,
            accept,
        })
    }

    /// `url` joined with a path such as `supervise`.
    pub fn at(&self, path: &str) -> String {
        format!("{}{}", self.url, path.trim_start_matches('/'))
    }

    pub fn set_frozen(&self, frozen: bool) {
        self.frozen
            .store(frozen, std::sync::atomic::Ordering::Release);
    }

    pub fn dropped(&self) -> u64 {
        self.dropped.load(std::sync::atomic::Ordering::Acquire)
    }

    async fn relay(
        client: tokio::net::TcpStream,
        server: tokio::net::TcpStream,
        frozen: &std::sync::atomic::AtomicBool,
        dropped: &std::sync::atomic::AtomicU64,
    ) -> anyhow::Result<()> {
        use tokio::io::{AsyncReadExt as _, AsyncWriteExt as _};
        let (mut client_read, mut client_write) = client.into_split();
        let (mut server_read, mut server_write) = server.into_split();
        let upward = async move {
            let _ = tokio::io::copy(&mut client_read, &mut server_write).await;
            let _ = server_write.shutdown().await;
        };
        let downward = async move {
            let mut pending: Vec<u8> = Vec::new();
            let mut buffer = vec![0u8; 64 * 1024];
            // Until a `101` response has ended, bytes pass as they are (HTTP).
            let mut websocket = false;
            let mut decided = false;
            let mut upgraded = false;
            // Whether the message whose fragments are arriving is being dropped.
            let mut dropping = false;
            loop {
                let n = server_read.read(&mut buffer).await?;
                if n == 0 {
                    break;
                }
                pending.extend_from_slice(&buffer[..n]);
                if !decided {
                    if pending.len() < 12 && !pending.contains(&b'\n') {
                        continue;
                    }
                    websocket = pending.starts_with(b"HTTP/1.1 101");
                    decided = true;
                }
                if !websocket {
                    client_write.write_all(&pending).await?;
                    pending.clear();
                    continue;
                }
                let mut out = Vec::new();
                if !upgraded {
                    // The 101's headers pass once; frames follow them.
                    let Some(end) = pending.windows(4).position(|w| w == b"\r\n\r\n") else {
                        continue;
                    };
                    let headers = &pending[..end];
                    ensure!(
                        !headers
                            .windows(10)
                            .any(|w| w.eq_ignore_ascii_case(b"extensions")),
                        "a compressed WebSocket cannot have messages dropped"
                    );
                    out.extend_from_slice(&pending[..end + 4]);
                    pending.drain(..end + 4);
                    upgraded = true;
                }
                let mut at = 0;
                // Frames: FIN/opcode byte, length (7 bits, or 16 or 64 more), unmasked payload.
                while let Some((header, length)) = frame_size(&pending[at..]) {
                    let frame = &pending[at..at + header + length];
                    let opcode = frame[0] & 0x0f;
                    match opcode {
                        0x2 => dropping = frozen.load(std::sync::atomic::Ordering::Acquire),
                        0x1 => dropping = false,
                        _ => {}
                    }
                    let control = opcode >= 0x8;
                    if dropping && !control {
                        if frame[0] & 0x80 != 0 {
                            dropped.fetch_add(1, std::sync::atomic::Ordering::AcqRel);
                        }
                    } else {
                        out.extend_from_slice(frame);
                    }
                    at += header + length;
                }
                pending.drain(..at);
                client_write.write_all(&out).await?;
            }
            anyhow::Ok(())
        };
        let (_, down) = tokio::join!(upward, downward);
        down
    }
}

/// The header and payload lengths of the WebSocket frame at the start of `bytes` (a server's:
/// unmasked), once all of it is there.
fn frame_size(bytes: &[u8]) -> Option<(usize, usize)> {
    let short = usize::from(*bytes.get(1)? & 0x7f);
    let (header, length) = match short {
        126 => (
            4,
            usize::from(u16::from_be_bytes([*bytes.get(2)?, *bytes.get(3)?])),
        ),
        127 => {
            let raw: [u8; 8] = bytes.get(2..10)?.try_into().ok()?;
            (10, usize::try_from(u64::from_be_bytes(raw)).ok()?)
        }
        n => (2, n),
    };
    (bytes.len() >= header + length).then_some((header, length))
}

impl Drop for FreezingProxy {
    fn drop(&mut self) {
        self.accept.abort();
    }
}

/// axe-core's browser bundle, installed by `scripts/setup` from the npm registry.
pub fn axe_script() -> anyhow::Result<String> {
    let npm = std::env::var_os("SURGMOE_NPM").map_or_else(
        || PathBuf::from(std::env::var_os("HOME").unwrap_or_default()).join(".cache/surgmoe/npm"),
        PathBuf::from,
    );
    let path = npm.join("node_modules/axe-core/axe.min.js");
    std::fs::read_to_string(&path)
        .with_context(|| format!("{} is missing: run scripts/setup", path.display()))
}

/// Runs axe-core on the page `browser` shows and returns its violations whose impact is serious
/// or critical, each as "rule (impact): help — the first elements it found".
pub async fn accessibility_violations(browser: &Client) -> anyhow::Result<Vec<String>> {
    browser.execute(&axe_script()?, vec![]).await?;
    let found = browser
        .execute_async(
            "const done = arguments[arguments.length - 1];
             axe.run(document, {resultTypes: ['violations']})
                .then(r => done(r.violations.map(v => ({
                    id: v.id, impact: v.impact, help: v.help,
                    nodes: v.nodes.slice(0, 3).map(n => n.target.join(' '))}))))
                .catch(e => done({error: String(e)}));",
            vec![],
        )
        .await?;
    if let Some(error) = found.get("error") {
        bail!("axe-core failed: {error}");
    }
    let violations = found.as_array().context("axe-core returned no list")?;
    Ok(violations
        .iter()
        .filter(|v| matches!(v["impact"].as_str(), Some("serious" | "critical")))
        .map(|v| {
            format!(
                "{} ({}): {} — {}",
                v["id"].as_str().unwrap_or_default(),
                v["impact"].as_str().unwrap_or_default(),
                v["help"].as_str().unwrap_or_default(),
                v["nodes"]
            )
        })
        .collect())
}
