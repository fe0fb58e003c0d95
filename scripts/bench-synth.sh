#!/usr/bin/env bash
# synth throughput: episodes/s and MB/s for the demo world (rendered video + bags) and the
# benchmark mode (PH2D-sized numeric HDF5, no rendering).
#
#   bash scripts/bench-synth.sh [HUMAN ROBOT] [NUMERIC_EPISODES]     (default 24 8 5000)
set -euo pipefail
cd "$(dirname "$0")/.."
cargo build -q --bins --locked -p synth
H=${1:-24}; R=${2:-8}; N=${3:-5000}
B=target/bench-synth
rm -rf $B && mkdir -p $B
row() { # name episodes dir seconds
  local mb; mb=$(du -sm "$3" | cut -f1)
  python3 -c "print(f'| $1 | $2 | {$4:.1f} | {$2/$4:.2f} | $mb | {$mb/$4:.1f} |')"
}
t0=$(date +%s.%N); target/debug/synth generate --out $B/demo --human "$H" --robot "$R" 2>/dev/null; t1=$(date +%s.%N)
t2=$(date +%s.%N); target/debug/synth generate --out $B/numeric --ph2d-numeric --human "$N" --robot $((N / 20)) 2>/dev/null; t3=$(date +%s.%N)
echo "| mode | episodes | s | episodes/s | MB | MB/s |"
echo "|---|---|---|---|---|---|"
row demo $((H + R)) $B/demo "$(python3 -c "print($t1-$t0)")"
row numeric $((N + N / 20)) $B/numeric "$(python3 -c "print($t3-$t2)")"
