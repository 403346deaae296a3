"""The two data types every layer passes around: an image's ``Features`` and a pair's ``Matches``.

numpy only: no torch, no OpenCV. Extractors return ``{head_name: Features}`` (one set per head
or view); the matcher returns ``Matches``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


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


@dataclass
class Matches:
    """Correspondences between image 0 and image 1.

    ``pts0``/``pts1``: M×2 pixel positions; ``idx0``/``idx1``: indices into each side's keypoints
    (for ensembles, into the concatenation of the heads' keypoints in head order);
    ``distance``: descriptor distance (‖d0 − d1‖, 0…2); ``head``: which head produced it.
    """

    pts0: np.ndarray
    pts1: np.ndarray
    idx0: np.ndarray
    idx1: np.ndarray
    distance: np.ndarray
    head: np.ndarray
    inliers: np.ndarray | None = None
    model: np.ndarray | None = None
    geometry: str = "none"
    info: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.pts0)

    @classmethod
    def empty(cls) -> Matches:
        z2, zi = np.zeros((0, 2), np.float32), np.zeros(0, np.int64)
        return cls(z2, z2.copy(), zi, zi.copy(), np.zeros(0, np.float32), zi.copy())

    def subset(self, keep: np.ndarray) -> Matches:
        return Matches(
            self.pts0[keep],
            self.pts1[keep],
            self.idx0[keep],
            self.idx1[keep],
            self.distance[keep],
            self.head[keep],
        )

    @property
    def num_inliers(self) -> int:
        return int(self.inliers.sum()) if self.inliers is not None else 0
