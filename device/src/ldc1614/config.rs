//! A typed LDC1614 configuration, validated against the datasheet's limits
//! (DS-A Table 43 and §8.1) before any register is written.

use super::registers::{self as reg, config, error_config, mux_config};
use crate::error::DeviceError;

/// Where the reference clock comes from.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(tag = "source", rename_all = "snake_case")]
pub enum ClockSource {
    /// The internal oscillator (35–55 MHz, 43.4 MHz typical).
    Internal {
        /// Nominal frequency used for conversion, hertz.
        f_clk_hz: f64,
    },
    /// A clock on CLKIN (2–40 MHz).
    External {
        /// Its frequency, hertz.
        f_clk_hz: f64,
    },
}

impl ClockSource {
    /// Whether it is CLKIN (an oscillator on the board) rather than the internal one.
    pub fn is_external(&self) -> bool {
        matches!(self, ClockSource::External { .. })
    }

    /// The clock frequency, hertz.
    pub fn f_clk_hz(&self) -> f64 {
        match *self {
            ClockSource::Internal { f_clk_hz } | ClockSource::External { f_clk_hz } => f_clk_hz,
        }
    }
}

/// Input deglitch filter bandwidth (MUX_CONFIG[2:0]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum Deglitch {
    /// 1.0 MHz (b001).
    Mhz1,
    /// 3.3 MHz (b100).
    Mhz3_3,
    /// 10 MHz (b101).
    Mhz10,
    /// 33 MHz (b111; the register table and reset value, not Table 45's b011).
    Mhz33,
}

impl Deglitch {
    /// Register bits.
    pub fn bits(self) -> u16 {
        match self {
            Deglitch::Mhz1 => 0b001,
            Deglitch::Mhz3_3 => 0b100,
            Deglitch::Mhz10 => 0b101,
            Deglitch::Mhz33 => 0b111,
        }
    }

    /// The lowest setting above `f_sensor_max_hz` (DS-A §8.1.7).
    pub fn for_sensor_frequency(f_sensor_max_hz: f64) -> Result<Self, DeviceError> {
        [(1.0e6, Deglitch::Mhz1), (3.3e6, Deglitch::Mhz3_3), (10e6, Deglitch::Mhz10), (33e6, Deglitch::Mhz33)]
            .into_iter()
            .find(|(f, _)| f_sensor_max_hz < *f)
            .map(|(_, d)| d)
            .ok_or_else(|| {
                DeviceError::InvalidConfig(format!("sensor frequency {f_sensor_max_hz} Hz exceeds every deglitch setting (33 MHz)"))
            })
    }
}

/// One channel's conversion settings.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ChannelConfig {
    /// RCOUNTx: conversion time is (16·RCOUNT + 4)/f_REF.
    pub rcount: u16,
    /// SETTLECOUNTx: settle time is 16·SETTLECOUNT/f_REF.
    pub settlecount: u16,
    /// OFFSETx, subtracted from the code (2¹² LSB each).
    pub offset: u16,
    /// FIN_DIVIDERx (1–15).
    pub fin_divider: u16,
    /// FREF_DIVIDERx (1–1023).
    pub fref_divider: u16,
    /// IDRIVEx (0–31), used with RP_OVERRIDE_EN.
    pub idrive: u16,
}

impl Default for ChannelConfig {
    /// For 3.5–7 MHz tanks with a 40 MHz clock: RCOUNT 0x04D6 (TI's example
    /// value, about 490 four-channel sets/s with SETTLECOUNT 32; full resolution would need 0xFFFF),
    /// SETTLECOUNT 32 (above Q·f_REF/(16 f) = 26 for Q = 36 at 3.56 MHz),
    /// dividers 1, IDRIVE 1 (≈ 18 µA, 1.4 V on ~60 kΩ; a server replaces it
    /// with the joint's stored or model-derived code).
    fn default() -> Self {
        ChannelConfig { rcount: 0x04D6, settlecount: 32, offset: 0, fin_divider: 1, fref_divider: 1, idrive: 1 }
    }
}

