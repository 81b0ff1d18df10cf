//! bellowsd end to end: the mock on a pty, the real serial code, gRPC over TCP.

use std::time::{Duration, Instant};

use bellows_client::{Client, ClientError, StreamItem, StreamOptions, stream_item};
use bellows_device::mock::{Control, MockDevice, MockOptions};
use bellows_e2e::{eventually, scratch_dir, spawn_server};
use bellows_proto::v1 as pb;
use bellows_server::config::{Config, DeviceSource, JointConfig};
use tonic::Code;
use tonic_health::pb::health_check_response::ServingStatus;
use tonic_health::pb::health_client::HealthClient;

mod bench;
mod calibration;
mod cli;
mod control;
mod docs;
mod heavy;
mod limits;
mod virtual_time;

use bellows_e2e::client;

/// Waits for the first pose so that the joint is known to be streaming.
async fn first_pose(c: &mut Client, joint: &str) -> bellows_client::Pose {
    bellows_e2e::first_pose(c, joint, 15).await
}

/// A server on `cfg` with joint0 streaming, and a client.
async fn serving(cfg: Config) -> (bellows_e2e::TestServer, Client) {
    let server = spawn_server(cfg).await;
    let mut c = client(&server.url()).await;
    first_pose(&mut c, "joint0").await;
    (server, c)
}

async fn collect(stream: &mut tonic::Streaming<pb::StreamPoseResponse>, n: usize) -> Vec<StreamItem> {
    let mut out = Vec::with_capacity(n);
    while out.len() < n {
        let m = tokio::time::timeout(Duration::from_secs(5), stream.message())
            .await
            .expect("a message in 5 s")
            .expect("stream ok")
            .expect("not ended");
        if let Some(item) = stream_item(m) {
            out.push(item);
        }
    }
    out
}

