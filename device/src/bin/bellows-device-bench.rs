//! `bellows-device-bench`: fuzzing and throughput figures for the device layer.
//!
//! - `fuzz --inputs N`: arbitrary bytes and mutated valid frames (bit flips,
//!   truncation, insertion, splicing, duplication) through the frame decoder,
//!   both message parsers, the emulated firmware and the IMU emulation. Any
//!   panic aborts the run; valid frames must round-trip. Prints the count.
//! - `decode`: decode throughput of a sample stream (MB/s, frames/s), with conversion.
//! - `mock [--stress]`: how many four-channel sets per second the emulated
//!   bridge and the plant (both halves' inductances per set) sustain.
//! - `host --rate HZ --seconds S`: host CPU per sample receiving from
//!   `bellows-mock` (a separate process, found beside this binary).
//! - `sets --seconds S [--json]`: whole conversion sets. The host driver reads
//!   the mock over a pty at the default configuration, twice: with the
//!   bridge's normal read delay, and with a delay that makes mixing certain.
//!   Each sample the host received is checked against the mock's ground
//!   truth (did its four channels come from one set?) and the host's flag.
//! - `firmware --elf firmware/build/bridge.elf --seconds S`: the real
//!   firmware in simavr (docs/firmware.md) read by the host driver at the
//!   default configuration: sustained sets/s against the chip's set rate,
//!   the AVR's idle cycles per set, and the latency from the INTB edge to the
//!   last byte of the sample on the wire, as simavr times it and as a real
//!   400 kHz bus would.
//!
//! Every subcommand prints one JSON object.

use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use bellows_device::ldc1614::{self, LdcConfig};
use bellows_device::mock::imu::MockImu;
use bellows_device::mock::{BridgeHardware, MockBridge};
use bellows_device::protocol::{BridgeMessage, FrameDecoder, HostMessage, Sample, encode_bridge, encode_host};
use bellows_model::sim::SimConfig;
use bellows_model::sim::rng::SimRng;
use clap::{Parser, Subcommand};
use serde_json::json;

#[derive(Debug, Parser)]
#[command(name = "bellows-device-bench", version)]
struct Args {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Debug, Subcommand)]
enum Cmd {
    /// Feed arbitrary and mutated frames to every decoder.
    Fuzz {
        /// How many inputs.
        #[arg(long, default_value_t = 1_000_000)]
        inputs: u64,
        /// Seed.
        #[arg(long, default_value_t = 1)]
        seed: u64,
    },
    /// Decode throughput.
    Decode {
        /// Frames to decode.
        #[arg(long, default_value_t = 2_000_000)]
        frames: usize,
    },
    /// Emulated bridge + plant capacity.
    Mock {
        /// Ignore I²C timing and convert at every poll.
        #[arg(long)]
        stress: bool,
        /// Virtual seconds to run.
        #[arg(long, default_value_t = 5.0)]
        seconds: f64,
    },
    /// Whole-set reads on data-ready, checked against the mock's ground truth.
    Sets {
        /// Seconds to stream in each case (10 000 sets take about 20.4 s).
        #[arg(long, default_value_t = 21.0)]
        seconds: f64,
        /// Print one JSON object (the default; kept for symmetry with the other benches).
        #[arg(long)]
        json: bool,
    },
    /// The real firmware in simavr: sets/s, idle cycles per set, INTB-to-wire latency.
    Firmware {
        /// The firmware's ELF; the harness is the `harness` beside it.
        #[arg(long, default_value = "firmware/build/bridge.elf")]
        elf: std::path::PathBuf,
        /// Seconds to stream (simavr's, which the harness keeps at the wall clock's rate).
        #[arg(long, default_value_t = 10.0)]
        seconds: f64,
        /// The I²C bus: `real` (400 kHz as the TWI runs it, with a 300 ns
        /// rise), or `simavr` (simavr 1.6's own timing: 9 µs a byte, no time
        /// for START and STOP).
        #[arg(long, default_value = "real")]
        twi: bellows_device::mock::firmware::Twi,
        /// Print one JSON object (the default; kept for symmetry with the other benches).
        #[arg(long)]
        json: bool,
    },
    /// Host CPU per sample against a separate bellows-mock process.
    Host {
        /// Sample rate.
        #[arg(long, default_value_t = 1000.0)]
        rate: f64,
        /// Seconds to measure.
        #[arg(long, default_value_t = 10.0)]
        seconds: f64,
    },
}

