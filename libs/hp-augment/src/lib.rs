//! Image augmentation with torchvision semantics (`hat-reference.md` §3.3).
//!
//! [`jitter`] is `torchvision.transforms.v2.ColorJitter` applied to float images in
//! [0, 1] with its parameters fixed ([`Jitter`]): the four operations run in the drawn
//! order (`fn_idx`), each clamps to [0, 1], and
//! - brightness `f`: `f·x`;
//! - contrast `f`: `f·x + (1 − f)·m`, `m` the mean of the image's grayscale
//!   (`0.2989 r + 0.587 g + 0.114 b`) over the whole image, per camera;
//! - saturation `f`: `f·x + (1 − f)·gray(x)` per pixel;
//! - hue `h`: RGB → HSV (torchvision's formula), `H ← (H + h) mod 1`, HSV → RGB.
//!
//! [`gaussian_blur`] is `v2.functional.gaussian_blur` (kernel `k`, one σ for both axes,
//! reflect padding), done as two separable passes.
//!
//! One [`Jitter`] covers both cameras of a frame, as the authors' stacked `(2, 3, H, W)`
//! tensor does. [`draw`] makes it from (seed, episode, frame, variant) alone, so any
//! frame's variants can be recomputed without the others.

use hp_core::rng::Rng;

pub mod table;

/// Grayscale weights torchvision uses (`rgb_to_grayscale`).
pub const GRAY: [f32; 3] = [0.2989, 0.587, 0.114];

/// The ranges a draw is made from (the authors: 0.4, 0.4, 0.4, no hue, no blur).
#[derive(Clone, Debug, PartialEq)]
pub struct Ranges {
    pub brightness: f64,
    pub contrast: f64,
    pub saturation: f64,
    /// Hue shift range `[−hue, hue]`, at most 0.5; 0 = off.
    pub hue: f64,
    /// `Some((σ_min, σ_max))`: blur with kernel [`BLUR_KERNEL`] and σ uniform in it.
    pub blur_sigma: Option<(f64, f64)>,
}

impl Default for Ranges {
    fn default() -> Self {
        Ranges {
            brightness: 0.4,
            contrast: 0.4,
            saturation: 0.4,
            hue: 0.0,
            blur_sigma: None,
        }
    }
}

/// The kernel size of the optional blur (the authors' commented-out `GaussianBlur(9)`).
pub const BLUR_KERNEL: usize = 9;

/// One draw of `ColorJitter` parameters (plus the optional blur σ).
#[derive(Clone, Debug, PartialEq)]
pub struct Jitter {
    pub brightness: f32,
    pub contrast: f32,
    pub saturation: f32,
    /// `None`: hue is not jittered (torchvision skips the operation).
    pub hue: Option<f32>,
    /// torchvision's `fn_idx`: 0 brightness, 1 contrast, 2 saturation, 3 hue.
    pub order: [u8; 4],
    pub blur_sigma: Option<f32>,
}

/// torchvision's factor range for a jitter of strength `s`: `[max(0, 1 − s), 1 + s]`.
fn factor(rng: &mut Rng, s: f64) -> f32 {
    rng.range((1.0 - s).max(0.0), 1.0 + s) as f32
}

/// The parameters for one (episode, frame, variant): a pure function of its key.
pub fn draw(r: &Ranges, seed: u64, episode: &str, frame: u64, variant: u64) -> Jitter {
    let mut rng = Rng::keyed(seed, episode.as_bytes(), frame, variant);
    // A random permutation (Fisher–Yates), like torch.randperm(4).
    let mut order = [0u8, 1, 2, 3];
    for i in (1..4).rev() {
        let j = (rng.next_u64() % (i as u64 + 1)) as usize;
        order.swap(i, j);
    }
    let brightness = factor(&mut rng, r.brightness);
    let contrast = factor(&mut rng, r.contrast);
    let saturation = factor(&mut rng, r.saturation);
    let hue = (r.hue > 0.0).then(|| rng.range(-r.hue, r.hue) as f32);
    let blur_sigma = r.blur_sigma.map(|(a, b)| rng.range(a, b) as f32);
    Jitter {
        brightness,
        contrast,
        saturation,
        hue,
        order,
        blur_sigma,
    }
}

/// An RGB float image, row-major `h × w × 3`, values in [0, 1].
#[derive(Clone, Debug, PartialEq)]
pub struct Image {
    pub w: usize,
    pub h: usize,
    pub px: Vec<f32>,
}

impl Image {
    pub fn from_u8(w: usize, h: usize, rgb: &[u8]) -> Image {
        Image {
            w,
            h,
            px: rgb.iter().map(|&v| v as f32 / 255.0).collect(),
        }
    }

    /// Back to 8 bits: `round(255·x)` half to even (torch's `round`), clamped. The
    /// rounding adds and subtracts 1.5·2²³, which rounds to even in float32 exactly, the
    /// same on every machine, without a libm call per value.
    pub fn to_u8(&self) -> Vec<u8> {
        const MAGIC: f32 = 12_582_912.0;
        self.px
            .iter()
            .map(|&v| {
                let x = (v * 255.0).clamp(0.0, 255.0);
                ((x + MAGIC) - MAGIC) as u8
            })
            .collect()
    }
}

fn gray(p: &[f32]) -> f32 {
    GRAY[0] * p[0] + GRAY[1] * p[1] + GRAY[2] * p[2]
}

fn blend1(x: f32, f: f32, other: f32) -> f32 {
    (f * x + (1.0 - f) * other).clamp(0.0, 1.0)
}

