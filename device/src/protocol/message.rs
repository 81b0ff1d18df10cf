//! The bridge's messages, split by direction, with their byte layouts.
//!
//! All multi-byte fields are little-endian. docs/bridge-protocol.md is the
//! specification. The host and the emulated bridge share these types, so
//! the two cannot drift apart; the firmware's C (`firmware/bridge/protocol.h`)
//! is checked against them by a test that parses its codes and lengths.

use super::frame::RawFrame;

/// The protocol version this implementation speaks (identify reply byte 0).
///
/// Version 2 (this one) reads each set on the LDC1614's data-ready edge:
/// StartStream carries the chip's set period and shortest channel dwell, and
/// each Sample carries [`sample_flags`] that say whether its four channels are
/// sure to come from one conversion set. Version 1 polled STATUS.
pub const PROTOCOL_VERSION: u8 = 2;

/// While streaming, a bridge that has seen no data-ready edge for more than
/// this many set periods reports Error NO_DATA_READY (once, until an edge
/// comes), and the host re-configures the chip: an LDC1614 whose supply
/// sagged has reset to its defaults, asleep.
pub const NO_DATA_READY_PERIODS: u32 = 2;

/// Bits of [`Sample::flags`]: why the bridge cannot be sure that a sample's
/// four channels come from one conversion set. Any bit set flags the sample.
pub mod sample_flags {
    /// A channel's DATAx_MSB read ended after that channel's next result
    /// could have landed (data-ready edge + (k + 1) shortest dwells for
    /// channel k): the read came too late, or the dwell is shorter than a read.
    pub const LATE_READ: u8 = 1 << 0;
    /// A data-ready edge arrived while the previous set was still being read,
    /// or INTB was still asserted when the read ended: sets went unread.
    pub const MISSED_EDGE: u8 = 1 << 1;
}

/// Capability bits of the identify reply.
pub mod capability {
    /// An LDC1614 sits on the bridge's I²C bus.
    pub const LDC1614: u32 = 1 << 0;
    /// Four regulator outputs (DACs).
    pub const REGULATORS: u32 = 1 << 1;
    /// The output watchdog is implemented.
    pub const OUTPUT_WATCHDOG: u32 = 1 << 2;
    /// Streaming faster than the I²C bus allows (the mock's stress mode).
    pub const STRESS: u32 = 1 << 3;
}

/// Message type codes. Host → bridge are below 0x80, bridge → host above.
pub mod kind {
    /// Host: ask for the identify reply.
    pub const IDENTIFY: u8 = 0x01;
    /// Host: write an LDC1614 register.
    pub const WRITE_REGISTER: u8 = 0x02;
    /// Host: read an LDC1614 register.
    pub const READ_REGISTER: u8 = 0x03;
    /// Host: start streaming samples.
    pub const START_STREAM: u8 = 0x04;
    /// Host: stop streaming.
    pub const STOP_STREAM: u8 = 0x05;
    /// Host: set the four regulator outputs.
    pub const SET_OUTPUTS: u8 = 0x06;
    /// Host: I am alive (feeds the output watchdog).
    pub const HEARTBEAT: u8 = 0x07;
    /// Host: configure the output watchdog.
    pub const CONFIGURE_WATCHDOG: u8 = 0x08;
    /// Host: ask for a status report now.
    pub const GET_STATUS: u8 = 0x09;
    /// Host → bridge: which I²C address the LDC1614 is at.
    pub const SELECT_CHIP: u8 = 0x0A;
    /// Host: read the DAC's 24 bytes back.
    pub const READ_DAC: u8 = 0x0B;
    /// Host: write the vented state to the DAC's EEPROM.
    pub const PERSIST_DAC_SAFE: u8 = 0x0C;
    /// Host: which of the bus's expected addresses acknowledge.
    pub const SCAN_BUS: u8 = 0x0D;
    /// Bridge: identify reply.
    pub const IDENTIFY_REPLY: u8 = 0x81;
    /// Bridge: a register's value.
    pub const REGISTER_VALUE: u8 = 0x82;
    /// Bridge: one four-channel sample.
    pub const SAMPLE: u8 = 0x83;
    /// Bridge: a command was carried out.
    pub const ACK: u8 = 0x84;
    /// Bridge: a command failed, or an asynchronous fault.
    pub const ERROR: u8 = 0x85;
    /// Bridge: periodic status.
    pub const STATUS: u8 = 0x86;
    /// Bridge: the firmware has just started (sent once, unasked).
    pub const BOOT: u8 = 0x87;
    /// Bridge: the DAC's 24 bytes, in answer to ReadDac.
    pub const DAC_STATE: u8 = 0x88;
    /// Bridge: which addresses acknowledged, in answer to ScanBus.
    pub const BUS_SCAN: u8 = 0x89;
}

