//! Non-uniform curvature: the guided-cantilever shape of Section III-D.
//!
//! The central cable, fixed at the base and guided (no rotation) at the tip,
//! deflected by d towards bellows 1 (+x), follows Eq. 13:
//! x(z) = d z² (3l − 2z) / l³. The printed "j³" is l³ (it is the only reading
//! for which x(l) = d and x′(l) = 0). l, the z-distance between the ends, is
//! chosen so that the cable keeps its length h. Coils lie in the cable's
//! normal planes, offset b along the in-plane normal towards their bellows.

use nalgebra::Vector3;

use crate::error::{ModelError, Result, finite, positive};
use crate::inductance::{Loop, bellows_direction};

/// 8-point Gauss–Legendre nodes and weights on [−1, 1].
const GL8: [(f64, f64); 8] = [
    (-0.960_289_856_497_536_3, 0.101_228_536_290_376_26),
    (-0.796_666_477_413_626_7, 0.222_381_034_453_374_47),
    (-0.525_532_409_916_329, 0.313_706_645_877_887),
    (-0.183_434_642_495_65, 0.362_683_783_378_362),
    (0.183_434_642_495_65, 0.362_683_783_378_362),
    (0.525_532_409_916_329, 0.313_706_645_877_887),
    (0.796_666_477_413_626_7, 0.222_381_034_453_374_47),
    (0.960_289_856_497_536_3, 0.101_228_536_290_376_26),
];

/// The deflected cable: tip displaced by `d_m` along +x, no tip rotation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GuidedCantilever {
    /// Lateral tip displacement d, metres.
    pub d_m: f64,
    /// Cable length h, metres.
    pub h_m: f64,
    /// z-distance between the ends, metres, solved so that the arc length is h.
    pub l_m: f64,
}

impl GuidedCantilever {
    /// Solves for l given d and h (bisection on the arc length, to 1e-15 m).
    pub fn new(d_m: f64, h_m: f64) -> Result<Self> {
        finite("lateral displacement d", d_m)?;
        positive("cable length h", h_m)?;
        if d_m.abs() >= 0.5 * h_m {
            return Err(ModelError::OutOfRange { what: "lateral displacement d (m)", value: d_m, min: -0.5 * h_m, max: 0.5 * h_m });
        }
        let mut lo = (h_m * h_m - d_m * d_m).sqrt() * 0.5; // arc ≥ chord, so l is between these
        let mut hi = h_m;
        for _ in 0..200 {
            let mid = 0.5 * (lo + hi);
            let s = GuidedCantilever { d_m, h_m, l_m: mid }.arc_length_to(mid);
            if s > h_m {
                hi = mid
            } else {
                lo = mid
            }
            if hi - lo < 1e-16 {
                break;
            }
        }
        Ok(GuidedCantilever { d_m, h_m, l_m: 0.5 * (lo + hi) })
    }

    /// x(z) of Eq. 13.
    pub fn x(&self, z: f64) -> f64 {
        self.d_m * z * z * (3.0 * self.l_m - 2.0 * z) / self.l_m.powi(3)
    }

    /// dx/dz.
    pub fn slope(&self, z: f64) -> f64 {
        6.0 * self.d_m * z * (self.l_m - z) / self.l_m.powi(3)
    }

    /// Arc length of the cable from z = 0 to `z` (composite Gauss–Legendre).
    pub fn arc_length_to(&self, z: f64) -> f64 {
        let panels = 16;
        let w = z / f64::from(panels);
        let mut s = 0.0;
        for p in 0..panels {
            let mid = (f64::from(p) + 0.5) * w;
            for (x, wt) in GL8 {
                let zz = mid + 0.5 * w * x;
                s += 0.5 * w * wt * (1.0 + self.slope(zz).powi(2)).sqrt();
            }
        }
        s
    }

    /// The height z at which the arc length from the base is `s_m`.
    pub fn z_at_arc(&self, s_m: f64) -> f64 {
        let (mut lo, mut hi) = (0.0, self.l_m.max(s_m));
        for _ in 0..200 {
            let mid = 0.5 * (lo + hi);
            if self.arc_length_to(mid) > s_m {
                hi = mid
            } else {
                lo = mid
            }
            if hi - lo < 1e-16 {
                break;
            }
        }
        0.5 * (lo + hi)
    }

    /// Point and unit tangent of the cable at arc length `s_m`.
    pub fn point_and_tangent(&self, s_m: f64) -> (Vector3<f64>, Vector3<f64>) {
        let z = self.z_at_arc(s_m);
        let k = self.slope(z);
        let t = Vector3::new(k, 0.0, 1.0) / (1.0 + k * k).sqrt();
        (Vector3::new(self.x(z), 0.0, z), t)
    }

    /// The coil on bellows `bellows` in the cable's normal plane at arc length `s_m`.
    ///
    /// The deflection is planar (xz), so the cross-section frame is the base
    /// frame rotated about y by the cable's slope angle.
    pub fn coil(&self, s_m: f64, bellows_offset_m: f64, bellows: usize, radius_m: f64) -> Result<Loop> {
        let (p, t) = self.point_and_tangent(s_m);
        let dir = bellows_direction(bellows)?;
        // In-plane normal: local x = (t_z, 0, −t_x); local y is the base y.
        let local_x = Vector3::new(t.z, 0.0, -t.x);
        let offset = dir.x * local_x + dir.y * Vector3::y();
        Ok(Loop { centre_m: p + bellows_offset_m * offset, normal: t, radius_m })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn eq13_meets_its_end_conditions() {
        let c = GuidedCantilever::new(0.02, 0.197).expect("valid");
        assert!((c.x(c.l_m) - 0.02).abs() < 1e-15);
        assert!(c.slope(c.l_m).abs() < 1e-15 && c.slope(0.0) == 0.0);
        assert!((c.arc_length_to(c.l_m) - 0.197).abs() < 1e-13);
        assert!(c.l_m < 0.197 && c.l_m > 0.19, "{}", c.l_m);
    }

    #[test]
    fn straight_cable_is_the_z_axis() {
        let c = GuidedCantilever::new(0.0, 0.197).expect("valid");
        assert!((c.l_m - 0.197).abs() < 1e-13);
        let (p, t) = c.point_and_tangent(0.1);
        assert!((p - Vector3::new(0.0, 0.0, 0.1)).norm() < 1e-13);
        assert!((t - Vector3::z()).norm() < 1e-15);
    }

    #[test]
    fn arc_length_is_exact_for_a_known_case() {
        // Compare against a fine trapezoid on the same integrand.
        let c = GuidedCantilever::new(0.03, 0.2).expect("valid");
        let n = 200_000;
        let h = c.l_m / n as f64;
        let mut s = 0.0;
        for i in 0..n {
            let z0 = i as f64 * h;
            s += 0.5 * h * ((1.0 + c.slope(z0).powi(2)).sqrt() + (1.0 + c.slope(z0 + h).powi(2)).sqrt());
        }
        assert!((s - 0.2).abs() < 1e-10, "{s}");
    }

    #[test]
    fn coils_sit_in_normal_planes() {
        let c = GuidedCantilever::new(0.02, 0.197).expect("valid");
        let l = c.coil(0.05, 0.049, 1, 0.0245).expect("valid");
        let (p, t) = c.point_and_tangent(0.05);
        assert!(((l.centre_m - p).norm() - 0.049).abs() < 1e-15);
        assert!((l.centre_m - p).dot(&t).abs() < 1e-15);
        assert!(l.centre_m.x > p.x, "bellows 1 is on the +x side");
        assert!(GuidedCantilever::new(0.2, 0.197).is_err());
    }
}
