//! Consistent Overhead Byte Stuffing (Cheshire & Baker, 1999).
//!
//! Removes every 0x00 from a frame so that 0x00 can delimit frames on the
//! wire: a receiver that joins mid-stream, or loses bytes, resynchronises at
//! the next 0x00. Overhead: one byte per 254, plus one.

/// Encodes `data` (which may contain zeros) into `out`, without the delimiter.
pub fn encode(data: &[u8], out: &mut Vec<u8>) {
    let mut code_pos = out.len();
    out.push(0); // placeholder for the first code byte
    let mut code: u8 = 1;
    for &b in data {
        if b == 0 {
            out[code_pos] = code;
            code_pos = out.len();
            out.push(0);
            code = 1;
        } else {
            out.push(b);
            code += 1;
            if code == 0xFF {
                out[code_pos] = code;
                code_pos = out.len();
                out.push(0);
                code = 1;
            }
        }
    }
    out[code_pos] = code;
}

/// Why a COBS block could not be decoded.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CobsError {
    /// A code byte of 0, which encoding never produces.
    ZeroCode,
    /// A code byte pointing past the end of the block.
    Truncated,
}

/// Decodes one block (without its delimiter) into `out`.
pub fn decode(data: &[u8], out: &mut Vec<u8>) -> Result<(), CobsError> {
    out.clear();
    let mut i = 0;
    while i < data.len() {
        let code = data[i];
        if code == 0 {
            return Err(CobsError::ZeroCode);
        }
        let end = i + usize::from(code);
        if end > data.len() {
            return Err(CobsError::Truncated);
        }
        out.extend_from_slice(&data[i + 1..end]);
        i = end;
        // A code below 0xFF means a zero followed, except at the very end.
        if code < 0xFF && i < data.len() {
            out.push(0);
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn known_vectors() {
        // From the COBS paper and Wikipedia's table.
        let cases: [(&[u8], &[u8]); 5] = [
            (&[0x00], &[0x01, 0x01]),
            (&[0x00, 0x00], &[0x01, 0x01, 0x01]),
            (&[0x11, 0x22, 0x00, 0x33], &[0x03, 0x11, 0x22, 0x02, 0x33]),
            (&[0x11, 0x00, 0x00, 0x00], &[0x02, 0x11, 0x01, 0x01, 0x01]),
            (&[], &[0x01]),
        ];
        for (raw, enc) in cases {
            let mut out = Vec::new();
            encode(raw, &mut out);
            assert_eq!(out, enc, "{raw:?}");
            let mut back = Vec::new();
            decode(enc, &mut back).expect("valid block");
            assert_eq!(back, raw);
        }
    }

    #[test]
    fn long_runs_without_zeros() {
        let raw: Vec<u8> = (0..600).map(|i| (i % 255 + 1) as u8).collect();
        let mut out = Vec::new();
        encode(&raw, &mut out);
        assert!(!out.contains(&0));
        assert!(out.len() <= raw.len() + raw.len() / 254 + 1);
        let mut back = Vec::new();
        decode(&out, &mut back).expect("valid");
        assert_eq!(back, raw);
    }

    proptest! {
        #[test]
        fn round_trip(raw in proptest::collection::vec(any::<u8>(), 0..700)) {
            let mut out = Vec::new();
            encode(&raw, &mut out);
            prop_assert!(!out.contains(&0));
            let mut back = Vec::new();
            decode(&out, &mut back).expect("own encoding decodes");
            prop_assert_eq!(back, raw);
        }

        #[test]
        fn decoding_garbage_never_panics(data in proptest::collection::vec(any::<u8>(), 0..300)) {
            let mut out = Vec::new();
            let _ = decode(&data, &mut out);
        }
    }
}