/// Why the bridge's MCU last started, as its [`BridgeMessage::Boot`] says.
///
/// The firmware reads the reset flags the bootloader hands over in r2
/// (Optiboot 4.6 and later) and the MCUSR register otherwise; Arduino's
/// Optiboot 4.4 clears MCUSR and hands nothing over, so on an Uno or a
/// new-bootloader Nano most resets read [`UNKNOWN`]. A reset the firmware's
/// own watchdog caused is known on any bootloader: the firmware leaves a
/// marker in RAM that no reset clears before it lets the watchdog fire.
pub mod reset_cause {
    /// The flags were cleared before the firmware could read them.
    pub const UNKNOWN: u8 = 0;
    /// Power was applied (PORF).
    pub const POWER_ON: u8 = 1;
    /// The RESET pin: a DTR reset by a host opening the port, or the button (EXTRF).
    pub const EXTERNAL: u8 = 2;
    /// The supply sagged below the brown-out level (BORF).
    pub const BROWN_OUT: u8 = 3;
    /// An AVR watchdog reset the firmware did not ask for (WDRF): a bootloader's own timeout.
    pub const WATCHDOG: u8 = 4;
    /// The firmware's watchdog: its main loop stalled, and it put the outputs at rest first.
    pub const WATCHDOG_FIRMWARE: u8 = 5;

    /// The cause's name as logs, events and JSON spell it; `None` for a code this host does not know.
    pub fn name(cause: u8) -> Option<&'static str> {
        Some(match cause {
            UNKNOWN => "unknown",
            POWER_ON => "power_on",
            EXTERNAL => "external",
            BROWN_OUT => "brown_out",
            WATCHDOG => "watchdog",
            WATCHDOG_FIRMWARE => "watchdog_firmware",
            _ => return None,
        })
    }
}

/// A message from the host to the bridge.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum HostMessage {
    /// Ask for [`BridgeMessage::IdentifyReply`].
    Identify,
    /// Write `value` to LDC1614 register `addr`.
    WriteRegister {
        /// Register address.
        addr: u8,
        /// Value.
        value: u16,
    },
    /// Read LDC1614 register `addr`.
    ReadRegister {
        /// Register address.
        addr: u8,
    },
    /// Start reading a sample on every data-ready edge of the LDC1614.
    StartStream {
        /// The chip's conversion set period as the host computes it, µs
        /// (≥ 100): the bridge reports Error NO_DATA_READY when no edge comes
        /// within [`NO_DATA_READY_PERIODS`], and the mock's stress mode converts at it.
        period_us: u32,
        /// The shortest channel dwell (settle + conversion + switch delay),
        /// ns: channel k's MSB must be read within (k + 1) dwells of the edge.
        dwell_ns: u32,
    },
    /// Stop streaming.
    StopStream,
    /// Set the four DAC outputs (counts).
    SetOutputs {
        /// DAC counts of regulators 1…4.
        counts: [u16; 4],
    },
    /// Feed the output watchdog.
    Heartbeat,
    /// Configure the output watchdog.
    ConfigureWatchdog {
        /// Silence from the host after which outputs go safe, ms (≥ 10).
        timeout_ms: u16,
        /// DAC counts of the safe state.
        safe_counts: [u16; 4],
    },
    /// Ask for [`BridgeMessage::Status`] now.
    GetStatus,
    /// Address the LDC1614 at `i2c_address` from now on (0x2A or 0x2B; the
    /// bridge starts on 0x2A). Refused with BAD_ARGUMENT for any other address
    /// and while streaming; it does not probe the bus: the next register access does.
    SelectChip {
        /// The chip's 7-bit I²C address.
        i2c_address: u8,
    },
    /// Read the MCP4728's 24 bytes back ([`BridgeMessage::DacState`]).
    ReadDac,
    /// Write the vented state (code 0, the internal reference, gain 2,
    /// normal mode) to the outputs and then to the MCP4728's EEPROM, so that
    /// a power-up before the firmware runs vents the joint too; Ack once the
    /// part reads ready again (tens of ms), Error DAC if it did not take.
    PersistDacSafe,
    /// Address each of 0x2A, 0x2B and the DAC's address (START, SLA+W,
    /// STOP) and say which acknowledge ([`BridgeMessage::BusScan`]). Refused
    /// with BAD_ARGUMENT while streaming.
    ScanBus,
}

