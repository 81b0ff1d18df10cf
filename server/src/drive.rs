//! The LDC1614's drive current as a bring-up step (DS-A §8.1.5).
//!
//! IDRIVE sets the tank's oscillation amplitude, and changing it shifts the
//! output codes, so it is chosen once per joint and then left alone: by the
//! chip's own amplitude control with the coils at their farthest
//! ([`calibrate`], `bellows device calibrate-drive`), or by hand
//! (`bellows device config --idrive`). Either result is stored and written at
//! every connection. Before any is stored, the codes come from the coils'
//! expected parallel resistance ([`expected`]), not from a constant: the
//! model knows each circuit's inductance and wire resistance, and RP = L/(R·C).

use std::time::{Duration, Instant};

use bellows_device::ldc1614::drive::{idrive_for_rp, parallel_resistance_ohm, rp_for_idrive, settlecount_for_tank};
use bellows_model::design::design;
use bellows_proto::v1 as pb;
use tracing::info;

use crate::config::JointConfig;
use crate::error::ServerError;
use crate::joint::JointRuntime;
use crate::store::{DriveCalibration, DriveMethod, Store};

/// How near straight the joint must read before amplitude control runs: the
/// coils are then at their farthest from their neighbours (DS-A §8.1.5.2, step 1).
pub const STRAIGHT_TOLERANCE_RAD: f64 = 2.0 * std::f64::consts::PI / 180.0;

/// How long [`calibrate`] waits for the vented joint to straighten by default.
pub const DEFAULT_STRAIGHT_TIMEOUT: Duration = Duration::from_secs(30);

/// Longest wait a caller may ask for.
pub const MAX_STRAIGHT_TIMEOUT: Duration = Duration::from_secs(600);

/// The IDRIVE codes the joint's model predicts, and the RP each is for: the
/// straight joint's circuit inductance and wire resistance (`model::design`)
/// on each channel's tank capacitance.
pub fn expected(config: &JointConfig) -> Result<[(u16, f64); 4], ServerError> {
    let d = design(&config.geometry, 0.0, None)?;
    Ok(std::array::from_fn(|ch| {
        let rp = parallel_resistance_ohm(d.inductance_h, config.tank_capacitance_f[ch], d.resistance_ohm);
        (idrive_for_rp(rp), rp)
    }))
}

/// Each channel's SETTLECOUNT by DS-A eq. 10 for the joint's own tanks:
/// Q = R_P · √(C/L), from `rp_ohm` (a drive calibration's) or else the
/// model's coil resistance, at the tank's frequency with the joint straight.
pub fn settlecounts(config: &JointConfig, rp_ohm: Option<[f64; 4]>) -> Result<[u16; 4], ServerError> {
    let d = design(&config.geometry, 0.0, None)?;
    Ok(std::array::from_fn(|ch| {
        let c = config.tank_capacitance_f[ch];
        let rp = rp_ohm.map_or_else(|| parallel_resistance_ohm(d.inductance_h, c, d.resistance_ohm), |r| r[ch]);
        settlecount_for_tank(d.inductance_h, c, rp, config.ldc.f_ref_hz(ch))
    }))
}

/// The record of `idrive` made at `made_at_us` by `method`, with the RP each code implies.
pub fn record(idrive: [u16; 4], method: DriveMethod, made_at_us: i64) -> DriveCalibration {
    DriveCalibration { idrive, rp_ohm: idrive.map(rp_for_idrive), made_at_us, method }
}

/// The API's form.
pub fn to_proto(d: &DriveCalibration) -> pb::DriveCalibration {
    pb::DriveCalibration {
        idrive: d.idrive.iter().map(|&c| u32::from(c)).collect(),
        rp_ohm: d.rp_ohm.to_vec(),
        made_at: Some(crate::convert::timestamp_from_us(d.made_at_us)),
        method: d.method.as_str().to_string(),
    }
}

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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::{DeviceSource, JointConfig};

    #[test]
    fn the_default_codes_follow_the_coils_expected_rp_and_keep_the_amplitude_in_range() {
        let j = JointConfig::new("joint0", DeviceSource::Mock { payload_kg: 0.0 });
        let e = expected(&j).expect("the default geometry");
        for (code, rp) in e {
            let v = bellows_device::ldc1614::drive::amplitude_v(code, rp);
            assert!((1.2..=1.8).contains(&v), "code {code} on {rp:.0} Ω gives {v:.2} V");
        }
        // A lossier coil (twice the wire resistance) halves RP and needs more current.
        let mut lossy = j.clone();
        lossy.geometry.wire_resistance_ohm_per_m *= 2.0;
        let l = expected(&lossy).expect("valid");
        assert!((l[0].1 - e[0].1 / 2.0).abs() < 1e-6 * e[0].1);
        assert!(l[0].0 > e[0].0);
    }

    #[test]
    fn a_record_states_the_rp_each_code_implies() {
        let d = record([1, 2, 3, 4], DriveMethod::Manual, 946_684_800_000_000);
        for ch in 0..4 {
            let v = bellows_device::ldc1614::drive::amplitude_v(d.idrive[ch], d.rp_ohm[ch]);
            assert!((v - 1.5).abs() < 1e-9);
        }
        let p = to_proto(&d);
        assert_eq!((p.idrive, p.method.as_str()), (vec![1, 2, 3, 4], "manual"));
    }
}
