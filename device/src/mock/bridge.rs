//! The bridge firmware, emulated: what runs on the microcontroller between
//! the host's serial port, the LDC1614 on I²C and the regulators' DACs.
//!
//! Pure and driven by the time it is given, so that tests run it in virtual
//! time and the pty runner in real time. Streaming works as a firmware on the
//! real part must (docs/bridge-protocol.md, "Streaming"): it waits for the
//! LDC1614's data-ready edge on INTB, stamps the sample with its clock at the
//! edge, then reads STATUS and DATA0..3 MSB/LSB, channel 0 first, each
//! register read taking its I²C time. Channel k must be latched before its
//! next result lands, (k + 1) dwells after the edge; a read that ends later,
//! or a read that starts more than a set period after its edge, is flagged
//! in the sample and counted as an overflow. Every read also records, from
//! the chip's ground truth, whether the four channels really came from one
//! set, so that a bench can check the flags against the truth.

use bellows_model::sim::rng::SimRng;
use bellows_model::sim::{SimConfig, SimJoint};

use super::chip::EmulatedLdc;
use crate::ldc1614::registers::{self as reg};
use crate::protocol::message::{PROTOCOL_VERSION, capability, error_code, reset_cause, sample_flags};
use crate::protocol::{BridgeMessage, FrameDecoder, HostMessage, Sample, Status, encode_bridge};

/// Fixed properties of the emulated bridge hardware.
#[derive(Debug, Clone, PartialEq)]
pub struct BridgeHardware {
    /// Firmware version reported on identify.
    pub firmware: [u8; 3],
    /// The clock on the LDC1614's CLKIN pin (a 40 MHz oscillator on TI's EVM), hertz.
    pub f_clk_hz: f64,
    /// The LDC1614's internal oscillator, hertz: 35–55 MHz, 43.4 MHz typical
    /// (DS-A §6.5). A host that selects it and converts with the typical
    /// figure is off by this one's error, which calibration absorbs.
    pub internal_osc_hz: f64,
    /// The LDC1614's 7-bit I²C address (its ADDR pin: 0x2A low, 0x2B high).
    pub i2c_address: u8,
    /// The part is an LDC1612: same IDs, channels 0 and 1 only.
    pub ldc1612: bool,
    /// Pressure a full-scale DAC count (65 535) commands, gauge, pascals.
    pub dac_full_scale_pa: f64,
    /// Interval of unsolicited status frames while streaming, seconds.
    pub status_interval_s: f64,
    /// Time one 16-bit register read takes on the I²C bus, seconds: S +
    /// address + register + Sr + address + two data bytes + P is 48 bit
    /// times, 134.4 µs at 400 kHz through a 300 ns rise. A sample is nine of
    /// them (STATUS, then DATA0..3 MSB and LSB).
    pub i2c_register_read_s: f64,
    /// From the INTB edge to the first I²C read: the interrupt's latency, seconds.
    pub isr_latency_s: f64,
    /// Ignore I²C timing and convert at whatever rate the host asks (stress testing).
    pub stress: bool,
    /// Output watchdog timeout at power-up, seconds.
    pub watchdog_timeout_s: f64,
    /// Parallel resistance of each tank, ohms (Q·ωL with Q ≈ 180 at 4.6 MHz, 11.7 µH).
    pub rp_ohm: [f64; 4],
    /// Whether the chip adds conversion noise (off for exact comparisons).
    pub noise: bool,
}

impl Default for BridgeHardware {
    fn default() -> Self {
        BridgeHardware {
            firmware: [0, 2, 0],
            f_clk_hz: 40e6,
            internal_osc_hz: 43.4e6,
            i2c_address: reg::I2C_ADDRESS_LOW,
            ldc1612: false,
            dac_full_scale_pa: 0.62e6,
            status_interval_s: 0.1,
            i2c_register_read_s: crate::ldc1614::config::I2C_REGISTER_READ_S,
            isr_latency_s: 5e-6,
            stress: false,
            watchdog_timeout_s: 0.25,
            rp_ohm: [60e3; 4],
            noise: true,
        }
    }
}

