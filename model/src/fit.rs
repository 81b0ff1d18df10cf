//! Multivariate polynomial regression (the calibration maths of Section IV-A).
//!
//! A [`Polynomial`] of total degree d in n inputs has every monomial
//! x₁^e₁⋯xₙ^eₙ with Σe ≤ d (5 terms for one input at degree 4, 15 for two),
//! in graded order: 1, x, y, x², xy, y², x³, …. Each input is first mapped
//! onto [−1, 1] by the range it was fitted over, which keeps the columns of
//! the design matrix of comparable size (raw inductances near 1e-5 H raised to
//! the 4th power would otherwise span 20 orders of magnitude).
//!
//! The least-squares problem is solved by a Householder QR factorisation
//! accumulated over blocks of rows ("TSQR"): each block of samples is stacked
//! under the current R and reduced again. That never forms the normal
//! equations (which square the condition number), streams the samples once,
//! and keeps the working set in cache whatever the number of samples.

use serde::{Deserialize, Serialize};

use crate::error::{ModelError, Result};

/// The exponents of every term of a polynomial in `inputs` variables of total
/// degree ≤ `degree`, in graded lexicographic order.
pub fn exponents(inputs: usize, degree: u32) -> Vec<Vec<u32>> {
    fn compositions(total: u32, parts: usize, prefix: &mut Vec<u32>, out: &mut Vec<Vec<u32>>) {
        if parts == 1 {
            prefix.push(total);
            out.push(prefix.clone());
            prefix.pop();
            return;
        }
        for first in (0..=total).rev() {
            prefix.push(first);
            compositions(total - first, parts - 1, prefix, out);
            prefix.pop();
        }
    }
    let mut out = Vec::new();
    if inputs == 0 {
        out.push(Vec::new());
        return out;
    }
    for d in 0..=degree {
        compositions(d, inputs, &mut Vec::with_capacity(inputs), &mut out);
    }
    out
}

/// Number of terms of a polynomial in `inputs` variables of total degree `degree`: C(n + d, d).
pub fn term_count(inputs: usize, degree: u32) -> usize {
    let mut c: u64 = 1;
    for i in 1..=u64::from(degree) {
        c = c * (inputs as u64 + i) / i;
    }
    c as usize
}

/// The range of one input that a polynomial was fitted over, used to scale
/// the input onto [−1, 1] and to flag evaluations outside the fitted range.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct InputRange {
    /// Smallest value seen in the fit.
    pub min: f64,
    /// Largest value seen in the fit.
    pub max: f64,
}

impl InputRange {
    fn centre(&self) -> f64 {
        0.5 * (self.min + self.max)
    }

    fn half_width(&self) -> f64 {
        let h = 0.5 * (self.max - self.min);
        // A constant input gets unit scaling; QR then reports the term as singular.
        if h > 0.0 { h } else { 1.0 }
    }

    /// Maps a raw input onto the scaled variable (−1 … 1 inside the range).
    pub fn scale(&self, x: f64) -> f64 {
        (x - self.centre()) / self.half_width()
    }

    /// Whether `x` lies within the range widened by `margin` of its width on each side.
    pub fn contains(&self, x: f64, margin: f64) -> bool {
        let w = (self.max - self.min) * margin;
        x >= self.min - w && x <= self.max + w
    }
}

/// A polynomial in scaled inputs: y = Σ c_t Π ((x_i − centre_i)/half_i)^e_ti.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Polynomial {
    /// Total degree.
    pub degree: u32,
    /// The fitted range of each input (also its scaling).
    pub ranges: Vec<InputRange>,
    /// One coefficient per term, in the order of [`exponents`].
    pub coefficients: Vec<f64>,
}

impl Polynomial {
    /// Builds a polynomial, checking that the coefficients fit the degree and inputs.
    pub fn new(degree: u32, ranges: Vec<InputRange>, coefficients: Vec<f64>) -> Result<Self> {
        let p = Polynomial { degree, ranges, coefficients };
        p.validate()?;
        Ok(p)
    }

