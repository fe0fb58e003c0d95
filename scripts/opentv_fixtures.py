#!/usr/bin/env python3
"""Independent-oracle fixtures for the reader of OpenTeleVision robot-teleop RAW recordings (H1_2 + Inspire).

h5py and OpenCV (independent of the Rust code) write one small teleop session with two episodes in
the raw layout the OpenTeleVision teleop stack records on the humanoid (reference
/work/shared/reference/hat-reference.md §1.4, sharing the per-episode file conventions of the
human capture, §1.1), and ``tests/data/opentv/expected.json`` holds what a faithful reader must
make of them, recomputed from the files on disk (h5py + json + cv2.VideoCapture) by following the
reference literally (§1.3, §2.3, §2.5).

Setup and rerun (CPython 3.11; PyPI only)::

    python3 -m venv /tmp/venv-opentv && /tmp/venv-opentv/bin/pip install h5py numpy opencv-python-headless
    cd <repo root>
    /tmp/venv-opentv/bin/python scripts/opentv_fixtures.py               # write tests/data/opentv/, then verify
    /tmp/venv-opentv/bin/python scripts/opentv_fixtures.py --out DIR     # write elsewhere (determinism check:
                                                                          #   diff -r DIR tests/data/opentv)
    /tmp/venv-opentv/bin/python scripts/opentv_fixtures.py --verify-only # re-read the files, recompute, compare

Versions used for the committed files: h5py 3.16.0 (bundled HDF5 2.0.0), numpy 2.4.6,
opencv-python-headless (cv2 5.1.0, FFmpeg backend), CPython 3.11.7; expected.json records them.
Two runs into different folders gave byte-identical files (HDF5, mp4, JSON). The mp4 bytes depend
on the FFmpeg/OpenCV build; nothing in expected.json depends on decoded pixel values (only on the
frame count / size / fps the container declares and OpenCV decodes).

Determinism: numpy ``default_rng(SEED + episode number)`` for every random draw; no wall clock
(every ``time.time()`` value is synthetic, from BASE_EPOCH = the session-folder time
2025-02-12 10:15:30 UTC); HDF5 datasets written with ``track_times=False``; JSON by a fixed writer.

Files (tests/data/opentv/602-opentv_fixture_h1_2-2025_02_12-10_15_30/)
-------------------------------------------------------------------------
``episode_<k>.hdf5`` (k = 0, 1), all float64 (numpy default, as ``Dataset.save_to_hdf5``):

  ==========================================  =========  ==========================================
  key                                          shape      content
  ==========================================  =========  ==========================================
  /obs/timestamp                               (N,)       seconds (synthetic time.time())
  /obs/qpos                                    (N, 28)    measured joints, OBS_QPOS28 below
  /obs/qvel                                    (N, 14)    measured arm joint velocities, rad/s
  /action/joint_pos                            (N, 28)    commanded joints (IK + hand retarget),
                                                          ACTION_JOINT_POS28 below
  /action/cmd/head_mat                         (N, 4, 4)  as the human capture (§1.1, §1.3)
  /action/cmd/rel_left_wrist_mat               (N, 4, 4)
  /action/cmd/rel_right_wrist_mat              (N, 4, 4)
  /action/cmd/rel_left_hand_keypoints          (N, 25, 3)
  /action/cmd/rel_right_hand_keypoints         (N, 25, 3)
  ==========================================  =========  ==========================================

``episode_<k>_meta.json`` (the §1.1 keys; embodiment "h1_2_inspire"), ``episode_<k>_stereo.mp4``
(2560x720 side by side, mp4v, 30 fps, flat colours), ``episode_<k>_vid_timestamps.json``
(``{"video_frame_timestamps": [...]}``). No ``.svo`` (needs the ZED SDK; nothing reads it).

  =========  =====  =====  ======================================================================
  episode    poses  video  what it tests
  =========  =====  =====  ======================================================================
  episode_0  180    180    6.0 s clean teleop: 28-D qpos with 2 waist values, 28-D joint_pos with
                           2 head values, normalised hands, cmd -> 54-D
  episode_1  186    186    6.2 s; /obs/qpos rows 92, 93, 94 are all-NaN (3 consecutive rows in
                           the middle; every other key stays finite, /obs/qvel included)
  =========  =====  =====  ======================================================================

Layouts (CHOICES where the reference is silent; written into expected.json "layouts")
---------------------------------------------------------------------------------------
The reference (§1.4) gives only the counts: qpos "14 + 12, BUG: should be 26 but actually 28,
recorded 2 more waist joints"; joint_pos "28 = 14 arm + 12 hand + 2 head". The order is therefore
the documented CHOICE of the brief that asked for this script:

* /obs/qpos (28):      [left arm 7, right arm 7, left hand 6, right hand 6, waist 2]
* /action/joint_pos (28): [left arm 7, right arm 7, left hand 6, right hand 6, head 2]
* /obs/qvel (14):      [left arm 7, right arm 7] (the "14" of the docstring; CHOICE: the arms)
* arm order (H1_2 URDF names, ``libs/hp-core/robots/h1_2_inspire/h1_2.urdf``):
  {side}_shoulder_pitch, _shoulder_roll, _shoulder_yaw, _elbow, _wrist_roll, _wrist_pitch,
  _wrist_yaw (all ``_joint``).
* hand order inside each 6 (§2.5 H1_QPOS_* / HAND_LOWER order): index, middle, pinky, ring,
  thumb_yaw, thumb_pitch = {L,R}_index_proximal_joint, _middle_proximal_joint,
  _pinky_proximal_joint, _ring_proximal_joint, _thumb_proximal_yaw_joint,
  _thumb_proximal_pitch_joint. Values are the normalised Inspire command in [0, 1], 1 = open.
  (The Inspire DDS/hardware order pinky, ring, middle, index, thumb_bend, thumb_rotation with the
  right hand first is NOT used here: the brief fixes the §2.5 order.)
* waist 2: names "waist_0", "waist_1" (CHOICE: the reference names no joints; the H1_2 URDF has a
  single ``torso_joint``); small sinusoids (|q| <= 0.02 rad). A reader drops them.
* head 2: names "head_yaw", "head_pitch" (CHOICE; no such joints in the URDF): the yaw (about z)
  and pitch (about y) of the cmd head_mat rotation, ``R = Rz(yaw) Ry(pitch) Rx(roll)``. A reader
  drops them.

The 26-D vector (§2.5 H1_QPOS_*): [L arm 7, L hand 6, R arm 7, R hand 6] with the same joint
orders; expected.json gives ``qpos26_from_obs_qpos28[k]`` = the 28-index feeding slot k.
Hands back to radians (§2.5, cet/utils_fk.convert_hand_actions_back):
``q = (1 - x) * (HAND_UPPER - HAND_LOWER) + HAND_LOWER``, HAND_LOWER = [0, 0, 0, 0, -0.1, 0],
HAND_UPPER = [1.7, 1.7, 1.7, 1.7, 1.3, 0.5]. NOTE: thumb_pitch upper 0.5 is the authors' value;
the H1_2 URDF allows [-0.1, 0.6] for thumb_proximal_pitch, so the mapped value always lies inside.

Timestamps (§1.4, and cet/utils_fk.py ``load_hdf5(path, offset=10)`` in a public fork of the
authors' repository, Arker01/human_policy @58dc5959, read not copied):
``timestamps_ms = np.array(file["/obs/timestamp"][:] * 1000, dtype=np.int64) - 10``, i.e.
float64 seconds * 1000, truncated toward zero to int64 ms, THEN minus 10 ms. expected.json gives
the stored seconds (full float64 repr), that int64 ms value, and the float ``s * 1000 - 10``. Every
``s * 1000`` is kept >= 1e-3 ms away from an integer (checked), so truncation is unambiguous.

54-D action (§2.3, §2.4; cet/utils.cmd_dict2policy, the human path; §2.5 "Robot actions: the
teleoperator's VR command (/action/cmd), run through the same cmd_dict2policy as human data"):
per pose frame, head rot6d of head_mat[:3,:3] (translation dropped), left wrist rot6d and
position rel_left_wrist_mat[:3,:3] / [:3,3], right likewise, fingertips
rel_*_hand_keypoints[[4, 9, 14, 19, 24]] (thumb, index, middle, ring, pinky). rot6d = the first
two ROWS ``[R00, R01, R02, R10, R11, R12]``. Field order = ``libs/hp-core/src/layout.rs``
FIELDS (read-only; the verifier re-parses it and asserts the order), written out as "layout54".
The action does not use /obs/qpos, so the NaN rows of episode_1 do not reach it.

expected.json
-------------
"layouts" (index -> joint name for obs_qpos28, action_joint_pos28, obs_qvel14, qpos26; the 28 -> 26
index maps; hand order and bounds; layout54 with offsets; fingertip keypoint indices),
"conventions" (the rules above in words), and per episode: files (bytes, sha256), meta, HDF5
keys / shapes / dtypes, counts, video (as OpenCV reads it), qpos_nan_frame_indices,
timestamps_s (as stored), timestamps_ms_int64_minus_offset, timestamps_ms_float_minus_offset,
video_timestamps_s, and one record per pose frame: ``qpos26`` (hands in radians; all null on a
NaN row), ``hand_raw12`` (the stored normalised hands, L 6 then R 6), ``action54``.

Synthetic content (CHOICES)
---------------------------
* Arm joints: ``q_j(t) = c_j + a_j sin(w_j t + p_j)`` (+ 0.37 s x episode number in t), centre and
  amplitude chosen per joint so that every value stays >= 0.15 rad inside the H1_2 URDF limits
  (checked against the URDF). /obs/qpos is sampled at the pose time; /action/joint_pos is the same
  trajectory one tick (1/30 s) AHEAD (the command leads the measurement) plus a fixed 0.01 rad
  tracking offset; /obs/qvel is the analytic derivative dq/dt at the pose time (finite everywhere).
* Hands: ``x = 0.5 + 0.5 cos(w t + p)`` per finger (opening and closing through the whole [0, 1];
  x = 1 exactly at t = 0 of episode 0 for the phase-0 fingers), the command a tick ahead.
* cmd: built in the WebXR y-up world (head near (0, 1.55, -0.2), wrists near (+-0.2, 1.1,
  -0.45), 25 WebXR landmarks per hand whose finger curl follows the commanded hand opening) and
  converted exactly as §1.3: ``head_mat = G M_head G^-1``; ``rel = (G M_wrist G^-1) H2I`` then
  ``rel[:3,3] -= head_mat[:3,3]``; ``kp = (H2I^T (G M_wrist G^-1)^-1 G p)[:3]``. Keypoint 0 ~ 1e-17.
  There is no FK relation between cmd and joints (independent signals; not needed here).
* Clocks: pose i at ``T0 + i/30 + U(-1, 1) ms``; video frame j at ``T0 + j/30 + 4 ms + U(-3, 3) ms``.
* Video: per 1280x720 view a flat background (left / right differ, per episode tint), a band on
  rows 0:48, and a 192-px bar (rows 48:720) whose left edge moves 48 + 16 (j % 8) px (left view),
  minus 48 px in the right view (disparity). CHOICE for size: the writer is opened with
  ``VIDEOWRITER_PROP_GOP_SIZE = frames`` (one intra frame; OpenCV's default GOP 12 would cost
  ~0.25 MB more per episode). Still mp4v (MPEG-4 Part 2), 30 fps, 2560x720.
"""

