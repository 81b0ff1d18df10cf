//! The link to one bridge: a task that owns the serial port.
//!
//! Commands come in on a bounded `mpsc` with `oneshot` replies; samples go
//! out on a `broadcast` (for streams; a lagging receiver is told how many it
//! missed, it never slows the link) and a `watch` (the latest). The state
//! (connecting, connected, reconnecting, failed) is a `watch` too, with the
//! reason. The task survives unplugging: a read error, end of file or silence
//! past [`LinkConfig::silence_timeout`] closes the port; it reopens the *path*
//! with backoff (so `/dev/serial/by-id/…` names and symlinks follow a
//! re-enumerated device), re-identifies, reconfigures the chip and resumes
//! streaming. A sample is stamped once, where it enters the host.

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::sync::{broadcast, mpsc, oneshot, watch};
use tokio_serial::SerialStream;
use tokio_util::sync::CancellationToken;
use tracing::{debug, info, warn};

use crate::clock::{ClockSync, SharedClock};
use crate::error::DeviceError;
use crate::ldc1614::{self, ChannelReading, LdcConfig, RegisterBus};
use crate::protocol::message::{PROTOCOL_VERSION, error_code, reset_cause};
use crate::protocol::{BridgeMessage, FrameDecoder, HostMessage, encode_host};
use crate::regulator::RegulatorConfig;

/// Everything the link needs to know, validated before use.
#[derive(Debug, Clone)]
pub struct LinkConfig {
    /// Serial device path (a symlink or /dev/serial/by-id/… name is fine).
    pub path: PathBuf,
    /// Baud rate: the reference firmware's 1 000 000 (an exact divisor at 16 MHz;
    /// docs/hardware.md). A USB-CDC bridge ignores it; 1 kHz needs ≥ 350 000.
    pub baud: u32,
    /// Chip configuration written at every (re)connection. Its IDRIVE codes
    /// are used as they are: drive-current calibration is a bring-up step run
    /// only on request ([`Link::calibrate_drive`]), because changing IDRIVE
    /// shifts the output codes (DS-A §8.1.5).
    pub ldc: LdcConfig,
    /// The LDC1614's 7-bit I²C address: 0x2A with ADDR low, 0x2B with ADDR high.
    pub i2c_address: u8,
    /// Total tank capacitance per channel as the host believes it, farads.
    pub tank_capacitance_f: [f64; 4],
    /// Regulator scaling and limits.
    pub regulators: RegulatorConfig,
    /// Bridge output watchdog: silence after which it goes safe.
    pub watchdog_timeout: Duration,
    /// Interval of heartbeats to the bridge.
    pub heartbeat_interval: Duration,
    /// Silence from the bridge after which the link is considered lost.
    pub silence_timeout: Duration,
    /// Time to wait for each reply.
    pub request_timeout: Duration,
    /// Attempts per request.
    pub request_attempts: u32,
    /// First reconnection delay; doubles up to `backoff_max`.
    pub backoff_min: Duration,
    /// Longest reconnection delay.
    pub backoff_max: Duration,
    /// Capacity of the sample broadcast.
    pub sample_buffer: usize,
    /// After an open that reset the board (docs/hardware.md, "DTR"): how
    /// long the host writes nothing unless a Boot frame comes first. An
    /// Arduino's bootloader reads what arrives while it runs, and Optiboot
    /// 4.4 takes a stray 'd' and three bytes for a flash write.
    pub boot_quiet: Duration,
    /// After an open: how long Identify is sent, every `request_timeout`,
    /// before the attempt counts as failed. The port stays open for all of it.
    pub boot_timeout: Duration,
    /// The clock the link waits on and stamps samples with.
    pub clock: SharedClock,
}

impl LinkConfig {
    /// Defaults for a bridge on `path`.
    pub fn new(path: impl Into<PathBuf>) -> Self {
        LinkConfig {
            path: path.into(),
            baud: 1_000_000,
            ldc: LdcConfig::default(),
            i2c_address: ldc1614::registers::I2C_ADDRESS_LOW,
            // 100 pF capacitor + the LDC1614's 4 pF input capacitance.
            tank_capacitance_f: [104e-12; 4],
            regulators: RegulatorConfig::default(),
            watchdog_timeout: Duration::from_millis(250),
            heartbeat_interval: Duration::from_millis(50),
            silence_timeout: Duration::from_millis(500),
            request_timeout: Duration::from_millis(200),
            request_attempts: 3,
            backoff_min: Duration::from_millis(100),
            backoff_max: Duration::from_secs(2),
            sample_buffer: 4096,
            boot_quiet: Duration::from_millis(1600),
            boot_timeout: Duration::from_millis(4000),
            clock: crate::clock::real(),
        }
    }

    /// Checks the configuration.
    pub fn validate(&self) -> Result<(), DeviceError> {
        self.ldc.validate()?;
        self.regulators.validate()?;
        if ![ldc1614::registers::I2C_ADDRESS_LOW, ldc1614::registers::I2C_ADDRESS_HIGH].contains(&self.i2c_address) {
            return Err(DeviceError::InvalidArgument(format!("I²C address {:#04x} is not an LDC1614's (0x2a or 0x2b)", self.i2c_address)));
        }
        if let Some(c) = self.tank_capacitance_f.iter().find(|c| !c.is_finite() || **c <= 0.0) {
            return Err(DeviceError::InvalidArgument(format!("tank capacitance {c} F must be positive")));
        }
        let ms = self.watchdog_timeout.as_millis();
        if !(10..=60_000).contains(&ms) {
            return Err(DeviceError::InvalidArgument(format!("watchdog timeout {ms} ms must be 10 ms to 60 s")));
        }
        if self.heartbeat_interval >= self.watchdog_timeout {
            return Err(DeviceError::InvalidArgument("heartbeat interval must be shorter than the watchdog timeout".into()));
        }
        if self.boot_timeout > Duration::from_secs(60) || self.boot_quiet >= self.boot_timeout {
            return Err(DeviceError::InvalidArgument(format!(
                "boot quiet time {} ms must be shorter than the boot timeout {} ms, which is at most 60 s",
                self.boot_quiet.as_millis(),
                self.boot_timeout.as_millis()
            )));
        }
        if self.request_attempts == 0 || self.sample_buffer == 0 {
            return Err(DeviceError::InvalidArgument("request attempts and sample buffer must be at least 1".into()));
        }
        Ok(())
    }
}

/// What the bridge said about itself.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct BridgeInfo {
    /// Protocol version.
    pub protocol_version: u8,
    /// Firmware version.
    pub firmware: [u8; 3],
    /// Capability bits.
    pub capabilities: u32,
}

/// What the bridge's last Boot frame said.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct BootInfo {
    /// Firmware version.
    pub firmware: [u8; 3],
    /// [`reset_cause`] code.
    pub reset_cause: u8,
    /// The reset flags the firmware read (MCUSR's bits), 0 when cleared.
    pub reset_flags: u8,
    /// The firmware's own boot count since power-on.
    pub boot_count: u16,
}

impl BootInfo {
    /// The reset cause's name (`unknown` for a code this host does not know).
    pub fn cause_name(&self) -> &'static str {
        reset_cause::name(self.reset_cause).unwrap_or("unknown")
    }
}

/// Something the link did on its own that belongs in the run log.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LinkEvent {
    /// `bridge_rebooted`, `chip_reconfigured` or `bridge_restarted`.
    pub kind: &'static str,
    /// What happened, in words.
    pub detail: String,
}

/// State of the link, with the reason when it is not connected.
#[derive(Debug, Clone, PartialEq)]
pub enum LinkState {
    /// Opening the port for the first time.
    Connecting,
    /// Streaming.
    Connected(BridgeInfo),
    /// Lost; trying again.
    Reconnecting {
        /// Why the last attempt or connection ended.
        reason: String,
        /// Attempts since the link was last up.
        attempt: u32,
    },
    /// A fault that retrying cannot fix (wrong chip, wrong protocol); waits for a reconnect request.
    Failed {
        /// What is wrong.
        reason: String,
    },
    /// The link was shut down.
    Stopped,
}