    /// Checks term count, finiteness and ranges; errors name the exact fault.
    pub fn validate(&self) -> Result<()> {
        let expected = term_count(self.ranges.len(), self.degree);
        if self.coefficients.len() != expected {
            return Err(ModelError::Dimension(format!(
                "a degree-{} polynomial in {} inputs has {expected} terms, got {} coefficients",
                self.degree,
                self.ranges.len(),
                self.coefficients.len()
            )));
        }
        if let Some(i) = self.coefficients.iter().position(|c| !c.is_finite()) {
            return Err(ModelError::Dimension(format!("coefficient of term {i} is {}", self.coefficients[i])));
        }
        for (i, r) in self.ranges.iter().enumerate() {
            if !r.min.is_finite() || !r.max.is_finite() || r.min > r.max {
                return Err(ModelError::Dimension(format!("input {i} has an invalid range {} to {}", r.min, r.max)));
            }
        }
        Ok(())
    }

    /// Number of inputs.
    pub fn inputs(&self) -> usize {
        self.ranges.len()
    }

    /// Evaluates the polynomial at raw inputs `x` (one per input).
    pub fn eval(&self, x: &[f64]) -> Result<f64> {
        if x.len() != self.ranges.len() {
            return Err(ModelError::Dimension(format!("polynomial takes {} inputs, got {}", self.ranges.len(), x.len())));
        }
        let mut row = vec![0.0; self.coefficients.len()];
        let scaled: Vec<f64> = x.iter().zip(&self.ranges).map(|(&xi, r)| r.scale(xi)).collect();
        design_row(&scaled, self.degree, &mut row);
        Ok(row.iter().zip(&self.coefficients).map(|(a, c)| a * c).sum())
    }

    /// Whether every input lies within its fitted range widened by `margin`.
    pub fn in_range(&self, x: &[f64], margin: f64) -> bool {
        x.len() == self.ranges.len() && x.iter().zip(&self.ranges).all(|(&xi, r)| r.contains(xi, margin))
    }
}

/// Fills `row` with the monomials of the scaled inputs, in the order of [`exponents`].
fn design_row(scaled: &[f64], degree: u32, row: &mut [f64]) {
    match scaled.len() {
        1 => {
            // 1, x, x², …
            let mut p = 1.0;
            for slot in row.iter_mut() {
                *slot = p;
                p *= scaled[0];
            }
        }
        2 => {
            // For each total degree d: x^d, x^(d−1) y, …, y^d.
            let (x, y) = (scaled[0], scaled[1]);
            let mut xp = [1.0; 16];
            let mut yp = [1.0; 16];
            let d = degree as usize;
            if d < 16 {
                for i in 1..=d {
                    xp[i] = xp[i - 1] * x;
                    yp[i] = yp[i - 1] * y;
                }
                let mut t = 0;
                for total in 0..=d {
                    for j in 0..=total {
                        row[t] = xp[total - j] * yp[j];
                        t += 1;
                    }
                }
                return;
            }
            general_row(scaled, degree, row);
        }
        _ => general_row(scaled, degree, row),
    }
}

fn general_row(scaled: &[f64], degree: u32, row: &mut [f64]) {
    for (slot, e) in row.iter_mut().zip(exponents(scaled.len(), degree)) {
        *slot = e.iter().zip(scaled).map(|(&k, &x)| x.powi(k as i32)).product();
    }
}

/// Goodness of a polynomial on a set of samples.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct FitStats {
    /// Root-mean-square residual, in the target's unit.
    pub rmse: f64,
    /// Coefficient of determination 1 − SSE/SST.
    pub r2: f64,
    /// Samples evaluated.
    pub samples: usize,
}

/// A fitted polynomial and its statistics on the data it was fitted to.
#[derive(Debug, Clone, PartialEq)]
pub struct Fit {
    /// The polynomial.
    pub polynomial: Polynomial,
    /// Its in-sample statistics.
    pub stats: FitStats,
}

/// Rows per block of the accumulated QR: 512 rows × 16 columns of f64 is 64 KiB.
const BLOCK_ROWS: usize = 512;

/// A term whose column keeps less than this fraction of its norm after
/// removing the earlier columns' span is treated as linearly dependent.
const RANK_TOL: f64 = 1e-10;

/// Least-squares fit of a total-degree-`degree` polynomial of the inputs to `target`.
///
/// `inputs` holds one slice per input variable (columns), each as long as `target`.
pub fn fit(inputs: &[&[f64]], target: &[f64], degree: u32) -> Result<Fit> {
    let mut fits = fit_many(inputs, &[target], degree)?;
    fits.pop().ok_or_else(|| ModelError::Dimension("no fit returned".into()))
}