from __future__ import annotations

import argparse
import calendar
import hashlib
import json
import math
import platform
import re
import shutil
import sys
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import h5py
import numpy as np

SEED = 20250212
FOLDER_TIME = "2025_02_12-10_15_30"
BASE_EPOCH = float(calendar.timegm((2025, 2, 12, 10, 15, 30)))  # 1739355330.0
SESSION = "602-opentv_fixture_h1_2-" + FOLDER_TIME
FPS = 30
OFFSET_MS = 10                       # cet/utils_fk.load_hdf5(path, offset=10)
VIEW_W, VIEW_H = 1280, 720
SBS_W = 2 * VIEW_W
TIPS = [4, 9, 14, 19, 24]            # §1.2 thumb, index, middle, ring, pinky
ROUND = 9                           # decimals of joint / action values in expected.json
EMBODIMENT = "h1_2_inspire"

REPO = Path(__file__).resolve().parent.parent
DEFAULT_OUT = REPO / "tests" / "data" / "opentv"
URDF = REPO / "stages" / "hp-core" / "robots" / "h1_2_inspire" / "h1_2.urdf"
LAYOUT_RS = REPO / "stages" / "hp-core" / "src" / "layout.rs"

# ----------------------------------------------------------------------------- layouts

ARM = ["shoulder_pitch_joint", "shoulder_roll_joint", "shoulder_yaw_joint", "elbow_joint",
       "wrist_roll_joint", "wrist_pitch_joint", "wrist_yaw_joint"]
