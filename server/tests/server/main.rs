//! The server crate's integration tests, one binary (linking is the costliest step here).

mod crash;
mod fds;
mod pipeline;
mod store;

use std::process::Child;
use std::time::Duration;

use bellows_client::Client;

/// A bellowsd process, killed when dropped.
struct Killed(Child);
impl Drop for Killed {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// A fresh directory for one test's files.
fn scratch(tag: &str) -> std::path::PathBuf {
    let dir = std::env::temp_dir().join(format!("bellows-{tag}-{}-{}", std::process::id(), bellows_server::store::now_us()));
    std::fs::create_dir_all(&dir).expect("dir");
    dir
}

/// The arguments that make bellowsd pick its own port and say which in `dir/ready.json`
/// (no test races another for a port it closed and handed on).
fn listen_anywhere(dir: &std::path::Path) -> Vec<std::ffi::OsString> {
    let _ = std::fs::remove_file(dir.join("ready.json"));
    vec!["--listen".into(), "127.0.0.1:0".into(), "--ready-file".into(), dir.join("ready.json").into()]
}

/// The gRPC port bellowsd wrote into `dir/ready.json` (waits up to 15 s for it).
async fn ready_port(dir: &std::path::Path) -> u16 {
    for _ in 0..300 {
        if let Ok(text) = std::fs::read_to_string(dir.join("ready.json")) {
            let v: serde_json::Value = serde_json::from_str(&text).expect("the ready file is whole JSON");
            let addr: std::net::SocketAddr = v["grpc"].as_str().expect("grpc").parse().expect("an address");
            assert!(v["pid"].as_u64().is_some() && v["foxglove"].is_null(), "{v}");
            return addr.port();
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    panic!("bellowsd wrote no ready file");
}

/// A client of the bellowsd on `port`, once it serves a pose (at most 15 s).
async fn connect(port: u16) -> Client {
    for _ in 0..300 {
        if let Ok(mut c) = Client::connect(&format!("http://127.0.0.1:{port}")).await
            && c.get_pose("joint0").await.is_ok()
        {
            return c;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    panic!("bellowsd did not come up");
}
