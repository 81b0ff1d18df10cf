//! The Foxglove live view, seen by a client bellows did not write
//! (@foxglove/ws-protocol on Node), and its limits, seen byte by byte; runs
//! exported as MCAP, read by PyPI's mcap and drawn in headless Chromium.
//!
//! A test binary of its own: cargo runs test binaries one after another, so
//! Node, Python and Chromium never share the two cores with the main
//! suite's timing-sensitive tests.

use std::collections::HashMap;
use std::io::{Read, Write};
use std::net::TcpStream;
use std::time::{Duration, Instant};

use bellows_client::StreamOptions;
use bellows_e2e::{connect_streaming, scratch_dir, spawn_bellowsd, spawn_server};
use bellows_proto::v1 as pb;
use bellows_server::config::{Config, FoxgloveListen};
use bellows_viz::Topic;

/// Keeps a control session alive (heartbeats, its events read) until dropped.
struct Held(tokio::task::JoinHandle<()>);

impl Drop for Held {
    fn drop(&mut self) {
        self.0.abort();
    }
}

fn hold(mut s: bellows_client::ControlSession) -> Held {
    Held(tokio::spawn(async move {
        let mut beat = tokio::time::interval(Duration::from_millis(50));
        loop {
            tokio::select! {
                _ = beat.tick() => if s.heartbeat().await.is_err() { return },
                e = s.next() => if !matches!(e, Ok(Some(_))) { return },
            }
        }
    }))
}

fn ns(t: Option<&prost_types::Timestamp>) -> u64 {
    bellows_viz::proto::time_ns(t)
}

