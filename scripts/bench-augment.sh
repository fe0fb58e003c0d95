#!/usr/bin/env bash
# Augmentation benchmark: the `augment` stage against the authors' approach (OpenCV
# decode + torchvision v2 ColorJitter + OpenCV encode, scripts/bench_augment.py) on the
# same images.parquet files, one core each, K = 2 variants, JPEG q90. Prints images/s
# per core and peak RSS.
#
#   bash scripts/bench-augment.sh [HUMAN_EPISODES]     (default 6 synth episodes)
#
# Needs the venv of scripts/bench_augment.py (its header lists the pip command).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-/tmp/venv-torch/bin/python}
B=target/bench-augment
N=${1:-6}
cargo build --release -q --locked -p pipeline -p ingest-human -p augment -p synth
[ -d $B/data/human ] || target/debug/synth generate --out $B/data --human "$N" --robot 0 2>/dev/null
mkdir -p $B/rust
cat > $B/rust/m.toml <<TOML
schema = "hp.manifest/1"
[pipeline]
root = "../../.."
build = "target/bench-augment/rust/build"
[inputs.human]
glob = "target/bench-augment/data/human/*/episode_*.hdf5"
schema = "raw.human-capture/1"
with = { meta = "{stem}_meta.json", video = "{stem}_stereo.mp4", video_timestamps = "{stem}_vid_timestamps.json" }
[stages.human]
uses = "ingest-human"
inputs = { captures = "inputs.human" }
[stages.augment]
uses = "augment"
inputs = { episodes = "human.episodes" }
params = { variants = 2, quality = 90, seed = $RANDOM$RANDOM }
TOML
peak() { awk '/Maximum resident set size/ {print int($6/1024)}' "$1"; }
wall() { awk '/Elapsed \(wall clock\)/ {n=split($8,a,":"); s=0; for(i=1;i<=n;i++) s=s*60+a[i]; print s}' "$1"; }
target/release/pipeline -m $B/rust/m.toml run human --stage-dir target/release >/dev/null 2>&1
# The seed changes every run, so augment always runs (the ingest above is cached).
/usr/bin/time -v target/release/pipeline -m $B/rust/m.toml run augment --jobs 1 --stage-dir target/release \
  2> $B/rust/augment.time >/dev/null || { cat $B/rust/augment.time; exit 1; }
mapfile -t files < <(find -L $B/rust/build/out/human/episodes -name images.parquet | sort)
/usr/bin/time -v $PY scripts/bench_augment.py --images "${files[@]}" --variants 2 --quality 90 --threads 1 \
  > $B/ref.json 2> $B/ref.time || { cat $B/ref.time; exit 1; }
out=$(find -L $B/rust/build/out/augment -name augment.json -exec cat {} + | python3 -c "
import json,sys
t=sys.stdin.read().replace('}\n{','}\n\x00{').split('\x00')
rows=sum(json.loads(x)['rows'] for x in t if x.strip()); print(rows*2)")
rw=$(wall $B/rust/augment.time); rp=$(peak $B/rust/augment.time)
python3 - "$out" "$rw" "$rp" $B/ref.json "$(peak $B/ref.time)" <<'PY'
import json, sys
out, rw, rp, ref, pp = int(sys.argv[1]), float(sys.argv[2]), sys.argv[3], json.load(open(sys.argv[4])), sys.argv[5]
print("| augment (K=2, q90, 1 core) | images out | s | images/s | peak MiB |")
print("|---|---|---|---|---|")
print(f"| Rust `augment` stage (whole pipeline run) | {out} | {rw:.2f} | {out/rw:.0f} | {rp} |")
print(f"| OpenCV + torchvision (loop time) | {ref['images_out']} | {ref['seconds']:.2f} | {ref['images_out']/ref['seconds']:.0f} | {pp} |")
print(f"speed-up {(out/rw)/(ref['images_out']/ref['seconds']):.2f}x")
PY