fn main() -> Result<()> {
    match Args::parse().cmd {
        Cmd::Fuzz { inputs, seed } => fuzz(inputs, seed),
        Cmd::Decode { frames } => decode(frames),
        Cmd::Mock { stress, seconds } => mock(stress, seconds),
        Cmd::Host { rate, seconds } => host(rate, seconds),
        Cmd::Sets { seconds, json: _ } => sets(seconds),
        Cmd::Firmware { elf, seconds, twi, json: _ } => firmware(&elf, seconds, twi),
    }
}

fn random_message(rng: &mut SimRng) -> (Vec<u8>, bool) {
    let mut out = Vec::new();
    let pick = rng.next_u64() % 6;
    let v = rng.next_u64();
    if pick < 3 {
        let m = match pick {
            0 => BridgeMessage::Sample(Sample {
                sample_seq: v as u32,
                time_us: (v >> 32) as u32,
                status: v as u16,
                data: [v as u32; 4],
                flags: (v >> 48) as u8,
            }),
            1 => BridgeMessage::Ack { for_seq: v as u16, for_type: (v >> 16) as u8 },
            _ => BridgeMessage::RegisterValue { addr: v as u8, value: (v >> 8) as u16 },
        };
        encode_bridge(&m, v as u16, &mut out);
        (out, true)
    } else {
        let m = match pick {
            3 => HostMessage::WriteRegister { addr: v as u8, value: (v >> 8) as u16 },
            4 => HostMessage::SetOutputs { counts: [v as u16; 4] },
            _ => HostMessage::StartStream { period_us: v as u32, dwell_ns: (v >> 32) as u32 },
        };
        encode_host(&m, v as u16, &mut out);
        (out, false)
    }
}

fn mutate(bytes: &mut Vec<u8>, rng: &mut SimRng) {
    let n = 1 + rng.next_u64() % 4;
    for _ in 0..n {
        if bytes.is_empty() {
            bytes.push(rng.next_u64() as u8);
            continue;
        }
        let i = (rng.next_u64() as usize) % bytes.len();
        match rng.next_u64() % 5 {
            0 => bytes[i] ^= 1 << (rng.next_u64() % 8),
            1 => bytes.truncate(i),
            2 => bytes.insert(i, rng.next_u64() as u8),
            3 => {
                let chunk: Vec<u8> = bytes[i..].to_vec();
                bytes.extend_from_slice(&chunk);
            }
            _ => bytes[i] = 0,
        }
    }
}

fn fuzz(inputs: u64, seed: u64) -> Result<()> {
    let mut rng = SimRng::new(seed);
    let mut host_side = FrameDecoder::new();
    let mut bridge = MockBridge::new(BridgeHardware::default(), &SimConfig::default())?;
    let mut imu = MockImu::new();
    let start = Instant::now();
    let (mut decoded, mut round_trips) = (0u64, 0u64);
    let q = nalgebra::UnitQuaternion::identity();
    let mut t = 0.0;
    for i in 0..inputs {
        let input: Vec<u8> = match i % 3 {
            // Arbitrary bytes.
            0 => (0..(rng.next_u64() % 80) as usize).map(|_| rng.next_u64() as u8).collect(),
            // A valid frame, mutated.
            1 => {
                let (mut f, _) = random_message(&mut rng);
                mutate(&mut f, &mut rng);
                f
            }
            // A valid frame, which must decode to exactly itself.
            _ => {
                let (f, _) = random_message(&mut rng);
                let mut d = FrameDecoder::new();
                let mut got = None;
                d.push(&f, |r| got = r.ok());
                let frame = got.context("a valid frame did not decode")?;
                let mut again = Vec::new();
                bellows_device::protocol::encode_frame(frame.msg_type, frame.seq, &frame.payload, &mut again);
                if again != f {
                    bail!("round trip failed for input {i}");
                }
                round_trips += 1;
                f
            }
        };
        host_side.push(&input, |r| {
            if let Ok(f) = r {
                decoded += 1;
                let _ = BridgeMessage::parse(&f);
                let _ = HostMessage::parse(&f);
            }
        });
        // The emulated firmware and IMU must survive the same bytes.
        if i % 16 == 0 {
            t += 1e-4;
            bridge.receive(&input, t);
            let _ = bridge.take_output();
            imu.receive(&input, t, q);
            let _ = imu.take_output();
        }
    }
    let s = host_side.stats();
    println!(
        "{}",
        json!({
            "inputs": inputs,
            "frames_decoded": decoded,
            "round_trips": round_trips,
            "crc_errors": s.crc_errors,
            "malformed": s.malformed,
            "oversize": s.oversize,
            "seconds": start.elapsed().as_secs_f64(),
        })
    );
    Ok(())
}

