//! `bellows.v1.CalibrationService`.

use std::collections::BTreeMap;
use std::sync::Arc;
use std::time::Duration;

use bellows_model::document::Provenance;
use bellows_model::experiment::calibrate::{pressure_sequence, pressures_from_differences};
use bellows_proto::v1 as pb;
use bellows_proto::v1::calibration_service_server::CalibrationService;
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::{Request, Response, Status};
use tracing::{info, instrument, warn};

use crate::auth::caller_name as caller;
use crate::calibration::{Verification, activate, fit_document, parse_document, run_samples, store_document};
use crate::convert::calibration_info as info;
use crate::error::ServerError;
use crate::heavy::HeavyWork;
use crate::joint::JointRuntime;
use crate::recording::{start_recording, stop_recording};
use crate::store::writer::Writer;
use crate::store::{RunState, Store};

/// The calibration service.
#[derive(Clone)]
pub struct CalibrationApi {
    joints: Arc<BTreeMap<String, Arc<JointRuntime>>>,
    store: Store,
    writer: Writer,
    heavy: HeavyWork,
}

use crate::convert::bounded_duration as duration;

impl CalibrationApi {
    /// The service over `store`.
    pub fn new(joints: Arc<BTreeMap<String, Arc<JointRuntime>>>, store: Store, writer: Writer, heavy: HeavyWork) -> Self {
        CalibrationApi { joints, store, writer, heavy }
    }

    fn joint(&self, name: &str) -> Result<&Arc<JointRuntime>, ServerError> {
        super::find_joint(&self.joints, name)
    }

    async fn info_of(&self, j: &JointRuntime, version: u32) -> Result<pb::CalibrationInfo, ServerError> {
        let s = self.store.get_calibration(&j.config().name, version).await?;
        Ok(info(&s, j.calibration().version == version))
    }

    async fn upload(&self, joint: &str, json: &str, who: &str, import: bool) -> Result<pb::CalibrationInfo, ServerError> {
        let j = self.joint(joint)?;
        let (mut doc, _, _) = parse_document(json)?;
        if import {
            let note = format!(
                "imported from joint {:?} version {} (hash {})",
                crate::limits::clip(&doc.joint),
                doc.version,
                if doc.content_hash.is_empty() { "none".to_string() } else { crate::limits::clip(&doc.content_hash) }
            );
            doc.provenance.notes = if doc.provenance.notes.is_empty() { note } else { format!("{}; {note}", doc.provenance.notes) };
        } else if !doc.joint.is_empty() && doc.joint != j.config().name {
            return Err(ServerError::InvalidArgument(format!(
                "the document is for joint {:?}, not {:?}; use ImportCalibration to bring a calibration from another joint",
                crate::limits::clip(&doc.joint),
                j.config().name
            )));
        }
        // Verifying the document on the holdout runs it names reads them: a heavy job.
        let (store, job_joint, who) = (self.store.clone(), Arc::clone(j), who.to_string());
        let stored = self
            .heavy
            .run("calibration upload", async move { store_document(&store, &job_joint, doc, &who, Verification::FromHoldoutRuns).await })
            .await??;
        Ok(info(&stored, false))
    }
}

#[tonic::async_trait]
impl CalibrationService for CalibrationApi {
    async fn list_calibrations(&self, r: Request<pb::ListCalibrationsRequest>) -> Result<Response<pb::ListCalibrationsResponse>, Status> {
        let j = self.joint(&r.get_ref().joint)?;
        let active = j.calibration().version;
        let all = self.store.list_calibrations(&j.config().name).await.map_err(ServerError::from)?;
        Ok(Response::new(pb::ListCalibrationsResponse {
            calibrations: all.iter().map(|s| info(s, s.version == active)).collect(),
            active_version: active,
        }))
    }

    async fn get_calibration(&self, r: Request<pb::GetCalibrationRequest>) -> Result<Response<pb::GetCalibrationResponse>, Status> {
        let req = r.into_inner();
        let j = self.joint(&req.joint)?;
        let s = self.store.get_calibration(&j.config().name, req.version).await.map_err(ServerError::from)?;
        let active = j.calibration().version == s.version;
        Ok(Response::new(pb::GetCalibrationResponse { info: Some(info(&s, active)), document_json: s.document }))
    }

