#!/usr/bin/env python3
"""Independent PyTorch reference for the HAT / ACT policy (``schemas/hp.policy.v1.md``).

The model of ``hp.policy/1`` (the ACT CVAE transformer, "DETR-VAE", as HAT configures it) is
written here as an ``nn.Module`` from the schema, with stock PyTorch layers
(``nn.MultiheadAttention``, ``nn.LayerNorm``, ``nn.Linear``, ``nn.Conv2d(C_in, D, 1)``,
``nn.Embedding``, the registered buffer ``pos_table``). ``Policy.state_dict()`` keys are exactly
the schema's names (``model.`` + the DETR-VAE names). It writes the parity fixtures that the Rust
(candle) implementation in ``libs/hp-policy`` is tested against, checks Rust checkpoints, and
benchmarks the PyTorch CPU step. Nothing here downloads anything.

How to rerun (Python 3.11; PyPI only)::

    python3 -m venv /tmp/venv-torch
    /tmp/venv-torch/bin/pip install torch==2.15.0 safetensors==0.8.0 numpy==2.4.6
    # the resnet1 case and resnet18 checkpoints: torchvision's resnet18 + FrozenBatchNorm2d
    # (0.29.2 is the newest on PyPI; its Python model code runs on torch 2.15, --no-deps)
    /tmp/venv-torch/bin/pip install --no-deps torchvision==0.29.2 && /tmp/venv-torch/bin/pip install pillow
    cd <repo root>
    # fixtures (both cases; needs the raw ACT copies in --act-dir for the cross-check, see below)
    /tmp/venv-torch/bin/python scripts/policy_reference.py fixtures                 # -> tests/data/policy/
    /tmp/venv-torch/bin/python scripts/policy_reference.py fixtures --case small
    /tmp/venv-torch/bin/python scripts/policy_reference.py fixtures --case hat1 --dump /tmp/hat1  # + weights/io
    # check a checkpoint written by the Rust trainer (exit 1 if max |diff| > 1e-5)
    /tmp/venv-torch/bin/python scripts/policy_reference.py check-checkpoint DIR
    # CPU benchmark, one JSON line on stdout
    /tmp/venv-torch/bin/python scripts/policy_reference.py bench --preset small --batch 64 --threads 2 --steps 5
    /tmp/venv-torch/bin/python scripts/policy_reference.py bench --preset hat --batch 8 --threads 2 --steps 5

Versions used for the committed files: torch 2.15.0 (+cu132 PyPI wheel, run on CPU, 2 threads),
safetensors 0.8.0, numpy 2.4.6, CPython 3.11. (The default PyPI torch wheel pulls in the nvidia-*
CUDA packages, ~5.6 GB; only the CPU is used.) Two reruns give byte-identical files.

Cross-check against the public ACT code (``tonyzhaozh/act``)
-----------------------------------------------------------
``fixtures`` loads the same weights into the public ACT ``DETRVAE`` and compares. ``--act-dir``
(default ``/tmp/act_ref/raw``) must hold verbatim copies of ``detr/models/detr_vae.py``
(commit 20fc6e990698534b89a41c2c85f54b7ff4b0c280: the version with ``latent_dim``/``a_dim``/
``state_dim`` arguments, ``encoder_action_proj`` + ``encoder_joint_proj``, ``pos_table`` of
1 + 1 + Q rows), ``detr/models/transformer.py`` (433dfd53aa0390bdbada65bd63a9c379ba6ad76c),
``detr/models/position_encoding.py`` (496ae52589cb15d229b9415a8d51492435237d7c) and
``policy.py`` (433dfd53aa0390bdbada65bd63a9c379ba6ad76c). They are never copied into the repo:
the script builds a throw-away package in a temporary directory with stubs for what they import
and do not need (``IPython``, ``util.misc.NestedTensor``, ``.backbone.build_backbone``) and two
minimal textual patches of ``transformer.py`` (that version stacks a third ``speed_input`` token
and asserts 303 source tokens; the patches restore the upstream two-token ``[latent, proprio]``
form). Their backbones are replaced by a parameter-free stub per camera that returns
``([features[:, k]], [PositionEmbeddingSine(D/2, normalize=True)(features[:, k])])`` with
``num_channels = C_in`` (for ``camera_pos = hat`` the stub returns ``pos/2 + k - 0.5``, which is
where HAT applies it); ``reparametrize`` is monkeypatched to ``mu + exp(logvar/2)*eps`` with our
eps; the loss is ``policy.py``'s (``kl_divergence`` is taken from its source with ``ast``; its l1
is ``(F.l1_loss(actions, a_hat, reduction='none') * ~is_pad.unsqueeze(-1)).mean()``) plus our
eef term. (Another stored ``policy.py``, 3ea2361b..., divides the masked l1 sum by the number of
unpadded steps times A instead; the schema, the HAT reference and 433dfd take the mean over all
B*Q*A elements.) ``--skip-act`` skips it (the JSON then records ``"not run"`` and differs from the
committed one). The results (max |ours - ACT| per quantity) are in ``*.expected.json``.

Files written to tests/data/policy/
-----------------------------------
Case ``small`` ("parity-small": the schema's model, shrunk so the files stay small; 1.21 MB in
total: init 379 KB, expected 776 KB, batch 15 KB, expected.json 43 KB, config 0.4 KB):
* ``small.config.json``: the schema's configuration keys + ``dropout`` + ``"preset": "parity-small"``.
* ``small.init.safetensors``: the initial ``Policy.state_dict()`` (all parameters and the
  ``model.pos_table`` buffer), f32; init below ("Initialisation").
* ``small.batch.safetensors``: ``features`` (B, K, C_in, h, w) f32, ``qpos`` (B, S) f32,
  ``actions`` (B, Q, A) f32, ``is_pad`` (B, Q) **uint8** 0/1 (1 = padded), ``eps`` (20, B, L) f32:
  ``eps[t]`` is the noise of optimizer step t (``eps[0]`` for the step-0 outputs).
* ``small.expected.safetensors`` (f32):
  - step 0 (initial weights, ``eps[0]``, train mode, dropout 0): ``a_hat`` (B, Q, A),
    ``is_pad_hat`` (B, Q, 1), ``mu`` (B, L), ``logvar`` (B, L); the loss terms ``l1``, ``kl``,
    ``eef``, ``loss`` each of **shape [1]** (not 0-d);
  - ``a_hat_infer`` (B, Q, A): the inference path (``actions`` = None, z = 0, eval mode) with
    the initial weights;
  - ``grad.<name>`` (e.g. ``grad.model.action_head.weight``) for every parameter whose ``.grad``
    is not None after ``loss.backward()`` at step 0 (all but ``model.is_pad_head.*``; decoder
    layers 2.. are present with all-zero gradients);
  - ``losses`` (20,): the total loss at step t = 0..19, before that step's update, on the same
    batch with ``eps[t]``; ``final.<name>``: every parameter after the 20th update of
    ``torch.optim.AdamW(lr=1e-4, betas=(0.9, 0.999), eps=1e-8, weight_decay=1e-4)``
    (``zero_grad(set_to_none=True)`` each step, so ``is_pad_head`` has no grad and is never
    updated or decayed; the zero-grad decoder layers are still decayed).
* ``small.expected.json``: config, the safetensors key lists, parameter names and shapes,
  which parameters have no grad, conventions, versions, the ACT cross-check results.

Case ``resnet1`` (the ``parity-small`` trunk on ACT's trainable ResNet-18, 64x96 pixels -> 2x3 grid;
``resnet1.expected.json`` only, 130 KB): torchvision's ``resnet18(weights=None,
norm_layer=FrozenBatchNorm2d)`` through ``IntermediateLayerGetter({"layer4": "0"})`` as DETR/ACT
build it, conv1/bn1/layer1 ``requires_grad_(False)``; the schema's ``pattern`` init (backbone
k = 2000 + index among its sorted state_dict names; convolutions 1/sqrt(fan_in): with Kaiming's
2/fan_in the residual blocks grow the activations to ~500 and torch's own f32 gradients are then
1e-3 off its f64 ones; at 1/sqrt(fan_in) they agree to 1.9e-6); pixels pattern key 1000 (2, 2, 3,
64, 96), qpos/actions/eps 1001-1003, sample 1 padded in its last 2 steps; ACT's two AdamW groups
(backbone at lr_backbone 1e-5). The JSON holds layer4's camera-0 map (sum, samples), the step-0
loss terms and outputs, per parameter the hat1 gradient fields and the samples after one step, and
the total loss before each of 5 steps.

Case ``hat1`` (the schema's full ``hat`` preset, dropout 0; weights NOT committed):
* ``hat1.expected.json`` only (246 KB). Weights: the schema's ``pattern`` init (below). Batch B = 2 by the
  same formula: element i (row-major) of the tensor with key k is
  ``scale*(2*((i*2654435761 + (k+1)*40503) % 65536)/65536 - 1)``, scale 1.0, with k = 1000
  ``features`` (2, 2, 768, 16, 22), 1001 ``qpos`` (2, 128), 1002 ``actions`` (2, 100, 128),
  1003 ``eps`` (2, 32); ``is_pad``: sample 0 none, sample 1 its last 30 steps. One forward +
  backward in train mode, then ONE AdamW step (same hyper-parameters). The JSON holds the four
  loss terms (JSON numbers: the f32 values, printed as the shortest f64 repr, which round-trips
  exactly), for ``a_hat`` its f64 sum and ``samples``, for every parameter (sorted names)
  ``grad_sum`` (f64 sum of the f32 gradient), ``grad_l2`` (sqrt of the f64 sum of squares),
  ``grad_samples`` and, after the step, ``param_samples``; ``null`` gradient fields for the
  parameters without a gradient (``model.is_pad_head.*``; their ``param_samples`` are the
  unchanged pattern values). Samples: 8 values at flat row-major indices
  ``(j*2654435761 + 12345) % N``, j = 0..7, N = numel of that tensor (listed as ``sample_index``).
  The forward+backward wall time is printed (not stored, so reruns stay byte-identical): 1.4-2.5 s
  (one outlier 7.7 s) on the shared 2-core CPU VM the committed file was made on (torch 2.15.0,
  2 threads). Each parameter also gets ``grad_max_abs`` and ``param_samples_stable`` (see the
  note on noise-driven elements below).
  ``--dump DIR`` also writes ``hat1.init.safetensors``, ``hat1.batch.safetensors`` there.

Cross-check results (committed JSONs, ``act_crosscheck``): small, 20 AdamW steps, both camera_pos
modes: forward outputs <= 6e-7, loss <= 3.9e-6 (loss 25.8), gradients <= 1.5e-5 absolute /
6.6e-7 relative to each tensor's max, parameters after 20 steps <= 1.2e-6 (outside the
noise-driven elements). hat1 (full size): a_hat <= 1.5e-6 (a_hat_infer 2.4e-6), mu/logvar 7e-7,
loss 9.2e-5 at 492.3, gradients 1.1e-5 relative to the tensor max.

Noise-driven elements: every attention key bias (``in_proj_bias[D:2D]``) and decoder layer 0's
self-attention q/k (``in_proj_weight[0:2D]``, ``in_proj_bias[0:2D]``) have exactly zero gradient in
exact arithmetic (softmax shift invariance; decoder layer 0's target is zero so its values are
all ``b_v``). Their computed gradients are rounding noise that AdamW normalises to ~lr-sized
updates, so their trained values are implementation-dependent (ours vs ACT after 20 steps: up to
1.1e-3). The JSONs list them (``noise_driven``) with tolerance hints.

Conventions (all from the schema; choices where it is silent are marked CHOICE)
-------------------------------------------------------------------------------
* Post-norm layers, ReLU, LayerNorm eps 1e-5, ``nn.MultiheadAttention`` (``batch_first=True``,
  called with ``need_weights=False``; scaling 1/sqrt(D/H); key padding -> -inf).
* CVAE encoder tokens ``[cls, joint_proj(qpos), action_proj(actions)]``, position ``pos_table``
  ((1, Q+2, D): ``p / 10000**(2*(j//2)/D)``, sin on even j, cos on odd j, computed in f64 with
  numpy, cast to f32), key padding ``[F, F, is_pad]``; token 0 -> ``latent_proj`` -> mu = first L,
  logvar = last L; ``z = mu + exp(logvar/2)*eps``; inference z = 0.
* Image tokens: camera k's map through the shared ``input_proj`` (1x1 conv); DETR sine position
  (``num_pos_feats = D/2``, temperature 10000, normalize, scale 2*pi) computed in f32 torch ops in
  DETR's order (``y = cumsum(ones)``; ``y / (y_last + 1e-6) * 2*pi``;
  ``dim_t = 10000 ** (2*(j//2)/(D/2))`` in f32; ``stack(sin(even), cos(odd)).flatten``;
  ``[pos_y, pos_x]``); ``camera_pos = hat``: ``pos_k = pos/2 + k - 0.5`` on the embedding values.
  Maps concatenated along width, flattened row-major: token ``i*K*w + (k*w + j)``.
* Transformer source ``[latent_out_proj(z), input_proj_robot_state(qpos), image tokens]``, pos
  ``[additional_pos_embed.weight, image pos]``; target zeros, query pos ``query_embed.weight``;
  every decoder layer's output goes through ``transformer.decoder.norm`` and the outputs are
  stacked (as ACT's ``return_intermediate``); ``first`` takes ``stack[0]``, ``last`` ``stack[-1]``.
  Because the stack is indexed, decoder layers 2.. get zero (not None) gradients under ``first``.
* Loss: ``l1_elem = |actions - a_hat| * ~is_pad``; ``l1 = mean(l1_elem)`` over B*Q*A;
  ``kl = mean_b sum_l -0.5*(1 + logvar - mu^2 - exp(logvar))``;
  ``eef = mean(l1_elem[..., 80:89]) + mean(l1_elem[..., 30:39])`` for A = 128
  (``6:15`` and ``15:24`` for A = 54); ``loss = l1 + kl_weight*kl + eef_weight*eef``.
* Initialisation (``small``): ``torch.manual_seed(0)``, then the modules are constructed in this
  file's order with PyTorch's defaults (Linear/Conv2d weight and bias U(+-1/sqrt(fan_in)),
  Embedding N(0, 1), LayerNorm (1, 0); CHOICE (the schema says "Linear defaults" only):
  ``nn.MultiheadAttention``'s own defaults, i.e. ``in_proj_weight`` Xavier-uniform and
  ``in_proj_bias`` = ``out_proj.bias`` = 0, as in ACT), then every ``transformer.*`` parameter
  with >= 2 dims Xavier-uniform (DETR's ``_reset_parameters``; the CVAE encoder is not reset).
  The Rust side cannot reproduce torch's RNG: it loads ``small.init.safetensors``.
* ``pattern`` init (``hat1``): parameters (not the ``pos_table`` buffer) in sorted full-name
  order (Python ``sorted``, i.e. byte order of ``model.``-prefixed names), k = index in that
  list, counting every parameter including the LayerNorm ones (CHOICE: the schema's "k = 0, 1, ..."
  does not say whether LayerNorm parameters take an index; they do here). LayerNorm parameters
  (a name containing ``.norm`` + digit, or ``.norm.``): weight 1, bias 0. Others: element i of n
  = ``scale*(2*m/65536 - 1)``, ``m = (i*2654435761 + (k+1)*40503) % 65536`` in exact integers,
  ``scale = 1/sqrt(fan_in)`` (f64; fan_in = product of all dims but the first; 1-D: n), the
  product in f64, then cast to f32. ``pos_table`` from its formula.
* Determinism: ``torch.manual_seed(0)``, one ``torch.Generator().manual_seed(0)`` for the small
  batch (draw order: features, qpos, actions, eps), ``torch.set_num_threads(2)``,
  ``torch.use_deterministic_algorithms(True)``; no timestamps written.
"""

