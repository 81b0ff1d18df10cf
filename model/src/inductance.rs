//! Inductance of the sensing circuits (Section III-B, Eq. 4–7) and the LC tank
//! the LDC1614 reads them through.
//!
//! A circuit is n circular coils in series on the minor diameters of one
//! bellows; its inductance is the sum of the inductance matrix (Eq. 4): the
//! self terms of Eq. 5 plus N_i N_j M_ij between coils, M from [`mutual`].

pub mod elliptic;
pub mod mutual;

use nalgebra::{Point3, Vector3};

use crate::error::{ModelError, Result, positive};
use crate::geometry::{CircuitLayout, JointGeometry};
use crate::kinematics::{Bend, Frame, frame_along, section_frame};
pub use mutual::{Loop, MU0, mutual_coaxial_maxwell, mutual_fast, mutual_neumann};

/// Self-inductance of a coil of `turns` turns, loop radius r and wire radius a
/// (Eq. 5): L' ≈ μ0 N² r (ln(8r/a) − 2), henries.
pub fn self_inductance(turns: u32, loop_radius_m: f64, wire_radius_m: f64) -> Result<f64> {
    positive("loop radius", loop_radius_m)?;
    positive("wire radius", wire_radius_m)?;
    let log = (8.0 * loop_radius_m / wire_radius_m).ln() - 2.0;
    if log <= 0.0 {
        return Err(ModelError::Geometry(format!("wire radius {wire_radius_m} m is too thick for loop radius {loop_radius_m} m")));
    }
    let n = f64::from(turns);
    Ok(MU0 * n * n * loop_radius_m * log)
}

/// Direction of bellows k (1…4: +x, +y, −x, −y) in a section's local frame.
pub fn bellows_direction(bellows: usize) -> Result<Vector3<f64>> {
    match bellows {
        1 => Ok(Vector3::x()),
        2 => Ok(Vector3::y()),
        3 => Ok(-Vector3::x()),
        4 => Ok(-Vector3::y()),
        _ => Err(ModelError::Geometry(format!("there is no bellows {bellows} (bellows are 1 to 4)"))),
    }
}

/// The loop of one coil on bellows `bellows` whose cross-section frame is `frame`
/// (the coil lies in the frame's xy-plane, offset b towards its bellows).
pub fn coil_loop(frame: &Frame, bellows_offset_m: f64, bellows: usize, radius_m: f64) -> Result<Loop> {
    let dir = bellows_direction(bellows)?;
    let centre = frame * Point3::from(bellows_offset_m * dir);
    let normal = frame.rotation * Vector3::z();
    Ok(Loop { centre_m: centre.coords, normal, radius_m })
}

/// Inductance of a circuit of arbitrary loops (Eq. 4): Σ L'(N_i) + Σ_{i≠j} N_i N_j M_ij,
/// each M refined to [`mutual::SECTION_REL_TOL`] (errors near 1e-14).
pub fn circuit_inductance(loops: &[Loop], turns: &[u32], wire_radius_m: f64) -> Result<f64> {
    if loops.len() != turns.len() {
        return Err(ModelError::Dimension(format!("{} loops but {} turn counts", loops.len(), turns.len())));
    }
    let mut total = 0.0;
    for (i, (li, &ni)) in loops.iter().zip(turns).enumerate() {
        total += self_inductance(ni, li.radius_m, wire_radius_m)?;
        for (lj, &nj) in loops.iter().zip(turns).skip(i + 1) {
            // M is symmetric: each unordered pair counts twice in Σ_{i≠j}.
            total += 2.0 * f64::from(ni) * f64::from(nj) * mutual::mutual_fast_with(li, lj, None, mutual::SECTION_REL_TOL)?.0;
        }
    }
    Ok(total)
}

