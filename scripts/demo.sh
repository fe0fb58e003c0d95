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
cargo build --workspace --bins --locked
H=${1:-24}; R=${2:-8}; T=${3:-2}
B=target/debug
$B/synth generate --out data/synth --human "$H" --robot "$R" --test "$T" --skip-existing
bash scripts/tiny-dinov2.sh data/dinov2-tiny
P="$B/pipeline -m manifests/demo.toml"
$P dag
$P status | tail -3
$P run
$P run                                   # nothing to do
# One more robot capture arrives: only it is ingested.
$B/synth generate --out data/synth --human "$H" --robot "$((R + 1))" --test "$T" --skip-existing
$P status | tail -3
$P run
echo "episodes: build/out/human/episodes/ and build/out/robot/episodes/ (hp.episode/1)"
echo "evaluation: build/out/evaluate/report/report.md (hp.evaluate/1)"
