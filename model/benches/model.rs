//! Criterion benches of the model's hot paths: the fast mutual inductance, one
//! section (four circuits) at the worst-case 45° half bend, a 200 000-sample
//! calibration fit, and one pose estimate.

use std::hint::black_box;

use bellows_model::estimator::JointCalibration;
use bellows_model::fit::fit;
use bellows_model::geometry::JointGeometry;
use bellows_model::inductance::{self, coil_loop};
use bellows_model::kinematics::{Bend, Frame, section_frame};
use criterion::{Criterion, criterion_group, criterion_main};

fn benches(c: &mut Criterion) {
    let g = JointGeometry::default();
    let hs = g.half_length_m();
    let bend = Bend::from_theta_phi(std::f64::consts::FRAC_PI_4, 0.3);
    let p = g.pitch_m();
    let a = coil_loop(&Frame::identity(), g.bellows_offset_m, 1, g.loop_radius_m).expect("valid loop");
    let b = coil_loop(&section_frame(bend.scaled(p / hs), p), g.bellows_offset_m, 1, g.loop_radius_m).expect("valid loop");
    c.bench_function("mutual_fast adjacent coils 45deg", |bch| bch.iter(|| inductance::mutual_fast(black_box(&a), black_box(&b))));
    c.bench_function("section_inductances 45deg", |bch| bch.iter(|| inductance::section_inductances(&g, black_box(bend))));

    let n = 200_000;
    let x: Vec<f64> = (0..n).map(|i| 14e-6 + 2e-6 * ((i * 7919 % 10007) as f64 / 10007.0)).collect();
    let y: Vec<f64> = (0..n).map(|i| 14e-6 + 2e-6 * ((i * 104_729 % 10009) as f64 / 10009.0)).collect();
    let t: Vec<f64> = x.iter().zip(&y).map(|(a, b)| (a - 15e-6) * 1e5 + (b - 15e-6).powi(2) * 1e10).collect();
    let mut group = c.benchmark_group("fit");
    group.sample_size(10);
    group.bench_function("two-variable degree 4, 200k samples", |bch| bch.iter(|| fit(&[&x, &y], black_box(&t), 4)));
    group.finish();

    let (cal, _) = JointCalibration::from_model(&g).expect("default geometry");
    let l = inductance::section_inductances(&g, Bend { u_rad: 0.1, v_rad: 0.2 }).expect("valid");
    c.bench_function("estimate pose", |bch| bch.iter(|| cal.estimate(black_box(l), g.cable_length_m)));
}

criterion_group!(model, benches);
criterion_main!(model);