from __future__ import annotations

import argparse
import ast
import hashlib
import json
import math
import platform
import re
import resource
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from safetensors.torch import load_file, save_file
from torch import nn

REPO = Path(__file__).resolve().parent.parent
DEFAULT_OUT = REPO / "tests" / "data" / "policy"
DEFAULT_ACT_DIR = Path("/tmp/act_ref/raw")
SEED = 0
N_STEPS = 20
ADAMW = dict(lr=1e-4, betas=(0.9, 0.999), eps=1e-8, weight_decay=1e-4)
PATTERN_MUL = 2654435761
PATTERN_ADD = 40503
SAMPLE_ADD = 12345
CHECK_TOL = 1e-5

# ----------------------------------------------------------------------------------------------
# configuration

CONFIG_KEYS = [
    "hidden_dim", "nheads", "enc_layers", "cvae_enc_layers", "dec_layers", "dim_feedforward",
    "dropout", "latent_dim", "chunk", "state_dim", "action_dim", "decoder_output",
    "feature_strategy", "feature_dim", "grid", "cameras", "camera_pos", "kl_weight", "eef_weight",
]
# Optional keys (absent = DINOv2 features outside the model).
BACKBONE_KEYS = ["backbone", "image_size"]
BACKBONE_PREFIX = "model.backbones.0.0.body."
LR_BACKBONE = 1e-5

_HAT = dict(
    hidden_dim=512, nheads=8, enc_layers=4, cvae_enc_layers=4, dec_layers=7, dim_feedforward=3200,
    dropout=0.1, latent_dim=32, chunk=100, state_dim=128, action_dim=128, decoder_output="first",
    feature_strategy="linear", feature_dim=384, grid=[16, 22], cameras=2, camera_pos="hat",
    kl_weight=10.0, eef_weight=2.0,
)
PRESETS = {
    "hat": dict(_HAT),
    "act": dict(_HAT, feature_strategy="ACT_linear"),
    "small": dict(
        _HAT, hidden_dim=64, nheads=4, enc_layers=2, cvae_enc_layers=2, dec_layers=2,
        dim_feedforward=256, chunk=20, feature_strategy="ACT_linear", grid=[8, 11],
    ),
    "parity-small": dict(
        _HAT, hidden_dim=32, nheads=2, enc_layers=2, cvae_enc_layers=2, dec_layers=3,
        dim_feedforward=64, dropout=0.0, latent_dim=8, chunk=6, feature_strategy="linear",
        feature_dim=8, grid=[2, 3], cameras=2,
    ),
}
# The parity-small trunk on ACT's trainable ResNet-18: 64x96 pixels -> a 2x3 grid of 512 channels.
PRESETS["parity-resnet"] = dict(
    PRESETS["parity-small"], feature_strategy="ACT_linear", feature_dim=512, backbone="resnet18",
    image_size=[64, 96],
)
STRATEGY_MULT = {"ACT_linear": 1, "linear": 2, "linear4": 8}
EEF_SLICES = {128: ((80, 89), (30, 39)), 54: ((6, 15), (15, 24))}


