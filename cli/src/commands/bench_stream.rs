//! `surgmoe bench stream`: many `/ws/stream` viewers on a live server, measured from outside.
//!
//! The server is a child process (`surgmoe serve --sim`), so its CPU time is its own: the bench
//! reads it from `/proc/<pid>/stat`. An operator connection keeps a roll-out approved with the
//! deadman pressed (a new roll-out whenever one ends), so the loop moves the whole time. The
//! viewers count frames and bytes; the server's own counters (servo cycles, missed deadlines,
//! frames skipped per client) come from `/metrics` at the end. Numbers are printed, never asserted.
//!
//! `--auth-flood N` attacks the server meanwhile: N concurrent loopback clients send REST
//! requests with bad tokens (the viewer's name, a wrong secret: each one a candidate for an argon2
//! verification) back to back for the whole run, and the bench reports what they were answered
//! beside the loop's figures. The server runs with its audit log (`--data-dir`), as on the robot.
//!
//! `--video h264 --max-kbps N` has every viewer ask for H.264 instead of JPEG. Each viewer also
//! times each picture from its capture (the stamp in its header, the server's wall clock on this
//! machine) to its arrival: what encoding and the socket add, without the client's decoding.

use std::path::PathBuf;
use std::process::Stdio;
use std::sync::Arc;
use std::sync::Mutex;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};

use anyhow::{Context as _, bail};
use futures_util::{SinkExt as _, StreamExt as _};
use serde_json::{Value, json};
use surgmoe_server::users::ServerConfig;
use surgmoe_shared::message::Role;
use tokio::io::{AsyncBufReadExt as _, BufReader};
use tokio_tungstenite::tungstenite::Message;
use tokio_tungstenite::tungstenite::client::IntoClientRequest as _;
use tokio_tungstenite::tungstenite::http::HeaderValue;

#[derive(Debug, Default)]
struct ViewerCounts {
    frames: AtomicU64,
    bytes: AtomicU64,
    telemetry: AtomicU64,
    /// Capture-to-arrival of each picture in the measured window, ms.
    latency_ms: Mutex<Vec<f64>>,
    measuring: AtomicBool,
}

/// What `surgmoe bench stream` runs.
#[derive(Debug, Clone)]
pub(crate) struct StreamBench {
    pub(crate) viewers: usize,
    pub(crate) duration_s: f64,
    pub(crate) policy: String,
    pub(crate) static_dir: PathBuf,
    pub(crate) auth_flood: usize,
    pub(crate) video: String,
    pub(crate) max_kbps: Option<u32>,
    pub(crate) display_size: Option<String>,
}

/// The capture stamp of a stream message (JPEG or H.264: both headers keep it at byte 16).
fn capture_stamp_us(bytes: &[u8]) -> Option<u64> {
    if let Ok(frame) = surgmoe_shared::StereoFrame::decode(bytes) {
        return Some(frame.timestamp_us);
    }
    surgmoe_shared::StereoVideoFrame::decode(bytes)
        .ok()
        .map(|frame| frame.timestamp_us)
}

fn unix_us() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_micros() as u64)
}

fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    sorted[((sorted.len() - 1) as f64 * q).round() as usize]
}

fn clock_ticks_per_s() -> f64 {
    // sysconf(_SC_CLK_TCK) is 100 on every Linux the project runs on.
    100.0
}

/// utime + stime of a process, seconds.
fn cpu_seconds(pid: u32) -> anyhow::Result<f64> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat"))
        .with_context(|| format!("cannot read /proc/{pid}/stat"))?;
    // The command name may contain spaces; the fields after its closing parenthesis do not.
    let after = stat
        .rsplit_once(')')
        .map(|(_, rest)| rest)
        .context("bad stat")?;
    let fields: Vec<&str> = after.split_whitespace().collect();
    let ticks = |i: usize| -> anyhow::Result<f64> {
        Ok(fields.get(i).context("short stat")?.parse::<f64>()?)
    };
    // After the name: state is field 0, utime 11, stime 12.
    Ok((ticks(11)? + ticks(12)?) / clock_ticks_per_s())
}

