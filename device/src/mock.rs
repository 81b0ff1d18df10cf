//! The mock device: the bridge firmware and an LDC1614 emulated byte for
//! byte, reporting on the simulated joint of `bellows_model::sim`, plus a
//! Yost 3-Space IMU, with faults to inject.

mod board;
pub mod bridge;
pub mod chip;
pub mod control;
pub mod faults_spec;
pub mod firmware;
pub mod imu;
pub mod mcp4728;
pub mod pty;
pub mod virtual_link;

pub use bridge::{BridgeHardware, Faults, MockBridge, SetTruth};
pub use faults_spec::FaultSpec;
pub use firmware::{FirmwareMock, FirmwareOptions, FirmwareStats};
pub use pty::{Control, MockDevice, MockOptions, MockSnapshot};