/// One sample as the host received it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LinkSample {
    /// The bridge's sample counter.
    pub bridge_seq: u32,
    /// Samples this link has received, across reconnects.
    pub link_seq: u64,
    /// Samples the bridge sent before this one that never arrived (same connection).
    pub lost_before: u64,
    /// Connection generation (increments at every reconnection).
    pub connection: u64,
    /// Bridge timestamp, unwrapped, µs.
    pub bridge_time_us: u64,
    /// Acquisition time on the link's clock (seconds since [`Link::epoch`]), from the clock mapping.
    pub acquired_s: f64,
    /// Arrival time on the same clock.
    pub received_s: f64,
    /// STATUS as read with the sample.
    pub status: u16,
    /// The four channels.
    pub channels: [ChannelReading; 4],
}

/// A regulator command the bridge acknowledged.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct OutputsWritten {
    /// DAC counts sent.
    pub counts: [u16; 4],
    /// When the frame was written to the serial port.
    pub written: Instant,
}

/// A queued regulator command's outcome, to be collected later.
#[derive(Debug)]
pub struct PendingOutputs(oneshot::Receiver<Result<OutputsWritten, DeviceError>>);

impl PendingOutputs {
    /// The outcome if it has arrived.
    pub fn try_take(&mut self) -> Option<Result<OutputsWritten, DeviceError>> {
        match self.0.try_recv() {
            Ok(r) => Some(r),
            Err(oneshot::error::TryRecvError::Empty) => None,
            Err(oneshot::error::TryRecvError::Closed) => Some(Err(DeviceError::NotConnected("link dropped the request".into()))),
        }
    }
}

/// Counters, updated by the link task and read by anyone.
#[derive(Debug, Default)]
pub struct LinkCounters {
    /// Samples received.
    pub samples: AtomicU64,
    /// Frames dropped for a CRC mismatch.
    pub crc_errors: AtomicU64,
    /// Frames dropped as malformed or oversize.
    pub malformed: AtomicU64,
    /// Gaps in the bridge's sample sequence.
    pub sequence_gaps: AtomicU64,
    /// Samples lost in those gaps.
    pub samples_lost: AtomicU64,
    /// Conversion sets the bridge reported it never read.
    pub bridge_overflows: AtomicU64,
    /// Times the link came back after a loss.
    pub reconnects: AtomicU64,
    /// Times the bridge's output watchdog fired.
    pub watchdog_trips: AtomicU64,
    /// I²C failures the bridge reported on its own reads (Error I2C, seq 0).
    pub i2c_errors: AtomicU64,
    /// I²C bus recoveries the bridge reported (Error I2C_BUS_RECOVERED).
    pub bus_recoveries: AtomicU64,
    /// Boot frames received from the bridge.
    pub boots: AtomicU64,
    /// Boot frames in mid-session: the bridge rebooted and was set up again.
    pub bridge_reboots: AtomicU64,
    /// Times the chip was re-configured after the bridge saw no data-ready edge.
    pub chip_reconfigures: AtomicU64,
    /// Times streaming was started again on a bridge that had stopped it
    /// while it still answered.
    pub bridge_restarts: AtomicU64,
}

/// A snapshot of [`LinkCounters`].
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct CountersSnapshot {
    /// Samples received.
    pub samples: u64,
    /// CRC errors.
    pub crc_errors: u64,
    /// Malformed frames.
    pub malformed: u64,
    /// Sequence gaps.
    pub sequence_gaps: u64,
    /// Samples lost.
    pub samples_lost: u64,
    /// Bridge overflows.
    pub bridge_overflows: u64,
    /// Reconnections.
    pub reconnects: u64,
    /// Watchdog trips.
    pub watchdog_trips: u64,
    /// I²C failures on the bridge's own reads.
    pub i2c_errors: u64,
    /// I²C bus recoveries.
    pub bus_recoveries: u64,
    /// Boot frames received.
    pub boots: u64,
    /// Bridge reboots noticed in mid-session.
    pub bridge_reboots: u64,
    /// Chip re-configurations after NO_DATA_READY.
    pub chip_reconfigures: u64,
    /// Streams started again on a bridge that had stopped streaming.
    pub bridge_restarts: u64,
}

impl LinkCounters {
    /// Reads every counter.
    pub fn snapshot(&self) -> CountersSnapshot {
        let r = |a: &AtomicU64| a.load(Ordering::Relaxed);
        CountersSnapshot {
            samples: r(&self.samples),
            crc_errors: r(&self.crc_errors),
            malformed: r(&self.malformed),
            sequence_gaps: r(&self.sequence_gaps),
            samples_lost: r(&self.samples_lost),
            bridge_overflows: r(&self.bridge_overflows),
            reconnects: r(&self.reconnects),
            watchdog_trips: r(&self.watchdog_trips),
            i2c_errors: r(&self.i2c_errors),
            bus_recoveries: r(&self.bus_recoveries),
            boots: r(&self.boots),
            bridge_reboots: r(&self.bridge_reboots),
            chip_reconfigures: r(&self.chip_reconfigures),
            bridge_restarts: r(&self.bridge_restarts),
        }
    }
}

enum Command {
    SetPressures([f64; 4], oneshot::Sender<Result<OutputsWritten, DeviceError>>),
    WriteRegister(u8, u16, oneshot::Sender<Result<(), DeviceError>>),
    ReadRegister(u8, oneshot::Sender<Result<u16, DeviceError>>),
    Reconfigure(Box<LdcConfig>, oneshot::Sender<Result<(), DeviceError>>),
    CalibrateDrive(oneshot::Sender<Result<[u16; 4], DeviceError>>),
    ReadDac(oneshot::Sender<Result<crate::dac::DacReadback, DeviceError>>),
    PersistDacSafe(oneshot::Sender<Result<crate::dac::DacReadback, DeviceError>>),
    ScanBus(oneshot::Sender<Result<BusScan, DeviceError>>),
    SetRest([f64; 4], oneshot::Sender<Result<(), DeviceError>>),
    Reconnect,
}

/// Which of the bridge's expected I²C addresses acknowledged.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub struct BusScan {
    /// An LDC1614 with ADDR low (0x2A) answered.
    pub ldc_0x2a: bool,
    /// An LDC1614 with ADDR high (0x2B) answered.
    pub ldc_0x2b: bool,
    /// The DAC answered at `dac_address`.
    pub dac: bool,
    /// The DAC's 7-bit address the firmware was built for.
    pub dac_address: u8,
}

/// Handle to a running link.
#[derive(Clone)]
pub struct Link {
    commands: mpsc::Sender<Command>,
    samples: broadcast::Sender<LinkSample>,
    latest: watch::Receiver<Option<LinkSample>>,
    state: watch::Receiver<LinkState>,
    ldc: watch::Receiver<LdcConfig>,
    counters: Arc<LinkCounters>,
    epoch: Instant,
    watchdog_timeout: Duration,
    acknowledged: watch::Receiver<Option<[u16; 4]>>,
    monitors: watch::Receiver<Option<[u16; 4]>>,
    boot: watch::Receiver<Option<BootInfo>>,
    events: broadcast::Sender<LinkEvent>,
    scope: watch::Receiver<Option<crate::protocol::StatusScope>>,
    rest: Arc<std::sync::Mutex<[f64; 4]>>,
}

