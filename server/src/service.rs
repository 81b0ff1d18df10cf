//! gRPC services.

pub mod joint;
