//! `bellows-bench`: end-to-end figures of the whole system.
//!
//! `stream [--subscribers N] [--rate HZ] [--seconds S] [--connections C] [--tls] [--cpus LIST] --json`:
//! latency from the mock writing a sample's frame to its pty to a gRPC
//! client receiving that sample's pose, over N concurrent pose subscribers
//! (on one HTTP/2 connection by default; `--connections 0` gives each its
//! own). The mock runs in this process (it logs when each sample is
//! written); bellowsd runs as a separate process (its CPU is read from
//! /proc). A raw sample read before and after the measurement maps pose
//! sequence numbers to bridge sample numbers. The baseline is the same
//! client against a minimal tonic server that forwards a prebuilt pose at
//! the same rate without any work (`baseline-server`), measured after
//! bellowsd has stopped. With `--tls` both serve TLS with a certificate made
//! for the run, the baseline through tonic's own TLS.
//!
//! The floors under `stream`'s latency tail: `pty` (the pseudo-terminal
//! path alone) and `stall` (how long the machine keeps a thread that never
//! blocks off its CPU).

use std::collections::HashMap;
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant, SystemTime};

use anyhow::{Context, Result, bail};
use bellows_client::Client;
use bellows_device::mock::{BridgeHardware, MockDevice, MockOptions};
use bellows_proto::v1 as pb;
use clap::{Parser, Subcommand};
use serde_json::json;

#[derive(Debug, Parser)]
#[command(name = "bellows-bench", version)]
struct Args {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Debug, Subcommand)]
enum Cmd {
    /// Pose streaming latency through bellowsd, beside a bare tonic baseline.
    Stream {
        /// Concurrent pose subscribers.
        #[arg(long, default_value_t = 16)]
        subscribers: usize,
        #[command(flatten)]
        run: RateRun,
        /// bellowsd --threads.
        #[arg(long, default_value_t = 1)]
        server_threads: u16,
        /// Worker threads of the bench's own client runtime (0, the default:
        /// a single-threaded runtime, best with the streams on one
        /// connection; with a connection per subscriber, 2 keeps up better).
        #[arg(long, default_value_t = 0)]
        client_threads: usize,
        /// TCP connections the subscribers' streams share, round robin. 1
        /// (the default): all on one HTTP/2 connection, as the streams of one
        /// tonic `Channel` are; 0: one connection each, as separate client
        /// programs would have (each pose is then a socket write per
        /// subscriber).
        #[arg(long, default_value_t = 1)]
        connections: usize,
        /// Serve and connect over TLS, with a certificate made for the run
        /// (the baseline then uses tonic's own TLS).
        #[arg(long)]
        tls: bool,
        /// Run the whole measurement on these CPUs (comma-separated): the
        /// bench's mock and client, and the bellowsd and baseline it starts,
        /// inherit the affinity. Default: every CPU.
        #[arg(long, value_delimiter = ',')]
        cpus: Vec<usize>,
    },
    /// Run-log ingest through the server's writer, beside plain batched SQLite inserts, and ReadRun throughput.
    Ingest {
        /// Samples in the run that ReadRun reads back.
        #[arg(long, default_value_t = 600_000)]
        samples: u64,
        /// Print one JSON object.
        #[arg(long)]
        json: bool,
    },
    /// Run exports: a run built through the store's writer, exported through
    /// bellowsd's ReadRun as CSV, JSON lines and Parquet, beside ReadRun alone.
    Export {
        /// Samples in the run.
        #[arg(long, default_value_t = 600_000)]
        samples: u64,
        /// One JSON object instead of a table.
        #[arg(long)]
        json: bool,
    },
    /// Control loop timing through bellowsd: tick jitter, overruns, sample-to-command latency, with pose subscribers active.
    Control {
        /// Loop period, milliseconds (1 to 1000).
        #[arg(long, default_value_t = 15.0)]
        period_ms: f64,
        /// Pose subscribers streaming meanwhile.
        #[arg(long, default_value_t = 16)]
        subscribers: usize,
        /// Seconds to run the session.
        #[arg(long, default_value_t = 10.0)]
        seconds: f64,
        /// Print one JSON object.
        #[arg(long)]
        json: bool,
    },
    /// Calibration figures: fitting 200 000 samples, and activation latency under a live pose stream.
    Calib {
        /// Samples in the timed fit.
        #[arg(long, default_value_t = 200_000)]
        samples: usize,
        /// Activations to time.
        #[arg(long, default_value_t = 10)]
        activations: usize,
        /// Print one JSON object.
        #[arg(long)]
        json: bool,
    },
    /// The pseudo-terminal path alone: 32-byte writes to a pty master at a
    /// rate, read from the slave as bellowsd reads its port (tokio-serial on
    /// a single-threaded runtime), timed from write to read. The floor under
    /// `stream`'s `sample_to_estimate_*`.
    Pty {
        #[command(flatten)]
        run: RateRun,
    },
    /// The machine's own stalls: threads that never block, one per CPU by
    /// default, each timing the gaps in its own run. A gap is time the
    /// thread was kept off its CPU, by the kernel or, on a virtual machine,
    /// by the host. Run it with nothing else running: it is the floor under
    /// every latency tail the other benches report.
    Stall {
        /// Spinning threads (0: one per CPU).
        #[arg(long, default_value_t = 0)]
        threads: usize,
        /// Seconds to spin.
        #[arg(long, default_value_t = 10.0)]
        seconds: f64,
        /// Print one JSON object.
        #[arg(long)]
        json: bool,
    },
    /// A minimal tonic server forwarding a prebuilt pose at a rate (the baseline; used by `stream`).
    BaselineServer {
        /// Address to listen on.
        #[arg(long)]
        listen: std::net::SocketAddr,
        /// Rate, Hz.
        #[arg(long)]
        rate: f64,
        /// Runtime worker threads, as bellowsd's --threads (1: single-threaded).
        #[arg(long, default_value_t = 1)]
        threads: usize,
        /// Serve TLS with this certificate (PEM; with --tls-key).
        #[arg(long, requires = "tls_key")]
        tls_cert: Option<std::path::PathBuf>,
        /// The certificate's key (PEM).
        #[arg(long, requires = "tls_cert")]
        tls_key: Option<std::path::PathBuf>,
    },
}