impl Link {
    /// Starts the link task. It runs until `cancel` fires or every handle is
    /// dropped, and leaves the outputs in the safe state when it stops.
    pub fn spawn(config: LinkConfig, cancel: CancellationToken) -> Result<Link, DeviceError> {
        config.validate()?;
        let (cmd_tx, cmd_rx) = mpsc::channel(64);
        let (sample_tx, _) = broadcast::channel(config.sample_buffer);
        let (latest_tx, latest) = watch::channel(None);
        let (state_tx, state) = watch::channel(LinkState::Connecting);
        let (ldc_tx, ldc) = watch::channel(config.ldc);
        let counters = Arc::new(LinkCounters::default());
        let epoch = config.clock.now();
        let watchdog_timeout = config.watchdog_timeout;
        let (ack_tx, acknowledged) = watch::channel(None);
        let (monitors_tx, monitors) = watch::channel(None);
        let (boot_tx, boot) = watch::channel(None);
        let (scope_tx, scope) = watch::channel(None);
        let rest = Arc::new(std::sync::Mutex::new(config.regulators.safe_pa));
        let (events, _) = broadcast::channel(64);
        let task = LinkTask {
            boot: Arc::new(boot_tx),
            scope: Arc::new(scope_tx),
            events: events.clone(),
            acknowledged: ack_tx,
            monitors: Arc::new(monitors_tx),
            config,
            commands: cmd_rx,
            samples: sample_tx.clone(),
            latest: latest_tx,
            state: state_tx,
            ldc: ldc_tx,
            counters: Arc::clone(&counters),
            epoch,
            cancel,
            link_seq: 0,
            connection: 0,
            tx_seq: 0,
            after_reboot: false,
        };
        tokio::spawn(task.run());
        Ok(Link {
            commands: cmd_tx,
            samples: sample_tx,
            latest,
            state,
            ldc,
            counters,
            epoch,
            watchdog_timeout,
            acknowledged,
            monitors,
            boot,
            events,
            scope,
            rest,
        })
    }

    /// The rest state the bridge's output watchdog applies, pascals.
    pub fn rest_pa(&self) -> [f64; 4] {
        *self.rest.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// The bridge's last Boot frame (kept across reconnections); `None`
    /// before one, or for a firmware that sends none.
    pub fn boot(&self) -> Option<BootInfo> {
        *self.boot.borrow()
    }

    /// A receiver of the link's own events (reboots noticed, chips
    /// re-configured, streams restarted) from now on.
    pub fn subscribe_events(&self) -> broadcast::Receiver<LinkEvent> {
        self.events.subscribe()
    }

    /// A receiver of every sample from now on.
    pub fn subscribe(&self) -> broadcast::Receiver<LinkSample> {
        self.samples.subscribe()
    }

    /// The latest sample.
    pub fn latest(&self) -> watch::Receiver<Option<LinkSample>> {
        self.latest.clone()
    }

    /// The link's state.
    pub fn state(&self) -> watch::Receiver<LinkState> {
        self.state.clone()
    }

    /// The chip configuration in force.
    pub fn ldc_config(&self) -> LdcConfig {
        *self.ldc.borrow()
    }

    /// Counters.
    pub fn counters(&self) -> CountersSnapshot {
        self.counters.snapshot()
    }

    /// The DAC counts the bridge last acknowledged on this connection; `None`
    /// before the first acknowledgement, and from the moment a connection is
    /// lost (the bridge's watchdog may have acted since).
    pub fn acknowledged_counts(&self) -> Option<[u16; 4]> {
        *self.acknowledged.borrow()
    }

    /// The regulators' monitor readings (16-bit ADC counts) from the
    /// bridge's last status frame on this connection; `None` before one, and
    /// from the moment a connection is lost.
    pub fn monitor_counts(&self) -> Option<[u16; 4]> {
        *self.monitors.borrow()
    }

    /// The bridge's output watchdog timeout this link configures.
    pub fn watchdog_timeout(&self) -> Duration {
        self.watchdog_timeout
    }

    /// The instant that sample times count from.
    pub fn epoch(&self) -> Instant {
        self.epoch
    }

    async fn call<T>(&self, make: impl FnOnce(oneshot::Sender<Result<T, DeviceError>>) -> Command) -> Result<T, DeviceError> {
        let (tx, rx) = oneshot::channel();
        self.commands.send(make(tx)).await.map_err(|_| DeviceError::NotConnected("link stopped".into()))?;
        rx.await.map_err(|_| DeviceError::NotConnected("link dropped the request".into()))?
    }

    /// Commands the four regulators (pascals, clamped to the limits); returns
    /// the DAC counts sent and when they were written, once the bridge acknowledged.
    pub async fn set_pressures_pa(&self, pressures: [f64; 4]) -> Result<OutputsWritten, DeviceError> {
        self.call(|tx| Command::SetPressures(pressures, tx)).await
    }

    /// Queues a regulator command without waiting for it: for loops that must
    /// not stall on the bridge's acknowledgement. The result arrives in the
    /// returned [`PendingOutputs`]. Fails at once if the link's queue is full.
    pub fn try_set_pressures_pa(&self, pressures: [f64; 4]) -> Result<PendingOutputs, DeviceError> {
        let (tx, rx) = oneshot::channel();
        self.commands.try_send(Command::SetPressures(pressures, tx)).map_err(|e| match e {
            mpsc::error::TrySendError::Full(_) => DeviceError::Timeout("the link's command queue is full"),
            mpsc::error::TrySendError::Closed(_) => DeviceError::NotConnected("link stopped".into()),
        })?;
        Ok(PendingOutputs(rx))
    }

    /// Writes an LDC1614 register through the passthrough.
    pub async fn write_register(&self, addr: u8, value: u16) -> Result<(), DeviceError> {
        self.call(|tx| Command::WriteRegister(addr, value, tx)).await
    }

    /// Reads an LDC1614 register through the passthrough.
    pub async fn read_register(&self, addr: u8) -> Result<u16, DeviceError> {
        self.call(|tx| Command::ReadRegister(addr, tx)).await
    }

    /// Validates and applies a new chip configuration (kept across reconnects).
    pub async fn reconfigure(&self, ldc: LdcConfig) -> Result<(), DeviceError> {
        ldc.validate()?;
        self.call(|tx| Command::Reconfigure(Box::new(ldc), tx)).await
    }

    /// Runs the chip's drive-current calibration once (DS-A §8.1.5.2), applies
    /// the IDRIVE codes it found, resumes streaming, and returns them. The
    /// codes are kept across reconnects; the calibration itself is never re-run.
    /// Make it with the coils at their farthest from their targets (the joint
    /// straight and unpressurised): the caller's job.
    pub async fn calibrate_drive(&self) -> Result<[u16; 4], DeviceError> {
        self.call(Command::CalibrateDrive).await
    }

    /// Moves the rest state the bridge's output watchdog applies (pascals,
    /// uniform) and sends it to the bridge now; kept across reconnections.
    pub async fn set_rest_pa(&self, pressures: [f64; 4]) -> Result<(), DeviceError> {
        self.call(|tx| Command::SetRest(pressures, tx)).await?;
        *self.rest.lock().unwrap_or_else(|p| p.into_inner()) = pressures;
        Ok(())
    }

    /// The MCP4728's 24 bytes, read back now, decoded.
    pub async fn read_dac(&self) -> Result<crate::dac::DacReadback, DeviceError> {
        self.call(Command::ReadDac).await
    }

    /// Writes the vented state to the DAC's outputs and EEPROM, so that a
    /// power-up before the firmware runs is vented too; the read-back after.
    /// An EEPROM has a limited number of writes: this is a bring-up step.
    pub async fn persist_dac_safe(&self) -> Result<crate::dac::DacReadback, DeviceError> {
        self.call(Command::PersistDacSafe).await
    }

    /// Which of 0x2A, 0x2B and the DAC's address acknowledge. Streaming
    /// stops for the scan (a few hundred µs) and starts again.
    pub async fn scan_bus(&self) -> Result<BusScan, DeviceError> {
        self.call(Command::ScanBus).await
    }

    /// What the bridge's last status frame on this connection said of its
    /// bus and INTB; `None` before one, from a firmware that does not send
    /// it, and from the moment a connection is lost.
    pub fn scope(&self) -> Option<crate::protocol::StatusScope> {
        *self.scope.borrow()
    }

    /// Drops the connection and connects again (also leaves the failed state).
    pub async fn reconnect(&self) -> Result<(), DeviceError> {
        self.commands.send(Command::Reconnect).await.map_err(|_| DeviceError::NotConnected("link stopped".into()))
    }
}

struct LinkTask {
    config: LinkConfig,
    commands: mpsc::Receiver<Command>,
    samples: broadcast::Sender<LinkSample>,
    latest: watch::Sender<Option<LinkSample>>,
    state: watch::Sender<LinkState>,
    ldc: watch::Sender<LdcConfig>,
    counters: Arc<LinkCounters>,
    epoch: Instant,
    cancel: CancellationToken,
    link_seq: u64,
    connection: u64,
    /// The next frame sequence number, carried across connections.
    tx_seq: u16,
    /// The next set-up follows a reboot in mid-session (not a reconnection).
    after_reboot: bool,
    /// DAC counts the bridge acknowledged on this connection.
    acknowledged: watch::Sender<Option<[u16; 4]>>,
    /// The monitor readings of the bridge's last status frame on this connection.
    monitors: Arc<watch::Sender<Option<[u16; 4]>>>,
    /// The bridge's last Boot frame.
    boot: Arc<watch::Sender<Option<BootInfo>>>,
    /// The scope fields of the bridge's last status frame on this connection.
    scope: Arc<watch::Sender<Option<crate::protocol::StatusScope>>>,
    events: broadcast::Sender<LinkEvent>,
}

/// How a session ended without an error.
enum SessionEnd {
    Cancelled,
    ReconnectRequested,
    /// A Boot frame in mid-session: the bridge restarted and must be set up
    /// again, on the same open port.
    Rebooted(BootInfo),
}

fn is_permanent(e: &DeviceError) -> bool {
    matches!(
        e,
        DeviceError::WrongDevice { .. }
            | DeviceError::ProtocolVersion { .. }
            | DeviceError::InvalidConfig(_)
            | DeviceError::NoChipAt { .. }
            | DeviceError::MissingChannels { .. }
    )
}

impl LinkTask {
    async fn run(mut self) {
        let mut attempt = 0u32;
        let mut backoff = self.config.backoff_min;
        loop {
            if self.cancel.is_cancelled() {
                break;
            }
            let result = self.session().await;
            match result {
                Ok(SessionEnd::Cancelled) => break,
                // A session acts on a reboot itself; none ends with one.
                Ok(SessionEnd::ReconnectRequested | SessionEnd::Rebooted(_)) => {
                    attempt = 0;
                    backoff = self.config.backoff_min;
                    self.state.send_replace(LinkState::Reconnecting { reason: "reconnect requested".into(), attempt: 0 });
                    // The port closed: a pause before it opens again, as a person
                    // unplugging would leave, so that the device sees the close.
                    tokio::select! {
                        () = self.config.clock.sleep(self.config.backoff_min) => {}
                        _ = self.cancel.cancelled() => break,
                    }
                }
                Err(e) if is_permanent(&e) => {
                    warn!(port = %self.config.path.display(), error = %e, "bridge link failed");
                    self.state.send_replace(LinkState::Failed { reason: e.to_string() });
                    // Wait for a reconnect request (configuration fixed) or shutdown.
                    loop {
                        tokio::select! {
                            _ = self.cancel.cancelled() => {
                                self.state.send_replace(LinkState::Stopped);
                                return;
                            }
                            cmd = self.commands.recv() => match cmd {
                                None => return,
                                Some(Command::Reconnect) => break,
                                Some(Command::Reconfigure(cfg, reply)) => {
                                    self.config.ldc = *cfg;
                                    self.ldc.send_replace(*cfg);
                                    let _ = reply.send(Ok(()));
                                    break;
                                }
                                Some(other) => reject(other, "link failed"),
                            }
                        }
                    }
                    attempt = 0;
                }
                Err(e) => {
                    attempt += 1;
                    let reason = e.to_string();
                    debug!(port = %self.config.path.display(), attempt, %reason, "bridge link down");
                    self.state.send_replace(LinkState::Reconnecting { reason, attempt });
                    let mut sleep = self.config.clock.sleep(backoff);
                    // Commands during the backoff fail fast instead of waiting.
                    loop {
                        tokio::select! {
                            _ = &mut sleep => break,
                            _ = self.cancel.cancelled() => break,
                            cmd = self.commands.recv() => match cmd {
                                None => return,
                                Some(Command::Reconnect) => break,
                                Some(other) => reject(other, "reconnecting"),
                            }
                        }
                    }
                    backoff = (backoff * 2).min(self.config.backoff_max);
                }
            }
        }
        self.state.send_replace(LinkState::Stopped);
    }

