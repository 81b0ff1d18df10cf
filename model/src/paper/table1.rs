//! Table I: how well v_a is explained by four combinations of a half's sensors.
//!
//! The grid's θ is the whole joint's bend; the modelled half bends θ/2. That is
//! the only reading under which the paper's RMSE and R² agree with each other
//! (R² = 1 − RMSE²/Var(v_a) needs a standard deviation of v_a near 19.6°,
//! which half-bends of up to 45° give and whole bends of up to 90° do not).

use serde::Serialize;

use super::model_grid;
use crate::error::Result;
use crate::fit::{fit, term_count};
use crate::geometry::JointGeometry;
use crate::inductance::section_inductances;

/// One row of Table I.
#[derive(Debug, Clone, Serialize)]
pub struct Table1Row {
    /// The regression, as the paper writes it.
    pub regression: &'static str,
    /// Our RMSE of v_a, degrees.
    pub rmse_deg: f64,
    /// Our R².
    pub r2: f64,
    /// The paper's RMSE, degrees.
    pub paper_rmse_deg: f64,
    /// The paper's R².
    pub paper_r2: f64,
    /// Polynomial terms.
    pub terms: usize,
}

/// The four rows, in the paper's order.
#[derive(Debug, Clone, Serialize)]
pub struct Table1 {
    /// Rows 1–4.
    pub rows: Vec<Table1Row>,
    /// Rows 3 and 4 again with the 25-term tensor-product basis (every
    /// x^i y^j with i, j ≤ 4) instead of the 15 terms of total degree ≤ 4:
    /// the paper does not say which "4th-order" it meant (docs/model.md).
    pub tensor_rows: Vec<Table1Row>,
}

/// Least squares of `target` on every x^i y^j, i, j ≤ `degree`, the inputs
/// scaled to [−1, 1]: in-sample (RMSE, R²).
fn tensor_fit(x: &[f64], y: &[f64], target: &[f64], degree: u32) -> Result<(f64, f64)> {
    let scale = |c: &[f64]| {
        let (lo, hi) = c.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &v| (a.min(v), b.max(v)));
        let (mid, half) = ((hi + lo) / 2.0, ((hi - lo) / 2.0).max(f64::MIN_POSITIVE));
        c.iter().map(|v| (v - mid) / half).collect::<Vec<f64>>()
    };
    let (xs, ys) = (scale(x), scale(y));
    let k = (degree + 1) as usize;
    let a = nalgebra::DMatrix::from_fn(target.len(), k * k, |r, c| xs[r].powi((c / k) as i32) * ys[r].powi((c % k) as i32));
    let b = nalgebra::DVector::from_column_slice(target);
    let coef =
        a.clone().svd(true, true).solve(&b, 1e-13).map_err(|e| crate::error::ModelError::Dimension(format!("tensor-product fit: {e}")))?;
    let resid = a * coef - &b;
    let n = target.len() as f64;
    let mean = target.iter().sum::<f64>() / n;
    let var = target.iter().map(|t| (t - mean).powi(2)).sum::<f64>();
    Ok(((resid.norm_squared() / n).sqrt(), 1.0 - resid.norm_squared() / var))
}

/// The model's view of one half over the Table I grid.
#[derive(Debug, Clone, Default)]
pub struct GridSamples {
    /// [L1a, L2a, L3a, L4a] of each pose, henries.
    pub inductances_h: Vec<[f64; 4]>,
    /// u of the half at each pose, radians.
    pub u_rad: Vec<f64>,
    /// v of the half at each pose, radians.
    pub v_rad: Vec<f64>,
}

/// The model inductances and the half's (u, v) over the Table I grid (the half bends θ/2).
pub fn grid_samples(geometry: &JointGeometry) -> Result<GridSamples> {
    let mut out = GridSamples::default();
    for whole in model_grid() {
        let half = whole.scaled(0.5);
        out.inductances_h.push(section_inductances(geometry, half)?);
        out.u_rad.push(half.u_rad);
        out.v_rad.push(half.v_rad);
    }
    Ok(out)
}

