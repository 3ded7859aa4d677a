//! Pixel conversion to packed RGB8, 3 bytes a pixel, rows without padding: YUYV (BT.601,
//! limited range, integer math), MJPEG (with the standard Huffman tables put in when a UVC
//! camera left them out), and an area-average resize to the size the policy and the live view
//! use.

use std::borrow::Cow;

pub use recorder::RgbImage;

/// Why a frame could not be converted.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ConvertError {
    #[error("a {width}x{height} YUYV frame needs {expected} bytes, got {got}")]
    YuyvSize {
        width: u32,
        height: u32,
        expected: usize,
        got: usize,
    },
    #[error("YUYV pairs pixels, so its width must be even, got {0}")]
    OddWidth(u32),
    #[error("MJPEG frame of {bytes} bytes does not decode: {detail}")]
    Jpeg { bytes: usize, detail: String },
    #[error("MJPEG frame decodes to {0} pixels, neither colour nor grey")]
    JpegPixels(String),
    #[error("an RGB image of {width}x{height} needs {expected} bytes, got {got}")]
    RgbSize {
        width: u32,
        height: u32,
        expected: usize,
        got: usize,
    },
    #[error("cannot resize {from_width}x{from_height} to {to_width}x{to_height}: a side is 0")]
    ZeroSize {
        from_width: u32,
        from_height: u32,
        to_width: u32,
        to_height: u32,
    },
}

/// YUYV (`Y0 U Y1 V` per two pixels, packed rows) to RGB with BT.601 limited-range
/// coefficients in 8.8 fixed point, the form V4L2 cameras deliver it in.
pub fn yuyv_to_rgb(yuyv: &[u8], width: u32, height: u32) -> Result<Vec<u8>, ConvertError> {
    if !width.is_multiple_of(2) {
        return Err(ConvertError::OddWidth(width));
    }
    let expected = width as usize * height as usize * 2;
    if yuyv.len() != expected {
        return Err(ConvertError::YuyvSize {
            width,
            height,
            expected,
            got: yuyv.len(),
        });
    }
    let mut rgb = Vec::with_capacity(expected / 2 * 3);
    for quad in yuyv.chunks_exact(4) {
        let (u, v) = (quad[1], quad[3]);
        rgb.extend_from_slice(&ycbcr_to_rgb(quad[0], u, v));
        rgb.extend_from_slice(&ycbcr_to_rgb(quad[2], u, v));
    }
    Ok(rgb)
}

/// One pixel: Y in 16..=235 and Cb/Cr in 16..=240 stretched to full-range RGB.
fn ycbcr_to_rgb(y: u8, cb: u8, cr: u8) -> [u8; 3] {
    let c = 298 * (i32::from(y) - 16);
    let d = i32::from(cb) - 128;
    let e = i32::from(cr) - 128;
    let clamp = |x: i32| ((x + 128) >> 8).clamp(0, 255) as u8;
    [
        clamp(c + 409 * e),
        clamp(c - 100 * d - 208 * e),
        clamp(c + 516 * d),
    ]
}

/// An MJPEG frame to RGB, its Huffman tables supplied first if it has none.
pub fn mjpeg_to_rgb(jpeg: &[u8]) -> Result<RgbImage, ConvertError> {
    let complete = with_default_huffman_tables(jpeg);
    let mut decoder = jpeg_decoder::Decoder::new(&complete[..]);
    let pixels = decoder.decode().map_err(|e| ConvertError::Jpeg {
        bytes: jpeg.len(),
        detail: e.to_string(),
    })?;
    let info = decoder.info().expect("a decoded JPEG has its header");
    let data = match info.pixel_format {
        jpeg_decoder::PixelFormat::RGB24 => pixels,
        jpeg_decoder::PixelFormat::L8 => pixels.iter().flat_map(|&l| [l, l, l]).collect(),
        other => return Err(ConvertError::JpegPixels(format!("{other:?}"))),
    };
    Ok(RgbImage {
        width: u32::from(info.width),
        height: u32::from(info.height),
        data,
    })
}