    /// The state of a connection on a port just opened (at `clock`'s now).
    fn connection_on(&self, port: SerialStream, path: String, clock: SharedClock) -> Conn {
        let opened = clock.now();
        Conn {
            port,
            path,
            decoder: FrameDecoder::new(),
            // Numbering goes on across connections, so that replies still in
            // flight from the last one cannot match this one's requests.
            tx_seq: self.tx_seq,
            replies: Vec::new(),
            sync: ClockSync::new(),
            expected_bridge_seq: None,
            last_frame_seq: None,
            last_rx: opened,
            last_write: opened,
            request_timeout: self.config.request_timeout,
            attempts: self.config.request_attempts,
            sink: SampleSink {
                samples: self.samples.clone(),
                latest: self.latest.clone(),
                counters: Arc::clone(&self.counters),
                epoch: self.epoch,
                ldc: self.config.ldc,
                tank: self.config.tank_capacitance_f,
                link_seq: self.link_seq,
                connection: self.connection,
                streaming: false,
                upper_channels: UpperChannels::default(),
                monitors: Arc::clone(&self.monitors),
                scope: Arc::clone(&self.scope),
                last_stream_sign: opened,
            },
            boot: None,
            boot_watch: Arc::clone(&self.boot),
            chip_silent: false,
            clock,
        }
    }

    async fn session(&mut self) -> Result<SessionEnd, DeviceError> {
        let path = self.config.path.display().to_string();
        let builder = tokio_serial::new(path.clone(), self.config.baud);
        let port = SerialStream::open(&builder).map_err(|e| DeviceError::Serial { path: path.clone(), source: e.into() })?;
        let clock = Arc::clone(&self.config.clock);
        let opened = clock.now();
        // HUPCL still set: the last close dropped DTR, so this open reset an
        // Arduino (crate::tty). Cleared now, so that no later reconnection
        // to this device resets it.
        let fd = std::os::fd::AsRawFd::as_raw_fd(&port);
        let reset_expected = crate::tty::hupcl(fd).unwrap_or(true);
        if reset_expected && let Err(e) = crate::tty::set_hupcl(fd, false) {
            warn!(port = %path, error = %e, "could not clear HUPCL: every reconnection will reset the board");
        }
        debug!(port = %path, reset_expected, "port open");
        let mut conn = self.connection_on(port, path, clock);
        let mut quiet_until = reset_expected.then(|| opened + self.config.boot_quiet);
        let mut identify_until = opened + self.config.boot_timeout;
        let result = loop {
            match self.drive(&mut conn, quiet_until, identify_until).await {
                Ok(SessionEnd::Rebooted(boot)) => {
                    self.counters.bridge_reboots.fetch_add(1, Ordering::Relaxed);
                    let detail = format!(
                        "the bridge restarted (reset cause {}, boot {} since power-on, firmware {}.{}.{}); set up again",
                        boot.cause_name(),
                        boot.boot_count,
                        boot.firmware[0],
                        boot.firmware[1],
                        boot.firmware[2]
                    );
                    warn!(port = %conn.path, cause = boot.cause_name(), boot_count = boot.boot_count, "bridge rebooted in mid-session");
                    let _ = self.events.send(LinkEvent { kind: "bridge_rebooted", detail });
                    self.acknowledged.send_replace(None);
                    // It has booted: no quiet time, and Identify from now.
                    quiet_until = None;
                    identify_until = conn.clock.now() + self.config.boot_timeout;
                    self.connection += 1;
                    self.after_reboot = true;
                    conn.sink.connection = self.connection;
                }
                other => break other,
            }
        };
        // Whatever the outputs were, they are unknown once the connection is gone.
        conn.clock.link_closed();
        self.acknowledged.send_replace(None);
        self.monitors.send_replace(None);
        self.scope.send_replace(None);
        self.link_seq = conn.sink.link_seq;
        self.tx_seq = conn.tx_seq.wrapping_add(1000);
        if result.is_err() {
            self.connection += 1;
        }
        result
    }

