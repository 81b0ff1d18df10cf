//! The joint drawn from a pose, in Foxglove's scene primitives.
//!
//! Everything is placed with the model's own kinematics (Eq. 2,
//! `frame_along`): a section is a constant-curvature arc, and a bellows is
//! the same arc at its offset b. A tube along an arc is a chain of short
//! cylinders, each on the chord between two points of the arc and turned
//! with the arc's frame at its middle. A triangle mesh would be smoother and
//! some ten times the bytes at 60 Hz for every viewer.
//!
//! Entities, all in `JOINT/base` and replaced by id on every update:
//! - `sections`: the proximal (blue) and distal (orange) backbones;
//! - `bellows`: the four bellows of each half, translucent, at their minor radius;
//! - `coils`: each sensing coil as a band round its bellows, coloured by its channel's quality;
//! - `plates`: base, middle and top plate;
//! - `arm`: the arm on the top plate and, with a payload, a steel ball at its tip;
//! - `setpoint`: while controlled, the backbone and top plate of the joint at
//!   its setpoint (both halves bent by half of it), as a translucent ghost;
//!   deleted when the joint is not controlled.

use bellows_model::kinematics::{Bend, Frame, frame_along};
use foxglove::messages::{
    Color, CylinderPrimitive, FrameTransform, FrameTransforms, KeyValuePair, Pose, PoseInFrame, Quaternion, SceneEntity,
    SceneEntityDeletion, SceneUpdate, SpherePrimitive, Timestamp, Vector3, scene_entity_deletion,
};
use nalgebra::{Point3 as P3, UnitQuaternion, Vector3 as V3};

use crate::{ChannelQuality, FrameId, JointLook, Snapshot};

/// Cylinders per half-section of the backbone's tube.
const SEGMENTS: usize = 8;
/// A bellows' cylinders are this many backbone segments long: half the
/// primitives (a bellows is wide, and its coil bands hide the joins), for a
/// scene of about 14 kB rather than 20 kB at 60 Hz for every viewer.
const BELLOWS_MERGE: usize = 2;
/// A coil's band: its width along the bellows, and how far it stands out
/// of the bellows' surface, metres (drawn: a few turns of 0.57 mm wire).
const COIL_BAND_M: f64 = 0.002;
const COIL_PROUD_M: f64 = 0.001;
/// The backbone tube's radius, metres (drawn, not measured).
const BACKBONE_RADIUS_M: f64 = 0.004;
/// The plates' thickness, metres (drawn).
const PLATE_THICKNESS_M: f64 = 0.004;
/// The arm's radius, metres (drawn).
const ARM_RADIUS_M: f64 = 0.005;
/// Density of the payload ball (steel), kg/m³: its size shows its mass.
const STEEL_KG_PER_M3: f64 = 7850.0;
/// Channel c's coils: bellows (0-based, at +x, +y, −x, −y) and half (true: distal),
/// as in the paper's Fig. 3 and the estimator's order [L1a, L2a, L3b, L4b].
const CHANNEL_COILS: [(usize, bool); 4] = [(0, true), (1, true), (2, false), (3, false)];

const PROXIMAL: Color = Color { r: 0.20, g: 0.45, b: 0.85, a: 1.0 };
const DISTAL: Color = Color { r: 0.95, g: 0.55, b: 0.15, a: 1.0 };
const BELLOWS: Color = Color { r: 0.80, g: 0.80, b: 0.82, a: 0.35 };
const PLATE: Color = Color { r: 0.35, g: 0.35, b: 0.38, a: 1.0 };
const ARM: Color = Color { r: 0.15, g: 0.15, b: 0.15, a: 1.0 };
const PAYLOAD: Color = Color { r: 0.55, g: 0.57, b: 0.60, a: 1.0 };
const GHOST: Color = Color { r: 0.30, g: 0.85, b: 0.40, a: 0.30 };

