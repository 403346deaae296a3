"""Neighbourhood consistency filter: random matches go, a smooth motion's matches stay."""

from __future__ import annotations

import numpy as np

from rord.geometry.homography import rotation_homography, warp_points
from rord.matching.locality import locality_filter, locality_scores
from rord.types import Matches


def _matches(seed: int = 0, n_good: int = 300, n_bad: int = 100):
    rng = np.random.default_rng(seed)
    H, _ = rotation_homography(137.0, 640, 480)  # rotation-invariant by construction
    H = np.diag([0.6, 0.6, 1.0]) @ H  # and scale
    p0 = rng.uniform(0, [640, 480], (n_good + n_bad, 2))
    p1 = warp_points(H, p0)
    p1[n_good:] = rng.uniform(0, 500, (n_bad, 2))  # outliers
    idx = np.arange(len(p0))
    m = Matches(p0.astype(np.float32), p1.astype(np.float32), idx, idx,
                np.zeros(len(p0), np.float32), np.zeros(len(p0), np.int64))  # fmt: skip
    return m, n_good


def test_locality_filter_keeps_inliers_and_drops_outliers():
    m, n_good = _matches()
    out = locality_filter(m, 8, 2)
    good = out.idx0 < n_good
    assert good.sum() >= 0.97 * n_good
    assert (~good).sum() <= 5  # of 100 random matches
    assert out.info["locality_removed"] == len(m) - len(out)
    np.testing.assert_array_equal(out.idx0, np.sort(out.idx0))  # order kept


def test_locality_scores_by_hand():
    # three points moving together and one whose partner jumped across the image
    p0 = np.array([[0, 0], [1, 0], [0, 1], [1, 1.0]])
    p1 = p0 + 10
    assert locality_scores(p0, p1, 3).tolist() == [3, 3, 3, 3]
    p1[3] = [-50, 80]
    s = locality_scores(p0, p1, 2)
    assert s[3] <= 1 and s[:3].min() >= 1
    assert locality_scores(p0[:1], p1[:1]).tolist() == [0]