/// The JPEG with a DHT segment of the standard tables (JPEG spec Annex K.3, which the MJPEG
/// format fixes) inserted before its first scan, if no DHT precedes that scan. Many UVC cameras
/// omit the tables to save bandwidth. A frame whose markers cannot be walked is returned as it
/// is, for the decoder to report.
pub fn with_default_huffman_tables(jpeg: &[u8]) -> Cow<'_, [u8]> {
    match first_scan_without_tables(jpeg) {
        Some(scan) => {
            let mut complete = Vec::with_capacity(jpeg.len() + DEFAULT_DHT.len());
            complete.extend_from_slice(&jpeg[..scan]);
            complete.extend_from_slice(&DEFAULT_DHT);
            complete.extend_from_slice(&jpeg[scan..]);
            Cow::Owned(complete)
        }
        None => Cow::Borrowed(jpeg),
    }
}

/// Where the first SOS marker starts, if no DHT comes before it.
fn first_scan_without_tables(jpeg: &[u8]) -> Option<usize> {
    const SOI: u8 = 0xd8;
    const SOS: u8 = 0xda;
    const DHT: u8 = 0xc4;
    if jpeg.get(..2)? != [0xff, SOI] {
        return None;
    }
    let mut at = 2;
    loop {
        if *jpeg.get(at)? != 0xff {
            return None;
        }
        match *jpeg.get(at + 1)? {
            // Fill bytes before a marker.
            0xff => at += 1,
            SOS => return Some(at),
            DHT => return None,
            // Every other marker before the scan has a two-byte big-endian length.
            _ => {
                let length = u16::from_be_bytes([*jpeg.get(at + 2)?, *jpeg.get(at + 3)?]);
                at += 2 + usize::from(length);
            }
        }
    }
}

/// Resizes packed RGB by area averaging: each output pixel is the mean of the input area it
/// covers, input pixels cut by its edges counting by the fraction inside, so any ratio works
/// and nothing aliases. (Enlarging works too, as near-nearest-neighbour; cameras only shrink.)
pub fn downscale(
    rgb: &[u8],
    width: u32,
    height: u32,
    to_width: u32,
    to_height: u32,
) -> Result<Vec<u8>, ConvertError> {
    let expected = width as usize * height as usize * 3;
    if rgb.len() != expected {
        return Err(ConvertError::RgbSize {
            width,
            height,
            expected,
            got: rgb.len(),
        });
    }
    if [width, height, to_width, to_height].contains(&0) {
        return Err(ConvertError::ZeroSize {
            from_width: width,
            from_height: height,
            to_width,
            to_height,
        });
    }
    if (width, height) == (to_width, to_height) {
        return Ok(rgb.to_vec());
    }
    // Separable: rows first (to float, so the second pass does not round twice), then columns.
    let columns = box_weights(width, to_width);
    let rows = box_weights(height, to_height);
    let mut narrow = vec![0f32; height as usize * to_width as usize * 3];
    for (src_row, out_row) in rgb
        .chunks_exact(width as usize * 3)
        .zip(narrow.chunks_exact_mut(to_width as usize * 3))
    {
        for (out, weights) in out_row.chunks_exact_mut(3).zip(&columns) {
            for &(x, weight) in weights {
                for c in 0..3 {
                    out[c] += weight * f32::from(src_row[x * 3 + c]);
                }
            }
        }
    }
    let line = to_width as usize * 3;
    let mut out = vec![0u8; to_height as usize * line];
    for (out_row, weights) in out.chunks_exact_mut(line).zip(&rows) {
        for (i, value) in out_row.iter_mut().enumerate() {
            let sum: f32 = weights.iter().map(|&(y, w)| w * narrow[y * line + i]).sum();
            *value = sum.round().clamp(0.0, 255.0) as u8;
        }
    }
    Ok(out)
}

