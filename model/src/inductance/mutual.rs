//! Mutual inductance of two circular filaments in any relative pose.
//!
//! Three methods, used to check one another:
//! - [`mutual_fast`]: a single integral over loop B of the closed-form vector
//!   potential of loop A (the approach of Babič et al., IEEE Trans. Magn.
//!   46(9), 2010), evaluated by the periodic trapezoidal rule, which converges
//!   exponentially for this smooth periodic integrand. Production path.
//! - [`mutual_neumann`]: the Neumann double integral of Eq. 7, by a doubly
//!   periodic trapezoidal rule refined until it converges. Reference path.
//! - [`mutual_coaxial_maxwell`]: Maxwell's closed form for coaxial loops.
//!
//! Sign: current runs right-handed about each loop's normal, so flipping one
//! normal flips the sign of M.

use nalgebra::Vector3;

use super::elliptic::{k_and_g, k_and_g_x4};
use crate::error::{ModelError, Result, finite, positive};

/// Magnetic permeability of free space, H/m (the paper's μ ≈ 4π·10⁻⁷ for plastic and air).
pub const MU0: f64 = 4.0e-7 * std::f64::consts::PI;

/// A circular current filament: centre, unit normal, radius.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Loop {
    /// Centre, metres.
    pub centre_m: Vector3<f64>,
    /// Unit normal; current circulates right-handed about it.
    pub normal: Vector3<f64>,
    /// Radius, metres.
    pub radius_m: f64,
}

impl Loop {
    /// A loop, validated: finite centre, unit normal (to 1e-9), positive radius.
    pub fn new(centre_m: Vector3<f64>, normal: Vector3<f64>, radius_m: f64) -> Result<Self> {
        let l = Loop { centre_m, normal, radius_m };
        l.validate()?;
        Ok(l)
    }

    /// Checks the loop (the fields are public, so a loop may be built without [`Loop::new`]).
    pub fn validate(&self) -> Result<()> {
        let c = self.centre_m;
        for (what, v) in [("loop centre x", c.x), ("loop centre y", c.y), ("loop centre z", c.z)] {
            finite(what, v)?;
        }
        for v in self.normal.iter() {
            finite("loop normal component", *v)?;
        }
        let norm = self.normal.norm();
        if (norm - 1.0).abs() > 1e-9 {
            return Err(ModelError::NotUnit { what: "loop normal", norm });
        }
        positive("loop radius", self.radius_m)?;
        Ok(())
    }

    /// Two unit vectors (e1, e2) spanning the loop's plane with e1 × e2 = normal,
    /// so that p(t) = c + r(cos t·e1 + sin t·e2) runs right-handed about the normal.
    pub fn basis(&self) -> (Vector3<f64>, Vector3<f64>) {
        let n = self.normal;
        // Pick the coordinate axis least aligned with n for a well-conditioned cross product.
        let helper = if n.x.abs() <= n.y.abs() && n.x.abs() <= n.z.abs() {
            Vector3::x()
        } else if n.y.abs() <= n.z.abs() {
            Vector3::y()
        } else {
            Vector3::z()
        };
        let e1 = n.cross(&helper).normalize();
        let e2 = n.cross(&e1);
        (e1, e2)
    }
}

/// Relative tolerance the adaptive integrals refine to: the change between two
/// successive refinements. The trapezoidal rule on a periodic analytic
/// integrand converges exponentially, so the result once this is reached is
/// far more accurate than the tolerance itself.
const REL_TOL: f64 = 1e-13;

/// Most trapezoid points on loop B for the fast method before giving up.
const FAST_MAX_POINTS: usize = 1 << 16;

/// Points of the first trapezoid level of the fast method.
const FAST_START_POINTS: usize = 8;

/// Refinement tolerance of the section evaluation, which runs for both halves
/// of the joint on every simulated sample: the change between the last two
/// levels, whose square bounds the error (see [`mutual_fast_with`]). A test
/// holds the resulting circuit inductances to 1e-9 of the Neumann integral.
pub const SECTION_REL_TOL: f64 = 1e-7;

