//! `stream` and its baseline: pose latency and bellowsd's CPU against a bare tonic forwarder.

use super::*;

/// What the bench's subscribers read of a `StreamPoseResponse`: the pose's
/// sequence and host time and the missed count. prost skips the other
/// fields without building them, so the load generator, which shares the
/// two cores with the server it measures, spends as little as it can; the
/// baseline is read the same way.
#[derive(Clone, PartialEq, prost::Message)]
struct LightResponse {
    #[prost(message, optional, tag = "1")]
    pose: Option<LightPose>,
    #[prost(uint64, tag = "3")]
    missed: u64,
}

/// A `bellows.v1.Pose`'s sequence (field 1) and host time (field 4).
#[derive(Clone, PartialEq, prost::Message)]
struct LightPose {
    #[prost(uint64, tag = "1")]
    sequence: u64,
    #[prost(message, optional, tag = "4")]
    host_time: Option<prost_types::Timestamp>,
}

/// One message as a subscriber received it: (sequence, receive time, missed, server host time).
type Received = (u64, SystemTime, u64, Option<SystemTime>);

/// Subscribes `n` streams over `connections` TCP connections and records
/// what each receives until `until`.
pub(crate) async fn subscribe_all(
    url: &str,
    opts: &bellows_client::ConnectOptions,
    n: usize,
    connections: usize,
    until: Instant,
) -> Result<Vec<Vec<Received>>> {
    let mut channels = Vec::new();
    for _ in 0..connections.max(1) {
        channels.push(Client::connect_with(url, opts).await?.channel());
    }
    let mut tasks = Vec::new();
    for i in 0..n {
        let mut grpc = tonic::client::Grpc::new(channels[i % channels.len()].clone());
        let req = pb::StreamPoseRequest {
            joint: "joint0".into(),
            policy: pb::DeliveryPolicy::Queue as i32,
            queue_depth: 1024,
            ..Default::default()
        };
        grpc.ready().await.context("channel not ready")?;
        let codec = tonic_prost::ProstCodec::<pb::StreamPoseRequest, LightResponse>::default();
        let path = tonic::codegen::http::uri::PathAndQuery::from_static("/bellows.v1.JointService/StreamPose");
        let mut s = grpc.server_streaming(tonic::Request::new(req), path, codec).await?.into_inner();
        tasks.push(tokio::spawn(async move {
            let mut got = Vec::with_capacity(20_000);
            // One deadline for the whole stream (a timer per message would be
            // the client's own overhead): a stalled stream ends with it.
            let read = async {
                while Instant::now() < until {
                    let Ok(Some(m)) = s.message().await else { break };
                    let now = SystemTime::now();
                    if let Some(p) = m.pose {
                        let host =
                            p.host_time.and_then(|t| SystemTime::UNIX_EPOCH.checked_add(Duration::new(t.seconds as u64, t.nanos as u32)));
                        got.push((p.sequence, now, m.missed, host));
                    }
                }
            };
            let _ = tokio::time::timeout_at((until + Duration::from_secs(2)).into(), read).await;
            got
        }));
    }
    let mut out = Vec::new();
    for t in tasks {
        out.push(t.await?);
    }
    Ok(out)
}

/// Waits until the simulated joint has come to rest (its inductances
/// unchanged for 200 ms), at most `limit`, and returns the seconds waited.
///
/// Why: bellowsd's first commands inflate the joint, and while it moves the
/// simulator computes the coils' inductances anew for every sample, a fifth
/// of a core at 1 kHz; at rest they repeat and are memoised (3–4 %). That
/// load is the bench's, not the system's (a real joint is hardware), and on
/// two shared cores it would stand in bellowsd's way.
async fn wait_at_rest(mock: &MockDevice, limit: Duration) -> f64 {
    let t0 = Instant::now();
    let (mut last, mut unchanged) = (mock.snapshot().inductances_h, 0);
    while t0.elapsed() < limit && unchanged < 4 {
        tokio::time::sleep(Duration::from_millis(50)).await;
        let now = mock.snapshot().inductances_h;
        unchanged = if now == last { unchanged + 1 } else { 0 };
        last = now;
    }
    t0.elapsed().as_secs_f64()
}

