//! The Foxglove live view: every joint on the Foxglove WebSocket protocol
//! (`foxglove.websocket.v1`, which the SDK names `foxglove.sdk.v1`), for
//! Foxglove and Lichtblick.
//!
//! The SDK defines the protocol and routes each channel to its
//! subscribers; [`session`] owns the socket, for the reason its doc gives.
//! The port has gRPC's limits: a cap on viewers (more are closed at
//! accept), a deadline and a size bound for the WebSocket upgrade, and a
//! bounded queue per viewer that drops the oldest message when full.
//!
//! The channels of each joint are fed by a task of its own from the joint's
//! broadcasts (poses, raw samples, controller ticks, IMU readings), as a
//! StreamPose subscriber is, in a burst once a scene period: a viewer that
//! falls behind loses messages and never holds up the sensor, the controller or
//! a gRPC stream. Nothing is encoded for a channel no viewer subscribes
//! to. Poses are sent in the bytes already encoded for gRPC.
//!
//! The protocol carries no token, so the view is read-only (it advertises
//! no client publishing, services or parameters, and refuses them) and
//! loopback-only unless `--insecure` (config.rs). docs/foxglove.md says so.

mod session;

use std::collections::BTreeMap;
use std::net::SocketAddr;
use std::sync::Arc;
use std::time::{Duration, SystemTime};

use bellows_viz::{Decimator, JointLook, Topic};
use foxglove::messages::{FrameTransforms, PoseInFrame, SceneUpdate};
use foxglove::{Channel, Context, PartialMetadata, RawChannel};
use prost::Message;
use tokio::net::TcpListener;
use tokio::sync::{Semaphore, broadcast};
use tokio_util::sync::CancellationToken;
use tracing::{debug, info, warn};

use crate::config::{FoxgloveListen, FoxgloveSettings};
use crate::error::ServerError;
use crate::joint::{JointRuntime, PoseEvent};

use session::{Greeting, Limits};

/// How often a joint's messages go to the viewers, in one burst: once a
/// scene period, so that each burst carries about one scene and the poses
/// and raw samples since the last, and the view is at most a display frame
/// later than gRPC's streams (16.7 ms at the default 60 Hz). A burst is one
/// write to each viewer's socket, and a write costs as much as 60 to 80
/// messages (docs/performance.md). Kept within 5 to 20 ms, whatever the
/// scene rate.
fn burst_period(scene_hz: f64) -> Duration {
    Duration::from_secs_f64((1.0 / scene_hz).clamp(0.005, 0.020))
}

/// The live view, while it serves.
pub struct LiveView {
    addr: SocketAddr,
    stop: CancellationToken,
    /// The channels' context, which routes each to its viewers.
    _context: Arc<Context>,
}

impl LiveView {
    /// The address viewers connect to (`ws://ADDR`).
    pub fn addr(&self) -> SocketAddr {
        self.addr
    }

    /// Closes every viewer and the port.
    pub fn stop(self) {
        self.stop.cancel();
    }
}

impl Drop for LiveView {
    fn drop(&mut self) {
        self.stop.cancel();
    }
}

/// Binds the view's port as `settings` say, before anything else starts (an
/// explicit address that cannot be bound is an error). `None` when the view
/// is off, or when the default port is taken (logged).
pub async fn bind(settings: &FoxgloveSettings) -> Result<Option<TcpListener>, ServerError> {
    match settings.listen {
        FoxgloveListen::Off => Ok(None),
        FoxgloveListen::Default => match TcpListener::bind(FoxgloveListen::DEFAULT_ADDR).await {
            Ok(l) => Ok(Some(l)),
            Err(e) => {
                warn!(
                    addr = %FoxgloveListen::DEFAULT_ADDR, error = %e,
                    "the Foxglove live view's port is taken (another bellowsd, or ROS's foxglove_bridge?); serving without it (choose another with --foxglove ADDR)"
                );
                Ok(None)
            }
        },
        FoxgloveListen::At(a) => TcpListener::bind(a)
            .await
            .map(Some)
            .map_err(|e| ServerError::Io { context: format!("binding the Foxglove live view on {a}"), source: e }),
    }
}

