//! Frames: `COBS(type, seq, len, payload, crc16) 0x00`.
//!
//! The body before COBS encoding is
//! `type:u8 | seq:u16 LE | len:u8 | payload[len] | crc:u16 LE`, the CRC being
//! CRC-16/CCITT-FALSE over everything before it. The decoder takes bytes as
//! they arrive, splits at 0x00, and reports each block as a frame or as the
//! reason it was dropped; it never panics, and never buffers more than one
//! maximum frame before discarding up to the next delimiter.

use super::cobs;
use super::crc::crc16;

/// Largest payload a frame may carry, bytes.
pub const MAX_PAYLOAD: usize = 200;

/// Header bytes before the payload.
pub const HEADER_LEN: usize = 4;

/// Bytes of CRC after the payload.
pub const CRC_LEN: usize = 2;

/// Largest encoded block, delimiter excluded: COBS adds ⌈n/254⌉ bytes to an
/// n-byte body, one for the largest body (206 bytes), so 207.
pub const MAX_ENCODED: usize = HEADER_LEN + MAX_PAYLOAD + CRC_LEN + 1;

/// A frame with its header fields, payload not yet interpreted.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RawFrame {
    /// Message type.
    pub msg_type: u8,
    /// The sender's frame counter.
    pub seq: u16,
    /// Payload bytes.
    pub payload: Vec<u8>,
}

/// Appends the encoded frame, with its trailing delimiter, to `out`.
///
/// Payloads longer than [`MAX_PAYLOAD`] are a programming error of the
/// sender; they are cut at the limit so that the frame still parses.
pub fn encode_frame(msg_type: u8, seq: u16, payload: &[u8], out: &mut Vec<u8>) {
    let payload = &payload[..payload.len().min(MAX_PAYLOAD)];
    let mut body = Vec::with_capacity(HEADER_LEN + payload.len() + CRC_LEN);
    body.push(msg_type);
    body.extend_from_slice(&seq.to_le_bytes());
    body.push(payload.len() as u8);
    body.extend_from_slice(payload);
    let crc = crc16(&body);
    body.extend_from_slice(&crc.to_le_bytes());
    cobs::encode(&body, out);
    out.push(0);
}

/// Why a block between delimiters was not a frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FrameError {
    /// The COBS encoding is broken (a corrupted or truncated block).
    Cobs,
    /// The block is shorter than a header and CRC.
    Short,
    /// The length field disagrees with the block's size.
    Length,
    /// The CRC does not match.
    Crc,
    /// More than a maximum frame arrived without a delimiter; it was discarded.
    Oversize,
}

/// Counters kept by the decoder.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct DecoderStats {
    /// Frames that passed every check.
    pub frames: u64,
    /// Blocks dropped for a CRC mismatch.
    pub crc_errors: u64,
    /// Blocks dropped for broken COBS, a short block or a wrong length.
    pub malformed: u64,
    /// Runs of bytes longer than a frame without a delimiter.
    pub oversize: u64,
    /// Bytes thrown away in dropped blocks.
    pub bytes_discarded: u64,
}

/// Incremental frame decoder.
#[derive(Debug, Default)]
pub struct FrameDecoder {
    block: Vec<u8>,
    overflowed: bool,
    scratch: Vec<u8>,
    stats: DecoderStats,
}

impl FrameDecoder {
    /// A decoder waiting for its first delimiter-terminated block.
    pub fn new() -> Self {
        Self::default()
    }

    /// Counters so far.
    pub fn stats(&self) -> DecoderStats {
        self.stats
    }

    /// Feeds bytes; calls `on_frame` for every complete block, in order.
    pub fn push(&mut self, bytes: &[u8], mut on_frame: impl FnMut(Result<RawFrame, FrameError>)) {
        for &b in bytes {
            if b != 0 {
                if self.block.len() < MAX_ENCODED {
                    self.block.push(b);
                } else {
                    if !self.overflowed {
                        self.stats.oversize += 1;
                        on_frame(Err(FrameError::Oversize));
                    }
                    self.overflowed = true;
                    self.stats.bytes_discarded += 1;
                }
                continue;
            }
            // A delimiter: the block so far is one frame candidate.
            if self.overflowed {
                self.stats.bytes_discarded += self.block.len() as u64;
                self.block.clear();
                self.overflowed = false;
                continue;
            }
            if self.block.is_empty() {
                continue; // idle delimiters are allowed between frames
            }
            let result = self.parse();
            match &result {
                Ok(_) => self.stats.frames += 1,
                Err(e) => {
                    self.stats.bytes_discarded += self.block.len() as u64;
                    match e {
                        FrameError::Crc => self.stats.crc_errors += 1,
                        _ => self.stats.malformed += 1,
                    }
                }
            }
            self.block.clear();
            on_frame(result);
        }
    }