/// The viewer subscribes to every channel of joint0 while a setpoint is
/// held with the mock's IMU, decodes at least 100 messages of each with the
/// schemas the server advertised, and every pose it got is the pose gRPC's
/// StreamPose sent under the same sequence number.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
#[allow(clippy::too_many_lines, reason = "one end-to-end story, read top to bottom")]
async fn a_foxglove_client_decodes_every_channel_and_its_poses_are_grpcs() {
    let Some(modules) = bellows_e2e::node_modules() else { return };
    let dir = scratch_dir("viewer");
    let (_server, url) = spawn_bellowsd(&dir, &["--foxglove".as_ref(), "127.0.0.1:0".as_ref()]).await;
    let view = bellows_e2e::ready_foxglove(&dir.join("ready.json")).expect("ready file").expect("the view serves");
    let mut c = connect_streaming(&url, "joint0").await;
    let session = c.open_control("joint0", pb::FeedbackSource::Imu, Some((0.15, -0.1)), "viewer").await.expect("control opens");
    let _held = hold(session);

    // Every pose gRPC streams meanwhile, by sequence number.
    let opts = StreamOptions { latest_only: false, queue_depth: 4096, ..Default::default() };
    let mut stream = c.stream_pose("joint0", opts, None).await.expect("StreamPose");
    let (done, mut stop) = tokio::sync::oneshot::channel::<()>();
    let grpc = tokio::spawn(async move {
        let mut by_seq = HashMap::new();
        loop {
            let m = tokio::select! {
                _ = &mut stop => break,
                m = tokio::time::timeout(Duration::from_secs(2), stream.message()) => m,
            };
            match m {
                Ok(Ok(Some(m))) => {
                    if let Some(pb::stream_pose_response::Event::Pose(p)) = m.event {
                        by_seq.insert(p.sequence, p);
                    }
                }
                _ => break,
            }
        }
        by_seq
    });

    let out = dir.join("viewer.json");
    let script = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("viz/live-client.cjs");
    let mut node = std::process::Command::new("node");
    node.arg(&script).args([format!("ws://{view}"), "joint0".into(), "100".into(), "30".into()]).arg(&out).env("NODE_PATH", &modules);
    let status = tokio::task::spawn_blocking(move || node.status()).await.expect("joins").expect("node runs");
    assert!(status.success(), "the Node client failed: {status}");
    let latest = c.get_pose("joint0").await.expect("GetPose");
    let seen: serde_json::Value = serde_json::from_slice(&std::fs::read(&out).expect("the client's report")).expect("JSON");
    let _ = done.send(());
    let by_seq = grpc.await.expect("the gRPC collector joins");

    assert_eq!(seen["subprotocol"], "foxglove.websocket.v1", "{}", seen["subprotocol"]);
    assert_eq!(seen["decodeErrors"], serde_json::json!([]), "decode errors: {}", seen["decodeErrors"]);
    assert_eq!(seen["finished"], "enough", "not every channel reached 100 messages: {}", seen["counts"]);
    // The six channels, each with the schema the table in docs/foxglove.md gives.
    let mut advertised: Vec<(String, String)> = seen["channels"]
        .as_array()
        .expect("channels")
        .iter()
        .map(|c| (c["topic"].as_str().unwrap_or("").to_string(), c["schemaName"].as_str().unwrap_or("").to_string()))
        .collect();
    advertised.sort();
    let mut want: Vec<(String, String)> = Topic::LIVE.iter().map(|t| (t.name("joint0"), t.schema_name().to_string())).collect();
    want.sort();
    assert_eq!(advertised, want);
    for t in Topic::LIVE {
        let n = seen["counts"][t.name("joint0")].as_u64().unwrap_or(0);
        assert!(n >= 100, "{}: {n} messages", t.name("joint0"));
    }

    // Pose frames are gRPC's poses: same sequence, same values, log time = acquired time.
    let poses = seen["poses"].as_array().expect("poses");
    let (mut matched, mut last) = (0, 0u64);
    for p in poses {
        let seq: u64 = p["sequence"].as_str().and_then(|s| s.parse().ok()).expect("a sequence number");
        last = last.max(seq);
        let Some(g) = by_seq.get(&seq) else { continue };
        matched += 1;
        let bend = |b: &Option<pb::Bend>| b.as_ref().map(|b| (b.u_rad, b.v_rad)).expect("a bend");
        let get = |k: &str| (p[k]["u_rad"].as_f64().expect("u"), p[k]["v_rad"].as_f64().expect("v"));
        assert_eq!(get("distal"), bend(&g.distal), "sequence {seq}");
        assert_eq!(get("proximal"), bend(&g.proximal), "sequence {seq}");
        assert_eq!(get("overall"), bend(&g.overall), "sequence {seq}");
        assert_eq!(p["lateral_displacement_x_m"].as_f64(), Some(g.lateral_displacement_x_m));
        let log_time: u64 = p["log_time_ns"].as_str().and_then(|s| s.parse().ok()).expect("a log time");
        assert_eq!(log_time, ns(g.acquired_time.as_ref()), "sequence {seq}: log time is the acquired time");
    }
    assert!(matched >= 100, "{matched} of {} viewer poses matched a StreamPose pose by sequence", poses.len());
    assert!(latest.sequence >= last, "GetPose's {} is behind the viewer's {last}", latest.sequence);

    // While controlled, the scene has the setpoint's ghost, and the control
    // channel carries the held setpoint; the IMU is drawn in the base frame.
    let scene = &seen["first"]["/joint0/scene"];
    let ids: Vec<&str> = scene["entities"].as_array().expect("entities").iter().filter_map(|e| e["id"].as_str()).collect();
    for id in ["joint0/sections", "joint0/bellows", "joint0/coils", "joint0/plates", "joint0/setpoint"] {
        assert!(ids.contains(&id), "the scene lacks {id}: {ids:?}");
    }
    let tick = &seen["first"]["/joint0/control"];
    assert_eq!(tick["setpoint"]["uRad"].as_f64().or(tick["setpoint"]["u_rad"].as_f64()), Some(0.15), "{tick}");
    assert_eq!(seen["first"]["/joint0/imu"]["frameId"].as_str().or(seen["first"]["/joint0/imu"]["frame_id"].as_str()), Some("joint0/base"));
    let tf = &seen["first"]["/joint0/tf"]["transforms"];
    assert_eq!(tf.as_array().map(Vec::len), Some(3), "{tf}");
}

