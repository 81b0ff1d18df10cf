//! From raw DATA words to frequencies and inductances, with a quality that
//! says why a channel cannot be trusted.
//!
//! A channel whose word carries an error bit, whose code sits at a rail, or
//! that the STATUS read attributes an error to, gets no inductance: a flagged
//! channel is never silently turned into a number.

use super::config::LdcConfig;
use super::registers::status;

/// Quality flags of one channel of one sample (a bit set).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
pub struct Quality(pub u16);

impl Quality {
    /// ERR_UR in the data word: the code under-ranged.
    pub const UNDER_RANGE: u16 = 1 << 0;
    /// ERR_OR in the data word: the code over-ranged.
    pub const OVER_RANGE: u16 = 1 << 1;
    /// ERR_WD in the data word: the sensor stopped oscillating.
    pub const WATCHDOG: u16 = 1 << 2;
    /// ERR_AE in the data word: amplitude outside 1.2–1.8 V.
    pub const AMPLITUDE: u16 = 1 << 3;
    /// Code 0 (the chip's under-range value).
    pub const CODE_ZERO: u16 = 1 << 4;
    /// Code 0xFFFFFFF (the chip's over-range value).
    pub const CODE_FULL: u16 = 1 << 5;
    /// Code above 2²⁶, where f_IN reaches f_REF/4 (Klipper's soft over-range).
    pub const SOFT_OVER_RANGE: u16 = 1 << 6;
    /// STATUS named this channel in ERR_CHAN with an error bit set.
    pub const STATUS_ERROR: u16 = 1 << 7;
    /// UNREADCONV was clear: the data is the previous conversion again.
    pub const STALE: u16 = 1 << 8;

    /// No flag at all.
    pub fn is_ok(&self) -> bool {
        self.0 == 0
    }

    /// Flags that make the value unusable (STALE alone still holds a valid, old value).
    pub fn is_error(&self) -> bool {
        self.0 & !Self::STALE != 0
    }

    /// Names of the set flags, for logs and the API.
    pub fn names(&self) -> Vec<&'static str> {
        [
            (Self::UNDER_RANGE, "under_range"),
            (Self::OVER_RANGE, "over_range"),
            (Self::WATCHDOG, "watchdog"),
            (Self::AMPLITUDE, "amplitude"),
            (Self::CODE_ZERO, "code_zero"),
            (Self::CODE_FULL, "code_full"),
            (Self::SOFT_OVER_RANGE, "soft_over_range"),
            (Self::STATUS_ERROR, "status_error"),
            (Self::STALE, "stale"),
        ]
        .into_iter()
        .filter(|(bit, _)| self.0 & bit != 0)
        .map(|(_, n)| n)
        .collect()
    }
}

/// One channel of one sample, converted.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ChannelReading {
    /// The raw (MSB << 16 | LSB) word.
    pub raw: u32,
    /// The 28-bit code.
    pub code: u32,
    /// Sensor frequency, hertz; `None` when flagged.
    pub frequency_hz: Option<f64>,
    /// Tank inductance, henries; `None` when flagged.
    pub inductance_h: Option<f64>,
    /// Why the value may not be used.
    pub quality: Quality,
}

