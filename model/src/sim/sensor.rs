//! The sensor as built: coils on the rod's actual curve, with seeded errors
//! the host does not know.
//!
//! Channel c (0…3) is the circuit the paper reads on it: ch0 = bellows 1 and
//! ch1 = bellows 2 on the distal half (arc lengths h/2 + s_k), ch2 = bellows 3
//! and ch3 = bellows 4 on the proximal half (arc lengths s_k). Each coil
//! carries its own radius and position error; each tank its own capacitor
//! tolerance and parasitic capacitance.

use super::rng::SimRng;
use super::rod::Rod;
use crate::error::{Result, positive};
use crate::geometry::JointGeometry;
use crate::inductance::{circuit_inductance, coil_loop, resonant_frequency};

/// Bellows and half of each channel: (bellows 1…4, distal?).
pub const CHANNELS: [(usize, bool); 4] = [(1, true), (2, true), (3, false), (4, false)];

/// The coils on the opposite bellows of each channel's half: the four more
/// that the paper's antagonist-difference regression (Table I, rows 2 and 4)
/// needs (L3a, L4a, L1b, L2b), on a second LDC1614.
pub const OPPOSITE_CHANNELS: [(usize, bool); 4] = [(3, true), (4, true), (1, false), (2, false)];

fn default_channels() -> [(usize, bool); 4] {
    CHANNELS
}

/// Tolerances of the build, each a 1σ (normal) or a half-width (uniform).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct BuildTolerances {
    /// Relative 1σ of each coil's loop radius (how tight the wire sits).
    pub loop_radius_rel: f64,
    /// 1σ of each coil's position along the bellows, metres.
    pub position_m: f64,
    /// Half-width of the tank capacitor's relative tolerance (1 % NP0 parts).
    pub capacitor_rel: f64,
    /// Range of the unknown parasitic capacitance per channel (leads, coil), farads.
    pub parasitic_f: (f64, f64),
}

impl Default for BuildTolerances {
    fn default() -> Self {
        BuildTolerances { loop_radius_rel: 0.01, position_m: 0.3e-3, capacitor_rel: 0.01, parasitic_f: (2e-12, 10e-12) }
    }
}

impl BuildTolerances {
    /// No errors at all: the joint exactly as drawn.
    pub const EXACT: BuildTolerances =
        BuildTolerances { loop_radius_rel: 0.0, position_m: 0.0, capacitor_rel: 0.0, parasitic_f: (0.0, 0.0) };
}

/// How the sensor changes in use, beyond its build (defaults: docs/simulator.md).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SensorParams {
    /// Relative growth of a bellows' minor radius, which is its coils'
    /// radius, per pascal of its gauge pressure.
    pub radius_growth_per_pa: f64,
    /// Coupling between the circuits through the inactive channels.
    pub coupling: super::coupling::CouplingParams,
}

impl Default for SensorParams {
    fn default() -> Self {
        SensorParams { radius_growth_per_pa: 0.002 / 0.1e6, coupling: super::coupling::CouplingParams::default() }
    }
}

impl SensorParams {
    /// Neither growth nor coupling: the coils as built, whatever the pressure.
    pub const RIGID: SensorParams = SensorParams {
        radius_growth_per_pa: 0.0,
        coupling: super::coupling::CouplingParams { enabled: false, ground_resistance_ohm: 10.0 },
    };

    /// Checks every field.
    pub fn validate(&self) -> Result<()> {
        crate::error::finite("radius growth", self.radius_growth_per_pa)?;
        if !(0.0..=1e-6).contains(&self.radius_growth_per_pa) {
            return Err(crate::error::ModelError::OutOfRange {
                what: "radius growth (1/Pa)",
                value: self.radius_growth_per_pa,
                min: 0.0,
                max: 1e-6,
            });
        }
        positive("ground resistance", self.coupling.ground_resistance_ohm)?;
        Ok(())
    }
}

/// The sensor as built.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct AsBuilt {
    /// Arc length of each coil from its half's base, per channel, metres.
    pub positions_m: [Vec<f64>; 4],
    /// Loop radius of each coil, per channel, metres.
    pub radii_m: [Vec<f64>; 4],
    /// Turns of each coil.
    pub turns: Vec<u32>,
    /// Total tank capacitance per channel (capacitor + the chip's 4 pF pin + parasitic), farads.
    pub tank_capacitance_f: [f64; 4],
    /// Wire radius, metres.
    pub wire_radius_m: f64,
    /// Bellows offset b, metres.
    pub bellows_offset_m: f64,
    /// Bellows and half of each channel ([`CHANNELS`] or [`OPPOSITE_CHANNELS`]).
    #[serde(default = "default_channels")]
    pub channels: [(usize, bool); 4],
}

