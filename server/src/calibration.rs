//! Calibrations on the server: storing documents, checking them against the
//! joint, activating them in the running pipeline, and fitting new ones from
//! recorded samples. The maths is the model's ([`bellows_model::experiment::calibrate`]).

use std::sync::Arc;

use bellows_model::ModelError;
use bellows_model::document::{CalibrationDocument, Comparison, Provenance, Statistics};
use bellows_model::estimator::JointCalibration;
use bellows_model::experiment::calibrate::{CalibrationSample, fit_and_verify};
use bellows_proto::v1 as pb;
use sha2::Digest;
use tracing::{info, warn};

use crate::error::ServerError;
use crate::joint::{ActiveCalibration, JointRuntime};
use crate::store::record::SampleRecord;
use crate::store::{Store, StoredCalibration};

/// SHA-256 of a document's content, hex.
pub fn content_hash(doc: &CalibrationDocument) -> String {
    sha2::Sha256::digest(doc.canonical_content().as_bytes()).iter().map(|b| format!("{b:02x}")).collect()
}

/// Parses and validates a document from a client; INVALID_ARGUMENT names the fault.
pub fn parse_document(json: &str) -> Result<(CalibrationDocument, JointCalibration, [usize; 4]), ServerError> {
    // The path of the offending field, not just a line and column.
    let de = &mut serde_json::Deserializer::from_str(json);
    let doc: CalibrationDocument = serde_path_to_error::deserialize(de).map_err(|e| {
        let path = e.path().to_string();
        ServerError::InvalidArgument(format!("calibration document: {path}: {}", e.into_inner()))
    })?;
    let (cal, order) = doc.validate().map_err(|e| ServerError::InvalidArgument(format!("calibration document: {e}")))?;
    Ok((doc, cal, order))
}

/// Why a calibration cannot be used on `j`, if it cannot: the tank
/// capacitances and geometry it was fitted with must be the joint's.
pub fn incompatibility(doc: &CalibrationDocument, j: &JointRuntime) -> Option<String> {
    for (i, (a, b)) in doc.tank_capacitance_f.iter().zip(&j.config().tank_capacitance_f).enumerate() {
        if (a - b).abs() > 1e-9 * b.abs() {
            return Some(format!(
                "tank_capacitance_f[{i}]: the calibration was fitted with {a:e} F, joint {} has {b:e} F",
                j.config().name
            ));
        }
    }
    let (a, b) = (serde_json::to_value(&doc.geometry).ok()?, serde_json::to_value(&j.config().geometry).ok()?);
    first_difference("geometry", &a, &b)
        .map(|(path, x, y)| format!("{path}: the calibration was fitted with {x}, joint {} has {y}", j.config().name))
}

fn first_difference(path: &str, a: &serde_json::Value, b: &serde_json::Value) -> Option<(String, String, String)> {
    match (a, b) {
        (serde_json::Value::Object(x), serde_json::Value::Object(y)) => {
            x.iter().find_map(|(k, v)| first_difference(&format!("{path}.{k}"), v, y.get(k).unwrap_or(&serde_json::Value::Null)))
        }
        _ if a != b => Some((path.to_string(), a.to_string(), b.to_string())),
        _ => None,
    }
}

/// Whether `cal`, wired as `order`, could drive `j` sensibly: its input
/// ranges inside what the joint's LDC1614 configuration and tanks can
/// produce, and its output inside the joint's range over the whole input box
/// (`bellows_model::plausibility`). The error names the field and the bound.
pub fn plausibility(cal: &JointCalibration, order: [usize; 4], j: &JointRuntime) -> Result<(), ServerError> {
    let ldc = j.link().ldc_config();
    let bounds = order.map(|ch| {
        let c = j.config().tank_capacitance_f[ch.min(3)];
        bellows_model::plausibility::InductanceBounds::from_frequencies(ldc.min_sensor_hz, ldc.max_sensor_hz, c)
    });
    bellows_model::plausibility::check_calibration(cal, &bounds)
        .map_err(|e| ServerError::InvalidArgument(format!("calibration is not plausible for joint {}: {e}", j.config().name)))
}

