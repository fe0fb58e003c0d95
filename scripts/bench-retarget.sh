#!/usr/bin/env bash
# retarget's solvers beside the authors' tools on the same frames, in one run, one thread:
# arm IK to convergence (ours vs pink, 2 × 200 targets of tests/data/retarget/arm_targets.json,
# warm-started) and the Inspire hands (ours vs dex_retargeting with HAT's 7 vectors, the 98
# frames of tests/data/retarget/inspire_vectors.json): median frames/s of 5 passes, peak RSS.
#
#   bash scripts/bench-retarget.sh [VENV]      (default /tmp/venv-dex; see scripts/bench_retarget.py)
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${1:-/tmp/venv-dex}
cargo build --release -p retarget --locked 2>&1 | tail -1
ours=$(target/release/retarget bench --repeats 5)
ref=$("$VENV/bin/python" scripts/bench_retarget.py bench --repeats 5 --parts hands,arms_exact,arms_one_step)
python3 - "$ours" "$ref" <<'PY'
import json, sys
rows = [json.loads(l) for a in sys.argv[1:] for l in a.splitlines() if l.startswith("{")]
print("| what | impl | frames | frames/s | peak RSS MiB |\n|---|---|---|---|---|")
for r in sorted(rows, key=lambda r: (r["what"], r["impl"])):
    print(f"| {r['what']} | {r['impl']} | {r['frames']} | {r['frames_per_s']:.0f} | {r['peak_rss_mib']:.0f} |")
PY
