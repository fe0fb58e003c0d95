"""Check the Rerun recordings written by the `visualize` stage (hp.visualize/1), as a user would read them.

DIR holds `index.json` (hp.visualize/1) and the `.rrd` files it lists. For every recording:
`rerun rrd verify` accepts it (footers included), the file header says the Rerun version the
index claims, it holds one recording store (application `hp-visualize`, recording id = episode
id), every entity of the layout exists with its archetype's component column, on the right
timeline (`frame` / `slow_frame`, plus `time`), with as many rows as the index says, and those
numbers are not taken on trust: `frames.parquet` and `images.parquet` of the episode dir are read
with pyarrow and must agree with the index. Per row: Scalars widths (6 or 3 per state field, 54 in
all), 5 fingertips, 25 hand joints, 5 bone strips, one JPEG blob per image; `time` equals the
episode's `t_ns`. The dataset recording: at least one `/stats/<group>`, 54-value mean/std bars,
a `/report` TextDocument. Prints one summary line per file and the .rrd bytes against the JPEG
bytes of images.parquet; exits 1 listing every failed check, 0 when all pass.

The reader is rerun-sdk's chunk API (`rerun.experimental.RrdReader(path).store()`): in 0.36 the
old `rr.dataframe` / `load_recording` API is gone and the dataframe reader
(`ChunkStore.reader`) needs datafusion, which this script does without.

    python3 -m venv target/py-rerun
    target/py-rerun/bin/pip install rerun-sdk==0.36.3 pyarrow numpy
    target/py-rerun/bin/python scripts/check_rrd.py build/out/visualize

The `rerun` CLI comes with the wheel (or set RERUN_CLI_PATH).
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import warnings
from collections import defaultdict
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import rerun as rr
from rerun.experimental import RrdReader

APP_ID = "hp-visualize"
SCHEMA = "hp.visualize/1"
STATE_FIELDS = [
    ("head_rot6d", 6),
    ("left_wrist_rot6d", 6),
    ("left_wrist_pos_m", 3),
    ("right_wrist_rot6d", 6),
    ("right_wrist_pos_m", 3),
] + [(f"{side}_{finger}_tip_pos_m", 3) for side in ("left", "right") for finger in ("thumb", "index", "middle", "ring", "pinky")]
assert sum(w for _, w in STATE_FIELDS) == 54
TIME_TOL_NS = 1_000  # `time` is seconds in the writer; allow float rounding


# --------------------------------------------------------------------------- reading


class Col:
    """What one (entity, component) holds: its non-null rows, chunk by chunk, with their index values."""

    def __init__(self) -> None:
        self.static_rows = 0
        self.segments: list[tuple[int, dict[str, np.ndarray]]] = []  # (rows, timeline -> int64 values)
        self.lengths: list[np.ndarray] = []  # instances per row
        self.inner: list[np.ndarray] = []  # list<list<..>>: per instance (points per strip / bytes per blob)
        self.jpeg_soi: list[np.ndarray] = []  # blobs: starts with FF D8
        self.strings: set[str] = set()  # utf8 components (media types): values seen
        self.last_static = None  # latest static value (python)
        self.last_temporal = None  # latest temporal value (python), only when asked for

    @staticmethod
    def cat(xs: list[np.ndarray]) -> np.ndarray:
        return np.concatenate(xs) if xs else np.zeros(0, np.int64)

    @property
    def temporal_rows(self) -> int:
        return sum(n for n, _ in self.segments)

    def idx(self, timeline: str) -> np.ndarray:
        """Values on `timeline` of every temporal row, -1 where the row is not on it."""
        return self.cat([ix.get(timeline, np.full(n, -1, np.int64)) for n, ix in self.segments])


def _index_values(arr: pa.Array) -> np.ndarray:
    """Index column (int64 sequence, duration[ns] or timestamp[ns]) as int64 with nulls = -1."""
    if pa.types.is_timestamp(arr.type) or pa.types.is_duration(arr.type):
        arr = arr.cast(pa.int64())
    return arr.fill_null(-1).to_numpy(zero_copy_only=False).astype(np.int64)


def read_store(path: Path, keep_values: bool = False):
    """Returns (store entry, schema, {entity: {component: Col}}, timeline types, chunk count, notes)."""
    notes = []
    with warnings.catch_warnings():  # a file without footer is reported below (and by verify)
        warnings.simplefilter("ignore")
        reader = RrdReader(path)
    recs = reader.recordings()
    try:
        store = reader.store()  # needs the RRD footer/manifest
        chunks = store.stream()
        schema = store.schema()
    except Exception as e:  # legacy file without footer: stream it all
        notes.append(f"no manifest ({e}); streamed")
        store = reader.stream().collect()
        chunks = store.stream()
        schema = store.schema()
    data: dict[str, dict[str, Col]] = defaultdict(lambda: defaultdict(Col))
    tl_types: dict[str, str] = {}
    n_chunks = 0
    for ch in chunks:
        n_chunks += 1
        rb = ch.to_record_batch()
        ent = ch.entity_path
        idx_cols = {}
        for f in rb.schema:
            md = f.metadata or {}
            if md.get(b"rerun:kind") == b"index":
                tl_types[f.name] = str(f.type)
                idx_cols[f.name] = _index_values(rb.column(f.name))
        for f in rb.schema:
            md = f.metadata or {}
            if md.get(b"rerun:kind") != b"data":
                continue
            comp = md.get(b"rerun:component", f.name.encode()).decode()
            arr = rb.column(f.name)
            valid = ~np.asarray(arr.is_null().to_numpy(zero_copy_only=False), dtype=bool)
            c = data[ent][comp]
            if ch.is_static:
                c.static_rows += int(valid.sum())
                if valid.any():
                    c.last_static = arr[int(np.nonzero(valid)[0][-1])].as_py()
                    if comp.endswith(":media_type"):
                        c.strings.update(c.last_static or [])
                continue
            sub = arr.filter(pa.array(valid))
            if keep_values and len(sub):
                c.last_temporal = sub[len(sub) - 1].as_py()
            c.segments.append((len(sub), {tl: vals[valid] for tl, vals in idx_cols.items()}))
            c.lengths.append(pc.list_value_length(sub).fill_null(0).to_numpy(zero_copy_only=False).astype(np.int64))
            if pa.types.is_list(sub.type) and pa.types.is_list(sub.type.value_type):
                inner = pc.list_flatten(sub)  # one entry per instance (strip / blob)
                c.inner.append(pc.list_value_length(inner).fill_null(0).to_numpy(zero_copy_only=False).astype(np.int64))
                if comp.endswith(":blob") and len(inner):
                    offs = np.asarray(inner.offsets)
                    vals = np.asarray(inner.values)
                    lens = offs[1:] - offs[:-1]
                    ok = np.zeros(len(inner), bool)
                    has2 = lens >= 2
                    ok[has2] = (vals[offs[:-1][has2]] == 0xFF) & (vals[offs[:-1][has2] + 1] == 0xD8)
                    c.jpeg_soi.append(ok)
            elif pa.types.is_list(sub.type) and pa.types.is_string(sub.type.value_type) and comp.endswith(":media_type"):
                c.strings.update(v for v in pc.unique(pc.list_flatten(sub)).to_pylist() if v is not None)
    return recs, schema, data, tl_types, n_chunks, notes


def file_version(path: Path) -> str | None:
    """The writer's Rerun version from the RRD header: b'RRF2' + [major, minor, patch, meta]."""
    with open(path, "rb") as fh:
        head = fh.read(8)
    if len(head) < 8 or head[:4] != b"RRF2":
        return None
    return f"{head[4]}.{head[5]}.{head[6]}"


