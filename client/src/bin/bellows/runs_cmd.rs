//! `bellows runs …`: run logs on the server.

use bellows_client::ClientError;
use bellows_proto::v1 as pb;
use clap::{Args, Subcommand};
use serde_json::json;

use crate::server_cmd::ServerArgs;

#[derive(Debug, Subcommand)]
pub enum RunsCommand {
    /// Start recording a joint; prints the run id.
    Start {
        #[command(flatten)]
        joint: crate::JointArg,
        /// Label.
        #[arg(long)]
        label: String,
        /// Notes.
        #[arg(long, default_value = "")]
        notes: String,
        /// Print {"run_id": N}.
        #[arg(long)]
        json: bool,
    },
    /// Stop a run.
    Stop {
        /// Run id.
        run: i64,
    },
    /// List runs, newest first.
    List(ListArgs),
    /// Recompute a run's estimates under another calibration version and compare.
    Reestimate {
        /// Run id.
        run: i64,
        /// Calibration version of the run's joint (0: the model default).
        #[arg(long)]
        calibration: u32,
        /// One JSON object.
        #[arg(long)]
        json: bool,
    },
    /// One run's metadata and summary.
    Show {
        /// Run id.
        run: i64,
        /// One JSON object.
        #[arg(long)]
        json: bool,
    },
    /// A run's samples.
    Read {
        /// Run id.
        run: i64,
        /// Only from this time (RFC 3339 or µs since 1970).
        #[arg(long)]
        from: Option<String>,
        /// Only before this time.
        #[arg(long)]
        to: Option<String>,
        /// Every n-th sample.
        #[arg(long, default_value_t = 1)]
        every: u32,
        /// JSON lines.
        #[arg(long)]
        json: bool,
    },
    /// Write a run's samples to a file.
    Export {
        /// Run id.
        run: i64,
        /// File format.
        #[arg(long, value_enum)]
        format: ExportFormat,
        /// Output file.
        #[arg(long)]
        out: std::path::PathBuf,
        /// MCAP only: the rate of the scene and tf topics, Hz (default 30, half the live view's 60).
        #[arg(long)]
        scene_hz: Option<f64>,
    },
    /// Draw a run to a PNG: rotation components of each half, inductances, events.
    Plot {
        /// Run id.
        run: i64,
        /// Output PNG.
        #[arg(long)]
        out: std::path::PathBuf,
    },
    /// Delete a run (admin). A run that stored calibrations were fitted or
    /// verified on needs --force.
    Delete {
        /// Run id.
        run: i64,
        /// Delete it even though calibrations were made from it.
        #[arg(long)]
        force: bool,
    },
}

/// Export formats.
#[derive(Debug, Clone, Copy, clap::ValueEnum)]
pub enum ExportFormat {
    /// Comma-separated values with a header row.
    Csv,
    /// One JSON object per line.
    Jsonl,
    /// Apache Parquet: typed columns, `time` as timestamp[us, UTC], nulls where absent.
    Parquet,
    /// MCAP for Foxglove and Lichtblick: the live view's channels, made by the server.
    Mcap,
}

#[derive(Debug, Args)]
pub struct ListArgs {
    /// Only this joint.
    #[arg(long)]
    joint: Option<String>,
    /// Only this label.
    #[arg(long)]
    label: Option<String>,
    /// Only this state: running, completed, interrupted, failed.
    #[arg(long)]
    state: Option<String>,
    /// One JSON array.
    #[arg(long)]
    json: bool,
}

/// A run as JSON. ListRuns does not compute the error summaries (GetRun
/// does) but passes on those a GetRun kept, so a listed run without them
/// leaves them out rather than show zeros.
fn listed_json(r: &pb::Run) -> serde_json::Value {
    let mut j = run_json(r);
    if let Some(o) = j.as_object_mut()
        && !r.has_error_summary
    {
        for k in ["rms_imu_error_deg", "imu_samples", "rms_tracking_error_deg", "controlled_samples"] {
            o.remove(k);
        }
    }
    j
}

fn run_json(r: &pb::Run) -> serde_json::Value {
    let state =
        pb::RunState::try_from(r.state).unwrap_or(pb::RunState::Unspecified).as_str_name().trim_start_matches("RUN_STATE_").to_lowercase();
    json!({
        "run_id": r.run_id, "joint": r.joint, "label": r.label, "notes": r.notes, "state": state,
        "started_by": r.started_by, "start_time_us": r.start_time.as_ref().map(|t| t.seconds * 1_000_000 + i64::from(t.nanos) / 1000),
        "duration_s": r.duration_s, "sample_count": r.sample_count, "samples_lost": r.samples_lost, "writer_lost": r.writer_lost,
        "calibrations": r.calibrations,
        "rms_imu_error_deg": r.rms_imu_error_deg, "imu_samples": r.imu_samples,
        "rms_tracking_error_deg": r.rms_tracking_error_deg, "controlled_samples": r.controlled_samples,
    })
}

