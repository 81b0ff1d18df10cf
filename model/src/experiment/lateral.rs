//! Section IV-B: a lateral tip force towards bellows 1, the end levelled by
//! the controller on IMU feedback, and the displacement no IMU can see
//! (Table IV).
//!
//! Protocol: from rest at P_base, the force ramps from zero over
//! [`LateralOptions::ramp_s`] and then holds while the controller (IMU
//! feedback, setpoint level) keeps the distal plate level. "Entire test" is
//! every tick from the onset of the ramp; "final condition" is the last
//! [`LateralOptions::final_s`]. The x error is the estimate minus the true tip
//! x (the simulator stands in for motion capture); the IMU-only estimate reads
//! the IMU's orientation as one constant-curvature section; the v error is the
//! inductance estimate minus the IMU's v̂, which the paper takes as truth.

use serde::{Deserialize, Serialize};

use super::calibrate::Calibrator;
use super::rig::Rig;
use super::stats::{mean, rms, sd};
use crate::control::{Controller, ControllerConfig};
use crate::error::{ModelError, Result};
use crate::kinematics::{Bend, constant_curvature_reading};

/// The protocol.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LateralOptions {
    /// Force at the distal plate along +x (towards bellows 1), newtons.
    pub force_n: f64,
    /// Ramp duration, seconds.
    pub ramp_s: f64,
    /// Hold after the ramp, seconds.
    pub hold_s: f64,
    /// The final condition: the last this many seconds, seconds.
    pub final_s: f64,
    /// Repetitions (3).
    pub repeats: usize,
    /// The levelling controller.
    pub controller: ControllerConfig,
}

impl Default for LateralOptions {
    /// A force that leaves the levelled joint displaced about 14 mm, as in
    /// Fig. 10 (found by running this experiment; the output reports the
    /// displacement reached).
    fn default() -> Self {
        LateralOptions { force_n: 90.0, ramp_s: 8.0, hold_s: 8.0, final_s: 2.0, repeats: 3, controller: ControllerConfig::default() }
    }
}

/// The errors of one repetition.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct LateralRun {
    /// RMS x error of the inductance estimate, entire test, mm.
    pub x_inductance_entire_mm: f64,
    /// RMS x error of the inductance estimate, final condition, mm.
    pub x_inductance_final_mm: f64,
    /// RMS x error of the IMU-only estimate, entire test, mm.
    pub x_imu_entire_mm: f64,
    /// RMS x error of the IMU-only estimate, final condition, mm.
    pub x_imu_final_mm: f64,
    /// Signed means of the same four, mm.
    pub x_mean_mm: [f64; 4],
    /// RMS v error of the inductance estimate, entire test, degrees.
    pub v_inductance_entire_deg: f64,
    /// RMS v error of the inductance estimate, final condition, degrees.
    pub v_inductance_final_deg: f64,
    /// True lateral displacement at the end, mm.
    pub final_displacement_mm: f64,
    /// IMU tilt at the end (how level the controller got it), degrees.
    pub final_tilt_deg: f64,
}

/// Table IV: each field averaged over the repetitions, SD beside.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct LateralReport {
    /// Each repetition.
    pub runs: Vec<LateralRun>,
}

/// The paper's Table IV: x (IMU entire, IMU final, inductance entire, inductance final) mm.
pub const PAPER_X_ERR_MM: [f64; 4] = [12.10, 14.1, 1.05, 1.27];
/// The paper's Table IV: v (inductance entire, final) degrees.
pub const PAPER_V_ERR_DEG: [f64; 2] = [0.31, 0.41];

impl LateralReport {
    /// Mean and SD over the repetitions of one field.
    pub fn mean_sd(&self, f: impl Fn(&LateralRun) -> f64) -> (f64, f64) {
        let v: Vec<f64> = self.runs.iter().map(f).collect();
        (mean(&v), if v.len() > 1 { sd(&v) } else { 0.0 })
    }
}

