//! `bellows.v1.RunService`.

use std::collections::BTreeMap;
use std::sync::Arc;

use bellows_proto::v1 as pb;
use bellows_proto::v1::run_service_server::RunService;
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::{Request, Response, Status};
use tracing::{info, instrument};

use crate::auth::caller_name as caller;
use crate::convert::run_to_proto;
use crate::error::ServerError;
use crate::heavy::HeavyWork;
use crate::joint::JointRuntime;
use crate::recording::{start_recording, stop_recording};
use crate::store::writer::Writer;
use crate::store::{Run, RunFilter, RunState, RunSummary, Store};

/// The service over the run store.
#[derive(Clone)]
pub struct RunApi {
    store: Store,
    writer: Writer,
    joints: Arc<BTreeMap<String, Arc<JointRuntime>>>,
    heavy: HeavyWork,
}

/// Most bytes of runs in one ListRuns response: under gRPC's default 4 MiB
/// message limit with room to spare, whatever the page size. A run is at most
/// about 20 KiB (label 256 characters, notes 16 KiB, the configuration
/// snapshot), so a page is never empty.
const LIST_BYTES: usize = 3 * 1024 * 1024;

/// Samples per ReadRun message.
const READ_BATCH: usize = 500;
/// Samples per columnar ReadRun message: about 0.8 MB, under the 4 MB that
/// gRPC clients (grpcio's default among them) accept in one message.
const COLUMNS_BATCH: usize = 2048;

/// Sums of squares of a re-estimate: the recorded poses against the same
/// inductances through another calibration, and both against the IMU.
#[derive(Debug, Default)]
struct ReEstimateSums {
    n: i64,
    outside: i64,
    imu_n: i64,
    d_angle: f64,
    d_tip: f64,
    d_bend: [f64; 4],
    e_old: f64,
    e_new: f64,
}

/// Re-estimates every sample of `run_id` through `cal` (wired as `order`),
/// reading the run a page at a time (a heavy job).
async fn re_estimate_run(
    store: &Store,
    run_id: i64,
    cal: &bellows_model::estimator::JointCalibration,
    order: [usize; 4],
    h: f64,
) -> Result<ReEstimateSums, ServerError> {
    let z = nalgebra::Vector3::z();
    let mut t = ReEstimateSums::default();
    let mut after = i64::MIN;
    while let Some(records) = store.read_records(run_id, i64::MIN, i64::MAX, &mut after, 16).await? {
        for rec in records {
            let l = order.map(|c| rec.inductance_h[c.min(3)]);
            let (Some(old), Ok(new)) = (rec.pose(h), cal.estimate(l, h)) else { continue };
            t.n += 1;
            t.outside += i64::from(!new.in_range);
            let p = &new.pose;
            t.d_angle += bellows_model::kinematics::angle_between(&old.tip_axis(), &p.tip_axis()).powi(2);
            t.d_tip += (old.tip_position_m() - p.tip_position_m()).norm_squared();
            let nb = [p.distal.u_rad, p.distal.v_rad, p.proximal.u_rad, p.proximal.v_rad];
            for k in 0..4 {
                t.d_bend[k] += (rec.bends_rad[k] - nb[k]).powi(2);
            }
            if let Some(imu) = rec.imu_rotation() {
                let truth = imu * z;
                t.e_old += bellows_model::estimator::orientation_error_rad(&old, &truth).powi(2);
                t.e_new += bellows_model::estimator::orientation_error_rad(p, &truth).powi(2);
                t.imu_n += 1;
            }
        }
    }
    Ok(t)
}

/// Blocks of the run log per page of a streaming read (about 2 000 samples):
/// one heavy job each, so that a long read never sits in memory whole and
/// never holds a heavy-work thread while its client reads.
const PAGE_BLOCKS: i64 = 8;

/// A streaming read of a run, one heavy job a page: each page's work
/// moves the state into the job and back out with the page's messages.
trait Paged: Send + Sized + 'static {
    /// What the stream sends.
    type Message: Send + 'static;
    /// One page: the state back, and the page's messages with whether it was the last.
    fn page(self) -> impl std::future::Future<Output = (Self, PageResult<Self::Message>)> + Send;
}

/// A page's messages, and whether it was the last.
type PageResult<M> = Result<(Vec<M>, bool), ServerError>;

