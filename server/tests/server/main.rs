//! The server crate's integration tests, one binary (linking is the costliest step here).

mod crash;
mod fds;
mod pipeline;
mod store;

use std::time::Duration;

use bellows_client::Client;
use bellows_test_support::{Killed, scratch_dir as scratch};

/// The arguments that make bellowsd pick its own port and say which in `dir/ready.json`
/// (no test races another for a port it closed and handed on).
fn listen_anywhere(dir: &std::path::Path) -> Vec<std::ffi::OsString> {
    let _ = std::fs::remove_file(dir.join("ready.json"));
    // No live view: tests never take the user's 8765.
    vec!["--listen".into(), "127.0.0.1:0".into(), "--foxglove".into(), "off".into(), "--ready-file".into(), dir.join("ready.json").into()]
}

/// The gRPC port bellowsd wrote into `dir/ready.json` (waits up to 15 s for it).
async fn ready_port(dir: &std::path::Path) -> u16 {
    let addr =
        bellows_test_support::ready_grpc_async(&dir.join("ready.json"), Duration::from_secs(15)).await.expect("bellowsd's ready file");
    // The rest of the file: the process, and no Foxglove view yet.
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("ready.json")).expect("read")).expect("the ready file is whole JSON");
    assert!(v["pid"].as_u64().is_some() && v["foxglove"].is_null(), "{v}");
    addr.port()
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

/// `bellowsd --check-config FILE` validates a configuration and exits, as
/// `nginx -t` does: 0 with a line saying so, or 1 with the fault named, in
/// words, without a backtrace even under RUST_BACKTRACE=1.
#[test]
fn check_config_validates_a_file_and_exits() {
    let bellowsd = env!("CARGO_BIN_EXE_bellowsd");
    let dir = scratch("check-config");
    let example = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../examples/bellowsd.toml");
    let ok = std::process::Command::new(bellowsd).arg("--check-config").arg(&example).env("RUST_LOG", "warn").output().expect("runs");
    assert!(ok.status.success(), "{}", String::from_utf8_lossy(&ok.stderr));
    assert!(String::from_utf8_lossy(&ok.stdout).contains("is valid (1 joint"), "{}", String::from_utf8_lossy(&ok.stdout));
    assert!(!dir.join("bellows.db").exists());
    let bad = dir.join("bad.toml");
    std::fs::write(&bad, "[[joints]]\nname = \"j\"\ndevice = \"mock\"\n[joints.regulators]\nsafe_pa = [410000, 0, 410000, 0]\n")
        .expect("writes");
    let out = std::process::Command::new(bellowsd)
        .arg("--check-config")
        .arg(&bad)
        .env("RUST_BACKTRACE", "1")
        .env("RUST_LOG", "warn")
        .output()
        .expect("runs");
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(err.contains("safe_pa") && err.contains("not one uniform pressure"), "{err}");
    assert!(!err.contains("backtrace") && err.lines().count() <= 2, "{err}");
}
