//! gRPC services.

pub mod control;
pub mod joint;
pub mod runs;
