//! The joint as Foxglove and Lichtblick see it.
//!
//! One crate turns a pose into what a viewer draws, so that bellowsd's live
//! view and the MCAP export of a run show the same joint in the same frames
//! on the same topics. It is pure: poses in, protobuf messages out. Serving
//! them (bellowsd's WebSocket port) and writing them (the `bellows` CLI's
//! MCAP export) are the callers'.
//!
//! - [`channels`]: every topic of a joint, with its schema and what it carries;
//! - [`scene`]: the `foxglove.SceneUpdate` of a pose, and the
//!   `foxglove.FrameTransforms` of its plates;
//! - [`Decimator`]: the rule that thins the scene and transforms to a rate,
//!   the same live and in an export (docs/foxglove.md).
//!
//! Units are SI as everywhere in bellows; foxglove's messages are metres and
//! quaternions too, so nothing converts here.

pub mod channels;
pub mod proto;
pub mod scene;

use bellows_model::geometry::JointGeometry;
use bellows_model::kinematics::Bend;

pub use channels::{Topic, schema};
pub use scene::{frame_transforms, imu_pose, scene_update};

/// What the pose does not say about how a joint looks: its build.
#[derive(Debug, Clone)]
pub struct JointLook {
    /// The joint's name: the first part of its topics and frame ids.
    pub joint: String,
    /// Bellows offset, cable length, coil radius and positions.
    pub geometry: JointGeometry,
    /// The arm on the top plate, metres (0: none drawn).
    pub arm_length_m: f64,
    /// The payload at the arm's tip, kilograms (0: none drawn).
    pub payload_kg: f64,
}

impl JointLook {
    /// The id of one of the joint's frames, e.g. `joint0/top`.
    pub fn frame(&self, frame: FrameId) -> String {
        format!("{}/{}", self.joint, frame.name())
    }
}

/// The joint's frames, base first. Every scene entity is in the base frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FrameId {
    /// The fixed base plate.
    Base,
    /// The middle plate, at the end of the proximal half.
    Middle,
    /// The top plate, at the end of the distal half (the IMU's mount).
    Top,
    /// The tip of the arm on the top plate.
    ArmTip,
}

impl FrameId {
    /// The frame's name after the joint's, e.g. `middle`.
    pub fn name(self) -> &'static str {
        match self {
            FrameId::Base => "base",
            FrameId::Middle => "middle",
            FrameId::Top => "top",
            FrameId::ArmTip => "arm_tip",
        }
    }
}

/// How one LDC1614 channel stood in a sample: it colours that channel's coils.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ChannelQuality {
    /// No flag.
    Good,
    /// Flagged (amplitude, watchdog, a reading outside the calibrated range…) but used.
    Flagged,
    /// Rejected: the pose did not use it.
    Rejected,
    /// Not known (e.g. a run recorded without flags).
    Unknown,
}

/// A pose as the viewer needs it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Snapshot {
    /// When the sample was acquired, nanoseconds since 1970.
    pub time_ns: u64,
    /// The proximal half's bend (b).
    pub proximal: Bend,
    /// The distal half's bend (a).
    pub distal: Bend,
    /// Each channel's quality, channel 0 to 3.
    pub channels: [ChannelQuality; 4],
    /// The whole joint's setpoint while the joint is controlled.
    pub setpoint: Option<Bend>,
}

/// Thins a stream of sample times to at most a rate, on a fixed grid: the
/// first sample passes, and then the first at or after each due time, with
/// due times `period` apart (restarted from the sample's time when the stream
/// falls a whole period behind, e.g. after a reconnection). At 1 kHz and
/// 60 Hz this passes 60 samples a second, not the 58.8 of "a period since the
/// last one". The MCAP export and the live view use the same rule, and
/// docs/foxglove.md states it so that a reader of a file can count.
#[derive(Debug, Clone)]
pub struct Decimator {
    period_ns: u64,
    due_ns: Option<u64>,
}

impl Decimator {
    /// At most `rate_hz` (a rate of 0 or less, or not finite, passes every sample).
    pub fn new(rate_hz: f64) -> Self {
        let period_ns = if rate_hz.is_finite() && rate_hz > 0.0 { (1e9 / rate_hz).round() as u64 } else { 0 };
        Decimator { period_ns, due_ns: None }
    }

    /// Whether the sample at `t_ns` passes.
    pub fn pass(&mut self, t_ns: u64) -> bool {
        match self.due_ns {
            Some(due) if t_ns < due => false,
            Some(due) => {
                let next = due + self.period_ns;
                self.due_ns = Some(if next <= t_ns { t_ns + self.period_ns } else { next });
                true
            }
            None => {
                self.due_ns = Some(t_ns + self.period_ns);
                true
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_1khz_stream_thins_to_60_a_second_on_a_grid() {
        let mut d = Decimator::new(60.0);
        let passed = (0..10_000u64).filter(|k| d.pass(k * 1_000_000)).count();
        // 10 s at 60 Hz: 600, the first at t = 0.
        assert_eq!(passed, 600);
    }

    #[test]
    fn after_a_pause_the_grid_restarts_at_the_next_sample() {
        let mut d = Decimator::new(10.0);
        assert!(d.pass(0));
        assert!(!d.pass(50_000_000));
        assert!(d.pass(100_000_000));
        // A reconnection: nothing for 5 s. The next sample passes, and the grid
        // continues from it, not from the missed due times.
        assert!(d.pass(5_100_000_000));
        assert!(!d.pass(5_150_000_000));
        assert!(d.pass(5_200_000_000));
    }

    #[test]
    fn no_rate_passes_everything() {
        let mut d = Decimator::new(0.0);
        assert!((0..100).all(|k| d.pass(k)));
        let mut d = Decimator::new(f64::NAN);
        assert!(d.pass(3) && d.pass(3));
    }
}