/// Runs `state`'s pages on the heavy pool one after another and sends each
/// page's messages on `tx`, paced by the client, until the last page, an
/// error (sent as the stream's status) or the client leaving.
fn spawn_paged<P: Paged>(heavy: HeavyWork, what: &'static str, mut state: P, tx: mpsc::Sender<Result<P::Message, Status>>) {
    tokio::spawn(async move {
        loop {
            let (next, result) = match heavy.run(what, state.page()).await {
                Ok(r) => r,
                Err(e) => {
                    let _ = tx.send(Err(e.into())).await;
                    return;
                }
            };
            state = next;
            match result {
                Ok((messages, done)) => {
                    for m in messages {
                        if tx.send(Ok(m)).await.is_err() {
                            return; // the client left
                        }
                    }
                    if done {
                        return;
                    }
                }
                Err(e) => {
                    let _ = tx.send(Err(e.into())).await;
                    return;
                }
            }
        }
    });
}

/// A ReadRun in progress, moved into each page's job and back out.
struct ReadState {
    store: Store,
    run_id: i64,
    from: i64,
    to: i64,
    after: i64,
    every: u64,
    omit_raw: bool,
    ctx: crate::convert::RunContext,
    /// Samples in [from, to) seen so far (for `every`).
    n: u64,
    batch: ReadBatch,
}

impl Paged for ReadState {
    type Message = pb::ReadRunResponse;

    /// Reads and converts one page; returns the full messages and whether
    /// the read is done (the last, partial message included).
    async fn page(mut self) -> (Self, PageResult<pb::ReadRunResponse>) {
        let page = match self.store.read_records(self.run_id, self.from, self.to, &mut self.after, PAGE_BLOCKS).await {
            Ok(p) => p,
            Err(e) => return (self, Err(e.into())),
        };
        let mut out = Vec::new();
        let Some(page) = page else {
            if !self.batch.is_empty() {
                out.push(self.batch.take());
            }
            return (self, Ok((out, true)));
        };
        for rec in page.iter().filter(|r| r.acquired_us >= self.from && r.acquired_us < self.to) {
            self.n += 1;
            if !(self.n - 1).is_multiple_of(self.every) {
                continue;
            }
            if self.batch.push(&self.ctx.row(rec, self.omit_raw)) {
                out.push(self.batch.take());
            }
        }
        (self, Ok((out, false)))
    }
}

/// The ReadRun message being filled: rows, or columns for a columnar read.
enum ReadBatch {
    /// Rows, encoded as they come (bellows_proto::read says why).
    Rows(bellows_proto::read::EncodedSamples),
    // Boxed: a builder is 800 bytes of arrays' headers, made once a read.
    Columns(Box<bellows_proto::columns::ColumnsBuilder>),
}

impl ReadBatch {
    fn new(columnar: bool) -> Self {
        if columnar {
            ReadBatch::Columns(Box::new(bellows_proto::columns::ColumnsBuilder::new()))
        } else {
            ReadBatch::Rows(Default::default())
        }
    }

    /// Adds a sample; true once the message is full.
    fn push(&mut self, row: &bellows_proto::columns::Row) -> bool {
        match self {
            ReadBatch::Rows(encoded) => {
                encoded.push_row(row);
                encoded.len() == READ_BATCH
            }
            ReadBatch::Columns(c) => {
                c.push_row(row);
                c.rows() == COLUMNS_BATCH
            }
        }
    }

    fn is_empty(&self) -> bool {
        match self {
            ReadBatch::Rows(encoded) => encoded.is_empty(),
            ReadBatch::Columns(c) => c.rows() == 0,
        }
    }

    /// The message, leaving this batch empty for the next.
    fn take(&mut self) -> pb::ReadRunResponse {
        match self {
            ReadBatch::Rows(encoded) => pb::ReadRunResponse::of_encoded(encoded),
            ReadBatch::Columns(c) => pb::ReadRunResponse { columns: Some(c.take()), ..Default::default() },
        }
    }
}

fn ts(us: Option<i64>) -> Option<prost_types::Timestamp> {
    us.map(crate::convert::timestamp_from_us)
}

fn us(t: &Option<prost_types::Timestamp>) -> Option<i64> {
    t.as_ref().map(|t| t.seconds.saturating_mul(1_000_000).saturating_add(i64::from(t.nanos) / 1000))
}

