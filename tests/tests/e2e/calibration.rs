//! CalibrationService end to end: validation, versions, activation without
//! a gap, export and import, capture and fit against the mock, and
//! re-estimating a run under another calibration.

use super::*;
use bellows_model::document::{CalibrationDocument, Provenance, Statistics};
use bellows_model::estimator::JointCalibration;
use bellows_model::geometry::JointGeometry;

/// Breaks one field of a document.
type Breaker = fn(&mut CalibrationDocument);

fn model_document() -> CalibrationDocument {
    let g = JointGeometry::default();
    let (cal, _) = JointCalibration::from_model(&g).expect("model");
    CalibrationDocument::new(
        &cal,
        &g,
        [104e-12; 4],
        Provenance { method: "test: model grid".into(), ..Default::default() },
        Statistics::default(),
    )
}

async fn upload(c: &Client, doc: &CalibrationDocument) -> Result<pb::CalibrationInfo, ClientError> {
    let json = serde_json::to_string(doc).expect("serialises");
    let r = c.calibrations().upload_calibration(pb::UploadCalibrationRequest { joint: "joint0".into(), document_json: json }).await?;
    Ok(r.into_inner().info.expect("info"))
}

async fn activate(c: &Client, version: u32) -> Result<(), ClientError> {
    c.calibrations().activate_calibration(pb::ActivateCalibrationRequest { joint: "joint0".into(), version, force: false }).await?;
    Ok(())
}

/// Activates an uploaded document whose holdout claim the server cannot check.
async fn activate_unverified(c: &Client, version: u32) -> Result<(), ClientError> {
    c.calibrations().activate_calibration(pb::ActivateCalibrationRequest { joint: "joint0".into(), version, force: true }).await?;
    Ok(())
}

/// A calibration that verified badly needs force to drive the joint, an
/// identical upload is the stored version again, and oversized free text is refused.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_poorly_verified_calibration_needs_force_and_duplicates_are_one_version() {
    let (server, c) = serving(Config::default_mock()).await;
    let mut doc = model_document();
    doc.statistics.holdout_orientation_rmse_deg = Some(7.5);
    let v = upload(&c, &doc).await.expect("stores").version;
    let e = activate(&c, v).await.unwrap_err();
    assert!(
        matches!(&e, ClientError::Other { code: Code::FailedPrecondition, message } if message.contains("unverified") && message.contains("(7.50°)") && message.contains("--force")),
        "{e}"
    );
    assert_eq!(
        c.calibrations()
            .list_calibrations(pb::ListCalibrationsRequest { joint: "joint0".into() })
            .await
            .expect("lists")
            .into_inner()
            .active_version,
        0
    );
    c.calibrations()
        .activate_calibration(pb::ActivateCalibrationRequest { joint: "joint0".into(), version: v, force: true })
        .await
        .expect("force activates");
    // The same document again, a hundred times: one version.
    for _ in 0..100 {
        assert_eq!(upload(&c, &doc).await.expect("accepted").version, v);
    }
    let all = c.calibrations().list_calibrations(pb::ListCalibrationsRequest { joint: "joint0".into() }).await.expect("lists").into_inner();
    assert_eq!(all.calibrations.len(), 1);
    // Free text is bounded, and a long joint name is not echoed whole.
    doc.provenance.notes = "x".repeat(16 * 1024 + 1);
    let e = upload(&c, &doc).await.unwrap_err();
    assert!(matches!(&e, ClientError::InvalidArgument(m) if m.contains("provenance.notes")), "{e}");
    let mut runs = c.runs();
    let e = runs.start_run(pb::StartRunRequest { joint: "joint0".into(), label: "l".repeat(257), ..Default::default() }).await.unwrap_err();
    assert!(e.code() == Code::InvalidArgument && e.message().contains("the run label is 257 characters"), "{e}");
    let e = runs.start_run(pb::StartRunRequest { joint: "j".repeat(100_000), label: "x".into(), ..Default::default() }).await.unwrap_err();
    assert!(e.code() == Code::NotFound && e.message().len() < 200, "{} bytes echoed", e.message().len());
    server.stop().await.expect("clean stop");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
