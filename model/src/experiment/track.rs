//! Section IV-C: orientation control from inductance (or IMU) feedback, a
//! pseudo-random sequence of steps (Table V).
//!
//! The loop runs at the controller's period (15 ms, as the paper's LabVIEW
//! loop); each tick reads the sensor once — the simulated sensor rate is the
//! loop rate, 66.7 Hz — estimates, steps the controller and commands the
//! regulators, then the plant advances one period in 1 ms physics steps.
//! The tracking error of a tick is the angle between the setpoint's tip
//! z-axis (the whole joint's (u, v) read as one constant-curvature section)
//! and the measured one: the IMU's (as the paper, which took the IMU as
//! ground truth) and, beside it, the simulator's true pose.

use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

use super::calibrate::Calibrator;
use super::rig::Rig;
use super::stats::{PairedT, mean, paired_t, rms, sd};
use crate::control::{Controller, ControllerConfig};
use crate::error::{ModelError, Result};
use crate::kinematics::{Bend, angle_between, bend_rotation};
use crate::sim::rng::SimRng;

/// Where the controller's estimate comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Feedback {
    /// The inductance sensors through the calibration.
    Inductance,
    /// The IMU read as one constant-curvature section.
    Imu,
}

impl Feedback {
    /// The name used on the command line and in JSON.
    pub fn name(self) -> &'static str {
        match self {
            Feedback::Inductance => "inductance",
            Feedback::Imu => "imu",
        }
    }
}

/// Seed of the step sequence: fixed, so every run tracks the same steps.
pub const STEP_SEQUENCE_SEED: u64 = 0x57E9_5EED;

/// The experiment's protocol.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrackOptions {
    /// Payload at the end of the arm, kilograms.
    pub payload_kg: f64,
    /// Feedback source.
    pub feedback: Feedback,
    /// The controller.
    pub controller: ControllerConfig,
    /// Length of each step, seconds (10).
    pub step_s: f64,
    /// Steps in the sequence (10).
    pub steps: usize,
    /// Times the sequence is run (3).
    pub repeats: usize,
    /// Window at the start and at the end of each step, seconds (5).
    pub window_s: f64,
    /// How the paper's step levels are read (docs/experiments.md).
    pub levels: Levels,
}

/// The paper gives the step levels as "60°, 30° and 0° for 0 kg" without a
/// sign. Read as signed, u and v each take ±60°, ±30° or 0°; read as
/// unsigned, only 0°, 30° or 60°, and a step moves about half as far.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub enum Levels {
    /// ±top, ±top/2, 0.
    Signed,
    /// 0, top/2, top: what the paper most likely meant (docs/experiments.md).
    #[default]
    Unsigned,
}

impl TrackOptions {
    /// The paper's protocol for a payload: k_d = 0 unloaded, 0.1 with load.
    pub fn paper(payload_kg: f64, feedback: Feedback) -> Self {
        let controller = ControllerConfig { k_d: if payload_kg > 0.0 { 0.1 } else { 0.0 }, ..ControllerConfig::default() };
        TrackOptions { payload_kg, feedback, controller, step_s: 10.0, steps: 10, repeats: 3, window_s: 5.0, levels: Levels::Unsigned }
    }

    /// Checks the protocol.
    pub fn validate(&self) -> Result<()> {
        self.controller.validate()?;
        if !(self.window_s > 0.0 && self.step_s >= self.window_s && self.steps > 0 && self.repeats > 0) {
            return Err(ModelError::Geometry("track: steps, repeats and a window no longer than a step are needed".into()));
        }
        Ok(())
    }
}

/// The step levels for a payload: ±60°, ±30°, 0° unloaded; ±25°, ±12.5°, 0°
/// from 4.5 kg up (what the joint can reach against the load); unsigned,
/// only the non-negative ones.
pub fn step_levels_rad(payload_kg: f64, levels: Levels) -> Vec<f64> {
    let top = if payload_kg >= 4.5 { 25f64 } else { 60f64 }.to_radians();
    match levels {
        Levels::Signed => vec![-top, -top / 2.0, 0.0, top / 2.0, top],
        Levels::Unsigned => vec![0.0, top / 2.0, top],
    }
}

