//! # bellows-e2e
//!
//! The end-to-end suite (in `tests/`) and the `bellows-bench` binary, which
//! drive bellows from outside over its real paths: the mock on a pty, the
//! real serial code, gRPC over TCP on port 0. This library holds the helpers
//! they share.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

use bellows_model::experiment::Rig;
use bellows_model::experiment::calibrate::{CaptureOptions, capture};
use bellows_model::sim::joint::SimConfig;
use bellows_server::config::Config;
use bellows_server::store::record::{SampleRecord, pose_flags};
use bellows_server::store::{RunState, Store};
pub mod virtual_time;
pub use bellows_test_support::{Killed, eventually, ready_foxglove, ready_grpc, ready_grpc_async, scratch_dir, until};
use tokio::task::JoinHandle;
use tokio_util::sync::CancellationToken;

/// The path of a workspace binary built beside the running test executable.
///
/// `CARGO_BIN_EXE_*` is only set for a package's own binaries, so tests that
/// need another crate's binary as a real process (e.g. to SIGKILL it) look in
/// the target directory the test executable was built into.
pub fn workspace_bin(name: &str) -> Option<PathBuf> {
    let exe = std::env::current_exe().ok()?;
    let file = format!("{name}{}", std::env::consts::EXE_SUFFIX);
    // A binary lives in target/<profile>/, a test in target/<profile>/deps/.
    let here = exe.parent()?;
    [Some(here), here.parent()].into_iter().flatten().map(|d| d.join(&file)).find(|p| p.is_file())
}

/// A server running in-process on 127.0.0.1, port 0.
pub struct TestServer {
    /// Where it listens.
    pub addr: SocketAddr,
    /// Fires its shutdown.
    pub shutdown: CancellationToken,
    /// The server task.
    pub task: JoinHandle<Result<(), bellows_server::error::ServerError>>,
}

impl TestServer {
    /// The `http://` address for clients.
    pub fn url(&self) -> String {
        format!("http://{}", self.addr)
    }

    /// Shuts down and waits for `run` to return.
    pub async fn stop(self) -> Result<(), bellows_server::error::ServerError> {
        self.shutdown.cancel();
        self.task.await.unwrap_or_else(|e| panic!("server task panicked: {e}"))
    }
}

/// Starts `bellows_server::run` with `config` on a port-0 listener and a new database.
pub async fn spawn_server(config: Config) -> TestServer {
    spawn_server_on(config, scratch_dir("db").join("bellows.db")).await
}

/// Starts `bellows_server::run` with `config` on a port-0 listener and the database `db`.
pub async fn spawn_server_on(mut config: Config, db: PathBuf) -> TestServer {
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.expect("bind port 0");
    let addr = listener.local_addr().expect("local addr");
    config.listen = addr;
    config.db = db;
    // Tests never take the user's 8765: a test that wants the view asks for port 0.
    if config.foxglove.listen == bellows_server::config::FoxgloveListen::Default {
        config.foxglove.listen = bellows_server::config::FoxgloveListen::Off;
    }
    let shutdown = CancellationToken::new();
    let task = tokio::spawn(bellows_server::run(listener, config, shutdown.clone()));
    TestServer { addr, shutdown, task }
}

/// A client of `url`, once it connects (10 s at most).
pub async fn client(url: &str) -> bellows_client::Client {
    eventually(10, || async { bellows_client::Client::connect(url).await.ok() }).await
}

/// Waits at most `secs` for `joint`'s first pose, so that it is known to be streaming.
pub async fn first_pose(c: &bellows_client::Client, joint: &str, secs: u64) -> bellows_client::Pose {
    eventually(secs, || {
        let mut c = c.clone();
        async move { c.get_pose(joint).await.ok() }
    })
    .await
}

/// Starts recording a run of `joint` labelled `label`; its id.
pub async fn start_run(c: &bellows_client::Client, joint: &str, label: &str) -> i64 {
    c.runs()
        .start_run(bellows_proto::v1::StartRunRequest { joint: joint.into(), label: label.into(), notes: String::new() })
        .await
        .expect("the run starts")
        .into_inner()
        .run
        .expect("a run")
        .run_id
}

