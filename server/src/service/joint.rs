//! `bellows.v1.JointService`.

use std::collections::BTreeMap;
use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use bellows_proto::v1 as pb;
use bellows_proto::v1::joint_service_server::JointService;
use tokio::sync::{broadcast, mpsc};
use tokio_stream::wrappers::ReceiverStream;
use tokio_util::sync::CancellationToken;
use tonic::{Request, Response, Status};
use tracing::{debug, instrument};

use crate::convert;
use crate::error::ServerError;
use crate::joint::{JointRuntime, PoseEvent};

/// The service over the server's joints.
#[derive(Clone)]
pub struct JointApi {
    joints: Arc<BTreeMap<String, Arc<JointRuntime>>>,
    shutdown: CancellationToken,
    store: Option<crate::store::Store>,
}

impl JointApi {
    /// A service over `joints`; streams end when `shutdown` fires; resumes
    /// older than the ring are back-filled from `store`'s run logs.
    pub fn new(joints: Arc<BTreeMap<String, Arc<JointRuntime>>>, shutdown: CancellationToken, store: Option<crate::store::Store>) -> Self {
        JointApi { joints, shutdown, store }
    }

    fn joint(&self, name: &str) -> Result<&Arc<JointRuntime>, ServerError> {
        self.joints.get(name).ok_or_else(|| ServerError::UnknownJoint(name.to_string()))
    }
}

/// Largest queue a subscriber may ask for.
const MAX_QUEUE_DEPTH: u32 = 10_000;
/// Queue depth when none is given.
const DEFAULT_QUEUE_DEPTH: u32 = 256;

/// A validated stream contract.
#[derive(Debug, Clone, Copy)]
struct Contract {
    latest_only: bool,
    depth: usize,
    decimation: u64,
    min_interval: Option<Duration>,
}

fn contract(r: &pb::StreamPoseRequest) -> Result<Contract, ServerError> {
    let rate_ok = r.max_rate_hz == 0.0 || (r.max_rate_hz.is_finite() && (1e-3..=1e5).contains(&r.max_rate_hz));
    if !rate_ok {
        return Err(ServerError::InvalidArgument(format!(
            "max_rate_hz {} must be 0 (no limit) or between 0.001 and 100000",
            r.max_rate_hz
        )));
    }
    let latest_only = match pb::DeliveryPolicy::try_from(r.policy) {
        Ok(pb::DeliveryPolicy::LatestOnly) => true,
        Ok(pb::DeliveryPolicy::Queue | pb::DeliveryPolicy::Unspecified) => false,
        Err(_) => return Err(ServerError::InvalidArgument(format!("policy {} is not a DeliveryPolicy", r.policy))),
    };
    if r.queue_depth > MAX_QUEUE_DEPTH {
        return Err(ServerError::InvalidArgument(format!("queue_depth {} exceeds {MAX_QUEUE_DEPTH}", r.queue_depth)));
    }
    let depth = if latest_only {
        1
    } else if r.queue_depth == 0 {
        DEFAULT_QUEUE_DEPTH as usize
    } else {
        r.queue_depth as usize
    };
    Ok(Contract {
        latest_only,
        depth,
        decimation: u64::from(r.decimation.max(1)),
        min_interval: (r.max_rate_hz > 0.0).then(|| Duration::from_secs_f64(1.0 / r.max_rate_hz)),
    })
}

fn gap(first: u64, last: u64, reason: &str, missed: u64) -> pb::StreamPoseResponse {
    pb::StreamPoseResponse {
        event: Some(pb::stream_pose_response::Event::Gap(pb::Gap {
            first_sequence: first,
            last_sequence: last,
            reason: reason.to_string(),
        })),
        missed,
    }
}

fn to_response(ev: &PoseEvent, missed: u64) -> pb::StreamPoseResponse {
    match ev {
        PoseEvent::Pose(p) => pb::StreamPoseResponse { event: Some(pb::stream_pose_response::Event::Pose((**p).clone())), missed },
        PoseEvent::Gap { first, last, reason } => gap(*first, *last, reason, missed),
    }
}

/// Sends every event after the subscriber's point to it, under its contract.
struct Forwarder {
    tx: mpsc::Sender<Result<pb::StreamPoseResponse, Status>>,
    events: broadcast::Receiver<PoseEvent>,
    contract: Contract,
    last_sent: u64,
    missed: u64,
    counter: u64,
    next_allowed: Option<Instant>,
    drops: Arc<std::sync::atomic::AtomicU64>,
    shutdown: CancellationToken,
}