/// An in-process server with its live view on a free port, changed by
/// `tune`; and the view's address, from its ready file.
async fn view_server(name: &str, tune: impl FnOnce(&mut Config)) -> (bellows_e2e::TestServer, std::net::SocketAddr) {
    let dir = scratch_dir(name);
    let mut cfg = Config::default_mock();
    cfg.foxglove.listen = FoxgloveListen::At("127.0.0.1:0".parse().expect("addr"));
    cfg.ready_file = Some(dir.join("ready.json"));
    tune(&mut cfg);
    let server = spawn_server(cfg).await;
    let view = bellows_e2e::until(20, "the ready file", || bellows_e2e::ready_foxglove(&dir.join("ready.json")).ok().flatten()).await;
    (server, view)
}

/// Reads what the server sends until it closes (or `within` passes).
fn read_until_closed(s: &mut TcpStream, within: Duration) -> (Vec<u8>, Option<Duration>) {
    s.set_read_timeout(Some(Duration::from_millis(100))).expect("timeout");
    let (start, mut got, mut buf) = (Instant::now(), Vec::new(), [0u8; 4096]);
    while start.elapsed() < within {
        match s.read(&mut buf) {
            Ok(0) => return (got, Some(start.elapsed())),
            Ok(n) => got.extend_from_slice(&buf[..n]),
            Err(e) if matches!(e.kind(), std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut) => {}
            Err(_) => return (got, Some(start.elapsed())),
        }
    }
    (got, None)
}

fn upgrade(protocols: Option<&str>) -> String {
    upgrade_from(protocols, None)
}

/// An upgrade request as a page of `origin` would send it.
fn upgrade_from(protocols: Option<&str>, origin: Option<&str>) -> String {
    let offer = protocols.map(|p| format!("Sec-WebSocket-Protocol: {p}\r\n")).unwrap_or_default();
    let origin = origin.map(|o| format!("Origin: {o}\r\n")).unwrap_or_default();
    format!(
        "GET / HTTP/1.1\r\nHost: localhost\r\nUpgrade: websocket\r\nConnection: Upgrade\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n{offer}{origin}\r\n"
    )
}

/// A page of another origin cannot open the view: Foxglove's web app and
/// native clients (which send no Origin) can, any other origin is answered
/// 403 before the upgrade.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_view_refuses_pages_of_other_origins() {
    let (server, view) = view_server("view-origins", |_| {}).await;
    let answers = tokio::task::spawn_blocking(move || {
        [None, Some("https://app.foxglove.dev"), Some("https://evil.example"), Some("null")]
            .map(|origin| {
                let mut s = TcpStream::connect(view).expect("connects");
                s.write_all(upgrade_from(Some("foxglove.websocket.v1"), origin).as_bytes()).expect("writes");
                (origin, answer_head(&mut s))
            })
            .to_vec()
    })
    .await
    .expect("joins");
    for (origin, head) in answers {
        let allowed = matches!(origin, None | Some("https://app.foxglove.dev"));
        let want = if allowed { "HTTP/1.1 101" } else { "HTTP/1.1 403" };
        assert!(head.starts_with(want), "{origin:?}: {head}");
    }
    server.stop().await.expect("clean stop");
}

