//! From raw DATA words to frequencies and inductances, with a quality that
//! says what the chip reported about each channel.
//!
//! Flags come in two kinds (device-facts.md §8, after TI's AN959):
//!
//! - **Rejecting** flags mean the number is not a measurement: under-range,
//!   over-range, watchdog, zero count, code 0 or full scale, a soft
//!   over-range (code ≥ 2²⁶, f_IN at f_REF/4), or a frequency outside the
//!   range the configuration expects. Such a channel gets no inductance; a
//!   rejected channel is never silently turned into a number.
//! - **Warnings** leave the value valid: an amplitude outside 1.2–1.8 V
//!   (ERR_AE in the data word, ERR_AHE/ERR_ALE in STATUS), which AN959
//!   Table 2 note 4 says still comes with valid conversion data; a stale
//!   channel (UNREADCONV clear: the previous conversion again); and a sample
//!   the bridge could not be sure was read from one conversion set (each
//!   channel is still a valid measurement, at most one set period older or
//!   newer than the others).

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
    /// STATUS named this channel in ERR_CHAN with ERR_UR, ERR_OR or ERR_WD set.
    pub const STATUS_ERROR: u16 = 1 << 7;
    /// UNREADCONV was clear: the data is the previous conversion again.
    pub const STALE: u16 = 1 << 8;
    /// STATUS named this channel in ERR_CHAN with ERR_ZC: the sensor did not oscillate.
    pub const ZERO_COUNT: u16 = 1 << 9;
    /// The frequency lies outside the configuration's plausible range
    /// (`LdcConfig::min_sensor_hz` to `max_sensor_hz`).
    pub const FREQUENCY_RANGE: u16 = 1 << 10;
    /// STATUS named this channel in ERR_CHAN with ERR_AHE or ERR_ALE.
    pub const STATUS_AMPLITUDE: u16 = 1 << 11;
    /// The bridge could not be sure that this sample's four channels come
    /// from one conversion set (a late read, a missed data-ready edge, or a
    /// dwell shorter than a channel's read). Set on every channel of the sample.
    pub const SET_UNCERTAIN: u16 = 1 << 12;

    /// Flags that only warn: the value is still a valid measurement.
    pub const WARNINGS: u16 = Self::AMPLITUDE | Self::STATUS_AMPLITUDE | Self::STALE | Self::SET_UNCERTAIN;

    /// No flag at all.
    pub fn is_ok(&self) -> bool {
        self.0 == 0
    }

    /// Whether any flag rejects the value (anything but a warning).
    pub fn rejects(&self) -> bool {
        self.0 & !Self::WARNINGS != 0
    }

    /// Whether a warning is set.
    pub fn warns(&self) -> bool {
        self.0 & Self::WARNINGS != 0
    }

    /// Names of the set flags that reject the value.
    pub fn rejecting_names(&self) -> Vec<&'static str> {
        Quality(self.0 & !Self::WARNINGS).names()
    }

    /// Why channel `ch` cannot be used, if a flag rejects it: "channel 2 rejected: code_zero".
    pub fn rejection(&self, ch: usize) -> Option<String> {
        self.rejects().then(|| format!("channel {ch} rejected: {}", self.rejecting_names().join(",")))
    }

    /// Names of the set flags, for logs and the API.
    pub fn names(&self) -> Vec<&'static str> {
        if self.0 == 0 {
            // Nearly every sample: no table walk.
            return Vec::new();
        }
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
            (Self::ZERO_COUNT, "zero_count"),
            (Self::FREQUENCY_RANGE, "frequency_range"),
            (Self::STATUS_AMPLITUDE, "status_amplitude"),
            (Self::SET_UNCERTAIN, "set_uncertain"),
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
/// `set_uncertain` is the bridge's word that the four may come from two sets.
pub fn convert(
    config: &LdcConfig,
    tank_capacitance_f: &[f64; 4],
    status_word: u16,
    data: &[u32; 4],
    set_uncertain: bool,
) -> [ChannelReading; 4] {
    let err_chan = usize::from(status_word >> status::ERR_CHAN_SHIFT);
    let status_rejects = status_word & (status::ERR_UR | status::ERR_OR | status::ERR_WD) != 0;
    let status_amplitude = status_word & (status::ERR_AHE | status::ERR_ALE) != 0;
    let status_zero = status_word & status::ERR_ZC != 0;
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
        if err_chan == ch {
            if status_rejects {
                q |= Quality::STATUS_ERROR;
            }
            if status_amplitude {
                q |= Quality::STATUS_AMPLITUDE;
            }
            if status_zero {
                q |= Quality::ZERO_COUNT;
            }
        }
        if status_word & status::unreadconv(ch) == 0 {
            q |= Quality::STALE;
        }
        if set_uncertain {
            q |= Quality::SET_UNCERTAIN;
        }
        let c = &config.channels[ch];
        let f = f64::from(c.fin_divider) * config.f_ref_hz(ch) * (f64::from(code) / (1u64 << 28) as f64 + f64::from(c.offset) / 65536.0);
        if code != 0 && !(f.is_finite() && f >= config.min_sensor_hz && f <= config.max_sensor_hz) {
            q |= Quality::FREQUENCY_RANGE;
        }
        let quality = Quality(q);
        let cap = tank_capacitance_f[ch];
        let usable = !quality.rejects() && f.is_finite() && f > 0.0 && cap.is_finite() && cap > 0.0;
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

    fn convert(config: &LdcConfig, c: &[f64; 4], st: u16, data: &[u32; 4]) -> [ChannelReading; 4] {
        super::convert(config, c, st, data, false)
    }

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
    fn rejecting_flags_block_the_inductance_and_warnings_do_not() {
        let cfg = LdcConfig::default();
        let code = 33_775_362u32;
        // UR, OR and WD reject (AN959 §3); ERR_AE only warns (AN959 Table 2 note 4).
        for bit in 29..32 {
            let r = convert(&cfg, &[100e-12; 4], ALL_FRESH, &[code | (1 << bit), code, code, code]);
            assert!(r[0].inductance_h.is_none() && r[0].quality.rejects(), "bit {bit}");
            assert!(r[1].inductance_h.is_some());
        }
        let r = convert(&cfg, &[100e-12; 4], ALL_FRESH, &[code | (1 << 28), code, code, code]);
        assert_eq!(r[0].quality.names(), vec!["amplitude"]);
        assert!(!r[0].quality.rejects() && r[0].quality.warns() && !r[0].quality.is_ok());
        assert!(((r[0].inductance_h.expect("amplitude only warns") - 10e-6) / 10e-6).abs() < 1e-7);
        let r = convert(&cfg, &[100e-12; 4], ALL_FRESH, &[0, 0x0FFF_FFFF, code, code]);
        assert_eq!(r[0].quality.names(), vec!["code_zero"]);
        assert_eq!(r[1].quality.names(), vec!["code_full", "frequency_range"]);
        // STATUS names channel 2 with an amplitude error: a warning on channel 2 only.
        let r = convert(&cfg, &[100e-12; 4], ALL_FRESH | (2 << 14) | status::ERR_ALE, &[code; 4]);
        assert_eq!(r[2].quality.names(), vec!["status_amplitude"]);
        assert!(r[2].inductance_h.is_some() && r[3].quality.is_ok());
        // STATUS names channel 1 with a zero count, channel 3 with a watchdog: both rejected.
        let r = convert(&cfg, &[100e-12; 4], ALL_FRESH | (1 << 14) | status::ERR_ZC, &[code; 4]);
        assert_eq!(r[1].quality.names(), vec!["zero_count"]);
        assert!(r[1].inductance_h.is_none());
        let r = convert(&cfg, &[100e-12; 4], ALL_FRESH | (3 << 14) | status::ERR_WD, &[code; 4]);
        assert_eq!(r[3].quality.rejecting_names(), vec!["status_error"]);
        // A code above 2²⁶ is a soft over-range.
        let r = convert(&cfg, &[100e-12; 4], ALL_FRESH, &[(1 << 26) + 1, code, code, code]);
        assert!(r[0].quality.names().contains(&"soft_over_range") && r[0].inductance_h.is_none());
        // A frequency below the configured plausible range (0.5 MHz against 2 MHz).
        let low = (0.5e6 / 40e6 * (1u64 << 28) as f64) as u32;
        let r = convert(&cfg, &[100e-12; 4], ALL_FRESH, &[low, code, code, code]);
        assert_eq!(r[0].quality.names(), vec!["frequency_range"]);
        assert!(r[0].inductance_h.is_none());
        // The bridge's doubt about the set marks every channel, as a warning.
        let r = super::convert(&cfg, &[100e-12; 4], ALL_FRESH, &[code; 4], true);
        assert!(r.iter().all(|c| c.quality.names() == vec!["set_uncertain"] && c.inductance_h.is_some() && !c.quality.rejects()));
        // A stale channel keeps its (old, valid) value but says so.
        let r = convert(&cfg, &[100e-12; 4], status::DRDY | 0b0111, &[code; 4]);
        assert_eq!(r[0].quality.names(), vec!["stale"]);
        assert!(r[0].inductance_h.is_some());
        // A nonsensical capacitance gives no number either.
        let r = convert(&cfg, &[0.0, f64::NAN, 100e-12, 100e-12], ALL_FRESH, &[code; 4]);
        assert!(r[0].inductance_h.is_none() && r[1].inductance_h.is_none() && r[2].inductance_h.is_some());
    }
}
