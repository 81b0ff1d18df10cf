//! # bellows-server
//!
//! The library behind `bellowsd`: typed configuration ([`config`]), one
//! runtime per joint ([`joint`]: device link, estimation pipeline, fan-out),
//! the gRPC services ([`service`]), standard health and reflection.
//!
//! [`run`] takes an already-bound listener, so tests bind port 0 and the
//! binary binds the configured address.
//!
//! ```no_run
//! # async fn demo() -> Result<(), bellows_server::error::ServerError> {
//! let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.expect("bind");
//! let shutdown = tokio_util::sync::CancellationToken::new();
//! bellows_server::run(listener, bellows_server::config::Config::default_mock(), shutdown).await
//! # }
//! ```

pub mod auth;
pub mod calibration;
pub mod config;
pub mod control;
pub mod convert;
pub mod drive;
pub mod error;
pub mod heavy;
pub mod joint;
pub mod limits;
pub mod mcap_export;
pub mod net;
pub mod recording;
pub mod sample;
pub mod selftest;
pub mod service;
pub mod store;
pub mod viewer;

use std::collections::BTreeMap;
use std::sync::Arc;
use std::time::Duration;

use bellows_device::link::LinkState;
use tokio::net::TcpListener;
use tokio_util::sync::CancellationToken;
use tonic_health::ServingStatus;
use tracing::{info, warn};

use crate::config::Config;
use crate::error::ServerError;
use crate::joint::JointRuntime;
use crate::service::joint::{JointApi, new_epoch};

/// How long shutdown waits for clients to end their streams before it
/// closes their connections.
pub const DRAIN: Duration = Duration::from_secs(5);

/// Writes the ready file: to a temporary name beside it, then renamed, so
/// that a reader never sees half of it.
fn write_ready_file(path: &std::path::Path, grpc: std::net::SocketAddr, foxglove: Option<std::net::SocketAddr>) -> Result<(), ServerError> {
    let foxglove = foxglove.map(|a| a.to_string());
    let body = serde_json::json!({"grpc": grpc.to_string(), "foxglove": foxglove, "pid": std::process::id()}).to_string();
    let tmp = path.with_extension("tmp");
    let io = |e| ServerError::Io { context: format!("writing the ready file {}", path.display()), source: e };
    std::fs::write(&tmp, body).map_err(io)?;
    std::fs::rename(&tmp, path).map_err(io)
}

