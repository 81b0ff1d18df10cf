//! The mock device in real time on pseudo-terminals.
//!
//! One thread owns both pty masters (bridge and IMU) and runs the emulated
//! firmware, the IMU and the joint against the wall clock. The host opens the
//! slave side like any serial port, so the real serial code is exercised. A
//! link path, if given, is a symlink to the slave that is replaced when the
//! pty is recreated (the disconnect fault), as /dev/serial/by-id/… is when a
//! USB device re-enumerates.

use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::sync::mpsc;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use bellows_model::sim::SimConfig;
use serialport::{SerialPort, TTYPort};

use super::board::{ImuPort, MockBoard, take_controls};
use super::bridge::{BridgeCounters, BridgeHardware, Faults, MockBridge, SetTruth};
use crate::clock::SharedClock;
use crate::protocol::message::reset_cause;

/// How to start the mock.
#[derive(Debug, Clone, Default)]
pub struct MockOptions {
    /// Symlink to create for the bridge's port.
    pub link: Option<PathBuf>,
    /// Symlink to create for the IMU's port.
    pub imu_link: Option<PathBuf>,
    /// The bridge hardware.
    pub hardware: BridgeHardware,
    /// The simulated joint.
    pub sim: SimConfig,
    /// Faults from the start (a flaky link among them).
    pub faults: Faults,
    /// Receives (sample_seq, wall time) as each sample's frame is written to
    /// the pty, for latency benchmarks; full means dropped, never waited on.
    pub sample_log: Option<mpsc::SyncSender<(u32, std::time::SystemTime)>>,
    /// Receives the ground truth of every sample sent (whether its set was
    /// whole, and when its data-ready edge really came, in seconds since
    /// [`MockDevice::started`]); full means dropped, never waited on.
    pub truth_log: Option<mpsc::SyncSender<SetTruth>>,
    /// The clock the simulated joint runs on; `None`, the real one.
    pub clock: Option<SharedClock>,
}

/// A change made while the mock runs.
#[derive(Debug, Clone)]
pub enum Control {
    /// Replace the faults.
    SetFaults(Faults),
    /// Change the payload, kg.
    SetPayloadKg(f64),
    /// Change the force at the distal plate (base axes), N.
    SetTipForceN([f64; 3]),
    /// Metal near a channel's bellows: its inductance drops by this fraction.
    SetMetalBias(usize, f64),
    /// Close the bridge's pty now and recreate it after this many seconds.
    Disconnect(f64),
    /// Reset the bridge's MCU, as a brown-out does: the firmware starts again.
    ResetBridge,
    /// Reset the LDC1614, as a sag on its supply does: defaults, asleep.
    ResetChip,
    /// The bridge stops streaming without a word and goes on answering, as a
    /// firmware that lost its state but not its link would (the emulated
    /// bridge only: the real firmware decides for itself).
    ForgetStream,
    /// Power the board off and on: the MCU starts from power-on, RAM lost
    /// (the only way out of an old bootloader's boot loop).
    PowerCycle,
}

/// What the mock reports about itself.
/// Serialised as the mock's `status` reply: every field, the counters at the
/// top level, and the DAC as [`DacView`].
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct MockSnapshot {
    /// Device path of the bridge's pty slave now.
    pub link_device: PathBuf,
    /// Device path of the IMU's pty slave.
    pub imu_device: PathBuf,
    /// Whether a host has the bridge's port open.
    pub host_connected: bool,
    /// Firmware counters.
    #[serde(flatten)]
    pub counters: BridgeCounters,
    /// Regulator outputs (DAC counts).
    pub outputs: [u16; 4],
    /// Bellows pressures, Pa.
    pub pressures_pa: [f64; 4],
    /// Whether the output watchdog is tripped.
    pub watchdog_tripped: bool,
    /// True inductances, H.
    pub inductances_h: [f64; 4],
    /// Seconds since start.
    pub time_s: f64,
    /// Times the bridge's pty was recreated.
    pub reconnects: u64,
    /// Bytes the host did not read in time and were dropped.
    pub bytes_dropped: u64,
    /// IDRIVE of each channel as the chip's DRIVE_CURRENT registers hold it.
    pub idrive: [u16; 4],
    /// Times the chip woke with automatic amplitude control (drive-current calibrations).
    pub auto_amplitude_wakes: u64,
    /// With the real firmware in simavr ([`super::FirmwareMock`]): what its
    /// harness measured. `None` for the emulated firmware.
    pub firmware: Option<super::firmware::FirmwareStats>,
    /// With the real firmware: the MCP4728 as it stands.
    #[serde(serialize_with = "dac_view")]
    pub dac: Option<super::mcp4728::Mcp4728>,
}

