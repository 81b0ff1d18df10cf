//! `bellows.v1.JointService`.

use std::collections::BTreeMap;
use std::future::Future;
use std::pin::Pin;
use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::task::{Context, Poll, ready};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use bellows_proto::v1 as pb;
use bellows_proto::v1::joint_service_server::JointService;
use tokio::sync::{broadcast, mpsc};
use tokio_stream::wrappers::ReceiverStream;
use tokio_util::sync::CancellationToken;
use tonic::{Request, Response, Status};
use tracing::{debug, instrument};

use super::pose_wire::PoseMessage;
use crate::convert;
use crate::error::ServerError;
use crate::joint::{JointRuntime, PoseEvent, SharedPose};

/// The service over the server's joints.
#[derive(Clone)]
pub struct JointApi {
    joints: Arc<BTreeMap<String, Arc<JointRuntime>>>,
    shutdown: CancellationToken,
    store: Option<crate::store::Store>,
    resume: ResumeBudget,
}

/// Poses read back from the run log for resumed streams and not yet sent,
/// bounded in all and per caller: a resume is read a page at a time as its
/// client consumes it, and a page takes its poses from both budgets until
/// the last of them is sent. A client that never reads holds one page.
#[derive(Clone)]
pub struct ResumeBudget {
    all: Arc<tokio::sync::Semaphore>,
    per_caller: usize,
    callers: Arc<std::sync::Mutex<std::collections::HashMap<String, Arc<tokio::sync::Semaphore>>>>,
}

use crate::config::{DEFAULT_RESUME_POSES_MAX, DEFAULT_RESUME_POSES_PER_CALLER};

impl ResumeBudget {
    /// Budgets of `all` poses in flight, and `per_caller` for each caller.
    pub fn new(all: usize, per_caller: usize) -> Self {
        ResumeBudget { all: Arc::new(tokio::sync::Semaphore::new(all)), per_caller: per_caller.min(all), callers: Arc::default() }
    }

    fn caller(&self, name: &str) -> Arc<tokio::sync::Semaphore> {
        let mut callers = self.callers.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
        Arc::clone(callers.entry(name.to_string()).or_insert_with(|| Arc::new(tokio::sync::Semaphore::new(self.per_caller))))
    }
}

impl Default for ResumeBudget {
    fn default() -> Self {
        ResumeBudget::new(DEFAULT_RESUME_POSES_MAX, DEFAULT_RESUME_POSES_PER_CALLER)
    }
}

impl JointApi {
    /// A service over `joints`; streams end when `shutdown` fires; resumes
    /// older than the ring are back-filled from `store`'s run logs.
    pub fn new(joints: Arc<BTreeMap<String, Arc<JointRuntime>>>, shutdown: CancellationToken, store: Option<crate::store::Store>) -> Self {
        JointApi { joints, shutdown, store, resume: ResumeBudget::default() }
    }

    /// The same service with the resume budgets of `budget`.
    pub fn with_resume_budget(mut self, budget: ResumeBudget) -> Self {
        self.resume = budget;
        self
    }

    fn joint(&self, name: &str) -> Result<&Arc<JointRuntime>, ServerError> {
        super::find_joint(&self.joints, name)
    }

    /// The store drive calibrations are kept in (a server without one cannot keep them).
    fn drive_store(&self) -> Result<&crate::store::Store, ServerError> {
        self.store.as_ref().ok_or_else(|| ServerError::Unavailable("this server has no store to keep IDRIVE in".into()))
    }

