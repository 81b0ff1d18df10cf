//! `bellows.v1.ControlService`: sessions with a lease and a deadman, open-loop
//! pressures, Stop, and the controller configuration.
//!
//! Each session runs on a thread of its own (with a single-threaded runtime),
//! so pose streaming, the run writer and other joints never delay a tick.
//! Ticks are timed in two stages: an async sleep to 3 ms before the tick
//! (during which client messages are read), then a blocking sleep to the
//! tick itself, because the async timer's 1 ms granularity would otherwise
//! make every tick up to a millisecond late.

use bellows_device::clock::Clock;
use std::collections::BTreeMap;
use std::sync::Arc;
use std::time::{Duration, Instant};

use bellows_model::control::Controller;
use bellows_model::kinematics::Bend;
use bellows_proto::v1 as pb;
use bellows_proto::v1::control_service_server::ControlService;
use tokio::sync::mpsc;
use tokio_stream::StreamExt;
use tokio_stream::wrappers::ReceiverStream;
use tonic::{Request, Response, Status, Streaming};
use tracing::{info, instrument, warn};

use crate::auth::caller_name as caller;
use crate::control::{ControlRecord, ControlSettings, Lease, MicrosHistogram, RuntimeBeat, TimingSummary};
use crate::convert::{self, timestamp};
use crate::error::ServerError;
use crate::joint::JointRuntime;
use crate::recording::{start_recording, stop_recording};
use crate::store::writer::Writer;
use crate::store::{RunState, Store};

/// The largest whole-joint bend a setpoint may ask for: the joint's range (Section II).
const MAX_SETPOINT_RAD: f64 = std::f64::consts::FRAC_PI_2;

/// How long a client has to send `open` after the stream starts.
const OPEN_TIMEOUT: Duration = Duration::from_secs(5);

/// How long before a tick the async sleep ends and the precise one begins.
const COARSE_MARGIN: Duration = Duration::from_millis(3);

/// Ticks buffered for a slow client before they are dropped (and counted).
const TICK_BUFFER: usize = 256;

/// The control service.
#[derive(Clone)]
pub struct ControlApi {
    joints: Arc<BTreeMap<String, Arc<JointRuntime>>>,
    store: Store,
    writer: Writer,
    beat: RuntimeBeat,
}

/// What a session's setpoints are checked against: the joint's range, and,
/// under inductance feedback, what the active calibration can read.
#[derive(Debug, Clone)]
struct Reach {
    /// `None` under IMU feedback, where the calibration does not judge the pose.
    calibrated: Option<(u32, bellows_model::estimator::CalibratedReach)>,
}

impl Reach {
    fn of(j: &JointRuntime, source: Source) -> Result<Reach, ServerError> {
        if source == Source::Imu {
            return Ok(Reach { calibrated: None });
        }
        let cal = j.calibration().clone();
        let reach = bellows_model::estimator::CalibratedReach::of(&cal.calibration, &j.config().geometry)?;
        Ok(Reach { calibrated: Some((cal.version, reach)) })
    }

    /// Checks a setpoint from a client: the joint's range, then the
    /// calibration's. A setpoint the calibration cannot read would be held
    /// and then abandoned as a sensor fault once the joint got there; it is
    /// refused before the joint moves, in the request's unit (radians).
    fn setpoint(&self, s: &pb::Setpoint) -> Result<Bend, ServerError> {
        let b = setpoint(s)?;
        if let Some((version, reach)) = &self.calibrated
            && !reach.contains(b)
        {
            let phi = b.phi_rad();
            return Err(ServerError::InvalidArgument(format!(
                "setpoint ({:.3}, {:.3}) rad bends {:.3} rad toward φ = {phi:.3} rad, beyond what calibration {version} reads there \
                 ({:.3} rad, the range it was fitted on); capture a calibration over a wider range, or use IMU feedback",
                s.u_rad,
                s.v_rad,
                b.theta_rad(),
                reach.theta_max_rad(phi)
            )));
        }
        Ok(b)
    }
}

