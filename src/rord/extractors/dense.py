"""Dense detect-and-describe extraction: image → keypoints (x, y, scale), scores, descriptors.

``DenseExtractor`` runs a ``rord.nets`` network (D2-Net, RoRD, the compact nets) single- or
multi-scale the way D2-Net does, with D2 detection (feature-map maxima) or DoG keypoints that
every head describes. It returns ``{head_name: Features}`` so dual-head models feed the
correspondence ensemble directly; ``extract_batch`` is the same D2 path for a batch of
same-shaped images (the feature stores use it).
"""

from __future__ import annotations

import time

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from rord.conf import merge_conf
from rord.errors import RordError
from rord.extractors.detection import (
    bilinear_corners,
    dog_keypoints,
    hard_detection,
    refine,
    sample_descriptors,
)
from rord.io.images import to_rgb_uint8
from rord.nets.base import fold_batchnorm
from rord.nets.equivariant import to_plain
from rord.types import Features

CAFFE_MEAN_BGR = np.array([103.939, 116.779, 123.68], dtype=np.float32)
TORCH_MEAN = np.array([0.485, 0.456, 0.406], dtype=np.float32)
TORCH_STD = np.array([0.229, 0.224, 0.225], dtype=np.float32)


def preprocess(rgb: np.ndarray, mode: str) -> np.ndarray:
    """uint8 RGB → C×H×W float32 network input, following each network's convention."""
    if mode == "caffe":
        x = rgb[:, :, ::-1].astype(np.float32) - CAFFE_MEAN_BGR
    elif mode == "torch":
        x = (rgb.astype(np.float32) / 255.0 - TORCH_MEAN) / TORCH_STD
    elif mode == "gray":
        g = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).astype(np.float32)
        x = ((g - g.mean()) / (g.std() + 1e-3))[:, :, None]
    else:
        raise ValueError(f"unknown preprocessing {mode!r}")
    return np.ascontiguousarray(x.transpose(2, 0, 1))


def resolve_device(device: str) -> torch.device:
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise RordError("--device cuda requested but no CUDA GPU is available")
    return torch.device(device)


def bounded_size(w: int, h: int, max_edge: int | None, max_sum_edges: int | None) -> float:
    """Resize factor (≤ 1) that keeps the longer edge and the sum of edges within bounds."""
    f = 1.0
    if max_edge and max(w, h) * f > max_edge:
        f = max_edge / max(w, h)
    if max_sum_edges and (w + h) * f > max_sum_edges:
        f = max_sum_edges / (w + h)
    return f


def resize_bounded(
    rgb: np.ndarray, max_edge: int | None, max_sum_edges: int | None
) -> tuple[np.ndarray, float]:
    """The image downscaled (area interpolation) to within the bounds, and the factor used."""
    h0, w0 = rgb.shape[:2]
    f = bounded_size(w0, h0, max_edge, max_sum_edges)
    if f < 1.0:
        rgb = cv2.resize(rgb, (round(w0 * f), round(h0 * f)), interpolation=cv2.INTER_AREA)
    return rgb, f


def rescale_points(
    xy: np.ndarray, from_size: tuple[int, int], to_size: tuple[int, int]
) -> np.ndarray:
    """N×2 pixel positions of an image of ``from_size`` (w, h) in the same image resized to
    ``to_size``, pixel-centre convention ((x + 0.5) scales with the image)."""
    s = np.array([to_size[0] / from_size[0], to_size[1] / from_size[1]], np.float32)
    return ((np.asarray(xy, np.float32).reshape(-1, 2) + 0.5) * s - 0.5).astype(np.float32)


def network_input(rgb: np.ndarray, preprocessing: str, pad_to: int = 0) -> np.ndarray:
    """C×H×W float32 input of a uint8 RGB image; with ``pad_to``, sides padded to 1 mod pad_to
    (strided sampling then commutes with 90° rotations, for the equivariant nets)."""
    x = preprocess(rgb, preprocessing)
    if pad_to:
        ph = (1 - x.shape[1]) % pad_to
        pw = (1 - x.shape[2]) % pad_to
        x = np.pad(x, ((0, 0), (0, ph), (0, pw)))
    return x