/// A run's error summaries, in one pass that reads it a page at a time.
async fn summarise(store: &Store, run: &Run) -> Result<RunSummary, ServerError> {
    let h = run.cable_length_m().unwrap_or(0.197);
    let (mut imu_sum, mut imu_n, mut trk_sum, mut trk_n) = (0.0, 0i64, 0.0, 0i64);
    let mut after = i64::MIN;
    while let Some(records) = store.read_records(run.run_id, i64::MIN, i64::MAX, &mut after, 16).await? {
        for r in records {
            let Some(pose) = r.pose(h) else { continue };
            let [u, v] = r.setpoint_rad;
            if u.is_finite() && v.is_finite() {
                let target = bellows_model::kinematics::bend_rotation(bellows_model::kinematics::Bend { u_rad: u, v_rad: v })
                    * nalgebra::Vector3::z();
                let e = bellows_model::estimator::orientation_error_rad(&pose, &target);
                trk_sum += e * e;
                trk_n += 1;
            }
            let Some(imu) = r.imu_rotation() else { continue };
            let truth = imu * nalgebra::Vector3::z();
            let e = bellows_model::estimator::orientation_error_rad(&pose, &truth);
            imu_sum += e * e;
            imu_n += 1;
        }
    }
    let rms = |sum: f64, n: i64| (n > 0).then(|| (sum / n as f64).sqrt().to_degrees());
    Ok(RunSummary {
        imu_rms_deg: rms(imu_sum, imu_n),
        imu_samples: imu_n,
        tracking_rms_deg: rms(trk_sum, trk_n),
        controlled_samples: trk_n,
    })
}

/// A run's error summaries: kept ones if they cover its samples, else
/// computed, and kept once the run has ended (a running run grows).
async fn summary(store: &Store, run: &Run) -> Result<RunSummary, ServerError> {
    if run.state == RunState::Running {
        return summarise(store, run).await;
    }
    if let Some(kept) = run.summary {
        return Ok(kept);
    }
    let sum = summarise(store, run).await?;
    store.save_run_summary(run.run_id, run.sample_count, &sum).await?;
    Ok(sum)
}

impl RunApi {
    /// A service over `store`, recording through `writer`.
    pub fn new(store: Store, writer: Writer, joints: Arc<BTreeMap<String, Arc<JointRuntime>>>, heavy: HeavyWork) -> Self {
        RunApi { store, writer, joints, heavy }
    }

    /// Ends every running run (server shutdown), committing what was recorded.
    pub async fn stop_all(&self) {
        for j in self.joints.values() {
            let active = j.recording();
            if let Some(id) = active {
                j.set_recording(None);
                let _ = self.writer.flush().await;
                let _ = self.store.end_run(id, RunState::Completed).await;
                info!(run = id, joint = %j.config().name, "run completed at shutdown");
            }
        }
    }
}

#[tonic::async_trait]
impl RunService for RunApi {
    #[instrument(skip_all, fields(joint = %r.get_ref().joint))]
    async fn start_run(&self, r: Request<pb::StartRunRequest>) -> Result<Response<pb::StartRunResponse>, Status> {
        let who = caller(&r);
        let req = r.into_inner();
        let j = super::find_joint(&self.joints, &req.joint)?;
        if req.label.trim().is_empty() {
            return Err(ServerError::InvalidArgument("a run needs a label".into()).into());
        }
        let id = start_recording(&self.store, j, &req.label, &req.notes, &who).await?;
        let run = self.store.get_run(id).await.map_err(ServerError::from)?;
        Ok(Response::new(pb::StartRunResponse { run: Some(run_to_proto(&run, self.store.now_us())) }))
    }

    #[instrument(skip_all, fields(run = r.get_ref().run_id))]
    async fn stop_run(&self, r: Request<pb::StopRunRequest>) -> Result<Response<pb::StopRunResponse>, Status> {
        let id = r.get_ref().run_id;
        let run = self.store.get_run(id).await.map_err(ServerError::from)?;
        if run.state != RunState::Running {
            return Err(ServerError::FailedPrecondition(format!("run {id} is not running (it is {})", run.state.as_str())).into());
        }
        match self.joints.get(&run.joint) {
            Some(j) => stop_recording(&self.store, &self.writer, j, id, RunState::Completed).await?,
            None => {
                self.writer.flush().await.map_err(ServerError::from)?;
                self.store.end_run(id, RunState::Completed).await.map_err(ServerError::from)?;
            }
        }
        let run = self.store.get_run(id).await.map_err(ServerError::from)?;
        Ok(Response::new(pb::StopRunResponse { run: Some(run_to_proto(&run, self.store.now_us())) }))
    }

