//! `bellows calib …`: versioned calibrations on a server — list, show,
//! upload, export, import, activate, rollback, fit from runs, capture, plot.

use std::path::PathBuf;

use bellows_client::ClientError;
use bellows_model::document::CalibrationDocument;
use bellows_proto::v1 as pb;
use clap::{Args, Subcommand};
use serde_json::json;

use crate::server_cmd::{JointJson, ServerArgs, proto_duration};

/// `--activate [--force]`, as every command that makes a version takes it.
#[derive(Debug, Clone, Copy, clap::Args)]
struct Activation {
    /// Activate the new version.
    #[arg(long)]
    activate: bool,
    /// With --activate: even if its holdout RMSE is above the joint's limit (max_holdout_rmse_deg).
    #[arg(long, requires = "activate")]
    force: bool,
}

#[derive(Debug, Subcommand)]
pub enum CalibCommand {
    /// Every stored version, and which is active.
    List(JointJson),
    /// One version: provenance, statistics, range.
    Show(VersionArgs),
    /// Store a calibration document (docs/calibration.md) as a new version (admin).
    Upload(FileArgs),
    /// Print or write a version's document.
    Export(ExportArgs),
    /// Store a document exported from another joint or server as a new version (admin).
    Import(FileArgs),
    /// Make a version the one the pipeline uses (0: the model default) (admin).
    Activate(ActivateArgs),
    /// Go back to the version active before this one (admin).
    Rollback(JointJson),
    /// Fit a new version on recorded runs (admin).
    Fit(FitArgs),
    /// Run the calibration procedure on the joint and fit the result (admin).
    Capture(CaptureArgs),
    /// Estimate vs IMU over a version's verification data (like Fig. 9), and the error distribution.
    Plot(PlotArgs),
}

#[derive(Debug, Args)]
pub struct VersionArgs {
    /// Version number.
    #[arg(id = "calibration_version", value_name = "VERSION")]
    version: u32,
    #[command(flatten)]
    joint: crate::JointArg,
    /// JSON output.
    #[arg(long)]
    json: bool,
}

#[derive(Debug, Args)]
pub struct ActivateArgs {
    /// Version number.
    #[arg(id = "calibration_version", value_name = "VERSION")]
    version: u32,
    #[command(flatten)]
    joint: crate::JointArg,
    /// Activate even if its holdout RMSE is above the joint's limit (max_holdout_rmse_deg).
    #[arg(long)]
    force: bool,
}

#[derive(Debug, Args)]
pub struct FileArgs {
    /// The JSON document.
    file: PathBuf,
    #[command(flatten)]
    joint: crate::JointArg,
    #[command(flatten)]
    activation: Activation,
}

#[derive(Debug, Args)]
pub struct ExportArgs {
    /// Version number.
    #[arg(id = "calibration_version", value_name = "VERSION")]
    version: u32,
    #[command(flatten)]
    joint: crate::JointArg,
    /// Write here instead of standard output.
    #[arg(long)]
    out: Option<PathBuf>,
}

#[derive(Debug, Args)]
pub struct FitArgs {
    /// Runs to fit on.
    #[arg(required = true)]
    runs: Vec<i64>,
    /// Runs to verify on (default: the last 20 % of the samples).
    #[arg(long, num_args = 1..)]
    holdout: Vec<i64>,
    #[command(flatten)]
    joint: crate::JointArg,
    #[command(flatten)]
    activation: Activation,
    /// JSON output.
    #[arg(long)]
    json: bool,
}

#[derive(Debug, Args)]
pub struct CaptureArgs {
    /// Seconds of pseudo-random ΔP sequence per payload.
    #[arg(long, alias = "duration")]
    duration_s: f64,
    /// Seconds of the separate verification sequence per payload (default: a quarter of --duration-s).
    #[arg(long, alias = "verify")]
    verify_s: Option<f64>,
    /// Payloads to repeat at, kg, comma-separated (simulated joints only).
    #[arg(long, value_delimiter = ',')]
    payloads_kg: Vec<f64>,
    /// Seconds each ΔP pair is held.
    #[arg(long, alias = "hold")]
    hold_s: Option<f64>,
    /// Largest |ΔP|, kPa (default 90).
    #[arg(long, conflicts_with = "dp_max_pa")]
    dp_max_kpa: Option<f64>,
    /// Largest |ΔP|, Pa.
    #[arg(long)]
    dp_max_pa: Option<f64>,
    /// Seed of the sequence.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    #[command(flatten)]
    joint: crate::JointArg,
    #[command(flatten)]
    activation: Activation,
    /// JSON output (no progress bar).
    #[arg(long)]
    json: bool,
}