    /// Opens a pose stream under the request's contract, resuming from its
    /// resume point if it has one.
    #[instrument(skip_all, fields(joint = %r.get_ref().joint))]
    pub(crate) async fn open_pose_stream<M: PoseMessage>(
        &self,
        r: Request<pb::StreamPoseRequest>,
    ) -> Result<Response<PoseStream<M>>, Status> {
        let caller = crate::auth::caller_name(&r);
        let req = r.into_inner();
        let j = Arc::clone(self.joint(&req.joint)?);
        let contract = contract(&req)?;
        let mut early = None;
        // Subscribe before reading the ring, so nothing falls between the two.
        let events = j.subscribe();
        let mut backlog = Vec::new();
        let mut backfill = None;
        let mut last_sent = 0;
        if let Some(resume) = req.resume {
            let newest = j.last_sequence();
            if resume.epoch == j.epoch() && resume.last_sequence > newest {
                return Err(ServerError::InvalidArgument(format!(
                    "resume point {} is beyond the newest sequence {newest} of this epoch",
                    resume.last_sequence
                ))
                .into());
            }
            if resume.epoch != j.epoch() {
                // Another server run: nothing of the old epoch can be replayed.
                early = Some(M::gap(resume.last_sequence.saturating_add(1), u64::MAX, "server restarted (epoch changed)", 0));
            } else {
                let (oldest, from_ring) = {
                    let ring = j.ring();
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
                    // Older than the ring: from the run log where the joint
                    // was recording, read as the client consumes it; a gap
                    // elsewhere.
                    backfill = Some(match &self.store {
                        Some(store) => Backfill::new(store.clone(), &j, from, oldest, &self.resume, &caller).await?,
                        None => Backfill::empty(from, oldest),
                    });
                }
                backlog.extend(from_ring);
                last_sent = resume.last_sequence;
            }
        }
        debug!(joint = %j.config().name, ?contract, resume_from = last_sent, "pose stream opened");
        let fwd = Forwarder::new(contract, last_sent, j.subscriber_drop_counter(), Arc::clone(j.clock()));
        Ok(Response::new(PoseStream::new(fwd, events, early, backfill, backlog, self.shutdown.clone())))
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

/// `ev` as a message of kind `M`.
fn to_message<M: PoseMessage>(ev: &PoseEvent, missed: u64) -> M {
    match ev {
        PoseEvent::Pose(p) => M::pose(p, missed),
        PoseEvent::Gap { first, last, reason } => M::gap(*first, *last, reason, missed),
    }
}

/// What a subscriber's contract lets through, and what it has missed.
struct Forwarder {
    contract: Contract,
    last_sent: u64,
    missed: u64,
    counter: u64,
    next_allowed: Option<Instant>,
    /// The joint's clock, which the rate limit counts on.
    clock: bellows_device::clock::SharedClock,
    drops: Arc<std::sync::atomic::AtomicU64>,
}

impl Forwarder {
    /// A subscriber under `contract` that has had everything up to
    /// `last_sent`, counting its drops into the joint's `drops`.
    fn new(
        contract: Contract,
        last_sent: u64,
        drops: Arc<std::sync::atomic::AtomicU64>,
        clock: bellows_device::clock::SharedClock,
    ) -> Self {
        Forwarder { contract, last_sent, missed: 0, counter: 0, next_allowed: None, drops, clock }
    }

    /// Counts `n` poses as missed by this subscriber.
    fn miss(&mut self, n: u64) {
        self.missed += n;
        self.drops.fetch_add(n, Ordering::Relaxed);
    }

    /// The next event for this subscriber, honouring latest-only and the queue bound.
    fn take(&mut self, events: &mut broadcast::Receiver<PoseEvent>, first: PoseEvent) -> PoseEvent {
        let mut ev = first;
        // Anything beyond the allowed backlog is dropped, oldest first.
        let allowed = if self.contract.latest_only { 0 } else { self.contract.depth };
        while events.len() > allowed {
            match events.try_recv() {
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
            let now = self.clock.now();
            if self.next_allowed.is_some_and(|t| now < t) {
                return false;
            }
            self.next_allowed = Some(now + iv);
        }
        true
    }

    /// The message for `ev`, if this subscriber is to get it.
    fn admit<M: PoseMessage>(&mut self, ev: &PoseEvent) -> Option<M> {
        if ev.last_sequence() <= self.last_sent {
            return None; // already sent from the ring
        }
        if !self.wanted(ev) {
            return None;
        }
        let msg = to_message(ev, self.missed);
        self.missed = 0;
        self.last_sent = ev.last_sequence();
        Some(msg)
    }
}

type Received = (Result<PoseEvent, broadcast::error::RecvError>, broadcast::Receiver<PoseEvent>);

async fn receive(mut events: broadcast::Receiver<PoseEvent>) -> Received {
    (events.recv().await, events)
}

/// One subscriber's pose stream: the backlog it resumed with, then the
/// joint's events under its contract, until the server shuts down.
///
/// It is polled in place by the HTTP/2 stream's own task rather than fed by
/// a task of its own through a channel: that would cost every pose, for
/// every subscriber, one more wake-up, task poll and queue push and pop.
/// hyper polls a response body only while the
/// stream's flow-control window has room, so a stuck client holds nothing
/// back: its events age out of the broadcast and are counted as missed.
pub struct PoseStream<M> {
    fwd: Forwarder,
    /// Sent before anything else, outside the contract: the news that a resume point is of another epoch.
    early: Option<M>,
    /// The run log's part of a resume, read a page at a time, then the ring's.
    backfill: BackfillState,
    /// The page being sent, with the budget it holds until its last pose is out.
    page: (std::collections::VecDeque<PoseEvent>, Option<PagePermits>),
    backlog: std::collections::VecDeque<PoseEvent>,
    /// The pending receive; it owns the receiver and gives it back with each event.
    recv: tokio_util::sync::ReusableBoxFuture<'static, Received>,
    shutdown: Pin<Box<tokio_util::sync::WaitForCancellationFutureOwned>>,
    done: bool,
}

impl<M: PoseMessage> PoseStream<M> {
    fn new(
        fwd: Forwarder,
        events: broadcast::Receiver<PoseEvent>,
        early: Option<M>,
        backfill: Option<Backfill>,
        backlog: Vec<PoseEvent>,
        shutdown: CancellationToken,
    ) -> Self {
        PoseStream {
            fwd,
            early,
            backfill: match backfill {
                Some(b) => BackfillState::Idle(Box::new(b)),
                None => BackfillState::Done,
            },
            page: (std::collections::VecDeque::new(), None),
            backlog: backlog.into(),
            recv: tokio_util::sync::ReusableBoxFuture::new(receive(events)),
            shutdown: Box::pin(shutdown.cancelled_owned()),
            done: false,
        }
    }
}

impl<M: PoseMessage + Unpin> tokio_stream::Stream for PoseStream<M> {
    type Item = Result<M, Status>;

    fn poll_next(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<Option<Self::Item>> {
        let this = self.get_mut();
        if this.done {
            return Poll::Ready(None);
        }
        if this.shutdown.as_mut().poll(cx).is_ready() {
            this.done = true;
            return Poll::Ready(Some(Err(Status::unavailable("server shutting down"))));
        }
        if let Some(msg) = this.early.take() {
            return Poll::Ready(Some(Ok(msg)));
        }
        loop {
            while let Some(ev) = this.page.0.pop_front() {
                if let Some(msg) = this.fwd.admit(&ev) {
                    return Poll::Ready(Some(Ok(msg)));
                }
            }
            // The page is out: its budget goes back before the next is read.
            this.page.1 = None;
            match std::mem::replace(&mut this.backfill, BackfillState::Done) {
                BackfillState::Done => break,
                BackfillState::Idle(b) => {
                    // On a task of its own: the body that polls this stream
                    // may stop polling it at any moment (a full flow-control
                    // window), and a read left half-done there would hold
                    // one of the store's few connections for ever.
                    // The task ends with the stream: one whose client left
                    // while its page waited for budget must not wait on.
                    let (mut tx, rx) = tokio::sync::oneshot::channel();
                    tokio::spawn(async move {
                        tokio::select! {
                            page = b.next_page() => { let _ = tx.send(page); }
                            () = tx.closed() => {}
                        }
                    });
                    this.backfill = BackfillState::Reading(rx);
                }
                BackfillState::Reading(f) => this.backfill = BackfillState::Reading(f),
            }
            let BackfillState::Reading(f) = &mut this.backfill else { break };
            match ready!(Pin::new(f).poll(cx)).unwrap_or_else(|_| Err(closed())) {
                Ok(Some((b, events, permits))) => {
                    this.page = (events.into(), permits);
                    this.backfill = BackfillState::Idle(b);
                }
                Ok(None) => this.backfill = BackfillState::Done,
                Err(e) => {
                    this.done = true;
                    this.backfill = BackfillState::Done;
                    return Poll::Ready(Some(Err(e.into())));
                }
            }
        }
        while let Some(ev) = this.backlog.pop_front() {
            if let Some(msg) = this.fwd.admit(&ev) {
                return Poll::Ready(Some(Ok(msg)));
            }
        }
        loop {
            let (result, mut events) = ready!(this.recv.poll(cx));
            let msg = match result {
                Ok(ev) => {
                    let ev = this.fwd.take(&mut events, ev);
                    this.fwd.admit(&ev)
                }
                Err(broadcast::error::RecvError::Lagged(n)) => {
                    this.fwd.miss(n);
                    None
                }
                Err(broadcast::error::RecvError::Closed) => {
                    this.done = true;
                    return Poll::Ready(None);
                }
            };
            this.recv.set(receive(events));
            if let Some(msg) = msg {
                return Poll::Ready(Some(Ok(msg)));
            }
        }
    }
}

#[tonic::async_trait]
impl JointService for JointApi {
    #[instrument(skip_all)]
    async fn list_joints(&self, _r: Request<pb::ListJointsRequest>) -> Result<Response<pb::ListJointsResponse>, Status> {
        Ok(Response::new(pb::ListJointsResponse { joints: self.joints.values().map(|j| convert::joint_to_proto(j)).collect() }))
    }

    #[instrument(skip_all, fields(joint = %r.get_ref().joint))]
    async fn get_joint(&self, r: Request<pb::GetJointRequest>) -> Result<Response<pb::GetJointResponse>, Status> {
        let j = self.joint(&r.get_ref().joint)?;
        Ok(Response::new(pb::GetJointResponse { joint: Some(convert::joint_to_proto(j)) }))
    }

    #[instrument(skip_all, fields(joint = %r.get_ref().joint))]
    async fn get_pose(&self, r: Request<pb::GetPoseRequest>) -> Result<Response<pb::GetPoseResponse>, Status> {
        let j = self.joint(&r.get_ref().joint)?;
        let pose = j.latest().borrow().clone();
        match pose {
            Some(p) => Ok(Response::new(pb::GetPoseResponse { pose: Some(p.pose().clone()) })),
            None => {
                Err(ServerError::Unavailable(format!("joint {} has no estimate yet (device {})", j.config().name, state_word(j))).into())
            }
        }
    }

    type StreamPoseStream = PoseStream<pb::StreamPoseResponse>;

    /// Over the network StreamPose is served by `pose_wire::JointServer`
    /// from the same stream code; this is the generated trait's way in.
    async fn stream_pose(&self, r: Request<pb::StreamPoseRequest>) -> Result<Response<Self::StreamPoseStream>, Status> {
        self.open_pose_stream(r).await
    }

    type StreamRawStream = ReceiverStream<Result<pb::StreamRawResponse, Status>>;

    #[instrument(skip_all, fields(joint = %r.get_ref().joint))]
    async fn stream_raw(&self, r: Request<pb::StreamRawRequest>) -> Result<Response<Self::StreamRawStream>, Status> {
        let req = r.into_inner();
        let j = Arc::clone(self.joint(&req.joint)?);
        let decimation = u64::from(req.decimation.max(1));
        let (tx, rx) = mpsc::channel(DEFAULT_QUEUE_DEPTH as usize);
        let mut raw = j.subscribe_raw();
        let shutdown = self.shutdown.clone();
        // Wall time at the link's epoch, which sample times count from.
        let base = j.clock().wall() - j.clock().since(j.link().epoch());
        let epoch = j.epoch();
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
            ldc_config: Some(convert::ldc_to_proto(&j.link().ldc_config())),
            tank_capacitance_f: j.config().tank_capacitance_f.to_vec(),
            drive_calibration: j.drive_calibration().as_ref().map(crate::convert::drive_to_proto),
            i2c_address: u32::from(j.config().i2c_address),
        }))
    }

    #[instrument(skip_all, fields(joint = %r.get_ref().joint))]
    async fn set_device_config(&self, r: Request<pb::SetDeviceConfigRequest>) -> Result<Response<pb::SetDeviceConfigResponse>, Status> {
        let caller = crate::auth::caller_name(&r);
        let req = r.into_inner();
        let j = self.joint(&req.joint)?;
        let p = req.ldc_config.ok_or_else(|| ServerError::InvalidArgument("ldc_config is required".into()))?;
        let cfg = convert::ldc_from_proto(&p)?;
        // A new IDRIVE or clock source moves the estimate: never under a
        // controller acting on it. The lease, as CalibrateDrive takes it,
        // refuses while a session holds the joint, with the same message.
        let lease = j.control().acquire(&j.config().name, &format!("device configuration by {caller}"))?;
        let _guard = crate::joint::drive::LeaseGuard { j, session: lease.session };
        let before = j.link().ldc_config().channels.map(|c| c.idrive);
        let idrive = cfg.channels.map(|c| c.idrive);
        // A new IDRIVE is a drive calibration made by hand: stored before it is
        // applied, so that the codes in force are always the stored ones.
        let manual = (idrive != before).then(|| crate::drive::record(idrive, crate::store::DriveMethod::Manual, j.now_us()));
        if let Some(d) = &manual {
            self.drive_store()?.save_drive_calibration(&j.config().name, d, &caller).await.map_err(ServerError::from)?;
        }
        j.link().reconfigure(cfg).await.map_err(ServerError::from)?;
        if manual.is_some() {
            j.set_drive_calibration(manual);
        }
        j.record_event("config_change", &format!("LDC1614 reconfigured: {}", serde_json::to_string(&cfg).unwrap_or_default())).await;
        Ok(Response::new(pb::SetDeviceConfigResponse { ldc_config: Some(convert::ldc_to_proto(&j.link().ldc_config())) }))
    }

    #[instrument(skip_all, fields(joint = %r.get_ref().joint))]
    async fn calibrate_drive(&self, r: Request<pb::CalibrateDriveRequest>) -> Result<Response<pb::CalibrateDriveResponse>, Status> {
        let caller = crate::auth::caller_name(&r);
        let req = r.into_inner();
        let j = self.joint(&req.joint)?;
        let store = self.drive_store()?;
        let timeout = convert::bounded_duration(
            &req.straight_timeout,
            "straight_timeout",
            crate::drive::DEFAULT_STRAIGHT_TIMEOUT,
            (0.0, crate::drive::MAX_STRAIGHT_TIMEOUT.as_secs_f64()),
        )?;
        let (d, straight) = crate::joint::drive::calibrate(j, store, &caller, timeout).await?;
        Ok(Response::new(pb::CalibrateDriveResponse {
            drive_calibration: Some(crate::convert::drive_to_proto(&d)),
            bend_deg: straight.bend_rad().map(f64::to_degrees),
            straight_by: straight.source().to_string(),
        }))
    }

    #[instrument(skip_all, fields(joint = %r.get_ref().joint))]
    async fn reconnect_device(&self, r: Request<pb::ReconnectDeviceRequest>) -> Result<Response<pb::ReconnectDeviceResponse>, Status> {
        let j = self.joint(&r.get_ref().joint)?;
        j.link().reconnect().await.map_err(ServerError::from)?;
        Ok(Response::new(pb::ReconnectDeviceResponse {}))
    }

    #[instrument(skip_all, fields(joint = %r.get_ref().joint, addr = r.get_ref().addr))]
    async fn read_register(&self, r: Request<pb::ReadRegisterRequest>) -> Result<Response<pb::ReadRegisterResponse>, Status> {
        let req = r.into_inner();
        let j = self.joint(&req.joint)?;
        let addr = register_address(req.addr)?;
        let value = j.link().read_register(addr).await.map_err(ServerError::from)?;
        Ok(Response::new(pb::ReadRegisterResponse { value: u32::from(value) }))
    }

    #[instrument(skip_all, fields(joint = %r.get_ref().joint, addr = r.get_ref().addr))]
    async fn write_register(&self, r: Request<pb::WriteRegisterRequest>) -> Result<Response<pb::WriteRegisterResponse>, Status> {
        let caller = crate::auth::caller_name(&r);
        let req = r.into_inner();
        let j = self.joint(&req.joint)?;
        let addr = register_address(req.addr)?;
        let value = u16::try_from(req.value)
            .map_err(|_| ServerError::InvalidArgument(format!("value {:#x} is not a 16-bit register value", req.value)))?;
        let name = &j.config().name;
        let lease = j.control().acquire(name, &format!("register write by {caller}"))?;
        let _guard = crate::joint::drive::LeaseGuard { j, session: lease.session };
        j.link().write_register(addr, value).await.map_err(ServerError::from)?;
        let reg_name = bellows_device::ldc1614::registers::name(addr).unwrap_or("?");
        j.record_event("register_write", &format!("{reg_name} ({addr:#04x}) = {value:#06x} by {caller}")).await;
        tracing::info!(joint = %name, register = reg_name, value = format_args!("{value:#06x}"), by = %caller, "LDC1614 register written");
        Ok(Response::new(pb::WriteRegisterResponse {}))
    }

    #[instrument(skip_all, fields(joint = %r.get_ref().joint))]
    async fn get_dac(&self, r: Request<pb::GetDacRequest>) -> Result<Response<pb::GetDacResponse>, Status> {
        let j = self.joint(&r.get_ref().joint)?;
        let d = j.link().read_dac().await.map_err(ServerError::from)?;
        Ok(Response::new(pb::GetDacResponse { dac: Some(convert::dac_to_proto(&d)) }))
    }

    #[instrument(skip_all, fields(joint = %r.get_ref().joint))]
    async fn persist_dac_safe(&self, r: Request<pb::PersistDacSafeRequest>) -> Result<Response<pb::PersistDacSafeResponse>, Status> {
        let caller = crate::auth::caller_name(&r);
        let j = self.joint(&r.get_ref().joint)?;
        let name = &j.config().name;
        let lease = j.control().acquire(name, &format!("DAC EEPROM write by {caller}"))?;
        let _guard = crate::joint::drive::LeaseGuard { j, session: lease.session };
        let d = j.link().persist_dac_safe().await.map_err(ServerError::from)?;
        j.control().set_commanded([0.0; 4]);
        j.record_event("dac_persisted", &format!("the DAC's EEPROM now powers up vented, by {caller}")).await;
        Ok(Response::new(pb::PersistDacSafeResponse { dac: Some(convert::dac_to_proto(&d)) }))
    }

    #[instrument(skip_all, fields(joint = %r.get_ref().joint))]
    async fn self_test(&self, r: Request<pb::SelfTestRequest>) -> Result<Response<pb::SelfTestResponse>, Status> {
        let caller = crate::auth::caller_name(&r);
        let req = r.into_inner();
        let j = self.joint(&req.joint)?;
        let checks = crate::selftest::run(j, &caller, req.air_on_ok).await?;
        let ok = checks.iter().all(|c| c.ok);
        Ok(Response::new(pb::SelfTestResponse {
            ok,
            checks: checks
                .into_iter()
                .map(|c| pb::SelfTestCheck { name: c.name.to_string(), ok: c.ok, detail: c.detail, skipped: c.skipped })
                .collect(),
        }))
    }
}

/// An LDC1614 register address from a request: one the chip has.
fn register_address(addr: u32) -> Result<u8, ServerError> {
    u8::try_from(addr)
        .ok()
        .filter(|a| bellows_device::ldc1614::registers::name(*a).is_some())
        .ok_or_else(|| ServerError::InvalidArgument(format!("the LDC1614 has no register {addr:#x} (DS-A §7.6)")))
}

/// Blocks of the run log read per page of a resume: 256 poses, so that a
/// stream whose client never reads holds little.
const BACKFILL_PAGE_BLOCKS: i64 = 1;

/// A page of a resume: what is left to read, the page's events, and the budget they hold.
type Page = (Box<Backfill>, Vec<PoseEvent>, Option<PagePermits>);

/// Budget a page holds until its last pose is sent.
struct PagePermits {
    _all: tokio::sync::OwnedSemaphorePermit,
    _caller: tokio::sync::OwnedSemaphorePermit,
}

/// Where a stream's read of the run log stands.
enum BackfillState {
    /// Between pages.
    Idle(Box<Backfill>),
    /// A page being read (or waiting for budget) on a task of its own.
    Reading(tokio::sync::oneshot::Receiver<Result<Option<Page>, ServerError>>),
    /// Nothing more from the log.
    Done,
}

/// The run log's part of a resume: poses of sequences [next, end) of this
/// epoch, rebuilt from the runs recorded in it, a page at a time, with gaps
/// where no run holds them.
struct Backfill {
    store: Option<crate::store::Store>,
    epoch: u64,
    h_m: f64,
    arm_length_m: Option<f64>,
    /// The runs of this epoch, oldest first: (id, calibration).
    runs: std::collections::VecDeque<(i64, u32)>,
    /// The read position in the first of `runs`.
    after: i64,
    /// The next sequence to send, and the first the ring holds.
    next: u64,
    end: u64,
    budget: Option<(Arc<tokio::sync::Semaphore>, Arc<tokio::sync::Semaphore>)>,
}

impl Backfill {
    async fn new(
        store: crate::store::Store,
        j: &JointRuntime,
        first: u64,
        end: u64,
        budget: &ResumeBudget,
        caller: &str,
    ) -> Result<Self, ServerError> {
        let filter = crate::store::RunFilter { joint: Some(j.config().name.clone()), ..Default::default() };
        let listed = store.list_runs(&filter, 50, None).await?;
        // Sequences only mean something within this server run.
        let runs = listed
            .iter()
            .rev()
            .filter(|r| r.started_at_us >= j.started_us())
            .map(|r| (r.run_id, r.calibrations().last().copied().unwrap_or(0)))
            .collect();
        Ok(Backfill {
            store: Some(store),
            epoch: j.epoch(),
            h_m: j.config().geometry.cable_length_m,
            arm_length_m: j.config().arm_length_m,
            runs,
            // The block holding `first` may start up to 255 sequences before it.
            after: i64::try_from(first).unwrap_or(i64::MAX).saturating_sub(257),
            next: first,
            end,
            budget: Some((Arc::clone(&budget.all), budget.caller(caller))),
        })
    }

