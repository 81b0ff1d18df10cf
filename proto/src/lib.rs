//! # bellows-proto
//!
//! The `bellows.v1` gRPC API: the `.proto` files under `proto/proto/` and the
//! code tonic generates from them (compiled with `protox`, so no `protoc` is
//! needed), and the columnar layout of a run's samples ([`columns`]), which
//! the server writes and clients read.

pub mod columns;

/// Package `bellows.v1`.
#[allow(missing_docs, clippy::all)]
pub mod v1 {
    tonic::include_proto!("bellows.v1");

    /// The encoded file descriptor set, for server reflection.
    pub const FILE_DESCRIPTOR_SET: &[u8] = include_bytes!(concat!(env!("OUT_DIR"), "/bellows_descriptor.bin"));
}