def rerun_cli() -> str | None:
    if os.environ.get("RERUN_CLI_PATH"):
        return os.environ["RERUN_CLI_PATH"]
    try:
        import rerun_cli  # noqa: PLC0415  (ships in the wheel, next to the rerun package)

        p = Path(rerun_cli.__file__).parent / "rerun"
        if p.exists():
            return str(p)
    except ImportError:
        pass
    # `python -m rerun_cli` drops the exit status; the console script keeps it.
    cand = Path(sys.executable).parent / "rerun"
    return str(cand) if cand.exists() else shutil.which("rerun")


def verify(paths: list[Path]) -> dict[Path, str | None]:
    """`rerun rrd verify` per file: None when it passes, else its message."""
    exe = rerun_cli()
    if exe is None:
        return {p: "the `rerun` CLI was not found (install rerun-sdk or set RERUN_CLI_PATH)" for p in paths}
    out = {}

    def run(ps: list[Path]) -> subprocess.CompletedProcess:
        return subprocess.run([exe, "rrd", "verify", *map(str, ps)], capture_output=True, text=True)

    r = run(paths)
    if r.returncode == 0:
        return {p: None for p in paths}
    for p in paths:  # find which
        r = run([p])
        msg = (r.stderr.strip() or r.stdout.strip()).splitlines()
        out[p] = None if r.returncode == 0 else "rerun rrd verify: " + " | ".join(msg[-3:])
    return out


