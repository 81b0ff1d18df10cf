//! One joint at run time: its device link, its estimation pipeline, its
//! in-memory ring of recent poses and its fan-out to subscribers.
//!
//! The pipeline task is the only consumer of the link's sample broadcast that
//! does work per sample: it converts, estimates, numbers and publishes. It
//! never waits on a subscriber: poses go out on a `broadcast`, where a slow
//! subscriber falls behind on its own and is told how many it missed.

pub mod drive;

use std::collections::VecDeque;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant, SystemTime};

use bellows_device::clock::SharedClock;
use bellows_device::link::{Link, LinkConfig, LinkSample, LinkState};
use bellows_device::mock::{MockDevice, MockOptions};
use bellows_model::estimator::{Estimate, JointCalibration};
use bellows_proto::v1 as pb;
use tokio::sync::{broadcast, watch};
use tokio_util::sync::CancellationToken;
use tracing::{debug, info, warn};

use crate::config::{DeviceSource, JointConfig};
use crate::control::{ControlRecord, Feedback, JointControl, SafeOutcome};
use crate::error::ServerError;

pub use crate::sample::ActiveCalibration;

/// A published pose and, made once on first use, its protobuf encoding.
///
/// Every subscriber sends the same bytes, so the pose is encoded once per
/// sample rather than once per subscriber (see `service::pose_wire`). The
/// judged sample it was made from travels with it, for outputs that are not
/// the proto (the viewer's snapshot).
#[derive(Debug)]
pub struct SharedPose {
    pose: pb::Pose,
    judged: Option<crate::sample::JudgedSample>,
    encoded: std::sync::OnceLock<tonic::codegen::Bytes>,
}

impl SharedPose {
    /// Shares `pose`, made elsewhere than from a judged sample.
    pub fn new(pose: pb::Pose) -> Self {
        SharedPose { pose, judged: None, encoded: std::sync::OnceLock::new() }
    }

    /// Shares the pose of `judged`; `None` when it has none.
    pub fn judged(judged: crate::sample::JudgedSample) -> Option<Self> {
        let pose = judged.pose()?;
        Some(SharedPose { pose, judged: Some(judged), encoded: std::sync::OnceLock::new() })
    }

    /// The pose.
    pub fn pose(&self) -> &pb::Pose {
        &self.pose
    }

    /// The judged sample the pose was made from, if it was.
    pub fn sample(&self) -> Option<&crate::sample::JudgedSample> {
        self.judged.as_ref()
    }

    /// The pose's protobuf encoding (a `bellows.v1.Pose` message body).
    pub fn encoded(&self) -> &tonic::codegen::Bytes {
        self.encoded.get_or_init(|| prost::Message::encode_to_vec(&self.pose).into())
    }
}

impl std::ops::Deref for SharedPose {
    type Target = pb::Pose;
    fn deref(&self) -> &pb::Pose {
        &self.pose
    }
}

/// What subscribers receive: a pose or the news that some will never come.
#[derive(Debug, Clone)]
pub enum PoseEvent {
    /// An estimate.
    Pose(Arc<SharedPose>),
    /// Sequence numbers that were skipped (samples lost on the link, or a reconnection).
    Gap {
        /// First missing.
        first: u64,
        /// Last missing.
        last: u64,
        /// Why.
        reason: &'static str,
    },
}

impl PoseEvent {
    /// The last sequence number this event covers.
    pub fn last_sequence(&self) -> u64 {
        match self {
            PoseEvent::Pose(p) => p.sequence,
            PoseEvent::Gap { last, .. } => *last,
        }
    }
}

