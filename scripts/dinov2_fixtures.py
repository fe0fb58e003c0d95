#!/usr/bin/env python3
"""Independent-oracle fixtures for the Rust (candle) DINOv2 re-implementation.

A randomly initialised Hugging Face ``transformers.Dinov2Model`` (built locally from a
``Dinov2Config``, never downloaded) is run on fixed images; its weights, the inputs and the
reference outputs are written as safetensors, plus a JSON file documenting every convention.
The Rust tests compare against these files without needing Python (max abs diff <= 1e-4, f32).

How to rerun (Python 3.11; PyPI only, no other network access needed)::

    python3 -m venv /tmp/venv-torch
    /tmp/venv-torch/bin/pip install torch==2.15.0 transformers==5.27.1 safetensors==0.8.0 numpy==2.4.6
    cd <repo root>
    export HF_HUB_OFFLINE=1
    /tmp/venv-torch/bin/python scripts/dinov2_fixtures.py                 # tiny case -> tests/data/dinov2/
    /tmp/venv-torch/bin/python scripts/dinov2_fixtures.py --case vits     # ViT-S case -> target/dinov2-vits/ (~90 MB, not committed)
    /tmp/venv-torch/bin/python scripts/dinov2_fixtures.py --case vits --out DIR
    /tmp/venv-torch/bin/python scripts/dinov2_fixtures.py --case vits-seeded  # seeded ViT-S -> tests/data/dinov2/
    /tmp/venv-torch/bin/python scripts/dinov2_fixtures.py --bench         # CPU benchmark, JSON report on stdout

Any venv with these four packages will do; ``target/`` is git-ignored, so e.g.::

    python3 -m venv target/venv-dinov2
    target/venv-dinov2/bin/pip install torch==2.15.0 transformers==5.27.1 safetensors==0.8.0 numpy==2.4.6
    HF_HUB_OFFLINE=1 target/venv-dinov2/bin/python scripts/dinov2_fixtures.py --case vits-seeded
    cargo test -p hp-dinov2 --locked vits_seeded_dinov2_equals_pytorch

Versions used to generate the committed files: torch 2.15.0 (+cu132 PyPI wheel, run on CPU),
transformers 5.27.1, safetensors 0.8.0, numpy 2.4.6, CPython 3.11.7. (The default PyPI torch
wheel pulls in the nvidia-* CUDA packages, ~5.6 GB venv in total; only the CPU is used.)

Files written per case C in {tiny, vits}
----------------------------------------
* ``C.model.safetensors``: ``model.state_dict()`` (float32) with the keys renamed to the
  Hugging Face hub layout of ``facebook/dinov2-small`` (see KEY_RENAMES: transformers >= 5 names
  the attention projections ``attention.{q,k,v,o}_proj`` internally; the hub checkpoints, and
  these files, use ``attention.attention.{query,key,value}`` and ``attention.output.dense``).
  The renamed key set is checked equal to what ``model.save_pretrained`` writes, and the file is
  loaded back through ``Dinov2Model.from_pretrained(<local dir>)`` and re-run as a check.
* ``C.io.safetensors``: the uint8 images, the normalised pixels and the reference outputs.
* ``C.json``: config, conventions, every key with its shape, the verbatim source of
  ``Dinov2Embeddings.interpolate_pos_encoding``, and the self-checks' results.

Determinism: ``torch.manual_seed(0)``; parameters re-randomised from one ``torch.Generator``
seeded 0; images from one ``numpy.random.default_rng(0)``. No timestamps are written.

Case vits-seeded (committed, ~0.4 MB): ViT-S/14 parity in CI without the weights
---------------------------------------------------------------------------------
The ``facebook/dinov2-small`` architecture (the vits config, 37x37+1 position embeddings) with
every weight drawn from a counter-based integer hash (splitmix64 of the seed, FNV-1a 64 of the
hub key and the element index; exact definition in SEEDED_GENERATOR and in the JSON), which the
Rust test (``vits_seeded_dinov2_equals_pytorch`` in libs/hp-dinov2/src/tests.rs) regenerates bit
for bit in memory. No weights file is written. Written to tests/data/dinov2/:

* ``vits-seeded.json``: the generator, per tensor its shape, kind and exact checksums of the
  float32 bits (the Rust test checks these first, so a generator mismatch is reported as such),
  the images' checksums, versions, self-checks, and the sensitivity of the output to mistakes.
* ``vits-seeded.io.safetensors``: per input (a 240x320 frame through the pipeline's resize to
  224x308, and a 224x224 image normalised directly; both hash-generated, uint8): a sample of the
  model's input pixels, and for a fixed subset of patch tokens (``tokens_R``) the final patch
  tokens, the CLS token, get_intermediate_layers(2, 5, 8, 11, norm=True) and the interpolated
  position embedding.
"""

from __future__ import annotations

import argparse
import hashlib
import inspect
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")

import numpy as np  # noqa: E402
import safetensors  # noqa: E402
import torch  # noqa: E402
import transformers  # noqa: E402
from safetensors.torch import save_file  # noqa: E402
from transformers import Dinov2Config, Dinov2Model  # noqa: E402
from transformers.models.dinov2 import modeling_dinov2  # noqa: E402

REPO = Path(__file__).resolve().parent.parent
SEED = 0
RESOLUTIONS = [(224, 308), (224, 224)]  # (H, W), in the order the images are drawn
INTER_LAYERS = (2, 5, 8, 11)
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

CASES = {
    "tiny": dict(
        config=dict(
            hidden_size=32,
            num_hidden_layers=12,
            num_attention_heads=2,
            mlp_ratio=4,
            patch_size=14,
            image_size=56,
            layer_norm_eps=1e-6,
            hidden_act="gelu",
            qkv_bias=True,
            use_swiglu_ffn=False,
            layerscale_value=1.0,
        ),
        weight_std=0.05,
        default_out="tests/data/dinov2",
    ),
    "vits": dict(
        # facebook/dinov2-small
        config=dict(
            hidden_size=384,
            num_hidden_layers=12,
            num_attention_heads=6,
            mlp_ratio=4,
            patch_size=14,
            image_size=518,
            layer_norm_eps=1e-6,
            hidden_act="gelu",
            qkv_bias=True,
            use_swiglu_ffn=False,
            layerscale_value=1.0,
        ),
        weight_std=0.02,
        default_out="target/dinov2-vits",
    ),
    # the vits config with hash-generated weights (no weights file written: see write_seeded)
    "vits-seeded": dict(default_out="tests/data/dinov2", seeded=True),
}
CASES["vits-seeded"]["config"] = CASES["vits"]["config"]

