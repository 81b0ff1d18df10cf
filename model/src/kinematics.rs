//! Constant-curvature kinematics of one section and of the two-section joint
//! (Section III-A, Eq. 1–3, after Allen et al.).
//!
//! A section of backbone length `s` bent with constant curvature is described
//! by the rotation vector ω = [u, v, 0] of its top plate relative to its base
//! (Eq. 1): it is rotated by θ = |ω| about ω/|ω|. The z-component is zero by
//! construction, so a constant-curvature section never twists. Frames follow
//! the paper: x towards bellows 1, y towards bellows 2, z along the straight
//! cable. The joint is the proximal half b followed by the distal half a.

use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};

use crate::error::{ModelError, Result, finite, positive};

/// A rigid transform: the frame of a point on the joint expressed in the base
/// frame (the 4×4 homogeneous matrix of Eq. 2, kept as rotation + translation).
pub type Frame = nalgebra::IsometryMatrix3<f64>;

/// sin(x)/x, by its Maclaurin series where the quotient is 0/0.
fn sinc(x: f64) -> f64 {
    if x.abs() < 1e-4 {
        // Truncation error x^6/5040 < 2e-28: far below one ulp of 1.
        let x2 = x * x;
        1.0 - x2 / 6.0 + x2 * x2 / 120.0
    } else {
        x.sin() / x
    }
}

/// ζ(θ) = sin θ / θ (Eq. 2), continuous through θ = 0.
pub fn zeta(theta_rad: f64) -> f64 {
    sinc(theta_rad)
}

/// γ(θ) = (cos θ − 1) / θ² (Eq. 2), continuous through θ = 0.
///
/// Evaluated as −½·sinc²(θ/2), an exact identity (1 − cos θ = 2 sin²(θ/2))
/// that has no cancellation anywhere, unlike the textbook quotient which
/// loses half its digits near straight.
pub fn gamma(theta_rad: f64) -> f64 {
    let s = sinc(0.5 * theta_rad);
    -0.5 * s * s
}

/// The bend of one constant-curvature section: its rotation vector [u, v, 0].
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize, serde::Deserialize)]
pub struct Bend {
    /// x-component of the rotation vector, radians; positive lengthens bellows 2 and tilts the top towards bellows 4 (−y).
    pub u_rad: f64,
    /// y-component of the rotation vector, radians; positive shortens bellows 1 and tilts the top towards it (+x).
    pub v_rad: f64,
}

impl Bend {
    /// A straight section.
    pub const STRAIGHT: Bend = Bend { u_rad: 0.0, v_rad: 0.0 };

    /// A bend from its rotation-vector components, checked to be finite.
    pub fn new(u_rad: f64, v_rad: f64) -> Result<Self> {
        Ok(Bend { u_rad: finite("u_rad", u_rad)?, v_rad: finite("v_rad", v_rad)? })
    }

    /// The bend with angle θ in the direction φ (Eq. 1: u = −θ sin φ, v = θ cos φ).
    pub fn from_theta_phi(theta_rad: f64, phi_rad: f64) -> Self {
        Bend { u_rad: -theta_rad * phi_rad.sin(), v_rad: theta_rad * phi_rad.cos() }
    }

    /// The bend angle θ = |ω|.
    pub fn theta_rad(&self) -> f64 {
        // libm's hypot guards against overflow at a cost larger than the rest
        // of a section frame; a bend's components are nearly always far from
        // overflowing, and an absurd one (a wild calibration) still gets hypot.
        if self.u_rad.abs() < 1e150 && self.v_rad.abs() < 1e150 {
            (self.u_rad * self.u_rad + self.v_rad * self.v_rad).sqrt()
        } else {
            self.u_rad.hypot(self.v_rad)
        }
    }

    /// The bend direction φ of Eq. 1 (0 when straight).
    pub fn phi_rad(&self) -> f64 {
        if self.u_rad == 0.0 && self.v_rad == 0.0 { 0.0 } else { (-self.u_rad).atan2(self.v_rad) }
    }

    /// This bend scaled by `k`: the bend of a fraction `k` of a constant-curvature section.
    pub fn scaled(&self, k: f64) -> Self {
        Bend { u_rad: self.u_rad * k, v_rad: self.v_rad * k }
    }

    pub(crate) fn check(&self) -> Result<()> {
        finite("u_rad", self.u_rad)?;
        finite("v_rad", self.v_rad)?;
        Ok(())
    }
}

