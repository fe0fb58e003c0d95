#!/usr/bin/env python3
"""Independent-oracle fixtures for the Rust re-implementation of torchvision's ColorJitter
(brightness, contrast, saturation, optional hue) and gaussian_blur (kernel 9, reflect padding).

The reference is ``torchvision.transforms.v2.ColorJitter`` / ``v2.functional.gaussian_blur``
run on the CPU on float32 images in [0, 1] stacked as (2, 3, H, W): two cameras sharing ONE
parameter draw, as the HAT authors use it (decode JPEG, /255, ColorJitter(brightness=0.4,
contrast=0.4, saturation=0.4) on the stacked tensor).

How to rerun (CPython 3.11; PyPI only, no other network access needed)::

    python3 -m venv /tmp/venv-torch
    /tmp/venv-torch/bin/pip install torch==2.15.0 torchvision==0.29.2 numpy==2.4.6 \
        opencv-python-headless==5.1.0.95 pyarrow==26.0.1
    cd <repo root>
    /tmp/venv-torch/bin/python scripts/augment_fixtures.py            # -> tests/data/augment/
    /tmp/venv-torch/bin/python scripts/augment_fixtures.py --out DIR  # elsewhere (e.g. to diff)

Versions used to generate the committed files: torch 2.15.0 (+cu132 PyPI wheel, run on CPU
only), torchvision 0.29.2, numpy 2.4.6, opencv-python-headless 5.1.0.95 (only used to decode
the one real JPEG case), CPython 3.11.7. (The default PyPI torch wheel pulls in the nvidia-*
CUDA packages, ~5 GB venv; only the CPU is used.) pyarrow is only needed by bench_augment.py.

Determinism: ``torch.set_num_threads(1)`` (so reductions and conv2d have one fixed order),
``torch.manual_seed(case seed)`` before each parameter draw, synthetic images from
``numpy.random.default_rng(case image seed)``, no timestamps. Rerunning gives byte-identical
files (checked by running twice and comparing sha256; the sha256 of every file is also
recorded in cases.json).

How each expected output is produced (see README.md written next to the files for the formulas)
-----------------------------------------------------------------------------------------------
* Drawn cases: ``T = v2.ColorJitter(brightness=0.4, contrast=0.4, saturation=0.4, hue=HUE)``.
  ``torch.manual_seed(seed); p = T.make_params([x])`` (torchvision 0.29 public API; it returns
  ``dict(fn_idx=randperm(4), brightness_factor, contrast_factor, saturation_factor,
  hue_factor)``), then ``torch.manual_seed(seed); y = T(x)`` with ``T.make_params`` wrapped so the
  params the forward pass really drew are captured; the script asserts both draws are equal and
  that ``y`` is bit-identical to applying ``v2.functional.adjust_*`` in ``fn_idx`` order itself.
* Hand-picked ("extreme") cases: factors chosen so that clamping at 0 and 1 happens, exactly
  representable in float32 (1.375, 0.625, -0.4375) so no double/float rounding question arises;
  ``y = T.transform(x, params)`` (the transform's own per-sample code path), asserted
  bit-identical to the manual ``v2.functional`` chain.
* Blur cases: ``v2.functional.gaussian_blur(y, kernel_size=[9, 9], sigma=[s, s])`` AFTER the
  jitter, on the stacked tensor.
* Cross-checks recorded per case under "checks" (not part of the oracle itself): torchvision v1
  (``torchvision.transforms.functional``) applied in the same order with the same factors, v1's
  ``ColorJitter.get_params`` under the same seed, and an independent numpy re-implementation of
  the formulas documented in README.md, in float64 and in plain float32 (no FMA), with their max
  abs differences from the oracle and the number of values each op clamped; and a float32
  emulation of torch's exact arithmetic (FMA in ``add(alpha)``, torch's CPU cascade-sum order
  for the contrast mean, oneDNN's row-major FMA order for the 9x9 conv), which reproduces every
  expected file bit-exactly on the generating machine (a warning is printed where it does not).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import platform
import sys
from pathlib import Path

import cv2
import numpy as np
import torch
import torchvision
import torchvision.transforms as v1
import torchvision.transforms.functional as F1
from torchvision.transforms import v2
from torchvision.transforms.v2 import functional as F

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_OUT = ROOT / "tests" / "data" / "augment"

GRAY_WEIGHTS = (0.2989, 0.587, 0.114)  # torchvision _rgb_to_grayscale_image, for both contrast and saturation
JITTER = 0.4  # brightness = contrast = saturation = 0.4 (the authors' setting)
KERNEL = 9
OP_NAMES = ("brightness", "contrast", "saturation", "hue")

# The real JPEG case: row 0 of observation.image.left / .right of this committed ph2d fixture.
# expected.json of tests/data/ph2d records the file's sha256 and the datasets' shapes; both
# datasets are contiguous uint8 (frames, max_len) rows, zero padded, left stored before right.
PH2D_FILE = "tests/data/ph2d/302-grasp_fixture_robot/processed_episode_0.hdf5"
PH2D_SHA256 = "95b6ada0177e4b360dea5533dd72cc448049ed823977291b5c305fcb46f50a01"
PH2D_ROWS = {"left": (20, 3169), "right": (20, 3146)}  # (frames, padded row length)
JPEG_CROP = (96, 128)  # top, left of the 48x64 crop of the decoded 240x320 frames

# name, height, width, image source, image seed, torch seed, hue range, blur sigma, hand params
CASES = [
    dict(name="jitter_seed0_24x32", h=24, w=32, image="synthetic", image_seed=1000, seed=0),
    dict(name="jitter_seed1_48x64", h=48, w=64, image="synthetic", image_seed=1001, seed=1),
    dict(name="jitter_seed2_24x32", h=24, w=32, image="synthetic", image_seed=1002, seed=2),
    dict(name="jitter_seed3_48x64", h=48, w=64, image="synthetic", image_seed=1003, seed=3),
    dict(name="hue_seed4_24x32", h=24, w=32, image="synthetic", image_seed=1004, seed=4, hue=0.1),
    dict(name="hue_seed5_48x64", h=48, w=64, image="synthetic", image_seed=1005, seed=5, hue=0.1),
    dict(name="blur070_seed6_24x32", h=24, w=32, image="synthetic", image_seed=1006, seed=6, blur=0.7),
    dict(name="blur190_seed7_48x64", h=48, w=64, image="synthetic", image_seed=1007, seed=7, blur=1.9),
    dict(name="extreme_bright_first_48x64", h=48, w=64, image="synthetic", image_seed=1008,
         hand=dict(order=[0, 1, 2, 3], brightness=1.375, contrast=1.375, saturation=1.375, hue=None)),
    dict(name="extreme_hue_wrap_24x32", h=24, w=32, image="synthetic", image_seed=1009,
         hand=dict(order=[3, 0, 2, 1], brightness=0.625, contrast=1.375, saturation=1.375, hue=-0.4375)),
    dict(name="jpeg_ph2d_seed8_48x64", h=48, w=64, image="jpeg", seed=8),
]

PALETTE = np.array([
    [255, 0, 0], [0, 255, 0], [0, 0, 255], [255, 255, 0], [0, 255, 255], [255, 0, 255],
    [255, 128, 0], [128, 0, 255], [0, 0, 0], [255, 255, 255], [255, 0, 128], [0, 160, 64],
], dtype=np.float64)


# ----------------------------------------------------------------------------------------------
# inputs
# ----------------------------------------------------------------------------------------------

def synth_camera(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """(h, w, 3) uint8 RGB: a 4x4 grid of blocks, each one of 8 kinds (every kind twice, in a
    seeded order): smooth gradient, saturated palette stripes, near-black, near-white, uniform
    noise, neutral grays (r == g == b), gradient + gaussian noise, full-saturation hue sweep."""
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    fy, fx = yy / (h - 1), xx / (w - 1)
    img = np.zeros((h, w, 3), np.float64)
    bh, bw = h // 4, w // 4
    kinds = rng.permutation(16) % 8
    for k, kind in enumerate(kinds):
        by, bx = divmod(k, 4)
        sl = (slice(by * bh, (by + 1) * bh), slice(bx * bw, (bx + 1) * bw))
        shape = (bh, bw)
        if kind == 0:
            blk = np.stack([fx[sl], fy[sl], 1.0 - 0.5 * (fx[sl] + fy[sl])], -1) * 255.0
        elif kind == 1:
            cols = PALETTE[rng.integers(0, len(PALETTE), size=bw)]
            blk = np.broadcast_to(cols[None, :, :], shape + (3,)).copy()
        elif kind == 2:
            blk = rng.integers(0, 12, size=shape + (3,)).astype(np.float64)
        elif kind == 3:
            blk = rng.integers(244, 256, size=shape + (3,)).astype(np.float64)
        elif kind == 4:
            blk = rng.integers(0, 256, size=shape + (3,)).astype(np.float64)
        elif kind == 5:
            g = rng.integers(0, 256, size=shape).astype(np.float64)
            blk = np.stack([g, g, g], -1)
        elif kind == 6:
            base = np.stack([fy[sl], 0.5 + 0.0 * fx[sl], fx[sl]], -1) * 255.0
            blk = base + rng.normal(0.0, 20.0, size=shape + (3,))
        else:
            hue = (fx[sl] + 0.25 * fy[sl]) % 1.0
            blk = hue_wheel(hue) * 255.0
        img[sl] = blk
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def hue_wheel(h: np.ndarray) -> np.ndarray:
    """Fully saturated, full value RGB in [0, 1] for hue h in [0, 1)."""
    k = (np.stack([5.0 + 0 * h, 3.0 + 0 * h, 1.0 + 0 * h], -1) + 6.0 * h[..., None]) % 6.0
    return 1.0 - np.clip(np.minimum(k, 4.0 - k), 0.0, 1.0)


def ph2d_jpegs() -> dict[str, bytes]:
    data = (ROOT / PH2D_FILE).read_bytes()
    if hashlib.sha256(data).hexdigest() != PH2D_SHA256:
        raise SystemExit(f"{PH2D_FILE} changed (sha256); update PH2D_* in this script")
    first = data.find(b"\xff\xd8\xff")
    n_left, len_left = PH2D_ROWS["left"]
    starts = {"left": first, "right": first + n_left * len_left}
    out = {}
    for cam, start in starts.items():
        row = data[start:start + PH2D_ROWS[cam][1]]
        jpeg = row.rstrip(b"\x00")  # a JPEG ends with FF D9: the last nonzero byte is the D9
        assert jpeg[:3] == b"\xff\xd8\xff" and jpeg[-2:] == b"\xff\xd9", cam
        out[cam] = jpeg
    return out


def jpeg_pair(h: int, w: int) -> tuple[np.ndarray, dict]:
    jpegs = ph2d_jpegs()
    cams = []
    for cam in ("left", "right"):
        bgr = cv2.imdecode(np.frombuffer(jpegs[cam], np.uint8), cv2.IMREAD_COLOR)
        assert bgr is not None and bgr.shape == (240, 320, 3), cam
        rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        top, left = JPEG_CROP
        cams.append(np.ascontiguousarray(rgb[top:top + h, left:left + w]))
    src = {"file": PH2D_FILE, "rows": "observation.image.left[0], observation.image.right[0]",
           "decode": "cv2.imdecode(IMREAD_COLOR) then cv2.cvtColor(BGR2RGB), i.e. the standard "
                     "decoder's RGB; ph2d frames are 'bgr-as-rgb' so this RGB is the (B,G,R) of the "
                     "true scene, which does not matter for this oracle",
           "crop_top_left": list(JPEG_CROP), "decoded_size": [240, 320],
           "jpeg_sha256": {c: hashlib.sha256(j).hexdigest() for c, j in jpegs.items()}}
    return np.stack(cams), src


# ----------------------------------------------------------------------------------------------
# torch oracle
# ----------------------------------------------------------------------------------------------

def to_tensor(u8: np.ndarray) -> torch.Tensor:
    """(2, H, W, 3) uint8 -> (2, 3, H, W) float32 in [0, 1] (x / 255 in float32)."""
    return torch.from_numpy(u8).permute(0, 3, 1, 2).contiguous().to(torch.float32).div(255.0)


def manual_chain_v2(x: torch.Tensor, order, b, c, s, h) -> torch.Tensor:
    y = x
    for i in order:
        if i == 0 and b is not None:
            y = F.adjust_brightness(y, brightness_factor=b)
        elif i == 1 and c is not None:
            y = F.adjust_contrast(y, contrast_factor=c)
        elif i == 2 and s is not None:
            y = F.adjust_saturation(y, saturation_factor=s)
        elif i == 3 and h is not None:
            y = F.adjust_hue(y, hue_factor=h)
    return y


def manual_chain_v1(x: torch.Tensor, order, b, c, s, h) -> torch.Tensor:
    y = x
    for i in order:
        if i == 0 and b is not None:
            y = F1.adjust_brightness(y, b)
        elif i == 1 and c is not None:
            y = F1.adjust_contrast(y, c)
        elif i == 2 and s is not None:
            y = F1.adjust_saturation(y, s)
        elif i == 3 and h is not None:
            y = F1.adjust_hue(y, h)
    return y


def run_oracle(case: dict, x: torch.Tensor) -> tuple[torch.Tensor, dict, dict]:
    checks: dict = {}
    hue_range = case.get("hue")
    T = v2.ColorJitter(brightness=JITTER, contrast=JITTER, saturation=JITTER, hue=hue_range)
    if "hand" in case:
        hp = case["hand"]
        params = dict(fn_idx=torch.tensor(hp["order"]), brightness_factor=hp["brightness"],
                      contrast_factor=hp["contrast"], saturation_factor=hp["saturation"],
                      hue_factor=hp["hue"])
        y = T.transform(x, params)
        checks["params_source"] = "hand-picked, applied with T.transform(x, params)"
    else:
        seed = case["seed"]
        torch.manual_seed(seed)
        params = T.make_params([x])
        captured: dict = {}
        orig = T.make_params

        def recording_make_params(flat_inputs):
            p = orig(flat_inputs)
            captured.update(p)
            return p

        T.make_params = recording_make_params  # instance attribute: forward() calls self.make_params
        torch.manual_seed(seed)
        y = T(x)
        assert set(captured) == set(params)
        for k in params:
            if k == "fn_idx":
                assert torch.equal(captured[k], params[k]), (case["name"], k)
            else:
                assert captured[k] == params[k], (case["name"], k, captured[k], params[k])
        checks["params_source"] = (f"torch.manual_seed({seed}); T.make_params([x]); equal to the "
                                   "params T(x) drew after the same reseed")
        # v1 draws the same way (randperm(4), then one uniform_ per factor, in this order)
        torch.manual_seed(seed)
        v1p = v1.ColorJitter.get_params(T.brightness, T.contrast, T.saturation, T.hue)
        checks["v1_get_params_same_draw"] = bool(
            torch.equal(v1p[0], params["fn_idx"])
            and list(v1p[1:]) == [params["brightness_factor"], params["contrast_factor"],
                                  params["saturation_factor"], params["hue_factor"]])
        assert checks["v1_get_params_same_draw"], case["name"]
    order = [int(i) for i in params["fn_idx"]]
    b, c, s, h = (params["brightness_factor"], params["contrast_factor"],
                  params["saturation_factor"], params["hue_factor"])
    manual = manual_chain_v2(x, order, b, c, s, h)
    assert torch.equal(manual, y), case["name"]
    checks["v2_equals_manual_functional_chain"] = True
    y_v1 = manual_chain_v1(x, order, b, c, s, h)
    checks["_jitter_only"] = y.permute(0, 2, 3, 1).contiguous().numpy()
    blur = case.get("blur")
    if blur is not None:
        y = F.gaussian_blur(y, kernel_size=[KERNEL, KERNEL], sigma=[blur, blur])
        y_v1 = F1.gaussian_blur(y_v1, kernel_size=[KERNEL, KERNEL], sigma=[blur, blur])
    checks["torchvision_v1_max_abs_diff"] = float((y - y_v1).abs().max())
    assert y.dtype == torch.float32 and float(y.min()) >= 0.0 and float(y.max()) <= 1.0
    drawn = dict(order=order, brightness=b, contrast=c, saturation=s, hue=h)
    return y, drawn, checks


def torch_kernel1d(sigma: float) -> list[float]:
    from torchvision.transforms.v2.functional._misc import _get_gaussian_kernel1d
    k = _get_gaussian_kernel1d(KERNEL, sigma, dtype=torch.float32, device=torch.device("cpu"))
    return [float(v) for v in k]


# ----------------------------------------------------------------------------------------------
# independent numpy re-implementation of the documented formulas (cross-check only)
# ----------------------------------------------------------------------------------------------

def torch_cpu_sum_f32(a: np.ndarray, lanes: int = 8) -> np.float32:
    """float32 sum in the exact order of torch's CPU cascade sum (aten/src/ATen/native/cpu/
    SumKernel.cpp: vectorized_inner_sum -> row_sum (4 ILP accumulators) -> multi_row_sum
    (4-level cascade)), float32 accumulators, `lanes` floats per vector. Verified bit-exact against
    torch.sum / torch.mean (mean = sum / n) of torch 2.15.0 on this machine (x86-64, AVX512
    capability; the sum kernel uses 8-float vectors)."""
    a = np.ascontiguousarray(a, dtype=np.float32).ravel()
    f32 = np.float32
    size = a.size
    vec_size = size // lanes
    vecs = a[:vec_size * lanes].reshape(vec_size, lanes)
    ilp = 4
    size_ilp = vec_size // ilp
    num_levels = 4
    level_power = max(4, (max(size_ilp, 1) - 1).bit_length() // num_levels)
    level_step = 1 << level_power
    level_mask = level_step - 1
    acc = np.zeros((num_levels, ilp, lanes), f32)  # acc[level][ilp row][lane]
    i = 0
    while i + level_step <= size_ilp:
        for _ in range(level_step):
            acc[0] = acc[0] + vecs[i * ilp:(i + 1) * ilp]
            i += 1
        for j in range(1, num_levels):
            acc[j] = acc[j] + acc[j - 1]
            acc[j - 1] = 0
            if i & (level_mask << (j * level_power)):
                break
    while i < size_ilp:
        acc[0] = acc[0] + vecs[i * ilp:(i + 1) * ilp]
        i += 1
    for j in range(1, num_levels):
        acc[0] = acc[0] + acc[j]
    part = acc[0]  # (ilp, lanes)
    p0 = part[0].copy()
    for k in range(size_ilp * ilp, vec_size):
        p0 = p0 + vecs[k]
    for k in range(1, ilp):
        p0 = p0 + part[k]
    total = f32(0)
    for k in range(vec_size * lanes, size):
        total = f32(total + a[k])
    for k in range(lanes):
        total = f32(total + p0[k])
    return total


class NumpyRef:
    """Images as (2, H, W, 3) arrays of dtype `dt`; counts how many values each clamp clipped."""

    def __init__(self, dt, fma: bool = False, torch_sum: bool = False, torch_kernel1d=None):
        self.dt = np.dtype(dt)
        self.torch_kernel1d = torch_kernel1d  # blur with torch's f32 kernel and summation order
        self.fma = fma  # emulate torch's vectorised add(other, alpha) = fma(other, alpha, self)
        self.torch_sum = torch_sum  # contrast mean summed in torch's order (float32 only)
        self.clamped = {"low": 0, "high": 0}

    def madd(self, x, w: float, acc):
        """acc + x * w, fused (one rounding, emulated through float64) when self.fma."""
        if self.fma:
            return (x.astype(np.float64) * np.float64(self.c(w)) + acc.astype(np.float64)).astype(self.dt)
        return acc + x * self.c(w)

    def c(self, v: float):
        return self.dt.type(v)

    def clamp(self, a):
        self.clamped["low"] += int((a < 0).sum())
        self.clamped["high"] += int((a > 1).sum())
        return np.clip(a, self.c(0.0), self.c(1.0))

    def gray(self, img):
        wr = self.c(GRAY_WEIGHTS[0])
        acc = img[..., 0] * wr
        acc = self.madd(img[..., 1], GRAY_WEIGHTS[1], acc)
        return self.madd(img[..., 2], GRAY_WEIGHTS[2], acc)  # (2, H, W)

    def blend(self, a, b, ratio):
        b = np.broadcast_to(b, a.shape)
        return self.clamp(self.madd(b, 1.0 - ratio, a * self.c(ratio)))

    def brightness(self, img, f):
        return self.clamp(img * self.c(f))

    def contrast(self, img, f):
        gray = self.gray(img)
        if self.torch_sum:
            n = self.c(gray[0].size)
            mean = np.array([torch_cpu_sum_f32(g) / n for g in gray], self.dt)
        else:
            mean = gray.mean(axis=(1, 2), dtype=self.dt)  # per camera
        return self.blend(img, mean[:, None, None, None], f)

    def saturation(self, img, f):
        return self.blend(img, self.gray(img)[..., None], f)

    def hue(self, img, f):
        r, g, b = img[..., 0], img[..., 1], img[..., 2]
        maxc, minc = img.max(-1), img.min(-1)
        eqc = maxc == minc
        rng_ = maxc - minc
        one = self.c(1.0)
        s = rng_ / np.where(eqc, one, maxc)
        div = np.where(eqc, one, rng_)
        rc, gc, bc = (maxc - r) / div, (maxc - g) / div, (maxc - b) / div
        h = np.where(maxc == r, bc - gc, np.where(maxc == g, self.c(2.0) + rc - bc, self.c(4.0) + gc - rc))
        h = np.fmod(h * self.c(1.0 / 6.0) + one, one)  # torch multiplies by (1/6), not divides by 6
        h = np.mod(h + self.c(f), one)
        v = maxc
        h6 = h * self.c(6.0)
        i = np.floor(h6)
        fr = h6 - i
        i = i.astype(np.int64) % 6
        p = np.clip(v * (one - s), 0, 1)
        q = np.clip(v * (one - s * fr), 0, 1)
        t = np.clip(v * (one - s + s * fr), 0, 1)
        vpqt = np.stack([v, p, q, t], -1)
        sel = np.array([[0, 2, 1, 1, 3, 0], [3, 0, 0, 2, 1, 1], [1, 1, 3, 0, 0, 2]])[:, i]  # (3, 2, H, W)
        return np.take_along_axis(vpqt, np.moveaxis(sel, 0, -1), -1)

    def blur(self, img, sigma):
        if self.torch_kernel1d is not None:
            return self.blur_torch_order(img)
        d = np.arange(KERNEL, dtype=np.float64) - (KERNEL - 1) / 2
        k = np.exp(-d * d / (2.0 * sigma * sigma))
        k = (k / k.sum()).astype(self.dt)
        r = KERNEL // 2
        pad = np.pad(img, ((0, 0), (r, r), (r, r), (0, 0)), mode="reflect")  # edge not repeated
        hh, ww = img.shape[1], img.shape[2]
        tmp = sum(k[j] * pad[:, j:j + hh, :, :] for j in range(KERNEL))  # vertical
        return sum(k[j] * tmp[:, :, j:j + ww, :] for j in range(KERNEL))  # horizontal

    def blur_torch_order(self, img):
        """What torch's default CPU path (oneDNN depthwise conv2d) computes: 2-D kernel
        k2[i][j] = f32(k1[i] * k1[j]), acc = 0, then for i (rows) then j (cols) in row-major
        order acc = fma(pixel, k2[i][j], acc), on the reflect-padded image."""
        k1 = np.array(self.torch_kernel1d, np.float32)
        k2 = k1[:, None] * k1[None, :]
        r = KERNEL // 2
        pad = np.pad(img, ((0, 0), (r, r), (r, r), (0, 0)), mode="reflect")
        hh, ww = img.shape[1], img.shape[2]
        acc = np.zeros_like(img)
        for i in range(KERNEL):
            for j in range(KERNEL):
                acc = self.madd(pad[:, i:i + hh, j:j + ww, :], float(k2[i, j]), acc)
        return acc

    def run(self, u8, drawn, blur):
        img = u8.astype(self.dt) / self.c(255.0)
        fns = {0: ("brightness", self.brightness), 1: ("contrast", self.contrast),
               2: ("saturation", self.saturation), 3: ("hue", self.hue)}
        for i in drawn["order"]:
            name, fn = fns[i]
            if drawn[name] is not None:
                img = fn(img, drawn[name])
        if blur is not None:
            img = self.blur(img, blur)
        return img


# ----------------------------------------------------------------------------------------------

def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def readme(doc: dict) -> str:
    return f"""# augment fixtures: torchvision ColorJitter + gaussian_blur oracle

