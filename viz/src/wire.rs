//! The scene's protobuf bytes, written in one pass.
//!
//! A scene is about a hundred cylinders, each five messages deep in the
//! update (update → entity → cylinder → pose → vector). prost's generated
//! `encode` writes each nested message's length before its content, and
//! works that length out by walking the message, so a vector's fields are
//! visited once for every message it is inside: about six times. Here a
//! primitive's lengths, its own and its parts', are counted together from
//! the few numbers that are not zero, twice in all: once for its entity's
//! length, which comes first, and once as it is written. The bytes go into
//! a slice sized from those counts, with no growth or capacity checks.
//!
//! The output is byte for byte prost's (the tests hold it to
//! `encode_to_vec` for every scene the view draws); only cylinders and
//! spheres, the primitives the scene is made of, are written here, and
//! every other field of an entity goes through prost's own field encoders.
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
    let deletions = message::encoded_len_repeated(1, &u.deletions);
    let len = deletions + entities.iter().map(|&n| field_len(2, n)).sum::<usize>();
    let start = buf.len();
    buf.resize(start + len, 0);
    let mut out = Out::writer(&mut buf[start..]);
    out.prost(deletions, |b| message::encode_repeated(1, &u.deletions, b));
    for (e, &n) in u.entities.iter().zip(&entities) {
        out.nested(2, n, |o| o.entity(e));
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

/// An entity's length: its fields, walked as they are written but counted.
fn entity_len(e: &SceneEntity) -> usize {
    let mut count = Out::counter();
    count.entity(e);
    count.counted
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

/// A pose's content length, and its two parts'.
struct PoseLens {
    len: usize,
    position: usize,
    orientation: usize,
}

impl PoseLens {
    fn of(p: &Pose) -> Self {
        let position = p.position.as_ref().map_or(0, vector3_len);
        let orientation = p.orientation.as_ref().map_or(0, quaternion_len);
        let len =
            p.position.as_ref().map_or(0, |_| field_len(1, position)) + p.orientation.as_ref().map_or(0, |_| field_len(2, orientation));
        PoseLens { len, position, orientation }
    }
}

/// A primitive's content length, and its parts': a cylinder's or a sphere's.
struct PrimitiveLens {
    len: usize,
    pose: Option<PoseLens>,
    size: usize,
    color: usize,
}

impl PrimitiveLens {
    /// `scales` is the length of what lies between size and colour (a cylinder's two scales).
    fn of(pose: Option<&Pose>, size: Option<&Vector3>, scales: usize, color_tag: u32, color: Option<&Color>) -> Self {
        let pose = pose.map(PoseLens::of);
        let (size_len, color_len) = (size.map_or(0, vector3_len), color.map_or(0, color_len));
        let len = pose.as_ref().map_or(0, |p| field_len(1, p.len))
            + size.map_or(0, |_| field_len(2, size_len))
            + scales
            + color.map_or(0, |_| field_len(color_tag, color_len));
        PrimitiveLens { len, pose, size: size_len, color: color_len }
    }

    fn cylinder(c: &CylinderPrimitive) -> Self {
        Self::of(c.pose.as_ref(), c.size.as_ref(), double_len(3, c.bottom_scale) + double_len(4, c.top_scale), 5, c.color.as_ref())
    }

    fn sphere(s: &SpherePrimitive) -> Self {
        Self::of(s.pose.as_ref(), s.size.as_ref(), 0, 3, s.color.as_ref())
    }
}

/// Where the fields go: into the part of the output not yet written, sized
/// beforehand from the lengths above (each double a copy into it, with no
/// capacity check or growth as a `Vec`'s `BufMut` has); or, for an
/// entity's length, nowhere, only counted. `COUNT` says which, as a
/// parameter, so that each of the two walks is compiled without the
/// other's branches.
struct Out<'a, const COUNT: bool> {
    rest: &'a mut [u8],
    counted: usize,
    /// A write went past the end of `rest`.
    short: bool,
}

impl<'a> Out<'a, false> {
    fn writer(rest: &'a mut [u8]) -> Self {
        Out { rest, counted: 0, short: false }
    }
}

impl Out<'_, true> {
    fn counter() -> Self {
        Out { rest: &mut [], counted: 0, short: false }
    }
}