HAND = ["index_proximal_joint", "middle_proximal_joint", "pinky_proximal_joint",
        "ring_proximal_joint", "thumb_proximal_yaw_joint", "thumb_proximal_pitch_joint"]
HAND_SHORT = ["index", "middle", "pinky", "ring", "thumb_yaw", "thumb_pitch"]
HAND_LOWER = np.array([0.0, 0.0, 0.0, 0.0, -0.1, 0.0])
HAND_UPPER = np.array([1.7, 1.7, 1.7, 1.7, 1.3, 0.5])

L_ARM = ["left_" + j for j in ARM]
R_ARM = ["right_" + j for j in ARM]
L_HAND = ["L_" + j for j in HAND]
R_HAND = ["R_" + j for j in HAND]
WAIST = ["waist_0", "waist_1"]
HEAD = ["head_yaw", "head_pitch"]

OBS_QPOS28 = L_ARM + R_ARM + L_HAND + R_HAND + WAIST
ACTION_JOINT_POS28 = L_ARM + R_ARM + L_HAND + R_HAND + HEAD
OBS_QVEL14 = L_ARM + R_ARM
QPOS26 = L_ARM + L_HAND + R_ARM + R_HAND
QPOS26_FROM_28 = [OBS_QPOS28.index(n) for n in QPOS26]
HAND_SLOTS_26 = list(range(7, 13)) + list(range(20, 26))

# libs/hp-core/src/layout.rs FIELDS (name, offset, len); the verifier re-parses the file.
LAYOUT54 = [
    ("head_rot6d", 0, 6), ("left_wrist_rot6d", 6, 6), ("left_wrist_pos_m", 12, 3),
    ("right_wrist_rot6d", 15, 6), ("right_wrist_pos_m", 21, 3),
    ("left_thumb_tip_pos_m", 24, 3), ("left_index_tip_pos_m", 27, 3),
    ("left_middle_tip_pos_m", 30, 3), ("left_ring_tip_pos_m", 33, 3),
    ("left_pinky_tip_pos_m", 36, 3),
    ("right_thumb_tip_pos_m", 39, 3), ("right_index_tip_pos_m", 42, 3),
    ("right_middle_tip_pos_m", 45, 3), ("right_ring_tip_pos_m", 48, 3),
    ("right_pinky_tip_pos_m", 51, 3),
]

CMD_KEYS = ["head_mat", "rel_left_wrist_mat", "rel_right_wrist_mat",
            "rel_left_hand_keypoints", "rel_right_hand_keypoints"]
H5_KEYS = ["/obs/timestamp", "/obs/qpos", "/obs/qvel", "/action/joint_pos"] + \
    ["/action/cmd/" + k for k in CMD_KEYS]

# ----------------------------------------------------------------------------- arm motion
# (centre, amplitude, angular frequency rad/s, phase) per joint, left arm; the right arm mirrors
# roll / yaw joints (sign flip of centre) and uses other phases.
ARM_MOTION_L = [
    (-0.40, 0.35, 1.10, 0.0),    # shoulder_pitch  [-3.14, 1.57]
    (0.35, 0.20, 0.90, 0.5),     # shoulder_roll   [-0.38, 3.40]
    (0.10, 0.30, 0.70, 1.0),     # shoulder_yaw    [-2.66, 3.01]
    (1.00, 0.40, 1.30, 1.5),     # elbow           [-0.95, 3.18]
    (0.00, 0.40, 0.80, 2.0),     # wrist_roll      [-3.01, 2.75]
    (0.00, 0.25, 1.70, 2.5),     # wrist_pitch     [-0.4625, 0.4625]
    (0.00, 0.45, 1.20, 3.0),     # wrist_yaw       [-1.27, 1.27]
]
MIRROR = [1, -1, -1, 1, -1, 1, -1]
ARM_MOTION_R = [(m * c, a, w, p + 0.8) for (c, a, w, p), m in zip(ARM_MOTION_L, MIRROR)]
HAND_W = [1.3, 1.1, 1.5, 1.2, 1.12, 1.4]   # every finger runs a full open-close cycle in 6 s
HAND_P = [0.0, 0.4, 0.8, 1.2, 0.0, 2.0]
CMD_LEAD_S = 1.0 / FPS
TRACK_OFFSET = 0.01
LIMIT_MARGIN = 0.15


@dataclass
class Episode:
    name: str
    number: int
    n: int
    t0: float
    description: str
    qpos_nan_rows: list = field(default_factory=list)


EPISODES = [
    Episode("episode_0", 0, 180, BASE_EPOCH + 5.0, "pick up the red cube with the right hand"),
    Episode("episode_1", 1, 186, BASE_EPOCH + 41.0, "pick up the red cube with the right hand",
            qpos_nan_rows=[92, 93, 94]),
]


def arm_q(t: float):
    ql = [c + a * math.sin(w * t + p) for c, a, w, p in ARM_MOTION_L]
    qr = [c + a * math.sin(w * t + p) for c, a, w, p in ARM_MOTION_R]
    return ql, qr


