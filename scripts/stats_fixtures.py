#!/usr/bin/env python3
"""Independent-oracle normalisation-statistics fixtures for the 54-D unified space.

numpy (independent of the Rust code) reads the five PH2D fixture episodes
``tests/data/ph2d/*/processed_episode_*.hdf5`` (written by scripts/ph2d_fixtures.py), cuts the
54 unified dimensions out of the 128-D ``action`` and ``observation.state`` vectors, and writes
per-dimension statistics to ``tests/data/stats/numpy.json``, so that Python-free Rust tests can
check the pipeline's statistics stage against them.

How to rerun (Python 3.11; PyPI only, no other network access needed)::

    python3 -m venv /tmp/venv-h5 && /tmp/venv-h5/bin/pip install h5py numpy
    cd <repo root>
    /tmp/venv-h5/bin/python scripts/stats_fixtures.py                # writes tests/data/stats/numpy.json, then verifies it
    /tmp/venv-h5/bin/python scripts/stats_fixtures.py --out DIR      # write DIR/numpy.json instead (determinism check)
    /tmp/venv-h5/bin/python scripts/stats_fixtures.py --verify-only  # only reload and check tests/data/stats/numpy.json

Versions used for the committed file: numpy 2.4.6, h5py 3.16.0, CPython 3.11.7.

Determinism: no randomness, no wall clock, no absolute paths. Inputs are taken in sorted
relative-path order (this order fixes the row order of the concatenation, which can change the
last bits of np.mean's pairwise sum). Two runs give byte-identical JSON; ``--out`` exists to
check that (``cmp tests/data/stats/numpy.json DIR/numpy.json``).

Sources
-------
* /work/shared/reference/hat-reference.md §2.3: the 128-D index table (head rot6d 3:9, L tips
  13:28, R wrist pos 30:33, R wrist rot6d 33:39, R tips 43:58, L wrist pos 80:83, L wrist rot6d
  83:89); §2.2: embodiment strings, "any string containing 'human' counts as human"; §3.2: the
  authors' normalisation (mean, torch's default ``Tensor.std`` = Bessel-corrected N-1,
  ``std = clip(std, 1e-2, inf)``), computed over all frames of all episodes, concatenated.
* The 54-D layout and the 128-D slot of each of the 54 dims are parsed from
  ``libs/hp-core/src/layout.rs`` (``FIELDS``: ``offset``, ``len``, ``hat128_offset``). They are
  cross-checked (the script fails on any difference) against the layout given in the brief
  (EXPECTED_LAYOUT below), against ``schemas/hp.unified-space.v1.json`` and against the 128-D
  ranges of reference §2.3 (REFERENCE_128 below). 54-D dim ``offset + i`` of a field is 128-D
  slot ``hat128_offset + i``.

Statistics (per group, per key in {"state" = observation.state, "action"}, per 54-D dim)
---------------------------------------------------------------------------------------
Rows of all episodes of the group are concatenated (sorted path order) and cast float32 ->
float64 (exact) before anything is computed:

* ``count``: number of values (= frames of the group, the same for every dim).
* ``mean``: ``np.mean(x)`` in float64 (numpy's pairwise summation).
* ``std_n1``: ``np.std(x, ddof=1)`` (two-pass: mean first, then sum of squared deviations / (N-1)).
* ``std_clipped``: ``max(std_n1, 1e-2)``. (The authors then divide by ``std + 1e-6``; that
  epsilon is not included here.)
* ``min``, ``max``: exact float32 values.
* ``q01, q10, q50, q90, q99``: ``np.quantile(x, q, method="inverted_cdf")`` with q the Python
  floats 0.01, 0.1, 0.5, 0.9, 0.99: the sorted value of 1-based rank ``k = ceil(fl(N*q))``
  (fl = the float64 product, clamped to [1, N]); always one of the stored float32 values, no
  interpolation. ``groups.<g>.quantile_rank`` records k. Note: for N = 110 ("all"), N*q is an
  exact integer for q = 0.1 and 0.9 in decimal, and fl(110*0.1) = 11.0, fl(110*0.9) = 99.0,
  so the ranks are 11 and 99 (the decimal answer). An implementation comparing rationals with
  the exact binary value of the float q (0.1 is slightly above 1/10, 0.9 slightly above 9/10)
  would get 12 and 100 instead. ``ceil(n as f64 * q)`` in Rust reproduces numpy.

Groups
------
* ``human``: episodes whose ``embodiment`` attribute contains "human" (human_zed, human_avp).
* ``robot``: all other episodes (h1_inspire, h1_2_inspire_cmu), pooled together.
* ``all``: every episode.
* ``by_embodiment`` (extra, top level, same structure): one group per exact embodiment string,
  which is how the authors actually normalise (§3.2: per embodiment string,
  SAME_NORMALIZATION = False).

Data caveats (they are properties of the fixtures, reproduced faithfully, not corrected):
* Human ``observation.state`` has the head slots 0:9 zeroed (§2.2), so the 6 head_rot6d state
  dims are exactly 0 for human episodes: std_n1 = 0, std_clipped = 0.01.
* The h1_2_inspire_cmu episode (402-*) stores raw qpos in state slots 100:126, so all 54
  state dims are 0 for its 16 frames; the pooled "robot"/"all" state statistics mix those zero
  rows with the FK-derived states of the h1_inspire episodes (302-*).

Output
------
``{"generator", "numpy_version", "h5py_version", "python_version", "conventions", "inputs":
[{"path", "embodiment", "frames", "sha256"}], "layout": [{"field", "offset", "len",
"hat128_offset"}], "hat128_index": [54 ints], "groups": {"human"|"robot"|"all": {"episodes",
"frames", "embodiments", "quantile_rank", "state": {stat: [54 floats]}, "action": {...}}},
"by_embodiment": {...}}``. Floats are written by ``json`` (Python's shortest round-trip repr,
no rounding); parsing them as f64 gives the computed float64 values bit-exactly. Counts are ints.

Verification (always run after writing, and alone with --verify-only): reload the JSON;
recompute everything from the HDF5 files and require exact (bitwise) equality; check every
float round-trips; and independently re-derive each statistic without np.mean/np.std/
np.quantile (math.fsum-based mean and two-pass std, quantiles from the sorted column at rank
ceil(fl(N*q))) within 1e-12 relative (quantiles, min, max: exactly).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import platform
import re
import sys
from fractions import Fraction
from pathlib import Path

import h5py
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
INPUT_GLOB = "tests/data/ph2d/*/processed_episode_*.hdf5"
LAYOUT_RS = "libs/hp-core/src/layout.rs"
SCHEMA_JSON = "schemas/hp.unified-space.v1.json"
OUT_REL = "tests/data/stats/numpy.json"
REFERENCE = "/work/shared/reference/hat-reference.md"

DIM = 54
HAT_DIM = 128
STD_CLIP = 1e-2
QUANTILES = [("q01", 0.01), ("q10", 0.1), ("q50", 0.5), ("q90", 0.9), ("q99", 0.99)]
KEYS = [("state", "observation.state"), ("action", "action")]
STATS = ["count", "mean", "std_n1", "std_clipped", "min", "max"] + [n for n, _ in QUANTILES]

# The 54-D layout as stated in the brief: (group label, offset, length).
EXPECTED_LAYOUT = [
    ("head_rot6d", 0, 6),
    ("left_wrist_rot6d", 6, 6),
    ("left_wrist_pos_m", 12, 3),
    ("right_wrist_rot6d", 15, 6),
    ("right_wrist_pos_m", 21, 3),
    ("left_tips", 24, 15),   # thumb, index, middle, ring, pinky
    ("right_tips", 39, 15),
]
# Reference §2.3: where each of those blocks sits in the 128-D vector (start, end).
REFERENCE_128 = {
    "head_rot6d": (3, 9),
    "left_wrist_rot6d": (83, 89),
    "left_wrist_pos_m": (80, 83),
    "right_wrist_rot6d": (33, 39),
    "right_wrist_pos_m": (30, 33),
    "left_tips": (13, 28),
    "right_tips": (43, 58),
}
FINGERS = ["thumb", "index", "middle", "ring", "pinky"]


def fail(msg: str) -> None:
    raise SystemExit(f"stats_fixtures: FAIL: {msg}")


# ----------------------------------------------------------------------------- layout


def parse_layout_rs() -> list[dict]:
    text = (ROOT / LAYOUT_RS).read_text()
    m = re.search(r"pub const FIELDS\s*:\s*\[Field;\s*(\d+)\]\s*=\s*\[(.*?)\n\];", text, re.S)
    if not m:
        fail(f"FIELDS not found in {LAYOUT_RS}")
    declared = int(m.group(1))
    fields = []
    for block in re.findall(r"Field\s*\{(.*?)\}", m.group(2), re.S):
        def get(key: str, pat: str) -> str:
            mm = re.search(rf"\b{key}\s*:\s*{pat}\s*,", block)
            if not mm:
                fail(f"{LAYOUT_RS}: field without {key}: {block!r}")
            return mm.group(1)
        fields.append({
            "field": get("name", r'"([^"]+)"'),
            "offset": int(get("offset", r"(\d+)")),
            "len": int(get("len", r"(\d+)")),
            "hat128_offset": int(get("hat128_offset", r"(\d+)")),
        })
    if len(fields) != declared:
        fail(f"{LAYOUT_RS}: parsed {len(fields)} fields, array declares {declared}")
    return fields


def check_layout(fields: list[dict]) -> list[int]:
    # contiguous cover of 0..54, in order
    pos = 0
    for f in fields:
        if f["offset"] != pos:
            fail(f"layout not contiguous at {f}")
        pos += f["len"]
    if pos != DIM:
        fail(f"layout covers {pos} dims, expected {DIM}")
    hat = [0] * DIM
    for f in fields:
        for i in range(f["len"]):
            hat[f["offset"] + i] = f["hat128_offset"] + i
    if len(set(hat)) != DIM or not all(0 <= h < HAT_DIM for h in hat):
        fail(f"hat128 indices not distinct / in range: {hat}")

    # against the brief's layout and reference §2.3
    for label, off, ln in EXPECTED_LAYOUT:
        got_hat = hat[off:off + ln]
        lo, hi = REFERENCE_128[label]
        if got_hat != list(range(lo, hi)):
            fail(f"{label}: hat128 {got_hat} != reference §2.3 {lo}:{hi}")
        if label.endswith("_tips"):
            side = label.split("_")[0]
            for j, finger in enumerate(FINGERS):
                name = f"{side}_{finger}_tip_pos_m"
                f = next((f for f in fields if f["field"] == name), None)
                if f is None or (f["offset"], f["len"]) != (off + 3 * j, 3):
                    fail(f"{name}: expected offset {off + 3 * j} len 3, layout.rs has {f}")
        else:
            f = next((f for f in fields if f["field"] == label), None)
            if f is None or (f["offset"], f["len"]) != (off, ln):
                fail(f"{label}: expected offset {off} len {ln}, layout.rs has {f}")
    # slots the 54 must not use (head pos, keypoint 0, qpos), reference §2.3
    forbidden = set(range(0, 3)) | set(range(10, 13)) | set(range(40, 43)) | set(range(100, 126))
    if forbidden & set(hat):
        fail(f"hat128 indices hit non-54 slots: {sorted(forbidden & set(hat))}")

    # against the JSON schema mirror
    schema = json.loads((ROOT / SCHEMA_JSON).read_text())
    sf = [{"field": f["name"], "offset": f["offset"], "len": f["length"],
           "hat128_offset": f["hat128_offset"]} for f in schema["fields"]]
    if sf != fields:
        fail(f"{SCHEMA_JSON} fields differ from {LAYOUT_RS} FIELDS")
    return hat


# ----------------------------------------------------------------------------- inputs


def load_inputs() -> list[dict]:
    paths = sorted(p.relative_to(ROOT).as_posix() for p in ROOT.glob(INPUT_GLOB))
    if not paths:
        fail(f"no inputs match {INPUT_GLOB}")
    eps = []
    for rel in paths:
        raw = (ROOT / rel).read_bytes()
        with h5py.File(ROOT / rel, "r") as f:
            emb = f.attrs["embodiment"]
            if isinstance(emb, bytes):
                emb = emb.decode("utf-8")
            emb = str(emb)
            arrays = {}
            for key, ds in KEYS:
                d = f[ds]
                if d.dtype != np.float32 or d.ndim != 2 or d.shape[1] != HAT_DIM:
                    fail(f"{rel}:{ds}: {d.dtype} {d.shape}, expected float32 (N,128)")
                arrays[key] = d[()]
        n = arrays["action"].shape[0]
        if arrays["state"].shape[0] != n:
            fail(f"{rel}: action/state frame counts differ")
        for key, a in arrays.items():
            if not np.isfinite(a).all():
                fail(f"{rel}:{key}: non-finite values")
        eps.append({"path": rel, "embodiment": emb, "frames": int(n),
                    "sha256": hashlib.sha256(raw).hexdigest(), "arrays": arrays})
    return eps


def is_human(emb: str) -> bool:
    return "human" in emb


# ----------------------------------------------------------------------------- statistics


def quantile_rank(n: int, q: float) -> int:
    """1-based rank used by numpy's inverted_cdf: ceil(fl(n*q)), clamped to [1, n]."""
    return min(max(math.ceil(n * q), 1), n)


