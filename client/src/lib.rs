//! # bellows-client
//!
//! An async client for the `bellows.v1` gRPC API, and the `bellows`
//! command-line tool (`src/bin/bellows`). Joints, poses and their streams
//! come as plain Rust types ([`JointInfo`], [`Pose`], [`StreamItem`], with
//! resume in [`ResumingStream`]); runs, calibrations, device configuration
//! and control use the generated `bellows.v1` messages, re-exported as
//! [`pb`], through the service clients [`Client::runs`],
//! [`Client::calibrations`], [`Client::control`] and
//! [`Client::joint_service`], which carry the connection's token. The CLI's `model` commands run the joint model
//! offline through `bellows-model`; the client never depends on the server
//! or device crates.
//!
//! ```no_run
//! # async fn demo() -> Result<(), bellows_client::ClientError> {
//! let mut c = bellows_client::Client::connect("http://127.0.0.1:50051").await?;
//! for j in c.list_joints().await? {
//!     println!("{} is {}", j.name, j.device_state);
//! }
//! let pose = c.get_pose("joint0").await?;
//! println!("tip at {:?} m", pose.tip_position_m);
//! # Ok(()) }
//! ```

pub mod export;
pub mod runs;
pub mod seeds;

/// The generated `bellows.v1` messages and service clients, so that a caller
/// needs no direct dependency on `bellows-proto`.
pub use bellows_proto::v1 as pb;

use std::time::{Duration, SystemTime};

use bellows_proto::v1::joint_service_client::JointServiceClient;
use thiserror::Error;
use tonic::metadata::{Ascii, MetadataValue};
use tonic::service::Interceptor;
use tonic::service::interceptor::InterceptedService;
use tonic::transport::{Certificate, Channel, ClientTlsConfig, Endpoint};
use tonic::{Code, Status};

/// The samples of one ReadRun message, whether it came as rows or, for a
/// columnar request, as [`pb::RunColumns`].
pub fn batch_samples(batch: pb::ReadRunResponse) -> Result<Vec<pb::RunSample>, ClientError> {
    match batch.columns {
        Some(c) => bellows_proto::columns::rows(&c).map_err(|e| ClientError::Local(e.to_string())),
        None => Ok(batch.samples),
    }
}

/// How a calibration version reads to a person: "model default" for 0, the
/// number otherwise.
pub fn calibration_label(version: u32) -> String {
    if version == 0 { "model default".into() } else { version.to_string() }
}

/// Why a call failed, sorted so that a program (or the CLI's exit code) can react.
#[derive(Debug, Error)]
#[non_exhaustive]
pub enum ClientError {
    /// The server could not be reached, or is shutting down.
    #[error("server unavailable: {0}")]
    Unavailable(String),
    /// No valid token.
    #[error("not authenticated: {0}")]
    Unauthenticated(String),
    /// The token's role does not allow the call.
    #[error("permission denied: {0}")]
    PermissionDenied(String),
    /// The named thing does not exist.
    #[error("not found: {0}")]
    NotFound(String),
    /// The request was malformed or out of range.
    #[error("invalid argument: {0}")]
    InvalidArgument(String),
    /// Something failed here rather than at the server: a file that cannot
    /// be written, a plot that cannot be drawn.
    #[error("{0}")]
    Local(String),
    /// Anything else the server said.
    #[error("{code:?}: {message}")]
    Other {
        /// The gRPC code.
        code: Code,
        /// The server's message.
        message: String,
    },
}

