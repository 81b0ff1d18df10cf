//! The device layer's error type.

use thiserror::Error;

/// What can go wrong between the host and the bridge.
#[derive(Debug, Error)]
#[non_exhaustive]
pub enum DeviceError {
    /// A configuration violates a datasheet constraint or a field range.
    #[error("invalid LDC1614 configuration: {0}")]
    InvalidConfig(String),
    /// The chip on the bus is not an LDC1614.
    #[error("not an LDC1614: MANUFACTURER_ID {manufacturer:#06x}, DEVICE_ID {device:#06x} (expected 0x5449, 0x3055)")]
    WrongDevice {
        /// What MANUFACTURER_ID read.
        manufacturer: u16,
        /// What DEVICE_ID read.
        device: u16,
    },
    /// Nothing acknowledges the configured I²C address.
    #[error(
        "no LDC1614 answers at I²C address {address:#04x} (ADDR low is 0x2a, high is 0x2b): check the joint's ldc.i2c_address and the wiring"
    )]
    NoChipAt {
        /// The address tried.
        address: u8,
    },
    /// Channels 2 and 3 never converted: the chip has two channels.
    #[error(
        "channels 2 and 3 never converted in {sets} conversion sets: this is most likely an LDC1612, whose DEVICE_ID (0x3055) \
         is the LDC1614's; a four-channel joint needs an LDC1614"
    )]
    MissingChannels {
        /// Sets seen without a result on channel 2 or 3.
        sets: u32,
    },
    /// The bridge speaks another protocol version.
    #[error(
        "bridge speaks protocol version {found}, this host speaks {expected}: flash the firmware built from this bellows (make -C firmware flash PORT=…), or run the bellowsd that matches the board"
    )]
    ProtocolVersion {
        /// The bridge's version.
        found: u8,
        /// Ours.
        expected: u8,
    },
    /// The bridge refused a command.
    #[error("bridge refused {command}: error code {code} (detail {detail})")]
    Refused {
        /// What was sent.
        command: &'static str,
        /// Its error code.
        code: u8,
        /// Code-specific detail.
        detail: u16,
    },
    /// No answer in time.
    #[error("no answer from the bridge to {0} in time")]
    Timeout(&'static str),
    /// The serial port failed or went away.
    #[error("serial port {path}: {source}")]
    Serial {
        /// Which port.
        path: String,
        /// Why.
        #[source]
        source: std::io::Error,
    },
    /// The link is down (reconnecting or stopped).
    #[error("the bridge is not connected ({0})")]
    NotConnected(String),
    /// A value out of range was asked for.
    #[error("{0}")]
    InvalidArgument(String),
    /// The IMU misbehaved.
    #[error("IMU: {0}")]
    Imu(String),
    /// A model computation failed.
    #[error(transparent)]
    Model(#[from] bellows_model::ModelError),
}
