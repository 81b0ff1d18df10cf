//! `bellows experiment …`: the paper's Section IV experiments on the
//! simulated joint, in virtual time, through the model's own estimator, fit
//! and controller (docs/experiments.md).

use anyhow::{Result, bail};
use bellows_model::experiment::calibrate::{self, Calibrator, CaptureOptions, PAPER_RMSE_DEG};
use bellows_model::experiment::lateral::{self, LateralOptions, PAPER_V_ERR_DEG, PAPER_X_ERR_MM};
use bellows_model::experiment::robustness::{self, RobustnessOptions};
use bellows_model::experiment::track::{self, Feedback, TrackOptions, TrackReport};
use bellows_model::experiment::{Rig, calibrate::CalibrateReport};
use bellows_model::sim::flags::PlantFlags;
use bellows_model::sim::joint::{DEFAULT_SEED, SimConfig};
use clap::{Args, Subcommand, ValueEnum};
use serde_json::{Value, json};

#[derive(Debug, Subcommand)]
pub enum ExperimentCommand {
    /// Table III: calibration over five payloads, verified on separate data.
    Calibrate(CalibrateArgs),
    /// Table IV: a lateral tip force, the end levelled; x and v errors.
    Lateral(LateralArgs),
    /// Table V: step tracking with inductance or IMU feedback.
    Track(TrackArgs),
    /// Beyond the paper: a calibrated joint exposed to each of a real
    /// joint's error sources alone (temperature, hysteresis, coupling,
    /// metal, an uncalibrated payload, growing coils).
    Robustness(RobustnessArgs),
}

#[derive(Debug, Args, Clone)]
pub struct CommonArgs {
    /// Seed of the simulated joint (its build errors and all noise).
    #[arg(long, default_value_t = DEFAULT_SEED)]
    seed: u64,
    /// Seconds of calibration sequence per payload (default: the paper's 11
    /// minutes over five payloads, 132; `robustness` 60).
    #[arg(long)]
    calibration_seconds: Option<f64>,
    #[command(flatten)]
    plant: PlantFlags,
    /// The simulated IMU's white noise, 1σ per axis, degrees (default: the
    /// simulator's 0.25°). `calibrate` takes a list (0,0.1,0.25,0.5) and
    /// reports Table III at each, so a reader can see how much of it is the
    /// reference's noise.
    #[arg(long, value_delimiter = ',')]
    imu_noise_deg: Vec<f64>,
    /// Run at this many seeds (--seed and the ones after it) and report
    /// each result's spread over them (`over_seeds`).
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u64).range(1..=100))]
    seeds: u64,
    /// Print one JSON object.
    #[arg(long)]
    json: bool,
}

#[derive(Debug, Args)]
pub struct RobustnessArgs {
    #[command(flatten)]
    common: CommonArgs,
    /// The temperature rows' ramp over each capture, kelvin.
    #[arg(long, default_value_t = 10.0)]
    ramp_k: f64,
    /// How much the metal lowers L1a, percent.
    #[arg(long, default_value_t = 0.5)]
    metal_percent: f64,
}

#[derive(Debug, Args)]
pub struct CalibrateArgs {
    #[command(flatten)]
    common: CommonArgs,
}

#[derive(Debug, Args)]
pub struct LateralArgs {
    #[command(flatten)]
    common: CommonArgs,
    /// Tip force towards bellows 1, newtons.
    #[arg(long, default_value_t = 90.0)]
    force_n: f64,
    /// Repetitions.
    #[arg(long, default_value_t = 3)]
    repeats: usize,
}

#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum FeedbackArg {
    Inductance,
    Imu,
}