/// Every message down an error's source chain, joined: tonic's own Display
/// of a transport error is only "transport error".
fn chain(e: &(dyn std::error::Error + 'static)) -> String {
    let mut out = e.to_string();
    let mut src = e.source();
    while let Some(s) = src {
        let m = s.to_string();
        if !out.ends_with(&m) {
            out.push_str(": ");
            out.push_str(&m);
        }
        src = s.source();
    }
    out
}

/// A connection failure in words: what failed, and what to do.
fn explain_transport(e: &(dyn std::error::Error + 'static), with_ca: bool) -> String {
    let c = chain(e);
    let hint = if c.contains("HTTPS without TLS enabled") {
        "an https:// address needs --tls-ca, the CA that signed the server's certificate"
    } else if c.contains("UnknownIssuer") || c.contains("unknown issuer") || c.contains("BadSignature") {
        if with_ca {
            "the server's TLS certificate is not signed by the CA given with --tls-ca"
        } else {
            "the server's TLS certificate is not signed by a CA this machine trusts: pass its CA with --tls-ca"
        }
    } else if c.contains("NotValidForName") || c.contains("not valid for name") {
        "the server's TLS certificate is not issued for the name in the address: connect by the name it was issued for"
    } else if c.contains("Expired") || c.contains("expired") {
        "the server's TLS certificate has expired"
    } else if c.contains("InvalidContentType") || c.contains("corrupt message") || c.contains("wrong version number") {
        "the server does not speak TLS here: use an http:// address"
    } else if c.contains("onnection refused") {
        "nothing listens there: is bellowsd running?"
    } else if c.contains("h2 protocol error")
        || c.contains("connection closed")
        || c.contains("broken pipe")
        || c.contains("reset")
        // A TLS server answers plain text with an alert record, 15 03 03 …,
        // which read as an HTTP/2 frame header declares 0x150303 bytes, past
        // the 16 KiB frame limit: how the same mistake shows when the alert
        // wins the race against the close.
        || c.contains("frame with invalid size")
    {
        "the server closed the connection: if it serves TLS, use an https:// address (with --tls-ca)"
    } else {
        ""
    };
    if hint.is_empty() { c } else { format!("{hint} ({c})") }
}

impl From<Status> for ClientError {
    fn from(s: Status) -> Self {
        let m = s.message().to_string();
        // A call whose connection failed (plain text to a TLS port, a server
        // that died mid-stream) is the server being unavailable, not "Unknown".
        // Statuses from the server carry no source; these were made here from a local error.
        if matches!(s.code(), Code::Unknown | Code::Internal)
            && let Some(src) = std::error::Error::source(&s)
        {
            return ClientError::Unavailable(explain_transport(src, false));
        }
        match s.code() {
            Code::Unavailable => ClientError::Unavailable(m),
            Code::Unauthenticated => ClientError::Unauthenticated(m),
            Code::PermissionDenied => ClientError::PermissionDenied(m),
            Code::NotFound => ClientError::NotFound(m),
            Code::InvalidArgument => ClientError::InvalidArgument(m),
            code => ClientError::Other { code, message: m },
        }
    }
}

/// One half's (or the whole joint's) bend.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize)]
pub struct Bend {
    /// u, radians.
    pub u_rad: f64,
    /// v, radians.
    pub v_rad: f64,
    /// Bend angle θ, radians.
    pub theta_rad: f64,
    /// Bend direction φ, radians.
    pub phi_rad: f64,
}

impl From<Option<pb::Bend>> for Bend {
    fn from(b: Option<pb::Bend>) -> Self {
        b.map(|b| Bend { u_rad: b.u_rad, v_rad: b.v_rad, theta_rad: b.theta_rad, phi_rad: b.phi_rad }).unwrap_or_default()
    }
}

/// A pose estimate (bellows.v1.Pose), field for field the Python client's
/// `Pose`: its JSON is `Pose.to_dict()`'s, times as RFC 3339.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Pose {
    /// Sequence number (monotonic per joint within the epoch).
    pub sequence: u64,
    /// The server run (epoch) that numbered it.
    pub epoch: u64,
    /// When the sample was acquired.
    #[serde(serialize_with = "rfc3339_opt")]
    pub acquired_time: Option<SystemTime>,
    /// When the server received it.
    #[serde(serialize_with = "rfc3339_opt")]
    pub host_time: Option<SystemTime>,
    /// [L1a, L2a, L3b, L4b], henries (NaN where a channel was flagged).
    pub inductance_h: Vec<f64>,
    /// Proximal half.
    pub proximal: Bend,
    /// Distal half.
    pub distal: Bend,
    /// The whole joint as one constant-curvature section.
    pub overall: Bend,
    /// Twist about the tip's axis, radians.
    pub twist_rad: f64,
    /// Tip orientation quaternion (x, y, z, w).
    pub orientation_xyzw: [f64; 4],
    /// Tip position, metres.
    pub tip_position_m: [f64; 3],
    /// Lateral displacement of the tip (its x), metres: what no IMU sees.
    pub lateral_displacement_x_m: f64,
    /// Lateral displacement of the tip (its y), metres.
    pub lateral_displacement_y_m: f64,
    /// End of the arm, metres, if configured.
    pub arm_tip_position_m: Option<[f64; 3]>,
    /// The calibration version the estimate was made with (0: the model-generated default).
    pub calibration: u32,
    /// What may be wrong with it.
    pub quality: Quality,
    /// The IMU read as one section, when an IMU is read.
    pub imu: Option<Bend>,
    /// Poses this subscriber missed just before this one (streams only).
    pub missed: u64,
}

/// What may be wrong with a pose: `ok` when nothing is, `valid` when it may be used.
#[derive(Debug, Clone, PartialEq, Default, serde::Serialize)]
pub struct Quality {
    /// No flag is set at all (warnings included).
    pub ok: bool,
    /// The pose may be used: no channel rejected, and the estimate is one the
    /// joint can take. Warnings (amplitude, stale, …) leave it true. Decide on this.
    pub valid: bool,
    /// Why it may not be used, when `valid` is false.
    pub invalid_reasons: Vec<String>,
    /// Each channel's quality flags by name.
    pub channel_flags: Vec<Vec<String>>,
    /// The estimate lies outside the range its calibration was fitted over.
    pub outside_calibrated_range: bool,
    /// Made with the model-generated default, not a fitted calibration.
    pub model_default_calibration: bool,
    /// The last good estimate, held while the channels are rejected.
    pub held: bool,
}

impl Quality {
    /// What is flagged, in words (empty when nothing is).
    pub fn notes(&self) -> Vec<String> {
        let mut notes = Vec::new();
        for (ch, f) in self.channel_flags.iter().enumerate() {
            if !f.is_empty() {
                notes.push(format!("ch{ch}: {}", f.join(",")));
            }
        }
        if self.outside_calibrated_range {
            notes.push("outside calibrated range".into());
        }
        if self.model_default_calibration {
            notes.push("model-default calibration".into());
        }
        if self.held {
            notes.push("held (last good estimate)".into());
        }
        notes
    }
}

fn time(t: Option<prost_types::Timestamp>) -> Option<SystemTime> {
    let t = t?;
    let d = Duration::new(u64::try_from(t.seconds).ok()?, u32::try_from(t.nanos).ok()?);
    SystemTime::UNIX_EPOCH.checked_add(d)
}

/// A time as RFC 3339 in UTC (microseconds), `null` when unknown.
fn rfc3339_opt<S: serde::Serializer>(t: &Option<SystemTime>, s: S) -> Result<S::Ok, S::Error> {
    match t.and_then(|t| t.duration_since(SystemTime::UNIX_EPOCH).ok()) {
        Some(d) => s.serialize_str(&export::rfc3339(i64::try_from(d.as_micros()).unwrap_or(i64::MAX))),
        None => s.serialize_none(),
    }
}

impl From<pb::Pose> for Pose {
    fn from(p: pb::Pose) -> Self {
        let v3 = |v: Option<pb::Vector3>| v.map(|v| [v.x, v.y, v.z]).unwrap_or([f64::NAN; 3]);
        let q = p.quality.unwrap_or_default();
        Pose {
            sequence: p.sequence,
            epoch: p.epoch,
            acquired_time: time(p.acquired_time),
            host_time: time(p.host_time),
            inductance_h: p.inductance_h,
            proximal: p.proximal.into(),
            distal: p.distal.into(),
            overall: p.overall.into(),
            twist_rad: p.twist_rad,
            orientation_xyzw: p.orientation.map(|q| [q.x, q.y, q.z, q.w]).unwrap_or([0.0, 0.0, 0.0, 1.0]),
            tip_position_m: v3(p.tip_position_m),
            lateral_displacement_x_m: p.lateral_displacement_x_m,
            lateral_displacement_y_m: p.lateral_displacement_y_m,
            arm_tip_position_m: p.arm_tip_position_m.map(|v| [v.x, v.y, v.z]),
            calibration: p.calibration,
            quality: Quality {
                ok: q.ok,
                valid: q.valid,
                invalid_reasons: q.invalid_reasons,
                channel_flags: q.channel_flags.into_iter().map(|f| f.flags).collect(),
                outside_calibrated_range: q.outside_calibrated_range,
                model_default_calibration: q.model_default_calibration,
                held: q.held,
            },
            imu: p.imu.map(|b| Some(b).into()),
            missed: 0,
        }
    }
}

/// A joint as `list_joints` reports it.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct JointInfo {
    /// Name.
    pub name: String,
    /// Device state in words ("connected", "reconnecting", …).
    pub device_state: String,
    /// Why, when not connected.
    pub device_state_reason: String,
    /// Bridge firmware.
    pub bridge_firmware: String,
    /// The calibration version in use (0: the model-generated default).
    pub active_calibration: u32,
    /// Samples received.
    pub samples: u64,
    /// CRC errors.
    pub crc_errors: u64,
    /// Samples lost on the link.
    pub samples_lost: u64,
    /// Poses dropped for slow subscribers.
    pub subscriber_drops: u64,
    /// Reconnections.
    pub reconnects: u64,
    /// Times the bridge's output watchdog fired: the host fell silent and the
    /// bridge set its safe outputs on its own.
    pub watchdog_trips: u64,
    /// Times the bridge rebooted in mid-session and was set up again.
    pub bridge_reboots: u64,
    /// Times the LDC1614 was configured again after it stopped converting.
    pub chip_reconfigures: u64,
    /// Times a bridge that had stopped streaming was started again.
    pub bridge_restarts: u64,
    /// The bridge's boots.
    pub bridge: BridgeBoot,
    /// Stream epoch.
    pub epoch: u64,
    /// Last sequence number.
    pub last_sequence: u64,
    /// Device path.
    pub device_path: String,
    /// Who holds the control lease ("" when nobody).
    pub control_holder: String,
    /// Loop timing of the running or last control session.
    pub control_timing: Option<ControlTiming>,
}