async fn ws(
    url: &str,
    token: &str,
) -> anyhow::Result<
    tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>>,
> {
    let mut request = url.into_client_request()?;
    request.headers_mut().insert(
        "authorization",
        HeaderValue::from_str(&format!("Bearer {token}"))?,
    );
    Ok(tokio_tungstenite::connect_async(request).await?.0)
}

pub(crate) fn bench_stream(bench: &StreamBench) -> anyhow::Result<()> {
    let tokio = tokio::runtime::Runtime::new().context("cannot start the async runtime")?;
    tokio.block_on(run(bench))
}

/// What the flood's requests were answered, by status.
#[derive(Debug, Default)]
struct FloodCounts {
    sent: AtomicU64,
    unauthorized: AtomicU64,
    rate_limited: AtomicU64,
    busy: AtomicU64,
    other: AtomicU64,
    failed: AtomicU64,
}

/// One attacking client: bad tokens back to back until `stop`.
async fn flood(base: String, counts: Arc<FloodCounts>, stop: Arc<AtomicBool>, client: usize) {
    let http = reqwest::Client::new();
    let mut i = 0u64;
    while !stop.load(Ordering::Relaxed) {
        i += 1;
        // A real user's name with a wrong secret: past the rate limit, each would be verified.
        let token = format!("smt_bench-viewer_{client:08x}{i:056x}");
        counts.sent.fetch_add(1, Ordering::Relaxed);
        let answer = http
            .get(format!("{base}api/rollouts"))
            .bearer_auth(&token)
            .send()
            .await;
        let bucket = match answer.map(|r| r.status().as_u16()) {
            Ok(401) => &counts.unauthorized,
            Ok(429) => &counts.rate_limited,
            Ok(503) => &counts.busy,
            Ok(_) => &counts.other,
            Err(_) => &counts.failed,
        };
        bucket.fetch_add(1, Ordering::Relaxed);
    }
}

