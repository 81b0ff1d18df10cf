//! # bellows-test-support
//!
//! The helpers the test suites of every bellows crate share, so that none
//! keeps a copy: a fresh scratch directory per test, a guard that kills and
//! reaps a child process, polling until a condition holds (async and
//! blocking), and the address bellowsd writes into its ready file.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::process::Child;
use std::sync::atomic::{AtomicU32, Ordering};
use std::time::{Duration, Instant};

/// A fresh directory for one test's files, under the system's temp folder:
/// `bellows-TAG-PID-N`, unique within the process.
pub fn scratch_dir(tag: &str) -> PathBuf {
    static N: AtomicU32 = AtomicU32::new(0);
    let dir = std::env::temp_dir().join(format!("bellows-{tag}-{}-{}", std::process::id(), N.fetch_add(1, Ordering::Relaxed)));
    // A directory that cannot be made is a broken machine, not a test result.
    std::fs::create_dir_all(&dir).unwrap_or_else(|e| panic!("creating {}: {e}", dir.display()));
    dir
}

/// A child process (bellowsd, the mock, a baseline server), killed and
/// reaped when the guard is dropped, however the test ends.
pub struct Killed(pub Child);

impl Killed {
    /// The child's process id.
    pub fn id(&self) -> u32 {
        self.0.id()
    }
}

impl Drop for Killed {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// Waits until `f` returns `Some`, polling every 20 ms, for at most `secs`;
/// panics with `secs` named otherwise.
pub async fn eventually<T, F, Fut>(secs: u64, mut f: F) -> T
where
    F: FnMut() -> Fut,
    Fut: std::future::Future<Output = Option<T>>,
{
    let deadline = tokio::time::Instant::now() + Duration::from_secs(secs);
    loop {
        if let Some(v) = f().await {
            return v;
        }
        assert!(tokio::time::Instant::now() < deadline, "condition not met within {secs} s");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

/// As [`eventually`] for a condition that needs no `.await` (a snapshot of
/// a mock, a file); `what` names it in the panic.
pub async fn until<T>(secs: u64, what: &str, mut f: impl FnMut() -> Option<T>) -> T {
    let deadline = tokio::time::Instant::now() + Duration::from_secs(secs);
    loop {
        if let Some(v) = f() {
            return v;
        }
        assert!(tokio::time::Instant::now() < deadline, "{what}: not reached within {secs} s");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

/// The gRPC address bellowsd wrote into its `--ready-file`, waiting at most
/// `timeout` for the file (it is written atomically once every listener is
/// bound and the store is open). Blocking, for benches and sync tests.
pub fn ready_grpc(ready_file: &Path, timeout: Duration) -> Result<SocketAddr, String> {
    let deadline = Instant::now() + timeout;
    loop {
        if let Ok(text) = std::fs::read_to_string(ready_file) {
            let v: serde_json::Value = serde_json::from_str(&text).map_err(|e| format!("the ready file is not JSON: {e}"))?;
            let addr = v["grpc"].as_str().ok_or("the ready file names no gRPC address")?;
            return addr.parse().map_err(|e| format!("the ready file's address {addr:?}: {e}"));
        }
        if Instant::now() > deadline {
            return Err(format!("no ready file at {} within {timeout:?}", ready_file.display()));
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// The Foxglove live view's address in a ready file that exists (`None`
/// when the view is off or its default port was taken).
pub fn ready_foxglove(ready_file: &Path) -> Result<Option<SocketAddr>, String> {
    let text = std::fs::read_to_string(ready_file).map_err(|e| format!("reading the ready file: {e}"))?;
    let v: serde_json::Value = serde_json::from_str(&text).map_err(|e| format!("the ready file is not JSON: {e}"))?;
    match &v["foxglove"] {
        serde_json::Value::Null => Ok(None),
        serde_json::Value::String(a) => a.parse().map(Some).map_err(|e| format!("the ready file's view address {a:?}: {e}")),
        other => Err(format!("the ready file's foxglove is {other}, not an address or null")),
    }
}

/// [`ready_grpc`] without blocking the runtime.
pub async fn ready_grpc_async(ready_file: &Path, timeout: Duration) -> Result<SocketAddr, String> {
    let path = ready_file.to_path_buf();
    tokio::task::spawn_blocking(move || ready_grpc(&path, timeout)).await.map_err(|e| format!("the wait panicked: {e}"))?
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scratch_dirs_are_fresh_and_the_ready_file_is_read() {
        let (a, b) = (scratch_dir("t"), scratch_dir("t"));
        assert!(a != b && a.is_dir() && b.is_dir());
        let ready = a.join("ready.json");
        assert!(ready_grpc(&ready, Duration::from_millis(50)).unwrap_err().contains("no ready file"));
        std::fs::write(&ready, r#"{"grpc": "127.0.0.1:5005", "foxglove": null, "pid": 1}"#).expect("write");
        assert_eq!(ready_grpc(&ready, Duration::ZERO), Ok("127.0.0.1:5005".parse().expect("addr")));
        std::fs::write(&ready, r#"{"foxglove": null}"#).expect("write");
        assert!(ready_grpc(&ready, Duration::ZERO).unwrap_err().contains("no gRPC address"));
        assert_eq!(ready_foxglove(&ready), Ok(None));
        std::fs::write(&ready, r#"{"grpc": "127.0.0.1:5005", "foxglove": "127.0.0.1:8765"}"#).expect("write");
        assert_eq!(ready_foxglove(&ready), Ok(Some("127.0.0.1:8765".parse().expect("addr"))));
        let _ = std::fs::remove_dir_all(a);
        let _ = std::fs::remove_dir_all(b);
    }

    #[test]
    fn a_killed_child_is_reaped() {
        let child = std::process::Command::new("sleep").arg("30").spawn().expect("sleep runs");
        let pid = child.id();
        drop(Killed(child));
        // Reaped: no zombie left under this pid.
        assert!(
            !Path::new(&format!("/proc/{pid}")).exists()
                || std::fs::read_to_string(format!("/proc/{pid}/stat")).is_ok_and(|s| !s.contains(" Z "))
        );
    }
}