/// M between loops `a` and `b` (henries) by the single-integral method.
///
/// The vector potential of loop A (radius R, unit current) at a point at
/// cylindrical distance ρ from its axis and height z above its plane is
/// A_φ = (μ0/πk)·√(R/ρ)·[(1 − k²/2)K − E], k² = 4Rρ / ((R + ρ)² + z²).
/// With G(m) = [(1 − m/2)K − E]/m² this becomes
/// A_φ/ρ = (8 μ0 R² / π)·G(m) / D^{3/2}, D = (R + ρ)² + z², which is regular
/// on the axis (ρ = 0). M = ∮_B A·dl = ∫₀^{2π} (A_φ/ρ)·((n_A × ρ⃗)·p′(t)) dt.
pub fn mutual_fast(a: &Loop, b: &Loop) -> Result<f64> {
    Ok(mutual_fast_with(a, b, None, REL_TOL)?.0)
}

/// [`mutual_fast`] with an optional mirror plane and a refinement tolerance,
/// returning M and the number of integrand evaluations spent.
///
/// `rel_tol` bounds the relative change between the last two trapezoid
/// levels. The periodic trapezoidal rule's error falls like ρ^N, so the error
/// of the finer level is of the order of the square of that change: a
/// tolerance of 1e-7 leaves errors near 1e-14 ([`SECTION_REL_TOL`]).
///
/// `mirror_normal`, if given, is the unit normal of a plane through both
/// centres that contains both loop normals. Reflection in it maps each loop
/// onto itself (reversing its circulation), so the integrand is even about the
/// point of loop B in that plane and half the trapezoid points are redundant.
/// Every pair of coils on one bellows of a constant-curvature section has
/// such a plane: the one normal to the bending axis.
pub fn mutual_fast_with(a: &Loop, b: &Loop, mirror_normal: Option<Vector3<f64>>, rel_tol: f64) -> Result<(f64, usize)> {
    a.validate()?;
    b.validate()?;
    let (e1, e2) = match mirror_normal {
        Some(m) => {
            let e1 = m.cross(&b.normal);
            let norm = e1.norm();
            if (norm - 1.0).abs() > 1e-9 || m.dot(&(b.centre_m - a.centre_m)).abs() > 1e-9 * b.radius_m || m.dot(&a.normal).abs() > 1e-9 {
                return Err(ModelError::Geometry("mirror plane does not contain both loop axes".into()));
            }
            (e1 / norm, b.normal.cross(&(e1 / norm)))
        }
        None => b.basis(),
    };
    let integrand = Integrand::new(a, b, e1, e2);
    let scale = 8.0 * MU0 * a.radius_m * a.radius_m / std::f64::consts::PI;
    let symmetric = mirror_normal.is_some();
    let mut n = FAST_START_POINTS;
    let mut evaluations = 0;
    // Trapezoid sum over t_i = 2πi/n. With the mirror, f(t) = f(−t): the
    // points i = 0 and n/2 count once and those in between twice.
    let tau = std::f64::consts::TAU;
    // Node i of 2n (the midpoints of level n are the odd nodes of level 2n).
    let node = |i: usize, of: usize| node_sin_cos(i, of);
    let mut sum = if symmetric {
        let interior = (1..n / 2).map(|i| (node(i, n), 2.0));
        integrand.sum([(node(0, n), 1.0), (node(n / 2, n), 1.0)].into_iter().chain(interior))?
    } else {
        integrand.sum((0..n).map(|i| (node(i, n), 1.0)))?
    };
    evaluations += if symmetric { n / 2 + 1 } else { n };
    let mut estimate = scale * sum * tau / n as f64;
    loop {
        // Refine: the new level's points are the midpoints of the old.
        let (count, weight) = if symmetric { (n / 2, 2.0) } else { (n, 1.0) };
        sum += integrand.sum((0..count).map(|i| (node(2 * i + 1, 2 * n), weight)))?;
        evaluations += count;
        n *= 2;
        let refined = scale * sum * std::f64::consts::TAU / n as f64;
        let change = (refined - estimate).abs();
        if change <= rel_tol * refined.abs() || change <= 1e-24 {
            return Ok((refined, evaluations));
        }
        if n >= FAST_MAX_POINTS {
            return Err(ModelError::NoConvergence {
                what: "mutual inductance (fast)",
                evaluations,
                last_change: change / refined.abs().max(1e-300),
            });
        }
        estimate = refined;
    }
}