/// The difference between a joint0 pose's sequence and its bridge sample number, from one raw sample.
async fn raw_offset(c: &Client) -> Result<i64> {
    let mut raw = c.joint_service().stream_raw(pb::StreamRawRequest { joint: "joint0".into(), decimation: 1 }).await?.into_inner();
    let m =
        tokio::time::timeout(Duration::from_secs(5), raw.message()).await.context("no raw sample in 5 s")??.context("raw stream ended")?;
    let seq = i64::try_from(m.sequence).context("a sequence beyond i64")?;
    Ok(seq - i64::from(m.bridge_sequence))
}

/// What `stream` measures.
pub(crate) struct StreamBench<'a> {
    pub(crate) subscribers: usize,
    pub(crate) rate: f64,
    pub(crate) seconds: f64,
    pub(crate) server_threads: u16,
    pub(crate) client_threads: usize,
    pub(crate) connections: usize,
    pub(crate) tls: bool,
    pub(crate) cpus: &'a [usize],
}

#[allow(clippy::too_many_lines, reason = "a bench's procedure, read top to bottom as docs/performance.md describes it")]
pub(crate) fn stream(b: &StreamBench<'_>, json_out: bool) -> Result<()> {
    let StreamBench { subscribers, rate, seconds, server_threads, client_threads, connections, tls, cpus } = *b;
    let valid = rate > 0.0 && rate <= 5000.0 && subscribers > 0 && seconds > 0.0;
    if !valid {
        bail!("--rate must be in (0, 5000], --subscribers ≥ 1, --seconds > 0");
    }
    let bellowsd =
        bellows_e2e::workspace_bin("bellowsd").context("bellowsd not found beside this binary: cargo build --release -p bellows-server")?;
    let me = std::env::current_exe()?;
    let dir = bellows_e2e::scratch_dir("bench");
    let (log_tx, log_rx) = std::sync::mpsc::sync_channel(1 << 20);
    let mock = MockDevice::spawn(MockOptions {
        link: Some(dir.join("bridge")),
        hardware: BridgeHardware { stress: true, ..Default::default() },
        sample_log: Some(log_tx),
        ..Default::default()
    })?;
    let written: Arc<Mutex<HashMap<u32, SystemTime>>> = Arc::default();
    {
        let written = Arc::clone(&written);
        std::thread::spawn(move || {
            for (seq, t) in log_rx {
                if let Ok(mut w) = written.lock() {
                    w.insert(seq, t);
                }
            }
        });
    }
    let (tls_files, opts, config, scheme) = tls_setup(&dir, tls)?;
    let (server, port) = spawn_bellowsd(&bellowsd, server_threads, &dir, mock.link_path(), config.as_deref(), "off")?;
    // One thread by default: with the streams on one connection it has no
    // wake-ups to hand to another thread. With a connection each, one
    // thread falls behind at many subscribers (docs/performance.md).
    let rt = if client_threads == 0 {
        tokio::runtime::Builder::new_current_thread().enable_all().build()?
    } else {
        tokio::runtime::Builder::new_multi_thread().worker_threads(client_threads).enable_all().build()?
    };
    let url = format!("{scheme}://127.0.0.1:{port}");
    let sim = &mock;
    let report = rt.block_on(async move {
        let c = connect_when_up(&url, &opts).await;
        configure_rate(&c, rate).await?;
        tokio::time::sleep(Duration::from_secs(1)).await;
        let settle_s = wait_at_rest(sim, Duration::from_secs(30)).await;
        // Pose sequence → bridge sample: the host numbers every sample of a
        // device connection, lost ones included, so the two differ by a
        // constant. One raw sample before and one after the measurement
        // give it (and show it did not change), so no 17th subscriber
        // streams while the CPU is read.
        let offset = raw_offset(&c).await?;
        let until = Instant::now() + Duration::from_secs_f64(seconds);
        let pid = server.0.id();
        let cpu0 = cpu_seconds(pid)?;
        let w0 = Instant::now();
        let results = subscribe_all(&url, &opts, subscribers, connections, until).await?;
        let wall = w0.elapsed().as_secs_f64();
        let cpu = cpu_seconds(pid)? - cpu0;
        let offset_after = raw_offset(&c).await?;
        if offset_after != offset {
            bail!("the device reconnected during the run (sequence offset {offset} became {offset_after}); run again");
        }
        let written = written.lock().map_err(|_| anyhow::anyhow!("poisoned"))?.clone();
        let l = latencies(&results, &written, offset);
        // The baseline, with the same client code, once bellowsd has gone
        // (so it does not share the cores with an idle pipeline; the mock's
        // thread goes on running, without a host to stream to).
        drop(server);
        let (bres, baseline_cpu) = baseline(&me, b, tls_files.as_ref(), scheme, &opts).await?;
        let latency_samples = l.client.len();
        let report = json!({
            "subscribers": subscribers,
            "server_threads": server_threads,
            "client_threads": client_threads,
            "connections": connections,
            "tls": tls,
            "cpus": cpus,
            "rate_hz": l.received as f64 / subscribers as f64 / wall,
            "dropped": l.dropped,
            "server_cpu_percent": cpu / wall * 100.0,
            "server_cpu_us_per_sample": cpu / (l.received as f64 / subscribers as f64) * 1e6,
            "baseline_server_cpu_percent": baseline_cpu,
            "latency_samples": latency_samples,
            "settle_s": settle_s,
        });
        anyhow::Ok(with_fields(
            report,
            [
                tail_fields("", l.client),
                tail_fields("baseline_", host_to_client(&bres)),
                tail_fields("sample_to_estimate_", l.to_estimate),
                tail_fields("estimate_to_client_", l.after_estimate),
            ],
        ))
    })?;
    drop(mock);
    let _ = std::fs::remove_dir_all(&dir);
    print_report(&report, json_out)
}