/// What the bridge said of itself when it last started.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct BridgeBoot {
    /// Boot frames this server received from the bridge.
    pub boots: u64,
    /// The firmware's own count of boots since power-on.
    pub firmware_boot_count: u32,
    /// Why its MCU last started (`power_on`, `external`, `brown_out`,
    /// `watchdog`, `watchdog_firmware`, `unknown`; "" before a Boot frame).
    pub reset_cause: String,
    /// Falling INTB edges the firmware took since it started.
    pub int0_edges: u64,
    /// Sets it read since it started.
    pub sets_read: u64,
    /// INTB held low at its last status.
    pub intb_low: bool,
    /// Its last STATUS register read, by its own timer, µs.
    pub register_read_us: f64,
    /// The longest data-ready edge to the end of its set's reads, over its last status interval, µs.
    pub edge_to_last_read_max_us: f64,
}

/// Control loop timing, microseconds.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct ControlTiming {
    /// Ticks run.
    pub ticks: u64,
    /// Ticks more than a period late.
    pub overruns: u64,
    /// Tick lateness p50.
    pub jitter_p50_us: f64,
    /// Tick lateness p99.
    pub jitter_p99_us: f64,
    /// Sample arrival → regulator command written, p50.
    pub sample_to_command_p50_us: f64,
    /// Sample arrival → regulator command written, p99.
    pub sample_to_command_p99_us: f64,
}

