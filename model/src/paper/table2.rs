//! Table II: estimating a pure lateral displacement with 1, 2 or 3 circuits.
//!
//! Modelling choices (also in docs/model.md):
//! - The cable follows the guided cantilever of Eq. 13 with d = 2 cm; coils on
//!   bellows 1 sit in its normal planes at arc lengths k·h/26, k = 1…25.
//! - Circuits: 1 → coils 1–25; 2 → 1–12 and 14–25; 3 → 1–8, 9–17, 18–25, each
//!   with turns 1, 2, …, 2, 1. Each circuit measures one section whose ends lie
//!   midway between adjacent circuits (for 2: at coil 13 = h/2; for 3: at 8.5
//!   and 17.5 pitches), the first starting at the base and the last ending at
//!   the tip.
//! - Each circuit's calibration is a single-variable 4th-order polynomial
//!   v = f(L1) fitted on the Table I grid, where a section of length hs bends
//!   by the grid's whole-joint bend times hs/h (constant curvature overall).
//! - The estimate composes the sections, each bent by (0, v_i): d is the tip's
//!   x, l its z, θ its rotation about +y; errors are estimate minus truth.

use nalgebra::Vector3;
use serde::Serialize;

use super::model_grid;
use crate::cantilever::GuidedCantilever;
use crate::error::Result;
use crate::fit::{Polynomial, fit};
use crate::geometry::{CircuitLayout, JointGeometry};
use crate::inductance::{circuit_inductance, section_circuit_inductance};
use crate::kinematics::{Bend, Frame, section_frame};

/// Lateral displacement of the Table II experiment, metres.
pub const LATERAL_D_M: f64 = 0.02;

/// One row of Table II.
#[derive(Debug, Clone, Serialize)]
pub struct Table2Row {
    /// Number of circuits along the bellows.
    pub circuits: usize,
    /// Error in the tip displacement d, mm.
    pub d_err_mm: f64,
    /// Error in the end-to-end height l, mm.
    pub l_err_mm: f64,
    /// Error in the tip rotation about +y, degrees.
    pub theta_err_deg: f64,
    /// The paper's d error, mm.
    pub paper_d_err_mm: f64,
    /// The paper's l error, mm.
    pub paper_l_err_mm: f64,
    /// The paper's θ error, degrees.
    pub paper_theta_err_deg: f64,
}

/// Table II rows for 1, 2 and 3 circuits.
#[derive(Debug, Clone, Serialize)]
pub struct Table2 {
    /// Rows in order of circuit count.
    pub rows: Vec<Table2Row>,
}

/// The coil index ranges (1-based, inclusive) of each circuit for a circuit count.
pub fn circuit_ranges(circuits: usize) -> Option<Vec<(usize, usize)>> {
    match circuits {
        1 => Some(vec![(1, 25)]),
        2 => Some(vec![(1, 12), (14, 25)]),
        3 => Some(vec![(1, 8), (9, 17), (18, 25)]),
        _ => None,
    }
}

/// One section of the split joint: where it starts, how long it is, and its circuit.
struct Section {
    start_m: f64,
    length_m: f64,
    coils: (usize, usize),
}

fn sections(ranges: &[(usize, usize)], pitch_m: f64, h_m: f64) -> Vec<Section> {
    let mut out = Vec::with_capacity(ranges.len());
    for (i, &(first, last)) in ranges.iter().enumerate() {
        let start = if i == 0 { 0.0 } else { 0.5 * (ranges[i - 1].1 + first) as f64 * pitch_m };
        let end = if i + 1 == ranges.len() { h_m } else { 0.5 * (last + ranges[i + 1].0) as f64 * pitch_m };
        out.push(Section { start_m: start, length_m: end - start, coils: (first, last) });
    }
    out
}

fn turns(n: usize) -> Vec<u32> {
    CircuitLayout::evenly_spaced(n, 1.0).turns
}

