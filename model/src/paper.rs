//! Reproductions of the paper's model results (Section III): Table I, Table II
//! and Fig. 6, computed from the geometry alone — nothing here is tuned to
//! the paper's numbers, which are carried beside ours only for comparison.

pub mod table1;
pub mod table2;

use crate::error::{Result, positive};
use crate::inductance::MU0;
use crate::inductance::elliptic::k_and_e;
use crate::kinematics::Bend;

/// The paper's Table I/Table II grid of whole-joint bends: 22 values of φ
/// equally spaced over [0°, 343.64°] (360°·21/22) times 12 values of θ
/// equally spaced over [0°, 90°], with θ = 0 taken once (243 poses).
pub fn model_grid() -> Vec<Bend> {
    let mut grid = vec![Bend::STRAIGHT];
    for j in 1..12 {
        let theta = std::f64::consts::FRAC_PI_2 * f64::from(j) / 11.0;
        for i in 0..22 {
            let phi = std::f64::consts::TAU * f64::from(i) / 22.0;
            grid.push(Bend::from_theta_phi(theta, phi));
        }
    }
    grid
}

/// dM/dh′ of two coaxial loops of radius `r_m` a distance `h_m` apart (H/m),
/// the derivative of Maxwell's formula in closed form:
/// M = μ0 r f(k), f = (2/k − k)K − (2/k)E, k² = 4r²/(4r² + h²),
/// f′(k) = (2 − k²)E / (k²(1 − k²)) − 2K/k², dk/dh = −k³ h / (4r²).
pub fn coaxial_dm_dh(r_m: f64, h_m: f64) -> Result<f64> {
    positive("loop radius", r_m)?;
    positive("separation", h_m)?;
    let k2 = 4.0 * r_m * r_m / (4.0 * r_m * r_m + h_m * h_m);
    let k = k2.sqrt();
    let (kk, e) = k_and_e(k2);
    let df_dk = (2.0 - k2) * e / (k2 * (1.0 - k2)) - 2.0 * kk / k2;
    let dk_dh = -k2 * k * h_m / (4.0 * r_m * r_m);
    Ok(MU0 * r_m * df_dk * dk_dh)
}

/// Fig. 6 in one number: |dM/dh′| at h′ = 0.05 D over |dM/dh′| at h′ = 1 D,
/// for coaxial loops of diameter D = 1 m.
pub fn fig6_ratio() -> Result<f64> {
    let r = 0.5;
    Ok((coaxial_dm_dh(r, 0.05)? / coaxial_dm_dh(r, 1.0)?).abs())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::inductance::mutual_coaxial_maxwell;

    #[test]
    fn closed_form_derivative_matches_a_difference_of_maxwell() {
        for &h in &[0.01, 0.05, 0.3, 1.0, 3.0] {
            let step = h * 1e-4;
            let m = |x: f64| mutual_coaxial_maxwell(0.5, 0.5, x).expect("separate");
            let fd = (m(h + step) - m(h - step)) / (2.0 * step);
            let an = coaxial_dm_dh(0.5, h).expect("valid");
            assert!(((an - fd) / fd).abs() < 1e-6, "h {h}: {an} vs {fd}");
            assert!(an < 0.0, "M falls as loops separate");
        }
    }

    #[test]
    fn fig6_is_about_two_orders_of_magnitude() {
        let r = fig6_ratio().expect("valid");
        assert!((50.0..500.0).contains(&r), "{r}");
    }

    #[test]
    fn grid_has_the_papers_shape() {
        let g = model_grid();
        assert_eq!(g.len(), 243);
        let max = g.iter().map(Bend::theta_rad).fold(0.0, f64::max);
        assert!((max - std::f64::consts::FRAC_PI_2).abs() < 1e-15);
        let last_phi = g[22].phi_rad().rem_euclid(std::f64::consts::TAU).to_degrees();
        assert!((last_phi - 343.636).abs() < 1e-3, "{last_phi}");
    }
}
