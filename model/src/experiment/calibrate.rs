//! Section IV-A: calibration against the IMU and verification on separate
//! data (Table III).
//!
//! The procedure, shared with the server's Capture:
//! 1. drive the joint through a pseudo-random sequence of (ΔP₂, ΔP₃) around
//!    P_base ([`pressure_sequence`]), at each payload in turn, recording the
//!    four inductances and the IMU;
//! 2. read the IMU orientation as one constant-curvature section (û, v̂);
//! 3. regress each half on û/2 and v̂/2 ([`fit_calibration`]);
//! 4. verify on a separate capture: the orientation error is the angle
//!    between the estimated and the IMU's tip z-axes ([`orientation_rmse_deg`]).

use nalgebra::Rotation3;
use serde::{Deserialize, Serialize};

use super::rig::{Reading, Rig};
use crate::error::{ModelError, Result};
use crate::estimator::{HalfCalibration, JointCalibration};
use crate::fit::{FitStats, Polynomial, evaluate, fit, fit_many};
use crate::kinematics::{Bend, JointPose, angle_between, bend_from_axis};
use crate::sim::joint::SimConfig;
use crate::sim::rng::SimRng;

/// One calibration sample: what the host records.
#[derive(Debug, Clone, PartialEq)]
pub struct CalibrationSample {
    /// [L1a, L2a, L3b, L4b], henries.
    pub inductance_h: [f64; 4],
    /// The IMU's tip rotation relative to the base.
    pub imu: Rotation3<f64>,
    /// The tip's true rotation, where it is known (a simulated joint): the
    /// reference that the IMU's noise does not blur (Table III's `rmse_true_deg`).
    pub truth: Option<Rotation3<f64>>,
}

/// The pseudo-random (ΔP₂, ΔP₃) sequence, pascals: `count` pairs drawn
/// uniformly from the square |ΔP| ≤ `dp_max_pa` (Fig. 8b shows such a
/// well-spread cloud). The same seed gives the same sequence everywhere.
pub fn pressure_sequence(seed: u64, count: usize, dp_max_pa: f64) -> Vec<[f64; 2]> {
    let mut rng = SimRng::new(seed);
    (0..count).map(|_| [rng.uniform_in(-dp_max_pa, dp_max_pa), rng.uniform_in(-dp_max_pa, dp_max_pa)]).collect()
}

/// Eq. 14: bellows pressures from P_base and the two differences.
pub fn pressures_from_differences(p_base_pa: f64, dp: [f64; 2]) -> [f64; 4] {
    let [dp2, dp3] = dp;
    [p_base_pa - dp3, p_base_pa + dp2, p_base_pa + dp3, p_base_pa - dp2]
}

/// How a capture drives the joint.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CaptureOptions {
    /// Payloads at the end of the arm, kilograms, one capture each (Section IV-A).
    pub payloads_kg: Vec<f64>,
    /// Length of the sequence at each payload, seconds.
    pub seconds_per_payload: f64,
    /// How long each (ΔP₂, ΔP₃) pair is held, seconds.
    pub hold_s: f64,
    /// Recording period, seconds.
    pub sample_period_s: f64,
    /// P_base, pascals (0.2 MPa).
    pub p_base_pa: f64,
    /// Largest |ΔP₂|, |ΔP₃|, pascals.
    pub dp_max_pa: f64,
    /// Seed of the pressure sequence.
    pub sequence_seed: u64,
}

/// The paper's five payloads.
pub const PAPER_PAYLOADS_KG: [f64; 5] = [0.0, 2.3, 4.5, 6.8, 9.0];

impl Default for CaptureOptions {
    /// The paper's 11-minute sequence, split over its five payloads (132 s
    /// each), ΔP held 1.5 s (past the 3 Hz joint's settling), recorded at 20 Hz.
    /// ΔP reaches ±0.09 MPa: about ±62° per component unloaded, the range
    /// the control experiment needs.
    fn default() -> Self {
        CaptureOptions {
            payloads_kg: PAPER_PAYLOADS_KG.to_vec(),
            seconds_per_payload: 132.0,
            hold_s: 1.5,
            sample_period_s: 0.05,
            p_base_pa: 0.2e6,
            dp_max_pa: 0.09e6,
            sequence_seed: 0xCA11_B8A7,
        }
    }
}

