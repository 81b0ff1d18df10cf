//! The packed form of one sample in a block.
//!
//! **Format 3** (written now), fixed 264 bytes, little-endian, in this order:
//! sequence u64, acquired_us i64, status u16, raw u32×4, quality u16×4,
//! inductance_h f64×4, bends f64×4 (u_a, v_a, u_b, v_b), setpoint f64×2
//! (u, v), pressures_pa f64×4 (commanded), imu f64×4 (quaternion x, y, z, w),
//! then frequency_hz f64×4, pressures_ack_pa f64×4 (acknowledged by the
//! bridge), calibration_version u32 (0: the model default), pose_flags u16
//! ([`pose_flags`]), then host_us i64 (when the host judged the sample).
//!
//! **Format 2** is the first 256 bytes of that; read, its host time is its
//! acquired time. **Format 1** is the first 186 bytes; read, its later
//! fields are absent (NaN, and [`pose_flags::UNKNOWN`]).
//!
//! A value that does not exist (a rejected channel, no command, no IMU) is
//! NaN. Raw data is always kept, so any run can be re-estimated.

/// Format number written with each block.
pub const FORMAT: i64 = 3;
/// Bytes per record of format 1.
pub const LEN_V1: usize = 8 + 8 + 2 + 16 + 8 + 32 + 32 + 16 + 32 + 32;
/// Bytes per record of format 2.
pub const LEN_V2: usize = LEN_V1 + 32 + 32 + 4 + 2;
/// Bytes per record of the format written now.
pub const LEN: usize = LEN_V2 + 8;

/// Bytes per record of `format`; `None` for a format this build does not know.
pub fn record_len(format: i64) -> Option<usize> {
    match format {
        1 => Some(LEN_V1),
        2 => Some(LEN_V2),
        3 => Some(LEN),
        _ => None,
    }
}

/// Bits of [`SampleRecord::pose_flags`]: the pose's quality as the pipeline judged it.
pub mod pose_flags {
    /// No flag of any kind (PoseQuality.ok).
    pub const OK: u16 = 1 << 0;
    /// The pose may be used (PoseQuality.valid).
    pub const VALID: u16 = 1 << 1;
    /// The estimate repeats the last good one (a channel could not be used).
    pub const HELD: u16 = 1 << 2;
    /// An input lay outside the calibrated range.
    pub const OUTSIDE_CALIBRATED_RANGE: u16 = 1 << 3;
    /// The joint ran on the model-generated calibration.
    pub const MODEL_DEFAULT_CALIBRATION: u16 = 1 << 4;
    /// The sample has an estimate at all (bends are meaningful).
    pub const ESTIMATED: u16 = 1 << 5;
    /// The calibration could not turn the inductances into bends (the pose is held).
    pub const ESTIMATE_FAILED: u16 = 1 << 6;
    /// Recorded before the flags were (format 1): nothing is known.
    pub const UNKNOWN: u16 = 1 << 15;
}

/// One sample as stored.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SampleRecord {
    /// The joint's sequence number.
    pub sequence: u64,
    /// Acquisition time, µs since 1970.
    pub acquired_us: i64,
    /// When the host judged the sample (made its estimate), µs since 1970.
    pub host_us: i64,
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
    /// Sensor frequencies, hertz (NaN when rejected).
    pub frequency_hz: [f64; 4],
    /// Pressures the bridge acknowledged, pascals (NaN when unknown).
    pub pressures_ack_pa: [f64; 4],
    /// The calibration version the estimate was made with (0: the model default).
    pub calibration_version: u32,
    /// [`pose_flags`].
    pub pose_flags: u16,
}