Generated by `scripts/augment_fixtures.py` (its docstring has the details); do not edit by hand.
Independent oracle for the Rust re-implementation of `torchvision.transforms.v2.ColorJitter`
(brightness, contrast, saturation, optional hue) and `v2.functional.gaussian_blur` (9x9,
reflect padding) on float32 images in [0, 1], two cameras stacked as (2, 3, H, W) sharing ONE
parameter draw (the HAT authors' use: decode JPEG, /255, `ColorJitter(brightness=0.4,
contrast=0.4, saturation=0.4)` on the stacked tensor).

## Versions and rerun

torch {doc['torch']} (PyPI wheel, CPU only), torchvision {doc['torchvision']}, numpy {doc['numpy']},
opencv-python-headless {doc['opencv']} (decodes the one real JPEG case), CPython {doc['python']}.

```sh
python3 -m venv /tmp/venv-torch
/tmp/venv-torch/bin/pip install torch==2.15.0 torchvision==0.29.2 numpy==2.4.6 \\
    opencv-python-headless==5.1.0.95 pyarrow==26.0.1
/tmp/venv-torch/bin/python scripts/augment_fixtures.py   # rewrites this folder, byte-identical
```

Deterministic: `torch.set_num_threads(1)`, `torch.manual_seed(seed)` per case, numpy
`default_rng(image_seed)` inputs, no timestamps; each file's sha256 is in `cases.json`.

## Files

* `cases.json`: `{{"torch", "torchvision", "numpy", "opencv", "python", "conventions", "cases"}}`.
  Each case: `name`, `height`, `width`, `input`, `expected`, the factors actually applied
  `brightness`, `contrast`, `saturation`, `hue` (null = no hue op), `order` (torchvision's
  `fn_idx`, a permutation of 0..3, 0=brightness 1=contrast 2=saturation 3=hue; apply in this
  order, skipping 3 when `hue` is null), `blur_sigma` (null or the sigma of a 9x9 blur applied
  AFTER the jitter, same sigma on both axes), `blur_kernel1d` (torchvision's float32 1-D kernel,
  for debugging), `jitter` (the ColorJitter ranges), `seed` (torch seed of the draw, null for
  hand-picked factors), `image` (how the input was made), `sha256`, `checks` (cross-checks, below).
* `<name>.input.u8`: raw uint8, shape (2, H, W, 3), C order: camera, row, column, RGB.
* `<name>.expected.f32`: raw little-endian float32, shape (2, H, W, 3), values in [0, 1]:
  torchvision's (2, 3, H, W) output permuted back to HWC per camera.

The float input of the oracle is `x = u8 as f32 / 255` (a float32 division).

## Conventions (read from torchvision {doc['torchvision']} source, all ops in float32)

* Parameter draw (`ColorJitter.make_params`): `fn_idx = torch.randperm(4)`, then, in this order,
  one `torch.empty(1).uniform_(lo, hi).item()` for brightness, contrast, saturation, hue (each
  only if that jitter is set). Ranges: `[max(0, 1 - 0.4), 1 + 0.4] = [0.6, 1.4]` for b/c/s,
  `[-hue, hue]` for hue. The factors are therefore float32 values; the JSON holds them exactly
  (shortest f64 repr; parse as f64 and cast to f32, or parse as f32: same value). The
  hand-picked factors (1.375, 0.625, -0.4375) are exact in float32 too.
* Grayscale (used by BOTH contrast and saturation): `gray = 0.2989*R + 0.587*G + 0.114*B`
  (weights sum to 0.9999, not 1; computed as `r*0.2989`, then `+ 0.587*g`, then `+ 0.114*b`).
* `blend(a, b, ratio) = clamp(ratio*a + (1 - ratio)*b, 0, 1)`: brightness, contrast and
  saturation each clamp to [0, 1] right after themselves (not once at the end), so the order
  matters once a factor > 1 pushes values out of range.
* brightness(f): `clamp(f * img, 0, 1)` (= blend with black).
* contrast(f): `m = mean(gray)` over H and W of ONE camera (torch mean over dims (-3, -2, -1) of
  the (2, 1, H, W) grayscale, i.e. per image of the stack, never across the two cameras); then
  `blend(img, m, f)` with the same scalar m for all three channels of that camera. m is taken
  from the image as it is at that point of the chain (after the earlier ops).
* saturation(f): `blend(img, gray, f)`, gray per pixel, broadcast to R, G, B.
* hue(h): RGB -> HSV -> RGB in float32 (Pillow-derived formula, `_rgb_to_hsv`/`_hsv_to_rgb` of
  `torchvision/transforms/v2/functional/_color.py`):
  - `maxc = max(r,g,b)`, `minc = min(r,g,b)`, `V = maxc`; `S = (maxc-minc)/maxc`, `H = 0`, both
    0 where `maxc == minc` (grays; no NaN, the divisors are replaced by 1 there).
  - `rc = (maxc-r)/(maxc-minc)`, `gc`, `bc` likewise; `H' = bc-gc` if `maxc == r`, else
    `2+rc-bc` if `maxc == g`, else `4+gc-rc` (ties go to r first, then g);
    `H = fmod(H'*(1/6) + 1, 1)`.
  - `H = remainder(H + h, 1)` (floor-mod, result in [0, 1)).
  - `i = floor(6H)`, `f = 6H - i`, `i = i mod 6`; `p = clamp(V(1-S))`, `q = clamp(V(1-S*f))`,
    `t = clamp(V(S*f + (1-S)))` (each clamped to [0, 1]); RGB by sector i:
    0:(V,t,p) 1:(q,V,p) 2:(p,V,t) 3:(p,q,V) 4:(t,p,V) 5:(V,p,q). No other clamp.
  - Only the hue op goes through HSV; v2 on float input does `to_dtype(float32)` (a no-op) around it.
