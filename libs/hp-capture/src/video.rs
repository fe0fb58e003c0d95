//! The authors' human image path (`hat-reference.md` §2.2), frame by frame:
//! decode the mp4 with `ffmpeg` (RGB24 on a pipe, one frame in memory), split side by
//! side (mono: left = right), centre-crop to 4:3, resize to 320×240 with OpenCV's
//! `INTER_AREA` semantics, and encode JPEG.

use std::io::{BufReader, Read};
use std::path::Path;
use std::process::{Child, ChildStdout, Command, Stdio};

pub const OUT_W: usize = 320;
pub const OUT_H: usize = 240;

/// Decoded RGB24 frames from `ffmpeg`, one at a time: PPM images on a pipe, so each frame
/// carries its size (no `ffprobe` first: its start, ~0.1 s of loading ffmpeg's libraries,
/// was 10 % of ingesting a short recording).
pub struct Frames {
    child: Child,
    out: BufReader<ChildStdout>,
    /// ffmpeg's error output, read on a thread (so a chatty decoder never blocks).
    errors: Option<std::thread::JoinHandle<String>>,
    pub width: usize,
    pub height: usize,
    buf: Vec<u8>,
    /// The first frame's header is read by `open` (for the size).
    first_pending: bool,
}

impl Frames {
    pub fn open(path: &Path) -> Result<Frames, String> {
        let mut child = Command::new("ffmpeg")
            .args(["-v", "error", "-nostdin", "-i"])
            .arg(path)
            .args(["-f", "image2pipe", "-c:v", "ppm", "-pix_fmt", "rgb24", "-"])
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .map_err(|e| format!("cannot run ffmpeg (install ffmpeg): {e}"))?;
        let out = BufReader::new(child.stdout.take().ok_or("ffmpeg has no stdout")?);
        let errors = child.stderr.take().map(|mut e| {
            std::thread::spawn(move || {
                let mut text = Vec::new();
                let _ = (&mut e).take(64 * 1024).read_to_end(&mut text);
                // Drain the rest unread.
                let _ = std::io::copy(&mut e, &mut std::io::sink());
                String::from_utf8_lossy(&text).trim().to_string()
            })
        });
        let mut f = Frames {
            child,
            out,
            errors,
            width: 0,
            height: 0,
            buf: Vec::new(),
            first_pending: true,
        };
        match f.header()? {
            Some((w, h)) => {
                f.width = w;
                f.height = h;
                f.buf = vec![0; w * h * 3];
                Ok(f)
            }
            None => Err(format!("ffmpeg decodes no frame: {}", f.stderr_text())),
        }
    }

    /// What ffmpeg said on stderr (after it ended).
    fn stderr_text(&mut self) -> String {
        let _ = self.child.wait();
        let text = self
            .errors
            .take()
            .and_then(|h| h.join().ok())
            .unwrap_or_default();
        if text.is_empty() {
            "no error output".into()
        } else {
            text
        }
    }

    /// One PPM header (`P6 <w> <h> 255` and one whitespace byte), or `None` at the end.
    fn header(&mut self) -> Result<Option<(usize, usize)>, String> {
        let mut fields: Vec<usize> = Vec::with_capacity(3);
        let mut magic = [0u8; 2];
        match self.out.read_exact(&mut magic) {
            Ok(()) => {}
            Err(e) if e.kind() == std::io::ErrorKind::UnexpectedEof => return Ok(None),
            Err(e) => return Err(format!("reading ffmpeg: {e}")),
        }
        if &magic != b"P6" {
            return Err(format!("ffmpeg wrote no PPM frame (starts {magic:?})"));
        }
        let mut byte = [0u8; 1];
        let mut cur: Option<usize> = None;
        while fields.len() < 3 {
            self.out
                .read_exact(&mut byte)
                .map_err(|e| format!("reading ffmpeg (a frame header): {e}"))?;
            match byte[0] {
                b'0'..=b'9' => {
                    let d = usize::from(byte[0] - b'0');
                    let v = cur.unwrap_or(0).saturating_mul(10).saturating_add(d);
                    cur = Some(v);
                }
                b' ' | b'\n' | b'\r' | b'\t' => {
                    if let Some(v) = cur.take() {
                        fields.push(v);
                    }
                }
                other => return Err(format!("ffmpeg frame header: byte {other:#04x}")),
            }
        }
        match fields[..] {
            [w, h, 255] if w > 0 && h > 0 && w <= 16384 && h <= 16384 => Ok(Some((w, h))),
            _ => Err(format!(
                "ffmpeg frame header: {fields:?} (want width height 255)"
            )),
        }
    }

