//! `bellows control …`: the controller's configuration, open-loop pressures,
//! Stop, and holding a setpoint from the terminal.

use std::time::{Duration, Instant};

use bellows_client::{Client, ClientError};
use bellows_proto::v1 as pb;
use clap::{Args, Subcommand, ValueEnum};

use crate::server_cmd::{JointJson, ServerArgs, proto_duration};

#[derive(Debug, Subcommand)]
pub enum ControlCommand {
    /// Print the controller configuration.
    Config(JointJson),
    /// Change the controller configuration (admin); unspecified fields keep their values.
    #[command(allow_negative_numbers = true)]
    SetConfig(SetConfigArgs),
    /// Open-loop pressures P1…P4, in kPa (--pressures-kpa) or Pa (--pressures-pa) (operator; refused while a session controls the joint).
    #[command(allow_negative_numbers = true)]
    Pressures(PressuresArgs),
    /// End any session and put the joint in its safe state.
    Stop(crate::JointArg),
    /// Hold a whole-joint setpoint for a while, printing the controller's ticks.
    #[command(allow_negative_numbers = true)]
    Hold(HoldArgs),
}

#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum SafeArg {
    Base,
    Hold,
}

#[derive(Debug, Args)]
pub struct SetConfigArgs {
    #[command(flatten)]
    joint: crate::JointArg,
    /// k_p, 1/s.
    #[arg(long, alias = "k-p")]
    k_p_per_s: Option<f64>,
    /// k_d (dimensionless).
    #[arg(long)]
    k_d: Option<f64>,
    /// a_p, kPa/rad (the paper's 84).
    #[arg(long, conflicts_with = "a_p_pa_per_rad")]
    a_p_kpa_per_rad: Option<f64>,
    /// a_p, Pa/rad.
    #[arg(long)]
    a_p_pa_per_rad: Option<f64>,
    /// P_base, kPa.
    #[arg(long, conflicts_with = "p_base_pa")]
    p_base_kpa: Option<f64>,
    /// P_base, Pa.
    #[arg(long)]
    p_base_pa: Option<f64>,
    /// P_max, kPa.
    #[arg(long, conflicts_with = "p_max_pa")]
    p_max_kpa: Option<f64>,
    /// P_max, Pa.
    #[arg(long)]
    p_max_pa: Option<f64>,
    /// Loop period, ms.
    #[arg(long)]
    period_ms: Option<f64>,
    /// Deadman, ms.
    #[arg(long)]
    deadman_ms: Option<f64>,
    /// Safe state.
    #[arg(long, value_enum)]
    safe_state: Option<SafeArg>,
}

#[derive(Debug, Args)]
pub struct PressuresArgs {
    #[command(flatten)]
    joint: crate::JointArg,
    /// P1,P2,P3,P4, kPa.
    #[arg(long, value_delimiter = ',', num_args = 1.., required_unless_present = "pressures_pa", conflicts_with = "pressures_pa")]
    pressures_kpa: Vec<f64>,
    /// P1,P2,P3,P4, Pa.
    #[arg(long, value_delimiter = ',', num_args = 1..)]
    pressures_pa: Vec<f64>,
}

#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum FeedbackArg {
    Inductance,
    Imu,
}

#[derive(Debug, Args)]
pub struct HoldArgs {
    #[command(flatten)]
    joint: crate::JointArg,
    /// u of the whole joint, degrees.
    #[arg(long, default_value_t = 0.0, conflicts_with = "u_rad")]
    u_deg: f64,
    /// v of the whole joint, degrees.
    #[arg(long, default_value_t = 0.0, conflicts_with = "v_rad")]
    v_deg: f64,
    /// u of the whole joint, radians.
    #[arg(long)]
    u_rad: Option<f64>,
    /// v of the whole joint, radians.
    #[arg(long)]
    v_rad: Option<f64>,
    /// Seconds to hold.
    #[arg(long, default_value_t = 5.0)]
    seconds: f64,
    /// Feedback source.
    #[arg(long, value_enum, default_value_t = FeedbackArg::Inductance)]
    feedback: FeedbackArg,
    /// Print every n-th tick.
    #[arg(long, default_value_t = 10)]
    every: u64,
}

fn ms(d: &Option<prost_types::Duration>) -> f64 {
    d.as_ref().map_or(f64::NAN, |d| d.seconds as f64 * 1e3 + f64::from(d.nanos) * 1e-6)
}