    #[instrument(skip_all)]
    async fn list_runs(&self, r: Request<pb::ListRunsRequest>) -> Result<Response<pb::ListRunsResponse>, Status> {
        let req = r.into_inner();
        let size = match req.page_size {
            0 => 100,
            n @ 1..=1000 => i64::from(n),
            n => return Err(ServerError::InvalidArgument(format!("page_size {n} must be 1 to 1000")).into()),
        };
        let before = if req.page_token.is_empty() {
            None
        } else {
            Some(req.page_token.strip_prefix("before:").and_then(|t| t.parse::<i64>().ok()).ok_or_else(|| {
                ServerError::InvalidArgument(format!("page_token {:?} is not one this server issued", crate::limits::clip(&req.page_token)))
            })?)
        };
        let state = match pb::RunState::try_from(req.state) {
            Ok(pb::RunState::Unspecified) => None,
            Ok(pb::RunState::Running) => Some(RunState::Running),
            Ok(pb::RunState::Completed) => Some(RunState::Completed),
            Ok(pb::RunState::Interrupted) => Some(RunState::Interrupted),
            Ok(pb::RunState::Failed) => Some(RunState::Failed),
            Err(_) => return Err(ServerError::InvalidArgument(format!("state {} is not a RunState", req.state)).into()),
        };
        let filter = RunFilter {
            joint: (!req.joint.is_empty()).then_some(req.joint),
            label: (!req.label.is_empty()).then_some(req.label),
            state,
            from_us: us(&req.start_after),
            to_us: us(&req.start_before),
        };
        let store = self.store.clone();
        let runs =
            self.heavy.run("ListRuns", async move { store.list_runs(&filter, size, before).await }).await?.map_err(ServerError::from)?;
        // Bounded in bytes as well as in count: a page stops before the run
        // that would take it past LIST_BYTES, and the next page starts there.
        let mut out = Vec::with_capacity(runs.len());
        let mut bytes = 0usize;
        let now_us = self.store.now_us();
        for r in &runs {
            let p = run_to_proto(r, now_us);
            let len = prost::Message::encoded_len(&p) + 8;
            if !out.is_empty() && bytes + len > LIST_BYTES {
                break;
            }
            bytes += len;
            out.push(p);
        }
        let cut = out.len() < runs.len();
        let next = if cut || runs.len() as i64 == size {
            out.last().map(|r| format!("before:{}", r.run_id)).unwrap_or_default()
        } else {
            String::new()
        };
        Ok(Response::new(pb::ListRunsResponse { runs: out, next_page_token: next }))
    }

    #[instrument(skip_all, fields(run = r.get_ref().run_id))]
    async fn get_run(&self, r: Request<pb::GetRunRequest>) -> Result<Response<pb::GetRunResponse>, Status> {
        let mut run = self.store.get_run(r.get_ref().run_id).await.map_err(ServerError::from)?;
        let events = self.store.events(run.run_id).await.map_err(ServerError::from)?;
        let events = events.into_iter().map(|(t, kind, detail)| pb::RunEvent { time: ts(Some(t)), kind, detail }).collect();
        // GetRun always has the summaries, kept or computed now.
        let (store, of) = (self.store.clone(), run.clone());
        run.summary = Some(self.heavy.run("run summary", async move { summary(&store, &of).await }).await??);
        Ok(Response::new(pb::GetRunResponse { run: Some(run_to_proto(&run, self.store.now_us())), events }))
    }

    type ReadRunStream = ReceiverStream<Result<pb::ReadRunResponse, Status>>;

    #[instrument(skip_all, fields(run = r.get_ref().run_id))]
    async fn read_run(&self, r: Request<pb::ReadRunRequest>) -> Result<Response<Self::ReadRunStream>, Status> {
        let req = r.into_inner();
        let run = self.store.get_run(req.run_id).await.map_err(ServerError::from)?;
        let ctx = crate::convert::RunContext::of(&run);
        let from = us(&req.from_time).unwrap_or(i64::MIN);
        let to = us(&req.to_time).unwrap_or(i64::MAX);
        if from > to {
            return Err(ServerError::InvalidArgument("from_time is after to_time".into()).into());
        }
        let (tx, rx) = mpsc::channel(8);
        let state = ReadState {
            store: self.store.clone(),
            run_id: req.run_id,
            from,
            to,
            after: i64::MIN,
            every: u64::from(req.every.max(1)),
            omit_raw: req.omit_raw,
            ctx,
            n: 0,
            batch: ReadBatch::new(req.columnar),
        };
        // Each page is read and converted on the heavy-work pool; only the
        // sending happens here, paced by the client.
        spawn_paged(self.heavy.clone(), "ReadRun page", state, tx);
        Ok(Response::new(ReceiverStream::new(rx)))
    }

