//! Configuration: flags and environment (clap) over an optional TOML file,
//! validated once into [`Config`] and passed down by value.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

use bellows_device::ldc1614::LdcConfig;
use bellows_device::regulator::RegulatorConfig;
use bellows_model::geometry::JointGeometry;
use serde::Deserialize;

use crate::error::ServerError;

/// Where a joint's bridge is.
#[derive(Debug, Clone, PartialEq)]
pub enum DeviceSource {
    /// The built-in simulated joint, run in-process behind a pseudo-terminal.
    Mock {
        /// Payload on the simulated arm, kg.
        payload_kg: f64,
    },
    /// A serial device path.
    Serial(PathBuf),
}

/// One joint.
#[derive(Debug, Clone)]
pub struct JointConfig {
    /// Its name, used in every call.
    pub name: String,
    /// Its bridge.
    pub device: DeviceSource,
    /// Baud rate of the bridge's port.
    pub baud: u32,
    /// After an open that reset the board: how long the host writes nothing
    /// unless the bridge's Boot frame comes first (docs/bridge-protocol.md,
    /// "Opening the port").
    pub boot_quiet: std::time::Duration,
    /// After an open: how long Identify is sent before the attempt fails.
    pub boot_timeout: std::time::Duration,
    /// IMU serial port, if any.
    pub imu: Option<PathBuf>,
    /// Geometry as built to drawing (snapshotted into runs).
    pub geometry: JointGeometry,
    /// Total tank capacitance per channel as the host believes it, farads.
    pub tank_capacitance_f: [f64; 4],
    /// LDC1614 configuration. Its IDRIVE codes are replaced at start by the
    /// stored drive calibration, or by the model's (crate::drive).
    pub ldc: LdcConfig,
    /// The LDC1614's 7-bit I²C address: 0x2A (ADDR low) or 0x2B (ADDR high).
    pub i2c_address: u8,
    /// Regulator scaling and limits.
    pub regulators: RegulatorConfig,
    /// End-effector arm length on the distal plate, metres (the paper's 38 cm).
    pub arm_length_m: Option<f64>,
    /// Delete this joint's runs older than this.
    pub retention_max_age: Option<std::time::Duration>,
    /// Delete this joint's oldest runs while its samples take more than this many bytes.
    pub retention_max_bytes: Option<u64>,
    /// The controller (changed at run time by SetControllerConfig).
    pub control: crate::control::ControlSettings,
    /// Highest holdout RMSE a calibration may verify at and be activated
    /// without force, degrees (the paper's fit verified at 1.11°).
    pub max_holdout_rmse_deg: f64,
}

impl JointConfig {
    /// The simulated joint's payload, kilograms; `None` for a real joint,
    /// whose payload bellowsd is not told.
    pub fn payload_kg(&self) -> Option<f64> {
        match self.device {
            DeviceSource::Mock { payload_kg } => Some(payload_kg),
            DeviceSource::Serial(_) => None,
        }
    }

    /// The lowest regulator limit of the joint's four outputs, pascals.
    pub fn pressure_limit_pa(&self) -> f64 {
        self.regulators.channels.iter().map(|c| c.limit_pa).fold(f64::INFINITY, f64::min)
    }

    /// The range output `i` (0…3) can command: from its regulator's
    /// minimum to the lower of its limit and P_max, pascals.
    pub fn commandable_pa(&self, i: usize) -> (f64, f64) {
        let c = &self.regulators.channels[i.min(3)];
        (c.pressure_min_pa, c.limit_pa.min(self.control.law.p_max_pa))
    }

    /// P_base, P_max and the rest state against every regulator's range: a
    /// pressure a regulator cannot produce would be answered as set while
    /// the bridge sets another.
    fn check_pressures_against_regulators(&self) -> Result<(), ServerError> {
        let law = &self.control.law;
        let name = &self.name;
        for (i, c) in self.regulators.channels.iter().enumerate() {
            let (lo, hi) = (c.pressure_min_pa, c.limit_pa);
            for (what, p) in [("P_base (p_base_pa)", law.p_base_pa), ("P_max (p_max_pa)", law.p_max_pa)] {
                if !(lo..=hi).contains(&p) {
                    return Err(ServerError::Config(format!(
                        "joint {name}: {what} {p} Pa lies outside regulator {}'s range {lo}–{hi} Pa (pressure_min_pa to limit_pa)",
                        i + 1
                    )));
                }
            }
        }
        if let Some(p) = self.regulators.safe_pa.iter().find(|p| **p > law.p_base_pa) {
            return Err(ServerError::Config(format!(
                "joint {name}: safe_pa {:?} Pa has {p} Pa, above P_base ({} Pa): the rest state may not hold more than the controller's base",
                self.regulators.safe_pa, law.p_base_pa
            )));
        }
        Ok(())
    }
}

impl JointConfig {
    /// A joint with defaults for the paper's geometry.
    pub fn new(name: impl Into<String>, device: DeviceSource) -> Self {
        JointConfig {
            name: name.into(),
            device,
            baud: 1_000_000,
            boot_quiet: std::time::Duration::from_millis(1600),
            boot_timeout: std::time::Duration::from_millis(4000),
            imu: None,
            geometry: JointGeometry::default(),
            tank_capacitance_f: [104e-12; 4],
            ldc: LdcConfig::default(),
            i2c_address: bellows_device::ldc1614::registers::I2C_ADDRESS_LOW,
            regulators: RegulatorConfig::default(),
            arm_length_m: Some(0.38),
            retention_max_age: None,
            retention_max_bytes: None,
            control: crate::control::ControlSettings::default(),
            max_holdout_rmse_deg: 5.0,
        }
    }
}

/// PEM files for TLS.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TlsFiles {
    /// Certificate chain.
    pub cert: PathBuf,
    /// Private key.
    pub key: PathBuf,
}

/// Where the Foxglove live view listens.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FoxgloveListen {
    /// 127.0.0.1:8765, Foxglove's usual port, if it is free; if another
    /// program holds it (another bellowsd, ROS's foxglove_bridge), bellowsd
    /// warns and serves without the view.
    Default,
    /// This address; a failure to bind it is an error. Port 0 picks a free one.
    At(SocketAddr),
    /// No live view.
    Off,
}

impl FoxgloveListen {
    /// The address Foxglove users expect.
    pub const DEFAULT_ADDR: SocketAddr = SocketAddr::new(std::net::IpAddr::V4(std::net::Ipv4Addr::LOCALHOST), 8765);
}

impl std::str::FromStr for FoxgloveListen {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s.trim() {
            "off" => Ok(FoxgloveListen::Off),
            "default" => Ok(FoxgloveListen::Default),
            a => a
                .parse()
                .map(FoxgloveListen::At)
                .map_err(|_| format!("{:?} is not an address (HOST:PORT), \"default\" or \"off\"", crate::limits::clip(a))),
        }
    }
}

