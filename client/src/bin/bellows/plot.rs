//! `bellows runs plot`: what a person looks at after a run — each rotation
//! component over time, the estimate beside the IMU's truth and the setpoint
//! (like the paper's Figs. 9 and 12), the inductances, the commanded
//! pressures, and the run's events marked on the time axis. The font is
//! embedded (DejaVu Sans, client/assets/), so no system fonts are needed.

use bellows_client::ClientError;
use bellows_model::kinematics::{Bend, JointPose, bend_from_rotation};
use bellows_proto::v1 as pb;
use nalgebra::{Quaternion, Rotation3, UnitQuaternion};
use plotters::prelude::*;

/// DejaVu Sans (Bitstream Vera licence, client/assets/DejaVuSans-LICENSE.txt).
const FONT: &[u8] = include_bytes!("../../../assets/DejaVuSans.ttf");

/// One line of a panel: its legend, colour, and the value it draws from a sample.
type Line = (&'static str, RGBColor, Box<dyn Fn(&pb::RunSample) -> f64>);
/// One panel: its y-axis label and its lines.
type Panel = (&'static str, Vec<Line>);

/// At most this many points per series; longer runs are decimated.
const MAX_POINTS: i64 = 4000;

fn err(e: impl std::fmt::Display) -> ClientError {
    ClientError::InvalidArgument(format!("plotting: {e}"))
}

/// A panel's legend, the same on every panel: upper right, on a light box.
fn draw_legend<'a, DB: DrawingBackend + 'a, CT: CoordTranslate>(chart: &mut ChartContext<'a, DB, CT>) -> Result<(), ClientError> {
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperRight)
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .label_font(("sans-serif", 13))
        .draw()
        .map_err(err)
}

/// The cable length h a run was recorded with, from its configuration
/// snapshot (the paper's 0.197 m if the snapshot has none).
pub fn run_cable_length_m(run: &pb::Run) -> f64 {
    serde_json::from_str::<serde_json::Value>(&run.config_snapshot_json)
        .ok()
        .and_then(|v| v["geometry"]["cable_length_m"].as_f64())
        .unwrap_or(0.197)
}

/// A stored sample's estimated joint pose (cable length `h_m`).
pub fn sample_pose(s: &pb::RunSample, h_m: f64) -> Option<JointPose> {
    JointPose::from_halves(
        Bend { u_rad: s.proximal_u_rad, v_rad: s.proximal_v_rad },
        Bend { u_rad: s.distal_u_rad, v_rad: s.distal_v_rad },
        h_m,
    )
    .ok()
}

/// A stored sample's IMU rotation, if it carries a reading (x, y, z, w).
pub fn sample_imu(s: &pb::RunSample) -> Option<Rotation3<f64>> {
    match s.imu_quaternion.as_slice() {
        [x, y, z, w] => Some(UnitQuaternion::from_quaternion(Quaternion::new(*w, *x, *y, *z)).to_rotation_matrix()),
        _ => None,
    }
}

/// Draws the plot of a run whose samples and events were read.
pub fn draw(out: &std::path::Path, run: &pb::Run, samples: &[pb::RunSample], events: &[pb::RunEvent]) -> Result<(), ClientError> {
    if samples.is_empty() {
        return Err(ClientError::InvalidArgument(format!("run {} has no samples to plot", run.run_id)));
    }
    plotters::style::register_font("sans-serif", FontStyle::Normal, FONT).map_err(|_| err("the embedded font did not load"))?;
    let t0 = samples[0].acquired_time_us;
    let t = |us: i64| (us - t0) as f64 * 1e-6;
    let t_end = t(samples[samples.len() - 1].acquired_time_us).max(1e-3);
    let root = BitMapBackend::new(out, (1400, 1300)).into_drawing_area();
    root.fill(&WHITE).map_err(err)?;
    let (title, body) = root.split_vertically(40);
    title
        .draw(&Text::new(
            format!("run {} · {} · {} · {} samples", run.run_id, run.joint, run.label, run.sample_count),
            (20, 10),
            ("sans-serif", 22),
        ))
        .map_err(err)?;
    let panels = body.split_evenly((4, 1));
    let deg = |x: f64| x.to_degrees();
    let h = run_cable_length_m(run);
    // The whole joint read as one section: composed from the halves, and the IMU's.
    let nan = Bend { u_rad: f64::NAN, v_rad: f64::NAN };
    let joint = move |s: &pb::RunSample| sample_pose(s, h).map_or(nan, |p| p.overall);
    let imu = move |s: &pb::RunSample| sample_imu(s).and_then(|r| bend_from_rotation(&r).ok()).map_or(nan, |(b, _)| b);
    let kpa = |i: usize| move |s: &pb::RunSample| s.pressures_pa.get(i).copied().unwrap_or(f64::NAN) * 1e-3;
    let grey = RGBColor(150, 150, 150);
    let series: [Panel; 4] = [
        (
            "u (°)",
            vec![
                ("distal u_a", BLUE, Box::new(move |s: &pb::RunSample| deg(s.distal_u_rad))),
                ("proximal u_b", RED, Box::new(move |s: &pb::RunSample| deg(s.proximal_u_rad))),
                ("joint u (inductance)", BLACK, Box::new(move |s: &pb::RunSample| deg(joint(s).u_rad))),
                ("IMU û", GREEN, Box::new(move |s: &pb::RunSample| deg(imu(s).u_rad))),
                ("setpoint u", grey, Box::new(move |s: &pb::RunSample| deg(s.setpoint_u_rad))),
            ],
        ),
        (
            "v (°)",
            vec![
                ("distal v_a", BLUE, Box::new(move |s: &pb::RunSample| deg(s.distal_v_rad))),
                ("proximal v_b", RED, Box::new(move |s: &pb::RunSample| deg(s.proximal_v_rad))),
                ("joint v (inductance)", BLACK, Box::new(move |s: &pb::RunSample| deg(joint(s).v_rad))),
                ("IMU v̂", GREEN, Box::new(move |s: &pb::RunSample| deg(imu(s).v_rad))),
                ("setpoint v", grey, Box::new(move |s: &pb::RunSample| deg(s.setpoint_v_rad))),
            ],
        ),
        (
            "inductance (µH)",
            vec![
                ("L1a", BLUE, Box::new(|s: &pb::RunSample| s.inductance_h.first().copied().unwrap_or(f64::NAN) * 1e6)),
                ("L2a", GREEN, Box::new(|s: &pb::RunSample| s.inductance_h.get(1).copied().unwrap_or(f64::NAN) * 1e6)),
                ("L3b", RED, Box::new(|s: &pb::RunSample| s.inductance_h.get(2).copied().unwrap_or(f64::NAN) * 1e6)),
                ("L4b", MAGENTA, Box::new(|s: &pb::RunSample| s.inductance_h.get(3).copied().unwrap_or(f64::NAN) * 1e6)),
            ],
        ),
        (
            "commanded pressure (kPa)",
            vec![
                ("P1", BLUE, Box::new(kpa(0))),
                ("P2", GREEN, Box::new(kpa(1))),
                ("P3", RED, Box::new(kpa(2))),
                ("P4", MAGENTA, Box::new(kpa(3))),
            ],
        ),
    ];
    for (area, (ylabel, lines)) in panels.iter().zip(series.iter()) {
        let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
        for (_, _, f) in lines {
            for s in samples {
                let y = f(s);
                if y.is_finite() {
                    lo = lo.min(y);
                    hi = hi.max(y);
                }
            }
        }
        if !lo.is_finite() {
            (lo, hi) = (-1.0, 1.0);
        }
        let pad = ((hi - lo) * 0.08).max(1e-3);
        let mut chart = ChartBuilder::on(area)
            .margin(12)
            .x_label_area_size(36)
            .y_label_area_size(70)
            .build_cartesian_2d(0.0..t_end, (lo - pad)..(hi + pad))
            .map_err(err)?;
        chart.configure_mesh().x_desc("time since start (s)").y_desc(*ylabel).label_style(("sans-serif", 14)).draw().map_err(err)?;
        for (name, color, f) in lines {
            let pts = samples.iter().map(|s| (t(s.acquired_time_us), f(s))).filter(|(_, y)| y.is_finite());
            let color = *color;
            chart
                .draw_series(LineSeries::new(pts, color.stroke_width(2)))
                .map_err(err)?
                .label(*name)
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2)));
        }
        // Events on the time axis.
        for e in events {
            let et = e.time.as_ref().map(|ts| t(ts.seconds * 1_000_000 + i64::from(ts.nanos) / 1000)).unwrap_or(f64::NAN);
            if (0.0..=t_end).contains(&et) {
                chart
                    .draw_series(std::iter::once(PathElement::new(vec![(et, lo - pad), (et, hi + pad)], RGBColor(120, 120, 120))))
                    .map_err(err)?;
                chart.draw_series(std::iter::once(Text::new(e.kind.clone(), (et, hi + pad * 0.5), ("sans-serif", 12)))).map_err(err)?;
            }
        }
        draw_legend(&mut chart)?;
    }
    root.present().map_err(err)?;
    Ok(())
}

