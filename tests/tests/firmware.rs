//! The real bridge firmware in the loop: bellowsd ↔ pty ↔ the firmware's ELF
//! in simavr ↔ the chip model ↔ the simulated joint.
//!
//! These need Debian's gcc-avr, avr-libc, simavr and libsimavr-dev (and make
//! and a C compiler). Without them each test says so and skips; with
//! `CI=true` a missing package fails the test instead.
//!
//! A test binary of their own: cargo runs test binaries one after another,
//! so the harnesses (each keeps a core busy) never share the machine with
//! the timing-sensitive tests of the main end-to-end suite.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

use bellows_client::Client;
use bellows_device::mock::firmware::Board;
use bellows_device::mock::{Control, FaultSpec, FirmwareMock, FirmwareOptions, FirmwareStats, MockSnapshot};
use bellows_e2e::{client, eventually, scratch_dir, spawn_server};
use bellows_proto::v1 as pb;
use bellows_server::config::{Config, DeviceSource, JointConfig};

/// Waits for the first pose so that the joint is known to be streaming (30 s:
/// simavr on a loaded machine starts slower than the emulated bridge).
async fn first_pose(c: &mut Client, joint: &str) -> bellows_client::Pose {
    bellows_e2e::first_pose(c, joint, 30).await
}

/// The packages the firmware tests need.
const NEEDS: &str = "gcc-avr avr-libc simavr libsimavr-dev make";

fn firmware_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../firmware")
}