# --------------------------------------------------------------------------- checks


class Checker:
    def __init__(self, name: str) -> None:
        self.name = name
        self.failures: list[str] = []
        self.warnings: list[str] = []

    def fail(self, msg: str) -> None:
        self.failures.append(f"{self.name}: {msg}")

    def warn(self, msg: str) -> None:
        self.warnings.append(f"{self.name}: {msg}")

    def expect(self, cond: bool, msg: str) -> bool:
        if not cond:
            self.fail(msg)
        return bool(cond)


def component(ck: Checker, data, ent: str, comp: str) -> Col | None:
    if ent not in data:
        ck.fail(f"missing entity {ent} (expected {comp})")
        return None
    if comp not in data[ent]:
        ck.fail(f"{ent}: no column {comp} (has {sorted(data[ent])})")
        return None
    return data[ent][comp]


def check_rows(
    ck: Checker,
    data,
    ent: str,
    comp: str,
    timeline: str,
    n: int,
    *,
    per_row: int | None = None,
    inner: int | None = None,
    exact_index: bool = True,
    t_ns: np.ndarray | None = None,
    index_values: list[int] | None = None,
    index_bound: int | None = None,
) -> Col | None:
    """`n` temporal rows of `comp` on `timeline` (+ `time`); index 0..n-1 when exact_index."""
    c = component(ck, data, ent, comp)
    if c is None:
        return None
    if c.static_rows:
        ck.fail(f"{ent}: {comp} has {c.static_rows} static row(s) (static data shadows the temporal rows)")
    idx = c.idx(timeline)
    on = idx >= 0
    rows = int(on.sum())
    if c.temporal_rows != rows:
        ck.fail(f"{ent}: {c.temporal_rows - rows} row(s) of {comp} are not on timeline `{timeline}`")
    ck.expect(rows == n, f"{ent}: {rows} rows of {comp} on `{timeline}`, expected {n}")
    vals = idx[on]
    aligned = exact_index and rows == n and np.array_equal(np.sort(vals), np.arange(n))
    if exact_index and rows and not aligned:
        uniq = np.unique(vals)
        missing = int(n - np.isin(np.arange(n), uniq).sum())
        ck.fail(f"{ent}: `{timeline}` values are not 0..{n - 1} ({len(vals) - len(uniq)} duplicate(s), {missing} missing, range {vals.min()}..{vals.max()})")
    if index_values is not None and rows == n and not np.array_equal(np.sort(vals), np.sort(np.asarray(index_values, np.int64))):
        ck.fail(f"{ent}: rows at `{timeline}` {sorted(vals.tolist())[:8]}..., expected {sorted(index_values)[:8]}...")
    if index_bound is not None and len(vals):
        ck.expect(vals.max() < index_bound, f"{ent}: `{timeline}` {vals.max()} beyond the last frame {index_bound - 1}")
        ck.expect(len(np.unique(vals)) == len(vals), f"{ent}: several rows at the same `{timeline}`")
    time = c.idx("time")
    if ck.expect(bool((time[on] >= 0).all()), f"{ent}: {int((time[on] < 0).sum())} row(s) without `time`"):
        if t_ns is not None and aligned:
            order = np.argsort(vals, kind="stable")
            d = np.abs(time[on][order] - t_ns[: len(order)])
            ck.expect(
                bool((d <= TIME_TOL_NS).all()),
                f"{ent}: `time` differs from frames.parquet t_ns by up to {int(d.max())} ns (first at frame {int(np.argmax(d > TIME_TOL_NS))})",
            )
        elif t_ns is None and timeline == "slow_frame" and rows:
            order = np.argsort(vals, kind="stable")
            ck.expect(bool((np.diff(time[on][order]) >= 0).all()), f"{ent}: `time` goes backwards along `{timeline}`")
    lens = c.cat(c.lengths)
    if per_row is not None and len(lens):
        bad = lens != per_row
        ck.expect(not bad.any(), f"{ent}: {comp} has {sorted(set(lens[bad].tolist()))} instances in {int(bad.sum())} row(s), expected {per_row}")
    if inner is not None and len(lens):
        sub = c.cat(c.inner)
        ck.expect(bool((sub >= inner).all()), f"{ent}: {comp} has an entry shorter than {inner}")
    return c


def episode_object(root: Path, digest: str) -> Path | None:
    """`<store>/objects/<d[:2]>/<d>` for the store holding `root` (a committed output)."""
    if len(digest) != 64 or any(c not in "0123456789abcdef" for c in digest):
        return None
    for parent in root.resolve().parents:
        if parent.name == "objects":
            p = parent / digest[:2] / digest
            return p if p.is_dir() else None
    return None