#[derive(Debug, Args)]
pub struct TrackArgs {
    #[command(flatten)]
    common: CommonArgs,
    /// Payload at the end of the arm, kilograms (the paper: 0 or 9).
    #[arg(long, default_value_t = 0.0)]
    payload_kg: f64,
    /// Feedback source.
    #[arg(long, value_enum, default_value_t = FeedbackArg::Inductance)]
    feedback: FeedbackArg,
    /// Run both feedback types and compare them step by step (paired t-test).
    #[arg(long)]
    compare: bool,
    /// Steps in the sequence.
    #[arg(long, default_value_t = 10)]
    steps: usize,
    /// Times the sequence runs.
    #[arg(long, default_value_t = 3)]
    repeats: usize,
    /// The paper's step levels (60°, 30°, 0°) read as unsigned (0°, 30°,
    /// 60°: what it most likely meant, docs/experiments.md) or signed (±60°,
    /// ±30°, 0°).
    #[arg(long, value_enum, default_value_t = LevelsArg::Unsigned)]
    levels: LevelsArg,
    /// Run a shortened version on a live bellowsd over gRPC instead (the global --server).
    #[arg(long)]
    realtime: bool,
    /// With --realtime: seconds per step (10 to 600: the first and last 5 s are scored).
    #[arg(long, default_value_t = 10.0)]
    realtime_step_s: f64,
    #[command(flatten)]
    joint: crate::JointArg,
}

#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum LevelsArg {
    Signed,
    Unsigned,
}

impl LevelsArg {
    fn name(self) -> &'static str {
        match self {
            LevelsArg::Signed => "signed",
            LevelsArg::Unsigned => "unsigned",
        }
    }

    fn levels(self) -> track::Levels {
        match self {
            LevelsArg::Signed => track::Levels::Signed,
            LevelsArg::Unsigned => track::Levels::Unsigned,
        }
    }
}

impl FeedbackArg {
    fn feedback(self) -> Feedback {
        match self {
            FeedbackArg::Inductance => Feedback::Inductance,
            FeedbackArg::Imu => Feedback::Imu,
        }
    }
}

/// The paper's calibration: 11 minutes over five payloads.
const PAPER_SECONDS_PER_PAYLOAD: f64 = 132.0;

fn capture_options(c: &CommonArgs) -> CaptureOptions {
    CaptureOptions { seconds_per_payload: c.calibration_seconds.unwrap_or(PAPER_SECONDS_PER_PAYLOAD), ..Default::default() }
}

fn sim(c: &CommonArgs) -> SimConfig {
    let mut s = c.plant.apply(SimConfig { seed: c.seed, ..Default::default() });
    if let Some(deg) = c.imu_noise_deg.first() {
        s.imu.noise_rad = deg.to_radians();
    }
    s
}

/// Checks what `sim` builds from the arguments, so a bad value is named before any run.
fn check_sim(c: &CommonArgs) -> Result<()> {
    sim(c).validate().map_err(|e| anyhow::anyhow!("the simulated joint: {e}"))?;
    if c.calibration_seconds.is_some_and(|s| !(s.is_finite() && (1.5..=3600.0).contains(&s))) {
        bail!("--calibration-seconds must be 1.5 to 3600 (one hold at least)");
    }
    Ok(())
}

/// The one IMU noise an experiment other than calibrate runs at.
fn single_noise(c: &CommonArgs) -> Result<()> {
    if c.imu_noise_deg.len() > 1 {
        bail!("a list of --imu-noise-deg is a sweep, which `experiment calibrate` runs; give one value here");
    }
    check_noise(c)
}

fn check_noise(c: &CommonArgs) -> Result<()> {
    check_sim(c)?;
    if let Some(bad) = c.imu_noise_deg.iter().find(|d| !(d.is_finite() && (0.0..=10.0).contains(*d))) {
        bail!("--imu-noise-deg {bad}: between 0 and 10 degrees");
    }
    Ok(())
}

/// Calibrates a fresh simulated joint as Section IV-A does.
/// A spinner on stderr with what is being done and for how long: the
/// experiments run for a minute in virtual time and must not look hung.
/// Hidden when stderr is not a terminal (scripts, `--json` pipelines).
fn phase(what: String) -> indicatif::ProgressBar {
    let p = indicatif::ProgressBar::new_spinner();
    if let Ok(style) = indicatif::ProgressStyle::with_template("{spinner} [{elapsed_precise}] {msg}") {
        p.set_style(style);
    }
    p.set_message(what);
    p.enable_steady_tick(std::time::Duration::from_millis(120));
    p
}

fn calibrated_rig(c: &CommonArgs) -> Result<(Rig, CalibrateReport, f64)> {
    let s = sim(c);
    let opts = capture_options(c);
    let p = phase(format!(
        "simulating the calibration capture ({} s of sequence at each of {} payloads) and fitting it",
        opts.seconds_per_payload,
        calibrate::PAPER_PAYLOADS_KG.len()
    ));
    let (rig, report) = calibrate::run(&s, &opts)?;
    p.finish_and_clear();
    Ok((rig, report, s.geometry.cable_length_m))
}