impl CaptureOptions {
    /// Checks the options; the message names the first wrong field.
    pub fn validate(&self) -> Result<()> {
        let bad = |what: &str| Err(ModelError::Geometry(format!("capture: {what}")));
        if self.payloads_kg.is_empty() || self.payloads_kg.iter().any(|m| !(0.0..=50.0).contains(m)) {
            return bad("payloads must be given, each 0–50 kg");
        }
        if !(self.hold_s > 0.0 && self.sample_period_s > 0.0 && self.seconds_per_payload >= self.hold_s) {
            return bad("hold, sample period and duration must be positive, duration at least one hold");
        }
        if !(self.dp_max_pa > 0.0 && self.p_base_pa.is_finite() && self.dp_max_pa <= self.p_base_pa) {
            return bad("ΔP limit must be positive and at most P_base");
        }
        Ok(())
    }
}

/// Runs a capture on the rig; returns the samples and leaves the payload at the last one.
pub fn capture(rig: &mut Rig, opts: &CaptureOptions) -> Result<Vec<CalibrationSample>> {
    capture_with(rig, opts, |_, r| Ok(CalibrationSample { inductance_h: r.inductance_h, imu: r.imu, truth: Some(r.true_rotation) }))
}

/// [`capture`], each sample made by `record` from the rig and its reading
/// (an experiment that reads more than the four coils reads it there).
pub fn capture_with<T>(rig: &mut Rig, opts: &CaptureOptions, mut record: impl FnMut(&mut Rig, Reading) -> Result<T>) -> Result<Vec<T>> {
    opts.validate()?;
    let holds = (opts.seconds_per_payload / opts.hold_s).round().max(1.0) as usize;
    let per_hold = (opts.hold_s / opts.sample_period_s).round().max(1.0) as usize;
    let mut out = Vec::with_capacity(opts.payloads_kg.len() * holds * per_hold);
    for (k, &payload) in opts.payloads_kg.iter().enumerate() {
        rig.joint_mut().set_payload_kg(payload)?;
        rig.joint_mut().set_commands_pa([opts.p_base_pa; 4])?;
        rig.joint_mut().settle()?;
        for dp in pressure_sequence(opts.sequence_seed.wrapping_add(k as u64), holds, opts.dp_max_pa) {
            rig.joint_mut().set_commands_pa(pressures_from_differences(opts.p_base_pa, dp))?;
            for _ in 0..per_hold {
                rig.run_for(opts.sample_period_s);
                let r = rig.read()?;
                out.push(record(rig, r)?);
            }
        }
    }
    Ok(out)
}

/// Which polynomials a calibration uses (Table III's rows).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum PolynomialKind {
    /// Each half's u and v from both of its inductances (the paper's choice).
    TwoVariable {
        /// Total degree (4 in the paper; 3 for comparison).
        degree: u32,
    },
    /// v from the bellows on the x axis, u from the one on the y axis:
    /// v_a = f(L1a), u_a = f(L2a), v_b = f(L3b), u_b = f(L4b).
    OneVariable {
        /// Degree.
        degree: u32,
    },
}

/// A fitted calibration of either kind.
#[derive(Debug, Clone, PartialEq)]
pub enum Calibrator {
    /// Two-variable: the form the server stores and serves.
    TwoVariable(JointCalibration),
    /// One-variable, for the comparison: [u_a(L2a), v_a(L1a), u_b(L4b), v_b(L3b)].
    OneVariable([Polynomial; 4]),
}

impl Calibrator {
    /// The joint's pose from the four inductances.
    pub fn pose(&self, l: [f64; 4], h_m: f64) -> Result<JointPose> {
        match self {
            Calibrator::TwoVariable(c) => Ok(c.estimate(l, h_m)?.pose),
            Calibrator::OneVariable([ua, va, ub, vb]) => {
                let distal = Bend::new(ua.eval(&[l[1]])?, va.eval(&[l[0]])?)?;
                let proximal = Bend::new(ub.eval(&[l[3]])?, vb.eval(&[l[2]])?)?;
                JointPose::from_halves(proximal, distal, h_m)
            }
        }
    }
}

/// Per-component statistics of a fit, radians.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct HalfStats {
    /// u of the distal half.
    pub distal_u: FitStats,
    /// v of the distal half.
    pub distal_v: FitStats,
    /// u of the proximal half.
    pub proximal_u: FitStats,
    /// v of the proximal half.
    pub proximal_v: FitStats,
}

/// The regression targets: each half bends half the IMU's one-section reading.
/// Inductances with their (u, v) targets.
type Targets = (Vec<[f64; 4]>, Vec<f64>, Vec<f64>);

