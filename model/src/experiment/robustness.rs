//! Beyond the paper: which of a real joint's error sources matters.
//!
//! A joint without any of the plant's error sources
//! ([`SimConfig::without_effects`]: its build errors and its IMU's noise and
//! bias stay) is calibrated as in Section IV-A. It is then exposed to each
//! effect alone, and on a separate capture with the effect present the
//! estimate is scored against the simulated true pose:
//! - `rms_deg`, `worst_deg`: the calibration as it was;
//! - `recalibrated_rms_deg`: a calibration captured with the effect present
//!   (for a temperature ramp: during the same ramp; for the payload row: at
//!   every payload), scored on the same data: what recalibrating recovers;
//! - `antagonist_rms_deg`: the same joint with coils on all four bellows of
//!   each half, calibrated on the antagonist differences as Table I's rows 2
//!   and 4 regress them (v_a = f(L1a − L3a, L2a − L4a)), then exposed alike.
//!
//! The first row, `none`, is the calibrated joint on fresh data with no
//! effect: the floor every other row is read against.

use serde::{Deserialize, Serialize};

use super::calibrate::{CalibrationSample, Calibrator, CaptureOptions, PolynomialKind, capture_with, fit_calibration};
use super::rig::Rig;
use super::stats::rms;
use crate::error::Result;
use crate::kinematics::angle_between;
use crate::sim::SimConfig;
use crate::sim::memory::MemoryParams;
use crate::sim::sensor::SensorParams;
use crate::sim::thermal::{Dielectric, ThermalParams};

/// The verification captures keep their ΔP within this share of the
/// calibration's range: a pose outside what the calibration saw is an
/// extrapolation of its polynomials, and at short captures such a corner
/// alone cost up to 4.7°, which would hide every effect below it.
pub const VERIFY_RANGE: f64 = 0.9;

/// One effect's row of the table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EffectRow {
    /// What the joint is exposed to.
    pub name: String,
    /// How large, and from where (docs/simulator.md has the sources).
    pub size: String,
    /// RMS orientation error against the true pose, the calibration as it was, degrees.
    pub rms_deg: f64,
    /// The worst single error, degrees.
    pub worst_deg: f64,
    /// RMS after a calibration captured with the effect present, degrees.
    pub recalibrated_rms_deg: f64,
    /// RMS of the antagonist-difference calibration exposed alike, degrees.
    pub antagonist_rms_deg: f64,
}

/// The table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RobustnessReport {
    /// One row per effect, the floor (`none`) first.
    pub effects: Vec<EffectRow>,
}

/// How long the captures run.
#[derive(Debug, Clone, PartialEq)]
pub struct RobustnessOptions {
    /// Each capture (calibration and verification) at the paper's payloads.
    pub capture: CaptureOptions,
    /// The ambient ramp of the temperature rows, kelvin over one capture.
    pub ramp_k: f64,
    /// The fraction by which the metal lowers L1a.
    pub metal_fraction: f64,
}

impl Default for RobustnessOptions {
    /// 60 s of sequence at each of the paper's payloads (200 pressure pairs,
    /// 6 000 samples per capture), against Section IV-A's 132 s: the table
    /// has 20 captures and stays near a minute on two cores.
    fn default() -> Self {
        RobustnessOptions {
            capture: CaptureOptions { seconds_per_payload: 60.0, ..Default::default() },
            ramp_k: 10.0,
            metal_fraction: 0.005,
        }
    }
}

/// A capture's samples for both calibrations: the four coils, and the
/// antagonist differences [L1a − L3a, L2a − L4a, L3b − L1b, L4b − L2b].
struct Paired {
    direct: Vec<CalibrationSample>,
    antagonist: Vec<CalibrationSample>,
}

fn paired_capture(rig: &mut Rig, opts: &CaptureOptions) -> Result<Paired> {
    let both = capture_with(rig, opts, |rig, r| {
        let o = rig.read_opposite()?;
        let l = r.inductance_h;
        let direct = CalibrationSample { inductance_h: l, imu: r.imu, truth: Some(r.true_rotation) };
        let antagonist = CalibrationSample { inductance_h: [l[0] - o[0], l[1] - o[1], l[2] - o[2], l[3] - o[3]], ..direct.clone() };
        Ok((direct, antagonist))
    })?;
    let (direct, antagonist) = both.into_iter().unzip();
    Ok(Paired { direct, antagonist })
}