impl Forwarder {
    /// Counts `n` poses as missed by this subscriber.
    fn miss(&mut self, n: u64) {
        self.missed += n;
        self.drops.fetch_add(n, Ordering::Relaxed);
    }

    /// The next event for this subscriber, honouring latest-only and the queue bound.
    fn take(&mut self, first: PoseEvent) -> PoseEvent {
        let mut ev = first;
        // Anything beyond the allowed backlog is dropped, oldest first.
        let allowed = if self.contract.latest_only { 0 } else { self.contract.depth };
        while self.events.len() > allowed {
            match self.events.try_recv() {
                Ok(newer) => {
                    if let PoseEvent::Pose(_) = ev {
                        self.miss(1);
                    }
                    ev = newer;
                }
                Err(broadcast::error::TryRecvError::Lagged(n)) => self.miss(n),
                Err(_) => break,
            }
        }
        ev
    }

    /// Whether a pose passes decimation and the rate limit (requested thinning is not "missed").
    fn wanted(&mut self, ev: &PoseEvent) -> bool {
        let PoseEvent::Pose(_) = ev else { return true };
        self.counter += 1;
        if !(self.counter - 1).is_multiple_of(self.contract.decimation) {
            return false;
        }
        if let Some(iv) = self.contract.min_interval {
            let now = Instant::now();
            if self.next_allowed.is_some_and(|t| now < t) {
                return false;
            }
            self.next_allowed = Some(now + iv);
        }
        true
    }

    async fn send(&mut self, ev: &PoseEvent) -> bool {
        if ev.last_sequence() <= self.last_sent {
            return true; // already sent from the ring
        }
        if !self.wanted(ev) {
            return true;
        }
        let Ok(permit) = self.tx.reserve().await else { return false };
        permit.send(Ok(to_response(ev, self.missed)));
        self.missed = 0;
        self.last_sent = ev.last_sequence();
        true
    }

    async fn run(mut self, backlog: Vec<PoseEvent>) {
        for ev in &backlog {
            if !self.send(ev).await {
                return;
            }
        }
        // Waiting for room is done on a second handle, so it does not borrow self.
        let room_tx = self.tx.clone();
        loop {
            // Wait for room first, so that a latest-only subscriber gets the newest pose.
            let room = tokio::select! {
                _ = self.shutdown.cancelled() => {
                    let _ = self.tx.send(Err(Status::unavailable("server shutting down"))).await;
                    return;
                }
                r = room_tx.reserve() => r,
            };
            let Ok(room) = room else { return }; // the client left
            drop(room);
            let ev = tokio::select! {
                _ = self.shutdown.cancelled() => {
                    let _ = self.tx.send(Err(Status::unavailable("server shutting down"))).await;
                    return;
                }
                r = self.events.recv() => r,
            };
            let ev = match ev {
                Ok(ev) => self.take(ev),
                Err(broadcast::error::RecvError::Lagged(n)) => {
                    self.miss(n);
                    continue;
                }
                Err(broadcast::error::RecvError::Closed) => return,
            };
            if !self.send(&ev).await {
                return;
            }
        }
    }
}

#[tonic::async_trait]
impl JointService for JointApi {
    #[instrument(skip_all)]
    async fn list_joints(&self, _r: Request<pb::ListJointsRequest>) -> Result<Response<pb::ListJointsResponse>, Status> {
        Ok(Response::new(pb::ListJointsResponse { joints: self.joints.values().map(|j| j.to_proto()).collect() }))
    }

    #[instrument(skip_all, fields(joint = %r.get_ref().joint))]
    async fn get_joint(&self, r: Request<pb::GetJointRequest>) -> Result<Response<pb::GetJointResponse>, Status> {
        let j = self.joint(&r.get_ref().joint)?;
        Ok(Response::new(pb::GetJointResponse { joint: Some(j.to_proto()) }))
    }

    #[instrument(skip_all, fields(joint = %r.get_ref().joint))]
    async fn get_pose(&self, r: Request<pb::GetPoseRequest>) -> Result<Response<pb::GetPoseResponse>, Status> {
        let j = self.joint(&r.get_ref().joint)?;
        let pose = j.latest.borrow().clone();
        match pose {
            Some(p) => Ok(Response::new(pb::GetPoseResponse { pose: Some((*p).clone()) })),
            None => Err(ServerError::Unavailable(format!("joint {} has no estimate yet (device {})", j.config.name, state_word(j))).into()),
        }
    }

    type StreamPoseStream = ReceiverStream<Result<pb::StreamPoseResponse, Status>>;

