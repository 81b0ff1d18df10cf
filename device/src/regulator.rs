//! Regulator outputs: pressures in pascals to DAC counts, with hard limits.
//!
//! The regulator model varies (device-facts.md §6: the Enfield TR's signal
//! type, span and full-scale pressure come from the part number), so each
//! channel's scaling is configuration: the DAC's full-scale voltage, the
//! regulator's command signal range, and the pressures at either end of it.
//! The pressure limit is enforced here, below anything a caller asks: no
//! value, NaN and infinities included, produces counts above the limit's.

use crate::error::DeviceError;

/// The highest signal voltage a channel may name (DAC full scale, signal, monitor).
pub const MAX_SIGNAL_V: f64 = 100.0;
/// The highest gauge pressure a regulator's range may reach: 10 MPa.
pub const MAX_PRESSURE_PA: f64 = 10.0e6;
/// The lowest: vacuum, as gauge pressure.
pub const MIN_PRESSURE_PA: f64 = -101_325.0;

/// Scaling of one output.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct RegulatorChannel {
    /// Voltage the DAC puts out at 65 535 counts.
    pub dac_full_scale_v: f64,
    /// Command signal at the regulator's lowest pressure, volts.
    pub signal_min_v: f64,
    /// Command signal at its highest pressure, volts.
    pub signal_max_v: f64,
    /// Gauge pressure at the lowest signal, pascals.
    pub pressure_min_pa: f64,
    /// Gauge pressure at the highest signal, pascals.
    pub pressure_max_pa: f64,
    /// Highest pressure this output may ever command, pascals (the paper's 0.41 MPa).
    pub limit_pa: f64,
    /// The regulator's monitor output, if it has one wired to the bridge's
    /// ADC: the monitor voltage that reads as the ADC's full scale (10 V for
    /// a 0–10 V monitor through the reference board's 2:1 divider). The
    /// monitor follows the command's scaling (signal range to pressure range).
    #[serde(default)]
    pub monitor_full_scale_v: Option<f64>,
}

impl Default for RegulatorChannel {
    /// A 0–10 V DAC into a 0–10 V, 0–0.62 MPa (90 psi) regulator, limited to 0.41 MPa.
    fn default() -> Self {
        RegulatorChannel {
            dac_full_scale_v: 10.0,
            signal_min_v: 0.0,
            signal_max_v: 10.0,
            pressure_min_pa: 0.0,
            pressure_max_pa: 0.62e6,
            limit_pa: 0.41e6,
            monitor_full_scale_v: None,
        }
    }
}

impl RegulatorChannel {
    /// Checks the scaling.
    pub fn validate(&self) -> Result<(), DeviceError> {
        let all = [self.dac_full_scale_v, self.signal_min_v, self.signal_max_v, self.pressure_min_pa, self.pressure_max_pa, self.limit_pa];
        if all.iter().any(|v| !v.is_finite()) {
            return Err(DeviceError::InvalidArgument("regulator scaling has a non-finite value".into()));
        }
        // Physical bounds: no pneumatic regulator a bellows joint uses spans
        // more than 10 MPa, none goes below vacuum, and none is driven by
        // more than 100 V; a value past them is a typo, not a part.
        for (name, v) in [("dac_full_scale_v", self.dac_full_scale_v), ("signal_max_v", self.signal_max_v)]
            .into_iter()
            .chain(self.monitor_full_scale_v.map(|m| ("monitor_full_scale_v", m)))
        {
            if v > MAX_SIGNAL_V {
                return Err(DeviceError::InvalidArgument(format!(
                    "regulator {name} {v} V is above {MAX_SIGNAL_V} V, beyond any regulator's signal"
                )));
            }
        }
        if self.pressure_max_pa > MAX_PRESSURE_PA || self.pressure_min_pa < MIN_PRESSURE_PA {
            return Err(DeviceError::InvalidArgument(format!(
                "regulator pressure range {}–{} Pa lies outside {MIN_PRESSURE_PA}–{MAX_PRESSURE_PA} Pa gauge (vacuum to 10 MPa)",
                self.pressure_min_pa, self.pressure_max_pa
            )));
        }
        if self.dac_full_scale_v <= 0.0 || self.signal_max_v <= self.signal_min_v || self.signal_min_v < 0.0 {
            return Err(DeviceError::InvalidArgument(format!(
                "regulator signal range {}–{} V must be increasing, non-negative and within the DAC's {} V",
                self.signal_min_v, self.signal_max_v, self.dac_full_scale_v
            )));
        }
        if self.signal_max_v > self.dac_full_scale_v {
            return Err(DeviceError::InvalidArgument(format!(
                "regulator signal maximum {} V exceeds the DAC's full scale {} V",
                self.signal_max_v, self.dac_full_scale_v
            )));
        }
        if let Some(m) = self.monitor_full_scale_v
            && !(m.is_finite() && m > 0.0)
        {
            return Err(DeviceError::InvalidArgument(format!("regulator monitor_full_scale_v {m} must be a positive number of volts")));
        }
        if self.pressure_max_pa <= self.pressure_min_pa {
            return Err(DeviceError::InvalidArgument("regulator pressure range must be increasing".into()));
        }
        if self.limit_pa < self.pressure_min_pa || self.limit_pa > self.pressure_max_pa {
            return Err(DeviceError::InvalidArgument(format!(
                "pressure limit {} Pa lies outside the regulator's range {}–{} Pa",
                self.limit_pa, self.pressure_min_pa, self.pressure_max_pa
            )));
        }
        Ok(())
    }

