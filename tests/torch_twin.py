"""A PyTorch twin of the SAND branch, transcribed from the authors' published network.

The network is PSMNet's feature extractor as released with Spencer, Bowden and Hadfield,
*Scale-Adaptive Neural Dense Features*, CVPR 2019 (section 3.1, figure 2), written here in
PyTorch independently of ``sand_jax/nn/network.py``, so that its ``state_dict`` keys are exactly
the published ones and its forward pass is a reference for the parity tests and the
benchmarks.

Importable without torch: torch is imported on first use (``SandBranchTorch`` is created
lazily through module ``__getattr__``), so ``pytest.importorskip('torch')`` in the tests
decides whether anything here runs. The tests import it as ``torch_twin`` (pytest's default
import mode puts ``tests/``, which is not a package, on ``sys.path``); the benchmarks load
this file by its path (``bench._common.twin_module``).

Helpers:
  ``randomize(model, seed)``        random conv weights and random BN affine/statistics.
  ``save_published(model, path, prefix='branch.')``  ``torch.save({'model': state_dict})``.
  ``to_nchw`` / ``to_nhwc``         layout conversion between numpy NHWC and torch NCHW.
  ``conv_flops(h, w, n_dims)``      the exact multiply-add count (x 2) of the convolutions.
"""

from __future__ import annotations

import math
from typing import Any

PADDING = 50
# (name, window) in the published order: branch1 pools 64 px, ..., branch4 pools 8 px.
POOLS = (("branch1", 64), ("branch2", 32), ("branch3", 16), ("branch4", 8))
# (name, blocks, channels, stride, dilation)
LAYERS = (
    ("layer1", 3, 32, 1, 1),
    ("layer2", 16, 64, 2, 1),
    ("layer3", 3, 128, 1, 1),
    ("layer4", 3, 128, 1, 2),
)

_torch_classes: dict[str, Any] = {}


