//! # bellows-proto
//!
//! The `bellows.v1` gRPC API: the `.proto` files under `proto/proto/` and the
//! code generated from them (with `protox`, so no `protoc` is needed). Nothing
//! else lives here. The server issue adds the services.