impl From<pb::Joint> for JointInfo {
    fn from(j: pb::Joint) -> Self {
        let state = pb::DeviceState::try_from(j.device_state).unwrap_or(pb::DeviceState::Unspecified);
        let c = j.counters.unwrap_or_default();
        JointInfo {
            name: j.name,
            device_state: state.as_str_name().trim_start_matches("DEVICE_STATE_").to_lowercase(),
            device_state_reason: j.device_state_reason,
            bridge_firmware: j.bridge_firmware,
            active_calibration: j.active_calibration,
            samples: c.samples,
            crc_errors: c.crc_errors,
            samples_lost: c.samples_lost,
            subscriber_drops: c.subscriber_drops,
            reconnects: c.reconnects,
            watchdog_trips: c.watchdog_trips,
            bridge_reboots: c.bridge_reboots,
            chip_reconfigures: c.chip_reconfigures,
            bridge_restarts: c.bridge_restarts,
            bridge: j
                .bridge
                .map(|b| BridgeBoot {
                    boots: b.boots,
                    firmware_boot_count: b.firmware_boot_count,
                    reset_cause: b.reset_cause,
                    int0_edges: b.int0_edges,
                    sets_read: b.sets_read,
                    intb_low: b.intb_low,
                    register_read_us: b.register_read_us,
                    edge_to_last_read_max_us: b.edge_to_last_read_max_us,
                })
                .unwrap_or_default(),
            epoch: j.epoch,
            last_sequence: j.last_sequence,
            device_path: j.device_path,
            control_holder: j.control_holder,
            control_timing: j.control_timing.map(|t| ControlTiming {
                ticks: t.ticks,
                overruns: t.overruns,
                jitter_p50_us: t.jitter_p50_us,
                jitter_p99_us: t.jitter_p99_us,
                sample_to_command_p50_us: t.sample_to_command_p50_us,
                sample_to_command_p99_us: t.sample_to_command_p99_us,
            }),
        }
    }
}

/// What a pose stream yields.
#[derive(Debug, Clone, PartialEq)]
pub enum StreamItem {
    /// A pose (its `missed`: how many this subscriber missed before it).
    Pose(Box<Pose>),
    /// Sequence numbers that will never arrive, and why.
    Gap {
        /// First missing.
        first: u64,
        /// Last missing.
        last: u64,
        /// Why.
        reason: String,
    },
}