/// Faults to inject; all off by default.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Faults {
    /// Probability that each byte sent to the host is corrupted.
    pub corrupt_rate: f64,
    /// Probability that each frame to the host is dropped.
    pub drop_rate: f64,
    /// The bridge hangs: reads nothing, sends nothing, but keeps its outputs.
    pub stalled: bool,
    /// Bridge crystal error, parts per million.
    pub clock_drift_ppm: f64,
    /// A broken coil on this channel: its tank barely oscillates.
    pub broken_coil: Option<usize>,
    /// This channel's frequency is driven past f_REF (a hard over-range).
    pub over_range: Option<usize>,
    /// The bridge waits this long after data-ready before it reads, seconds.
    pub slow_read_s: f64,
    /// This channel's tank loses half its RP: its amplitude drops below
    /// 1.2 V and the chip raises an amplitude flag, with the data still valid.
    pub amplitude: Option<usize>,
    /// No I²C device answers its address: every register access fails (Error I2C).
    pub i2c_silent: bool,
    /// A device holds SDA low: the bridge's next I²C access finds the bus
    /// stuck, recovers it (nine SCL clocks, then STOP) and reports Error
    /// I2C_BUS_RECOVERED; the fault then clears itself, as a real slave lets go.
    pub i2c_stuck: bool,
    /// Metal near each channel's bellows: its inductance drops by this fraction (0 = none).
    pub metal_bias: [f64; 4],
    /// The link drops for one second every this many seconds (a flaky cable), from when it is set.
    pub flaky_period_s: Option<f64>,
    /// No clock on the LDC1614's CLKIN pin: a chip configured for CLKIN
    /// converts nothing, and INTB never falls (one on its internal oscillator runs).
    pub no_clkin: bool,
    /// Two DAC channels wired to each other's regulator (channels 0–3).
    pub dac_swap: Option<(usize, usize)>,
    /// The air supply is off: no regulator can make pressure, and every
    /// monitor reads 0 (`air off` on the control socket).
    pub air_off: bool,
}

/// The regulators' commands from the DAC's, with the wiring and the air
/// supply the faults say.
pub(crate) fn regulator_commands(dac_pa: [f64; 4], faults: &Faults) -> [f64; 4] {
    if faults.air_off {
        return [0.0; 4];
    }
    let mut wiring = [0, 1, 2, 3];
    if let Some((a, b)) = faults.dac_swap {
        wiring.swap(a, b);
    }
    wiring.map(|ch| dac_pa[ch])
}

/// Whether the chip has a reference clock: CLKIN is missing under `no_clkin`.
pub(crate) fn chip_clocked(chip: &EmulatedLdc, faults: &Faults) -> bool {
    !(faults.no_clkin && chip.external_clock())
}

/// Output watchdog state.
#[derive(Debug, Clone, Copy)]
struct Watchdog {
    timeout_s: f64,
    safe_counts: [u16; 4],
    last_heard_s: f64,
    tripped: bool,
}

/// Counters the bridge reports in its status frames, and the ground truth
/// only the emulation knows.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct BridgeCounters {
    /// Samples sent.
    pub samples_sent: u64,
    /// Sets the firmware knows it did not read whole: late reads and sets
    /// lost while INTB was held (what a firmware can observe).
    pub overflows: u32,
    /// Host frames dropped for framing or CRC.
    pub rx_errors: u16,
    /// Failed I²C transactions.
    pub i2c_errors: u16,
    /// Frames dropped by the drop fault.
    pub frames_dropped: u64,
    /// Ground truth: samples whose channels came from two sets, unflagged.
    pub mixed_passed: u64,
    /// Ground truth: samples whose channels came from two sets, flagged.
    pub mixed_flagged: u64,
    /// Ground truth: samples of one whole set that were flagged all the same.
    pub clean_flagged: u64,
    /// Falling INTB edges, as the firmware's INT0 interrupt counts them.
    pub int0_edges: u32,
}

/// What the emulation knows about one sample that a firmware cannot.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SetTruth {
    /// The sample's `sample_seq`.
    pub sample_seq: u32,
    /// Whether its four channels came from more than one conversion set.
    pub mixed: bool,
    /// The sample's [`sample_flags`].
    pub flags: u8,
    /// When the set's last channel really landed (the data-ready edge), mock seconds.
    pub drdy_s: f64,
}

/// Streaming as the host asked for it.
#[derive(Debug, Clone, Copy)]
struct Stream {
    period_s: f64,
    dwell_s: f64,
}

/// The emulated bridge with its chip and joint.
pub struct MockBridge {
    hw: BridgeHardware,
    chip: EmulatedLdc,
    joint: SimJoint,
    faults: Faults,
    decoder: FrameDecoder,
    out: Vec<u8>,
    tx_seq: u16,
    stream: Option<Stream>,
    /// A data-ready edge not yet serviced, mock seconds.
    pending_edge: Option<f64>,
    /// Stress mode: when the next forced set is due.
    next_forced_s: f64,
    next_status_s: f64,
    /// When the last edge was seen, for the no-data-ready check.
    last_edge_s: f64,
    no_drdy_reported: bool,
    sample_seq: u32,
    truth: Vec<SetTruth>,
    outputs: [u16; 4],
    watchdog: Watchdog,
    counters: BridgeCounters,
    physics_time_s: f64,
    rng: SimRng,
    last_rx_decode_errors: u64,
    /// The I²C address the host selected (SelectChip); the bridge starts on 0x2A.
    selected_address: u8,
    /// Stuck buses recovered since power-up.
    bus_recoveries: u16,
    /// Boots since power-on, as the firmware keeps them.
    boot_count: u16,
}