/// What the benches that produce at a rate share.
#[derive(Debug, clap::Args)]
struct RateRun {
    /// Samples (stream) or writes (pty) per second.
    #[arg(long, default_value_t = 1000.0)]
    rate: f64,
    /// Seconds to measure.
    #[arg(long, default_value_t = 10.0)]
    seconds: f64,
    /// Print one JSON object.
    #[arg(long)]
    json: bool,
}

fn main() -> Result<()> {
    match Args::parse().cmd {
        Cmd::Stream { subscribers, run: RateRun { rate, seconds, json }, server_threads, client_threads, connections, tls, cpus } => {
            let connections = if connections == 0 { subscribers } else { connections.min(subscribers) };
            // Before any thread or child exists, so that all of them inherit it.
            pin_to(&cpus)?;
            stream(&StreamBench { subscribers, rate, seconds, server_threads, client_threads, connections, tls, cpus: &cpus }, json)
        }
        Cmd::BaselineServer { listen, rate, threads, tls_cert, tls_key } => {
            let tls = tls_cert.zip(tls_key);
            baseline_server(listen, rate, threads, tls.as_ref().map(|(c, k)| (c.as_path(), k.as_path())))
        }
        Cmd::Pty { run: RateRun { rate, seconds, json } } => pty(rate, seconds, json),
        Cmd::Stall { threads, seconds, json } => stall(threads, seconds, json),
        Cmd::Ingest { samples, json } => ingest(samples, json),
        Cmd::Export { samples, json } => export(samples, json),
        Cmd::Control { period_ms, subscribers, seconds, json } => control(period_ms, subscribers, seconds, json),
        Cmd::Calib { samples, activations, json } => calib(samples, activations, json),
    }
}

/// Restricts this thread, and so every thread and process it starts
/// later, to `cpus` (all of them if empty).
fn pin_to(cpus: &[usize]) -> Result<()> {
    if cpus.is_empty() {
        return Ok(());
    }
    let mut set = nix::sched::CpuSet::new();
    for &c in cpus {
        set.set(c).with_context(|| format!("CPU {c} is beyond the affinity mask"))?;
    }
    nix::sched::sched_setaffinity(nix::unistd::Pid::from_raw(0), &set).with_context(|| format!("pinning to CPUs {cpus:?}"))?;
    Ok(())
}

/// One JSON line with --json, pretty JSON otherwise.
fn print_report(report: &serde_json::Value, json_out: bool) -> Result<()> {
    if json_out {
        println!("{report}");
    } else {
        println!("{}", serde_json::to_string_pretty(report)?);
    }
    Ok(())
}

fn free_port() -> Result<u16> {
    Ok(std::net::TcpListener::bind("127.0.0.1:0")?.local_addr()?.port())
}

fn cpu_seconds(pid: u32) -> Result<f64> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat"))?;
    let after = stat.rsplit_once(')').context("malformed stat")?.1;
    let f: Vec<&str> = after.split_whitespace().collect();
    let u: f64 = f.get(11).context("utime")?.parse()?;
    let s: f64 = f.get(12).context("stime")?.parse()?;
    // USER_HZ is 100 on every mainstream Linux configuration.
    Ok((u + s) / 100.0)
}