    #[instrument(skip_all, fields(joint = %r.get_ref().joint))]
    async fn stream_pose(&self, r: Request<pb::StreamPoseRequest>) -> Result<Response<Self::StreamPoseStream>, Status> {
        let req = r.into_inner();
        let j = Arc::clone(self.joint(&req.joint)?);
        let contract = contract(&req)?;
        let (tx, rx) = mpsc::channel(contract.depth);
        // Subscribe before reading the ring, so nothing falls between the two.
        let events = j.events.subscribe();
        let mut backlog = Vec::new();
        let mut last_sent = 0;
        if let Some(resume) = req.resume {
            let newest = j.last_sequence.load(Ordering::Relaxed);
            if resume.epoch == j.epoch && resume.last_sequence > newest {
                return Err(ServerError::InvalidArgument(format!(
                    "resume point {} is beyond the newest sequence {newest} of this epoch",
                    resume.last_sequence
                ))
                .into());
            }
            if resume.epoch != j.epoch {
                // Another server run: nothing of the old epoch can be replayed.
                let _ = tx.try_send(Ok(gap(resume.last_sequence.saturating_add(1), u64::MAX, "server restarted (epoch changed)", 0)));
            } else {
                let (oldest, from_ring) = {
                    let ring = j.ring.lock().map_err(|_| Status::internal("ring lock poisoned"))?;
                    let oldest = ring.front().map(|e| match e {
                        PoseEvent::Pose(p) => p.sequence,
                        PoseEvent::Gap { first, .. } => *first,
                    });
                    (oldest, ring.iter().filter(|e| e.last_sequence() > resume.last_sequence).cloned().collect::<Vec<_>>())
                };
                let from = resume.last_sequence.saturating_add(1);
                if let Some(oldest) = oldest
                    && oldest > from
                {
                    // Older than the ring: from the run log where the joint was recording, a gap elsewhere.
                    let logged = match &self.store {
                        Some(store) => backfill(store, &j, from, oldest - 1).await?,
                        None => Vec::new(),
                    };
                    let mut next = from;
                    for ev in logged {
                        let seq = ev.last_sequence();
                        if seq > next {
                            backlog.push(PoseEvent::Gap { first: next, last: seq - 1, reason: "not in the in-memory ring or a run log" });
                        }
                        next = seq + 1;
                        backlog.push(ev);
                    }
                    if next < oldest {
                        backlog.push(PoseEvent::Gap { first: next, last: oldest - 1, reason: "not in the in-memory ring or a run log" });
                    }
                }
                backlog.extend(from_ring);
                last_sent = resume.last_sequence;
            }
        }
        debug!(joint = %j.config.name, ?contract, resume_from = last_sent, "pose stream opened");
        let fwd = Forwarder {
            tx,
            events,
            contract,
            last_sent,
            missed: 0,
            counter: 0,
            next_allowed: None,
            drops: Arc::clone(&j.subscriber_drops),
            shutdown: self.shutdown.clone(),
        };
        tokio::spawn(fwd.run(backlog));
        Ok(Response::new(ReceiverStream::new(rx)))
    }

    type StreamRawStream = ReceiverStream<Result<pb::StreamRawResponse, Status>>;

    #[instrument(skip_all, fields(joint = %r.get_ref().joint))]
    async fn stream_raw(&self, r: Request<pb::StreamRawRequest>) -> Result<Response<Self::StreamRawStream>, Status> {
        let req = r.into_inner();
        let j = Arc::clone(self.joint(&req.joint)?);
        let decimation = u64::from(req.decimation.max(1));
        let (tx, rx) = mpsc::channel(DEFAULT_QUEUE_DEPTH as usize);
        let mut raw = j.raw.subscribe();
        let shutdown = self.shutdown.clone();
        // Wall time at the link's epoch, which sample times count from.
        let base = SystemTime::now() - j.link.epoch().elapsed();
        let epoch = j.epoch;
        tokio::spawn(async move {
            let (mut missed, mut n) = (0u64, 0u64);
            loop {
                let item = tokio::select! {
                    _ = shutdown.cancelled() => {
                        let _ = tx.send(Err(Status::unavailable("server shutting down"))).await;
                        return;
                    }
                    r = raw.recv() => r,
                };
                match item {
                    Ok((seq, s)) => {
                        n += 1;
                        if !(n - 1).is_multiple_of(decimation) {
                            continue;
                        }
                        let acquired = base + Duration::from_secs_f64(s.acquired_s.max(0.0));
                        let msg = convert::raw_to_proto(seq, epoch, acquired, &s, missed);
                        match tx.try_send(Ok(msg)) {
                            Ok(()) => missed = 0,
                            Err(mpsc::error::TrySendError::Full(_)) => missed += 1,
                            Err(mpsc::error::TrySendError::Closed(_)) => return,
                        }
                    }
                    Err(broadcast::error::RecvError::Lagged(k)) => missed += k,
                    Err(broadcast::error::RecvError::Closed) => return,
                }
            }
        });
        Ok(Response::new(ReceiverStream::new(rx)))
    }