    type ExportRunStream = ReceiverStream<Result<pb::ExportRunResponse, Status>>;

    /// The run as a file: a page at a time, a heavy job reads and decodes
    /// the log's blocks, builds each sample's messages and writes (and
    /// compresses) them; the stream sends the file on in pieces of
    /// [`EXPORT_PIECE`] bytes, paced by the client.
    #[instrument(skip_all, fields(run = r.get_ref().run_id))]
    async fn export_run(&self, r: Request<pb::ExportRunRequest>) -> Result<Response<Self::ExportRunStream>, Status> {
        let req = r.into_inner();
        if pb::ExportFormat::try_from(req.format) != Ok(pb::ExportFormat::Mcap) {
            return Err(ServerError::InvalidArgument(format!("format {}: ExportRun writes EXPORT_FORMAT_MCAP only", req.format)).into());
        }
        let scene_hz = if req.scene_hz == 0.0 { crate::mcap_export::DEFAULT_SCENE_HZ } else { req.scene_hz };
        if !(scene_hz.is_finite() && scene_hz > 0.0 && scene_hz <= 1000.0) {
            return Err(ServerError::InvalidArgument(format!("scene_hz {} must be above 0 and at most 1000", req.scene_hz)).into());
        }
        let run = self.store.get_run(req.run_id).await.map_err(ServerError::from)?;
        let events = self.store.events(run.run_id).await.map_err(ServerError::from)?;
        let (tx, rx) = mpsc::channel(8);
        let pieces = Pieces::default();
        let writer = crate::mcap_export::McapRun::new(PieceSink::new(pieces.clone()), &run, events)?;
        let state = ExportState {
            store: self.store.clone(),
            run_id: run.run_id,
            after: i64::MIN,
            messages: crate::mcap_export::Messages::new(&run, scene_hz),
            writer: Some(writer),
            pieces,
        };
        // Each page is read, turned into messages, written and compressed on
        // the heavy-work pool; the finished pieces are sent from here.
        spawn_paged(self.heavy.clone(), "ExportRun page", state, tx);
        Ok(Response::new(ReceiverStream::new(rx)))
    }

    #[instrument(skip_all, fields(run = r.get_ref().run_id, version = r.get_ref().calibration_version))]
    async fn re_estimate(&self, r: Request<pb::ReEstimateRequest>) -> Result<Response<pb::ReEstimateResponse>, Status> {
        let req = r.into_inner();
        let run = self.store.get_run(req.run_id).await.map_err(ServerError::from)?;
        let j = self.joints.get(&run.joint).ok_or_else(|| {
            ServerError::FailedPrecondition(format!("run {}'s joint {} is not configured on this server", run.run_id, run.joint))
        })?;
        let (cal, order) = if req.calibration_version == 0 {
            (Arc::clone(&j.model_default().calibration), j.model_default().channel_order)
        } else {
            let stored = self.store.get_calibration(&run.joint, req.calibration_version).await.map_err(ServerError::from)?;
            let (doc, cal, order) = crate::calibration::parse_document(&stored.document)?;
            // The run's own configuration, not the joint's present one, decides whether the calibration applies.
            let snap: serde_json::Value = serde_json::from_str(&run.config_snapshot).unwrap_or_default();
            if let Some(tanks) = snap["tank_capacitance_f"].as_array() {
                for (i, (a, b)) in doc.tank_capacitance_f.iter().zip(tanks.iter().filter_map(|t| t.as_f64())).enumerate() {
                    if (a - b).abs() > 1e-9 * b.abs() {
                        return Err(ServerError::FailedPrecondition(format!(
                            "calibration {} was fitted with tank_capacitance_f[{i}] = {a:e} F, run {} was recorded with {b:e} F",
                            req.calibration_version, run.run_id
                        ))
                        .into());
                    }
                }
            }
            (Arc::new(cal), order)
        };
        let h = run.cable_length_m().unwrap_or(j.config().geometry.cable_length_m);
        let (store, run_id) = (self.store.clone(), run.run_id);
        let t = self.heavy.run("ReEstimate", async move { re_estimate_run(&store, run_id, &cal, order, h).await }).await??;
        let rms = |s: f64, n: i64| if n > 0 { (s / n as f64).sqrt() } else { f64::NAN };
        Ok(Response::new(pb::ReEstimateResponse {
            run_id: run.run_id,
            calibration_version: req.calibration_version,
            recorded_calibrations: run.calibrations(),
            samples: t.n,
            rms_difference_deg: rms(t.d_angle, t.n).to_degrees(),
            rms_bend_difference_rad: t.d_bend.iter().map(|s| rms(*s, t.n)).collect(),
            rms_tip_difference_m: rms(t.d_tip, t.n),
            imu_samples: t.imu_n,
            recorded_rms_imu_error_deg: (t.imu_n > 0).then(|| rms(t.e_old, t.imu_n).to_degrees()),
            reestimated_rms_imu_error_deg: (t.imu_n > 0).then(|| rms(t.e_new, t.imu_n).to_degrees()),
            outside_range_samples: t.outside,
        }))
    }