/// 16 viewers that subscribe to everything and then stop reading do not
/// hold the view's 16 places: each is closed once its socket takes nothing
/// for the write deadline (1 s here), and a 17th viewer is served within
/// 15 s. Before, they held every place for as long as they lived.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn viewers_that_stop_reading_are_closed_and_their_places_freed() {
    let (server, view) = view_server("view-stalled", |cfg| cfg.foxglove.write_timeout = Duration::from_secs(1)).await;
    let mut stalled = Vec::new();
    for _ in 0..16 {
        // A small receive buffer, so that the socket fills in moments.
        let socket = tokio::net::TcpSocket::new_v4().expect("a socket");
        socket.set_recv_buffer_size(4096).expect("a small buffer");
        let stream = socket.connect(view).await.expect("connects");
        let (ws, n) =
            bellows_e2e::foxglove_viewer_on(tokio_tungstenite::MaybeTlsStream::Plain(stream), view, |_| true).await.expect("subscribes");
        assert!(n > 0);
        stalled.push(ws); // and never read again
    }
    let since = Instant::now();
    let served = loop {
        assert!(since.elapsed() < Duration::from_secs(15), "no place freed for a 17th viewer in 15 s");
        if let Ok(Ok((ws, _))) = tokio::time::timeout(Duration::from_secs(5), bellows_e2e::foxglove_viewer(view)).await {
            break ws;
        }
        tokio::time::sleep(Duration::from_millis(200)).await;
    };
    drop(served);
    drop(stalled);
    server.stop().await.expect("clean stop");
}

