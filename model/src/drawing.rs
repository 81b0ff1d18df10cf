//! The joint as lines in space, for a figure drawn from the model (so that
//! it stays true to the geometry): the cable, the four bellows of each half,
//! every coil, the three plates, the arm and the frames at the plates.
//! Pure geometry in the base frame (metres); drawing it is the caller's.

use nalgebra::{Point3, Vector3};

use crate::error::Result;
use crate::geometry::JointGeometry;
use crate::kinematics::{Bend, Frame, frame_along};

/// Points along one section's backbone and bellows are this far apart, metres.
const STEP_M: f64 = 2e-3;

/// Points on a drawn circle.
const CIRCLE_POINTS: usize = 48;

/// The joint's lines at one pose.
#[derive(Debug, Clone)]
pub struct JointDrawing {
    /// The central cable, base to tip.
    pub cable: Vec<Point3<f64>>,
    /// The bellows centre-lines: 1–4 of the proximal half, then 1–4 of the distal.
    pub bellows: Vec<Vec<Point3<f64>>>,
    /// Every coil as a closed circle, proximal half first, bellows by bellows.
    pub coils: Vec<Vec<Point3<f64>>>,
    /// The base, middle and top plates as closed circles.
    pub plates: Vec<Vec<Point3<f64>>>,
    /// The arm on the top plate, from its centre along its z-axis (empty without one).
    pub arm: Vec<Point3<f64>>,
    /// Frames at the base, the middle plate and the top plate.
    pub frames: [Frame; 3],
}

/// The joint of `geometry` with its proximal half bent by `proximal` and its
/// distal half by `distal`, with an arm of `arm_m` (0: none) on the top plate.
pub fn draw(geometry: &JointGeometry, proximal: Bend, distal: Bend, arm_m: f64) -> Result<JointDrawing> {
    geometry.validate()?;
    proximal.check()?;
    distal.check()?;
    let hs = geometry.half_length_m();
    let b = geometry.bellows_offset_m;
    let offsets = [Vector3::new(b, 0.0, 0.0), Vector3::new(0.0, b, 0.0), Vector3::new(-b, 0.0, 0.0), Vector3::new(0.0, -b, 0.0)];
    let base = Frame::identity();
    let middle = frame_along(proximal, hs, hs);
    let top = middle * frame_along(distal, hs, hs);
    // The frame at arc length s of the joint's backbone.
    let at = |s: f64| if s <= hs { frame_along(proximal, hs, s) } else { middle * frame_along(distal, hs, s - hs) };
    let steps = (2.0 * hs / STEP_M).ceil() as usize;
    let along = |offset: Vector3<f64>, from: f64, to: f64| -> Vec<Point3<f64>> {
        let n = ((to - from) / STEP_M).ceil().max(1.0) as usize;
        (0..=n).map(|k| at(from + (to - from) * k as f64 / n as f64) * Point3::from(offset)).collect()
    };
    let cable = (0..=steps).map(|k| at(2.0 * hs * k as f64 / steps as f64) * Point3::origin()).collect();
    let mut bellows = Vec::with_capacity(8);
    for (from, to) in [(0.0, hs), (hs, 2.0 * hs)] {
        for o in offsets {
            bellows.push(along(o, from, to));
        }
    }
    // A circle of radius r about `centre` in a frame's xy-plane.
    let circle = |f: &Frame, centre: Vector3<f64>, r: f64| -> Vec<Point3<f64>> {
        (0..=CIRCLE_POINTS)
            .map(|k| {
                let t = std::f64::consts::TAU * k as f64 / CIRCLE_POINTS as f64;
                f * Point3::from(centre + Vector3::new(r * t.cos(), r * t.sin(), 0.0))
            })
            .collect()
    };
    let mut coils = Vec::new();
    for start in [0.0, hs] {
        for o in offsets {
            for &s in &geometry.circuit.arc_positions_m {
                coils.push(circle(&at(start + s), o, geometry.loop_radius_m));
            }
        }
    }
    let plate_r = b + geometry.loop_radius_m;
    let plates = [base, middle, top].iter().map(|f| circle(f, Vector3::zeros(), plate_r)).collect();
    let arm = if arm_m > 0.0 { vec![top * Point3::origin(), top * Point3::new(0.0, 0.0, arm_m)] } else { Vec::new() };
    Ok(JointDrawing { cable, bellows, coils, plates, arm, frames: [base, middle, top] })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kinematics::JointPose;

    #[test]
    fn the_drawing_ends_where_the_kinematics_put_the_tip() {
        let g = JointGeometry::default();
        let (p, d) = (Bend { u_rad: 0.2, v_rad: -0.3 }, Bend { u_rad: -0.1, v_rad: 0.4 });
        let dr = draw(&g, p, d, 0.38).expect("a valid pose");
        let pose = JointPose::from_halves(p, d, g.cable_length_m).expect("pose");
        let tip = dr.cable.last().expect("points");
        assert!((tip.coords - pose.tip_position_m()).norm() < 1e-12);
        assert!((dr.frames[2].translation.vector - pose.tip_position_m()).norm() < 1e-12);
        // Every coil of every bellows of both halves, each a circle of the loop radius about its bellows.
        assert_eq!(dr.coils.len(), 2 * 4 * g.circuit.arc_positions_m.len());
        assert_eq!(dr.bellows.len(), 8);
        let arm = dr.arm[1] - dr.arm[0];
        assert!((arm.norm() - 0.38).abs() < 1e-12);
        // The arm leaves the top plate along its normal.
        assert!((arm.normalize() - pose.tip_axis()).norm() < 1e-12);
    }

    #[test]
    fn a_straight_joint_is_a_straight_cable_with_bellows_at_b() {
        let g = JointGeometry::default();
        let dr = draw(&g, Bend::STRAIGHT, Bend::STRAIGHT, 0.0).expect("straight");
        assert!(dr.cable.iter().all(|p| p.x.abs() < 1e-12 && p.y.abs() < 1e-12));
        assert!(dr.bellows[0].iter().all(|p| (p.x - g.bellows_offset_m).abs() < 1e-12));
        assert!(dr.arm.is_empty());
        assert!(draw(&g, Bend { u_rad: f64::NAN, v_rad: 0.0 }, Bend::STRAIGHT, 0.0).is_err());
    }
}
