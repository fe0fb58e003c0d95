//! Dataset statistics that merge: per-episode summaries (`hp.episode-stats/3`, written by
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

pub mod normalization;
pub mod sketch;

use hp_core::layout::DIM;
use serde::{Deserialize, Serialize};

pub const EPISODE_SCHEMA: &str = "hp.episode-stats/3";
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

/// `v.floor() as i64`, bit for bit (NaN → 0, saturating at the ends), without a call
/// into libm: `floor` is not inlined without SSE4.1, and it was a third of the cost of
/// binning an episode's values.
#[inline]
pub fn floor_i64(v: f64) -> i64 {
    let t = v as i64;
    if (t as f64) > v {
        t.saturating_sub(1)
    } else {
        t
    }
}

/// Every value finite: the exponent bits of none all set (a branch-free fold over the
/// row; `any(!is_finite)` branches at every value).
pub fn all_finite(r: &[f64]) -> bool {
    const EXP: u64 = 0x7ff0_0000_0000_0000;
    !r.iter()
        .fold(false, |bad, v| bad | (v.to_bits() & EXP == EXP))
}

/// Moments and a mergeable histogram of one 54-D vector series.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    pub count: u64,
    pub mean: Vec<f64>,
    pub m2: Vec<f64>,
    pub min: Vec<f64>,
    pub max: Vec<f64>,
    /// Per dimension: (bin index, count), sorted by bin. An episode's moments and sketches
    /// live in `episode-stats.bin` ([`sketch`], `hp.episode-stats/3`).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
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
        // Bin indices per dimension, sorted and run-length counted at the end (an ordered
        // map per value was most of the stage's time).
        let mut bins: Vec<Vec<i64>> = (0..DIM).map(|_| Vec::with_capacity(rows.len())).collect();
        for (i, r) in rows.iter().enumerate() {
            let n = (i + 1) as f64;
            for k in 0..DIM {
                let x = r[k];
                let d = x - s.mean[k];
                s.mean[k] += d / n;
                s.m2[k] += d * (x - s.mean[k]);
                s.min[k] = s.min[k].min(x);
                s.max[k] = s.max[k].max(x);
                bins[k].push(floor_i64(x / BIN));
            }
        }
        s.count = rows.len() as u64;
        s.sketch = bins
            .into_iter()
            .map(|mut b| {
                b.sort_unstable();
                let mut runs: Vec<(i64, u64)> = Vec::new();
                for v in b {
                    match runs.last_mut() {
                        Some((last, c)) if *last == v => *c += 1,
                        _ => runs.push((v, 1)),
                    }
                }
                runs
            })
            .collect();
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
    pub fn merge_moments(&mut self, o: &Summary) {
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

/// Exact `inverted_cdf` quantiles of the merged histograms of many summaries, in memory
/// that does not grow with their number (the reduce at 10k episodes must not hold a
/// merged sketch whose size grows with the data).
///
/// Radix selection over repeated passes: the first window of each dimension is the bin
/// range [bin(min), bin(max)]; each pass counts the incoming sketches into [`SLOTS`]
/// slots of every open window and narrows each target (one per quantile) to the slot
/// holding its rank, until a window is one bin. The answer is the bin that
/// [`Summary::quantile`] finds in the merged sketch, bin for bin; memory is
/// `DIM × 5 × SLOTS` counters at most; passes ⌈log_SLOTS(range / BIN)⌉ (2 for ranges
/// up to 6.5 units, 3 up to 1.6 km).
pub struct QuantileSelect {
    min: Vec<f64>,
    max: Vec<f64>,
    dims: Vec<DimSelect>,
}

pub const SLOTS: i64 = 256;
const BIN_LIMIT: i64 = 1 << 60;

struct DimSelect {
    /// One per entry of [`QUANTILES`].
    targets: Vec<Target>,
    /// Open windows, shared by targets that share one: (start, end, width, counts).
    windows: Vec<Window>,
}

#[derive(Clone, Copy)]
struct Target {
    rank: u64,
    /// Count of values below the current window.
    below: u64,
    window: Option<usize>,
    found: Option<i64>,
}

struct Window {
    start: i64,
    end: i64,
    width: i64,
    counts: Vec<u64>,
}

impl Window {
    fn new(start: i64, end: i64) -> Window {
        Window::with_slots(start, end, SLOTS)
    }

    fn with_slots(start: i64, end: i64, slots: i64) -> Window {
        let len = end - start;
        let width = (len + slots - 1) / slots;
        let n = ((len + width - 1) / width) as usize;
        Window {
            start,
            end,
            width,
            counts: vec![0; n],
        }
    }
}

impl QuantileSelect {
    /// For a merged summary's count, min and max (moments merged in a first pass).
    pub fn new(count: u64, min: &[f64], max: &[f64]) -> QuantileSelect {
        QuantileSelect::build(count, min, max, false)
    }

    /// The same selection with one counter per bin of each dimension's range: answered
    /// in one pass, in [`QuantileSelect::dense_counters`] counters (use it where that
    /// fits the memory at hand; [`QuantileSelect::new`] needs at most `DIM × 5 × SLOTS`).
    pub fn new_dense(count: u64, min: &[f64], max: &[f64]) -> QuantileSelect {
        QuantileSelect::build(count, min, max, true)
    }

    /// The counters [`QuantileSelect::new_dense`] allocates for this range: the bins
    /// from bin(min) to bin(max) of every dimension (saturating; absurd ranges are
    /// astronomically many).
    pub fn dense_counters(min: &[f64], max: &[f64]) -> u64 {
        (0..DIM)
            .filter(|&k| min[k].is_finite() && max[k].is_finite())
            .map(|k| {
                let bin = |x: f64| ((x / BIN).floor() as i64).clamp(-BIN_LIMIT, BIN_LIMIT);
                (bin(max[k]) - bin(min[k])).max(0) as u64 + 1
            })
            .fold(0u64, u64::saturating_add)
    }

    fn build(count: u64, min: &[f64], max: &[f64], dense: bool) -> QuantileSelect {
        let dims = (0..DIM)
            .map(|k| {
                // min > max only from a damaged summary: no window (and no division by 0).
                let usable =
                    count > 0 && min[k].is_finite() && max[k].is_finite() && min[k] <= max[k];
                let mut windows = Vec::new();
                if usable {
                    // Bins are clamped to ±2^60 (1e14 units) so that the window arithmetic
                    // cannot overflow on absurd values; a quantile beyond them stays None.
                    let bin = |x: f64| ((x / BIN).floor() as i64).clamp(-BIN_LIMIT, BIN_LIMIT);
                    let (start, end) = (bin(min[k]), bin(max[k]) + 1);
                    windows.push(if dense {
                        Window::with_slots(start, end, end - start)
                    } else {
                        Window::new(start, end)
                    });
                }
                let targets = QUANTILES
                    .iter()
                    .map(|&(_, q)| Target {
                        rank: ((q * count as f64).ceil() as u64).clamp(1, count.max(1)),
                        below: 0,
                        window: usable.then_some(0),
                        found: None,
                    })
                    .collect();
                DimSelect { targets, windows }
            })
            .collect();
        QuantileSelect {
            min: min.to_vec(),
            max: max.to_vec(),
            dims,
        }
    }

    /// Whether another pass over the sketches is needed.
    pub fn pending(&self) -> bool {
        self.dims.iter().any(|d| !d.windows.is_empty())
    }

    /// Count one summary's sketch into the open windows.
    pub fn add(&mut self, sketch: &[Vec<(i64, u64)>]) {
        for (k, sk) in sketch.iter().enumerate().take(self.dims.len()) {
            self.add_dim(k, sk);
        }
    }

    /// Count one dimension's sketch (sorted by bin) into its open windows; the number of
    /// its pairs that fell in none of them, where it has any (in a dense selection, whose
    /// one window is the whole range of the merged summaries, a pair outside it
    /// contradicts their moments). A dimension without a window (its range not finite, or
    /// every quantile found) counts nothing and returns 0.
    pub fn add_dim(&mut self, k: usize, sk: &[(i64, u64)]) -> usize {
        let Some(d) = self.dims.get_mut(k) else {
            return 0;
        };
        if d.windows.is_empty() {
            return 0;
        }
        let mut counted = 0;
        for w in &mut d.windows {
            // Sketches are sorted by bin: skip to the window.
            let from = sk.partition_point(|&(b, _)| b < w.start);
            let to = from + sk[from..].partition_point(|&(b, _)| b < w.end);
            let within = &sk[from..to];
            counted += within.len();
            if w.width == 1 {
                // A window of single bins (the last pass, or dense): no division.
                for &(b, c) in within {
                    w.counts[(b - w.start) as usize] += c;
                }
            } else {
                for &(b, c) in within {
                    w.counts[((b - w.start) / w.width) as usize] += c;
                }
            }
        }
        sk.len().saturating_sub(counted)
    }

    /// Whether each dimension has at most one open window, of single bins, that every
    /// quantile of it is still looking in: what [`QuantileSelect::new_dense`] makes (and
    /// [`QuantileSelect::new`] for a range of at most [`SLOTS`] bins, the same window).
    /// [`QuantileSelect::add_dense`] checks the ranges themselves.
    pub fn is_dense(&self) -> bool {
        self.dims.iter().all(|d| match &d.windows[..] {
            [] => true,
            [w] => w.width == 1 && d.targets.iter().all(|t| t.window == Some(0)),
            _ => false,
        })
    }

    /// Add the counts of `part`, a dense selection of a subset of the summaries this
    /// dense one merges (an embodiment of a group): its bins lie inside this one's range,
    /// and are added at their offset. The counts are the same as if `part`'s sketches had
    /// been added here. Refused (nothing added) where either is not dense, or a range of
    /// `part` reaches outside this one's.
    pub fn add_dense(&mut self, part: &QuantileSelect) -> Result<(), String> {
        if !self.is_dense() || !part.is_dense() || self.dims.len() != part.dims.len() {
            return Err("dense counts added to or from a selection that is not dense".into());
        }
        let mut at = Vec::with_capacity(self.dims.len());
        for (k, (d, p)) in self.dims.iter().zip(&part.dims).enumerate() {
            // Where either has no window (a range not finite here, or nothing counted
            // there), nothing is added: the merged selection has no window either way.
            at.push(match (d.windows.first(), p.windows.first()) {
                (Some(w), Some(pw)) if pw.start >= w.start && pw.end <= w.end => {
                    Some((pw.start - w.start) as usize)
                }
                (Some(w), Some(pw)) => {
                    return Err(format!(
                        "dimension {k}: bins {}..{} outside the merged range {}..{}",
                        pw.start, pw.end, w.start, w.end
                    ));
                }
                _ => None,
            });
        }
        for ((d, p), at) in self.dims.iter_mut().zip(&part.dims).zip(at) {
            let (Some(at), Some(pw)) = (at, p.windows.first()) else {
                continue;
            };
            let w = &mut d.windows[0];
            for (c, pc) in w.counts[at..at + pw.counts.len()]
                .iter_mut()
                .zip(&pw.counts)
            {
                *c += pc;
            }
        }
        Ok(())
    }

    /// The same open windows with every count zero: a counter for part of the sketches
    /// (another thread's), added back with [`QuantileSelect::merge_counts`]. Counts are
    /// integers, so the sum is the same in any order.
    pub fn empty_like(&self) -> QuantileSelect {
        QuantileSelect {
            min: self.min.clone(),
            max: self.max.clone(),
            dims: self
                .dims
                .iter()
                .map(|d| DimSelect {
                    targets: d.targets.clone(),
                    windows: d
                        .windows
                        .iter()
                        .map(|w| Window {
                            counts: vec![0; w.counts.len()],
                            ..*w
                        })
                        .collect(),
                })
                .collect(),
        }
    }

    /// Add the counts of a selection made by [`QuantileSelect::empty_like`] of this one
    /// in the same pass.
    pub fn merge_counts(&mut self, other: &QuantileSelect) {
        for (d, o) in self.dims.iter_mut().zip(&other.dims) {
            for (w, ow) in d.windows.iter_mut().zip(&o.windows) {
                debug_assert_eq!((w.start, w.end), (ow.start, ow.end));
                for (c, oc) in w.counts.iter_mut().zip(&ow.counts) {
                    *c += oc;
                }
            }
        }
    }

    /// Narrow every target to the slot holding its rank; open the next windows.
    pub fn end_pass(&mut self) {
        for d in &mut self.dims {
            let mut next: Vec<Window> = Vec::new();
            for t in &mut d.targets {
                let Some(wi) = t.window.take() else { continue };
                let w = &d.windows[wi];
                let mut cum = t.below;
                let mut hit = None;
                for (i, &c) in w.counts.iter().enumerate() {
                    if cum + c >= t.rank {
                        hit = Some(i as i64);
                        break;
                    }
                    cum += c;
                }
                // Counts that do not reach the rank (sketches that disagree with the
                // count) leave the target unanswered rather than wrong.
                let Some(i) = hit else { continue };
                let start = w.start + i * w.width;
                let end = (start + w.width).min(w.end);
                t.below = cum;
                if end - start == 1 {
                    t.found = Some(start);
                    continue;
                }
                let at = match next.iter().position(|n| n.start == start && n.end == end) {
                    Some(j) => j,
                    None => {
                        next.push(Window::new(start, end));
                        next.len() - 1
                    }
                };
                t.window = Some(at);
            }
            d.windows = next;
        }
    }

    /// Quantile `j` (index into [`QUANTILES`]) of dimension `k`, once no pass is pending:
    /// the bin centre clamped into [min, max], as [`Summary::quantile`].
    pub fn quantile(&self, k: usize, j: usize) -> Option<f64> {
        let b = self.dims[k].targets[j].found?;
        Some(((b as f64 + 0.5) * BIN).clamp(self.min[k], self.max[k]))
    }
}

/// Equal-width histograms over [min, max] per dimension, counted from the sketches' bin
/// centres (clamped into the range): fixed memory, added summary by summary.
pub struct CoarseHistograms {
    min: Vec<f64>,
    max: Vec<f64>,
    pub counts: Vec<Vec<u64>>,
    /// Per dimension, per slot boundary i (1..bins): the smallest sketch bin whose
    /// centre falls in slot i or above, as far as any bin does. Empty where the range is
    /// not finite.
    edges: Vec<Vec<i64>>,
}

/// The histogram slot of sketch bin `b` over [lo, hi] in `bins` slots: its centre,
/// clamped into the range. Never decreases as `b` grows (every step is monotone).
fn coarse_slot(lo: f64, hi: f64, bins: usize, b: i64) -> usize {
    let w = (hi - lo).max(f64::MIN_POSITIVE);
    let v = ((b as f64 + 0.5) * BIN).clamp(lo, hi);
    ((((v - lo) / w) * bins as f64) as usize).min(bins.saturating_sub(1))
}

/// The smallest m in [a, z) with `reached(m)`, or z if none, for a predicate that
/// never turns false again once true.
fn first_reached(mut a: i128, mut z: i128, reached: impl Fn(i128) -> bool) -> i128 {
    while a < z {
        let m = a + (z - a) / 2;
        if reached(m) {
            z = m;
        } else {
            a = m + 1;
        }
    }
    a
}

impl CoarseHistograms {
    pub fn new(bins: usize, min: &[f64], max: &[f64]) -> CoarseHistograms {
        let edges = (0..DIM)
            .map(|k| {
                let (lo, hi) = (min[k], max[k]);
                if !(lo.is_finite() && hi.is_finite() && lo <= hi) {
                    return Vec::new();
                }
                // Bisection (in i128, so nothing overflows) near the range's own bins,
                // widened to every i64 bin where the edge lies outside them.
                let near = |x: f64| i128::from((x / BIN).floor() as i64);
                let (min_b, max_b) = (i128::from(i64::MIN), i128::from(i64::MAX));
                let (blo, bhi) = ((near(lo) - 2).max(min_b), (near(hi) + 2).min(max_b));
                (1..bins)
                    .map(|i| {
                        let reached = |m: i128| coarse_slot(lo, hi, bins, m as i64) >= i;
                        let (a, z) = if reached(blo) {
                            (min_b, blo)
                        } else if !reached(bhi) {
                            (bhi, max_b + 1)
                        } else {
                            (blo, bhi)
                        };
                        first_reached(a, z, reached)
                    })
                    // No bin reaches a slot past the last edge found (a constant range).
                    .map_while(|a| i64::try_from(a).ok())
                    .collect()
            })
            .collect();
        CoarseHistograms {
            min: min.to_vec(),
            max: max.to_vec(),
            counts: vec![vec![0; bins]; DIM],
            edges,
        }
    }

    /// Count one summary's sketch: its bins are sorted, so the slot only moves forward,
    /// past the precomputed edges (the same slot as [`coarse_slot`] computes per bin).
    pub fn add(&mut self, sketch: &[Vec<(i64, u64)>]) {
        for (k, sk) in sketch.iter().enumerate().take(DIM) {
            self.count_sorted(k, sk.iter().copied());
        }
    }

    /// Count (bin, count) pairs sorted by bin into dimension `k`'s slots; nothing where
    /// its range is not finite.
    fn count_sorted(&mut self, k: usize, pairs: impl Iterator<Item = (i64, u64)>) {
        let (lo, hi) = (self.min[k], self.max[k]);
        if !(lo.is_finite() && hi.is_finite() && lo <= hi) || self.counts[k].is_empty() {
            return;
        }
        let edges = &self.edges[k];
        let counts = &mut self.counts[k];
        let mut slot = 0usize;
        for (b, n) in pairs {
            while slot < edges.len() && b >= edges[slot] {
                slot += 1;
            }
            counts[slot] += n;
        }
    }

    /// Count a dense selection's counters (see [`QuantileSelect::is_dense`]) as if each
    /// bin were a sketch pair: the same counts as adding every sketch that selection
    /// counted, where it counted all their pairs. Refused (nothing counted) where `sel` is
    /// not dense.
    pub fn add_dense(&mut self, sel: &QuantileSelect) -> Result<(), String> {
        if !sel.is_dense() {
            return Err("histograms counted from a selection that is not dense".into());
        }
        for (k, d) in sel.dims.iter().enumerate().take(DIM) {
            let Some(w) = d.windows.first() else { continue };
            let bins = (w.start..).zip(w.counts.iter().copied());
            self.count_sorted(k, bins.filter(|&(_, n)| n > 0));
        }
        Ok(())
    }

    /// The same ranges with every count zero (see [`QuantileSelect::empty_like`]).
    pub fn empty_like(&self) -> CoarseHistograms {
        CoarseHistograms {
            min: self.min.clone(),
            max: self.max.clone(),
            counts: self.counts.iter().map(|c| vec![0; c.len()]).collect(),
            edges: self.edges.clone(),
        }
    }

    /// Add the counts of histograms made by [`CoarseHistograms::empty_like`] of these.
    pub fn merge_counts(&mut self, other: &CoarseHistograms) {
        for (c, o) in self.counts.iter_mut().zip(&other.counts) {
            for (a, b) in c.iter_mut().zip(o) {
                *a += b;
            }
        }
    }

    pub fn range(&self, k: usize) -> (f64, f64) {
        (self.min[k], self.max[k])
    }
}

/// What an episode's `episode-stats.bin` says it is, and how long (its JSON); its
/// moments and sketches follow ([`sketch`]).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpisodeStats {
    pub schema: String,
    pub episode: String,
    pub embodiment: String,
    pub labels: hp_core::Labels,
    pub frames: u64,
    pub duration_s: f64,
}

