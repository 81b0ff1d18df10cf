//! Limits an adversarial test found missing, end to end.

use super::*;

/// The resident memory of process `pid`, bytes.
fn rss_bytes(pid: u32) -> u64 {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).expect("the process's status");
    let kb: u64 = status
        .lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.split_whitespace().next())
        .and_then(|v| v.parse().ok())
        .expect("VmRSS");
    kb * 1024
}

/// 400 pose streams resumed from sequence 1 of a recorded run, on 4
/// connections, never read: bellowsd's memory grows by under 200 MB, and
/// a live subscriber meanwhile gets every pose. Each stream holds at most a
/// page of the run log: streams that each held their whole backlog of
/// 5 000 poses would grow it by gigabytes.
///
/// Real time, with a reason: bellowsd runs as a process of its own, so
/// that its memory is its own, and the run log must hold a recording longer
/// than the in-memory ring, made by the simulated joint at its own rate
/// (about 9 s, 5 000 poses a stream).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn resumed_streams_that_are_never_read_hold_bounded_memory() {
    let dir = scratch_dir("resume-memory");
    let cfg = dir.join("bellowsd.toml");
    std::fs::write(&cfg, "ring_seconds = 1\n").expect("writes the config");
    let (bellowsd, url) = bellows_e2e::spawn_bellowsd(&dir, &[std::ffi::OsStr::new("--config"), cfg.as_os_str()]).await;
    let c = client(&url).await;
    bellows_e2e::first_pose(&c, "joint0", 30).await;
    let mut runs = c.runs();
    let run =
        runs.start_run(pb::StartRunRequest { joint: "joint0".into(), label: "long".into(), ..Default::default() }).await.expect("starts");
    let run = run.into_inner().run.expect("run").run_id;
    let epoch = c.clone().get_pose("joint0").await.expect("a pose").epoch;
    let start = c.clone().get_pose("joint0").await.expect("a pose").sequence;
    // The recording: the joint's own samples until 5 000 more are logged.
    eventually(120, || {
        let mut c = c.clone();
        async move { (c.get_pose("joint0").await.ok()?.sequence > start + 5_000).then_some(()) }
    })
    .await;
    let before = rss_bytes(bellowsd.id());
    // A live subscriber that reads everything.
    let live = {
        let mut c = c.clone();
        tokio::spawn(async move {
            let opts = StreamOptions { queue_depth: 10_000, ..Default::default() };
            let mut s = c.stream_pose("joint0", opts, None).await.expect("a live stream");
            let (mut last, mut n, mut missed) = (None::<u64>, 0u64, 0u64);
            let until = Instant::now() + Duration::from_secs(4);
            while Instant::now() < until {
                let m = tokio::time::timeout(Duration::from_secs(5), s.message()).await.expect("a pose in 5 s").expect("ok").expect("open");
                match stream_item(m) {
                    Some(StreamItem::Pose(p)) => {
                        missed += p.missed;
                        if let Some(l) = last {
                            assert_eq!(p.sequence, l + 1, "the live subscriber lost poses");
                        }
                        last = Some(p.sequence);
                        n += 1;
                    }
                    Some(StreamItem::Gap { first, last, reason }) => panic!("a gap {first}..{last} ({reason}) in the live stream"),
                    None => {}
                }
            }
            (n, missed)
        })
    };
    // 400 resumed streams on 4 connections, kept open and never read.
    let mut held = Vec::new();
    for _ in 0..4 {
        let conn = client(&url).await;
        for _ in 0..100 {
            let mut conn = conn.clone();
            held.push(conn.stream_pose("joint0", StreamOptions::default(), Some((epoch, 1))).await.expect("a resumed stream"));
        }
    }
    let (n, missed) = live.await.expect("the live subscriber");
    let grown = rss_bytes(bellowsd.id()).saturating_sub(before);
    eprintln!("bellowsd grew by {:.1} MB with {} unread resumed streams", grown as f64 / 1e6, held.len());
    assert!(grown < 200_000_000, "bellowsd grew by {:.0} MB", grown as f64 / 1e6);
    assert!(n > 1000 && missed == 0, "the live subscriber got {n} poses and missed {missed}");
    // The resumed streams still work: one read from the start of the run's samples.
    let first = tokio::time::timeout(Duration::from_secs(30), held[0].message()).await.expect("in time").expect("ok").expect("open");
    assert!(stream_item(first).is_some());
    drop(held);
    runs.stop_run(pb::StopRunRequest { run_id: run }).await.expect("stops");
}