impl SampleRecord {
    /// Appends the packed record.
    pub fn encode(&self, out: &mut Vec<u8>) {
        out.extend_from_slice(&self.sequence.to_le_bytes());
        out.extend_from_slice(&self.acquired_us.to_le_bytes());
        out.extend_from_slice(&self.status.to_le_bytes());
        self.raw.iter().for_each(|v| out.extend_from_slice(&v.to_le_bytes()));
        self.quality.iter().for_each(|v| out.extend_from_slice(&v.to_le_bytes()));
        for group in [
            &self.inductance_h[..],
            &self.bends_rad[..],
            &self.setpoint_rad[..],
            &self.pressures_pa[..],
            &self.imu[..],
            &self.frequency_hz[..],
            &self.pressures_ack_pa[..],
        ] {
            group.iter().for_each(|v| out.extend_from_slice(&v.to_le_bytes()));
        }
        out.extend_from_slice(&self.calibration_version.to_le_bytes());
        out.extend_from_slice(&self.pose_flags.to_le_bytes());
        out.extend_from_slice(&self.host_us.to_le_bytes());
    }

    /// Decodes one record of the format written now; `None` if `b` is not exactly [`LEN`] bytes.
    pub fn decode(b: &[u8]) -> Option<Self> {
        Self::decode_format(b, FORMAT)
    }

