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
    if d0.shape[0] == 0 or d1.shape[0] == 0 or d0.shape[1] != d1.shape[1]:
        z = np.zeros(0, np.int64)
        return z, z.copy(), np.zeros(0, np.float32)
    if isinstance(d0, np.ndarray) and isinstance(d1, np.ndarray):
        return _mutual_nn_numpy(d0, d1, ratio, max_distance)
    a = torch.as_tensor(d0, dtype=torch.float32)
    b = torch.as_tensor(d1, dtype=torch.float32).to(a.device)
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


def _mutual_nn_numpy(
    d0: np.ndarray, d1: np.ndarray, ratio: float | None, max_distance: float | None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The same on CPU arrays: numpy's argmax is ~10× faster than torch's here."""
    sim = np.asarray(d0, np.float32) @ np.asarray(d1, np.float32).T
    nn01 = sim.argmax(axis=1)
    nn10 = sim.argmax(axis=0)
    ids0 = np.arange(len(d0))
    keep = nn10[nn01] == ids0
    dist = np.sqrt(np.clip(2 - 2 * sim[ids0, nn01], 0, None))
    if ratio is not None and sim.shape[1] > 1:
        top2 = -np.partition(-sim, 1, axis=1)[:, :2]
        d2 = np.sqrt(np.clip(2 - 2 * top2, 0, None))
        keep &= d2[:, 0] < ratio * d2[:, 1]
    if max_distance is not None:
        keep &= dist <= max_distance
    return ids0[keep], nn01[keep], dist[keep].astype(np.float32)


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
    Rule 'consensus' (heads that describe the same keypoints): each head's MNN matches pass a
    ratio test (``consensus_ratio``) and a match is kept when at least two heads found it.
    'auto' picks consensus when the heads share keypoints, else the paper's rule.
    """
    conf = merge_conf(ENSEMBLE_CONF, conf)
    heads = [h for h in f0 if h in f1 and VIEW_SEP not in h]
    rule = conf["rule"]
    if rule == "auto":
        rule = (
            "consensus"
            if len(heads) > 1 and _shared(f0, heads) and _shared(f1, heads)
            else "distance"
        )
    if rule not in ("distance", "consensus"):
        from rord.errors import RordError

        raise RordError(f"unknown ensemble rule '{rule}' (auto, distance or consensus)")
    ratio = conf["consensus_ratio"] if rule == "consensus" and len(heads) > 1 else conf["ratio"]
    off0, off1 = _offsets(f0), _offsets(f1)
    parts = []
    orientation: dict[str, int] = {}
    for hi, h in enumerate(heads):
        # a head's features may come with extra views (the image turned by 45°, see
        # rord.features.RotatedViews); the view pairing with the most matches wins
        best = None
        for n0, n1 in _view_pairs(h, f0, f1):
            a, b = f0[n0], f1[n1]
            if a.group > 1 and a.group == b.group:
                i0, i1, dist, k = mutual_nn_oriented(
                    a.descriptors, b.descriptors, a.group, ratio, conf["max_distance"]
                )
            else:
                (i0, i1, dist), k = (
                    mutual_nn(a.descriptors, b.descriptors, ratio, conf["max_distance"]),
                    0,
                )
            if best is None or len(i0) > len(best[2]):
                best = (n0, n1, i0, i1, dist, k * 360 // max(a.group, 1))
        n0, n1, i0, i1, dist, angle = best
        if f0[h].group > 1 or n0 != h or n1 != h:
            orientation[h] = angle + _view_angle(n1) - _view_angle(n0)
        a, b = f0[n0], f1[n1]
        parts.append(
            Matches(
                a.xy[i0],
                b.xy[i1],
                i0 + off0[n0],
                i1 + off1[n1],
                dist,
                np.full(len(i0), hi, np.int64),
            )
        )
    if not parts:
        return Matches.empty()
    m = Matches(
        *[
            np.concatenate([getattr(p, k) for p in parts])
            for k in ("pts0", "pts1", "idx0", "idx1", "distance", "head")
        ]
    )
    if rule == "consensus" and len(m) > 0:
        m = m.subset(np.argsort(m.distance, kind="stable"))
        key = np.ascontiguousarray(np.concatenate([m.pts0, m.pts1], 1).astype(np.float32))
        _, first, votes = np.unique(
            key.view(np.dtype((np.void, 16))).ravel(), return_index=True, return_counts=True
        )
        m = m.subset(np.sort(first[votes >= 2]))  # the lowest-distance record of each
    elif len(heads) > 1 and len(m) > 0:
        m = m.subset(np.argsort(m.distance, kind="stable"))
        if conf["dedup"]:
            key = np.round(np.concatenate([m.pts0, m.pts1], 1)).astype(np.int64)
            _, first = np.unique(key, axis=0, return_index=True)
            m = m.subset(np.sort(first))
        n_keep = int(np.ceil(conf["keep_fraction"] * len(m)))
        m = m.subset(np.arange(n_keep))
    m.info["heads"] = heads
    m.info["ensemble_rule"] = rule if len(heads) > 1 else "none"
    if orientation:
        m.info["orientation_step_deg"] = orientation
    return m


VIEW_SEP = "@"


def _view_angle(name: str) -> int:
    return int(name.split(VIEW_SEP)[1]) if VIEW_SEP in name else 0


def _view_pairs(h: str, f0: dict, f1: dict) -> list[tuple[str, str]]:
    pairs = [(h, h)]
    for n in f1:
        if n.startswith(h + VIEW_SEP):
            pairs.append((h, n))
    for n in f0:
        if n.startswith(h + VIEW_SEP):
            pairs.append((n, h))
    return pairs


def _shared(feats: dict[str, Features], heads: list[str]) -> bool:
    """Whether all heads describe the same keypoints (a shared detector)."""
    ref = feats[heads[0]].keypoints
    return all(np.array_equal(feats[h].keypoints, ref) for h in heads[1:])


def _offsets(feats: dict[str, Features]) -> dict[str, int]:
    """Start of each named set in the concatenation of all sets (rord.features.concat_heads)."""
    out, total = {}, 0
    for name, f in feats.items():
        out[name] = total
        total += len(f)
    return out


ENSEMBLE_CONF = {
    "rule": "auto",  # 'distance' (the paper's), 'consensus', 'auto' (see match_heads)
    "ratio": None,
    "max_distance": None,
    "keep_fraction": 0.5,  # rule 'distance'
    "dedup": True,  # rule 'distance'
    "consensus_ratio": 0.95,  # rule 'consensus': each head's ratio test
}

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