/// Fits one polynomial per target on the same inputs with a single QR
/// factorisation of the shared design matrix (a half's u and v, say).
pub fn fit_many(inputs: &[&[f64]], targets: &[&[f64]], degree: u32) -> Result<Vec<Fit>> {
    let n_in = inputs.len();
    if n_in == 0 {
        return Err(ModelError::Dimension("a fit needs at least one input".into()));
    }
    if targets.is_empty() {
        return Err(ModelError::Dimension("a fit needs at least one target".into()));
    }
    let rows = targets[0].len();
    for (i, col) in inputs.iter().enumerate() {
        if col.len() != rows {
            return Err(ModelError::Dimension(format!("input {i} has {} samples, the target {rows}", col.len())));
        }
    }
    for (i, t) in targets.iter().enumerate() {
        if t.len() != rows {
            return Err(ModelError::Dimension(format!("target {i} has {} samples, the inputs {rows}", t.len())));
        }
        if let Some(&y) = t.iter().find(|y| !y.is_finite()) {
            return Err(ModelError::NotFinite { what: "regression target", value: y });
        }
    }
    let terms = term_count(n_in, degree);
    if rows < terms {
        return Err(ModelError::TooFewSamples { samples: rows, terms });
    }
    let mut ranges = Vec::with_capacity(n_in);
    for col in inputs {
        let (mut min, mut max) = (f64::INFINITY, f64::NEG_INFINITY);
        for &x in *col {
            if !x.is_finite() {
                return Err(ModelError::NotFinite { what: "regression input", value: x });
            }
            min = min.min(x);
            max = max.max(x);
        }
        ranges.push(InputRange { min, max });
    }

    let m = targets.len();
    let mut qr = QrAccumulator::new(terms, m);
    let mut block = vec![0.0; BLOCK_ROWS * terms];
    let mut yblock = vec![0.0; BLOCK_ROWS * m];
    let mut row = vec![0.0; terms];
    let mut scaled = vec![0.0; n_in];
    let mut start = 0;
    while start < rows {
        let c = (rows - start).min(BLOCK_ROWS);
        for i in 0..c {
            for (s, (col, r)) in scaled.iter_mut().zip(inputs.iter().zip(&ranges)) {
                *s = r.scale(col[start + i]);
            }
            design_row(&scaled, degree, &mut row);
            for (t, &v) in row.iter().enumerate() {
                block[t * c + i] = v;
            }
            for (k, target) in targets.iter().enumerate() {
                yblock[k * c + i] = target[start + i];
            }
        }
        qr.add_block(&mut block[..c * terms], &mut yblock[..c * m], c);
        start += c;
    }
    // The residual came out of the factorisation: no second pass over the data.
    Ok(qr
        .solve()?
        .into_iter()
        .zip(targets)
        .zip(&qr.sse)
        .map(|((coefficients, target), &sse)| {
            let polynomial = Polynomial { degree, ranges: ranges.clone(), coefficients };
            let mean = target.iter().sum::<f64>() / rows as f64;
            let sst: f64 = target.iter().map(|y| (y - mean).powi(2)).sum();
            Fit { polynomial, stats: stats_from(sse, sst, rows) }
        })
        .collect())
}

/// RMSE and R² of `polynomial` on samples (e.g. holdout data).
pub fn evaluate(polynomial: &Polynomial, inputs: &[&[f64]], target: &[f64]) -> Result<FitStats> {
    if inputs.len() != polynomial.inputs() {
        return Err(ModelError::Dimension(format!("polynomial takes {} inputs, got {}", polynomial.inputs(), inputs.len())));
    }
    let n = target.len();
    if n == 0 || inputs.iter().any(|c| c.len() != n) {
        return Err(ModelError::Dimension("inputs and target must be equally long and not empty".into()));
    }
    let mean = target.iter().sum::<f64>() / n as f64;
    let (mut sse, mut sst) = (0.0, 0.0);
    let mut x = vec![0.0; inputs.len()];
    let mut row = vec![0.0; polynomial.coefficients.len()];
    for i in 0..n {
        for (s, (col, r)) in x.iter_mut().zip(inputs.iter().zip(&polynomial.ranges)) {
            *s = r.scale(col[i]);
        }
        design_row(&x, polynomial.degree, &mut row);
        let y: f64 = row.iter().zip(&polynomial.coefficients).map(|(a, c)| a * c).sum();
        sse += (target[i] - y).powi(2);
        sst += (target[i] - mean).powi(2);
    }
    Ok(stats_from(sse, sst, n))
}