    async fn drive(&mut self, conn: &mut Conn, quiet_until: Option<Instant>, identify_until: Instant) -> Result<SessionEnd, DeviceError> {
        let cancel = self.cancel.clone();
        let handshake = async {
            if let Some(until) = quiet_until {
                conn.await_boot(until).await?;
            }
            conn.identify(identify_until).await
        };
        let info = tokio::select! {
            r = handshake => r?,
            _ = cancel.cancelled() => return Ok(SessionEnd::Cancelled),
        };
        // A Boot frame before the Identify reply is this start's own.
        conn.boot = None;
        if info.protocol_version != PROTOCOL_VERSION {
            return Err(DeviceError::ProtocolVersion { found: info.protocol_version, expected: PROTOCOL_VERSION });
        }
        conn.request(&HostMessage::StopStream, "stop stream").await?;
        // The watchdog's rest state first: it holds whatever follows, a
        // board without its chip included.
        let safe = self.config.regulators.safe_counts();
        let timeout_ms = self.config.watchdog_timeout.as_millis().min(u128::from(u16::MAX)) as u16;
        conn.request(&HostMessage::ConfigureWatchdog { timeout_ms, safe_counts: safe }, "configure watchdog").await?;
        let address = self.config.i2c_address;
        conn.request(&HostMessage::SelectChip { i2c_address: address }, "select chip").await?;
        match ldc1614::check_identity(conn).await {
            Err(DeviceError::Refused { code: error_code::I2C, .. }) => return self.diagnose(conn, DeviceError::NoChipAt { address }).await,
            Err(e) if is_permanent(&e) => return self.diagnose(conn, e).await,
            r => r?,
        }
        info!(
            port = %conn.path,
            address = format_args!("{address:#04x}"),
            "LDC1614 identity read (an LDC1612 reads the same; channels 2 and 3 are checked once streaming)"
        );
        self.start_chip(conn).await?;
        // A set-up after a reboot is on the same connection of the port, not a reconnection.
        if self.connection > 0 && !std::mem::take(&mut self.after_reboot) {
            self.counters.reconnects.fetch_add(1, Ordering::Relaxed);
        }
        info!(port = %conn.path, firmware = ?info.firmware, "bridge connected");
        self.state.send_replace(LinkState::Connected(info));
        let mut next_heartbeat = conn.clock.now() + self.config.heartbeat_interval;
        let mut buf = [0u8; 4096];
        let mut recovery = Recovery::new(conn.clock.now());
        loop {
            if let Some(boot) = conn.boot.take() {
                return Ok(SessionEnd::Rebooted(boot));
            }
            self.recover(conn, &mut recovery).await?;
            let (silence, heartbeat) =
                (conn.clock.sleep_until(conn.last_rx + self.config.silence_timeout), conn.clock.sleep_until(next_heartbeat));
            tokio::select! {
                _ = self.cancel.cancelled() => {
                    self.leave_safe(conn, safe).await;
                    return Ok(SessionEnd::Cancelled);
                }
                n = conn.port.read(&mut buf) => {
                    let n = n.map_err(|e| DeviceError::Serial { path: conn.path.clone(), source: e })?;
                    if n == 0 {
                        return Err(DeviceError::Serial { path: conn.path.clone(), source: std::io::Error::from(std::io::ErrorKind::UnexpectedEof) });
                    }
                    conn.ingest(&buf[..n]);
                    if let Some(sets) = conn.sink.upper_channels.missing() {
                        return Err(DeviceError::MissingChannels { sets });
                    }
                }
                cmd = self.commands.recv() => {
                    if let Some(end) = self.on_command(conn, cmd).await? {
                        return Ok(end);
                    }
                }
                () = heartbeat => {
                    conn.send(&HostMessage::Heartbeat).await?;
                    next_heartbeat = conn.clock.now() + self.config.heartbeat_interval;
                }
                () = silence => {
                    return Err(DeviceError::NotConnected(format!("bridge silent for {} ms", self.config.silence_timeout.as_millis())));
                }
            }
        }
    }

    /// Leaves the joint safe at shutdown: outputs to the safe state,
    /// streaming off. It waits for the acknowledgement: bytes still in the
    /// pty or USB buffer when the port closes can be discarded, and this
    /// command must not be.
    async fn leave_safe(&mut self, conn: &mut Conn, safe: [u16; 4]) {
        match conn.request(&HostMessage::SetOutputs { counts: safe }, "safe outputs").await {
            Ok(_) => {
                self.acknowledged.send_replace(Some(safe));
            }
            Err(e) => warn!(port = %conn.path, error = %e, "could not confirm the safe state; the bridge watchdog will apply it"),
        }
        let _ = conn.request(&HostMessage::StopStream, "stop stream").await;
    }

    /// Carries out one command from the link's handle while streaming;
    /// `Some` when it ends the session.
    async fn on_command(&mut self, conn: &mut Conn, cmd: Option<Command>) -> Result<Option<SessionEnd>, DeviceError> {
        match cmd {
            None => return Ok(Some(SessionEnd::Cancelled)),
            Some(Command::Reconnect) => return Ok(Some(SessionEnd::ReconnectRequested)),
            Some(Command::SetPressures(p, reply)) => {
                let counts = self.config.regulators.counts(p);
                let r = conn
                    .request(&HostMessage::SetOutputs { counts }, "set outputs")
                    .await
                    .map(|_| OutputsWritten { counts, written: conn.last_write });
                if r.is_ok() {
                    self.acknowledged.send_replace(Some(counts));
                }
                let failed = r.is_err();
                let _ = reply.send(r);
                if failed {
                    return Err(DeviceError::Timeout("set outputs"));
                }
            }
            Some(Command::WriteRegister(a, v, reply)) => {
                let _ = reply.send(conn.write_register(a, v).await);
            }
            Some(Command::ReadRegister(a, reply)) => {
                let _ = reply.send(conn.read_register(a).await);
            }
            Some(Command::Reconfigure(cfg, reply)) => {
                let old = self.config.ldc;
                self.config.ldc = *cfg;
                let r = self.start_chip(conn).await;
                if r.is_err() {
                    self.config.ldc = old;
                    let _ = self.start_chip(conn).await;
                }
                let _ = reply.send(r);
            }
            Some(Command::ReadDac(reply)) => {
                let _ = reply.send(conn.read_dac().await);
            }
            Some(Command::SetRest(p, reply)) => {
                self.config.regulators.safe_pa = p;
                let safe = self.config.regulators.safe_counts();
                let timeout_ms = self.config.watchdog_timeout.as_millis().min(u128::from(u16::MAX)) as u16;
                let r =
                    conn.request(&HostMessage::ConfigureWatchdog { timeout_ms, safe_counts: safe }, "configure watchdog").await.map(|_| ());
                let _ = reply.send(r);
            }
            Some(Command::PersistDacSafe(reply)) => {
                let r = match conn.request(&HostMessage::PersistDacSafe, "persist the DAC's vented state").await {
                    Ok(_) => {
                        info!(port = %conn.path, "the DAC's EEPROM now holds the vented state");
                        self.acknowledged.send_replace(Some([0; 4]));
                        conn.read_dac().await
                    }
                    Err(DeviceError::Refused { code: error_code::DAC, detail, .. }) => {
                        Err(DeviceError::InvalidArgument(format!("the DAC did not take the vented state: {}", dac_problems(detail))))
                    }
                    Err(e) => Err(e),
                };
                let _ = reply.send(r);
            }
            Some(Command::ScanBus(reply)) => {
                let r = self.scan_bus(conn).await;
                let restarted = self.start_chip(conn).await;
                let _ = reply.send(restarted.and(r));
            }
            Some(Command::CalibrateDrive(reply)) => {
                let r = self.calibrate_drive(conn).await;
                if r.is_err() {
                    // Streaming again on the codes in force before.
                    let _ = self.start_chip(conn).await;
                }
                let _ = reply.send(r);
            }
        }
        Ok(None)
    }