def column_stats(x: np.ndarray) -> dict:
    """x: float64 (N, 54). The statistics as specified (numpy functions)."""
    n = x.shape[0]
    std = np.std(x, axis=0, ddof=1)
    out = {
        "count": [n] * DIM,
        "mean": np.mean(x, axis=0),
        "std_n1": std,
        "std_clipped": np.maximum(std, STD_CLIP),
        "min": np.min(x, axis=0),
        "max": np.max(x, axis=0),
    }
    for name, q in QUANTILES:
        out[name] = np.quantile(x, q, axis=0, method="inverted_cdf")
    # per-column np.mean must equal the axis=0 reduction (it is the quantity specified)
    for j in range(DIM):
        if np.mean(x[:, j]) != out["mean"][j] or np.std(x[:, j], ddof=1) != out["std_n1"][j]:
            fail(f"axis reduction differs from per-column reduction at dim {j}")
        for name, q in QUANTILES:
            if np.quantile(x[:, j], q, method="inverted_cdf") != out[name][j]:
                fail(f"axis quantile differs from per-column quantile at dim {j}")
    return {k: (v if k == "count" else [float(e) for e in v]) for k, v in out.items()}


def group_entry(eps: list[dict], hat: list[int]) -> dict:
    frames = sum(e["frames"] for e in eps)
    entry = {
        "episodes": len(eps),
        "frames": frames,
        "embodiments": sorted({e["embodiment"] for e in eps}),
        "quantile_rank": {name: quantile_rank(frames, q) for name, q in QUANTILES},
    }
    for key, _ in KEYS:
        x = np.concatenate([e["arrays"][key][:, hat] for e in eps], axis=0).astype(np.float64)
        if x.shape != (frames, DIM):
            fail("bad concatenation shape")
        entry[key] = column_stats(x)
    return entry


