//! The bellows material's memory: rate-independent hysteresis and
//! viscoelastic creep, acting on each segment's static curvature.
//!
//! **Hysteresis** is a Prandtl–Ishlinskii operator: a share β of the
//! curvature that the moment asks for passes through [`PLAYS`] play operators
//! of radii r·k/n (k = 1…n), equally weighted; the rest follows the moment
//! directly. A play operator's output stays put until its input has moved
//! more than its radius away, then is dragged along at that distance, so a
//! joint brought to the same pressure from above and from below lands apart
//! by 2·Σ w_k·r_k: the **width** the parameters are given as. The curvature
//! is a vector (κx, κy), so each play is the vector ("stop-circle") form: the
//! output moves only when the input leaves a circle around it.
//!
//! **Creep** is a standard linear solid: a share c of the hysteretic
//! curvature is reached only through a first-order lag of time constant τ,
//! so a step lands at (1 − c) of its way at once and creeps the rest.
//! Long-term the slope is unchanged, which keeps a_p what the paper measured.
//!
//! Both are sized as stated assumptions in docs/simulator.md.

use crate::error::{ModelError, Result, finite};

/// Play operators per segment and axis pair.
pub const PLAYS: usize = 4;

/// Below this distance (rad/m) the creep state is taken to have arrived:
/// without it an exponential lag would keep the rod moving by ever smaller
/// amounts for minutes, and a joint at rest would never be at rest bit for bit.
/// 1e-6 rad/m over the 0.197 m cable is 2e-7 rad (1e-5°) of bend.
const CREEP_ARRIVED_RAD_PER_M: f64 = 1e-6;

/// Parameters of the material's memory (defaults and sizes: docs/simulator.md).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct MemoryParams {
    /// Hysteresis: how far apart (whole-joint bend, radians) the joint lands
    /// at one pressure approached from above and from below, with no gravity
    /// (hanging loads stiffen the joint and narrow it). 0 turns it off.
    pub hysteresis_width_rad: f64,
    /// Share of the moment's curvature that passes through the play operators.
    pub hysteresis_share: f64,
    /// Share of a step that arrives only by creeping. 0 turns creep off.
    pub creep_share: f64,
    /// Time constant of the creep, seconds.
    pub creep_time_constant_s: f64,
}

impl Default for MemoryParams {
    fn default() -> Self {
        MemoryParams { hysteresis_width_rad: 3f64.to_radians(), hysteresis_share: 0.5, creep_share: 0.05, creep_time_constant_s: 5.0 }
    }
}

impl MemoryParams {
    /// No memory: the rod of a perfectly elastic material.
    pub const NONE: MemoryParams =
        MemoryParams { hysteresis_width_rad: 0.0, hysteresis_share: 0.0, creep_share: 0.0, creep_time_constant_s: 1.0 };

    /// Checks every field.
    pub fn validate(&self) -> Result<()> {
        for (what, v, max) in [
            ("hysteresis width", self.hysteresis_width_rad, 0.5),
            ("hysteresis share", self.hysteresis_share, 1.0),
            ("creep share", self.creep_share, 0.9),
        ] {
            finite(what, v)?;
            if !(0.0..=max).contains(&v) {
                return Err(ModelError::OutOfRange { what, value: v, min: 0.0, max });
            }
        }
        if self.hysteresis_width_rad > 0.0 && self.hysteresis_share == 0.0 {
            return Err(ModelError::Geometry("a hysteresis width needs a share of the moment to act on".into()));
        }
        crate::error::positive("creep time constant", self.creep_time_constant_s)?;
        Ok(())
    }

    /// The largest play radius (rad/m) for a cable of `length_m`: the width
    /// is 2·Σ (β/n)·r·k/n over k = 1…n of curvature, times the length.
    fn play_radius(&self, length_m: f64) -> f64 {
        if self.hysteresis_share == 0.0 {
            return 0.0;
        }
        let n = PLAYS as f64;
        let sum_k = n * (n + 1.0) / 2.0;
        self.hysteresis_width_rad / length_m / (2.0 * self.hysteresis_share / n * sum_k / n)
    }
}

/// The memory state of one segment: each play's output and the creep lag.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
struct SegmentMemory {
    plays: [[f64; 2]; PLAYS],
    creep: [f64; 2],
}

/// The memory of every segment of a rod.
#[derive(Debug, Clone, PartialEq)]
pub struct Memory {
    params: MemoryParams,
    radius: f64,
    segments: Vec<SegmentMemory>,
}

impl Memory {
    /// A rod of `segments` segments and `length_m`, unstrained.
    pub fn new(params: MemoryParams, segments: usize, length_m: f64) -> Result<Self> {
        params.validate()?;
        Ok(Memory { params, radius: params.play_radius(length_m), segments: vec![SegmentMemory::default(); segments] })
    }

    /// Parameters.
    pub fn params(&self) -> &MemoryParams {
        &self.params
    }

    /// Forgets the history: every play and the creep at `kappa` (a rod set to a shape).
    pub fn reset_to(&mut self, kappa: &[[f64; 2]]) {
        for (m, k) in self.segments.iter_mut().zip(kappa) {
            m.plays = [*k; PLAYS];
            m.creep = *k;
        }
    }

