#!/usr/bin/env bash
# Coverage-guided fuzzing of every parser of untrusted bytes (libs/hp-fuzz), with
# libFuzzer on stable Rust: the fuzz/ workspace is built with sancov instrumentation
# (no sanitizer; overflow checks on, as in the debug builds CI and the demo run) and run
# once per target, seeded with the real files of ../shared/oracle-data, the test data and
# the built-in seeds. A report of executions, coverage and findings goes to
# target/fuzz/report.md; findings (crash-*, timeout-*, oom-*) are kept under
# target/fuzz/<target>/artifacts and make the script exit 1.
#
#   bash scripts/fuzz.sh [RUNS] [TARGET...]      (default: 1000000 runs, every target)
#
# Findings: 0 panics (a panic aborts: libFuzzer's crash), 0 hangs over 1 s (-timeout=1),
# no single allocation above 256 MiB (fuzz/src/main.rs's allocator aborts), RSS under
# 2 GiB (-rss_limit_mb). Each finding becomes a file in tests/data/fuzz/<target>/, which
# `cargo test -p tests -- fuzz` replays.
set -euo pipefail
cd "$(dirname "$0")/.."
RUNS=${1:-1000000}
shift || true
all="mcap bag1 bag2-metadata db3 msgdef cdr ros1-wire urdf manifest job episode-meta jpeg hdf5-shape episode-sketch"
targets=${*:-$all}
oracle=../shared/oracle-data
host=$(rustc -vV | sed -n 's/^host: //p')
out=target/fuzz

# --target for the host: RUSTFLAGS then reach only the fuzzed code, not build scripts or
# proc macros (which cannot link the sancov callbacks).
export RUSTFLAGS="-Cpasses=sancov-module -Cllvm-args=-sanitizer-coverage-level=4 \
-Cllvm-args=-sanitizer-coverage-inline-8bit-counters -Cllvm-args=-sanitizer-coverage-pc-table \
-Cllvm-args=-sanitizer-coverage-trace-compares --cfg fuzzing"
cargo build --manifest-path fuzz/Cargo.toml --release --locked --target "$host" \
  --target-dir "$out/build"
bin=$out/build/$host/release/hp-fuzz
# The built-in seeds (definitions, messages of each wire format, JPEGs, jobs) come from
# the uninstrumented workspace build.
unset RUSTFLAGS
cargo build -q -p hp-fuzz --bin hp-fuzz-seeds --locked
rm -rf "$out/seeds"
target/debug/hp-fuzz-seeds "$out/seeds"

# Real files per target, up to SEED_KB (default 128) each: every execution writes and
# parses one, and libFuzzer's -max_len follows the largest seed (the 0.2–2 MB bags and
# databases ran at 100–250 executions/s, the small ones at thousands).
SEED_KB=${SEED_KB:-128}
seeds() {
  local t=$1
  case $t in
    mcap) find "$oracle" tests/data -name '*.mcap' -size -${SEED_KB}k ;;
    bag1) find "$oracle" tests/data -name '*.bag' -size -${SEED_KB}k ;;
    bag2-metadata) find "$oracle" tests/data -name metadata.yaml ;;
    db3) find "$oracle" tests/data -name '*.db3' -size -${SEED_KB}k ;;
    urdf) find ../shared/assets/robots -name '*.urdf' -size -${SEED_KB}k ;;
    manifest) find manifests tests/data -name '*.toml' ;;
    *) ;;
  esac
  [ -d "$out/seeds/$t" ] && find "$out/seeds/$t" -type f
  # Earlier findings seed the next run too.
  [ -d "tests/data/fuzz/$t" ] && find "tests/data/fuzz/$t" -type f
  return 0
}

report=${FUZZ_REPORT:-$out/report.md}
{
  echo "# Fuzz report"
  echo
  echo "libFuzzer (libfuzzer-sys), sancov inline 8-bit counters + trace-compares, stable $(rustc -V | cut -d' ' -f2); $RUNS runs per target, -seed=1, -timeout=1, -rss_limit_mb=2048, allocations ≤ 256 MiB."
  echo
  echo "| target | seeds | executions | time s | exec/s | cov (edges) | features | corpus | findings |"
  echo "|---|---|---|---|---|---|---|---|---|"
} > "$report"
found=0
for t in $targets; do
  d=$out/$t
  rm -rf "$d"
  mkdir -p "$d/corpus" "$d/artifacts"
  # Content-addressed copies: duplicates (oracle-data and tests/data share files) merge.
  n=0
  while IFS= read -r f; do
    [ -n "$f" ] || continue
    cp "$f" "$d/corpus/$(sha1sum "$f" | cut -c1-16)"
  done < <(seeds "$t")
  n=$(find "$d/corpus" -type f | wc -l)
  max=$(find "$d/corpus" -type f -printf '%s\n' | sort -n | tail -1)
  max=$(( ${max:-0} > 4096 ? max : 4096 ))
  # MAX_LEN caps it (longer seeds are cut there, as libFuzzer does).
  [ -n "${MAX_LEN:-}" ] && [ "$max" -gt "$MAX_LEN" ] && max=$MAX_LEN
  start=$(date +%s.%N)
  set +e
  HP_FUZZ_TARGET=$t HP_FUZZ_SCRATCH=/dev/shm "$bin" "$d/corpus" -runs="$RUNS" -seed=1 \
    -timeout=1 -rss_limit_mb=2048 -max_len="$max" -print_final_stats=1 \
    -artifact_prefix="$d/artifacts/" > "$d/log.txt" 2>&1
  rc=$?
  set -e
  secs=$(awk -v a="$start" -v b="$(date +%s.%N)" 'BEGIN { printf "%.1f", b - a }')
  execs=$(sed -n 's/^stat::number_of_executed_units: *//p' "$d/log.txt" | tail -1)
  cov=$(grep -oE 'cov: [0-9]+' "$d/log.txt" | tail -1 | cut -d' ' -f2)
  ft=$(grep -oE 'ft: [0-9]+' "$d/log.txt" | tail -1 | cut -d' ' -f2)
  corp=$(find "$d/corpus" -type f | wc -l)
  finds=$(find "$d/artifacts" -type f | wc -l)
  rate=$(awk -v n="${execs:-0}" -v s="$secs" 'BEGIN { printf "%d", n / (s > 0 ? s : 1) }')
  echo "| $t | $n | ${execs:-?} | ${secs%.*} | $rate | ${cov:-?} | ${ft:-?} | $corp | $finds$([ $rc -ne 0 ] && echo " (exit $rc)") |" >> "$report"
  echo "fuzz: $t: ${execs:-?} runs in ${secs%.*} s, cov ${cov:-?}, $finds findings (exit $rc)" >&2
  if [ "$finds" -gt 0 ] || [ $rc -ne 0 ]; then
    found=1
    grep -m3 -E 'panicked|ERROR|exceeds the bound|deadly signal|timeout' "$d/log.txt" >&2 || true
  fi
done
cat "$report"
exit $found