/// Connects to `url` and waits until `joint` has a pose (20 s at most).
pub async fn connect_streaming(url: &str, joint: &str) -> bellows_client::Client {
    let c = eventually(20, || async { bellows_client::Client::connect(url).await.ok() }).await;
    first_pose(&c, joint, 20).await;
    c
}

/// bellowsd as its own process (to SIGKILL it, say), on a port of its
/// choosing and a database in `dir`, with `args` added (`--config FILE`):
/// the process, killed when dropped, and its `http://` address once its
/// ready file says it serves.
pub async fn spawn_bellowsd(dir: &std::path::Path, args: &[&std::ffi::OsStr]) -> (Killed, String) {
    let bellowsd = workspace_bin("bellowsd").expect("bellowsd is built beside the tests");
    let ready = dir.join("ready.json");
    let _ = std::fs::remove_file(&ready);
    let child = std::process::Command::new(bellowsd)
        .args(["--listen", "127.0.0.1:0", "--ready-file"])
        .arg(&ready)
        .arg("--db")
        .arg(dir.join("bellows.db"))
        // Tests never take the user's 8765: a test that wants the view passes --foxglove.
        .args(if args.iter().any(|a| *a == "--foxglove") { &[][..] } else { &["--foxglove", "off"][..] })
        .args(args)
        .env("RUST_LOG", "warn")
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .expect("bellowsd starts");
    let child = Killed(child);
    let grpc = ready_grpc_async(&ready, Duration::from_secs(30)).await.expect("bellowsd's ready file");
    (child, format!("http://{grpc}"))
}

/// The repository's root.
pub fn repo_root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// Whether `CI=true`, where a test may not skip.
pub fn in_ci() -> bool {
    std::env::var("CI").as_deref() == Ok("true")
}

/// Skips a test that needs `what` (returns `None`), or fails it under
/// `CI=true`, where nothing may skip.
fn skip<T>(what: &str, why: &str) -> Option<T> {
    assert!(!in_ci(), "CI=true: {what} is required ({why})");
    eprintln!("skipping: {what} is missing ({why})");
    None
}

/// The npm packages of tests/viz/package.json, installed with its lockfile
/// into target/viz-node on first use: the `node_modules` folder, or `None`
/// (the test skips) on a machine without Node.js and npm.
pub fn node_modules() -> Option<PathBuf> {
    static INSTALL: std::sync::Mutex<()> = std::sync::Mutex::new(());
    let _one_at_a_time = INSTALL.lock().unwrap_or_else(|p| p.into_inner());
    let has = |cmd: &str| std::process::Command::new(cmd).arg("--version").output().is_ok_and(|o| o.status.success());
    if !has("node") || !has("npm") {
        return skip("Node.js with npm", "Debian's nodejs and npm");
    }
    let src = repo_root().join("tests/viz");
    let dir = repo_root().join("target/viz-node");
    let lock = std::fs::read(src.join("package-lock.json")).ok()?;
    // Installed already, from this very lockfile.
    if std::fs::read(dir.join("package-lock.json")).ok().as_ref() == Some(&lock) && dir.join("node_modules").is_dir() {
        return Some(dir.join("node_modules"));
    }
    std::fs::create_dir_all(&dir).ok()?;
    for f in ["package.json", "package-lock.json"] {
        std::fs::copy(src.join(f), dir.join(f)).ok()?;
    }
    let out =
        std::process::Command::new("npm").args(["ci", "--no-audit", "--no-fund", "--loglevel=error"]).current_dir(&dir).output().ok()?;
    if !out.status.success() {
        // A failed install must not look installed next time.
        let _ = std::fs::remove_file(dir.join("package-lock.json"));
        return skip("the npm packages of tests/viz", &format!("npm ci failed: {}", String::from_utf8_lossy(&out.stderr).trim()));
    }
    Some(dir.join("node_modules"))
}