/// For each of `to` output cells along an axis of `from` input cells, the input cells it
/// covers and the share of the output cell each one fills (shares sum to 1).
fn box_weights(from: u32, to: u32) -> Vec<Vec<(usize, f32)>> {
    let scale = f64::from(from) / f64::from(to);
    (0..to)
        .map(|cell| {
            let (start, end) = (f64::from(cell) * scale, f64::from(cell + 1) * scale);
            let last = (end.ceil() as usize).min(from as usize);
            (start.floor() as usize..last)
                .map(|x| {
                    let covered = end.min(x as f64 + 1.0) - start.max(x as f64);
                    (x, (covered / scale) as f32)
                })
                .filter(|&(_, share)| share > 0.0)
                .collect()
        })
        .collect()
}

/// A DHT segment with the four tables of Annex K.3 (K.3.3.1 DC and K.3.3.2 AC, luminance and
/// chrominance), each as class/id, 16 code-length counts, then the symbols.
const DEFAULT_DHT: [u8; 420] = concat([
    &[0xff, 0xc4, 0x01, 0xa2], // the marker, and the length of all after it: 418
    &[0x00],                   // DC, table 0 (luminance): Table K.3
    &[0, 1, 5, 1, 1, 1, 1, 1, 1, 0, 0, 0, 0, 0, 0, 0],
    &DC_SYMBOLS,
    &[0x10], // AC, table 0: Table K.5
    &[0, 2, 1, 3, 3, 2, 4, 3, 5, 5, 4, 4, 0, 0, 1, 0x7d],
    &AC_LUMA_SYMBOLS,
    &[0x01], // DC, table 1 (chrominance): Table K.4
    &[0, 3, 1, 1, 1, 1, 1, 1, 1, 1, 1, 0, 0, 0, 0, 0],
    &DC_SYMBOLS,
    &[0x11], // AC, table 1: Table K.6
    &[0, 2, 1, 2, 4, 4, 3, 4, 7, 5, 4, 4, 0, 1, 2, 0x77],
    &AC_CHROMA_SYMBOLS,
]);

/// The parts one after another; a compile error unless they fill `N` bytes exactly.
const fn concat<const N: usize, const P: usize>(parts: [&[u8]; P]) -> [u8; N] {
    let mut out = [0u8; N];
    let (mut at, mut part) = (0, 0);
    while part < P {
        let mut i = 0;
        while i < parts[part].len() {
            out[at] = parts[part][i];
            at += 1;
            i += 1;
        }
        part += 1;
    }
    assert!(at == N, "the parts do not fill the array");
    out
}

/// Tables K.3 and K.4: the DC symbols, the same for luminance and chrominance.
const DC_SYMBOLS: [u8; 12] = [0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11];

/// Table K.5: the luminance AC symbols.
const AC_LUMA_SYMBOLS: [u8; 162] = [
    0x01, 0x02, 0x03, 0x00, 0x04, 0x11, 0x05, 0x12, 0x21, 0x31, 0x41, 0x06, 0x13, 0x51, 0x61, 0x07,
    0x22, 0x71, 0x14, 0x32, 0x81, 0x91, 0xa1, 0x08, 0x23, 0x42, 0xb1, 0xc1, 0x15, 0x52, 0xd1, 0xf0,
    0x24, 0x33, 0x62, 0x72, 0x82, 0x09, 0x0a, 0x16, 0x17, 0x18, 0x19, 0x1a, 0x25, 0x26, 0x27, 0x28,
    0x29, 0x2a, 0x34, 0x35, 0x36, 0x37, 0x38, 0x39, 0x3a, 0x43, 0x44, 0x45, 0x46, 0x47, 0x48, 0x49,
    0x4a, 0x53, 0x54, 0x55, 0x56, 0x57, 0x58, 0x59, 0x5a, 0x63, 0x64, 0x65, 0x66, 0x67, 0x68, 0x69,
    0x6a, 0x73, 0x74, 0x75, 0x76, 0x77, 0x78, 0x79, 0x7a, 0x83, 0x84, 0x85, 0x86, 0x87, 0x88, 0x89,
    0x8a, 0x92, 0x93, 0x94, 0x95, 0x96, 0x97, 0x98, 0x99, 0x9a, 0xa2, 0xa3, 0xa4, 0xa5, 0xa6, 0xa7,
    0xa8, 0xa9, 0xaa, 0xb2, 0xb3, 0xb4, 0xb5, 0xb6, 0xb7, 0xb8, 0xb9, 0xba, 0xc2, 0xc3, 0xc4, 0xc5,
    0xc6, 0xc7, 0xc8, 0xc9, 0xca, 0xd2, 0xd3, 0xd4, 0xd5, 0xd6, 0xd7, 0xd8, 0xd9, 0xda, 0xe1, 0xe2,
    0xe3, 0xe4, 0xe5, 0xe6, 0xe7, 0xe8, 0xe9, 0xea, 0xf1, 0xf2, 0xf3, 0xf4, 0xf5, 0xf6, 0xf7, 0xf8,
    0xf9, 0xfa,
];