    /// Sets a chip or a bridge that stopped streaming going again: the chip
    /// re-configured after NO_DATA_READY (an LDC1614 whose supply sagged is
    /// back at its defaults, asleep), the stream restarted when neither
    /// samples nor NO_DATA_READY come from a bridge that still answers. Each
    /// is counted and sent as an event; a fault that persists is retried with
    /// a back-off, so that a chip with no clock does not keep the bus busy.
    async fn recover(&mut self, conn: &mut Conn, r: &mut Recovery) -> Result<(), DeviceError> {
        if !conn.sink.streaming {
            return Ok(());
        }
        let now = conn.clock.now();
        let period = Duration::from_secs_f64(conn.sink.ldc.set_period_s());
        let (kind, detail) = if conn.chip_silent {
            (
                "chip_reconfigured",
                format!(
                    "no data-ready edge for more than {} set periods: the LDC1614 was configured again",
                    crate::protocol::message::NO_DATA_READY_PERIODS
                ),
            )
        } else if now.duration_since(conn.sink.last_stream_sign) > (period * 20).max(Duration::from_millis(300)) {
            (
                "bridge_restarted",
                format!(
                    "no sample for {} ms from a bridge that still answers: streaming started again",
                    now.duration_since(conn.sink.last_stream_sign).as_millis()
                ),
            )
        } else {
            return Ok(());
        };
        let samples = self.counters.samples.load(Ordering::Relaxed);
        if samples > r.samples_at + 16 {
            // It streamed after the last recovery: a new fault starts the back-off again.
            r.backoff = Recovery::BACKOFF_MIN;
        }
        if now < r.next_at {
            return Ok(());
        }
        conn.chip_silent = false;
        r.samples_at = samples;
        r.next_at = now + r.backoff;
        r.backoff = (r.backoff * 2).min(Recovery::BACKOFF_MAX);
        warn!(port = %conn.path, kind, "{detail}");
        let counter = if kind == "chip_reconfigured" { &self.counters.chip_reconfigures } else { &self.counters.bridge_restarts };
        counter.fetch_add(1, Ordering::Relaxed);
        let _ = self.events.send(LinkEvent { kind, detail });
        self.start_chip(conn).await
    }

    /// A bridge that answers on a board whose chip does not: the link is
    /// failed (nothing streams, and no heartbeat feeds the bridge's watchdog,
    /// which puts the outputs at rest), but the port stays open for the
    /// bring-up tools (bus scan, register access, the DAC) to say why, until
    /// a reconnect or a new configuration asks to try again.
    async fn diagnose(&mut self, conn: &mut Conn, e: DeviceError) -> Result<SessionEnd, DeviceError> {
        warn!(port = %conn.path, error = %e, "bridge link failed; the bridge still answers the bring-up tools");
        let reason = e.to_string();
        self.state.send_replace(LinkState::Failed { reason: reason.clone() });
        let mut buf = [0u8; 2048];
        loop {
            if let Some(boot) = conn.boot.take() {
                return Ok(SessionEnd::Rebooted(boot));
            }
            tokio::select! {
                _ = self.cancel.cancelled() => return Ok(SessionEnd::Cancelled),
                n = conn.port.read(&mut buf) => {
                    let n = conn.read_result(n)?;
                    conn.ingest(&buf[..n]);
                }
                cmd = self.commands.recv() => match cmd {
                    None => return Ok(SessionEnd::Cancelled),
                    Some(Command::Reconnect) => return Ok(SessionEnd::ReconnectRequested),
                    Some(Command::Reconfigure(cfg, reply)) => {
                        self.config.ldc = *cfg;
                        self.ldc.send_replace(*cfg);
                        let _ = reply.send(Ok(()));
                        return Ok(SessionEnd::ReconnectRequested);
                    }
                    Some(Command::ReadRegister(a, reply)) => {
                        let _ = reply.send(conn.read_register(a).await);
                    }
                    Some(Command::WriteRegister(a, v, reply)) => {
                        let _ = reply.send(conn.write_register(a, v).await);
                    }
                    Some(Command::ReadDac(reply)) => {
                        let _ = reply.send(conn.read_dac().await);
                    }
                    Some(Command::ScanBus(reply)) => {
                        let _ = reply.send(self.scan_bus(conn).await);
                    }
                    Some(other) => reject(other, &format!("link failed: {reason}")),
                }
            }
        }
    }

    /// Stops streaming and asks the bridge which addresses acknowledge.
    async fn scan_bus(&mut self, conn: &mut Conn) -> Result<BusScan, DeviceError> {
        conn.request(&HostMessage::StopStream, "stop stream").await?;
        conn.sink.streaming = false;
        match conn.request(&HostMessage::ScanBus, "scan the bus").await? {
            BridgeMessage::BusScan { present, dac_address } => {
                Ok(BusScan { ldc_0x2a: present & 1 != 0, ldc_0x2b: present & 2 != 0, dac: present & 4 != 0, dac_address })
            }
            other => Err(DeviceError::InvalidArgument(format!("unexpected reply to a bus scan: {other:?}"))),
        }
    }

    /// Runs the drive-current calibration, keeps its codes, and streams again on them.
    async fn calibrate_drive(&mut self, conn: &mut Conn) -> Result<[u16; 4], DeviceError> {
        conn.request(&HostMessage::StopStream, "stop stream").await?;
        conn.sink.streaming = false;
        let tuned = ldc1614::calibrate_drive_current(conn, &self.config.ldc).await?;
        let codes = tuned.channels.map(|c| c.idrive);
        info!(port = %conn.path, idrive = ?codes, "drive current calibrated");
        self.config.ldc = tuned;
        self.start_chip(conn).await?;
        Ok(codes)
    }

    /// Configures the chip and starts streaming.
    async fn start_chip(&mut self, conn: &mut Conn) -> Result<(), DeviceError> {
        conn.request(&HostMessage::StopStream, "stop stream").await?;
        conn.sink.streaming = false;
        let cfg = self.config.ldc;
        ldc1614::configure(conn, &cfg).await?;
        self.ldc.send_replace(cfg);
        conn.sink.ldc = cfg;
        let budget = cfg.read_budget();
        if !budget.whole() {
            warn!(port = %conn.path, %budget, "this configuration's sets cannot be read whole at 400 kHz: every sample will be flagged set_uncertain");
        }
        let period_us = ((cfg.set_period_s() * 1e6).round() as u32).max(100);
        let dwell_ns = (cfg.min_dwell_s() * 1e9).round() as u32;
        conn.expected_bridge_seq = None;
        conn.sink.upper_channels = UpperChannels::default();
        conn.request(&HostMessage::StartStream { period_us, dwell_ns }, "start stream").await?;
        conn.sink.streaming = true;
        conn.sink.last_stream_sign = conn.clock.now();
        conn.chip_silent = false;
        Ok(())
    }
}

/// ERR_DAC's detail bits in words.
pub fn dac_problems(detail: u16) -> String {
    const NAMES: [&str; 7] = [
        "the reference is not the internal 2.048 V",
        "the gain is not 2",
        "a channel is powered down",
        "the codes are not the ones written",
        "the read-back failed",
        "the EEPROM does not hold the vented state",
        "the part stayed busy with its EEPROM",
    ];
    let said: Vec<&str> = NAMES.iter().enumerate().filter(|(i, _)| detail & (1 << i) != 0).map(|(_, n)| *n).collect();
    if said.is_empty() { "none".into() } else { said.join("; ") }
}

/// When the link may next re-configure a chip or restart a stream.
struct Recovery {
    next_at: Instant,
    backoff: Duration,
    /// The link's sample count at the last recovery.
    samples_at: u64,
}

impl Recovery {
    const BACKOFF_MIN: Duration = Duration::from_millis(500);
    const BACKOFF_MAX: Duration = Duration::from_secs(8);

