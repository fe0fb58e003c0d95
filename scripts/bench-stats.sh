#!/usr/bin/env bash
# Statistics benchmark and flat-memory check.
#
# 1. `episode-stats` + `stats` (per-episode summaries, merged) against the authors'
#    approach (h5py + numpy mean/std over all frames concatenated, scripts/bench_stats.py)
#    on the same PH2D-sized synth data (`synth --ph2d-numeric`), one core each.
# 2. Peak memory of the statistics stages at N1 and N2 episodes (default 1000 and
#    10000): it must stay flat (within 10 %), the reference's grows with the data.
#
#   bash scripts/bench-stats.sh [N1 N2]
#
# Peaks are the largest process of the run (`/usr/bin/time -v` over the pipeline and its
# stage processes). Ingest (PH2D → canonical episodes) runs first and is reported apart.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-/tmp/venv-h5/bin/python}
B=target/bench-stats
N1=${1:-1000}; N2=${2:-10000}
cargo build --release -q --locked -p pipeline -p ingest-human -p episode-stats -p stats -p synth
# Stage processes run through a wrapper that records each one's peak RSS (KiB), so the
# stages' memory is told apart from the orchestrator's.
W=$B/wrap; mkdir -p $W
for s in ingest-human episode-stats stats; do
  printf '#!/bin/sh\nexec /usr/bin/time -a -o "%s/%s.rss" -f %%M "%s/target/release/%s" "$@"\n' "$PWD/$W" "$s" "$PWD" "$s" > $W/$s
  chmod +x $W/$s
done
maxrss() { sort -n "$W/$1.rss" | tail -1 | awk '{print int($1/1024)}'; }
peak() { awk '/Maximum resident set size/ {print int($6/1024)}' "$1"; }
wall() { awk '/Elapsed \(wall clock\)/ {n=split($8,a,":"); s=0; for(i=1;i<=n;i++) s=s*60+a[i]; print s}' "$1"; }
echo "| episodes | frames | ingest s | episode-stats s | stats (reduce) s | ours frames/s | episode-stats process peak MiB | stats process peak MiB | pipeline run peak MiB | ref s | ref frames/s | ref peak MiB |"
echo "|---|---|---|---|---|---|---|---|---|---|---|---|"
for N in $N1 $N2; do
  D=$B/n$N
  [ -d $D/data/ph2d ] || target/debug/synth generate --out $D/data --ph2d-numeric --human "$N" --robot $((N / 20)) >/dev/null 2>&1
  cat > $D/m.toml <<TOML
schema = "hp.manifest/1"
[pipeline]
root = "../../.."
build = "$D/build"
[inputs.ph2d]
glob = "$D/data/ph2d/*/processed_episode_*.hdf5"
schema = "raw.human-capture/1"
[stages.ingest]
uses = "ingest-human"
inputs = { captures = "inputs.ph2d" }
[stages.episode-stats]
uses = "episode-stats"
inputs = { episodes = "ingest.episodes" }
[stages.stats]
uses = "stats"
inputs = { stats = "episode-stats.stats" }
TOML
  rm -rf $D/build $W/*.rss
  /usr/bin/time -v target/release/pipeline -m $D/m.toml run ingest --stage-dir target/release 2> $D/ingest.time >/dev/null \
    || { tail -20 $D/ingest.time; exit 1; }
  /usr/bin/time -v target/release/pipeline -m $D/m.toml run episode-stats --jobs 1 --stage-dir $W 2> $D/map.time >/dev/null \
    || { tail -20 $D/map.time; exit 1; }
  /usr/bin/time -v target/release/pipeline -m $D/m.toml run stats --jobs 1 --stage-dir $W 2> $D/stats.time >/dev/null \
    || { tail -20 $D/stats.time; exit 1; }
  /usr/bin/time -v $PY scripts/bench_stats.py $D/data > $D/ref.json 2> $D/ref.time || { cat $D/ref.time; exit 1; }
  python3 - "$N" "$(wall $D/ingest.time)" "$(wall $D/map.time)" "$(wall $D/stats.time)" "$(maxrss episode-stats)" "$(maxrss stats)" "$(peak $D/stats.time)" $D/ref.json "$(peak $D/ref.time)" <<'PY'
import json, sys
n, ing, mt, st, mp, sp, pp, ref, rp = sys.argv[1], float(sys.argv[2]), float(sys.argv[3]), float(sys.argv[4]), sys.argv[5], sys.argv[6], sys.argv[7], json.load(open(sys.argv[8])), sys.argv[9]
f = ref["frames"]
print(f"| {n} | {f} | {ing:.1f} | {mt:.1f} | {st:.1f} | {f/(mt+st):.0f} | {mp} | {sp} | {pp} | {ref['seconds']:.1f} | {f/ref['seconds']:.0f} | {rp} |")
PY
done
echo "(episode-stats per episode + the stats reduce, whole pipeline runs, --jobs 1; process peaks from the wrapper, pipeline run peak = the largest process incl. the orchestrator; ref: loop time of h5py + numpy, peak of its process)"
