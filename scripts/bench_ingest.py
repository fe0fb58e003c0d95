#!/usr/bin/env python3
"""Ingest benchmark, Python side: benchmark data and the authors'-style Python reference ingest.

The Rust stages (ingest-human, ingest-robot) are timed against the two reference paths below on
the same generated data. This script never runs the Rust code.

Setup (Python 3.11; PyPI only, no other network access needed)::

    python3 -m venv /tmp/venv-bench && /tmp/venv-bench/bin/pip install h5py numpy \
        opencv-python-headless pyarrow rosbags==0.11.9 pin
    cd <repo root>
    B=target/bench-ingest          # git-ignored scratch space
    /tmp/venv-bench/bin/python scripts/bench_ingest.py gen $B/data            # defaults below
    /tmp/venv-bench/bin/python scripts/bench_ingest.py ref-ph2d $B/data/ph2d $B/ref-ph2d
    /tmp/venv-bench/bin/python scripts/bench_ingest.py ref-mcap $B/data/mcap $B/ref-mcap

    # small smoke run
    /tmp/venv-bench/bin/python scripts/bench_ingest.py gen $B/small --ph2d-episodes 2 \
        --frames 30 --mcap-episodes 1 --seconds 2

Versions used when this was written: h5py 3.16.0, numpy 2.4.6, opencv-python-headless 5.1.0.95,
pyarrow 26.0.1, rosbags 0.11.9, pin 4.1.0 (pinocchio), CPython 3.11.7.

Subcommands
-----------
``gen OUT [--ph2d-episodes N=20] [--frames F=300] [--mcap-episodes M=10] [--seconds S=10]``
    Deterministic (seeded; no wall clock) benchmark data:

    * ``OUT/ph2d/1501-bench_human/processed_episode_<k>.hdf5`` for k < N//2 and
      ``OUT/ph2d/302-bench_robot/processed_episode_<k>.hdf5`` for the rest (k is the global
      episode index, so the robot files are numbered N//2 .. N-1). PH2D processed layout as in
      scripts/ph2d_fixtures.py (its trajectory/state functions are copied below, because that
      script imports Pillow at module level and this venv has none): float32 (F,128) ``action``
      and ``observation.state`` with exactly 0.0 in the unused slots (human: state[t] =
      action[t-1], head slots zeroed; robot: FK-like state tracking the previous command),
      ``observation.image.left/right`` uint8 (F, max_len) rows, one 320x240 JPEG (quality 50)
      per row, zero-padded to the longest frame of that dataset; the JPEGs are
      ``cv2.imencode`` of a true-RGB array (the authors' "bgr-as-rgb" bytes). Attributes
      ``description``, ``embodiment`` (``human_zed`` / ``h1_inspire``), ``sim`` (numpy bool).
      Both views are rendered (stereo, right view shifted by a disparity).
    * ``OUT/mcap/ep_<k>/``: ROS 2 bags (rosbags Writer, format 9, MCAP storage, uncompressed), as
      scripts/robot_bag_fixtures.py writes them: ``/joint_states`` JointState 50 Hz (the 26
      qpos26 + 12 leg + torso joints of the H1_2 URDF in a per-episode shuffled order, legs and
      torso 0.0, the fixture's sinusoid trajectory with T = S and a per-episode phase),
      ``/cam/left/compressed`` CompressedImage 30 Hz (320x240 JPEG quality 90, log time +3 ms,
      header stamp = log time - 5 ms), ``/teleop/left_wrist``, ``/teleop/right_wrist``,
      ``/teleop/head`` PoseStamped 30 Hz (frame "pelvis"). No ``/cam/raw``.

    Images: a textured table/wall scene (fixed per-episode texture, panning camera), moving
    shapes (object, hand, a bouncing ball) and per-frame sensor noise, so JPEG sizes are in the
    range of real 320x240 frames.

``ref-ph2d IN OUT``
    The authors' approach on every ``IN/*/processed_episode_*.hdf5``: h5py reads ``action`` and
    ``observation.state``; numpy takes the 54 used dims (UNIFIED54 below, the Rust
    hp-core layout order); every JPEG row of both views is stripped of its zero padding and
    decoded with ``cv2.imdecode`` to validate it (shape 240x320x3); the frames (t, state54,
    action54 as float32 lists, left/right JPEG bytes) go with pyarrow to
    ``OUT/<task folder>/<episode stem>.parquet`` (numeric columns zstd-3, JPEG columns
    uncompressed and without dictionary, as hp-episode writes them).

``ref-mcap IN OUT [--tips hat|clean]``
    The authors'-style robot path on every ``IN/ep_*/`` bag: rosbags AnyReader deserialises every
    message; for each image the nearest joint state by header stamp (numpy searchsorted);
    pinocchio ``buildModelFromUrdf(libs/hp-core/robots/h1_2_inspire/h1_2.urdf)`` (legs and
    torso at 0, mimic joints set from their <mimic> source, as hp-core's apply_mimic does);
    forward kinematics (``framesForwardKinematics``) of ``L_hand_base_link``,
    ``R_hand_base_link`` and ten fingertip frames. The URDF has no tip links, so the tips are
    OP_FRAMEs added on ``X_thumb_distal`` / ``X_<finger>_intermediate`` with the fixed offsets
    hp-core and scripts/fk_fixtures.py use (TIP_OFFSETS_LEFT, y negated on the right). State =
    the 54-D unified vector as hp-core's unified_state computes it: head rot6d from the nearest
    ``/teleop/head`` command (identity when none within 50 ms), wrist = hand-base pose minus
    H1_HEAD_POS = [0.2, 0, 0.5], rot6d = first two rows; tips as the authors' HandInterface
    computes them (default, as ingest-robot's ``tips = "hat"``: a second FK with only that
    side's 12 hand joints set, the base at that pose, scale before subtracting) or ``clean``
    (the actual hand-base frame). Also,
    like ingest-robot's default ``action = "command"``, the action = next frame's state with
    the wrists/head replaced by the nearest teleop commands. Each JPEG is cv2.imdecode'd to
    validate it. Written per episode: t (ns from the first frame), state (float64 list),
    action (float64 list), joint_pos (qpos26 order, float64 list), JPEG bytes, to
    ``OUT/<ep>.parquet``.

Both ref subcommands print one JSON line: episodes, frames, seconds (wall clock of the whole
ingest, writes included, interpreter start-up and imports excluded), frames_per_s, peak_rss_mib
(resource.getrusage(RUSAGE_SELF).ru_maxrss / 1024).
"""