/// Appends a line to a report's text.
macro_rules! say {
    ($t:expr, $($arg:tt)*) => {{
        use std::fmt::Write as _;
        // Writing into a String cannot fail.
        let _ = writeln!($t, $($arg)*);
    }};
}

/// Runs an experiment at `--seed` and, with `--seeds N`, at the N−1 seeds
/// after it; prints the first seed's report, with `over_seeds` (JSON) or a
/// summary of the spread (text) when there are more (bellows_client::seeds).
fn seeded(c: &CommonArgs, report: impl Fn(&CommonArgs) -> Result<(Value, String)>) -> Result<()> {
    let (mut v, mut text) = report(c)?;
    if c.seeds > 1 {
        let seeds: Vec<u64> = (0..c.seeds).map(|i| c.seed.wrapping_add(i)).collect();
        let mut all = vec![v.clone()];
        for &seed in &seeds[1..] {
            all.push(report(&CommonArgs { seed, ..c.clone() })?.0);
        }
        let over = bellows_client::seeds::over_seeds(&all, &seeds);
        say!(text, "over {} seeds ({} to {}): mean ± SD [min, max]", seeds.len(), seeds[0], seeds[seeds.len() - 1]);
        for line in bellows_client::seeds::summary_lines(&over) {
            say!(text, "  {line}");
        }
        v["over_seeds"] = over;
    }
    print(c.json, &v, || print!("{text}"))
}

fn print(json: bool, value: &Value, text: impl FnOnce()) -> Result<()> {
    if json {
        println!("{}", serde_json::to_string(value)?);
    } else {
        text();
    }
    Ok(())
}

fn calibrate_report(c: &CommonArgs) -> Result<(Value, String)> {
    let (_, r, _) = calibrated_rig(c)?;
    let (p1, p2, p3) = PAPER_RMSE_DEG;
    let v = json!({
        "rmse_deg": {"one_variable": r.one_variable_deg, "two_variable": r.two_variable_deg, "two_variable_degree3": r.two_variable_degree3_deg},
        // The same fits against the simulated true pose: the estimator's own error, without the IMU's noise.
        "rmse_true_deg": r.true_deg.map(|(a, b, c)| json!({"one_variable": a, "two_variable": b, "two_variable_degree3": c})),
        "paper_rmse_deg": {"one_variable": p1, "two_variable": p2, "two_variable_degree3": p3},
        "fit_samples": r.fit_samples,
        "verify_samples": r.verify_samples,
        "payloads_kg": calibrate::PAPER_PAYLOADS_KG,
        "sample_rate_hz": 1.0 / CaptureOptions::default().sample_period_s,
        "imu_noise_deg": sim(c).imu.noise_rad.to_degrees(),
    });
    let mut t = String::new();
    say!(t, "Table III on the simulated joint: orientation RMSE on separate verification data");
    say!(t, "  ({} fit samples, {} verification samples, payloads 0/2.3/4.5/6.8/9 kg, 20 Hz)", r.fit_samples, r.verify_samples);
    let (t1, t2, t3) = r.true_deg.unwrap_or((f64::NAN, f64::NAN, f64::NAN));
    say!(t, "{:<40} {:>10} {:>14} {:>10}", "polynomials", "vs IMU (°)", "vs true (°)", "paper");
    say!(t, "{:<40} {:>10.3} {:>14.3} {:>10.2}", "one-variable, 4th order", r.one_variable_deg, t1, p1);
    say!(t, "{:<40} {:>10.3} {:>14.3} {:>10.2}", "two-variable, 4th order", r.two_variable_deg, t2, p2);
    say!(t, "{:<40} {:>10.3} {:>14.3} {:>10.2}", "two-variable, 3rd order", r.two_variable_degree3_deg, t3, p3);
    Ok((v, t))
}