/// The MCP4728 as `status` shows it: its registers, its supply and the
/// outputs they make.
#[derive(Debug, Clone, serde::Serialize)]
pub struct DacView {
    /// Input registers A..D (what the outputs show).
    pub input: [crate::dac::DacChannel; 4],
    /// EEPROM A..D (what a power-up loads).
    pub eeprom: [crate::dac::DacChannel; 4],
    /// The supply, volts.
    pub vdd_v: f64,
    /// Each output, volts.
    pub output_v: [f64; 4],
}

fn dac_view<S: serde::Serializer>(d: &Option<super::mcp4728::Mcp4728>, s: S) -> Result<S::Ok, S::Error> {
    let view = d.as_ref().map(|d| DacView {
        input: d.input,
        eeprom: d.eeprom,
        vdd_v: d.vdd_v,
        output_v: std::array::from_fn(|ch| d.output_v(ch)),
    });
    serde::Serialize::serialize(&view, s)
}

/// A running mock; stops when dropped.
pub struct MockDevice {
    started: Instant,
    control: mpsc::Sender<Option<Control>>,
    snapshot: Arc<Mutex<MockSnapshot>>,
    thread: Option<std::thread::JoinHandle<()>>,
    link: PathBuf,
    imu_link: PathBuf,
    /// Symlinks this mock created, removed when it stops.
    created_links: Vec<PathBuf>,
}

/// A pty whose slave the host opens; we keep only the master.
pub(crate) struct Pty {
    pub(crate) master: TTYPort,
    pub(crate) slave_path: PathBuf,
}

/// Longest the mock's loop sleeps: control messages, reconnections and the
/// snapshot are looked at least this often.
const MAX_WAIT_S: f64 = 2e-3;

/// Sleeps up to `wait`, or until one of `ports` (masters whose slave a host
/// has open) has bytes to read or is hung up.
///
/// Only ports with a host are watched: a master whose slave is closed
/// reports a hang-up at once and would make this spin.
///
/// On a clock that moves by hand, `moves` is that clock's socket: a move
/// wakes the wait too, and `wait` is real time, only a bound.
fn wait_readable(ports: &[&TTYPort], moves: Option<&mut Box<dyn crate::clock::Moves>>, wait: Duration) {
    use nix::poll::{PollFd, PollFlags, ppoll};
    use std::os::fd::{AsFd, AsRawFd};
    if ports.is_empty() && moves.is_none() {
        std::thread::sleep(wait);
        return;
    }
    let mut fds: Vec<PollFd> = ports.iter().map(|p| PollFd::new(p.as_raw_fd(), PollFlags::POLLIN)).collect();
    if let Some(m) = &moves {
        fds.push(PollFd::new(m.socket().as_fd().as_raw_fd(), PollFlags::POLLIN));
    }
    let timeout = nix::sys::time::TimeSpec::from_duration(wait);
    if ppoll(&mut fds, Some(timeout), None).is_err() {
        // EINTR or the like: sleep instead, the loop looks at the ports next time round.
        std::thread::sleep(wait);
    }
    if let Some(m) = moves {
        m.drain();
    }
}

pub(crate) fn open_pty() -> std::io::Result<Pty> {
    let (mut master, slave) = TTYPort::pair().map_err(std::io::Error::other)?;
    let slave_path = slave.name().map(PathBuf::from).ok_or_else(|| std::io::Error::other("pty slave has no name"))?;
    // A USB-serial tty starts with HUPCL set (a pty does not): the board
    // models reset on the first open, as an Arduino does (crate::tty).
    crate::tty::set_hupcl(std::os::fd::AsRawFd::as_raw_fd(&slave), true)?;
    // The slave was opened exclusively (TIOCEXCL); close it so the host can open it.
    drop(slave);
    master.set_timeout(Duration::ZERO).map_err(std::io::Error::other)?;
    Ok(Pty { master, slave_path })
}