/// Runs the lateral experiment on `rig` with the inductance `calibration`.
pub fn lateral(rig: &mut Rig, calibration: &Calibrator, h_m: f64, opts: &LateralOptions) -> Result<LateralReport> {
    opts.controller.validate()?;
    if !(opts.force_n.is_finite() && opts.ramp_s > 0.0 && opts.hold_s >= opts.final_s && opts.final_s > 0.0 && opts.repeats > 0) {
        return Err(ModelError::Geometry("lateral: force, ramp, a hold at least the final window, and repeats are needed".into()));
    }
    let cfg = opts.controller;
    let total = opts.ramp_s + opts.hold_s;
    let ticks = (total / cfg.period_s).round() as usize;
    let mut runs = Vec::with_capacity(opts.repeats);
    rig.joint_mut().set_payload_kg(0.0)?;
    for _ in 0..opts.repeats {
        rig.joint_mut().set_tip_force_n([0.0; 3])?;
        rig.joint_mut().set_commands_pa([cfg.p_base_pa; 4])?;
        rig.joint_mut().settle()?;
        let mut ctrl = Controller::new(cfg)?;
        ctrl.start_from(rig.joint().pressures_pa());
        let (mut xi, mut xm, mut vi) = (vec![], vec![], vec![]);
        let (mut xi_f, mut xm_f, mut vi_f) = (vec![], vec![], vec![]);
        let mut last = None;
        for k in 0..ticks {
            let t = k as f64 * cfg.period_s;
            rig.joint_mut().set_tip_force_n([opts.force_n * (t / opts.ramp_s).min(1.0), 0.0, 0.0])?;
            let r = rig.read()?;
            let imu = r.imu_bend()?;
            let est = calibration.pose(r.inductance_h, h_m)?;
            let (_, imu_frame) = constant_curvature_reading(&r.imu, h_m)?;
            let ex = (est.tip_position_m().x - r.true_tip_m.x) * 1e3;
            let em = (imu_frame.translation.vector.x - r.true_tip_m.x) * 1e3;
            let ev = (est.overall.v_rad - imu.v_rad).to_degrees();
            xi.push(ex);
            xm.push(em);
            vi.push(ev);
            if t >= total - opts.final_s - 1e-9 {
                xi_f.push(ex);
                xm_f.push(em);
                vi_f.push(ev);
            }
            last = Some((r.true_tip_m.x * 1e3, imu.theta_rad().to_degrees()));
            let out = ctrl.step(t, Bend::STRAIGHT, imu);
            rig.joint_mut().set_commands_pa(out.pressures_pa)?;
            rig.run_for(cfg.period_s);
        }
        let (disp, tilt) = last.unwrap_or((f64::NAN, f64::NAN));
        runs.push(LateralRun {
            x_inductance_entire_mm: rms(&xi),
            x_inductance_final_mm: rms(&xi_f),
            x_imu_entire_mm: rms(&xm),
            x_imu_final_mm: rms(&xm_f),
            x_mean_mm: [mean(&xi), mean(&xi_f), mean(&xm), mean(&xm_f)],
            v_inductance_entire_deg: rms(&vi),
            v_inductance_final_deg: rms(&vi_f),
            final_displacement_mm: disp,
            final_tilt_deg: tilt,
        });
    }
    rig.joint_mut().set_tip_force_n([0.0; 3])?;
    Ok(LateralReport { runs })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::experiment::calibrate::{CaptureOptions, calibrate_rig};
    use crate::sim::joint::SimConfig;

    #[test]
    fn inductance_sees_the_displacement_the_imu_cannot() {
        let sim = SimConfig::default();
        let h = sim.geometry.cable_length_m;
        let mut rig = Rig::new(&sim, 0.2e6).expect("builds");
        let opts = CaptureOptions { payloads_kg: vec![0.0, 4.5, 9.0], seconds_per_payload: 60.0, ..Default::default() };
        let cal = Calibrator::TwoVariable(calibrate_rig(&mut rig, &opts, h).expect("calibrates").calibration);
        let r = lateral(&mut rig, &cal, h, &LateralOptions { repeats: 1, ..Default::default() }).expect("runs");
        let run = r.runs[0];
        assert!((11.0..17.0).contains(&run.final_displacement_mm), "{run:?}");
        assert!(run.final_tilt_deg < 1.0, "levelled: {run:?}");
        assert!(run.x_inductance_final_mm <= run.x_imu_final_mm / 5.0, "{run:?}");
    }
}
