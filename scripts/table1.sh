#!/usr/bin/env bash
# The paper's Table 1 on the synthetic world (manifests/table1.toml), as a benchmark, not a
# test: make the world, run the manifest with release binaries, print the table.
#
#   bash scripts/table1.sh [HUMAN] [ROBOT] [TEST_PER_AXIS] [STEPS]   (default 40 16 5 300)
#
# TABLE1_BIN=target/debug uses binaries built already (CI's tiny run: 2 2 1 3).
# TABLE1_NAME=x puts the world in data/x and the build in build-x (CI: table1-tiny).
# TABLE1_TARGETS picks the stages (default `evaluate`: Table 1 alone; `evaluate ablations`
# adds the Table 3 ablations, five more trainings).
# SYNTH_FLAGS: more `synth generate` flags (CI's tiny run: small cameras).
set -euo pipefail
cd "$(dirname "$0")/.."
H=${1:-40}; R=${2:-16}; T=${3:-5}; STEPS=${4:-300}
B=${TABLE1_BIN:-target/release}
NAME=${TABLE1_NAME:-table1}
[ -n "${TABLE1_BIN:-}" ] || cargo build --release --workspace --bins --locked
start=$(date +%s)
# shellcheck disable=SC2086
$B/synth generate --out "data/$NAME" --human "$H" --robot "$R" --test "$T" --seed 1 --skip-existing \
  ${SYNTH_FLAGS:-}
bash scripts/tiny-dinov2.sh data/dinov2-tiny
echo "table1: world ($H human, $R robot, $T test per axis) in $(( $(date +%s) - start )) s"
m=manifests/table1.toml
if [ "$STEPS" != 300 ] || [ "$NAME" != table1 ]; then
  # Another step count or world: a copy beside the manifest (same root), the steps, the
  # data folder and the build root replaced.
  m=manifests/.$NAME.steps$STEPS.toml
  sed -e "s/steps = 300,/steps = $STEPS,/" -e "s#data/table1/#data/$NAME/#g" \
    -e "s#build = \"build-table1\"#build = \"build-$NAME\"#" manifests/table1.toml > "$m"
fi
# shellcheck disable=SC2086
$B/pipeline -m "$m" run --stage-dir $B ${TABLE1_TARGETS:-evaluate}
echo "table1: done in $(( $(date +%s) - start )) s"
for t in ${TABLE1_TARGETS:-evaluate}; do
  sed -n '1,40p' "build-$NAME/out/$t/report/report.md"
done
