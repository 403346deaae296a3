"""COLMAP's own SIFT pipeline into a database (the floor of ``rord reconstruct``), and a rord
feature + match store added to such a database (learned keypoints appended, per pair the union of
both matchers' matches, verified again by COLMAP)."""

from __future__ import annotations

import functools
import os
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cv2
import h5py
import numpy as np

from rord.errors import RordError
from rord.io.h5store import FeatureStore, list_items
from rord.io.images import image_header
from rord.pipelines.colmap import (
    _pycolmap,
    canvas_cameras,
    database_in_place,
    quiet,
    verification_options,
)


def camera_groups(root: Path, names: list[str], single: Any) -> list[list[str]]:
    """The images that share one camera in ``sift_database``. 'colmap' (the default): COLMAP's
    own AUTO mode (one group, COLMAP decides: one camera per image size and EXIF camera, and
    each image without EXIF its own); 'size': one camera per image size and EXIF camera (make,
    model, focal length) also without EXIF; True: one for all; False: one each. Measured without
    EXIF (docs/results.md): 'size' lifts pose AUC@10 on photos of one camera (a drone grid
    0.549 → 0.970, castle-P19 0.879 → 0.921), but on video frames (KITTI 00, TUM fr2 desk) a
    shared camera hides the drifting focal lengths by which a bad mapper start is found."""
    if single is True or single == "colmap":
        return [list(names)]
    if single is False:
        return [[n] for n in names]
    if single != "size":
        raise RordError(f"unknown camera sharing {single!r} (colmap, size, True, False)")
    groups: dict[tuple, list[str]] = {}
    for n in names:
        try:
            h = image_header(root / n)
            key = (h.width, h.height, h.camera) if h is not None else ("?", n)
        except RordError:
            key = ("?", n)  # COLMAP will say it cannot read it
        groups.setdefault(key, []).append(n)
    return list(groups.values())


def _write_pair_list(path: Path, pairs: list[tuple[str, str]]) -> None:
    bad = next((n for p in pairs for n in p if any(c.isspace() for c in n)), None)
    if bad is not None:
        raise RordError(f"COLMAP pair lists cannot hold image names with spaces: {bad!r}")
    path.write_text("".join(f"{a} {b}\n" for a, b in pairs))


def sift_extract(
    root: str | Path,
    names: list[str],
    database: str | Path,
    camera: tuple[str, list[float]] | None = None,
    single_camera: Any = "colmap",
    max_edge: int | None = None,
    max_keypoints: int | None = None,
    device: str = "cpu",
) -> dict:
    """COLMAP's own SIFT extraction (RootSIFT, rotation invariant) into a new ``database``
    (replaced atomically), cameras shared as ``camera_groups`` says or the given ``camera`` for
    all, a turned canvas's camera with its photo's prior (``canvas_cameras``). Returns the
    images, the names COLMAP could not read and how many canvas cameras were set."""
    pycolmap = _pycolmap()
    database = Path(database)
    reader = pycolmap.ImageReaderOptions()
    if camera is not None:
        reader.camera_model = camera[0]
        reader.camera_params = ",".join(repr(float(v)) for v in camera[1])
        if single_camera is False:
            raise RordError("given intrinsics are shared: they need one camera for all images")
        single_camera = True
    # (images, mode) per call: SINGLE gives each call its camera, AUTO each image without EXIF
    # its own, so the images alone in their group share one AUTO call (one each: ~1 s an image)
    calls = [(list(names), pycolmap.CameraMode.AUTO)]
    if single_camera != "colmap":
        groups = camera_groups(Path(root), list(names), single_camera)
        alone = single_camera is not True
        calls = [(g, pycolmap.CameraMode.SINGLE) for g in groups if len(g) > 1 or not alone]
        if singles := [g[0] for g in groups if len(g) == 1 and alone]:
            calls.append((singles, pycolmap.CameraMode.AUTO))
    ex = pycolmap.FeatureExtractionOptions()
    if max_edge:
        ex.max_image_size = int(max_edge)
    if max_keypoints:
        ex.sift.max_num_features = int(max_keypoints)
    dev = pycolmap.Device.cuda if device == "cuda" else pycolmap.Device.cpu
    with database_in_place(database, "COLMAP's SIFT extraction failed") as (tmp, _):
        for group, mode in calls:
            with quiet(pycolmap, 2):  # COLMAP warns about its threads' memory on every call
                pycolmap.extract_features(
                    tmp, root, image_names=group, camera_mode=mode, reader_options=reader,
                    extraction_options=ex, device=dev,
                )  # fmt: skip
        have = set(database_images(tmp))
        canvases = canvas_cameras(tmp, Path(root)) if camera is None else 0
    return {
        "images": len(have),
        "unread": [n for n in names if n not in have],
        "canvas_cameras": canvases,
    }


