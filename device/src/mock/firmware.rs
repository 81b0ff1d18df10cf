//! The real bridge firmware in the loop: its ELF runs in simavr (the C
//! harness in `firmware/sim/`), and this module is everything on its I²C
//! bus and at its INTB pin — the same emulated LDC1614 ([`EmulatedLdc`])
//! and simulated joint the pure mock uses, plus an MCP4728 DAC whose
//! outputs command the joint's regulators.
//!
//! The harness connects to a Unix socket and sends each TWI step stamped
//! with simavr's time; every pointer byte and every read is answered from
//! here, synchronously, and every written byte arrives before the next read.
//! Each answer carries INTB's level and when the next data-ready edge is due,
//! so the harness can wake this side then. Nothing of the chip is modelled
//! in C. The byte layout is in docs/firmware.md, "The harness socket".
//!
//! The host's side of the firmware (the UART) is a pty the harness owns;
//! this module links it where the user asked, as the pure mock does.

use std::io::{Read, Write};
use std::os::unix::net::{UnixListener, UnixStream};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use bellows_model::sim::{SimConfig, SimJoint};

use super::board::{ImuPort, MockBoard, take_controls};
use super::bridge::{BridgeHardware, Faults};
use super::chip::EmulatedLdc;
use super::mcp4728::{DacEeprom, Mcp4728, Written};
use super::pty::{Control, MockSnapshot, open_pty, relink, unplug};
use crate::ldc1614::registers as reg;

/// The MCP4728's 7-bit address with its address bits at the factory default.
pub const MCP4728_ADDRESS: u8 = 0x60;

/// What the firmware in the loop reports beyond the pure mock's snapshot.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct FirmwareStats {
    /// simavr's time: seconds the AVR has run.
    pub sim_time_s: f64,
    /// Sample frames the firmware has sent.
    pub sets_sent: u64,
    /// Sets whose four channels the chip's ground truth says came from more
    /// than one conversion set (whatever the sample's flags say).
    pub mixed_sets: u64,
    /// Sets the firmware read whole (DATA3_LSB read with all four latched from one set).
    pub whole_sets: u64,
    /// The stack's high-water mark, bytes.
    pub stack_used_bytes: u32,
    /// Share of AVR cycles spent asleep over the last second, per thousand.
    pub idle_permille: u32,
    /// Idle AVR cycles per sample frame over the last second.
    pub idle_cycles_per_set: u32,
    /// INTB edge to the last byte of its sample frame on the wire, over the
    /// last second: the largest and the mean, µs.
    pub latency_max_us: f64,
    /// See `latency_max_us`.
    pub latency_mean_us: f64,
    /// Falling SCL edges counted while the stuck fault held SDA low (the
    /// firmware's recovery clocks); 0 until a recovery.
    pub scl_falls: u32,
    /// Bus recoveries the harness saw complete.
    pub recoveries_seen: u32,
    /// Times the MCU was reset after power-up (the AVR watchdog, a DTR
    /// reset, `reset-bridge`, `power-cycle`).
    pub resets: u32,
    /// The board around the MCU, as the harness saw it.
    pub board: BoardStats,
    /// The last register read on the bus, START to the end of STOP, µs
    /// (with `Twi::Real`; 0 otherwise).
    pub register_read_us: f64,
    /// simavr time of the last byte the host sent, seconds.
    pub last_host_byte_s: f64,
    /// The DAC's writes, simavr seconds and the four 12-bit codes, newest
    /// last; the last 256 are kept.
    pub dac_writes: Vec<(f64, [u16; 4])>,
    /// Whether the harness process is running.
    pub harness_running: bool,
}

/// The board the firmware runs on in the harness: what happens around the
/// MCU when the host opens the port and after a reset (docs/firmware.md,
/// "The board").
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Board {
    /// An Arduino Uno (or a new-bootloader Nano): opening the port resets the
    /// MCU through DTR, and Optiboot 4.4 runs before the firmware.
    #[default]
    Uno,
    /// A Nano with the old bootloader (ATmegaBOOT), which boot-loops after a
    /// watchdog reset until the board is power-cycled.
    NanoOld,
    /// No board: the ELF runs at once and opening the port resets nothing
    /// (for tests of the firmware alone).
    Bare,
}