/// The whole chip's configuration.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct LdcConfig {
    /// Reference clock.
    pub clock: ClockSource,
    /// Per-channel settings.
    pub channels: [ChannelConfig; 4],
    /// Highest sensor frequency expected, hertz (chooses the deglitch, checks
    /// f_IN); a channel reading above it is rejected.
    pub max_sensor_hz: f64,
    /// Lowest plausible sensor frequency, hertz: a channel reading below it is
    /// rejected (a shorted or open coil, a wrong capacitor).
    #[serde(default = "default_min_sensor_hz")]
    pub min_sensor_hz: f64,
    /// ERROR_CONFIG: default routes every error into DATAx_MSB and DRDY to INTB.
    pub error_config: u16,
}

/// The default lowest plausible frequency: 2 MHz, below the 3.56 MHz of a
/// 20 µH coil on 100 pF, the largest the joint's circuits reach
/// (device-facts.md §2 worked example).
fn default_min_sensor_hz() -> f64 {
    2.0e6
}

impl Default for LdcConfig {
    fn default() -> Self {
        LdcConfig {
            clock: ClockSource::External { f_clk_hz: 40e6 },
            channels: [ChannelConfig::default(); 4],
            max_sensor_hz: 7.5e6,
            min_sensor_hz: default_min_sensor_hz(),
            error_config: error_config::UR_ERR2OUT
                | error_config::OR_ERR2OUT
                | error_config::WD_ERR2OUT
                | error_config::AH_ERR2OUT
                | error_config::AL_ERR2OUT
                | error_config::DRDY_2INT,
        }
    }
}

/// Bit times of one 16-bit register read: S, address + W, register, Sr,
/// address + R, two data bytes, P (DS-A §7.5.1, Fig. 12): five bytes of nine
/// bits and three conditions.
pub const I2C_REGISTER_READ_BITS: f64 = 48.0;

/// One bit at 400 kHz through the bus's rise time, seconds: the TWI's SCL
/// period stretches by the rise time, which fast mode allows up to 300 ns.
pub const I2C_BIT_S: f64 = 1.0 / 400e3 + 300e-9;

/// One 16-bit register read on a real 400 kHz bus, seconds (134.4 µs).
pub const I2C_REGISTER_READ_S: f64 = I2C_REGISTER_READ_BITS * I2C_BIT_S;

/// The SETTLECOUNT a tank needs (DS-A eq. 10): SETTLECOUNT ≥ Q · f_REF /
/// (16 · f_SENSOR), so that the oscillation has settled before the
/// conversion starts. Rounded up; at least 4, the chip's own floor.
pub fn settlecount_for(q: f64, f_ref_hz: f64, f_sensor_hz: f64) -> u16 {
    let n = (q * f_ref_hz / (16.0 * f_sensor_hz)).ceil();
    if n.is_finite() { n.clamp(4.0, f64::from(u16::MAX)) as u16 } else { u16::MAX }
}

/// What a firmware adds before its first read: the interrupt's latency, with margin.
pub const BRIDGE_LATENCY_S: f64 = 10e-6;

/// The timing budget of reading one set on data-ready (docs/bridge-protocol.md).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ReadBudget {
    /// The shortest channel dwell, seconds.
    pub dwell_s: f64,
    /// Latency plus nine register reads (STATUS and DATA0..3 MSB/LSB), seconds.
    pub read_time_s: f64,
    /// One conversion set, seconds.
    pub set_period_s: f64,
    /// The smallest margin by which a channel's MSB read ends before that
    /// channel's next result lands; negative: sets cannot be read whole.
    pub slack_s: f64,
}

impl ReadBudget {
    /// Whether every set can be read whole.
    pub fn whole(&self) -> bool {
        self.slack_s > 0.0 && self.read_time_s < self.set_period_s
    }
}

impl std::fmt::Display for ReadBudget {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "a set takes {:.1} µs to read against a dwell of {:.1} µs and a set period of {:.1} µs (slack {:.1} µs)",
            self.read_time_s * 1e6,
            self.dwell_s * 1e6,
            self.set_period_s * 1e6,
            self.slack_s * 1e6
        )
    }
}

