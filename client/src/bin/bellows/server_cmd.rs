//! `bellows joints|joint|pose`: talking to a running bellowsd.

use std::time::Duration;

use bellows_client::{Client, ClientError, ConnectOptions, ResumingStream, StreamItem, StreamOptions};
use clap::Args;

/// Options shared by every server command.
#[derive(Debug, Args, Clone)]
pub struct ServerArgs {
    /// Server address.
    #[arg(long, global = true, env = "BELLOWS_SERVER", default_value = "http://127.0.0.1:50051")]
    pub server: String,
    /// Bearer token.
    #[arg(long, global = true, env = "BELLOWS_TOKEN", hide_env_values = true)]
    pub token: Option<String>,
    /// PEM file of the CA that signed the server's certificate (use an https:// --server).
    #[arg(long, global = true, env = "BELLOWS_TLS_CA")]
    pub tls_ca: Option<std::path::PathBuf>,
}

impl ServerArgs {
    fn options(&self) -> Result<ConnectOptions, ClientError> {
        let tls_ca_pem = match &self.tls_ca {
            Some(p) => Some(std::fs::read(p).map_err(|e| ClientError::InvalidArgument(format!("--tls-ca {}: {e}", p.display())))?),
            None => None,
        };
        Ok(ConnectOptions { token: self.token.clone(), tls_ca_pem, tls_domain: None })
    }

    pub async fn connect(&self) -> Result<Client, ClientError> {
        Client::connect_with(&self.server, &self.options()?).await
    }
}

/// Seconds as a protobuf Duration. A value no Duration can hold (negative,
/// NaN, too large) becomes one the server refuses, with the field's name,
/// rather than being clamped here into something the user did not ask for.
pub fn proto_duration(seconds: f64) -> prost_types::Duration {
    let d = std::time::Duration::try_from_secs_f64(seconds).unwrap_or(std::time::Duration::MAX);
    prost_types::Duration { seconds: i64::try_from(d.as_secs()).unwrap_or(-1), nanos: d.subsec_nanos() as i32 }
}

/// A joint and whether to print JSON: the arguments of many commands.
#[derive(Debug, Args)]
pub struct JointJson {
    #[command(flatten)]
    pub joint: crate::JointArg,
    /// JSON output.
    #[arg(long)]
    pub json: bool,
}

#[derive(Debug, Args)]
pub struct JointsArgs {
    /// One JSON array instead of a table.
    #[arg(long)]
    json: bool,
}

#[derive(Debug, Args)]
pub struct JointArgs {
    /// Joint name.
    name: String,
    /// One JSON object instead of a table.
    #[arg(long)]
    json: bool,
}

#[derive(Debug, Args)]
pub struct PoseArgs {
    #[command(flatten)]
    joint: crate::JointArg,
    /// Keep printing poses as they come (reconnects and resumes on its own).
    #[arg(long)]
    follow: bool,
    /// Highest rate when following, Hz.
    #[arg(long = "rate-hz", alias = "rate", default_value_t = 10.0)]
    rate: f64,
    /// Stop after this many poses when following.
    #[arg(long)]
    count: Option<u64>,
    /// JSON lines instead of a table.
    #[arg(long)]
    json: bool,
}

pub async fn joints(s: &ServerArgs, a: JointsArgs) -> Result<(), ClientError> {
    let mut c = s.connect().await?;
    let js = c.list_joints().await?;
    if a.json {
        println!("{}", serde_json::to_string(&js).unwrap_or_default());
        return Ok(());
    }
    println!("{:<12} {:<14} {:>10} {:>8} {:>8} {:<16} device", "joint", "state", "samples", "lost", "crc", "calibration");
    for j in js {
        println!(
            "{:<12} {:<14} {:>10} {:>8} {:>8} {:<16} {}",
            j.name,
            j.device_state,
            j.samples,
            j.samples_lost,
            j.crc_errors,
            bellows_client::calibration_label(j.active_calibration),
            j.device_path
        );
    }
    Ok(())
}