def cpu_has_fast_bf16() -> bool:
    """Whether this CPU runs bf16 convolutions natively (oneDNN's check: AVX-512 BF16 or AMX)."""
    try:
        return bool(
            torch.backends.mkldnn.is_available() and torch.ops.mkldnn._is_mkldnn_bf16_supported()
        )
    except (AttributeError, RuntimeError):
        return False


class DenseExtractor:
    """D2-Net-style extraction with any ``DenseNet`` (single- or multi-scale)."""

    default_conf = {
        "heads": None,  # which heads to run (None: all)
        "max_edge": 1600,
        "max_sum_edges": 2800,
        "multiscale": False,
        "scales": [0.5, 1.0, 2.0],
        "edge_threshold": 5.0,
        # at most this many keypoints per image: with D2 detection each of the ``point_sets``
        # separately detected sets (heads, and views added by RotatedViews) keeps its best
        # max_keypoints // point_sets; the DoG detector finds max_keypoints points for all heads
        "max_keypoints": None,
        "device": "auto",
        # 'fp32' | 'bf16' | 'fp16' | 'auto': fp16 on GPU; on CPU bf16 where the CPU has native
        # bf16 kernels (AVX-512 BF16 / AMX), else fp32 — emulated bf16 is ~18× slower than fp32
        # (default model at 640×480 on an AVX2-only CPU: 10.6 s vs 0.59 s)
        "precision": "auto",
        "preprocessing": None,  # default: the network's own
        # 'd2': maxima of the feature map (D2-Net); 'dog': OpenCV's DoG detector, every head
        # describing the same points (sharper localisation, and lets the heads vote on matches)
        "detector": "d2",
        # with 'dog': also max_keypoints × coarse_share DoG keypoints found and described on the
        # image at half size, in the same sets (their descriptors see twice the context, so a
        # 2–4× zoom between two photos meets descriptors of one scale; rord+lightglue's features)
        "coarse_share": 0.0,
    }

    def __init__(self, net: torch.nn.Module, conf: dict | None = None) -> None:
        self.conf = merge_conf(self.default_conf, conf)
        if self.conf["coarse_share"] and self.conf["detector"] != "dog":
            raise RordError("coarse_share needs the DoG detector (detector: dog)")
        self.device = resolve_device(self.conf["device"])
        self.group = getattr(net, "group", 1)
        self.pad_to = getattr(net, "pad_to", 0)
        if hasattr(net, "heads") and self.group > 1:
            net = to_plain(net)  # same function, standard fast kernels
        self.net = fold_batchnorm(net).eval().to(self.device)
        self.heads = self.conf["heads"] or list(net.head_names)
        prec = self.conf["precision"]
        if prec == "auto":
            prec = (
                ("bf16" if cpu_has_fast_bf16() else "fp32") if self.device.type == "cpu" else "fp16"
            )
        self.precision = prec
        # CPU bf16: the whole net in bf16 (no autocast casts between layers), channels-last
        self.cast = torch.bfloat16 if self.device.type == "cpu" and prec == "bf16" else None
        if self.device.type == "cpu":
            self.net = self.net.to(memory_format=torch.channels_last)
            if self.cast is not None:
                self.net = self.net.to(self.cast)
        self.point_heads = _point_heads(self.net, self.heads)
        # sets sharing the keypoint budget under D2 detection (RotatedViews/PairExtractor raise it)
        self.point_sets = len(self.heads)
        self.timings: dict[str, float] = {}

    # -- network -------------------------------------------------------------------------
    def _run(self, fn, x: np.ndarray):
        """``fn(input tensor)`` under this extractor's device, precision and memory format
        (``x``: one C×H×W input or a B×C×H×W batch)."""
        t = torch.from_numpy(x if x.ndim == 4 else x[None])
        if self.device.type == "cuda":
            t = t.pin_memory().to(self.device, non_blocking=True)
        else:
            t = t.to(self.device)
        if self.device.type == "cpu":
            t = t.contiguous(memory_format=torch.channels_last)
        dtype = {"bf16": torch.bfloat16, "fp16": torch.float16}.get(self.precision)
        with torch.inference_mode():
            if self.cast is not None:
                return fn(t.to(self.cast))
            if dtype is not None:
                with torch.autocast(self.device.type, dtype=dtype):
                    return fn(t)
            return fn(t)

    def _dense(self, x: np.ndarray) -> list[dict[str, torch.Tensor]]:
        out = self._run(lambda t: self.net(t, self.heads), x)
        # h×w×C views: channels-last memory makes this permute free
        n = next(iter(out.values())).shape[0]
        return [{k: v[b].permute(1, 2, 0) for k, v in out.items()} for b in range(n)]

    def working_image(self, image: np.ndarray) -> tuple[np.ndarray, float]:
        """uint8 RGB at the resolution the network sees (bounded by max_edge/max_sum_edges)."""
        return resize_bounded(
            to_rgb_uint8(image), self.conf["max_edge"], self.conf["max_sum_edges"]
        )

    @property
    def input_conf(self) -> dict:
        """How an image becomes this extractor's network input (for loader processes, which get
        these few numbers instead of the network): ``resize_bounded`` then ``network_input``."""
        return {
            "max_edge": self.conf["max_edge"],
            "max_sum_edges": self.conf["max_sum_edges"],
            "preprocessing": self.conf["preprocessing"] or self.net.preprocessing,
            "pad_to": self.pad_to,
        }

    def _input(self, rgb: np.ndarray) -> np.ndarray:
        c = self.input_conf
        return network_input(rgb, c["preprocessing"], c["pad_to"])

    def dense_maps(self, rgb: np.ndarray) -> dict[str, torch.Tensor]:
        """The heads' h×w×C feature maps of one uint8 RGB image (no resizing)."""
        return self._dense(self._input(rgb))[0]

    def describe(self, rgb: np.ndarray, xy: np.ndarray) -> dict[str, np.ndarray]:
        """Descriptors of every head at given pixel positions of ``rgb`` (no resizing).

        When every head is one 3×3 conv + ReLU (all of rord's nets), only the backbone runs densely
        and the heads are evaluated at the feature cells the bilinear sampling reads — for ~2k
        points that is a third of the cells, and the heads are over half of the network's cost.
        """
        cell = (torch.from_numpy(np.asarray(xy, np.float32).reshape(-1, 2)) - self.net.offset) / (
            self.net.stride
        )
        pos = cell.flip(1).to(self.device)  # (i, j)
        if self.point_heads is None:
            maps = self.dense_maps(rgb)
            return {k: sample_descriptors(v, pos).cpu().numpy() for k, v in maps.items()}
        shared = self._run(self.net.backbone, self._input(rgb))[0].permute(1, 2, 0)
        weight, bias, dilation, sizes = self.point_heads
        desc = sample_point_head(shared, pos, weight, bias, dilation)
        return {
            name: F.normalize(part, dim=1).cpu().numpy()
            for name, part in zip(self.heads, desc.split(sizes, dim=1))
        }

    # -- public --------------------------------------------------------------------------
    def extract(self, image: np.ndarray) -> dict[str, Features]:
        t0 = time.perf_counter()
        full = to_rgb_uint8(image)
        h0, w0 = full.shape[:2]
        rgb, f = self.working_image(full)
        if self.conf["detector"] == "dog":
            out = self._extract_dog(rgb, (w0, h0))
        elif self.conf["detector"] == "d2":
            out = self._extract_d2(rgb, f, (w0, h0))
        else:
            raise RordError(f"unknown detector {self.conf['detector']!r} (d2 or dog)")
        self.timings["extract"] = time.perf_counter() - t0
        return out

    def _extract_dog(self, rgb: np.ndarray, size: tuple[int, int]) -> dict:
        """DoG keypoints (sub-pixel, scale-space) described by every head at the same points."""
        if self.conf["multiscale"]:
            raise RordError("multiscale extraction needs detector 'd2' (the DoG is multi-scale)")
        h, w = rgb.shape[:2]
        n, share = self.conf["max_keypoints"], self.conf["coarse_share"]
        kp, response, desc = self._dog_points(rgb, n, size)
        if share:
            hw = (max(16, w // 2), max(16, h // 2))
            half = cv2.resize(rgb, hw, interpolation=cv2.INTER_AREA)
            k2, r2, d2 = self._dog_points(half, max(1, round(n * share)) if n else None, size)
            kp, response = np.concatenate([kp, k2]), np.concatenate([response, r2])
            desc = {name: np.concatenate([desc[name], d2[name]]) for name in self.heads}
        return {name: Features(kp, response, desc[name], size, self.group) for name in self.heads}

    def _dog_points(self, rgb: np.ndarray, n: int | None, size: tuple[int, int]) -> tuple:
        """DoG keypoints of ``rgb`` described there: keypoints N×3 in the pixels of the
        original image (``size``: its (w, h)), responses, descriptors per head."""
        xy, kp_size, response = dog_keypoints(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY), n)
        desc = self.describe(rgb, xy)
        shown = (rgb.shape[1], rgb.shape[0])
        kp = np.c_[rescale_points(xy, shown, size), kp_size * size[0] / shown[0]]
        return kp.astype(np.float32), response, desc

    def _extract_d2(self, rgb: np.ndarray, f: float, size: tuple[int, int]) -> dict:
        scales = sorted(self.conf["scales"]) if self.conf["multiscale"] else [1.0]
        per_head: dict[str, list] = {h: [] for h in self.heads}
        prev: dict[str, torch.Tensor] = {}
        banned: dict[str, torch.Tensor] = {}
        for level, s in enumerate(scales):
            img = rgb if s == 1.0 else _resize(rgb, s)
            if min(img.shape[:2]) < 2 * self.net.stride + 1:
                continue
            for name, fmap in self.dense_maps(img).items():
                if name in prev:  # D2-Net accumulates coarser levels into finer ones
                    up = F.interpolate(
                        prev[name].permute(2, 0, 1)[None].float(),
                        size=fmap.shape[:2],
                        mode="bilinear",
                        align_corners=True,
                    )[0]
                    fmap = fmap.float() + up.permute(1, 2, 0)
                det = hard_detection(fmap, self.conf["edge_threshold"])
                if name in banned:
                    b = F.interpolate(banned[name][None, None].float(), size=fmap.shape[:2])[0, 0]
                    det &= b < 0.5
                    banned[name] = (b > 0.5) | det
                else:
                    banned[name] = det
                prev[name] = fmap
                per_head[name].append(
                    self._points(fmap, det, img.shape[:2], size, 1.0 / (s * f), level)
                )
        return self._assemble(per_head, size)

    def _points(
        self,
        fmap: torch.Tensor,
        det: torch.Tensor,
        shape: tuple[int, int],
        size: tuple[int, int],
        kp_scale: float,
        level: int,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Refined detections of one level → keypoints in the original image's pixels (``size``:
        its (w, h); ``shape``: (h, w) of the image the network saw), scores, descriptors."""
        ij = det.nonzero()
        pos, keep = refine(fmap, ij)
        px = pos[:, 1] * self.net.stride + self.net.offset
        py = pos[:, 0] * self.net.stride + self.net.offset
        keep &= (px <= shape[1] - 1) & (py <= shape[0] - 1)  # not in the padding
        pos, ij = pos[keep], ij[keep]
        desc = sample_descriptors(fmap, pos)
        score = fmap[ij[:, 0], ij[:, 1]].float().max(dim=1).values / (level + 1)
        x = (px[keep] + 0.5) * (size[0] / shape[1]) - 0.5  # pixel-centre convention
        y = (py[keep] + 0.5) * (size[1] / shape[0]) - 0.5
        kp = torch.stack([x, y, torch.full_like(x, kp_scale)], dim=1)
        return kp.cpu(), score.cpu(), desc.cpu()

    def _assemble(self, per_head: dict[str, list], size: tuple[int, int]) -> dict[str, Features]:
        cap = self.conf["max_keypoints"]
        per_set = max(1, cap // max(1, self.point_sets)) if cap else None
        out = {}
        for name, parts in per_head.items():
            if parts:
                kp = torch.cat([p[0] for p in parts]).numpy()
                sc = torch.cat([p[1] for p in parts]).numpy()
                de = torch.cat([p[2] for p in parts]).numpy()
            else:
                dim = getattr(self.net, "descriptor_dim", 0)
                kp, sc, de = np.zeros((0, 3)), np.zeros(0), np.zeros((0, dim))
            out[name] = Features(kp, sc, de, size, self.group).top_k(per_set)
        return out

    @property
    def batchable(self) -> bool:
        """Whether ``extract_batch`` gives what ``extract`` gives: single-scale D2 detection on a
        plain (not 90°-equivariant, unpadded) network."""
        return (
            not self.conf["multiscale"]
            and self.conf["detector"] == "d2"
            and not self.pad_to
            and self.group == 1
        )

    def extract_batch(
        self,
        x: np.ndarray,
        shapes: list[tuple[int, int]],
        sizes: list[tuple[int, int]],
        factors: list[float],
    ) -> list[dict[str, Features]]:
        """Single-scale D2 extraction of a batch: one forward pass for B same-shaped inputs
        (``network_input`` of ``resize_bounded`` images: their (h, w) ``shapes``, original
        (w, h) ``sizes`` and resize ``factors``). Equals ``extract`` image by image."""
        if not self.batchable:
            raise ValueError("extract_batch needs single-scale D2 detection on a plain network")
        t0 = time.perf_counter()
        out = []
        for maps, shape, size, f in zip(self._dense(x), shapes, sizes, factors):
            per_head: dict[str, list] = {h: [] for h in self.heads}
            if min(shape) >= 2 * self.net.stride + 1:
                for name, fmap in maps.items():
                    det = hard_detection(fmap, self.conf["edge_threshold"])
                    per_head[name].append(self._points(fmap, det, shape, size, 1.0 / f, 0))
            out.append(self._assemble(per_head, size))
        self.timings["extract"] = time.perf_counter() - t0
        return out


def _point_heads(net: torch.nn.Module, heads: list[str]):
    """(weight (ΣC_out × 9·C_in), bias, dilation, per-head C_out) when every head is a 3×3 conv
    (stride 1, 'same' padding) followed by ReLU; else None (then heads run densely)."""
    weights, biases, sizes, dil = [], [], [], set()
    for name in heads:
        head = net.heads[name]
        layers = [m for m in head.children() if not isinstance(m, nn.Identity)]
        if len(layers) != 2 or not isinstance(layers[1], nn.ReLU):
            return None
        conv = layers[0]
        if not (
            isinstance(conv, nn.Conv2d)
            and conv.kernel_size == (3, 3)
            and conv.stride == (1, 1)
            and conv.groups == 1
            and conv.padding == conv.dilation
            and conv.dilation[0] == conv.dilation[1]
        ):
            return None
        w = conv.weight.detach()
        weights.append(w.permute(0, 2, 3, 1).reshape(w.shape[0], -1))  # (di, dj, c) order
        b = conv.bias.detach() if conv.bias is not None else torch.zeros_like(w[:, 0, 0, 0])
        biases.append(b)
        sizes.append(w.shape[0])
        dil.add(conv.dilation[0])
    if len(dil) != 1:
        return None
    return torch.cat(weights).t().contiguous(), torch.cat(biases), dil.pop(), sizes


def sample_point_head(
    shared: torch.Tensor, pos: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor, d: int
) -> torch.Tensor:
    """Bilinear samples (N×C_out, fp32, not normalised) of relu(conv3×3(shared)) at float cells
    ``pos`` (i, j), computing the conv only at the (deduplicated) cells the samples read."""
    h, w, c = shared.shape
    if pos.shape[0] == 0:
        return torch.zeros((0, weight.shape[1]), dtype=torch.float32, device=shared.device)
    corners, wts = bilinear_corners(pos, h, w)  # 4×N each
    cells, inverse = torch.unique(corners, return_inverse=True)
    # each cell's 3×3 (dilated) neighbourhood as rows of the zero-padded map, in one gather
    wp = w + 2 * d
    centre = (cells // w + d) * wp + cells % w + d
    taps = torch.tensor(
        [di * d * wp + dj * d for di in (-1, 0, 1) for dj in (-1, 0, 1)], device=cells.device
    )
    padded = F.pad(shared, (0, 0, d, d, d, d)).reshape(-1, c)
    patches = padded[centre[:, None] + taps].reshape(len(cells), 9 * c)
    out = torch.relu(patches @ weight.to(patches.dtype) + bias.to(patches.dtype)).float()
    return (out[inverse] * wts[:, :, None]).sum(0)


def _resize(rgb: np.ndarray, s: float) -> np.ndarray:
    h, w = rgb.shape[:2]
    interp = cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR
    return cv2.resize(rgb, (max(1, round(w * s)), max(1, round(h * s))), interpolation=interp)