#[allow(clippy::too_many_lines, reason = "one end-to-end story, read top to bottom")]
async fn upload_validation_versions_rollback_export_and_import() {
    let (server, mut c) = serving(Config::default_mock()).await;
    // Every fault class is refused with its reason, and nothing is stored.
    let cases: Vec<(Breaker, &str)> = vec![
        // JSON has no NaN: it travels as null, and the path says where.
        (|d| d.distal.u.coefficients[2] = f64::NAN, "distal.u.coefficients[2]: invalid type: null"),
        (|d| d.proximal.v.coefficients.truncate(9), "proximal.v.coefficients has 9 values for 15 terms"),
        (|d| d.distal.v.degree = 3, "distal.v.terms has 15 terms; a degree-3"),
        (|d| d.channel_map.insert("L9z".into(), 2).map_or((), |_| ()), "not a circuit"),
        (|d| d.geometry.bellows_offset_m = 0.0, "geometry"),
        (|d| d.proximal.u.input_ranges_h[0] = bellows_model::document::RangeDocument { min: 3e-5, max: 1e-5 }, "input_ranges_h[0]"),
        // Physically absurd, though well formed (the hardening review's attack).
        (|d| d.distal.u.coefficients[2] = 1e308, "distal.u.coefficients[2]: 1e308 rad exceeds"),
        (|d| d.proximal.v.coefficients[0] = 25.0, "proximal: over its input range the calibration reaches a bend of"),
        (
            |d| {
                for r in &mut d.distal.v.input_ranges_h {
                    *r = bellows_model::document::RangeDocument { min: 1e-300, max: 2e-300 };
                }
            },
            "distal.v.input_ranges_h[0]: 1.000000e-300 to 2.000000e-300 H lies outside",
        ),
        (
            |d| {
                let r = &mut d.proximal.u.input_ranges_h[1];
                r.max = r.min * (1.0 + 1e-7);
            },
            "proximal.u.input_ranges_h[1]: width",
        ),
    ];
    for (break_it, words) in cases {
        let mut d = model_document();
        break_it(&mut d);
        let e = upload(&c, &d).await.unwrap_err();
        assert!(matches!(&e, ClientError::InvalidArgument(m) if m.contains(words)), "{words}: {e}");
    }
    let e = c
        .calibrations()
        .upload_calibration(pb::UploadCalibrationRequest { joint: "joint0".into(), document_json: "{not json".into() })
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument);
    let list = c.calibrations().list_calibrations(pb::ListCalibrationsRequest { joint: "joint0".into() }).await.expect("list").into_inner();
    assert!(list.calibrations.is_empty() && list.active_version == 0, "{list:?}");
    // Two versions, then activate, roll back.
    let v1 = upload(&c, &model_document()).await.expect("valid");
    let mut d2 = model_document();
    d2.distal.v.coefficients[0] += 0.01;
    let v2 = upload(&c, &d2).await.expect("valid");
    assert_eq!((v1.version, v2.version), (1, 2));
    assert_ne!(v1.content_hash, v2.content_hash);
    assert_eq!(v1.inductance_min_h.len(), 4);
    activate_unverified(&c, 1).await.expect("activates");
    activate_unverified(&c, 2).await.expect("activates");
    assert_eq!(c.get_joint("joint0").await.expect("joint").active_calibration, 2);
    let r = c.calibrations().rollback_calibration(pb::RollbackCalibrationRequest { joint: "joint0".into() }).await.expect("rolls back");
    assert_eq!(r.into_inner().active_version, 1);
    assert_eq!(c.get_joint("joint0").await.expect("joint").active_calibration, 1);
    // A calibration fitted with other capacitors does not fit this joint.
    let mut other = model_document();
    other.tank_capacitance_f[2] = 110e-12;
    let v3 = upload(&c, &other).await.expect("stores");
    let e = activate(&c, v3.version).await.unwrap_err();
    assert!(
        matches!(&e, ClientError::Other { code: Code::FailedPrecondition, message } if message.contains("tank_capacitance_f[2]")),
        "{e}"
    );
    assert!(matches!(activate(&c, 99).await.unwrap_err(), ClientError::NotFound(_)));
    // Export → import: the same polynomials under a new version, its origin noted.
    let exported = c
        .calibrations()
        .export_calibration(pb::ExportCalibrationRequest { joint: "joint0".into(), version: 2 })
        .await
        .expect("export")
        .into_inner();
    let imported = c
        .calibrations()
        .import_calibration(pb::ImportCalibrationRequest { joint: "joint0".into(), document_json: exported.document_json.clone() })
        .await
        .expect("import")
        .into_inner()
        .info
        .expect("info");
    assert_eq!(imported.version, 4);
    let back =
        c.calibrations().get_calibration(pb::GetCalibrationRequest { joint: "joint0".into(), version: 4 }).await.expect("get").into_inner();
    let a: CalibrationDocument = serde_json::from_str(&exported.document_json).expect("doc");
    let b: CalibrationDocument = serde_json::from_str(&back.document_json).expect("doc");
    assert_eq!((a.distal, a.proximal, a.version), (b.distal, b.proximal, 2));
    assert!(b.provenance.notes.contains("imported from joint \"joint0\" version 2"), "{:?}", b.provenance);
    server.stop().await.expect("clean stop");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn activation_swaps_the_calibration_under_a_live_stream_without_a_gap() {
    let (server, mut c) = serving(Config::default_mock()).await;
    let v = upload(&c, &model_document()).await.expect("valid").version;
    let run_id = c
        .runs()
        .start_run(pb::StartRunRequest { joint: "joint0".into(), label: "swap".into(), notes: String::new() })
        .await
        .expect("run")
        .into_inner()
        .run
        .expect("run")
        .run_id;
    let mut s = c.stream_pose("joint0", StreamOptions::default(), None).await.expect("stream");
    let before = collect(&mut s, 50).await;
    activate_unverified(&c, v).await.expect("activates");
    let after = collect(&mut s, 300).await;
    let all: Vec<&StreamItem> = before.iter().chain(&after).collect();
    let mut last = None;
    let mut versions = Vec::new();
    for item in all {
        let StreamItem::Pose(p) = item else { panic!("a gap during activation: {item:?}") };
        assert_eq!(p.missed, 0);
        if let Some(l) = last {
            assert_eq!(p.sequence, l + 1, "sequence jumped");
        }
        last = Some(p.sequence);
        if versions.last() != Some(&p.calibration) {
            versions.push(p.calibration);
        }
    }
    assert_eq!(versions, vec![0, v]);
    // The running run knows both versions and when the swap happened.
    let run = c.runs().stop_run(pb::StopRunRequest { run_id }).await.expect("stops").into_inner().run.expect("run");
    assert_eq!(run.calibrations, vec![0, v]);
    let got = c.runs().get_run(pb::GetRunRequest { run_id }).await.expect("get").into_inner();
    assert!(got.events.iter().any(|e| e.kind == "calibration_activated" && e.detail.contains(&format!("version {v}"))), "{:?}", got.events);
    server.stop().await.expect("clean stop");
}

