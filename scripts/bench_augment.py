#!/usr/bin/env python3
"""Augmentation benchmark, Python reference side: OpenCV + torchvision, the HAT authors' way.

For every row of one or more ``images.parquet`` files (columns ``t_ns`` int64, ``left`` binary
JPEG, ``right`` binary JPEG, nullable): ``cv2.imdecode`` both JPEGs, BGR -> RGB, float32 / 255,
stack to a (2, 3, H, W) torch tensor (two cameras, ONE parameter draw), apply
``torchvision.transforms.v2.ColorJitter(brightness=0.4, contrast=0.4, saturation=0.4)`` K times
(K variants), each result back to uint8 (``round(x * 255)``) and ``cv2.imencode('.jpg')`` at
quality Q. One JSON line on stdout. The Rust stage is timed against this on the same files; this
script never runs the Rust code.

Setup (CPython 3.11; PyPI only)::

    python3 -m venv /tmp/venv-torch
    /tmp/venv-torch/bin/pip install torch==2.15.0 torchvision==0.29.2 numpy==2.4.6 \
        opencv-python-headless==5.1.0.95 pyarrow==26.0.1

Usage::

    P=/tmp/venv-torch/bin/python
    $P scripts/bench_augment.py --images A/images.parquet [B/images.parquet ...] \
        [--variants 2] [--quality 90] [--threads 1] [--seed 0]
    # a small deterministic test file: 20 rows of 320x240 noise + gradient JPEGs (quality 90),
    # row groups of 8 rows, optionally every N-th row mono (right = null)
    $P scripts/bench_augment.py --write-sample /tmp/aug-bench/images.parquet [--rows 20] \
        [--width 320] [--height 240] [--row-group-rows 8] [--null-right-every 0]

Versions used when this was written: torch 2.15.0 (+cu132 PyPI wheel; CPU only),
torchvision 0.29.2, numpy 2.4.6, opencv-python-headless 5.1.0.95, pyarrow 26.0.1, CPython 3.11.7.

Details
-------
* ``torch.set_num_threads(T)``, ``torch.set_num_interop_threads(T)``, ``cv2.setNumThreads(T)``.
* The parquet files are streamed row group by row group (``ParquetFile.iter_batches`` limited
  to one row group at a time, ``--batch-rows`` rows per batch), so memory stays flat.
* A row whose ``right`` is null is processed as a (1, 3, H, W) stack; a row whose two images
  differ in size draws one parameter set (``T.make_params``) and applies it to each
  (``T.transform``); a JPEG that does not decode counts in ``decode_errors`` and the row is
  skipped. ``images_out`` counts the JPEGs actually encoded (= frames * 2 * K for all-stereo input).
* ``seconds`` is the wall time of the whole loop (parquet read + decode + jitter + encode);
  ``stage_seconds`` splits it. ``images_per_s = images_out / seconds``,
  ``images_per_s_per_core = images_per_s / threads``. ``peak_rss_mib`` =
  ``getrusage(RUSAGE_SELF).ru_maxrss / 1024`` (Linux: KiB -> MiB), for the whole process
  including the torch import.
* ``torch.manual_seed(seed)`` once at the start, so the draws (and output bytes) are reproducible.
"""

from __future__ import annotations

import argparse
import json
import platform
import resource
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import torch
import torchvision
from torchvision.transforms import v2


def versions() -> dict:
    return {"torch": torch.__version__, "torchvision": torchvision.__version__,
            "opencv": cv2.__version__, "numpy": np.__version__, "pyarrow": pa.__version__,
            "python": platform.python_version()}


def decode_rgb(buf) -> np.ndarray | None:
    if buf is None:
        return None
    bgr = cv2.imdecode(np.frombuffer(buf, np.uint8), cv2.IMREAD_COLOR)
    if bgr is None:
        raise ValueError("undecodable JPEG")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def to_float(stack_hwc: np.ndarray) -> torch.Tensor:
    """(N, H, W, 3) uint8 -> (N, 3, H, W) float32 in [0, 1]."""
    return torch.from_numpy(stack_hwc).permute(0, 3, 1, 2).to(torch.float32).div_(255.0)


def to_u8_hwc(x: torch.Tensor) -> np.ndarray:
    """(N, 3, H, W) float in [0, 1] -> (N, H, W, 3) uint8, rounded."""
    return x.mul(255.0).round_().clamp_(0, 255).to(torch.uint8).permute(0, 2, 3, 1).contiguous().numpy()


