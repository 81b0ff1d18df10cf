//! Complete elliptic integrals by the arithmetic–geometric mean.
//!
//! Parameter convention: `m = k²` (as in Abramowitz & Stegun 17.3), so
//! K(m) = ∫₀^{π/2} dφ / √(1 − m sin²φ).

/// The AGM stops once c_n ≤ AGM_STOP·a_n: the limit is then within
/// c_n²/(4a) ≤ 2.5e-19·a of a_{n+1}, and the terms left out of Σ 2^{n−1}c_n²
/// are smaller still, so one square-root round is saved at no cost in accuracy.
const AGM_STOP: f64 = 1e-9;

/// K(m) and the cancellation-free combination G(m) = [(1 − m/2)K(m) − E(m)] / m².
///
/// G is what the vector potential of a circular loop needs (see
/// [`super::mutual`]); computing it as the difference of K and E would lose
/// all digits for small m (distant or off-axis points), so it is accumulated
/// directly from the AGM sequence: (1 − m/2)K − E = K·Σ_{n≥1} 2^{n−1} c_n².
/// c₁ = (1 − √(1 − m))/2 cancels when m is small; it is computed as
/// m / (2(1 + √(1 − m))). For m ≥ 1e-3 the later c_{n+1} = (a_n − b_n)/2 are
/// taken by subtraction: their absolute error ε enters the sum as ε²/m² ≤
/// 1e-26, and the loop, latency-bound on its square root, needs no division.
/// Below that the noise would dominate the tiny c_n, and the exact recursion
/// c_{n+1} = c_n² / (4 a_{n+1}) is used instead.
/// G(0) = π/32. Valid for 0 ≤ m < 1; K diverges (logarithmically) as m → 1.
#[inline]
pub fn k_and_g(m: f64) -> (f64, f64) {
    debug_assert!((0.0..1.0).contains(&m), "m = {m}");
    if m < 1e-3 {
        return k_and_g_small(m);
    }
    let b0 = (1.0 - m).sqrt();
    // c_1 / m, exactly: c_1 = (1 − b0)/2 = m / (2 (1 + b0)).
    let c1_over_m = 0.5 / (1.0 + b0);
    let mut a = 0.5 * (1.0 + b0);
    let mut b = b0.sqrt();
    // Σ_{n≥2} 2^{n−1} c_n², with the n = 1 term added in scaled form at the end.
    let mut rest = 0.0;
    let mut pow2 = 1.0;
    // Quadratic convergence: ≤ 6 rounds for m ≤ 0.9999.
    for _ in 0..40 {
        let c = 0.5 * (a - b);
        pow2 *= 2.0;
        rest += pow2 * c * c;
        let a_next = 0.5 * (a + b);
        if c <= AGM_STOP * a {
            // The limit lies within c²/(4a) ≤ 2.5e-19·a of the next mean.
            a = a_next;
            break;
        }
        b = (a * b).sqrt();
        a = a_next;
    }
    let k = std::f64::consts::FRAC_PI_2 / a;
    let sum_over_m2 = c1_over_m * c1_over_m + if m > 0.0 { rest / (m * m) } else { 0.0 };
    (k, k * sum_over_m2)
}

/// [`k_and_g`] of four parameters at once, in lockstep.
///
/// The AGM is a chain of dependent square roots; four independent chains
/// interleave on one core and finish in little more than the time of one.
/// Lanes below the small-m switch take the exact scalar path.
#[inline]
pub fn k_and_g_x4(m: [f64; 4]) -> [(f64, f64); 4] {
    if m.iter().any(|&x| x < 1e-3) {
        return m.map(k_and_g);
    }
    let b0 = m.map(|x| (1.0 - x).sqrt());
    let c1_over_m = b0.map(|b| 0.5 / (1.0 + b));
    let mut a = b0.map(|b| 0.5 * (1.0 + b));
    let mut b = b0.map(f64::sqrt);
    let mut rest = [0.0; 4];
    let mut pow2 = 1.0;
    for _ in 0..40 {
        let mut done = true;
        for i in 0..4 {
            let c = 0.5 * (a[i] - b[i]);
            done &= c <= AGM_STOP * a[i];
            rest[i] += 2.0 * pow2 * c * c;
            let a_next = 0.5 * (a[i] + b[i]);
            b[i] = (a[i] * b[i]).sqrt();
            a[i] = a_next;
        }
        pow2 *= 2.0;
        if done {
            // Every lane's limit is within 2.5e-19 of its mean a (see k_and_g);
            // lanes that converged earlier only repeated their limit.
            break;
        }
    }
    let mut out = [(0.0, 0.0); 4];
    for i in 0..4 {
        let k = std::f64::consts::FRAC_PI_2 / a[i];
        out[i] = (k, k * (c1_over_m[i] * c1_over_m[i] + rest[i] / (m[i] * m[i])));
    }
    out
}