pub async fn joint(s: &ServerArgs, a: JointArgs) -> Result<(), ClientError> {
    let mut c = s.connect().await?;
    let j = c.get_joint(&a.name).await?;
    if a.json {
        println!("{}", serde_json::to_string(&j).unwrap_or_default());
        return Ok(());
    }
    println!("joint            {}", j.name);
    println!("device           {} ({})", j.device_state, if j.device_state_reason.is_empty() { "ok" } else { &j.device_state_reason });
    println!("device path      {}", j.device_path);
    println!("bridge firmware  {}", j.bridge_firmware);
    println!("calibration      {}", bellows_client::calibration_label(j.active_calibration));
    println!("samples          {} (lost {}, CRC errors {}, reconnects {})", j.samples, j.samples_lost, j.crc_errors, j.reconnects);
    println!("subscriber drops {}", j.subscriber_drops);
    println!(
        "watchdog trips   {}{}",
        j.watchdog_trips,
        if j.watchdog_trips > 0 { " (the bridge set its safe outputs on its own: the host fell silent)" } else { "" }
    );
    println!(
        "bridge boots     {} (firmware's count {}, last reset {})",
        j.bridge.boots,
        j.bridge.firmware_boot_count,
        if j.bridge.reset_cause.is_empty() { "not reported" } else { &j.bridge.reset_cause }
    );
    println!(
        "recoveries       {} bridge reboots, {} chip re-configurations, {} stream restarts",
        j.bridge_reboots, j.chip_reconfigures, j.bridge_restarts
    );
    println!("epoch, sequence  {} {}", j.epoch, j.last_sequence);
    Ok(())
}

fn print_pose(p: &bellows_client::Pose, json: bool) {
    if json {
        // Serialising plain fields (numbers, strings, lists) cannot fail.
        println!("{}", serde_json::to_string(p).unwrap_or_default());
        return;
    }
    println!(
        "{:>8}  θ {:>7.2}° φ {:>7.1}°  proximal (u {:>7.2}°, v {:>7.2}°)  distal (u {:>7.2}°, v {:>7.2}°)  tip x {:>6.1} y {:>6.1} z {:>6.1} mm  {}",
        p.sequence,
        p.overall.theta_rad.to_degrees(),
        p.overall.phi_rad.to_degrees(),
        p.proximal.u_rad.to_degrees(),
        p.proximal.v_rad.to_degrees(),
        p.distal.u_rad.to_degrees(),
        p.distal.v_rad.to_degrees(),
        p.tip_position_m[0] * 1e3,
        p.tip_position_m[1] * 1e3,
        p.tip_position_m[2] * 1e3,
        match (p.quality.valid, p.quality.notes()) {
            (false, _) => format!("INVALID: {}", p.quality.invalid_reasons.join("; ")),
            (true, notes) if notes.is_empty() => String::from("ok"),
            (true, notes) => notes.join("; "),
        }
    );
}

pub async fn pose(s: &ServerArgs, a: PoseArgs) -> Result<(), ClientError> {
    if !a.rate.is_finite() || a.rate <= 0.0 {
        return Err(ClientError::InvalidArgument(format!("--rate-hz {} must be a positive number", a.rate)));
    }
    if !a.follow {
        let mut c = s.connect().await?;
        let p = c.get_pose(&a.joint).await?;
        print_pose(&p, a.json);
        return Ok(());
    }
    let opts = StreamOptions { max_rate_hz: a.rate, latest_only: true, ..Default::default() };
    let mut stream = ResumingStream::new(&s.server, s.options()?, &a.joint, opts);
    let mut n = 0u64;
    // Said once per distinct reason, not at every retry.
    let mut said = String::new();
    let mut retrying = |e: &ClientError| {
        let why = e.to_string();
        if why != said {
            eprintln!("bellows: {why}; retrying (for up to 30 s)…");
            said = why;
        }
    };
    loop {
        match stream.next_reporting(Duration::from_secs(30), &mut retrying).await? {
            StreamItem::Pose(p) => {
                print_pose(&p, a.json);
                n += 1;
                if a.count.is_some_and(|c| n >= c) {
                    return Ok(());
                }
            }
            StreamItem::Gap { first, last, reason } => {
                if !a.json {
                    if last == u64::MAX {
                        // The server restarted: what it had after `first` is gone, and its sequences start again.
                        eprintln!("gap: sequences from {first} on will not arrive ({reason})");
                    } else {
                        eprintln!("gap: sequences {first}..{last} will not arrive ({reason})");
                    }
                }
            }
        }
    }
}

