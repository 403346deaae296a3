"""OpenCV's SIFT (RootSIFT descriptors) and ORB behind rord's extractor interface."""

from __future__ import annotations

import time

import cv2
import numpy as np

from rord.conf import merge_conf
from rord.io.images import to_rgb_uint8
from rord.types import Features


class OpenCVExtractor:
    """SIFT (RootSIFT-normalised) or ORB (bits as ±1 vectors) behind the DenseExtractor API."""

    default_conf = {"max_keypoints": 4096, "root": True, "device": "cpu"}

    def __init__(self, kind: str, conf: dict | None = None) -> None:
        self.kind = kind
        self.conf = merge_conf(self.default_conf, conf)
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