/// Table K.6: the chrominance AC symbols.
const AC_CHROMA_SYMBOLS: [u8; 162] = [
    0x00, 0x01, 0x02, 0x03, 0x11, 0x04, 0x05, 0x21, 0x31, 0x06, 0x12, 0x41, 0x51, 0x07, 0x61, 0x71,
    0x13, 0x22, 0x32, 0x81, 0x08, 0x14, 0x42, 0x91, 0xa1, 0xb1, 0xc1, 0x09, 0x23, 0x33, 0x52, 0xf0,
    0x15, 0x62, 0x72, 0xd1, 0x0a, 0x16, 0x24, 0x34, 0xe1, 0x25, 0xf1, 0x17, 0x18, 0x19, 0x1a, 0x26,
    0x27, 0x28, 0x29, 0x2a, 0x35, 0x36, 0x37, 0x38, 0x39, 0x3a, 0x43, 0x44, 0x45, 0x46, 0x47, 0x48,
    0x49, 0x4a, 0x53, 0x54, 0x55, 0x56, 0x57, 0x58, 0x59, 0x5a, 0x63, 0x64, 0x65, 0x66, 0x67, 0x68,
    0x69, 0x6a, 0x73, 0x74, 0x75, 0x76, 0x77, 0x78, 0x79, 0x7a, 0x82, 0x83, 0x84, 0x85, 0x86, 0x87,
    0x88, 0x89, 0x8a, 0x92, 0x93, 0x94, 0x95, 0x96, 0x97, 0x98, 0x99, 0x9a, 0xa2, 0xa3, 0xa4, 0xa5,
    0xa6, 0xa7, 0xa8, 0xa9, 0xaa, 0xb2, 0xb3, 0xb4, 0xb5, 0xb6, 0xb7, 0xb8, 0xb9, 0xba, 0xc2, 0xc3,
    0xc4, 0xc5, 0xc6, 0xc7, 0xc8, 0xc9, 0xca, 0xd2, 0xd3, 0xd4, 0xd5, 0xd6, 0xd7, 0xd8, 0xd9, 0xda,
    0xe2, 0xe3, 0xe4, 0xe5, 0xe6, 0xe7, 0xe8, 0xe9, 0xea, 0xf2, 0xf3, 0xf4, 0xf5, 0xf6, 0xf7, 0xf8,
    0xf9, 0xfa,
];

#[cfg(test)]
mod tests {
    use super::*;

    /// A YUYV buffer of `width`x1 with every pixel at luma `y` and the given chroma.
    fn yuyv_row(width: usize, y: u8, u: u8, v: u8) -> Vec<u8> {
        [y, u, y, v].repeat(width / 2)
    }

    fn assert_near(got: &[u8], want: &[u8], tolerance: u8) {
        assert_eq!(got.len(), want.len());
        for (i, (&g, &w)) in got.iter().zip(want).enumerate() {
            assert!(g.abs_diff(w) <= tolerance, "byte {i}: got {g}, want {w}");
        }
    }