def build(eps: list[dict], fields: list[dict], hat: list[int]) -> dict:
    human = [e for e in eps if is_human(e["embodiment"])]
    robot = [e for e in eps if not is_human(e["embodiment"])]
    if not human or not robot:
        fail("need at least one human and one robot episode")
    groups = {"human": group_entry(human, hat), "robot": group_entry(robot, hat),
              "all": group_entry(eps, hat)}
    by_emb = {emb: group_entry([e for e in eps if e["embodiment"] == emb], hat)
              for emb in sorted({e["embodiment"] for e in eps})}
    return {
        "generator": "scripts/stats_fixtures.py",
        "numpy_version": np.__version__,
        "h5py_version": h5py.__version__,
        "python_version": platform.python_version(),
        "conventions": {
            "reference": "hat-reference.md §2.3 (128-D index table), §3.2 (normalisation: "
                         "mean, torch Tensor.std = N-1, clip at 1e-2)",
            "layout_source": f"{LAYOUT_RS} FIELDS (cross-checked with {SCHEMA_JSON})",
            "dim_to_hat128": "54-D dim offset+i of a field = 128-D slot hat128_offset+i; "
                             "hat128_index lists the slot of each of the 54 dims",
            "rows": "all frames of all episodes of the group, concatenated in inputs order, "
                    "float32 cast to float64 before any arithmetic",
            "mean": "np.mean(x) (float64, pairwise summation)",
            "std_n1": "np.std(x, ddof=1)",
            "std_clipped": "max(std_n1, 0.01); the authors' +1e-6 in the divisor is not included",
            "quantiles": "np.quantile(x, q, method='inverted_cdf'), q in 0.01,0.1,0.5,0.9,0.99: "
                         "sorted value at 1-based rank ceil(fl(N*q)) (quantile_rank), no "
                         "interpolation",
            "groups": "human: embodiment contains 'human'; robot: all others (pooled); all: "
                      "every episode; by_embodiment: one group per exact embodiment string "
                      "(the authors' per-embodiment normalisation)",
            "floats": "Python json repr (shortest round-trip); parse as f64 for bit-exact values",
        },
        "inputs": [{"path": e["path"], "embodiment": e["embodiment"], "frames": e["frames"],
                    "sha256": e["sha256"]} for e in eps],
        "layout": fields,
        "hat128_index": hat,
        "groups": groups,
        "by_embodiment": by_emb,
    }


