//! `heavy`: a fit, an export and a re-estimate of long runs during a control
//! hold, against the same hold alone, in one run of bellowsd.

use super::*;

/// A hold's figures: ticks, the stale ones, and the tick lateness p99.
#[derive(Debug, Default)]
struct Hold {
    ticks: u64,
    stale: u64,
    jitter_us: Vec<f64>,
    end: String,
}

/// Holds joint0 at a small bend, feeding the deadman every 50 ms, until
/// `work` is done and `tail` more has passed; then finishes the session.
async fn hold_during<F: std::future::Future + Send + 'static>(c: &Client, work: F, tail: Duration) -> Result<(Hold, F::Output)>
where
    F::Output: Send + 'static,
{
    let mut s = c.open_control("joint0", pb::FeedbackSource::Inductance, Some((0.0, 0.1)), "bench hold").await?;
    let mut work = Some(tokio::spawn(work));
    let (mut out, mut done_at, mut h) = (None, None::<Instant>, Hold::default());
    let mut beat = tokio::time::interval(Duration::from_millis(50));
    loop {
        tokio::select! {
            _ = beat.tick() => {
                let _ = s.heartbeat().await;
                if done_at.is_some_and(|t| t.elapsed() > tail) {
                    s.finish().await?;
                    done_at = None;
                }
            }
            r = async { work.as_mut().expect("polled only while running").await }, if work.is_some() => {
                work = None;
                out = Some(r?);
                done_at = Some(Instant::now());
            }
            ev = s.next() => match ev?.context("the session ended without a message")? {
                pb::control_response::Event::Tick(t) => {
                    h.ticks += 1;
                    h.stale += u64::from(t.flags.contains(&(pb::ControlFlag::StaleSample as i32)));
                    h.jitter_us.push(t.jitter_us);
                }
                pb::control_response::Event::Ended(e) => {
                    h.end = format!("{}: {}", e.reason().as_str_name(), e.detail);
                    break;
                }
                _ => {}
            },
        }
    }
    Ok((h, out.context("the session ended before the work did")?))
}

#[allow(clippy::too_many_lines, reason = "a bench's procedure, read top to bottom as docs/performance.md describes it")]
pub(crate) async fn heavy(fit_samples: usize, export_samples: usize, json_out: bool) -> Result<()> {
    let dir = bellows_e2e::scratch_dir("bench-heavy");
    let db = dir.join("bellows.db");
    let t0 = 1_800_000_000_000_000;
    let (train, holdout, long) = {
        let store = bellows_server::store::Store::open(&db).await?;
        let train = bellows_e2e::write_run(&store, "train", bellows_e2e::calibration_records(fit_samples, t0, 1)).await;
        let holdout =
            bellows_e2e::write_run(&store, "holdout", bellows_e2e::calibration_records(fit_samples / 10, t0 + 4e9 as i64, 2)).await;
        let long = bellows_e2e::write_run(&store, "long", bellows_e2e::calibration_records(export_samples, t0 + 8e9 as i64, 3)).await;
        store.close().await;
        (train, holdout, long)
    };
    let (_bellowsd, url) = bellows_e2e::spawn_bellowsd(&dir, &[]).await;
    let c = connect_when_up(&url, &Default::default()).await;
    bellows_e2e::first_pose(&c, "joint0", 30).await;
    let trips_before = c.clone().get_joint("joint0").await?.watchdog_trips;
    // The baseline: the same hold, as long as the work took, with nothing else.
    let timed = |c: &Client| {
        let c = c.clone();
        async move {
            let mut cal = c.calibrations();
            let t = Instant::now();
            let req = pb::FitCalibrationRequest {
                joint: "joint0".into(),
                run_ids: vec![train],
                holdout_run_ids: vec![holdout],
                ..Default::default()
            };
            let fit = cal.fit_calibration(req).await.map(|r| r.into_inner().report.map_or(0, |r| r.fit_samples));
            let fit_s = t.elapsed().as_secs_f64();
            let mut runs = c.runs();
            let t = Instant::now();
            let export = async {
                let req = pb::ExportRunRequest { run_id: long, format: pb::ExportFormat::Mcap as i32, ..Default::default() };
                let mut stream = runs.export_run(req).await?.into_inner();
                let mut samples = 0;
                while let Some(m) = stream.message().await? {
                    samples = m.summary.map_or(samples, |s| s.samples);
                }
                Ok::<_, tonic::Status>(samples)
            }
            .await;
            let export_s = t.elapsed().as_secs_f64();
            let t = Instant::now();
            let re = runs.re_estimate(pb::ReEstimateRequest { run_id: long, calibration_version: 0 }).await.map(|r| r.into_inner().samples);
            (fit, fit_s, export, export_s, re, t.elapsed().as_secs_f64())
        }
    };
    let started = Instant::now();
    let (loaded, (fit, fit_s, export, export_s, re, re_s)) = hold_during(&c, timed(&c), Duration::from_millis(500)).await?;
    let work_s = started.elapsed().as_secs_f64();
    let (alone, ()) = hold_during(&c, tokio::time::sleep(Duration::from_secs_f64(work_s)), Duration::from_millis(500)).await?;
    let trips = c.clone().get_joint("joint0").await?.watchdog_trips - trips_before;
    let p99 = |h: &Hold| {
        let mut v = h.jitter_us.clone();
        v.sort_by(f64::total_cmp);
        percentile(&v, 0.99)
    };
    let report = json!({
        "fit_samples": fit.map_err(|e| anyhow::anyhow!("fit: {e}"))?,
        "fit_s": fit_s,
        "export_samples": export.map_err(|e| anyhow::anyhow!("export: {e}"))?,
        "export_s": export_s,
        "re_estimate_samples": re.map_err(|e| anyhow::anyhow!("re-estimate: {e}"))?,
        "re_estimate_s": re_s,
        "watchdog_trips": trips,
        "ticks": loaded.ticks,
        "stale_ticks": loaded.stale,
        "hold_end": loaded.end,
        "jitter_p99_us": p99(&loaded),
        "baseline_ticks": alone.ticks,
        "baseline_stale_ticks": alone.stale,
        "baseline_jitter_p99_us": p99(&alone),
        "jitter_p99_ratio": p99(&loaded) / p99(&alone),
    });
    if json_out {
        println!("{report}");
    } else {
        println!("{}", serde_json::to_string_pretty(&report)?);
    }
    Ok(())
}