def check_episode(ck: Checker, root: Path, rec: dict, summary: list[str], byte_rows: list[tuple]) -> None:
    path = root / rec["file"]
    n = rec.get("frames")
    n_img = rec.get("images")
    # The episode by its content digest in the store the recordings live in (the index
    # holds no path of the machine).
    ep = episode_object(root, rec.get("episode_digest", ""))
    if ep is None:
        ck.fail(f"{rec['file']}: episode_digest {rec.get('episode_digest')!r} is not an object of the store beside {root}")
        ep = root
    # --- the index against the canonical episode
    t_ns = None
    jpeg_bytes = 0
    stereo = False
    try:
        ft = pq.read_table(ep / "frames.parquet", columns=["t_ns"])
        t_ns = ft.column("t_ns").to_numpy().astype(np.int64)
        ck.expect(ft.num_rows == n, f"index frames={n} but {ep}/frames.parquet has {ft.num_rows} rows")
    except Exception as e:
        ck.fail(f"cannot read {ep}/frames.parquet: {e}")
    try:
        pf = pq.ParquetFile(ep / "images.parquet", pre_buffer=False)
        n_rows = pf.metadata.num_rows
        ck.expect(n_rows == n_img, f"index images={n_img} but {ep}/images.parquet has {n_rows} rows")
        cols = [c for c in ("left", "right") if c in pf.schema_arrow.names]
        for batch in pf.iter_batches(batch_size=64, columns=cols):  # a row group at a time
            for cam in cols:
                jpeg_bytes += int(pc.sum(pc.binary_length(batch.column(cam))).as_py() or 0)
                stereo |= cam == "right" and batch.column(cam).null_count < batch.num_rows
    except Exception as e:
        ck.fail(f"cannot read {ep}/images.parquet: {e}")
    if (ep / "episode.json").exists():
        meta = json.loads((ep / "episode.json").read_text())
        ck.expect(meta.get("id") == rec["episode"], f"episode.json id {meta.get('id')!r} != index episode {rec['episode']!r}")
        ck.expect(meta.get("embodiment") == rec["embodiment"], f"episode.json embodiment {meta.get('embodiment')!r} != index {rec['embodiment']!r}")
    if not path.exists():
        ck.fail(f"{path} does not exist")
        return
    rrd_bytes = path.stat().st_size
    byte_rows.append((rec["file"], rrd_bytes, jpeg_bytes))
    if t_ns is not None and len(t_ns) != n:
        t_ns = None  # already reported; compare rows with the index only
    # --- the recording
    try:
        recs, schema, data, tl_types, n_chunks, notes = read_store(path)
    except Exception as e:
        ck.fail(f"cannot read with rerun {rr.__version__}: {e}")
        return
    for note in notes:
        ck.warn(note)
    if ck.expect(len(recs) == 1, f"{len(recs)} recording stores in the file, expected 1"):
        ck.expect(recs[0].application_id == APP_ID, f"application id {recs[0].application_id!r}, expected {APP_ID!r}")
        ck.expect(recs[0].recording_id == rec["episode"], f"recording id {recs[0].recording_id!r}, expected {rec['episode']!r}")
    timelines = {c.name for c in schema.index_columns()}
    need_tl = {"frame", "time"} | ({"slow_frame"} if rec.get("slowed_frames") is not None else set())
    ck.expect(need_tl <= timelines, f"timelines {sorted(timelines)}, missing {sorted(need_tl - timelines)}")
    for tl, want in (("frame", "int64"), ("slow_frame", "int64"), ("time", "duration[ns]")):
        if tl in tl_types:
            ck.expect(tl_types[tl] == want, f"timeline `{tl}` is {tl_types[tl]}, expected {want} ({'sequence' if want == 'int64' else 'duration'})")

    expected = set()

    def rows(ent, comp, tl, count, **kw):
        expected.add(ent)
        return check_rows(ck, data, ent, comp, tl, count, **kw)

    # /world: static view coordinates
    expected.add("/world")
    vc = component(ck, data, "/world", "ViewCoordinates:xyz")
    if vc is not None:
        if ck.expect(vc.static_rows >= 1, "/world: ViewCoordinates is not static"):
            want = rr.components.ViewCoordinatesBatch(rr.ViewCoordinates.RIGHT_HAND_Z_UP).as_arrow_array().to_pylist()  # [[3, 5, 1]] = RFU
            got = vc.last_static
            ck.expect(got == want, f"/world: ViewCoordinates {got}, expected RIGHT_HAND_Z_UP {want}")
    for e in ("head", "left_wrist", "right_wrist"):
        rows(f"/world/{e}", "Transform3D:translation", "frame", n, per_row=1, t_ns=t_ns)
    for s in ("left", "right"):
        rows(f"/world/{s}_wrist/fingertips", "Points3D:positions", "frame", n, per_row=5, t_ns=t_ns)
    hand = [f"/world/{s}_wrist/hand/{k}" for s in ("left", "right") for k in ("joints", "bones")]
    if rec.get("hand_keypoints"):
        for s in ("left", "right"):
            rows(f"/world/{s}_wrist/hand/joints", "Points3D:positions", "frame", n, per_row=25, t_ns=t_ns)
            rows(f"/world/{s}_wrist/hand/bones", "LineStrips3D:strips", "frame", n, per_row=5, inner=2, t_ns=t_ns)
    else:
        for e in hand:
            ck.expect(e not in data, f"{e} present but the index says hand_keypoints=false")
    if rec.get("robot_skeleton"):
        c = rows("/world/robot/skeleton", "LineStrips3D:strips", "frame", n, inner=2, t_ns=t_ns)
        if c is not None and len(c.cat(c.lengths)):
            ck.expect(bool((c.cat(c.lengths) >= 1).all()), "/world/robot/skeleton: a row without strips")
    else:
        ck.expect("/world/robot/skeleton" not in data, "/world/robot/skeleton present but the index says robot_skeleton=false")
    if rec.get("retargeted_to"):
        # The retargeted robot beside the episode: skeleton, wrists, tips, errors per frame.
        c = rows("/world/retarget/skeleton", "LineStrips3D:strips", "frame", n, inner=2, t_ns=t_ns)
        if c is not None and len(c.cat(c.lengths)):
            ck.expect(bool((c.cat(c.lengths) >= 1).all()), "/world/retarget/skeleton: a row without strips")
        for s in ("left", "right"):
            rows(f"/world/retarget/{s}_wrist", "Transform3D:translation", "frame", n, per_row=1, t_ns=t_ns)
            rows(f"/world/retarget/{s}_wrist/fingertips", "Points3D:positions", "frame", n, per_row=5, t_ns=t_ns)
            for k in ("pos_err_mm", "rot_err_deg"):
                rows(f"/retarget/{s}/{k}", "Scalars:scalars", "frame", n, per_row=1, t_ns=t_ns)
    else:
        extra = sorted(e for e in data if e.startswith(("/world/retarget", "/retarget/")))
        ck.expect(not extra, f"{extra[:3]} present but the index says retargeted_to=null")
    models = rec.get("predicted_models") or []
    if models:
        # evaluate's chunks at their replanning frames: one path per model, side and point.
        for s in ("left", "right"):
            rows(f"/world/recorded/{s}_wrist_future", "LineStrips3D:strips", "frame", int(rec["recorded_points"]), per_row=1, exact_index=False, index_bound=n)
            for md in models:
                pts = int(rec["predicted_points"][md])
                rows(f"/world/predicted/{md}/{s}_wrist", "LineStrips3D:strips", "frame", pts, per_row=1, exact_index=False, index_bound=n)
    else:
        extra = sorted(e for e in data if e.startswith(("/world/predicted", "/world/recorded")))
        ck.expect(not extra, f"{extra[:3]} present but the index lists no predicted_models")
    # evaluate's recorded closed-loop rollouts: per model the robot, object and held hand
    # every step, the plans and head-camera images at the replanning steps, the outcome.
    rolled = rec.get("rollouts") or {}
    for md, r in sorted(rolled.items()):
        steps = int(r["steps"])
        c = rows(f"/world/rollout/{md}/skeleton", "LineStrips3D:strips", "rollout_step", steps, inner=2)
        if c is not None and len(c.cat(c.lengths)):
            ck.expect(bool((c.cat(c.lengths) >= 1).all()), f"/world/rollout/{md}/skeleton: a row without strips")
        rows(f"/world/rollout/{md}/object", "Points3D:positions", "rollout_step", steps, per_row=1)
        rows(f"/rollout/{md}/held", "Scalars:scalars", "rollout_step", steps, per_row=1)
        if int(r["plans"]):
            for s in ("left", "right"):
                rows(f"/world/rollout/{md}/plan/{s}_wrist", "LineStrips3D:strips", "rollout_step", int(r["plans"]), per_row=1, exact_index=False, index_bound=steps)
        ck.expect(int(r["images"]) >= 1, f"rollout {md}: no head-camera image")
        ic = rows(f"/rollout/{md}/camera", "EncodedImage:blob", "rollout_step", int(r["images"]), per_row=1, exact_index=False, index_bound=steps)
        if ic is not None:
            ck.expect(bool(ic.cat(ic.jpeg_soi).astype(bool).all()), f"/rollout/{md}/camera: a blob that is not a JPEG")
        oc = component(ck, data, f"/rollout/{md}/outcome", "TextLog:text")
        expected.add(f"/rollout/{md}/outcome")
        if oc is not None:
            ck.expect(oc.temporal_rows == 1, f"/rollout/{md}/outcome: {oc.temporal_rows} rows, expected 1")
    if not rolled:
        extra = sorted(e for e in data if e.startswith(("/world/rollout", "/rollout/")))
        ck.expect(not extra, f"{extra[:3]} present but the index lists no rollouts")
    cams = ["left", "right"] if stereo else ["left"]
    blob_bytes = 0

    def image_rows(ent, count, **kw):
        nonlocal blob_bytes
        c = rows(ent, "EncodedImage:blob", "frame", count, per_row=1, exact_index=False, **kw)
        if c is None:
            return
        soi = c.cat(c.jpeg_soi).astype(bool)
        ck.expect(bool(soi.all()), f"{ent}: {int((~soi).sum())} blob(s) do not start with the JPEG marker FF D8")
        mt = data[ent].get("EncodedImage:media_type")
        if ck.expect(mt is not None, f"{ent}: no EncodedImage:media_type"):
            ck.expect(mt.strings == {"image/jpeg"}, f"{ent}: media type {sorted(mt.strings)}, expected image/jpeg")
        return c

    for cam in cams:
        if not n_img and f"/cameras/{cam}" not in data:
            continue  # no images: nothing to log
        c = image_rows(f"/cameras/{cam}", n_img, index_bound=n)
        if c is not None:
            blob_bytes += int(c.cat(c.inner).sum())
    if not stereo:
        ck.expect("/cameras/right" not in data, "/cameras/right present but images.parquet has no right camera")
    for f, w in STATE_FIELDS:
        rows(f"/state/{f}", "Scalars:scalars", "frame", n, per_row=w, t_ns=t_ns)
    m = rec.get("slowed_frames")
    if m is not None:
        for f, w in STATE_FIELDS:
            rows(f"/slowed/state/{f}", "Scalars:scalars", "slow_frame", m, per_row=w)
    else:
        extra = sorted(e for e in data if e.startswith("/slowed/"))
        ck.expect(not extra, f"{extra[:3]} present but the index says slowed_frames=null")
    aug = list(rec.get("augment_frames") or [])
    k_n = int(rec.get("variants") or 0)
    for k in range(k_n):
        for cam in cams:
            image_rows(f"/augment/v{k}/{cam}", len(aug), index_values=aug, index_bound=n)
    if aug and not k_n:
        ck.fail(f"augment_frames {aug[:4]} but variants={k_n}")
    for e in sorted(data):
        if e.startswith("/augment/") and e not in expected:
            ck.fail(f"{e} present but the index says variants={k_n}, stereo={stereo}")
    others = sorted(e for e in data if e not in expected and not e.startswith(("/__properties", "/augment/", "/slowed/")))
    others = [e for e in others if not (e in hand or e == "/world/robot/skeleton" or e == "/cameras/right")]
    if others:
        ck.warn(f"entities outside the layout: {others[:6]}{' ...' if len(others) > 6 else ''}")
    version = file_version(path)
    ck.expect(version is not None, "not an RRD file (no RRF2 header)")
    pred = (" predicted=" + ",".join(f"{md}x{rec['predicted_points'][md]}" for md in models)) if models else ""
    if rolled:
        pred += " rollouts=" + ",".join(f"{md}:{r['outcome']}x{r['steps']}" for md, r in sorted(rolled.items()))
    summary.append(
        f"{rec['file']:<28} {rec['embodiment']:<14} frames={n} images={n_img}{' stereo' if stereo else ''}"
        f"{' hand' if rec.get('hand_keypoints') else ''}{' robot' if rec.get('robot_skeleton') else ''}"
        f"{' retargeted->' + str(rec['retargeted_to']) if rec.get('retargeted_to') else ''}"
        f"{pred}"
        f"{f' slowed={m}' if m is not None else ''}{f' augment={len(aug)}x{k_n}' if k_n else ''}"
        f"  entities={len([e for e in data if not e.startswith('/__properties')])} chunks={n_chunks} v{version}"
        f"  camera blobs {'-' if not n_img else '= source JPEG bytes' if blob_bytes == jpeg_bytes else f'{human(blob_bytes)} (source {human(jpeg_bytes)}: re-encoded?)'}"
    )