/// A joint being served.
pub struct JointRuntime {
    /// Configuration.
    config: JointConfig,
    /// The device link.
    link: Link,
    /// Poses (and gaps) as they are made.
    events: broadcast::Sender<PoseEvent>,
    /// Raw samples with their sequence number, for StreamRaw.
    raw: broadcast::Sender<(u64, LinkSample)>,
    /// The latest pose.
    latest: watch::Receiver<Option<Arc<SharedPose>>>,
    /// Recent events for resuming subscribers.
    ring: Arc<Mutex<VecDeque<PoseEvent>>>,
    /// The calibration in use (swapped without stopping the pipeline).
    calibration: watch::Sender<ActiveCalibration>,
    /// Stream epoch of this server run.
    epoch: u64,
    /// When this runtime started, µs since 1970 on its clock: the runs it
    /// recorded started at or after it.
    started_us: i64,
    /// Poses not delivered to slow subscribers.
    subscriber_drops: Arc<std::sync::atomic::AtomicU64>,
    /// Last sequence number assigned.
    last_sequence: Arc<std::sync::atomic::AtomicU64>,
    /// The in-process mock, if this joint is simulated (kept alive here).
    mock: Option<MockDevice>,
    /// The run being recorded, if any.
    recording: watch::Sender<Option<i64>>,
    /// The run writer, if the server has a store.
    writer: Option<crate::store::writer::Writer>,
    /// Control: lease, settings, timing, what the run log records.
    control: Arc<JointControl>,
    /// The newest sample's estimate as the controller sees it.
    feedback: watch::Receiver<Option<Feedback>>,
    /// The calibration generated from the joint's model (version 0).
    model_default: ActiveCalibration,
    /// The stored drive calibration in force, if one was ever made.
    drive_calibration: Mutex<Option<crate::store::DriveCalibration>>,
    /// The simulated joint's directory of pty links, removed at shutdown.
    mock_dir: Option<std::path::PathBuf>,
    /// The IMU's latest reading, if the joint has an IMU.
    imu: Option<watch::Receiver<Option<bellows_device::imu::ImuReading>>>,
    /// The server's clock: its link, pipeline and control sessions run on it.
    clock: SharedClock,
}

/// Capacity of a joint's pose broadcast: a subscriber more than this many
/// poses behind is told it missed them.
const EVENT_BUFFER: usize = 4096;

impl JointRuntime {
    /// The joint's configuration, as loaded.
    pub fn config(&self) -> &JointConfig {
        &self.config
    }

    /// The joint's name.
    pub fn name(&self) -> &str {
        &self.config.name
    }

    /// The device link: its state, counters, configuration and commands.
    pub fn link(&self) -> &Link {
        &self.link
    }

    /// Poses (and gaps) from now on, as they are made.
    pub fn subscribe(&self) -> broadcast::Receiver<PoseEvent> {
        self.events.subscribe()
    }

    /// Raw samples from now on, with their sequence numbers (StreamRaw).
    pub fn subscribe_raw(&self) -> broadcast::Receiver<(u64, LinkSample)> {
        self.raw.subscribe()
    }

    /// The latest pose, watched.
    pub fn latest(&self) -> watch::Receiver<Option<Arc<SharedPose>>> {
        self.latest.clone()
    }