    /// The pressure actually commanded for a request: clamped to the
    /// regulator's minimum and the limit; NaN becomes the minimum (safe).
    pub fn clamp_pa(&self, pressure_pa: f64) -> f64 {
        if pressure_pa.is_nan() { self.pressure_min_pa } else { pressure_pa.clamp(self.pressure_min_pa, self.limit_pa) }
    }

    /// DAC counts for a requested pressure (clamped first).
    pub fn counts(&self, pressure_pa: f64) -> u16 {
        let p = self.clamp_pa(pressure_pa);
        let frac = (p - self.pressure_min_pa) / (self.pressure_max_pa - self.pressure_min_pa);
        let v = self.signal_min_v + frac * (self.signal_max_v - self.signal_min_v);
        (v / self.dac_full_scale_v * 65535.0).round().clamp(0.0, 65535.0) as u16
    }

    /// The pressure a monitor reading of `counts` (16-bit, 65 535 = the
    /// ADC's full scale) stands for; `None` without a monitor.
    pub fn monitor_pa(&self, counts: u16) -> Option<f64> {
        let full = self.monitor_full_scale_v?;
        let v = f64::from(counts) / 65535.0 * full;
        Some(
            self.pressure_min_pa
                + (v - self.signal_min_v) / (self.signal_max_v - self.signal_min_v) * (self.pressure_max_pa - self.pressure_min_pa),
        )
    }

    /// Pressure commanded by `counts`.
    pub fn pressure_pa(&self, counts: u16) -> f64 {
        let v = f64::from(counts) / 65535.0 * self.dac_full_scale_v;
        self.pressure_min_pa
            + (v - self.signal_min_v) / (self.signal_max_v - self.signal_min_v) * (self.pressure_max_pa - self.pressure_min_pa)
    }
}

/// The four outputs, regulators 1…4 on bellows 1…4.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct RegulatorConfig {
    /// Scaling and limit of each output.
    pub channels: [RegulatorChannel; 4],
    /// The rest state's pressures (the bridge watchdog's safe outputs),
    /// pascals: one uniform pressure, P_base unless configured.
    pub safe_pa: [f64; 4],
    /// How far the rest state's four pressures may differ, pascals.
    #[serde(default = "default_safe_tolerance_pa")]
    pub safe_tolerance_pa: f64,
}

/// The default of `safe_tolerance_pa`: 5 kPa, about the regulators' own repeatability.
pub const DEFAULT_SAFE_TOLERANCE_PA: f64 = 5_000.0;

fn default_safe_tolerance_pa() -> f64 {
    DEFAULT_SAFE_TOLERANCE_PA
}

impl Default for RegulatorConfig {
    /// Four default channels at rest at the paper's P_base, 0.2 MPa.
    fn default() -> Self {
        RegulatorConfig { channels: [RegulatorChannel::default(); 4], safe_pa: [0.2e6; 4], safe_tolerance_pa: DEFAULT_SAFE_TOLERANCE_PA }
    }
}