BIAS_STD = 0.02
LN_WEIGHT_STD = 0.1
TOKEN_STD = 0.5
TOKEN_PARAMS = ("embeddings.cls_token", "embeddings.mask_token", "embeddings.position_embeddings")

# installed-transformers state_dict name -> hub (facebook/dinov2-small) name (substring replace)
KEY_RENAMES = [
    (".attention.q_proj.", ".attention.attention.query."),
    (".attention.k_proj.", ".attention.attention.key."),
    (".attention.v_proj.", ".attention.attention.value."),
    (".attention.o_proj.", ".attention.output.dense."),
]


def hub_key(name: str) -> str:
    for old, new in KEY_RENAMES:
        name = name.replace(old, new)
    return name


# ----------------------------------------------------------------------------------------------
# model


def build_model(case: str) -> Dinov2Model:
    torch.manual_seed(SEED)
    cfg = Dinov2Config(**CASES[case]["config"], attn_implementation="eager")
    model = Dinov2Model(cfg)
    assert model.config._attn_implementation == "eager", model.config._attn_implementation
    model = model.float().eval()
    rerandomise(model, CASES[case]["weight_std"])
    return model


def param_kind(model: torch.nn.Module, name: str) -> str:
    ln_names = {
        f"{mname}.weight" for mname, m in model.named_modules() if isinstance(m, torch.nn.LayerNorm)
    }
    if name in TOKEN_PARAMS:
        return "token"
    if name.endswith(".lambda1"):
        return "layer_scale"
    if name in ln_names:
        return "ln_weight"
    if name.endswith(".bias"):
        return "bias"
    if name.endswith(".weight"):
        return "weight"
    raise ValueError(f"unclassified parameter {name}")


def rerandomise(model: torch.nn.Module, weight_std: float) -> None:
    """Re-draw every parameter, in model.named_parameters() order, from one Generator(seed 0)."""
    g = torch.Generator().manual_seed(SEED)
    with torch.no_grad():
        for name, p in model.named_parameters():
            kind = param_kind(model, name)
            shape = tuple(p.shape)
            if kind == "token":
                v = torch.randn(shape, generator=g) * TOKEN_STD
            elif kind == "layer_scale":
                v = torch.rand(shape, generator=g) + 0.5  # U(0.5, 1.5)
            elif kind == "ln_weight":
                v = 1.0 + torch.randn(shape, generator=g) * LN_WEIGHT_STD
            elif kind == "bias":
                v = torch.randn(shape, generator=g) * BIAS_STD
            else:
                v = torch.randn(shape, generator=g) * weight_std
            p.copy_(v.to(torch.float32))


def init_description(weight_std: float) -> dict:
    return {
        "generator": "one torch.Generator().manual_seed(0), parameters visited in "
        "model.named_parameters() order of the installed transformers (see 'parameters')",
        "token": f"embeddings.cls_token, embeddings.mask_token, embeddings.position_embeddings: "
        f"torch.randn(shape, generator=g) * {TOKEN_STD}",
        "layer_scale": "*.lambda1: torch.rand(shape, generator=g) + 0.5  (U(0.5, 1.5))",
        "ln_weight": f"LayerNorm weights: 1 + torch.randn(shape, generator=g) * {LN_WEIGHT_STD}",
        "bias": f"every bias (Linear, Conv2d and LayerNorm): torch.randn(shape, generator=g) * {BIAS_STD}",
        "weight": f"other weights (Linear, Conv2d): torch.randn(shape, generator=g) * {weight_std}",
    }


# ----------------------------------------------------------------------------------------------
# inputs


def make_images() -> dict[str, np.ndarray]:
    """Per resolution (in RESOLUTIONS order): [smooth gradient, uniform noise], uint8 HWC."""
    rng = np.random.default_rng(SEED)
    out = {}
    for h, w in RESOLUTIONS:
        yy, xx = np.meshgrid(
            np.linspace(0.0, 1.0, h, dtype=np.float64),
            np.linspace(0.0, 1.0, w, dtype=np.float64),
            indexing="ij",
        )
        phase = rng.uniform(0.0, 2.0 * np.pi, size=3)
        freq = rng.uniform(0.5, 1.5, size=3)
        chans = [
            xx,
            yy,
            0.5 + 0.5 * np.sin(2.0 * np.pi * freq[2] * (xx + yy) + phase[2]),
        ]
        chans = [
            np.clip(0.15 + 0.7 * c + 0.15 * np.sin(2.0 * np.pi * f * (xx - yy) + ph), 0.0, 1.0)
            for c, f, ph in zip(chans, freq, phase)
        ]
        grad = np.clip(np.rint(np.stack(chans, axis=-1) * 255.0), 0, 255).astype(np.uint8)
        noise = rng.integers(0, 256, size=(h, w, 3), dtype=np.uint8)
        out[f"{h}x{w}"] = np.ascontiguousarray(np.stack([grad, noise], axis=0))
    return out


def to_pixels(img: np.ndarray) -> torch.Tensor:
    mean = torch.tensor(IMAGENET_MEAN, dtype=torch.float32)
    std = torch.tensor(IMAGENET_STD, dtype=torch.float32)
    x = torch.from_numpy(img).permute(0, 3, 1, 2).float() / 255.0
    x = (x - mean[None, :, None, None]) / std[None, :, None, None]
    return x.contiguous()


# ----------------------------------------------------------------------------------------------
# independent bicubic check (float64 numpy re-implementation of torch's bicubic, align_corners=False)


def _cubic_weights(t: np.ndarray, a: float = -0.75) -> np.ndarray:
    def cc1(x):
        return ((a + 2.0) * x - (a + 3.0)) * x * x + 1.0

    def cc2(x):
        return ((a * x - 5.0 * a) * x + 8.0 * a) * x - 4.0 * a

    return np.stack([cc2(t + 1.0), cc1(t), cc1(1.0 - t), cc2(2.0 - t)], axis=-1)


