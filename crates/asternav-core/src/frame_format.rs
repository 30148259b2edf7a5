//! Raw camera frame decoding: V4L2 pixel formats (mono and Bayer, 8 to 16 bit, unpacked and
//! MIPI CSI-2 packed) into the linear mono intensity every image in the system uses,
//! (DN − black level) / (white level − black level). The V4L2 frame source hands its
//! buffers here; this module owns the byte layouts and never touches a device.

/// Why a frame could not be decoded. Raw buffers come from drivers and, in tests, from a
/// fuzzer, so every malformed input ends here rather than in a panic.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum FrameFormatError {
    /// The FourCC names no format this decoder knows.
    #[error("unsupported pixel format {}", fourcc_text(*code))]
    UnsupportedFourcc {
        /// The four bytes as the driver reported them.
        code: [u8; 4],
    },
    /// A frame with no pixels.
    #[error("frame size {width_px} × {height_px} px is empty")]
    EmptyFrame {
        /// Columns.
        width_px: usize,
        /// Rows.
        height_px: usize,
    },
    /// A Bayer frame whose sides are not even, so 2 × 2 binning would drop sites.
    #[error("Bayer frame size {width_px} × {height_px} px must have even sides")]
    OddBayerSize {
        /// Columns.
        width_px: usize,
        /// Rows.
        height_px: usize,
    },
    /// `bytes_per_line` cannot hold one line of the format.
    #[error("bytes_per_line {bytes_per_line} is below the {minimum} bytes one line needs")]
    StrideTooSmall {
        /// The layout's stride.
        bytes_per_line: usize,
        /// The smallest stride the format and width allow.
        minimum: usize,
    },
    /// The raw buffer ends before the last line does.
    #[error("raw buffer has {len} bytes, the frame needs {needed}")]
    BufferTooShort {
        /// Bytes given.
        len: usize,
        /// Bytes the layout reads.
        needed: usize,
    },
    /// The output slice does not match [`PixelFormat::output_size`].
    #[error("output has {len} values, the decoded frame has {expected}")]
    OutputLength {
        /// Values given.
        len: usize,
        /// Width × height of the decoded frame.
        expected: usize,
    },
    /// The black level leaves no range below the format's white level.
    #[error("black_level_dn {black_level_dn} must be below the white level {white_level_dn}")]
    BlackLevel {
        /// The black level given.
        black_level_dn: u16,
        /// The format's largest value.
        white_level_dn: u16,
    },
    /// Sizes so large that the byte count overflows.
    #[error("frame size {width_px} × {height_px} px overflows the address space")]
    TooLarge {
        /// Columns.
        width_px: usize,
        /// Rows.
        height_px: usize,
    },
}

fn fourcc_text(code: [u8; 4]) -> String {
    code.iter()
        .flat_map(|b| b.escape_ascii())
        .map(char::from)
        .collect()
}

/// The colour filter order of a Bayer sensor's top-left 2 × 2 block, read row by row.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum BayerPattern {
    /// R G / G B.
    Rggb,
    /// B G / G R (the IMX477).
    Bggr,
    /// G R / B G.
    Grbg,
    /// G B / R G.
    Gbrg,
}

/// A raw V4L2 pixel format.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum PixelFormat {
    /// 8-bit mono, `GREY`.
    Grey,
    /// 10-bit mono in the low bits of 16-bit little-endian words, `Y10 `.
    Y10,
    /// 12-bit mono in 16-bit little-endian words, `Y12 `.
    Y12,
    /// 16-bit mono, little-endian, `Y16 `.
    Y16,
    /// 10-bit mono, MIPI CSI-2 packed (4 pixels in 5 bytes), `Y10P`.
    Y10Packed,
    /// 10-bit Bayer in 16-bit little-endian words: `RG10`, `BG10`, `BA10` (GRBG), `GB10`.
    Bayer10 {
        /// Colour filter order.
        pattern: BayerPattern,
    },
    /// 12-bit Bayer in 16-bit little-endian words: `RG12`, `BG12`, `BA12` (GRBG), `GB12`.
    Bayer12 {
        /// Colour filter order.
        pattern: BayerPattern,
    },
    /// 10-bit Bayer, MIPI CSI-2 packed (4 pixels in 5 bytes): `pRAA`, `pBAA`, `pgAA` (GRBG),
    /// `pGAA` (GBRG).
    Bayer10Packed {
        /// Colour filter order.
        pattern: BayerPattern,
    },
    /// 12-bit Bayer, MIPI CSI-2 packed (2 pixels in 3 bytes): `pRCC`, `pBCC`, `pgCC` (GRBG),
    /// `pGCC` (GBRG).
    Bayer12Packed {
        /// Colour filter order.
        pattern: BayerPattern,
    },
}