/// The rotation part of Eq. 2 for a rotation vector [u, v, 0].
pub fn bend_rotation(bend: Bend) -> Rotation3<f64> {
    let theta = bend.theta_rad();
    rotation_with(bend, theta, zeta(theta), gamma(theta))
}

/// [`bend_rotation`] given θ, ζ(θ) and γ(θ): cos θ = 1 + γθ² exactly, so
/// a frame costs two sines (ζ's and γ's) and no cosine. The simulator
/// composes a hundred frames per physics step, and the trigonometry was
/// most of it.
fn rotation_with(bend: Bend, theta: f64, z: f64, g: f64) -> Rotation3<f64> {
    let Bend { u_rad: u, v_rad: v } = bend;
    #[rustfmt::skip]
    let m = Matrix3::new(
        g * v * v + 1.0, -g * u * v,       z * v,
        -g * u * v,      g * u * u + 1.0, -z * u,
        -z * v,          z * u,            1.0 + g * theta * theta,
    );
    Rotation3::from_matrix_unchecked(m)
}

/// g(u, v, s) of Eq. 2: the frame at the end of a constant-curvature section
/// of backbone length `s_m` whose end plate is rotated by `bend`.
pub fn section_frame(bend: Bend, s_m: f64) -> Frame {
    let Bend { u_rad: u, v_rad: v } = bend;
    let theta = bend.theta_rad();
    let (z, g) = (zeta(theta), gamma(theta));
    let t = Vector3::new(-g * s_m * v, g * s_m * u, z * s_m);
    Frame::from_parts(t.into(), rotation_with(bend, theta, z, g))
}

/// The frame at arc length `s_m` along a section of length `hs_m` bent by `bend`:
/// g(u·s/hs, v·s/hs, s), since curvature is constant along the section.
pub fn frame_along(bend: Bend, hs_m: f64, s_m: f64) -> Frame {
    section_frame(bend.scaled(s_m / hs_m), s_m)
}

/// Lengths of the four half-bellows centre-lines of a section (Eq. 3):
/// l = hs + b·[−v, u, v, −u], for bellows 1…4 at +x, +y, −x, −y.
pub fn bellows_lengths(bend: Bend, hs_m: f64, b_m: f64) -> [f64; 4] {
    let Bend { u_rad: u, v_rad: v } = bend;
    [hs_m - b_m * v, hs_m + b_m * u, hs_m + b_m * v, hs_m - b_m * u]
}

/// The one-section inverse: the bend whose rotation has the same end z-axis as
/// `rotation`, and the twist about that axis left over.
///
/// A constant-curvature section cannot twist, so a general orientation (the
/// composition of two halves, or an IMU reading) is split as
/// R = R_bend(u, v) · R_z(twist); the twist is returned apart so that callers
/// can report it instead of silently folding it into u and v.
pub fn bend_from_rotation(rotation: &Rotation3<f64>) -> Result<(Bend, f64)> {
    let m = rotation.matrix();
    let bend = bend_from_axis(&Vector3::new(m[(0, 2)], m[(1, 2)], m[(2, 2)]))?;
    let twist_rot = bend_rotation(bend).inverse() * rotation;
    let tm = twist_rot.matrix();
    let twist = tm[(1, 0)].atan2(tm[(0, 0)]);
    Ok((bend, twist))
}

/// The bend of the one constant-curvature section whose tip z-axis is `axis`
/// (a unit vector): the part of [`bend_from_rotation`] that needs no twist.
pub fn bend_from_axis(axis: &Vector3<f64>) -> Result<Bend> {
    let (x, y, zz) = (axis.x, axis.y, axis.z);
    for (what, value) in [("axis x", x), ("axis y", y), ("axis z", zz)] {
        finite(what, value)?;
    }
    let sin_theta = x.hypot(y);
    let theta = sin_theta.atan2(zz);
    if theta > std::f64::consts::PI - 1e-6 {
        // At θ = π every bend direction gives the same z-axis: no unique answer.
        return Err(ModelError::OutOfRange { what: "bend angle (rad)", value: theta, min: 0.0, max: std::f64::consts::PI });
    }
    // z-axis of Eq. 2 is (ζ v, −ζ u, cos θ); ζ > 0 for θ < π.
    let zt = zeta(theta);
    Ok(Bend { u_rad: -y / zt, v_rad: x / zt })
}

