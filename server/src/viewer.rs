//! The Foxglove live view: every joint on the Foxglove WebSocket protocol
//! (`foxglove.websocket.v1`), through the Foxglove SDK's server, for
//! Foxglove and Lichtblick.
//!
//! The SDK's server binds its own socket and has no connection cap or
//! handshake timeout, so it listens on a loopback port of its own and
//! bellowsd fronts it: the front port is the one users see, and it gives
//! the view gRPC's limits, a cap on viewers (more are closed at accept) and
//! a deadline for the WebSocket upgrade request, before it relays the
//! connection. The SDK's queue per viewer is bounded and drops the oldest
//! message when full.
//!
//! The channels of each joint are fed by a task of its own from the joint's
//! broadcasts (poses, raw samples, controller ticks, IMU readings), as a
//! StreamPose subscriber is, in a burst every 10 ms: a viewer that falls behind loses messages
//! and never holds up the sensor, the controller or a gRPC stream. Nothing
//! is encoded for a channel no viewer subscribes to. Poses are sent in the
//! bytes already encoded for gRPC.
//!
//! The SDK names the protocol `foxglove.sdk.v1`; viewers that offer its
//! first name, `foxglove.websocket.v1`, are relayed under it (see
//! [`LEGACY_SUBPROTOCOL`]).
//!
//! The protocol carries no token, so the view is read-only (it advertises
//! no client publishing, services or parameters) and loopback-only unless
//! `--insecure` (config.rs). docs/foxglove.md says so.

use std::collections::BTreeMap;
use std::net::SocketAddr;
use std::sync::Arc;
use std::time::{Duration, SystemTime};

use bellows_viz::{Decimator, JointLook, Topic};
use foxglove::{Context, PartialMetadata, RawChannel, WebSocketServer, WebSocketServerHandle};
use prost::Message;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{Semaphore, broadcast};
use tokio_util::sync::CancellationToken;
use tracing::{debug, info, warn};

use crate::config::{FoxgloveListen, FoxgloveSettings};
use crate::error::ServerError;
use crate::joint::{JointRuntime, PoseEvent};

/// How often a joint's messages go to the SDK, in one burst: a display
/// frame at 60 Hz is 16.7 ms, so the view is at most this much later than
/// gRPC's streams.
const BATCH: Duration = Duration::from_millis(10);

/// The longest upgrade request accepted (a browser's is under 2 KiB).
const MAX_REQUEST_BYTES: usize = 16 * 1024;

/// The live view, while it serves.
pub struct LiveView {
    addr: SocketAddr,
    server: Option<WebSocketServerHandle>,
    stop: CancellationToken,
    /// The channels' context: the SDK's server holds it weakly, so it lives here.
    _context: Arc<Context>,
}

impl LiveView {
    /// The address viewers connect to (`ws://ADDR`).
    pub fn addr(&self) -> SocketAddr {
        self.addr
    }

