//! LDC1614 register map (TI SNOSCY9A §7.6), names as in the datasheet.

/// The 7-bit I²C address with the ADDR pin low (DS-A §8.5.1).
pub const I2C_ADDRESS_LOW: u8 = 0x2A;
/// The 7-bit I²C address with the ADDR pin high.
pub const I2C_ADDRESS_HIGH: u8 = 0x2B;

/// DATAx_MSB: [15] ERR_URx, [14] ERR_ORx, [13] ERR_WDx, [12] ERR_AEx, [11:0] DATAx[27:16].
pub const DATA0_MSB: u8 = 0x00;
/// DATA0_LSB: DATA0[15:0]; read after DATA0_MSB.
pub const DATA0_LSB: u8 = 0x01;
/// RCOUNT0 (0x08); RCOUNTx = RCOUNT0 + x.
pub const RCOUNT0: u8 = 0x08;
/// OFFSET0 (0x0C); OFFSETx = OFFSET0 + x.
pub const OFFSET0: u8 = 0x0C;
/// SETTLECOUNT0 (0x10); SETTLECOUNTx = SETTLECOUNT0 + x.
pub const SETTLECOUNT0: u8 = 0x10;
/// CLOCK_DIVIDERS0 (0x14): [15:12] FIN_DIVIDER0, [9:0] FREF_DIVIDER0.
pub const CLOCK_DIVIDERS0: u8 = 0x14;
/// STATUS (0x18).
pub const STATUS: u8 = 0x18;
/// ERROR_CONFIG (0x19).
pub const ERROR_CONFIG: u8 = 0x19;
/// CONFIG (0x1A).
pub const CONFIG: u8 = 0x1A;
/// MUX_CONFIG (0x1B).
pub const MUX_CONFIG: u8 = 0x1B;
/// RESET_DEV (0x1C): write bit 15 to reset.
pub const RESET_DEV: u8 = 0x1C;
/// DRIVE_CURRENT0 (0x1E): [15:11] IDRIVE0, [10:6] INIT_IDRIVE0 (read-only).
pub const DRIVE_CURRENT0: u8 = 0x1E;
/// MANUFACTURER_ID (0x7E), reads 0x5449 ("TI").
pub const MANUFACTURER_ID: u8 = 0x7E;
/// DEVICE_ID (0x7F), reads 0x3055 for the LDC1612 and LDC1614.
pub const DEVICE_ID: u8 = 0x7F;

/// The register's name as the datasheet spells it, for messages; `None` for
/// an address the chip does not have.
pub fn name(addr: u8) -> Option<&'static str> {
    const BLOCKS: [(u8, [&str; 4]); 5] = [
        (RCOUNT0, ["RCOUNT0", "RCOUNT1", "RCOUNT2", "RCOUNT3"]),
        (OFFSET0, ["OFFSET0", "OFFSET1", "OFFSET2", "OFFSET3"]),
        (SETTLECOUNT0, ["SETTLECOUNT0", "SETTLECOUNT1", "SETTLECOUNT2", "SETTLECOUNT3"]),
        (CLOCK_DIVIDERS0, ["CLOCK_DIVIDERS0", "CLOCK_DIVIDERS1", "CLOCK_DIVIDERS2", "CLOCK_DIVIDERS3"]),
        (DRIVE_CURRENT0, ["DRIVE_CURRENT0", "DRIVE_CURRENT1", "DRIVE_CURRENT2", "DRIVE_CURRENT3"]),
    ];
    for (base, names) in BLOCKS {
        if (base..base + 4).contains(&addr) {
            return Some(names[usize::from(addr - base)]);
        }
    }
    Some(match addr {
        0x00 => "DATA0_MSB",
        0x01 => "DATA0_LSB",
        0x02 => "DATA1_MSB",
        0x03 => "DATA1_LSB",
        0x04 => "DATA2_MSB",
        0x05 => "DATA2_LSB",
        0x06 => "DATA3_MSB",
        0x07 => "DATA3_LSB",
        STATUS => "STATUS",
        ERROR_CONFIG => "ERROR_CONFIG",
        CONFIG => "CONFIG",
        MUX_CONFIG => "MUX_CONFIG",
        RESET_DEV => "RESET_DEV",
        MANUFACTURER_ID => "MANUFACTURER_ID",
        DEVICE_ID => "DEVICE_ID",
        _ => return None,
    })
}

/// The bits of a register that read back as written: DRIVE_CURRENTx's
/// INIT_IDRIVE field is the chip's own (read-only) and is left out.
pub fn written_bits(addr: u8) -> u16 {
    if (DRIVE_CURRENT0..DRIVE_CURRENT0 + 4).contains(&addr) { 0xF800 } else { 0xFFFF }
}

/// MANUFACTURER_ID of Texas Instruments.
pub const TI_MANUFACTURER_ID: u16 = 0x5449;
/// DEVICE_ID of the LDC1612/LDC1614 (DS-A; some third-party headers are wrong).
pub const LDC1614_DEVICE_ID: u16 = 0x3055;

/// DATAx_MSB of channel `ch`.
pub const fn data_msb(ch: usize) -> u8 {
    DATA0_MSB + 2 * ch as u8
}
/// DATAx_LSB of channel `ch`.
pub const fn data_lsb(ch: usize) -> u8 {
    DATA0_LSB + 2 * ch as u8
}
/// RCOUNTx of channel `ch`.
pub const fn rcount(ch: usize) -> u8 {
    RCOUNT0 + ch as u8
}
/// OFFSETx of channel `ch`.
pub const fn offset(ch: usize) -> u8 {
    OFFSET0 + ch as u8
}
/// SETTLECOUNTx of channel `ch`.
pub const fn settlecount(ch: usize) -> u8 {
    SETTLECOUNT0 + ch as u8
}
/// CLOCK_DIVIDERSx of channel `ch`.
pub const fn clock_dividers(ch: usize) -> u8 {
    CLOCK_DIVIDERS0 + ch as u8
}
/// DRIVE_CURRENTx of channel `ch`.
pub const fn drive_current(ch: usize) -> u8 {
    DRIVE_CURRENT0 + ch as u8
}