/// The exit code for an error: distinct for server down, authentication, not found.
pub fn exit_code(e: &ClientError) -> u8 {
    match e {
        ClientError::Unavailable(_) => 3,
        ClientError::Unauthenticated(_) => 4,
        ClientError::PermissionDenied(_) => 5,
        ClientError::NotFound(_) => 6,
        ClientError::InvalidArgument(_) => 2,
        // A local failure (a file that cannot be written), or anything else the server said.
        _ => 1,
    }
}

pub fn run<F: std::future::Future<Output = Result<(), ClientError>>>(f: F) -> Result<(), (u8, String)> {
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().map_err(|e| (1, e.to_string()))?;
    rt.block_on(f).map_err(|e| (exit_code(&e), e.to_string()))
}

/// [`run`] for a command that acts on a server's joints: afterwards it says
/// on stderr if a joint's bridge output watchdog fired meanwhile, since the
/// joint then went to its safe outputs whatever the command reported.
pub fn run_watched<F: std::future::Future<Output = Result<(), ClientError>>>(s: &ServerArgs, f: F) -> Result<(), (u8, String)> {
    run(async move {
        let before = watchdog_trips(s).await;
        let result = f.await;
        if let Some(before) = before {
            for warning in watchdog_warnings(&before, &watchdog_trips(s).await.unwrap_or_default()) {
                eprintln!("{warning}");
            }
        }
        result
    })
}

/// The warnings for joints whose watchdog trip counter rose from `before` to `after`.
fn watchdog_warnings(before: &[(String, u64)], after: &[(String, u64)]) -> Vec<String> {
    after
        .iter()
        .filter_map(|(joint, now)| {
            let was = before.iter().find(|(j, _)| j == joint).map_or(0, |(_, n)| *n);
            let fired = now.checked_sub(was).filter(|n| *n > 0)?;
            Some(format!(
                "bellows: warning: joint {joint}'s bridge output watchdog fired during this command ({fired} time{}): \
                 the bridge set its safe outputs because it heard nothing from bellowsd; see `bellows joint {joint}`",
                if fired == 1 { "" } else { "s" }
            ))
        })
        .collect()
}

/// Every joint's watchdog trip counter, or None if the server cannot be asked (within 2 s).
async fn watchdog_trips(s: &ServerArgs) -> Option<Vec<(String, u64)>> {
    let ask = async {
        let mut c = s.connect().await.ok()?;
        let joints = c.list_joints().await.ok()?;
        Some(joints.into_iter().map(|j| (j.name, j.watchdog_trips)).collect())
    };
    tokio::time::timeout(std::time::Duration::from_secs(2), ask).await.ok().flatten()
}

#[derive(Debug, Args)]
pub struct RawArgs {
    #[command(flatten)]
    joint: crate::JointArg,
    /// Stop after this many samples.
    #[arg(long, default_value_t = 20)]
    count: u64,
    /// Send every n-th sample.
    #[arg(long, default_value_t = 1)]
    every: u32,
    /// JSON lines instead of a table.
    #[arg(long)]
    json: bool,
}

pub async fn raw(s: &ServerArgs, a: RawArgs) -> Result<(), ClientError> {
    let c = s.connect().await?;
    let mut raw = c.joint_service();
    let req = bellows_proto::v1::StreamRawRequest { joint: a.joint.to_string(), decimation: a.every };
    let mut stream = raw.stream_raw(req).await?.into_inner();
    if !a.json {
        println!("{:>8} {:>8}  {:>6}  channel: code  frequency (MHz)  inductance (µH)  flags", "sequence", "bridge", "status");
        println!("(REJECTED: the channel is not used for the pose; warn: it is, with the flag noted)");
    }
    for _ in 0..a.count {
        let Some(m) = stream.message().await? else { break };
        if a.json {
            let ch: Vec<_> = m
                .channels
                .iter()
                .map(|c| serde_json::json!({"raw": c.raw, "code": c.code, "frequency_hz": c.frequency_hz, "inductance_h": c.inductance_h, "flags": c.flags, "rejected": c.rejected}))
                .collect();
            println!(
                "{}",
                serde_json::json!({"sequence": m.sequence, "bridge_sequence": m.bridge_sequence, "status": m.status, "missed": m.missed, "channels": ch})
            );
            continue;
        }
        let cells: Vec<String> = m
            .channels
            .iter()
            .enumerate()
            .map(|(i, c)| {
                format!(
                    "{i}: {:>9} {:>9.5} {:>8.4} {}",
                    c.code,
                    c.frequency_hz.map_or(f64::NAN, |f| f * 1e-6),
                    c.inductance_h.map_or(f64::NAN, |l| l * 1e6),
                    match (c.flags.is_empty(), c.rejected) {
                        (true, _) => "ok".to_string(),
                        (false, true) => format!("REJECTED {}", c.flags.join(",")),
                        (false, false) => format!("warn {}", c.flags.join(",")),
                    }
                )
            })
            .collect();
        println!("{:>8} {:>8}  {:#06x}  {}", m.sequence, m.bridge_sequence, m.status, cells.join(" | "));
    }
    Ok(())
}

