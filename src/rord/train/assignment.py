"""Ground truth and loss of a learned matcher's training pair (``rord train-matcher``).

Targets per pair come from where each keypoint lands in the other image: keypoint i of A and j
of B match when each is the other's nearest neighbour by the mean of both landing distances and
that is below ``pos``; a keypoint whose landing has no keypoint of the other image within
``neg``, or falls outside it, is unmatched (the dustbin); the rest are ignored. A homography
pair knows every landing; an SfM pair knows those of the 3D points' observations (each projects
into the other camera) and not those of other keypoints, which are then ignored.

The loss is LightGlue's: the negative log of the assignment's probability of each target,
matches and dustbins weighted equally.
"""

from __future__ import annotations

import numpy as np
import torch

from rord.geometry.homography import warp_points
from rord.train.sfm import PointPair, SfmPairs


def correspondence_targets(
    xy0: np.ndarray,
    xy1: np.ndarray,
    p0: np.ndarray,
    p1: np.ndarray,
    size0: tuple[int, int],
    size1: tuple[int, int],
    pos: float,
    neg: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Ground truth of one pair from where each keypoint lands in the other image: ``p0`` M×2
    (A's keypoints in B's pixels), ``p1`` N×2 (B's in A's), NaN where that is not known.
    Returns matched index pairs K×2 and the unmatched masks of A (M) and B (N); keypoints whose
    place in the other image is unknown are neither (ignored by the loss). ``size`` = (w, h)."""
    m, n = len(xy0), len(xy1)
    if m == 0 or n == 0:
        return np.zeros((0, 2), np.int64), np.isfinite(p0).all(1), np.isfinite(p1).all(1)
    d01 = np.linalg.norm(p0[:, None] - xy1[None], axis=2)  # A mapped into B, against B
    d10 = np.linalg.norm(xy0[:, None] - p1[None], axis=2)  # against B mapped into A
    d = np.nan_to_num(0.5 * (d01 + d10), nan=np.inf)
    j = d.argmin(1)
    i = d.argmin(0)
    mutual = i[j] == np.arange(m)
    good = mutual & (d[np.arange(m), j] < pos)
    matches = np.stack([np.nonzero(good)[0], j[good]], 1).astype(np.int64)

    def unmatched(p: np.ndarray, dist: np.ndarray, size: tuple[int, int]) -> np.ndarray:
        far = np.nan_to_num(dist, nan=np.inf).min(1) > neg
        return np.isfinite(p).all(1) & (~_inside(p, size) | far)

    un0 = unmatched(p0, d01, size1) & ~good
    un1 = unmatched(p1, d10.T, size0)
    un1[matches[:, 1]] = False
    return matches, un0, un1


def assignment_targets(
    xy0: np.ndarray,
    xy1: np.ndarray,
    H: np.ndarray,
    size0: tuple[int, int],
    size1: tuple[int, int],
    pos: float,
    neg: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Ground truth of one homography pair (``H`` maps A's pixels to B's); see
    ``correspondence_targets``."""
    p0 = warp_points(H, xy0) if len(xy0) else np.zeros((0, 2))
    p1 = warp_points(np.linalg.inv(H), xy1) if len(xy1) else np.zeros((0, 2))
    return correspondence_targets(xy0, xy1, p0, p1, size0, size1, pos, neg)


def crop_observations(pair: PointPair, sfm: SfmPairs) -> list[tuple[np.ndarray, np.ndarray, int]]:
    """Per crop of an SfM pair: its image's observations of 3D points inside the crop (crop
    pixels), where each point falls in the other crop (NaN behind that camera) and how many
    come first because the other image saw them too, inside its crop; each group is in an order
    fixed by the point ids, so that the first k of both crops are mostly the same points."""
    m, i, j = pair.views
    model = sfm.models[m]

    def side(k: int, o: int, to_k: np.ndarray, to_o: np.ndarray, own: tuple, other: tuple):
        obs, proj = model.projected(k, o)
        obs = obs @ to_k[:2, :2].T + to_k[:2, 2]
        lands = proj @ to_o[:2, :2].T + to_o[:2, 2]
        ids = model.views[k].point_ids
        both = np.isin(ids, model.views[o].point_ids, assume_unique=True) & _inside(lands, other)
        order = np.lexsort(((ids * 2654435761) % 2**32, ~both))
        keep = order[_inside(obs[order], own)]
        return obs[keep], lands[keep], int(both[keep].sum())

    sa, sb = pair.a.shape[1::-1], pair.b.shape[1::-1]  # (w, h)
    return [side(i, j, pair.to_a, pair.to_b, sa, sb), side(j, i, pair.to_b, pair.to_a, sb, sa)]


def _inside(xy: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    w, h = size
    with np.errstate(invalid="ignore"):
        return (xy[:, 0] >= 0) & (xy[:, 0] <= w - 1) & (xy[:, 1] >= 0) & (xy[:, 1] <= h - 1)


def assignment_nll(
    scores: torch.Tensor, matches: np.ndarray, un0: np.ndarray, un1: np.ndarray
) -> torch.Tensor:
    """LightGlue's loss on one (M+1)×(N+1) log-assignment matrix: −log P of the target matches
    and, equally weighted, of the target dustbins."""
    s = scores
    terms = []
    if len(matches):
        terms.append(-s[matches[:, 0], matches[:, 1]].mean())
    dust = []
    if un0.any():
        dust.append(-s[:-1, -1][torch.from_numpy(un0)].mean())
    if un1.any():
        dust.append(-s[-1, :-1][torch.from_numpy(un1)].mean())
    if dust:
        terms.append(torch.stack(dust).mean())
    return torch.stack(terms).mean() if terms else s.sum() * 0.0