/// Runs `make` in firmware/ with `args`; its output on failure.
fn make(args: &[&str]) -> Result<(), String> {
    let out = std::process::Command::new("make").arg("-C").arg(firmware_dir()).args(args).output().map_err(|e| format!("make: {e}"))?;
    if out.status.success() {
        Ok(())
    } else {
        Err(format!("make {args:?} failed:\n{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr)))
    }
}

fn tools_present() -> Result<(), String> {
    let has = |cmd: &str| std::process::Command::new(cmd).arg("--version").output().is_ok_and(|o| o.status.success());
    let missing: Vec<&str> = [("avr-gcc", has("avr-gcc")), ("make", has("make")), ("cc", has("cc"))]
        .into_iter()
        .chain([("simavr headers", Path::new("/usr/include/simavr/sim_avr.h").exists())])
        .filter_map(|(n, ok)| (!ok).then_some(n))
        .collect();
    if missing.is_empty() { Ok(()) } else { Err(format!("missing {}", missing.join(", "))) }
}

/// The firmware's ELF, with the harness beside it, built once per test
/// binary from the sources; `None` (the test skips) where the tools are
/// missing, unless `CI=true`.
fn firmware_elf() -> Option<PathBuf> {
    static BUILT: OnceLock<Result<PathBuf, String>> = OnceLock::new();
    let built = BUILT.get_or_init(|| {
        tools_present().map_err(|e| format!("the firmware tests need Debian's {NEEDS}: {e}"))?;
        make(&["all", "harness"])?;
        Ok(firmware_dir().join("build/bridge.elf"))
    });
    match built {
        Ok(p) => Some(p.clone()),
        Err(e) if std::env::var("CI").is_ok_and(|v| v == "true") || !e.starts_with("the firmware tests need") => panic!("{e}"),
        Err(e) => {
            eprintln!("skipped: {e}");
            None
        }
    }
}

/// Two simavrs at a time. A harness throttled to the wall clock takes about
/// a quarter of a core (16 MHz of AVR), and its rig in this process less
/// than half of one, so two rigs leave room on a two-core machine; eighteen
/// beside the rest of the suite would not.
async fn simavr_slot() -> tokio::sync::SemaphorePermit<'static> {
    static SLOT: tokio::sync::Semaphore = tokio::sync::Semaphore::const_new(2);
    SLOT.acquire().await.expect("the semaphore is never closed")
}

/// The firmware in simavr with its link in a fresh directory.
fn spawn_firmware(tag: &str, elf: &Path, faults: &[FaultSpec]) -> FirmwareMock {
    let dir = scratch_dir(tag);
    let mut opts = FirmwareOptions::new(elf);
    opts.harness = Some(firmware_dir().join("build/harness"));
    opts.link = Some(dir.join("bridge"));
    opts.imu_link = Some(dir.join("imu"));
    for f in faults {
        f.apply(&mut opts.faults);
    }
    FirmwareMock::spawn(opts).expect("the firmware starts in simavr")
}

fn serial_config(fw: &FirmwareMock) -> Config {
    let mut cfg = Config::default_mock();
    let mut j = JointConfig::new("arm", DeviceSource::Serial(fw.link_path().to_path_buf()));
    j.imu = Some(fw.imu_path().to_path_buf());
    // Each regulator's 0–10 V monitor on the bridge's ADC through the board's 2:1 divider.
    for c in &mut j.regulators.channels {
        c.monitor_full_scale_v = Some(10.0);
    }
    cfg.joints = vec![j];
    cfg
}

/// The firmware, a server on it, and a client that has seen a pose.
async fn rig(tag: &str) -> Option<(FirmwareMock, bellows_e2e::TestServer, Client)> {
    let elf = firmware_elf()?;
    let fw = spawn_firmware(tag, &elf, &[]);
    let server = spawn_server(serial_config(&fw)).await;
    let mut c = client(&server.url()).await;
    first_pose(&mut c, "arm").await;
    Some((fw, server, c))
}

fn stats(fw: &mut FirmwareMock) -> FirmwareStats {
    fw.snapshot().firmware.expect("the firmware reports its stats")
}

async fn until_fw(fw: &mut FirmwareMock, secs: u64, f: impl Fn(&MockSnapshot) -> bool) -> MockSnapshot {
    bellows_e2e::until(secs, "the firmware's state", || Some(fw.snapshot()).filter(|s| f(s))).await
}

/// Polls GetJoint until `pred` holds, for at most `secs` (generous: the
/// firmware runs in simavr, which a loaded CI machine slows), and panics
/// naming `what` with the joint as it last was.
async fn joint_until(c: &Client, secs: u64, what: &str, pred: impl Fn(&bellows_client::JointInfo) -> bool) -> bellows_client::JointInfo {
    let deadline = Instant::now() + Duration::from_secs(secs);
    let mut last = None;
    loop {
        if let Ok(j) = c.clone().get_joint("arm").await {
            if pred(&j) {
                return j;
            }
            last = Some(j);
        }
        assert!(Instant::now() < deadline, "{what}: not within {secs} s; the joint: {last:?}");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

async fn counters(c: &Client, joint: &str) -> pb::JointCounters {
    let mut raw = c.joint_service();
    raw.get_joint(pb::GetJointRequest { joint: joint.into() })
        .await
        .expect("joint")
        .into_inner()
        .joint
        .expect("joint")
        .counters
        .expect("counters")
}

/// 5 s of poses (2 300 sets) at the default configuration on the real-timing bus (400
/// kHz, 300 ns rise): every set read whole, none lost, no CRC error, the
/// host's rate within 1 % of the chip's set rate, and at least a quarter of
/// the CPU idle. The harness times one register read at 48 bit times ± 1.
/// Times are simavr's.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn five_seconds_of_poses_arrive_whole_at_the_chip_set_rate() {
    let _simavr = simavr_slot().await;
    let Some((mut fw, server, mut c)) = rig("fw-stream").await else { return };
    // Past the connection's set-up, then 5 s by simavr's clock.
    tokio::time::sleep(Duration::from_millis(500)).await;
    let (c0, s0) = (counters(&c, "arm").await, stats(&mut fw));
    let (ldc, _) = c.get_device_config("arm").await.expect("config");
    let period = ldc.set_period.expect("the set period");
    let set_rate_hz = 1.0 / (period.seconds as f64 + f64::from(period.nanos) * 1e-9);
    until_fw(&mut fw, 30, |s| s.firmware.as_ref().is_some_and(|f| f.sim_time_s >= s0.sim_time_s + 5.0)).await;
    let (c1, s1) = (counters(&c, "arm").await, stats(&mut fw));
    let seconds = s1.sim_time_s - s0.sim_time_s;
    let samples = c1.samples - c0.samples;
    let rate = samples as f64 / seconds;
    assert_eq!(c1.crc_errors - c0.crc_errors, 0, "CRC errors");
    assert_eq!(c1.malformed_frames - c0.malformed_frames, 0, "malformed frames");
    assert_eq!(c1.samples_lost - c0.samples_lost, 0, "samples lost");
    assert_eq!(s1.mixed_sets - s0.mixed_sets, 0, "sets read across two conversions");
    assert!((rate / set_rate_hz - 1.0).abs() < 0.01, "host rate {rate:.2} Hz against the chip's {set_rate_hz:.2} Hz over {seconds:.2} s");
    assert_eq!(c1.bridge_overflows - c0.bridge_overflows, 0);
    // The poses are the model's: valid, from the firmware's samples.
    let p = c.get_pose("arm").await.expect("pose");
    assert!(p.quality.valid, "{p:?}");
    eprintln!(
        "firmware: {rate:.2} sets/s against {set_rate_hz:.2}; idle {} ‰, {} idle cycles a set; INTB to last byte {:.0} µs mean, {:.0} µs max; stack {} B",
        s1.idle_permille, s1.idle_cycles_per_set, s1.latency_mean_us, s1.latency_max_us, s1.stack_used_bytes
    );
    assert!(s1.stack_used_bytes > 0 && s1.stack_used_bytes < 1024, "{s1:?}");
    assert!(s1.idle_permille >= 250, "idle {} ‰ on the real-timing bus", s1.idle_permille);
    // 48 bit times of 2.5 µs (400 kHz) plus a 300 ns rise each: 134.4 µs, ± one bit.
    let bit_us = 2.5 + 0.3;
    assert!((s1.register_read_us / bit_us - 48.0).abs() <= 1.0, "a register read took {:.1} µs on the bus", s1.register_read_us);
    server.stop().await.expect("clean stop");
}

/// Identify reports the firmware's version, and a firmware speaking another
/// protocol version is refused with a message that says what to do.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn identify_reports_the_firmware_and_another_protocol_is_refused() {
    let _simavr = simavr_slot().await;
    let Some((fw, server, mut c)) = rig("fw-identify").await else { return };
    let j = c.get_joint("arm").await.expect("joint");
    assert_eq!(j.bridge_firmware, "0.2.0");
    assert_eq!(j.device_state, "connected");
    server.stop().await.expect("clean stop");
    drop(fw);
    // The same sources built to speak protocol 9.
    make(&["BUILD=build/proto9", "EXTRA_CFLAGS=-DPROTOCOL_VERSION=9", "build/proto9/bridge.elf"]).expect("builds");
    let fw = spawn_firmware("fw-proto9", &firmware_dir().join("build/proto9/bridge.elf"), &[]);
    let server = spawn_server(serial_config(&fw)).await;
    let mut c = client(&server.url()).await;
    let j = joint_until(&c, 30, "the bridge refused", |j| j.device_state == "failed").await;
    assert!(j.device_state_reason.contains("protocol version 9") && j.device_state_reason.contains("flash"), "{}", j.device_state_reason);
    assert!(c.get_pose("arm").await.is_err(), "no pose from a refused bridge");
    server.stop().await.expect("clean stop");
}

/// A control session holds a setpoint through the DAC: the firmware writes
/// the MCP4728, the simulated regulators follow, and the run log has the
/// pressures the controller commanded.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_control_session_holds_a_setpoint_through_the_dac() {
    let _simavr = simavr_slot().await;
    let Some((mut fw, server, c)) = rig("fw-control").await else { return };
    let mut s = c.open_control("arm", pb::FeedbackSource::Inductance, Some((0.0, 0.25)), "firmware").await.expect("opens");
    let run_id = s.opened.run_id;
    let deadline = Instant::now() + Duration::from_secs(20);
    let mut last_beat = Instant::now();
    let mut held = 0;
    let mut last = None;
    while held < 30 {
        assert!(Instant::now() < deadline, "did not converge: {last:?}");
        if last_beat.elapsed() > Duration::from_millis(100) {
            s.heartbeat().await.expect("heartbeat");
            last_beat = Instant::now();
        }
        let ev = tokio::time::timeout(Duration::from_secs(2), s.next()).await.expect("a tick").expect("ok").expect("open");
        if let pb::control_response::Event::Tick(t) = ev {
            held = if t.error_u_rad.hypot(t.error_v_rad).to_degrees() < 1.0 { held + 1 } else { 0 };
            last = Some(t);
        }
    }
    let t = last.expect("ticks");
    // What the DAC holds is what the controller commanded, to a 12-bit code.
    let snap = fw.snapshot();
    let reg = bellows_device::regulator::RegulatorConfig::default();
    for ch in 0..4 {
        let commanded = reg.channels[ch].counts(t.pressures_pa[ch]) >> 4;
        let held = snap.outputs[ch] >> 4;
        assert!(commanded.abs_diff(held) <= 40, "channel {ch}: DAC {held}, commanded {commanded} ({:?})", t.pressures_pa);
    }
    // The plant followed: its bellows pressures are near the commands.
    assert!(
        snap.pressures_pa.iter().zip(&t.pressures_pa).all(|(p, q)| (p - q).abs() < 0.03e6),
        "{:?} vs {:?}",
        snap.pressures_pa,
        t.pressures_pa
    );
    assert!(t.pressures_pa.iter().any(|p| *p > 0.05e6), "{t:?}");
    // The monitors read back what the regulators hold: the ADC's 10 bits are 0.6 kPa.
    assert_eq!(t.measured_pressure_pa.len(), 4, "{t:?}");
    let plant = fw.snapshot().pressures_pa;
    for ch in 0..4 {
        assert!(
            (t.measured_pressure_pa[ch] - plant[ch]).abs() < 5e3,
            "channel {ch}: measured {:?}, plant {plant:?}",
            t.measured_pressure_pa
        );
    }
    let mut raw = c.joint_service();
    let j = raw.get_joint(pb::GetJointRequest { joint: "arm".into() }).await.expect("joint").into_inner().joint.expect("joint");
    assert_eq!((j.commanded_pressure_pa.len(), j.measured_pressure_pa.len()), (4, 4), "{j:?}");
    s.finish().await.expect("finish");
    let mut runs = c.runs();
    eventually(10, || {
        let mut runs = runs.clone();
        async move {
            let r = runs.get_run(pb::GetRunRequest { run_id }).await.ok()?.into_inner();
            (r.run?.state() == pb::RunState::Completed).then_some(())
        }
    })
    .await;
    let mut read = runs.read_run(pb::ReadRunRequest { run_id, ..Default::default() }).await.expect("read").into_inner();
    let batch = read.message().await.expect("ok").expect("a batch");
    let commanded = batch.samples.iter().filter(|s| s.pressures_pa.len() == 4 && s.pressures_pa.iter().any(|p| *p > 0.05e6)).count();
    assert!(commanded > 50, "the run log shows the commanded pressures in {commanded} samples");
    server.stop().await.expect("clean stop");
}

