#!/usr/bin/env python3
"""Statistics benchmark, reference side: the HAT authors' approach (`get_norm_stats`).

Every PH2D processed HDF5 under DIR is read with h5py; `action` and `observation.state`
(N x 128 float32) are collected per embodiment (the file's `embodiment` attribute), all
frames concatenated in memory (the authors' `torch.cat`), then mean, std (N - 1, torch's
default) and std clipped at 1e-2. One JSON line on stdout: episodes, frames, seconds of
the loop, peak RSS. This script never runs the Rust code.

    python3 -m venv /tmp/venv-h5 && /tmp/venv-h5/bin/pip install h5py numpy
    /tmp/venv-h5/bin/python scripts/bench_stats.py DIR
"""

import json
import resource
import sys
import time
from pathlib import Path

import h5py
import numpy as np


def main() -> None:
    root = Path(sys.argv[1])
    files = sorted(root.rglob("processed_episode_*.hdf5"))
    t0 = time.perf_counter()
    acc: dict[str, dict[str, list]] = {}
    frames = 0
    for f in files:
        with h5py.File(f, "r") as h:
            emb = h.attrs.get("embodiment", "unknown")
            emb = emb.decode() if isinstance(emb, bytes) else str(emb)
            d = acc.setdefault(emb, {"action": [], "observation.state": []})
            for k in d:
                d[k].append(h[k][()])
            frames += h["action"].shape[0]
    out = {}
    for emb, d in sorted(acc.items()):
        out[emb] = {}
        for k, parts in d.items():
            x = np.concatenate(parts).astype(np.float64)
            std = x.std(axis=0, ddof=1)
            out[emb][k] = {"mean0": float(x.mean(axis=0)[0]), "std0": float(std[0]), "std_clipped0": float(max(std[0], 1e-2))}
    secs = time.perf_counter() - t0
    print(json.dumps({
        "tool": "h5py+numpy", "episodes": len(files), "frames": frames, "seconds": secs,
        "frames_per_s": frames / secs if secs else None,
        "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, "check": out,
    }))


if __name__ == "__main__":
    main()
