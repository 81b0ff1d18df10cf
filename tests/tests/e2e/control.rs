//! ControlService end to end: convergence, the lease, the deadman, limits,
//! faults and configuration, against the mock over a pty.

use super::*;
use bellows_client::ControlSession;
use bellows_device::mock::bridge::Faults;
use bellows_device::regulator::RegulatorConfig;
use pb::control_response::Event;

/// The safe state was acknowledged at `pa` on all four (to a DAC count, 0.62 MPa/65 535).
fn assert_acknowledged(p: &[f64], acknowledged: bool, pa: f64) {
    assert!(acknowledged && p.len() == 4 && p.iter().all(|x| (x - pa).abs() <= 10.0), "{p:?}, acknowledged {acknowledged}");
}

/// Reads session messages until `f` says stop, for at most `secs`; with
/// `beat`, feeds the deadman every 100 ms meanwhile.
async fn until_event<T>(s: &mut ControlSession, secs: u64, beat: bool, mut f: impl FnMut(&Event) -> Option<T>) -> T {
    let deadline = Instant::now() + Duration::from_secs(secs);
    let mut last_beat = Instant::now();
    loop {
        if beat && last_beat.elapsed() > Duration::from_millis(100) {
            // The session may have just ended; a failed send is not the test's concern.
            let _ = s.heartbeat().await;
            last_beat = Instant::now();
        }
        let left = deadline.saturating_duration_since(Instant::now());
        let ev = tokio::time::timeout(left, s.next()).await.expect("in time").expect("stream ok").expect("not ended");
        if let Some(v) = f(&ev) {
            return v;
        }
    }
}

/// Reads a session to its end (at most 5 s, feeding the deadman); whether a
/// tick held on a sensor error before it ended, and how it ended.
async fn held_until_ended(s: &mut ControlSession) -> (bool, pb::SessionEnded) {
    let mut held = false;
    let e = until_event(s, 5, true, |ev| {
        if let Some(t) = tick(ev) {
            held |= t.held && t.flags.contains(&(pb::ControlFlag::SensorError as i32));
        }
        ended(ev)
    })
    .await;
    (held, e)
}

fn tick(ev: &Event) -> Option<&pb::ControllerTick> {
    if let Event::Tick(t) = ev { Some(t) } else { None }
}

fn ended(ev: &Event) -> Option<pb::SessionEnded> {
    if let Event::Ended(e) = ev { Some(e.clone()) } else { None }
}

