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
    }
}

fn random_message(rng: &mut SimRng) -> (Vec<u8>, bool) {
    let mut out = Vec::new();
    let pick = rng.next_u64() % 6;
    let v = rng.next_u64();
    if pick < 3 {
        let m = match pick {
            0 => BridgeMessage::Sample(Sample { sample_seq: v as u32, time_us: (v >> 32) as u32, status: v as u16, data: [v as u32; 4] }),
            1 => BridgeMessage::Ack { for_seq: v as u16, for_type: (v >> 16) as u8 },
            _ => BridgeMessage::RegisterValue { addr: v as u8, value: (v >> 8) as u16 },
        };
        encode_bridge(&m, v as u16, &mut out);
        (out, true)
    } else {
        let m = match pick {
            3 => HostMessage::WriteRegister { addr: v as u8, value: (v >> 8) as u16 },
            4 => HostMessage::SetOutputs { counts: [v as u16; 4] },
            _ => HostMessage::StartStream { period_us: v as u32 },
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
        let s = Sample { sample_seq: i as u32, time_us: (i * 1000) as u32, status: 0x004F, data: [0x0200_0000 + i as u32; 4] };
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
                let c = ldc1614::convert(&cfg, &tank, s.status, &s.data);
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
    let period_us = if stress { 200 } else { (cfg.set_period_s() * 0.5e6) as u32 };
    link.request(&HostMessage::StartStream { period_us }, "start")?;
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
        cfg.calibrate_drive_current = false;
        // Stress mode converts at every poll; the link polls at twice the set rate.
        let set_period = 2.0 / rate;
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
