"""The model a query is localized against: its registered images, their SIFT and VLAD vectors
(cached in the work folder, one file per image, so a killed run keeps what it had), and the
lift of a matched database pixel to a 3D point through the model's tracks."""

from __future__ import annotations

import io
import json
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from scipy.spatial import cKDTree

from rord.conf import atomic_write_bytes
from rord.errors import RordError
from rord.io.images import read_image
from rord.pipelines.colmap import _pycolmap, quiet
from rord.pipelines.colmap.sift import sift_features
from rord.pipelines.retrieval import nearest, train_codebook, vlad
from rord.progress import track

MODEL_FILES = ("cameras", "images", "points3D")


def _is_model(p: Path) -> bool:
    return all((p / f"{f}.bin").is_file() or (p / f"{f}.txt").is_file() for f in MODEL_FILES)


def find_model(path: str | Path, images: str | Path | None) -> tuple[Path, Path]:
    """(the model folder, its images folder) from a ``rord reconstruct`` output (its largest
    model, ``sparse/0``, and the images it was made from) or a COLMAP model folder (or a folder of
    models: the one with most images), whose images folder is then ``images``."""
    p = Path(path)
    if not p.is_dir():
        raise RordError(f"model not found: {p}")
    root = Path(images) if images is not None else None
    state = p / "reconstruct.json"
    if state.is_file() and (p / "sparse").is_dir():
        if root is None:
            try:
                root = Path(json.loads(state.read_text())["settings"]["images"]["root"])
            except (OSError, ValueError, KeyError, TypeError):
                raise RordError(f"{state} cannot be read: give --images") from None
        p = p / "sparse" / "0" if _is_model(p / "sparse" / "0") else p / "sparse"
    elif not _is_model(p):
        subs = sorted(q for q in p.iterdir() if q.is_dir() and _is_model(q))
        if not subs:
            raise RordError(
                f"{p} is not a COLMAP model (no cameras, images and points3D .bin or .txt) "
                "nor a `rord reconstruct` output"
            )
        p = max(subs, key=lambda q: (_file_size(q, "images"), -subs.index(q)))
    if root is None:
        raise RordError(f"{p} is a COLMAP model: give its images folder with --images")
    if not root.is_dir():
        raise RordError(f"the model's images folder is not there: {root}")
    return p, root


def _file_size(p: Path, name: str) -> int:
    f = p / f"{name}.bin"
    return f.stat().st_size if f.is_file() else (p / f"{name}.txt").stat().st_size