/// The faults of the chip and the plant, applied to them: metal near a
/// bellows shifts its inductance; a broken coil or a weak tank changes its
/// RP. The emulated firmware and the real one in simavr share this, so that a
/// fault means the same whichever bridge runs.
pub(crate) fn apply_plant_faults(faults: &Faults, hw: &BridgeHardware, chip: &mut EmulatedLdc, joint: &mut SimJoint) {
    for (ch, &x) in faults.metal_bias.iter().enumerate() {
        // Bounded by FaultSpec's parser; an out-of-range value keeps the last bias.
        let _ = joint.set_metal_bias(ch, x);
    }
    refresh_tanks(faults, hw, chip, joint);
}

/// Each tank's R_P as the faults and the coils' temperature make it (the
/// copper's resistance rises 0.39 %/K, and R_P = L/(R·C) falls with it).
pub(crate) fn refresh_tanks(faults: &Faults, hw: &BridgeHardware, chip: &mut EmulatedLdc, joint: &SimJoint) {
    let thermal = joint.coil_rp_scale();
    for ch in 0..4 {
        let rp = if faults.broken_coil == Some(ch) {
            500.0
        } else if faults.amplitude == Some(ch) {
            0.5 * hw.rp_ohm[ch] * thermal
        } else {
            hw.rp_ohm[ch] * thermal
        };
        chip.set_rp_ohm(ch, rp);
    }
}

/// Steps the joint's physics in fixed steps from `*physics_time_s` up to `now_s`.
pub(crate) fn step_joint(joint: &mut SimJoint, physics_time_s: &mut f64, now_s: f64) {
    while *physics_time_s + PHYSICS_DT_S <= now_s {
        joint.step(PHYSICS_DT_S);
        *physics_time_s += PHYSICS_DT_S;
    }
}

/// The chip's reference clock as CONFIG.REF_CLK_SRC selects it, hertz, at
/// the joint's temperature (the internal oscillator drifts −13 ppm/K, DS-A §6.5).
pub(crate) fn reference_clock_hz(chip: &EmulatedLdc, hw: &BridgeHardware, joint: &SimJoint) -> f64 {
    let external = chip.external_clock();
    let nominal = if external { hw.f_clk_hz } else { hw.internal_osc_hz };
    nominal * joint.reference_clock_scale(!external)
}

/// The tank frequencies the chip sees now, with the over-range fault applied.
pub(crate) fn tank_frequencies(joint: &SimJoint, faults: &Faults, f_clk_hz: f64) -> [f64; 4] {
    let mut f = joint.frequencies_hz().unwrap_or([f64::NAN; 4]);
    if let Some(ch) = faults.over_range
        && let Some(x) = f.get_mut(ch)
    {
        *x = 1.1 * f_clk_hz; // f_IN above f_REF: a hard over-range (AN959 §3.2)
    }
    f
}

/// A regulator's monitor reading for pressure `p_pa` on a regulator whose
/// full scale is `full_scale_pa`, as a 10-bit ADC's code scaled to 16 bits.
pub fn monitor_counts(p_pa: f64, full_scale_pa: f64) -> u16 {
    let code10 = (p_pa / full_scale_pa * 1023.0).round().clamp(0.0, 1023.0) as u16;
    code10 << 6
}

/// Register reads per sample: STATUS, then DATA0..3 MSB and LSB.
const READS_PER_SET: f64 = 9.0;

/// Physics step of the joint, seconds.
const PHYSICS_DT_S: f64 = 1e-3;

impl MockBridge {
    /// A bridge at power-up, its chip asleep and its outputs at 0 Pa.
    pub fn new(hw: BridgeHardware, sim: &SimConfig) -> Result<Self, bellows_model::ModelError> {
        let joint = SimJoint::new(sim)?;
        let mut chip = EmulatedLdc::new(hw.rp_ohm, sim.seed ^ 0x1DC);
        chip.noise = hw.noise;
        chip.two_channel = hw.ldc1612;
        let watchdog = Watchdog { timeout_s: hw.watchdog_timeout_s, safe_counts: [0; 4], last_heard_s: 0.0, tripped: false };
        Ok(MockBridge {
            hw,
            chip,
            joint,
            faults: Faults::default(),
            decoder: FrameDecoder::new(),
            out: Vec::with_capacity(4096),
            tx_seq: 0,
            stream: None,
            pending_edge: None,
            next_forced_s: 0.0,
            next_status_s: 0.0,
            last_edge_s: 0.0,
            no_drdy_reported: false,
            sample_seq: 0,
            truth: Vec::new(),
            outputs: [0; 4],
            watchdog,
            counters: BridgeCounters::default(),
            physics_time_s: 0.0,
            rng: SimRng::new(sim.seed ^ 0xFA17),
            last_rx_decode_errors: 0,
            selected_address: reg::I2C_ADDRESS_LOW,
            bus_recoveries: 0,
            boot_count: 0,
        })
    }