/// The pose of the whole joint: proximal half b from the base, then distal half a.
#[derive(Debug, Clone, PartialEq)]
pub struct JointPose {
    /// Bend of the proximal half (ω_b).
    pub proximal: Bend,
    /// Bend of the distal half (ω_a).
    pub distal: Bend,
    /// Frame of the distal plate in the base frame: g(ω_b, h/2)·g(ω_a, h/2).
    pub tip: Frame,
    /// The whole joint read as one constant-curvature section (the one-section inverse of the tip orientation).
    pub overall: Bend,
}

impl JointPose {
    /// Composes the two halves of a joint whose cable has length `h_m`.
    pub fn from_halves(proximal: Bend, distal: Bend, h_m: f64) -> Result<Self> {
        proximal.check()?;
        distal.check()?;
        positive("cable length h", h_m)?;
        let tip = section_frame(proximal, 0.5 * h_m) * section_frame(distal, 0.5 * h_m);
        // The overall bend needs only the tip's axis; the twist is worked
        // out when asked for (a run's rows never ask, and it costs a third
        // of the pose's trigonometry).
        let overall = bend_from_axis(&(tip.rotation * Vector3::z()))?;
        Ok(JointPose { proximal, distal, tip, overall })
    }

    /// Twist of the tip about its own z-axis left over by reading the whole
    /// joint as one section ([`JointPose::overall`]), radians.
    pub fn twist_rad(&self) -> f64 {
        let twist_rot = bend_rotation(self.overall).inverse() * self.tip.rotation;
        let tm = twist_rot.matrix();
        tm[(1, 0)].atan2(tm[(0, 0)])
    }

    /// Tip orientation as a unit quaternion.
    pub fn quaternion(&self) -> UnitQuaternion<f64> {
        UnitQuaternion::from_rotation_matrix(&self.tip.rotation)
    }

    /// Tip position in the base frame, metres.
    pub fn tip_position_m(&self) -> Vector3<f64> {
        self.tip.translation.vector
    }

    /// Lateral displacement of the tip: its x and y in the base frame, metres.
    pub fn lateral_displacement_m(&self) -> [f64; 2] {
        let p = self.tip_position_m();
        [p.x, p.y]
    }

    /// Position of the end of an arm of `arm_m` along the tip's z-axis (the paper's 38 cm arm).
    pub fn arm_tip_m(&self, arm_m: f64) -> Vector3<f64> {
        (self.tip * nalgebra::Point3::new(0.0, 0.0, arm_m)).coords
    }

    /// Unit z-axis of the tip frame in the base frame: the direction an IMU-only
    /// system compares (Section IV-A).
    pub fn tip_axis(&self) -> Vector3<f64> {
        self.tip.rotation * Vector3::z()
    }
}

/// What a system that sees only the tip orientation reports: the orientation
/// read as one constant-curvature section of length `h_m`, and the tip position
/// that section would have (used for the IMU-only column of Table IV).
pub fn constant_curvature_reading(rotation: &Rotation3<f64>, h_m: f64) -> Result<(Bend, Frame)> {
    positive("cable length h", h_m)?;
    let (bend, _twist) = bend_from_rotation(rotation)?;
    Ok((bend, section_frame(bend, h_m)))
}

