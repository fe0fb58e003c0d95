#!/usr/bin/env python3
"""Independent oracle for the Inspire-hand vector retargeter (HAT's 7 vectors), via ``dex_retargeting``.

Writes ``tests/data/retarget/inspire_vectors.json`` (default mode) or, with ``--synth-episodes``,
``tests/data/retarget/inspire_vectors_synth.json`` (see "Synth mode" below): for a short left and
right hand trajectory (human WebXR landmarks already in the Inspire hand-base convention), the raw
optimum q* that
``dex_retargeting``'s nlopt/SLSQP ``VectorOptimizer`` finds for HAT's 7-vector objective
(/work/shared/reference/hat-reference.md section 5.2), that objective at q* as reported by the
optimizer AND recomputed here in numpy, the robot fingertip positions at q* and the 5
base->fingertip vector errors in mm. The Rust hand retargeter is tested against this file
without needing Python.

How to rerun (Python 3.11.7; PyPI only, no other network access; nothing is downloaded at
run time). ``dex_retargeting`` 0.5.0 imports ``torch`` and (in its bundled yourdfpy) ``six``
without declaring them, so both are installed explicitly (torch: the default PyPI wheel, CUDA
libraries included, about 5 GB on disk; only the CPU is used)::

    python3 -m venv /tmp/venv-dex
    /tmp/venv-dex/bin/pip install dex_retargeting==0.5.0 torch==2.15.0 six==1.17.0 \\
        pin==4.1.0 nlopt==2.11.0 numpy==2.4.6 pyyaml==6.0.5 lxml==6.2.1 anytree==2.13.0 \\
        pytransform3d==3.18.0 scipy==1.17.1
    cd <repo root>
    /tmp/venv-dex/bin/python scripts/hand_retarget_reference.py [--shared /work/shared]

Synth mode (``inspire_vectors_synth.json``) also needs ``pyarrow`` in the same venv
(``/tmp/venv-dex/bin/pip install pyarrow``; 26.0.1 was used) and the synth episodes, see below.

Deterministic: two runs give byte-identical JSON (checked with sha256). Keys are sorted,
floats are Python's shortest round-trip ``repr`` (never rounded, except the input landmarks,
see below), no timestamps, no absolute paths. torch runs on 1 CPU thread.

Inputs (paths relative to the shared folder, sha256 in the JSON)
------------------------------------------------------------------
* Robot: ``assets/robots/inspire_hand/inspire_hand_{left,right}.urdf`` (standalone Inspire
  hands, root link ``X_hand_base_link``, fixed tip links ``X_<finger>_tip``; kinematically
  identical to the hands of HAT's ``h1_inspire.urdf``). Because the root IS the hand base,
  every position/vector below is in the hand-base frame and HAT's "map the human targets into
  the model frame via the neutral hand-base pose" step is the identity. This equivalence is
  checked at run time: at every q* the 7 robot vectors are recomputed with the full
  ``assets/robots/h1_inspire_hat/h1_inspire.urdf`` (51 joints, everything but the 12 hand
  joints at 0) and rotated into its ``X_hand_base_link`` frame; the largest difference is
  written as ``checks.full_h1_urdf_max_abs_diff_m``.
* Vectors, scales, DexPilot thresholds, mimic factors: ``assets/robots/h1_inspire_hat/
  h1_inspire_sim.yml`` (HAT's config; its values are restated as constants below and the
  script asserts they match the yml).
* Human landmarks: keyframes from
  - ``oracle-data/webxr-hand-poses-iwer/iwer_hand_poses_left.json`` (IWER ``relaxed``,
    ``pinch``, ``point``; left hand only), converted as in OpenTeleVision's
    ``VuerPreprocessor`` (hat-reference.md section 1.3)::

        G  = grd_yup2grd_zup = [[0,0,-1],[-1,0,0],[0,1,0]]
        H  = hand2inspire    = [[0,-1,0],[0,0,-1],[1,0,0]]
        M' = G M G^-1  (every 4x4 joint pose, column-major offsetMatrix read as M = m.reshape(4,4).T)
        landmark_j = H^T . (M'_wrist^-1 . (t'_j, 1))[:3]        (t'_j = translation of M'_j = G t_j)

    which is the same as ``H^T G R_w^T (t_j - t_w)`` and maps WebXR wrist-local (x, y, z) to
    hand-base (y, z, x): wrist exactly 0, fingers along -y, left thumb on +z.
    The RIGHT hand is IWER's own mirror of the left preset: every column-major 16-vector is
    multiplied element-wise by [1,-1,-1,0, -1,1,1,0, -1,1,1,0, -1,1,1,1] (i.e. M -> S M S,
    S = diag(-1,1,1)) before the same conversion; in hand-base coordinates this negates z.
  - ``oracle-data/hat-ref-gestures/{record,drop}_gesture.npy`` (HAT's averaged Vision Pro
    gestures, already in that convention; rows 0..24 left, 25..49 right, used as they are).
    ``record`` is a fist (four fingers curled, thumb out), ``drop`` the index+pinky "horns".
  The same conventions hold for both sources (checked: left thumb tip z > 0, right z < 0, all
  fingertips at y < 0).
  - ``synthetic:tripod`` (the only made-up keyframe): that hand's ``record`` fist with ONLY the
    thumb tip (landmark 4) moved to the midpoint of the index and middle tips (landmarks 9,
    14), so that vector 7 (thumb -> middle) is also projected on both hands (no source pose
    brings the thumb to the middle finger; the IWER ``pinch`` only projects vector 6).
* Trajectory (per hand, 49 frames): keyframes relaxed -> pinch -> tripod -> record(fist) ->
  point -> drop -> relaxed (open -> pinch -> fist -> ...), STEPS = 8 frames per segment,
  frame ``8*s + k`` = ``(1 - a) * K_s + a * K_{s+1}`` with ``a = k / 8`` (k = 0..7), plus the
  final keyframe (= frame 0's pose).
  Landmark positions are interpolated linearly (bone lengths are not preserved; irrelevant
  for the retargeter). The interpolated landmarks are rounded to 1e-9 m (``round(x, 9)``,
  to keep the file small); everything downstream is computed from the rounded values that
  are written.

Objective and solver (what is run)
-----------------------------------
Per frame, human vectors ``v_h,i = X[task_i] - X[origin_i]`` (i = 1..7, indices below). For
i = 6, 7 (thumb tip -> index / middle tip): if ``||v_h,i|| <= 0.03`` (left) or ``<= 0.015``
(right) the target is ``t_i = (1e-4, 1e-4, 1e-4)`` and ``w_i = 200`` ("projected"), otherwise
``t_i = s_i v_h,i`` and ``w_i = 1``; for i = 1..5 always ``t_i = s_i v_h,i``, ``w_i = 1``.

    E(q) = mean_{i=1..7} w_i * SmoothL1_{beta=0.02}( || v_r,i(q) - t_i || ),
    SmoothL1(d) = 0.5 d^2 / beta  if d < beta  else  d - 0.5 beta,

with ``v_r,i = p(task link) - p(origin link)`` from pinocchio FK (mimic joints expanded:
thumb_intermediate = 1.6 x, thumb_distal = 2.4 x thumb_proximal_pitch, each finger
intermediate = 1 x its proximal). The 6 optimised joints are the non-mimic ones, in
pinocchio order (= HAT's H1 motor-index order): index, middle, pinky, ring proximal,
thumb_proximal_yaw, thumb_proximal_pitch.

dex_retargeting 0.5.0 is used through its public path: ``RetargetingConfig(type="vector",
...).build()`` -> ``SeqRetargeting`` + ``VectorOptimizer`` + ``MimicJointKinematicAdaptor``
(mimic table parsed from the URDF ``<mimic>`` tags, asserted equal to HAT's yml), nlopt
``LD_SLSQP``, ``ftol_abs = 1e-6``, the gradient-only regulariser ``2 * 4e-3 * (q - q_last)``
(identical to HAT's), warm start from the previous frame's raw q* (clipped to the bounds),
one ``retarget()`` call per frame. Frame 0 starts from dex_retargeting's default, the middle
of the joint ranges (``q_init`` in the JSON).

What dex_retargeting's stock VectorOptimizer computes, and what was changed to get E(q):
* Stock objective: ``torch.nn.SmoothL1Loss(beta=huber_delta, reduction="mean")`` applied to
  ``vec_dist = torch.norm(robot_vec - scaling * target_vec, dim=1)`` against zeros, i.e.
  ``mean_i SmoothL1(||v_r,i - c t_i||)``: the smooth L1 of the NORM of each difference vector
  (not a per-component smooth L1 of the difference vectors), mean over vectors. That is
  exactly E(q) with all ``w_i = 1`` and one scalar scale ``c`` for all vectors.
* It has no per-vector weights, no per-vector scales and no DexPilot projection (its
  separate ``DexPilotOptimizer`` uses a different vector set, hysteresis (project 0.03 /
  escape 0.05), targets ``dir * 1e-4`` / ``dir * 3e-2``, weights 200/400 and beta 0.03, so
  it is NOT HAT's scheme and is not used). Changes made here, nothing else:
  1. per-vector scales and the projection are applied to the targets before the call
     (``scaling_factor = 1.0``), so ``ref_value`` = the t_i above;
  2. the optimizer's ``huber_loss`` attribute is replaced by a weighted callable
     ``mean_i(w_i * smooth_l1(d_i, 0, reduction="none", beta=0.02))`` with the frame's
     weights (the objective closure of ``VectorOptimizer`` calls ``self.huber_loss``, so its
     FK, torch autograd gradient, mimic Jacobian folding and regulariser are used unchanged);
  3. nlopt bounds are reset to the exact URDF limits (dex's ``SeqRetargeting`` widens them
     by ``epsilon = 1e-3``; HAT uses the URDF limits);
  4. ``low_pass_alpha = -1`` disables dex's output ``LPFilter``: the JSON holds the RAW q*.
     HAT's runtime output ``interp(q_last, q*, 0.5)`` is NOT applied (and the warm start is
     the raw previous q*, as in dex; whether HAT warm-starts from its low-passed output is
     not known);
  5. ``computed_link_names`` (built by dex from a Python ``set``, so its order depends on
     PYTHONHASHSEED and changes the floating-point summation order of the gradient) is
     re-sorted by name, with the dependent index tensors rebuilt the way dex's ``__init__``
     builds them, so that runs are reproducible.
* Precision: ``SeqRetargeting.retarget`` casts ``ref_value`` and the warm start to float32
  and returns q* as float32 (nlopt itself iterates in float64). ``q_star`` is that float32
  value (written as the exact float64 of it). ``objective_dex`` is nlopt's
  ``last_optimum_value()`` (float64 x before the cast, float32 targets);
  ``objective_numpy`` is E(q*) recomputed here in float64 numpy at the float32 q*, with
  float64 targets, using dex_retargeting's own ``RobotWrapper`` (pinocchio) for FK and the
  optimizer's ``MimicJointKinematicAdaptor.forward_qpos`` for the mimic joints. The two
  differ by the float32 roundings only (``checks`` records the largest difference).
* ``objective_restarts_min``: NOT part of the warm-started chain. A second, identically set-up
  optimizer solves the same frame from RESTARTS = 12 uniform random starts
  (``numpy.random.default_rng(SEED + side)``, left 0 / right 1) and the minimum of those
  optima and ``objective_dex`` is written: an upper bound on the global minimum, so a test can
  tell a warm-start local optimum (``objective_dex`` above it) from a solver regression.
  Warm-started SLSQP stops in such a local optimum on a few frames per hand.

Synth mode (``--synth-episodes DIR [DIR ...] --out tests/data/retarget/inspire_vectors_synth.json``)
--------------------------------------------------------------------------------------------------
The same comparison on the synthetic world's human hands (the ``synth`` stage's 25-joint WebXR
hands, after ``ingest-human``), instead of the keyframe trajectory. Everything from "Objective and
solver" above is unchanged (same optimizer set-up, same restarts and seeds, same JSON keys and
layout); only the landmarks and labels differ:

* Each DIR is a canonical episode folder (``.../episodes/<name>/episode_<n>``) holding
  ``frames.parquet``; its column ``hand_keypoints`` (LIST<DOUBLE>, 150 values per row) is the 25
  WebXR joints of the LEFT hand then the RIGHT hand, xyz each, in that hand's base frame (metres):
  values ``[0:75]`` reshaped to 25x3 are the left landmarks, ``[75:150]`` the right. That is
  already this script's hand-base convention (checked on every frame used, as for the keyframes:
  wrist landmark exactly 0, left thumb tip z > 0, right z < 0, all fingertips at y < 0); the
  values are used as they are (float64, NOT rounded).
* Frames: every ``--synth-stride``-th row (default 1: every row) of each episode, episodes in the
  order given; per hand ONE warm-started chain over all of them (the first frame of the second
  episode is warm-started from the last frame of the first; frame 0 from ``q_init``). Labels are
  ``synth:<name>@<row>`` (``synth:<name>/episode_<n>@<row>`` when n != 0). With the two episodes
  below (62 and 40 rows) that is 102 frames per hand.
* ``inputs.synth_episodes`` records each episode (``<name>/episode_<n>``, no absolute path), the
  sha256 of its ``frames.parquet``, its row count and the rows used; ``trajectory`` describes the
  selection. ``versions`` also lists ``pyarrow``.
* In these two episodes the LEFT hand holds one constant open pose (the tasks are right-handed;
  its landmarks vary by ~1e-16 m between rows), so the left chain is 102 near-identical frames
  (the chain settles within a few frames; from the 4th on nlopt stops after 3 evaluations).
  The right hand moves (pour / vertical grasp). One frame is projected: ``h0000_pour`` row 21
  (right hand, thumb->index 0.01447 m <= 0.015); thumb->middle never comes under 0.028 m and
  the left hand's thumb->index is 0.113 m. The projection is covered mostly by the default
  mode's file.

The synth episodes are regenerated from the repository's own binaries (``cargo build`` first;
deterministic for a given seed) in an empty folder, e.g. ``/tmp/synthhands``::

    cd /tmp/synthhands
    <repo>/target/debug/synth generate --out world --human 2 --robot 0 --seed 8
    <repo>/target/debug/pipeline -m pipeline.toml run

with this ``pipeline.toml`` (one ``ingest-human`` stage over the raw recordings, the authors'
layout)::

    schema = "hp.manifest/1"
    [inputs.human]
    glob = "world/human/*/episode_*.hdf5"
    schema = "raw.human-capture/1"
    with = { meta = "{stem}_meta.json", video = "{stem}_stereo.mp4", video_timestamps = "{stem}_vid_timestamps.json", labels = "{stem}.labels.json" }
    [stages.human]
    uses = "ingest-human"
    inputs = { captures = "inputs.human" }

(``pipeline`` runs the stage binaries, here ``ingest-human``, found next to itself), which writes
``build/out/human/episodes/{h0000_pour,h0001_grasp_vertical}/episode_0/``. Then::

    /tmp/venv-dex/bin/python scripts/hand_retarget_reference.py \
        --synth-episodes /tmp/synthhands/build/out/human/episodes/h0000_pour/episode_0 \
                         /tmp/synthhands/build/out/human/episodes/h0001_grasp_vertical/episode_0 \
        --out tests/data/retarget/inspire_vectors_synth.json

Compare the recorded sha256 of each ``frames.parquet`` with the regenerated one: if the synth or
ingest stages changed, the landmarks (and so every number in the file) change with them.

Runtime: about 15-20 s on 2 CPU cores per mode (mostly the restarts).

JSON layout: see tests/data/retarget/README.md.
"""