/// Computes Table I for `geometry` (degree-4 polynomials, in-sample residuals as in the paper).
pub fn table1(geometry: &JointGeometry) -> Result<Table1> {
    geometry.validate()?;
    let GridSamples { inductances_h: l, v_rad: v, .. } = grid_samples(geometry)?;
    let col = |f: &dyn Fn(&[f64; 4]) -> f64| l.iter().map(f).collect::<Vec<f64>>();
    let l1 = col(&|x| x[0]);
    let l2 = col(&|x| x[1]);
    let d13 = col(&|x| x[0] - x[2]);
    let d24 = col(&|x| x[1] - x[3]);
    let specs: [(&'static str, Vec<&[f64]>, f64, f64); 4] = [
        ("v_a = f(L1a)", vec![&l1], 0.323, 0.999_728_6),
        ("v_a = f(L1a - L3a)", vec![&d13], 0.149, 0.999_942_1),
        ("v_a = f(L1a, L2a)", vec![&l1, &l2], 0.029, 0.999_997_9),
        ("v_a = f(L1a - L3a, L2a - L4a)", vec![&d13, &d24], 0.020, 0.999_999_0),
    ];
    let mut rows = Vec::with_capacity(4);
    let mut tensor_rows = Vec::with_capacity(2);
    for (regression, inputs, paper_rmse_deg, paper_r2) in specs.iter().skip(2) {
        let (rmse, r2) = tensor_fit(inputs[0], inputs[1], &v, 4)?;
        tensor_rows.push(Table1Row {
            regression,
            rmse_deg: rmse.to_degrees(),
            r2,
            paper_rmse_deg: *paper_rmse_deg,
            paper_r2: *paper_r2,
            terms: 25,
        });
    }
    for (regression, inputs, paper_rmse_deg, paper_r2) in specs {
        let f = fit(&inputs, &v, 4)?;
        rows.push(Table1Row {
            regression,
            rmse_deg: f.stats.rmse.to_degrees(),
            r2: f.stats.r2,
            paper_rmse_deg,
            paper_r2,
            terms: term_count(inputs.len(), 4),
        });
    }
    Ok(Table1 { rows, tensor_rows })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rows_1_to_3_are_within_25_percent_of_the_paper() {
        let t = table1(&JointGeometry::default()).expect("default geometry is valid");
        for row in &t.rows {
            eprintln!("{:35} {:.4} {:.8} (paper {} {})", row.regression, row.rmse_deg, row.r2, row.paper_rmse_deg, row.paper_r2);
        }
        for row in &t.rows[..3] {
            let rel = (row.rmse_deg - row.paper_rmse_deg).abs() / row.paper_rmse_deg;
            assert!(rel <= 0.25, "{}: {} vs paper {}", row.regression, row.rmse_deg, row.paper_rmse_deg);
        }
        assert_eq!(t.rows.iter().map(|r| r.terms).collect::<Vec<_>>(), vec![5, 5, 15, 15]);
    }

    /// Why row 4 does worse than row 3 (docs/model.md): the mirror symmetries of a
    /// section give L3(u, v) = L1(u, −v) and L4(u, v) = L2(−u, v), so d13 = L1 − L3
    /// is odd in v and even in u, d24 odd in u and even in v, and v must be odd
    /// in d13 and even in d24. Of the 15 degree-4 terms only d13, d13³ and
    /// d13·d24² have that parity: the other 12 can only fit nothing. A
    /// least-squares fit on those three alone leaves the same residual.
    #[test]
    fn row4_is_held_back_by_parity_in_either_basis() {
        let g = JointGeometry::default();
        let GridSamples { inductances_h: l, v_rad: v, .. } = grid_samples(&g).expect("valid");
        let n = l.len();
        let scale = l.iter().map(|x| (x[0] - x[2]).abs()).fold(0.0, f64::max);
        let cols = |x: &[f64; 4]| {
            let (a, b) = ((x[0] - x[2]) / scale, (x[1] - x[3]) / scale);
            [a, a * a * a, a * b * b]
        };
        let a = nalgebra::DMatrix::from_fn(n, 3, |i, j| cols(&l[i])[j]);
        let y = nalgebra::DVector::from_column_slice(&v);
        let c = a.clone().svd(true, true).solve(&y, 1e-14).expect("full rank");
        let rmse3 = ((a * c - &y).norm_squared() / n as f64).sqrt().to_degrees();
        let t = table1(&g).expect("valid");
        let rmse15 = t.rows[3].rmse_deg;
        assert!(((rmse3 - rmse15) / rmse15).abs() < 1e-3, "3 odd terms {rmse3} vs 15 terms {rmse15}");
        // The 25-term tensor basis has six terms of that parity (d13 and d13³
        // times 1, d24², d24⁴): it does better than the 15, and exactly as
        // well as those six alone.
        let six = |x: &[f64; 4]| {
            let (a, b) = ((x[0] - x[2]) / scale, (x[1] - x[3]) / scale);
            [a, a.powi(3), a * b * b, a.powi(3) * b * b, a * b.powi(4), a.powi(3) * b.powi(4)]
        };
        let a6 = nalgebra::DMatrix::from_fn(n, 6, |i, j| six(&l[i])[j]);
        let c6 = a6.clone().svd(true, true).solve(&y, 1e-14).expect("full rank");
        let rmse6 = ((a6 * c6 - &y).norm_squared() / n as f64).sqrt().to_degrees();
        let rmse25 = t.tensor_rows[1].rmse_deg;
        assert!(rmse25 < rmse15, "25 tensor terms {rmse25} vs 15 terms {rmse15}");
        assert!(((rmse6 - rmse25) / rmse25).abs() < 1e-3, "6 odd terms {rmse6} vs 25 tensor terms {rmse25}");
        // And the symmetry itself holds in the model.
        let b = crate::kinematics::Bend { u_rad: 0.17, v_rad: 0.29 };
        let p = section_inductances(&g, b).expect("valid");
        let m = section_inductances(&g, crate::kinematics::Bend { u_rad: 0.17, v_rad: -0.29 }).expect("valid");
        assert!(((p[2] - m[0]) / p[2]).abs() < 1e-12);
    }
}
