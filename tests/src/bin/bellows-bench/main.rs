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
//! `viewer`: bellowsd's CPU with one Foxglove viewer and without, and the
//! cost per message the viewer receives.
//!
//! `python`: the Python client reading a run into a DataFrame, beside Rust's
//! ReadRun of it, and following the pose stream with its CPU measured.
//!
//! `heavy`: a fit, an export and a re-estimate of long runs during a
//! control hold, beside the same hold alone.
//!
//! The floors under `stream`'s latency tail: `pty` (the pseudo-terminal
//! path alone) and `stall` (how long the machine keeps a thread that never
//! blocks off its CPU).

use std::collections::HashMap;
use std::process::{Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant, SystemTime};

use anyhow::{Context, Result, bail};
use bellows_client::Client;
use bellows_device::mock::{BridgeHardware, MockDevice, MockOptions};
use bellows_proto::v1 as pb;
use clap::{Parser, Subcommand};
use serde_json::json;

mod calib;
mod control;
mod heavy;
mod machine;
mod python;
mod store;
mod stream;
mod viewer;

use calib::calib;
use control::control;
use heavy::heavy;
use machine::{pty, stall};
use python::python;
use store::{export, ingest};
use stream::{StreamBench, baseline_server, stream};
use viewer::viewer;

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
    /// bellowsd's ReadRun as CSV, JSON lines and Parquet, beside ReadRun
    /// alone, and as MCAP through ExportRun.
    Export {
        /// Samples in the run.
        #[arg(long, default_value_t = 600_000)]
        samples: u64,
        /// One JSON object instead of a table.
        #[arg(long)]
        json: bool,
    },
    /// What one Foxglove viewer costs bellowsd: its CPU without a viewer and
    /// with one subscribed to every channel, in alternating windows, against
    /// a simulated joint in this process.
    Viewer {
        /// Seconds per window.
        #[arg(long, default_value_t = 5.0)]
        seconds: f64,
        /// Windows of each kind.
        #[arg(long, default_value_t = 3)]
        rounds: usize,
        /// The view's scene and transform rate (`foxglove_scene_hz`); a
        /// joint's messages go out once a scene period, so this sets the
        /// writes a second too.
        #[arg(long, default_value_t = 60.0)]
        scene_hz: f64,
        /// Run the whole measurement on these CPUs (comma-separated), as
        /// `stream --cpus` does. On one CPU, the viewer's wake-ups need no
        /// interrupt between CPUs, and the figures spread far less over runs
        /// on a VM. Default: every CPU.
        #[arg(long, value_delimiter = ',')]
        cpus: Vec<usize>,
        /// The viewer subscribes only to these of each joint's channels
        /// (comma-separated: tf, scene, pose, raw, control, imu), to see
        /// what each costs. `--topics tf` is a write a scene period and
        /// little else, which is the floor a viewer at that rate costs.
        /// Default: every channel, as a Foxglove layout subscribes.
        #[arg(long, value_delimiter = ',')]
        topics: Vec<String>,
        /// One JSON object instead of a table.
        #[arg(long)]
        json: bool,
    },
    /// The Python client (clients/python): a run of `--samples` read into a
    /// DataFrame, beside Rust's ReadRun of it and a row-by-row decode, and
    /// the pose stream followed at `--rate` with the client's CPU measured.
    Python {
        /// Samples in the run.
        #[arg(long, default_value_t = 600_000)]
        samples: u64,
        /// The simulated joint's sample rate, Hz.
        #[arg(long, default_value_t = 1000.0)]
        rate: f64,
        /// Seconds of pose stream measured.
        #[arg(long, default_value_t = 10.0)]
        stream_s: f64,
        /// Reads of the run (each timed).
        #[arg(long, default_value_t = 3)]
        rounds: usize,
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
    /// Heavy calls during a control hold: a fit, an MCAP export and a
    /// re-estimate of long runs (written through the store's writer), with
    /// the hold's stale ticks, the watchdog's trips and the tick jitter,
    /// beside the same hold alone.
    Heavy {
        /// Samples in the fit's training run (its holdout run has a tenth as many).
        #[arg(long, default_value_t = 300_000)]
        fit_samples: usize,
        /// Samples in the run exported and re-estimated.
        #[arg(long, default_value_t = 600_000)]
        export_samples: usize,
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
        Cmd::Viewer { seconds, rounds, scene_hz, cpus, topics, json } => {
            pin_to(&cpus)?;
            viewer(seconds, rounds, scene_hz, &cpus, &topics, json)
        }
        Cmd::Python { samples, rate, stream_s, rounds, json } => python(samples, rate, stream_s, rounds, json),
        Cmd::Control { period_ms, subscribers, seconds, json } => control(period_ms, subscribers, seconds, json),
        Cmd::Calib { samples, activations, json } => calib(samples, activations, json),
        Cmd::Heavy { fit_samples, export_samples, json } => tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .enable_all()
            .build()?
            .block_on(heavy(fit_samples, export_samples, json)),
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

fn cpu_seconds(pid: u32) -> Result<f64> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat"))?;
    let after = stat.rsplit_once(')').context("malformed stat")?.1;
    let f: Vec<&str> = after.split_whitespace().collect();
    let u: f64 = f.get(11).context("utime")?.parse()?;
    let s: f64 = f.get(12).context("stime")?.parse()?;
    // USER_HZ is 100 on every mainstream Linux configuration.
    Ok((u + s) / 100.0)
}

/// A process's CPU time to the nanosecond: the sum over its threads of
/// the time the scheduler ran them (`/proc/PID/task/TID/schedstat`), with
/// the threads it was summed over. /proc/PID/stat counts in ticks of 10 ms,
/// a tenth of what a 2 % process spends in a 5 s window; this is exact, but
/// loses a thread that exits, so a caller compares the threads at both ends.
fn thread_cpu(pid: u32) -> Result<(f64, Vec<u32>)> {
    let (mut ns, mut tids) = (0u64, Vec::new());
    for e in std::fs::read_dir(format!("/proc/{pid}/task"))? {
        let e = e?;
        let Some(tid) = e.file_name().to_str().and_then(|t| t.parse::<u32>().ok()) else { continue };
        // A thread may exit between the listing and the read: then it is not counted.
        let Ok(stat) = std::fs::read_to_string(e.path().join("schedstat")) else { continue };
        ns += stat.split_whitespace().next().context("malformed schedstat")?.parse::<u64>()?;
        tids.push(tid);
    }
    tids.sort_unstable();
    Ok((ns as f64 * 1e-9, tids))
}

use bellows_e2e::Killed as Reaped;

/// bellowsd as its own process on a port of its choosing (its ready file
/// says which; returned beside it), on the mock at `device`, with its
/// database in `dir`, killed when dropped.
/// `config`, if given, is written to `dir` and passed as `--config`;
/// `foxglove` is the live view's `--foxglove` ("off", or "127.0.0.1:0").
fn spawn_bellowsd(
    bellowsd: &std::path::Path,
    threads: u16,
    dir: &std::path::Path,
    device: &std::path::Path,
    config: Option<&str>,
    foxglove: &str,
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
        .args(["--threads", &threads.to_string(), "--listen", "127.0.0.1:0", "--foxglove", foxglove, "--ready-file"])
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
    let addr = bellows_e2e::ready_grpc(&ready, Duration::from_secs(30)).map_err(anyhow::Error::msg)?;
    Ok((child, addr.port()))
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