/// The LDC1614's input capacitance per pin (Electrical Characteristics), farads.
pub const PIN_CAPACITANCE_F: f64 = 4e-12;

impl AsBuilt {
    /// The sensor of `geometry` built with errors drawn from `tol` by `rng`.
    pub fn build(geometry: &JointGeometry, tol: &BuildTolerances, rng: &mut SimRng) -> Result<Self> {
        Self::build_on(geometry, tol, rng, CHANNELS)
    }

    /// As [`AsBuilt::build`], the circuits on `channels`.
    pub fn build_on(geometry: &JointGeometry, tol: &BuildTolerances, rng: &mut SimRng, channels: [(usize, bool); 4]) -> Result<Self> {
        geometry.validate()?;
        let layout = &geometry.circuit;
        let mut positions_m: [Vec<f64>; 4] = Default::default();
        let mut radii_m: [Vec<f64>; 4] = Default::default();
        let mut tank = [0.0; 4];
        for c in 0..4 {
            positions_m[c] = layout.arc_positions_m.iter().map(|&s| s + tol.position_m * rng.normal()).collect();
            radii_m[c] =
                layout.arc_positions_m.iter().map(|_| geometry.loop_radius_m * (1.0 + tol.loop_radius_rel * rng.normal())).collect();
            let cap = geometry.tank_capacitance_f * (1.0 + tol.capacitor_rel * (2.0 * rng.uniform() - 1.0));
            tank[c] = cap + PIN_CAPACITANCE_F + rng.uniform_in(tol.parasitic_f.0, tol.parasitic_f.1.max(tol.parasitic_f.0));
        }
        for r in radii_m.iter().flatten() {
            positive("as-built loop radius", *r)?;
        }
        Ok(AsBuilt {
            positions_m,
            radii_m,
            turns: layout.turns.clone(),
            tank_capacitance_f: tank,
            wire_radius_m: geometry.wire_radius_m,
            bellows_offset_m: geometry.bellows_offset_m,
            channels,
        })
    }

    /// Inductance of each channel's circuit on the rod's present shape, henries,
    /// each coil's radius grown by `growth_per_pa` × its bellows' pressure.
    pub fn inductances(&self, rod: &Rod, pressures_pa: [f64; 4], growth_per_pa: f64) -> Result<[f64; 4]> {
        let nodes = rod.node_frames();
        let half = 0.5 * rod.params().length_m;
        let mut out = [0.0; 4];
        for (c, &(bellows, distal)) in self.channels.iter().enumerate() {
            let start = if distal { half } else { 0.0 };
            let grow = 1.0 + growth_per_pa * pressures_pa[bellows - 1].max(0.0);
            let loops = self.positions_m[c]
                .iter()
                .zip(&self.radii_m[c])
                .map(|(&s, &r)| coil_loop(&rod.frame_at(&nodes, start + s), self.bellows_offset_m, bellows, r * grow))
                .collect::<Result<Vec<_>>>()?;
            out[c] = circuit_inductance(&loops, &self.turns, self.wire_radius_m)?;
        }
        Ok(out)
    }

    /// Resonant frequency of each tank for the given inductances and tank
    /// capacitances (the as-built ones at a temperature), hertz.
    pub fn frequencies(&self, inductances_h: [f64; 4], capacitances_f: [f64; 4]) -> Result<[f64; 4]> {
        let mut f = [0.0; 4];
        for c in 0..4 {
            f[c] = resonant_frequency(inductances_h[c], capacitances_f[c])?;
        }
        Ok(f)
    }