impl Board {
    /// The name `--board` takes.
    pub fn name(self) -> &'static str {
        match self {
            Board::Uno => "uno",
            Board::NanoOld => "nano-old",
            Board::Bare => "bare",
        }
    }
}

impl std::str::FromStr for Board {
    type Err = String;

    fn from_str(s: &str) -> Result<Board, String> {
        match s {
            "uno" => Ok(Board::Uno),
            "nano-old" => Ok(Board::NanoOld),
            "bare" => Ok(Board::Bare),
            other => Err(format!("--board is uno, nano-old or bare, not {other:?}")),
        }
    }
}

/// How the harness times the firmware's I²C bus.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Twi {
    /// As the bus really runs: each byte 9 SCL periods from TWBR and TWPS
    /// plus 9 rise times, START, Sr and STOP their fast-mode minimums.
    #[default]
    Real,
    /// As simavr 1.6 times it: 9 µs a byte whatever TWBR says, nothing for
    /// START, Sr and STOP (a bus about twice as fast as 400 kHz).
    Simavr,
}

impl Twi {
    /// The name `--twi` takes, and the bench's JSON says.
    pub fn name(self) -> &'static str {
        match self {
            Twi::Real => "real",
            Twi::Simavr => "simavr",
        }
    }
}

impl std::str::FromStr for Twi {
    type Err = String;

    fn from_str(s: &str) -> Result<Twi, String> {
        match s {
            "real" => Ok(Twi::Real),
            "simavr" => Ok(Twi::Simavr),
            other => Err(format!("--twi is real or simavr, not {other:?}")),
        }
    }
}

/// One reset of the MCU.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct BoardReset {
    /// `power_on`, `external` (DTR), `brown_out` (`reset-bridge`),
    /// `watchdog`, or `jump` (the program jumped to 0).
    pub cause: &'static str,
    /// When, simavr seconds.
    pub sim_time_s: f64,
    /// The first write to the DAC's outputs after it (simavr seconds, codes):
    /// kept here so that later writes cannot push it out of `dac_writes`.
    pub first_dac_write: Option<(f64, [u16; 4])>,
}

/// What the board model counted.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct BoardStats {
    /// Times the host opened the port.
    pub opens: u32,
    /// When the host last opened it, simavr seconds.
    pub last_open_s: f64,
    /// Every reset after power-up, oldest first (the last 64).
    pub resets: Vec<BoardReset>,
    /// Resets of an old bootloader's boot loop.
    pub boot_loops: u32,
    /// Bytes that reached the MCU while a bootloader ran (a host that talks
    /// then can make Optiboot 4.4 erase the firmware's first page).
    pub bootloader_rx_bytes: u32,
}

/// Optiboot 4.4's time before the firmware runs after a DTR reset, ms: its
/// LED flashes and its 1 s wait for an upload.
pub const OPTIBOOT_BOOT_MS: u32 = 1375;

/// How to start the firmware in the loop.
#[derive(Debug, Clone)]
pub struct FirmwareOptions {
    /// The firmware's ELF file (`firmware/build/bridge.elf`).
    pub elf: PathBuf,
    /// The harness binary; by default `harness` beside the ELF.
    pub harness: Option<PathBuf>,
    /// Symlink to create for the bridge's port.
    pub link: Option<PathBuf>,
    /// Symlink to create for the IMU's port.
    pub imu_link: Option<PathBuf>,
    /// The chip's and regulators' hardware (the bridge's own timing fields
    /// are the firmware's now, and unused).
    pub hardware: BridgeHardware,
    /// The simulated joint.
    pub sim: SimConfig,
    /// Faults of the chip, the plant and the bus from the start.
    pub faults: Faults,
    /// The board around the MCU.
    pub board: Board,
    /// The bootloader's time after an external reset, ms.
    pub boot_ms: u32,
    /// What the DAC's EEPROM holds at power-up (a factory part: codes 0, VDD, gain 1).
    pub dac_eeprom: DacEeprom,
    /// How the I²C bus is timed.
    pub twi: Twi,
    /// The bus's rise time, ns (300: the fast-mode limit).
    pub twi_rise_ns: u32,
}