    #[instrument(skip_all, fields(joint = %r.get_ref().joint))]
    async fn upload_calibration(
        &self,
        r: Request<pb::UploadCalibrationRequest>,
    ) -> Result<Response<pb::UploadCalibrationResponse>, Status> {
        let who = caller(&r);
        let req = r.into_inner();
        let info = self.upload(&req.joint, &req.document_json, &who, false).await?;
        Ok(Response::new(pb::UploadCalibrationResponse { info: Some(info) }))
    }

    #[instrument(skip_all, fields(joint = %r.get_ref().joint, version = r.get_ref().version))]
    async fn activate_calibration(
        &self,
        r: Request<pb::ActivateCalibrationRequest>,
    ) -> Result<Response<pb::ActivateCalibrationResponse>, Status> {
        let who = caller(&r);
        let req = r.into_inner();
        let j = self.joint(&req.joint)?;
        activate(&self.store, j, req.version, &who, req.force).await?;
        let info = if req.version == 0 { None } else { Some(self.info_of(j, req.version).await?) };
        Ok(Response::new(pb::ActivateCalibrationResponse { info }))
    }

    #[instrument(skip_all, fields(joint = %r.get_ref().joint))]
    async fn rollback_calibration(
        &self,
        r: Request<pb::RollbackCalibrationRequest>,
    ) -> Result<Response<pb::RollbackCalibrationResponse>, Status> {
        let who = caller(&r);
        let j = self.joint(&r.get_ref().joint)?;
        let current = j.calibration().version;
        let history = self.store.activations(&j.config().name).await.map_err(ServerError::from)?;
        // The newest activation of another version; before any, the model default.
        let previous = match history.iter().map(|(v, _, _)| *v).find(|v| *v != current) {
            Some(v) => v,
            None if current != 0 => 0,
            None => {
                return Err(ServerError::FailedPrecondition(format!(
                    "joint {} has no earlier calibration to roll back to",
                    j.config().name
                ))
                .into());
            }
        };
        // A rollback returns to a version that was in force before, so the
        // holdout gate, which its activation then passed or was forced past,
        // is not asked again.
        activate(&self.store, j, previous, &who, true).await?;
        Ok(Response::new(pb::RollbackCalibrationResponse { active_version: previous }))
    }

    async fn export_calibration(
        &self,
        r: Request<pb::ExportCalibrationRequest>,
    ) -> Result<Response<pb::ExportCalibrationResponse>, Status> {
        let req = r.into_inner();
        let j = self.joint(&req.joint)?;
        let s = self.store.get_calibration(&j.config().name, req.version).await.map_err(ServerError::from)?;
        Ok(Response::new(pb::ExportCalibrationResponse { document_json: s.document }))
    }

    #[instrument(skip_all, fields(joint = %r.get_ref().joint))]
    async fn import_calibration(
        &self,
        r: Request<pb::ImportCalibrationRequest>,
    ) -> Result<Response<pb::ImportCalibrationResponse>, Status> {
        let who = caller(&r);
        let req = r.into_inner();
        let info = self.upload(&req.joint, &req.document_json, &who, true).await?;
        Ok(Response::new(pb::ImportCalibrationResponse { info: Some(info) }))
    }