#[derive(Debug, clap::Subcommand)]
pub enum DeviceCommand {
    /// Show (or change) the LDC1614 configuration; changed fields apply to all four channels.
    Config(DeviceConfigArgs),
    /// Calibrate the LDC1614's drive current once (admin): vents the
    /// regulators, waits for the joint to read straight, runs the chip's
    /// amplitude control and stores the IDRIVE codes, which every later
    /// connection applies. Refused while a control session holds the joint.
    CalibrateDrive {
        #[command(flatten)]
        joint: crate::JointArg,
        /// Seconds to wait for the vented joint to read within 2° of straight.
        #[arg(long = "timeout-s", alias = "timeout", default_value_t = 30.0)]
        timeout: f64,
        /// One JSON object instead of text.
        #[arg(long)]
        json: bool,
    },
    /// Drop the device connection and connect again.
    Reconnect {
        #[command(flatten)]
        joint: crate::JointArg,
    },
    /// Check a bridge board part by part (admin): the bus, the LDC1614's
    /// identity and registers, data-ready, the channels, the DAC's state, its
    /// wiring to the regulators (with --air-on-ok), the bus speed and INTB.
    /// Holds the control lease; exits 1 if a check fails. Never prompts.
    Selftest {
        #[command(flatten)]
        joint: crate::JointArg,
        /// The air supply is on and the joint may move: run dac_loopback,
        /// which puts 20 kPa on one bellows at a time.
        #[arg(long)]
        air_on_ok: bool,
        /// One JSON object: {"ok", "checks": [{"name", "ok", "detail", "skipped"}]}.
        #[arg(long)]
        json: bool,
    },
    /// Read or write one LDC1614 register through the bridge (admin; a write
    /// holds the control lease, and the next reconnection writes the
    /// configuration again).
    Register {
        #[command(subcommand)]
        op: RegisterOp,
    },
    /// The MCP4728's input registers and EEPROM, read back (admin).
    Dac {
        #[command(flatten)]
        joint: crate::JointArg,
        /// Write the vented state to the outputs and then the EEPROM, once,
        /// so that a power-up before the firmware runs vents the joint too
        /// (holds the control lease).
        #[arg(long)]
        persist_safe: bool,
        /// One JSON object instead of text.
        #[arg(long)]
        json: bool,
    },
}

/// `bellows device register`.
#[derive(Debug, clap::Subcommand)]
pub enum RegisterOp {
    /// Read register ADDR (0x1A or 26).
    Read {
        /// Register address.
        #[arg(value_parser = parse_u16)]
        addr: u16,
        #[command(flatten)]
        joint: crate::JointArg,
    },
    /// Write VALUE to register ADDR.
    Write {
        /// Register address.
        #[arg(value_parser = parse_u16)]
        addr: u16,
        /// Value, 0 to 0xFFFF.
        #[arg(value_parser = parse_u16)]
        value: u16,
        #[command(flatten)]
        joint: crate::JointArg,
    },
}

/// A 16-bit number written as `0x1A` or `26`.
fn parse_u16(s: &str) -> Result<u16, String> {
    let r = match s.strip_prefix("0x").or_else(|| s.strip_prefix("0X")) {
        Some(h) => u16::from_str_radix(h, 16),
        None => s.parse(),
    };
    r.map_err(|_| format!("{s:?} is not a number from 0 to 0xFFFF (0x1A or 26)"))
}

