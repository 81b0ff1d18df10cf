//! CRC-16/CCITT-FALSE (also called CRC-16/IBM-3740): poly 0x1021, init 0xFFFF,
//! no reflection, no final xor. Check value over "123456789": 0x29B1.
//!
//! Chosen because every MCU vendor's CRC peripheral and code library has it;
//! the bridge firmware computes it over the frame body before COBS encoding.

/// Table for the byte-at-a-time algorithm, built at compile time.
const TABLE: [u16; 256] = {
    let mut t = [0u16; 256];
    let mut i = 0;
    while i < 256 {
        let mut c = (i as u16) << 8;
        let mut k = 0;
        while k < 8 {
            c = if c & 0x8000 != 0 { (c << 1) ^ 0x1021 } else { c << 1 };
            k += 1;
        }
        t[i] = c;
        i += 1;
    }
    t
};

/// CRC-16/CCITT-FALSE of `data`.
pub fn crc16(data: &[u8]) -> u16 {
    data.iter().fold(0xFFFF, |crc, &b| (crc << 8) ^ TABLE[usize::from((crc >> 8) as u8 ^ b)])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn check_value() {
        assert_eq!(crc16(b"123456789"), 0x29B1);
        assert_eq!(crc16(b""), 0xFFFF);
    }

    #[test]
    fn bitwise_reference_agrees() {
        let bitwise = |data: &[u8]| {
            let mut crc: u16 = 0xFFFF;
            for &b in data {
                crc ^= u16::from(b) << 8;
                for _ in 0..8 {
                    crc = if crc & 0x8000 != 0 { (crc << 1) ^ 0x1021 } else { crc << 1 };
                }
            }
            crc
        };
        let data: Vec<u8> = (0..=255u8).chain(0..100).collect();
        assert_eq!(crc16(&data), bitwise(&data));
    }
}