    fn new(now: Instant) -> Self {
        Recovery { next_at: now, backoff: Self::BACKOFF_MIN, samples_at: 0 }
    }
}

fn reject(cmd: Command, why: &str) {
    let e = || DeviceError::NotConnected(why.to_string());
    match cmd {
        Command::SetPressures(_, r) => {
            let _ = r.send(Err(e()));
        }
        Command::WriteRegister(_, _, r) | Command::Reconfigure(_, r) => {
            let _ = r.send(Err(e()));
        }
        Command::CalibrateDrive(r) => {
            let _ = r.send(Err(e()));
        }
        Command::ReadRegister(_, r) => {
            let _ = r.send(Err(e()));
        }
        Command::ReadDac(r) | Command::PersistDacSafe(r) => {
            let _ = r.send(Err(e()));
        }
        Command::ScanBus(r) => {
            let _ = r.send(Err(e()));
        }
        Command::SetRest(_, r) => {
            let _ = r.send(Err(e()));
        }
        Command::Reconnect => {}
    }
}

/// Where converted samples go.
struct SampleSink {
    samples: broadcast::Sender<LinkSample>,
    latest: watch::Sender<Option<LinkSample>>,
    counters: Arc<LinkCounters>,
    epoch: Instant,
    ldc: LdcConfig,
    tank: [f64; 4],
    link_seq: u64,
    connection: u64,
    streaming: bool,
    upper_channels: UpperChannels,
    monitors: Arc<watch::Sender<Option<[u16; 4]>>>,
    /// The last sample or NO_DATA_READY: a sign that the bridge is streaming.
    last_stream_sign: Instant,
    scope: Arc<watch::Sender<Option<crate::protocol::StatusScope>>>,
}

/// Whether channels 2 and 3 convert at all. DEVICE_ID cannot tell an
/// LDC1612 from an LDC1614 (both read 0x3055); an LDC1612 asked for a
/// four-channel autoscan converts channels 0 and 1 only, so STATUS never shows
/// UNREADCONV2 or UNREADCONV3 and DATA2/DATA3 stay zero. A set that shows
/// either on either channel settles it for the connection.
#[derive(Debug, Default, Clone, Copy)]
struct UpperChannels {
    sets_without: u32,
    seen: bool,
}

impl UpperChannels {
    /// Sets without a sign of channels 2 and 3 before the chip is called two-channel
    /// (about 0.13 s at the default rate: long enough that a noisy start cannot trip it).
    const LIMIT: u32 = 64;

    fn observe(&mut self, status: u16, data: &[u32; 4]) {
        use ldc1614::registers::status;
        let unread = status & (status::unreadconv(2) | status::unreadconv(3)) != 0;
        if unread || data[2] & 0x0FFF_FFFF != 0 || data[3] & 0x0FFF_FFFF != 0 {
            self.seen = true;
        } else if !self.seen {
            self.sets_without = self.sets_without.saturating_add(1);
        }
    }

    fn missing(&self) -> Option<u32> {
        (!self.seen && self.sets_without >= Self::LIMIT).then_some(self.sets_without)
    }
}

/// One open connection.
struct Conn {
    port: SerialStream,
    path: String,
    decoder: FrameDecoder,
    tx_seq: u16,
    replies: Vec<(u16, BridgeMessage)>,
    sync: ClockSync,
    expected_bridge_seq: Option<u32>,
    last_frame_seq: Option<u16>,
    last_rx: Instant,
    /// When the last frame went to the port (for command latency).
    last_write: Instant,
    request_timeout: Duration,
    attempts: u32,
    sink: SampleSink,
    /// A Boot frame not yet acted on.
    boot: Option<BootInfo>,
    boot_watch: Arc<watch::Sender<Option<BootInfo>>>,
    /// The bridge reported NO_DATA_READY and the chip has not been set up since.
    chip_silent: bool,
    clock: SharedClock,
}

impl Conn {
    /// Reads (writing nothing) until a Boot frame has come or `until`.
    async fn await_boot(&mut self, until: Instant) -> Result<(), DeviceError> {
        let mut buf = [0u8; 2048];
        while self.boot.is_none() {
            match self.clock.timeout_at(until, self.port.read(&mut buf)).await {
                Err(_) => {
                    debug!(port = %self.path, "no Boot frame within the quiet time: a firmware that sends none, or a board that did not reset");
                    return Ok(());
                }
                Ok(n) => {
                    let n = self.read_result(n)?;
                    self.ingest(&buf[..n]);
                }
            }
        }
        Ok(())
    }

    /// Sends Identify every request timeout until the reply, or `until`.
    async fn identify(&mut self, until: Instant) -> Result<BridgeInfo, DeviceError> {
        let mut buf = [0u8; 2048];
        loop {
            let seq = self.send(&HostMessage::Identify).await?;
            let now = self.clock.now();
            let attempt_end = (now + self.request_timeout).min(until.max(now));
            loop {
                if let Some(i) = self.replies.iter().position(|(_, m)| m.answers(&HostMessage::Identify, seq)) {
                    return match self.replies.remove(i).1 {
                        BridgeMessage::IdentifyReply { protocol_version, firmware, capabilities, .. } => {
                            Ok(BridgeInfo { protocol_version, firmware, capabilities })
                        }
                        other => Err(DeviceError::InvalidArgument(format!("unexpected reply to identify: {other:?}"))),
                    };
                }
                match self.clock.timeout_at(attempt_end, self.port.read(&mut buf)).await {
                    Err(_) => break,
                    Ok(n) => {
                        let n = self.read_result(n)?;
                        self.ingest(&buf[..n]);
                    }
                }
            }
            if self.clock.now() >= until {
                return Err(DeviceError::Timeout("identify"));
            }
        }
    }

    fn read_result(&self, n: std::io::Result<usize>) -> Result<usize, DeviceError> {
        match n {
            Err(e) => Err(DeviceError::Serial { path: self.path.clone(), source: e }),
            Ok(0) => Err(DeviceError::Serial { path: self.path.clone(), source: std::io::Error::from(std::io::ErrorKind::UnexpectedEof) }),
            Ok(n) => Ok(n),
        }
    }

    async fn send(&mut self, msg: &HostMessage) -> Result<u16, DeviceError> {
        let seq = self.tx_seq;
        self.tx_seq = self.tx_seq.wrapping_add(1);
        let mut bytes = Vec::with_capacity(24);
        encode_host(msg, seq, &mut bytes);
        self.port.write_all(&bytes).await.map_err(|e| DeviceError::Serial { path: self.path.clone(), source: e })?;
        self.clock.sent(bytes.len());
        self.last_write = self.clock.now();
        Ok(seq)
    }

