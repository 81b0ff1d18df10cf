//! gRPC services.

pub mod calibration;
pub mod control;
pub mod joint;
pub mod runs;
