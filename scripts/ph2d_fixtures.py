#!/usr/bin/env python3
"""Independent-oracle fixtures for the PH2D processed-HDF5 reader.

h5py (an HDF5 writer independent of the Rust code) writes a few small
``processed_episode_<k>.hdf5`` files in the authors' processed layout
(docs: /work/shared/reference/hat-reference.md §2.1-§2.5, written by the authors'
``cet/post_process_zed.py`` and read by ``hdt/data_utils_hdt.py``), plus
``tests/data/ph2d/expected.json`` holding every stored value, so that Python-free Rust tests
can check that the reader ingests exactly what is stored.

How to rerun (Python 3.11; PyPI only, no other network access needed)::

    python3 -m venv /tmp/venv-h5 && /tmp/venv-h5/bin/pip install h5py numpy pillow
    cd <repo root>
    /tmp/venv-h5/bin/python scripts/ph2d_fixtures.py              # writes tests/data/ph2d/, then verifies it
    /tmp/venv-h5/bin/python scripts/ph2d_fixtures.py --out DIR    # write somewhere else (determinism check)
    /tmp/venv-h5/bin/python scripts/ph2d_fixtures.py --verify-only  # only read back and check tests/data/ph2d/

Versions used for the committed files: h5py 3.16.0 (bundled HDF5 2.0.0), numpy 2.4.6,
Pillow 13.0.0 (libjpeg-turbo 3.2.0), CPython 3.11.7. The JPEG bytes depend on the
libjpeg(-turbo) build behind Pillow; the HDF5 bytes on the HDF5 library version.

Determinism: every random draw comes from ``numpy.random.default_rng(SEED + k)`` with a fixed
per-file k; no wall clock is read; datasets are created with ``track_times=False`` (h5py's
default, stated explicitly) so no object timestamps are written; no creation-order tracking
(``track_order`` left at the h5py default, as the authors' plain ``h5py.File(path, 'w')`` does).
Two runs give byte-identical HDF5, JPEG and JSON output (the script's --out option exists to
check exactly that).

What is written (tests/data/ph2d/)
----------------------------------
* ``1501-pouring_fixture_human/processed_episode_0.hdf5``: human, Vision Pro mono camera
  (reference §2.1, issue #8: "most human data (e.g. 1501-*) has only the Vision Pro bottom-left
  camera"; §2.2 "The mono case (sbs=False) sets left = right": both image datasets exist and
  hold identical bytes).
* ``1400_grasping_fixture_zed/processed_episode_0.hdf5``: human, ZED stereo.
* ``302-grasp_fixture_robot/processed_episode_{0,1}.hdf5``: robot teleop, embodiment
  ``h1_inspire``, state = FK-derived human-centric 128-D vector (§2.5, "most likely").
  ``processed_episode_1`` holds TWO executions back to back (§2.1: "some hold several"). Nothing
  in the file marks the boundary; expected.json gives it as ground truth only.
* ``402-pick_fixture_robot/processed_episode_0.hdf5``: robot, ``h1_2_inspire_cmu``, the other
  state option of §2.5 (raw 26-D qpos in [100:126]) plus the optional ``old_action`` dataset
  (§2.2, UNVERIFIED in the reference; its shape here is this script's choice, see OLD_ACTION).
* ``broken/*.hdf5``: one defect each (wrong action width, a garbage JPEG row, frame-count
  mismatch). Their names do not match ``processed_episode_*.hdf5`` on purpose.
* ``expected.json``: see ``build_expected`` / the "conventions" block it contains.

Conventions (all from the reference unless marked CHOICE)
---------------------------------------------------------
* ``action``, ``observation.state``: float32 (N, 128); values only in the used slots of the §2.3
  table, every other element exactly 0.0. Head position [0:3] is always 0. rot6d = first two ROWS
  of a proper rotation matrix (computed in float64, then cast to float32). Positions in metres.
* Human state (§2.2): ``state[t] = action[t-1]``, ``state[0] = action[0]``, then ``state[:, 0:9] = 0``.
* Robot FK state (§2.4/§2.5, CHOICE of the synthetic numbers): wrist pose tracks the previous
  command with a small error, keypoint 0 is exactly (0,0,0), fingertips near the command; head
  slots [3:9] copied from the command head at the same frame.
* Images (§2.2): a true-RGB 240x320 scene is channel-reversed (R<->B) and that array is encoded
  by Pillow as if it were RGB, at quality 50: the same bytes as the authors' ``cv2.imencode`` of an
  RGB array ("bgr-as-rgb"). A standard decoder (Pillow, Rust ``image``) returns (B, G, R) of the
  true scene; swap channels 0 and 2 to get true RGB. Each frame is one uint8 row, zero-padded to
  the longest frame OF THAT DATASET (CHOICE where the reference is silent on sharing max_len
  between left and right).
* Attributes: ``sim`` = numpy bool (h5py stores an HDF5 enum over int8, FALSE=0/TRUE=1),
  ``description`` and ``embodiment`` = Python str (h5py stores scalar variable-length UTF-8
  strings), assigned exactly as ``root.attrs[name] = value``.
"""

from __future__ import annotations

import argparse
import hashlib
import io
import json
import math
import shutil
import sys
import tempfile
from pathlib import Path

import h5py
import numpy as np
import PIL
import PIL.features
from PIL import Image

SEED = 20260215
VEC = 128
H, W = 240, 320  # authors' stored image shape: resized to 320x240 (§2.2 step 3)
JPEG_QUALITY = 50
FPS = 30  # human capture and ZED rate (§1.1); the processed files store no timestamps

REPO = Path(__file__).resolve().parent.parent
DEFAULT_OUT = REPO / "tests" / "data" / "ph2d"

