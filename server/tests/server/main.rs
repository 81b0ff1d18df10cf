//! The server crate's integration tests, one binary (linking is the costliest step here).

mod crash;
mod pipeline;
mod store;
