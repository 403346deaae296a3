"""Shared plumbing for third-party peer extractors: options, resizing, timing, ``Features``.

Every peer behaves like rord's own extractors: ``.heads`` (one name), ``.timings["extract"]``
and ``.extract(rgb) -> {name: Features}`` with keypoints N×3 (x, y, scale) in the pixels of the
image given, scores N and L2-normalised descriptors N×D.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Iterator

import cv2
import numpy as np
import torch
import torch.hub as hub

from rord.conf import merge_conf
from rord.errors import RordError
from rord.extractors.dense import bounded_size, rescale_points, resolve_device
from rord.io.images import to_rgb_uint8
from rord.types import Features

PEER_CONF = {
    "device": "cpu",
    "max_keypoints": 2048,  # top-k by the peer's own score; None: the peer's own limit
    "max_edge": 1600,  # longer edge is downscaled to this (keypoints mapped back)
    "multiscale": False,  # accepted for CLI symmetry; no peer here has a multi-scale mode
    "detection_threshold": None,  # None: the peer's published default
}


class NetworkBlocked(RordError):
    """A peer tried to download something: rord's peers must run from packaged weights."""


@contextlib.contextmanager
def no_downloads() -> Iterator[None]:
    """Make torch.hub downloads fail loudly while a peer is built (offline guarantee)."""

    def refuse(*args, **kwargs):
        url = args[0] if args else kwargs.get("url", "?")
        raise NetworkBlocked(f"peer tried to download {url}; rord peers use packaged weights only")

    saved = {n: getattr(hub, n) for n in ("download_url_to_file", "load_state_dict_from_url")}
    for n in saved:
        setattr(hub, n, refuse)
    try:
        yield
    finally:
        for n, f in saved.items():
            setattr(hub, n, f)


class PeerExtractor:
    """Base class: subclasses implement ``_detect(rgb) -> (xy N×2, scores N, desc N×D)``."""

    name = "peer"
    descriptor_dim = 0
    default_threshold: float = 0.0

    def __init__(self, conf: dict | None = None) -> None:
        self.conf = merge_conf(PEER_CONF, conf)
        if self.conf["multiscale"]:
            raise RordError(f"model '{self.name}' has no multi-scale mode (drop --multiscale)")
        mk = self.conf["max_keypoints"]
        if mk is not None and (not isinstance(mk, int) or mk < 1):
            raise RordError(f"max_keypoints must be a positive integer, got {mk!r}")
        self.device = resolve_device(self.conf["device"])
        th = self.conf["detection_threshold"]
        self.threshold = self.default_threshold if th is None else float(th)
        self.heads = [self.name]
        self.timings: dict[str, float] = {}

    def _detect(self, rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        raise NotImplementedError

    def extract(self, image: np.ndarray) -> dict[str, Features]:
        t0 = time.perf_counter()
        rgb = to_rgb_uint8(image)
        h0, w0 = rgb.shape[:2]
        f = bounded_size(w0, h0, self.conf["max_edge"], None)
        if f < 1.0:
            rgb = cv2.resize(rgb, (round(w0 * f), round(h0 * f)), interpolation=cv2.INTER_AREA)
        h1, w1 = rgb.shape[:2]
        with torch.inference_mode():
            xy, scores, desc = self._detect(rgb)
        xy = np.asarray(xy, np.float32).reshape(-1, 2)
        desc = np.asarray(desc, np.float32).reshape(len(xy), -1)
        if len(xy) == 0:
            desc = np.zeros((0, self.descriptor_dim), np.float32)
        xy = rescale_points(xy, (w1, h1), (w0, h0))
        desc /= np.linalg.norm(desc, axis=1, keepdims=True) + 1e-12
        kp = np.concatenate([xy, np.full((len(xy), 1), 1.0 / f, np.float32)], axis=1)
        feats = Features(kp, scores, desc, (w0, h0)).top_k(self.conf["max_keypoints"])
        self.timings["extract"] = time.perf_counter() - t0
        return {self.name: feats}

    # helpers for subclasses
    def _placed(self, net: torch.nn.Module) -> torch.nn.Module:
        """``net`` in eval mode on the extractor's device; on the CPU in channels-last layout,
        where oneDNN's convolutions run faster for the same output (at 1024×768 on an AVX2 CPU:
        ALIKED 1.51 → 1.02 s, DISK −9 %, XFeat −28 %)."""
        net = net.eval().to(self.device)
        return net.to(memory_format=torch.channels_last) if self._on_cpu() else net

    def _on_cpu(self) -> bool:
        return torch.device(self.device).type == "cpu"

    def _tensor(self, rgb: np.ndarray) -> torch.Tensor:
        """uint8 H×W×3 → 1×3×H×W float in [0, 1] on the extractor's device (channels-last on
        the CPU, as ``_placed`` lays out the net)."""
        t = torch.from_numpy(np.ascontiguousarray(rgb)).permute(2, 0, 1)[None]
        t = t.to(self.device).float().div_(255.0)
        return t.contiguous(memory_format=torch.channels_last) if self._on_cpu() else t
