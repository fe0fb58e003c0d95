#!/usr/bin/env python3
"""Independent-oracle forward-kinematics fixtures for the H1 / H1_2 + Inspire URDFs.

Writes, for each robot below, tests/data/kinematics/<robot>.fk.json holding pinocchio's
frame placements (data.oMf, expressed in the fixed root link `pelvis`) for 61 joint
configurations, plus the HAT retargeting "hat_state" derived from them. The Rust kinematics
code is tested against these files without needing Python.

How to rerun (Python 3.11; PyPI only, no other network access needed)::

    python3 -m venv /tmp/venv-pin && /tmp/venv-pin/bin/pip install pin==4.1.0 numpy
    cd <repo root>
    /tmp/venv-pin/bin/python scripts/fk_fixtures.py

The output is deterministic: rerunning with the same pinocchio/numpy versions gives
byte-identical JSON (a fresh numpy Generator seeded with SEED is used per robot; no
timestamps are written).

Conventions
-----------
* Model: ``pinocchio.buildModelFromUrdf(path)`` -- fixed base (no root joint), kinematics
  only (no meshes / geometry). Its joint order (``model.names[1:]``) is urdfdom's tree
  traversal with children sorted by joint name, which differs from the URDF document order;
  both orders are written.
* Mimic joints: pinocchio's default URDF parser makes them ordinary independent joints. That
  default is kept and they are sampled independently (``"mimic_handling": "independent"``).
  The ``<mimic>`` declarations are parsed from the XML separately into ``"mimic"``.
* Configurations: config 0 is all zeros; configs 1..60 draw, per config, one vector
  ``rng.uniform(lower, upper)`` over the actuated joints in pinocchio order, with
  [lower, upper] the model's (= URDF's) position limits ([-pi, pi] for ``continuous``).
* Tip frames: the HAT URDF has fixed ``X_<finger>_tip`` links; their body frames are used as
  they are. For the two Unitree URDFs, OP_FRAMEs with the same names are added, attached to
  ``X_thumb_distal`` / ``X_<finger>_intermediate`` with placement
  ``(body frame placement of that link) * SE3(I, offset)`` (offsets in TIP_OFFSETS_LEFT,
  y negated on the right side).
* ``"R"`` matrices are row-major: R[i][j] = row i, column j. Floats are written with
  Python's shortest round-trip repr (no rounding).
* hat_state (HEAD_POS, SCALES below), per side with hand base placement (p_b, R_b) and tip
  positions p_i, all in the pelvis frame:
    wrist_pos   = p_b - HEAD_POS
    wrist_rot6d = first two ROWS of R_b, row-major
    tips_hat    = ((p_i / SCALES[i]) - p_b) @ R_b    (HAT's quirk: scale before subtracting)
    tips_clean  = (p_i - p_b) @ R_b

Self-check: an independent numpy FK (URDF origins xyz/rpy, rpy fixed-axis X-Y-Z, i.e.
R = Rz(y) Ry(p) Rx(r), times Rodrigues rotations about the joint axes, tips from the
offsets/URDF tip joints) is compared with pinocchio for every written frame and config;
the script fails if any difference exceeds 1e-12.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import sys
import tempfile
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pinocchio as pin

SEED = 20261213
N_RANDOM = 60
TOL = 1e-12
ROOT_LINK = "pelvis"
TORSO_LINK = "torso_link"
HEAD_POS = np.array([0.2, 0.0, 0.5])
SCALES = np.array([1.1, 1.1, 1.1, 1.1, 1.2])  # thumb, index, middle, ring, pinky
FINGERS = ["thumb", "index", "middle", "ring", "pinky"]
TIP_OFFSETS_LEFT = {
    "thumb": (0.015, -0.013, -0.004),
    "index": (-0.005, -0.04, -0.004),
    "middle": (-0.005, -0.045, -0.004),
    "ring": (-0.002, -0.04, -0.004),
    "pinky": (-0.002, -0.032, -0.004),
}
SIDES = [("L", "left"), ("R", "right")]

ROBOTS = [
    # (name, urdf path relative to repo root, tips present in the URDF?)
    ("h1_inspire_hat", "stages/hp-core/robots/h1_inspire_hat/h1_inspire.urdf", True),
    ("h1_2_inspire", "stages/hp-core/robots/h1_2_inspire/h1_2.urdf", False),
    ("h1_inspire", "stages/hp-core/robots/h1_inspire/h1_with_hand.urdf", False),
]

REPO_ROOT = Path(__file__).resolve().parent.parent
OUT_DIR = REPO_ROOT / "tests" / "data" / "kinematics"


def tip_offset(prefix: str, finger: str) -> np.ndarray:
    x, y, z = TIP_OFFSETS_LEFT[finger]
    return np.array([x, -y if prefix == "R" else y, z])


def tip_parent_link(prefix: str, finger: str) -> str:
    return f"{prefix}_thumb_distal" if finger == "thumb" else f"{prefix}_{finger}_intermediate"


# --------------------------------------------------------------------------- URDF XML


def parse_vec(s: str | None, default: tuple[float, float, float]) -> np.ndarray:
    if s is None:
        return np.array(default, dtype=float)
    vals = [float(t) for t in s.split()]
    assert len(vals) == 3, s
    return np.array(vals, dtype=float)


class UrdfJoint:
    def __init__(self, el: ET.Element):
        self.name = el.get("name")
        self.type = el.get("type")
        self.parent = el.find("parent").get("link")
        self.child = el.find("child").get("link")
        o = el.find("origin")
        self.xyz = parse_vec(None if o is None else o.get("xyz"), (0.0, 0.0, 0.0))
        self.rpy = parse_vec(None if o is None else o.get("rpy"), (0.0, 0.0, 0.0))
        a = el.find("axis")
        self.axis = parse_vec(None if a is None else a.get("xyz"), (1.0, 0.0, 0.0))
        lim = el.find("limit")
        self.lower = None if lim is None or lim.get("lower") is None else float(lim.get("lower"))
        self.upper = None if lim is None or lim.get("upper") is None else float(lim.get("upper"))
        m = el.find("mimic")
        self.mimic = None
        if m is not None:
            self.mimic = {
                "joint": m.get("joint"),
                "multiplier": float(m.get("multiplier", "1")),
                "offset": float(m.get("offset", "0")),
            }


class UrdfTree:
    def __init__(self, path: Path):
        # ElementTree drops comments (the commented-out floating_base_joint) and normalises
        # CRLF line endings, so both are harmless here.
        root = ET.parse(path).getroot()
        self.links = [l.get("name") for l in root.findall("link")]
        self.joints = [UrdfJoint(j) for j in root.findall("joint")]
        self.by_child = {j.child: j for j in self.joints}
        self.by_name = {j.name: j for j in self.joints}
        assert len(self.by_child) == len(self.joints), "link with two parent joints"

    def actuated(self) -> list[UrdfJoint]:
        return [j for j in self.joints if j.type != "fixed"]

    def chain_to(self, link: str, stop: str) -> list[str]:
        """Links strictly below `stop` down to and including `link`, top-down."""
        out = []
        cur = link
        while cur != stop:
            out.append(cur)
            if cur not in self.by_child:
                raise ValueError(f"{stop} is not an ancestor of {link}")
            cur = self.by_child[cur].parent
        return out[::-1]

    def joints_from_root(self, link: str) -> list[UrdfJoint]:
        out = []
        cur = link
        while cur in self.by_child:
            j = self.by_child[cur]
            out.append(j)
            cur = j.parent
        assert cur == ROOT_LINK, (link, cur)
        return out[::-1]


# --------------------------------------------------------------------------- numpy FK


def rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rpy_matrix(rpy: np.ndarray) -> np.ndarray:
    r, p, y = rpy
    return rot_z(y) @ rot_y(p) @ rot_x(r)


def axis_angle(axis: np.ndarray, q: float) -> np.ndarray:
    k = axis / np.linalg.norm(axis)
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + math.sin(q) * K + (1.0 - math.cos(q)) * (K @ K)


def numpy_fk(tree: UrdfTree, link: str, q: dict[str, float]) -> tuple[np.ndarray, np.ndarray]:
    R = np.eye(3)
    p = np.zeros(3)
    for j in tree.joints_from_root(link):
        Ro = rpy_matrix(j.rpy)
        p = p + R @ j.xyz
        R = R @ Ro
        if j.type in ("revolute", "continuous"):
            R = R @ axis_angle(j.axis, q[j.name])
        elif j.type == "prismatic":
            p = p + R @ (j.axis / np.linalg.norm(j.axis)) * q[j.name]
        elif j.type != "fixed":
            raise ValueError(f"unsupported joint type {j.type} ({j.name})")
    return p, R


# --------------------------------------------------------------------------- pinocchio


def build_model(path: Path) -> tuple[pin.Model, list[str]]:
    """buildModelFromUrdf with urdfdom's C++ stderr captured (nameless <material> errors)."""
    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile(mode="w+b") as tmp:
        os.dup2(tmp.fileno(), 2)
        try:
            model = pin.buildModelFromUrdf(str(path))
        finally:
            os.dup2(saved, 2)
            os.close(saved)
        tmp.seek(0)
        err = tmp.read().decode("utf-8", "replace").splitlines()
    return model, err


