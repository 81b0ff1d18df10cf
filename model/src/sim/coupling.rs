//! Cross-coupling between the four sensing circuits.
//!
//! The LDC1614 drives one channel at a time; in autoscan the inactive
//! channels are tied to ground through about 10 Ω (DS-A §8.1.3, §8.1.5.1;
//! device-facts.md §2). An inactive circuit j is then a closed loop of its
//! inductance L_j and a resistance R_j (both pins' 10 Ω plus the coil's own
//! wire), and the driven circuit i sees it as a transformer's shorted
//! secondary. Its inductance drops by the reflected amount
//!
//! ΔL_i = −Σ_j ω_i² M_ij² L_j / (R_j² + ω_i² L_j²),
//!
//! ω_i the driven tank's angular frequency and M_ij the circuits' mutual
//! inductance: Σ over both circuits' coils of N_k N_l M(loop_k, loop_l)
//! (Eq. 4 across circuits). Since ω L_j ≈ 340 Ω ≫ R_j, this is nearly
//! −k²·L_i with k² = M_ij²/(L_i L_j).
//!
//! 144 loop pairs per pair of circuits are too many to integrate at every
//! reading (over a millisecond for the six pairs), so the mutual inductances
//! are tabulated once per geometry, on the coils as drawn:
//! - the two pairs on one half (bellows 1–2 distal, 3–4 proximal) against
//!   that half's bend, read as one constant-curvature section;
//! - the four pairs across the halves against the whole joint's bend, its
//!   halves bent alike.
//!
//! Both are bilinear on a grid fine enough that interpolation is far below
//! the effect (a test bounds it), and neither sees the as-built coil errors
//! or the pressure's growth of the coils, which change a term of 6e-4 of L
//! by about a percent of itself.

use std::sync::{Arc, Mutex, OnceLock};

use super::sensor::CHANNELS;
use crate::error::{ModelError, Result};
use crate::geometry::JointGeometry;
use crate::inductance::{Loop, coil_loop, mutual};
use crate::kinematics::{Bend, Frame, frame_along, section_frame};

/// How the inactive channels load the driven one (defaults: docs/simulator.md).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct CouplingParams {
    /// Whether the circuits couple at all.
    pub enabled: bool,
    /// Resistance from each pin of an inactive channel to ground, ohms
    /// (DS-A §8.1.3: "about 10 Ω"); the loop has two.
    pub ground_resistance_ohm: f64,
}

impl Default for CouplingParams {
    fn default() -> Self {
        CouplingParams { enabled: true, ground_resistance_ohm: 10.0 }
    }
}

/// Relative tolerance of each tabulated loop-pair integral: the terms enter
/// squared into a correction of about 6e-4 of L, so 1e-5 leaves errors near 1e-8 of L.
const TABLE_REL_TOL: f64 = 1e-5;

/// A bilinear table of a function of a bend (u, v) on a square grid.
#[derive(Debug, Clone)]
struct Grid {
    half_range_rad: f64,
    n: usize,
    values: Vec<f64>,
}

impl Grid {
    fn build(half_range_rad: f64, n: usize, f: impl Fn(Bend) -> Result<f64>) -> Result<Self> {
        let step = 2.0 * half_range_rad / (n - 1) as f64;
        let at = |i: usize| -half_range_rad + step * i as f64;
        let rows = (0..n)
            .map(|i| (0..n).map(|j| f(Bend { u_rad: at(i), v_rad: at(j) })).collect::<Result<Vec<f64>>>())
            .collect::<Result<Vec<_>>>()?;
        Ok(Grid { half_range_rad, n, values: rows.concat() })
    }

    /// Bilinear interpolation, clamped to the grid (a joint past it is at its end stop).
    fn eval(&self, bend: Bend) -> f64 {
        let step = 2.0 * self.half_range_rad / (self.n - 1) as f64;
        let locate = |x: f64| {
            let t = ((x + self.half_range_rad) / step).clamp(0.0, (self.n - 1) as f64);
            let i = (t.floor() as usize).min(self.n - 2);
            (i, t - i as f64)
        };
        let (i, a) = locate(bend.u_rad);
        let (j, b) = locate(bend.v_rad);
        let v = |i: usize, j: usize| self.values[i * self.n + j];
        (1.0 - a) * ((1.0 - b) * v(i, j) + b * v(i, j + 1)) + a * ((1.0 - b) * v(i + 1, j) + b * v(i + 1, j + 1))
    }
}