/// The Foxglove live view's settings.
#[derive(Debug, Clone, PartialEq)]
pub struct FoxgloveSettings {
    /// Where it listens.
    pub listen: FoxgloveListen,
    /// The scene's and transforms' rate, Hz (pose and raw go at the sample rate).
    pub scene_hz: f64,
    /// Viewers connected at once; more are closed at accept.
    pub max_viewers: usize,
    /// Messages queued per viewer; a viewer further behind loses the oldest.
    pub viewer_queue: usize,
    /// Time a viewer has to send its whole WebSocket upgrade request.
    pub handshake_timeout: Duration,
    /// Time the view waits for a viewer's socket to take a burst; a viewer
    /// that reads nothing for this long is closed and its place freed.
    pub write_timeout: Duration,
    /// Origins whose pages may open the view (a browser sends its page's
    /// origin; native clients send none, and are let in). Any other origin
    /// is answered 403 before the upgrade, so that a page elsewhere cannot
    /// read the joint through `ws://127.0.0.1:8765`.
    pub allowed_origins: Vec<String>,
}

/// The origin of Foxglove's own web app, allowed by default.
pub const FOXGLOVE_APP_ORIGIN: &str = "https://app.foxglove.dev";

impl Default for FoxgloveSettings {
    fn default() -> Self {
        FoxgloveSettings {
            listen: FoxgloveListen::Default,
            scene_hz: 60.0,
            max_viewers: 16,
            viewer_queue: 1024,
            handshake_timeout: Duration::from_secs(10),
            write_timeout: Duration::from_secs(5),
            allowed_origins: vec![FOXGLOVE_APP_ORIGIN.to_string()],
        }
    }
}

impl FoxgloveSettings {
    /// Checks the numbers, and that a non-loopback address was asked for
    /// with `insecure`: the view carries no token and no TLS.
    pub fn validate(&self, insecure: bool) -> Result<(), ServerError> {
        if !(self.scene_hz.is_finite() && self.scene_hz > 0.0 && self.scene_hz <= 1000.0) {
            return Err(ServerError::Config(format!("foxglove_scene_hz {} must be above 0 and at most 1000", self.scene_hz)));
        }
        if !(1..=1024).contains(&self.max_viewers) {
            return Err(ServerError::Config(format!("foxglove_max_viewers {} must be 1 to 1024", self.max_viewers)));
        }
        if !(16..=1_000_000).contains(&self.viewer_queue) {
            return Err(ServerError::Config(format!("foxglove_viewer_queue {} must be 16 to 1000000 messages", self.viewer_queue)));
        }
        if self.write_timeout < Duration::from_millis(100) || self.write_timeout > Duration::from_secs(300) {
            return Err(ServerError::Config("foxglove_write_timeout_s must be 0.1 to 300 s".into()));
        }
        if let Some(o) = self.allowed_origins.iter().find(|o| !valid_origin(o)) {
            return Err(ServerError::Config(format!(
                "foxglove.allowed_origins {:?} is not an origin (scheme://host[:port], no path, e.g. \"https://app.foxglove.dev\")",
                crate::limits::clip(o)
            )));
        }
        if self.handshake_timeout.is_zero() || self.handshake_timeout > Duration::from_secs(300) {
            return Err(ServerError::Config("the Foxglove handshake timeout must be above 0 and at most 300 s".into()));
        }
        if let FoxgloveListen::At(a) = self.listen
            && !a.ip().is_loopback()
            && !insecure
        {
            return Err(ServerError::Config(format!(
                "refusing to serve the Foxglove view on {a}: the Foxglove WebSocket protocol carries no token and bellowsd serves it without TLS, so anyone who reaches the port sees every joint; pass --insecure to do it anyway"
            )));
        }
        Ok(())
    }
}

/// Whether `o` is an origin as a browser sends it: `scheme://host[:port]`.
fn valid_origin(o: &str) -> bool {
    let Some((scheme, rest)) = o.split_once("://") else { return false };
    !scheme.is_empty()
        && scheme.chars().all(|c| c.is_ascii_alphanumeric() || "+-.".contains(c))
        && !rest.is_empty()
        && !rest.contains(['/', '?', '#', ' '])
        && o.is_ascii()
}

/// Default of `resume_poses_max`: poses in flight for every resumed stream together.
pub const DEFAULT_RESUME_POSES_MAX: usize = 65_536;
/// Default of `resume_poses_per_caller`.
pub const DEFAULT_RESUME_POSES_PER_CALLER: usize = 16_384;

/// The default number of heavy-work threads: all cores but one, at least one.
pub fn default_heavy_threads() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get().saturating_sub(1).max(1))
}

/// The validated server configuration.
#[derive(Debug, Clone)]
pub struct Config {
    /// Address to listen on.
    pub listen: SocketAddr,
    /// SQLite database of run logs (created if missing).
    pub db: PathBuf,
    /// The joints.
    pub joints: Vec<JointConfig>,
    /// How long poses stay in memory for resuming streams.
    pub ring: Duration,
    /// Allow a non-loopback listener without TLS and tokens.
    pub insecure: bool,
    /// Bearer tokens; none means every caller is an `anonymous` admin (loopback only).
    pub tokens: Vec<crate::auth::TokenEntry>,
    /// TLS certificate chain and key (PEM files), if TLS is on.
    pub tls: Option<TlsFiles>,
    /// Time allowed for a graceful shutdown.
    pub shutdown_grace: Duration,
    /// Connections open at once on the gRPC port; more are closed at accept.
    pub max_connections: usize,
    /// Written atomically once every listener is bound and the store is open:
    /// `{"grpc": "ADDR", "foxglove": "ADDR" or null, "pid": N}`, so that a
    /// caller that asked for port 0 learns the port without racing for it.
    pub ready_file: Option<PathBuf>,
    /// The Foxglove live view.
    pub foxglove: FoxgloveSettings,
    /// Threads for heavy work (fits, exports, whole-run reads): at most all
    /// cores but one, so that the sample path always has a core (the heavy-work pool).
    pub heavy_threads: usize,
    /// Heavy jobs waiting at once; more are refused with RESOURCE_EXHAUSTED.
    pub heavy_queue_max: usize,
    /// Poses read back from the run log for resumed streams and not yet sent, in all.
    pub resume_poses_max: usize,
    /// The same, for each caller (a token's name, or anonymous).
    pub resume_poses_per_caller: usize,
    /// HTTP/2 streams open at once on one connection (max_concurrent_streams).
    pub max_streams_per_connection: u32,
    /// The clock every joint's link, pipeline, control sessions and the run
    /// writer share: the real one, or a test's [`bellows_device::clock::MockClock`].
    pub clock: bellows_device::clock::SharedClock,
}