/// Checks a setpoint from a client against the joint's range.
fn setpoint(s: &pb::Setpoint) -> Result<Bend, ServerError> {
    let b = Bend::new(s.u_rad, s.v_rad).map_err(|e| ServerError::InvalidArgument(format!("setpoint: {e}")))?;
    if b.theta_rad() > MAX_SETPOINT_RAD {
        return Err(ServerError::InvalidArgument(format!(
            "setpoint ({:.3}, {:.3}) rad bends {:.1}°, beyond the joint's ±90° range",
            s.u_rad,
            s.v_rad,
            b.theta_rad().to_degrees()
        )));
    }
    Ok(b)
}

/// The session's setpoint: fixed, or a timed trajectory.
#[derive(Debug, Clone)]
enum Target {
    Fixed(Bend),
    Trajectory { start: Instant, points: Vec<(Duration, Bend)> },
}

impl Target {
    fn at(&self, now: Instant) -> Bend {
        match self {
            Target::Fixed(b) => *b,
            Target::Trajectory { start, points } => {
                let t = now.saturating_duration_since(*start);
                points.iter().rev().find(|(at, _)| *at <= t).or(points.first()).map_or(Bend::STRAIGHT, |(_, b)| *b)
            }
        }
    }

    fn from_trajectory(t: &pb::Trajectory, now: Instant, reach: &Reach) -> Result<Target, ServerError> {
        if t.points.is_empty() || t.points.len() > 100_000 {
            return Err(ServerError::InvalidArgument("a trajectory needs 1 to 100 000 points".into()));
        }
        let mut points = Vec::with_capacity(t.points.len());
        for (i, p) in t.points.iter().enumerate() {
            let at = p.at.as_ref().ok_or_else(|| ServerError::InvalidArgument(format!("trajectory point {i} has no time")))?;
            if at.seconds < 0 || at.nanos < 0 {
                return Err(ServerError::InvalidArgument(format!("trajectory point {i} has a negative time")));
            }
            let at = Duration::new(at.seconds as u64, at.nanos.clamp(0, 999_999_999) as u32);
            if points.last().is_some_and(|(prev, _): &(Duration, Bend)| *prev > at) {
                return Err(ServerError::InvalidArgument(format!("trajectory point {i} is earlier than the one before")));
            }
            let sp = p.setpoint.as_ref().ok_or_else(|| ServerError::InvalidArgument(format!("trajectory point {i} has no setpoint")))?;
            points.push((at, reach.setpoint(sp).map_err(|e| ServerError::InvalidArgument(format!("trajectory point {i}: {e}")))?));
        }
        Ok(Target::Trajectory { start: now, points })
    }
}

/// Feedback chosen for a session.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Source {
    Inductance,
    Imu,
}

impl ControlApi {
    /// The service; `beat` is the heartbeat of the runtime that serves its
    /// connections, for telling a client's silence from the server's.
    pub fn new(joints: Arc<BTreeMap<String, Arc<JointRuntime>>>, store: Store, writer: Writer, beat: RuntimeBeat) -> Self {
        ControlApi { joints, store, writer, beat }
    }

    fn joint(&self, name: &str) -> Result<&Arc<JointRuntime>, ServerError> {
        super::find_joint(&self.joints, name)
    }

    /// Ends every session (server shutdown): each puts its joint in the safe
    /// state and ends its run.
    pub async fn stop_all(&self) {
        for j in self.joints.values() {
            j.control().stop_session("server shutdown");
        }
        for j in self.joints.values() {
            wait_released(j, Duration::from_secs(2)).await;
        }
    }
}

/// Waits until `j`'s lease is free, at most `limit`.
async fn wait_released(j: &JointRuntime, limit: Duration) {
    j.control().released(limit).await;
}

#[tonic::async_trait]
impl ControlService for ControlApi {
    type ControlStream = ReceiverStream<Result<pb::ControlResponse, Status>>;