#[derive(Debug, Args)]
pub struct DeviceConfigArgs {
    #[command(flatten)]
    joint: crate::JointArg,
    /// New RCOUNT (conversion time).
    #[arg(long)]
    rcount: Option<u32>,
    /// New SETTLECOUNT.
    #[arg(long)]
    settlecount: Option<u32>,
    /// New IDRIVE (drive current code, 0–31), stored as a manual drive
    /// calibration and applied at every connection.
    #[arg(long)]
    idrive: Option<u32>,
    /// New FIN_DIVIDER.
    #[arg(long)]
    fin_divider: Option<u32>,
    /// New FREF_DIVIDER.
    #[arg(long)]
    fref_divider: Option<u32>,
    /// One JSON object instead of a table.
    #[arg(long)]
    json: bool,
}

/// A drive calibration as JSON: `{idrive: [4], rp_ohm: [4], made_at, method}`.
fn drive_json(d: &bellows_proto::v1::DriveCalibration) -> serde_json::Value {
    serde_json::json!({
        "idrive": d.idrive,
        "rp_ohm": d.rp_ohm,
        "made_at": d.made_at.as_ref().map(ToString::to_string),
        "method": d.method,
    })
}

fn print_drive(d: &bellows_proto::v1::DriveCalibration) {
    let made = d.made_at.as_ref().map_or_else(|| "?".to_string(), ToString::to_string);
    let rp: Vec<String> = d.rp_ohm.iter().map(|r| format!("{:.1}", r * 1e-3)).collect();
    println!("drive calibration ({}, {made}): IDRIVE {:?}, implied RP [{}] kΩ", d.method, d.idrive, rp.join(", "));
}

fn print_config(got: &bellows_proto::v1::GetDeviceConfigResponse, cfg: &bellows_proto::v1::LdcConfig, json: bool) {
    let tank = &got.tank_capacitance_f;
    let period = cfg.set_period.as_ref().map_or(f64::NAN, |d| d.seconds as f64 + f64::from(d.nanos) * 1e-9);
    if json {
        let ch: Vec<_> = cfg
            .channels
            .iter()
            .map(|c| serde_json::json!({"rcount": c.rcount, "settlecount": c.settlecount, "offset": c.offset, "fin_divider": c.fin_divider, "fref_divider": c.fref_divider, "idrive": c.idrive}))
            .collect();
        println!(
            "{}",
            serde_json::json!({"clock_hz": cfg.clock_hz, "external_clock": cfg.external_clock, "max_sensor_frequency_hz": cfg.max_sensor_frequency_hz,
                "error_config": cfg.error_config, "set_period_s": period, "channels": ch, "tank_capacitance_f": tank,
                "i2c_address": got.i2c_address, "drive_calibration": got.drive_calibration.as_ref().map(drive_json)})
        );
        return;
    }
    println!("LDC1614 at I²C address {:#04x}", got.i2c_address);
    match &got.drive_calibration {
        Some(d) => print_drive(d),
        None => println!("drive calibration: none stored (IDRIVE from the coils' expected RP; `bellows device calibrate-drive` makes one)"),
    }
    println!(
        "clock {:.3} MHz ({}), max sensor frequency {:.2} MHz, ERROR_CONFIG {:#06x}",
        cfg.clock_hz * 1e-6,
        if cfg.external_clock { "CLKIN" } else { "internal" },
        cfg.max_sensor_frequency_hz * 1e-6,
        cfg.error_config
    );
    println!("four-channel set every {:.3} ms ({:.0} sets/s)", period * 1e3, 1.0 / period);
    println!(
        "{:>3} {:>7} {:>11} {:>7} {:>4} {:>5} {:>7} {:>10}",
        "ch", "RCOUNT", "SETTLECOUNT", "OFFSET", "FIN", "FREF", "IDRIVE", "tank (pF)"
    );
    for (i, c) in cfg.channels.iter().enumerate() {
        println!(
            "{:>3} {:>7} {:>11} {:>7} {:>4} {:>5} {:>7} {:>10.1}",
            i,
            c.rcount,
            c.settlecount,
            c.offset,
            c.fin_divider,
            c.fref_divider,
            c.idrive,
            tank.get(i).copied().unwrap_or(f64::NAN) * 1e12
        );
    }
}