# §2.3 slot table: name -> (start, end)
SLOTS = {
    "head_pos": (0, 3),
    "head_rot6d": (3, 9),
    "left_kp0": (10, 13),
    "left_tips": (13, 28),
    "right_wrist_pos": (30, 33),
    "right_wrist_rot6d": (33, 39),
    "right_kp0": (40, 43),
    "right_tips": (43, 58),
    "left_wrist_pos": (80, 83),
    "left_wrist_rot6d": (83, 89),
    "qpos": (100, 126),
}
UNUSED = [(9, 10), (28, 30), (39, 40), (58, 80), (89, 100), (126, 128)]
ROT6D_SLOTS = ("head_rot6d", "right_wrist_rot6d", "left_wrist_rot6d")

# Open-hand fingertips (thumb, index, middle, ring, pinky) in the LEFT Inspire hand-base frame,
# from the H1-Inspire FK at q = 0 (tests/data/kinematics/h1_inspire_hat.fk.json, tips_clean).
# The right hand mirrors z. Closed: curled toward -x (palm side) and toward the base.
TIPS_OPEN_L = np.array([
    [-0.034, -0.118, 0.110],
    [-0.007, -0.209, 0.030],
    [-0.007, -0.214, 0.008],
    [-0.004, -0.209, -0.015],
    [-0.004, -0.199, -0.037],
])
TIPS_CLOSED_L = np.array([
    [-0.085, -0.095, 0.045],
    [-0.105, -0.080, 0.025],
    [-0.110, -0.082, 0.005],
    [-0.100, -0.078, -0.015],
    [-0.085, -0.075, -0.033],
])
MIRROR_Z = np.array([1.0, 1.0, -1.0])

