"""Planes in RGB-D data: regions of interest, RANSAC + least-squares plane fits, the dominant plane.

Plane fitting is numpy RANSAC + least squares: Open3D's ``segment_plane`` would do the same, but
its wheel needs system libraries (libusb) and ~50 packages that pip alone does not provide here.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from rord.errors import RordError
from rord.geometry.camera import as_intrinsics, backproject
from rord.ortho.regions import check_region

MIN_PLANE_POINTS = 10  # valid depth pixels a region needs before a plane is fitted to it
# a region whose 3D points spread less than this fraction across as along them is a line
MIN_PLANE_SPREAD = 0.01


def region_mask(region: Any, shape: tuple[int, ...]) -> np.ndarray:
    """A boolean H×W mask from a region of interest.

    Accepted: a polygon (N×2 points, N ≥ 3), a box ``(x0, y0, x1, y1)``, a mask array or mask image
    path, or a dict ``{"polygon": ...}`` / ``{"box": ...}`` / ``{"mask": path}`` (the JSON form,
    checked by ``rord.ortho.regions.check_region``). Coordinates must be finite.
    """
    h, w = shape[:2]
    if isinstance(region, dict):
        region = check_region(region)
        if "polygon" in region:
            return region_mask(np.asarray(region["polygon"], np.float64), shape)
        if "box" in region:
            return region_mask(np.asarray(region["box"], np.float64), shape)
        return region_mask(Path(region["mask"]), shape)
    if isinstance(region, str | Path):
        p = Path(region)
        if not p.is_file():
            raise RordError(f"region mask image not found: {p}")
        m = cv2.imdecode(np.fromfile(str(p), np.uint8), cv2.IMREAD_GRAYSCALE)
        if m is None:
            raise RordError(f"cannot read region mask image: {p}")
        region = m > 0
    arr = np.asarray(region)
    if arr.dtype == bool or (arr.ndim == 2 and arr.shape == (h, w) and arr.shape[1] != 2):
        if arr.shape != (h, w):
            raise RordError(f"region mask is {arr.shape[1]}×{arr.shape[0]}, image is {w}×{h}")
        return arr.astype(bool)
    if not np.issubdtype(arr.dtype, np.number) or arr.dtype.kind == "c":
        raise RordError(f"cannot interpret a region of type {arr.dtype} (polygon, box or mask)")
    if arr.ndim == 1 and arr.size == 4:
        if not np.isfinite(arr).all():
            raise RordError(f"box coordinates must be finite, got {arr.tolist()}")
        x0, y0, x1, y1 = arr.astype(np.float64)
        if not (x1 > x0 and y1 > y0):
            raise RordError(f"box must be (x0, y0, x1, y1) with x1 > x0 and y1 > y0, got {arr}")
        m = np.zeros((h, w), bool)
        m[
            max(int(np.ceil(min(y0, h))), 0) : max(int(np.floor(min(y1, h))) + 1, 0),
            max(int(np.ceil(min(x0, w))), 0) : max(int(np.floor(min(x1, w))) + 1, 0),
        ] = True
        return m
    if arr.ndim == 2 and arr.shape[1] == 2:
        if len(arr) < 3:
            raise RordError(f"a polygon needs at least 3 points, got {len(arr)}")
        if not np.isfinite(arr).all():
            raise RordError("polygon coordinates must be finite (NaN or infinity found)")
        lim = 4.0 * max(h, w)  # also keeps the int32 pixel coordinates of fillPoly safe
        far = np.abs(arr).max(1) > lim
        if far.any():
            x, y = arr[np.argmax(far)]
            raise RordError(f"polygon point ({x:g}, {y:g}) is far outside the {w}×{h} image")
        m = np.zeros((h, w), np.uint8)
        cv2.fillPoly(m, [np.round(arr).astype(np.int32).reshape(-1, 1, 2)], 1)
        return m.astype(bool)
    if arr.ndim == 2:
        raise RordError(
            f"cannot interpret a region of shape {arr.shape}: a polygon has 2 columns (x, y), "
            f"a mask is the image's size ({w}×{h})"
        )
    raise RordError(f"cannot interpret region of shape {arr.shape} (polygon, box or mask)")


@dataclass
class Plane:
    """Plane n·X + d = 0 in the camera frame; n is a unit normal facing the camera (d > 0)."""

    normal: np.ndarray
    d: float
    centroid: np.ndarray
    inliers: np.ndarray  # over the points the plane was fitted to
    rmse: float
    threshold: float

    @property
    def num_inliers(self) -> int:
        return int(self.inliers.sum())

    def distance(self, pts: np.ndarray) -> np.ndarray:
        return np.asarray(pts) @ self.normal + self.d

    def view_angle_deg(self) -> float:
        """Angle between the normal and the ray from the plane centroid to the camera."""
        ray = -self.centroid / np.linalg.norm(self.centroid)
        return float(np.degrees(np.arccos(np.clip(ray @ self.normal, -1, 1))))


def _lsq_plane(pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    c = pts.mean(0)
    _, _, vt = np.linalg.svd(pts - c, full_matrices=False)
    return vt[2], c


def fit_plane(
    points: np.ndarray,
    threshold: float | None = None,
    iterations: int = 1000,
    confidence: float = 0.999,
    seed: int = 0,
    max_points: int = 50000,
) -> Plane:
    """RANSAC plane (3-point samples, adaptive stopping), then least squares on the inliers.

    ``threshold``: inlier distance (m); None = 1% of the median depth, at least 5 mm, because
    the noise of triangulating depth sensors grows with distance.
    """
    pts = np.asarray(points, np.float64).reshape(-1, 3)
    pts_all = pts
    pts = pts[np.isfinite(pts).all(1)]
    if len(pts) < 3:
        raise RordError(f"too few valid 3D points to fit a plane ({len(pts)} < 3)")
    rng = np.random.default_rng(seed)
    if threshold is None:
        threshold = max(0.005, 0.01 * float(np.median(pts[:, 2])))
    sample = pts if len(pts) <= max_points else pts[rng.choice(len(pts), max_points, replace=False)]
    best_n, best_c, best_count = None, None, -1
    n_iter, i = iterations, 0
    while i < n_iter:
        i += 1
        a, b, c = sample[rng.choice(len(sample), 3, replace=False)]
        nrm = np.cross(b - a, c - a)
        ln = np.linalg.norm(nrm)
        if ln < 1e-12:
            continue
        nrm /= ln
        count = int((np.abs((sample - a) @ nrm) < threshold).sum())
        if count > best_count:
            best_n, best_c, best_count = nrm, a, count
            frac = count / len(sample)
            if frac >= 1.0:
                break
            need = np.log(1 - confidence) / np.log(1 - frac**3) if frac > 0 else np.inf
            n_iter = min(iterations, int(np.ceil(need)))
    if best_n is None:
        raise RordError("all 3D points of the region are collinear; cannot fit a plane")
    n, c = best_n, best_c
    for _ in range(3):  # least-squares refinement on the inliers, then re-select
        inl = np.abs((pts - c) @ n) < threshold
        if inl.sum() < 3:
            break
        n, c = _lsq_plane(pts[inl])
    inl = np.abs((pts - c) @ n) < threshold
    if inl.sum() < 3:
        raise RordError("no plane found in the region (fewer than 3 inliers)")
    centroid = pts[inl].mean(0)
    sv = np.linalg.svd(pts[inl] - centroid, compute_uv=False)
    if not sv[0] > 0 or sv[1] < MIN_PLANE_SPREAD * sv[0]:
        raise RordError(
            "the region's 3D points lie (nearly) on a line; cannot fit a plane "
            "(give a wider region)"
        )
    if n @ centroid > 0:  # face the camera (at the origin)
        n = -n
    d = float(-n @ centroid)
    dist = pts_all @ n + d
    inliers = np.isfinite(dist) & (np.abs(dist) < threshold)
    rmse = float(np.sqrt(np.mean(dist[inliers] ** 2)))
    return Plane(n, d, centroid, inliers, rmse, float(threshold))


def dominant_plane(
    depth_m: np.ndarray,
    K: Any,
    max_planes: int = 3,
    threshold: float | None = None,
    stride: int = 4,
    max_view_angle: float = 75.0,
    seed: int = 0,
) -> tuple[Plane, np.ndarray]:
    """Automatic region: the largest plane that faces the camera enough to be rectified.

    Sequential RANSAC on a subsampled cloud finds up to ``max_planes`` planes; the largest one
    seen at less than ``max_view_angle`` wins. Returns the plane (refitted on the full-resolution
    region) and its mask: the biggest connected patch of inlier pixels.
    """
    K = as_intrinsics(K)
    pts, uv = backproject(depth_m, K, stride=stride)
    if len(pts) < 3:
        raise RordError("depth has no valid pixels; cannot find a plane")
    remaining = np.ones(len(pts), bool)
    best = None
    for k in range(max_planes):
        if remaining.sum() < max(50, 0.05 * len(pts)):
            break
        try:
            pl = fit_plane(pts[remaining], threshold, seed=seed + k)
        except RordError:
            break
        idx = np.flatnonzero(remaining)[pl.inliers]
        remaining[idx] = False
        if pl.view_angle_deg() <= max_view_angle and (best is None or len(idx) > best[1]):
            best = (pl, len(idx))
    if best is None:
        raise RordError("no plane facing the camera found in the depth image")
    pl = best[0]
    full, full_uv = backproject(depth_m, K)
    on = np.abs(full @ pl.normal + pl.d) < pl.threshold
    mask = np.zeros(depth_m.shape, np.uint8)
    mask[full_uv[on, 1].astype(int), full_uv[on, 0].astype(int)] = 1
    mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, np.ones((5, 5), np.uint8))
    n_lab, lab, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    if n_lab < 2:
        raise RordError("the dominant plane has no connected region")
    biggest = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    region = lab == biggest
    pts_r, _ = backproject(depth_m, K, region)
    return fit_plane(pts_r, pl.threshold, seed=seed), region
