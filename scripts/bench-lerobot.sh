#!/usr/bin/env bash
# LeRobot export benchmark: the `export-lerobot` stage against lerobot's own writer
# (scripts/bench_lerobot.py: PIL decode + add_frame + save_episode, PyAV encoding) on the
# same robot episodes (synth, stereo 640x480), both h264 at lerobot's crf 30 with a keyframe
# every 2 frames. Prints frames/s and peak RSS side by side (/usr/bin/time: the largest
# process of each tree — pipeline, the stage or one of its ffmpeg children).
#
#   bash scripts/bench-lerobot.sh [ROBOT_EPISODES]    (default 6)
#
# Needs target/lerobot-venv (pip install lerobot==0.4.4) and built binaries
# (BIN=target/debug by default: the stage's work is in ffmpeg and the JPEG decoder, both
# optimised in the dev profile).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-target/lerobot-venv/bin/python}
BIN=${BIN:-target/debug}
B=target/bench-lerobot
N=${1:-6}
[ -d $B/data/robot ] || $BIN/synth generate --out $B/data --human 0 --robot "$N" --seed 2 2>/dev/null
mkdir -p $B/rust
cat > $B/rust/m.toml <<TOML
schema = "hp.manifest/1"
[pipeline]
root = "../../.."
build = "target/bench-lerobot/rust/build"
[inputs.robot]
glob = "target/bench-lerobot/data/robot/*"
schema = "raw.robot-log/1"
[stages.robot]
uses = "ingest-robot"
inputs = { logs = "inputs.robot" }
params = { robot = "h1_2_inspire", image_topics = ["/cam/left/compressed", "/cam/right/compressed"] }
[stages.lerobot]
uses = "export-lerobot"
inputs = { episodes = "robot.episodes" }
params = { robot_type = "bench-$RANDOM$RANDOM", crf = 30 }
TOML
peak() { awk '/Maximum resident set size/ {print int($6/1024)}' "$1"; }
wall() { awk '/Elapsed \(wall clock\)/ {n=split($8,a,":"); s=0; for(i=1;i<=n;i++) s=s*60+a[i]; print s}' "$1"; }
$BIN/pipeline -m $B/rust/m.toml run robot --stage-dir $BIN >/dev/null 2>&1
# robot_type changes every run, so the export always runs (the ingest above is cached).
/usr/bin/time -v $BIN/pipeline -m $B/rust/m.toml run lerobot --jobs 1 --stage-dir $BIN \
  2> $B/rust/export.time >/dev/null || { cat $B/rust/export.time; exit 1; }
mapfile -t dirs < <(find -L $B/rust/build/out/robot/episodes -name episode.json -printf '%h\n' | sort)
/usr/bin/time -v $PY scripts/bench_lerobot.py $B/ref "${dirs[@]}" --vcodec h264 \
  > $B/ref.json 2> $B/ref.time || { tail -20 $B/ref.time; exit 1; }
frames=$(python3 -c "import json;print(json.load(open('$B/rust/build/out/lerobot/lerobot/meta/info.json'))['total_frames'])")
bytes=$(du -sbL $B/rust/build/out/lerobot/lerobot | cut -f1)
python3 - "$frames" "$(wall $B/rust/export.time)" "$(peak $B/rust/export.time)" "$bytes" $B/ref.json "$(peak $B/ref.time)" <<'PY'
import json, sys
n, rw, rp, rb = int(sys.argv[1]), float(sys.argv[2]), sys.argv[3], int(sys.argv[4])
ref, pp = json.load(open(sys.argv[5])), sys.argv[6]
print("| LeRobot export, 2 cameras, h264 crf 30 | frames | s | frames/s | peak MiB (largest process) | dataset MB |")
print("|---|---|---|---|---|---|")
print(f"| Rust `export-lerobot` (whole pipeline run) | {n} | {rw:.2f} | {n/rw:.1f} | {rp} | {rb/1e6:.1f} |")
print(f"| lerobot's writer (loop time) | {ref['frames']} | {ref['seconds']:.2f} | {ref['frames']/ref['seconds']:.1f} | {pp} | {ref['bytes']/1e6:.1f} |")
print(f"speed-up {(n/rw)/(ref['frames']/ref['seconds']):.2f}x")
PY