    #[instrument(skip_all, fields(run = r.get_ref().run_id))]
    async fn delete_run(&self, r: Request<pb::DeleteRunRequest>) -> Result<Response<pb::DeleteRunResponse>, Status> {
        let (id, force) = (r.get_ref().run_id, r.get_ref().force);
        self.store.delete_run(id, force).await.map_err(|e| match e {
            crate::store::StoreError::InvalidArgument(m) => ServerError::FailedPrecondition(m),
            other => ServerError::from(other),
        })?;
        Ok(Response::new(pb::DeleteRunResponse {}))
    }
}

/// Bytes per ExportRun message: large enough that the stream costs little,
/// small enough for gRPC's default 4 MiB message limit.
const EXPORT_PIECE: usize = 1 << 20;

/// Finished pieces of an export, waiting to be sent: the writer fills it on
/// a heavy-work thread, the stream's task empties it after each page.
#[derive(Clone, Default)]
struct Pieces(Arc<std::sync::Mutex<Vec<Vec<u8>>>>);

impl Pieces {
    fn push(&self, piece: Vec<u8>) {
        self.0.lock().unwrap_or_else(std::sync::PoisonError::into_inner).push(piece);
    }

    fn take(&self) -> Vec<Vec<u8>> {
        std::mem::take(&mut *self.0.lock().unwrap_or_else(std::sync::PoisonError::into_inner))
    }
}

/// Where an export's writer writes: pieces of [`EXPORT_PIECE`] bytes.
struct PieceSink {
    done: Pieces,
    piece: Vec<u8>,
    bytes: u64,
}

impl PieceSink {
    fn new(done: Pieces) -> Self {
        PieceSink { done, piece: Vec::with_capacity(EXPORT_PIECE), bytes: 0 }
    }

    /// Hands on the last piece; returns the file's size.
    fn end(mut self) -> u64 {
        if !self.piece.is_empty() {
            self.done.push(std::mem::take(&mut self.piece));
        }
        self.bytes
    }
}

impl std::io::Write for PieceSink {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        self.piece.extend_from_slice(buf);
        self.bytes += buf.len() as u64;
        if self.piece.len() >= EXPORT_PIECE {
            let piece = std::mem::replace(&mut self.piece, Vec::with_capacity(EXPORT_PIECE));
            self.done.push(piece);
        }
        Ok(buf.len())
    }

    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

/// An ExportRun in progress, moved into each page's job and back out.
struct ExportState {
    store: Store,
    run_id: i64,
    after: i64,
    messages: crate::mcap_export::Messages,
    /// Taken when the file is finished.
    writer: Option<crate::mcap_export::McapRun<PieceSink>>,
    /// What the writer has finished and the stream not yet sent.
    pieces: Pieces,
}

impl Paged for ExportState {
    type Message = pb::ExportRunResponse;

    /// Reads one page and writes its messages; at the end of the run,
    /// finishes the file and adds its summary.
    async fn page(mut self) -> (Self, PageResult<pb::ExportRunResponse>) {
        let result = self.step().await.map(|summary| {
            let mut out: Vec<pb::ExportRunResponse> =
                self.pieces.take().into_iter().map(|data| pb::ExportRunResponse { data, summary: None }).collect();
            let done = summary.is_some();
            if let Some(summary) = summary {
                info!(run = self.run_id, bytes = summary.bytes, "run exported as MCAP");
                out.push(pb::ExportRunResponse { data: Vec::new(), summary: Some(summary) });
            }
            (out, done)
        });
        (self, result)
    }
}