impl Config {
    /// One simulated joint `joint0` on 127.0.0.1:50051, runs in `bellows.db` in the working directory.
    pub fn default_mock() -> Self {
        Config {
            listen: SocketAddr::from(([127, 0, 0, 1], 50051)),
            db: PathBuf::from("bellows.db"),
            joints: vec![JointConfig::new("joint0", DeviceSource::Mock { payload_kg: 0.0 })],
            ring: Duration::from_secs(10),
            insecure: false,
            tokens: Vec::new(),
            tls: None,
            shutdown_grace: Duration::from_secs(5),
            max_connections: crate::net::ConnectionLimits::default().max_connections,
            ready_file: None,
            foxglove: FoxgloveSettings::default(),
            heavy_threads: default_heavy_threads(),
            heavy_queue_max: 64,
            resume_poses_max: DEFAULT_RESUME_POSES_MAX,
            resume_poses_per_caller: DEFAULT_RESUME_POSES_PER_CALLER,
            max_streams_per_connection: 128,
            clock: bellows_device::clock::real(),
        }
    }

    /// Checks everything; the error names the first fault.
    #[allow(
        clippy::too_many_lines,
        reason = "one check after another over the whole configuration, each with its own message; split, the order of the checks (the first fault named) would be harder to see"
    )]
    pub fn validate(&self) -> Result<(), ServerError> {
        if self.joints.is_empty() {
            return Err(ServerError::Config("at least one joint is needed".into()));
        }
        for (i, j) in self.joints.iter().enumerate() {
            if j.name.is_empty() || !j.name.chars().all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_') {
                return Err(ServerError::Config(format!(
                    "joint name {:?} must be non-empty letters, digits, '-' or '_'",
                    crate::limits::clip(&j.name)
                )));
            }
            crate::limits::chars(&format!("joint name {:?}", crate::limits::clip(&j.name)), &j.name, crate::limits::JOINT_NAME_MAX_CHARS)
                .map_err(|e| ServerError::Config(e.to_string()))?;
            if self.joints[..i].iter().any(|k| k.name == j.name) {
                return Err(ServerError::Config(format!("joint name {:?} is used twice", j.name)));
            }
            j.geometry.validate().map_err(|e| ServerError::Config(format!("joint {}: {e}", j.name)))?;
            j.ldc.validate().map_err(|e| ServerError::Config(format!("joint {}: {e}", j.name)))?;
            if !(0x2A..=0x2B).contains(&j.i2c_address) {
                return Err(ServerError::Config(format!(
                    "joint {}: ldc.i2c_address {:#04x} is not an LDC1614's (0x2a with ADDR low, 0x2b with ADDR high)",
                    j.name, j.i2c_address
                )));
            }
            j.regulators.validate().map_err(|e| ServerError::Config(format!("joint {}: {e}", j.name)))?;
            j.control.validate(j.pressure_limit_pa()).map_err(|e| ServerError::Config(format!("joint {}: {e}", j.name)))?;
            j.check_pressures_against_regulators()?;
            if !(1_200..=4_000_000).contains(&j.baud) {
                return Err(ServerError::Config(format!(
                    "joint {}: baud {} must be 1200 to 4000000 (0 is B0, which hangs up a real tty)",
                    j.name, j.baud
                )));
            }
            if j.boot_timeout > std::time::Duration::from_secs(60) || j.boot_quiet >= j.boot_timeout {
                return Err(ServerError::Config(format!(
                    "joint {}: boot_quiet_ms {} must be shorter than boot_timeout_ms {}, which is at most 60000",
                    j.name,
                    j.boot_quiet.as_millis(),
                    j.boot_timeout.as_millis()
                )));
            }
            if let Some(c) = j.tank_capacitance_f.iter().find(|c| !c.is_finite() || **c <= 0.0) {
                return Err(ServerError::Config(format!("joint {}: tank capacitance {c} F must be positive", j.name)));
            }
            if !j.max_holdout_rmse_deg.is_finite() || j.max_holdout_rmse_deg <= 0.0 {
                return Err(ServerError::Config(format!(
                    "joint {}: max_holdout_rmse_deg {} must be a positive number of degrees",
                    j.name, j.max_holdout_rmse_deg
                )));
            }
            if let Some(a) = j.arm_length_m
                && (!a.is_finite() || a < 0.0)
            {
                return Err(ServerError::Config(format!("joint {}: arm length {a} m must be non-negative", j.name)));
            }
        }
        if !(1..=65_536).contains(&self.max_connections) {
            return Err(ServerError::Config(format!("max_connections {} must be 1 to 65536", self.max_connections)));
        }
        self.foxglove.validate(self.insecure)?;
        let most = default_heavy_threads();
        if !(1..=most).contains(&self.heavy_threads) {
            return Err(ServerError::Config(format!(
                "heavy_threads {} must be 1 to {most} (all cores but one: heavy work must leave the sample path a core)",
                self.heavy_threads
            )));
        }
        if !(256..=10_000_000).contains(&self.resume_poses_max) || !(256..=self.resume_poses_max).contains(&self.resume_poses_per_caller) {
            return Err(ServerError::Config(format!(
                "resume_poses_max {} must be 256 to 10000000, and resume_poses_per_caller {} 256 to resume_poses_max \
                 (a resumed stream reads pages of 256 poses)",
                self.resume_poses_max, self.resume_poses_per_caller
            )));
        }
        if !(1..=10_000).contains(&self.max_streams_per_connection) {
            return Err(ServerError::Config(format!("max_streams_per_connection {} must be 1 to 10000", self.max_streams_per_connection)));
        }
        if !(1..=4096).contains(&self.heavy_queue_max) {
            return Err(ServerError::Config(format!("heavy_queue_max {} must be 1 to 4096 jobs", self.heavy_queue_max)));
        }
        if self.ring.is_zero() || self.ring > Duration::from_secs(600) {
            return Err(ServerError::Config(format!(
                "ring_seconds {} must be above 0 and at most 600 (the in-memory ring of recent poses)",
                self.ring.as_secs_f64()
            )));
        }
        let protected = self.tls.is_some() && !self.tokens.is_empty();
        if !self.listen.ip().is_loopback() && !protected && !self.insecure {
            return Err(ServerError::Config(format!(
                "refusing to listen on {} without TLS and tokens; pass --insecure to do it anyway",
                self.listen
            )));
        }
        for (i, t) in self.tokens.iter().enumerate() {
            if t.token.trim().is_empty() {
                return Err(ServerError::Config(format!("token of {:?} is blank", crate::limits::clip(&t.name))));
            }
            // HTTP/2 header values are visible ASCII: a token with anything
            // else (a zero-width space, NUL, a letter with an accent) is one
            // that no client can send, so it is refused rather than stored.
            if let Some(c) = t.token.chars().find(|c| !c.is_ascii_graphic()) {
                return Err(ServerError::Config(format!(
                    "token of {:?} holds {:?} (U+{:04X}): a token must be visible ASCII (no spaces or control characters), \
                     since it travels in an HTTP/2 header",
                    crate::limits::clip(&t.name),
                    c,
                    u32::from(c)
                )));
            }
            if t.token.chars().count() < 16 || t.name.trim().is_empty() {
                return Err(ServerError::Config(format!("token {:?} needs a name and at least 16 characters of secret", t.name)));
            }
            if self.tokens[..i].iter().any(|u| u.token == t.token) {
                return Err(ServerError::Config(format!("token of {:?} is also another's", t.name)));
            }
        }
        Ok(())
    }
}