/// A channel's colour: green, amber, red; grey when not known.
pub fn quality_color(q: ChannelQuality) -> Color {
    match q {
        // Components of exactly 0 are not sent: 48 coils a scene, 60 scenes a second.
        ChannelQuality::Good => Color { r: 0.0, g: 0.75, b: 0.0, a: 1.0 },
        ChannelQuality::Flagged => Color { r: 1.0, g: 0.70, b: 0.0, a: 1.0 },
        ChannelQuality::Rejected => Color { r: 0.90, g: 0.0, b: 0.0, a: 1.0 },
        ChannelQuality::Unknown => Color { r: 0.55, g: 0.55, b: 0.55, a: 1.0 },
    }
}

/// A time in nanoseconds since 1970 as foxglove's timestamp (saturating in 2106).
pub fn timestamp(t_ns: u64) -> Timestamp {
    let sec = u32::try_from(t_ns / 1_000_000_000).unwrap_or(u32::MAX);
    Timestamp::new(sec, (t_ns % 1_000_000_000) as u32)
}

fn quaternion(q: &UnitQuaternion<f64>) -> Quaternion {
    Quaternion { x: q.i, y: q.j, z: q.k, w: q.w }
}

fn pose_of(f: &Frame) -> Pose {
    let t = f.translation.vector;
    Pose {
        position: Some(Vector3 { x: t.x, y: t.y, z: t.z }),
        orientation: Some(quaternion(&UnitQuaternion::from_rotation_matrix(&f.rotation))),
    }
}

/// The joint's frames at a pose: the arc length along the backbone to a frame.
struct Backbone {
    proximal: Bend,
    distal: Bend,
    hs_m: f64,
    middle: Frame,
}

/// A section's frames at the ends and middles of its tube segments, computed
/// once and shared by the backbone and the four bellows (a bellows is the
/// backbone's arc at an offset).
struct Segments {
    /// 2·SEGMENTS + 1 frames: segment k runs from frame 2k to 2k + 2, its middle is 2k + 1.
    frames: Vec<Frame>,
    /// Each frame's orientation, as a message.
    turns: Vec<Quaternion>,
}

impl Backbone {
    fn new(proximal: Bend, distal: Bend, hs_m: f64) -> Self {
        Backbone { proximal, distal, hs_m, middle: frame_along(proximal, hs_m, hs_m) }
    }

    fn top(&self) -> Frame {
        self.middle * frame_along(self.distal, self.hs_m, self.hs_m)
    }

    /// The frame at arc length `s_m` from the base (0 … 2·hs).
    fn at(&self, s_m: f64) -> Frame {
        if s_m <= self.hs_m {
            frame_along(self.proximal, self.hs_m, s_m)
        } else {
            self.middle * frame_along(self.distal, self.hs_m, s_m - self.hs_m)
        }
    }

    /// The orientation at arc length `s_m`, straight from the rotation
    /// vector: along a constant-curvature section it is (u, v, 0)·s/hs
    /// (Eq. 2's rotation), composed with the middle plate's on the distal
    /// half. The same as converting `at(s).rotation`, at a fraction of the cost.
    fn turn_at(&self, s_m: f64) -> UnitQuaternion<f64> {
        if s_m <= self.hs_m {
            self.local_turn(self.proximal, s_m)
        } else {
            self.local_turn(self.proximal, self.hs_m) * self.local_turn(self.distal, s_m - self.hs_m)
        }
    }

    /// The turn over arc length `s_m` of a section bent by `b`.
    fn local_turn(&self, b: Bend, s_m: f64) -> UnitQuaternion<f64> {
        UnitQuaternion::from_scaled_axis(V3::new(b.u_rad, b.v_rad, 0.0) * (s_m / self.hs_m))
    }