impl ExportState {
    async fn step(&mut self) -> Result<Option<pb::ExportSummary>, ServerError> {
        let Some(writer) = self.writer.as_mut() else {
            return Err(ServerError::FailedPrecondition("the export has already finished".into()));
        };
        match self.store.read_records(self.run_id, i64::MIN, i64::MAX, &mut self.after, PAGE_BLOCKS).await? {
            Some(page) => {
                let mut out = crate::mcap_export::Encoded::default();
                for r in &page {
                    self.messages.sample(r, &mut out);
                }
                writer.write_samples(&out)?;
                Ok(None)
            }
            None => {
                let Some(writer) = self.writer.take() else { return Ok(None) };
                let (samples, per_topic, sink) = writer.finish()?;
                let bytes = sink.end();
                Ok(Some(pb::ExportSummary { samples, messages_per_topic: per_topic.into_iter().collect(), bytes }))
            }
        }
    }
}

#[cfg(test)]
mod tests {
    //! RunService alone, in memory: a server and a client joined by
    //! `tokio::io::duplex`, with no socket and no joint.
    use super::*;
    use bellows_proto::v1::run_service_client::RunServiceClient;
    use bellows_proto::v1::run_service_server::RunServiceServer;
    use tonic::Code;

    /// A RunService on a fresh database, and a client of it over a duplex pipe.
    async fn service() -> (RunServiceClient<tonic::transport::Channel>, crate::store::Store) {
        let dir = bellows_test_support::scratch_dir("runs-duplex");
        let store = crate::store::Store::open(&dir.join("bellows.db")).await.expect("opens");
        let (writer, _) = crate::store::writer::Writer::spawn(store.clone());
        let heavy = crate::heavy::HeavyWork::start(1, 16).expect("the pool starts");
        let api = RunApi::new(store.clone(), writer, Arc::new(BTreeMap::new()), heavy);
        let (client_io, server_io) = tokio::io::duplex(64 * 1024);
        tokio::spawn(
            tonic::transport::Server::builder().add_service(RunServiceServer::new(api)).serve_with_incoming(tokio_stream::once(Ok::<
                _,
                std::io::Error,
            >(
                server_io,
            ))),
        );
        let mut io = Some(client_io);
        let channel = tonic::transport::Endpoint::from_static("http://duplex")
            .connect_with_connector(tower::service_fn(move |_: tonic::transport::Uri| {
                let io = io.take();
                async move { io.map(hyper_util::rt::TokioIo::new).ok_or_else(|| std::io::Error::other("one connection only")) }
            }))
            .await
            .expect("connects");
        (RunServiceClient::new(channel), store)
    }

    #[tokio::test]
    async fn runs_are_listed_read_and_refused_in_memory() {
        let (mut c, store) = service().await;
        let page = c.list_runs(pb::ListRunsRequest::default()).await.expect("lists").into_inner();
        assert!(page.runs.is_empty() && page.next_page_token.is_empty());
        // A joint this server does not have.
        let e = c.start_run(pb::StartRunRequest { joint: "elbow".into(), ..Default::default() }).await.expect_err("no such joint");
        assert_eq!(e.code(), Code::NotFound);
        assert!(e.message().contains("elbow"), "{}", e.message());
        // A run made through the store is what the service lists and returns.
        let run = store.start_run("arm", "sweep", "notes", "anonymous", 0, "{}").await.expect("a run");
        let got = c.get_run(pb::GetRunRequest { run_id: run }).await.expect("gets").into_inner().run.expect("the run");
        assert_eq!((got.label.as_str(), got.joint.as_str()), ("sweep", "arm"));
        let page = c.list_runs(pb::ListRunsRequest::default()).await.expect("lists").into_inner();
        assert_eq!(page.runs.len(), 1);
        let e = c.get_run(pb::GetRunRequest { run_id: run + 1 }).await.expect_err("unknown");
        assert_eq!(e.code(), Code::NotFound);
        let e = c.list_runs(pb::ListRunsRequest { page_token: "garbage".into(), ..Default::default() }).await.expect_err("bad token");
        assert_eq!(e.code(), Code::InvalidArgument);
    }
}
