"""Synthetic scenes with exact ground truth: noise textures and ray-cast textured rectangles
(images and depth from any camera pose). Used by the tests and benchmarks."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from rord.geometry.camera import as_intrinsics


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