/// The TOML file's shape (every field optional; flags override it).
#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FileConfig {
    /// Listen address.
    pub listen: Option<SocketAddr>,
    /// Database path.
    pub db: Option<PathBuf>,
    /// Seconds of poses kept in memory.
    pub ring_seconds: Option<f64>,
    /// Joints.
    #[serde(default)]
    pub joints: Vec<FileJoint>,
    /// Bearer tokens.
    #[serde(default)]
    pub tokens: Vec<crate::auth::TokenEntry>,
    /// TLS files.
    pub tls: Option<TlsFiles>,
    /// Connections open at once on the gRPC port (256).
    pub max_connections: Option<usize>,
    /// The Foxglove live view's address: HOST:PORT, "default" (127.0.0.1:8765 if free) or "off".
    pub foxglove_listen: Option<String>,
    /// The live view's scene and transform rate, Hz (60).
    pub foxglove_scene_hz: Option<f64>,
    /// Viewers connected at once (16).
    pub foxglove_max_viewers: Option<usize>,
    /// Messages queued per viewer (1024).
    pub foxglove_viewer_queue: Option<usize>,
    /// Seconds a viewer's socket may take no data before the viewer is closed (5).
    pub foxglove_write_timeout_s: Option<f64>,
    /// The view's `[foxglove]` table.
    pub foxglove: Option<FileFoxglove>,
    /// Threads for heavy work: fits, exports, whole-run reads (all cores but one).
    pub heavy_threads: Option<usize>,
    /// Heavy jobs waiting at once before more are refused (64).
    pub heavy_queue_max: Option<usize>,
    /// Poses read back for resumed streams and not yet sent, in all (65536).
    pub resume_poses_max: Option<usize>,
    /// The same, per caller (16384).
    pub resume_poses_per_caller: Option<usize>,
    /// HTTP/2 streams open at once on one connection (128).
    pub max_streams_per_connection: Option<u32>,
}

/// The `[foxglove]` table of the TOML file.
#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FileFoxglove {
    /// Origins whose pages may open the view; requests without an Origin
    /// (native clients) are always let in. Default: Foxglove's web app.
    pub allowed_origins: Option<Vec<String>>,
}

/// One joint in the TOML file.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FileJoint {
    /// Name.
    pub name: String,
    /// "mock" or a serial path.
    pub device: String,
    /// Baud rate.
    pub baud: Option<u32>,
    /// Quiet time after an open that reset the board, ms.
    pub boot_quiet_ms: Option<u64>,
    /// Time to keep sending Identify after an open, ms.
    pub boot_timeout_ms: Option<u64>,
    /// IMU serial path.
    pub imu: Option<PathBuf>,
    /// Payload of the mock, kg.
    pub mock_payload_kg: Option<f64>,
    /// Tank capacitance per channel, farads.
    pub tank_capacitance_f: Option<[f64; 4]>,
    /// Arm length, metres.
    pub arm_length_m: Option<f64>,
    /// Geometry overrides.
    pub geometry: Option<JointGeometry>,
    /// Retention: maximum age of runs, days.
    pub retention_max_age_days: Option<f64>,
    /// Retention: maximum bytes of samples.
    pub retention_max_bytes: Option<u64>,
    /// The controller; fields left out keep their defaults (docs/control.md).
    pub controller: Option<FileController>,
    /// How the LDC1614 is wired on this joint's board.
    pub ldc: Option<FileLdc>,
    /// Highest holdout RMSE of a calibration activated without force, degrees (5).
    pub max_holdout_rmse_deg: Option<f64>,
    /// The regulators' scaling, per channel (docs/hardware.md, "Regulators").
    pub regulators: Option<FileRegulators>,
}

/// The regulators in the TOML file: `all` sets every channel, `channels`
/// (exactly four tables, regulators 1…4) sets each; a field left out keeps
/// the value before it (the default, or `all`'s).
#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FileRegulators {
    /// Fields for all four channels.
    pub all: Option<FileRegulatorChannel>,
    /// Fields per channel, regulators 1…4.
    pub channels: Option<Vec<FileRegulatorChannel>>,
    /// The rest state's pressures (the bridge watchdog's safe outputs),
    /// pascals: one uniform pressure at or below P_base (P_base if left out).
    pub safe_pa: Option<[f64; 4]>,
    /// How far the rest state's four pressures may differ, pascals (5000).
    pub safe_tolerance_pa: Option<f64>,
}

/// One regulator's scaling in the TOML file (fields as in `RegulatorChannel`).
#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FileRegulatorChannel {
    /// Voltage the DAC stage puts out at full scale (10 V behind the board's ×2 stage).
    pub dac_full_scale_v: Option<f64>,
    /// Command signal at the regulator's lowest pressure, volts (the signal range's start).
    pub signal_min_v: Option<f64>,
    /// Command signal at its highest pressure, volts.
    pub signal_max_v: Option<f64>,
    /// Gauge pressure at the lowest signal, pascals (the offset).
    pub pressure_min_pa: Option<f64>,
    /// Gauge pressure at the highest signal, pascals (offset + span).
    pub pressure_max_pa: Option<f64>,
    /// Highest pressure this output may command, pascals.
    pub limit_pa: Option<f64>,
    /// The monitor voltage that reads as the ADC's full scale; leave out without a monitor.
    pub monitor_full_scale_v: Option<f64>,
}

impl FileRegulatorChannel {
    fn apply(&self, c: &mut bellows_device::regulator::RegulatorChannel) {
        let set = |dst: &mut f64, v: Option<f64>| {
            if let Some(v) = v {
                *dst = v;
            }
        };
        set(&mut c.dac_full_scale_v, self.dac_full_scale_v);
        set(&mut c.signal_min_v, self.signal_min_v);
        set(&mut c.signal_max_v, self.signal_max_v);
        set(&mut c.pressure_min_pa, self.pressure_min_pa);
        set(&mut c.pressure_max_pa, self.pressure_max_pa);
        set(&mut c.limit_pa, self.limit_pa);
        if self.monitor_full_scale_v.is_some() {
            c.monitor_full_scale_v = self.monitor_full_scale_v;
        }
    }
}