fn print_config(c: &pb::ControllerConfig, json: bool) -> Result<(), ClientError> {
    if json {
        let v = serde_json::json!({
            "a_p_pa_per_rad": c.a_p_pa_per_rad, "p_base_pa": c.p_base_pa, "k_p_per_s": c.k_p_per_s, "k_d": c.k_d,
            "loop_period_ms": ms(&c.loop_period), "p_max_pa": c.p_max_pa, "derivative_ticks": c.derivative_ticks,
            "deadman_ms": ms(&c.deadman), "safe_state": c.safe_state().as_str_name().trim_start_matches("SAFE_STATE_POLICY_").to_lowercase(),
            "max_sample_age_ms": ms(&c.max_sample_age), "fault_hold_ms": ms(&c.fault_hold),
        });
        println!("{v}");
        return Ok(());
    }
    println!("a_p            {:.1} kPa/rad", c.a_p_pa_per_rad / 1e3);
    println!("P_base         {:.1} kPa", c.p_base_pa / 1e3);
    println!("P_max          {:.1} kPa", c.p_max_pa / 1e3);
    println!("k_p            {} 1/s", c.k_p_per_s);
    println!("k_d            {}", c.k_d);
    println!("loop period    {} ms", ms(&c.loop_period));
    println!("derivative     {} ticks", c.derivative_ticks);
    println!("deadman        {} ms", ms(&c.deadman));
    println!("safe state     {}", c.safe_state().as_str_name());
    println!("max sample age {} ms", ms(&c.max_sample_age));
    println!("fault hold     {} ms", ms(&c.fault_hold));
    Ok(())
}

pub async fn run(server: &ServerArgs, cmd: ControlCommand) -> Result<(), ClientError> {
    let c = server.connect().await?;
    match cmd {
        ControlCommand::Config(a) => print_config(&c.controller_config(&a.joint).await?, a.json),
        ControlCommand::SetConfig(a) => set_config(&c, a).await,
        ControlCommand::Pressures(a) => pressures(&c, a).await,
        ControlCommand::Stop(a) => stop(&c, &a).await,
        ControlCommand::Hold(a) => hold(&c, a).await,
    }
}

/// `control set-config`: the fields given, over the controller's configuration as it is.
async fn set_config(c: &Client, a: SetConfigArgs) -> Result<(), ClientError> {
    let mut cfg = c.controller_config(&a.joint).await?;
    if let Some(v) = a.k_p_per_s {
        cfg.k_p_per_s = v;
    }
    if let Some(v) = a.k_d {
        cfg.k_d = v;
    }
    if let Some(v) = a.a_p_pa_per_rad.or(a.a_p_kpa_per_rad.map(|k| k * 1e3)) {
        cfg.a_p_pa_per_rad = v;
    }
    if let Some(v) = a.p_base_pa.or(a.p_base_kpa.map(|k| k * 1e3)) {
        cfg.p_base_pa = v;
    }
    if let Some(v) = a.p_max_pa.or(a.p_max_kpa.map(|k| k * 1e3)) {
        cfg.p_max_pa = v;
    }
    if let Some(v) = a.period_ms {
        cfg.loop_period = Some(proto_duration(v / 1e3));
    }
    if let Some(v) = a.deadman_ms {
        cfg.deadman = Some(proto_duration(v / 1e3));
    }
    if let Some(s) = a.safe_state {
        cfg.safe_state = match s {
            SafeArg::Base => pb::SafeStatePolicy::Base,
            SafeArg::Hold => pb::SafeStatePolicy::Hold,
        } as i32;
    }
    print_config(&c.set_controller_config(&a.joint, cfg).await?, false)
}

/// `control pressures`: open-loop pressures, given in kPa or Pa.
async fn pressures(c: &Client, a: PressuresArgs) -> Result<(), ClientError> {
    let pa: Vec<f64> = if a.pressures_pa.is_empty() { a.pressures_kpa.iter().map(|k| k * 1e3).collect() } else { a.pressures_pa };
    let p: [f64; 4] = pa
        .as_slice()
        .try_into()
        .map_err(|_| ClientError::InvalidArgument(format!("give four pressures, P1,P2,P3,P4 (got {})", pa.len())))?;
    let got = c.set_pressures(&a.joint, p).await?;
    let kpa: Vec<String> = got.iter().map(|p| format!("{:.1}", p / 1e3)).collect();
    println!("commanded P1…P4 = [{}] kPa", kpa.join(", "));
    Ok(())
}