/// Serves `config` on `listener` until `shutdown` fires, then ends every
/// stream with a status, puts every joint's outputs in the safe state and returns.
#[allow(clippy::too_many_lines, reason = "the server's wiring from start to shutdown, in the order it happens")]
pub async fn run(listener: TcpListener, config: Config, shutdown: CancellationToken) -> Result<(), ServerError> {
    config.validate()?;
    // Everything that can be checked is checked before the database is
    // opened or a device started: a bad TLS file must not leave either behind.
    let tls = load_tls(&config)?;
    let view_listener = viewer::bind(&config.foxglove).await?;
    let addr = listener.local_addr().map_err(|e| ServerError::Io { context: "reading the listener's address".into(), source: e })?;
    let epoch = new_epoch();
    let store = store::Store::open(&config.db).await?.with_clock(Arc::clone(&config.clock));
    let schema = store.schema_version().await?;
    info!(db = %config.db.display(), schema, "run store open");
    let (writer, _writer_stats) = store::writer::Writer::spawn(store.clone());
    let heavy = heavy::HeavyWork::start(config.heavy_threads, config.heavy_queue_max)?;
    spawn_retention(&config, &store, &heavy, &shutdown);
    // Devices get their own token: they must outlive the gRPC server's
    // shutdown long enough to acknowledge the safe state.
    let devices = CancellationToken::new();
    let joints = start_joints(&config, &store, &writer, epoch, &devices).await?;

    let (reporter, health) = tonic_health::server::health_reporter();
    reporter.set_service_status("", ServingStatus::Serving).await;
    spawn_health(&reporter, &store, &joints, &shutdown);
    let reflection = |v1: bool| {
        let b = tonic_reflection::server::Builder::configure()
            .register_encoded_file_descriptor_set(bellows_proto::v1::FILE_DESCRIPTOR_SET)
            .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET);
        if v1 { b.build_v1().map(|s| (Some(s), None)) } else { b.build_v1alpha().map(|s| (None, Some(s))) }
    };
    let (Some(refl_v1), _) = reflection(true).map_err(|e| ServerError::Config(format!("reflection: {e}")))? else {
        return Err(ServerError::Config("reflection v1 did not build".into()));
    };
    let (_, Some(refl_v1alpha)) = reflection(false).map_err(|e| ServerError::Config(format!("reflection: {e}")))? else {
        return Err(ServerError::Config("reflection v1alpha did not build".into()));
    };

    let api = JointApi::new(Arc::clone(&joints), shutdown.clone(), Some(store.clone()))
        .with_resume_budget(service::joint::ResumeBudget::new(config.resume_poses_max, config.resume_poses_per_caller));
    let runs = service::runs::RunApi::new(store.clone(), writer.clone(), Arc::clone(&joints), heavy.clone());
    for j in joints.values() {
        calibration::restore(&store, j).await;
    }
    let calibrations = service::calibration::CalibrationApi::new(Arc::clone(&joints), store.clone(), writer.clone(), heavy.clone());
    let beat = control::RuntimeBeat::start(Arc::clone(&config.clock), shutdown.clone());
    let control = service::control::ControlApi::new(Arc::clone(&joints), store.clone(), writer.clone(), beat);
    let auth = auth::Auth::new(config.tokens.clone());
    warn_about_access(&auth, addr, config.tls.is_some());
    info!(%addr, joints = joints.len(), epoch, tls = config.tls.is_some(), tokens = config.tokens.len(), "bellowsd serving");
    let view = match view_listener {
        Some(l) => viewer::start(l, &config.foxglove, &joints, &shutdown),
        None => None,
    };
    if let Some(v) = &view {
        info!(foxglove = %v.addr(), "open ws://{} in Foxglove or Lichtblick", v.addr());
    }
    if let Some(path) = &config.ready_file {
        write_ready_file(path, addr, view.as_ref().map(viewer::LiveView::addr))?;
    }
    let limits = net::ConnectionLimits { max_connections: config.max_connections, ..Default::default() };
    let serve = tonic::transport::Server::builder()
        // Dead peers are found: a PING every 20 s, and a connection whose peer
        // does not answer one in 10 s is closed.
        .http2_keepalive_interval(Some(Duration::from_secs(20)))
        .http2_keepalive_timeout(Some(Duration::from_secs(10)))
        // Streams per connection are bounded: tonic sets no limit of its own,
        // and each stream holds a subscriber's state.
        .max_concurrent_streams(Some(config.max_streams_per_connection))
        .layer(auth::AuthLayer::new(auth))
        .add_service(service::pose_wire::JointServer::new(api))
        .add_service(bellows_proto::v1::run_service_server::RunServiceServer::new(runs.clone()))
        .add_service(bellows_proto::v1::control_service_server::ControlServiceServer::new(control.clone()))
        .add_service(bellows_proto::v1::calibration_service_server::CalibrationServiceServer::new(calibrations))
        .add_service(health)
        .add_service(refl_v1)
        .add_service(refl_v1alpha)
        // Our own accept loop (TLS, TCP_NODELAY, coalesced writes): see net::incoming.
        .serve_with_incoming_shutdown(net::incoming(listener, tls, limits), shutdown.clone().cancelled_owned());
    // Control sessions end as soon as shutdown fires, not once the
    // connections have drained: HTTP/2's graceful shutdown waits for open
    // streams, and a control client that goes on feeding the deadman would
    // otherwise keep its joint under control. Each session puts its joint in
    // the safe state and ends its run. The task's own token also fires if
    // serving ends for another reason, so it runs exactly once either way.
    let stop_control = shutdown.child_token();
    let stopping = {
        let (control, stop) = (control.clone(), stop_control.clone());
        tokio::spawn(async move {
            stop.cancelled().await;
            control.stop_all().await;
        })
    };
    tokio::pin!(serve);
    let result = tokio::select! {
        r = &mut serve => r.map_err(|e| ServerError::Io { context: "serving gRPC".into(), source: std::io::Error::other(e) }),
        () = async {
            shutdown.cancelled().await;
            config.clock.sleep(DRAIN).await;
        } => {
            // A client that reads nothing leaves its stream unpolled, so it never ends by itself.
            warn!(after = ?DRAIN, "clients still connected at shutdown; closing their connections");
            Ok(())
        }
    };
    if let Some(v) = view {
        v.stop();
    }
    stop_control.cancel();
    if let Err(e) = stopping.await {
        warn!(error = %e, "the control shutdown task failed; stopping the sessions here");
        control.stop_all().await;
    }
    wind_down(&config, &runs, &writer, &devices, &joints, &store).await;
    info!("bellowsd stopped");
    result
}