def tensor_len(v) -> tuple[list[int], list] | None:
    """A BarChart:values / Tensor:data row (list of one TensorData struct) -> (shape, buffer)."""
    if not v:
        return None
    t = v[0] if isinstance(v, list) else v
    return list(t["shape"]), list(t["buffer"] or [])


def check_dataset(ck: Checker, path: Path, summary: list[str], byte_rows: list[tuple]) -> None:
    if not path.exists():
        ck.fail(f"{path} does not exist")
        return
    byte_rows.append((path.name, path.stat().st_size, 0))
    try:
        # dataset entities are small: keep their latest values
        recs, schema, data, _, n_chunks, notes = read_store(path, keep_values=True)
    except Exception as e:
        ck.fail(f"cannot read with rerun {rr.__version__}: {e}")
        return
    for note in notes:
        ck.warn(note)
    if ck.expect(len(recs) == 1, f"{len(recs)} recording stores in the file, expected 1"):
        ck.expect(recs[0].application_id == APP_ID, f"application id {recs[0].application_id!r}, expected {APP_ID!r}")
        ck.expect(recs[0].recording_id == "dataset", f"recording id {recs[0].recording_id!r}, expected 'dataset'")

    def latest(ent, comp):
        c = data.get(ent, {}).get(comp)
        if c is None:
            return None
        return c.last_static if c.last_static is not None else c.last_temporal

    groups = sorted({e.split("/")[2] for e in data if e.startswith("/stats/") and e.count("/") >= 4})
    ck.expect(bool(groups), "no /stats/<group> entities")
    for g in groups:
        for kind in ("state", "action"):
            for stat in ("mean", "std"):
                ent = f"/stats/{g}/{kind}/{stat}"
                if ent not in data:
                    ck.fail(f"missing entity {ent}")
                    continue
                t = tensor_len(latest(ent, "BarChart:values"))
                if not ck.expect(t is not None, f"{ent}: no BarChart:values (has {sorted(data[ent])})"):
                    continue
                shape, buf = t
                if ck.expect(len(buf) == 54 and int(np.prod(shape)) == 54, f"{ent}: {len(buf)} bar values (shape {shape}), expected 54"):
                    a = np.asarray(buf, float)
                    fin = np.isfinite(a)
                    ck.expect(bool(fin.all()), f"{ent}: {int((~fin).sum())} non-finite value(s)")
                    if stat == "std":
                        ck.expect(bool((a[fin] >= 0).all()), f"{ent}: negative std")
        hists = [e for e in data if e.startswith(f"/stats/{g}/") and "/hist/" in e]
        for e in hists:
            t = tensor_len(latest(e, "BarChart:values"))
            ck.expect(t is not None and len(t[1]) > 0, f"{e}: no BarChart values")
    for e in sorted(x for x in data if x.startswith("/coverage/")):
        tv = tensor_len(latest(e, "Tensor:data"))
        bv = tensor_len(latest(e, "BarChart:values"))
        ok = (tv is not None and tv[0] == [3, 3]) or (bv is not None and len(bv[1]) == 9)
        ck.expect(ok, f"{e}: expected a 3x3 Tensor or a 9-bar BarChart (tensor {tv and tv[0]}, bars {bv and len(bv[1])})")
    labels = sorted(x for x in data if x.startswith("/labels/"))
    for e in labels:
        ck.expect(tensor_len(latest(e, "BarChart:values")) is not None, f"{e}: no BarChart:values")
    text = latest("/report", "TextDocument:text")
    ck.expect(bool(text) and bool(text[0].strip()), "/report: no TextDocument:text" if "/report" not in data or not text else "/report: empty text")
    summary.append(
        f"{path.name:<28} groups={','.join(groups) or '-'} coverage={len([e for e in data if e.startswith('/coverage/')])}"
        f" labels={len(labels)} report={'yes' if text else 'no'} chunks={n_chunks} v{file_version(path)}"
    )