def frame_id(model: pin.Model, name: str, ftype=None) -> int:
    if ftype is None:
        ids = [i for i, f in enumerate(model.frames) if f.name == name]
    else:
        ids = [i for i, f in enumerate(model.frames) if f.name == name and f.type == ftype]
    assert len(ids) == 1, (name, ftype, ids)
    return ids[0]


def add_tip_frames(model: pin.Model) -> None:
    for prefix, _ in SIDES:
        for finger in FINGERS:
            name = f"{prefix}_{finger}_tip"
            assert not any(f.name == name for f in model.frames), name
            body = model.frames[frame_id(model, tip_parent_link(prefix, finger), pin.FrameType.BODY)]
            parent_frame = frame_id(model, body.name, pin.FrameType.BODY)
            placement = body.placement * pin.SE3(np.eye(3), tip_offset(prefix, finger))
            model.addFrame(
                pin.Frame(name, body.parentJoint, parent_frame, placement, pin.FrameType.OP_FRAME)
            )


def check_hat_tips(tree: UrdfTree) -> list[str]:
    notes = []
    for prefix, _ in SIDES:
        for finger in FINGERS:
            link = f"{prefix}_{finger}_tip"
            j = tree.by_child.get(link)
            if j is None:
                notes.append(f"NOTE: {link} missing from URDF")
                continue
            want_parent = tip_parent_link(prefix, finger)
            if j.type != "fixed" or j.parent != want_parent:
                notes.append(f"NOTE: {link}: joint {j.name} type={j.type} parent={j.parent}, expected fixed/{want_parent}")
            if not np.array_equal(j.xyz, tip_offset(prefix, finger)) or np.any(j.rpy != 0.0):
                notes.append(f"NOTE: {link}: URDF offset xyz={j.xyz.tolist()} rpy={j.rpy.tolist()} differs from expected {tip_offset(prefix, finger).tolist()}")
    return notes