/// A venv at `dir` with what `installs` (each a list of `pip install`
/// arguments) put there, made on first use and again whenever `wanted` (the
/// files that say what it holds) changes; its Python, or `None` (the test
/// skips naming `what`) on a machine without Python's venv or when pip fails.
fn venv(dir: &std::path::Path, wanted: Vec<u8>, installs: &[&[&std::ffi::OsStr]], what: &str) -> Option<PathBuf> {
    let python = dir.join("bin/python");
    let stamp = dir.join("installed.txt");
    if std::fs::read(&stamp).ok().as_ref() == Some(&wanted) && python.is_file() {
        return Some(python);
    }
    let made = std::process::Command::new("python3").args(["-m", "venv"]).arg(dir).output();
    if !made.as_ref().is_ok_and(|o| o.status.success()) {
        return skip("Python 3 with venv", "python3 -m venv failed or there is no python3");
    }
    for args in installs {
        let out = std::process::Command::new(&python)
            .args(["-m", "pip", "install", "--quiet", "--disable-pip-version-check"])
            .args(*args)
            .output()
            .ok()?;
        if !out.status.success() {
            return skip(what, &format!("pip failed: {}", String::from_utf8_lossy(&out.stderr).trim()));
        }
    }
    std::fs::write(&stamp, wanted).ok()?;
    Some(python)
}

/// A Python with the packages of tests/viz/requirements.txt (the MCAP
/// readers), in a venv the test set-up makes at target/viz-venv on first
/// use; `None` (the test skips) on a machine without Python's venv.
pub fn viz_python() -> Option<PathBuf> {
    static INSTALL: std::sync::Mutex<()> = std::sync::Mutex::new(());
    let _one_at_a_time = INSTALL.lock().unwrap_or_else(|p| p.into_inner());
    let requirements = repo_root().join("tests/viz/requirements.txt");
    let wanted = std::fs::read(&requirements).ok()?;
    let install: &[&std::ffi::OsStr] = &["-r".as_ref(), requirements.as_os_str()];
    venv(&repo_root().join("target/viz-venv"), wanted, &[install], "the PyPI packages of tests/viz/requirements.txt")
}

/// A Python with bellows-client and its test tools (clients/python's
/// requirements-dev.txt): `BELLOWS_PY_CLIENT_PYTHON` when set (.ci/run makes
/// that venv and installs the package into it as a user would), otherwise a
/// venv the test set-up makes at target/py-client-venv on first use, with the
/// package installed editable so that the tests see the working tree;
/// `None` (the test skips) on a machine without Python's venv.
pub fn python_client() -> Option<PathBuf> {
    static INSTALL: std::sync::Mutex<()> = std::sync::Mutex::new(());
    let _one_at_a_time = INSTALL.lock().unwrap_or_else(|p| p.into_inner());
    if let Some(p) = std::env::var_os("BELLOWS_PY_CLIENT_PYTHON") {
        return Some(PathBuf::from(p));
    }
    let pkg = repo_root().join("clients/python");
    let requirements = pkg.join("requirements-dev.txt");
    let mut wanted = std::fs::read(&requirements).ok()?;
    wanted.extend(std::fs::read(pkg.join("pyproject.toml")).ok()?);
    let editable = format!("{}[pandas]", pkg.display());
    let tools: &[&std::ffi::OsStr] = &["-r".as_ref(), requirements.as_os_str()];
    let package: &[&std::ffi::OsStr] = &["-e".as_ref(), editable.as_ref()];
    venv(&repo_root().join("target/py-client-venv"), wanted, &[tools, package], "bellows-client and its requirements-dev.txt")
}

/// A Foxglove WebSocket viewer of the live view at `addr`, offering the
/// protocol's first name (`foxglove.websocket.v1`, as ws-protocol's client
/// does), subscribed to every channel of the first advertisement; returns
/// the connection and how many channels it subscribed to.
pub async fn foxglove_viewer(
    addr: SocketAddr,
) -> anyhow::Result<(tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>>, usize)> {
    foxglove_viewer_of(addr, |_| true).await
}

/// As [`foxglove_viewer`], subscribed only to the advertised channels whose
/// topic `wanted` accepts (e.g. `/joint0/tf`); returns how many those were.
pub async fn foxglove_viewer_of(
    addr: SocketAddr,
    wanted: impl Fn(&str) -> bool,
) -> anyhow::Result<(tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>>, usize)> {
    let stream = tokio::net::TcpStream::connect(addr).await?;
    foxglove_viewer_on(tokio_tungstenite::MaybeTlsStream::Plain(stream), addr, wanted).await
}

