//! One judged sample: what the server concluded about one sample, made once,
//! from which every output is a conversion.
//!
//! [`judge`] makes it from a link sample as it arrives; [`JudgedSample::from_record`]
//! makes it again from the run log's record of that sample (a resumed
//! stream, a read, an export). The record keeps every input the
//! conversions need — the inductances, the estimate's bends, the channels'
//! quality bits and the judgement's [`pose_flags`](crate::store::record::pose_flags)
//! — so a live pose and the same pose replayed are equal field for field.
//! The outputs:
//! - [`JudgedSample::pose`]: the `bellows.v1.Pose` StreamPose sends;
//! - [`JudgedSample::record`]: what the run log stores;
//! - [`JudgedSample::feedback`]: what the controller reads;
//! - [`JudgedSample::snapshot`]: what the viewer draws;
//! - [`JudgedSample::row`]: a run's row and columns (reads and exports).
//!
//! Nothing here waits, locks or reads a clock: times and the pipeline's
//! state come in as arguments, so the judgement is tested without a task.

use std::sync::Arc;
use std::time::Instant;

use bellows_device::ldc1614::Quality;
use bellows_device::link::LinkSample;
use bellows_model::estimator::{Estimate, JointCalibration};
use bellows_model::kinematics::{Bend, JointPose};
use bellows_proto::v1 as pb;
use nalgebra::Vector3;

use crate::control::Feedback;
use crate::store::record::{SampleRecord, pose_flags as pf};

/// A calibration in use, with its version.
#[derive(Debug, Clone)]
pub struct ActiveCalibration {
    /// Version: 0 for the model-generated default, else the stored version.
    pub version: u32,
    /// True for the calibration generated from the model.
    pub model_default: bool,
    /// The polynomials.
    pub calibration: Arc<JointCalibration>,
    /// LDC1614 channel of each circuit, in the estimator's order [L1a, L2a, L3b, L4b].
    pub channel_order: [usize; 4],
}

/// How one LDC1614 channel stood in a sample.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ChannelVerdict {
    /// No flag.
    Good,
    /// A warning (amplitude, a set the bridge could not prove whole): used.
    Flagged,
    /// A flag that rejects the value: the estimate did not use it.
    Rejected,
}

impl ChannelVerdict {
    /// The verdict of a channel's quality bits.
    pub fn of(q: Quality) -> Self {
        if q.rejects() {
            ChannelVerdict::Rejected
        } else if q.is_ok() {
            ChannelVerdict::Good
        } else {
            ChannelVerdict::Flagged
        }
    }
}

/// What the judgement found about the pose, beside the channels' verdicts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct PoseJudgement {
    /// The sample has a pose at all (its own estimate, or a held one).
    pub estimated: bool,
    /// The pose repeats the last good one: a channel could not be used, or
    /// the estimate failed.
    pub held: bool,
    /// The calibration could not turn these inductances into bends.
    pub estimate_failed: bool,
    /// An input lay outside the calibrated range (a warning).
    pub outside_range: bool,
    /// The estimate was made with the model-generated calibration.
    pub model_default: bool,
    /// The record that this judgement was read from kept no flags (format 1):
    /// held and outside_range are then not known, and read as false.
    pub flags_unknown: bool,
}

impl PoseJudgement {
    /// The run log's [`pose_flags`](crate::store::record::pose_flags) of this
    /// judgement, with `valid` and `ok` as [`JudgedSample`] decided them.
    fn bits(&self, valid: bool, ok: bool) -> u16 {
        [
            (ok, pf::OK),
            (valid, pf::VALID),
            (self.held, pf::HELD),
            (self.outside_range, pf::OUTSIDE_CALIBRATED_RANGE),
            (self.model_default, pf::MODEL_DEFAULT_CALIBRATION),
            (self.estimated, pf::ESTIMATED),
            (self.estimate_failed, pf::ESTIMATE_FAILED),
        ]
        .into_iter()
        .filter(|(on, _)| *on)
        .fold(0, |bits, (_, bit)| bits | bit)
    }
}

/// The reason a failed estimate gives. The calibration's own error is in
/// the server's log; the reason is fixed so that a replayed pose says the same.
pub const ESTIMATE_FAILED: &str = "estimate failed: the calibration cannot turn these inductances into bends";

