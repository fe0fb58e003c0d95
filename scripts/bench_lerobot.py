"""The reference approach for the `export-lerobot` benchmark: lerobot's own writer
(`LeRobotDataset.create` / `add_frame` / `save_episode` / `finalize`, what a lab's Python
conversion script does) on the same canonical episodes: every JPEG decoded (PIL), every
frame added, videos encoded by lerobot (PyAV) with the same codec. Prints one JSON line:
frames, seconds (the loop, imports excluded), the dataset's size.

    target/lerobot-venv/bin/python scripts/bench_lerobot.py OUT EPISODE_DIR... [--vcodec h264]
"""

import io
import json
import shutil
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
from PIL import Image


def main() -> None:
    args = sys.argv[1:]
    vcodec = "h264"
    if "--vcodec" in args:
        i = args.index("--vcodec")
        vcodec = args[i + 1]
        del args[i:i + 2]
    out, dirs = Path(args[0]), [Path(a) for a in args[1:]]
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    first = json.loads((dirs[0] / "episode.json").read_text())
    w, h = first["image_size"]
    cams = ["left", "right"]
    features = {
        "observation.state": {"dtype": "float32", "shape": (54,), "names": None},
        "action": {"dtype": "float32", "shape": (54,), "names": None},
    }
    for c in cams:
        features[f"observation.images.{c}"] = {"dtype": "video", "shape": (h, w, 3),
                                               "names": ["height", "width", "channels"]}
    if out.exists():
        shutil.rmtree(out)
    t0 = time.perf_counter()
    ds = LeRobotDataset.create(repo_id="bench/ref", fps=30, features=features, root=out,
                               robot_type="bench", use_videos=True, vcodec=vcodec)
    frames = 0
    for d in dirs:
        m = json.loads((d / "episode.json").read_text())
        t = pq.read_table(d / "frames.parquet")
        state = np.array(t.column("state").to_pylist(), dtype=np.float32)
        action = np.array(t.column("action").to_pylist(), dtype=np.float32)
        image = t.column("image").to_pylist()
        imgs = pq.read_table(d / "images.parquet")
        left, right = imgs.column("left").to_pylist(), imgs.column("right").to_pylist()
        task = m.get("description") or m.get("task") or ""
        for k in range(len(state)):
            row = image[k] if image[k] is not None else 0
            frame = {"observation.state": state[k], "action": action[k], "task": task}
            for c, col in (("left", left), ("right", right)):
                jpeg = col[row] if col[row] is not None else left[row]
                img = Image.open(io.BytesIO(jpeg)).convert("RGB")
                if img.size != (w, h):
                    img = img.resize((w, h), Image.BICUBIC)
                frame[f"observation.images.{c}"] = np.asarray(img)
            ds.add_frame(frame)
            frames += 1
        ds.save_episode()
    ds.finalize()
    seconds = time.perf_counter() - t0
    size = sum(f.stat().st_size for f in out.rglob("*") if f.is_file())
    print(json.dumps({"frames": frames, "episodes": len(dirs), "seconds": seconds, "bytes": size}))


if __name__ == "__main__":
    main()
