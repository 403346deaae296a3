"""Feature extraction: image → keypoints (x, y, scale), scores, L2-normalised descriptors.

``DenseExtractor`` runs a detect-and-describe network (D2-Net, RoRD, the compact net) single- or
multi-scale the way D2-Net does; ``OpenCVExtractor`` wraps SIFT / ORB behind the same interface.
Every extractor returns ``{head_name: Features}`` so dual-head models feed the correspondence
ensemble directly.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from rord.detection import bilinear_corners, hard_detection, refine, sample_descriptors
from rord.errors import RordError
from rord.image_io import to_rgb_uint8
from rord.utils import atomic_write_bytes, merge_conf

CAFFE_MEAN_BGR = np.array([103.939, 116.779, 123.68], dtype=np.float32)
TORCH_MEAN = np.array([0.485, 0.456, 0.406], dtype=np.float32)
TORCH_STD = np.array([0.229, 0.224, 0.225], dtype=np.float32)


@dataclass
class Features:
    """Local features of one image. keypoints: N×3 (x right, y down, scale), pixels."""

    keypoints: np.ndarray
    scores: np.ndarray
    descriptors: np.ndarray
    image_size: tuple[int, int] = (0, 0)  # (width, height)
    group: int = 1  # 4: descriptors are C×4 with a cyclic orientation axis (90°-equivariant nets)
    extra: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.keypoints = np.asarray(self.keypoints, np.float32).reshape(-1, 3)
        self.scores = np.asarray(self.scores, np.float32).reshape(-1)
        n = len(self.keypoints)
        d = np.asarray(self.descriptors, np.float32)
        self.descriptors = d if d.ndim == 2 and len(d) == n else d.reshape(n, -1)
        if len(self.scores) != n:
            raise ValueError("keypoints and scores differ in length")

    def __len__(self) -> int:
        return len(self.keypoints)

    @property
    def xy(self) -> np.ndarray:
        return self.keypoints[:, :2]

    def subset(self, idx: np.ndarray) -> Features:
        return Features(
            self.keypoints[idx],
            self.scores[idx],
            self.descriptors[idx],
            self.image_size,
            self.group,
        )

    def top_k(self, k: int | None) -> Features:
        if k is None or len(self) <= k:
            return self
        return self.subset(np.argsort(-self.scores, kind="stable")[:k])

    def save_npz(self, path: str | Path) -> None:
        """Write D2-Net's extract_features.py layout (keypoints, scores, descriptors)."""
        import io

        buf = io.BytesIO()
        np.savez(
            buf,
            keypoints=self.keypoints,
            scores=self.scores,
            descriptors=self.descriptors,
            image_size=np.array(self.image_size, np.int32),
            group=np.array(self.group, np.int32),
        )
        atomic_write_bytes(path, buf.getvalue())

    @classmethod
    def load_npz(cls, path: str | Path) -> Features:
        try:
            with np.load(path, allow_pickle=False) as z:
                kp = z["keypoints"]
                if kp.ndim == 2 and kp.shape[1] == 2:
                    kp = np.concatenate([kp, np.ones((len(kp), 1), kp.dtype)], 1)
                scores = z["scores"] if "scores" in z else np.ones(len(kp), np.float32)
                size = tuple(int(v) for v in z["image_size"]) if "image_size" in z else (0, 0)
                group = int(z["group"]) if "group" in z else 1
                return cls(kp[:, :3], scores, z["descriptors"], size, group)
        except (OSError, KeyError, ValueError) as e:
            raise RordError(f"cannot read features from {path}: {e}") from None


def concat_heads(feats: dict[str, Features]) -> tuple[Features, np.ndarray]:
    """All heads' features in one set, and the head index of each keypoint (for output files)."""
    names = list(feats)
    parts = [feats[n] for n in names]
    kp = np.concatenate([p.keypoints for p in parts]) if parts else np.zeros((0, 3))
    sc = np.concatenate([p.scores for p in parts]) if parts else np.zeros(0)
    dims = {p.descriptors.shape[1] for p in parts if len(p)}
    if len(dims) > 1:
        desc = np.zeros((len(kp), 0), np.float32)
    else:
        desc = np.concatenate([p.descriptors for p in parts]) if parts else np.zeros((0, 0))
    head = np.concatenate([np.full(len(p), i, np.int16) for i, p in enumerate(parts)])
    size = parts[0].image_size if parts else (0, 0)
    return Features(kp, sc, desc, size, parts[0].group if parts else 1), head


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


