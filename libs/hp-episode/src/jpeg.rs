//! JPEG in and out, the one place stages decode or encode the images of an episode
//! (pure Rust: `jpeg-decoder`, `jpeg-encoder` baseline).

/// Why an image could not be decoded or encoded.
#[derive(Debug, thiserror::Error)]
pub enum JpegError {
    #[error("not a decodable JPEG: {0}")]
    Decode(#[from] jpeg_decoder::Error),
    #[error("JPEG without a header")]
    NoHeader,
    #[error("{0:?} JPEGs are not supported")]
    Unsupported(jpeg_decoder::PixelFormat),
    #[error("image {axis} {size} is too large")]
    TooLarge { axis: &'static str, size: usize },
    #[error(
        "a {bytes}-byte JPEG claims {w} × {h} pixels, more than {MAX_PIXELS_PER_BYTE} per byte: not a camera image (a decompression bomb?)"
    )]
    Bomb { w: u16, h: u16, bytes: usize },
    #[error("JPEG encoding: {0}")]
    Encode(#[from] jpeg_encoder::EncodingError),
}

/// A decoded image: 8-bit RGB, row-major, `w × h × 3`.
pub struct Rgb {
    pub w: usize,
    pub h: usize,
    pub px: Vec<u8>,
}

/// The most pixels `decode_rgb` decodes: 2^26 (8192 × 8192, 192 MiB of RGB). The size is
/// read from the header and checked before the decoder allocates (a header may claim
/// 65535 × 65535: 12 GiB).
pub const MAX_PIXELS: usize = 1 << 26;

/// The most pixels `decode_rgb` decodes per byte of JPEG: 1024. Baseline JPEG spends at
/// least two bits per 8×8 block and component (a DC code and an end-of-block code), so a
/// flat colour image is at most ~170 pixels per byte and a flat grey one ~256; camera
/// images are 5–50. More is a decompression bomb: a 735-byte file claiming 65526 × 248
/// pixels took 1.4 s to decode (found by the fuzzer, `tests/data/fuzz/jpeg/`).
pub const MAX_PIXELS_PER_BYTE: usize = 1024;

/// Decode to RGB (grayscale JPEGs are widened); other pixel formats are an error, and so
/// is an image of more than `MAX_PIXELS`, or of more than `MAX_PIXELS_PER_BYTE` pixels
/// per byte of input.
pub fn decode_rgb(jpeg: &[u8]) -> Result<Rgb, JpegError> {
    let mut d = jpeg_decoder::Decoder::new(jpeg);
    d.read_info()?;
    let head = d.info().ok_or(JpegError::NoHeader)?;
    let pixels = usize::from(head.width) * usize::from(head.height);
    if pixels > MAX_PIXELS {
        return Err(JpegError::TooLarge {
            axis: "pixel count",
            size: pixels,
        });
    }
    if pixels > jpeg.len().saturating_mul(MAX_PIXELS_PER_BYTE) {
        return Err(JpegError::Bomb {
            w: head.width,
            h: head.height,
            bytes: jpeg.len(),
        });
    }
    let px = d.decode()?;
    let info = d.info().ok_or(JpegError::NoHeader)?;
    let px = match info.pixel_format {
        jpeg_decoder::PixelFormat::RGB24 => px,
        jpeg_decoder::PixelFormat::L8 => px.iter().flat_map(|&v| [v, v, v]).collect(),
        other => return Err(JpegError::Unsupported(other)),
    };
    Ok(Rgb {
        w: info.width as usize,
        h: info.height as usize,
        px,
    })
}

/// Swap the first and third channel in place (the authors' stored R/B order).
pub fn swap_rb(px: &mut [u8]) {
    for p in px.chunks_exact_mut(3) {
        p.swap(0, 2);
    }
}

/// Encode RGB at `quality` (1–100).
pub fn encode_rgb(px: &[u8], w: usize, h: usize, quality: u8) -> Result<Vec<u8>, JpegError> {
    let too_large = |axis, size| JpegError::TooLarge { axis, size };
    let (w16, h16) = (
        u16::try_from(w).map_err(|_| too_large("width", w))?,
        u16::try_from(h).map_err(|_| too_large("height", h))?,
    );
    let mut out = Vec::new();
    jpeg_encoder::Encoder::new(&mut out, quality).encode(
        px,
        w16,
        h16,
        jpeg_encoder::ColorType::Rgb,
    )?;
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A header that claims 60000 × 60000 pixels is refused from the header, before the
    /// decoder allocates (it would need 10 GiB); the true image still decodes.
    #[test]
    fn a_header_claiming_a_huge_image_is_refused_before_decoding() {
        let small = encode_rgb(&[90u8; 16 * 8 * 3], 16, 8, 80).unwrap();
        assert_eq!(decode_rgb(&small).unwrap().px.len(), 16 * 8 * 3);
        let mut big = small.clone();
        let sof = big
            .windows(2)
            .position(|w| w == [0xFF, 0xC0])
            .expect("a baseline SOF0 marker");
        // SOF0: FF C0, length (2), precision (1), height (2), width (2).
        big[sof + 5..sof + 9].copy_from_slice(&[0xEA, 0x60, 0xEA, 0x60]);
        match decode_rgb(&big) {
            Err(JpegError::TooLarge { size, .. }) => assert_eq!(size, 60000 * 60000),
            Err(e) => panic!("refused for another reason: {e}"),
            Ok(_) => panic!("decoded a 60000 x 60000 claim"),
        }
    }

    /// The fuzzer's finding: 735 bytes claiming 65526 × 248 pixels (16 M, under
    /// `MAX_PIXELS`) decoded for 1.4 s. Refused by pixels per byte; a flat 640 × 480 image
    /// (the best-compressing camera frame there is) still decodes.
    #[test]
    fn a_tiny_jpeg_claiming_millions_of_pixels_is_refused_and_a_flat_frame_is_not() {
        let bomb = std::fs::read(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../../tests/data/fuzz/jpeg/slow-735-bytes-claiming-65526x248-pixels.jpg"
        ))
        .unwrap();
        match decode_rgb(&bomb) {
            Err(JpegError::Bomb { w, h, bytes }) => assert_eq!((w, h, bytes), (65526, 248, 735)),
            Err(e) => panic!("refused for another reason: {e}"),
            Ok(_) => panic!("decoded the bomb"),
        }
        let flat = encode_rgb(&[128u8; 640 * 480 * 3], 640, 480, 95).unwrap();
        let ratio = 640 * 480 / flat.len();
        assert!(ratio < MAX_PIXELS_PER_BYTE / 4, "{ratio} pixels per byte");
        assert_eq!(decode_rgb(&flat).unwrap().w, 640);
    }
}