    #[instrument(skip_all, fields(joint = %r.get_ref().joint))]
    async fn get_device_config(&self, r: Request<pb::GetDeviceConfigRequest>) -> Result<Response<pb::GetDeviceConfigResponse>, Status> {
        let j = self.joint(&r.get_ref().joint)?;
        Ok(Response::new(pb::GetDeviceConfigResponse {
            ldc_config: Some(convert::ldc_to_proto(&j.link.ldc_config())),
            tank_capacitance_f: j.config.tank_capacitance_f.to_vec(),
        }))
    }

    #[instrument(skip_all, fields(joint = %r.get_ref().joint))]
    async fn set_device_config(&self, r: Request<pb::SetDeviceConfigRequest>) -> Result<Response<pb::SetDeviceConfigResponse>, Status> {
        let req = r.into_inner();
        let j = self.joint(&req.joint)?;
        let p = req.ldc_config.ok_or_else(|| ServerError::InvalidArgument("ldc_config is required".into()))?;
        let cfg = convert::ldc_from_proto(&p)?;
        j.link.reconfigure(cfg).await.map_err(ServerError::from)?;
        j.record_event("config_change", &format!("LDC1614 reconfigured: {}", serde_json::to_string(&cfg).unwrap_or_default())).await;
        Ok(Response::new(pb::SetDeviceConfigResponse { ldc_config: Some(convert::ldc_to_proto(&j.link.ldc_config())) }))
    }

    #[instrument(skip_all, fields(joint = %r.get_ref().joint))]
    async fn reconnect_device(&self, r: Request<pb::ReconnectDeviceRequest>) -> Result<Response<pb::ReconnectDeviceResponse>, Status> {
        let j = self.joint(&r.get_ref().joint)?;
        j.link.reconnect().await.map_err(ServerError::from)?;
        Ok(Response::new(pb::ReconnectDeviceResponse {}))
    }
}

/// Poses with sequence numbers in [first, last] rebuilt from the joint's run
/// logs of this epoch (at most 100 000, to bound the memory of one resume).
async fn backfill(store: &crate::store::Store, j: &JointRuntime, first: u64, last: u64) -> Result<Vec<PoseEvent>, ServerError> {
    use crate::store::record::decode_block;
    let filter = crate::store::RunFilter { joint: Some(j.config.name.clone()), ..Default::default() };
    let runs = store.list_runs(&filter, 50, None).await?;
    let mut out = Vec::new();
    let h = j.config.geometry.cable_length_m;
    // Newest runs first; sequences only mean something within this server run.
    for run in runs.iter().rev() {
        if run.started_at_us < (j.epoch as i64) {
            continue;
        }
        let calibration =
            serde_json::from_str::<Vec<String>>(&run.calibration_versions).ok().and_then(|v| v.into_iter().last()).unwrap_or_default();
        // The block holding `first` may start up to 255 sequences before it.
        let mut after = i64::try_from(first).unwrap_or(i64::MAX).saturating_sub(257);
        loop {
            let blocks = store.read_blocks(run.run_id, i64::MIN, i64::MAX, after, 16).await?;
            if blocks.is_empty() {
                break;
            }
            for (block_first, data) in blocks {
                after = block_first;
                for r in decode_block(&data).filter(|r| r.sequence >= first && r.sequence <= last) {
                    let Some(pose) = r.pose(h) else { continue };
                    out.push(PoseEvent::Pose(Arc::new(convert::logged_pose(&r, j.epoch, &pose, j.config.arm_length_m, &calibration))));
                    if out.len() >= 100_000 {
                        return Ok(out);
                    }
                }
                if block_first as u64 > last {
                    break;
                }
            }
        }
    }
    out.sort_by_key(|e| e.last_sequence());
    out.dedup_by_key(|e| e.last_sequence());
    Ok(out)
}

fn state_word(j: &JointRuntime) -> String {
    let (s, reason, _) = convert::device_state(&j.link.state().borrow());
    let name = s.as_str_name().trim_start_matches("DEVICE_STATE_").to_lowercase();
    if reason.is_empty() { name } else { format!("{name}: {reason}") }
}

/// A stream epoch for this server run: microseconds since 1970 at start.
pub fn new_epoch() -> u64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_micros() as u64).unwrap_or(1)
}