class LocalizationMap:
    """A COLMAP model with what localization needs of each registered image (see module
    docstring). ``conf``: the ``localize`` conf (``max_edge``, ``max_keypoints``, ``codebook``,
    ``lift_px``)."""

    def __init__(
        self, model: Path, root: Path, work: Path, conf: dict, progress: bool = True
    ) -> None:
        pycolmap = _pycolmap()
        try:
            with quiet(pycolmap, 2):
                self.rec = pycolmap.Reconstruction(str(model))
        except (RuntimeError, ValueError) as e:
            raise RordError(
                f"cannot read the COLMAP model {model}: {str(e).splitlines()[0]}"
            ) from None
        self.root, self.conf = root, conf
        imgs = sorted(
            # an image that observes no point (a copy posed as its original) gives no 2D–3D match
            (im for im in self.rec.images.values() if im.has_pose and im.num_points3D > 0),
            key=lambda im: im.name,
        )
        if len(imgs) < 2:
            raise RordError(f"{model} has {len(imgs)} registered image(s): nothing to localize on")
        missing = [im.name for im in imgs if not (root / im.name).is_file()]
        if missing:
            raise RordError(
                f"{len(missing)} of the model's {len(imgs)} images are not under {root} "
                f"(first: {missing[0]}); give the images folder with --images"
            )
        self.images = {im.name: im for im in imgs}
        self.names = [im.name for im in imgs]
        self._sift: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        self._tracks: dict[str, tuple[Any, np.ndarray, np.ndarray]] = {}
        self._points: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        cache = work / "map"
        cache.mkdir(parents=True, exist_ok=True)
        for n in track(self.names, "localize: the map's SIFT", "img", progress):
            self._sift[n] = _cached_sift(cache / f"{self.images[n].image_id}.npz", root / n, conf)
        book = cache / "codebook.npy"
        if book.is_file():
            self.centres = np.load(book, allow_pickle=False)
        else:
            self.centres = train_codebook([d for _, d in self._sift.values()], conf["codebook"])
            buf = io.BytesIO()
            np.save(buf, self.centres)
            atomic_write_bytes(book, buf.getvalue())
        self.vectors = np.stack([vlad(self._sift[n][1], self.centres) for n in self.names])

    def points(self, name: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(descriptors (M, 128) float32, 3D points (M, 3), pixels (M, 2)) of a database image's SIFT keypoints
        that ``lift`` gives a 3D point: only these can serve a query, so only these are matched
        (a third to a half of them; matching is the query's largest cost)."""
        if name not in self._points:
            xy, desc = self._sift[name]
            ok, xyz = self.lift(name, xy)
            self._points[name] = (np.ascontiguousarray(desc[ok], np.float32), xyz[ok], xy[ok])
        return self._points[name]

    def candidates(self, descriptors: np.ndarray, k: int) -> list[str]:
        """The ``k`` database images nearest to a query's SIFT descriptors by VLAD."""
        idx, _ = nearest(vlad(descriptors, self.centres), self.vectors, k)
        return [self.names[i] for i in idx]

    def read(self, name: str) -> np.ndarray:
        return read_image(self.root / name)

    def _track(self, name: str) -> tuple[Any, np.ndarray, np.ndarray]:
        if name not in self._tracks:
            im = self.images[name]
            obs = [p for p in im.points2D if p.has_point3D()]
            xy = np.array([p.xy for p in obs], np.float64).reshape(-1, 2)
            xyz = np.array([self.rec.points3D[p.point3D_id].xyz for p in obs]).reshape(-1, 3)
            self._tracks[name] = (cKDTree(xy) if len(xy) else None, xy, xyz)
        return self._tracks[name]

    def lift(self, name: str, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Database pixels (K, 2, COLMAP's convention) of image ``name`` → (ok (K,) bool, 3D
        points (K, 3)). A pixel within 1 px of an observation of a track takes that track's
        point; one within ``lift_px`` takes the nearest observation's depth along its own ray
        (so it reprojects exactly where it was matched); farther ones have no 3D point."""
        tree, obs_xy, obs_xyz = self._track(name)
        out = np.zeros((len(xy), 3))
        if tree is None or not len(xy):
            return np.zeros(len(xy), bool), out
        dist, j = tree.query(np.asarray(xy, np.float64), k=1)
        ok = dist <= self.conf["lift_px"]
        same = dist <= 1.0
        out[same] = obs_xyz[j[same]]
        far = ok & ~same
        if far.any():
            im = self.images[name]
            pose = im.cam_from_world()
            R, t = pose.rotation.matrix(), np.asarray(pose.translation)
            depth = (obs_xyz[j[far]] @ R.T + t)[:, 2]
            rays = np.asarray(im.camera.cam_from_img(np.asarray(xy, np.float64)[far]))
            cam = np.hstack([rays, np.ones((len(rays), 1))]) * depth[:, None]
            out[far] = (cam - t) @ R
        ok &= np.all(np.isfinite(out), 1)
        return ok, out


def _cached_sift(path: Path, image: Path, conf: dict) -> tuple[np.ndarray, np.ndarray]:
    if path.is_file():
        with np.load(path, allow_pickle=False) as z:
            return z["xy"], z["desc"]
    gray = cv2.cvtColor(read_image(image), cv2.COLOR_RGB2GRAY)
    xy, desc = sift_features(gray, conf["max_edge"], conf["max_keypoints"])
    buf = io.BytesIO()
    np.savez(buf, xy=xy, desc=desc.astype(np.float16))
    atomic_write_bytes(path, buf.getvalue())
    return xy, desc.astype(np.float16)
