#!/usr/bin/env bash
# The main job: make the synthetic world (human recordings + robot bags, the paper's
# narrow-robot / broad-human protocol) and run manifests/demo.toml on it: DAG, status,
# run, a rerun that does nothing, one new capture, and the rerun that ingests only it.
#
#   bash scripts/demo.sh [HUMAN_EPISODES] [ROBOT_EPISODES] [TEST_PER_AXIS]   (default 24, 8, 2)
set -euo pipefail
cd "$(dirname "$0")/.."
command -v ffmpeg >/dev/null 2>&1 || { apt-get update -q && apt-get install -y -q ffmpeg; }
command -v pkg-config >/dev/null 2>&1 && pkg-config --exists hdf5 || { apt-get update -q && apt-get install -y -q pkg-config libhdf5-dev; }
# Seconds per part, summed up at the end (the build, the synthetic world, the pipeline).
t0=$SECONDS
if [ -x target/debug/pipeline ]; then
  echo "demo: building the stage binaries (a warm target/ takes seconds)" >&2
else
  echo "demo: building the orchestrator, 15 stages and 2 tools from cold: 7-11 min on" \
    "2 cores, most of it candle (the policy, DINOv2), parquet, our own numeric crates and" \
    "the HDF5 bindings, with optimised dependencies (the dev profile: no second, release" \
    "build); later runs reuse target/" >&2
fi
cargo build --workspace --bins --locked
t_build=$((SECONDS - t0))
H=${1:-24}; R=${2:-8}; T=${3:-2}
B=target/debug
# The world's cameras at half the devices' size per axis: each human eye 640x360 (the
# headset's 1280x720), the robot's head camera 320x240 (the H1's 640x480). What the model
# sees is the same size either way (each eye cropped to 320x240 as the authors do, then
# the policy's 112x154 input); the pixels decoded, piped, resized and re-encoded are a
# quarter, and at the devices' sizes they were most of the pipeline's CPU time (ffmpeg
# decoding and piping 2560x720 frames, JPEG re-encoding of 640x480 images; README).
# DEMO_CAMERAS="--human-camera 1280x720 --robot-camera 640x480" makes the devices' sizes
# (in a fresh data/synth: existing episodes are kept).
read -r -a CAMERAS <<< "${DEMO_CAMERAS:---human-camera 640x360 --robot-camera 320x240}"
echo "demo: the synthetic world ($H human, $R robot, $T test episodes per axis)" >&2
t0=$SECONDS
$B/synth generate --out data/synth --human "$H" --robot "$R" --test "$T" --skip-existing \
  "${CAMERAS[@]}"
bash scripts/tiny-dinov2.sh data/dinov2-tiny
t_world=$((SECONDS - t0))
P="$B/pipeline -m manifests/demo.toml"
$P dag
$P status | tail -3
t0=$SECONDS
$P run
t_run=$((SECONDS - t0)); t0=$SECONDS
$P run                                   # nothing to do
t_noop=$((SECONDS - t0))
# One more robot capture arrives: only it is ingested.
$B/synth generate --out data/synth --human "$H" --robot "$((R + 1))" --test "$T" --skip-existing \
  "${CAMERAS[@]}"
t0=$SECONDS
$P status | tail -3
$P run
t_new=$((SECONDS - t0))
echo "demo: build ${t_build} s, world ${t_world} s, pipeline $((t_run + t_noop + t_new)) s" \
  "(first run ${t_run} s, no-op ${t_noop} s, one new capture ${t_new} s)" >&2
echo "episodes: build/out/human/episodes/ and build/out/robot/episodes/ (hp.episode/1)"
echo "evaluation: build/out/evaluate/report/report.md (hp.evaluate/1)"