struct Reaped(Child);
impl Drop for Reaped {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// bellowsd as its own process on a port of its choosing (its ready file
/// says which; returned beside it), on the mock at `device`, with its
/// database in `dir`, killed when dropped.
/// `config`, if given, is written to `dir` and passed as `--config`.
fn spawn_bellowsd(
    bellowsd: &std::path::Path,
    threads: u16,
    dir: &std::path::Path,
    device: &std::path::Path,
    config: Option<&str>,
) -> Result<(Reaped, u16)> {
    let ready = dir.join("ready.json");
    let _ = std::fs::remove_file(&ready);
    let mut cmd = Command::new(bellowsd);
    if let Some(toml) = config {
        let path = dir.join("bellowsd.toml");
        std::fs::write(&path, toml)?;
        cmd.arg("--config").arg(path);
    }
    let child = cmd
        .args(["--threads", &threads.to_string(), "--listen", "127.0.0.1:0", "--ready-file"])
        .arg(&ready)
        .arg("--db")
        .arg(dir.join("bench.db"))
        .arg("--device")
        .arg(device)
        .env("RUST_LOG", "warn")
        .stdout(Stdio::null())
        .spawn()
        .context("starting bellowsd")?;
    let child = Reaped(child);
    let deadline = Instant::now() + Duration::from_secs(30);
    loop {
        if let Ok(text) = std::fs::read_to_string(&ready) {
            let v: serde_json::Value = serde_json::from_str(&text)?;
            let addr: std::net::SocketAddr = v["grpc"].as_str().context("the ready file names no gRPC address")?.parse()?;
            return Ok((child, addr.port()));
        }
        anyhow::ensure!(Instant::now() < deadline, "bellowsd wrote no ready file in 30 s");
        std::thread::sleep(Duration::from_millis(20));
    }
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let i = ((sorted.len() as f64 - 1.0) * p).round() as usize;
    sorted[i.min(sorted.len() - 1)]
}

/// The median, p99 and p99.9 of `values` (µs), as the report fields
/// `{prefix}p50_us`, `{prefix}p99_us` and `{prefix}p999_us`.
fn tail_fields(prefix: &str, mut values: Vec<f64>) -> serde_json::Map<String, serde_json::Value> {
    values.sort_by(f64::total_cmp);
    [("p50", 0.5), ("p99", 0.99), ("p999", 0.999)]
        .into_iter()
        .map(|(name, p)| (format!("{prefix}{name}_us"), json!(percentile(&values, p))))
        .collect()
}

/// `report` (a JSON object) with `fields` added.
fn with_fields(
    mut report: serde_json::Value,
    fields: impl IntoIterator<Item = serde_json::Map<String, serde_json::Value>>,
) -> serde_json::Value {
    if let Some(o) = report.as_object_mut() {
        for f in fields {
            o.extend(f);
        }
    }
    report
}

/// A client of `url`, once the server there answers (bench servers take a moment to start).
async fn connect_when_up(url: &str, opts: &bellows_client::ConnectOptions) -> Client {
    bellows_e2e::eventually(20, || async move { Client::connect_with(url, opts).await.ok() }).await
}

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
async fn subscribe_all(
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
    let mut raw = c.raw().stream_raw(pb::StreamRawRequest { joint: "joint0".into(), decimation: 1 }).await?.into_inner();
    let m =
        tokio::time::timeout(Duration::from_secs(5), raw.message()).await.context("no raw sample in 5 s")??.context("raw stream ended")?;
    let seq = i64::try_from(m.sequence).context("a sequence beyond i64")?;
    Ok(seq - i64::from(m.bridge_sequence))
}

/// What `stream` measures.
struct StreamBench<'a> {
    subscribers: usize,
    rate: f64,
    seconds: f64,
    server_threads: u16,
    client_threads: usize,
    connections: usize,
    tls: bool,
    cpus: &'a [usize],
}

