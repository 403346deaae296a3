"""Neighbourhood consistency of matches (no model fit): keep a match when its neighbours agree.

A correct match's nearby matches in image 0 mostly land near its partner in image 1, whatever the
rotation, scale or viewpoint (the motion is locally smooth); a wrong match's neighbours scatter.
``locality_filter`` keeps match i when at least ``min_shared`` of its ``k`` nearest matches in
image 0 (by pixel distance) are also among its ``k`` nearest matches in image 1 — the rank test of
Locality Preserving Matching (Ma et al., IJCV 2019) in its simplest form. It runs on the raw matches
before any RANSAC, with KD-trees: O(n log n).
"""

from __future__ import annotations

import numpy as np

from rord.types import Matches


def locality_scores(pts0: np.ndarray, pts1: np.ndarray, k: int = 8) -> np.ndarray:
    """For each match, how many of its k nearest matches in image 0 are among its k nearest in
    image 1 (0…k)."""
    from scipy.spatial import cKDTree

    n = len(pts0)
    if n < 2:
        return np.zeros(n, np.int64)
    k = min(k, n - 1)
    _, nb0 = cKDTree(np.asarray(pts0, np.float64)).query(pts0, k + 1)
    _, nb1 = cKDTree(np.asarray(pts1, np.float64)).query(pts1, k + 1)
    nb0, nb1 = np.asarray(nb0)[:, 1:], np.asarray(nb1)[:, 1:]  # drop the point itself
    # shared neighbours per row: sort both rows, count equal entries
    a = np.sort(nb0, axis=1)
    b = np.sort(nb1, axis=1)
    shared = np.zeros(n, np.int64)
    for j in range(k):
        col = a[:, j : j + 1]
        shared += np.any(b == col, axis=1)
    return shared


def locality_filter(m: Matches, k: int = 8, min_shared: int = 2) -> Matches:
    """The matches whose neighbourhoods agree (see module doc); order and info kept."""
    if len(m) <= min_shared:
        return m
    keep = locality_scores(m.pts0, m.pts1, k) >= min_shared
    out = m.subset(keep)
    out.info = dict(m.info) | {"locality_removed": int((~keep).sum())}
    return out