/// SIGKILL bellowsd in a control session: the firmware's output watchdog
/// puts every output at its safe value within its configured time, by
/// simavr's clock from the last byte the host sent.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_output_watchdog_makes_the_joint_safe_when_bellowsd_is_killed() {
    let _simavr = simavr_slot().await;
    let Some(elf) = firmware_elf() else { return };
    let mut fw = spawn_firmware("fw-kill", &elf, &[]);
    let dir = scratch_dir("fw-kill-server");
    let config = dir.join("bellowsd.toml");
    std::fs::write(
        &config,
        format!(
            "[[joints]]\nname = \"arm\"\ndevice = {:?}\nimu = {:?}\n",
            fw.link_path().display().to_string(),
            fw.imu_path().display().to_string()
        ),
    )
    .expect("config");
    let (mut bellowsd, url) = bellows_e2e::spawn_bellowsd(&dir, &[std::ffi::OsStr::new("--config"), config.as_os_str()]).await;
    let mut c = client(&url).await;
    first_pose(&mut c, "arm").await;
    // P_base moved at run time: the watchdog's rest state moves with it.
    let mut cfg = c.controller_config("arm").await.expect("config");
    cfg.p_base_pa = 0.15e6;
    c.set_controller_config("arm", cfg).await.expect("a lower P_base");
    let s = c.open_control("arm", pb::FeedbackSource::Inductance, Some((0.0, 0.25)), "killed").await.expect("opens");
    // Wait for the joint to be pressurised through the DAC.
    until_fw(&mut fw, 10, |m| m.outputs.iter().all(|&o| o > 0x1000)).await;
    let _ = s.heartbeat().await;
    bellowsd.0.kill().expect("SIGKILL");
    let _ = bellowsd.0.wait();
    // The watchdog applies the rest state, P_base as set-config left it on all
    // four (docs/control.md), as 12-bit DAC codes.
    let rest = bellows_device::regulator::RegulatorConfig::default().counts([0.15e6; 4]).map(|c| c >> 4);
    let snap = until_fw(&mut fw, 5, |m| m.outputs.map(|o| o >> 4) == rest).await;
    let f = snap.firmware.expect("stats");
    let (at, _) = *f.dac_writes.iter().rev().find(|(_, codes)| *codes == rest).expect("the safe write");
    let silent_for = at - f.last_host_byte_s;
    // bellowsd configures the bridge's watchdog to 250 ms; the firmware
    // checks it every 1 ms tick, trips it as soon as a set's reads on the bus
    // end (2 ms at most at 400 kHz), and the DAC write takes under 0.3 ms.
    assert!((0.250..0.2555).contains(&silent_for), "outputs went safe {:.2} ms after the host's last byte", silent_for * 1e3);
    eprintln!("firmware watchdog: outputs safe {:.3} ms after the host fell silent (simavr time)", silent_for * 1e3);
    drop(s);
}

/// Closing the link (the USB-serial port going away and coming back): bellowsd reconnects.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bellowsd_reconnects_when_the_link_closes_and_reopens() {
    let _simavr = simavr_slot().await;
    let Some((fw, server, mut c)) = rig("fw-reconnect").await else { return };
    fw.control(Control::Disconnect(1.0));
    joint_until(&c, 20, "the link lost", |j| j.device_state == "reconnecting" || j.reconnects >= 1).await;
    let j = joint_until(&c, 30, "reconnected", |j| j.device_state == "connected" && j.reconnects >= 1).await;
    let before = j.samples;
    joint_until(&c, 20, "streaming again", |j| j.samples > before + 100).await;
    assert!(c.get_pose("arm").await.expect("pose").quality.valid);
    server.stop().await.expect("clean stop");
}

/// A stuck bus (SDA held low) is recovered with nine clocks on SCL, which
/// the harness counts on PC5, and reported; a silent one is reported as I²C
/// errors, and streaming resumes when the devices answer again.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stuck_or_silent_bus_is_recovered_and_reported() {
    let _simavr = simavr_slot().await;
    let Some((mut fw, server, mut c)) = rig("fw-bus").await else { return };
    let mut faults = bellows_device::mock::Faults::default();
    FaultSpec::I2cStuck.apply(&mut faults);
    fw.control(Control::SetFaults(faults));
    let snap = until_fw(&mut fw, 5, |m| m.firmware.as_ref().is_some_and(|f| f.recoveries_seen >= 1)).await;
    assert_eq!(snap.firmware.expect("stats").scl_falls, 9, "nine recovery clocks on SCL");
    let cs = eventually(5, || {
        let c = c.clone();
        async move { Some(counters(&c, "arm").await).filter(|k| k.bus_recoveries >= 1) }
    })
    .await;
    assert_eq!(cs.bus_recoveries, 1, "{cs:?}");
    let before = c.get_joint("arm").await.expect("joint").samples;
    tokio::time::sleep(Duration::from_millis(300)).await;
    assert!(c.get_joint("arm").await.expect("joint").samples > before + 50, "streaming goes on after the recovery");
    // Silent: the bridge's reads fail and say so; nothing hangs.
    let mut faults = bellows_device::mock::Faults::default();
    FaultSpec::I2cSilent.apply(&mut faults);
    fw.control(Control::SetFaults(faults));
    eventually(5, || {
        let c = c.clone();
        async move { Some(counters(&c, "arm").await).filter(|k| k.i2c_errors >= 3) }
    })
    .await;
    fw.control(Control::SetFaults(Default::default()));
    let resumed = eventually(10, || {
        let mut c = c.clone();
        async move {
            let a = c.get_joint("arm").await.ok()?.samples;
            tokio::time::sleep(Duration::from_millis(200)).await;
            let b = c.get_joint("arm").await.ok()?.samples;
            (b > a + 50).then_some(b)
        }
    })
    .await;
    assert!(resumed > 0);
    server.stop().await.expect("clean stop");
}

/// One row of docs/bridge-protocol.md's "Every message on the wire".
struct WireRow {
    host: bool,
    message: String,
    payload: Vec<u8>,
    frame: Vec<u8>,
}

fn hex(s: &str) -> Vec<u8> {
    s.split_whitespace().map(|b| u8::from_str_radix(b, 16).expect("hex byte")).collect()
}

fn wire_rows() -> Vec<WireRow> {
    let doc = std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("../docs/bridge-protocol.md")).expect("the protocol doc");
    doc.lines()
        .filter(|l| l.starts_with("| host |") || l.starts_with("| bridge |"))
        .map(|l| {
            let cells: Vec<&str> = l.split('|').map(str::trim).collect();
            let code = |c: &str| c.trim_matches('`').to_string();
            WireRow { host: cells[1] == "host", message: cells[2].to_string(), payload: hex(&code(cells[4])), frame: hex(&code(cells[5])) }
        })
        .collect()
}

/// Reads frames from `port` until one arrives (2 s).
fn next_frame(port: &mut dyn serialport::SerialPort, pending: &mut Vec<u8>) -> Vec<u8> {
    let deadline = Instant::now() + Duration::from_secs(2);
    loop {
        if let Some(end) = pending.iter().position(|&b| b == 0) {
            let frame: Vec<u8> = pending.drain(..=end).collect();
            if frame.len() > 1 {
                return frame;
            }
            continue;
        }
        assert!(Instant::now() < deadline, "no frame from the firmware");
        let mut buf = [0u8; 256];
        match port.read(&mut buf) {
            Ok(n) => pending.extend_from_slice(&buf[..n]),
            Err(e) if e.kind() == std::io::ErrorKind::TimedOut => {}
            Err(e) => panic!("reading the pty: {e}"),
        }
    }
}

