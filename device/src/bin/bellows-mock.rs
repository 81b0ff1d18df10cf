//! `bellows-mock`: the simulated joint behind a byte-faithful bridge and IMU
//! on pseudo-terminals, for running bellowsd or your own host code without
//! hardware.
//!
//! Control while running: connect to the `--control` Unix socket and send one
//! command per line; each gets one reply line (`bellows_device::mock::control`):
//! `fault KIND[=VALUE]`, `clear`, `payload KG`, `tip-force NEWTONS`,
//! `metal CH FRACTION`, `disconnect SECONDS`, `reset-bridge`, `reset-chip`,
//! `air off|on`, `power-cycle`, `status` (a JSON object).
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
use bellows_device::mock::control::{AnyMock, handle};
use bellows_device::mock::firmware::{Board, Twi};
use bellows_device::mock::mcp4728::DacEeprom;
use bellows_device::mock::{BridgeHardware, FaultSpec, Faults, FirmwareMock, FirmwareOptions, MockDevice, MockOptions};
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
    /// Fault to inject from the start (repeatable; the list: --help).
    #[arg(long = "fault", value_name = "KIND[=VALUE]", long_help = bellows_device::mock::faults_spec::fault_help())]
    faults: Vec<FaultSpec>,
    /// Seed of the as-built errors, the IMU bias and all noise.
    #[arg(long, default_value_t = bellows_model::sim::joint::DEFAULT_SEED)]
    seed: u64,
    /// Build the joint exactly to drawing (no coil or capacitor errors, perfect IMU).
    #[arg(long)]
    exact: bool,
    #[command(flatten)]
    plant: bellows_model::sim::flags::PlantFlags,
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
    /// The board around the firmware's MCU: `uno` (opening the port resets
    /// it; Optiboot 4.4), `nano-old` (ATmegaBOOT, which boot-loops after a
    /// watchdog reset), or `bare` (no board: for tests of the firmware alone).
    #[arg(long, requires = "firmware", default_value = "uno")]
    board: Board,
    /// How the harness times the firmware's I²C bus: `real` (400 kHz as the
    /// TWI runs it) or `simavr` (simavr 1.6's own: 9 µs a byte).
    #[arg(long, requires = "firmware", default_value = "real")]
    twi: Twi,
    /// The bus's rise time for --twi real, ns (300: the fast-mode limit).
    #[arg(long, requires = "firmware", default_value_t = 300, value_parser = clap::value_parser!(u32).range(0..=10_000))]
    twi_rise_ns: u32,
    /// The LDC1614's I²C address: 0x2a (ADDR low) or 0x2b (ADDR high).
    #[arg(long, value_parser = parse_ldc_address, default_value = "0x2a")]
    ldc_address: u8,
    /// What the firmware's DAC holds in EEPROM at power-up, for a used part:
    /// codes=C0:C1:C2:C3,vref=vdd|internal,gain=1|2 (a factory part: codes 0, VDD, gain 1).
    #[arg(long, requires = "firmware", value_name = "SPEC")]
    dac_eeprom: Option<DacEeprom>,
    /// The bootloader's time after an external reset, ms (Optiboot 4.4's LED
    /// flashes and its 1 s wait).
    #[arg(long, requires = "firmware", default_value_t = bellows_device::mock::firmware::OPTIBOOT_BOOT_MS,
          value_parser = clap::value_parser!(u32).range(0..=60_000))]
    boot_ms: u32,
}

fn main() -> Result<()> {
    tracing_subscriber::fmt().with_env_filter(tracing_subscriber::EnvFilter::from_default_env()).with_writer(std::io::stderr).init();
    let args = Args::parse();
    let mut faults = Faults::default();
    for f in &args.faults {
        f.apply(&mut faults);
    }
    let built = if args.exact { SimConfig::exact() } else { SimConfig::default() };
    let mut sim = args.plant.apply(SimConfig { seed: args.seed, ..built });
    sim.validate().context("the simulated joint")?;
    sim.rod.payload_kg = args.payload_kg;
    sim.rod.tip_force_n = [args.tip_force_n, 0.0, 0.0];
    let running = start(&args, sim, faults.clone())?;
    let mock = Arc::new(Mutex::new(running));
    {
        let mut m = mock.lock().map_err(|_| anyhow::anyhow!("mock lock poisoned"))?;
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

/// The mock the flags ask for: the emulated firmware, or the real one in simavr.
fn start(args: &Args, sim: SimConfig, faults: Faults) -> Result<AnyMock> {
    let hardware = BridgeHardware { stress: args.stress, noise: !args.no_noise, i2c_address: args.ldc_address, ..Default::default() };
    Ok(match &args.firmware {
        Some(elf) => {
            if args.stress {
                anyhow::bail!("--stress is refused with --firmware: the firmware decides its own timing");
            }
            let opts = FirmwareOptions {
                harness: args.harness.clone(),
                link: args.link.clone(),
                imu_link: args.imu_link.clone(),
                hardware,
                sim,
                faults: faults.clone(),
                board: args.board,
                boot_ms: args.boot_ms,
                dac_eeprom: args.dac_eeprom.unwrap_or_default(),
                twi: args.twi,
                twi_rise_ns: args.twi_rise_ns,
                ..FirmwareOptions::new(elf)
            };
            AnyMock::Firmware(FirmwareMock::spawn(opts).context("starting the firmware in simavr")?)
        }
        None => {
            let opts = MockOptions {
                link: args.link.clone(),
                imu_link: args.imu_link.clone(),
                hardware,
                sim,
                faults: faults.clone(),
                sample_log: None,
                truth_log: None,
                clock: None,
            };
            AnyMock::Emulated(MockDevice::spawn(opts).context("starting the mock")?)
        }
    })
}

fn parse_ldc_address(s: &str) -> Result<u8, String> {
    match s.to_ascii_lowercase().as_str() {
        "0x2a" | "42" => Ok(0x2A),
        "0x2b" | "43" => Ok(0x2B),
        other => Err(format!("an LDC1614 is at 0x2a or 0x2b, not {other}")),
    }
}

fn serve_control(stream: std::os::unix::net::UnixStream, mock: &Mutex<AnyMock>, faults: &Mutex<Faults>) {
    let Ok(mut writer) = stream.try_clone() else { return };
    for line in BufReader::new(stream).lines().map_while(Result::ok) {
        let reply = match (mock.lock(), faults.lock()) {
            (Ok(mut m), Ok(mut f)) => handle(line.trim(), &mut m, &mut f).unwrap_or_else(|e| format!("error: {e}")),
            _ => "error: the mock's lock is poisoned".into(),
        };
        if writeln!(writer, "{reply}").is_err() {
            return;
        }
    }
}