/// How the pixels of one line sit in its bytes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Packing {
    U8,
    U16Le,
    /// 4 pixels in 5 bytes: four MSB bytes, then one byte of 2-bit LSBs (pixel 0 lowest).
    Mipi10,
    /// 2 pixels in 3 bytes: two MSB bytes, then one byte of 4-bit LSBs (pixel 0 lowest).
    Mipi12,
}

impl Packing {
    /// Bytes one line of `width_px` pixels needs, or `None` on overflow.
    fn line_bytes(self, width_px: usize) -> Option<usize> {
        match self {
            Self::U8 => Some(width_px),
            Self::U16Le => width_px.checked_mul(2),
            Self::Mipi10 => width_px.div_ceil(4).checked_mul(5),
            Self::Mipi12 => width_px.div_ceil(2).checked_mul(3),
        }
    }
}

/// Bayer suffixes in the order of [`BayerPattern`]'s variants, for table lookups.
const PATTERNS: [BayerPattern; 4] = [
    BayerPattern::Rggb,
    BayerPattern::Bggr,
    BayerPattern::Grbg,
    BayerPattern::Gbrg,
];

/// FourCC prefixes per pattern: V4L2 spells GRBG `BA..` and `pg..`, not `GR..`.
const BAYER_UNPACKED_PREFIX: [[u8; 2]; 4] = [*b"RG", *b"BG", *b"BA", *b"GB"];
const BAYER_PACKED_PREFIX: [[u8; 2]; 4] = [*b"pR", *b"pB", *b"pg", *b"pG"];

impl PixelFormat {
    /// The format of a V4L2 FourCC (the trailing space in `Y10 ` is part of the code).
    ///
    /// # Errors
    /// [`FrameFormatError::UnsupportedFourcc`] for any other code.
    pub fn from_fourcc(code: [u8; 4]) -> Result<Self, FrameFormatError> {
        match &code {
            b"GREY" => return Ok(Self::Grey),
            b"Y10 " => return Ok(Self::Y10),
            b"Y12 " => return Ok(Self::Y12),
            b"Y16 " => return Ok(Self::Y16),
            b"Y10P" => return Ok(Self::Y10Packed),
            _ => {}
        }
        let prefix = [code[0], code[1]];
        let suffix = [code[2], code[3]];
        let unpacked = BAYER_UNPACKED_PREFIX.iter().position(|p| *p == prefix);
        let packed = BAYER_PACKED_PREFIX.iter().position(|p| *p == prefix);
        match (unpacked, packed, &suffix) {
            (Some(i), _, b"10") => Ok(Self::Bayer10 {
                pattern: PATTERNS[i],
            }),
            (Some(i), _, b"12") => Ok(Self::Bayer12 {
                pattern: PATTERNS[i],
            }),
            (_, Some(i), b"AA") => Ok(Self::Bayer10Packed {
                pattern: PATTERNS[i],
            }),
            (_, Some(i), b"CC") => Ok(Self::Bayer12Packed {
                pattern: PATTERNS[i],
            }),
            _ => Err(FrameFormatError::UnsupportedFourcc { code }),
        }
    }