/// Keeps the deadman fed while reading ticks until `n` consecutive ones satisfy `ok`.
async fn converge(s: &mut ControlSession, n: usize, secs: u64, ok: impl Fn(&pb::ControllerTick) -> bool) -> pb::ControllerTick {
    let mut run = 0;
    let mut last_beat = Instant::now();
    let deadline = Instant::now() + Duration::from_secs(secs);
    loop {
        assert!(Instant::now() < deadline, "did not converge in {secs} s");
        if last_beat.elapsed() > Duration::from_millis(100) {
            s.heartbeat().await.expect("heartbeat");
            last_beat = Instant::now();
        }
        let ev = tokio::time::timeout(Duration::from_secs(2), s.next()).await.expect("a tick").expect("ok").expect("open");
        if let Some(t) = tick(&ev) {
            assert!(t.pressures_pa.iter().all(|p| (0.0..=0.41e6).contains(p)), "{t:?}");
            run = if ok(t) { run + 1 } else { 0 };
            if run >= n {
                return t.clone();
            }
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn control_converges_holds_the_lease_and_records_a_run() {
    let (server, mut c) = serving(Config::default_mock()).await;
    let mut s = c.open_control("joint0", pb::FeedbackSource::Inductance, Some((0.0, 0.3)), "converge").await.expect("opens");
    let run_id = s.opened.run_id;
    assert_eq!(s.opened.config.as_ref().expect("config").p_base_pa, 0.2e6);
    // The lease is exclusive, and open-loop commands are refused meanwhile.
    let err = c.open_control("joint0", pb::FeedbackSource::Inductance, None, "").await.err().expect("second session refused");
    assert!(matches!(&err, ClientError::Other { code: Code::FailedPrecondition, message } if message.contains("anonymous")), "{err}");
    let err = c.set_pressures("joint0", [0.2e6; 4]).await.unwrap_err();
    assert!(err.to_string().contains("controlled by anonymous"), "{err}");
    assert_eq!(c.get_joint("joint0").await.expect("joint").control_holder, "anonymous");
    // 0.3 rad about y from a joint near straight: the estimate settles within half a degree.
    let t = converge(&mut s, 20, 15, |t| t.error_u_rad.hypot(t.error_v_rad).to_degrees() < 0.5).await;
    assert!(!t.held && t.sample_sequence > 0 && t.sample_to_command_us.is_finite(), "{t:?}");
    // A new setpoint moves it again.
    s.set(0.2, -0.2).await.expect("setpoint");
    converge(&mut s, 20, 15, |t| t.setpoint.as_ref().is_some_and(|p| p.u_rad == 0.2) && t.error_u_rad.abs() < 0.01).await;
    s.finish().await.expect("finish");
    let e = until_event(&mut s, 5, false, ended).await;
    assert_eq!(e.reason(), pb::SessionEndReason::Finished);
    assert_acknowledged(&e.safe_pressures_pa, e.safe_state_acknowledged, 0.2e6);
    assert!(e.timing.as_ref().is_some_and(|t| t.ticks > 100), "{e:?}");
    // The session was a run, with setpoints and pressures per sample.
    let mut runs = c.runs();
    let got = eventually(5, || {
        let mut runs = runs.clone();
        async move {
            let r = runs.get_run(pb::GetRunRequest { run_id }).await.ok()?.into_inner();
            (r.run.as_ref()?.state() == pb::RunState::Completed).then_some(r)
        }
    })
    .await;
    let run = got.run.expect("run");
    assert!(run.controlled_samples > 100 && run.rms_tracking_error_deg.is_some_and(f64::is_finite), "{run:?}");
    // Asked again, the ended run's summaries are the kept ones: the same figures.
    let again = runs.get_run(pb::GetRunRequest { run_id }).await.expect("again").into_inner().run.expect("run");
    assert_eq!(
        (again.rms_tracking_error_deg, again.controlled_samples, again.rms_imu_error_deg, again.imu_samples),
        (run.rms_tracking_error_deg, run.controlled_samples, run.rms_imu_error_deg, run.imu_samples)
    );
    let kinds: Vec<&str> = got.events.iter().map(|e| e.kind.as_str()).collect();
    for k in ["control_start", "setpoint", "control_end"] {
        assert!(kinds.contains(&k), "{kinds:?}");
    }
    let mut read = runs.read_run(pb::ReadRunRequest { run_id, ..Default::default() }).await.expect("read").into_inner();
    let batch = read.message().await.expect("ok").expect("a batch");
    let controlled = batch.samples.iter().filter(|s| s.setpoint_v_rad == 0.3 && s.pressures_pa.len() == 4).count();
    assert!(controlled > 0, "no sample carries the setpoint");
    assert!(c.get_joint("joint0").await.expect("joint").control_timing.is_some_and(|t| t.ticks > 100));
    assert_eq!(c.get_joint("joint0").await.expect("joint").control_holder, "");
    server.stop().await.expect("clean stop");
}

/// A pressure a regulator cannot produce is refused with its range, not
/// answered as set while the bridge sets another: with a regulator whose
/// minimum is 300 kPa, [0, 0, 0, 0] was answered [0, 0, 0, 0] while the
/// bridge acknowledged 300 kPa on each.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn set_pressures_refuses_what_a_regulator_cannot_produce() {
    let mut j = JointConfig::new("joint0", DeviceSource::Mock { payload_kg: 0.0 });
    for ch in &mut j.regulators.channels {
        ch.pressure_min_pa = 0.3e6;
    }
    j.control.law.p_base_pa = 0.3e6;
    j.regulators.safe_pa = [0.3e6; 4];
    let (server, c) = serving(Config { joints: vec![j], ..Config::default_mock() }).await;
    let e = c.set_pressures("joint0", [0.0; 4]).await.unwrap_err();
    assert!(matches!(&e, ClientError::InvalidArgument(m) if m.contains("P1 = 0 Pa is outside 300000 to 410000 Pa")), "{e}");
    let answered = c.set_pressures("joint0", [0.3e6, 0.35e6, 0.35e6, 0.3e6]).await.expect("inside every range");
    assert_eq!(answered, vec![0.3e6, 0.35e6, 0.35e6, 0.3e6]);
    server.stop().await.expect("clean stop");
}

/// The mock outside the server, so a test can read its outputs and inject faults.
async fn external(tag: &str) -> (MockDevice, bellows_e2e::TestServer, Client) {
    let dir = scratch_dir(tag);
    let mock = MockDevice::spawn(MockOptions { link: Some(dir.join("bridge")), imu_link: Some(dir.join("imu")), ..Default::default() })
        .expect("mock");
    let mut cfg = Config::default_mock();
    let mut j = JointConfig::new("arm", DeviceSource::Serial(mock.link_path().to_path_buf()));
    j.imu = Some(mock.imu_path().to_path_buf());
    cfg.joints = vec![j];
    let server = spawn_server(cfg).await;
    let mut c = client(&server.url()).await;
    first_pose(&mut c, "arm").await;
    (mock, server, c)
}

fn base_counts() -> [u16; 4] {
    RegulatorConfig::default().counts([0.2e6; 4])
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_deadman_and_a_dropped_client_make_the_joint_safe() {
    let (mock, server, c) = external("deadman").await;
    // Leave the joint somewhere else first, so the safe state is visible.
    c.set_pressures("arm", [0.15e6, 0.25e6, 0.25e6, 0.15e6]).await.expect("open loop");
    // Out of range is refused with the limit named, not silently clamped.
    let e = c.set_pressures("arm", [0.9e6, 0.2e6, 0.2e6, 0.2e6]).await.unwrap_err();
    assert!(matches!(&e, ClientError::InvalidArgument(m) if m.contains("P1 = 900000 Pa is outside 0 to")), "{e}");
    // IMU feedback, and then silence: the deadman (250 ms) must act within a loop period of it.
    let mut s = c.open_control("arm", pb::FeedbackSource::Imu, None, "deadman").await.expect("opens");
    let opened = Instant::now();
    // Bumpless: the first tick carries on from the pressures already commanded.
    let first = until_event(&mut s, 2, false, |ev| tick(ev).cloned()).await;
    let open_loop = [0.15e6, 0.25e6, 0.25e6, 0.15e6];
    assert!(first.pressures_pa.iter().zip(open_loop).all(|(p, q)| (p - q).abs() < 2e3), "{first:?}");
    let e = until_event(&mut s, 3, false, ended).await;
    let took = opened.elapsed();
    assert_eq!(e.reason(), pb::SessionEndReason::Deadman, "{e:?}");
    // Only the lower bound on real time: a busy machine makes the deadman
    // late, never early. Its exact tick is tested on the mock clock
    // (virtual_time.rs); this test is the real path, a real mock and port.
    assert!(took >= Duration::from_millis(250), "deadman took {took:?}");
    let status = tokio::time::timeout(Duration::from_secs(1), s.next()).await.expect("status in time").unwrap_err();
    assert!(status.to_string().contains("deadman"), "{status}");
    until_snapshot(&mock, |m| m.outputs == base_counts()).await;
    // A client that vanishes: the lease comes free and the run is interrupted.
    let s = c.open_control("arm", pb::FeedbackSource::Inductance, Some((0.0, 0.2)), "dropped").await.expect("opens again");
    let run_id = s.opened.run_id;
    tokio::time::sleep(Duration::from_millis(100)).await;
    drop(s);
    let mut c2 = c.clone();
    eventually(2, || {
        let mut c2 = c2.clone();
        async move { c2.get_joint("arm").await.ok().filter(|j| j.control_holder.is_empty()).map(|_| ()) }
    })
    .await;
    until_snapshot(&mock, |m| m.outputs == base_counts()).await;
    let runs = c2.runs();
    let r = eventually(5, || {
        let mut runs = runs.clone();
        async move {
            let r = runs.get_run(pb::GetRunRequest { run_id }).await.ok()?.into_inner().run?;
            (r.state() == pb::RunState::Interrupted).then_some(r)
        }
    })
    .await;
    assert_eq!(r.label, "dropped");
    let _ = c2.get_joint("arm").await;
    server.stop().await.expect("clean stop");
    drop(mock);
}

/// Polls the mock's snapshot until `f` holds (5 s).
async fn until_snapshot(mock: &MockDevice, f: impl Fn(&bellows_device::mock::MockSnapshot) -> bool) {
    bellows_e2e::until(5, "the mock's outputs", || f(&mock.snapshot()).then_some(())).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_sensor_fault_during_control_goes_safe_and_is_recorded() {
    let (mock, server, c) = external("fault").await;
    let mut s = c.open_control("arm", pb::FeedbackSource::Inductance, Some((0.1, 0.1)), "fault").await.expect("opens");
    let run_id = s.opened.run_id;
    converge(&mut s, 10, 10, |t| !t.held).await;
    mock.control(Control::SetFaults(Faults { broken_coil: Some(1), ..Default::default() }));
    // The controller holds at once, then gives up after fault_hold (200 ms).
    let (held, e) = held_until_ended(&mut s).await;
    assert!(held, "the controller acted on garbage instead of holding");
    assert_eq!(e.reason(), pb::SessionEndReason::SensorFault, "{e:?}");
    assert!(e.detail.contains("SENSOR_ERROR"), "{e:?}");
    until_snapshot(&mock, |m| m.outputs == base_counts()).await;
    let runs = c.runs();
    let got = eventually(5, || {
        let mut runs = runs.clone();
        async move {
            let r = runs.get_run(pb::GetRunRequest { run_id }).await.ok()?.into_inner();
            (r.run.as_ref()?.state() == pb::RunState::Failed).then_some(r)
        }
    })
    .await;
    assert!(got.events.iter().any(|e| e.kind == "control_hold"), "{:?}", got.events);
    mock.control(Control::SetFaults(Faults::default()));
    // Pulling the plug ends a session at once, as a disconnect.
    let mut c2 = c.clone();
    // Once the coil is whole again there is an estimate to hold.
    let mut s = eventually(5, || {
        let c = c.clone();
        async move { c.open_control("arm", pb::FeedbackSource::Inductance, None, "unplugged").await.ok() }
    })
    .await;
    mock.control(Control::Disconnect(1.0));
    let e = until_event(&mut s, 5, true, ended).await;
    assert_eq!(e.reason(), pb::SessionEndReason::DeviceDisconnected, "{e:?}");
    let _ = c2.get_joint("arm").await;
    server.stop().await.expect("clean stop");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn extreme_setpoints_stay_within_limits_and_bad_config_is_refused() {
    let (server, c) = serving(Config::default_mock()).await;
    let good = c.controller_config("joint0").await.expect("config");
    let bad = |f: fn(&mut pb::ControllerConfig)| {
        let mut b = good;
        f(&mut b);
        b
    };
    for (cfg, words) in [
        (bad(|b| b.k_p_per_s = -1.0), "k_p (1/s) is out of range: -1 (allowed 0 to 50)"),
        (bad(|b| b.k_p_per_s = 1e6), "allowed 0 to 50"),
        (bad(|b| b.k_d = 6.0), "k_d is out of range"),
        (bad(|b| b.p_max_pa = 0.6e6), "regulators' limit"),
        (bad(|b| b.deadman = Some(prost_types::Duration { seconds: 0, nanos: 5_000_000 })), "deadman"),
        (bad(|b| b.loop_period = None), "loop_period is missing"),
        (bad(|b| b.loop_period = Some(prost_types::Duration { seconds: 0, nanos: 100_000 })), "loop period"),
        (bad(|b| b.safe_state = 7), "safe_state"),
        (bad(|b| b.a_p_pa_per_rad = f64::NAN), "a_p"),
    ] {
        let err = c.set_controller_config("joint0", cfg).await.unwrap_err();
        assert!(matches!(&err, ClientError::InvalidArgument(m) if m.contains(words)), "{words}: {err}");
    }
    assert_eq!(c.controller_config("joint0").await.expect("unchanged"), good);
    // A stiff controller and a setpoint at the end of the range: the pressure
    // differences saturate, and no pressure leaves [0, P_max].
    let stiff = c.set_controller_config("joint0", bad(|b| b.k_p_per_s = 40.0)).await.expect("valid");
    assert_eq!(stiff.k_p_per_s, 40.0);
    let mut s = c.open_control("joint0", pb::FeedbackSource::Inductance, Some((1.0, 1.1)), "extreme").await.expect("opens");
    converge(&mut s, 30, 10, |t| t.saturated_u || t.saturated_v).await;
    // A setpoint beyond the joint's range ends the session with the reason.
    s.set(2.0, 2.0).await.expect("sent");
    let e = until_event(&mut s, 3, false, ended).await;
    assert_eq!(e.reason(), pb::SessionEndReason::InvalidRequest);
    assert!(e.detail.contains("±90°"), "{e:?}");
    let err = tokio::time::timeout(Duration::from_secs(1), s.next()).await.expect("in time").unwrap_err();
    assert!(matches!(err, ClientError::InvalidArgument(_)), "{err}");
    // Stop with no session still puts the joint in its safe state.
    let stop = c.stop_control("joint0").await.expect("stop");
    assert!(!stop.session_ended, "{stop:?}");
    assert_acknowledged(&stop.safe_pressures_pa, stop.safe_state_acknowledged, 0.2e6);
    server.stop().await.expect("clean stop");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn shutdown_during_control_makes_the_joint_safe_and_the_server_exits() {
    let (mock, server, c) = external("shutdown-control").await;
    let mut s = c.open_control("arm", pb::FeedbackSource::Inductance, Some((0.0, 0.3)), "shutdown").await.expect("opens");
    // Controlled away from the base pressures, so the safe state is visible.
    converge(&mut s, 5, 15, |t| t.pressures_pa.iter().any(|p| (p - 0.2e6).abs() > 5e3)).await;
    // A client that stays: it goes on feeding the deadman while the server shuts down.
    // The session ends at once (not when the connections have drained, 5 s later).
    server.shutdown.cancel();
    let e = until_event(&mut s, 2, true, ended).await;
    assert_eq!(e.reason(), pb::SessionEndReason::Stopped, "{e:?}");
    // The session's safe state: the base pressures.
    assert_acknowledged(&e.safe_pressures_pa, e.safe_state_acknowledged, 0.2e6);
    let run = tokio::time::timeout(Duration::from_secs(10), server.task).await.expect("the server exits in time");
    run.expect("joins").expect("run returns Ok");
    // And then the device's own safe state, as every shutdown leaves it.
    until_snapshot(&mock, |m| m.outputs == RegulatorConfig::default().safe_counts()).await;
    drop(mock);
}

/// Reads StreamRaw until a message satisfies `f`, for at most 5 s.
async fn raw_until(c: &Client, joint: &str, f: impl Fn(&pb::StreamRawResponse) -> bool) -> pb::StreamRawResponse {
    let mut raw = c.joint_service();
    let mut stream = raw.stream_raw(pb::StreamRawRequest { joint: joint.into(), decimation: 1 }).await.expect("streams").into_inner();
    let deadline = Instant::now() + Duration::from_secs(5);
    loop {
        let left = deadline.saturating_duration_since(Instant::now());
        let m = tokio::time::timeout(left, stream.message()).await.expect("in time").expect("stream ok").expect("not ended");
        if f(&m) {
            return m;
        }
    }
}

/// An amplitude flag only warns: the channel keeps its inductance and the pose
/// stays valid. A dead coil rejects its channel, and the pose says why.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn raw_marks_rejecting_flags_and_warnings_and_the_pose_follows() {
    let (mock, server, c) = external("raw-flags").await;
    mock.control(Control::SetFaults(Faults { amplitude: Some(2), ..Default::default() }));
    let m = raw_until(&c, "arm", |m| m.channels[2].flags.iter().any(|f| f == "amplitude")).await;
    let ch = &m.channels[2];
    assert!(!ch.rejected && ch.inductance_h.is_some(), "{ch:?}");
    let p = eventually(5, || {
        let mut c = c.clone();
        async move { c.get_pose("arm").await.ok().filter(|p| p.quality.channel_flags[2].iter().any(|f| f == "amplitude")) }
    })
    .await;
    assert!(p.quality.valid, "a warning must not invalidate the pose: {:?}", p.quality.notes());
    mock.control(Control::SetFaults(Faults { broken_coil: Some(1), ..Default::default() }));
    let m = raw_until(&c, "arm", |m| m.channels[1].rejected).await;
    let ch = &m.channels[1];
    assert!(ch.inductance_h.is_none() && ch.flags.iter().any(|f| f == "code_zero" || f == "zero_count"), "{ch:?}");
    let p = eventually(5, || {
        let mut c = c.clone();
        async move { c.get_pose("arm").await.ok().filter(|p| !p.quality.valid) }
    })
    .await;
    assert!(p.quality.invalid_reasons.iter().any(|r| r.contains("channel 1")), "{:?}", p.quality.invalid_reasons);
    server.stop().await.expect("clean stop");
}

/// SessionEnded reports the safe state the bridge acknowledged, or says it is
/// unknown and why: the reviewer saw 200 kPa ×4 reported while the bridge's
/// watchdog had set 0 Pa (after a disconnect) or kept the old pressures (after a stall).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_safe_state_is_reported_as_acknowledged_or_unknown_after_a_disconnect_and_a_stall() {
    let (mock, server, c) = external("safe-as-is").await;
    // A disconnect: the session ends, the bridge cannot be told, its watchdog goes safe.
    let mut s = c.open_control("arm", pb::FeedbackSource::Inductance, Some((0.0, 0.2)), "unplug").await.expect("opens");
    converge(&mut s, 5, 15, |t| !t.held).await;
    mock.control(Control::Disconnect(1.5));
    let e = tokio::time::timeout(Duration::from_secs(20), until_event(&mut s, 30, true, ended))
        .await
        .expect("after the disconnect the session must end within 20 s");
    assert!(!e.safe_state_acknowledged && e.safe_pressures_pa.is_empty(), "{e:?}");
    assert!(e.safe_state_detail.starts_with("unknown") && e.safe_state_detail.contains("watchdog"), "{e:?}");
    // What the bridge really did: the watchdog's safe outputs, the rest state (P_base).
    until_snapshot(&mock, |m| m.watchdog_tripped && m.outputs == base_counts()).await;
    // Back again; a stall: the bridge answers nothing, and keeps its outputs.
    eventually(15, || {
        let mut c = c.clone();
        async move { c.get_pose("arm").await.ok() }
    })
    .await;
    let mut s = eventually(10, || {
        let c = c.clone();
        async move { c.open_control("arm", pb::FeedbackSource::Inductance, Some((0.0, 0.2)), "stall").await.ok() }
    })
    .await;
    converge(&mut s, 5, 15, |t| !t.held).await;
    mock.control(Control::SetFaults(Faults { stalled: true, ..Default::default() }));
    let e = tokio::time::timeout(Duration::from_secs(20), until_event(&mut s, 30, true, ended))
        .await
        .expect("after the stall the session must end within 20 s");
    assert!(!e.safe_state_acknowledged && e.safe_state_detail.contains("stalled one keeps"), "{e:?}");
    mock.control(Control::SetFaults(Faults::default()));
    server.stop().await.expect("clean stop");
}

/// A pose the joint cannot take is a sensor fault to the controller, whatever
/// the calibration: this one passes the upload checks (over its own input
/// range it is the model's), but its range lies above what the joint's coils
/// give, so at run time it extrapolates to bends past the joint's ±90° + 5°.
/// The session holds, then goes safe.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_invalid_pose_from_a_plausible_calibration_is_a_sensor_fault_to_the_controller() {
    let (mock, server, c) = external("invalid-pose").await;
    let g = bellows_model::geometry::JointGeometry::default();
    let (cal, _) = bellows_model::estimator::JointCalibration::from_model(&g).expect("model");
    let mut doc = bellows_model::document::CalibrationDocument::new(&cal, &g, [104e-12; 4], Default::default(), Default::default());
    for p in [&mut doc.proximal.u, &mut doc.proximal.v] {
        for r in &mut p.input_ranges_h {
            (r.min, r.max) = (r.min * 1.5, r.max * 1.5);
        }
    }
    // The session opens on the model's calibration, which reads the setpoint;
    // the absurd one is activated under it, as a hot swap would be.
    let mut s = c.open_control("arm", pb::FeedbackSource::Inductance, Some((0.0, 0.1)), "invalid").await.expect("opens");
    let json = serde_json::to_string(&doc).expect("json");
    let info = c
        .calibrations()
        .upload_calibration(pb::UploadCalibrationRequest { joint: "arm".into(), document_json: json })
        .await
        .expect("plausible enough to store")
        .into_inner()
        .info
        .expect("info");
    c.calibrations()
        .activate_calibration(pb::ActivateCalibrationRequest { joint: "arm".into(), version: info.version, force: true })
        .await
        .expect("activates");
    let p = eventually(5, || {
        let mut c = c.clone();
        async move { c.get_pose("arm").await.ok().filter(|p| p.calibration == 1) }
    })
    .await;
    assert!(!p.quality.valid && p.quality.invalid_reasons.iter().any(|r| r.contains("outside the joint's range")), "{p:?}");
    let (held, e) = held_until_ended(&mut s).await;
    assert!(held, "the controller must hold on an invalid pose, not act on it");
    assert_eq!(e.reason(), pb::SessionEndReason::SensorFault, "{e:?}");
    until_snapshot(&mock, |m| m.outputs == base_counts()).await;
    server.stop().await.expect("clean stop");
}

/// A setpoint inside ±90° but beyond what the active calibration reads is
/// refused at the request, with the calibration's reach in radians; before,
/// it was accepted and the session was abandoned 200 ms later as a sensor
/// fault. IMU feedback is not held to the calibration.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_setpoint_beyond_the_calibrated_range_is_refused_before_the_joint_moves() {
    use bellows_model::document::{CalibrationDocument, Provenance, Statistics};
    use bellows_model::estimator::JointCalibration;
    let (server, c) = serving(Config::default_mock()).await;
    let g = bellows_model::geometry::JointGeometry::default();
    let (mut cal, _) = JointCalibration::from_model(&g).expect("the model calibration");
    // A calibration fitted over the middle of the range only.
    for p in [&mut cal.proximal.u, &mut cal.proximal.v, &mut cal.distal.u, &mut cal.distal.v] {
        for r in &mut p.ranges {
            let (mid, w) = (0.5 * (r.min + r.max), (r.max - r.min) / 4.0);
            (r.min, r.max) = (mid - w, mid + w);
        }
    }
    let doc = CalibrationDocument::new(
        &cal,
        &g,
        [104e-12; 4],
        Provenance { method: "test: narrow".into(), ..Default::default() },
        Statistics::default(),
    );
    let json = serde_json::to_string(&doc).expect("serialises");
    let info = c
        .calibrations()
        .upload_calibration(pb::UploadCalibrationRequest { joint: "joint0".into(), document_json: json })
        .await
        .expect("stored");
    let version = info.into_inner().info.expect("info").version;
    c.calibrations()
        .activate_calibration(pb::ActivateCalibrationRequest { joint: "joint0".into(), version, force: true })
        .await
        .expect("activated");
    let e = c.open_control("joint0", pb::FeedbackSource::Inductance, Some((-1.396, 0.0)), "far").await.err().expect("refused");
    assert!(
        matches!(&e, ClientError::InvalidArgument(m) if m.contains(&format!("beyond what calibration {version} reads")) && m.contains("rad")),
        "{e}"
    );
    assert_eq!(c.clone().get_joint("joint0").await.expect("joint").control_holder, "", "no session was opened");
    // A small bend is inside; a far one is refused mid-session too, which ends it as an invalid request.
    let mut s = c.open_control("joint0", pb::FeedbackSource::Inductance, Some((0.0, 0.02)), "near").await.expect("opens");
    s.set(-1.396, 0.0).await.expect("sent");
    let e = until_event(&mut s, 5, true, ended).await;
    assert_eq!(e.reason(), pb::SessionEndReason::InvalidRequest, "{e:?}");
    assert!(e.detail.contains("beyond what calibration"), "{e:?}");
    // Under IMU feedback the calibration does not judge the pose.
    let s = c.open_control("joint0", pb::FeedbackSource::Imu, Some((-1.396, 0.0)), "imu").await.expect("IMU feedback opens");
    s.finish().await.expect("finish");
    server.stop().await.expect("clean stop");
}