/// Converts one sample's four words with the chip configuration and each
/// channel's total tank capacitance (capacitor + pin + parasitic), farads.
pub fn convert(config: &LdcConfig, tank_capacitance_f: &[f64; 4], status_word: u16, data: &[u32; 4]) -> [ChannelReading; 4] {
    let err_chan = usize::from(status_word >> status::ERR_CHAN_SHIFT);
    let status_errors = status_word & status::ERRORS != 0;
    let mut out = [ChannelReading { raw: 0, code: 0, frequency_hz: None, inductance_h: None, quality: Quality::default() }; 4];
    for ch in 0..4 {
        let raw = data[ch];
        let code = raw & 0x0FFF_FFFF;
        let mut q = 0u16;
        let flags = (raw >> 28) as u16;
        if flags & 0b1000 != 0 {
            q |= Quality::UNDER_RANGE;
        }
        if flags & 0b0100 != 0 {
            q |= Quality::OVER_RANGE;
        }
        if flags & 0b0010 != 0 {
            q |= Quality::WATCHDOG;
        }
        if flags & 0b0001 != 0 {
            q |= Quality::AMPLITUDE;
        }
        if code == 0 {
            q |= Quality::CODE_ZERO;
        }
        if code == 0x0FFF_FFFF {
            q |= Quality::CODE_FULL;
        } else if code > 1 << 26 {
            q |= Quality::SOFT_OVER_RANGE;
        }
        if status_errors && err_chan == ch {
            q |= Quality::STATUS_ERROR;
        }
        if status_word & status::unreadconv(ch) == 0 {
            q |= Quality::STALE;
        }
        let quality = Quality(q);
        let c = &config.channels[ch];
        let f = f64::from(c.fin_divider) * config.f_ref_hz(ch) * (f64::from(code) / (1u64 << 28) as f64 + f64::from(c.offset) / 65536.0);
        let cap = tank_capacitance_f[ch];
        let usable = !quality.is_error() && f.is_finite() && f > 0.0 && cap.is_finite() && cap > 0.0;
        let (frequency_hz, inductance_h) = if usable {
            let w = std::f64::consts::TAU * f;
            (Some(f), Some(1.0 / (w * w * cap)))
        } else {
            (None, None)
        };
        out[ch] = ChannelReading { raw, code, frequency_hz, inductance_h, quality };
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    const ALL_FRESH: u16 = 0x000F | status::DRDY;

    #[test]
    fn clean_codes_convert_by_eq6() {
        let cfg = LdcConfig::default();
        let code = 33_775_362u32; // 10 µH with 100 pF at f_REF 40 MHz (device-facts.md)
        let r = convert(&cfg, &[100e-12; 4], ALL_FRESH, &[code; 4]);
        let l = r[0].inductance_h.expect("clean");
        assert!(((l - 10e-6) / 10e-6).abs() < 1e-7, "{l}");
        assert!(r[0].quality.is_ok());
    }

    #[test]
    fn every_flag_blocks_the_inductance() {
        let cfg = LdcConfig::default();
        let code = 33_775_362u32;
        for bit in 28..32 {
            let r = convert(&cfg, &[100e-12; 4], ALL_FRESH, &[code | (1 << bit), code, code, code]);
            assert!(r[0].inductance_h.is_none() && r[0].quality.is_error(), "bit {bit}");
            assert!(r[1].inductance_h.is_some());
        }
        let r = convert(&cfg, &[100e-12; 4], ALL_FRESH, &[0, 0x0FFF_FFFF, code, code]);
        assert_eq!(r[0].quality.names(), vec!["code_zero"]);
        assert_eq!(r[1].quality.names(), vec!["code_full"]);
        // STATUS names channel 2 with an amplitude error.
        let r = convert(&cfg, &[100e-12; 4], ALL_FRESH | (2 << 14) | status::ERR_ALE, &[code; 4]);
        assert!(r[2].inductance_h.is_none() && r[3].inductance_h.is_some());
        // A stale channel keeps its (old, valid) value but says so.
        let r = convert(&cfg, &[100e-12; 4], status::DRDY | 0b0111, &[code; 4]);
        assert_eq!(r[0].quality.names(), vec!["stale"]);
        assert!(r[0].inductance_h.is_some());
        // A nonsensical capacitance gives no number either.
        let r = convert(&cfg, &[0.0, f64::NAN, 100e-12, 100e-12], ALL_FRESH, &[code; 4]);
        assert!(r[0].inductance_h.is_none() && r[1].inductance_h.is_none() && r[2].inductance_h.is_some());
    }
}
