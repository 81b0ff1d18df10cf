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

    async fn connect(&self) -> Result<Client, ClientError> {
        Client::connect_with(&self.server, &self.options()?).await
    }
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
    /// Joint name.
    #[arg(long, default_value = "joint0")]
    joint: String,
    /// Keep printing poses as they come (reconnects and resumes on its own).
    #[arg(long)]
    follow: bool,
    /// Highest rate when following, Hz.
    #[arg(long, default_value_t = 10.0)]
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
            j.name, j.device_state, j.samples, j.samples_lost, j.crc_errors, j.calibration_version, j.device_path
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
    println!("calibration      {}", j.calibration_version);
    println!("samples          {} (lost {}, CRC errors {}, reconnects {})", j.samples, j.samples_lost, j.crc_errors, j.reconnects);
    println!("subscriber drops {}", j.subscriber_drops);
    println!("epoch, sequence  {} {}", j.epoch, j.last_sequence);
    Ok(())
}

fn print_pose(p: &bellows_client::Pose, missed: u64, json: bool) {
    if json {
        let mut v = serde_json::to_value(p).unwrap_or_default();
        v["missed"] = missed.into();
        println!("{v}");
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
        if p.quality_notes.is_empty() { String::from("ok") } else { p.quality_notes.join("; ") }
    );
}

pub async fn pose(s: &ServerArgs, a: PoseArgs) -> Result<(), ClientError> {
    if !a.rate.is_finite() || a.rate <= 0.0 {
        return Err(ClientError::InvalidArgument(format!("--rate {} must be a positive number", a.rate)));
    }
    if !a.follow {
        let mut c = s.connect().await?;
        let p = c.get_pose(&a.joint).await?;
        print_pose(&p, 0, a.json);
        return Ok(());
    }
    let opts = StreamOptions { max_rate_hz: a.rate, latest_only: true, ..Default::default() };
    let mut stream = ResumingStream::new(&s.server, s.options()?, &a.joint, opts);
    let mut n = 0u64;
    loop {
        match stream.next(Duration::from_secs(30)).await? {
            StreamItem::Pose(p, missed) => {
                print_pose(&p, missed, a.json);
                n += 1;
                if a.count.is_some_and(|c| n >= c) {
                    return Ok(());
                }
            }
            StreamItem::Gap { first, last, reason } => {
                if !a.json {
                    eprintln!("gap: sequences {first}..{last} will not arrive ({reason})");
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
        _ => 1,
    }
}

pub fn run<F: std::future::Future<Output = Result<(), ClientError>>>(f: F) -> Result<(), (u8, String)> {
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().map_err(|e| (1, e.to_string()))?;
    rt.block_on(f).map_err(|e| (exit_code(&e), e.to_string()))
}
