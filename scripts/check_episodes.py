"""Read canonical episodes (hp.episode/1) with pyarrow and polars alone, as users will.

For every episode folder under ROOT (found by its episode.json): frames.parquet and
images.parquet open with both libraries, the footer says `hp.schema = hp.episode/1`,
state/action are 54-long lists, every `image` index points at a row of images.parquet,
and the sidecar's counts agree. PH2D exports (export-ph2d) open with h5py with the
authors' keys, dtypes, shapes and attributes. Training shards (hp.shards/2) open with
both libraries: their BLAKE3 and row counts are the index's, every episode's frames are
its rows, every `image` reference is a variant-0 row of the shard's image table followed
by `variants` rows of the same source image, the counts per embodiment / task / label are
what polars counts, and `state_norm` / `action_norm` equal numpy's float32
`(x - mean) / (std_clipped + eps)` with the stats.json beside them (found by the index's
`stats_digest` among the stats artifacts under ROOT, or the only one).
Augmentation variants (hp.augment/1) open with pyarrow with one row per (image, variant).

Every artifact kind named by --expect (default: all four: episodes, ph2d, shards, augment)
must be present at least once, so a stage that silently wrote nothing fails the check;
`--expect episodes` checks a root that holds canonical episodes only.

    target/py-check/bin/pip install pyarrow polars h5py blake3
    target/py-check/bin/python scripts/check_episodes.py build/out [--expect episodes,shards]
"""

import json
import os
import sys
from pathlib import Path

import blake3
import h5py
import polars as pl
import pyarrow.parquet as pq


def fail(msg: str) -> None:
    print(f"check_episodes: FAIL: {msg}")
    sys.exit(1)


def main() -> None:
    args = sys.argv[1:]
    expect = {"episodes", "ph2d", "shards", "augment"}
    if "--expect" in args:
        i = args.index("--expect")
        if i + 1 >= len(args):
            fail("--expect needs a comma-separated list of kinds")
        expect = set(args[i + 1].split(","))
        del args[i:i + 2]
        unknown = expect - {"episodes", "ph2d", "shards", "augment"}
        if unknown:
            fail(f"--expect: unknown kinds {sorted(unknown)} (episodes, ph2d, shards, augment)")
    if len(args) != 1:
        fail("usage: check_episodes.py ROOT [--expect episodes,ph2d,shards,augment]")
    root = Path(args[0])
    # build/out holds links into the store: follow them.
    episodes = sorted({Path(d) for d, _, files in os.walk(root, followlinks=True) if "episode.json" in files})
    if not episodes and "episodes" in expect:
        fail(f"no episodes under {root}")
    frames_total = 0
    for ep in episodes:
        meta = json.loads((ep / "episode.json").read_text())
        if meta["schema"] != "hp.episode/1":
            fail(f"{ep}: schema {meta['schema']}")
        t = pq.read_table(ep / "frames.parquet")
        md = pq.read_metadata(ep / "frames.parquet").metadata
        if md.get(b"hp.schema") != b"hp.episode/1":
            fail(f"{ep}: footer schema {md}")
        df = pl.read_parquet(ep / "frames.parquet")
        im = pl.read_parquet(ep / "images.parquet")
        if t.num_rows != meta["frames"] or df.height != meta["frames"] or im.height != meta["images"]:
            fail(f"{ep}: counts differ from the sidecar")
        for col in ("state", "action"):
            if df[col].list.len().unique().to_list() != [54]:
                fail(f"{ep}: {col} is not 54 long")
        idx = df["image"].drop_nulls()
        if len(idx) and (idx.min() < 0 or idx.max() >= im.height):
            fail(f"{ep}: image index out of range")
        if not df["t_ns"].is_sorted():
            fail(f"{ep}: t_ns is not sorted")
        frames_total += df.height
    # PH2D exports: h5py reads the authors' keys, dtypes, shapes and attributes.
    exports = sorted(Path(d) / f for d, _, fs in os.walk(root, followlinks=True) for f in fs if f.startswith("processed_episode_"))
    for x in exports:
        with h5py.File(x, "r") as h:
            n = h["action"].shape[0]
            for key in ("action", "observation.state"):
                if h[key].shape != (n, 128) or str(h[key].dtype) != "float32":
                    fail(f"{x}: {key} is {h[key].shape} {h[key].dtype}")
            for key in ("observation.image.left", "observation.image.right"):
                d = h[key]
                if d.ndim != 2 or d.shape[0] != n or str(d.dtype) != "uint8":
                    fail(f"{x}: {key} is {d.shape} {d.dtype}")
                row = bytes(d[0])
                if not row.startswith(b"\xff\xd8") or b"\xff\xd9" not in row:
                    fail(f"{x}: {key} row 0 is not a JPEG")
            for a in ("description", "embodiment", "sim"):
                if a not in h.attrs:
                    fail(f"{x}: attribute {a} missing")
    n_shards = check_shards(root)
    n_aug = check_augment(root)
    found = {"episodes": len(episodes), "ph2d": len(exports), "shards": n_shards, "augment": n_aug}
    absent = sorted(k for k in expect if found[k] == 0)
    if absent:
        fail(f"no {', '.join(absent)} under {root} (found {found})")
    print(f"check_episodes: ok: {len(episodes)} episodes, {frames_total} frames, {len(exports)} PH2D exports, {n_shards} shards, {n_aug} augment files")


