#!/usr/bin/env bash
# The training step, ours (candle, release) beside the PyTorch reference on the same shapes,
# the same batch construction and the same threads, in one run: median step time
# (forward + backward + AdamW, dropout on) and peak RSS.
#
#   bash scripts/bench-train.sh [TORCH_VENV] [PRESET:BATCH[:HxW] ...]
#       default: /tmp/venv-torch  small:64 hat:8 small:8:96x128
#       (a third field: ACT's trainable ResNet-18 on HxW pixels instead of DINOv2 features;
#        the PyTorch side then needs torchvision, see scripts/policy_reference.py)
# The PyTorch venv: python3 -m venv /tmp/venv-torch && /tmp/venv-torch/bin/pip install
# torch==2.15.0 safetensors==0.8.0 numpy==2.4.6 (see scripts/policy_reference.py).
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${1:-/tmp/venv-torch}; shift || true
CASES=("$@"); [ ${#CASES[@]} -gt 0 ] || CASES=(small:64 hat:8 small:8:96x128)
THREADS=${THREADS:-2}
cargo build --release -p train --locked 2>&1 | tail -1
printf '| preset | backbone | batch | threads | ours step s | ours peak MiB | torch step s | torch peak MiB | ours / torch |\n|---|---|---|---|---|---|---|---|---|\n'
for c in "${CASES[@]}"; do
  IFS=: read -r p b img <<<"$c"
  extra=(); [ -z "${img:-}" ] || extra=(--resnet18 "$img")
  ours=$(RAYON_NUM_THREADS=$THREADS target/release/train bench --preset "$p" --batch "$b" --steps 5 "${extra[@]}")
  ref=$("$VENV/bin/python" scripts/policy_reference.py bench --preset "$p" --batch "$b" --threads "$THREADS" --steps 5 "${extra[@]}")
  python3 - "$ours" "$ref" <<'PY'
import json, sys
o, r = json.loads(sys.argv[1]), json.loads(sys.argv[2])
bb = o["backbone"] + (f" {o['image_size'][0]}x{o['image_size'][1]}" if o["backbone"] == "resnet18" else "")
print(f"| {o['preset']} | {bb} | {o['batch']} | {r['threads']} | {o['step_s_median']:.3f} | {o['peak_rss_mib']:.0f} | "
      f"{r['step_s_median']:.3f} | {r['peak_rss_mib']:.0f} | {o['step_s_median'] / r['step_s_median']:.2f} |")
PY
done