/// Serves `joints` on `listener` until `shutdown`. `None`, logged, if the
/// listener has no address: gRPC serves on without the view.
pub fn start(
    listener: TcpListener,
    settings: &FoxgloveSettings,
    joints: &BTreeMap<String, Arc<JointRuntime>>,
    shutdown: &CancellationToken,
) -> Option<LiveView> {
    let addr = match listener.local_addr() {
        Ok(a) => a,
        Err(e) => {
            warn!(error = %e, "the Foxglove live view's port has no address; serving without it");
            return None;
        }
    };
    let ctx = Context::new();
    let stop = shutdown.child_token();
    let mut feeds = Vec::with_capacity(joints.len());
    for j in joints.values() {
        match JointChannels::new(&ctx, j) {
            Ok(c) => feeds.push((c, Arc::clone(j))),
            Err(e) => warn!(joint = %j.name(), error = %e, "no Foxglove channels for this joint"),
        }
    }
    let channels: Vec<Arc<RawChannel>> = feeds.iter().flat_map(|(c, _)| c.all.iter().cloned()).collect();
    let greeting = Greeting::new(&format!("bellowsd {}", env!("CARGO_PKG_VERSION")), ns(SystemTime::now()).to_string(), &channels);
    let limits = Limits {
        queue: settings.viewer_queue,
        handshake: settings.handshake_timeout,
        write: settings.write_timeout,
        origins: Arc::new(settings.allowed_origins.clone()),
    };
    if !addr.ip().is_loopback() {
        warn!(%addr, "the Foxglove view on a non-loopback address (--insecure) has no authentication: anyone who reaches this port sees every joint");
    }
    tokio::spawn(accept(listener, Arc::clone(&ctx), Arc::new(greeting), limits, settings.max_viewers, stop.clone()));
    for (c, j) in feeds {
        c.spawn(j, settings.scene_hz, &stop);
    }
    info!(%addr, joints = joints.len(), scene_hz = settings.scene_hz, max_viewers = settings.max_viewers, "Foxglove live view serving (read-only)");
    Some(LiveView { addr, stop, _context: ctx })
}

/// The view's port: caps viewers, then serves each in a task of its own.
async fn accept(
    listener: TcpListener,
    ctx: Arc<Context>,
    greeting: Arc<Greeting>,
    limits: Limits,
    max_viewers: usize,
    stop: CancellationToken,
) {
    let viewers = Arc::new(Semaphore::new(max_viewers));
    loop {
        let accepted = tokio::select! {
            _ = stop.cancelled() => return,
            a = listener.accept() => a,
        };
        let (stream, peer) = match accepted {
            Ok(a) => a,
            Err(e) => {
                // EMFILE and the like: back off rather than spin.
                warn!(error = %e, "accepting a Foxglove viewer failed");
                tokio::time::sleep(Duration::from_millis(100)).await;
                continue;
            }
        };
        let Ok(permit) = Arc::clone(&viewers).try_acquire_owned() else {
            warn!(%peer, max_viewers, "Foxglove viewer refused: the view's viewer cap is reached");
            drop(stream);
            continue;
        };
        let (ctx, greeting, stop, limits) = (Arc::clone(&ctx), Arc::clone(&greeting), stop.clone(), limits.clone());
        tokio::spawn(async move {
            match session::serve(stream, permit, peer, ctx, greeting, limits, stop).await {
                Ok(()) => debug!(%peer, "Foxglove viewer gone"),
                Err(e) => debug!(%peer, error = %e, "Foxglove viewer closed"),
            }
        });
    }
}