/// Inductance of the circuit on bellows `bellows` of a constant-curvature
/// section of length `hs_m` bent by `bend`.
///
/// Exact shortcut: with constant curvature the frame at s_j is the frame at s_i
/// followed by g(ω·Δs/hs, Δs), and every coil sits at the same offset in its
/// own frame, so M_ij depends only on Δs = s_j − s_i. Each distinct Δs is
/// integrated once (11 integrals instead of 66 for the default 12 coils).
pub fn section_circuit_inductance(geometry: &JointGeometry, layout: &CircuitLayout, bend: Bend, hs_m: f64, bellows: usize) -> Result<f64> {
    bend.check()?;
    positive("section length", hs_m)?;
    let b = geometry.bellows_offset_m;
    let r = geometry.loop_radius_m;
    let s = &layout.arc_positions_m;
    let base = coil_loop(&Frame::identity(), b, bellows, r)?;
    // The plane normal to the bending axis through both centres mirrors every
    // pair onto itself; straight, any plane containing the axis and the bellows does.
    let theta = bend.theta_rad();
    let mirror = if theta > 0.0 {
        Vector3::new(bend.u_rad / theta, bend.v_rad / theta, 0.0)
    } else {
        Vector3::z().cross(&bellows_direction(bellows)?)
    };
    // (Δs, M) pairs already integrated; a few dozen at most, so a linear scan wins.
    let mut memo: Vec<(f64, f64)> = Vec::with_capacity(s.len());
    let mut total = 0.0;
    for (i, (&si, &ni)) in s.iter().zip(&layout.turns).enumerate() {
        total += self_inductance(ni, r, geometry.wire_radius_m)?;
        for (&sj, &nj) in s.iter().zip(&layout.turns).skip(i + 1) {
            let ds = sj - si;
            let m = match memo.iter().find(|(d, _)| (d - ds).abs() <= 1e-12 * ds.abs().max(1e-9)) {
                Some(&(_, m)) => m,
                None => {
                    let other = coil_loop(&section_frame(bend.scaled(ds / hs_m), ds), b, bellows, r)?;
                    let (m, _) = mutual::mutual_fast_with(&base, &other, Some(mirror), mutual::SECTION_REL_TOL)?;
                    memo.push((ds, m));
                    m
                }
            };
            total += 2.0 * f64::from(ni) * f64::from(nj) * m;
        }
    }
    Ok(total)
}

/// The four circuits' inductances [L1, L2, L3, L4] of one half of the joint,
/// bent by `bend`, with the geometry's circuit layout, henries.
pub fn section_inductances(geometry: &JointGeometry, bend: Bend) -> Result<[f64; 4]> {
    section_inductances_with(geometry, &geometry.circuit, bend, geometry.half_length_m())
}

/// As [`section_inductances`] for any layout and section length.
pub fn section_inductances_with(geometry: &JointGeometry, layout: &CircuitLayout, bend: Bend, hs_m: f64) -> Result<[f64; 4]> {
    layout.validate(hs_m)?;
    let mut out = [0.0; 4];
    for (k, slot) in out.iter_mut().enumerate() {
        *slot = section_circuit_inductance(geometry, layout, bend, hs_m, k + 1)?;
    }
    Ok(out)
}

/// The loops of a circuit on bellows `bellows` placed explicitly along the
/// section (no shortcut), for checks and for non-constant-curvature shapes.
pub fn section_circuit_loops(geometry: &JointGeometry, layout: &CircuitLayout, bend: Bend, hs_m: f64, bellows: usize) -> Result<Vec<Loop>> {
    layout
        .arc_positions_m
        .iter()
        .map(|&s| coil_loop(&frame_along(bend, hs_m, s), geometry.bellows_offset_m, bellows, geometry.loop_radius_m))
        .collect()
}

/// Resonant frequency of an LC tank (DS-A §8.1.2 eq. 1): f = 1/(2π√(LC)), hertz.
pub fn resonant_frequency(inductance_h: f64, capacitance_f: f64) -> Result<f64> {
    positive("inductance", inductance_h)?;
    positive("capacitance", capacitance_f)?;
    Ok(1.0 / (std::f64::consts::TAU * (inductance_h * capacitance_f).sqrt()))
}