/// Error codes of [`BridgeMessage::Error`].
pub mod error_code {
    /// The message type is not known.
    pub const UNKNOWN_TYPE: u8 = 1;
    /// The payload has the wrong length for its type.
    pub const BAD_LENGTH: u8 = 2;
    /// An argument is out of range (e.g. a reserved register, a period too short).
    pub const BAD_ARGUMENT: u8 = 3;
    /// The I²C transaction with the LDC1614 failed.
    pub const I2C: u8 = 4;
    /// The output watchdog fired; outputs are in the safe state.
    pub const WATCHDOG: u8 = 5;
    /// Samples were lost: the host did not keep up, or the bus did not.
    pub const OVERFLOW: u8 = 6;
    /// No data-ready edge for more than [`NO_DATA_READY_PERIODS`] set periods
    /// while streaming (a chip that is asleep, reset, unpowered, or has INTB
    /// unwired); detail = periods waited.
    pub const NO_DATA_READY: u8 = 7;
    /// The bridge found the I²C bus stuck (SDA held low before a START, or a
    /// transfer step that never finished) and recovered it with nine SCL
    /// clocks and a STOP; detail = recoveries since reset. Asynchronous.
    pub const I2C_BUS_RECOVERED: u8 = 8;
    /// The DAC did not take its set-up: its read-back differs from what was
    /// written. Detail bits: 0 the reference, 1 the gain, 2 the power-down
    /// bits, 3 the codes, 4 the read itself failed, 5 the EEPROM (for
    /// PersistDacSafe), 6 the part stayed busy.
    pub const DAC: u8 = 9;

    /// The code's name, as the protocol page and the firmware's protocol.h
    /// spell it, for logs and errors that a person reads; `None` for a code
    /// this host does not know.
    pub fn name(code: u8) -> Option<&'static str> {
        Some(match code {
            UNKNOWN_TYPE => "UNKNOWN_TYPE",
            BAD_LENGTH => "BAD_LENGTH",
            BAD_ARGUMENT => "BAD_ARGUMENT",
            I2C => "I2C",
            WATCHDOG => "WATCHDOG",
            OVERFLOW => "OVERFLOW",
            NO_DATA_READY => "NO_DATA_READY",
            I2C_BUS_RECOVERED => "I2C_BUS_RECOVERED",
            DAC => "DAC",
            _ => return None,
        })
    }
}

/// A message from the bridge to the host.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BridgeMessage {
    /// Who the bridge is.
    IdentifyReply {
        /// [`PROTOCOL_VERSION`] of the bridge.
        protocol_version: u8,
        /// Firmware version (major, minor, patch).
        firmware: [u8; 3],
        /// [`capability`] bits.
        capabilities: u32,
        /// Rate of the bridge's microsecond clock as measured by its crystal, Hz (nominally 1 000 000).
        clock_hz: u32,
        /// Sensor channels.
        channels: u8,
    },
    /// A register's value, in answer to a read.
    RegisterValue {
        /// Register address.
        addr: u8,
        /// Value.
        value: u16,
    },
    /// One four-channel conversion set.
    Sample(Sample),
    /// The command with frame sequence `for_seq` was carried out.
    Ack {
        /// Sequence number of the host frame acknowledged.
        for_seq: u16,
        /// Its type.
        for_type: u8,
    },
    /// A command failed (`for_seq` names it) or an asynchronous fault (`for_seq` 0, `for_type` 0).
    Error {
        /// Sequence number of the host frame, or 0.
        for_seq: u16,
        /// Its type, or 0.
        for_type: u8,
        /// [`error_code`].
        code: u8,
        /// Code-specific detail (the register address, the samples lost, …).
        detail: u16,
    },
    /// Periodic status (every 100 ms while streaming, and on request).
    Status(Status),
    /// The firmware has just started: sent once, unasked, before it reads
    /// any command. One in mid-session means the bridge rebooted.
    Boot {
        /// [`PROTOCOL_VERSION`] of the bridge.
        protocol_version: u8,
        /// Firmware version (major, minor, patch).
        firmware: [u8; 3],
        /// [`reset_cause`].
        reset_cause: u8,
        /// The reset flags as the firmware read them (MCUSR's bits: PORF 0,
        /// EXTRF 1, BORF 2, WDRF 3); 0 when the bootloader cleared them.
        reset_flags: u8,
        /// Boots since power-on, this one included (kept in RAM that resets
        /// other than power-on leave alone).
        boot_count: u16,
    },
    /// The MCP4728's 24 bytes (docs/hardware.md; [`crate::dac::DacReadback`] decodes them).
    DacState {
        /// As read.
        bytes: [u8; 24],
    },
    /// Which addresses acknowledged: bit 0 0x2A, bit 1 0x2B, bit 2 the DAC.
    BusScan {
        /// The bits.
        present: u8,
        /// The DAC's 7-bit address the firmware was built for.
        dac_address: u8,
    },
}

/// A sample as the bridge read it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Sample {
    /// Bridge-assigned sample counter (increments per sample sent, wraps at 2³²).
    pub sample_seq: u32,
    /// Bridge clock at the data-ready (INTB) edge of this set, µs (wraps at 2³²).
    pub time_us: u32,
    /// The STATUS register read before the data.
    pub status: u16,
    /// (DATAx_MSB << 16) | DATAx_LSB for x = 0…3, error bits included.
    pub data: [u32; 4],
    /// [`sample_flags`]; 0 when the four channels are sure to be one set.
    pub flags: u8,
}

