#!/usr/bin/env bash
# Closed-loop rollouts per minute on this machine and where the time goes (render, policy =
# encode (frozen DINOv2 features, or ACT's pixels resized) + predict (the transformer, and
# ACT's trainable ResNet-18 when the checkpoint has one), controller, simulator), release build, for the recorded
# actions (oracle) and a checkpoint, through both controllers and with ACT's temporal
# ensembling. There is no reference to run beside it: the authors' MuJoCo rollout has no
# success metric and no synthetic world (hat-reference.md §6); the controller's per-step
# cost beside pink itself is in scripts/bench-retarget.sh.
#
#   bash scripts/bench-rollout.sh [BUILD] [DATA] [N]
#       default: build-table1 data/table1 8  (a scripts/table1.sh run: its `act` checkpoint,
#       its robot test episodes, their raw logs' truth.json; `act` has ACT's ResNet-18,
#       `hat-robot`, when present, frozen DINOv2 features)
set -euo pipefail
cd "$(dirname "$0")/.."
BUILD=${1:-build-table1}; DATA=${2:-data/table1}; N=${3:-8}
WEIGHTS=${WEIGHTS:-data/dinov2-tiny/model.safetensors}
CKPT=$BUILD/out/act/checkpoint
[ -d "$CKPT" ] || { echo "no checkpoint at $CKPT: run scripts/table1.sh first" >&2; exit 1; }
cargo build --release -p evaluate --locked 2>&1 | tail -1
mapfile -t EPS < <(ls -d "$BUILD"/out/robot_test/episodes/* | head -n "$N")
args=(); for e in "${EPS[@]}"; do args+=(--episode "$e"); done
printf '| model | controller | ensemble k | rollouts | rollouts/min | steps | policy queries | render s | encode s | predict s | controller s | simulator s | peak MiB |\n|---|---|---|---|---|---|---|---|---|---|---|---|---|\n'
run() {  # label controller k model-args...
  local label=$1 ctl=$2 k=$3; shift 3
  target/release/evaluate rollout "$@" "${args[@]}" --truth "$DATA/robot_test" \
    --controller "$ctl" --temporal-ensemble "$k" --timings | tail -1 |
    python3 -c '
import json, sys
t = json.load(sys.stdin)["timings"]
row = [*sys.argv[1:4], t["rollouts"], "%.1f" % t["rollouts_per_min"], t["steps"], t["policy_queries"],
       "%.2f" % t["render_s"], "%.2f" % t["encode_s"], "%.2f" % t["predict_s"], "%.2f" % t["controller_s"], "%.3f" % t["simulator_s"],
       "%.0f" % t["peak_rss_mib"]]
print("| " + " | ".join(map(str, row)) + " |")' "$label" "$ctl" "$k"
}
run oracle exact 0 --baseline oracle
run oracle authors 0 --baseline oracle
run act exact 0 --checkpoint "$CKPT" --weights "$WEIGHTS"
run act authors 0 --checkpoint "$CKPT" --weights "$WEIGHTS"
run act authors 0.01 --checkpoint "$CKPT" --weights "$WEIGHTS"
[ ! -d "$BUILD/out/hat-robot/checkpoint" ] ||
  run hat-robot authors 0 --checkpoint "$BUILD/out/hat-robot/checkpoint" --weights "$WEIGHTS"