    /// The recent poses and gaps a resuming subscriber is served from.
    pub fn ring(&self) -> std::sync::MutexGuard<'_, VecDeque<PoseEvent>> {
        self.ring.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// The calibration in use, watched; swapped with [`Self::set_calibration`].
    pub fn calibration(&self) -> watch::Ref<'_, ActiveCalibration> {
        self.calibration.borrow()
    }

    /// Swaps the calibration the pipeline estimates with, at its next sample.
    pub fn set_calibration(&self, cal: ActiveCalibration) {
        self.calibration.send_replace(cal);
    }

    /// The calibration generated from the joint's model (version 0).
    pub fn model_default(&self) -> &ActiveCalibration {
        &self.model_default
    }

    /// This server run's stream epoch.
    pub fn epoch(&self) -> u64 {
        self.epoch
    }

    /// Counts a pose a slow subscriber was not sent.
    pub fn count_subscriber_drops(&self, n: u64) {
        self.subscriber_drops.fetch_add(n, std::sync::atomic::Ordering::Relaxed);
    }

    /// The counter a subscriber's forwarder adds the poses it dropped to.
    pub fn subscriber_drop_counter(&self) -> Arc<std::sync::atomic::AtomicU64> {
        Arc::clone(&self.subscriber_drops)
    }

    /// Poses not delivered to slow subscribers, so far.
    pub fn subscriber_drops(&self) -> u64 {
        self.subscriber_drops.load(std::sync::atomic::Ordering::Relaxed)
    }

    /// The last sequence number given to a pose.
    pub fn last_sequence(&self) -> u64 {
        self.last_sequence.load(std::sync::atomic::Ordering::Relaxed)
    }

    /// The in-process simulated joint, if this joint is one.
    pub fn mock(&self) -> Option<&MockDevice> {
        self.mock.as_ref()
    }

    /// The run being recorded, if any.
    pub fn recording(&self) -> Option<i64> {
        *self.recording.borrow()
    }

    /// Sets (or clears) the run being recorded; the pipeline writes to it from its next sample.
    pub fn set_recording(&self, run: Option<i64>) {
        self.recording.send_replace(run);
    }

    /// The run writer, if the server has a store.
    pub fn writer(&self) -> Option<&crate::store::writer::Writer> {
        self.writer.as_ref()
    }

    /// Control: the lease, the settings, the timing, what the run log records.
    pub fn control(&self) -> &JointControl {
        &self.control
    }

    /// The newest sample's estimate as the controller sees it.
    pub fn feedback(&self) -> Option<Feedback> {
        *self.feedback.borrow()
    }
    /// Starts the joint's device link (and mock) and its pipeline. The chip
    /// gets the IDRIVE codes of `drive`, the joint's stored drive calibration,
    /// or without one the codes its coils' expected RP needs ([`crate::drive::expected`]).
    pub fn start(
        mut config: JointConfig,
        drive: Option<crate::store::DriveCalibration>,
        epoch: u64,
        ring: Duration,
        writer: Option<crate::store::writer::Writer>,
        clock: SharedClock,
        cancel: CancellationToken,
    ) -> Result<Arc<JointRuntime>, ServerError> {
        let (mock, path, mock_dir) = spawn_mock(&config, epoch, &clock)?;
        apply_drive(&mut config, drive.as_ref())?;
        let mut link_cfg = LinkConfig::new(path);
        link_cfg.baud = config.baud;
        link_cfg.boot_quiet = config.boot_quiet;
        link_cfg.boot_timeout = config.boot_timeout;
        link_cfg.i2c_address = config.i2c_address;
        link_cfg.ldc = config.ldc;
        link_cfg.tank_capacitance_f = config.tank_capacitance_f;
        link_cfg.regulators = config.regulators;
        link_cfg.clock = Arc::clone(&clock);
        let link = Link::spawn(link_cfg, cancel.child_token())?;
        // The IMU, if the joint has one (the simulated joint always does).
        let imu_path = config.imu.clone().or_else(|| mock.as_ref().map(|m| m.imu_path().to_path_buf()));
        let imu = imu_path.map(|p| bellows_device::imu::spawn(p, 115_200, Arc::clone(&clock), cancel.child_token()));
        let (cal, stats) = JointCalibration::from_model(&config.geometry)?;
        info!(joint = %config.name, rmse_v_deg = stats.distal_v.rmse.to_degrees(), "model-generated default calibration");
        let model_default = ActiveCalibration { version: 0, model_default: true, calibration: Arc::new(cal), channel_order: [0, 1, 2, 3] };
        let (cal_tx, cal_rx) = watch::channel(model_default.clone());
        let (events, _) = broadcast::channel(EVENT_BUFFER);
        let (raw, _) = broadcast::channel(EVENT_BUFFER);
        let (latest_tx, latest) = watch::channel(None);
        let ring_buf = Arc::new(Mutex::new(VecDeque::new()));
        let last_sequence = Arc::new(std::sync::atomic::AtomicU64::new(0));
        let (recording, recording_rx) = watch::channel(None);
        let control = Arc::new(JointControl::new(config.control, Arc::clone(&clock)));
        let (feedback_tx, feedback) = watch::channel(None);
        let rt = Arc::new(JointRuntime {
            config: config.clone(),
            link: link.clone(),
            events: events.clone(),
            raw: raw.clone(),
            latest,
            ring: Arc::clone(&ring_buf),
            calibration: cal_tx,
            epoch,
            subscriber_drops: Arc::default(),
            last_sequence: Arc::clone(&last_sequence),
            mock,
            recording,
            writer: writer.clone(),
            control: Arc::clone(&control),
            feedback,
            model_default,
            drive_calibration: Mutex::new(drive),
            mock_dir,
            imu: imu.clone(),
            started_us: clock.now_us(),
            clock: Arc::clone(&clock),
        });
        let pipeline = Pipeline {
            name: config.name.clone(),
            arm_length_m: config.arm_length_m,
            h_m: config.geometry.cable_length_m,
            epoch,
            link_epoch: (link.epoch(), clock.wall() - clock.since(link.epoch())),
            samples: link.subscribe(),
            calibration: cal_rx,
            events,
            raw,
            latest: latest_tx,
            ring: ring_buf,
            ring_span: ring,
            next_sequence: 1,
            last_connection: None,
            last_good: None,
            last_sequence,
            writer,
            recording: recording_rx,
            flagged: [false; 4],
            imu,
            feedback: feedback_tx,
            control_record: control.record.subscribe(),
            control: Arc::clone(&control),
            link: link.clone(),
            regulators: config.regulators,
            link_events: Some(link.subscribe_events()),
            clock,
        };
        tokio::spawn(pipeline.run(cancel));
        Ok(rt)
    }

    /// The clock this joint runs on.
    pub fn clock(&self) -> &SharedClock {
        &self.clock
    }

    /// When this runtime started, µs since 1970 on its clock.
    pub fn started_us(&self) -> i64 {
        self.started_us
    }

    /// Microseconds since 1970 on this joint's clock, the run log's unit.
    pub fn now_us(&self) -> i64 {
        self.clock.now_us()
    }

    /// Wall time of an instant on this joint's clock (a link sample's
    /// arrival, a control tick), for the run log and for clients.
    pub fn wall_at(&self, at: std::time::Instant) -> SystemTime {
        let now = self.clock.now();
        match now.checked_duration_since(at) {
            Some(ago) => self.clock.wall() - ago,
            None => self.clock.wall() + at.saturating_duration_since(now),
        }
    }

    /// The IMU's readings as they come, if the joint has an IMU.
    pub fn imu(&self) -> Option<watch::Receiver<Option<bellows_device::imu::ImuReading>>> {
        self.imu.clone()
    }

    /// Removes the simulated joint's directory of pty links (at shutdown,
    /// once its mock has stopped and removed its links).
    pub fn remove_mock_dir(&self) {
        if let Some(d) = &self.mock_dir
            && let Err(e) = std::fs::remove_dir_all(d)
            && e.kind() != std::io::ErrorKind::NotFound
        {
            warn!(dir = %d.display(), error = %e, "could not remove the simulated joint's directory");
        }
    }

    /// Removes the directories that simulated joints of bellowsd processes no
    /// longer running left in the temp folder (a killed server cannot clean up).
    pub fn remove_stale_mock_dirs() {
        let Ok(entries) = std::fs::read_dir(std::env::temp_dir()) else { return };
        for e in entries.flatten() {
            let name = e.file_name();
            let Some(rest) = name.to_str().and_then(|n| n.strip_prefix("bellowsd-")) else { continue };
            let Some(pid) = rest.split('-').next().and_then(|p| p.parse::<u32>().ok()) else { continue };
            // Linux: a live process has /proc/PID.
            if pid != std::process::id() && !std::path::Path::new(&format!("/proc/{pid}")).exists() {
                let _ = std::fs::remove_dir_all(e.path());
            }
        }
    }

    /// The stored drive calibration in force, if any.
    pub fn drive_calibration(&self) -> Option<crate::store::DriveCalibration> {
        *self.drive_calibration.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Records the drive calibration now in force.
    pub fn set_drive_calibration(&self, d: Option<crate::store::DriveCalibration>) {
        *self.drive_calibration.lock().unwrap_or_else(|p| p.into_inner()) = d;
    }

    /// Records an event on the joint's active run, if one is recording.
    pub async fn record_event(&self, kind: &str, detail: &str) {
        // Copy the id out: the watch guard must not live across the await.
        let run = *self.recording.borrow();
        if let (Some(w), Some(run)) = (&self.writer, run) {
            w.event(run, self.now_us(), kind, detail).await;
        }
    }

    /// Samples received from the device since the server started.
    pub fn counters_samples(&self) -> u64 {
        self.link.counters().samples
    }

    /// Whether the device is streaming.
    pub fn connected(&self) -> bool {
        matches!(*self.link.state().borrow(), LinkState::Connected(_))
    }
}