/// Nodes per turn held in the sine table: levels up to this many points read
/// it, finer ones (only for loops nearly touching) compute sin_cos.
const NODE_TABLE: usize = 256;

/// (sin, cos) of 2π·i/n, from a table computed once where n divides [`NODE_TABLE`].
fn node_sin_cos(i: usize, n: usize) -> (f64, f64) {
    static TABLE: std::sync::OnceLock<Vec<(f64, f64)>> = std::sync::OnceLock::new();
    if n <= NODE_TABLE && NODE_TABLE.is_multiple_of(n) {
        let table =
            TABLE.get_or_init(|| (0..NODE_TABLE).map(|k| (std::f64::consts::TAU * k as f64 / NODE_TABLE as f64).sin_cos()).collect());
        table[(i * (NODE_TABLE / n)) % NODE_TABLE]
    } else {
        (std::f64::consts::TAU * i as f64 / n as f64).sin_cos()
    }
}

/// The integrand of [`mutual_fast_with`], (A_φ/ρ)/(8μ0R²/π) · (n_A × ρ⃗)·p′(t),
/// for points p(t) = c_B + r_B(cos t·e1 + sin t·e2) of loop B.
struct Integrand {
    offset: Vector3<f64>,
    e1: Vector3<f64>,
    e2: Vector3<f64>,
    na: Vector3<f64>,
    ra: f64,
}

impl Integrand {
    fn new(a: &Loop, b: &Loop, e1: Vector3<f64>, e2: Vector3<f64>) -> Self {
        Integrand { offset: b.centre_m - a.centre_m, e1: b.radius_m * e1, e2: b.radius_m * e2, na: a.normal, ra: a.radius_m }
    }

    /// The geometric part at the point with (sin t, cos t):
    /// (1 − m, 1/D^{3/2} · (n_A × ρ⃗)·p′, distance to loop A).
    #[inline]
    fn geometry(&self, (s, c): (f64, f64)) -> (f64, f64, f64) {
        let d = self.offset + c * self.e1 + s * self.e2;
        let tangent = c * self.e2 - s * self.e1;
        let z = d.dot(&self.na);
        let rho_vec = d - z * self.na;
        let rho = rho_vec.norm();
        let dsum = (self.ra + rho) * (self.ra + rho) + z * z;
        // 1 − m = ((R − ρ)² + z²)/D, computed without cancellation.
        let gap2 = (self.ra - rho) * (self.ra - rho) + z * z;
        (gap2 / dsum, self.na.cross(&rho_vec).dot(&tangent) / (dsum * dsum.sqrt()), gap2.sqrt())
    }

    /// Σ weight·f(t) over the points ((sin t, cos t), weight), four at a time.
    fn sum(&self, points: impl Iterator<Item = ((f64, f64), f64)>) -> Result<f64> {
        let mut total = 0.0;
        let mut m = [0.5; 4];
        let mut factor = [0.0; 4];
        let mut lanes = 0;
        for (t, w) in points {
            let (one_minus_m, f, distance) = self.geometry(t);
            if one_minus_m < 1e-14 {
                return Err(ModelError::LoopsTooClose { distance_m: distance });
            }
            m[lanes] = (1.0 - one_minus_m).max(0.0);
            factor[lanes] = w * f;
            lanes += 1;
            if lanes == 4 {
                total += Self::reduce(&m, &factor);
                lanes = 0;
            }
        }
        if lanes > 0 {
            // Unused lanes get factor 0 and a harmless m.
            for i in lanes..4 {
                m[i] = 0.5;
                factor[i] = 0.0;
            }
            total += Self::reduce(&m, &factor);
        }
        Ok(total)
    }

