//! The MCP4728's register format, shared by the host (which reads a bridge's
//! DAC back) and the mock's model of the part (MCP4728 datasheet, DS22187E,
//! §5.6 and §5.7).

/// One channel's register: the code, the reference, the gain and the
/// power-down bits, as the input register and the EEPROM both hold them.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize)]
pub struct DacChannel {
    /// The 12-bit code.
    pub code: u16,
    /// The internal 2.048 V reference (else VDD).
    pub vref_internal: bool,
    /// Gain 2 (the internal reference only; with VDD the gain is 1).
    pub gain2: bool,
    /// Power-down bits PD1:PD0; 00 is normal, anything else loads the output to ground.
    pub pd: u8,
}

impl DacChannel {
    /// The register's upper byte: VREF PD1 PD0 Gx D11..D8.
    pub fn upper(self) -> u8 {
        (u8::from(self.vref_internal) << 7) | ((self.pd & 3) << 5) | (u8::from(self.gain2) << 4) | ((self.code >> 8) as u8 & 0x0F)
    }

    /// From the register's upper and lower bytes.
    pub fn from_bytes(hi: u8, lo: u8) -> Self {
        DacChannel {
            code: (u16::from(hi & 0x0F) << 8) | u16::from(lo),
            vref_internal: hi & 0x80 != 0,
            gain2: hi & 0x10 != 0,
            pd: (hi >> 5) & 3,
        }
    }

    /// The register the firmware sets at every boot and writes to EEPROM
    /// with `--persist-safe`: code 0, the internal reference, gain 2, normal.
    pub const VENTED: DacChannel = DacChannel { code: 0, vref_internal: true, gain2: true, pd: 0 };
}

/// The 24 bytes a read of the part returns, decoded.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize)]
pub struct DacReadback {
    /// Input registers A..D: what the outputs show.
    pub input: [DacChannel; 4],
    /// EEPROM A..D: what a power-up loads.
    pub eeprom: [DacChannel; 4],
    /// RDY/BSY was high: no EEPROM write under way.
    pub ready: bool,
    /// POR was set: the part is powered and past its power-on reset.
    pub powered: bool,
}

impl DacReadback {
    /// Decodes the read-back: for each channel A to D, its input register and
    /// then its EEPROM, each a status byte (RDY/BSY, POR, the channel, the
    /// address bits) and the register's two bytes.
    pub fn parse(b: &[u8; 24]) -> DacReadback {
        let mut r = DacReadback { ready: true, powered: true, ..Default::default() };
        for ch in 0..4 {
            let s = &b[6 * ch..6 * ch + 6];
            r.input[ch] = DacChannel::from_bytes(s[1], s[2]);
            r.eeprom[ch] = DacChannel::from_bytes(s[4], s[5]);
            r.ready &= s[0] & 0x80 != 0 && s[3] & 0x80 != 0;
            r.powered &= s[0] & 0x40 != 0;
        }
        r
    }

    /// Whether a power-up before the firmware runs would vent the joint.
    pub fn eeprom_vented(&self) -> bool {
        self.eeprom.iter().all(|c| c.code == 0 || c.pd != 0)
    }
}