    /// The V4L2 FourCC.
    pub fn fourcc(&self) -> [u8; 4] {
        let bayer = |prefixes: &[[u8; 2]; 4], pattern: BayerPattern, suffix: &[u8; 2]| {
            let [a, b] = prefixes[pattern_index(pattern)];
            [a, b, suffix[0], suffix[1]]
        };
        match *self {
            Self::Grey => *b"GREY",
            Self::Y10 => *b"Y10 ",
            Self::Y12 => *b"Y12 ",
            Self::Y16 => *b"Y16 ",
            Self::Y10Packed => *b"Y10P",
            Self::Bayer10 { pattern } => bayer(&BAYER_UNPACKED_PREFIX, pattern, b"10"),
            Self::Bayer12 { pattern } => bayer(&BAYER_UNPACKED_PREFIX, pattern, b"12"),
            Self::Bayer10Packed { pattern } => bayer(&BAYER_PACKED_PREFIX, pattern, b"AA"),
            Self::Bayer12Packed { pattern } => bayer(&BAYER_PACKED_PREFIX, pattern, b"CC"),
        }
    }

    /// The decoded frame's (width, height) for a raw frame of `width × height` pixels:
    /// Bayer frames are binned 2 × 2, mono frames keep their size.
    pub fn output_size(&self, width: usize, height: usize) -> (usize, usize) {
        if self.is_bayer() {
            (width / 2, height / 2)
        } else {
            (width, height)
        }
    }

    /// The largest raw value, 2^bits − 1.
    pub fn white_level_dn(&self) -> u16 {
        match self {
            Self::Grey => 255,
            Self::Y10 | Self::Y10Packed | Self::Bayer10 { .. } | Self::Bayer10Packed { .. } => 1023,
            Self::Y12 | Self::Bayer12 { .. } | Self::Bayer12Packed { .. } => 4095,
            Self::Y16 => u16::MAX,
        }
    }

    /// The smallest `bytes_per_line` for frames `width_px` wide, or `None` on overflow.
    pub fn min_bytes_per_line(&self, width_px: usize) -> Option<usize> {
        self.packing().line_bytes(width_px)
    }

    fn is_bayer(&self) -> bool {
        matches!(
            self,
            Self::Bayer10 { .. }
                | Self::Bayer12 { .. }
                | Self::Bayer10Packed { .. }
                | Self::Bayer12Packed { .. }
        )
    }

    fn packing(&self) -> Packing {
        match self {
            Self::Grey => Packing::U8,
            Self::Y10 | Self::Y12 | Self::Y16 | Self::Bayer10 { .. } | Self::Bayer12 { .. } => {
                Packing::U16Le
            }
            Self::Y10Packed | Self::Bayer10Packed { .. } => Packing::Mipi10,
            Self::Bayer12Packed { .. } => Packing::Mipi12,
        }
    }
}

fn pattern_index(pattern: BayerPattern) -> usize {
    match pattern {
        BayerPattern::Rggb => 0,
        BayerPattern::Bggr => 1,
        BayerPattern::Grbg => 2,
        BayerPattern::Gbrg => 3,
    }
}

/// Where a raw frame's pixels sit in its buffer.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FrameLayout {
    /// Pixel format.
    pub format: PixelFormat,
    /// Raw columns (sensor sites, before any binning).
    pub width_px: usize,
    /// Raw rows.
    pub height_px: usize,
    /// Stride between line starts, bytes; at least [`PixelFormat::min_bytes_per_line`]
    /// (drivers pad lines for alignment).
    pub bytes_per_line: usize,
}

impl FrameLayout {
    /// Checks the layout and returns (bytes one line holds, bytes the whole frame reads):
    /// the last line needs no padding after it.
    fn check(&self) -> Result<(usize, usize), FrameFormatError> {
        let (width_px, height_px) = (self.width_px, self.height_px);
        if width_px == 0 || height_px == 0 {
            return Err(FrameFormatError::EmptyFrame {
                width_px,
                height_px,
            });
        }
        if self.format.is_bayer() && (width_px % 2 != 0 || height_px % 2 != 0) {
            return Err(FrameFormatError::OddBayerSize {
                width_px,
                height_px,
            });
        }
        let too_large = FrameFormatError::TooLarge {
            width_px,
            height_px,
        };
        let line = self
            .format
            .min_bytes_per_line(width_px)
            .ok_or(too_large.clone())?;
        if self.bytes_per_line < line {
            return Err(FrameFormatError::StrideTooSmall {
                bytes_per_line: self.bytes_per_line,
                minimum: line,
            });
        }
        let needed = (height_px - 1)
            .checked_mul(self.bytes_per_line)
            .and_then(|n| n.checked_add(line))
            .ok_or(too_large)?;
        Ok((line, needed))
    }
}