/// How to subscribe.
#[derive(Debug, Clone, Copy, Default)]
pub struct StreamOptions {
    /// Highest rate, Hz (0: every pose).
    pub max_rate_hz: f64,
    /// Every n-th pose.
    pub decimation: u32,
    /// Keep only the newest pose when slow (otherwise a bounded queue).
    pub latest_only: bool,
    /// Queue length (0: server default).
    pub queue_depth: u32,
}

/// Adds `authorization: Bearer <token>` to every call.
#[derive(Clone, Default)]
pub struct TokenInterceptor {
    header: Option<MetadataValue<Ascii>>,
}

impl Interceptor for TokenInterceptor {
    fn call(&mut self, mut req: tonic::Request<()>) -> Result<tonic::Request<()>, Status> {
        if let Some(h) = &self.header {
            req.metadata_mut().insert("authorization", h.clone());
        }
        Ok(req)
    }
}

/// How to reach a server.
#[derive(Debug, Clone, Default)]
pub struct ConnectOptions {
    /// Bearer token, if the server has tokens configured.
    pub token: Option<String>,
    /// PEM of the CA that signed the server's certificate (TLS; use an https:// address).
    pub tls_ca_pem: Option<Vec<u8>>,
    /// Name to check the server's certificate against (default: the address's host).
    pub tls_domain: Option<String>,
}

/// The typed gRPC client with the token interceptor.
pub type JointClient = JointServiceClient<InterceptedService<Channel, TokenInterceptor>>;

/// The typed RunService client with the token interceptor, as [`Client::runs`] gives it.
pub type RunClient = bellows_proto::v1::run_service_client::RunServiceClient<InterceptedService<Channel, TokenInterceptor>>;

/// A connection to a bellows server.
#[derive(Clone)]
pub struct Client {
    joints: JointClient,
    channel: Channel,
    interceptor: TokenInterceptor,
}

impl Client {
    /// Connects to `addr` (e.g. `http://127.0.0.1:50051`) without a token or TLS.
    pub async fn connect(addr: &str) -> Result<Client, ClientError> {
        Self::connect_with(addr, &ConnectOptions::default()).await
    }

    /// Connects to `addr` with a token and/or TLS.
    /// An address without a scheme (`localhost:50051`) is taken as `http://`.
    pub async fn connect_with(addr: &str, opts: &ConnectOptions) -> Result<Client, ClientError> {
        let addr = &if addr.contains("://") { addr.to_string() } else { format!("http://{addr}") };
        let mut endpoint =
            Endpoint::from_shared(addr.to_string()).map_err(|e| ClientError::InvalidArgument(format!("server address {addr:?}: {e}")))?;
        if let Some(ca) = &opts.tls_ca_pem {
            let mut tls = ClientTlsConfig::new().ca_certificate(Certificate::from_pem(ca));
            if let Some(d) = &opts.tls_domain {
                tls = tls.domain_name(d.clone());
            }
            endpoint = endpoint.tls_config(tls).map_err(|e| ClientError::InvalidArgument(format!("TLS: {e}")))?;
        }
        let header = match &opts.token {
            Some(t) => Some(
                format!("Bearer {t}")
                    .parse::<MetadataValue<Ascii>>()
                    .map_err(|_| ClientError::InvalidArgument("the token must be printable ASCII".into()))?,
            ),
            None => None,
        };
        let channel =
            endpoint.connect_timeout(Duration::from_secs(3)).tcp_nodelay(true).connect().await.map_err(|e| {
                ClientError::Unavailable(format!("cannot reach {addr}: {}", explain_transport(&e, opts.tls_ca_pem.is_some())))
            })?;
        let interceptor = TokenInterceptor { header };
        let joints = JointServiceClient::with_interceptor(channel.clone(), interceptor.clone());
        Ok(Client { joints, channel, interceptor })
    }

    /// The underlying channel (for health checks and other services).
    pub fn channel(&self) -> Channel {
        self.channel.clone()
    }

    /// A typed RunService client on the same connection and token.
    pub fn runs(&self) -> RunClient {
        bellows_proto::v1::run_service_client::RunServiceClient::with_interceptor(self.channel.clone(), self.interceptor.clone())
    }

    /// A typed CalibrationService client on the same connection and token.
    pub fn calibrations(
        &self,
    ) -> bellows_proto::v1::calibration_service_client::CalibrationServiceClient<InterceptedService<Channel, TokenInterceptor>> {
        bellows_proto::v1::calibration_service_client::CalibrationServiceClient::with_interceptor(
            self.channel.clone(),
            self.interceptor.clone(),
        )
    }

    /// A typed ControlService client on the same connection and token.
    pub fn control(&self) -> ControlClient {
        bellows_proto::v1::control_service_client::ControlServiceClient::with_interceptor(self.channel.clone(), self.interceptor.clone())
    }