/// The tabulated mutual inductances between the four circuits of one geometry.
#[derive(Debug)]
pub struct CouplingTables {
    /// M between bellows 1 and 2 on a half bent by (u, v), distal numbering.
    same_half: Grid,
    /// M across the halves for channel pairs (0, 2), (0, 3), (1, 2), (1, 3),
    /// against the whole joint's bend.
    across: [Grid; 4],
}

/// The channel pairs across the halves, in [`CouplingTables::across`]'s order.
const ACROSS: [(usize, usize); 4] = [(0, 2), (0, 3), (1, 2), (1, 3)];

/// The loops of channel `c`'s circuit on a joint whose halves are
/// constant-curvature sections bent by `proximal` and `distal`, as drawn.
pub fn drawn_loops(geometry: &JointGeometry, proximal: Bend, distal: Bend, c: usize) -> Result<Vec<Loop>> {
    let (bellows, is_distal) = *CHANNELS.get(c).ok_or_else(|| ModelError::Geometry(format!("no channel {c}")))?;
    let hs = geometry.half_length_m();
    let start = if is_distal { section_frame(proximal, hs) } else { Frame::identity() };
    let bend = if is_distal { distal } else { proximal };
    geometry
        .circuit
        .arc_positions_m
        .iter()
        .map(|&s| coil_loop(&(start * frame_along(bend, hs, s)), geometry.bellows_offset_m, bellows, geometry.loop_radius_m))
        .collect()
}

/// Mutual inductance of two circuits (every coil of one with every coil of the other), henries.
pub fn circuit_mutual(a: &[Loop], b: &[Loop], turns: &[u32], rel_tol: f64) -> Result<f64> {
    let mut m = 0.0;
    for (la, &na) in a.iter().zip(turns) {
        for (lb, &nb) in b.iter().zip(turns) {
            m += f64::from(na) * f64::from(nb) * mutual::mutual_fast_with(la, lb, None, rel_tol)?.0;
        }
    }
    Ok(m)
}

impl CouplingTables {
    /// Integrates the tables for `geometry` (about a second of one core).
    pub fn build(geometry: &JointGeometry) -> Result<Self> {
        let turns = &geometry.circuit.turns;
        let pair = |p: Bend, d: Bend, i: usize, j: usize| {
            circuit_mutual(&drawn_loops(geometry, p, d, i)?, &drawn_loops(geometry, p, d, j)?, turns, TABLE_REL_TOL)
        };
        // A half reaches ±69°, the whole joint ±103°: past its ±90° end stop
        // with room for a loaded half that bends more than the other.
        let same = |b: Bend| pair(Bend::STRAIGHT, b, 0, 1);
        let (same_half, across) = std::thread::scope(|sc| {
            let same_half = sc.spawn(|| Grid::build(1.2, 25, same));
            let across = ACROSS.map(|(i, j)| Grid::build(1.8, 19, move |w: Bend| pair(w.scaled(0.5), w.scaled(0.5), i, j)));
            let same_half = same_half.join().unwrap_or_else(|_| Err(ModelError::Dimension("the coupling table panicked".into())));
            (same_half, across)
        });
        let [a, b, c, d] = across;
        Ok(CouplingTables { same_half: same_half?, across: [a?, b?, c?, d?] })
    }

    /// The tables for `geometry`, integrated on first use and shared by
    /// every joint of that geometry in the process.
    pub fn shared(geometry: &JointGeometry) -> Result<Arc<CouplingTables>> {
        type Cache = Mutex<Vec<(JointGeometry, Arc<CouplingTables>)>>;
        static CACHE: OnceLock<Cache> = OnceLock::new();
        let cache = CACHE.get_or_init(|| Mutex::new(Vec::new()));
        // A poisoned cache (a panic while building) is rebuilt, not trusted.
        let mut guard = cache.lock().unwrap_or_else(|e| {
            let mut g = e.into_inner();
            g.clear();
            g
        });
        if let Some((_, t)) = guard.iter().find(|(g, _)| g == geometry) {
            return Ok(Arc::clone(t));
        }
        let t = Arc::new(CouplingTables::build(geometry)?);
        guard.push((geometry.clone(), Arc::clone(&t)));
        Ok(t)
    }