/// Decodes one raw buffer into linear mono values in [0, 1],
/// (DN − black_level) / (white − black) clamped, written row-major into the caller-owned
/// `out` of [`PixelFormat::output_size`] (nothing is allocated).
///
/// Bayer frames are binned 2 × 2 into the mean of the four sites whatever the pattern: with
/// the IR-cut filter removed, the 850 nm projector light passes the red, green and blue dyes
/// about equally, so every site measures the same IR image and demosaicing would only add
/// interpolation noise. The mean is taken over raw values before the black level comes off.
///
/// # Errors
/// A [`FrameFormatError`] for an empty or odd-sized Bayer frame, a stride below one line, a
/// buffer shorter than the layout reads, an `out` of the wrong length, or a black level at or
/// above the white level.
pub fn decode(
    layout: &FrameLayout,
    black_level_dn: u16,
    raw: &[u8],
    out: &mut [f32],
) -> Result<(), FrameFormatError> {
    let (line_bytes, needed) = layout.check()?;
    if raw.len() < needed {
        return Err(FrameFormatError::BufferTooShort {
            len: raw.len(),
            needed,
        });
    }
    let format = layout.format;
    let (out_width, out_height) = format.output_size(layout.width_px, layout.height_px);
    let expected = out_width * out_height;
    if out.len() != expected {
        return Err(FrameFormatError::OutputLength {
            len: out.len(),
            expected,
        });
    }
    let white_level_dn = format.white_level_dn();
    if black_level_dn >= white_level_dn {
        return Err(FrameFormatError::BlackLevel {
            black_level_dn,
            white_level_dn,
        });
    }
    let to_linear = Linear::new(black_level_dn, white_level_dn);
    let line = |row: usize| &raw[row * layout.bytes_per_line..][..line_bytes];
    let binned = format.is_bayer();
    // One monomorphised loop per packing keeps the per-pixel read free of format branches.
    match format.packing() {
        Packing::U8 => convert(line, binned, out_width, to_linear, out, |l, i| {
            u32::from(l[i])
        }),
        Packing::U16Le => convert(line, binned, out_width, to_linear, out, |l, i| {
            u32::from(u16::from_le_bytes([l[2 * i], l[2 * i + 1]]))
        }),
        Packing::Mipi10 => convert(line, binned, out_width, to_linear, out, |l, i| {
            let group = 5 * (i / 4);
            let lane = i % 4;
            (u32::from(l[group + lane]) << 2) | ((u32::from(l[group + 4]) >> (2 * lane)) & 0b11)
        }),
        Packing::Mipi12 => convert(line, binned, out_width, to_linear, out, |l, i| {
            let group = 3 * (i / 2);
            let lane = i % 2;
            (u32::from(l[group + lane]) << 4) | ((u32::from(l[group + 2]) >> (4 * lane)) & 0xF)
        }),
    }
    Ok(())
}

/// Writes every output row from its raw line (mono) or line pair (Bayer, 2 × 2 mean);
/// `read(line, column)` returns one site's DN. The caller has checked every index.
fn convert<'a>(
    line: impl Fn(usize) -> &'a [u8],
    binned: bool,
    out_width: usize,
    to_linear: Linear,
    out: &mut [f32],
    read: impl Fn(&[u8], usize) -> u32,
) {
    for (row, out_row) in out.chunks_exact_mut(out_width).enumerate() {
        if binned {
            let (top, bottom) = (line(2 * row), line(2 * row + 1));
            for (column, value) in out_row.iter_mut().enumerate() {
                let (left, right) = (2 * column, 2 * column + 1);
                let sum =
                    read(top, left) + read(top, right) + read(bottom, left) + read(bottom, right);
                // Sums of four 16-bit values are below 2^18, exact in f32.
                *value = to_linear.apply(sum as f32 * 0.25);
            }
        } else {
            let raw_line = line(row);
            for (column, value) in out_row.iter_mut().enumerate() {
                *value = to_linear.apply(read(raw_line, column) as f32);
            }
        }
    }
}