from __future__ import annotations

import argparse
import hashlib
import logging
import importlib.metadata as md
import json
import os
import platform
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch
import yaml

from dex_retargeting.retargeting_config import RetargetingConfig
from dex_retargeting.robot_wrapper import RobotWrapper

REPO = Path(__file__).resolve().parent.parent
OUT = REPO / "tests" / "data" / "retarget" / "inspire_vectors.json"
OUT_SYNTH = REPO / "tests" / "data" / "retarget" / "inspire_vectors_synth.json"

URDF_HAND = {
    "left": "assets/robots/inspire_hand/inspire_hand_left.urdf",
    "right": "assets/robots/inspire_hand/inspire_hand_right.urdf",
}
URDF_H1 = "assets/robots/h1_inspire_hat/h1_inspire.urdf"
HAT_YML = "assets/robots/h1_inspire_hat/h1_inspire_sim.yml"
IWER_JSON = "oracle-data/webxr-hand-poses-iwer/iwer_hand_poses_left.json"
GESTURES = {
    "record": "oracle-data/hat-ref-gestures/record_gesture.npy",
    "drop": "oracle-data/hat-ref-gestures/drop_gesture.npy",
}

# HAT's 7 vectors (h1_inspire_sim.yml), link names without the L_/R_ prefix.
ORIGIN_LINKS = ["hand_base_link"] * 5 + ["thumb_tip", "thumb_tip"]
TASK_LINKS = ["thumb_tip", "index_tip", "middle_tip", "ring_tip", "pinky_tip", "index_tip", "middle_tip"]
HUMAN_ORIGIN = [0, 0, 0, 0, 0, 4, 4]
HUMAN_TASK = [4, 9, 14, 19, 24, 9, 14]
SCALES = [1.1, 1.1, 1.1, 1.1, 1.2, 1.0, 1.0]
PROJECTED_VECTORS = [5, 6]  # 0-based: vectors 6 and 7
PROJECT_THRESHOLD = {"left": 0.03, "right": 0.015}  # human distance <= threshold -> projected
PROJECT_TARGET = 1e-4  # every component of the projected target vector
PROJECT_WEIGHT = 200.0
HUBER_BETA = 0.02
NORM_DELTA = 4e-3
FTOL_ABS = 1e-6
MIMIC = [  # (mimic joint, parent joint, factor), prefix-less; HAT's yml order
    ("thumb_intermediate_joint", "thumb_proximal_pitch_joint", 1.6),
    ("thumb_distal_joint", "thumb_proximal_pitch_joint", 2.4),
    ("index_intermediate_joint", "index_proximal_joint", 1.0),
    ("middle_intermediate_joint", "middle_proximal_joint", 1.0),
    ("ring_intermediate_joint", "ring_proximal_joint", 1.0),
    ("pinky_intermediate_joint", "pinky_proximal_joint", 1.0),
]