/// [`k_and_g`] for small m, where every c_n is tiny: ĉ_n = c_n / m by the
/// subtraction-free recursion ĉ_{n+1} = c_n ĉ_n / (4 a_{n+1}).
fn k_and_g_small(m: f64) -> (f64, f64) {
    let mut a = 1.0f64;
    let mut b = (1.0 - m).sqrt();
    let mut a_next = 0.5 * (a + b);
    let mut c_hat = 0.25 / a_next; // c_1 = c_0² / (4 a_1) with c_0² = m
    b = (a * b).sqrt();
    a = a_next;
    let mut pow2 = 1.0; // 2^{n−1} for n = 1
    let mut sum = pow2 * c_hat * c_hat;
    for _ in 0..40 {
        if (a - b).abs() <= 1e-16 * a {
            break;
        }
        a_next = 0.5 * (a + b);
        let c = c_hat * m;
        c_hat = c * c_hat / (4.0 * a_next);
        b = (a * b).sqrt();
        a = a_next;
        pow2 *= 2.0;
        sum += pow2 * c_hat * c_hat;
    }
    let k = std::f64::consts::FRAC_PI_2 / a;
    (k, k * sum)
}

/// K(m) and E(m).
pub fn k_and_e(m: f64) -> (f64, f64) {
    let (k, g) = k_and_g(m);
    // E = (1 − m/2)K − m²G.
    (k, (1.0 - 0.5 * m) * k - m * m * g)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::PI;

    /// K and E by brute-force Gauss–Chebyshev-free midpoint quadrature of the
    /// defining integrals (smooth for m < 1, so the midpoint rule converges fast).
    fn reference(m: f64) -> (f64, f64) {
        let n = 200_000;
        let h = PI / 2.0 / n as f64;
        let (mut k, mut e) = (0.0, 0.0);
        for i in 0..n {
            let s = ((i as f64 + 0.5) * h).sin();
            let w = (1.0 - m * s * s).sqrt();
            k += h / w;
            e += h * w;
        }
        (k, e)
    }

    #[test]
    fn known_values() {
        let (k, e) = k_and_e(0.0);
        assert!((k - PI / 2.0).abs() < 1e-16 && (e - PI / 2.0).abs() < 1e-16);
        // A&S Table 17.1: K(0.5) = 1.854074677301372, E(0.5) = 1.350643881047675.
        let (k, e) = k_and_e(0.5);
        assert!((k - 1.854_074_677_301_372).abs() < 1e-15, "{k}");
        assert!((e - 1.350_643_881_047_675).abs() < 1e-15, "{e}");
    }

    #[test]
    fn agrees_with_quadrature() {
        for &m in &[1e-6, 0.01, 0.3, 0.7, 0.9, 0.99] {
            let (k, e) = k_and_e(m);
            let (kr, er) = reference(m);
            assert!(((k - kr) / kr).abs() < 1e-9, "K({m}) {k} vs {kr}");
            assert!(((e - er) / er).abs() < 1e-9, "E({m}) {e} vs {er}");
        }
    }

    #[test]
    fn lockstep_lanes_equal_the_scalar() {
        for m in [[0.5, 0.97, 0.2, 0.9999], [1e-4, 0.3, 0.6, 0.99], [0.002, 0.002, 0.5, 0.5]] {
            let x4 = k_and_g_x4(m);
            for i in 0..4 {
                let s = k_and_g(m[i]);
                assert!(((x4[i].0 - s.0) / s.0).abs() < 1e-15 && ((x4[i].1 - s.1) / s.1).abs() < 1e-14, "m {}", m[i]);
            }
        }
    }

    #[test]
    fn both_branches_agree_at_the_switch() {
        for &m in &[0.9e-3, 0.99e-3, 1.01e-3, 1.1e-3, 0.01] {
            let fast = k_and_g(m);
            let exact = k_and_g_small(m);
            assert!(((fast.0 - exact.0) / exact.0).abs() < 1e-15, "K({m})");
            assert!(((fast.1 - exact.1) / exact.1).abs() < 1e-13, "G({m}): {} vs {}", fast.1, exact.1);
        }
    }

    #[test]
    fn g_is_accurate_where_the_difference_cancels() {
        assert!((k_and_g(0.0).1 - PI / 32.0).abs() < 1e-17);
        // Series: G(m) = π/32 · (1 + 3m/4 + ...) from the Maclaurin series of K and E.
        for &m in &[1e-12, 1e-8, 1e-5, 5e-4] {
            let g = k_and_g(m).1;
            let series = PI / 32.0 * (1.0 + 0.75 * m);
            assert!(((g - series) / series).abs() < 1e-10 + m * m * 10.0, "G({m}) {g} vs {series}");
        }
        // Where the difference does not cancel, both forms agree.
        for &m in &[0.2, 0.6, 0.95] {
            let (k, e) = k_and_e(m);
            let direct = ((1.0 - m / 2.0) * k - e) / (m * m);
            assert!(((k_and_g(m).1 - direct) / direct).abs() < 1e-13, "G({m})");
        }
    }
}