    /// Opens a control session on `joint` (taking its lease); `setpoint` as
    /// (u, v) radians, or `None` to hold where the joint is.
    pub async fn open_control(
        &self,
        joint: &str,
        feedback: pb::FeedbackSource,
        setpoint: Option<(f64, f64)>,
        label: &str,
    ) -> Result<ControlSession, ClientError> {
        ControlSession::open(self.control(), joint, feedback, setpoint, label).await
    }

    /// Open-loop pressures P1…P4 in pascals; returns what was commanded after clamping.
    pub async fn set_pressures(&self, joint: &str, pressures_pa: [f64; 4]) -> Result<Vec<f64>, ClientError> {
        let r = self.control().set_pressures(pb::SetPressuresRequest { joint: joint.into(), pressures_pa: pressures_pa.to_vec() }).await?;
        Ok(r.into_inner().pressures_pa)
    }

    /// Ends any session on `joint` and puts it in its safe state.
    pub async fn stop_control(&self, joint: &str) -> Result<pb::StopResponse, ClientError> {
        Ok(self.control().stop(pb::StopRequest { joint: joint.into() }).await?.into_inner())
    }

    /// The joint's controller configuration.
    pub async fn controller_config(&self, joint: &str) -> Result<pb::ControllerConfig, ClientError> {
        let r = self.control().get_controller_config(pb::GetControllerConfigRequest { joint: joint.into() }).await?;
        r.into_inner().config.ok_or_else(|| ClientError::Other { code: Code::Internal, message: "no config in the reply".into() })
    }

    /// Replaces the joint's controller configuration (validated by the server).
    pub async fn set_controller_config(&self, joint: &str, config: pb::ControllerConfig) -> Result<pb::ControllerConfig, ClientError> {
        let r = self.control().set_controller_config(pb::SetControllerConfigRequest { joint: joint.into(), config: Some(config) }).await?;
        r.into_inner().config.ok_or_else(|| ClientError::Other { code: Code::Internal, message: "no config in the reply".into() })
    }

    /// The token interceptor, to build clients of other services on [`Client::channel`].
    pub fn interceptor(&self) -> TokenInterceptor {
        self.interceptor.clone()
    }

    /// The joints the server owns.
    pub async fn list_joints(&mut self) -> Result<Vec<JointInfo>, ClientError> {
        let r = self.joints.list_joints(pb::ListJointsRequest {}).await?;
        Ok(r.into_inner().joints.into_iter().map(JointInfo::from).collect())
    }

    /// One joint.
    pub async fn get_joint(&mut self, joint: &str) -> Result<JointInfo, ClientError> {
        let r = self.joints.get_joint(pb::GetJointRequest { joint: joint.into() }).await?;
        r.into_inner().joint.map(JointInfo::from).ok_or_else(|| ClientError::Other { code: Code::Internal, message: "empty reply".into() })
    }

    /// The latest pose.
    pub async fn get_pose(&mut self, joint: &str) -> Result<Pose, ClientError> {
        let r = self.joints.get_pose(pb::GetPoseRequest { joint: joint.into() }).await?;
        r.into_inner().pose.map(Pose::from).ok_or_else(|| ClientError::Other { code: Code::Internal, message: "empty reply".into() })
    }

    /// Raw samples of a joint (every `decimation`-th).
    pub async fn stream_raw(&mut self, joint: &str, decimation: u32) -> Result<tonic::Streaming<pb::StreamRawResponse>, ClientError> {
        Ok(self.joints.stream_raw(pb::StreamRawRequest { joint: joint.into(), decimation }).await?.into_inner())
    }

    /// A joint's LDC1614 configuration and tank capacitances (farads).
    pub async fn get_device_config(&mut self, joint: &str) -> Result<(pb::LdcConfig, Vec<f64>), ClientError> {
        let r = self.joints.get_device_config(pb::GetDeviceConfigRequest { joint: joint.into() }).await?.into_inner();
        Ok((r.ldc_config.unwrap_or_default(), r.tank_capacitance_f))
    }

    /// Validates and applies an LDC1614 configuration; returns what is now in force.
    pub async fn set_device_config(&mut self, joint: &str, config: pb::LdcConfig) -> Result<pb::LdcConfig, ClientError> {
        let r = self.joints.set_device_config(pb::SetDeviceConfigRequest { joint: joint.into(), ldc_config: Some(config) }).await?;
        Ok(r.into_inner().ldc_config.unwrap_or_default())
    }