/// The answer to `request` from a connection that got a place under the
/// view's cap. The place of a viewer that just closed is freed once the
/// server has seen the close, so a connection closed at accept without an
/// answer is tried again (for 10 s at most): an event, not a time.
fn answer_once_placed(view: std::net::SocketAddr, request: &str) -> String {
    let since = Instant::now();
    loop {
        let mut s = TcpStream::connect(view).expect("connects");
        let _ = s.write_all(request.as_bytes());
        let head = answer_head(&mut s);
        if !head.is_empty() || since.elapsed() > Duration::from_secs(10) {
            return head;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// The answer's status line and header, up to the blank line.
fn answer_head(s: &mut TcpStream) -> String {
    s.set_read_timeout(Some(Duration::from_secs(5))).expect("timeout");
    let (mut got, mut buf) = (Vec::new(), [0u8; 4096]);
    while !got.windows(4).any(|w| w == b"\r\n\r\n") {
        match s.read(&mut buf) {
            Ok(0) | Err(_) => break,
            Ok(n) => got.extend_from_slice(&buf[..n]),
        }
    }
    let text = String::from_utf8_lossy(&got).to_string();
    text.split("\r\n\r\n").next().unwrap_or("").to_string()
}

/// The view's port has gRPC's limits: a cap on viewers (more are closed at
/// accept), a deadline for the upgrade request and a bound on its size; and
/// it answers both names of the protocol, and nothing else.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_views_port_caps_viewers_and_times_out_silent_ones() {
    let (server, view) = view_server("view-limits", |cfg| {
        cfg.foxglove.max_viewers = 2;
        cfg.foxglove.handshake_timeout = Duration::from_millis(800);
    })
    .await;

    let checks = tokio::task::spawn_blocking(move || {
        // Two silent connections hold the two places; a third is closed at once.
        let opened = Instant::now();
        let mut a = TcpStream::connect(view).expect("connects");
        let mut b = TcpStream::connect(view).expect("connects");
        std::thread::sleep(Duration::from_millis(100));
        let mut c = TcpStream::connect(view).expect("connects");
        let (_, closed) = read_until_closed(&mut c, Duration::from_millis(600));
        assert!(closed.is_some_and(|t| t < Duration::from_millis(500)), "the third viewer was not refused: {closed:?}");
        // The silent ones are closed at the handshake deadline, not before.
        for s in [&mut a, &mut b] {
            let (_, closed) = read_until_closed(s, Duration::from_secs(3));
            assert!(closed.is_some(), "a silent viewer is closed");
            let t = opened.elapsed();
            assert!(t >= Duration::from_millis(700) && t < Duration::from_millis(2500), "closed {t:?} after it connected");
        }
        // Their places are free again: an upgrade offering the protocol's first name
        // is answered under that name, one offering the SDK's under the SDK's.
        for (offer, answer) in [("foxglove.websocket.v1", "foxglove.websocket.v1"), ("foxglove.sdk.v1", "foxglove.sdk.v1")] {
            let head = answer_once_placed(view, &upgrade(Some(offer)));
            assert!(head.starts_with("HTTP/1.1 101"), "{offer}: {head}");
            let protocol = head.lines().find(|l| l.to_ascii_lowercase().starts_with("sec-websocket-protocol:")).unwrap_or("");
            assert!(protocol.ends_with(answer), "{offer}: {head}");
        }
        // No subprotocol: the upgrade is refused.
        let head = answer_once_placed(view, &upgrade(None));
        assert!(head.starts_with("HTTP/1.1 400"), "{head}");
        // A header that never ends is cut off at 16 KiB, well before the deadline.
        let mut s = TcpStream::connect(view).expect("connects");
        let _ = s.write_all(&[b'a'; 17 * 1024]);
        let (_, closed) = read_until_closed(&mut s, Duration::from_millis(700));
        assert!(closed.is_some(), "an endless header was not cut off");
    });
    checks.await.expect("the checks pass");
    server.stop().await.expect("stops");
}

/// An explicit address that cannot be bound is an error; the default one,
/// taken, is a warning and a server without the view.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_taken_port_stops_an_explicit_view_and_skips_the_default_one() {
    let taken = std::net::TcpListener::bind("127.0.0.1:0").expect("bind");
    let mut cfg = Config::default_mock();
    cfg.foxglove.listen = FoxgloveListen::At(taken.local_addr().expect("addr"));
    let err = spawn_server(cfg).await.task.await.expect("joins").expect_err("a taken explicit port is an error");
    assert!(err.to_string().contains("binding the Foxglove live view"), "{err}");

    // 8765 held here (or by something else on this machine: the same case).
    let _default = std::net::TcpListener::bind(FoxgloveListen::DEFAULT_ADDR);
    let dir = scratch_dir("view-default");
    let mut cfg = Config::default_mock();
    cfg.ready_file = Some(dir.join("ready.json"));
    let lis = tokio::net::TcpListener::bind("127.0.0.1:0").await.expect("bind");
    cfg.listen = lis.local_addr().expect("addr");
    cfg.db = dir.join("bellows.db");
    // Through run itself: the test helpers turn the default view off.
    let shutdown = tokio_util::sync::CancellationToken::new();
    let task = tokio::spawn(bellows_server::run(lis, cfg, shutdown.clone()));
    bellows_e2e::ready_grpc_async(&dir.join("ready.json"), Duration::from_secs(20)).await.expect("serves without the view");
    assert_eq!(bellows_e2e::ready_foxglove(&dir.join("ready.json")), Ok(None));
    shutdown.cancel();
    task.await.expect("joins").expect("stops cleanly");
}

fn bellows(url: &str, args: &[&str]) -> std::process::Output {
    let bin = bellows_e2e::workspace_bin("bellows").expect("the bellows binary is built beside the tests");
    let out = std::process::Command::new(bin).arg("--server").arg(url).args(args).output().expect("runs");
    assert!(out.status.success(), "bellows {args:?}: {}", String::from_utf8_lossy(&out.stderr));
    out
}

/// A controlled run exported as MCAP, read by readers bellows did not write
/// (PyPI's mcap and mcap-protobuf-support): every topic's count is what the
/// run's samples say (the CSV export of the same run), log times never
/// decrease, every message decodes, and the summary has its chunk index.
/// Then a scene from the file is drawn by three.js in headless Chromium and
/// saved as target/viz-shots/scene.png.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_exported_run_reads_in_python_and_its_scene_draws_in_a_browser() {
    let Some(python) = bellows_e2e::viz_python() else { return };
    let server = spawn_server(Config::default_mock()).await;
    let url = server.url();
    connect_streaming(&url, "joint0").await;
    bellows(&url, &["control", "hold", "--u-deg", "14", "--v-deg", "-8", "--seconds", "2", "--feedback", "imu"]);
    let c = bellows_e2e::client(&url).await;
    let runs = c.runs().list_runs(pb::ListRunsRequest::default()).await.expect("ListRuns").into_inner().runs;
    let run = runs.iter().find(|r| r.label == "bellows control hold").expect("the hold's run");
    let got = c.runs().get_run(pb::GetRunRequest { run_id: run.run_id }).await.expect("GetRun").into_inner();
    let dir = scratch_dir("mcap");
    let file = |name: &str| dir.join(name).to_str().expect("utf-8").to_string();
    let id = run.run_id.to_string();
    bellows(&url, &["runs", "export", &id, "--format", "csv", "--out", &file("run.csv")]);
    let said = bellows(&url, &["runs", "export", &id, "--format", "mcap", "--out", &file("run.mcap")]);
    assert!(String::from_utf8_lossy(&said.stdout).contains("/joint0/scene:"), "{}", String::from_utf8_lossy(&said.stdout));
    assert!(!dir.join("run.partial").exists(), "the partial file is renamed");
    server.stop().await.expect("stops");

    let script = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("viz/read_mcap.py");
    let out = std::process::Command::new(&python)
        .arg(&script)
        // The export's default scene rate (docs/foxglove.md).
        .args([file("run.mcap"), file("run.csv"), "joint0".into(), "30".into(), file("report.json"), file("scene.json")])
        .output()
        .expect("python runs");
    assert!(out.status.success(), "read_mcap.py: {}", String::from_utf8_lossy(&out.stderr));
    let r: serde_json::Value = serde_json::from_slice(&std::fs::read(file("report.json")).expect("report")).expect("JSON");
    assert_eq!(r["decode_errors"], serde_json::json!([]), "{}", r["decode_errors"]);
    assert_eq!(r["decreasing_log_times"], 0);
    for (topic, want) in r["expected"].as_object().expect("expected counts") {
        assert_eq!(r["counts"][topic].as_u64().unwrap_or(0), want.as_u64().expect("a count"), "{topic}: {}", r["counts"]);
    }
    let samples = r["expected"]["/joint0/raw"].as_u64().expect("samples");
    assert!(samples > 500 && r["expected"]["/joint0/control"].as_u64() > Some(500), "{}", r["expected"]);
    assert!(r["expected"]["/joint0/imu"].as_u64() > Some(500), "the hold ran on the IMU: {}", r["expected"]);
    assert_eq!(r["counts"]["/joint0/events"].as_u64(), Some(got.events.len() as u64));
    let s = &r["summary"];
    assert_eq!(s["present"], true);
    assert!(s["chunk_indexes"].as_u64() >= Some(1), "{s}");
    assert_eq!(s["compression"], serde_json::json!(["lz4"]));
    let mut topics: Vec<String> = Topic::ALL.iter().map(|t| t.name("joint0")).collect();
    topics.sort();
    assert_eq!(s["channels"], serde_json::json!(topics));
    let meta = &r["metadata"]["bellows.run"];
    assert_eq!(meta["run_id"], id.as_str());
    assert_eq!(meta["label"], "bellows control hold");
    assert!(meta["config_snapshot_json"].as_str().is_some_and(|j| j.contains("geometry")));

    // The picture, drawn from the exported messages alone.
    let Some(modules) = bellows_e2e::node_modules() else { return };
    let chromium = std::path::Path::new("/usr/bin/chromium");
    if !chromium.exists() {
        assert!(!bellows_e2e::in_ci(), "CI=true: Debian's chromium is required (.ci/run installs it)");
        eprintln!("skipping the screenshot: no /usr/bin/chromium (Debian's chromium package)");
        return;
    }
    let shots = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../target/viz-shots");
    std::fs::create_dir_all(&shots).expect("a folder for the picture");
    let png = shots.join("scene.png");
    let _ = std::fs::remove_file(&png);
    let shot = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("viz/screenshot.cjs");
    let out = std::process::Command::new("node")
        .arg(&shot)
        .arg(file("scene.json"))
        .arg(&png)
        .arg(chromium)
        .env("NODE_PATH", &modules)
        .output()
        .expect("node runs");
    assert!(out.status.success(), "screenshot.cjs: {}", String::from_utf8_lossy(&out.stderr));
    let drawn: serde_json::Value = serde_json::from_slice(&out.stdout).expect("the page's counts");
    assert_eq!(drawn["errors"], serde_json::json!([]), "{drawn}");
    let scene: serde_json::Value = serde_json::from_slice(&std::fs::read(file("scene.json")).expect("scene")).expect("JSON");
    let cylinders: usize =
        scene["scene"]["entities"].as_array().expect("entities").iter().map(|e| e["cylinders"].as_array().map_or(0, Vec::len)).sum();
    assert_eq!(drawn["stats"]["cylinders"].as_u64(), Some(cylinders as u64), "every cylinder in the message is drawn");
    let ids = drawn["stats"]["ids"].as_array().expect("ids");
    assert!(ids.iter().any(|i| i == "joint0/setpoint"), "the ghost of the setpoint is in the controlled scene: {ids:?}");
    let size = std::fs::metadata(&png).expect("the screenshot").len();
    assert!(size > 20_000, "the screenshot is {size} bytes: blank?");
    eprintln!("the scene from the MCAP export is drawn in {}", png.display());
}

