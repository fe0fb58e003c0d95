#!/usr/bin/env python3
"""Independent-oracle forward-kinematics fixtures for the H1 / H1_2 + Inspire URDFs.

Writes, for each robot below, tests/data/kinematics/<robot>.fk.json holding pinocchio's
frame placements (data.oMf, expressed in the fixed root link `pelvis`) for 70 joint
configurations, plus the HAT retargeting "hat_state" derived from them. The Rust kinematics
code is tested against these files without needing Python.

URDFs (hp-core crate): libs/hp-core/robots/{h1_inspire_hat/h1_inspire.urdf,
h1_2_inspire/h1_2.urdf, h1_inspire/h1_with_hand.urdf}.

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
  Configs 61..69 (three groups of three, drawn after those from the same generator) test
  that the fingertips ignore the arm. Per group, in draw order: a hand pose
  ``rng.uniform(lower, upper)`` of which only the 24 hand joints (both sides) are kept,
  ``frac = rng.uniform(0.7, 0.9, n)``, ``up = rng.integers(0, 2, n)``, and an arm pose
  ``rng.uniform(lower, upper)``. The group's configs are
    (a) the hand pose, every other joint (legs, torso, arms) at 0;
    (b) the same hand joints, every other joint at ``frac * (upper if up else lower)``,
        i.e. 70-90 % of the way from 0 to one of its limits;
    (c) the same hand joints, every other joint at the random arm pose.
  The top-level ``"arm_only_pairs"`` lists [i, j] for (a, b) and (a, c): configs i and j
  differ only in non-hand joints, so their ``tips_hat`` must be identical while their
  ``tips_hat_full_arm`` differ.
* Hand joints (top-level ``"hand_joints"``, in each reduced model's joint order): the 12
  actuated joints below ``L_hand_base_link`` / ``R_hand_base_link`` (6 independent + 6
  mimic; all free, see above).
* Tip frames: the HAT URDF has fixed ``X_<finger>_tip`` links; their body frames are used as
  they are. For the two Unitree URDFs, OP_FRAMEs with the same names are added, attached to
  ``X_thumb_distal`` / ``X_<finger>_intermediate`` with placement
  ``(body frame placement of that link) * SE3(I, offset)`` (offsets in TIP_OFFSETS_LEFT,
  y negated on the right side).
* ``"R"`` matrices are row-major: R[i][j] = row i, column j. Floats are written with
  Python's shortest round-trip repr (no rounding).
* hat_state (HEAD_POS, SCALES below), per side. (p_b, R_b) is the hand base placement and
  p_i the tip positions of the FULL model at the config, all in the pelvis frame:
    wrist_pos   = p_b - HEAD_POS
    wrist_rot6d = first two ROWS of R_b, row-major
    tips_clean  = (p_i - p_b) @ R_b                  (unscaled, full model, actual arm)
  ``tips_hat`` transcribes the authors' ``HandInterface`` (RogerQi/human-policy,
  cet/utils_fk.py): per side, ``pin.buildReducedModel(full_model, other_joints, zeros)``
  keeps only that side's 12 hand joints free and locks EVERY other joint (legs, torso, both
  arms, the other hand) at 0. The hand base pose (t_base, R_base) of
  ``X_hand_base_link`` in the reduced model's root frame (= pelvis) is computed ONCE, at
  ``pin.neutral(reduced_model)``. Per config the tip frames' positions r_i come from
  ``pin.framesForwardKinematics`` on the reduced model with the config's 12 hand joint
  values (mapped by name), and
    tips_hat    = (r_i / SCALES[i] - t_base) @ R_base  (row vector times R; HAT's quirk:
                  the scale divides the root-frame position before t_base is subtracted)
  so tips_hat depends on the hand joints only, never on the arm. The reduced models'
  neutral base placements are written to the top-level ``"hand_base_neutral"``.
    tips_hat_full_arm = ((p_i / SCALES[i]) - p_b) @ R_b
  is SUPERSEDED: this file's earlier ``tips_hat`` formula (full model at the actual arm
  configuration, scale then subtract). It equals tips_hat only when every non-hand joint
  is 0 and differs by ~0.1-0.2 m once the arm and torso move (up to 0.19 m in these
  files); it is kept so that a test can show the old path fails. Do not implement it.

Self-check: an independent numpy FK (URDF origins xyz/rpy, rpy fixed-axis X-Y-Z, i.e.
R = Rz(y) Ry(p) Rx(r), times Rodrigues rotations about the joint axes, tips from the
offsets/URDF tip joints) is compared with pinocchio for every written frame and config.
The same numpy FK, with every non-hand joint forced to 0 and the hand base taken at q = 0,
recomputes tips_hat and is compared with the reduced pinocchio models. The script also
checks that tips_hat == tips_hat_full_arm when all non-hand joints are 0, that tips_hat
agrees within each arm-only pair, and that tips_hat_full_arm differs there by > 1e-3 m.
It fails if any agreement check exceeds 1e-12.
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
N_HAND_POSES = 3  # arm-only groups (a), (b), (c) appended after the random configs
FAR_FRAC = (0.7, 0.9)  # (b): non-hand joints at this fraction of the way to a limit
MIN_OLD_DIFF = 1e-3  # tips_hat_full_arm must differ by more than this within a pair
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
    ("h1_inspire_hat", "libs/hp-core/robots/h1_inspire_hat/h1_inspire.urdf", True),
    ("h1_2_inspire", "libs/hp-core/robots/h1_2_inspire/h1_2.urdf", False),
    ("h1_inspire", "libs/hp-core/robots/h1_inspire/h1_with_hand.urdf", False),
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

    def hand_joints(self, prefix: str) -> set[str]:
        """Actuated joints below `<prefix>_hand_base_link` (the Inspire hand of that side)."""
        base = f"{prefix}_hand_base_link"
        out = set()
        for j in self.actuated():
            if any(a.parent == base for a in self.joints_from_root(j.child)):
                out.add(j.name)
        return out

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


class HandInterface:
    """The authors' fingertip FK (``HandInterface``, RogerQi/human-policy cet/utils_fk.py).

    A reduced model of `full` in which only the actuated joints below
    ``<prefix>_hand_base_link`` stay free and every other joint is locked at 0; the hand
    base pose is taken once, at the reduced model's neutral configuration.
    """

    def __init__(self, full: pin.Model, tree: UrdfTree, prefix: str, tip_ftype) -> None:
        self.prefix = prefix
        hand = tree.hand_joints(prefix)
        assert len(hand) == 12 and all(n.startswith(prefix + "_") for n in hand), (prefix, hand)
        lock = [jid for jid in range(1, full.njoints) if full.names[jid] not in hand]
        assert len(lock) == full.njoints - 1 - len(hand)
        q_lock = np.zeros(full.nq)
        assert np.array_equal(q_lock, pin.neutral(full))  # no continuous (cos, sin) joints
        self.model = pin.buildReducedModel(full, lock, q_lock)
        self.data = self.model.createData()
        self.joint_names = list(self.model.names)[1:]
        assert sorted(self.joint_names) == sorted(hand), (prefix, self.joint_names)
        for jid in range(1, self.model.njoints):
            jm = self.model.joints[jid]
            assert jm.nq == 1 and jm.nv == 1, (self.model.names[jid], jm.shortname())
        # Tip frames: the full model's frames (URDF links or the added OP_FRAMEs) are carried
        # over by buildReducedModel; look them up by name and type.
        self.base_fid = frame_id(self.model, f"{prefix}_hand_base_link", pin.FrameType.BODY)
        self.tip_fids = [frame_id(self.model, f"{prefix}_{f}_tip", tip_ftype) for f in FINGERS]
        pin.framesForwardKinematics(self.model, self.data, pin.neutral(self.model))
        base = self.data.oMf[self.base_fid]
        self.base_neutral = pin.SE3(base)
        self.t_base = np.array(base.translation)
        self.R_base = np.array(base.rotation)

    def q(self, qd: dict[str, float]) -> np.ndarray:
        q = np.zeros(self.model.nq)
        for jid in range(1, self.model.njoints):
            q[self.model.joints[jid].idx_q] = qd[self.model.names[jid]]
        return q

    def tip_positions(self, qd: dict[str, float]) -> np.ndarray:
        """(5, 3) tip positions in the reduced model's root frame (pelvis), thumb first."""
        pin.framesForwardKinematics(self.model, self.data, self.q(qd))
        return np.array([np.array(self.data.oMf[f].translation) for f in self.tip_fids])

    def tips_hat(self, qd: dict[str, float]) -> np.ndarray:
        p = self.tip_positions(qd)
        return (p / SCALES[:, None] - self.t_base) @ self.R_base


