//! `meta/stats.json`: for every non-string feature, lerobot's ten statistics (`min`,
//! `max`, `mean`, `std`, `count`, `q01` … `q99`) over every exported frame, streamed.
//!
//! - The 54-D vectors: `hp-stats` summaries of the float32 values, merged across episodes
//!   (moments exact up to rounding; quantiles `inverted_cdf` within `hp_stats::BIN / 2`).
//! - Integer scalars (frame, episode, task indices, placement) and the timestamps: exact
//!   moments, quantiles from a histogram of the values (exact for integers, 1 ms bins for
//!   `hp.t_ns`).
//! - Cameras: `hp_lerobot::camera` (lerobot's sampling and downsampling, exact from a
//!   256-bin histogram per channel), merged here across episodes.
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

#[cfg(test)]
mod tests {
    use super::*;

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