    #[instrument(skip_all)]
    async fn control(&self, r: Request<Streaming<pb::ControlRequest>>) -> Result<Response<Self::ControlStream>, Status> {
        let who = caller(&r);
        let mut inbound = r.into_inner();
        let first = tokio::time::timeout(OPEN_TIMEOUT, inbound.message())
            .await
            .map_err(|_| ServerError::InvalidArgument("the first message must open a session, within 5 s".into()))??
            .ok_or_else(|| ServerError::InvalidArgument("the stream closed before opening a session".into()))?;
        let Some(pb::control_request::Command::Open(open)) = first.command else {
            return Err(ServerError::InvalidArgument("the first message of a Control stream must be `open`".into()).into());
        };
        let j = Arc::clone(self.joint(&open.joint)?);
        let source = match pb::FeedbackSource::try_from(open.feedback) {
            Ok(pb::FeedbackSource::Inductance | pb::FeedbackSource::Unspecified) => Source::Inductance,
            Ok(pb::FeedbackSource::Imu) => Source::Imu,
            Err(_) => return Err(ServerError::InvalidArgument(format!("feedback {} is not a FeedbackSource", open.feedback)).into()),
        };
        if !j.connected() {
            return Err(ServerError::Unavailable(format!("joint {}'s device is not connected", j.config().name)).into());
        }
        let reach = Reach::of(&j, source)?;
        let target = match &open.setpoint {
            Some(s) => reach.setpoint(s)?,
            // Bumpless: without a setpoint the joint holds where it is.
            None => {
                let fb = j.feedback();
                fb.and_then(|f| if source == Source::Imu { f.imu } else { f.estimate }).ok_or_else(|| {
                    ServerError::Unavailable(format!("joint {} has no estimate to hold; give a setpoint", j.config().name))
                })?
            }
        };
        let settings = j.control().settings();
        let lease = j.control().acquire(&j.config().name, &who)?;
        let existing = j.recording();
        let (run_id, own_run) = match existing {
            Some(id) => (id, false),
            None => {
                let label = if open.label.trim().is_empty() { "control session".to_string() } else { open.label.clone() };
                match start_recording(&self.store, &j, &label, &format!("feedback: {source:?}"), &who).await {
                    Ok(id) => (id, true),
                    Err(e) => {
                        j.control().release(lease.session);
                        return Err(e.into());
                    }
                }
            }
        };
        if let Some(w) = j.writer() {
            let detail =
                format!("session {} by {who}, feedback {source:?}, setpoint ({:.4}, {:.4}) rad", lease.session, target.u_rad, target.v_rad);
            w.event(run_id, j.now_us(), "control_start", &detail).await;
        }
        let (tx, rx) = mpsc::channel(TICK_BUFFER);
        let opened = pb::ControlResponse {
            event: Some(pb::control_response::Event::Opened(pb::SessionOpened {
                joint: j.config().name.clone(),
                run_id,
                config: Some(convert::control_to_proto(&settings)),
                feedback: match source {
                    Source::Inductance => pb::FeedbackSource::Inductance,
                    Source::Imu => pb::FeedbackSource::Imu,
                } as i32,
            })),
        };
        let _ = tx.try_send(Ok(opened));
        info!(joint = %j.config().name, by = %who, session = lease.session, run = run_id, "control session opened");
        let session = Session {
            joint: j,
            settings,
            source,
            lease,
            inbound,
            tx,
            run_id,
            own_run,
            store: self.store.clone(),
            writer: self.writer.clone(),
            target: Target::Fixed(target),
            beat: self.beat.clone(),
            reach,
        };
        let name = format!("control-{}", session.joint.config().name);
        let session_no = session.lease.session;
        let joint = Arc::clone(&session.joint);
        // Each session has a thread of its own: its ticks wait for nothing else.
        let spawned = std::thread::Builder::new().name(name).spawn(move || {
            match tokio::runtime::Builder::new_current_thread().enable_all().build() {
                Ok(rt) => rt.block_on(session.run()),
                Err(e) => warn!(error = %e, "could not build a control runtime"),
            }
        });
        if let Err(e) = spawned {
            joint.control().release(session_no);
            return Err(ServerError::Io { context: "starting a control thread".into(), source: e }.into());
        }
        Ok(Response::new(ReceiverStream::new(rx)))
    }