def ff(x) -> float:
    return float(x)


def placement_json(M: pin.SE3) -> dict:
    return {
        "p": [ff(v) for v in M.translation],
        "R": [[ff(M.rotation[i, j]) for j in range(3)] for i in range(3)],
    }


def hat_state(oMf: dict[str, pin.SE3]) -> dict:
    out = {}
    for prefix, side in SIDES:
        base = oMf[f"{prefix}_hand_base_link"]
        p_b = np.array(base.translation)
        R_b = np.array(base.rotation)
        tips = np.array([np.array(oMf[f"{prefix}_{f}_tip"].translation) for f in FINGERS])
        tips_hat = ((tips / SCALES[:, None]) - p_b) @ R_b
        tips_clean = (tips - p_b) @ R_b
        out[f"{side}_wrist_pos"] = [ff(v) for v in (p_b - HEAD_POS)]
        out[f"{side}_wrist_rot6d"] = [ff(R_b[0, 0]), ff(R_b[0, 1]), ff(R_b[0, 2]),
                                      ff(R_b[1, 0]), ff(R_b[1, 1]), ff(R_b[1, 2])]
        out[f"{side}_tips_hat"] = [[ff(v) for v in row] for row in tips_hat]
        out[f"{side}_tips_clean"] = [[ff(v) for v in row] for row in tips_clean]
    return out