pub async fn device(s: &ServerArgs, cmd: DeviceCommand) -> Result<(), ClientError> {
    let c = s.connect().await?;
    let mut raw = c.joint_service();
    match cmd {
        DeviceCommand::CalibrateDrive { joint, timeout, json } => calibrate_drive(&c, &joint, timeout, json).await,
        DeviceCommand::Reconnect { joint } => {
            raw.reconnect_device(bellows_proto::v1::ReconnectDeviceRequest { joint: joint.to_string() }).await?;
            println!("reconnecting");
            Ok(())
        }
        DeviceCommand::Selftest { joint, air_on_ok, json } => selftest(&c, &joint, air_on_ok, json).await,
        DeviceCommand::Register { op } => match op {
            RegisterOp::Read { addr, joint } => {
                let v = raw
                    .read_register(bellows_proto::v1::ReadRegisterRequest { joint: joint.to_string(), addr: u32::from(addr) })
                    .await?
                    .into_inner()
                    .value;
                println!("{addr:#04x} = {v:#06x}");
                Ok(())
            }
            RegisterOp::Write { addr, value, joint } => {
                raw.write_register(bellows_proto::v1::WriteRegisterRequest {
                    joint: joint.to_string(),
                    addr: u32::from(addr),
                    value: u32::from(value),
                })
                .await?;
                println!("{addr:#04x} ← {value:#06x}");
                Ok(())
            }
        },
        DeviceCommand::Dac { joint, persist_safe, json } => {
            let d = if persist_safe {
                raw.persist_dac_safe(bellows_proto::v1::PersistDacSafeRequest { joint: joint.to_string() }).await?.into_inner().dac
            } else {
                raw.get_dac(bellows_proto::v1::GetDacRequest { joint: joint.to_string() }).await?.into_inner().dac
            }
            .unwrap_or_default();
            print_dac(&d, json, persist_safe);
            Ok(())
        }
        DeviceCommand::Config(a) => device_config(&c, a).await,
    }
}

/// `device calibrate-drive`: the joint vented, and IDRIVE made from its straight readings.
async fn calibrate_drive(c: &bellows_client::Client, joint: &str, timeout: f64, json: bool) -> Result<(), ClientError> {
    let mut raw = c.joint_service();
    // One the server cannot hold (negative, NaN) it refuses, naming straight_timeout.
    let straight_timeout = proto_duration(timeout);
    if !json {
        eprintln!("venting {joint} and waiting for it to read straight (up to {timeout:.0} s)…");
    }
    let r = raw
        .calibrate_drive(bellows_proto::v1::CalibrateDriveRequest { joint: joint.to_string(), straight_timeout: Some(straight_timeout) })
        .await?
        .into_inner();
    let d = r.drive_calibration.unwrap_or_default();
    if json {
        println!("{}", serde_json::json!({"drive_calibration": drive_json(&d), "bend_deg": r.bend_deg, "straight_by": r.straight_by}));
    } else {
        print_drive(&d);
        match r.bend_deg {
            Some(b) => println!("made {b:.2}° from straight (read by the {}); applied now and at every connection", r.straight_by),
            None => println!("made once the vented joint came to rest; applied now and at every connection"),
        }
    }
    Ok(())
}

/// `device selftest`: the bring-up checks, each with its verdict.
async fn selftest(c: &bellows_client::Client, joint: &str, air_on_ok: bool, json: bool) -> Result<(), ClientError> {
    let mut raw = c.joint_service();
    let r = raw.self_test(bellows_proto::v1::SelfTestRequest { joint: joint.to_string(), air_on_ok }).await?.into_inner();
    if json {
        let checks: Vec<_> =
            r.checks.iter().map(|c| serde_json::json!({"name": c.name, "ok": c.ok, "detail": c.detail, "skipped": c.skipped})).collect();
        println!("{}", serde_json::json!({"ok": r.ok, "checks": checks}));
    } else {
        for c in &r.checks {
            let mark = if c.skipped {
                "skip"
            } else if c.ok {
                "ok"
            } else {
                "FAIL"
            };
            println!("{mark:<5} {:<14} {}", c.name, c.detail);
        }
        println!("{}", if r.ok { "self-test passed" } else { "self-test FAILED" });
    }
    if r.ok { Ok(()) } else { Err(ClientError::Local("a self-test check failed".into())) }
}

