#!/usr/bin/env python3
"""Reference for the authors' in-policy resize: 240x320 -> 224x308.

HAT resizes inside the policy with torchvision ``Resize((224, 308))`` on float tensors,
which is ``torch.nn.functional.interpolate(mode="bilinear", align_corners=False,
antialias=True)``. This writes one fixed 240x320 RGB image (uint8) and that resize of
``image / 255`` (float32, CHW) to tests/data/dinov2/resize.safetensors.

Rerun (the DINOv2 fixture venv, see scripts/dinov2_fixtures.py):
    /tmp/venv-torch/bin/python scripts/resize_fixture.py
"""
import numpy as np
import torch
from safetensors.torch import save_file

rng = np.random.default_rng(1)
h, w = 240, 320
yy, xx = np.mgrid[0:h, 0:w]
smooth = (127 + 120 * np.sin(xx / 17.0)[..., None] * np.cos(yy / 11.0)[..., None] * np.array([1.0, 0.6, -0.8])).clip(0, 255)
noise = rng.integers(0, 256, (h, w, 3))
img = np.where((xx // 40 + yy // 40)[..., None] % 2 == 0, smooth, noise).astype(np.uint8)
x = torch.from_numpy(img).permute(2, 0, 1).float()[None] / 255.0
out = torch.nn.functional.interpolate(x, size=(224, 308), mode="bilinear", align_corners=False, antialias=True)
save_file(
    {"image_240x320": torch.from_numpy(img).contiguous(), "resized_224x308": out[0].contiguous()},
    "tests/data/dinov2/resize.safetensors",
)
print("torch", torch.__version__, "max", float(out.max()), "min", float(out.min()))
