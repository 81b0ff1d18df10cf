//! The bridge wire protocol (docs/bridge-protocol.md): COBS-delimited,
//! CRC-checked frames carrying messages split by direction.

pub mod cobs;
pub mod crc;
pub mod frame;
pub mod message;

pub use frame::{DecoderStats, FrameDecoder, FrameError, RawFrame, encode_frame};
pub use message::{BridgeMessage, HostMessage, MessageError, Sample, Status, StatusScope};

/// Encodes `msg` as one frame with sequence number `seq`, delimiter included.
pub fn encode_host(msg: &HostMessage, seq: u16, out: &mut Vec<u8>) {
    encode_frame(msg.kind(), seq, &msg.payload(), out);
}

/// Encodes `msg` as one frame with sequence number `seq`, delimiter included.
pub fn encode_bridge(msg: &BridgeMessage, seq: u16, out: &mut Vec<u8>) {
    encode_frame(msg.kind(), seq, &msg.payload(), out);
}
