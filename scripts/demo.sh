#!/usr/bin/env bash
# The main job. Until the synthetic world (`synth`) and the real stages land, the only
# stages are the orchestrator's test stages, so this runs the orchestrator demo manifest
# (tests/data/demo) end to end: DAG, status, run, rerun (no work), an edit, status again.
set -euo pipefail
cd "$(dirname "$0")/.."
cargo build --workspace --bins --locked
P=target/debug/pipeline
work=$(mktemp -d)
cp -r tests/data/demo/. "$work/"
M="$work/manifest.toml"
$P -m "$M" dag
$P -m "$M" status
$P -m "$M" run
$P -m "$M" run                       # nothing to do
echo "9" >> "$work/raw/pour/ep_2.txt"  # a changed capture
$P -m "$M" status
$P -m "$M" run
cat "$work/build/out/summary/summary/summary.json"; echo
echo "demo build root: $work/build"