# WebXR -> Inspire hand-base conversion (OpenTeleVision constants_vuer.py, hat-reference.md 1.3).
G_YUP2ZUP = np.array([[0.0, 0.0, -1.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
HAND2INSPIRE = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
IWER_MIRROR = [1, -1, -1, 0, -1, 1, 1, 0, -1, 1, 1, 0, -1, 1, 1, 1]

KEYFRAMES = [
    "iwer:relaxed",
    "iwer:pinch",
    "synthetic:tripod",
    "gesture:record",
    "iwer:point",
    "gesture:drop",
    "iwer:relaxed",
]
STEPS = 8
LANDMARK_DECIMALS = 9
TIP_HUMAN = [4, 9, 14, 19, 24]
RESTARTS = 12  # seeded uniform random starts per frame for objective_restarts_min
SEED = 20250322
SYNTH_STRIDE = 1  # synth mode: every row of each episode (62 + 40 rows -> 102 frames per hand)


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def fl(x) -> float:
    return float(x)


def flist(a) -> list:
    return [float(v) for v in np.asarray(a, dtype=np.float64).ravel()] if np.ndim(a) == 1 else [
        flist(r) for r in np.asarray(a, dtype=np.float64)
    ]


def check_hat_yml(shared: Path) -> None:
    cfg = yaml.safe_load((shared / HAT_YML).read_text())["robot_cfg"]["hand"]
    for side, p in (("left", "L_"), ("right", "R_")):
        h = cfg[f"{side}_hand"]
        assert h["scaling_factor"] == SCALES, side
        assert h["target_origin_link_names"] == [p + n for n in ORIGIN_LINKS], side
        assert h["target_task_link_names"] == [p + n for n in TASK_LINKS], side
        assert h["target_link_human_indices"] == [HUMAN_ORIGIN, HUMAN_TASK], side
        for i, dp in enumerate(h["dex_pilot"]):
            if i in PROJECTED_VECTORS:
                # PyYAML reads the bare ``1e-4`` as the string "1e-4" (YAML 1.1 floats need a dot).
                assert dp[0] == "<=" and dp[1] == PROJECT_THRESHOLD[side], (side, dp)
                assert float(dp[2]) == PROJECT_TARGET and dp[3] == PROJECT_WEIGHT, (side, dp)
            else:
                assert dp == "None", (side, dp)  # yml None -> string "None" in HAT (no condition)
        m = h["mimic"]
        assert m["child_joints"] == [p + c for c, _, _ in MIMIC], side
        assert m["parent_joints"] == [p + q for _, q, _ in MIMIC], side
        assert [float(f) for f in m["mimic_factors"]] == [f for _, _, f in MIMIC], side


def webxr_to_handbase(mats_colmajor: list[list[float]]) -> np.ndarray:
    """25 column-major 4x4 joint poses -> (25, 3) landmarks in the Inspire hand-base frame."""
    g4 = np.eye(4)
    g4[:3, :3] = G_YUP2ZUP
    g4inv = np.linalg.inv(g4)
    mats = [g4 @ np.array(m, dtype=np.float64).reshape(4, 4).T @ g4inv for m in mats_colmajor]
    wrist_inv = np.linalg.inv(mats[0])
    out = []
    for m in mats:
        p = wrist_inv @ np.array([m[0, 3], m[1, 3], m[2, 3], 1.0])
        out.append(HAND2INSPIRE.T @ p[:3])
    out = np.array(out)
    out[0] = 0.0  # exact: the wrist in its own frame (numerically ~1e-17 after inv)
    return out


def load_keyframes(shared: Path) -> dict:
    iwer = json.loads((shared / IWER_JSON).read_text())
    order = iwer["joint_order"]
    assert len(order) == 25 and iwer["fingertip_indices"] == TIP_HUMAN
    keys = {"left": {}, "right": {}}
    for name, pose in iwer["poses"].items():
        cm = [pose["joints"][j]["offsetMatrix_colmajor"] for j in order]
        keys["left"][f"iwer:{name}"] = webxr_to_handbase(cm)
        mirrored = [[v * s for v, s in zip(m, IWER_MIRROR)] for m in cm]
        keys["right"][f"iwer:{name}"] = webxr_to_handbase(mirrored)
    for name, rel in GESTURES.items():
        a = np.load(shared / rel)
        assert a.shape == (50, 3) and a.dtype == np.float64
        keys["left"][f"gesture:{name}"] = a[:25].copy()
        keys["right"][f"gesture:{name}"] = a[25:].copy()
    for side in ("left", "right"):
        # Synthetic: the fist with the thumb tip (only landmark 4) moved to the midpoint of the
        # index and middle tips, so that vectors 6 AND 7 are projected on both hands.
        k = keys[side]["gesture:record"].copy()
        k[4] = 0.5 * (k[9] + k[14])
        keys[side]["synthetic:tripod"] = k
    for side, sgn in (("left", 1.0), ("right", -1.0)):
        for name, k in keys[side].items():
            assert sgn * k[4, 2] > 0, (side, name)  # thumb on +z (left) / -z (right)
            assert np.all(k[TIP_HUMAN, 1] < 0), (side, name)  # fingertips along -y
            assert np.all(k[0] == 0.0), (side, name)
    return keys


def trajectory(keys: dict) -> tuple[list[np.ndarray], list[str]]:
    frames, labels = [], []
    for s in range(len(KEYFRAMES) - 1):
        a_key, b_key = keys[KEYFRAMES[s]], keys[KEYFRAMES[s + 1]]
        for k in range(STEPS):
            a = k / STEPS
            frames.append((1.0 - a) * a_key + a * b_key)
            labels.append(f"{KEYFRAMES[s]}->{KEYFRAMES[s + 1]}@{k}/{STEPS}")
    frames.append(keys[KEYFRAMES[-1]].copy())
    labels.append(KEYFRAMES[-1])
    return [np.round(f, LANDMARK_DECIMALS) for f in frames], labels


def check_handbase(side: str, lm: np.ndarray, what: str) -> None:
    """The hand-base convention: thumb on +z (left) / -z (right), fingertips along -y, wrist at 0."""
    sgn = 1.0 if side == "left" else -1.0
    assert lm.shape == (25, 3), (side, what, lm.shape)
    assert sgn * lm[4, 2] > 0, (side, what, "thumb tip z", lm[4])
    assert np.all(lm[TIP_HUMAN, 1] < 0), (side, what, "fingertip y", lm[TIP_HUMAN])
    assert np.all(lm[0] == 0.0), (side, what, "wrist", lm[0])


def load_synth(dirs: list[Path], stride: int) -> tuple[dict, list[dict]]:
    """Canonical episodes -> per hand (landmarks, labels) over every ``stride``-th row, in order."""
    import pyarrow.parquet as pq

    traj = {"left": ([], []), "right": ([], [])}
    records = []
    for d in dirs:
        d = Path(d)
        ep_name, task_name = d.name, d.parent.name  # .../episodes/<task_name>/episode_<n>
        episode = f"{task_name}/{ep_name}"
        tag = task_name if ep_name == "episode_0" else episode
        path = d / "frames.parquet"
        table = pq.read_table(path, columns=["hand_keypoints"])
        rows = table.column("hand_keypoints").to_pylist()
        used = list(range(0, len(rows), stride))
        for r in used:
            kp = rows[r]
            assert kp is not None and len(kp) == 150, (episode, r)
            a = np.array(kp, dtype=np.float64).reshape(2, 25, 3)
            for si, side in enumerate(("left", "right")):
                lm = a[si].copy()
                check_handbase(side, lm, f"{episode} row {r}")
                traj[side][0].append(lm)
                traj[side][1].append(f"synth:{tag}@{r}")
        records.append(
            {
                "episode": episode,
                "frames_parquet_sha256": sha256(path),
                "rows": len(rows),
                "rows_used": used,
            }
        )
    return traj, records


def smooth_l1(d: np.ndarray, beta: float) -> np.ndarray:
    return np.where(d < beta, 0.5 * d * d / beta, d - 0.5 * beta)


class WeightedSmoothL1:
    """Drop-in for VectorOptimizer.huber_loss: mean_i w_i * SmoothL1_beta(pred_i - target_i)."""

    def __init__(self, beta: float, n: int):
        self.beta = beta
        self.weights = torch.ones(n, dtype=torch.float64)

    def __call__(self, pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        per = torch.nn.functional.smooth_l1_loss(pred, target, reduction="none", beta=self.beta)
        return (per * self.weights.to(per.dtype)).mean()


def build_retargeting(shared: Path, side: str):
    p = "L_" if side == "left" else "R_"
    robot_probe = RobotWrapper(str(shared / URDF_HAND[side]))
    mimic_children = {p + c for c, _, _ in MIMIC}
    target_joints = [n for n in robot_probe.dof_joint_names if n not in mimic_children]
    cfg = RetargetingConfig(
        type="vector",
        urdf_path=str(shared / URDF_HAND[side]),
        target_joint_names=target_joints,
        target_origin_link_names=[p + n for n in ORIGIN_LINKS],
        target_task_link_names=[p + n for n in TASK_LINKS],
        target_link_human_indices=np.array([HUMAN_ORIGIN, HUMAN_TASK]),
        scaling_factor=1.0,
        normal_delta=NORM_DELTA,
        huber_delta=HUBER_BETA,
        has_joint_limits=True,
        ignore_mimic_joint=False,
        low_pass_alpha=-1.0,  # outside [0, 1] -> no LPFilter: raw q*
    )
    retargeting = cfg.build()
    opt = retargeting.optimizer
    assert type(opt).__name__ == "VectorOptimizer" and retargeting.filter is None
    # (5) deterministic link order (dex builds it from a set).
    opt.computed_link_names = sorted(opt.computed_link_names)
    opt.origin_link_indices = torch.tensor([opt.computed_link_names.index(n) for n in opt.origin_link_names])
    opt.task_link_indices = torch.tensor([opt.computed_link_names.index(n) for n in opt.task_link_names])
    opt.computed_link_indices = opt.get_link_indices(opt.computed_link_names)
    # (2) weighted smooth L1 of the vector-difference norms.
    opt.huber_loss = WeightedSmoothL1(HUBER_BETA, len(ORIGIN_LINKS))
    # (3) exact URDF bounds (SeqRetargeting widened them by 1e-3).
    opt.set_joint_limit(retargeting.joint_limits, epsilon=0.0)
    opt.opt.set_ftol_abs(FTOL_ABS)
    # Mimic table as dex parsed it must equal HAT's.
    ad = opt.adaptor
    names = opt.robot.dof_joint_names
    parsed = sorted(
        (names[m], names[s], float(f)) for m, s, f in zip(ad.idx_pin2mimic, ad.idx_pin2source, ad.multipliers)
    )
    assert parsed == sorted((p + c, p + q, f) for c, q, f in MIMIC), parsed
    assert np.all(ad.offsets == 0.0)
    return retargeting


def robot_vectors(robot: RobotWrapper, qfull: np.ndarray, origin: list[str], task: list[str]):
    robot.compute_forward_kinematics(qfull)
    pos = {}
    for n in set(origin) | set(task):
        pos[n] = robot.get_link_pose(robot.get_link_index(n))[:3, 3].copy()
    return np.array([pos[t] - pos[o] for o, t in zip(origin, task)]), pos


def h1_vectors(h1: RobotWrapper, hand_names: list[str], qhand: np.ndarray, side: str):
    p = "L_" if side == "left" else "R_"
    q = np.zeros(h1.dof)
    for n, v in zip(hand_names, qhand):
        q[h1.get_joint_index(n)] = v
    h1.compute_forward_kinematics(q)
    base = h1.get_link_pose(h1.get_link_index(p + "hand_base_link"))
    rb, pb = base[:3, :3], base[:3, 3]
    loc = {}
    for n in set(ORIGIN_LINKS) | set(TASK_LINKS):
        loc[n] = rb.T @ (h1.get_link_pose(h1.get_link_index(p + n))[:3, 3] - pb)
    return np.array([loc[t] - loc[o] for o, t in zip(ORIGIN_LINKS, TASK_LINKS)])


def run_side(shared: Path, side: str, traj: tuple[list, list], h1: RobotWrapper) -> tuple[dict, dict]:
    p = "L_" if side == "left" else "R_"
    retargeting = build_retargeting(shared, side)
    opt = retargeting.optimizer
    probe = build_retargeting(shared, side).optimizer  # separate instance for the restarts
    rng = np.random.default_rng(SEED + (0 if side == "left" else 1))
    lo_b, hi_b = retargeting.joint_limits[:, 0], retargeting.joint_limits[:, 1]
    robot = opt.robot
    origin = [p + n for n in ORIGIN_LINKS]
    task = [p + n for n in TASK_LINKS]
    tips = [p + n for n in TASK_LINKS[:5]]
    q_init = [float(v) for v in retargeting.last_qpos]
    frames_lm, labels = traj
    scales = np.array(SCALES)[:, None]
    out_frames = []
    diff_obj = 0.0
    diff_h1 = 0.0
    for fi, (lm, label) in enumerate(zip(frames_lm, labels)):
        vh = lm[HUMAN_TASK] - lm[HUMAN_ORIGIN]
        dist = np.linalg.norm(vh, axis=1)
        projected = [bool(i in PROJECTED_VECTORS and dist[i] <= PROJECT_THRESHOLD[side]) for i in range(7)]
        weights = np.array([PROJECT_WEIGHT if pr else 1.0 for pr in projected])
        target = scales * vh
        for i in range(7):
            if projected[i]:
                target[i] = PROJECT_TARGET
        opt.huber_loss.weights = torch.from_numpy(weights.copy())
        retargeting.retarget(target)
        q_star = np.asarray(retargeting.last_qpos, dtype=np.float32)
        obj_dex = float(opt.opt.last_optimum_value())
        result_code = int(opt.opt.last_optimize_result())
        nevals = int(opt.opt.get_numevals())
        # numpy objective at the float32 q*, float64 targets, dex's FK.
        qfull = np.zeros(robot.dof)
        qfull[opt.idx_pin2target] = q_star.astype(np.float64)
        qfull = opt.adaptor.forward_qpos(qfull)
        vr, pos = robot_vectors(robot, qfull, origin, task)
        d = np.linalg.norm(vr - target, axis=1)
        obj_np = float(np.mean(weights * smooth_l1(d, HUBER_BETA)))
        err_tip_mm = 1000.0 * np.linalg.norm(vr[:5] - scales[:5] * vh[:5], axis=1)
        diff_obj = max(diff_obj, abs(obj_np - obj_dex))
        # Restarts (not part of the warm-started chain): an upper bound on the global minimum.
        probe.huber_loss.weights = torch.from_numpy(weights.copy())
        best = obj_dex
        for _ in range(RESTARTS):
            q0 = rng.uniform(lo_b, hi_b).astype(np.float32)
            probe.retarget(target.astype(np.float32), np.array([], dtype=np.float32), q0)
            best = min(best, float(probe.opt.last_optimum_value()))
        diff_h1 = max(diff_h1, float(np.max(np.abs(h1_vectors(h1, robot.dof_joint_names, qfull, side) - vr))))
        out_frames.append(
            {
                "index": fi,
                "label": label,
                "landmarks": flist(lm),
                "human_vectors": flist(vh),
                "projected": projected,
                "weights": flist(weights),
                "q_star": [float(v) for v in q_star],
                "q_full": flist(qfull),
                "objective_dex": obj_dex,
                "objective_numpy": obj_np,
                "objective_restarts_min": best,
                "nlopt_result": result_code,
                "nlopt_evals": nevals,
                "robot_tips": flist(np.array([pos[t] for t in tips])),
                "vector_dist_mm": flist(1000.0 * d),
                "tip_vector_err_mm": flist(err_tip_mm),
            }
        )
    lo, hi = opt.opt.get_lower_bounds(), opt.opt.get_upper_bounds()
    side_out = {
        "urdf": {"path": URDF_HAND[side], "sha256": sha256(shared / URDF_HAND[side])},
        "projection_threshold_m": PROJECT_THRESHOLD[side],
        "joint_names_pinocchio": list(robot.dof_joint_names),
        "joint_limits_pinocchio": flist(robot.joint_limits),
        "opt_joint_names": list(opt.target_joint_names),
        "opt_bounds": [[float(a), float(b)] for a, b in zip(lo, hi)],
        "origin_links": origin,
        "task_links": task,
        "tip_links": tips,
        "q_init": q_init,
        "frames": out_frames,
    }
    return side_out, {"objective_abs_diff": diff_obj, "h1_diff": diff_h1}


def dump(obj, level=0) -> str:
    """Pretty at the top levels, one compact line per frame / leaf value."""
    ind = " " * (level + 1)
    if isinstance(obj, dict) and level < 2:
        items = [f"{ind}{json.dumps(k)}: {dump(obj[k], level + 1)}" for k in sorted(obj)]
        return "{\n" + ",\n".join(items) + "\n" + " " * level + "}"
    if isinstance(obj, list) and obj and isinstance(obj[0], dict):
        items = [ind + json.dumps(v, sort_keys=True, separators=(",", ":")) for v in obj]
        return "[\n" + ",\n".join(items) + "\n" + " " * level + "]"
    return json.dumps(obj, sort_keys=True, separators=(",", ":"))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--shared", type=Path, default=Path(os.environ.get("HP_SHARED", "/work/shared")))
    ap.add_argument("--out", type=Path, default=None, help=f"default {OUT.relative_to(REPO)}, "
                    f"with --synth-episodes {OUT_SYNTH.relative_to(REPO)}")
    ap.add_argument("--synth-episodes", type=Path, nargs="+", default=None, metavar="DIR",
                    help="canonical episode folders (with frames.parquet) to take the hands from, in order")
    ap.add_argument("--synth-stride", type=int, default=SYNTH_STRIDE, metavar="K",
                    help="synth mode: every K-th row of each episode (default %(default)s)")
    args = ap.parse_args()
    synth = args.synth_episodes is not None
    if args.out is None:
        args.out = OUT_SYNTH if synth else OUT
    shared = args.shared
    torch.set_num_threads(1)
    logging.getLogger("dex_retargeting.yourdfpy").setLevel(logging.ERROR)  # mesh files are not shipped
    check_hat_yml(shared)
    if synth:
        assert args.synth_stride >= 1
        trajs, synth_records = load_synth(args.synth_episodes, args.synth_stride)
    else:
        keys = load_keyframes(shared)
        trajs = {side: trajectory(keys[side]) for side in ("left", "right")}
    h1 = RobotWrapper(str(shared / URDF_H1))

    hands, checks = {}, {}
    with tempfile.TemporaryDirectory(prefix="hand-retarget-") as td:
        tempfile.tempdir = td  # RetargetingConfig.build() writes a URDF copy into mkdtemp()
        try:
            results = {side: run_side(shared, side, trajs[side], h1) for side in ("left", "right")}
        finally:
            tempfile.tempdir = None
    for side in ("left", "right"):
        hands[side], c = results[side]
        checks[f"{side}_objective_numpy_minus_dex_max_abs"] = c["objective_abs_diff"]
        checks[f"{side}_full_h1_urdf_max_abs_diff_m"] = c["h1_diff"]
    checks["full_h1_urdf_max_abs_diff_m"] = max(
        checks["left_full_h1_urdf_max_abs_diff_m"], checks["right_full_h1_urdf_max_abs_diff_m"]
    )

    pkgs = ["dex_retargeting", "torch", "six", "pin", "nlopt", "numpy", "scipy", "pyyaml", "lxml", "anytree", "pytransform3d"]
    if synth:
        pkgs.append("pyarrow")
    doc = {
        "generator": "scripts/hand_retarget_reference.py",
        "reference": "/work/shared/reference/hat-reference.md sections 1.3, 5.2, 5.3",
        "versions": {"python": platform.python_version(), **{k: md.version(k) for k in pkgs}},
        "inputs": {
            "hat_config": {"path": HAT_YML, "sha256": sha256(shared / HAT_YML)},
            "full_h1_urdf": {"path": URDF_H1, "sha256": sha256(shared / URDF_H1)},
            "iwer_poses": {"path": IWER_JSON, "sha256": sha256(shared / IWER_JSON)},
            "gestures": {k: {"path": v, "sha256": sha256(shared / v)} for k, v in GESTURES.items()},
        },
        "units": {"positions": "m", "angles": "rad", "*_mm": "mm"},
        "frame": "Inspire hand base (X_hand_base_link): wrist/base at 0, fingers along -y, left thumb +z, right thumb -z",
        "trajectory": {
            "keyframes": KEYFRAMES,
            "steps_per_segment": STEPS,
            "frames_per_hand": STEPS * (len(KEYFRAMES) - 1) + 1,
            "interp": "frame 8*s+k = (1-a)*K_s + a*K_{s+1}, a=k/8 (k=0..7), last frame = last keyframe; then round(x, 9)",
            "synthetic_tripod": "gesture:record with landmark 4 := (landmark 9 + landmark 14) / 2",
            "right_iwer": "IWER mirror mask [1,-1,-1,0,-1,1,1,0,-1,1,1,0,-1,1,1,1] on the left preset",
            "conversion": "landmark = hand2inspire^T (G M_wrist G^-1)^-1 (G t_j); "
            "G=[[0,0,-1],[-1,0,0],[0,1,0]], hand2inspire=[[0,-1,0],[0,0,-1],[1,0,0]]",
        },
        "vectors": [
            {
                "index": i + 1,
                "origin_link": ORIGIN_LINKS[i],
                "task_link": TASK_LINKS[i],
                "human_origin": HUMAN_ORIGIN[i],
                "human_task": HUMAN_TASK[i],
                "scale": SCALES[i],
                "dexpilot": i in PROJECTED_VECTORS,
            }
            for i in range(7)
        ],
        "dexpilot": {
            "vectors": [i + 1 for i in PROJECTED_VECTORS],
            "condition": "human distance <= projection_threshold_m (per hand)",
            "target_every_component": PROJECT_TARGET,
            "weight": PROJECT_WEIGHT,
            "weight_otherwise": 1.0,
        },
        "mimic": [{"joint": c, "parent": q, "factor": f, "offset": 0.0} for c, q, f in MIMIC],
        "objective": "mean_i w_i * SmoothL1_beta(||v_robot_i - t_i||), SmoothL1(d)=0.5d^2/beta if d<beta else d-0.5beta; "
        "t_i = scale_i*v_human_i, or (1e-4,1e-4,1e-4) when projected",
        "solver": {
            "library": "dex_retargeting VectorOptimizer via RetargetingConfig(type=vector).build() / SeqRetargeting",
            "algorithm": "nlopt LD_SLSQP",
            "ftol_abs": FTOL_ABS,
            "huber_beta": HUBER_BETA,
            "regularizer_grad_only": "2*norm_delta*(q - q_last), norm_delta=%r" % NORM_DELTA,
            "bounds": "exact URDF limits (epsilon 0)",
            "warm_start": "previous frame's raw q_star (float32), clipped to bounds; frame 0 from q_init",
            "low_pass": "none (low_pass_alpha=-1); q_star is raw",
            "dtype": "targets and warm start cast to float32 by SeqRetargeting; q_star float32",
            "restarts": "objective_restarts_min = min(objective_dex, nlopt optimum from %d starts "
            "numpy.random.default_rng(%d + side) uniform in bounds, left side 0, right 1)" % (RESTARTS, SEED),
        },
        "checks": checks,
        "hands": hands,
    }
    if synth:
        for k in ("iwer_poses", "gestures"):
            del doc["inputs"][k]
        doc["inputs"]["synth_episodes"] = synth_records
        n = len(hands["left"]["frames"])
        doc["trajectory"] = {
            "source": "synth stage human episodes after ingest-human (canonical episodes), column hand_keypoints",
            "episodes": [r["episode"] for r in synth_records],
            "stride": args.synth_stride,
            "frames_per_hand": n,
            "selection": "rows 0, K, 2K, ... of each episode's frames.parquet (K = stride), episodes in this order; "
            "one warm-started chain per hand over all of them",
            "landmarks": "hand_keypoints[0:75] (left) / [75:150] (right) reshaped 25x3, hand-base frame, used as they are (not rounded)",
            "labels": "synth:<episode folder>@<row> (episode_0), else synth:<episode folder>/episode_<n>@<row>",
        }
    text = dump(doc) + "\n"
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(text)
    print(f"wrote {args.out} ({len(text)} bytes) sha256 {hashlib.sha256(text.encode()).hexdigest()}", file=sys.stderr)

    # Summary statistics.
    for side in ("left", "right"):
        fr = hands[side]["frames"]
        e = np.array([f["tip_vector_err_mm"] for f in fr])
        ob = np.array([f["objective_numpy"] for f in fr])
        npj = sum(any(f["projected"]) for f in fr)
        gap = np.array([f["objective_dex"] - f["objective_restarts_min"] for f in fr])
        print(
            f"{side}: tip err mm p50 {np.percentile(e, 50):.3f} p95 {np.percentile(e, 95):.3f} max {e.max():.3f}; "
            f"objective p50 {np.percentile(ob, 50):.3e} p95 {np.percentile(ob, 95):.3e} max {ob.max():.3e}; "
            f"local-opt frames (gap>1e-5) {int((gap > 1e-5).sum())} max gap {gap.max():.2e}; projected frames {npj}/{len(fr)} (v6 {sum(f['projected'][5] for f in fr)}, v7 {sum(f['projected'][6] for f in fr)})",
            file=sys.stderr,
        )
    print(json.dumps(checks, sort_keys=True), file=sys.stderr)


if __name__ == "__main__":
    main()