    #[instrument(skip_all, fields(joint = %r.get_ref().joint))]
    async fn fit_calibration(&self, r: Request<pb::FitCalibrationRequest>) -> Result<Response<pb::FitCalibrationResponse>, Status> {
        let who = caller(&r);
        let req = r.into_inner();
        let j = self.joint(&req.joint)?;
        if req.run_ids.is_empty() {
            return Err(ServerError::InvalidArgument("name at least one run to fit on".into()).into());
        }
        let fraction = if req.holdout_fraction == 0.0 { 0.2 } else { req.holdout_fraction };
        if !(0.01..=0.9).contains(&fraction) {
            return Err(ServerError::InvalidArgument(format!("holdout_fraction {fraction} must be 0.01 to 0.9")).into());
        }
        for &id in &req.run_ids {
            let run = self.store.get_run(id).await.map_err(ServerError::from)?;
            if run.joint != j.config().name {
                return Err(ServerError::InvalidArgument(format!("run {id} is of joint {}, not {}", run.joint, j.config().name)).into());
            }
        }
        if let Some(id) = req.holdout_run_ids.iter().find(|id| req.run_ids.contains(id)) {
            return Err(ServerError::InvalidArgument(format!(
                "run {id} is both a training run and a holdout run: a holdout must be data the fit has not seen"
            ))
            .into());
        }
        for &id in &req.holdout_run_ids {
            self.store.get_run(id).await.map_err(ServerError::from)?;
        }
        // Reading the runs, the fit and its checks: a heavy job.
        let (store, job_joint) = (self.store.clone(), Arc::clone(j));
        let job = async move {
            let j = &job_joint;
            let mut train = Vec::new();
            for &id in &req.run_ids {
                train.extend(run_samples(&store, id, i64::MIN, i64::MAX).await?);
            }
            let holdout = if req.holdout_run_ids.is_empty() {
                let cut = ((train.len() as f64) * (1.0 - fraction)).round() as usize;
                train.split_off(cut.min(train.len()))
            } else {
                let mut h = Vec::new();
                for &id in &req.holdout_run_ids {
                    h.extend(run_samples(&store, id, i64::MIN, i64::MAX).await?);
                }
                h
            };
            let provenance = Provenance {
                method: "fit from runs: two-variable degree-4 least squares on the IMU read as one section".into(),
                author: who.clone(),
                source_runs: req.run_ids.clone(),
                holdout_runs: req.holdout_run_ids.clone(),
                holdout_time_ranges_us: vec![],
                notes: if req.holdout_run_ids.is_empty() {
                    format!("last {:.0} % of the samples held out", fraction * 100.0)
                } else {
                    String::new()
                },
            };
            let (doc, report) = fit_document(j, &train, &holdout, provenance)?;
            let stored = store_document(&store, j, doc, &who, Verification::Computed(report.two_variable_rmse_deg)).await?;
            if req.activate {
                activate(&store, j, stored.version, &who, req.force).await?;
            }
            Ok::<_, ServerError>(pb::FitCalibrationResponse { info: Some(info(&stored, req.activate)), report: Some(report) })
        };
        Ok(Response::new(self.heavy.run("FitCalibration", job).await??))
    }

    type CaptureCalibrationStream = ReceiverStream<Result<pb::CaptureCalibrationResponse, Status>>;

    #[instrument(skip_all, fields(joint = %r.get_ref().joint))]
    async fn capture_calibration(
        &self,
        r: Request<pb::CaptureCalibrationRequest>,
    ) -> Result<Response<Self::CaptureCalibrationStream>, Status> {
        let who = caller(&r);
        let req = r.into_inner();
        let j = Arc::clone(self.joint(&req.joint)?);
        let settings = j.control().settings();
        let length = duration(&req.duration, "duration", Duration::ZERO, (1.0, 3600.0))?;
        if length.is_zero() {
            return Err(ServerError::InvalidArgument("duration is required (1 s to 1 h)".into()).into());
        }
        let verify = duration(&req.verify_duration, "verify_duration", (length / 4).max(Duration::from_secs(1)), (1.0, 3600.0))?;
        let hold = duration(&req.hold, "hold", Duration::from_millis(1500), (0.05, 60.0))?;
        let dp_max = if req.dp_max_pa == 0.0 { 0.09e6 } else { req.dp_max_pa };
        let reach = settings.law.p_base_pa.min(settings.law.p_max_pa - settings.law.p_base_pa);
        if !(dp_max > 0.0 && dp_max <= reach) {
            return Err(ServerError::InvalidArgument(format!(
                "dp_max_pa {dp_max} must be positive and at most {reach} Pa (P_base and P_max allow no more)"
            ))
            .into());
        }
        if !req.payloads_kg.is_empty() && j.mock().is_none() {
            return Err(ServerError::FailedPrecondition(
                "only a simulated joint can change its own payload; capture once per payload and fit from the runs".into(),
            )
            .into());
        }
        if let Some(p) = req.payloads_kg.iter().find(|p| !(0.0..=50.0).contains(*p)) {
            return Err(ServerError::InvalidArgument(format!("payload {p} kg must be 0 to 50 kg")).into());
        }
        if !j.connected() {
            return Err(ServerError::Unavailable(format!("joint {}'s device is not connected", j.config().name)).into());
        }
        if j.feedback().is_none_or(|f| f.imu.is_none()) {
            return Err(ServerError::FailedPrecondition(format!(
                "joint {} has no IMU reading: the capture needs the IMU as ground truth",
                j.config().name
            ))
            .into());
        }
        let lease = j.control().acquire(&j.config().name, &format!("calibration capture by {who}"))?;
        let run_id =
            match start_recording(&self.store, &j, "calibration capture", &format!("{} s per payload", length.as_secs_f64()), &who).await {
                Ok(id) => id,
                Err(e) => {
                    j.control().release(lease.session);
                    return Err(e.into());
                }
            };
        let (tx, rx) = mpsc::channel(64);
        let task = Capture {
            j,
            heavy: self.heavy.clone(),
            store: self.store.clone(),
            writer: self.writer.clone(),
            who,
            run_id,
            session: lease.session,
            cancel: lease.cancel,
            length,
            verify,
            hold,
            dp_max,
            p_base: settings.law.p_base_pa,
            payloads: req.payloads_kg,
            seed: req.seed,
            activate: req.activate,
            force: req.force,
            tx,
        };
        tokio::spawn(task.run());
        Ok(Response::new(ReceiverStream::new(rx)))
    }
}

