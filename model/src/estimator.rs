//! The estimator: four inductances and a calibration → the bend of each half →
//! the pose of the joint (Sections III-A and IV-A).
//!
//! Channel order follows the paper (Fig. 3): [L1a, L2a, L3b, L4b] — the distal
//! half a is sensed on bellows 1 and 2, the proximal half b on bellows 3 and 4.
//! Each half has two polynomials, u = f(L, L′) and v = f(L, L′).

use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

use crate::error::{ModelError, Result, finite};
use crate::fit::{FitStats, Polynomial, fit};
use crate::geometry::JointGeometry;
use crate::kinematics::{Bend, JointPose, angle_between};
use crate::paper::table1::grid_samples;

/// The two polynomials of one half: its u and v from its two inductances.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct HalfCalibration {
    /// u of the half, radians, from its two inductances (henries).
    pub u: Polynomial,
    /// v of the half, radians, from its two inductances (henries).
    pub v: Polynomial,
}

impl HalfCalibration {
    /// The bend of the half from its two inductances.
    pub fn bend(&self, l: [f64; 2]) -> Result<Bend> {
        Bend::new(self.u.eval(&l)?, self.v.eval(&l)?)
    }

    /// Whether both inductances lie within the calibrated range (widened by `margin`).
    pub fn in_range(&self, l: [f64; 2], margin: f64) -> bool {
        self.u.in_range(&l, margin) && self.v.in_range(&l, margin)
    }

    fn validate(&self, half: &str) -> Result<()> {
        for (name, p) in [("u", &self.u), ("v", &self.v)] {
            p.validate().map_err(|e| ModelError::Dimension(format!("{half} {name}: {e}")))?;
            if p.inputs() != 2 {
                return Err(ModelError::Dimension(format!("{half} {name} polynomial must take 2 inductances, takes {}", p.inputs())));
            }
        }
        Ok(())
    }
}

/// A calibration of the whole joint.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct JointCalibration {
    /// Half a, from [L1a, L2a] (channels 0 and 1).
    pub distal: HalfCalibration,
    /// Half b, from [L3b, L4b] (channels 2 and 3).
    pub proximal: HalfCalibration,
}

/// One estimate of the joint's shape.
#[derive(Debug, Clone, PartialEq)]
pub struct Estimate {
    /// The composed pose.
    pub pose: JointPose,
    /// Whether all four inductances lay inside the calibrated range.
    pub in_range: bool,
}

/// Fraction of each input's calibrated width an inductance may stray outside
/// it before the estimate is flagged as extrapolated.
pub const RANGE_MARGIN: f64 = 0.02;

impl JointCalibration {
    /// Checks both halves (two inputs each, coefficients consistent and finite).
    pub fn validate(&self) -> Result<()> {
        self.distal.validate("distal")?;
        self.proximal.validate("proximal")
    }

    /// Estimates the pose from [L1a, L2a, L3b, L4b] in henries for a cable of length `h_m`.
    pub fn estimate(&self, inductances_h: [f64; 4], h_m: f64) -> Result<Estimate> {
        for l in inductances_h {
            finite("inductance", l)?;
        }
        let la = [inductances_h[0], inductances_h[1]];
        let lb = [inductances_h[2], inductances_h[3]];
        let distal = self.distal.bend(la)?;
        let proximal = self.proximal.bend(lb)?;
        let pose = JointPose::from_halves(proximal, distal, h_m)?;
        let in_range = self.distal.in_range(la, RANGE_MARGIN) && self.proximal.in_range(lb, RANGE_MARGIN);
        Ok(Estimate { pose, in_range })
    }