fn decode(frames: usize) -> Result<()> {
    let mut wire = Vec::with_capacity(frames * 36);
    for i in 0..frames {
        let s = Sample { sample_seq: i as u32, time_us: (i * 1000) as u32, status: 0x004F, data: [0x0200_0000 + i as u32; 4], flags: 0 };
        encode_bridge(&BridgeMessage::Sample(s), i as u16, &mut wire);
    }
    let cfg = LdcConfig::default();
    let tank = [104e-12; 4];
    let mut d = FrameDecoder::new();
    let mut n = 0u64;
    let mut sum = 0.0;
    let start = Instant::now();
    for chunk in wire.chunks(4096) {
        d.push(chunk, |r| {
            if let Ok(f) = r
                && let Ok(BridgeMessage::Sample(s)) = BridgeMessage::parse(&f)
            {
                let c = ldc1614::convert(&cfg, &tank, s.status, &s.data, s.flags != 0);
                sum += c[0].inductance_h.unwrap_or(0.0);
                n += 1;
            }
        });
    }
    let secs = start.elapsed().as_secs_f64();
    std::hint::black_box(sum);
    println!(
        "{}",
        json!({
            "frames": n,
            "bytes": wire.len(),
            "mb_per_s": wire.len() as f64 / secs / 1e6,
            "frames_per_s": n as f64 / secs,
            "ns_per_frame": secs / n as f64 * 1e9,
        })
    );
    Ok(())
}

fn mock(stress: bool, seconds: f64) -> Result<()> {
    let hw = BridgeHardware { stress, ..Default::default() };
    let mut link = bellows_device::mock::virtual_link::VirtualLink::new(MockBridge::new(hw, &SimConfig::default())?);
    let mut cfg = LdcConfig::default();
    for ch in &mut cfg.channels {
        // The four-channel ceiling: about 1 000 sets/s (I²C-bound on real hardware).
        ch.rcount = 0x0300;
        ch.settlecount = 16;
    }
    let rt = tokio::runtime::Builder::new_current_thread().build()?;
    rt.block_on(ldc1614::configure(&mut link, &cfg))?;
    let period_us = if stress { 200 } else { (cfg.set_period_s() * 1e6) as u32 };
    link.request(&HostMessage::StartStream { period_us, dwell_ns: (cfg.min_dwell_s() * 1e9) as u32 }, "start")?;
    link.bridge.joint_mut().set_commands_pa([0.15e6, 0.2e6, 0.25e6, 0.2e6])?;
    let start = Instant::now();
    let t0 = link.now_s;
    let before = link.bridge.counters().samples_sent;
    while link.now_s - t0 < seconds {
        link.run_for(0.05);
        link.request(&HostMessage::Heartbeat, "heartbeat")?;
        link.inbox.clear();
    }
    let wall = start.elapsed().as_secs_f64();
    let sets = link.bridge.counters().samples_sent - before;
    let virtual_rate = sets as f64 / seconds;
    println!(
        "{}",
        json!({
            "stress": stress,
            "virtual_seconds": seconds,
            "sets": sets,
            "sets_per_virtual_s": virtual_rate,
            "wall_s": wall,
            "us_per_set": wall / sets as f64 * 1e6,
            "real_time_factor": seconds / wall,
            "sustainable_sets_per_s": sets as f64 / wall,
        })
    );
    Ok(())
}

/// CPU seconds (user + system) of this process, from /proc/self/stat.
fn cpu_seconds() -> Result<f64> {
    let stat = std::fs::read_to_string("/proc/self/stat")?;
    let after = stat.rsplit_once(')').context("malformed /proc/self/stat")?.1;
    let fields: Vec<&str> = after.split_whitespace().collect();
    let utime: f64 = fields.get(11).context("no utime")?.parse()?;
    let stime: f64 = fields.get(12).context("no stime")?.parse()?;
    // Linux reports clock ticks; USER_HZ is 100 on every mainstream configuration.
    Ok((utime + stime) / 100.0)
}