/// `runs show` for a person: what the run is, how long and how good, and its events.
fn print_run(r: &pb::Run, j: &serde_json::Value, events: &[pb::RunEvent]) {
    let start_us = r.start_time.as_ref().map(|t| t.seconds * 1_000_000 + i64::from(t.nanos) / 1000);
    println!("run {} on {}: {:?}", r.run_id, r.joint, r.label);
    if !r.notes.is_empty() {
        println!("  notes        {:?}", r.notes);
    }
    println!("  state        {}, started by {:?}", j["state"].as_str().unwrap_or(""), r.started_by);
    if let Some(t) = &r.start_time {
        println!("  started      {t}");
    }
    println!(
        "  duration     {:.1} s, {} samples ({} lost on the link, {} by the writer)",
        r.duration_s, r.sample_count, r.samples_lost, r.writer_lost
    );
    let versions: Vec<String> = r.calibrations.iter().map(|&v| bellows_client::calibration_label(v)).collect();
    println!("  calibrations {}", if versions.is_empty() { "none".to_string() } else { versions.join(", ") });
    match r.rms_imu_error_deg {
        Some(e) => println!("  vs IMU       {e:.2}° RMS over {} samples", r.imu_samples),
        None => println!("  vs IMU       no IMU readings"),
    }
    match r.rms_tracking_error_deg {
        Some(e) => println!("  tracking     {e:.2}° RMS over {} controlled samples", r.controlled_samples),
        None => println!("  tracking     not controlled"),
    }
    if events.is_empty() {
        return;
    }
    println!("  events:");
    for e in events {
        let at = e.time.as_ref().map(|t| t.seconds * 1_000_000 + i64::from(t.nanos) / 1000);
        let rel = match (at, start_us) {
            (Some(a), Some(s)) => format!("{:>9.3} s", (a - s) as f64 * 1e-6),
            _ => "        ?".into(),
        };
        // A control session's end carries its loop timing as JSON: shown as a table.
        match e.detail.split_once("; timing ") {
            Some((head, timing)) => {
                println!("    {rel}  {:<20} {head}", e.kind);
                if let Ok(serde_json::Value::Object(t)) = serde_json::from_str::<serde_json::Value>(timing) {
                    for (k, v) in &t {
                        println!("    {:>11}  {:<20}   {k:<28} {v}", "", "");
                    }
                }
            }
            None => println!("    {rel}  {:<20} {}", e.kind, e.detail),
        }
    }
}

fn parse_time(s: &str) -> Result<prost_types::Timestamp, ClientError> {
    if let Ok(us) = s.parse::<i64>() {
        return Ok(prost_types::Timestamp { seconds: us.div_euclid(1_000_000), nanos: (us.rem_euclid(1_000_000) * 1000) as i32 });
    }
    s.parse::<prost_types::Timestamp>()
        .map_err(|e| ClientError::InvalidArgument(format!("time {s:?}: {e} (use RFC 3339 or µs since 1970)")))
}

/// RunService with the connection's token, as `Client::runs` gives it.
type Runs = bellows_client::RunClient;

pub async fn run(s: &ServerArgs, cmd: RunsCommand) -> Result<(), ClientError> {
    let c = s.connect().await?;
    let mut runs = c.runs();
    match cmd {
        RunsCommand::Start { joint, label, notes, json } => {
            let r =
                runs.start_run(pb::StartRunRequest { joint: joint.to_string(), label, notes }).await?.into_inner().run.unwrap_or_default();
            if json {
                println!("{}", json!({"run_id": r.run_id}));
            } else {
                println!("{}", r.run_id);
            }
        }
        RunsCommand::Stop { run } => {
            let r = runs.stop_run(pb::StopRunRequest { run_id: run }).await?.into_inner().run.unwrap_or_default();
            println!(
                "run {} stopped: {} samples, {} lost on the link, {} lost by the writer",
                r.run_id, r.sample_count, r.samples_lost, r.writer_lost
            );
        }
        RunsCommand::List(a) => list(&mut runs, a).await?,
        RunsCommand::Show { run, json } => show(&mut runs, run, json).await?,
        RunsCommand::Read { run, from, to, every, json } => read(&mut runs, run, from, to, every, json).await?,
        RunsCommand::Export { format, scene_hz: Some(_), .. } if !matches!(format, ExportFormat::Mcap) => {
            return Err(ClientError::Local("--scene-hz is for --format mcap".into()));
        }
        RunsCommand::Export { run, format, out, scene_hz } => export(&mut runs, run, format, scene_hz, out).await?,
        RunsCommand::Plot { run, out } => plot(&mut runs, run, out).await?,
        RunsCommand::Reestimate { run, calibration, json } => reestimate(&mut runs, run, calibration, json).await?,
        RunsCommand::Delete { run, force } => {
            runs.delete_run(pb::DeleteRunRequest { run_id: run, force }).await?;
            println!("run {run} deleted");
        }
    }
    Ok(())
}

