//! A joint's topics and their schemas: one list for the live view and the
//! MCAP export, so that a layout made on one opens the other.
//!
//! Foxglove's own schemas where one fits (the 3D panel draws them without
//! configuration); bellows.v1 messages where the data is bellows' own (the
//! Plot and Raw Messages panels read any protobuf). Every schema is a
//! protobuf FileDescriptorSet that carries all its imports, as the Foxglove
//! WebSocket protocol and MCAP's protobuf profile require.

use foxglove::Encode;
use foxglove::Schema;
use foxglove::messages::{FrameTransforms, Log, PoseInFrame, SceneUpdate};

/// Every topic of a joint.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Topic {
    /// `foxglove.FrameTransforms`: base → middle plate → top plate → arm tip. Decimated.
    Tf,
    /// `foxglove.SceneUpdate`: the joint drawn from the pose. Decimated.
    Scene,
    /// `bellows.v1.Pose`: every pose, as GetPose and StreamPose give it.
    Pose,
    /// `bellows.v1.StreamRawResponse`: every sample's codes, frequencies, inductances and flags.
    Raw,
    /// `bellows.v1.ControllerTick`: every controller tick while the joint is controlled.
    Control,
    /// `foxglove.PoseInFrame`: the IMU's orientation, where one is read.
    Imu,
    /// `foxglove.Log`: the run's events (MCAP export only: live, events are gRPC's).
    Events,
}

impl Topic {
    /// The topics bellowsd's live view serves, in the order it advertises them.
    pub const LIVE: [Topic; 6] = [Topic::Tf, Topic::Scene, Topic::Pose, Topic::Raw, Topic::Control, Topic::Imu];

    /// Every topic an MCAP export may hold.
    pub const ALL: [Topic; 7] = [Topic::Tf, Topic::Scene, Topic::Pose, Topic::Raw, Topic::Control, Topic::Imu, Topic::Events];

    /// The topic's last part, e.g. `scene`.
    pub fn suffix(self) -> &'static str {
        match self {
            Topic::Tf => "tf",
            Topic::Scene => "scene",
            Topic::Pose => "pose",
            Topic::Raw => "raw",
            Topic::Control => "control",
            Topic::Imu => "imu",
            Topic::Events => "events",
        }
    }

    /// The topic of joint `joint`, e.g. `/joint0/scene`.
    pub fn name(self, joint: &str) -> String {
        format!("/{joint}/{}", self.suffix())
    }

    /// The fully qualified protobuf message name of the topic's schema.
    pub fn schema_name(self) -> &'static str {
        match self {
            Topic::Tf => "foxglove.FrameTransforms",
            Topic::Scene => "foxglove.SceneUpdate",
            Topic::Pose => "bellows.v1.Pose",
            Topic::Raw => "bellows.v1.StreamRawResponse",
            Topic::Control => "bellows.v1.ControllerTick",
            Topic::Imu => "foxglove.PoseInFrame",
            Topic::Events => "foxglove.Log",
        }
    }

    /// Whether the topic is thinned to the scene rate ([`crate::Decimator`]).
    pub fn decimated(self) -> bool {
        matches!(self, Topic::Tf | Topic::Scene)
    }
}

/// The schema of `topic`'s messages (encoding `protobuf`).
pub fn schema(topic: Topic) -> Schema {
    let foxglove = match topic {
        Topic::Tf => FrameTransforms::get_schema(),
        Topic::Scene => SceneUpdate::get_schema(),
        Topic::Imu => PoseInFrame::get_schema(),
        Topic::Events => Log::get_schema(),
        Topic::Pose | Topic::Raw | Topic::Control => None,
    };
    // foxglove's generated messages always carry their schema; the fallback
    // keeps the function total without an unwrap.
    foxglove.unwrap_or_else(|| Schema::new(topic.schema_name(), "protobuf", bellows_schema_once(topic)))
}

/// [`bellows_schema`] of a bellows topic, worked out once per process: every
/// viewer connection and every export asks for it.
fn bellows_schema_once(topic: Topic) -> std::borrow::Cow<'static, [u8]> {
    use std::sync::OnceLock;
    static POSE: OnceLock<Vec<u8>> = OnceLock::new();
    static RAW: OnceLock<Vec<u8>> = OnceLock::new();
    static CONTROL: OnceLock<Vec<u8>> = OnceLock::new();
    let cell = match topic {
        Topic::Pose => &POSE,
        Topic::Raw => &RAW,
        Topic::Control => &CONTROL,
        Topic::Tf | Topic::Scene | Topic::Imu | Topic::Events => return bellows_schema(topic.schema_name()).into(),
    };
    cell.get_or_init(|| bellows_schema(topic.schema_name())).as_slice().into()
}