/// The simulated joint behind a pty in a directory of its own, for a joint
/// configured with one: the mock, the path the link opens, and the directory.
fn spawn_mock(
    config: &JointConfig,
    epoch: u64,
    clock: &SharedClock,
) -> Result<(Option<MockDevice>, std::path::PathBuf, Option<std::path::PathBuf>), ServerError> {
    let mut mock_dir = None;
    let (mock, path) = match &config.device {
        DeviceSource::Mock { payload_kg } => {
            // Unique per joint runtime: two servers in one process (tests) may share an epoch.
            static MOCKS: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
            let n = MOCKS.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
            let dir = std::env::temp_dir().join(format!("bellowsd-{}-{epoch}-{n}", std::process::id()));
            std::fs::create_dir_all(&dir).map_err(|e| ServerError::Io { context: "creating the mock's directory".into(), source: e })?;
            mock_dir = Some(dir.clone());
            let mut opts = MockOptions {
                link: Some(dir.join(&config.name)),
                imu_link: Some(dir.join(format!("{}-imu", config.name))),
                clock: Some(Arc::clone(clock)),
                ..Default::default()
            };
            opts.sim.rod.payload_kg = *payload_kg;
            opts.sim.geometry = config.geometry.clone();
            let mock =
                MockDevice::spawn(opts).map_err(|e| ServerError::Io { context: "starting the simulated joint".into(), source: e })?;
            let path = mock.link_path().to_path_buf();
            info!(joint = %config.name, path = %path.display(), "simulated joint on a pseudo-terminal");
            (Some(mock), path)
        }
        DeviceSource::Serial(p) => (None, p.clone()),
    };
    Ok((mock, path, mock_dir))
}