def database_images(database: str | Path) -> dict[str, int]:
    """name → the number of SIFT descriptors of each image of a COLMAP database."""
    pycolmap = _pycolmap()
    db = pycolmap.Database.open(str(database))
    try:
        return {im.name: db.num_descriptors_for_image(im.image_id) for im in db.read_all_images()}
    finally:
        db.close()


def database_descriptors(database: str | Path) -> Iterator[tuple[str, np.ndarray]]:
    """(name, its SIFT descriptors (N, 128) float32 rows of unit norm) of each image of a COLMAP
    database, one image at a time (a collection's descriptors do not fit in memory at once)."""
    pycolmap = _pycolmap()
    db = pycolmap.Database.open(str(database))
    try:
        for im in db.read_all_images():
            d = db.read_descriptors(im.image_id)
            d = np.asarray(getattr(d, "data", d), np.float32).reshape(-1, 128)
            yield im.name, d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
    finally:
        db.close()


def sift_database(
    root: str | Path,
    names: list[str],
    pairs: list[tuple[str, str]],
    database: str | Path,
    camera: tuple[str, list[float]] | None = None,
    single_camera: Any = "colmap",
    max_edge: int | None = None,
    max_keypoints: int | None = None,
    device: str = "cpu",
    extracted: str | Path | None = None,
) -> dict:
    """COLMAP's own SIFT pipeline up to a verified ``database`` (replaced atomically):
    extraction (``sift_extract``), matching of ``pairs`` (ratio test and cross check) and
    two-view verification. This is the floor of ``rord reconstruct``: the result of COLMAP
    itself on the same images. ``extracted``: a database of ``sift_extract`` with the same
    settings, taken over (moved, not copied) instead of extracting again. Returns counts and
    the names COLMAP could not read."""
    pycolmap = _pycolmap()
    database = Path(database)
    dev = pycolmap.Device.cuda if device == "cuda" else pycolmap.Device.cpu
    with database_in_place(database, "COLMAP's SIFT pipeline failed") as (tmp, pairs_txt):
        canvases = None  # how many canvas cameras sift_extract set (not known for `extracted`)
        if extracted is not None and Path(extracted).is_file():
            os.replace(extracted, tmp)
        else:
            canvases = sift_extract(
                root, names, tmp, camera, single_camera, max_edge, max_keypoints, device
            )["canvas_cameras"]
        have = set(database_images(tmp))
        unread = [n for n in names if n not in have]
        todo = [(a, b) for a, b in pairs if a in have and b in have]
        if todo:
            _write_pair_list(pairs_txt, todo)
            with quiet(pycolmap, 2):
                pycolmap.match_image_pairs(
                    tmp, pairing_options=pycolmap.ImportedPairingOptions(
                        match_list_path=str(pairs_txt)
                    ), verification_options=verification_options(), device=dev,
                )  # fmt: skip
        db = pycolmap.Database.open(str(tmp))
        try:
            verified = int(db.num_verified_image_pairs())
        finally:
            db.close()
    return {
        "images": len(have),
        "pairs": len(todo),
        "verified_pairs": verified,
        "unread": unread,
        "canvas_cameras": canvases,
    }