    /// The calibration the model itself predicts for `geometry`: each half's u
    /// and v regressed (two-variable, degree 4) on its two inductances over the
    /// Table I grid, the half bending θ/2. What a joint uses before a measured
    /// calibration exists; its statistics are returned beside it.
    pub fn from_model(geometry: &JointGeometry) -> Result<(Self, ModelCalibrationStats)> {
        geometry.validate()?;
        let samples = grid_samples(geometry)?;
        let col = |k: usize| samples.inductances_h.iter().map(|l| l[k]).collect::<Vec<f64>>();
        let l = [col(0), col(1), col(2), col(3)];
        let (u, v) = (&samples.u_rad, &samples.v_rad);
        let fu_a = fit(&[&l[0], &l[1]], u, 4)?;
        let fv_a = fit(&[&l[0], &l[1]], v, 4)?;
        let fu_b = fit(&[&l[2], &l[3]], u, 4)?;
        let fv_b = fit(&[&l[2], &l[3]], v, 4)?;
        let stats = ModelCalibrationStats { distal_u: fu_a.stats, distal_v: fv_a.stats, proximal_u: fu_b.stats, proximal_v: fv_b.stats };
        let cal = JointCalibration {
            distal: HalfCalibration { u: fu_a.polynomial, v: fv_a.polynomial },
            proximal: HalfCalibration { u: fu_b.polynomial, v: fv_b.polynomial },
        };
        Ok((cal, stats))
    }
}

/// In-sample statistics of a model-generated calibration (radians).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ModelCalibrationStats {
    /// u of the distal half.
    pub distal_u: FitStats,
    /// v of the distal half.
    pub distal_v: FitStats,
    /// u of the proximal half.
    pub proximal_u: FitStats,
    /// v of the proximal half.
    pub proximal_v: FitStats,
}

/// The orientation error of Section IV-A: the angle between the estimated and
/// the true tip z-axes, radians.
pub fn orientation_error_rad(estimate: &JointPose, true_axis: &Vector3<f64>) -> f64 {
    angle_between(&estimate.tip_axis(), true_axis)
}

/// The whole-joint bends a calibration can read, as the model predicts
/// them: for each bend direction φ, the largest θ at which the inductances
/// the model gives for the joint (both halves bending θ/2, as the controller
/// drives them) still lie inside the calibration's fitted ranges. A setpoint
/// beyond it would be read as outside the calibrated range, and the
/// controller would hold and then go safe; it is refused before the joint
/// moves instead.
///
/// The model is not the joint (its as-built errors are a few per cent of
/// L), so the bound is approximate to within the ranges' margin; the
/// runtime check on every estimate stays in force behind it.
#[derive(Debug, Clone, PartialEq)]
pub struct CalibratedReach {
    /// θ_max at φ = k · 2π / len, radians.
    theta_max_rad: Vec<f64>,
}

/// Directions of a [`CalibratedReach`]: every 5°.
const REACH_DIRECTIONS: usize = 72;
/// Bisection steps per direction: π/2 / 2¹² ≈ 0.02°.
const REACH_STEPS: usize = 12;

impl CalibratedReach {
    /// The reach of `cal` on a joint of `geometry`, searched up to θ = π/2.
    pub fn of(cal: &JointCalibration, geometry: &JointGeometry) -> Result<Self> {
        let reads = |b: Bend| -> Result<bool> {
            let l = crate::inductance::section_inductances(geometry, b.scaled(0.5))?;
            Ok(cal.distal.in_range([l[0], l[1]], RANGE_MARGIN) && cal.proximal.in_range([l[2], l[3]], RANGE_MARGIN))
        };
        let mut theta_max_rad = Vec::with_capacity(REACH_DIRECTIONS);
        for k in 0..REACH_DIRECTIONS {
            let phi = k as f64 * std::f64::consts::TAU / REACH_DIRECTIONS as f64;
            let top = std::f64::consts::FRAC_PI_2;
            let t = if reads(Bend::from_theta_phi(top, phi))? {
                top
            } else if !reads(Bend::STRAIGHT)? {
                0.0
            } else {
                let (mut lo, mut hi) = (0.0, top);
                for _ in 0..REACH_STEPS {
                    let mid = 0.5 * (lo + hi);
                    if reads(Bend::from_theta_phi(mid, phi))? {
                        lo = mid;
                    } else {
                        hi = mid;
                    }
                }
                lo
            };
            theta_max_rad.push(t);
        }
        Ok(CalibratedReach { theta_max_rad })
    }