/// The link goes away with the pty, as /dev/serial/by-id/… does when a USB
/// device is unplugged. Left in place it would point at a pts number the
/// kernel may give the next pty opened on the machine (another mock's), and a
/// host reconnecting through it would talk to the wrong device.
pub(crate) fn unplug(link: Option<&Path>) {
    if let Some(l) = link {
        let _ = std::fs::remove_file(l);
    }
}

pub(crate) fn relink(link: Option<&Path>, target: &Path) -> std::io::Result<()> {
    if let Some(link) = link {
        let tmp = link.with_extension("tmp-link");
        let _ = std::fs::remove_file(&tmp);
        std::os::unix::fs::symlink(target, &tmp)?;
        // rename() replaces the old link atomically: a host never sees it missing.
        std::fs::rename(&tmp, link)?;
    }
    Ok(())
}

impl MockDevice {
    /// Creates the ptys (and links) and starts the mock's thread.
    pub fn spawn(opts: MockOptions) -> std::io::Result<MockDevice> {
        let mut bridge = MockBridge::new(opts.hardware.clone(), &opts.sim).map_err(std::io::Error::other)?;
        bridge.set_faults(opts.faults.clone());
        let link_pty = open_pty()?;
        let imu_pty = open_pty()?;
        relink(opts.link.as_deref(), &link_pty.slave_path)?;
        relink(opts.imu_link.as_deref(), &imu_pty.slave_path)?;
        let created_links: Vec<PathBuf> = [opts.link.clone(), opts.imu_link.clone()].into_iter().flatten().collect();
        let link = opts.link.clone().unwrap_or_else(|| link_pty.slave_path.clone());
        let imu_link = opts.imu_link.clone().unwrap_or_else(|| imu_pty.slave_path.clone());
        let snapshot = Arc::new(Mutex::new(MockSnapshot {
            link_device: link_pty.slave_path.clone(),
            imu_device: imu_pty.slave_path.clone(),
            ..Default::default()
        }));
        let (tx, rx) = mpsc::channel();
        let snap = Arc::clone(&snapshot);
        let clock = opts.clock.clone().unwrap_or_else(crate::clock::real);
        let started = clock.now();
        let thread = std::thread::Builder::new()
            .name("bellows-mock".into())
            .spawn(move || run(bridge, link_pty, imu_pty, opts, rx, snap, (clock, started)))?;
        Ok(MockDevice { started, control: tx, snapshot, thread: Some(thread), link, imu_link, created_links })
    }

    /// The instant the mock's clock counts from.
    pub fn started(&self) -> Instant {
        self.started
    }

    /// Path the host opens for the bridge (the link, or the pty slave).
    pub fn link_path(&self) -> &Path {
        &self.link
    }

    /// Path the host opens for the IMU.
    pub fn imu_path(&self) -> &Path {
        &self.imu_link
    }

    /// Sends a change to the running mock.
    pub fn control(&self, c: Control) {
        // A stopped mock has no receiver; there is nothing left to control.
        let _ = self.control.send(Some(c));
    }

    /// The mock's latest state.
    pub fn snapshot(&self) -> MockSnapshot {
        self.snapshot.lock().map(|s| s.clone()).unwrap_or_default()
    }

    /// Stops the thread, closes the ptys and removes the links it made, so
    /// that nothing opens a dead pty through them later.
    pub fn stop(&mut self) {
        let _ = self.control.send(None);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
        for l in self.created_links.drain(..) {
            let _ = std::fs::remove_file(l);
        }
    }
}

impl Drop for MockDevice {
    fn drop(&mut self) {
        self.stop();
    }
}

