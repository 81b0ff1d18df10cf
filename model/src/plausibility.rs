//! What a physically possible estimate and a usable calibration look like.
//!
//! The estimator is a polynomial: fed a calibration with one absurd
//! coefficient it returns an absurd bend, and nothing downstream would know.
//! These checks stand between the polynomial and everything that trusts it
//! (the pose stream, the run log, the controller). They are deliberately
//! coarse: they bound what the joint can physically do, not how good an
//! estimate is.
//!
//! - A pose is *valid* when every number is finite, the tip orientation is a
//!   unit quaternion, and neither half nor the whole joint bends further than
//!   the joint's range (with [`POSE_MARGIN_RAD`] for noise).
//! - A calibration is *plausible* when its input ranges lie inside what the
//!   LDC1614 configuration and the tanks can produce and have a sane width,
//!   its coefficients are of a size the range can justify, and over its whole
//!   input box (a grid and the corners) it maps into the joint's range with
//!   [`CALIBRATION_MARGIN_RAD`].

use crate::estimator::{HalfCalibration, JointCalibration};
use crate::fit::Polynomial;
use crate::kinematics::{Bend, JointPose};

/// The joint's range of bend: ±90°, for each half and for the whole joint.
/// The paper's joint reaches about ±60° per half at its pressure limits; 90°
/// is the simulated rod's hard stop (`sim::rod`) and what no joint of this
/// design passes without damage.
pub const JOINT_RANGE_RAD: f64 = std::f64::consts::FRAC_PI_2;

/// Slack beyond [`JOINT_RANGE_RAD`] that a pose may show before it is invalid:
/// sensor noise near the hard stop must not read as a fault.
pub const POSE_MARGIN_RAD: f64 = 5.0 * std::f64::consts::PI / 180.0;

/// Slack beyond [`JOINT_RANGE_RAD`] that a calibration may reach anywhere in
/// its input box. Larger than the pose margin because the corners of the box
/// (both inductances of a half at their extremes together) are poses the joint
/// never takes, where a good fit may extrapolate somewhat.
pub const CALIBRATION_MARGIN_RAD: f64 = 45.0 * std::f64::consts::PI / 180.0;

/// Largest coefficient a calibration polynomial may have, radians. The inputs
/// are scaled onto [−1, 1], so each term contributes at most its coefficient;
/// a term larger than ten times the joint's whole range has to cancel against
/// others to stay in range, which a sound fit never needs (the model default's
/// largest is under 2 rad).
pub const MAX_COEFFICIENT_RAD: f64 = 10.0 * std::f64::consts::PI;

/// Smallest width of an input range relative to its centre. A bend of the
/// joint moves each inductance by a few percent; a range a thousand times
/// narrower than that cannot come from a capture and would amplify noise.
pub const MIN_RELATIVE_WIDTH: f64 = 1e-4;

/// Tolerance on the norm of the tip quaternion.
const UNIT_TOLERANCE: f64 = 1e-6;

/// Points per input of the grid a calibration is evaluated on (the corners
/// are on it).
const GRID: usize = 17;

/// Why a pose cannot be used; empty when it can.
pub fn pose_invalid_reasons(pose: &JointPose) -> Vec<String> {
    let mut reasons = Vec::new();
    let limit = JOINT_RANGE_RAD + POSE_MARGIN_RAD;
    for (name, b) in [("proximal", pose.proximal), ("distal", pose.distal), ("overall", pose.overall)] {
        if !(b.u_rad.is_finite() && b.v_rad.is_finite()) {
            reasons.push(format!("{name} bend is not finite (u {}, v {})", b.u_rad, b.v_rad));
        } else if b.theta_rad() > limit {
            reasons.push(format!(
                "{name} bend {:.1}° is outside the joint's range of ±{:.0}°",
                b.theta_rad().to_degrees(),
                JOINT_RANGE_RAD.to_degrees()
            ));
        }
    }
    let tip = pose.tip_position_m();
    if !(tip.iter().all(|x| x.is_finite()) && pose.twist_rad().is_finite()) {
        reasons.push("tip position or twist is not finite".into());
    }
    let q = pose.quaternion();
    let norm = q.as_ref().coords.norm();
    if !norm.is_finite() || (norm - 1.0).abs() > UNIT_TOLERANCE {
        reasons.push(format!("tip orientation is not a unit quaternion (norm {norm:.6})"));
    }
    // The rotation matrix itself must be orthonormal: huge bends produce
    // matrices whose quaternion still normalises but whose columns do not.
    let r = pose.tip.rotation.matrix();
    let orthogonality = (r.transpose() * r - nalgebra::Matrix3::identity()).abs().max();
    if !orthogonality.is_finite() || orthogonality > UNIT_TOLERANCE {
        reasons.push(format!("tip rotation is not orthonormal (deviation {orthogonality:.2e})"));
    }
    reasons
}