#[derive(Debug, Args)]
pub struct PlotArgs {
    /// Version number.
    #[arg(id = "calibration_version", value_name = "VERSION")]
    version: u32,
    /// The PNG to write.
    #[arg(long)]
    out: PathBuf,
    #[command(flatten)]
    joint: crate::JointArg,
}

fn info_json(i: &pb::CalibrationInfo) -> serde_json::Value {
    json!({
        "joint": i.joint, "version": i.version, "content_hash": i.content_hash, "author": i.author, "method": i.method,
        "created_us": i.create_time.as_ref().map(|t| t.seconds * 1_000_000 + i64::from(t.nanos) / 1000),
        "source_runs": i.source_runs, "holdout_runs": i.holdout_runs, "active": i.active,
        "holdout_orientation_rmse_deg": i.holdout_orientation_rmse_deg,
        "verified_holdout_rmse_deg": i.verified_holdout_rmse_deg, "verified": i.verified_holdout_rmse_deg.is_some(),
        "inductance_min_h": i.inductance_min_h, "inductance_max_h": i.inductance_max_h, "foreign_runs": i.foreign_runs,
    })
}

fn report_json(r: &pb::FitReport) -> serde_json::Value {
    json!({
        "fit_samples": r.fit_samples, "holdout_samples": r.holdout_samples,
        "rmse_deg": {"two_variable": r.two_variable_rmse_deg, "two_variable_degree3": r.two_variable_degree3_rmse_deg, "one_variable": r.one_variable_rmse_deg},
        "fit_rmse_rad": r.fit_rmse_rad, "fit_r2": r.fit_r2,
    })
}

fn print_report(r: &pb::FitReport) {
    println!("  {} samples fitted, {} verified", r.fit_samples, r.holdout_samples);
    println!("  orientation RMSE on the verification data (Table III):");
    println!("    two-variable, 4th order  {:.3}°  (stored)", r.two_variable_rmse_deg);
    println!("    two-variable, 3rd order  {:.3}°", r.two_variable_degree3_rmse_deg);
    println!("    one-variable, 4th order  {:.3}°", r.one_variable_rmse_deg);
}

fn read(path: &PathBuf) -> Result<String, ClientError> {
    std::fs::read_to_string(path).map_err(|e| ClientError::InvalidArgument(format!("reading {}: {e}", path.display())))
}

/// Runs as a calibration's provenance names them: "run 6", or "deleted run 6"
/// for one deleted since (documents are never rewritten).
/// Runs named in a provenance, in words: `run N`, `deleted run N`, or
/// `foreign run N` (not a run of this joint on this server, which the
/// calibration keeps as provenance only). At most [`NAMED_RUNS`] are named.
async fn runs_named(c: &bellows_client::Client, ids: &[i64], foreign: &[i64]) -> Result<String, ClientError> {
    let mut out = Vec::new();
    for &id in ids.iter().take(NAMED_RUNS) {
        if foreign.contains(&id) {
            out.push(format!("foreign run {id}"));
            continue;
        }
        match c.runs().get_run(pb::GetRunRequest { run_id: id }).await {
            Ok(_) => out.push(format!("run {id}")),
            Err(s) if s.code() == tonic::Code::NotFound => out.push(format!("deleted run {id}")),
            Err(s) => return Err(s.into()),
        }
    }
    if ids.len() > NAMED_RUNS {
        out.push(format!("and {} more", ids.len() - NAMED_RUNS));
    }
    Ok(if out.is_empty() { "none".into() } else { out.join(", ") })
}

/// Runs of a provenance that `calib show` names one by one.
const NAMED_RUNS: usize = 20;

/// Version 0 is not a stored document: say so rather than "no calibration version 0".
fn stored_version(version: u32, what: &str) -> Result<(), ClientError> {
    if version == 0 {
        return Err(ClientError::InvalidArgument(format!(
            "version 0 is the calibration generated from the joint's model, which has no stored document to {what}; \
             {what} takes a stored version (1, 2, …: `bellows calib list`)"
        )));
    }
    Ok(())
}