def arm_dq(t: float):
    dl = [a * w * math.cos(w * t + p) for c, a, w, p in ARM_MOTION_L]
    dr = [a * w * math.cos(w * t + p) for c, a, w, p in ARM_MOTION_R]
    return dl, dr


def hand_x(t: float):
    """Normalised Inspire opening (1 = open), HAND order, (left, right)."""
    xl = [0.5 + 0.5 * math.cos(w * t + p) for w, p in zip(HAND_W, HAND_P)]
    xr = [0.5 + 0.5 * math.cos(w * t + p + 1.0) for w, p in zip(HAND_W, HAND_P)]
    return xl, xr


def motion_time(ep: Episode, i: int) -> float:
    return i / FPS + 0.37 * ep.number


# ----------------------------------------------------------------------------- cmd (§1.3)

def rx(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]], dtype=np.float64)


def ry(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]], dtype=np.float64)


def rz(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]], dtype=np.float64)


def homog(r, p=(0.0, 0.0, 0.0)):
    m = np.eye(4)
    m[:3, :3] = r
    m[:3, 3] = p
    return m


G = np.array([[0.0, 0.0, -1.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])        # grd_yup2grd_zup
HAND2INSPIRE = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
GH = homog(G)
GH_INV = np.linalg.inv(GH)
H2I = homog(HAND2INSPIRE)


def xr_poses(t: float):
    head = homog(ry(0.25 + 0.2 * math.sin(0.5 * t)) @ rx(-0.35 + 0.08 * math.sin(0.8 * t + 1.0))
                 @ rz(0.04 * math.sin(1.2 * t)),
                 [0.02 * math.sin(0.6 * t), 1.55 + 0.01 * math.sin(1.1 * t), -0.20 + 0.02 * math.sin(0.4 * t)])
    left = homog(ry(0.4 + 0.3 * math.sin(0.7 * t)) @ rx(-0.6 + 0.2 * math.sin(0.9 * t))
                 @ rz(0.5 + 0.25 * math.sin(1.1 * t + 0.3)),
                 [-0.20 + 0.08 * math.sin(0.8 * t), 1.10 + 0.06 * math.sin(1.2 * t + 0.5),
                  -0.45 - 0.10 * math.sin(0.6 * t)])
    right = homog(ry(-0.5 + 0.3 * math.sin(0.8 * t + 0.2)) @ rx(-0.5 + 0.25 * math.sin(0.6 * t + 0.7))
                  @ rz(-0.4 + 0.2 * math.sin(1.3 * t)),
                  [0.22 + 0.07 * math.sin(0.9 * t + 1.0), 1.05 + 0.07 * math.sin(1.0 * t),
                   -0.40 - 0.12 * math.sin(0.7 * t + 0.8)])
    return head, left, right


def hand_landmarks(x_open, side: str, rng: np.random.Generator) -> np.ndarray:
    """25 WebXR joints in the WebXR wrist frame (fingers along -z, palm toward -y, thumb +x on
    the right hand, mirrored on the left); curl follows the commanded opening (HAND order)."""
    sx = 1.0 if side == "right" else -1.0
    pts = np.zeros((25, 3))
    tc = 0.15 + 0.6 * (1.0 - x_open[5])                  # thumb from thumb_pitch
    d0 = np.array([0.55, -0.25, -0.8])
    d0 /= np.linalg.norm(d0)
    p = np.array([0.02, -0.012, -0.018])
    pts[1] = p
    for s, seg in enumerate([0.04, 0.032, 0.028]):
        p = p + seg * (rx(-tc * (0.5 + 0.3 * s)) @ d0)
        pts[2 + s] = p
    # WebXR fingers index, middle, ring, pinky <- HAND order index 0, middle 1, ring 3, pinky 2
    for f, hi in enumerate([0, 1, 3, 2]):
        c = 0.05 + 0.6 * (1.0 - x_open[hi])
        lat = [0.024, 0.004, -0.014, -0.031][f]
        sc = [1.0, 1.07, 1.0, 0.82][f]
        j0 = 5 + 5 * f
        pts[j0] = [0.6 * lat, 0.0, -0.02]
        p = np.array([lat, 0.0, -0.09 * sc])
        pts[j0 + 1] = p
        ang = 0.0
        for s, seg in enumerate([0.045, 0.027, 0.021]):
            ang += c * (1.0, 1.2, 0.8)[s]
            p = p + seg * sc * np.array([0.0, -math.sin(ang), -math.cos(ang)])
            pts[j0 + 2 + s] = p
    pts[1:] += rng.normal(0.0, 0.0005, (24, 3))
    pts[:, 0] *= sx
    return pts


def vuer_process(head_xr, wrist_xr, landmarks_xr):
    head_mat = GH @ head_xr @ GH_INV
    w = GH @ wrist_xr @ GH_INV
    rel = w @ H2I
    rel[:3, 3] = rel[:3, 3] - head_mat[:3, 3]
    ph = np.concatenate([landmarks_xr, np.ones((25, 1))], axis=1).T
    kp = (H2I.T @ np.linalg.inv(w) @ (GH @ ph))[:3].T
    return head_mat, rel, kp


def head_yaw_pitch(r: np.ndarray):
    """R = Rz(yaw) Ry(pitch) Rx(roll)."""
    return math.atan2(r[1, 0], r[0, 0]), math.asin(max(-1.0, min(1.0, -r[2, 0])))


# ----------------------------------------------------------------------------- generation

def make_episode(ep: Episode):
    rng = np.random.default_rng(SEED + ep.number)
    n = ep.n
    qpos = np.zeros((n, 28))
    qvel = np.zeros((n, 14))
    jpos = np.zeros((n, 28))
    cmd = {k: [] for k in CMD_KEYS}
    for i in range(n):
        t = motion_time(ep, i)
        ql, qr = arm_q(t)
        dl, dr = arm_dq(t)
        xl, xr = hand_x(t)
        waist = [0.02 * math.sin(0.9 * t + 0.3), -0.015 * math.sin(0.6 * t + 1.1)]
        qpos[i] = ql + qr + xl + xr + waist
        qvel[i] = dl + dr
        cl, cr = arm_q(t + CMD_LEAD_S)
        hl, hr = hand_x(t + CMD_LEAD_S)
        head, lw, rw = xr_poses(t + CMD_LEAD_S)
        lpts = (lw @ np.concatenate([hand_landmarks(hl, "left", rng), np.ones((25, 1))], 1).T)[:3].T
        rpts = (rw @ np.concatenate([hand_landmarks(hr, "right", rng), np.ones((25, 1))], 1).T)[:3].T
        head_mat, rel_l, kp_l = vuer_process(head, lw, lpts)
        _, rel_r, kp_r = vuer_process(head, rw, rpts)
        yaw, pitch = head_yaw_pitch(head_mat[:3, :3])
        jpos[i] = [q + TRACK_OFFSET for q in cl] + [q - TRACK_OFFSET for q in cr] + hl + hr + [yaw, pitch]
        for k, v in zip(CMD_KEYS, [head_mat, rel_l, rel_r, kp_l, kp_r]):
            cmd[k].append(v)
    cmd = {k: np.array(v, dtype=np.float64) for k, v in cmd.items()}
    for r in ep.qpos_nan_rows:
        qpos[r] = np.nan
    ts = np.array([ep.t0 + i / FPS + float(rng.uniform(-0.001, 0.001)) for i in range(n)])
    vts = [ep.t0 + j / FPS + 0.004 + float(rng.uniform(-0.003, 0.003)) for j in range(n)]
    return ts, qpos, qvel, jpos, cmd, vts


def half_view(ep: Episode, j: int, view: str) -> np.ndarray:
    e = ep.number
    if view == "left":
        bg, band = (150, 100 + 12 * e, 48), (224, 224, 224)
    else:
        bg, band = (48, 84 + 12 * e, 150), (32, 32, 32)
    img = np.empty((VIEW_H, VIEW_W, 3), np.uint8)
    img[:] = bg
    img[0:48] = band
    x0 = 48 + 16 * (j % 8) - (48 if view == "right" else 0)
    img[48:720, max(x0, 0):x0 + 192] = (32, 208, 224)
    return img


def write_video(ep: Episode, path: Path) -> None:
    params = [cv2.VIDEOWRITER_PROP_GOP_SIZE, ep.n]
    vw = cv2.VideoWriter(str(path), cv2.CAP_FFMPEG, cv2.VideoWriter_fourcc(*"mp4v"), FPS,
                         (SBS_W, VIEW_H), params)
    if not vw.isOpened():
        raise SystemExit("cv2.VideoWriter(mp4v) could not open " + str(path))
    for j in range(ep.n):
        vw.write(np.hstack([half_view(ep, j, "left"), half_view(ep, j, "right")]))
    vw.release()


def write_episode(ep: Episode, d: Path) -> None:
    ts, qpos, qvel, jpos, cmd, vts = make_episode(ep)
    base = d / ep.name
    write_video(ep, Path(str(base) + "_stereo.mp4"))
    data = {"/obs/timestamp": ts, "/obs/qpos": qpos, "/obs/qvel": qvel, "/action/joint_pos": jpos}
    data.update({"/action/cmd/" + k: cmd[k] for k in CMD_KEYS})
    with h5py.File(str(base) + ".hdf5", "w") as f:
        for k in H5_KEYS:
            f.create_dataset(k, data=np.asarray(data[k], dtype=np.float64), track_times=False)
    t = [float(x) for x in ts]
    with open(str(base) + "_meta.json", "w") as f:
        json.dump({"description": ep.description, "embodiment": EMBODIMENT, "num_prop_frames": len(t),
                   "time_start": t[0], "time_end": t[-1], "total_time": t[-1] - t[0]}, f)
    with open(str(base) + "_vid_timestamps.json", "w") as f:
        json.dump({"video_frame_timestamps": vts}, f)


# ----------------------------------------------------------------------------- the oracle

def rot6d(r: np.ndarray) -> np.ndarray:
    return np.concatenate([r[0, :3], r[1, :3]])


def action54(cmd: dict, i: int) -> np.ndarray:
    h, lw, rw = cmd["head_mat"][i], cmd["rel_left_wrist_mat"][i], cmd["rel_right_wrist_mat"][i]
    kl, kr = cmd["rel_left_hand_keypoints"][i], cmd["rel_right_hand_keypoints"][i]
    parts = {
        "head_rot6d": rot6d(h[:3, :3]),
        "left_wrist_rot6d": rot6d(lw[:3, :3]), "left_wrist_pos_m": lw[:3, 3],
        "right_wrist_rot6d": rot6d(rw[:3, :3]), "right_wrist_pos_m": rw[:3, 3],
    }
    for side, kp in (("left", kl), ("right", kr)):
        for name, idx in zip(["thumb", "index", "middle", "ring", "pinky"], TIPS):
            parts[f"{side}_{name}_tip_pos_m"] = kp[idx]
    out = np.full(54, np.nan)
    for name, off, ln in LAYOUT54:
        out[off:off + ln] = parts[name]
    assert np.all(np.isfinite(out))
    return out


def hands_to_rad(x: np.ndarray) -> np.ndarray:
    return (1.0 - x) * (HAND_UPPER - HAND_LOWER) + HAND_LOWER


def jnum(x, nd=ROUND):
    x = float(x)
    if not math.isfinite(x):
        return None
    return round(x, nd) + 0.0


def read_episode(d: Path, name: str) -> dict:
    base = d / name
    with h5py.File(str(base) + ".hdf5", "r") as f:
        keys = []
        f.visit(lambda k: keys.append("/" + k) if isinstance(f[k], h5py.Dataset) else None)
        arr = {k: np.array(f[k][()]) for k in keys}
        dtypes = {k: str(f[k].dtype) for k in keys}
    meta = json.loads(Path(str(base) + "_meta.json").read_text())
    vts = json.loads(Path(str(base) + "_vid_timestamps.json").read_text())["video_frame_timestamps"]
    cap = cv2.VideoCapture(str(base) + "_stereo.mp4")
    assert cap.isOpened()
    video = {"width": int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), "height": int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)),
             "fps": float(cap.get(cv2.CAP_PROP_FPS)), "opencv_frame_count": int(cap.get(cv2.CAP_PROP_FRAME_COUNT))}
    fourcc = int(cap.get(cv2.CAP_PROP_FOURCC))
    video["opencv_fourcc"] = "".join(chr((fourcc >> (8 * k)) & 0xFF) for k in range(4))  # FFmpeg: FMP4
    raw = Path(str(base) + "_stereo.mp4").read_bytes()
    stsd = raw.rfind(b"stsd")
    video["mp4_sample_entry"] = raw[stsd + 16:stsd + 20].decode("ascii")  # first stsd entry type
    decoded = 0
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        assert frame.shape == (VIEW_H, SBS_W, 3)
        decoded += 1
    cap.release()
    video["opencv_frames_decoded"] = decoded
    return {"arrays": arr, "dtypes": dtypes, "keys": sorted(keys), "meta": meta, "vts": vts, "video": video}


