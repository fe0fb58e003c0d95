#!/usr/bin/env python3
"""Independent-oracle fixtures for the reader of the authors' RAW human recordings (HAT).

h5py and OpenCV (independent of the Rust code) write six small recording sessions in the layout
the authors' capture script ``human_data/human_data.py`` produces (reference
/work/shared/reference/hat-reference.md §1.1), and ``tests/data/hat-recording/expected.json``
holds what the authors' post-processing (``cet/post_process_zed.py``, reference §2.2-§2.4) makes
of each of them, recomputed from the files on disk (h5py + cv2.VideoCapture + json) by following
the reference literally.

Setup and rerun (CPython 3.11; PyPI only)::

    python3 -m venv /tmp/venv-hatrec && /tmp/venv-hatrec/bin/pip install h5py numpy opencv-python-headless
    cd <repo root>
    /tmp/venv-hatrec/bin/python scripts/hat_recording_fixtures.py               # write tests/data/hat-recording/, then verify
    /tmp/venv-hatrec/bin/python scripts/hat_recording_fixtures.py --out DIR     # write elsewhere (determinism check:
                                                                                 #   diff -r DIR tests/data/hat-recording)
    /tmp/venv-hatrec/bin/python scripts/hat_recording_fixtures.py --verify-only # recompute from the files, compare

Versions used for the committed files: h5py 3.16.0 (bundled HDF5 2.0.0), numpy 2.4.6,
opencv-python-headless (cv2 5.1.0, FFmpeg backend), CPython 3.11.7; expected.json records them.
The mp4 bytes depend on the FFmpeg/OpenCV build (two runs here gave byte-identical mp4, HDF5 and
JSON files); the decoded-image means in expected.json are what THIS OpenCV decodes, so a reader
with another MPEG-4 Part 2 decoder must compare with a tolerance (the means of the synthetic
frames before encoding are given too; they differ from the decoded ones by up to ~4 levels here,
the mp4v round trip through 4:2:0 YUV; expected.json records the largest difference per episode).

Determinism: numpy ``default_rng(SEED + episode number)`` for every random draw; no wall clock
(all ``time.time()`` values are synthetic, from BASE_EPOCH = 1739312448.0 = 2025-02-11 22:20:48
UTC, the folder time); HDF5 datasets written with ``track_times=False`` (h5py's default, stated);
JSON written by ``json.dump`` with the authors' default separators.

Sources and what each choice follows
------------------------------------
* Reference sections: §1.1 (files per episode, keys, shapes, float64, meta keys, mp4v 30 fps
  2560x720 side by side, ``{"video_frame_timestamps": [...]}``, drop by meta description),
  §1.2 (WebXR 25-joint order, tips [4, 9, 14, 19, 24], tracking loss = det 0 matrix held at
  capture time), §1.3 (G = grd_yup2grd_zup, hand2inspire, head translation subtracted from the
  wrist, keypoints in the Inspire hand-base frame, keypoint 0 ~ 0), §2.2 (image path, 3 s drop,
  nearest-timestamp match, 200 ms), §2.3 (128-D slots, rot6d = first two ROWS), §2.4 (frames).
* Where the reference does not state a detail, it was settled by READING (not copying) a public
  fork of the authors' repository that the search index holds, ``Arker01/human_policy``:
  ``cet/post_process_zed.py`` @ 6b5ebb93 (load_mp4_stereo, load_hdf5, load_vid_timestamps,
  match_timestamps, find_all_episodes, process_episode), ``cet/utils.py: cmd_dict2policy`` and
  ``human_data/human_data.py`` @ 9bf77e01 (Dataset.save_to_hdf5, the meta values, the folder
  name). Everything it says agrees with the reference; the points it adds are marked [FORK] below.
  The fork is not the authors' own repository, so these points are one step less certain.

Episodes (tests/data/hat-recording/<des>-2025_02_11-22_20_48/episode_0.*)
-------------------------------------------------------------------------
=============  ======  =====  =====  ===========================================================
name           camera  poses  video  what it tests / authors' outcome
=============  ======  =====  =====  ===========================================================
stereo         2560    210    210    7 s; 120 frames kept after the 90-frame drop; processed
mono           1280    152    150    5 s; video starts 2 pose ticks late (frame j <-> pose j+2);
                                     left = right; 60 output frames; processed
drop           1280    6      6      meta description "drop": skipped
tracking_loss  2560    120    120    4 s; rel_right_wrist_mat = 0 (det 0) at poses 12..17, all
                                     rel_left_hand_keypoints NaN at pose 22; 30 output frames;
                                     processed (zeros / NaN pass through, see rule 9)
video_short    1280    200    100    video covers only the first half of the poses (100 poses
                                     after the last video frame); 10 output frames; processed
timestamp_gap  1280    106    120    poses at ticks 0..7 and 22..119: a 0.5 s gap in
                                     /obs/timestamp after pose 7 while the video goes on;
                                     video frames 13, 14, 15 are > 200 ms from every pose:
                                     error "Dropped 3 frames" (first failing frame 13)
=============  ======  =====  =====  ===========================================================

The 54-D order is that of libs/hp-core/src/layout.rs FIELDS: head_rot6d, left_wrist_rot6d,
left_wrist_pos_m, right_wrist_rot6d, right_wrist_pos_m, left tips (thumb, index, middle, ring,
pinky) x 3, right tips x 3. (The brief that asked for this script listed head, L rot, R rot,
L pos, R pos, ...; the code's order is used and written into expected.json "layout54".)

Processing rules applied to compute expected.json (authors_process below)
-------------------------------------------------------------------------
1. Episode discovery / skip (§1.1 "The processor also skips episodes whose meta description is
   "drop""): exact string comparison ``meta["description"] == "drop"`` [FORK find_all_episodes].
   A skipped episode has no output; the reader must not fail on it.
2. Timestamps [FORK load_hdf5 / load_vid_timestamps]: both pose (``/obs/timestamp``) and video
   timestamps are converted to integer milliseconds by ``int64(seconds * 1000)`` (truncation toward
   zero) before matching; |dt| is therefore an integer number of ms. expected.json gives both the
   float seconds and these integer ms. The fixtures keep every decision at least 2 ms away from
   any boundary, so float-second matching gives the same indices and the same pass/fail (checked).
3. Frame count and 3 s drop (§2.2 step 4, "90 frames"): ``nb_frames = CAP_PROP_FRAME_COUNT``
   as OpenCV reports it, ``num_frames_processed = nb_frames - 3*30``; the first
   num_frames_processed decoded frames and ``timestamps[:num_frames_processed]`` are kept
   [FORK load_mp4_stereo]. The drop is in video FRAMES, not in seconds of timestamps.
4. Image path (§2.2 steps 1-3): stereo: ``left = frame[:, :W//2]``, ``right = frame[:, W//2:]``;
   mono (``sbs=False``): left = right = frame. Crop ``[0:720, 160:1120]`` (crop_w = (1280 - int(720
   * 4/3)) // 2 = 160, crop_h = 0) to 960x720, ``cv2.resize(.., (320, 240),
   interpolation=cv2.INTER_AREA)``, ``cv2.cvtColor(.., cv2.COLOR_BGR2RGB)``. expected.json gives the
   per-channel mean (R, G, B) over the 240x320 result, left and right.
   CHOICE: the fork's process_episode hard-codes ``sbs=True``, which would split a 1280-wide
   Vision Pro frame into two 640-wide halves; §2.2 says the mono case sets left = right, and that
   is followed. The mono recording is recognised by its frame width 1280 (2560 = side by side).
5. Downsample (§2.2 step 5): rate 1 (default), i.e. nothing.
6. Match (§2.2 step 6): for each kept video timestamp t (ref) the nearest pose timestamp
   (candidate) by [FORK match_timestamps]: ``idx = searchsorted(pose_ms, t, 'left')``; take idx-1
   if idx > 0 and (idx == len or |t - pose[idx-1]| < |t - pose[idx]|), else idx (ties go to the
   later pose; the fixtures contain no ties). A frame with |t - matched| > 200 ms counts as
   dropped; if any is dropped the episode FAILS (``ValueError("Dropped {n} frames")``); there is
   no partial output.
7. Action (§2.3, §2.4; [FORK cmd_dict2policy]): from the matched cmd rows: head = rot6d of
   head_mat[:3,:3] (translation x 0); wrists: position = rel_*_wrist_mat[:3,3], rot6d of
   rel_*_wrist_mat[:3,:3]; hands = rel_*_hand_keypoints[:, [0, 4, 9, 14, 19, 24]] (keypoint 0
   into slots 10:13 / 40:43, tips into 13:28 / 43:58). rot6d = ``[R00,R01,R02,R10,R11,R12]``.
   expected.json gives the 54-D vector in the order of ``libs/hp-core/src/layout.rs`` FIELDS
   (written out under "layout54", with each field's 128-D slot); keypoint 0 (slots 10:13, 40:43)
   is only summarised per episode (keypoint0_max_abs_m, ~1e-16: it is 0 up to rounding).
   Values are computed in float64 and rounded to 1e-8 (the authors compute rot6d in float32 via
   torch and store float32, so any faithful reader agrees to ~1e-7).
8. State (§2.2 table: ``state[t] = action[t-1]``, ``state[0] = action[0]``, then [0:9] = 0):
   applied AFTER the drop and the match, on the output sequence [FORK: process_episode indexes the
   cmd dict by the matched indices and only then calls cmd_dict2policy]. In 54-D, head_rot6d is
   0 in every state row.
9. Tracking loss (§1.2): at capture time a det-0 matrix is replaced by the last valid pose
   (``motion_utils.mat_update``), so real files do not contain det-0 matrices; these fixtures
   inject them on purpose. The authors' post-processing has NO check: a zero wrist matrix
   becomes rot6d 0 and position 0, a NaN keypoint goes into the action as NaN (written as null in
   expected.json), and the state of the NEXT output frame inherits it. expected.json lists what a
   faithful reader should detect: per dataset, the pose indices whose 4x4 matrix has det == 0
   (np.linalg.det, exact 0 here) and the pose indices with any non-finite value, and which output
   frames' action / state they reach.

Synthetic content (CHOICES, documented in expected.json "design")
----------------------------------------------------------------
* Motion: a function of t = tick/30 + 1.7 s x episode number (so episodes differ), generated in
  the WebXR y-up world (head near (0, 1.55, -0.2) as §1.2's default head, wrists near
  (+-0.2, 1.1, -0.45), smooth sinusoids; 25 landmarks per hand in WebXR order built from a simple
  hand model with smooth finger curl and 0.5 mm noise) and converted exactly as §1.3 says:
  ``head_mat = Gh M_head Gh^-1``; ``rel_wrist = (Gh M_wrist Gh^-1) H2I`` then
  ``rel_wrist[:3,3] -= head_mat[:3,3]``; ``kp = (H2I^T (Gh M_wrist Gh^-1)^-1 Gh p)[:3]`` (Gh =
  G as a 4x4 homogeneous matrix, H2I = hand2inspire as 4x4). Keypoint 0 is therefore ~1e-17.
* Pose clock: pose i at tick k_i: ``ts = T0 + k_i/30 + U(-1, 1) ms``. Video frame j: ``ts = T0 +
  (j + shift)/30 + offset + U(-3, 3) ms`` (the ZED process and the pose loop are separate
  processes in human_data.py, so a constant phase offset between the clocks is realistic).
* Meta (§1.1; values [FORK save_to_hdf5]): time_start = ts[0], time_end = ts[-1], total_time =
  ts[-1] - ts[0], num_prop_frames = N, embodiment "human_zed" for every episode (the only string
  the capture writes, and process_episode asserts it; CHOICE also for the mono episode).
* Folder names ``<des>-2025_02_11-22_20_48`` ([FORK]: ``args.des + "-" + time_str``; ``--des``
  names the folder, ``--description`` is the language string in the meta, they differ).
  Video file name ``episode_0_stereo.mp4`` for the mono episode too (the loader opens only
  ``<ep>_stereo.mp4``). No ``.svo`` file is written (needs the ZED SDK; the processing never
  reads it).
* Video content: flat colours, every edge on the 16-px macroblock grid. Per 1280x720 view: a
  background tint (different left / right / mono, and per episode), magenta (BGR 240,16,240)
  160-px margins that the crop must remove, a light (left) / dark (right) band on rows 0:48 inside
  the crop (orientation), and a full-height (rows 48:720) 192-px bar, BGR (32, 208, 224), with its
  left edge at x0 = 48 + 16*(j % 8) in the left/mono view and x0 - 48 in the right view (a 48 px
  disparity). The bar straddles the left crop boundary, so the visible part and every mean change
  from frame to frame (about 2.9 levels of R per frame); a colour change per frame would have cost
  ~1 KB per P-frame, a moving edge costs ~0.1 KB.
* Size: the mp4v encoder in OpenCV writes an intra frame every 12 frames, and an intra frame of
  2560x720 costs ~20 KB even when flat, so a stereo second costs ~85 KB whatever the content;
  hence the short mono episodes and the 4 s tracking_loss episode.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import platform
import shutil
import sys
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import h5py
import numpy as np

SEED = 20250211
BASE_EPOCH = 1739312448.0  # 2025-02-11 22:20:48 UTC (the folder time)
T0 = BASE_EPOCH + 5.0      # first pose of every episode, 5 s after the session started (CHOICE)
FOLDER_TIME = "2025_02_11-22_20_48"
FPS = 30                   # §1.1 FREQ = 30, camera_fps = 30
DISCARD_FRAMES = 3 * FPS   # §2.2 step 4
MATCH_LIMIT_MS = 200       # §2.2 step 6
ORIG_W, ORIG_H = 1280, 720  # §2.2 step 1 (one ZED view / the Vision Pro frame)
OUT_W, OUT_H = 320, 240     # §2.2 step 3
SBS_W = 2 * ORIG_W          # §1.1 2560x720
TIPS = [4, 9, 14, 19, 24]   # §1.2
RETARGETTING_INDICES = [0] + TIPS  # §2.3
MOTION_PHASE_S = 1.7        # the motion of episode e starts at t = 1.7 e s (CHOICE)
ROUND = 8                   # decimals of the float values in expected.json (see rule 7)

REPO = Path(__file__).resolve().parent.parent
DEFAULT_OUT = REPO / "tests" / "data" / "hat-recording"

# §1.3
G = np.array([[0.0, 0.0, -1.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
HAND2INSPIRE = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])

# §2.3 slots of the 128-D vector (hdt/constants.py)
OUTPUT_HEAD_EEF = slice(0, 9)
OUTPUT_LEFT_KEYPOINTS = slice(10, 28)
OUTPUT_RIGHT_EEF = slice(30, 39)
OUTPUT_RIGHT_KEYPOINTS = slice(40, 58)
OUTPUT_LEFT_EEF = slice(80, 89)

# libs/hp-core/src/layout.rs FIELDS (read-only): (name, offset, len, hat128_offset).
# NOTE: this order (left wrist rot6d then left wrist pos, then right) differs from the order in
# the brief (head, L rot, R rot, L pos, R pos, ...); the code's order is used.
LAYOUT54 = [
    ("head_rot6d", 0, 6, 3),
    ("left_wrist_rot6d", 6, 6, 83),
    ("left_wrist_pos_m", 12, 3, 80),
    ("right_wrist_rot6d", 15, 6, 33),
    ("right_wrist_pos_m", 21, 3, 30),
    ("left_thumb_tip_pos_m", 24, 3, 13),
    ("left_index_tip_pos_m", 27, 3, 16),
    ("left_middle_tip_pos_m", 30, 3, 19),
    ("left_ring_tip_pos_m", 33, 3, 22),
    ("left_pinky_tip_pos_m", 36, 3, 25),
    ("right_thumb_tip_pos_m", 39, 3, 43),
    ("right_index_tip_pos_m", 42, 3, 46),
    ("right_middle_tip_pos_m", 45, 3, 49),
    ("right_ring_tip_pos_m", 48, 3, 52),
    ("right_pinky_tip_pos_m", 51, 3, 55),
]

CMD_KEYS = ["head_mat", "rel_left_wrist_mat", "rel_right_wrist_mat",
            "rel_left_hand_keypoints", "rel_right_hand_keypoints"]


# ----------------------------------------------------------------------------- episode designs

@dataclass
class Episode:
    name: str
    number: int            # rng stream
    des: str               # folder slug (--des)
    description: str       # language annotation (--description)
    camera: str            # "stereo" | "mono"
    pose_ticks: list       # clock tick of every pose frame
    n_video: int
    video_shift: int = 0   # video frame j is taken at tick j + shift
    video_offset_ms: float = 0.0
    right_wrist_zero: list = field(default_factory=list)   # pose indices
    left_kp_nan: list = field(default_factory=list)        # pose indices

    @property
    def folder(self) -> str:
        return f"{self.des}-{FOLDER_TIME}"


EPISODES = [
    Episode("stereo", 0, "1900_hatrec_stereo", "grasp the red cube with the right hand",
            "stereo", list(range(210)), 210, 0, 4.0),
    Episode("mono", 1, "1901_hatrec_mono", "pour water into the cup", "mono",
            list(range(152)), 150, 2, -5.0),
    Episode("drop", 2, "1902_hatrec_drop", "drop", "mono", list(range(6)), 6, 0, 4.0),
    Episode("tracking_loss", 3, "1903_hatrec_tracking_loss", "hand the cube over", "stereo",
            list(range(120)), 120, 0, 6.0, right_wrist_zero=list(range(12, 18)), left_kp_nan=[22]),
    Episode("video_short", 4, "1904_hatrec_video_short", "wave with both hands", "mono",
            list(range(200)), 100, 0, 3.0),
    Episode("timestamp_gap", 5, "1905_hatrec_timestamp_gap", "push the box to the left", "mono",
            list(range(0, 8)) + list(range(22, 120)), 120, 0, 10.0),
]


# ----------------------------------------------------------------------------- math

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


GH = homog(G)
GH_INV = np.linalg.inv(GH)
H2I = homog(HAND2INSPIRE)


def rot6d(r: np.ndarray) -> np.ndarray:
    """pytorch3d matrix_to_rotation_6d = the first two ROWS (§2.3)."""
    return np.concatenate([r[0, :3], r[1, :3]])


# ----------------------------------------------------------------------------- synthetic motion

def hand_local(t: float, side: str, rng: np.random.Generator) -> np.ndarray:
    """25 WebXR joints (§1.2 order) in the WebXR wrist frame: fingers along -z, palm toward -y,
    thumb toward +x on the right hand (mirrored in x on the left). Smooth finger curl."""
    sx = 1.0 if side == "right" else -1.0
    ph = 0.0 if side == "right" else 1.3
    pts = np.zeros((25, 3))
    # thumb 1-4: metacarpal, proximal, distal, tip
    tc = 0.3 + 0.25 * math.sin(1.1 * t + ph)
    base = np.array([0.02, -0.012, -0.018])
    seg = [0.04, 0.032, 0.028]
    d0 = np.array([0.55, -0.25, -0.8])
    d0 /= np.linalg.norm(d0)
    p = base.copy()
    pts[1] = p
    for s, L in enumerate(seg):
        d = rx(-tc * (0.5 + 0.3 * s)) @ d0
        p = p + L * d
        pts[2 + s] = p
    # index..pinky: metacarpal, proximal, intermediate, distal, tip
    lat = [0.024, 0.004, -0.014, -0.031]
    scale = [1.0, 1.07, 1.0, 0.82]
    for f in range(4):
        c = 0.35 + 0.3 * math.sin(1.4 * t + 0.5 * f + ph)
        j0 = 5 + 5 * f
        pts[j0] = [0.6 * lat[f], 0.0, -0.02]
        knuckle = np.array([lat[f], 0.0, -0.09 * scale[f]])
        pts[j0 + 1] = knuckle
        p = knuckle.copy()
        ang = 0.0
        for s, L in enumerate([0.045, 0.027, 0.021]):
            ang += c * (1.0, 1.2, 0.8)[s]
            d = np.array([0.0, -math.sin(ang), -math.cos(ang)])
            p = p + L * scale[f] * d
            pts[j0 + 2 + s] = p
    pts[1:] += rng.normal(0.0, 0.0005, (24, 3))
    pts[:, 0] *= sx
    return pts


def xr_poses(t: float):
    """Head and wrist poses in the WebXR y-up world (4x4)."""
    head = homog(ry(0.35 + 0.2 * math.sin(0.6 * t)) @ rx(-0.3 + 0.06 * math.sin(0.9 * t + 1.0))
                 @ rz(0.03 * math.sin(1.1 * t)),
                 [0.03 * math.sin(0.7 * t), 1.55 + 0.01 * math.sin(1.3 * t + 0.4),
                  -0.20 + 0.02 * math.sin(0.5 * t)])
    left = homog(ry(0.4 + 0.3 * math.sin(0.7 * t)) @ rx(-0.6 + 0.2 * math.sin(0.9 * t))
                 @ rz(0.5 + 0.25 * math.sin(1.1 * t + 0.3)),
                 [-0.20 + 0.08 * math.sin(0.8 * t), 1.10 + 0.06 * math.sin(1.2 * t + 0.5),
                  -0.45 - 0.10 * math.sin(0.6 * t)])
    right = homog(ry(-0.5 + 0.3 * math.sin(0.8 * t + 0.2)) @ rx(-0.5 + 0.25 * math.sin(0.6 * t + 0.7))
                  @ rz(-0.4 + 0.2 * math.sin(1.3 * t)),
                  [0.22 + 0.07 * math.sin(0.9 * t + 1.0), 1.05 + 0.07 * math.sin(1.0 * t),
                   -0.40 - 0.12 * math.sin(0.7 * t + 0.8)])
    return head, left, right


def vuer_process(head_xr, wrist_xr, landmarks_xr):
    """§1.3 for one hand: returns head_mat, rel_wrist_mat, rel_keypoints."""
    head_mat = GH @ head_xr @ GH_INV
    w = GH @ wrist_xr @ GH_INV
    rel = w @ H2I
    rel[:3, 3] = rel[:3, 3] - head_mat[:3, 3]
    ph = np.concatenate([landmarks_xr, np.ones((25, 1))], axis=1).T       # 4x25, y-up world
    kp = (H2I.T @ np.linalg.inv(w) @ (GH @ ph))[:3].T
    return head_mat, rel, kp


def make_cmd(ep: Episode, rng: np.random.Generator) -> dict:
    n = len(ep.pose_ticks)
    out = {k: [] for k in CMD_KEYS}
    for k in ep.pose_ticks:
        t = k / FPS + MOTION_PHASE_S * ep.number   # different motion per episode
        head, lw, rw = xr_poses(t)
        lw_pts = (lw @ np.concatenate([hand_local(t, "left", rng), np.ones((25, 1))], 1).T)[:3].T
        rw_pts = (rw @ np.concatenate([hand_local(t, "right", rng), np.ones((25, 1))], 1).T)[:3].T
        head_mat, rel_l, kp_l = vuer_process(head, lw, lw_pts)
        _, rel_r, kp_r = vuer_process(head, rw, rw_pts)
        out["head_mat"].append(head_mat)
        out["rel_left_wrist_mat"].append(rel_l)
        out["rel_right_wrist_mat"].append(rel_r)
        out["rel_left_hand_keypoints"].append(kp_l)
        out["rel_right_hand_keypoints"].append(kp_r)
    cmd = {k: np.array(v, dtype=np.float64) for k, v in out.items()}
    for i in ep.right_wrist_zero:
        cmd["rel_right_wrist_mat"][i] = 0.0
    for i in ep.left_kp_nan:
        cmd["rel_left_hand_keypoints"][i] = np.nan
    assert cmd["head_mat"].shape == (n, 4, 4) and cmd["rel_left_hand_keypoints"].shape == (n, 25, 3)
    return cmd


def make_timestamps(ep: Episode, rng: np.random.Generator):
    pose = [T0 + k / FPS + float(rng.uniform(-0.001, 0.001)) for k in ep.pose_ticks]
    vid = [T0 + (j + ep.video_shift) / FPS + ep.video_offset_ms / 1000.0
           + float(rng.uniform(-0.003, 0.003)) for j in range(ep.n_video)]
    assert all(b > a for a, b in zip(pose, pose[1:])) and all(b > a for a, b in zip(vid, vid[1:]))
    return pose, vid


# ----------------------------------------------------------------------------- synthetic video

MAGENTA = (240, 16, 240)
BAR = (32, 208, 224)  # BGR


def bar_x0(ep: Episode, j: int, view: str) -> int:
    """Left edge of the bar in one 1280-wide view: a sawtooth of period 8 frames across the left
    crop boundary (x = 160), so the visible width, and with it every mean, changes each frame."""
    return 48 + 16 * (j % 8) + (-48 if view == "right" else 0)


def half_view(ep: Episode, j: int, view: str) -> np.ndarray:
    """One 1280x720 BGR view (see the module docstring)."""
    e = ep.number
    if view == "left":
        bg, band = (152, 96 + 8 * e, 40), (224, 224, 224)
    elif view == "right":
        bg, band = (40, 80 + 8 * e, 144), (32, 32, 32)
    else:  # mono
        bg, band = (96, 136, 64 + 8 * e), (200, 200, 120)
    img = np.empty((ORIG_H, ORIG_W, 3), np.uint8)
    img[:] = bg
    img[0:48, 160:1120] = band
    x0 = bar_x0(ep, j, view)
    img[48:720, max(x0, 0):x0 + 192] = BAR
    img[:, :160] = MAGENTA
    img[:, 1120:] = MAGENTA
    return img


def source_frame(ep: Episode, j: int) -> np.ndarray:
    if ep.camera == "stereo":
        return np.hstack([half_view(ep, j, "left"), half_view(ep, j, "right")])
    return half_view(ep, j, "mono")


def write_video(ep: Episode, path: Path) -> None:
    w, h = (SBS_W, ORIG_H) if ep.camera == "stereo" else (ORIG_W, ORIG_H)
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 30, (w, h))
    if not vw.isOpened():
        raise SystemExit("cv2.VideoWriter(mp4v) could not open " + str(path))
    for j in range(ep.n_video):
        vw.write(source_frame(ep, j))
    vw.release()


# ----------------------------------------------------------------------------- writing

def write_episode(ep: Episode, out: Path) -> None:
    rng = np.random.default_rng(SEED + ep.number)
    cmd = make_cmd(ep, rng)
    pose_ts, vid_ts = make_timestamps(ep, rng)
    d = out / ep.folder
    d.mkdir(parents=True, exist_ok=True)
    base = d / "episode_0"
    write_video(ep, Path(str(base) + "_stereo.mp4"))
    # Dataset.save_to_hdf5: file.create_dataset(key, data=value) for '/obs/timestamp' then cmd keys
    with h5py.File(str(base) + ".hdf5", "w") as f:
        f.create_dataset("/obs/timestamp", data=np.array(pose_ts, dtype=np.float64),
                         track_times=False)
        for k in CMD_KEYS:
            f.create_dataset("/action/cmd/" + k, data=cmd[k], track_times=False)
    with open(str(base) + "_meta.json", "w") as f:
        json.dump({"description": ep.description, "embodiment": "human_zed",
                   "num_prop_frames": len(pose_ts), "time_start": pose_ts[0],
                   "time_end": pose_ts[-1], "total_time": pose_ts[-1] - pose_ts[0]}, f)
    with open(str(base) + "_vid_timestamps.json", "w") as f:
        json.dump({"video_frame_timestamps": vid_ts}, f)


# ----------------------------------------------------------------------------- the oracle

def crop_resize_rgb(view: np.ndarray) -> np.ndarray:
    """§2.2 steps 2-3 on one 1280x720 BGR view."""
    target = OUT_W / OUT_H
    new_w = int(ORIG_H * target)                 # 960
    crop_w = (ORIG_W - new_w) // 2               # 160
    cropped = view[0:ORIG_H, crop_w:ORIG_W - crop_w]
    assert cropped.shape[:2] == (720, 960)
    resized = cv2.resize(cropped, (OUT_W, OUT_H), interpolation=cv2.INTER_AREA)
    return cv2.cvtColor(resized, cv2.COLOR_BGR2RGB)


def split_views(frame: np.ndarray):
    """§2.2 step 1. Side by side when 2560 wide, mono (left = right) when 1280 wide (CHOICE)."""
    if frame.shape[1] == SBS_W:
        return frame[:, :frame.shape[1] // 2], frame[:, frame.shape[1] // 2:], True
    if frame.shape[1] == ORIG_W:
        return frame, frame, False
    raise ValueError(f"unexpected frame width {frame.shape[1]}")


def rgb_mean(img: np.ndarray) -> list:
    return [round(float(img[:, :, c].mean(dtype=np.float64)), 6) for c in range(3)]


def match_timestamps(candidate: np.ndarray, ref: np.ndarray, threshold):
    """§2.2 step 6, as the fork's match_timestamps; returns (matched idx, |dt|, dropped?) per ref."""
    res = []
    for t in ref:
        idx = int(np.searchsorted(candidate, t, side="left"))
        if idx > 0 and (idx == len(candidate) or abs(t - candidate[idx - 1]) < abs(t - candidate[idx])):
            m = idx - 1
        else:
            m = idx
        dt = abs(t - candidate[m])
        res.append((m, dt, bool(dt > threshold)))
    return res