pub fn run_calibrate(a: CalibrateArgs) -> Result<()> {
    check_noise(&a.common)?;
    if a.common.imu_noise_deg.len() < 2 {
        return seeded(&a.common, calibrate_report);
    }
    // A sweep: Table III at each IMU noise, the first one's report in full.
    seeded(&a.common, |c| {
        let mut sweep = Vec::new();
        let mut first: Option<(Value, String)> = None;
        let mut text = String::new();
        for &deg in &c.imu_noise_deg {
            let (v, t) = calibrate_report(&CommonArgs { imu_noise_deg: vec![deg], ..c.clone() })?;
            say!(
                text,
                "IMU noise {deg:.2}°: two-variable {:.3}° vs IMU, {:.3}° vs true",
                v["rmse_deg"]["two_variable"].as_f64().unwrap_or(f64::NAN),
                v["rmse_true_deg"]["two_variable"].as_f64().unwrap_or(f64::NAN)
            );
            sweep.push(json!({"imu_noise_deg": deg, "rmse_deg": v["rmse_deg"], "rmse_true_deg": v["rmse_true_deg"]}));
            first.get_or_insert((v, t));
        }
        let (mut v, t) = first.ok_or_else(|| anyhow::anyhow!("an empty sweep"))?;
        v["imu_noise_sweep"] = Value::Array(sweep);
        Ok((v, t + &text))
    })
}

fn lateral_report(a: &LateralArgs, c: &CommonArgs) -> Result<(Value, String)> {
    let (mut rig, cal, h) = calibrated_rig(c)?;
    let opts = LateralOptions { force_n: a.force_n, repeats: a.repeats, ..Default::default() };
    let p = phase(format!("the lateral-force test ({} repeats)", a.repeats));
    let r = lateral::lateral(&mut rig, &Calibrator::TwoVariable(cal.calibration), h, &opts)?;
    p.finish_and_clear();
    let m = |f: fn(&lateral::LateralRun) -> f64| r.mean_sd(f).0;
    let s = |f: fn(&lateral::LateralRun) -> f64| r.mean_sd(f).1;
    let v = json!({
        "x_err_mm": {
            "inductance_entire": m(|r| r.x_inductance_entire_mm), "inductance_final": m(|r| r.x_inductance_final_mm),
            "imu_entire": m(|r| r.x_imu_entire_mm), "imu_final": m(|r| r.x_imu_final_mm),
        },
        "x_err_sd_mm": {
            "inductance_entire": s(|r| r.x_inductance_entire_mm), "inductance_final": s(|r| r.x_inductance_final_mm),
            "imu_entire": s(|r| r.x_imu_entire_mm), "imu_final": s(|r| r.x_imu_final_mm),
        },
        "x_mean_err_mm": {
            "inductance_entire": m(|r| r.x_mean_mm[0]), "inductance_final": m(|r| r.x_mean_mm[1]),
            "imu_entire": m(|r| r.x_mean_mm[2]), "imu_final": m(|r| r.x_mean_mm[3]),
        },
        "v_err_deg": {"inductance_entire": m(|r| r.v_inductance_entire_deg), "inductance_final": m(|r| r.v_inductance_final_deg)},
        "paper_x_err_mm": {
            "imu_entire": PAPER_X_ERR_MM[0], "imu_final": PAPER_X_ERR_MM[1],
            "inductance_entire": PAPER_X_ERR_MM[2], "inductance_final": PAPER_X_ERR_MM[3],
        },
        "paper_x_mean_err_mm": {"inductance_final": -1.27, "imu_final": -14.1},
        "paper_v_err_deg": {"inductance_entire": PAPER_V_ERR_DEG[0], "inductance_final": PAPER_V_ERR_DEG[1]},
        "final_displacement_mm": m(|r| r.final_displacement_mm),
        "final_tilt_deg": m(|r| r.final_tilt_deg),
        "force_n": a.force_n,
        "repeats": a.repeats,
    });
    let mut t = String::new();
    say!(
        t,
        "Table IV on the simulated joint: {:.1} N towards bellows 1, levelled to {:.2}°, {:.1} mm displaced ({} repetitions)",
        a.force_n,
        m(|r| r.final_tilt_deg),
        m(|r| r.final_displacement_mm),
        a.repeats
    );
    say!(t, "{:<30} {:>16} {:>16} {:>10} {:>10}", "estimate (RMS error)", "IMU only", "inductance", "paper IMU", "paper ind.");
    let mut row = |name: &str, imu: (f64, f64), ind: (f64, f64), p: (f64, f64)| {
        say!(t, "{:<30} {:>8.2} (SD {:.2}) {:>8.2} (SD {:.2}) {:>10.2} {:>10.2}", name, imu.0, imu.1, ind.0, ind.1, p.0, p.1)
    };
    row(
        "x (mm), entire test",
        r.mean_sd(|r| r.x_imu_entire_mm),
        r.mean_sd(|r| r.x_inductance_entire_mm),
        (PAPER_X_ERR_MM[0], PAPER_X_ERR_MM[2]),
    );
    row(
        "x (mm), final condition",
        r.mean_sd(|r| r.x_imu_final_mm),
        r.mean_sd(|r| r.x_inductance_final_mm),
        (PAPER_X_ERR_MM[1], PAPER_X_ERR_MM[3]),
    );
    type Of = fn(&lateral::LateralRun) -> f64;
    let v_rows: [(&str, Of, f64); 2] = [
        ("v (°), entire test", |r| r.v_inductance_entire_deg, PAPER_V_ERR_DEG[0]),
        ("v (°), final condition", |r| r.v_inductance_final_deg, PAPER_V_ERR_DEG[1]),
    ];
    for (name, f, paper) in v_rows {
        say!(t, "{:<30} {:>16} {:>8.2} (SD {:.2}) {:>10} {:>10.2}", name, "truth", m(f), s(f), "truth", paper);
    }
    say!(
        t,
        "signed mean x error, final: inductance {:.2} mm (paper −1.27), IMU {:.2} mm (paper −14.1)",
        m(|r| r.x_mean_mm[1]),
        m(|r| r.x_mean_mm[3])
    );
    Ok((v, t))
}

