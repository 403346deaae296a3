"""Homography helpers shared by matching, training, orthographic views and evaluation."""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np

from rord.errors import RordError


def warp_points(H: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Apply a 3×3 homography to N×2 points (x, y). Points at infinity become NaN."""
    pts = np.asarray(pts, np.float64).reshape(-1, 2)
    ph = np.concatenate([pts, np.ones((len(pts), 1))], axis=1) @ np.asarray(H, np.float64).T
    z = ph[:, 2:3]
    with np.errstate(divide="ignore", invalid="ignore"):
        out = ph[:, :2] / np.where(np.abs(z) < 1e-12, np.nan, z)
    return out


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


def corner_error(H_est: np.ndarray | None, H_gt: np.ndarray, width: int, height: int) -> float:
    """Mean distance of the four image corners mapped by the estimated vs true homography."""
    if H_est is None:
        return float("inf")
    c = np.array([[0, 0], [width - 1, 0], [width - 1, height - 1], [0, height - 1]], np.float64)
    d = np.linalg.norm(warp_points(H_est, c) - warp_points(H_gt, c), axis=1)
    return float(np.mean(d)) if np.all(np.isfinite(d)) else float("inf")


def rotation_homography(
    angle_deg: float, width: int, height: int
) -> tuple[np.ndarray, tuple[int, int]]:
    """In-plane rotation about the image centre on a canvas enlarged so nothing is cut off.

    Returns H (source → rotated pixels) and the (width, height) of the new canvas.
    """
    a = np.deg2rad(angle_deg)
    c, s = np.cos(a), np.sin(a)
    nw = int(np.ceil(abs(width * c) + abs(height * s)))
    nh = int(np.ceil(abs(width * s) + abs(height * c)))
    cx, cy = (width - 1) / 2, (height - 1) / 2
    ncx, ncy = (nw - 1) / 2, (nh - 1) / 2
    R = np.array([[c, s, 0], [-s, c, 0], [0, 0, 1]])  # counter-clockwise on screen for a > 0
    T0 = np.array([[1, 0, -cx], [0, 1, -cy], [0, 0, 1]])
    T1 = np.array([[1, 0, ncx], [0, 1, ncy], [0, 0, 1]])
    return T1 @ R @ T0, (nw, nh)


def photo_in_canvas(
    gray: np.ndarray, black: int = 10, tol: float = 0.02
) -> tuple[float, float, float, float] | None:
    """The photo inside a black canvas, as a turned copy (``rotation_homography``) or a
    letterboxed one leaves it: (cx, cy, width, height) of the lit rectangle in ``gray``'s
    pixels (H×W uint8), or None for an image that is not one (no black margin, or the lit part
    not a rectangle whose four corners touch the canvas's edges, e.g. an object on black).

    Why: a camera's focal length follows the photo, not the canvas. COLMAP's prior is 1.2 × the
    longer side, 25 % too long on a 45° turn of a 4:3 photo, and on 500 turned frames of 7-Scenes
    that cost AUC@10 0.077 of the 0.100 it lost (docs/results.md)."""
    g = np.asarray(gray)
    if g.ndim != 2 or min(g.shape) < 16:
        return None
    H, W = g.shape
    if max(g[0, 0], g[0, -1], g[-1, 0], g[-1, -1]) > black:
        return None  # a lit corner: no canvas (the quick answer for most photos)
    lit = (g > black).astype(np.uint8)
    contours, _ = cv2.findContours(lit, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    if not contours:
        return None
    outline = max(contours, key=cv2.contourArea)
    (cx, cy), (rw, rh), angle = cv2.minAreaRect(outline)
    area = cv2.contourArea(outline)
    if rw * rh <= 0 or rw * rh > (1 - tol) * W * H or area < 0.2 * W * H:
        return None  # no margin worth the name, or a small thing on black
    if area < (1 - 1.5 * tol) * rw * rh or lit.sum() > area + tol * W * H:
        return None  # not a filled rectangle, or more lit outside it
    corners = cv2.boxPoints(((cx, cy), (rw, rh), angle))
    edge = tol * max(W, H)
    gap = np.minimum.reduce(
        [corners[:, 0], W - 1 - corners[:, 0], corners[:, 1], H - 1 - corners[:, 1]]
    )
    if (np.abs(gap) > edge).any():
        return None  # its corners do not touch the canvas's edges
    return float(cx), float(cy), float(rw), float(rh)


def random_homography(
    rng: np.random.Generator,
    width: int,
    height: int,
    max_angle: float = 0.0,
    full_rotation: bool = False,
    scale: tuple[float, float] = (1.0, 1.0),
    shear: float = 0.0,
    perspective: float = 0.0,
    translation: float = 0.0,
) -> np.ndarray:
    """H = H_rot · H_shear · H_persp · H_scale about the image centre (the RoRD recipe's order)."""
    cx, cy = width / 2, height / 2
    theta = (
        rng.uniform(0, 2 * np.pi)
        if full_rotation
        else np.deg2rad(rng.uniform(-max_angle, max_angle))
    )
    c, s = np.cos(theta), np.sin(theta)
    Hr = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    Hsh = np.array(
        [[1, rng.uniform(-shear, shear), 0], [rng.uniform(-shear, shear), 1, 0], [0, 0, 1.0]]
    )
    Hp = np.array(
        [
            [1, 0, 0],
            [0, 1, 0],
            [rng.uniform(-perspective, perspective), rng.uniform(-perspective, perspective), 1.0],
        ]
    )
    sc = np.exp(rng.uniform(np.log(scale[0]), np.log(scale[1])))
    Hs = np.diag([sc, sc, 1.0])
    tx, ty = rng.uniform(-translation, translation, 2) * np.array([width, height])
    T0 = np.array([[1, 0, -cx], [0, 1, -cy], [0, 0, 1.0]])
    T1 = np.array([[1, 0, cx + tx], [0, 1, cy + ty], [0, 0, 1.0]])
    return T1 @ Hr @ Hsh @ Hp @ Hs @ T0


def ransac_similarity(
    src: np.ndarray,
    dst: np.ndarray,
    threshold: float,
    max_iters: int,
    confidence: float,
    min_inliers: int = 2,
) -> tuple[np.ndarray, np.ndarray] | None:
    """Similarity (rotation, uniform scale, shift) src → dst by RANSAC with 10 refinement
    iterations: (2×3 matrix, inlier mask), or None below 3 points or ``min_inliers`` inliers."""
    if len(src) < 3:
        return None
    M, mask = cv2.estimateAffinePartial2D(
        src,
        dst,
        method=cv2.RANSAC,
        ransacReprojThreshold=threshold,
        maxIters=max_iters,
        confidence=confidence,
        refineIters=10,
    )
    if M is None or mask is None:
        return None
    inliers = mask.ravel().astype(bool)
    if inliers.sum() < min_inliers:
        return None
    return M, inliers
