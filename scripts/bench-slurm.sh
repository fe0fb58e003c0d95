#!/usr/bin/env bash
# Benchmark (not a test): what the Slurm executor costs per job, side by side in one run
# with the local executor on the same manifest (map -> map -> reduce over N tiny episodes,
# 2N+1 tasks; release build), on the cluster of scripts/slurm-up.sh.
#
#   eval "$(bash scripts/slurm-up.sh)"; bash scripts/bench-slurm.sh [N]   (default 100)
#
# Prints wall time and the orchestrator's peak RSS per executor, the Slurm overhead per
# job ((slurm − local) / tasks × concurrent jobs), and a no-op rerun on each; then the
# same on Slurm with batches (`[slurm] batch = B`, default 16 episodes per job) and the
# overhead per batch job.
#
#   bash scripts/bench-slurm.sh [N [B]]
set -euo pipefail
cd "$(dirname "$0")/.."
N=${1:-100}
B=${2:-16}
: "${SLURM_CONF:?eval \"\$(bash scripts/slurm-up.sh)\" first}"
cargo build --release --locked -p pipeline -p tests --bins >&2
P=$PWD/target/release/pipeline
work=$(mktemp -d -p "$PWD/target")
trap 'rm -rf "$work"' EXIT
for ex in local slurm batch; do
  mkdir -p "$work/$ex/raw"
  for i in $(seq 0 $((N - 1))); do printf '%s\n%s\n' "$i" "$((i + 1))" > "$work/$ex/raw/ep_$i.txt"; done
  cp tests/data/chain.toml "$work/$ex/m.toml"
done
printf '\n[slurm]\nbatch = %s\n' "$B" >> "$work/batch/m.toml"
cpus=$(sinfo -h -o %c | head -1)
measure() { # label, dir, args...
  local label=$1 dir=$2; shift 2
  /usr/bin/time -f "%e %M" -o "$work/time" "$P" -m "$dir/m.toml" "$@" >/dev/null 2>"$work/err" || { cat "$work/err"; exit 1; }
  read -r wall rss < "$work/time"
  echo "$wall"
  printf "%-14s %8s s  %7.1f MiB orchestrator peak\n" "$label" "$wall" "$(echo "$rss/1024" | bc -l)" >&2
}
echo "episodes: $N, tasks: $((2 * N + 1)), cluster CPUs: $cpus, local --jobs $(nproc)" >&2
t_local=$(measure "local run" "$work/local" run --jobs "$(nproc)")
t_slurm=$(measure "slurm run" "$work/slurm" run --executor slurm)
t_batch=$(measure "slurm batch $B" "$work/batch" run --executor slurm)
measure "local no-op" "$work/local" run >/dev/null
measure "slurm no-op" "$work/slurm" run --executor slurm >/dev/null
cmp "$work/local/build/pipeline.lock" "$work/slurm/build/pipeline.lock" &&
  cmp "$work/local/build/pipeline.lock" "$work/batch/build/pipeline.lock" && echo "locks identical (local, slurm, slurm batches)" >&2
# Jobs of the batched run: ceil(N / B) per map stage at most once each stage's episodes
# are all ready together (more when they become ready in parts), plus the reduction.
jobs_b=$(python3 -c "import json,sys; r=json.load(open(sys.argv[1])); print(r['ran'])" "$work/batch/build/reports/last-run.json")
awk -v l="$t_local" -v s="$t_slurm" -v n="$((2 * N + 1))" -v c="$cpus" \
  'BEGIN { printf "slurm overhead: %.3f s of wall per task; %.2f s per job at %d jobs at once\n", (s - l) / n, (s - l) / n * c, c }' >&2
nb=$(( 2 * ( (N + B - 1) / B ) + 1 ))
awk -v l="$t_local" -v s="$t_batch" -v n="$((2 * N + 1))" -v nb="$nb" -v c="$cpus" -v ran="$jobs_b" \
  'BEGIN { printf "slurm batches: %d tasks in ~%d batch jobs: %.3f s of wall per task; %.2f s per batch job at %d jobs at once\n", ran, nb, (s - l) / n, (s - l) / nb * c, c }' >&2
