#!/usr/bin/env bash
# The paper's Table 1 on the synthetic world (manifests/table1.toml), as a benchmark, not a
# test: make the world, run the manifest with release binaries, print the table.
#
#   bash scripts/table1.sh [HUMAN] [ROBOT] [TEST_PER_AXIS] [STEPS]   (default 40 16 5 300)
#
# TABLE1_BIN=target/debug uses binaries built already (CI's tiny run: 2 2 1 3).
set -euo pipefail
cd "$(dirname "$0")/.."
H=${1:-40}; R=${2:-16}; T=${3:-5}; STEPS=${4:-300}
B=${TABLE1_BIN:-target/release}
[ -n "${TABLE1_BIN:-}" ] || cargo build --release --workspace --bins --locked
start=$(date +%s)
$B/synth generate --out data/table1 --human "$H" --robot "$R" --test "$T" --seed 1 --skip-existing
bash scripts/tiny-dinov2.sh data/dinov2-tiny
echo "table1: world ($H human, $R robot, $T test per axis) in $(( $(date +%s) - start )) s"
m=manifests/table1.toml
if [ "$STEPS" != 300 ]; then
  # Another step count: a copy beside the manifest (same root), the steps replaced.
  m=manifests/.table1.steps$STEPS.toml
  sed "s/steps = 300,/steps = $STEPS,/" manifests/table1.toml > "$m"
fi
$B/pipeline -m "$m" run --stage-dir $B
echo "table1: done in $(( $(date +%s) - start )) s"
sed -n '1,40p' build-table1/out/evaluate/report/report.md
