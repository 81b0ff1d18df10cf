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

use std::time::Duration;

use bellows_device::ldc1614::drive::{idrive_for_rp, parallel_resistance_ohm, rp_for_idrive, settlecount_for_tank};
use bellows_model::design::design;

use crate::config::JointConfig;
use crate::error::ServerError;
use crate::store::{DriveCalibration, DriveMethod};

/// How near straight the joint must read before amplitude control runs: the
/// coils are then at their farthest from their neighbours (DS-A §8.1.5.2, step 1).
pub const STRAIGHT_TOLERANCE_RAD: f64 = 2.0 * std::f64::consts::PI / 180.0;

/// How long [`crate::joint::drive::calibrate`] waits for the vented joint to straighten by default.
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
        let p = crate::convert::drive_to_proto(&d);
        assert_eq!((p.idrive, p.method.as_str()), (vec![1, 2, 3, 4], "manual"));
    }
}
