//! Snapshots from the bellows.v1 `Pose` the live view's data comes in.
//! (An export reads the run log's records, where the flags are bits:
//! `server/src/mcap_export.rs`.)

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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn flags_and_rejections_colour_the_channels() {
        let flags = |f: &[&str]| pb::ChannelFlags { flags: f.iter().map(|s| s.to_string()).collect() };
        let p = pb::Pose {
            acquired_time: Some(prost_types::Timestamp { seconds: 1, nanos: 0 }),
            proximal: Some(pb::Bend { u_rad: 0.1, ..Default::default() }),
            distal: Some(pb::Bend { v_rad: 0.2, ..Default::default() }),
            quality: Some(pb::PoseQuality {
                channel_flags: vec![flags(&[]), flags(&["amplitude"]), flags(&["code_zero"])],
                invalid_reasons: vec!["channel 2 rejected: code_zero".into()],
                ..Default::default()
            }),
            ..Default::default()
        };
        let snap = from_pose(&p, None).expect("an estimate");
        assert_eq!(snap.channels, [ChannelQuality::Good, ChannelQuality::Flagged, ChannelQuality::Rejected, ChannelQuality::Unknown]);
        assert_eq!(snap.time_ns, 1_000_000_000);
        assert!(snap.setpoint.is_none());
        let no_estimate = pb::Pose { distal: Some(pb::Bend { u_rad: f64::NAN, ..Default::default() }), ..p };
        assert!(from_pose(&no_estimate, None).is_none());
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
