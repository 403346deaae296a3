"""Training pairs from depth + pose (D2-Net's MegaDepth layout).

A root holds ``scene_info/<scene>.npz`` (or another folder, ``scene_info=``) with ``image_paths``,
``depth_paths`` (relative to the root), ``intrinsics`` (3×3 each), ``poses`` (4×4 world→camera each),
``overlap_matrix`` and ``scale_ratio_matrix``, in the pickle-free format of ``rord.train.scene_info``
(D2-Net's own files hold pickles: ``rord convert-megadepth`` converts them once); depth maps are HDF5
files with a dataset ``depth`` (metres, 0 = invalid).
Pairs are selected as D2-Net does (overlap in [min, max], scale ratio ≤ max). Their ground truth is
not a homography but point correspondences: pixels of a are back-projected with a's depth, moved
by the relative pose, projected into b and kept where b's depth agrees (relative tolerance).

Pixel convention: integer coordinates are pixel centres (as in the rest of rord); the intrinsics
follow COLMAP (centre of pixel (0, 0) at (0.5, 0.5)), so 0.5 is added before applying K.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from rord.errors import RordError
from rord.io import camera as camera_io
from rord.io.images import read_image
from rord.train.scene_info import read_scene_info


@dataclass
class DepthPair:
    a: np.ndarray  # S×S uint8 crop of image a
    b: np.ndarray  # S×S uint8 crop of image b
    pts_a: np.ndarray  # N×2 float32 (x, y) pixel coordinates in the crop a
    pts_b: np.ndarray  # N×2 float32 matching coordinates in the crop b
    origin_a: tuple[int, int] = (0, 0)  # (x0, y0) of crop a in its full image
    origin_b: tuple[int, int] = (0, 0)
    info: str = ""  # scene and image indices, for logs


def pair_target(pair):
    """What ``d2_loss`` takes for a pair: its H, (pts_a, pts_b) for a depth pair, or the sparse
    ``PointMatches`` of a pair that carries its own ``target`` (SfM pairs, ``rord.train.sfm``)."""
    if isinstance(pair, DepthPair):
        return pair.pts_a, pair.pts_b
    target = getattr(pair, "target", None)
    return target if target is not None else pair.H


def correspondences_from_points(
    pts_a: np.ndarray,
    pts_b: np.ndarray,
    shape_a: tuple[int, int],
    shape_b: tuple[int, int],
    stride: int,
    offset: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Feature cells of A (flat index) and the cells of B their points land on.

    Like ``loss.correspondences`` but from point matches: each cell of A takes the point nearest
    to its centre (dense pixel matches give many per cell); cells whose chosen point lands
    outside B's feature map are dropped.
    """
    pts_a = np.asarray(pts_a, np.float64).reshape(-1, 2)
    pts_b = np.asarray(pts_b, np.float64).reshape(-1, 2)
    if len(pts_a) != len(pts_b):
        raise RordError(f"point matches differ in length: {len(pts_a)} vs {len(pts_b)}")
    ha, wa = shape_a
    hb, wb = shape_b
    ga = (pts_a - offset) / stride
    gb = (pts_b - offset) / stride
    ca, cb = np.round(ga), np.round(gb)
    ok = np.all(np.isfinite(ga) & np.isfinite(gb), axis=1)
    ok &= (ca[:, 0] >= 0) & (ca[:, 0] < wa) & (ca[:, 1] >= 0) & (ca[:, 1] < ha)
    idx = np.flatnonzero(ok)
    src = (ca[idx, 1] * wa + ca[idx, 0]).astype(np.int64)
    dist = np.sum((ga[idx] - ca[idx]) ** 2, axis=1)
    order = np.lexsort((dist, src))  # by cell, nearest to its centre first
    first = np.ones(len(order), bool)
    first[1:] = src[order][1:] != src[order][:-1]
    idx, src = idx[order][first], src[order][first]
    # the cell's own match decides: if it leaves B, the cell has none
    cj, ci = cb[idx, 0], cb[idx, 1]
    inb = (cj >= 0) & (cj < wb) & (ci >= 0) & (ci < hb)
    return src[inb], (ci[inb] * wb + cj[inb]).astype(np.int64)