/// How a stored document's holdout figure is known.
#[derive(Debug, Clone, Copy)]
pub enum Verification {
    /// This server computed it (a fit or a capture): the figure, degrees.
    Computed(f64),
    /// An uploaded or imported document: re-estimate the holdout runs it
    /// names that this server holds; without any, it stays unverified.
    FromHoldoutRuns,
}

/// Stores `doc` as the next version of `j` by `author`, unless it is
/// malformed or physically absurd for the joint (upload, import and fit all
/// come through here), with the holdout figure `verification` says.
pub async fn store_document(
    store: &Store,
    j: &JointRuntime,
    mut doc: CalibrationDocument,
    author: &str,
    verification: Verification,
) -> Result<StoredCalibration, ServerError> {
    let (cal, order) = doc.validate().map_err(|e| ServerError::InvalidArgument(format!("calibration document: {e}")))?;
    plausibility(&cal, order, j)?;
    let p = &doc.provenance;
    crate::limits::bytes("provenance.notes", &p.notes, crate::limits::NOTES_MAX_BYTES)?;
    crate::limits::chars("provenance.method", &p.method, crate::limits::LABEL_MAX_CHARS)?;
    crate::limits::chars("provenance.author", &p.author, crate::limits::LABEL_MAX_CHARS)?;
    for (field, ids) in [("provenance.source_runs", &p.source_runs), ("provenance.holdout_runs", &p.holdout_runs)] {
        if ids.len() > crate::limits::PROVENANCE_RUNS_MAX {
            return Err(ServerError::InvalidArgument(format!(
                "{field} names {} runs; the limit is {} (PROVENANCE_RUNS_MAX)",
                ids.len(),
                crate::limits::PROVENANCE_RUNS_MAX
            )));
        }
    }
    doc.joint = j.config().name.clone();
    if doc.provenance.author.is_empty() {
        doc.provenance.author = author.to_string();
    }
    let hash = content_hash(&doc);
    // The same content again is the same calibration: one version, however
    // often it is uploaded (934 copies were once stored in 1.3 s).
    if let Some(existing) = store.calibration_by_hash(&j.config().name, &hash).await? {
        info!(joint = %j.config().name, version = existing.version, by = author, "identical calibration uploaded again; keeping the stored version");
        return Ok(existing);
    }
    let method = doc.provenance.method.clone();
    let stored = store
        .insert_calibration(&j.config().name, author, &method, &hash, |version, created| {
            let mut d = doc.clone();
            d.version = version;
            d.created_at_us = created;
            d.content_hash = hash.clone();
            serde_json::to_string_pretty(&d).unwrap_or_default()
        })
        .await?;
    let verified = match verification {
        Verification::Computed(rmse) => Some(rmse),
        Verification::FromHoldoutRuns => verify_on_holdout_runs(store, j, &doc, (&cal, order), &stored.referenced_runs).await?,
    };
    let mut stored = stored;
    if let Some(rmse) = verified.filter(|r| r.is_finite()) {
        store.set_verified_holdout(&j.config().name, stored.version, rmse).await?;
        stored.verified_holdout_rmse_deg = Some(rmse);
    }
    info!(joint = %j.config().name, version = stored.version, hash = %stored.content_hash, by = author, verified_rmse_deg = ?stored.verified_holdout_rmse_deg, "calibration stored");
    Ok(stored)
}

