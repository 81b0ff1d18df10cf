//! The IMU on the distal plate: ground truth with the errors of a real one.
//!
//! Mounting: the IMU's axes are aligned with the distal plate's frame, and it
//! is tared with the joint straight, so its tared orientation is the plate's
//! rotation relative to the base, expressed in base axes. The reading is
//! q_bias · q_true · q_noise, where q_bias is a fixed small rotation (drawn
//! once from the seed, default magnitude 0.5°) and q_noise a fresh random
//! rotation per reading (default 0.25° 1σ per axis), together about the
//! paper's ±1° dynamic accuracy.

use nalgebra::{Rotation3, UnitQuaternion, Vector3};

use super::rng::SimRng;

/// Error model of the IMU.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ImuParams {
    /// 1σ of the white orientation noise per axis, radians.
    pub noise_rad: f64,
    /// Magnitude of the fixed bias rotation, radians.
    pub bias_rad: f64,
}

impl Default for ImuParams {
    fn default() -> Self {
        ImuParams { noise_rad: 0.25f64.to_radians(), bias_rad: 0.5f64.to_radians() }
    }
}

/// A simulated IMU with its bias drawn.
#[derive(Debug, Clone)]
pub struct SimImu {
    params: ImuParams,
    bias: UnitQuaternion<f64>,
}

impl SimImu {
    /// Draws the bias direction from `rng`.
    pub fn new(params: ImuParams, rng: &mut SimRng) -> Self {
        let axis = Vector3::new(rng.normal(), rng.normal(), rng.normal());
        let axis = if axis.norm() > 0.0 { axis.normalize() } else { Vector3::x() };
        SimImu { params, bias: UnitQuaternion::from_scaled_axis(axis * params.bias_rad) }
    }

    /// A reading of the plate's rotation `truth`.
    pub fn read(&self, truth: &Rotation3<f64>, rng: &mut SimRng) -> UnitQuaternion<f64> {
        let n = self.params.noise_rad;
        let noise = UnitQuaternion::from_scaled_axis(Vector3::new(n * rng.normal(), n * rng.normal(), n * rng.normal()));
        self.bias * UnitQuaternion::from_rotation_matrix(truth) * noise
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
            worst = worst.max(imu.read(&truth, &mut rng).angle_to(&tq));
        }
        assert!(worst.to_degrees() > 0.3 && worst.to_degrees() < 2.5, "{}", worst.to_degrees());
        let exact = SimImu::new(ImuParams { noise_rad: 0.0, bias_rad: 0.0 }, &mut rng);
        assert!(exact.read(&truth, &mut rng).angle_to(&tq) < 1e-12);
    }
}