    /// The segments from arc length `from` to `to`, both within one section.
    ///
    /// Along a constant-curvature section the frames are a one-parameter
    /// group, F(s + ds) = F(s)·F(ds), so each frame is the last one times one
    /// step. The turns, about one fixed axis in the section's xy-plane, step
    /// their half-angle's cosine and sine by the same rotation, so that
    /// their z stays exactly 0 as in [`Backbone::local_turn`] (a zero is
    /// not sent). Three trigonometric evaluations a section instead of
    /// two a frame.
    fn segments(&self, from: f64, to: f64) -> Segments {
        let n = 2 * SEGMENTS;
        let ds = (to - from) / n as f64;
        let distal = from >= self.hs_m;
        let (bend, start) = if distal { (self.distal, self.hs_m) } else { (self.proximal, 0.0) };
        let step = frame_along(bend, self.hs_m, ds);
        let rate = V3::new(bend.u_rad, bend.v_rad, 0.0) / self.hs_m;
        let (axis, per_m) = (rate.try_normalize(0.0).unwrap_or_else(V3::x), rate.norm());
        let (sin_step, cos_step) = (0.5 * per_m * ds).sin_cos();
        let (mut sin_h, mut cos_h) = (0.5 * per_m * (from - start)).sin_cos();
        let below = distal.then(|| self.local_turn(self.proximal, self.hs_m));
        let mut f = self.at(from);
        let mut frames = Vec::with_capacity(n + 1);
        let mut turns = Vec::with_capacity(n + 1);
        for _ in 0..=n {
            frames.push(f);
            let local = UnitQuaternion::new_unchecked(nalgebra::Quaternion::new(cos_h, axis.x * sin_h, axis.y * sin_h, 0.0));
            turns.push(quaternion(&below.map_or(local, |b| b * local)));
            f *= step;
            (sin_h, cos_h) = (sin_h * cos_step + cos_h * sin_step, cos_h * cos_step - sin_h * sin_step);
        }
        Segments { frames, turns }
    }
}

impl Segments {
    /// A tube of `radius_m` at `offset` from the backbone, as a chain of
    /// `SEGMENTS / merge` cylinders, each on the chord of its stretch of
    /// arc, turned as the arc at its middle.
    fn tube(&self, offset: V3<f64>, radius_m: f64, color: Color, merge: usize, out: &mut Vec<CylinderPrimitive>) {
        let o = P3::from(offset);
        for k in 0..SEGMENTS / merge {
            let (a, b) = (2 * k * merge, 2 * (k + 1) * merge);
            let (p0, p1) = (self.frames[a] * o, self.frames[b] * o);
            let centre = (p0.coords + p1.coords) * 0.5;
            out.push(CylinderPrimitive {
                pose: Some(Pose {
                    position: Some(Vector3 { x: centre.x, y: centre.y, z: centre.z }),
                    orientation: Some(self.turns[a + merge]),
                }),
                size: Some(Vector3 { x: 2.0 * radius_m, y: 2.0 * radius_m, z: (p1 - p0).norm() }),
                bottom_scale: 1.0,
                top_scale: 1.0,
                color: Some(color),
            });
        }
    }
}

/// The four bellows' offsets from the backbone: bellows 1…4 at +x, +y, −x, −y (Eq. 3).
fn offsets(b_m: f64) -> [V3<f64>; 4] {
    [V3::new(b_m, 0.0, 0.0), V3::new(0.0, b_m, 0.0), V3::new(-b_m, 0.0, 0.0), V3::new(0.0, -b_m, 0.0)]
}

fn entity(look: &JointLook, t: &Timestamp, id: &str) -> SceneEntity {
    SceneEntity { timestamp: Some(*t), frame_id: look.frame(FrameId::Base), id: format!("{}/{id}", look.joint), ..Default::default() }
}