impl RegulatorConfig {
    /// Checks every channel.
    pub fn validate(&self) -> Result<(), DeviceError> {
        if !(self.safe_tolerance_pa.is_finite() && (0.0..=100_000.0).contains(&self.safe_tolerance_pa)) {
            return Err(DeviceError::InvalidArgument(format!("safe_tolerance_pa {} must be 0 to 100000 Pa", self.safe_tolerance_pa)));
        }
        for (i, c) in self.channels.iter().enumerate() {
            c.validate().map_err(|e| DeviceError::InvalidArgument(format!("regulator {}: {e}", i + 1)))?;
            let safe = self.safe_pa[i];
            if !(safe.is_finite() && (c.pressure_min_pa..=c.limit_pa).contains(&safe)) {
                return Err(DeviceError::InvalidArgument(format!(
                    "regulator {}: safe pressure {safe} Pa lies outside {}–{} Pa (its minimum and limit)",
                    i + 1,
                    c.pressure_min_pa,
                    c.limit_pa
                )));
            }
        }
        let (lo, hi) = self.safe_pa.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), p| (l.min(*p), h.max(*p)));
        if hi - lo > self.safe_tolerance_pa {
            return Err(DeviceError::InvalidArgument(format!(
                "safe_pa {:?} Pa is not one uniform pressure: its values differ by {} Pa, more than safe_tolerance_pa ({} Pa). \
                 The rest state holds every bellows at one pressure; unequal ones store energy that bends the joint hard \
                 the moment one regulator of a pair lags",
                self.safe_pa,
                hi - lo,
                self.safe_tolerance_pa
            )));
        }
        Ok(())
    }

    /// Counts for four requested pressures.
    pub fn counts(&self, pressures_pa: [f64; 4]) -> [u16; 4] {
        [0, 1, 2, 3].map(|i| self.channels[i].counts(pressures_pa[i]))
    }

    /// Counts of the safe state.
    pub fn safe_counts(&self) -> [u16; 4] {
        self.counts(self.safe_pa)
    }

    /// The pressures four DAC counts command, pascals (the inverse of [`Self::counts`]
    /// up to a count's resolution).
    pub fn pressures_pa(&self, counts: [u16; 4]) -> [f64; 4] {
        [0, 1, 2, 3].map(|i| self.channels[i].pressure_pa(counts[i]))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn default_matches_the_mock_hardware() {
        let c = RegulatorChannel::default();
        c.validate().expect("valid");
        // 0.2 MPa of 0.62 MPa full scale.
        assert_eq!(c.counts(0.2e6), (0.2 / 0.62 * 65535.0_f64).round() as u16);
        assert!((c.pressure_pa(c.counts(0.2e6)) - 0.2e6).abs() < 10.0);
        assert_eq!(c.counts(f64::NAN), 0);
        assert_eq!(c.counts(f64::INFINITY), c.counts(0.41e6));
        assert_eq!(c.counts(-5.0), 0);
    }

    #[test]
    fn a_4_to_20_ma_style_offset_range() {
        // 2–10 V signal (a 0–10 V DAC into a live-zero input).
        // A 0–10 V monitor through a 2:1 divider: half the ADC's scale is 5 V, 0.31 MPa.
        let m = RegulatorChannel { monitor_full_scale_v: Some(10.0), ..Default::default() };
        assert!((m.monitor_pa(32768).expect("a monitor") - 0.31e6).abs() < 10.0);
        assert_eq!(RegulatorChannel::default().monitor_pa(32768), None);
        assert!(RegulatorChannel { monitor_full_scale_v: Some(-1.0), ..Default::default() }.validate().is_err());
        let c = RegulatorChannel { signal_min_v: 2.0, ..Default::default() };
        c.validate().expect("valid");
        assert_eq!(c.counts(0.0), (2.0 / 10.0 * 65535.0_f64).round() as u16);
        let bad = RegulatorChannel { limit_pa: 1e6, ..Default::default() };
        assert!(bad.validate().unwrap_err().to_string().contains("outside the regulator's range"));
    }

    proptest! {
        #[test]
        fn no_request_exceeds_the_limit(p in prop_oneof![any::<f64>(), -1e7f64..1e7], limit in 0.05e6f64..0.6e6) {
            let c = RegulatorChannel { limit_pa: limit, ..Default::default() };
            let counts = c.counts(p);
            prop_assert!(counts <= c.counts(limit));
            prop_assert!(c.pressure_pa(counts) <= limit + 10.0);
            prop_assert!(c.pressure_pa(counts) >= -10.0);
        }
    }
}
