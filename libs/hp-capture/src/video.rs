//! The authors' human image path (`hat-reference.md` §2.2), frame by frame:
//! decode the mp4 with `ffmpeg` (RGB24 on a pipe, one frame in memory), split side by
//! side (mono: left = right), centre-crop to 4:3, resize to 320×240 with OpenCV's
//! `INTER_AREA` semantics, and encode JPEG.

use std::io::Read;
use std::path::Path;
use std::process::{Child, Command, Stdio};

pub const OUT_W: usize = 320;
pub const OUT_H: usize = 240;

/// Width and height of the first video stream, by `ffprobe`.
pub fn probe(path: &Path) -> Result<(usize, usize), String> {
    let out = Command::new("ffprobe")
        .args([
            "-v",
            "error",
            "-select_streams",
            "v:0",
            "-show_entries",
            "stream=width,height",
            "-of",
            "csv=p=0",
        ])
        .arg(path)
        .output()
        .map_err(|e| format!("cannot run ffprobe (install ffmpeg): {e}"))?;
    if !out.status.success() {
        return Err(format!(
            "ffprobe cannot read the video: {}",
            String::from_utf8_lossy(&out.stderr).trim()
        ));
    }
    let text = String::from_utf8_lossy(&out.stdout);
    let mut it = text.trim().split(',').map(|s| s.trim().parse::<usize>());
    match (it.next(), it.next()) {
        (Some(Ok(w)), Some(Ok(h))) if w > 0 && h > 0 && w <= 16384 && h <= 16384 => Ok((w, h)),
        _ => Err(format!("ffprobe gives no usable size: `{}`", text.trim())),
    }
}

/// Decoded RGB24 frames from `ffmpeg`, one at a time.
pub struct Frames {
    child: Child,
    pub width: usize,
    pub height: usize,
    buf: Vec<u8>,
}

impl Frames {
    pub fn open(path: &Path) -> Result<Frames, String> {
        let (width, height) = probe(path)?;
        let child = Command::new("ffmpeg")
            .args(["-v", "error", "-nostdin", "-i"])
            .arg(path)
            .args(["-f", "rawvideo", "-pix_fmt", "rgb24", "-"])
            .stdout(Stdio::piped())
            .stderr(Stdio::null())
            .spawn()
            .map_err(|e| format!("cannot run ffmpeg: {e}"))?;
        Ok(Frames {
            child,
            width,
            height,
            buf: vec![0; width * height * 3],
        })
    }

    /// The next frame (RGB, row-major), or `None` at the end of the stream.
    pub fn next_frame(&mut self) -> Result<Option<&[u8]>, String> {
        let out = self.child.stdout.as_mut().ok_or("ffmpeg has no stdout")?;
        let mut got = 0;
        while got < self.buf.len() {
            match out.read(&mut self.buf[got..]) {
                Ok(0) => break,
                Ok(n) => got += n,
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                Err(e) => return Err(format!("reading ffmpeg: {e}")),
            }
        }
        if got == 0 {
            return Ok(None);
        }
        if got < self.buf.len() {
            return Err(format!(
                "ffmpeg ended inside a frame ({got} of {} bytes)",
                self.buf.len()
            ));
        }
        Ok(Some(&self.buf))
    }
}