fn stream(b: &StreamBench<'_>, json_out: bool) -> Result<()> {
    let StreamBench { subscribers, rate, seconds, server_threads, client_threads, connections, tls, cpus } = *b;
    let valid = rate > 0.0 && rate <= 5000.0 && subscribers > 0 && seconds > 0.0;
    if !valid {
        bail!("--rate must be in (0, 5000], --subscribers ≥ 1, --seconds > 0");
    }
    let bellowsd =
        bellows_e2e::workspace_bin("bellowsd").context("bellowsd not found beside this binary: cargo build --release -p bellows-server")?;
    let me = std::env::current_exe()?;
    let dir = bellows_e2e::temp_dir("bench");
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
    // TLS: a certificate for "localhost", made for this run, for bellowsd and the baseline alike.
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
    let (server, port) = spawn_bellowsd(&bellowsd, server_threads, &dir, mock.link_path(), config.as_deref())?;
    // One thread by default: with the streams on one connection it has no
    // wake-ups to hand to another thread (measured at 64 subscribers: p99
    // 1.46-1.68 ms single-threaded, 1.73-1.78 ms with two workers). With a
    // connection each, one thread cannot keep up with 64 (p99 8.6 ms).
    let rt = if client_threads == 0 {
        tokio::runtime::Builder::new_current_thread().enable_all().build()?
    } else {
        tokio::runtime::Builder::new_multi_thread().worker_threads(client_threads).enable_all().build()?
    };
    let url = format!("{scheme}://127.0.0.1:{port}");
    let sim = &mock;
    let report = rt.block_on(async move {
        let c = connect_when_up(&url, &opts).await;
        // Stress mode converts at every poll; the link polls at twice the set rate.
        let mut cfg = c
            .raw()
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
        c.raw().set_device_config(pb::SetDeviceConfigRequest { joint: "joint0".into(), ldc_config: Some(cfg) }).await?;
        bellows_e2e::eventually(20, || {
            let mut c = c.clone();
            async move { c.get_pose("joint0").await.ok() }
        })
        .await;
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
        // Latencies.
        let written = written.lock().map_err(|_| anyhow::anyhow!("poisoned"))?.clone();
        // When the mock wrote the sample of pose `seq`.
        let written_at = |seq: u64| u32::try_from(i64::try_from(seq).ok()? - offset).ok().and_then(|b| written.get(&b).copied());
        // Microseconds from `a` to `b`, if `b` is not earlier.
        let us = |a: SystemTime, b: SystemTime| b.duration_since(a).ok().map(|d| d.as_secs_f64() * 1e6);
        let mut lat = Vec::new();
        let mut dropped = 0u64;
        let mut received = 0usize;
        for sub in &results {
            received += sub.len();
            for w in sub.windows(2) {
                dropped += w[1].0.saturating_sub(w[0].0 + 1);
            }
            for (seq, recv, missed, _) in sub {
                dropped += missed;
                if let Some(d) = written_at(*seq).and_then(|t| us(t, *recv)) {
                    lat.push(d);
                }
            }
        }
        // From a pose's host time to its arrival: after the estimate (fan-out, gRPC), and the baseline's whole path.
        let host_to_client =
            |res: &[Vec<Received>]| -> Vec<f64> { res.iter().flatten().filter_map(|(_, recv, _, host)| us((*host)?, *recv)).collect() };
        let after_estimate = host_to_client(&results);
        // And before it (device, link, pipeline): the mock's write to the pose's host time (once per pose).
        let to_estimate: Vec<f64> =
            results.first().into_iter().flatten().filter_map(|(seq, _, _, host)| us(written_at(*seq)?, (*host)?)).collect();
        // The baseline, with the same client code, once bellowsd has gone
        // (so it does not share the cores with an idle pipeline; the mock's
        // thread goes on running, without a host to stream to).
        drop(server);
        // Started only now: its 1 kHz producer would otherwise run beside bellowsd.
        let base_port = free_port()?;
        let mut baseline = Command::new(&me);
        baseline.args([
            "baseline-server",
            "--listen",
            &format!("127.0.0.1:{base_port}"),
            "--rate",
            &rate.to_string(),
            "--threads",
            &server_threads.to_string(),
        ]);
        if let Some((cert, key)) = &tls_files {
            baseline.arg("--tls-cert").arg(cert).arg("--tls-key").arg(key);
        }
        let baseline = Reaped(baseline.stdout(Stdio::null()).spawn().context("starting the baseline server")?);
        let baseline_pid = baseline.0.id();
        let burl = format!("{scheme}://127.0.0.1:{base_port}");
        connect_when_up(&burl, &opts).await;
        // As long as bellowsd's run, so that the tails are of as many samples.
        let buntil = Instant::now() + Duration::from_secs_f64(seconds);
        let bcpu0 = cpu_seconds(baseline_pid)?;
        let bw0 = Instant::now();
        let bres = subscribe_all(&burl, &opts, subscribers, connections, buntil).await?;
        let baseline_cpu = (cpu_seconds(baseline_pid)? - bcpu0) / bw0.elapsed().as_secs_f64() * 100.0;
        let latency_samples = lat.len();
        let report = json!({
            "subscribers": subscribers,
            "server_threads": server_threads,
            "client_threads": client_threads,
            "connections": connections,
            "tls": tls,
            "cpus": cpus,
            "rate_hz": received as f64 / subscribers as f64 / wall,
            "dropped": dropped,
            "server_cpu_percent": cpu / wall * 100.0,
            "server_cpu_us_per_sample": cpu / (received as f64 / subscribers as f64) * 1e6,
            "baseline_server_cpu_percent": baseline_cpu,
            "latency_samples": latency_samples,
            "settle_s": settle_s,
        });
        anyhow::Ok(with_fields(
            report,
            [
                tail_fields("", lat),
                tail_fields("baseline_", host_to_client(&bres)),
                tail_fields("sample_to_estimate_", to_estimate),
                tail_fields("estimate_to_client_", after_estimate),
            ],
        ))
    })?;
    drop(mock);
    let _ = std::fs::remove_dir_all(&dir);
    print_report(&report, json_out)
}

fn pty(rate: f64, seconds: f64, json_out: bool) -> Result<()> {
    use std::io::Write;
    use tokio::io::AsyncReadExt;
    if !(rate > 0.0 && rate <= 10_000.0 && seconds > 0.0 && seconds <= 3600.0) {
        bail!("--rate must be in (0, 10000] and --seconds in (0, 3600]");
    }
    let (mut master, slave) = serialport::TTYPort::pair().context("opening a pty")?;
    let path = serialport::SerialPort::name(&slave).context("the pty slave has no name")?;
    // The slave was opened exclusively; close it so it can be opened as a port.
    drop(slave);
    let n = (rate * seconds).round() as usize;
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build()?;
    let reader = std::thread::spawn(move || -> Result<Vec<f64>> {
        rt.block_on(async move {
            let mut port = tokio_serial::SerialStream::open(&tokio_serial::new(path, 921_600)).context("opening the slave")?;
            let (mut lat, mut pending, mut buf) = (Vec::with_capacity(n), Vec::new(), [0u8; 4096]);
            while lat.len() < n {
                let got = tokio::time::timeout(Duration::from_secs(2), port.read(&mut buf)).await.context("no bytes for 2 s")??;
                let now = SystemTime::now();
                pending.extend_from_slice(&buf[..got]);
                while pending.len() >= 32 {
                    let stamp: [u8; 16] = pending[..16].try_into().context("16 bytes")?;
                    pending.drain(..32);
                    let sent = SystemTime::UNIX_EPOCH + Duration::from_nanos(u128::from_le_bytes(stamp) as u64);
                    lat.push(now.duration_since(sent).map(|d| d.as_secs_f64() * 1e6).unwrap_or(0.0));
                }
            }
            Ok(lat)
        })
    });
    // Let the reader open the port before the first write.
    std::thread::sleep(Duration::from_millis(200));
    let start = Instant::now();
    for i in 0..n {
        let due = start + Duration::from_secs_f64(i as f64 / rate);
        if let Some(wait) = due.checked_duration_since(Instant::now()) {
            std::thread::sleep(wait);
        }
        let mut frame = [0u8; 32];
        let now = SystemTime::now().duration_since(SystemTime::UNIX_EPOCH)?.as_nanos();
        frame[..16].copy_from_slice(&now.to_le_bytes());
        master.write_all(&frame).context("writing the pty")?;
    }
    let lat = reader.join().map_err(|_| anyhow::anyhow!("the reader panicked"))??;
    let max_us = lat.iter().copied().max_by(f64::total_cmp).unwrap_or(f64::NAN);
    let report = json!({ "rate_hz": rate, "writes": n, "max_us": max_us });
    print_report(&with_fields(report, [tail_fields("", lat)]), json_out)
}