pub async fn run(server: &ServerArgs, cmd: CalibCommand) -> Result<(), ClientError> {
    let c = server.connect().await?;
    let mut cal = c.calibrations();
    match cmd {
        CalibCommand::List(a) => list(&mut cal, a).await?,
        CalibCommand::Show(a) => show(&c, &mut cal, a).await?,
        CalibCommand::Upload(a) => store(&mut cal, a, false).await?,
        CalibCommand::Import(a) => store(&mut cal, a, true).await?,
        CalibCommand::Export(a) => export(&mut cal, a).await?,
        CalibCommand::Activate(a) => {
            cal.activate_calibration(pb::ActivateCalibrationRequest { joint: a.joint.to_string(), version: a.version, force: a.force })
                .await?;
            println!("joint {}: version {} active", a.joint, a.version);
        }
        CalibCommand::Rollback(a) => {
            let r = cal.rollback_calibration(pb::RollbackCalibrationRequest { joint: a.joint.to_string() }).await?.into_inner();
            if a.json {
                println!("{}", json!({"active_version": r.active_version}));
            } else {
                println!("joint {}: rolled back to version {}", a.joint, r.active_version);
            }
        }
        CalibCommand::Fit(a) => fit(&mut cal, a).await?,
        CalibCommand::Capture(a) => capture(&mut cal, a).await?,
        CalibCommand::Plot(a) => plot(&c, &mut cal, a).await?,
    }
    Ok(())
}

/// `calib list`: the stored versions and the active one.
async fn list(cal: &mut CalClient, a: JointJson) -> Result<(), ClientError> {
    let r = cal.list_calibrations(pb::ListCalibrationsRequest { joint: a.joint.to_string() }).await?.into_inner();
    if a.json {
        println!(
            "{}",
            json!({"active_version": r.active_version, "calibrations": r.calibrations.iter().map(info_json).collect::<Vec<_>>()})
        );
        return Ok(());
    }
    println!("{:>3} {:>7} {:>10} {:<12} {:<16} method", "", "version", "RMSE (°)", "author", "hash");
    println!(
        "{:>3} {:>7} {:>10} {:<12} {:<16} generated from the joint's model (not stored: show, export and plot take 1, 2, …)",
        if r.active_version == 0 { "*" } else { "" },
        0,
        "—",
        "—",
        "—"
    );
    for i in &r.calibrations {
        println!(
            "{:>3} {:>7} {:>10} {:<12} {:<16} {}",
            if i.active { "*" } else { "" },
            i.version,
            match (i.verified_holdout_rmse_deg, i.holdout_orientation_rmse_deg) {
                (Some(v), _) => format!("{v:.3}"),
                (None, Some(r)) => format!("{r:.3}?"),
                (None, None) => "—".into(),
            },
            i.author,
            // By characters: the hash comes from the server, and a byte slice could split one.
            i.content_hash.chars().take(16).collect::<String>(),
            i.method
        );
    }
    Ok(())
}

/// `calib show`: one version's document and fit report.
async fn show(c: &bellows_client::Client, cal: &mut CalClient, a: VersionArgs) -> Result<(), ClientError> {
    stored_version(a.version, "show")?;
    let r = cal.get_calibration(pb::GetCalibrationRequest { joint: a.joint.to_string(), version: a.version }).await?.into_inner();
    let i = r.info.unwrap_or_default();
    let doc: Option<CalibrationDocument> = serde_json::from_str(&r.document_json).ok();
    if a.json {
        println!(
            "{}",
            json!({"info": info_json(&i), "provenance": doc.as_ref().map(|d| &d.provenance), "statistics": doc.as_ref().map(|d| &d.statistics)})
        );
        return Ok(());
    }
    println!("joint {} calibration {}{}", i.joint, i.version, if i.active { " (active)" } else { "" });
    println!("  hash     {}", i.content_hash);
    println!("  author   {}", i.author);
    println!("  method   {}", i.method);
    println!(
        "  runs     fitted on {}; verified on {}",
        runs_named(c, &i.source_runs, &i.foreign_runs).await?,
        runs_named(c, &i.holdout_runs, &i.foreign_runs).await?
    );
    match (i.verified_holdout_rmse_deg, i.holdout_orientation_rmse_deg) {
        (Some(v), _) => println!("  RMSE     {v:.3}° on the verification data (verified by this server)"),
        (None, Some(r)) => println!("  RMSE     {r:.3}° claimed by the document: unverified (activating it needs --force)"),
        (None, None) => println!("  RMSE     unverified: no holdout figure (activating it needs --force)"),
    }
    for (k, name) in ["L1a", "L2a", "L3b", "L4b"].iter().enumerate() {
        if let (Some(lo), Some(hi)) = (i.inductance_min_h.get(k), i.inductance_max_h.get(k)) {
            println!("  {name}      {:.4} to {:.4} µH", lo * 1e6, hi * 1e6);
        }
    }
    if let Some(c) = doc.as_ref().and_then(|d| d.statistics.comparison) {
        println!(
            "  compared two-variable deg 4 {:.3}°, deg 3 {:.3}°, one-variable {:.3}°",
            c.two_variable, c.two_variable_degree3, c.one_variable
        );
    }
    Ok(())
}

