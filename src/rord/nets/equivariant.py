"""A compact network that is exactly equivariant to 90° image rotations (the C4 group).

Why: a descriptor trained for robustness within ±45° plus exact equivariance to 90° steps covers every
in-plane angle at the cost of one forward pass. Each feature channel comes in 4 orientation copies
(channel index = 4·c + r); rotating the image by 90° rotates the feature map and cyclically shifts r.
Kernels are tied: the copy for orientation r is the base kernel rotated r times, with its input
orientations shifted by r (a group convolution on the regular representation). The detector (channel-wise
maximum over all 4·C channels) is therefore invariant to 90° rotations, and the matcher compares
descriptors under the 4 cyclic shifts (``rord.matching`` does this when ``Features.group == 4``).
Equivariance is exact when the input sides are 1 mod 4 (strided sampling then commutes with the rotation);
the extractor pads images so.
"""

from __future__ import annotations

import copy
import math

import torch
import torch.nn.functional as F
from torch import nn

from rord.nets.base import DenseNet

GROUP = 4


class C4Conv(nn.Module):
    """3×3 group convolution. ``lifting``: plain input channels → C4 regular channels."""

    def __init__(
        self, cin: int, cout: int, lifting: bool = False, stride: int = 1, dilation: int = 1
    ):
        super().__init__()
        self.lifting, self.stride, self.dilation = lifting, stride, dilation
        self.cin = cin
        # stored 4-D (cout, cin·4, 3, 3) so that the usual memory-format conversions apply
        shape = (cout, cin if lifting else cin * GROUP, 3, 3)
        fan_in = shape[1] * 9
        weight = torch.empty(shape)
        if weight.device.type != "meta":  # He init; on the meta device (a file's shapes checked)
            weight.normal_(0.0, math.sqrt(2.0 / fan_in))  # it would import torch's compiler: 1.6 s
        self.weight = nn.Parameter(weight)
        self._cache: torch.Tensor | None = None

    def full_weight(self) -> torch.Tensor:
        w = self.weight.contiguous()
        if self.lifting:
            rots = [torch.rot90(w, r, dims=(2, 3)) for r in range(GROUP)]
            full = torch.stack(rots, dim=1)  # cout, 4, cin, 3, 3
            return full.reshape(w.shape[0] * GROUP, w.shape[1], 3, 3)
        w = w.reshape(w.shape[0], self.cin, GROUP, 3, 3)
        rots = [torch.rot90(torch.roll(w, r, dims=2), r, dims=(3, 4)) for r in range(GROUP)]
        full = torch.stack(rots, dim=1)  # cout, 4(out r), cin, 4(in s), 3, 3
        return full.reshape(w.shape[0] * GROUP, w.shape[1] * GROUP, 3, 3)

    def train(self, mode: bool = True):
        self._cache = None
        return super().train(mode)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.training or torch.is_grad_enabled():
            w = self.full_weight()
        else:  # inference: assemble the tied kernel once
            if self._cache is None or self._cache.device != x.device:
                self._cache = self.full_weight().detach()
            w = self._cache
        if x.is_contiguous(memory_format=torch.channels_last):
            w = w.contiguous(memory_format=torch.channels_last)
        if not torch.is_autocast_enabled(x.device.type):
            w = w.to(x.dtype)
        return F.conv2d(x, w, stride=self.stride, padding=self.dilation, dilation=self.dilation)


class C4BatchNorm(nn.Module):
    """BatchNorm whose affine parameters, and statistics at inference, are shared by a channel's
    4 orientations.

    Training normalises each of the 4·C maps by its own batch statistics (PyTorch's fused kernel,
    which also keeps per-map running statistics; the training pairs are rotated by random multiples
    of 90°, so the four agree in expectation). Inference averages the four running statistics,
    which keeps the network exactly equivariant.
    """

    def __init__(self, channels: int, momentum: float = 0.1, eps: float = 1e-5):
        super().__init__()
        self.momentum, self.eps = momentum, eps
        self.weight = nn.Parameter(torch.ones(channels))
        self.bias = nn.Parameter(torch.zeros(channels))
        self.register_buffer("running_mean", torch.zeros(channels * GROUP))
        self.register_buffer("running_var", torch.ones(channels * GROUP))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        w = self.weight.repeat_interleave(GROUP)
        b = self.bias.repeat_interleave(GROUP)
        if self.training:
            return F.batch_norm(
                x, self.running_mean, self.running_var, w, b, True, self.momentum, self.eps
            )
        c = self.weight.shape[0]
        rm = self.running_mean.view(c, GROUP).mean(1).repeat_interleave(GROUP)
        rv = self.running_var.view(c, GROUP).mean(1).repeat_interleave(GROUP)
        return F.batch_norm(x, rm, rv, w, b, False, 0.0, self.eps)


