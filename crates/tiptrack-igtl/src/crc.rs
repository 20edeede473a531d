//! CRC-64 over the message body.
//!
//! Spec (header.md): ECMA-182 polynomial 0x42F0E1EBA9EA3693, MSB-first (not reflected), initial
//! value 0, no final xor. It covers the whole body, i.e. extended header, content and metadata.

/// ECMA-182 generator polynomial, MSB-first.
pub const POLY: u64 = 0x42F0_E1EB_A9EA_3693;

/// One entry per leading byte, built at compile time so the hot path is a lookup and a shift.
const TABLE: [u64; 256] = build_table();

const fn build_table() -> [u64; 256] {
    let mut table = [0u64; 256];
    let mut i = 0;
    while i < 256 {
        let mut crc = (i as u64) << 56;
        let mut bit = 0;
        while bit < 8 {
            crc = if crc & (1 << 63) != 0 { (crc << 1) ^ POLY } else { crc << 1 };
            bit += 1;
        }
        table[i] = crc;
        i += 1;
    }
    table
}

/// Continue a CRC over more bytes; `crc64(a ++ b) == crc64_update(crc64(a), b)`.
pub fn crc64_update(mut crc: u64, bytes: &[u8]) -> u64 {
    for &b in bytes {
        crc = TABLE[((crc >> 56) as u8 ^ b) as usize] ^ (crc << 8);
    }
    crc
}

/// CRC-64/ECMA-182 of `bytes`, as written in the header's CRC field.
pub fn crc64(bytes: &[u8]) -> u64 {
    crc64_update(0, bytes)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Bit-at-a-time reference, written straight from the polynomial definition.
    fn bitwise(bytes: &[u8]) -> u64 {
        let mut crc = 0u64;
        for &b in bytes {
            crc ^= (b as u64) << 56;
            for _ in 0..8 {
                crc = if crc & (1 << 63) != 0 { (crc << 1) ^ POLY } else { crc << 1 };
            }
        }
        crc
    }

    #[test]
    fn check_value() {
        // The catalogued check value of CRC-64/ECMA-182 over "123456789".
        assert_eq!(crc64(b"123456789"), 0x6C40_DF5F_0B49_7347);
        assert_eq!(crc64(b""), 0);
    }

    #[test]
    fn table_matches_bitwise_and_is_incremental() {
        let data: Vec<u8> = (0..1000u32).map(|i| (i * 7919 % 251) as u8).collect();
        assert_eq!(crc64(&data), bitwise(&data));
        let (a, b) = data.split_at(333);
        assert_eq!(crc64_update(crc64(a), b), crc64(&data));
    }
}
