#!/usr/bin/env bash
# Benchmark (not a test): orchestrator overhead on a manifest of N episodes
# (default 10,000) through map -> map -> reduce, i.e. 2N+1 tasks, release build.
# Side by side in one run, on the same data:
#   full      : the first build (what a script that reprocesses everything pays each time)
#   noop      : a second, identical run (stat-cache hints)  <- the "< 1 s" target
#   noop-rehash: the same with --rehash (every raw file rehashed, no hints)
#   one-change: one episode edited (its 2 map tasks + the reduction rerun)
# Prints wall time and peak RSS of `pipeline` for each. Given two sizes or more
# (`bash scripts/bench-orchestrator.sh 10000 100000`) it then compares the first with the
# last against issue 20's goals: peak RSS within ±20 % (a flat orchestrator) and a no-op
# under 2 s at the largest size. KEEP=1 keeps each size's folder.
set -euo pipefail
cd "$(dirname "$0")/.."
SIZES=("${@:-10000}")
cargo build --release --locked -p pipeline -p tests --bins >&2
# PIPELINE=<binary> measures another build of the orchestrator (an older one, for A/B)
# with this tree's stage binaries.
P=${PIPELINE:-$PWD/target/release/pipeline}
summary=$(mktemp)
trap 'rm -f "$summary"' EXIT
for N in "${SIZES[@]}"; do
  work=$(mktemp -d)
  mkdir -p "$work/raw"
  python3 - "$work/raw" "$N" <<'PY'
import sys, os
d, n = sys.argv[1], int(sys.argv[2])
for i in range(n):
    with open(os.path.join(d, f"ep_{i:05d}.txt"), "w") as f:
        f.write(f"{i}\n{i+1}\n{i+2}\n")
PY
  cp tests/data/chain.toml "$work/m.toml"
  measure() { # label, args...
    local label=$1; shift
    /usr/bin/time -f "%e %M" -o "$work/time" "$P" -m "$work/m.toml" "$@" >/dev/null 2>"$work/err" || { cat "$work/err"; exit 1; }
    read -r wall rss < "$work/time"
    ran=$(python3 -c "import json;print(json.load(open('$work/build/reports/last-run.json'))['ran'])")
    printf "%-12s %8s s  %8.1f MiB peak RSS  %6s tasks ran\n" "$label" "$wall" "$(echo "$rss/1024" | bc -l)" "$ran"
    echo "$N $label $wall $rss" >> "$summary"
  }
  echo "episodes: $N, tasks: $((2*N+1)), jobs: $(nproc)"
  measure full run
  for i in 1 2 3; do measure noop run; done
  measure noop-rehash run --rehash
  echo 100 > "$work/raw/ep_00007.txt"
  measure one-change run
  measure status status
  du -sh "$work/build/pipeline.lock" "$work/build/.hp" | sed 's/^/size: /'
  if [ -n "${KEEP:-}" ]; then echo "kept: $work"; else rm -rf "$work"; fi
done
if [ ${#SIZES[@]} -gt 1 ]; then
  python3 - "$summary" "${SIZES[0]}" "${SIZES[-1]}" <<'PY'
import sys
rows = [l.split() for l in open(sys.argv[1])]
lo, hi = sys.argv[2], sys.argv[3]
def peak(n, label):  # MiB: the largest of the runs of this label at this size
    return max(int(r[3]) for r in rows if r[0] == n and r[1] == label) / 1024
for label in ["full", "noop", "one-change"]:
    a, b = peak(lo, label), peak(hi, label)
    g = (b / a - 1) * 100
    verdict = "flat" if abs(g) <= 20 else "NOT flat"
    print(f"{label:12s} peak RSS {a:7.1f} MiB at {lo}, {b:7.1f} MiB at {hi}: "
          f"{verdict} ({g:+.0f} %; goal within ±20 %)")
noop = max(float(r[2]) for r in rows if r[0] == hi and r[1] == "noop")
under = "under" if noop < 2 else "NOT under"
print(f"no-op at {hi}: {noop:.2f} s, the slowest of 3 ({under} the 2 s goal)")
PY
fi
