//! The scene's protobuf bytes, written in one pass.
//!
//! A scene is about a hundred cylinders, each five messages deep in the
//! update (update → entity → cylinder → pose → vector). prost's generated
//! `encode` writes each nested message's length before its content, and
//! works that length out by walking the message, so a vector's fields are
//! visited once for every message it is inside: about six times. Here the
//! lengths of a cylinder's parts are worked out once, from the few numbers
//! that are not zero, and the bytes written after them. The output is
//! byte for byte prost's (the tests hold it to `encode_to_vec` for every
//! scene the view draws); only cylinders and spheres, the primitives the
//! scene is made of, are written here, and every other field of an entity
//! goes through prost's own field encoders.
//!
//! `cargo bench -p bellows-viz` compares the two.

use foxglove::messages::{Color, CylinderPrimitive, Pose, Quaternion, SceneEntity, SceneUpdate, SpherePrimitive, Vector3};
use prost::Message;
use prost::encoding::{WireType, encoded_len_varint, key_len, message};

/// `u`'s protobuf encoding, the same bytes as `prost::Message::encode_to_vec`.
pub fn encode_scene(u: &SceneUpdate) -> Vec<u8> {
    let mut buf = Vec::new();
    encode_scene_into(u, &mut buf);
    buf
}

/// `u`'s protobuf encoding appended to `buf`, as `prost::Message::encode` does.
pub fn encode_scene_into(u: &SceneUpdate, buf: &mut Vec<u8>) {
    let entities: Vec<usize> = u.entities.iter().map(entity_len).collect();
    let len = message::encoded_len_repeated(1, &u.deletions) + entities.iter().map(|&n| field_len(2, n)).sum::<usize>();
    let start = buf.len();
    buf.resize(start + len, 0);
    let mut out = Out { rest: &mut buf[start..], short: false };
    out.prost(message::encoded_len_repeated(1, &u.deletions), |b| message::encode_repeated(1, &u.deletions, b));
    for (e, &n) in u.entities.iter().zip(&entities) {
        out.delimited(2, n);
        out.entity(e);
    }
    let (short, left) = (out.short, out.rest.len());
    if short || left != 0 {
        // The lengths worked out and the bytes written disagree: a bug here,
        // which the tests would show. The scene still goes out, in prost's
        // own encoding, rather than a wrong one or a panic.
        debug_assert!(false, "scene lengths: {left} bytes left, short: {short}");
        buf.truncate(start);
        u.encode_raw(buf);
    }
}

/// A field's key: (tag << 3 | wire type), one byte for the tags used here.
fn key(tag: u32, wire: WireType) -> u64 {
    u64::from(tag << 3 | wire as u32)
}

/// A nested message's field: key, length, content.
fn field_len(tag: u32, len: usize) -> usize {
    key_len(tag) + encoded_len_varint(len as u64) + len
}

/// A proto3 double: written unless it is zero, as prost does (so -0.0 is
/// not written either, and NaN is).
fn double_len(tag: u32, x: f64) -> usize {
    if x != 0.0 { key_len(tag) + 8 } else { 0 }
}

fn vector3_len(v: &Vector3) -> usize {
    double_len(1, v.x) + double_len(2, v.y) + double_len(3, v.z)
}

fn quaternion_len(q: &Quaternion) -> usize {
    double_len(1, q.x) + double_len(2, q.y) + double_len(3, q.z) + double_len(4, q.w)
}

fn color_len(c: &Color) -> usize {
    double_len(1, c.r) + double_len(2, c.g) + double_len(3, c.b) + double_len(4, c.a)
}

/// A pose's length and those of its two parts.
fn pose_lens(p: &Pose) -> (usize, Option<usize>, Option<usize>) {
    let position = p.position.as_ref().map(vector3_len);
    let orientation = p.orientation.as_ref().map(quaternion_len);
    (position.map_or(0, |n| field_len(1, n)) + orientation.map_or(0, |n| field_len(2, n)), position, orientation)
}

fn cylinder_len(c: &CylinderPrimitive) -> usize {
    c.pose.as_ref().map_or(0, |p| field_len(1, pose_lens(p).0))
        + c.size.as_ref().map_or(0, |v| field_len(2, vector3_len(v)))
        + double_len(3, c.bottom_scale)
        + double_len(4, c.top_scale)
        + c.color.as_ref().map_or(0, |k| field_len(5, color_len(k)))
}

fn sphere_len(s: &SpherePrimitive) -> usize {
    s.pose.as_ref().map_or(0, |p| field_len(1, pose_lens(p).0))
        + s.size.as_ref().map_or(0, |v| field_len(2, vector3_len(v)))
        + s.color.as_ref().map_or(0, |k| field_len(3, color_len(k)))
}

