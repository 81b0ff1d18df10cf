//! Complete elliptic integrals by the arithmetic–geometric mean.
//!
//! Parameter convention: `m = k²` (as in Abramowitz & Stegun 17.3), so
//! K(m) = ∫₀^{π/2} dφ / √(1 − m sin²φ).

/// K(m) and the cancellation-free combination G(m) = [(1 − m/2)K(m) − E(m)] / m².
///
/// G is what the vector potential of a circular loop needs (see
/// [`super::mutual`]); computing it as the difference of K and E would lose
/// all digits for small m (distant or off-axis points), so it is accumulated
/// directly from the AGM sequence: (1 − m/2)K − E = K·Σ_{n≥1} 2^{n−1} c_n²,
/// with c_{n+1} = c_n² / (4 a_{n+1}), an exact identity with no subtraction.
/// G(0) = π/32. Valid for 0 ≤ m < 1; K diverges (logarithmically) as m → 1.
pub fn k_and_g(m: f64) -> (f64, f64) {
    debug_assert!((0.0..1.0).contains(&m), "m = {m}");
    let mut a = 1.0f64;
    let mut b = (1.0 - m).sqrt();
    // ĉ_n = c_n / m, so that Σ 2^{n−1} ĉ_n² = [(1 − m/2)K − E] / (K m²).
    let mut a_next = 0.5 * (a + b);
    let mut c_hat = 0.25 / a_next; // c_1 = c_0² / (4 a_1) with c_0² = m
    b = (a * b).sqrt();
    a = a_next;
    let mut pow2 = 1.0; // 2^{n−1} for n = 1
    let mut sum = pow2 * c_hat * c_hat;
    // Quadratic convergence: ≤ 6 rounds for m ≤ 0.9999.
    for _ in 0..40 {
        if (a - b).abs() <= 1e-16 * a {
            break;
        }
        a_next = 0.5 * (a + b);
        let c = c_hat * m; // c_n
        c_hat = c * c_hat / (4.0 * a_next); // c_{n+1}/m = c_n (c_n/m) / (4 a_{n+1})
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
    fn g_is_accurate_where_the_difference_cancels() {
        assert!((k_and_g(0.0).1 - PI / 32.0).abs() < 1e-17);
        // Series: G(m) = π/32 · (1 + 3m/4 + ...) from the Maclaurin series of K and E.
        for &m in &[1e-12, 1e-8, 1e-5] {
            let g = k_and_g(m).1;
            let series = PI / 32.0 * (1.0 + 0.75 * m);
            assert!(((g - series) / series).abs() < 1e-10 + m * m * 10.0, "G({m}) {g} vs {series}");
        }
        // Where the difference does not cancel, both forms agree.
        for &m in &[0.2, 0.6, 0.95] {
            let (k, e) = k_and_e(m);
            let direct = ((1.0 - m / 2.0) * k - e) / (m * m);
            assert!(((k_and_g(m).1 - direct) / direct).abs() < 1e-13);
        }
    }
}
