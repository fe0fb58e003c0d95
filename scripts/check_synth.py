"""Open everything synth wrote with tools no one here wrote, and check it.

- rosbags reads and decodes all three bag kinds (ROS 2 MCAP, ROS 2 sqlite3, ROS 1);
- the official `mcap` reader (with mcap-ros2-support) reads every MCAP file and decodes it;
- h5py reads the human HDF5 files with the authors' keys, shapes and dtypes;
- ffprobe reports each mp4's video stream (2560x720) and its frame count, equal to the
  video timestamps.

Setup (scripts/test.sh does this in target/py-check):
    python3 -m venv target/py-check
    target/py-check/bin/pip install rosbags==0.11.9 mcap==1.6.0 mcap-ros2-support==0.6.0 h5py numpy
Run:
    target/debug/synth generate --out DIR --human 2 --robot 1
    target/py-check/bin/python scripts/synth_convert_ros.py DIR
    target/py-check/bin/python scripts/check_synth.py DIR
"""

import json
import subprocess
import sys
from pathlib import Path

import h5py
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from rosbags.highlevel import AnyReader


def fail(msg: str) -> None:
    print(f"check_synth: FAIL: {msg}")
    sys.exit(1)


def check_rosbags(path: Path) -> int:
    with AnyReader([path]) as r:
        n = 0
        for conn, _t, raw in r.messages():
            msg = r.deserialize(raw, conn.msgtype)
            if conn.msgtype == "sensor_msgs/msg/JointState" and len(msg.name) != len(msg.position):
                fail(f"{path}: JointState names and positions differ")
            n += 1
        if n == 0 or n != r.message_count:
            fail(f"{path}: rosbags read {n} of {r.message_count} messages")
        return n


def check_mcap(path: Path) -> int:
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        n = 0
        for _schema, channel, _message, decoded in reader.iter_decoded_messages():
            if channel.message_encoding != "cdr":
                fail(f"{path}: channel {channel.topic} is {channel.message_encoding}")
            n += 1
            del decoded
        stats = reader.get_summary().statistics
        if stats is None or stats.message_count != n:
            fail(f"{path}: decoded {n} messages, statistics say {stats and stats.message_count}")
        return n


AUTHORS = {
    "obs/timestamp": (1, "float64"),
    "action/cmd/head_mat": (3, "float64"),
    "action/cmd/rel_left_wrist_mat": (3, "float64"),
    "action/cmd/rel_right_wrist_mat": (3, "float64"),
    "action/cmd/rel_left_hand_keypoints": (3, "float64"),
    "action/cmd/rel_right_hand_keypoints": (3, "float64"),
}


def check_hdf5(path: Path) -> int:
    with h5py.File(path, "r") as f:
        n = f["obs/timestamp"].shape[0]
        for key, (ndim, dtype) in AUTHORS.items():
            d = f[key]
            if d.ndim != ndim or str(d.dtype) != dtype or d.shape[0] != n:
                fail(f"{path}: {key} is {d.shape} {d.dtype}")
        if f["action/cmd/head_mat"].shape[1:] != (4, 4) or f["action/cmd/rel_left_hand_keypoints"].shape[1:] != (25, 3):
            fail(f"{path}: matrix or keypoint shapes are not the authors'")
        return n


def check_mp4(path: Path, ts: Path) -> int:
    out = subprocess.run(
        ["ffprobe", "-v", "error", "-count_frames", "-select_streams", "v:0",
         "-show_entries", "stream=codec_type,width,height,nb_read_frames", "-of", "json", str(path)],
        check=True, capture_output=True, text=True).stdout
    s = json.loads(out)["streams"][0]
    frames = int(s["nb_read_frames"])
    want = len(json.loads(ts.read_text())["video_frame_timestamps"])
    if (s["codec_type"], s["width"], s["height"]) != ("video", 2560, 720) or frames != want:
        fail(f"{path}: {s}, {want} timestamps")
    return frames


def main() -> None:
    out = Path(sys.argv[1])
    counts = {"rosbags": 0, "mcap": 0, "hdf5": 0, "mp4": 0}
    for bag in sorted((out / "robot").iterdir()):
        if (bag / "metadata.yaml").is_file():
            counts["rosbags"] += check_rosbags(bag)
            counts["mcap"] += sum(check_mcap(m) for m in bag.glob("*.mcap"))
    for bag in sorted((out / "robot_sqlite3").glob("*")):
        counts["rosbags"] += check_rosbags(bag)
    for bag in sorted((out / "robot_ros1").glob("*.bag")):
        counts["rosbags"] += check_rosbags(bag)
    for ep in sorted((out / "human").iterdir()):
        if (ep / "episode_0.hdf5").is_file():
            counts["hdf5"] += check_hdf5(ep / "episode_0.hdf5")
            counts["mp4"] += check_mp4(ep / "episode_0_stereo.mp4", ep / "episode_0_vid_timestamps.json")
        if (ep / "episode_0.mcap").is_file():
            counts["mcap"] += check_mcap(ep / "episode_0.mcap")
    if min(counts.values()) == 0:
        fail(f"something was not checked: {counts}")
    print(f"check_synth: ok: {counts}")


if __name__ == "__main__":
    main()