fn targets(samples: &[CalibrationSample]) -> Result<Targets> {
    let mut l = Vec::with_capacity(samples.len());
    let (mut u, mut v) = (Vec::with_capacity(samples.len()), Vec::with_capacity(samples.len()));
    for s in samples {
        // A reading at θ ≈ π has no unique (û, v̂); such samples teach nothing.
        // Only the tip axis matters (the twist is not needed here).
        let Ok(b) = bend_from_axis(&(s.imu * nalgebra::Vector3::z())) else { continue };
        l.push(s.inductance_h);
        u.push(b.u_rad / 2.0);
        v.push(b.v_rad / 2.0);
    }
    Ok((l, u, v))
}

fn column(l: &[[f64; 4]], k: usize) -> Vec<f64> {
    l.iter().map(|x| x[k]).collect()
}

/// Fits a calibration of `kind` to `samples` (Section IV-A); returns it with
/// its in-sample statistics.
pub fn fit_calibration(samples: &[CalibrationSample], kind: PolynomialKind) -> Result<(Calibrator, HalfStats)> {
    let (l, u, v) = targets(samples)?;
    let c: [Vec<f64>; 4] = [column(&l, 0), column(&l, 1), column(&l, 2), column(&l, 3)];
    match kind {
        PolynomialKind::TwoVariable { degree } => {
            // u and v of a half share their design: one factorisation each,
            // the two halves side by side on two threads.
            let (a, b) = std::thread::scope(|sc| {
                let b = sc.spawn(|| fit_many(&[&c[2], &c[3]], &[&u, &v], degree));
                let a = fit_many(&[&c[0], &c[1]], &[&u, &v], degree);
                (a, b.join().unwrap_or_else(|_| Err(ModelError::Dimension("the proximal fit panicked".into()))))
            });
            let [ua, va]: [_; 2] = a?.try_into().map_err(|_| ModelError::Dimension("expected two fits".into()))?;
            let [ub, vb]: [_; 2] = b?.try_into().map_err(|_| ModelError::Dimension("expected two fits".into()))?;
            let stats = HalfStats { distal_u: ua.stats, distal_v: va.stats, proximal_u: ub.stats, proximal_v: vb.stats };
            let cal = JointCalibration {
                distal: HalfCalibration { u: ua.polynomial, v: va.polynomial },
                proximal: HalfCalibration { u: ub.polynomial, v: vb.polynomial },
            };
            Ok((Calibrator::TwoVariable(cal), stats))
        }
        PolynomialKind::OneVariable { degree } => {
            let ua = fit(&[&c[1]], &u, degree)?;
            let va = fit(&[&c[0]], &v, degree)?;
            let ub = fit(&[&c[3]], &u, degree)?;
            let vb = fit(&[&c[2]], &v, degree)?;
            let stats = HalfStats { distal_u: ua.stats, distal_v: va.stats, proximal_u: ub.stats, proximal_v: vb.stats };
            Ok((Calibrator::OneVariable([ua.polynomial, va.polynomial, ub.polynomial, vb.polynomial]), stats))
        }
    }
}

/// Statistics of a two-variable calibration on other data (holdout), radians.
pub fn holdout_stats(cal: &JointCalibration, samples: &[CalibrationSample]) -> Result<HalfStats> {
    let (l, u, v) = targets(samples)?;
    let c: [Vec<f64>; 4] = [column(&l, 0), column(&l, 1), column(&l, 2), column(&l, 3)];
    Ok(HalfStats {
        distal_u: evaluate(&cal.distal.u, &[&c[0], &c[1]], &u)?,
        distal_v: evaluate(&cal.distal.v, &[&c[0], &c[1]], &v)?,
        proximal_u: evaluate(&cal.proximal.u, &[&c[2], &c[3]], &u)?,
        proximal_v: evaluate(&cal.proximal.v, &[&c[2], &c[3]], &v)?,
    })
}

/// Orientation errors (radians) of `cal` on `samples`: the angle between the
/// estimated tip z-axis and the IMU's (Section IV-A's inner product).
pub fn orientation_errors_rad(cal: &Calibrator, samples: &[CalibrationSample], h_m: f64) -> Result<Vec<f64>> {
    samples.iter().map(|s| Ok(angle_between(&cal.pose(s.inductance_h, h_m)?.tip_axis(), &(s.imu * nalgebra::Vector3::z())))).collect()
}

