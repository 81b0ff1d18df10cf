//! `control`: one control session's timing with pose streams beside it.

use super::*;
use crate::stream::subscribe_all;

/// Runs one control session on bellowsd (a separate process, the mock in
/// this one) while `subscribers` pose streams are drained, and reports the
/// session's own timing: the server measures each tick's lateness against its
/// schedule and the time from the estimate's sample arriving to its regulator
/// command being written to the serial port.
pub(crate) fn control(period_ms: f64, subscribers: usize, seconds: f64, json_out: bool) -> Result<()> {
    if !(1.0..=1000.0).contains(&period_ms) || seconds <= 0.0 {
        bail!("--period-ms must be 1 to 1000 and --seconds positive");
    }
    let bellowsd =
        bellows_e2e::workspace_bin("bellowsd").context("bellowsd not found beside this binary: cargo build --release -p bellows-server")?;
    let dir = bellows_e2e::scratch_dir("bench-control");
    let mock = MockDevice::spawn(MockOptions { link: Some(dir.join("bridge")), imu_link: Some(dir.join("imu")), ..Default::default() })?;
    let (server, port) = spawn_bellowsd(&bellowsd, 1, &dir, mock.link_path(), None, "off")?;
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build()?;
    let url = format!("http://127.0.0.1:{port}");
    let report = rt.block_on(async {
        let c = bellows_e2e::connect_streaming(&url, "joint0").await;
        let mut cfg = c.controller_config("joint0").await?;
        let period = Duration::from_secs_f64(period_ms / 1e3);
        cfg.loop_period =
            Some(prost_types::Duration { seconds: 0, nanos: period.subsec_nanos() as i32 + period.as_secs() as i32 * 1_000_000_000 });
        c.set_controller_config("joint0", cfg).await?;
        let until = Instant::now() + Duration::from_secs_f64(seconds + 1.0);
        let subs = tokio::spawn({
            let url = url.clone();
            async move { subscribe_all(&url, &bellows_client::ConnectOptions::default(), subscribers, subscribers, until).await }
        });
        tokio::time::sleep(Duration::from_millis(500)).await;
        let mut s = c.open_control("joint0", pb::FeedbackSource::Inductance, Some((0.0, 0.2)), "bench control").await?;
        let end = Instant::now() + Duration::from_secs_f64(seconds);
        let mut beat = tokio::time::interval(Duration::from_millis(50));
        let mut client_ticks = 0u64;
        loop {
            tokio::select! {
                _ = beat.tick() => {
                    if Instant::now() >= end {
                        s.finish().await?;
                        break;
                    }
                    s.heartbeat().await?;
                }
                ev = s.next() => match ev? {
                    Some(pb::control_response::Event::Tick(_)) => client_ticks += 1,
                    Some(pb::control_response::Event::Ended(e)) => bail!("session ended early: {:?} {}", e.reason(), e.detail),
                    _ => {}
                },
            }
        }
        let timing = loop {
            match s.next().await? {
                Some(pb::control_response::Event::Ended(e)) => break e.timing.context("no timing")?,
                Some(_) => client_ticks += 1,
                None => bail!("stream ended without `ended`"),
            }
        };
        let results = subs.await??;
        let dropped: u64 = results.iter().flat_map(|s| s.iter().map(|r| r.2)).sum();
        anyhow::Ok(json!({
            "period_ms": period_ms,
            "jitter_p50_us": timing.jitter_p50_us,
            "jitter_p99_us": timing.jitter_p99_us,
            "overruns": timing.overruns,
            "sample_to_command_p50_us": timing.sample_to_command_p50_us,
            "sample_to_command_p99_us": timing.sample_to_command_p99_us,
            "ticks": timing.ticks,
            "ticks_received": client_ticks,
            "ticks_dropped": timing.ticks_dropped,
            "commands_coalesced": timing.commands_coalesced,
            "subscribers": subscribers,
            "subscriber_poses": results.iter().map(Vec::len).sum::<usize>(),
            "subscriber_missed": dropped,
        }))
    })?;
    drop(server);
    drop(mock);
    let _ = std::fs::remove_dir_all(&dir);
    print_report(&report, json_out)
}