/// The bridge's periodic status.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Status {
    /// Bridge clock, µs.
    pub time_us: u32,
    /// Samples waiting in the bridge's transmit buffer.
    pub buffered: u16,
    /// Sets the bridge knows it did not read whole since start: late reads
    /// and missed data-ready edges (what a firmware can observe; the chip
    /// itself counts nothing).
    pub overflows: u32,
    /// Failed I²C transactions since start.
    pub i2c_errors: u16,
    /// Host frames dropped for bad CRC or framing since start.
    pub rx_errors: u16,
    /// 1 while the output watchdog holds the outputs safe.
    pub watchdog_tripped: u8,
    /// DAC counts now on the outputs.
    pub outputs: [u16; 4],
    /// Each regulator's monitor output as the bridge's ADC reads it, scaled
    /// to 16 bits (65 535 = the ADC's full scale). A channel with no monitor
    /// wired reads whatever its pin floats to; the host uses only the
    /// channels its configuration says have one.
    pub monitors: [u16; 4],
    /// What a scope on INTB and the bus would show; `None` from a firmware
    /// that sends the 31-byte status of protocol 2 without it.
    pub scope: Option<StatusScope>,
}

/// The bridge's own measurements of its bus and its data-ready line, in the
/// 44-byte status.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct StatusScope {
    /// Falling INTB edges (INT0 interrupts) since the firmware started.
    pub int0_edges: u32,
    /// Sets read and sent since the firmware started.
    pub sets_read: u32,
    /// INTB's level now: 1 while it is held low (a set waiting to be read).
    pub intb_low: u8,
    /// The shortest STATUS register read since the last status, START to
    /// STOP, in the firmware's timer ticks of 0.5 µs: with 48 bit times a
    /// read, the bus's real rate (interference only lengthens a read).
    pub register_read_ticks: u16,
    /// The longest time from a data-ready edge to the end of its set's last
    /// read since the last status, µs.
    pub edge_to_last_read_max_us: u16,
}

impl StatusScope {
    /// The register read in µs.
    pub fn register_read_us(&self) -> f64 {
        f64::from(self.register_read_ticks) * 0.5
    }
}

/// Why a well-framed payload is not a valid message.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MessageError {
    /// The type code is not defined in this direction.
    UnknownType(u8),
    /// The payload length does not fit the type.
    BadLength {
        /// Type code.
        msg_type: u8,
        /// Length received.
        len: usize,
    },
}

struct Reader<'a>(&'a [u8]);

impl Reader<'_> {
    fn u8(&mut self) -> u8 {
        let (v, rest) = self.0.split_first().map(|(v, r)| (*v, r)).unwrap_or((0, &[]));
        self.0 = rest;
        v
    }
    fn u16(&mut self) -> u16 {
        u16::from_le_bytes([self.u8(), self.u8()])
    }
    fn u32(&mut self) -> u32 {
        u32::from_le_bytes([self.u8(), self.u8(), self.u8(), self.u8()])
    }
    fn u16x4(&mut self) -> [u16; 4] {
        [self.u16(), self.u16(), self.u16(), self.u16()]
    }
}

fn check(msg_type: u8, payload: &[u8], len: usize) -> Result<Reader<'_>, MessageError> {
    if payload.len() == len { Ok(Reader(payload)) } else { Err(MessageError::BadLength { msg_type, len: payload.len() }) }
}

fn put_u16x4(out: &mut Vec<u8>, v: &[u16; 4]) {
    for x in v {
        out.extend_from_slice(&x.to_le_bytes());
    }
}

impl HostMessage {
    /// Type code.
    pub fn kind(&self) -> u8 {
        match self {
            HostMessage::Identify => kind::IDENTIFY,
            HostMessage::WriteRegister { .. } => kind::WRITE_REGISTER,
            HostMessage::ReadRegister { .. } => kind::READ_REGISTER,
            HostMessage::StartStream { .. } => kind::START_STREAM,
            HostMessage::StopStream => kind::STOP_STREAM,
            HostMessage::SetOutputs { .. } => kind::SET_OUTPUTS,
            HostMessage::Heartbeat => kind::HEARTBEAT,
            HostMessage::ConfigureWatchdog { .. } => kind::CONFIGURE_WATCHDOG,
            HostMessage::GetStatus => kind::GET_STATUS,
            HostMessage::SelectChip { .. } => kind::SELECT_CHIP,
            HostMessage::ReadDac => kind::READ_DAC,
            HostMessage::PersistDacSafe => kind::PERSIST_DAC_SAFE,
            HostMessage::ScanBus => kind::SCAN_BUS,
        }
    }