def c4_block(cin: int, cout: int, lifting: bool = False, stride: int = 1, dilation: int = 1):
    return nn.Sequential(
        C4Conv(cin, cout, lifting, stride, dilation), C4BatchNorm(cout), nn.ReLU(inplace=True)
    )


class EquivariantNet(DenseNet):
    """Same budget as ``CompactNet`` (widths count all 4 orientations), stride 4, ~60 px field."""

    preprocessing = "gray"
    group = GROUP
    pad_to = 4  # input sides padded to 1 mod 4

    def __init__(
        self,
        heads: tuple[str, ...] = ("vanilla", "rord"),
        width: tuple[int, int, int, int] = (32, 64, 128, 128),
        descriptor_dim: int = 128,
    ) -> None:
        super().__init__()
        if any(c % GROUP for c in (*width, descriptor_dim)):
            raise ValueError("widths and descriptor_dim must be multiples of 4")
        c1, c2, c3, c4 = (c // GROUP for c in width)
        self.width = tuple(width)
        self.descriptor_dim = descriptor_dim
        self.backbone = nn.Sequential(
            c4_block(1, c1, lifting=True, stride=2),
            c4_block(c1, c1),
            c4_block(c1, c2, stride=2),
            c4_block(c2, c2),
            c4_block(c2, c3, dilation=2),
            c4_block(c3, c4, dilation=2),
        )
        for h in heads:
            self.heads[h] = c4_block(c4, descriptor_dim // GROUP)
        self.stride, self.offset = 4, 0.0

    def config(self) -> dict:
        return {
            "arch": "c4",
            "heads": self.head_names,
            "width": list(self.width),
            "descriptor_dim": self.descriptor_dim,
        }


def rotate_features(f: torch.Tensor, k: int = 1) -> torch.Tensor:
    """The group action on a B×4C×h×w map: rotate the map by k·90° and shift orientations by k."""
    b, c, h, w = f.shape
    f = torch.rot90(f, k, dims=(2, 3))
    return torch.roll(f.reshape(b, c // GROUP, GROUP, *f.shape[2:]), k, dims=2).reshape(
        b, c, *f.shape[2:]
    )


def to_plain(net: EquivariantNet) -> EquivariantNet:
    """A copy with every tied layer expanded into ordinary Conv2d / BatchNorm2d (inference only).

    Same function, but it runs on PyTorch's standard fast paths (channels-last bf16 convolutions).
    """
    plain = copy.deepcopy(net).eval()

    def swap(module: nn.Module) -> None:
        for name, child in module.named_children():
            if isinstance(child, C4Conv):
                w = child.full_weight().detach()
                conv = nn.Conv2d(
                    w.shape[1],
                    w.shape[0],
                    3,
                    child.stride,
                    child.dilation,
                    child.dilation,
                    bias=False,
                )
                conv.weight.data.copy_(w)
                setattr(module, name, conv)
            elif isinstance(child, C4BatchNorm):
                c = child.weight.shape[0]
                bn = nn.BatchNorm2d(c * GROUP, eps=child.eps)
                bn.weight.data.copy_(child.weight.detach().repeat_interleave(GROUP))
                bn.bias.data.copy_(child.bias.detach().repeat_interleave(GROUP))
                bn.running_mean.copy_(
                    child.running_mean.view(c, GROUP).mean(1).repeat_interleave(GROUP)
                )
                bn.running_var.copy_(
                    child.running_var.view(c, GROUP).mean(1).repeat_interleave(GROUP)
                )
                setattr(module, name, bn.eval())
            else:
                swap(child)

    swap(plain)
    return plain
