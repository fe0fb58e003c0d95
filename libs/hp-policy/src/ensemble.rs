//! ACT's temporal ensembling (Zhao et al. 2023, §3.3; `imitate_episodes.py`): the policy is
//! queried every step, and the action for step t is the average of every live chunk's
//! prediction for t, oldest first, with weights `exp(−k·i)` (i = 0 the oldest: ACT's
//! k = 0.01 weighs old predictions slightly more), normalised to sum to one. The average
//! is taken on whatever space the chunks are in; ACT averages normalised actions, which is
//! the same as averaging the denormalised ones (the normalisation is affine).

/// The ensembled action for `step` from `chunks` = (the step each was predicted at, its
/// actions), oldest first; `None` where no chunk covers `step`.
pub fn temporal_ensemble<const D: usize>(
    chunks: &[(usize, Vec<[f64; D]>)],
    step: usize,
    k: f64,
) -> Option<[f64; D]> {
    let mut acc = [0.0; D];
    let mut total = 0.0;
    for (i, a) in chunks
        .iter()
        .filter_map(|(s, c)| step.checked_sub(*s).and_then(|j| c.get(j)))
        .enumerate()
    {
        let w = (-k * i as f64).exp();
        for (x, v) in acc.iter_mut().zip(a) {
            *x += w * v;
        }
        total += w;
    }
    (total > 0.0).then(|| acc.map(|x| x / total))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn weights_favour_the_oldest_live_prediction() {
        // Chunks of 3 predicted at steps 0, 1, 2 (values 10·start + offset); at step 2
        // all three cover it with 2, 11, 20.
        let c = |s: usize| (s, (0..3).map(|j| [(10 * s + j) as f64]).collect::<Vec<_>>());
        let chunks = vec![c(0), c(1), c(2)];
        let k = 0.5_f64;
        let w = [1.0, (-k).exp(), (-2.0 * k).exp()];
        let want = (2.0 * w[0] + 11.0 * w[1] + 20.0 * w[2]) / (w[0] + w[1] + w[2]);
        let got = temporal_ensemble(&chunks, 2, k).unwrap()[0];
        assert!((got - want).abs() < 1e-12, "{got} vs {want}");
        // k = 0: the plain mean; step 3 is covered by the two younger chunks only.
        assert_eq!(temporal_ensemble(&chunks, 2, 0.0).unwrap()[0], 11.0);
        assert_eq!(
            temporal_ensemble(&chunks, 3, 0.0).unwrap()[0],
            (12.0 + 21.0) / 2.0
        );
        assert_eq!(temporal_ensemble(&chunks, 5, 0.0), None);
        assert_eq!(temporal_ensemble::<1>(&[], 0, 0.01), None);
    }
}