/// Channel switch delay of autoscan (DS-A eq. 8): 692 ns + 5/f_REF.
pub fn switch_delay_s(f_ref_hz: f64) -> f64 {
    692e-9 + 5.0 / f_ref_hz
}

impl LdcConfig {
    /// f_REF of channel `ch`, hertz.
    pub fn f_ref_hz(&self, ch: usize) -> f64 {
        self.clock.f_clk_hz() / f64::from(self.channels[ch].fref_divider.max(1))
    }

    /// One channel's dwell in autoscan: settle + conversion + switch, seconds.
    pub fn dwell_s(&self, ch: usize) -> f64 {
        let c = &self.channels[ch];
        let f_ref = self.f_ref_hz(ch);
        let settle = if c.settlecount <= 1 { 32.0 } else { 16.0 * f64::from(c.settlecount) } / f_ref;
        let conversion = (16.0 * f64::from(c.rcount) + 4.0) / f_ref;
        settle + conversion + switch_delay_s(f_ref)
    }

    /// Time for one four-channel set, seconds, and its rate.
    pub fn set_period_s(&self) -> f64 {
        (0..4).map(|ch| self.dwell_s(ch)).sum()
    }

    /// The shortest channel dwell, seconds: the time the bridge has, after
    /// the data-ready edge, to latch channel 0 before its next result lands.
    pub fn min_dwell_s(&self) -> f64 {
        (0..4).map(|ch| self.dwell_s(ch)).fold(f64::INFINITY, f64::min)
    }

    /// Whether a bridge reading on data-ready at 400 kHz can read each set
    /// whole with this configuration, and by what margin.
    pub fn read_budget(&self) -> ReadBudget {
        self.read_budget_at(I2C_REGISTER_READ_S)
    }

    /// The same budget with each register read taking `read_s` (a bridge's
    /// own measurement, its time between steps included).
    pub fn read_budget_at(&self, read_s: f64) -> ReadBudget {
        let dwell_s = self.min_dwell_s();
        let r = read_s;
        // STATUS, then channel k's MSB is the (2 + 2k)-th read; it must end
        // within (k + 1) dwells of the edge.
        let slack_s =
            (0..4).map(|k| (k as f64 + 1.0) * dwell_s - (BRIDGE_LATENCY_S + (2.0 + 2.0 * k as f64) * r)).fold(f64::INFINITY, f64::min);
        ReadBudget { dwell_s, read_time_s: BRIDGE_LATENCY_S + 9.0 * r, set_period_s: self.set_period_s(), slack_s }
    }

