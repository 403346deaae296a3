"""Orthographic (surface-normal) views and inverse perspective mapping.

RoRD matches two views of a planar surface after warping each to a virtual camera that looks at
the plane head-on: the remaining difference between the views is then an in-plane rotation (plus
scale and shift), which the rotation-robust descriptors handle. This module builds that warp from
an RGB-D image (plane fit → rotation → homography), loads the authors' precomputed homographies,
and does the road-scene variant (inverse perspective mapping from four points or camera height and
pitch). Homographies follow the RoRD demo convention: ``H`` maps perspective pixels to
orthographic pixels and the view is ``cv2.warpPerspective(image, H, (size, size))``.

Plane fitting is numpy RANSAC + least squares: Open3D's ``segment_plane`` would do the same, but
its wheel needs system libraries (libusb) and ~50 packages that pip alone does not provide here.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from rord.errors import RordError

DEFAULT_SIZE = 400  # the RoRD demo's orthographic views are 400×400
DEFAULT_MAX_DEPTH = 10.0  # metres; consumer RGB-D sensors are unreliable beyond this
MAX_VIEW_ANGLE = 80.0  # degrees between the plane normal and the viewing ray: beyond = edge-on


# -- camera and depth ------------------------------------------------------------------------
@dataclass(frozen=True)
class Camera:
    """Pinhole intrinsics and the depth unit (raw depth / depth_scale = metres)."""

    fx: float
    fy: float
    cx: float
    cy: float
    depth_scale: float = 1000.0

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1.0]])

    @classmethod
    def from_K(cls, K: np.ndarray, depth_scale: float = 1000.0) -> Camera:
        K = as_intrinsics(K)
        return cls(K[0, 0], K[1, 1], K[0, 2], K[1, 2], float(depth_scale))


def read_camera(path: str | Path) -> Camera:
    """Read a camera file ``fx fy cx cy [depth_scale]`` (RoRD's configs/camera.txt layout)."""
    p = Path(path)
    if not p.is_file():
        raise RordError(f"camera file not found: {p}")
    words = p.read_text(errors="replace").split()
    try:
        vals = [float(w) for w in words[:5]]
    except ValueError:
        raise RordError(f"{p}: expected numbers 'fx fy cx cy [depth_scale]'") from None
    if len(vals) < 4:
        raise RordError(f"{p}: expected 'fx fy cx cy [depth_scale]', found {len(vals)} number(s)")
    fx, fy, cx, cy = vals[:4]
    scale = vals[4] if len(vals) > 4 else 1000.0
    if not (fx > 0 and fy > 0 and scale > 0 and np.isfinite(vals).all()):
        raise RordError(f"{p}: focal lengths and depth scale must be positive")
    return Camera(fx, fy, cx, cy, scale)


def as_intrinsics(K: Any) -> np.ndarray:
    """A 3×3 float intrinsics matrix from a Camera, a 3×3 array or (fx, fy, cx, cy)."""
    if isinstance(K, Camera):
        return K.K
    K = np.asarray(K, np.float64)
    if K.shape == (4,):
        K = np.array([[K[0], 0, K[2]], [0, K[1], K[3]], [0, 0, 1.0]])
    if K.shape != (3, 3) or not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise RordError("intrinsics must be a 3×3 matrix with positive focal lengths")
    return K


def read_depth(path: str | Path) -> np.ndarray:
    """Read a depth image (16-bit PNG/PGM, or .npy) in its raw units, as H×W float64."""
    p = Path(path)
    if not p.is_file():
        raise RordError(f"depth image not found: {p}")
    if p.suffix.lower() == ".npy":
        try:
            d = np.load(p, allow_pickle=False)
        except Exception as e:  # noqa: BLE001 - any unreadable file is a user error
            raise RordError(f"cannot read depth array {p}: {e}") from None
    else:
        d = cv2.imdecode(np.fromfile(str(p), np.uint8), cv2.IMREAD_UNCHANGED)
        if d is None:
            raise RordError(f"cannot decode depth image: {p}")
        if d.dtype == np.uint8:
            raise RordError(f"depth image is 8-bit, expected 16-bit (raw sensor units): {p}")
    if d.ndim == 3 and d.shape[2] == 1:
        d = d[:, :, 0]
    if d.ndim != 2:
        raise RordError(f"depth image must have one channel, got shape {d.shape}: {p}")
    return d.astype(np.float64)


def depth_to_metres(
    depth: np.ndarray, depth_scale: float = 1.0, max_depth: float = DEFAULT_MAX_DEPTH
) -> np.ndarray:
    """Raw depth → metres, with NaN where invalid (0, negative, NaN/inf, beyond max_depth)."""
    z = np.asarray(depth, np.float64) / float(depth_scale)
    bad = ~np.isfinite(z) | (z <= 0) | (z > max_depth)
    return np.where(bad, np.nan, z)


def check_depth_shape(depth: np.ndarray, image_shape: tuple[int, ...], name: str = "depth") -> None:
    if tuple(depth.shape[:2]) != tuple(image_shape[:2]):
        raise RordError(
            f"{name} is {depth.shape[1]}×{depth.shape[0]} but its image is "
            f"{image_shape[1]}×{image_shape[0]}; depth must be registered to the RGB image"
        )


def backproject(
    depth_m: np.ndarray, K: Any, mask: np.ndarray | None = None, stride: int = 1
) -> tuple[np.ndarray, np.ndarray]:
    """3D points (camera frame, metres) of valid depth pixels; returns (N×3 points, N×2 pixels)."""
    K = as_intrinsics(K)
    h, w = depth_m.shape
    ys, xs = np.mgrid[0:h:stride, 0:w:stride]
    z = depth_m[ys, xs]
    ok = np.isfinite(z)
    if mask is not None:
        ok &= mask[ys, xs]
    u, v, z = xs[ok].astype(np.float64), ys[ok].astype(np.float64), z[ok]
    x = (u - K[0, 2]) * z / K[0, 0]
    y = (v - K[1, 2]) * z / K[1, 1]
    return np.stack([x, y, z], 1), np.stack([u, v], 1)


# -- regions ---------------------------------------------------------------------------------
def region_mask(region: Any, shape: tuple[int, ...]) -> np.ndarray:
    """A boolean H×W mask from a region of interest.

    Accepted: a polygon (N×2 points, N ≥ 3), a box ``(x0, y0, x1, y1)``, a mask array or mask image
    path, or a dict ``{"polygon": ...}`` / ``{"box": ...}`` / ``{"mask": path}`` (the JSON form).
    """
    h, w = shape[:2]
    if isinstance(region, dict):
        if "polygon" in region:
            return region_mask(np.asarray(region["polygon"], np.float64).reshape(-1, 2), shape)
        if "box" in region:
            return region_mask(tuple(region["box"]), shape)
        if "mask" in region:
            return region_mask(region["mask"], shape)
        raise RordError("region must have a 'polygon', 'box' or 'mask' entry")
    if isinstance(region, str | Path):
        m = cv2.imdecode(np.fromfile(str(region), np.uint8), cv2.IMREAD_GRAYSCALE)
        if m is None:
            raise RordError(f"cannot read region mask image: {region}")
        region = m > 0
    arr = np.asarray(region)
    if arr.ndim == 2 and arr.shape == (h, w) and (arr.dtype == bool or arr.shape[1] != 2):
        return arr.astype(bool)
    if arr.ndim == 1 and arr.size == 4:
        x0, y0, x1, y1 = arr.astype(np.float64)
        if not (x1 > x0 and y1 > y0):
            raise RordError(f"box must be (x0, y0, x1, y1) with x1 > x0 and y1 > y0, got {arr}")
        m = np.zeros((h, w), bool)
        m[
            max(int(np.ceil(y0)), 0) : max(int(np.floor(y1)) + 1, 0),
            max(int(np.ceil(x0)), 0) : max(int(np.floor(x1)) + 1, 0),
        ] = True
        return m
    if arr.ndim == 2 and arr.shape[1] == 2:
        if len(arr) < 3:
            raise RordError(f"a polygon needs at least 3 points, got {len(arr)}")
        m = np.zeros((h, w), np.uint8)
        cv2.fillPoly(m, [np.round(arr).astype(np.int32).reshape(-1, 1, 2)], 1)
        return m.astype(bool)
    if arr.ndim == 2:
        raise RordError(f"region mask is {arr.shape[1]}×{arr.shape[0]}, image is {w}×{h}")
    raise RordError(f"cannot interpret region of shape {arr.shape} (polygon, box or mask)")


# -- plane fitting ---------------------------------------------------------------------------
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


# -- rotation and homography -----------------------------------------------------------------
def skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0.0]])