/// The emulated board as its loop holds it: the bridge, and the host's
/// side of its link.
struct Emulated {
    bridge: MockBridge,
    link: Option<Pty>,
    link_path: Option<PathBuf>,
    host_connected: bool,
    /// Whether the host's last close dropped DTR (a fresh port: it will).
    hupcl_at_close: bool,
    /// When a closed link gets its new pty.
    reconnect_at: Option<f64>,
    reconnects: u64,
    bytes_dropped: u64,
    /// The loop's reading of the clock, s since the mock started.
    now: f64,
    clock: SharedClock,
}

impl MockBoard for Emulated {
    fn joint_mut(&mut self) -> &mut bellows_model::sim::SimJoint {
        self.bridge.joint_mut()
    }

    fn faults(&self) -> &Faults {
        self.bridge.faults()
    }

    fn set_faults(&mut self, faults: Faults) {
        self.bridge.set_faults(faults);
    }

    fn disconnect(&mut self, secs: f64) {
        self.unplug_until(self.now + secs);
    }

    fn reset_bridge(&mut self) {
        self.bridge.reset(reset_cause::BROWN_OUT, self.now);
    }

    fn reset_chip(&mut self) {
        self.bridge.reset_chip(self.now);
    }

    fn forget_stream(&mut self) {
        self.bridge.forget_stream();
    }

    fn power_cycle(&mut self) {
        self.bridge.reset(reset_cause::POWER_ON, self.now);
    }
}

impl Emulated {
    /// Closes the host's side of the link until `at`.
    fn unplug_until(&mut self, at: f64) {
        unplug(self.link_path.as_deref());
        self.clock.link_closed();
        self.link = None;
        self.host_connected = false;
        self.bridge.host_lost();
        self.reconnect_at = Some(at);
    }

    /// A new pty for the link once its time has come (retried every 0.1 s).
    fn reconnect_when_due(&mut self, snapshot: &Mutex<MockSnapshot>) {
        if !self.reconnect_at.is_some_and(|t| self.now >= t) {
            return;
        }
        match open_pty().and_then(|p| relink(self.link_path.as_deref(), &p.slave_path).map(|()| p)) {
            Ok(p) => {
                if let Ok(mut s) = snapshot.lock() {
                    s.link_device = p.slave_path.clone();
                }
                self.link = Some(p);
                self.hupcl_at_close = true;
                self.reconnects += 1;
                self.reconnect_at = None;
            }
            Err(_) => self.reconnect_at = Some(self.now + 0.1),
        }
    }

    /// Hands the bridge what the host sent; a host's open after a close that
    /// dropped DTR resets it, as DTR does an Uno.
    fn read_host(&mut self, buf: &mut [u8]) {
        let Some(p) = self.link.as_mut() else { return };
        let was = self.host_connected;
        let got = match p.master.read(buf) {
            Ok(n) => {
                self.host_connected = true;
                n
            }
            Err(e) if e.kind() == std::io::ErrorKind::TimedOut => {
                self.host_connected = true;
                0
            }
            Err(_) => {
                // EIO: no process has the slave open.
                if self.host_connected {
                    self.clock.link_closed();
                    self.bridge.host_lost();
                    self.hupcl_at_close = crate::tty::hupcl(std::os::fd::AsRawFd::as_raw_fd(&p.master)).unwrap_or(true);
                }
                self.host_connected = false;
                0
            }
        };
        // The emulated board has no bootloader: the Boot frame goes at once.
        if self.host_connected && !was && self.hupcl_at_close {
            self.bridge.reset(reset_cause::EXTERNAL, self.now);
        }
        if got > 0 {
            self.clock.read(got);
            self.bridge.receive(&buf[..got], self.now);
        }
    }

    /// Runs the bridge up to now and writes what it made to the host.
    fn run_bridge(&mut self, opts: &MockOptions) {
        let sent_before = self.bridge.counters().samples_sent;
        self.bridge.poll(self.now);
        let truth = self.bridge.take_truth();
        if let Some(log) = &opts.truth_log {
            for t in truth {
                let _ = log.try_send(t);
            }
        }
        let out = self.bridge.take_output();
        let Some(p) = self.link.as_mut().filter(|_| self.host_connected && !out.is_empty()) else { return };
        if p.master.write_all(&out).is_err() {
            self.bytes_dropped += out.len() as u64;
            return;
        }
        self.clock.sent(out.len());
        if let Some(log) = &opts.sample_log {
            let at = self.clock.wall();
            for seq in sent_before..self.bridge.counters().samples_sent {
                let _ = log.try_send((seq as u32, at));
            }
        }
    }