def _resize_matrix(n_in: int, n_out: int, f32_coords: bool) -> np.ndarray:
    m = np.zeros((n_out, n_in), dtype=np.float64)
    for o in range(n_out):
        if f32_coords:  # what torch's CPU kernel does for float32 input (opmath_t = float)
            scale = np.float32(n_in) / np.float32(n_out)
            src = np.float32(scale * np.float32(o + 0.5) - np.float32(0.5))
            i0 = int(np.floor(src))
            t = float(np.float32(src - np.float32(i0)))
        else:
            src = (n_in / n_out) * (o + 0.5) - 0.5  # not clamped for cubic
            i0 = int(np.floor(src))
            t = src - i0
        wts = _cubic_weights(np.array(t))
        for k in range(4):
            idx = min(max(i0 - 1 + k, 0), n_in - 1)
            m[o, idx] += wts[k]
    return m


def numpy_pos_interp(pos_embed: np.ndarray, gh: int, gw: int, f32_coords: bool = True) -> np.ndarray:
    """pos_embed: (1, 1+M*M, D) -> (1, gh*gw, D) patch part, row-major over (row, col)."""
    d = pos_embed.shape[-1]
    m = int(round((pos_embed.shape[1] - 1) ** 0.5))
    grid = pos_embed[0, 1:, :].astype(np.float64).reshape(m, m, d)
    rh, rw = _resize_matrix(m, gh, f32_coords), _resize_matrix(m, gw, f32_coords)
    out = np.einsum("ai,bj,ijd->abd", rh, rw, grid)
    return out.reshape(1, gh * gw, d)


# ----------------------------------------------------------------------------------------------
# reference run


def run_reference(model: Dinov2Model, images: dict[str, np.ndarray]):
    io: dict[str, torch.Tensor] = {}
    checks: dict[str, float] = {}
    n_layers = model.config.num_hidden_layers
    with torch.no_grad():
        for res, img in images.items():
            h, w = img.shape[1:3]
            io[f"image_{res}"] = torch.from_numpy(img)
            x = to_pixels(img)
            io[f"pixels_{res}"] = x
            out = model(pixel_values=x, output_hidden_states=True)
            hs = out.hidden_states
            assert len(hs) == n_layers + 1, len(hs)
            last = out.last_hidden_state
            io[f"patch_{res}"] = last[:, 1:, :].contiguous()
            io[f"cls_{res}"] = last[:, 0, :].contiguous()
            io[f"embed_{res}"] = hs[0].contiguous()
            checks[f"max_abs_last_hidden_minus_layernorm_hs12_{res}"] = float(
                (model.layernorm(hs[n_layers]) - last).abs().max()
            )
            for k in INTER_LAYERS:
                hk = model.layernorm(hs[k + 1])
                io[f"inter{k}_patch_{res}"] = hk[:, 1:, :].contiguous()
                io[f"inter{k}_cls_{res}"] = hk[:, 0, :].contiguous()

            emb = model.embeddings
            patches = emb.patch_embeddings(x)
            no_pos = torch.cat((emb.cls_token.expand(x.shape[0], -1, -1), patches), dim=1)
            pos = emb.interpolate_pos_encoding(no_pos, h, w)
            ph, pw = emb.patch_embeddings.patch_size
            gh, gw = h // ph, w // pw
            assert pos.shape == (1, 1 + gh * gw, model.config.hidden_size), pos.shape
            io[f"pos_interp_{res}"] = pos[:, 1:, :].contiguous()
            # embeddings = cat(cls, patches) + pos (dropout is identity in eval)
            checks[f"max_abs_embed_minus_manual_{res}"] = float(((no_pos + pos) - hs[0]).abs().max())
            checks[f"max_abs_cls_pos_unchanged_{res}"] = float(
                (pos[:, :1] - emb.position_embeddings[:, :1]).abs().max()
            )
            for f32c, tag in ((True, "f32_coords"), (False, "f64_coords")):
                ref = numpy_pos_interp(emb.position_embeddings.detach().numpy(), gh, gw, f32c)
                checks[f"max_abs_pos_interp_vs_numpy_bicubic_{tag}_{res}"] = float(
                    np.abs(pos[:, 1:, :].numpy().astype(np.float64) - ref).max()
                )
            # get_intermediate_layers(norm=True) equivalence at the last block
            checks[f"max_abs_inter11_patch_minus_patch_{res}"] = float(
                (io[f"inter11_patch_{res}"] - io[f"patch_{res}"]).abs().max()
            )
    return io, checks


def check_hub_layout(model: Dinov2Model, sd_hub: dict[str, torch.Tensor], io) -> dict:
    """save_pretrained key set == ours; from_pretrained(local dir of our file) reproduces outputs."""
    res = {}
    with tempfile.TemporaryDirectory() as d:
        sp = Path(d) / "sp"
        model.save_pretrained(sp)
        with safetensors.safe_open(str(sp / "model.safetensors"), "pt") as f:
            sp_keys = set(f.keys())
            res["save_pretrained_keys_equal"] = sp_keys == set(sd_hub)
            res["save_pretrained_tensors_equal"] = all(
                torch.equal(f.get_tensor(k), sd_hub[k]) for k in sp_keys & set(sd_hub)
            )
        ours = Path(d) / "ours"
        ours.mkdir()
        model.config.to_json_file(ours / "config.json")
        save_file(sd_hub, str(ours / "model.safetensors"))
        m2 = Dinov2Model.from_pretrained(str(ours), attn_implementation="eager").float().eval()
        worst = 0.0
        with torch.no_grad():
            for r in ("224x308", "224x224"):
                o = m2(pixel_values=io[f"pixels_{r}"])
                worst = max(worst, float((o.last_hidden_state[:, 1:] - io[f"patch_{r}"]).abs().max()))
        res["from_pretrained_roundtrip_max_abs_patch_diff"] = worst
    return res