    /// Only the gap: no store to read from.
    fn empty(first: u64, end: u64) -> Self {
        Backfill { store: None, epoch: 0, h_m: 0.0, arm_length_m: None, runs: Default::default(), after: 0, next: first, end, budget: None }
    }

    fn gap(&mut self, to: u64) -> PoseEvent {
        let g = PoseEvent::Gap { first: self.next, last: to - 1, reason: "not in the in-memory ring or a run log" };
        self.next = to;
        g
    }

    /// The next page: its events and the budget it holds; `None` once done.
    async fn next_page(mut self: Box<Self>) -> Result<Option<Page>, ServerError> {
        let page = u32::try_from(BACKFILL_PAGE_BLOCKS * 256).unwrap_or(u32::MAX);
        loop {
            if self.next >= self.end {
                return Ok(None);
            }
            let (Some(store), Some(&(run, calibration))) = (self.store.clone(), self.runs.front()) else {
                let end = self.end;
                let g = self.gap(end);
                return Ok(Some((self, vec![g], None)));
            };
            // Budget first, so that nothing is decoded that could not be held.
            let permits = match &self.budget {
                Some((all, caller)) => {
                    let caller = Arc::clone(caller).acquire_many_owned(page).await.map_err(|_| closed())?;
                    let all = Arc::clone(all).acquire_many_owned(page).await.map_err(|_| closed())?;
                    Some(PagePermits { _all: all, _caller: caller })
                }
                None => None,
            };
            let records = store.read_records(run, i64::MIN, i64::MAX, &mut self.after, BACKFILL_PAGE_BLOCKS).await?;
            let mut out = Vec::new();
            match records {
                None => {
                    // This run is read; the next starts from its first block.
                    self.runs.pop_front();
                    self.after = i64::MIN;
                }
                Some(records) => {
                    for r in &records {
                        if r.sequence < self.next || r.sequence >= self.end {
                            continue;
                        }
                        let replay = crate::sample::ReplayContext {
                            epoch: self.epoch,
                            shape: crate::sample::JointShape { h_m: self.h_m, arm_length_m: self.arm_length_m },
                            fallback_calibration: calibration,
                        };
                        let Some(pose) = SharedPose::judged(crate::sample::JudgedSample::from_record(*r, &replay)) else { continue };
                        if r.sequence > self.next {
                            out.push(self.gap(r.sequence));
                        }
                        out.push(PoseEvent::Pose(Arc::new(pose)));
                        self.next = r.sequence + 1;
                    }
                    // The page's block starts past the end: no later block of this run holds one.
                    if self.after >= 0 && self.after as u64 >= self.end {
                        self.runs.pop_front();
                        self.after = i64::MIN;
                    }
                }
            }
            if !out.is_empty() {
                return Ok(Some((self, out, permits)));
            }
        }
    }
}

fn closed() -> ServerError {
    ServerError::Unavailable("the server is shutting down".into())
}

fn state_word(j: &JointRuntime) -> String {
    let (s, reason, _) = convert::device_state(&j.link().state().borrow());
    let name = s.as_str_name().trim_start_matches("DEVICE_STATE_").to_lowercase();
    if reason.is_empty() { name } else { format!("{name}: {reason}") }
}

/// A stream epoch for this server run: microseconds since 1970 at start.
pub fn new_epoch() -> u64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_micros() as u64).unwrap_or(1)
}