    /// Checks every constraint of DS-A Table 43 and the register fields.
    pub fn validate(&self) -> Result<(), DeviceError> {
        let bad = |m: String| Err(DeviceError::InvalidConfig(m));
        let f_clk = self.clock.f_clk_hz();
        if !f_clk.is_finite() || f_clk <= 0.0 {
            return bad(format!("clock frequency {f_clk} Hz is not a positive number"));
        }
        match self.clock {
            ClockSource::External { .. } if !(2e6..=40e6).contains(&f_clk) => {
                return bad(format!("external clock {f_clk} Hz is outside CLKIN's 2–40 MHz"));
            }
            ClockSource::Internal { .. } if !(35e6..=55e6).contains(&f_clk) => {
                return bad(format!("internal oscillator {f_clk} Hz is outside its 35–55 MHz"));
            }
            _ => {}
        }
        if !self.max_sensor_hz.is_finite() || !(1e3..=10e6).contains(&self.max_sensor_hz) {
            return bad(format!("maximum sensor frequency {} Hz is outside the LDC1614's 1 kHz–10 MHz", self.max_sensor_hz));
        }
        if !self.min_sensor_hz.is_finite() || self.min_sensor_hz < 1e3 || self.min_sensor_hz >= self.max_sensor_hz {
            return bad(format!(
                "minimum sensor frequency {} Hz must be at least 1 kHz and below the maximum {} Hz",
                self.min_sensor_hz, self.max_sensor_hz
            ));
        }
        let f_ref_max = match self.clock {
            ClockSource::Internal { .. } => 55e6,
            ClockSource::External { .. } => 40e6,
        };
        for (ch, c) in self.channels.iter().enumerate() {
            if c.fref_divider == 0 || c.fref_divider > 0x3FF {
                return bad(format!("channel {ch}: FREF_DIVIDER {} must be 1–1023", c.fref_divider));
            }
            if c.fin_divider == 0 || c.fin_divider > 15 {
                return bad(format!("channel {ch}: FIN_DIVIDER {} must be 1–15", c.fin_divider));
            }
            let f_ref = self.f_ref_hz(ch);
            if f_ref > f_ref_max {
                return bad(format!("channel {ch}: f_REF {f_ref} Hz exceeds {f_ref_max} Hz for multi-channel use with this clock"));
            }
            if self.max_sensor_hz >= 8.75e6 && c.fin_divider < 2 {
                return bad(format!("channel {ch}: FIN_DIVIDER must be at least 2 for sensor frequencies at or above 8.75 MHz"));
            }
            let f_in = self.max_sensor_hz / f64::from(c.fin_divider);
            if f_in >= f_ref / 4.0 {
                return bad(format!("channel {ch}: f_IN {f_in} Hz must be below f_REF/4 = {} Hz", f_ref / 4.0));
            }
            if c.rcount <= 8 {
                return bad(format!("channel {ch}: RCOUNT {} must be above 8", c.rcount));
            }
            if c.settlecount <= 3 {
                return bad(format!("channel {ch}: SETTLECOUNT {} must be above 3", c.settlecount));
            }
            if c.idrive > 31 {
                return bad(format!("channel {ch}: IDRIVE {} must be 0–31", c.idrive));
            }
        }
        if self.error_config & 0x0702 != 0 {
            return bad(format!("ERROR_CONFIG {:#06x} sets reserved bits", self.error_config));
        }
        Ok(())
    }

    /// MUX_CONFIG: four-channel autoscan with the deglitch for the sensor frequency.
    pub fn mux_config(&self) -> Result<u16, DeviceError> {
        let d = Deglitch::for_sensor_frequency(self.max_sensor_hz)?;
        Ok(mux_config::AUTOSCAN_EN | (0b10 << mux_config::RR_SEQUENCE_SHIFT) | mux_config::RESERVED | d.bits())
    }

    /// CONFIG for continuous conversion: active, RP override, full-current
    /// activation, automatic amplitude correction off (DS-A Table 41).
    pub fn config_active(&self) -> u16 {
        let ext = matches!(self.clock, ClockSource::External { .. });
        config::RP_OVERRIDE_EN | config::AUTO_AMP_DIS | if ext { config::REF_CLK_SRC } else { 0 } | config::RESERVED
    }

