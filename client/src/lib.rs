//! # bellows-client
//!
//! The typed client library for the `bellows.v1` gRPC API, and the `bellows`
//! command-line tool (`src/bin/bellows`). The CLI's `model` commands run the
//! joint model offline through `bellows-model`; the client never depends on
//! the server or device crates.
//!
//! The gRPC client arrives with the server; until then this crate carries
//! only the CLI.