/// The reason a sample without any pose gives (no estimate, none held).
pub const NO_ESTIMATE: &str = "no estimate";

/// What a joint's samples are judged against besides the calibration.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct JointShape {
    /// The cable length, metres (the halves' arc length).
    pub h_m: f64,
    /// The length of the arm on the distal plate, if the joint has one, metres.
    pub arm_length_m: Option<f64>,
}

/// What the pipeline knows of a sample beside the link's reading of it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Observed {
    /// The joint's sequence number.
    pub sequence: u64,
    /// The stream epoch.
    pub epoch: u64,
    /// When the set was acquired, µs since 1970 (the bridge's time mapped to UTC).
    pub acquired_us: i64,
    /// When the host judged it, µs since 1970.
    pub host_us: i64,
    /// The IMU's quaternion (x, y, z, w) if a fresh reading exists, else NaN.
    pub imu: [f64; 4],
    /// The controller's setpoint (u, v), radians, while controlled, else NaN.
    pub setpoint_rad: [f64; 2],
    /// The pressures last commanded, from any source, pascals (NaN: none).
    pub pressures_pa: [f64; 4],
    /// The pressures the bridge acknowledged, pascals (NaN: none known).
    pub pressures_ack_pa: [f64; 4],
}

/// One sample with the server's judgement of it.
#[derive(Debug, Clone, PartialEq)]
pub struct JudgedSample {
    /// The values the run log keeps: sequence, times, raw words, quality,
    /// inductances, the estimate's bends, control, IMU and the flags.
    pub record: SampleRecord,
    /// The stream epoch (0 for a sample read from a run, which keeps none).
    pub epoch: u64,
    /// The pose (its own estimate, or the held last good one).
    pub pose: Option<JointPose>,
    /// Each channel's verdict, channel 0 to 3.
    pub channels: [ChannelVerdict; 4],
    /// The pose's flags.
    pub judgement: PoseJudgement,
    /// The calibration version the estimate was made with (0: the model default).
    pub calibration: u32,
    /// Why the pose may not be used; empty when it may.
    pub invalid_reasons: Vec<String>,
    /// The arm's length, for the arm tip's position.
    pub arm_length_m: Option<f64>,
}

/// Judges one sample from the link: estimates the pose with `cal`, holds
/// the last good estimate when a channel cannot be used or the estimate
/// fails, and decides the flags. `last_good` is the pipeline's memory of
/// the last estimate that was valid; it is updated here.
pub fn judge(
    s: &LinkSample,
    at: Observed,
    cal: &ActiveCalibration,
    shape: JointShape,
    last_good: &mut Option<Estimate>,
) -> (JudgedSample, Option<bellows_model::ModelError>) {
    let l = [0, 1, 2, 3].map(|c| s.channels[c].inductance_h);
    let mut judgement = PoseJudgement { model_default: cal.model_default, ..PoseJudgement::default() };
    let mut failure = None;
    // The estimator reads circuits; the calibration says which channel each is on.
    let circuits = cal.channel_order.map(|c| l[c.min(3)]);
    let estimate = match circuits {
        [Some(a), Some(b), Some(c), Some(d)] => match cal.calibration.estimate([a, b, c, d], shape.h_m) {
            Ok(e) => {
                // Whatever the calibration says, the pose must be one the joint can take.
                if bellows_model::plausibility::pose_invalid_reasons(&e.pose).is_empty() {
                    *last_good = Some(e.clone());
                }
                judgement.outside_range = !e.in_range;
                Some(e)
            }
            Err(err) => {
                judgement.held = true;
                judgement.estimate_failed = true;
                failure = Some(err);
                last_good.clone()
            }
        },
        _ => {
            judgement.held = true;
            last_good.clone()
        }
    };
    judgement.estimated = estimate.is_some();
    let pose = estimate.map(|e| e.pose);
    let bends = pose.as_ref().map_or([f64::NAN; 4], |p| [p.distal.u_rad, p.distal.v_rad, p.proximal.u_rad, p.proximal.v_rad]);
    let record = SampleRecord {
        sequence: at.sequence,
        acquired_us: at.acquired_us,
        host_us: at.host_us,
        status: s.status,
        raw: s.channels.map(|c| c.raw),
        quality: s.channels.map(|c| c.quality.0),
        inductance_h: l.map(|x| x.unwrap_or(f64::NAN)),
        bends_rad: bends,
        setpoint_rad: at.setpoint_rad,
        pressures_pa: at.pressures_pa,
        imu: at.imu,
        frequency_hz: s.channels.map(|c| c.frequency_hz.unwrap_or(f64::NAN)),
        pressures_ack_pa: at.pressures_ack_pa,
        calibration_version: cal.version,
        pose_flags: 0,
    };
    (JudgedSample::decide(record, at.epoch, pose, judgement, cal.version, shape.arm_length_m, None), failure)
}