    #[inline]
    fn reduce(m: &[f64; 4], factor: &[f64; 4]) -> f64 {
        let kg = k_and_g_x4(*m);
        (0..4).map(|i| factor[i] * kg[i].1).sum()
    }
}

/// Options for the Neumann reference integral.
#[derive(Debug, Clone, Copy)]
pub struct NeumannOptions {
    /// Relative change between refinements at which to stop.
    pub rel_tol: f64,
    /// Most points per loop (the work is the square of this).
    pub max_points: usize,
}

impl Default for NeumannOptions {
    fn default() -> Self {
        NeumannOptions { rel_tol: 1e-12, max_points: 1 << 13 }
    }
}

/// M by the Neumann double integral (Eq. 7) on an N×N periodic trapezoid grid.
/// Returns the value and the number of points per loop it converged at.
pub fn mutual_neumann(a: &Loop, b: &Loop, opts: NeumannOptions) -> Result<(f64, usize)> {
    a.validate()?;
    b.validate()?;
    let mut n = 32;
    let mut prev = neumann_fixed(a, b, n)?;
    loop {
        n *= 2;
        let cur = neumann_fixed(a, b, n)?;
        let change = (cur - prev).abs();
        if change <= opts.rel_tol * cur.abs() || change <= 1e-24 {
            return Ok((cur, n));
        }
        if n >= opts.max_points {
            return Err(ModelError::NoConvergence {
                what: "mutual inductance (Neumann)",
                evaluations: n * n,
                last_change: change / cur.abs().max(1e-300),
            });
        }
        prev = cur;
    }
}

/// Eq. 7 on a fixed N×N trapezoid grid: μ0/4π ΣΣ (dC₁·dC₂)/|C₁ − C₂| Δs₁ Δs₂.
pub fn neumann_fixed(a: &Loop, b: &Loop, n: usize) -> Result<f64> {
    let points = |l: &Loop| -> Vec<(Vector3<f64>, Vector3<f64>)> {
        let (e1, e2) = l.basis();
        (0..n)
            .map(|i| {
                let t = std::f64::consts::TAU * i as f64 / n as f64;
                let (s, c) = t.sin_cos();
                (l.centre_m + l.radius_m * (c * e1 + s * e2), l.radius_m * (c * e2 - s * e1))
            })
            .collect()
    };
    let pa = points(a);
    let pb = points(b);
    let mut sum = 0.0;
    let mut closest = f64::INFINITY;
    for (ca, ta) in &pa {
        let mut row = 0.0;
        for (cb, tb) in &pb {
            let d = (ca - cb).norm();
            closest = closest.min(d);
            row += ta.dot(tb) / d;
        }
        sum += row;
    }
    // A grid point landing on the other loop means the loops intersect.
    if !sum.is_finite() || closest < 1e-12 * a.radius_m.max(b.radius_m) {
        return Err(ModelError::LoopsTooClose { distance_m: closest });
    }
    let dt = std::f64::consts::TAU / n as f64;
    Ok(MU0 / (4.0 * std::f64::consts::PI) * sum * dt * dt)
}

/// Maxwell's formula for coaxial, parallel loops of radii `r1`, `r2` a distance
/// `d` apart: M = μ0 √(r1 r2) [(2/k − k) K − (2/k) E], k² = 4 r1 r2 / ((r1 + r2)² + d²).
pub fn mutual_coaxial_maxwell(r1_m: f64, r2_m: f64, d_m: f64) -> Result<f64> {
    positive("loop radius r1", r1_m)?;
    positive("loop radius r2", r2_m)?;
    finite("axial distance", d_m)?;
    let dsum = (r1_m + r2_m).powi(2) + d_m * d_m;
    let one_minus_m = ((r1_m - r2_m).powi(2) + d_m * d_m) / dsum;
    if one_minus_m < 1e-14 {
        return Err(ModelError::LoopsTooClose { distance_m: one_minus_m.sqrt() });
    }
    let m = 1.0 - one_minus_m;
    let k = m.sqrt();
    let (_, g) = k_and_g(m);
    // (2/k − k)K − (2/k)E = (2/k)[(1 − m/2)K − E] = 2 k³ G: no cancellation for distant loops.
    Ok(MU0 * (r1_m * r2_m).sqrt() * 2.0 * k * m * g)
}

