//! # bellows-e2e
//!
//! The end-to-end suite (in `tests/`) and the `bellows-bench` binary, which
//! drive bellows from outside over its real paths: the mock on a pty, the
//! real serial code, gRPC over TCP on port 0. This library holds the helpers
//! they share.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

use bellows_server::config::Config;
pub use bellows_test_support::{Killed, eventually, ready_grpc, ready_grpc_async, scratch_dir, until};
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