    fn publish(&self, s: &mut MockSnapshot) {
        s.host_connected = self.host_connected;
        s.counters = self.bridge.counters();
        s.outputs = self.bridge.outputs();
        s.idrive = self.bridge.chip().idrive();
        s.auto_amplitude_wakes = self.bridge.chip().auto_amplitude_wakes;
        s.pressures_pa = self.bridge.joint().pressures_pa();
        s.watchdog_tripped = self.bridge.watchdog_tripped();
        s.inductances_h = self.bridge.joint().inductances_h().unwrap_or_default();
        s.time_s = self.now;
        s.reconnects = self.reconnects;
        s.bytes_dropped = self.bytes_dropped;
    }
}

fn run(
    bridge: MockBridge,
    link_pty: Pty,
    imu_pty: Pty,
    opts: MockOptions,
    rx: mpsc::Receiver<Option<Control>>,
    snapshot: Arc<Mutex<MockSnapshot>>,
    (clock, start): (SharedClock, Instant),
) {
    let mut moves = clock.moves();
    let mut imu = ImuPort::new(imu_pty);
    let mut b = Emulated {
        bridge,
        link: Some(link_pty),
        link_path: opts.link.clone(),
        host_connected: false,
        hupcl_at_close: true,
        reconnect_at: None,
        reconnects: 0,
        bytes_dropped: 0,
        now: 0.0,
        clock: Arc::clone(&clock),
    };
    let mut next_flake: Option<f64> = None;
    let mut buf = [0u8; 4096];
    let mut last_snapshot = -1.0;
    loop {
        b.now = clock.since(start).as_secs_f64();
        if !take_controls(&rx, &mut b) {
            return;
        }
        // A flaky cable, set at start-up or at run time: the first outage one
        // period after it is set, each a second long.
        let now = b.now;
        match (b.bridge.faults().flaky_period_s, next_flake) {
            (Some(p), None) => next_flake = Some(now + p),
            (None, Some(_)) => next_flake = None,
            (Some(p), Some(t)) if now >= t => {
                b.unplug_until(now + 1.0);
                next_flake = Some(t + p);
            }
            _ => {}
        }
        b.reconnect_when_due(&snapshot);
        b.read_host(&mut buf);
        b.run_bridge(&opts);
        let reading = b.bridge.joint_mut().imu_reading();
        b.bytes_dropped += imu.pump(now, reading, clock.as_ref());
        if now - last_snapshot > 0.02 {
            last_snapshot = now;
            if let Ok(mut s) = snapshot.lock() {
                b.publish(&mut s);
            }
        }
        // Wait until the next thing is due or a host writes, whichever comes
        // first. Waking on the ports, not polling them on a timer, halves
        // the wake-ups while streaming at 1 kHz, and a host's command is
        // read as soon as it arrives.
        let next = b.bridge.next_deadline_s().min(imu.next_deadline_s()).min(now + MAX_WAIT_S);
        let wait = match moves.as_mut() {
            // On a clock moved by hand: woken by a move, and due again at
            // `next`. The bridge has done all it can at this reading, so a
            // deadline it reports at or before it is due at the next one.
            Some(m) => {
                m.due_at(start + Duration::from_secs_f64(next.max(now + 1e-6).max(0.0)));
                Duration::from_secs_f64(MAX_WAIT_S)
            }
            None => Duration::from_secs_f64((next - clock.since(start).as_secs_f64()).max(5e-5)),
        };
        let fds: Vec<_> = [(b.host_connected, b.link.as_ref().map(|p| &p.master)), (imu.connected(), Some(imu.master()))]
            .into_iter()
            .filter_map(|(connected, port)| port.filter(|_| connected))
            .collect();
        wait_readable(&fds, moves.as_mut(), wait);
    }
}
