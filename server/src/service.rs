//! gRPC services.

pub mod calibration;
pub mod control;
pub mod joint;
pub mod pose_wire;
pub mod runs;

use std::collections::BTreeMap;
use std::sync::Arc;

use crate::error::ServerError;
use crate::joint::JointRuntime;

/// The joint named `name`, or NOT_FOUND naming the joints there are.
pub fn find_joint<'a>(joints: &'a BTreeMap<String, Arc<JointRuntime>>, name: &str) -> Result<&'a Arc<JointRuntime>, ServerError> {
    joints.get(name).ok_or_else(|| {
        let known: Vec<&str> = joints.keys().map(String::as_str).collect();
        ServerError::UnknownJoint(name.to_string(), if known.is_empty() { "none".into() } else { known.join(", ") })
    })
}
