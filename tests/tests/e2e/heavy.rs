//! Heavy calls beside control: a fit, an export and a re-estimate of large
//! runs during a control hold starve neither the sample path nor the session.

use super::*;

use bellows_e2e::{calibration_records as records, write_run};
use bellows_server::store::Store;

/// Threads that spin until dropped: the load of `stress-ng --cpu 2`, at the
/// same priority as everything else on the machine.
struct Burners(Arc<std::sync::atomic::AtomicBool>, Vec<std::thread::JoinHandle<()>>);

use std::sync::Arc;

impl Burners {
    fn start(n: usize) -> Self {
        let stop = Arc::new(std::sync::atomic::AtomicBool::new(false));
        let threads = (0..n)
            .map(|_| {
                let stop = Arc::clone(&stop);
                std::thread::spawn(move || {
                    let mut x = 0u64;
                    while !stop.load(std::sync::atomic::Ordering::Relaxed) {
                        x = std::hint::black_box(x.wrapping_mul(6364136223846793005).wrapping_add(1));
                    }
                })
            })
            .collect();
        Burners(stop, threads)
    }
}

impl Drop for Burners {
    fn drop(&mut self) {
        self.0.store(true, std::sync::atomic::Ordering::Relaxed);
        for t in self.1.drain(..) {
            let _ = t.join();
        }
    }
}

/// In a debug build, a fit of 74 000 samples or more on the runtime's thread
/// tripped the bridge's watchdog. Here an 80 000-sample fit, an export and a
/// re-estimate of that run all run during one hold.
///
/// The load it assumes: the rest of the suite, which cargo runs beside it.
/// `BURNERS=2` adds two spinning threads at nice 0: the heavy pool (nice 10)
/// then gets a tenth of a core and the calls take minutes, and the burners
/// themselves, which the server cannot outrank without privileges, make a
/// few in tens of thousands of ticks stale; the watchdog still never fires.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
#[allow(clippy::too_many_lines, reason = "one end-to-end story, read top to bottom")]
async fn a_fit_an_export_and_a_re_estimate_during_a_hold_starve_nothing() {
    const TRAIN: usize = 80_000;
    const HOLDOUT: usize = 10_000;
    let dir = scratch_dir("heavy");
    let db = dir.join("bellows.db");
    let (train, holdout) = {
        let store = Store::open(&db).await.expect("the store");
        let t0 = 1_800_000_000_000_000;
        let train = write_run(&store, "train", records(TRAIN, t0, 1)).await;
        let holdout = write_run(&store, "holdout", records(HOLDOUT, t0 + 200_000_000, 2)).await;
        store.close().await;
        (train, holdout)
    };
    let (_bellowsd, url) = bellows_e2e::spawn_bellowsd(&dir, &[]).await;
    let c = client(&url).await;
    bellows_e2e::first_pose(&c, "joint0", 30).await;
    let _burners = Burners::start(std::env::var("BURNERS").ok().and_then(|v| v.parse().ok()).unwrap_or(0));
    let mut s = c.open_control("joint0", pb::FeedbackSource::Inductance, Some((0.0, 0.1)), "hold under load").await.expect("opens");

    let heavy = {
        let c = c.clone();
        tokio::spawn(async move {
            let fit = {
                let mut cal = c.calibrations();
                async move {
                    let req = pb::FitCalibrationRequest {
                        joint: "joint0".into(),
                        run_ids: vec![train],
                        holdout_run_ids: vec![holdout],
                        ..Default::default()
                    };
                    cal.fit_calibration(req).await.map(tonic::Response::into_inner)
                }
            };
            let export = {
                let mut runs = c.runs();
                async move {
                    let req = pb::ExportRunRequest { run_id: train, format: pb::ExportFormat::Mcap as i32, ..Default::default() };
                    let mut stream = runs.export_run(req).await?.into_inner();
                    let (mut bytes, mut summary) = (0usize, None);
                    while let Some(m) = stream.message().await? {
                        bytes += m.data.len();
                        summary = m.summary.or(summary);
                    }
                    Ok::<_, tonic::Status>((bytes, summary))
                }
            };
            let re_estimate = {
                let mut runs = c.runs();
                async move {
                    runs.re_estimate(pb::ReEstimateRequest { run_id: train, calibration_version: 0 }).await.map(tonic::Response::into_inner)
                }
            };
            tokio::join!(fit, export, re_estimate)
        })
    };

    // Hold, feeding the deadman every 50 ms (a fifth of it), until the heavy
    // calls are done and half a second more; then finish.
    let (mut ticks, mut stale, mut done_at) = (0u64, 0u64, None::<Instant>);
    let mut beat = tokio::time::interval(Duration::from_millis(50));
    let mut heavy = Some(heavy);
    let mut results = None;
    let deadline = Instant::now() + Duration::from_secs(600);
    let ended = loop {
        assert!(Instant::now() < deadline, "the heavy calls took over 10 minutes");
        tokio::select! {
            _ = beat.tick() => {
                let _ = s.heartbeat().await;
                if done_at.is_some_and(|t| t.elapsed() > Duration::from_millis(500)) {
                    s.finish().await.expect("finish");
                    done_at = None;
                }
            }
            r = async { heavy.as_mut().expect("polled only while running").await }, if heavy.is_some() => {
                heavy = None;
                results = Some(r.expect("the heavy calls' task"));
                done_at = Some(Instant::now());
            }
            ev = s.next() => match ev.expect("the session's stream").expect("not ended without a message") {
                pb::control_response::Event::Tick(t) => {
                    ticks += 1;
                    stale += u64::from(t.flags.contains(&(pb::ControlFlag::StaleSample as i32)));
                }
                pb::control_response::Event::Ended(e) => break e,
                _ => {}
            },
        }
    };
    drop(_burners);
    assert_eq!(ended.reason(), pb::SessionEndReason::Finished, "the hold ended as {:?}: {}", ended.reason(), ended.detail);
    let (fit, export, re_estimate) = results.expect("the heavy calls finished before the session ended");
    assert_eq!(stale, 0, "{stale} of {ticks} ticks had a stale sample");
    assert!(ticks > 100, "{ticks} ticks");
    let j = c.clone().get_joint("joint0").await.expect("the joint");
    assert_eq!(j.watchdog_trips, 0, "the bridge's watchdog fired");
    let fit = fit.expect("the fit");
    assert_eq!(fit.report.as_ref().map(|r| (r.fit_samples, r.holdout_samples)), Some((TRAIN as u64, HOLDOUT as u64)));
    let (bytes, summary) = export.expect("the export");
    assert!(summary.is_some_and(|s| s.samples == TRAIN as u64 && s.bytes == bytes as u64), "{bytes} bytes");
    assert_eq!(re_estimate.expect("the re-estimate").samples, TRAIN as i64);
}