/// Errors against the true tip axis, radians.
fn true_errors(cal: &Calibrator, samples: &[CalibrationSample], h_m: f64) -> Result<Vec<f64>> {
    samples
        .iter()
        .map(|s| {
            let truth = s.truth.unwrap_or(s.imu);
            Ok(angle_between(&cal.pose(s.inductance_h, h_m)?.tip_axis(), &(truth * nalgebra::Vector3::z())))
        })
        .collect()
}

fn two_variable(samples: &[CalibrationSample]) -> Result<Calibrator> {
    Ok(fit_calibration(samples, PolynomialKind::TwoVariable { degree: 4 })?.0)
}

/// One effect: how the joint's configuration changes, and what it does to the capture.
struct Effect {
    name: String,
    size: String,
    config: SimConfig,
    /// The temperature ramp across each capture, if any.
    ramp: Option<ThermalParams>,
    /// The payloads of the calibration as it was (the payload row leaves one out).
    calibration_payloads: Option<Vec<f64>>,
    /// The payloads of the verification.
    verify_payloads: Option<Vec<f64>>,
    metal: f64,
}

/// "0, 2.3, 4.5 and 6.8": payloads in words.
fn listed(kg: &[f64]) -> String {
    let words: Vec<String> = kg.iter().map(|m| m.to_string()).collect();
    match words.split_last() {
        Some((last, rest)) if !rest.is_empty() => format!("{} and {last}", rest.join(", ")),
        _ => words.concat(),
    }
}

fn effects(base: &SimConfig, opts: &RobustnessOptions, capture_s: f64) -> Vec<Effect> {
    let plain = |name: &str, size: String, config: SimConfig| Effect {
        name: name.to_string(),
        size,
        config,
        ramp: None,
        calibration_payloads: None,
        verify_payloads: None,
        metal: 0.0,
    };
    let k = opts.ramp_k;
    // A temperature row: the capacitors of `d`, ramped over each capture.
    let temperature = |d: Dielectric, name: &str, capacitors: &str| Effect {
        ramp: Some(ThermalParams { ramp_k_per_s: k / capture_s, ramp_span_k: k, dielectric: d, ..ThermalParams::default() }),
        ..plain(
            name,
            format!("+{k} K over each capture; {capacitors}, copper +0.39 %/K, clock 0.4 ppm/K"),
            SimConfig { thermal: ThermalParams { dielectric: d, ..base.thermal }, ..base.clone() },
        )
    };
    let memory = MemoryParams::default();
    let defaults = SimConfig::default();
    // The payload row: the heaviest of the capture's payloads, left out.
    let heaviest = opts.capture.payloads_kg.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    let lighter: Vec<f64> = opts.capture.payloads_kg.iter().copied().filter(|&m| m < heaviest).collect();
    vec![
        plain("none", "the calibrated joint on fresh data".into(), base.clone()),
        temperature(Dielectric::C0G, "temperature ramp, C0G capacitors", "C0G 0 ± 30 ppm/K"),
        temperature(Dielectric::X7R, "temperature ramp, X7R capacitors", "X7R −500 ppm/K ± 30 %"),
        plain(
            "hysteresis and creep",
            format!(
                "{:.1}° wide from above and below ({:.0} % of the moment), creep {:.0} % with τ = {} s",
                memory.hysteresis_width_rad.to_degrees(),
                100.0 * memory.hysteresis_share,
                100.0 * memory.creep_share,
                memory.creep_time_constant_s
            ),
            SimConfig { rod: crate::sim::rod::RodParams { memory, ..base.rod.clone() }, ..base.clone() },
        ),
        plain(
            "cross-coupling",
            "inactive tanks grounded through 2 × 10 Ω (DS-A §8.1.3); k² ≈ 6e-4 between adjacent bellows of a half".into(),
            SimConfig { sensor: SensorParams { radius_growth_per_pa: 0.0, coupling: defaults.sensor.coupling }, ..base.clone() },
        ),
        Effect {
            metal: opts.metal_fraction,
            ..plain("metal near bellows 1", format!("L1a lowered by {:.1} % (eddy currents)", 100.0 * opts.metal_fraction), base.clone())
        },
        Effect {
            calibration_payloads: Some(lighter.clone()),
            verify_payloads: Some(vec![heaviest]),
            ..plain(
                &format!("{heaviest} kg payload, left out of the calibration"),
                format!("calibrated at {} kg; used at {heaviest} kg", listed(&lighter)),
                base.clone(),
            )
        },
        plain(
            "coils growing with pressure",
            format!("minor radius +{:.1} % per 0.1 MPa of its bellows", 100.0 * defaults.sensor.radius_growth_per_pa * 0.1e6),
            SimConfig {
                sensor: SensorParams { radius_growth_per_pa: defaults.sensor.radius_growth_per_pa, ..SensorParams::RIGID },
                ..base.clone()
            },
        ),
    ]
}