def rotation_aligning(o: np.ndarray, n: np.ndarray) -> np.ndarray:
    """The rotation R with R·o = n (the paper's formula).

    v = o × n, R = I + [v]x + [v]x² (1 − o·n)/‖v‖²; for n ∥ o it is I, for n = −o a half turn
    about an axis perpendicular to o.
    """
    o = np.asarray(o, np.float64) / np.linalg.norm(o)
    n = np.asarray(n, np.float64) / np.linalg.norm(n)
    v = np.cross(o, n)
    s2 = float(v @ v)
    c = float(o @ n)
    if s2 < 1e-20:
        if c > 0:
            return np.eye(3)
        axis = np.cross(o, [1.0, 0, 0])
        if np.linalg.norm(axis) < 1e-6:
            axis = np.cross(o, [0, 1.0, 0])
        axis /= np.linalg.norm(axis)
        return 2 * np.outer(axis, axis) - np.eye(3)  # rotation by π about axis
    V = skew(v)
    return np.eye(3) + V + V @ V * ((1 - c) / s2)


def virtual_camera(plane: Plane, height: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Pose of a camera looking at the plane head-on from above its centroid.

    Returns (R_vc, C): the virtual camera's axes as columns in the real camera frame (its optical
    axis R_vc[:, 2] = −n) and its centre C = centroid + height·n.
    """
    R_vc = rotation_aligning(np.array([0, 0, 1.0]), -plane.normal)
    h = float(np.linalg.norm(plane.centroid)) if height is None else float(height)
    return R_vc, plane.centroid + h * plane.normal


def plane_homography(
    K: np.ndarray, R: np.ndarray, t: np.ndarray, plane: Plane, K_out: np.ndarray | None = None
) -> np.ndarray:
    """H = K' (R − t nᵀ/d) K⁻¹: pixels of plane points in the real camera → in the camera X' = RX + t."""
    K_out = K if K_out is None else K_out
    return K_out @ (R - np.outer(t, plane.normal) / plane.d) @ np.linalg.inv(K)


def fit_similarity(
    pts: np.ndarray, size: tuple[int, int], margin: float = 0.02, robust: bool = False
) -> np.ndarray:
    """Scale + shift so that the points' bounding box fills a (w, h) canvas, aspect kept.

    ``robust``: use the 0.5–99.5 percentiles (stray pixels of an automatic region).
    """
    if robust:
        lo, hi = np.percentile(pts, 0.5, axis=0), np.percentile(pts, 99.5, axis=0)
    else:
        lo, hi = pts.min(0), pts.max(0)
    ext = hi - lo
    if not np.all(np.isfinite(ext)) or np.any(ext <= 1e-9):
        raise RordError("the rectified region has no extent (degenerate homography)")
    w, h = size
    s = min(w * (1 - 2 * margin) / ext[0], h * (1 - 2 * margin) / ext[1])
    mid = (lo + hi) / 2
    return np.array([[s, 0, w / 2 - s * mid[0]], [0, s, h / 2 - s * mid[1]], [0, 0, 1.0]])


def check_homography(H: Any, name: str = "homography") -> np.ndarray:
    """A finite, invertible, well-conditioned 3×3 matrix scaled to H[2,2] = 1 where possible."""
    H = np.asarray(H, np.float64)
    if H.shape != (3, 3):
        raise RordError(f"{name} must be 3×3, got shape {H.shape}")
    if not np.isfinite(H).all():
        raise RordError(f"{name} contains NaN or infinite values")
    big = np.abs(H).max()
    sv = np.linalg.svd(H / big, compute_uv=False) if big > 0 else np.zeros(3)
    if big == 0 or sv[-1] < 1e-10 * sv[0]:
        raise RordError(f"{name} is degenerate (not invertible)")
    if abs(H[2, 2]) > 1e-12 * np.abs(H).max():
        H = H / H[2, 2]
    return H


def _size2(size: int | tuple[int, int]) -> tuple[int, int]:
    if isinstance(size, int | np.integer):
        w = h = int(size)
    else:
        w, h = (int(s) for s in size)
    if w < 16 or h < 16 or w * h > 8192 * 8192:
        raise RordError(f"orthographic view size {w}×{h} is out of range (16…8192 px a side)")
    return w, h


@dataclass
class OrthoView:
    """A rectified view: H (perspective px → ortho px), the image, and how it was made."""

    H: np.ndarray
    image: np.ndarray
    size: tuple[int, int]
    plane: Plane | None = None
    R: np.ndarray | None = None  # real → virtual camera rotation
    mask: np.ndarray | None = None  # region in the perspective image
    info: dict = field(default_factory=dict)

    def save(self, prefix: str | Path) -> tuple[Path, Path]:
        """Write ``prefix.npy`` (H, RoRD demo convention) and ``prefix.png`` (the view)."""
        from rord.image_io import write_image

        p = Path(prefix)
        npy, png = p.with_suffix(".npy"), p.with_suffix(".png")
        save_homography(npy, self.H)
        write_image(png, self.image)
        return npy, png


def rectify_plane(
    K: Any,
    plane: Plane,
    region_px: np.ndarray,
    size: int | tuple[int, int] = DEFAULT_SIZE,
    margin: float = 0.02,
    max_view_angle: float = MAX_VIEW_ANGLE,
    robust: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """Homography to the orthographic view of ``plane``; ``region_px`` (N×2) fills the output.

    Returns (H, R) with R the real → virtual camera rotation.
    """
    K = as_intrinsics(K)
    out = _size2(size)
    ang = plane.view_angle_deg()
    if ang > max_view_angle:
        raise RordError(
            f"plane is seen edge-on ({ang:.1f}° between its normal and the viewing ray, "
            f"limit {max_view_angle:g}°); pick a region that faces the camera"
        )
    R_vc, C = virtual_camera(plane)
    R = R_vc.T
    t = -R @ C
    Hm = plane_homography(K, R, t, plane)
    check_homography(Hm, "plane homography")
    pts = np.asarray(region_px, np.float64).reshape(-1, 2)
    ph = np.c_[pts, np.ones(len(pts))] @ Hm.T
    if np.any(ph[:, 2] <= 0):
        raise RordError("part of the region lies behind the virtual camera (degenerate homography)")
    S = fit_similarity(ph[:, :2] / ph[:, 2:], out, margin, robust)
    H = check_homography(S @ Hm, "rectifying homography")
    return H, R


def rectify_rgbd(
    rgb: np.ndarray,
    depth: np.ndarray,
    camera: Camera | Any,
    region: Any = None,
    size: int | tuple[int, int] = DEFAULT_SIZE,
    depth_scale: float | None = None,
    max_depth: float = DEFAULT_MAX_DEPTH,
    threshold: float | None = None,
    margin: float = 0.02,
    seed: int = 0,
) -> OrthoView:
    """Orthographic view of the plane in ``region`` (None or 'auto': the dominant plane).

    ``depth`` is raw (divided by ``depth_scale``, default the camera's) and registered to ``rgb``.
    """
    K = as_intrinsics(camera)
    if depth_scale is None:
        depth_scale = camera.depth_scale if isinstance(camera, Camera) else 1.0
    depth = np.asarray(depth)
    if depth.ndim != 2:
        raise RordError(f"depth must be a single-channel H×W array, got shape {depth.shape}")
    check_depth_shape(depth, rgb.shape)
    z = depth_to_metres(depth, depth_scale, max_depth)
    if region is None or (isinstance(region, str) and region == "auto"):
        plane, mask = dominant_plane(z, K, threshold=threshold, seed=seed)
        how = "auto"
    else:
        mask = region_mask(region, rgb.shape)
        if not mask.any():
            raise RordError("the region is empty (outside the image?)")
        n_valid = int(np.isfinite(z[mask]).sum())
        if n_valid == 0:
            raise RordError("the region has no valid depth (all zero, NaN or beyond max range)")
        if n_valid < 3:
            raise RordError(f"the region has only {n_valid} valid depth pixel(s); need at least 3")
        pts, _ = backproject(z, K, mask)
        plane = fit_plane(pts, threshold, seed=seed)
        how = "region"
    pts, uv = backproject(z, K, mask)
    on = np.abs(pts @ plane.normal + plane.d) < plane.threshold
    H, R = rectify_plane(
        K, plane, uv[on] if on.sum() >= 3 else uv, size, margin, robust=how == "auto"
    )
    out = _size2(size)
    info = {
        "mode": how,
        "normal": plane.normal.round(6).tolist(),
        "distance_m": round(plane.d, 6),
        "view_angle_deg": round(plane.view_angle_deg(), 3),
        "plane_rmse_m": round(plane.rmse, 6),
        "inlier_fraction": round(float(plane.inliers.mean()), 4),
    }
    return OrthoView(H, warp_to_ortho(rgb, H, out), out, plane, R, mask, info)


def warp_to_ortho(
    image: np.ndarray,
    H: np.ndarray,
    size: int | tuple[int, int] = DEFAULT_SIZE,
    interpolation: int = cv2.INTER_LINEAR,
) -> np.ndarray:
    """The orthographic view, exactly as the RoRD demo makes it: warpPerspective(image, H, size)."""
    return cv2.warpPerspective(image, np.asarray(H, np.float64), _size2(size), flags=interpolation)


def view_coverage(
    H: np.ndarray, image_size: tuple[int, int], size: int | tuple[int, int] = DEFAULT_SIZE
) -> float:
    """Fraction of the output view that comes from inside the (w, h) source image."""
    w, h = _size2(size)
    ys, xs = np.mgrid[0:h:4, 0:w:4]
    src = np.c_[xs.ravel(), ys.ravel(), np.ones(xs.size)] @ np.linalg.inv(H).T
    with np.errstate(divide="ignore", invalid="ignore"):
        u, v = src[:, 0] / src[:, 2], src[:, 1] / src[:, 2]
    inside = (u >= 0) & (u <= image_size[0] - 1) & (v >= 0) & (v <= image_size[1] - 1)
    return float(inside.mean())


def save_homography(path: str | Path, H: np.ndarray) -> None:
    """Write H as a float64 3×3 .npy (the RoRD demo's format), atomically."""
    import io

    from rord.utils import atomic_write_bytes

    buf = io.BytesIO()
    np.save(buf, check_homography(H).astype(np.float64))
    atomic_write_bytes(path, buf.getvalue())


def load_homography(path: str | Path) -> np.ndarray:
    """Read a 3×3 homography (.npy, or text with 9 numbers), checked to be invertible."""
    p = Path(path)
    if not p.is_file():
        raise RordError(f"homography file not found: {p}")
    try:
        H = np.load(p, allow_pickle=False) if p.suffix.lower() == ".npy" else np.loadtxt(p)
    except Exception as e:  # noqa: BLE001 - any unreadable file is a user error
        raise RordError(f"cannot read homography {p}: {e}") from None
    H = np.asarray(H, np.float64)
    if H.size == 9:
        H = H.reshape(3, 3)
    return check_homography(H, f"homography {p.name}")


# -- inverse perspective mapping (road scenes) -------------------------------------------------
def ipm_from_points(
    src: np.ndarray, size: int | tuple[int, int], dst: np.ndarray | None = None
) -> np.ndarray:
    """Homography taking four image points of a road polygon to a rectangle.

    ``src`` is ordered bottom-left, bottom-right, top-right, top-left (near to far); ``dst``
    defaults to the corners of the (w, h) output, so the polygon fills the bird's-eye view.
    """
    w, h = _size2(size)
    src = np.asarray(src, np.float64).reshape(-1, 2)
    if src.shape != (4, 2) or not np.isfinite(src).all():
        raise RordError("inverse perspective mapping needs exactly four finite image points")
    if dst is None:
        dst = np.array([[0, h - 1], [w - 1, h - 1], [w - 1, 0], [0, 0]], np.float64)
    dst = np.asarray(dst, np.float64).reshape(4, 2)
    for pts, name in ((src, "image"), (dst, "target")):
        d1, d2 = pts[2] - pts[0], pts[3] - pts[1]
        area = 0.5 * abs(d1[0] * d2[1] - d1[1] * d2[0])
        if area < 1.0:
            raise RordError(f"the four {name} points are degenerate (collinear or repeated)")
    H = cv2.getPerspectiveTransform(src.astype(np.float32), dst.astype(np.float32))
    return check_homography(H, "inverse perspective mapping")


def ground_to_image(K: Any, height: float, pitch_deg: float, roll_deg: float = 0.0) -> np.ndarray:
    """Homography from ground coordinates (X right, Z forward, metres) to image pixels.

    The camera (x right, y down, z forward) is ``height`` metres above a flat ground, pitched down
    by ``pitch_deg`` and rolled by ``roll_deg`` about its optical axis (positive turns the
    ground clockwise in the image).
    """
    K = as_intrinsics(K)
    if not height > 0:
        raise RordError(f"camera height must be positive, got {height}")
    p, r = np.radians(pitch_deg), np.radians(roll_deg)
    Rx = np.array([[1, 0, 0], [0, np.cos(p), -np.sin(p)], [0, np.sin(p), np.cos(p)]])
    Rz = np.array([[np.cos(r), -np.sin(r), 0], [np.sin(r), np.cos(r), 0], [0, 0, 1.0]])
    # ground point (X, Z) in the level frame at the camera is (X, height, Z)
    M = np.array([[1, 0, 0], [0, 0, height], [0, 1, 0.0]])
    return K @ Rz @ Rx @ M


def ipm_from_camera(
    K: Any,
    height: float,
    pitch_deg: float,
    size: int | tuple[int, int] = DEFAULT_SIZE,
    x_range: tuple[float, float] = (-10.0, 10.0),
    z_range: tuple[float, float] = (3.0, 40.0),
    roll_deg: float = 0.0,
) -> np.ndarray:
    """Bird's-eye homography (image → top view) from camera height, pitch and intrinsics.

    The output covers the ground rectangle ``x_range`` × ``z_range`` (metres, forward at the
    top); pixels are square when the output aspect matches the rectangle's.
    """
    w, h = _size2(size)
    (x0, x1), (z0, z1) = x_range, z_range
    if not (x1 > x0 and z1 > z0 and z0 > 0):
        raise RordError("ground ranges must be increasing, with the near distance above 0")
    G = ground_to_image(K, height, pitch_deg, roll_deg)
    # horizon check: every point of the ground rectangle must be in front of the camera
    corners = np.array([[x0, z0, 1], [x1, z0, 1], [x1, z1, 1], [x0, z1, 1.0]]) @ G.T
    if np.any(corners[:, 2] <= 0):
        raise RordError("part of the ground rectangle is behind the camera (check pitch/ranges)")
    # output pixel (u, v) → ground (X, Z): X = x0 + u·sx, Z = z1 − v·sz
    sx, sz = (x1 - x0) / (w - 1), (z1 - z0) / (h - 1)
    B = np.array([[sx, 0, x0], [0, -sz, z1], [0, 0, 1.0]])
    return check_homography(np.linalg.inv(G @ B), "inverse perspective mapping")


def ipm_sequence(
    images: list[str | Path], H: np.ndarray, size: int | tuple[int, int], out_dir: str | Path
) -> list[Path]:
    """Warp every frame of one camera with its (saved) IPM homography; writes <stem>.png."""
    from rord.image_io import read_image, write_image

    H = check_homography(H)
    out = Path(out_dir)
    written = []
    for p in images:
        dst = out / f"{Path(p).stem}.png"
        write_image(dst, warp_to_ortho(read_image(p), H, size))
        written.append(dst)
    return written


# -- matching in orthographic views ----------------------------------------------------------
def match_ortho(
    img0: np.ndarray,
    img1: np.ndarray,
    H0: np.ndarray | None,
    H1: np.ndarray | None,
    extractor: Any,
    size: int | tuple[int, int] = DEFAULT_SIZE,
    geometry: str = "homography",
    threshold: float = 3.0,
    keep_fraction: float = 0.5,
) -> dict:
    """Match in the orthographic views, map matches back, verify in the original images.

    ``H0``/``H1`` None = that image is matched as it is. Returns {"ortho": match_images result in
    the views, "original": the same with keypoints and matches in original pixels, "views": the
    two rectified images, "H0"/"H1", "sizes"}.
    """
    from rord.features import Features
    from rord.matching import Matches, verify
    from rord.pipeline import match_images

    views, Hs, sizes = [], [], []
    for img, H, name in ((img0, H0, "A"), (img1, H1, "B")):
        if H is None:
            views.append(img)
            Hs.append(np.eye(3))
            sizes.append((img.shape[1], img.shape[0]))
            continue
        H = check_homography(H, f"homography of image {name}")
        cov = view_coverage(H, (img.shape[1], img.shape[0]), size)
        if cov < 0.01:
            raise RordError(
                f"the homography of image {name} maps it (almost) entirely outside the "
                f"{_size2(size)[0]}×{_size2(size)[1]} view ({cov:.1%} covered); wrong image or size?"
            )
        views.append(warp_to_ortho(img, H, size))
        Hs.append(H)
        sizes.append(_size2(size))
    res = match_images(
        views[0],
        views[1],
        extractor,
        geometry=geometry,
        threshold=threshold,
        ensemble_conf={"keep_fraction": keep_fraction},
    )
    m = res["matches"]
    inv0, inv1 = np.linalg.inv(Hs[0]), np.linalg.inv(Hs[1])

    def back(f: Features, Hinv: np.ndarray, img: np.ndarray) -> Features:
        from rord.geometry import warp_points

        kp = f.keypoints.copy()
        kp[:, :2] = warp_points(Hinv, f.xy)
        return Features(kp, f.scores, f.descriptors, (img.shape[1], img.shape[0]))

    from rord.geometry import warp_points

    p0, p1 = warp_points(inv0, m.pts0), warp_points(inv1, m.pts1)
    h0, w0 = img0.shape[:2]
    h1, w1 = img1.shape[:2]
    ok = (
        np.isfinite(p0).all(1)
        & np.isfinite(p1).all(1)
        & (p0[:, 0] >= -0.5)
        & (p0[:, 0] <= w0 - 0.5)
        & (p0[:, 1] >= -0.5)
        & (p0[:, 1] <= h0 - 0.5)
        & (p1[:, 0] >= -0.5)
        & (p1[:, 0] <= w1 - 0.5)
        & (p1[:, 1] >= -0.5)
        & (p1[:, 1] <= h1 - 0.5)
    )
    mo = Matches(
        p0[ok].astype(np.float32),
        p1[ok].astype(np.float32),
        m.idx0[ok],
        m.idx1[ok],
        m.distance[ok],
        m.head[ok],
    )
    mo.info = {k: v for k, v in m.info.items() if k != "verify"}
    mo = verify(mo, {"geometry": geometry, "threshold": threshold})
    f0 = {k: back(v, inv0, img0) for k, v in res["features0"].items()}
    f1 = {k: back(v, inv1, img1) for k, v in res["features1"].items()}
    orig = dict(res)
    orig |= {
        "features0": f0,
        "features1": f1,
        "keypoints0": back(res["keypoints0"], inv0, img0),
        "keypoints1": back(res["keypoints1"], inv1, img1),
        "matches": mo,
        "ortho_mask": ok,
    }
    return {
        "ortho": res,
        "original": orig,
        "views": views,
        "H0": Hs[0],
        "H1": Hs[1],
        "sizes": sizes,
    }


def stack_panels(top: np.ndarray, bottom: np.ndarray) -> np.ndarray:
    """Two pictures one above the other (left-aligned, black padding)."""
    w = max(top.shape[1], bottom.shape[1])
    out = np.zeros((top.shape[0] + bottom.shape[0], w, 3), np.uint8)
    out[: top.shape[0], : top.shape[1]] = top
    out[top.shape[0] :, : bottom.shape[1]] = bottom
    return out


def _ortho_homographies(args, img0: np.ndarray, img1: np.ndarray):
    """H for each image from --ortho-a/--ortho-b files or from depth (--ortho auto)."""
    Hs: list[np.ndarray | None] = [None, None]
    info: list[dict] = [{"source": "none"}, {"source": "none"}]
    for i, hfile in enumerate((args.ortho_a, args.ortho_b)):
        if hfile:
            Hs[i] = load_homography(hfile)
            info[i] = {"source": str(hfile)}
    if getattr(args, "ortho", None) == "auto":
        need = [i for i in (0, 1) if Hs[i] is None]
        depths = (args.depth_a, args.depth_b)
        if any(not depths[i] for i in need):
            raise RordError("--ortho auto needs --depth-a and --depth-b (16-bit depth images)")
        if not args.camera:
            raise RordError("--ortho auto needs --camera (file with fx fy cx cy [depth_scale])")
        cam = read_camera(args.camera)
        for i in need:
            img = (img0, img1)[i]
            depth = read_depth(depths[i])
            check_depth_shape(depth, img.shape, f"depth of image {'AB'[i]}")
            v = rectify_rgbd(img, depth, cam, "auto", size=args.ortho_size)
            Hs[i] = v.H
            info[i] = {"source": "auto", **v.info}
    if Hs[0] is None and Hs[1] is None:
        raise RordError("give --ortho-a/--ortho-b homography files, or --ortho auto with depth")
    return Hs, info


def cli_match_ortho(args) -> int:
    """``rord match A B --ortho-a HA.npy --ortho-b HB.npy`` (or ``--ortho auto``)."""
    import argparse

    from rord.cli import get_extractor, report
    from rord.image_io import read_image

    img0, img1 = read_image(args.image0), read_image(args.image1)
    Hs, info = _ortho_homographies(args, img0, img1)
    ex = get_extractor(args)
    out = match_ortho(
        img0,
        img1,
        Hs[0],
        Hs[1],
        ex,
        args.ortho_size,
        args.geometry,
        args.threshold,
        args.keep_fraction,
    )
    mo = out["ortho"]["matches"]
    print(f"orthographic views: {mo.num_inliers} {mo.geometry} inliers of {len(mo)} matches")
    extra = {
        "orthographic": {
            "homography0": out["H0"].tolist(),
            "homography1": out["H1"].tolist(),
            "size0": list(out["sizes"][0]),
            "size1": list(out["sizes"][1]),
            "homography_source": [info[0], info[1]],
            "num_matches": len(mo),
            "num_inliers": mo.num_inliers,
            "model": None if mo.model is None else np.asarray(mo.model).tolist(),
            "matches_inside_images": int(out["original"]["ortho_mask"].sum()),
        }
    }
    quiet = argparse.Namespace(**{**vars(args), "viz": None})
    report(out["original"], quiet, img0, img1, extra)
    if args.viz:
        from rord.image_io import write_image
        from rord.viz import draw_matches

        m = out["original"]["matches"]
        top = draw_matches(
            out["views"][0],
            out["views"][1],
            mo.pts0,
            mo.pts1,
            mo.inliers,
            title=f"{args.model} orthographic: {mo.num_inliers}/{len(mo)} inliers",
        )
        bottom = draw_matches(
            img0,
            img1,
            m.pts0,
            m.pts1,
            m.inliers,
            title=f"original views: {m.num_inliers}/{len(m)} inliers",
        )
        write_image(args.viz, stack_panels(top, bottom))
        print(f"wrote {args.viz}")
    return 0


# -- synthetic scenes with exact ground truth ------------------------------------------------
def noise_texture(size: tuple[int, int], seed: int = 0) -> np.ndarray:
    """A colour texture of blobs at several scales: rich in corners and blobs for any detector."""
    w, h = size
    rng = np.random.default_rng(seed)
    acc = np.zeros((h, w, 3), np.float32)
    for sigma in (1.5, 3.0, 6.0, 12.0):
        n = rng.standard_normal((h, w, 3)).astype(np.float32)
        acc += cv2.GaussianBlur(n, (0, 0), sigma) * sigma
    acc -= acc.mean((0, 1))
    acc /= acc.std((0, 1)) * 4
    return np.clip((acc + 0.5) * 255, 0, 255).astype(np.uint8)


@dataclass
class TexturedPlane:
    """A rectangle in world coordinates: origin + a·u + b·v for a ∈ [0, width], b ∈ [0, height].

    The texture's pixel (i, j) sits at a = (i + 0.5)·width/W, b = (j + 0.5)·height/H.
    """

    origin: np.ndarray
    u: np.ndarray
    v: np.ndarray
    width: float
    height: float
    texture: np.ndarray

    def texture_to_world(self) -> np.ndarray:
        """4×3 matrix taking homogeneous texture pixel coordinates (i, j, 1) to world points."""
        th, tw = self.texture.shape[:2]
        sa, sb = self.width / tw, self.height / th
        A = np.c_[self.u * sa, self.v * sb, self.origin + 0.5 * sa * self.u + 0.5 * sb * self.v]
        return np.r_[A, [[0, 0, 1.0]]]


def render_planes(
    planes: list[TexturedPlane],
    K: np.ndarray,
    T_cam_world: np.ndarray,
    size: tuple[int, int],
    background: int = 0,
) -> tuple[np.ndarray, np.ndarray]:
    """Ray-cast textured rectangles: returns (RGB uint8, depth in metres with 0 = no surface)."""
    w, h = size
    K = as_intrinsics(K)
    R, t = T_cam_world[:3, :3], T_cam_world[:3, 3]
    C = -R.T @ t
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    rays = np.stack([(xs - K[0, 2]) / K[0, 0], (ys - K[1, 2]) / K[1, 1], np.ones_like(xs)], -1)
    D = rays @ R  # world directions (R^T d for each pixel), z_cam = 1 along d
    depth = np.full((h, w), np.inf)
    rgb = np.full((h, w, 3), background, np.uint8)
    for pl in planes:
        n = np.cross(pl.u, pl.v)
        den = D @ n
        with np.errstate(divide="ignore", invalid="ignore"):
            tt = ((pl.origin - C) @ n) / den
        X = C + tt[..., None] * D
        a = (X - pl.origin) @ pl.u
        b = (X - pl.origin) @ pl.v
        hit = (tt > 0) & (a >= 0) & (a <= pl.width) & (b >= 0) & (b <= pl.height) & (tt < depth)
        th, tw = pl.texture.shape[:2]
        mx = (a / pl.width * tw - 0.5).astype(np.float32)
        my = (b / pl.height * th - 0.5).astype(np.float32)
        col = cv2.remap(
            pl.texture,
            np.where(hit, mx, -1),
            np.where(hit, my, -1),
            cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_REPLICATE,
        )
        rgb[hit] = col[hit]
        depth[hit] = tt[hit]
    depth[~np.isfinite(depth)] = 0
    return rgb, depth


def load_regions(path: str | Path) -> dict:
    """Read a regions JSON ({image name: {"polygon"|"box"|"mask": ...}})."""
    try:
        return json.loads(Path(path).read_text())
    except (OSError, ValueError) as e:
        raise RordError(f"cannot read regions file {path}: {e}") from None


# -- command line: rord ortho / rord ipm -----------------------------------------------------
def parse_region(text: str) -> Any:
    """--region: 'auto', a JSON file ({name: region} or one region), 'x0,y0,x1,y1' or 'x,y x,y …'."""
    if text == "auto":
        return "auto"
    p = Path(text)
    if p.suffix.lower() == ".json":
        return load_regions(p)
    if p.suffix.lower() in (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff"):
        if not p.is_file():
            raise RordError(f"region mask image not found: {p}")
        return {"mask": str(p)}
    try:
        groups = [[float(x) for x in g.split(",")] for g in text.split()]
    except ValueError:
        raise RordError(
            f"cannot parse region '{text}' (auto, file.json, mask.png, x0,y0,x1,y1 "
            "or a polygon 'x,y x,y x,y')"
        ) from None
    if len(groups) == 1 and len(groups[0]) == 4:
        return {"box": groups[0]}
    if all(len(g) == 2 for g in groups) and len(groups) >= 3:
        return {"polygon": groups}
    raise RordError(f"cannot parse region '{text}': a box needs 4 numbers, a polygon ≥ 3 points")


def _pick_region(regions: Any, image: str | Path) -> Any:
    """A regions JSON may map image names (stem or file name) to regions."""
    if isinstance(regions, dict) and not ({"polygon", "box", "mask"} & set(regions)):
        for key in (Path(image).stem, Path(image).name, str(image)):
            if key in regions:
                return regions[key]
        raise RordError(f"the regions file has no entry for {Path(image).stem}")
    return regions


def cmd_ortho(args) -> int:
    from rord.image_io import read_image

    cam = read_camera(args.camera)
    rgb = read_image(args.image)
    depth = read_depth(args.depth)
    region = _pick_region(parse_region(args.region), args.image)
    view = rectify_rgbd(
        rgb,
        depth,
        cam,
        region,
        size=args.size,
        max_depth=args.max_depth,
        threshold=args.plane_threshold,
    )
    npy, png = view.save(args.out)
    i = view.info
    print(
        f"plane normal {i['normal']}, {i['distance_m']:.3f} m away, seen at "
        f"{i['view_angle_deg']:.1f}°, RMSE {i['plane_rmse_m'] * 1000:.1f} mm, "
        f"{i['inlier_fraction']:.0%} inliers"
    )
    print(f"wrote {npy} and {png}")
    return 0


def cmd_ipm(args) -> int:
    from rord.image_io import read_image

    size = (args.width, args.height_px)
    if args.load:
        H = load_homography(args.load)
    elif args.points:
        pts = np.array([[float(v) for v in p.split(",")] for p in args.points.split()], np.float64)
        H = ipm_from_points(pts, size)
    elif args.cam_height is not None and args.pitch is not None and args.camera:
        cam = read_camera(args.camera)
        H = ipm_from_camera(
            cam.K,
            args.cam_height,
            args.pitch,
            size,
            tuple(args.x_range),
            tuple(args.z_range),
            args.roll,
        )
    else:
        raise RordError(
            "give --load H.npy, --points 'x,y x,y x,y x,y', or "
            "--camera with --cam-height and --pitch"
        )
    if args.save:
        save_homography(args.save, H)
        print(f"wrote {args.save}")
    if args.images:
        if not args.out:
            raise RordError("--out DIR is needed to write the bird's-eye views")
        read_image(args.images[0])  # fail early on a bad first frame
        written = ipm_sequence(args.images, H, size, args.out)
        print(f"wrote {len(written)} bird's-eye view(s) to {args.out}")
    return 0


def register_cli(subparsers) -> None:
    """``rord ortho`` (rectify one RGB-D image) and ``rord ipm`` (road bird's-eye views)."""
    o = subparsers.add_parser("ortho", help="orthographic view of a plane from RGB-D (.npy + .png)")
    o.add_argument("image")
    o.add_argument("--depth", required=True, help="16-bit depth registered to the image")
    o.add_argument("--camera", required=True, help="camera file: fx fy cx cy [depth_scale]")
    o.add_argument(
        "--region",
        default="auto",
        help="auto | regions.json | mask.png | 'x0,y0,x1,y1' | 'x,y x,y x,y …'",
    )
    o.add_argument("--size", type=int, default=DEFAULT_SIZE)
    o.add_argument("--max-depth", type=float, default=DEFAULT_MAX_DEPTH)
    o.add_argument("--plane-threshold", type=float, default=None, help="RANSAC distance (m)")
    o.add_argument("--out", required=True, help="output prefix: writes PREFIX.npy and PREFIX.png")
    o.set_defaults(func=cmd_ortho)

    p = subparsers.add_parser(
        "ipm", help="inverse perspective mapping (bird's-eye view) of a camera"
    )
    p.add_argument("images", nargs="*", help="frames of one camera to warp")
    p.add_argument(
        "--points",
        default=None,
        help="four road points 'x,y x,y x,y x,y' (near left, near right, far right, far left)",
    )
    p.add_argument("--camera", default=None, help="camera file (with --cam-height, --pitch)")
    p.add_argument("--cam-height", type=float, default=None, help="camera height above ground (m)")
    p.add_argument("--pitch", type=float, default=None, help="downward pitch (degrees)")
    p.add_argument("--roll", type=float, default=0.0)
    p.add_argument(
        "--x-range", type=float, nargs=2, default=[-10.0, 10.0], metavar=("LEFT", "RIGHT")
    )
    p.add_argument("--z-range", type=float, nargs=2, default=[3.0, 40.0], metavar=("NEAR", "FAR"))
    p.add_argument("--width", type=int, default=DEFAULT_SIZE)
    p.add_argument("--height-px", type=int, default=DEFAULT_SIZE)
    p.add_argument("--save", default=None, help="save the homography (.npy) for the sequence")
    p.add_argument("--load", default=None, help="reuse a saved homography")
    p.add_argument("--out", default=None, help="folder for the warped frames")
    p.set_defaults(func=cmd_ipm)