/// The fixed pseudo-random sequence of `steps` setpoints: each a combination
/// of a u and a v level, never the same as the one before.
pub fn step_sequence(payload_kg: f64, steps: usize, levels: Levels) -> Vec<Bend> {
    let levels = step_levels_rad(payload_kg, levels);
    let mut rng = SimRng::new(STEP_SEQUENCE_SEED);
    let mut out: Vec<Bend> = Vec::with_capacity(steps);
    while out.len() < steps {
        let pick = |rng: &mut SimRng| levels[(rng.next_u64() % levels.len() as u64) as usize];
        let b = Bend { u_rad: pick(&mut rng), v_rad: pick(&mut rng) };
        if out.last() != Some(&b) && !(out.is_empty() && b == Bend::STRAIGHT) {
            out.push(b);
        }
    }
    out
}

/// Errors of one step, degrees.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct StepErrors {
    /// The setpoint, degrees (u, v).
    pub setpoint_deg: [f64; 2],
    /// RMS against the IMU over the first window.
    pub first_rms_deg: f64,
    /// RMS against the IMU over the last window.
    pub last_rms_deg: f64,
    /// RMS against the true pose over the first window.
    pub first_true_rms_deg: f64,
    /// RMS against the true pose over the last window.
    pub last_true_rms_deg: f64,
}

/// One controller tick, for plots.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct TrackTick {
    /// Virtual time, seconds.
    pub t_s: f64,
    /// Setpoint (u, v), radians.
    pub setpoint_rad: [f64; 2],
    /// The feedback estimate (u, v), radians.
    pub estimate_rad: [f64; 2],
    /// The IMU's (û, v̂), radians.
    pub imu_rad: [f64; 2],
    /// Commanded pressures, pascals.
    pub pressures_pa: [f64; 4],
}

/// Table V for one condition.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TrackReport {
    /// Payload, kilograms.
    pub payload_kg: f64,
    /// Feedback.
    pub feedback: Feedback,
    /// Mean over steps of the first-window RMS against the IMU.
    pub first_5s_rms_deg: f64,
    /// Its SD over steps.
    pub first_5s_sd_deg: f64,
    /// Mean over steps of the last-window RMS against the IMU.
    pub last_5s_rms_deg: f64,
    /// Its SD over steps.
    pub last_5s_sd_deg: f64,
    /// The same against the true pose.
    pub first_5s_true_rms_deg: f64,
    /// The same against the true pose.
    pub last_5s_true_rms_deg: f64,
    /// Mean angle between consecutive setpoints' tip axes (the first from straight), degrees.
    pub mean_step_deg: f64,
    /// Ticks where the controller held (no usable estimate).
    pub held_ticks: usize,
    /// Ticks where a pressure difference sat at its limit.
    pub saturated_ticks: usize,
    /// Every step.
    pub steps: Vec<StepErrors>,
    /// Every tick (not serialised: for plots).
    #[serde(skip)]
    pub ticks: Vec<TrackTick>,
}

/// The paper's Table V: (first 5 s, last 5 s) for (payload, feedback).
pub fn paper_table5(payload_kg: f64, feedback: Feedback) -> Option<(f64, f64)> {
    let unloaded = payload_kg == 0.0;
    let loaded = payload_kg == 9.0;
    match feedback {
        Feedback::Imu if unloaded => Some((13.53, 2.48)),
        Feedback::Inductance if unloaded => Some((13.79, 2.98)),
        Feedback::Imu if loaded => Some((8.18, 1.02)),
        Feedback::Inductance if loaded => Some((8.10, 1.30)),
        _ => None,
    }
}

