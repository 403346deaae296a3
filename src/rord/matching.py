"""Matching: mutual nearest neighbours, the correspondence ensemble, geometric verification."""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
import torch

from rord.features import Features
from rord.utils import merge_conf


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


def mutual_nn(
    d0: np.ndarray | torch.Tensor,
    d1: np.ndarray | torch.Tensor,
    ratio: float | None = None,
    max_distance: float | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mutual nearest neighbours of L2-normalised descriptors (rows).

    Returns (idx0, idx1, distance). Optional Lowe ratio test on distances and a distance cap.
    Works on numpy arrays or CPU/GPU tensors.
    """
    a = torch.as_tensor(d0, dtype=torch.float32)
    b = torch.as_tensor(d1, dtype=torch.float32).to(a.device)
    if a.shape[0] == 0 or b.shape[0] == 0 or a.shape[1] != b.shape[1]:
        z = np.zeros(0, np.int64)
        return z, z.copy(), np.zeros(0, np.float32)
    sim = a @ b.t()
    nn01 = sim.argmax(dim=1)
    nn10 = sim.argmax(dim=0)
    ids0 = torch.arange(a.shape[0], device=a.device)
    mutual = nn10[nn01] == ids0
    dist = torch.sqrt(torch.clamp(2 - 2 * sim[ids0, nn01], min=0))
    keep = mutual
    if ratio is not None and b.shape[0] > 1:
        top2 = sim.topk(2, dim=1).values
        d2 = torch.sqrt(torch.clamp(2 - 2 * top2, min=0))
        keep = keep & (d2[:, 0] < ratio * d2[:, 1])
    if max_distance is not None:
        keep = keep & (dist <= max_distance)
    i0 = ids0[keep]
    return i0.cpu().numpy(), nn01[keep].cpu().numpy(), dist[keep].cpu().numpy().astype(np.float32)


def cyclic_shift(d: np.ndarray, k: int, group: int) -> np.ndarray:
    """Descriptors (N×(C·group)) with their orientation axis shifted by k: the descriptor the same
    point would have after a k·90° image rotation (for 90°-equivariant networks)."""
    n = len(d)
    return np.roll(d.reshape(n, -1, group), k, axis=2).reshape(n, -1)


def mutual_nn_oriented(
    d0: np.ndarray,
    d1: np.ndarray,
    group: int,
    ratio: float | None = None,
    max_distance: float | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """MNN under the relative orientation (0…group-1 steps of 360°/group) that gives the most
    mutual matches — a global orientation vote, cheap because only the matcher runs 4 times."""
    best = None
    for k in range(group):
        res = mutual_nn(d0, cyclic_shift(d1, k, group), ratio, max_distance)
        if best is None or len(res[0]) > len(best[0]):
            best = (*res, k)
    return best


def match_heads(
    f0: dict[str, Features], f1: dict[str, Features], conf: dict | None = None
) -> Matches:
    """MNN per head; with several heads, the correspondence ensemble.

    Ensemble rule 'distance' (the paper's): pool every head's MNN matches and keep the
    ``keep_fraction`` with the lowest descriptor distance. Duplicate correspondences (the same
    pixel pair found by two heads, within 1 px) are merged first.
    """
    conf = merge_conf(ENSEMBLE_CONF, conf)
    heads = [h for h in f0 if h in f1]
    parts = []
    orientation: dict[str, int] = {}
    off0 = off1 = 0
    for hi, h in enumerate(heads):
        a, b = f0[h], f1[h]
        if a.group > 1 and a.group == b.group:
            i0, i1, dist, k = mutual_nn_oriented(
                a.descriptors, b.descriptors, a.group, conf["ratio"], conf["max_distance"]
            )
            orientation[h] = k * 360 // a.group
        else:
            i0, i1, dist = mutual_nn(
                a.descriptors, b.descriptors, conf["ratio"], conf["max_distance"]
            )
        parts.append(
            Matches(a.xy[i0], b.xy[i1], i0 + off0, i1 + off1, dist, np.full(len(i0), hi, np.int64))
        )
        off0 += len(a)
        off1 += len(b)
    if not parts:
        return Matches.empty()
    m = Matches(
        *[
            np.concatenate([getattr(p, k) for p in parts])
            for k in ("pts0", "pts1", "idx0", "idx1", "distance", "head")
        ]
    )
    if len(heads) > 1 and len(m) > 0:
        m = m.subset(np.argsort(m.distance, kind="stable"))
        if conf["dedup"]:
            key = np.round(np.concatenate([m.pts0, m.pts1], 1)).astype(np.int64)
            _, first = np.unique(key, axis=0, return_index=True)
            m = m.subset(np.sort(first))
        n_keep = int(np.ceil(conf["keep_fraction"] * len(m)))
        m = m.subset(np.arange(n_keep))
    m.info["heads"] = heads
    if orientation:
        m.info["orientation_step_deg"] = orientation
    return m


ENSEMBLE_CONF = {"ratio": None, "max_distance": None, "keep_fraction": 0.5, "dedup": True}

VERIFY_CONF = {"geometry": "homography", "threshold": 3.0, "confidence": 0.999, "max_iters": 10000}
MIN_MATCHES = {"homography": 4, "fundamental": 8, "none": 0}


def verify(m: Matches, conf: dict | None = None) -> Matches:
    """Robust geometric verification (OpenCV USAC MAGSAC++). Too few matches → no model, no inliers."""
    conf = merge_conf(VERIFY_CONF, conf)
    g = conf["geometry"]
    if g not in MIN_MATCHES:
        from rord.errors import RordError

        raise RordError(f"unknown geometry '{g}' (homography, fundamental or none)")
    m.geometry = g
    m.inliers = np.zeros(len(m), bool)
    m.model = None
    if g == "none":
        m.inliers[:] = True
        return m
    if len(m) < MIN_MATCHES[g]:
        m.info["verify"] = f"too few matches for {g} ({len(m)} < {MIN_MATCHES[g]})"
        return m
    p0 = m.pts0.astype(np.float64)
    p1 = m.pts1.astype(np.float64)
    if g == "homography":
        M, mask = cv2.findHomography(
            p0,
            p1,
            cv2.USAC_MAGSAC,
            conf["threshold"],
            maxIters=conf["max_iters"],
            confidence=conf["confidence"],
        )
    else:
        M, mask = cv2.findFundamentalMat(
            p0, p1, cv2.USAC_MAGSAC, conf["threshold"], conf["confidence"], conf["max_iters"]
        )
        if M is not None and M.shape != (3, 3):
            M = M[:3]
    if M is None or mask is None:
        m.info["verify"] = f"{g} estimation failed"
        return m
    m.model = M
    m.inliers = mask.ravel().astype(bool)
    return m