def c_in(cfg: dict) -> int:
    return STRATEGY_MULT[cfg["feature_strategy"]] * int(cfg["feature_dim"])


def config_from_json(d: dict) -> dict:
    # A checkpoint's config.json (hp.policy/1) nests the model's configuration.
    if "model" in d and isinstance(d["model"], dict):
        d = d["model"]
    missing = [k for k in CONFIG_KEYS if k not in d and k != "dropout"]
    if missing:
        raise SystemExit(f"config.json lacks {missing}")
    cfg = {k: d[k] for k in CONFIG_KEYS + BACKBONE_KEYS if k in d}
    cfg.setdefault("dropout", 0.1)
    cfg.setdefault("backbone", "dinov2")
    if cfg["backbone"] not in ("dinov2", "resnet18"):
        raise SystemExit(f"backbone {cfg['backbone']!r}")
    if cfg["decoder_output"] not in ("first", "last"):
        raise SystemExit(f"decoder_output {cfg['decoder_output']!r}")
    if cfg["camera_pos"] not in ("hat", "act"):
        raise SystemExit(f"camera_pos {cfg['camera_pos']!r}")
    if cfg["feature_strategy"] not in STRATEGY_MULT:
        raise SystemExit(f"feature_strategy {cfg['feature_strategy']!r}")
    return cfg


# ----------------------------------------------------------------------------------------------
# position embeddings