def rows(a: np.ndarray) -> list[list[float]]:
    return [[ff(v) for v in row] for row in a]


def hat_state(oMf: dict[str, pin.SE3], hands: dict[str, HandInterface],
              qd: dict[str, float]) -> tuple[dict, dict[str, np.ndarray], dict[str, np.ndarray]]:
    """hat_state of one config, plus per side the new and the superseded tips arrays."""
    out = {}
    new, old = {}, {}
    for prefix, side in SIDES:
        base = oMf[f"{prefix}_hand_base_link"]
        p_b = np.array(base.translation)
        R_b = np.array(base.rotation)
        tips = np.array([np.array(oMf[f"{prefix}_{f}_tip"].translation) for f in FINGERS])
        new[side] = hands[prefix].tips_hat(qd)
        old[side] = ((tips / SCALES[:, None]) - p_b) @ R_b  # superseded formula
        tips_clean = (tips - p_b) @ R_b
        out[f"{side}_wrist_pos"] = [ff(v) for v in (p_b - HEAD_POS)]
        out[f"{side}_wrist_rot6d"] = [ff(R_b[0, 0]), ff(R_b[0, 1]), ff(R_b[0, 2]),
                                      ff(R_b[1, 0]), ff(R_b[1, 1]), ff(R_b[1, 2])]
        out[f"{side}_tips_hat"] = rows(new[side])
        out[f"{side}_tips_clean"] = rows(tips_clean)
        out[f"{side}_tips_hat_full_arm"] = rows(old[side])
    return out, new, old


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
    tip_ftype = pin.FrameType.BODY if has_tips else pin.FrameType.OP_FRAME
    hands = {prefix: HandInterface(model, tree, prefix, tip_ftype) for prefix, _ in SIDES}
    hand_all = set().union(*(h.joint_names for h in hands.values()))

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

    n_j = len(names)
    rng = np.random.default_rng(SEED)
    thetas = [np.zeros(n_j)]
    for _ in range(N_RANDOM):
        thetas.append(rng.uniform(lower_a, upper_a))
    # Arm-only groups: (a) hand pose with everything else at 0, (b) same hand, the rest far
    # from 0, (c) same hand, the rest random. Drawn after the random configs so those stay.
    is_hand = np.array([n in hand_all for n in names])
    assert int(is_hand.sum()) == 24
    assert np.all(lower_a <= 0.0) and np.all(upper_a >= 0.0), "0 outside some limits"
    arm_only_pairs = []
    for _ in range(N_HAND_POSES):
        hand_pose = rng.uniform(lower_a, upper_a)
        frac = rng.uniform(FAR_FRAC[0], FAR_FRAC[1], size=n_j)
        up = rng.integers(0, 2, size=n_j)
        arm_pose = rng.uniform(lower_a, upper_a)
        far = frac * np.where(up == 1, upper_a, lower_a)
        assert np.all(lower_a <= far) and np.all(far <= upper_a)
        ia = len(thetas)
        thetas.append(np.where(is_hand, hand_pose, 0.0))
        thetas.append(np.where(is_hand, hand_pose, far))
        thetas.append(np.where(is_hand, hand_pose, arm_pose))
        arm_only_pairs += [[ia, ia + 1], [ia, ia + 2]]

    # numpy reference for tips_hat: hand base at q = 0.
    q_zero = {n: 0.0 for n in names}
    np_base0 = {prefix: numpy_fk(tree, f"{prefix}_hand_base_link", q_zero) for prefix, _ in SIDES}
    reduced_diff = 0.0
    for prefix, _ in SIDES:
        t_np, R_np = np_base0[prefix]
        h = hands[prefix]
        reduced_diff = max(reduced_diff, float(np.max(np.abs(t_np - h.t_base))),
                           float(np.max(np.abs(R_np - h.R_base))))

    configs = []
    news, olds = [], []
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
        hs, new, old = hat_state(oMf, hands, qd)
        # numpy: tips with every non-hand joint forced to 0, base at q = 0.
        qd_hand = {n: (v if n in hand_all else 0.0) for n, v in qd.items()}
        for prefix, side in SIDES:
            t_np, R_np = np_base0[prefix]
            p_np = np.array([np_frame(f"{prefix}_{f}_tip", qd_hand)[0] for f in FINGERS])
            p_pin = hands[prefix].tip_positions(qd)
            tips_np = (p_np / SCALES[:, None] - t_np) @ R_np
            reduced_diff = max(reduced_diff, float(np.max(np.abs(p_np - p_pin))),
                               float(np.max(np.abs(tips_np - new[side]))))
        news.append(new)
        olds.append(old)
        configs.append({
            "q": qd,
            "frames": {n: placement_json(oMf[n]) for n in frames},
            "hat_state": hs,
        })
    if max_diff > TOL:
        raise SystemExit(f"{robot}: numpy FK disagrees with pinocchio by {max_diff:.3e} > {TOL}")
    if reduced_diff > TOL:
        raise SystemExit(f"{robot}: numpy tips_hat disagrees with the reduced pinocchio models "
                         f"by {reduced_diff:.3e} > {TOL}")

    def tips_dmax(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> float:
        return max(float(np.max(np.abs(a[s] - b[s]))) for _, s in SIDES)

    # New == superseded wherever every non-hand joint is 0 (config 0 and the (a) configs).
    zero_rest = [c for c, th in enumerate(thetas) if np.all(th[~is_hand] == 0.0)]
    assert 0 in zero_rest and all(a in zero_rest for a, _ in arm_only_pairs), zero_rest
    d_zero = max(tips_dmax(news[c], olds[c]) for c in zero_rest)
    if d_zero > TOL:
        raise SystemExit(f"{robot}: tips_hat != tips_hat_full_arm with the rest at 0 ({d_zero:.3e})")
    old_vs_new = max(tips_dmax(n, o) for n, o in zip(news, olds))
    pair_new, pair_old_min, pair_old_max = 0.0, math.inf, 0.0
    for i, j in arm_only_pairs:
        assert np.array_equal(thetas[i][is_hand], thetas[j][is_hand])
        assert not np.array_equal(thetas[i][~is_hand], thetas[j][~is_hand])
        pair_new = max(pair_new, tips_dmax(news[i], news[j]))
        d_old = tips_dmax(olds[i], olds[j])
        pair_old_min = min(pair_old_min, d_old)
        pair_old_max = max(pair_old_max, d_old)
    if pair_new > TOL:
        raise SystemExit(f"{robot}: tips_hat differs within an arm-only pair ({pair_new:.3e})")
    if pair_old_min <= MIN_OLD_DIFF:
        raise SystemExit(f"{robot}: tips_hat_full_arm differs by only {pair_old_min:.3e} in a pair")
    print(f"  {robot}: max |tips_hat_full_arm - tips_hat| over all configs {old_vs_new:.6f} m; "
          f"with the rest at 0 {d_zero:.3e}; numpy-vs-reduced max diff {reduced_diff:.3e}")
    print(f"  {robot}: arm-only pairs {arm_only_pairs}: tips_hat max diff {pair_new:.3e}, "
          f"tips_hat_full_arm max diff per pair in [{pair_old_min:.6f}, {pair_old_max:.6f}] m")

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
        "hand_joints": {side: hands[prefix].joint_names for prefix, side in SIDES},
        "hand_base_neutral": {side: placement_json(hands[prefix].base_neutral)
                              for prefix, side in SIDES},
        "arm_only_pairs": arm_only_pairs,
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