/// The orientation RMSE (degrees) of `cal` against the IMU over the holdout
/// runs `doc` names that are this joint's runs here (`held`), within its
/// holdout time ranges if it gives any; `None` if there are none to check.
/// A whole-run read: it runs inside the caller's heavy job.
async fn verify_on_holdout_runs(
    store: &Store,
    j: &JointRuntime,
    doc: &CalibrationDocument,
    (cal, order): (&JointCalibration, [usize; 4]),
    held: &[i64],
) -> Result<Option<f64>, ServerError> {
    let held: std::collections::BTreeSet<i64> = held.iter().copied().collect();
    let runs: Vec<i64> = doc.provenance.holdout_runs.iter().copied().filter(|r| held.contains(r)).collect();
    if runs.is_empty() {
        return Ok(None);
    }
    let ranges: Vec<(i64, i64)> = if doc.provenance.holdout_time_ranges_us.is_empty() {
        vec![(i64::MIN, i64::MAX)]
    } else {
        doc.provenance.holdout_time_ranges_us.iter().map(|r| (r[0], r[1])).collect()
    };
    let h = j.config().geometry.cable_length_m;
    let z = nalgebra::Vector3::z();
    let (mut sum, mut n) = (0.0, 0usize);
    for run in runs {
        for &(a, b) in &ranges {
            for s in run_samples(store, run, a, b).await? {
                let l = order.map(|c| s.inductance_h[c.min(3)]);
                let Ok(e) = cal.estimate(l, h) else { continue };
                let err = bellows_model::estimator::orientation_error_rad(&e.pose, &(s.imu * z));
                sum += err * err;
                n += 1;
            }
        }
    }
    Ok((n >= 10).then(|| (sum / n as f64).sqrt().to_degrees()))
}

/// Makes `version` (0: the model default) the one `j`'s pipeline uses. The
/// swap is one `watch` send: the pipeline picks it up at its next sample, and
/// no stream is touched.
/// Activates `version` on `j`. A calibration whose holdout RMSE is above the
/// joint's limit (`max_holdout_rmse_deg`, 5° by default) needs `force`: its
/// fit may be sound and still describe another joint, or a joint that moved.
pub async fn activate(store: &Store, j: &JointRuntime, version: u32, by: &str, force: bool) -> Result<ActiveCalibration, ServerError> {
    let active = if version == 0 {
        j.model_default().clone()
    } else {
        let stored = store.get_calibration(&j.config().name, version).await?;
        let (doc, cal, order) = parse_document(&stored.document).map_err(|e| {
            ServerError::FailedPrecondition(format!("stored calibration {version} of {} no longer validates: {e}", j.config().name))
        })?;
        if let Some(why) = incompatibility(&doc, j) {
            return Err(ServerError::FailedPrecondition(format!("calibration {version} does not fit this joint: {why}")));
        }
        // Stored before these checks existed, or under another LDC1614 configuration.
        plausibility(&cal, order, j).map_err(|e| ServerError::FailedPrecondition(format!("calibration {version}: {e}")))?;
        let limit = j.config().max_holdout_rmse_deg;
        match stored.verified_holdout_rmse_deg {
            Some(rmse) if rmse > limit => {
                if !force {
                    return Err(ServerError::FailedPrecondition(format!(
                        "calibration {version} of {} verified at {rmse:.2}° RMSE on its holdout data, above this joint's limit of \
                         {limit}° (max_holdout_rmse_deg); activate it with force (`bellows calib activate {version} --force`) if you mean to",
                        j.config().name
                    )));
                }
                warn!(joint = %j.config().name, version, rmse_deg = rmse, limit_deg = limit, by, "calibration above the holdout RMSE limit activated by force");
            }
            Some(_) => {}
            None => {
                // An uploaded document's own figure is a claim: a document
                // shifted by 1.5 rad that claimed 0.4° once went through.
                if !force {
                    let claim = doc.statistics.holdout_orientation_rmse_deg.map_or("none".to_string(), |r| format!("{r:.2}°"));
                    return Err(ServerError::FailedPrecondition(format!(
                        "calibration {version} of {} is unverified: its holdout figure ({claim}) is the document's own claim, and this \
                         server holds none of the holdout runs it names to check it on; activate it with force \
                         (`bellows calib activate {version} --force`) if you trust it",
                        j.config().name
                    )));
                }
                warn!(joint = %j.config().name, version, by, "unverified calibration activated by force");
            }
        }
        ActiveCalibration { version, model_default: false, calibration: Arc::new(cal), channel_order: order }
    };
    j.set_calibration(active.clone());
    store.record_activation(&j.config().name, version, by).await?;
    let run = j.recording();
    if let Some(run) = run {
        store.add_run_calibration(run, active.version).await?;
    }
    j.record_event("calibration_activated", &format!("version {} by {by}", active.version)).await;
    info!(joint = %j.config().name, version = %active.version, by, "calibration activated");
    Ok(active)
}