/// A capture in progress.
struct Capture {
    j: Arc<JointRuntime>,
    heavy: HeavyWork,
    store: Store,
    writer: Writer,
    who: String,
    run_id: i64,
    session: u64,
    cancel: tokio_util::sync::CancellationToken,
    length: Duration,
    verify: Duration,
    hold: Duration,
    dp_max: f64,
    p_base: f64,
    payloads: Vec<f64>,
    seed: u64,
    activate: bool,
    force: bool,
    tx: mpsc::Sender<Result<pb::CaptureCalibrationResponse, Status>>,
}

/// Time ranges (µs since 1970) of a capture's phases.
type Ranges = Vec<(i64, i64)>;

/// The settling pause after a payload change, before recording counts.
const SETTLE: Duration = Duration::from_secs(1);

impl Capture {
    async fn run(self) {
        let outcome = self.drive().await;
        // Whatever happened: the joint to its safe state, the lease back, the run ended.
        let safe = [self.p_base; 4];
        if let Err(e) = self.j.link().set_pressures_pa(safe).await {
            warn!(joint = %self.j.config().name, error = %e, "could not command the safe state after the capture");
        } else {
            self.j.control().set_commanded(safe);
        }
        if let (Some(m), crate::config::DeviceSource::Mock { payload_kg }) = (&self.j.mock(), &self.j.config().device) {
            m.control(bellows_device::mock::Control::SetPayloadKg(*payload_kg));
        }
        self.j.control().release(self.session);
        let state = if outcome.is_ok() { RunState::Completed } else { RunState::Interrupted };
        if let Err(e) = stop_recording(&self.store, &self.writer, &self.j, self.run_id, state).await {
            warn!(run = self.run_id, error = %e, "could not end the capture's run");
        }
        let result = match outcome {
            Ok(ranges) => self.fit(ranges).await,
            Err(e) => Err(e),
        };
        match result {
            Ok(r) => {
                let _ = self
                    .tx
                    .send(Ok(pb::CaptureCalibrationResponse { event: Some(pb::capture_calibration_response::Event::Result(r)) }))
                    .await;
            }
            Err(e) => {
                warn!(joint = %self.j.config().name, run = self.run_id, error = %e, "calibration capture failed");
                let _ = self.tx.send(Err(e.into())).await;
            }
        }
    }

