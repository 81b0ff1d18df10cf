//! The per-joint pipeline without gRPC: a calibration swapped mid-stream
//! takes effect between two samples and drops nothing.

use std::time::Duration;

use bellows_model::estimator::JointCalibration;
use bellows_server::config::{DeviceSource, JointConfig};
use bellows_server::joint::{ActiveCalibration, JointRuntime, PoseEvent};
use tokio_util::sync::CancellationToken;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn calibration_hot_swap_keeps_the_stream_whole() {
    let cancel = CancellationToken::new();
    let cfg = JointConfig::new("joint0", DeviceSource::Mock { payload_kg: 0.0 });
    let rt = JointRuntime::start(cfg.clone(), None, 1, Duration::from_secs(5), None, bellows_device::clock::real(), cancel.clone())
        .expect("starts");
    let (cal, _) = JointCalibration::from_model(&cfg.geometry).expect("model calibration");
    let mut events = rt.subscribe();
    // Wait for poses.
    let first = loop {
        match tokio::time::timeout(Duration::from_secs(15), events.recv()).await.expect("poses arrive").expect("open") {
            PoseEvent::Pose(p) => break p.sequence,
            PoseEvent::Gap { .. } => {}
        }
    };
    // The newest sequence published before the swap: the sample in the
    // pipeline's hands at the swap may keep the old version, the one after
    // it may not. Counted in samples, not time, so a busy machine, which
    // queues more of them in the subscriber meanwhile, changes nothing.
    let published = rt.last_sequence();
    rt.set_calibration(ActiveCalibration {
        version: 2,
        model_default: false,
        calibration: std::sync::Arc::new(cal),
        channel_order: [0, 1, 2, 3],
    });
    let mut last = first;
    let mut swapped_at = None;
    for _ in 0..400 {
        match tokio::time::timeout(Duration::from_secs(5), events.recv()).await.expect("no stall").expect("not lagged") {
            PoseEvent::Pose(p) => {
                assert_eq!(p.sequence, last + 1, "no pose lost across the swap");
                last = p.sequence;
                if p.calibration == 2 {
                    swapped_at.get_or_insert(p.sequence);
                    assert!(!p.quality.as_ref().expect("quality").model_default_calibration);
                } else {
                    assert!(swapped_at.is_none(), "no pose goes back to the old version");
                }
            }
            PoseEvent::Gap { reason, .. } => panic!("unexpected gap: {reason}"),
        }
    }
    assert!(
        swapped_at.is_some_and(|s| s <= published + 2),
        "the new calibration applies to the next sample the pipeline takes: swapped at {swapped_at:?}, {published} published before"
    );
    cancel.cancel();
}
