//! gRPC services.

pub mod calibration;
pub mod control;
pub mod joint;
pub mod pose_wire;
pub mod runs;