    /// Drives the sequences; returns the time ranges (µs) of fitting and verification data.
    async fn drive(&self) -> Result<(Ranges, Ranges), ServerError> {
        let payloads: Vec<Option<f64>> =
            if self.payloads.is_empty() { vec![None] } else { self.payloads.iter().copied().map(Some).collect() };
        let holds = |d: Duration| ((d.as_secs_f64() / self.hold.as_secs_f64()).round() as usize).max(1);
        let total = payloads.len() as f64 * (self.length + self.verify + SETTLE).as_secs_f64();
        let clock = self.j.clock();
        let started = clock.now();
        let (mut train, mut verify) = (Vec::new(), Vec::new());
        for (k, payload) in payloads.iter().enumerate() {
            if let (Some(p), Some(m)) = (payload, &self.j.mock()) {
                m.control(bellows_device::mock::Control::SetPayloadKg(*p));
            }
            self.command([0.0, 0.0]).await?;
            self.wait(SETTLE).await?;
            for (phase, seconds, seed, ranges) in [
                ("capture", self.length, self.seed.wrapping_add(k as u64), &mut train),
                ("verify", self.verify, self.seed.wrapping_add(0x1000 + k as u64), &mut verify),
            ] {
                let from = self.j.now_us();
                for dp in pressure_sequence(seed, holds(seconds), self.dp_max) {
                    self.command(dp).await?;
                    let samples = self.j.counters_samples();
                    let progress = pb::CaptureProgress {
                        phase: phase.into(),
                        fraction: (clock.since(started).as_secs_f64() / total).min(1.0),
                        samples,
                        payload_kg: payload.unwrap_or(f64::NAN),
                        dp2_pa: dp[0],
                        dp3_pa: dp[1],
                    };
                    // Progress is best effort: a slow reader misses some, a gone one cancels.
                    if self.tx.is_closed() {
                        return Err(ServerError::Unavailable("the client left; capture abandoned".into()));
                    }
                    let _ = self.tx.try_send(Ok(pb::CaptureCalibrationResponse {
                        event: Some(pb::capture_calibration_response::Event::Progress(progress)),
                    }));
                    self.wait(self.hold).await?;
                }
                ranges.push((from, self.j.now_us()));
            }
        }
        Ok((train, verify))
    }

    async fn command(&self, dp: [f64; 2]) -> Result<(), ServerError> {
        if !self.j.connected() {
            return Err(ServerError::Unavailable("the device disconnected during the capture".into()));
        }
        let p = pressures_from_differences(self.p_base, dp);
        self.j.link().set_pressures_pa(p).await?;
        self.j.control().set_commanded(p);
        Ok(())
    }

    async fn wait(&self, d: Duration) -> Result<(), ServerError> {
        tokio::select! {
            _ = self.cancel.cancelled() => Err(ServerError::FailedPrecondition("the capture was stopped".into())),
            () = self.j.clock().sleep(d) => Ok(()),
        }
    }

    async fn fit(&self, (train_r, verify_r): (Ranges, Ranges)) -> Result<pb::CaptureResult, ServerError> {
        let holdout_time_ranges_us = verify_r.iter().map(|&(a, b)| [a, b]).collect();
        let _ = self.tx.try_send(Ok(pb::CaptureCalibrationResponse {
            event: Some(pb::capture_calibration_response::Event::Progress(pb::CaptureProgress {
                phase: "fit".into(),
                fraction: 1.0,
                ..Default::default()
            })),
        }));
        let provenance = Provenance {
            method: "capture (Section IV-A): pseudo-random ΔP sequence, two-variable degree-4 least squares on the IMU read as one section"
                .into(),
            author: self.who.clone(),
            source_runs: vec![self.run_id],
            holdout_runs: vec![self.run_id],
            holdout_time_ranges_us,
            notes: format!(
                "{} s per payload at payloads {:?} kg, verified on a separate {} s sequence, ΔP ≤ {} Pa held {} s, seed {}",
                self.length.as_secs_f64(),
                self.payloads,
                self.verify.as_secs_f64(),
                self.dp_max,
                self.hold.as_secs_f64(),
                self.seed
            ),
        };
        // Reading the capture back, the fit and its checks: a heavy job.
        let (store, j, who, run_id, activate_it, force) =
            (self.store.clone(), Arc::clone(&self.j), self.who.clone(), self.run_id, self.activate, self.force);
        let job = async move {
            let mut train = Vec::new();
            for (a, b) in train_r {
                train.extend(run_samples(&store, run_id, a, b).await?);
            }
            let mut verify = Vec::new();
            for (a, b) in verify_r {
                verify.extend(run_samples(&store, run_id, a, b).await?);
            }
            let (doc, report) = fit_document(&j, &train, &verify, provenance)?;
            let stored = store_document(&store, &j, doc, &who, Verification::Computed(report.two_variable_rmse_deg)).await?;
            if activate_it {
                activate(&store, &j, stored.version, &who, force).await?;
            }
            Ok::<_, ServerError>((stored, report))
        };
        let (stored, report) = self.heavy.run("capture fit", job).await??;
        info!(joint = %self.j.config().name, version = stored.version, rmse_deg = report.two_variable_rmse_deg, "calibration captured");
        Ok(pb::CaptureResult { info: Some(info(&stored, self.activate)), report: Some(report), run_id: self.run_id })
    }
}