    /// Decodes bytes; samples go to the sink, everything else waits for a request.
    #[allow(clippy::too_many_lines, reason = "one match over the bridge's message types: where each kind of frame goes")]
    fn ingest(&mut self, bytes: &[u8]) {
        self.clock.read(bytes.len());
        let now = self.clock.now();
        let received_s = now.duration_since(self.sink.epoch).as_secs_f64();
        let before = self.decoder.stats();
        let mut frames = Vec::new();
        self.decoder.push(bytes, |r| frames.push(r));
        let after = self.decoder.stats();
        let c = Arc::clone(&self.sink.counters);
        c.crc_errors.fetch_add(after.crc_errors - before.crc_errors, Ordering::Relaxed);
        c.malformed.fetch_add((after.malformed + after.oversize) - (before.malformed + before.oversize), Ordering::Relaxed);
        for frame in frames.into_iter().flatten() {
            self.last_rx = now;
            if let Some(last) = self.last_frame_seq
                && frame.seq != last.wrapping_add(1)
            {
                debug!(expected = last.wrapping_add(1), got = frame.seq, "bridge frame sequence gap");
            }
            self.last_frame_seq = Some(frame.seq);
            let parsed = BridgeMessage::parse(&frame);
            // Every status frame carries the regulators' monitor readings.
            if let Ok(BridgeMessage::Status(st)) = &parsed {
                self.sink.monitors.send_replace(Some(st.monitors));
                if st.scope.is_some() {
                    self.sink.scope.send_replace(st.scope);
                }
            }
            match parsed {
                Ok(BridgeMessage::Sample(s)) => {
                    self.sink.last_stream_sign = now;
                    self.on_sample(s, received_s);
                }
                Ok(BridgeMessage::Boot { firmware, reset_cause, reset_flags, boot_count, .. }) => {
                    let b = BootInfo { firmware, reset_cause, reset_flags, boot_count };
                    c.boots.fetch_add(1, Ordering::Relaxed);
                    info!(port = %self.path, cause = b.cause_name(), boot_count, firmware = ?firmware, "bridge booted");
                    self.boot_watch.send_replace(Some(b));
                    self.boot = Some(b);
                }
                Ok(BridgeMessage::Error { for_seq: 0, for_type: 0, code, detail }) => match code {
                    error_code::WATCHDOG => {
                        c.watchdog_trips.fetch_add(1, Ordering::Relaxed);
                        warn!(port = %self.path, "bridge output watchdog fired: outputs in the safe state");
                    }
                    error_code::OVERFLOW => {
                        c.bridge_overflows.fetch_add(u64::from(detail), Ordering::Relaxed);
                    }
                    error_code::I2C => {
                        c.i2c_errors.fetch_add(1, Ordering::Relaxed);
                        warn!(port = %self.path, register = detail, "the bridge could not read the LDC1614 over I²C");
                    }
                    error_code::NO_DATA_READY => {
                        self.sink.last_stream_sign = now;
                        self.chip_silent = true;
                        warn!(port = %self.path, periods = detail, "the bridge saw no data-ready edge from the LDC1614 (reset, asleep, no clock, or INTB unwired)");
                    }
                    error_code::DAC => {
                        warn!(
                            port = %self.path,
                            detail = format_args!("{detail:#06x}"),
                            problems = %dac_problems(detail),
                            "the bridge's DAC did not take its set-up: its outputs may not be what the host commands (docs/hardware.md)"
                        );
                    }
                    error_code::I2C_BUS_RECOVERED => {
                        c.bus_recoveries.fetch_add(1, Ordering::Relaxed);
                        warn!(port = %self.path, recoveries = detail, "the bridge found the I²C bus stuck and recovered it (nine SCL clocks, then STOP)");
                    }
                    other => warn!(
                        port = %self.path,
                        code = other,
                        name = error_code::name(other).unwrap_or("unknown"),
                        detail,
                        "bridge reported a fault"
                    ),
                },
                Ok(BridgeMessage::Status(_)) if self.replies.len() > 64 => {}
                Ok(m) => {
                    self.replies.push((frame.seq, m));
                    // Unclaimed replies (answers to timed-out requests, periodic status) are bounded.
                    if self.replies.len() > 128 {
                        self.replies.remove(0);
                    }
                }
                Err(e) => debug!(port = %self.path, error = ?e, "undecodable bridge message"),
            }
        }
    }

    fn on_sample(&mut self, s: crate::protocol::Sample, received_s: f64) {
        let sink = &mut self.sink;
        if !sink.streaming {
            return; // a sample still in flight from before a reconfiguration
        }
        let lost = match self.expected_bridge_seq {
            Some(e) => u64::from(s.sample_seq.wrapping_sub(e)),
            None => 0,
        };
        // A jump backwards or absurdly far is a bridge restart, not a loss.
        let lost = if lost > 1 << 30 { 0 } else { lost };
        if lost > 0 {
            sink.counters.sequence_gaps.fetch_add(1, Ordering::Relaxed);
            sink.counters.samples_lost.fetch_add(lost, Ordering::Relaxed);
        }
        self.expected_bridge_seq = Some(s.sample_seq.wrapping_add(1));
        let acquired_s = self.sync.observe(s.time_us, received_s);
        sink.upper_channels.observe(s.status, &s.data);
        let channels = ldc1614::convert(&sink.ldc, &sink.tank, s.status, &s.data, s.flags != 0);
        let sample = LinkSample {
            bridge_seq: s.sample_seq,
            link_seq: sink.link_seq,
            lost_before: lost,
            connection: sink.connection,
            bridge_time_us: self.sync.unwrap(s.time_us),
            acquired_s,
            received_s,
            status: s.status,
            channels,
        };
        sink.link_seq += 1;
        sink.counters.samples.fetch_add(1, Ordering::Relaxed);
        // No receivers is fine: nobody is listening yet.
        let _ = sink.samples.send(sample);
        sink.latest.send_replace(Some(sample));
    }

    /// Sends a request and waits for its answer, resending on timeout.
    async fn request(&mut self, msg: &HostMessage, what: &'static str) -> Result<BridgeMessage, DeviceError> {
        let mut buf = [0u8; 2048];
        for _ in 0..self.attempts {
            let seq = self.send(msg).await?;
            let deadline = self.clock.now() + self.request_timeout;
            loop {
                if let Some(i) = self.replies.iter().position(|(_, m)| m.answers(msg, seq)) {
                    let (_, reply) = self.replies.remove(i);
                    if let BridgeMessage::Error { code, detail, .. } = reply {
                        return Err(DeviceError::Refused { command: what, code, detail });
                    }
                    return Ok(reply);
                }
                match self.clock.timeout_at(deadline, self.port.read(&mut buf)).await {
                    Err(_) => break, // timed out: resend
                    Ok(Err(e)) => return Err(DeviceError::Serial { path: self.path.clone(), source: e }),
                    Ok(Ok(0)) => {
                        return Err(DeviceError::Serial {
                            path: self.path.clone(),
                            source: std::io::Error::from(std::io::ErrorKind::UnexpectedEof),
                        });
                    }
                    Ok(Ok(n)) => self.ingest(&buf[..n]),
                }
            }
            debug!(port = %self.path, what, "no reply, resending");
        }
        Err(DeviceError::Timeout(what))
    }
}

impl Conn {
    async fn read_dac(&mut self) -> Result<crate::dac::DacReadback, DeviceError> {
        match self.request(&HostMessage::ReadDac, "read the DAC").await? {
            BridgeMessage::DacState { bytes } => Ok(crate::dac::DacReadback::parse(&bytes)),
            other => Err(DeviceError::InvalidArgument(format!("unexpected reply to a DAC read: {other:?}"))),
        }
    }
}

impl RegisterBus for Conn {
    async fn write_register(&mut self, addr: u8, value: u16) -> Result<(), DeviceError> {
        self.request(&HostMessage::WriteRegister { addr, value }, "register write").await.map(|_| ())
    }

    async fn read_register(&mut self, addr: u8) -> Result<u16, DeviceError> {
        match self.request(&HostMessage::ReadRegister { addr }, "register read").await? {
            BridgeMessage::RegisterValue { value, .. } => Ok(value),
            other => Err(DeviceError::InvalidArgument(format!("unexpected reply to a register read: {other:?}"))),
        }
    }

    async fn wait(&mut self, seconds: f64) {
        self.clock.sleep(Duration::from_secs_f64(seconds.max(0.0))).await;
    }
}
