//! Temperature: a slow ambient profile and what it moves in the sensor.
//!
//! - The tank capacitors: C(T) = C₂₅·(1 + α·(T − 25 °C)), α drawn per part
//!   from its dielectric's class ([`Dielectric`]). The host assumes the
//!   nominal capacitance, so a drift of ΔC/C reads as the same relative
//!   change of inductance.
//! - The copper of the coils: R(T) = R₂₅·(1 + 0.0039/K·(T − 25 °C)), and
//!   with it the tank's R_P = L/(R·C) and Q fall, and the oscillation
//!   amplitude the LDC1614 flags with it.
//! - The reference clock: f_REF·(1 + β·(T − 25 °C)); a code is f/f_REF, so
//!   the host, which divides by the nominal f_REF, reads every frequency low
//!   by β·ΔT and every inductance high by twice that.
//!
//! Sizes and sources are in docs/simulator.md.

use serde::{Deserialize, Serialize};

use super::rng::SimRng;
use crate::error::{ModelError, Result, finite};

/// The temperature the parts' values are given at, °C.
pub const REFERENCE_C: f64 = 25.0;

/// Temperature coefficient of copper's resistance near 20–25 °C, per kelvin.
pub const COPPER_PER_K: f64 = 0.0039;

/// The tank capacitors' dielectric.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "UPPERCASE")]
pub enum Dielectric {
    /// EIA class 1 (the paper's "NPO"): 0 ± 30 ppm/K.
    #[default]
    C0G,
    /// EIA class 2: ±15 % over −55…125 °C, non-linear; near room temperature
    /// a typical part falls about 500 ppm/K (a stated assumption).
    X7R,
}

impl Dielectric {
    /// Draws one part's coefficient, per kelvin.
    fn draw(self, rng: &mut SimRng) -> f64 {
        match self {
            // Uniform inside the class's ±30 ppm/K.
            Dielectric::C0G => 30e-6 * (2.0 * rng.uniform() - 1.0),
            // −500 ppm/K typical, parts spread by ±30 % of it.
            Dielectric::X7R => -500e-6 * (1.0 + 0.3 * (2.0 * rng.uniform() - 1.0)),
        }
    }

    /// The largest |α| a part of this dielectric can have, per kelvin.
    pub fn max_coefficient_per_k(self) -> f64 {
        match self {
            Dielectric::C0G => 30e-6,
            Dielectric::X7R => 650e-6,
        }
    }
}

/// The ambient temperature and what follows it (defaults: docs/simulator.md).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ThermalParams {
    /// Temperature at t = 0, °C.
    pub start_c: f64,
    /// Ramp from t = 0, kelvin per second (0: constant).
    pub ramp_k_per_s: f64,
    /// The ramp stops after this change, kelvin (its sign is the ramp's).
    pub ramp_span_k: f64,
    /// The tank capacitors' dielectric.
    pub dielectric: Dielectric,
    /// The external reference oscillator's coefficient, per kelvin.
    pub external_clock_per_k: f64,
    /// The LDC1614's internal oscillator's coefficient, per kelvin (DS-A §6.5: −13 ppm/°C).
    pub internal_clock_per_k: f64,
}

impl Default for ThermalParams {
    fn default() -> Self {
        ThermalParams {
            start_c: REFERENCE_C,
            ramp_k_per_s: 0.0,
            ramp_span_k: 0.0,
            dielectric: Dielectric::C0G,
            external_clock_per_k: 0.4e-6,
            internal_clock_per_k: -13e-6,
        }
    }
}

impl ThermalParams {
    /// Checks every field.
    pub fn validate(&self) -> Result<()> {
        for (what, v, lo, hi) in [
            ("start temperature (°C)", self.start_c, -40.0, 85.0),
            ("temperature ramp (K/s)", self.ramp_k_per_s, -1.0, 1.0),
            ("temperature ramp span (K)", self.ramp_span_k.abs(), 0.0, 100.0),
            ("external clock coefficient (1/K)", self.external_clock_per_k, -1e-4, 1e-4),
            ("internal clock coefficient (1/K)", self.internal_clock_per_k, -1e-4, 1e-4),
        ] {
            finite(what, v)?;
            if !(lo..=hi).contains(&v) {
                return Err(ModelError::OutOfRange { what, value: v, min: lo, max: hi });
            }
        }
        Ok(())
    }

    /// The temperature at time `t_s`, °C: the start, plus the ramp until it has covered its span.
    pub fn temperature_c(&self, t_s: f64) -> f64 {
        let change = self.ramp_k_per_s * t_s.max(0.0);
        self.start_c + change.clamp(-self.ramp_span_k.abs(), self.ramp_span_k.abs())
    }
}

/// The per-part coefficients drawn for one joint.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PartCoefficients {
    /// Each tank capacitor's α, per kelvin.
    pub capacitor_per_k: [f64; 4],
}

impl PartCoefficients {
    /// Draws the parts from `seed`, apart from the build's own draws, so the
    /// build of a seed is the same whatever the dielectric.
    pub fn draw(dielectric: Dielectric, seed: u64) -> Self {
        let mut rng = SimRng::new(seed ^ 0x7E4D_C0EF);
        PartCoefficients { capacitor_per_k: [0; 4].map(|_| dielectric.draw(&mut rng)) }
    }

    /// Each tank's capacitance at `temperature_c` given its value at 25 °C, farads.
    pub fn capacitance_f(&self, at_25c_f: [f64; 4], temperature_c: f64) -> [f64; 4] {
        let dt = temperature_c - REFERENCE_C;
        [0, 1, 2, 3].map(|c| at_25c_f[c] * (1.0 + self.capacitor_per_k[c] * dt))
    }
}

/// The coils' resistance at `temperature_c` relative to 25 °C.
pub fn copper_resistance_scale(temperature_c: f64) -> f64 {
    1.0 + COPPER_PER_K * (temperature_c - REFERENCE_C)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_ramp_covers_its_span_and_stops() {
        let t = ThermalParams { ramp_k_per_s: 10.0 / 600.0, ramp_span_k: 10.0, ..Default::default() };
        assert_eq!(t.temperature_c(0.0), 25.0);
        assert!((t.temperature_c(300.0) - 30.0).abs() < 1e-12);
        assert_eq!(t.temperature_c(6000.0), 35.0);
        let down = ThermalParams { ramp_k_per_s: -0.01, ramp_span_k: 5.0, ..Default::default() };
        assert_eq!(down.temperature_c(1e4), 20.0);
        assert!(ThermalParams { start_c: 200.0, ..Default::default() }.validate().is_err());
        assert!(ThermalParams { ramp_k_per_s: f64::NAN, ..Default::default() }.validate().is_err());
    }

    #[test]
    fn capacitors_drift_by_their_coefficient_within_their_class() {
        for d in [Dielectric::C0G, Dielectric::X7R] {
            let parts = PartCoefficients::draw(d, 7);
            assert_eq!(parts, PartCoefficients::draw(d, 7));
            let c25 = [100e-12, 101e-12, 99e-12, 100.5e-12];
            let c35 = parts.capacitance_f(c25, 35.0);
            for ch in 0..4 {
                let a = parts.capacitor_per_k[ch];
                assert!(a.abs() <= d.max_coefficient_per_k());
                assert!(((c35[ch] / c25[ch] - 1.0) - a * 10.0).abs() < 1e-15);
            }
            if d == Dielectric::X7R {
                assert!(parts.capacitor_per_k.iter().all(|&a| a < -300e-6));
            }
        }
        assert!((copper_resistance_scale(35.0) - 1.039).abs() < 1e-12);
    }
}