impl FileRegulators {
    fn apply(&self, r: &mut RegulatorConfig) -> Result<(), String> {
        if let Some(all) = &self.all {
            for c in &mut r.channels {
                all.apply(c);
            }
        }
        if let Some(chs) = &self.channels {
            if chs.len() != 4 {
                return Err(format!("regulators.channels has {} tables; it needs four, regulators 1…4 in order", chs.len()));
            }
            for (c, f) in r.channels.iter_mut().zip(chs) {
                f.apply(c);
            }
        }
        if let Some(s) = self.safe_pa {
            r.safe_pa = s;
        }
        if let Some(t) = self.safe_tolerance_pa {
            r.safe_tolerance_pa = t;
        }
        Ok(())
    }
}

/// A joint's LDC1614 board wiring in the TOML file.
#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FileLdc {
    /// The chip's 7-bit I²C address: 0x2A (ADDR low, the default) or 0x2B (ADDR high).
    pub i2c_address: Option<u8>,
    /// The reference clock: "internal" for the chip's oscillator, or the
    /// frequency of the clock on CLKIN in hertz (TI's EVM: 40e6, the default).
    pub clock: Option<FileClock>,
}

/// The reference clock in the TOML file: `clock = "internal"` or `clock = 40e6`.
#[derive(Debug, Deserialize)]
#[serde(untagged)]
pub enum FileClock {
    /// A CLKIN frequency, hertz.
    ClkinHz(f64),
    /// A name: only "internal" is one.
    Named(String),
}

impl FileLdc {
    /// Applies the given fields to `j`.
    fn apply(&self, j: &mut JointConfig) -> Result<(), ServerError> {
        if let Some(a) = self.i2c_address {
            j.i2c_address = a;
        }
        use bellows_device::ldc1614::ClockSource;
        match &self.clock {
            None => {}
            Some(FileClock::ClkinHz(f)) => j.ldc.clock = ClockSource::External { f_clk_hz: *f },
            // DS-A §6.5: 35–55 MHz, 43.4 MHz typical. The host converts with the typical figure;
            // the part's own error is a scale on every frequency, which calibration absorbs.
            Some(FileClock::Named(n)) if n == "internal" => j.ldc.clock = ClockSource::Internal { f_clk_hz: 43.4e6 },
            Some(FileClock::Named(n)) => {
                return Err(ServerError::Config(format!(
                    "ldc.clock = {n:?}: write \"internal\" or the CLKIN frequency in hertz (e.g. 40e6)"
                )));
            }
        }
        Ok(())
    }
}

/// A joint's controller in the TOML file (SI, with times in milliseconds).
#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FileController {
    /// k_p, 1/s.
    pub k_p_per_s: Option<f64>,
    /// k_d.
    pub k_d: Option<f64>,
    /// a_p, Pa/rad.
    pub a_p_pa_per_rad: Option<f64>,
    /// P_base, Pa.
    pub p_base_pa: Option<f64>,
    /// P_max, Pa.
    pub p_max_pa: Option<f64>,
    /// Loop period, ms.
    pub loop_period_ms: Option<f64>,
    /// Ticks in the derivative's regression.
    pub derivative_ticks: Option<usize>,
    /// Deadman, ms.
    pub deadman_ms: Option<f64>,
    /// "base" or "hold".
    pub safe_state: Option<crate::control::SafePolicy>,
    /// Stale-sample limit, ms.
    pub max_sample_age_ms: Option<f64>,
    /// Fault hold, ms.
    pub fault_hold_ms: Option<f64>,
}

impl FileController {
    /// Applies the given fields over `c`; durations that are not finite and non-negative are errors.
    pub fn apply(&self, c: &mut crate::control::ControlSettings) -> Result<(), ServerError> {
        let ms = |what: &str, v: f64| {
            std::time::Duration::try_from_secs_f64(v / 1e3)
                .map_err(|_| ServerError::Config(format!("controller.{what} = {v} ms is not a duration")))
        };
        let law = &mut c.law;
        law.k_p_per_s = self.k_p_per_s.unwrap_or(law.k_p_per_s);
        law.k_d = self.k_d.unwrap_or(law.k_d);
        law.a_p_pa_per_rad = self.a_p_pa_per_rad.unwrap_or(law.a_p_pa_per_rad);
        law.p_base_pa = self.p_base_pa.unwrap_or(law.p_base_pa);
        law.p_max_pa = self.p_max_pa.unwrap_or(law.p_max_pa);
        law.derivative_ticks = self.derivative_ticks.unwrap_or(law.derivative_ticks);
        if let Some(v) = self.loop_period_ms {
            law.period_s = ms("loop_period_ms", v)?.as_secs_f64();
        }
        if let Some(v) = self.deadman_ms {
            c.deadman = ms("deadman_ms", v)?;
        }
        if let Some(v) = self.max_sample_age_ms {
            c.max_sample_age = ms("max_sample_age_ms", v)?;
        }
        if let Some(v) = self.fault_hold_ms {
            c.fault_hold = ms("fault_hold_ms", v)?;
        }
        if let Some(p) = self.safe_state {
            c.safe_state = p;
        }
        Ok(())
    }
}

impl FileJoint {
    /// Into a joint configuration.
    pub fn into_joint(self) -> Result<JointConfig, ServerError> {
        let device = if self.device == "mock" {
            DeviceSource::Mock { payload_kg: self.mock_payload_kg.unwrap_or(0.0) }
        } else {
            DeviceSource::Serial(PathBuf::from(self.device))
        };
        let mut j = JointConfig::new(self.name, device);
        if let Some(b) = self.baud {
            j.baud = b;
        }
        if let Some(ms) = self.boot_quiet_ms {
            j.boot_quiet = std::time::Duration::from_millis(ms);
        }
        if let Some(ms) = self.boot_timeout_ms {
            j.boot_timeout = std::time::Duration::from_millis(ms);
        }
        j.imu = self.imu;
        if let Some(c) = self.tank_capacitance_f {
            j.tank_capacitance_f = c;
        }
        if self.arm_length_m.is_some() {
            j.arm_length_m = self.arm_length_m;
        }
        if let Some(g) = self.geometry {
            j.geometry = g;
        }
        j.retention_max_age =
            self.retention_max_age_days.and_then(|d| std::time::Duration::try_from_secs_f64(d * 86_400.0).ok()).filter(|d| !d.is_zero());
        j.retention_max_bytes = self.retention_max_bytes;
        if let Some(c) = &self.controller {
            c.apply(&mut j.control).map_err(|e| ServerError::Config(format!("joint {}: {e}", j.name)))?;
        }
        // The rest state is P_base unless the file names another.
        j.regulators.safe_pa = [j.control.law.p_base_pa; 4];
        if let Some(r) = self.max_holdout_rmse_deg {
            j.max_holdout_rmse_deg = r;
        }
        if let Some(l) = &self.ldc {
            l.apply(&mut j).map_err(|e| ServerError::Config(format!("joint {}: {e}", j.name)))?;
        }
        if let Some(r) = &self.regulators {
            r.apply(&mut j.regulators).map_err(|e| ServerError::Config(format!("joint {}: {e}", j.name)))?;
        }
        Ok(j)
    }
}