    #[test]
    fn yuyv_black_white_and_red() {
        // Limited range: black is Y 16, white Y 235, with neutral chroma (128).
        let black = yuyv_to_rgb(&yuyv_row(4, 16, 128, 128), 4, 1).unwrap();
        assert_near(&black, &[0; 12], 0);
        let white = yuyv_to_rgb(&yuyv_row(4, 235, 128, 128), 4, 1).unwrap();
        assert_near(&white, &[255; 12], 0);
        // Pure red in BT.601 limited range: Y 81, Cb 90, Cr 240.
        let red = yuyv_to_rgb(&yuyv_row(2, 81, 90, 240), 2, 1).unwrap();
        assert_near(&red, &[255, 0, 0, 255, 0, 0], 2);
    }

    #[test]
    fn yuyv_grey_gradient_stretches_limited_to_full_range() {
        // Luma 16, 71, 126, 181 -> 255 * (Y - 16) / 219: 0, 64.0, 128.1, 192.1.
        let yuyv = [16, 128, 71, 128, 126, 128, 181, 128];
        let rgb = yuyv_to_rgb(&yuyv, 4, 1).unwrap();
        assert_near(
            &rgb,
            &[0, 0, 0, 64, 64, 64, 128, 128, 128, 192, 192, 192],
            1,
        );
    }

    #[test]
    fn yuyv_pixels_of_a_pair_share_chroma_but_keep_their_luma() {
        // Pure blue (Y 41, Cb 240, Cr 110) next to a brighter pixel of the same chroma.
        let rgb = yuyv_to_rgb(&[41, 240, 81, 110], 2, 1).unwrap();
        assert_near(&rgb[..3], &[0, 0, 255], 2);
        assert!(rgb[3] > rgb[0] && rgb[4] > rgb[1], "{rgb:?}");
    }

    #[test]
    fn yuyv_of_the_wrong_size_is_refused() {
        assert_eq!(
            yuyv_to_rgb(&[0; 10], 4, 1),
            Err(ConvertError::YuyvSize {
                width: 4,
                height: 1,
                expected: 8,
                got: 10
            })
        );
        assert_eq!(yuyv_to_rgb(&[0; 6], 3, 1), Err(ConvertError::OddWidth(3)));
    }

    /// A 16x8 JPEG of a left-to-right colour ramp, with the encoder's standard tables.
    fn ramp_jpeg() -> (Vec<u8>, Vec<u8>) {
        let rgb: Vec<u8> = (0..8)
            .flat_map(|_| (0..16u8).flat_map(|x| [x * 16, 255 - x * 16, 128]))
            .collect();
        let mut jpeg = Vec::new();
        jpeg_encoder::Encoder::new(&mut jpeg, 95)
            .encode(&rgb, 16, 8, jpeg_encoder::ColorType::Rgb)
            .unwrap();
        (jpeg, rgb)
    }

    /// The JPEG without any DHT segment before its scan, as a UVC camera sends it.
    fn strip_huffman_tables(jpeg: &[u8]) -> Vec<u8> {
        let mut out = jpeg[..2].to_vec();
        let mut at = 2;
        while jpeg[at + 1] != 0xda {
            let end = at + 2 + usize::from(u16::from_be_bytes([jpeg[at + 2], jpeg[at + 3]]));
            if jpeg[at + 1] != 0xc4 {
                out.extend_from_slice(&jpeg[at..end]);
            }
            at = end;
        }
        out.extend_from_slice(&jpeg[at..]);
        out
    }

    #[test]
    fn mjpeg_decodes_to_the_encoded_image() {
        let (jpeg, rgb) = ramp_jpeg();
        let image = mjpeg_to_rgb(&jpeg).unwrap();
        assert_eq!((image.width, image.height), (16, 8));
        // Chroma subsampling and quantisation blur the ramp a little.
        assert_near(&image.data, &rgb, 12);
    }