/// A viewer that subscribes to everything and then reads nothing fills its
/// own queue and loses messages; the sensor and a gRPC stream beside it
/// keep their rate.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stalled_viewer_never_slows_the_sensor_or_a_grpc_stream() {
    let (server, view) = view_server("view-stall", |_| {}).await;
    let mut c = connect_streaming(&server.url(), "joint0").await;

    // The viewer: subscribed to every channel, then never read again.
    let (ws, subscribed) = bellows_e2e::foxglove_viewer(view).await.expect("the viewer connects and subscribes");
    assert_eq!(subscribed, Topic::LIVE.len());

    // Meanwhile: the sensor's rate and a gRPC stream's, over 6 s.
    let before = c.get_joint("joint0").await.expect("joint").samples;
    let opts = StreamOptions { latest_only: false, queue_depth: 4096, ..Default::default() };
    let mut stream = c.stream_pose("joint0", opts, None).await.expect("StreamPose");
    let t0 = Instant::now();
    let mut got = 0u64;
    while t0.elapsed() < Duration::from_secs(6) {
        if let Ok(Ok(Some(_))) = tokio::time::timeout(Duration::from_secs(1), stream.message()).await {
            got += 1;
        }
    }
    let secs = t0.elapsed().as_secs_f64();
    let after = c.get_joint("joint0").await.expect("joint").samples;
    let sensor_hz = (after - before) as f64 / secs;
    let grpc_hz = got as f64 / secs;
    assert!(sensor_hz > 400.0, "the sensor slowed to {sensor_hz:.0} Hz");
    assert!(grpc_hz > 0.95 * sensor_hz, "the gRPC stream got {grpc_hz:.0} of {sensor_hz:.0} poses a second");
    drop(ws);
    server.stop().await.expect("stops");
}

