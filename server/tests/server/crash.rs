//! bellowsd killed with SIGKILL mid-run: the database survives intact, every
//! sample older than the flush interval is there, and the run is marked
//! interrupted at the next start.

use std::process::{Command, Stdio};
use std::time::Duration;

use bellows_proto::v1 as pb;
use bellows_proto::v1::run_service_client::RunServiceClient;
use bellows_server::store::record::decode_block;
use bellows_server::store::{RunState, Store};

use crate::{Killed, connect, listen_anywhere, ready_port, scratch};

/// A bellowsd on `dir/bellows.db`, on a port of its choosing, and that port.
async fn spawn(dir: &std::path::Path) -> (Killed, u16) {
    let server = Killed(
        Command::new(env!("CARGO_BIN_EXE_bellowsd"))
            .args(listen_anywhere(dir))
            .arg("--db")
            .arg(dir.join("bellows.db"))
            .env("RUST_LOG", "warn")
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .expect("bellowsd starts"),
    );
    let port = ready_port(dir).await;
    (server, port)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigkill_mid_run_loses_nothing_older_than_the_flush_interval() {
    let dir = scratch("crash");
    let db = dir.join("bellows.db");
    let (mut server, port) = spawn(&dir).await;
    let c = connect(port).await;
    let mut runs = RunServiceClient::with_interceptor(c.channel(), c.interceptor());
    let run = runs
        .start_run(pb::StartRunRequest { joint: "joint0".into(), label: "crash".into(), notes: String::new() })
        .await
        .expect("starts")
        .into_inner()
        .run
        .expect("run");
    tokio::time::sleep(Duration::from_millis(1500)).await;
    // A pose acquired well over the flush interval (100 ms; bound 250 ms) before the kill.
    let old = c.clone().get_pose("joint0").await.expect("pose").sequence;
    tokio::time::sleep(Duration::from_millis(300)).await;
    server.0.kill().expect("SIGKILL");
    let _ = server.0.wait();
    drop(server);
    // The file as the killed process left it.
    let store = Store::open(&db).await.expect("opens after the crash");
    let integrity: String = sqlx::query_scalar("PRAGMA integrity_check").fetch_one(store.pool()).await.expect("pragma");
    assert_eq!(integrity, "ok");
    let stored = store.get_run(run.run_id).await.expect("run kept");
    assert_eq!(stored.state, RunState::Interrupted, "marked at the next open");
    let mut seqs = Vec::new();
    let mut after = i64::MIN;
    loop {
        let blocks = store.read_blocks(run.run_id, i64::MIN, i64::MAX, after, 16).await.expect("reads");
        if blocks.is_empty() {
            break;
        }
        for (first, format, data) in blocks {
            after = first;
            seqs.extend(decode_block(&data, format).map(|r| r.sequence));
        }
    }
    let last = *seqs.last().expect("samples were committed");
    assert!(last >= old, "pose {old} was acquired > 250 ms before the kill but the last stored sample is {last}");
    for w in seqs.windows(2) {
        assert_eq!(w[1], w[0] + 1, "no hole in what was committed");
    }
    assert_eq!(stored.sample_count as usize, seqs.len(), "counters agree with the blocks");
    drop(store);
    // A restarted server reports the run as interrupted too.
    let (_server, port) = spawn(&dir).await;
    let c = connect(port).await;
    let mut runs = RunServiceClient::with_interceptor(c.channel(), c.interceptor());
    let r = runs.get_run(pb::GetRunRequest { run_id: run.run_id }).await.expect("exists").into_inner().run.expect("run");
    assert_eq!(r.state, pb::RunState::Interrupted as i32);
}

/// Two bellowsd processes on one database: the second exits at once with an
/// error that names the first's PID, and the first's live run is untouched.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_second_bellowsd_on_the_same_database_exits_naming_the_first() {
    let dir = scratch("two-servers");
    let db = dir.join("bellows.db");
    let (first, port) = spawn(&dir).await;
    let c = connect(port).await;
    let mut runs = RunServiceClient::with_interceptor(c.channel(), c.interceptor());
    let run = runs
        .start_run(pb::StartRunRequest { joint: "joint0".into(), label: "live".into(), notes: String::new() })
        .await
        .expect("starts")
        .into_inner()
        .run
        .expect("run");
    let second = Command::new(env!("CARGO_BIN_EXE_bellowsd"))
        .args(["--listen", "127.0.0.1:0", "--foxglove", "off", "--db"])
        .arg(&db)
        .env("RUST_LOG", "warn")
        .output()
        .expect("runs");
    assert!(!second.status.success(), "a second server on one database must not start");
    let err = String::from_utf8_lossy(&second.stderr);
    assert!(err.contains(&format!("process {}", first.0.id())) && err.contains("in use by another bellowsd"), "{err}");
    // The first server's run is still live and stops normally.
    let got = runs.get_run(pb::GetRunRequest { run_id: run.run_id }).await.expect("reads").into_inner().run.expect("run");
    assert_eq!(got.state(), pb::RunState::Running);
    runs.stop_run(pb::StopRunRequest { run_id: run.run_id }).await.expect("stops");
    drop(first);
}
