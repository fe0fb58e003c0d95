#!/usr/bin/env bash
# Statistics benchmark and flat-memory check.
#
# 1. `episode-stats` + `stats` (per-episode summaries, merged) against the authors'
#    approach (h5py + numpy mean/std over all frames concatenated, scripts/bench_stats.py)
#    on the same PH2D-sized synth data (`synth --ph2d-numeric`). Ours at `--jobs 2` (what
#    `pipeline run` uses on this 2-core machine); theirs is one Python process. CPU
#    seconds are reported beside the wall times.
# 2. Peak memory of every stage process at N1 and N2 episodes (default 1000 and 10000):
#    ingest-human, slow and episode-stats (one process per batch of episodes), the `stats` reduce and
#    the `shard` reduce (one process over all episodes). Each must stay flat (at
#    most 10 % growth); the reference's grows with the data. The orchestrator's own peak is reported
#    beside them: it holds the DAG's index (ids, digests, the lock), not episode data.
#
#   bash scripts/bench-stats.sh [N1 N2]
#   SYNTH_CONFIG=scripts/bench-long-episodes.toml bash scripts/bench-stats.sh 200 2000
#       # synth's distributions overridden: human episodes of ~200–400 frames (issue 20's
#       # 2,000-episode set) instead of ~66
#
# "cold" is the whole PH2D HDF5 → canonical episodes → statistics path (ingest, then
# episode-stats, then the stats reduce, each its own `pipeline run` at --jobs 2, so the
# stages do not overlap: a single `pipeline run stats` is faster) against the
# reference's loop;
# "stats alone" is the reduce by itself (what a changed stats parameter reruns).
#
# Peaks are the largest process of the run (`/usr/bin/time -v` over the pipeline and its
# stage processes). Ingest (PH2D → canonical episodes) runs first and is reported apart.
# The last column splits the ingest and episode-stats runs' CPU into their stage
# processes' (all of the pipeline's children: the peak wrapper's `sh` + `time`, ~1.4 ms a
# process, included) and the orchestrator's own (committing, hashing, linking: per
# task), by scripts/cpu_split.py (the pipeline's own CPU from /proc, its children's from
# its rusage). Before 2026-12-25 evening the stages' share was summed from the wrapper's
# `/usr/bin/time` lines, whose centiseconds are truncated: ~9 ms lost per process, so at
# 10k episodes ~1.5 s of the stages' CPU showed as the orchestrator's.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-/tmp/venv-h5/bin/python}
B=target/bench-stats${SYNTH_CONFIG:+-$(basename "$SYNTH_CONFIG" .toml)}
synth_cfg=()
[ -n "${SYNTH_CONFIG:-}" ] && synth_cfg=(--config "$SYNTH_CONFIG")
N1=${1:-1000}; N2=${2:-10000}
# The reference runs up to this many episodes (its memory grows with the frames).
REF_MAX=${REF_MAX:-20000}
cargo build --release -q --locked -p pipeline -p ingest-human -p episode-stats -p stats -p shard -p slow -p synth
# Stage processes run through a wrapper that records each one's peak RSS (KiB), so the
# stages' memory is told apart from the orchestrator's.
W=$B/wrap; mkdir -p $W
for s in ingest-human slow episode-stats stats shard; do
  printf '#!/bin/sh\nexec /usr/bin/time -a -o "%s/%s.rss" -f "%%M %%U %%S" "%s/target/release/%s" "$@"\n' "$PWD/$W" "$s" "$PWD" "$s" > $W/$s
  chmod +x $W/$s