pub fn run_lateral(a: LateralArgs) -> Result<()> {
    single_noise(&a.common)?;
    seeded(&a.common, |c| lateral_report(&a, c))
}

fn robustness_report(a: &RobustnessArgs, c: &CommonArgs) -> Result<(Value, String)> {
    let defaults = RobustnessOptions::default();
    let capture = CaptureOptions {
        seconds_per_payload: c.calibration_seconds.unwrap_or(defaults.capture.seconds_per_payload),
        ..defaults.capture.clone()
    };
    let opts = RobustnessOptions { capture, ramp_k: a.ramp_k, metal_fraction: a.metal_percent / 100.0 };
    let p = phase(format!(
        "calibrating, then exposing the joint to each effect ({} s of sequence per payload per capture)",
        opts.capture.seconds_per_payload
    ));
    let r = robustness::robustness(&sim(c), &opts)?;
    p.finish_and_clear();
    let v = json!({
        "effects": r.effects,
        "seconds_per_payload": opts.capture.seconds_per_payload,
        "payloads_kg": opts.capture.payloads_kg,
        "verify_dp_share": robustness::VERIFY_RANGE,
    });
    let mut t = String::new();
    say!(t, "Robustness: a calibrated joint exposed to each effect alone; orientation error against the true pose (°)");
    say!(t, "{:<42} {:>8} {:>8} {:>13} {:>11}", "effect", "RMS", "worst", "recalibrated", "antagonist");
    for e in &r.effects {
        say!(t, "{:<42} {:>8.3} {:>8.3} {:>13.3} {:>11.3}", e.name, e.rms_deg, e.worst_deg, e.recalibrated_rms_deg, e.antagonist_rms_deg);
    }
    say!(t, "sizes:");
    for e in &r.effects {
        say!(t, "  {}: {}", e.name, e.size);
    }
    Ok((v, t))
}

pub fn run_robustness(a: RobustnessArgs) -> Result<()> {
    single_noise(&a.common)?;
    // Each row sets its own temperature and effects on a joint without the
    // error sources (the procedure in docs/experiments.md), so these would
    // be taken and ignored: refused instead.
    let given = a.common.plant.changed();
    if !given.is_empty() {
        bail!(
            "{}: robustness sets each row's temperature and effects itself, on a joint without the error sources; use --ramp-k for the temperature rows' ramp",
            given.join(", ")
        );
    }
    if !(a.ramp_k.is_finite() && (0.0..=50.0).contains(&a.ramp_k)) {
        bail!("--ramp-k {}: 0 to 50 kelvin", a.ramp_k);
    }
    if !(a.metal_percent.is_finite() && (0.0..50.0).contains(&a.metal_percent)) {
        bail!("--metal-percent {}: 0 to 50", a.metal_percent);
    }
    seeded(&a.common, |c| robustness_report(&a, c))
}