/// The inductances a channel can report, henries: those of the tank
/// frequencies the LDC1614 configuration accepts.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct InductanceBounds {
    /// Smallest, henries.
    pub min_h: f64,
    /// Largest, henries.
    pub max_h: f64,
}

impl InductanceBounds {
    /// The inductances whose tank of capacitance `c_f` resonates between `f_min_hz` and `f_max_hz`.
    pub fn from_frequencies(f_min_hz: f64, f_max_hz: f64, c_f: f64) -> Self {
        let l = |f: f64| 1.0 / ((std::f64::consts::TAU * f).powi(2) * c_f);
        InductanceBounds { min_h: l(f_max_hz), max_h: l(f_min_hz) }
    }
}

/// Checks a calibration against the joint's range and what the channels can
/// produce. `bounds` is per circuit, in the estimator's order
/// [L1a, L2a, L3b, L4b]. The error names the field (as in the calibration
/// document, e.g. `distal.u.coefficients[2]`) and the bound it breaks.
pub fn check_calibration(cal: &JointCalibration, bounds: &[InductanceBounds; 4]) -> Result<(), String> {
    check_half("distal", &cal.distal, [bounds[0], bounds[1]])?;
    check_half("proximal", &cal.proximal, [bounds[2], bounds[3]])
}

fn check_half(name: &str, half: &HalfCalibration, bounds: [InductanceBounds; 2]) -> Result<(), String> {
    if half.u.inputs() != 2 || half.v.inputs() != 2 {
        return Err(format!(
            "{name}: each polynomial must take the half's 2 inductances (u takes {}, v {})",
            half.u.inputs(),
            half.v.inputs()
        ));
    }
    for (axis, p) in [("u", &half.u), ("v", &half.v)] {
        check_polynomial(&format!("{name}.{axis}"), p, &bounds)?;
    }
    // The half's bend over the box: u and v together, on a grid that includes the corners.
    let limit = JOINT_RANGE_RAD + CALIBRATION_MARGIN_RAD;
    let (ra, rb) = (box_range(&half.u, &half.v, 0), box_range(&half.u, &half.v, 1));
    let mut worst = (0.0f64, [0.0; 2]);
    for i in 0..GRID {
        for j in 0..GRID {
            let l = [lerp(ra, i), lerp(rb, j)];
            // A non-finite u or v is an error of its own; θ = hypot(u, v) is then
            // finite or +∞, and +∞ is simply the worst.
            let b = half.bend(l).map_err(|e| format!("{name}: evaluation at {l:?} H failed: {e}"))?;
            let theta = Bend::theta_rad(&b);
            if theta > worst.0 {
                worst = (theta, l);
            }
        }
    }
    if worst.0 > limit {
        return Err(format!(
            "{name}: over its input range the calibration reaches a bend of {:.1}° (at L = [{:.6e}, {:.6e}] H), beyond the joint's ±{:.0}° by more than the {:.0}° allowed",
            worst.0.to_degrees(),
            worst.1[0],
            worst.1[1],
            JOINT_RANGE_RAD.to_degrees(),
            CALIBRATION_MARGIN_RAD.to_degrees()
        ));
    }
    Ok(())
}

/// The union of input `k`'s ranges in the half's two polynomials.
fn box_range(u: &Polynomial, v: &Polynomial, k: usize) -> (f64, f64) {
    let (a, b) = (u.ranges[k], v.ranges[k]);
    (a.min.min(b.min), a.max.max(b.max))
}

fn lerp((lo, hi): (f64, f64), i: usize) -> f64 {
    lo + (hi - lo) * i as f64 / (GRID - 1) as f64
}