def episode_expected(d: Path, name: str) -> dict:
    r = read_episode(d, name)
    a = r["arrays"]
    ts = a["/obs/timestamp"]
    qpos = a["/obs/qpos"]
    n = len(ts)
    cmd = {k: a["/action/cmd/" + k] for k in CMD_KEYS}
    ts_ms_int = np.array(ts * 1000, dtype=np.int64) - OFFSET_MS        # utils_fk.load_hdf5
    frac = ts * 1000 - np.floor(ts * 1000)
    assert np.all((frac > 1e-3) & (frac < 1 - 1e-3)), "a timestamp sits on a ms boundary"
    nan_rows = [int(i) for i in range(n) if not np.all(np.isfinite(qpos[i]))]
    frames = []
    for i in range(n):
        q26 = qpos[i][QPOS26_FROM_28].copy()
        raw26 = q26.copy()
        q26[7:13] = hands_to_rad(q26[7:13])
        q26[20:26] = hands_to_rad(q26[20:26])
        frames.append({
            "i": i,
            "qpos26": [jnum(x) for x in q26],
            "hand_raw12": [jnum(x) for x in [*raw26[7:13], *raw26[20:26]]],
            "action54": [jnum(x) for x in action54(cmd, i)],
        })
    kp0 = max(float(np.abs(cmd["rel_left_hand_keypoints"][:, 0]).max()),
              float(np.abs(cmd["rel_right_hand_keypoints"][:, 0]).max()))
    return {
        "files": {p.name: {"bytes": p.stat().st_size, "sha256": hashlib.sha256(p.read_bytes()).hexdigest()}
                  for p in sorted(d.iterdir()) if p.name.startswith(name + ".") or p.name.startswith(name + "_")},
        "meta": r["meta"],
        "hdf5_keys": r["keys"],
        "hdf5_shapes": {k: list(a[k].shape) for k in r["keys"]},
        "hdf5_dtypes": r["dtypes"],
        "counts": {"pose_frames": n, "qpos_rows": int(qpos.shape[0]), "qpos_width": int(qpos.shape[1]),
                   "qvel_rows": int(a["/obs/qvel"].shape[0]), "joint_pos_rows": int(a["/action/joint_pos"].shape[0]),
                   "video_timestamps": len(r["vts"]), "video_frames": r["video"]["opencv_frames_decoded"],
                   "qpos_nan_rows": len(nan_rows), "qpos_finite_rows": n - len(nan_rows)},
        "video": r["video"],
        "qpos_nan_frame_indices": nan_rows,
        "qvel_all_finite": bool(np.all(np.isfinite(a["/obs/qvel"]))),
        "joint_pos_all_finite": bool(np.all(np.isfinite(a["/action/joint_pos"]))),
        "keypoint0_max_abs_m": kp0,
        "timestamps_s": [float(x) for x in ts],
        "timestamps_ms_int64_minus_offset": [int(x) for x in ts_ms_int],
        "timestamps_ms_float_minus_offset": [float(x) for x in ts * 1000.0 - OFFSET_MS],
        "video_timestamps_s": [float(x) for x in r["vts"]],
        "frames": frames,
    }


