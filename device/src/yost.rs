//! The Yost Labs 3-Space binary protocol, the subset bellows uses
//! (device-facts.md §5; TSSPY `threespace_api.py`, TSSC).
//!
//! A command is `start cmd data… checksum`; the checksum is the sum of every
//! byte after the start byte, mod 256. Start 0xF7 asks for a bare reply, 0xF9
//! for a reply with the response header selected by command 0xDD. Multi-byte
//! values are big-endian, floats IEEE-754. Quaternions are x, y, z, w.

use nalgebra::{Quaternion, UnitQuaternion};

/// Start byte: reply without header.
pub const START: u8 = 0xF7;
/// Start byte: reply with the response header.
pub const START_WITH_HEADER: u8 = 0xF9;

/// Command bytes.
pub mod cmd {
    /// Tared orientation as a quaternion (16 bytes: x, y, z, w).
    pub const TARED_QUATERNION: u8 = 0x00;
    /// Tared orientation as Euler angles (12 bytes).
    pub const TARED_EULER: u8 = 0x01;
    /// Untared orientation as a quaternion.
    pub const UNTARED_QUATERNION: u8 = 0x06;
    /// Set the streaming slots (8 command bytes, 0xFF empty).
    pub const SET_STREAMING_SLOTS: u8 = 0x50;
    /// Set streaming timing: interval, duration, delay (u32 µs each).
    pub const SET_STREAMING_TIMING: u8 = 0x52;
    /// Start streaming.
    pub const START_STREAMING: u8 = 0x55;
    /// Stop streaming.
    pub const STOP_STREAMING: u8 = 0x56;
    /// Tare with the current orientation.
    pub const TARE: u8 = 0x60;
    /// Set the response header bitfield (u32).
    pub const SET_HEADER: u8 = 0xDD;
    /// Get the response header bitfield.
    pub const GET_HEADER: u8 = 0xDE;
    /// Firmware version string (12 bytes).
    pub const FIRMWARE_VERSION: u8 = 0xDF;
    /// Hardware version string (32 bytes).
    pub const HARDWARE_VERSION: u8 = 0xE6;
    /// Serial number (u32).
    pub const SERIAL_NUMBER: u8 = 0xED;
}

/// Response header fields, in the order they are sent.
pub mod header {
    /// Success/failure byte (non-zero = failure).
    pub const SUCCESS: u32 = 0x01;
    /// Timestamp, u32 µs.
    pub const TIMESTAMP: u32 = 0x02;
    /// Command echo (0xFF for streamed data).
    pub const ECHO: u32 = 0x04;
    /// Additive checksum of the data.
    pub const CHECKSUM: u32 = 0x08;
    /// Logical ID.
    pub const LOGICAL_ID: u32 = 0x10;
    /// Serial number, u32.
    pub const SERIAL: u32 = 0x20;
    /// Data length byte.
    pub const LENGTH: u32 = 0x40;
}

/// Length of the data that follows a command byte.
pub fn command_data_len(command: u8) -> usize {
    match command {
        cmd::SET_STREAMING_SLOTS => 8,
        cmd::SET_STREAMING_TIMING => 12,
        cmd::SET_HEADER => 4,
        _ => 0,
    }
}

/// Length of the reply data of a command (0 for commands without data).
pub fn reply_len(command: u8) -> usize {
    match command {
        cmd::TARED_QUATERNION | cmd::UNTARED_QUATERNION => 16,
        cmd::TARED_EULER => 12,
        cmd::GET_HEADER | cmd::SERIAL_NUMBER => 4,
        cmd::FIRMWARE_VERSION => 12,
        cmd::HARDWARE_VERSION => 32,
        _ => 0,
    }
}

/// Encodes a command packet.
pub fn encode_command(start: u8, command: u8, data: &[u8]) -> Vec<u8> {
    let mut out = Vec::with_capacity(3 + data.len());
    out.push(start);
    out.push(command);
    out.extend_from_slice(data);
    out.push(checksum(&out[1..]));
    out
}

/// The additive checksum: the sum of the bytes, mod 256.
pub fn checksum(bytes: &[u8]) -> u8 {
    bytes.iter().fold(0u8, |a, b| a.wrapping_add(*b))
}

/// Length of the response header for a bitfield.
pub fn header_len(bits: u32) -> usize {
    [
        (header::SUCCESS, 1),
        (header::TIMESTAMP, 4),
        (header::ECHO, 1),
        (header::CHECKSUM, 1),
        (header::LOGICAL_ID, 1),
        (header::SERIAL, 4),
        (header::LENGTH, 1),
    ]
    .iter()
    .filter(|(b, _)| bits & b != 0)
    .map(|(_, n)| n)
    .sum()
}

/// A quaternion as 16 big-endian bytes, x, y, z, w.
pub fn quaternion_to_bytes(q: &UnitQuaternion<f64>) -> [u8; 16] {
    let mut out = [0u8; 16];
    for (i, v) in [q.i, q.j, q.k, q.w].iter().enumerate() {
        out[4 * i..4 * i + 4].copy_from_slice(&(*v as f32).to_be_bytes());
    }
    out
}

/// Parses 16 big-endian bytes (x, y, z, w) into a unit quaternion; `None`
/// if the values are not finite or far from unit length.
pub fn quaternion_from_bytes(b: &[u8]) -> Option<UnitQuaternion<f64>> {
    if b.len() != 16 {
        return None;
    }
    let f = |i: usize| f64::from(f32::from_be_bytes([b[4 * i], b[4 * i + 1], b[4 * i + 2], b[4 * i + 3]]));
    let q = Quaternion::new(f(3), f(0), f(1), f(2));
    let n = q.norm();
    (n.is_finite() && (n - 1.0).abs() < 0.01).then(|| UnitQuaternion::from_quaternion(q))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn checksums_match_the_api() {
        // Stop streaming with no data: F7 56 56 (device-facts.md §5).
        assert_eq!(encode_command(START, cmd::STOP_STREAMING, &[]), vec![0xF7, 0x56, 0x56]);
        assert_eq!(encode_command(START, cmd::SET_HEADER, &[0, 0, 0, 0x47]), vec![0xF7, 0xDD, 0, 0, 0, 0x47, 0x24]);
        assert_eq!(header_len(0x47), 1 + 4 + 1 + 1);
    }

    #[test]
    fn quaternion_bytes_round_trip() {
        let q = UnitQuaternion::from_euler_angles(0.1, -0.4, 0.7);
        let back = quaternion_from_bytes(&quaternion_to_bytes(&q)).expect("unit");
        assert!(back.angle_to(&q) < 1e-6);
        assert!(quaternion_from_bytes(&[0u8; 16]).is_none());
        assert!(quaternion_from_bytes(&[1u8; 3]).is_none());
    }
}