    #[instrument(skip_all, fields(joint = %r.get_ref().joint))]
    async fn set_pressures(&self, r: Request<pb::SetPressuresRequest>) -> Result<Response<pb::SetPressuresResponse>, Status> {
        let who = caller(&r);
        let req = r.into_inner();
        let j = self.joint(&req.joint)?;
        let p: [f64; 4] = req
            .pressures_pa
            .as_slice()
            .try_into()
            .map_err(|_| ServerError::InvalidArgument(format!("pressures_pa needs 4 values, got {}", req.pressures_pa.len())))?;
        if let Some(i) = p.iter().position(|v| !v.is_finite()) {
            return Err(ServerError::InvalidArgument(format!("pressures_pa[{i}] is not finite")).into());
        }
        if let Some(holder) = j.control().holder() {
            return Err(
                ServerError::FailedPrecondition(format!("joint {} is controlled by {holder}; Stop the session first", req.joint)).into()
            );
        }
        // Refused, not clamped: a command the joint will not follow must not
        // look accepted. Each output's range runs from its regulator's
        // minimum (which it produces for any lower command) to the lower of
        // its limit and P_max.
        for (i, v) in p.iter().enumerate() {
            let (lo, hi) = j.config().commandable_pa(i);
            if !(lo..=hi).contains(v) {
                return Err(ServerError::InvalidArgument(format!(
                    "P{} = {v} Pa is outside {lo} to {hi} Pa: regulator {}'s range from its minimum (pressure_min_pa) to the lower of \
                     its limit and P_max",
                    i + 1,
                    i + 1
                ))
                .into());
            }
        }
        let clamped = p;
        j.link().set_pressures_pa(clamped).await.map_err(ServerError::from)?;
        j.control().set_commanded(clamped);
        j.record_event("set_pressures", &format!("{clamped:?} Pa by {who}")).await;
        Ok(Response::new(pb::SetPressuresResponse { pressures_pa: clamped.to_vec() }))
    }

    #[instrument(skip_all, fields(joint = %r.get_ref().joint))]
    async fn stop(&self, r: Request<pb::StopRequest>) -> Result<Response<pb::StopResponse>, Status> {
        let who = caller(&r);
        let j = self.joint(&r.get_ref().joint)?;
        let ended = j.control().stop_session(&who);
        if ended {
            // The session applies the safe state itself; wait for it (a few loop periods).
            wait_released(j, Duration::from_secs(2)).await;
        }
        let settings = j.control().settings();
        let safe = settings.safe_pressures(j.control().commanded());
        // Commanded again even after a session applied it: the answer is then
        // what the bridge acknowledges now, not what the session meant to set.
        let outcome = j.apply_safe_state(safe).await;
        j.record_event("stop", &format!("safe state by {who}: {}", outcome.detail)).await;
        info!(joint = %j.config().name, by = %who, session_ended = ended, acknowledged = outcome.acknowledged_pa.is_some(), "stop");
        Ok(Response::new(pb::StopResponse {
            safe_pressures_pa: outcome.acknowledged_pa.map(|p| p.to_vec()).unwrap_or_default(),
            session_ended: ended,
            safe_state_acknowledged: outcome.acknowledged_pa.is_some(),
            safe_state_detail: outcome.detail,
        }))
    }

    async fn get_controller_config(
        &self,
        r: Request<pb::GetControllerConfigRequest>,
    ) -> Result<Response<pb::GetControllerConfigResponse>, Status> {
        let j = self.joint(&r.get_ref().joint)?;
        Ok(Response::new(pb::GetControllerConfigResponse { config: Some(convert::control_to_proto(&j.control().settings())) }))
    }

