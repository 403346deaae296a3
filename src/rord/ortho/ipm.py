"""Inverse perspective mapping: bird's-eye views of road scenes (from four points, or from the
camera's height, pitch and intrinsics), and warping a camera's frames with a saved homography."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import numpy as np

from rord.errors import RordError
from rord.geometry.camera import as_intrinsics
from rord.geometry.homography import check_homography
from rord.io.images import read_image, write_image
from rord.ortho.rectify import DEFAULT_SIZE, view_size, warp_to_ortho


def ipm_from_points(
    src: np.ndarray, size: int | tuple[int, int], dst: np.ndarray | None = None
) -> np.ndarray:
    """Homography taking four image points of a road polygon to a rectangle.

    ``src`` is ordered bottom-left, bottom-right, top-right, top-left (near to far); ``dst``
    defaults to the corners of the (w, h) output, so the polygon fills the bird's-eye view.
    """
    w, h = view_size(size)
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
    w, h = view_size(size)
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
    H = check_homography(H)
    out = Path(out_dir)
    written = []
    for p in images:
        dst = out / f"{Path(p).stem}.png"
        write_image(dst, warp_to_ortho(read_image(p), H, size))
        written.append(dst)
    return written