impl Drop for Frames {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Side-by-side if the frame is wider than 2.5 : 1 (2560×720), else mono.
pub fn is_side_by_side(w: usize, h: usize) -> bool {
    w * 2 > h * 5
}

/// One eye of a frame (`right` only for side by side), centre-cropped to 4:3 and
/// area-resized to 320×240. Returns RGB.
pub fn eye_320x240(rgb: &[u8], w: usize, h: usize, right: bool) -> Vec<u8> {
    let (x0, ew) = if is_side_by_side(w, h) {
        let half = w / 2;
        (if right { half } else { 0 }, half)
    } else {
        (0, w)
    };
    // Centre crop to 4:3 (the authors: 160 px each side of 1280×720).
    let cw = (h * 4 / 3).min(ew);
    let cx = x0 + (ew - cw) / 2;
    let crop_h = if cw < h * 4 / 3 { cw * 3 / 4 } else { h };
    let cy = (h - crop_h) / 2;
    resize_area(rgb, w, cx, cy, cw, crop_h, OUT_W, OUT_H)
}

/// OpenCV `INTER_AREA` downscaling of the `sw × sh` window at (`sx`, `sy`) of an RGB image
/// of row width `w`: each output pixel is the area-weighted mean of the source pixels it
/// covers, rounded to nearest. (For integer factors, e.g. 960×720 → 320×240, it is the
/// plain block mean, as OpenCV's fast path.)
#[allow(clippy::too_many_arguments)]
pub fn resize_area(
    rgb: &[u8],
    w: usize,
    sx: usize,
    sy: usize,
    sw: usize,
    sh: usize,
    dw: usize,
    dh: usize,
) -> Vec<u8> {
    let mut out = vec![0u8; dw * dh * 3];
    let fx = sw as f64 / dw as f64;
    let fy = sh as f64 / dh as f64;
    let weights = |n_out: usize, f: f64, n_in: usize| -> Vec<Vec<(usize, f64)>> {
        (0..n_out)
            .map(|o| {
                let a = o as f64 * f;
                let b = ((o + 1) as f64 * f).min(n_in as f64);
                let mut v = Vec::new();
                let mut i = a.floor() as usize;
                while (i as f64) < b && i < n_in {
                    let lo = (i as f64).max(a);
                    let hi = ((i + 1) as f64).min(b);
                    if hi > lo {
                        v.push((i, (hi - lo) / f));
                    }
                    i += 1;
                }
                v
            })
            .collect()
    };
    let wx = weights(dw, fx, sw);
    let wy = weights(dh, fy, sh);
    let integer = fx.fract() == 0.0 && fy.fract() == 0.0;
    for (oy, ys) in wy.iter().enumerate() {
        for (ox, xs) in wx.iter().enumerate() {
            for c in 0..3 {
                let v = if integer {
                    // Exact integer sum, as OpenCV's fast path (then one rounding).
                    let mut s: u64 = 0;
                    for &(y, _) in ys {
                        let row = (sy + y) * w;
                        for &(x, _) in xs {
                            s += rgb[(row + sx + x) * 3 + c] as u64;
                        }
                    }
                    s as f64 / (ys.len() * xs.len()) as f64
                } else {
                    let mut s = 0.0;
                    for &(y, wy) in ys {
                        let row = (sy + y) * w;
                        for &(x, wx) in xs {
                            s += rgb[(row + sx + x) * 3 + c] as f64 * wx * wy;
                        }
                    }
                    s
                };
                out[(oy * dw + ox) * 3 + c] = v.round().clamp(0.0, 255.0) as u8;
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn area_resize_of_integer_factor_is_the_block_mean() {
        // 6×3 image → 2×1: each output is the mean of a 3×3 block.
        let mut img = vec![0u8; 6 * 3 * 3];
        for (i, p) in img.iter_mut().enumerate() {
            *p = (i * 7 % 256) as u8;
        }
        let out = resize_area(&img, 6, 0, 0, 6, 3, 2, 1);
        for c in 0..3 {
            let s: u32 = (0..3)
                .flat_map(|y| (0..3).map(move |x| (y, x)))
                .map(|(y, x)| img[(y * 6 + x) * 3 + c] as u32)
                .sum();
            assert_eq!(out[c] as f64, (s as f64 / 9.0).round());
        }
    }

    #[test]
    fn the_zed_frame_crops_160_px_and_splits_halves() {
        let (w, h) = (2560, 720);
        let mut img = vec![0u8; w * h * 3];
        // Mark the columns just inside the left crop (160) and the right half start.
        for y in 0..h {
            for x in 0..w {
                let v = if x < 160 || (1280..1440).contains(&x) {
                    255
                } else {
                    10
                };
                img[(y * w + x) * 3] = v;
            }
        }
        let l = eye_320x240(&img, w, h, false);
        let r = eye_320x240(&img, w, h, true);
        assert!(
            l.chunks(3).all(|p| p[0] == 10),
            "the cropped margin must not show"
        );
        assert!(r.chunks(3).all(|p| p[0] == 10));
        assert!(is_side_by_side(w, h) && !is_side_by_side(1280, 720));
    }
}
