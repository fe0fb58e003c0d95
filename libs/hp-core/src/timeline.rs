//! Nearest-sample search on time-sorted sequences, the one synchronisation rule every
//! ingest uses: the sample closest to `t`, the earlier one on a tie.

/// A clock value: nanoseconds (i64) or seconds (f64).
pub trait Time: Copy + PartialOrd {
    /// `|a − b|`, saturating (input clocks may hold any value: no overflow panic).
    fn distance(self, other: Self) -> Self;
    /// A total order on distances (f64: `total_cmp`, so NaN is never the nearest).
    fn less(self, other: Self) -> bool;
}

impl Time for i64 {
    fn distance(self, other: i64) -> i64 {
        self.abs_diff(other).min(i64::MAX as u64) as i64
    }

    fn less(self, other: i64) -> bool {
        self < other
    }
}

impl Time for f64 {
    fn distance(self, other: f64) -> f64 {
        (self - other).abs()
    }

    fn less(self, other: f64) -> bool {
        self.total_cmp(&other).is_lt()
    }
}

/// The index of the element of `xs` (sorted by `time`) nearest to `t`, with its
/// distance; the earlier element wins a tie. `None` for an empty slice.
pub fn nearest<T, K: Time>(xs: &[T], t: K, time: impl Fn(&T) -> K) -> Option<(usize, K)> {
    if xs.is_empty() {
        return None;
    }
    let i = xs.partition_point(|x| time(x) < t);
    let mut best: Option<(usize, K)> = None;
    for j in [i.saturating_sub(1), i.min(xs.len() - 1)] {
        let d = time(&xs[j]).distance(t);
        if best.is_none_or(|(_, bd)| d.less(bd)) {
            best = Some((j, d));
        }
    }
    best
}

/// The nearest index of sorted `ts` to `t` among those `ok` accepts (walking outwards
/// from `t`'s position until farther than the best found); the earlier wins a tie.
pub fn nearest_where(ts: &[i64], t: i64, ok: impl Fn(usize) -> bool) -> Option<(usize, i64)> {
    let j = ts.partition_point(|&x| x < t);
    let mut best: Option<(usize, i64)> = None;
    let (mut lo, mut hi) = (j, j);
    loop {
        let bd = best.map_or(i64::MAX, |(_, d)| d);
        let left = lo.checked_sub(1).filter(|&i| t.saturating_sub(ts[i]) <= bd);
        let right = (hi < ts.len())
            .then_some(hi)
            .filter(|&i| ts[i].saturating_sub(t) <= bd);
        if left.is_none() && right.is_none() {
            return best;
        }
        for i in [left, right].into_iter().flatten() {
            let d = ts[i].distance(t);
            if ok(i) && best.is_none_or(|(_, bd)| d < bd) {
                best = Some((i, d));
            }
        }
        if left.is_some() {
            lo -= 1;
        }
        if right.is_some() {
            hi += 1;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nearest_takes_the_closest_and_the_earlier_on_a_tie() {
        let ts = [0i64, 10, 20, 30];
        assert_eq!(nearest(&ts, 14, |&x| x), Some((1, 4)));
        assert_eq!(nearest(&ts, 15, |&x| x), Some((1, 5)), "tie: the earlier");
        assert_eq!(nearest(&ts, -5, |&x| x), Some((0, 5)));
        assert_eq!(nearest(&ts, 99, |&x| x), Some((3, 69)));
        assert_eq!(nearest::<i64, i64>(&[], 3, |&x| x), None);
        let s = [0.0f64, 0.5, 1.0];
        assert_eq!(nearest(&s, 0.7, |&x| x).map(|(i, _)| i), Some(1));
        let gap = [f64::NAN, 1.0];
        assert_eq!(
            nearest(&gap, 1.2, |&x| x).map(|(i, _)| i),
            Some(1),
            "NaN is never nearest"
        );
    }

    #[test]
    fn nearest_where_skips_rejected_samples() {
        let ts = [0i64, 10, 20, 30, 40];
        assert_eq!(nearest_where(&ts, 19, |_| true), Some((2, 1)));
        assert_eq!(nearest_where(&ts, 19, |i| i != 2), Some((1, 9)));
        assert_eq!(nearest_where(&ts, 25, |i| i != 2 && i != 3), Some((1, 15)));
        assert_eq!(nearest_where(&ts, 25, |_| false), None);
        assert_eq!(nearest_where(&ts, i64::MIN, |_| true), Some((0, i64::MAX)));
        assert_eq!(nearest(&[i64::MAX], i64::MIN, |&x| x), Some((0, i64::MAX)));
    }
}