/// The descriptor set a viewer needs for the bellows message `name`: the
/// file that defines it and the files it imports, transitively, without
/// their comments (`source_code_info`). A viewer resolves fields, not
/// documentation, and the whole commented set is sent once per channel to
/// every viewer that connects. Reflection keeps the full set.
pub fn bellows_schema(name: &str) -> Vec<u8> {
    use prost::Message;
    use std::collections::BTreeSet;
    let Ok(mut all) = prost_types::FileDescriptorSet::decode(bellows_proto::v1::FILE_DESCRIPTOR_SET) else {
        // Built by this crate's own build script from the protos: it decodes.
        return bellows_proto::v1::FILE_DESCRIPTOR_SET.to_vec();
    };
    let (package, short) = name.rsplit_once('.').unwrap_or(("", name));
    let Some(home) = all.file.iter().find(|f| f.package() == package && f.message_type.iter().any(|m| m.name() == short)) else {
        return bellows_proto::v1::FILE_DESCRIPTOR_SET.to_vec();
    };
    let mut wanted = BTreeSet::from([home.name().to_string()]);
    let mut todo = vec![home.name().to_string()];
    while let Some(f) = todo.pop() {
        let deps = all.file.iter().find(|x| x.name() == f).map(|x| x.dependency.clone()).unwrap_or_default();
        for d in deps {
            if wanted.insert(d.clone()) {
                todo.push(d);
            }
        }
    }
    // Imports before the files that import them, as they came.
    all.file.retain(|f| wanted.contains(f.name()));
    for f in &mut all.file {
        f.source_code_info = None;
    }
    all.encode_to_vec()
}

#[cfg(test)]
mod tests {
    use super::*;
    use prost::Message;

    #[test]
    fn every_schema_is_a_descriptor_set_that_holds_its_message() {
        for t in Topic::ALL {
            let s = schema(t);
            assert_eq!(s.name, t.schema_name());
            assert_eq!(s.encoding, "protobuf");
            let fds = prost_types::FileDescriptorSet::decode(&s.data[..]).expect("a FileDescriptorSet");
            let (package, message) = t.schema_name().rsplit_once('.').expect("qualified");
            let found = fds.file.iter().any(|f| f.package() == package && f.message_type.iter().any(|m| m.name() == message));
            assert!(found, "{} is not in its own schema", t.schema_name());
            // Every import is in the set: a viewer has nothing else to resolve them with.
            let names: Vec<&str> = fds.file.iter().map(|f| f.name()).collect();
            for f in &fds.file {
                for dep in &f.dependency {
                    assert!(names.contains(&dep.as_str()), "{} imports {dep}, which is not in the set", f.name());
                }
            }
        }
    }

    #[test]
    fn bellows_schemas_carry_their_own_files_without_comments() {
        let full = bellows_proto::v1::FILE_DESCRIPTOR_SET.len();
        let mut sent = 0;
        for t in Topic::LIVE {
            let s = schema(t);
            if !t.schema_name().starts_with("bellows.") {
                continue;
            }
            let fds = prost_types::FileDescriptorSet::decode(&s.data[..]).expect("a FileDescriptorSet");
            assert!(fds.file.iter().all(|f| f.source_code_info.is_none()), "{} carries comments", t.schema_name());
            assert!(s.data.len() * 2 < full, "{}: {} bytes of a {full}-byte set", t.schema_name(), s.data.len());
            sent += s.data.len();
        }
        assert!(sent < full, "the three bellows schemas are {sent} bytes, more than one whole commented set ({full})");
        let every: usize = Topic::LIVE.iter().map(|t| schema(*t).data.len()).sum();
        eprintln!("schemas a viewer receives: {every} bytes for the six live channels; the whole commented bellows set is {full}");
    }

    #[test]
    fn topics_are_under_the_joint() {
        assert_eq!(Topic::Scene.name("joint0"), "/joint0/scene");
        assert_eq!(Topic::LIVE.len(), 6);
        assert!(Topic::ALL.iter().filter(|t| t.decimated()).count() == 2);
    }
}

#[cfg(test)]
mod layout_tests {
    use super::*;
    use prost::Message;

    /// The message type named `name` (e.g. `bellows.v1.Pose`) in `fds`.
    fn message<'a>(fds: &'a prost_types::FileDescriptorSet, name: &str) -> Option<&'a prost_types::DescriptorProto> {
        let (package, short) = name.rsplit_once('.')?;
        fds.file.iter().filter(|f| f.package() == package).flat_map(|f| &f.message_type).find(|m| m.name() == short)
    }

    /// Whether `path` (e.g. `overall.u_rad`) names a field chain of `name`'s messages.
    fn resolves(fds: &prost_types::FileDescriptorSet, name: &str, path: &str) -> bool {
        let mut m = match message(fds, name) {
            Some(m) => m,
            None => return false,
        };
        let mut parts = path.split('.').peekable();
        while let Some(part) = parts.next() {
            let Some(f) = m.field.iter().find(|f| f.name() == part) else { return false };
            if parts.peek().is_none() {
                return true;
            }
            let Some(next) = message(fds, f.type_name().trim_start_matches('.')) else { return false };
            m = next;
        }
        true
    }

    /// docs/foxglove-layout.json names only topics the view serves and
    /// fields their schemas have: a renamed field fails here, not in a
    /// user's empty plot.
    #[test]
    fn the_documented_layout_reads_fields_that_exist() {
        let text = include_str!("../../docs/foxglove-layout.json");
        let mut checked = 0;
        for chunk in text.split('"').filter(|s| s.starts_with("/joint0/")) {
            let rest = &chunk["/joint0/".len()..];
            let (suffix, path) = rest.split_once('.').unwrap_or((rest, ""));
            let topic = Topic::ALL.iter().find(|t| t.suffix() == suffix).unwrap_or_else(|| panic!("{chunk}: no such topic"));
            if !path.is_empty() {
                let s = schema(*topic);
                let fds = prost_types::FileDescriptorSet::decode(&s.data[..]).expect("a FileDescriptorSet");
                assert!(resolves(&fds, topic.schema_name(), path), "{chunk}: {} has no field {path}", topic.schema_name());
            }
            checked += 1;
        }
        assert!(checked >= 8, "only {checked} topic paths in the layout");
    }
}
