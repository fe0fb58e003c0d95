#!/usr/bin/env python3
"""Numpy transcription of the authors' teleoperation input filters, the oracle for
``hp_core::filters`` (``tests/data/filters/filters.json``).

The equations (``../shared/reference/hat-reference.md`` section 5.1; OpenTeleVision's
``RobotController.update``: head ``LPSE3Filter(0.9)``, wrists ``LPConstrainedSE3Filter(0.5)``
with dt = 1/60 s and per-axis twist limits |v| <= 1e2, |a| <= 1e3, fingertips ``LPFilter(0.5)``,
and the joint output low-pass ``interp(q_prev, q, 0.5)``) are written here from their
description, in numpy; the SE(3) operations (``exp6``, ``log6``, ``SE3.Interpolate``,
products, inverses) are pinocchio's, an implementation independent of ours:

* LPFilter(a):            y0 = x0;  y <- y + a (x - y)
* LPSE3Filter(a):         Y0 = X0;  Y <- Interpolate(Y, X, a)            (= Y exp(a log(Y^-1 X)))
* LPConstrainedSE3Filter: P0 = X0, v0 = 0;  I = Interpolate(P, X, a);  v* = log6(I^-1 P) / dt;
                          acc = clip((v* - v) / dt, +-a_max);  v <- clip(v + acc dt, +-v_max);
                          P <- P exp6(v dt)^-1        (twists: pinocchio Motion order, linear first)

Inputs (deterministic, numpy ``default_rng(20261217)``): 80 frames of a smooth wrist
trajectory with small noise and one 3 m / 1.2 rad jump at frame 40 (so that both clips act),
a head trajectory, and 15-D fingertip vectors. Output: the inputs and every filter's output per
frame (poses as 4x4 row-major matrices), floats as Python repr, sorted keys: reruns are
byte-identical.

Rerun (Python 3.11, PyPI only)::

    python3 -m venv /tmp/venv-filters && /tmp/venv-filters/bin/pip install pin==4.1.0 numpy==2.4.6
    /tmp/venv-filters/bin/python scripts/filters_reference.py
"""

import json
import sys
from pathlib import Path

import numpy as np
import pinocchio as pin

OUT = Path(__file__).resolve().parent.parent / "tests/data/filters/filters.json"
DT, V_MAX, A_MAX = 1.0 / 60.0, 1e2, 1e3
N = 80


def se3(rot_vec, t):
    return pin.SE3(pin.exp3(np.asarray(rot_vec, float)), np.asarray(t, float))


def mat(m: pin.SE3):
    return [[float(v) for v in row] for row in m.homogeneous]


def lp(alpha, xs):
    y, out = None, []
    for x in xs:
        y = np.array(x, float) if y is None else y + alpha * (np.asarray(x, float) - y)
        out.append([float(v) for v in y])
    return out


def lp_se3(alpha, xs):
    y, out = None, []
    for x in xs:
        y = x if y is None else pin.SE3.Interpolate(y, x, alpha)
        out.append(mat(y))
    return out


def lp_constrained(alpha, xs, clipped):
    p, v, out = None, None, []
    for x in xs:
        if p is None:
            p, v = x, np.zeros(6)
            out.append(mat(p))
            clipped.append(False)
            continue
        ip = pin.SE3.Interpolate(p, x, alpha)
        v_star = pin.log6(ip.inverse() * p).vector / DT
        acc_raw = (v_star - v) / DT
        acc = np.clip(acc_raw, -A_MAX, A_MAX)
        v_raw = v + acc * DT
        v = np.clip(v_raw, -V_MAX, V_MAX)
        clipped.append(bool(np.any(acc != acc_raw) or np.any(v != v_raw)))
        p = p * pin.exp6(v * DT).inverse()
        out.append(mat(p))
    return out


def main() -> int:
    rng = np.random.default_rng(20261217)
    wrists, heads, tips = [], [], []
    for k in range(N):
        t = k * DT
        w = [0.3 * np.sin(2 * t), 0.2 * np.cos(3 * t), 0.1 * t]
        p = [0.3 + 0.05 * np.sin(t), 0.2 + 0.03 * np.cos(2 * t), -0.1 + 0.02 * t]
        if k >= 40:  # a tracking glitch: 3 m and 1.2 rad away for the rest
            w[0] += 1.2
            p[1] += 3.0
        w = np.array(w) + rng.normal(0, 0.01, 3)
        p = np.array(p) + rng.normal(0, 0.002, 3)
        wrists.append(se3(w, p))
        heads.append(se3([0.05 * np.sin(t), 0.1 * t, 0.0], [0.0, 0.01 * t, 1.5]))
        tips.append(rng.normal(0, 0.05, 15))
    clipped: list[bool] = []
    out = {
        "schema": "hp.filters-oracle/1",
        "equations": __doc__.split("\n\n")[1],
        "dt": DT, "max_vel": V_MAX, "max_acc": A_MAX,
        "versions": {"pinocchio": pin.__version__, "numpy": np.__version__,
                     "python": sys.version.split()[0]},
        "inputs": {"wrist": [mat(m) for m in wrists], "head": [mat(m) for m in heads],
                   "tips": [[float(v) for v in x] for x in tips]},
        "outputs": {
            "wrist_constrained_0.5": lp_constrained(0.5, wrists, clipped),
            "head_se3_0.9": lp_se3(0.9, heads),
            "wrist_se3_0.5": lp_se3(0.5, wrists),
            "tips_lp_0.5": lp(0.5, tips),
        },
        "wrist_clipped": clipped,
    }
    OUT.parent.mkdir(parents=True, exist_ok=True)
    OUT.write_text(json.dumps(out, sort_keys=True, indent=1) + "\n")
    print(f"{OUT}: {N} frames, clipped frames {sum(clipped)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