async fn run(bench: &StreamBench) -> anyhow::Result<()> {
    let (viewers, duration_s, policy, auth_flood) = (
        bench.viewers,
        bench.duration_s,
        bench.policy.as_str(),
        bench.auth_flood,
    );
    let query = surgmoe_shared::video::StreamQuery {
        video: match bench.video.as_str() {
            "jpeg" => surgmoe_shared::video::VideoCodec::Jpeg,
            "h264" => surgmoe_shared::video::VideoCodec::H264,
            other => bail!("--video {other}: jpeg or h264"),
        },
        max_kbps: bench.max_kbps,
    };
    let settled = query.settle()?;
    let dir = tempfile::tempdir()?;
    let config_path = dir.path().join("surgmoe.toml");
    let mut config = ServerConfig::default();
    let operator = config.add("bench-operator", Role::Operator)?;
    let viewer = config.add("bench-viewer", Role::Viewer)?;
    config.save(&config_path)?;
    let mut child = tokio::process::Command::new(std::env::current_exe()?)
        .args([
            "serve",
            "--sim",
            "--bind",
            "127.0.0.1:0",
            "--policy",
            policy,
            // As the robot runs it: the loop's threads at real-time priority where allowed.
            "--realtime",
            "on",
        ])
        .arg("--config")
        .arg(&config_path)
        .arg("--static-dir")
        .arg(&bench.static_dir)
        .args(
            bench
                .display_size
                .as_ref()
                .map(|size| ["--display-size", size.as_str()])
                .into_iter()
                .flatten(),
        )
        // Recorded and audited, as every roll-out on the robot is.
        .arg("--record-dir")
        .arg(dir.path().join("recordings"))
        .arg("--data-dir")
        .arg(dir.path().join("data"))
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .kill_on_drop(true)
        .spawn()
        .context("cannot start surgmoe serve")?;
    let pid = child.id().context("the server has no pid")?;
    let mut lines = BufReader::new(child.stdout.take().context("no stdout")?).lines();
    let base = tokio::time::timeout(Duration::from_secs(60), async {
        while let Some(line) = lines.next_line().await? {
            if let Some(url) = line.strip_prefix("surgmoe console: ") {
                return Ok(url.trim().to_owned());
            }
        }
        bail!("the server exited before printing its URL")
    })
    .await
    .context("the server did not come up in 60 s")??;
    tokio::spawn(async move { while let Ok(Some(_)) = lines.next_line().await {} });
    let ws_base = base.replacen("http://", "ws://", 1);
    let http = reqwest::Client::new();

    // The operator keeps the loop moving: approve, press; a new roll-out whenever one ends.
    let stop = Arc::new(AtomicBool::new(false));
    let rollouts = Arc::new(AtomicU64::new(0));
    let operator_task = {
        let (stop, rollouts, http, base) = (
            Arc::clone(&stop),
            Arc::clone(&rollouts),
            http.clone(),
            base.clone(),
        );
        let mut control = ws(&format!("{ws_base}ws/control"), &operator).await?;
        let operator = operator.clone();
        tokio::spawn(async move {
            let mut seq = 0u64;
            let mut tick = tokio::time::interval(Duration::from_millis(50));
            let mut current: Option<String> = None;
            let mut press_at = Instant::now();
            let mut checks = 0u64;
            while !stop.load(Ordering::Relaxed) {
                tick.tick().await;
                checks += 1;
                let live = match &current {
                    // Asked once a second: the bench should not load the server it measures.
                    Some(_) if !checks.is_multiple_of(20) => true,
                    Some(id) => match http
                        .get(format!("{base}api/rollouts/{id}"))
                        .bearer_auth(&operator)
                        .send()
                        .await
                    {
                        Ok(response) => response.json::<Value>().await.map_or(true, |s| {
                            !matches!(
                                s["state"].as_str(),
                                Some("completed" | "aborted" | "faulted")
                            )
                        }),
                        Err(_) => true,
                    },
                    None => false,
                };
                if !live {
                    let created = http
                        .post(format!("{base}api/rollouts"))
                        .bearer_auth(&operator)
                        .json(&json!({"source":"sim"}))
                        .send()
                        .await;
                    if let Ok(response) = created
                        && let Ok(status) = response.json::<Value>().await
                        && let Some(id) = status["id"].as_str()
                    {
                        current = Some(id.to_owned());
                        rollouts.fetch_add(1, Ordering::Relaxed);
                        let approve = json!({"v":1,"type":"approve","request_id":seq,"rollout_id":id,"approval_id":1});
                        let _ = control.send(Message::text(approve.to_string())).await;
                        press_at = Instant::now() + Duration::from_millis(200);
                    }
                }
                seq += 1;
                // Released until the press time, then pressed: a fresh edge for every roll-out.
                let held = Instant::now() >= press_at;
                let beat = json!({"v":1,"type":"deadman","seq":seq,"held":held});
                if control.send(Message::text(beat.to_string())).await.is_err() {
                    break;
                }
                // Drain acks and errors without blocking.
                while let Some(Some(Ok(_))) = futures_util::FutureExt::now_or_never(control.next())
                {
                }
            }
        })
    };

    let counts: Vec<Arc<ViewerCounts>> = (0..viewers)
        .map(|_| Arc::new(ViewerCounts::default()))
        .collect();
    let mut viewer_tasks = Vec::new();
    for count in &counts {
        let mut socket = ws(&format!("{ws_base}ws/stream?{}", query.to_query()), &viewer).await?;
        let (count, stop) = (Arc::clone(count), Arc::clone(&stop));
        viewer_tasks.push(tokio::spawn(async move {
            while !stop.load(Ordering::Relaxed) {
                match tokio::time::timeout(Duration::from_millis(500), socket.next()).await {
                    Ok(Some(Ok(Message::Binary(bytes)))) => {
                        count.frames.fetch_add(1, Ordering::Relaxed);
                        count.bytes.fetch_add(bytes.len() as u64, Ordering::Relaxed);
                        if count.measuring.load(Ordering::Relaxed)
                            && let Some(stamp) = capture_stamp_us(&bytes)
                        {
                            let ms = unix_us().saturating_sub(stamp) as f64 / 1e3;
                            count
                                .latency_ms
                                .lock()
                                .unwrap_or_else(std::sync::PoisonError::into_inner)
                                .push(ms);
                        }
                    }
                    Ok(Some(Ok(Message::Text(text)))) => {
                        if text.as_str().contains("\"type\":\"telemetry\"") {
                            count.telemetry.fetch_add(1, Ordering::Relaxed);
                        }
                    }
                    Ok(Some(Ok(_))) | Err(_) => {}
                    Ok(Some(Err(_)) | None) => break,
                }
            }
        }));
    }
    let flood_counts = Arc::new(FloodCounts::default());
    let flood_tasks: Vec<_> = (0..auth_flood)
        .map(|client| {
            tokio::spawn(flood(
                base.clone(),
                Arc::clone(&flood_counts),
                Arc::clone(&stop),
                client,
            ))
        })
        .collect();
    // Warm-up, then the measured window.
    tokio::time::sleep(Duration::from_secs(3)).await;
    let flood_before = flood_counts.sent.load(Ordering::Relaxed);
    let before: Vec<(u64, u64, u64)> = counts
        .iter()
        .map(|c| {
            (
                c.frames.load(Ordering::Relaxed),
                c.bytes.load(Ordering::Relaxed),
                c.telemetry.load(Ordering::Relaxed),
            )
        })
        .collect();
    for count in &counts {
        count.measuring.store(true, Ordering::Relaxed);
    }
    let metrics_before = scrape(&http, &base, &viewer).await?;
    let cpu_before = cpu_seconds(pid)?;
    let started = Instant::now();
    eprintln!("bench stream: {viewers} viewers for {duration_s} s (policy {policy})");
    tokio::time::sleep(Duration::from_secs_f64(duration_s)).await;
    let wall = started.elapsed().as_secs_f64();
    let flood_sent = flood_counts.sent.load(Ordering::Relaxed) - flood_before;
    let cpu = cpu_seconds(pid)? - cpu_before;
    let metrics_after = scrape(&http, &base, &viewer).await?;
    let per_viewer: Vec<(f64, f64, f64)> = counts
        .iter()
        .zip(&before)
        .map(|(c, (f, b, t))| {
            (
                (c.frames.load(Ordering::Relaxed) - f) as f64 / wall,
                (c.bytes.load(Ordering::Relaxed) - b) as f64 / wall,
                (c.telemetry.load(Ordering::Relaxed) - t) as f64 / wall,
            )
        })
        .collect();
    stop.store(true, Ordering::Relaxed);
    let _ = operator_task.await;
    for task in viewer_tasks.into_iter().chain(flood_tasks) {
        let _ = task.await;
    }
    let _ = child.kill().await;
    let fps: Vec<f64> = per_viewer.iter().map(|v| v.0).collect();
    let delta = |name: &str| metric(&metrics_after, name) - metric(&metrics_before, name);
    let encoded_fps = delta("surgmoe_stream_frames_encoded_total") / wall;
    let units_fps = delta("surgmoe_stream_video_units_encoded_total") / wall;
    let mut latencies: Vec<f64> = counts
        .iter()
        .flat_map(|c| {
            c.latency_ms
                .lock()
                .unwrap_or_else(std::sync::PoisonError::into_inner)
                .clone()
        })
        .collect();
    latencies.sort_by(f64::total_cmp);
    let kbps: Vec<f64> = per_viewer.iter().map(|v| v.1 * 8.0 / 1000.0).collect();
    let cores = std::thread::available_parallelism().map_or(1, std::num::NonZeroUsize::get);
    println!(
        "{}",
        serde_json::to_string_pretty(&json!({
            "viewers": viewers,
            "policy": policy,
            "duration_s": wall,
            "rollouts_started": rollouts.load(Ordering::Relaxed),
            "video": settled,
            "frames_encoded_per_s": encoded_fps,
            "h264_units_encoded_per_s": units_fps,
            "encode_ms_mean": {
                "jpeg_both_eyes": delta("surgmoe_stream_encode_seconds_sum{codec=\"jpeg\"}") * 1e3
                    / delta("surgmoe_stream_encode_seconds_count{codec=\"jpeg\"}"),
                "h264_all_rungs": delta("surgmoe_stream_encode_seconds_sum{codec=\"h264\"}") * 1e3
                    / delta("surgmoe_stream_encode_seconds_count{codec=\"h264\"}"),
            },
            "viewer_kbit_per_s": {
                "min": kbps.iter().copied().fold(f64::INFINITY, f64::min),
                "mean": kbps.iter().sum::<f64>() / kbps.len().max(1) as f64,
                "max": kbps.iter().copied().fold(0.0, f64::max),
            },
            "capture_to_arrival_ms": {
                "p50": percentile(&latencies, 0.5),
                "p90": percentile(&latencies, 0.9),
                "p99": percentile(&latencies, 0.99),
                "max": latencies.last().copied().unwrap_or(f64::NAN),
                "pictures": latencies.len(),
            },
            "viewer_frames_per_s": {
                "min": fps.iter().copied().fold(f64::INFINITY, f64::min),
                "mean": fps.iter().sum::<f64>() / fps.len().max(1) as f64,
                "max": fps.iter().copied().fold(0.0, f64::max),
            },
            "viewer_kib_per_s_mean": per_viewer.iter().map(|v| v.1).sum::<f64>() / per_viewer.len().max(1) as f64 / 1024.0,
            "viewer_telemetry_per_s_mean": per_viewer.iter().map(|v| v.2).sum::<f64>() / per_viewer.len().max(1) as f64,
            "frames_skipped_all_viewers": delta("surgmoe_stream_frames_dropped_total"),
            "frames_not_encoded": delta("surgmoe_stream_frames_not_encoded_total"),
            "servo_cycles": delta("surgmoe_servo_cycles_total"),
            "servo_deadline_misses": delta("surgmoe_servo_deadline_misses_total"),
            "servo_lateness_max_s": metric(&metrics_after, "surgmoe_servo_lateness_max_seconds"),
            "servo_realtime": metric(&metrics_after, "surgmoe_thread_realtime{thread=\"servo\"}"),
            "policy_realtime": metric(&metrics_after, "surgmoe_thread_realtime{thread=\"policy\"}"),
            "recorded_episodes": metric(&metrics_after, "surgmoe_recording_episodes_total"),
            "recorder_frames_dropped": metric(&metrics_after, "surgmoe_recording_frames_dropped_total"),
            "auth_flood": {
                "clients": auth_flood,
                "requests_per_s": flood_sent as f64 / wall,
                "answered_401": flood_counts.unauthorized.load(Ordering::Relaxed),
                "answered_429": flood_counts.rate_limited.load(Ordering::Relaxed),
                "answered_503": flood_counts.busy.load(Ordering::Relaxed),
                "answered_other": flood_counts.other.load(Ordering::Relaxed),
                "transport_errors": flood_counts.failed.load(Ordering::Relaxed),
                "server_rate_limited": delta("surgmoe_auth_rate_limited_total"),
                "audit_entries_written": delta("surgmoe_audit_entries_total"),
                "audit_entries_shed": delta("surgmoe_audit_shed_total"),
                "audit_entries_lost": delta("surgmoe_audit_failures_total"),
            },
            "server_cpu_core_share": cpu / wall,
            "server_cpu_machine_share": cpu / wall / cores as f64,
            "cores": cores,
        }))?
    );
    Ok(())
}

async fn scrape(http: &reqwest::Client, base: &str, token: &str) -> anyhow::Result<String> {
    Ok(http
        .get(format!("{base}metrics"))
        .bearer_auth(token)
        .send()
        .await?
        .text()
        .await?)
}

/// The value of an unlabelled metric in Prometheus text.
fn metric(text: &str, name: &str) -> f64 {
    text.lines()
        .find_map(|line| {
            let (key, value) = line.split_once(' ')?;
            (key == name).then(|| value.trim().parse().ok()).flatten()
        })
        .unwrap_or(0.0)
}
