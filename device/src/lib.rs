//! # bellows-device
//!
//! Everything between the host and the hardware: the bridge wire protocol
//! ([`protocol`]: framing, messages by direction), the LDC1614 driver over
//! register passthrough, the serial transport that survives unplugging, and
//! the mock bridge and IMU that speak the same bytes over pseudo-terminals.
//! The maths it needs (the simulated joint) comes from `bellows-model`.

pub mod clock;
pub mod dac;
pub mod error;
pub mod imu;
pub mod ldc1614;
pub mod link;
pub mod protocol;
pub mod regulator;
pub mod tty;

pub use error::DeviceError;
pub mod mock;
pub mod yost;