fn axis(b: Bend) -> Vector3<f64> {
    bend_rotation(b) * Vector3::z()
}

/// Runs the tracking experiment on `rig` with `calibration` for inductance feedback.
pub fn track(rig: &mut Rig, calibration: &Calibrator, h_m: f64, opts: &TrackOptions) -> Result<TrackReport> {
    opts.validate()?;
    let cfg = opts.controller;
    rig.joint_mut().set_payload_kg(opts.payload_kg)?;
    rig.joint_mut().set_tip_force_n([0.0; 3])?;
    rig.joint_mut().set_commands_pa([cfg.p_base_pa; 4])?;
    rig.joint_mut().settle()?;
    let mut ctrl = Controller::new(cfg)?;
    ctrl.start_from(rig.joint().pressures_pa());
    let ticks_per_step = (opts.step_s / cfg.period_s).round() as usize;
    let sequence = step_sequence(opts.payload_kg, opts.steps, opts.levels);
    let mut steps = Vec::with_capacity(opts.steps * opts.repeats);
    let mut ticks = Vec::with_capacity(ticks_per_step * opts.steps * opts.repeats);
    let (mut held_ticks, mut saturated_ticks) = (0, 0);
    let mut t = 0.0;
    let (mut previous, mut step_sizes) = (Bend::STRAIGHT, Vec::new());
    for _ in 0..opts.repeats {
        for &sp in &sequence {
            let target = axis(sp);
            step_sizes.push(angle_between(&axis(previous), &target).to_degrees());
            previous = sp;
            let (mut first, mut last, mut first_true, mut last_true) = (vec![], vec![], vec![], vec![]);
            for i in 0..ticks_per_step {
                let r = rig.read()?;
                let imu = r.imu_bend().unwrap_or(Bend { u_rad: f64::NAN, v_rad: f64::NAN });
                let estimate = match opts.feedback {
                    Feedback::Imu => imu,
                    Feedback::Inductance => {
                        calibration.pose(r.inductance_h, h_m).map(|p| p.overall).unwrap_or(Bend { u_rad: f64::NAN, v_rad: f64::NAN })
                    }
                };
                let in_step = i as f64 * cfg.period_s;
                let (e, et) = (angle_between(&target, &r.imu_axis()).to_degrees(), angle_between(&target, &r.true_axis()).to_degrees());
                if in_step < opts.window_s {
                    first.push(e);
                    first_true.push(et);
                }
                if in_step >= opts.step_s - opts.window_s - 1e-9 {
                    last.push(e);
                    last_true.push(et);
                }
                let out = ctrl.step(t, sp, estimate);
                held_ticks += usize::from(out.held);
                saturated_ticks += usize::from(out.saturated.iter().any(|s| *s));
                rig.joint_mut().set_commands_pa(out.pressures_pa)?;
                ticks.push(TrackTick {
                    t_s: t,
                    setpoint_rad: [sp.u_rad, sp.v_rad],
                    estimate_rad: [estimate.u_rad, estimate.v_rad],
                    imu_rad: [imu.u_rad, imu.v_rad],
                    pressures_pa: out.pressures_pa,
                });
                rig.run_for(cfg.period_s);
                t += cfg.period_s;
            }
            steps.push(StepErrors {
                setpoint_deg: [sp.u_rad.to_degrees(), sp.v_rad.to_degrees()],
                first_rms_deg: rms(&first),
                last_rms_deg: rms(&last),
                first_true_rms_deg: rms(&first_true),
                last_true_rms_deg: rms(&last_true),
            });
        }
    }
    let col = |f: fn(&StepErrors) -> f64| steps.iter().map(f).collect::<Vec<f64>>();
    let (first, last) = (col(|s| s.first_rms_deg), col(|s| s.last_rms_deg));
    Ok(TrackReport {
        payload_kg: opts.payload_kg,
        feedback: opts.feedback,
        first_5s_rms_deg: mean(&first),
        first_5s_sd_deg: sd(&first),
        last_5s_rms_deg: mean(&last),
        last_5s_sd_deg: sd(&last),
        first_5s_true_rms_deg: mean(&col(|s| s.first_true_rms_deg)),
        last_5s_true_rms_deg: mean(&col(|s| s.last_true_rms_deg)),
        mean_step_deg: mean(&step_sizes),
        held_ticks,
        saturated_ticks,
        steps,
        ticks,
    })
}

