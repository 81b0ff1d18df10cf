//! `bellows-mock`: the simulated joint behind a byte-faithful bridge and IMU
//! on pseudo-terminals, for running bellowsd or your own host code without
//! hardware.
//!
//! Control while running: connect to the `--control` Unix socket and send one
//! command per line; each gets one reply line:
//! `fault KIND[=VALUE]`, `clear`, `payload KG`, `tip-force NEWTONS`,
//! `metal CH FRACTION`, `disconnect SECONDS`, `status` (a JSON object).
//!
//! With `--firmware build/bridge.elf` the bridge is the real firmware, run in
//! simavr by `firmware/build/harness` against the same chip and joint (see
//! docs/firmware.md); the faults of the chip, the plant and the I²C bus
//! apply, and those the firmware decides for itself (slow-read, stall,
//! corrupt, drop, drift) are refused.

use std::io::{BufRead, BufReader, Write};
use std::os::unix::net::UnixListener;
use std::path::PathBuf;
use std::sync::{Arc, Mutex};

use anyhow::{Context, Result};
use bellows_device::mock::{
    BridgeHardware, Control, FaultSpec, Faults, FirmwareMock, FirmwareOptions, MockDevice, MockOptions, MockSnapshot,
};
use bellows_model::sim::SimConfig;
use clap::Parser;

/// Simulated bellows joint on pseudo-terminals.
#[derive(Debug, Parser)]
#[command(name = "bellows-mock", version)]
struct Args {
    /// Symlink to create for the bridge's serial port.
    #[arg(long)]
    link: Option<PathBuf>,
    /// Symlink to create for the IMU's serial port.
    #[arg(long)]
    imu_link: Option<PathBuf>,
    /// Payload at the end of the arm, kg.
    #[arg(long, default_value_t = 0.0)]
    payload_kg: f64,
    /// Lateral force at the distal plate towards bellows 1, newtons.
    #[arg(long, default_value_t = 0.0)]
    tip_force_n: f64,
    /// Fault to inject from the start: corrupt=RATE, drop=RATE, stall, drift=PPM,
    /// broken-coil=CH, over-range=CH, metal=CH[:FRACTION], flaky=SECONDS,
    /// slow-read=MICROSECONDS, amplitude=CH. Repeatable.
    #[arg(long = "fault", value_name = "KIND[=VALUE]")]
    faults: Vec<FaultSpec>,
    /// Seed of the as-built errors, the IMU bias and all noise.
    #[arg(long, default_value_t = bellows_model::sim::joint::DEFAULT_SEED)]
    seed: u64,
    /// Build the joint exactly to drawing (no coil or capacitor errors, perfect IMU).
    #[arg(long)]
    exact: bool,
    /// Switch off the LDC1614's conversion noise.
    #[arg(long)]
    no_noise: bool,
    /// Stress mode: convert at whatever rate the host asks, ignoring I²C timing.
    #[arg(long)]
    stress: bool,
    /// Unix socket for runtime control.
    #[arg(long)]
    control: Option<PathBuf>,
    /// Run this firmware ELF in simavr as the bridge, instead of the emulated firmware.
    #[arg(long, value_name = "PATH.elf")]
    firmware: Option<PathBuf>,
    /// The simavr harness for --firmware (default: `harness` beside the ELF).
    #[arg(long, requires = "firmware")]
    harness: Option<PathBuf>,
}

/// The mock that runs: the emulated firmware, or the real one in simavr.
enum Running {
    Emulated(MockDevice),
    Firmware(FirmwareMock),
}

impl Running {
    fn control(&self, c: Control) {
        match self {
            Running::Emulated(m) => m.control(c),
            Running::Firmware(m) => m.control(c),
        }
    }

    fn snapshot(&mut self) -> MockSnapshot {
        match self {
            Running::Emulated(m) => m.snapshot(),
            Running::Firmware(m) => m.snapshot(),
        }
    }

    fn link_path(&self) -> &std::path::Path {
        match self {
            Running::Emulated(m) => m.link_path(),
            Running::Firmware(m) => m.link_path(),
        }
    }

    fn imu_path(&self) -> &std::path::Path {
        match self {
            Running::Emulated(m) => m.imu_path(),
            Running::Firmware(m) => m.imu_path(),
        }
    }

    fn stop(&mut self) {
        match self {
            Running::Emulated(m) => m.stop(),
            Running::Firmware(m) => m.stop(),
        }
    }

    fn is_firmware(&self) -> bool {
        matches!(self, Running::Firmware(_))
    }
}