# --------------------------------------------------------------------------- main


def process(robot: str, rel: str, has_tips: bool) -> tuple[float, list[str]]:
    path = REPO_ROOT / rel
    raw = path.read_bytes()
    notes = []
    if b"\r\n" in raw:
        notes.append("CRLF line endings")
    tree = UrdfTree(path)
    model, urdf_err = build_model(path)
    if urdf_err:
        n_mat = sum("material must contain a name" in l for l in urdf_err)
        notes.append(f"urdfdom printed {len(urdf_err)} stderr lines ({n_mat} 'Visual material must contain a name attribute')")

    # Fixed base: every pinocchio joint is a 1-DoF URDF joint.
    names = list(model.names)[1:]
    urdf_actuated = [j.name for j in tree.actuated()]
    assert sorted(names) == sorted(urdf_actuated), (robot, set(names) ^ set(urdf_actuated))

    if has_tips:
        notes += check_hat_tips(tree)
    else:
        add_tip_frames(model)
    data = model.createData()

    # Joint sampling layout.
    lower, upper, cont = [], [], []
    for jid in range(1, model.njoints):
        jm = model.joints[jid]
        jn = model.names[jid]
        ut = tree.by_name[jn]
        if jm.nq == 1 and jm.nv == 1:
            lo = ff(model.lowerPositionLimit[jm.idx_q])
            hi = ff(model.upperPositionLimit[jm.idx_q])
            if ut.type == "continuous":
                lo, hi = -math.pi, math.pi
            else:
                assert (lo, hi) == (ut.lower, ut.upper), (jn, lo, hi, ut.lower, ut.upper)
            cont.append(False)
        elif jm.nq == 2 and jm.nv == 1:  # continuous (cos, sin) joint
            lo, hi = -math.pi, math.pi
            cont.append(True)
        else:
            raise ValueError(f"unsupported joint {jn} ({jm.shortname()})")
        assert lo <= hi, (jn, lo, hi)
        if not (lo <= 0.0 <= hi):
            notes.append(f"zero outside limits for {jn}: [{lo}, {hi}]")
        lower.append(lo)
        upper.append(hi)
    lower_a = np.array(lower)
    upper_a = np.array(upper)

    def to_q(theta: np.ndarray) -> np.ndarray:
        q = np.zeros(model.nq)
        for k, jid in enumerate(range(1, model.njoints)):
            jm = model.joints[jid]
            if cont[k]:
                q[jm.idx_q] = math.cos(theta[k])
                q[jm.idx_q + 1] = math.sin(theta[k])
            else:
                q[jm.idx_q] = theta[k]
        return q

    # Frames to report.
    frames = [TORSO_LINK]
    for prefix, _ in SIDES:
        chain = tree.chain_to(f"{prefix}_hand_base_link", TORSO_LINK)
        assert chain[-1] == f"{prefix}_hand_base_link"
        frames += chain
        frames += [f"{prefix}_{f}_tip" for f in FINGERS]
    fids = {}
    for name in frames:
        if name.endswith("_tip") and not has_tips:
            fids[name] = frame_id(model, name, pin.FrameType.OP_FRAME)
        else:
            fids[name] = frame_id(model, name, pin.FrameType.BODY)

    # For the numpy check: tip link -> (parent link, offset).
    def np_frame(name: str, qd: dict[str, float]) -> tuple[np.ndarray, np.ndarray]:
        if name.endswith("_tip") and not has_tips:
            prefix, finger, _ = name.split("_")
            p, R = numpy_fk(tree, tip_parent_link(prefix, finger), qd)
            return p + R @ tip_offset(prefix, finger), R
        return numpy_fk(tree, name, qd)

    rng = np.random.default_rng(SEED)
    thetas = [np.zeros(len(names))]
    for _ in range(N_RANDOM):
        thetas.append(rng.uniform(lower_a, upper_a))

    configs = []
    max_diff = 0.0
    for theta in thetas:
        q = to_q(theta)
        pin.forwardKinematics(model, data, q)
        pin.updateFramePlacements(model, data)
        qd = {n: ff(t) for n, t in zip(names, theta)}
        oMf = {n: pin.SE3(data.oMf[fids[n]]) for n in frames}
        for n in frames:
            p_np, R_np = np_frame(n, qd)
            d = max(np.max(np.abs(p_np - oMf[n].translation)), np.max(np.abs(R_np - oMf[n].rotation)))
            max_diff = max(max_diff, float(d))
        configs.append({
            "q": qd,
            "frames": {n: placement_json(oMf[n]) for n in frames},
            "hat_state": hat_state(oMf),
        })
    if max_diff > TOL:
        raise SystemExit(f"{robot}: numpy FK disagrees with pinocchio by {max_diff:.3e} > {TOL}")

    if robot == "h1_inspire_hat":
        p0 = configs[0]["frames"]["L_hand_base_link"]["p"]
        print(f"  {robot} q=0 L_hand_base_link p = {p0}")

    header = {
        "generator": "scripts/fk_fixtures.py",
        "pinocchio_version": pin.__version__,
        "numpy_version": np.__version__,
        "seed": SEED,
        "robot": robot,
        "urdf": rel,
        "urdf_sha256": hashlib.sha256(raw).hexdigest(),
        "root": ROOT_LINK,
        "mimic_handling": "independent",
        "nq": int(model.nq),
        "joint_order_pinocchio": names,
        "joint_order_urdf_file": urdf_actuated,
        "limits": {n: [lo, hi] for n, lo, hi in zip(names, lower, upper)},
        "mimic": {j.name: j.mimic for j in tree.joints if j.mimic is not None},
        "frames": frames,
    }
    dump = lambda o: json.dumps(o, indent=None, separators=(",", ":"), allow_nan=False)
    lines = ["{"]
    for k, v in header.items():
        lines.append(f"{json.dumps(k)}:{dump(v)},")
    lines.append('"configs":[')
    lines.append(",\n".join(dump(c) for c in configs))
    lines.append("]")
    lines.append("}")
    text = "\n".join(lines) + "\n"
    json.loads(text)  # well-formed
    OUT_DIR.mkdir(parents=True, exist_ok=True)
    out = OUT_DIR / f"{robot}.fk.json"
    out.write_text(text, encoding="utf-8", newline="\n")
    print(f"  wrote {out.relative_to(REPO_ROOT)} ({len(text.encode())} bytes), nq={model.nq}, "
          f"{len(configs)} configs, {len(frames)} frames, numpy-vs-pinocchio max diff {max_diff:.3e}")
    return max_diff, notes


def main() -> None:
    print(f"pinocchio {pin.__version__}, numpy {np.__version__}, seed {SEED}")
    for robot, rel, has_tips in ROBOTS:
        print(f"{robot}: {rel}")
        _, notes = process(robot, rel, has_tips)
        for n in notes:
            print(f"  note: {n}")


if __name__ == "__main__":
    main()
