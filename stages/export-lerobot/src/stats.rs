//! `meta/stats.json`: for every non-string feature, lerobot's ten statistics (`min`,
//! `max`, `mean`, `std`, `count`, `q01` … `q99`) over every exported frame, streamed.
//!
//! - The 54-D vectors: `hp-stats` summaries of the float32 values, merged across episodes
//!   (moments exact up to rounding; quantiles `inverted_cdf` within `hp_stats::BIN / 2`).
//! - Integer scalars (frame, episode, task indices, placement) and the timestamps: exact
//!   moments, quantiles from a histogram of the values (exact for integers, 1 ms bins for
//!   `hp.t_ns`).
//! - Cameras: lerobot's sampling (`sample_indices`: `max(100, n^0.75)` frames, at most
//!   10,000, evenly spaced; every 4th pixel of a 640-wide frame, as
//!   `auto_downsample_height_width`), per channel over [0, 1], shape (3, 1, 1); exact from
//!   a 256-bin histogram per channel.
//!
//! Unlike lerobot (which interpolates within a 5,000-bin histogram per episode and averages
//! the episodes' quantiles weighted by their counts), quantiles here are of the whole
//! dataset's values.

use std::collections::BTreeMap;

use hp_core::layout::DIM;
use hp_stats::{Merger, QUANTILES, Summary};
use serde_json::{Value, json};

/// Moments and a histogram of one scalar series.
pub struct Scalar {
    count: u64,
    mean: f64,
    m2: f64,
    min: f64,
    max: f64,
    /// Value / `bin` (rounded down) → count.
    bins: BTreeMap<i64, u64>,
    bin: f64,
    integer: bool,
}

impl Scalar {
    pub fn new(bin: f64, integer: bool) -> Scalar {
        Scalar {
            count: 0,
            mean: 0.0,
            m2: 0.0,
            min: f64::INFINITY,
            max: f64::NEG_INFINITY,
            bins: BTreeMap::new(),
            bin,
            integer,
        }
    }

    pub fn add(&mut self, x: f64) {
        self.count += 1;
        let d = x - self.mean;
        self.mean += d / self.count as f64;
        self.m2 += d * (x - self.mean);
        self.min = self.min.min(x);
        self.max = self.max.max(x);
        *self.bins.entry((x / self.bin).floor() as i64).or_insert(0) += 1;
    }

    fn quantile(&self, q: f64) -> f64 {
        let rank = ((q * self.count as f64).ceil() as u64).clamp(1, self.count.max(1));
        let mut cum = 0;
        for (&b, &c) in &self.bins {
            cum += c;
            if cum >= rank {
                let v = if self.bin == 1.0 {
                    b as f64
                } else {
                    (b as f64 + 0.5) * self.bin
                };
                return v.clamp(self.min, self.max);
            }
        }
        self.max
    }

    pub fn json(&self) -> Value {
        let num = |v: f64| {
            if self.integer {
                json!(v as i64)
            } else {
                json!(v)
            }
        };
        let mut m = serde_json::Map::new();
        m.insert("min".into(), json!([num(self.min)]));
        m.insert("max".into(), json!([num(self.max)]));
        m.insert("mean".into(), json!([self.mean]));
        let var = if self.count > 0 {
            self.m2.max(0.0) / self.count as f64
        } else {
            0.0
        };
        m.insert("std".into(), json!([var.sqrt()]));
        m.insert("count".into(), json!([self.count]));
        for (name, q) in QUANTILES {
            m.insert(name.into(), json!([self.quantile(q)]));
        }
        Value::Object(m)
    }
}

/// A 54-D vector feature (state or action), merged across episodes.
#[derive(Default)]
pub struct Vector {
    merger: Merger,
}

impl Vector {
    /// One episode's rows (the float32 values written, widened).
    pub fn add_episode(&mut self, rows: &[[f64; DIM]]) {
        self.merger.add(&Summary::of(rows));
    }

    pub fn json(self) -> Value {
        let s = self.merger.finish();
        let n = s.count.max(1) as f64;
        let std: Vec<f64> = s.m2.iter().map(|m| (m.max(0.0) / n).sqrt()).collect();
        let mut m = serde_json::Map::new();
        m.insert("min".into(), json!(s.min));
        m.insert("max".into(), json!(s.max));
        m.insert("mean".into(), json!(s.mean));
        m.insert("std".into(), json!(std));
        m.insert("count".into(), json!([s.count]));
        for (name, q) in QUANTILES {
            let v: Vec<f64> = (0..DIM)
                .map(|k| s.quantile(k, q).unwrap_or(f64::NAN))
                .collect();
            m.insert(name.into(), json!(v));
        }
        Value::Object(m)
    }
}