/// The decoded type, seq and payload of one frame.
fn decode(frame: &[u8]) -> bellows_device::protocol::RawFrame {
    let mut d = bellows_device::protocol::FrameDecoder::new();
    let mut got = None;
    d.push(frame, |r| got = Some(r.expect("a valid frame")));
    got.expect("one frame")
}

/// Reads frames until one of type `kind` arrives (`secs` of wall time:
/// generous, simavr on a loaded machine runs slower than the wall clock);
/// the frames before it are dropped.
fn frame_of_type(port: &mut dyn serialport::SerialPort, pending: &mut Vec<u8>, kind: u8, secs: u64) -> bellows_device::protocol::RawFrame {
    let deadline = Instant::now() + Duration::from_secs(secs);
    loop {
        if let Some(end) = pending.iter().position(|&b| b == 0) {
            let frame: Vec<u8> = pending.drain(..=end).collect();
            if frame.len() > 1 {
                let raw = decode(&frame);
                if raw.msg_type == kind {
                    return raw;
                }
            }
            continue;
        }
        assert!(Instant::now() < deadline, "no frame of type {kind:#04x} from the firmware within {secs} s");
        let mut buf = [0u8; 256];
        match port.read(&mut buf) {
            Ok(n) => pending.extend_from_slice(&buf[..n]),
            Err(e) if e.kind() == std::io::ErrorKind::TimedOut => {}
            Err(e) => panic!("reading the pty: {e}"),
        }
    }
}

/// Opens the firmware's port as a host would, and waits for its Boot frame:
/// on the board model the open resets the MCU and the bootloader's time
/// passes first. Returns the port, the bytes read past the Boot frame, and
/// the Boot frame's message.
fn open_booted(fw: &FirmwareMock) -> (Box<dyn serialport::SerialPort>, Vec<u8>, bellows_device::protocol::BridgeMessage) {
    use bellows_device::protocol::message::kind;
    let mut port = serialport::new(fw.link_path().to_string_lossy(), 1_000_000).timeout(Duration::from_millis(50)).open().expect("opens");
    let mut pending = Vec::new();
    let raw = frame_of_type(port.as_mut(), &mut pending, kind::BOOT, 30);
    let boot = bellows_device::protocol::BridgeMessage::parse(&raw).expect("a Boot frame parses");
    (port, pending, boot)
}

/// The byte examples of docs/bridge-protocol.md, replayed to the firmware:
/// every host frame is sent as the page prints it, and every reply the page
/// shows comes back byte for byte (re-framed with the firmware's own seq).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
#[allow(clippy::too_many_lines, reason = "one end-to-end story, read top to bottom")]
async fn the_protocol_pages_byte_examples_replay_to_the_firmware() {
    let _simavr = simavr_slot().await;
    use bellows_device::protocol::{BridgeMessage, encode_bridge};
    let Some(elf) = firmware_elf() else { return };
    let mut fw = spawn_firmware("fw-bytes", &elf, &[]);
    let rows = wire_rows();
    assert!(rows.iter().filter(|r| r.host).count() >= 10, "the page's host rows");
    let expected = |name: &str| rows.iter().find(|r| !r.host && r.message.starts_with(name)).expect("a bridge row");
    assert!(rows.iter().any(|r| !r.host && r.message.starts_with("Boot")), "the page shows a Boot frame");
    let (mut port, mut pending, _) = open_booted(&fw);
    // The power-up watchdog (250 ms of silence after the boot) fires first:
    // say nothing until it has, so that its Error does not interleave.
    let booted_s = stats(&mut fw).sim_time_s;
    until_fw(&mut fw, 10, |m| m.firmware.as_ref().is_some_and(|f| f.sim_time_s > booted_s + 0.4)).await;
    std::thread::sleep(Duration::from_millis(50));
    let mut scratch = [0u8; 4096];
    while port.read(&mut scratch).is_ok_and(|n| n > 0) {}
    let mut checked = 0;
    for row in rows.iter().filter(|r| r.host) {
        port.write_all(&row.frame).expect("writes");
        let reply = loop {
            let f = next_frame(port.as_mut(), &mut pending);
            let raw = decode(&f);
            if raw.msg_type != bellows_device::protocol::message::kind::STATUS || row.message.starts_with("GetStatus") {
                break (f, raw);
            }
        };
        let (bytes, raw) = reply;
        let want = if row.message.starts_with("Identify") {
            Some(expected("IdentifyReply"))
        } else if row.message.starts_with("ReadRegister { addr: 127 }") {
            Some(expected("RegisterValue"))
        } else if row.message.starts_with("WriteRegister") {
            Some(expected("Ack"))
        } else {
            None
        };
        let msg = BridgeMessage::parse(&raw).expect("the reply parses");
        if let Some(w) = want {
            assert_eq!(raw.payload, w.payload, "{}: payload", row.message);
            // The page's frame was printed with another seq: frame it with the firmware's.
            let mut framed = Vec::new();
            encode_bridge(&msg, raw.seq, &mut framed);
            assert_eq!(bytes, framed, "{}: frame", row.message);
            checked += 1;
        }
        match (&row.message[..], &msg) {
            (m, BridgeMessage::Ack { for_seq, .. })
                if m.starts_with("StartStream") || m.starts_with("StopStream") || m.starts_with("Heartbeat") =>
            {
                assert_eq!(*for_seq, decode(&row.frame).seq)
            }
            (m, BridgeMessage::Status(st)) if m.starts_with("GetStatus") => {
                assert!(st.scope.is_some(), "the firmware's status carries the scope fields: {st:?}");
            }
            (m, BridgeMessage::DacState { bytes }) if m.starts_with("ReadDac") => {
                let d = bellows_device::dac::DacReadback::parse(bytes);
                assert!(d.input.iter().all(|c| c.vref_internal && c.gain2 && c.pd == 0), "the firmware set the DAC up: {d:?}");
            }
            (m, BridgeMessage::BusScan { present, dac_address }) if m.starts_with("ScanBus") => {
                assert_eq!((*present, *dac_address), (0b101, 0x60), "the LDC1614 at 0x2A and the DAC answer");
            }
            (m, BridgeMessage::Ack { for_type, .. })
                if m.starts_with("SetOutputs") || m.starts_with("ConfigureWatchdog") || m.starts_with("SelectChip") =>
            {
                assert_eq!(*for_type, decode(&row.frame).msg_type)
            }
            (_, BridgeMessage::Ack { .. } | BridgeMessage::IdentifyReply { .. } | BridgeMessage::RegisterValue { .. }) => {}
            (m, other) => panic!("{m}: unexpected reply {other:?}"),
        }
        // Stop the stream again at once, so samples do not crowd the replies.
        if row.message.starts_with("StartStream") {
            let mut stop = Vec::new();
            bellows_device::protocol::encode_host(&bellows_device::protocol::HostMessage::StopStream, 200, &mut stop);
            port.write_all(&stop).expect("writes");
            std::thread::sleep(Duration::from_millis(20));
            while port.read(&mut scratch).is_ok_and(|n| n > 0) {}
            pending.clear();
        }
    }
    assert_eq!(checked, 3, "IdentifyReply, RegisterValue and Ack checked byte for byte");
    // The page's Error row: a register the chip does not have (0x1D), asked with seq 3.
    let mut frame = Vec::new();
    bellows_device::protocol::encode_host(&bellows_device::protocol::HostMessage::ReadRegister { addr: 0x1D }, 3, &mut frame);
    port.write_all(&frame).expect("writes");
    let got = next_frame(port.as_mut(), &mut pending);
    let raw = decode(&got);
    assert_eq!(raw.payload, expected("Error").payload, "Error I2C for 0x1D");
}