fn main() -> Result<()> {
    tracing_subscriber::fmt().with_env_filter(tracing_subscriber::EnvFilter::from_default_env()).with_writer(std::io::stderr).init();
    let args = Args::parse();
    let mut faults = Faults::default();
    let mut flaky = None;
    let mut metal = Vec::new();
    for f in &args.faults {
        f.apply(&mut faults);
        match *f {
            FaultSpec::Flaky(p) => flaky = Some(p),
            FaultSpec::Metal(ch, x) => metal.push((ch, x)),
            _ => {}
        }
    }
    let mut sim = if args.exact { SimConfig::exact() } else { SimConfig::default() };
    sim.seed = args.seed;
    sim.rod.payload_kg = args.payload_kg;
    sim.rod.tip_force_n = [args.tip_force_n, 0.0, 0.0];
    let hardware = BridgeHardware { stress: args.stress, noise: !args.no_noise, ..Default::default() };
    let running = match &args.firmware {
        Some(elf) => {
            if flaky.is_some() || args.stress {
                anyhow::bail!("flaky and --stress are refused with --firmware: the firmware owns its UART and its timing");
            }
            let opts = FirmwareOptions {
                harness: args.harness.clone(),
                link: args.link.clone(),
                imu_link: args.imu_link.clone(),
                hardware,
                sim,
                faults: faults.clone(),
                ..FirmwareOptions::new(elf)
            };
            Running::Firmware(FirmwareMock::spawn(opts).context("starting the firmware in simavr")?)
        }
        None => {
            let opts = MockOptions {
                link: args.link.clone(),
                imu_link: args.imu_link.clone(),
                hardware,
                sim,
                faults: faults.clone(),
                flaky_period_s: flaky,
                sample_log: None,
                truth_log: None,
            };
            Running::Emulated(MockDevice::spawn(opts).context("starting the mock")?)
        }
    };
    let mock = Arc::new(Mutex::new(running));
    {
        let mut m = mock.lock().map_err(|_| anyhow::anyhow!("mock lock poisoned"))?;
        for (ch, x) in metal {
            m.control(Control::SetMetalBias(ch, x));
        }
        let snap = m.snapshot();
        println!("bridge: {} -> {}", m.link_path().display(), snap.link_device.display());
        println!("imu:    {} -> {}", m.imu_path().display(), snap.imu_device.display());
    }
    if let Some(path) = &args.control {
        let _ = std::fs::remove_file(path);
        let listener = UnixListener::bind(path).with_context(|| format!("binding the control socket {}", path.display()))?;
        println!("control: {}", path.display());
        let mock = Arc::clone(&mock);
        std::thread::spawn(move || {
            let faults = Arc::new(Mutex::new(faults));
            for stream in listener.incoming().flatten() {
                let mock = Arc::clone(&mock);
                let faults = Arc::clone(&faults);
                std::thread::spawn(move || serve_control(stream, &mock, &faults));
            }
        });
    }
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build()?;
    rt.block_on(async {
        let mut term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())?;
        tokio::select! {
            r = tokio::signal::ctrl_c() => r?,
            _ = term.recv() => {}
        }
        anyhow::Ok(())
    })?;
    if let Ok(mut m) = mock.lock() {
        m.stop();
    }
    // Leave no dangling links behind: a host must not open a dead pty by them.
    for path in [&args.control, &args.link, &args.imu_link].into_iter().flatten() {
        let _ = std::fs::remove_file(path);
    }
    Ok(())
}

fn serve_control(stream: std::os::unix::net::UnixStream, mock: &Mutex<Running>, faults: &Mutex<Faults>) {
    let Ok(mut writer) = stream.try_clone() else { return };
    for line in BufReader::new(stream).lines().map_while(Result::ok) {
        let reply = match handle(line.trim(), mock, faults) {
            Ok(s) => s,
            Err(e) => format!("error: {e}"),
        };
        if writeln!(writer, "{reply}").is_err() {
            return;
        }
    }
}