/// The TLS acceptor of `config`'s certificate and key, read and checked
/// before anything else starts: a bad file must not leave a database or a
/// started device behind.
fn load_tls(config: &Config) -> Result<Option<tokio_rustls::TlsAcceptor>, ServerError> {
    tls_acceptor_of(config)
}

/// Checks `config` as `run` would before it opens anything: every value,
/// and the TLS files read and parsed (`bellowsd --check-config`).
pub fn check(config: &Config) -> Result<(), ServerError> {
    config.validate()?;
    tls_acceptor_of(config).map(|_| ())
}

fn tls_acceptor_of(config: &Config) -> Result<Option<tokio_rustls::TlsAcceptor>, ServerError> {
    let tls = match &config.tls {
        None => None,
        Some(tls) => {
            let read = |p: &std::path::Path| read_small_file(p, TLS_FILE_MAX_BYTES);
            Some(net::tls_acceptor(&read(&tls.cert)?, &read(&tls.key)?)?)
        }
    };
    Ok(tls)
}

/// The largest TLS certificate or key file read: a chain of a few
/// certificates is kilobytes, and `/dev/zero` must not fill memory.
pub const TLS_FILE_MAX_BYTES: u64 = 1 << 20;

/// Reads `path` if it is a regular file of at most `max` bytes: a FIFO
/// would hang start-up and a device would never end.
pub fn read_small_file(path: &std::path::Path, max: u64) -> Result<Vec<u8>, ServerError> {
    use std::io::Read;
    let io = |e| ServerError::Io { context: format!("reading {}", path.display()), source: e };
    // The type is checked before opening: opening a FIFO blocks until a writer comes.
    let meta = std::fs::metadata(path).map_err(io)?;
    if !meta.is_file() {
        return Err(ServerError::Config(format!("{} is not a regular file; TLS files must be regular files", path.display())));
    }
    if meta.len() > max {
        return Err(ServerError::Config(format!(
            "{} has {} bytes, more than the {max} bytes a TLS file may have",
            path.display(),
            meta.len()
        )));
    }
    let mut out = Vec::new();
    // Bounded again while reading: the file may grow between the check and the read.
    std::fs::File::open(path).map_err(io)?.take(max + 1).read_to_end(&mut out).map_err(io)?;
    if out.len() as u64 > max {
        return Err(ServerError::Config(format!("{} grew past the {max} bytes a TLS file may have", path.display())));
    }
    Ok(out)
}

/// How often retention looks at the run log.
const RETENTION_PERIOD: Duration = Duration::from_secs(60);