* gaussian_blur(kernel 9, sigma s): 1-D kernel `k[j] = exp(-(j-4)^2 / (2 s^2)) / sum` for
  j = 0..8 (torchvision computes it as `softmax(-(x/s)^2)` on `x = linspace(-lim, lim, 9)`,
  `lim = 8 / (2*sqrt(2))`, i.e. `x = (j-4)/sqrt(2)`: the same function), 2-D kernel = outer
  product (applied by torch as one 9x9 depthwise conv2d, not two 1-D passes), padding 4 on each
  side in `reflect` mode (mirror WITHOUT repeating the edge pixel: `[c b | a b c d | c b]`, like
  numpy `reflect` / OpenCV `BORDER_REFLECT_101`), per channel, per camera. No clamp after the
  blur (a convex combination of values in [0, 1]).
* v2 and v1 (`torchvision.transforms.functional`) agree to ~1e-6 (not bit-exactly: v1's hue
  and blur kernels are written differently); a pure tensor of shape (2, 3, H, W) passed to v2
  is treated as one batch of images (leading dims are batch), transformed with one draw.
* The expected bytes can depend on the CPU (torch's vector width, oneDNN's conv kernel); they
  are byte-identical on rerun on the same machine.

## Cross-checks recorded per case (`checks`)

* `v2_equals_manual_functional_chain`: `T(x)` is bit-identical to calling
  `v2.functional.adjust_*` in `order` with the recorded factors.