    /// Each circuit's wire resistance at 25 °C (DC; the tinsel's skin effect
    /// is not modelled), ohms.
    pub fn wire_resistance_ohm(&self, ohm_per_m: f64) -> [f64; 4] {
        [0, 1, 2, 3].map(|c| {
            self.radii_m[c].iter().zip(&self.turns).map(|(r, &n)| std::f64::consts::TAU * r * f64::from(n)).sum::<f64>() * ohm_per_m
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::inductance::section_inductances;
    use crate::kinematics::Bend;
    use crate::sim::rod::RodParams;

    #[test]
    fn exact_build_on_a_constant_curvature_rod_matches_the_estimator_model() {
        // No gravity and no loads: pressures give uniform curvature, and the
        // plant's all-pairs circuits must equal the model's shortcut.
        let g = JointGeometry::default();
        let p = RodParams { gravity_m_s2: 0.0, ..Default::default() };
        let mut rod = Rod::new(p).expect("valid");
        rod.settle([0.17e6, 0.23e6, 0.25e6, 0.17e6]).expect("settles");
        let (prox, dist) = rod.half_bends().expect("valid");
        assert!((prox.u_rad - dist.u_rad).abs() < 1e-9 && (prox.v_rad - dist.v_rad).abs() < 1e-9, "uniform curvature");
        let built = AsBuilt::build(&g, &BuildTolerances::EXACT, &mut SimRng::new(1)).expect("valid");
        let l = built.inductances(&rod, [0.2e6; 4], 0.0).expect("valid");
        let model_a = section_inductances(&g, Bend { ..dist }).expect("valid");
        let model_b = section_inductances(&g, prox).expect("valid");
        let expect = [model_a[0], model_a[1], model_b[2], model_b[3]];
        for c in 0..4 {
            assert!(((l[c] - expect[c]) / expect[c]).abs() < 1e-9, "channel {c}: {} vs {}", l[c], expect[c]);
        }
    }

    #[test]
    fn tolerances_perturb_within_their_bounds_and_reproducibly() {
        let g = JointGeometry::default();
        let a = AsBuilt::build(&g, &BuildTolerances::default(), &mut SimRng::new(9)).expect("valid");
        let b = AsBuilt::build(&g, &BuildTolerances::default(), &mut SimRng::new(9)).expect("valid");
        assert_eq!(a, b);
        for c in a.tank_capacitance_f {
            assert!(c > 100e-12 * 0.99 + 4e-12 + 2e-12 - 1e-18 && c < 101e-12 + 4e-12 + 10e-12);
        }
        let rod = Rod::new(RodParams::default()).expect("valid");
        let l = a.inductances(&rod, [0.0; 4], 0.0).expect("valid");
        let nominal = section_inductances(&g, Bend::STRAIGHT).expect("valid")[0];
        for x in l {
            let rel = (x - nominal) / nominal;
            assert!(rel.abs() > 1e-6 && rel.abs() < 0.05, "as-built error {rel}");
        }
    }

    #[test]
    fn pressure_grows_the_coils_and_their_inductance_by_the_modelled_amount() {
        // Growing every loop of a circuit by 2 % moves its L a little more than
        // 2 % (Eq. 4 scales with length, and the self terms' log grows too).
        let g = JointGeometry::default();
        let built = AsBuilt::build(&g, &BuildTolerances::EXACT, &mut SimRng::new(1)).expect("valid");
        let rod = Rod::new(RodParams { gravity_m_s2: 0.0, ..Default::default() }).expect("valid");
        let growth = 1e-7; // 1 % per 0.1 MPa: five times the default, to see it
        let l0 = built.inductances(&rod, [0.0; 4], growth).expect("valid");
        let l1 = built.inductances(&rod, [0.2e6, 0.0, 0.0, 0.1e6], growth).expect("valid");
        // Channel 0 is bellows 1 at 0.2 MPa: radius +2 %; channel 3 bellows 4 at 0.1 MPa: +1 %.
        let direct = |scale: f64, c: usize| {
            let mut b = built.clone();
            b.radii_m[c].iter_mut().for_each(|r| *r *= scale);
            b.inductances(&rod, [0.0; 4], 0.0).expect("valid")[c]
        };
        assert!((l1[0] - direct(1.02, 0)).abs() < 1e-12 * l1[0]);
        assert!((l1[3] - direct(1.01, 3)).abs() < 1e-12 * l1[3]);
        assert_eq!(l1[1], l0[1]);
        let rel = l1[0] / l0[0] - 1.0;
        // (Measured: 3.5 %: the mutual terms grow faster, the coils' spacing being fixed.)
        assert!(rel > 0.02 && rel < 0.05, "2 % of radius moves L by {rel}");
    }
}