    /// Closes every viewer and the ports.
    pub fn stop(mut self) {
        self.stop.cancel();
        if let Some(s) = self.server.take() {
            // Dropping the SDK's shutdown handle aborts its client tasks at once.
            drop(s.stop());
        }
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
/// SDK's server cannot start: gRPC serves on without the view.
pub async fn start(
    listener: TcpListener,
    settings: &FoxgloveSettings,
    joints: &BTreeMap<String, Arc<JointRuntime>>,
    shutdown: &CancellationToken,
) -> Option<LiveView> {
    let addr = listener.local_addr().ok()?;
    let ctx = Context::new();
    let server = match WebSocketServer::new()
        .name(format!("bellowsd {}", env!("CARGO_PKG_VERSION")))
        .bind("127.0.0.1", 0)
        .context(&ctx)
        .message_backlog_size(settings.viewer_queue)
        .start()
        .await
    {
        Ok(s) => s,
        Err(e) => {
            warn!(error = %e, "the Foxglove live view did not start; serving without it");
            return None;
        }
    };
    let inner = SocketAddr::from(([127, 0, 0, 1], server.port()));
    let stop = shutdown.child_token();
    tokio::spawn(front(listener, inner, settings.max_viewers, settings.handshake_timeout, stop.clone()));
    for j in joints.values() {
        match JointChannels::new(&ctx, j) {
            Ok(c) => c.spawn(Arc::clone(j), settings.scene_hz, &stop),
            Err(e) => warn!(joint = %j.name(), error = %e, "no Foxglove channels for this joint"),
        }
    }
    info!(%addr, joints = joints.len(), scene_hz = settings.scene_hz, max_viewers = settings.max_viewers, "Foxglove live view serving (read-only)");
    Some(LiveView { addr, server: Some(server), stop, _context: ctx })
}

/// The front port: caps viewers, gives each a deadline for its upgrade
/// request, then relays it to the SDK's server.
async fn front(listener: TcpListener, inner: SocketAddr, max_viewers: usize, deadline: Duration, stop: CancellationToken) {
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
        let stop = stop.clone();
        tokio::spawn(async move {
            let _permit = permit;
            match relay(stream, inner, deadline, stop).await {
                Ok(()) => debug!(%peer, "Foxglove viewer gone"),
                Err(e) => debug!(%peer, error = %e, "Foxglove viewer closed"),
            }
        });
    }
}

/// The subprotocol the Foxglove SDK's server speaks.
const SDK_SUBPROTOCOL: &str = "foxglove.sdk.v1";

/// The same protocol under its first name: what @foxglove/ws-protocol's
/// client, foxglove_bridge before 3.x and Lichtblick before its PR #819
/// offer. Foxglove states the two are the same protocol renamed (its
/// discussion #1131); docs/foxglove.md has the sources.
pub const LEGACY_SUBPROTOCOL: &str = "foxglove.websocket.v1";

/// Reads the upgrade request (at most [`MAX_REQUEST_BYTES`], within
/// `deadline`), then relays both ways until either side closes.
/// A viewer that offers only `foxglove.websocket.v1` is offered to the SDK
/// as `foxglove.sdk.v1`, and the answer is named back, so both kinds of
/// viewer connect.
async fn relay(mut viewer: TcpStream, inner: SocketAddr, deadline: Duration, stop: CancellationToken) -> std::io::Result<()> {
    viewer.set_nodelay(true)?;
    let head = tokio::time::timeout(deadline, read_head(&mut viewer))
        .await
        .map_err(|_| std::io::Error::new(std::io::ErrorKind::TimedOut, "no WebSocket upgrade request in time"))??;
    let renamed = rename_offer(&head);
    let mut server = TcpStream::connect(inner).await?;
    server.set_nodelay(true)?;
    server.write_all(renamed.as_deref().unwrap_or(&head)).await?;
    if renamed.is_some() {
        let answer = tokio::time::timeout(deadline, read_head(&mut server))
            .await
            .map_err(|_| std::io::Error::new(std::io::ErrorKind::TimedOut, "the SDK did not answer the upgrade"))??;
        viewer.write_all(&rename_answer(&answer)).await?;
    }
    tokio::select! {
        r = tokio::io::copy_bidirectional(&mut viewer, &mut server) => r.map(|_| ()),
        _ = stop.cancelled() => Ok(()),
    }
}

/// The bytes up to and including the blank line that ends an HTTP header
/// (and whatever came with them).
async fn read_head(from: &mut TcpStream) -> std::io::Result<Vec<u8>> {
    let mut head = Vec::with_capacity(1024);
    let mut buf = [0u8; 2048];
    loop {
        let n = from.read(&mut buf).await?;
        if n == 0 {
            return Err(std::io::Error::new(std::io::ErrorKind::UnexpectedEof, "closed before the HTTP header ended"));
        }
        head.extend_from_slice(&buf[..n]);
        if header_end(&head).is_some() {
            return Ok(head);
        }
        if head.len() > MAX_REQUEST_BYTES {
            return Err(std::io::Error::new(std::io::ErrorKind::InvalidData, "HTTP header longer than 16 KiB"));
        }
    }
}

/// Where the header ends: the index just after its blank line.
fn header_end(bytes: &[u8]) -> Option<usize> {
    bytes.windows(4).position(|w| w == b"\r\n\r\n").map(|i| i + 4)
}

/// `head` with each Sec-WebSocket-Protocol header's value replaced by what
/// `f` makes of it, and whatever followed the header; `None` if `f` changed none.
fn with_protocol_header(head: &[u8], f: impl Fn(&str) -> Option<String>) -> Option<Vec<u8>> {
    let end = header_end(head)?;
    let text = std::str::from_utf8(&head[..end]).ok()?;
    let mut out = String::with_capacity(text.len() + 8);
    let mut changed = false;
    for line in text.split_inclusive("\r\n") {
        let (name, value) = line.split_once(':').unwrap_or((line, ""));
        if name.trim().eq_ignore_ascii_case("sec-websocket-protocol")
            && let Some(v) = f(value.trim())
        {
            out.push_str(name);
            out.push_str(": ");
            out.push_str(&v);
            out.push_str("\r\n");
            changed = true;
        } else {
            out.push_str(line);
        }
    }
    changed.then(|| {
        let mut bytes = out.into_bytes();
        bytes.extend_from_slice(&head[end..]);
        bytes
    })
}

/// The request renamed for the SDK, if it offers `foxglove.websocket.v1` and
/// none of the SDK's own names; `None` to pass it on as it is.
fn rename_offer(head: &[u8]) -> Option<Vec<u8>> {
    let end = header_end(head)?;
    let text = std::str::from_utf8(&head[..end]).ok()?;
    let offered: Vec<&str> = text
        .split("\r\n")
        .filter_map(|l| l.split_once(':'))
        .filter(|(n, _)| n.trim().eq_ignore_ascii_case("sec-websocket-protocol"))
        .flat_map(|(_, v)| v.split(','))
        .map(str::trim)
        .collect();
    if offered.iter().any(|p| p.starts_with(SDK_SUBPROTOCOL)) || !offered.contains(&LEGACY_SUBPROTOCOL) {
        return None;
    }
    with_protocol_header(head, |_| Some(SDK_SUBPROTOCOL.to_string()))
}

/// The SDK's answer with the subprotocol named as the viewer offered it.
fn rename_answer(head: &[u8]) -> Vec<u8> {
    with_protocol_header(head, |v| (v == SDK_SUBPROTOCOL).then(|| LEGACY_SUBPROTOCOL.to_string())).unwrap_or_else(|| head.to_vec())
}

/// A joint's channels.
struct JointChannels {
    look: JointLook,
    channels: BTreeMap<Topic, Arc<RawChannel>>,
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
        let mut channels = BTreeMap::new();
        for t in Topic::LIVE {
            let ch = ctx
                .channel_builder(t.name(&look.joint))
                .message_encoding("protobuf")
                .schema(bellows_viz::schema(t))
                .build_raw()
                .map_err(|e| ServerError::Config(format!("the Foxglove channel {}: {e}", t.name(&look.joint))))?;
            channels.insert(t, ch);
        }
        Ok(JointChannels { look, channels })
    }