done
maxrss() { sort -n "$W/$1.rss" | tail -1 | cut -d' ' -f1; }  # KiB
# "stages / orchestrator" CPU s of a run, from its cpu_split.py line (wall own children).
split_of() { awk '{printf "%.1f / %.1f", $3, $2}' "$1"; }
peak() { awk '/Maximum resident set size/ {print $6}' "$1"; }  # KiB
cpu() { awk '/User time|System time/ {s += $NF} END {printf "%.1f", s}' "$@"; }  # user + sys s, over the files
wall() { awk '/Elapsed \(wall clock\)/ {n=split($8,a,":"); s=0; for(i=1;i<=n;i++) s=s*60+a[i]; print s}' "$1"; }
echo "| episodes | frames | ingest s | episode-stats s | stats (reduce) s | shard s | slow s | ours frames/s | ingest process peak MiB | slow process peak MiB | episode-stats process peak MiB | stats process peak MiB | shard process peak MiB | orchestrator peak MiB (stats run) | ref s | ref frames/s | ref peak MiB | cold (ingest + episode-stats + stats) s | cold CPU s | cold vs ref | stats alone vs ref | CPU s, stages / orchestrator: ingest \| episode-stats |"
echo "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"
: > $B/peaks.tsv
for N in $N1 $N2; do
  D=$B/n$N
  [ -d $D/data/ph2d ] || target/release/synth generate "${synth_cfg[@]}" --out $D/data --ph2d-numeric --human "$N" --robot $((N / 20)) >/dev/null 2>&1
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
[stages.shard]
uses = "shard"
inputs = { episodes = "ingest.episodes" }
[stages.slow]
uses = "slow"
inputs = { episodes = "ingest.episodes" }
TOML
  rm -rf $D/build $W/*.rss
  /usr/bin/time -v python3 scripts/cpu_split.py $D/ingest.split -- target/release/pipeline -m $D/m.toml run ingest --jobs 2 --stage-dir $W 2> $D/ingest.time >/dev/null \
    || { tail -20 $D/ingest.time; exit 1; }
  /usr/bin/time -v python3 scripts/cpu_split.py $D/map.split -- target/release/pipeline -m $D/m.toml run episode-stats --jobs 2 --stage-dir $W 2> $D/map.time >/dev/null \
    || { tail -20 $D/map.time; exit 1; }
  # CPU s: "stages / orchestrator" of the ingest run and of the episode-stats run.
  split="$(split_of $D/ingest.split) | $(split_of $D/map.split)"
  /usr/bin/time -v target/release/pipeline -m $D/m.toml run stats --jobs 2 --stage-dir $W 2> $D/stats.time >/dev/null \
    || { tail -20 $D/stats.time; exit 1; }
  /usr/bin/time -v target/release/pipeline -m $D/m.toml run shard --jobs 1 --stage-dir $W 2> $D/shard.time >/dev/null \
    || { tail -20 $D/shard.time; exit 1; }
  /usr/bin/time -v target/release/pipeline -m $D/m.toml run slow --jobs 2 --stage-dir $W 2> $D/slow.time >/dev/null \
    || { tail -20 $D/slow.time; exit 1; }
  if [ "$N" -le "$REF_MAX" ]; then
    /usr/bin/time -v $PY scripts/bench_stats.py $D/data > $D/ref.json 2> $D/ref.time || { cat $D/ref.time; exit 1; }
  else
    # The reference holds every frame twice (the lists and their concatenation): at
    # 100k episodes of ~66 frames that is ~14 GB before numpy's temporaries.
    echo '{"skipped": true}' > $D/ref.json; : > $D/ref.time
  fi
  printf '%s\t%s\t%s\t%s\t%s\t%s\t%s\n' "$N" "$(maxrss ingest-human)" "$(maxrss slow)" "$(maxrss episode-stats)" "$(maxrss stats)" "$(maxrss shard)" "$(peak $D/stats.time)" >> $B/peaks.tsv
  python3 - "$N" "$(wall $D/ingest.time)" "$(wall $D/map.time)" "$(wall $D/stats.time)" "$(wall $D/shard.time)" "$(wall $D/slow.time)" "$(maxrss ingest-human)" "$(maxrss slow)" "$(maxrss episode-stats)" "$(maxrss stats)" "$(maxrss shard)" "$(peak $D/stats.time)" $D/ref.json "$(peak $D/ref.time)" "$(cpu $D/ingest.time $D/map.time $D/stats.time)" "$split" <<'PY'
import json, sys
n = sys.argv[1]
ccpu = float(sys.argv[15])
split = sys.argv[16].replace("|", "\\|")
ing, mt, st, sh, sl = (float(x) for x in sys.argv[2:7])
ip, slp, mp, sp, shp, pp = (f"{int(x) / 1024:.1f}" for x in sys.argv[7:13])
ref = json.load(open(sys.argv[13]))
cold = ing + mt + st
if ref.get("skipped"):
    # Frames from the canonical episodes' count in the stats run's output instead.
    print(f"| {n} | - | {ing:.1f} | {mt:.1f} | {st:.1f} | {sh:.1f} | {sl:.1f} | - | {ip} | {slp} | {mp} | {sp} | {shp} | {pp} | (not run: REF_MAX) | - | - | {cold:.1f} | {ccpu:.1f} | - | - | {split} |")
    sys.exit(0)
rp = f"{int(sys.argv[14]) / 1024:.0f}"
f = ref["frames"]
rs = ref["seconds"]
ratio = lambda ours: f"{rs / ours:.2f}x faster" if ours <= rs else f"{ours / rs:.2f}x slower"
print(f"| {n} | {f} | {ing:.1f} | {mt:.1f} | {st:.1f} | {sh:.1f} | {sl:.1f} | {f/(mt+st):.0f} | {ip} | {slp} | {mp} | {sp} | {shp} | {pp} | {rs:.1f} | {f/rs:.0f} | {rp} | {cold:.1f} | {ccpu:.1f} | {ratio(cold)} | {ratio(st)} | {split} |")
PY
done
echo "(episode-stats per episode + the stats reduce, whole pipeline runs, --jobs 2; process peaks (RSS) from the wrapper; orchestrator = the pipeline process of the stats run; ref: loop time of h5py + numpy, peak of its process)"
# The flat-memory check: no stage process grows by more than 10 % from N1 to N2.
python3 - $B/peaks.tsv <<'PY'
import sys
rows = [l.split("\t") for l in open(sys.argv[1]).read().split("\n") if l]
(n1, *a), (n2, *b) = rows[0], rows[-1]
names = ["ingest-human", "slow", "episode-stats", "stats", "shard"]
ok = True
for name, x, y in zip(names, a, b):
    x, y = int(x), int(y)
    # Flat: no more than 10 % growth (a smaller peak at the larger size is not growth).
    flat = y - x <= 0.10 * x
    ok &= flat
    print(f"{name}: {x / 1024:.1f} MiB at {n1} episodes, {y / 1024:.1f} MiB at {n2}: {'flat' if flat else 'NOT FLAT'} ({(y - x) / x:+.1%})")
print(f"orchestrator (the DAG's index, not episode data): {int(a[5]) / 1024:.1f} MiB at {n1}, {int(b[5]) / 1024:.1f} MiB at {n2}")
sys.exit(0 if ok else 1)
PY
