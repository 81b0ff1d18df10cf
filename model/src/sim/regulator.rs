//! The pneumatics of one bellows: an electronic pressure regulator with a
//! dead band, a lag and a flow limit, feeding the bellows' volume through an
//! orifice (the tube and fittings).
//!
//! The Enfield TR's step response, dead band and flow are in no source we
//! have (device-facts.md §6), so every size is a stated assumption in
//! docs/simulator.md. The model, per step:
//! 1. **Dead band:** the regulator's set point follows the command only once
//!    the command has moved more than the dead band from it (a play), so an
//!    output reached from above and from below differs by twice the band.
//! 2. **Lag:** the regulated pressure at its outlet follows the set point
//!    through a first-order lag (the valve and its pilot), exactly discretised.
//! 3. **Orifice and volume:** air flows from the outlet into the bellows (or
//!    back out through the regulator's vent) through an orifice,
//!    Q = C_d·A·√(2|ΔP|/ρ), ρ the upstream density, capped at the regulator's
//!    rated flow; the bellows' pressure rises isothermally,
//!    dP/dt = P_atm·Q_std/V. A step that would pass the outlet's pressure
//!    lands on it, so a bellows at rest is at rest bit for bit.

use crate::error::{ModelError, Result, finite, positive};

/// Atmospheric pressure, pascals (the gauge pressures' zero).
pub const ATMOSPHERE_PA: f64 = 101_325.0;
/// Density of air at atmospheric pressure and 20 °C, kg/m³.
pub const AIR_DENSITY_KG_M3: f64 = 1.204;

/// Sizes of the pneumatics (defaults and reasons: docs/simulator.md).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct PneumaticParams {
    /// Time constant of the regulator's own lag (valve and pilot), seconds.
    pub regulator_time_constant_s: f64,
    /// Highest output pressure the part can reach (gauge), pascals.
    pub regulator_max_pa: f64,
    /// Half-width of the regulator's dead band, pascals.
    pub dead_band_pa: f64,
    /// The regulator's rated flow, standard litres per minute.
    pub flow_limit_slpm: f64,
    /// Effective diameter of the orifice between regulator and bellows, metres.
    pub orifice_diameter_m: f64,
    /// Discharge coefficient of the orifice.
    pub discharge_coefficient: f64,
    /// Volume of one bellows and its tube, m³.
    pub volume_m3: f64,
}

impl Default for PneumaticParams {
    fn default() -> Self {
        PneumaticParams {
            regulator_time_constant_s: 0.02,
            regulator_max_pa: 0.62e6,
            dead_band_pa: 0.002 * 0.62e6,
            flow_limit_slpm: 200.0,
            orifice_diameter_m: 4e-3,
            discharge_coefficient: 0.6,
            volume_m3: 0.545e-3,
        }
    }
}

impl PneumaticParams {
    /// Checks every field.
    pub fn validate(&self) -> Result<()> {
        positive("regulator time constant", self.regulator_time_constant_s)?;
        positive("regulator maximum output", self.regulator_max_pa)?;
        positive("regulator flow limit", self.flow_limit_slpm)?;
        positive("orifice diameter", self.orifice_diameter_m)?;
        positive("discharge coefficient", self.discharge_coefficient)?;
        positive("bellows volume", self.volume_m3)?;
        finite("dead band", self.dead_band_pa)?;
        if !(0.0..=0.1 * self.regulator_max_pa).contains(&self.dead_band_pa) {
            return Err(ModelError::OutOfRange {
                what: "dead band (Pa)",
                value: self.dead_band_pa,
                min: 0.0,
                max: 0.1 * self.regulator_max_pa,
            });
        }
        Ok(())
    }

    /// The fastest the bellows' pressure can change, Pa/s: the rated flow into its volume.
    pub fn max_rate_pa_s(&self) -> f64 {
        ATMOSPHERE_PA * self.flow_limit_slpm / 60_000.0 / self.volume_m3
    }