/// On the mock clock: the capture's 14 s of holds take as long as the
/// server's work on them.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn capture_fit_activate_and_reestimate_against_the_mock() {
    let vt = bellows_e2e::virtual_time::VirtualTime::new();
    let (server, mut c) = vt.serving(Config::default_mock()).await;
    let dur = |s: f64| Some(prost_types::Duration { seconds: s.trunc() as i64, nanos: (s.fract() * 1e9) as i32 });
    let req = pb::CaptureCalibrationRequest {
        joint: "joint0".into(),
        duration: dur(10.0),
        verify_duration: dur(4.0),
        hold: dur(0.5),
        seed: 7,
        activate: true,
        ..Default::default()
    };
    let mut s =
        vt.while_running(Duration::from_secs(5), c.calibrations().capture_calibration(req.clone())).await.expect("starts").into_inner();
    // While it runs the joint is leased to the capture.
    let holder = c.get_joint("joint0").await.expect("joint").control_holder;
    assert!(holder.starts_with("calibration capture by"), "{holder}");
    let err = c.calibrations().capture_calibration(req).await.expect_err("a second capture must be refused");
    assert_eq!(err.code(), Code::FailedPrecondition, "{err}");
    let (progress, result) = vt
        .while_running(Duration::from_secs(60), async {
            let (mut progress, mut result) = (0, None);
            while let Some(m) = s.message().await.expect("ok") {
                match m.event {
                    Some(pb::capture_calibration_response::Event::Progress(p)) => {
                        assert!((0.0..=1.0).contains(&p.fraction));
                        progress += 1;
                    }
                    Some(pb::capture_calibration_response::Event::Result(r)) => result = Some(r),
                    None => {}
                }
            }
            (progress, result)
        })
        .await;
    let r = result.expect("a result");
    assert!(progress > 10, "{progress} progress messages");
    let report = r.report.expect("report");
    let info = r.info.expect("info");
    assert!(info.active && report.fit_samples > 1000 && report.holdout_samples > 300, "{report:?}");
    // The as-built errors the model default cannot know (~8° of bias) are
    // calibrated away; what remains of a 14 s capture is mostly motion between
    // 100 Hz IMU readings.
    assert!(report.two_variable_rmse_deg < 5.0, "{report:?}");
    let j = c.get_joint("joint0").await.expect("joint");
    assert_eq!(j.active_calibration, info.version);
    assert_eq!(j.control_holder, "");
    // The capture run was recorded under the model default; re-estimated under
    // the new calibration it agrees far better with the IMU.
    let re = c
        .runs()
        .re_estimate(pb::ReEstimateRequest { run_id: r.run_id, calibration_version: info.version })
        .await
        .expect("re-estimates")
        .into_inner();
    assert!(re.samples > 1000 && re.imu_samples > 1000, "{re:?}");
    assert_eq!(re.recorded_calibrations, vec![0]);
    let (recorded, new) = (re.recorded_rms_imu_error_deg.expect("imu"), re.reestimated_rms_imu_error_deg.expect("imu"));
    assert!(new < recorded - 2.0, "recorded under the model default {recorded}°, re-estimated {new}°");
    assert!(re.rms_difference_deg > 2.0, "{re:?}");
    // Fit from the same run: a new version with its own statistics.
    let fit = c
        .calibrations()
        .fit_calibration(pb::FitCalibrationRequest { joint: "joint0".into(), run_ids: vec![r.run_id], ..Default::default() })
        .await
        .expect("fits")
        .into_inner();
    assert_eq!(fit.info.expect("info").version, info.version + 1);
    assert!(fit.report.expect("report").two_variable_rmse_deg.is_finite());
    // A holdout that is also a training run verifies nothing.
    let e = c
        .calibrations()
        .fit_calibration(pb::FitCalibrationRequest {
            joint: "joint0".into(),
            run_ids: vec![r.run_id],
            holdout_run_ids: vec![r.run_id],
            ..Default::default()
        })
        .await
        .unwrap_err();
    assert!(e.code() == Code::InvalidArgument && e.message().contains("both a training run and a holdout"), "{e}");
    let e = c.runs().re_estimate(pb::ReEstimateRequest { run_id: r.run_id, calibration_version: 77 }).await.unwrap_err();
    assert_eq!(e.code(), Code::NotFound);
    server.stop().await.expect("clean stop");
}