/// With `tls`, a certificate for "localhost" made for this run, for bellowsd
/// and the baseline alike: the files, the client's options, bellowsd's
/// `[tls]` configuration and the URL scheme.
#[allow(clippy::type_complexity)]
fn tls_setup(
    dir: &std::path::Path,
    tls: bool,
) -> Result<(Option<(std::path::PathBuf, std::path::PathBuf)>, bellows_client::ConnectOptions, Option<String>, &'static str)> {
    let tls_files = tls.then(|| (dir.join("cert.pem"), dir.join("key.pem")));
    let (opts, config, scheme) = if let Some((cert, key)) = &tls_files {
        let certified = rcgen::generate_simple_self_signed(vec!["localhost".to_string()])?;
        std::fs::write(cert, certified.cert.pem())?;
        std::fs::write(key, certified.signing_key.serialize_pem())?;
        // JSON's string escapes are TOML's.
        let toml_str = |p: &std::path::Path| serde_json::to_string(&p.to_string_lossy());
        let config = format!("[tls]\ncert = {}\nkey = {}\n", toml_str(cert)?, toml_str(key)?);
        let opts = bellows_client::ConnectOptions {
            tls_ca_pem: Some(certified.cert.pem().into_bytes()),
            tls_domain: Some("localhost".into()),
            ..Default::default()
        };
        (opts, Some(config), "https")
    } else {
        (bellows_client::ConnectOptions::default(), None, "http")
    };
    Ok((tls_files, opts, config, scheme))
}

/// Sets the chip's RCOUNT so that the stress bridge, which forces one set
/// per set period, streams at `rate`.
pub(crate) async fn configure_rate(c: &Client, rate: f64) -> Result<()> {
    // Stress mode converts at every poll; the link polls at twice the set rate.
    let mut cfg = c
        .joint_service()
        .get_device_config(pb::GetDeviceConfigRequest { joint: "joint0".into() })
        .await?
        .into_inner()
        .ldc_config
        .context("config")?;
    // The stress bridge forces one set per chip set period.
    let dwell = 1.0 / rate / 4.0;
    let rcount = ((dwell - 0.817e-6) * 40e6 - 4.0 - 16.0 * 16.0) / 16.0;
    for ch in &mut cfg.channels {
        ch.settlecount = 16;
        ch.rcount = rcount.clamp(16.0, 65535.0) as u32;
    }
    c.joint_service().set_device_config(pb::SetDeviceConfigRequest { joint: "joint0".into(), ldc_config: Some(cfg) }).await?;
    bellows_e2e::eventually(20, || {
        let mut c = c.clone();
        async move { c.get_pose("joint0").await.ok() }
    })
    .await;
    Ok(())
}