/// `device config`: the LDC1614's configuration, changed where flags are given.
async fn device_config(c: &bellows_client::Client, a: DeviceConfigArgs) -> Result<(), ClientError> {
    let mut raw = c.joint_service();
    let got = raw.get_device_config(bellows_proto::v1::GetDeviceConfigRequest { joint: a.joint.to_string() }).await?.into_inner();
    let mut cfg = got.ldc_config.clone().unwrap_or_default();
    let changes = [a.rcount, a.settlecount, a.idrive, a.fin_divider, a.fref_divider];
    if changes.iter().any(Option::is_some) {
        for ch in &mut cfg.channels {
            if let Some(v) = a.rcount {
                ch.rcount = v;
            }
            if let Some(v) = a.settlecount {
                ch.settlecount = v;
            }
            if let Some(v) = a.idrive {
                ch.idrive = v;
            }
            if let Some(v) = a.fin_divider {
                ch.fin_divider = v;
            }
            if let Some(v) = a.fref_divider {
                ch.fref_divider = v;
            }
        }
        let req = bellows_proto::v1::SetDeviceConfigRequest { joint: a.joint.to_string(), ldc_config: Some(cfg) };
        cfg = raw.set_device_config(req).await?.into_inner().ldc_config.unwrap_or_default();
    }
    // Show the stored drive calibration as it is after the change.
    let got = if changes.iter().any(Option::is_some) {
        raw.get_device_config(bellows_proto::v1::GetDeviceConfigRequest { joint: a.joint.to_string() }).await?.into_inner()
    } else {
        got
    };
    print_config(&got, &cfg, a.json);
    Ok(())
}

fn dac_register_json(r: &bellows_proto::v1::DacRegister) -> serde_json::Value {
    serde_json::json!({"code": r.code, "vref": if r.vref_internal { "internal" } else { "vdd" }, "gain": if r.gain2 { 2 } else { 1 }, "pd": r.pd})
}

fn print_dac(d: &bellows_proto::v1::DacState, json: bool, persisted: bool) {
    if json {
        println!(
            "{}",
            serde_json::json!({
                "input": d.input.iter().map(dac_register_json).collect::<Vec<_>>(),
                "eeprom": d.eeprom.iter().map(dac_register_json).collect::<Vec<_>>(),
                "ready": d.ready,
                "powered": d.powered,
                "eeprom_vented": d.eeprom_vented,
                "output_v": d.output_v,
            })
        );
        return;
    }
    let row = |r: &bellows_proto::v1::DacRegister| {
        format!("{:>4}  {:<8} ×{}  PD {:02b}", r.code, if r.vref_internal { "internal" } else { "VDD" }, if r.gain2 { 2 } else { 1 }, r.pd)
    };
    println!("ch  input                       EEPROM                      output");
    for (i, name) in ["A", "B", "C", "D"].iter().enumerate() {
        let (Some(input), Some(eeprom)) = (d.input.get(i), d.eeprom.get(i)) else { continue };
        println!("{name}   {:<27} {:<27} {:.3} V", row(input), row(eeprom), d.output_v.get(i).copied().unwrap_or(f64::NAN));
    }
    println!(
        "{}; {}",
        if d.ready { "ready" } else { "busy writing its EEPROM" },
        if d.eeprom_vented {
            "a power-up before the firmware runs is vented"
        } else {
            "a power-up before the firmware runs drives the EEPROM's codes: bellows device dac --persist-safe"
        }
    );
    if persisted {
        println!("the vented state is in the EEPROM");
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn registers_and_values_are_hex_or_decimal() {
        assert_eq!(super::parse_u16("0x1A"), Ok(0x1A));
        assert_eq!(super::parse_u16("26"), Ok(26));
        assert!(super::parse_u16("0x10000").is_err());
        assert!(super::parse_u16("twelve").is_err());
    }

    #[test]
    fn a_watchdog_that_fired_during_a_command_is_said_per_joint() {
        let before = vec![("a".to_string(), 2), ("b".to_string(), 0)];
        let after = vec![("a".to_string(), 2), ("b".to_string(), 1), ("c".to_string(), 3)];
        let w = super::watchdog_warnings(&before, &after);
        assert_eq!(w.len(), 2, "{w:?}");
        assert!(w[0].contains("joint b's bridge output watchdog fired during this command (1 time)"), "{}", w[0]);
        assert!(w[1].contains("joint c") && w[1].contains("(3 times)"), "{}", w[1]);
        assert!(super::watchdog_warnings(&after, &after).is_empty());
    }
}