/// RMSE and R² from the residual and total sums of squares.
fn stats_from(sse: f64, sst: f64, n: usize) -> FitStats {
    // R² is undefined for a constant target; report 1 for an exact fit and 0
    // otherwise rather than pass a NaN on into stored statistics.
    let r2 = if sst > 0.0 {
        1.0 - sse / sst
    } else if sse <= f64::EPSILON * n as f64 {
        1.0
    } else {
        0.0
    };
    FitStats { rmse: (sse / n as f64).sqrt(), r2, samples: n }
}

/// R (upper triangular, row-major) and Qᵀy of the rows seen so far, for
/// `m` right-hand sides at once (targets that share the design, such as a
/// half's u and v: one factorisation serves both).
struct QrAccumulator {
    n: usize,
    m: usize,
    r: Vec<f64>,
    /// Qᵀy, n × m, column per target.
    qty: Vec<f64>,
    col_norm2: Vec<f64>,
    /// Squared norm of the part of each target no combination of the terms
    /// reaches: the least-squares residual sum, accumulated block by block.
    sse: Vec<f64>,
}

impl QrAccumulator {
    fn new(n: usize, m: usize) -> Self {
        QrAccumulator { n, m, r: vec![0.0; n * n], qty: vec![0.0; n * m], col_norm2: vec![0.0; n], sse: vec![0.0; m] }
    }

    /// Reduces [R; A] (A column-major, `c` rows) back to triangular form with
    /// one Householder reflection per column, applied to Qᵀy alongside.
    fn add_block(&mut self, a: &mut [f64], y: &mut [f64], c: usize) {
        let n = self.n;
        for k in 0..n {
            self.col_norm2[k] += a[k * c..(k + 1) * c].iter().map(|v| v * v).sum::<f64>();
        }
        for k in 0..n {
            let (head, tail) = a.split_at_mut((k + 1) * c);
            let xs = &head[k * c..];
            let x0 = self.r[k * n + k];
            let tail_norm2: f64 = xs.iter().map(|v| v * v).sum();
            if tail_norm2 == 0.0 {
                continue; // already triangular in this column
            }
            let norm = (x0 * x0 + tail_norm2).sqrt();
            // Reflect onto −sign(x0)·‖x‖ so that v0 = x0 − α never cancels.
            let alpha = if x0 >= 0.0 { -norm } else { norm };
            let v0 = x0 - alpha;
            let beta = 2.0 / (v0 * v0 + tail_norm2);
            for j in (k + 1)..n {
                let col = &mut tail[(j - k - 1) * c..(j - k) * c];
                let dot: f64 = v0 * self.r[k * n + j] + xs.iter().zip(col.iter()).map(|(a, b)| a * b).sum::<f64>();
                let s = beta * dot;
                self.r[k * n + j] -= s * v0;
                for (cv, xv) in col.iter_mut().zip(xs) {
                    *cv -= s * xv;
                }
            }
            for t in 0..self.m {
                let yc = &mut y[t * c..(t + 1) * c];
                let q = &mut self.qty[t * n + k];
                let dot: f64 = v0 * *q + xs.iter().zip(yc.iter()).map(|(a, b)| a * b).sum::<f64>();
                let s = beta * dot;
                *q -= s * v0;
                for (yv, xv) in yc.iter_mut().zip(xs) {
                    *yv -= s * xv;
                }
            }
            self.r[k * n + k] = alpha;
        }
        // What is left of the block's targets is orthogonal to every column.
        for t in 0..self.m {
            self.sse[t] += y[t * c..(t + 1) * c].iter().map(|v| v * v).sum::<f64>();
        }
    }