/// A joint's channels: Foxglove's own messages on typed channels, which
/// encode them; bellows.v1 messages as bytes, since a pose arrives encoded
/// already (once, for gRPC and the viewer alike) and their schemas are
/// bellows' own trimmed descriptor sets.
struct JointChannels {
    look: JointLook,
    tf: Channel<FrameTransforms>,
    scene: Channel<SceneUpdate>,
    imu: Channel<PoseInFrame>,
    pose: Arc<RawChannel>,
    raw: Arc<RawChannel>,
    control: Arc<RawChannel>,
    /// Every one of them, in [`Topic::LIVE`]'s order, as a viewer's greeting advertises them.
    all: Vec<Arc<RawChannel>>,
}

/// How a joint is drawn, from its configuration.
pub fn look(j: &JointRuntime) -> JointLook {
    let c = j.config();
    JointLook {
        joint: c.name.clone(),
        geometry: c.geometry.clone(),
        arm_length_m: c.arm_length_m.unwrap_or(0.0),
        payload_kg: c.payload_kg().unwrap_or(0.0),
    }
}

fn ns(t: SystemTime) -> u64 {
    t.duration_since(SystemTime::UNIX_EPOCH).map_or(0, |d| u64::try_from(d.as_nanos()).unwrap_or(u64::MAX))
}

fn at(log_time_ns: u64) -> PartialMetadata {
    PartialMetadata { log_time: Some(log_time_ns) }
}

impl JointChannels {
    fn new(ctx: &Arc<Context>, j: &JointRuntime) -> Result<Self, ServerError> {
        let look = look(j);
        let name = |t: Topic| t.name(&look.joint);
        let bytes = |t: Topic| {
            ctx.channel_builder(name(t))
                .message_encoding("protobuf")
                .schema(bellows_viz::schema(t))
                .build_raw()
                .map_err(|e| ServerError::Config(format!("the Foxglove channel {}: {e}", name(t))))
        };
        let (pose, raw, control) = (bytes(Topic::Pose)?, bytes(Topic::Raw)?, bytes(Topic::Control)?);
        // Foxglove's messages carry their encoding and schema (bellows_viz::schema gives the same).
        let tf = ctx.channel_builder(name(Topic::Tf)).build::<FrameTransforms>();
        let scene = ctx.channel_builder(name(Topic::Scene)).build::<SceneUpdate>();
        let imu = ctx.channel_builder(name(Topic::Imu)).build::<PoseInFrame>();
        let all = Topic::LIVE
            .iter()
            .map(|t| ctx.get_channel_by_topic(&name(*t)).ok_or_else(|| ServerError::Config(format!("no Foxglove channel {}", name(*t)))))
            .collect::<Result<_, _>>()?;
        Ok(JointChannels { look, tf, scene, imu, pose, raw, control, all })
    }

    /// One task per joint: every [`burst_period`] it takes what its sources
    /// (poses, raw samples, controller ticks, the IMU) produced meanwhile and
    /// logs it to the channels at once, so that each viewer's writer wakes
    /// and writes once a burst rather than once a message:
    /// bellows-bench viewer measures what a viewer costs.
    fn spawn(self, j: Arc<JointRuntime>, scene_hz: f64, stop: &CancellationToken) {
        tokio::spawn(self.run(j, Decimator::new(scene_hz), burst_period(scene_hz), stop.clone()));
    }