    /// The largest θ the calibration reads toward `phi_rad`, radians
    /// (interpolated between the directions searched).
    pub fn theta_max_rad(&self, phi_rad: f64) -> f64 {
        let n = self.theta_max_rad.len();
        let x = phi_rad.rem_euclid(std::f64::consts::TAU) / std::f64::consts::TAU * n as f64;
        let k = (x.floor() as usize).min(n - 1);
        let f = x - k as f64;
        self.theta_max_rad[k] * (1.0 - f) + self.theta_max_rad[(k + 1) % n] * f
    }

    /// Whether the calibration reads a whole-joint bend of `b`.
    pub fn contains(&self, b: Bend) -> bool {
        b.theta_rad() <= self.theta_max_rad(b.phi_rad())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The model's own calibration reads what its fit grid covered, and a
    /// calibration fitted on a smaller part of the range refuses beyond it.
    #[test]
    fn the_reach_of_a_calibration_is_the_range_it_was_fitted_on() {
        let g = JointGeometry::default();
        let (cal, _) = JointCalibration::from_model(&g).expect("the model calibration");
        let reach = CalibratedReach::of(&cal, &g).expect("its reach");
        assert!(reach.contains(Bend::new(0.0, 0.5).expect("a bend")));
        // Narrow the proximal half's fitted ranges to their middle third: the
        // reach shrinks, and large bends fall outside it.
        let mut narrow = cal.clone();
        for p in [&mut narrow.proximal.u, &mut narrow.proximal.v] {
            for r in &mut p.ranges {
                let (c, w) = (0.5 * (r.min + r.max), (r.max - r.min) / 6.0);
                (r.min, r.max) = (c - w, c + w);
            }
        }
        let small = CalibratedReach::of(&narrow, &g).expect("its reach");
        let phi = 0.3;
        assert!(small.theta_max_rad(phi) < reach.theta_max_rad(phi) - 0.1, "{} vs {}", small.theta_max_rad(phi), reach.theta_max_rad(phi));
        assert!(!small.contains(Bend::from_theta_phi(reach.theta_max_rad(phi) * 0.9, phi)));
        assert!(small.contains(Bend::STRAIGHT));
    }
    use crate::inductance::section_inductances;

    #[test]
    fn model_calibration_recovers_unequal_halves() {
        let g = JointGeometry::default();
        let (cal, stats) = JointCalibration::from_model(&g).expect("default geometry");
        assert!(stats.distal_v.rmse.to_degrees() < 0.05, "{stats:?}");
        let proximal = Bend { u_rad: 0.2, v_rad: 0.35 };
        let distal = Bend { u_rad: -0.1, v_rad: -0.25 };
        let la = section_inductances(&g, distal).expect("valid");
        let lb = section_inductances(&g, proximal).expect("valid");
        let est = cal.estimate([la[0], la[1], lb[2], lb[3]], g.cable_length_m).expect("finite");
        assert!(est.in_range);
        let truth = JointPose::from_halves(proximal, distal, g.cable_length_m).expect("finite");
        let err = orientation_error_rad(&est.pose, &truth.tip_axis()).to_degrees();
        assert!(err < 0.1, "orientation error {err}°");
        assert!((est.pose.distal.v_rad - distal.v_rad).abs().to_degrees() < 0.1);
        assert!((est.pose.tip_position_m() - truth.tip_position_m()).norm() < 0.5e-3);
    }

    #[test]
    fn out_of_range_inductances_are_flagged_not_hidden() {
        let g = JointGeometry::default();
        let (cal, _) = JointCalibration::from_model(&g).expect("default geometry");
        let l = section_inductances(&g, Bend::STRAIGHT).expect("valid");
        let est = cal.estimate([l[0] * 1.5, l[1], l[2], l[3]], g.cable_length_m).expect("finite");
        assert!(!est.in_range);
        assert!(cal.estimate([f64::NAN, l[1], l[2], l[3]], g.cable_length_m).is_err());
    }

    #[test]
    fn calibration_with_wrong_inputs_is_rejected() {
        let g = JointGeometry::default();
        let (mut cal, _) = JointCalibration::from_model(&g).expect("default geometry");
        assert!(cal.validate().is_ok());
        cal.proximal.v.coefficients.pop();
        let err = cal.validate().unwrap_err().to_string();
        assert!(err.contains("proximal v"), "{err}");
    }
}