#[cfg(test)]
mod tests {
    use tokio_stream::StreamExt;

    use super::*;

    fn pose(sequence: u64) -> PoseEvent {
        PoseEvent::Pose(Arc::new(SharedPose::new(pb::Pose { sequence, ..Default::default() })))
    }

    /// Publishes the poses `seqs` on the joint's events.
    fn send(tx: &broadcast::Sender<PoseEvent>, seqs: impl IntoIterator<Item = u64>) {
        for q in seqs {
            tx.send(pose(q)).expect("subscribed");
        }
    }

    /// Publishes a gap of `first..=last`.
    fn send_gap(tx: &broadcast::Sender<PoseEvent>, first: u64, last: u64) {
        tx.send(PoseEvent::Gap { first, last, reason: "test" }).expect("subscribed");
    }

    /// A stream under `req`'s contract, with the sender of its joint's events.
    fn open(
        req: pb::StreamPoseRequest,
        capacity: usize,
        last_sent: u64,
        backlog: Vec<PoseEvent>,
    ) -> (broadcast::Sender<PoseEvent>, PoseStream<pb::StreamPoseResponse>, CancellationToken, Arc<std::sync::atomic::AtomicU64>) {
        let (tx, rx) = broadcast::channel(capacity);
        let drops = Arc::default();
        let fwd = Forwarder::new(contract(&req).expect("a valid contract"), last_sent, Arc::clone(&drops), bellows_device::clock::real());
        let shutdown = CancellationToken::new();
        (tx, PoseStream::new(fwd, rx, None, None, backlog, shutdown.clone()), shutdown, drops)
    }

