//! The simulated joint: the plant the mock device reports on.
//!
//! Deliberately richer than the estimator's model, so that experiments on it
//! test something. Its error sources are listed once, with their sizes and
//! sources, in docs/simulator.md; each module here models some of them
//! ([`rod`], [`memory`], [`regulator`], [`sensor`], [`coupling`], [`ldc`],
//! [`thermal`], [`imu`]). Everything is pure and steps in whatever time it
//! is given, so the same code runs in real time inside the mock and in
//! virtual time in the experiments.

pub mod coupling;
#[cfg(feature = "clap")]
pub mod flags;
pub mod imu;
pub mod joint;
pub mod ldc;
pub mod memory;
pub mod regulator;
pub mod rng;
pub mod rod;
pub mod sensor;
pub mod thermal;

pub use joint::{SimConfig, SimJoint};
