#!/usr/bin/env bash
# A DINOv2 weights folder (model.safetensors + config.json) from the tiny random model of
# the parity fixtures (tests/data/dinov2, written by scripts/dinov2_fixtures.py): what the
# demo's `train` encodes with when no real facebook/dinov2-small file is at hand.
#
#   bash scripts/tiny-dinov2.sh DIR
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:?usage: tiny-dinov2.sh DIR}
mkdir -p "$out"
# Atomically (a copy, then a rename), and only where it differs: a run already training
# from this folder never sees a half-written file.
cmp -s tests/data/dinov2/tiny.model.safetensors "$out/model.safetensors" || {
  cp tests/data/dinov2/tiny.model.safetensors "$out/.model.safetensors.$$"
  mv -f "$out/.model.safetensors.$$" "$out/model.safetensors"
}
python3 -c 'import json, sys; print(json.dumps(json.load(open(sys.argv[1]))["config"]))' \
  tests/data/dinov2/tiny.json > "$out/.config.json.$$"
if cmp -s "$out/.config.json.$$" "$out/config.json"; then rm -f "$out/.config.json.$$"; else mv -f "$out/.config.json.$$" "$out/config.json"; fi