/// IDRIVE from the stored drive calibration (or the model's), and
/// SETTLECOUNT for the tanks as they are (DS-A eq. 10), from the stored
/// calibration's R_P where there is one.
fn apply_drive(config: &mut JointConfig, drive: Option<&crate::store::DriveCalibration>) -> Result<(), ServerError> {
    let codes = match drive {
        Some(d) => d.idrive,
        None => crate::drive::expected(config)?.map(|(code, _)| code),
    };
    for (c, code) in config.ldc.channels.iter_mut().zip(codes) {
        c.idrive = code;
    }
    info!(joint = %config.name, idrive = ?codes, stored = drive.is_some(), "drive current");
    // SETTLECOUNT for the tanks as they are (DS-A eq. 10), from the
    // stored drive calibration's R_P where there is one.
    let settle = crate::drive::settlecounts(config, drive.map(|d| d.rp_ohm))?;
    for (c, n) in config.ldc.channels.iter_mut().zip(settle) {
        c.settlecount = n;
    }
    info!(joint = %config.name, settlecount = ?settle, sets_per_s = 1.0 / config.ldc.set_period_s(), "settle count from the tanks' Q");
    Ok(())
}

struct Pipeline {
    name: String,
    arm_length_m: Option<f64>,
    h_m: f64,
    epoch: u64,
    link_epoch: (Instant, SystemTime),
    samples: broadcast::Receiver<LinkSample>,
    calibration: watch::Receiver<ActiveCalibration>,
    events: broadcast::Sender<PoseEvent>,
    raw: broadcast::Sender<(u64, LinkSample)>,
    latest: watch::Sender<Option<Arc<SharedPose>>>,
    ring: Arc<Mutex<VecDeque<PoseEvent>>>,
    ring_span: Duration,
    next_sequence: u64,
    last_connection: Option<u64>,
    last_good: Option<Estimate>,
    last_sequence: Arc<std::sync::atomic::AtomicU64>,
    writer: Option<crate::store::writer::Writer>,
    recording: watch::Receiver<Option<i64>>,
    /// Channels flagged in the previous sample, to record faults when they start.
    flagged: [bool; 4],
    /// The IMU's latest reading, if the joint has an IMU.
    imu: Option<watch::Receiver<Option<bellows_device::imu::ImuReading>>>,
    /// What the controller reads.
    feedback: watch::Sender<Option<Feedback>>,
    /// Setpoint and pressures while controlled.
    control_record: watch::Receiver<Option<ControlRecord>>,
    /// What was last commanded through this server, from any source.
    control: Arc<JointControl>,
    /// The link, for the outputs the bridge acknowledged.
    link: Link,
    /// Regulator scaling, to turn acknowledged DAC counts back into pascals.
    regulators: bellows_device::regulator::RegulatorConfig,
    /// What the link did on its own (reboots, re-configurations, restarts), for the run log.
    link_events: Option<broadcast::Receiver<bellows_device::link::LinkEvent>>,
    clock: SharedClock,
}