from __future__ import annotations

import argparse
import json
import math
import resource
import shutil
import sys
import time
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
URDF = REPO / "libs/hp-core/robots/h1_2_inspire/h1_2.urdf"

# ============================================================================ PH2D layout
# Copied from scripts/ph2d_fixtures.py (same SLOTS table, trajectories and state rules).

PH2D_SEED = 20260215
VEC = 128
H, W = 240, 320
PH2D_JPEG_QUALITY = 50

SLOTS = {
    "head_pos": (0, 3), "head_rot6d": (3, 9), "left_kp0": (10, 13), "left_tips": (13, 28),
    "right_wrist_pos": (30, 33), "right_wrist_rot6d": (33, 39), "right_kp0": (40, 43),
    "right_tips": (43, 58), "left_wrist_pos": (80, 83), "left_wrist_rot6d": (83, 89),
    "qpos": (100, 126),
}
UNUSED = [(9, 10), (28, 30), (39, 40), (58, 80), (89, 100), (126, 128)]

# The 54 used dims, in the order of hp-core's unified layout (libs/hp-core/src/layout.rs):
# head rot6d, left wrist rot6d, left wrist pos, right wrist rot6d, right wrist pos, left tips,
# right tips.
UNIFIED54_RANGES = [(3, 9), (83, 89), (80, 83), (33, 39), (30, 33), (13, 28), (43, 58)]
UNIFIED54 = np.concatenate([np.arange(a, b) for a, b in UNIFIED54_RANGES])
assert UNIFIED54.size == 54

TIPS_OPEN_L = np.array([[-0.034, -0.118, 0.110], [-0.007, -0.209, 0.030], [-0.007, -0.214, 0.008],
                        [-0.004, -0.209, -0.015], [-0.004, -0.199, -0.037]])
TIPS_CLOSED_L = np.array([[-0.085, -0.095, 0.045], [-0.105, -0.080, 0.025], [-0.110, -0.082, 0.005],
                          [-0.100, -0.078, -0.015], [-0.085, -0.075, -0.033]])
MIRROR_Z = np.array([1.0, 1.0, -1.0])
R_BASE_L = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
R_BASE_R = np.array([[0.0, -1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
HUMAN_REST = (np.array([0.30, -0.22, -0.55]), np.array([0.30, 0.22, -0.55]))
HUMAN_REACH = (np.array([0.48, -0.10, -0.42]), np.array([0.42, 0.12, -0.45]))
ROBOT_REST = (np.array([0.10, -0.21, -0.40]), np.array([0.10, 0.21, -0.40]))
ROBOT_REACH = (np.array([0.32, -0.12, -0.30]), np.array([0.28, 0.14, -0.32]))


def rx(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]], dtype=np.float64)


def ry(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]], dtype=np.float64)


def rz(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]], dtype=np.float64)


def rot6d(r: np.ndarray) -> np.ndarray:
    """pytorch3d matrix_to_rotation_6d: the first two ROWS, row-major."""
    return np.concatenate([r[0], r[1]])