fn stall(threads: usize, seconds: f64, json_out: bool) -> Result<()> {
    if !(seconds > 0.0 && seconds <= 3600.0) {
        bail!("--seconds must be in (0, 3600]");
    }
    let threads = if threads == 0 { std::thread::available_parallelism().map_or(1, usize::from) } else { threads };
    let run = Duration::from_secs_f64(seconds);
    // Gaps of 50 µs or more are kept: shorter ones are interrupts and the
    // clock read itself, and are counted only in the total.
    let spin = move || {
        let start = Instant::now();
        let (mut last, mut gaps) = (start, Vec::new());
        loop {
            let now = Instant::now();
            let gap = now - last;
            if gap >= Duration::from_micros(50) {
                gaps.push(gap.as_secs_f64() * 1e6);
            }
            last = now;
            if now - start >= run {
                return gaps;
            }
        }
    };
    let handles: Vec<_> = (0..threads).map(|_| std::thread::spawn(spin)).collect();
    let mut gaps = Vec::new();
    for h in handles {
        gaps.extend(h.join().map_err(|_| anyhow::anyhow!("a spinning thread panicked"))?);
    }
    gaps.sort_by(f64::total_cmp);
    let over = |us: f64| gaps.iter().filter(|&&g| g > us).count();
    let thread_seconds = threads as f64 * seconds;
    let report = json!({
        "threads": threads,
        "seconds": seconds,
        "gaps_over_100us_per_s": over(100.0) as f64 / thread_seconds,
        "gaps_over_1ms_per_s": over(1000.0) as f64 / thread_seconds,
        "gaps_over_1ms": over(1000.0),
        "gaps_over_2ms": over(2000.0),
        "gaps_over_5ms": over(5000.0),
        "max_gap_us": gaps.last().copied().unwrap_or(0.0),
        "stalled_percent": gaps.iter().sum::<f64>() / 1e6 / thread_seconds * 100.0,
    });
    print_report(&report, json_out)
}

/// Times the paper's calibration fit (two-variable, degree 4, both halves)
/// on `n` synthetic samples, median of five; then, on an in-process server
/// with the simulated joint, the time from calling ActivateCalibration to
/// the first pose estimated under the new version, over `activations` swaps.
fn calib(n: usize, activations: usize, json_out: bool) -> Result<()> {
    use bellows_model::document::{CalibrationDocument, Provenance, Statistics};
    use bellows_model::estimator::JointCalibration;
    use bellows_model::experiment::calibrate::{CalibrationSample, PolynomialKind, fit_calibration};
    use bellows_model::geometry::JointGeometry;
    use bellows_model::kinematics::{Bend, bend_rotation};
    if n < 1000 || activations == 0 {
        bail!("--samples must be at least 1000 and --activations at least 1");
    }
    // Synthetic samples: inductances spread over the sensor's range, the IMU a smooth function of them.
    let mut rng = bellows_model::sim::rng::SimRng::new(42);
    let samples: Vec<CalibrationSample> = (0..n)
        .map(|_| {
            let l: [f64; 4] = std::array::from_fn(|_| rng.uniform_in(10e-6, 16e-6));
            let u = 0.8 * (l[1] - 13e-6) / 3e-6 + 0.05 * ((l[0] - 13e-6) / 3e-6).powi(2);
            let v = 0.8 * (l[0] - 13e-6) / 3e-6 - 0.05 * ((l[1] - 13e-6) / 3e-6).powi(2);
            CalibrationSample { inductance_h: [l[0], l[1], l[0] * 0.98, l[1] * 1.01], imu: bend_rotation(Bend { u_rad: u, v_rad: v }) }
        })
        .collect();
    let mut times = Vec::new();
    for _ in 0..5 {
        let t = Instant::now();
        fit_calibration(&samples, PolynomialKind::TwoVariable { degree: 4 })?;
        times.push(t.elapsed().as_secs_f64() * 1e3);
    }
    times.sort_by(f64::total_cmp);
    let fit_ms = times[2];

    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build()?;
    let (activation_ms, activation_max_ms) = rt.block_on(async {
        let server = bellows_e2e::spawn_server(bellows_server::config::Config::default_mock()).await;
        let mut c = bellows_e2e::connect_streaming(&server.url(), "joint0").await;
        let g = JointGeometry::default();
        let (cal, _) = JointCalibration::from_model(&g)?;
        let mut cals = c.calibrations();
        // Two versions to swap between; identical documents would be one version.
        for k in 0..2 {
            let doc = CalibrationDocument::new(
                &cal,
                &g,
                [104e-12; 4],
                Provenance { method: format!("bench {k}"), ..Default::default() },
                Statistics::default(),
            );
            let json = serde_json::to_string(&doc)?;
            cals.upload_calibration(pb::UploadCalibrationRequest { joint: "joint0".into(), document_json: json }).await?;
        }
        let mut s = c.stream_pose("joint0", bellows_client::StreamOptions::default(), None).await?;
        let mut lat = Vec::new();
        for k in 0..activations {
            let version = 1 + (k % 2) as u32;
            let t = Instant::now();
            cals.activate_calibration(pb::ActivateCalibrationRequest { joint: "joint0".into(), version, force: false }).await?;
            loop {
                let m = tokio::time::timeout(Duration::from_secs(5), s.message()).await??.context("stream ended")?;
                if let Some(pb::stream_pose_response::Event::Pose(p)) = m.event
                    && p.calibration_version == version.to_string()
                {
                    lat.push(t.elapsed().as_secs_f64() * 1e3);
                    break;
                }
            }
        }
        server.stop().await?;
        lat.sort_by(f64::total_cmp);
        anyhow::Ok((percentile(&lat, 0.5), lat.last().copied().unwrap_or(f64::NAN)))
    })?;
    print_report(
        &json!({
            "fit_200k_ms": fit_ms,
            "fit_samples": n,
            "activation_ms": activation_ms,
            "activation_max_ms": activation_max_ms,
            "activations": activations,
        }),
        json_out,
    )
}