/// A viewer offering the SDK's newest subprotocol, `foxglove.sdk.v1.1`, gets
/// the schemas once each in a table, its pose messages under its own
/// subscription id, and a Close frame when bellowsd stops.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_viewer_of_the_sdks_newest_subprotocol_gets_a_schema_table_and_a_close() {
    use futures_util::{SinkExt, StreamExt};
    use tokio_tungstenite::tungstenite::{Message, client::IntoClientRequest, http::HeaderValue};
    let (server, view) = view_server("view-v11", |_| {}).await;

    let mut req = format!("ws://{view}").into_client_request().expect("request");
    req.headers_mut().insert("sec-websocket-protocol", HeaderValue::from_static("foxglove.sdk.v1, foxglove.sdk.v1.1"));
    let (mut ws, answer) = tokio_tungstenite::connect_async(req).await.expect("upgrades");
    assert_eq!(answer.headers().get("sec-websocket-protocol").and_then(|v| v.to_str().ok()), Some("foxglove.sdk.v1.1"));
    let mut json = Vec::new();
    while json.len() < 2 {
        if let Some(Ok(Message::Text(t))) = ws.next().await {
            json.push(serde_json::from_str::<serde_json::Value>(&t).expect("json"));
        }
    }
    assert_eq!(json[0]["op"], "serverInfo");
    let adv = &json[1];
    assert_eq!(adv["op"], "advertise");
    let (schemas, channels) = (adv["schemas"].as_array().expect("a schema table"), adv["channels"].as_array().expect("channels"));
    assert_eq!(channels.len(), Topic::LIVE.len());
    assert!(channels.iter().all(|c| c["schemaId"].as_u64().is_some_and(|id| schemas.iter().any(|s| s["id"] == id))), "{adv}");
    assert!(schemas.len() <= channels.len(), "each schema once");
    let pose = channels.iter().find(|c| c["topic"] == "/joint0/pose").expect("the pose channel");

    let sub = serde_json::json!({"op": "subscribe", "subscriptions": [{"id": 42, "channelId": pose["id"]}]});
    ws.send(Message::text(sub.to_string())).await.expect("subscribes");
    let mut poses = 0;
    while poses < 50 {
        match tokio::time::timeout(Duration::from_secs(5), ws.next()).await.expect("poses arrive") {
            Some(Ok(Message::Binary(b))) => {
                assert_eq!((b[0], u32::from_le_bytes([b[1], b[2], b[3], b[4]])), (1, 42), "message data under the viewer's id");
                <pb::Pose as prost::Message>::decode(&b[13..]).expect("a bellows.v1.Pose");
                poses += 1;
            }
            Some(Ok(_)) => {}
            other => panic!("the view ended: {other:?}"),
        }
    }
    let stopping = tokio::spawn(server.stop());
    let closed = tokio::time::timeout(Duration::from_secs(10), async {
        loop {
            match ws.next().await {
                Some(Ok(Message::Close(_))) => return true,
                Some(Ok(_)) => {}
                _ => return false,
            }
        }
    })
    .await;
    assert_eq!(closed.ok(), Some(true), "bellowsd closes the view with a Close frame when it stops");
    stopping.await.expect("joins").expect("stops");
}

