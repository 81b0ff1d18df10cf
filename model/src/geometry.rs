//! The as-designed geometry of a bellows joint and its sensing circuits
//! (Section II), as one value a lab can change for its own joint.

use serde::{Deserialize, Serialize};

use crate::error::{ModelError, Result, finite, positive};

/// Where one half-joint circuit's coils sit and how many turns each has.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CircuitLayout {
    /// Arc length of each coil from the base of its half, metres, increasing.
    pub arc_positions_m: Vec<f64>,
    /// Turns of wire of each coil (Section II: two per minor diameter, one at the ends).
    pub turns: Vec<u32>,
}

impl CircuitLayout {
    /// `n` coils at arc lengths k·pitch (k = 1…n), turns 1, 2, …, 2, 1.
    pub fn evenly_spaced(n: usize, pitch_m: f64) -> Self {
        let arc_positions_m = (1..=n).map(|k| k as f64 * pitch_m).collect();
        let turns = (0..n).map(|i| if i == 0 || i + 1 == n { 1 } else { 2 }).collect();
        CircuitLayout { arc_positions_m, turns }
    }

    /// Checks the layout against a section of length `hs_m`.
    pub fn validate(&self, hs_m: f64) -> Result<()> {
        if self.arc_positions_m.is_empty() {
            return Err(ModelError::Geometry("a circuit needs at least one coil".into()));
        }
        if self.arc_positions_m.len() != self.turns.len() {
            return Err(ModelError::Geometry(format!(
                "{} coil positions but {} turn counts",
                self.arc_positions_m.len(),
                self.turns.len()
            )));
        }
        for (i, &s) in self.arc_positions_m.iter().enumerate() {
            finite("coil arc position", s)?;
            if !(0.0..=hs_m).contains(&s) {
                return Err(ModelError::Geometry(format!("coil {} at arc length {s} m lies outside its section (0 to {hs_m} m)", i + 1)));
            }
            if i > 0 && s <= self.arc_positions_m[i - 1] {
                return Err(ModelError::Geometry(format!(
                    "coil positions must increase: coil {} at {s} m follows {} m",
                    i + 1,
                    self.arc_positions_m[i - 1]
                )));
            }
        }
        if let Some(i) = self.turns.iter().position(|&n| n == 0) {
            return Err(ModelError::Geometry(format!("coil {} has zero turns", i + 1)));
        }
        Ok(())
    }
}

/// The joint and its sensors as built to drawing.
///
/// Defaults are the paper's joint (Section II): b = 4.9 cm, h = 19.7 cm,
/// 26 convolutions, minor diameter 4.9 cm (loop radius 24.5 mm), tinsel wire of
/// 1.14 mm outer diameter (radius 0.57 mm), 12 coils per half-circuit and
/// 100 pF tank capacitors.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct JointGeometry {
    /// b: distance of each bellows' centre from the central cable, metres.
    pub bellows_offset_m: f64,
    /// h: length of the central cable between the plates, metres.
    pub cable_length_m: f64,
    /// Major diameters between the plates; the pitch is h / convolutions.
    pub convolutions: u32,
    /// Radius of each current loop (the bellows' minor radius), metres.
    pub loop_radius_m: f64,
    /// Radius of the wire, metres (enters the self-inductance, Eq. 5).
    pub wire_radius_m: f64,
    /// Layout of the circuit on each half of each sensed bellows.
    pub circuit: CircuitLayout,
    /// Tank capacitance in parallel with each circuit, farads.
    pub tank_capacitance_f: f64,
    /// Wire resistance per metre, ohms (TN3637 tinsel: 538 Ω/km), for the quality factor.
    pub wire_resistance_ohm_per_m: f64,
}

impl Default for JointGeometry {
    fn default() -> Self {
        let h = 0.197;
        let convolutions = 26;
        JointGeometry {
            bellows_offset_m: 0.049,
            cable_length_m: h,
            convolutions,
            loop_radius_m: 0.0245,
            wire_radius_m: 0.000_57,
            circuit: CircuitLayout::evenly_spaced(12, h / f64::from(convolutions)),
            tank_capacitance_f: 100e-12,
            wire_resistance_ohm_per_m: 0.538,
        }
    }
}

impl JointGeometry {
    /// Pitch of the convolutions, metres.
    pub fn pitch_m(&self) -> f64 {
        self.cable_length_m / f64::from(self.convolutions)
    }

    /// Length of each half, metres.
    pub fn half_length_m(&self) -> f64 {
        0.5 * self.cable_length_m
    }

    /// Checks every field; the error names the first that is wrong.
    pub fn validate(&self) -> Result<()> {
        self.validate_for_section(self.half_length_m())
    }

    /// As [`JointGeometry::validate`], with the circuit checked against a
    /// section of length `hs_m` rather than half the cable (one section alone).
    pub fn validate_for_section(&self, hs_m: f64) -> Result<()> {
        positive("bellows offset b", self.bellows_offset_m)?;
        positive("cable length h", self.cable_length_m)?;
        positive("loop radius", self.loop_radius_m)?;
        positive("wire radius", self.wire_radius_m)?;
        positive("tank capacitance", self.tank_capacitance_f)?;
        positive("wire resistance per metre", self.wire_resistance_ohm_per_m)?;
        if self.convolutions == 0 {
            return Err(ModelError::Geometry("convolutions must be at least 1".into()));
        }
        if (8.0 * self.loop_radius_m / self.wire_radius_m).ln() <= 2.0 {
            return Err(ModelError::Geometry(format!(
                "wire radius {} m is too thick for loop radius {} m (Eq. 5 needs 8r/a > e²)",
                self.wire_radius_m, self.loop_radius_m
            )));
        }
        self.circuit.validate(hs_m)
    }
}