/// Runs one control session on bellowsd (a separate process, the mock in
/// this one) while `subscribers` pose streams are drained, and reports the
/// session's own timing: the server measures each tick's lateness against its
/// schedule and the time from the estimate's sample arriving to its regulator
/// command being written to the serial port.
fn control(period_ms: f64, subscribers: usize, seconds: f64, json_out: bool) -> Result<()> {
    if !(1.0..=1000.0).contains(&period_ms) || seconds <= 0.0 {
        bail!("--period-ms must be 1 to 1000 and --seconds positive");
    }
    let bellowsd =
        bellows_e2e::workspace_bin("bellowsd").context("bellowsd not found beside this binary: cargo build --release -p bellows-server")?;
    let dir = bellows_e2e::temp_dir("bench-control");
    let mock = MockDevice::spawn(MockOptions { link: Some(dir.join("bridge")), imu_link: Some(dir.join("imu")), ..Default::default() })?;
    let (server, port) = spawn_bellowsd(&bellowsd, 1, &dir, mock.link_path(), None)?;
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build()?;
    let url = format!("http://127.0.0.1:{port}");
    let report = rt.block_on(async {
        let c = bellows_e2e::connect_streaming(&url, "joint0").await;
        let mut cfg = c.controller_config("joint0").await?;
        let period = Duration::from_secs_f64(period_ms / 1e3);
        cfg.loop_period =
            Some(prost_types::Duration { seconds: 0, nanos: period.subsec_nanos() as i32 + period.as_secs() as i32 * 1_000_000_000 });
        c.set_controller_config("joint0", cfg).await?;
        let until = Instant::now() + Duration::from_secs_f64(seconds + 1.0);
        let subs = tokio::spawn({
            let url = url.clone();
            async move { subscribe_all(&url, &bellows_client::ConnectOptions::default(), subscribers, subscribers, until).await }
        });
        tokio::time::sleep(Duration::from_millis(500)).await;
        let mut s = c.open_control("joint0", pb::FeedbackSource::Inductance, Some((0.0, 0.2)), "bench control").await?;
        let end = Instant::now() + Duration::from_secs_f64(seconds);
        let mut beat = tokio::time::interval(Duration::from_millis(50));
        let mut client_ticks = 0u64;
        loop {
            tokio::select! {
                _ = beat.tick() => {
                    if Instant::now() >= end {
                        s.finish().await?;
                        break;
                    }
                    s.heartbeat().await?;
                }
                ev = s.next() => match ev? {
                    Some(pb::control_response::Event::Tick(_)) => client_ticks += 1,
                    Some(pb::control_response::Event::Ended(e)) => bail!("session ended early: {:?} {}", e.reason(), e.detail),
                    _ => {}
                },
            }
        }
        let timing = loop {
            match s.next().await? {
                Some(pb::control_response::Event::Ended(e)) => break e.timing.context("no timing")?,
                Some(_) => client_ticks += 1,
                None => bail!("stream ended without `ended`"),
            }
        };
        let results = subs.await??;
        let dropped: u64 = results.iter().flat_map(|s| s.iter().map(|r| r.2)).sum();
        anyhow::Ok(json!({
            "period_ms": period_ms,
            "jitter_p50_us": timing.jitter_p50_us,
            "jitter_p99_us": timing.jitter_p99_us,
            "overruns": timing.overruns,
            "sample_to_command_p50_us": timing.sample_to_command_p50_us,
            "sample_to_command_p99_us": timing.sample_to_command_p99_us,
            "ticks": timing.ticks,
            "ticks_received": client_ticks,
            "ticks_dropped": timing.ticks_dropped,
            "commands_coalesced": timing.commands_coalesced,
            "subscribers": subscribers,
            "subscriber_poses": results.iter().map(Vec::len).sum::<usize>(),
            "subscriber_missed": dropped,
        }))
    })?;
    drop(server);
    drop(mock);
    let _ = std::fs::remove_dir_all(&dir);
    print_report(&report, json_out)
}

