//! Drive-current calibration on a running joint: the lease, the vented
//! joint's wait to read straight, the chip's amplitude control and the
//! stored result. The codes' maths is [`crate::drive`]'s.

use std::time::{Duration, Instant};

use bellows_proto::v1 as pb;
use tracing::info;

use super::JointRuntime;
use crate::drive::{STRAIGHT_TOLERANCE_RAD, record};
use crate::error::ServerError;
use crate::store::{DriveCalibration, DriveMethod, Store};

/// Releases the control lease when the work that took it ends, however it ends.
pub(crate) struct LeaseGuard<'a> {
    pub(crate) j: &'a JointRuntime,
    pub(crate) session: u64,
}

impl Drop for LeaseGuard<'_> {
    fn drop(&mut self) {
        self.j.control().release(self.session);
    }
}

/// Calibrates `j`'s drive current: holds the control lease so that no session
/// can start meanwhile (and refuses if one holds it), vents the regulators,
/// waits up to `timeout` for the joint to read within
/// [`STRAIGHT_TOLERANCE_RAD`] of straight, runs the chip's amplitude control,
/// and stores the codes. Returns them with what said the joint was straight.
pub async fn calibrate(
    j: &JointRuntime,
    store: &Store,
    by: &str,
    timeout: Duration,
) -> Result<(DriveCalibration, Straightness), ServerError> {
    let name = &j.config().name;
    let lease = j.control().acquire(name, &format!("drive calibration by {by}"))?;
    let _guard = LeaseGuard { j, session: lease.session };
    j.link().set_pressures_pa([0.0; 4]).await?;
    j.control().set_commanded([0.0; 4]);
    info!(joint = %name, "drive calibration: regulators vented, waiting for the joint to read straight");
    let straight = wait_straight(j, timeout, &lease.cancel).await?;
    let codes = tokio::select! {
        r = j.link().calibrate_drive() => r?,
        () = lease.cancel.cancelled() => return Err(ServerError::FailedPrecondition("drive calibration stopped".into())),
    };
    let d = record(codes, DriveMethod::Auto, j.now_us());
    store.save_drive_calibration(name, &d, by).await?;
    j.set_drive_calibration(Some(d));
    j.record_event("drive_calibration", &format!("IDRIVE {codes:?} by amplitude control, straight by {straight:?}")).await;
    info!(joint = %name, idrive = ?codes, straight = ?straight, "drive current calibrated and stored");
    Ok((d, straight))
}

/// What told [`calibrate`] that the joint was straight.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Straightness {
    /// The pose from a measured calibration: the larger half-bend, radians.
    Pose(f64),
    /// The IMU, read as one section: its bend, radians. Used while the joint
    /// runs on the model-generated calibration, whose error on an
    /// uncalibrated joint (as-built coils) can exceed the tolerance by itself.
    Imu(f64),
    /// Neither is trustworthy (model calibration, no IMU): the vented joint's
    /// inductances stopped changing, i.e. it came to rest.
    Settled,
}

impl Straightness {
    /// "pose", "imu" or "settled".
    pub fn source(self) -> &'static str {
        match self {
            Straightness::Pose(_) => "pose",
            Straightness::Imu(_) => "imu",
            Straightness::Settled => "settled",
        }
    }

    /// The bend read, radians, where one was.
    pub fn bend_rad(self) -> Option<f64> {
        match self {
            Straightness::Pose(b) | Straightness::Imu(b) => Some(b),
            Straightness::Settled => None,
        }
    }
}

/// At rest: no inductance moved by more than this fraction over [`SETTLE_WINDOW`]
/// (a 1° bend moves them by about 1e-3).
const SETTLE_FRACTION: f64 = 2e-5;

/// The window over which the inductances must hold still.
const SETTLE_WINDOW: Duration = Duration::from_secs(1);

/// Waits until the joint reads straight (see [`Straightness`] for by what).
async fn wait_straight(
    j: &JointRuntime,
    timeout: Duration,
    cancel: &tokio_util::sync::CancellationToken,
) -> Result<Straightness, ServerError> {
    let clock = j.clock();
    let started = clock.now();
    let deadline = started + timeout;
    let mut latest = j.latest();
    let mut last_seen = "no valid pose arrived".to_string();
    let mut window: std::collections::VecDeque<(Instant, [f64; 4])> = std::collections::VecDeque::new();
    loop {
        let pose = latest.borrow_and_update().as_ref().map(|p| p.pose().clone());
        let measured = !j.calibration().model_default;
        let imu = j.feedback().as_ref().and_then(|f| f.imu);
        if let Some(p) = pose.filter(|p| p.quality.as_ref().is_some_and(|q| q.valid)) {
            let now = clock.now();
            if measured {
                let mag = |b: &Option<pb::Bend>| b.as_ref().map_or(f64::INFINITY, |b| b.u_rad.hypot(b.v_rad));
                let (prox, dist) = (mag(&p.proximal), mag(&p.distal));
                last_seen = format!("last valid pose: proximal {:.1}°, distal {:.1}°", prox.to_degrees(), dist.to_degrees());
                if prox.max(dist) <= STRAIGHT_TOLERANCE_RAD {
                    return Ok(Straightness::Pose(prox.max(dist)));
                }
            } else if let Some(b) = imu {
                let bend = b.theta_rad();
                last_seen = format!("the IMU read {:.1}° (the joint runs on the model calibration)", bend.to_degrees());
                if bend <= STRAIGHT_TOLERANCE_RAD {
                    return Ok(Straightness::Imu(bend));
                }
            } else if let Ok(l) = <[f64; 4]>::try_from(p.inductance_h.as_slice()) {
                // Four channels, so that every entry of the window has each one.
                window.push_back((now, l));
                while window.front().is_some_and(|(t, _)| now.duration_since(*t) > SETTLE_WINDOW) {
                    window.pop_front();
                }
                let spread = (0..4)
                    .map(|ch| {
                        let (lo, hi) =
                            window.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), (_, l)| (lo.min(l[ch]), hi.max(l[ch])));
                        (hi - lo) / hi.abs().max(f64::MIN_POSITIVE)
                    })
                    .fold(0.0, f64::max);
                last_seen =
                    format!("no measured calibration and no IMU; the inductances still moved by {spread:.1e} of their value in 1 s");
                let full = window.front().is_some_and(|(t, _)| now.duration_since(*t) >= SETTLE_WINDOW.mul_f64(0.9));
                if full && now.duration_since(started) >= SETTLE_WINDOW && spread <= SETTLE_FRACTION {
                    return Ok(Straightness::Settled);
                }
            }
        }
        let left = deadline.saturating_duration_since(clock.now());
        if left.is_zero() {
            return Err(ServerError::FailedPrecondition(format!(
                "joint {} did not read within {:.0}° of straight in {:.0} s with the regulators vented ({last_seen}); \
                 unload it, check the regulators, and try again",
                j.config().name,
                STRAIGHT_TOLERANCE_RAD.to_degrees(),
                timeout.as_secs_f64()
            )));
        }
        tokio::select! {
            r = latest.changed() => if r.is_err() {
                return Err(ServerError::Unavailable(format!("joint {} stopped", j.config().name)));
            },
            () = clock.sleep(left) => {}
            () = cancel.cancelled() => return Err(ServerError::FailedPrecondition("drive calibration stopped".into())),
        }
    }
}