def _build_classes() -> dict[str, Any]:
    """Defines the torch modules (once) after importing torch."""
    if _torch_classes:
        return _torch_classes
    import torch
    import torch.nn.functional as F
    from torch import nn

    def convbn(in_planes, out_planes, kernel_size, stride, pad, dilation):
        # PSMNet's convbn: the padding is the dilation where dilation > 1.
        return nn.Sequential(
            nn.Conv2d(
                in_planes,
                out_planes,
                kernel_size=kernel_size,
                stride=stride,
                padding=dilation if dilation > 1 else pad,
                dilation=dilation,
                bias=False,
            ),
            nn.BatchNorm2d(out_planes, eps=1e-5, momentum=0.1),
        )

    class BasicBlock(nn.Module):
        def __init__(self, inplanes, planes, stride, downsample, pad, dilation):
            super().__init__()
            self.conv1 = nn.Sequential(
                convbn(inplanes, planes, 3, stride, pad, dilation), nn.ReLU(inplace=True)
            )
            self.conv2 = convbn(planes, planes, 3, 1, pad, dilation)
            self.downsample = downsample
            self.stride = stride

        def forward(self, x):
            out = self.conv1(x)
            out = self.conv2(out)
            if self.downsample is not None:
                x = self.downsample(x)
            return out + x  # no ReLU after the addition

    class SandBranchTorch(nn.Module):
        """The published SAND branch. ``forward`` takes NCHW RGB in [0, 1].

        ``pool_fallback=True`` pools over the whole axis where a window is longer than the
        1/4-scale map (as the JAX port documents); ``False`` is the published behaviour, which
        raises for inputs under about 153 px on a side.
        """

        def __init__(self, n_dims: int = 32, *, pool_fallback: bool = False):
            super().__init__()
            self.n_dims = int(n_dims)
            self.pool_fallback = bool(pool_fallback)
            self.inplanes = 32
            self.firstconv = nn.Sequential(
                convbn(3, 32, 3, 2, 1, 1),
                nn.ReLU(inplace=True),
                convbn(32, 32, 3, 1, 1, 1),
                nn.ReLU(inplace=True),
                convbn(32, 32, 3, 1, 1, 1),
                nn.ReLU(inplace=True),
            )
            for name, blocks, planes, stride, dilation in LAYERS:
                setattr(self, name, self._make_layer(planes, blocks, stride, 1, dilation))
            for name, k in POOLS:
                setattr(
                    self,
                    name,
                    nn.Sequential(
                        nn.AvgPool2d((k, k), stride=(k, k)),
                        convbn(128, 32, 1, 1, 0, 1),
                        nn.ReLU(inplace=True),
                    ),
                )
            self.lastconv = nn.Sequential(
                convbn(320, 128, 3, 1, 1, 1),
                nn.ReLU(inplace=True),
                nn.Conv2d(128, 32, kernel_size=1, padding=0, stride=1, bias=False),
            )
            self.final = nn.Conv2d(32, self.n_dims, kernel_size=1, bias=False)

        def _make_layer(self, planes, blocks, stride, pad, dilation):
            downsample = None
            if stride != 1 or self.inplanes != planes:
                downsample = nn.Sequential(
                    nn.Conv2d(self.inplanes, planes, kernel_size=1, stride=stride, bias=False),
                    nn.BatchNorm2d(planes, eps=1e-5, momentum=0.1),
                )
            layers = [BasicBlock(self.inplanes, planes, stride, downsample, pad, dilation)]
            self.inplanes = planes
            for _ in range(1, blocks):
                layers.append(BasicBlock(planes, planes, 1, None, pad, dilation))
            return nn.Sequential(*layers)

        def _pool_branch(self, name, k, x):
            seq = getattr(self, name)
            if self.pool_fallback:
                h, w = x.shape[-2:]
                kk = (min(k, h), min(k, w))
                x = F.avg_pool2d(x, kk, stride=kk)
                return seq[2](seq[1](x))
            return seq(x)

        @staticmethod
        def _up(x, size):
            return F.interpolate(x, size=size, mode="bilinear", align_corners=True)

        def forward(self, x, *, return_intermediates: bool = False):
            h, w = x.shape[-2:]
            p = PADDING
            x = F.pad(x, (p, p, p, p))  # zeros, left/right/top/bottom
            skip = self.firstconv(x)
            out1 = self.layer1(skip)
            raw = self.layer2(out1)
            out = self.layer3(raw)
            deep = self.layer4(out)
            size4 = deep.shape[-2:]
            pooled = {
                name: self._up(self._pool_branch(name, k, deep), size4) for name, k in POOLS
            }
            cat = torch.cat(
                (raw, deep, pooled["branch4"], pooled["branch3"], pooled["branch2"], pooled["branch1"]),
                dim=1,
            )
            cat_up = self._up(cat, skip.shape[-2:])
            last = self.lastconv(cat_up) + skip
            full = self._up(last, x.shape[-2:])
            dense = self.final(full)[..., p : p + h, p : p + w]
            if return_intermediates:
                return dense, {
                    "skip": skip,
                    "layer1": out1,
                    "raw": raw,
                    "deep": deep,
                    **pooled,
                    "cat": cat,
                    "cat_up": cat_up,
                    "last": last,
                    "full": full,
                    "dense": dense,
                }
            return dense

    _torch_classes["SandBranchTorch"] = SandBranchTorch
    _torch_classes["BasicBlock"] = BasicBlock
    return _torch_classes


def __getattr__(name: str):
    if name in ("SandBranchTorch", "BasicBlock"):
        return _build_classes()[name]
    raise AttributeError(name)


def make(n_dims: int = 32, *, seed: int | None = 0, pool_fallback: bool = False):
    """A twin in eval mode, randomized with ``seed`` (left as PyTorch initialised if None)."""
    model = _build_classes()["SandBranchTorch"](n_dims, pool_fallback=pool_fallback)
    if seed is not None:
        randomize(model, seed)
    return model.eval()