fn host(rate: f64, seconds: f64) -> Result<()> {
    let exe = std::env::current_exe()?;
    let mock_bin = exe.with_file_name("bellows-mock");
    if !mock_bin.is_file() {
        bail!("bellows-mock not found beside {} (build it: cargo build --release -p bellows-device)", exe.display());
    }
    let dir = std::env::temp_dir().join(format!("bellows-bench-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    let link_path = dir.join("bridge");
    let mut child = std::process::Command::new(&mock_bin)
        .args(["--stress", "--link"])
        .arg(&link_path)
        .stdout(std::process::Stdio::null())
        .spawn()
        .context("starting bellows-mock")?;
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build()?;
    let result = rt.block_on(async {
        for _ in 0..100 {
            if link_path.exists() {
                break;
            }
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
        let cancel = tokio_util::sync::CancellationToken::new();
        let mut cfg = bellows_device::link::LinkConfig::new(&link_path);
        // Stress mode forces one set per chip set period.
        let set_period = 1.0 / rate;
        let mut ldc = LdcConfig::default();
        let per_ch = set_period / 4.0 * 40e6 / 16.0;
        for ch in &mut ldc.channels {
            ch.rcount = per_ch.clamp(16.0, 65535.0) as u16;
            ch.settlecount = 16;
        }
        cfg.ldc = ldc;
        let link = bellows_device::link::Link::spawn(cfg, cancel.clone())?;
        let mut rx = link.subscribe();
        let mut st = link.state();
        tokio::time::timeout(Duration::from_secs(10), st.wait_for(|s| matches!(s, bellows_device::link::LinkState::Connected(_))))
            .await
            .context("no connection to the mock")??;
        // Warm up, then measure.
        tokio::time::sleep(Duration::from_secs(1)).await;
        while rx.try_recv().is_ok() {}
        let c0 = cpu_seconds()?;
        let w0 = Instant::now();
        let mut n = 0u64;
        while w0.elapsed().as_secs_f64() < seconds {
            match tokio::time::timeout(Duration::from_secs(2), rx.recv()).await {
                Ok(Ok(_)) => n += 1,
                Ok(Err(tokio::sync::broadcast::error::RecvError::Lagged(k))) => n += k,
                _ => break,
            }
        }
        let wall = w0.elapsed().as_secs_f64();
        let cpu = cpu_seconds()? - c0;
        let counters = link.counters();
        cancel.cancel();
        anyhow::Ok(json!({
            "rate_hz": n as f64 / wall,
            "samples": n,
            "host_cpu_percent": cpu / wall * 100.0,
            "host_cpu_us_per_sample": cpu / n.max(1) as f64 * 1e6,
            "samples_lost": counters.samples_lost,
            "crc_errors": counters.crc_errors,
        }))
    });
    let _ = child.kill();
    let _ = child.wait();
    let _ = std::fs::remove_dir_all(&dir);
    println!("{}", result?);
    Ok(())
}

/// One case of `sets`: stream for `seconds` with the bridge waiting
/// `slow_read_s` after each data-ready edge.
async fn sets_case(seconds: f64, slow_read_s: f64) -> Result<serde_json::Value> {
    use bellows_device::link::{Link, LinkConfig, LinkState};
    use bellows_device::mock::{Faults, MockDevice, MockOptions};
    let dir = std::env::temp_dir().join(format!("bellows-sets-{}-{}", std::process::id(), (slow_read_s * 1e9) as u64));
    std::fs::create_dir_all(&dir)?;
    let (truth_tx, truth_rx) = std::sync::mpsc::sync_channel(1 << 20);
    let hw = BridgeHardware::default();
    let mock = MockDevice::spawn(MockOptions {
        link: Some(dir.join("bridge")),
        hardware: hw.clone(),
        faults: Faults { slow_read_s, ..Default::default() },
        truth_log: Some(truth_tx),
        ..Default::default()
    })?;
    let cancel = tokio_util::sync::CancellationToken::new();
    let cfg = LinkConfig::new(mock.link_path());
    let ldc = cfg.ldc;
    let link = Link::spawn(cfg, cancel.clone())?;
    let mut rx = link.subscribe();
    let mut st = link.state();
    tokio::time::timeout(Duration::from_secs(10), st.wait_for(|s| matches!(s, LinkState::Connected(_))))
        .await
        .context("no connection to the mock")??;
    // Let the first sets settle, then count.
    tokio::time::sleep(Duration::from_millis(300)).await;
    while rx.try_recv().is_ok() {}
    let mut flagged = std::collections::HashMap::new();
    let w0 = Instant::now();
    let mut lagged = 0u64;
    while w0.elapsed().as_secs_f64() < seconds {
        match tokio::time::timeout(Duration::from_secs(2), rx.recv()).await {
            Ok(Ok(s)) => {
                let host_flag = s.channels.iter().any(|c| c.quality.0 & ldc1614::Quality::SET_UNCERTAIN != 0);
                flagged.insert(s.bridge_seq, host_flag);
            }
            Ok(Err(tokio::sync::broadcast::error::RecvError::Lagged(k))) => lagged += k,
            _ => break,
        }
    }
    let wall = w0.elapsed().as_secs_f64();
    cancel.cancel();
    drop(mock);
    let _ = std::fs::remove_dir_all(&dir);
    let (mut mixed_passed, mut mixed_flagged, mut clean_flagged, mut matched) = (0u64, 0u64, 0u64, 0u64);
    for t in truth_rx.try_iter() {
        let Some(&host_flag) = flagged.get(&t.sample_seq) else { continue };
        matched += 1;
        match (t.mixed, host_flag) {
            (true, false) => mixed_passed += 1,
            (true, true) => mixed_flagged += 1,
            (false, true) => clean_flagged += 1,
            (false, false) => {}
        }
    }
    let budget = ldc.read_budget();
    Ok(json!({
        "sets": flagged.len(),
        "matched_with_truth": matched,
        "host_lagged": lagged,
        "mixed_passed": mixed_passed,
        "mixed_flagged": mixed_flagged,
        "clean_flagged": clean_flagged,
        "set_rate_hz": flagged.len() as f64 / wall,
        "chip_set_rate_hz": 1.0 / ldc.set_period_s(),
        "read_delay_us": (hw.isr_latency_s + slow_read_s) * 1e6,
        "dwell_us": budget.dwell_s * 1e6,
        "read_time_us": 9.0 * hw.i2c_register_read_s * 1e6,
    }))
}

fn sets(seconds: f64) -> Result<()> {
    if !(seconds.is_finite() && seconds > 0.0) {
        bail!("--seconds must be a positive number");
    }
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build()?;
    let dwell = LdcConfig::default().min_dwell_s();
    let out = rt.block_on(async {
        let default = sets_case(seconds, 0.0).await?;
        // 1.5 dwells: channel 0 has always landed again before it is latched.
        let slow = sets_case(seconds, 1.5 * dwell).await?;
        anyhow::Ok(json!({ "default": default, "slow_reader": slow }))
    })?;
    println!("{out}");
    Ok(())
}

/// A 16-bit register read in simavr 1.6: five TWI steps (address, pointer,
/// address, two data bytes) of 9 µs each, its model's "one TWI cycle = 1 µs".
const SIMAVR_REGISTER_READ_S: f64 = 5.0 * 9e-6;

#[allow(clippy::too_many_lines, reason = "a bench's procedure, read top to bottom as docs/performance.md describes it")]
fn firmware(elf: &std::path::Path, seconds: f64, twi: bellows_device::mock::firmware::Twi) -> Result<()> {
    use bellows_device::link::{Link, LinkConfig, LinkState};
    use bellows_device::mock::{FirmwareMock, FirmwareOptions};
    if !(seconds.is_finite() && seconds > 0.0) {
        bail!("--seconds must be a positive number");
    }
    let dir = std::env::temp_dir().join(format!("bellows-fw-bench-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    let mut fw = FirmwareMock::spawn(FirmwareOptions { link: Some(dir.join("bridge")), twi, ..FirmwareOptions::new(elf) })
        .context("starting the firmware in simavr (make -C firmware all harness builds it)")?;
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build()?;
    let out = rt.block_on(async {
        let cancel = tokio_util::sync::CancellationToken::new();
        let mut cfg = LinkConfig::new(fw.link_path());
        // bellowsd's default: SETTLECOUNT from DS-A eq. 10 for the paper's tanks.
        let d = bellows_model::design::design(&bellows_model::geometry::JointGeometry::default(), 0.0, None)?;
        for (ch, c) in cfg.ldc.channels.iter_mut().enumerate() {
            let tank = cfg.tank_capacitance_f[ch];
            let rp = ldc1614::drive::parallel_resistance_ohm(d.inductance_h, tank, d.resistance_ohm);
            c.settlecount = ldc1614::drive::settlecount_for_tank(d.inductance_h, tank, rp, cfg.ldc.clock.f_clk_hz() / f64::from(c.fref_divider.max(1)));
        }
        let ldc = cfg.ldc;
        let link = Link::spawn(cfg, cancel.clone())?;
        let mut rx = link.subscribe();
        let mut st = link.state();
        tokio::time::timeout(Duration::from_secs(15), st.wait_for(|s| matches!(s, LinkState::Connected(_))))
            .await
            .context("no connection to the firmware")??;
        tokio::time::sleep(Duration::from_millis(500)).await;
        while rx.try_recv().is_ok() {}
        let s0 = fw.snapshot().firmware.context("no firmware stats")?;
        let (mut samples, mut flagged, mut lagged) = (0u64, 0u64, 0u64);
        let mut edge_to_read_max_us = 0f64;
        let (mut lat_mean, mut lat_max, mut idle_per_set, mut idle_permille) = (Vec::new(), 0f64, Vec::new(), Vec::new());
        let mut next_report = s0.sim_time_s + 1.2;
        let s1 = loop {
            match tokio::time::timeout(Duration::from_millis(100), rx.recv()).await {
                Ok(Ok(s)) => {
                    samples += 1;
                    flagged += u64::from(s.channels.iter().any(|c| c.quality.0 & ldc1614::Quality::SET_UNCERTAIN != 0));
                }
                Ok(Err(tokio::sync::broadcast::error::RecvError::Lagged(k))) => lagged += k,
                Ok(Err(_)) => bail!("the link closed"),
                Err(_) => {}
            }
            let now = fw.snapshot().firmware.context("no firmware stats")?;
            // The harness reports once a simulated second; take each report once.
            if let Some(sc) = link.scope() {
                edge_to_read_max_us = edge_to_read_max_us.max(f64::from(sc.edge_to_last_read_max_us));
            }
            if now.sim_time_s >= next_report {
                next_report += 1.0;
                lat_mean.push(now.latency_mean_us);
                lat_max = lat_max.max(now.latency_max_us);
                idle_per_set.push(f64::from(now.idle_cycles_per_set));
                idle_permille.push(f64::from(now.idle_permille));
            }
            if now.sim_time_s - s0.sim_time_s >= seconds {
                break now;
            }
        };
        cancel.cancel();
        let sim = s1.sim_time_s - s0.sim_time_s;
        let mean = |v: &[f64]| if v.is_empty() { f64::NAN } else { v.iter().sum::<f64>() / v.len() as f64 };
        let hw = BridgeHardware::default();
        let latency_mean_us = mean(&lat_mean);
        let real_bus_extra_us = 9.0 * (hw.i2c_register_read_s - SIMAVR_REGISTER_READ_S) * 1e6;
        anyhow::Ok(json!({
            "seconds_simavr": sim,
            "sets_sent": s1.sets_sent - s0.sets_sent,
            "samples_received": samples,
            "samples_flagged": flagged,
            "host_lagged": lagged,
            "mixed_sets": s1.mixed_sets - s0.mixed_sets,
            // The host's count: the harness reports the firmware's own once a simulated second.
            "sets_per_s": samples as f64 / sim,
            "chip_set_rate_hz": 1.0 / ldc.set_period_s(),
            "idle_cycles_per_set": mean(&idle_per_set),
            "cycles_per_set": 16e6 * ldc.set_period_s(),
            "idle_permille": mean(&idle_permille),
            "latency_mean_us": latency_mean_us,
            "latency_max_us": lat_max,
            "latency_mean_real_bus_us": if twi == bellows_device::mock::firmware::Twi::Simavr { latency_mean_us + real_bus_extra_us } else { latency_mean_us },
            "stack_used_bytes": s1.stack_used_bytes,
            "twi": twi.name(),
            "idle_fraction": mean(&idle_permille) / 1000.0,
            // The firmware's own timer on its last STATUS read, and the bus's START-to-STOP as the harness timed it.
            "register_read_us": link.scope().map_or(f64::NAN, |s| s.register_read_us()),
            "bus_register_read_us": s1.register_read_us,
            "settlecount": ldc.channels[0].settlecount,
            // The firmware's own: its INTB edge to the end of the set's last read, the longest of the run.
            "edge_to_last_read_max_us": edge_to_read_max_us,
            // The link's own recoveries: none in a healthy run.
            "chip_reconfigures": link.counters().chip_reconfigures,
            "bridge_restarts": link.counters().bridge_restarts,
            "bridge_reboots": link.counters().bridge_reboots,
        }))
    })?;
    fw.stop();
    let _ = std::fs::remove_dir_all(&dir);
    println!("{out}");
    Ok(())
}
