"""Guided matching: match again along the epipolar lines of a first estimate.

``GuidedMatcher(inner)`` wraps a two-stage matcher whose heads share keypoints (rord's DoG models):
1. the inner matcher's matches give a fundamental matrix (robust fit, ``fit_threshold`` px);
2. the best similarity over heads, views and 90° shifts (``rord.matching.union.max_similarity``)
   is kept only for keypoint pairs within ``band`` px of each other's epipolar line (both ways);
3. mutual nearest neighbours and a ratio test on that masked similarity are the new matches.
Step 2 lets through the correct partner of a keypoint whose global nearest neighbour was elsewhere
(repeated structure, a distractor); the ratio test then compares only candidates on the line.
When the first fit fails (fewer than ``min_inliers``), the inner matches are returned unchanged
(``info['guided'] = False``). The matcher uses no ground truth: it is a matcher, scored after by
the benchmark's estimator like any other.
"""

from __future__ import annotations

import time

import numpy as np

from rord.conf import merge_conf
from rord.geometry.robust import ransac
from rord.matching.sets import offsets, shared_keypoints
from rord.matching.union import head_pairings, union_max
from rord.types import Features, Matches

GUIDED_CONF = {
    "band": 3.0,  # px, distance to the epipolar line (both images)
    "ratio": 0.95,
    "max_distance": None,  # descriptor distance cap for the guided matches
    "fit_threshold": 3.0,  # px, the first fundamental-matrix fit
    "min_inliers": 15,
    "backend": "auto",  # robust estimator (rord.robust)
}


def epipolar_distances(F: np.ndarray, xy0: np.ndarray, xy1: np.ndarray) -> np.ndarray:
    """N0×N1: max of the distances of x1 to the line F x0 and of x0 to the line Fᵀ x1 (px)."""
    x0 = np.c_[np.asarray(xy0, np.float64), np.ones(len(xy0))]
    x1 = np.c_[np.asarray(xy1, np.float64), np.ones(len(xy1))]
    l1 = x0 @ F.T  # lines in image 1, one per point of image 0
    l0 = x1 @ F  # lines in image 0, one per point of image 1
    alg = x0 @ F.T @ x1.T  # x1ᵀ F x0, N0×N1
    n1 = np.linalg.norm(l1[:, :2], axis=1)[:, None] + 1e-12
    n0 = np.linalg.norm(l0[:, :2], axis=1)[None, :] + 1e-12
    return np.maximum(np.abs(alg) / n1, np.abs(alg) / n0)


def guided_matches(
    f0: dict[str, Features], f1: dict[str, Features], first: Matches, conf: dict | None = None
) -> Matches:
    c = merge_conf(GUIDED_CONF, conf)
    est = ransac(
        first.pts0,
        first.pts1,
        "fundamental",
        {"threshold": c["fit_threshold"], "backend": c["backend"]},
    )
    if est is None or est[1].sum() < c["min_inliers"]:
        first.info["guided"] = False
        return first
    F = est[0]
    heads, pairings, orientation = head_pairings(f0, f1)
    if not heads or not (shared_keypoints(f0, heads) and shared_keypoints(f1, heads)):
        first.info["guided"] = False
        return first
    base0, base1 = f0[heads[0]], f1[heads[0]]
    outside = epipolar_distances(F, base0.xy, base1.xy) > c["band"]
    off0, off1 = offsets(f0), offsets(f1)
    m = union_max(f0, f1, heads, pairings, c["ratio"], c["max_distance"], off0, off1, outside)
    m.info |= {
        "guided": True,
        "first_matches": len(first),
        "first_inliers": int(est[1].sum()),
        "heads": heads,
        "orientation_step_deg": orientation,
    }
    return m


class GuidedMatcher:
    """A two-stage matcher followed by guided matching (same features, same cache key)."""

    def __init__(self, inner, conf: dict | None = None, name: str | None = None) -> None:
        self.inner = inner
        self.conf = merge_conf(GUIDED_CONF, conf)
        self.name = name or f"guided:{inner.name}"
        self.config = getattr(inner, "config", {"name": inner.name})
        self.extractor = getattr(inner, "extractor", None)
        self.timings: dict[str, float] = {}

    def extract(self, img: np.ndarray) -> dict[str, Features]:
        return self.inner.extract(img)

    def match_features(self, f0: dict[str, Features], f1: dict[str, Features]) -> Matches:
        t0 = time.perf_counter()
        m = guided_matches(f0, f1, self.inner.match_features(f0, f1), self.conf)
        self.timings["match"] = time.perf_counter() - t0
        return m

    def match(self, img0: np.ndarray, img1: np.ndarray) -> Matches:
        return self.match_features(self.extract(img0), self.extract(img1))