def dumps(doc: dict) -> str:
    return json.dumps(doc, indent=1, ensure_ascii=False, allow_nan=False) + "\n"


# ----------------------------------------------------------------------------- verification


def independent_check(entry: dict, eps: list[dict], hat: list[int], label: str) -> None:
    """Re-derive every statistic without np.mean / np.std / np.quantile."""
    rows = {key: [] for key, _ in KEYS}
    for e in eps:
        for key, _ in KEYS:
            a = e["arrays"][key]
            for r in range(a.shape[0]):
                rows[key].append([float(a[r, h]) for h in hat])  # float32 -> Python float, exact
    n = len(rows["state"])
    if entry["frames"] != n or entry["episodes"] != len(eps):
        fail(f"{label}: episodes/frames mismatch")
    for name, q in QUANTILES:
        k = entry["quantile_rank"][name]
        # smallest k with k/n >= q, with q read as the decimal the name means
        k_dec = math.ceil(Fraction(str(q)) * n) or 1
        if k != k_dec:
            fail(f"{label}: numpy rank {k} for {name} differs from decimal rank {k_dec}")
    for key, _ in KEYS:
        st = entry[key]
        for j in range(DIM):
            col = [r[j] for r in rows[key]]
            srt = sorted(col)
            mean = math.fsum(col) / n
            var = math.fsum((v - mean) ** 2 for v in col) / (n - 1)
            std = math.sqrt(var)
            tol = lambda ref: 1e-12 * max(1.0, abs(ref))
            if st["count"][j] != n:
                fail(f"{label}.{key}.count[{j}]")
            if abs(st["mean"][j] - mean) > tol(mean):
                fail(f"{label}.{key}.mean[{j}]: {st['mean'][j]!r} vs fsum {mean!r}")
            if abs(st["std_n1"][j] - std) > 1e-12 * max(1.0, std):
                fail(f"{label}.{key}.std_n1[{j}]: {st['std_n1'][j]!r} vs {std!r}")
            if st["std_clipped"][j] != max(st["std_n1"][j], STD_CLIP):
                fail(f"{label}.{key}.std_clipped[{j}]")
            if st["min"][j] != srt[0] or st["max"][j] != srt[-1]:
                fail(f"{label}.{key}.min/max[{j}]")
            for name, q in QUANTILES:
                k = quantile_rank(n, q)
                if st[name][j] != srt[k - 1]:
                    fail(f"{label}.{key}.{name}[{j}]: {st[name][j]!r} vs sorted[{k - 1}]")
                if np.float32(st[name][j]) != st[name][j]:
                    fail(f"{label}.{key}.{name}[{j}] is not a float32 value")