def smoothstep(t: np.ndarray, a: float, b: float) -> np.ndarray:
    x = np.clip((t - a) / (b - a), 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def small_rotation(rng: np.random.Generator, sigma: float) -> np.ndarray:
    a, b, c = rng.normal(0.0, sigma, 3)
    return rz(a) @ ry(b) @ rx(c)


def command_frames(n: int, rng: np.random.Generator, task: str, world_yaw: float,
                   reach_r: np.ndarray, reach_l: np.ndarray, rest_r: np.ndarray,
                   rest_l: np.ndarray, phase: float = 0.0) -> np.ndarray:
    """scripts/ph2d_fixtures.py command_frames: the command in the unified space, (n,128) f64."""
    t = np.linspace(0.0, 1.0, n)
    reach = smoothstep(t, 0.05, 0.40)
    grip = smoothstep(t, 0.35, 0.50)
    move = smoothstep(t, 0.55, 0.90)
    yaw = rz(world_yaw)
    out = np.zeros((n, VEC), dtype=np.float64)
    for i in range(n):
        wob = math.sin(2 * math.pi * (t[i] * 1.3 + phase))
        r_head = yaw @ rz(0.06 * wob - 0.1 * reach[i]) @ ry(0.55 + 0.08 * reach[i]) @ rx(0.02 * wob)
        out[i, 3:9] = rot6d(r_head)
        p_r = rest_r + reach[i] * (reach_r - rest_r)
        if task == "pour":
            p_r = p_r + move[i] * np.array([-0.02, 0.08, 0.10])
            r_r = rx(-1.3 * move[i]) @ ry(0.35 * reach[i]) @ rz(0.15 * reach[i]) @ R_BASE_R
        else:
            p_r = p_r + move[i] * np.array([-0.05, 0.12, 0.14])
            r_r = ry(0.25 + 0.45 * reach[i]) @ rz(0.1 * wob) @ R_BASE_R
        p_r = p_r + rng.normal(0.0, 0.0015, 3)
        r_r = r_r @ small_rotation(rng, 0.01)
        out[i, 30:33] = yaw @ p_r
        out[i, 33:39] = rot6d(yaw @ r_r)
        if task == "pour":
            p_l = rest_l + reach[i] * (reach_l - rest_l)
            r_l = ry(0.2 * reach[i]) @ rz(-0.25 * reach[i]) @ R_BASE_L
            g_l = grip[i]
        else:
            p_l = rest_l + 0.01 * np.array([wob, 0.0, 0.5 * wob])
            r_l = ry(0.1) @ R_BASE_L
            g_l = 0.15
        p_l = p_l + rng.normal(0.0, 0.0015, 3)
        r_l = r_l @ small_rotation(rng, 0.01)
        out[i, 80:83] = yaw @ p_l
        out[i, 83:89] = rot6d(yaw @ r_l)
        tips_r = (TIPS_OPEN_L + grip[i] * (TIPS_CLOSED_L - TIPS_OPEN_L)) * MIRROR_Z
        tips_l = TIPS_OPEN_L + g_l * (TIPS_CLOSED_L - TIPS_OPEN_L)
        out[i, 43:58] = (tips_r + rng.normal(0.0, 0.002, (5, 3))).ravel()
        out[i, 13:28] = (tips_l + rng.normal(0.0, 0.002, (5, 3))).ravel()
        out[i, 40:43] = rng.normal(0.0, 1e-8, 3)
        out[i, 10:13] = rng.normal(0.0, 1e-8, 3)
    return out


def human_state(action32: np.ndarray) -> np.ndarray:
    """state[t] = action[t-1], state[0] = action[0], then head slots [0:9] zeroed."""
    state = np.empty_like(action32)
    state[0] = action32[0]
    state[1:] = action32[:-1]
    state[:, 0:9] = 0.0
    return state


def fk_state(action64: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Robot FK-derived human-centric state: tracks the previous command (ph2d_fixtures.py)."""
    n = action64.shape[0]
    out = np.zeros_like(action64)
    tip_bias = rng.normal(0.0, 0.006, (2, 5, 3))
    for i in range(n):
        src = action64[max(i - 1, 0)]
        out[i, 3:9] = action64[i, 3:9]
        for pos, rot, kp, tips, side in ((30, 33, 40, 43, 0), (80, 83, 10, 13, 1)):
            out[i, pos:pos + 3] = src[pos:pos + 3] + rng.normal(0.0, 0.003, 3)
            r = np.vstack([src[rot:rot + 3], src[rot + 3:rot + 6]])
            r = np.vstack([r, np.cross(r[0], r[1])])
            u, _, vt = np.linalg.svd(r)
            r = (u @ vt) @ small_rotation(rng, 0.02)
            out[i, rot:rot + 6] = rot6d(r)
            out[i, kp:kp + 3] = 0.0
            t = src[tips:tips + 15].reshape(5, 3) + tip_bias[side] + rng.normal(0.0, 0.001, (5, 3))
            out[i, tips:tips + 15] = t.ravel()
    return out


def pad_rows(jpegs: list[bytes]) -> np.ndarray:
    width = max(len(j) for j in jpegs)
    rows = np.zeros((len(jpegs), width), dtype=np.uint8)
    for i, j in enumerate(jpegs):
        rows[i, : len(j)] = np.frombuffer(j, dtype=np.uint8)
    return rows


def write_h5(path: Path, attrs: dict, datasets: dict) -> None:
    import h5py
    path.parent.mkdir(parents=True, exist_ok=True)
    with h5py.File(path, "w") as root:  # library defaults, as the authors' plain h5py.File(…, 'w')
        for k, v in attrs.items():
            root.attrs[k] = v
        for k, v in datasets.items():
            root.create_dataset(k, data=v, track_times=False)


# ============================================================================ images

class Scene:
    """A fast synthetic egocentric scene, TRUE RGB uint8 (240, 320, 3).

    A fixed per-episode texture (wall above, wood table below, both with fine grain) seen
    through a slowly panning camera, a coloured object, a hand that reaches toward it and a
    bouncing ball, plus per-frame Gaussian sensor noise.
    """

    PAD = 48
    TEXTURE = 25.0  # std of the static fine texture: 320x240 q50 JPEGs of ~13 KB, q90 ~40 KB

    def __init__(self, rng: np.random.Generator, robot: bool, noise: float):
        self.rng = rng
        self.robot = robot
        self.noise = noise
        hh, ww = H + 2 * self.PAD, W + 2 * self.PAD
        yy, xx = np.mgrid[0:hh, 0:ww].astype(np.float32)
        horizon = hh * 0.42
        wall = np.array([205.0, 188.0, 158.0], np.float32) - 0.12 * yy[..., None]
        grain = np.sin(xx / 9.0 + 3.0 * np.sin(yy / 17.0)) * 14.0
        table = np.array([158.0, 106.0, 62.0], np.float32) + (
            18.0 * np.sin(xx / 23.0 + yy / 61.0) + grain)[..., None]
        tex = np.where((yy < horizon)[..., None], wall, table)
        import cv2
        fine = cv2.GaussianBlur(rng.normal(0.0, 1.0, tex.shape).astype(np.float32), (0, 0), 1.0)
        tex += fine * (self.TEXTURE / fine.std())  # static fine texture (survives JPEG q50)
        self.tex = np.clip(tex, 0, 255).astype(np.uint8)
        self.obj_colour = tuple(float(c) for c in rng.uniform(30, 220, 3))
        self.ball_colour = tuple(float(c) for c in rng.uniform(30, 220, 3))
        self.ball_v = rng.uniform(2.0, 5.0, 2)

    def render(self, i: int, n: int, disparity: float = 0.0) -> np.ndarray:
        import cv2
        t = i / max(n - 1, 1)
        dx = int(round(self.PAD + 30.0 * math.sin(2 * math.pi * 0.7 * t)))
        dy = int(round(self.PAD + 12.0 * math.sin(2 * math.pi * 0.45 * t + 1.0)))
        img = np.ascontiguousarray(self.tex[dy:dy + H, dx:dx + W])
        d = int(round(disparity))
        ox, oy = 190 - d, int(150 - 25.0 * max(0.0, (t - 0.6) / 0.4))
        cv2.ellipse(img, (ox, oy), (22, 38), 0, 0, 360, self.obj_colour, -1, cv2.LINE_AA)
        cv2.rectangle(img, (ox - 14, oy - 10), (ox + 14, oy + 4), (240, 240, 230), -1)
        bx = int(abs((40 + self.ball_v[0] * i) % (2 * (W - 40)) - (W - 40))) + 20 - d
        by = int(abs((30 + self.ball_v[1] * i) % (2 * (H - 40)) - (H - 40))) + 20
        cv2.circle(img, (bx, by), 14, self.ball_colour, -1, cv2.LINE_AA)
        hx = int(300 - 110 * min(1.0, t / 0.45) - 1.5 * disparity)
        hy = int(235 - 70 * min(1.0, t / 0.45))
        hand = (150, 150, 155) if self.robot else (222, 170, 138)
        cv2.ellipse(img, (hx, hy), (34, 26), 20.0 * math.sin(6 * t), 0, 360, hand, -1, cv2.LINE_AA)
        for f in range(4):  # fingers
            a = -2.2 + 0.35 * f
            cv2.line(img, (hx, hy), (int(hx + 40 * math.cos(a)), int(hy + 40 * math.sin(a))),
                     hand, 7, cv2.LINE_AA)
        noisy = img.astype(np.int16) + self.rng.normal(0.0, self.noise, img.shape).astype(np.int16)
        return np.clip(noisy, 0, 255).astype(np.uint8)


def imencode(img: np.ndarray, quality: int) -> bytes:
    import cv2
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, quality])
    assert ok
    data = buf.tobytes()
    assert data[:2] == b"\xff\xd8" and data[-2:] == b"\xff\xd9"
    return data


# ============================================================================ gen: PH2D

HUMAN_DIR = "1501-bench_human"
ROBOT_DIR = "302-bench_robot"
PH2D_NOISE = 4.0


def gen_ph2d_episode(path: Path, k: int, n: int, robot: bool) -> None:
    rng = np.random.default_rng(PH2D_SEED + 1000 + k)
    rest, reach = (ROBOT_REST, ROBOT_REACH) if robot else (HUMAN_REST, HUMAN_REACH)
    jitter = rng.normal(0.0, 0.02, 3)
    task = "grasp" if robot else "pour"
    a64 = command_frames(n, rng, task, float(rng.uniform(-0.8, 0.8)), reach[0] + jitter,
                         reach[1] - jitter, rest[0], rest[1], phase=float(rng.uniform(0, 1)))
    action = a64.astype(np.float32)
    state = fk_state(a64, rng).astype(np.float32) if robot else human_state(action)
    scene = Scene(rng, robot, PH2D_NOISE)
    left, right = [], []
    for i in range(n):
        # the authors' bytes: cv2.imencode (assumes BGR) of a TRUE-RGB array
        left.append(imencode(scene.render(i, n, 0.0), PH2D_JPEG_QUALITY))
        right.append(imencode(scene.render(i, n, 9.0), PH2D_JPEG_QUALITY))
    for arr in (action, state):
        for a, b in UNUSED:
            assert not arr[:, a:b].any()
    attrs = {"sim": np.bool_(False),
             "description": "grasp the coke can" if robot else "pour the water into the cup",
             "embodiment": "h1_inspire" if robot else "human_zed"}
    write_h5(path, attrs, {"action": action, "observation.state": state,
                           "observation.image.left": pad_rows(left),
                           "observation.image.right": pad_rows(right)})


# ============================================================================ gen: MCAP bags
# Names, trajectory and topics copied from scripts/robot_bag_fixtures.py.

BAG_SEED = 20240612
T0_NS = 1_700_000_000_000_000_000
ARM = ["shoulder_pitch", "shoulder_roll", "shoulder_yaw", "elbow", "wrist_roll", "wrist_pitch",
       "wrist_yaw"]
HAND = ["index_proximal", "middle_proximal", "pinky_proximal", "ring_proximal",
        "thumb_proximal_yaw", "thumb_proximal_pitch"]
QPOS26 = ([f"left_{n}_joint" for n in ARM] + [f"L_{n}_joint" for n in HAND]
          + [f"right_{n}_joint" for n in ARM] + [f"R_{n}_joint" for n in HAND])
LEGS = [f"{s}_{n}_joint" for s in ("left", "right")
        for n in ("hip_yaw", "hip_pitch", "hip_roll", "knee", "ankle_pitch", "ankle_roll")]
EXTRA = LEGS + ["torso_joint"]
T_JS, T_CAM = "/joint_states", "/cam/left/compressed"
T_LW, T_RW, T_HEAD = "/teleop/left_wrist", "/teleop/right_wrist", "/teleop/head"
TOPIC_ORDER = [T_JS, T_CAM, T_LW, T_RW, T_HEAD]
MSGTYPES = {T_JS: "sensor_msgs/msg/JointState", T_CAM: "sensor_msgs/msg/CompressedImage",
            T_LW: "geometry_msgs/msg/PoseStamped", T_RW: "geometry_msgs/msg/PoseStamped",
            T_HEAD: "geometry_msgs/msg/PoseStamped"}
JS_PERIOD = 20_000_000          # 50 Hz
CAM_PERIOD = 33_333_333         # 30 Hz
POSE_PERIOD = 33_333_333        # 30 Hz
CAM_OFFSET = 3_000_000
CAM_LATENCY = 5_000_000
BAG_JPEG_QUALITY = 90
BAG_NOISE = 3.0
EPISODE_GAP_NS = 1000 * 10**9   # episode k starts at T0 + k * 1000 s


def urdf_limits() -> dict[str, tuple[float, float]]:
    root = ET.parse(URDF).getroot()
    out = {}
    for j in root.findall("joint"):
        lim = j.find("limit")
        if j.get("type") == "revolute" and lim is not None:
            out[j.get("name")] = (float(lim.get("lower")), float(lim.get("upper")))
    missing = [n for n in QPOS26 + EXTRA if n not in out]
    if missing:
        sys.exit(f"joints not revolute-with-limits in {URDF}: {missing}")
    return out


def joint_value(j: int, t: float, lo: float, hi: float, period_s: float, phase: float) -> float:
    c, r = (lo + hi) / 2.0, hi - lo
    if j % 13 < 7:  # arm
        f = 0.35 + 0.045 * j
        phi = 0.7 * j + phase
        return c + 0.30 * r * math.sin(2.0 * math.pi * f * t + phi)
    a = 0.30 - 0.015 * (j % 13 - 7)
    d = 0.04 * (j - 7) + phase
    return c - a * r * math.cos(2.0 * math.pi * t / period_s - d)


def pose_value(i: int, t: float) -> tuple[list[float], list[float]]:
    base = [(0.32, 0.22, 0.12), (0.32, -0.22, 0.12), (0.05, 0.0, 0.62)][i]
    amp = [(0.06, 0.04, 0.05), (0.05, 0.045, 0.06), (0.01, 0.015, 0.008)][i]
    w = 2.0 * math.pi * (0.5 + 0.1 * i)
    pos = [base[a] + amp[a] * math.sin(w * t + 0.9 * a + 1.3 * i) for a in range(3)]
    ang = 0.4 + 0.3 * math.sin(w * t + 0.5 * i)
    ax = (math.cos(0.7 * t + i), math.sin(0.7 * t + i), 0.6 + 0.2 * i)
    na = math.sqrt(sum(v * v for v in ax))
    s = math.sin(ang / 2.0)
    q = (s * ax[0] / na, s * ax[1] / na, s * ax[2] / na, math.cos(ang / 2.0))
    nq = math.sqrt(sum(v * v for v in q))
    return pos, [v / nq for v in q]


def gen_bag(path: Path, k: int, seconds: float, limits: dict) -> None:
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    rng = np.random.default_rng(BAG_SEED + k)
    all_names = QPOS26 + EXTRA
    js_names = [all_names[i] for i in rng.permutation(len(all_names))]
    phase = 0.3 * k
    t0 = T0_NS + k * EPISODE_GAP_NS
    n_js = int(round(seconds * 50))
    n_cam = int(round(seconds * 30))
    n_pose = int(round(seconds * 30))

    ts = get_typestore(Stores.ROS2_HUMBLE)
    ty = ts.types
    Header, Time = ty["std_msgs/msg/Header"], ty["builtin_interfaces/msg/Time"]
    JointState, CompressedImage = ty["sensor_msgs/msg/JointState"], ty["sensor_msgs/msg/CompressedImage"]
    PoseStamped, Pose = ty["geometry_msgs/msg/PoseStamped"], ty["geometry_msgs/msg/Pose"]
    Point, Quaternion = ty["geometry_msgs/msg/Point"], ty["geometry_msgs/msg/Quaternion"]

    def header(stamp_ns: int, frame_id: str):
        return Header(stamp=Time(sec=stamp_ns // 10**9, nanosec=stamp_ns % 10**9), frame_id=frame_id)

    # (log time, topic order, index, builder): messages are built lazily in write order.
    plan = [(t0 + i * JS_PERIOD, 0, i) for i in range(n_js)]
    plan += [(t0 + CAM_OFFSET + i * CAM_PERIOD, 1, i) for i in range(n_cam)]
    for tp in (2, 3, 4):
        plan += [(t0 + i * POSE_PERIOD, tp, i) for i in range(n_pose)]
    plan.sort()
    empty = np.zeros(0, dtype=np.float64)
    scene = Scene(rng, True, BAG_NOISE)
    if path.exists():
        shutil.rmtree(path)
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        conns = {t: w.add_connection(t, MSGTYPES[t], typestore=ts) for t in TOPIC_ORDER}
        for t_ns, tp, i in plan:
            topic = TOPIC_ORDER[tp]
            t = (t_ns - t0) / 1e9
            if tp == 0:
                q = {n: joint_value(j, t, *limits[n], seconds, phase) for j, n in enumerate(QPOS26)}
                msg = JointState(header=header(t_ns, ""), name=list(js_names),
                                 position=np.array([q.get(n, 0.0) for n in js_names], np.float64),
                                 velocity=empty, effort=empty)
            elif tp == 1:
                # a camera driver's BGR frame -> standard JPEG
                data = imencode(scene.render(i, n_cam), BAG_JPEG_QUALITY)
                msg = CompressedImage(header=header(t_ns - CAM_LATENCY, "cam_left"), format="jpeg",
                                      data=np.frombuffer(data, dtype=np.uint8))
            else:
                pos, quat = pose_value(tp - 2, t + 0.1 * k)
                msg = PoseStamped(header=header(t_ns, "pelvis"),
                                  pose=Pose(position=Point(*pos), orientation=Quaternion(*quat)))
            w.write(conns[topic], t_ns, ts.serialize_cdr(msg, MSGTYPES[topic]))


def dir_size(p: Path) -> int:
    return sum(f.stat().st_size for f in p.rglob("*") if f.is_file())


def cmd_gen(a: argparse.Namespace) -> None:
    out = Path(a.out)
    ph2d, mcap = out / "ph2d", out / "mcap"
    for d in (ph2d / HUMAN_DIR, ph2d / ROBOT_DIR, mcap):
        if d.exists():
            shutil.rmtree(d)
    t0 = time.perf_counter()
    n_human = a.ph2d_episodes // 2
    for k in range(a.ph2d_episodes):
        robot = k >= n_human
        p = ph2d / (ROBOT_DIR if robot else HUMAN_DIR) / f"processed_episode_{k}.hdf5"
        gen_ph2d_episode(p, k, a.frames, robot)
    t1 = time.perf_counter()
    limits = urdf_limits()
    mcap.mkdir(parents=True, exist_ok=True)
    for k in range(a.mcap_episodes):
        gen_bag(mcap / f"ep_{k}", k, a.seconds, limits)
    t2 = time.perf_counter()
    print(json.dumps({
        "ph2d": {"episodes": a.ph2d_episodes, "frames_per_episode": a.frames,
                 "bytes": dir_size(ph2d) if ph2d.exists() else 0,
                 "jpeg_bytes_mean": jpeg_mean_ph2d(ph2d), "gen_seconds": round(t1 - t0, 2)},
        "mcap": {"episodes": a.mcap_episodes, "seconds_per_episode": a.seconds,
                 "bytes": dir_size(mcap), "gen_seconds": round(t2 - t1, 2)},
    }))


def jpeg_mean_ph2d(ph2d: Path) -> float | None:
    import h5py
    files = sorted(ph2d.glob("*/processed_episode_*.hdf5"))
    if not files:
        return None
    lens = []
    with h5py.File(files[0], "r") as f:
        for row in f["observation.image.left"][()]:
            lens.append(np.flatnonzero(row)[-1] + 1)
    return round(float(np.mean(lens)), 1)


# ============================================================================ common

def rss_mib() -> float:
    return round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0, 1)


def report(episodes: int, frames: int, seconds: float) -> None:
    print(json.dumps({"episodes": episodes, "frames": frames, "seconds": round(seconds, 3),
                      "frames_per_s": round(frames / seconds, 1) if seconds > 0 else None,
                      "peak_rss_mib": rss_mib()}))


def write_parquet(path: Path, table, image_cols: list[str]) -> None:
    import pyarrow.parquet as pq
    path.parent.mkdir(parents=True, exist_ok=True)
    comp = {c: ("none" if c in image_cols else "zstd") for c in table.column_names}
    level = {c: 3 for c in table.column_names if c not in image_cols}
    pq.write_table(table, path, compression=comp, compression_level=level,
                   use_dictionary=[c for c in table.column_names if c not in image_cols])


def jpeg_ok(buf: np.ndarray) -> bool:
    import cv2
    img = cv2.imdecode(buf, cv2.IMREAD_COLOR)
    return img is not None and img.shape == (H, W, 3)


# ============================================================================ ref-ph2d

def cmd_ref_ph2d(a: argparse.Namespace) -> None:
    import h5py
    import pyarrow as pa

    src, out = Path(a.inp), Path(a.out)
    files = sorted(src.glob("*/processed_episode_*.hdf5"))
    if not files:
        sys.exit(f"no */processed_episode_*.hdf5 under {src}")
    start = time.perf_counter()
    frames = 0
    for p in files:
        with h5py.File(p, "r") as root:
            action = root["action"][()]
            state = root["observation.state"][()]
            rows = {v: root[f"observation.image.{v}"][()] for v in ("left", "right")}
        n = action.shape[0]
        if state.shape[0] != n or any(r.shape[0] != n for r in rows.values()):
            sys.exit(f"{p}: frame counts differ")
        s54 = np.ascontiguousarray(state[:, UNIFIED54])
        a54 = np.ascontiguousarray(action[:, UNIFIED54])
        jpegs = {}
        for v, rr in rows.items():
            width = rr.shape[1]
            out_v = []
            for i in range(n):
                row = rr[i]
                end = width - int(np.argmax(row[::-1] != 0))  # strip the zero padding
                buf = row[:end]
                if not jpeg_ok(buf):
                    sys.exit(f"{p}: observation.image.{v} row {i} does not decode")
                out_v.append(buf.tobytes())
            jpegs[v] = out_v
        table = pa.table({
            "t": pa.array(np.arange(n, dtype=np.int32)),
            "state": pa.FixedSizeListArray.from_arrays(pa.array(s54.ravel()), 54),
            "action": pa.FixedSizeListArray.from_arrays(pa.array(a54.ravel()), 54),
            "image_left": pa.array(jpegs["left"], type=pa.binary()),
            "image_right": pa.array(jpegs["right"], type=pa.binary()),
        })
        write_parquet(out / p.parent.name / f"{p.stem}.parquet", table,
                      ["image_left", "image_right"])
        frames += n
    report(len(files), frames, time.perf_counter() - start)


# ============================================================================ ref-mcap

H1_HEAD_POS = np.array([0.2, 0.0, 0.5])
FINGERS = ["thumb", "index", "middle", "ring", "pinky"]
TIP_OFFSETS_LEFT = np.array([[0.015, -0.013, -0.004], [-0.005, -0.04, -0.004],
                             [-0.005, -0.045, -0.004], [-0.002, -0.04, -0.004],
                             [-0.002, -0.032, -0.004]])
HAT_TIP_SCALES = np.array([1.1, 1.1, 1.1, 1.1, 1.2])
SYNC_TOL_NS = 50_000_000
IDENTITY6 = np.array([1.0, 0.0, 0.0, 0.0, 1.0, 0.0])


class H1_2:
    """pinocchio H1_2 model with tip OP_FRAMEs and a qpos26 -> q map (legs/torso 0)."""

    def __init__(self):
        import pinocchio as pin
        self.pin = pin
        # urdfdom logs two lines per link ("Visual material must contain a name attribute": the
        # URDF's <material>s are unnamed, see robots/h1_2_inspire/SOURCE.md); the model is
        # still built. Silence fd 2 for the call; real parse failures still raise.
        import os
        saved = os.dup(2)
        try:
            with open(os.devnull, "wb") as null:
                os.dup2(null.fileno(), 2)
                self.model = pin.buildModelFromUrdf(str(URDF))
        finally:
            os.dup2(saved, 2)
            os.close(saved)
        self.data = self.model.createData()
        m = self.model
        for prefix, sign in (("L", 1.0), ("R", -1.0)):
            for i, finger in enumerate(FINGERS):
                parent = f"{prefix}_thumb_distal" if finger == "thumb" else f"{prefix}_{finger}_intermediate"
                fid = m.getFrameId(parent, pin.FrameType.BODY)
                body = m.frames[fid]
                off = TIP_OFFSETS_LEFT[i] * np.array([1.0, sign, 1.0])
                m.addFrame(pin.Frame(f"{prefix}_{finger}_tip", body.parentJoint, fid,
                                     body.placement * pin.SE3(np.eye(3), off), pin.FrameType.OP_FRAME))
        self.data = m.createData()
        self.base_ids = [m.getFrameId(f"{p}_hand_base_link") for p in ("L", "R")]
        self.tip_ids = [[m.getFrameId(f"{p}_{f}_tip") for f in FINGERS] for p in ("L", "R")]
        self.q_idx = {n: m.idx_qs[m.getJointId(n)] for n in m.names[1:]}
        # <mimic> joints: pinocchio's default parser makes them independent; set them as hp-core does
        self.mimic = []
        for j in ET.parse(URDF).getroot().findall("joint"):
            mm = j.find("mimic")
            if mm is not None:
                self.mimic.append((self.q_idx[j.get("name")], self.q_idx[mm.get("joint")],
                                   float(mm.get("multiplier", "1")), float(mm.get("offset", "0"))))
        self.q26_idx = np.array([self.q_idx[n] for n in QPOS26])
        # The Inspire joints of each side (L_*/R_*: the 12 below X_hand_base_link).
        self.hand_q = [np.array([self.q_idx[n] for n in m.names[1:] if n.startswith(p + "_")])
                       for p in ("L", "R")]
        assert all(len(h) == 12 for h in self.hand_q), [len(h) for h in self.hand_q]

    def q_of(self, qpos26: np.ndarray) -> np.ndarray:
        q = np.zeros(self.model.nq)
        q[self.q26_idx] = qpos26
        for dst, src, mul, off in self.mimic:
            q[dst] = mul * q[src] + off
        return q

    def unified_state(self, qpos26: np.ndarray, head6: np.ndarray, tips: str) -> np.ndarray:
        pin, m, d = self.pin, self.model, self.data
        q = self.q_of(qpos26)
        pin.framesForwardKinematics(m, d, q)
        u = np.empty(54)
        u[0:6] = head6
        for s in (0, 1):
            b = d.oMf[self.base_ids[s]]
            r, t = b.rotation, b.translation
            o = 6 + 9 * s                       # rot6d, then pos (UNIFIED54 order)
            u[o:o + 6] = rot6d(r)
            u[o + 6:o + 9] = t - H1_HEAD_POS
            if tips == "clean":
                for i, fid in enumerate(self.tip_ids[s]):
                    local = r.T @ (d.oMf[fid].translation - t)
                    u[24 + 15 * s + 3 * i:27 + 15 * s + 3 * i] = local
        if tips == "hat":
            # The authors' HandInterface: the hand joints of one side, everything else
            # (the arm included) at 0, the hand base at that neutral pose, scale first.
            for s in (0, 1):
                qh = np.zeros(m.nq)
                qh[self.hand_q[s]] = q[self.hand_q[s]]
                pin.framesForwardKinematics(m, d, qh)
                b = d.oMf[self.base_ids[s]]
                r, t = b.rotation, b.translation
                for i, fid in enumerate(self.tip_ids[s]):
                    local = r.T @ (d.oMf[fid].translation / HAT_TIP_SCALES[i] - t)
                    u[24 + 15 * s + 3 * i:27 + 15 * s + 3 * i] = local
        return u


def quat_rot6d(x: float, y: float, z: float, w: float) -> np.ndarray:
    n = math.sqrt(x * x + y * y + z * z + w * w)
    x, y, z, w = x / n, y / n, z / n, w / n
    return np.array([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
                     2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)])


def nearest(ts: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Index of the nearest sample in sorted ts for each t, and |distance|."""
    i = np.clip(np.searchsorted(ts, t), 1, len(ts) - 1)
    left = ts[i - 1]
    right = ts[i]
    pick = np.where(np.abs(t - left) <= np.abs(right - t), i - 1, i)
    return pick, np.abs(ts[pick] - t)


def cmd_ref_mcap(a: argparse.Namespace) -> None:
    import pyarrow as pa
    from rosbags.highlevel import AnyReader

    src, out = Path(a.inp), Path(a.out)
    bags = sorted((p for p in src.glob("ep_*") if p.is_dir()),
                  key=lambda p: (len(p.name), p.name))
    if not bags:
        sys.exit(f"no ep_*/ bags under {src}")
    start = time.perf_counter()
    robot = H1_2()
    frames = 0
    for bag in bags:
        js_t, js_q, names = [], [], None
        img_t, img_data = [], []
        cmd_t = {T_LW: [], T_RW: [], T_HEAD: []}
        cmd_v = {T_LW: [], T_RW: [], T_HEAD: []}
        with AnyReader([bag]) as r:
            for conn, _log_ns, raw in r.messages(connections=r.connections):
                m = r.deserialize(raw, conn.msgtype)
                st = m.header.stamp.sec * 10**9 + m.header.stamp.nanosec
                if conn.topic == T_JS:
                    if names is None:
                        names = list(m.name)
                        perm = np.array([names.index(n) for n in QPOS26])
                    elif list(m.name) != names:
                        perm = np.array([list(m.name).index(n) for n in QPOS26])
                    js_t.append(st)
                    js_q.append(np.asarray(m.position, dtype=np.float64)[perm])
                elif conn.topic == T_CAM:
                    img_t.append(st)
                    img_data.append(m.data)
                elif conn.topic in cmd_t:
                    p, o = m.pose.position, m.pose.orientation
                    cmd_t[conn.topic].append(st)
                    cmd_v[conn.topic].append((np.array([p.x, p.y, p.z]),
                                              quat_rot6d(o.x, o.y, o.z, o.w)))
        js_t = np.array(js_t, dtype=np.int64)
        order = np.argsort(js_t, kind="stable")
        js_t, js_q = js_t[order], np.array(js_q)[order]
        img_t = np.array(img_t, dtype=np.int64)
        ji, jd = nearest(js_t, img_t)
        keep = [i for i in range(len(img_t)) if jd[i] <= SYNC_TOL_NS]
        cmds = {}
        for topic in cmd_t:
            ct = np.array(cmd_t[topic], dtype=np.int64)
            ci, cd = nearest(ct, img_t) if len(ct) > 1 else (None, None)
            cmds[topic] = (ci, cd)

        def cmd_at(topic: str, i: int):
            ci, cd = cmds[topic]
            if ci is None or cd[i] > SYNC_TOL_NS:
                return None
            return cmd_v[topic][ci[i]]

        states, jpegs, qs, ts_out = [], [], [], []
        for i in keep:
            buf = np.asarray(img_data[i], dtype=np.uint8)
            if not jpeg_ok(buf):
                continue                           # counted as undecodable, as ingest-robot does
            h = cmd_at(T_HEAD, i)
            states.append(robot.unified_state(js_q[ji[i]], IDENTITY6 if h is None else h[1], a.tips))
            jpegs.append(buf.tobytes())
            qs.append(js_q[ji[i]])
            ts_out.append(i)
        n = len(states)
        st = np.array(states)
        act = np.empty_like(st)
        for f, i in enumerate(ts_out):
            act[f] = st[min(f + 1, n - 1)]
            for s, topic in enumerate((T_LW, T_RW)):
                c = cmd_at(topic, i)
                if c is not None:
                    o = 6 + 9 * s
                    act[f, o:o + 6] = c[1]
                    act[f, o + 6:o + 9] = c[0] - H1_HEAD_POS
            h = cmd_at(T_HEAD, i)
            if h is not None:
                act[f, 0:6] = h[1]
        t_rel = img_t[ts_out] - img_t[ts_out[0]]
        table = pa.table({
            "t_ns": pa.array(t_rel, type=pa.int64()),
            "state": pa.FixedSizeListArray.from_arrays(pa.array(st.ravel()), 54),
            "action": pa.FixedSizeListArray.from_arrays(pa.array(act.ravel()), 54),
            "joint_pos": pa.FixedSizeListArray.from_arrays(pa.array(np.array(qs).ravel()), 26),
            "image_left": pa.array(jpegs, type=pa.binary()),
        })
        write_parquet(out / f"{bag.name}.parquet", table, ["image_left"])
        frames += n
    report(len(bags), frames, time.perf_counter() - start)


# ============================================================================ main

def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    g = sub.add_parser("gen", help="write deterministic benchmark data")
    g.add_argument("out")
    g.add_argument("--ph2d-episodes", type=int, default=20)
    g.add_argument("--frames", type=int, default=300)
    g.add_argument("--mcap-episodes", type=int, default=10)
    g.add_argument("--seconds", type=float, default=10.0)
    g.set_defaults(fn=cmd_gen)
    r = sub.add_parser("ref-ph2d", help="authors'-style PH2D HDF5 ingest")
    r.add_argument("inp", metavar="IN")
    r.add_argument("out", metavar="OUT")
    r.set_defaults(fn=cmd_ref_ph2d)
    r = sub.add_parser("ref-mcap", help="authors'-style ROS 2 MCAP bag ingest")
    r.add_argument("inp", metavar="IN")
    r.add_argument("out", metavar="OUT")
    r.add_argument("--tips", choices=["hat", "clean"], default="hat")
    r.set_defaults(fn=cmd_ref_mcap)
    a = ap.parse_args()
    a.fn(a)


if __name__ == "__main__":
    main()
