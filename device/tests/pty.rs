//! The device layer over real pseudo-terminals: the mock bridge and IMU on
//! ptys, the host's real serial code (tokio-serial) on the other side.

use std::io::{Read, Write};
use std::path::PathBuf;
use std::time::Duration;

use bellows_device::ldc1614::{LdcConfig, Quality};
use bellows_device::link::{Link, LinkConfig, LinkSample, LinkState};
use bellows_device::mock::{BridgeHardware, Control, Faults, MockDevice, MockOptions};
use bellows_device::protocol::{BridgeMessage, FrameDecoder, HostMessage, encode_host};
use bellows_device::yost;
use bellows_model::sim::SimConfig;
use tokio::sync::broadcast;
use tokio_util::sync::CancellationToken;

fn temp_link(name: &str) -> PathBuf {
    bellows_test_support::scratch_dir("pty").join(name)
}

/// An exact mock (no build errors, no noise) behind a symlink.
fn exact_mock() -> MockDevice {
    MockDevice::spawn(MockOptions {
        link: Some(temp_link("bridge")),
        imu_link: Some(temp_link("imu")),
        hardware: BridgeHardware { noise: false, ..Default::default() },
        sim: SimConfig::exact(),
        ..Default::default()
    })
    .expect("mock starts")
}

async fn wait_state(link: &Link, pred: impl Fn(&LinkState) -> bool, secs: u64) -> LinkState {
    let mut rx = link.state();
    let r = tokio::time::timeout(Duration::from_secs(secs), rx.wait_for(|s| pred(s))).await;
    match r {
        Ok(Ok(s)) => s.clone(),
        _ => panic!("state not reached in {secs} s; now {:?}", *link.state().borrow()),
    }
}

async fn next_samples(rx: &mut broadcast::Receiver<LinkSample>, n: usize) -> Vec<LinkSample> {
    let mut out = Vec::with_capacity(n);
    while out.len() < n {
        match tokio::time::timeout(Duration::from_secs(5), rx.recv()).await {
            Ok(Ok(s)) => out.push(s),
            Ok(Err(broadcast::error::RecvError::Lagged(k))) => panic!("test receiver lagged by {k}"),
            Ok(Err(e)) => panic!("{e}"),
            Err(_) => panic!("no sample for 5 s after {}", out.len()),
        }
    }
    out
}

/// Polls the mock's snapshot (published every 20 ms) until `pred` holds, for at most 2 s.
async fn until_snapshot(mock: &MockDevice, what: &str, pred: impl Fn(&bellows_device::mock::MockSnapshot) -> bool) {
    bellows_test_support::until(2, what, || pred(&mock.snapshot()).then_some(())).await;
}

fn fast_ldc() -> LdcConfig {
    // RCOUNT 0x0400, SETTLECOUNT 16: about 590 four-channel sets per second.
    let mut c = LdcConfig::default();
    for ch in &mut c.channels {
        ch.rcount = 0x0400;
        ch.settlecount = 16;
    }
    c
}

