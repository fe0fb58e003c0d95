//! The fuzz targets (libs/hp-fuzz) in the ordinary test build: every finding the fuzzer
//! ever made (tests/data/fuzz/<target>/, one file each, named by what it found) and every
//! seed it starts from must go through its parser without a panic. `scripts/fuzz.sh` runs
//! the coverage-guided fuzzer itself (libFuzzer, 10⁶ executions per target).

use std::path::{Path, PathBuf};

use hp_fuzz::Target;

use crate::support::repo_root;

/// The fuzzer's allocation bound (fuzz/src/main.rs): no single allocation above 256 MiB
/// for one input.
const MAX_ALLOC: usize = 256 << 20;

/// The largest single allocation each thread made since its last `reset`: a length taken
/// from a header and reserved before reading shows here even where the machine would
/// grant it (Linux overcommits, so the reservation alone does not fail).
#[allow(unsafe_code)]
mod largest {
    use std::alloc::{GlobalAlloc, Layout, System};
    use std::cell::Cell;

    thread_local! {
        static LARGEST: Cell<usize> = const { Cell::new(0) };
    }

    fn note(size: usize) {
        // `try_with`: allocations during thread teardown are not counted.
        let _ = LARGEST.try_with(|m| m.set(m.get().max(size)));
    }

    pub fn reset() {
        LARGEST.with(|m| m.set(0));
    }

    pub fn get() -> usize {
        LARGEST.with(Cell::get)
    }

    pub struct Tracking;

    // SAFETY: each method forwards its own arguments to the system allocator unchanged;
    // the bookkeeping touches a const-initialised thread-local `Cell` only.
    unsafe impl GlobalAlloc for Tracking {
        unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
            note(layout.size());
            // SAFETY: the caller's layout contract, passed on.
            unsafe { System.alloc(layout) }
        }
        unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
            note(layout.size());
            // SAFETY: as above.
            unsafe { System.alloc_zeroed(layout) }
        }
        unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
            note(new_size);
            // SAFETY: as above.
            unsafe { System.realloc(ptr, layout, new_size) }
        }
        unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
            // SAFETY: as above.
            unsafe { System.dealloc(ptr, layout) }
        }
    }
}

#[global_allocator]
static ALLOCATOR: largest::Tracking = largest::Tracking;

/// Run one input on a thread of its own and check the allocation bound and the time,
/// naming the input: a finding that was an endless loop fails after 20 s instead of
/// hanging the test run (the spinning thread ends with the process).
fn run_bounded(t: Target, what: &str, bytes: &[u8]) {
    let (tx, rx) = std::sync::mpsc::channel();
    let input = bytes.to_vec();
    std::thread::spawn(move || {
        largest::reset();
        hp_fuzz::run(t, &input);
        let _ = tx.send(largest::get());
    });
    let n = match rx.recv_timeout(std::time::Duration::from_secs(20)) {
        Ok(n) => n,
        Err(std::sync::mpsc::RecvTimeoutError::Timeout) => {
            panic!("fuzz target {}: {what} still runs after 20 s", t.name())
        }
        Err(std::sync::mpsc::RecvTimeoutError::Disconnected) => {
            panic!("fuzz target {}: {what} panicked", t.name())
        }
    };
    assert!(
        n <= MAX_ALLOC,
        "fuzz target {}: {what} made an allocation of {n} bytes (bound {MAX_ALLOC})",
        t.name()
    );
}

fn files(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    let Ok(rd) = std::fs::read_dir(dir) else {
        return out;
    };
    for e in rd.flatten() {
        let p = e.path();
        if p.is_dir() {
            out.extend(files(&p));
        } else {
            out.push(p);
        }
    }
    out.sort();
    out
}

/// The real files scripts/fuzz.sh seeds a target with (those in tests/data; oracle-data's
/// are copies of them), by the same names.
fn real_seeds(t: Target) -> Vec<PathBuf> {
    let root = repo_root();
    let ends: &[&str] = match t {
        Target::Mcap => &[".mcap"],
        Target::Bag1 => &[".bag"],
        Target::Bag2Metadata => &["metadata.yaml"],
        Target::Db3 => &[".db3"],
        Target::Urdf => &[".urdf"],
        Target::Manifest => &[".toml"],
        Target::EpisodeMeta => &["episode.json"],
        _ => &[],
    };
    let mut all = files(&root.join("tests/data"));
    if t == Target::Manifest {
        all.extend(files(&root.join("manifests")));
    }
    all.into_iter()
        .filter(|p| {
            let s = p.to_string_lossy();
            !s.contains("/fuzz/") && ends.iter().any(|e| s.ends_with(e))
        })
        .filter(|p| std::fs::metadata(p).is_ok_and(|m| m.len() < 2_500_000))
        .collect()
}

#[test]
fn every_fuzz_finding_and_seed_parses_without_a_panic() {
    let root = repo_root();
    let mut counts = Vec::new();
    for t in Target::ALL {
        let mut n = 0;
        for (name, bytes) in hp_fuzz::builtin_seeds(t) {
            run_bounded(t, &name, &bytes);
            n += 1;
        }
        for p in real_seeds(t) {
            let bytes = std::fs::read(&p).unwrap();
            run_bounded(t, &p.display().to_string(), &bytes);
            n += 1;
        }
        let findings = files(&root.join("tests/data/fuzz").join(t.name()));
        for p in &findings {
            let bytes = std::fs::read(p).unwrap();
            eprintln!("fuzz regression: {} {}", t.name(), p.display());
            run_bounded(t, &p.display().to_string(), &bytes);
        }
        counts.push((t.name(), n, findings.len()));
    }
    eprintln!("fuzz seeds and findings per target: {counts:?}");
    // Every target has something to start from (a target with no seed would be fuzzed
    // from empty input only).
    for (name, seeds, _) in &counts {
        assert!(*seeds > 0, "fuzz target {name} has no seed");
    }
}
