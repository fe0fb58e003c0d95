//! Dataset statistics that merge: per-episode summaries (`hp.episode-stats/1`, written by
//! the `episode-stats` map stage and cached per episode) are combined by the `stats`
//! reduce stage, so adding episodes merges instead of recomputing.
//!
//! - Moments: count, mean and M2 per dimension (Welford within an episode, Chan et al.'s
//!   pairwise formula across them), so the merged mean and variance equal a recompute up
//!   to rounding; std is Bessel-corrected (N − 1) as torch's default, and also reported
//!   clipped at 1e-2 as the authors use it.
//! - Quantiles: a sparse histogram with bins of [`BIN`] per dimension, merged by adding
//!   counts. A quantile q is the centre of the bin holding the order statistic of rank
//!   ⌈q·N⌉ (numpy's `inverted_cdf`), so it is within `BIN / 2` of the exact value.

use std::collections::BTreeMap;

pub mod plot;

use hp_core::layout::DIM;
use serde::{Deserialize, Serialize};

pub const EPISODE_SCHEMA: &str = "hp.episode-stats/1";
pub const SCHEMA: &str = "hp.stats/1";
/// Histogram bin width (in each dimension's unit: m, or unitless for 6D rotations).
pub const BIN: f64 = 1e-4;
pub const QUANTILES: [(&str, f64); 5] = [
    ("q01", 0.01),
    ("q10", 0.10),
    ("q50", 0.50),
    ("q90", 0.90),
    ("q99", 0.99),
];

/// Moments and a mergeable histogram of one 54-D vector series.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    pub count: u64,
    pub mean: Vec<f64>,
    pub m2: Vec<f64>,
    pub min: Vec<f64>,
    pub max: Vec<f64>,
    /// Per dimension: (bin index, count), sorted by bin.
    pub sketch: Vec<Vec<(i64, u64)>>,
}

impl Default for Summary {
    fn default() -> Self {
        Summary {
            count: 0,
            mean: vec![0.0; DIM],
            m2: vec![0.0; DIM],
            min: vec![f64::INFINITY; DIM],
            max: vec![f64::NEG_INFINITY; DIM],
            sketch: vec![Vec::new(); DIM],
        }
    }
}

impl Summary {
    /// Summarise a series (one episode).
    pub fn of(rows: &[[f64; DIM]]) -> Summary {
        let mut s = Summary::default();
        let mut bins: Vec<BTreeMap<i64, u64>> = vec![BTreeMap::new(); DIM];
        for (i, r) in rows.iter().enumerate() {
            let n = (i + 1) as f64;
            for k in 0..DIM {
                let x = r[k];
                let d = x - s.mean[k];
                s.mean[k] += d / n;
                s.m2[k] += d * (x - s.mean[k]);
                s.min[k] = s.min[k].min(x);
                s.max[k] = s.max[k].max(x);
                *bins[k].entry((x / BIN).floor() as i64).or_insert(0) += 1;
            }
        }
        s.count = rows.len() as u64;
        s.sketch = bins.into_iter().map(|b| b.into_iter().collect()).collect();
        s
    }

    /// Merge `o` into `self` (Chan et al.: exact for the moments up to rounding). Costs
    /// the size of both sketches; to merge many summaries use [`Merger`].
    pub fn merge(&mut self, o: &Summary) {
        let mut m = Merger::from(std::mem::take(self));
        m.add(o);
        *self = m.finish();
    }

    /// The moments, min and max of `o` merged into `self`; the sketch is left alone.
    fn merge_moments(&mut self, o: &Summary) {
        if o.count == 0 {
            return;
        }
        if self.count == 0 {
            self.count = o.count;
            self.mean.clone_from(&o.mean);
            self.m2.clone_from(&o.m2);
            self.min.clone_from(&o.min);
            self.max.clone_from(&o.max);
            return;
        }
        let (na, nb) = (self.count as f64, o.count as f64);
        let n = na + nb;
        for k in 0..DIM {
            let d = o.mean[k] - self.mean[k];
            self.mean[k] += d * nb / n;
            self.m2[k] += o.m2[k] + d * d * na * nb / n;
            self.min[k] = self.min[k].min(o.min[k]);
            self.max[k] = self.max[k].max(o.max[k]);
        }
        self.count += o.count;
    }

    pub fn std_n1(&self) -> Vec<f64> {
        let d = (self.count as f64 - 1.0).max(1.0);
        self.m2.iter().map(|m| (m.max(0.0) / d).sqrt()).collect()
    }