/// What bellowsd's flags (and their environment variables) set, over the
/// configuration file.
#[derive(Debug, Clone, Default)]
pub struct Flags {
    /// `--listen`.
    pub listen: Option<SocketAddr>,
    /// `--db`.
    pub db: Option<PathBuf>,
    /// `--device`: "mock" or a serial path, for the first joint.
    pub device: Option<String>,
    /// `--imu`: the first joint's IMU.
    pub imu: Option<PathBuf>,
    /// `--insecure`.
    pub insecure: bool,
    /// `--max-connections`.
    pub max_connections: Option<usize>,
    /// `--ready-file`.
    pub ready_file: Option<PathBuf>,
    /// `--foxglove`.
    pub foxglove: Option<FoxgloveListen>,
}

impl Config {
    /// The server's configuration: the defaults (one simulated joint), then
    /// the file `file` = (its name, for messages; its text) if given, then
    /// the flags; validated once, whole.
    pub fn load(file: Option<(&str, &str)>, flags: Flags) -> Result<Config, ServerError> {
        let mut cfg = Config::default_mock();
        if let Some((source, text)) = file {
            let parsed: FileConfig = toml::from_str(text).map_err(|e| ServerError::Config(format!("parsing {source}: {e}")))?;
            cfg.apply_file(parsed, source)?;
        }
        cfg.apply_flags(flags);
        cfg.validate()?;
        Ok(cfg)
    }

    fn apply_file(&mut self, file: FileConfig, source: &str) -> Result<(), ServerError> {
        if let Some(l) = file.listen {
            self.listen = l;
        }
        if let Some(d) = file.db {
            self.db = d;
        }
        if let Some(r) = file.ring_seconds {
            // The range is validate()'s to check; here only that it is a duration.
            self.ring = Duration::try_from_secs_f64(r)
                .map_err(|_| ServerError::Config(format!("{source}: ring_seconds {r} is not a number of seconds")))?;
        }
        if !file.joints.is_empty() {
            self.joints = file.joints.into_iter().map(|j| j.into_joint()).collect::<Result<_, _>>()?;
        }
        self.tokens = file.tokens;
        self.tls = file.tls;
        if let Some(m) = file.max_connections {
            self.max_connections = m;
        }
        if let Some(n) = file.heavy_threads {
            self.heavy_threads = n;
        }
        if let Some(n) = file.heavy_queue_max {
            self.heavy_queue_max = n;
        }
        if let Some(n) = file.resume_poses_max {
            self.resume_poses_max = n;
        }
        if let Some(n) = file.resume_poses_per_caller {
            self.resume_poses_per_caller = n;
        }
        if let Some(n) = file.max_streams_per_connection {
            self.max_streams_per_connection = n;
        }
        if let Some(l) = &file.foxglove_listen {
            self.foxglove.listen = l.parse().map_err(|e| ServerError::Config(format!("{source}: foxglove_listen: {e}")))?;
        }
        if let Some(hz) = file.foxglove_scene_hz {
            self.foxglove.scene_hz = hz;
        }
        if let Some(n) = file.foxglove_max_viewers {
            self.foxglove.max_viewers = n;
        }
        if let Some(n) = file.foxglove_viewer_queue {
            self.foxglove.viewer_queue = n;
        }
        if let Some(t) = file.foxglove_write_timeout_s {
            self.foxglove.write_timeout = Duration::try_from_secs_f64(t)
                .map_err(|_| ServerError::Config(format!("{source}: foxglove_write_timeout_s {t} is not a number of seconds")))?;
        }
        if let Some(o) = file.foxglove.and_then(|f| f.allowed_origins) {
            self.foxglove.allowed_origins = o;
        }
        Ok(())
    }