    #[test]
    fn mjpeg_without_huffman_tables_gets_the_standard_ones() {
        let (jpeg, _) = ramp_jpeg();
        let stripped = strip_huffman_tables(&jpeg);
        assert!(stripped.len() < jpeg.len(), "the fixture had DHT segments");
        let plain = jpeg_decoder::Decoder::new(&stripped[..]).decode();
        assert!(plain.is_err(), "the decoder alone cannot read it");
        // The encoder used the Annex K tables, so the result is the same, bit for bit.
        assert_eq!(mjpeg_to_rgb(&stripped), mjpeg_to_rgb(&jpeg));
        assert!(matches!(
            with_default_huffman_tables(&jpeg),
            Cow::Borrowed(_)
        ));
    }

    #[test]
    fn the_default_tables_are_well_formed() {
        // Each table's symbol count is the sum of its 16 length counts.
        let mut at = 4;
        for class_id in [0x00, 0x10, 0x01, 0x11] {
            assert_eq!(DEFAULT_DHT[at], class_id);
            let count: usize = DEFAULT_DHT[at + 1..at + 17]
                .iter()
                .map(|&n| n as usize)
                .sum();
            at += 17 + count;
        }
        assert_eq!(at, DEFAULT_DHT.len());
    }

    #[test]
    fn a_broken_jpeg_is_an_error_not_a_panic() {
        let (jpeg, _) = ramp_jpeg();
        let error = mjpeg_to_rgb(&jpeg[..jpeg.len() / 3]).unwrap_err();
        assert!(matches!(error, ConvertError::Jpeg { .. }), "{error}");
        assert!(mjpeg_to_rgb(b"not a jpeg").is_err());
    }

    /// One channel's values as grey RGB.
    fn grey(values: &[u8]) -> Vec<u8> {
        values.iter().flat_map(|&v| [v, v, v]).collect()
    }

    #[test]
    fn downscale_halves_by_averaging_blocks() {
        #[rustfmt::skip]
        let image = grey(&[
            0, 10, 100, 200,
            20, 30, 100, 0,
            255, 255, 1, 2,
            255, 255, 3, 5,
        ]);
        let small = downscale(&image, 4, 4, 2, 2).unwrap();
        // Means 15, 100, 255, 2.75.
        assert_eq!(small, grey(&[15, 100, 255, 3]));
    }

    #[test]
    fn downscale_weighs_pixels_cut_by_a_cell_edge() {
        // 3 -> 2: cell 0 covers pixel 0 and half of pixel 1, cell 1 the other half and pixel 2.
        let small = downscale(&grey(&[0, 90, 180]), 3, 1, 2, 1).unwrap();
        assert_eq!(small, grey(&[30, 150]));
        // 5 -> 2 in both directions of a constant image stays constant.
        let flat = downscale(&[77; 5 * 5 * 3], 5, 5, 2, 2).unwrap();
        assert_eq!(flat, vec![77; 2 * 2 * 3]);
        // 640x480 -> 224x224, the shape of a policy input, keeps a horizontal ramp monotone.
        let ramp: Vec<u8> = (0..480)
            .flat_map(|_| (0..640).flat_map(|x| [(x * 255 / 639) as u8; 3]))
            .collect();
        let out = downscale(&ramp, 640, 480, 224, 224).unwrap();
        let row: Vec<u8> = out[..224 * 3].iter().step_by(3).copied().collect();
        assert!(row.windows(2).all(|w| w[0] <= w[1]), "{row:?}");
        assert!(row[0] <= 1 && row[223] >= 254, "{row:?}");
    }

    #[test]
    fn downscale_keeps_channels_apart_and_checks_sizes() {
        let image = [255, 0, 0, 0, 0, 255];
        assert_eq!(downscale(&image, 2, 1, 1, 1).unwrap(), [128, 0, 128]);
        assert_eq!(downscale(&image, 2, 1, 2, 1).unwrap(), image);
        assert!(matches!(
            downscale(&image, 3, 1, 1, 1),
            Err(ConvertError::RgbSize {
                expected: 9,
                got: 6,
                ..
            })
        ));
        assert!(matches!(
            downscale(&image, 2, 1, 0, 1),
            Err(ConvertError::ZeroSize { .. })
        ));
    }
}