    /// The register writes that configure the chip, in order, CONFIG last
    /// (the chip must be configured in sleep; clearing SLEEP_MODE_EN starts it).
    pub fn register_writes(&self) -> Result<Vec<(u8, u16)>, DeviceError> {
        self.validate()?;
        let mut w = Vec::with_capacity(24);
        for (ch, c) in self.channels.iter().enumerate() {
            w.push((reg::rcount(ch), c.rcount));
            w.push((reg::settlecount(ch), c.settlecount));
            w.push((reg::offset(ch), c.offset));
            w.push((reg::clock_dividers(ch), (c.fin_divider << 12) | c.fref_divider));
            w.push((reg::drive_current(ch), c.idrive << 11));
        }
        w.push((reg::ERROR_CONFIG, self.error_config));
        w.push((reg::MUX_CONFIG, self.mux_config()?));
        w.push((reg::CONFIG, self.config_active()));
        Ok(w)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_is_valid_and_matches_the_derived_registers() {
        let c = LdcConfig::default();
        c.validate().expect("defaults are valid");
        // device-facts.md: 4-channel autoscan, 10 MHz deglitch → 0xC20D; CONFIG 0x1601 with CLKIN.
        assert_eq!(c.mux_config().expect("valid"), 0xC20D);
        assert_eq!(c.config_active(), 0x1601);
        let w = c.register_writes().expect("valid");
        assert_eq!(w.last(), Some(&(reg::CONFIG, 0x1601)));
        assert!(w.contains(&(reg::clock_dividers(2), 0x1001)));
        // RCOUNT 0x04D6 with SETTLECOUNT 32 and 40 MHz: ~488 sets per second.
        let rate = 1.0 / c.set_period_s();
        assert!((480.0..500.0).contains(&rate), "{rate}");
    }

    #[test]
    fn each_constraint_names_itself() {
        type Mutation = Box<dyn Fn(&mut LdcConfig)>;
        let cases: Vec<(Mutation, &str)> = vec![
            (Box::new(|c| c.clock = ClockSource::External { f_clk_hz: 50e6 }), "2–40 MHz"),
            (Box::new(|c| c.clock = ClockSource::Internal { f_clk_hz: 20e6 }), "35–55 MHz"),
            (Box::new(|c| c.channels[1].rcount = 8), "RCOUNT 8 must be above 8"),
            (Box::new(|c| c.channels[2].settlecount = 3), "SETTLECOUNT 3"),
            (Box::new(|c| c.channels[0].fin_divider = 0), "FIN_DIVIDER 0"),
            (Box::new(|c| c.channels[3].fref_divider = 0), "FREF_DIVIDER 0"),
            (Box::new(|c| c.channels[0].idrive = 32), "IDRIVE 32"),
            (Box::new(|c| c.max_sensor_hz = 9e6), "at least 2 for sensor frequencies at or above 8.75 MHz"),
            (Box::new(|c| c.channels[1].fref_divider = 8), "f_IN"),
            (Box::new(|c| c.max_sensor_hz = 20e6), "1 kHz–10 MHz"),
            (Box::new(|c| c.min_sensor_hz = 8e6), "below the maximum"),
            (Box::new(|c| c.error_config = 0x0100), "reserved"),
        ];
        for (mutate, needle) in cases {
            let mut c = LdcConfig::default();
            mutate(&mut c);
            let err = c.validate().expect_err(needle).to_string();
            assert!(err.contains(needle), "{err} should mention {needle}");
        }
    }

    #[test]
    fn the_read_budget_of_the_default_and_of_a_fast_configuration() {
        let b = LdcConfig::default().read_budget();
        // Dwell (16·1238 + 4 + 16·32)/40 MHz + 0.817 µs = 508.9 µs; the MSB of
        // channel 0 is read 10 + 2·134.4 = 278.8 µs after the edge.
        assert!((b.dwell_s * 1e6 - 508.9).abs() < 0.1, "{b}");
        assert!((b.slack_s * 1e6 - 230.1).abs() < 0.1, "{b}");
        assert!((b.read_time_s * 1e6 - 1219.6).abs() < 1e-6);
        assert!(b.whole());
        let mut fast = LdcConfig::default();
        for c in &mut fast.channels {
            c.rcount = 0x0080;
            c.settlecount = 16;
        }
        let b = fast.read_budget();
        assert!(!b.whole(), "a 66 µs dwell cannot be read whole: {b}");
        assert!(b.to_string().contains("against a dwell of"));
    }

    #[test]
    fn settlecount_follows_eq_10_and_a_read_is_48_bit_times() {
        // Q 180 at f_REF 40 MHz and a 4.6 MHz tank: 180 · 40 / (16 · 4.6) = 97.8, so 98.
        assert_eq!(settlecount_for(180.0, 40e6, 4.6e6), 98);
        assert_eq!(settlecount_for(1.0, 40e6, 40e6), 4, "the chip's floor");
        assert!((I2C_REGISTER_READ_S * 1e6 - 134.4).abs() < 1e-9);
    }

    #[test]
    fn deglitch_choice() {
        assert_eq!(Deglitch::for_sensor_frequency(0.5e6).expect("ok"), Deglitch::Mhz1);
        assert_eq!(Deglitch::for_sensor_frequency(3.0e6).expect("ok"), Deglitch::Mhz3_3);
        assert_eq!(Deglitch::for_sensor_frequency(7.1e6).expect("ok"), Deglitch::Mhz10);
        assert_eq!(Deglitch::Mhz33.bits(), 0b111);
    }
}