/// The scene of `look` at `s`.
#[allow(clippy::too_many_lines, reason = "the scene's entities in drawing order, one after another")]
pub fn scene_update(look: &JointLook, s: &Snapshot) -> SceneUpdate {
    let g = &look.geometry;
    let hs = g.half_length_m();
    let t = timestamp(s.time_ns);
    let bb = Backbone::new(s.proximal, s.distal, hs);
    let zero = V3::zeros();
    let mut entities = Vec::with_capacity(6);

    let halves = [bb.segments(0.0, hs), bb.segments(hs, 2.0 * hs)];
    let mut sections = entity(look, &t, "sections");
    halves[0].tube(zero, BACKBONE_RADIUS_M, PROXIMAL, 1, &mut sections.cylinders);
    halves[1].tube(zero, BACKBONE_RADIUS_M, DISTAL, 1, &mut sections.cylinders);
    entities.push(sections);

    let mut bellows = entity(look, &t, "bellows");
    for half in &halves {
        for o in offsets(g.bellows_offset_m) {
            half.tube(o, g.loop_radius_m, BELLOWS, BELLOWS_MERGE, &mut bellows.cylinders);
        }
    }
    entities.push(bellows);

    // Each coil as a band round its bellows: a short cylinder just wider
    // than the bellows, at the coil's place, in its channel's colour. The
    // frames at the coils' arc lengths are the same for both bellows of a half.
    let mut coils = entity(look, &t, "coils");
    let band = Vector3 { x: 2.0 * (g.loop_radius_m + COIL_PROUD_M), y: 2.0 * (g.loop_radius_m + COIL_PROUD_M), z: COIL_BAND_M };
    for distal in [false, true] {
        let start = if distal { hs } else { 0.0 };
        for &arc in &g.circuit.arc_positions_m {
            let f = bb.at(start + arc);
            let turn = quaternion(&bb.turn_at(start + arc));
            for (channel, &(bellows, on_distal)) in CHANNEL_COILS.iter().enumerate() {
                if on_distal != distal {
                    continue;
                }
                let c = f * P3::from(offsets(g.bellows_offset_m)[bellows]);
                coils.cylinders.push(CylinderPrimitive {
                    pose: Some(Pose { position: Some(Vector3 { x: c.x, y: c.y, z: c.z }), orientation: Some(turn) }),
                    size: Some(band),
                    bottom_scale: 1.0,
                    top_scale: 1.0,
                    color: Some(quality_color(s.channels[channel])),
                });
            }
        }
    }
    coils.metadata = s
        .channels
        .iter()
        .enumerate()
        .map(|(c, q)| KeyValuePair { key: format!("channel{c}"), value: format!("{q:?}").to_lowercase() })
        .collect();
    entities.push(coils);

    let plate_d = 2.0 * (g.bellows_offset_m + g.loop_radius_m);
    let mut plates = entity(look, &t, "plates");
    for f in [Frame::identity(), bb.middle, bb.top()] {
        plates.cylinders.push(CylinderPrimitive {
            pose: Some(pose_of(&f)),
            size: Some(Vector3 { x: plate_d, y: plate_d, z: PLATE_THICKNESS_M }),
            bottom_scale: 1.0,
            top_scale: 1.0,
            color: Some(PLATE),
        });
    }
    entities.push(plates);

    let top = bb.top();
    let mut arm = entity(look, &t, "arm");
    if look.arm_length_m > 0.0 {
        let centre = top * nalgebra::Translation3::new(0.0, 0.0, 0.5 * look.arm_length_m);
        arm.cylinders.push(CylinderPrimitive {
            pose: Some(pose_of(&centre)),
            size: Some(Vector3 { x: 2.0 * ARM_RADIUS_M, y: 2.0 * ARM_RADIUS_M, z: look.arm_length_m }),
            bottom_scale: 1.0,
            top_scale: 1.0,
            color: Some(ARM),
        });
        if look.payload_kg > 0.0 {
            let d = 2.0 * (3.0 * look.payload_kg / (4.0 * std::f64::consts::PI * STEEL_KG_PER_M3)).cbrt();
            let tip = top * nalgebra::Translation3::new(0.0, 0.0, look.arm_length_m);
            arm.spheres.push(SpherePrimitive { pose: Some(pose_of(&tip)), size: Some(Vector3 { x: d, y: d, z: d }), color: Some(PAYLOAD) });
        }
    }
    entities.push(arm);

    let mut deletions = Vec::new();
    match s.setpoint {
        Some(sp) => {
            let half = sp.scaled(0.5);
            let ghost = Backbone::new(half, half, hs);
            let mut e = entity(look, &t, "setpoint");
            for seg in [ghost.segments(0.0, hs), ghost.segments(hs, 2.0 * hs)] {
                seg.tube(zero, 2.0 * BACKBONE_RADIUS_M, GHOST, 1, &mut e.cylinders);
            }
            e.cylinders.push(CylinderPrimitive {
                pose: Some(pose_of(&ghost.top())),
                size: Some(Vector3 { x: plate_d, y: plate_d, z: PLATE_THICKNESS_M }),
                bottom_scale: 1.0,
                top_scale: 1.0,
                color: Some(GHOST),
            });
            entities.push(e);
        }
        None => deletions.push(SceneEntityDeletion {
            timestamp: Some(t),
            r#type: scene_entity_deletion::Type::MatchingId as i32,
            id: format!("{}/setpoint", look.joint),
        }),
    }
    SceneUpdate { deletions, entities }
}