/// Fits v = f(L1) for one section's circuit on the Table I grid.
fn calibrate(geometry: &JointGeometry, section: &Section, pitch_m: f64) -> Result<Polynomial> {
    let (first, last) = section.coils;
    let layout = CircuitLayout {
        arc_positions_m: (first..=last).map(|k| k as f64 * pitch_m - section.start_m).collect(),
        turns: turns(last - first + 1),
    };
    let share = section.length_m / geometry.cable_length_m;
    let mut l = Vec::new();
    let mut v = Vec::new();
    for whole in model_grid() {
        let bend = whole.scaled(share);
        l.push(section_circuit_inductance(geometry, &layout, bend, section.length_m, 1)?);
        v.push(bend.v_rad);
    }
    Ok(fit(&[&l], &v, 4)?.polynomial)
}

/// Computes Table II for `geometry` (coils at k·h/convolutions on bellows 1).
pub fn table2(geometry: &JointGeometry) -> Result<Table2> {
    geometry.validate()?;
    let h = geometry.cable_length_m;
    let pitch = geometry.pitch_m();
    let cable = GuidedCantilever::new(LATERAL_D_M, h)?;
    let paper = [(-21.01, 1.22, 0.59), (-4.88, 0.46, -0.31), (-2.16, 0.22, -0.42)];
    let mut rows = Vec::with_capacity(3);
    for (circuits, (pd, pl, pt)) in (1..=3).zip(paper) {
        let ranges = circuit_ranges(circuits).expect("1 to 3 circuits are defined");
        let mut tip = Frame::identity();
        for section in sections(&ranges, pitch, h) {
            let poly = calibrate(geometry, &section, pitch)?;
            let (first, last) = section.coils;
            let loops = (first..=last)
                .map(|k| cable.coil(k as f64 * pitch, geometry.bellows_offset_m, 1, geometry.loop_radius_m))
                .collect::<Result<Vec<_>>>()?;
            let l = circuit_inductance(&loops, &turns(last - first + 1), geometry.wire_radius_m)?;
            let v = poly.eval(&[l])?;
            tip *= section_frame(Bend { u_rad: 0.0, v_rad: v }, section.length_m);
        }
        let p = tip.translation.vector;
        let axis = tip.rotation * Vector3::z();
        let theta = axis.x.atan2(axis.z);
        rows.push(Table2Row {
            circuits,
            d_err_mm: (p.x - LATERAL_D_M) * 1e3,
            l_err_mm: (p.z - cable.l_m) * 1e3,
            theta_err_deg: theta.to_degrees(),
            paper_d_err_mm: pd,
            paper_l_err_mm: pl,
            paper_theta_err_deg: pt,
        });
    }
    Ok(Table2 { rows })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sections_split_midway_between_circuits() {
        let p = 1.0;
        let s = sections(&circuit_ranges(3).expect("defined"), p, 26.0);
        let bounds: Vec<(f64, f64)> = s.iter().map(|x| (x.start_m, x.length_m)).collect();
        assert_eq!(bounds, vec![(0.0, 8.5), (8.5, 9.0), (17.5, 8.5)]);
        let s = sections(&circuit_ranges(2).expect("defined"), p, 26.0);
        assert_eq!(s[1].start_m, 13.0);
    }

    #[test]
    fn more_circuits_see_more_of_the_displacement() {
        let t = table2(&JointGeometry::default()).expect("default geometry is valid");
        for r in &t.rows {
            eprintln!(
                "{} circuits: d {:.3} mm, l {:.3} mm, theta {:.3} deg (paper {} {} {})",
                r.circuits, r.d_err_mm, r.l_err_mm, r.theta_err_deg, r.paper_d_err_mm, r.paper_l_err_mm, r.paper_theta_err_deg
            );
        }
        let d: Vec<f64> = t.rows.iter().map(|r| r.d_err_mm.abs()).collect();
        // One constant-curvature section cannot see a level S-shape at all.
        assert!(d[0] > 15.0, "{d:?}");
        assert!(d[1] < d[0] / 2.0 && d[2] < d[1], "{d:?}");
        let l: Vec<f64> = t.rows.iter().map(|r| r.l_err_mm.abs()).collect();
        assert!(l[1] < l[0] && l[2] < l[1], "{l:?}");
    }
}