fn track_json(r: &TrackReport) -> Value {
    let paper = track::paper_table5(r.payload_kg, r.feedback);
    json!({
        "payload_kg": r.payload_kg,
        "feedback": r.feedback.name(),
        "first_5s_rms_deg": r.first_5s_rms_deg,
        "first_5s_sd_deg": r.first_5s_sd_deg,
        "last_5s_rms_deg": r.last_5s_rms_deg,
        "last_5s_sd_deg": r.last_5s_sd_deg,
        "first_5s_true_rms_deg": r.first_5s_true_rms_deg,
        "last_5s_true_rms_deg": r.last_5s_true_rms_deg,
        "paper_first_5s_rms_deg": paper.map(|p| p.0),
        "paper_last_5s_rms_deg": paper.map(|p| p.1),
        "steps": r.steps.len(),
        "mean_step_deg": r.mean_step_deg,
        "held_ticks": r.held_ticks,
        "saturated_ticks": r.saturated_ticks,
        "loop_period_ms": 15.0,
        "sensor_rate_hz": 1.0 / 0.015,
    })
}

fn print_track(t: &mut String, r: &TrackReport) {
    let paper = track::paper_table5(r.payload_kg, r.feedback);
    let p = |k: usize| paper.map_or("—".to_string(), |p| format!("{:.2}", if k == 0 { p.0 } else { p.1 }));
    say!(t, "Table V, {} kg, {} feedback ({} steps): RMS tracking error per step (°)", r.payload_kg, r.feedback.name(), r.steps.len());
    say!(t, "{:<18} {:>18} {:>14} {:>8}", "period", "vs IMU", "vs true pose", "paper");
    say!(
        t,
        "{:<18} {:>8.2} (SD {:>5.2}) {:>14.2} {:>8}",
        "first 5 seconds",
        r.first_5s_rms_deg,
        r.first_5s_sd_deg,
        r.first_5s_true_rms_deg,
        p(0)
    );
    say!(
        t,
        "{:<18} {:>8.2} (SD {:>5.2}) {:>14.2} {:>8}",
        "last 5 seconds",
        r.last_5s_rms_deg,
        r.last_5s_sd_deg,
        r.last_5s_true_rms_deg,
        p(1)
    );
}

pub fn run_track(a: TrackArgs, server: &crate::server_cmd::ServerArgs) -> Result<()> {
    if a.realtime {
        if a.compare {
            bail!("--compare runs in virtual time only");
        }
        if a.common.seeds > 1 {
            bail!("--seeds runs simulated joints in virtual time; --realtime runs one live server");
        }
        let rt = tokio::runtime::Builder::new_current_thread().enable_all().build()?;
        let v = rt.block_on(realtime(server, &a))?;
        return print(a.common.json, &v, || {
            println!(
                "Table V, shortened, live on {} ({} steps of {} s, {} feedback, payload assumed {} kg)",
                server.server,
                v["steps"],
                a.realtime_step_s,
                a.feedback.feedback().name(),
                a.payload_kg
            );
            println!(
                "  first window RMS vs IMU: {:.2}°   last window: {:.2}°",
                v["first_5s_rms_deg"].as_f64().unwrap_or(f64::NAN),
                v["last_5s_rms_deg"].as_f64().unwrap_or(f64::NAN)
            );
            println!(
                "  first window RMS vs estimate: {:.2}°   last window: {:.2}°   (run {})",
                v["first_5s_estimate_rms_deg"].as_f64().unwrap_or(f64::NAN),
                v["last_5s_estimate_rms_deg"].as_f64().unwrap_or(f64::NAN),
                v["run_id"]
            );
        });
    }
    single_noise(&a.common)?;
    seeded(&a.common, |c| track_report(&a, c))
}