#[cfg(test)]
mod tests {
    use super::*;

    const R: f64 = 0.0245;

    fn lp(c: [f64; 3], n: [f64; 3], r: f64) -> Loop {
        let n = Vector3::from(n).normalize();
        Loop::new(Vector3::from(c), n, r).expect("valid test loop")
    }

    fn rel(a: f64, b: f64) -> f64 {
        ((a - b) / b).abs()
    }

    #[test]
    fn coaxial_maxwell_fast_and_neumann_agree() {
        for &gap in &[0.02 * R, 0.31 * R, R, 5.0 * R] {
            let a = lp([0.0, 0.0, 0.0], [0.0, 0.0, 1.0], R);
            let b = lp([0.0, 0.0, gap], [0.0, 0.0, 1.0], R);
            let maxwell = mutual_coaxial_maxwell(R, R, gap).expect("separate loops");
            let fast = mutual_fast(&a, &b).expect("converges");
            let (neu, _) = mutual_neumann(&a, &b, NeumannOptions::default()).expect("converges");
            assert!(rel(fast, maxwell) < 1e-12, "gap {gap}: fast {fast} maxwell {maxwell}");
            assert!(rel(neu, maxwell) < 1e-9, "gap {gap}: neumann {neu} maxwell {maxwell}");
        }
    }

    #[test]
    fn maxwell_matches_the_far_field_dipole_limit() {
        // Far apart, M → μ0 π r1² r2² / (2 d³).
        let d = 100.0 * R;
        let m = mutual_coaxial_maxwell(R, R, d).expect("separate");
        let dipole = MU0 * std::f64::consts::PI * R.powi(4) / (2.0 * d.powi(3));
        assert!(rel(m, dipole) < 1e-3);
    }

    /// Offset, tilted and close configurations: the fast method against the
    /// converged Neumann integral, ≤ 1e-9 relative (docs/model.md).
    #[test]
    fn general_poses_fast_matches_neumann() {
        let cases = [
            // (centre of B, normal of B, radius of B)
            ([0.01, 0.0, 0.0075], [0.0, 0.0, 1.0], R),             // offset, parallel
            ([0.0, 0.0, 0.0075], [0.1, 0.0, 1.0], R),              // tilted
            ([0.004, -0.003, 0.008], [0.05, -0.07, 1.0], 0.9 * R), // offset + tilted, other radius
            ([0.0, 0.0, 0.02 * R], [0.0, 0.0, 1.0], R),            // close: gap 0.02 r
            ([0.003, 0.0, 0.02 * R + 0.0], [0.0, 0.0, 1.0], R),    // close and offset
            ([0.05, 0.02, 0.03], [0.6, 0.0, 0.8], R),              // far, strongly tilted
            ([0.0, 0.0, 0.0], [1.0, 0.0, 0.0], 0.3 * R),           // small loop inside, perpendicular: M = 0
        ];
        let a = lp([0.0, 0.0, 0.0], [0.0, 0.0, 1.0], R);
        for (c, n, r) in cases {
            let b = lp(c, n, r);
            let fast = mutual_fast(&a, &b).expect("fast converges");
            let (neu, pts) = mutual_neumann(&a, &b, NeumannOptions::default()).expect("neumann converges");
            let scale = mutual_coaxial_maxwell(R, R, R).expect("reference scale");
            let err = (fast - neu).abs() / neu.abs().max(1e-6 * scale);
            assert!(err < 1e-9, "case {c:?} {n:?}: fast {fast:e} neumann {neu:e} ({pts} pts) rel {err:e}");
        }
    }