/// What the subscribers received, against when the mock wrote each sample.
struct Latencies {
    /// Mock write to client receipt, µs, every pose of every subscriber.
    client: Vec<f64>,
    /// Mock write to the pose's host time (the device path), once per pose.
    to_estimate: Vec<f64>,
    /// The pose's host time to client receipt (the fan-out), µs.
    after_estimate: Vec<f64>,
    /// Poses missing from a subscriber's sequence, or counted as missed.
    dropped: u64,
    /// Poses received in all.
    received: usize,
}

/// The latencies of `results`: `written` holds when the mock wrote each
/// bridge sample, and a pose's sequence minus `offset` is its bridge sample.
fn latencies(results: &[Vec<Received>], written: &HashMap<u32, SystemTime>, offset: i64) -> Latencies {
    // When the mock wrote the sample of pose `seq`.
    let written_at = |seq: u64| u32::try_from(i64::try_from(seq).ok()? - offset).ok().and_then(|b| written.get(&b).copied());
    // Microseconds from `a` to `b`, if `b` is not earlier.
    let us = |a: SystemTime, b: SystemTime| b.duration_since(a).ok().map(|d| d.as_secs_f64() * 1e6);
    let mut client = Vec::new();
    let mut dropped = 0u64;
    let mut received = 0usize;
    for sub in results {
        received += sub.len();
        for w in sub.windows(2) {
            dropped += w[1].0.saturating_sub(w[0].0 + 1);
        }
        for (seq, recv, missed, _) in sub {
            dropped += missed;
            if let Some(d) = written_at(*seq).and_then(|t| us(t, *recv)) {
                client.push(d);
            }
        }
    }
    let after_estimate = host_to_client(results);
    let to_estimate = results.first().into_iter().flatten().filter_map(|(seq, _, _, host)| us(written_at(*seq)?, (*host)?)).collect();
    Latencies { client, to_estimate, after_estimate, dropped, received }
}

/// From a pose's host time to its arrival, µs: after the estimate (fan-out,
/// gRPC) for bellowsd, the whole path for the baseline.
fn host_to_client(res: &[Vec<Received>]) -> Vec<f64> {
    res.iter().flatten().filter_map(|(_, recv, _, host)| recv.duration_since((*host)?).ok().map(|d| d.as_secs_f64() * 1e6)).collect()
}

/// The baseline server as its own process, measured with the same client
/// code for as long as bellowsd was: what its subscribers received, and its CPU, percent.
async fn baseline(
    me: &std::path::Path,
    b: &StreamBench<'_>,
    tls_files: Option<&(std::path::PathBuf, std::path::PathBuf)>,
    scheme: &str,
    opts: &bellows_client::ConnectOptions,
) -> Result<(Vec<Vec<Received>>, f64)> {
    let StreamBench { subscribers, rate, seconds, server_threads, connections, .. } = *b;
    // Started only now: its 1 kHz producer would otherwise run beside bellowsd.
    let mut baseline = Command::new(me);
    baseline.args(["baseline-server", "--listen", "127.0.0.1:0", "--rate", &rate.to_string(), "--threads", &server_threads.to_string()]);
    if let Some((cert, key)) = tls_files {
        baseline.arg("--tls-cert").arg(cert).arg("--tls-key").arg(key);
    }
    let mut baseline = Reaped(baseline.stdout(Stdio::piped()).spawn().context("starting the baseline server")?);
    let baseline_pid = baseline.0.id();
    // The baseline binds port 0 itself and says which it got: no port is
    // picked here and handed over, which another process could take first.
    let base_addr = {
        use std::io::BufRead;
        let out = baseline.0.stdout.take().context("the baseline's stdout")?;
        let mut line = String::new();
        std::io::BufReader::new(out).read_line(&mut line)?;
        line.trim().strip_prefix("listening ").context("the baseline said where it listens")?.to_string()
    };
    let burl = format!("{scheme}://{base_addr}");
    connect_when_up(&burl, opts).await;
    // As long as bellowsd's run, so that the tails are of as many samples.
    let buntil = Instant::now() + Duration::from_secs_f64(seconds);
    let bcpu0 = cpu_seconds(baseline_pid)?;
    let bw0 = Instant::now();
    let bres = subscribe_all(&burl, opts, subscribers, connections, buntil).await?;
    let baseline_cpu = (cpu_seconds(baseline_pid)? - bcpu0) / bw0.elapsed().as_secs_f64() * 100.0;
    Ok((bres, baseline_cpu))
}