    /// The MCU restarts (`cause`, a [`reset_cause`] code), as the reference
    /// firmware does: streaming stops, the outputs are vented, the output
    /// watchdog goes back to its power-up setting, the chip is addressed at
    /// 0x2A again, and a 0x00 and a Boot frame are the first things sent. The chip and
    /// the joint are other parts and carry on.
    pub fn reset(&mut self, cause: u8, now_s: f64) {
        self.stream = None;
        self.pending_edge = None;
        self.out.clear();
        self.decoder = FrameDecoder::new();
        self.outputs = [0; 4];
        self.watchdog = Watchdog { timeout_s: self.hw.watchdog_timeout_s, safe_counts: [0; 4], last_heard_s: now_s, tripped: false };
        self.selected_address = reg::I2C_ADDRESS_LOW;
        self.no_drdy_reported = false;
        self.boot_count = if cause == reset_cause::POWER_ON { 1 } else { self.boot_count.wrapping_add(1) };
        // A delimiter first, as the firmware's UART sends at start: a frame
        // the reset cut short ends there instead of swallowing the Boot frame.
        self.out.push(0);
        let f = self.hw.firmware;
        self.send(BridgeMessage::Boot {
            protocol_version: PROTOCOL_VERSION,
            firmware: f,
            reset_cause: cause,
            reset_flags: 0,
            boot_count: self.boot_count,
        });
    }

    /// Boot frames the bridge has sent since power-on.
    pub fn boot_count(&self) -> u16 {
        self.boot_count
    }

    /// The simulated joint (payload, tip force, metal bias, truth).
    pub fn joint(&self) -> &SimJoint {
        &self.joint
    }

    /// The simulated joint, mutable.
    pub fn joint_mut(&mut self) -> &mut SimJoint {
        &mut self.joint
    }

    /// The emulated chip.
    pub fn chip(&self) -> &EmulatedLdc {
        &self.chip
    }

    /// Takes the ground truth of the samples sent since the last call.
    pub fn take_truth(&mut self) -> Vec<SetTruth> {
        std::mem::take(&mut self.truth)
    }

    /// Faults now in force.
    pub fn faults(&self) -> &Faults {
        &self.faults
    }

    /// Replaces the faults.
    pub fn set_faults(&mut self, faults: Faults) {
        apply_plant_faults(&faults, &self.hw, &mut self.chip, &mut self.joint);
        self.faults = faults;
    }

    /// Counters.
    pub fn counters(&self) -> BridgeCounters {
        self.counters
    }

    /// DAC counts on the outputs now.
    pub fn outputs(&self) -> [u16; 4] {
        self.outputs
    }

    /// Whether the output watchdog holds the outputs safe.
    pub fn watchdog_tripped(&self) -> bool {
        self.watchdog.tripped
    }

    /// Whether samples are being streamed.
    pub fn streaming(&self) -> bool {
        self.stream.is_some()
    }

    /// The bridge's microsecond clock at host time `now_s` (drifts with the fault).
    pub fn clock_us(&self, now_s: f64) -> u32 {
        let t = now_s * (1.0 + self.faults.clock_drift_ppm * 1e-6);
        // The clock wraps at 2³² µs (71.6 minutes), as a 32-bit MCU timer does.
        ((t * 1e6) as u64 & 0xFFFF_FFFF) as u32
    }

    /// Pressure the DACs command, pascals.
    fn commands_pa(&self) -> [f64; 4] {
        regulator_commands(self.outputs.map(|c| f64::from(c) / 65535.0 * self.hw.dac_full_scale_pa), &self.faults)
    }

    /// Streaming stops, with no word to the host; everything else goes on.
    pub fn forget_stream(&mut self) {
        self.stream = None;
        self.pending_edge = None;
    }

    /// The LDC1614 resets, as when its supply sags: every register at its
    /// default, the chip asleep. The bridge goes on as it was.
    pub fn reset_chip(&mut self, now_s: f64) {
        let _ = self.chip.write(reg::RESET_DEV, 0x8000, now_s);
    }