class DenseExtractor:
    """D2-Net-style extraction with any ``DenseNet`` (single- or multi-scale)."""

    default_conf = {
        "heads": None,  # which heads to run (None: all)
        "max_edge": 1600,
        "max_sum_edges": 2800,
        "multiscale": False,
        "scales": [0.5, 1.0, 2.0],
        "edge_threshold": 5.0,
        "max_keypoints": None,  # top-k by score per head
        "device": "auto",
        "precision": "auto",  # 'fp32' | 'bf16' | 'fp16' | 'auto' (bf16 on CPU, fp16 on GPU)
        "preprocessing": None,  # default: the network's own
        # 'd2': maxima of the feature map (D2-Net); 'dog': OpenCV's DoG detector, every head
        # describing the same points (sharper localisation, and lets the heads vote on matches)
        "detector": "d2",
    }

    def __init__(self, net: torch.nn.Module, conf: dict | None = None) -> None:
        self.conf = merge_conf(self.default_conf, conf)
        self.device = resolve_device(self.conf["device"])
        self.group = getattr(net, "group", 1)
        self.pad_to = getattr(net, "pad_to", 0)
        if hasattr(net, "heads") and self.group > 1:
            from rord.models.equivariant import to_plain

            net = to_plain(net)  # same function, standard fast kernels
        from rord.models.base import fold_batchnorm

        self.net = fold_batchnorm(net).eval().to(self.device)
        self.heads = self.conf["heads"] or list(net.head_names)
        prec = self.conf["precision"]
        if prec == "auto":
            prec = "bf16" if self.device.type == "cpu" else "fp16"
        self.precision = prec
        # CPU bf16: the whole net in bf16 (no autocast casts between layers), channels-last
        self.cast = torch.bfloat16 if self.device.type == "cpu" and prec == "bf16" else None
        if self.device.type == "cpu":
            self.net = self.net.to(memory_format=torch.channels_last)
            if self.cast is not None:
                self.net = self.net.to(self.cast)
        self.point_heads = _point_heads(self.net, self.heads)
        self.timings: dict[str, float] = {}

    # -- network -------------------------------------------------------------------------
    def _run(self, fn, x: np.ndarray):
        """``fn(input tensor)`` under this extractor's device, precision and memory format."""
        t = torch.from_numpy(x)[None].to(self.device)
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

    def _dense(self, x: np.ndarray) -> dict[str, torch.Tensor]:
        out = self._run(lambda t: self.net(t, self.heads), x)
        # h×w×C views: channels-last memory makes this permute free
        return {k: v[0].permute(1, 2, 0) for k, v in out.items()}

    def working_image(self, image: np.ndarray) -> tuple[np.ndarray, float]:
        """uint8 RGB at the resolution the network sees (bounded by max_edge/max_sum_edges)."""
        rgb = to_rgb_uint8(image)
        h0, w0 = rgb.shape[:2]
        f = bounded_size(w0, h0, self.conf["max_edge"], self.conf["max_sum_edges"])
        if f < 1.0:
            rgb = cv2.resize(rgb, (round(w0 * f), round(h0 * f)), interpolation=cv2.INTER_AREA)
        return rgb, f

    def _input(self, rgb: np.ndarray) -> np.ndarray:
        x = preprocess(rgb, self.conf["preprocessing"] or self.net.preprocessing)
        if self.pad_to:  # sides 1 mod pad_to: strided sampling commutes with 90° rotations
            ph = (1 - x.shape[1]) % self.pad_to
            pw = (1 - x.shape[2]) % self.pad_to
            x = np.pad(x, ((0, 0), (0, ph), (0, pw)))
        return x

    def dense_maps(self, rgb: np.ndarray) -> dict[str, torch.Tensor]:
        """The heads' h×w×C feature maps of one uint8 RGB image (no resizing)."""
        return self._dense(self._input(rgb))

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
            out = self._extract_dog(rgb, f, (w0, h0))
        elif self.conf["detector"] == "d2":
            out = self._extract_d2(rgb, f, (w0, h0))
        else:
            raise RordError(f"unknown detector {self.conf['detector']!r} (d2 or dog)")
        self.timings["extract"] = time.perf_counter() - t0
        return out

    def _extract_dog(self, rgb: np.ndarray, f: float, size: tuple[int, int]) -> dict:
        """DoG keypoints (sub-pixel, scale-space) described by every head at the same points."""
        if self.conf["multiscale"]:
            raise RordError("multiscale extraction needs detector 'd2' (the DoG is multi-scale)")
        gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
        xy, kp_size, response = dog_keypoints(gray, self.conf["max_keypoints"])
        desc = self.describe(rgb, xy)
        kp = np.concatenate([xy / f, kp_size[:, None] / f], 1)
        return {name: Features(kp, response, desc[name], size, self.group) for name in self.heads}

    def _extract_d2(self, rgb: np.ndarray, f: float, size: tuple[int, int]) -> dict:
        w0, h0 = size
        scales = sorted(self.conf["scales"]) if self.conf["multiscale"] else [1.0]
        per_head: dict[str, list] = {h: [] for h in self.heads}
        prev: dict[str, torch.Tensor] = {}
        banned: dict[str, torch.Tensor] = {}
        for level, s in enumerate(scales):
            img = rgb if s == 1.0 else _resize(rgb, s)
            hs, ws = img.shape[:2]
            if min(hs, ws) < 2 * self.net.stride + 1:
                continue
            dense = self.dense_maps(img)
            for name, fmap in dense.items():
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
                ij = det.nonzero()
                pos, keep = refine(fmap, ij)
                px = pos[:, 1] * self.net.stride + self.net.offset
                py = pos[:, 0] * self.net.stride + self.net.offset
                keep &= (px <= img.shape[1] - 1) & (py <= img.shape[0] - 1)  # not in the padding
                pos, ij = pos[keep], ij[keep]
                desc = sample_descriptors(fmap, pos)
                score = fmap[ij[:, 0], ij[:, 1]].float().max(dim=1).values / (level + 1)
                x = px[keep] * (w0 / img.shape[1])
                y = py[keep] * (h0 / img.shape[0])
                kp = torch.stack([x, y, torch.full_like(x, 1.0 / (s * f))], dim=1)
                per_head[name].append((kp.cpu(), score.cpu(), desc.cpu()))
        out = {}
        for name, parts in per_head.items():
            if parts:
                kp = torch.cat([p[0] for p in parts]).numpy()
                sc = torch.cat([p[1] for p in parts]).numpy()
                de = torch.cat([p[2] for p in parts]).numpy()
            else:
                dim = getattr(self.net, "descriptor_dim", 0)
                kp, sc, de = np.zeros((0, 3)), np.zeros(0), np.zeros((0, dim))
            feats = Features(kp, sc, de, (w0, h0), self.group).top_k(self.conf["max_keypoints"])
            out[name] = feats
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