/// (DN − black) / (white − black), clamped to [0, 1].
#[derive(Debug, Clone, Copy)]
struct Linear {
    black_dn: f32,
    inv_range: f32,
}

impl Linear {
    fn new(black_level_dn: u16, white_level_dn: u16) -> Self {
        Self {
            black_dn: f32::from(black_level_dn),
            inv_range: 1.0 / f32::from(white_level_dn - black_level_dn),
        }
    }

    fn apply(self, dn: f32) -> f32 {
        ((dn - self.black_dn) * self.inv_range).clamp(0.0, 1.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const ALL_PATTERNS: [BayerPattern; 4] = PATTERNS;

    fn layout(
        format: PixelFormat,
        width_px: usize,
        height_px: usize,
        stride: usize,
    ) -> FrameLayout {
        FrameLayout {
            format,
            width_px,
            height_px,
            bytes_per_line: stride,
        }
    }

    fn decoded(layout: &FrameLayout, black_level_dn: u16, raw: &[u8]) -> Vec<f32> {
        let (w, h) = layout.format.output_size(layout.width_px, layout.height_px);
        let mut out = vec![f32::NAN; w * h];
        decode(layout, black_level_dn, raw, &mut out).unwrap();
        out
    }

    fn assert_close(got: &[f32], want: &[f64]) {
        assert_eq!(got.len(), want.len(), "{got:?} vs {want:?}");
        for (g, w) in got.iter().zip(want) {
            assert!((f64::from(*g) - w).abs() < 1e-6, "{got:?} vs {want:?}");
        }
    }

    #[test]
    fn fourccs_match_videodev2() {
        let cases: [(&[u8; 4], PixelFormat); 10] = [
            (b"GREY", PixelFormat::Grey),
            (b"Y10 ", PixelFormat::Y10),
            (b"Y16 ", PixelFormat::Y16),
            (b"Y10P", PixelFormat::Y10Packed),
            (
                b"RG10",
                PixelFormat::Bayer10 {
                    pattern: BayerPattern::Rggb,
                },
            ),
            (
                b"BA10",
                PixelFormat::Bayer10 {
                    pattern: BayerPattern::Grbg,
                },
            ),
            (
                b"BG12",
                PixelFormat::Bayer12 {
                    pattern: BayerPattern::Bggr,
                },
            ),
            (
                b"pRAA",
                PixelFormat::Bayer10Packed {
                    pattern: BayerPattern::Rggb,
                },
            ),
            (
                b"pgAA",
                PixelFormat::Bayer10Packed {
                    pattern: BayerPattern::Grbg,
                },
            ),
            (
                b"pGCC",
                PixelFormat::Bayer12Packed {
                    pattern: BayerPattern::Gbrg,
                },
            ),
        ];
        for (code, format) in cases {
            assert_eq!(PixelFormat::from_fourcc(*code), Ok(format));
            assert_eq!(&format.fourcc(), code);
        }
        for pattern in ALL_PATTERNS {
            for format in [
                PixelFormat::Bayer10 { pattern },
                PixelFormat::Bayer12 { pattern },
                PixelFormat::Bayer10Packed { pattern },
                PixelFormat::Bayer12Packed { pattern },
            ] {
                assert_eq!(PixelFormat::from_fourcc(format.fourcc()), Ok(format));
            }
        }
        // GRBG is 'BA10' in V4L2; 'GR10' and 'Y10' without its space are not formats.
        for code in [*b"GR10", *b"Y10\0", *b"YUYV", *b"pRBB"] {
            assert_eq!(
                PixelFormat::from_fourcc(code),
                Err(FrameFormatError::UnsupportedFourcc { code })
            );
        }
        let message = PixelFormat::from_fourcc(*b"Y10\0").unwrap_err().to_string();
        assert!(message.contains("Y10\\x00"), "{message}");
    }

    #[test]
    fn output_size_bins_bayer_only() {
        assert_eq!(PixelFormat::Y16.output_size(640, 480), (640, 480));
        let bayer = PixelFormat::Bayer12Packed {
            pattern: BayerPattern::Bggr,
        };
        assert_eq!(bayer.output_size(4056, 3040), (2028, 1520));
    }

    #[test]
    fn grey_with_stride_padding_and_black_level() {
        // Two lines of 2 px, stride 4; the padding bytes (99) must be skipped and the last
        // line needs no padding after it.
        let raw = [10, 20, 99, 99, 255, 5];
        let out = decoded(&layout(PixelFormat::Grey, 2, 2, 4), 10, &raw);
        assert_close(&out, &[0.0, 10.0 / 245.0, 1.0, 0.0]);
    }

    #[test]
    fn sixteen_bit_words_are_little_endian() {
        // Y10: 0x03FF = 1023 (white), 0x0200 = 512; black level 64.
        let raw = [0xFF, 0x03, 0x00, 0x02];
        let out = decoded(&layout(PixelFormat::Y10, 2, 1, 4), 64, &raw);
        assert_close(&out, &[1.0, 448.0 / 959.0]);
        // Y16: 0x8000 = 32768; a sensor value above a 10-bit white level clamps to 1.
        let out = decoded(&layout(PixelFormat::Y16, 1, 1, 2), 0, &[0x00, 0x80]);
        assert_close(&out, &[32768.0 / 65535.0]);
        let out = decoded(&layout(PixelFormat::Y10, 1, 1, 2), 0, &[0xFF, 0xFF]);
        assert_close(&out, &[1.0]);
    }

    #[test]
    fn mipi10_packing_bit_by_bit() {
        // Pixels 513 = 0b10000000_01, 2 = 0b00000000_10, 1020 = 0b11111111_00,
        // 3 = 0b00000000_11; the fifth byte holds the LSB pairs, pixel 0 lowest:
        // 0b11_00_10_01. A sixth pixel (1023) starts a second, partial group.
        let raw = [0x80, 0x00, 0xFF, 0x00, 0b1100_1001, 0xFF, 0, 0, 0, 0b11];
        let format = PixelFormat::Y10Packed;
        assert_eq!(format.min_bytes_per_line(5), Some(10));
        let out = decoded(&layout(format, 5, 1, 10), 0, &raw);
        let want: Vec<f64> = [513.0, 2.0, 1020.0, 3.0, 1023.0]
            .iter()
            .map(|dn| dn / 1023.0)
            .collect();
        assert_close(&out, &want);
    }

    #[test]
    fn bayer12_packed_bins_2x2_bit_by_bit() {
        // Row 0: 0xABC, 0x123 -> MSBs 0xAB, 0x12, then LSB nibbles (pixel 0 low): 0x3C.
        // Row 1: 0x000, 0xFFF -> 0x00, 0xFF, 0xF0. One padding byte per line.
        let raw = [0xAB, 0x12, 0x3C, 0x77, 0x00, 0xFF, 0xF0];
        let format = PixelFormat::Bayer12Packed {
            pattern: BayerPattern::Bggr,
        };
        let out = decoded(&layout(format, 2, 2, 4), 256, &raw);
        let mean = f64::from(0xABC + 0x123 + 0xFFF) / 4.0;
        assert_close(&out, &[(mean - 256.0) / (4095.0 - 256.0)]);
    }

    #[test]
    fn bayer10_unpacked_and_packed_agree_with_hand_means() {
        // 4 × 2 sites: two 2 × 2 blocks, [[0, 100], [200, 300]] and [[1023, 1023], [1023, 3]].
        let sites: [[u16; 4]; 2] = [[0, 100, 1023, 1023], [200, 300, 1023, 3]];
        let want = [150.0 / 1023.0, 768.0 / 1023.0];
        // Unpacked, stride 10 (two padding bytes per line).
        let mut raw = Vec::new();
        for row in sites {
            for dn in row {
                raw.extend_from_slice(&dn.to_le_bytes());
            }
            raw.extend_from_slice(&[0xEE, 0xEE]);
        }
        let format = PixelFormat::Bayer10 {
            pattern: BayerPattern::Rggb,
        };
        assert_close(&decoded(&layout(format, 4, 2, 10), 0, &raw), &want);
        // Packed: four MSB bytes then the LSB pairs.
        let mut raw = Vec::new();
        for row in sites {
            raw.extend(row.iter().map(|dn| (dn >> 2) as u8));
            raw.push(
                row.iter()
                    .enumerate()
                    .fold(0u8, |acc, (i, dn)| acc | (((dn & 0b11) as u8) << (2 * i))),
            );
        }
        let format = PixelFormat::Bayer10Packed {
            pattern: BayerPattern::Rggb,
        };
        assert_close(&decoded(&layout(format, 4, 2, 5), 0, &raw), &want);
    }

    #[test]
    fn malformed_layouts_are_errors() {
        let grey = PixelFormat::Grey;
        let bayer = PixelFormat::Bayer10 {
            pattern: BayerPattern::Bggr,
        };
        let mut out = [0.0f32; 4];
        let cases = [
            (
                layout(grey, 2, 2, 2),
                0,
                &[0u8; 3][..],
                4,
                FrameFormatError::BufferTooShort { len: 3, needed: 4 },
            ),
            (
                layout(PixelFormat::Y16, 2, 2, 3),
                0,
                &[0u8; 8][..],
                4,
                FrameFormatError::StrideTooSmall {
                    bytes_per_line: 3,
                    minimum: 4,
                },
            ),
            (
                layout(bayer, 3, 2, 6),
                0,
                &[0u8; 12][..],
                1,
                FrameFormatError::OddBayerSize {
                    width_px: 3,
                    height_px: 2,
                },
            ),
            (
                layout(grey, 2, 2, 2),
                0,
                &[0u8; 4][..],
                3,
                FrameFormatError::OutputLength {
                    len: 3,
                    expected: 4,
                },
            ),
            (
                layout(grey, 2, 2, 2),
                255,
                &[0u8; 4][..],
                4,
                FrameFormatError::BlackLevel {
                    black_level_dn: 255,
                    white_level_dn: 255,
                },
            ),
            (
                layout(grey, 0, 2, 2),
                0,
                &[0u8; 4][..],
                0,
                FrameFormatError::EmptyFrame {
                    width_px: 0,
                    height_px: 2,
                },
            ),
            (
                layout(PixelFormat::Y16, usize::MAX / 2 + 1, 1, usize::MAX),
                0,
                &[0u8; 4][..],
                0,
                FrameFormatError::TooLarge {
                    width_px: usize::MAX / 2 + 1,
                    height_px: 1,
                },
            ),
            (
                layout(grey, 1, usize::MAX, 2),
                0,
                &[0u8; 4][..],
                0,
                FrameFormatError::TooLarge {
                    width_px: 1,
                    height_px: usize::MAX,
                },
            ),
        ];
        for (layout, black, raw, out_len, want) in cases {
            let got = decode(&layout, black, raw, &mut out[..out_len]);
            assert_eq!(got, Err(want), "{layout:?}");
        }
    }

    #[test]
    fn random_layouts_never_panic_and_stay_in_range() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let codes = [
            *b"GREY", *b"Y10 ", *b"Y12 ", *b"Y16 ", *b"Y10P", *b"BG10", *b"GB12", *b"pRAA",
            *b"pBCC",
        ];
        let mut decoded_ok = 0;
        for _ in 0..2000 {
            let format = PixelFormat::from_fourcc(codes[rng.random_range(0..codes.len())]).unwrap();
            let (w, h) = (rng.random_range(0..9), rng.random_range(0..9));
            let stride = rng.random_range(0..24);
            let raw: Vec<u8> = (0..rng.random_range(0..200))
                .map(|_| rng.random())
                .collect();
            let (ow, oh) = format.output_size(w, h);
            let mut out = vec![f32::NAN; ow * oh + usize::from(rng.random_bool(0.1))];
            let black = rng.random_range(0..300);
            if decode(&layout(format, w, h, stride), black, &raw, &mut out).is_ok() {
                decoded_ok += 1;
                assert!(
                    out.iter().all(|v| (0.0..=1.0).contains(v)),
                    "{format:?} {out:?}"
                );
            }
        }
        assert!(
            decoded_ok > 100,
            "only {decoded_ok} random layouts were valid"
        );
    }
}