/// What a stored record needs from its run to be judged again.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ReplayContext {
    /// The stream epoch to give the replayed poses (0 for a run read or exported).
    pub epoch: u64,
    /// The joint's shape when the run was recorded.
    pub shape: JointShape,
    /// The calibration version to name for records that do not carry one (format 1).
    pub fallback_calibration: u32,
}

impl JudgedSample {
    /// A stored sample as the pipeline judged it. Records of format 2 and
    /// later carry the judgement's flags, which are used as recorded; a
    /// format-1 record is judged again from its channels and bends.
    pub fn from_record(rec: SampleRecord, ctx: &ReplayContext) -> Self {
        let pose = rec.pose(ctx.shape.h_m);
        let known = rec.pose_flags & pf::UNKNOWN == 0;
        let flag = |bit| known && rec.pose_flags & bit != 0;
        let (calibration, model_default) = if known {
            (rec.calibration_version, flag(pf::MODEL_DEFAULT_CALIBRATION))
        } else {
            (ctx.fallback_calibration, ctx.fallback_calibration == 0)
        };
        let judgement = PoseJudgement {
            estimated: pose.is_some(),
            held: flag(pf::HELD),
            estimate_failed: flag(pf::ESTIMATE_FAILED),
            outside_range: flag(pf::OUTSIDE_CALIBRATED_RANGE),
            model_default,
            flags_unknown: !known,
        };
        // A valid pose has no reasons: the recorded bit spares the checks.
        let recorded_valid = known.then_some(rec.pose_flags & pf::VALID != 0);
        JudgedSample::decide(rec, ctx.epoch, pose, judgement, calibration, ctx.shape.arm_length_m, recorded_valid)
    }

    /// The reasons and the flags of a sample whose pose and judgement are
    /// known: the one place where validity is decided, live and replayed.
    fn decide(
        record: SampleRecord,
        epoch: u64,
        pose: Option<JointPose>,
        judgement: PoseJudgement,
        calibration: u32,
        arm_length_m: Option<f64>,
        recorded_valid: Option<bool>,
    ) -> Self {
        let channels = record.quality.map(|q| ChannelVerdict::of(Quality(q)));
        let invalid_reasons = if recorded_valid == Some(true) {
            Vec::new()
        } else {
            let mut reasons: Vec<String> = record.quality.iter().enumerate().filter_map(|(ch, q)| Quality(*q).rejection(ch)).collect();
            if judgement.estimate_failed {
                reasons.push(ESTIMATE_FAILED.into());
            }
            match &pose {
                Some(p) => reasons.extend(bellows_model::plausibility::pose_invalid_reasons(p)),
                None => reasons.push(NO_ESTIMATE.into()),
            }
            reasons
        };
        let mut s = JudgedSample { record, epoch, pose, channels, judgement, calibration, invalid_reasons, arm_length_m };
        if !judgement.flags_unknown {
            s.record.pose_flags = judgement.bits(s.valid(), s.ok());
        }
        s.record.calibration_version = calibration;
        s
    }

    /// PoseQuality.valid: nothing rejected, the estimate one the joint can
    /// take, and not a held one.
    pub fn valid(&self) -> bool {
        self.invalid_reasons.is_empty() && !self.judgement.held
    }

    /// No channel has any flag, warnings included.
    pub fn sensor_ok(&self) -> bool {
        self.channels.iter().all(|c| *c == ChannelVerdict::Good)
    }

    /// PoseQuality.ok: valid, and no flag of any kind (sensor warnings, the
    /// calibrated range, the model-default calibration).
    pub fn ok(&self) -> bool {
        self.sensor_ok() && !self.judgement.outside_range && !self.judgement.model_default && self.valid()
    }

