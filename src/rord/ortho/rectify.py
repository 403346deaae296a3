"""Orthographic (surface-normal) views and inverse perspective mapping.

RoRD matches two views of a planar surface after warping each to a virtual camera that looks at
the plane head-on: the remaining difference between the views is then an in-plane rotation (plus
scale and shift), which the rotation-robust descriptors handle. This module builds that warp from
an RGB-D image (plane fit → rotation → homography); ``rord.ortho.ipm`` does the road-scene variant
(inverse perspective mapping), ``rord.io.homography`` reads the authors' precomputed homographies
and ``rord.pipelines.pair.match_ortho`` matches in the views. Homographies follow the RoRD demo convention: ``H`` maps perspective pixels to
orthographic pixels and the view is ``cv2.warpPerspective(image, H, (size, size))``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from rord.errors import RordError
from rord.geometry.camera import as_intrinsics, backproject, check_intrinsics
from rord.geometry.homography import check_homography
from rord.io.camera import DEFAULT_MAX_DEPTH, Camera, check_depth_shape, depth_to_metres
from rord.io.homography import save_homography
from rord.io.images import write_image
from rord.ortho.plane import MIN_PLANE_POINTS, Plane, dominant_plane, fit_plane, region_mask

DEFAULT_SIZE = 400  # the RoRD demo's orthographic views are 400×400
MAX_VIEW_ANGLE = 80.0  # degrees between the plane normal and the viewing ray: beyond = edge-on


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


def view_size(size: int | tuple[int, int]) -> tuple[int, int]:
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
    out = view_size(size)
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
    K = check_intrinsics(camera, np.asarray(rgb).shape)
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
        if n_valid < MIN_PLANE_POINTS:
            raise RordError(
                f"the region has only {n_valid} valid depth pixel(s); need at least "
                f"{MIN_PLANE_POINTS} for a plane"
            )
        pts, _ = backproject(z, K, mask)
        plane = fit_plane(pts, threshold, seed=seed)
        how = "region"
    pts, uv = backproject(z, K, mask)
    on = np.abs(pts @ plane.normal + plane.d) < plane.threshold
    H, R = rectify_plane(
        K, plane, uv[on] if on.sum() >= 3 else uv, size, margin, robust=how == "auto"
    )
    out = view_size(size)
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
    return cv2.warpPerspective(
        image, np.asarray(H, np.float64), view_size(size), flags=interpolation
    )


def view_coverage(
    H: np.ndarray, image_size: tuple[int, int], size: int | tuple[int, int] = DEFAULT_SIZE
) -> float:
    """Fraction of the output view that comes from inside the (w, h) source image."""
    w, h = view_size(size)
    ys, xs = np.mgrid[0:h:4, 0:w:4]
    src = np.c_[xs.ravel(), ys.ravel(), np.ones(xs.size)] @ np.linalg.inv(H).T
    with np.errstate(divide="ignore", invalid="ignore"):
        u, v = src[:, 0] / src[:, 2], src[:, 1] / src[:, 2]
    inside = (u >= 0) & (u <= image_size[0] - 1) & (v >= 0) & (v <= image_size[1] - 1)
    return float(inside.mean())
