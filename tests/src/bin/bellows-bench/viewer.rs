//! `viewer`: what one Foxglove viewer costs bellowsd.
//!
//! bellowsd runs as its own process on a simulated joint that runs in this
//! process (so that the simulator's share of a core is not bellowsd's), with
//! its live view on a port of its own. Its CPU (its threads' schedstat, see `thread_cpu`) is
//! read over alternating windows without a viewer and with one viewer
//! subscribed to every channel at the default rates (or to the channels of
//! `--topics`); the viewer is a minimal Foxglove WebSocket client here,
//! counting what it receives.

use super::*;
use futures_util::StreamExt;
use tokio_tungstenite::tungstenite::Message;

/// A viewer subscribed to the channels of `topics` (each joint's, by the
/// topic's last part; every channel if empty); counts the messages it receives.
async fn view(
    addr: std::net::SocketAddr,
    topics: Arc<[String]>,
    received: Arc<std::sync::atomic::AtomicU64>,
    stop: tokio_util::sync::CancellationToken,
) -> Result<()> {
    let wanted = |topic: &str| topics.is_empty() || topic.rsplit('/').next().is_some_and(|t| topics.iter().any(|w| w == t));
    let (mut ws, subscribed) = bellows_e2e::foxglove_viewer_of(addr, wanted).await?;
    anyhow::ensure!(subscribed > 0, "the view advertised none of the channels {topics:?}");
    loop {
        let msg = tokio::select! {
            _ = stop.cancelled() => return Ok(()),
            m = ws.next() => m,
        };
        match msg {
            Some(Ok(Message::Binary(_))) => {
                received.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
            }
            Some(Ok(_)) => {}
            Some(Err(e)) => return Err(e.into()),
            None => return Ok(()),
        }
    }
}

pub(crate) fn viewer(seconds: f64, rounds: usize, scene_hz: f64, cpus: &[usize], topics: &[String], json_out: bool) -> Result<()> {
    anyhow::ensure!(seconds > 0.0 && rounds > 0, "--seconds must be positive and --rounds at least 1");
    let known: Vec<&str> = bellows_viz::Topic::LIVE.iter().map(|t| t.suffix()).collect();
    if let Some(bad) = topics.iter().find(|t| !known.contains(&t.as_str())) {
        anyhow::bail!("--topics: no channel {bad:?}; a joint's channels are {}", known.join(", "));
    }
    let topics: Arc<[String]> = topics.into();
    let bellowsd =
        bellows_e2e::workspace_bin("bellowsd").context("bellowsd not found beside this binary: cargo build --release -p bellows-server")?;
    let dir = bellows_e2e::scratch_dir("viewer-bench");
    let mock = MockDevice::spawn(MockOptions { link: Some(dir.join("bridge")), ..Default::default() })?;
    let config = format!("foxglove_scene_hz = {scene_hz:?}\n");
    let (server, _port) = spawn_bellowsd(&bellowsd, 1, &dir, mock.link_path(), Some(&config), "127.0.0.1:0")?;
    let view_addr =
        bellows_e2e::ready_foxglove(&dir.join("ready.json")).map_err(anyhow::Error::msg)?.context("the live view did not start")?;
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build()?;
    let pid = server.id();
    let report = rt.block_on(async {
        // Settle: the pipeline and the simulator up to speed.
        tokio::time::sleep(Duration::from_secs(2)).await;
        let (mut without, mut with, mut messages, mut viewed) = (Vec::new(), Vec::new(), 0u64, 0.0);
        // bellowsd's share of a core over one window: to the nanosecond
        // when its threads stayed the same, else in /proc/PID/stat's ticks.
        let window = |pid| async move {
            let ((c0, threads0), ticks0) = (thread_cpu(pid)?, cpu_seconds(pid)?);
            let t0 = Instant::now();
            tokio::time::sleep(Duration::from_secs_f64(seconds)).await;
            let ((c1, threads1), ticks1) = (thread_cpu(pid)?, cpu_seconds(pid)?);
            let cpu = if threads0 == threads1 { c1 - c0 } else { ticks1 - ticks0 };
            anyhow::Ok(cpu / t0.elapsed().as_secs_f64())
        };
        for _ in 0..rounds {
            without.push(window(pid).await?);
            let received = Arc::new(std::sync::atomic::AtomicU64::new(0));
            let stop = tokio_util::sync::CancellationToken::new();
            let task = tokio::spawn(view(view_addr, Arc::clone(&topics), Arc::clone(&received), stop.clone()));
            // Connected and subscribed before the window opens.
            let t = Instant::now();
            while received.load(std::sync::atomic::Ordering::Relaxed) == 0 && t.elapsed() < Duration::from_secs(10) {
                tokio::time::sleep(Duration::from_millis(20)).await;
            }
            anyhow::ensure!(
                received.load(std::sync::atomic::Ordering::Relaxed) > 0,
                "the viewer received nothing in 10 s (control and imu carry nothing here: the bench's joint is not controlled and has no IMU)"
            );
            let before = received.load(std::sync::atomic::Ordering::Relaxed);
            let t0 = Instant::now();
            with.push(window(pid).await?);
            viewed += t0.elapsed().as_secs_f64();
            messages += received.load(std::sync::atomic::Ordering::Relaxed) - before;
            stop.cancel();
            task.await??;
            tokio::time::sleep(Duration::from_millis(500)).await;
        }
        let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
        let ratios: Vec<f64> = with.iter().zip(&without).map(|(w, o)| w / o).collect();
        let rate = messages as f64 / viewed;
        let extra_cpu = mean(&with) - mean(&without);
        anyhow::Ok(json!({
            "rounds": rounds,
            "window_s": seconds,
            "cpus": cpus,
            "scene_hz": scene_hz,
            "topics": if topics.is_empty() { known.clone() } else { topics.iter().map(String::as_str).collect() },
            "cpu_without_viewer_pct": 100.0 * mean(&without),
            "cpu_with_viewer_pct": 100.0 * mean(&with),
            "cpu_ratio": mean(&with) / mean(&without),
            "cpu_ratio_min": ratios.iter().copied().fold(f64::INFINITY, f64::min),
            "cpu_ratio_max": ratios.iter().copied().fold(0.0, f64::max),
            "viewer_messages_per_s": rate,
            "us_per_message": 1e6 * extra_cpu / rate,
        }))
    })?;
    drop(server);
    drop(mock);
    let _ = std::fs::remove_dir_all(&dir);
    print_report(&report, json_out)
}
