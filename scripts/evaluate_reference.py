"""A numpy transcription of `evaluate`'s metrics (schemas/hp.evaluate.v1.md) on hand-made
test episodes, for the Rust test `evaluate::metrics_match_their_numpy_transcription`.

    python3 scripts/evaluate_reference.py tests/data/evaluate/cases.json

Writes the episodes (54-D state and action per frame, labels, the truth's grasp) and what
the baselines `oracle` (the recorded actions) and `hold` (the first state forever) score
on them with chunk 20 and replanning every 10 frames: every per-episode metric and the
per-axis table cells with their 95 % Wilson intervals. Only numpy; the 54-D layout comes
from schemas/hp.unified-space.v1.json, not from our code.
"""

import json
import math
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
LAYOUT = {f["name"]: (f["offset"], f["length"]) for f in json.loads((ROOT / "schemas/hp.unified-space.v1.json").read_text())["fields"]}
FINGERS = ["thumb", "index", "middle", "ring", "pinky"]
SIDES = ["left", "right"]
CHUNK, MARGIN, SUCCESS_MM, MIN_RANGE_M = 20, 10, 30.0, 0.005
AXES = ["id", "ood_background", "ood_object", "ood_placement"]


def sl(name):
    o, n = LAYOUT[name]
    return slice(o, o + n)


def rot(axis, a):
    c, s = math.cos(a), math.sin(a)
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    r = np.eye(3)
    r[i, i] = r[j, j] = c
    r[i, j], r[j, i] = -s, s
    return r


def rot6d(r):
    return np.concatenate([r[0], r[1]])  # the first two rows


def from_rot6d(d):
    a1, a2 = np.asarray(d[:3]), np.asarray(d[3:6])
    b1 = a1 / np.linalg.norm(a1)
    b2 = a2 - (b1 @ a2) * b1
    b2 = b2 / np.linalg.norm(b2)
    return np.stack([b1, b2, np.cross(b1, b2)])


def angle_deg(ra, rb):
    c = (np.trace(ra.T @ rb) - 1.0) / 2.0
    return math.degrees(math.acos(min(1.0, max(-1.0, c))))


def episode(k, n, rng, axis, constant_left=False):
    """A smooth reach-grasp-lift: wrists move and turn, the right hand closes mid-way."""
    t = np.linspace(0.0, 1.0, n)
    act = np.zeros((n, 54))
    for i in range(n):
        act[i, sl("head_rot6d")] = rot6d(rot(1, 0.5 + 0.05 * t[i]))
        for s, side in enumerate(SIDES):
            sign = -1.0 if side == "right" else 1.0
            p = np.array([0.15 + 0.2 * t[i], sign * (0.2 - 0.05 * t[i]), -0.45 + 0.1 * t[i] ** 2])
            p += 0.01 * k * np.array([1.0, 0.5, -0.5])
            act[i, sl(f"{side}_wrist_pos_m")] = p
            r = rot(2, sign * 0.3 * t[i]) @ rot(0, 0.4 * t[i] + 0.1 * k)
            act[i, sl(f"{side}_wrist_rot6d")] = rot6d(r)
            close = 0.0 if (side == "left" and constant_left) else 1.0 / (1.0 + math.exp(-(t[i] - 0.5) * 20))
            for f, name in enumerate(FINGERS):
                open_tip = np.array([0.12 + 0.01 * f, 0.02 * (f - 2), 0.03])
                closed_tip = np.array([0.05, 0.01 * (f - 2), -0.02])
                act[i, sl(f"{side}_{name}_tip_pos_m")] = (1 - close) * open_tip + close * closed_tip
    act += rng.normal(0.0, 1e-4, act.shape) * (np.arange(54) >= 24)  # jitter on the tips only
    act = np.round(act, 6)  # short decimal text in the fixture; every metric from these values
    state = np.vstack([act[:1], act[:-1]])  # the previous command, as robot logs have it
    g = int(0.6 * n)
    grasp = {"frame": g, "hand": "right", "wrist_pos_m_unified": (act[g, sl("right_wrist_pos_m")] + np.array([0.004, -0.003, 0.0])).tolist()}
    return {"id": f"ep{k}", "axis": axis, "split": f"test_{axis}" if axis else None, "task": ["grasp_horizontal", "pour"][k % 2],
            "placement": [3, 5, 1, 7, 4][k], "background": "wooden", "object": "can",
            "state": state.tolist(), "action": act.tolist(), "grasp": grasp}


