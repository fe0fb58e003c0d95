#!/usr/bin/env bash
# The demo's data stages (ingest of every capture kind, slow, episode statistics, stats,
# retargeting) run twice on the same world: as local children and as jobs on the Slurm
# cluster of scripts/slurm-up.sh. Every output file and the lock file must be
# byte-identical, and the Slurm run must leave no work folder and no job behind.
#
#   bash scripts/slurm-demo-check.sh WORLD [BIN]   (WORLD as scripts/test.sh makes it:
#   target/synth-check with manifests/demo.toml; BIN default target/debug)
set -euo pipefail
cd "$(dirname "$0")/.."
W=$1; B=${2:-target/debug}
: "${SLURM_CONF:?run eval \"\$(bash scripts/slurm-up.sh)\" first}"
TARGETS="slow stats retarget robot_test"
for ex in local slurm; do
  # The same manifest with its own build root ([pipeline] gains a build line).
  sed "s|^root = \"..\"|root = \"..\"\nbuild = \"build-$ex\"|" "$W/manifests/demo.toml" > "$W/manifests/demo-$ex.toml"
  rm -rf "$W/build-$ex"
done
start=$SECONDS
# shellcheck disable=SC2086
$B/pipeline -m "$W/manifests/demo-local.toml" run --stage-dir "$B" $TARGETS
t_local=$((SECONDS - start)); start=$SECONDS
# shellcheck disable=SC2086
$B/pipeline -m "$W/manifests/demo-slurm.toml" run --stage-dir "$B" --executor slurm $TARGETS
t_slurm=$((SECONDS - start))
diff -r "$W/build-local/out" "$W/build-slurm/out"
cmp "$W/build-local/pipeline.lock" "$W/build-slurm/pipeline.lock"
[ -z "$(ls -A "$W/build-slurm/.hp/slurm" 2>/dev/null)" ] || { echo "slurm work folders left" >&2; exit 1; }
left=$(squeue -h -o '%i %j %T' | grep ' hp-' || true)
[ -z "$left" ] || { echo "jobs left in the queue: $left" >&2; exit 1; }
n=$(find -L "$W/build-slurm/out" -type f | wc -l)
tasks=$(python3 -c "import json,sys; r=json.load(open(sys.argv[1])); print(r['ran'])" "$W/build-slurm/reports/last-run.json")
echo "slurm-demo-check: $TARGETS: outputs ($n files) and lock identical; local ${t_local} s, slurm ${t_slurm} s for $tasks jobs"