/// `runs list`: every page of ListRuns, as a table or JSON.
async fn list(runs: &mut Runs, a: ListArgs) -> Result<(), ClientError> {
    let state = match a.state.as_deref() {
        None => pb::RunState::Unspecified,
        Some(s) => pb::RunState::from_str_name(&format!("RUN_STATE_{}", s.to_uppercase()))
            .ok_or_else(|| ClientError::InvalidArgument(format!("--state {s:?}: use running, completed, interrupted or failed")))?,
    };
    let filter = pb::ListRunsRequest {
        joint: a.joint.clone().unwrap_or_default(),
        label: a.label.clone().unwrap_or_default(),
        state: state as i32,
        ..Default::default()
    };
    let all = bellows_client::runs::list_runs(runs, filter).await?;
    if a.json {
        println!("{}", serde_json::Value::Array(all.iter().map(listed_json).collect()));
    } else {
        println!(
            "{:>6} {:<10} {:<20} {:<12} {:>9} {:>10} {:>8} {:>9}",
            "run", "joint", "label", "state", "samples", "duration", "vs IMU", "tracking"
        );
        // Columns stay aligned: long labels and joint names are cut with an ellipsis.
        let fit = |s: &str, n: usize| {
            if s.chars().count() <= n { s.to_string() } else { format!("{}…", s.chars().take(n - 1).collect::<String>()) }
        };
        for r in &all {
            let j = run_json(r);
            // Blank where ListRuns has no kept summary (`runs show` computes it); "–" where there is none to have.
            let deg = |v: Option<f64>| match v {
                Some(d) => format!("{d:.2}°"),
                None if r.has_error_summary => "–".to_string(),
                None => String::new(),
            };
            println!(
                "{:>6} {:<10} {:<20} {:<12} {:>9} {:>9.1}s {:>8} {:>9}",
                r.run_id,
                fit(&r.joint, 10),
                fit(&r.label, 20),
                j["state"].as_str().unwrap_or(""),
                r.sample_count,
                r.duration_s,
                deg(r.rms_imu_error_deg),
                deg(r.rms_tracking_error_deg),
            );
        }
    }
    Ok(())
}

/// `runs show`: one run, its summaries and events.
async fn show(runs: &mut Runs, run: i64, json: bool) -> Result<(), ClientError> {
    let resp = runs.get_run(pb::GetRunRequest { run_id: run }).await?.into_inner();
    let r = resp.run.unwrap_or_default();
    let mut j = run_json(&r);
    let events: Vec<_> = resp
        .events
        .iter()
        .map(|e| json!({"time_us": e.time.as_ref().map(|t| t.seconds * 1_000_000 + i64::from(t.nanos) / 1000), "kind": e.kind, "detail": e.detail}))
        .collect();
    if json {
        j["events"] = serde_json::Value::Array(events);
        println!("{j}");
    } else {
        print_run(&r, &j, &resp.events);
    }
    Ok(())
}

/// `runs read`: the samples as a table, or as the export's JSON lines.
async fn read(runs: &mut Runs, run: i64, from: Option<String>, to: Option<String>, every: u32, json: bool) -> Result<(), ClientError> {
    let req = pb::ReadRunRequest {
        run_id: run,
        from_time: from.as_deref().map(parse_time).transpose()?,
        to_time: to.as_deref().map(parse_time).transpose()?,
        every,
        omit_raw: false,
        columnar: false,
    };
    let mut stream = runs.read_run(req).await?.into_inner();
    if json {
        // The export's columns, one JSON object per line.
        let mut e =
            bellows_client::export::Exporter::new(bellows_client::export::Format::Jsonl, std::io::BufWriter::new(std::io::stdout()))?;
        while let Some(batch) = stream.message().await? {
            for s in &batch.samples {
                e.push(s)?;
            }
        }
        e.finish()?;
        return Ok(());
    }
    println!("{:>8} {:>18}  {:>9} {:>9} {:>9} {:>9}", "sequence", "acquired (µs)", "u_a (°)", "v_a (°)", "u_b (°)", "v_b (°)");
    while let Some(batch) = stream.message().await? {
        for s in batch.samples {
            println!(
                "{:>8} {:>18}  {:>9.3} {:>9.3} {:>9.3} {:>9.3}",
                s.sequence,
                s.acquired_time_us,
                s.distal_u_rad.to_degrees(),
                s.distal_v_rad.to_degrees(),
                s.proximal_u_rad.to_degrees(),
                s.proximal_v_rad.to_degrees()
            );
        }
    }
    Ok(())
}