def build_expected(out: Path) -> dict:
    d = out / SESSION
    return {
        "generator": "scripts/opentv_fixtures.py",
        "reference": "/work/shared/reference/hat-reference.md sections 1.1, 1.3, 1.4, 2.3, 2.5; the -10 ms "
                     "offset as cet/utils_fk.py load_hdf5 in Arker01/human_policy @58dc5959",
        "versions": {"python": platform.python_version(), "numpy": np.__version__, "h5py": h5py.__version__,
                     "hdf5": h5py.version.hdf5_version, "opencv": cv2.__version__},
        "session": SESSION,
        "embodiment": EMBODIMENT,
        "layouts": {
            "obs_qpos28": {str(i): n for i, n in enumerate(OBS_QPOS28)},
            "action_joint_pos28": {str(i): n for i, n in enumerate(ACTION_JOINT_POS28)},
            "obs_qvel14": {str(i): n for i, n in enumerate(OBS_QVEL14)},
            "qpos26": {str(i): n for i, n in enumerate(QPOS26)},
            "qpos26_from_obs_qpos28": QPOS26_FROM_28,
            "qpos26_from_action_joint_pos28": [ACTION_JOINT_POS28.index(n) for n in QPOS26],
            "qpos26_hand_slots": HAND_SLOTS_26,
            "hand_order": HAND_SHORT,
            "hand_lower": HAND_LOWER.tolist(),
            "hand_upper": HAND_UPPER.tolist(),
            "layout54": [{"name": n, "offset": o, "len": ln} for n, o, ln in LAYOUT54],
            "fingertip_keypoint_indices": {"thumb": 4, "index": 9, "middle": 14, "ring": 19, "pinky": 24},
        },
        "conventions": {
            "obs_qpos28": "[left arm 7, right arm 7, left hand 6, right hand 6, waist 2] (choice; reference gives "
                          "only '14 + 12 ... 28, recorded 2 more waist joints')",
            "action_joint_pos28": "[left arm 7, right arm 7, left hand 6, right hand 6, head 2] (choice; reference "
                                  "gives only '14 arm + 12 hand + 2 head')",
            "hands": "normalised Inspire command in [0, 1], 1 = open, order index, middle, pinky, ring, "
                     "thumb_yaw, thumb_pitch, in /obs/qpos and /action/joint_pos",
            "qpos26": "[L arm 7, L hand 6, R arm 7, R hand 6]; hands mapped back q = (1 - x)(upper - lower) + lower",
            "hand_raw12": "the normalised hand values as stored, [L hand 6, R hand 6] in hand_order (= qpos26 slots "
                          "7..12 and 20..25 before the mapping)",
            "timestamps_ms_int64_minus_offset": "np.array(s * 1000, dtype=np.int64) - 10 (truncate, then subtract)",
            "timestamps_ms_float_minus_offset": "s * 1000 - 10 in float64",
            "action54": "cmd_dict2policy on every pose frame: head rot6d of head_mat[:3,:3] (translation dropped), "
                        "wrist rot6d and position from rel_*_wrist_mat, fingertips rel_*_hand_keypoints[[4, 9, 14, "
                        "19, 24]]; rot6d = first two ROWS [R00, R01, R02, R10, R11, R12]; order = layout54",
            "rounding": f"qpos26, hand_raw12, action54 rounded to {ROUND} decimals; timestamps exact float64 repr; "
                        "null = NaN in the file",
            "waist_and_head": "waist_0/1 and head_yaw/pitch are not URDF joints; a reader drops them "
                              "(head_yaw/pitch = ZYX yaw and pitch of the cmd head_mat rotation)",
        },
        "episodes": {ep.name: episode_expected(d, ep.name) for ep in EPISODES},
    }


