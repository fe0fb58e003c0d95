#!/usr/bin/env bash
# Ingest benchmark: `ingest-human` on PH2D HDF5 and `ingest-robot` on ROS 2 MCAP bags,
# side by side in one run with the authors' approach (h5py + numpy + OpenCV; rosbags +
# numpy + pinocchio) on the same files, one core each. Prints frames/s and peak RSS.
#
#   bash scripts/bench-ingest.sh            # 20 PH2D episodes x 300 frames, 10 bags x 10 s
#
# Needs the venv of scripts/bench_ingest.py (its header lists the pip command).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-/tmp/venv-bench/bin/python}
B=target/bench-ingest
cargo build --release -q -p pipeline -p ingest-human -p ingest-robot
[ -d $B/data/ph2d ] || $PY scripts/bench_ingest.py gen $B/data
rm -rf $B/rust $B/ref-ph2d $B/ref-mcap
mkdir -p $B/rust

peak() { awk '/Maximum resident set size/ {print int($6/1024)}' "$1"; }
wall() { awk '/Elapsed \(wall clock\)/ {n=split($8,a,":"); s=0; for(i=1;i<=n;i++) s=s*60+a[i]; print s}' "$1"; }

cat > $B/rust/m.toml <<TOML
schema = "hp.manifest/1"
[pipeline]
root = "../../.."
build = "target/bench-ingest/rust/build"
[inputs.ph2d]
glob = "target/bench-ingest/data/ph2d/*/processed_episode_*.hdf5"
schema = "raw.human-capture/1"
[inputs.bags]
glob = "target/bench-ingest/data/mcap/ep_*"
schema = "raw.robot-log/1"
[stages.human]
uses = "ingest-human"
inputs = { captures = "inputs.ph2d" }
[stages.robot]
uses = "ingest-robot"
inputs = { logs = "inputs.bags" }
TOML

frames_ph2d=$(find $B/data/ph2d -name '*.hdf5' | wc -l)
echo "PH2D files: $frames_ph2d, bags: $(ls -d $B/data/mcap/ep_* | wc -l)"
export RAYON_NUM_THREADS=1
for stage in human robot; do
  /usr/bin/time -v target/release/pipeline -m $B/rust/m.toml run $stage --jobs 1 --stage-dir target/release \
    2> $B/rust/$stage.time >/dev/null || { cat $B/rust/$stage.time; exit 1; }
done
/usr/bin/time -v $PY scripts/bench_ingest.py ref-ph2d $B/data/ph2d $B/ref-ph2d > $B/ref-ph2d.json 2> $B/ref-ph2d.time
/usr/bin/time -v $PY scripts/bench_ingest.py ref-mcap $B/data/mcap $B/ref-mcap > $B/ref-mcap.json 2> $B/ref-mcap.time

fr_h=$(python3 -c "import json;print(json.load(open('$B/ref-ph2d.json'))['frames'])")
fr_r=$(python3 -c "import json;print(json.load(open('$B/ref-mcap.json'))['frames'])")
printf "\n| ingest | frames | Rust s | Rust frames/s | Rust peak MiB | ref s | ref frames/s | ref peak MiB | speed-up |\n|---|---|---|---|---|---|---|---|---|\n"
for pair in "human ph2d $fr_h" "robot mcap $fr_r"; do
  set -- $pair
  rw=$(wall $B/rust/$1.time); rp=$(peak $B/rust/$1.time)
  pw=$(python3 -c "import json;print(json.load(open('$B/ref-$2.json'))['seconds'])"); pp=$(peak $B/ref-$2.time)
  python3 -c "f=$3; print(f'| {\"$2\"} | {f} | {$rw:.2f} | {f/$rw:.0f} | $rp | {$pw:.2f} | {f/$pw:.0f} | $pp | {$pw/$rw:.2f}x |')"
done
echo "(Rust: whole pipeline run incl. hashing and commit, --jobs 1, RAYON_NUM_THREADS=1; ref: ingest loop time as the script reports it, interpreter start excluded; peak = max RSS of the largest process)"