/// The baseline: StreamPose forwarding one prebuilt pose per tick, stamped
/// with the send time in host_time, through a broadcast and per-subscriber
/// forwarders — the shape of a bare tonic fan-out, with no estimation.
#[allow(clippy::too_many_lines, reason = "a bench's procedure, read top to bottom as docs/performance.md describes it")]
pub(crate) fn baseline_server(
    listen: std::net::SocketAddr,
    rate: f64,
    threads: usize,
    tls: Option<(&std::path::Path, &std::path::Path)>,
) -> Result<()> {
    use bellows_proto::v1::joint_service_server::{JointService, JointServiceServer};
    use tokio::sync::broadcast;
    use tonic::{Request, Response, Status};

    #[derive(Clone)]
    struct Baseline(broadcast::Sender<pb::Pose>);

    #[tonic::async_trait]
    impl JointService for Baseline {
        async fn list_joints(&self, _: Request<pb::ListJointsRequest>) -> Result<Response<pb::ListJointsResponse>, Status> {
            Ok(Response::new(pb::ListJointsResponse { joints: vec![] }))
        }
        async fn get_joint(&self, _: Request<pb::GetJointRequest>) -> Result<Response<pb::GetJointResponse>, Status> {
            Err(Status::unimplemented("baseline"))
        }
        async fn get_pose(&self, _: Request<pb::GetPoseRequest>) -> Result<Response<pb::GetPoseResponse>, Status> {
            Err(Status::unimplemented("baseline"))
        }
        type StreamPoseStream = tokio_stream::wrappers::ReceiverStream<Result<pb::StreamPoseResponse, Status>>;
        async fn stream_pose(&self, _: Request<pb::StreamPoseRequest>) -> Result<Response<Self::StreamPoseStream>, Status> {
            let (tx, rx) = tokio::sync::mpsc::channel(256);
            let mut sub = self.0.subscribe();
            tokio::spawn(async move {
                while let Ok(p) = sub.recv().await {
                    if tx
                        .send(Ok(pb::StreamPoseResponse { event: Some(pb::stream_pose_response::Event::Pose(p)), missed: 0 }))
                        .await
                        .is_err()
                    {
                        return;
                    }
                }
            });
            Ok(Response::new(tokio_stream::wrappers::ReceiverStream::new(rx)))
        }
        type StreamRawStream = tokio_stream::wrappers::ReceiverStream<Result<pb::StreamRawResponse, Status>>;
        async fn stream_raw(&self, _: Request<pb::StreamRawRequest>) -> Result<Response<Self::StreamRawStream>, Status> {
            Err(Status::unimplemented("baseline"))
        }
        async fn get_device_config(&self, _: Request<pb::GetDeviceConfigRequest>) -> Result<Response<pb::GetDeviceConfigResponse>, Status> {
            Err(Status::unimplemented("baseline"))
        }
        async fn set_device_config(&self, _: Request<pb::SetDeviceConfigRequest>) -> Result<Response<pb::SetDeviceConfigResponse>, Status> {
            Err(Status::unimplemented("baseline"))
        }
        async fn reconnect_device(&self, _: Request<pb::ReconnectDeviceRequest>) -> Result<Response<pb::ReconnectDeviceResponse>, Status> {
            Err(Status::unimplemented("baseline"))
        }
        async fn calibrate_drive(&self, _: Request<pb::CalibrateDriveRequest>) -> Result<Response<pb::CalibrateDriveResponse>, Status> {
            Err(Status::unimplemented("baseline"))
        }
        async fn read_register(&self, _: Request<pb::ReadRegisterRequest>) -> Result<Response<pb::ReadRegisterResponse>, Status> {
            Err(Status::unimplemented("baseline"))
        }
        async fn write_register(&self, _: Request<pb::WriteRegisterRequest>) -> Result<Response<pb::WriteRegisterResponse>, Status> {
            Err(Status::unimplemented("baseline"))
        }
        async fn get_dac(&self, _: Request<pb::GetDacRequest>) -> Result<Response<pb::GetDacResponse>, Status> {
            Err(Status::unimplemented("baseline"))
        }
        async fn persist_dac_safe(&self, _: Request<pb::PersistDacSafeRequest>) -> Result<Response<pb::PersistDacSafeResponse>, Status> {
            Err(Status::unimplemented("baseline"))
        }
        async fn self_test(&self, _: Request<pb::SelfTestRequest>) -> Result<Response<pb::SelfTestResponse>, Status> {
            Err(Status::unimplemented("baseline"))
        }
    }

    let rt = if threads <= 1 {
        tokio::runtime::Builder::new_current_thread().enable_all().build()?
    } else {
        tokio::runtime::Builder::new_multi_thread().worker_threads(threads).enable_all().build()?
    };
    // Bound before anything else, and announced on stdout: port 0 is the
    // caller's way to have a free port without a race.
    let std_listener = std::net::TcpListener::bind(listen)?;
    std_listener.set_nonblocking(true)?;
    println!("listening {}", std_listener.local_addr()?);
    std::io::Write::flush(&mut std::io::stdout())?;
    rt.block_on(async move {
        let listener = tokio::net::TcpListener::from_std(std_listener)?;
        let (tx, _) = broadcast::channel(4096);
        // A pose of the real message's size (every field set), so the baseline moves the same bytes.
        let bend = Some(pb::Bend { u_rad: 0.1, v_rad: -0.2, theta_rad: 0.22, phi_rad: 0.4 });
        let v = Some(pb::Vector3 { x: 0.01, y: -0.02, z: 0.19 });
        let template = pb::Pose {
            epoch: 1,
            acquired_time: Some(bellows_server::convert::timestamp(SystemTime::now())),
            inductance_h: vec![1.2e-5; 4],
            proximal: bend,
            distal: bend,
            overall: bend,
            twist_rad: 0.001,
            orientation: Some(pb::Quaternion { x: 0.1, y: 0.1, z: 0.0, w: 0.99 }),
            tip_position_m: v,
            lateral_displacement_x_m: 0.01,
            lateral_displacement_y_m: -0.02,
            arm_tip_position_m: v,
            calibration: 0,
            quality: Some(pb::PoseQuality {
                ok: false,
                channel_flags: vec![pb::ChannelFlags::default(); 4],
                outside_calibrated_range: false,
                model_default_calibration: true,
                held: false,
                valid: true,
                invalid_reasons: Vec::new(),
            }),
            ..Default::default()
        };
        let ticker = tx.clone();
        tokio::spawn(async move {
            let mut iv = tokio::time::interval(Duration::from_secs_f64(1.0 / rate));
            let mut seq = 0;
            loop {
                iv.tick().await;
                seq += 1;
                let mut p = template.clone();
                p.sequence = seq;
                p.host_time = Some(bellows_server::convert::timestamp(SystemTime::now()));
                let _ = ticker.send(p);
            }
        });
        let mut server = tonic::transport::Server::builder().tcp_nodelay(true);
        if let Some((cert, key)) = tls {
            let identity = tonic::transport::Identity::from_pem(std::fs::read(cert)?, std::fs::read(key)?);
            server = server.tls_config(tonic::transport::ServerTlsConfig::new().identity(identity))?;
        }
        server
            .add_service(JointServiceServer::new(Baseline(tx)))
            .serve_with_incoming(tokio_stream::wrappers::TcpListenerStream::new(listener))
            .await?;
        anyhow::Ok(())
    })?;
    Ok(())
}