    #[test]
    fn reciprocity_m12_equals_m21() {
        let a = lp([0.0, 0.0, 0.0], [0.0, 0.0, 1.0], R);
        let b = lp([0.006, 0.002, 0.009], [0.08, 0.03, 1.0], 0.8 * R);
        let ab = mutual_fast(&a, &b).expect("converges");
        let ba = mutual_fast(&b, &a).expect("converges");
        assert!(rel(ab, ba) < 1e-12, "{ab} vs {ba}");
    }

    #[test]
    fn flipping_a_normal_flips_the_sign() {
        let a = lp([0.0, 0.0, 0.0], [0.0, 0.0, 1.0], R);
        let b = lp([0.002, 0.0, 0.008], [0.05, 0.0, 1.0], R);
        let flipped = Loop { normal: -b.normal, ..b };
        let m = mutual_fast(&a, &b).expect("converges");
        let mf = mutual_fast(&a, &flipped).expect("converges");
        assert!(m > 0.0);
        assert!(rel(-mf, m) < 1e-12);
        let (n1, _) = mutual_neumann(&a, &flipped, NeumannOptions::default()).expect("converges");
        assert!(rel(n1, mf) < 1e-9);
    }

    #[test]
    fn neumann_quadrature_converges() {
        // The error against Maxwell falls with each doubling, to below 1e-12.
        let gap = 0.1 * R;
        let a = lp([0.0, 0.0, 0.0], [0.0, 0.0, 1.0], R);
        let b = lp([0.0, 0.0, gap], [0.0, 0.0, 1.0], R);
        let exact = mutual_coaxial_maxwell(R, R, gap).expect("separate");
        let errs: Vec<f64> = [32, 64, 128, 256, 512].iter().map(|&n| rel(neumann_fixed(&a, &b, n).expect("separate"), exact)).collect();
        for w in errs.windows(2) {
            assert!(w[1] < w[0] || w[1] < 1e-13, "not converging: {errs:?}");
        }
        assert!(errs[0] > 1e-3, "coarse grid should be visibly off: {errs:?}");
        assert!(errs[4] < 1e-12, "fine grid should be converged: {errs:?}");
    }

    #[test]
    fn coincident_loops_are_an_error() {
        let a = lp([0.0, 0.0, 0.0], [0.0, 0.0, 1.0], R);
        assert!(matches!(mutual_fast(&a, &a), Err(ModelError::LoopsTooClose { .. })));
        assert!(mutual_coaxial_maxwell(R, R, 0.0).is_err());
    }

    #[test]
    fn bad_loops_are_rejected() {
        let c = Vector3::zeros();
        assert!(matches!(Loop::new(c, Vector3::new(0.0, 0.0, 2.0), R), Err(ModelError::NotUnit { .. })));
        assert!(matches!(Loop::new(c, Vector3::z(), 0.0), Err(ModelError::NotPositive { .. })));
        assert!(matches!(Loop::new(c, Vector3::z(), -1.0), Err(ModelError::NotPositive { .. })));
        assert!(matches!(Loop::new(Vector3::new(f64::NAN, 0.0, 0.0), Vector3::z(), R), Err(ModelError::NotFinite { .. })));
    }

    #[test]
    fn loops_built_by_hand_are_checked_too() {
        let a = lp([0.0, 0.0, 0.0], [0.0, 0.0, 1.0], R);
        let bad = Loop { centre_m: Vector3::new(0.0, f64::NAN, 0.01), ..a };
        assert!(matches!(mutual_fast(&a, &bad), Err(ModelError::NotFinite { .. })));
        assert!(matches!(mutual_neumann(&bad, &a, NeumannOptions::default()), Err(ModelError::NotFinite { .. })));
        let tiny = Loop { radius_m: 0.0, ..a };
        assert!(matches!(mutual_fast(&tiny, &a), Err(ModelError::NotPositive { .. })));
    }

    #[test]
    fn basis_is_right_handed() {
        for n in [[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.3, -0.4, 0.5], [0.0, -1.0, 0.0]] {
            let l = lp([0.0; 3], n, R);
            let (e1, e2) = l.basis();
            assert!((e1.cross(&e2) - l.normal).norm() < 1e-15);
            assert!(e1.dot(&l.normal).abs() < 1e-15);
        }
    }
}
