"""D2-Net's VGG16 (conv1_1 … conv4_3), layer for layer as the original checkpoints expect.

Test-time layout (``D2Net``): pool1/pool2 max pooling, pool3 replaced by 2×2 average pooling with
stride 1, conv4_x dilated by 2 — stride 4 overall. Training-time layout (``layout='train'``): the
plain VGG16, stride 8. Module indices inside ``backbone`` match the checkpoint's
``dense_feature_extraction.model.<i>`` keys, so loading is a rename; conv4_3 (index 21) is the head.
"""

from __future__ import annotations

from torch import nn

from rord.nets.base import DenseNet

# (name, in, out) of the 10 conv layers, with their index in the original nn.Sequential.
VGG_CONVS = [
    (0, 3, 64),
    (2, 64, 64),
    (5, 64, 128),
    (7, 128, 128),
    (10, 128, 256),
    (12, 256, 256),
    (14, 256, 256),
    (17, 256, 512),
    (19, 512, 512),
    (21, 512, 512),
]
HEAD_INDEX = 21


class _Indexed(nn.Sequential):
    """nn.Sequential whose children are named by the original indices (gaps allowed)."""


def _vgg_layers(layout: str) -> _Indexed:
    dil = 2 if layout == "test" else 1
    layers: dict[str, nn.Module] = {}
    for idx, cin, cout in VGG_CONVS[:-1]:
        d = dil if idx >= 17 else 1
        layers[str(idx)] = nn.Conv2d(cin, cout, 3, padding=d, dilation=d)
        layers[str(idx + 1)] = nn.ReLU(inplace=True)
    layers["4"] = nn.MaxPool2d(2, 2)
    layers["9"] = nn.MaxPool2d(2, 2)
    layers["16"] = nn.AvgPool2d(2, stride=1) if layout == "test" else nn.MaxPool2d(2, 2)
    ordered = dict(sorted(layers.items(), key=lambda kv: int(kv[0])))
    seq = _Indexed()
    for k, m in ordered.items():
        seq.add_module(k, m)
    return seq


class D2NetVGG(DenseNet):
    """VGG16-based D2-Net with any number of conv4_3 heads (e.g. 'vanilla' and 'rord')."""

    preprocessing = "caffe"
    descriptor_dim = 512

    def __init__(self, heads: tuple[str, ...] = ("vanilla",), layout: str = "test") -> None:
        super().__init__()
        if layout not in ("test", "train"):
            raise ValueError(f"layout must be 'test' or 'train', not {layout!r}")
        self.layout = layout
        self.backbone = _vgg_layers(layout)
        dil = 2 if layout == "test" else 1
        for h in heads:
            self.heads[h] = nn.Sequential(
                nn.Conv2d(512, 512, 3, padding=dil, dilation=dil), nn.ReLU(inplace=True)
            )
        # Pixel of cell i: test layout upsamples twice (2i+0.5), train layout three times.
        if layout == "test":
            self.stride, self.offset = 4, 1.5
        else:
            self.stride, self.offset = 8, 3.5

    def config(self) -> dict:
        return {"arch": "d2net-vgg16", "layout": self.layout, "heads": self.head_names}
