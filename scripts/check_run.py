"""The demo's inventory, from its run report and outputs: every stage of the manifest ran
(or was cached), nothing was quarantined or failed, every artifact kind is there, and no
output holds a path of this machine (the project or build root, $HOME).

    python3 scripts/check_run.py BUILD_DIR STAGE...
"""

import json
import sys
from pathlib import Path


def main() -> None:
    build, stages = Path(sys.argv[1]), sys.argv[2:]
    r = json.loads((build / "reports/last-run.json").read_text())
    fail = []
    if r["quarantined"]:
        fail.append(f"quarantined: {r['quarantined']}")
    if r["failures"]:
        fail.append(f"failures: {r['failures']}")
    seen = {s["stage"]: s for s in r["stages"]}
    for s in stages:
        if s not in seen:
            fail.append(f"stage {s} is not in the run report")
        elif seen[s]["tasks"] == 0 or seen[s]["ran"] + seen[s]["cached"] != seen[s]["tasks"]:
            fail.append(f"stage {s}: {seen[s]}")
        if not (build / "out" / s).exists():
            fail.append(f"no outputs of {s} under {build / 'out'}")
    # The LeRobot export wired to lerobot-videos copies every video it exports.
    if "lerobot-videos" in stages and "export-lerobot" in stages and seen.get("export-lerobot", {}).get("ran"):
        e = seen["export-lerobot"]
        c = e.get("counters", {})
        if c.get("videos_encoded", 0) or c.get("videos_reused", 0) != c.get("videos_written") or e.get("warnings"):
            fail.append(f"export-lerobot encoded videos lerobot-videos had made: {c}, {e.get('warnings')}")
    ckpt = build / "out/train/checkpoint"
    if "train" in stages:
        for f in ("model.safetensors", "config.json", "normalization.json", "train_log.json"):
            if not (ckpt / f).is_file():
                fail.append(f"checkpoint lacks {f}")
        cfg = json.loads((ckpt / "config.json").read_text())
        if cfg.get("schema") != "hp.policy/1":
            fail.append(f"checkpoint schema {cfg.get('schema')}")
    if "retarget" in stages:
        import pyarrow.parquet as pq

        import os

        # Episode outputs are links into the object store: walk through them.
        sides = sorted(
            Path(d) / "retarget.json"
            for d, _, files in os.walk(build / "out/retarget/retarget", followlinks=True)
            if "retarget.json" in files
        )
        if not sides:
            fail.append("retarget wrote no retarget.json")
        for side in sides:
            v = json.loads(side.read_text())
            t = pq.read_table(side.parent / "retarget.parquet")
            s = v["summary"]
            if v.get("schema") != "hp.retarget/1" or t.num_rows != s["frames"] or t.num_rows == 0:
                fail.append(f"{side}: schema {v.get('schema')}, {t.num_rows} rows, {s['frames']} frames")
            if not s["followable"] or s["frames_bad_target"]:
                fail.append(f"{side}: a robot episode its own robot cannot follow: {s}")
            for arm in ("left", "right"):
                if s["sides"][arm]["pos_err_mm"]["p99"] > 1.0 or s["sides"][arm]["rot_err_deg"]["p99"] > 1.0:
                    fail.append(f"{side}: {arm} p99 error {s['sides'][arm]}")
    for stage in ("retarget", "retarget-human"):
        if stage not in stages:
            continue
        import os

        import pyarrow.parquet as pq

        # Beside each table, the retargeted trajectory as a canonical episode of the robot.
        for d, _, files in os.walk(build / "out" / stage / "retarget", followlinks=True):
            if "retarget.json" not in files:
                continue
            v = json.loads((Path(d) / "retarget.json").read_text())
            if "episode.json" not in files or "frames.parquet" not in files:
                fail.append(f"{stage}/{v['episode']}: no retargeted episode beside the table")
                continue
            m = json.loads((Path(d) / "episode.json").read_text())
            n = pq.read_metadata(Path(d) / "frames.parquet").num_rows
            if m.get("schema") != "hp.episode/1" or m.get("embodiment") != v["robot"] or n != v["summary"]["frames"]:
                fail.append(f"{stage}/{v['episode']}: episode {m.get('schema')} {m.get('embodiment')} with {n} frames")
    # Every evaluate stage (`evaluate`, the table1 manifest's `ablations`, …) by its output.
    for stage in stages:
        rep = build / "out" / stage / "report"
        if not (rep / "metrics.json").is_file():
            if stage == "evaluate":
                fail.append("evaluate wrote no metrics.json")
            continue
        import pyarrow.parquet as pq

        m = json.loads((rep / "metrics.json").read_text())
        t = pq.read_table(rep / "episodes.parquet").to_pylist()
        names = [x["name"] for x in m["models"]]
        if m.get("schema") != "hp.evaluate/1" or len(t) != len(names) * m["episodes"] or not (rep / "report.md").is_file():
            fail.append(f"{stage}: schema {m.get('schema')}, {len(t)} rows for {names} x {m['episodes']} episodes")
        if m["episodes_with_truth"] != m["episodes"]:
            fail.append(f"{stage}: {m['episodes_with_truth']} of {m['episodes']} test episodes have their truth")
        for axis in m["axes"]:
            if not all(axis in m["by_axis"][n] for n in names):
                fail.append(f"{stage}: axis {axis} missing from a model's row")
        for r in t:
            if r["model"] == "oracle" and (r["success"] is not True or r["l1"] != 0.0 or r["wrist_pos_mm"] != 0.0):
                fail.append(f"{stage}: the recorded actions do not score zero error and success: {r}")
        if "sweep" in m:
            series = m["sweep"]["series"]
            ckpts = [x["name"] for x in m["models"] if x["kind"] == "checkpoint"]
            pts = [p["model"] for f in series for p in f["points"]]
            if sorted(pts) != sorted(ckpts) or not all(isinstance(p["x"], int) for f in series for p in f["points"]):
                fail.append(f"{stage}: sweep points {pts} for checkpoints {ckpts}")
            if "plot-sweep-success" not in (rep / "report.html").read_text():
                fail.append(f"{stage}: report.html lacks the sweep plot")
        if "closed_loop" in m:
            cl = m["closed_loop"]["by_axis"]
            for x in m["models"]:
                n = cl.get(x["name"], {}).get("all", {}).get("rollouts")
                if n != m["episodes"]:
                    fail.append(f"{stage}: closed loop of {x['name']}: {n} rollouts for {m['episodes']} episodes")
            if "hold" in cl and cl["hold"]["all"]["successes"] != 0:
                fail.append(f"{stage}: holding still succeeded in the simulator: {cl['hold']['all']}")
            if "oracle" in cl and cl["oracle"]["all"]["successes"] == 0:
                fail.append(f"{stage}: the recorded actions never succeed in the simulator: {cl['oracle']['all']}")
        # A matrix instance's row carries its point, and its label says it.
        for x in m["models"]:
            if "@" in x["name"] and (not x.get("params") or "(" not in x.get("label", "")):
                fail.append(f"{stage}: matrix instance {x['name']} without its parameters: {x}")
    ve = build / "out/visualize-eval/recordings/index.json"
    if "visualize-eval" in stages:
        recs = json.loads(ve.read_text())["recordings"]
        if not recs or not all(r.get("predicted_models") and r.get("predicted_points") for r in recs):
            fail.append(f"visualize-eval: recordings without predicted chunks: {[r['file'] for r in recs]}")
        em = build / "out/evaluate/report/metrics.json"
        if em.is_file() and "closed_loop" in json.loads(em.read_text()):
            names = sorted(x["name"] for x in json.loads(em.read_text())["models"])
            if not all(sorted((r.get("rollouts") or {}).keys()) == names for r in recs):
                fail.append(f"visualize-eval: recordings without every model's rollout {names}: "
                            f"{[(r['file'], sorted((r.get('rollouts') or {}).keys())) for r in recs]}")
        if not (build / "out/evaluate/report/rollouts.parquet").is_file():
            fail.append("evaluate: no rollouts.parquet")
    vis = build / "out/visualize/recordings/index.json"
    if "visualize" in stages and "retarget-human" in stages and vis.is_file():
        recs = json.loads(vis.read_text())["recordings"]
        kinds = {("human" if r["embodiment"] == "human" else "robot") for r in recs if r.get("retargeted_to")}
        if kinds != {"human", "robot"}:
            fail.append(f"visualize drew a retargeted robot beside {sorted(kinds)}, expected a human and a robot episode")
    scanned = machine_paths(build, fail)
    if fail:
        print("check_run: FAIL:\n  " + "\n  ".join(fail))
        sys.exit(1)
    print(f"check_run: ok: {len(stages)} stages, no quarantines or failures, no machine paths in {scanned} output files")