/// Retention in the background for each joint that has a limit: once at
/// start and then every minute, until `shutdown`.
fn spawn_retention(config: &Config, store: &store::Store, heavy: &heavy::HeavyWork, shutdown: &CancellationToken) {
    // Retention runs in the background, once at start and then every minute,
    // as a heavy job: it sums and deletes whole runs.
    for j in config.joints.iter().filter(|j| j.retention_max_age.is_some() || j.retention_max_bytes.is_some()) {
        let (store, heavy, name, stop) = (store.clone(), heavy.clone(), j.name.clone(), shutdown.clone());
        let age = j.retention_max_age.map(|d| d.as_micros() as i64);
        let bytes = j.retention_max_bytes.map(|b| b.min(i64::MAX as u64) as i64);
        let clock = Arc::clone(&config.clock);
        tokio::spawn(async move {
            let mut at = clock.now();
            loop {
                tokio::select! {
                    () = stop.cancelled() => return,
                    () = clock.sleep_until(at) => {
                        at = clock.now() + RETENTION_PERIOD;
                        let (store, joint) = (store.clone(), name.clone());
                        match heavy.run("retention", async move { store.apply_retention(&joint, age, bytes).await }).await {
                            Ok(Ok(ids)) if !ids.is_empty() => info!(joint = %name, runs = ?ids, "retention deleted runs"),
                            Ok(Ok(_)) => {}
                            Ok(Err(e)) => warn!(joint = %name, error = %e, "retention failed"),
                            Err(e) => warn!(joint = %name, error = %e, "retention could not run"),
                        }
                    }
                }
            }
        });
    }
}

/// Every joint's runtime, its link started on `devices`' token, with its
/// stored drive calibration; stale mock directories of dead servers first.
async fn start_joints(
    config: &Config,
    store: &store::Store,
    writer: &store::writer::Writer,
    epoch: u64,
    devices: &CancellationToken,
) -> Result<Arc<BTreeMap<String, Arc<JointRuntime>>>, ServerError> {
    JointRuntime::remove_stale_mock_dirs();
    let mut joints = BTreeMap::new();
    for j in &config.joints {
        let drive = store.drive_calibration(&j.name).await?;
        let rt =
            JointRuntime::start(j.clone(), drive, epoch, config.ring, Some(writer.clone()), Arc::clone(&config.clock), devices.clone())?;
        joints.insert(j.name.clone(), rt);
    }
    Ok(Arc::new(joints))
}

/// The services this server offers, by their fully qualified names.
pub const SERVICE_NAMES: [&str; 4] = [
    bellows_proto::v1::joint_service_server::SERVICE_NAME,
    bellows_proto::v1::control_service_server::SERVICE_NAME,
    bellows_proto::v1::run_service_server::SERVICE_NAME,
    bellows_proto::v1::calibration_service_server::SERVICE_NAME,
];

/// Health: the server as a whole and each of its services follow the
/// store's writes, and each joint follows its device link, until `shutdown`.
fn spawn_health(
    reporter: &tonic_health::server::HealthReporter,
    store: &store::Store,
    joints: &Arc<BTreeMap<String, Arc<JointRuntime>>>,
    shutdown: &CancellationToken,
) {
    {
        // The server as a whole is NOT_SERVING while the store fails to write.
        let (reporter, mut failure, stop) = (reporter.clone(), store.failure(), shutdown.clone());
        tokio::spawn(async move {
            loop {
                let why = failure.borrow_and_update().clone();
                let status = match &why {
                    Some(e) => {
                        warn!(error = %e, "the run store is failing: health NOT_SERVING");
                        ServingStatus::NotServing
                    }
                    None => ServingStatus::Serving,
                };
                // The whole server (""), and each service by its fully
                // qualified name, as the health protocol's clients ask.
                for service in std::iter::once("").chain(SERVICE_NAMES) {
                    reporter.set_service_status(service, status).await;
                }
                tokio::select! {
                    () = stop.cancelled() => return,
                    r = failure.changed() => if r.is_err() { return },
                }
            }
        });
    }
    for (name, j) in joints.iter() {
        // Health follows the device: SERVING only while samples stream.
        let mut state = j.link().state();
        let reporter = reporter.clone();
        let name = name.clone();
        let stop = shutdown.clone();
        tokio::spawn(async move {
            loop {
                let serving = matches!(*state.borrow_and_update(), LinkState::Connected(_));
                let status = if serving { ServingStatus::Serving } else { ServingStatus::NotServing };
                reporter.set_service_status(&name, status).await;
                tokio::select! {
                    _ = stop.cancelled() => {
                        reporter.set_service_status(&name, ServingStatus::NotServing).await;
                        return;
                    }
                    r = state.changed() => if r.is_err() { return },
                }
            }
        });
    }
}