    #[instrument(skip_all, fields(joint = %r.get_ref().joint))]
    async fn set_controller_config(
        &self,
        r: Request<pb::SetControllerConfigRequest>,
    ) -> Result<Response<pb::SetControllerConfigResponse>, Status> {
        let who = caller(&r);
        let req = r.into_inner();
        let j = self.joint(&req.joint)?;
        let p = req.config.ok_or_else(|| ServerError::InvalidArgument("config is missing".into()))?;
        let s = convert::control_from_proto(&p, j.config().pressure_limit_pa())?;
        let old = *j.control().settings.lock().unwrap_or_else(|p| p.into_inner());
        // The bridge's watchdog holds the rest state, P_base unless the
        // configuration set another: it moves with P_base, first, so that the
        // host's safe state and the watchdog's stay the same one (a bridge
        // that cannot be told leaves the configuration as it was).
        let follows = j.link().rest_pa() == [old.law.p_base_pa; 4];
        if old.law.p_base_pa != s.law.p_base_pa && follows {
            j.link().set_rest_pa([s.law.p_base_pa; 4]).await.map_err(|e| {
                ServerError::Unavailable(format!("P_base not changed: the bridge's watchdog could not be given the new rest state: {e}"))
            })?;
            j.record_event("rest_state", &format!("the bridge's watchdog now rests at {:.0} Pa, P_base", s.law.p_base_pa)).await;
        }
        *j.control().settings.lock().unwrap_or_else(|p| p.into_inner()) = s;
        j.record_event("config_change", &format!("controller by {who}: {}", serde_json::to_string(&s).unwrap_or_default())).await;
        info!(joint = %j.config().name, by = %who, "controller configuration changed");
        Ok(Response::new(pb::SetControllerConfigResponse { config: Some(convert::control_to_proto(&s)) }))
    }
}

/// A running session.
struct Session {
    joint: Arc<JointRuntime>,
    settings: ControlSettings,
    source: Source,
    lease: Lease,
    inbound: Streaming<pb::ControlRequest>,
    tx: mpsc::Sender<Result<pb::ControlResponse, Status>>,
    run_id: i64,
    own_run: bool,
    store: Store,
    writer: Writer,
    target: Target,
    beat: RuntimeBeat,
    reach: Reach,
}

/// Why a session ended, with the words for the client.
type End = (pb::SessionEndReason, String);

/// What a session's loop carries from tick to tick.
struct Loop {
    ctrl: Controller,
    start: Instant,
    /// Since when the feedback has been faulted, if it is.
    fault_since: Option<Instant>,
    stats: Stats,
    /// The command in flight, with the arrival time of the sample it answers.
    pending: Option<(bellows_device::link::PendingOutputs, Option<Instant>)>,
    last_summary: Instant,
}

/// Waits out the last part of a tick on the session's own thread (the async
/// timer has wakened it `COARSE_MARGIN` early) and schedules the next, skipping
/// the ticks already missed rather than bursting to catch up. Returns now and
/// how late the tick is.
fn tick_time(clock: &dyn Clock, next: &mut Instant, period: Duration) -> (Instant, Duration) {
    // This thread is the session's own: blocking it delays nothing else.
    clock.block_until(*next);
    let now = clock.now();
    let late = now.saturating_duration_since(*next);
    *next += period;
    if *next <= now {
        let behind = now.saturating_duration_since(*next).as_nanos() / period.as_nanos().max(1) + 1;
        *next += period * behind as u32;
    }
    (now, late)
}

impl Session {
    async fn event(&self, kind: &str, detail: &str) {
        self.writer.event(self.run_id, self.joint.now_us(), kind, detail).await;
    }

    async fn run(mut self) {
        let cfg = self.settings.law;
        let mut ctrl = match Controller::new(cfg) {
            Ok(c) => c,
            Err(e) => return self.finish((pb::SessionEndReason::InvalidRequest, format!("controller: {e}")), Stats::default()).await,
        };
        // Bumpless: the integrator starts from what the regulators were last told.
        ctrl.start_from(self.joint.control().commanded().unwrap_or([cfg.p_base_pa; 4]));
        let period = Duration::from_secs_f64(cfg.period_s);
        let clock = Arc::clone(self.joint.clock());
        let start = clock.now();
        let mut st = Loop { ctrl, start, fault_since: None, stats: Stats::default(), pending: None, last_summary: start };
        let mut next = start + period;
        let mut last_heard = start;
        let end: End = loop {
            tokio::select! {
                biased;
                _ = self.lease.cancel.cancelled() => {
                    let by = self.lease.stopped_by.lock().unwrap_or_else(|p| p.into_inner()).clone().unwrap_or_default();
                    break (pb::SessionEndReason::Stopped, format!("stopped by {by}"));
                }
                msg = self.inbound.next() => match msg {
                    Some(Ok(m)) => {
                        last_heard = clock.now();
                        if let Some(end) = self.on_command(m.command).await {
                            break end;
                        }
                    }
                    Some(Err(s)) => break (pb::SessionEndReason::ClientGone, format!("the client's stream broke: {}", s.message())),
                    None => break (pb::SessionEndReason::ClientGone, "the client closed its stream".into()),
                },
                () = clock.sleep_until(next.checked_sub(COARSE_MARGIN).unwrap_or(next)) => {
                    let (now, late) = tick_time(&*clock, &mut next, period);
                    if let Err(end) = self.tick(&mut st, now, late, last_heard).await {
                        break end;
                    }
                }
            }
        };
        self.finish(end, st.stats).await
    }

