//! Criterion benches of what the live view builds for a viewer: one scene
//! and one set of transforms, each built and encoded as the view sends it
//! (60 of each a second per joint at the default rate).

use std::hint::black_box;

use bellows_model::geometry::JointGeometry;
use bellows_model::kinematics::Bend;
use bellows_viz::{ChannelQuality, JointLook, Snapshot};
use criterion::{Criterion, criterion_group, criterion_main};
use prost::Message;

fn benches(c: &mut Criterion) {
    let look = JointLook { joint: "joint0".into(), geometry: JointGeometry::default(), arm_length_m: 0.38, payload_kg: 2.0 };
    let snap = |setpoint| Snapshot {
        time_ns: 1_700_000_000_123_456_789,
        proximal: Bend { u_rad: 0.3, v_rad: -0.2 },
        distal: Bend { u_rad: -0.1, v_rad: 0.5 },
        channels: [ChannelQuality::Good; 4],
        setpoint,
    };
    let (free, held) = (snap(None), snap(Some(Bend { u_rad: 0.2, v_rad: 0.1 })));
    // As the live view and the export send it: built, then encoded.
    c.bench_function("scene_update + encode, not controlled", |b| {
        b.iter(|| bellows_viz::scene_update(&look, black_box(&free)).encode_to_vec())
    });
    c.bench_function("scene_update + encode, controlled (ghost)", |b| {
        b.iter(|| bellows_viz::scene_update(&look, black_box(&held)).encode_to_vec())
    });
    c.bench_function("scene_update alone", |b| b.iter(|| bellows_viz::scene_update(&look, black_box(&free))));
    let built = bellows_viz::scene_update(&look, &free);
    c.bench_function("scene encode alone", |b| b.iter(|| black_box(&built).encode_to_vec()));
    c.bench_function("frame_transforms + encode", |b| b.iter(|| bellows_viz::frame_transforms(&look, black_box(&free)).encode_to_vec()));
    println!(
        "encoded bytes: scene {} (controlled {}), transforms {}",
        bellows_viz::scene_update(&look, &free).encoded_len(),
        bellows_viz::scene_update(&look, &held).encoded_len(),
        bellows_viz::frame_transforms(&look, &free).encoded_len()
    );
}

criterion_group!(viz, benches);
criterion_main!(viz);