def _bilinear_depth(
    depth: np.ndarray, xy: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Depth at sub-pixel points, whether all four neighbours are valid (> 0), their min and max."""
    h, w = depth.shape
    x, y = xy[:, 0], xy[:, 1]
    x0, y0 = np.floor(x), np.floor(y)
    inside = (x0 >= 0) & (y0 >= 0) & (x0 + 1 < w) & (y0 + 1 < h)
    xi = np.clip(x0, 0, w - 2).astype(np.int64)
    yi = np.clip(y0, 0, h - 2).astype(np.int64)
    fx, fy = x - xi, y - yi
    d00, d01 = depth[yi, xi], depth[yi, xi + 1]
    d10, d11 = depth[yi + 1, xi], depth[yi + 1, xi + 1]
    valid = inside & (d00 > 0) & (d01 > 0) & (d10 > 0) & (d11 > 0)
    z = (d00 * (1 - fx) + d01 * fx) * (1 - fy) + (d10 * (1 - fx) + d11 * fx) * fy
    lo = np.minimum(np.minimum(d00, d01), np.minimum(d10, d11))
    hi = np.maximum(np.maximum(d00, d01), np.maximum(d10, d11))
    return z, valid, lo, hi


def warp_with_depth(
    xy_a: np.ndarray,
    depth_a: np.ndarray,
    K_a: np.ndarray,
    pose_a: np.ndarray,
    depth_b: np.ndarray,
    K_b: np.ndarray,
    pose_b: np.ndarray,
    depth_tol: float = 0.05,
) -> tuple[np.ndarray, np.ndarray]:
    """Integer pixels ``xy_a`` of a → their pixels in b, and which of them are valid.

    Valid: a's depth > 0, the point lies in front of b and inside it, and b's (bilinear) depth
    and each of its four neighbours agree with the projected depth within ``depth_tol``
    relative (D2-Net checks the interpolated value only) — this drops occlusions, also
    sub-pixel ones at depth edges.
    """
    xy_a = np.asarray(xy_a).reshape(-1, 2)
    xi = xy_a[:, 0].astype(np.int64)
    yi = xy_a[:, 1].astype(np.int64)
    h, w = depth_a.shape
    inside = (xi >= 0) & (xi < w) & (yi >= 0) & (yi < h)
    z = np.where(inside, depth_a[np.clip(yi, 0, h - 1), np.clip(xi, 0, w - 1)], 0).astype(
        np.float64
    )
    uv1 = np.stack([xi + 0.5, yi + 0.5, np.ones(len(xi))], 0)
    X_a = (np.linalg.inv(K_a) @ uv1) * z  # 3×N in camera a
    rel = pose_b @ np.linalg.inv(pose_a)
    X_b = rel[:3, :3] @ X_a + rel[:3, 3:4]
    zb = X_b[2]
    with np.errstate(divide="ignore", invalid="ignore"):
        p = K_b @ X_b
        xy_b = np.stack([p[0] / p[2], p[1] / p[2]], 1) - 0.5
    ok = inside & (z > 0) & (zb > 1e-9) & np.all(np.isfinite(xy_b), axis=1)
    zb_map, valid_b, lo, hi = _bilinear_depth(depth_b, np.where(ok[:, None], xy_b, 0))
    # each of the four neighbours must agree too: no match straddles a depth edge in b
    ok &= valid_b & (np.abs(zb - zb_map) <= depth_tol * zb_map)
    ok &= (zb - lo <= depth_tol * lo) & (hi - zb <= depth_tol * hi)
    return xy_b, ok


def _crop(img: np.ndarray, x0: int, y0: int, size: int) -> np.ndarray:
    """size×size window at (x0, y0), zero-padded where it leaves the image."""
    out = np.zeros((size, size), img.dtype)
    h, w = img.shape[:2]
    xs, ys = max(x0, 0), max(y0, 0)
    xe, ye = min(x0 + size, w), min(y0 + size, h)
    if xe > xs and ye > ys:
        out[ys - y0 : ye - y0, xs - x0 : xe - x0] = img[ys:ye, xs:xe]
    return out


def _crop_origin(centre: float, length: int, size: int) -> int:
    """D2-Net's crop placement: centred on the match, shifted to stay inside the image."""
    o = int(centre) - size // 2
    return max(0, min(o, length - size)) if length >= size else (length - size) // 2


def read_depth(path: Path) -> np.ndarray:
    """A MegaDepth depth map (HDF5 dataset ``depth``, metres) as float32, 0 where invalid."""
    d = camera_io.read_depth(path).astype(np.float32)
    return np.where(np.isfinite(d) & (d > 0), d, 0).astype(np.float32)


def _as_str(p) -> str | None:
    if p is None:
        return None
    if isinstance(p, bytes):
        p = p.decode()
    p = str(p)
    return p if p and p != "None" else None


class MegaDepthPairs:
    """All selected pairs of the scenes under a root, and crops drawn from them.

    Pairs are a pure function of the random generator, so the trainer's (seed, step) resume holds.
    """

    def __init__(
        self,
        root: str | Path,
        scenes: list[str] | None = None,
        min_overlap_ratio: float = 0.5,
        max_overlap_ratio: float = 1.0,
        max_scale_ratio: float = np.inf,
        crop: int = 256,
        depth_tol: float = 0.05,
        min_matches: int = 64,
        scene_info: str | Path | None = None,
    ) -> None:
        self.root = Path(root)
        self.crop, self.depth_tol, self.min_matches = crop, depth_tol, min_matches
        if not self.root.is_dir():
            raise RordError(f"MegaDepth root not found: {self.root}")
        info_dir = Path(scene_info) if scene_info else self.root / "scene_info"
        if not info_dir.is_dir():
            raise RordError(
                f"{self.root}: no scene_info folder (expected scene_info/<scene>.npz)"
                if scene_info is None
                else f"scene info folder not found: {info_dir}"
            )
        files = sorted(info_dir.glob("*.npz"))
        if scenes is not None:
            files = [info_dir / f"{s}.npz" for s in scenes]
        if not files:
            raise RordError(f"{info_dir}: no scene .npz files")
        self.scenes: dict[str, dict] = {}
        self.pairs: list[tuple[str, int, int]] = []
        for f in files:
            name = f.stem
            info = read_scene_info(f)
            self.scenes[name] = info
            valid = (
                (info["overlap_matrix"] >= min_overlap_ratio)
                & (info["overlap_matrix"] <= max_overlap_ratio)
                & (info["scale_ratio_matrix"] <= max_scale_ratio)
            )
            np.fill_diagonal(valid, False)
            has = np.array([_as_str(p) is not None for p in info["image_paths"]])
            has &= np.array([_as_str(p) is not None for p in info["depth_paths"]])
            valid &= has[:, None] & has[None, :]
            self.pairs += [(name, int(i), int(j)) for i, j in zip(*np.nonzero(valid))]
        if not self.pairs:
            raise RordError(
                f"{self.root}: no image pairs with overlap in "
                f"[{min_overlap_ratio}, {max_overlap_ratio}] and scale ratio ≤ {max_scale_ratio}"
            )

    def __len__(self) -> int:
        return len(self.pairs)

    def load_view(self, scene: str, i: int) -> tuple[np.ndarray, np.ndarray]:
        """Gray image and depth map of image i of a scene (same size, or RordError)."""
        info = self.scenes[scene]
        img_path = self.root / _as_str(info["image_paths"][i])
        depth = read_depth(self.root / _as_str(info["depth_paths"][i]))
        gray = cv2.cvtColor(read_image(img_path), cv2.COLOR_RGB2GRAY)
        if gray.shape != depth.shape:
            raise RordError(
                f"{img_path}: image {gray.shape} and depth {depth.shape} differ in size"
            )
        return gray, depth

    def make(self, index: int, rng: np.random.Generator) -> DepthPair:
        """Crops of pair ``index`` centred on a random correspondence, with their matches."""
        scene, i, j = self.pairs[index]
        info = self.scenes[scene]
        img_a, dep_a = self.load_view(scene, i)
        img_b, dep_b = self.load_view(scene, j)
        cams = (info["intrinsics"][i], info["poses"][i], info["intrinsics"][j], info["poses"][j])
        warp = lambda xy: warp_with_depth(  # noqa: E731
            xy, dep_a, cams[0], cams[1], dep_b, cams[2], cams[3], self.depth_tol
        )
        s = self.crop
        # the central match: a random one from a coarse grid over the whole of a
        h, w = dep_a.shape
        step = max(1, s // 32)
        gy, gx = np.mgrid[0:h:step, 0:w:step]
        grid = np.stack([gx.ravel(), gy.ravel()], 1)
        xy_b, ok = warp(grid)
        if ok.any():
            k = int(rng.choice(np.flatnonzero(ok)))
            ca, cb = grid[k], xy_b[k]
        else:
            ca, cb = (w / 2, h / 2), (img_b.shape[1] / 2, img_b.shape[0] / 2)
        ax, ay = _crop_origin(ca[0], w, s), _crop_origin(ca[1], h, s)
        bx, by = _crop_origin(cb[0], img_b.shape[1], s), _crop_origin(cb[1], img_b.shape[0], s)
        yy, xx = np.mgrid[0:s, 0:s]
        pix = np.stack([xx.ravel() + ax, yy.ravel() + ay], 1)
        xy_b, ok = warp(pix)
        q = xy_b - (bx, by)
        ok &= (q[:, 0] >= 0) & (q[:, 0] <= s - 1) & (q[:, 1] >= 0) & (q[:, 1] <= s - 1)
        return DepthPair(
            _crop(img_a, ax, ay, s),
            _crop(img_b, bx, by, s),
            (pix[ok] - (ax, ay)).astype(np.float32),
            q[ok].astype(np.float32),
            (ax, ay),
            (bx, by),
            f"{scene}:{i}-{j}",
        )

    def sample(self, rng: np.random.Generator, tries: int = 5) -> DepthPair:
        """A random pair; pairs with fewer than ``min_matches`` matches are redrawn a few times."""
        for _ in range(tries):
            pair = self.make(int(rng.integers(len(self.pairs))), rng)
            if len(pair.pts_a) >= self.min_matches:
                break
        return pair

    def batch(self, seed: int, step: int, batch: int) -> list[DepthPair]:
        """The depth pairs of one training step: deterministic in (seed, step)."""
        rng = np.random.default_rng([seed, step, 2])
        return [self.sample(rng) for _ in range(batch)]