def second_best_margin(candidate: np.ndarray, t) -> float:
    d = np.sort(np.abs(candidate - t))
    return float(d[1] - d[0]) if len(d) > 1 else float("inf")


def cmd_to_128(cmd: dict) -> np.ndarray:
    """cmd_dict2policy (§2.3), float64."""
    n = cmd["head_mat"].shape[0]
    a = np.zeros((n, 128))
    for i in range(n):
        lw, rw, hd = cmd["rel_left_wrist_mat"][i], cmd["rel_right_wrist_mat"][i], cmd["head_mat"][i]
        a[i, OUTPUT_LEFT_EEF] = np.concatenate([lw[0:3, 3], rot6d(lw[:3, :3])])
        a[i, OUTPUT_RIGHT_EEF] = np.concatenate([rw[0:3, 3], rot6d(rw[:3, :3])])
        a[i, OUTPUT_HEAD_EEF] = np.concatenate([0 * hd[0:3, 3], rot6d(hd[:3, :3])])
        a[i, OUTPUT_LEFT_KEYPOINTS] = cmd["rel_left_hand_keypoints"][i][RETARGETTING_INDICES].reshape(-1)
        a[i, OUTPUT_RIGHT_KEYPOINTS] = cmd["rel_right_hand_keypoints"][i][RETARGETTING_INDICES].reshape(-1)
    return a