/// The angle between two unit directions, robust for nearly parallel vectors
/// (acos of the inner product, as in Section IV-A, evaluated via atan2 so that
/// errors of a hundredth of a degree are not lost to rounding).
pub fn angle_between(a: &Vector3<f64>, b: &Vector3<f64>) -> f64 {
    a.cross(b).norm().atan2(a.dot(b))
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    const H: f64 = 0.197;

    #[test]
    fn zeta_gamma_match_quotients_and_limits() {
        assert_eq!(zeta(0.0), 1.0);
        assert_eq!(gamma(0.0), -0.5);
        for &t in &[1e-9f64, 1e-6, 1e-4, 1e-3, 0.1, 0.7, 1.5, 3.0] {
            let z = t.sin() / t;
            assert!((zeta(t) - z).abs() <= 1e-15, "zeta({t})");
            // Reference for γ by its series where the quotient would cancel.
            let g_ref = if t < 1e-2 {
                let t2 = t * t;
                -0.5 + t2 / 24.0 - t2 * t2 / 720.0
            } else {
                (t.cos() - 1.0) / (t * t)
            };
            assert!((gamma(t) - g_ref).abs() <= 1e-12, "gamma({t}) = {} vs {g_ref}", gamma(t));
        }
    }

    #[test]
    fn g_at_zero_is_a_straight_translation() {
        let f = section_frame(Bend::STRAIGHT, 0.1);
        assert_eq!(f.rotation.matrix(), &Matrix3::identity());
        assert_eq!(f.translation.vector, Vector3::new(0.0, 0.0, 0.1));
    }

    #[test]
    fn g_near_zero_is_continuous() {
        // To first order g = [I + [ω]×, (−γ h v, γ h u, h)] with γ(0) = −½.
        let (u, v) = (1e-9, -2e-9);
        let a = section_frame(Bend { u_rad: u, v_rad: v }, H);
        #[rustfmt::skip]
        let expected = nalgebra::Matrix4::new(
            1.0, 0.0, v,   H * v / 2.0,
            0.0, 1.0, -u, -H * u / 2.0,
            -v,  u,   1.0, H,
            0.0, 0.0, 0.0, 1.0,
        );
        assert!((a.to_homogeneous() - expected).abs().max() < 1e-17);
    }

    #[test]
    fn pure_v_bend_is_a_planar_arc_towards_bellows_1() {
        // v > 0 rotates about +y: the tip moves to +x on an arc of radius s/θ.
        let theta = 0.6;
        let f = section_frame(Bend { u_rad: 0.0, v_rad: theta }, H);
        let r = H / theta;
        let p = f.translation.vector;
        assert!((p.x - r * (1.0 - theta.cos())).abs() < 1e-15);
        assert!(p.y.abs() < 1e-18);
        assert!((p.z - r * theta.sin()).abs() < 1e-15);
        let expected = Rotation3::from_axis_angle(&Vector3::y_axis(), theta);
        assert!((f.rotation.matrix() - expected.matrix()).abs().max() < 1e-15);
    }

    #[test]
    fn rotation_matches_rodrigues() {
        let bend = Bend { u_rad: 0.3, v_rad: -0.8 };
        let axis = Vector3::new(0.3, -0.8, 0.0);
        let expected = Rotation3::new(axis);
        assert!((bend_rotation(bend).matrix() - expected.matrix()).abs().max() < 1e-15);
    }

    #[test]
    fn eq3_lengths() {
        let l = bellows_lengths(Bend { u_rad: 0.1, v_rad: 0.2 }, H / 2.0, 0.049);
        let hs = H / 2.0;
        let expected = [hs - 0.049 * 0.2, hs + 0.049 * 0.1, hs + 0.049 * 0.2, hs - 0.049 * 0.1];
        for k in 0..4 {
            assert!((l[k] - expected[k]).abs() < 1e-16);
        }
        // Antagonist pairs keep the mean length of the cable.
        assert!(((l[0] + l[2]) / 2.0 - hs).abs() < 1e-16);
    }

    #[test]
    fn eq3_lengths_are_the_arc_lengths_of_the_offset_lines() {
        // The arc at offset b along +x has radius (s/θ − b) for a v bend: l1 = s − bθ.
        let (theta, b) = (0.9, 0.049);
        let l = bellows_lengths(Bend { u_rad: 0.0, v_rad: theta }, H, b);
        assert!((l[0] - (H / theta - b) * theta).abs() < 1e-15);
    }

    #[test]
    fn bend_from_rotation_at_straight() {
        let (b, twist) = bend_from_rotation(&Rotation3::identity()).expect("identity is a valid orientation");
        assert_eq!(b, Bend::STRAIGHT);
        assert_eq!(twist, 0.0);
    }

    #[test]
    fn bend_from_rotation_rejects_a_flipped_tip() {
        let r = Rotation3::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI);
        assert!(matches!(bend_from_rotation(&r), Err(ModelError::OutOfRange { .. })));
    }

    #[test]
    fn nan_pose_is_an_error() {
        let err = JointPose::from_halves(Bend { u_rad: f64::NAN, v_rad: 0.0 }, Bend::STRAIGHT, H).unwrap_err();
        assert!(err.to_string().contains("u_rad"), "{err}");
        assert!(Bend::new(0.0, f64::INFINITY).is_err());
    }

    #[test]
    fn equal_halves_compose_to_one_constant_curvature_section() {
        let half = Bend { u_rad: 0.21, v_rad: -0.37 };
        let pose = JointPose::from_halves(half, half, H).expect("finite pose");
        let whole = section_frame(half.scaled(2.0), H);
        assert!((pose.tip.to_homogeneous() - whole.to_homogeneous()).abs().max() < 1e-15);
        assert!((pose.overall.u_rad - 0.42).abs() < 1e-14);
        assert!((pose.overall.v_rad + 0.74).abs() < 1e-14);
        assert!(pose.twist_rad().abs() < 1e-15);
    }

    #[test]
    fn s_shape_has_lateral_displacement_without_rotation() {
        // Equal and opposite halves: level tip, displaced towards +x — what no IMU sees.
        let pose = JointPose::from_halves(Bend { u_rad: 0.0, v_rad: 0.2 }, Bend { u_rad: 0.0, v_rad: -0.2 }, H).expect("finite pose");
        assert!(pose.overall.theta_rad() < 1e-15);
        let d = pose.lateral_displacement_m();
        // Each half is an arc of radius (h/2)/θ: x = 2·(h/2)(1 − cos θ)/θ.
        let expected = 2.0 * (H / 2.0) * (1.0 - 0.2f64.cos()) / 0.2;
        assert!((d[0] - expected).abs() < 1e-15, "{} vs {expected}", d[0]);
        let (imu_bend, imu_frame) = constant_curvature_reading(&pose.tip.rotation, H).expect("level");
        assert_eq!(imu_bend.theta_rad(), 0.0);
        assert!(imu_frame.translation.vector.x.abs() < 1e-15);
    }

    #[test]
    fn arm_tip_is_along_the_tip_axis() {
        let pose = JointPose::from_halves(Bend { u_rad: 0.0, v_rad: 0.3 }, Bend { u_rad: 0.0, v_rad: 0.3 }, H).expect("finite pose");
        let arm = pose.arm_tip_m(0.38);
        let expect = pose.tip_position_m() + 0.38 * pose.tip_axis();
        assert!((arm - expect).norm() < 1e-15);
        assert!((pose.tip_axis().x - 0.6f64.sin()).abs() < 1e-15);
    }

    fn bend_strategy() -> impl Strategy<Value = Bend> {
        (-1.5f64..1.5, -1.5f64..1.5).prop_map(|(u, v)| Bend { u_rad: u, v_rad: v })
    }

    proptest! {
        #[test]
        fn g_is_a_rigid_transform(b in bend_strategy(), s in 0.001f64..0.5) {
            let f = section_frame(b, s);
            let r = f.rotation.matrix();
            prop_assert!((r.transpose() * r - Matrix3::identity()).abs().max() < 1e-14);
            prop_assert!((r.determinant() - 1.0).abs() < 1e-14);
            // The end lies on a circular arc of length s: chord = 2 (s/θ) sin(θ/2).
            let theta = b.theta_rad();
            let chord = s * sinc(theta / 2.0);
            prop_assert!((f.translation.vector.norm() - chord).abs() < 1e-14);
        }

        #[test]
        fn frames_along_a_section_compose(b in bend_strategy(), s1 in 0.001f64..0.1, s2 in 0.001f64..0.1) {
            // Constant curvature: the frame at s1 + s2 is the frame at s1 followed by s2.
            let hs = s1 + s2;
            let whole = frame_along(b, hs, hs);
            let parts = frame_along(b, hs, s1) * section_frame(b.scaled(s2 / hs), s2);
            prop_assert!((whole.to_homogeneous() - parts.to_homogeneous()).abs().max() < 1e-14);
        }

        #[test]
        fn orientation_round_trips_through_u_v(b in bend_strategy()) {
            let (back, twist) = bend_from_rotation(&bend_rotation(b)).expect("theta < pi");
            prop_assert!((back.u_rad - b.u_rad).abs() < 1e-12);
            prop_assert!((back.v_rad - b.v_rad).abs() < 1e-12);
            prop_assert!(twist.abs() < 1e-12);
        }

        #[test]
        fn twist_is_separated(b in bend_strategy(), psi in -3.0f64..3.0) {
            let r = bend_rotation(b) * Rotation3::from_axis_angle(&Vector3::z_axis(), psi);
            let (back, twist) = bend_from_rotation(&r).expect("theta < pi");
            prop_assert!((back.u_rad - b.u_rad).abs() < 1e-12);
            prop_assert!((back.v_rad - b.v_rad).abs() < 1e-12);
            prop_assert!((twist - psi).abs() < 1e-12);
        }

        #[test]
        fn theta_phi_round_trip(theta in 0.01f64..3.0, phi in -3.1f64..3.1) {
            let b = Bend::from_theta_phi(theta, phi);
            prop_assert!((b.theta_rad() - theta).abs() < 1e-14);
            prop_assert!((b.phi_rad() - phi).abs() < 1e-12);
        }
    }
}
