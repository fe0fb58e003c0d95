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
    // Every output is the sum of its taps in tap order, from the start `Iterator::sum`
    // takes (so the bits are those of the plain per-output sum); the vertical pass runs
    // over whole rows at a time, which the compiler vectorises across the row.
    let zero: f32 = std::iter::empty::<f32>().sum();
    let mut tmp = vec![0.0f32; channels * in_h * out_w];
    for (row, dst) in data.chunks_exact(in_w).zip(tmp.chunks_exact_mut(out_w)) {
        for ((x0, w), d) in xs.iter().zip(dst) {
            let taps = &row[*x0..*x0 + w.len()];
            *d = taps.iter().zip(w).map(|(v, wk)| v * wk).sum();
        }
    }
    let mut out = vec![0.0f32; channels * out_h * out_w];
    for (plane, dst_plane) in tmp
        .chunks_exact(in_h * out_w)
        .zip(out.chunks_exact_mut(out_h * out_w))
    {
        for ((y0, w), dst) in ys.iter().zip(dst_plane.chunks_exact_mut(out_w)) {
            dst.fill(zero);
            for (k, wk) in w.iter().enumerate() {
                let src = &plane[(y0 + k) * out_w..(y0 + k + 1) * out_w];
                for (d, v) in dst.iter_mut().zip(src) {
                    *d += v * wk;
                }
            }
        }
    }
    out
}

/// uint8 HWC RGB → f32 CHW in [0, 1] (`/ 255`). `bgr` swaps the channel order first, for
/// JPEGs stored with the authors' R/B swap.
pub fn u8_hwc_to_chw(img: &[u8], h: usize, w: usize, bgr: bool) -> Vec<f32> {
    let n = h * w;
    assert_eq!(img.len(), 3 * n, "u8_hwc_to_chw: input size");
    let mut out = vec![0.0f32; 3 * n];
    let (p0, rest) = out.split_at_mut(n);
    let (p1, p2) = rest.split_at_mut(n);
    let (first, last) = if bgr { (2, 0) } else { (0, 2) };
    for (((px, a), b), c) in img.chunks_exact(3).zip(p0).zip(p1).zip(p2) {
        *a = f32::from(px[first]) / 255.0;
        *b = f32::from(px[1]) / 255.0;
        *c = f32::from(px[last]) / 255.0;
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
    fn the_resize_is_the_plain_per_output_sum_bit_for_bit() {
        // The per-output definition (taps in order, `Iterator::sum`), against the row-wise
        // passes, down (the training size from a robot frame) and up.
        fn plain(d: &[f32], c: usize, ih: usize, iw: usize, oh: usize, ow: usize) -> Vec<f32> {
            let (xs, ys) = (aa_weights(iw, ow), aa_weights(ih, oh));
            let mut tmp = vec![0.0f32; c * ih * ow];
            for ch in 0..c {
                for y in 0..ih {
                    for (ox, (x0, w)) in xs.iter().enumerate() {
                        tmp[(ch * ih + y) * ow + ox] = w
                            .iter()
                            .enumerate()
                            .map(|(k, wk)| d[(ch * ih + y) * iw + x0 + k] * wk)
                            .sum();
                    }
                }
            }
            let mut out = vec![0.0f32; c * oh * ow];
            for ch in 0..c {
                for (oy, (y0, w)) in ys.iter().enumerate() {
                    for ox in 0..ow {
                        out[(ch * oh + oy) * ow + ox] = w
                            .iter()
                            .enumerate()
                            .map(|(k, wk)| tmp[(ch * ih + y0 + k) * ow + ox] * wk)
                            .sum();
                    }
                }
            }
            out
        }
        let mut rng = hp_core::rng::Rng::new(7);
        for (ih, iw, oh, ow) in [(480, 640, 96, 128), (240, 320, 224, 308), (10, 12, 20, 30)] {
            let d: Vec<f32> = (0..3 * ih * iw).map(|_| rng.f64() as f32 - 0.5).collect();
            let got = resize_bilinear_aa(&d, 3, ih, iw, oh, ow);
            let want = plain(&d, 3, ih, iw, oh, ow);
            assert!(
                got.iter()
                    .zip(&want)
                    .all(|(a, b)| a.to_bits() == b.to_bits())
            );
        }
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