    /// Decodes one record of `format`; `None` for an unknown format or a wrong length.
    pub fn decode_format(b: &[u8], format: i64) -> Option<Self> {
        if record_len(format) != Some(b.len()) {
            return None;
        }
        // Fixed offsets, read straight into arrays: a run's read decodes
        // every record, so nothing here allocates.
        let mut at = 0;
        let mut take = |n: usize| {
            let s = &b[at..at + n];
            at += n;
            s
        };
        fn arr<const N: usize>(s: &[u8]) -> [u8; N] {
            s.try_into().unwrap_or([0; N])
        }
        let sequence = u64::from_le_bytes(arr(take(8)));
        let acquired_us = i64::from_le_bytes(arr(take(8)));
        let status = u16::from_le_bytes(arr(take(2)));
        let raw: [u32; 4] = std::array::from_fn(|_| u32::from_le_bytes(arr(take(4))));
        let quality: [u16; 4] = std::array::from_fn(|_| u16::from_le_bytes(arr(take(2))));
        let mut f = || f64::from_le_bytes(arr(take(8)));
        let inductance_h: [f64; 4] = std::array::from_fn(|_| f());
        let bends_rad: [f64; 4] = std::array::from_fn(|_| f());
        let setpoint_rad: [f64; 2] = std::array::from_fn(|_| f());
        let pressures_pa: [f64; 4] = std::array::from_fn(|_| f());
        let imu: [f64; 4] = std::array::from_fn(|_| f());
        let (frequency_hz, pressures_ack_pa): ([f64; 4], [f64; 4]) =
            if format >= 2 { (std::array::from_fn(|_| f()), std::array::from_fn(|_| f())) } else { ([f64::NAN; 4], [f64::NAN; 4]) };
        let (calibration_version, pose_flags) =
            if format >= 2 { (u32::from_le_bytes(arr(take(4))), u16::from_le_bytes(arr(take(2)))) } else { (0, pose_flags::UNKNOWN) };
        let host_us = if format >= 3 { i64::from_le_bytes(arr(take(8))) } else { acquired_us };
        Some(SampleRecord {
            sequence,
            acquired_us,
            host_us,
            status,
            raw,
            quality,
            inductance_h,
            bends_rad,
            setpoint_rad,
            pressures_pa,
            imu,
            frequency_hz,
            pressures_ack_pa,
            calibration_version,
            pose_flags,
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
    /// One of the [`pose_flags`] as the pipeline recorded it; `None` for a
    /// format-1 record, which kept none.
    pub fn pose_flag(&self, bit: u16) -> Option<bool> {
        (self.pose_flags & pose_flags::UNKNOWN == 0).then_some(self.pose_flags & bit != 0)
    }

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

/// Splits a block's blob of `format` into records; a blob of the wrong size
/// yields nothing past the damage, and an unknown format nothing at all.
pub fn decode_block(data: &[u8], format: i64) -> impl Iterator<Item = SampleRecord> + '_ {
    let len = record_len(format).unwrap_or(usize::MAX);
    data.chunks_exact(len).filter_map(move |b| SampleRecord::decode_format(b, format))
}

/// A plain, valid sample of sequence `seq`, 1 ms apart from the next: what
/// the store's tests write.
pub fn example(seq: u64) -> SampleRecord {
    SampleRecord {
        sequence: seq,
        acquired_us: 1_000_000 + seq as i64 * 1000,
        host_us: 1_000_000 + seq as i64 * 1000 + 300,
        status: 0x4F,
        raw: [seq as u32; 4],
        quality: [0; 4],
        inductance_h: [1.2e-5; 4],
        bends_rad: [0.1, 0.2, 0.3, 0.4],
        setpoint_rad: [f64::NAN; 2],
        pressures_pa: [f64::NAN; 4],
        imu: [f64::NAN; 4],
        frequency_hz: [4.6e6; 4],
        pressures_ack_pa: [f64::NAN; 4],
        calibration_version: 0,
        pose_flags: pose_flags::VALID,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    proptest! {
        #[test]
        fn records_round_trip(seq in any::<u64>(), t in any::<i64>(), st in any::<u16>(), raw in any::<[u32; 4]>(), q in any::<[u16; 4]>(), l in any::<[f64; 4]>()) {
            let r = SampleRecord {
                sequence: seq, acquired_us: t, host_us: t.wrapping_add(900), status: st, raw, quality: q, inductance_h: l, bends_rad: [0.1, -0.2, f64::NAN, 0.0],
                setpoint_rad: [f64::NAN; 2], pressures_pa: [2e5; 4], imu: [0.0, 0.0, 0.0, 1.0], frequency_hz: [4.6e6, f64::NAN, 4.5e6, 4.4e6],
                pressures_ack_pa: [f64::NAN; 4], calibration_version: 7, pose_flags: pose_flags::VALID | pose_flags::ESTIMATED,
            };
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
    fn wrong_lengths_and_unknown_formats_decode_to_nothing() {
        assert!(SampleRecord::decode(&[0u8; LEN - 1]).is_none());
        assert_eq!(decode_block(&[0u8; LEN * 2 + 5], FORMAT).count(), 2);
        assert_eq!(decode_block(&[0u8; LEN * 2], 9).count(), 0);
    }

    #[test]
    fn older_formats_read_with_their_later_fields_absent() {
        let r = SampleRecord {
            sequence: 5,
            acquired_us: 10,
            host_us: 11,
            status: 0x4F,
            raw: [1, 2, 3, 4],
            quality: [0; 4],
            inductance_h: [1.2e-5; 4],
            bends_rad: [0.1; 4],
            setpoint_rad: [f64::NAN; 2],
            pressures_pa: [f64::NAN; 4],
            imu: [f64::NAN; 4],
            frequency_hz: [4.6e6; 4],
            pressures_ack_pa: [2e5; 4],
            calibration_version: 3,
            pose_flags: pose_flags::OK,
        };
        let mut b = Vec::new();
        r.encode(&mut b);
        // Format 2 is the first 256 bytes: everything but the host's time.
        let two: Vec<SampleRecord> = decode_block(&b[..LEN_V2], 2).collect();
        assert_eq!((two.len(), two[0].host_us, two[0].calibration_version, two[0].pose_flags), (1, 10, 3, pose_flags::OK));
        // A format-1 record is the first 186 bytes.
        let old: Vec<u8> = b[..LEN_V1].iter().chain(&b[..LEN_V1]).copied().collect();
        let back: Vec<SampleRecord> = decode_block(&old, 1).collect();
        assert_eq!(back.len(), 2);
        assert_eq!((back[0].sequence, back[0].inductance_h), (5, [1.2e-5; 4]));
        assert!(back[0].frequency_hz.iter().chain(&back[0].pressures_ack_pa).all(|x| x.is_nan()));
        assert_eq!((back[0].calibration_version, back[0].pose_flags), (0, pose_flags::UNKNOWN));
    }
}
