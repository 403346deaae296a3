"""SuperPoint (DeTone et al., CVPRW 2018) with user-supplied original weights.

The network follows the paper: a VGG-style shared encoder (8 3×3 convolutions, 64-64-64-64-
128-128-128-128 channels, three 2×2 max-pools → 1/8 resolution), an interest-point head (3×3 conv
to 256, 1×1 conv to 65 = 8×8 cell positions + "no keypoint" dustbin; channel softmax, dustbin
dropped, depth-to-space back to full resolution) and a descriptor head (3×3 conv to 256, 1×1 conv
to 256, L2-normalised, interpolated at the keypoints). Parameter names are those of Magic Leap's
``superpoint_v1.pth`` (conv1a … conv4b, convPa/convPb, convDa/convDb), so that state dict loads
as it is. The weights are the user's (Magic Leap's academic, non-commercial licence): rord ships none.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from rord.errors import RordError
from rord.extractors.peers.base import PeerExtractor

CELL = 8


class SuperPointNet(nn.Module):
    """The SuperPoint network; ``forward`` gives (65-channel logits, dense descriptors) at 1/8."""

    def __init__(self, descriptor_dim: int = 256) -> None:
        super().__init__()
        c1, c2, c3, c4, c5 = 64, 64, 128, 128, 256

        def conv(cin: int, cout: int, k: int = 3) -> nn.Conv2d:
            return nn.Conv2d(cin, cout, k, stride=1, padding=k // 2)

        self.conv1a, self.conv1b = conv(1, c1), conv(c1, c1)
        self.conv2a, self.conv2b = conv(c1, c2), conv(c2, c2)
        self.conv3a, self.conv3b = conv(c2, c3), conv(c3, c3)
        self.conv4a, self.conv4b = conv(c3, c4), conv(c4, c4)
        self.convPa, self.convPb = conv(c4, c5), conv(c5, CELL * CELL + 1, 1)
        self.convDa, self.convDb = conv(c4, c5), conv(c5, descriptor_dim, 1)

    def forward(self, gray: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = gray
        for a, b, pool in (
            (self.conv1a, self.conv1b, True),
            (self.conv2a, self.conv2b, True),
            (self.conv3a, self.conv3b, True),
            (self.conv4a, self.conv4b, False),
        ):
            x = F.relu(b(F.relu(a(x))))
            if pool:
                x = F.max_pool2d(x, 2, 2)
        semi = self.convPb(F.relu(self.convPa(x)))
        desc = F.normalize(self.convDb(F.relu(self.convDa(x))), p=2, dim=1)
        return semi, desc


def heatmap_from_logits(semi: torch.Tensor) -> torch.Tensor:
    """B×65×Hc×Wc logits → B×(8Hc)×(8Wc) keypoint probabilities.

    Softmax over the 65 channels, drop the dustbin, channel ``8·r + c`` of cell (i, j) becomes
    pixel (8i + r, 8j + c) — the depth-to-space of the paper (``pixel_shuffle``).
    """
    prob = torch.softmax(semi, dim=1)[:, :-1]
    return F.pixel_shuffle(prob, CELL)[:, 0]


def nms(scores: torch.Tensor, radius: int) -> torch.Tensor:
    """Keep local maxima in (2r+1)² windows; points suppressed by a stronger one free their area."""
    if radius <= 0:
        return scores

    def pool(t: torch.Tensor) -> torch.Tensor:
        return F.max_pool2d(t, 2 * radius + 1, stride=1, padding=radius)

    s = scores[:, None]
    zeros = torch.zeros_like(s)
    keep = s == pool(s)
    for _ in range(2):  # let maxima that were only beaten by suppressed points come back
        covered = pool(keep.float()) > 0
        rest = torch.where(covered, zeros, s)
        keep = keep | ((rest == pool(rest)) & ~covered)
    return torch.where(keep, s, zeros)[:, 0]


def sample_descriptors(
    desc: torch.Tensor, xy: torch.Tensor, mode: str = "bilinear"
) -> torch.Tensor:
    """Interpolate C×Hc×Wc cell descriptors at N×2 pixel positions → N×C, L2-normalised.

    Cell (i, j) describes the 8×8 block whose centre is pixel (8j + 3.5, 8i + 3.5); with
    ``align_corners=False`` that is grid coordinate (2x + 1) / (8·Wc) − 1.
    """
    c, hc, wc = desc.shape
    if len(xy) == 0:
        return desc.new_zeros((0, c))
    g = torch.stack(
        [(2 * xy[:, 0] + 1) / (CELL * wc) - 1, (2 * xy[:, 1] + 1) / (CELL * hc) - 1], -1
    )
    out = F.grid_sample(
        desc[None],
        g[None, None].to(desc.dtype),
        mode=mode,
        padding_mode="border",
        align_corners=False,
    )[0, :, 0]
    return F.normalize(out.t(), p=2, dim=1)


def load_superpoint_weights(path: str | Path, net: SuperPointNet | None = None) -> dict:
    """Read and check an original SuperPoint state dict safely (``weights_only=True``)."""
    p = Path(path)
    if not p.is_file():
        raise RordError(f"SuperPoint weights not found: {p}")
    try:
        sd = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as e:  # pickle with code objects, truncated file, not a torch file ...
        msg = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise RordError(f"cannot read {p} as a PyTorch state dict: {msg}") from None
    if isinstance(sd, dict) and "state_dict" in sd and isinstance(sd["state_dict"], dict):
        sd = sd["state_dict"]
    if not isinstance(sd, dict) or not all(isinstance(v, torch.Tensor) for v in sd.values()):
        raise RordError(f"{p} is not a state dict of tensors (superpoint_v1.pth layout expected)")
    sd = {k.removeprefix("module."): v for k, v in sd.items()}
    ref = (net or SuperPointNet()).state_dict()
    missing = [k for k in ref if k not in sd]
    unexpected = [k for k in sd if k not in ref]
    if missing or unexpected:
        parts = []
        if missing:
            parts.append(f"missing {', '.join(missing[:3])}" + (" …" if len(missing) > 3 else ""))
        if unexpected:
            parts.append(
                f"unexpected {', '.join(unexpected[:3])}" + (" …" if len(unexpected) > 3 else "")
            )
        raise RordError(
            f"{p} is not a SuperPoint (superpoint_v1.pth) state dict: {'; '.join(parts)}"
        )
    for k, v in ref.items():
        if tuple(sd[k].shape) != tuple(v.shape):
            raise RordError(
                f"{p}: '{k}' has shape {tuple(sd[k].shape)}, SuperPoint needs {tuple(v.shape)}"
            )
    return sd


class SuperPointExtractor(PeerExtractor):
    """SuperPoint keypoints (NMS radius 4, threshold 0.005, 4-px border) and 256-D descriptors."""

    name = "superpoint"
    descriptor_dim = 256
    default_threshold = 0.005  # as in the SuperGlue evaluation setup
    nms_radius = 4
    border = 4

    def __init__(
        self, weights: str | Path, conf: dict | None = None, interpolation: str = "bilinear"
    ) -> None:
        super().__init__(conf)
        if interpolation not in ("bilinear", "bicubic"):
            raise RordError(
                f"SuperPoint descriptor interpolation must be bilinear or bicubic, "
                f"got {interpolation!r}"
            )
        self.interpolation = interpolation
        self.net = SuperPointNet()
        self.net.load_state_dict(load_superpoint_weights(weights, self.net))
        self.net = self.net.eval().to(self.device)

    def _detect(self, rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).astype(np.float32) / 255.0
        h, w = gray.shape
        if min(h, w) < 2 * CELL + 2 * self.border:
            return np.zeros((0, 2)), np.zeros(0), np.zeros((0, self.descriptor_dim))
        ph, pw = (-h) % CELL, (-w) % CELL  # pad to whole cells, keypoints kept inside the image
        if ph or pw:
            gray = np.pad(gray, ((0, ph), (0, pw)), mode="edge")
        x = torch.from_numpy(gray)[None, None].to(self.device)
        semi, desc = self.net(x)
        heat = nms(heatmap_from_logits(semi), self.nms_radius)[0, :h, :w]
        b = self.border
        heat[:b] = 0
        heat[-b:] = 0
        heat[:, :b] = 0
        heat[:, -b:] = 0
        ys, xs = torch.nonzero(heat > self.threshold, as_tuple=True)
        scores = heat[ys, xs]
        n = self.conf["max_keypoints"]
        if n is not None and len(scores) > n:
            top = torch.topk(scores, n).indices
            ys, xs, scores = ys[top], xs[top], scores[top]
        xy = torch.stack([xs, ys], 1).float()
        d = sample_descriptors(desc[0].float(), xy, self.interpolation)
        return xy.cpu().numpy(), scores.cpu().numpy(), d.cpu().numpy()