/// `runs export`: the run to a file: MCAP made by the server, or the
/// export's columns made here; written to `OUT.partial` and renamed once
/// whole, so a failed export leaves no file that looks complete.
async fn export(
    runs: &mut Runs,
    run: i64,
    format: ExportFormat,
    scene_hz: Option<f64>,
    out: std::path::PathBuf,
) -> Result<(), ClientError> {
    use bellows_client::export::Format;
    use bellows_client::runs::ExportAs;
    let what = match format {
        ExportFormat::Csv => ExportAs::Columns(Format::Csv),
        ExportFormat::Jsonl => ExportAs::Columns(Format::Jsonl),
        ExportFormat::Parquet => ExportAs::Columns(Format::Parquet),
        ExportFormat::Mcap => ExportAs::Mcap { scene_hz },
    };
    let done = bellows_client::runs::export_run(runs, run, what, &out).await?;
    if matches!(what, ExportAs::Mcap { .. }) {
        println!("{} samples written to {} ({} bytes)", done.samples, out.display(), done.bytes);
        let mut topics: Vec<_> = done.messages_per_topic.iter().collect();
        topics.sort();
        for (topic, n) in topics {
            println!("  {topic}: {n} messages");
        }
    } else {
        println!("{} samples written to {}", done.samples, out.display());
    }
    Ok(())
}

/// `runs plot`: the run over time, decimated to what a figure can show.
async fn plot(runs: &mut Runs, run: i64, out: std::path::PathBuf) -> Result<(), ClientError> {
    let got = runs.get_run(pb::GetRunRequest { run_id: run }).await?.into_inner();
    let r = got.run.unwrap_or_default();
    let every = crate::plot::every_for(r.sample_count);
    let req = pb::ReadRunRequest { run_id: run, every, omit_raw: true, ..Default::default() };
    let samples = bellows_client::runs::read_samples(runs, req).await?;
    crate::plot::draw(&out, &r, &samples, &got.events)?;
    println!("{} samples of run {run} plotted to {}", samples.len(), out.display());
    Ok(())
}

/// `runs reestimate`: the run under another calibration, against the one it was recorded under.
async fn reestimate(runs: &mut Runs, run: i64, calibration: u32, json: bool) -> Result<(), ClientError> {
    let r = runs.re_estimate(pb::ReEstimateRequest { run_id: run, calibration_version: calibration }).await?.into_inner();
    if json {
        println!(
            "{}",
            serde_json::json!({
                "run_id": r.run_id, "calibration_version": r.calibration_version,
                "recorded_calibrations": r.recorded_calibrations, "samples": r.samples,
                "rms_difference_deg": r.rms_difference_deg, "rms_bend_difference_rad": r.rms_bend_difference_rad,
                "rms_tip_difference_m": r.rms_tip_difference_m, "imu_samples": r.imu_samples,
                "recorded_rms_imu_error_deg": r.recorded_rms_imu_error_deg,
                "reestimated_rms_imu_error_deg": r.reestimated_rms_imu_error_deg,
                "outside_range_samples": r.outside_range_samples,
            })
        );
    } else {
        println!(
            "run {} re-estimated under calibration {} (recorded under {:?})",
            r.run_id,
            bellows_client::calibration_label(r.calibration_version),
            r.recorded_calibrations.iter().map(|&v| bellows_client::calibration_label(v)).collect::<Vec<_>>()
        );
        println!("  samples                 {} ({} outside the calibrated range)", r.samples, r.outside_range_samples);
        println!("  RMS orientation change  {:.3}°", r.rms_difference_deg);
        println!("  RMS tip position change {:.2} mm", r.rms_tip_difference_m * 1e3);
        let b: Vec<String> = r.rms_bend_difference_rad.iter().map(|x| format!("{:.3}°", x.to_degrees())).collect();
        println!("  RMS bend change         distal u/v, proximal u/v: {}", b.join(", "));
        match (r.recorded_rms_imu_error_deg, r.reestimated_rms_imu_error_deg) {
            (Some(a), Some(b)) => println!("  vs IMU ({} samples)     recorded {a:.3}°, re-estimated {b:.3}°", r.imu_samples),
            _ => println!("  no IMU readings in the run"),
        }
    }
    Ok(())
}