    /// The rate of the bellows' pressure (Pa/s, signed) for an outlet at
    /// `outlet_pa` and a bellows at `bellows_pa` (both gauge).
    pub fn rate_pa_s(&self, outlet_pa: f64, bellows_pa: f64) -> f64 {
        let dp = outlet_pa - bellows_pa;
        let upstream_abs = outlet_pa.max(bellows_pa) + ATMOSPHERE_PA;
        let rho = AIR_DENSITY_KG_M3 * upstream_abs / ATMOSPHERE_PA;
        let area = std::f64::consts::FRAC_PI_4 * self.orifice_diameter_m * self.orifice_diameter_m;
        let q_actual = self.discharge_coefficient * area * (2.0 * dp.abs() / rho).sqrt();
        let q_std = (q_actual * rho / AIR_DENSITY_KG_M3).min(self.flow_limit_slpm / 60_000.0);
        dp.signum() * ATMOSPHERE_PA * q_std / self.volume_m3
    }
}

/// One regulator and the bellows it feeds.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Regulator {
    params: PneumaticParams,
    /// The set point the regulator acts on (the command through the dead band), gauge Pa.
    set_point_pa: f64,
    /// Regulated pressure at the outlet, gauge Pa.
    outlet_pa: f64,
    /// Pressure in the bellows, gauge Pa.
    bellows_pa: f64,
}

impl Regulator {
    /// A regulator and its bellows at 0 Pa gauge.
    pub fn new(params: PneumaticParams) -> Result<Self> {
        params.validate()?;
        Ok(Regulator { params, set_point_pa: 0.0, outlet_pa: 0.0, bellows_pa: 0.0 })
    }

    /// Pressure in the bellows (gauge), pascals: what bends the joint.
    pub fn bellows_pa(&self) -> f64 {
        self.bellows_pa
    }

    /// Pressure at the regulator's outlet (gauge), pascals.
    pub fn outlet_pa(&self) -> f64 {
        self.outlet_pa
    }

    /// Parameters.
    pub fn params(&self) -> &PneumaticParams {
        &self.params
    }

    /// The command clamped to what the part can do; a non-finite one holds the set point.
    fn target(&self, command_pa: f64) -> f64 {
        if command_pa.is_finite() { command_pa.clamp(0.0, self.params.regulator_max_pa) } else { self.set_point_pa }
    }

    /// Advances by `dt_s` towards `command_pa`.
    pub fn step(&mut self, dt_s: f64, command_pa: f64) {
        let target = self.target(command_pa);
        let band = self.params.dead_band_pa;
        if target > self.set_point_pa + band {
            self.set_point_pa = target - band;
        } else if target < self.set_point_pa - band {
            self.set_point_pa = target + band;
        }
        // Exact discretisation of the lag: no overshoot for any dt.
        let a = (-dt_s / self.params.regulator_time_constant_s).exp();
        self.outlet_pa = self.set_point_pa + (self.outlet_pa - self.set_point_pa) * a;
        let change = self.params.rate_pa_s(self.outlet_pa, self.bellows_pa) * dt_s;
        let gap = self.outlet_pa - self.bellows_pa;
        self.bellows_pa = if change.abs() >= gap.abs() { self.outlet_pa } else { self.bellows_pa + change };
    }