# Hand-base orientations at the robot's zero pose (pelvis frame, from the same FK fixture):
# fingers (base -y) point forward (+x).
R_BASE_L = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
R_BASE_R = np.array([[0.0, -1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])

# H1_2 arm limits (§5.3, left side; right side mirrors roll/yaw) and the 26-D motor layout (§2.5)
H1_2_LEFT_ARM_LIMITS = [(-3.14, 1.57), (-0.38, 3.4), (-2.66, 3.01), (-0.95, 3.18),
                        (-3.01, 2.75), (-0.4625, 0.4625), (-1.27, 1.27)]

# CHOICE: the reference says only "old_action: joint-space actions, read when
# control_mode=='qpos', UNVERIFIED whether present". Because the policy's action_dim is 128 and the
# loader swaps old_action in for action, it is written here as float32 (N,128) with the 26 joint
# targets in [100:126] and zeros elsewhere.
OLD_ACTION = "old_action"


# ----------------------------------------------------------------------------- math helpers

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
    """pytorch3d matrix_to_rotation_6d: the first two ROWS, row-major (§2.3)."""
    return np.concatenate([r[0], r[1]])


def smoothstep(t: np.ndarray, a: float, b: float) -> np.ndarray:
    x = np.clip((t - a) / (b - a), 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def small_rotation(rng: np.random.Generator, sigma: float) -> np.ndarray:
    a, b, c = rng.normal(0.0, sigma, 3)
    return rz(a) @ ry(b) @ rx(c)


# ----------------------------------------------------------------------------- trajectories

def command_frames(n: int, rng: np.random.Generator, task: str, world_yaw: float,
                   reach_r: np.ndarray, reach_l: np.ndarray, rest_r: np.ndarray,
                   rest_l: np.ndarray, phase: float = 0.0) -> np.ndarray:
    """The teleop/VR command in the unified space (float64 (n,128)), as cmd_dict2policy lays it out.

    Frames follow §1.3/§2.4: wrists in the z-up XR world minus the head position (so the world yaw
    of the XR session rotates positions and orientations alike), head = world head rotation only,
    fingertips in the Inspire hand-base frame, keypoint 0 ~ 0.
    """
    t = np.linspace(0.0, 1.0, n)
    reach = smoothstep(t, 0.05, 0.40)
    grip = smoothstep(t, 0.35, 0.50)
    move = smoothstep(t, 0.55, 0.90)
    yaw = rz(world_yaw)
    out = np.zeros((n, VEC), dtype=np.float64)
    for i in range(n):
        wob = math.sin(2 * math.pi * (t[i] * 1.3 + phase))
        # head: looking down at the table, slight yaw/roll wobble; translation dropped (slot 0:3 = 0)
        r_head = yaw @ rz(0.06 * wob - 0.1 * reach[i]) @ ry(0.55 + 0.08 * reach[i]) @ rx(0.02 * wob)
        out[i, 3:9] = rot6d(r_head)

        # right hand: reach, grasp, then pour (tilt about the forward axis) or lift-and-place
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

        # left hand: pouring holds the cup (reach + grip, still); grasping idles near rest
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

        # fingertips in the hand-base frames; keypoint 0 ~ 0 (wrist landmark vs wrist pose round-off)
        tips_r = (TIPS_OPEN_L + grip[i] * (TIPS_CLOSED_L - TIPS_OPEN_L)) * MIRROR_Z
        tips_l = TIPS_OPEN_L + g_l * (TIPS_CLOSED_L - TIPS_OPEN_L)
        out[i, 43:58] = (tips_r + rng.normal(0.0, 0.002, (5, 3))).ravel()
        out[i, 13:28] = (tips_l + rng.normal(0.0, 0.002, (5, 3))).ravel()
        out[i, 40:43] = rng.normal(0.0, 1e-8, 3)
        out[i, 10:13] = rng.normal(0.0, 1e-8, 3)
    return out


def human_state(action32: np.ndarray) -> np.ndarray:
    """§2.2: state[t] = action[t-1], state[0] = action[0], then head slots [0:9] zeroed."""
    state = np.empty_like(action32)
    state[0] = action32[0]
    state[1:] = action32[:-1]
    state[:, 0:9] = 0.0
    return state


def fk_state(action64: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Robot FK-derived human-centric state (§2.4/§2.5): tracks the previous command."""
    n = action64.shape[0]
    out = np.zeros_like(action64)
    tip_bias = rng.normal(0.0, 0.006, (2, 5, 3))
    for i in range(n):
        src = action64[max(i - 1, 0)]
        out[i, 3:9] = action64[i, 3:9]  # head slot taken from the cmd head
        for pos, rot, kp, tips, side in ((30, 33, 40, 43, 0), (80, 83, 10, 13, 1)):
            out[i, pos:pos + 3] = src[pos:pos + 3] + rng.normal(0.0, 0.003, 3)
            r = np.vstack([src[rot:rot + 3], src[rot + 3:rot + 6]])
            r = np.vstack([r, np.cross(r[0], r[1])])
            u, _, vt = np.linalg.svd(r)  # re-orthonormalise the command rotation
            r = (u @ vt) @ small_rotation(rng, 0.02)
            out[i, rot:rot + 6] = rot6d(r)
            out[i, kp:kp + 3] = 0.0  # keypoint 0 exactly zero for FK
            t = src[tips:tips + 15].reshape(5, 3) + tip_bias[side] + rng.normal(0.0, 0.001, (5, 3))
            out[i, tips:tips + 15] = t.ravel()
    return out


def qpos_trajectory(n: int, rng: np.random.Generator) -> np.ndarray:
    """26-D H1_2 motor vector (§2.5 layout): arm joints in rad, Inspire hand normalised [0,1], 1 = open."""
    t = np.linspace(0.0, 1.0, n)
    reach = smoothstep(t, 0.05, 0.45)
    grip = smoothstep(t, 0.40, 0.55)
    lift = smoothstep(t, 0.60, 0.95)
    q = np.zeros((n, 26), dtype=np.float64)
    for i in range(n):
        l_arm = [-0.25, 0.25, 0.0, 0.9, 0.0, 0.05, 0.0]
        r_arm = [-0.3 - 0.6 * reach[i] - 0.2 * lift[i], -0.2 - 0.1 * reach[i], 0.1 * reach[i],
                 1.0 - 0.5 * reach[i] + 0.2 * lift[i], -0.3 * reach[i], 0.15 * reach[i], 0.05]
        q[i, 0:7] = np.array(l_arm) + rng.normal(0.0, 0.002, 7)
        q[i, 7:13] = [0.98, 0.98, 0.98, 0.98, 0.9, 0.95]
        q[i, 13:20] = np.array(r_arm) + rng.normal(0.0, 0.002, 7)
        c = 1.0 - 0.8 * grip[i]
        q[i, 20:26] = [c, c, c + 0.05, c + 0.03, 0.6, 1.0 - 0.6 * grip[i]]
    q[:, 7:13] = np.clip(q[:, 7:13], 0.0, 1.0)
    q[:, 20:26] = np.clip(q[:, 20:26], 0.0, 1.0)
    for j, (lo, hi) in enumerate(H1_2_LEFT_ARM_LIMITS):
        assert lo <= q[:, j].min() and q[:, j].max() <= hi
    return q


# ----------------------------------------------------------------------------- images

def render_scene(i: int, n: int, rng: np.random.Generator, task: str, robot: bool,
                 disparity: float) -> np.ndarray:
    """A smooth, warm egocentric table scene in TRUE RGB, uint8 (240, 320, 3).

    Wall (beige) above, wooden table below, a red object and a hand (skin or grey robot hand)
    that moves toward it. True means are R > G > B by a wide margin, so a reader that forgets the
    R<->B swap is caught. ``disparity`` shifts near objects for the right stereo view.
    """
    t = i / max(n - 1, 1)
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float64)
    img = np.empty((H, W, 3), dtype=np.float64)
    horizon = 95.0 + 6.0 * math.sin(2 * math.pi * t)
    wall = np.array([205.0, 188.0, 158.0]) - 0.12 * yy[..., None]
    table = np.array([158.0, 106.0, 62.0]) + 18.0 * np.sin(xx / 23.0 + yy / 61.0)[..., None]
    img[:] = np.where((yy < horizon)[..., None], wall, table)
    # object: red can / bottle on the table
    ox, oy = 190.0 - disparity, 150.0 - 25.0 * max(0.0, (t - 0.6) / 0.4)
    obj = ((xx - ox) / 22.0) ** 2 + ((yy - oy) / 38.0) ** 2 < 1.0
    img[obj] = [196.0, 36.0, 40.0] if task != "pour" else [60.0, 120.0, 190.0]
    if task == "pour":  # a red cup for the pouring task
        cup = ((xx - 110.0 + disparity) / 26.0) ** 2 + ((yy - 170.0) / 24.0) ** 2 < 1.0
        img[cup] = [205.0, 40.0, 45.0]
    # hand: moves from the lower right toward the object
    hx = 300.0 - 110.0 * min(1.0, t / 0.45) - 1.5 * disparity
    hy = 235.0 - 70.0 * min(1.0, t / 0.45)
    hand = ((xx - hx) / 34.0) ** 2 + ((yy - hy) / 26.0) ** 2 < 1.0
    img[hand] = [150.0, 150.0, 155.0] if robot else [222.0, 170.0, 138.0]
    img += rng.normal(0.0, 1.5, img.shape)  # sensor noise, mild
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def encode_bgr_as_rgb(true_rgb: np.ndarray) -> bytes:
    """The authors' bytes: cv2.imencode (assumes BGR) of an RGB array == Pillow encoding of the
    channel-reversed array as RGB (§2.2 image gotcha)."""
    swapped = np.ascontiguousarray(true_rgb[..., ::-1])
    buf = io.BytesIO()
    Image.fromarray(swapped, mode="RGB").save(buf, format="JPEG", quality=JPEG_QUALITY)
    data = buf.getvalue()
    assert data[:2] == b"\xff\xd8" and data[-2:] == b"\xff\xd9"
    return data


def pad_rows(jpegs: list[bytes]) -> np.ndarray:
    width = max(len(j) for j in jpegs)
    rows = np.zeros((len(jpegs), width), dtype=np.uint8)
    for i, j in enumerate(jpegs):
        rows[i, : len(j)] = np.frombuffer(j, dtype=np.uint8)
    return rows


def image_streams(n: int, rng: np.random.Generator, task: str, robot: bool, stereo: bool,
                  restarts: list[int] | None = None) -> tuple[list[bytes], list[bytes], list]:
    """JPEG bytes for left and right, plus the true-RGB source means (per frame, per view)."""
    left, right, means = [], [], []
    starts = restarts or [0]
    bounds = starts + [n]
    for s, e in zip(bounds[:-1], bounds[1:]):
        for i in range(s, e):
            li = render_scene(i - s, e - s, rng, task, robot, 0.0)
            lj = encode_bgr_as_rgb(li)
            if stereo:
                ri = render_scene(i - s, e - s, rng, task, robot, 9.0)
                rj = encode_bgr_as_rgb(ri)
            else:  # mono: left = right (§2.2, sbs=False)
                ri, rj = li, lj
            left.append(lj)
            right.append(rj)
            means.append({"left": li.reshape(-1, 3).mean(0).tolist(),
                          "right": ri.reshape(-1, 3).mean(0).tolist()})
    return left, right, means


# ----------------------------------------------------------------------------- writing

def write_h5(path: Path, attrs: dict, datasets: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with h5py.File(path, "w") as root:  # library defaults, as the authors' plain h5py.File(…, 'w')
        for k, v in attrs.items():
            root.attrs[k] = v
        for k, v in datasets.items():
            root.create_dataset(k, data=v, track_times=False)


def episode_specs():
    """(relative path, attrs, builder) for every valid fixture file."""
    return [
        ("1501-pouring_fixture_human/processed_episode_0.hdf5", 1, dict(
            kind="human", camera="vision_pro_mono", task="pour", n=24, world_yaw=0.35,
            sim=False, embodiment="human_avp",
            description="pour the water from the bottle into the cup")),
        ("1400_grasping_fixture_zed/processed_episode_0.hdf5", 2, dict(
            kind="human", camera="zed_stereo", task="grasp", n=22, world_yaw=-0.8,
            sim=False, embodiment="human_zed",
            description="grasp the can and put it in the box")),
        ("302-grasp_fixture_robot/processed_episode_0.hdf5", 3, dict(
            kind="robot", camera="zed_stereo", task="grasp", n=20, world_yaw=0.0,
            sim=False, embodiment="h1_inspire", state_kind="fk",
            description="grasp the coke can")),
        ("302-grasp_fixture_robot/processed_episode_1.hdf5", 4, dict(
            kind="robot", camera="zed_stereo", task="grasp", n=28, world_yaw=0.0,
            sim=False, embodiment="h1_inspire", state_kind="fk", executions=[14, 14],
            description="grasp the coke can")),
        ("402-pick_fixture_robot/processed_episode_0.hdf5", 5, dict(
            kind="robot", camera="zed_stereo", task="grasp", n=16, world_yaw=0.0,
            sim=False, embodiment="h1_2_inspire_cmu", state_kind="qpos",
            description="pick up the block and place it on the red pad")),
    ]


HUMAN_REST = (np.array([0.30, -0.22, -0.55]), np.array([0.30, 0.22, -0.55]))
HUMAN_REACH = (np.array([0.48, -0.10, -0.42]), np.array([0.42, 0.12, -0.45]))
ROBOT_REST = (np.array([0.10, -0.21, -0.40]), np.array([0.10, 0.21, -0.40]))
ROBOT_REACH = (np.array([0.32, -0.12, -0.30]), np.array([0.28, 0.14, -0.32]))


def build_episode(k: int, spec: dict) -> tuple[dict, dict, dict]:
    """Returns (attrs, datasets, ground-truth extras)."""
    rng = np.random.default_rng(SEED + k)
    n = spec["n"]
    robot = spec["kind"] == "robot"
    rest, reach = (ROBOT_REST, ROBOT_REACH) if robot else (HUMAN_REST, HUMAN_REACH)
    lengths = spec.get("executions", [n])
    assert sum(lengths) == n
    starts = [int(x) for x in np.cumsum([0] + lengths[:-1])]
    act_parts, state_parts, qpos_parts = [], [], []
    for e, m in enumerate(lengths):
        jitter = np.array([0.01 * e, -0.015 * e, 0.0])
        a64 = command_frames(m, rng, spec["task"], spec["world_yaw"], reach[0] + jitter,
                             reach[1] - jitter, rest[0], rest[1], phase=0.3 * e)
        a32 = a64.astype(np.float32)
        act_parts.append(a32)
        if not robot:
            state_parts.append(human_state(a32))
        elif spec["state_kind"] == "fk":
            state_parts.append(fk_state(a64, rng).astype(np.float32))
        else:
            q = qpos_trajectory(m, rng)
            s = np.zeros((m, VEC), dtype=np.float64)
            s[:, 100:126] = q
            state_parts.append(s.astype(np.float32))
            qpos_parts.append(q)
    action = np.concatenate(act_parts)
    state = np.concatenate(state_parts)
    left, right, src_means = image_streams(n, rng, spec["task"], robot,
                                           spec["camera"] == "zed_stereo", starts)
    datasets = {"action": action, "observation.state": state,
                "observation.image.left": pad_rows(left),
                "observation.image.right": pad_rows(right)}
    if qpos_parts:
        q = np.concatenate(qpos_parts)
        old = np.zeros((n, VEC), dtype=np.float64)
        old[:-1, 100:126] = q[1:]  # joint targets lead the measured joints by one frame
        old[-1, 100:126] = q[-1]
        datasets[OLD_ACTION] = old.astype(np.float32)
    attrs = {"sim": np.bool_(spec["sim"]), "description": spec["description"],
             "embodiment": spec["embodiment"]}
    extras = {"jpegs": {"observation.image.left": left, "observation.image.right": right},
              "source_means": src_means,
              "executions": [[s, s + m] for s, m in zip(starts, lengths)]}
    return attrs, datasets, extras


def build_broken(out: Path) -> list[dict]:
    """One defect per file; otherwise the same layout as a valid human file (6 frames)."""
    entries = []
    defects = [
        ("broken/action_127_columns.hdf5", "action_shape",
         "action is float32 (6, 127): the last column of the 128-D vector is missing; "
         "observation.state is the correct (6, 128)"),
        ("broken/garbage_jpeg_row.hdf5", "garbage_jpeg",
         "observation.image.left row 2 holds 1500 non-JPEG bytes (ASCII tag then random bytes, no "
         "FFD8 start / FFD9 end marker), zero-padded like the rest; all other rows are valid JPEGs"),
        ("broken/frame_count_mismatch.hdf5", "frame_count_mismatch",
         "action has 6 rows, observation.state only 5 (last row dropped); both image datasets have 6"),
    ]
    for j, (rel, kind, text) in enumerate(defects):
        rng = np.random.default_rng(SEED + 100 + j)
        n = 6
        a64 = command_frames(n, rng, "grasp", 0.2, HUMAN_REACH[0], HUMAN_REACH[1],
                             HUMAN_REST[0], HUMAN_REST[1])
        action = a64.astype(np.float32)
        state = human_state(action)
        left, right, _ = image_streams(n, rng, "grasp", False, True)
        extra = {}
        if kind == "action_shape":
            action = np.ascontiguousarray(action[:, :127])
        elif kind == "garbage_jpeg":
            bad = b"NOT A JPEG: garbage row for the reader's error path\n"
            bad = bad + rng.integers(1, 256, 1500 - len(bad), dtype=np.uint8).tobytes()
            assert not bad.startswith(b"\xff\xd8") and b"\xff\xd9" not in bad
            left[2] = bad
            extra = {"dataset": "observation.image.left", "row": 2, "garbage_length": len(bad),
                     "garbage_sha256": hashlib.sha256(bad).hexdigest()}
        elif kind == "frame_count_mismatch":
            state = np.ascontiguousarray(state[:5])
        datasets = {"action": action, "observation.state": state,
                    "observation.image.left": pad_rows(left),
                    "observation.image.right": pad_rows(right)}
        attrs = {"sim": np.bool_(False), "description": "broken fixture: " + kind,
                 "embodiment": "human_zed"}
        write_h5(out / rel, attrs, datasets)
        entries.append({"path": rel, "defect": kind, "description": text, **extra,
                        "datasets": {k: {"dtype": str(v.dtype), "shape": list(v.shape)}
                                     for k, v in datasets.items()}})
    return entries


# ----------------------------------------------------------------------------- expected.json

def h5_type_info(tid) -> dict:
    cls = tid.get_class()
    if cls == h5py.h5t.ENUM:
        base = tid.get_super()
        members = {tid.get_member_name(i).decode(): int(tid.get_member_value(i))
                   for i in range(tid.get_nmembers())}
        return {"class": "H5T_ENUM", "base": f"{'i' if base.get_sign() else 'u'}{base.get_size()}",
                "members": members, "note": "h5py's encoding of numpy bool"}
    if cls == h5py.h5t.STRING:
        return {"class": "H5T_STRING", "variable_length": bool(tid.is_variable_str()),
                "cset": "UTF-8" if tid.get_cset() == h5py.h5t.CSET_UTF8 else "ASCII"}
    if cls == h5py.h5t.FLOAT:
        return {"class": "H5T_FLOAT", "size": tid.get_size()}
    if cls == h5py.h5t.INTEGER:
        return {"class": "H5T_INTEGER", "size": tid.get_size(), "signed": bool(tid.get_sign())}
    raise ValueError(cls)


def read_attrs(root: h5py.File) -> dict:
    out = {}
    for name in sorted(root.attrs.keys()):
        aid = root.attrs.get_id(name)
        v = root.attrs[name]
        if isinstance(v, np.bool_):
            v = bool(v)
        elif isinstance(v, bytes):
            v = v.decode()
        out[name] = {"value": v, "hdf5_type": h5_type_info(aid.get_type()),
                     "shape": list(aid.shape)}
    return out


def dataset_info(ds: h5py.Dataset) -> dict:
    layout = ds.id.get_create_plist().get_layout()
    return {"dtype": str(ds.dtype), "shape": list(ds.shape),
            "layout": {h5py.h5d.CONTIGUOUS: "contiguous", h5py.h5d.CHUNKED: "chunked",
                       h5py.h5d.COMPACT: "compact"}[layout],
            "compression": ds.compression}


def nonzero_ranges(arr: np.ndarray) -> list[list[int]]:
    used = np.any(arr != 0.0, axis=0)
    ranges, start = [], None
    for i, u in enumerate(list(used) + [False]):
        if u and start is None:
            start = i
        if not u and start is not None:
            ranges.append([start, i])
            start = None
    return ranges


def unpadded(row: np.ndarray) -> bytes:
    """Trim the zero padding: a JPEG ends with FF D9, so the last nonzero byte is the D9."""
    nz = np.flatnonzero(row)
    return row[: nz[-1] + 1].tobytes() if nz.size else b""


def pillow_means(jpeg: bytes) -> list[float]:
    im = Image.open(io.BytesIO(jpeg))
    im.load()
    assert im.mode == "RGB" and im.size == (W, H)
    return np.asarray(im, dtype=np.float64).reshape(-1, 3).mean(0).tolist()


def file_entry(out: Path, rel: str, spec: dict, extras: dict) -> dict:
    path = out / rel
    raw = path.read_bytes()
    entry = {"path": rel, "size_bytes": len(raw), "sha256": hashlib.sha256(raw).hexdigest(),
             "task_folder": rel.split("/")[0], "kind": spec["kind"], "camera": spec["camera"],
             "frames": spec["n"], "executions": extras["executions"],
             "state_kind": {"human": "prev_action_head_zeroed"}.get(
                 spec["kind"], "fk_human_centric" if spec.get("state_kind") == "fk" else "qpos_26"),
             }
    with h5py.File(path, "r") as root:
        entry["attributes"] = read_attrs(root)
        entry["datasets"] = {k: dataset_info(root[k]) for k in sorted(root.keys())}
        for key in ("action", "observation.state") + ((OLD_ACTION,) if OLD_ACTION in root else ()):
            arr = root[key][()]
            entry.setdefault("nonzero_slot_ranges", {})[key] = nonzero_ranges(arr)
            entry[key] = [[float(x) for x in row] for row in arr]
        images = {}
        for key in ("observation.image.left", "observation.image.right"):
            rows = root[key][()]
            frames = []
            for i, row in enumerate(rows):
                jpeg = unpadded(row)
                assert jpeg == extras["jpegs"][key][i]
                stored = pillow_means(jpeg)
                frames.append({
                    "jpeg_length": len(jpeg),
                    "padding_bytes": int(rows.shape[1] - len(jpeg)),
                    "sha256": hashlib.sha256(jpeg).hexdigest(),
                    "decoded_means_as_stored": stored,
                    "true_rgb_means": [stored[2], stored[1], stored[0]],
                    "source_true_rgb_means": extras["source_means"][i][key.rsplit(".", 1)[1]],
                })
            images[key] = {"row_length": int(rows.shape[1]), "frames": frames}
        entry["images"] = images
        entry["left_right_identical"] = bool(
            np.array_equal(root["observation.image.left"][()], root["observation.image.right"][()]))
    return entry


CONVENTIONS = {
    "reference": "/work/shared/reference/hat-reference.md §2.1 (layout), §2.2 (keys, dtypes, JPEG rows, "
                 "channel swap), §2.3 (128-D table, rot6d), §2.4-§2.5 (frames, robot state)",
    "vector_slots": {k: list(v) for k, v in SLOTS.items()},
    "unused_slots_always_zero": [list(u) for u in UNUSED],
    "rot6d": "first two ROWS of the rotation matrix: [R00,R01,R02,R10,R11,R12] (pytorch3d matrix_to_rotation_6d)",
    "units": "positions in metres; qpos arm joints in radians, Inspire hand normalised [0,1] with 1 = open",
    "float_encoding": "action / observation.state / old_action are float32 in the files; the JSON holds each "
                      "float32 value converted exactly to a Python float (repr, shortest round-trip for f64); "
                      "parse as f64 and cast to f32, or parse as f32: both give the stored value bit-exactly",
    "human_state": "state[t] = action[t-1], state[0] = action[0], then state[:, 0:9] = 0",
    "robot_fk_state": "FK-derived human-centric vector; head slot [3:9] = the action's head at the same frame, "
                      "keypoint 0 slots exactly 0",
    "image_channel_order": "bgr-as-rgb",
    "image_channel_order_explained": "the authors convert frames to RGB and pass them to cv2.imencode, which "
                                     "assumes BGR, so the JPEGs store R and B swapped. A standard decoder "
                                     "(Pillow, Rust image) returns channels (true B, G, true R) = "
                                     "'decoded_means_as_stored'; swap channels 0 and 2 to get true RGB = "
                                     "'true_rgb_means' (what cv2.imdecode returns and training sees).",
    "image_shape_hwc": [H, W, 3],
    "jpeg": {"quality": JPEG_QUALITY, "encoder": "Pillow JPEG (libjpeg-turbo), baseline, 4:2:0, JFIF",
             "rows": "uint8 (N, max_len): one JPEG per row, zero-padded to the longest frame of that dataset; "
                     "no length is stored. jpeg_length counts up to and including the FF D9 end marker "
                     "(= index of the last nonzero byte + 1)"},
    "channel_means": "mean over all pixels of each decoded channel, Pillow decoder; another decoder "
                     "(IDCT / chroma upsampling differences) should agree within ~1.0, so test with a "
                     "tolerance of 2.0. 'source_true_rgb_means' are the pre-JPEG scene means (R > G > B by "
                     "a wide margin, so a missing swap is obvious)",
    "attributes": "sim: numpy bool -> HDF5 enum over int8 {FALSE: 0, TRUE: 1}; description, embodiment: "
                  "scalar variable-length UTF-8 strings",
    "executions": "[start, end) frame ranges of each execution; ground truth only, nothing in the file marks them",
    "hdf5": "written by h5py with library defaults (superblock v0, contiguous datasets, no filters, no "
            "timestamps, no creation-order tracking)",
}


def build_expected(out: Path) -> dict:
    files = []
    for k, (rel, idx, spec) in enumerate(episode_specs()):
        attrs, datasets, extras = build_episode(idx, spec)
        write_h5(out / rel, attrs, datasets)
        files.append(file_entry(out, rel, spec, extras))
    broken = build_broken(out)
    for b in broken:
        raw = (out / b["path"]).read_bytes()
        b["size_bytes"] = len(raw)
        b["sha256"] = hashlib.sha256(raw).hexdigest()
    return {
        "generator": "scripts/ph2d_fixtures.py",
        "versions": {"h5py": h5py.__version__, "hdf5": h5py.version.hdf5_version,
                     "numpy": np.__version__, "pillow": PIL.__version__,
                     "libjpeg_turbo": PIL.features.version_feature("libjpeg_turbo"),
                     "python": ".".join(map(str, sys.version_info[:3]))},
        "seed": SEED,
        "conventions": CONVENTIONS,
        "notes": {
            "embodiment_human_avp": "CHOICE: the reference names only 'human_zed' as a human embodiment string "
                                    "and says any string containing 'human' counts as human; the Vision Pro "
                                    "mono file uses 'human_avp' to exercise that rule",
            "old_action": "UNVERIFIED in the reference; written only in 402 as float32 (N,128), joint targets in "
                          "[100:126], to check that readers tolerate the optional dataset",
            "qpos_state": "the 402 file uses the reference's other robot-state option (raw qpos in [100:126]); "
                          "the 302 files use the FK human-centric state the reference calls most likely",
        },
        "files": files,
        "broken": broken,
    }


def dump_json(obj, f, indent=0) -> None:
    """JSON with one line per numeric row: readable, and far smaller than json.dump(indent=…)."""
    pad = " " * indent
    if isinstance(obj, dict):
        if not obj:
            f.write("{}")
            return
        f.write("{\n")
        items = list(obj.items())
        for i, (k, v) in enumerate(items):
            f.write(pad + "  " + json.dumps(k) + ": ")
            dump_json(v, f, indent + 2)
            f.write(",\n" if i + 1 < len(items) else "\n")
        f.write(pad + "}")
    elif isinstance(obj, list) and obj and all(isinstance(x, list) for x in obj):
        f.write("[\n")
        for i, v in enumerate(obj):
            f.write(pad + "  ")
            dump_json(v, f, indent + 2)
            f.write(",\n" if i + 1 < len(obj) else "\n")
        f.write(pad + "]")
    elif isinstance(obj, list) and all(not isinstance(x, (dict, list)) for x in obj):
        f.write(json.dumps(obj, allow_nan=False))
    elif isinstance(obj, list):
        f.write("[\n")
        for i, v in enumerate(obj):
            f.write(pad + "  ")
            dump_json(v, f, indent + 2)
            f.write(",\n" if i + 1 < len(obj) else "\n")
        f.write(pad + "]")
    else:
        f.write(json.dumps(obj, allow_nan=False))


# ----------------------------------------------------------------------------- verification

def check(cond: bool, msg: str) -> None:
    if not cond:
        raise AssertionError(msg)


def verify(out: Path) -> None:
    """Read every file back with h5py and check it against expected.json (independently of the writer)."""
    exp = json.loads((out / "expected.json").read_text())
    for fe in exp["files"]:
        path = out / fe["path"]
        raw = path.read_bytes()
        check(hashlib.sha256(raw).hexdigest() == fe["sha256"], f"{path}: sha256")
        check(raw[8] == 0, f"{path}: superblock version {raw[8]}")
        with h5py.File(path, "r") as root:
            check(set(root.keys()) == set(fe["datasets"]), f"{path}: keys")
            check(read_attrs(root) == fe["attributes"], f"{path}: attributes")
            check(isinstance(root.attrs["sim"], np.bool_), f"{path}: sim type")
            check(isinstance(root.attrs["description"], str), f"{path}: description type")
            for k, info in fe["datasets"].items():
                check(dataset_info(root[k]) == info, f"{path}:{k} info")
            n = fe["frames"]
            for k in ("action", "observation.state") + ((OLD_ACTION,) if OLD_ACTION in root else ()):
                arr = root[k][()]
                check(arr.dtype == np.float32 and arr.shape == (n, VEC), f"{path}:{k} dtype/shape")
                ref = np.array(fe[k], dtype=np.float64)
                check(np.array_equal(arr.astype(np.float64), ref), f"{path}:{k} values (f64)")
                check(np.array_equal(np.array(fe[k], dtype=np.float32), arr), f"{path}:{k} values (f32)")
                for a, b in UNUSED:
                    check(not np.any(arr[:, a:b]), f"{path}:{k} unused slots {a}:{b} nonzero")
                if k != OLD_ACTION:
                    check(not np.any(arr[:, 0:3]), f"{path}:{k} head position nonzero")
            act = root["action"][()].astype(np.float64)
            st = root["observation.state"][()].astype(np.float64)
            for arr, name in ((act, "action"), (st, "observation.state")):
                for slot in ROT6D_SLOTS:
                    a, b = SLOTS[slot]
                    d = arr[:, a:b]
                    if not np.any(d):
                        continue
                    r0, r1 = d[:, 0:3], d[:, 3:6]
                    check(np.allclose(np.linalg.norm(r0, axis=1), 1, atol=1e-6)
                          and np.allclose(np.linalg.norm(r1, axis=1), 1, atol=1e-6)
                          and np.allclose((r0 * r1).sum(1), 0, atol=1e-6), f"{path}:{name} {slot} not rot6d")
            check(not np.any(act[:, 100:126]), f"{path}: action qpos slots nonzero")
            if fe["kind"] == "human":
                check(not np.any(st[:, 0:9]), f"{path}: human state head slots nonzero")
                check(np.array_equal(st[0, 9:], act[0, 9:]) and np.array_equal(st[1:, 9:], act[:-1, 9:]),
                      f"{path}: human state != previous action")
            elif fe["state_kind"] == "fk_human_centric":
                check(np.array_equal(st[:, 3:9], act[:, 3:9]), f"{path}: FK state head != cmd head")
                check(not np.any(st[:, 10:13]) and not np.any(st[:, 40:43]), f"{path}: FK kp0 nonzero")
                check(not np.any(st[:, 100:126]), f"{path}: FK state qpos slots nonzero")
            else:
                check(nonzero_ranges(st) == [[100, 126]], f"{path}: qpos state slots")
            # plausibility: wrists within arm's reach of the head, tips within a hand's span
            for a in (30, 80):
                dist = np.linalg.norm(act[:, a:a + 3], axis=1)
                check(np.all((dist > 0.3) & (dist < 0.9)), f"{path}: wrist distance {dist.min()}..{dist.max()}")
            for a in (13, 43):
                tips = np.linalg.norm(act[:, a:a + 15].reshape(-1, 5, 3), axis=2)
                check(np.all((tips > 0.05) & (tips < 0.3)), f"{path}: fingertip distance")

            for key, img in fe["images"].items():
                rows = root[key][()]
                check(rows.dtype == np.uint8 and rows.shape == (n, img["row_length"]), f"{path}:{key} shape")
                check(max(f["jpeg_length"] for f in img["frames"]) == rows.shape[1], f"{path}:{key} not tight")
                for i, fr in enumerate(img["frames"]):
                    row = rows[i]
                    L = fr["jpeg_length"]
                    jpeg = row[:L].tobytes()
                    check(not np.any(row[L:]), f"{path}:{key}[{i}] padding not zero")
                    check(jpeg[:2] == b"\xff\xd8" and jpeg[-2:] == b"\xff\xd9", f"{path}:{key}[{i}] markers")
                    check(hashlib.sha256(jpeg).hexdigest() == fr["sha256"], f"{path}:{key}[{i}] sha256")
                    check(fr["padding_bytes"] == rows.shape[1] - L, f"{path}:{key}[{i}] padding count")
                    m = pillow_means(jpeg)
                    check(m == fr["decoded_means_as_stored"], f"{path}:{key}[{i}] means")
                    check(fr["true_rgb_means"] == [m[2], m[1], m[0]], f"{path}:{key}[{i}] swap")
                    # the decoded (swapped back) image matches the true-RGB source scene
                    src = fr["source_true_rgb_means"]
                    check(all(abs(x - y) < 2.0 for x, y in zip(fr["true_rgb_means"], src)),
                          f"{path}:{key}[{i}] true means {fr['true_rgb_means']} vs source {src}")
                    check(src[0] > src[2] + 40, f"{path}:{key}[{i}] source not warm enough")
                    # a padded row decodes too (trailing zeros ignored), like cv2.imdecode
                    check(pillow_means(row.tobytes()) == m, f"{path}:{key}[{i}] padded decode")
            left = root["observation.image.left"][()]
            right = root["observation.image.right"][()]
            mono = fe["camera"] == "vision_pro_mono"
            check(np.array_equal(left, right) == mono == fe["left_right_identical"], f"{path}: mono/stereo")

    for b in exp["broken"]:
        path = out / b["path"]
        check(hashlib.sha256(path.read_bytes()).hexdigest() == b["sha256"], f"{path}: sha256")
        with h5py.File(path, "r") as root:
            for k, info in b["datasets"].items():
                check([str(root[k].dtype), list(root[k].shape)] == [info["dtype"], info["shape"]], f"{path}:{k}")
            if b["defect"] == "action_shape":
                check(root["action"].shape == (6, 127), f"{path}: action shape")
            elif b["defect"] == "garbage_jpeg":
                row = root[b["dataset"]][b["row"]]
                bad = unpadded(row)
                check(len(bad) == b["garbage_length"] and bad[:2] != b"\xff\xd8", f"{path}: garbage row")
                check(hashlib.sha256(bad).hexdigest() == b["garbage_sha256"], f"{path}: garbage sha")
                try:
                    Image.open(io.BytesIO(row.tobytes())).load()
                    raise AssertionError(f"{path}: garbage row decoded")
                except (OSError, PIL.UnidentifiedImageError):
                    pass
            elif b["defect"] == "frame_count_mismatch":
                check(root["action"].shape[0] == 6 and root["observation.state"].shape[0] == 5, f"{path}: counts")
    print(f"verified {len(exp['files'])} files and {len(exp['broken'])} broken files in {out}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT)
    ap.add_argument("--verify-only", action="store_true")
    args = ap.parse_args()
    out = args.out
    if not args.verify_only:
        if out.exists():
            if any(out.iterdir()) and not (out / "expected.json").exists():
                sys.exit(f"refusing to replace {out}: not empty and holds no expected.json")
            shutil.rmtree(out)
        out.mkdir(parents=True)
        expected = build_expected(out)
        with tempfile.NamedTemporaryFile("w", dir=out, delete=False, suffix=".tmp") as f:
            dump_json(expected, f)
            f.write("\n")
        Path(f.name).replace(out / "expected.json")
        for p in sorted(out.rglob("*")):
            if p.is_file():
                print(f"{p.stat().st_size:>9}  {p.relative_to(out)}")
    verify(out)


if __name__ == "__main__":
    main()