    /// The IMU's reading as one section, if the sample has one.
    pub fn imu_bend(&self) -> Option<Bend> {
        imu_bend(self.record.imu)
    }

    /// The setpoint while the joint was controlled.
    pub fn setpoint(&self) -> Option<Bend> {
        let [u, v] = self.record.setpoint_rad;
        (u.is_finite() && v.is_finite()).then_some(Bend { u_rad: u, v_rad: v })
    }

    /// The pose StreamPose sends; `None` for a sample without any pose.
    pub fn pose(&self) -> Option<pb::Pose> {
        let pose = self.pose.as_ref()?;
        let r = &self.record;
        let q = pose.quaternion();
        let tip = pose.tip_position_m();
        let quality = pb::PoseQuality {
            ok: self.ok(),
            channel_flags: r
                .quality
                .iter()
                .map(|q| pb::ChannelFlags { flags: Quality(*q).names().into_iter().map(String::from).collect() })
                .collect(),
            outside_calibrated_range: self.judgement.outside_range,
            model_default_calibration: self.judgement.model_default,
            held: self.judgement.held,
            valid: self.valid(),
            invalid_reasons: self.invalid_reasons.clone(),
        };
        Some(pb::Pose {
            sequence: r.sequence,
            epoch: self.epoch,
            acquired_time: Some(timestamp_from_us(r.acquired_us)),
            host_time: Some(timestamp_from_us(r.host_us)),
            inductance_h: r.inductance_h.to_vec(),
            proximal: Some(bend(&pose.proximal)),
            distal: Some(bend(&pose.distal)),
            overall: Some(bend(&pose.overall)),
            twist_rad: pose.twist_rad(),
            orientation: Some(pb::Quaternion { x: q.i, y: q.j, z: q.k, w: q.w }),
            tip_position_m: Some(vec3(&tip)),
            lateral_displacement_x_m: tip.x,
            lateral_displacement_y_m: tip.y,
            arm_tip_position_m: self.arm_length_m.map(|a| vec3(&pose.arm_tip_m(a))),
            calibration: self.calibration,
            quality: Some(quality),
            imu: self.imu_bend().as_ref().map(bend),
        })
    }

    /// What the controller reads; `received` is when the sample's frame
    /// arrived (the controller's age limit runs on it).
    pub fn feedback(&self, received: Instant) -> Feedback {
        let valid = self.valid();
        Feedback {
            sequence: self.record.sequence,
            received,
            estimate: if valid { self.pose.as_ref().map(|p| p.overall) } else { None },
            valid,
            in_range: self.judgement.estimated && !self.judgement.outside_range,
            imu: self.imu_bend(),
        }
    }

    /// What the viewer draws, at `time_ns`; `None` for a sample without any pose.
    pub fn snapshot(&self, time_ns: u64) -> Option<bellows_viz::Snapshot> {
        let pose = self.pose.as_ref()?;
        let channel = |v: ChannelVerdict| match v {
            ChannelVerdict::Good => bellows_viz::ChannelQuality::Good,
            ChannelVerdict::Flagged => bellows_viz::ChannelQuality::Flagged,
            ChannelVerdict::Rejected => bellows_viz::ChannelQuality::Rejected,
        };
        Some(bellows_viz::Snapshot {
            time_ns,
            proximal: pose.proximal,
            distal: pose.distal,
            channels: self.channels.map(channel),
            setpoint: self.setpoint(),
        })
    }