/// The firmware built with its test hooks (`BRIDGE_TEST_HOOKS`): 0x7F stalls
/// the main loop, 0x7E stalls it inside an I²C transfer to the DAC.
fn hooks_elf() -> Option<PathBuf> {
    firmware_elf()?;
    make(&["BUILD=build/hooks", "EXTRA_CFLAGS=-DBRIDGE_TEST_HOOKS", "build/hooks/bridge.elf"]).expect("builds");
    Some(firmware_dir().join("build/hooks/bridge.elf"))
}

/// The firmware on `board`, with its test hooks.
fn spawn_hooked(tag: &str, board: Board) -> Option<FirmwareMock> {
    let elf = hooks_elf()?;
    let dir = scratch_dir(tag);
    let mut opts = FirmwareOptions::new(elf);
    opts.harness = Some(firmware_dir().join("build/harness"));
    opts.link = Some(dir.join("bridge"));
    opts.imu_link = Some(dir.join("imu"));
    opts.board = board;
    Some(FirmwareMock::spawn(opts).expect("the firmware starts in simavr"))
}

/// A main loop that stalls, here in the middle of an I²C transfer to the
/// DAC, is interrupted by the AVR watchdog (120 ms), which abandons the
/// transfer, frees the bus and puts every output at rest before the reset
/// that follows; on an old-bootloader Nano, whose boot loop after a watchdog
/// reset never reaches the firmware, the outputs stay at rest and never go
/// back to the last command, until a power cycle brings the firmware back.
/// The stall comes from a test-only command (`BRIDGE_TEST_HOOKS`). Times are
/// simavr's.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stall_inside_an_i2c_transfer_leaves_the_outputs_at_rest_even_through_an_old_bootloaders_boot_loop() {
    let _simavr = simavr_slot().await;
    use bellows_device::protocol::message::{kind, reset_cause};
    use bellows_device::protocol::{BridgeMessage, HostMessage, encode_frame, encode_host};
    let Some(mut fw) = spawn_hooked("fw-wdt", Board::NanoOld) else { return };
    let (mut port, mut pending, _) = open_booted(&fw);
    // Rest: the counts the host configures as the watchdog's safe state.
    let rest = [13_000u16; 4];
    let mut frame = Vec::new();
    encode_host(&HostMessage::ConfigureWatchdog { timeout_ms: 1000, safe_counts: rest }, 1, &mut frame);
    encode_host(&HostMessage::SetOutputs { counts: [40_000; 4] }, 2, &mut frame);
    port.write_all(&frame).expect("writes");
    until_fw(&mut fw, 10, |m| m.outputs.iter().all(|&o| o >> 4 == 40_000 >> 4)).await;
    let mut stall = Vec::new();
    encode_frame(0x7E, 3, &[], &mut stall);
    port.write_all(&stall).expect("writes");
    // The rest write, then the watchdog's reset, then the boot loop.
    let snap = until_fw(&mut fw, 10, |m| m.firmware.as_ref().is_some_and(|f| f.board.boot_loops >= 3)).await;
    let f = snap.firmware.expect("stats");
    let stalled_at = f.last_host_byte_s;
    let after: Vec<_> = f.dac_writes.iter().filter(|(t, _)| *t > stalled_at).collect();
    assert!(!after.is_empty(), "no DAC write after the stall: {:?}", f.dac_writes);
    let (at, codes) = *after[0];
    assert_eq!(codes, rest.map(|c| c >> 4), "the first write after the stall is the rest state");
    assert!(at - stalled_at < 0.250, "outputs at rest {:.1} ms after the stall", (at - stalled_at) * 1e3);
    assert!(after.iter().all(|(_, c)| *c != [40_000 >> 4; 4]), "the last command came back: {after:?}");
    assert_eq!(snap.outputs.map(|o| o >> 4), rest.map(|c| c >> 4), "the DAC holds the rest state through the boot loop");
    let wdt = f.board.resets.iter().find(|r| r.cause == "watchdog").expect("a watchdog reset");
    assert!(wdt.sim_time_s > at, "the reset came after the rest write");
    eprintln!(
        "AVR watchdog: outputs at rest {:.1} ms after a stall inside a TWI transfer, reset at {:.1} ms; {} boot loops (simavr time)",
        (at - stalled_at) * 1e3,
        (wdt.sim_time_s - stalled_at) * 1e3,
        f.board.boot_loops
    );
    // Only a power cycle ends the loop; the firmware then starts from power-on.
    fw.control(Control::PowerCycle);
    let raw = frame_of_type(port.as_mut(), &mut pending, kind::BOOT, 30);
    match BridgeMessage::parse(&raw).expect("parses") {
        BridgeMessage::Boot { reset_cause: c, boot_count, .. } => {
            // ATmegaBOOT leaves MCUSR: PORF says power-on, and RAM is new.
            assert_eq!((c, boot_count), (reset_cause::POWER_ON, 1));
        }
        other => panic!("{other:?}"),
    }
    let snap = until_fw(&mut fw, 10, |m| m.outputs == [0; 4]).await;
    assert_eq!(snap.outputs, [0; 4], "vented after power-up");
}

/// On an Uno (Optiboot 4.4) the firmware's own watchdog reset is known by
/// the marker it leaves: the Boot frame after it says `watchdog_firmware`,
/// where the bootloader has cleared MCUSR.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn after_its_own_watchdog_reset_the_firmware_says_so_on_any_bootloader() {
    let _simavr = simavr_slot().await;
    use bellows_device::protocol::message::{kind, reset_cause};
    use bellows_device::protocol::{BridgeMessage, encode_frame};
    let Some(fw) = spawn_hooked("fw-wdt-uno", Board::Uno) else { return };
    let (mut port, mut pending, first) = open_booted(&fw);
    let BridgeMessage::Boot { reset_cause: c0, boot_count: n0, .. } = first else { panic!("{first:?}") };
    // Optiboot 4.4 cleared MCUSR after the DTR reset and handed nothing over.
    assert_eq!(c0, reset_cause::UNKNOWN);
    let mut stall = Vec::new();
    encode_frame(0x7F, 1, &[], &mut stall);
    port.write_all(&stall).expect("writes");
    let raw = frame_of_type(port.as_mut(), &mut pending, kind::BOOT, 30);
    match BridgeMessage::parse(&raw).expect("parses") {
        BridgeMessage::Boot { reset_cause: c, boot_count, .. } => {
            assert_eq!(c, reset_cause::WATCHDOG_FIRMWARE);
            assert_eq!(boot_count, n0 + 1, "the count survives a reset that is not power-on");
        }
        other => panic!("{other:?}"),
    }
}

/// `make flash` flashes the hex with avrdude over the board's bootloader;
/// `make -n` shows the command without a board.
#[test]
fn make_flash_prints_the_avrdude_command() {
    let out = std::process::Command::new("make").arg("-n").arg("-C").arg(firmware_dir()).args(["flash", "PORT=/dev/null"]).output();
    let Ok(out) = out else {
        assert!(std::env::var("CI").map_or(true, |v| v != "true"), "CI=true: make is missing");
        eprintln!("skipped: make is missing");
        return;
    };
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{text}{}", String::from_utf8_lossy(&out.stderr));
    assert!(text.contains("avrdude -p atmega328p -c arduino -P /dev/null -b 115200 -D -U flash:w:build/bridge.hex:i"), "{text}");
    assert!(text.contains("must be Optiboot"), "make flash names the bootloader it needs: {text}");
    // Without a port it says what to give.
    let out = std::process::Command::new("make").arg("-C").arg(firmware_dir()).args(["flash", "PORT="]).output().expect("make runs");
    assert!(!out.status.success() && String::from_utf8_lossy(&out.stderr).contains("PORT="), "{}", String::from_utf8_lossy(&out.stderr));
}

