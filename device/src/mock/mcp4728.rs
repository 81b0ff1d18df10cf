//! The MCP4728, four 12-bit DACs with an EEPROM, as the firmware in the loop
//! meets it on its I²C bus (MCP4728 datasheet, DS22187E, §5).
//!
//! What matters to a bridge is what a used part does at power-up: each
//! channel's input register, and so its output, is loaded from EEPROM (code,
//! reference, gain, power-down bits). A factory part powers up at 0 V with
//! VDD as its reference; one whose EEPROM was written (Adafruit's example
//! saves the internal 2.048 V reference at gain 2) powers up at whatever was
//! saved, and with VDD as the reference its full scale is the USB rail.
//! Writes that touch the EEPROM keep the part busy, and it does not
//! acknowledge a command until it is done.

pub use crate::dac::DacChannel;

/// What a part's EEPROM holds when the mock starts (`--dac-eeprom`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct DacEeprom {
    /// The four power-up codes.
    pub codes: [u16; 4],
    /// The internal reference (else VDD).
    pub vref_internal: bool,
    /// Gain 2.
    pub gain2: bool,
}

impl std::str::FromStr for DacEeprom {
    type Err = String;

    /// `codes=C0:C1:C2:C3,vref=vdd|internal,gain=1|2`, each part optional
    /// (a factory part: codes 0, VDD, gain 1).
    fn from_str(s: &str) -> Result<Self, String> {
        let mut e = DacEeprom::default();
        for part in s.split(',').map(str::trim).filter(|p| !p.is_empty()) {
            let (k, v) = part.split_once('=').ok_or_else(|| format!("--dac-eeprom: {part:?} is not KEY=VALUE"))?;
            match k {
                "codes" => {
                    let codes: Vec<u16> = v
                        .split(':')
                        .map(|c| {
                            c.parse::<u16>().ok().filter(|c| *c <= 4095).ok_or_else(|| format!("--dac-eeprom: code {c:?} is not 0 to 4095"))
                        })
                        .collect::<Result<_, _>>()?;
                    e.codes = codes.try_into().map_err(|_| "--dac-eeprom: codes needs four values, C0:C1:C2:C3".to_string())?;
                }
                "vref" => {
                    e.vref_internal = match v {
                        "vdd" => false,
                        "internal" => true,
                        other => return Err(format!("--dac-eeprom: vref is vdd or internal, not {other:?}")),
                    }
                }
                "gain" => {
                    e.gain2 = match v {
                        "1" => false,
                        "2" => true,
                        other => return Err(format!("--dac-eeprom: gain is 1 or 2, not {other:?}")),
                    }
                }
                other => return Err(format!("--dac-eeprom: unknown key {other:?} (codes, vref, gain)")),
            }
        }
        Ok(e)
    }
}

/// How long a write that touches the EEPROM keeps the part busy, seconds
/// (the datasheet's typical 25 ms; its maximum is 50 ms).
pub const EEPROM_WRITE_S: f64 = 25e-3;

/// The internal reference, volts.
pub const VREF_INTERNAL_V: f64 = 2.048;

/// What one write did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Written {
    /// The input registers changed (and with them the outputs).
    Outputs,
    /// The EEPROM was written too; the part is busy.
    Eeprom,
    /// Reference, gain or power-down bits only.
    Settings,
    /// A command this model does not act on (the address commands, general calls).
    Ignored,
}

/// The part.
#[derive(Debug, Clone)]
pub struct Mcp4728 {
    /// Input registers A..D: what the outputs show (LDAC is tied low).
    pub input: [DacChannel; 4],
    /// EEPROM A..D: what a power-up loads.
    pub eeprom: [DacChannel; 4],
    /// The supply, volts (the USB rail: 4.6 to 5.25 V).
    pub vdd_v: f64,
    busy_until_s: f64,
}

impl Mcp4728 {
    /// A part whose EEPROM holds `eeprom`, just powered up.
    pub fn new(eeprom: DacEeprom) -> Self {
        let ch = |c: u16| DacChannel { code: c, vref_internal: eeprom.vref_internal, gain2: eeprom.gain2, pd: 0 };
        let mut d = Mcp4728 { input: [DacChannel::default(); 4], eeprom: eeprom.codes.map(ch), vdd_v: 5.0, busy_until_s: 0.0 };
        d.power_on();
        d
    }

    /// Power-on reset: the input registers load the EEPROM.
    pub fn power_on(&mut self) {
        self.input = self.eeprom;
        self.busy_until_s = 0.0;
    }

    /// Whether an EEPROM write is still under way at `t_s` (RDY/BSY low).
    pub fn busy(&self, t_s: f64) -> bool {
        t_s < self.busy_until_s
    }

