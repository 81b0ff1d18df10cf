//! Electronic pressure regulators: first-order lag and saturation.
//!
//! The Enfield TR's step response is not in any source we have
//! (device-facts.md §6); a first-order lag of 50 ms and a 0–0.62 MPa output
//! range (0–90 psi) are documented assumptions in docs/simulator.md.

use crate::error::{Result, finite, positive};

/// One regulator.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Regulator {
    /// Time constant of the first-order lag, seconds.
    pub time_constant_s: f64,
    /// Highest output pressure the part can reach (gauge), pascals.
    pub max_output_pa: f64,
    /// Present output pressure (gauge), pascals.
    pub output_pa: f64,
}

impl Regulator {
    /// A regulator at 0 Pa gauge.
    pub fn new(time_constant_s: f64, max_output_pa: f64) -> Result<Self> {
        positive("regulator time constant", time_constant_s)?;
        positive("regulator maximum output", max_output_pa)?;
        Ok(Regulator { time_constant_s, max_output_pa, output_pa: 0.0 })
    }

    /// Advances by `dt_s` towards `command_pa`, clamped to what the part can do.
    pub fn step(&mut self, dt_s: f64, command_pa: f64) {
        let target = if command_pa.is_finite() { command_pa.clamp(0.0, self.max_output_pa) } else { self.output_pa };
        // Exact discretisation of the lag: no overshoot for any dt.
        let a = (-dt_s / self.time_constant_s).exp();
        self.output_pa = target + (self.output_pa - target) * a;
    }

    /// Checks parameters.
    pub fn validate(&self) -> Result<()> {
        positive("regulator time constant", self.time_constant_s)?;
        positive("regulator maximum output", self.max_output_pa)?;
        finite("regulator output", self.output_pa)?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lag_and_saturation() {
        let mut r = Regulator::new(0.05, 0.62e6).expect("valid");
        r.step(0.05, 0.2e6);
        assert!((r.output_pa - 0.2e6 * (1.0 - (-1.0f64).exp())).abs() < 1e-6);
        for _ in 0..100 {
            r.step(0.01, 5e6);
        }
        assert!((r.output_pa - 0.62e6).abs() < 1.0);
        r.step(1.0, f64::NAN);
        assert!(r.output_pa.is_finite());
        assert!(Regulator::new(0.0, 1.0).is_err());
    }
}