def collapse(failures: list[str]) -> list[str]:
    """'file: /entity: what' repeated over entities -> one line naming the entities."""
    groups: dict[tuple[str, str], list[str]] = {}
    for f in failures:
        m = re.match(r"^(\S+): (/[^\s:]*): (.*)$", f)
        key = (m[1], m[3]) if m else (f, "")
        groups.setdefault(key, []).append(m[2] if m else "")
    out = []
    for (head, what), ents in groups.items():
        if not what:
            out.append(head)
        elif len(ents) == 1:
            out.append(f"{head}: {ents[0]}: {what}")
        else:
            out.append(f"{head}: {what}  [{len(ents)} entities: {', '.join(ents[:3])}{', ...' if len(ents) > 3 else ''}]")
    return out


def human(b: int) -> str:
    for unit in ("B", "KiB", "MiB", "GiB"):
        if b < 1024 or unit == "GiB":
            return f"{b:.0f} {unit}" if unit == "B" else f"{b:.1f} {unit}"
        b /= 1024
    return str(b)


def main() -> int:
    if len(sys.argv) != 2 or sys.argv[1] in ("-h", "--help"):
        print(__doc__)
        return 2
    root = Path(sys.argv[1])
    top = Checker("index.json")
    try:
        index = json.loads((root / "index.json").read_text())
    except Exception as e:
        print(f"check_rrd: FAIL: cannot read {root / 'index.json'}: {e}")
        return 1
    top.expect(index.get("schema") == SCHEMA, f"schema {index.get('schema')!r}, expected {SCHEMA!r}")
    top.expect(index.get("rerun") == rr.__version__, f"rerun {index.get('rerun')!r}, this reader is rerun-sdk {rr.__version__}")
    recs = index.get("recordings") or []
    top.expect(bool(recs) or bool(index.get("dataset")), "no recordings and no dataset")
    ids = [r.get("episode") for r in recs]
    top.expect(len(set(ids)) == len(ids), "duplicate episodes in recordings")
    files = [root / r["file"] for r in recs] + ([root / index["dataset"]] if index.get("dataset") else [])
    listed = {p.name for p in files}
    stray = sorted(p.name for p in root.glob("*.rrd") if p.name not in listed)
    if stray:
        top.warn(f".rrd files not in the index: {stray[:5]}")
    checkers = [top]
    summary: list[str] = []
    byte_rows: list[tuple] = []
    existing = [p for p in files if p.exists()]
    verified = verify(existing) if existing else {}
    for rec in recs:
        ck = Checker(rec.get("file", "?"))
        checkers.append(ck)
        for key in ("file", "episode", "episode_digest", "embodiment", "frames", "images"):
            if key not in rec:
                ck.fail(f"index entry lacks {key!r}")
        if ck.failures:
            continue
        ck.expect(rec["file"] == f"{rec['episode']}.rrd", f"file name is not <episode>.rrd ({rec['episode']})")
        p = root / rec["file"]
        if verified.get(p):
            ck.fail(verified[p])
        v = file_version(p) if p.exists() else None
        if v is not None:
            ck.expect(v == index.get("rerun"), f"written by Rerun {v}, the index says {index.get('rerun')}")
        check_episode(ck, root, rec, summary, byte_rows)
    if index.get("dataset"):
        ck = Checker(index["dataset"])
        checkers.append(ck)
        p = root / index["dataset"]
        if verified.get(p):
            ck.fail(verified[p])
        check_dataset(ck, p, summary, byte_rows)
    print(f"check_rrd: {root} (rerun-sdk {rr.__version__})")
    for line in summary:
        print("  " + line)
    print("  bytes: rrd vs JPEG in images.parquet (left+right)")
    tot_r = tot_j = 0
    for name, rb, jb in byte_rows:
        if name != index.get("dataset"):
            tot_r += rb
            tot_j += jb
            ratio = f"{rb / jb:.2f}x" if jb else "-"
            print(f"    {name:<28} rrd {human(rb):>10}  jpeg {human(jb):>10}  ratio {ratio}")
        else:
            print(f"    {name:<28} rrd {human(rb):>10}")
    print(f"    {'episodes total':<28} rrd {human(tot_r):>10}  jpeg {human(tot_j):>10}  ratio {f'{tot_r / tot_j:.2f}x' if tot_j else '-'}")
    warnings = [w for c in checkers for w in c.warnings]
    for w in warnings:
        print(f"  warning: {w}")
    failures = [f for c in checkers for f in c.failures]
    if failures:
        print(f"check_rrd: FAIL: {len(failures)} failed check(s)")
        for f in collapse(failures):
            print(f"  - {f}")
        return 1
    print(f"check_rrd: OK: {len(recs)} recording(s){' + dataset' if index.get('dataset') else ''}")
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except BrokenPipeError:  # | head
        sys.exit(1)