    /// The next message as (pose sequence or gap's last, missed, is a gap).
    async fn next(s: &mut PoseStream<pb::StreamPoseResponse>) -> (u64, u64, bool) {
        let m = tokio::time::timeout(Duration::from_secs(5), s.next()).await.expect("a message in time").expect("open").expect("ok");
        match m.event {
            Some(pb::stream_pose_response::Event::Pose(p)) => (p.sequence, m.missed, false),
            Some(pb::stream_pose_response::Event::Gap(g)) => (g.last_sequence, m.missed, true),
            None => panic!("an empty message"),
        }
    }

    fn queue(depth: u32) -> pb::StreamPoseRequest {
        pb::StreamPoseRequest { policy: pb::DeliveryPolicy::Queue as i32, queue_depth: depth, ..Default::default() }
    }

    #[tokio::test]
    async fn a_full_queue_drops_the_oldest_and_says_how_many() {
        let (tx, mut s, _stop, drops) = open(queue(3), 64, 0, Vec::new());
        send(&tx, 1..=10);
        assert_eq!(next(&mut s).await, (7, 6, false), "three may wait: 1 to 6 are dropped");
        assert_eq!(next(&mut s).await, (8, 0, false));
        assert_eq!(next(&mut s).await, (9, 0, false));
        assert_eq!(next(&mut s).await, (10, 0, false));
        assert_eq!(drops.load(Ordering::Relaxed), 6, "the joint's counter of subscriber drops");
    }