/// Whether `addr` is a register of the LDC1614 (there is none at 0x1D).
pub fn exists(addr: u8) -> bool {
    matches!(addr, 0x00..=0x1C | 0x1E..=0x21 | 0x7E | 0x7F)
}

/// Reset value of a register (DS-A register list).
pub fn reset_value(addr: u8) -> u16 {
    match addr {
        0x08..=0x0B => 0x0080,
        CONFIG => 0x2801,
        MUX_CONFIG => 0x020F,
        MANUFACTURER_ID => TI_MANUFACTURER_ID,
        DEVICE_ID => LDC1614_DEVICE_ID,
        _ => 0x0000,
    }
}

/// STATUS bits.
pub mod status {
    /// [15:14] ERR_CHAN shift.
    pub const ERR_CHAN_SHIFT: u16 = 14;
    /// Under-range.
    pub const ERR_UR: u16 = 1 << 13;
    /// Over-range.
    pub const ERR_OR: u16 = 1 << 12;
    /// Watchdog timeout.
    pub const ERR_WD: u16 = 1 << 11;
    /// Amplitude above 1.8 V.
    pub const ERR_AHE: u16 = 1 << 10;
    /// Amplitude below 1.2 V.
    pub const ERR_ALE: u16 = 1 << 9;
    /// Zero count.
    pub const ERR_ZC: u16 = 1 << 8;
    /// Data ready.
    pub const DRDY: u16 = 1 << 6;
    /// UNREADCONVx: bit 3 − x.
    pub const fn unreadconv(ch: usize) -> u16 {
        1 << (3 - ch)
    }
    /// All error bits.
    pub const ERRORS: u16 = ERR_UR | ERR_OR | ERR_WD | ERR_AHE | ERR_ALE | ERR_ZC;
}

/// Error flags in DATAx_MSB.
pub mod data {
    /// Under-range.
    pub const ERR_UR: u16 = 1 << 15;
    /// Over-range.
    pub const ERR_OR: u16 = 1 << 14;
    /// Watchdog timeout.
    pub const ERR_WD: u16 = 1 << 13;
    /// Amplitude error.
    pub const ERR_AE: u16 = 1 << 12;
}

/// ERROR_CONFIG bits.
pub mod error_config {
    /// Report under-range in DATAx_MSB.
    pub const UR_ERR2OUT: u16 = 1 << 15;
    /// Report over-range in DATAx_MSB.
    pub const OR_ERR2OUT: u16 = 1 << 14;
    /// Report watchdog timeouts in DATAx_MSB.
    pub const WD_ERR2OUT: u16 = 1 << 13;
    /// Report high amplitude as ERR_AE.
    pub const AH_ERR2OUT: u16 = 1 << 12;
    /// Report low amplitude as ERR_AE.
    pub const AL_ERR2OUT: u16 = 1 << 11;
    /// Report under-range in STATUS and on INTB.
    pub const UR_ERR2INT: u16 = 1 << 7;
    /// Report over-range in STATUS and on INTB.
    pub const OR_ERR2INT: u16 = 1 << 6;
    /// Report watchdog timeouts in STATUS and on INTB.
    pub const WD_ERR2INT: u16 = 1 << 5;
    /// Report high amplitude in STATUS and on INTB.
    pub const AH_ERR2INT: u16 = 1 << 4;
    /// Report low amplitude in STATUS and on INTB.
    pub const AL_ERR2INT: u16 = 1 << 3;
    /// Report zero counts in STATUS and on INTB.
    pub const ZC_ERR2INT: u16 = 1 << 2;
    /// Data-ready in STATUS and on INTB.
    pub const DRDY_2INT: u16 = 1;
}

/// CONFIG bits.
pub mod config {
    /// [15:14] ACTIVE_CHAN shift.
    pub const ACTIVE_CHAN_SHIFT: u16 = 14;
    /// Sleep mode.
    pub const SLEEP_MODE_EN: u16 = 1 << 13;
    /// Drive current from IDRIVE.
    pub const RP_OVERRIDE_EN: u16 = 1 << 12;
    /// Low-power activation (1) or full-current (0, recommended).
    pub const SENSOR_ACTIVATE_SEL: u16 = 1 << 11;
    /// Disable automatic amplitude correction.
    pub const AUTO_AMP_DIS: u16 = 1 << 10;
    /// External clock on CLKIN.
    pub const REF_CLK_SRC: u16 = 1 << 9;
    /// Disable INTB.
    pub const INTB_DIS: u16 = 1 << 7;
    /// High-current drive (ch0, single channel only).
    pub const HIGH_CURRENT_DRV: u16 = 1 << 6;
    /// Reserved bits [5:0] must be written as 0b000001.
    pub const RESERVED: u16 = 0x0001;
}

/// MUX_CONFIG fields.
pub mod mux_config {
    /// Autoscan over the RR_SEQUENCE channels.
    pub const AUTOSCAN_EN: u16 = 1 << 15;
    /// [14:13] RR_SEQUENCE shift; 0b10 = channels 0–3.
    pub const RR_SEQUENCE_SHIFT: u16 = 13;
    /// Reserved bits [12:3] must read 00 0100 0001.
    pub const RESERVED: u16 = 0x0208;
}
