"""Common shape of every dense detect-and-describe network in rord.

A network is a shared ``backbone`` and one or more ``heads`` (the last conv layer, as in RoRD, which
fine-tunes only that layer). ``forward`` returns a plain dict ``{head_name: B×C×h×w feature map}``.
A feature-map cell (i, j) sits at image pixel ``(stride*j + offset, stride*i + offset)``.
"""

from __future__ import annotations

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