def randomize(model, seed: int = 0):
    """Random conv weights (He-scaled normal) and random BN weight, bias, running mean and
    (positive) running var, reproducibly from ``seed``. Returns ``model``."""
    import torch
    from torch import nn

    g = torch.Generator().manual_seed(int(seed))
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, nn.Conv2d):
                fan_in = m.weight[0].numel()
                m.weight.copy_(torch.randn(m.weight.shape, generator=g) * math.sqrt(1.0 / fan_in))
            elif isinstance(m, nn.BatchNorm2d):
                c = m.num_features
                m.weight.copy_(0.5 + torch.rand(c, generator=g))
                m.bias.copy_(0.2 * torch.randn(c, generator=g))
                m.running_mean.copy_(0.2 * torch.randn(c, generator=g))
                m.running_var.copy_(0.5 + 1.5 * torch.rand(c, generator=g))
                m.num_batches_tracked.fill_(int(torch.randint(0, 1000, (1,), generator=g)))
    return model


def published_state_dict(model, prefix: str = "branch.") -> dict[str, Any]:
    """The state dict as the authors saved it: keys with ``prefix`` (``'branch.'`` or ``''``)."""
    return {prefix + k: v.detach().clone() for k, v in model.state_dict().items()}


def save_published(model, path, prefix: str = "branch.") -> None:
    """Writes ``torch.save({'model': state_dict}, path)`` in the published format."""
    import torch

    torch.save({"model": published_state_dict(model, prefix)}, str(path))


def to_nchw(images_nhwc):
    """numpy/JAX (B, H, W, C) -> float32 torch (B, C, H, W)."""
    import numpy as np
    import torch

    return torch.from_numpy(np.ascontiguousarray(np.asarray(images_nhwc, np.float32).transpose(0, 3, 1, 2)))


def to_nhwc(tensor_nchw):
    """torch (B, C, H, W) -> numpy (B, H, W, C)."""
    return tensor_nchw.detach().cpu().numpy().transpose(0, 2, 3, 1)


# ---------------------------------------------------------------------------------------------
# Exact FLOP count of the published network (convolutions only; multiply-add = 2 FLOP).


def _conv_out(n: int, k: int, s: int, p: int, d: int) -> int:
    return (n + 2 * p - d * (k - 1) - 1) // s + 1


def conv_flops(h: int, w: int, n_dims: int = 32, *, padding: int = PADDING) -> int:
    """FLOPs (2 per multiply-add) of every convolution for one (h, w) image.

    Counts convolutions only (BN, ReLU, pooling, resizing and additions are a fraction of a
    percent). Uses PyTorch's convolution arithmetic; pooling windows longer than the map are
    taken as whole-axis pooling (the count for those branches is tiny either way).
    """
    total = 0

    def conv(hh, ww, cin, cout, k, s=1, p=0, d=1):
        nonlocal total
        oh, ow = _conv_out(hh, k, s, p, d), _conv_out(ww, k, s, p, d)
        total += 2 * oh * ow * cout * cin * k * k
        return oh, ow

    H, W = h + 2 * padding, w + 2 * padding
    hh, ww = conv(H, W, 3, 32, 3, 2, 1)
    hh, ww = conv(hh, ww, 32, 32, 3, 1, 1)
    h2, w2 = conv(hh, ww, 32, 32, 3, 1, 1)
    hh, ww, cin = h2, w2, 32
    for _, blocks, planes, stride, dilation in LAYERS:
        for b in range(blocks):
            s = stride if b == 0 else 1
            if b == 0 and (s != 1 or cin != planes):
                conv(hh, ww, cin, planes, 1, s, 0)
            oh, ow = conv(hh, ww, cin, planes, 3, s, dilation, dilation)
            conv(oh, ow, planes, planes, 3, 1, dilation, dilation)
            hh, ww, cin = oh, ow, planes
    for _, k in POOLS:
        conv(max(hh // k, 1), max(ww // k, 1), 128, 32, 1)
    conv(h2, w2, 320, 128, 3, 1, 1)
    conv(h2, w2, 128, 32, 1)
    conv(H, W, 32, n_dims, 1)
    return total