/// Inductance of an LC tank resonating at `frequency_hz`: L = 1/((2πf)² C), henries.
pub fn inductance_from_frequency(frequency_hz: f64, capacitance_f: f64) -> Result<f64> {
    positive("frequency", frequency_hz)?;
    positive("capacitance", capacitance_f)?;
    let w = std::f64::consts::TAU * frequency_hz;
    Ok(1.0 / (w * w * capacitance_f))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn self_inductance_by_hand() {
        // μ0·4·0.0245·(ln(8·0.0245/0.00057) − 2) = 4.72926e-7 H for a 2-turn coil.
        let l = self_inductance(2, 0.0245, 0.000_57).expect("valid");
        let by_hand = 4.0e-7 * std::f64::consts::PI * 4.0 * 0.0245 * ((8.0f64 * 0.0245 / 0.000_57).ln() - 2.0);
        assert!((l - by_hand).abs() < 1e-20);
        assert!((l - 4.729_26e-7).abs() < 1e-12, "{l}");
        assert!(self_inductance(1, 0.001, 0.002).is_err(), "8r/a below e² must be refused");
    }

    #[test]
    fn shortcut_equals_all_pairs() {
        let g = JointGeometry::default();
        let bend = Bend { u_rad: 0.31, v_rad: -0.52 };
        let hs = g.half_length_m();
        for k in 1..=4 {
            let fast = section_circuit_inductance(&g, &g.circuit, bend, hs, k).expect("valid");
            let loops = section_circuit_loops(&g, &g.circuit, bend, hs, k).expect("valid");
            let all = circuit_inductance(&loops, &g.circuit.turns, g.wire_radius_m).expect("valid");
            assert!(((fast - all) / all).abs() < 1e-12, "bellows {k}: {fast} vs {all}");
        }
    }

    /// The production section evaluation (mirror-halved, refinement stopped at
    /// SECTION_REL_TOL) against circuits assembled from converged Neumann
    /// integrals (Eq. 7) for every pair: ≤ 1e-9 relative up to a 45° half bend.
    #[test]
    fn section_matches_converged_neumann_to_1e9() {
        let g = JointGeometry::default();
        let hs = g.half_length_m();
        for bend in
            [Bend::from_theta_phi(std::f64::consts::FRAC_PI_4, 0.3), Bend::from_theta_phi(0.5, 2.2), Bend::from_theta_phi(1e-3, -1.0)]
        {
            let fast = section_inductances(&g, bend).expect("valid");
            for k in 1..=4 {
                let loops = section_circuit_loops(&g, &g.circuit, bend, hs, k).expect("valid");
                let mut l = 0.0;
                for (i, li) in loops.iter().enumerate() {
                    l += self_inductance(g.circuit.turns[i], li.radius_m, g.wire_radius_m).expect("valid");
                    for (j, lj) in loops.iter().enumerate().skip(i + 1) {
                        let (m, _) = mutual_neumann(li, lj, mutual::NeumannOptions::default()).expect("converges");
                        l += 2.0 * f64::from(g.circuit.turns[i] * g.circuit.turns[j]) * m;
                    }
                }
                let rel = ((fast[k - 1] - l) / l).abs();
                assert!(rel <= 1e-9, "bend {bend:?} bellows {k}: {} vs Neumann {l} ({rel:e})", fast[k - 1]);
            }
        }
    }

    #[test]
    fn straight_section_is_symmetric_and_in_the_expected_range() {
        let g = JointGeometry::default();
        let l = section_inductances(&g, Bend::STRAIGHT).expect("valid");
        for k in 1..4 {
            assert!(((l[k] - l[0]) / l[0]).abs() < 1e-12);
        }
        // 5–20 µH is the range the LDC1614 set-up was planned for (device-facts §2).
        assert!(l[0] > 5e-6 && l[0] < 20e-6, "{}", l[0]);
    }

    #[test]
    fn bending_towards_a_bellows_raises_its_inductance() {
        // v > 0 shortens bellows 1 (coils closer: more mutual) and lengthens bellows 3.
        let g = JointGeometry::default();
        let s = section_inductances(&g, Bend::STRAIGHT).expect("valid");
        let b = section_inductances(&g, Bend { u_rad: 0.0, v_rad: 0.3 }).expect("valid");
        assert!(b[0] > s[0] && b[2] < s[2]);
        // Bellows 2 and 4 see a pure v bend symmetrically.
        assert!(((b[1] - b[3]) / b[1]).abs() < 1e-12);
    }

    #[test]
    fn lc_round_trip() {
        let f = resonant_frequency(18.147e-6, 100e-12).expect("valid");
        assert!((f - 3.7361e6).abs() < 1e2, "{f}");
        let l = inductance_from_frequency(f, 100e-12).expect("valid");
        assert!(((l - 18.147e-6) / 18.147e-6).abs() < 1e-14);
        assert!(resonant_frequency(-1.0, 1e-10).is_err());
    }
}
