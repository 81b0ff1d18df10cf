//! The IMU on the distal plate: ground truth with the errors of a real one.
//!
//! Mounting: the IMU's axes are aligned with the distal plate's frame, and it
//! is tared with the joint straight, so its tared orientation is the plate's
//! rotation relative to the base, expressed in base axes. The reading is
//! q_bias · q_true · q_noise, where q_bias is a fixed small rotation (drawn
//! once from the seed, default magnitude 0.5°) and q_noise a fresh random
//! rotation per reading (default 0.25° 1σ per axis), together about the
//! paper's ±1° dynamic accuracy.
//!
//! Two errors of time come on top:
//! - **latency:** a reading is of the plate as it was `latency_s` ago (the
//!   filter's update and the serial frame); [`super::SimJoint`] keeps the
//!   history.
//! - **drift of the tare:** with the magnetometer off, the heading is the
//!   gyro's integral, and its residual bias turns the tared frame about the
//!   vertical (base z, gravity) at a steady rate, its sign drawn from the
//!   seed. Tilt stays referenced to gravity, so only the heading drifts.

use nalgebra::{Rotation3, UnitQuaternion, Vector3};

use super::rng::SimRng;

/// Error model of the IMU.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ImuParams {
    /// 1σ of the white orientation noise per axis, radians.
    pub noise_rad: f64,
    /// Magnitude of the fixed bias rotation, radians.
    pub bias_rad: f64,
    /// Age of a reading when it is reported, seconds.
    #[serde(default)]
    pub latency_s: f64,
    /// Rate at which the tared heading turns about the vertical, rad/s.
    #[serde(default)]
    pub heading_drift_rad_per_s: f64,
}

impl Default for ImuParams {
    fn default() -> Self {
        ImuParams {
            noise_rad: 0.25f64.to_radians(),
            bias_rad: 0.5f64.to_radians(),
            latency_s: 0.005,
            heading_drift_rad_per_s: (3.0f64 / 3600.0).to_radians(),
        }
    }
}

impl ImuParams {
    /// A perfect IMU: no noise, bias, latency or drift.
    pub const PERFECT: ImuParams = ImuParams { noise_rad: 0.0, bias_rad: 0.0, latency_s: 0.0, heading_drift_rad_per_s: 0.0 };

    /// Checks every field.
    pub fn validate(&self) -> crate::error::Result<()> {
        for (what, v, max) in [
            ("IMU noise (rad)", self.noise_rad, 0.5),
            ("IMU bias (rad)", self.bias_rad, 0.5),
            ("IMU latency (s)", self.latency_s, 1.0),
            ("IMU heading drift (rad/s)", self.heading_drift_rad_per_s, 0.01),
        ] {
            crate::error::finite(what, v)?;
            if !(0.0..=max).contains(&v) {
                return Err(crate::error::ModelError::OutOfRange { what, value: v, min: 0.0, max });
            }
        }
        Ok(())
    }
}

/// A simulated IMU with its bias drawn.
#[derive(Debug, Clone)]
pub struct SimImu {
    params: ImuParams,
    bias: UnitQuaternion<f64>,
    /// +1 or −1: which way the heading drifts.
    drift_sign: f64,
}

impl SimImu {
    /// Draws the bias direction from `rng`.
    pub fn new(params: ImuParams, rng: &mut SimRng) -> Self {
        let axis = Vector3::new(rng.normal(), rng.normal(), rng.normal());
        let axis = if axis.norm() > 0.0 { axis.normalize() } else { Vector3::x() };
        let drift_sign = if rng.uniform() < 0.5 { -1.0 } else { 1.0 };
        SimImu { params, bias: UnitQuaternion::from_scaled_axis(axis * params.bias_rad), drift_sign }
    }

    /// Parameters.
    pub fn params(&self) -> &ImuParams {
        &self.params
    }

    /// The tared frame's turn about the vertical `t_s` after the tare, radians.
    pub fn heading_drift_rad(&self, t_s: f64) -> f64 {
        self.drift_sign * self.params.heading_drift_rad_per_s * t_s.max(0.0)
    }

    /// A reading at time `t_s` (since the tare) of the plate's rotation
    /// `truth` (already as old as the latency).
    pub fn read(&self, truth: &Rotation3<f64>, t_s: f64, rng: &mut SimRng) -> UnitQuaternion<f64> {
        let n = self.params.noise_rad;
        let noise = UnitQuaternion::from_scaled_axis(Vector3::new(n * rng.normal(), n * rng.normal(), n * rng.normal()));
        let drift = UnitQuaternion::from_scaled_axis(Vector3::z() * self.heading_drift_rad(t_s));
        drift * self.bias * UnitQuaternion::from_rotation_matrix(truth) * noise
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn errors_are_about_a_degree() {
        let mut rng = SimRng::new(3);
        let imu = SimImu::new(ImuParams::default(), &mut rng);
        let truth = Rotation3::from_axis_angle(&Vector3::y_axis(), 0.4);
        let tq = UnitQuaternion::from_rotation_matrix(&truth);
        let mut worst: f64 = 0.0;
        for _ in 0..1000 {
            worst = worst.max(imu.read(&truth, 0.0, &mut rng).angle_to(&tq));
        }
        assert!(worst.to_degrees() > 0.3 && worst.to_degrees() < 2.5, "{}", worst.to_degrees());
        let exact = SimImu::new(ImuParams::PERFECT, &mut rng);
        assert!(exact.read(&truth, 1e3, &mut rng).angle_to(&tq) < 1e-12);
    }

    #[test]
    fn the_tare_drifts_about_the_vertical_at_its_rate() {
        let mut rng = SimRng::new(5);
        let p = ImuParams { noise_rad: 0.0, bias_rad: 0.0, ..Default::default() };
        let imu = SimImu::new(p, &mut rng);
        let truth = Rotation3::from_axis_angle(&Vector3::y_axis(), 0.6);
        let t = 600.0;
        let r = imu.read(&truth, t, &mut rng);
        // The reading is the truth turned about base z by the drift: its tilt is untouched.
        let turned = UnitQuaternion::from_rotation_matrix(&truth);
        let turn = r * turned.inverse();
        assert!((turn.angle() - p.heading_drift_rad_per_s * t).abs() < 1e-12, "{}", turn.angle());
        assert!(turn.axis().is_some_and(|a| a.z.abs() > 1.0 - 1e-12));
        let z = |q: UnitQuaternion<f64>| q * Vector3::z();
        assert!((z(r).z - z(turned).z).abs() < 1e-12, "the tilt from vertical is kept");
        // 3°/h: 0.5° in 10 minutes.
        assert!((imu.heading_drift_rad(t).abs().to_degrees() - 0.5).abs() < 1e-9);
        assert!(ImuParams { latency_s: -1.0, ..Default::default() }.validate().is_err());
    }
}