/// An entity's length, its fields in prost's order (by tag): prost's
/// encoders for all but the spheres (9) and cylinders (10).
fn entity_len(e: &SceneEntity) -> usize {
    use prost::encoding::{bool as pbool, string};
    e.timestamp.as_ref().map_or(0, |t| message::encoded_len(1, t))
        + if e.frame_id.is_empty() { 0 } else { string::encoded_len(2, &e.frame_id) }
        + if e.id.is_empty() { 0 } else { string::encoded_len(3, &e.id) }
        + e.lifetime.as_ref().map_or(0, |d| message::encoded_len(4, d))
        + if e.frame_locked { pbool::encoded_len(5, &e.frame_locked) } else { 0 }
        + message::encoded_len_repeated(6, &e.metadata)
        + message::encoded_len_repeated(7, &e.arrows)
        + message::encoded_len_repeated(8, &e.cubes)
        + e.spheres.iter().map(|s| field_len(9, sphere_len(s))).sum::<usize>()
        + e.cylinders.iter().map(|c| field_len(10, cylinder_len(c))).sum::<usize>()
        + message::encoded_len_repeated(11, &e.lines)
        + message::encoded_len_repeated(12, &e.triangles)
        + message::encoded_len_repeated(13, &e.texts)
        + message::encoded_len_repeated(14, &e.models)
}

/// The part of the output not yet written, sized beforehand from the
/// lengths above: each double is a copy into it, with no capacity check or
/// growth as a `Vec`'s `BufMut` has. `short` records a write past its end.
struct Out<'a> {
    rest: &'a mut [u8],
    short: bool,
}