    /// The `inverted_cdf` quantile of dimension `k`, to within `BIN / 2`.
    pub fn quantile(&self, k: usize, q: f64) -> Option<f64> {
        if self.count == 0 {
            return None;
        }
        let rank = ((q * self.count as f64).ceil() as u64).clamp(1, self.count);
        let mut cum = 0;
        for &(b, c) in &self.sketch[k] {
            cum += c;
            if cum >= rank {
                // Clamp the bin centre into the observed range (exact at the extremes).
                return Some(((b as f64 + 0.5) * BIN).clamp(self.min[k], self.max[k]));
            }
        }
        None
    }
}

/// Merges many summaries: the sketches accumulate in ordered maps, so each merge costs
/// the size of the incoming sketch, not of the merged one (merging 10k episodes one
/// `Summary::merge` at a time was quadratic).
pub struct Merger {
    s: Summary,
    bins: Vec<BTreeMap<i64, u64>>,
}

impl Default for Merger {
    fn default() -> Self {
        Merger::from(Summary::default())
    }
}

impl From<Summary> for Merger {
    fn from(mut s: Summary) -> Merger {
        let bins = std::mem::take(&mut s.sketch)
            .into_iter()
            .map(|v| v.into_iter().collect())
            .collect::<Vec<_>>();
        let bins = if bins.len() == DIM {
            bins
        } else {
            vec![BTreeMap::new(); DIM]
        };
        Merger { s, bins }
    }
}

impl Merger {
    pub fn add(&mut self, o: &Summary) {
        if o.count == 0 {
            return;
        }
        self.s.merge_moments(o);
        for (m, sk) in self.bins.iter_mut().zip(&o.sketch) {
            for &(b, c) in sk {
                *m.entry(b).or_insert(0) += c;
            }
        }
    }

    pub fn count(&self) -> u64 {
        self.s.count
    }

    pub fn finish(self) -> Summary {
        let mut s = self.s;
        s.sketch = self
            .bins
            .into_iter()
            .map(|m| m.into_iter().collect())
            .collect();
        s
    }
}

/// One episode's statistics file.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpisodeStats {
    pub schema: String,
    pub episode: String,
    pub embodiment: String,
    pub labels: hp_core::Labels,
    pub frames: u64,
    pub duration_s: f64,
    pub state: Summary,
    pub action: Summary,
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rows(n: usize, seed: u64) -> Vec<[f64; DIM]> {
        let mut x = seed;
        (0..n)
            .map(|_| {
                std::array::from_fn(|k| {
                    x = x
                        .wrapping_mul(6364136223846793005)
                        .wrapping_add(1442695040888963407);
                    ((x >> 11) as f64 / (1u64 << 53) as f64 - 0.5) * (k as f64 + 1.0)
                })
            })
            .collect()
    }

    #[test]
    fn merging_equals_recomputing() {
        let (a, b, c) = (rows(50, 1), rows(7, 2), rows(120, 3));
        let mut m = Summary::of(&a);
        m.merge(&Summary::of(&b));
        m.merge(&Summary::of(&c));
        let all: Vec<_> = a.iter().chain(&b).chain(&c).copied().collect();
        let r = Summary::of(&all);
        assert_eq!(m.count, r.count);
        assert_eq!(m.sketch, r.sketch, "histograms merge exactly");
        for k in 0..DIM {
            assert!((m.mean[k] - r.mean[k]).abs() <= 1e-12 * r.mean[k].abs().max(1.0));
            assert!((m.std_n1()[k] - r.std_n1()[k]).abs() <= 1e-12 * r.std_n1()[k]);
            assert_eq!((m.min[k], m.max[k]), (r.min[k], r.max[k]));
        }
    }

    #[test]
    fn quantiles_are_within_half_a_bin_of_the_order_statistic() {
        let r = rows(999, 9);
        let s = Summary::of(&r);
        for k in [0, 17, 53] {
            let mut v: Vec<f64> = r.iter().map(|x| x[k]).collect();
            v.sort_by(f64::total_cmp);
            for (_, q) in QUANTILES {
                let rank = ((q * v.len() as f64).ceil() as usize).clamp(1, v.len());
                let exact = v[rank - 1];
                assert!(
                    (s.quantile(k, q).unwrap() - exact).abs() <= BIN / 2.0 + 1e-12,
                    "k {k} q {q}"
                );
            }
        }
    }
}