    /// A message from the client: a new target, the end, or nothing (a
    /// heartbeat). `Some` ends the session.
    async fn on_command(&mut self, command: Option<pb::control_request::Command>) -> Option<End> {
        use pb::control_request::Command;
        match command {
            Some(Command::Setpoint(s)) => match self.reach.setpoint(&s) {
                Ok(b) => {
                    self.target = Target::Fixed(b);
                    self.event("setpoint", &format!("({:.4}, {:.4}) rad", b.u_rad, b.v_rad)).await;
                    None
                }
                Err(e) => Some((pb::SessionEndReason::InvalidRequest, e.to_string())),
            },
            Some(Command::Trajectory(t)) => match Target::from_trajectory(&t, self.joint.clock().now(), &self.reach) {
                Ok(target) => {
                    self.target = target;
                    self.event("setpoint", &format!("trajectory of {} points", t.points.len())).await;
                    None
                }
                Err(e) => Some((pb::SessionEndReason::InvalidRequest, e.to_string())),
            },
            Some(Command::Finish(_)) => Some((pb::SessionEndReason::Finished, "finished by the client".into())),
            Some(Command::Open(_)) => Some((pb::SessionEndReason::InvalidRequest, "this stream already has a session".into())),
            Some(Command::Heartbeat(_)) | None => None,
        }
    }

    /// One controller tick at `now`, `late` behind its schedule: the
    /// deadman and the device, the feedback and its faults, the step, the
    /// command to the regulators, the run log's record and the client's tick.
    async fn tick(&mut self, st: &mut Loop, now: Instant, late: Duration, last_heard: Instant) -> Result<(), End> {
        let silent = now.saturating_duration_since(last_heard);
        if silent > self.settings.deadman {
            let stall = self.beat.stalled_within(now, silent);
            return Err((pb::SessionEndReason::Deadman, crate::control::deadman_detail(silent, self.settings.deadman, stall)));
        }
        if !self.joint.connected() {
            return Err((pb::SessionEndReason::DeviceDisconnected, "the device disconnected".into()));
        }
        let fb = self.joint.feedback();
        let (estimate, mut flags) = self.judge(fb, now);
        let faulted = !flags.is_empty();
        self.hold_on_fault(st, now, &flags).await?;
        let period = Duration::from_secs_f64(self.settings.law.period_s);
        if late > period {
            st.stats.overruns += 1;
            flags.push(pb::ControlFlag::Overrun);
        }
        st.stats.jitter.record(late);
        let sp = self.target.at(now);
        let nan = Bend { u_rad: f64::NAN, v_rad: f64::NAN };
        let used = if faulted { nan } else { estimate.unwrap_or(nan) };
        let out = st.ctrl.step(now.saturating_duration_since(st.start).as_secs_f64(), sp, used);
        let latency = self.command(st, out.pressures_pa, fb.filter(|_| !faulted).map(|f| f.received))?;
        self.joint.control().set_commanded(out.pressures_pa);
        self.joint
            .control()
            .record
            .send_replace(Some(ControlRecord { setpoint_rad: [sp.u_rad, sp.v_rad], pressures_pa: out.pressures_pa }));
        if out.saturated.iter().any(|s| *s) {
            flags.push(pb::ControlFlag::Saturated);
        }
        st.stats.ticks += 1;
        let tick = pb::ControllerTick {
            tick: st.stats.ticks,
            time: Some(timestamp(self.joint.wall_at(now))),
            sample_sequence: fb.map_or(0, |f| f.sequence),
            setpoint: Some(pb::Setpoint { u_rad: sp.u_rad, v_rad: sp.v_rad }),
            estimate: Some(pb::Setpoint { u_rad: used.u_rad, v_rad: used.v_rad }),
            error_u_rad: out.error_rad[0],
            error_v_rad: out.error_rad[1],
            dp2_pa: out.dp2_pa,
            dp3_pa: out.dp3_pa,
            pressures_pa: out.pressures_pa.to_vec(),
            saturated_u: out.saturated[0],
            saturated_v: out.saturated[1],
            held: out.held,
            flags: flags.iter().map(|f| *f as i32).collect(),
            sample_to_command_us: latency.map_or(f64::NAN, |l| l.as_secs_f64() * 1e6),
            jitter_us: late.as_secs_f64() * 1e6,
            measured_pressure_pa: crate::convert::measured_pressures(&self.joint),
        };
        self.joint.control().publish_tick(&tick);
        match self.tx.try_send(Ok(pb::ControlResponse { event: Some(pb::control_response::Event::Tick(tick)) })) {
            Ok(()) => {}
            Err(mpsc::error::TrySendError::Full(_)) => st.stats.dropped += 1,
            Err(mpsc::error::TrySendError::Closed(_)) => {
                return Err((pb::SessionEndReason::ClientGone, "the client stopped listening".into()));
            }
        }
        if now.saturating_duration_since(st.last_summary) >= Duration::from_secs(1) {
            st.last_summary = now;
            *self.joint.control().timing.lock().unwrap_or_else(|p| p.into_inner()) = Some(st.stats.summary());
        }
        Ok(())
    }