    /// Payload bytes.
    pub fn payload(&self) -> Vec<u8> {
        let mut out = Vec::with_capacity(10);
        match self {
            HostMessage::Identify
            | HostMessage::StopStream
            | HostMessage::Heartbeat
            | HostMessage::GetStatus
            | HostMessage::ReadDac
            | HostMessage::PersistDacSafe
            | HostMessage::ScanBus => {}
            HostMessage::WriteRegister { addr, value } => {
                out.push(*addr);
                out.extend_from_slice(&value.to_le_bytes());
            }
            HostMessage::ReadRegister { addr } => out.push(*addr),
            HostMessage::SelectChip { i2c_address } => out.push(*i2c_address),
            HostMessage::StartStream { period_us, dwell_ns } => {
                out.extend_from_slice(&period_us.to_le_bytes());
                out.extend_from_slice(&dwell_ns.to_le_bytes());
            }
            HostMessage::SetOutputs { counts } => put_u16x4(&mut out, counts),
            HostMessage::ConfigureWatchdog { timeout_ms, safe_counts } => {
                out.extend_from_slice(&timeout_ms.to_le_bytes());
                put_u16x4(&mut out, safe_counts);
            }
        }
        out
    }

    /// Parses a frame received by the bridge.
    pub fn parse(frame: &RawFrame) -> Result<Self, MessageError> {
        let (t, p) = (frame.msg_type, frame.payload.as_slice());
        Ok(match t {
            kind::IDENTIFY => check(t, p, 0).map(|_| HostMessage::Identify)?,
            kind::WRITE_REGISTER => {
                let mut r = check(t, p, 3)?;
                HostMessage::WriteRegister { addr: r.u8(), value: r.u16() }
            }
            kind::READ_REGISTER => HostMessage::ReadRegister { addr: check(t, p, 1)?.u8() },
            kind::START_STREAM => {
                let mut r = check(t, p, 8)?;
                HostMessage::StartStream { period_us: r.u32(), dwell_ns: r.u32() }
            }
            kind::STOP_STREAM => check(t, p, 0).map(|_| HostMessage::StopStream)?,
            kind::SET_OUTPUTS => HostMessage::SetOutputs { counts: check(t, p, 8)?.u16x4() },
            kind::HEARTBEAT => check(t, p, 0).map(|_| HostMessage::Heartbeat)?,
            kind::CONFIGURE_WATCHDOG => {
                let mut r = check(t, p, 10)?;
                HostMessage::ConfigureWatchdog { timeout_ms: r.u16(), safe_counts: r.u16x4() }
            }
            kind::GET_STATUS => check(t, p, 0).map(|_| HostMessage::GetStatus)?,
            kind::SELECT_CHIP => HostMessage::SelectChip { i2c_address: check(t, p, 1)?.u8() },
            kind::READ_DAC => check(t, p, 0).map(|_| HostMessage::ReadDac)?,
            kind::PERSIST_DAC_SAFE => check(t, p, 0).map(|_| HostMessage::PersistDacSafe)?,
            kind::SCAN_BUS => check(t, p, 0).map(|_| HostMessage::ScanBus)?,
            other => return Err(MessageError::UnknownType(other)),
        })
    }
}

impl BridgeMessage {
    /// Whether this message answers `msg`, sent in the frame with sequence `seq`.
    pub fn answers(&self, msg: &HostMessage, seq: u16) -> bool {
        match self {
            // Sequence and type both: a late acknowledgement of another frame that
            // happens to carry the same number (from before a reconnection, say)
            // must not be taken for this one's.
            BridgeMessage::Ack { for_seq, for_type } | BridgeMessage::Error { for_seq, for_type, .. } => {
                *for_seq == seq && *for_type == msg.kind()
            }
            BridgeMessage::IdentifyReply { .. } => matches!(msg, HostMessage::Identify),
            BridgeMessage::RegisterValue { addr, .. } => matches!(msg, HostMessage::ReadRegister { addr: a } if a == addr),
            BridgeMessage::Status(_) => matches!(msg, HostMessage::GetStatus),
            BridgeMessage::DacState { .. } => matches!(msg, HostMessage::ReadDac),
            BridgeMessage::BusScan { .. } => matches!(msg, HostMessage::ScanBus),
            BridgeMessage::Sample(_) | BridgeMessage::Boot { .. } => false,
        }
    }

    /// Type code.
    pub fn kind(&self) -> u8 {
        match self {
            BridgeMessage::IdentifyReply { .. } => kind::IDENTIFY_REPLY,
            BridgeMessage::RegisterValue { .. } => kind::REGISTER_VALUE,
            BridgeMessage::Sample(_) => kind::SAMPLE,
            BridgeMessage::Ack { .. } => kind::ACK,
            BridgeMessage::Error { .. } => kind::ERROR,
            BridgeMessage::Status(_) => kind::STATUS,
            BridgeMessage::Boot { .. } => kind::BOOT,
            BridgeMessage::DacState { .. } => kind::DAC_STATE,
            BridgeMessage::BusScan { .. } => kind::BUS_SCAN,
        }
    }