fn handle(line: &str, mock: &Mutex<Running>, faults: &Mutex<Faults>) -> Result<String, String> {
    let mut m = mock.lock().map_err(|_| "mock lock poisoned".to_string())?;
    let mut words = line.split_whitespace();
    let num = |w: Option<&str>| -> Result<f64, String> {
        let w = w.ok_or("missing value")?;
        let x: f64 = w.parse().map_err(|_| format!("{w:?} is not a number"))?;
        x.is_finite().then_some(x).ok_or_else(|| "value must be finite".to_string())
    };
    match words.next() {
        Some("fault") => {
            let spec: FaultSpec = words.next().ok_or("fault needs KIND[=VALUE]")?.parse()?;
            let mut f = faults.lock().map_err(|_| "fault lock poisoned".to_string())?;
            match spec {
                FaultSpec::Metal(ch, x) => m.control(Control::SetMetalBias(ch, x)),
                FaultSpec::Flaky(_) => return Err("flaky is a start-up option; use disconnect SECONDS".into()),
                _ => {
                    let mut next = f.clone();
                    spec.apply(&mut next);
                    if m.is_firmware()
                        && let Some(why) = bellows_device::mock::firmware::refused_fault(&next)
                    {
                        return Err(why.into());
                    }
                    *f = next;
                    m.control(Control::SetFaults(f.clone()));
                }
            }
            Ok("ok".into())
        }
        Some("clear") => {
            let mut f = faults.lock().map_err(|_| "fault lock poisoned".to_string())?;
            *f = Faults::default();
            m.control(Control::SetFaults(f.clone()));
            for ch in 0..4 {
                m.control(Control::SetMetalBias(ch, 0.0));
            }
            Ok("ok".into())
        }
        Some("payload") => {
            let kg = num(words.next())?;
            if kg < 0.0 {
                return Err("payload must not be negative".into());
            }
            m.control(Control::SetPayloadKg(kg));
            Ok("ok".into())
        }
        Some("tip-force") => {
            m.control(Control::SetTipForceN([num(words.next())?, 0.0, 0.0]));
            Ok("ok".into())
        }
        Some("metal") => {
            let word = words.next().unwrap_or_default();
            // A channel is a whole number 0–3, not a float cast down (−1 → 0, 1.7 → 1).
            let ch = match word.parse::<usize>() {
                Ok(c) if c <= 3 => c,
                _ => return Err(format!("metal CH FRACTION: channel {word:?} must be 0, 1, 2 or 3")),
            };
            let x = num(words.next())?;
            if !(0.0..0.5).contains(&x) {
                return Err("metal CH FRACTION needs a fraction in [0, 0.5)".into());
            }
            m.control(Control::SetMetalBias(ch, x));
            Ok("ok".into())
        }
        Some("disconnect") => {
            m.control(Control::Disconnect(num(words.next())?.max(0.0)));
            Ok("ok".into())
        }
        Some("status") => {
            let s = m.snapshot();
            Ok(serde_json::json!({
                "time_s": s.time_s,
                "host_connected": s.host_connected,
                "link_device": s.link_device,
                "samples_sent": s.counters.samples_sent,
                "overflows": s.counters.overflows,
                "mixed_passed": s.counters.mixed_passed,
                "mixed_flagged": s.counters.mixed_flagged,
                "clean_flagged": s.counters.clean_flagged,
                "rx_errors": s.counters.rx_errors,
                "frames_dropped": s.counters.frames_dropped,
                "outputs": s.outputs,
                "pressures_pa": s.pressures_pa,
                "watchdog_tripped": s.watchdog_tripped,
                "inductances_h": s.inductances_h,
                "reconnects": s.reconnects,
                "firmware": s.firmware.as_ref().map(|f| serde_json::json!({
                    "sim_time_s": f.sim_time_s,
                    "sets_sent": f.sets_sent,
                    "mixed_sets": f.mixed_sets,
                    "whole_sets": f.whole_sets,
                    "stack_used_bytes": f.stack_used_bytes,
                    "idle_permille": f.idle_permille,
                    "idle_cycles_per_set": f.idle_cycles_per_set,
                    "latency_max_us": f.latency_max_us,
                    "latency_mean_us": f.latency_mean_us,
                    "scl_falls": f.scl_falls,
                    "resets": f.resets,
                    "harness_running": f.harness_running,
                })),
            })
            .to_string())
        }
        Some(other) => Err(format!("unknown command {other:?} (fault, clear, payload, tip-force, metal, disconnect, status)")),
        None => Err("empty command".into()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn metal_takes_only_a_whole_channel_0_to_3() {
        let mock = Mutex::new(Running::Emulated(MockDevice::spawn(MockOptions::default()).expect("a mock")));
        let faults = Mutex::new(Faults::default());
        assert_eq!(handle("metal 2 0.1", &mock, &faults), Ok("ok".into()));
        for bad in ["metal -1 0.1", "metal 1.7 0.1", "metal 4 0.1", "metal x 0.1"] {
            let e = handle(bad, &mock, &faults).expect_err(bad);
            assert!(e.contains("must be 0, 1, 2 or 3"), "{bad}: {e}");
        }
        assert!(handle("metal 1 0.7", &mock, &faults).expect_err("fraction").contains("fraction"));
    }
}