    #[tokio::test]
    async fn latest_only_sends_the_newest() {
        let req = pb::StreamPoseRequest { policy: pb::DeliveryPolicy::LatestOnly as i32, ..Default::default() };
        let (tx, mut s, _stop, _) = open(req, 64, 0, Vec::new());
        send(&tx, 1..=5);
        assert_eq!(next(&mut s).await, (5, 4, false));
        send(&tx, [6]);
        assert_eq!(next(&mut s).await, (6, 0, false));
    }

    #[tokio::test]
    async fn falling_behind_the_broadcast_counts_as_missed() {
        let (tx, mut s, _stop, _) = open(queue(1000), 4, 0, Vec::new());
        send(&tx, 1..=10);
        // The broadcast keeps four: 1 to 6 were overwritten before this subscriber read them.
        assert_eq!(next(&mut s).await, (7, 6, false));
        assert_eq!(next(&mut s).await, (8, 0, false));
    }

    #[tokio::test]
    async fn decimation_thins_poses_without_calling_them_missed_and_gaps_always_pass() {
        let req = pb::StreamPoseRequest { decimation: 3, ..queue(100) };
        let (tx, mut s, _stop, drops) = open(req, 64, 0, Vec::new());
        send(&tx, 1..=7);
        send_gap(&tx, 8, 9);
        assert_eq!(next(&mut s).await, (1, 0, false));
        assert_eq!(next(&mut s).await, (4, 0, false));
        assert_eq!(next(&mut s).await, (7, 0, false));
        assert_eq!(next(&mut s).await, (9, 0, true));
        assert_eq!(drops.load(Ordering::Relaxed), 0);
    }