def dumps(obj, indent=0) -> str:
    """Deterministic JSON: dicts indented, lists of scalars on one line."""
    pad, pad1 = " " * indent, " " * (indent + 1)
    if isinstance(obj, dict):
        if not obj:
            return "{}"
        items = [f"{pad1}{json.dumps(k)}: {dumps(v, indent + 1)}" for k, v in obj.items()]
        return "{\n" + ",\n".join(items) + "\n" + pad + "}"
    if isinstance(obj, list):
        if all(not isinstance(x, (dict, list)) for x in obj):
            return "[" + ", ".join(json.dumps(x, allow_nan=False) for x in obj) + "]"
        if indent >= 2 and all(isinstance(x, dict) and not any(isinstance(v, dict) for v in x.values())
                               for x in obj):  # one compact line per record (frames, layout54)
            return "[\n" + ",\n".join(pad1 + json.dumps(x, allow_nan=False, separators=(",", ":"))
                                      for x in obj) + "\n" + pad + "]"
        items = [pad1 + dumps(x, indent + 1) for x in obj]
        return "[\n" + ",\n".join(items) + "\n" + pad + "]"
    return json.dumps(obj, allow_nan=False)


# ----------------------------------------------------------------------------- verification

def urdf_limits() -> dict:
    root = ET.parse(URDF).getroot()
    lim = {}
    for j in root.iter("joint"):
        l = j.find("limit")
        if j.get("type") == "revolute" and l is not None:
            lim[j.get("name")] = (float(l.get("lower")), float(l.get("upper")))
    return lim


def layout_rs_fields() -> list:
    src = LAYOUT_RS.read_text()
    body = src[src.index("pub const FIELDS"):]
    body = body[:body.index("];")]
    return [(m.group(1), int(m.group(2)), int(m.group(3))) for m in re.finditer(
        r'name:\s*"([a-z0-9_]+)",\s*offset:\s*(\d+),\s*len:\s*(\d+)', body)]


