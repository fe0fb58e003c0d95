#!/usr/bin/env bash
# The paper's cross-embodiment experiment on the synthetic world
# (manifests/cross_embodiment.toml), as a benchmark, not a test: make the table1 world
# (humans + H1_2) and Humanoid B's (H1, manifests/humanoid_b.synth.toml), run the
# manifest with release binaries, print the table of success against B's demonstrations.
#
#   bash scripts/cross_embodiment.sh [HUMAN] [ROBOT_A] [ROBOT_B] [TEST_PER_AXIS] [STEPS]
#                                    (default 40 16 44 5 300)
#
# XEMB_BIN=target/debug uses binaries built already (CI's tiny run).
# XEMB_NAME=x puts the worlds in data/x-a, data/x-b and the build in build-x.
# SYNTH_FLAGS: more `synth generate` flags for both worlds (CI's tiny run: small cameras).
set -euo pipefail
cd "$(dirname "$0")/.."
H=${1:-40}; RA=${2:-16}; RB=${3:-44}; T=${4:-5}; STEPS=${5:-300}
B=${XEMB_BIN:-target/release}
NAME=${XEMB_NAME:-xemb}
[ -n "${XEMB_BIN:-}" ] || cargo build --release --workspace --bins --locked
start=$(date +%s)
# World A: the table1 world's humans and H1_2 (same seed; its own folder, so a table1 run
# is never disturbed).
# shellcheck disable=SC2086
$B/synth generate --out "data/$NAME-a" --human "$H" --robot "$RA" --test 0 --seed 1 --skip-existing \
  ${SYNTH_FLAGS:-}
# Humanoid B: 44 episodes by default, so ~40 stay for training after validation.
# shellcheck disable=SC2086
$B/synth generate --out "data/$NAME-b" --config manifests/humanoid_b.synth.toml \
  --robot "$RB" --test "$T" --skip-existing ${SYNTH_FLAGS:-}
bash scripts/tiny-dinov2.sh data/dinov2-tiny
echo "xemb: worlds ($H human, $RA H1_2, $RB H1, $T test per axis) in $(( $(date +%s) - start )) s"
m=manifests/cross_embodiment.toml
if [ "$STEPS" != 300 ] || [ "$NAME" != xemb ]; then
  # Another step count or world: a copy beside the manifest (same root).
  m=manifests/.$NAME.steps$STEPS.toml
  sed -e "s/steps = 300,/steps = $STEPS,/" -e "s#data/xemb-a/#data/$NAME-a/#g" \
    -e "s#data/xemb-b/#data/$NAME-b/#g" -e "s#build = \"build-xemb\"#build = \"build-$NAME\"#" \
    manifests/cross_embodiment.toml > "$m"
fi
$B/pipeline -m "$m" run --stage-dir $B
echo "xemb: done in $(( $(date +%s) - start )) s"
sed -n '/^## Success against/,/^## Goal error/p' "build-$NAME/out/evaluate/report/report.md"
