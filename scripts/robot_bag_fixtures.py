#!/usr/bin/env python3
"""Independent-oracle ROS bag fixtures: a short Unitree H1_2 (+ Inspire hands) teleop log.

Writes, with the third-party ``rosbags`` writer (never this repository's own code), one 2.0 s
humanoid teleop episode in every container the Rust ingest (libs/hp-logs) reads, plus the
ground truth it was built from, into tests/data/robot/:

* ``h1_2_mcap/``     ROS 2 bag, format version 9, MCAP storage (one uncompressed chunk).
                     Topics: /joint_states, /cam/left/compressed, /cam/raw, /teleop/left_wrist,
                     /teleop/right_wrist, /teleop/head.
* ``h1_2_sqlite3/``  ROS 2 bag, format version 9, sqlite3 storage (.db3). Same messages and
                     bytes as the MCAP bag except that it has no /cam/raw.
* ``h1_2_none.bag``, ``h1_2_bz2.bag``, ``h1_2_lz4.bag``
                     ROS 1 bags (format 2.0), chunks uncompressed / bz2 / lz4, chunk threshold
                     64 KiB (so several chunks). Same topics as the sqlite3 bag (no /cam/raw),
                     ROS 1 type names (``sensor_msgs/JointState`` ...), ROS 1 serialisation
                     from the ROS1_NOETIC typestore (headers carry ``seq``).
* ``truth.json``     the values written (see "truth.json" below).
* ``SOURCE.md``      a short index of the above.
* ``corrupt/``       small defective ROS 1 bags + ``cases.json`` (see "Corrupt bags" below).

How to rerun (Python 3.11; PyPI only)::

    python3 -m venv /tmp/venv-rosbags && /tmp/venv-rosbags/bin/pip install rosbags==0.11.9 numpy pillow
    cd <repo root>
    /tmp/venv-rosbags/bin/python scripts/robot_bag_fixtures.py            # everything
    /tmp/venv-rosbags/bin/python scripts/robot_bag_fixtures.py --corrupt  # only corrupt/

(generated with rosbags 0.11.9, numpy 2.4.6, Pillow 13.0.0). The script deletes and rewrites
only the outputs listed above. It is deterministic: a fixed seed, no wall clock, messages
written in a fixed order, so two runs in the same environment give an identical truth.json and
identical message bytes (the container files came out byte-identical too). JPEG bytes depend
on Pillow's libjpeg; truth.json records their sha256 and length, so a rerun with another
Pillow only changes truth.json consistently with the bags.

Robot
-----
Joint names and limits are parsed (xml.etree) from libs/hp-core/robots/h1_2_inspire/h1_2.urdf;
every name used must exist there as a revolute joint with a <limit>, or the script fails.
``qpos26`` = left arm (7), left hand (6), right arm (7), right hand (6), in QPOS26 order below.

Trajectory (t = seconds since t0, T = 2.0 s episode)
----------------------------------------------------
For joint j of qpos26 with URDF limits [lo, hi], c = (lo + hi) / 2, r = hi - lo:
* arm:  q = c + 0.30 r sin(2 pi f_j t + phi_j), f_j = 0.35 + 0.045 j Hz, phi_j = 0.7 j rad.
* hand: q = c - a_j r cos(2 pi t / T - d_j), a_j = 0.30 - 0.015 (j mod 13 - 7), d_j = 0.04 (j - 7) rad
  (open -> closed at t = 1 s -> open; per-finger amplitude/lag so no two joints coincide).
Legs (12) and torso_joint are published at exactly 0.0. All values are computed with Python's
``math`` in float64 and written as-is; truth.json holds the same floats (repr round-trips).

Topics (log time = bag record timestamp; t0 = 1_700_000_000_000_000_000 ns)
--------------------------------------------------------------------------
* /joint_states  sensor_msgs/msg/JointState, 50 Hz, 100 msgs, log time t0 + k * 20 ms,
  header.stamp = log time, frame_id "", name = the 26 qpos26 + 12 leg + torso joints in one
  fixed shuffled order (numpy default_rng(SEED).permutation), position in that order,
  velocity and effort empty.
* /cam/left/compressed  sensor_msgs/msg/CompressedImage, 30 Hz, 60 msgs, log time
  t0 + 3 ms + k * 33_333_333 ns, header.stamp = log time - 5 ms, frame_id "cam_left",
  format "jpeg", data = 64x48 RGB JPEG (Pillow, quality 90): a horizontal/vertical colour
  gradient with a 12x12 square moving left -> right, colour changing per frame.
* /cam/raw  sensor_msgs/msg/Image (MCAP bag only), 10 Hz, 20 msgs, log time
  t0 + 3 ms + k * 100 ms, header.stamp = log time - 5 ms, frame_id "cam_raw", 8x6 rgb8,
  is_bigendian 0, step 24, data[(y*8 + x)*3 + c] = (17 k + 29 x + 41 y + 83 c) mod 256.
* /teleop/left_wrist, /teleop/right_wrist, /teleop/head  geometry_msgs/msg/PoseStamped, 30 Hz,
  60 msgs each, log time t0 + k * 33_333_333 ns, header.stamp = log time, frame_id "pelvis";
  positions (m) = base + small sinusoids; orientation = normalised quaternion (x, y, z, w)
  of a smoothly varying rotation.
In ROS 1 bags each topic's header.seq = its message index k (0-based).
Records are written in log-time order; ties broken by the topic order above.

truth.json
----------
generator, t0_ns, qpos26_names, qpos26_limits, joint_state_names (shuffled order),
joint_states[{t_ns, position}], images[{t_ns, stamp_ns, sha256, len}],
poses{topic: [{t_ns, position_m, orientation_xyzw}]}, raw_images[{t_ns, stamp_ns, sha256}],
constants (frame ids, image sizes/format, ROS 1 seq rule), files{name: {container, topics
{topic: count}, types {topic: type as stored}, chunk_count (ROS 1)}}.
Floats are written by json.dump (Python repr, shortest round-trip).

Corrupt bags (tests/data/robot/corrupt/)
----------------------------------------
Written after the outputs above (or alone with ``--corrupt``); they never change them. Each is
a ROS 1 bag (format 2.0, uncompressed chunks, 64 KiB chunk threshold, ROS1_NOETIC typestore,
callerid /h1_2_teleop) holding a 1.0 s episode that is exactly the start of the main fixture:
the first 50 /joint_states, 30 /cam/left/compressed and 30 of each /teleop/* message, same
log times, stamps, seq, joint names (same shuffled order) and bytes as in truth.json (pose
k = 30 at t0 + 999_999_990 ns is left out: 30 per pose topic). No /cam/raw. Connections are
added in topic order. Each bag differs from ``clean.bag`` only in its defect (k = 0-based
index on the topic, in clean.bag):

* ``clean.bag``               no defect.
* ``no_joint_states.bag``     no /joint_states connection and no joint-state messages.
* ``nan_joints.bag``          joint states k = 10..19: position of left_elbow_joint = NaN.
* ``all_nan_joints.bag``      every joint state: position of left_elbow_joint = NaN.
* ``zero_quaternion_cmd.bag`` /teleop/left_wrist k = 5..9: orientation (0, 0, 0, 0).
* ``stamp_reversal.bag``      joint states k = 20..24: header.stamp of k is clean stamp of
                              44 - k (so 20..24 carry the stamps of 24..20; k = 22 keeps its
                              own, so 4 messages differ); log times as clean.
* ``stamp_jump.bag``          joint states with log time in [t0 + 0.3 s, t0 + 0.7 s) (k = 15..34)
                              dropped; the rest are the clean messages unchanged (seq too, so
                              seq goes 14 -> 35). Other topics untouched.
* ``broken_jpeg.bag``         images k = 3, 4, 5: data = 500 bytes from
                              numpy default_rng(SEED + 8), containing no FF D8 pair at all.
* ``absurd_image_size.bag``   image k = 7: the clean JPEG with the SOF0 height and width fields
                              set to 60000 (same length, otherwise the same bytes).
* ``joint_renamed.bag``       every joint state: name left_elbow_joint -> l_elbow (values as clean).
* ``empty_topics.bag``        the five connections of clean.bag, zero messages.

NaN is Python's float('nan') (0x7ff8000000000000). ``cases.json`` maps each file to
{defect, details (indices, log times / stamps in ns, counts), counts {topic: n}, connections,
types, chunk_count}; it holds no NaN (strict JSON). Each bag is read back with AnyReader:
counts and connections must match cases.json, clean.bag must match truth.json, and every
other bag must equal clean.bag message for message (raw bytes, keyed by topic and log time)
except exactly the affected messages, whose defect is then checked by decoding.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import io
import json
import math
import shutil
import sys
import xml.etree.ElementTree as ET
from importlib.metadata import version as pkg_version
from pathlib import Path

import numpy as np
from PIL import Image
from rosbags.highlevel import AnyReader
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Writer2
from rosbags.typesys import Stores, get_typestore

ROOT = Path(__file__).resolve().parent.parent
URDF = ROOT / 'libs/hp-core/robots/h1_2_inspire/h1_2.urdf'
OUT = ROOT / 'tests/data/robot'

SEED = 20240612
T0_NS = 1_700_000_000_000_000_000
EPISODE_S = 2.0
ROS1_CHUNK_THRESHOLD = 64 * 1024

ARM = ['shoulder_pitch', 'shoulder_roll', 'shoulder_yaw', 'elbow', 'wrist_roll', 'wrist_pitch',
       'wrist_yaw']
HAND = ['index_proximal', 'middle_proximal', 'pinky_proximal', 'ring_proximal',
        'thumb_proximal_yaw', 'thumb_proximal_pitch']
QPOS26 = ([f'left_{n}_joint' for n in ARM] + [f'L_{n}_joint' for n in HAND]
          + [f'right_{n}_joint' for n in ARM] + [f'R_{n}_joint' for n in HAND])
LEGS = [f'{s}_{n}_joint' for s in ('left', 'right')
        for n in ('hip_yaw', 'hip_pitch', 'hip_roll', 'knee', 'ankle_pitch', 'ankle_roll')]
EXTRA = LEGS + ['torso_joint']

# Topics, in tie-break order.
T_JS = '/joint_states'
T_CAM = '/cam/left/compressed'
T_RAW = '/cam/raw'
T_LW = '/teleop/left_wrist'
T_RW = '/teleop/right_wrist'
T_HEAD = '/teleop/head'
TOPIC_ORDER = [T_JS, T_CAM, T_RAW, T_LW, T_RW, T_HEAD]
MSGTYPES = {
    T_JS: 'sensor_msgs/msg/JointState',
    T_CAM: 'sensor_msgs/msg/CompressedImage',
    T_RAW: 'sensor_msgs/msg/Image',
    T_LW: 'geometry_msgs/msg/PoseStamped',
    T_RW: 'geometry_msgs/msg/PoseStamped',
    T_HEAD: 'geometry_msgs/msg/PoseStamped',
}

N_JS, JS_PERIOD = 100, 20_000_000
N_CAM, CAM_PERIOD = 60, 33_333_333
N_RAW, RAW_PERIOD = 20, 100_000_000
N_POSE, POSE_PERIOD = 60, 33_333_333
CAM_OFFSET = 3_000_000
CAM_LATENCY = 5_000_000
JPEG_W, JPEG_H, JPEG_Q = 64, 48, 90
RAW_W, RAW_H = 8, 6


def fail(msg: str) -> None:
    print(f'error: {msg}', file=sys.stderr)
    sys.exit(1)


def urdf_limits() -> dict[str, tuple[float, float]]:
    root = ET.parse(URDF).getroot()
    out: dict[str, tuple[float, float]] = {}
    for j in root.findall('joint'):
        lim = j.find('limit')
        if j.get('type') == 'revolute' and lim is not None:
            out[j.get('name')] = (float(lim.get('lower')), float(lim.get('upper')))
    missing = [n for n in QPOS26 + EXTRA if n not in out]
    if missing:
        fail(f'joints not revolute-with-limits in {URDF}: {missing}')
    return out


def joint_value(j: int, t: float, lo: float, hi: float) -> float:
    c, r = (lo + hi) / 2.0, hi - lo
    if j % 13 < 7:  # arm
        f = 0.35 + 0.045 * j
        phi = 0.7 * j
        return c + 0.30 * r * math.sin(2.0 * math.pi * f * t + phi)
    a = 0.30 - 0.015 * (j % 13 - 7)
    d = 0.04 * (j - 7)
    return c - a * r * math.cos(2.0 * math.pi * t / EPISODE_S - d)


def jpeg_frame(k: int) -> bytes:
    y, x = np.mgrid[0:JPEG_H, 0:JPEG_W]
    img = np.zeros((JPEG_H, JPEG_W, 3), dtype=np.uint8)
    img[..., 0] = (x * 255) // (JPEG_W - 1)
    img[..., 1] = (y * 255) // (JPEG_H - 1)
    img[..., 2] = 96
    side = 12
    x0 = (k * (JPEG_W - side)) // (N_CAM - 1)
    y0 = 10 + (k * 7) % (JPEG_H - side - 10)
    img[y0:y0 + side, x0:x0 + side] = ((40 + 4 * k) % 256, 255 - 3 * k, (200 + 11 * k) % 256)
    buf = io.BytesIO()
    Image.fromarray(img, 'RGB').save(buf, format='JPEG', quality=JPEG_Q)
    return buf.getvalue()


def raw_frame(k: int) -> bytes:
    return bytes((17 * k + 29 * x + 41 * y + 83 * c) % 256
                 for y in range(RAW_H) for x in range(RAW_W) for c in range(3))


def quat_normalised(q: tuple[float, float, float, float]) -> list[float]:
    n = math.sqrt(sum(v * v for v in q))
    return [v / n for v in q]


def pose_value(i: int, t: float) -> tuple[list[float], list[float]]:
    base = [(0.32, 0.22, 0.12), (0.32, -0.22, 0.12), (0.05, 0.0, 0.62)][i]
    amp = [(0.06, 0.04, 0.05), (0.05, 0.045, 0.06), (0.01, 0.015, 0.008)][i]
    w = 2.0 * math.pi * (0.5 + 0.1 * i)
    pos = [base[a] + amp[a] * math.sin(w * t + 0.9 * a + 1.3 * i) for a in range(3)]
    # Rotation: angle about a slowly turning axis.
    ang = 0.4 + 0.3 * math.sin(w * t + 0.5 * i)
    ax = (math.cos(0.7 * t + i), math.sin(0.7 * t + i), 0.6 + 0.2 * i)
    na = math.sqrt(sum(v * v for v in ax))
    s = math.sin(ang / 2.0)
    q = (s * ax[0] / na, s * ax[1] / na, s * ax[2] / na, math.cos(ang / 2.0))
    return pos, quat_normalised(q)


def build() -> dict:
    limits = urdf_limits()
    rng = np.random.default_rng(SEED)
    all_names = QPOS26 + EXTRA
    js_names = [all_names[i] for i in rng.permutation(len(all_names))]

    joint_states = []
    for k in range(N_JS):
        t_ns = T0_NS + k * JS_PERIOD
        t = k * JS_PERIOD / 1e9
        q = {n: joint_value(j, t, *limits[n]) for j, n in enumerate(QPOS26)}
        for n in EXTRA:
            q[n] = 0.0
        for n in QPOS26:
            lo, hi = limits[n]
            margin = 0.15 * (hi - lo)
            if not lo + margin <= q[n] <= hi - margin:
                fail(f'{n} = {q[n]} not well inside [{lo}, {hi}]')
        vals = [q[n] for n in QPOS26]
        if len(set(vals)) != len(vals):
            fail(f'two qpos26 joints share a value at sample {k}')
        joint_states.append({'t_ns': t_ns, 'position': [q[n] for n in js_names]})

    images, jpegs = [], []
    for k in range(N_CAM):
        t_ns = T0_NS + CAM_OFFSET + k * CAM_PERIOD
        data = jpeg_frame(k)
        jpegs.append(data)
        images.append({'t_ns': t_ns, 'stamp_ns': t_ns - CAM_LATENCY,
                       'sha256': hashlib.sha256(data).hexdigest(), 'len': len(data)})
    if len({i['sha256'] for i in images}) != N_CAM:
        fail('JPEG frames are not all distinct')

    raw_images, raws = [], []
    for k in range(N_RAW):
        t_ns = T0_NS + CAM_OFFSET + k * RAW_PERIOD
        data = raw_frame(k)
        raws.append(data)
        raw_images.append({'t_ns': t_ns, 'stamp_ns': t_ns - CAM_LATENCY,
                           'sha256': hashlib.sha256(data).hexdigest()})

    poses = {}
    for i, topic in enumerate([T_LW, T_RW, T_HEAD]):
        seq = []
        for k in range(N_POSE):
            t_ns = T0_NS + k * POSE_PERIOD
            pos, quat = pose_value(i, (t_ns - T0_NS) / 1e9)
            seq.append({'t_ns': t_ns, 'position_m': pos, 'orientation_xyzw': quat})
        poses[topic] = seq

    return {
        'generator': (f'scripts/robot_bag_fixtures.py with rosbags {pkg_version("rosbags")}, '
                      f'numpy {pkg_version("numpy")}, Pillow {pkg_version("pillow")}'),
        't0_ns': T0_NS,
        'qpos26_names': QPOS26,
        'qpos26_limits': [list(limits[n]) for n in QPOS26],
        'joint_state_names': js_names,
        'joint_states': joint_states,
        'images': images,
        'poses': poses,
        'raw_images': raw_images,
        'constants': {
            'joint_states_frame_id': '',
            'images_frame_id': 'cam_left', 'images_format': 'jpeg',
            'images_width': JPEG_W, 'images_height': JPEG_H, 'images_jpeg_quality': JPEG_Q,
            'raw_images_frame_id': 'cam_raw', 'raw_images_encoding': 'rgb8',
            'raw_images_width': RAW_W, 'raw_images_height': RAW_H, 'raw_images_step': 3 * RAW_W,
            'raw_images_is_bigendian': 0,
            'poses_frame_id': 'pelvis',
            'ros1_header_seq': 'index of the message on its topic, from 0',
            'stamp_rule': 'header.stamp = t_ns, except images/raw_images: stamp_ns',
        },
        '_payload': {'jpegs': jpegs, 'raws': raws},
    }


def make_messages(truth: dict, ts, ros1: bool, with_raw: bool) -> list[tuple[int, str, object]]:
    """(log time, topic, message object) in write order."""
    types = ts.types
    Header, Time = types['std_msgs/msg/Header'], types['builtin_interfaces/msg/Time']
    JointState = types['sensor_msgs/msg/JointState']
    CompressedImage = types['sensor_msgs/msg/CompressedImage']
    ImageMsg = types['sensor_msgs/msg/Image']
    PoseStamped, Pose = types['geometry_msgs/msg/PoseStamped'], types['geometry_msgs/msg/Pose']
    Point, Quaternion = types['geometry_msgs/msg/Point'], types['geometry_msgs/msg/Quaternion']

    def header(seq: int, stamp_ns: int, frame_id: str):
        stamp = Time(sec=stamp_ns // 10**9, nanosec=stamp_ns % 10**9)
        if ros1:
            return Header(seq=seq, stamp=stamp, frame_id=frame_id)
        return Header(stamp=stamp, frame_id=frame_id)

    out = []
    empty = np.zeros(0, dtype=np.float64)
    for k, js in enumerate(truth['joint_states']):
        msg = JointState(header=header(k, js['t_ns'], ''), name=list(truth['joint_state_names']),
                         position=np.array(js['position'], dtype=np.float64),
                         velocity=empty, effort=empty)
        out.append((js['t_ns'], T_JS, msg))
    for k, (im, data) in enumerate(zip(truth['images'], truth['_payload']['jpegs'])):
        msg = CompressedImage(header=header(k, im['stamp_ns'], 'cam_left'), format='jpeg',
                              data=np.frombuffer(data, dtype=np.uint8))
        out.append((im['t_ns'], T_CAM, msg))
    if with_raw:
        for k, (im, data) in enumerate(zip(truth['raw_images'], truth['_payload']['raws'])):
            msg = ImageMsg(header=header(k, im['stamp_ns'], 'cam_raw'), height=RAW_H, width=RAW_W,
                           encoding='rgb8', is_bigendian=0, step=3 * RAW_W,
                           data=np.frombuffer(data, dtype=np.uint8))
            out.append((im['t_ns'], T_RAW, msg))
    for topic, seq in truth['poses'].items():
        for k, p in enumerate(seq):
            msg = PoseStamped(header=header(k, p['t_ns'], 'pelvis'),
                              pose=Pose(position=Point(*p['position_m']),
                                        orientation=Quaternion(*p['orientation_xyzw'])))
            out.append((p['t_ns'], topic, msg))
    out.sort(key=lambda m: (m[0], TOPIC_ORDER.index(m[1])))
    return out


def topics_of(msgs) -> list[str]:
    return [t for t in TOPIC_ORDER if any(m[1] == t for m in msgs)]


def write_ros2(path: Path, plugin, truth: dict, with_raw: bool) -> dict:
    ts = get_typestore(Stores.ROS2_HUMBLE)
    msgs = make_messages(truth, ts, ros1=False, with_raw=with_raw)
    with Writer2(path, version=9, storage_plugin=plugin) as w:
        conns = {t: w.add_connection(t, MSGTYPES[t], typestore=ts) for t in topics_of(msgs)}
        for t_ns, topic, msg in msgs:
            w.write(conns[topic], t_ns, ts.serialize_cdr(msg, MSGTYPES[topic]))
    counts = {t: sum(1 for m in msgs if m[1] == t) for t in topics_of(msgs)}
    return {'container': f'rosbag2 v9, {plugin.name.lower()} storage, cdr',
            'topics': counts, 'types': {t: MSGTYPES[t] for t in counts}}


def write_ros1(path: Path, fmt, truth: dict) -> dict:
    ts = get_typestore(Stores.ROS1_NOETIC)
    msgs = make_messages(truth, ts, ros1=True, with_raw=False)
    w = Writer1(path)
    if fmt is not None:
        w.set_compression(fmt)
    w.chunk_threshold = ROS1_CHUNK_THRESHOLD
    with w:
        conns = {t: w.add_connection(t, MSGTYPES[t], typestore=ts, callerid='/h1_2_teleop')
                 for t in topics_of(msgs)}
        for t_ns, topic, msg in msgs:
            w.write(conns[topic], t_ns, ts.serialize_ros1(msg, MSGTYPES[topic]))
    counts = {t: sum(1 for m in msgs if m[1] == t) for t in topics_of(msgs)}
    return {'container': f'rosbag1 v2.0, chunks {fmt.name.lower() if fmt else "none"}',
            'topics': counts, 'types': {t: MSGTYPES[t].replace('/msg/', '/') for t in counts},
            'chunk_count': ros1_chunk_count(path)}


def ros1_chunk_count(path: Path) -> int:
    """chunk_count from the bag header record (independent of the writer's bookkeeping)."""
    with path.open('rb') as f:
        assert f.read(13) == b'#ROSBAG V2.0\n'
        hlen = int.from_bytes(f.read(4), 'little')
        hdr = f.read(hlen)
    fields, i = {}, 0
    while i < hlen:
        n = int.from_bytes(hdr[i:i + 4], 'little')
        k, _, v = hdr[i + 4:i + 4 + n].partition(b'=')
        fields[k] = v
        i += 4 + n
    return int.from_bytes(fields[b'chunk_count'], 'little')


def stamp_ns(h) -> int:
    return h.stamp.sec * 10**9 + h.stamp.nanosec


def verify(path: Path, info: dict, truth: dict, ros1: bool) -> str:
    """Read back with rosbags' AnyReader; check every message against truth."""
    counts: dict[str, int] = {}
    digest = hashlib.sha256()
    pose_by_topic = truth['poses']
    with AnyReader([path]) as r:
        for conn, t_ns, raw in r.messages(connections=r.connections):
            topic = conn.topic
            k = counts.get(topic, 0)
            counts[topic] = k + 1
            digest.update(topic.encode() + t_ns.to_bytes(8, 'little') + bytes(raw))
            m = r.deserialize(raw, conn.msgtype)
            if ros1 and m.header.seq != k:
                fail(f'{path.name} {topic}[{k}]: seq {m.header.seq}')
            if topic == T_JS:
                want = truth['joint_states'][k]
                ok = (t_ns == want['t_ns'] == stamp_ns(m.header)
                      and list(m.name) == truth['joint_state_names']
                      and [float(v) for v in m.position] == want['position']
                      and len(m.velocity) == 0 and len(m.effort) == 0)
                if k == 0:
                    qpos = dict(zip(m.name, (float(v) for v in m.position)))
                    ok = ok and [qpos[n] for n in truth['qpos26_names']] == [
                        want['position'][truth['joint_state_names'].index(n)]
                        for n in truth['qpos26_names']]
            elif topic == T_CAM:
                want = truth['images'][k]
                data = bytes(m.data)
                ok = (t_ns == want['t_ns'] and stamp_ns(m.header) == want['stamp_ns']
                      and m.format == 'jpeg' and m.header.frame_id == 'cam_left'
                      and len(data) == want['len']
                      and hashlib.sha256(data).hexdigest() == want['sha256'])
            elif topic == T_RAW:
                want = truth['raw_images'][k]
                ok = (t_ns == want['t_ns'] and stamp_ns(m.header) == want['stamp_ns']
                      and (m.width, m.height, m.step, m.encoding) == (RAW_W, RAW_H, 24, 'rgb8')
                      and hashlib.sha256(bytes(m.data)).hexdigest() == want['sha256'])
            else:
                want = pose_by_topic[topic][k]
                p, o = m.pose.position, m.pose.orientation
                ok = (t_ns == want['t_ns'] == stamp_ns(m.header)
                      and m.header.frame_id == 'pelvis'
                      and [p.x, p.y, p.z] == want['position_m']
                      and [o.x, o.y, o.z, o.w] == want['orientation_xyzw'])
            if not ok:
                fail(f'{path.name}: {topic}[{k}] does not match truth')
        types = {c.topic: c.msgtype for c in r.connections}
    if counts != info['topics']:
        fail(f'{path.name}: counts {counts} != {info["topics"]}')
    if any(types[t] != MSGTYPES[t] for t in counts):
        fail(f'{path.name}: types {types}')
    return digest.hexdigest()[:16]


def dump_truth(truth: dict) -> str:
    """JSON with one record (joint state, image, pose) per line; floats via repr."""
    def enc(v) -> str:
        return json.dumps(v, separators=(', ', ': '))

    out = ['{']
    items = list(truth.items())
    for i, (key, val) in enumerate(items):
        comma = ',' if i + 1 < len(items) else ''
        if isinstance(val, list) and val and isinstance(val[0], (dict, list)):
            rows = ',\n'.join(f'  {enc(x)}' for x in val)
            out.append(f' {enc(key)}: [\n{rows}\n ]{comma}')
        elif isinstance(val, dict) and val and all(isinstance(x, (dict, list)) for x in val.values()):
            sub = []
            for k2, v2 in val.items():
                if isinstance(v2, list):
                    rows = ',\n'.join(f'   {enc(x)}' for x in v2)
                    sub.append(f'  {enc(k2)}: [\n{rows}\n  ]')
                else:
                    sub.append(f'  {enc(k2)}: {enc(v2)}')
            out.append(f' {enc(key)}: {{\n' + ',\n'.join(sub) + f'\n }}{comma}')
        else:
            out.append(f' {enc(key)}: {enc(val)}{comma}')
    out.append('}')
    return '\n'.join(out) + '\n'


def write_source_md(files: dict) -> None:
    lines = ['# robot bag fixtures', '',
             'Generated by `scripts/robot_bag_fixtures.py` (see its docstring for the exact',
             'trajectory, topics and how to rerun) with the third-party `rosbags` writer.',
             'Synthetic data; joint names and limits from the repository\'s H1_2 URDF.', '',
             '| path | container | topics (count) |', '|---|---|---|']
    for name, info in files.items():
        tops = ', '.join(f'`{t}` ({n})' for t, n in info['topics'].items())
        extra = f', {info["chunk_count"]} chunks' if 'chunk_count' in info else ''
        lines.append(f'| `{name}` | {info["container"]}{extra} | {tops} |')
    lines += ['', '`truth.json` holds every value written (see the script docstring).', '']
    (OUT / 'SOURCE.md').write_text('\n'.join(lines))


# ---------------------------------------------------------------------------------------------
# Corrupt bags
# ---------------------------------------------------------------------------------------------
CORRUPT = OUT / 'corrupt'
C_N_JS, C_N_CAM, C_N_POSE = 50, 30, 30
C_TOPICS = [T_JS, T_CAM, T_LW, T_RW, T_HEAD]
NAN_JOINT = 'left_elbow_joint'
RENAMED_JOINT = 'l_elbow'
NAN_IDX = list(range(10, 20))
ZERO_Q_IDX = list(range(5, 10))
REV_IDX = list(range(20, 25))
JUMP_WINDOW_NS = (300_000_000, 700_000_000)  # relative to t0, [start, end)
BROKEN_IDX = [3, 4, 5]
BROKEN_LEN = 500
ABSURD_IDX = 7
ABSURD_DIM = 60000
CORRUPT_NAMES = ['clean.bag', 'no_joint_states.bag', 'nan_joints.bag', 'all_nan_joints.bag',
                 'zero_quaternion_cmd.bag', 'stamp_reversal.bag', 'stamp_jump.bag',
                 'broken_jpeg.bag', 'absurd_image_size.bag', 'joint_renamed.bag',
                 'empty_topics.bag']


def clip_truth(truth: dict) -> dict:
    """The first 1.0 s of the main fixture (first 50 / 30 / 30 messages), no /cam/raw."""
    return {
        'qpos26_names': truth['qpos26_names'],
        'joint_state_names': truth['joint_state_names'],
        'joint_states': truth['joint_states'][:C_N_JS],
        'images': truth['images'][:C_N_CAM],
        'poses': {t: seq[:C_N_POSE] for t, seq in truth['poses'].items()},
        'raw_images': [],
        '_payload': {'jpegs': truth['_payload']['jpegs'][:C_N_CAM], 'raws': []},
    }


def jpeg_sof0(data: bytes) -> tuple[int, int, int] | None:
    """(offset of the FF C0 marker, height, width) of a baseline JPEG, walking the segments."""
    if data[:2] != b'\xff\xd8':
        return None
    i = 2
    while i + 4 <= len(data) and data[i] == 0xFF:
        marker = data[i + 1]
        seglen = int.from_bytes(data[i + 2:i + 4], 'big')
        if marker == 0xC0:
            return i, int.from_bytes(data[i + 5:i + 7], 'big'), int.from_bytes(data[i + 7:i + 9], 'big')
        if marker == 0xDA:  # start of scan before any SOF0
            return None
        i += 2 + seglen
    return None


def random_not_jpeg(rng, n: int) -> bytes:
    while True:
        data = rng.integers(0, 256, size=n, dtype=np.uint8).tobytes()
        if b'\xff\xd8' not in data:
            return data


def corrupt_cases(clip: dict, ts) -> dict[str, tuple[list, list[str], dict]]:
    """name -> (messages [(t_ns, topic, k, msg)] in write order, connections, details)."""
    types = ts.types
    Quaternion, Time = types['geometry_msgs/msg/Quaternion'], types['builtin_interfaces/msg/Time']
    names = clip['joint_state_names']
    jidx = names.index(NAN_JOINT)

    def fresh() -> list:
        msgs, seen = [], {}
        for t_ns, topic, msg in make_messages(clip, ts, ros1=True, with_raw=False):
            k = seen.get(topic, 0)
            seen[topic] = k + 1
            msgs.append((t_ns, topic, k, msg))
        return msgs

    def tns(topic: str, ks: list[int]) -> list[int]:
        return [t for t, tp, k, _ in fresh_ref if tp == topic and k in ks]

    fresh_ref = fresh()
    js_t = [t for t, tp, _, _ in fresh_ref if tp == T_JS]
    cases: dict[str, tuple[list, list[str], dict]] = {}

    cases['clean.bag'] = (fresh(), C_TOPICS, {
        'description': 'the first 1.0 s of the main fixture: first 50 joint states, 30 images, '
                       '30 poses per /teleop topic of truth.json (same log times, stamps, values, '
                       'bytes); header.seq = index on the topic; no /cam/raw',
        't0_ns': T0_NS,
        'periods_ns': {T_JS: JS_PERIOD, T_CAM: CAM_PERIOD, T_LW: POSE_PERIOD, T_RW: POSE_PERIOD,
                       T_HEAD: POSE_PERIOD},
        'offsets_ns': {T_JS: 0, T_CAM: CAM_OFFSET, T_LW: 0, T_RW: 0, T_HEAD: 0},
        'image_stamp_latency_ns': CAM_LATENCY,
        'first_t_ns': {tp: min(t for t, p, _, _ in fresh_ref if p == tp) for tp in C_TOPICS},
        'last_t_ns': {tp: max(t for t, p, _, _ in fresh_ref if p == tp) for tp in C_TOPICS},
        'truth_json_slices': {'joint_states': [0, C_N_JS], 'images': [0, C_N_CAM],
                              'poses': [0, C_N_POSE]},
        'joint_state_names': names,
    })

    cases['no_joint_states.bag'] = (
        [m for m in fresh() if m[1] != T_JS], [t for t in C_TOPICS if t != T_JS],
        {'missing_topic': T_JS, 'removed_count': C_N_JS})

    def nan_case(ks: list[int]) -> list:
        out = []
        for t, tp, k, m in fresh():
            if tp == T_JS and k in ks:
                pos = np.array(m.position, dtype=np.float64)
                pos[jidx] = float('nan')
                m = dataclasses.replace(m, position=pos)
            out.append((t, tp, k, m))
        return out

    for name, ks in (('nan_joints.bag', NAN_IDX), ('all_nan_joints.bag', list(range(C_N_JS)))):
        cases[name] = (nan_case(ks), C_TOPICS, {
            'topic': T_JS, 'joint': NAN_JOINT, 'name_index': jidx, 'indices': ks,
            't_ns': tns(T_JS, ks), 'nan_count': len(ks), 'finite_count': C_N_JS - len(ks),
            'note': 'only that one position is NaN; every other position of every message is '
                    'the clean finite value'})

    out = []
    for t, tp, k, m in fresh():
        if tp == T_LW and k in ZERO_Q_IDX:
            m = dataclasses.replace(m, pose=dataclasses.replace(
                m.pose, orientation=Quaternion(x=0.0, y=0.0, z=0.0, w=0.0)))
        out.append((t, tp, k, m))
    cases['zero_quaternion_cmd.bag'] = (out, C_TOPICS, {
        'topic': T_LW, 'indices': ZERO_Q_IDX, 't_ns': tns(T_LW, ZERO_Q_IDX),
        'count': len(ZERO_Q_IDX), 'orientation_xyzw': [0.0, 0.0, 0.0, 0.0],
        'note': 'positions, stamps and the other pose topics as clean'})

    out, rev_stamps = [], []
    lo, hi = REV_IDX[0], REV_IDX[-1]
    for t, tp, k, m in fresh():
        if tp == T_JS and k in REV_IDX:
            s = js_t[lo + hi - k]
            rev_stamps.append(s)
            m = dataclasses.replace(m, header=dataclasses.replace(
                m.header, stamp=Time(sec=s // 10**9, nanosec=s % 10**9)))
        out.append((t, tp, k, m))
    stamps = [js_t[lo + hi - k] if k in REV_IDX else js_t[k] for k in range(C_N_JS)]
    dec = [k for k in range(1, C_N_JS) if stamps[k] < stamps[k - 1]]
    cases['stamp_reversal.bag'] = (out, C_TOPICS, {
        'topic': T_JS, 'indices': REV_IDX, 't_ns': tns(T_JS, REV_IDX), 'stamp_ns': rev_stamps,
        'rule': 'header.stamp of message k (20..24) = clean stamp (= log time) of message 44 - k',
        'decreasing_at': dec, 'decrease_count': len(dec),
        'changed_indices': [k for k in REV_IDX if k != lo + hi - k],
        'changed_t_ns': tns(T_JS, [k for k in REV_IDX if k != lo + hi - k]),
        'stamp_minus_log_ns': [s - t for s, t in zip(rev_stamps, tns(T_JS, REV_IDX))],
        'note': 'log times stay strictly increasing; seq as clean; message 22 maps onto itself, '
                'so its bytes equal clean (changed_indices lists the 4 that differ)'})

    w0, w1 = T0_NS + JUMP_WINDOW_NS[0], T0_NS + JUMP_WINDOW_NS[1]
    dropped = [k for k in range(C_N_JS) if w0 <= js_t[k] < w1]
    kept = [k for k in range(C_N_JS) if k not in dropped]
    before = max(k for k in kept if js_t[k] < w0)
    after = min(k for k in kept if js_t[k] >= w1)
    cases['stamp_jump.bag'] = (
        [m for m in fresh() if not (m[1] == T_JS and m[2] in dropped)], C_TOPICS, {
            'topic': T_JS, 'window_t_ns': [w0, w1], 'dropped_indices': dropped,
            'dropped_t_ns': tns(T_JS, dropped), 'dropped_count': len(dropped),
            'kept_count': len(kept), 'kept_indices': kept,
            'gap': {'before_clean_index': before, 'after_clean_index': after,
                    'before_bag_index': kept.index(before), 'after_bag_index': kept.index(after),
                    'before_t_ns': js_t[before], 'after_t_ns': js_t[after],
                    'gap_ns': js_t[after] - js_t[before]},
            'note': 'kept messages are byte-identical to clean (header.seq keeps the clean index, '
                    'so seq jumps from 14 to 35); images and poses continue through the gap'})

    rng = np.random.default_rng(SEED + 8)
    junk = {k: random_not_jpeg(rng, BROKEN_LEN) for k in BROKEN_IDX}
    out = []
    for t, tp, k, m in fresh():
        if tp == T_CAM and k in junk:
            m = dataclasses.replace(m, data=np.frombuffer(junk[k], dtype=np.uint8))
        out.append((t, tp, k, m))
    cases['broken_jpeg.bag'] = (out, C_TOPICS, {
        'topic': T_CAM, 'indices': BROKEN_IDX, 't_ns': tns(T_CAM, BROKEN_IDX),
        'stamp_ns': [t - CAM_LATENCY for t in tns(T_CAM, BROKEN_IDX)],
        'len': BROKEN_LEN, 'sha256': [hashlib.sha256(junk[k]).hexdigest() for k in BROKEN_IDX],
        'first_bytes_hex': [junk[k][:4].hex() for k in BROKEN_IDX],
        'rule': f'numpy default_rng(SEED + 8 = {SEED + 8}).integers(0, 256, 500, uint8) per '
                'image in index order, redrawn if it contains FF D8 anywhere',
        'note': 'format field stays "jpeg"; header as clean'})

    orig = clip['_payload']['jpegs'][ABSURD_IDX]
    sof = jpeg_sof0(orig)
    if sof is None:
        fail('frame 7 JPEG has no SOF0 segment')
    off, h0, w0_ = sof
    patched = bytearray(orig)
    patched[off + 5:off + 7] = ABSURD_DIM.to_bytes(2, 'big')
    patched[off + 7:off + 9] = ABSURD_DIM.to_bytes(2, 'big')
    patched = bytes(patched)
    out = []
    for t, tp, k, m in fresh():
        if tp == T_CAM and k == ABSURD_IDX:
            m = dataclasses.replace(m, data=np.frombuffer(patched, dtype=np.uint8))
        out.append((t, tp, k, m))
    cases['absurd_image_size.bag'] = (out, C_TOPICS, {
        'topic': T_CAM, 'index': ABSURD_IDX, 't_ns': tns(T_CAM, [ABSURD_IDX])[0],
        'claimed_width': ABSURD_DIM, 'claimed_height': ABSURD_DIM,
        'true_width': w0_, 'true_height': h0, 'sof0_marker_offset': off,
        'patched_byte_ranges': [[off + 5, off + 7], [off + 7, off + 9]],
        'len': len(patched), 'sha256': hashlib.sha256(patched).hexdigest(),
        'clean_sha256': hashlib.sha256(orig).hexdigest(),
        'note': 'starts with FF D8, SOF0 (FF C0) height/width fields = 60000 big-endian; '
                'all other bytes as the clean frame 7'})

    out = []
    for t, tp, k, m in fresh():
        if tp == T_JS:
            m = dataclasses.replace(m, name=[RENAMED_JOINT if n == NAN_JOINT else n
                                             for n in m.name])
        out.append((t, tp, k, m))
    cases['joint_renamed.bag'] = (out, C_TOPICS, {
        'topic': T_JS, 'old_name': NAN_JOINT, 'new_name': RENAMED_JOINT, 'name_index': jidx,
        'affected_count': C_N_JS,
        'note': 'every joint state; positions as clean'})

    cases['empty_topics.bag'] = ([], C_TOPICS, {
        'connections': C_TOPICS, 'message_count': 0,
        'note': 'same five connections (types, message definitions, callerid) as clean.bag'})

    assert list(cases) == CORRUPT_NAMES
    return cases


def write_ros1_msgs(path: Path, ts, msgs: list, connections: list[str]) -> None:
    w = Writer1(path)
    w.chunk_threshold = ROS1_CHUNK_THRESHOLD
    with w:
        conns = {t: w.add_connection(t, MSGTYPES[t], typestore=ts, callerid='/h1_2_teleop')
                 for t in connections}
        for t_ns, topic, _, msg in msgs:
            w.write(conns[topic], t_ns, ts.serialize_ros1(msg, MSGTYPES[topic]))


def read_all(path: Path) -> tuple[list, dict]:
    """[(topic, t_ns, raw bytes, decoded)] in file order, {topic: msgtype} of the connections."""
    with AnyReader([path]) as r:
        msgs = [(c.topic, t, bytes(raw), r.deserialize(raw, c.msgtype))
                for c, t, raw in r.messages(connections=r.connections)]
        types = {c.topic: c.msgtype for c in r.connections}
    return msgs, types


def verify_corrupt(cases_json: dict, clip_json: dict) -> None:
    clean_msgs, _ = read_all(CORRUPT / 'clean.bag')
    clean = {(tp, t): raw for tp, t, raw, _ in clean_msgs}
    for name, case in cases_json.items():
        path = CORRUPT / name
        msgs, types = read_all(path)
        d = case['details']
        counts = {t: 0 for t in types}
        for tp, *_ in msgs:
            counts[tp] += 1
        if list(types) != case['connections'] or counts != case['counts']:
            fail(f'{name}: connections {list(types)} counts {counts} != cases.json')
        if types != case['types'] or ros1_chunk_count(path) != case['chunk_count']:
            fail(f'{name}: types / chunk_count differ from cases.json')
        by_topic: dict[str, list] = {}
        for tp, t, raw, m in msgs:
            by_topic.setdefault(tp, []).append((t, raw, m))
        for tp, seq in by_topic.items():
            ts_ = [t for t, _, _ in seq]
            if ts_ != sorted(set(ts_)):
                fail(f'{name}: {tp} log times not strictly increasing')

        # Which (topic, log time) must differ from clean.bag.
        affected: set[tuple[str, int]] = set()
        if name in ('nan_joints.bag', 'all_nan_joints.bag'):
            affected = {(T_JS, t) for t in d['t_ns']}
        elif name == 'stamp_reversal.bag':
            affected = {(T_JS, t) for t in d['changed_t_ns']}
        elif name == 'zero_quaternion_cmd.bag':
            affected = {(T_LW, t) for t in d['t_ns']}
        elif name == 'broken_jpeg.bag':
            affected = {(T_CAM, t) for t in d['t_ns']}
        elif name == 'absurd_image_size.bag':
            affected = {(T_CAM, d['t_ns'])}
        elif name == 'joint_renamed.bag':
            affected = {(T_JS, t) for t, _, _ in by_topic[T_JS]}
        present = set()
        for tp, t, raw, _ in msgs:
            present.add((tp, t))
            if (tp, t) not in clean:
                fail(f'{name}: {tp} @ {t} not in clean.bag')
            if ((tp, t) in affected) == (raw == clean[(tp, t)]):
                fail(f'{name}: {tp} @ {t} differs from clean.bag where it should not (or v.v.)')
        missing = set(clean) - present
        want_missing = set()
        if name == 'no_joint_states.bag':
            want_missing = {k for k in clean if k[0] == T_JS}
        elif name == 'stamp_jump.bag':
            want_missing = {(T_JS, t) for t in d['dropped_t_ns']}
        elif name == 'empty_topics.bag':
            want_missing = set(clean)
        if missing != want_missing:
            fail(f'{name}: missing messages {sorted(missing)[:5]}...')

        # The defect itself, from the decoded messages.
        js = by_topic.get(T_JS, [])
        if name == 'clean.bag':
            verify(path, {'topics': case['counts']}, clip_json, ros1=True)
        elif name in ('nan_joints.bag', 'all_nan_joints.bag'):
            nan_k = [k for k, (_, _, m) in enumerate(js)
                     if math.isnan(float(m.position[list(m.name).index(NAN_JOINT)]))]
            all_nan = sum(int(np.isnan(np.asarray(m.position)).sum()) for _, _, m in js)
            if nan_k != d['indices'] or all_nan != d['nan_count']:
                fail(f'{name}: NaN at {nan_k} (total {all_nan})')
        elif name == 'zero_quaternion_cmd.bag':
            zero = {tp: [k for k, (_, _, m) in enumerate(seq)
                         if [m.pose.orientation.x, m.pose.orientation.y, m.pose.orientation.z,
                             m.pose.orientation.w] == [0.0] * 4]
                    for tp, seq in by_topic.items() if tp.startswith('/teleop/')}
            if zero != {T_LW: d['indices'], T_RW: [], T_HEAD: []}:
                fail(f'{name}: zero quaternions at {zero}')
        elif name == 'stamp_reversal.bag':
            st = [stamp_ns(m.header) for _, _, m in js]
            dec = [k for k in range(1, len(st)) if st[k] < st[k - 1]]
            if dec != d['decreasing_at'] or [st[k] for k in d['indices']] != d['stamp_ns']:
                fail(f'{name}: stamps decrease at {dec}')
        elif name == 'stamp_jump.bag':
            lt = [t for t, _, _ in js]
            gaps = [lt[k] - lt[k - 1] for k in range(1, len(lt))]
            g = d['gap']
            big = [k for k, x in enumerate(gaps, 1) if x != JS_PERIOD]
            if (big != [g['after_bag_index']] or gaps[big[0] - 1] != g['gap_ns']
                    or [m.header.seq for _, _, m in js] != d['kept_indices']):
                fail(f'{name}: gaps {big}')
        elif name == 'broken_jpeg.bag':
            bad = [k for k, (_, _, m) in enumerate(by_topic[T_CAM])
                   if bytes(m.data)[:2] != b'\xff\xd8']
            lens = [len(by_topic[T_CAM][k][2].data) for k in bad]
            if bad != d['indices'] or lens != [BROKEN_LEN] * len(bad):
                fail(f'{name}: non-JPEG images {bad}')
        elif name == 'absurd_image_size.bag':
            dims = [jpeg_sof0(bytes(m.data)) for _, _, m in by_topic[T_CAM]]
            odd = [k for k, s in enumerate(dims) if s is None or s[1:] != (JPEG_H, JPEG_W)]
            if odd != [d['index']] or dims[d['index']][1:] != (ABSURD_DIM, ABSURD_DIM):
                fail(f'{name}: odd SOF0 at {odd}')
        elif name == 'joint_renamed.bag':
            want = [RENAMED_JOINT if n == NAN_JOINT else n for n in clip_json['joint_state_names']]
            if any(list(m.name) != want for _, _, m in js):
                fail(f'{name}: names')
        print(f'corrupt/{name:24s} {path.stat().st_size:7d} B chunks={case["chunk_count"]}  '
              + ' '.join(f'{t}={n}' for t, n in counts.items()) + '  OK')


def write_corrupt(truth: dict) -> None:
    """The corrupt/ bags and cases.json (truth = build() output, with _payload)."""
    ts = get_typestore(Stores.ROS1_NOETIC)
    clip = clip_truth(truth)
    cases = corrupt_cases(clip, ts)
    CORRUPT.mkdir(parents=True, exist_ok=True)
    for name in CORRUPT_NAMES + ['cases.json']:
        (CORRUPT / name).unlink(missing_ok=True)
    defects = {
        'clean.bag': 'none (baseline 1.0 s episode)',
        'no_joint_states.bag': '/joint_states absent (no connection, no messages)',
        'nan_joints.bag': 'joint states 10..19 (10 msgs): left_elbow_joint position = NaN',
        'all_nan_joints.bag': 'every joint state (50 msgs): left_elbow_joint position = NaN',
        'zero_quaternion_cmd.bag': '/teleop/left_wrist 5..9 (5 msgs): orientation (0, 0, 0, 0)',
        'stamp_reversal.bag': 'joint states 20..24: header stamps reversed (20+j carries the '
                              'stamp of 24-j), log times increasing',
        'stamp_jump.bag': 'joint states with log time in [t0+0.3 s, t0+0.7 s) dropped '
                          '(15..34, 20 msgs): 420 ms gap; other topics continue',
        'broken_jpeg.bag': '/cam/left/compressed 3, 4, 5: data = 500 random bytes (no FF D8)',
        'absurd_image_size.bag': '/cam/left/compressed 7: JPEG whose SOF0 claims 60000x60000',
        'joint_renamed.bag': 'every joint state: left_elbow_joint named l_elbow',
        'empty_topics.bag': 'all five connections, zero messages',
    }
    out = {}
    for name, (msgs, conns, details) in cases.items():
        write_ros1_msgs(CORRUPT / name, ts, msgs, conns)
        out[name] = {
            'defect': defects[name],
            'details': details,
            'counts': {t: sum(1 for m in msgs if m[1] == t) for t in conns},
            'connections': conns,
            'types': {t: MSGTYPES[t] for t in conns},
            'chunk_count': ros1_chunk_count(CORRUPT / name),
        }
    text = json.dumps(out, indent=1, allow_nan=False) + '\n'
    (CORRUPT / 'cases.json').write_text(text)
    reread = json.loads(text)
    if reread != out:
        fail('cases.json does not round-trip')
    clip_json = json.loads(json.dumps({k: v for k, v in clip.items() if k != '_payload'}))
    verify_corrupt(reread, clip_json)
    total = sum(f.stat().st_size for f in CORRUPT.iterdir() if f.is_file())
    print(f'corrupt/cases.json {(CORRUPT / "cases.json").stat().st_size} B; '
          f'corrupt/ total {total} B')


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('--corrupt', action='store_true',
                    help='write only tests/data/robot/corrupt/ (the default writes everything)')
    args = ap.parse_args()
    if args.corrupt:
        write_corrupt(build())
        return
    truth = build()
    OUT.mkdir(parents=True, exist_ok=True)
    targets = {
        'h1_2_mcap': ('ros2', StoragePlugin.MCAP, True),
        'h1_2_sqlite3': ('ros2', StoragePlugin.SQLITE3, False),
        'h1_2_none.bag': ('ros1', None, False),
        'h1_2_bz2.bag': ('ros1', Writer1.CompressionFormat.BZ2, False),
        'h1_2_lz4.bag': ('ros1', Writer1.CompressionFormat.LZ4, False),
    }
    for name in targets:
        p = OUT / name
        if p.is_dir():
            shutil.rmtree(p)
        elif p.exists():
            p.unlink()

    files = {}
    for name, (kind, arg, with_raw) in targets.items():
        if kind == 'ros2':
            files[name] = write_ros2(OUT / name, arg, truth, with_raw)
        else:
            files[name] = write_ros1(OUT / name, arg, truth)
    truth['files'] = files
    del truth['_payload']

    (OUT / 'truth.json').write_text(dump_truth(truth))
    write_source_md(files)

    # Round-trip the JSON itself, then every container.
    reread = json.loads((OUT / 'truth.json').read_text())
    if reread != truth:
        fail('truth.json does not round-trip')
    print(truth['generator'])
    total = 0
    for name, info in files.items():
        p = OUT / name
        size = sum(f.stat().st_size for f in p.rglob('*') if f.is_file()) if p.is_dir() \
            else p.stat().st_size
        total += size
        dig = verify(p, info, reread, ros1=name.endswith('.bag'))
        chunks = f' chunks={info["chunk_count"]}' if 'chunk_count' in info else ''
        tops = ' '.join(f'{t}={n}' for t, n in info['topics'].items())
        print(f'{name:14s} {size:8d} B{chunks}  msgs-digest {dig}  {tops}  OK')
    total += (OUT / 'truth.json').stat().st_size + (OUT / 'SOURCE.md').stat().st_size
    print(f'truth.json {(OUT / "truth.json").stat().st_size} B; total {total} B')

    write_corrupt(build())


if __name__ == '__main__':
    main()