/// As [`foxglove_viewer_of`], over a connection the caller made (with a
/// small receive buffer, say).
pub async fn foxglove_viewer_on(
    stream: tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>,
    addr: SocketAddr,
    wanted: impl Fn(&str) -> bool,
) -> anyhow::Result<(tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>>, usize)> {
    use futures_util::{SinkExt, StreamExt};
    use tokio_tungstenite::tungstenite::{Message, client::IntoClientRequest, http::HeaderValue};
    let mut req = format!("ws://{addr}").into_client_request()?;
    req.headers_mut().insert("sec-websocket-protocol", HeaderValue::from_static("foxglove.websocket.v1"));
    let (mut ws, _) = tokio_tungstenite::client_async(req, stream).await?;
    loop {
        let msg = ws.next().await.ok_or_else(|| anyhow::anyhow!("the view closed before advertising its channels"))??;
        let Message::Text(t) = msg else { continue };
        let v: serde_json::Value = serde_json::from_str(&t)?;
        if v["op"] != "advertise" {
            continue;
        }
        let subs: Vec<serde_json::Value> = v["channels"]
            .as_array()
            .into_iter()
            .flatten()
            .filter(|ch| ch["topic"].as_str().is_some_and(&wanted))
            .enumerate()
            .map(|(i, ch)| serde_json::json!({"id": i + 1, "channelId": ch["id"]}))
            .collect();
        let n = subs.len();
        ws.send(Message::Text(serde_json::json!({"op": "subscribe", "subscriptions": subs}).to_string().into())).await?;
        return Ok((ws, n));
    }
}

/// The records of a capture of the simulated joint (virtual time, 20 Hz),
/// repeated to `count` samples a millisecond apart from `t0_us`: what a
/// long capture's run holds, written without waiting minutes for one.
pub fn calibration_records(count: usize, t0_us: i64, seed: u64) -> Vec<SampleRecord> {
    let sim = SimConfig { seed, ..SimConfig::default() };
    let mut rig = Rig::new(&sim, 0.2e6).expect("the simulated rig");
    let opts = CaptureOptions { payloads_kg: vec![0.0], seconds_per_payload: 30.0, sequence_seed: seed, ..CaptureOptions::default() };
    let captured = capture(&mut rig, &opts).expect("a capture");
    (0..count)
        .map(|k| {
            let c = &captured[k % captured.len()];
            let q = nalgebra::UnitQuaternion::from_rotation_matrix(&c.imu);
            SampleRecord {
                sequence: k as u64 + 1,
                acquired_us: t0_us + k as i64 * 1000,
                host_us: t0_us + k as i64 * 1000,
                status: 0x004F,
                raw: [0x0209_2C4C; 4],
                quality: [0; 4],
                inductance_h: c.inductance_h,
                bends_rad: [0.0; 4],
                setpoint_rad: [f64::NAN; 2],
                pressures_pa: [f64::NAN; 4],
                imu: [q.i, q.j, q.k, q.w],
                frequency_hz: [4.4e6; 4],
                pressures_ack_pa: [f64::NAN; 4],
                calibration_version: 0,
                pose_flags: pose_flags::VALID | pose_flags::ESTIMATED,
            }
        })
        .collect()
}

/// Writes a completed run of joint0 through the store's writer, as
/// `bellows-bench ingest` does; returns its id.
pub async fn write_run(store: &Store, label: &str, recs: Vec<SampleRecord>) -> i64 {
    let (w, _) = bellows_server::store::writer::Writer::spawn(store.clone());
    let run = store.start_run("joint0", label, "", "test", 0, "{}").await.expect("a run");
    for chunk in recs.chunks(10_000) {
        for r in chunk {
            w.sample(run, *r, 0);
        }
        // Paced by commits, so that the writer never has to drop.
        w.flush().await.expect("flushed");
    }
    store.end_run(run, RunState::Completed).await.expect("ended");
    let stored = store.get_run(run).await.expect("the run");
    assert_eq!((stored.sample_count, stored.writer_lost), (recs.len() as i64, 0), "the writer lost samples");
    run
}