/// RMSE of the orientation error, degrees (Table III).
pub fn orientation_rmse_deg(cal: &Calibrator, samples: &[CalibrationSample], h_m: f64) -> Result<f64> {
    Ok(super::stats::rms(&orientation_errors_rad(cal, samples, h_m)?).to_degrees())
}

/// The same against the true tip rotation, where every sample has it
/// (`None` otherwise): the estimator's own error, without the IMU's.
pub fn orientation_rmse_true_deg(cal: &Calibrator, samples: &[CalibrationSample], h_m: f64) -> Result<Option<f64>> {
    let Some(truths) = samples.iter().map(|s| s.truth).collect::<Option<Vec<_>>>() else { return Ok(None) };
    let errors = samples
        .iter()
        .zip(&truths)
        .map(|(s, t)| Ok(angle_between(&cal.pose(s.inductance_h, h_m)?.tip_axis(), &(t * nalgebra::Vector3::z()))))
        .collect::<Result<Vec<f64>>>()?;
    Ok(Some(super::stats::rms(&errors).to_degrees()))
}

/// Table III on the simulated joint.
#[derive(Debug, Clone, PartialEq)]
pub struct CalibrateReport {
    /// One-variable, 4th order.
    pub one_variable_deg: f64,
    /// Two-variable, 4th order (the paper's calibration).
    pub two_variable_deg: f64,
    /// Two-variable, 3rd order.
    pub two_variable_degree3_deg: f64,
    /// The three against the true pose, where the samples carry it (a
    /// simulated joint): (one-variable, two-variable, two-variable 3rd order).
    pub true_deg: Option<(f64, f64, f64)>,
    /// Samples fitted.
    pub fit_samples: usize,
    /// Samples verified.
    pub verify_samples: usize,
    /// The two-variable 4th-order calibration, for the experiments that follow.
    pub calibration: JointCalibration,
    /// Its in-sample statistics.
    pub fit_stats: HalfStats,
    /// Its statistics on the verification data.
    pub holdout_stats: HalfStats,
}

/// The paper's Table III: (one-variable, two-variable, two-variable 3rd order), degrees.
pub const PAPER_RMSE_DEG: (f64, f64, f64) = (1.76, 1.11, 1.23);

/// Calibrates `rig` with `opts` and verifies on a second capture with the
/// next sequence seed (same joint, same payloads, different data).
pub fn calibrate_rig(rig: &mut Rig, opts: &CaptureOptions, h_m: f64) -> Result<CalibrateReport> {
    let train = capture(rig, opts)?;
    let verify_opts = CaptureOptions { sequence_seed: opts.sequence_seed.wrapping_add(0x1000), ..opts.clone() };
    let verify = capture(rig, &verify_opts)?;
    fit_and_verify(&train, &verify, h_m)
}

/// Steps 3 and 4 of the procedure, shared with the server's fits: the paper's
/// calibration (two-variable, degree 4) and Table III's alternatives fitted
/// on `train` and checked on `verify`. A failed fit is a [`ModelError::Fit`]
/// naming its polynomials.
pub fn fit_and_verify(train: &[CalibrationSample], verify: &[CalibrationSample], h_m: f64) -> Result<CalibrateReport> {
    let fit = |kind| fit_calibration(train, kind).map_err(|e| ModelError::Fit { polynomials: format!("{kind:?}"), source: Box::new(e) });
    let (two, fit_stats) = fit(PolynomialKind::TwoVariable { degree: 4 })?;
    let (three, _) = fit(PolynomialKind::TwoVariable { degree: 3 })?;
    let (one, _) = fit(PolynomialKind::OneVariable { degree: 4 })?;
    let Calibrator::TwoVariable(calibration) = two.clone() else {
        return Err(ModelError::Dimension("two-variable fit returned another kind".into()));
    };
    Ok(CalibrateReport {
        one_variable_deg: orientation_rmse_deg(&one, verify, h_m)?,
        two_variable_deg: orientation_rmse_deg(&two, verify, h_m)?,
        two_variable_degree3_deg: orientation_rmse_deg(&three, verify, h_m)?,
        true_deg: match (
            orientation_rmse_true_deg(&one, verify, h_m)?,
            orientation_rmse_true_deg(&two, verify, h_m)?,
            orientation_rmse_true_deg(&three, verify, h_m)?,
        ) {
            (Some(a), Some(b), Some(c)) => Some((a, b, c)),
            _ => None,
        },
        fit_samples: train.len(),
        verify_samples: verify.len(),
        holdout_stats: holdout_stats(&calibration, verify)?,
        calibration,
        fit_stats,
    })
}

