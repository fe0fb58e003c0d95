#!/usr/bin/env bash
# The whole test suite, from a fresh Debian machine with Rust (run as root or with the
# needed packages already present). Installs what it needs, then builds one profile
# (dev, with optimised dependencies) and runs every test.
set -euo pipefail
cd "$(dirname "$0")/.."
# Where a (cold) run's time goes: one line per phase, seconds since the start.
phase() { echo "test.sh: $1 at ${SECONDS} s" >&2; }

# System packages, installed only when missing: a C compiler (blake3, sqlite, zstd),
# and the HDF5 library with pkg-config (ingest-human reads PH2D files through it).
need=()
command -v cc >/dev/null 2>&1 || need+=(gcc)
command -v pkg-config >/dev/null 2>&1 || need+=(pkg-config)
pkg-config --exists hdf5 2>/dev/null || need+=(libhdf5-dev)
# ffmpeg: ingest-human decodes the authors' mp4s with it; synth encodes its own.
command -v ffmpeg >/dev/null 2>&1 || need+=(ffmpeg)
# Python with venv (Debian splits ensurepip into python3-venv) for the independent checkers.
command -v python3 >/dev/null 2>&1 || need+=(python3)
# systemd-analyze: a test verifies the units deploy/install.sh writes.
command -v systemd-analyze >/dev/null 2>&1 || need+=(systemd)
python3 -c 'import ensurepip' >/dev/null 2>&1 || need+=(python3-venv)
if [ ${#need[@]} -gt 0 ]; then
  apt-get update -q && apt-get install -y -q "${need[@]}"
fi
# chromium: a real browser opens evaluate's report.html in a test (122 MB, no recommends).
if ! command -v chromium >/dev/null 2>&1; then
  apt-get update -q && apt-get install -y -q --no-install-recommends chromium
fi
# Each component on its own (rustfmt present does not mean clippy is); a toolchain
# without rustup must bring both.
if command -v rustup >/dev/null 2>&1; then
  for c in rustfmt clippy; do
    rustup component list --installed 2>/dev/null | grep -q "^$c" || rustup component add "$c"
  done
fi

phase "system packages"
# Independent tools open what we write (rosbags, the official mcap reader, h5py, pyarrow,
# polars, the Rerun SDK of the version we link). They live in target/py-check; the Rust
# tests stay Python-free, except that the visualize test also runs scripts/check_rrd.py
# with this venv when it exists. Installed in the background while clippy and the build
# keep the cores busy (pip mostly waits on downloads and unpacking), and waited for
# before any test runs.
PY_REQS="rosbags==0.11.9 mcap==1.6.0 mcap-ros2-support==0.6.0 h5py numpy pyarrow polars blake3 rerun-sdk==0.36.3"
venv_pid=""
if [ "$(cat target/py-check/.reqs 2>/dev/null)" != "$PY_REQS" ]; then
  mkdir -p target
  (
    set -e
    rm -rf target/py-check
    python3 -m venv target/py-check
    # shellcheck disable=SC2086
    target/py-check/bin/pip install -q $PY_REQS
    echo "$PY_REQS" > target/py-check/.reqs
  ) > target/py-check.log 2>&1 &
  venv_pid=$!
  # A failing check below ends the script; the install's shell is stopped with it.
  trap 'kill "$venv_pid" 2>/dev/null || true' EXIT
fi
cargo fmt --all -- --check
# Clippy. On a cold target/ (CI's clean clone) the lints ride along with the build below:
# HP_LINT=1 makes scripts/rustc-lint.sh (the workspace's rustc wrapper, .cargo/config.toml)
# lint every unit of our crates with clippy-driver at -D warnings before compiling it.
# `cargo clippy` would instead check every dependency again in check-mode units that
# share nothing with the build: about 6 minutes of a cold run, for ~20 s of linting our
# own code. (Linting *as* the compile, clippy-driver as the wrapper, was measured too:
# it compiles with mir-opt-level 0, so the workspace's numeric code came out slower and
# the cold build took 1,324 s instead of 649 s.) On a warm target/, whose units may have
# been built without HP_LINT, `cargo clippy` as before: its check-mode units are cached.
if [ -d target/debug/.fingerprint ]; then
  cargo clippy --workspace --all-targets --locked -- -D warnings
else
  export HP_LINT=1
fi
phase "fmt and clippy"
# The integration tests drive the real binaries, so build them first — with the test
# targets, so that the features of shared crates unify as `cargo test` will see them
# (dev-dependencies turn on more of them): built with `--bins` alone, 68 crates (arrow
# and everything above it) were compiled twice on a cold machine, 389 s of 2 cores.
cargo build --workspace --bins --tests --locked
phase "build"
if [ -n "$venv_pid" ]; then
  wait "$venv_pid" || { cat target/py-check.log; echo "test.sh: the Python venv failed" >&2; exit 1; }
  trap - EXIT
fi
phase "python venv"
# The Slurm executor on a real single-node cluster (slurmctld + slurmd + munged from
# Debian, on loopback; installed and started by scripts/slurm-up.sh, stopped after). Its
# integration tests (byte-identical to local, retries, Ctrl-C, reattach) wait on the
# cluster far more than they compute (~50 s of wall time, ~8 s of CPU), so they run beside
# the suite; `--workspace --test it`, not `-p tests`: the workspace's feature set, so
# nothing is rebuilt (cargo holds no lock while tests run).
eval "$(bash scripts/slurm-up.sh)"
cargo test --workspace --locked --test it -- --ignored slurm:: > target/slurm-tests.log 2>&1 &
slurm_tests=$!
trap 'kill "$slurm_tests" 2>/dev/null || true; bash scripts/slurm-down.sh' EXIT
cargo test --workspace --locked
wait "$slurm_tests" || { cat target/slurm-tests.log; echo "test.sh: the Slurm tests failed" >&2; exit 1; }
trap 'bash scripts/slurm-down.sh' EXIT
grep -E '^test |^test result' target/slurm-tests.log
phase "cargo test"

rm -rf target/synth-check
target/debug/synth generate --out target/synth-check --human 2 --robot 1 --test 1 --seed 11
target/py-check/bin/python scripts/synth_convert_ros.py target/synth-check
target/py-check/bin/python scripts/check_synth.py target/synth-check
# ... and pyarrow and polars read the canonical episodes ingest makes of it.
mkdir -p target/synth-check/manifests
sed 's|data/synth/|./|' manifests/demo.toml > target/synth-check/manifests/demo.toml
bash scripts/tiny-dinov2.sh target/synth-check/data/dinov2-tiny
target/debug/pipeline -m target/synth-check/manifests/demo.toml run --stage-dir target/debug
target/py-check/bin/python scripts/check_run.py target/synth-check/build \
  human human_mcap robot slow episode-stats stats export-ph2d lerobot-videos export-lerobot augment shard visualize train retarget retarget-human robot_test evaluate visualize-eval
target/py-check/bin/python scripts/check_episodes.py target/synth-check/build/out
# The LeRobot export: by lerobot itself where its venv exists (scripts/check_lerobot.py
# says how to make it; 8 GB with PyTorch), else pyarrow and ffmpeg on the same layout.
lerobot_py=target/py-check/bin/python
[ -x target/lerobot-venv/bin/python ] && lerobot_py=target/lerobot-venv/bin/python
$lerobot_py scripts/check_lerobot.py target/synth-check/build/out/export-lerobot/lerobot target/synth-check/build/out
target/py-check/bin/python scripts/check_rrd.py target/synth-check/build/out/visualize/recordings
target/py-check/bin/python scripts/check_rrd.py target/synth-check/build/out/visualize-eval/recordings
phase "demo and its checks"
# Kill anywhere, reduced (the full 20 kills: scripts/kill-anywhere.sh alone): 3 SIGKILLs
# (pipeline, a stage process, pipeline) at moments seeded by the commit, each rerun, and
# every output and the lock compared with the demo's clean run above.
kill_seed=$((16#$(git rev-parse --short=6 HEAD 2>/dev/null || echo 1)))
CLEAN=target/synth-check bash scripts/kill-anywhere.sh 3 "$kill_seed"
phase "kill anywhere"
# The demo's data stages on the cluster (started before the suite) against the same
# stages run locally.
bash scripts/slurm-demo-check.sh target/synth-check target/debug
# And killed on the cluster: a pipeline kill (its jobs go on, the rerun reattaches) and a
# kill of a job's stage process (the job fails and is submitted again).
CLEAN=target/synth-check EXECUTOR=slurm bash scripts/kill-anywhere.sh 2 "$((kill_seed + 1))"
bash scripts/slurm-down.sh
trap - EXIT
phase "slurm"
# A tiny copy of the paper's Table 1 manifest end to end (ACT robot-only, HAT robot-only and
# co-trained through a matrix, evaluated per axis); scripts/table1.sh's defaults are the
# benchmark size. Small cameras (64x48 robot frames, 640x360 human eyes; the demo above ran
# the full sizes): the tables are about the manifests, not the pictures.
small_cameras="--robot-camera 64x48 --human-camera 640x360"
rm -rf data/table1-tiny build-table1-tiny
SYNTH_FLAGS=$small_cameras TABLE1_BIN=target/debug TABLE1_NAME=table1-tiny TABLE1_TARGETS="evaluate ablations" bash scripts/table1.sh 2 2 1 3 \
  > target/table1-tiny.log 2>&1 || { tail -30 target/table1-tiny.log; exit 1; }
target/py-check/bin/python scripts/check_run.py build-table1-tiny \
  human robot robot_test slow@0 slow@1 episode-stats@0 episode-stats@1 stats@0 stats@1 augment \
  shard@0 shard@1 shard@2 shard@3 act hat-robot hat@0 hat@1 hat@2 hat@3 \
  humans@0 humans@1 evaluate ablations
phase "tiny Table 1"
# And the cross-embodiment manifest (Humanoid B = the 5-DoF H1, 4 demonstrations, alone vs
# co-trained, success against B's training episodes).
rm -rf data/xemb-tiny-a data/xemb-tiny-b build-xemb-tiny
SYNTH_FLAGS=$small_cameras XEMB_BIN=target/debug XEMB_NAME=xemb-tiny bash scripts/cross_embodiment.sh 2 2 4 1 3 \
  > target/xemb-tiny.log 2>&1 || { tail -30 target/xemb-tiny.log; exit 1; }
target/py-check/bin/python scripts/check_run.py build-xemb-tiny \
  human robot robot_b robot_b_test slow episode-stats stats augment shard \
  alone@0 alone@1 alone@2 alone@3 cotrained@0 cotrained@1 cotrained@2 cotrained@3 evaluate
phase "tiny cross-embodiment"
# PyTorch loads a checkpoint we wrote (the hp-policy test leaves it in target/) and predicts
# the same chunk; only where a torch venv was made (scripts/policy_reference.py, ~5.6 GB).
if [ -x target/venv-torch/bin/python ]; then
  target/venv-torch/bin/python scripts/policy_reference.py check-checkpoint target/policy-checkpoint
  target/venv-torch/bin/python scripts/policy_reference.py check-checkpoint target/policy-checkpoint-resnet18
fi
phase "done"