    /// The sample's row of a run that started at `started_us` (µs since
    /// 1970): every column reads and exports give, computed here once.
    pub fn row(&self, started_us: i64, omit_raw: bool) -> bellows_proto::columns::Row {
        let r = &self.record;
        let nan = f64::NAN;
        let known = |v: bool| (!self.judgement.flags_unknown).then_some(v);
        let tip = self.pose.as_ref().map(|p| p.tip_position_m());
        bellows_proto::columns::Row {
            sequence: r.sequence,
            acquired_time_us: r.acquired_us,
            t_s: (r.acquired_us - started_us) as f64 * 1e-6,
            status: u32::from(r.status),
            raw: (!omit_raw).then_some(r.raw),
            quality: (!omit_raw).then(|| r.quality.map(u32::from)),
            frequency_hz: r.frequency_hz,
            inductance_h: r.inductance_h,
            // A clean channel's "" allocates nothing.
            channel_flags: r.quality.map(|q| if q == 0 { String::new() } else { Quality(q).names().join("|") }),
            distal_u_rad: r.bends_rad[0],
            distal_v_rad: r.bends_rad[1],
            proximal_u_rad: r.bends_rad[2],
            proximal_v_rad: r.bends_rad[3],
            overall_u_rad: self.pose.as_ref().map_or(nan, |p| p.overall.u_rad),
            overall_v_rad: self.pose.as_ref().map_or(nan, |p| p.overall.v_rad),
            tip_position_m: tip.map(|t| [t.x, t.y, t.z]),
            lateral_displacement_x_m: tip.map_or(nan, |t| t.x),
            lateral_displacement_y_m: tip.map_or(nan, |t| t.y),
            calibration: self.calibration,
            valid: self.valid(),
            invalid_reasons: self.invalid_reasons.clone(),
            held: known(self.judgement.held),
            outside_calibrated_range: known(self.judgement.outside_range),
            model_default_calibration: Some(self.judgement.model_default),
            imu_quaternion: finite(r.imu),
            imu_bend_rad: self.imu_bend().map(|b| [b.u_rad, b.v_rad]),
            setpoint_u_rad: r.setpoint_rad[0],
            setpoint_v_rad: r.setpoint_rad[1],
            pressures_pa: finite(r.pressures_pa),
            pressures_ack_pa: finite(r.pressures_ack_pa),
        }
    }
}

/// The IMU's orientation (x, y, z, w) read as one section, if it is a reading.
pub fn imu_bend(q: [f64; 4]) -> Option<Bend> {
    // Every sample: only the tip axis is needed, not the twist.
    let r = crate::store::record::imu_rotation(q)?;
    bellows_model::kinematics::bend_from_axis(&(r * Vector3::z())).ok()
}

fn finite<const N: usize>(v: [f64; N]) -> Option<[f64; N]> {
    v.iter().all(|x| x.is_finite()).then_some(v)
}

fn bend(b: &Bend) -> pb::Bend {
    pb::Bend { u_rad: b.u_rad, v_rad: b.v_rad, theta_rad: b.theta_rad(), phi_rad: b.phi_rad() }
}

fn vec3(v: &Vector3<f64>) -> pb::Vector3 {
    pb::Vector3 { x: v.x, y: v.y, z: v.z }
}

/// A protobuf timestamp for a system time.
pub fn timestamp(t: std::time::SystemTime) -> prost_types::Timestamp {
    let d = t.duration_since(std::time::UNIX_EPOCH).unwrap_or_default();
    prost_types::Timestamp { seconds: d.as_secs() as i64, nanos: d.subsec_nanos() as i32 }
}

/// A protobuf timestamp for microseconds since 1970 (the store's times).
pub fn timestamp_from_us(us: i64) -> prost_types::Timestamp {
    prost_types::Timestamp { seconds: us.div_euclid(1_000_000), nanos: (us.rem_euclid(1_000_000) * 1000) as i32 }
}

#[cfg(test)]
mod tests {
    use super::*;
    use bellows_device::ldc1614::convert::ChannelReading;
    use bellows_model::geometry::JointGeometry;
    use prost::Message;

    fn calibration(version: u32) -> ActiveCalibration {
        let (cal, _) = JointCalibration::from_model(&JointGeometry::default()).expect("the model's calibration");
        ActiveCalibration { version, model_default: version == 0, calibration: Arc::new(cal), channel_order: [0, 1, 2, 3] }
    }

    /// The inductances of a joint whose halves both bend (u, v).
    fn inductances(u: f64, v: f64) -> [f64; 4] {
        let g = JointGeometry::default();
        bellows_model::inductance::section_inductances(&g, Bend { u_rad: u, v_rad: v }).expect("a section's inductances")
    }