/// Builds the joint of `sim` and runs [`calibrate_rig`] on it.
pub fn run(sim: &SimConfig, opts: &CaptureOptions) -> Result<(Rig, CalibrateReport)> {
    let mut rig = Rig::new(sim, opts.p_base_pa)?;
    let report = calibrate_rig(&mut rig, opts, sim.geometry.cable_length_m)?;
    Ok((rig, report))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn short() -> CaptureOptions {
        CaptureOptions { payloads_kg: vec![0.0, 4.5, 9.0], seconds_per_payload: 60.0, ..Default::default() }
    }

    #[test]
    fn a_short_capture_calibrates_every_seed_to_about_a_degree() {
        // Over two seeds (the experiment tests run at most three): the
        // ordering one- against two-variable does not hold over seeds on this
        // plant (docs/experiments.md), so only the sizes are bounded.
        for seed in [crate::sim::joint::DEFAULT_SEED, crate::sim::joint::DEFAULT_SEED + 1] {
            let (_, r) = run(&SimConfig { seed, ..Default::default() }, &short()).expect("runs");
            // The as-built errors are calibrated away: well under the model default's ~8° bias.
            assert!(r.two_variable_deg < 1.5 && r.one_variable_deg < 1.5, "seed {seed}: {r:?}");
            let (one, two, three) = r.true_deg.expect("a simulated joint knows its truth");
            assert!(one < 1.2 && two < 1.2 && three < 1.2, "seed {seed}: {:?}", r.true_deg);
            // Against the truth the IMU's noise is gone: the error is smaller.
            assert!(two < r.two_variable_deg, "seed {seed}: {two} against the truth, {} against the IMU", r.two_variable_deg);
            assert!(r.fit_samples == 3 * 20 * 60 && r.verify_samples == r.fit_samples);
        }
    }

    #[test]
    fn the_fit_recovers_the_generating_polynomials() {
        // Each half bends by a known quadratic of its own inductances; the IMU
        // reads the sum of the two halves' bends as one section (the
        // calibration's own assumption, so the fit must be exact).
        let mut rng = SimRng::new(3);
        let f = |a: f64, b: f64| (0.3 * (a - 13e-6) / 3e-6 - 0.1 * ((b - 13e-6) / 3e-6).powi(2), 0.2 * (b - 13e-6) / 3e-6);
        let samples: Vec<CalibrationSample> = (0..3000)
            .map(|_| {
                let (a, b) = (rng.uniform_in(10e-6, 16e-6), rng.uniform_in(10e-6, 16e-6));
                let (u, v) = f(a, b);
                let imu = crate::kinematics::bend_rotation(Bend { u_rad: 2.0 * u, v_rad: 2.0 * v });
                CalibrationSample { inductance_h: [a, b, a, b], imu, truth: None }
            })
            .collect();
        let (cal, stats) = fit_calibration(&samples, PolynomialKind::TwoVariable { degree: 4 }).expect("well posed");
        assert!(stats.distal_u.rmse < 1e-10 && stats.proximal_v.rmse < 1e-10, "{stats:?}");
        let Calibrator::TwoVariable(c) = cal else { panic!("two-variable") };
        for (a, b) in [(11e-6, 12e-6), (15.5e-6, 10.5e-6)] {
            let (u, v) = f(a, b);
            let d = c.distal.bend([a, b]).expect("in range");
            assert!((d.u_rad - u).abs() < 1e-9 && (d.v_rad - v).abs() < 1e-9, "{d:?} vs ({u}, {v})");
        }
    }

    #[test]
    fn the_sequence_is_seeded_and_bounded() {
        let a = pressure_sequence(7, 100, 0.09e6);
        assert_eq!(a, pressure_sequence(7, 100, 0.09e6));
        assert_ne!(a, pressure_sequence(8, 100, 0.09e6));
        assert!(a.iter().flatten().all(|d| d.abs() <= 0.09e6));
        assert_eq!(pressures_from_differences(0.2e6, [0.01e6, 0.02e6]), [0.18e6, 0.21e6, 0.22e6, 0.19e6]);
        assert!(CaptureOptions { payloads_kg: vec![], ..Default::default() }.validate().is_err());
        assert!(CaptureOptions { dp_max_pa: 0.3e6, ..Default::default() }.validate().is_err());
    }
}