    /// Back-substitution R c = Qᵀy for every target, refusing rank-deficient designs.
    fn solve(&self) -> Result<Vec<Vec<f64>>> {
        let n = self.n;
        for k in 0..n {
            if self.r[k * n + k].abs() <= RANK_TOL * self.col_norm2[k].sqrt() || self.col_norm2[k] == 0.0 {
                return Err(ModelError::Singular { term: k });
            }
        }
        let mut out = Vec::with_capacity(self.m);
        for t in 0..self.m {
            let qty = &self.qty[t * n..(t + 1) * n];
            let mut c = vec![0.0; n];
            for k in (0..n).rev() {
                let row = &self.r[k * n + k + 1..(k + 1) * n];
                let s = qty[k] - row.iter().zip(&c[k + 1..]).map(|(r, c)| r * c).sum::<f64>();
                c[k] = s / self.r[k * n + k];
            }
            out.push(c);
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn term_sets_match_the_paper() {
        assert_eq!(term_count(1, 4), 5);
        assert_eq!(term_count(2, 4), 15);
        assert_eq!(term_count(2, 3), 10);
        let e = exponents(2, 2);
        assert_eq!(e, vec![vec![0, 0], vec![1, 0], vec![0, 1], vec![2, 0], vec![1, 1], vec![0, 2]]);
        for (n, d) in [(1, 4), (2, 4), (3, 3), (4, 2)] {
            assert_eq!(exponents(n, d).len(), term_count(n, d));
        }
    }

    #[test]
    fn design_rows_agree_with_the_general_form() {
        let x = [0.3, -0.7];
        let mut fast = vec![0.0; 15];
        let mut slow = vec![0.0; 15];
        design_row(&x, 4, &mut fast);
        general_row(&x, 4, &mut slow);
        assert_eq!(fast, slow);
    }

    #[test]
    fn recovers_an_exact_polynomial() {
        // y = 2 − x + 3xy − 0.5y⁴ on raw inputs of inductance size.
        let n = 2000;
        let xs: Vec<f64> = (0..n).map(|i| 10e-6 + 1e-6 * ((i * 37 % 101) as f64 / 100.0)).collect();
        let ys: Vec<f64> = (0..n).map(|i| 12e-6 + 2e-6 * ((i * 53 % 97) as f64 / 96.0)).collect();
        let f = |x: f64, y: f64| 2.0 - 1e5 * x + 3e10 * x * y - 0.5e20 * y.powi(4);
        let t: Vec<f64> = xs.iter().zip(&ys).map(|(&x, &y)| f(x, y)).collect();
        let fit = fit(&[&xs, &ys], &t, 4).expect("well posed");
        assert!(fit.stats.rmse < 1e-9, "rmse {}", fit.stats.rmse);
        for (&x, &y) in xs.iter().zip(&ys).take(50) {
            let p = fit.polynomial.eval(&[x, y]).expect("two inputs");
            assert!((p - f(x, y)).abs() < 1e-8 * f(x, y).abs().max(1.0));
        }
    }

    #[test]
    fn bad_regressions_are_typed_errors() {
        let x = [1.0, 2.0, 3.0];
        assert!(matches!(fit(&[&x], &[1.0, 2.0, 3.0], 4), Err(ModelError::TooFewSamples { samples: 3, terms: 5 })));
        let c = [1.0; 10];
        let y: Vec<f64> = (0..10).map(f64::from).collect();
        assert!(matches!(fit(&[&c], &y, 2), Err(ModelError::Singular { term: 1 })));
        let x: Vec<f64> = (0..10).map(f64::from).collect();
        assert!(matches!(fit(&[&x, &x], &y, 1), Err(ModelError::Singular { term: 2 })));
        let mut xn = x.clone();
        xn[3] = f64::NAN;
        assert!(matches!(fit(&[&xn], &y, 1), Err(ModelError::NotFinite { .. })));
        assert!(matches!(fit(&[&x[..5]], &y, 1), Err(ModelError::Dimension(_))));
        assert!(Polynomial::new(4, vec![InputRange { min: 0.0, max: 1.0 }], vec![1.0; 4]).is_err());
        assert!(Polynomial::new(1, vec![InputRange { min: 0.0, max: 1.0 }], vec![1.0, f64::NAN]).is_err());
    }

    #[test]
    fn one_factorisation_for_many_targets_equals_separate_fits() {
        let n = 2 * BLOCK_ROWS + 5;
        let x: Vec<f64> = (0..n).map(|i| (i as f64 * 0.61).sin()).collect();
        let z: Vec<f64> = (0..n).map(|i| (i as f64 * 0.23).cos()).collect();
        let a: Vec<f64> = x.iter().zip(&z).map(|(x, z)| x * z + 0.3 * x.powi(3)).collect();
        let b: Vec<f64> = x.iter().zip(&z).map(|(x, z)| (x - z).exp()).collect();
        let both = fit_many(&[&x, &z], &[&a, &b], 4).expect("well posed");
        for (joint, alone) in both.iter().zip([fit(&[&x, &z], &a, 4), fit(&[&x, &z], &b, 4)]) {
            let alone = alone.expect("well posed");
            for (p, q) in joint.polynomial.coefficients.iter().zip(&alone.polynomial.coefficients) {
                assert!((p - q).abs() < 1e-12, "{p} vs {q}");
            }
            assert_eq!(joint.stats.samples, n);
            // The residual taken from the factorisation equals a second pass over the data.
            let t = if std::ptr::eq(joint, &both[0]) { &a } else { &b };
            let again = evaluate(&joint.polynomial, &[&x, &z], t).expect("evaluates");
            assert!((joint.stats.rmse - again.rmse).abs() <= 1e-9 * again.rmse + 1e-12, "{:?} vs {again:?}", joint.stats);
            assert!((joint.stats.r2 - again.r2).abs() < 1e-9);
        }
        assert!(fit_many(&[&x], &[], 2).is_err());
        assert!(fit_many(&[&x], &[&a[..10]], 2).is_err());
    }

    #[test]
    fn many_blocks_equal_one_block() {
        // The accumulated QR does not depend on how rows are blocked.
        let n = 3 * BLOCK_ROWS + 17;
        let x: Vec<f64> = (0..n).map(|i| (i as f64 * 0.37).sin()).collect();
        let y: Vec<f64> = x.iter().map(|v| v.exp() + 0.1 * (v * 13.0).cos()).collect();
        let big = fit(&[&x], &y, 4).expect("well posed");
        // Normal equations on this small, well-scaled problem as an independent reference.
        let terms = 5;
        let mut ata = vec![0.0; terms * terms];
        let mut aty = vec![0.0; terms];
        for (&xi, &yi) in x.iter().zip(&y) {
            let s = big.polynomial.ranges[0].scale(xi);
            let row: Vec<f64> = (0..terms).map(|k| s.powi(k as i32)).collect();
            for a in 0..terms {
                aty[a] += row[a] * yi;
                for b in 0..terms {
                    ata[a * terms + b] += row[a] * row[b];
                }
            }
        }
        let m = nalgebra::DMatrix::from_row_slice(terms, terms, &ata);
        let c = m.lu().solve(&nalgebra::DVector::from_vec(aty)).expect("non-singular");
        for k in 0..terms {
            assert!((c[k] - big.polynomial.coefficients[k]).abs() < 1e-9, "term {k}");
        }
    }

    #[test]
    fn constant_target_has_a_finite_r2() {
        let x: Vec<f64> = (0..20).map(f64::from).collect();
        let y = vec![3.0; 20];
        let f = fit(&[&x], &y, 2).expect("well posed");
        assert_eq!(f.stats.r2, 1.0);
        assert!(f.stats.rmse < 1e-12);
    }

    #[test]
    fn holdout_and_range() {
        let x: Vec<f64> = (0..100).map(|i| f64::from(i) / 10.0).collect();
        let y: Vec<f64> = x.iter().map(|v| v * v).collect();
        let f = fit(&[&x], &y, 2).expect("well posed");
        let xh = [2.05, 3.3, 7.7];
        let yh: Vec<f64> = xh.iter().map(|v| v * v).collect();
        let s = evaluate(&f.polynomial, &[&xh], &yh).expect("same inputs");
        assert!(s.rmse < 1e-10 && (s.r2 - 1.0).abs() < 1e-12);
        assert!(f.polynomial.in_range(&[5.0], 0.0));
        assert!(!f.polynomial.in_range(&[10.5], 0.0));
        assert!(f.polynomial.in_range(&[10.5], 0.1));
    }

    proptest! {
        #[test]
        fn fit_recovers_random_polynomials(coefs in proptest::collection::vec(-10.0f64..10.0, 15), seed in 0u64..1000) {
            let n = 400;
            let mut s = seed.wrapping_mul(6364136223846793005).wrapping_add(1);
            let mut next = || { s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407); (s >> 11) as f64 / (1u64 << 53) as f64 };
            let x: Vec<f64> = (0..n).map(|_| -3.0 + 6.0 * next()).collect();
            let y: Vec<f64> = (0..n).map(|_| 5.0 + 2.0 * next()).collect();
            let truth = Polynomial { degree: 4, ranges: vec![InputRange { min: -3.0, max: 3.0 }, InputRange { min: 5.0, max: 7.0 }], coefficients: coefs };
            let t: Vec<f64> = x.iter().zip(&y).map(|(&a, &b)| truth.eval(&[a, b]).expect("2 inputs")).collect();
            let f = fit(&[&x, &y], &t, 4).expect("well posed");
            for (&a, &b) in x.iter().zip(&y).take(20) {
                let p = f.polynomial.eval(&[a, b]).expect("2 inputs");
                let q = truth.eval(&[a, b]).expect("2 inputs");
                prop_assert!((p - q).abs() < 1e-8 * (1.0 + q.abs()));
            }
        }
    }
}