def closure(u, side):
    return float(np.mean([np.linalg.norm(u[sl(f"{side}_{f}_tip_pos_m")]) for f in FINGERS]))


def score(act, chunks, grasp):
    thr = {}
    for side in SIDES:
        c = [closure(a, side) for a in act]
        if max(c) - min(c) >= MIN_RANGE_M:
            thr[side] = 0.5 * (min(c) + max(c))
    l1 = pos = rotd = tip = 0.0
    steps = agree = scored = 0
    for t, chunk in chunks:
        for k, p in enumerate(chunk):
            if t + k >= len(act):
                break
            a = act[t + k]
            steps += 1
            l1 += float(np.abs(p - a).mean())
            for side in SIDES:
                pos += 1e3 * float(np.linalg.norm(p[sl(f"{side}_wrist_pos_m")] - a[sl(f"{side}_wrist_pos_m")]))
                rotd += angle_deg(from_rot6d(p[sl(f"{side}_wrist_rot6d")]), from_rot6d(a[sl(f"{side}_wrist_rot6d")]))
                for f in FINGERS:
                    tip += 1e3 * float(np.linalg.norm(p[sl(f"{side}_{f}_tip_pos_m")] - a[sl(f"{side}_{f}_tip_pos_m")]))
                if side in thr:
                    scored += 1
                    agree += (closure(p, side) < thr[side]) == (closure(a, side) < thr[side])
    out = {"points": len(chunks), "steps": steps, "l1": l1 / steps, "wrist_pos_mm": pos / (2 * steps),
           "wrist_rot_deg": rotd / (2 * steps), "tip_mm": tip / (10 * steps),
           "hand_agreement": agree / scored if scored else None}
    g = grasp["frame"]
    cover = [(t, c) for t, c in chunks if t <= g and g - t < len(c)]
    t, c = max(cover, key=lambda x: x[0])
    p = c[g - t]
    goal = 1e3 * float(np.linalg.norm(p[sl("right_wrist_pos_m")] - np.array(grasp["wrist_pos_m_unified"])))
    closed = closure(p, "right") < thr["right"] if "right" in thr else None
    out.update(goal_mm=goal, grasp_closed=closed, success=goal <= SUCCESS_MM and (closed if closed is not None else True))
    return out


def wilson(k, n, z=1.959963984540054):
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return [max(0.0, centre - half), min(1.0, centre + half)]


def main():
    out = Path(sys.argv[1] if len(sys.argv) > 1 else ROOT / "tests/data/evaluate/cases.json")
    rng = np.random.default_rng(20261217)
    axes = ["id", "id", "ood_background", "ood_placement", None]  # the last: a training episode
    eps = [episode(k, [40, 31, 36, 41, 25][k], rng, axes[k], constant_left=(k == 2)) for k in range(5)]
    expected = {}
    for model in ("oracle", "hold"):
        per = {}
        for e in eps:
            if e["split"] is None:
                continue
            act, state = np.array(e["action"]), np.array(e["state"])
            chunks = []
            for t in range(0, len(act), CHUNK - MARGIN):
                if model == "oracle":
                    chunks.append((t, [act[min(t + k, len(act) - 1)] for k in range(CHUNK)]))
                else:
                    chunks.append((t, [state[0]] * CHUNK))
            per[e["id"]] = score(act, chunks, e["grasp"])
        cells = {}
        for axis in AXES:
            sel = [per[e["id"]] for e in eps if e["axis"] == axis]
            if not sel:
                continue
            k = sum(1 for m in sel if m["success"])
            cells[axis] = {"episodes": len(sel), "successes": k, "wilson95": wilson(k, len(sel)),
                           "goal_mm": float(np.mean([m["goal_mm"] for m in sel])),
                           "l1": float(np.mean([m["l1"] for m in sel]))}
        expected[model] = {"episodes": per, "by_axis": cells}
    doc = {"generator": "scripts/evaluate_reference.py", "numpy": np.__version__,
           "params": {"baseline_chunk": CHUNK, "replan_margin": MARGIN, "success_mm": SUCCESS_MM},
           "episodes": eps, "expected": expected}
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(doc) + "\n")
    print(f"wrote {out}: {len(eps)} episodes; hold success {[m['success'] for m in expected['hold']['episodes'].values()]}")


if __name__ == "__main__":
    main()
