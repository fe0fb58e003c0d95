//! The encoders the episode writers share: raw RGB frames to mp4 through ffmpeg, JPEG
//! images, and JSON files.

use std::path::Path;
use std::process::{Command, Stdio};

use anyhow::{Context, Result};

/// An ffmpeg process that turns raw RGB frames (`w × h`, 30 fps) on its stdin into an
/// mpeg4 mp4 like the authors' `mp4v`, with bit-exact flags so reruns give equal bytes.
pub(crate) fn mp4_writer(path: &Path, w: usize, h: usize) -> Result<std::process::Child> {
    Command::new("ffmpeg")
        .args([
            "-y",
            "-v",
            "error",
            "-f",
            "rawvideo",
            "-pix_fmt",
            "rgb24",
            "-s",
            &format!("{w}x{h}"),
            "-r",
            "30",
            "-i",
            "-",
        ])
        .args([
            "-c:v",
            "mpeg4",
            "-q:v",
            "6",
            "-pix_fmt",
            "yuv420p",
            "-fflags",
            "+bitexact",
            "-flags:v",
            "+bitexact",
            "-map_metadata",
            "-1",
        ])
        .arg(path)
        .stdin(Stdio::piped())
        .spawn()
        .context("running ffmpeg (install it: apt-get install ffmpeg)")
}

pub(crate) fn jpeg(rgb: &[u8], w: usize, h: usize, q: u8) -> Result<Vec<u8>> {
    let mut buf = Vec::new();
    jpeg_encoder::Encoder::new(&mut buf, q).encode(
        rgb,
        w as u16,
        h as u16,
        jpeg_encoder::ColorType::Rgb,
    )?;
    Ok(buf)
}

pub(crate) fn write_json(path: &Path, v: &serde_json::Value) -> Result<()> {
    let text = serde_json::to_string(v)?;
    std::fs::write(path, text + "\n").with_context(|| format!("writing {}", path.display()))
}