    /// The estimate the controller may use from `fb`, and what is wrong with
    /// it: stale, an invalid pose, outside the calibrated range, none at all.
    fn judge(&self, fb: Option<crate::control::Feedback>, now: Instant) -> (Option<Bend>, Vec<pb::ControlFlag>) {
        let mut flags = Vec::new();
        let estimate = fb.and_then(|f| {
            if now.saturating_duration_since(f.received) > self.settings.max_sample_age {
                flags.push(pb::ControlFlag::StaleSample);
            }
            match self.source {
                Source::Inductance => {
                    // An invalid pose is a sensor fault, whatever made it so.
                    if !f.valid {
                        flags.push(pb::ControlFlag::SensorError);
                    }
                    if f.estimate.is_some() && !f.in_range {
                        flags.push(pb::ControlFlag::OutsideCalibratedRange);
                    }
                    f.estimate
                }
                Source::Imu => f.imu,
            }
        });
        if estimate.is_none() {
            flags.push(pb::ControlFlag::NoEstimate);
        }
        (estimate, flags)
    }

    /// The controller holds while `flags` say the feedback is faulted, and
    /// the session ends once that has lasted longer than `fault_hold`.
    async fn hold_on_fault(&self, st: &mut Loop, now: Instant, flags: &[pb::ControlFlag]) -> Result<(), End> {
        if flags.is_empty() {
            st.fault_since = None;
            return Ok(());
        }
        let names = || flags.iter().map(|f| f.as_str_name()).collect::<Vec<&str>>().join(", ");
        let first = st.fault_since.is_none();
        let since = *st.fault_since.get_or_insert(now);
        if first {
            self.event("control_hold", &names().replace(", ", ",")).await;
        }
        if now.saturating_duration_since(since) > self.settings.fault_hold {
            return Err((
                pb::SessionEndReason::SensorFault,
                format!("sensor fault for more than {} ms: {}", self.settings.fault_hold.as_millis(), names()),
            ));
        }
        Ok(())
    }