/// The transforms base → middle → top → arm tip at `s`.
pub fn frame_transforms(look: &JointLook, s: &Snapshot) -> FrameTransforms {
    let hs = look.geometry.half_length_m();
    let t = timestamp(s.time_ns);
    let arm = Frame::from_parts(nalgebra::Translation3::new(0.0, 0.0, look.arm_length_m.max(0.0)), nalgebra::Rotation3::identity());
    let steps = [
        (FrameId::Base, FrameId::Middle, frame_along(s.proximal, hs, hs)),
        (FrameId::Middle, FrameId::Top, frame_along(s.distal, hs, hs)),
        (FrameId::Top, FrameId::ArmTip, arm),
    ];
    FrameTransforms {
        transforms: steps
            .iter()
            .map(|(parent, child, f)| {
                let p = pose_of(f);
                FrameTransform {
                    timestamp: Some(t),
                    parent_frame_id: look.frame(*parent),
                    child_frame_id: look.frame(*child),
                    translation: p.position,
                    rotation: p.orientation,
                }
            })
            .collect(),
    }
}

/// The IMU's reading at `t_ns` as a pose in the base frame: its orientation
/// (x, y, z, w, tared to the base) placed at the estimated top plate, where
/// the IMU is mounted, so that the 3D panel shows it beside the estimate.
/// Only the orientation is the IMU's; `None` without a finite reading.
pub fn imu_pose(look: &JointLook, t_ns: u64, top_position_m: [f64; 3], q: [f64; 4]) -> Option<PoseInFrame> {
    if !q.iter().chain(top_position_m.iter()).all(|v| v.is_finite()) {
        return None;
    }
    let [x, y, z, w] = q;
    let unit = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(w, x, y, z));
    let [px, py, pz] = top_position_m;
    Some(PoseInFrame {
        timestamp: Some(timestamp(t_ns)),
        frame_id: look.frame(FrameId::Base),
        pose: Some(Pose { position: Some(Vector3 { x: px, y: py, z: pz }), orientation: Some(quaternion(&unit)) }),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use bellows_model::geometry::JointGeometry;
    use bellows_model::kinematics::JointPose;

    fn look() -> JointLook {
        JointLook { joint: "joint0".into(), geometry: JointGeometry::default(), arm_length_m: 0.38, payload_kg: 2.0 }
    }

    fn snap(setpoint: Option<Bend>) -> Snapshot {
        Snapshot {
            time_ns: 1_700_000_000_123_456_789,
            proximal: Bend { u_rad: 0.3, v_rad: -0.2 },
            distal: Bend { u_rad: -0.1, v_rad: 0.5 },
            channels: [ChannelQuality::Good, ChannelQuality::Flagged, ChannelQuality::Rejected, ChannelQuality::Unknown],
            setpoint,
        }
    }

    fn position(p: &Option<Pose>) -> V3<f64> {
        let v = p.as_ref().and_then(|p| p.position.as_ref()).expect("a position");
        V3::new(v.x, v.y, v.z)
    }

    #[test]
    fn the_rotation_vector_turns_are_the_frames_rotations() {
        let s = snap(None);
        let bb = Backbone::new(s.proximal, s.distal, 0.0985);
        for k in 0..=20 {
            let at = 0.197 * k as f64 / 20.0;
            let q = UnitQuaternion::from_rotation_matrix(&bb.at(at).rotation);
            assert!(q.angle_to(&bb.turn_at(at)) < 1e-12, "at {at}: {q:?} against {:?}", bb.turn_at(at));
        }
    }

    #[test]
    fn the_segments_stepped_frames_are_the_frames_at_their_arc_lengths() {
        let s = snap(Some(Bend { u_rad: 0.9, v_rad: -0.7 }));
        let hs = 0.0985;
        let bb = Backbone::new(s.proximal, s.distal, hs);
        for (from, to) in [(0.0, hs), (hs, 2.0 * hs)] {
            let seg = bb.segments(from, to);
            assert_eq!(seg.frames.len(), 2 * SEGMENTS + 1);
            for (k, (f, q)) in seg.frames.iter().zip(&seg.turns).enumerate() {
                let at = from + (to - from) * k as f64 / (2 * SEGMENTS) as f64;
                if from == 0.0 {
                    // As turn_at's: a proximal turn's z is exactly 0, and so not sent.
                    assert_eq!(q.z, 0.0, "at {at}");
                }
                let want = bb.at(at);
                assert!((f.translation.vector - want.translation.vector).norm() < 1e-12, "position at {at}");
                // Matrices, not angle_to: its acos near 1 magnifies rounding to 1e-8.
                let d = (f.rotation.matrix() - want.rotation.matrix()).norm();
                assert!(d < 1e-12, "rotation at {at}: {d:e}");
                let q = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(q.w, q.x, q.y, q.z));
                assert!(q.angle_to(&bb.turn_at(at)) < 1e-12, "turn at {at}");
            }
        }
    }

    #[test]
    fn the_transforms_compose_to_the_kinematics_tip() {
        let (l, s) = (look(), snap(None));
        let tf = frame_transforms(&l, &s);
        assert_eq!(tf.transforms.len(), 3);
        assert_eq!(tf.transforms[0].parent_frame_id, "joint0/base");
        assert_eq!(tf.transforms[2].child_frame_id, "joint0/arm_tip");
        let mut f = Frame::identity();
        for t in &tf.transforms[..2] {
            let (v, q) = (t.translation.as_ref().expect("t"), t.rotation.as_ref().expect("r"));
            let q = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(q.w, q.x, q.y, q.z));
            f *= Frame::from_parts(nalgebra::Translation3::new(v.x, v.y, v.z), q.to_rotation_matrix());
        }
        let pose = JointPose::from_halves(s.proximal, s.distal, l.geometry.cable_length_m).expect("pose");
        assert!((f.translation.vector - pose.tip_position_m()).norm() < 1e-12);
    }

    #[test]
    fn the_scene_follows_the_arcs_and_colours_each_channel() {
        let (l, s) = (look(), snap(None));
        let u = scene_update(&l, &s);
        let ids: Vec<&str> = u.entities.iter().map(|e| e.id.as_str()).collect();
        assert_eq!(ids, ["joint0/sections", "joint0/bellows", "joint0/coils", "joint0/plates", "joint0/arm"]);
        // Not controlled: the ghost is deleted, not left standing.
        assert_eq!(u.deletions.len(), 1);
        assert_eq!(u.deletions[0].id, "joint0/setpoint");
        let sections = &u.entities[0].cylinders;
        assert_eq!(sections.len(), 2 * SEGMENTS);
        // The last backbone cylinder ends at the tip: its centre is within half
        // a segment's chord of it, and the whole chain is as long as the cable.
        let pose = JointPose::from_halves(s.proximal, s.distal, l.geometry.cable_length_m).expect("pose");
        let last = sections.last().expect("cylinders");
        let half_chord = last.size.as_ref().expect("size").z / 2.0;
        assert!(((position(&last.pose) - pose.tip_position_m()).norm() - half_chord).abs() < 1e-4);
        let length: f64 = sections.iter().map(|c| c.size.as_ref().expect("size").z).sum();
        assert!((length - l.geometry.cable_length_m).abs() < 1e-3, "{length}");
        // Every bellows of both halves; a coil per position per sensed bellows, in its channel's colour.
        assert_eq!(u.entities[1].cylinders.len(), 8 * SEGMENTS / BELLOWS_MERGE);
        let bellows_length: f64 =
            u.entities[1].cylinders[..SEGMENTS / BELLOWS_MERGE].iter().map(|c| c.size.as_ref().expect("size").z).sum();
        // Bellows 1 of the proximal half, as long as Eq. 3 says (to the chords' shortfall).
        let want = bellows_model::kinematics::bellows_lengths(s.proximal, l.geometry.half_length_m(), l.geometry.bellows_offset_m)[0];
        assert!((bellows_length - want).abs() < 1e-3 * want, "{bellows_length} against {want}");
        let coils = &u.entities[2].cylinders;
        let n = l.geometry.circuit.arc_positions_m.len();
        assert_eq!(coils.len(), 4 * n);
        // Proximal half first, its coils in arc order, channels 2 and 3 at each; then the distal.
        let colour = |c: &CylinderPrimitive| c.color.expect("a colour");
        assert_eq!(colour(&coils[0]), quality_color(s.channels[2]));
        assert_eq!(colour(&coils[1]), quality_color(s.channels[3]));
        assert_eq!(colour(&coils[2 * n]), quality_color(s.channels[0]));
        assert_eq!(colour(&coils[2 * n + 1]), quality_color(s.channels[1]));
        // The first distal band of channel 0 sits on bellows 1 at the first coil's arc length.
        let hs = l.geometry.half_length_m();
        let f = Backbone::new(s.proximal, s.distal, hs).at(hs + l.geometry.circuit.arc_positions_m[0]);
        let centre = f * P3::new(l.geometry.bellows_offset_m, 0.0, 0.0);
        assert!((position(&coils[2 * n].pose) - centre.coords).norm() < 1e-12);
        assert!(coils.iter().all(|c| c.size.as_ref().is_some_and(|z| z.x > 2.0 * l.geometry.loop_radius_m)));
        // The payload ball at the arm tip, sized by its mass.
        let ball = &u.entities[4].spheres[0];
        assert!((position(&ball.pose) - pose.arm_tip_m(l.arm_length_m)).norm() < 1e-12);
    }

    #[test]
    fn while_controlled_the_ghost_stands_at_the_setpoint() {
        let l = look();
        let sp = Bend { u_rad: 0.4, v_rad: 0.2 };
        let u = scene_update(&l, &snap(Some(sp)));
        assert!(u.deletions.is_empty());
        let ghost = u.entities.iter().find(|e| e.id == "joint0/setpoint").expect("a ghost");
        let plate = ghost.cylinders.last().expect("the ghost's top plate");
        let want = JointPose::from_halves(sp.scaled(0.5), sp.scaled(0.5), l.geometry.cable_length_m).expect("pose");
        assert!((position(&plate.pose) - want.tip_position_m()).norm() < 1e-12);
        // Two equal halves make the whole joint's bend the setpoint.
        assert!((want.overall.u_rad - sp.u_rad).abs() < 1e-9 && (want.overall.v_rad - sp.v_rad).abs() < 1e-9);
    }

    #[test]
    fn an_imu_pose_needs_a_reading() {
        let l = look();
        assert!(imu_pose(&l, 0, [0.0, 0.0, 0.197], [f64::NAN; 4]).is_none());
        let p = imu_pose(&l, 5, [0.0, 0.0, 0.197], [0.0, 0.0, 0.0, 1.0]).expect("a reading");
        assert_eq!(p.frame_id, "joint0/base");
        assert_eq!(timestamp(1_500_000_000), Timestamp::new(1, 500_000_000));
    }
}
