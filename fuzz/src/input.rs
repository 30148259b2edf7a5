//! Structured values read off the fuzzer's bytes, and the checksums that mutations break.

/// The fuzzer's bytes, consumed from the front. Reads past the end give zeros, so every
/// input, however short, means something.
pub struct Input<'a> {
    bytes: &'a [u8],
}

impl<'a> Input<'a> {
    /// All of `bytes`, unread.
    pub fn new(bytes: &'a [u8]) -> Self {
        Self { bytes }
    }

    /// Whether everything has been read.
    pub fn is_empty(&self) -> bool {
        self.bytes.is_empty()
    }

    /// The next byte, or 0.
    pub fn u8(&mut self) -> u8 {
        self.take(1).first().copied().unwrap_or(0)
    }

    /// The next two bytes, little-endian.
    pub fn u16(&mut self) -> u16 {
        u16::from_le_bytes([self.u8(), self.u8()])
    }

    /// The next four bytes, little-endian.
    pub fn u32(&mut self) -> u32 {
        u32::from_le_bytes([self.u8(), self.u8(), self.u8(), self.u8()])
    }

    /// The next `count` bytes, or fewer at the end.
    pub fn take(&mut self, count: usize) -> &'a [u8] {
        let (head, tail) = self.bytes.split_at(count.min(self.bytes.len()));
        self.bytes = tail;
        head
    }

    /// Everything not read yet.
    pub fn rest(&mut self) -> &'a [u8] {
        self.take(self.bytes.len())
    }
}

/// CRC-32 (IEEE 802.3, reflected, as PNG uses), bit by bit: speed does not matter here.
pub fn crc32(bytes: &[u8]) -> u32 {
    let mut crc = u32::MAX;
    for &byte in bytes {
        crc ^= u32::from(byte);
        for _ in 0..8 {
            crc = if crc & 1 == 1 {
                (crc >> 1) ^ 0xEDB8_8320
            } else {
                crc >> 1
            };
        }
    }
    !crc
}

/// `png` with the CRC of every whole chunk after the 8-byte signature recomputed, so that
/// mutated headers and data reach the decoder instead of stopping at its CRC check. A
/// truncated last chunk is left as it is.
pub fn with_png_crcs(png: &[u8]) -> Vec<u8> {
    let mut fixed = png.to_vec();
    let mut offset = 8;
    while let Some(length) = fixed.get(offset..offset + 4) {
        let length = u32::from_be_bytes([length[0], length[1], length[2], length[3]]) as usize;
        let body = offset + 4..offset + 8 + length;
        let Some(crc_at) = body.end.checked_add(4).filter(|end| *end <= fixed.len()) else {
            break;
        };
        let crc = crc32(&fixed[body.clone()]);
        fixed[body.end..crc_at].copy_from_slice(&crc.to_be_bytes());
        offset = crc_at;
    }
    fixed
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crc32_matches_the_standard_check_value() {
        assert_eq!(crc32(b"123456789"), 0xCBF4_3926);
        // The IEND chunk every PNG ends with.
        assert_eq!(crc32(b"IEND"), 0xAE42_6082);
    }
}