/// A provenance names at most 10 000 runs of each kind, and the ids that are
/// not runs of this joint here come back as `foreign_runs`.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn provenance_run_lists_are_bounded_and_foreign_ids_named() {
    let (server, c) = serving(Config::default_mock()).await;
    let mut doc = model_document();
    doc.provenance.source_runs = (1..=10_001).collect();
    let e = upload(&c, &doc).await.unwrap_err();
    assert!(
        matches!(&e, ClientError::InvalidArgument(m) if m.contains("provenance.source_runs names 10001 runs") && m.contains("10000")),
        "{e}"
    );
    let run =
        c.runs().start_run(pb::StartRunRequest { joint: "joint0".into(), label: "own".into(), ..Default::default() }).await.expect("a run");
    let own = run.into_inner().run.expect("run").run_id;
    c.runs().stop_run(pb::StopRunRequest { run_id: own }).await.expect("stops");
    doc.provenance.source_runs = vec![own, 200_000];
    doc.provenance.holdout_runs = vec![300_000];
    let info = upload(&c, &doc).await.expect("stores");
    assert_eq!(info.foreign_runs, vec![200_000, 300_000]);
    server.stop().await.expect("clean stop");
}

/// An uploaded document's own holdout figure is a claim. A document shifted
/// by 0.5 rad that claims 0.4° is unverified, so it needs force; naming a
/// holdout run this server holds, it is verified on that run, where its
/// real error shows, and refused above the limit. Before, the claim alone
/// let it through.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_uploaded_calibration_is_judged_on_what_the_server_can_check() {
    let (server, mut c) = serving(Config::default_mock()).await;
    let mut shifted = model_document();
    shifted.distal.v.coefficients[0] += 0.5;
    shifted.statistics.holdout_orientation_rmse_deg = Some(0.4);
    let v = upload(&c, &shifted).await.expect("stores");
    assert_eq!(v.verified_holdout_rmse_deg, None);
    let e = activate(&c, v.version).await.unwrap_err();
    assert!(
        matches!(&e, ClientError::Other { code: Code::FailedPrecondition, message } if message.contains("unverified") && message.contains("(0.40°)")),
        "{e}"
    );
    // A run with the IMU, held by this server, named as the holdout.
    let run = c
        .runs()
        .start_run(pb::StartRunRequest { joint: "joint0".into(), label: "holdout".into(), ..Default::default() })
        .await
        .expect("run");
    let run = run.into_inner().run.expect("run").run_id;
    let start = c.get_pose("joint0").await.expect("pose").sequence;
    eventually(20, || {
        let mut c = c.clone();
        async move { (c.get_pose("joint0").await.ok()?.sequence > start + 300).then_some(()) }
    })
    .await;
    c.runs().stop_run(pb::StopRunRequest { run_id: run }).await.expect("stops");
    shifted.provenance.holdout_runs = vec![run];
    let v = upload(&c, &shifted).await.expect("stores");
    let verified = v.verified_holdout_rmse_deg.expect("verified on the run");
    assert!(verified > 10.0, "a 0.5 rad shift verified at {verified}°");
    let e = activate(&c, v.version).await.unwrap_err();
    assert!(
        matches!(&e, ClientError::Other { code: Code::FailedPrecondition, message } if message.contains("verified at") && message.contains("limit of 5°")),
        "{e}"
    );
    server.stop().await.expect("clean stop");
}