/// Decimation that keeps a run to about [`MAX_POINTS`] points.
pub fn every_for(sample_count: i64) -> u32 {
    (sample_count / MAX_POINTS).clamp(1, u32::MAX as i64) as u32
}

/// One verification sample: estimate u, v; IMU û, v̂; orientation error; degrees.
type VerifyRow = (f64, f64, f64, f64, f64);
/// Picks one value of a row.
type Pick = fn(&VerifyRow) -> f64;

/// `bellows calib plot`: a calibration's estimate against the IMU over its
/// verification samples (like Fig. 9: u and v of the whole joint), and the
/// distribution of the orientation error (the angle between tip axes).
pub fn draw_calibration(
    out: &std::path::Path,
    doc: &bellows_model::document::CalibrationDocument,
    calibration: &bellows_model::estimator::JointCalibration,
    order: [usize; 4],
    samples: &[pb::RunSample],
) -> Result<(), ClientError> {
    use bellows_model::kinematics::angle_between;
    let h = doc.geometry.cable_length_m;
    // (index, estimate u, v, IMU u, v, error), degrees.
    let mut rows = Vec::with_capacity(samples.len());
    for s in samples {
        let l = order.map(|c| s.inductance_h.get(c).copied().unwrap_or(f64::NAN));
        let (Ok(e), Some(r)) = (calibration.estimate(l, h), sample_imu(s)) else { continue };
        let Ok((imu, _)) = bend_from_rotation(&r) else { continue };
        let err_deg = angle_between(&e.pose.tip_axis(), &(r * nalgebra::Vector3::z())).to_degrees();
        rows.push((
            e.pose.overall.u_rad.to_degrees(),
            e.pose.overall.v_rad.to_degrees(),
            imu.u_rad.to_degrees(),
            imu.v_rad.to_degrees(),
            err_deg,
        ));
    }
    if rows.is_empty() {
        return Err(ClientError::InvalidArgument("no verification samples with inductances and an IMU reading".into()));
    }
    plotters::style::register_font("sans-serif", FontStyle::Normal, FONT).map_err(|_| err("the embedded font did not load"))?;
    let stride = (rows.len() / MAX_POINTS as usize).max(1);
    let root = BitMapBackend::new(out, (1400, 1000)).into_drawing_area();
    root.fill(&WHITE).map_err(err)?;
    let (title, body) = root.split_vertically(40);
    let rmse = (rows.iter().map(|r| r.4 * r.4).sum::<f64>() / rows.len() as f64).sqrt();
    title
        .draw(&Text::new(
            format!("joint {} calibration {} · {} verification samples · orientation RMSE {rmse:.3}°", doc.joint, doc.version, rows.len()),
            (20, 10),
            ("sans-serif", 22),
        ))
        .map_err(err)?;
    let (top, bottom) = body.split_vertically(620);
    let halves = top.split_evenly((2, 1));
    for (k, area) in halves.iter().enumerate() {
        let (name, est, imu): (&str, Pick, Pick) = if k == 0 { ("u (°)", |r| r.0, |r| r.2) } else { ("v (°)", |r| r.1, |r| r.3) };
        let (lo, hi) =
            rows.iter().flat_map(|r| [est(r), imu(r)]).fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), y| (a.min(y), b.max(y)));
        let pad = ((hi - lo) * 0.08).max(0.5);
        let mut chart = ChartBuilder::on(area)
            .margin(12)
            .x_label_area_size(36)
            .y_label_area_size(70)
            .build_cartesian_2d(0.0..rows.len() as f64, (lo - pad)..(hi + pad))
            .map_err(err)?;
        chart.configure_mesh().x_desc("verification sample").y_desc(name).label_style(("sans-serif", 14)).draw().map_err(err)?;
        for (label, color, f) in [("IMU", RED, imu), ("inductance estimate", BLUE, est)] {
            let pts = rows.iter().enumerate().step_by(stride).map(|(i, r)| (i as f64, f(r)));
            chart
                .draw_series(LineSeries::new(pts, color.stroke_width(2)))
                .map_err(err)?
                .label(label)
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2)));
        }
        draw_legend(&mut chart)?;
    }
    // The error distribution.
    const BINS: usize = 40;
    let top_err = rows.iter().map(|r| r.4).fold(0.0f64, f64::max).max(1e-3);
    let width = top_err / BINS as f64;
    let mut counts = [0u32; BINS];
    for r in &rows {
        counts[((r.4 / width) as usize).min(BINS - 1)] += 1;
    }
    let peak = counts.iter().copied().max().unwrap_or(1).max(1);
    let mut chart = ChartBuilder::on(&bottom)
        .margin(12)
        .x_label_area_size(36)
        .y_label_area_size(70)
        .build_cartesian_2d(0.0..top_err, 0u32..peak + peak / 10 + 1)
        .map_err(err)?;
    chart.configure_mesh().x_desc("orientation error (°)").y_desc("samples").label_style(("sans-serif", 14)).draw().map_err(err)?;
    chart
        .draw_series(
            counts
                .iter()
                .enumerate()
                .map(|(i, &n)| Rectangle::new([(i as f64 * width, 0), ((i + 1) as f64 * width, n)], BLUE.mix(0.6).filled())),
        )
        .map_err(err)?;
    root.present().map_err(err)?;
    Ok(())
}