def dog_keypoints(
    gray: np.ndarray, max_keypoints: int | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Difference-of-Gaussians keypoints (OpenCV's SIFT detector): positions N×2, size N, response N.

    Why: scale-space extrema with sub-pixel refinement localise to ~1 px where maxima of a stride-4
    feature map localise to ~2–3 px. SIFT reports a point once per dominant orientation; positions
    are deduplicated, since our descriptors carry orientation themselves.
    """
    # precise upscale: OpenCV's default 2× upsampling of the first octave shifts every keypoint by a
    # fraction of a pixel (measured here: 0.69 → 0.20 px corner error on the 135° demo)
    sift = cv2.SIFT_create(nfeatures=max_keypoints or 0, enable_precise_upscale=True)
    kps = sift.detect(gray, None)
    if not kps:
        z = np.zeros(0, np.float32)
        return np.zeros((0, 2), np.float32), z, z.copy()
    xy = np.array([k.pt for k in kps], np.float32)
    _, first = np.unique(np.round(xy, 2), axis=0, return_index=True)
    first = np.sort(first)
    size = np.array([kps[i].size for i in first], np.float32)
    response = np.array([kps[i].response for i in first], np.float32)
    return xy[first], size, response


def _resize(rgb: np.ndarray, s: float) -> np.ndarray:
    h, w = rgb.shape[:2]
    interp = cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR
    return cv2.resize(rgb, (max(1, round(w * s)), max(1, round(h * s))), interpolation=interp)


class OpenCVExtractor:
    """SIFT (RootSIFT-normalised) or ORB (bits as ±1 vectors) behind the DenseExtractor API."""

    default_conf = {"max_keypoints": 4096, "root": True, "device": "cpu"}

    def __init__(self, kind: str, conf: dict | None = None) -> None:
        self.kind = kind
        self.conf = merge_conf(self.default_conf, conf, strict=False)
        self.heads = [kind]
        self.timings: dict[str, float] = {}
        n = self.conf["max_keypoints"] or 0
        if kind == "sift":
            self.cv = cv2.SIFT_create(nfeatures=n)
        elif kind == "orb":
            self.cv = cv2.ORB_create(nfeatures=n or 4096)
        else:
            raise ValueError(kind)

    def extract(self, image: np.ndarray) -> dict[str, Features]:
        t0 = time.perf_counter()
        rgb = to_rgb_uint8(image)
        gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
        kps, desc = self.cv.detectAndCompute(gray, None)
        h, w = gray.shape
        if desc is None or len(kps) == 0:
            dim = 128 if self.kind == "sift" else 256
            feats = Features(np.zeros((0, 3)), np.zeros(0), np.zeros((0, dim)), (w, h))
        else:
            kp = np.array([[k.pt[0], k.pt[1], k.size] for k in kps], np.float32)
            sc = np.array([k.response for k in kps], np.float32)
            if self.kind == "sift":
                d = desc.astype(np.float32)
                if self.conf["root"]:
                    d = np.sqrt(d / (np.abs(d).sum(1, keepdims=True) + 1e-8))
                d /= np.linalg.norm(d, axis=1, keepdims=True) + 1e-8
            else:
                bits = np.unpackbits(desc, axis=1).astype(np.float32) * 2 - 1
                d = bits / np.sqrt(bits.shape[1])
            feats = Features(kp, sc, d, (w, h))
        self.timings["extract"] = time.perf_counter() - t0
        return {self.kind: feats}


class RotatedViews:
    """Adds features extracted from copies of the image turned by the given angles (e.g. 45°).

    Keypoints are mapped back to the original image; the sets are named ``head@angle`` and the
    matcher pairs them with the other image's upright sets. With a 90°-equivariant network, one
    45° view halves the largest rotation a head has to absorb (45° → 22.5°).

    With the DoG detector the turned copy is only described, at the upright keypoints, and
    ``crop`` < 1 keeps the central part of the enlarged canvas (0.8: 64 % of its area, which
    drops only points near the image corners, whose upright descriptors remain).
    """

    def __init__(self, base, angles: list[float], border: float = 8.0, crop: float = 1.0) -> None:
        if not 0 < crop <= 1:
            raise ValueError("crop must be in (0, 1]")
        self.base = base
        self.angles = [a for a in angles if a % 360]
        self.border = border
        self.crop = crop
        self.shared = getattr(base, "conf", {}).get("detector") == "dog"
        self.heads = list(base.heads) + [f"{h}@{int(a)}" for a in self.angles for h in base.heads]
        self.timings: dict[str, float] = {}

    def _view(self, angle: float, w: int, h: int) -> tuple[np.ndarray, tuple[int, int]]:
        from rord.geometry import rotation_homography

        H, (nw, nh) = rotation_homography(angle, w, h)
        if self.crop == 1.0:
            return H, (nw, nh)
        cw, ch = max(1, round(nw * self.crop)), max(1, round(nh * self.crop))
        shift = np.array([[1, 0, (cw - nw) / 2], [0, 1, (ch - nh) / 2], [0, 0, 1.0]])
        return shift @ H, (cw, ch)

    def extract(self, image: np.ndarray) -> dict[str, Features]:
        from rord.geometry import warp_points

        t0 = time.perf_counter()
        rgb = to_rgb_uint8(image)
        h, w = rgb.shape[:2]
        out = dict(self.base.extract(rgb))
        if self.shared:
            work, f = self.base.working_image(rgb)
            wh, ww = work.shape[:2]
            up = out[self.base.heads[0]]
            for a in self.angles:
                H, (nw, nh) = self._view(a, ww, wh)
                turned = cv2.warpPerspective(work, H, (nw, nh), flags=cv2.INTER_LINEAR)
                xy = warp_points(H, up.xy * f)
                b = self.border
                ok = (xy[:, 0] >= b) & (xy[:, 0] <= nw - 1 - b)
                ok &= (xy[:, 1] >= b) & (xy[:, 1] <= nh - 1 - b)
                desc = self.base.describe(turned, xy[ok])
                for name in self.base.heads:
                    out[f"{name}@{int(a)}"] = Features(
                        up.keypoints[ok], up.scores[ok], desc[name], (w, h), up.group
                    )
            self.timings["extract"] = time.perf_counter() - t0
            return out
        for a in self.angles:
            H, (nw, nh) = self._view(a, w, h)
            turned = cv2.warpPerspective(rgb, H, (nw, nh), flags=cv2.INTER_LINEAR)
            Hinv = np.linalg.inv(H)
            for name, f in self.base.extract(turned).items():
                xy = warp_points(Hinv, f.xy)
                b = self.border
                ok = np.all(np.isfinite(xy), 1)
                ok &= (
                    (xy[:, 0] >= b)
                    & (xy[:, 0] <= w - 1 - b)
                    & (xy[:, 1] >= b)
                    & (xy[:, 1] <= h - 1 - b)
                )
                kp = np.concatenate([xy[ok], f.keypoints[ok, 2:]], 1)
                out[f"{name}@{int(a)}"] = Features(
                    kp, f.scores[ok], f.descriptors[ok], (w, h), f.group
                )
        self.timings["extract"] = time.perf_counter() - t0
        return out