impl FirmwareOptions {
    /// The defaults for `elf`.
    pub fn new(elf: impl Into<PathBuf>) -> Self {
        FirmwareOptions {
            elf: elf.into(),
            harness: None,
            link: None,
            imu_link: None,
            hardware: BridgeHardware::default(),
            sim: SimConfig::default(),
            faults: Faults::default(),
            board: Board::default(),
            boot_ms: OPTIBOOT_BOOT_MS,
            dac_eeprom: DacEeprom::default(),
            twi: Twi::default(),
            twi_rise_ns: 300,
        }
    }
}

/// Faults that belong to the pure mock's emulated firmware and cannot apply
/// to the real one, which decides its own timing and owns its UART.
pub fn refused_fault(f: &Faults) -> Option<&'static str> {
    if f.slow_read_s > 0.0 {
        Some("slow-read is refused with --firmware: the firmware decides its own read timing")
    } else if f.stalled {
        Some("stall is refused with --firmware: the firmware decides its own timing (stop the harness instead)")
    } else if f.corrupt_rate > 0.0 || f.drop_rate > 0.0 {
        Some("corrupt and drop are refused with --firmware: the firmware's UART goes straight to the pty")
    } else if f.flaky_period_s.is_some() {
        Some("flaky is refused with --firmware: use disconnect SECONDS, which the harness plays on its pty")
    } else if f.clock_drift_ppm != 0.0 {
        Some("drift is refused with --firmware: the bridge clock is simavr's, throttled to the host's")
    } else {
        None
    }
}

/// The firmware running in simavr against the chip model; stops when dropped.
pub struct FirmwareMock {
    control: mpsc::Sender<Option<Control>>,
    snapshot: Arc<Mutex<MockSnapshot>>,
    thread: Option<std::thread::JoinHandle<()>>,
    child: Option<Child>,
    link: PathBuf,
    imu_link: PathBuf,
    created: Vec<PathBuf>,
    dir: PathBuf,
}

/// The requests of the harness (docs/firmware.md).
mod op {
    pub const HELLO: u8 = 1;
    pub const POINTER: u8 = 2;
    pub const DATA: u8 = 3;
    pub const READ: u8 = 4;
    pub const TICK: u8 = 5;
    pub const EVENT: u8 = 6;
    pub const PTY: u8 = 7;
    pub const RX: u8 = 8;
}

/// The harness's events.
mod event {
    pub const SCL_FALLS: u8 = 1;
    pub const STACK_USED: u8 = 2;
    pub const IDLE_PERMILLE: u8 = 3;
    pub const SETS: u8 = 4;
    pub const LATENCY_MAX_NS: u8 = 5;
    pub const LATENCY_SUM_US: u8 = 6;
    pub const LATENCY_N: u8 = 7;
    pub const IDLE_CYCLES_PER_SET: u8 = 8;
    pub const RESET: u8 = 9;
    pub const OPEN: u8 = 10;
    pub const BOOT_LOOPS: u8 = 11;
    pub const BOOTLOADER_RX: u8 = 12;
    pub const REGISTER_READ_NS: u8 = 13;
}

const FAULT_NONE: u8 = 0;
const FAULT_SILENT: u8 = 1;
const FAULT_STUCK: u8 = 2;
const CMD_REOPEN_PTY: u8 = 1;
const CMD_RESET_BRIDGE: u8 = 2;
const CMD_POWER_CYCLE: u8 = 3;
const NO_EDGE: u64 = u64::MAX;