def add_store_matches(
    database: str | Path,
    features: str | Path,
    matches: str | Path,
    out: str | Path,
    min_matches: int = 15,
) -> dict:
    """``database`` (a verified SIFT database) plus a rord feature and match store, into ``out``
    (replaced atomically): each image's store keypoints are appended to its SIFT keypoints, and
    each stored pair gets the union of its SIFT matches and the store's, verified again by
    COLMAP. Pairs the store does not hold keep their SIFT geometry untouched."""
    pycolmap = _pycolmap()
    out = Path(out)
    stats = {"pairs": 0, "learned_matches": 0}
    what = "cannot add the learned matches to COLMAP's database"
    with database_in_place(out, what) as (tmp, pairs_txt):
        shutil.copyfile(database, tmp)
        db = pycolmap.Database.open(str(tmp))
        try:
            ids = {im.name: im.image_id for im in db.read_all_images()}
            offset: dict[str, int] = {}
            with FeatureStore(features) as fs, h5py.File(matches, "r") as mf:
                for n in fs.names():
                    if n not in ids:
                        continue
                    sift = np.asarray(db.read_keypoints(ids[n]), np.float32).reshape(-1, 6)
                    xy = fs.file[n]["keypoints"][()].astype(np.float32) + 0.5  # COLMAP origin
                    extra = np.zeros((len(xy), 6), np.float32)
                    extra[:, :2], extra[:, 2], extra[:, 5] = xy, 1.0, 1.0  # unit affine shape
                    db.update_keypoints(ids[n], np.ascontiguousarray(np.vstack([sift, extra])))
                    offset[n] = len(sift)
                by_key = {n.replace("/", "-"): n for n in offset}
                lines = []
                for key in sorted(list_items(mf, "matches")):
                    k0, k1 = key.split("/")
                    if k0 not in by_key or k1 not in by_key or k0 == k1:
                        continue
                    n0, n1 = by_key[k0], by_key[k1]
                    m0 = mf[key]["matches0"][()]
                    idx = np.flatnonzero(m0 >= 0)
                    learned = np.stack([idx + offset[n0], m0[idx] + offset[n1]], 1)
                    i0, i1 = ids[n0], ids[n1]
                    old = np.zeros((0, 2), np.int64)
                    if db.exists_matches(i0, i1):
                        old = np.asarray(db.read_matches(i0, i1), np.int64).reshape(-1, 2)
                        db.delete_matches(i0, i1)
                    if db.exists_two_view_geometry(i0, i1):
                        db.delete_two_view_geometry(i0, i1)
                    both = np.unique(np.vstack([old, learned]), axis=0).astype(np.uint32)
                    if len(both) < min_matches:
                        if len(old):
                            db.write_matches(i0, i1, old.astype(np.uint32))
                            lines.append((n0, n1))
                        continue
                    db.write_matches(i0, i1, np.ascontiguousarray(both))
                    stats["learned_matches"] += len(learned)
                    lines.append((n0, n1))
        finally:
            db.close()
        stats["pairs"] = len(lines)
        if lines:
            _write_pair_list(pairs_txt, lines)
            with quiet(pycolmap):
                pycolmap.verify_matches(str(tmp), str(pairs_txt), verification_options())
    return stats


def pair_match_counts(database: str | Path) -> dict[frozenset, int]:
    """{image name a, b} → SIFT's match count for the pair (before verification): how much two
    images seem to share, the ranking of partners for the learned matcher."""
    return _pair_counts(database, "read_num_matches")


def verified_counts(database: str | Path) -> dict[frozenset, int]:
    """{image name a, b} → the inlier matches of each pair's verified two-view geometry (0 for
    a pair verification rejected)."""
    return _pair_counts(database, "read_two_view_geometry_num_inliers")


def _pair_counts(database: str | Path, reader: str) -> dict[frozenset, int]:
    """{image name a, b} → the per-pair count of the ``pycolmap.Database`` method ``reader``."""
    pycolmap = _pycolmap()
    db = pycolmap.Database.open(str(database))
    try:
        names = {im.image_id: im.name for im in db.read_all_images()}
        pair_ids, counts = getattr(db, reader)()
    finally:
        db.close()
    out = {}
    for pid, n in zip(pair_ids, counts):
        i, j = pycolmap.pair_id_to_image_pair(int(pid))
        if i in names and j in names:
            out[frozenset((names[i], names[j]))] = int(n)
    return out


COLMAP_MAX_EDGE = 3200  # FeatureExtractionOptions.max_image_size: COLMAP's own default


@functools.lru_cache(maxsize=4)
def _extractor(max_keypoints: int | None) -> Any:
    pycolmap = _pycolmap()
    opts = pycolmap.FeatureExtractionOptions()
    if max_keypoints:
        opts.sift.max_num_features = int(max_keypoints)
    with quiet(pycolmap, 2):
        return pycolmap.FeatureExtractor.create(opts, pycolmap.Device.cpu)


def sift_features(
    gray: np.ndarray, max_edge: int | None = None, max_keypoints: int | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """COLMAP's SIFT of one grey image (uint8, H×W), as its extraction would give it: the image
    shrunk to ``max_edge`` (COLMAP's 3200 by default) and the keypoints scaled back.
    Returns (xy (N, 2) float64 in COLMAP's pixel convention (0.5 = the first pixel's centre),
    descriptors (N, 128) float32 with unit L2 norm)."""
    pycolmap = _pycolmap()
    h, w = gray.shape[:2]
    edge = int(max_edge or COLMAP_MAX_EDGE)
    s = min(1.0, edge / max(h, w))
    img = gray if s == 1.0 else cv2.resize(gray, (round(w * s), round(h * s)), cv2.INTER_AREA)
    with quiet(pycolmap, 2):
        kps, desc = _extractor(max_keypoints).extract_from_uint8_array(np.ascontiguousarray(img))
    xy = np.array([(k.x, k.y) for k in kps], np.float64).reshape(-1, 2)
    if s != 1.0:
        xy *= (w / img.shape[1], h / img.shape[0])
    d = np.asarray(desc.data, np.float32).reshape(-1, 128)
    d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
    return xy, d
