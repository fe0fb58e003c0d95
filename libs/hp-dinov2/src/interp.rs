//! Bicubic resampling as PyTorch's `F.interpolate(mode="bicubic", align_corners=False,
//! antialias=False)` with an explicit output size: source coordinate
//! `(o + 0.5)·(in/out) − 0.5` (not clamped), cubic convolution with A = −0.75, taps clamped
//! to the border.

const A: f64 = -0.75;

fn cubic_weights(t: f64) -> [f64; 4] {
    let w0 = ((A * (t + 1.0) - 5.0 * A) * (t + 1.0) + 8.0 * A) * (t + 1.0) - 4.0 * A;
    let w1 = ((A + 2.0) * t - (A + 3.0)) * t * t + 1.0;
    let u = 1.0 - t;
    let w2 = ((A + 2.0) * u - (A + 3.0)) * u * u + 1.0;
    let v = 2.0 - t;
    let w3 = ((A * v - 5.0 * A) * v + 8.0 * A) * v - 4.0 * A;
    [w0, w1, w2, w3]
}

/// Taps (clamped indices) and weights for each output position along one axis.
fn axis(in_len: usize, out_len: usize) -> Vec<([usize; 4], [f64; 4])> {
    let scale = in_len as f64 / out_len as f64;
    (0..out_len)
        .map(|o| {
            let src = (o as f64 + 0.5) * scale - 0.5;
            let x0 = src.floor();
            let t = src - x0;
            let base = x0 as i64;
            let idx = [-1i64, 0, 1, 2].map(|d| (base + d).clamp(0, in_len as i64 - 1) as usize);
            (idx, cubic_weights(t))
        })
        .collect()
}

/// Resample a `(channels, in_h, in_w)` array (row-major) to `(channels, out_h, out_w)`.
pub fn bicubic(
    data: &[f32],
    channels: usize,
    in_h: usize,
    in_w: usize,
    out_h: usize,
    out_w: usize,
) -> Vec<f32> {
    assert_eq!(data.len(), channels * in_h * in_w, "bicubic: input size");
    let ys = axis(in_h, out_h);
    let xs = axis(in_w, out_w);
    let mut out = vec![0.0f32; channels * out_h * out_w];
    for c in 0..channels {
        let plane = &data[c * in_h * in_w..(c + 1) * in_h * in_w];
        for (oy, (yi, yw)) in ys.iter().enumerate() {
            for (ox, (xi, xw)) in xs.iter().enumerate() {
                let mut acc = 0.0f64;
                for (r, &y) in yi.iter().enumerate() {
                    let row = &plane[y * in_w..(y + 1) * in_w];
                    let mut line = 0.0f64;
                    for (k, &x) in xi.iter().enumerate() {
                        line += f64::from(row[x]) * xw[k];
                    }
                    acc += line * yw[r];
                }
                out[c * out_h * out_w + oy * out_w + ox] = acc as f32;
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn weights_sum_to_one_and_identity_size_is_identity() {
        for t in [0.0, 0.25, 0.5, 0.9] {
            let w = cubic_weights(t);
            assert!((w.iter().sum::<f64>() - 1.0).abs() < 1e-12);
        }
        let data: Vec<f32> = (0..12).map(|i| i as f32 * 0.5).collect();
        assert_eq!(bicubic(&data, 1, 3, 4, 3, 4), data);
    }

    #[test]
    fn constant_stays_constant() {
        let data = vec![2.5f32; 2 * 4 * 4];
        let out = bicubic(&data, 2, 4, 4, 16, 22);
        assert!(out.iter().all(|v| (v - 2.5).abs() < 1e-6));
    }
}