    /// Everything at the command at once: a regulator left long enough.
    pub fn settle(&mut self, command_pa: f64) {
        let p = self.target(command_pa);
        self.set_point_pa = p;
        self.outlet_pa = p;
        self.bellows_pa = p;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_small_step_follows_the_orifice_and_a_large_one_the_flow_limit() {
        let p = PneumaticParams { dead_band_pa: 0.0, ..Default::default() };
        // A large gap: the bellows' pressure climbs at the rated flow.
        let slope = p.rate_pa_s(0.35e6, 0.2e6);
        assert!(((slope - p.max_rate_pa_s()) / p.max_rate_pa_s()).abs() < 1e-12, "{slope} Pa/s against {}", p.max_rate_pa_s());
        let mut r = Regulator::new(p).expect("valid");
        r.settle(0.2e6);
        let dt = 1e-4;
        for _ in 0..200 {
            r.step(dt, 0.45e6);
        }
        let before = r.bellows_pa();
        r.step(dt, 0.45e6);
        assert!(((r.bellows_pa() - before) / dt - p.max_rate_pa_s()).abs() < 1e-6 * p.max_rate_pa_s());
        // 200 SLPM into 0.545 L: about 620 kPa/s.
        assert!((p.max_rate_pa_s() - 620e3).abs() < 5e3, "{}", p.max_rate_pa_s());
        // A small gap: the orifice's √ΔP law, at the upstream density.
        let rate = p.rate_pa_s(0.201e6, 0.2e6);
        let rho = AIR_DENSITY_KG_M3 * (0.201e6 + ATMOSPHERE_PA) / ATMOSPHERE_PA;
        let q = 0.6 * std::f64::consts::FRAC_PI_4 * 16e-6 * (2.0 * 1e3 / rho).sqrt() * rho / AIR_DENSITY_KG_M3;
        assert!((rate - ATMOSPHERE_PA * q / p.volume_m3).abs() < 1e-6 * rate);
        // A 60 kPa step is done to 0.1 % in about a tenth of a second, and
        // then comes to rest bit for bit.
        let mut r = Regulator::new(p).expect("valid");
        r.settle(0.2e6);
        let mut t = 0.0;
        while (r.bellows_pa() - 0.26e6).abs() > 60.0 {
            r.step(1e-3, 0.26e6);
            t += 1e-3;
            assert!(t < 2.0, "never arrives: {}", r.bellows_pa());
        }
        assert!(t > 0.08 && t < 0.3, "{t} s");
        let mut still = 0;
        for _ in 0..5000 {
            let before = r;
            r.step(1e-3, 0.26e6);
            still = if r == before { still + 1 } else { 0 };
        }
        assert!(still > 1000, "at rest: {still} steps unchanged");
        // Venting is the same orifice the other way.
        assert!(p.rate_pa_s(0.1e6, 0.2e6) < 0.0);
    }

    #[test]
    fn the_dead_band_holds_small_changes_and_offsets_by_direction() {
        let p = PneumaticParams::default();
        let db = p.dead_band_pa;
        let mut r = Regulator::new(p).expect("valid");
        r.settle(0.2e6);
        for _ in 0..2000 {
            r.step(1e-3, 0.2e6 + 0.9 * db);
        }
        assert_eq!(r.bellows_pa(), 0.2e6, "a change inside the band is not followed");
        for _ in 0..2000 {
            r.step(1e-3, 0.25e6);
        }
        let from_below = r.bellows_pa();
        assert!((from_below - (0.25e6 - db)).abs() < 1e-6, "{from_below}");
        for _ in 0..2000 {
            r.step(1e-3, 0.3e6);
        }
        for _ in 0..2000 {
            r.step(1e-3, 0.25e6);
        }
        assert!((r.bellows_pa() - from_below - 2.0 * db).abs() < 1e-6, "from above lands 2·band higher");
    }

    #[test]
    fn saturation_and_bad_commands() {
        let mut r = Regulator::new(PneumaticParams::default()).expect("valid");
        for _ in 0..3000 {
            r.step(1e-3, 5e6);
        }
        assert!((r.bellows_pa() - (0.62e6 - PneumaticParams::default().dead_band_pa)).abs() < 1.0);
        let held = r.bellows_pa();
        r.step(1.0, f64::NAN);
        assert!((r.bellows_pa() - held).abs() < 1e-6, "a NaN command holds the set point");
        assert!(Regulator::new(PneumaticParams { volume_m3: 0.0, ..Default::default() }).is_err());
        assert!(Regulator::new(PneumaticParams { dead_band_pa: -1.0, ..Default::default() }).is_err());
    }
}