    fn send(&mut self, msg: BridgeMessage) {
        if self.faults.drop_rate > 0.0 && self.rng.uniform() < self.faults.drop_rate {
            self.counters.frames_dropped += 1;
            self.tx_seq = self.tx_seq.wrapping_add(1);
            return;
        }
        let start = self.out.len();
        encode_bridge(&msg, self.tx_seq, &mut self.out);
        self.tx_seq = self.tx_seq.wrapping_add(1);
        if self.faults.corrupt_rate > 0.0 {
            for b in &mut self.out[start..] {
                if self.rng.uniform() < self.faults.corrupt_rate {
                    *b ^= 1 << (self.rng.next_u64() % 8);
                }
            }
        }
    }

    /// Takes the bytes queued for the host.
    pub fn take_output(&mut self) -> Vec<u8> {
        std::mem::take(&mut self.out)
    }

    /// Bytes from the host at time `now_s`.
    pub fn receive(&mut self, bytes: &[u8], now_s: f64) {
        if self.faults.stalled {
            return;
        }
        let mut frames = Vec::new();
        self.decoder.push(bytes, |r| frames.push(r));
        let s = self.decoder.stats();
        let errors = s.crc_errors + s.malformed + s.oversize;
        self.counters.rx_errors = self.counters.rx_errors.wrapping_add((errors - self.last_rx_decode_errors) as u16);
        self.last_rx_decode_errors = errors;
        for frame in frames.into_iter().flatten() {
            self.watchdog.last_heard_s = now_s;
            match HostMessage::parse(&frame) {
                Ok(msg) => self.handle(msg, frame.seq, now_s),
                Err(crate::protocol::MessageError::UnknownType(t)) => {
                    self.send(BridgeMessage::Error { for_seq: frame.seq, for_type: t, code: error_code::UNKNOWN_TYPE, detail: 0 })
                }
                Err(crate::protocol::MessageError::BadLength { msg_type, len }) => self.send(BridgeMessage::Error {
                    for_seq: frame.seq,
                    for_type: msg_type,
                    code: error_code::BAD_LENGTH,
                    detail: len as u16,
                }),
            }
        }
    }

