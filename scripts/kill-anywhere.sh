#!/usr/bin/env bash
# Kill anywhere (issue 22): SIGKILL `pipeline run` of the demo manifest at seeded random
# moments, and separately a stage process it started, rerun after each kill, and compare
# every output (through the store links; Rerun recordings aside, whose SDK ids are
# time-based) and the lock file (but the digests of those recordings) with a clean run
# in another folder: byte-identical.
#
#   bash scripts/kill-anywhere.sh [KILLS [SEED]]      # default 20 kills, seed 1
#   BIN=target/release bash scripts/kill-anywhere.sh  # stage binaries (default target/debug)
#   EXECUTOR=slurm bash scripts/kill-anywhere.sh      # the killed runs on Slurm (SLURM_CONF
#                                                     # set: eval "$(bash scripts/slurm-up.sh)")
#   CLEAN=target/synth-check bash scripts/kill-anywhere.sh 3   # reuse a finished clean run
#
# CLEAN names a project folder laid out as scripts/test.sh's demo makes it (synth's world
# with seed 11, manifests/demo.toml, its build/ a finished run of the same binaries): the
# killed copy is made from it without its build folders, and the clean run is not redone
# (CI's reduced count saves a demo run this way). Outputs hold no path of the machine, so
# a clean run in another folder compares as well as one made here.
#
# On Slurm a stage process is a job's (slurmstepd's child, not pipeline's): a stage kill
# SIGKILLs a seeded random running one of this build's jobs (the job fails, pipeline
# submits it again), and a pipeline kill leaves its jobs running for the next run to
# reattach to. The clean run is always local, so the comparison is also local vs Slurm.
#
# The kills are chained: run, kill at a random moment (0.5 s up to what is left of the
# clean run's length once the chain's earlier runs are counted), run again, …, so they fall across all stages as the build advances; a run that finishes
# before its kill completes the chain: it is compared with the clean run and the next kill
# starts a new chain from an empty build root. Odd kills hit `pipeline`, even kills one
# of its stage processes (pipeline then records a failed task and goes on; the next run
# redoes it). Needs the binaries built and the Python venv scripts/test.sh makes
# (target/py-check) for the ROS 1 / sqlite3 copies of synth's bags.
set -euo pipefail
cd "$(dirname "$0")/.."
kills=${1:-20}
seed=${2:-1}
bin=${BIN:-target/debug}
executor=${EXECUTOR:-local}
case $executor in
  local) exec_args=() ;;
  slurm) exec_args=(--executor slurm); : "${SLURM_CONF:?EXECUTOR=slurm needs SLURM_CONF (scripts/slurm-up.sh)}" ;;
  *) echo "kill-anywhere: EXECUTOR is local or slurm" >&2; exit 1 ;;
esac
py=target/py-check/bin/python
work=target/kill-anywhere
[ -x "$bin/pipeline" ] || { echo "kill-anywhere: build first (cargo build --workspace --bins)" >&2; exit 1; }
[ -x "$py" ] || { echo "kill-anywhere: needs the venv of scripts/test.sh ($py)" >&2; exit 1; }
rm -rf "$work"
mkdir -p "$work"
run() { "$bin/pipeline" -m "$1/manifests/demo.toml" run --stage-dir "$bin" "${@:2}"; }
if [ -n "${CLEAN:-}" ]; then
  clean=$CLEAN
  [ -f "$clean/build/reports/last-run.json" ] && [ -f "$clean/build/pipeline.lock" ] ||
    { echo "kill-anywhere: CLEAN=$clean holds no finished run (build/reports/last-run.json)" >&2; exit 1; }
  mkdir -p "$work/killed"
  (cd "$clean" && find . -mindepth 1 -maxdepth 1 ! -name 'build' ! -name 'build-*' -print0 |
    xargs -0 -I{} cp -a {} "$OLDPWD/$work/killed/")
  clean_s=$(python3 -c 'import json,sys; print(round(json.load(open(sys.argv[1]))["duration_s"]))' \
    "$clean/build/reports/last-run.json")
  echo "kill-anywhere: the clean run of $clean (${clean_s} s)"
else
  clean=$work/clean
  # One world, two project folders (clean/ and killed/) that see it alike.
  "$bin/synth" generate --out "$clean" --human 2 --robot 1 --test 1 --seed 11 >/dev/null
  "$py" scripts/synth_convert_ros.py "$clean" >/dev/null
  mkdir -p "$clean/manifests"
  sed 's|data/synth/|./|' manifests/demo.toml > "$clean/manifests/demo.toml"
  bash scripts/tiny-dinov2.sh "$clean/data/dinov2-tiny"
  cp -a "$clean" "$work/killed"
  start=$SECONDS
  run "$clean" >"$work/clean.log" 2>&1 || { tail -20 "$work/clean.log"; exit 1; }
  clean_s=$((SECONDS - start))
  echo "kill-anywhere: clean run ${clean_s} s"
fi

