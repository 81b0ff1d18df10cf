//! The simulated joint as the host sees it.

use nalgebra::{Rotation3, Vector3};

use crate::error::Result;
use crate::inductance::inductance_from_frequency;
use crate::kinematics::{Bend, bend_from_rotation};
use crate::sim::joint::{SimConfig, SimJoint};
use crate::sim::ldc::{ConversionSettings, code_to_frequency, ideal_code, noisy_code};
use crate::sim::sensor::PIN_CAPACITANCE_F;

/// Physics step of the plant, seconds (the mock steps at the same 1 ms).
pub const PHYSICS_DT_S: f64 = 1e-3;

/// How the rig's LDC1614 converts: the host's default configuration
/// (40 MHz reference, RCOUNT 0x04D6, dividers 1).
pub const READOUT: ConversionSettings = ConversionSettings { f_ref_hz: 40e6, fin_divider: 1, offset: 0, rcount: 0x04D6 };

/// One reading of the sensor and of the ground truths.
#[derive(Debug, Clone)]
pub struct Reading {
    /// Virtual time, seconds.
    pub t_s: f64,
    /// The four inductances as the host computes them from the codes, henries.
    pub inductance_h: [f64; 4],
    /// What the IMU reports: the tip's rotation relative to the base (noisy, biased).
    pub imu: Rotation3<f64>,
    /// The tip's true rotation.
    pub true_rotation: Rotation3<f64>,
    /// The tip's true position, metres (what motion capture would see).
    pub true_tip_m: Vector3<f64>,
    /// Bellows pressures, pascals.
    pub pressures_pa: [f64; 4],
}

impl Reading {
    /// The IMU's orientation read as one constant-curvature section (û, v̂).
    pub fn imu_bend(&self) -> Result<Bend> {
        Ok(bend_from_rotation(&self.imu)?.0)
    }

    /// The tip's true z-axis.
    pub fn true_axis(&self) -> Vector3<f64> {
        self.true_rotation * Vector3::z()
    }

    /// The IMU's z-axis.
    pub fn imu_axis(&self) -> Vector3<f64> {
        self.imu * Vector3::z()
    }
}

/// A simulated joint with its readout, in virtual time.
#[derive(Debug, Clone)]
pub struct Rig {
    joint: SimJoint,
    /// The capacitance the host assumes per tank: the nominal part plus the pin.
    host_capacitance_f: [f64; 4],
    /// Whether conversion noise is drawn.
    noise: bool,
}

impl Rig {
    /// Builds the joint of `config` (its as-built errors drawn from its seed),
    /// pressurised at `p_base_pa` and settled.
    pub fn new(config: &SimConfig, p_base_pa: f64) -> Result<Self> {
        let mut joint = SimJoint::new(config)?;
        joint.set_commands_pa([p_base_pa; 4])?;
        joint.settle()?;
        let c = config.geometry.tank_capacitance_f + PIN_CAPACITANCE_F;
        Ok(Rig { joint, host_capacitance_f: [c; 4], noise: true })
    }

    /// The plant.
    pub fn joint(&self) -> &SimJoint {
        &self.joint
    }

    /// The plant, to change its commands, payload or tip force.
    pub fn joint_mut(&mut self) -> &mut SimJoint {
        &mut self.joint
    }

    /// Advances the plant by `duration_s` (rounded to whole physics steps).
    pub fn run_for(&mut self, duration_s: f64) {
        let n = (duration_s / PHYSICS_DT_S).round().max(0.0) as usize;
        for _ in 0..n {
            self.joint.step(PHYSICS_DT_S);
        }
    }

    /// The inductances the host computes from tanks at `f_hz`: a code
    /// counts f against the reference clock as it runs now, and the host
    /// divides by the nominal clock and assumes the nominal capacitance.
    fn host_inductances(&mut self, f_hz: [f64; 4]) -> Result<[f64; 4]> {
        let clock = self.joint.reference_clock_scale(false);
        let mut inductance_h = [0.0; 4];
        for c in 0..4 {
            let f = f_hz[c] / clock;
            let code = if self.noise { noisy_code(&READOUT, f, self.joint.rng()) } else { ideal_code(&READOUT, f) };
            inductance_h[c] = inductance_from_frequency(code_to_frequency(&READOUT, code), self.host_capacitance_f[c])?;
        }
        Ok(inductance_h)
    }

    /// Reads the coils on the opposite bellows ([`crate::sim::sensor::OPPOSITE_CHANNELS`]:
    /// L3a, L4a, L1b, L2b) as the host would through a second LDC1614 on
    /// the same clock, henries.
    pub fn read_opposite(&mut self) -> Result<[f64; 4]> {
        let f = self.joint.opposite_frequencies_hz()?;
        self.host_inductances(f)
    }

    /// Reads the sensor, the IMU and the truth now.
    pub fn read(&mut self) -> Result<Reading> {
        let f = self.joint.frequencies_hz()?;
        let inductance_h = self.host_inductances(f)?;
        let imu = self.joint.imu_reading().to_rotation_matrix();
        let tip = self.joint.tip_frame();
        Ok(Reading {
            t_s: self.joint.time_s(),
            inductance_h,
            imu,
            true_rotation: tip.rotation,
            true_tip_m: tip.translation.vector,
            pressures_pa: self.joint.pressures_pa(),
        })
    }
}