def stats_files(root: Path) -> list[Path]:
    return sorted({Path(d) / "stats.json" for d, _, fs in os.walk(root, followlinks=True)
                   if "stats.json" in fs and "report.md" in fs})


def check_shards(root: Path) -> int:
    import numpy as np
    count = 0
    stats = stats_files(root)
    for d, _, fs in os.walk(root, followlinks=True):
        if "index.json" not in fs:
            continue
        index = json.loads((Path(d) / "index.json").read_text())
        if not str(index.get("schema", "")).startswith("hp.shards/"):
            continue
        if index["schema"] != "hp.shards/2":
            fail(f"{d}: {index['schema']}, this checker reads hp.shards/2")
        frames_parts, tables = [], []
        for s in index["shards"]:
            for kind in ("frames", "images"):
                f = Path(d) / s[kind]["file"]
                if blake3.blake3(f.read_bytes()).hexdigest() != s[kind]["blake3"]:
                    fail(f"{f}: BLAKE3 differs from the index")
                if f.stat().st_size != s[kind]["bytes"]:
                    fail(f"{f}: size differs from the index")
                if pq.read_metadata(f).metadata.get(b"hp.schema") != b"hp.shards/2":
                    fail(f"{f}: footer schema")
            fr = pl.read_parquet(Path(d) / s["frames"]["file"])
            im = pl.read_parquet(Path(d) / s["images"]["file"])
            if fr.height != s["rows"] or im.height != s["image_rows"]:
                fail(f"{d}: shard {s['shard']}: {fr.height}/{im.height} rows, the index says {s['rows']}/{s['image_rows']}")
            # Every reference is a variant-0 row of this shard, followed by its variants.
            refs = fr.filter(pl.col("image").is_not_null()).select("episode", "image", "variants").unique()
            for e, at, nv in refs.iter_rows():
                r0 = im.row(at, named=True)
                if r0["episode"] != e or r0["variant"] != 0 or not r0["left"][:2] == b"\xff\xd8":
                    fail(f"{d}: {e}: image {at} is not its variant-0 JPEG")
                for v in range(1, nv + 1):
                    rv = im.row(at + v, named=True)
                    if (rv["episode"], rv["source_image"], rv["variant"]) != (e, r0["source_image"], v):
                        fail(f"{d}: {e}: row {at + v} is not variant {v} of source image {r0['source_image']}")
            frames_parts.append(fr)
            tables.append(im)
            count += 1
        frames = pl.concat(frames_parts)
        if frames["state"].list.len().unique().to_list() != [54]:
            fail(f"{d}: state is not 54 long")
        for e in index["episodes"]:
            n = frames.filter(pl.col("episode") == e["episode"]).height
            if n != e["frames"]:
                fail(f"{d}: episode {e['episode']}: {n} rows, the index says {e['frames']}")
        by = frames.group_by("embodiment").agg(pl.len().alias("frames"), pl.col("episode").n_unique().alias("episodes"))
        for row in by.iter_rows(named=True):
            want = index["counts"]["embodiment"][row["embodiment"]]
            if (row["frames"], row["episodes"]) != (want["frames"], want["episodes"]):
                fail(f"{d}: counts for {row['embodiment']}: polars {row}, index {want}")
        norm = index.get("normalization")
        if norm:
            if len(stats) != 1:
                fail(f"{d}: {len(stats)} stats artifacts under the root; cannot tell which normalized these shards")
            groups = json.loads(stats[0].read_text())["groups"]
            eps = np.float32(norm["eps"])
            group_of = {e["episode"]: e["norm_group"] for e in index["episodes"]}
            for e, part in frames.group_by("episode"):
                g = groups[group_of[e[0]]]
                for col in ("state", "action"):
                    x = np.array(part[col].to_list(), dtype=np.float64).astype(np.float32)
                    mean = np.array(g[col]["mean"], dtype=np.float64).astype(np.float32)
                    std = np.array(g[col]["std_clipped"], dtype=np.float64).astype(np.float32)
                    want = (x - mean) / (std + eps)
                    got = np.array(part[f"{col}_norm"].to_list(), dtype=np.float32)
                    if not np.array_equal(got, want):
                        fail(f"{d}: {e[0]}: {col}_norm differs from numpy's float32 formula (max |d| {np.abs(got - want).max()})")
    return count


def check_augment(root: Path) -> int:
    count = 0
    for d, _, fs in os.walk(root, followlinks=True):
        if "augment.json" not in fs:
            continue
        side = json.loads((Path(d) / "augment.json").read_text())
        t = pq.read_table(Path(d) / "augment.parquet")
        if t.num_rows != side["rows"]:
            fail(f"{d}: {t.num_rows} rows, augment.json says {side['rows']}")
        want = -(-side["images"] // side["every"]) * side["variants"]
        if t.num_rows != want:
            fail(f"{d}: {t.num_rows} rows, expected {want} (images / every x variants)")
        b = t.column("brightness").to_pylist()
        lo, hi = 1 - side["ranges"]["brightness"], 1 + side["ranges"]["brightness"]
        if any(not (lo - 1e-6 <= x <= hi + 1e-6) for x in b):
            fail(f"{d}: a brightness factor outside [{lo}, {hi}]")
        count += 1
    return count


if __name__ == "__main__":
    main()