/// The firmware's folder compiles as an Arduino sketch with Debian's
/// arduino-builder and arduino-core-avr, for the Uno, as the IDE would.
#[test]
fn the_sources_compile_as_an_arduino_sketch() {
    let has = std::process::Command::new("arduino-builder").arg("-version").output().is_ok_and(|o| o.status.success());
    if !has || !Path::new("/usr/share/arduino/hardware/arduino/avr/boards.txt").exists() {
        assert!(
            std::env::var("CI").map_or(true, |v| v != "true"),
            "CI=true: the sketch check needs Debian's arduino-builder and arduino-core-avr"
        );
        eprintln!("skipped: the sketch check needs Debian's arduino-builder and arduino-core-avr");
        return;
    }
    let out = std::process::Command::new("make").arg("-C").arg(firmware_dir()).arg("sketch").output().expect("make runs");
    let text = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success(), "{text}");
    assert!(text.contains("Sketch uses") && text.contains("of program storage space"), "{text}");
    // The sketch's own sources compile without a warning (the core's are Arduino's).
    let ours: Vec<&str> = text.lines().filter(|l| l.contains("warning") && l.contains("/bridge/")).collect();
    assert!(ours.is_empty(), "{ours:#?}");
}

/// `bellows-mock --firmware`: the binary a user runs. It starts the ELF in
/// simavr, answers `status` with the firmware's figures, refuses at run time
/// and at start the faults the firmware decides for itself, and takes those
/// of the bus.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bellows_mock_runs_the_firmware_and_refuses_what_it_decides_itself() {
    let _simavr = simavr_slot().await;
    use std::io::{BufRead, BufReader, Write};
    let Some(elf) = firmware_elf() else { return };
    let mock_bin = bellows_e2e::workspace_bin("bellows-mock").expect("bellows-mock is built beside the tests");
    let dir = scratch_dir("fw-bin");
    let refused = std::process::Command::new(&mock_bin).arg("--firmware").arg(&elf).args(["--fault", "stall"]).output().expect("runs");
    assert!(!refused.status.success(), "a stalled firmware is not the firmware's to fake");
    assert!(String::from_utf8_lossy(&refused.stderr).contains("refused with --firmware"), "{}", String::from_utf8_lossy(&refused.stderr));
    let control = dir.join("ctl");
    let _mock = bellows_e2e::Killed(
        std::process::Command::new(&mock_bin)
            .arg("--firmware")
            .arg(&elf)
            .arg("--link")
            .arg(dir.join("bridge"))
            .arg("--control")
            .arg(&control)
            .stdout(std::process::Stdio::null())
            .spawn()
            .expect("bellows-mock starts"),
    );
    let ask = |line: &str| -> String {
        let mut s = std::os::unix::net::UnixStream::connect(&control).expect("the control socket");
        writeln!(s, "{line}").expect("writes");
        let mut reply = String::new();
        BufReader::new(s).read_line(&mut reply).expect("a reply");
        reply
    };
    bellows_e2e::until(20, "the control socket", || control.exists().then_some(())).await;
    let status: serde_json::Value = serde_json::from_str(&ask("status")).expect("status is JSON");
    assert!(status["firmware"]["harness_running"].as_bool() == Some(true), "{status}");
    assert!(ask("fault slow-read=500").contains("refused with --firmware"));
    assert_eq!(ask("fault i2c-stuck").trim(), "ok");
    assert!(dir.join("bridge").exists(), "the link to the firmware's pty");
}

/// The board: bellowsd's first open of an Uno resets it through DTR, and
/// bellowsd says nothing while Optiboot runs, then streams within 3 s of its
/// start; it clears HUPCL, so that a reconnection is one open and no reset,
/// and streams again within 1 s. Times are simavr's.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn on_an_uno_bellowsd_waits_out_the_bootloader_and_a_reconnection_resets_nothing() {
    let _simavr = simavr_slot().await;
    let Some(elf) = firmware_elf() else { return };
    let mut fw = spawn_firmware("fw-uno", &elf, &[]);
    let started_s = stats(&mut fw).sim_time_s;
    let server = spawn_server(serial_config(&fw)).await;
    let mut c = client(&server.url()).await;
    first_pose(&mut c, "arm").await;
    let f = stats(&mut fw);
    let streaming_after = f.sim_time_s - started_s;
    assert!(streaming_after < 3.0, "streaming {streaming_after:.2} s after bellowsd started");
    assert_eq!(f.board.opens, 1, "{:?}", f.board);
    assert_eq!(f.board.resets.iter().map(|r| r.cause).collect::<Vec<_>>(), ["external"], "{:?}", f.board);
    assert_eq!(f.board.bootloader_rx_bytes, 0, "bellowsd talked to the bootloader");
    let j = c.get_joint("arm").await.expect("joint");
    assert_eq!((j.bridge.boots, j.bridge.reset_cause.as_str()), (1, "unknown"), "{:?}", j.bridge);
    // A reconnection: the same device, HUPCL cleared at the first open.
    let samples = counters(&c, "arm").await.samples;
    let mut raw = c.joint_service();
    raw.reconnect_device(pb::ReconnectDeviceRequest { joint: "arm".into() }).await.expect("reconnect");
    let snap = until_fw(&mut fw, 20, |m| m.firmware.as_ref().is_some_and(|f| f.board.opens >= 2)).await;
    let reopened_s = snap.firmware.expect("stats").board.last_open_s;
    joint_until(&c, 20, "samples after the reconnection", |j| j.samples > samples + 10).await;
    let f = stats(&mut fw);
    let back_after = f.sim_time_s - reopened_s;
    assert!(back_after < 1.0, "streaming {back_after:.2} s after the reopen");
    assert_eq!(f.board.opens, 2);
    assert_eq!(f.board.resets.len(), 1, "the reconnection reset the board: {:?}", f.board.resets);
    assert_eq!(f.board.bootloader_rx_bytes, 0);
    eprintln!("uno: streaming {streaming_after:.2} s after start through Optiboot; {back_after:.2} s after a reopen (simavr time)");
    server.stop().await.expect("clean stop");
}