    fn channel(&self, t: Topic) -> Arc<RawChannel> {
        // Invariant: `new` made a channel for every live topic.
        #[allow(clippy::expect_used)]
        Arc::clone(self.channels.get(&t).expect("every live topic has a channel"))
    }

    /// One task per joint: every [`BATCH`] it takes what its sources
    /// (poses, raw samples, controller ticks, the IMU) produced meanwhile and
    /// hands it to the SDK at once. A burst wakes the SDK's sender and the
    /// front port's relay once rather than once per message:
    /// bellows-bench viewer measures what a viewer costs.
    fn spawn(self, j: Arc<JointRuntime>, scene_hz: f64, stop: &CancellationToken) {
        tokio::spawn(self.run(j, Decimator::new(scene_hz), stop.clone()));
    }

    async fn run(self, j: Arc<JointRuntime>, mut decimate: Decimator, stop: CancellationToken) {
        let mut poses = j.subscribe();
        let mut raws = j.subscribe_raw();
        let mut ticks = j.control().subscribe_ticks();
        let mut imu = j.imu();
        // Wall time at the link's epoch, which raw sample times count from (as StreamRaw).
        let base = SystemTime::now() - j.link().epoch().elapsed();
        let mut raw_missed = 0u64;
        let mut every = tokio::time::interval(BATCH);
        every.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
        loop {
            tokio::select! {
                _ = stop.cancelled() => return,
                _ = every.tick() => {}
            }
            loop {
                match poses.try_recv() {
                    Ok(PoseEvent::Pose(p)) => self.pose(&j, &p, &mut decimate),
                    Ok(PoseEvent::Gap { .. }) => {}
                    Err(broadcast::error::TryRecvError::Lagged(n)) => j.count_subscriber_drops(n),
                    Err(broadcast::error::TryRecvError::Empty) => break,
                    Err(broadcast::error::TryRecvError::Closed) => return,
                }
            }
            let raw = self.channel(Topic::Raw);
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
            let control = self.channel(Topic::Control);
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
    fn pose(&self, j: &JointRuntime, p: &crate::joint::SharedPose, decimate: &mut Decimator) {
        let (pose, scene, tf) = (self.channel(Topic::Pose), self.channel(Topic::Scene), self.channel(Topic::Tf));
        let t = bellows_viz::proto::time_ns(p.acquired_time.as_ref());
        if pose.has_sinks() {
            pose.log_with_meta(p.encoded(), at(t));
        }
        if !decimate.pass(t) || !(scene.has_sinks() || tf.has_sinks()) {
            return;
        }
        let setpoint =
            (*j.control().record.borrow()).map(|r| bellows_model::kinematics::Bend { u_rad: r.setpoint_rad[0], v_rad: r.setpoint_rad[1] });
        let Some(snap) = bellows_viz::proto::from_pose(p, setpoint) else { return };
        if scene.has_sinks() {
            scene.log_with_meta(&bellows_viz::scene_update(&self.look, &snap).encode_to_vec(), at(t));
        }
        if tf.has_sinks() {
            tf.log_with_meta(&bellows_viz::frame_transforms(&self.look, &snap).encode_to_vec(), at(t));
        }
    }

    /// An IMU reading on `/JOINT/imu`, drawn at the estimate's top plate,
    /// where the IMU sits.
    fn imu(&self, j: &JointRuntime, reading: bellows_device::imu::ImuReading) {
        let imu = self.channel(Topic::Imu);
        if !imu.has_sinks() {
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
            imu.log_with_meta(&msg.encode_to_vec(), at(t));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const OFFER: &str = "GET / HTTP/1.1\r\nHost: 127.0.0.1:8765\r\nUpgrade: websocket\r\nSec-WebSocket-Key: x\r\nsec-websocket-protocol: foxglove.websocket.v1\r\n\r\n";

    #[test]
    fn a_viewer_offering_the_first_name_is_offered_under_the_sdks() {
        let renamed = String::from_utf8(rename_offer(OFFER.as_bytes()).expect("renamed")).expect("text");
        assert!(renamed.contains("sec-websocket-protocol: foxglove.sdk.v1\r\n"), "{renamed}");
        assert!(renamed.starts_with("GET / HTTP/1.1\r\nHost: 127.0.0.1:8765\r\n") && renamed.ends_with("\r\n\r\n"));
        // The SDK's answer goes back under the name offered, with what followed it (the first frame).
        let answer = b"HTTP/1.1 101 Switching Protocols\r\nSec-WebSocket-Protocol: foxglove.sdk.v1\r\n\r\n\x81\x02{}";
        let back = rename_answer(answer);
        assert!(back.starts_with(b"HTTP/1.1 101 Switching Protocols\r\nSec-WebSocket-Protocol: foxglove.websocket.v1\r\n\r\n"));
        assert!(back.ends_with(b"\r\n\r\n\x81\x02{}"));
    }

    #[test]
    fn the_sdks_own_names_and_other_requests_pass_as_they_are() {
        let both = OFFER.replace("foxglove.websocket.v1", "foxglove.websocket.v1, foxglove.sdk.v1");
        assert!(rename_offer(both.as_bytes()).is_none());
        let v11 = OFFER.replace("foxglove.websocket.v1", "foxglove.sdk.v1.1");
        assert!(rename_offer(v11.as_bytes()).is_none());
        let none = OFFER.replace("sec-websocket-protocol: foxglove.websocket.v1\r\n", "");
        assert!(rename_offer(none.as_bytes()).is_none());
        assert!(rename_offer(b"GET / HTTP/1.1\r\n").is_none(), "an unfinished header");
        assert_eq!(rename_answer(b"HTTP/1.1 400 Bad Request\r\n\r\n"), b"HTTP/1.1 400 Bad Request\r\n\r\n");
    }
}