def to54(v128: np.ndarray) -> np.ndarray:
    out = np.zeros(54)
    for _, off, ln, h in LAYOUT54:
        out[off:off + ln] = v128[h:h + ln]
    return out


def jnum(x, nd=ROUND):
    """A JSON number (rounded, -0 -> 0) or null for a non-finite value."""
    x = float(x)
    if not math.isfinite(x):
        return None
    return round(x, nd) + 0.0 if nd is not None else x


def authors_process(d: Path) -> dict:
    """Everything about one recording folder, recomputed from its files."""
    base = d / "episode_0"
    meta = json.loads(Path(str(base) + "_meta.json").read_text())
    vts_s = json.loads(Path(str(base) + "_vid_timestamps.json").read_text())["video_frame_timestamps"]
    with h5py.File(str(base) + ".hdf5", "r") as f:
        pose_s = np.array(f["/obs/timestamp"][:])
        cmd = {k: np.array(f["/action/cmd/" + k][:]) for k in CMD_KEYS}
        dtypes = {k: str(f[k].dtype) for k in ["/obs/timestamp"] + ["/action/cmd/" + k for k in CMD_KEYS]}
    vts_s = np.array(vts_s, dtype=np.float64)
    pose_ms = np.array(pose_s * 1000, dtype=np.int64)           # load_hdf5
    vts_ms = (vts_s * 1000.0).astype(np.int64)                  # load_vid_timestamps

    cap = cv2.VideoCapture(str(base) + "_stereo.mp4")
    assert cap.isOpened()
    nb_frames = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
    width = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH))
    height = int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
    fps = float(cap.get(cv2.CAP_PROP_FPS))
    skipped = meta["description"] == "drop"
    n_keep = nb_frames - DISCARD_FRAMES
    means = []
    decoded = 0
    sbs = None
    while True:
        ret, frame = cap.read()
        if not ret:
            break
        if not skipped and decoded < n_keep:
            left, right, sbs = split_views(frame)
            means.append((rgb_mean(crop_resize_rgb(left)), rgb_mean(crop_resize_rgb(right))))
        decoded += 1
    cap.release()

    # tracking-loss detection on the stored poses (§1.2)
    det_zero = {k: [int(i) for i in range(len(pose_s)) if np.linalg.det(cmd[k][i]) == 0.0]
                for k in ["head_mat", "rel_left_wrist_mat", "rel_right_wrist_mat"]}
    nonfinite = {k: [int(i) for i in range(len(pose_s)) if not np.all(np.isfinite(cmd[k][i]))]
                 for k in CMD_KEYS}
    gaps = [{"after_pose": int(i), "gap_s": jnum(pose_s[i + 1] - pose_s[i], 6)}
            for i in range(len(pose_s) - 1) if pose_s[i + 1] - pose_s[i] > 0.1]

    ep = {
        "folder": d.name,
        "files": {p.name: {"bytes": p.stat().st_size, "sha256": hashlib.sha256(p.read_bytes()).hexdigest()}
                  for p in sorted(d.iterdir())},
        "meta": meta,
        "hdf5_dtypes": dtypes,
        "num_pose_frames": int(len(pose_s)),
        "num_video_timestamps": int(len(vts_s)),
        "video": {"width": width, "height": height, "fps": fps,
                  "opencv_frame_count": nb_frames, "opencv_frames_decoded": decoded,
                  "side_by_side": width == SBS_W},
        "pose_timestamp_gaps_over_100ms": gaps,
        "first_pose_ts": float(pose_s[0]), "last_pose_ts": float(pose_s[-1]),
        "first_video_ts": float(vts_s[0]), "last_video_ts": float(vts_s[-1]),
        "poses_after_last_video_frame": int(np.sum(pose_s > vts_s[-1])),
        "tracking_loss": {
            "det_zero_pose_indices": det_zero,
            "nonfinite_pose_indices": nonfinite,
        },
    }
    if skipped:
        ep["authors_outcome"] = {"result": "skipped",
                                 "reason": 'meta description == "drop" (find_all_episodes)'}
        ep["kept_video_frames"] = 0
        ep["matches"] = []
        ep["failing_video_frames"] = []
        ep["outputs"] = None
        return ep

    assert n_keep > 0 and len(means) == n_keep
    ref_ms = vts_ms[:n_keep]
    m_ms = match_timestamps(pose_ms, ref_ms, MATCH_LIMIT_MS)
    m_s = match_timestamps(pose_s, vts_s[:n_keep], MATCH_LIMIT_MS / 1000.0)
    matches, failing = [], []
    for j, ((pi, dt, bad), (pi_s, dt_s, bad_s)) in enumerate(zip(m_ms, m_s)):
        # robustness of the fixture: float seconds and integer ms agree, with margins
        assert pi == pi_s and bad == bad_s, (d.name, j)
        assert second_best_margin(pose_s, vts_s[j]) > 0.002, (d.name, j)
        assert abs(dt_s - 0.2) > 0.002, (d.name, j)
        row = {"video_frame": j, "video_ts": float(vts_s[j]), "video_ts_ms": int(ref_ms[j]),
               "pose_index": int(pi), "pose_ts": float(pose_s[pi]), "pose_ts_ms": int(pose_ms[pi]),
               "abs_dt_ms": int(dt), "abs_dt_s": jnum(dt_s, 6), "over_limit": bad}
        matches.append(row)
        if bad:
            failing.append({"video_frame": j, "abs_dt_ms": int(dt), "pose_index": int(pi)})
    ep["kept_video_frames"] = n_keep
    ep["matches"] = matches
    ep["failing_video_frames"] = failing
    if failing:
        ep["authors_outcome"] = {"result": "error",
                                 "reason": f"Dropped {len(failing)} frames (ValueError in process_episode)",
                                 "first_failing_video_frame": failing[0]["video_frame"]}
        ep["outputs"] = None
        return ep

    idx = [r["pose_index"] for r in matches]
    cmd_sel = {k: v[idx] for k, v in cmd.items()}                 # index_dict
    action = cmd_to_128(cmd_sel)
    state = np.zeros_like(action)
    state[1:] = action[:-1]
    state[0] = action[0]
    state[:, OUTPUT_HEAD_EEF] = 0
    outputs = []
    bad_action, bad_state = [], []
    for j in range(n_keep):
        a54, s54 = to54(action[j]), to54(state[j])
        if not np.all(np.isfinite(a54)) or idx[j] in det_zero["rel_right_wrist_mat"] \
                or idx[j] in det_zero["rel_left_wrist_mat"] or idx[j] in det_zero["head_mat"]:
            bad_action.append(j)
        if not np.all(np.isfinite(s54)) or (j > 0 and (j - 1) in bad_action) or (j == 0 and 0 in bad_action):
            bad_state.append(j)
        outputs.append({
            "video_frame": j,
            "pose_index": idx[j],
            "action54": [jnum(x) for x in a54],
            "state54": [jnum(x) for x in s54],
            "rgb_mean_left": means[j][0],
            "rgb_mean_right": means[j][1],
        })
    ep["authors_outcome"] = {"result": "processed", "num_output_frames": n_keep}
    kp0 = np.concatenate([action[:, 10:13], action[:, 40:43]], axis=1)
    kp0 = kp0[np.all(np.isfinite(kp0), axis=1)]
    ep["keypoint0_max_abs_m"] = float(np.abs(kp0).max())
    ep["tracking_loss"]["output_frames_with_affected_action"] = bad_action
    ep["tracking_loss"]["output_frames_with_affected_state"] = bad_state
    ep["outputs"] = outputs
    return ep


