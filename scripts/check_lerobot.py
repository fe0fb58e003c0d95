"""Check an `export-lerobot` dataset against the canonical episodes it was made from.

    python scripts/check_lerobot.py DATASET EPISODES_ROOT [--require-lerobot | --no-lerobot]

DATASET is the export (build/out/<stage>/lerobot); EPISODES_ROOT holds the canonical
episodes (build/out): each exported episode is found there by the BLAKE3 of its
frames.parquet (hp-export.json records it).

With `lerobot` importable (its own venv, 8.3 GB with PyTorch:
`python3 -m venv target/lerobot-venv && target/lerobot-venv/bin/pip install lerobot==0.4.4`;
`scripts/test.sh` uses it when it exists), the dataset is opened by lerobot itself, offline: `LeRobotDataset(repo_id,
root=DATASET)`, every frame is read (`ds[i]`, videos decoded by lerobot's default
backend), and state, action, timestamps, task strings, our label columns and the decoded
camera frames are compared with the episodes; a `delta_timestamps` dataset reads action
chunks across each episode's end. Without lerobot (CI's small venv), the same layout is
checked with pyarrow and the ffmpeg binary: info.json, every data file (global `index`
order, `timestamp = frame_index / fps`, state and action bit for bit), the episodes and
tasks tables (the pandas index lerobot reads), and every video (frame count, pts k/fps
within lerobot's 1e-4 s, and the decoded frames beside the episode's JPEGs decoded by
ffmpeg). Both modes check stats.json against numpy over the data.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

# Decoded video frame vs the episode's JPEG (both 8-bit RGB): mean |difference| per frame.
MAX_MEAN_ABS = 8.0 / 255.0
QUANTILES = [("q01", 0.01), ("q10", 0.10), ("q50", 0.50), ("q90", 0.90), ("q99", 0.99)]


def fail(msg: str) -> None:
    print(f"check_lerobot: FAIL: {msg}")
    sys.exit(1)


def find_episodes(root: Path) -> dict:
    """frames.parquet BLAKE3 -> episode folder."""
    out = {}
    # build/out/<stage> are links into the store: walk through them.
    metas = sorted(Path(d) / "episode.json" for d, _, files in os.walk(root, followlinks=True)
                   if "episode.json" in files)
    for meta in metas:
        try:
            m = json.loads(meta.read_text())
        except (OSError, ValueError):
            continue
        d = m.get("digests", {}).get("frames.parquet")
        if d:
            out.setdefault(d, meta.parent)
    return out


def task_text(m: dict) -> str:
    labels = m.get("labels", {})
    for v in (m.get("description"), labels.get("description"), m.get("task"), labels.get("task")):
        if v is not None:
            return v
    return ""


def load_episode(folder: Path) -> dict:
    m = json.loads((folder / "episode.json").read_text())
    t = pq.read_table(folder / "frames.parquet")
    state = np.array(t.column("state").to_pylist(), dtype=np.float64)
    action = np.array(t.column("action").to_pylist(), dtype=np.float64)
    image = t.column("image").to_pylist()
    return {"meta": m, "state": state, "action": action, "t_ns": t.column("t_ns").to_pylist(),
            "image": image, "folder": folder}


def episode_jpegs(ep: dict, camera: int) -> list:
    """The JPEG each frame shows on a camera (held images and mono duplicates as exported)."""
    rows = pq.read_table(ep["folder"] / "images.parquet")
    left = rows.column("left").to_pylist()
    right = rows.column("right").to_pylist() if "right" in rows.column_names else [None] * len(left)
    first = next((i for i in ep["image"] if i is not None), None)
    out, last = [], first
    for i in ep["image"]:
        if i is not None:
            last = i
        k = last
        jpeg = left[k] if camera == 0 else (right[k] if right[k] is not None else left[k])
        out.append(jpeg)
    return out


def ffmpeg_rgb(args_in: list, w: int, h: int, stdin: bytes | None = None, swap: bool = False) -> np.ndarray:
    vf = f"scale={w}:{h}:flags=bicubic"
    if swap:
        vf = "colorchannelmixer=rr=0:rb=1:bb=0:br=1," + vf
    cmd = ["ffmpeg", "-v", "error", *args_in, "-vf", vf, "-f", "rawvideo", "-pix_fmt", "rgb24", "-"]
    r = subprocess.run(cmd, input=stdin, capture_output=True, check=False)
    if r.returncode != 0:
        fail(f"ffmpeg {' '.join(cmd)}: {r.stderr.decode(errors='replace')[-400:]}")
    return np.frombuffer(r.stdout, dtype=np.uint8).reshape(-1, h, w, 3)


def reference_frames(ep: dict, camera: int, w: int, h: int) -> np.ndarray:
    """The episode's JPEGs decoded by ffmpeg at the dataset's size, in RGB."""
    jpegs = episode_jpegs(ep, camera)
    swap = ep["meta"].get("image_channel_order") == "bgr"
    return ffmpeg_rgb(["-f", "image2pipe", "-c:v", "mjpeg", "-i", "-"], w, h, b"".join(jpegs), swap)


def quantile(x: np.ndarray, q: float) -> np.ndarray:
    return np.quantile(x, q, axis=0, method="inverted_cdf")


def check_stats(ds: Path, info: dict, data: dict) -> None:
    stats = json.loads((ds / "meta/stats.json").read_text())
    for key, feat in info["features"].items():
        if feat["dtype"] == "string":
            if key in stats:
                fail(f"stats.json has string feature {key}")
            continue
        if key not in stats:
            fail(f"stats.json lacks {key}")
        s = stats[key]
        for name in ["min", "max", "mean", "std", "count"] + [q for q, _ in QUANTILES]:
            if name not in s:
                fail(f"stats.json {key} lacks {name}")
        if feat["dtype"] == "video":
            if np.array(s["mean"]).shape != (3, 1, 1):
                fail(f"stats.json {key} mean is not (3, 1, 1)")
            if not all(0.0 <= v <= 1.0 for v in np.array(s["mean"]).ravel()):
                fail(f"stats.json {key} mean outside [0, 1]")
            continue
        x = data[key]
        x = x.reshape(len(x), -1)
        if s["count"] != [len(x)]:
            fail(f"stats.json {key} count {s['count']} != {len(x)}")
        xf = x.astype(np.float64)
        for name, want in [("min", xf.min(0)), ("max", xf.max(0)), ("mean", xf.mean(0)), ("std", xf.std(0))]:
            got = np.array(s[name], dtype=np.float64)
            if not np.allclose(got, want, rtol=1e-6, atol=1e-9):
                fail(f"stats.json {key} {name}: {got[:4]} != numpy {want[:4]}")
        # Quantiles: within half a histogram bin (1e-4 vectors, 1e-4 s timestamps, 1 ms t_ns).
        tol = 1e6 / 2 + 1 if key == "hp.t_ns" else (0.5 if feat["dtype"] == "int64" else 5e-5 + 1e-7)
        for name, q in QUANTILES:
            got = np.array(s[name], dtype=np.float64)
            want = quantile(xf, q)
            if np.max(np.abs(got - want)) > tol:
                fail(f"stats.json {key} {name}: off numpy's inverted_cdf by {np.max(np.abs(got - want))}")


def read_data(ds: Path) -> pa.Table:
    files = sorted((ds / "data").glob("*/*.parquet"))
    if not files:
        fail("no data files")
    return pa.concat_tables([pq.read_table(f) for f in files])


def check_layout(ds: Path, info: dict, hp: dict, eps: list, data: pa.Table) -> dict:
    fps = info["fps"]
    n = data.num_rows
    if info["codebase_version"] != "v3.0":
        fail(f"codebase_version {info['codebase_version']}")
    if info["total_frames"] != n:
        fail(f"total_frames {info['total_frames']} != {n} rows")
    if info["total_episodes"] != len(eps):
        fail(f"total_episodes {info['total_episodes']} != {len(eps)}")
    cols = {k: np.array(data.column(k).to_pylist()) for k in data.column_names
            if k not in ("observation.state", "action")}
    cols["observation.state"] = np.array(data.column("observation.state").to_pylist(), dtype=np.float32)
    cols["action"] = np.array(data.column("action").to_pylist(), dtype=np.float32)
    for k, f in info["features"].items():
        if f["dtype"] != "video" and k not in cols:
            fail(f"feature {k} is not a data column")
    if not (cols["index"] == np.arange(n)).all():
        fail("index is not the row position")
    episodes = pq.read_table(ds / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    if [e["episode_index"] for e in episodes] != list(range(len(eps))):
        fail("meta/episodes rows are not episodes 0..n-1 in order")
    tasks_t = pq.read_table(ds / "meta/tasks.parquet")
    pandas = json.loads(tasks_t.schema.metadata[b"pandas"])
    if pandas["index_columns"] != ["task"]:
        fail("tasks.parquet: the task text is not the pandas index")
    tasks = tasks_t.column("task").to_pylist()
    if tasks_t.column("task_index").to_pylist() != list(range(len(tasks))):
        fail("tasks.parquet rows are not ordered by task_index")
    cams = [k for k, f in info["features"].items() if f["dtype"] == "video"]
    for e, (row, ep) in enumerate(zip(episodes, eps)):
        a, b = row["dataset_from_index"], row["dataset_to_index"]
        m = ep["meta"]
        if b - a != len(ep["state"]) or row["length"] != b - a:
            fail(f"episode {e}: {b - a} rows for {len(ep['state'])} frames")
        sl = slice(a, b)
        if not (cols["episode_index"][sl] == e).all() or not (cols["frame_index"][sl] == np.arange(b - a)).all():
            fail(f"episode {e}: episode_index / frame_index")
        want_ts = (np.arange(b - a) / fps).astype(np.float32)
        if not (cols["timestamp"][sl].astype(np.float32) == want_ts).all():
            fail(f"episode {e}: timestamp is not frame_index / fps")
        for k in ("observation.state", "action"):
            src = ep["state" if k == "observation.state" else "action"].astype(np.float32)
            if not (cols[k][sl] == src).all():
                fail(f"episode {e}: {k} differs from the episode's float32 values")
        if row["tasks"] != [task_text(m)] or tasks[cols["task_index"][a]] != task_text(m):
            fail(f"episode {e}: task {row['tasks']} != {task_text(m)!r}")
        if set(cols["hp.episode_id"][sl]) != {hp["episodes"][e]["id"]}:
            fail(f"episode {e}: hp.episode_id")
        if set(cols["hp.embodiment"][sl]) != {m["embodiment"]}:
            fail(f"episode {e}: hp.embodiment")
        if list(cols["hp.t_ns"][sl]) != ep["t_ns"]:
            fail(f"episode {e}: hp.t_ns")
        for cam in cams:
            video = ds / info["video_path"].format(video_key=cam, chunk_index=row[f"videos/{cam}/chunk_index"],
                                                   file_index=row[f"videos/{cam}/file_index"])
            if not video.is_file():
                fail(f"episode {e}: {video} is missing")
            pts = subprocess.run(["ffprobe", "-v", "error", "-select_streams", "v:0", "-show_entries",
                                  "packet=pts_time", "-of", "csv=p=0", str(video)],
                                 capture_output=True, text=True, check=True).stdout.split()
            pts = np.sort(np.array([float(p) for p in pts]))
            start = row[f"videos/{cam}/from_timestamp"]
            if len(pts) != b - a:
                fail(f"episode {e} {cam}: {len(pts)} video frames for {b - a} rows")
            if np.max(np.abs(pts - (start + np.arange(b - a) / fps))) >= 1e-4:
                fail(f"episode {e} {cam}: pts are not from_timestamp + k / fps within 1e-4 s")
    return cols


def closer_to_own(e: int, cam: str, own: float, other: float | None) -> None:
    """A stereo frame pair differs little (6 cm between the eyes), so the mean |diff| bound
    alone would pass swapped cameras: each camera must also be nearer its own eye's images."""
    if other is not None and not own < other:
        fail(f"episode {e} {cam}: the video is nearer the other camera's images ({own * 255:.2f} vs {other * 255:.2f}/255)")


