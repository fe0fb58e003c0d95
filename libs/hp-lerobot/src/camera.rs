//! lerobot's image statistics of one camera: which frames it samples
//! (`sample_indices`), a 256-bin histogram per channel of their downsampled pixels
//! (`Camera`), mergeable across episodes by addition, and the ten statistics
//! `meta/stats.json` holds (`Camera::json`): per channel over [0, 1], shape (3, 1, 1),
//! exact from the histograms.

use hp_stats::QUANTILES;
use serde::{Deserialize, Serialize};
use serde_json::{Value, json};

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
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Camera {
    frames: u64,
    #[serde(with = "hist_serde")]
    hist: [[u64; 256]; 3],
}

impl Default for Camera {
    fn default() -> Camera {
        Camera::new()
    }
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

    /// Another episode's sampled frames of the same camera.
    pub fn merge(&mut self, other: &Camera) {
        self.frames += other.frames;
        for (a, b) in self.hist.iter_mut().zip(&other.hist) {
            for (x, y) in a.iter_mut().zip(b) {
                *x += y;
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

/// The histograms as three lists of 256 counts (serde derives arrays up to 32 long).
mod hist_serde {
    use serde::de::Error;
    use serde::{Deserialize, Deserializer, Serialize, Serializer};

    pub fn serialize<S: Serializer>(h: &[[u64; 256]; 3], s: S) -> Result<S::Ok, S::Error> {
        h.iter()
            .map(|c| c.as_slice())
            .collect::<Vec<_>>()
            .serialize(s)
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<[[u64; 256]; 3], D::Error> {
        let v: Vec<Vec<u64>> = Vec::deserialize(d)?;
        let mut h = [[0; 256]; 3];
        if v.len() != 3 {
            return Err(D::Error::custom(format!("{} channels, not 3", v.len())));
        }
        for (c, counts) in h.iter_mut().zip(&v) {
            if counts.len() != 256 {
                return Err(D::Error::custom(format!("{} bins, not 256", counts.len())));
            }
            c.copy_from_slice(counts);
        }
        Ok(h)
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
    fn histograms_merge_and_round_trip() {
        let mut a = Camera::new();
        a.add(&[0, 128, 255, 10, 20, 30], 2, 1);
        let mut b = Camera::new();
        b.add(&[255, 255, 255], 1, 1);
        let mut both = Camera::new();
        both.add(&[0, 128, 255, 10, 20, 30], 2, 1);
        both.add(&[255, 255, 255], 1, 1);
        let text = serde_json::to_string(&a).unwrap();
        let mut back: Camera = serde_json::from_str(&text).unwrap();
        assert_eq!(back, a);
        back.merge(&b);
        assert_eq!(back, both);
        assert_eq!(back.json(), both.json());
        assert!(serde_json::from_str::<Camera>(r#"{"frames":1,"hist":[[1]]}"#).is_err());
    }
}
