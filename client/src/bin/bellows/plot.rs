//! `bellows runs plot`: what a person looks at after a run — each rotation
//! component over time, the estimate beside the IMU's truth and the setpoint
//! (like the paper's Figs. 9 and 12), the inductances, the commanded
//! pressures, and the run's events marked on the time axis. The font is
//! embedded (DejaVu Sans, client/assets/), so no system fonts are needed.

use bellows_client::ClientError;
use bellows_model::kinematics::{Bend, bend_from_rotation};
use bellows_proto::v1 as pb;
use nalgebra::{Quaternion, Rotation3, UnitQuaternion};
use plotters::prelude::*;

/// DejaVu Sans (Bitstream Vera licence, client/assets/DejaVuSans-LICENSE.txt).
const FONT: &[u8] = include_bytes!("../../../assets/DejaVuSans.ttf");

/// At most this many points per series; longer runs are decimated.
const MAX_POINTS: i64 = 4000;

fn err(e: impl std::fmt::Display) -> ClientError {
    ClientError::Local(format!("plotting: {e}"))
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

/// The angle between the tip axes of two bends read as one section each
/// ((u, v), radians), in degrees; `None` where either is not a bend (NaN: no
/// estimate, no reading). RunSample's whole-joint bend and IMU bend are such
/// readings, so this is how far apart two tips point.
pub fn tip_angle_deg(a: (f64, f64), b: (f64, f64)) -> Option<f64> {
    let axis = |(u, v): (f64, f64)| Bend::new(u, v).ok().map(|b| bellows_model::kinematics::bend_rotation(b) * nalgebra::Vector3::z());
    Some(bellows_model::kinematics::angle_between(&axis(a)?, &axis(b)?).to_degrees())
}

/// A stored sample's IMU rotation, if it carries a reading (x, y, z, w).
pub fn sample_imu(s: &pb::RunSample) -> Option<Rotation3<f64>> {
    match s.imu_quaternion.as_slice() {
        [x, y, z, w] => Some(UnitQuaternion::from_quaternion(Quaternion::new(*w, *x, *y, *z)).to_rotation_matrix()),
        _ => None,
    }
}

/// A y-range for a panel: all the data when it is of one scale; when a few
/// values lie far outside the bulk (beyond half the bulk's span again, e.g.
/// a bad calibration's ±200°), the 0.5th to 99.5th percentiles, with the
/// rest drawn at the edge (clipped) and said so, so that they can neither
/// squash the panel nor run over the next one.
fn robust_range(mut ys: Vec<f64>) -> (f64, f64, bool) {
    ys.retain(|y| y.is_finite());
    if ys.is_empty() {
        return (-1.0, 1.0, false);
    }
    ys.sort_by(f64::total_cmp);
    let at = |q: f64| ys[((ys.len() - 1) as f64 * q).round() as usize];
    let (lo, hi) = (at(0.005), at(0.995));
    let (min, max) = (ys[0], ys[ys.len() - 1]);
    let span = (hi - lo).max(1e-9);
    let far = min < lo - 0.5 * span || max > hi + 0.5 * span;
    let (lo, hi) = if far { (lo, hi) } else { (min, max) };
    let pad = ((hi - lo) * 0.08).max(1e-3);
    (lo - pad, hi + pad, far)
}

/// How a line is drawn: solid or dashed, and its width.
#[derive(Clone, Copy)]
enum Stroke {
    Solid(u32),
    Dashed(u32),
}

/// One line of a panel: its legend, colour, stroke, and the value it draws from a sample.
type StyledLine = (&'static str, RGBColor, Stroke, Box<dyn Fn(&pb::RunSample) -> f64>);

/// The run plot's five panels: each a y label and its lines, each line a
/// value of a RunSample as the server computed it.
fn run_panels() -> [(&'static str, Vec<StyledLine>); 5] {
    let deg = |x: f64| x.to_degrees();
    let at = |v: &[f64], i: usize| v.get(i).copied().unwrap_or(f64::NAN);
    let kpa = |i: usize| move |s: &pb::RunSample| at(&s.pressures_pa, i) * 1e-3;
    let tip_angle = |a: (f64, f64), b: (f64, f64)| tip_angle_deg(a, b).unwrap_or(f64::NAN);
    let orange = RGBColor(230, 120, 0);
    [
        (
            "u (°)",
            vec![
                // The setpoint wide and pale first: the estimate that tracks it stays visible on top.
                ("setpoint u", RGBColor(190, 190, 190), Stroke::Solid(6), Box::new(move |s: &pb::RunSample| deg(s.setpoint_u_rad))),
                ("IMU û", GREEN, Stroke::Solid(4), Box::new(move |s: &pb::RunSample| deg(at(&s.imu_bend_rad, 0)))),
                ("joint u (inductance)", BLACK, Stroke::Solid(2), Box::new(move |s: &pb::RunSample| deg(s.overall_u_rad))),
                ("distal u_a", BLUE, Stroke::Solid(1), Box::new(move |s: &pb::RunSample| deg(s.distal_u_rad))),
                ("proximal u_b", RED, Stroke::Dashed(2), Box::new(move |s: &pb::RunSample| deg(s.proximal_u_rad))),
            ],
        ),
        (
            "v (°)",
            vec![
                ("setpoint v", RGBColor(190, 190, 190), Stroke::Solid(6), Box::new(move |s: &pb::RunSample| deg(s.setpoint_v_rad))),
                ("IMU v̂", GREEN, Stroke::Solid(4), Box::new(move |s: &pb::RunSample| deg(at(&s.imu_bend_rad, 1)))),
                ("joint v (inductance)", BLACK, Stroke::Solid(2), Box::new(move |s: &pb::RunSample| deg(s.overall_v_rad))),
                ("distal v_a", BLUE, Stroke::Solid(1), Box::new(move |s: &pb::RunSample| deg(s.distal_v_rad))),
                ("proximal v_b", RED, Stroke::Dashed(2), Box::new(move |s: &pb::RunSample| deg(s.proximal_v_rad))),
            ],
        ),
        (
            "error (°)",
            vec![
                (
                    "tracking: setpoint vs estimate",
                    BLACK,
                    Stroke::Solid(2),
                    Box::new(move |s: &pb::RunSample| tip_angle((s.setpoint_u_rad, s.setpoint_v_rad), (s.overall_u_rad, s.overall_v_rad))),
                ),
                (
                    "estimate vs IMU",
                    orange,
                    Stroke::Solid(1),
                    Box::new(move |s: &pb::RunSample| {
                        tip_angle((s.overall_u_rad, s.overall_v_rad), (at(&s.imu_bend_rad, 0), at(&s.imu_bend_rad, 1)))
                    }),
                ),
            ],
        ),
        (
            "inductance (µH)",
            vec![
                ("ch0", BLUE, Stroke::Solid(2), Box::new(move |s: &pb::RunSample| at(&s.inductance_h, 0) * 1e6)),
                ("ch1", GREEN, Stroke::Solid(2), Box::new(move |s: &pb::RunSample| at(&s.inductance_h, 1) * 1e6)),
                ("ch2", RED, Stroke::Solid(2), Box::new(move |s: &pb::RunSample| at(&s.inductance_h, 2) * 1e6)),
                ("ch3", MAGENTA, Stroke::Solid(2), Box::new(move |s: &pb::RunSample| at(&s.inductance_h, 3) * 1e6)),
            ],
        ),
        (
            "commanded pressure (kPa)",
            vec![
                ("P1", BLUE, Stroke::Solid(2), Box::new(kpa(0))),
                ("P2", GREEN, Stroke::Dashed(2), Box::new(kpa(1))),
                ("P3", RED, Stroke::Solid(2), Box::new(kpa(2))),
                ("P4", MAGENTA, Stroke::Dashed(2), Box::new(kpa(3))),
            ],
        ),
    ]
}

/// The run plot's title, and a warning when the estimates were made under
/// the model-default calibration.
fn draw_title(
    title: &DrawingArea<BitMapBackend<'_>, plotters::coord::Shift>,
    run: &pb::Run,
    samples: &[pb::RunSample],
) -> Result<(), ClientError> {
    title
        .draw(&Text::new(
            format!("run {} · {} · {} · {} samples", run.run_id, run.joint, run.label, run.sample_count),
            (20, 8),
            ("sans-serif", 22),
        ))
        .map_err(err)?;
    let model_default = samples.iter().any(|s| s.calibration == 0);
    if model_default {
        title
            .draw(&Text::new(
                "estimates made under the model-default calibration (not a measured one): expect errors of several degrees",
                (20, 36),
                ("sans-serif", 15).into_font().color(&RGBColor(170, 60, 0)),
            ))
            .map_err(err)?;
    }
    Ok(())
}

/// Draws the plot of a run whose samples and events were read: each value as
/// the server computed it (RunSample), none recomputed here.
pub fn draw(out: &std::path::Path, run: &pb::Run, samples: &[pb::RunSample], events: &[pb::RunEvent]) -> Result<(), ClientError> {
    if samples.is_empty() {
        return Err(ClientError::InvalidArgument(format!("run {} has no samples to plot", run.run_id)));
    }
    plotters::style::register_font("sans-serif", FontStyle::Normal, FONT).map_err(|_| err("the embedded font did not load"))?;
    let t0 = samples[0].acquired_time_us;
    let t = |us: i64| (us - t0) as f64 * 1e-6;
    let t_end = t(samples[samples.len() - 1].acquired_time_us).max(1e-3);
    let root = BitMapBackend::new(out, (1400, 1500)).into_drawing_area();
    root.fill(&WHITE).map_err(err)?;
    let (title, body) = root.split_vertically(60);
    draw_title(&title, run, samples)?;
    let panels = body.split_evenly((5, 1));
    let panels_lines = run_panels();
    for (k, (area, (ylabel, lines))) in panels.iter().zip(panels_lines.iter()).enumerate() {
        let (lo, hi, clipped) = robust_range(lines.iter().flat_map(|(_, _, _, f)| samples.iter().map(f)).collect());
        let ydesc = if clipped { format!("{ylabel}, clipped") } else { ylabel.to_string() };
        let mut chart = ChartBuilder::on(area)
            .margin(12)
            .x_label_area_size(36)
            .y_label_area_size(70)
            .build_cartesian_2d(0.0..t_end, lo..hi)
            .map_err(err)?;
        chart.configure_mesh().x_desc("time since start (s)").y_desc(ydesc).label_style(("sans-serif", 14)).draw().map_err(err)?;
        for (name, color, stroke, f) in lines {
            // Clipped to the panel: a value outside its range is drawn at the edge.
            let pts: Vec<(f64, f64)> = samples
                .iter()
                .map(|s| (t(s.acquired_time_us), f(s)))
                .filter(|(_, y)| y.is_finite())
                .map(|(x, y)| (x, y.clamp(lo, hi)))
                .collect();
            if pts.is_empty() {
                continue;
            }
            let color = *color;
            let (style, w) = match *stroke {
                Stroke::Solid(w) | Stroke::Dashed(w) => (color.stroke_width(w), w),
            };
            let drawn = match stroke {
                Stroke::Solid(_) => chart.draw_series(LineSeries::new(pts, style)).map_err(err)?,
                Stroke::Dashed(_) => chart.draw_series(DashedLineSeries::new(pts, 8, 5, style)).map_err(err)?,
            };
            drawn.label(*name).legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(w)));
        }
        // Events: a line on every panel; labels on the top one only, on three
        // staggered rows, skipping one that would touch the last on its row.
        let px_per_s = 1200.0 / t_end;
        let mut row_end = [f64::NEG_INFINITY; 3];
        for (i, e) in events.iter().enumerate() {
            let et = e.time.as_ref().map(|ts| t(ts.seconds * 1_000_000 + i64::from(ts.nanos) / 1000)).unwrap_or(f64::NAN);
            if !(0.0..=t_end).contains(&et) {
                continue;
            }
            chart.draw_series(std::iter::once(PathElement::new(vec![(et, lo), (et, hi)], RGBColor(170, 170, 170)))).map_err(err)?;
            if k == 0 {
                let row = i % 3;
                let width_s = (e.kind.chars().count() as f64 * 7.0 + 6.0) / px_per_s;
                if et > row_end[row] {
                    let y = hi - (hi - lo) * (0.06 + 0.09 * row as f64);
                    chart.draw_series(std::iter::once(Text::new(e.kind.clone(), (et, y), ("sans-serif", 12)))).map_err(err)?;
                    row_end[row] = et + width_s;
                }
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
#[allow(clippy::too_many_lines, reason = "one figure's drawing calls, in the order they are drawn")]
pub fn draw_calibration(
    out: &std::path::Path,
    doc: &bellows_model::document::CalibrationDocument,
    calibration: &bellows_model::estimator::JointCalibration,
    order: [usize; 4],
    samples: &[pb::RunSample],
) -> Result<(), ClientError> {
    use bellows_model::kinematics::angle_between;
    let h = doc.geometry.cable_length_m;
    // (estimate u, v, IMU u, v, error), degrees, and each sample's time in seconds.
    let mut rows = Vec::with_capacity(samples.len());
    let mut times = Vec::with_capacity(samples.len());
    let t0 = samples.first().map_or(0, |s| s.acquired_time_us);
    for s in samples {
        let l = order.map(|c| s.inductance_h.get(c).copied().unwrap_or(f64::NAN));
        let (Ok(e), Some(r)) = (calibration.estimate(l, h), sample_imu(s)) else { continue };
        let Ok((imu, _)) = bend_from_rotation(&r) else { continue };
        let err_deg = angle_between(&e.pose.tip_axis(), &(r * nalgebra::Vector3::z())).to_degrees();
        times.push((s.acquired_time_us - t0) as f64 * 1e-6);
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
        let (lo, hi, _) = robust_range(rows.iter().flat_map(|r| [est(r), imu(r)]).collect());
        let t_end = times.last().copied().unwrap_or(1.0).max(1e-3);
        let mut chart = ChartBuilder::on(area)
            .margin(12)
            .x_label_area_size(36)
            .y_label_area_size(70)
            .build_cartesian_2d(0.0..t_end, lo..hi)
            .map_err(err)?;
        chart
            .configure_mesh()
            .x_desc("time in the verification data (s)")
            .y_desc(name)
            .label_style(("sans-serif", 14))
            .draw()
            .map_err(err)?;
        // The IMU wide and pale underneath, the estimate thin on top: both stay visible where they agree.
        for (label, color, w, f) in [("IMU", RGBColor(240, 110, 110), 5, imu), ("inductance estimate", BLUE, 1, est)] {
            let pts = rows.iter().zip(&times).step_by(stride).map(|(r, &t)| (t, f(r).clamp(lo, hi)));
            chart
                .draw_series(LineSeries::new(pts, color.stroke_width(w)))
                .map_err(err)?
                .label(label)
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(w)));
        }
        draw_legend(&mut chart)?;
    }
    // The error distribution, its range fitted to the data: up to the 99.5th
    // percentile, with the few beyond counted in the last bin and said so.
    const BINS: usize = 40;
    let mut errs: Vec<f64> = rows.iter().map(|r| r.4).collect();
    errs.sort_by(f64::total_cmp);
    let top_err = errs[((errs.len() - 1) as f64 * 0.995).round() as usize].max(1e-3) * 1.02;
    let beyond = errs.iter().filter(|e| **e > top_err).count();
    let width = top_err / BINS as f64;
    let mut counts = [0u32; BINS];
    for r in &rows {
        counts[((r.4 / width) as usize).min(BINS - 1)] += 1;
    }
    let xdesc = if beyond > 0 {
        format!("orientation error (°); {beyond} samples above {top_err:.2}° counted in the last bin")
    } else {
        "orientation error (°)".into()
    };
    let peak = counts.iter().copied().max().unwrap_or(1).max(1);
    let mut chart = ChartBuilder::on(&bottom)
        .margin(12)
        .x_label_area_size(36)
        .y_label_area_size(70)
        .build_cartesian_2d(0.0..top_err, 0u32..peak + peak / 10 + 1)
        .map_err(err)?;
    chart.configure_mesh().x_desc(xdesc).y_desc("samples").label_style(("sans-serif", 14)).draw().map_err(err)?;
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

/// `bellows model draw`: the joint of the model at a pose, in 3-D: the cable,
/// the bellows, every coil, the plates, the arm and the frames at the plates.
#[allow(clippy::too_many_lines, reason = "one figure's drawing calls, in the order they are drawn")]
pub fn draw_joint(out: &std::path::Path, d: &bellows_model::drawing::JointDrawing, title: &str) -> Result<(), ClientError> {
    use plotters::coord::ranged3d::ProjectionMatrixBuilder;
    plotters::style::register_font("sans-serif", FontStyle::Normal, FONT).map_err(|_| err("the embedded font did not load"))?;
    // Equal scales on the three axes, about the joint itself; the arm, which
    // would shrink the joint to a corner, is cut where it leaves the box.
    let all = d.cable.iter().chain(d.plates.iter().flatten()).chain(d.coils.iter().flatten());
    let (mut lo, mut hi) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
    for p in all {
        for k in 0..3 {
            lo[k] = lo[k].min(p[k]);
            hi[k] = hi[k].max(p[k]);
        }
    }
    let half = (0..3).map(|k| hi[k] - lo[k]).fold(0.0f64, f64::max) * 0.75 + 1e-3;
    let mid = |k: usize| 0.5 * (lo[k] + hi[k]);
    let range = |k: usize| (mid(k) - half)..(mid(k) + half);
    let arm: Vec<nalgebra::Point3<f64>> = match d.arm.as_slice() {
        [a, b] => {
            // The largest t in [0, 1] with a + t·(b − a) inside the box.
            let t = (0..3)
                .map(|k| {
                    let dk = b[k] - a[k];
                    let edge = if dk > 0.0 { mid(k) + half } else { mid(k) - half };
                    if dk.abs() < 1e-12 { 1.0 } else { ((edge - a[k]) / dk).clamp(0.0, 1.0) }
                })
                .fold(1.0f64, f64::min);
            vec![*a, a + (b - a) * t]
        }
        _ => Vec::new(),
    };
    let root = BitMapBackend::new(out, (1000, 1000)).into_drawing_area();
    root.fill(&WHITE).map_err(err)?;
    // Plotters' vertical axis is its second: the model's z (along the straight cable) goes there.
    let mut chart = ChartBuilder::on(&root)
        .caption(format!("{title} · axes in cm"), ("sans-serif", 20))
        .margin(20)
        .build_cartesian_3d(range(0), range(2), range(1))
        .map_err(err)?;
    chart.with_projection(|mut p: ProjectionMatrixBuilder| {
        p.yaw = 0.7;
        p.pitch = 0.35;
        p.scale = 0.85;
        p.into_matrix()
    });
    chart
        .configure_axes()
        .x_formatter(&|v| format!("{:.0}", v * 100.0))
        .y_formatter(&|v| format!("{:.0}", v * 100.0))
        .z_formatter(&|v| format!("{:.0}", v * 100.0))
        .light_grid_style(RGBColor(235, 235, 235))
        .max_light_lines(4)
        .label_style(("sans-serif", 12))
        .draw()
        .map_err(err)?;
    let pt = |p: &nalgebra::Point3<f64>| (p.x, p.z, p.y);
    let line = |pts: &[nalgebra::Point3<f64>]| pts.iter().map(pt).collect::<Vec<_>>();
    for c in &d.coils {
        chart.draw_series(LineSeries::new(line(c), RGBColor(210, 120, 30).stroke_width(1))).map_err(err)?;
    }
    for b in &d.bellows {
        chart.draw_series(LineSeries::new(line(b), RGBColor(140, 140, 140).stroke_width(1))).map_err(err)?;
    }
    for p in &d.plates {
        chart.draw_series(LineSeries::new(line(p), RGBColor(40, 80, 200).stroke_width(3))).map_err(err)?;
    }
    chart
        .draw_series(LineSeries::new(line(&d.cable), BLACK.stroke_width(3)))
        .map_err(err)?
        .label("cable")
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], BLACK.stroke_width(3)));
    if !arm.is_empty() {
        chart
            .draw_series(LineSeries::new(line(&arm), RGBColor(90, 40, 120).stroke_width(4)))
            .map_err(err)?
            .label("arm (cut at the box)")
            .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], RGBColor(90, 40, 120).stroke_width(4)));
    }
    // Each plate's frame: x red, y green, z blue, 3 cm.
    for f in &d.frames {
        for (axis, color) in [(nalgebra::Vector3::x(), RED), (nalgebra::Vector3::y(), GREEN), (nalgebra::Vector3::z(), BLUE)] {
            let o = f * nalgebra::Point3::origin();
            let e = f * nalgebra::Point3::from(axis * 0.03);
            chart.draw_series(LineSeries::new(vec![pt(&o), pt(&e)], color.stroke_width(3))).map_err(err)?;
        }
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperLeft)
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .draw()
        .map_err(err)?;
    root.present().map_err(err)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::robust_range;

    #[test]
    fn a_panel_of_one_scale_shows_everything_and_far_outliers_are_clipped() {
        let ys: Vec<f64> = (0..1000).map(|i| (i as f64 * 0.01).sin() * 10.0).collect();
        let (lo, hi, clipped) = robust_range(ys.clone());
        assert!(!clipped && lo < -9.9 && hi > 9.9);
        // A bad calibration's ±200° in a few samples: cut to the bulk, and said so.
        let mut wild = ys;
        wild.extend([200.0, -200.0, 180.0]);
        let (lo, hi, clipped) = robust_range(wild);
        assert!(clipped && lo > -15.0 && hi < 15.0, "{lo}..{hi}");
        assert_eq!(robust_range(vec![f64::NAN]), (-1.0, 1.0, false));
    }
}