/// The baseline: StreamPose forwarding one prebuilt pose per tick, stamped
/// with the send time in host_time, through a broadcast and per-subscriber
/// forwarders — the shape of a bare tonic fan-out, with no estimation.
fn baseline_server(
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
    }

    let rt = if threads <= 1 {
        tokio::runtime::Builder::new_current_thread().enable_all().build()?
    } else {
        tokio::runtime::Builder::new_multi_thread().worker_threads(threads).enable_all().build()?
    };
    rt.block_on(async move {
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
            calibration_version: "model-default".into(),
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
        server.add_service(JointServiceServer::new(Baseline(tx))).serve(listen).await?;
        anyhow::Ok(())
    })?;
    Ok(())
}

fn sample(seq: u64) -> bellows_server::store::record::SampleRecord {
    bellows_server::store::record::SampleRecord {
        sequence: seq,
        acquired_us: 1_800_000_000_000_000 + seq as i64 * 1000,
        status: 0x004F,
        raw: [0x0209_2C4C + seq as u32; 4],
        quality: [0; 4],
        inductance_h: [1.24e-5, 1.27e-5, 1.20e-5, 1.23e-5],
        bends_rad: [-0.24, 0.17, 0.15, -0.07],
        setpoint_rad: [f64::NAN; 2],
        pressures_pa: [f64::NAN; 4],
        imu: [f64::NAN; 4],
        frequency_hz: [4.42e6, 4.37e6, 4.50e6, 4.44e6],
        pressures_ack_pa: [f64::NAN; 4],
        calibration_version: 0,
        pose_flags: bellows_server::store::record::pose_flags::VALID | bellows_server::store::record::pose_flags::ESTIMATED,
    }
}

/// Feeds the writer at `rate` samples/s for `seconds`; returns (committed per second, lost).
async fn feed(store: &bellows_server::store::Store, rate: f64, seconds: f64) -> Result<(f64, i64)> {
    use bellows_server::store::writer::Writer;
    let run = store.start_run("bench", "ingest", "", "bench", "v", "{}").await?;
    let (w, _) = Writer::spawn(store.clone());
    let per_ms = (rate / 1000.0).ceil() as u64;
    let start = Instant::now();
    let mut seq = 0u64;
    let mut iv = tokio::time::interval(Duration::from_millis(1));
    while start.elapsed().as_secs_f64() < seconds {
        iv.tick().await;
        let due = (start.elapsed().as_secs_f64() * rate) as u64;
        while seq < due.min(seq + per_ms * 20) {
            seq += 1;
            w.sample(run, sample(seq), 0);
        }
    }
    w.flush().await?;
    let wall = start.elapsed().as_secs_f64();
    let r = store.get_run(run).await?;
    store.end_run(run, bellows_server::store::RunState::Completed).await?;
    Ok((r.sample_count as f64 / wall, r.writer_lost))
}

/// The run service of a bellowsd (simulated joint) serving the database `db`
/// on a port-0 listener, with what stops it.
async fn serve_database(
    db: &std::path::Path,
) -> Result<(
    pb::run_service_client::RunServiceClient<
        tonic::service::interceptor::InterceptedService<tonic::transport::Channel, bellows_client::TokenInterceptor>,
    >,
    tokio_util::sync::CancellationToken,
    tokio::task::JoinHandle<Result<(), bellows_server::error::ServerError>>,
)> {
    let mut cfg = bellows_server::config::Config::default_mock();
    cfg.db = db.to_path_buf();
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await?;
    let addr = listener.local_addr()?;
    cfg.listen = addr;
    let shutdown = tokio_util::sync::CancellationToken::new();
    let server = tokio::spawn(bellows_server::run(listener, cfg, shutdown.clone()));
    let c = connect_when_up(&format!("http://{addr}"), &Default::default()).await;
    Ok((pb::run_service_client::RunServiceClient::with_interceptor(c.channel(), c.interceptor()), shutdown, server))
}

fn export(samples: u64, json_out: bool) -> Result<()> {
    use bellows_client::export::{Exporter, Format};
    use bellows_server::store::Store;
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build()?;
    let dir = bellows_e2e::temp_dir("export-bench");
    let report = rt.block_on(async {
        let db = dir.join("export.db");
        let store = Store::open(&db).await?;
        // 100 000 samples/s: well inside what the writer sustains without loss on 2 cores.
        let (_, lost) = feed(&store, 100_000f64.min(samples as f64), (samples as f64 / 100_000.0).max(1.0)).await?;
        anyhow::ensure!(lost == 0, "the writer lost {lost} samples while building the run");
        let run: i64 = sqlx::query_scalar("SELECT MAX(run_id) FROM runs").fetch_one(store.pool()).await?;
        let stored = store.get_run(run).await?.sample_count as u64;
        store.close().await;
        let (mut runs, shutdown, server) = serve_database(&db).await?;
        let mut rates = serde_json::Map::new();
        let mut sizes = serde_json::Map::new();
        for (name, format) in
            [("read_only", None), ("csv", Some(Format::Csv)), ("parquet", Some(Format::Parquet)), ("jsonl", Some(Format::Jsonl))]
        {
            let path = dir.join(format!("run.{name}"));
            let t0 = Instant::now();
            let mut s = runs.read_run(pb::ReadRunRequest { run_id: run, ..Default::default() }).await?.into_inner();
            let mut n = 0u64;
            let mut e = match format {
                Some(f) => Some(Exporter::new(f, std::io::BufWriter::with_capacity(1 << 20, std::fs::File::create(&path)?))?),
                None => None,
            };
            while let Some(batch) = s.message().await? {
                n += batch.samples.len() as u64;
                if let Some(e) = e.as_mut() {
                    for x in &batch.samples {
                        e.push(x)?;
                    }
                }
            }
            if let Some(e) = e {
                e.finish()?;
                sizes.insert(format!("{name}_bytes_per_sample"), json!(std::fs::metadata(&path)?.len() as f64 / n as f64));
            }
            anyhow::ensure!(n == stored, "{name}: {n} of {stored} samples");
            rates.insert(format!("{name}_samples_per_s"), json!(n as f64 / t0.elapsed().as_secs_f64()));
        }
        shutdown.cancel();
        let _ = server.await;
        let mut out = serde_json::Map::new();
        out.insert("samples".into(), json!(stored));
        out.extend(rates);
        out.extend(sizes);
        anyhow::Ok(serde_json::Value::Object(out))
    })?;
    let _ = std::fs::remove_dir_all(&dir);
    print_report(&report, json_out)
}