    /// The four 12-bit codes of the input registers.
    pub fn codes(&self) -> [u16; 4] {
        self.input.map(|c| c.code)
    }

    /// Channel `ch`'s output, volts.
    pub fn output_v(&self, ch: usize) -> f64 {
        let c = self.input[ch];
        if c.pd != 0 {
            return 0.0;
        }
        let full = if c.vref_internal { VREF_INTERNAL_V * if c.gain2 { 2.0 } else { 1.0 } } else { self.vdd_v };
        full * f64::from(c.code) / 4096.0
    }

    /// One write transaction's bytes after the address, at `t_s`. `None`
    /// when the part is busy with its EEPROM: it does not acknowledge.
    pub fn write(&mut self, bytes: &[u8], t_s: f64) -> Option<Written> {
        let first = *bytes.first()?;
        if self.busy(t_s) {
            return None;
        }
        Some(match first >> 5 {
            0b000 | 0b001 => {
                // Fast Write: 0 0 PD1 PD0 D11..D8, D7..D0 per channel, A first.
                if bytes.len() < 2 {
                    return Some(Written::Ignored); // cut short before a channel was whole
                }
                for (ch, pair) in bytes.chunks_exact(2).take(4).enumerate() {
                    let c = &mut self.input[ch];
                    c.pd = (pair[0] >> 4) & 3;
                    c.code = (u16::from(pair[0] & 0x0F) << 8) | u16::from(pair[1]);
                }
                Written::Outputs
            }
            0b010 => match (first >> 3) & 0b11 {
                // Multi-Write: 01000 DAC1 DAC0 UDAC, then two bytes, per channel.
                0b00 => {
                    for cmd in bytes.chunks_exact(3) {
                        if cmd[0] >> 3 == 0b01000 {
                            self.input[usize::from((cmd[0] >> 1) & 3)] = DacChannel::from_bytes(cmd[1], cmd[2]);
                        }
                    }
                    Written::Outputs
                }
                // Sequential Write: 01010 DAC1 DAC0 UDAC, then two bytes per channel from DAC1:DAC0 to D, EEPROM too.
                0b10 => {
                    let from = usize::from((first >> 1) & 3);
                    for (ch, pair) in (from..4).zip(bytes[1..].chunks_exact(2)) {
                        let c = DacChannel::from_bytes(pair[0], pair[1]);
                        self.input[ch] = c;
                        self.eeprom[ch] = c;
                    }
                    self.busy_until_s = t_s + EEPROM_WRITE_S;
                    Written::Eeprom
                }
                // Single Write: 01011 DAC1 DAC0 UDAC, then two bytes: one channel, EEPROM too.
                0b11 => {
                    let [_, hi, lo, ..] = bytes[..] else { return Some(Written::Ignored) };
                    let ch = usize::from((first >> 1) & 3);
                    let c = DacChannel::from_bytes(hi, lo);
                    self.input[ch] = c;
                    self.eeprom[ch] = c;
                    self.busy_until_s = t_s + EEPROM_WRITE_S;
                    Written::Eeprom
                }
                _ => Written::Ignored,
            },
            // Write VREF: 100 x VA VB VC VD.
            0b100 => {
                for ch in 0..4 {
                    self.input[ch].vref_internal = first & (0x08 >> ch) != 0;
                }
                Written::Settings
            }
            // Write gain: 110 x GA GB GC GD.
            0b110 => {
                for ch in 0..4 {
                    self.input[ch].gain2 = first & (0x08 >> ch) != 0;
                }
                Written::Settings
            }
            // Write power-down: 101 x PD1A PD0A PD1B PD0B, PD1C PD0C PD1D PD0D xxxx.
            0b101 => {
                let Some(&second) = bytes.get(1) else { return Some(Written::Ignored) };
                let bits = (u16::from(first & 0x0F) << 4) | u16::from(second >> 4);
                for ch in 0..4 {
                    self.input[ch].pd = ((bits >> (6 - 2 * ch)) & 3) as u8;
                }
                Written::Settings
            }
            _ => Written::Ignored,
        })
    }