fn track_report(a: &TrackArgs, c: &CommonArgs) -> Result<(Value, String)> {
    let (rig, cal, h) = calibrated_rig(c)?;
    let cal = Calibrator::TwoVariable(cal.calibration);
    let opts = |fb| TrackOptions { steps: a.steps, repeats: a.repeats, levels: a.levels.levels(), ..TrackOptions::paper(a.payload_kg, fb) };
    let mut t = String::new();
    if a.compare {
        let p = phase("tracking the steps with inductance feedback, then with IMU feedback".into());
        let ind = track::track(&mut rig.clone(), &cal, h, &opts(Feedback::Inductance))?;
        let imu = track::track(&mut rig.clone(), &cal, h, &opts(Feedback::Imu))?;
        p.finish_and_clear();
        let c = track::compare(&ind, &imu);
        let v = json!({"inductance": track_json(&ind), "imu": track_json(&imu), "paired_t": c, "levels": a.levels.name()});
        print_track(&mut t, &ind);
        print_track(&mut t, &imu);
        for (name, test) in [("first 5 s", c.first_5s), ("last 5 s", c.last_5s)] {
            if let Some(test) = test {
                // A p-value under the printed precision is "p < 0.001", not "p = 0.000".
                let p = if test.p < 0.001 { "p < 0.001".to_string() } else { format!("p = {:.3}", test.p) };
                say!(
                    t,
                    "paired t-test, {name}: inductance − IMU = {:+.3}°, t = {:.2}, df = {}, {p}",
                    test.mean_difference,
                    test.t,
                    test.df
                );
            }
        }
        return Ok((v, t));
    }
    let p = phase("tracking the steps".into());
    let r = track::track(&mut rig.clone(), &cal, h, &opts(a.feedback.feedback()))?;
    p.finish_and_clear();
    print_track(&mut t, &r);
    let mut v = track_json(&r);
    v["levels"] = json!(a.levels.name());
    Ok((v, t))
}

/// One recorded sample: (step index, seconds into the step, error vs IMU, error vs estimate), degrees.
type Row = (usize, f64, Option<f64>, Option<f64>);

/// The shortened experiment on a live server: one control session through
/// the step sequence, then the run it recorded read back, split at each
/// setpoint change, and scored against the IMU the run logged (the server's
/// simulated truth is not visible over the API; the estimate's own tracking
/// error is reported beside).
/// The live session of `experiment track --realtime`: the steps of `seq`,
/// `step` each; returns the id of the run it recorded.
async fn realtime_session(
    c: &bellows_client::Client,
    a: &TrackArgs,
    fb: bellows_proto::v1::FeedbackSource,
    seq: &[bellows_model::kinematics::Bend],
    step: std::time::Duration,
) -> Result<i64> {
    use bellows_proto::v1 as pb;
    use std::time::{Duration, Instant};
    let mut s = c.open_control(&a.joint, fb, Some((seq[0].u_rad, seq[0].v_rad)), "experiment track (realtime)").await?;
    let run_id = s.opened.run_id;
    let t0 = Instant::now();
    for (k, sp) in seq.iter().enumerate() {
        if k > 0 {
            s.set(sp.u_rad, sp.v_rad).await?;
        }
        let end = t0 + step * (k as u32 + 1);
        let mut beat = Instant::now();
        while Instant::now() < end {
            if beat.elapsed() > Duration::from_millis(50) {
                s.heartbeat().await?;
                beat = Instant::now();
            }
            match tokio::time::timeout(Duration::from_millis(50), s.next()).await {
                Ok(Ok(Some(pb::control_response::Event::Ended(e)))) => {
                    bail!("the session ended early: {:?}: {}", e.reason(), e.detail)
                }
                Ok(Err(e)) => return Err(e.into()),
                _ => {}
            }
        }
    }
    s.finish().await?;
    while let Ok(Ok(Some(ev))) = tokio::time::timeout(Duration::from_secs(5), s.next()).await {
        if matches!(ev, pb::control_response::Event::Ended(_)) {
            break;
        }
    }
    Ok(run_id)
}

