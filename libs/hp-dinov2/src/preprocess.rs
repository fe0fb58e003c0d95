//! The authors' image path into DINOv2: 240×320 frames, `/255`, resized inside the policy
//! to 224×308 with torchvision `Resize` — bilinear with antialiasing, which on tensors is
//! PyTorch's `interpolate(mode="bilinear", align_corners=False, antialias=True)` — then
//! ImageNet normalisation.

/// Per output index: first tap and normalised weights (PyTorch's separable AA filter,
/// computed in f32 as its CPU kernel does for float input).
fn aa_weights(in_len: usize, out_len: usize) -> Vec<(usize, Vec<f32>)> {
    let scale = in_len as f32 / out_len as f32;
    let support = if scale >= 1.0 { scale } else { 1.0 };
    let inv = if scale >= 1.0 { 1.0 / scale } else { 1.0 };
    (0..out_len)
        .map(|i| {
            let center = scale * (i as f32 + 0.5);
            let xmin = ((center - support + 0.5).max(0.0)) as usize;
            let xmax = ((center + support + 0.5) as usize).min(in_len);
            let mut w: Vec<f32> = (xmin..xmax)
                .map(|j| {
                    let x = ((j as f32) - center + 0.5) * inv;
                    (1.0 - x.abs()).max(0.0)
                })
                .collect();
            let sum: f32 = w.iter().sum();
            if sum > 0.0 {
                w.iter_mut().for_each(|v| *v /= sum);
            }
            (xmin, w)
        })
        .collect()
}

/// Antialiased bilinear resize of a `(channels, in_h, in_w)` f32 array (horizontal pass,
/// then vertical, in f32).
pub fn resize_bilinear_aa(
    data: &[f32],
    channels: usize,
    in_h: usize,
    in_w: usize,
    out_h: usize,
    out_w: usize,
) -> Vec<f32> {
    assert_eq!(data.len(), channels * in_h * in_w, "resize: input size");
    let xs = aa_weights(in_w, out_w);
    let ys = aa_weights(in_h, out_h);
    let mut tmp = vec![0.0f32; channels * in_h * out_w];
    for c in 0..channels {
        for y in 0..in_h {
            let row = &data[(c * in_h + y) * in_w..(c * in_h + y + 1) * in_w];
            for (ox, (x0, w)) in xs.iter().enumerate() {
                tmp[(c * in_h + y) * out_w + ox] =
                    w.iter().enumerate().map(|(k, wk)| row[x0 + k] * wk).sum();
            }
        }
    }
    let mut out = vec![0.0f32; channels * out_h * out_w];
    for c in 0..channels {
        for (oy, (y0, w)) in ys.iter().enumerate() {
            for ox in 0..out_w {
                out[(c * out_h + oy) * out_w + ox] = w
                    .iter()
                    .enumerate()
                    .map(|(k, wk)| tmp[(c * in_h + y0 + k) * out_w + ox] * wk)
                    .sum();
            }
        }
    }
    out
}

/// uint8 HWC RGB → f32 CHW in [0, 1] (`/ 255`). `bgr` swaps the channel order first, for
/// JPEGs stored with the authors' R/B swap.
pub fn u8_hwc_to_chw(img: &[u8], h: usize, w: usize, bgr: bool) -> Vec<f32> {
    let mut out = vec![0.0f32; 3 * h * w];
    for y in 0..h {
        for x in 0..w {
            for c in 0..3 {
                let src = if bgr { 2 - c } else { c };
                out[(c * h + y) * w + x] = f32::from(img[(y * w + x) * 3 + src]) / 255.0;
            }
        }
    }
    out
}

/// ImageNet normalisation in place on a CHW f32 array.
pub fn normalize_chw(chw: &mut [f32], h: usize, w: usize) {
    const MEAN: [f32; 3] = [0.485, 0.456, 0.406];
    const STD: [f32; 3] = [0.229, 0.224, 0.225];
    for c in 0..3 {
        for v in &mut chw[c * h * w..(c + 1) * h * w] {
            *v = (*v - MEAN[c]) / STD[c];
        }
    }
}

/// One camera frame (uint8 HWC, `h × w`, RGB or BGR as ingest recorded) to the model's
/// input: `/255`, the policy resize to 224×308, ImageNet normalisation; (1, 3, 224, 308).
pub fn frame_to_pixels(
    img: &[u8],
    h: usize,
    w: usize,
    bgr: bool,
    device: &candle_core::Device,
) -> Result<candle_core::Tensor, candle_core::Error> {
    frame_to_pixels_at(img, h, w, bgr, (16 * 14, 22 * 14), device)
}

/// [`frame_to_pixels`] to another input size (`out_h × out_w`, multiples of the patch
/// size): a smaller patch grid for CPU-sized training.
pub fn frame_to_pixels_at(
    img: &[u8],
    h: usize,
    w: usize,
    bgr: bool,
    (out_h, out_w): (usize, usize),
    device: &candle_core::Device,
) -> Result<candle_core::Tensor, candle_core::Error> {
    if img.len() != h * w * 3 {
        return Err(candle_core::Error::Msg(format!(
            "frame has {} bytes, expected {h}×{w}×3",
            img.len()
        )));
    }
    let chw = u8_hwc_to_chw(img, h, w, bgr);
    let mut out = resize_bilinear_aa(&chw, 3, h, w, out_h, out_w);
    normalize_chw(&mut out, out_h, out_w);
    candle_core::Tensor::from_vec(out, (1, 3, out_h, out_w), device)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn weights_are_normalised_and_constant_is_kept() {
        for (i, o) in [(240, 224), (320, 308), (10, 20)] {
            for (_, w) in aa_weights(i, o) {
                assert!((w.iter().sum::<f32>() - 1.0).abs() < 1e-6);
            }
        }
        let out = resize_bilinear_aa(&vec![0.25; 3 * 24 * 32], 3, 24, 32, 22, 30);
        assert!(out.iter().all(|v| (v - 0.25).abs() < 1e-7));
    }

    #[test]
    fn bgr_swaps_red_and_blue() {
        let img = [10u8, 20, 30];
        assert_eq!(
            u8_hwc_to_chw(&img, 1, 1, true),
            vec![30.0 / 255.0, 20.0 / 255.0, 10.0 / 255.0]
        );
    }
}
