"""The compact backbone of rord's own default model.

Why this shape: D2-Net's detector needs a dense, fairly wide feature map whose channel maxima are
sparse, at stride 4 for localisation. VGG16 to conv4_3 costs ~120 GFLOP at 640×480; this net costs
~18 GFLOP. It reaches 1/4 resolution after two strided convs (cheap early layers), then spends its
budget at stride 4 with dilated convs for a ~60 px receptive field (enough context for a descriptor,
as D2-Net's conv4_3). Grayscale input normalised per image: colour adds little for matching and
per-image normalisation removes global brightness/contrast change. BatchNorm everywhere (folded
into the convs at inference cost nothing) and ReLU at the end as D2-Net. bf16 + channels_last on
CPUs with AMX makes it run at ~3× fp32 speed.
"""

from __future__ import annotations

from torch import nn

from rord.nets.base import DenseNet


def conv_bn_relu(cin: int, cout: int, stride: int = 1, dilation: int = 1) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(cin, cout, 3, stride=stride, padding=dilation, dilation=dilation, bias=False),
        nn.BatchNorm2d(cout),
        nn.ReLU(inplace=True),
    )


class CompactNet(DenseNet):
    preprocessing = "gray"

    def __init__(
        self,
        heads: tuple[str, ...] = ("vanilla", "rord"),
        width: tuple[int, int, int, int] = (32, 64, 128, 128),
        descriptor_dim: int = 128,
    ) -> None:
        super().__init__()
        c1, c2, c3, c4 = width
        self.width = tuple(width)
        self.descriptor_dim = descriptor_dim
        self.backbone = nn.Sequential(
            conv_bn_relu(1, c1, stride=2),  # 1/2
            conv_bn_relu(c1, c1),
            conv_bn_relu(c1, c2, stride=2),  # 1/4
            conv_bn_relu(c2, c2),
            conv_bn_relu(c2, c3, dilation=2),
            conv_bn_relu(c3, c4, dilation=2),
        )
        for h in heads:
            self.heads[h] = conv_bn_relu(c4, descriptor_dim)
        self.stride, self.offset = 4, 0.0

    def config(self) -> dict:
        return {
            "arch": "compact",
            "heads": self.head_names,
            "width": list(self.width),
            "descriptor_dim": self.descriptor_dim,
        }
