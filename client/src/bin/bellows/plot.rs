//! `bellows runs plot`: what a person looks at after a run — each half's
//! rotation components over time (like the paper's Figs. 9 and 12), the
//! inductances, and the run's events marked on the time axis. The font is
//! embedded (DejaVu Sans, client/assets/), so no system fonts are needed.

use bellows_client::ClientError;
use bellows_proto::v1 as pb;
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

/// Draws the plot of a run whose samples and events were read.
pub fn draw(out: &std::path::Path, run: &pb::Run, samples: &[pb::RunSample], events: &[pb::RunEvent]) -> Result<(), ClientError> {
    if samples.is_empty() {
        return Err(ClientError::InvalidArgument(format!("run {} has no samples to plot", run.run_id)));
    }
    plotters::style::register_font("sans-serif", FontStyle::Normal, FONT).map_err(|_| err("the embedded font did not load"))?;
    let t0 = samples[0].acquired_time_us;
    let t = |us: i64| (us - t0) as f64 * 1e-6;
    let t_end = t(samples[samples.len() - 1].acquired_time_us).max(1e-3);
    let root = BitMapBackend::new(out, (1400, 1000)).into_drawing_area();
    root.fill(&WHITE).map_err(err)?;
    let (title, body) = root.split_vertically(40);
    title
        .draw(&Text::new(
            format!("run {} · {} · {} · {} samples", run.run_id, run.joint, run.label, run.sample_count),
            (20, 10),
            ("sans-serif", 22),
        ))
        .map_err(err)?;
    let panels = body.split_evenly((3, 1));
    let deg = |x: f64| x.to_degrees();
    let series: [Panel; 3] = [
        (
            "u (°)",
            vec![
                ("distal u_a", BLUE, Box::new(move |s: &pb::RunSample| deg(s.distal_u_rad))),
                ("proximal u_b", RED, Box::new(move |s: &pb::RunSample| deg(s.proximal_u_rad))),
                ("joint u_a + u_b", BLACK, Box::new(move |s: &pb::RunSample| deg(s.distal_u_rad + s.proximal_u_rad))),
            ],
        ),
        (
            "v (°)",
            vec![
                ("distal v_a", BLUE, Box::new(move |s: &pb::RunSample| deg(s.distal_v_rad))),
                ("proximal v_b", RED, Box::new(move |s: &pb::RunSample| deg(s.proximal_v_rad))),
                ("joint v_a + v_b", BLACK, Box::new(move |s: &pb::RunSample| deg(s.distal_v_rad + s.proximal_v_rad))),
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
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperRight)
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .label_font(("sans-serif", 13))
            .draw()
            .map_err(err)?;
    }
    root.present().map_err(err)?;
    Ok(())
}

/// Decimation that keeps a run to about [`MAX_POINTS`] points.
pub fn every_for(sample_count: i64) -> u32 {
    (sample_count / MAX_POINTS).clamp(1, u32::MAX as i64) as u32
}
