"""Convert synth's ROS 2 (MCAP) robot bags into ROS 1 bags and ROS 2 sqlite3 bags with
rosbags (an independent writer), so ingest is tested on every container from one world.

Setup (once):
    python3 -m venv /tmp/venv-rosbags && /tmp/venv-rosbags/bin/pip install rosbags==0.11.9

Run:
    /tmp/venv-rosbags/bin/python scripts/synth_convert_ros.py OUT
        reads  OUT/robot/<name>/ (metadata.yaml + MCAP, labels.json, truth.json)
        writes OUT/robot_ros1/<name>.bag (lz4 chunks, + <name>.labels.json)
               OUT/robot_sqlite3/<name>/ (metadata.yaml + .db3, labels.json)

The committed sample in tests/data/synth-ros/ was made with:
    target/debug/synth generate --out tests/data/synth-ros --config tests/data/synth-ros/synth.toml
    /tmp/venv-rosbags/bin/python scripts/synth_convert_ros.py tests/data/synth-ros
"""

import shutil
import subprocess
import sys
from pathlib import Path


def main() -> None:
    out = Path(sys.argv[1])
    convert = Path(sys.executable).with_name("rosbags-convert")
    for bag in sorted((out / "robot").iterdir()):
        if not (bag / "metadata.yaml").is_file():
            continue
        ros1 = out / "robot_ros1" / f"{bag.name}.bag"
        sq = out / "robot_sqlite3" / bag.name
        ros1.parent.mkdir(parents=True, exist_ok=True)
        sq.parent.mkdir(parents=True, exist_ok=True)
        if ros1.exists():
            ros1.unlink()
        if sq.exists():
            shutil.rmtree(sq)
        subprocess.run([str(convert), "--src", str(bag), "--dst", str(ros1), "--compress", "lz4"], check=True)
        subprocess.run([str(convert), "--src", str(bag), "--dst", str(sq), "--dst-storage", "sqlite3"], check=True)
        # Labels travel with each copy; the truth stays in OUT/robot/<name>/truth.json.
        shutil.copy(bag / "labels.json", ros1.with_name(f"{bag.name}.labels.json"))
        shutil.copy(bag / "labels.json", sq / "labels.json")
        print(f"{bag.name}: {ros1} ({ros1.stat().st_size} B), {sq}")


if __name__ == "__main__":
    main()