    /// Collects the previous command's acknowledgement without waiting for
    /// it (its latency from the sample it answered), and sends this tick's
    /// pressures unless the last command is still in flight, in which case
    /// the next tick's supersede them.
    fn command(&self, st: &mut Loop, pressures_pa: [f64; 4], received: Option<Instant>) -> Result<Option<Duration>, End> {
        let failed =
            |e: bellows_device::error::DeviceError| (pb::SessionEndReason::CommandFailed, format!("regulator command failed: {e}"));
        let mut latency = None;
        if let Some((p, at)) = st.pending.as_mut() {
            match p.try_take() {
                Some(Ok(w)) => {
                    latency = at.map(|r| w.written.saturating_duration_since(r));
                    st.pending = None;
                }
                Some(Err(e)) => return Err(failed(e)),
                None => {}
            }
        }
        if let Some(l) = latency {
            st.stats.latency.record(l);
        }
        if st.pending.is_none() {
            let p = self.joint.link().try_set_pressures_pa(pressures_pa).map_err(failed)?;
            st.pending = Some((p, received));
        } else {
            st.stats.coalesced += 1;
        }
        Ok(latency)
    }

    /// Safe state, lease released, run ended, client told.
    async fn finish(self, (reason, detail): End, stats: Stats) {
        let j = &self.joint;
        let safe = self.settings.safe_pressures(j.control().commanded());
        let outcome = j.apply_safe_state(safe).await;
        j.control().record.send_replace(None);
        let summary = stats.summary();
        *j.control().timing.lock().unwrap_or_else(|p| p.into_inner()) = Some(summary);
        if self.own_run && j.recording() == Some(self.run_id) {
            j.set_recording(None);
        }
        j.control().release(self.lease.session);
        info!(joint = %j.config().name, session = self.lease.session, reason = reason.as_str_name(), %detail, "control session ended");
        let timing = serde_json::to_string(&summary).unwrap_or_default();
        self.event("control_end", &format!("{}: {detail}; safe state {}; timing {timing}", reason.as_str_name(), outcome.detail)).await;
        if self.own_run {
            let state = match reason {
                pb::SessionEndReason::Finished | pb::SessionEndReason::Stopped => RunState::Completed,
                pb::SessionEndReason::ClientGone | pb::SessionEndReason::Deadman => RunState::Interrupted,
                _ => RunState::Failed,
            };
            if let Err(e) = stop_recording(&self.store, &self.writer, j, self.run_id, state).await {
                warn!(run = self.run_id, error = %e, "could not end the control session's run");
            }
        }
        let ended = pb::ControlResponse {
            event: Some(pb::control_response::Event::Ended(pb::SessionEnded {
                reason: reason as i32,
                detail: detail.clone(),
                safe_pressures_pa: outcome.acknowledged_pa.map(|p| p.to_vec()).unwrap_or_default(),
                timing: Some(convert::timing_to_proto(&summary)),
                safe_state_acknowledged: outcome.acknowledged_pa.is_some(),
                safe_state_detail: outcome.detail.clone(),
            })),
        };
        let send = |m| tokio::time::timeout(Duration::from_millis(500), self.tx.send(m));
        let _ = send(Ok(ended)).await;
        let status = match reason {
            pb::SessionEndReason::Finished | pb::SessionEndReason::ClientGone => None,
            pb::SessionEndReason::InvalidRequest => Some(Status::invalid_argument(detail)),
            pb::SessionEndReason::DeviceDisconnected | pb::SessionEndReason::CommandFailed => Some(Status::unavailable(detail)),
            _ => Some(Status::aborted(detail)),
        };
        if let Some(s) = status {
            let _ = send(Err(s)).await;
        }
    }
}

/// Timing gathered over a session.
#[derive(Default)]
struct Stats {
    ticks: u64,
    overruns: u64,
    dropped: u64,
    coalesced: u64,
    jitter: MicrosHistogram,
    latency: MicrosHistogram,
}

impl Stats {
    fn summary(&self) -> TimingSummary {
        TimingSummary {
            ticks: self.ticks,
            overruns: self.overruns,
            jitter_p50_us: self.jitter.quantile_us(0.5),
            jitter_p99_us: self.jitter.quantile_us(0.99),
            sample_to_command_p50_us: self.latency.quantile_us(0.5),
            sample_to_command_p99_us: self.latency.quantile_us(0.99),
            ticks_dropped: self.dropped,
            commands_coalesced: self.coalesced,
        }
    }
}