fn ingest(samples: u64, json_out: bool) -> Result<()> {
    use bellows_server::store::Store;
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build()?;
    let dir = bellows_e2e::temp_dir("ingest");
    let report = rt.block_on(async {
        // 1. The highest rate the writer sustains with zero loss (doubling until it loses).
        let store = Store::open(&dir.join("writer.db")).await?;
        let mut best = (0.0, 0i64);
        let mut rate = 20_000.0;
        while rate <= 1_280_000.0 {
            let (achieved, lost) = feed(&store, rate, 2.0).await?;
            if lost > 0 || achieved < rate * 0.95 {
                break;
            }
            best = (achieved, lost);
            rate *= 2.0;
        }
        // 2. The same rows as plain batched inserts: blocks of 256 in transactions of 100 blocks.
        let base = Store::open(&dir.join("baseline.db")).await?;
        let run = base.start_run("bench", "baseline", "", "bench", "v", "{}").await?;
        let n = 400_000u64;
        let t0 = Instant::now();
        let mut seq = 0;
        while seq < n {
            let mut tx = base.pool().begin().await?;
            for _ in 0..100 {
                let mut data = Vec::with_capacity(256 * bellows_server::store::record::LEN);
                let first = seq + 1;
                for _ in 0..256 {
                    seq += 1;
                    sample(seq).encode(&mut data);
                }
                sqlx::query("INSERT INTO sample_blocks (run_id, first_sequence, last_sequence, t_first_us, t_last_us, sample_count, format, data) VALUES (?, ?, ?, ?, ?, 256, 2, ?)")
                    .bind(run)
                    .bind(first as i64)
                    .bind(seq as i64)
                    .bind(sample(first).acquired_us)
                    .bind(sample(seq).acquired_us)
                    .bind(data)
                    .execute(&mut *tx)
                    .await?;
            }
            tx.commit().await?;
        }
        let baseline = seq as f64 / t0.elapsed().as_secs_f64();
        // 3. A run of `samples` read back through bellowsd's ReadRun over gRPC.
        let db = dir.join("read.db");
        let rstore = Store::open(&db).await?;
        let (_, lost) = feed(&rstore, (samples as f64 / 2.0).max(1000.0), 2.0).await?;
        anyhow::ensure!(lost == 0, "the writer lost {lost} samples while building the read test");
        let read_run: i64 = sqlx::query_scalar("SELECT MAX(run_id) FROM runs").fetch_one(rstore.pool()).await?;
        let stored: i64 = rstore.get_run(read_run).await?.sample_count;
        sqlx::query("PRAGMA wal_checkpoint(TRUNCATE)").execute(rstore.pool()).await?;
        let bytes = std::fs::metadata(&db)?.len() as f64;
        drop(rstore);
        let (mut runs, shutdown, server) = serve_database(&db).await?;
        let t0 = Instant::now();
        let mut s = runs.read_run(pb::ReadRunRequest { run_id: read_run, ..Default::default() }).await?.into_inner();
        let mut read = 0u64;
        while let Some(batch) = s.message().await? {
            read += batch.samples.len() as u64;
        }
        let read_rate = read as f64 / t0.elapsed().as_secs_f64();
        // GetRun of that run, twice: its summaries (IMU and tracking errors) cover every sample.
        let mut get_ms = Vec::new();
        for _ in 0..2 {
            let t = Instant::now();
            runs.get_run(pb::GetRunRequest { run_id: read_run }).await?;
            get_ms.push(t.elapsed().as_secs_f64() * 1e3);
        }
        shutdown.cancel();
        let _ = server.await;
        anyhow::ensure!(read as i64 == stored, "ReadRun returned {read} of {stored} samples");
        anyhow::Ok(json!({
            "samples_per_s": best.0,
            "lost": best.1,
            "baseline_samples_per_s": baseline,
            "read_samples_per_s": read_rate,
            "read_samples": read,
            "get_run_first_ms": get_ms[0],
            "get_run_again_ms": get_ms[1],
            "bytes_per_sample": bytes / stored as f64,
        }))
    })?;
    let _ = std::fs::remove_dir_all(&dir);
    print_report(&report, json_out)
}