    #[allow(
        clippy::too_many_lines,
        reason = "one match over the host's message types, as the firmware's handle() is, so that the two read side by side"
    )]
    fn handle(&mut self, msg: HostMessage, seq: u16, now_s: f64) {
        let t = msg.kind();
        if self.faults.i2c_stuck
            && matches!(msg, HostMessage::WriteRegister { .. } | HostMessage::ReadRegister { .. } | HostMessage::SetOutputs { .. })
        {
            self.recover_bus();
        }
        let ack = BridgeMessage::Ack { for_seq: seq, for_type: t };
        let refuse = |code: u8, detail: u16| BridgeMessage::Error { for_seq: seq, for_type: t, code, detail };
        let reply = match msg {
            HostMessage::Identify => {
                let mut caps = capability::LDC1614 | capability::REGULATORS | capability::OUTPUT_WATCHDOG;
                if self.hw.stress {
                    caps |= capability::STRESS;
                }
                BridgeMessage::IdentifyReply {
                    protocol_version: PROTOCOL_VERSION,
                    firmware: self.hw.firmware,
                    capabilities: caps,
                    clock_hz: 1_000_000,
                    channels: 4,
                }
            }
            HostMessage::SelectChip { i2c_address } => {
                if self.stream.is_some() || ![reg::I2C_ADDRESS_LOW, reg::I2C_ADDRESS_HIGH].contains(&i2c_address) {
                    refuse(error_code::BAD_ARGUMENT, u16::from(i2c_address))
                } else {
                    self.selected_address = i2c_address;
                    ack
                }
            }
            // Nothing acknowledges an address no chip has: the TWI transaction NACKs.
            HostMessage::WriteRegister { addr, .. } | HostMessage::ReadRegister { addr }
                if self.selected_address != self.hw.i2c_address || self.faults.i2c_silent =>
            {
                self.counters.i2c_errors = self.counters.i2c_errors.wrapping_add(1);
                refuse(error_code::I2C, u16::from(addr))
            }
            HostMessage::WriteRegister { addr, value } => {
                self.advance(now_s);
                match self.chip.write(addr, value, now_s) {
                    Ok(()) => ack,
                    Err(_) => {
                        self.counters.i2c_errors = self.counters.i2c_errors.wrapping_add(1);
                        refuse(error_code::I2C, u16::from(addr))
                    }
                }
            }
            // The emulated bridge's DAC is an ideal part, set up as the
            // firmware sets it: its outputs are the commanded codes, and its
            // EEPROM holds the vented state.
            HostMessage::ReadDac => {
                let mut bytes = [0u8; 24];
                for ch in 0..4 {
                    let input = crate::dac::DacChannel { code: self.outputs[ch] >> 4, ..crate::dac::DacChannel::VENTED };
                    let e = crate::dac::DacChannel::VENTED;
                    let status = 0xC0 | ((ch as u8) << 4);
                    bytes[6 * ch..6 * ch + 6].copy_from_slice(&[status, input.upper(), input.code as u8, status, e.upper(), e.code as u8]);
                }
                BridgeMessage::DacState { bytes }
            }
            HostMessage::PersistDacSafe => {
                self.outputs = [0; 4];
                ack
            }
            HostMessage::ScanBus => {
                if self.stream.is_some() {
                    refuse(error_code::BAD_ARGUMENT, 0)
                } else {
                    let ldc = if self.faults.i2c_silent {
                        0
                    } else if self.hw.i2c_address == reg::I2C_ADDRESS_LOW {
                        1
                    } else {
                        2
                    };
                    let dac = if self.faults.i2c_silent { 0 } else { 4 };
                    BridgeMessage::BusScan { present: ldc | dac, dac_address: super::firmware::MCP4728_ADDRESS }
                }
            }
            HostMessage::ReadRegister { addr } => {
                self.advance(now_s);
                match self.chip.read(addr) {
                    Ok(value) => BridgeMessage::RegisterValue { addr, value },
                    Err(_) => {
                        self.counters.i2c_errors = self.counters.i2c_errors.wrapping_add(1);
                        refuse(error_code::I2C, u16::from(addr))
                    }
                }
            }
            HostMessage::StartStream { period_us, dwell_ns } => {
                if period_us < 100 || dwell_ns == 0 {
                    refuse(error_code::BAD_ARGUMENT, 0)
                } else {
                    self.advance(now_s);
                    // A data-ready left from before the start is of unknown age:
                    // read STATUS once to clear it, and start at the next edge.
                    let _ = self.chip.read(reg::STATUS);
                    self.pending_edge = None;
                    self.stream = Some(Stream { period_s: f64::from(period_us) * 1e-6, dwell_s: f64::from(dwell_ns) * 1e-9 });
                    self.next_forced_s = now_s;
                    self.next_status_s = now_s;
                    self.last_edge_s = now_s;
                    self.no_drdy_reported = false;
                    ack
                }
            }
            HostMessage::StopStream => {
                self.stream = None;
                self.pending_edge = None;
                ack
            }
            HostMessage::SetOutputs { counts } => {
                self.advance(now_s);
                self.outputs = counts;
                self.watchdog.tripped = false;
                ack
            }
            HostMessage::Heartbeat => ack,
            HostMessage::ConfigureWatchdog { timeout_ms, safe_counts } => {
                if timeout_ms < 10 {
                    refuse(error_code::BAD_ARGUMENT, timeout_ms)
                } else {
                    self.watchdog.timeout_s = f64::from(timeout_ms) * 1e-3;
                    self.watchdog.safe_counts = safe_counts;
                    ack
                }
            }
            HostMessage::GetStatus => BridgeMessage::Status(self.status(now_s)),
        };
        self.send(reply);
    }

    /// The regulators' monitor outputs as the bridge's ADC reads them: a
    /// 0–10 V monitor (0 to the full-scale pressure) through a 2:1 divider
    /// onto the 5 V, 10-bit ADC, scaled to 16 bits.
    fn monitors(&self) -> [u16; 4] {
        self.joint.pressures_pa().map(|p| monitor_counts(p, self.hw.dac_full_scale_pa))
    }

    /// What the firmware does on finding SDA held low: nine clocks, a STOP,
    /// and one asynchronous report.
    fn recover_bus(&mut self) {
        self.faults.i2c_stuck = false;
        self.bus_recoveries = self.bus_recoveries.wrapping_add(1);
        let detail = self.bus_recoveries;
        self.send(BridgeMessage::Error { for_seq: 0, for_type: 0, code: error_code::I2C_BUS_RECOVERED, detail });
    }

    fn status(&self, now_s: f64) -> Status {
        Status {
            time_us: self.clock_us(now_s),
            buffered: 0,
            overflows: self.counters.overflows,
            i2c_errors: self.counters.i2c_errors,
            rx_errors: self.counters.rx_errors,
            watchdog_tripped: u8::from(self.watchdog.tripped),
            outputs: self.outputs,
            monitors: self.monitors(),
            scope: Some(crate::protocol::StatusScope {
                int0_edges: self.counters.int0_edges,
                sets_read: self.sample_seq,
                intb_low: u8::from(self.chip.intb_asserted()),
                register_read_ticks: (self.hw.i2c_register_read_s * 2e6).round() as u16,
                edge_to_last_read_max_us: (READS_PER_SET * self.hw.i2c_register_read_s * 1e6).round() as u16,
            }),
        }
    }

    /// Steps the joint's physics to `now_s` and lets the chip convert up to
    /// it. While streaming with no edge pending, the chip stops at the next
    /// data-ready edge, which becomes the pending edge: the firmware reacts
    /// there, and no later conversion may land before its reads (whoever
    /// called, a register command or the poll).
    fn advance(&mut self, now_s: f64) {
        self.advance_chip(now_s, true);
    }

    /// As [`Self::advance`]; with `stop_at_edge` false the chip runs through
    /// to `now_s` and an edge on the way is only noted (during a set's reads,
    /// which must see every result that lands before each read ends).
    fn advance_chip(&mut self, now_s: f64, stop_at_edge: bool) {
        let commands = self.commands_pa();
        if self.joint.set_commands_pa(commands).is_err() {
            // Counts are finite by construction; keep the previous commands otherwise.
        }
        step_joint(&mut self.joint, &mut self.physics_time_s, now_s);
        refresh_tanks(&self.faults, &self.hw, &mut self.chip, &self.joint);
        if self.hw.stress || !chip_clocked(&self.chip, &self.faults) {
            return; // stress mode converts at the poll instead; no clock, no conversions
        }
        let f_clk = self.f_clk_hz();
        let frequencies = self.frequencies();
        while let Some(edge) = self.chip.advance(now_s, f_clk, |_| frequencies) {
            self.counters.int0_edges = self.counters.int0_edges.wrapping_add(1);
            if self.stream.is_some() && self.pending_edge.is_none() {
                self.pending_edge = Some(edge);
                self.last_edge_s = edge;
                if stop_at_edge {
                    return;
                }
            }
        }
    }

    /// The chip's reference clock as CONFIG.REF_CLK_SRC selects it, hertz.
    fn f_clk_hz(&self) -> f64 {
        reference_clock_hz(&self.chip, &self.hw, &self.joint)
    }

    /// The tank frequencies the chip sees now, with the over-range fault applied.
    fn frequencies(&self) -> [f64; 4] {
        tank_frequencies(&self.joint, &self.faults, self.f_clk_hz())
    }

    /// Runs the firmware's loop up to `now_s`: watchdog, streaming, status.
    pub fn poll(&mut self, now_s: f64) {
        if self.faults.stalled {
            return;
        }
        // The output watchdog: silence from the host puts the outputs in their safe state.
        if !self.watchdog.tripped && now_s - self.watchdog.last_heard_s > self.watchdog.timeout_s {
            self.watchdog.tripped = true;
            self.advance(now_s);
            self.outputs = self.watchdog.safe_counts;
            self.send(BridgeMessage::Error { for_seq: 0, for_type: 0, code: error_code::WATCHDOG, detail: 0 });
        }
        let Some(stream) = self.stream else {
            self.advance(now_s);
            return;
        };
        if self.hw.stress {
            self.poll_stress(now_s, stream);
        } else {
            loop {
                if self.pending_edge.is_none() {
                    self.advance(now_s);
                }
                let Some(edge) = self.pending_edge else { break };
                let start = self.read_start(edge);
                if start + READS_PER_SET * self.hw.i2c_register_read_s > now_s {
                    break; // the reads of this set are still under way
                }
                self.pending_edge = None;
                self.read_set(edge, start, stream);
            }
            // INTB unwired, the chip asleep or unpowered: say so once.
            let waited = ((now_s - self.last_edge_s) / stream.period_s).floor();
            if waited > f64::from(crate::protocol::message::NO_DATA_READY_PERIODS) && !self.no_drdy_reported {
                self.no_drdy_reported = true;
                self.send(BridgeMessage::Error {
                    for_seq: 0,
                    for_type: 0,
                    code: error_code::NO_DATA_READY,
                    detail: waited.min(65535.0) as u16,
                });
            }
        }
        if now_s >= self.next_status_s {
            self.next_status_s = now_s + self.hw.status_interval_s;
            let s = self.status(now_s);
            self.send(BridgeMessage::Status(s));
        }
    }

    /// When the firmware's first I²C read after the edge at `edge` begins:
    /// after its interrupt latency and any slow-read fault.
    fn read_start(&self, edge: f64) -> f64 {
        edge + self.hw.isr_latency_s + self.faults.slow_read_s
    }

    /// Reads one set after the data-ready edge at `edge`, the first I²C read
    /// starting at `start`: nine register reads, each advancing the chip to
    /// its own end, so that results landing mid-read are what gets read.
    fn read_set(&mut self, edge: f64, start: f64, stream: Stream) {
        if self.faults.i2c_stuck {
            self.recover_bus();
        }
        if self.faults.i2c_silent {
            self.counters.i2c_errors = self.counters.i2c_errors.wrapping_add(1);
            self.send(BridgeMessage::Error { for_seq: 0, for_type: 0, code: error_code::I2C, detail: u16::from(reg::STATUS) });
            return;
        }
        let r = self.hw.i2c_register_read_s;
        let mut flags = 0u8;
        // Sets that completed while INTB was held merged into this one edge.
        let held = start - edge;
        let lost = (held / stream.period_s).floor();
        if lost >= 1.0 {
            flags |= sample_flags::MISSED_EDGE;
        }
        self.advance_chip(start + r, false);
        let st = self.chip.read(reg::STATUS).unwrap_or(0);
        let mut data = [0u32; 4];
        for (ch, d) in data.iter_mut().enumerate() {
            let msb_end = start + (2.0 + 2.0 * ch as f64) * r;
            self.advance_chip(msb_end, false);
            let msb = self.chip.read(reg::data_msb(ch)).unwrap_or(0);
            // Channel ch's next result lands (ch + 1) dwells after the edge.
            if msb_end - edge > (ch as f64 + 1.0) * stream.dwell_s {
                flags |= sample_flags::LATE_READ;
            }
            self.advance_chip(msb_end + r, false);
            let lsb = self.chip.read(reg::data_lsb(ch)).unwrap_or(0);
            *d = (u32::from(msb) << 16) | u32::from(lsb);
        }
        if flags != 0 {
            let missed = if lost >= 1.0 { lost as u32 } else { 1 };
            self.counters.overflows = self.counters.overflows.wrapping_add(missed);
            if lost >= 1.0 {
                self.send(BridgeMessage::Error { for_seq: 0, for_type: 0, code: error_code::OVERFLOW, detail: missed.min(0xFFFF) as u16 });
            }
        }
        let sets = self.chip.latched_sets();
        let mixed = sets.iter().any(|&x| x != sets[0]);
        match (mixed, flags != 0) {
            (true, false) => self.counters.mixed_passed += 1,
            (true, true) => self.counters.mixed_flagged += 1,
            (false, true) => self.counters.clean_flagged += 1,
            (false, false) => {}
        }
        self.emit(edge, st, data, flags, mixed);
    }

    /// The stress mode's shortcut: a whole set is forced at every period and
    /// read at once, ignoring conversion and I²C time (documented as such).
    fn poll_stress(&mut self, now_s: f64, stream: Stream) {
        while self.next_forced_s <= now_s {
            let t = self.next_forced_s;
            self.advance(t);
            let f = self.frequencies();
            let f_clk = self.f_clk_hz();
            self.chip.force_set(t, f_clk, f);
            let st = self.chip.read(reg::STATUS).unwrap_or(0);
            let mut data = [0u32; 4];
            for (ch, d) in data.iter_mut().enumerate() {
                let msb = self.chip.read(reg::data_msb(ch)).unwrap_or(0);
                let lsb = self.chip.read(reg::data_lsb(ch)).unwrap_or(0);
                *d = (u32::from(msb) << 16) | u32::from(lsb);
            }
            self.emit(t, st, data, 0, false);
            self.next_forced_s += stream.period_s;
            // After a long pause (a stall), do not replay every missed set.
            if now_s - self.next_forced_s > 0.5 {
                self.next_forced_s = now_s;
            }
        }
    }

    fn emit(&mut self, edge: f64, status: u16, data: [u32; 4], flags: u8, mixed: bool) {
        // The firmware stamps the sample in its INTB interrupt.
        let sample = Sample { sample_seq: self.sample_seq, time_us: self.clock_us(edge + self.hw.isr_latency_s), status, data, flags };
        if self.truth.len() < 1 << 16 {
            self.truth.push(SetTruth { sample_seq: self.sample_seq, mixed, flags, drdy_s: edge });
        }
        self.sample_seq = self.sample_seq.wrapping_add(1);
        self.counters.samples_sent += 1;
        self.send(BridgeMessage::Sample(sample));
    }

    /// When the firmware next has something to do, host seconds.
    pub fn next_deadline_s(&self) -> f64 {
        let watchdog = if self.watchdog.tripped { f64::INFINITY } else { self.watchdog.last_heard_s + self.watchdog.timeout_s };
        let Some(stream) = self.stream else { return watchdog.min(self.physics_time_s + 0.01) };
        let next = if self.hw.stress {
            self.next_forced_s
        } else {
            match self.pending_edge {
                Some(edge) => self.read_start(edge) + READS_PER_SET * self.hw.i2c_register_read_s,
                None => self.chip.next_set_end_s(self.f_clk_hz()).unwrap_or(self.physics_time_s + stream.period_s),
            }
        };
        next.min(watchdog).min(self.next_status_s)
    }

    /// The host went away (the USB link dropped): streaming stops, the
    /// watchdog keeps running, queued output is discarded.
    pub fn host_lost(&mut self) {
        self.stream = None;
        self.pending_edge = None;
        self.out.clear();
    }
}