impl Pipeline {
    async fn run(mut self, cancel: CancellationToken) {
        loop {
            let sample = tokio::select! {
                _ = cancel.cancelled() => return,
                e = async { self.link_events.as_mut()?.recv().await.into() }, if self.link_events.is_some() => {
                    match e {
                        Some(Ok(e)) => {
                            info!(joint = %self.name, kind = e.kind, detail = %e.detail, "device event");
                            self.event(e.kind, e.detail);
                        }
                        Some(Err(broadcast::error::RecvError::Lagged(n))) => {
                            warn!(joint = %self.name, missed = n, "device events were missed; the joint's counters still count them");
                        }
                        // The link is gone: nothing more will come.
                        Some(Err(broadcast::error::RecvError::Closed)) | None => self.link_events = None,
                    }
                    continue;
                }
                r = self.samples.recv() => r,
            };
            match sample {
                Ok(s) => self.on_sample(s),
                Err(broadcast::error::RecvError::Lagged(n)) => {
                    // The pipeline itself fell behind the link: those samples are lost to everyone.
                    warn!(joint = %self.name, lost = n, "estimation pipeline lagged");
                    let first = self.next_sequence;
                    self.next_sequence += n;
                    self.publish(PoseEvent::Gap { first, last: self.next_sequence - 1, reason: "server pipeline lagged" });
                }
                Err(broadcast::error::RecvError::Closed) => return,
            }
        }
    }

    /// The IMU quaternion (x, y, z, w) if a reading is fresh (at most 100 ms old), else NaN.
    fn imu_now(&self) -> [f64; 4] {
        let Some(rx) = &self.imu else { return [f64::NAN; 4] };
        let r = *rx.borrow();
        match r {
            Some(r) if self.clock.wall().duration_since(r.received).is_ok_and(|age| age < Duration::from_millis(100)) => {
                let q = r.orientation;
                [q.i, q.j, q.k, q.w]
            }
            _ => [f64::NAN; 4],
        }
    }

    /// Records an event on the run being recorded, if any (never waits on the writer).
    fn event(&self, kind: &'static str, detail: String) {
        if let (Some(w), Some(run)) = (&self.writer, *self.recording.borrow()) {
            let w = w.clone();
            let t = self.clock.now_us();
            tokio::spawn(async move { w.event(run, t, kind, &detail).await });
        }
    }

    fn publish(&mut self, ev: PoseEvent) {
        self.last_sequence.store(ev.last_sequence(), std::sync::atomic::Ordering::Relaxed);
        if let Ok(mut ring) = self.ring.lock() {
            ring.push_back(ev.clone());
            // Keep the ring to its span: at the joint's rate, the last `ring_span` of poses.
            let cap = (self.ring_span.as_secs_f64() * 2000.0) as usize;
            while ring.len() > cap.max(16) {
                ring.pop_front();
            }
        }
        // No subscribers is fine.
        let _ = self.events.send(ev);
    }