    /// The symmetric matrix of mutual inductances between channels (zero
    /// diagonal) for halves bent by `proximal` and `distal`, henries.
    pub fn mutuals(&self, proximal: Bend, distal: Bend) -> [[f64; 4]; 4] {
        let mut m = [[0.0; 4]; 4];
        // Bellows 3–4 on the proximal half are bellows 1–2 turned by 180°
        // about the axis, which turns the bend (u, v) into (−u, −v).
        let pairs = [(0, 1, self.same_half.eval(distal)), (2, 3, self.same_half.eval(proximal.scaled(-1.0)))];
        let whole = Bend { u_rad: proximal.u_rad + distal.u_rad, v_rad: proximal.v_rad + distal.v_rad };
        for (&(i, j), grid) in ACROSS.iter().zip(&self.across) {
            let x = grid.eval(whole);
            m[i][j] = x;
            m[j][i] = x;
        }
        for (i, j, x) in pairs {
            m[i][j] = x;
            m[j][i] = x;
        }
        m
    }
}

/// The driven circuits' inductances with every other circuit a shorted
/// secondary: L_i − Σ_j ω_i² M_ij² L_j / (R_j² + ω_i² L_j²), ω_i = 2π·`f_hz[i]`.
pub fn reflected(l_h: [f64; 4], f_hz: [f64; 4], m_h: &[[f64; 4]; 4], loop_ohm: [f64; 4]) -> [f64; 4] {
    let mut out = l_h;
    for i in 0..4 {
        let w2 = (std::f64::consts::TAU * f_hz[i]).powi(2);
        for j in (0..4).filter(|&j| j != i) {
            out[i] -= w2 * m_h[i][j].powi(2) * l_h[j] / (loop_ohm[j].powi(2) + w2 * l_h[j].powi(2));
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::inductance::section_inductances;

    #[test]
    fn the_tables_match_a_direct_integration_and_the_mirror_symmetry() {
        let g = JointGeometry::default();
        let t = CouplingTables::shared(&g).expect("valid");
        let turns = &g.circuit.turns;
        for (p, d) in [
            (Bend::STRAIGHT, Bend::STRAIGHT),
            (Bend { u_rad: 0.13, v_rad: -0.31 }, Bend { u_rad: 0.21, v_rad: -0.4 }),
            (Bend { u_rad: -0.5, v_rad: 0.05 }, Bend { u_rad: -0.45, v_rad: 0.1 }),
        ] {
            let m = t.mutuals(p, d);
            for (i, j) in [(0, 1), (2, 3), (0, 2), (0, 3), (1, 2), (1, 3)] {
                let direct =
                    circuit_mutual(&drawn_loops(&g, p, d, i).expect("valid"), &drawn_loops(&g, p, d, j).expect("valid"), turns, 1e-7)
                        .expect("valid");
                let rel = (m[i][j] - direct) / direct;
                // The cross-half tables assume equal halves; these differ by up
                // to 0.1 rad, which costs up to 10 % of terms of k² ≤ 5e-5:
                // under 1e-5 of L, a tenth of the conversion noise.
                let bound = if (i, j) == (0, 1) || (i, j) == (2, 3) { 2e-3 } else { 0.1 };
                assert!(rel.abs() < bound, "{p:?} {d:?} pair {i}{j}: table {} direct {direct} ({rel:e})", m[i][j]);
            }
        }
        // Adjacent bellows on one half: k² near 6e-4, the largest term.
        let l = section_inductances(&g, Bend::STRAIGHT).expect("valid");
        let m = t.mutuals(Bend::STRAIGHT, Bend::STRAIGHT);
        let k2 = m[0][1].powi(2) / (l[0] * l[1]);
        assert!((5e-4..7e-4).contains(&k2), "{k2}");
        assert!(m[0][2].abs() < m[0][3].abs() && m[0][3].abs() < m[0][1].abs());
    }

    #[test]
    fn the_reflected_inductance_is_the_transformer_formula() {
        let l = [12e-6, 11e-6, 12.5e-6, 11.5e-6];
        let f = [4.5e6, 4.7e6, 4.4e6, 4.6e6];
        let mut m = [[0.0; 4]; 4];
        m[0][1] = -3e-7;
        m[1][0] = -3e-7;
        let r = [21.0; 4];
        let out = reflected(l, f, &m, r);
        let w2 = (std::f64::consts::TAU * 4.5e6f64).powi(2);
        let expect0 = l[0] - w2 * 9e-14 * l[1] / (21.0f64.powi(2) + w2 * l[1] * l[1]);
        assert_eq!(out[0], expect0);
        // Close to −k²·L when ωL ≫ R.
        let k2 = 9e-14 / (l[0] * l[1]);
        assert!(((l[0] - out[0]) / l[0] - k2).abs() < 0.01 * k2);
        assert_eq!(out[2], l[2]);
        assert_eq!(out[3], l[3]);
    }
}