/// `control stop`: any session ended, the joint in its safe state.
async fn stop(c: &Client, a: &crate::JointArg) -> Result<(), ClientError> {
    let r = c.stop_control(&a.name).await?;
    let kpa: Vec<String> = r.safe_pressures_pa.iter().map(|p| format!("{:.1}", p / 1e3)).collect();
    let state = if r.safe_state_acknowledged { format!("[{}] kPa, acknowledged", kpa.join(", ")) } else { r.safe_state_detail.clone() };
    println!("{} safe state {state}", if r.session_ended { "session ended;" } else { "no session;" });
    Ok(())
}

/// `control hold`: a session holding a setpoint for `--seconds`, its ticks printed.
async fn hold(c: &Client, a: HoldArgs) -> Result<(), ClientError> {
    let fb = match a.feedback {
        FeedbackArg::Inductance => pb::FeedbackSource::Inductance,
        FeedbackArg::Imu => pb::FeedbackSource::Imu,
    };
    let setpoint = (a.u_rad.unwrap_or(a.u_deg.to_radians()), a.v_rad.unwrap_or(a.v_deg.to_radians()));
    let mut s = c.open_control(&a.joint, fb, Some(setpoint), "bellows control hold").await?;
    println!("session open, recording run {}", s.opened.run_id);
    println!("{:>7} {:>9} {:>9} {:>9} {:>9} {:>44}  flags", "tick", "u (°)", "v (°)", "e_u (°)", "e_v (°)", "P1…P4 (kPa)");
    let hold = Duration::try_from_secs_f64(a.seconds)
        .ok()
        .filter(|d| *d <= Duration::from_secs(86_400))
        .ok_or_else(|| ClientError::InvalidArgument(format!("--seconds {} must be 0 to 86400", a.seconds)))?;
    let end = Instant::now() + hold;
    let mut beat = Instant::now();
    let mut finishing = false;
    loop {
        if !finishing && Instant::now() >= end {
            s.finish().await?;
            finishing = true;
        }
        if !finishing && beat.elapsed() > Duration::from_millis(50) {
            s.heartbeat().await?;
            beat = Instant::now();
        }
        match tokio::time::timeout(Duration::from_millis(50), s.next()).await {
            Ok(Ok(Some(pb::control_response::Event::Tick(t)))) if t.tick % a.every.max(1) == 0 => {
                print_tick(&t);
            }
            Ok(Ok(Some(pb::control_response::Event::Ended(e)))) => {
                print_ended(&e);
                if e.reason() != pb::SessionEndReason::Finished {
                    return Err(ClientError::Other { code: tonic::Code::Aborted, message: e.detail });
                }
                return Ok(());
            }
            Ok(Ok(None)) => return Ok(()),
            Ok(Err(e)) => return Err(e),
            _ => {}
        }
    }
}

fn print_tick(t: &pb::ControllerTick) {
    let e = t.estimate.unwrap_or_default();
    let flags: Vec<&str> = t
        .flags
        .iter()
        .filter_map(|f| pb::ControlFlag::try_from(*f).ok())
        .map(|f| f.as_str_name().trim_start_matches("CONTROL_FLAG_"))
        .collect();
    let p: Vec<String> = t.pressures_pa.iter().map(|p| format!("{:>10.1}", p / 1e3)).collect();
    println!(
        "{:>7} {:>9.2} {:>9.2} {:>9.2} {:>9.2} {}  {}",
        t.tick,
        e.u_rad.to_degrees(),
        e.v_rad.to_degrees(),
        t.error_u_rad.to_degrees(),
        t.error_v_rad.to_degrees(),
        p.join(""),
        flags.join(",")
    );
}

fn print_ended(e: &pb::SessionEnded) {
    let state = if e.safe_state_acknowledged {
        let kpa: Vec<String> = e.safe_pressures_pa.iter().map(|p| format!("{:.1}", p / 1e3)).collect();
        format!("[{}] kPa, acknowledged", kpa.join(", "))
    } else {
        e.safe_state_detail.clone()
    };
    println!("ended: {} ({}); safe state {state}", e.reason().as_str_name(), e.detail);
    if let Some(t) = e.timing {
        println!(
            "timing: {} ticks, {} overruns, jitter p50 {} µs p99 {} µs, sample→command p50 {} µs p99 {} µs",
            t.ticks, t.overruns, t.jitter_p50_us, t.jitter_p99_us, t.sample_to_command_p50_us, t.sample_to_command_p99_us
        );
    }
}