    fn link_sample(l: [f64; 4], quality: [u16; 4]) -> LinkSample {
        let channel = |c: usize| {
            let q = Quality(quality[c]);
            ChannelReading {
                raw: 0x0209_2C4C + c as u32,
                code: 0x0209_2C4C + c as u32,
                frequency_hz: (!q.rejects()).then_some(4.4e6 + c as f64),
                inductance_h: (!q.rejects()).then_some(l[c]),
                quality: q,
            }
        };
        LinkSample {
            bridge_seq: 7,
            link_seq: 7,
            lost_before: 0,
            connection: 1,
            bridge_time_us: 7000,
            acquired_s: 0.007,
            received_s: 0.008,
            status: 0x004F,
            channels: std::array::from_fn(channel),
        }
    }

    fn observed(sequence: u64, controlled: bool, imu: bool) -> Observed {
        let q = nalgebra::UnitQuaternion::from_euler_angles(0.05, -0.1, 0.0);
        Observed {
            sequence,
            epoch: 1_700_000_000_000_000,
            acquired_us: 1_700_000_000_000_000 + sequence as i64 * 1000,
            host_us: 1_700_000_000_000_000 + sequence as i64 * 1000 + 850,
            imu: if imu { [q.i, q.j, q.k, q.w] } else { [f64::NAN; 4] },
            setpoint_rad: if controlled { [0.2, -0.1] } else { [f64::NAN; 2] },
            pressures_pa: if controlled { [2.1e5, 1.9e5, 2.0e5, 2.0e5] } else { [f64::NAN; 4] },
            pressures_ack_pa: if controlled { [2.1e5, 1.9e5, 2.0e5, 2.0e5] } else { [f64::NAN; 4] },
        }
    }

    const SHAPE: JointShape = JointShape { h_m: 0.048, arm_length_m: Some(0.1) };

    /// The samples of a short session that meets every judgement: good,
    /// warned, rejected (held), a failed estimate (held), outside the
    /// calibrated range, an implausible pose, and no estimate at all.
    fn session(cal: &ActiveCalibration) -> Vec<JudgedSample> {
        let good = inductances(0.15, -0.08);
        // Outside the calibrated grid, but a pose the joint can take.
        let far = good.map(|l| l * 1.6);
        // Past the joint's range.
        let wild = inductances(0.9, 0.0);
        let mut infinite = good;
        infinite[1] = f64::INFINITY;
        let cases: [([f64; 4], [u16; 4]); 8] = [
            (good, [0; 4]),
            (good, [Quality::AMPLITUDE, 0, 0, 0]),
            (good, [0, 0, Quality::WATCHDOG | Quality::CODE_ZERO, 0]),
            (infinite, [0; 4]),
            (far, [0; 4]),
            (wild, [0; 4]),
            (good, [0, Quality::OVER_RANGE, 0, 0]),
            (good, [Quality::SET_UNCERTAIN; 4]),
        ];
        // The first sample is judged with nothing held: a rejected channel there has no pose.
        let mut last_good = None;
        let (first, _) = judge(&link_sample(good, [Quality::ZERO_COUNT, 0, 0, 0]), observed(1, false, false), cal, SHAPE, &mut last_good);
        let mut out = vec![first];
        for (k, (l, q)) in cases.into_iter().enumerate() {
            let seq = k as u64 + 2;
            let (j, _) = judge(&link_sample(l, q), observed(seq, k % 2 == 0, k % 3 != 0), cal, SHAPE, &mut last_good);
            out.push(j);
        }
        out
    }

    /// The sample as the run log gives it back: encoded, decoded, judged again.
    fn replayed(j: &JudgedSample, fallback_calibration: u32) -> JudgedSample {
        let mut bytes = Vec::new();
        j.record.encode(&mut bytes);
        let rec = SampleRecord::decode(&bytes).expect("a record of the format written now");
        JudgedSample::from_record(rec, &ReplayContext { epoch: j.epoch, shape: SHAPE, fallback_calibration })
    }

    fn bits(p: &Option<pb::Pose>) -> Option<Vec<u8>> {
        p.as_ref().map(|p| p.encode_to_vec())
    }

    #[test]
    fn a_live_pose_and_the_same_pose_replayed_from_the_run_log_are_equal() {
        for version in [0, 3] {
            let cal = calibration(version);
            let live = session(&cal);
            for j in &live {
                let r = replayed(j, 99);
                // Every field, NaN included: compare the encodings.
                assert_eq!(bits(&j.pose()), bits(&r.pose()), "sample {} (calibration {version})", j.record.sequence);
                let (a, b) = (j.row(1_700_000_000_000_000, false), r.row(1_700_000_000_000_000, false));
                assert_eq!(a.clone().into_sample().encode_to_vec(), b.into_sample().encode_to_vec());
                assert_eq!(j.snapshot(5), r.snapshot(5));
                let now = Instant::now();
                assert_eq!(format!("{:?}", j.feedback(now)), format!("{:?}", r.feedback(now)));
                assert_eq!((a.calibration, a.model_default_calibration), (version, Some(version == 0)));
            }
        }
    }