impl<const COUNT: bool> Out<'_, COUNT> {
    fn put(&mut self, bytes: &[u8]) {
        if COUNT {
            self.counted += bytes.len();
        } else if self.rest.len() < bytes.len() {
            self.short = true;
        } else {
            let (head, tail) = std::mem::take(&mut self.rest).split_at_mut(bytes.len());
            head.copy_from_slice(bytes);
            self.rest = tail;
        }
    }

    /// A field that prost encodes, `len` bytes as prost counts them: into the
    /// same slice, which is a `BufMut` too, and only if it fits (a `&mut
    /// [u8]` panics when written past its end).
    fn prost(&mut self, len: usize, write: impl FnOnce(&mut &mut [u8])) {
        if COUNT {
            self.counted += len;
        } else if self.rest.len() < len {
            self.short = true;
        } else {
            write(&mut self.rest);
        }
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

    /// A nested message's field: its key and `len`, then its content
    /// (only counted, not walked, when counting).
    fn nested(&mut self, tag: u32, len: usize, content: impl FnOnce(&mut Self)) {
        self.varint(key(tag, WireType::LengthDelimited));
        self.varint(len as u64);
        if COUNT {
            self.counted += len;
        } else {
            content(self);
        }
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

    fn vector3(&mut self, tag: u32, v: &Vector3, len: usize) {
        self.nested(tag, len, |o| {
            o.double(1, v.x);
            o.double(2, v.y);
            o.double(3, v.z);
        });
    }

    fn color(&mut self, tag: u32, c: &Color, len: usize) {
        self.nested(tag, len, |o| {
            o.double(1, c.r);
            o.double(2, c.g);
            o.double(3, c.b);
            o.double(4, c.a);
        });
    }

    fn pose(&mut self, p: &Pose, lens: &PoseLens) {
        self.nested(1, lens.len, |o| {
            if let Some(v) = &p.position {
                o.vector3(1, v, lens.position);
            }
            if let Some(q) = &p.orientation {
                o.nested(2, lens.orientation, |o| {
                    o.double(1, q.x);
                    o.double(2, q.y);
                    o.double(3, q.z);
                    o.double(4, q.w);
                });
            }
        });
    }

    /// A primitive's pose (1) and size (2), the parts a cylinder and a sphere share.
    fn pose_and_size(&mut self, pose: Option<&Pose>, size: Option<&Vector3>, lens: &PrimitiveLens) {
        if let (Some(p), Some(l)) = (pose, &lens.pose) {
            self.pose(p, l);
        }
        if let Some(v) = size {
            self.vector3(2, v, lens.size);
        }
    }

    fn cylinder(&mut self, c: &CylinderPrimitive) {
        let lens = PrimitiveLens::cylinder(c);
        self.nested(10, lens.len, |o| {
            o.pose_and_size(c.pose.as_ref(), c.size.as_ref(), &lens);
            o.double(3, c.bottom_scale);
            o.double(4, c.top_scale);
            if let Some(k) = &c.color {
                o.color(5, k, lens.color);
            }
        });
    }

    fn sphere(&mut self, s: &SpherePrimitive) {
        let lens = PrimitiveLens::sphere(s);
        self.nested(9, lens.len, |o| {
            o.pose_and_size(s.pose.as_ref(), s.size.as_ref(), &lens);
            if let Some(k) = &s.color {
                o.color(3, k, lens.color);
            }
        });
    }

    /// An entity's fields, in prost's order (by tag): prost's encoders for
    /// all but the spheres (9) and cylinders (10).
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
