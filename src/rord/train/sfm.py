"""Training pairs from structure-from-motion: real multi-view correspondences of a COLMAP model.

A COLMAP sparse model (``cameras``, ``images``, ``points3D`` as .bin or .txt, read with pycolmap)
holds, for each 3D point, its track: the 2D observations of that point in every image that sees
it. Two images that share enough 3D points make a pair whose ground truth is those shared
observations — real correspondences under parallax, occlusion and lighting change, which
homographies of one photo never show.

A training pair is a crop of each image around shared content: crop a at a random shared point
(image a randomly downscaled, as for homography pairs), crop b warped so that the local
similarity between the two views (fitted to the shared points nearby) is undone and a random
rotation and scale of the pair's mode (``rord.train.pairs.MODES``) is applied instead. The
parallax stays: only the in-plane similarity is controlled, so the vanilla head sees upright
pairs and the rord head rotated ones, whatever the cameras did. Both crops may also be turned
together by a multiple of 90° (for the 90°-equivariant network). The ground truth are the shared
observations inside both crops (sparse points, see ``rord.train.loss.PointMatches``).

Pixel convention: rord's (integer coordinates are pixel centres); COLMAP's keypoints have the
centre of the top-left pixel at (0.5, 0.5), so 0.5 is subtracted when reading.

Pairs are a pure function of the random generator, so the trainer's (seed, step) resume holds.
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from rord.errors import RordError
from rord.geometry.homography import ransac_similarity
from rord.io.images import read_image
from rord.train.loss import PointMatches
from rord.train.megadepth import _crop, _crop_origin
from rord.train.pairs import MODES, photometric

MODEL_FILES = ("cameras", "images", "points3D")
IMAGE_FOLDERS = ("images", "../images", "../../images")  # COLMAP's project layout


@dataclass
class SfmView:
    """One registered image of a model: its observations of 3D points."""

    name: str
    size: tuple[int, int]  # (width, height) of its camera
    point_ids: np.ndarray  # K int64, sorted, unique
    xy: np.ndarray  # K×2 float64, rord's pixel convention, in the camera's pixels
    xyz: np.ndarray | None = None  # K×3 world coordinates of those points
    camera: Any = None  # pycolmap.Camera (intrinsics and distortion)
    cam_from_world: tuple[np.ndarray, np.ndarray] | None = None  # (R 3×3, t 3)

    def project(self, xyz: np.ndarray) -> np.ndarray:
        """World points N×3 → this image's pixels N×2 (rord's convention); NaN behind it."""
        R, t = self.cam_from_world
        uv = self.camera.img_from_cam(np.ascontiguousarray(xyz @ R.T + t, np.float64))
        return np.asarray(uv, np.float64).reshape(-1, 2) - 0.5


@dataclass
class SfmModel:
    path: Path
    images: Path  # the folder the image names are relative to
    views: dict[int, SfmView] = field(default_factory=dict)

    def shared(self, i: int, j: int) -> tuple[np.ndarray, np.ndarray]:
        """The observations of the 3D points seen by both images i and j: (xy_i, xy_j)."""
        a, b = self.views[i], self.views[j]
        _, ia, ib = np.intersect1d(
            a.point_ids, b.point_ids, assume_unique=True, return_indices=True
        )
        return a.xy[ia], b.xy[ib]

    def projected(self, i: int, j: int) -> tuple[np.ndarray, np.ndarray]:
        """Every kept observation of image i and where its 3D point falls in image j (NaN
        behind j's camera), whether or not j saw it: (xy_i, xy_in_j)."""
        a = self.views[i]
        return a.xy, self.views[j].project(a.xyz)


def _pycolmap() -> Any:
    try:
        import pycolmap
    except ImportError:
        raise RordError(
            "reading COLMAP models needs pycolmap: pip install 'pycolmap>=3.12'"
        ) from None
    return pycolmap


def is_model_dir(path: Path) -> bool:
    return all((path / f"{n}.bin").is_file() or (path / f"{n}.txt").is_file() for n in MODEL_FILES)


def find_models(root: str | Path) -> list[Path]:
    """The sparse model folders at or under ``root`` (each holds cameras, images, points3D)."""
    root = Path(root)
    if not root.is_dir():
        raise RordError(f"--sfm {root}: no such folder")
    if is_model_dir(root):
        return [root]
    found = sorted(
        {p.parent for ext in ("bin", "txt") for p in root.rglob(f"cameras.{ext}")},
        key=lambda p: str(p),
    )
    models = [p for p in found if is_model_dir(p)]
    if not models:
        raise RordError(
            f"--sfm {root}: no COLMAP sparse model (cameras, images, points3D .bin/.txt) in it"
        )
    return models


def image_folder(model: Path, images: str | Path | None = None) -> Path:
    """Where a model's image names point: ``images`` if given, else COLMAP's layout
    (``<model>/images``, ``<model>/../images`` or ``<model>/../../images``)."""
    if images is not None:
        p = Path(images)
        if not p.is_dir():
            raise RordError(f"--sfm-images {p}: no such folder")
        return p
    for rel in IMAGE_FOLDERS:
        p = model / rel
        if p.is_dir():
            return p.resolve()
    raise RordError(
        f"{model}: no images folder beside the model (looked for {', '.join(IMAGE_FOLDERS)}); "
        "give it with --sfm-images"
    )


def read_sfm_model(
    path: str | Path,
    images: str | Path | None = None,
    max_error: float | None = 2.0,
    min_track: int = 2,
) -> SfmModel:
    """A COLMAP sparse model's registered images and their observations of 3D points.

    3D points whose mean reprojection error exceeds ``max_error`` px, or seen by fewer than
    ``min_track`` images, are dropped.
    """
    pycolmap = _pycolmap()
    path = Path(path)
    if not is_model_dir(path):
        raise RordError(f"{path}: not a COLMAP sparse model (cameras, images, points3D .bin/.txt)")
    try:
        rec = pycolmap.Reconstruction(str(path))
    except Exception as e:  # noqa: BLE001 - pycolmap raises several kinds on bad files
        first = (str(e).strip().splitlines() or [type(e).__name__])[-1]
        raise RordError(f"cannot read the COLMAP model {path}: {first}") from None
    keep = {
        pid
        for pid, p in rec.points3D.items()
        if p.track.length() >= min_track and (max_error is None or p.error <= max_error)
    }
    model = SfmModel(path, image_folder(path, images))
    for iid, im in rec.images.items():
        if not im.has_pose:
            continue
        cam = rec.cameras[im.camera_id]
        ids, xy = [], []
        for p in im.points2D:
            if p.has_point3D() and p.point3D_id in keep:
                ids.append(p.point3D_id)
                xy.append(p.xy)
        if not ids:
            continue
        ids_a = np.asarray(ids, np.int64)
        xy_a = np.asarray(xy, np.float64).reshape(-1, 2) - 0.5
        # a track observes a point once per image; should one repeat, keep its first sighting
        u, first = np.unique(ids_a, return_index=True)
        pose = im.cam_from_world()
        model.views[int(iid)] = SfmView(
            im.name, (cam.width, cam.height), u, xy_a[first],
            np.array([rec.points3D[int(k)].xyz for k in u], np.float64).reshape(-1, 3),
            cam, (np.asarray(pose.rotation.matrix()), np.asarray(pose.translation)),
        )  # fmt: skip
    return model


def covisible_pairs(model: SfmModel, min_shared: int) -> list[tuple[int, int, int]]:
    """(i, j, n_shared) for every image pair (i < j) sharing at least ``min_shared`` 3D points."""
    ids = sorted(model.views)
    out = []
    for a, i in enumerate(ids):
        for j in ids[a + 1 :]:
            n = len(np.intersect1d(model.views[i].point_ids, model.views[j].point_ids, True))
            if n >= min_shared:
                out.append((i, j, n))
    return out


@dataclass
class PointPair:
    """Two crops and the sparse correspondences between them (crop pixels)."""

    a: np.ndarray  # S×S uint8
    b: np.ndarray  # S×S uint8
    pts_a: np.ndarray  # N×2 float32
    pts_b: np.ndarray  # N×2 float32
    info: str = ""
    views: tuple[int, int, int] = (-1, -1, -1)  # (model, image of a, image of b)
    # full-image pixel → crop pixel (3×3), for checks, pictures and projected points
    to_a: np.ndarray = field(default_factory=lambda: np.eye(3))
    to_b: np.ndarray = field(default_factory=lambda: np.eye(3))

    @property
    def target(self) -> PointMatches:
        return PointMatches(self.pts_a, self.pts_b)


def _scale_map(sx: float, sy: float) -> np.ndarray:
    """Pixel-centre mapping of a resize by (sx, sy): x' = (x + 0.5)·sx − 0.5."""
    return np.array([[sx, 0, 0.5 * sx - 0.5], [0, sy, 0.5 * sy - 0.5], [0, 0, 1.0]])


def _resize(img: np.ndarray, s: float) -> tuple[np.ndarray, np.ndarray]:
    """``img`` resized by about ``s`` (area filter) and the exact pixel map of that resize."""
    h, w = img.shape[:2]
    nw, nh = max(1, round(w * s)), max(1, round(h * s))
    if (nw, nh) == (w, h):
        return img, np.eye(3)
    out = cv2.resize(img, (nw, nh), interpolation=cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR)
    return out, _scale_map(nw / w, nh / h)


def _apply(M: np.ndarray, xy: np.ndarray) -> np.ndarray:
    return xy @ M[:2, :2].T + M[:2, 2]


def _rot90_map(s: int, k: int) -> np.ndarray:
    """Pixel map of ``np.rot90(img, k)`` for an s×s image: new (x, y) = (y, s−1−x) per turn."""
    R = np.eye(3)
    for _ in range(k % 4):
        R = np.array([[0, 1, 0], [-1, 0, s - 1], [0, 0, 1.0]]) @ R
    return R


def _similarity(src: np.ndarray, dst: np.ndarray) -> np.ndarray | None:
    """3×3 similarity src → dst fitted robustly (RANSAC, 4 px), or None."""
    fit = ransac_similarity(src.astype(np.float32), dst.astype(np.float32), 4.0, 500, 0.99, 3)
    if fit is None:
        return None
    M = fit[0]
    scale = float(np.sqrt(abs(np.linalg.det(M[:, :2]))))
    if not np.all(np.isfinite(M)) or not 0.05 < scale < 20:
        return None
    return np.vstack([M, [0, 0, 1.0]])


class SfmPairs:
    """All co-visible image pairs of the COLMAP models at or under a root, and crops from them."""

    def __init__(
        self,
        root: str | Path,
        images: str | Path | None = None,
        crop: int = 256,
        min_shared: int = 100,
        min_matches: int = 32,
        max_error: float = 2.0,
        holdout_every: int = 0,
        cache_images: int = 64,
    ) -> None:
        self.root = Path(root)
        self.crop, self.min_matches = crop, min_matches
        self.models = [read_sfm_model(p, images, max_error) for p in find_models(self.root)]
        pairs = [
            (m, i, j)
            for m, model in enumerate(self.models)
            for i, j, _ in covisible_pairs(model, min_shared)
        ]
        if not pairs:
            raise RordError(
                f"--sfm {self.root}: no image pair shares {min_shared} or more 3D points"
            )
        n = holdout_every
        self.pairs = [p for k, p in enumerate(pairs) if not n or k % n] or pairs
        self.val_pairs = pairs[::n] if n else []
        self._cache: OrderedDict[tuple[int, int], np.ndarray] = OrderedDict()
        self._cache_size = cache_images
        self._shared: dict[tuple[int, int, int], tuple[np.ndarray, np.ndarray]] = {}

    def __len__(self) -> int:
        return len(self.pairs)

    def gray(self, m: int, i: int) -> np.ndarray:
        """Image i of model m, gray, at its camera's size (read once, kept in a small cache)."""
        key = (m, i)
        if key in self._cache:
            self._cache.move_to_end(key)
            return self._cache[key]
        model, view = self.models[m], self.models[m].views[i]
        path = model.images / view.name
        if not path.is_file():
            raise RordError(f"{model.path}: image {view.name} not found in {model.images}")
        g = cv2.cvtColor(read_image(path), cv2.COLOR_RGB2GRAY)
        w, h = view.size
        if g.shape != (h, w):
            # resized copies of the images are fine if the aspect ratio holds
            if abs(g.shape[1] / w - g.shape[0] / h) > 0.01 * g.shape[1] / w:
                raise RordError(
                    f"{path}: {g.shape[1]}×{g.shape[0]} does not fit its camera's {w}×{h}"
                )
            g = cv2.resize(g, (w, h), interpolation=cv2.INTER_LINEAR)
        self._cache[key] = g
        if len(self._cache) > self._cache_size:
            self._cache.popitem(last=False)
        return g

    def shared(self, m: int, i: int, j: int) -> tuple[np.ndarray, np.ndarray]:
        key = (m, i, j)
        if key not in self._shared:
            self._shared[key] = self.models[m].shared(i, j)
        return self._shared[key]

    def make(
        self,
        pair: tuple[int, int, int],
        rng: np.random.Generator,
        mode: str = "standard",
        joint_rot90: bool = False,
        jitter: bool = True,
    ) -> PointPair | None:
        """Crops of one co-visible pair around a random shared point (None if it cannot be)."""
        m, i, j = pair
        xy_i, xy_j = self.shared(m, i, j)
        if rng.random() < 0.5:  # both directions
            i, j, xy_i, xy_j = j, i, xy_j, xy_i
        img_a, img_b = self.gray(m, i), self.gray(m, j)
        s = self.crop
        # a: random downscale as for homography pairs (short side 1.25 crop … 640 px)
        short = min(img_a.shape)
        lo = min(1.0, s * 1.25 / short)
        sa = rng.uniform(lo, max(lo, min(1.0, 640 / short)))
        small_a, Sa = _resize(img_a, sa)
        pa_all = _apply(Sa, xy_i)
        k = int(rng.integers(len(xy_i)))
        centre = pa_all[k]
        # the local similarity b → a (scaled), from the shared points near the centre
        d = np.linalg.norm(pa_all - centre, axis=1)
        near = np.argsort(d)[: max(12, int((d < 0.75 * s).sum()))]
        M = _similarity(xy_j[near], pa_all[near])
        if M is None:
            return None
        # the pair's own similarity about the centre: rotation and scale of the mode
        p = MODES[mode]
        theta = (
            rng.uniform(0, 2 * np.pi)
            if p["full_rotation"]
            else np.deg2rad(rng.uniform(-p["max_angle"], p["max_angle"]))
        )
        sc = np.exp(rng.uniform(np.log(p["scale"][0]), np.log(p["scale"][1])))
        c, sn = np.cos(theta) * sc, np.sin(theta) * sc
        G = np.array(
            [
                [c, -sn, centre[0] - c * centre[0] + sn * centre[1]],
                [sn, c, centre[1] - sn * centre[0] - c * centre[1]],
                [0, 0, 1.0],
            ]
        )
        ha, wa = small_a.shape
        ox = _crop_origin(centre[0], wa, s)
        oy = _crop_origin(centre[1], ha, s)
        T = np.array([[1, 0, -ox], [0, 1, -oy], [0, 0, 1.0]])
        to_a = T @ Sa
        to_b = T @ G @ M
        # b: shrink with an area filter first when the warp shrinks it a lot (no aliasing)
        zoom = float(np.sqrt(abs(np.linalg.det(to_b[:2, :2]))))
        src_b, pre = img_b, np.eye(3)
        if zoom < 0.8:
            src_b, pre = _resize(img_b, zoom)
        warp_b = to_b @ np.linalg.inv(pre)
        crop_a = _crop(small_a, ox, oy, s)
        crop_b = cv2.warpAffine(
            src_b, warp_b[:2], (s, s), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT
        )
        qa, qb = _apply(to_a, xy_i), _apply(to_b, xy_j)
        if joint_rot90:  # both crops turned together by k·90° (np.rot90's sense)
            turns = int(rng.integers(4))
            R = _rot90_map(s, turns)
            crop_a = np.ascontiguousarray(np.rot90(crop_a, turns))
            crop_b = np.ascontiguousarray(np.rot90(crop_b, turns))
            to_a, to_b = R @ to_a, R @ to_b
            qa, qb = _apply(R, qa), _apply(R, qb)
        inside = np.all((qa >= 0) & (qa <= s - 1) & (qb >= 0) & (qb <= s - 1), axis=1)
        if jitter:
            crop_a, crop_b = photometric(crop_a, rng), photometric(crop_b, rng)
        return PointPair(
            crop_a,
            crop_b,
            qa[inside].astype(np.float32),
            qb[inside].astype(np.float32),
            f"{self.models[m].path}:{self.models[m].views[i].name}-{self.models[m].views[j].name}",
            (m, i, j),
            to_a,
            to_b,
        )

    def sample(
        self, rng: np.random.Generator, mode: str, joint_rot90: bool, tries: int = 8
    ) -> PointPair:
        """A random training pair with at least ``min_matches`` correspondences (a few redraws)."""
        best = None
        for _ in range(tries):
            pair = self.make(self.pairs[int(rng.integers(len(self.pairs)))], rng, mode, joint_rot90)
            if pair is None:
                continue
            if best is None or len(pair.pts_a) > len(best.pts_a):
                best = pair
            if len(pair.pts_a) >= self.min_matches:
                break
        if best is None:
            raise RordError(f"--sfm {self.root}: could not draw a pair in {tries} tries")
        return best

    def batch(
        self, seed: int, step: int, n: int, mode: str, joint_rot90: bool, stream: int = 0
    ) -> list[PointPair]:
        """The SfM pairs of one training step: deterministic in (seed, step, stream)."""
        rng = np.random.default_rng([seed, step, 3, stream])
        return [self.sample(rng, mode, joint_rot90) for _ in range(n)]