/// A brown-out reset of the bridge in a control session: the firmware's
/// first act vents every output (within the 65 ms reset delay and its
/// init), bellowsd notices the Boot frame, sets the bridge up again on the
/// same port and streams within 2 s, and the run log has the event.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_bridge_that_reboots_in_a_control_session_is_vented_and_set_up_again() {
    let _simavr = simavr_slot().await;
    let Some(elf) = firmware_elf() else { return };
    let mut fw = spawn_firmware("fw-reboot", &elf, &[]);
    let mut cfg = serial_config(&fw);
    // The set-up after the reboot takes a few hundred ms: a fault hold that
    // outlasts it keeps the session, and its run, going through the gap.
    cfg.joints[0].control.fault_hold = Duration::from_secs(2);
    let server = spawn_server(cfg).await;
    let mut c = client(&server.url()).await;
    first_pose(&mut c, "arm").await;
    let s = c.open_control("arm", pb::FeedbackSource::Inductance, Some((0.0, 0.2)), "reboot").await.expect("opens");
    let run_id = s.opened.run_id;
    until_fw(&mut fw, 10, |m| m.outputs.iter().any(|&o| o > 0x1000)).await;
    let _ = s.heartbeat().await;
    let samples = counters(&c, "arm").await.samples;
    fw.control(Control::ResetBridge);
    let first_write = |m: &MockSnapshot| {
        let r = m.firmware.as_ref()?.board.resets.iter().find(|r| r.cause == "brown_out")?;
        Some((r.sim_time_s, r.first_dac_write?))
    };
    let snap = until_fw(&mut fw, 10, |m| first_write(m).is_some()).await;
    let (reset_s, (vented_s, codes)) = first_write(&snap).expect("a reset and a write after it");
    assert_eq!(codes, [0; 4], "the first write after the reset vents every output");
    assert!(vented_s - reset_s < 0.075, "vented {:.1} ms after the reset", (vented_s - reset_s) * 1e3);
    let j = joint_until(&c, 20, "streaming after the reboot", |j| j.bridge_reboots == 1 && j.samples > samples + 50).await;
    let back_s = stats(&mut fw).sim_time_s - reset_s;
    assert!(back_s < 2.0, "streaming {back_s:.2} s after the reset");
    assert_eq!(j.reconnects, 0, "set up again on the same port: {j:?}");
    assert_eq!(j.bridge.reset_cause, "unknown", "Optiboot 4.4 clears MCUSR: {:?}", j.bridge);
    drop(s);
    let runs = c.runs();
    let got = bellows_e2e::eventually(10, || {
        let mut runs = runs.clone();
        async move {
            let r = runs.get_run(pb::GetRunRequest { run_id }).await.ok()?.into_inner();
            r.events.iter().any(|e| e.kind == "bridge_rebooted").then_some(r)
        }
    })
    .await;
    assert!(got.events.iter().any(|e| e.kind == "reconnect"), "the gap is in the run log: {:?}", got.events);
    eprintln!(
        "reboot: vented {:.1} ms after the reset, streaming {back_s:.2} s after it (simavr time); {:?}",
        (vented_s - reset_s) * 1e3,
        j.bridge
    );
    server.stop().await.expect("clean stop");
}

/// A used MCP4728, whose EEPROM a previous program left at codes 2000 on
/// the internal reference at gain 2, powers up pressurising the joint: the
/// firmware vents it within its init after the reset delay, sets the
/// reference, gain and power-down bits itself, and a held pressure then
/// reaches the plant within 1 % of full scale. Times are simavr's.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_used_dac_eeprom_is_vented_at_boot_and_set_up_not_trusted() {
    let _simavr = simavr_slot().await;
    let Some(elf) = firmware_elf() else { return };
    let dir = scratch_dir("fw-dac-eeprom");
    let mut opts = FirmwareOptions::new(&elf);
    opts.harness = Some(firmware_dir().join("build/harness"));
    opts.link = Some(dir.join("bridge"));
    opts.imu_link = Some(dir.join("imu"));
    opts.dac_eeprom = "codes=2000:2000:2000:2000,vref=internal,gain=2".parse().expect("parses");
    let mut fw = FirmwareMock::spawn(opts).expect("starts");
    let snap = until_fw(&mut fw, 10, |m| m.firmware.as_ref().is_some_and(|f| !f.dac_writes.is_empty())).await;
    let f = snap.firmware.expect("stats");
    let (vented_s, codes) = f.dac_writes[0];
    assert_eq!(codes, [0; 4], "the first write vents");
    assert!(vented_s < 0.065 + 0.010, "vented {:.1} ms after power-up", vented_s * 1e3);
    let dac = snap.dac.expect("the DAC model");
    assert!(dac.input.iter().all(|c| c.vref_internal && c.gain2 && c.pd == 0), "{dac:?}");
    assert!(dac.eeprom.iter().all(|c| c.code == 2000), "the EEPROM is the user's until --persist-safe: {dac:?}");
    let server = spawn_server(serial_config(&fw)).await;
    let mut c = client(&server.url()).await;
    first_pose(&mut c, "arm").await;
    let command = [0.25e6, 0.15e6, 0.3e6, 0.2e6];
    c.set_pressures("arm", command).await.expect("set");
    let full = bellows_device::mock::BridgeHardware::default().dac_full_scale_pa;
    let snap = until_fw(&mut fw, 20, |m| m.pressures_pa.iter().zip(&command).all(|(p, q)| (p - q).abs() < 0.01 * full)).await;
    eprintln!("used DAC EEPROM: vented {:.1} ms after power-up; plant {:?} Pa for {command:?}", vented_s * 1e3, snap.pressures_pa);
    server.stop().await.expect("clean stop");
}

/// The firmware on the board model with `opts` adjusted, a server on it, and a client.
async fn rig_with(tag: &str, adjust: impl FnOnce(&mut FirmwareOptions)) -> Option<(FirmwareMock, bellows_e2e::TestServer, Client)> {
    let elf = firmware_elf()?;
    let dir = scratch_dir(tag);
    let mut opts = FirmwareOptions::new(&elf);
    opts.harness = Some(firmware_dir().join("build/harness"));
    opts.link = Some(dir.join("bridge"));
    opts.imu_link = Some(dir.join("imu"));
    adjust(&mut opts);
    let fw = FirmwareMock::spawn(opts).expect("the firmware starts in simavr");
    let server = spawn_server(serial_config(&fw)).await;
    let c = client(&server.url()).await;
    Some((fw, server, c))
}

async fn selftest(c: &Client, air_on_ok: bool) -> pb::SelfTestResponse {
    c.joint_service().self_test(pb::SelfTestRequest { joint: "arm".into(), air_on_ok }).await.expect("self-test runs").into_inner()
}

fn check<'a>(r: &'a pb::SelfTestResponse, name: &str) -> &'a pb::SelfTestCheck {
    r.checks.iter().find(|c| c.name == name).unwrap_or_else(|| panic!("no check {name}: {r:?}"))
}

