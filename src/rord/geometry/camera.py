"""Pinhole camera geometry: intrinsics, pixels ↔ 3D points with depth, normals of depth clouds.

Pixels: x right, y down, integer coordinates at pixel centres; depth in metres (NaN = invalid).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from rord.errors import RordError

# plausible focal lengths, as a multiple of the image's longer side: a field of view of about
# 169° (fisheye-wide for a pinhole model) down to 0.6° (a 2400 mm telephoto on full frame)
FOCAL_RANGE = (0.05, 100.0)


def as_intrinsics(K: Any) -> np.ndarray:
    """A 3×3 float intrinsics matrix from a camera (anything with ``.K``, e.g.
    ``rord.io.camera.Camera``), a 3×3 array or (fx, fy, cx, cy)."""
    if hasattr(K, "K") and not isinstance(K, np.ndarray):
        return np.asarray(K.K, np.float64)
    K = np.asarray(K, np.float64)
    if K.shape == (4,):
        K = np.array([[K[0], 0, K[2]], [0, K[1], K[3]], [0, 0, 1.0]])
    if K.shape != (3, 3) or not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise RordError("intrinsics must be a 3×3 matrix with positive focal lengths")
    return K


def check_intrinsics(K: Any, image_shape: tuple[int, ...], name: str = "camera") -> np.ndarray:
    """``as_intrinsics`` plus sanity for an image of ``image_shape`` (H, W, …): focal lengths
    within ``FOCAL_RANGE`` × the longer side, the principal point within one image size of
    the image, no skew. A one-line error names the value (e.g. a focal length of 1e-300, which
    would overflow every later step)."""
    K = as_intrinsics(K)
    h, w = int(image_shape[0]), int(image_shape[1])
    side = max(w, h)
    lo, hi = FOCAL_RANGE[0] * side, FOCAL_RANGE[1] * side
    for label, f in (("fx", K[0, 0]), ("fy", K[1, 1])):
        if not lo <= f <= hi:
            raise RordError(
                f"{name}: {label} = {f:g} px is implausible for a {w}×{h} image (expected "
                f"{lo:g}…{hi:g} px, a field of view between 0.6° and 169°)"
            )
    for label, c, n in (("cx", K[0, 2], w), ("cy", K[1, 2], h)):
        if not -n <= c <= 2 * n:
            raise RordError(
                f"{name}: principal point {label} = {c:g} px is far outside the {w}×{h} image"
            )
    if K[0, 1] != 0 or K[1, 0] != 0 or K[2, 0] != 0 or K[2, 1] != 0 or K[2, 2] != 1:
        raise RordError(f"{name}: intrinsics must be [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]")
    return K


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


def lift(pts: np.ndarray, z: np.ndarray, K: np.ndarray) -> np.ndarray:
    """3D points of pixels ``pts`` (N×2) at depths ``z`` (N)."""
    pts = np.asarray(pts, np.float64).reshape(-1, 2)
    return np.c_[(pts[:, 0] - K[0, 2]) * z / K[0, 0], (pts[:, 1] - K[1, 2]) * z / K[1, 1], z]


def sample_depth(
    depth_m: np.ndarray, pts: np.ndarray, edge_threshold: float | None = None
) -> np.ndarray:
    """Depth at the nearest pixel of each point (NaN outside, invalid or on a depth edge)."""
    h, w = depth_m.shape
    pts = np.asarray(pts, np.float64).reshape(-1, 2)
    z = np.full(len(pts), np.nan)
    fin = np.isfinite(pts).all(1)
    u = np.full(len(pts), -1)
    v = np.full(len(pts), -1)
    u[fin] = np.round(pts[fin, 0]).astype(int)
    v[fin] = np.round(pts[fin, 1]).astype(int)
    ok = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    z[ok] = depth_m[v[ok], u[ok]]
    if edge_threshold is not None:
        pad = np.pad(depth_m, 1, constant_values=np.nan)
        win = np.stack(
            [pad[v[ok] + 1 + dy, u[ok] + 1 + dx] for dy in (-1, 0, 1) for dx in (-1, 0, 1)]
        )
        spread = np.fmax.reduce(win, 0) - np.fmin.reduce(win, 0)  # fmax/fmin skip NaN
        zz = z[ok]
        zz[~(spread <= edge_threshold)] = np.nan
        z[ok] = zz
    return z


def organised_cloud(depth_m: np.ndarray, K: np.ndarray) -> np.ndarray:
    """H×W×3 camera-frame points of every pixel (NaN where the depth is invalid)."""
    h, w = depth_m.shape
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    return np.stack(
        [(xs - K[0, 2]) * depth_m / K[0, 0], (ys - K[1, 2]) * depth_m / K[1, 1], depth_m], -1
    )


def depth_normals(points_img: np.ndarray, step: int = 2) -> np.ndarray:
    """Normals of an organised H×W×3 cloud from central differences ``step`` pixels apart.

    A step of a few pixels keeps depth quantisation from dominating the normal (NaN where
    undefined, e.g. next to holes).
    """
    k = max(int(step), 1)
    dx = np.full_like(points_img, np.nan)
    dy = np.full_like(points_img, np.nan)
    dx[:, k:-k] = points_img[:, 2 * k :] - points_img[:, : -2 * k]
    dy[k:-k] = points_img[2 * k :] - points_img[: -2 * k]
    n = np.cross(dx, dy)
    ln = np.linalg.norm(n, axis=-1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        n = n / ln
    n[~np.isfinite(n).all(-1)] = np.nan
    return n
