"""Robust geometric verification of matches (OpenCV USAC MAGSAC++), with the checks that keep a
degenerate estimate from counting as inliers.

An estimate is accepted only when (1) at least ``min_inliers`` matches support it (default 15,
COLMAP's and hloc's two-view minimum: well beyond the 4- or 7-point minimal sample, which any
model fits exactly), (2) the inliers are not (nearly) collinear in either image (a line of points
determines neither a homography nor a fundamental matrix), and (3) the model itself is sound: a
homography well-conditioned in normalised coordinates that keeps every inlier on one side of its
horizon, a fundamental matrix of rank exactly 2. A rejected estimate leaves no model and no
inliers, with the reason in ``Matches.info["verify"]``.
"""

from __future__ import annotations

import numpy as np

from rord.conf import merge_conf
from rord.errors import RordError
from rord.geometry.robust import ransac
from rord.types import Matches

VERIFY_CONF = {
    "geometry": "homography",
    "threshold": 3.0,
    "confidence": 0.999,
    "max_iters": 10000,
    # fewest inliers an accepted model needs (0: only the minimal sample); see the module text
    "min_inliers": 15,
}
MIN_MATCHES = {"homography": 4, "fundamental": 8, "none": 0}
OPENCV = {"backend": "opencv"}  # verification is OpenCV's USAC MAGSAC++ (PoseLib: the benchmarks)
MAX_CONDITION = 1e6  # normalised homography: largest / smallest singular value
MIN_SPREAD_PX = 1.0  # inliers' spread across their main line (std, pixels)


def verify(m: Matches, conf: dict | None = None) -> Matches:
    """Robust geometric verification (OpenCV USAC MAGSAC++). Too few matches, too few inliers or a
    degenerate model → no model, no inliers (the reason in ``m.info["verify"]``)."""
    conf = merge_conf(VERIFY_CONF, conf)
    g = conf["geometry"]
    if g not in MIN_MATCHES:
        raise RordError(f"unknown geometry '{g}' (homography, fundamental or none)")
    m.geometry = g
    m.inliers = np.zeros(len(m), bool)
    m.geometry_model = None
    if g == "none":
        m.inliers[:] = True
        return m
    if len(m) < MIN_MATCHES[g]:
        m.info["verify"] = f"too few matches for {g} ({len(m)} < {MIN_MATCHES[g]})"
        return m
    p0 = m.pts0.astype(np.float64)
    p1 = m.pts1.astype(np.float64)
    est = ransac(p0, p1, g, {k: conf[k] for k in ("threshold", "confidence", "max_iters")} | OPENCV)
    if est is None:
        m.info["verify"] = f"{g} estimation failed"
        return m
    M, inliers = est
    reason = degenerate(g, M, p0[inliers], p1[inliers], int(conf["min_inliers"] or 0))
    if reason is not None:
        m.info["verify"] = reason
        return m
    m.geometry_model = M
    m.inliers = inliers
    return m


def degenerate(
    geometry: str, M: np.ndarray, p0: np.ndarray, p1: np.ndarray, min_inliers: int
) -> str | None:
    """Why the estimate ``M`` with inliers ``p0`` ↔ ``p1`` must not be trusted, or None."""
    n = len(p0)
    if n < max(min_inliers, MIN_MATCHES[geometry]):
        return f"only {n} {geometry} inliers (fewer than {max(min_inliers, MIN_MATCHES[geometry])})"
    if not np.all(np.isfinite(M)):
        return f"degenerate {geometry} (not finite)"
    for i, p in enumerate((p0, p1)):
        if _spread(p) < MIN_SPREAD_PX:
            return f"degenerate {geometry}: the inliers of image {i} lie on a line"
    T0, T1 = _normaliser(p0), _normaliser(p1)
    if geometry == "homography":
        w = p0 @ M[2, :2] + M[2, 2]
        if not (np.all(w > 0) or np.all(w < 0)):
            return "degenerate homography: its horizon crosses the inliers"
        s = np.linalg.svd(T1 @ M @ np.linalg.inv(T0), compute_uv=False)
        if s[-1] <= 0 or s[0] / s[-1] > MAX_CONDITION:
            return "degenerate homography (ill-conditioned)"
    else:
        s = np.linalg.svd(np.linalg.inv(T1).T @ M @ np.linalg.inv(T0), compute_uv=False)
        if s[0] <= 0 or s[1] / s[0] < 1e-6 or s[2] / s[0] > 1e-6:
            return "degenerate fundamental matrix (rank not 2)"
    return None


def _spread(p: np.ndarray) -> float:
    """Standard deviation of points across their main direction (0 for collinear points)."""
    if len(p) < 3:
        return 0.0
    return float(np.linalg.svd(p - p.mean(0), compute_uv=False)[-1] / np.sqrt(len(p)))


def _normaliser(p: np.ndarray) -> np.ndarray:
    """Similarity taking the points to mean 0, mean distance √2 (Hartley's normalisation)."""
    c = p.mean(0)
    d = np.mean(np.linalg.norm(p - c, axis=1))
    s = np.sqrt(2) / d if d > 0 else 1.0
    return np.array([[s, 0, -s * c[0]], [0, s, -s * c[1]], [0, 0, 1.0]])