/// The paired comparison of the two feedback types, per step (as the paper's t-test).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Comparison {
    /// Inductance − IMU over the first windows.
    pub first_5s: Option<PairedT>,
    /// Inductance − IMU over the last windows.
    pub last_5s: Option<PairedT>,
}

/// Pairs the steps of an inductance run with those of an IMU run.
pub fn compare(inductance: &TrackReport, imu: &TrackReport) -> Comparison {
    let col = |r: &TrackReport, f: fn(&StepErrors) -> f64| r.steps.iter().map(f).collect::<Vec<f64>>();
    Comparison {
        first_5s: paired_t(&col(inductance, |s| s.first_rms_deg), &col(imu, |s| s.first_rms_deg)),
        last_5s: paired_t(&col(inductance, |s| s.last_rms_deg), &col(imu, |s| s.last_rms_deg)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::experiment::calibrate::{CaptureOptions, calibrate_rig};
    use crate::sim::joint::SimConfig;

    #[test]
    fn the_sequence_is_fixed_and_feasible() {
        let a = step_sequence(0.0, 10, Levels::Signed);
        assert_eq!(a, step_sequence(0.0, 10, Levels::Signed));
        // Unsigned: every component 0, 30 or 60 degrees, both used.
        let u = step_sequence(0.0, 10, Levels::Unsigned);
        let allowed = [0.0, 30f64.to_radians(), 60f64.to_radians()];
        assert!(u.iter().all(|b| [b.u_rad, b.v_rad].iter().all(|x| allowed.iter().any(|a| (a - x).abs() < 1e-12))));
        assert!(u.iter().any(|b| b.u_rad > 1.0) && u.iter().any(|b| (b.v_rad - allowed[1]).abs() < 1e-12));
        assert!(a.windows(2).all(|w| w[0] != w[1]));
        assert!(a.iter().all(|b| b.u_rad.abs() <= 60f64.to_radians() + 1e-12 && b.theta_rad() < 90f64.to_radians()));
        assert!(step_sequence(9.0, 10, Levels::Signed).iter().all(|b| b.u_rad.abs() <= 25f64.to_radians() + 1e-12));
        assert!(TrackOptions { window_s: 20.0, ..TrackOptions::paper(0.0, Feedback::Imu) }.validate().is_err());
    }

    #[test]
    fn a_shortened_run_converges() {
        let sim = SimConfig::default();
        let h = sim.geometry.cable_length_m;
        let mut rig = Rig::new(&sim, 0.2e6).expect("builds");
        let opts = CaptureOptions { payloads_kg: vec![0.0], seconds_per_payload: 60.0, ..Default::default() };
        let cal = Calibrator::TwoVariable(calibrate_rig(&mut rig, &opts, h).expect("calibrates").calibration);
        let t = TrackOptions { steps: 3, repeats: 1, ..TrackOptions::paper(0.0, Feedback::Inductance) };
        let r = track(&mut rig, &cal, h, &t).expect("tracks");
        assert!(r.first_5s_rms_deg >= 3.0 * r.last_5s_rms_deg, "{r:?}");
        assert!(r.last_5s_true_rms_deg < 3.0, "{r:?}");
        assert_eq!(r.held_ticks, 0);
        assert!(r.ticks.iter().all(|k| k.pressures_pa.iter().all(|p| (0.0..=0.41e6).contains(p))));
    }
}
