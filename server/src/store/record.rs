//! The packed form of one sample in a block (format 1).
//!
//! Fixed 186 bytes, little-endian, in this order:
//! sequence u64, acquired_us i64, status u16, raw u32×4, quality u16×4,
//! inductance_h f64×4, bends f64×4 (u_a, v_a, u_b, v_b), setpoint f64×2
//! (u, v), pressures_pa f64×4, imu f64×4 (quaternion x, y, z, w).
//! A value that does not exist (a flagged channel, no controller, no IMU)
//! is NaN. Raw data is always kept, so any run can be re-estimated.

/// Format number stored with each block.
pub const FORMAT: i64 = 1;
/// Bytes per record.
pub const LEN: usize = 8 + 8 + 2 + 16 + 8 + 32 + 32 + 16 + 32 + 32;

/// One sample as stored.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SampleRecord {
    /// The joint's sequence number.
    pub sequence: u64,
    /// Acquisition time, µs since 1970.
    pub acquired_us: i64,
    /// STATUS register.
    pub status: u16,
    /// Raw DATA words.
    pub raw: [u32; 4],
    /// Per-channel quality bits.
    pub quality: [u16; 4],
    /// Inductances, henries (NaN when flagged).
    pub inductance_h: [f64; 4],
    /// Estimate: u_a, v_a, u_b, v_b, radians (NaN when none).
    pub bends_rad: [f64; 4],
    /// Setpoint (u, v), radians, when controlled.
    pub setpoint_rad: [f64; 2],
    /// Commanded pressures, pascals, when controlled.
    pub pressures_pa: [f64; 4],
    /// IMU quaternion (x, y, z, w), when an IMU is attached.
    pub imu: [f64; 4],
}

impl SampleRecord {
    /// Appends the packed record.
    pub fn encode(&self, out: &mut Vec<u8>) {
        out.extend_from_slice(&self.sequence.to_le_bytes());
        out.extend_from_slice(&self.acquired_us.to_le_bytes());
        out.extend_from_slice(&self.status.to_le_bytes());
        self.raw.iter().for_each(|v| out.extend_from_slice(&v.to_le_bytes()));
        self.quality.iter().for_each(|v| out.extend_from_slice(&v.to_le_bytes()));
        for group in [&self.inductance_h[..], &self.bends_rad[..], &self.setpoint_rad[..], &self.pressures_pa[..], &self.imu[..]] {
            group.iter().for_each(|v| out.extend_from_slice(&v.to_le_bytes()));
        }
    }

    /// Decodes one record; `None` if `b` is not exactly [`LEN`] bytes.
    pub fn decode(b: &[u8]) -> Option<Self> {
        if b.len() != LEN {
            return None;
        }
        let mut at = 0;
        let mut take = |n: usize| {
            let s = &b[at..at + n];
            at += n;
            s
        };
        let u64_ = |s: &[u8]| u64::from_le_bytes(s.try_into().unwrap_or([0; 8]));
        let f64_ = |s: &[u8]| f64::from_le_bytes(s.try_into().unwrap_or([0; 8]));
        let sequence = u64_(take(8));
        let acquired_us = u64_(take(8)) as i64;
        let status = u16::from_le_bytes(take(2).try_into().unwrap_or([0; 2]));
        let mut raw = [0u32; 4];
        for r in &mut raw {
            *r = u32::from_le_bytes(take(4).try_into().unwrap_or([0; 4]));
        }
        let mut quality = [0u16; 4];
        for q in &mut quality {
            *q = u16::from_le_bytes(take(2).try_into().unwrap_or([0; 2]));
        }
        let mut f = |n: usize| (0..n).map(|_| f64_(take(8))).collect::<Vec<f64>>();
        let l = f(4);
        let bends = f(4);
        let sp = f(2);
        let p = f(4);
        let imu = f(4);
        Some(SampleRecord {
            sequence,
            acquired_us,
            status,
            raw,
            quality,
            inductance_h: [l[0], l[1], l[2], l[3]],
            bends_rad: [bends[0], bends[1], bends[2], bends[3]],
            setpoint_rad: [sp[0], sp[1]],
            pressures_pa: [p[0], p[1], p[2], p[3]],
            imu: [imu[0], imu[1], imu[2], imu[3]],
        })
    }
}

/// The rotation an IMU quaternion (x, y, z, w) stands for; `None` when any
/// component is not finite (no IMU reading).
pub fn imu_rotation(q: [f64; 4]) -> Option<nalgebra::Rotation3<f64>> {
    if !q.iter().all(|v| v.is_finite()) {
        return None;
    }
    let [x, y, z, w] = q;
    Some(nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(w, x, y, z)).to_rotation_matrix())
}

impl SampleRecord {
    /// The IMU's tip rotation, if the sample carries a reading.
    pub fn imu_rotation(&self) -> Option<nalgebra::Rotation3<f64>> {
        imu_rotation(self.imu)
    }

    /// The joint pose of the stored estimate (cable length `h_m`), if the sample had one.
    pub fn pose(&self, h_m: f64) -> Option<bellows_model::kinematics::JointPose> {
        let [ua, va, ub, vb] = self.bends_rad;
        bellows_model::kinematics::JointPose::from_halves(
            bellows_model::kinematics::Bend { u_rad: ub, v_rad: vb },
            bellows_model::kinematics::Bend { u_rad: ua, v_rad: va },
            h_m,
        )
        .ok()
    }
}

/// Splits a block's blob into records; a blob of the wrong size yields nothing past the damage.
pub fn decode_block(data: &[u8]) -> impl Iterator<Item = SampleRecord> + '_ {
    data.chunks_exact(LEN).filter_map(SampleRecord::decode)
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    proptest! {
        #[test]
        fn records_round_trip(seq in any::<u64>(), t in any::<i64>(), st in any::<u16>(), raw in any::<[u32; 4]>(), q in any::<[u16; 4]>(), l in any::<[f64; 4]>()) {
            let r = SampleRecord { sequence: seq, acquired_us: t, status: st, raw, quality: q, inductance_h: l, bends_rad: [0.1, -0.2, f64::NAN, 0.0], setpoint_rad: [f64::NAN; 2], pressures_pa: [2e5; 4], imu: [0.0, 0.0, 0.0, 1.0] };
            let mut b = Vec::new();
            r.encode(&mut b);
            prop_assert_eq!(b.len(), LEN);
            let back = SampleRecord::decode(&b).expect("exact length");
            // Compare bit patterns so that NaNs compare equal.
            let bits = |x: &SampleRecord| { let mut v = Vec::new(); x.encode(&mut v); v };
            prop_assert_eq!(bits(&back), b);
        }
    }

    #[test]
    fn wrong_lengths_decode_to_nothing() {
        assert!(SampleRecord::decode(&[0u8; LEN - 1]).is_none());
        assert_eq!(decode_block(&[0u8; LEN * 2 + 5]).count(), 2);
    }
}
