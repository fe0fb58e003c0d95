#!/usr/bin/env python3
"""Independent-oracle fixture for the human slow-down (temporal lerp) of 128-D PH2D rows.

Purpose
-------
numpy (independent of the Rust code) resamples the float32 ``action`` and ``observation.state``
datasets of the PH2D human fixture
``tests/data/ph2d/1501-pouring_fixture_human/processed_episode_0.hdf5`` (read-only input, written
by ``scripts/ph2d_fixtures.py``) onto ``m = round(alpha * n)`` evenly spaced fractional frame
positions, and stores every target position and every resampled value in
``tests/data/slow/lerp6d.json``, so that Python-free Rust tests can check the slow-down bit for bit
(or to a stated tolerance).

Reference: /work/shared/reference/hat-reference.md §3.1 (the authors' HAT
``hdt.inference_utils.interpolate_128dim_action(a, 4 * n)``): targets at
``np.linspace(0, n - 1, 4n)`` (step (n - 1)/(4n - 1), *not* 0.25); each target is a plain linear
lerp of all 128 dims, the 6D rotation slots included, with no slerp and no re-orthonormalisation.

What is computed (all in float64; the float32 HDF5 values are cast to float64 first)
------------------------------------------------------------------------------------
For alpha in (4, 2.5), with n = number of source rows (the whole episode, not a chunk):

* ``m = round(alpha * n)`` (Python ``round``; for alpha = 4 this is exactly the authors' 4n).
* ``x = np.linspace(0, n - 1, m)``. In numpy 2.x this is ``x[k] = k * ((n - 1) / (m - 1))``
  evaluated in float64 (one division giving ``step``, then one multiplication per k), except that
  the last element is set to exactly ``n - 1``. ``x[0] = 0.0``.
* ``lo = min(floor(x), n - 2)`` (as int; the clip only bites at ``x == n - 1``, so that
  ``hi = lo + 1`` stays in range), ``w = x - lo`` (float64),
  ``out = (a[hi] - a[lo]) * (x - lo) + a[lo]`` with ``lo = int(x)``, ``hi = min(lo + 1, n - 1)``
  in float64 (the authors' ``interpolate_128dim_action`` expression), all 128 dims, for
  action and state alike. (Earlier drafts used ``a[lo]*(1-w) + a[lo+1]*w``, equal in exact
  arithmetic but not bit for bit; the JSON records the difference.)
  That exact expression (evaluated left to right, ``(1 - w)`` computed once as a float64) is what
  is written; see "Arithmetic form" below for how it relates to the authors' expression.
* ``nearest = int(np.floor(x + 0.5))`` (nearest source frame, ties upward; no x of this fixture
  is within 1e-3 of a .5 tie, the script asserts that).

Output ``tests/data/slow/lerp6d.json``::

    {"source": "<repo-relative path of the HDF5>", "source_sha256": ..., "n": n,
     "formula": "a[lo]*(1-w) + a[lo+1]*w in float64", ...definitions...,
     "cases": [{"alpha": 4, "m": m, "x": [m floats], "nearest": [m ints],
                "action": [[128 floats] * m], "state": [[128 floats] * m],
                "max_abs_diff_vs_authors_form": {...}}, {"alpha": 2.5, ...}]}

Floats are written by Python's ``json`` (``repr``: shortest string that round-trips to the same
float64), so a Rust reader parsing them with a correct float parser gets the identical f64 bits.
One row per line to keep diffs readable.

Arithmetic form (read before choosing a Rust tolerance)
-------------------------------------------------------
The authors' code (HAT ``hdt/inference_utils.py``) writes
``(a[hi] - a[lo]) * (x - lo) + a[lo]`` with ``lo = int(x)``, ``hi = min(lo + 1, n - 1)``.
Mathematically equal to the form above, but the float64 results can differ in the last bits.
Each case records ``max_abs_diff_vs_authors_form`` (float64 authors' form and, separately, the
authors' form evaluated on float32 inputs as numpy 1.x value-based casting would give, i.e. a
float32 result) so a test can pick an exact or a tolerance check knowingly. At ``x == n - 1`` both
forms give exactly ``a[n - 1]``.

How to rerun (Python 3.11; PyPI only)::

    python3 -m venv /tmp/venv-h5 && /tmp/venv-h5/bin/pip install h5py numpy
    cd <repo root>
    /tmp/venv-h5/bin/python scripts/slow_fixtures.py               # writes tests/data/slow/lerp6d.json, then verifies it
    /tmp/venv-h5/bin/python scripts/slow_fixtures.py --out DIR     # write DIR/lerp6d.json instead (determinism check)
    /tmp/venv-h5/bin/python scripts/slow_fixtures.py --verify-only # only reload and check tests/data/slow/lerp6d.json

Versions used for the committed file: numpy 2.4.6, h5py 3.16.0, CPython 3.11.7.

Determinism: no randomness, no wall clock, no environment-dependent values; the output depends
only on the input HDF5 bytes (its SHA-256 is recorded) and on IEEE-754 float64 arithmetic.
Two runs give byte-identical JSON (use --out to check; the script compares nothing itself
across runs, ``cmp`` does).

Verification (run after every write, or alone with --verify-only): the JSON is reloaded and
checked against (1) a fresh recomputation from the HDF5 (exact equality of every float and int),
(2) ``np.linspace`` and the floor/nearest definitions, (3) an independent route, per-column
``np.interp`` (tolerance 1e-12 absolute, values are O(1)), (4) endpoint identities
``out[0] == a[0]``, ``out[-1] == a[n-1]`` exactly, and (5) shapes and the file size limit.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import sys
from pathlib import Path

import h5py
import numpy as np

REPO = Path(__file__).resolve().parent.parent
SOURCE_REL = "tests/data/ph2d/1501-pouring_fixture_human/processed_episode_0.hdf5"
DEFAULT_OUT = REPO / "tests" / "data" / "slow"
OUT_NAME = "lerp6d.json"
ALPHAS = (4, 2.5)
DIM = 128
FORMULA = "(a[hi] - a[lo]) * (x - lo) + a[lo] in float64, lo = int(x), hi = min(lo + 1, n - 1) (the authors' interpolate_128dim_action)"
MAX_BYTES = 3_000_000


def load_source() -> tuple[np.ndarray, np.ndarray, str]:
    path = REPO / SOURCE_REL
    raw = path.read_bytes()
    sha = hashlib.sha256(raw).hexdigest()
    with h5py.File(path, "r") as f:
        act32 = f["action"][()]
        st32 = f["observation.state"][()]
    for name, arr in (("action", act32), ("observation.state", st32)):
        if arr.dtype != np.float32 or arr.ndim != 2 or arr.shape[1] != DIM:
            raise SystemExit(f"{name}: expected float32 (N, {DIM}), got {arr.dtype} {arr.shape}")
        if not np.all(np.isfinite(arr)):
            raise SystemExit(f"{name}: non-finite values")
    if act32.shape != st32.shape:
        raise SystemExit(f"action {act32.shape} vs state {st32.shape}")
    if act32.shape[0] < 2:
        raise SystemExit("need n >= 2 source rows")
    return act32, st32, sha


def targets(n: int, alpha: float) -> tuple[int, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    m = int(round(alpha * n))
    x = np.linspace(0, n - 1, m)  # float64
    assert x.dtype == np.float64
    lo = np.minimum(np.floor(x).astype(np.int64), n - 2)
    w = x - lo  # float64
    nearest = np.floor(x + 0.5).astype(np.int64)
    frac = x - np.floor(x)
    assert np.all(np.abs(frac - 0.5) > 1e-3), "a target sits on a .5 tie: nearest is ambiguous"
    return m, x, lo, w, nearest


def lerp_rows(a64: np.ndarray, lo: np.ndarray, w: np.ndarray) -> np.ndarray:
    """The stated form, row by row, scalar w per row: a[lo]*(1-w) + a[lo+1]*w."""
    out = np.empty((len(lo), a64.shape[1]), dtype=np.float64)
    for i in range(len(lo)):
        wi = float(w[i])
        one_m = 1.0 - wi
        out[i] = a64[lo[i]] * one_m + a64[lo[i] + 1] * wi
    return out


def authors_form(a: np.ndarray, x: np.ndarray) -> np.ndarray:
    """HAT's expression: (a[hi] - a[lo]) * (x - lo) + a[lo], lo = int(x), hi = min(lo+1, n-1).

    With float64 ``a`` the result is float64. With float32 ``a`` and the weight cast to float32
    this mimics numpy 1.x value-based casting (float32 array * float64 scalar -> float32)."""
    n = a.shape[0]
    out = np.empty((len(x), a.shape[1]), dtype=np.float64)
    for i, xi in enumerate(x):
        lo = int(xi)
        hi = min(lo + 1, n - 1)
        t = xi - lo
        if a.dtype == np.float32:
            t = np.float32(t)
        out[i] = (a[hi] - a[lo]) * t + a[lo]
    return out


def build(act32: np.ndarray, st32: np.ndarray, sha: str) -> dict:
    n = act32.shape[0]
    act = act32.astype(np.float64)
    st = st32.astype(np.float64)
    cases = []
    for alpha in ALPHAS:
        m, x, lo, w, nearest = targets(n, alpha)
        # The authors' own expression (HAT hdt/inference_utils.py), in float64.
        oa = authors_form(act, x)
        os_ = authors_form(st, x)
        diffs = {}
        for key, a32, a64, o in (("action", act32, act, oa), ("state", st32, st, os_)):
            diffs[key + "_float64_vs_a_lo_times_1_minus_w_form"] = float(np.max(np.abs(lerp_rows(a64, lo, w) - o)))
            diffs[key + "_float32_numpy1"] = float(np.max(np.abs(authors_form(a32, x) - o)))
            lv, hv = a64[lo], a64[lo + 1]
            const = lv == hv
            diffs[key + "_equal_neighbour_elements"] = int(const.sum())
            diffs[key + "_equal_neighbour_elements_not_reproduced"] = int((const & (o != lv)).sum())
        cases.append({
            "alpha": alpha,
            "m": m,
            "x": x.tolist(),
            "nearest": [int(v) for v in nearest],
            "action": oa.tolist(),
            "state": os_.tolist(),
            "max_abs_diff_vs_authors_form": diffs,
        })
    return {
        "source": SOURCE_REL,
        "source_sha256": sha,
        "generator": "scripts/slow_fixtures.py",
        "n": n,
        "dim": DIM,
        "dtype": "float32 HDF5 values cast to float64 before any arithmetic; outputs float64",
        "m_definition": "m = round(alpha * n) (Python round; alpha*n is an integer for every case here)",
        "x_definition": "np.linspace(0, n-1, m): x[k] = k * ((n-1)/(m-1)) in float64, x[m-1] = n-1 exactly",
        "lo_definition": "lo = min(floor(x), n-2) as int; hi = lo+1; w = x - lo (float64)",
        "formula": FORMULA,
        "nearest_definition": "nearest = int(np.floor(x + 0.5))",
        "scope": "whole episode (all n rows) resampled, for action and observation.state alike; "
                 "HAT applies it per action chunk of n <= chunk rows and truncates to chunk",
        "cases": cases,
    }


def _row(v: list) -> str:
    return "[" + ",".join(json.dumps(f, allow_nan=False) for f in v) + "]"


def dumps(doc: dict) -> str:
    """Pretty, deterministic JSON with one 128-float row per line."""
    lines = ["{"]
    top = [k for k in doc if k != "cases"]
    for k in top:
        lines.append(f"  {json.dumps(k)}: {json.dumps(doc[k], allow_nan=False)},")
    lines.append('  "cases": [')
    for ci, c in enumerate(doc["cases"]):
        lines.append("    {")
        for k in ("alpha", "m", "x", "nearest", "max_abs_diff_vs_authors_form"):
            lines.append(f"      {json.dumps(k)}: {json.dumps(c[k], allow_nan=False)},")
        for k in ("action", "state"):
            lines.append(f"      {json.dumps(k)}: [")
            rows = c[k]
            for ri, r in enumerate(rows):
                lines.append("        " + _row(r) + ("," if ri + 1 < len(rows) else ""))
            lines.append("      ]" + ("," if k == "action" else ""))
        lines.append("    }" + ("," if ci + 1 < len(doc["cases"]) else ""))
    lines.append("  ]")
    lines.append("}")
    return "\n".join(lines) + "\n"


def verify(path: Path) -> None:
    size = path.stat().st_size
    assert size < MAX_BYTES, f"{path} is {size} bytes"
    doc = json.loads(path.read_text())
    act32, st32, sha = load_source()
    assert doc["source"] == SOURCE_REL and doc["source_sha256"] == sha, "source changed: regenerate"
    assert doc["formula"] == FORMULA
    n = act32.shape[0]
    assert doc["n"] == n and doc["dim"] == DIM
    assert [c["alpha"] for c in doc["cases"]] == list(ALPHAS)
    fresh = build(act32, st32, sha)
    assert dumps(fresh) == path.read_text(), "file differs from a fresh recomputation"
    act = act32.astype(np.float64)
    st = st32.astype(np.float64)
    for c in doc["cases"]:
        alpha, m = c["alpha"], c["m"]
        assert m == round(alpha * n) and isinstance(m, int)
        x = np.array(c["x"], dtype=np.float64)
        assert x.shape == (m,) and np.array_equal(x, np.linspace(0, n - 1, m))
        assert x[0] == 0.0 and x[-1] == n - 1 and np.all(np.diff(x) > 0)
        step = (n - 1) / (m - 1)
        assert np.array_equal(x[:-1], np.arange(m - 1, dtype=np.float64) * step)
        assert c["nearest"] == [int(math.floor(v + 0.5)) for v in c["x"]]
        assert all(0 <= k <= n - 1 for k in c["nearest"])
        for key, a in (("action", act), ("state", st)):
            o = np.array(c[key], dtype=np.float64)
            assert o.shape == (m, DIM), (key, o.shape)
            # exact: reparsed floats equal the stated form, evaluated scalar by scalar in Python
            for i in (0, 1, m // 3, m // 2, m - 2, m - 1):
                xi = c["x"][i]
                lo = int(xi)
                hi = min(lo + 1, n - 1)
                wi = xi - lo
                ref = [(float(a[hi, d]) - float(a[lo, d])) * wi + float(a[lo, d]) for d in range(DIM)]
                assert c[key][i] == ref, (key, alpha, i)
            # independent route: np.interp per column
            src_t = np.arange(n, dtype=np.float64)
            alt = np.stack([np.interp(x, src_t, a[:, d]) for d in range(DIM)], axis=1)
            assert np.max(np.abs(alt - o)) <= 1e-12, (key, alpha, float(np.max(np.abs(alt - o))))
            assert np.array_equal(o[0], a[0]) and np.array_equal(o[-1], a[n - 1])
            # convexity: every value lies between its two source neighbours
            lo = np.minimum(np.floor(x).astype(np.int64), n - 2)
            lo_v, hi_v = a[lo], a[lo + 1]
            # (the stated form is not exactly convex: with a[lo] == a[hi] != 0 it can miss the
            # constant by an ulp, so allow 2 ulp of the larger magnitude)
            tol = 2 * np.spacing(np.maximum(np.abs(lo_v), np.abs(hi_v)))
            assert np.all(o >= np.minimum(lo_v, hi_v) - tol) and np.all(o <= np.maximum(lo_v, hi_v) + tol)
    print(f"verified {path} ({size} bytes, n={n}, m={[c['m'] for c in doc['cases']]})")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT)
    ap.add_argument("--verify-only", action="store_true")
    args = ap.parse_args()
    path = args.out / OUT_NAME
    if not args.verify_only:
        act32, st32, sha = load_source()
        args.out.mkdir(parents=True, exist_ok=True)
        path.write_text(dumps(build(act32, st32, sha)))
        print(f"wrote {path}")
    verify(path)


if __name__ == "__main__":
    sys.exit(main())