fn poses(items: &[StreamItem]) -> Vec<(u64, u64)> {
    items.iter().filter_map(|i| if let StreamItem::Pose(p) = i { Some((p.sequence, p.missed)) } else { None }).collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn pose_stream_has_continuous_sequence_numbers() {
    let (server, mut c) = serving(Config::default_mock()).await;
    let mut s = c.stream_pose("joint0", StreamOptions::default(), None).await.expect("stream");
    let items = collect(&mut s, 400).await;
    let seqs = poses(&items);
    for w in seqs.windows(2) {
        assert_eq!(w[1].0, w[0].0 + 1, "sequence jumped");
        assert_eq!(w[1].1, 0, "nothing missed");
    }
    let j = c.get_joint("joint0").await.expect("joint");
    assert_eq!(j.device_state, "connected");
    assert_eq!(j.active_calibration, 0, "the model default");
    server.stop().await.expect("clean shutdown");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn two_joints_at_once() {
    let mut cfg = Config::default_mock();
    cfg.joints.push(JointConfig::new("joint1", DeviceSource::Mock { payload_kg: 9.0 }));
    let server = spawn_server(cfg).await;
    let mut c = client(&server.url()).await;
    let names: Vec<String> = c.list_joints().await.expect("list").into_iter().map(|j| j.name).collect();
    assert_eq!(names, vec!["joint0", "joint1"]);
    let a = first_pose(&mut c, "joint0").await;
    let b = first_pose(&mut c, "joint1").await;
    assert_eq!(a.epoch, b.epoch, "one server run, one epoch");
    let mut sa = c.stream_pose("joint0", StreamOptions::default(), None).await.expect("stream");
    let mut sb = c.stream_pose("joint1", StreamOptions::default(), None).await.expect("stream");
    assert_eq!(poses(&collect(&mut sa, 100).await).len(), 100);
    assert_eq!(poses(&collect(&mut sb, 100).await).len(), 100);
    server.stop().await.expect("clean shutdown");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_slow_subscriber_does_not_delay_a_fast_one() {
    let (server, mut c) = serving(Config::default_mock()).await;
    // The slow one takes 30 ms per message and wants only the newest pose. Its
    // HTTP/2 window is small, as a constrained client's would be: what the
    // transport holds in flight is the client's window; what the server holds
    // for it is the policy's (one pose for latest-only).
    let channel = tonic::transport::Endpoint::from_shared(server.url())
        .expect("url")
        .initial_stream_window_size(Some(8 * 1024))
        .initial_connection_window_size(Some(16 * 1024))
        .connect()
        .await
        .expect("connect");
    let mut slow_client = pb::joint_service_client::JointServiceClient::new(channel);
    let req = pb::StreamPoseRequest { joint: "joint0".into(), policy: pb::DeliveryPolicy::LatestOnly as i32, ..Default::default() };
    let mut slow = slow_client.stream_pose(req).await.expect("stream").into_inner();
    let slow_task = tokio::spawn(async move {
        let mut missed = 0;
        for _ in 0..60 {
            let m = slow.message().await.expect("ok").expect("open");
            missed += m.missed;
            tokio::time::sleep(Duration::from_millis(30)).await;
        }
        missed
    });
    let mut fast = c.stream_pose("joint0", StreamOptions::default(), None).await.expect("stream");
    let start = Instant::now();
    let items = collect(&mut fast, 480).await;
    let elapsed = start.elapsed().as_secs_f64();
    let seqs = poses(&items);
    assert!(seqs.iter().all(|(_, m)| *m == 0), "the fast subscriber missed poses");
    // About 480 poses a second from the default chip set-up: the fast one keeps pace.
    assert!(elapsed < 1.6, "fast subscriber took {elapsed} s for 480 poses");
    let slow_missed = slow_task.await.expect("slow task");
    assert!(slow_missed > 100, "the slow subscriber should have skipped poses, missed {slow_missed}");
    let j = c.get_joint("joint0").await.expect("joint");
    assert!(j.subscriber_drops > 0);
    server.stop().await.expect("clean shutdown");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_subscriber_resumes_from_the_ring_without_loss() {
    let (server, mut c) = serving(Config::default_mock()).await;
    let mut s = c.stream_pose("joint0", StreamOptions::default(), None).await.expect("stream");
    let first = poses(&collect(&mut s, 50).await);
    let (last_seq, _) = *first.last().expect("poses");
    let epoch = c.get_pose("joint0").await.expect("pose").epoch;
    drop(s);
    tokio::time::sleep(Duration::from_millis(300)).await;
    let mut s = c.stream_pose("joint0", StreamOptions::default(), Some((epoch, last_seq))).await.expect("stream");
    let resumed = poses(&collect(&mut s, 300).await);
    assert_eq!(resumed[0].0, last_seq + 1, "resume continues right after the last pose");
    for w in resumed.windows(2) {
        assert_eq!(w[1].0, w[0].0 + 1);
    }
    // A resume point beyond anything this epoch has numbered is refused, not trusted.
    let e = c.stream_pose("joint0", StreamOptions::default(), Some((epoch, u64::MAX))).await.expect_err("beyond the newest");
    assert!(matches!(e, ClientError::InvalidArgument(ref m) if m.contains("beyond the newest")), "{e}");
    // From another epoch (a restarted server) the client is told exactly that.
    let mut s = c.stream_pose("joint0", StreamOptions::default(), Some((epoch - 1, 10))).await.expect("stream");
    match collect(&mut s, 1).await.remove(0) {
        StreamItem::Gap { first, reason, .. } => {
            assert_eq!(first, 11);
            assert!(reason.contains("epoch"), "{reason}");
        }
        other => panic!("expected a gap, got {other:?}"),
    }
    server.stop().await.expect("clean shutdown");
}

/// The emulated bridge behind a pty in this test (so that the test can
/// control it), a server on it as joint `arm`, and a client that has seen a pose.
async fn pty_rig(tag: &str) -> (MockDevice, bellows_e2e::TestServer, bellows_client::Client) {
    let dir = scratch_dir(tag);
    let mock = MockDevice::spawn(MockOptions { link: Some(dir.join("bridge")), ..Default::default() }).expect("mock");
    let mut cfg = Config::default_mock();
    cfg.joints = vec![JointConfig::new("arm", DeviceSource::Serial(mock.link_path().to_path_buf()))];
    let server = spawn_server(cfg).await;
    let mut c = client(&server.url()).await;
    first_pose(&mut c, "arm").await;
    (mock, server, c)
}

/// A bridge that stops streaming but goes on answering (its heartbeats are
/// acknowledged, so the link looks up) is noticed and started again, with a
/// counter on the joint and an event in the run log; a reset of the bridge
/// (its Boot frame in mid-session) is set up again on the same port.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_bridge_that_stops_streaming_or_reboots_is_started_again_without_a_person() {
    let (mock, server, mut c) = pty_rig("restart").await;
    let j = c.get_joint("arm").await.expect("joint");
    assert_eq!((j.bridge.boots, j.bridge.reset_cause.as_str()), (1, "external"), "the open reset the emulated board: {:?}", j.bridge);
    let runs = c.runs();
    let run = bellows_e2e::start_run(&c, "arm", "restart").await;
    mock.control(Control::ForgetStream);
    let j = eventually(10, || {
        let mut c = c.clone();
        async move { c.get_joint("arm").await.ok().filter(|j| j.bridge_restarts == 1) }
    })
    .await;
    let samples = j.samples;
    eventually(10, || {
        let mut c = c.clone();
        async move { c.get_joint("arm").await.ok().filter(|j| j.samples > samples + 100) }
    })
    .await;
    mock.control(Control::ResetBridge);
    let j = eventually(10, || {
        let mut c = c.clone();
        async move { c.get_joint("arm").await.ok().filter(|j| j.bridge_reboots == 1 && j.device_state == "connected") }
    })
    .await;
    assert_eq!((j.bridge.boots, j.bridge.reset_cause.as_str(), j.reconnects), (2, "brown_out", 0), "{j:?}");
    let got = eventually(10, || {
        let mut runs = runs.clone();
        async move {
            let r = runs.get_run(pb::GetRunRequest { run_id: run }).await.ok()?.into_inner();
            (r.events.iter().any(|e| e.kind == "bridge_restarted") && r.events.iter().any(|e| e.kind == "bridge_rebooted")).then_some(r)
        }
    })
    .await;
    assert!(got.events.iter().any(|e| e.kind == "bridge_rebooted" && e.detail.contains("brown_out")), "{:?}", got.events);
    server.stop().await.expect("clean shutdown");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn device_unplug_shows_in_health_and_the_stream_then_recovers() {
    // The mock runs here, so the test can pull its plug.
    let (mock, server, mut c) = pty_rig("unplug").await;
    let channel = tonic::transport::Endpoint::from_shared(server.url()).expect("url").connect().await.expect("connect");
    let mut health = HealthClient::new(channel);
    let status = |h: &mut HealthClient<tonic::transport::Channel>, name: &'static str| {
        let mut h = h.clone();
        async move { h.check(tonic_health::pb::HealthCheckRequest { service: name.into() }).await.map(|r| r.into_inner().status()) }
    };
    assert_eq!(status(&mut health, "arm").await.expect("known"), ServingStatus::Serving);
    assert_eq!(status(&mut health, "").await.expect("overall"), ServingStatus::Serving);
    for service in ["bellows.v1.JointService", "bellows.v1.ControlService", "bellows.v1.RunService", "bellows.v1.CalibrationService"] {
        assert_eq!(status(&mut health, service).await.expect("a service by its full name"), ServingStatus::Serving, "{service}");
    }
    let mut s = c.stream_pose("arm", StreamOptions::default(), None).await.expect("stream");
    collect(&mut s, 20).await;
    mock.control(Control::Disconnect(1.0));
    eventually(15, || {
        let mut h = health.clone();
        async move {
            (h.check(tonic_health::pb::HealthCheckRequest { service: "arm".into() }).await.ok()?.into_inner().status()
                == ServingStatus::NotServing)
                .then_some(())
        }
    })
    .await;
    let j = c.get_joint("arm").await.expect("joint");
    assert_eq!(j.device_state, "reconnecting", "{j:?}");
    assert!(!j.device_state_reason.is_empty());
    // After the pty comes back the stream reports the gap and goes on.
    let mut saw_gap = false;
    let deadline = Instant::now() + Duration::from_secs(15);
    let mut after = 0;
    while after < 20 {
        assert!(Instant::now() < deadline, "no recovery");
        let m = tokio::time::timeout(Duration::from_secs(10), s.message()).await.expect("message").expect("ok").expect("open");
        match stream_item(m) {
            Some(StreamItem::Gap { reason, .. }) => {
                assert!(reason.contains("reconnected"), "{reason}");
                saw_gap = true;
            }
            Some(StreamItem::Pose(..)) if saw_gap => after += 1,
            _ => {}
        }
    }
    assert_eq!(status(&mut health, "arm").await.expect("known"), ServingStatus::Serving);
    assert!(c.get_joint("arm").await.expect("joint").reconnects >= 1);
    server.stop().await.expect("clean shutdown");
    drop(mock);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_requests_say_what_is_wrong() {
    let (server, mut c) = serving(Config::default_mock()).await;
    match c.get_pose("elbow").await {
        Err(ClientError::NotFound(m)) => assert!(m.contains("elbow"), "{m}"),
        other => panic!("{other:?}"),
    }
    let mut raw = c.joint_service();
    let bad_rate = pb::StreamPoseRequest { joint: "joint0".into(), max_rate_hz: -5.0, ..Default::default() };
    let e = raw.stream_pose(bad_rate).await.expect_err("negative rate");
    assert_eq!(e.code(), Code::InvalidArgument);
    assert!(e.message().contains("max_rate_hz"), "{}", e.message());
    // A rate so small its interval would not fit a Duration is refused, not a panic.
    let tiny = pb::StreamPoseRequest { joint: "joint0".into(), max_rate_hz: 1e-300, ..Default::default() };
    let e = raw.stream_pose(tiny).await.expect_err("tiny rate");
    assert_eq!(e.code(), Code::InvalidArgument, "{e}");
    let deep = pb::StreamPoseRequest { joint: "joint0".into(), queue_depth: 1_000_000, ..Default::default() };
    assert_eq!(raw.stream_pose(deep).await.expect_err("too deep").code(), Code::InvalidArgument);
    // An LDC1614 configuration that breaks the datasheet: RCOUNT 8 is too short.
    let mut cfg = raw
        .get_device_config(pb::GetDeviceConfigRequest { joint: "joint0".into() })
        .await
        .expect("config")
        .into_inner()
        .ldc_config
        .expect("set");
    cfg.channels[2].rcount = 8;
    let e = raw
        .set_device_config(pb::SetDeviceConfigRequest { joint: "joint0".into(), ldc_config: Some(cfg.clone()) })
        .await
        .expect_err("invalid");
    assert_eq!(e.code(), Code::InvalidArgument);
    assert!(e.message().contains("channel 2") && e.message().contains("RCOUNT"), "{}", e.message());
    cfg.channels.pop();
    let e =
        raw.set_device_config(pb::SetDeviceConfigRequest { joint: "joint0".into(), ldc_config: Some(cfg) }).await.expect_err("3 channels");
    assert!(e.message().contains("4 channels"), "{}", e.message());
    server.stop().await.expect("clean shutdown");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_valid_device_config_is_applied_and_streaming_resumes() {
    let (server, mut c) = serving(Config::default_mock()).await;
    let mut raw = c.joint_service();
    let mut cfg = raw
        .get_device_config(pb::GetDeviceConfigRequest { joint: "joint0".into() })
        .await
        .expect("config")
        .into_inner()
        .ldc_config
        .expect("set");
    for ch in &mut cfg.channels {
        ch.rcount = 0x0800;
    }
    let applied = raw
        .set_device_config(pb::SetDeviceConfigRequest { joint: "joint0".into(), ldc_config: Some(cfg) })
        .await
        .expect("valid")
        .into_inner();
    let mut cfg = applied.ldc_config.expect("set");
    assert!(cfg.channels.iter().all(|c| c.rcount == 0x0800));
    let before = c.get_joint("joint0").await.expect("joint").samples;
    eventually(10, || {
        let mut c = c.clone();
        async move { (c.get_joint("joint0").await.ok()?.samples > before + 50).then_some(()) }
    })
    .await;
    // While a session holds the joint, a change is refused as CalibrateDrive is.
    let s = c.open_control("joint0", pb::FeedbackSource::Inductance, None, "holds").await.expect("opens");
    cfg.channels[0].idrive += 1;
    let e = raw
        .set_device_config(pb::SetDeviceConfigRequest { joint: "joint0".into(), ldc_config: Some(cfg.clone()) })
        .await
        .expect_err("refused during a session");
    assert_eq!(e.code(), Code::FailedPrecondition);
    assert!(e.message().contains("joint joint0 is controlled by anonymous") && e.message().contains("Stop it or wait"), "{}", e.message());
    let drive =
        raw.calibrate_drive(pb::CalibrateDriveRequest { joint: "joint0".into(), ..Default::default() }).await.expect_err("also refused");
    assert_eq!(drive.message().split(" (session").next(), e.message().split(" (session").next(), "the same message");
    s.finish().await.expect("finish");
    server.stop().await.expect("clean shutdown");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn shutdown_ends_streams_with_a_status() {
    let (server, mut c) = serving(Config::default_mock()).await;
    let mut s = c.stream_pose("joint0", StreamOptions::default(), None).await.expect("stream");
    collect(&mut s, 10).await;
    let shutdown = server.shutdown.clone();
    shutdown.cancel();
    let end = loop {
        match tokio::time::timeout(Duration::from_secs(5), s.message()).await.expect("ends in time") {
            Ok(Some(_)) => continue,
            Ok(None) => break None,
            Err(status) => break Some(status),
        }
    };
    let status = end.expect("the stream ends with a status, not silently");
    assert_eq!(status.code(), Code::Unavailable);
    assert!(status.message().contains("shutting down"));
    server.task.await.expect("joins").expect("run returns Ok");
}

fn token(name: &str, secret: &str, role: bellows_server::auth::Role) -> bellows_server::auth::TokenEntry {
    bellows_server::auth::TokenEntry { name: name.into(), token: secret.into(), role }
}

async fn as_user(url: &str, secret: Option<&str>) -> Client {
    let opts = bellows_client::ConnectOptions { token: secret.map(String::from), ..Default::default() };
    let url = url.to_string();
    eventually(10, move || {
        let opts = opts.clone();
        let url = url.clone();
        async move { Client::connect_with(&url, &opts).await.ok() }
    })
    .await
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn tokens_and_roles_are_enforced() {
    use bellows_server::auth::Role;
    let mut cfg = Config::default_mock();
    cfg.tokens = vec![
        token("vera", "viewer-secret-0123456789", Role::Viewer),
        token("otto", "operator-secret-0123456789", Role::Operator),
        token("ada", "admin-secret-0123456789", Role::Admin),
    ];
    let server = spawn_server(cfg).await;
    let url = server.url();
    let mut viewer = as_user(&url, Some("viewer-secret-0123456789")).await;
    first_pose(&mut viewer, "joint0").await;
    // No token, a wrong token: UNAUTHENTICATED.
    match as_user(&url, None).await.get_pose("joint0").await {
        Err(ClientError::Unauthenticated(m)) => assert!(m.contains("authorization"), "{m}"),
        other => panic!("{other:?}"),
    }
    assert!(matches!(as_user(&url, Some("guess-guess-guess-guess")).await.list_joints().await, Err(ClientError::Unauthenticated(_))));
    // The viewer reads but may not configure or reconnect.
    let cfg_req = |c: &Client| {
        let mut raw = c.joint_service();
        async move {
            let cfg = raw.get_device_config(pb::GetDeviceConfigRequest { joint: "joint0".into() }).await?.into_inner().ldc_config;
            raw.set_device_config(pb::SetDeviceConfigRequest { joint: "joint0".into(), ldc_config: cfg }).await.map(|_| ())
        }
    };
    let e = cfg_req(&viewer).await.expect_err("viewer");
    assert_eq!(e.code(), Code::PermissionDenied);
    assert!(e.message().contains("vera") && e.message().contains("Admin"), "{}", e.message());
    let reconnect = |c: &Client| {
        let mut raw = c.joint_service();
        async move { raw.reconnect_device(pb::ReconnectDeviceRequest { joint: "joint0".into() }).await.map(|_| ()) }
    };
    assert_eq!(reconnect(&viewer).await.expect_err("viewer").code(), Code::PermissionDenied);
    // The operator may reconnect, not configure; the admin may do both (roles nest).
    let operator = as_user(&url, Some("operator-secret-0123456789")).await;
    reconnect(&operator).await.expect("operator reconnects");
    assert_eq!(cfg_req(&operator).await.expect_err("operator").code(), Code::PermissionDenied);
    let mut admin = as_user(&url, Some("admin-secret-0123456789")).await;
    first_pose(&mut admin, "joint0").await;
    cfg_req(&admin).await.expect("admin configures");
    assert!(admin.get_pose("joint0").await.is_ok(), "admin ⊇ viewer");
    // Health stays open for load balancers.
    let mut health = HealthClient::new(as_user(&url, None).await.channel());
    let r = health.check(tonic_health::pb::HealthCheckRequest { service: String::new() }).await.expect("open");
    assert_eq!(r.into_inner().status(), ServingStatus::Serving);
    server.stop().await.expect("clean shutdown");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn tls_with_a_certificate_made_in_the_test() {
    let dir = scratch_dir("tls");
    let certified = rcgen::generate_simple_self_signed(vec!["localhost".to_string()]).expect("self-signed certificate");
    let cert_pem = certified.cert.pem();
    std::fs::write(dir.join("cert.pem"), &cert_pem).expect("write");
    std::fs::write(dir.join("key.pem"), certified.signing_key.serialize_pem()).expect("write");
    let mut cfg = Config::default_mock();
    cfg.tls = Some(bellows_server::config::TlsFiles { cert: dir.join("cert.pem"), key: dir.join("key.pem") });
    let server = spawn_server(cfg).await;
    let url = format!("https://localhost:{}", server.addr.port());
    let opts = bellows_client::ConnectOptions {
        tls_ca_pem: Some(cert_pem.into_bytes()),
        tls_domain: Some("localhost".into()),
        ..Default::default()
    };
    let mut c = eventually(10, || {
        let opts = opts.clone();
        let url = url.clone();
        async move { Client::connect_with(&url, &opts).await.ok() }
    })
    .await;
    let p = first_pose(&mut c, "joint0").await;
    assert!(p.sequence > 0);
    // Plain text against the TLS port does not get an answer.
    let plain = Client::connect(&server.url()).await;
    match plain {
        Err(_) => {}
        Ok(mut pc) => assert!(pc.list_joints().await.is_err(), "plaintext must not work against TLS"),
    }
    // The CLI: plain text to the TLS port is "unavailable" (exit 3), and a
    // TLS failure says what failed.
    let bin = bellows_e2e::workspace_bin("bellows").expect("the bellows binary is built beside the tests");
    let cli = |args: &[&str]| std::process::Command::new(&bin).args(args).output().expect("runs");
    let plain = cli(&["--server", &server.url(), "joints"]);
    let says = |o: &std::process::Output, what: &str| {
        let err = String::from_utf8_lossy(&o.stderr).to_string();
        assert_eq!(o.status.code(), Some(3), "{err}");
        assert!(err.contains(what), "expected {what:?} in: {err}");
    };
    says(&plain, "use an https:// address");
    let other = rcgen::generate_simple_self_signed(vec!["localhost".to_string()]).expect("another certificate");
    std::fs::write(dir.join("other.pem"), other.cert.pem()).expect("write");
    let ca = dir.join("cert.pem");
    let other_ca = dir.join("other.pem");
    let wrong_ca = cli(&["--server", &url, "--tls-ca", other_ca.to_str().expect("utf-8"), "joints"]);
    says(&wrong_ca, "not signed by the CA given with --tls-ca");
    let ip_url = format!("https://127.0.0.1:{}", server.addr.port());
    let wrong_name = cli(&["--server", &ip_url, "--tls-ca", ca.to_str().expect("utf-8"), "joints"]);
    says(&wrong_name, "not issued for the name in the address");
    let no_ca = cli(&["--server", &url, "joints"]);
    says(&no_ca, "needs --tls-ca");
    server.stop().await.expect("clean shutdown");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
#[allow(clippy::too_many_lines, reason = "one end-to-end story, read top to bottom")]
async fn runs_record_list_page_read_and_refuse_bad_queries() {
    use bellows_proto::v1::run_service_client::RunServiceClient;
    let (server, c) = serving(Config::default_mock()).await;
    let mut runs = RunServiceClient::with_interceptor(c.channel(), c.interceptor());
    let start = |label: &str| pb::StartRunRequest { joint: "joint0".into(), label: label.into(), notes: String::new() };
    let a = runs.start_run(start("first")).await.expect("starts").into_inner().run.expect("run");
    assert_eq!(a.started_by, "anonymous");
    // One run per joint at a time.
    let e = runs.start_run(start("second")).await.expect_err("already recording");
    assert_eq!(e.code(), Code::FailedPrecondition);
    assert!(e.message().contains(&a.run_id.to_string()), "{}", e.message());
    tokio::time::sleep(Duration::from_millis(500)).await;
    // A configuration change during the run is recorded as an event.
    let mut raw = c.joint_service();
    let cfg = raw.get_device_config(pb::GetDeviceConfigRequest { joint: "joint0".into() }).await.expect("config").into_inner().ldc_config;
    raw.set_device_config(pb::SetDeviceConfigRequest { joint: "joint0".into(), ldc_config: cfg }).await.expect("applies");
    tokio::time::sleep(Duration::from_millis(500)).await;
    let stopped = runs.stop_run(pb::StopRunRequest { run_id: a.run_id }).await.expect("stops").into_inner().run.expect("run");
    let shown = runs.get_run(pb::GetRunRequest { run_id: a.run_id }).await.expect("shows").into_inner();
    assert!(shown.events.iter().any(|e| e.kind == "config_change" && e.detail.contains("rcount")), "{:?}", shown.events);
    // The simulated joint's IMU was recorded with the samples, and the summary compares them.
    let summary = shown.run.expect("run");
    assert!(summary.imu_samples > summary.sample_count / 2, "{} of {} samples carry the IMU", summary.imu_samples, summary.sample_count);
    let rms = summary.rms_imu_error_deg.expect("an RMS against the IMU");
    // The model-default calibration does not know the as-built errors: degrees, not tens of degrees.
    assert!(rms > 0.1 && rms < 20.0, "{rms}°");
    assert!(stopped.sample_count > 200, "{} samples in 0.8 s", stopped.sample_count);
    assert_eq!(stopped.state, pb::RunState::Completed as i32);
    let b = runs.start_run(start("second")).await.expect("starts").into_inner().run.expect("run");
    tokio::time::sleep(Duration::from_millis(200)).await;
    runs.stop_run(pb::StopRunRequest { run_id: b.run_id }).await.expect("stops");
    // Filters and pages.
    let lister = runs.clone();
    let list = |req: pb::ListRunsRequest| {
        let mut r = lister.clone();
        async move { r.list_runs(req).await.map(|x| x.into_inner()) }
    };
    let by_label = list(pb::ListRunsRequest { label: "first".into(), ..Default::default() }).await.expect("lists");
    assert_eq!(by_label.runs.iter().map(|r| r.run_id).collect::<Vec<_>>(), vec![a.run_id]);
    // The first run's summaries were computed by its GetRun and kept, so the
    // listing has them without reading a sample; the second's were never asked for.
    let listed = list(pb::ListRunsRequest::default()).await.expect("lists");
    let find = |id: i64| listed.runs.iter().find(|r| r.run_id == id).expect("listed");
    let (la, lb) = (find(a.run_id), find(b.run_id));
    assert!(la.has_error_summary, "{la:?}");
    assert_eq!((la.rms_imu_error_deg, la.imu_samples), (summary.rms_imu_error_deg, summary.imu_samples));
    assert!(!lb.has_error_summary && lb.rms_imu_error_deg.is_none() && lb.imu_samples == 0, "{lb:?}");
    let p1 = list(pb::ListRunsRequest { page_size: 1, ..Default::default() }).await.expect("lists");
    assert_eq!(p1.runs[0].run_id, b.run_id);
    let p2 = list(pb::ListRunsRequest { page_size: 1, page_token: p1.next_page_token.clone(), ..Default::default() }).await.expect("lists");
    assert_eq!(p2.runs[0].run_id, a.run_id);
    // ReadRun with decimation: every 10th, in order, all from this run.
    let mut s = runs.read_run(pb::ReadRunRequest { run_id: a.run_id, every: 10, ..Default::default() }).await.expect("reads").into_inner();
    let mut got = Vec::new();
    while let Some(batch) = s.message().await.expect("ok") {
        got.extend(batch.samples);
    }
    assert_eq!(got.len() as i64, (stopped.sample_count + 9) / 10);
    for w in got.windows(2) {
        assert_eq!(w[1].sequence, w[0].sequence + 10);
    }
    assert!(got.iter().all(|x| x.raw.len() == 4 && x.inductance_h.len() == 4));
    // The columnar form carries the very same samples, byte for byte once decoded.
    let columnar = pb::ReadRunRequest { run_id: a.run_id, every: 10, columnar: true, ..Default::default() };
    let mut s = runs.read_run(columnar).await.expect("reads").into_inner();
    let mut cols = Vec::new();
    while let Some(batch) = s.message().await.expect("ok") {
        assert!(batch.samples.is_empty() && batch.columns.is_some(), "a columnar read sends columns only");
        cols.extend(bellows_client::batch_samples(batch).expect("well-formed columns"));
    }
    assert_eq!(cols.len(), got.len());
    for (c, r) in cols.iter().zip(&got) {
        assert_eq!(prost::Message::encode_to_vec(c), prost::Message::encode_to_vec(r), "sample {}", r.sequence);
    }
    // Bad queries.
    let t = |s: i64| Some(prost_types::Timestamp { seconds: s, nanos: 0 });
    let e = list(pb::ListRunsRequest { start_after: t(200), start_before: t(100), ..Default::default() }).await.expect_err("reversed");
    assert_eq!(e.code(), Code::InvalidArgument);
    assert!(e.message().contains("reversed"), "{}", e.message());
    let e = list(pb::ListRunsRequest { page_token: "garbage".into(), ..Default::default() }).await.expect_err("bad token");
    assert_eq!(e.code(), Code::InvalidArgument);
    let e = runs.get_run(pb::GetRunRequest { run_id: 4242 }).await.expect_err("unknown");
    assert_eq!(e.code(), Code::NotFound);
    assert!(e.message().contains("4242"));
    let e = runs
        .read_run(pb::ReadRunRequest { run_id: a.run_id, from_time: t(200), to_time: t(100), ..Default::default() })
        .await
        .expect_err("reversed");
    assert_eq!(e.code(), Code::InvalidArgument);
    runs.delete_run(pb::DeleteRunRequest { run_id: a.run_id, force: false }).await.expect("deletes");
    assert_eq!(runs.get_run(pb::GetRunRequest { run_id: a.run_id }).await.expect_err("gone").code(), Code::NotFound);
    server.stop().await.expect("clean shutdown");
}

/// On the mock clock: the ring moves past the resume point in 1.5 s of
/// the server's time, however long the machine takes over it.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_resume_older_than_the_ring_is_backfilled_from_the_run_log() {
    use bellows_proto::v1::run_service_client::RunServiceClient;
    let mut cfg = Config::default_mock();
    // A ring of about 60 poses (0.1 s at the default rate).
    cfg.ring = Duration::from_millis(100);
    let vt = bellows_e2e::virtual_time::VirtualTime::new();
    let (server, mut c) = vt.serving(cfg).await;
    let limit = Duration::from_secs(10);
    let before_run = c.get_pose("joint0").await.expect("pose").sequence;
    let mut runs = RunServiceClient::with_interceptor(c.channel(), c.interceptor());
    runs.start_run(pb::StartRunRequest { joint: "joint0".into(), label: "resume".into(), notes: String::new() }).await.expect("starts");
    let mut s = c.stream_pose("joint0", StreamOptions::default(), None).await.expect("stream");
    let first = poses(&vt.while_running(limit, collect(&mut s, 100)).await);
    let (last_seq, _) = *first.last().expect("poses");
    let epoch = c.get_pose("joint0").await.expect("pose").epoch;
    drop(s);
    // Long enough for the ring to move well past the resume point.
    vt.run_for(Duration::from_millis(1500)).await;
    let mut s = c.stream_pose("joint0", StreamOptions::default(), Some((epoch, last_seq))).await.expect("stream");
    let items = vt.while_running(limit, collect(&mut s, 900)).await;
    assert!(
        items.iter().all(|i| matches!(i, StreamItem::Pose(..))),
        "no gap while the joint was recording: {:?}",
        items.iter().find(|i| !matches!(i, StreamItem::Pose(..)))
    );
    let seqs = poses(&items);
    assert_eq!(seqs[0].0, last_seq + 1);
    for w in seqs.windows(2) {
        assert_eq!(w[1].0, w[0].0 + 1, "log and ring join without a hole");
    }
    // From before the run started: a gap for what was never recorded, then poses.
    let mut s = c.stream_pose("joint0", StreamOptions::default(), Some((epoch, before_run.saturating_sub(200)))).await.expect("stream");
    match vt.while_running(limit, collect(&mut s, 1)).await.remove(0) {
        StreamItem::Gap { reason, .. } => assert!(reason.contains("run log"), "{reason}"),
        other => panic!("expected a gap first, got {other:?}"),
    }
    server.stop().await.expect("clean shutdown");
}

/// The store failing at run time turns the server's overall health to
/// NOT_SERVING, and back once writes succeed again. The failure is made
/// real: a trigger, added through a second connection to the same file,
/// makes SQLite refuse every sample block the writer commits.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn health_follows_the_store_when_writes_fail_at_run_time() {
    let db = scratch_dir("store-health").join("bellows.db");
    let server = bellows_e2e::spawn_server_on(Config::default_mock(), db.clone()).await;
    let mut c = client(&server.url()).await;
    first_pose(&mut c, "joint0").await;
    let channel = tonic::transport::Endpoint::from_shared(server.url()).expect("url").connect().await.expect("connect");
    let health = HealthClient::new(channel);
    let overall = |want: ServingStatus| {
        let h = health.clone();
        eventually(10, move || {
            let mut h = h.clone();
            async move {
                let s = h.check(tonic_health::pb::HealthCheckRequest { service: String::new() }).await.ok()?.into_inner().status();
                (s == want).then_some(())
            }
        })
    };
    overall(ServingStatus::Serving).await;
    c.runs().start_run(pb::StartRunRequest { joint: "joint0".into(), label: "doomed".into(), ..Default::default() }).await.expect("runs");
    let side = sqlx::SqlitePool::connect_with(sqlx::sqlite::SqliteConnectOptions::new().filename(&db)).await.expect("a second connection");
    sqlx::query("CREATE TRIGGER fail_writes BEFORE INSERT ON sample_blocks BEGIN SELECT RAISE(ABORT, 'injected write failure'); END")
        .execute(&side)
        .await
        .expect("trigger");
    overall(ServingStatus::NotServing).await;
    sqlx::query("DROP TRIGGER fail_writes").execute(&side).await.expect("dropped");
    overall(ServingStatus::Serving).await;
    side.close().await;
    server.stop().await.expect("clean stop");
}

/// A bad TLS file stops the server before it opens (or creates) its
/// database or starts a device, with the file named.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_tls_files_are_reported_before_the_database_is_opened() {
    let dir = scratch_dir("bad-tls");
    std::fs::write(dir.join("cert.pem"), "not a certificate").expect("write");
    std::fs::write(dir.join("key.pem"), "not a key").expect("write");
    let mut cfg = Config::default_mock();
    cfg.tls = Some(bellows_server::config::TlsFiles { cert: dir.join("cert.pem"), key: dir.join("key.pem") });
    let db = dir.join("bellows.db");
    let server = bellows_e2e::spawn_server_on(cfg, db.clone()).await;
    let e = tokio::time::timeout(Duration::from_secs(10), server.task).await.expect("returns").expect("no panic").unwrap_err();
    assert!(e.to_string().contains("TLS") && e.to_string().contains("certificate"), "{e}");
    assert!(!db.exists() && !dir.join("bellows.db.lock").exists(), "the database was touched before TLS was checked");
}

/// ListRuns stays under the message limit however large its runs are: 300
/// runs of the longest label and notes allowed (about 6 MB in all) come back
/// in pages cut by size, each of which a default client decodes.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn list_runs_pages_by_bytes_so_maximal_runs_never_exceed_the_message_limit() {
    let (server, c) = serving(Config::default_mock()).await;
    let mut runs = c.runs();
    // Four-byte characters: 256 of them is the longest label, 1 KiB.
    let label = "𝄞".repeat(bellows_server::limits::LABEL_MAX_CHARS);
    let notes = "n".repeat(bellows_server::limits::NOTES_MAX_BYTES);
    for _ in 0..300 {
        let r = runs
            .start_run(pb::StartRunRequest { joint: "joint0".into(), label: label.clone(), notes: notes.clone() })
            .await
            .expect("a maximal run starts")
            .into_inner();
        runs.stop_run(pb::StopRunRequest { run_id: r.run.expect("run").run_id }).await.expect("stops");
    }
    let (mut seen, mut pages, mut token) = (0, 0, String::new());
    loop {
        let page = runs
            .list_runs(pb::ListRunsRequest { page_size: 1000, page_token: token.clone(), ..Default::default() })
            .await
            .expect("every page decodes under the default 4 MiB limit")
            .into_inner();
        assert!(prost::Message::encoded_len(&page) < 4 * 1024 * 1024);
        seen += page.runs.len();
        pages += 1;
        if page.next_page_token.is_empty() {
            break;
        }
        token = page.next_page_token;
    }
    assert_eq!(seen, 300);
    assert!(pages >= 2, "300 runs of ~17 KiB cannot fit one 3 MiB page");
    server.stop().await.expect("clean stop");
}

/// A simulated joint's directory of pty links is removed at shutdown, and
/// those that dead bellowsd processes left behind are removed at start.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn simulated_joints_leave_no_directories_behind() {
    // A process id above Linux's pid_max: never alive.
    let stale = std::env::temp_dir().join("bellowsd-999999999-1-0");
    std::fs::create_dir_all(&stale).expect("a stale directory");
    let (server, mut c) = serving(Config::default_mock()).await;
    assert!(!stale.exists(), "a dead process's directory must be removed at start");
    let path = std::path::PathBuf::from(c.get_joint("joint0").await.expect("joint").device_path);
    let dir = path.parent().expect("the link's directory").to_path_buf();
    assert!(dir.exists(), "{}", dir.display());
    server.stop().await.expect("clean stop");
    assert!(!dir.exists(), "{} left behind", dir.display());
}

/// A TCP proxy on 127.0.0.1:`port` (0: any) to the address in `target`,
/// whose connections all close when `stop` fires: a network that drops.
async fn proxy(
    port: u16,
    target: std::sync::Arc<std::sync::Mutex<std::net::SocketAddr>>,
    stop: tokio_util::sync::CancellationToken,
) -> u16 {
    let listener = tokio::net::TcpListener::bind(("127.0.0.1", port)).await.expect("the proxy's port");
    let port = listener.local_addr().expect("addr").port();
    tokio::spawn(async move {
        loop {
            let (mut inbound, _) = tokio::select! {
                () = stop.cancelled() => return,
                a = listener.accept() => match a { Ok(a) => a, Err(_) => continue },
            };
            let to = *target.lock().expect("target");
            let stop = stop.clone();
            tokio::spawn(async move {
                let Ok(mut outbound) = tokio::net::TcpStream::connect(to).await else { return };
                tokio::select! {
                    () = stop.cancelled() => {}
                    _ = tokio::io::copy_bidirectional(&mut inbound, &mut outbound) => {}
                }
            });
        }
    });
    port
}

/// The next pose of `s`, or `None` for a gap.
async fn next_pose(s: &mut bellows_client::ResumingStream) -> Option<bellows_client::Pose> {
    match s.next(Duration::from_secs(20)).await.expect("an item") {
        StreamItem::Pose(p) => Some(*p),
        StreamItem::Gap { .. } => None,
    }
}

/// `pose --follow`'s stream: across a dropped connection it resumes where
/// it left off, every pose once and in order; across a server restart it
/// says that the old epoch's poses are gone and goes on with the new one.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_resuming_stream_resumes_after_a_drop_and_reports_a_restart() {
    use bellows_client::ResumingStream;
    let server = spawn_server(Config::default_mock()).await;
    let mut c = client(&server.url()).await;
    first_pose(&mut c, "joint0").await;
    let target = std::sync::Arc::new(std::sync::Mutex::new(server.addr));
    let stop = tokio_util::sync::CancellationToken::new();
    let port = proxy(0, std::sync::Arc::clone(&target), stop.clone()).await;
    let opts = StreamOptions { queue_depth: 4096, ..Default::default() };
    let mut s = ResumingStream::new(&format!("http://127.0.0.1:{port}"), Default::default(), "joint0", opts);
    let mut last = None;
    for _ in 0..50 {
        if let Some(p) = next_pose(&mut s).await {
            last = Some((p.epoch, p.sequence));
        }
    }
    let (epoch, mut seq) = last.expect("poses before the drop");
    // The network drops for half a second; poses go on being made meanwhile.
    stop.cancel();
    tokio::time::sleep(Duration::from_millis(500)).await;
    let stop = tokio_util::sync::CancellationToken::new();
    proxy(port, std::sync::Arc::clone(&target), stop.clone()).await;
    for _ in 0..400 {
        let p = next_pose(&mut s).await.expect("no gap: the ring holds what the drop missed");
        assert_eq!((p.epoch, p.sequence), (epoch, seq + 1), "every pose once, in order");
        seq = p.sequence;
    }
    // A restart: a new server (a new epoch) behind the same proxy.
    server.stop().await.expect("clean stop");
    let second = spawn_server(Config::default_mock()).await;
    *target.lock().expect("target") = second.addr;
    let gap = loop {
        match s.next(Duration::from_secs(20)).await.expect("an item") {
            StreamItem::Gap { first, last, reason } => break (first, last, reason),
            // The old server's last poses, still in flight when it stopped.
            StreamItem::Pose(p) => {
                assert_eq!((p.epoch, p.sequence), (epoch, seq + 1), "a new epoch's pose before the gap");
                seq = p.sequence;
            }
        }
    };
    assert_eq!((gap.0, gap.1), (seq + 1, u64::MAX), "{}", gap.2);
    assert!(gap.2.contains("restarted"), "{}", gap.2);
    let p = next_pose(&mut s).await.expect("the new server's poses");
    assert_ne!(p.epoch, epoch);
    stop.cancel();
    second.stop().await.expect("clean stop");
}