def verify(path: Path) -> dict:
    text = path.read_text()
    doc = json.loads(text)
    fields = parse_layout_rs()
    hat = check_layout(fields)
    eps = load_inputs()
    fresh = build(eps, fields, hat)
    if dumps(fresh) != text:
        fail(f"{path}: contents differ from a fresh computation (stale or edited?)")

    # exact float round-trip of every value
    def walk(a, b, where):
        if isinstance(b, dict):
            if set(a) != set(b):
                fail(f"keys differ at {where}")
            for k in b:
                walk(a[k], b[k], f"{where}.{k}")
        elif isinstance(b, list):
            if len(a) != len(b):
                fail(f"length differs at {where}")
            for i, (x, y) in enumerate(zip(a, b)):
                walk(x, y, f"{where}[{i}]")
        elif isinstance(b, float):
            if not isinstance(a, float) or a.hex() != b.hex():
                fail(f"float not bit-exact at {where}: {a!r} vs {b!r}")
        elif a != b or type(a) is not type(b):
            fail(f"value differs at {where}: {a!r} vs {b!r}")
    walk(doc, json.loads(dumps(fresh)), "$")

    # structure
    for g in ("human", "robot", "all"):
        for key, _ in KEYS:
            if list(doc["groups"][g][key]) != STATS:
                fail(f"groups.{g}.{key}: stats keys {list(doc['groups'][g][key])}")
            for s in STATS:
                if len(doc["groups"][g][key][s]) != DIM:
                    fail(f"groups.{g}.{key}.{s}: not {DIM} values")
    # independent re-derivation
    human = [e for e in eps if is_human(e["embodiment"])]
    robot = [e for e in eps if not is_human(e["embodiment"])]
    for label, sub in (("human", human), ("robot", robot), ("all", eps)):
        independent_check(doc["groups"][label], sub, hat, f"groups.{label}")
    for emb, entry in doc["by_embodiment"].items():
        independent_check(entry, [e for e in eps if e["embodiment"] == emb], hat,
                          f"by_embodiment.{emb}")
    # "all" pools "human" and "robot" exactly
    for key, _ in KEYS:
        a, h, r = (doc["groups"][g][key] for g in ("all", "human", "robot"))
        for j in range(DIM):
            if a["min"][j] != min(h["min"][j], r["min"][j]) or \
               a["max"][j] != max(h["max"][j], r["max"][j]):
                fail(f"all.{key} min/max[{j}] is not the pool of human and robot")
    return doc


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, help="write DIR/numpy.json instead of tests/data/stats/")
    ap.add_argument("--verify-only", action="store_true", help="only reload and check the file")
    args = ap.parse_args()
    target = (args.out / "numpy.json") if args.out else ROOT / OUT_REL
    if not args.verify_only:
        fields = parse_layout_rs()
        hat = check_layout(fields)
        doc = build(load_inputs(), fields, hat)
        target.parent.mkdir(parents=True, exist_ok=True)
        target.write_text(dumps(doc))
    doc = verify(target)
    size = target.stat().st_size
    summary = ", ".join(f"{g}: {doc['groups'][g]['episodes']} episodes / "
                        f"{doc['groups'][g]['frames']} frames" for g in ("human", "robot", "all"))
    print(f"stats_fixtures: OK {target} ({size} bytes); {summary}")


if __name__ == "__main__":
    sys.exit(main())