def _interp_variant(**kw):
    """A drop-in interpolate_pos_encoding with other F.interpolate arguments (always interpolates)."""

    def fn(self, embeddings, height, width):
        n = self.position_embeddings.shape[1] - 1
        m = int(round(n**0.5))
        d = embeddings.shape[-1]
        ph, pw = self.patch_embeddings.patch_size
        gh, gw = height // ph, width // pw
        grid = self.position_embeddings[:, 1:].reshape(1, m, m, d).permute(0, 3, 1, 2)
        args = dict(kw)
        if args.pop("dinov2_offset", False):  # facebookresearch/dinov2: scale_factor with +0.1
            args["scale_factor"] = ((gh + 0.1) / m, (gw + 0.1) / m)
        else:
            args["size"] = (gh, gw)
        grid = torch.nn.functional.interpolate(grid, **args)
        grid = grid.permute(0, 2, 3, 1).reshape(1, -1, d)
        return torch.cat((self.position_embeddings[:, :1], grid), dim=1)

    return fn


def sensitivity(model: Dinov2Model, io, x_key: str = "pixels_224x308", ref_key: str = "patch_224x308") -> dict:
    """Max |patch(variant) - patch| on io[x_key]: how far plausible Rust mistakes move the output."""
    import copy
    import types

    x = io[x_key]
    ref = io[ref_key]
    d = model.config.hidden_size

    def scale_all_d(m):
        for layer in m.encoder.layer:
            layer.attention.scaling = d**-0.5

    def gelu_tanh(m):
        for layer in m.encoder.layer:
            layer.mlp.activation_fn = torch.nn.GELU(approximate="tanh")

    def ln_eps_1e5(m):
        for mod in m.modules():
            if isinstance(mod, torch.nn.LayerNorm):
                mod.eps = 1e-5

    def no_layer_scale(m):
        for layer in m.encoder.layer:
            layer.layer_scale1.lambda1.fill_(1.0)
            layer.layer_scale2.lambda1.fill_(1.0)

    def interp(**kw):
        def f(m):
            m.embeddings.interpolate_pos_encoding = types.MethodType(_interp_variant(**kw), m.embeddings)
        return f

    variants = {
        "attention_scale_1/sqrt(hidden)_not_1/sqrt(head_dim)": scale_all_d,
        "gelu_tanh_approximation": gelu_tanh,
        "layernorm_eps_1e-5": ln_eps_1e5,
        "layer_scale_ignored": no_layer_scale,
        "interp_dinov2_scale_factor_plus_0.1": interp(mode="bicubic", align_corners=False, dinov2_offset=True),
        "interp_bicubic_align_corners_true": interp(mode="bicubic", align_corners=True),
        "interp_bicubic_antialias_true": interp(mode="bicubic", align_corners=False, antialias=True),
        "interp_bilinear": interp(mode="bilinear", align_corners=False),
        "interp_same_as_reference(sanity, expect 0)": interp(mode="bicubic", align_corners=False),
    }
    out = {}
    with torch.no_grad():
        for name, fn in variants.items():
            m = copy.deepcopy(model)
            fn(m)
            y = m(pixel_values=x).last_hidden_state[:, 1:, :]
            out[name] = float((y - ref).abs().max())
    return out


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def write_case(case: str, out_dir: Path) -> None:
    out_dir.mkdir(parents=True, exist_ok=True)
    model = build_model(case)
    images = make_images()
    io, checks = run_reference(model, images)

    sd = model.state_dict()
    sd_hub = {hub_key(k): v.detach().contiguous() for k, v in sd.items()}
    assert len(sd_hub) == len(sd)
    checks.update(check_hub_layout(model, sd_hub, io))
    sens = sensitivity(model, io)

    model_path = out_dir / f"{case}.model.safetensors"
    io_path = out_dir / f"{case}.io.safetensors"
    save_file(sd_hub, str(model_path))
    if case == "tiny":
        # Keep the committed file small: the debugging embeddings and most normalised
        # pixels are dropped (the Rust side recomputes pixels from the uint8 images and
        # checks them bit for bit against the first 224x308 image kept here).
        io = {k: v for k, v in io.items() if not k.startswith("embed_") and k != "pixels_224x224"}
        io["pixels_224x308"] = io["pixels_224x308"][:1]
    save_file({k: v.contiguous() for k, v in io.items()}, str(io_path))
    for p in (model_path, io_path):
        os.chmod(p, 0o644)

    params = [
        {
            "hf_installed_name": n,
            "key": hub_key(n),
            "shape": list(p.shape),
            "init": param_kind(model, n),
        }
        for n, p in model.named_parameters()
    ]
    cfg = CASES[case]["config"]
    interp_src = inspect.getsource(modeling_dinov2.Dinov2Embeddings.interpolate_pos_encoding)
    meta = {
        "case": case,
        "generator_script": "scripts/dinov2_fixtures.py",
        "rerun": f"HF_HUB_OFFLINE=1 /tmp/venv-torch/bin/python scripts/dinov2_fixtures.py --case {case}"
        + ("" if case == "tiny" else " --out DIR"),
        "versions": {
            "python": platform.python_version(),
            "torch": torch.__version__,
            "transformers": transformers.__version__,
            "safetensors": safetensors.__version__,
            "numpy": np.__version__,
        },
        "config": {**cfg, "num_channels": 3, "use_mask_token": True, "drop_path_rate": 0.0,
                   "attn_implementation": "eager"},
        "derived": {
            "head_dim": cfg["hidden_size"] // cfg["num_attention_heads"],
            "mlp_hidden": cfg["hidden_size"] * cfg["mlp_ratio"],
            "stored_pos_grid": cfg["image_size"] // cfg["patch_size"],
            "position_embeddings_rows": 1 + (cfg["image_size"] // cfg["patch_size"]) ** 2,
        },
        "architecture": {
            "patch_embed": "Conv2d(3, D, kernel=14, stride=14, bias) on NCHW pixels; "
            "output flatten(2).transpose(1,2): patch tokens in row-major (row, col) order",
            "tokens": "cat([cls_token, patches], dim=1) + interpolate_pos_encoding(...); mask_token unused "
            "(no bool_masked_pos); no register tokens",
            "block": "x = x + lambda1 * attn(norm1(x)); x = x + lambda2 * mlp(norm2(x))  (pre-norm, layer scale; "
            "drop_path = identity)",
            "attention": "q,k,v = Linear(D,D,bias) each, split into heads (B,N,heads,head_dim)->(B,heads,N,head_dim); "
            "softmax(q @ k^T * head_dim**-0.5) @ v; heads concatenated; output Linear(D,D,bias) (key "
            "attention.output.dense); no attention mask",
            "mlp": "fc1 Linear(D,4D) -> exact erf GELU (torch.nn.functional.gelu, approximate='none') -> fc2 Linear(4D,D)",
            "layer_norm": "torch.nn.LayerNorm(D, eps=1e-6), biased variance, affine",
            "final": "last_hidden_state = layernorm(output of block 11)",
            "hidden_states": "out.hidden_states has num_hidden_layers+1 entries: [0] = embeddings output "
            "(stored as embed_R), [k+1] = output of block k (before any LayerNorm)",
        },
        "weights_file": {
            "function": "safetensors.torch.save_file(state_dict_with_hub_keys, path)",
            "dtype": "float32",
            "key_layout": "Hugging Face facebook/dinov2-small hub layout",
            "renamed_from_installed_transformers": [list(r) for r in KEY_RENAMES],
            "linear_weight_layout": "torch nn.Linear (out_features, in_features); y = x @ W^T + b",
            "conv_weight_layout": "(out_channels, in_channels, kh, kw)",
        },
        "init": init_description(CASES[case]["weight_std"]),
        "parameters": params,
        "images": {
            "rng": "numpy.random.default_rng(0), drawn per resolution in order "
            + ", ".join(f"{h}x{w}" for h, w in RESOLUTIONS)
            + "; per resolution: 3 phases U(0,2pi), 3 freqs U(0.5,1.5) -> smooth gradient image (index 0), "
            "then rng.integers(0,256,(H,W,3),uint8) noise image (index 1)",
            "layout": "uint8 (N=2, H, W, 3) RGB, HWC",
        },
        "normalisation": {
            "code": "x = torch.from_numpy(img).permute(0,3,1,2).float() / 255.0; "
            "x = (x - mean[None,:,None,None]) / std[None,:,None,None]",
            "mean": list(IMAGENET_MEAN),
            "std": list(IMAGENET_STD),
            "dtype": "mean and std are float32 tensors; all arithmetic in float32 (divide by 255.0, "
            "subtract mean, divide by std: true division, not multiplication by reciprocals)",
            "stored_as": "pixels_R (float32, NCHW)",
        },
        "outputs": {
            "call": "out = model(pixel_values=pixels_R, output_hidden_states=True) under torch.no_grad(), eval",
            "patch_R": "out.last_hidden_state[:, 1:, :]  (B, h*w, D), after the final layernorm",
            "cls_R": "out.last_hidden_state[:, 0, :]  (B, D)",
            "inter{k}_patch_R / inter{k}_cls_R": "h = model.layernorm(out.hidden_states[k+1]) for k in (2,5,8,11); "
            "[:, 1:, :] / [:, 0, :]; = DINOv2 get_intermediate_layers(n=[2,5,8,11], return_class_token=True, norm=True)",
            "embed_R": "out.hidden_states[0] = cat(cls, patch_embed) + pos, (B, 1+h*w, D) (extra, for debugging)",
            "pos_interp_R": "model.embeddings.interpolate_pos_encoding(cat(cls, patch_embed(pixels)), H, W)[:, 1:, :], "
            "shape (1, h*w, D), row-major over the (h, w) patch grid; the CLS row is passed through unchanged",
            "grids": {f"{h}x{w}": [h // 14, w // 14] for h, w in RESOLUTIONS},
        },
        "interpolate_pos_encoding": {
            "summary": (
                "Skips interpolation (returns position_embeddings as stored) only when NOT tracing and "
                "num_patches == num_positions AND height == width, where height/width are the PIXEL sizes "
                "(so a non-square image whose grid equals the stored grid is still 'interpolated', which is "
                "then an identity resize). Otherwise: CLS row kept as is; patch rows reshaped to "
                "(1, M, M, D) with M = int(num_positions**0.5), permuted to (1, D, M, M), cast to float32, "
                "torch.nn.functional.interpolate(size=(H // patch, W // patch), mode='bicubic', "
                "align_corners=False) -- size=, NOT scale_factor=, no +0.1 offset, no antialias argument "
                "(so antialias=False) -- cast back to the input dtype (float32 here: no-op), permuted to "
                "(1, h, w, D), viewed as (1, h*w, D), cat with the CLS row."
            ),
            "torch_bicubic_math": (
                "separable; per axis with n_in -> n_out: scale = n_in / n_out; for output index o: "
                "src = scale * (o + 0.5) - 0.5 (NOT clamped to >= 0 for cubic), i0 = floor(src), t = src - i0; "
                "taps i0-1, i0, i0+1, i0+2 each clamped to [0, n_in-1]; weights (Keys cubic, A = -0.75): "
                "w0 = c2(t+1), w1 = c1(t), w2 = c1(1-t), w3 = c2(2-t) with c1(x) = ((A+2)x - (A+3))x^2 + 1, "
                "c2(x) = ((A x - 5A) x + 8A) x - 4A. torch's CPU kernel does the coordinate arithmetic "
                "(scale, src, t) in float32 for float32 input: scale = f32(n_in) / f32(n_out) (e.g. 37/22 is "
                "not exact in f32), src = scale * f32(o + 0.5) - 0.5 in f32; the numpy re-implementation in the "
                "script (numpy_pos_interp, weights and sums in float64) matches torch to "
                "checks.max_abs_pos_interp_vs_numpy_bicubic_f32_coords_R, and to the (larger, still < 1e-4) "
                "..._f64_coords_R when the coordinates are computed in float64."
            ),
            "differs_from_facebookresearch_dinov2": (
                "The original DINOv2 code calls interpolate with scale_factor=((h+0.1)/M, (w+0.1)/M) "
                "(interpolate_offset=0.1) and antialias=interpolate_antialias (False for the released "
                "models), which maps coordinates with 1/scale_factor instead of M/h; these fixtures follow "
                "the installed Hugging Face code (size=, exact M/h ratio)."
            ),
            "source_file": "transformers/models/dinov2/modeling_dinov2.py (installed transformers "
            + transformers.__version__ + ")",
        },
        "interpolate_pos_encoding_source": interp_src,
        "io_tensors": {k: {"dtype": str(v.dtype).replace("torch.", ""), "shape": list(v.shape)}
                       for k, v in sorted(io.items())},
        "checks": checks,
        "sensitivity_max_abs_patch_224x308": sens,
        "tolerance_hint": "Rust vs these files: max abs diff <= 1e-4 in f32",
        "files": {
            model_path.name: {"bytes": model_path.stat().st_size, "sha256": sha256(model_path)},
            io_path.name: {"bytes": io_path.stat().st_size, "sha256": sha256(io_path)},
        },
    }
    json_path = out_dir / f"{case}.json"
    json_path.write_text(json.dumps(meta, indent=2) + "\n")
    print(json.dumps({"case": case, "out": str(out_dir), "checks": checks, "sensitivity": sens,
                      "files": {p.name: p.stat().st_size for p in (model_path, io_path, json_path)}},
                     indent=2))


# ----------------------------------------------------------------------------------------------
# vits-seeded: ViT-S/14 weights from a counter-based integer hash, regenerated bit for bit by
# the Rust test (libs/hp-dinov2/src/tests.rs, `seeded`), so only the outputs are committed.

SEEDED_SEED = 0x005E_EDD1_0002
U64 = (1 << 64) - 1
GAMMA = 0x9E3779B97F4A7C15
FNV_OFFSET = 0xCBF29CE484222325
FNV_PRIME = 0x100000001B3
# kind -> (offset, half-width); every constant is dyadic, hence exact in float32
SEEDED_KINDS = {
    "token": (0.0, 0.25),
    "layer_scale": (0.5, 0.375),
    "ln_weight": (1.0, 0.125),
    "bias": (0.0, 0.03125),
    "weight": (0.0, 0.0625),
}
SEEDED_TOKEN_STRIDE = 17
SEEDED_PIXEL_STRIDE = 101
SEEDED_CHECKER = 40
# input name -> (image H, W, how it reaches the model)
SEEDED_INPUTS = {
    "240x320": (240, 320, "frame"),
    "224x224": (224, 224, "direct"),
}
SEEDED_FIRST_VALUES = (
    "embeddings.position_embeddings",
    "encoder.layer.0.attention.attention.query.weight",
    "encoder.layer.11.layer_scale2.lambda1",
)
SEEDED_GENERATOR = (
    "mix64(z) = splitmix64 finaliser: z ^= z >> 30; z *= 0xbf58476d1ce4e5b9; z ^= z >> 27; "
    "z *= 0x94d049bb133111eb; z ^= z >> 31 (all mod 2^64). "
    "fnv1a64(name) = FNV-1a 64 over the UTF-8 bytes of the hub key (offset 0xcbf29ce484222325, "
    "prime 0x100000001b3). key = mix64(fnv1a64(name) ^ mix64(seed)). "
    "For the element with row-major index i: u = mix64(key + (i + 1) * 0x9e3779b97f4a7c15 mod 2^64) "
    "(the (i+1)-th output of splitmix64 started at key); n = (u >> 40) - 2^23 (integer in [-2^23, 2^23)); "
    "s = f32(n) / 2^23 (exact, in [-1, 1)); value = f32(offset) + f32(half_width) * s, two float32 "
    "operations rounded to nearest even (no fused multiply-add). "
    "Kind by hub key: embeddings.{cls_token,mask_token,position_embeddings} -> token; *.lambda1 -> "
    "layer_scale; *.norm1.weight, *.norm2.weight, layernorm.weight -> ln_weight; *.bias -> bias; "
    "other *.weight -> weight. (offset, half_width) per kind: " + json.dumps(SEEDED_KINDS) + "."
)
SEEDED_IMAGE_RULE = (
    "uint8 HWC RGB, H x W: noise[y,x,c] = top 8 bits (u >> 56) of the stream of the name "
    "'image_HxW' (same key and u as the weights, row-major index (y*W + x)*3 + c); "
    "smooth = (x*255 // (W-1), y*255 // (H-1), (x+y)*255 // (W+H-2)); pixel = noise where "
    f"(x // {SEEDED_CHECKER} + y // {SEEDED_CHECKER}) is odd, else smooth"
)


def mix64(z: int) -> int:
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & U64
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & U64
    return z ^ (z >> 31)


def mix64_np(z: np.ndarray) -> np.ndarray:
    z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return z ^ (z >> np.uint64(31))


def fnv1a64(name: str) -> int:
    h = FNV_OFFSET
    for b in name.encode():
        h = ((h ^ b) * FNV_PRIME) & U64
    return h


def seeded_stream(seed: int, name: str, n: int) -> np.ndarray:
    key = mix64(fnv1a64(name) ^ mix64(seed))
    with np.errstate(over="ignore"):
        z = np.uint64(key) + np.arange(1, n + 1, dtype=np.uint64) * np.uint64(GAMMA)
        return mix64_np(z)


def seeded_kind(name: str) -> str:
    if name in TOKEN_PARAMS:
        return "token"
    if name.endswith(".lambda1"):
        return "layer_scale"
    if name.endswith((".norm1.weight", ".norm2.weight")) or name == "layernorm.weight":
        return "ln_weight"
    if name.endswith(".bias"):
        return "bias"
    if name.endswith(".weight"):
        return "weight"
    raise ValueError(f"unclassified tensor {name}")


def seeded_tensor(seed: int, name: str, shape: tuple[int, ...]) -> np.ndarray:
    offset, half = SEEDED_KINDS[seeded_kind(name)]
    n = int(np.prod(shape))
    u = seeded_stream(seed, name, n)
    s = ((u >> np.uint64(40)).astype(np.int64) - (1 << 23)).astype(np.float32) / np.float32(1 << 23)
    v = np.float32(offset) + np.float32(half) * s
    assert v.dtype == np.float32
    return v.reshape(shape)


def seeded_image(seed: int, h: int, w: int) -> np.ndarray:
    noise = (seeded_stream(seed, f"image_{h}x{w}", h * w * 3) >> np.uint64(56)).astype(np.int64)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.int64)
    smooth = np.stack([xx * 255 // (w - 1), yy * 255 // (h - 1), (xx + yy) * 255 // (w + h - 2)], axis=-1)
    odd = (((xx // SEEDED_CHECKER) + (yy // SEEDED_CHECKER)) % 2 == 1)[..., None]
    return np.where(odd, noise.reshape(h, w, 3), smooth).astype(np.uint8)


def tensor_checksum(v: np.ndarray) -> dict:
    """Exact integer checksums of the float32 bit patterns (row-major) plus an exactly rounded sum."""
    import math

    bits = np.ascontiguousarray(v, dtype=np.float32).reshape(-1).view(np.uint32).astype(np.uint64)
    with np.errstate(over="ignore"):
        weighted = bits * np.arange(1, bits.size + 1, dtype=np.uint64)
        return {
            "bits_sum": int(bits.sum(dtype=np.uint64)),
            "bits_weighted_sum": int(weighted.sum(dtype=np.uint64)),
            "sum": math.fsum(v.reshape(-1).astype(np.float64).tolist()),
        }


def byte_checksum(img: np.ndarray) -> dict:
    b = img.reshape(-1).astype(np.uint64)
    with np.errstate(over="ignore"):
        return {
            "sum": int(b.sum(dtype=np.uint64)),
            "weighted_sum": int((b * np.arange(1, b.size + 1, dtype=np.uint64)).sum(dtype=np.uint64)),
        }


def seeded_tokens(n: int) -> list[int]:
    idx = list(range(0, n, SEEDED_TOKEN_STRIDE))
    return idx if idx[-1] == n - 1 else idx + [n - 1]


def frame_pixels(img: np.ndarray) -> torch.Tensor:
    """hp_dinov2::preprocess::frame_to_pixels: /255, antialiased bilinear resize to 224x308, ImageNet."""
    x = torch.from_numpy(img).permute(2, 0, 1).float()[None] / 255.0
    x = torch.nn.functional.interpolate(x, size=(224, 308), mode="bilinear", align_corners=False, antialias=True)
    mean = torch.tensor(IMAGENET_MEAN, dtype=torch.float32)
    std = torch.tensor(IMAGENET_STD, dtype=torch.float32)
    return ((x - mean[None, :, None, None]) / std[None, :, None, None]).contiguous()


def write_seeded(case: str, out_dir: Path) -> None:
    out_dir.mkdir(parents=True, exist_ok=True)
    seed = SEEDED_SEED
    torch.manual_seed(SEED)
    cfg = Dinov2Config(**CASES[case]["config"], attn_implementation="eager")
    model = Dinov2Model(cfg).float().eval()
    installed = model.state_dict()
    by_hub = {hub_key(k): k for k in installed}
    assert len(by_hub) == len(installed)
    weights = {name: seeded_tensor(seed, name, tuple(installed[k].shape)) for name, k in by_hub.items()}
    model.load_state_dict({by_hub[n]: torch.from_numpy(v) for n, v in weights.items()}, strict=True)
    for n, v in weights.items():
        assert torch.equal(model.state_dict()[by_hub[n]], torch.from_numpy(v)), n

    io: dict[str, torch.Tensor] = {}
    checks: dict[str, float] = {}
    hidden_std: dict[str, list[float]] = {}
    images: dict[str, dict] = {}
    sens_io: dict[str, torch.Tensor] = {}
    n_layers = cfg.num_hidden_layers
    with torch.no_grad():
        for res, (h, w, how) in SEEDED_INPUTS.items():
            img = seeded_image(seed, h, w)
            images[res] = {"shape": [h, w, 3], "path": how, **byte_checksum(img)}
            x = frame_pixels(img) if how == "frame" else to_pixels(img[None])
            ph, pw = x.shape[2] // 14, x.shape[3] // 14
            tok = seeded_tokens(ph * pw)
            tok_t = torch.tensor(tok, dtype=torch.int64)
            io[f"tokens_{res}"] = tok_t
            io[f"pixels_{res}"] = x.reshape(-1)[::SEEDED_PIXEL_STRIDE].contiguous()
            out = model(pixel_values=x, output_hidden_states=True)
            hs = out.hidden_states
            assert len(hs) == n_layers + 1
            hidden_std[res] = [float(t.std()) for t in hs]
            last = out.last_hidden_state
            io[f"patch_{res}"] = last[:, 1:, :][:, tok_t].contiguous()
            io[f"cls_{res}"] = last[:, 0, :].contiguous()
            for k in INTER_LAYERS:
                hk = model.layernorm(hs[k + 1])
                io[f"inter{k}_patch_{res}"] = hk[:, 1:, :][:, tok_t].contiguous()
                io[f"inter{k}_cls_{res}"] = hk[:, 0, :].contiguous()
            emb = model.embeddings
            no_pos = torch.cat((emb.cls_token, emb.patch_embeddings(x)), dim=1)
            pos = emb.interpolate_pos_encoding(no_pos, x.shape[2], x.shape[3])
            io[f"pos_interp_{res}"] = pos[:, 1:, :][:, tok_t].contiguous()
            ref = numpy_pos_interp(emb.position_embeddings.detach().numpy(), ph, pw, True)
            checks[f"max_abs_pos_interp_vs_numpy_bicubic_f32_coords_{res}"] = float(
                np.abs(pos[:, 1:, :].numpy().astype(np.float64) - ref).max()
            )
            checks[f"max_abs_inter11_patch_minus_patch_{res}"] = float(
                (io[f"inter11_patch_{res}"] - io[f"patch_{res}"]).abs().max()
            )
            checks[f"max_abs_patch_{res}"] = float(last[:, 1:].abs().max())
            if how == "frame":
                sens_io = {"x": x, "ref": last[:, 1:, :]}
        # how far one weight moved by 2^-k moves the kept patch tokens
        for k in (10, 6):
            m2 = Dinov2Model(cfg).float().eval()
            m2.load_state_dict(model.state_dict())
            m2.encoder.layer[6].mlp.fc1.weight[100, 200] += 2.0**-k
            checks[f"max_abs_patch_240x320_one_weight_plus_2^-{k}(encoder.layer.6.mlp.fc1.weight[100,200])"] = float(
                (m2(pixel_values=sens_io["x"]).last_hidden_state[:, 1:][:, io["tokens_240x320"]]
                 - io["patch_240x320"]).abs().max()
            )
    sens = sensitivity(model, sens_io, "x", "ref")

    io_path = out_dir / f"{case}.io.safetensors"
    versions = {
        "python": platform.python_version(),
        "torch": torch.__version__,
        "transformers": transformers.__version__,
        "safetensors": safetensors.__version__,
        "numpy": np.__version__,
    }
    save_file({k: v.contiguous() for k, v in io.items()}, str(io_path),
              # one key: safetensors writes several in no fixed order
              metadata={"fixture": json.dumps({"case": case, "seed": seed, "torch": torch.__version__,
                                               "transformers": transformers.__version__,
                                               "described_in": f"{case}.json"}, sort_keys=True)})
    os.chmod(io_path, 0o644)
    meta = {
        "case": case,
        "generator_script": "scripts/dinov2_fixtures.py",
        "rerun": f"HF_HUB_OFFLINE=1 target/venv-dinov2/bin/python scripts/dinov2_fixtures.py --case {case}",
        "versions": versions,
        "config": {**CASES[case]["config"], "num_channels": 3, "attn_implementation": "eager"},
        "seed": seed,
        "generator": SEEDED_GENERATOR,
        "kinds": {k: {"offset": o, "half_width": a} for k, (o, a) in SEEDED_KINDS.items()},
        "images": {"rule": SEEDED_IMAGE_RULE, **images},
        "inputs": {
            "240x320 (frame)": "hp_dinov2::preprocess::frame_to_pixels: /255 in float32, "
            "interpolate(size=(224, 308), mode='bilinear', align_corners=False, antialias=True), "
            "(x - mean) / std -> (1, 3, 224, 308), grid 16x22",
            "224x224 (direct)": "normalize_u8_hwc: (x / 255 - mean) / std in float32 -> (1, 3, 224, 224), grid 16x16",
        },
        "outputs": {
            "tokens_R": f"int64 patch-token indices kept: range(0, h*w, {SEEDED_TOKEN_STRIDE}) plus h*w-1",
            "pixels_R": f"model input pixels, flattened NCHW, every {SEEDED_PIXEL_STRIDE}th value",
            "patch_R": "out.last_hidden_state[:, 1:, :][:, tokens_R]  (1, T, 384)",
            "cls_R": "out.last_hidden_state[:, 0, :]  (1, 384)",
            "inter{k}_patch_R / inter{k}_cls_R": "model.layernorm(out.hidden_states[k+1]) for k in (2,5,8,11), "
            "[:, 1:, :][:, tokens_R] / [:, 0, :]",
            "pos_interp_R": "embeddings.interpolate_pos_encoding(...)[:, 1:, :][:, tokens_R]",
        },
        "tensors": {
            name: {
                "shape": list(v.shape),
                "kind": seeded_kind(name),
                **tensor_checksum(v),
                **({"first": [float(t) for t in v.reshape(-1)[:4]]} if name in SEEDED_FIRST_VALUES else {}),
            }
            for name, v in sorted(weights.items())
        },
        "hidden_state_std": hidden_std,
        "checks": checks,
        "sensitivity_max_abs_patch_240x320": sens,
        "tolerance_hint": "Rust vs these files: max abs diff <= 1e-4 (outputs), <= 1e-5 (pos_interp), f32",
        "files": {io_path.name: {"bytes": io_path.stat().st_size, "sha256": sha256(io_path)}},
    }
    json_path = out_dir / f"{case}.json"
    json_path.write_text(json.dumps(meta, indent=1) + "\n")
    print(json.dumps({"case": case, "out": str(out_dir), "checks": checks, "sensitivity": sens,
                      "hidden_state_std": hidden_std,
                      "files": {p.name: p.stat().st_size for p in (io_path, json_path)}}, indent=2))


# ----------------------------------------------------------------------------------------------
# benchmark

BENCH_THREADS = 2
BENCH_BATCH = 8
BENCH_WARMUP = 2
BENCH_RUNS = 5


def bench_inputs() -> torch.Tensor:
    img = make_images()["224x308"]  # (2, 224, 308, 3)
    return to_pixels(np.concatenate([img] * (BENCH_BATCH // 2), axis=0))


def bench_core() -> dict:
    torch.set_num_threads(BENCH_THREADS)
    x = bench_inputs()
    t0 = time.perf_counter()
    model = build_model("vits")
    t_build = time.perf_counter() - t0
    times = []
    with torch.no_grad():
        for _ in range(BENCH_WARMUP):
            model(pixel_values=x)
        for _ in range(BENCH_RUNS):
            t = time.perf_counter()
            model(pixel_values=x)
            times.append(time.perf_counter() - t)
    return {
        "build_s": t_build,
        "run_s": times,
        "images_per_s_mean": BENCH_BATCH * BENCH_RUNS / sum(times),
        "images_per_s_best": BENCH_BATCH / min(times),
        "ru_maxrss_kib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss,
    }


def bench() -> None:
    main = bench_core()
    child = subprocess.run(
        [sys.executable, str(Path(__file__).resolve()), "--bench-worker"],
        check=True, capture_output=True, text=True,
    )
    sub = json.loads(child.stdout.strip().splitlines()[-1])
    report = {
        "torch": torch.__version__,
        "transformers": transformers.__version__,
        "threads": torch.get_num_threads(),
        "model": "vits (facebook/dinov2-small config), eager attention, float32, eval, no_grad, CPU",
        "batch": BENCH_BATCH,
        "input": "224x308 (16x22 patch grid, 353 tokens)",
        "warmup": BENCH_WARMUP,
        "runs": BENCH_RUNS,
        "run_s": main["run_s"],
        "images_per_s_mean": main["images_per_s_mean"],
        "images_per_s_best": main["images_per_s_best"],
        "subprocess": {
            "what": "fresh python process: imports + model construction + warm-up + timed runs only",
            "threads": sub["threads"],
            "run_s": sub["run_s"],
            "images_per_s_mean": sub["images_per_s_mean"],
            "peak_rss_kib": sub["ru_maxrss_kib"],
            "peak_rss_mib": sub["ru_maxrss_kib"] / 1024.0,
        },
    }
    print(json.dumps(report, indent=2))


def bench_worker() -> None:
    r = bench_core()
    r["threads"] = torch.get_num_threads()
    print(json.dumps(r))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--case", choices=sorted(CASES), default="tiny")
    ap.add_argument("--out", type=Path, default=None, help="output directory")
    ap.add_argument("--bench", action="store_true", help="run the vits CPU benchmark (writes nothing)")
    ap.add_argument("--bench-worker", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.bench_worker:
        bench_worker()
        return
    if args.bench:
        bench()
        return
    out = args.out if args.out is not None else REPO / CASES[args.case]["default_out"]
    if CASES[args.case].get("seeded"):
        write_seeded(args.case, out)
    else:
        write_case(args.case, out)


if __name__ == "__main__":
    main()
