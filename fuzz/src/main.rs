//! One libFuzzer binary for every target of `hp-fuzz`: `HP_FUZZ_TARGET=<name>` picks it.
//!
//! The allocator refuses to let one allocation exceed [`MAX_ALLOC`]: a request above it
//! prints what was asked for and aborts, which libFuzzer reports as a crash and saves
//! the input (a size taken from a header without a check: a decompression bomb, a huge
//! record length, an absurd shape).
#![no_main]

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::OnceLock;

/// The largest single allocation any parser may make for one input: 256 MiB (the JPEG
/// decoder's own cap, 2^26 pixels of RGB, is 192 MiB).
const MAX_ALLOC: usize = 256 << 20;

struct Bounded;

fn check(size: usize) {
    if size > MAX_ALLOC {
        // No allocation here: a fixed message and a number.
        eprintln!("hp-fuzz: an allocation of {size} bytes exceeds the bound of {MAX_ALLOC}");
        std::process::abort();
    }
}

// SAFETY: every method forwards to the system allocator with the caller's own arguments;
// the size check only aborts before forwarding.
unsafe impl GlobalAlloc for Bounded {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        check(layout.size());
        // SAFETY: the caller's layout contract is passed on unchanged.
        unsafe { System.alloc(layout) }
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        check(layout.size());
        // SAFETY: as above.
        unsafe { System.alloc_zeroed(layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        check(new_size);
        // SAFETY: as above.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: as above.
        unsafe { System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static ALLOC: Bounded = Bounded;

fn target() -> hp_fuzz::Target {
    static T: OnceLock<hp_fuzz::Target> = OnceLock::new();
    *T.get_or_init(|| {
        let name = std::env::var("HP_FUZZ_TARGET").unwrap_or_default();
        hp_fuzz::Target::from_name(&name).unwrap_or_else(|| {
            let all: Vec<_> = hp_fuzz::Target::ALL.iter().map(|t| t.name()).collect();
            eprintln!("hp-fuzz: set HP_FUZZ_TARGET to one of {}", all.join(", "));
            std::process::exit(2)
        })
    })
}

libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    hp_fuzz::run(target(), data);
});