/// `calib export`: one version's document, to a file or stdout.
async fn export(cal: &mut CalClient, a: ExportArgs) -> Result<(), ClientError> {
    stored_version(a.version, "export")?;
    let doc = cal
        .export_calibration(pb::ExportCalibrationRequest { joint: a.joint.to_string(), version: a.version })
        .await?
        .into_inner()
        .document_json;
    match a.out {
        Some(p) => {
            std::fs::write(&p, doc).map_err(|e| ClientError::Local(format!("writing {}: {e}", p.display())))?;
            println!("wrote {}", p.display());
        }
        None => println!("{doc}"),
    }
    Ok(())
}

/// `calib fit`: a calibration fitted on recorded runs.
async fn fit(cal: &mut CalClient, a: FitArgs) -> Result<(), ClientError> {
    let r = cal
        .fit_calibration(pb::FitCalibrationRequest {
            joint: a.joint.to_string(),
            run_ids: a.runs,
            holdout_run_ids: a.holdout,
            holdout_fraction: 0.0,
            activate: a.activation.activate,
            force: a.activation.force,
        })
        .await?
        .into_inner();
    let (i, rep) = (r.info.unwrap_or_default(), r.report.unwrap_or_default());
    if a.json {
        println!("{}", json!({"info": info_json(&i), "report": report_json(&rep)}));
    } else {
        println!("stored as version {}{}", i.version, if i.active { ", active" } else { "" });
        print_report(&rep);
    }
    Ok(())
}

/// `calib plot`: a version's fit against its data.
async fn plot(c: &bellows_client::Client, cal: &mut CalClient, a: PlotArgs) -> Result<(), ClientError> {
    stored_version(a.version, "plot")?;
    let r = cal.get_calibration(pb::GetCalibrationRequest { joint: a.joint.to_string(), version: a.version }).await?.into_inner();
    let doc: CalibrationDocument = serde_json::from_str(&r.document_json).map_err(|e| ClientError::Other {
        code: tonic::Code::Internal,
        message: format!("the server sent a document this client cannot read: {e}"),
    })?;
    let (calibration, order) = doc.validate().map_err(|e| ClientError::InvalidArgument(e.to_string()))?;
    let runs: Vec<i64> =
        if doc.provenance.holdout_runs.is_empty() { doc.provenance.source_runs.clone() } else { doc.provenance.holdout_runs.clone() };
    if runs.is_empty() {
        return Err(ClientError::InvalidArgument(format!("version {} names no runs to plot against", a.version)));
    }
    let ranges: Vec<(Option<prost_types::Timestamp>, Option<prost_types::Timestamp>)> = if doc.provenance.holdout_time_ranges_us.is_empty()
    {
        vec![(None, None)]
    } else {
        doc.provenance.holdout_time_ranges_us.iter().map(|[a, b]| (Some(ts(*a)), Some(ts(*b)))).collect()
    };
    let mut samples = Vec::new();
    let mut rr = c.runs();
    for run in runs {
        for (from, to) in &ranges {
            let req = pb::ReadRunRequest { run_id: run, from_time: *from, to_time: *to, omit_raw: true, ..Default::default() };
            let read = bellows_client::runs::read_samples(&mut rr, req).await?;
            samples.extend(read.into_iter().filter(|s| s.imu_quaternion.len() == 4 && s.inductance_h.len() == 4));
        }
    }
    crate::plot::draw_calibration(&a.out, &doc, &calibration, order, &samples)?;
    println!("wrote {} ({} verification samples)", a.out.display(), samples.len());
    Ok(())
}