/// A rig for the effect's joint, settled, with its metal applied.
fn rig_for(effect: &Effect, p_base_pa: f64) -> Result<Rig> {
    let mut rig = Rig::new(&effect.config, p_base_pa)?;
    if effect.metal > 0.0 {
        rig.joint_mut().set_metal_bias(0, effect.metal)?;
    }
    Ok(rig)
}

/// A capture of `opts` with the effect's ramp started at its beginning and
/// the temperature back at 25 °C after it.
fn exposed_capture(rig: &mut Rig, effect: &Effect, opts: &CaptureOptions) -> Result<Paired> {
    if let Some(t) = effect.ramp {
        rig.joint_mut().set_thermal(t)?;
    }
    let out = paired_capture(rig, opts);
    if effect.ramp.is_some() {
        rig.joint_mut().set_thermal(ThermalParams { dielectric: effect.config.thermal.dielectric, ..ThermalParams::default() })?;
    }
    out
}

/// The two calibrations of a joint: on its four coils and on the antagonist differences.
struct Calibrations {
    direct: Calibrator,
    antagonist: Calibrator,
}

/// Calibrates the joint of `config` at 25 °C, no metal, at `payloads`.
fn calibrate_base(config: &SimConfig, opts: &CaptureOptions, payloads: Vec<f64>) -> Result<Calibrations> {
    let mut rig = Rig::new(config, opts.p_base_pa)?;
    let train = paired_capture(&mut rig, &CaptureOptions { payloads_kg: payloads, ..opts.clone() })?;
    Ok(Calibrations { direct: two_variable(&train.direct)?, antagonist: two_variable(&train.antagonist)? })
}

fn row(effect: &Effect, base: &Calibrations, opts: &RobustnessOptions, h_m: f64) -> Result<EffectRow> {
    let cap = &opts.capture;
    let capture = |seed_offset: u64| CaptureOptions {
        payloads_kg: effect.verify_payloads.clone().unwrap_or_else(|| cap.payloads_kg.clone()),
        sequence_seed: cap.sequence_seed.wrapping_add(seed_offset),
        ..cap.clone()
    };
    // Recalibrated: a calibration captured with the effect present (for
    // the payload row: at every payload, the heaviest included).
    let mut rig = rig_for(effect, cap.p_base_pa)?;
    let recalibration = exposed_capture(&mut rig, effect, &CaptureOptions { payloads_kg: cap.payloads_kg.clone(), ..capture(0x2000) })?;
    let recalibrated = two_variable(&recalibration.direct)?;
    // Exposed: the joint with the effect, on fresh data, scored with both
    // calibrations as they were and with the recalibration.
    let verify = exposed_capture(&mut rig, effect, &CaptureOptions { dp_max_pa: VERIFY_RANGE * cap.dp_max_pa, ..capture(0x1000) })?;
    let errors = true_errors(&base.direct, &verify.direct, h_m)?;
    Ok(EffectRow {
        name: effect.name.clone(),
        size: effect.size.clone(),
        rms_deg: rms(&errors).to_degrees(),
        worst_deg: errors.iter().copied().fold(0.0, f64::max).to_degrees(),
        recalibrated_rms_deg: rms(&true_errors(&recalibrated, &verify.direct, h_m)?).to_degrees(),
        antagonist_rms_deg: rms(&true_errors(&base.antagonist, &verify.antagonist, h_m)?).to_degrees(),
    })
}