def sinusoid_table(n_position: int, d: int) -> torch.Tensor:
    """(1, n_position, d): angle(p, j) = p / 10000^(2*(j//2)/d); sin even j, cos odd j (f64 -> f32)."""
    p = np.arange(n_position, dtype=np.float64)[:, None]
    j = np.arange(d)[None, :]
    angle = p / np.power(10000.0, 2 * (j // 2) / d)
    table = np.where(j % 2 == 0, np.sin(angle), np.cos(angle))
    return torch.from_numpy(table.astype(np.float32))[None]


def sine_position_embedding(h: int, w: int, d: int) -> torch.Tensor:
    """DETR PositionEmbeddingSine(d/2, temperature 10000, normalize=True, scale 2*pi), (d, h, w), f32."""
    npf = d // 2
    scale = 2 * math.pi
    ones = torch.ones(h, w)
    y = ones.cumsum(0, dtype=torch.float32)  # 1-based row index
    x = ones.cumsum(1, dtype=torch.float32)  # 1-based column index
    y = y / (y[-1:, :] + 1e-6) * scale
    x = x / (x[:, -1:] + 1e-6) * scale
    dim_t = torch.arange(npf, dtype=torch.float32)
    dim_t = 10000 ** (2 * (dim_t // 2) / npf)

    def interleave(v: torch.Tensor) -> torch.Tensor:  # (h, w, npf) -> sin on even, cos on odd
        return torch.stack((v[..., 0::2].sin(), v[..., 1::2].cos()), dim=-1).flatten(-2)

    pos_y = interleave(y[..., None] / dim_t)
    pos_x = interleave(x[..., None] / dim_t)
    return torch.cat((pos_y, pos_x), dim=-1).permute(2, 0, 1).contiguous()


def camera_position(pos: torch.Tensor, k: int, mode: str) -> torch.Tensor:
    if mode == "hat":
        return pos / 2 + k - 0.5
    return pos


# ----------------------------------------------------------------------------------------------
# model


class EncoderLayer(nn.Module):
    def __init__(self, d: int, heads: int, ff: int, dropout: float):
        super().__init__()
        self.self_attn = nn.MultiheadAttention(d, heads, dropout=dropout, batch_first=True)
        self.linear1 = nn.Linear(d, ff)
        self.dropout = nn.Dropout(dropout)
        self.linear2 = nn.Linear(ff, d)
        self.norm1 = nn.LayerNorm(d)
        self.norm2 = nn.LayerNorm(d)
        self.dropout1 = nn.Dropout(dropout)
        self.dropout2 = nn.Dropout(dropout)

    def forward(self, x, pos, key_padding_mask=None):
        qk = x + pos
        a = self.self_attn(qk, qk, x, key_padding_mask=key_padding_mask, need_weights=False)[0]
        x = self.norm1(x + self.dropout1(a))
        f = self.linear2(self.dropout(F.relu(self.linear1(x))))
        return self.norm2(x + self.dropout2(f))


class DecoderLayer(nn.Module):
    def __init__(self, d: int, heads: int, ff: int, dropout: float):
        super().__init__()
        self.self_attn = nn.MultiheadAttention(d, heads, dropout=dropout, batch_first=True)
        self.multihead_attn = nn.MultiheadAttention(d, heads, dropout=dropout, batch_first=True)
        self.linear1 = nn.Linear(d, ff)
        self.dropout = nn.Dropout(dropout)
        self.linear2 = nn.Linear(ff, d)
        self.norm1 = nn.LayerNorm(d)
        self.norm2 = nn.LayerNorm(d)
        self.norm3 = nn.LayerNorm(d)
        self.dropout1 = nn.Dropout(dropout)
        self.dropout2 = nn.Dropout(dropout)
        self.dropout3 = nn.Dropout(dropout)

    def forward(self, t, memory, pos, query_pos):
        qk = t + query_pos
        a = self.self_attn(qk, qk, t, need_weights=False)[0]
        t = self.norm1(t + self.dropout1(a))
        a = self.multihead_attn(t + query_pos, memory + pos, memory, need_weights=False)[0]
        t = self.norm2(t + self.dropout2(a))
        f = self.linear2(self.dropout(F.relu(self.linear1(t))))
        return self.norm3(t + self.dropout3(f))


class Encoder(nn.Module):
    def __init__(self, n: int, d: int, heads: int, ff: int, dropout: float):
        super().__init__()
        self.layers = nn.ModuleList(EncoderLayer(d, heads, ff, dropout) for _ in range(n))

    def forward(self, x, pos, key_padding_mask=None):
        for layer in self.layers:
            x = layer(x, pos, key_padding_mask)
        return x  # no final norm (post-norm)


class Decoder(nn.Module):
    def __init__(self, n: int, d: int, heads: int, ff: int, dropout: float):
        super().__init__()
        self.layers = nn.ModuleList(DecoderLayer(d, heads, ff, dropout) for _ in range(n))
        self.norm = nn.LayerNorm(d)

    def forward(self, t, memory, pos, query_pos):
        outs = []
        for layer in self.layers:
            t = layer(t, memory, pos, query_pos)
            outs.append(self.norm(t))
        return torch.stack(outs)  # (n_layers, B, Q, D)


class Transformer(nn.Module):
    def __init__(self, cfg: dict):
        super().__init__()
        d, h, ff, p = cfg["hidden_dim"], cfg["nheads"], cfg["dim_feedforward"], cfg["dropout"]
        self.encoder = Encoder(cfg["enc_layers"], d, h, ff, p)
        self.decoder = Decoder(cfg["dec_layers"], d, h, ff, p)
        for prm in self.parameters():  # DETR's _reset_parameters
            if prm.dim() > 1:
                nn.init.xavier_uniform_(prm)


class ResnetBody(nn.Module):
    """DETR's ``Backbone``: torchvision's resnet18 with ``FrozenBatchNorm2d`` up to layer4
    (``IntermediateLayerGetter``, return ``{"layer4": "0"}``); conv1 and layer1 frozen."""

    def __init__(self):
        super().__init__()
        from torchvision.models import resnet18
        from torchvision.models._utils import IntermediateLayerGetter
        from torchvision.ops.misc import FrozenBatchNorm2d

        net = resnet18(weights=None, norm_layer=FrozenBatchNorm2d)
        for name, prm in net.named_parameters():
            if "layer2" not in name and "layer3" not in name and "layer4" not in name:
                prm.requires_grad_(False)
        self.body = IntermediateLayerGetter(net, return_layers={"layer4": "0"})

    def forward(self, x):
        return self.body(x)["0"]


class DetrVae(nn.Module):
    def __init__(self, cfg: dict):
        super().__init__()
        if cfg.get("backbone", "dinov2") == "resnet18":
            # ACT: backbones = ModuleList([Joiner(Backbone, PositionEmbedding)]), one shared.
            self.backbones = nn.ModuleList([nn.ModuleList([ResnetBody()])])
        d, q = cfg["hidden_dim"], cfg["chunk"]
        s, a, lat = cfg["state_dim"], cfg["action_dim"], cfg["latent_dim"]
        self.cfg = dict(cfg)
        self.transformer = Transformer(cfg)
        self.encoder = Encoder(
            cfg["cvae_enc_layers"], d, cfg["nheads"], cfg["dim_feedforward"], cfg["dropout"]
        )
        self.action_head = nn.Linear(d, a)
        self.is_pad_head = nn.Linear(d, 1)
        self.query_embed = nn.Embedding(q, d)
        self.input_proj = nn.Conv2d(c_in(cfg), d, kernel_size=1)
        self.input_proj_robot_state = nn.Linear(s, d)
        self.cls_embed = nn.Embedding(1, d)
        self.encoder_action_proj = nn.Linear(a, d)
        self.encoder_joint_proj = nn.Linear(s, d)
        self.latent_proj = nn.Linear(d, 2 * lat)
        self.register_buffer("pos_table", sinusoid_table(q + 2, d))
        self.latent_out_proj = nn.Linear(lat, d)
        self.additional_pos_embed = nn.Embedding(2, d)

    def image_tokens(self, features: torch.Tensor):
        if hasattr(self, "backbones"):  # pixels (B, K, 3, H, W) through the shared ResNet
            features = torch.stack([self.backbones[0][0](features[:, i]) for i in range(features.shape[1])], 1)
        b, k, _, h, w = features.shape
        assert k == self.cfg["cameras"] and [h, w] == list(self.cfg["grid"]), features.shape
        base = sine_position_embedding(h, w, self.cfg["hidden_dim"]).to(features.device)
        maps = [self.input_proj(features[:, i]) for i in range(k)]  # (B, D, h, w) each
        poss = [camera_position(base, i, self.cfg["camera_pos"]) for i in range(k)]
        src = torch.cat(maps, dim=3).flatten(2).transpose(1, 2)  # (B, h*K*w, D)
        pos = torch.cat(poss, dim=2).flatten(1).transpose(0, 1)  # (h*K*w, D)
        return src, pos

    def forward(self, features, qpos, actions=None, is_pad=None, eps=None):
        b = qpos.shape[0]
        lat = self.cfg["latent_dim"]
        if actions is not None:
            if is_pad is None:
                is_pad = torch.zeros(actions.shape[:2], dtype=torch.bool, device=qpos.device)
            tokens = torch.cat(
                [
                    self.cls_embed.weight[None].expand(b, -1, -1),
                    self.encoder_joint_proj(qpos)[:, None],
                    self.encoder_action_proj(actions),
                ],
                dim=1,
            )
            mask = torch.cat([torch.zeros(b, 2, dtype=torch.bool, device=qpos.device), is_pad], 1)
            enc = self.encoder(tokens, self.pos_table, mask)
            info = self.latent_proj(enc[:, 0])
            mu, logvar = info[:, :lat], info[:, lat:]
            if eps is None:
                eps = torch.randn_like(mu)
            z = mu + torch.exp(logvar / 2) * eps
        else:
            mu = logvar = None
            z = torch.zeros(b, lat, dtype=qpos.dtype, device=qpos.device)
        img, img_pos = self.image_tokens(features)
        src = torch.cat([self.latent_out_proj(z)[:, None], self.input_proj_robot_state(qpos)[:, None], img], 1)
        pos = torch.cat([self.additional_pos_embed.weight, img_pos], 0)[None]
        memory = self.transformer.encoder(src, pos)
        query_pos = self.query_embed.weight[None]
        tgt = torch.zeros(b, *self.query_embed.weight.shape, dtype=src.dtype, device=src.device)
        stack = self.transformer.decoder(tgt, memory, pos, query_pos)
        hs = stack[0] if self.cfg["decoder_output"] == "first" else stack[-1]
        return self.action_head(hs), self.is_pad_head(hs), (mu, logvar)


class Policy(nn.Module):
    def __init__(self, cfg: dict):
        super().__init__()
        self.cfg = dict(cfg)
        self.model = DetrVae(cfg)

    def forward(self, features, qpos, actions=None, is_pad=None, eps=None):
        return self.model(features, qpos, actions, is_pad, eps)


def loss_terms(cfg: dict, actions, a_hat, is_pad, mu, logvar):
    """Returns (l1, kl, eef, total), 0-d tensors."""
    l1_elem = (actions - a_hat).abs() * (~is_pad)[..., None]
    l1 = l1_elem.mean()
    kl = (-0.5 * (1 + logvar - mu.pow(2) - logvar.exp())).sum(1).mean(0)
    (l0, l1e), (r0, r1e) = EEF_SLICES[actions.shape[-1]]
    eef = l1_elem[..., l0:l1e].mean() + l1_elem[..., r0:r1e].mean()
    total = l1 + cfg["kl_weight"] * kl + cfg["eef_weight"] * eef
    return l1, kl, eef, total


def build_policy(cfg: dict, seed: int = SEED) -> Policy:
    torch.manual_seed(seed)
    return Policy(cfg).float()


def param_names(policy: nn.Module) -> list[str]:
    return [n for n, _ in policy.named_parameters()]


# ----------------------------------------------------------------------------------------------
# pattern init


LN_RE = re.compile(r"\.norm(\d|\.)")


def pattern_values(shape, k: int, scale: float) -> torch.Tensor:
    n = int(np.prod(shape)) if len(shape) else 1
    i = np.arange(n, dtype=np.int64)
    m = (i * PATTERN_MUL + (k + 1) * PATTERN_ADD) % 65536  # exact: < 2^63 for n < 3.4e9
    v = scale * (2.0 * m.astype(np.float64) / 65536.0 - 1.0)
    return torch.from_numpy(v.astype(np.float32).reshape(shape))


def fan_in(shape) -> int:
    return int(np.prod(shape[1:])) if len(shape) > 1 else int(shape[0])


BN_SUFFIXES = (".weight", ".bias", ".running_mean", ".running_var")


def is_backbone_bn(name: str) -> bool:
    return (name.startswith(BACKBONE_PREFIX) and name.endswith(BN_SUFFIXES)
            and not name.endswith(("conv1.weight", "conv2.weight", "downsample.0.weight")))


def pattern_init(policy: Policy) -> None:
    params = {n: p for n, p in policy.named_parameters() if not n.startswith(BACKBONE_PREFIX)}
    backbone = {n: t for n, t in policy.state_dict(keep_vars=True).items() if n.startswith(BACKBONE_PREFIX)}
    with torch.no_grad():
        # Backbone: k = 2000 + index among its sorted names (parameters and batch-norm buffers);
        # convolutions scale 1/sqrt(fan_in) as the trunk; batch norm weight 1 + p(0.25), bias and
        # running_mean p(0.1), running_var 1 + p(0.5) (f32 additions).
        for j, name in enumerate(sorted(backbone)):
            t, k, shape = backbone[name], 2000 + j, tuple(backbone[name].shape)
            if is_backbone_bn(name):
                if name.endswith(".running_var"):
                    v = pattern_values(shape, k, 0.5) + 1.0
                elif name.endswith(".weight"):
                    v = pattern_values(shape, k, 0.25) + 1.0
                else:
                    v = pattern_values(shape, k, 0.1)
            else:
                v = pattern_values(shape, k, 1.0 / math.sqrt(fan_in(shape)))
            t.copy_(v)
        for k, name in enumerate(sorted(params)):
            p = params[name]
            if LN_RE.search(name):
                p.fill_(1.0 if name.endswith(".weight") else 0.0)
            else:
                p.copy_(pattern_values(tuple(p.shape), k, 1.0 / math.sqrt(fan_in(tuple(p.shape)))))


STABLE_REL = 1e-5


def sample_stability(name: str, prm: torch.Tensor, d: int, grad_max_abs) -> list[bool]:
    """Per sampled element: is its first AdamW update reproducible across implementations?

    The first Adam step moves an element by ~lr*g/(|g| + 1e-8), i.e. by ~lr*sign(g): where the
    gradient is pure rounding noise its sign is not determined. Unstable: a noise-driven slice
    (noise_driven_mask) or |g| <= STABLE_REL * max|g| of that tensor (an all-zero gradient, as in
    decoder layers 2.. under ``first``, gives an exactly zero Adam update and is stable).
    """
    idx = sample_index(prm.numel())
    if prm.grad is None or not grad_max_abs:
        return [True] * len(idx)
    g = prm.grad.reshape(-1)
    m = noise_driven_mask(name, tuple(prm.shape), d)
    m = m.reshape(-1) if m is not None else None
    return [not ((m is not None and bool(m[i]))
                 or (grad_max_abs > 0 and abs(float(g[i])) <= STABLE_REL * grad_max_abs))
            for i in idx]


def sample_index(n: int) -> list[int]:
    return [(j * PATTERN_MUL + SAMPLE_ADD) % n for j in range(8)]


def samples(t: torch.Tensor) -> list[float]:
    flat = t.detach().reshape(-1)
    return [float(flat[i]) for i in sample_index(flat.numel())]


# ----------------------------------------------------------------------------------------------
# the public ACT code, for the cross-check

ACT_FILES = {
    "detr/models/detr_vae.py": "20fc6e990698534b89a41c2c85f54b7ff4b0c280",
    "detr/models/transformer.py": "433dfd53aa0390bdbada65bd63a9c379ba6ad76c",
    "detr/models/position_encoding.py": "496ae52589cb15d229b9415a8d51492435237d7c",
    "policy.py": "433dfd53aa0390bdbada65bd63a9c379ba6ad76c",
}
ACT_PATCHES = [
    (
        "addition_input = torch.stack([latent_input, proprio_input, speed_input], axis=0)",
        "addition_input = torch.stack([latent_input, proprio_input], axis=0)",
    ),
    ("assert src.shape[0] == 303", "pass  # assert src.shape[0] == 303 (removed)"),
]
ACT_L1_SRC = [
    "all_l1 = F.l1_loss(actions, a_hat, reduction='none')",
    "l1 = (all_l1 * ~is_pad.unsqueeze(-1)).mean()",
]
_ACT_CACHE: dict = {}


def load_act(act_dir: Path):
    """Import the public ACT modules from a throw-away package (stubs + minimal patches)."""
    if "mods" in _ACT_CACHE:
        return _ACT_CACHE["mods"]
    import importlib

    for rel in ACT_FILES:
        if not (act_dir / rel).is_file():
            raise SystemExit(
                f"ACT cross-check: {act_dir / rel} missing (verbatim copy of tonyzhaozh/act {rel} "
                f"at {ACT_FILES[rel]}); pass --act-dir or --skip-act"
            )
    tmp = Path(tempfile.mkdtemp(prefix="act_pkg_"))
    (tmp / "detr" / "models").mkdir(parents=True)
    (tmp / "util").mkdir()
    (tmp / "IPython").mkdir()
    (tmp / "detr" / "__init__.py").write_text("")
    (tmp / "detr" / "models" / "__init__.py").write_text("")
    (tmp / "detr" / "models" / "backbone.py").write_text(
        "def build_backbone(args):\n    raise NotImplementedError('stub')\n"
    )
    (tmp / "util" / "__init__.py").write_text("")
    (tmp / "util" / "misc.py").write_text("class NestedTensor:\n    pass\n")
    (tmp / "IPython" / "__init__.py").write_text("def embed(*args, **kwargs):\n    pass\n")
    info = {"files": {}, "patches_applied": []}
    for rel in ("detr/models/detr_vae.py", "detr/models/transformer.py", "detr/models/position_encoding.py"):
        text = (act_dir / rel).read_text()
        info["files"][rel] = {"commit": ACT_FILES[rel], "sha256": hashlib.sha256(text.encode()).hexdigest()}
        if rel.endswith("transformer.py"):
            for old, new in ACT_PATCHES:
                if old in text:
                    text = text.replace(old, new)
                    info["patches_applied"].append(f"{rel}: {old!r} -> {new!r}")
        (tmp / rel).write_text(text)
    pol = (act_dir / "policy.py").read_text()
    info["files"]["policy.py"] = {"commit": ACT_FILES["policy.py"], "sha256": hashlib.sha256(pol.encode()).hexdigest()}
    for line in ACT_L1_SRC:
        assert line in pol, f"policy.py no longer contains {line!r}"
    fn = next(n for n in ast.parse(pol).body if isinstance(n, ast.FunctionDef) and n.name == "kl_divergence")
    ns: dict = {"torch": torch}
    exec(compile(ast.Module(body=[fn], type_ignores=[]), "act_policy_kl_divergence", "exec"), ns)
    sys.path.insert(0, str(tmp))
    try:
        detr_vae = importlib.import_module("detr.models.detr_vae")
        transformer = importlib.import_module("detr.models.transformer")
        position_encoding = importlib.import_module("detr.models.position_encoding")
    finally:
        sys.path.remove(str(tmp))
    mods = dict(detr_vae=detr_vae, transformer=transformer, pe=position_encoding,
                kl_divergence=ns["kl_divergence"], info=info)
    _ACT_CACHE["mods"] = mods
    return mods


class _StubBackbone(nn.Module):
    def __init__(self, pe_cls, num_channels: int, hidden_dim: int, cam_id: int, camera_pos: str):
        super().__init__()
        self.num_channels = num_channels
        self.pe = pe_cls(hidden_dim // 2, normalize=True)
        self.cam_id = cam_id
        self.camera_pos = camera_pos

    def forward(self, x):
        pos = self.pe(x).to(x.dtype)
        if self.camera_pos == "hat":
            pos = pos / 2 + self.cam_id - 0.5
        return [x], [pos]


def build_act(cfg: dict, act):
    T = act["transformer"]
    ns = argparse.Namespace(
        hidden_dim=cfg["hidden_dim"], dropout=cfg["dropout"], nheads=cfg["nheads"],
        dim_feedforward=cfg["dim_feedforward"], enc_layers=cfg["cvae_enc_layers"], pre_norm=False,
    )
    transformer = T.Transformer(
        d_model=cfg["hidden_dim"], nhead=cfg["nheads"], num_encoder_layers=cfg["enc_layers"],
        num_decoder_layers=cfg["dec_layers"], dim_feedforward=cfg["dim_feedforward"],
        dropout=cfg["dropout"], normalize_before=False, return_intermediate_dec=True,
    )
    encoder = act["detr_vae"].build_encoder(ns)
    backbones = [
        _StubBackbone(act["pe"].PositionEmbeddingSine, c_in(cfg), cfg["hidden_dim"], k, cfg["camera_pos"])
        for k in range(cfg["cameras"])
    ]
    m = act["detr_vae"].DETRVAE(
        backbones, transformer, encoder, latent_dim=cfg["latent_dim"], a_dim=cfg["action_dim"],
        state_dim=cfg["state_dim"], num_queries=cfg["chunk"],
        camera_names=[f"cam{k}" for k in range(cfg["cameras"])],
    )
    return m.float()


def act_forward(act, m, features, qpos, actions=None, is_pad=None, eps=None):
    """ACT DETRVAE forward (seq-first internally) with our eps for reparametrize."""
    orig = act["detr_vae"].reparametrize
    if eps is not None:
        act["detr_vae"].reparametrize = lambda mu, logvar: mu + logvar.div(2).exp() * eps
    try:
        return m(qpos, features, None, actions, is_pad)
    finally:
        act["detr_vae"].reparametrize = orig


def act_loss(act, cfg, actions, a_hat, is_pad, mu, logvar):
    total_kld, _, _ = act["kl_divergence"](mu, logvar)
    all_l1 = F.l1_loss(actions, a_hat, reduction="none")  # ACT policy.py, verbatim
    l1 = (all_l1 * ~is_pad.unsqueeze(-1)).mean()
    kl = total_kld[0]
    loss_act = l1 + kl * cfg["kl_weight"]
    (l0, l1e), (r0, r1e) = EEF_SLICES[actions.shape[-1]]
    l1_elem = all_l1 * ~is_pad.unsqueeze(-1)
    eef = l1_elem[..., l0:l1e].mean() + l1_elem[..., r0:r1e].mean()
    return l1, kl, eef, loss_act + cfg["eef_weight"] * eef


def _maxdiff(a, b) -> float:
    return float((a.detach().double() - b.detach().double()).abs().max())


def _reldiff(a, b) -> float:
    """max |a - b| / max |b| (0 when b is all zero and a == b)."""
    den = float(b.detach().double().abs().max())
    num = _maxdiff(a, b)
    return num / den if den > 0 else num


def noise_driven_slices(policy: nn.Module, d: int) -> dict[str, str]:
    out = {}
    for n, prm in policy.named_parameters():
        if n.endswith("in_proj_bias"):
            out[n] = f"[0:{2 * d}] (q and k bias)" if ".transformer.decoder.layers.0.self_attn." in n \
                else f"[{d}:{2 * d}] (k bias)"
        elif n.endswith("in_proj_weight") and ".transformer.decoder.layers.0.self_attn." in n:
            out[n] = f"rows [0:{2 * d}] (q and k)"
    return out


NOISE_NOTE = (
    "Elements listed in noise_driven have a gradient that is exactly zero in exact arithmetic "
    "(key biases: softmax is shift-invariant; decoder layer 0 self-attention q/k: its target input "
    "is zero, so all values equal b_v). Numerically their gradient is rounding noise (~1e-7 here), "
    "which AdamW normalises to updates of up to ~lr per step, so their trained values are not "
    "reproducible across implementations (ours vs ACT differ by up to ~lr*steps). Compare their "
    "gradients with an absolute tolerance only, and their trained values within 2*lr*steps."
)


def noise_driven_mask(name: str, shape, d: int) -> torch.Tensor | None:
    """Elements whose gradient is zero in exact arithmetic (so rounding noise drives Adam there).

    * every attention's key bias ``in_proj_bias[D:2D]``: it shifts all scores of a query by the
      same amount, and softmax is shift-invariant;
    * decoder layer 0 self-attention q and k (``in_proj_weight[0:2D]``, ``in_proj_bias[0:2D]``):
      its input target is all zeros, so every value is ``b_v`` and the output does not depend on
      the attention weights.
    """
    if not name.endswith(("in_proj_bias", "in_proj_weight")):
        return None
    m = torch.zeros(shape, dtype=torch.bool)
    if name.endswith("in_proj_bias"):
        m[d:2 * d] = True
    if ".transformer.decoder.layers.0.self_attn." in name:
        m[0:2 * d] = True
    return m if m.any() else None


def cross_check(cfg: dict, init_sd: dict, batch: dict, act_dir: Path, n_steps: int,
                sample_report: bool = False) -> dict:
    """Same weights/inputs/noise in ours and ACT's DETRVAE: compare outputs, loss, grads, AdamW steps."""
    act = load_act(act_dir)
    ours = Policy(cfg).float()
    ours.load_state_dict(init_sd, strict=True)
    theirs = build_act(cfg, act)
    theirs.load_state_dict({k[len("model."):]: v for k, v in init_sd.items()}, strict=True)
    ours.train()
    theirs.train()
    f, q, a, p, e = batch["features"], batch["qpos"], batch["actions"], batch["is_pad"], batch["eps"]
    eps_steps = e if e.dim() == 3 else e[None]
    res: dict = {"camera_pos": cfg["camera_pos"], "steps": n_steps}
    with torch.no_grad():
        ours.eval()
        theirs.eval()
        res["a_hat_infer"] = _maxdiff(ours(f, q)[0], act_forward(act, theirs, f, q)[0])
        ours.train()
        theirs.train()
    o_opt = torch.optim.AdamW(ours.parameters(), **ADAMW)
    t_opt = torch.optim.AdamW(theirs.parameters(), **ADAMW)
    tp = dict(theirs.named_parameters())
    worst_loss = 0.0
    for t in range(n_steps):
        o_opt.zero_grad(set_to_none=True)
        t_opt.zero_grad(set_to_none=True)
        oa, oi, (om, ol) = ours(f, q, a, p, eps_steps[t])
        ta, ti, (tm, tl) = act_forward(act, theirs, f, q, a, p, eps_steps[t])
        ot = loss_terms(cfg, a, oa, p, om, ol)
        tt = act_loss(act, cfg, a, ta, p, tm, tl)
        ot[3].backward()
        tt[3].backward()
        if t == 0:
            res.update(
                a_hat=_maxdiff(oa, ta), is_pad_hat=_maxdiff(oi, ti), mu=_maxdiff(om, tm),
                logvar=_maxdiff(ol, tl), l1=_maxdiff(ot[0], tt[0]), kl=_maxdiff(ot[1], tt[1]),
                eef=_maxdiff(ot[2], tt[2]), loss=_maxdiff(ot[3], tt[3]),
            )
            res["loss_value"] = float(tt[3].detach())
            g, grel, grel_name, gnoise, none_mismatch = 0.0, 0.0, None, 0.0, []
            for n, prm in ours.named_parameters():
                tg = tp[n[len("model."):]].grad
                if (prm.grad is None) != (tg is None):
                    none_mismatch.append(n)
                elif prm.grad is not None:
                    og, rg = prm.grad, tg
                    m = noise_driven_mask(n, tuple(prm.shape), cfg["hidden_dim"])
                    if m is not None:
                        gnoise = max(gnoise, float(og[m].abs().max()), float(rg[m].abs().max()))
                        og, rg = og[~m], rg[~m]
                    if og.numel():
                        g = max(g, _maxdiff(og, rg))
                        if _reldiff(og, rg) > grel:
                            grel, grel_name = _reldiff(og, rg), n
            res["grad"] = g
            res["grad_rel_per_param"] = grel
            res["grad_rel_per_param_worst"] = grel_name
            res["grad_noise_driven_max_abs"] = gnoise
            res["grad_none_mismatch"] = none_mismatch
            res["act_grad_none"] = sorted("model." + n for n, v in tp.items() if v.grad is None)
        worst_loss = max(worst_loss, _maxdiff(ot[3], tt[3]))
        o_opt.step()
        t_opt.step()
    res["loss_all_steps"] = worst_loss
    d = cfg["hidden_dim"]
    fin, fin_noise = 0.0, 0.0
    for n, prm in ours.named_parameters():
        diff = (prm.detach().double() - tp[n[len("model."):]].detach().double()).abs()
        m = noise_driven_mask(n, tuple(prm.shape), d)
        if m is not None:
            fin_noise = max(fin_noise, float(diff[m].max()))
            diff = diff[~m]
        if diff.numel():
            fin = max(fin, float(diff.max()))
    res["final_params"] = fin
    res["final_params_noise_driven"] = fin_noise
    if sample_report:  # the sampled elements of hat1.expected.json: ours vs ACT after the step(s)
        flips = []
        for n, prm in ours.named_parameters():
            tprm = tp[n[len("model."):]]
            for j, i in enumerate(sample_index(prm.numel())):
                o, r = float(prm.detach().reshape(-1)[i]), float(tprm.detach().reshape(-1)[i])
                if abs(o - r) > 1e-6:
                    flips.append({"name": n, "j": j, "index": i, "ours": o, "act": r})
        res["param_samples_differing_gt_1e-6"] = flips
    keys = ("a_hat_infer", "a_hat", "is_pad_hat", "mu", "logvar", "l1", "kl", "eef", "loss",
            "grad", "loss_all_steps", "final_params")
    res["max_abs_diff"] = max(res[k] for k in keys)
    res["max_abs_diff_over"] = list(keys)
    return res


# ----------------------------------------------------------------------------------------------
# fixtures


def setup_torch(threads: int = 2) -> None:
    torch.set_num_threads(threads)
    torch.use_deterministic_algorithms(True)


def write_json(path: Path, obj) -> None:
    path.write_text(json.dumps(obj, indent=2) + "\n")


def small_batch(cfg: dict, b: int = 3):
    g = torch.Generator().manual_seed(SEED)
    h, w = cfg["grid"]
    features = torch.randn(b, cfg["cameras"], c_in(cfg), h, w, generator=g)
    qpos = torch.randn(b, cfg["state_dim"], generator=g)
    actions = torch.randn(b, cfg["chunk"], cfg["action_dim"], generator=g)
    eps = torch.randn(N_STEPS, b, cfg["latent_dim"], generator=g)
    is_pad = torch.zeros(b, cfg["chunk"], dtype=torch.bool)
    is_pad[1, -2:] = True
    is_pad[2, -4:] = True
    return dict(features=features, qpos=qpos, actions=actions, is_pad=is_pad, eps=eps)


def case_small(out: Path, act_dir: Path, skip_act: bool) -> None:
    cfg = dict(PRESETS["parity-small"])
    policy = build_policy(cfg)
    init_sd = {k: v.detach().clone().contiguous() for k, v in policy.state_dict().items()}
    batch = small_batch(cfg)
    f, q, a, p, e = (batch[k] for k in ("features", "qpos", "actions", "is_pad", "eps"))
    exp: dict[str, torch.Tensor] = {}

    policy.eval()
    with torch.no_grad():
        exp["a_hat_infer"] = policy(f, q)[0].contiguous()
    policy.train()
    opt = torch.optim.AdamW(policy.parameters(), **ADAMW)
    losses = []
    no_grad: list[str] = []
    for t in range(N_STEPS):
        opt.zero_grad(set_to_none=True)
        a_hat, is_pad_hat, (mu, logvar) = policy(f, q, a, p, e[t])
        l1, kl, eef, total = loss_terms(cfg, a, a_hat, p, mu, logvar)
        total.backward()
        if t == 0:
            exp.update(a_hat=a_hat, is_pad_hat=is_pad_hat, mu=mu, logvar=logvar)
            for k, v in (("l1", l1), ("kl", kl), ("eef", eef), ("loss", total)):
                exp[k] = v.reshape(1)
            for n, prm in policy.named_parameters():
                if prm.grad is None:
                    no_grad.append(n)
                else:
                    exp[f"grad.{n}"] = prm.grad.clone()
        losses.append(total.detach().reshape(()))
        opt.step()
    exp["losses"] = torch.stack(losses)
    for n, prm in policy.named_parameters():
        exp[f"final.{n}"] = prm.detach().clone()
    exp = {k: v.detach().float().contiguous() for k, v in exp.items()}

    zero_grad = sorted(n for n in param_names(policy) if f"grad.{n}" in exp and not exp[f"grad.{n}"].any())
    if skip_act:
        xc = {"camera_pos=act": "not run", "camera_pos=hat": "not run"}
    else:
        xc = {
            "camera_pos=act": cross_check(dict(cfg, camera_pos="act"), init_sd, batch, act_dir, N_STEPS),
            "camera_pos=hat": cross_check(cfg, init_sd, batch, act_dir, N_STEPS),
        }
        xc["act_source"] = load_act(act_dir)["info"]

    batch_out = dict(batch)
    batch_out["is_pad"] = batch["is_pad"].to(torch.uint8)
    batch_out = {k: v.contiguous() for k, v in batch_out.items()}
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "small.config.json", dict({k: cfg[k] for k in CONFIG_KEYS}, preset="parity-small"))
    save_file(init_sd, str(out / "small.init.safetensors"))
    save_file(batch_out, str(out / "small.batch.safetensors"))
    save_file(exp, str(out / "small.expected.safetensors"))
    sd_shapes = {k: list(v.shape) for k, v in init_sd.items()}
    meta = {
        "schema": "hp.policy/1",
        "case": "small",
        "preset": "parity-small",
        "config": {k: cfg[k] for k in CONFIG_KEYS},
        "c_in": c_in(cfg),
        "batch": {"B": 3, "is_pad": "sample 0 none, sample 1 last 2 steps, sample 2 last 4 steps",
                  "is_pad_dtype": "uint8 (1 = padded)",
                  "shapes": {k: list(v.shape) for k, v in batch_out.items()},
                  "generator": "torch.Generator().manual_seed(0); torch.randn in order features, qpos, actions, eps"},
        "init": "torch.manual_seed(0); PyTorch module defaults (MultiheadAttention: in_proj_weight "
                "xavier_uniform, in_proj_bias = out_proj.bias = 0); then transformer.* params with "
                ">= 2 dims xavier_uniform_",
        "optimizer": dict(name="torch.optim.AdamW", lr=ADAMW["lr"], betas=list(ADAMW["betas"]),
                          eps=ADAMW["eps"], weight_decay=ADAMW["weight_decay"],
                          zero_grad="set_to_none=True", steps=N_STEPS),
        "loss_shape": "l1, kl, eef, loss: shape [1]; losses: shape [20] (loss at step t before its update)",
        "eps_use": "eps[t] (t = 0..19) is the noise of optimizer step t; step-0 outputs use eps[0]",
        "a_hat_infer": "inference path: actions None, z = 0, eval mode, initial weights",
        "state_dict": sd_shapes,
        "buffers": ["model.pos_table"],
        "parameters": {n: list(prm.shape) for n, prm in policy.named_parameters()},
        "no_grad": no_grad,
        "zero_grad": zero_grad,
        "expected_keys": sorted(exp),
        "noise_driven": noise_driven_slices(policy, cfg["hidden_dim"]),
        "noise_driven_note": NOISE_NOTE,
        "tolerance_hints": {
            "forward (a_hat, is_pad_hat, mu, logvar, a_hat_infer)": "atol 1e-5 (ours vs ACT: <= 6e-7)",
            "l1, kl, eef, loss, losses": "rtol 1e-5 (ours vs ACT: <= 3.9e-6 absolute at loss ~25.8)",
            "grad.*": "atol 1e-5 * max|grad| of the tensor + 1e-7; noise_driven elements atol 1e-5",
            "final.*": "atol 1e-5 outside noise_driven (ours vs ACT: <= 1.2e-6); noise_driven "
                       "elements atol 2*lr*steps = 4e-3 (ours vs ACT: <= 1.1e-3)",
        },
        "act_crosscheck": xc,
        "versions": versions(),
    }
    write_json(out / "small.expected.json", meta)


def pattern_batch(cfg: dict, b: int = 2):
    h, w = cfg["grid"]
    mk = lambda shape, k: pattern_values(shape, k, 1.0)  # noqa: E731
    features = mk((b, cfg["cameras"], c_in(cfg), h, w), 1000)
    qpos = mk((b, cfg["state_dim"]), 1001)
    actions = mk((b, cfg["chunk"], cfg["action_dim"]), 1002)
    eps = mk((b, cfg["latent_dim"]), 1003)
    is_pad = torch.zeros(b, cfg["chunk"], dtype=torch.bool)
    is_pad[1, -30:] = True
    return dict(features=features, qpos=qpos, actions=actions, is_pad=is_pad, eps=eps)


def case_hat1(out: Path, act_dir: Path, skip_act: bool, dump: Path | None) -> None:
    cfg = dict(PRESETS["hat"], dropout=0.0)
    policy = build_policy(cfg)
    pattern_init(policy)
    init_sd = {k: v.detach().clone().contiguous() for k, v in policy.state_dict().items()}
    batch = pattern_batch(cfg)
    f, q, a, p, e = (batch[k] for k in ("features", "qpos", "actions", "is_pad", "eps"))
    policy.train()
    opt = torch.optim.AdamW(policy.parameters(), **ADAMW)
    opt.zero_grad(set_to_none=True)
    t0 = time.perf_counter()
    a_hat, is_pad_hat, (mu, logvar) = policy(f, q, a, p, e)
    l1, kl, eef, total = loss_terms(cfg, a, a_hat, p, mu, logvar)
    total.backward()
    fwd_bwd_s = time.perf_counter() - t0
    params = dict(policy.named_parameters())
    per_param = {}
    for name in sorted(params):
        g = params[name].grad
        if g is None:
            per_param[name] = {"shape": list(params[name].shape), "grad_sum": None, "grad_l2": None,
                               "grad_max_abs": None, "grad_samples": None}
        else:
            g64 = g.detach().double()
            per_param[name] = {"shape": list(g.shape), "grad_sum": float(g64.sum()),
                               "grad_l2": float(g64.pow(2).sum().sqrt()),
                               "grad_max_abs": float(g64.abs().max()), "grad_samples": samples(g)}
    for name in sorted(params):
        per_param[name]["param_samples_stable"] = sample_stability(
            name, params[name], cfg["hidden_dim"], per_param[name]["grad_max_abs"])
    opt.step()
    for name in sorted(params):
        per_param[name]["param_samples"] = samples(params[name])
        per_param[name]["sample_index"] = sample_index(params[name].numel())
    xc = "not run"
    if not skip_act:
        xc = cross_check(cfg, init_sd, batch, act_dir, 1, sample_report=True)
        xc["param_samples_differing_on_stable"] = [
            fl for fl in xc["param_samples_differing_gt_1e-6"]
            if per_param[fl["name"]]["param_samples_stable"][fl["j"]]
        ]
        xc["act_source"] = load_act(act_dir)["info"]
    meta = {
        "schema": "hp.policy/1",
        "case": "hat1",
        "preset": "hat",
        "config": {k: cfg[k] for k in CONFIG_KEYS},
        "c_in": c_in(cfg),
        "init": "pattern",
        "batch": {"B": 2, "pattern_keys": {"features": 1000, "qpos": 1001, "actions": 1002, "eps": 1003},
                  "scale": 1.0, "is_pad": "sample 0 none, sample 1 last 30 steps",
                  "shapes": {k: list(v.shape) for k, v in batch.items()}},
        "optimizer": dict(name="torch.optim.AdamW", lr=ADAMW["lr"], betas=list(ADAMW["betas"]),
                          eps=ADAMW["eps"], weight_decay=ADAMW["weight_decay"], steps=1),
        "sample_rule": "flat row-major indices (j*2654435761 + 12345) % N, j = 0..7, N = numel",
        "loss": {"l1": float(l1.detach()), "kl": float(kl.detach()), "eef": float(eef.detach()),
                 "loss": float(total.detach())},
        "a_hat": {"shape": list(a_hat.shape), "sum": float(a_hat.detach().double().sum()),
                  "samples": samples(a_hat), "sample_index": sample_index(a_hat.numel())},
        "is_pad_hat": {"shape": list(is_pad_hat.shape), "sum": float(is_pad_hat.detach().double().sum()),
                       "samples": samples(is_pad_hat), "sample_index": sample_index(is_pad_hat.numel())},
        "mu": {"sum": float(mu.detach().double().sum()), "samples": samples(mu)},
        "logvar": {"sum": float(logvar.detach().double().sum()), "samples": samples(logvar)},
        "no_grad": [n for n in sorted(params) if params[n].grad is None],
        "noise_driven": noise_driven_slices(policy, cfg["hidden_dim"]),
        "noise_driven_note": NOISE_NOTE,
        "param_samples_stable_rule": (
            "one AdamW step moves an element by ~lr*g/(|g| + 1e-8) ~ lr*sign(g), so a sample is "
            "reproducible only where the sign of g is determined: param_samples_stable[j] is false "
            f"for noise_driven elements and where |g| <= {STABLE_REL} * grad_max_abs (g nonzero "
            "tensor); the pattern weights saturate some attention (CVAE encoder layers 1-3), whose "
            "q/k gradients are then largely cancellation noise. Stable samples: atol 1e-6; "
            "unstable samples: atol 2*lr = 2e-4"
        ),
        "tolerance_hints": {
            "loss terms": "rtol 1e-5 (ours vs ACT: 9.2e-5 absolute at loss 492.3, i.e. 1.9e-7 rel)",
            "a_hat sum/samples": "atol 1e-4 on the sum, 1e-5 on the samples (ours vs ACT a_hat: <= 1.5e-6)",
            "grad_sum, grad_l2, grad_samples": "relative to grad_max_abs of the tensor: 1e-4 "
                                                "(ours vs ACT: <= 1.1e-5 relative, noise_driven excluded)",
            "param_samples": "see param_samples_stable_rule",
        },
        "parameters": per_param,
        "act_crosscheck": xc,
        "versions": versions(),
    }
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "hat1.expected.json", meta)
    if dump is not None:
        dump.mkdir(parents=True, exist_ok=True)
        save_file(init_sd, str(dump / "hat1.init.safetensors"))
        b2 = dict(batch, is_pad=batch["is_pad"].to(torch.uint8))
        save_file({k: v.contiguous() for k, v in b2.items()}, str(dump / "hat1.batch.safetensors"))
    print(json.dumps({"case": "hat1", "forward_backward_s": round(fwd_bwd_s, 3),
                      "threads": torch.get_num_threads(), "loss": float(total.detach())}))


def make_adamw(policy: nn.Module) -> torch.optim.AdamW:
    """ACT's optimizer: the trainable non-backbone parameters at lr, the trainable backbone ones
    (layer2-4 of a ResNet) in a second group at lr_backbone; same betas, eps, weight decay."""
    main = [p for n, p in policy.named_parameters() if not n.startswith(BACKBONE_PREFIX) and p.requires_grad]
    back = [p for n, p in policy.named_parameters() if n.startswith(BACKBONE_PREFIX) and p.requires_grad]
    groups = [{"params": main}] + ([{"params": back, "lr": LR_BACKBONE}] if back else [])
    return torch.optim.AdamW(groups, **ADAMW)


RESNET_STEPS = 5


def case_resnet1(out: Path) -> None:
    """The parity-small trunk on ACT's trainable ResNet-18 (torchvision), pattern init."""
    cfg = dict(PRESETS["parity-resnet"], dropout=0.0)
    policy = build_policy(cfg)
    pattern_init(policy)
    b, (ih, iw) = 2, cfg["image_size"]
    mk = lambda shape, k: pattern_values(shape, k, 1.0)  # noqa: E731
    pixels = mk((b, cfg["cameras"], 3, ih, iw), 1000)
    qpos, actions = mk((b, cfg["state_dim"]), 1001), mk((b, cfg["chunk"], cfg["action_dim"]), 1002)
    eps = mk((b, cfg["latent_dim"]), 1003)
    is_pad = torch.zeros(b, cfg["chunk"], dtype=torch.bool)
    is_pad[1, -2:] = True
    policy.train()
    opt = make_adamw(policy)
    params = dict(policy.named_parameters())
    with torch.no_grad():
        feat = policy.model.backbones[0][0](pixels[:, 0])
    losses, per_param, first = [], {}, {}
    for t in range(RESNET_STEPS):
        opt.zero_grad(set_to_none=True)
        a_hat, is_pad_hat, (mu, logvar) = policy(pixels, qpos, actions, is_pad, eps)
        l1, kl, eef, total = loss_terms(cfg, actions, a_hat, is_pad, mu, logvar)
        total.backward()
        losses.append(float(total.detach()))
        if t == 0:
            first = dict(l1=l1, kl=kl, eef=eef, total=total, a_hat=a_hat, is_pad_hat=is_pad_hat,
                         mu=mu, logvar=logvar)
            for name in sorted(params):
                g = params[name].grad
                if g is None:
                    per_param[name] = {"shape": list(params[name].shape), "grad_sum": None,
                                       "grad_l2": None, "grad_max_abs": None, "grad_samples": None}
                else:
                    g64 = g.detach().double()
                    per_param[name] = {"shape": list(g.shape), "grad_sum": float(g64.sum()),
                                       "grad_l2": float(g64.pow(2).sum().sqrt()),
                                       "grad_max_abs": float(g64.abs().max()), "grad_samples": samples(g)}
                per_param[name]["param_samples_stable"] = sample_stability(
                    name, params[name], cfg["hidden_dim"], per_param[name]["grad_max_abs"])
        opt.step()
        if t == 0:
            for name in sorted(params):
                per_param[name]["param_samples"] = samples(params[name])
    buffers = sorted(n for n, _ in policy.named_buffers())
    meta = {
        "schema": "hp.policy/1",
        "case": "resnet1",
        "preset": "parity-resnet",
        "config": {k: cfg[k] for k in CONFIG_KEYS + BACKBONE_KEYS},
        "backbone": "torchvision resnet18(weights=None, norm_layer=FrozenBatchNorm2d) through "
                    "IntermediateLayerGetter(return_layers={'layer4': '0'}), as DETR/ACT; conv1, bn1 "
                    "and layer1 requires_grad False (DETR's rule); one backbone for both cameras",
        "init": "pattern (trunk as hat1; backbone k = 2000 + index among its sorted state_dict names)",
        "batch": {"B": b, "pattern_keys": {"pixels": 1000, "qpos": 1001, "actions": 1002, "eps": 1003},
                  "scale": 1.0, "is_pad": "sample 0 none, sample 1 last 2 steps",
                  "shapes": {"pixels": list(pixels.shape), "qpos": list(qpos.shape),
                             "actions": list(actions.shape), "eps": list(eps.shape)}},
        "optimizer": dict(name="torch.optim.AdamW", lr=ADAMW["lr"], lr_backbone=LR_BACKBONE,
                          betas=list(ADAMW["betas"]), eps=ADAMW["eps"],
                          weight_decay=ADAMW["weight_decay"], steps=RESNET_STEPS,
                          groups="trainable non-backbone at lr; trainable backbone at lr_backbone"),
        "sample_rule": "flat row-major indices (j*2654435761 + 12345) % N, j = 0..7, N = numel",
        "backbone_out_cam0": {"shape": list(feat.shape), "sum": float(feat.double().sum()),
                              "samples": samples(feat)},
        "loss": {"l1": float(first["l1"].detach()), "kl": float(first["kl"].detach()),
                 "eef": float(first["eef"].detach()), "loss": float(first["total"].detach())},
        "losses": losses,
        "losses_note": f"the total loss at step t = 0..{RESNET_STEPS - 1}, before that step's update, same batch and eps",
        "a_hat": {"shape": list(first["a_hat"].shape), "sum": float(first["a_hat"].detach().double().sum()),
                  "samples": samples(first["a_hat"])},
        "is_pad_hat": {"sum": float(first["is_pad_hat"].detach().double().sum()),
                       "samples": samples(first["is_pad_hat"])},
        "mu": {"sum": float(first["mu"].detach().double().sum()), "samples": samples(first["mu"])},
        "logvar": {"sum": float(first["logvar"].detach().double().sum()), "samples": samples(first["logvar"])},
        "no_grad": [n for n in sorted(params) if per_param[n]["grad_sum"] is None],
        "buffers": buffers,
        "noise_driven": noise_driven_slices(policy, cfg["hidden_dim"]),
        "param_samples_stable_rule": "as hat1 (param_samples after the first step)",
        "parameters": per_param,
        "versions": dict(versions(), torchvision=__import__("torchvision").__version__),
    }
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "resnet1.expected.json", meta)


def versions() -> dict:
    import safetensors

    return {"torch": torch.__version__, "safetensors": safetensors.__version__,
            "numpy": np.__version__, "python": platform.python_version()}


# ----------------------------------------------------------------------------------------------
# check-checkpoint


def check_checkpoint(d: Path) -> int:
    cfg = config_from_json(json.loads((d / "config.json").read_text()))
    policy = Policy(cfg).float()
    sd = load_file(str(d / "model.safetensors"))
    try:
        policy.load_state_dict(sd, strict=True)
    except RuntimeError as err:
        print(json.dumps({"ok": False, "error": f"strict load_state_dict failed: {err}"}))
        return 1
    table_diff = _maxdiff(sd["model.pos_table"], sinusoid_table(cfg["chunk"] + 2, cfg["hidden_dim"]))
    inp = load_file(str(d / "predict_inputs.safetensors"))
    ref = load_file(str(d / "predict_outputs.safetensors"))["a_hat"]
    policy.eval()
    with torch.no_grad():
        a_hat = policy(inp["features"].float(), inp["qpos"].float())[0]
    if tuple(a_hat.shape) != tuple(ref.shape):
        print(json.dumps({"ok": False, "error": f"shape {list(ref.shape)} != reference {list(a_hat.shape)}"}))
        return 1
    diff = _maxdiff(a_hat, ref)
    ok = diff <= CHECK_TOL
    print(json.dumps({"ok": ok, "max_abs_diff": diff, "tol": CHECK_TOL, "a_hat_shape": list(a_hat.shape),
                      "pos_table_max_abs_diff_vs_formula": table_diff}))
    return 0 if ok else 1


# ----------------------------------------------------------------------------------------------
# bench


def bench(preset: str, batch: int, threads: int, steps: int, resnet18: str | None = None) -> None:
    torch.set_num_threads(threads)
    cfg = dict(PRESETS[preset])
    if resnet18:
        ih, iw = (int(v) for v in resnet18.split("x"))
        cfg.update(backbone="resnet18", image_size=[ih, iw], feature_dim=512, feature_strategy="ACT_linear",
                   grid=[-(-ih // 32), -(-iw // 32)])
    policy = build_policy(cfg)
    policy.train()
    g = torch.Generator().manual_seed(SEED)
    h, w = cfg["grid"]
    if resnet18:
        f = torch.randn(batch, cfg["cameras"], 3, ih, iw, generator=g)
    else:
        f = torch.randn(batch, cfg["cameras"], c_in(cfg), h, w, generator=g)
    q = torch.randn(batch, cfg["state_dim"], generator=g)
    a = torch.randn(batch, cfg["chunk"], cfg["action_dim"], generator=g)
    p = torch.zeros(batch, cfg["chunk"], dtype=torch.bool)
    p[batch // 2:, -cfg["chunk"] // 4:] = True
    opt = make_adamw(policy)
    times = []
    for _ in range(steps + 1):
        eps = torch.randn(batch, cfg["latent_dim"], generator=g)
        t0 = time.perf_counter()
        opt.zero_grad(set_to_none=True)
        a_hat, _, (mu, logvar) = policy(f, q, a, p, eps)
        total = loss_terms(cfg, a, a_hat, p, mu, logvar)[3]
        total.backward()
        opt.step()
        times.append(time.perf_counter() - t0)
    rss_kib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    print(json.dumps({
        "bench": "policy_reference", "impl": "pytorch", "device": "cpu", "preset": preset,
        "batch": batch, "threads": threads, "steps": steps, "backbone": cfg.get("backbone", "dinov2"),
        "step_s_median": round(statistics.median(times[1:]), 4),
        "step_s": [round(t, 4) for t in times[1:]], "warmup_s": round(times[0], 4),
        "peak_rss_mib": round(rss_kib / 1024, 1),
        "params": sum(prm.numel() for prm in policy.parameters()),
        "dropout": cfg["dropout"], "torch": torch.__version__,
    }))


# ----------------------------------------------------------------------------------------------


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = ap.add_subparsers(dest="cmd")
    fx = sub.add_parser("fixtures", help="write tests/data/policy/ (default command)")
    fx.add_argument("--case", choices=["small", "hat1", "resnet1", "all"], default="all")
    fx.add_argument("--out", type=Path, default=DEFAULT_OUT)
    fx.add_argument("--act-dir", type=Path, default=DEFAULT_ACT_DIR)
    fx.add_argument("--skip-act", action="store_true")
    fx.add_argument("--dump", type=Path, default=None, help="hat1: also write weights and batch here")
    cc = sub.add_parser("check-checkpoint", help="compare a checkpoint's predict outputs")
    cc.add_argument("dir", type=Path)
    bn = sub.add_parser("bench", help="CPU forward+backward+AdamW step benchmark")
    bn.add_argument("--preset", choices=["small", "hat", "act"], default="small")
    bn.add_argument("--batch", type=int, default=64)
    bn.add_argument("--threads", type=int, default=2)
    bn.add_argument("--steps", type=int, default=5)
    bn.add_argument("--resnet18", default=None, help="HxW: ACT's trainable ResNet-18 on pixels")
    args = ap.parse_args()
    if args.cmd in (None, "fixtures"):
        if args.cmd is None:
            args = ap.parse_args(["fixtures"])
        setup_torch(2)
        if args.case in ("small", "all"):
            case_small(args.out, args.act_dir, args.skip_act)
        if args.case in ("hat1", "all"):
            case_hat1(args.out, args.act_dir, args.skip_act, args.dump)
        if args.case in ("resnet1", "all"):
            case_resnet1(args.out)
        return 0
    if args.cmd == "check-checkpoint":
        setup_torch(2)
        return check_checkpoint(args.dir)
    if args.cmd == "bench":
        bench(args.preset, args.batch, args.threads, args.steps, args.resnet18)
        return 0
    return 2


if __name__ == "__main__":
    sys.exit(main())