impl FirmwareMock {
    /// Starts the harness on `opts.elf` and serves its bus.
    pub fn spawn(opts: FirmwareOptions) -> std::io::Result<FirmwareMock> {
        if let Some(why) = refused_fault(&opts.faults) {
            return Err(std::io::Error::new(std::io::ErrorKind::InvalidInput, why));
        }
        let harness = opts.harness.clone().unwrap_or_else(|| opts.elf.with_file_name("harness"));
        for (what, p) in [("firmware ELF", &opts.elf), ("harness", &harness)] {
            if !p.is_file() {
                return Err(std::io::Error::new(
                    std::io::ErrorKind::NotFound,
                    format!("no {what} at {} (make -C firmware all harness builds both)", p.display()),
                ));
            }
        }
        let dir = std::env::temp_dir().join(format!("bellows-fw-{}-{}", std::process::id(), next_id()));
        std::fs::create_dir_all(&dir)?;
        let socket = dir.join("bus.sock");
        let listener = UnixListener::bind(&socket)?;
        let mut child = Command::new(&harness)
            .arg("--elf")
            .arg(&opts.elf)
            .arg("--socket")
            .arg(&socket)
            .arg("--board")
            .arg(opts.board.name())
            .arg("--boot-ms")
            .arg(opts.boot_ms.to_string())
            .arg("--twi")
            .arg(opts.twi.name())
            .arg("--twi-rise-ns")
            .arg(opts.twi_rise_ns.to_string())
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::inherit())
            .spawn()
            .map_err(|e| std::io::Error::new(e.kind(), format!("starting {}: {e}", harness.display())))?;
        listener.set_nonblocking(true)?;
        let deadline = Instant::now() + Duration::from_secs(10);
        let stream = loop {
            match listener.accept() {
                Ok((s, _)) => break s,
                Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {
                    if let Some(status) = child.try_wait()? {
                        return Err(std::io::Error::other(format!("the harness exited before connecting: {status}")));
                    }
                    if Instant::now() > deadline {
                        let _ = child.kill();
                        return Err(std::io::Error::other("the harness did not connect within 10 s"));
                    }
                    std::thread::sleep(Duration::from_millis(5));
                }
                Err(e) => return Err(e),
            }
        };
        stream.set_nonblocking(false)?;
        let imu_pty = open_pty()?;
        relink(opts.imu_link.as_deref(), &imu_pty.slave_path)?;
        let mut bus = Bus::new(&opts)?;
        // The harness sends HELLO with its pty first: serve it here, so that
        // spawn returns with the link in place.
        let mut stream = stream;
        stream.set_read_timeout(Some(Duration::from_secs(10)))?;
        bus.serve_one(&mut stream)?;
        stream.set_read_timeout(None)?;
        let link_device = bus.link_device.clone().ok_or_else(|| std::io::Error::other("the harness sent no pty"))?;
        relink(opts.link.as_deref(), &link_device)?;
        bus.last_link = Some(link_device.clone());
        let snapshot = Arc::new(Mutex::new(MockSnapshot {
            link_device: link_device.clone(),
            imu_device: imu_pty.slave_path.clone(),
            firmware: Some(FirmwareStats { harness_running: true, ..Default::default() }),
            ..Default::default()
        }));
        let (tx, rx) = mpsc::channel();
        let snap = Arc::clone(&snapshot);
        let link = opts.link.clone().unwrap_or_else(|| link_device.clone());
        let imu_link = opts.imu_link.clone().unwrap_or_else(|| imu_pty.slave_path.clone());
        let created = [opts.link.clone(), opts.imu_link.clone()].into_iter().flatten().collect();
        let thread = std::thread::Builder::new().name("bellows-fw-bus".into()).spawn(move || bus.run(stream, imu_pty, rx, snap))?;
        Ok(FirmwareMock { control: tx, snapshot, thread: Some(thread), child: Some(child), link, imu_link, created, dir })
    }

    /// Path the host opens for the bridge.
    pub fn link_path(&self) -> &Path {
        &self.link
    }

    /// Path the host opens for the IMU.
    pub fn imu_path(&self) -> &Path {
        &self.imu_link
    }

    /// Sends a change to the running model.
    pub fn control(&self, c: Control) {
        let _ = self.control.send(Some(c));
    }

    /// The latest state, with [`MockSnapshot::firmware`] filled in.
    pub fn snapshot(&mut self) -> MockSnapshot {
        let running = self.child.as_mut().is_some_and(|c| matches!(c.try_wait(), Ok(None)));
        let mut s = self.snapshot.lock().map(|s| s.clone()).unwrap_or_default();
        if let Some(f) = s.firmware.as_mut() {
            f.harness_running = running;
        }
        s
    }

    /// Stops the harness and the model, and removes the links.
    pub fn stop(&mut self) {
        if let Some(mut c) = self.child.take() {
            // SIGKILL: the harness holds nothing that needs an orderly end.
            let _ = c.kill();
            let _ = c.wait();
        }
        let _ = self.control.send(None);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
        for l in self.created.drain(..) {
            let _ = std::fs::remove_file(l);
        }
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

impl Drop for FirmwareMock {
    fn drop(&mut self) {
        self.stop();
    }
}

fn next_id() -> u32 {
    use std::sync::atomic::{AtomicU32, Ordering};
    static N: AtomicU32 = AtomicU32::new(0);
    N.fetch_add(1, Ordering::Relaxed)
}

/// One request from the harness.
struct Request {
    op: u8,
    addr: u8,
    t_s: f64,
    data: Vec<u8>,
}

fn read_request(s: &mut UnixStream) -> std::io::Result<Request> {
    let mut h = [0u8; 16];
    s.read_exact(&mut h)?;
    let mut data = vec![0u8; usize::from(h[2])];
    s.read_exact(&mut data)?;
    let t_ns = u64::from_le_bytes([h[8], h[9], h[10], h[11], h[12], h[13], h[14], h[15]]);
    Ok(Request { op: h[0], addr: h[1], t_s: t_ns as f64 * 1e-9, data })
}

/// The DAC output voltage the board's regulator stages are designed for at
/// full scale, volts: the MCP4728's internal 2.048 V reference at gain 2,
/// which the firmware sets at every boot (docs/hardware.md, "0–10 V for the
/// regulators": an op-amp gain of 2.44 makes it 10 V).
pub const DAC_DESIGN_FULL_SCALE_V: f64 = 4.096;

/// Everything on the firmware's bus, and the joint.
struct Bus {
    hw: BridgeHardware,
    chip: EmulatedLdc,
    joint: SimJoint,
    dac: Mcp4728,
    /// The first byte of the DAC write under way (the command), until its STOP.
    dac_first: Option<u8>,
    faults: Faults,
    pointer: u8,
    physics_time_s: f64,
    now_s: f64,
    link_device: Option<PathBuf>,
    stats: FirmwareStats,
    reopen_ms: Option<u32>,
    /// Board commands waiting for the next reply to carry them.
    board_commands: std::collections::VecDeque<u8>,
    latency_sum_us: f64,
    /// The stable path the host opens for the bridge, if one was asked for.
    link: Option<PathBuf>,
    /// The harness's pty that `link` last pointed at.
    last_link: Option<PathBuf>,
}

impl MockBoard for Bus {
    fn joint_mut(&mut self) -> &mut SimJoint {
        &mut self.joint
    }

    fn faults(&self) -> &Faults {
        &self.faults
    }

    fn set_faults(&mut self, faults: Faults) {
        Bus::set_faults(self, faults);
    }

    fn disconnect(&mut self, secs: f64) {
        unplug(self.link.as_deref());
        // Relinked when the harness says where its new pty is, even at the same path.
        self.last_link = None;
        self.reopen_ms = Some((secs * 1e3) as u32);
    }

    fn reset_bridge(&mut self) {
        self.board_commands.push_back(CMD_RESET_BRIDGE);
    }

    fn reset_chip(&mut self) {
        let t = self.now_s;
        let _ = self.chip.write(reg::RESET_DEV, 0x8000, t);
    }

    // The firmware decides its own streaming; the control line refuses this for it.
    fn forget_stream(&mut self) {}

    fn power_cycle(&mut self) {
        // The DAC loses power too, and loads its EEPROM when it comes back.
        self.dac.power_on();
        self.board_commands.push_back(CMD_POWER_CYCLE);
    }
}

impl Bus {
    fn new(opts: &FirmwareOptions) -> std::io::Result<Bus> {
        let joint = SimJoint::new(&opts.sim).map_err(std::io::Error::other)?;
        let mut chip = EmulatedLdc::new(opts.hardware.rp_ohm, opts.sim.seed ^ 0x1DC);
        chip.noise = opts.hardware.noise;
        chip.two_channel = opts.hardware.ldc1612;
        let mut bus = Bus {
            hw: opts.hardware.clone(),
            chip,
            joint,
            dac: Mcp4728::new(opts.dac_eeprom),
            dac_first: None,
            faults: Faults::default(),
            pointer: 0,
            physics_time_s: 0.0,
            now_s: 0.0,
            link_device: None,
            stats: FirmwareStats::default(),
            reopen_ms: None,
            board_commands: std::collections::VecDeque::new(),
            latency_sum_us: 0.0,
            link: opts.link.clone(),
            last_link: None,
        };
        bus.set_faults(opts.faults.clone());
        Ok(bus)
    }

    fn set_faults(&mut self, faults: Faults) {
        super::bridge::apply_plant_faults(&faults, &self.hw, &mut self.chip, &mut self.joint);
        self.faults = faults;
    }

    fn f_clk_hz(&self) -> f64 {
        super::bridge::reference_clock_hz(&self.chip, &self.hw, &self.joint)
    }

    fn frequencies(&self) -> [f64; 4] {
        super::bridge::tank_frequencies(&self.joint, &self.faults, self.f_clk_hz())
    }

    /// Steps the joint and lets the chip convert up to `t_s` (simavr time).
    fn advance(&mut self, t_s: f64) {
        if t_s < self.now_s {
            return; // simavr's time only moves forward; equal stamps are common
        }
        self.now_s = t_s;
        let full = self.hw.dac_full_scale_pa;
        let dac = [0, 1, 2, 3].map(|ch| self.dac.output_v(ch) / DAC_DESIGN_FULL_SCALE_V * full);
        let commands = super::bridge::regulator_commands(dac, &self.faults);
        let _ = self.joint.set_commands_pa(commands);
        super::bridge::step_joint(&mut self.joint, &mut self.physics_time_s, t_s);
        super::bridge::refresh_tanks(&self.faults, &self.hw, &mut self.chip, &self.joint);
        if !super::bridge::chip_clocked(&self.chip, &self.faults) {
            return;
        }
        let f_clk = self.f_clk_hz();
        let f = self.frequencies();
        while self.chip.advance(t_s, f_clk, |_| f).is_some() {}
    }

    fn chip_present(&self) -> bool {
        !self.faults.i2c_silent
    }

    /// Answers one request; replies to those that want one.
    #[allow(clippy::too_many_lines, reason = "one match over the harness's request types, each arm one bus or board operation")]
    fn serve_one(&mut self, s: &mut UnixStream) -> std::io::Result<()> {
        let req = read_request(s)?;
        self.stats.sim_time_s = self.stats.sim_time_s.max(req.t_s);
        let mut status = 0u8;
        let mut data = Vec::new();
        let reply = match req.op {
            op::HELLO => {
                self.link_device = Some(PathBuf::from(String::from_utf8_lossy(&req.data).into_owned()));
                data = vec![self.hw.i2c_address, MCP4728_ADDRESS];
                true
            }
            op::PTY => {
                self.link_device = Some(PathBuf::from(String::from_utf8_lossy(&req.data).into_owned()));
                false
            }
            op::POINTER => {
                self.advance(req.t_s);
                let b = req.data.first().copied().unwrap_or(0);
                if req.addr == self.hw.i2c_address {
                    self.pointer = b;
                    status = u8::from(!reg::exists(b));
                } else if req.addr == MCP4728_ADDRESS {
                    // Busy with its EEPROM, the part acknowledges no command.
                    status = u8::from(self.dac.busy(req.t_s));
                    self.dac_first = (status == 0).then_some(b);
                } else {
                    status = 1;
                }
                true
            }
            op::DATA => {
                self.advance(req.t_s);
                if req.addr == self.hw.i2c_address && req.data.len() == 2 {
                    let v = u16::from_be_bytes([req.data[0], req.data[1]]);
                    let _ = self.chip.write(self.pointer, v, req.t_s);
                } else if req.addr == MCP4728_ADDRESS
                    && let Some(first) = self.dac_first.take()
                {
                    let bytes: Vec<u8> = std::iter::once(first).chain(req.data.iter().copied()).collect();
                    if let Some(Written::Outputs | Written::Eeprom) = self.dac.write(&bytes, req.t_s) {
                        self.stats.dac_writes.push((req.t_s, self.dac.codes()));
                        if let Some(r) = self.stats.board.resets.last_mut()
                            && r.first_dac_write.is_none()
                        {
                            r.first_dac_write = Some((req.t_s, self.dac.codes()));
                        }
                        if self.stats.dac_writes.len() > 256 {
                            self.stats.dac_writes.remove(0);
                        }
                    }
                }
                false
            }
            op::READ => {
                self.advance(req.t_s);
                if req.addr == self.hw.i2c_address {
                    let v = self.chip.read(self.pointer).unwrap_or(0xFFFF);
                    if self.pointer == reg::data_lsb(3) {
                        let sets = self.chip.latched_sets();
                        if sets.iter().any(|&x| x != sets[0]) {
                            self.stats.mixed_sets += 1;
                        } else {
                            self.stats.whole_sets += 1;
                        }
                    }
                    data = v.to_be_bytes().to_vec();
                } else if req.addr == MCP4728_ADDRESS {
                    // The harness says how many bytes of this read it has had.
                    let index = usize::from(req.data.first().copied().unwrap_or(0));
                    data = self.dac.read(index, 2, req.t_s);
                } else {
                    data = vec![0; 2];
                }
                true
            }
            op::TICK => {
                self.advance(req.t_s);
                // The regulators' monitor outputs at ADC0..3, mV: a 0–10 V
                // monitor through the board's 2:1 divider (docs/hardware.md).
                let full = self.hw.dac_full_scale_pa;
                for p in self.joint.pressures_pa() {
                    let mv = (p / full * 5000.0).round().clamp(0.0, 5000.0) as u16;
                    data.extend_from_slice(&mv.to_le_bytes());
                }
                true
            }
            op::EVENT => {
                if let [kind, a, b, c, d] = req.data[..] {
                    self.on_event(kind, u32::from_le_bytes([a, b, c, d]));
                }
                false
            }
            op::RX => {
                self.stats.last_host_byte_s = req.t_s;
                false
            }
            other => return Err(std::io::Error::other(format!("the harness sent an unknown request {other}"))),
        };
        if reply {
            let mut h = [0u8; 16];
            h[0] = status;
            h[1] = u8::from(!self.chip.intb_asserted());
            h[2] = if self.faults.i2c_stuck {
                FAULT_STUCK
            } else if !self.chip_present() {
                FAULT_SILENT
            } else {
                FAULT_NONE
            };
            h[3] = data.len() as u8;
            if let Some(ms) = self.reopen_ms.take() {
                h[4] = CMD_REOPEN_PTY;
                h[5..8].copy_from_slice(&ms.min(0xFF_FFFF).to_le_bytes()[..3]);
            } else if let Some(cmd) = self.board_commands.pop_front() {
                h[4] = cmd;
            }
            let clocked = super::bridge::chip_clocked(&self.chip, &self.faults);
            let next = if self.chip.intb_asserted() || !clocked { None } else { self.chip.next_set_end_s(self.f_clk_hz()) };
            let next_ns = next.map_or(NO_EDGE, |t| (t.max(0.0) * 1e9).ceil() as u64);
            h[8..16].copy_from_slice(&next_ns.to_le_bytes());
            s.write_all(&h)?;
            s.write_all(&data)?;
        }
        Ok(())
    }

    fn on_event(&mut self, kind: u8, v: u32) {
        let s = &mut self.stats;
        match kind {
            event::SCL_FALLS => {
                s.scl_falls = v;
                s.recoveries_seen += 1;
                // The stuck slave has let go: the fault has played out.
                self.faults.i2c_stuck = false;
            }
            event::STACK_USED => s.stack_used_bytes = v,
            event::IDLE_PERMILLE => s.idle_permille = v,
            event::IDLE_CYCLES_PER_SET => s.idle_cycles_per_set = v,
            event::SETS => s.sets_sent = u64::from(v),
            event::LATENCY_MAX_NS => s.latency_max_us = f64::from(v) * 1e-3,
            event::LATENCY_SUM_US => self.latency_sum_us = f64::from(v),
            event::LATENCY_N => s.latency_mean_us = if v > 0 { self.latency_sum_us / f64::from(v) } else { 0.0 },
            event::RESET => {
                let cause = match v {
                    1 => "power_on",
                    2 => "external",
                    3 => "brown_out",
                    4 => "watchdog",
                    _ => "jump",
                };
                s.resets += 1;
                s.board.resets.push(BoardReset { cause, sim_time_s: s.sim_time_s, first_dac_write: None });
                if s.board.resets.len() > 64 {
                    s.board.resets.remove(0);
                }
            }
            event::OPEN => {
                s.board.opens = v;
                s.board.last_open_s = s.sim_time_s;
            }
            event::BOOT_LOOPS => s.board.boot_loops = v,
            event::BOOTLOADER_RX => s.board.bootloader_rx_bytes = v,
            event::REGISTER_READ_NS => s.register_read_us = f64::from(v) * 1e-3,
            _ => {}
        }
    }

    fn run(
        mut self,
        mut stream: UnixStream,
        imu_pty: super::pty::Pty,
        rx: mpsc::Receiver<Option<Control>>,
        snapshot: Arc<Mutex<MockSnapshot>>,
    ) {
        let mut imu = ImuPort::new(imu_pty);
        let mut reconnects = 0u64;
        let mut last_snapshot = Instant::now();
        loop {
            if !take_controls(&rx, &mut self) {
                return;
            }
            if self.serve_one(&mut stream).is_err() {
                // The harness exited (or was killed): nothing more will come.
                if let Ok(mut s) = snapshot.lock()
                    && let Some(f) = s.firmware.as_mut()
                {
                    f.harness_running = false;
                }
                return;
            }
            if self.link_device != self.last_link
                && let Some(dev) = &self.link_device
            {
                if relink(self.link.as_deref(), dev).is_ok() {
                    reconnects += 1;
                }
                self.last_link = self.link_device.clone();
            }
            // The IMU on its own pty, in simavr's time like the joint; no
            // clock is moved by hand here, so the real one hears its bytes.
            let reading = self.joint.imu_reading();
            imu.pump(self.now_s, reading, &crate::clock::RealClock);
            if last_snapshot.elapsed() > Duration::from_millis(20) {
                last_snapshot = Instant::now();
                if let Ok(mut s) = snapshot.lock() {
                    if let Some(dev) = &self.link_device {
                        s.link_device = dev.clone();
                    }
                    s.outputs = self.dac.codes().map(|c| c << 4);
                    s.dac = Some(self.dac.clone());
                    s.pressures_pa = self.joint.pressures_pa();
                    s.inductances_h = self.joint.inductances_h().unwrap_or_default();
                    s.idrive = self.chip.idrive();
                    s.auto_amplitude_wakes = self.chip.auto_amplitude_wakes;
                    s.time_s = self.now_s;
                    s.reconnects = reconnects;
                    // The emulated bridge's other counters (flags against the truth) have
                    // no meaning here: the firmware's own figures are in `firmware`.
                    s.counters.samples_sent = self.stats.sets_sent;
                    let running = s.firmware.as_ref().is_none_or(|f| f.harness_running);
                    s.firmware = Some(FirmwareStats { harness_running: running, ..self.stats.clone() });
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn faults_the_firmware_decides_for_itself_are_refused() {
        for f in [
            Faults { slow_read_s: 1e-4, ..Default::default() },
            Faults { stalled: true, ..Default::default() },
            Faults { corrupt_rate: 0.1, ..Default::default() },
        ] {
            assert!(refused_fault(&f).is_some(), "{f:?}");
        }
        assert!(refused_fault(&Faults { broken_coil: Some(1), i2c_stuck: true, ..Default::default() }).is_none());
    }
}