/// The table for the joint of `sim` (its seed, geometry and build
/// tolerances; its effects are replaced one at a time). The rows run on as
/// many threads as the machine has.
pub fn robustness(sim: &SimConfig, opts: &RobustnessOptions) -> Result<RobustnessReport> {
    opts.capture.validate()?;
    let base = sim.clone().without_effects();
    let h = sim.geometry.cable_length_m;
    let capture_s = opts.capture.seconds_per_payload * opts.capture.payloads_kg.len() as f64;
    let list = effects(&base, opts, capture_s);
    // The payload row's calibration leaves out what it names; every other row shares the full one.
    let lighter = list.iter().find_map(|e| e.calibration_payloads.clone()).unwrap_or_else(|| opts.capture.payloads_kg.clone());
    let (full, partial) = std::thread::scope(|sc| {
        let partial = sc.spawn(|| calibrate_base(&base, &opts.capture, lighter));
        let full = calibrate_base(&base, &opts.capture, opts.capture.payloads_kg.clone());
        (full, partial.join().unwrap_or_else(|_| Err(crate::error::ModelError::Dimension("a calibration panicked".into()))))
    });
    let (full, partial) = (full?, partial?);
    let workers = std::thread::available_parallelism().map_or(1, |n| n.get()).min(list.len());
    let next = std::sync::atomic::AtomicUsize::new(0);
    let mut rows: Vec<Option<Result<EffectRow>>> = (0..list.len()).map(|_| None).collect();
    let done = std::sync::Mutex::new(&mut rows);
    std::thread::scope(|sc| {
        for _ in 0..workers {
            sc.spawn(|| {
                loop {
                    let i = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                    let Some(effect) = list.get(i) else { break };
                    let base = if effect.calibration_payloads.is_some() { &partial } else { &full };
                    let r = row(effect, base, opts, h);
                    if let Ok(mut d) = done.lock() {
                        d[i] = Some(r);
                    }
                }
            });
        }
    });
    let effects = rows
        .into_iter()
        .map(|r| r.unwrap_or_else(|| Err(crate::error::ModelError::Dimension("a robustness row did not finish".into()))))
        .collect::<Result<Vec<_>>>()?;
    Ok(RobustnessReport { effects })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_effect_costs_what_it_should_and_recalibration_recovers_most() {
        let opts = RobustnessOptions {
            capture: CaptureOptions { payloads_kg: vec![0.0, 4.5, 9.0], seconds_per_payload: 30.0, ..Default::default() },
            ..Default::default()
        };
        let r = robustness(&SimConfig::default(), &opts).expect("runs");
        let by = |name: &str| r.effects.iter().find(|e| e.name.starts_with(name)).unwrap_or_else(|| panic!("no row {name}")).clone();
        let none = by("none");
        assert!(none.rms_deg < 1.0 && none.worst_deg >= none.rms_deg, "{none:?}");
        for e in &r.effects {
            assert!(e.rms_deg.is_finite() && e.recalibrated_rms_deg.is_finite() && e.antagonist_rms_deg.is_finite(), "{e:?}");
            assert!(!e.size.is_empty());
        }
        // A 10 K ramp moves every tank of X7R by about 0.5 % and of C0G by at
        // most 0.03 %, but alike on both coils of a half, a direction the
        // two-variable fit barely feels (docs/experiments.md): within a
        // fifth of a degree of the floor either way.
        for t in [by("temperature ramp, C0G"), by("temperature ramp, X7R")] {
            assert!((t.rms_deg - none.rms_deg).abs() < 0.2, "{t:?} against {none:?}");
        }
        // Metal biases one coil: the calibration as it was suffers, a recalibration recovers.
        // The payload row names what it left out of this capture's payloads.
        assert_eq!(by("9 kg").size, "calibrated at 0 and 4.5 kg; used at 9 kg");
        assert_eq!(listed(&[0.0, 2.3, 4.5, 6.8]), "0, 2.3, 4.5 and 6.8");
        let metal = by("metal");
        assert!(metal.rms_deg > 1.5 * none.rms_deg && metal.recalibrated_rms_deg < metal.rms_deg, "{metal:?}");
        // Growing coils move the inductances with the pressure, which a
        // calibration at the same pressures mostly absorbs.
        let growth = by("coils growing");
        assert!(growth.rms_deg > 2.0 * none.rms_deg && growth.recalibrated_rms_deg < growth.rms_deg, "{growth:?}");
    }
}