fn check_polynomial(path: &str, p: &Polynomial, bounds: &[InductanceBounds; 2]) -> Result<(), String> {
    for (k, (r, b)) in p.ranges.iter().zip(bounds).enumerate() {
        let field = format!("{path}.input_ranges_h[{k}]");
        if !(r.min.is_finite() && r.max.is_finite()) || r.min > r.max {
            return Err(format!("{field}: {} to {} H is not a range", r.min, r.max));
        }
        if r.min < b.min_h || r.max > b.max_h {
            return Err(format!(
                "{field}: {:.6e} to {:.6e} H lies outside the {:.6e} to {:.6e} H that the configured LDC1614 and tank can produce",
                r.min, r.max, b.min_h, b.max_h
            ));
        }
        let centre = 0.5 * (r.min + r.max);
        let width = r.max - r.min;
        if width < MIN_RELATIVE_WIDTH * centre {
            return Err(format!(
                "{field}: width {width:.3e} H is under {MIN_RELATIVE_WIDTH:e} of its centre {centre:.6e} H; no capture spans so little"
            ));
        }
    }
    for (i, c) in p.coefficients.iter().enumerate() {
        if !c.is_finite() || c.abs() > MAX_COEFFICIENT_RAD {
            return Err(format!(
                "{path}.coefficients[{i}]: {c:e} rad exceeds the ±{MAX_COEFFICIENT_RAD:.1} rad a term over the scaled input range can justify"
            ));
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::JointGeometry;
    use crate::inductance::section_inductances;

    fn default_bounds() -> [InductanceBounds; 4] {
        [InductanceBounds::from_frequencies(1e6, 10e6, 100e-12); 4]
    }

    #[test]
    fn the_model_default_is_plausible_and_its_poses_valid() {
        let g = JointGeometry::default();
        let (cal, _) = JointCalibration::from_model(&g).expect("default geometry");
        check_calibration(&cal, &default_bounds()).expect("the model's own calibration passes");
        let largest = [&cal.distal.u, &cal.distal.v, &cal.proximal.u, &cal.proximal.v]
            .iter()
            .flat_map(|p| p.coefficients.iter())
            .fold(0.0f64, |m, c| m.max(c.abs()));
        assert!(largest < 2.0, "the bound's rationale quotes the default's largest coefficient: {largest}");
        let la = section_inductances(&g, Bend { u_rad: 0.3, v_rad: -0.2 }).expect("valid");
        let lb = section_inductances(&g, Bend { u_rad: -0.1, v_rad: 0.4 }).expect("valid");
        let est = cal.estimate([la[0], la[1], lb[2], lb[3]], g.cable_length_m).expect("finite");
        assert!(pose_invalid_reasons(&est.pose).is_empty(), "{:?}", pose_invalid_reasons(&est.pose));
    }

    #[test]
    fn a_half_with_the_wrong_number_of_inputs_is_an_error_not_a_panic() {
        let (mut cal, _) = JointCalibration::from_model(&JointGeometry::default()).expect("default geometry");
        cal.distal.v.ranges.pop();
        let e = check_calibration(&cal, &default_bounds()).expect_err("one input");
        assert!(e.contains("distal: each polynomial must take the half's 2 inductances (u takes 2, v 1)"), "{e}");
    }

    #[test]
    fn one_absurd_coefficient_is_named() {
        let (mut cal, _) = JointCalibration::from_model(&JointGeometry::default()).expect("default geometry");
        cal.distal.u.coefficients[2] = 1e308;
        let e = check_calibration(&cal, &default_bounds()).expect_err("absurd");
        assert!(e.contains("distal.u.coefficients[2]") && e.contains("1e308"), "{e}");
    }

    #[test]
    fn coefficients_that_stay_under_the_bound_but_leave_the_range_are_refused() {
        let (mut cal, _) = JointCalibration::from_model(&JointGeometry::default()).expect("default geometry");
        // A constant term of 25 rad: under the coefficient bound, but every pose would be at 25 rad.
        cal.proximal.v.coefficients[0] = 25.0;
        let e = check_calibration(&cal, &default_bounds()).expect_err("out of range");
        assert!(e.starts_with("proximal:") && e.contains("beyond the joint's ±90°"), "{e}");
    }

    #[test]
    fn input_ranges_outside_the_chip_or_too_narrow_are_refused() {
        let (cal, _) = JointCalibration::from_model(&JointGeometry::default()).expect("default geometry");
        let mut tiny = cal.clone();
        for r in &mut tiny.distal.v.ranges {
            r.min = 1e-300;
            r.max = 2e-300;
        }
        let e = check_calibration(&tiny, &default_bounds()).expect_err("tiny");
        assert!(e.contains("distal.v.input_ranges_h[0]") && e.contains("outside"), "{e}");
        let mut narrow = cal.clone();
        let r = &mut narrow.proximal.u.ranges[1];
        r.max = r.min * (1.0 + 1e-7);
        let e = check_calibration(&narrow, &default_bounds()).expect_err("narrow");
        assert!(e.contains("proximal.u.input_ranges_h[1]") && e.contains("width"), "{e}");
    }

    #[test]
    fn an_absurd_half_makes_the_pose_invalid_with_its_reason() {
        let h = 0.197;
        let pose = JointPose::from_halves(Bend::STRAIGHT, Bend { u_rad: -2.9e307, v_rad: 0.0 }, h).expect("finite");
        let reasons = pose_invalid_reasons(&pose);
        assert!(reasons.iter().any(|r| r.starts_with("distal bend")), "{reasons:?}");
        let far = JointPose::from_halves(Bend { u_rad: 1.2, v_rad: 0.0 }, Bend { u_rad: 0.9, v_rad: 0.0 }, h).expect("finite");
        let reasons = pose_invalid_reasons(&far);
        assert_eq!(reasons.len(), 1, "{reasons:?}");
        assert!(reasons[0].starts_with("overall bend 120.3°"), "{reasons:?}");
        // At the range plus less than the margin: still valid.
        let edge = JointPose::from_halves(Bend { u_rad: 0.8, v_rad: 0.0 }, Bend { u_rad: 0.8, v_rad: 0.0 }, h).expect("finite");
        assert!(pose_invalid_reasons(&edge).is_empty());
    }
}
