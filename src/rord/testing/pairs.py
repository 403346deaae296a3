"""Image pairs with a known homography: an image and its rotated (and mildly warped) copy.

The one generator behind ``rord demo``, the tests and the benchmarks. ``H`` maps pixels of the
image to pixels of the copy (``cv2.warpPerspective(img, H, size)``), scaled to H[2, 2] = 1.
"""

from __future__ import annotations

import cv2
import numpy as np
import skimage.data

from rord.geometry.homography import rotation_homography, warp_points


def centred(M: np.ndarray, width: int, height: int) -> np.ndarray:
    """``M`` applied about the image centre (w/2, h/2) instead of the origin."""
    c = np.array([[1, 0, -width / 2], [0, 1, -height / 2], [0, 0, 1.0]])
    return np.linalg.inv(c) @ np.asarray(M, np.float64) @ c


def fit_canvas(H: np.ndarray, width: int, height: int) -> tuple[np.ndarray, tuple[int, int]]:
    """``H`` shifted so that the whole warped (w, h) image lies on the canvas, and that canvas."""
    corners = np.array([[0, 0], [width, 0], [width, height], [0, height]], np.float64)
    lo = warp_points(H, corners).min(0)
    H = np.array([[1, 0, -lo[0]], [0, 1, -lo[1]], [0, 0, 1.0]]) @ H
    hi = warp_points(H, corners).max(0)
    return H, (int(np.ceil(hi[0])), int(np.ceil(hi[1])))


def rotated_pair(
    img: np.ndarray, angle: float, pre: np.ndarray | None = None, fit: bool = False
) -> tuple[np.ndarray, np.ndarray]:
    """(copy, H): ``img`` warped by ``pre`` (pixel coordinates, e.g. ``centred(perspective)``),
    then turned by ``angle`` degrees (counter-clockwise on screen) about its centre.

    The canvas is the rotation's enlarged canvas (``rotation_homography``), or with ``fit`` the
    bounding box of the whole warped image.
    """
    h, w = img.shape[:2]
    R, size = rotation_homography(angle, w, h)
    H = R if pre is None else R @ np.asarray(pre, np.float64)
    if fit:
        H, size = fit_canvas(H, w, h)
    H = H / H[2, 2]
    return cv2.warpPerspective(img, H, size, flags=cv2.INTER_LINEAR), H


# the mild perspective and shear of ``rord demo``'s rotated copy (about the image centre)
DEMO_WARP = np.array([[1, 0.03, 0], [0.02, 1, 0], [2e-5, -3e-5, 1.0]])


def demo_pair(angle: float = 135.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A photo shipped with scikit-image and a copy rotated by ``angle`` with mild perspective."""
    img = np.ascontiguousarray(skimage.data.astronaut())
    h, w = img.shape[:2]
    warped, H = rotated_pair(img, angle, centred(DEMO_WARP, w, h))
    return img, warped, H