#[allow(clippy::too_many_lines, reason = "the real-time experiment's steps, in the order they run")]
async fn realtime(server: &crate::server_cmd::ServerArgs, a: &TrackArgs) -> Result<Value> {
    use bellows_proto::v1 as pb;
    use std::time::Duration;
    let c = server.connect().await?;
    let fb = match a.feedback {
        FeedbackArg::Inductance => pb::FeedbackSource::Inductance,
        FeedbackArg::Imu => pb::FeedbackSource::Imu,
    };
    let seq = track::step_sequence(a.payload_kg, a.steps, a.levels.levels());
    // The first and the last 5 s of each step are scored (Table V), so a step is at least 10 s.
    let step = Duration::try_from_secs_f64(a.realtime_step_s)
        .ok()
        .filter(|d| (Duration::from_secs(10)..=Duration::from_secs(600)).contains(d))
        .ok_or_else(|| {
            anyhow::anyhow!("--realtime-step-s {} must be 10 to 600: the first and the last 5 s of each step are scored", a.realtime_step_s)
        })?;
    let prior = c.controller_config(&a.joint).await?;
    let k_d = if a.payload_kg > 0.0 { 0.1 } else { 0.0 };
    if prior.k_d != k_d {
        c.set_controller_config(&a.joint, pb::ControllerConfig { k_d, ..prior }).await?;
    }
    // The server's k_d is restored on every path out of the session, error or not.
    let outcome = realtime_session(&c, a, fb, &seq, step).await;
    if prior.k_d != k_d
        && let Err(e) = c.set_controller_config(&a.joint, prior).await
    {
        // The session's own error, if any, is the one to report; this one is said too.
        eprintln!("bellows: could not restore the controller's k_d to {}: {e}", prior.k_d);
        if outcome.is_ok() {
            return Err(e.into());
        }
    }
    let run_id = outcome?;
    // The recorded run, scored per step.
    let mut runs = c.runs();
    let mut stream = runs.read_run(pb::ReadRunRequest { run_id, omit_raw: true, ..Default::default() }).await?.into_inner();
    let mut rows: Vec<Row> = Vec::new();
    let (mut step_k, mut step_start, mut last_sp) = (0usize, None::<i64>, None::<(f64, f64)>);
    while let Some(batch) = stream.message().await? {
        for smp in batch.samples {
            let sp = (smp.setpoint_u_rad, smp.setpoint_v_rad);
            if !(sp.0.is_finite() && sp.1.is_finite()) {
                continue;
            }
            if last_sp.is_some_and(|l| l != sp) {
                step_k += 1;
                step_start = None;
            }
            last_sp = Some(sp);
            let t0 = *step_start.get_or_insert(smp.acquired_time_us);
            // The server's whole-joint bend and IMU bend: how far each tip points from the setpoint's.
            let est = crate::plot::tip_angle_deg(sp, (smp.overall_u_rad, smp.overall_v_rad));
            let imu = match smp.imu_bend_rad.as_slice() {
                [u, v] => crate::plot::tip_angle_deg(sp, (*u, *v)),
                _ => None,
            };
            rows.push((step_k, (smp.acquired_time_us - t0) as f64 * 1e-6, imu, est));
        }
    }
    // Table V's windows: the first and the last 5 s of each step (steps are at least 10 s).
    let window = 5.0;
    let steps = step_k + 1;
    let score = |pick: fn(&Row) -> Option<f64>, first: bool| {
        let per_step: Vec<f64> = (0..steps)
            .filter_map(|k| {
                let e: Vec<f64> = rows
                    .iter()
                    .filter(|r| r.0 == k && if first { r.1 < window } else { r.1 >= a.realtime_step_s - window })
                    .filter_map(pick)
                    .collect();
                (!e.is_empty()).then(|| bellows_model::experiment::stats::rms(&e))
            })
            .collect();
        (!per_step.is_empty()).then(|| bellows_model::experiment::stats::mean(&per_step))
    };
    let paper = track::paper_table5(a.payload_kg, a.feedback.feedback());
    Ok(json!({
        "payload_kg": a.payload_kg,
        "feedback": a.feedback.feedback().name(),
        "first_5s_rms_deg": score(|r| r.2, true),
        "last_5s_rms_deg": score(|r| r.2, false),
        "first_5s_true_rms_deg": null,
        "last_5s_true_rms_deg": null,
        "first_5s_estimate_rms_deg": score(|r| r.3, true),
        "last_5s_estimate_rms_deg": score(|r| r.3, false),
        "paper_first_5s_rms_deg": paper.map(|p| p.0),
        "paper_last_5s_rms_deg": paper.map(|p| p.1),
        "steps": steps,
        "step_s": a.realtime_step_s,
        "window_s": window,
        "run_id": run_id,
        "samples": rows.len(),
        "realtime": true,
    }))
}