    /// Payload bytes.
    pub fn payload(&self) -> Vec<u8> {
        let mut out = Vec::with_capacity(32);
        match self {
            BridgeMessage::IdentifyReply { protocol_version, firmware, capabilities, clock_hz, channels } => {
                out.push(*protocol_version);
                out.extend_from_slice(firmware);
                out.extend_from_slice(&capabilities.to_le_bytes());
                out.extend_from_slice(&clock_hz.to_le_bytes());
                out.push(*channels);
            }
            BridgeMessage::RegisterValue { addr, value } => {
                out.push(*addr);
                out.extend_from_slice(&value.to_le_bytes());
            }
            BridgeMessage::Sample(s) => {
                out.extend_from_slice(&s.sample_seq.to_le_bytes());
                out.extend_from_slice(&s.time_us.to_le_bytes());
                out.extend_from_slice(&s.status.to_le_bytes());
                for d in s.data {
                    out.extend_from_slice(&d.to_le_bytes());
                }
                out.push(s.flags);
            }
            BridgeMessage::Ack { for_seq, for_type } => {
                out.extend_from_slice(&for_seq.to_le_bytes());
                out.push(*for_type);
            }
            BridgeMessage::Error { for_seq, for_type, code, detail } => {
                out.extend_from_slice(&for_seq.to_le_bytes());
                out.push(*for_type);
                out.push(*code);
                out.extend_from_slice(&detail.to_le_bytes());
            }
            BridgeMessage::Status(s) => {
                out.extend_from_slice(&s.time_us.to_le_bytes());
                out.extend_from_slice(&s.buffered.to_le_bytes());
                out.extend_from_slice(&s.overflows.to_le_bytes());
                out.extend_from_slice(&s.i2c_errors.to_le_bytes());
                out.extend_from_slice(&s.rx_errors.to_le_bytes());
                out.push(s.watchdog_tripped);
                put_u16x4(&mut out, &s.outputs);
                put_u16x4(&mut out, &s.monitors);
                if let Some(sc) = &s.scope {
                    out.extend_from_slice(&sc.int0_edges.to_le_bytes());
                    out.extend_from_slice(&sc.sets_read.to_le_bytes());
                    out.push(sc.intb_low);
                    out.extend_from_slice(&sc.register_read_ticks.to_le_bytes());
                    out.extend_from_slice(&sc.edge_to_last_read_max_us.to_le_bytes());
                }
            }
            BridgeMessage::Boot { protocol_version, firmware, reset_cause, reset_flags, boot_count } => {
                out.push(*protocol_version);
                out.extend_from_slice(firmware);
                out.push(*reset_cause);
                out.push(*reset_flags);
                out.extend_from_slice(&boot_count.to_le_bytes());
            }
            BridgeMessage::DacState { bytes } => out.extend_from_slice(bytes),
            BridgeMessage::BusScan { present, dac_address } => out.extend_from_slice(&[*present, *dac_address]),
        }
        out
    }