    fn on_sample(&mut self, s: LinkSample) {
        // Sequence numbers follow the bridge's: lost samples leave a gap, and
        // a reconnection (whose loss is unknown) is marked as one.
        if self.last_connection.is_some_and(|c| c != s.connection) {
            let at = self.next_sequence;
            self.next_sequence += 1;
            self.publish(PoseEvent::Gap { first: at, last: at, reason: "device reconnected" });
            self.event("reconnect", format!("device reconnected; sequence {at} marks the gap"));
        }
        // Sensor faults are recorded when they begin, not on every sample.
        for ch in 0..4 {
            let q = s.channels[ch].quality;
            let bad = q.rejects();
            if bad && !self.flagged[ch] {
                self.event("sensor_fault", format!("channel {ch}: {}", q.rejecting_names().join(",")));
            }
            self.flagged[ch] = bad;
        }
        self.last_connection = Some(s.connection);
        if s.lost_before > 0 {
            let first = self.next_sequence;
            self.next_sequence += s.lost_before;
            self.publish(PoseEvent::Gap { first, last: self.next_sequence - 1, reason: "samples lost on the serial link" });
        }
        let sequence = self.next_sequence;
        self.next_sequence += 1;
        let _ = self.raw.send((sequence, s));
        let judged = self.judge(sequence, &s);
        self.feedback.send_replace(Some(judged.feedback(self.link_epoch.0 + Duration::from_secs_f64(s.received_s.max(0.0)))));
        // Raw data is always recorded, estimate or not, so a run can be re-estimated later.
        if let (Some(w), Some(run)) = (&self.writer, *self.recording.borrow()) {
            w.sample(run, judged.record, s.lost_before);
        }
        let Some(pose) = SharedPose::judged(judged) else { return };
        let pose = Arc::new(pose);
        self.latest.send_replace(Some(Arc::clone(&pose)));
        self.publish(PoseEvent::Pose(pose));
    }

    /// The judgement of one sample, with what the pipeline knows beside it:
    /// the times, the IMU, what was commanded and acknowledged.
    fn judge(&mut self, sequence: u64, s: &LinkSample) -> crate::sample::JudgedSample {
        let cal = self.calibration.borrow().clone();
        let control = *self.control_record.borrow();
        let us = |t: SystemTime| bellows_device::clock::unix_us(t) as i64;
        let at = crate::sample::Observed {
            sequence,
            epoch: self.epoch,
            acquired_us: us(self.link_epoch.1 + Duration::from_secs_f64(s.acquired_s.max(0.0))),
            host_us: us(self.clock.wall()),
            imu: self.imu_now(),
            setpoint_rad: control.map_or([f64::NAN; 2], |c| c.setpoint_rad),
            // Commanded from any source (a session, open-loop pressures, a
            // capture, the safe state), held until the next command.
            pressures_pa: control.map(|c| c.pressures_pa).or_else(|| self.control.commanded()).unwrap_or([f64::NAN; 4]),
            pressures_ack_pa: self.link.acknowledged_counts().map_or([f64::NAN; 4], |c| self.regulators.pressures_pa(c)),
        };
        let shape = crate::sample::JointShape { h_m: self.h_m, arm_length_m: self.arm_length_m };
        let (judged, failure) = crate::sample::judge(s, at, &cal, shape, &mut self.last_good);
        if let Some(e) = failure {
            debug!(joint = %self.name, sequence, error = %e, "estimate failed; the pose is held");
        }
        judged
    }
}

impl JointRuntime {
    /// Commands `safe` and reports what the bridge acknowledged. When it does not
    /// (link down, bridge stalled), the state is unknown: what the bridge's own
    /// output watchdog does then is said, not assumed to have happened.
    pub async fn apply_safe_state(&self, safe: [f64; 4]) -> SafeOutcome {
        let j = self;
        let regulators = &j.config().regulators;
        match j.link().set_pressures_pa(safe).await {
            Ok(w) => {
                let p = regulators.pressures_pa(w.counts);
                j.control().set_commanded(p);
                SafeOutcome { acknowledged_pa: Some(p), detail: format!("acknowledged by the bridge: DAC counts {:?}", w.counts) }
            }
            Err(e) => {
                let watchdog = regulators.pressures_pa(regulators.safe_counts()).map(|p| (p / 1e3).round());
                tracing::warn!(joint = %j.config().name, error = %e, "the bridge did not acknowledge the safe state");
                SafeOutcome {
                    acknowledged_pa: None,
                    detail: format!(
                        "unknown: the bridge did not acknowledge the safe state ({e}); a bridge that is running sets its \
                         watchdog's safe outputs, {watchdog:?} kPa, once the host has been silent for {} ms, and a stalled \
                         one keeps the outputs it had",
                        j.link().watchdog_timeout().as_millis()
                    ),
                }
            }
        }
    }
}
