#!/usr/bin/env bash
# Benchmark (not a test): DINOv2 ViT-S/14 at 224x308, batch 8, CPU — candle (this repo) and
# PyTorch (transformers) side by side in one run on the same model weights, with peak RSS.
# Needs the ViT-S fixtures (scripts/dinov2_fixtures.py --case vits -> target/dinov2-vits/)
# and the fixture venv (see the header of scripts/dinov2_fixtures.py).
set -euo pipefail
cd "$(dirname "$0")/.."
W=${1:-target/dinov2-vits/vits.model.safetensors}
PY=${PY:-/tmp/venv-torch/bin/python}
cargo build --release --locked -p encode >&2
# candle sizes its CPU thread pool from RAYON_NUM_THREADS; its own guess can be lower than
# the cores available (measured here: 2.0 images/s at 1 thread, 3.0 at 2).
export RAYON_NUM_THREADS=${RAYON_NUM_THREADS:-$(nproc)}
echo "# candle (release, RAYON_NUM_THREADS=$RAYON_NUM_THREADS)"
/usr/bin/time -f "peak_rss_kib %M" target/release/encode bench --weights "$W" --batch 8 --runs 5
echo "# PyTorch $( $PY -c 'import torch; print(torch.__version__)' ), torch.set_num_threads($(nproc))"
HF_HUB_OFFLINE=1 /usr/bin/time -f "peak_rss_kib %M" "$PY" scripts/dinov2_fixtures.py --bench