/// lerobot's `estimate_num_samples` and `sample_indices`: which frames of an episode of
/// `n` frames its image statistics read.
pub fn sample_indices(n: usize) -> Vec<usize> {
    if n == 0 {
        return Vec::new();
    }
    let min = n.min(100);
    let k = ((n as f64).powf(0.75) as usize).clamp(min, 10_000.max(min));
    if k == 1 {
        return vec![0];
    }
    let step = (n - 1) as f64 / (k - 1) as f64;
    // numpy rounds halves to even.
    (0..k)
        .map(|i| (i as f64 * step).round_ties_even() as usize)
        .collect()
}

/// One camera's per-channel histograms over the sampled frames.
pub struct Camera {
    frames: u64,
    hist: [[u64; 256]; 3],
}

impl Camera {
    pub fn new() -> Camera {
        Camera {
            frames: 0,
            hist: [[0; 256]; 3],
        }
    }

    /// A sampled frame (RGB, row-major), downsampled as lerobot does.
    pub fn add(&mut self, px: &[u8], w: usize, h: usize) {
        self.frames += 1;
        let f = if w.max(h) < 300 {
            1
        } else if w > h {
            (w / 150).max(1)
        } else {
            (h / 150).max(1)
        };
        for y in (0..h).step_by(f) {
            for x in (0..w).step_by(f) {
                let i = 3 * (y * w + x);
                if let Some(p) = px.get(i..i + 3) {
                    for (h, &v) in self.hist.iter_mut().zip(p) {
                        h[usize::from(v)] += 1;
                    }
                }
            }
        }
    }

    pub fn json(&self) -> Value {
        let per = |f: &dyn Fn(&[u64; 256]) -> f64| -> Value {
            json!(
                self.hist
                    .iter()
                    .map(|h| json!([[f(h) / 255.0]]))
                    .collect::<Vec<_>>()
            )
        };
        let total = |h: &[u64; 256]| h.iter().sum::<u64>();
        let mean = |h: &[u64; 256]| {
            let n = total(h).max(1) as f64;
            h.iter()
                .enumerate()
                .map(|(v, &c)| v as f64 * c as f64)
                .sum::<f64>()
                / n
        };
        let std = |h: &[u64; 256]| {
            let n = total(h).max(1) as f64;
            let m = mean(h);
            (h.iter()
                .enumerate()
                .map(|(v, &c)| (v as f64 - m).powi(2) * c as f64)
                .sum::<f64>()
                / n)
                .sqrt()
        };
        let first = |h: &[u64; 256]| h.iter().position(|&c| c > 0).unwrap_or(0) as f64;
        let last = |h: &[u64; 256]| h.iter().rposition(|&c| c > 0).unwrap_or(0) as f64;
        let quant = |q: f64| {
            move |h: &[u64; 256]| {
                let n = total(h);
                let rank = ((q * n as f64).ceil() as u64).clamp(1, n.max(1));
                let mut cum = 0;
                for (v, &c) in h.iter().enumerate() {
                    cum += c;
                    if cum >= rank {
                        return v as f64;
                    }
                }
                255.0
            }
        };
        let mut m = serde_json::Map::new();
        m.insert("min".into(), per(&first));
        m.insert("max".into(), per(&last));
        m.insert("mean".into(), per(&mean));
        m.insert("std".into(), per(&std));
        m.insert("count".into(), json!([self.frames]));
        for (name, q) in QUANTILES {
            m.insert(name.into(), per(&quant(q)));
        }
        Value::Object(m)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn samples_match_lerobot() {
        // numpy: np.round(np.linspace(0, n - 1, k)).astype(int) with lerobot's k.
        assert_eq!(sample_indices(5), vec![0, 1, 2, 3, 4]);
        let s = sample_indices(300);
        assert_eq!(s.len(), 100);
        assert_eq!(&s[..4], &[0, 3, 6, 9]);
        assert_eq!(*s.last().unwrap(), 299);
        // 1000 frames: int(1000 ** 0.75) = 177 samples.
        assert_eq!(sample_indices(1000).len(), 177);
        assert!(sample_indices(0).is_empty());
        assert_eq!(sample_indices(1), vec![0]);
    }

    #[test]
    fn scalar_quantiles_are_inverted_cdf() {
        let mut s = Scalar::new(1.0, true);
        for x in 0..10 {
            s.add(f64::from(x));
        }
        let j = s.json();
        assert_eq!(j["q50"], json!([4.0]));
        assert_eq!(j["q99"], json!([9.0]));
        assert_eq!(j["min"], json!([0]));
        assert_eq!(j["count"], json!([10]));
        let std = j["std"][0].as_f64().unwrap();
        assert!((std - 8.25f64.sqrt()).abs() < 1e-12);
    }
}