sums() {
  (cd "$1/build/out" && find -L . -type f ! -name '*.rrd' -print0 | sort -z | xargs -0 sha256sum)
}
# The killed chain's outputs and lock against the clean run's.
compare() {
  sums "$work/killed" >"$work/killed.sums"
  if ! diff -q "$work/clean.sums" "$work/killed.sums" >/dev/null; then
    echo "kill-anywhere: FAIL: outputs differ from the clean run:" >&2
    diff "$work/clean.sums" "$work/killed.sums" | head -20 >&2
    exit 1
  fi
  # The lock too, but for the digests of the `recordings` outputs: they hash the .rrd
  # files (ARCHITECTURE.md invariant 7's one exception), and nothing consumes them.
  if ! diff -q <(grep -v '"recordings": "' "$clean/build/pipeline.lock") \
      <(grep -v '"recordings": "' "$work/killed/build/pipeline.lock") >/dev/null; then
    echo "kill-anywhere: FAIL: the lock files differ" >&2
    diff "$clean/build/pipeline.lock" "$work/killed/build/pipeline.lock" | head -20 >&2
    exit 1
  fi
  chains=$((chains + 1))
}
sums "$clean" >"$work/clean.sums"
files=$(wc -l <"$work/clean.sums")
clean_ms=$((clean_s * 1000))
[ "$clean_ms" -gt 1000 ] || clean_ms=1000
RANDOM=$seed
killed_pipeline=0
killed_stage=0
chains=0
chain_ms=0  # how long the current chain's killed runs had run
for k in $(seq 1 "$kills"); do
  left_ms=$((clean_ms - chain_ms))
  [ "$left_ms" -gt 1000 ] || left_ms=1000
  delay_ms=$((500 + (RANDOM * 32768 + RANDOM) % left_ms))
  # Started directly (not through `run`, a function, which `&` would wrap in a subshell)
  # so that $! is pipeline itself.
  "$bin/pipeline" -m "$work/killed/manifests/demo.toml" run --stage-dir "$bin" "${exec_args[@]}" \
    >"$work/killed-$k.log" 2>&1 &
  pid=$!
  sleep "$(awk "BEGIN { print $delay_ms / 1000 }")"
  if ! kill -0 "$pid" 2>/dev/null; then
    wait "$pid" || { tail -20 "$work/killed-$k.log"; exit 1; }
    compare
    echo "kill $k: the run finished before ${delay_ms} ms: chain ${chains} byte-identical; a new chain from an empty build root"
    rm -rf "$work/killed/build"
    chain_ms=0
    continue
  fi
  if [ $((k % 2)) = 1 ]; then
    kill -9 "$pid" 2>/dev/null || true
    what="pipeline"
    killed_pipeline=$((killed_pipeline + 1))
  else
    # A seeded random one of its stage processes (the first by pid was export-ph2d, a
    # long reduction, in 10 of 10 stage kills of the first full run).
    if [ "$executor" = slurm ]; then
      # The stage processes of this build's jobs: their command line names a job file
      # in the build's Slurm work folders.
      mapfile -t children < <(pgrep -f -- "$work/killed/build/.hp/slurm/" | grep -vx "$pid" || true)
    else
      mapfile -t children < <(pgrep -P "$pid" || true)
    fi
    child=""
    [ ${#children[@]} -gt 0 ] && child=${children[$((RANDOM % ${#children[@]}))]}
    if [ -n "$child" ]; then
      what="stage $(tr '\0' ' ' < "/proc/$child/cmdline" 2>/dev/null | awk '{print $1}' | xargs -r basename)"
      kill -9 "$child" 2>/dev/null || true
      killed_stage=$((killed_stage + 1))
    else
      what="pipeline (no stage was running)"
      kill -9 "$pid" 2>/dev/null || true
      killed_pipeline=$((killed_pipeline + 1))
    fi
  fi
  wait "$pid" 2>/dev/null || true
  chain_ms=$((chain_ms + delay_ms))
  # What the build had reached: the tasks with a run record (the lock file is written
  # only when a run ends).
  done_tasks=$(grep -ao '{"schema":"hp.run-record/1"' "$work/killed/build/.hp/runs.log" 2>/dev/null | wc -l)
  echo "kill $k: ${what} at ${delay_ms} ms (tasks committed so far: ${done_tasks})"
done
run "$work/killed" "${exec_args[@]}" >"$work/killed-final.log" 2>&1 || { tail -20 "$work/killed-final.log"; exit 1; }
compare
if [ "$executor" = slurm ]; then
  [ -z "$(ls -A "$work/killed/build/.hp/slurm" 2>/dev/null)" ] ||
    { echo "kill-anywhere: FAIL: Slurm work folders left" >&2; exit 1; }
  left=$(squeue -h -t PENDING,RUNNING -o '%i %j' | grep ' hp-' || true)
  [ -z "$left" ] || { echo "kill-anywhere: FAIL: jobs left in the queue: $left" >&2; exit 1; }
fi
echo "kill-anywhere ($executor): ok: ${killed_pipeline} kills of pipeline, ${killed_stage} of a stage process, in ${chains} chains; each chain's ${files} output files and lock file byte-identical to the clean run"
