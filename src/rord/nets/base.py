"""Common shape of every dense detect-and-describe network in rord.

A network is a shared ``backbone`` and one or more ``heads`` (the last conv layer, as in RoRD, which
fine-tunes only that layer). ``forward`` returns a plain dict ``{head_name: B×C×h×w feature map}``.
A feature-map cell (i, j) sits at image pixel ``(stride*j + offset, stride*i + offset)``.
"""

from __future__ import annotations

import copy

import torch
from torch import nn


class DenseNet(nn.Module):
    stride: int = 4
    offset: float = 0.0
    preprocessing: str = "gray"  # 'caffe' | 'torch' | 'gray'
    descriptor_dim: int = 128

    def __init__(self) -> None:
        super().__init__()
        self.backbone: nn.Module = nn.Identity()
        self.heads = nn.ModuleDict()

    @property
    def head_names(self) -> list[str]:
        return list(self.heads.keys())

    def forward(self, x: torch.Tensor, heads: list[str] | None = None) -> dict[str, torch.Tensor]:
        shared = self.backbone(x)
        names = heads or self.head_names
        return {name: self.heads[name](shared) for name in names}

    def config(self) -> dict:
        """What is needed to rebuild this network (saved next to exported weights)."""
        raise NotImplementedError


def fold_batchnorm(net: nn.Module) -> nn.Module:
    """A copy with every Conv2d → BatchNorm2d pair of a Sequential merged into one biased conv.

    Inference only (uses the running statistics). Saves the normalisation pass, and under bf16 the
    casts to fp32 and back that batch norm costs on CPU.
    """
    if not any(isinstance(m, nn.BatchNorm2d) for m in net.modules()):
        return net
    net = copy.deepcopy(net).eval()
    for module in net.modules():
        if not isinstance(module, nn.Sequential):
            continue
        names = list(module._modules)
        for a, b in zip(names, names[1:]):
            conv, bn = module._modules[a], module._modules[b]
            if not (isinstance(conv, nn.Conv2d) and isinstance(bn, nn.BatchNorm2d)):
                continue
            scale = bn.weight.detach() / torch.sqrt(bn.running_var + bn.eps)
            fused = nn.Conv2d(
                conv.in_channels,
                conv.out_channels,
                conv.kernel_size,
                conv.stride,
                conv.padding,
                conv.dilation,
                conv.groups,
                bias=True,
            )
            fused.weight.data.copy_(conv.weight.detach() * scale[:, None, None, None])
            bias = conv.bias.detach() if conv.bias is not None else torch.zeros_like(scale)
            fused.bias.data.copy_((bias - bn.running_mean) * scale + bn.bias.detach())
            module._modules[a] = fused
            module._modules[b] = nn.Identity()
    return net