def check_frames_with_ffmpeg(ds: Path, info: dict, eps: list) -> float:
    worst = 0.0
    episodes = pq.read_table(ds / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    cams = [(k, f) for k, f in info["features"].items() if f["dtype"] == "video"]
    for e, (row, ep) in enumerate(zip(episodes, eps)):
        refs = [reference_frames(ep, i, f["shape"][1], f["shape"][0]) for i, (_, f) in enumerate(cams)]
        for cam_i, (cam, f) in enumerate(cams):
            h, w, _ = f["shape"]
            video = ds / info["video_path"].format(video_key=cam, chunk_index=row[f"videos/{cam}/chunk_index"],
                                                   file_index=row[f"videos/{cam}/file_index"])
            got = ffmpeg_rgb(["-i", str(video)], w, h).astype(np.float32)
            want = refs[cam_i]
            if got.shape != want.shape:
                fail(f"episode {e} {cam}: decoded {got.shape}, episode {want.shape}")
            d = np.abs(got - want.astype(np.float32)).mean(axis=(1, 2, 3)) / 255.0
            worst = max(worst, float(d.max()))
            if d.max() > MAX_MEAN_ABS:
                fail(f"episode {e} {cam}: frame {int(d.argmax())} differs by {d.max() * 255:.1f}/255 on average")
            other = None
            if len(cams) == 2 and not np.array_equal(refs[0], refs[1]):
                o = refs[1 - cam_i].astype(np.float32)
                other = float(np.abs(got - o).mean()) / 255.0
            closer_to_own(e, cam, float(d.mean()), other)
    return worst


def check_with_lerobot(ds: Path, info: dict, hp: dict, eps: list) -> float:
    os.environ["HF_HUB_OFFLINE"] = "1"
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    d = LeRobotDataset("hp/export", root=ds)
    if len(d) != info["total_frames"] or d.num_episodes != len(eps):
        fail(f"lerobot: {len(d)} frames, {d.num_episodes} episodes")
    fps = info["fps"]
    cams = [(i, k, f) for i, (k, f) in enumerate((k, f) for k, f in info["features"].items() if f["dtype"] == "video")]
    refs = {}
    worst = 0.0
    i = 0
    for e, ep in enumerate(eps):
        for ci, cam, f in cams:
            h, w, _ = f["shape"]
            refs[cam] = reference_frames(ep, ci, w, h)
        stereo = len(cams) == 2 and not np.array_equal(refs[cams[0][1]], refs[cams[1][1]])
        own = {cam: 0.0 for _, cam, _ in cams}
        other = {cam: 0.0 for _, cam, _ in cams}
        for k in range(len(ep["state"])):
            item = d[i]
            if int(item["episode_index"]) != e or int(item["frame_index"]) != k or int(item["index"]) != i:
                fail(f"lerobot item {i}: episode {item['episode_index']} frame {item['frame_index']}")
            for key, src in (("observation.state", ep["state"][k]), ("action", ep["action"][k])):
                if not (item[key].numpy() == src.astype(np.float32)).all():
                    fail(f"lerobot item {i}: {key} differs")
            if float(item["timestamp"]) != float(np.float32(k / fps)):
                fail(f"lerobot item {i}: timestamp {float(item['timestamp'])}")
            if item["task"] != task_text(ep["meta"]):
                fail(f"lerobot item {i}: task {item['task']!r}")
            if item["hp.episode_id"] != hp["episodes"][e]["id"]:
                fail(f"lerobot item {i}: hp.episode_id {item['hp.episode_id']!r}")
            for ci, cam, f in cams:
                img = item[cam].numpy()  # (3, H, W) float in [0, 1]
                want = refs[cam][k].transpose(2, 0, 1).astype(np.float32) / 255.0
                diff = float(np.abs(img - want).mean())
                worst = max(worst, diff)
                if diff > MAX_MEAN_ABS:
                    fail(f"lerobot item {i} {cam}: decoded frame differs by {diff * 255:.1f}/255 on average")
                own[cam] += diff
                if stereo:
                    o = refs[cams[1 - ci][1]][k].transpose(2, 0, 1).astype(np.float32) / 255.0
                    other[cam] += float(np.abs(img - o).mean())
            i += 1
        n = len(ep["state"])
        for _, cam, _ in cams:
            closer_to_own(e, cam, own[cam] / n, other[cam] / n if stereo else None)
    # Action chunks through delta_timestamps (dataset_from/to_index, clamped at the ends).
    chunk = LeRobotDataset("hp/export", root=ds, delta_timestamps={"action": [j / fps for j in range(4)]})
    for e, ep in enumerate(eps):
        n = len(ep["state"])
        last = int(sum(len(x["state"]) for x in eps[: e + 1])) - 1
        item = chunk[last]
        a = item["action"].numpy()
        if a.shape != (4, 54) or not (a == ep["action"][n - 1].astype(np.float32)).all():
            fail(f"lerobot episode {e}: the action chunk at the last frame is not padded with it")
        if not bool(item["action_is_pad"][1:].all()):
            fail(f"lerobot episode {e}: action_is_pad")
    if d.meta.stats is None or "observation.state" not in d.meta.stats:
        fail("lerobot: no stats")
    print(f"check_lerobot: lerobot read {i} frames of {len(eps)} episodes")
    return worst


def main() -> None:
    args = [a for a in sys.argv[1:] if not a.startswith("--")]
    if len(args) != 2:
        fail("usage: check_lerobot.py DATASET EPISODES_ROOT [--require-lerobot]")
    ds, root = Path(args[0]), Path(args[1])
    info = json.loads((ds / "meta/info.json").read_text())
    hp = json.loads((ds / "hp-export.json").read_text())
    by_digest = find_episodes(root)
    eps = []
    for row in hp["episodes"]:
        folder = by_digest.get(row["frames_blake3"])
        if folder is None:
            fail(f"episode {row['id']}: no canonical episode under {root} has its frames")
        eps.append(load_episode(folder))
    if not eps:
        fail("the export holds no episodes")
    data = read_data(ds)
    cols = check_layout(ds, info, hp, eps, data)
    check_stats(ds, info, cols)
    try:
        import lerobot  # noqa: F401
        have = "--no-lerobot" not in sys.argv
    except ImportError:
        have = False
    if "--require-lerobot" in sys.argv and not have:
        fail("lerobot is not importable")
    worst = check_with_lerobot(ds, info, hp, eps) if have else check_frames_with_ffmpeg(ds, info, eps)
    mode = "lerobot" if have else "pyarrow+ffmpeg"
    print(f"check_lerobot: OK ({mode}): {len(eps)} episodes, {data.num_rows} frames, "
          f"{sum(1 for f in info['features'].values() if f['dtype'] == 'video')} cameras; "
          f"worst frame mean |diff| {worst * 255:.2f}/255")


if __name__ == "__main__":
    main()
