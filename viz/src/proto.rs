//! Snapshots from the bellows.v1 messages the viewer's data comes in: a
//! live `Pose`, or a run's `RunSample` in an export. One reading of the
//! flags for both, so a run's file colours its coils as the live view did.

use bellows_model::kinematics::Bend;
use bellows_proto::v1 as pb;

use crate::{ChannelQuality, Snapshot};

/// Nanoseconds since 1970 of a protobuf timestamp (0 before 1970 or without one).
pub fn time_ns(t: Option<&prost_types::Timestamp>) -> u64 {
    t.map_or(0, |t| {
        let ns = i128::from(t.seconds) * 1_000_000_000 + i128::from(t.nanos);
        u64::try_from(ns).unwrap_or(0)
    })
}

/// Channel `c`'s quality from its flags and the pose's reasons for being
/// invalid: the server names every rejected channel there as
/// "channel C rejected: …" (live and recorded alike).
fn quality(c: usize, has_flags: Option<bool>, invalid_reasons: &[String]) -> ChannelQuality {
    let prefix = format!("channel {c} rejected");
    match has_flags {
        None => ChannelQuality::Unknown,
        Some(_) if invalid_reasons.iter().any(|r| r.starts_with(&prefix)) => ChannelQuality::Rejected,
        Some(true) => ChannelQuality::Flagged,
        Some(false) => ChannelQuality::Good,
    }
}

fn bend(b: Option<&pb::Bend>) -> Option<Bend> {
    b.map(|b| Bend { u_rad: b.u_rad, v_rad: b.v_rad }).filter(|b| b.u_rad.is_finite() && b.v_rad.is_finite())
}

/// The snapshot of a live pose, with the setpoint the joint is controlled
/// to, if it is. `None` for a pose without both halves.
pub fn from_pose(p: &pb::Pose, setpoint: Option<Bend>) -> Option<Snapshot> {
    let (proximal, distal) = (bend(p.proximal.as_ref())?, bend(p.distal.as_ref())?);
    let reasons: &[String] = p.quality.as_ref().map_or(&[], |q| &q.invalid_reasons);
    let flags = p.quality.as_ref().map(|q| &q.channel_flags[..]).unwrap_or(&[]);
    let channels = std::array::from_fn(|c| quality(c, flags.get(c).map(|f| !f.flags.is_empty()), reasons));
    Some(Snapshot { time_ns: time_ns(p.acquired_time.as_ref()), proximal, distal, channels, setpoint })
}

/// The snapshot of a run's sample; `None` where the sample has no estimate.
/// The setpoint is the recorded one, where the sample was controlled.
pub fn from_run_sample(s: &pb::RunSample) -> Option<Snapshot> {
    let proximal = Bend { u_rad: s.proximal_u_rad, v_rad: s.proximal_v_rad };
    let distal = Bend { u_rad: s.distal_u_rad, v_rad: s.distal_v_rad };
    if ![proximal.u_rad, proximal.v_rad, distal.u_rad, distal.v_rad].iter().all(|v| v.is_finite()) {
        return None;
    }
    let setpoint = Some(Bend { u_rad: s.setpoint_u_rad, v_rad: s.setpoint_v_rad }).filter(|b| b.u_rad.is_finite() && b.v_rad.is_finite());
    let channels = std::array::from_fn(|c| quality(c, s.channel_flags.get(c).map(|f| !f.is_empty()), &s.invalid_reasons));
    Some(Snapshot { time_ns: sample_time_ns(s), proximal, distal, channels, setpoint })
}

/// A run sample's acquired time, nanoseconds since 1970.
pub fn sample_time_ns(s: &pb::RunSample) -> u64 {
    u64::try_from(s.acquired_time_us).unwrap_or(0).saturating_mul(1000)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn flags_and_rejections_colour_the_channels() {
        let s = pb::RunSample {
            acquired_time_us: 1_000_000,
            proximal_u_rad: 0.1,
            proximal_v_rad: 0.0,
            distal_u_rad: 0.0,
            distal_v_rad: 0.2,
            setpoint_u_rad: f64::NAN,
            setpoint_v_rad: f64::NAN,
            channel_flags: vec!["".into(), "amplitude".into(), "code_zero".into()],
            invalid_reasons: vec!["channel 2 rejected: code_zero".into()],
            ..Default::default()
        };
        let snap = from_run_sample(&s).expect("an estimate");
        assert_eq!(snap.channels, [ChannelQuality::Good, ChannelQuality::Flagged, ChannelQuality::Rejected, ChannelQuality::Unknown]);
        assert_eq!(snap.time_ns, 1_000_000_000);
        assert!(snap.setpoint.is_none());
        let no_estimate = pb::RunSample { distal_u_rad: f64::NAN, ..s };
        assert!(from_run_sample(&no_estimate).is_none());
    }

    #[test]
    fn a_live_pose_keeps_its_time_and_halves() {
        let p = pb::Pose {
            acquired_time: Some(prost_types::Timestamp { seconds: 2, nanos: 5 }),
            proximal: Some(pb::Bend { u_rad: 0.1, v_rad: 0.2, ..Default::default() }),
            distal: Some(pb::Bend { u_rad: 0.3, v_rad: 0.4, ..Default::default() }),
            ..Default::default()
        };
        let s = from_pose(&p, Some(Bend { u_rad: 0.5, v_rad: 0.0 })).expect("halves");
        assert_eq!(s.time_ns, 2_000_000_005);
        assert_eq!(s.distal, Bend { u_rad: 0.3, v_rad: 0.4 });
        assert_eq!(s.channels, [ChannelQuality::Unknown; 4]);
        assert!(from_pose(&pb::Pose::default(), None).is_none());
    }
}