    fn parse(&mut self) -> Result<RawFrame, FrameError> {
        cobs::decode(&self.block, &mut self.scratch).map_err(|_| FrameError::Cobs)?;
        let body = &self.scratch;
        if body.len() < HEADER_LEN + CRC_LEN {
            return Err(FrameError::Short);
        }
        let len = usize::from(body[3]);
        if body.len() != HEADER_LEN + len + CRC_LEN {
            return Err(FrameError::Length);
        }
        let (data, crc) = body.split_at(HEADER_LEN + len);
        if crc16(data) != u16::from_le_bytes([crc[0], crc[1]]) {
            return Err(FrameError::Crc);
        }
        Ok(RawFrame { msg_type: body[0], seq: u16::from_le_bytes([body[1], body[2]]), payload: data[HEADER_LEN..].to_vec() })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn decode_all(bytes: &[u8]) -> (Vec<RawFrame>, DecoderStats) {
        let mut d = FrameDecoder::new();
        let mut frames = Vec::new();
        d.push(bytes, |r| {
            if let Ok(f) = r {
                frames.push(f)
            }
        });
        (frames, d.stats())
    }

    #[test]
    fn byte_level_example_from_the_spec() {
        // docs/bridge-protocol.md: Identify with seq 1 is the body 01 01 00 00 crc crc,
        // which COBS turns into 03 01 01 01 03 crc crc, then the delimiter 00.
        let mut out = Vec::new();
        encode_frame(0x01, 1, &[], &mut out);
        let crc = crc16(&[0x01, 0x01, 0x00, 0x00]).to_le_bytes();
        let mut expect = Vec::new();
        cobs::encode(&[0x01, 0x01, 0x00, 0x00, crc[0], crc[1]], &mut expect);
        expect.push(0);
        assert_eq!(out, expect);
        assert_eq!(&out[..4], &[0x03, 0x01, 0x01, 0x01]);
    }

    #[test]
    fn resyncs_after_garbage_truncation_and_bit_flips() {
        let mut wire = vec![0x13, 0x37, 0xFF, 0x42]; // joined mid-frame
        wire.push(0);
        let mut good = Vec::new();
        encode_frame(0x83, 7, &[1, 2, 3, 0, 5], &mut good);
        wire.extend_from_slice(&good);
        // a truncated frame
        let mut cut = Vec::new();
        encode_frame(0x83, 8, &[9; 30], &mut cut);
        wire.extend_from_slice(&cut[..10]);
        wire.push(0);
        // a bit flip
        let mut flipped = Vec::new();
        encode_frame(0x83, 9, &[7; 20], &mut flipped);
        flipped[6] ^= 0x10;
        wire.extend_from_slice(&flipped);
        wire.extend_from_slice(&good);
        let (frames, stats) = decode_all(&wire);
        assert_eq!(frames.len(), 2);
        assert!(frames.iter().all(|f| f.seq == 7 && f.payload == [1, 2, 3, 0, 5]));
        assert_eq!(stats.frames, 2);
        assert!(stats.crc_errors + stats.malformed >= 3, "{stats:?}");
    }

    #[test]
    fn endless_noise_is_bounded_and_counted() {
        let noise = vec![0xAB; 10 * MAX_ENCODED];
        let mut d = FrameDecoder::new();
        let mut errors = 0;
        d.push(&noise, |r| {
            assert_eq!(r, Err(FrameError::Oversize));
            errors += 1;
        });
        assert_eq!(errors, 1);
        let mut good = Vec::new();
        encode_frame(1, 1, &[], &mut good);
        let mut got = 0;
        d.push(&[0], |_| {});
        d.push(&good, |r| {
            assert!(r.is_ok());
            got += 1;
        });
        assert_eq!(got, 1);
    }

    proptest! {
        #[test]
        fn frames_round_trip(t in any::<u8>(), seq in any::<u16>(), payload in proptest::collection::vec(any::<u8>(), 0..=MAX_PAYLOAD)) {
            let mut out = Vec::new();
            encode_frame(t, seq, &payload, &mut out);
            prop_assert!(out.len() <= MAX_ENCODED + 1);
            let (frames, _) = decode_all(&out);
            prop_assert_eq!(frames, vec![RawFrame { msg_type: t, seq, payload }]);
        }

        #[test]
        fn arbitrary_bytes_never_panic(data in proptest::collection::vec(any::<u8>(), 0..2000)) {
            let _ = decode_all(&data);
        }

        #[test]
        fn a_corrupted_byte_is_caught_and_the_next_frame_survives(payload in proptest::collection::vec(any::<u8>(), 1..60), pos in any::<prop::sample::Index>(), flip in 1u8..=255) {
            let mut first = Vec::new();
            encode_frame(0x83, 1, &payload, &mut first);
            let i = pos.index(first.len() - 1); // not the delimiter
            first[i] ^= flip;
            let mut second = Vec::new();
            encode_frame(0x83, 2, &payload, &mut second);
            let mut wire = first.clone();
            wire.extend_from_slice(&second);
            let (frames, _) = decode_all(&wire);
            // The corrupted frame never decodes as the original; the second always arrives.
            prop_assert!(frames.iter().all(|f| f.seq != 1 || f.payload != payload));
            prop_assert!(frames.iter().any(|f| f.seq == 2 && f.payload == payload));
        }
    }
}