    /// Asks the server to drop and re-establish the joint's device connection.
    pub async fn reconnect_device(&mut self, joint: &str) -> Result<(), ClientError> {
        self.joints.reconnect_device(pb::ReconnectDeviceRequest { joint: joint.into() }).await?;
        Ok(())
    }

    /// The JointService client (with the token), for the calls the methods
    /// above do not wrap, as [`Client::runs`] is for RunService.
    pub fn joint_service(&self) -> JointClient {
        self.joints.clone()
    }

    /// Subscribes to a joint's poses, resuming after `resume` (epoch, last sequence) if given.
    pub async fn stream_pose(
        &mut self,
        joint: &str,
        opts: StreamOptions,
        resume: Option<(u64, u64)>,
    ) -> Result<tonic::Streaming<pb::StreamPoseResponse>, ClientError> {
        let policy = if opts.latest_only { pb::DeliveryPolicy::LatestOnly } else { pb::DeliveryPolicy::Queue };
        let req = pb::StreamPoseRequest {
            joint: joint.into(),
            max_rate_hz: opts.max_rate_hz,
            decimation: opts.decimation,
            policy: policy as i32,
            queue_depth: opts.queue_depth,
            resume: resume.map(|(epoch, last_sequence)| pb::ResumePoint { epoch, last_sequence }),
        };
        Ok(self.joints.stream_pose(req).await?.into_inner())
    }
}

/// A typed ControlService client.
pub type ControlClient = bellows_proto::v1::control_service_client::ControlServiceClient<InterceptedService<Channel, TokenInterceptor>>;

/// An open control session: send setpoints, read the controller's ticks.
///
/// The server's deadman ends the session if nothing is sent for its deadman
/// time (250 ms by default): send setpoints or [`ControlSession::heartbeat`]s
/// more often than that. Dropping the session ends it too, and the joint goes
/// to its safe state.
pub struct ControlSession {
    tx: tokio::sync::mpsc::Sender<pb::ControlRequest>,
    responses: tonic::Streaming<pb::ControlResponse>,
    /// What the server said when it opened the session.
    pub opened: pb::SessionOpened,
}

impl ControlSession {
    async fn open(
        mut client: ControlClient,
        joint: &str,
        feedback: pb::FeedbackSource,
        setpoint: Option<(f64, f64)>,
        label: &str,
    ) -> Result<ControlSession, ClientError> {
        let (tx, rx) = tokio::sync::mpsc::channel(64);
        let open = pb::OpenSession {
            joint: joint.into(),
            feedback: feedback as i32,
            label: label.into(),
            setpoint: setpoint.map(|(u, v)| pb::Setpoint { u_rad: u, v_rad: v }),
        };
        tx.send(pb::ControlRequest { command: Some(pb::control_request::Command::Open(open)) })
            .await
            .map_err(|_| ClientError::Unavailable("control stream closed".into()))?;
        let mut responses = client.control(tokio_stream::wrappers::ReceiverStream::new(rx)).await?.into_inner();
        match responses.message().await? {
            Some(pb::ControlResponse { event: Some(pb::control_response::Event::Opened(opened)) }) => {
                Ok(ControlSession { tx, responses, opened })
            }
            other => Err(ClientError::Other { code: Code::Internal, message: format!("expected `opened`, got {other:?}") }),
        }
    }

    async fn send(&self, c: pb::control_request::Command) -> Result<(), ClientError> {
        self.tx.send(pb::ControlRequest { command: Some(c) }).await.map_err(|_| ClientError::Unavailable("control stream closed".into()))
    }

    /// A new whole-joint setpoint (u, v), radians.
    pub async fn set(&self, u_rad: f64, v_rad: f64) -> Result<(), ClientError> {
        self.send(pb::control_request::Command::Setpoint(pb::Setpoint { u_rad, v_rad })).await
    }

    /// A timed trajectory: (seconds from now, u, v).
    pub async fn trajectory(&self, points: &[(f64, f64, f64)]) -> Result<(), ClientError> {
        let points = points
            .iter()
            .map(|&(t, u, v)| pb::TrajectoryPoint {
                at: Some(prost_types::Duration { seconds: t.trunc() as i64, nanos: (t.fract() * 1e9) as i32 }),
                setpoint: Some(pb::Setpoint { u_rad: u, v_rad: v }),
            })
            .collect();
        self.send(pb::control_request::Command::Trajectory(pb::Trajectory { points })).await
    }

    /// Keeps the deadman satisfied.
    pub async fn heartbeat(&self) -> Result<(), ClientError> {
        self.send(pb::control_request::Command::Heartbeat(pb::Heartbeat {})).await
    }