    /// The next frame (RGB, row-major), or `None` at the end of the stream.
    pub fn next_frame(&mut self) -> Result<Option<&[u8]>, String> {
        if !std::mem::take(&mut self.first_pending) {
            match self.header()? {
                None => return Ok(None),
                Some((w, h)) if (w, h) != (self.width, self.height) => {
                    return Err(format!(
                        "the frame size changes from {}x{} to {w}x{h}",
                        self.width, self.height
                    ));
                }
                Some(_) => {}
            }
        }
        let mut got = 0;
        while got < self.buf.len() {
            match self.out.read(&mut self.buf[got..]) {
                Ok(0) => break,
                Ok(n) => got += n,
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                Err(e) => return Err(format!("reading ffmpeg: {e}")),
            }
        }
        if got < self.buf.len() {
            return Err(format!(
                "ffmpeg ended inside a frame ({got} of {} bytes): {}",
                self.buf.len(),
                self.stderr_text()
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
    if fx.fract() == 0.0 && fy.fract() == 0.0 {
        // Integer factors: the exact integer block sum, as OpenCV's fast path, then one
        // rounding. Summed separably (the rows of a block into one row, then each
        // block's columns of it): the same integers in any order.
        let (kx, ky) = (fx as usize, fy as usize);
        let n = (kx * ky) as u64;
        let mut acc = vec![0u32; sw * 3];
        for (oy, row_out) in out.chunks_exact_mut(dw * 3).enumerate() {
            acc.fill(0);
            for y in sy + oy * ky..sy + (oy + 1) * ky {
                let src = &rgb[(y * w + sx) * 3..(y * w + sx + sw) * 3];
                for (a, &p) in acc.iter_mut().zip(src) {
                    *a += u32::from(p);
                }
            }
            for (block, px) in acc.chunks_exact(kx * 3).zip(row_out.chunks_exact_mut(3)) {
                let mut s = [0u64; 3];
                for p in block.chunks_exact(3) {
                    s[0] += u64::from(p[0]);
                    s[1] += u64::from(p[1]);
                    s[2] += u64::from(p[2]);
                }
                for c in 0..3 {
                    // round(s / n), halves away from zero: (2s + n) / 2n exactly (s / n
                    // in f64 is never within an ulp of a half it is not).
                    px[c] = ((2 * s[c] + n) / (2 * n)).min(255) as u8;
                }
            }
        }
        return out;
    }
    let wx = weights(dw, fx, sw);
    let wy = weights(dh, fy, sh);
    for (oy, ys) in wy.iter().enumerate() {
        for (ox, xs) in wx.iter().enumerate() {
            // Per channel in the order y, then x (all three channels in one walk).
            let mut s = [0.0f64; 3];
            for &(y, wy) in ys {
                let row = (sy + y) * w;
                for &(x, wx) in xs {
                    let i = (row + sx + x) * 3;
                    let p = &rgb[i..i + 3];
                    for c in 0..3 {
                        s[c] += p[c] as f64 * wx * wy;
                    }
                }
            }
            for c in 0..3 {
                out[(oy * dw + ox) * 3 + c] = s[c].round().clamp(0.0, 255.0) as u8;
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
    fn an_offset_window_resizes_to_the_block_means_and_area_weights() {
        // A 23×11 image, windows off its corner: the integer path (12×9 → 4×3) must give
        // the rounded block means, the fractional one (9×6 → 6×4) the area-weighted ones.
        let (w, h) = (23, 11);
        let img: Vec<u8> = (0..w * h * 3).map(|i| (i * 37 % 251) as u8).collect();
        let px = |x: usize, y: usize, c: usize| img[(y * w + x) * 3 + c] as f64;
        let out = resize_area(&img, w, 5, 2, 12, 9, 4, 3);
        for (oy, ox, c) in
            (0..3).flat_map(|y| (0..4).flat_map(move |x| (0..3).map(move |c| (y, x, c))))
        {
            let s: f64 = (0..3)
                .flat_map(|y| (0..3).map(move |x| (y, x)))
                .map(|(y, x)| px(5 + ox * 3 + x, 2 + oy * 3 + y, c))
                .sum();
            assert_eq!(out[(oy * 4 + ox) * 3 + c] as f64, (s / 9.0).round());
        }
        let out = resize_area(&img, w, 3, 1, 9, 6, 6, 4);
        for (oy, ox, c) in
            (0..4).flat_map(|y| (0..6).flat_map(move |x| (0..3).map(move |c| (y, x, c))))
        {
            // Each output covers 1.5 × 1.5 source pixels: weights of 1 and 0.5 per axis.
            let cover = |o: usize, i: usize| -> f64 {
                let (a, b) = (o as f64 * 1.5, (o + 1) as f64 * 1.5);
                ((i as f64 + 1.0).min(b) - (i as f64).max(a)).max(0.0) / 1.5
            };
            let mut s = 0.0;
            for y in 0..6 {
                for x in 0..9 {
                    s += px(3 + x, 1 + y, c) * cover(ox, x) * cover(oy, y);
                }
            }
            let got = out[(oy * 6 + ox) * 3 + c] as f64;
            assert!(
                (got - s).abs() <= 0.5 + 1e-9,
                "({ox}, {oy}, {c}): {got} vs {s}"
            );
        }
    }

    #[test]
    fn a_file_that_is_no_video_is_an_error_with_ffmpegs_words() {
        // ffmpeg (a dependency of every run) reads it and decodes no frame: the error says
        // so and carries what ffmpeg said, instead of an empty stream.
        let path =
            std::env::temp_dir().join(format!("hp-capture-novideo-{}.mp4", std::process::id()));
        std::fs::write(&path, b"not a video at all").unwrap();
        let got = Frames::open(&path).map(|_| ());
        std::fs::remove_file(&path).unwrap();
        let e = got.expect_err("no frame");
        assert!(e.starts_with("ffmpeg decodes no frame: "), "{e}");
        assert!(!e.ends_with("no error output"), "ffmpeg's own words: {e}");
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
