//! Reproductions of the paper's model results (Section III): Table I, Table II
//! and Fig. 6, computed from the geometry alone — nothing here is tuned to
//! the paper's numbers, which are carried beside ours only for comparison.

pub mod table1;
pub mod table2;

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

#[cfg(test)]
mod tests {
    use super::*;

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