* `v1_get_params_same_draw`: v1 `ColorJitter.get_params` under the same seed draws the same.
* `torchvision_v1_max_abs_diff`: v1 functional chain (+ v1 blur) vs the oracle.
* `numpy_f64_max_abs_diff`, `numpy_f32_max_abs_diff` (+ `numpy_f32_mismatched_values`): an
  independent numpy implementation of exactly the formulas above, in float64 and in plain
  float32 (no FMA, numpy's pairwise mean, separable blur with the formula kernel), vs the
  oracle: all within ~1.2e-6 (the hue cases are the largest), but not bit-identical.
* `numpy_f32_fma_*`: the same with FMA where torch fuses (below).
* `numpy_f32_torch_order_mismatched_values` (and `..._jitter_...` before the blur): float32 with
  FMA, torch's summation order for the contrast mean and torch's order for the 9x9 conv with
  torch's own float32 kernel (`blur_kernel1d`): 0 in every case, i.e. the oracle is reproduced
  BIT-EXACTLY by the recipe below (on the generating machine: x86-64, torch CPU capability AVX512).
* `kernel1d_formula_f64_to_f32_max_abs_diff`: formula kernel (f64, normalised, cast to f32) vs
  torch's softmax-computed f32 kernel: up to 6e-8.
* `clamped_low`, `clamped_high`: values (summed over brightness/contrast/saturation) that a clamp
  moved up to 0 / down to 1, from the float64 numpy run: > 0 means the case exercises that clamp.

A Rust implementation that follows the formulas with plain f32 arithmetic should pass with an abs
tolerance of 1e-5 (observed max ~1.2e-6). For bit-exactness, as verified by the checks:
* every `a + w*b` of torchvision that is written `add_(b, alpha=w)` is an FMA on torch's
  vectorised CPU path: gray = `fma(b, 0.114f, fma(g, 0.587f, r*0.2989f))`;
  blend = `fma(b, f32(1 - ratio), a*f32(ratio))` with `1 - ratio` computed in f64, then
  clamp; brightness is a plain `f32(factor)*x` then clamp.
* contrast mean = `sum / (H*W)` in float32 with torch's CPU cascade-sum order
  (`torch_cpu_sum_f32` in the script: 8-float vector lanes, 4 ILP accumulators, 4-level cascade,
  tail elements added first, then the lanes in order).
* hue: `H'*f32(1/6)` (a multiply, not a divide by 6), then `+1`, `fmod 1`; the rest as listed.
* blur: k2[i][j] = `f32(k1[i]*k1[j])` with torch's float32 `blur_kernel1d`; per output pixel
  `acc = 0; for i in 0..9 {{ for j in 0..9 {{ acc = fma(pad[y+i][x+j], k2[i][j], acc) }} }}`.

## Cases

{doc['table']}
"""


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT)
    args = ap.parse_args()
    torch.set_num_threads(1)
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)

    cases_json = []
    table = ["| name | HxW | image | order | b | c | s | hue | blur | clamped lo/hi | max diff np64 |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for case in CASES:
        name, h, w = case["name"], case["h"], case["w"]
        if case["image"] == "synthetic":
            rng = np.random.default_rng(case["image_seed"])
            u8 = np.stack([synth_camera(rng, h, w), synth_camera(rng, h, w)])
            image_desc = {"kind": "synthetic", "numpy_default_rng_seed": case["image_seed"],
                          "content": "4x4 blocks per camera: gradient, saturated palette stripes, "
                                     "near-black, near-white, uniform noise, neutral grays, "
                                     "gradient+gaussian noise, hue sweep"}
        else:
            u8, image_desc = jpeg_pair(h, w)
            image_desc = {"kind": "jpeg", **image_desc}
        assert u8.shape == (2, h, w, 3) and u8.dtype == np.uint8
        x = to_tensor(u8)
        y, drawn, checks = run_oracle(case, x)
        y_hwc = y.permute(0, 2, 3, 1).contiguous().numpy()
        assert y_hwc.shape == (2, h, w, 3)

        blur = case.get("blur")
        ref64 = NumpyRef(np.float64)
        r64 = ref64.run(u8, drawn, blur)
        ref32 = NumpyRef(np.float32)
        r32 = ref32.run(u8, drawn, blur)
        assert r32.dtype == np.float32
        checks["numpy_f64_max_abs_diff"] = float(np.abs(r64 - y_hwc).max())
        checks["numpy_f32_max_abs_diff"] = float(np.abs(r32.astype(np.float64) - y_hwc).max())
        checks["numpy_f32_mismatched_values"] = int((r32 != y_hwc).sum())
        r32f = NumpyRef(np.float32, fma=True).run(u8, drawn, blur)
        checks["numpy_f32_fma_max_abs_diff"] = float(np.abs(r32f.astype(np.float64) - y_hwc).max())
        checks["numpy_f32_fma_mismatched_values"] = int((r32f != y_hwc).sum())
        # FMA + torch's summation orders (contrast mean; 9x9 conv with torch's own f32 kernel):
        # bit-exact on the machine that generated the files
        jitter_only = checks.pop("_jitter_only")
        k1 = None if blur is None else torch_kernel1d(blur)
        r32t = NumpyRef(np.float32, fma=True, torch_sum=True).run(u8, drawn, None)
        checks["numpy_f32_torch_order_jitter_mismatched_values"] = int((r32t != jitter_only).sum())
        if blur is not None:
            r32b = NumpyRef(np.float32, fma=True, torch_sum=True, torch_kernel1d=k1).run(u8, drawn, blur)
            checks["numpy_f32_torch_order_mismatched_values"] = int((r32b != y_hwc).sum())
            d = np.arange(KERNEL, dtype=np.float64) - (KERNEL - 1) / 2
            kf = np.exp(-d * d / (2.0 * blur * blur))
            kf = (kf / kf.sum()).astype(np.float32)
            checks["kernel1d_formula_f64_to_f32_max_abs_diff"] = float(np.abs(kf - np.array(k1, np.float32)).max())
        else:
            checks["numpy_f32_torch_order_mismatched_values"] = checks["numpy_f32_torch_order_jitter_mismatched_values"]
        checks["clamped_low"] = ref64.clamped["low"]
        checks["clamped_high"] = ref64.clamped["high"]
        assert checks["numpy_f64_max_abs_diff"] < 1e-5, (name, checks)
        assert checks["numpy_f32_max_abs_diff"] < 1e-5, (name, checks)
        assert checks["torchvision_v1_max_abs_diff"] < 1e-5, (name, checks)
        if checks["numpy_f32_torch_order_mismatched_values"]:
            print(f"warning: {name}: torch-order float32 emulation is not bit-exact on this machine "
                  f"({checks['numpy_f32_torch_order_mismatched_values']} values)", file=sys.stderr)
        if name.startswith("extreme"):
            assert checks["clamped_low"] > 0 and checks["clamped_high"] > 0, (name, checks)

        inp_name, exp_name = f"{name}.input.u8", f"{name}.expected.f32"
        (out / inp_name).write_bytes(np.ascontiguousarray(u8).tobytes())
        (out / exp_name).write_bytes(np.ascontiguousarray(y_hwc).astype("<f4").tobytes())
        hand = "hand" in case
        cases_json.append({
            "name": name, "height": h, "width": w, "input": inp_name, "expected": exp_name,
            "brightness": drawn["brightness"], "contrast": drawn["contrast"],
            "saturation": drawn["saturation"], "hue": drawn["hue"], "order": drawn["order"],
            "blur_sigma": blur,
            "blur_kernel1d": None if blur is None else torch_kernel1d(blur),
            "jitter": {"brightness": JITTER, "contrast": JITTER, "saturation": JITTER,
                       "hue": case.get("hue")},
            "seed": None if hand else case["seed"],
            "params": "hand-picked" if hand else "ColorJitter.make_params",
            "image": image_desc,
            "sha256": {"input": sha256(out / inp_name), "expected": sha256(out / exp_name)},
            "checks": checks,
        })
        fmt = lambda v: "-" if v is None else f"{v:.6g}"  # noqa: E731
        table.append(f"| {name} | {h}x{w} | {image_desc['kind']} | {drawn['order']} | "
                     f"{fmt(drawn['brightness'])} | {fmt(drawn['contrast'])} | "
                     f"{fmt(drawn['saturation'])} | {fmt(drawn['hue'])} | {fmt(blur)} | "
                     f"{checks['clamped_low']}/{checks['clamped_high']} | "
                     f"{checks['numpy_f64_max_abs_diff']:.2g} |")

    doc = {
        "torch": torch.__version__, "torchvision": torchvision.__version__,
        "numpy": np.__version__, "opencv": cv2.__version__, "python": platform.python_version(),
        "generator": "scripts/augment_fixtures.py",
        "conventions": {
            "input_layout": "uint8 (2, H, W, 3) C order, RGB; float input = u8 / 255 in float32",
            "expected_layout": "little-endian float32 (2, H, W, 3) C order, RGB, in [0, 1]",
            "order": "fn_idx of ColorJitter: 0=brightness 1=contrast 2=saturation 3=hue; skip 3 when hue is null",
            "grayscale_weights_rgb": list(GRAY_WEIGHTS),
            "contrast_mean": "mean of the grayscale over H and W, per camera (dims -3,-2,-1 of (2,1,H,W))",
            "clamp": "to [0, 1] after every op (blend clamps); hue clamps p, q, t; blur does not clamp",
            "hue": "torchvision _rgb_to_hsv / _hsv_to_rgb (Pillow-derived), H = remainder(H + hue, 1)",
            "blur": "9x9 = outer product of k[j] = exp(-(j-4)^2/(2 sigma^2))/sum, reflect padding 4 "
                    "(edge not repeated), depthwise, applied after the jitter",
            "shared_draw": "both cameras of a case use the same order and factors",
        },
        "cases": cases_json,
    }
    (out / "cases.json").write_text(json.dumps(doc, indent=1) + "\n")
    doc["table"] = "\n".join(table)
    (out / "README.md").write_text(readme(doc))

    print(f"torch {torch.__version__}, torchvision {torchvision.__version__}, numpy {np.__version__}, "
          f"cv2 {cv2.__version__}; wrote {len(cases_json)} cases to {out}")
    print("\n".join(table))
    total = sum(p.stat().st_size for p in out.iterdir() if p.is_file())
    print(f"total {total} bytes in {sum(1 for p in out.iterdir() if p.is_file())} files")
    return 0


if __name__ == "__main__":
    sys.exit(main())
