//! `bellowsd`: serves pose estimates of bellows joints over gRPC.
//!
//! With no arguments it serves one simulated joint, `joint0`, on
//! 127.0.0.1:50051 (the mock bridge runs in-process behind a pseudo-terminal,
//! so the real serial path is exercised).

use std::path::PathBuf;

use anyhow::{Context, Result};
use bellows_server::config::{Config, Flags, FoxgloveListen};
use clap::Parser;
use tokio_util::sync::CancellationToken;

/// Pose estimation for inductance-sensed bellows joints.
#[derive(Debug, Parser)]
#[command(name = "bellowsd", version)]
struct Args {
    /// TOML configuration file.
    #[arg(long, env = "BELLOWS_CONFIG")]
    config: Option<PathBuf>,
    /// Check this configuration file (every value, the TLS files read) with
    /// the other flags, say whether it is valid, and exit, as `nginx -t` does.
    #[arg(long, value_name = "FILE", conflicts_with = "config")]
    check_config: Option<PathBuf>,
    /// Address to listen on.
    #[arg(long, env = "BELLOWS_LISTEN")]
    listen: Option<std::net::SocketAddr>,
    /// SQLite database of run logs (created if missing).
    #[arg(long, env = "BELLOWS_DB")]
    db: Option<PathBuf>,
    /// Bridge of joint0: "mock" for the simulated joint, or a serial device path.
    #[arg(long, env = "BELLOWS_DEVICE")]
    device: Option<String>,
    /// IMU serial path of joint0.
    #[arg(long, env = "BELLOWS_IMU")]
    imu: Option<PathBuf>,
    /// Allow a non-loopback listener without TLS and tokens.
    #[arg(long)]
    insecure: bool,
    /// Once serving, write `{"grpc": ADDR, "foxglove": …, "pid": N}` here
    /// (atomically): how a caller of `--listen 127.0.0.1:0` learns the port.
    #[arg(long)]
    ready_file: Option<std::path::PathBuf>,
    /// Connections open at once on the gRPC port; more are closed at accept (default 256).
    #[arg(long, env = "BELLOWS_MAX_CONNECTIONS")]
    max_connections: Option<usize>,
    /// The Foxglove live view: HOST:PORT (port 0 picks one; a failure to bind
    /// is an error), "off", or "default": 127.0.0.1:8765 if it is free, else
    /// a warning and no view.
    #[arg(long, env = "BELLOWS_FOXGLOVE", value_name = "ADDR|off|default")]
    foxglove: Option<FoxgloveListen>,
    /// Runtime threads: 1 runs everything on one thread, which hands no
    /// wake-ups between cores (docs/performance.md compares); more spread
    /// connections over cores.
    #[arg(long, env = "BELLOWS_THREADS", default_value_t = 1, value_parser = clap::value_parser!(u16).range(1..=64))]
    threads: u16,
}

fn config(args: Args) -> Result<Config> {
    let file = match &args.config {
        Some(path) => {
            let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
            Some((path.display().to_string(), text))
        }
        None => None,
    };
    let flags = Flags {
        listen: args.listen,
        db: args.db,
        device: args.device,
        imu: args.imu,
        insecure: args.insecure,
        max_connections: args.max_connections,
        ready_file: args.ready_file,
        foxglove: args.foxglove,
    };
    Ok(Config::load(file.as_ref().map(|(name, text)| (name.as_str(), text.as_str())), flags)?)
}

/// Exit code of a configuration that does not validate, or of a server that failed.
const EXIT_FAILED: u8 = 1;

fn main() -> std::process::ExitCode {
    // The error in words, once: not anyhow's Debug form, which appends a
    // backtrace under RUST_BACKTRACE=1, as many Rust users keep it set.
    match serve() {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("bellowsd: {e:#}");
            std::process::ExitCode::from(EXIT_FAILED)
        }
    }
}

fn serve() -> Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        .init();
    let mut args = Args::parse();
    if let Some(file) = args.check_config.take() {
        args.config = Some(file.clone());
        let cfg = config(args)?;
        bellows_server::check(&cfg)?;
        println!(
            "bellowsd: {} is valid ({} joint{}, gRPC on {})",
            file.display(),
            cfg.joints.len(),
            if cfg.joints.len() == 1 { "" } else { "s" },
            cfg.listen
        );
        return Ok(());
    }
    let threads = args.threads;
    let cfg = config(args)?;
    // One thread by default: every task here only moves data between channels
    // and sockets, and on a 2-core machine a wake-up on another thread costs
    // more than the work itself (bellows-bench stream measures both). The
    // mock's simulation has its own OS thread either way.
    let rt = if threads == 1 {
        tokio::runtime::Builder::new_current_thread().enable_all().build()?
    } else {
        tokio::runtime::Builder::new_multi_thread().worker_threads(usize::from(threads)).enable_all().build()?
    };
    rt.block_on(async move {
        let listener = tokio::net::TcpListener::bind(cfg.listen).await.with_context(|| format!("binding {}", cfg.listen))?;
        let shutdown = CancellationToken::new();
        let signal = shutdown.clone();
        tokio::spawn(async move {
            let mut term = match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
                Ok(t) => t,
                Err(e) => {
                    tracing::error!(error = %e, "cannot watch SIGTERM");
                    return;
                }
            };
            tokio::select! {
                _ = tokio::signal::ctrl_c() => {}
                _ = term.recv() => {}
            }
            tracing::info!("shutting down");
            signal.cancel();
        });
        bellows_server::run(listener, cfg, shutdown).await?;
        anyhow::Ok(())
    })
}