/// Says at start who may do what: without tokens every caller is an admin,
/// and tokens without TLS off loopback travel in clear text.
fn warn_about_access(auth: &auth::Auth, addr: std::net::SocketAddr, tls: bool) {
    match (auth.enabled(), addr.ip().is_loopback(), tls) {
        (false, true, _) => warn!(%addr, "no tokens configured: every caller on this machine is an admin named anonymous"),
        (false, false, _) => {
            warn!(%addr, "no tokens configured on a non-loopback address (--insecure): anyone who can reach this port is an admin and may drive the joint")
        }
        (true, false, false) => {
            warn!(%addr, "tokens over plain TCP on a non-loopback address (--insecure, no TLS): they travel in clear text; configure [tls]")
        }
        (true, _, _) => {}
    }
}

/// After serving: running runs end completed with their samples committed,
/// the writer flushes, every joint goes to its safe state (each link stops
/// only once the bridge acknowledged it), and the database is released.
async fn wind_down(
    config: &Config,
    runs: &service::runs::RunApi,
    writer: &store::writer::Writer,
    devices: &CancellationToken,
    joints: &Arc<BTreeMap<String, Arc<JointRuntime>>>,
    store: &store::Store,
) {
    // Streams have ended with a status. Running runs end as completed, their samples committed.
    runs.stop_all().await;
    if let Err(e) = writer.flush().await {
        warn!(error = %e, "could not flush the run writer at shutdown");
    }
    // Now every joint to its safe state.
    devices.cancel();
    let grace = config.shutdown_grace;
    for (name, j) in joints.iter() {
        let mut state = j.link().state();
        if tokio::time::timeout(grace, state.wait_for(|s| matches!(s, LinkState::Stopped))).await.is_err() {
            warn!(joint = %name, "device did not stop in time; the bridge watchdog will make it safe");
        }
    }
    // Nothing to wait for here: each link stopped only once the bridge had
    // acknowledged the safe outputs and the end of streaming.
    for j in joints.values() {
        j.remove_mock_dir();
    }
    // Everything that writes has stopped: release the database now rather
    // than when the last background task happens to drop its handle.
    store.close().await;
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `cert = "/dev/zero"` grew RSS by gigabytes, and a FIFO hung start-up:
    /// only regular files of at most the bound are read.
    #[test]
    fn tls_files_are_regular_files_under_the_bound() {
        let e = read_small_file(std::path::Path::new("/dev/zero"), TLS_FILE_MAX_BYTES).unwrap_err().to_string();
        assert!(e.contains("/dev/zero is not a regular file"), "{e}");
        let dir = bellows_test_support::scratch_dir("tls-files");
        let fifo = dir.join("fifo");
        let made = std::process::Command::new("mkfifo").arg(&fifo).status().expect("mkfifo runs");
        assert!(made.success());
        let e = read_small_file(&fifo, TLS_FILE_MAX_BYTES).unwrap_err().to_string();
        assert!(e.contains("not a regular file"), "{e}");
        let big = dir.join("big.pem");
        std::fs::write(&big, vec![b'a'; TLS_FILE_MAX_BYTES as usize + 1]).expect("writes");
        let e = read_small_file(&big, TLS_FILE_MAX_BYTES).unwrap_err().to_string();
        assert!(e.contains("more than the 1048576 bytes"), "{e}");
        let ok = dir.join("ok.pem");
        std::fs::write(&ok, b"pem").expect("writes");
        assert_eq!(read_small_file(&ok, TLS_FILE_MAX_BYTES).expect("reads"), b"pem");
    }
}