# ----------------------------------------------------------------------------- expected.json

def design_block(ep: Episode) -> dict:
    return {
        "camera": ep.camera, "description": ep.description, "des": ep.des,
        "pose_ticks": f"{len(ep.pose_ticks)} poses at ticks "
                      + ", ".join(f"{a}..{b}" for a, b in _runs(ep.pose_ticks)),
        "video_frames": ep.n_video, "video_tick_shift": ep.video_shift,
        "video_offset_ms": ep.video_offset_ms,
        "pose_jitter_ms": [-1, 1], "video_jitter_ms": [-3, 3],
        "motion_time_of_first_tick_s": MOTION_PHASE_S * ep.number,
        "bar_left_edge_px": "48 + 16*(j % 8) in the left/mono view, minus 48 in the right view; "
                            "bar 192 px wide, rows 48:720; 1280-wide view coordinates",
        "right_wrist_zero_pose_indices": ep.right_wrist_zero,
        "left_keypoints_nan_pose_indices": ep.left_kp_nan,
    }


def _runs(ticks):
    runs, start = [], ticks[0]
    for a, b in zip(ticks, ticks[1:]):
        if b != a + 1:
            runs.append((start, a))
            start = b
    runs.append((start, ticks[-1]))
    return runs


def build_expected(out: Path) -> dict:
    eps = {}
    for ep in EPISODES:
        r = authors_process(out / ep.folder)
        r["design"] = design_block(ep)
        # source (pre-encoding) means, codec independent
        if r["outputs"]:
            worst = 0.0
            for o in r["outputs"]:
                src = source_frame(ep, o["video_frame"])
                left, right, _ = split_views(src)
                o["source_rgb_mean_left"] = rgb_mean(crop_resize_rgb(left))
                o["source_rgb_mean_right"] = rgb_mean(crop_resize_rgb(right))
                for side in ("left", "right"):
                    d = np.abs(np.array(o["rgb_mean_" + side]) - np.array(o["source_rgb_mean_" + side]))
                    worst = max(worst, round(float(d.max()), 6))
            r["max_abs_decoded_minus_source_rgb_mean"] = worst
        eps[ep.name] = r
    return {
        "generator": "scripts/hat_recording_fixtures.py",
        "reference": "/work/shared/reference/hat-reference.md sections 1.1-1.3, 2.2-2.4; details marked "
                     "[FORK] in the generator docstring from Arker01/human_policy cet/post_process_zed.py "
                     "@6b5ebb93, cet/utils.py, human_data/human_data.py @9bf77e01",
        "versions": {"python": platform.python_version(), "numpy": np.__version__,
                     "h5py": h5py.__version__, "hdf5": h5py.version.hdf5_version,
                     "opencv": cv2.__version__},
        "conventions": {
            "skip": 'meta["description"] == "drop"',
            "timestamps_ms": "int64(seconds * 1000), truncation, for pose and video timestamps",
            "discard_last_video_frames": DISCARD_FRAMES,
            "num_frames_processed": "CAP_PROP_FRAME_COUNT - 90; first frames kept",
            "split": "stereo: [:, :1280] left, [:, 1280:] right; mono (1280 wide): left = right",
            "crop": "[0:720, 160:1120] of each 1280x720 view -> 960x720",
            "resize": "cv2.resize to (320, 240) INTER_AREA, then COLOR_BGR2RGB",
            "rgb_mean": "per-channel mean (R, G, B) of the 240x320 uint8 RGB image, rounded to 1e-6; "
                        "rgb_mean_* from OpenCV's decode of the mp4, source_rgb_mean_* from the synthetic "
                        "frames before encoding",
            "match": "nearest pose per kept video frame (searchsorted, ties to the later pose), "
                     "|dt| > 200 ms (integer ms) counts as dropped; any dropped -> episode error",
            "action": "cmd_dict2policy on the matched cmd rows; rot6d = first two rows of R; "
                      "head translation x0; fingertips WebXR [4, 9, 14, 19, 24]",
            "state": "on the output sequence: state[t] = action[t-1], state[0] = action[0], then the "
                     "128-D head slots [0:9] = 0 (54-D head_rot6d = 0)",
            "float_rounding": f"action54/state54 rounded to {ROUND} decimals; keypoint 0 (128-D slots "
                              "10:13 and 40:43) only as keypoint0_max_abs_m per episode; "
                              "null = non-finite (NaN) in the authors' output",
            "tracking_loss": "not repaired by the authors' post-processing; det_zero_pose_indices "
                             "(np.linalg.det(4x4) == 0) and nonfinite_pose_indices are what a reader "
                             "should detect; the capture would have held the last valid pose (§1.2)",
        },
        "layout54": [{"name": n, "offset": o, "len": ln, "hat128_offset": h} for n, o, ln, h in LAYOUT54],
        "episodes": eps,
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
        items = [pad1 + dumps(x, indent + 1) for x in obj]
        return "[\n" + ",\n".join(items) + "\n" + pad + "]"
    return json.dumps(obj, allow_nan=False)


# ----------------------------------------------------------------------------- verification

def verify(out: Path) -> None:
    worst = 0.0
    exp_path = out / "expected.json"
    stored = json.loads(exp_path.read_text())
    again = build_expected(out)
    assert dumps(again) + "\n" == exp_path.read_text(), "expected.json differs from a recomputation"
    for ep in EPISODES:
        rng = np.random.default_rng(SEED + ep.number)
        cmd = make_cmd(ep, rng)
        pose_ts, vid_ts = make_timestamps(ep, rng)
        base = out / ep.folder / "episode_0"
        with h5py.File(str(base) + ".hdf5", "r") as f:
            assert sorted(f.keys()) == ["action", "obs"]
            assert sorted(f["action"].keys()) == ["cmd"] and sorted(f["obs"].keys()) == ["timestamp"]
            assert sorted(f["action/cmd"].keys()) == sorted(CMD_KEYS)
            assert np.array_equal(f["/obs/timestamp"][:], np.array(pose_ts))
            for k in CMD_KEYS:
                assert f["/action/cmd/" + k].dtype == np.float64
                assert np.array_equal(f["/action/cmd/" + k][:], cmd[k], equal_nan=True), k
        assert json.loads(Path(str(base) + "_vid_timestamps.json").read_text()) == \
            {"video_frame_timestamps": vid_ts}
        r = stored["episodes"][ep.name]
        assert r["num_pose_frames"] == len(ep.pose_ticks) and r["num_video_timestamps"] == ep.n_video
        assert r["video"]["opencv_frame_count"] == ep.n_video == r["video"]["opencv_frames_decoded"]
        tl = r["tracking_loss"]
        assert tl["det_zero_pose_indices"]["rel_right_wrist_mat"] == ep.right_wrist_zero
        assert tl["nonfinite_pose_indices"]["rel_left_hand_keypoints"] == ep.left_kp_nan
        # keypoint 0 ~ 0 and proper rotations where tracked (§1.3)
        fin = [i for i in range(len(ep.pose_ticks)) if i not in ep.left_kp_nan]
        assert np.abs(cmd["rel_left_hand_keypoints"][fin, 0]).max() < 1e-12
        assert np.abs(cmd["rel_right_hand_keypoints"][:, 0]).max() < 1e-12
        for k in ["head_mat", "rel_left_wrist_mat", "rel_right_wrist_mat"]:
            for i in range(len(ep.pose_ticks)):
                if k == "rel_right_wrist_mat" and i in ep.right_wrist_zero:
                    continue
                rr = cmd[k][i, :3, :3]
                assert np.allclose(rr @ rr.T, np.eye(3), atol=1e-12) and abs(np.linalg.det(rr) - 1) < 1e-12
                assert np.array_equal(cmd[k][i, 3], [0, 0, 0, 1])
        # designed matching: video frame j <-> pose at tick j + shift
        if r["outputs"] is not None:
            for o in r["outputs"]:
                assert ep.pose_ticks[o["pose_index"]] == o["video_frame"] + ep.video_shift
                for side in ("left", "right"):
                    dm = np.abs(np.array(o["rgb_mean_" + side]) - np.array(o["source_rgb_mean_" + side]))
                    assert dm.max() < 5.0, (ep.name, o["video_frame"], side, dm)
                    worst = max(worst, float(dm.max()))
                # an independent 54-D recomputation straight from the generated cmd
                i = o["pose_index"]
                a = [*rot6d(cmd["head_mat"][i]), *rot6d(cmd["rel_left_wrist_mat"][i]),
                     *cmd["rel_left_wrist_mat"][i][:3, 3], *rot6d(cmd["rel_right_wrist_mat"][i]),
                     *cmd["rel_right_wrist_mat"][i][:3, 3],
                     *cmd["rel_left_hand_keypoints"][i][TIPS].reshape(-1),
                     *cmd["rel_right_hand_keypoints"][i][TIPS].reshape(-1)]
                assert [jnum(x) for x in a] == o["action54"]
            outs = r["outputs"]
            for t, o in enumerate(outs):
                prev = outs[max(t - 1, 0)]["action54"]
                assert o["state54"] == [0.0] * 6 + prev[6:]
    e = stored["episodes"]
    assert e["drop"]["authors_outcome"]["result"] == "skipped"
    assert e["timestamp_gap"]["authors_outcome"]["result"] == "error"
    assert [f["video_frame"] for f in e["timestamp_gap"]["failing_video_frames"]] == [13, 14, 15]
    for n in ("stereo", "mono", "tracking_loss", "video_short"):
        assert e[n]["authors_outcome"]["result"] == "processed"
    assert e["video_short"]["poses_after_last_video_frame"] == 100
    total = sum(p.stat().st_size for p in out.rglob("*") if p.is_file())
    print(f"verified {out} ({total} bytes in all); max |decoded - source| RGB mean = {worst:.4f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT)
    ap.add_argument("--verify-only", action="store_true")
    args = ap.parse_args()
    out = args.out.resolve()
    if not args.verify_only:
        out.mkdir(parents=True, exist_ok=True)
        for ep in EPISODES:
            if (out / ep.folder).exists():
                shutil.rmtree(out / ep.folder)
        for ep in EPISODES:
            write_episode(ep, out)
        (out / "expected.json").write_text(dumps(build_expected(out)) + "\n")
    verify(out)


if __name__ == "__main__":
    sys.exit(main())