    #[test]
    fn the_session_meets_every_judgement() {
        let live = session(&calibration(0));
        let flags: Vec<PoseJudgement> = live.iter().map(|j| j.judgement).collect();
        // No pose before anything was good; the rejected channel names itself.
        assert!(live[0].pose.is_none() && live[0].pose().is_none());
        assert_eq!(live[0].invalid_reasons, ["channel 0 rejected: zero_count", NO_ESTIMATE]);
        // Good: valid and ok under a stored calibration, not ok under the model's.
        assert!(live[1].valid() && !live[1].ok() && flags[1].model_default);
        assert!(calibration(3).version == 3 && session(&calibration(3))[1].ok());
        // A warning keeps the pose valid, colours the channel and takes away ok.
        assert!(live[2].valid() && !live[2].ok());
        assert_eq!(live[2].channels[0], ChannelVerdict::Flagged);
        // A rejected channel holds the last good pose.
        assert!(flags[3].held && !live[3].valid());
        assert_eq!(live[3].channels[2], ChannelVerdict::Rejected);
        assert_eq!(live[3].pose, live[2].pose);
        assert_eq!(live[3].invalid_reasons, ["channel 2 rejected: watchdog,code_zero"]);
        // A failed estimate holds too, and says so.
        assert!(flags[4].held && flags[4].estimate_failed);
        assert_eq!(live[4].invalid_reasons, [ESTIMATE_FAILED]);
        // Outside the calibrated range: a warning.
        assert!(flags[5].outside_range && !live[5].ok());
        // An implausible pose is reported, invalid, and not remembered as good.
        assert!(!live[6].valid() && !flags[6].held && live[6].pose.is_some(), "{:?}", live[6].invalid_reasons);
        // so a channel rejected after it holds the last valid pose, not that one.
        assert!(live[5].valid() && flags[7].held);
        assert_eq!(live[7].pose, live[5].pose);
        // A set the bridge could not prove whole warns on every channel.
        assert!(live[8].valid() && live[8].channels.iter().all(|c| *c == ChannelVerdict::Flagged));
        // The controller sees only valid poses.
        assert!(live[3].feedback(Instant::now()).estimate.is_none());
        assert_eq!(live[1].feedback(Instant::now()).estimate, live[1].pose.as_ref().map(|p| p.overall));
    }

    #[test]
    fn the_recorded_flags_are_the_judgement() {
        let live = session(&calibration(3));
        for j in &live {
            let f = j.record.pose_flags;
            assert_eq!(f & pf::VALID != 0, j.valid());
            assert_eq!(f & pf::OK != 0, j.ok());
            assert_eq!(f & pf::HELD != 0, j.judgement.held);
            assert_eq!(f & pf::ESTIMATED != 0, j.pose.is_some());
            assert_eq!(f & pf::ESTIMATE_FAILED != 0, j.judgement.estimate_failed);
            assert_eq!(j.record.calibration_version, 3);
        }
    }

    #[test]
    fn a_format_1_record_is_judged_again_with_the_runs_calibration() {
        let live = session(&calibration(0));
        let mut bytes = Vec::new();
        live[1].record.encode(&mut bytes);
        let old = SampleRecord::decode_format(&bytes[..crate::store::record::LEN_V1], 1).expect("a format-1 record");
        let r = JudgedSample::from_record(old, &ReplayContext { epoch: 0, shape: SHAPE, fallback_calibration: 4 });
        assert_eq!((r.calibration, r.judgement.model_default, r.judgement.flags_unknown), (4, false, true));
        let row = r.row(0, false);
        assert_eq!((row.held, row.outside_calibrated_range, row.valid), (None, None, true));
        assert_eq!(r.pose.as_ref().map(|p| p.overall), live[1].pose.as_ref().map(|p| p.overall));
    }
}