/// At start: the joint's last active calibration, if it still fits the joint.
pub async fn restore(store: &Store, j: &JointRuntime) {
    let Ok(history) = store.activations(&j.config().name).await else { return };
    let Some(&(version, _, _)) = history.first() else { return };
    if version == 0 {
        return;
    }
    match store.get_calibration(&j.config().name, version).await.map_err(ServerError::from).and_then(|s| parse_document(&s.document)) {
        Ok((doc, cal, order)) => match incompatibility(&doc, j).or_else(|| plausibility(&cal, order, j).err().map(|e| e.to_string())) {
            None => {
                j.set_calibration(ActiveCalibration { version, model_default: false, calibration: Arc::new(cal), channel_order: order });
                info!(joint = %j.config().name, version, "calibration restored");
            }
            Some(why) => {
                warn!(joint = %j.config().name, version, %why, "the last active calibration no longer fits; using the model default")
            }
        },
        Err(e) => {
            warn!(joint = %j.config().name, version, error = %e, "the last active calibration cannot be read; using the model default")
        }
    }
}

/// The calibration samples of a run: every sample with four inductances and
/// an IMU reading, acquired in [from_us, to_us), in the estimator's circuit order.
pub async fn run_samples(store: &Store, run_id: i64, from_us: i64, to_us: i64) -> Result<Vec<CalibrationSample>, ServerError> {
    let mut out = Vec::new();
    let mut after = i64::MIN;
    while let Some(records) = store.read_records(run_id, from_us, to_us, &mut after, 32).await? {
        out.extend(records.iter().filter(|r| r.acquired_us >= from_us && r.acquired_us < to_us).filter_map(sample));
    }
    Ok(out)
}

fn sample(r: &SampleRecord) -> Option<CalibrationSample> {
    if !r.inductance_h.iter().all(|v| v.is_finite()) {
        return None;
    }
    Some(CalibrationSample { inductance_h: r.inductance_h, imu: r.imu_rotation()?, truth: None })
}

/// Fits the paper's calibration (two-variable, degree 4) on `train`, checks
/// it and the alternatives of Table III on `holdout`, and writes the document.
pub fn fit_document(
    j: &JointRuntime,
    train: &[CalibrationSample],
    holdout: &[CalibrationSample],
    provenance: Provenance,
) -> Result<(CalibrationDocument, pb::FitReport), ServerError> {
    const MIN_SAMPLES: usize = 100;
    if train.len() < MIN_SAMPLES || holdout.len() < 10 {
        return Err(ServerError::FailedPrecondition(format!(
            "a fit needs at least {MIN_SAMPLES} samples with four inductances and an IMU reading, and 10 to verify on; got {} and {}",
            train.len(),
            holdout.len()
        )));
    }
    let r = fit_and_verify(train, holdout, j.config().geometry.cable_length_m).map_err(|e| match e {
        ModelError::Fit { polynomials, source } => ServerError::FailedPrecondition(format!("the fit failed ({polynomials}): {source}")),
        other => ServerError::from(other),
    })?;
    let comparison =
        Comparison { two_variable: r.two_variable_deg, two_variable_degree3: r.two_variable_degree3_deg, one_variable: r.one_variable_deg };
    let fit_stats = r.fit_stats;
    let statistics = Statistics {
        fit: Some(fit_stats),
        holdout: Some(r.holdout_stats),
        holdout_orientation_rmse_deg: Some(comparison.two_variable),
        comparison: Some(comparison),
    };
    let doc = CalibrationDocument::new(&r.calibration, &j.config().geometry, j.config().tank_capacitance_f, provenance, statistics);
    let s = [fit_stats.distal_u, fit_stats.distal_v, fit_stats.proximal_u, fit_stats.proximal_v];
    let report = pb::FitReport {
        fit_samples: train.len() as u64,
        holdout_samples: holdout.len() as u64,
        two_variable_rmse_deg: comparison.two_variable,
        two_variable_degree3_rmse_deg: comparison.two_variable_degree3,
        one_variable_rmse_deg: comparison.one_variable,
        fit_rmse_rad: s.iter().map(|x| x.rmse).collect(),
        fit_r2: s.iter().map(|x| x.r2).collect(),
    };
    Ok((doc, report))
}