impl Out<'_> {
    fn put(&mut self, bytes: &[u8]) {
        if self.rest.len() < bytes.len() {
            self.short = true;
            return;
        }
        let (head, tail) = std::mem::take(&mut self.rest).split_at_mut(bytes.len());
        head.copy_from_slice(bytes);
        self.rest = tail;
    }

    /// A field that prost encodes, `len` bytes as prost counts them: into the
    /// same slice, which is a `BufMut` too, and only if it fits (a `&mut
    /// [u8]` panics when written past its end).
    fn prost(&mut self, len: usize, write: impl FnOnce(&mut &mut [u8])) {
        if self.rest.len() < len {
            self.short = true;
            return;
        }
        write(&mut self.rest);
    }

    fn varint(&mut self, mut v: u64) {
        let mut b = [0u8; 10];
        let mut n = 0;
        while v >= 0x80 {
            b[n] = (v as u8) | 0x80;
            v >>= 7;
            n += 1;
        }
        b[n] = v as u8;
        self.put(&b[..=n]);
    }

    /// A length-delimited field's key and length.
    fn delimited(&mut self, tag: u32, len: usize) {
        self.varint(key(tag, WireType::LengthDelimited));
        self.varint(len as u64);
    }

    fn double(&mut self, tag: u32, x: f64) {
        if x != 0.0 {
            let mut b = [0u8; 9];
            // Every double here has a tag below 16: a one-byte key.
            debug_assert!(tag < 16);
            b[0] = key(tag, WireType::SixtyFourBit) as u8;
            b[1..].copy_from_slice(&x.to_le_bytes());
            self.put(&b);
        }
    }

    fn vector3(&mut self, tag: u32, v: &Vector3) {
        self.delimited(tag, vector3_len(v));
        self.double(1, v.x);
        self.double(2, v.y);
        self.double(3, v.z);
    }

    fn color(&mut self, tag: u32, c: &Color) {
        self.delimited(tag, color_len(c));
        self.double(1, c.r);
        self.double(2, c.g);
        self.double(3, c.b);
        self.double(4, c.a);
    }

    fn pose(&mut self, tag: u32, p: &Pose) {
        let (len, _, orientation) = pose_lens(p);
        self.delimited(tag, len);
        if let Some(v) = &p.position {
            self.vector3(1, v);
        }
        if let (Some(q), Some(n)) = (&p.orientation, orientation) {
            self.delimited(2, n);
            self.double(1, q.x);
            self.double(2, q.y);
            self.double(3, q.z);
            self.double(4, q.w);
        }
    }

    fn cylinder(&mut self, c: &CylinderPrimitive) {
        self.delimited(10, cylinder_len(c));
        if let Some(p) = &c.pose {
            self.pose(1, p);
        }
        if let Some(v) = &c.size {
            self.vector3(2, v);
        }
        self.double(3, c.bottom_scale);
        self.double(4, c.top_scale);
        if let Some(k) = &c.color {
            self.color(5, k);
        }
    }

    fn sphere(&mut self, s: &SpherePrimitive) {
        self.delimited(9, sphere_len(s));
        if let Some(p) = &s.pose {
            self.pose(1, p);
        }
        if let Some(v) = &s.size {
            self.vector3(2, v);
        }
        if let Some(k) = &s.color {
            self.color(3, k);
        }
    }

    /// An entity's fields, as [`entity_len`] counts them.
    fn entity(&mut self, e: &SceneEntity) {
        use prost::encoding::{bool as pbool, string};
        if let Some(t) = &e.timestamp {
            self.prost(message::encoded_len(1, t), |b| message::encode(1, t, b));
        }
        if !e.frame_id.is_empty() {
            self.prost(string::encoded_len(2, &e.frame_id), |b| string::encode(2, &e.frame_id, b));
        }
        if !e.id.is_empty() {
            self.prost(string::encoded_len(3, &e.id), |b| string::encode(3, &e.id, b));
        }
        if let Some(d) = &e.lifetime {
            self.prost(message::encoded_len(4, d), |b| message::encode(4, d, b));
        }
        if e.frame_locked {
            self.prost(pbool::encoded_len(5, &e.frame_locked), |b| pbool::encode(5, &e.frame_locked, b));
        }
        self.prost(message::encoded_len_repeated(6, &e.metadata), |b| message::encode_repeated(6, &e.metadata, b));
        self.prost(message::encoded_len_repeated(7, &e.arrows), |b| message::encode_repeated(7, &e.arrows, b));
        self.prost(message::encoded_len_repeated(8, &e.cubes), |b| message::encode_repeated(8, &e.cubes, b));
        for s in &e.spheres {
            self.sphere(s);
        }
        for c in &e.cylinders {
            self.cylinder(c);
        }
        self.prost(message::encoded_len_repeated(11, &e.lines), |b| message::encode_repeated(11, &e.lines, b));
        self.prost(message::encoded_len_repeated(12, &e.triangles), |b| message::encode_repeated(12, &e.triangles, b));
        self.prost(message::encoded_len_repeated(13, &e.texts), |b| message::encode_repeated(13, &e.texts, b));
        self.prost(message::encoded_len_repeated(14, &e.models), |b| message::encode_repeated(14, &e.models, b));
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{ChannelQuality, JointLook, Snapshot};
    use bellows_model::geometry::JointGeometry;
    use bellows_model::kinematics::Bend;
    use foxglove::messages::{CubePrimitive, Duration, KeyValuePair, TextPrimitive, Timestamp};

    #[test]
    fn every_scene_the_view_draws_is_prosts_bytes() {
        let qualities = [ChannelQuality::Good, ChannelQuality::Flagged, ChannelQuality::Rejected, ChannelQuality::Unknown];
        let mut seed = 0x2545_f491_4f6c_dd1d_u64;
        let mut next = move || {
            // xorshift: reproducible bends over ±1.2 rad, and exact zeros now and then.
            seed ^= seed << 13;
            seed ^= seed >> 7;
            seed ^= seed << 17;
            if seed.is_multiple_of(7) { 0.0 } else { (seed % 2_400_001) as f64 / 1e6 - 1.2 }
        };
        for k in 0..300 {
            let look = JointLook {
                joint: format!("joint{}", k % 3),
                geometry: JointGeometry::default(),
                arm_length_m: if k % 4 == 0 { 0.0 } else { 0.38 },
                payload_kg: if k % 5 == 0 { 0.0 } else { 2.0 },
            };
            let s = Snapshot {
                time_ns: 1_700_000_000_000_000_000 + k * 16_666_667,
                proximal: Bend { u_rad: next(), v_rad: next() },
                distal: Bend { u_rad: next(), v_rad: next() },
                channels: [0, 1, 2, 3].map(|c| qualities[(k as usize + c) % 4]),
                setpoint: (k % 2 == 0).then(|| Bend { u_rad: next(), v_rad: next() }),
            };
            let u = crate::scene_update(&look, &s);
            assert_eq!(encode_scene(&u), u.encode_to_vec(), "scene {k}: {s:?}");
            // Appended, as the MCAP export writes a chunk's messages one after another.
            let mut buf = vec![7u8; 3];
            encode_scene_into(&u, &mut buf);
            assert_eq!((&buf[..3], &buf[3..]), (&[7u8; 3][..], &u.encode_to_vec()[..]));
        }
    }

    #[test]
    fn the_fields_the_scene_does_not_use_are_prosts_too() {
        let mut u = SceneUpdate::default();
        // Nothing at all, then an entity with every kind of field and zeros and a NaN among the numbers.
        assert_eq!(encode_scene(&u), u.encode_to_vec());
        u.entities.push(SceneEntity {
            timestamp: Some(Timestamp::new(3, 4)),
            frame_id: "f".into(),
            id: "x".repeat(300),
            lifetime: Some(Duration::new(1, 2)),
            frame_locked: true,
            metadata: vec![KeyValuePair { key: "k".into(), value: "v".into() }],
            cubes: vec![CubePrimitive::default()],
            spheres: vec![SpherePrimitive {
                pose: Some(Pose::default()),
                size: None,
                color: Some(Color { r: -0.0, g: f64::NAN, b: 1.0, a: 0.0 }),
            }],
            cylinders: vec![
                CylinderPrimitive::default(),
                CylinderPrimitive {
                    pose: Some(Pose { position: Some(Vector3 { x: 1.0, y: 0.0, z: -2.0 }), orientation: None }),
                    size: Some(Vector3::default()),
                    bottom_scale: 0.5,
                    top_scale: 0.0,
                    color: None,
                },
            ],
            texts: vec![TextPrimitive { text: "t".into(), ..Default::default() }],
            ..Default::default()
        });
        u.entities.push(SceneEntity::default());
        assert_eq!(encode_scene(&u), u.encode_to_vec());
    }
}