/// Upload (this joint's document) or import (one from elsewhere), then activate if asked.
async fn store(cal: &mut CalClient, a: FileArgs, import: bool) -> Result<(), ClientError> {
    let document_json = read(&a.file)?;
    let joint = a.joint.clone();
    let info = if import {
        cal.import_calibration(pb::ImportCalibrationRequest { joint: joint.to_string(), document_json }).await?.into_inner().info
    } else {
        cal.upload_calibration(pb::UploadCalibrationRequest { joint: joint.to_string(), document_json }).await?.into_inner().info
    }
    .unwrap_or_default();
    println!("{} as version {} (hash {})", if import { "imported" } else { "stored" }, info.version, info.content_hash);
    if a.activation.activate {
        cal.activate_calibration(pb::ActivateCalibrationRequest {
            joint: a.joint.to_string(),
            version: info.version,
            force: a.activation.force,
        })
        .await?;
        println!("version {} active", info.version);
    }
    Ok(())
}

fn ts(us: i64) -> prost_types::Timestamp {
    prost_types::Timestamp { seconds: us.div_euclid(1_000_000), nanos: (us.rem_euclid(1_000_000) * 1000) as i32 }
}

async fn capture(cal: &mut CalClient, a: CaptureArgs) -> Result<(), ClientError> {
    let req = pb::CaptureCalibrationRequest {
        joint: a.joint.to_string(),
        duration: Some(proto_duration(a.duration_s)),
        verify_duration: a.verify_s.map(proto_duration),
        payloads_kg: a.payloads_kg,
        hold: a.hold_s.map(proto_duration),
        // 0 asks the server for its default (90 kPa).
        dp_max_pa: a.dp_max_pa.or(a.dp_max_kpa.map(|k| k * 1e3)).unwrap_or(0.0),
        seed: a.seed,
        activate: a.activation.activate,
        force: a.activation.force,
    };
    let mut s = cal.capture_calibration(req).await?.into_inner();
    let bar = (!a.json).then(|| {
        let b = indicatif::ProgressBar::new(1000);
        if let Ok(style) = indicatif::ProgressStyle::with_template("{spinner} [{elapsed_precise}] {bar:40} {percent:>3}% {msg}") {
            b.set_style(style);
        }
        b
    });
    while let Some(m) = s.message().await? {
        match m.event {
            Some(pb::capture_calibration_response::Event::Progress(p)) => {
                if let Some(b) = &bar {
                    b.set_position((p.fraction * 1000.0) as u64);
                    let payload = if p.payload_kg.is_finite() { format!(" at {} kg", p.payload_kg) } else { String::new() };
                    b.set_message(format!(
                        "{}{payload}: ΔP₂ {:+.0} kPa ΔP₃ {:+.0} kPa, {} samples",
                        p.phase,
                        p.dp2_pa / 1e3,
                        p.dp3_pa / 1e3,
                        p.samples
                    ));
                }
            }
            Some(pb::capture_calibration_response::Event::Result(r)) => {
                let (i, rep) = (r.info.unwrap_or_default(), r.report.unwrap_or_default());
                if let Some(b) = &bar {
                    b.finish_with_message("done");
                }
                if a.json {
                    println!("{}", json!({"run_id": r.run_id, "info": info_json(&i), "report": report_json(&rep)}));
                } else {
                    println!("captured in run {}; stored as version {}{}", r.run_id, i.version, if i.active { ", active" } else { "" });
                    print_report(&rep);
                }
                return Ok(());
            }
            None => {}
        }
    }
    Err(ClientError::Other { code: tonic::Code::Internal, message: "the capture stream ended without a result".into() })
}

/// The calibration client type.
pub type CalClient = bellows_proto::v1::calibration_service_client::CalibrationServiceClient<
    tonic::service::interceptor::InterceptedService<tonic::transport::Channel, bellows_client::TokenInterceptor>,
>;