/// `bellows device selftest` on the board model: every check passes (with
/// the air on), and the CLI prints the JSON the issue names and exits 0;
/// then each fault a bench meets fails the check that should catch it, in
/// words that say what to do, and the server goes on.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn selftest_passes_on_the_board_and_each_fault_fails_its_own_check() {
    let _simavr = simavr_slot().await;
    let Some((fw, server, mut c)) = rig_with("fw-selftest", |_| {}).await else { return };
    first_pose(&mut c, "arm").await;
    let r = selftest(&c, true).await;
    let names: Vec<&str> = r.checks.iter().map(|c| c.name.as_str()).collect();
    assert_eq!(
        names,
        ["bus_scan", "ldc_identity", "ldc_registers", "data_ready", "channels", "dac_state", "dac_loopback", "twi_speed", "intb"]
    );
    assert!(r.ok && r.checks.iter().all(|c| c.ok && !c.skipped), "{r:#?}");
    // Without --air-on-ok the loopback is skipped with its reason, and the test still passes.
    let bin = bellows_e2e::workspace_bin("bellows").expect("the bellows CLI is built");
    let out = std::process::Command::new(&bin)
        .args(["--server", &server.url(), "device", "selftest", "--joint", "arm", "--json"])
        .stdin(std::process::Stdio::null())
        .output()
        .expect("runs");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("JSON");
    assert_eq!(v["ok"], true, "{v}");
    let loopback = v["checks"].as_array().expect("checks").iter().find(|c| c["name"] == "dac_loopback").expect("dac_loopback");
    assert!(
        loopback["ok"] == true && loopback["skipped"] == true && loopback["detail"].as_str().is_some_and(|d| d.contains("--air-on-ok")),
        "{loopback}"
    );
    // Crossed DAC wires: the loopback names the two channels.
    let mut faults = bellows_device::mock::Faults::default();
    FaultSpec::DacSwap(0, 2).apply(&mut faults);
    fw.control(Control::SetFaults(faults));
    let r = selftest(&c, true).await;
    let lb = check(&r, "dac_loopback");
    assert!(!r.ok && !lb.ok && lb.detail.contains("A and C"), "{lb:?}");
    assert!(check(&r, "bus_scan").ok && check(&r, "dac_state").ok, "{r:#?}");
    // The air off: nothing rises.
    fw.control(Control::SetFaults(Default::default()));
    fw.control(Control::SetFaults(bellows_device::mock::Faults { air_off: true, ..Default::default() }));
    let lb = selftest(&c, true).await.checks.into_iter().find(|c| c.name == "dac_loopback").expect("loopback");
    assert!(!lb.ok && lb.detail.contains("air supply is off"), "{lb:?}");
    // No clock on CLKIN: data_ready names it.
    let mut faults = bellows_device::mock::Faults::default();
    FaultSpec::NoClkin.apply(&mut faults);
    fw.control(Control::SetFaults(faults));
    tokio::time::sleep(Duration::from_millis(300)).await;
    let r = selftest(&c, false).await;
    let dr = check(&r, "data_ready");
    assert!(!dr.ok && dr.detail.contains("CLKIN") && dr.detail.contains("oscillator"), "{dr:?}");
    assert!(check(&r, "bus_scan").ok && check(&r, "ldc_identity").ok, "{r:#?}");
    // A silent bus: the scan says nothing answers.
    let mut faults = bellows_device::mock::Faults::default();
    FaultSpec::I2cSilent.apply(&mut faults);
    fw.control(Control::SetFaults(faults));
    // The link finds no chip, and keeps the port open for the bring-up tools.
    joint_until(&c, 30, "the link failed on the silent bus", |j| j.device_state == "failed").await;
    let r = selftest(&c, false).await;
    let bs = check(&r, "bus_scan");
    assert!(!bs.ok && bs.detail.contains("no device answers"), "{bs:?}");
    // The devices answer again: a reconnect brings the joint back.
    fw.control(Control::SetFaults(Default::default()));
    c.reconnect_device("arm").await.expect("reconnect");
    joint_until(&c, 30, "streaming again", |j| j.device_state == "connected").await;
    server.stop().await.expect("clean stop");
}

/// The LDC1614 strapped to 0x2B on a board configured for 0x2A: the scan
/// says where it is and what to set. A used DAC EEPROM fails dac_state until
/// `--persist-safe` writes the vented state, after which it passes.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn selftest_finds_the_chip_at_the_other_address_and_a_used_dac_eeprom() {
    let _simavr = simavr_slot().await;
    let Some((fw, server, c)) = rig_with("fw-selftest-addr", |o| o.hardware.i2c_address = 0x2B).await else { return };
    joint_until(&c, 30, "the link failed: no chip at 0x2a", |j| j.device_state == "failed").await;
    let r = selftest(&c, false).await;
    let bs = check(&r, "bus_scan");
    assert!(!bs.ok && bs.detail.contains("0x2b, not at the configured 0x2a") && bs.detail.contains("i2c_address = 0x2b"), "{bs:?}");
    server.stop().await.expect("clean stop");
    drop(fw);
    let used = "codes=2000:2000:2000:2000,vref=internal,gain=2".parse().expect("parses");
    let Some((mut fw, server, mut c)) = rig_with("fw-selftest-dac", |o| o.dac_eeprom = used).await else { return };
    first_pose(&mut c, "arm").await;
    let r = selftest(&c, false).await;
    let ds = check(&r, "dac_state");
    assert!(!r.ok && !ds.ok && ds.detail.contains("--persist-safe"), "{ds:?}");
    let bin = bellows_e2e::workspace_bin("bellows").expect("the bellows CLI is built");
    let out = std::process::Command::new(&bin)
        .args(["--server", &server.url(), "device", "dac", "--joint", "arm", "--persist-safe", "--json"])
        .stdin(std::process::Stdio::null())
        .output()
        .expect("runs");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("JSON");
    assert_eq!(v["eeprom_vented"], true, "{v}");
    let dac = fw.snapshot().dac.expect("the DAC model");
    assert!(dac.eeprom.iter().all(|e| e.code == 0 && e.vref_internal && e.gain2), "{dac:?}");
    let r = selftest(&c, false).await;
    assert!(r.ok, "{r:#?}");
    // The bring-up tools hold the control lease: refused, as CalibrateDrive is, while a session holds the joint.
    let s = c.open_control("arm", pb::FeedbackSource::Inductance, Some((0.0, 0.0)), "holder").await.expect("opens");
    let e = c.joint_service().self_test(pb::SelfTestRequest { joint: "arm".into(), air_on_ok: false }).await.expect_err("held");
    assert!(e.message().contains("is controlled by"), "{e:?}");
    let e = c
        .joint_service()
        .write_register(pb::WriteRegisterRequest { joint: "arm".into(), addr: 0x1A, value: 0x1601 })
        .await
        .expect_err("held");
    assert!(e.message().contains("is controlled by"), "{e:?}");
    drop(s);
    // Register access: read CONFIG back, and a register the chip lacks is refused.
    let mut raw = c.joint_service();
    let v = raw.read_register(pb::ReadRegisterRequest { joint: "arm".into(), addr: 0x7F }).await.expect("read").into_inner().value;
    assert_eq!(v, 0x3055);
    let e = raw.read_register(pb::ReadRegisterRequest { joint: "arm".into(), addr: 0x1D }).await.expect_err("no such register");
    assert!(e.message().contains("no register 0x1d"), "{e:?}");
    server.stop().await.expect("clean stop");
}

/// An LDC1614 that resets in mid-session (its supply sagged): the bridge
/// sees no data-ready edge and says NO_DATA_READY, and bellowsd configures
/// the chip again and streams within 1 s, with the event in the run log.
/// Times are simavr's.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_chip_that_resets_is_configured_again_within_a_second() {
    let _simavr = simavr_slot().await;
    let Some((mut fw, server, c)) = rig("fw-chip-reset").await else { return };
    let runs = c.runs();
    let run = bellows_e2e::start_run(&c, "arm", "chip reset").await;
    let samples = counters(&c, "arm").await.samples;
    let reset_s = stats(&mut fw).sim_time_s;
    fw.control(Control::ResetChip);
    let j = joint_until(&c, 20, "re-configured and streaming", |j| j.chip_reconfigures >= 1 && j.samples > samples + 50).await;
    let back_s = stats(&mut fw).sim_time_s - reset_s;
    assert!(back_s < 1.0, "streaming {back_s:.2} s after the chip reset");
    assert_eq!((j.bridge_reboots, j.reconnects), (0, 0), "{j:?}");
    let got = eventually(10, || {
        let mut runs = runs.clone();
        async move {
            let r = runs.get_run(pb::GetRunRequest { run_id: run }).await.ok()?.into_inner();
            r.events.iter().any(|e| e.kind == "chip_reconfigured").then_some(r)
        }
    })
    .await;
    assert!(!got.events.is_empty());
    eprintln!("chip reset: streaming again {back_s:.2} s after it (simavr time)");
    server.stop().await.expect("clean stop");
}
