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
}

/// The LDC1614's input capacitance per pin (Electrical Characteristics), farads.
pub const PIN_CAPACITANCE_F: f64 = 4e-12;

impl AsBuilt {
    /// The sensor of `geometry` built with errors drawn from `tol` by `rng`.
    pub fn build(geometry: &JointGeometry, tol: &BuildTolerances, rng: &mut SimRng) -> Result<Self> {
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
        })
    }

    /// Inductance of each channel's circuit on the rod's present shape, henries.
    pub fn inductances(&self, rod: &Rod) -> Result<[f64; 4]> {
        let nodes = rod.node_frames();
        let half = 0.5 * rod.params().length_m;
        let mut out = [0.0; 4];
        for (c, &(bellows, distal)) in CHANNELS.iter().enumerate() {
            let start = if distal { half } else { 0.0 };
            let loops = self.positions_m[c]
                .iter()
                .zip(&self.radii_m[c])
                .map(|(&s, &r)| coil_loop(&rod.frame_at(&nodes, start + s), self.bellows_offset_m, bellows, r))
                .collect::<Result<Vec<_>>>()?;
            out[c] = circuit_inductance(&loops, &self.turns, self.wire_radius_m)?;
        }
        Ok(out)
    }

    /// Resonant frequency of each tank for the given inductances, hertz.
    pub fn frequencies(&self, inductances_h: [f64; 4]) -> Result<[f64; 4]> {
        let mut f = [0.0; 4];
        for c in 0..4 {
            f[c] = resonant_frequency(inductances_h[c], self.tank_capacitance_f[c])?;
        }
        Ok(f)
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
        let l = built.inductances(&rod).expect("valid");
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
        let l = a.inductances(&rod).expect("valid");
        let nominal = section_inductances(&g, Bend::STRAIGHT).expect("valid")[0];
        for x in l {
            let rel = (x - nominal) / nominal;
            assert!(rel.abs() > 1e-6 && rel.abs() < 0.05, "as-built error {rel}");
        }
    }
}