    #[tokio::test]
    async fn a_rate_limit_lets_a_burst_yield_its_first_and_gaps_still_pass() {
        // At most one pose a second.
        let req = pb::StreamPoseRequest { max_rate_hz: 1.0, ..queue(100) };
        let (tx, mut s, _stop, _) = open(req, 64, 0, Vec::new());
        send(&tx, 1..=5);
        send_gap(&tx, 6, 6);
        assert_eq!(next(&mut s).await, (1, 0, false));
        assert_eq!(next(&mut s).await, (6, 0, true));
    }

    #[tokio::test]
    async fn a_resume_sends_the_backlog_then_live_poses_without_repeating_any() {
        // Resumed after 2; the ring gave 3 to 5, and 4 and 5 also arrive live.
        let (tx, mut s, _stop, _) = open(queue(100), 64, 2, vec![pose(3), pose(4), pose(5)]);
        send(&tx, 4..=6);
        for q in 3..=6 {
            assert_eq!(next(&mut s).await, (q, 0, false));
        }
    }

    #[tokio::test]
    async fn an_epoch_gap_comes_first_and_does_not_hold_back_what_follows() {
        let (tx, rx) = broadcast::channel(16);
        let fwd = Forwarder::new(contract(&queue(10)).expect("valid"), 0, Arc::default(), bellows_device::clock::real());
        let early = <pb::StreamPoseResponse as PoseMessage>::gap(41, u64::MAX, "server restarted (epoch changed)", 0);
        let mut s = PoseStream::new(fwd, rx, Some(early), None, Vec::new(), CancellationToken::new());
        send(&tx, [1]);
        assert_eq!(next(&mut s).await, (u64::MAX, 0, true));
        assert_eq!(next(&mut s).await, (1, 0, false));
    }

    #[tokio::test]
    async fn shutdown_ends_the_stream_with_unavailable() {
        let (_tx, mut s, stop, _) = open(queue(10), 16, 0, Vec::new());
        stop.cancel();
        let status = s.next().await.expect("a last message").expect_err("a status");
        assert_eq!(status.code(), tonic::Code::Unavailable);
        assert!(s.next().await.is_none());
    }

    #[tokio::test]
    async fn the_stream_ends_when_the_joint_goes() {
        let (tx, mut s, _stop, _) = open(queue(10), 16, 0, Vec::new());
        send(&tx, [1]);
        drop(tx);
        assert_eq!(next(&mut s).await, (1, 0, false));
        assert!(s.next().await.is_none());
    }
}