    /// Parses a frame received by the host.
    #[allow(
        clippy::too_many_lines,
        reason = "one match over the bridge's message types, each arm a payload layout of docs/bridge-protocol.md"
    )]
    pub fn parse(frame: &RawFrame) -> Result<Self, MessageError> {
        let (t, p) = (frame.msg_type, frame.payload.as_slice());
        Ok(match t {
            kind::IDENTIFY_REPLY => {
                let mut r = check(t, p, 13)?;
                BridgeMessage::IdentifyReply {
                    protocol_version: r.u8(),
                    firmware: [r.u8(), r.u8(), r.u8()],
                    capabilities: r.u32(),
                    clock_hz: r.u32(),
                    channels: r.u8(),
                }
            }
            kind::REGISTER_VALUE => {
                let mut r = check(t, p, 3)?;
                BridgeMessage::RegisterValue { addr: r.u8(), value: r.u16() }
            }
            kind::SAMPLE => {
                let mut r = check(t, p, 27)?;
                BridgeMessage::Sample(Sample {
                    sample_seq: r.u32(),
                    time_us: r.u32(),
                    status: r.u16(),
                    data: [r.u32(), r.u32(), r.u32(), r.u32()],
                    flags: r.u8(),
                })
            }
            kind::ACK => {
                let mut r = check(t, p, 3)?;
                BridgeMessage::Ack { for_seq: r.u16(), for_type: r.u8() }
            }
            kind::ERROR => {
                let mut r = check(t, p, 6)?;
                BridgeMessage::Error { for_seq: r.u16(), for_type: r.u8(), code: r.u8(), detail: r.u16() }
            }
            kind::STATUS => {
                let mut r = if p.len() == 31 { check(t, p, 31)? } else { check(t, p, 44)? };
                let mut st = Status {
                    time_us: r.u32(),
                    buffered: r.u16(),
                    overflows: r.u32(),
                    i2c_errors: r.u16(),
                    rx_errors: r.u16(),
                    watchdog_tripped: r.u8(),
                    outputs: r.u16x4(),
                    monitors: r.u16x4(),
                    scope: None,
                };
                if p.len() == 44 {
                    st.scope = Some(StatusScope {
                        int0_edges: r.u32(),
                        sets_read: r.u32(),
                        intb_low: r.u8(),
                        register_read_ticks: r.u16(),
                        edge_to_last_read_max_us: r.u16(),
                    });
                }
                BridgeMessage::Status(st)
            }
            kind::BOOT => {
                let mut r = check(t, p, 8)?;
                BridgeMessage::Boot {
                    protocol_version: r.u8(),
                    firmware: [r.u8(), r.u8(), r.u8()],
                    reset_cause: r.u8(),
                    reset_flags: r.u8(),
                    boot_count: r.u16(),
                }
            }
            kind::DAC_STATE => {
                let mut r = check(t, p, 24)?;
                let mut bytes = [0u8; 24];
                for b in &mut bytes {
                    *b = r.u8();
                }
                BridgeMessage::DacState { bytes }
            }
            kind::BUS_SCAN => {
                let mut r = check(t, p, 2)?;
                BridgeMessage::BusScan { present: r.u8(), dac_address: r.u8() }
            }
            other => return Err(MessageError::UnknownType(other)),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::super::frame::{FrameDecoder, encode_frame};
    use super::*;

    #[test]
    fn error_codes_have_their_names() {
        assert_eq!(error_code::name(error_code::NO_DATA_READY), Some("NO_DATA_READY"));
        assert_eq!(error_code::name(error_code::WATCHDOG), Some("WATCHDOG"));
        assert_eq!(error_code::name(0), None);
        assert_eq!(error_code::name(99), None);
        for code in 1..=9 {
            assert!(error_code::name(code).is_some(), "code {code} has no name");
        }
    }

    #[test]
    fn reset_causes_have_the_names_events_use() {
        let names: Vec<_> = (0..=5).map(|c| reset_cause::name(c).expect("named")).collect();
        assert_eq!(names, ["unknown", "power_on", "external", "brown_out", "watchdog", "watchdog_firmware"]);
        assert_eq!(reset_cause::name(6), None);
    }
    use proptest::prelude::*;

    fn host_strategy() -> impl Strategy<Value = HostMessage> {
        prop_oneof![
            Just(HostMessage::Identify),
            (any::<u8>(), any::<u16>()).prop_map(|(addr, value)| HostMessage::WriteRegister { addr, value }),
            any::<u8>().prop_map(|addr| HostMessage::ReadRegister { addr }),
            (any::<u32>(), any::<u32>()).prop_map(|(period_us, dwell_ns)| HostMessage::StartStream { period_us, dwell_ns }),
            Just(HostMessage::StopStream),
            any::<[u16; 4]>().prop_map(|counts| HostMessage::SetOutputs { counts }),
            Just(HostMessage::Heartbeat),
            (any::<u16>(), any::<[u16; 4]>())
                .prop_map(|(timeout_ms, safe_counts)| HostMessage::ConfigureWatchdog { timeout_ms, safe_counts }),
            Just(HostMessage::GetStatus),
            any::<u8>().prop_map(|i2c_address| HostMessage::SelectChip { i2c_address }),
            Just(HostMessage::ReadDac),
            Just(HostMessage::PersistDacSafe),
            Just(HostMessage::ScanBus),
        ]
    }

    fn bridge_strategy() -> impl Strategy<Value = BridgeMessage> {
        prop_oneof![
            (any::<u8>(), any::<[u8; 3]>(), any::<u32>(), any::<u32>(), any::<u8>()).prop_map(
                |(protocol_version, firmware, capabilities, clock_hz, channels)| {
                    BridgeMessage::IdentifyReply { protocol_version, firmware, capabilities, clock_hz, channels }
                }
            ),
            (any::<u8>(), any::<u16>()).prop_map(|(addr, value)| BridgeMessage::RegisterValue { addr, value }),
            (any::<u32>(), any::<u32>(), any::<u16>(), any::<[u32; 4]>(), any::<u8>()).prop_map(
                |(sample_seq, time_us, status, data, flags)| BridgeMessage::Sample(Sample { sample_seq, time_us, status, data, flags })
            ),
            (any::<u16>(), any::<u8>()).prop_map(|(for_seq, for_type)| BridgeMessage::Ack { for_seq, for_type }),
            (any::<u16>(), any::<u8>(), any::<u8>(), any::<u16>()).prop_map(|(for_seq, for_type, code, detail)| BridgeMessage::Error {
                for_seq,
                for_type,
                code,
                detail
            }),
            (
                (any::<u32>(), any::<u16>(), any::<u32>(), any::<u16>(), any::<u16>(), any::<u8>(), any::<[u16; 4]>(), any::<[u16; 4]>()),
                proptest::option::of((any::<u32>(), any::<u32>(), any::<u8>(), any::<u16>(), any::<u16>()))
            )
                .prop_map(
                    |((time_us, buffered, overflows, i2c_errors, rx_errors, watchdog_tripped, outputs, monitors), scope)| {
                        BridgeMessage::Status(Status {
                            time_us,
                            buffered,
                            overflows,
                            i2c_errors,
                            rx_errors,
                            watchdog_tripped,
                            outputs,
                            monitors,
                            scope: scope.map(|(int0_edges, sets_read, intb_low, register_read_ticks, edge_to_last_read_max_us)| {
                                StatusScope { int0_edges, sets_read, intb_low, register_read_ticks, edge_to_last_read_max_us }
                            }),
                        })
                    }
                ),
            (any::<u8>(), any::<[u8; 3]>(), any::<u8>(), any::<u8>(), any::<u16>()).prop_map(
                |(protocol_version, firmware, reset_cause, reset_flags, boot_count)| BridgeMessage::Boot {
                    protocol_version,
                    firmware,
                    reset_cause,
                    reset_flags,
                    boot_count
                }
            ),
            any::<[u8; 24]>().prop_map(|bytes| BridgeMessage::DacState { bytes }),
            (any::<u8>(), any::<u8>()).prop_map(|(present, dac_address)| BridgeMessage::BusScan { present, dac_address }),
        ]
    }

    fn through_the_wire(t: u8, seq: u16, payload: &[u8]) -> RawFrame {
        let mut wire = Vec::new();
        encode_frame(t, seq, payload, &mut wire);
        let mut d = FrameDecoder::new();
        let mut got = None;
        d.push(&wire, |r| got = r.ok());
        got.expect("a frame")
    }

    #[test]
    fn an_ack_answers_only_the_frame_it_names() {
        let read = HostMessage::ReadRegister { addr: 0x1A };
        // A late heartbeat acknowledgement with the same number is not the read's answer.
        assert!(!BridgeMessage::Ack { for_seq: 66, for_type: kind::HEARTBEAT }.answers(&read, 66));
        assert!(BridgeMessage::Error { for_seq: 66, for_type: kind::READ_REGISTER, code: 1, detail: 0 }.answers(&read, 66));
        assert!(BridgeMessage::RegisterValue { addr: 0x1A, value: 7 }.answers(&read, 66));
        assert!(BridgeMessage::Ack { for_seq: 9, for_type: kind::HEARTBEAT }.answers(&HostMessage::Heartbeat, 9));
        assert!(!BridgeMessage::Ack { for_seq: 10, for_type: kind::HEARTBEAT }.answers(&HostMessage::Heartbeat, 9));
    }

    #[test]
    fn frame_sizes_are_the_documented_ones() {
        // docs/bridge-protocol.md: a sample frame is 35 bytes with its delimiter
        // (4 header + 27 payload + 2 CRC, one COBS byte, one 0x00).
        let mut wire = Vec::new();
        let s = BridgeMessage::Sample(Sample { sample_seq: 1, time_us: 2, status: 3, data: [0x0FFF_FFFF; 4], flags: 1 });
        encode_frame(s.kind(), 1, &s.payload(), &mut wire);
        assert_eq!(wire.len(), 35);
        // A 200-byte payload encodes to 207 bytes before the delimiter: 206 of
        // body and one COBS overhead byte.
        let mut wire = Vec::new();
        encode_frame(0x90, 0x0101, &[0x55; 200], &mut wire);
        assert_eq!(wire.len(), 208, "207 encoded plus the delimiter");
    }

    #[test]
    fn wrong_lengths_and_types_are_refused() {
        // A version-1 sample (26 bytes) is refused as a bad length, not misread.
        let f = RawFrame { msg_type: kind::SAMPLE, seq: 0, payload: vec![0; 26] };
        assert_eq!(BridgeMessage::parse(&f), Err(MessageError::BadLength { msg_type: kind::SAMPLE, len: 26 }));
        let f = RawFrame { msg_type: kind::SAMPLE, seq: 0, payload: vec![] };
        assert!(HostMessage::parse(&f).is_err(), "bridge types are not host messages");
        let f = RawFrame { msg_type: 0x7F, seq: 0, payload: vec![] };
        assert_eq!(HostMessage::parse(&f), Err(MessageError::UnknownType(0x7F)));
    }

    proptest! {
        #[test]
        fn host_messages_round_trip(m in host_strategy(), seq in any::<u16>()) {
            let f = through_the_wire(m.kind(), seq, &m.payload());
            prop_assert_eq!(f.seq, seq);
            prop_assert_eq!(HostMessage::parse(&f), Ok(m));
        }

        #[test]
        fn bridge_messages_round_trip(m in bridge_strategy(), seq in any::<u16>()) {
            let f = through_the_wire(m.kind(), seq, &m.payload());
            prop_assert_eq!(BridgeMessage::parse(&f), Ok(m));
        }

        #[test]
        fn arbitrary_payloads_never_panic(t in any::<u8>(), payload in proptest::collection::vec(any::<u8>(), 0..64)) {
            let f = RawFrame { msg_type: t, seq: 0, payload };
            let _ = HostMessage::parse(&f);
            let _ = BridgeMessage::parse(&f);
        }
    }
}