def machine_paths(build: Path, fail: list) -> int:
    """No output holds a path of this machine: every file under out/ (through the store
    links; Rerun recordings aside, whose SDK writes its own metadata) and the lock file,
    as bytes, and for Parquet also every string column and the footer's key-values after
    decompression, must not contain the absolute project root, the build root or $HOME."""
    import os

    import pyarrow as pa
    import pyarrow.parquet as pq

    build = build.resolve()
    needles = {str(build), str(build.parent), str(Path.cwd().resolve())}
    home = os.path.expanduser("~")
    if home not in ("", "/", "~"):
        needles.add(home)
    needles = sorted(n.encode() for n in needles if len(n) > 1)
    files = [build / "pipeline.lock"]
    for d, _, fs in os.walk(build / "out", followlinks=True):
        files += [Path(d) / f for f in fs if not f.endswith(".rrd")]
    for f in files:
        data = f.read_bytes()
        texts = [data]
        if f.suffix == ".parquet":
            pf = pq.ParquetFile(f)
            kv = pf.metadata.metadata or {}
            texts += list(kv.keys()) + list(kv.values())
            t = pf.read()
            for name in t.column_names:
                col = t.column(name)
                if pa.types.is_string(col.type) or pa.types.is_large_string(col.type):
                    texts.append("\n".join(x for x in col.to_pylist() if x).encode())
        for n in needles:
            if any(n in x for x in texts):
                fail.append(f"{f.relative_to(build) if f.is_relative_to(build) else f}: holds the machine path {n.decode()}")
                break
    return len(files)


if __name__ == "__main__":
    main()