def verify(out: Path) -> None:
    exp_path = out / "expected.json"
    text = exp_path.read_text()
    stored = json.loads(text)
    assert dumps(build_expected(out)) + "\n" == text, "expected.json differs from a recomputation"
    assert layout_rs_fields() == LAYOUT54, "layout.rs FIELDS changed"
    lim = urdf_limits()
    d = out / SESSION
    for ep in EPISODES:
        ts, qpos, qvel, jpos, cmd, vts = make_episode(ep)
        r = read_episode(d, ep.name)
        a = r["arrays"]
        assert r["keys"] == sorted(H5_KEYS), r["keys"]
        assert all(v == "float64" for v in r["dtypes"].values())
        n = ep.n
        assert a["/obs/timestamp"].shape == (n,) and a["/obs/qpos"].shape == (n, 28)
        assert a["/obs/qvel"].shape == (n, 14) and a["/action/joint_pos"].shape == (n, 28)
        assert a["/action/cmd/head_mat"].shape == (n, 4, 4)
        assert a["/action/cmd/rel_left_hand_keypoints"].shape == (n, 25, 3)
        for k, v in [("/obs/timestamp", ts), ("/obs/qpos", qpos), ("/obs/qvel", qvel),
                     ("/action/joint_pos", jpos)] + [("/action/cmd/" + k, cmd[k]) for k in CMD_KEYS]:
            assert np.array_equal(a[k], v, equal_nan=True), k
        assert np.all(np.diff(ts) > 0.02) and np.all(np.diff(ts) < 0.05)
        assert r["vts"] == vts and np.all(np.diff(vts) > 0)
        assert r["meta"] == {"description": ep.description, "embodiment": EMBODIMENT, "num_prop_frames": n,
                             "time_start": float(ts[0]), "time_end": float(ts[-1]),
                             "total_time": float(ts[-1]) - float(ts[0])}
        v = r["video"]
        assert (v["width"], v["height"], v["fps"], v["opencv_frame_count"], v["opencv_frames_decoded"],
                v["mp4_sample_entry"]) == (SBS_W, VIEW_H, 30.0, n, n, "mp4v"), v
        # NaN rows: exactly the designed rows, whole rows, nothing else
        nan_rows = [i for i in range(n) if np.isnan(a["/obs/qpos"][i]).any()]
        assert nan_rows == ep.qpos_nan_rows and all(np.isnan(a["/obs/qpos"][i]).all() for i in nan_rows)
        assert np.all(np.isfinite(np.delete(a["/obs/qpos"], nan_rows, axis=0)))
        for k in H5_KEYS:
            if k != "/obs/qpos":
                assert np.all(np.isfinite(a[k])), k
        if ep.qpos_nan_rows:
            rr = ep.qpos_nan_rows
            assert rr == list(range(rr[0], rr[0] + 3)) and n // 3 < rr[0] < 2 * n // 3
        # joint limits (URDF) with margin, hands in [0, 1], mapped hands inside the §2.5 bounds
        fin = np.delete(a["/obs/qpos"], nan_rows, axis=0)
        for arrn, names in ((fin, OBS_QPOS28), (a["/action/joint_pos"], ACTION_JOINT_POS28)):
            for c, jn in enumerate(names):
                col = arrn[:, c]
                if jn in L_ARM + R_ARM:
                    lo, hi = lim[jn]
                    assert col.min() > lo + LIMIT_MARGIN and col.max() < hi - LIMIT_MARGIN, (jn, col.min(), col.max())
                elif jn in L_HAND + R_HAND:
                    assert col.min() >= 0.0 and col.max() <= 1.0 and col.max() - col.min() > 0.9, jn
                    h = HAND.index(jn[2:])
                    qq = hands_to_rad(np.tile(col[:, None], (1, 6)))[:, h]
                    lo, hi = lim[jn]
                    assert qq.min() >= HAND_LOWER[h] - 1e-12 and qq.max() <= HAND_UPPER[h] + 1e-12
                    assert qq.min() >= lo - 1e-12 and qq.max() <= hi + 1e-12, jn
        # qvel = d qpos / dt (numerical check on the arms, finite rows)
        dt = 1.0 / FPS
        for i in range(1, n - 1):
            if {i - 1, i, i + 1} & set(nan_rows):
                continue
            num = (a["/obs/qpos"][i + 1, :14] - a["/obs/qpos"][i - 1, :14]) / (2 * dt)
            assert np.abs(num - a["/obs/qvel"][i]).max() < 0.02
        # cmd sanity (§1.3): proper rotations, homogeneous last row, keypoint 0 ~ 0
        for k in ["head_mat", "rel_left_wrist_mat", "rel_right_wrist_mat"]:
            m = a["/action/cmd/" + k]
            assert np.allclose(m[:, 3], [0, 0, 0, 1], atol=0)
            for i in range(n):
                rr = m[i, :3, :3]
                assert np.allclose(rr @ rr.T, np.eye(3), atol=1e-12) and abs(np.linalg.det(rr) - 1) < 1e-12
        e = stored["episodes"][ep.name]
        assert e["keypoint0_max_abs_m"] < 1e-12
        assert e["qpos_nan_frame_indices"] == ep.qpos_nan_rows
        assert e["counts"]["pose_frames"] == n == e["counts"]["video_frames"]
        # an independent recomputation of every stored frame
        for i, fr in enumerate(e["frames"]):
            assert fr["i"] == i
            q = a["/obs/qpos"][i]
            if i in nan_rows:
                assert fr["qpos26"] == [None] * 26 and fr["hand_raw12"] == [None] * 12
            else:
                la, ra = q[0:7], q[7:14]
                lh, rh = q[14:20], q[20:26]
                want = [*la, *hands_to_rad(lh), *ra, *hands_to_rad(rh)]
                assert np.allclose(fr["qpos26"], want, atol=1e-9, rtol=0)
                assert np.allclose(fr["hand_raw12"], [*lh, *rh], atol=1e-9, rtol=0)
                # x = 1 (open) -> lower bound, x = 0 -> upper bound
                assert np.allclose(fr["qpos26"][7:13], (1 - lh) * (HAND_UPPER - HAND_LOWER) + HAND_LOWER, atol=1e-9)
            c = {k: a["/action/cmd/" + k][i] for k in CMD_KEYS}
            want = [*c["head_mat"][0, :3], *c["head_mat"][1, :3],
                    *c["rel_left_wrist_mat"][0, :3], *c["rel_left_wrist_mat"][1, :3], *c["rel_left_wrist_mat"][:3, 3],
                    *c["rel_right_wrist_mat"][0, :3], *c["rel_right_wrist_mat"][1, :3], *c["rel_right_wrist_mat"][:3, 3],
                    *c["rel_left_hand_keypoints"][[4, 9, 14, 19, 24]].reshape(-1),
                    *c["rel_right_hand_keypoints"][[4, 9, 14, 19, 24]].reshape(-1)]
            assert np.allclose(fr["action54"], want, atol=1e-9, rtol=0)
        for i in range(n):
            s = e["timestamps_s"][i]
            assert s == float(ts[i])
            assert e["timestamps_ms_int64_minus_offset"][i] == math.floor(s * 1000) - 10
            assert abs(e["timestamps_ms_float_minus_offset"][i] - (s * 1000 - 10)) < 1e-6
    total = sum(p.stat().st_size for p in out.rglob("*") if p.is_file())
    assert total < 2_100_000, total
    print(f"verified {out} ({total} bytes in all)")
    for p in sorted(out.rglob("*")):
        if p.is_file():
            print(f"  {p.relative_to(out)}  {p.stat().st_size}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT)
    ap.add_argument("--verify-only", action="store_true")
    args = ap.parse_args()
    out = args.out.resolve()
    if not args.verify_only:
        if (out / SESSION).exists():
            shutil.rmtree(out / SESSION)
        (out / SESSION).mkdir(parents=True)
        for ep in EPISODES:
            write_episode(ep, out / SESSION)
        (out / "expected.json").write_text(dumps(build_expected(out)) + "\n")
    verify(out)


if __name__ == "__main__":
    sys.exit(main())