/// An episode's `episode-stats.bin` ([`sketch`]): `s` as its JSON, then the moments and
/// sketches of `state` and `action`; an error for labels too long for the format.
pub fn episode_file(
    s: &EpisodeStats,
    state: &Summary,
    action: &Summary,
) -> Result<Vec<u8>, String> {
    let json = serde_json::to_vec(s).map_err(|e| e.to_string())?;
    if json.len() > sketch::JSON_MAX {
        return Err(format!(
            "its labels make a JSON of {} bytes, over the {} an episode-stats.bin holds",
            json.len(),
            sketch::JSON_MAX
        ));
    }
    Ok(sketch::encode(&json, state, action))
}

/// An episode's statistics from its `episode-stats.bin`: what it is, and its moments
/// (the sketches are not decoded), checked to be of the same frames.
pub fn read_episode(
    dir: &std::path::Path,
) -> Result<(EpisodeStats, Summary, Summary), hp_core::StageError> {
    use hp_core::StageError;
    let p = dir.join(sketch::STATS_FILE);
    let bad = |what: String| StageError::bad_input(&p, None, what);
    let bytes = std::fs::read(&p).map_err(|e| bad(e.to_string()))?;
    let (state, action, json) = sketch::head(&bytes).map_err(|e| bad(e.to_string()))?;
    let s: EpisodeStats = serde_json::from_slice(json)
        .map_err(|e| bad(format!("its JSON at byte {}: {e}", sketch::MOMENTS_END + 4)))?;
    hp_core::schema::check_compatible(EPISODE_SCHEMA, &s.schema).map_err(bad)?;
    if state.count != s.frames {
        return Err(bad(format!(
            "sketches of {} frames, its JSON says {}",
            state.count, s.frames
        )));
    }
    Ok((s, state, action))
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
    fn all_finite_is_every_value_is_finite() {
        let special = [
            0.0,
            -0.0,
            f64::MIN_POSITIVE / 4.0,
            f64::MAX,
            f64::MIN,
            f64::NAN,
            -f64::NAN,
            f64::INFINITY,
            f64::NEG_INFINITY,
            1.5,
        ];
        for x in special {
            let row = [0.25, x, -3.0];
            assert_eq!(all_finite(&row), x.is_finite(), "{x:e}");
        }
        assert!(all_finite(&[]));
    }

    #[test]
    fn floor_i64_is_floor_as_i64_bit_for_bit() {
        let mut vals = vec![
            0.0,
            -0.0,
            0.5,
            -0.5,
            -1.0,
            1.0,
            -1e-300,
            f64::NAN,
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::MAX,
            f64::MIN,
            i64::MAX as f64,
            i64::MIN as f64,
            i64::MIN as f64 * 1.5,
            i64::MAX as f64 * 1.5,
            4503599627370495.5,
            -4503599627370495.5,
            9007199254740993.0,
        ];
        for r in rows(200, 9) {
            vals.extend(r.iter().map(|x| x / BIN));
            vals.extend(r.iter().map(|x| x * 1e17));
        }
        for v in vals {
            assert_eq!(floor_i64(v), v.floor() as i64, "{v:e}");
        }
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

    /// The streaming selection answers exactly what the merged sketch answers, over many
    /// summaries, with an outlier that stretches the range (three passes), and for a
    /// constant dimension.
    #[test]
    fn selection_equals_the_merged_sketch() {
        let mut parts: Vec<Summary> = (0..40)
            .map(|i| Summary::of(&rows(30 + i, i as u64)))
            .collect();
        let mut far = rows(3, 99);
        far[1][5] = 1_000.0;
        far[2][9] = -70.0;
        for r in &mut far {
            r[20] = 0.25;
        }
        parts.push(Summary::of(&far));
        let mut m = Merger::default();
        for p in &parts {
            m.add(p);
        }
        let merged = m.finish();
        let mut sel = QuantileSelect::new(merged.count, &merged.min, &merged.max);
        let mut passes = 0;
        while sel.pending() {
            for p in &parts {
                sel.add(&p.sketch);
            }
            sel.end_pass();
            passes += 1;
        }
        assert_eq!(
            passes, 3,
            "ranges past 6.5 units need a third pass, up to 1.6 km"
        );
        // Dense: one counter per bin, one pass, the same answers.
        let mut dense = QuantileSelect::new_dense(merged.count, &merged.min, &merged.max);
        let bins = QuantileSelect::dense_counters(&merged.min, &merged.max);
        let held: usize = dense
            .dims
            .iter()
            .flat_map(|d| &d.windows)
            .map(|w| w.counts.len())
            .sum();
        assert_eq!(held as u64, bins);
        for p in &parts {
            dense.add(&p.sketch);
        }
        dense.end_pass();
        assert!(
            !dense.pending(),
            "a dense selection is answered in one pass"
        );
        for k in 0..DIM {
            for (j, &(_, q)) in QUANTILES.iter().enumerate() {
                assert_eq!(sel.quantile(k, j), merged.quantile(k, q), "dim {k} q {q}");
                assert_eq!(
                    dense.quantile(k, j),
                    merged.quantile(k, q),
                    "dense: dim {k} q {q}"
                );
            }
        }
        let mut h = CoarseHistograms::new(40, &merged.min, &merged.max);
        for p in &parts {
            h.add(&p.sketch);
        }
        for k in 0..DIM {
            assert_eq!(h.counts[k].iter().sum::<u64>(), merged.count);
        }
    }

    /// The dense reduce's way (`stats`): each summary counted once, into the dense
    /// counters of its own part (an embodiment, over that part's range), and the whole's
    /// counters and histograms made from the parts' counters, give the same counts and
    /// answers as adding every sketch to the whole. A part reaching outside the whole's
    /// range is refused, and a dimension with no usable range counts nothing.
    #[test]
    fn dense_parts_add_up_to_the_whole() {
        let parts: Vec<Summary> = (0..12)
            .map(|i| Summary::of(&rows(20 + 3 * i, 40 + i as u64)))
            .collect();
        let merge = |ps: &[Summary]| {
            let mut m = Merger::default();
            for p in ps {
                m.add(p);
            }
            m.finish()
        };
        let (a, b) = parts.split_at(5);
        let (ma, mb, all) = (merge(a), merge(b), merge(&parts));
        let mut direct = QuantileSelect::new_dense(all.count, &all.min, &all.max);
        let mut direct_h = CoarseHistograms::new(30, &all.min, &all.max);
        for p in &parts {
            direct.add(&p.sketch);
            direct_h.add(&p.sketch);
        }
        let mut whole = QuantileSelect::new_dense(all.count, &all.min, &all.max);
        for (m, ps) in [(&ma, a), (&mb, b)] {
            let mut part = QuantileSelect::new_dense(m.count, &m.min, &m.max);
            for p in ps {
                for (k, sk) in p.sketch.iter().enumerate() {
                    assert_eq!(part.add_dim(k, sk), 0, "every pair in its part's range");
                }
            }
            whole.add_dense(&part).unwrap();
            // The part's range does not hold the whole's: refused, nothing added.
            let before = part.dims[0].windows[0].counts.clone();
            assert!(part.add_dense(&direct).is_err());
            assert_eq!(part.dims[0].windows[0].counts, before);
        }
        let mut h = CoarseHistograms::new(30, &all.min, &all.max);
        h.add_dense(&whole).unwrap();
        assert_eq!(h.counts, direct_h.counts);
        for (d, w) in direct.dims.iter().zip(&whole.dims) {
            let counts = |s: &DimSelect| {
                s.windows
                    .iter()
                    .map(|w| w.counts.clone())
                    .collect::<Vec<_>>()
            };
            assert_eq!(counts(d), counts(w));
        }
        direct.end_pass();
        whole.end_pass();
        assert!(!whole.pending());
        for k in 0..DIM {
            for (j, &(_, q)) in QUANTILES.iter().enumerate() {
                assert_eq!(whole.quantile(k, j), all.quantile(k, q), "dim {k} q {q}");
            }
        }
        // Not dense (a radix selection over a wide range): refused both ways.
        let mut wide_max = all.max.clone();
        wide_max[0] = 1_000.0;
        let mut radix = QuantileSelect::new(all.count, &all.min, &wide_max);
        assert!(!radix.is_dense());
        assert!(radix.add_dense(&whole).is_err());
        assert!(h.add_dense(&radix).is_err());
        // A pair outside the dense range is reported, not counted.
        let mut part = QuantileSelect::new_dense(ma.count, &ma.min, &ma.max);
        let outside = [(i64::MIN / 2, 1), (i64::MAX / 2, 2)];
        assert_eq!(part.add_dim(0, &outside), 2);
        // No usable range (not finite): nothing counted, nothing reported.
        let mut inf_min = all.min.clone();
        inf_min[3] = f64::NEG_INFINITY;
        let mut no_range = QuantileSelect::new_dense(all.count, &inf_min, &all.max);
        assert_eq!(no_range.add_dim(3, &parts[0].sketch[3]), 0);
        assert!(no_range.add_dense(&whole).is_ok());
    }

    /// Counting the sketches in two halves (as two threads do) and merging the counts
    /// narrows every pass exactly as counting them all in order.
    #[test]
    fn split_counts_merge_to_the_sequential_selection() {
        let parts: Vec<Summary> = (0..30)
            .map(|i| {
                let mut r = rows(20 + i, 7 + i as u64);
                if i == 4 {
                    r[0][3] = 40.0;
                }
                Summary::of(&r)
            })
            .collect();
        let mut m = Merger::default();
        for p in &parts {
            m.add(p);
        }
        let merged = m.finish();
        let mut seq = QuantileSelect::new(merged.count, &merged.min, &merged.max);
        let mut split = QuantileSelect::new(merged.count, &merged.min, &merged.max);
        let mut hs = CoarseHistograms::new(40, &merged.min, &merged.max);
        let mut hp = hs.empty_like();
        let mut first = true;
        while seq.pending() {
            assert!(split.pending());
            let (mut a, mut b) = (split.empty_like(), split.empty_like());
            let (mut ha, mut hb) = (hp.empty_like(), hp.empty_like());
            for (i, p) in parts.iter().enumerate() {
                seq.add(&p.sketch);
                if i % 3 == 0 {
                    a.add(&p.sketch)
                } else {
                    b.add(&p.sketch)
                }
                if first {
                    hs.add(&p.sketch);
                    if i % 2 == 0 {
                        ha.add(&p.sketch)
                    } else {
                        hb.add(&p.sketch)
                    }
                }
            }
            split.merge_counts(&b);
            split.merge_counts(&a);
            if first {
                hp.merge_counts(&ha);
                hp.merge_counts(&hb);
            }
            seq.end_pass();
            split.end_pass();
            first = false;
        }
        assert!(!split.pending());
        assert_eq!(hs.counts, hp.counts);
        for k in 0..DIM {
            for (j, &(_, q)) in QUANTILES.iter().enumerate() {
                assert_eq!(split.quantile(k, j), seq.quantile(k, j), "dim {k} q {j}");
                assert_eq!(split.quantile(k, j), merged.quantile(k, q));
            }
        }
    }

    /// The edge walk puts every bin in the slot the per-bin formula gives, over random
    /// sorted sketches, at the range's ends, beyond them and for absurd ranges.
    #[test]
    fn coarse_histograms_walk_equals_the_per_bin_slot() {
        let mut x = 0x9e3779b97f4a7c15u64;
        let mut next = || {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            x
        };
        let ranges = [
            (-0.3, 0.7),
            (0.0, 1e-4),
            (2.5, 2.5),
            (-1e300, 1e300),
            (-7.0, -6.99),
        ];
        for (lo, hi) in ranges {
            let h0 = CoarseHistograms::new(40, &[lo; DIM], &[hi; DIM]);
            let blo = ((lo / BIN).floor() as i64).saturating_sub(50);
            let bhi = ((hi / BIN).floor() as i64).saturating_add(50);
            let span = (bhi as i128 - blo as i128).clamp(1, 1 << 40) as u64;
            for _ in 0..20 {
                let mut h = h0.empty_like();
                let mut bins: Vec<i64> = (0..200)
                    .map(|_| (blo as i128 + (next() % span) as i128) as i64)
                    .chain([blo, bhi, i64::MIN, i64::MAX])
                    .collect();
                bins.sort_unstable();
                bins.dedup();
                let sk: Vec<(i64, u64)> = bins.iter().map(|&b| (b, 1 + next() % 3)).collect();
                h.add(&vec![sk.clone(); DIM]);
                let mut want = vec![0u64; 40];
                for &(b, n) in &sk {
                    want[coarse_slot(lo, hi, 40, b)] += n;
                }
                assert_eq!(h.counts[0], want, "range {lo}..{hi}");
            }
        }
    }

    /// A damaged merge whose min lies above its max answers nothing for that dimension,
    /// radix or dense, without dividing by zero.
    #[test]
    fn an_inverted_range_answers_nothing() {
        let s = Summary::of(&rows(20, 3));
        let (mut min, mut max) = (s.min.clone(), s.max.clone());
        (min[4], max[4]) = (0.5, 0.1);
        for mut sel in [
            QuantileSelect::new(s.count, &min, &max),
            QuantileSelect::new_dense(s.count, &min, &max),
        ] {
            while sel.pending() {
                sel.add(&s.sketch);
                sel.end_pass();
            }
            assert_eq!(sel.quantile(4, 2), None);
            assert_eq!(sel.quantile(5, 2), s.quantile(5, 0.5));
        }
        // The coarse histograms leave that dimension empty (f64::clamp would panic).
        let mut h = CoarseHistograms::new(40, &min, &max);
        h.add(&s.sketch);
        assert_eq!(h.counts[4].iter().sum::<u64>(), 0);
        assert_eq!(h.counts[5].iter().sum::<u64>(), s.count);
    }

    /// A damaged summary with absurd values must not make the selection overflow.
    #[test]
    fn selection_survives_absurd_ranges() {
        let mut r = rows(20, 5);
        r[0][0] = -1e300;
        r[1][0] = 1e300;
        let s = Summary::of(&r);
        let mut sel = QuantileSelect::new(s.count, &s.min, &s.max);
        while sel.pending() {
            sel.add(&s.sketch);
            sel.end_pass();
        }
        for k in 1..DIM {
            assert_eq!(sel.quantile(k, 2), s.quantile(k, 0.5), "dim {k}");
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

/// What a trainer needs of `stats.json`: per group (each embodiment, `human`, `robot`,
/// `all`) the mean and clipped std of state and action.
#[derive(Clone, Debug, PartialEq, Deserialize)]
pub struct NormTable {
    pub count: u64,
    pub mean: Vec<f64>,
    pub std_clipped: Vec<f64>,
}

#[derive(Clone, Debug, PartialEq, Deserialize)]
pub struct GroupNorm {
    pub state: NormTable,
    pub action: NormTable,
}

#[derive(Debug, thiserror::Error)]
pub enum StatsFileError {
    #[error("{path}: {source}")]
    Io {
        path: std::path::PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: {reason}")]
    Format {
        path: std::path::PathBuf,
        reason: String,
    },
}

/// Read a JSON file into `T` and check its `schema` field (via `schema_of`) against `schema`.
pub(crate) fn read_schema_json<T: serde::de::DeserializeOwned>(
    path: &std::path::Path,
    schema: &str,
    schema_of: impl Fn(&T) -> &str,
) -> Result<T, StatsFileError> {
    let fmt = |reason: String| StatsFileError::Format {
        path: path.to_path_buf(),
        reason,
    };
    let text = std::fs::read_to_string(path).map_err(|source| StatsFileError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let v: T = serde_json::from_str(&text).map_err(|e| fmt(e.to_string()))?;
    hp_core::schema::check_compatible(schema, schema_of(&v)).map_err(fmt)?;
    Ok(v)
}

/// Read the groups' normalization tables from a `stats.json` (`hp.stats/1`).
pub fn read_normalization(
    path: &std::path::Path,
) -> Result<BTreeMap<String, GroupNorm>, StatsFileError> {
    let fmt = |reason: String| StatsFileError::Format {
        path: path.to_path_buf(),
        reason,
    };
    #[derive(Deserialize)]
    struct File {
        schema: String,
        groups: BTreeMap<String, GroupNorm>,
    }
    let f: File = read_schema_json(path, SCHEMA, |f: &File| &f.schema)?;
    for (g, n) in &f.groups {
        for (what, t) in [("state", &n.state), ("action", &n.action)] {
            if t.mean.len() != DIM || t.std_clipped.len() != DIM {
                return Err(fmt(format!("group `{g}` {what}: not {DIM} dimensions")));
            }
            if let Some(k) = t
                .std_clipped
                .iter()
                .position(|s| !(s.is_finite() && *s > 0.0))
            {
                return Err(fmt(format!(
                    "group `{g}` {what}: std_clipped[{k}] = {} is not a positive number",
                    t.std_clipped[k]
                )));
            }
        }
    }
    Ok(f.groups)
}

#[cfg(test)]
mod read_episode_tests {
    use super::*;
    use hp_core::StageError;

    /// An episode's statistics file in a fresh folder: its JSON says `frames` frames, its
    /// moments and sketches are of `rows`.
    fn episode(name: &str, frames: u64, rows: &[[f64; DIM]]) -> std::path::PathBuf {
        let dir = std::env::temp_dir().join(format!("hp-stats-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let s = EpisodeStats {
            schema: EPISODE_SCHEMA.into(),
            episode: name.into(),
            embodiment: "human".into(),
            labels: Default::default(),
            frames,
            duration_s: 1.5,
        };
        let sum = Summary::of(rows);
        let bytes = episode_file(&s, &sum, &sum).unwrap();
        std::fs::write(dir.join(sketch::STATS_FILE), bytes).unwrap();
        dir
    }

    #[test]
    fn an_episode_is_its_json_and_the_moments_at_its_files_head() {
        let rows: Vec<[f64; DIM]> = (0..20)
            .map(|i| std::array::from_fn(|k| (i * k) as f64 * 1e-3 - 0.2))
            .collect();
        let want = Summary::of(&rows);
        let dir = episode("good", 20, &rows);
        let (s, state, action) = read_episode(&dir).unwrap();
        assert_eq!(
            (s.episode.as_str(), s.frames, s.duration_s),
            ("good", 20, 1.5)
        );
        for m in [&state, &action] {
            assert_eq!((m.count, &m.mean, &m.m2), (20, &want.mean, &want.m2));
            assert_eq!((&m.min, &m.max), (&want.min, &want.max));
        }
        // Frames that disagree, a file cut inside its moments, a JSON that is not one, an
        // older schema: each refused as bad input naming the file.
        let e = read_episode(&episode("frames", 21, &rows)).unwrap_err();
        assert!(matches!(e, StageError::BadInput { .. }), "{e}");
        assert!(e.to_string().contains("episode-stats.bin"), "{e}");
        assert!(
            e.to_string().contains("of 20 frames, its JSON says 21"),
            "{e}"
        );
        let p = |d: &std::path::Path| d.join(sketch::STATS_FILE);
        let cut = episode("cut", 20, &rows);
        let bytes = std::fs::read(p(&cut)).unwrap();
        std::fs::write(p(&cut), &bytes[..sketch::MOMENTS_END - 1]).unwrap();
        let e = read_episode(&cut).unwrap_err().to_string();
        assert!(
            e.contains("episode-stats.bin") && e.contains("truncated"),
            "{e}"
        );
        let garbled = episode("garbled", 20, &rows);
        let mut bytes = std::fs::read(p(&garbled)).unwrap();
        bytes[sketch::MOMENTS_END + 4] = b'[';
        std::fs::write(p(&garbled), &bytes).unwrap();
        let e = read_episode(&garbled).unwrap_err().to_string();
        assert!(e.contains("its JSON at byte 3479"), "{e}");
        let old = episode("old", 20, &rows);
        let bytes = std::fs::read(p(&old)).unwrap();
        let (state, action, json) = sketch::head(&bytes).unwrap();
        let json = String::from_utf8(json.to_vec()).unwrap();
        let json = json.replace(EPISODE_SCHEMA, "hp.episode-stats/2");
        std::fs::write(p(&old), sketch::encode(json.as_bytes(), &state, &action)).unwrap();
        // The sketches are not needed to read the head; a file without them is refused
        // later, by the quantile passes' decoder.
        let e = read_episode(&old).unwrap_err().to_string();
        assert!(e.contains("older major"), "{e}");
        for d in ["good", "frames", "cut", "garbled", "old"] {
            let _ = std::fs::remove_dir_all(
                std::env::temp_dir().join(format!("hp-stats-{}-{d}", std::process::id())),
            );
        }
    }
}
