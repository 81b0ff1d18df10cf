//! The server on a clock the test moves: what only needs time to pass
//! takes as long as the work, and a busy machine cannot make it fail.

use std::time::Duration;

use bellows_client::ControlSession;
use bellows_e2e::virtual_time::VirtualTime;
use bellows_proto::v1 as pb;
use bellows_proto::v1::control_response::Event;
use bellows_server::config::Config;

/// A server on the simulated joint, on `vt`'s clock, that has made a pose.
async fn on_the_clock(vt: &VirtualTime) -> (bellows_e2e::TestServer, bellows_client::Client) {
    vt.serving(Config::default_mock()).await
}

/// The next event of `s` if one has arrived, without waiting; `None` too
/// once the stream has ended (with the status that follows SessionEnded).
async fn next_now(s: &mut ControlSession) -> Option<Event> {
    tokio::time::timeout(Duration::ZERO, s.next()).await.ok().and_then(Result::ok).flatten()
}

fn seconds(t: Option<&prost_types::Timestamp>) -> f64 {
    t.map_or(f64::NAN, |t| t.seconds as f64 + f64::from(t.nanos) * 1e-9)
}

fn seconds_of(d: Option<&prost_types::Duration>) -> f64 {
    d.map_or(f64::NAN, |d| d.seconds as f64 + f64::from(d.nanos) * 1e-9)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_deadman_ends_a_silent_session_at_the_first_tick_past_its_limit() {
    let vt = VirtualTime::new();
    let (server, c) = on_the_clock(&vt).await;
    let settings = c.controller_config("joint0").await.expect("the controller's settings");
    let deadman_s = seconds_of(settings.deadman.as_ref());
    let period_s = seconds_of(settings.loop_period.as_ref());
    let mut s =
        vt.while_running(Duration::from_secs(5), c.open_control("joint0", pb::FeedbackSource::Imu, None, "deadman")).await.expect("opens");
    // Silence from here. Every tick carries its time on the server's clock.
    let mut ticks = Vec::new();
    let limit = vt.elapsed() + Duration::from_secs(2);
    let end = 'wait: loop {
        while let Some(ev) = next_now(&mut s).await {
            match ev {
                Event::Tick(t) => ticks.push(seconds(t.time.as_ref())),
                Event::Ended(e) => break 'wait e,
                _ => {}
            }
        }
        assert!(vt.elapsed() < limit, "no deadman within 2 s of clock time");
        vt.run_for(Duration::from_millis(1)).await;
    };
    assert_eq!(end.reason(), pb::SessionEndReason::Deadman, "{end:?}");
    assert!(end.detail.contains("the client sent nothing"), "on a clock moved in steps the server never stalls: {}", end.detail);
    // The first tick is one period after the session opened, and the one
    // that ends it, unpublished, one period after the last: the first at
    // which the silence exceeded the deadman.
    let (first, last) = (ticks[0], *ticks.last().expect("ticks"));
    let silent = last - first + 2.0 * period_s;
    assert!(
        silent > deadman_s && silent <= deadman_s + period_s + 1e-6,
        "{} ticks over {silent:.4} s for a {deadman_s} s deadman",
        ticks.len()
    );
    server.stop().await.expect("clean stop");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn shutdown_closes_a_client_that_reads_nothing_once_the_drain_is_over() {
    let vt = VirtualTime::new();
    let (server, _c) = on_the_clock(&vt).await;
    // A 1 KiB stream window: a few poses fill it, and then hyper stops polling the stream.
    let channel = tonic::transport::Endpoint::from_shared(server.url())
        .expect("url")
        .initial_stream_window_size(Some(1024))
        .connect()
        .await
        .expect("connects");
    let mut raw = pb::joint_service_client::JointServiceClient::new(channel);
    let _stuck = raw.stream_pose(pb::StreamPoseRequest { joint: "joint0".into(), ..Default::default() }).await.expect("opens");
    vt.run_for(Duration::from_millis(300)).await;
    server.shutdown.cancel();
    // Just short of the drain the server still waits for the stream to end.
    vt.run_for(bellows_server::DRAIN - Duration::from_millis(50)).await;
    assert!(!server.task.is_finished(), "the server gave up on its clients before the drain was over");
    let task = server.task;
    vt.until(Duration::from_secs(30), Duration::from_millis(5), "the server exits", || {
        let done = task.is_finished();
        async move { done.then_some(()) }
    })
    .await;
    task.await.expect("joins").expect("run returns Ok");
}

/// On the clock: a bridge unplugged for a second leaves its pose stream one
/// gap, which says the device reconnected, and the stream goes on after it
/// in order. The outage is the mock's second, not the machine's: the poses
/// either side of the gap are at least that far apart on the clock.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_unplugged_bridge_leaves_its_stream_one_gap_and_the_stream_goes_on() {
    use bellows_client::{StreamItem, StreamOptions, stream_item};
    use bellows_device::mock::{Control, MockDevice, MockOptions};
    use bellows_server::config::{DeviceSource, JointConfig};
    let vt = VirtualTime::new();
    let dir = bellows_e2e::scratch_dir("vt-unplug");
    let mock = MockDevice::spawn(MockOptions { link: Some(dir.join("bridge")), clock: Some(vt.shared()), ..Default::default() })
        .expect("the mock starts");
    let mut cfg = Config::default_mock();
    cfg.joints = vec![JointConfig::new("arm", DeviceSource::Serial(mock.link_path().to_path_buf()))];
    let (server, mut c) = vt.serving(cfg).await;
    let mut s = vt.while_running(Duration::from_secs(5), c.stream_pose("arm", StreamOptions::default(), None)).await.expect("a stream");
    // What the stream has delivered, moving the clock until `enough` says so.
    let mut items = Vec::new();
    let mut take = async |items: &mut Vec<StreamItem>, limit: Duration, enough: &dyn Fn(&[StreamItem]) -> bool| {
        let end = vt.elapsed() + limit;
        while !enough(items) {
            while let Ok(Ok(Some(m))) = tokio::time::timeout(Duration::ZERO, s.message()).await {
                items.extend(stream_item(m));
            }
            assert!(vt.elapsed() < end, "not within {limit:?} of clock time: {} items", items.len());
            vt.run_for(Duration::from_millis(1)).await;
        }
    };
    take(&mut items, Duration::from_secs(5), &|i| i.len() >= 20).await;
    mock.control(Control::Disconnect(1.0));
    let poses_after_gap = |i: &[StreamItem]| {
        i.iter().skip_while(|x| !matches!(x, StreamItem::Gap { .. })).filter(|x| matches!(x, StreamItem::Pose(..))).count()
    };
    take(&mut items, Duration::from_secs(10), &|i| poses_after_gap(i) >= 20).await;
    let gaps: Vec<usize> = items.iter().enumerate().filter(|(_, x)| matches!(x, StreamItem::Gap { .. })).map(|(i, _)| i).collect();
    assert_eq!(gaps.len(), 1, "one gap: {:?}", gaps.iter().map(|&i| &items[i]).collect::<Vec<_>>());
    let StreamItem::Gap { first, last, reason } = &items[gaps[0]] else { unreachable!("the index of a gap") };
    assert!(reason.contains("reconnected"), "{reason}");
    let pose = |x: &StreamItem| match x {
        StreamItem::Pose(p) => Some((p.sequence, p.acquired_time)),
        StreamItem::Gap { .. } => None,
    };
    let before: Vec<_> = items[..gaps[0]].iter().filter_map(pose).collect();
    let after: Vec<_> = items[gaps[0] + 1..].iter().filter_map(pose).collect();
    for w in before.windows(2).chain(after.windows(2)) {
        assert_eq!(w[1].0, w[0].0 + 1, "in order either side of the gap");
    }
    let (last_before, first_after) = (before.last().expect("poses before"), after[0]);
    assert!(*first <= last_before.0 + 1 && first_after.0 > *last, "the gap {first}..{last} covers what is missing");
    let apart = first_after.1.zip(last_before.1).and_then(|(a, b)| a.duration_since(b).ok()).expect("acquired times");
    assert!(apart >= Duration::from_secs(1), "the outage on the clock was {apart:?}");
    drop(mock);
    server.stop().await.expect("clean stop");
}