    async fn run(self, j: Arc<JointRuntime>, mut decimate: Decimator, period: Duration, stop: CancellationToken) {
        let mut poses = j.subscribe();
        let mut raws = j.subscribe_raw();
        let mut ticks = j.control().subscribe_ticks();
        let mut imu = j.imu();
        // Wall time at the link's epoch, which raw sample times count from (as StreamRaw).
        let base = j.clock().wall() - j.clock().since(j.link().epoch());
        let mut raw_missed = 0u64;
        let mut every = tokio::time::interval(period);
        every.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
        loop {
            tokio::select! {
                _ = stop.cancelled() => return,
                _ = every.tick() => {}
            }
            loop {
                match poses.try_recv() {
                    Ok(PoseEvent::Pose(p)) => self.pose(&p, &mut decimate),
                    Ok(PoseEvent::Gap { .. }) => {}
                    Err(broadcast::error::TryRecvError::Lagged(n)) => j.count_subscriber_drops(n),
                    Err(broadcast::error::TryRecvError::Empty) => break,
                    Err(broadcast::error::TryRecvError::Closed) => return,
                }
            }
            let raw = &self.raw;
            loop {
                match raws.try_recv() {
                    Ok((seq, s)) if raw.has_sinks() => {
                        let acquired = base + Duration::from_secs_f64(s.acquired_s.max(0.0));
                        let msg = crate::convert::raw_to_proto(seq, j.epoch(), acquired, &s, raw_missed);
                        raw.log_with_meta(&msg.encode_to_vec(), at(ns(acquired)));
                    }
                    Ok(_) => {}
                    Err(broadcast::error::TryRecvError::Lagged(n)) => raw_missed += n,
                    Err(broadcast::error::TryRecvError::Empty) => break,
                    Err(broadcast::error::TryRecvError::Closed) => return,
                }
            }
            let control = &self.control;
            loop {
                match ticks.try_recv() {
                    Ok(tick) if control.has_sinks() => {
                        control.log_with_meta(&tick.encode_to_vec(), at(bellows_viz::proto::time_ns(tick.time.as_ref())));
                    }
                    Ok(_) | Err(broadcast::error::TryRecvError::Lagged(_)) => {}
                    Err(broadcast::error::TryRecvError::Empty | broadcast::error::TryRecvError::Closed) => break,
                }
            }
            if let Some(rx) = imu.as_mut()
                && rx.has_changed().unwrap_or(false)
            {
                let reading = *rx.borrow_and_update();
                if let Some(r) = reading {
                    self.imu(&j, r);
                }
            }
        }
    }

    /// A pose on `/JOINT/pose` and, when the scene is due, its scene and transforms.
    fn pose(&self, p: &crate::joint::SharedPose, decimate: &mut Decimator) {
        let t = bellows_viz::proto::time_ns(p.acquired_time.as_ref());
        if self.pose.has_sinks() {
            self.pose.log_with_meta(p.encoded(), at(t));
        }
        if !decimate.pass(t) || !(self.scene.has_sinks() || self.tf.has_sinks()) {
            return;
        }
        let Some(snap) = p.sample().and_then(|s| s.snapshot(t)) else { return };
        if self.scene.has_sinks() {
            self.scene.log_with_meta(&bellows_viz::scene_update(&self.look, &snap), at(t));
        }
        if self.tf.has_sinks() {
            self.tf.log_with_meta(&bellows_viz::frame_transforms(&self.look, &snap), at(t));
        }
    }

    /// An IMU reading on `/JOINT/imu`, drawn at the estimate's top plate,
    /// where the IMU sits.
    fn imu(&self, j: &JointRuntime, reading: bellows_device::imu::ImuReading) {
        if !self.imu.has_sinks() {
            return;
        }
        let top = j.latest().borrow().as_ref().and_then(|p| p.tip_position_m.as_ref().map(|v| [v.x, v.y, v.z])).unwrap_or([
            0.0,
            0.0,
            j.config().geometry.cable_length_m,
        ]);
        let q = reading.orientation;
        let t = ns(reading.received);
        if let Some(msg) = bellows_viz::imu_pose(&self.look, t, top, [q.i, q.j, q.k, q.w]) {
            self.imu.log_with_meta(&msg, at(t));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_burst_is_a_scene_period_within_5_to_20_ms() {
        assert_eq!(burst_period(60.0), Duration::from_secs_f64(1.0 / 60.0));
        assert_eq!(burst_period(1000.0), Duration::from_millis(5));
        assert_eq!(burst_period(1.0), Duration::from_millis(20));
    }
}