    /// The 24 bytes a read returns, from byte `index` on: for each channel A
    /// to D, its input register and then its EEPROM, each as a status byte
    /// (RDY/BSY, POR, the channel, the address bits 000) and the register's
    /// two bytes.
    pub fn read(&self, index: usize, n: usize, t_s: f64) -> Vec<u8> {
        let status = |ch: usize| (u8::from(!self.busy(t_s)) << 7) | 0x40 | ((ch as u8) << 4);
        let all: Vec<u8> = (0..4)
            .flat_map(|ch| {
                let (i, e) = (self.input[ch], self.eeprom[ch]);
                [status(ch), i.upper(), i.code as u8, status(ch), e.upper(), e.code as u8]
            })
            .collect();
        // Past the 24th byte the part sends them again from the start.
        (index..index + n).map(|k| all[k % all.len()]).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_factory_part_powers_up_at_zero_on_vdd_and_a_used_one_at_its_eeprom() {
        let factory = Mcp4728::new(DacEeprom::default());
        assert_eq!(factory.codes(), [0; 4]);
        assert_eq!(factory.output_v(0), 0.0);
        let used: DacEeprom = "codes=2000:2000:2000:2000,vref=internal,gain=2".parse().expect("parses");
        let d = Mcp4728::new(used);
        assert!((d.output_v(2) - 4.096 * 2000.0 / 4096.0).abs() < 1e-9, "{}", d.output_v(2));
        for bad in ["codes=1:2:3", "codes=5000:0:0:0", "vref=3v3", "gain=4", "bits=1"] {
            assert!(bad.parse::<DacEeprom>().is_err(), "{bad}");
        }
    }

    #[test]
    fn fast_writes_vref_gain_and_pd_commands_set_the_input_registers() {
        let mut d = Mcp4728::new(DacEeprom::default());
        // Fast Write: A = 0x123, B = 0xFFF, C = 0, D = 0x800.
        assert_eq!(d.write(&[0x01, 0x23, 0x0F, 0xFF, 0x00, 0x00, 0x08, 0x00], 0.0), Some(Written::Outputs));
        assert_eq!(d.codes(), [0x123, 0xFFF, 0, 0x800]);
        // VDD at 5 V: full scale is the rail.
        assert!((d.output_v(1) - 5.0 * 4095.0 / 4096.0).abs() < 1e-9);
        // Internal reference on all four, gain 2 on all four: 4.096 V full scale.
        assert_eq!(d.write(&[0x8F], 0.0), Some(Written::Settings));
        assert_eq!(d.write(&[0xCF], 0.0), Some(Written::Settings));
        assert!((d.output_v(1) - 4.096 * 4095.0 / 4096.0).abs() < 1e-9);
        // Power-down on B only (PD = 01): its output goes to ground.
        assert_eq!(d.write(&[0xA1, 0x00], 0.0), Some(Written::Settings));
        assert_eq!([d.input[0].pd, d.input[1].pd, d.input[2].pd, d.input[3].pd], [0, 1, 0, 0]);
        assert_eq!(d.output_v(1), 0.0);
        // Multi-Write to channel C: 01000 10 0, then VREF PD Gx code.
        assert_eq!(d.write(&[0b0100_0100, 0x9A, 0xBC], 0.0), Some(Written::Outputs));
        assert_eq!(d.input[2], DacChannel { code: 0xABC, vref_internal: true, gain2: true, pd: 0 });
        // The EEPROM is untouched by all of these.
        assert_eq!(d.eeprom, [DacChannel::default(); 4]);
    }

    #[test]
    fn an_eeprom_write_keeps_the_part_busy_and_it_refuses_writes_meanwhile() {
        let mut d = Mcp4728::new("codes=2000:2000:2000:2000,vref=internal,gain=2".parse().expect("parses"));
        // Sequential Write from A: vented codes, internal reference, gain 2, normal mode.
        let mut cmd = vec![0b0101_0000];
        for _ in 0..4 {
            cmd.extend([0x90, 0x00]);
        }
        assert_eq!(d.write(&cmd, 1.0), Some(Written::Eeprom));
        assert!(d.busy(1.0 + EEPROM_WRITE_S / 2.0));
        assert_eq!(d.read(0, 1, 1.01)[0] & 0x80, 0, "RDY/BSY reads busy");
        assert_eq!(d.write(&[0x00, 0x00], 1.01), None, "a Fast Write is refused while busy");
        assert!(!d.busy(1.0 + EEPROM_WRITE_S));
        assert_eq!(d.eeprom.map(|c| c.code), [0; 4]);
        // The next power-up is vented.
        d.input[0].code = 4000;
        d.power_on();
        assert_eq!(d.codes(), [0; 4]);
        // The read-back: channel A's input status, register, then its EEPROM.
        let r = d.read(0, 24, 2.0);
        assert_eq!(r.len(), 24);
        assert_eq!(&r[..6], &[0xC0, 0x90, 0x00, 0xC0, 0x90, 0x00]);
        assert_eq!(r[18] >> 4 & 3, 3, "channel D's status names it");
    }
}
