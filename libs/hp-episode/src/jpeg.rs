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
    #[error("image {axis} {size} is too large for JPEG")]
    TooLarge { axis: &'static str, size: usize },
    #[error("JPEG encoding: {0}")]
    Encode(#[from] jpeg_encoder::EncodingError),
}

/// A decoded image: 8-bit RGB, row-major, `w × h × 3`.
pub struct Rgb {
    pub w: usize,
    pub h: usize,
    pub px: Vec<u8>,
}

/// Decode to RGB (grayscale JPEGs are widened); other pixel formats are an error.
pub fn decode_rgb(jpeg: &[u8]) -> Result<Rgb, JpegError> {
    let mut d = jpeg_decoder::Decoder::new(jpeg);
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
