//! `map`: a slice mapped on every core, the results in the slice's order.
//!
//! For the orchestrator's own system-call-bound passes over every episode (one `stat`
//! per raw file, one listing per object shard): at 100k episodes each was ~0.1–0.2 s on
//! one core. Scoped threads over contiguous chunks; no pool is kept.

/// `items.iter().map(f).collect()`, on up to `available_parallelism` threads, each
/// given at least `min_chunk` items (below that a thread costs more than it saves).
pub fn map<T: Sync, R: Send>(items: &[T], min_chunk: usize, f: impl Fn(&T) -> R + Sync) -> Vec<R> {
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
    let chunk = items.len().div_ceil(threads).max(min_chunk.max(1));
    if items.len() <= chunk {
        return items.iter().map(f).collect();
    }
    let f = &f;
    std::thread::scope(|s| {
        let parts: Vec<_> = items
            .chunks(chunk)
            .map(|c| s.spawn(move || c.iter().map(f).collect::<Vec<R>>()))
            .collect();
        parts
            .into_iter()
            .flat_map(|h| match h.join() {
                Ok(v) => v,
                Err(panic) => std::panic::resume_unwind(panic),
            })
            .collect()
    })
}

#[cfg(test)]
mod tests {
    #[test]
    fn the_results_keep_the_order_of_the_items() {
        for n in [0, 1, 511, 512, 513, 5000] {
            for min_chunk in [0, 1, 512] {
                let items: Vec<u64> = (0..n).collect();
                let got = super::map(&items, min_chunk, |x| x * 3 + 1);
                let want: Vec<u64> = items.iter().map(|x| x * 3 + 1).collect();
                assert_eq!(got, want, "n = {n}, min_chunk = {min_chunk}");
            }
        }
    }
}