    /// Ends the session normally; read on to get its `ended` message.
    pub async fn finish(&self) -> Result<(), ClientError> {
        self.send(pb::control_request::Command::Finish(pb::Finish {})).await
    }

    /// The next message from the server (`None` when the stream ended cleanly).
    pub async fn next(&mut self) -> Result<Option<pb::control_response::Event>, ClientError> {
        Ok(self.responses.message().await?.and_then(|m| m.event))
    }
}

/// Converts one stream message.
pub fn stream_item(m: pb::StreamPoseResponse) -> Option<StreamItem> {
    match m.event? {
        pb::stream_pose_response::Event::Pose(p) => Some(StreamItem::Pose(Box::new(Pose { missed: m.missed, ..p.into() }))),
        pb::stream_pose_response::Event::Gap(g) => {
            Some(StreamItem::Gap { first: g.first_sequence, last: g.last_sequence, reason: g.reason })
        }
    }
}

/// A pose stream that survives server restarts and network drops: it
/// reconnects with backoff and resumes after the last sequence it delivered.
pub struct ResumingStream {
    addr: String,
    connect: ConnectOptions,
    joint: String,
    opts: StreamOptions,
    last: Option<(u64, u64)>,
    inner: Option<tonic::Streaming<pb::StreamPoseResponse>>,
}

impl ResumingStream {
    /// A stream of `joint`'s poses from `addr`.
    pub fn new(addr: &str, connect: ConnectOptions, joint: &str, opts: StreamOptions) -> Self {
        ResumingStream { addr: addr.into(), connect, joint: joint.into(), opts, last: None, inner: None }
    }

    /// The next item, reconnecting as often as needed (up to `patience` of trying).
    pub async fn next(&mut self, patience: Duration) -> Result<StreamItem, ClientError> {
        self.next_reporting(patience, &mut |_| {}).await
    }

    /// As [`ResumingStream::next`], telling `retrying` why each time a
    /// connection attempt fails, so that a user sees it is retrying.
    pub async fn next_reporting(
        &mut self,
        patience: Duration,
        retrying: &mut (dyn FnMut(&ClientError) + Send),
    ) -> Result<StreamItem, ClientError> {
        let deadline = tokio::time::Instant::now() + patience;
        let mut backoff = Duration::from_millis(50);
        loop {
            if self.inner.is_none() {
                // A server that is down is retried; a request it refuses is final.
                match Client::connect_with(&self.addr, &self.connect).await {
                    Ok(mut c) => match c.stream_pose(&self.joint, self.opts, self.last).await {
                        Ok(s) => self.inner = Some(s),
                        Err(
                            e @ (ClientError::NotFound(_)
                            | ClientError::InvalidArgument(_)
                            | ClientError::Unauthenticated(_)
                            | ClientError::PermissionDenied(_)),
                        ) => return Err(e),
                        Err(e) => retrying(&e),
                    },
                    Err(e) => retrying(&e),
                }
            }
            if let Some(s) = self.inner.as_mut() {
                match s.message().await {
                    Ok(Some(m)) => {
                        if let Some(item) = stream_item(m) {
                            match &item {
                                StreamItem::Pose(p) => self.last = Some((p.epoch, p.sequence)),
                                StreamItem::Gap { last, .. } if *last != u64::MAX => {
                                    if let Some((e, _)) = self.last {
                                        self.last = Some((e, *last));
                                    }
                                }
                                StreamItem::Gap { .. } => self.last = None,
                            }
                            return Ok(item);
                        }
                    }
                    Ok(None) | Err(_) => self.inner = None,
                }
            }
            if tokio::time::Instant::now() >= deadline {
                return Err(ClientError::Unavailable(format!("no stream from {} for {} s", self.addr, patience.as_secs())));
            }
            tokio::time::sleep(backoff).await;
            backoff = (backoff * 2).min(Duration::from_secs(1));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn plain_text_to_a_tls_port_is_explained_however_h2_reports_it() {
        // The three ways the same mistake has shown: the close first, a reset, or the TLS alert read as a frame.
        for m in [
            "transport error: http2 error: connection error detected: frame with invalid size",
            "transport error: h2 protocol error: error reading a body from connection",
            "transport error: connection closed before message completed",
        ] {
            let said = explain_transport(&std::io::Error::other(m), false);
            assert!(said.starts_with("the server closed the connection: if it serves TLS, use an https:// address"), "{said}");
            assert!(said.contains(m), "the cause is kept: {said}");
        }
        let refused = explain_transport(&std::io::Error::other("Connection refused (os error 111)"), false);
        assert!(refused.starts_with("nothing listens there"), "{refused}");
    }
}