    fn apply_flags(&mut self, flags: Flags) {
        if let Some(l) = flags.listen {
            self.listen = l;
        }
        if let Some(d) = flags.db {
            self.db = d;
        }
        if let Some(dev) = flags.device {
            let device = if dev == "mock" { DeviceSource::Mock { payload_kg: 0.0 } } else { DeviceSource::Serial(dev.into()) };
            match self.joints.first_mut() {
                Some(j) => j.device = device,
                None => self.joints.push(JointConfig::new("joint0", device)),
            }
        }
        if let Some(imu) = flags.imu
            && let Some(j) = self.joints.first_mut()
        {
            j.imu = Some(imu);
        }
        self.insecure = flags.insecure;
        if let Some(m) = flags.max_connections {
            self.max_connections = m;
        }
        self.ready_file = flags.ready_file;
        if let Some(f) = flags.foxglove {
            self.foxglove.listen = f;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_foxglove_view_is_loopback_only_unless_insecure() {
        assert_eq!("off".parse::<FoxgloveListen>(), Ok(FoxgloveListen::Off));
        assert_eq!("default".parse::<FoxgloveListen>(), Ok(FoxgloveListen::Default));
        assert_eq!("127.0.0.1:0".parse::<FoxgloveListen>(), Ok(FoxgloveListen::At("127.0.0.1:0".parse().expect("addr"))));
        assert!("8765".parse::<FoxgloveListen>().unwrap_err().contains("not an address"));
        let mut c = Config::default_mock();
        c.foxglove.listen = "0.0.0.0:8765".parse().expect("an address");
        let e = c.validate().unwrap_err().to_string();
        assert!(e.contains("refusing to serve the Foxglove view on 0.0.0.0:8765") && e.contains("--insecure"), "{e}");
        // Tokens and TLS protect gRPC, not the view: it is still refused.
        c.tls = Some(TlsFiles { cert: "c.pem".into(), key: "k.pem".into() });
        assert!(c.validate().is_err());
        c.tls = None;
        c.insecure = true;
        c.listen = "0.0.0.0:50051".parse().expect("addr");
        assert!(c.validate().is_ok());
        c.foxglove.scene_hz = 0.0;
        assert!(c.validate().unwrap_err().to_string().contains("foxglove_scene_hz"));
        c.foxglove = FoxgloveSettings { max_viewers: 0, ..FoxgloveSettings::default() };
        assert!(c.validate().unwrap_err().to_string().contains("foxglove_max_viewers"));
    }

    /// The rest state is one uniform pressure at or below P_base, P_base by
    /// default; every pressure the controller may ask for is one each
    /// regulator can produce; the regulators' scaling and the link's baud
    /// have physical bounds.
    #[test]
    fn the_rest_state_and_the_regulators_are_checked_at_start() {
        let joint = |toml: &str| -> Result<Config, String> {
            let f: FileConfig =
                toml::from_str(&format!("[[joints]]\nname = \"j\"\ndevice = \"mock\"\n{toml}")).map_err(|e| e.to_string())?;
            let mut c = Config::default_mock();
            c.joints = vec![f.joints.into_iter().next().ok_or("a joint")?.into_joint().map_err(|e| e.to_string())?];
            c.validate().map_err(|e| e.to_string())?;
            Ok(c)
        };
        let ok = joint("").expect("the defaults");
        assert_eq!(ok.joints[0].regulators.safe_pa, [ok.joints[0].control.law.p_base_pa; 4], "the rest state defaults to P_base");
        let moved = joint("[joints.controller]\np_base_pa = 150000").expect("another P_base");
        assert_eq!(moved.joints[0].regulators.safe_pa, [0.15e6; 4]);
        // Two bellows at the regulators' limit and two vented: refused by name.
        let e = joint("[joints.regulators]\nsafe_pa = [410000, 0, 410000, 0]").unwrap_err();
        assert!(e.contains("safe_pa") && e.contains("not one uniform pressure") && e.contains("safe_tolerance_pa"), "{e}");
        joint("[joints.regulators]\nsafe_pa = [0, 4000, 0, 0]").expect("within the 5 kPa tolerance");
        joint("[joints.regulators]\nsafe_pa = [0, 0, 0, 0]").expect("vented is a rest state too");
        let e = joint("[joints.regulators]\nsafe_pa = [250000, 250000, 250000, 250000]").unwrap_err();
        assert!(e.contains("safe_pa") && e.contains("above P_base"), "{e}");
        // A regulator whose minimum is above P_base cannot produce it.
        let e = joint("[joints.regulators.all]\npressure_min_pa = 300000").unwrap_err();
        assert!(e.contains("200000 Pa") && e.contains("300000–410000 Pa"), "{e}");
        let e = joint("[joints.regulators.all]\npressure_min_pa = 300000\n[joints.regulators]\nsafe_pa = [300000, 300000, 300000, 300000]")
            .unwrap_err();
        assert!(e.contains("P_base") && e.contains("regulator 1's range 300000–410000 Pa"), "{e}");
        // Physical bounds.
        let e = joint("[joints.regulators.all]\npressure_max_pa = 1e300\nlimit_pa = 1e300").unwrap_err();
        assert!(e.contains("10 MPa"), "{e}");
        let e = joint("[joints.regulators.all]\nmonitor_full_scale_v = 1e308").unwrap_err();
        assert!(e.contains("monitor_full_scale_v") && e.contains("100 V"), "{e}");
        let e = joint("boot_quiet_ms = 5000").unwrap_err();
        assert!(e.contains("boot_quiet_ms 5000") && e.contains("boot_timeout_ms 4000"), "{e}");
        assert!(joint("boot_quiet_ms = 500\nboot_timeout_ms = 2000").is_ok());
        let e = joint("baud = 0").unwrap_err();
        assert!(e.contains("baud 0") && e.contains("B0"), "{e}");
    }

    #[test]
    fn default_is_valid_and_refuses_unsafe_listeners() {
        let mut c = Config::default_mock();
        c.validate().expect("default");
        c.listen = "0.0.0.0:50051".parse().expect("addr");
        let e = c.validate().unwrap_err().to_string();
        assert!(e.contains("--insecure"), "{e}");
        c.insecure = true;
        c.validate().expect("explicitly insecure");
        c.joints.push(c.joints[0].clone());
        assert!(c.validate().unwrap_err().to_string().contains("used twice"));
    }

    #[test]
    fn regulators_are_scaled_per_channel_in_toml() {
        let text = "[[joints]]\nname = \"j\"\ndevice = \"/dev/ttyACM0\"\n\
            [joints.regulators]\nsafe_pa = [0, 0, 4000, 0]\n\
            [joints.regulators.all]\nmonitor_full_scale_v = 10.0\n\
            [[joints.regulators.channels]]\n[[joints.regulators.channels]]\nsignal_min_v = 2.0\n\
            [[joints.regulators.channels]]\npressure_max_pa = 1.0e6\nlimit_pa = 0.5e6\n[[joints.regulators.channels]]\n";
        let f: FileConfig = toml::from_str(text).expect("parses");
        let j = f.joints.into_iter().next().expect("a joint").into_joint().expect("valid");
        let r = &j.regulators;
        assert!(r.channels.iter().all(|c| c.monitor_full_scale_v == Some(10.0)));
        assert_eq!((r.channels[1].signal_min_v, r.channels[0].signal_min_v), (2.0, 0.0));
        assert_eq!((r.channels[2].pressure_max_pa, r.channels[2].limit_pa), (1.0e6, 0.5e6));
        assert_eq!(r.safe_pa[2], 4000.0);
        r.validate().expect("valid");
        let three = "[[joints]]\nname = \"j\"\ndevice = \"mock\"\n[[joints.regulators.channels]]\n[[joints.regulators.channels]]\n[[joints.regulators.channels]]\n";
        let f: FileConfig = toml::from_str(three).expect("parses");
        let e = f.joints.into_iter().next().expect("a joint").into_joint().unwrap_err();
        assert!(e.to_string().contains("needs four"), "{e}");
        assert!(toml::from_str::<FileConfig>("[[joints]]\nname = \"j\"\ndevice = \"mock\"\n[joints.regulators.all]\nspan = 1").is_err());
    }

    #[test]
    fn toml_joints_parse_and_unknown_keys_are_refused() {
        let f: FileConfig = toml::from_str(
            r#"
            listen = "127.0.0.1:6000"
            [[joints]]
            name = "elbow"
            device = "/dev/serial/by-id/usb-bridge"
            tank_capacitance_f = [1.05e-10, 1.05e-10, 1.04e-10, 1.04e-10]
            "#,
        )
        .expect("valid toml");
        let j = f.joints.into_iter().next().expect("one joint").into_joint().expect("valid");
        assert_eq!(j.device, DeviceSource::Serial("/dev/serial/by-id/usb-bridge".into()));
        assert!(toml::from_str::<FileConfig>("lisen = \"x\"").is_err());
    }

    /// The README's annotated example is a configuration bellowsd accepts.
    #[test]
    fn the_annotated_example_loads_and_validates() {
        let f: FileConfig = toml::from_str(include_str!("../../examples/bellowsd.toml")).expect("the example parses");
        assert_eq!(f.listen, Some("127.0.0.1:50051".parse().expect("addr")));
        assert_eq!(f.max_connections, Some(256));
        let joints: Vec<JointConfig> = f.joints.into_iter().map(|j| j.into_joint().expect("a valid joint")).collect();
        assert_eq!(joints.len(), 1);
        let j = &joints[0];
        assert_eq!((j.name.as_str(), j.i2c_address, j.max_holdout_rmse_deg), ("joint0", 0x2A, 5.0));
        assert_eq!(j.control.law.a_p_pa_per_rad, 84_000.0);
        let mut c = Config::default_mock();
        c.joints = joints;
        c.validate().expect("the example validates");
    }

    #[test]
    fn tokens_are_visible_ascii_of_16_characters_and_blank_ones_refused() {
        let mut c = Config::default_mock();
        let entry = |token: &str| crate::auth::TokenEntry { name: "ada".into(), token: token.into(), role: crate::auth::Role::Admin };
        c.tokens = vec![entry(&" ".repeat(20))];
        assert!(c.validate().unwrap_err().to_string().contains("blank"));
        c.tokens = vec![entry(&"a".repeat(15))];
        assert!(c.validate().unwrap_err().to_string().contains("16 characters"));
        c.tokens = vec![entry(&"a".repeat(16))];
        c.validate().expect("16 characters");
        // Tokens no client can send in an HTTP/2 header.
        for bad in ["\u{200B}".repeat(16), format!("{}\0", "a".repeat(16)), "é".repeat(16), format!("{} {}", "a".repeat(8), "b".repeat(8))]
        {
            c.tokens = vec![entry(&bad)];
            let e = c.validate().unwrap_err().to_string();
            assert!(e.contains("visible ASCII") && e.contains("U+"), "{bad:?}: {e}");
        }
        c.tokens = vec![entry(&"a".repeat(16))];
        c.joints[0].name = "j".repeat(65);
        assert!(c.validate().unwrap_err().to_string().contains("limit is 64"));
    }

    #[test]
    fn the_ldc_address_and_clock_come_from_the_file_and_are_validated() {
        use bellows_device::ldc1614::ClockSource;
        let parse = |ldc: &str| -> Result<JointConfig, ServerError> {
            let f: FileConfig = toml::from_str(&format!("[[joints]]\nname = \"j\"\ndevice = \"mock\"\n[joints.ldc]\n{ldc}"))
                .map_err(|e| ServerError::Config(e.to_string()))?;
            f.joints.into_iter().next().expect("one joint").into_joint()
        };
        let j = parse("i2c_address = 0x2B\nclock = \"internal\"").expect("valid");
        assert_eq!((j.i2c_address, j.ldc.clock), (0x2B, ClockSource::Internal { f_clk_hz: 43.4e6 }));
        let j = parse("clock = 24e6").expect("valid");
        assert_eq!((j.i2c_address, j.ldc.clock), (0x2A, ClockSource::External { f_clk_hz: 24e6 }));
        assert!(parse("clock = \"crystal\"").unwrap_err().to_string().contains("internal"));
        let mut c = Config::default_mock();
        c.joints = vec![parse("i2c_address = 0x2C").expect("parses")];
        assert!(c.validate().unwrap_err().to_string().contains("0x2c"));
        c.joints = vec![parse("clock = 80e6").expect("parses")];
        assert!(c.validate().unwrap_err().to_string().contains("CLKIN"));
    }

    #[test]
    fn controller_settings_come_from_the_file_and_are_validated() {
        let f: FileConfig = toml::from_str(
            r#"
            [[joints]]
            name = "joint0"
            device = "mock"
            [joints.controller]
            k_d = 0.1
            loop_period_ms = 5
            safe_state = "hold"
            "#,
        )
        .expect("valid toml");
        let j = f.joints.into_iter().next().expect("one joint").into_joint().expect("valid");
        assert_eq!((j.control.law.k_d, j.control.law.period_s), (0.1, 0.005));
        assert_eq!(j.control.safe_state, crate::control::SafePolicy::Hold);
        let mut c = Config::default_mock();
        c.joints = vec![j];
        c.validate().expect("valid");
        c.joints[0].control.law.p_max_pa = 1e6;
        assert!(c.validate().unwrap_err().to_string().contains("regulators' limit"));
        let bad: FileConfig =
            toml::from_str("[[joints]]\nname = \"j\"\ndevice = \"mock\"\n[joints.controller]\ndeadman_ms = -5").expect("toml");
        assert!(bad.joints.into_iter().next().expect("one").into_joint().unwrap_err().to_string().contains("deadman_ms"));
    }

    #[test]
    fn flags_beat_the_file_which_beats_the_defaults() {
        let file = "listen = \"127.0.0.1:6000\"\ndb = \"from-file.db\"\nring_seconds = 30\n[[joints]]\nname = \"arm\"\ndevice = \"mock\"\n";
        let flags = Flags { db: Some("from-flag.db".into()), device: Some("/dev/ttyACM0".into()), ..Flags::default() };
        let c = Config::load(Some(("lab.toml", file)), flags).expect("valid");
        assert_eq!(c.listen, "127.0.0.1:6000".parse().expect("an address"));
        assert_eq!(c.db, PathBuf::from("from-flag.db"));
        assert_eq!(c.ring, Duration::from_secs(30));
        assert_eq!(c.joints.len(), 1);
        assert_eq!((c.joints[0].name.as_str(), &c.joints[0].device), ("arm", &DeviceSource::Serial("/dev/ttyACM0".into())));
        // Nothing given: the defaults, one simulated joint.
        let d = Config::load(None, Flags::default()).expect("the defaults are valid");
        assert_eq!(d.joints.len(), 1);
        assert!(matches!(d.joints[0].device, DeviceSource::Mock { .. }));
    }

    #[test]
    fn a_bad_file_is_refused_naming_the_file_and_the_key() {
        for (text, says) in [
            ("ring_seconds = 0", "ring_seconds 0 must be above 0"),
            ("ring_seconds = 900", "ring_seconds 900 must be above 0 and at most 600"),
            ("ring_seconds = -1", "ring_seconds"),
            ("foxglove_listen = \"nowhere\"", "lab.toml: foxglove_listen"),
            ("listen = 5", "parsing lab.toml"),
            ("no_such_key = 1", "no_such_key"),
        ] {
            let e = Config::load(Some(("lab.toml", text)), Flags::default()).expect_err(text).to_string();
            assert!(e.contains(says), "{text}: {e}");
        }
    }
}