/// ExportRun refuses what it cannot do with the gRPC code a client can act on.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn export_run_refuses_unknown_runs_formats_and_rates() {
    let server = spawn_server(Config::default_mock()).await;
    let c = bellows_e2e::client(&server.url()).await;
    let export = |run_id: i64, format: pb::ExportFormat, scene_hz: f64| {
        let mut runs = c.runs();
        async move {
            match runs.export_run(pb::ExportRunRequest { run_id, format: format as i32, scene_hz }).await {
                Ok(s) => {
                    // An error may come as the stream's first item.
                    let mut s = s.into_inner();
                    s.message().await.map(|_| ())
                }
                Err(e) => Err(e),
            }
        }
    };
    let e = export(424_242, pb::ExportFormat::Mcap, 0.0).await.expect_err("no such run");
    assert_eq!(e.code(), tonic::Code::NotFound, "{e}");
    let e = export(1, pb::ExportFormat::Unspecified, 0.0).await.expect_err("no format");
    assert_eq!(e.code(), tonic::Code::InvalidArgument, "{e}");
    for hz in [-1.0, f64::NAN, 1e6] {
        let e = export(1, pb::ExportFormat::Mcap, hz).await.expect_err("a bad rate");
        assert_eq!(e.code(), tonic::Code::InvalidArgument, "{hz}: {e}");
        assert!(e.message().contains("scene_hz"), "{e}");
    }
    server.stop().await.expect("stops");
}