    /// The curvature the material lets the rod take for the elastic targets
    /// `elastic`, advancing the memory by `dt_s`. `None` for `dt_s` settles the
    /// creep (a joint left long enough), as [`super::rod::Rod::settle`] needs.
    pub fn apply(&mut self, elastic: &[[f64; 2]], dt_s: Option<f64>) -> Vec<[f64; 2]> {
        let p = self.params;
        let keep = dt_s.map_or(0.0, |dt| (-dt / p.creep_time_constant_s).exp());
        elastic
            .iter()
            .zip(self.segments.iter_mut())
            .map(|(x, m)| {
                let hysteretic = hysteretic(x, &mut m.plays, self.radius, p.hysteresis_share);
                for c in 0..2 {
                    let next = hysteretic[c] + (m.creep[c] - hysteretic[c]) * keep;
                    m.creep[c] = if (next - hysteretic[c]).abs() < CREEP_ARRIVED_RAD_PER_M { hysteretic[c] } else { next };
                }
                [0, 1].map(|c| (1.0 - p.creep_share) * hysteretic[c] + p.creep_share * m.creep[c])
            })
            .collect()
    }

    /// [`Memory::apply`] without changing the state: what the material would
    /// give now (the static solver iterates on it before it commits).
    pub fn peek(&self, elastic: &[[f64; 2]], dt_s: Option<f64>) -> Vec<[f64; 2]> {
        self.clone().apply(elastic, dt_s)
    }
}

/// The Prandtl–Ishlinskii output for input `x`, dragging the plays along.
fn hysteretic(x: &[f64; 2], plays: &mut [[f64; 2]; PLAYS], radius: f64, share: f64) -> [f64; 2] {
    let mut out = [(1.0 - share) * x[0], (1.0 - share) * x[1]];
    let w = share / PLAYS as f64;
    for (k, y) in plays.iter_mut().enumerate() {
        let r = radius * (k + 1) as f64 / PLAYS as f64;
        let d = [x[0] - y[0], x[1] - y[1]];
        let dist2 = d[0] * d[0] + d[1] * d[1];
        if dist2 > r * r {
            let dist = dist2.sqrt();
            let s = (dist - r) / dist;
            *y = [y[0] + s * d[0], y[1] + s * d[1]];
        }
        out[0] += w * y[0];
        out[1] += w * y[1];
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn from_above_and_below_the_output_lands_apart_by_the_width() {
        let length = 0.2;
        let p = MemoryParams { creep_share: 0.0, ..Default::default() };
        let mut m = Memory::new(p, 1, length).expect("valid");
        let target = 0.5; // rad/m
        let mut run = |path: &[f64]| path.iter().map(|&x| m.apply(&[[0.0, x]], Some(1e-3))[0][1]).last().unwrap_or(0.0);
        let from_below = run(&[0.0, 2.0 * target, -1.0, target]);
        let from_above = run(&[3.0, target]);
        let gap = (from_above - from_below) * length;
        assert!((gap - p.hysteresis_width_rad).abs() < 1e-12, "gap {} rad against {}", gap, p.hysteresis_width_rad);
        // Inside the band, a small reversal moves only the elastic share.
        let a = run(&[target + 0.001]);
        assert!(((a - from_above) - (1.0 - p.hysteresis_share) * 0.001).abs() < 1e-12);
    }

    #[test]
    fn creep_arrives_with_its_time_constant_and_then_stops() {
        let p = MemoryParams { hysteresis_width_rad: 0.0, hysteresis_share: 0.0, ..Default::default() };
        let mut m = Memory::new(p, 1, 0.2).expect("valid");
        let step = 1.0;
        let first = m.apply(&[[step, 0.0]], Some(1e-3))[0][0];
        assert!((first - (1.0 - p.creep_share) * step).abs() < 1e-4 * step, "{first}");
        let mut y = first;
        for _ in 0..(p.creep_time_constant_s / 1e-3) as usize {
            y = m.apply(&[[step, 0.0]], Some(1e-3))[0][0];
        }
        // After one τ, 1 − 1/e of the creep has arrived.
        let arrived = (y - (1.0 - p.creep_share) * step) / (p.creep_share * step);
        assert!((arrived - (1.0 - (-1.0f64).exp())).abs() < 1e-3, "{arrived}");
        let mut steps_to_rest = 0;
        while m.apply(&[[step, 0.0]], Some(1e-3))[0][0] != step {
            steps_to_rest += 1;
            assert!(steps_to_rest < 200_000, "creep never arrives");
        }
        assert!(m.peek(&[[step, 0.0]], Some(1e-3))[0][0] == step);
    }

    #[test]
    fn no_memory_is_the_identity_and_bad_parameters_are_refused() {
        let mut m = Memory::new(MemoryParams::NONE, 2, 0.2).expect("valid");
        let x = [[0.3, -0.2], [1.0, 2.0]];
        assert_eq!(m.apply(&x, Some(1e-3)), x.to_vec());
        assert!(MemoryParams { hysteresis_share: 1.5, ..Default::default() }.validate().is_err());
        assert!(MemoryParams { creep_time_constant_s: 0.0, ..Default::default() }.validate().is_err());
        assert!(MemoryParams { hysteresis_width_rad: f64::NAN, ..Default::default() }.validate().is_err());
    }
}