pub fn adjust_brightness(img: &mut Image, f: f32) {
    for v in &mut img.px {
        *v = (f * *v).clamp(0.0, 1.0);
    }
}

pub fn adjust_contrast(img: &mut Image, f: f32) {
    // torch sums in float32 with pairwise reduction; a float64 sum is at least as exact.
    let n = img.w * img.h;
    let sum: f64 = img.px.chunks_exact(3).map(|p| gray(p) as f64).sum();
    let mean = (sum / n.max(1) as f64) as f32;
    for v in &mut img.px {
        *v = blend1(*v, f, mean);
    }
}

pub fn adjust_saturation(img: &mut Image, f: f32) {
    for p in img.px.chunks_exact_mut(3) {
        let g = gray(p);
        for v in p {
            *v = blend1(*v, f, g);
        }
    }
}

/// torchvision's `_rgb_to_hsv`.
fn rgb_to_hsv(r: f32, g: f32, b: f32) -> (f32, f32, f32) {
    let maxc = r.max(g).max(b);
    let minc = r.min(g).min(b);
    let eqc = maxc == minc;
    let cr = maxc - minc;
    let s = cr / if eqc { 1.0 } else { maxc };
    let d = if eqc { 1.0 } else { cr };
    let (rc, gc, bc) = ((maxc - r) / d, (maxc - g) / d, (maxc - b) / d);
    let h = if maxc == r {
        bc - gc
    } else if maxc == g {
        2.0 + rc - bc
    } else {
        4.0 + gc - rc
    };
    let h = (h / 6.0 + 1.0).rem_euclid(1.0);
    (h, s, maxc)
}

/// torchvision's `_hsv_to_rgb`.
fn hsv_to_rgb(h: f32, s: f32, v: f32) -> [f32; 3] {
    let h6 = h * 6.0;
    let i = h6.floor();
    let f = h6 - i;
    let i = (i as i32).rem_euclid(6);
    let sxf = s * f;
    let q = ((1.0 - sxf) * v).clamp(0.0, 1.0);
    let t = ((sxf + (1.0 - s)) * v).clamp(0.0, 1.0);
    let p = ((1.0 - s) * v).clamp(0.0, 1.0);
    match i {
        0 => [v, t, p],
        1 => [q, v, p],
        2 => [p, v, t],
        3 => [p, q, v],
        4 => [t, p, v],
        _ => [v, p, q],
    }
}

pub fn adjust_hue(img: &mut Image, hue: f32) {
    for p in img.px.chunks_exact_mut(3) {
        let (h, s, v) = rgb_to_hsv(p[0], p[1], p[2]);
        let h = (h + hue).rem_euclid(1.0);
        p.copy_from_slice(&hsv_to_rgb(h, s, v));
    }
}

/// The normalised 1-D Gaussian torchvision builds: `x = linspace(−(k−1)/2, (k−1)/2, k)`.
pub fn gaussian_kernel(k: usize, sigma: f32) -> Vec<f32> {
    let half = (k as f32 - 1.0) * 0.5;
    let step = if k > 1 {
        2.0 * half / (k as f32 - 1.0)
    } else {
        0.0
    };
    let pdf: Vec<f32> = (0..k)
        .map(|i| {
            let x = -half + step * i as f32;
            (-0.5 * (x / sigma).powi(2)).exp()
        })
        .collect();
    let s: f32 = pdf.iter().sum();
    pdf.iter().map(|v| v / s).collect()
}

/// Reflect (mirror without repeating the edge), as `torch.nn.functional.pad(reflect)`.
fn reflect(i: isize, n: usize) -> usize {
    let n = n as isize;
    if n == 1 {
        return 0;
    }
    let period = 2 * (n - 1);
    let m = i.rem_euclid(period);
    (if m < n { m } else { period - m }) as usize
}

/// One 1-D pass of `kern` over an interleaved RGB image, along columns (`vertical`) or
/// rows, with reflect padding.
fn blur_pass(src: &[f32], dst: &mut [f32], w: usize, h: usize, kern: &[f32], vertical: bool) {
    let r = (kern.len() / 2) as isize;
    for y in 0..h {
        for x in 0..w {
            for c in 0..3 {
                let mut acc = 0.0f32;
                for (j, kv) in kern.iter().enumerate() {
                    let d = j as isize - r;
                    let (xx, yy) = if vertical {
                        (x, reflect(y as isize + d, h))
                    } else {
                        (reflect(x as isize + d, w), y)
                    };
                    acc += kv * src[(yy * w + xx) * 3 + c];
                }
                dst[(y * w + x) * 3 + c] = acc;
            }
        }
    }
}

/// `v2.functional.gaussian_blur(img, [k, k], [σ, σ])`: vertical, then horizontal.
pub fn gaussian_blur(img: &mut Image, k: usize, sigma: f32) {
    let kern = gaussian_kernel(k, sigma);
    let mut tmp = vec![0.0f32; img.px.len()];
    blur_pass(&img.px, &mut tmp, img.w, img.h, &kern, true);
    blur_pass(&tmp, &mut img.px, img.w, img.h, &kern, false);
}

/// Apply one draw to one image: the jitter in `order`, then the optional blur.
pub fn apply(img: &mut Image, j: &Jitter) {
    for op in j.order {
        match op {
            0 => adjust_brightness(img, j.brightness),
            1 => adjust_contrast(img, j.contrast),
            2 => adjust_saturation(img, j.saturation),
            _ => {
                if let Some(h) = j.hue {
                    adjust_hue(img, h);
                }
            }
        }
    }
    if let Some(s) = j.blur_sigma {
        gaussian_blur(img, BLUR_KERNEL, s);
    }
}