/// A link to `mock` with the fast chip set-up, connected.
async fn connect(mock: &MockDevice, calibrate: bool) -> (Link, CancellationToken, broadcast::Receiver<LinkSample>) {
    let cancel = CancellationToken::new();
    let mut cfg = LinkConfig::new(mock.link_path());
    cfg.ldc = fast_ldc();
    let link = Link::spawn(cfg, cancel.clone()).expect("valid config");
    let rx = link.subscribe();
    wait_state(&link, |s| matches!(s, LinkState::Connected(_)), 10).await;
    if calibrate {
        link.calibrate_drive().await.expect("drive-current calibration");
    }
    (link, cancel, rx)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn identify_configure_and_stream_1000_samples_without_gaps() {
    let mock = exact_mock();
    let (link, cancel, mut rx) = connect(&mock, true).await;
    assert!(
        matches!(&*link.state().borrow(), LinkState::Connected(info) if info.protocol_version == bellows_device::protocol::message::PROTOCOL_VERSION)
    );
    // Drive-current calibration ran and left IDRIVE values that give 1.2–1.8 V.
    assert!(link.ldc_config().channels.iter().all(|c| c.idrive > 0));
    let samples = next_samples(&mut rx, 1000).await;
    let span = samples[999].acquired_s - samples[0].acquired_s;
    let rate = 999.0 / span;
    assert!(rate >= 500.0, "{rate} samples/s");
    for w in samples.windows(2) {
        assert_eq!(w[1].bridge_seq, w[0].bridge_seq.wrapping_add(1), "gap");
        assert_eq!(w[1].lost_before, 0);
    }
    // The joint hangs still at 0 Pa: the host's inductance equals the mock's to
    // the code quantisation. Half an LSB of f_REF/2²⁸ in f is δL/L = f_REF/(2²⁸ f),
    // since L ∝ f⁻²; at f_REF = 40 MHz and f ≈ 4.6 MHz that is 3.2e-8.
    let truth = mock.snapshot().inductances_h;
    let last = samples[999];
    for ch in 0..4 {
        let c = &last.channels[ch];
        assert!(c.quality.is_ok(), "channel {ch}: {:?}", c.quality.names());
        let l = c.inductance_h.expect("clean channel");
        let f = c.frequency_hz.expect("clean channel");
        // The calibrated IDRIVE moves the amplitude off 1.5 V, and the chip's
        // frequency with it (DS-A §8.1.5; at most 1.9× the typical coefficient,
        // three standard deviations): δL/L is twice δf/f.
        let vp = bellows_device::mock::chip::amplitude_v(link.ldc_config().channels[ch].idrive, 60e3);
        let shift = 2.0 * 1.9 * bellows_device::mock::chip::SHIFT_PPM_PER_V * 1e-6 * (vp - 1.5).abs();
        let bound = 40e6 / ((1u64 << 28) as f64 * f) * 1.0001 + shift;
        let rel = ((l - truth[ch]) / truth[ch]).abs();
        assert!(rel <= bound, "channel {ch}: {l} vs {} ({rel:e} > {bound:e})", truth[ch]);
    }
    assert_eq!(link.counters().crc_errors, 0);
    cancel.cancel();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn reconnects_after_the_mock_recreates_its_pty() {
    let mock = exact_mock();
    let (link, cancel, mut rx) = connect(&mock, false).await;
    let before = next_samples(&mut rx, 50).await;
    mock.control(Control::Disconnect(0.5));
    let lost = wait_state(&link, |s| matches!(s, LinkState::Reconnecting { .. }), 5).await;
    if let LinkState::Reconnecting { reason, .. } = lost {
        assert!(!reason.is_empty());
    }
    wait_state(&link, |s| matches!(s, LinkState::Connected(_)), 10).await;
    // A new pty behind the same link (the kernel may reuse the pts number). The
    // mock publishes its snapshot every 20 ms, so give it a moment.
    until_snapshot(&mock, "pty recreated once", |s| s.reconnects == 1).await;
    // Samples from the new connection: link_seq keeps counting, the connection generation moved on.
    let after = loop {
        let s = next_samples(&mut rx, 1).await[0];
        if s.connection > before[0].connection {
            break s;
        }
    };
    assert!(after.link_seq > before[49].link_seq);
    assert_eq!(link.counters().reconnects, 1);
    cancel.cancel();
}

/// A flaky cable set at run time (`fault flaky=SECONDS` on the control
/// socket): the link drops for a second every period, the host retries with
/// a doubling backoff and comes back in a window the cable is up; cleared,
/// the flakes stop.
///
/// On the mock clock: the flakes, the outages and the backoff are all timed
/// on it, so the test takes as long as the work and its times are exact.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_flaky_link_set_at_run_time_drops_and_comes_back() {
    use bellows_device::clock::MockClock;
    use bellows_device::mock::FaultSpec;
    let clock = MockClock::new();
    let shared: bellows_device::clock::SharedClock = std::sync::Arc::new(clock.clone());
    let mock = MockDevice::spawn(MockOptions {
        link: Some(temp_link("bridge")),
        hardware: BridgeHardware { noise: false, ..Default::default() },
        sim: SimConfig::exact(),
        clock: Some(std::sync::Arc::clone(&shared)),
        ..Default::default()
    })
    .expect("mock starts");
    let cancel = CancellationToken::new();
    let mut cfg = LinkConfig::new(mock.link_path());
    cfg.ldc = fast_ldc();
    cfg.clock = shared;
    let link = Link::spawn(cfg, cancel.clone()).expect("valid config");
    let step = Duration::from_millis(1);
    let state = |pred: fn(&LinkState) -> bool| {
        let link = link.clone();
        move || pred(&link.state().borrow()).then_some(())
    };
    let connected = |s: &LinkState| matches!(s, LinkState::Connected(_));
    clock.run_until(Duration::from_secs(10), step, state(connected)).await.expect("connects");
    let mut faults = Faults::default();
    FaultSpec::Flaky(1.5).apply(&mut faults);
    mock.control(Control::SetFaults(faults));
    let t0 = clock.elapsed();
    let reconnecting = |s: &LinkState| matches!(s, LinkState::Reconnecting { .. });
    clock.run_until(Duration::from_secs(5), step, state(reconnecting)).await.expect("the first flake drops the link");
    // One period after the fault was set, on the clock, give or take the link's silence watchdog.
    let dropped = clock.elapsed() - t0;
    assert!(dropped >= Duration::from_millis(1500) && dropped <= Duration::from_millis(1500 + 600), "dropped after {dropped:?}");
    // Each failed attempt (the pty gone during an outage) waits twice as
    // long as the last, from the link's 100 ms up to its 2 s.
    let mut attempts = Vec::new();
    clock
        .run_until(Duration::from_secs(15), step, || match &*link.state().borrow() {
            LinkState::Connected(_) => Some(()),
            LinkState::Reconnecting { attempt, .. } => {
                if attempts.last().is_none_or(|(a, _)| a != attempt) {
                    attempts.push((*attempt, clock.elapsed()));
                }
                None
            }
            _ => None,
        })
        .await
        .expect("the link comes back in an up window");
    let gaps: Vec<Duration> = attempts.windows(2).map(|w| w[1].1 - w[0].1).collect();
    assert!(gaps.len() >= 3, "{attempts:?}");
    for (i, g) in gaps.iter().enumerate() {
        let want = Duration::from_millis(100 << i).min(Duration::from_secs(2));
        assert!(g.abs_diff(want) <= Duration::from_millis(10), "attempt {} came {g:?} after the last, not {want:?}: {attempts:?}", i + 2);
    }
    clock.run_until(Duration::from_secs(1), step, || (mock.snapshot().reconnects >= 1).then_some(())).await.expect("a flake");
    mock.control(Control::SetFaults(Faults::default()));
    let flakes = mock.snapshot().reconnects;
    clock.run_for(Duration::from_millis(3500), step).await;
    assert!(mock.snapshot().reconnects <= flakes + 1, "cleared, the flakes stop");
    assert!(connected(&link.state().borrow()), "connected again: {:?}", *link.state().borrow());
    cancel.cancel();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn error_flags_reach_the_sample_quality() {
    let mock = exact_mock();
    let (_link, cancel, mut rx) = connect(&mock, false).await;
    mock.control(Control::SetFaults(Faults { broken_coil: Some(3), ..Default::default() }));
    // Within a few sets the flag shows, and that channel yields no inductance.
    let mut seen = false;
    for s in next_samples(&mut rx, 200).await {
        let q: Quality = s.channels[3].quality;
        if q.rejects() {
            assert!(s.channels[3].inductance_h.is_none());
            assert!(s.channels[0].inductance_h.is_some());
            seen = true;
        }
    }
    assert!(seen, "the broken coil never showed in the quality");
    cancel.cancel();
}

/// Over the pty, at the default configuration: every set reaches the host
/// whole and unflagged (the mock's ground truth), and the host's mapped
/// acquisition times follow the chip's true data-ready edges.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sets_arrive_whole_and_stamped_at_data_ready() {
    let (truth_tx, truth_rx) = std::sync::mpsc::sync_channel(1 << 16);
    let mock = MockDevice::spawn(MockOptions {
        link: Some(temp_link("bridge")),
        hardware: BridgeHardware { noise: false, ..Default::default() },
        sim: SimConfig::exact(),
        truth_log: Some(truth_tx),
        ..Default::default()
    })
    .expect("mock starts");
    let cancel = CancellationToken::new();
    let cfg = LinkConfig::new(mock.link_path());
    let link = Link::spawn(cfg, cancel.clone()).expect("valid config");
    let mut rx = link.subscribe();
    wait_state(&link, |s| matches!(s, LinkState::Connected(_)), 10).await;
    let samples = next_samples(&mut rx, 1500).await;
    let truth: std::collections::HashMap<u32, bellows_device::mock::SetTruth> = truth_rx.try_iter().map(|t| (t.sample_seq, t)).collect();
    // Host time of the mock's epoch, against the link's epoch.
    let offset = mock.started().saturating_duration_since(link.epoch()).as_secs_f64()
        - link.epoch().saturating_duration_since(mock.started()).as_secs_f64();
    let mut errors = Vec::new();
    for s in &samples[500..] {
        let t = truth.get(&s.bridge_seq).expect("the mock logged every sample it sent");
        assert!(!t.mixed && t.flags == 0, "sample {} mixed {} flags {}", s.bridge_seq, t.mixed, t.flags);
        assert!(s.channels.iter().all(|c| c.quality.is_ok()), "{:?}", s.channels[0].quality.names());
        errors.push(s.acquired_s - (t.drdy_s + offset));
    }
    errors.sort_by(f64::total_cmp);
    let median = errors[errors.len() / 2];
    let mut spread: Vec<f64> = errors.iter().map(|e| (e - median).abs()).collect();
    spread.sort_by(f64::total_cmp);
    let p99 = spread[spread.len() * 99 / 100];
    // The fit's offset follows the fastest arrivals; around it the mapped
    // times keep the edges' spacing to well under a set period (2 ms), even
    // on a loaded 2-core machine where the pty thread wakes late.
    assert!(p99 < 1e-3, "mapped times stray {p99} s (p99) from the edges");
    assert!(median.abs() < 2e-3, "mapped times sit {median} s from the true edges");
    cancel.cancel();
}

/// Faults switched at run time: a slow bridge flags its mixed sets, an
/// amplitude warning keeps the channel's value.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn slow_reads_are_flagged_and_amplitude_only_warns() {
    let mock = exact_mock();
    let (_link, cancel, mut rx) = connect(&mock, false).await;
    // 400 µs late: channel 0 (read by 668 µs) is already the next set's, channel 1 (by 937 µs) not yet.
    mock.control(Control::SetFaults(Faults { slow_read_s: 400e-6, amplitude: Some(2), ..Default::default() }));
    tokio::time::sleep(Duration::from_millis(100)).await;
    while rx.try_recv().is_ok() {}
    let samples = next_samples(&mut rx, 200).await;
    for s in &samples {
        assert!(s.channels.iter().all(|c| c.quality.names().contains(&"set_uncertain")), "{:?}", s.channels[0].quality.names());
        assert!(s.channels[2].quality.names().contains(&"amplitude"));
        assert!(s.channels.iter().all(|c| c.inductance_h.is_some()), "warnings keep every value");
    }
    let snap = mock.snapshot();
    assert_eq!(snap.counters.mixed_passed, 0, "{:?}", snap.counters);
    assert!(snap.counters.mixed_flagged > 0 && snap.counters.overflows > 0, "{:?}", snap.counters);
    cancel.cancel();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn output_watchdog_fires_when_the_host_goes_silent() {
    let mock = exact_mock();
    let path = mock.link_path().to_path_buf();
    // A host that commands pressure and then dies: raw bytes on the real port.
    let snapshot = tokio::task::spawn_blocking(move || {
        let mut port = serialport::new(path.to_string_lossy(), 921_600).timeout(Duration::from_millis(200)).open().expect("opens");
        let mut out = Vec::new();
        encode_host(&HostMessage::ConfigureWatchdog { timeout_ms: 100, safe_counts: [0; 4] }, 0, &mut out);
        encode_host(&HostMessage::SetOutputs { counts: [10_000, 20_000, 30_000, 40_000] }, 1, &mut out);
        port.write_all(&out).expect("writes");
        let mut dec = FrameDecoder::new();
        let mut acks = 0;
        let mut buf = [0u8; 256];
        while acks < 2 {
            let n = port.read(&mut buf).expect("reply");
            dec.push(&buf[..n], |r| {
                if let Ok(f) = r
                    && matches!(BridgeMessage::parse(&f), Ok(BridgeMessage::Ack { .. }))
                {
                    acks += 1;
                }
            });
        }
        port
    })
    .await
    .expect("joins");
    until_snapshot(&mock, "outputs commanded", |s| s.outputs == [10_000, 20_000, 30_000, 40_000]).await;
    // Silence: within the 100 ms timeout plus the mock's 20 ms snapshot period, outputs go to 0.
    let mut tripped = false;
    for _ in 0..50 {
        tokio::time::sleep(Duration::from_millis(10)).await;
        let s = mock.snapshot();
        if s.watchdog_tripped {
            assert_eq!(s.outputs, [0; 4]);
            tripped = true;
            break;
        }
    }
    assert!(tripped, "watchdog did not fire");
    drop(snapshot);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn imu_answers_the_real_command_bytes_on_its_own_port() {
    let mock = exact_mock();
    let path = mock.imu_path().to_path_buf();
    let q = tokio::task::spawn_blocking(move || {
        let mut port = serialport::new(path.to_string_lossy(), 115_200).timeout(Duration::from_millis(500)).open().expect("opens");
        port.write_all(&[0xF7, 0x00, 0x00]).expect("writes");
        let mut buf = [0u8; 16];
        port.read_exact(&mut buf).expect("16 bytes of quaternion");
        yost::quaternion_from_bytes(&buf).expect("unit quaternion")
    })
    .await
    .expect("joins");
    // The joint hangs straight and the exact IMU has no bias or noise.
    assert!(q.angle() < 1e-6, "{}", q.angle());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn shutdown_leaves_the_outputs_safe() {
    let mock = exact_mock();
    let cancel = CancellationToken::new();
    let cfg = LinkConfig::new(mock.link_path());
    let link = Link::spawn(cfg, cancel.clone()).expect("valid config");
    wait_state(&link, |s| matches!(s, LinkState::Connected(_)), 10).await;
    // Far above the limit: the driver clamps to 0.41 MPa.
    let counts = link.set_pressures_pa([0.2e6, 5e6, f64::NAN, -1.0]).await.expect("sent").counts;
    let limit = bellows_device::regulator::RegulatorChannel::default().counts(0.41e6);
    assert_eq!(counts[1], limit);
    assert_eq!(counts[2], 0);
    assert_eq!(counts[3], 0);
    until_snapshot(&mock, "outputs commanded", |s| s.outputs == counts).await;
    cancel.cancel();
    wait_state(&link, |s| matches!(s, LinkState::Stopped), 5).await;
    // The rest state: by default P_base on all four (docs/control.md).
    let rest = bellows_device::regulator::RegulatorConfig::default().safe_counts();
    until_snapshot(&mock, "outputs at rest after shutdown", |s| s.outputs == rest).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn clock_mapping_follows_a_drifting_bridge_crystal() {
    let mock = MockDevice::spawn(MockOptions {
        link: Some(temp_link("bridge")),
        hardware: BridgeHardware { noise: false, ..Default::default() },
        sim: SimConfig::exact(),
        faults: Faults { clock_drift_ppm: 2000.0, ..Default::default() },
        ..Default::default()
    })
    .expect("mock starts");
    let (_link, cancel, mut rx) = connect(&mock, false).await;
    let samples = next_samples(&mut rx, 2400).await; // about 4 s
    let first = samples[0];
    let mut delays = Vec::new();
    let (mut earliest_mapped, mut earliest_naive): (f64, f64) = (f64::INFINITY, f64::INFINITY);
    for s in &samples[600..] {
        // Mapped acquisition precedes arrival by the transport delay, which is
        // never negative; bursts from the mock thread make it large at times.
        let delay = s.received_s - s.acquired_s;
        delays.push(delay);
        earliest_mapped = earliest_mapped.min(delay);
        // Taking the bridge clock at face value drifts 2 ms per second, and
        // soon puts acquisition after arrival.
        let naive = first.received_s + (s.bridge_time_us - first.bridge_time_us) as f64 * 1e-6;
        earliest_naive = earliest_naive.min(s.received_s - naive);
    }
    delays.sort_by(f64::total_cmp);
    let median = delays[delays.len() / 2];
    assert!(earliest_mapped > -0.5e-3, "mapped acquisition after arrival by {} s", -earliest_mapped);
    assert!(median < 1.5e-3, "median mapped delay {median} s");
    assert!(earliest_naive < -4e-3, "unmapped, the drift should put acquisition after arrival: {earliest_naive}");
    cancel.cancel();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn corruption_and_drops_are_counted_and_streaming_goes_on() {
    let mock = MockDevice::spawn(MockOptions {
        link: Some(temp_link("bridge")),
        hardware: BridgeHardware { noise: false, ..Default::default() },
        sim: SimConfig::exact(),
        ..Default::default()
    })
    .expect("mock starts");
    let (link, cancel, mut rx) = connect(&mock, false).await;
    // Set-up is over: now one byte in 2 000 is flipped and one frame in 50 lost.
    mock.control(Control::SetFaults(Faults { corrupt_rate: 5e-4, drop_rate: 0.02, ..Default::default() }));
    let samples = next_samples(&mut rx, 1200).await;
    let c = link.counters();
    assert!(c.crc_errors + c.malformed > 0, "{c:?}");
    assert!(c.sequence_gaps > 0 && c.samples_lost >= c.sequence_gaps, "{c:?}");
    // What got through is intact and in order.
    for w in samples.windows(2) {
        assert!(w[1].bridge_seq.wrapping_sub(w[0].bridge_seq) >= 1);
        assert_eq!(u64::from(w[1].bridge_seq.wrapping_sub(w[0].bridge_seq)) - 1, w[1].lost_before);
    }
    assert!(matches!(*link.state().borrow(), LinkState::Connected(_)));
    cancel.cancel();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_imu_reader_streams_the_plates_orientation() {
    let mock = MockDevice::spawn(MockOptions {
        link: Some(temp_link("bridge")),
        imu_link: Some(temp_link("imu")),
        sim: SimConfig::exact(),
        ..Default::default()
    })
    .expect("mock starts");
    let cancel = CancellationToken::new();
    let mut rx = bellows_device::imu::spawn(mock.imu_path().to_path_buf(), 115_200, bellows_device::clock::real(), cancel.clone());
    let mut readings = 0;
    let start = std::time::Instant::now();
    while readings < 50 {
        tokio::time::timeout(Duration::from_secs(5), rx.changed()).await.expect("readings arrive").expect("open");
        let r = rx.borrow_and_update().expect("a reading");
        // The exact simulated IMU on a straight joint reads the identity.
        assert!(r.orientation.angle() < 1e-6);
        readings += 1;
    }
    let rate = f64::from(readings) / start.elapsed().as_secs_f64();
    assert!(rate > 50.0, "{rate} readings/s at a 100 Hz stream");
    cancel.cancel();
}

fn mock_with(hardware: BridgeHardware) -> MockDevice {
    MockDevice::spawn(MockOptions {
        link: Some(temp_link("bridge")),
        imu_link: Some(temp_link("imu")),
        hardware: BridgeHardware { noise: false, ..hardware },
        sim: SimConfig::exact(),
        ..Default::default()
    })
    .expect("mock starts")
}

/// DS-A §8.1.5.2: drive-current calibration is a bring-up step. The link
/// writes the IDRIVE it was given at every connection, runs the chip's
/// amplitude control only when asked, and keeps the codes it found across a
/// reconnect instead of calibrating again (which would shift the codes).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn drive_current_is_calibrated_only_on_request_and_kept_across_reconnects() {
    let mock = exact_mock();
    let (link, cancel, mut rx) = connect(&mock, false).await;
    next_samples(&mut rx, 20).await;
    until_snapshot(&mock, "streaming on the configured IDRIVE", |s| s.idrive == [1; 4]).await;
    assert_eq!(mock.snapshot().auto_amplitude_wakes, 0, "connecting must not run amplitude control");
    // 60 kΩ tanks: the chip's own loop settles where 4·I·RP/π is nearest 1.5 V.
    let expected = bellows_device::ldc1614::drive::idrive_for_rp(60e3);
    let codes = link.calibrate_drive().await.expect("calibrates");
    assert_eq!(codes, [expected; 4]);
    assert_eq!(link.ldc_config().channels.map(|c| c.idrive), codes);
    until_snapshot(&mock, "the calibrated codes written", |s| s.idrive == codes && s.auto_amplitude_wakes == 1).await;
    // Streaming resumed on the new codes.
    let after = next_samples(&mut rx, 20).await;
    assert!(after.iter().all(|s| s.channels.iter().all(|c| !c.quality.rejects())));
    mock.control(Control::Disconnect(0.3));
    wait_state(&link, |s| matches!(s, LinkState::Reconnecting { .. }), 5).await;
    wait_state(&link, |s| matches!(s, LinkState::Connected(_)), 10).await;
    until_snapshot(&mock, "reconnected", |s| s.reconnects == 1).await;
    next_samples(&mut rx, 20).await;
    let s = mock.snapshot();
    assert_eq!(s.idrive, codes, "the reconnect wrote the kept codes");
    assert_eq!(s.auto_amplitude_wakes, 1, "the reconnect did not calibrate again");
    cancel.cancel();
}

/// DS-A §8.5.1: the ADDR pin puts the LDC1614 at 0x2A or 0x2B. A link
/// configured for the other address gets NACKs, and says so with the address.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_i2c_address_is_configurable_and_a_wrong_one_fails_naming_it() {
    let mock = mock_with(BridgeHardware { i2c_address: 0x2B, ..Default::default() });
    let cancel = CancellationToken::new();
    let mut cfg = LinkConfig::new(mock.link_path());
    cfg.ldc = fast_ldc();
    let wrong = Link::spawn(cfg.clone(), cancel.clone()).expect("valid config");
    let failed = wait_state(&wrong, |s| matches!(s, LinkState::Failed { .. }), 10).await;
    let LinkState::Failed { reason } = failed else { unreachable!("waited for Failed") };
    assert!(reason.contains("0x2a") && reason.contains("i2c_address"), "{reason}");
    cancel.cancel();
    wait_state(&wrong, |s| matches!(s, LinkState::Stopped), 5).await;
    let cancel = CancellationToken::new();
    cfg.i2c_address = 0x2B;
    let right = Link::spawn(cfg.clone(), cancel.clone()).expect("valid config");
    let mut rx = right.subscribe();
    wait_state(&right, |s| matches!(s, LinkState::Connected(_)), 10).await;
    next_samples(&mut rx, 20).await;
    cancel.cancel();
    cfg.i2c_address = 0x48;
    assert!(Link::spawn(cfg, CancellationToken::new()).is_err(), "only 0x2a and 0x2b are an LDC1614's");
}

/// DEVICE_ID reads 0x3055 on an LDC1612 too (DS-A register 0x7F), so the
/// identity check passes; channels 2 and 3 then never convert, and the link
/// fails with a message that names the likely part.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_ldc1612_fails_once_channels_2_and_3_never_convert() {
    let mock = mock_with(BridgeHardware { ldc1612: true, ..Default::default() });
    let cancel = CancellationToken::new();
    let mut cfg = LinkConfig::new(mock.link_path());
    cfg.ldc = fast_ldc();
    let link = Link::spawn(cfg, cancel.clone()).expect("valid config");
    let failed = wait_state(&link, |s| matches!(s, LinkState::Failed { .. }), 10).await;
    let LinkState::Failed { reason } = failed else { unreachable!("waited for Failed") };
    assert!(reason.contains("LDC1612") && reason.contains("channels 2 and 3"), "{reason}");
    cancel.cancel();
}

/// CONFIG.REF_CLK_SRC chooses CLKIN or the internal oscillator (DS-A §8.1.2).
/// On the internal one the host converts with the nominal frequency it was
/// given, so the frequencies it reports scale with the oscillator's error.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_internal_oscillator_is_used_when_the_config_selects_it() {
    let (nominal, actual) = (43.4e6, 43.4e6 * 1.02);
    let mock = mock_with(BridgeHardware { internal_osc_hz: actual, ..Default::default() });
    let cancel = CancellationToken::new();
    let mut cfg = LinkConfig::new(mock.link_path());
    cfg.ldc = fast_ldc();
    cfg.ldc.clock = bellows_device::ldc1614::ClockSource::Internal { f_clk_hz: nominal };
    cfg.ldc.validate().expect("a valid internal-clock configuration");
    let link = Link::spawn(cfg, cancel.clone()).expect("valid config");
    let mut rx = link.subscribe();
    wait_state(&link, |s| matches!(s, LinkState::Connected(_)), 10).await;
    let s = *next_samples(&mut rx, 20).await.last().expect("20 samples");
    let truth = mock.snapshot().inductances_h;
    for ch in 0..4 {
        let f = s.channels[ch].frequency_hz.expect("a clean channel");
        let f_true = 1.0 / (std::f64::consts::TAU * (truth[ch] * 104e-12).sqrt());
        // The chip counts against the real oscillator; the host scales by the nominal.
        let ratio = f / f_true;
        assert!((ratio - nominal / actual).abs() < 1e-4, "channel {ch}: f/f_true = {ratio}");
    }
    cancel.cancel();
}