def bench(args) -> dict:
    torch.set_num_threads(args.threads)
    try:
        torch.set_num_interop_threads(args.threads)
    except RuntimeError:
        pass
    cv2.setNumThreads(args.threads)
    torch.manual_seed(args.seed)
    jitter = v2.ColorJitter(brightness=0.4, contrast=0.4, saturation=0.4)
    encode_params = [int(cv2.IMWRITE_JPEG_QUALITY), args.quality]

    frames = images_in = images_out = bytes_out = decode_errors = 0
    t_read = t_decode = t_jitter = t_encode = 0.0
    start = time.perf_counter()
    for path in args.images:
        pf = pq.ParquetFile(path)
        for rg in range(pf.num_row_groups):
            t0 = time.perf_counter()
            batches = pf.iter_batches(batch_size=args.batch_rows, row_groups=[rg],
                                      columns=["t_ns", "left", "right"])
            for batch in batches:
                lefts = batch.column("left").to_pylist()
                rights = batch.column("right").to_pylist()
                t1 = time.perf_counter()
                t_read += t1 - t0
                for lbuf, rbuf in zip(lefts, rights):
                    t1 = time.perf_counter()
                    try:
                        cams = [decode_rgb(lbuf)]
                        if rbuf is not None:
                            cams.append(decode_rgb(rbuf))
                    except ValueError:
                        decode_errors += 1
                        t_decode += time.perf_counter() - t1
                        continue
                    frames += 1
                    images_in += len(cams)
                    same_size = all(c.shape == cams[0].shape for c in cams)
                    if same_size:
                        x = to_float(np.stack(cams))
                    else:
                        xs = [to_float(c[None]) for c in cams]
                    t2 = time.perf_counter()
                    t_decode += t2 - t1
                    variants = []
                    for _ in range(args.variants):
                        if same_size:
                            variants.append(to_u8_hwc(jitter(x)))
                        else:
                            p = jitter.make_params(xs[:1])
                            variants.append([to_u8_hwc(jitter.transform(xi, p))[0] for xi in xs])
                    t3 = time.perf_counter()
                    t_jitter += t3 - t2
                    for v in variants:
                        for cam in v:
                            ok, enc = cv2.imencode(".jpg", cv2.cvtColor(cam, cv2.COLOR_RGB2BGR), encode_params)
                            assert ok
                            images_out += 1
                            bytes_out += enc.nbytes
                    t_encode += time.perf_counter() - t3
                t0 = time.perf_counter()
            t_read += time.perf_counter() - t0
    seconds = time.perf_counter() - start
    ips = images_out / seconds if seconds > 0 else 0.0
    return {
        "tool": "opencv+torchvision",
        "versions": versions(),
        "inputs": [str(p) for p in args.images],
        "variants": args.variants, "quality": args.quality, "threads": args.threads, "seed": args.seed,
        "frames": frames, "images_in": images_in, "images_out": images_out,
        "bytes_out": bytes_out, "decode_errors": decode_errors,
        "seconds": round(seconds, 4),
        "stage_seconds": {"read": round(t_read, 4), "decode": round(t_decode, 4),
                          "jitter": round(t_jitter, 4), "encode": round(t_encode, 4)},
        "images_per_s": round(ips, 2),
        "images_per_s_per_core": round(ips / args.threads, 2),
        "peak_rss_mib": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
    }


def sample_image(rng: np.random.Generator, h: int, w: int, phase: float) -> np.ndarray:
    """(h, w, 3) uint8 RGB: moving colour gradient + gaussian noise + a few flat patches."""
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    img = np.stack([
        255.0 * (xx / (w - 1)),
        255.0 * (0.5 + 0.5 * np.sin(2 * np.pi * (yy / h + phase))),
        255.0 * (1.0 - (xx + yy) / (w + h)),
    ], -1)
    img += rng.normal(0.0, 18.0, size=img.shape).astype(np.float32)
    for _ in range(3):
        y0, x0 = int(rng.integers(0, h - h // 4)), int(rng.integers(0, w - w // 4))
        img[y0:y0 + h // 5, x0:x0 + w // 5] = rng.integers(0, 256, size=3)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def write_sample(args) -> dict:
    rng = np.random.default_rng(args.seed)
    out = Path(args.write_sample)
    out.parent.mkdir(parents=True, exist_ok=True)
    schema = pa.schema([pa.field("t_ns", pa.int64(), nullable=False),
                        pa.field("left", pa.binary(), nullable=False),
                        pa.field("right", pa.binary(), nullable=True)])
    q = [int(cv2.IMWRITE_JPEG_QUALITY), 90]
    t_ns, left, right = [], [], []
    for i in range(args.rows):
        t_ns.append(1_700_000_000_000_000_000 + i * 33_333_333)
        ims = [sample_image(rng, args.height, args.width, i / 30.0 + 0.05 * c) for c in (0, 1)]
        enc = [cv2.imencode(".jpg", cv2.cvtColor(im, cv2.COLOR_RGB2BGR), q)[1].tobytes() for im in ims]
        left.append(enc[0])
        mono = args.null_right_every > 0 and (i + 1) % args.null_right_every == 0
        right.append(None if mono else enc[1])
    table = pa.Table.from_arrays([pa.array(t_ns, pa.int64()), pa.array(left, pa.binary()),
                                  pa.array(right, pa.binary())], schema=schema)
    pq.write_table(table, out, row_group_size=args.row_group_rows)
    pf = pq.ParquetFile(out)
    return {"wrote": str(out), "rows": args.rows, "row_groups": pf.num_row_groups,
            "null_right": sum(r is None for r in right), "bytes": out.stat().st_size,
            "size": [args.height, args.width]}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--images", nargs="+", type=Path, help="images.parquet files (t_ns, left, right)")
    ap.add_argument("--variants", type=int, default=2, help="augmented copies per frame (K)")
    ap.add_argument("--quality", type=int, default=90, help="JPEG quality of the outputs")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--batch-rows", type=int, default=16, help="rows per parquet read batch")
    ap.add_argument("--write-sample", metavar="OUT.parquet", help="write a small test file and exit")
    ap.add_argument("--rows", type=int, default=20)
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--height", type=int, default=240)
    ap.add_argument("--row-group-rows", type=int, default=8)
    ap.add_argument("--null-right-every", type=int, default=0, help="every N-th sample row mono (0: none)")
    args = ap.parse_args()
    if args.write_sample:
        print(json.dumps(write_sample(args)))
        return 0
    if not args.images:
        ap.error("--images is required (or --write-sample)")
    if args.variants < 1 or args.threads < 1 or not 0 <= args.quality <= 100:
        ap.error("--variants and --threads must be >= 1, --quality in 0..100")
    print(json.dumps(bench(args)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
