//! Sensor design figures (Section III-C): what a lab sizing its own coils needs.
//!
//! For the circuit on bellows 1 of one half: its inductance L and LC frequency
//! f at a pose, the sensitivities dL/dθ and df/dθ to a bend of that half
//! towards bellows 1 (θ = v), and the quality factor Q = 2π f L / R of Eq. 8.

use serde::Serialize;

use crate::error::{Result, positive};
use crate::geometry::JointGeometry;
use crate::inductance::{resonant_frequency, section_circuit_inductance};
use crate::kinematics::Bend;

/// The design figures of one circuit.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Design {
    /// Circuit inductance, henries.
    pub inductance_h: f64,
    /// LC resonance with the tank capacitance, hertz.
    pub frequency_hz: f64,
    /// dL/dv of the half, henries per radian.
    pub dl_dtheta_h_per_rad: f64,
    /// df/dv of the half, hertz per radian.
    pub df_dtheta_hz_per_rad: f64,
    /// Q = 2π f L / R at the excitation frequency (Eq. 8).
    pub q_factor: f64,
    /// Circuit resistance R, ohms.
    pub resistance_ohm: f64,
    /// Wire length, metres.
    pub wire_length_m: f64,
}

/// Step of the central difference for the sensitivities, radians. The
/// fourth-order stencil's truncation error (~h⁴ L⁽⁵⁾) and the integrals'
/// 1e-13 noise amplified by 1/h both stay below 1e-8 relative here.
const STEP_RAD: f64 = 1e-3;

/// Design figures of the bellows-1 circuit of one half of `geometry` at the
/// half-bend `v_rad`, with Q taken at `excitation_hz` (the LC resonance if `None`).
pub fn design(geometry: &JointGeometry, v_rad: f64, excitation_hz: Option<f64>) -> Result<Design> {
    geometry.validate()?;
    let hs = geometry.half_length_m();
    let layout = &geometry.circuit;
    let l_at = |v: f64| section_circuit_inductance(geometry, layout, Bend::new(0.0, v)?, hs, 1);
    let l = l_at(v_rad)?;
    let h = STEP_RAD;
    let dl = (8.0 * (l_at(v_rad + h)? - l_at(v_rad - h)?) - (l_at(v_rad + 2.0 * h)? - l_at(v_rad - 2.0 * h)?)) / (12.0 * h);
    let c = geometry.tank_capacitance_f;
    let f = resonant_frequency(l, c)?;
    // f ∝ L^(−1/2): df/dθ = −f/(2L)·dL/dθ.
    let df = -f / (2.0 * l) * dl;
    // Wire: every turn once round the loop, plus the runs between adjacent coils (leads excluded).
    let turns_len: f64 = layout.turns.iter().map(|&n| f64::from(n) * std::f64::consts::TAU * geometry.loop_radius_m).sum();
    let runs = layout.arc_positions_m.last().unwrap_or(&0.0) - layout.arc_positions_m.first().unwrap_or(&0.0);
    let wire_length_m = turns_len + runs;
    let resistance_ohm = wire_length_m * geometry.wire_resistance_ohm_per_m;
    let fx = match excitation_hz {
        Some(x) => positive("excitation frequency", x)?,
        None => f,
    };
    Ok(Design {
        inductance_h: l,
        frequency_hz: f,
        dl_dtheta_h_per_rad: dl,
        df_dtheta_hz_per_rad: df,
        q_factor: std::f64::consts::TAU * fx * l / resistance_ohm,
        resistance_ohm,
        wire_length_m,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_design_is_consistent() {
        let g = JointGeometry::default();
        let d = design(&g, 0.0, None).expect("default geometry");
        // Bending towards bellows 1 closes its coils: L rises, f falls.
        assert!(d.dl_dtheta_h_per_rad > 0.0 && d.df_dtheta_hz_per_rad < 0.0);
        // Against a plain central difference of larger step.
        let hs = g.half_length_m();
        let lp = section_circuit_inductance(&g, &g.circuit, Bend { u_rad: 0.0, v_rad: 0.01 }, hs, 1).expect("valid");
        let lm = section_circuit_inductance(&g, &g.circuit, Bend { u_rad: 0.0, v_rad: -0.01 }, hs, 1).expect("valid");
        let coarse = (lp - lm) / 0.02;
        assert!(((coarse - d.dl_dtheta_h_per_rad) / d.dl_dtheta_h_per_rad).abs() < 1e-3);
        // 22 turns of 2π·24.5 mm plus 11 pitches of 7.58 mm at 0.538 Ω/m.
        let wire = 22.0 * std::f64::consts::TAU * 0.0245 + 11.0 * 0.197 / 26.0;
        assert!((d.wire_length_m - wire).abs() < 1e-12);
        assert!((d.q_factor - std::f64::consts::TAU * d.frequency_hz * d.inductance_h / (wire * 0.538)).abs() < 1e-9);
        // Eq. 11: L/R grows with the turns per coil.
        let mut g3 = g.clone();
        g3.circuit.turns = vec![2, 3, 3, 3, 3, 3, 3, 3, 3, 3, 3, 2];
        let d3 = design(&g3, 0.0, Some(d.frequency_hz)).expect("valid");
        assert!(d3.q_factor > d.q_factor);
    }

    #[test]
    fn bad_design_input_is_an_error() {
        let g = JointGeometry { loop_radius_m: -1.0, ..Default::default() };
        assert!(design(&g, 0.0, None).is_err());
        assert!(design(&JointGeometry::default(), 0.0, Some(0.0)).is_err());
    }
}
