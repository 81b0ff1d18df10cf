//! gRPC services.

pub mod joint;
pub mod runs;
