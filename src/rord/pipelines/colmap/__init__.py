"""Export a rord feature + match store to a COLMAP database (pycolmap), and reconstruct from it
(COLMAP's own SIFT pipeline into a database, and learned matches added to it: ``.sift``).

Keypoints move by +0.5 px on the way: rord and hloc's features.h5 put the centre of the top-left
pixel at (0, 0), COLMAP at (0.5, 0.5). The database follows COLMAP ≥ 3.12 (one rig per camera,
one frame per image). Geometric verification is COLMAP's own (``pycolmap.verify_matches``: E, F
or H with the right two-view configuration), which is what the incremental mapper needs, even
when the matches were already filtered by rord's ``--geometry``; its RANSAC is seeded
(``verification_options``). A photo turned onto a black canvas gets that photo's camera prior
(``canvas_cameras``).

Intrinsics given to ``export_colmap`` (``camera``) stay fixed in ``reconstruct`` unless asked
to be refined: bundle adjustment on a short or narrow sequence otherwise trades focal length
for structure (TUM fr2 desk, 20 frames: fx 521 → 554, fy 521 → 412) and can split the model.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import uuid
from pathlib import Path
from typing import Any

import cv2
import h5py
import numpy as np

from rord.conf import merge_conf
from rord.errors import RordError
from rord.geometry.homography import photo_in_canvas
from rord.io.camera import read_camera
from rord.io.h5store import FeatureStore, list_items

DEFAULT_FOCAL_FACTOR = 1.2  # COLMAP's prior for images without EXIF: f = 1.2 · max(w, h)
# mapper options that hold the cameras' intrinsics fixed (bundle adjustment and image registration)
FIXED_INTRINSICS: dict[str, Any] = {
    "ba_refine_focal_length": False,
    "ba_refine_principal_point": False,
    "ba_refine_extra_params": False,
    "mapper": {"abs_pose_refine_focal_length": False, "abs_pose_refine_extra_params": False},
}


# the same for COLMAP's global mapper (its bundle adjustment)
FIXED_INTRINSICS_GLOBAL: dict[str, Any] = {
    "mapper": {
        "bundle_adjustment": {
            "refine_focal_length": False,
            "refine_principal_point": False,
            "refine_extra_params": False,
        }
    }
}
MAPPERS = ("incremental", "global")
# the incremental mapper's global bundle adjustment after 40 % growth, not 10 %, for large
# collections (``rord reconstruct`` from LARGE_COLLECTION images): on 200 frames of 7-Scenes 28–67 %
# less mapping time over 5 seeds and settings at the same AUC@10 (−0.006 to +0.006); on the
# 11–14 images of duck-queen neutral (mean AUC@10 over 10 seeds 0.533 against 0.539) and the
# mapping takes seconds either way, so small collections keep COLMAP's options (docs/results.md)
INCREMENTAL_CONF: dict[str, Any] = {"ba_global_frames_ratio": 1.4, "ba_global_points_ratio": 1.4}
# the global mapper's, from LARGE_COLLECTION images: tracks chosen (longest first) until each
# image has 300, not all of them, for global positioning and bundle adjustment (retriangulation
# then completes them). On 7-Scenes 0.92× / 0.72× / 0.62× the mapping time at 400 / 500 / 910
# frames and AUC@10 +0.015 / +0.024 / +0.067 (docs/results.md, "The global mapper's options")
GLOBAL_CONF: dict[str, Any] = {"mapper": {"track_required_tracks_per_view": 300}}
LARGE_COLLECTION = 100
# ``rord reconstruct --mapper auto``: the global mapper from this many images. On 7-Scenes
# (640×480, as shot) the incremental mapper is the more accurate and no slower at 300 frames
# (AUC@10 0.494 against 0.442, 228 s against 244 s), but at 500 it had not finished after
# 25 min, where the global mapper took 315 s (docs/results.md)
GLOBAL_FROM = 500


def _pycolmap() -> Any:
    try:
        import pycolmap
    except ImportError:
        raise RordError("COLMAP export needs pycolmap: pip install 'pycolmap>=3.12'") from None
    if not hasattr(pycolmap, "Frame"):
        raise RordError("pycolmap >= 3.12 is needed (rigs and frames in the database)")
    return pycolmap


@contextlib.contextmanager
def quiet(pycolmap: Any, level: int = 1):
    """COLMAP logs every step at INFO; keep warnings and errors only (level 1 = WARNING)."""
    old = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = max(old, level)
    try:
        yield
    finally:
        pycolmap.logging.minloglevel = old


@contextlib.contextmanager
def database_in_place(path: Path, what: str, errors: tuple = (OSError, RuntimeError, ValueError)):
    """(a temporary database beside ``path``, its pair-list file): the database is moved onto
    ``path`` when the block ends and both are removed whatever happens, so ``path`` is never
    half written; ``errors`` become one line, '``what``: …'."""
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.tmp")
    pairs_txt = tmp.with_suffix(".pairs.txt")
    try:
        yield tmp, pairs_txt
        os.replace(tmp, path)
    except errors as e:
        raise RordError(f"{what}: {e}") from None
    finally:
        for p in (tmp, pairs_txt):
            with contextlib.suppress(OSError):
                p.unlink()


def parse_camera(spec: str) -> tuple[str, list[float]]:
    """A camera from 'MODEL p1 p2 …', or a file with that line or rord's 'fx fy cx cy [depth]'.

    Bare numbers: 3 → SIMPLE_PINHOLE (f cx cy), 4 or 5 → PINHOLE (fx fy cx cy; a fifth number is
    the depth scale of rord's camera files and is ignored). rord's camera files are read by
    ``rord.io.camera.read_camera``, as everywhere else.
    """
    text = Path(spec).read_text() if Path(spec).is_file() else spec
    lines = [ln for ln in text.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    tok = lines[0].split() if lines else []
    if not tok:
        raise RordError(f"empty camera: {spec!r}")
    try:
        if tok[0][0].isalpha():
            return tok[0].upper(), [float(v) for v in tok[1:]]
        vals = [float(v) for v in tok]
    except ValueError:
        raise RordError(f"cannot read camera {spec!r}: expected 'MODEL p1 p2 ...'") from None
    if len(vals) == 3:
        return "SIMPLE_PINHOLE", vals
    if len(vals) in (4, 5):
        if Path(spec).is_file():
            cam = read_camera(spec)
            return "PINHOLE", [cam.fx, cam.fy, cam.cx, cam.cy]
        return "PINHOLE", vals[:4]
    raise RordError(f"camera {spec!r}: give 'MODEL params…' or 3-5 numbers (fx fy cx cy)")


def _make_camera(pycolmap: Any, size: tuple[int, int], camera: tuple[str, list[float]] | None):
    w, h = size
    if camera is None:
        f = DEFAULT_FOCAL_FACTOR * max(w, h)
        return pycolmap.Camera(
            model="SIMPLE_RADIAL", width=w, height=h, params=[f, w / 2, h / 2, 0.0]
        )
    model, params = camera
    try:
        cam = pycolmap.Camera(model=model, width=w, height=h, params=params)
    except (ValueError, TypeError) as e:
        raise RordError(f"bad camera {model} {params}: {e}") from None
    if not cam.verify_params():
        raise RordError(f"camera model {model} does not take {len(params)} parameters")
    cam.has_prior_focal_length = True
    return cam


def verification_options() -> Any:
    """COLMAP's two-view verification options with its RANSAC seeded: unseeded, two runs on one
    duck-queen database verified 3,894 and 3,931 inlier matches, and the mapper then registered
    10 images on one and 6 on the other with every seed. Seeded, a rerun verifies alike."""
    options = _pycolmap().TwoViewGeometryOptions()
    options.ransac.random_seed = 0
    return options


def canvas_cameras(database: str | Path, root: Path) -> int:
    """Each camera whose images are all photos inside a black canvas (``photo_in_canvas``: a
    turned or letterboxed copy) of one photo size and place gets the focal length and principal
    point of that photo: COLMAP's prior (1.2 × the longer side, or EXIF's) scaled from the
    canvas's longer side to the photo's. Several images share one camera where their canvases
    have one size (turns by θ and 180° − θ do). Returns how many cameras changed."""
    pycolmap = _pycolmap()
    db = pycolmap.Database.open(str(database))
    try:
        users: dict[int, list[str]] = {}
        for im in db.read_all_images():
            users.setdefault(im.camera_id, []).append(im.name)
        changed = 0
        for camera_id, names in users.items():
            cam = db.read_camera(camera_id)
            photos = []
            for n in names:  # a photo as shot answers at its first (lit) corner
                if (photo := canvas_photo(root / n, cam.width, cam.height)) is None:
                    break
                cx, cy, w, h = photo  # (a turn by 180° − θ swaps the rectangle's sides)
                photos.append((cx, cy, max(w, h), min(w, h)))
            p, big = np.array(photos), max(cam.width, cam.height)
            if len(photos) < len(names) or np.ptp(p, axis=0).max() > 0.005 * big:
                continue  # not all canvases, or canvases of other photos: no one prior fits
            cx, cy, w, _ = p.mean(axis=0)
            params = np.array(cam.params, np.float64)
            params[list(cam.focal_length_idxs())] *= w / big
            params[list(cam.principal_point_idxs())] = (cx, cy)
            cam.params = params
            db.update_camera(cam)
            changed += 1
        return changed
    finally:
        db.close()


def canvas_photo(path: Path, width: int, height: int) -> tuple[float, ...] | None:
    """``photo_in_canvas`` of an image file in its full-size pixels (decoded at a quarter or half
    size when large; None when OpenCV cannot decode it or it is not ``width`` × ``height``)."""
    big = max(width, height)
    flag = (
        cv2.IMREAD_REDUCED_GRAYSCALE_4
        if big > 3000
        else cv2.IMREAD_REDUCED_GRAYSCALE_2
        if big > 1500
        else cv2.IMREAD_GRAYSCALE
    )
    try:
        g = cv2.imdecode(np.fromfile(path, np.uint8), flag)
    except (OSError, cv2.error):
        return None
    if g is None or abs(g.shape[1] * height - g.shape[0] * width) > 0.01 * width * height:
        return None  # unreadable, or not the camera's shape (an EXIF turn, say)
    photo = photo_in_canvas(g)
    if photo is None:
        return None
    s = width / g.shape[1]  # OpenCV's pixel centres are whole numbers, COLMAP's at + 0.5
    cx, cy, w, h = photo
    return (cx + 0.5) * s, (cy + 0.5) * s, w * s, h * s


def export_colmap(
    features: str | Path,
    matches: str | Path,
    database: str | Path,
    camera: tuple[str, list[float]] | None = None,
    single_camera: bool = False,
    verify: bool = True,
    min_matches: int = 15,
    camera_per_size: bool = False,
    images: str | Path | None = None,
) -> dict:
    """Write ``database`` (replaced atomically) with cameras, keypoints, matches, two-view geometry.

    ``camera``: known intrinsics shared by all images (implies one camera); otherwise COLMAP's
    prior, one camera per image unless ``single_camera`` (or, with ``camera_per_size``, one per
    image size, as COLMAP's AUTO camera mode does for images without EXIF). Pairs with fewer than ``min_matches``
    matches are left out (COLMAP would reject them anyway). Self-pairs are skipped. ``images``:
    the folder of the store's images, for ``canvas_cameras`` (without ``camera``).
    """
    pycolmap = _pycolmap()
    database = Path(database)
    stats = {"images": 0, "pairs": 0, "verified_pairs": 0}
    with database_in_place(database, "cannot export to COLMAP", (OSError,)) as (tmp, pairs_txt):
        with FeatureStore(features) as fs, h5py.File(matches, "r") as mf:
            names = fs.names()
            if any(any(c.isspace() for c in n) for n in names):
                raise RordError("COLMAP pair lists cannot hold image names with spaces")
            by_key = {n.replace("/", "-"): n for n in names}
            if len(by_key) != len(names):
                raise RordError("two image names differ only by '/' vs '-': pairs are ambiguous")
            sizes = {n: tuple(int(v) for v in fs.file[n]["image_size"][()]) for n in names}
            shared = single_camera or camera is not None
            if shared and len(set(sizes.values())) > 1:
                raise RordError(
                    "one shared camera needs images of one size "
                    f"(found {len(set(sizes.values()))} sizes)"
                )
            db = pycolmap.Database.open(str(tmp))
            ids: dict[str, int] = {}
            cam_id = rig_id = None
            by_size: dict[tuple, tuple] = {}
            for n in names:
                if camera_per_size and not shared and sizes[n] in by_size:
                    cam_id, sensor, rig_id = by_size[sizes[n]]
                elif cam_id is None or not shared:
                    cam_id = db.write_camera(_make_camera(pycolmap, sizes[n], camera))
                    sensor = pycolmap.sensor_t(type=pycolmap.SensorType.CAMERA, id=cam_id)
                    rig = pycolmap.Rig()
                    rig.add_ref_sensor(sensor)
                    rig_id = db.write_rig(rig)
                    by_size[sizes[n]] = (cam_id, sensor, rig_id)
                image_id = db.write_image(pycolmap.Image(name=n, camera_id=cam_id))
                frame = pycolmap.Frame()
                frame.rig_id = rig_id
                frame.add_data_id(pycolmap.data_t(sensor_id=sensor, id=image_id))
                db.write_frame(frame)
                kp = fs.file[n]["keypoints"][()].astype(np.float32) + 0.5  # COLMAP origin
                db.write_keypoints(image_id, np.ascontiguousarray(kp))
                ids[n] = image_id
            stats["images"] = len(names)
            done: set[frozenset] = set()
            lines = []
            for key in sorted(list_items(mf, "matches")):
                k0, k1 = key.split("/")
                if k0 not in by_key or k1 not in by_key:
                    raise RordError(f"pair {key} of {matches} names an image not in {features}")
                n0, n1 = by_key[k0], by_key[k1]
                pair = frozenset((ids[n0], ids[n1]))
                if n0 == n1 or pair in done:
                    continue
                m0 = mf[key]["matches0"][()]
                idx = np.flatnonzero(m0 >= 0)
                if len(idx) < min_matches:
                    continue
                m = np.stack([idx, m0[idx]], 1).astype(np.uint32)
                db.write_matches(ids[n0], ids[n1], m)
                if not verify:  # trust the store's matches, as hloc's skip_geometric_verification
                    tvg = pycolmap.TwoViewGeometry()
                    tvg.config = pycolmap.TwoViewGeometryConfiguration.UNCALIBRATED
                    tvg.inlier_matches = m
                    db.write_two_view_geometry(ids[n0], ids[n1], tvg)
                done.add(pair)
                lines.append(f"{n0} {n1}\n")
            db.close()
        if images is not None and camera is None:
            stats["canvas_cameras"] = canvas_cameras(tmp, Path(images))
        stats["pairs"] = len(lines)
        if verify and lines:
            pairs_txt.write_text("".join(lines))
            with quiet(pycolmap):
                pycolmap.verify_matches(str(tmp), str(pairs_txt), verification_options())
        db = pycolmap.Database.open(str(tmp))
        stats["verified_pairs"] = int(db.num_verified_image_pairs())
        db.close()
    return stats


def given_intrinsics(database: str | Path) -> bool:
    """True when every camera of ``database`` holds given intrinsics (``export_colmap``'s
    ``camera``, stored with COLMAP's prior-focal-length flag), not COLMAP's guess."""
    pycolmap = _pycolmap()
    db = pycolmap.Database.open(str(database))
    try:
        cams = db.read_all_cameras()
    finally:
        db.close()
    return bool(cams) and all(c.has_prior_focal_length for c in cams)


def model_rotations(path: str | Path) -> dict[str, np.ndarray]:
    """name → world-to-camera rotation (3×3) of every image a model folder registers."""
    pycolmap = _pycolmap()
    rec = pycolmap.Reconstruction(str(path))
    out = {}
    for iid in rec.reg_image_ids():
        im = rec.images[iid]
        T = im.cam_from_world() if callable(im.cam_from_world) else im.cam_from_world
        out[im.name] = np.asarray(T.rotation.matrix(), np.float64)
    return out


def camera_faults(path: str | Path, database: str | Path) -> tuple[int, float]:
    """(bogus cameras, focal spread) of a model folder mapped from ``database``: the signs of a
    mapper start that traded the intrinsics for structure.

    * bogus: cameras whose parameters COLMAP itself calls bogus (focal length off its prior by
      more than 10× either way, or a distortion term above 1). 6 TUM frames 2 cm apart, one
      seed: focal lengths 436–2,616 px where the lens has 525, radial distortion 23.6, every
      image "registered" at 55° median pose error.
    * spread: how far the refined focal lengths of one lens drift apart: the ratio of the upper
      to the lower quartile over five or more registered cameras that started from one prior
      (within 2 %: a turned canvas's prior comes from its photo's size as found). KITTI 01
      with quarter turns: SIFT's incremental starts drifted to 274–738 px or 373–974 px where
      the lens has 593 (spread 1.40 and 1.33, AUC@10 0.119 and 0.206); the good models of the
      benchmark's collections stay within 1.023, 500 frames included (docs/results.md). A few
      wild cameras among many leave it alone: those are the bogus count's."""
    pycolmap = _pycolmap()
    rec = pycolmap.Reconstruction(str(path))
    bogus = sum(bool(c.has_bogus_params(0.1, 10.0, 1.0)) for c in rec.cameras.values())
    db = pycolmap.Database.open(str(database))
    try:
        priors = {c.camera_id: c for c in db.read_all_cameras()}
    finally:
        db.close()
    used = {rec.images[i].camera_id for i in rec.reg_image_ids()} & set(priors)
    focals = ((priors[c].mean_focal_length(), rec.cameras[c].mean_focal_length()) for c in used)
    lenses: list[list[float]] = []
    start = None
    for f0, f in sorted(focals):
        if start is None or f0 > 1.02 * start:
            start = f0
            lenses.append([])
        lenses[-1].append(f)
    spread = [np.percentile(fs, 75) / np.percentile(fs, 25) for fs in lenses if len(fs) >= 5]
    return bogus, float(max(spread, default=1.0))


def reconstruct(
    database: str | Path,
    image_dir: str | Path,
    output: str | Path,
    options: dict | None = None,
    refine_intrinsics: bool | None = None,
    kind: str = "incremental",
) -> list[dict]:
    """COLMAP's incremental mapper (``kind='global'``: its global mapper, GLOMAP's rotation
    averaging and global positioning) on ``database``; models land in ``output/0``, ``output/1`` …

    ``refine_intrinsics``: let bundle adjustment change focal length and distortion; None (the
    default) = only when the intrinsics were not given (``given_intrinsics``). ``options``
    (pycolmap.IncrementalPipelineOptions fields, nested dicts for ``mapper`` …) go over that.
    Built in a temporary folder and moved into place, so ``output`` is never half written.
    Returns a summary per model, largest first (with each model's cameras).
    """
    pycolmap = _pycolmap()
    if refine_intrinsics is None:
        refine_intrinsics = not given_intrinsics(database)
    if kind not in MAPPERS:
        raise RordError(f"unknown mapper '{kind}' (known: {', '.join(MAPPERS)})")
    fixed = FIXED_INTRINSICS if kind == "incremental" else FIXED_INTRINSICS_GLOBAL
    conf = merge_conf({} if refine_intrinsics else fixed, options, strict=False)
    output = Path(output)
    tmp = output.with_name(f".{output.name}.{uuid.uuid4().hex[:8]}.tmp")
    tmp.mkdir(parents=True)
    try:
        Options, run = (
            (pycolmap.IncrementalPipelineOptions, pycolmap.incremental_mapping)
            if kind == "incremental"
            else (pycolmap.GlobalPipelineOptions, pycolmap.global_mapping)
        )
        try:
            opts = Options(conf)
        except (TypeError, ValueError, KeyError) as e:
            raise RordError(f"bad COLMAP mapper options: {e}") from None
        with quiet(pycolmap):
            models = run(str(database), str(image_dir), str(tmp), opts)
        if output.exists():
            shutil.rmtree(output)
        os.replace(tmp, output)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    rows = []
    for idx, rec in models.items():
        rows.append(
            {
                "model": int(idx),
                "registered_images": int(rec.num_reg_images()),
                "points3D": int(rec.num_points3D()),
                "mean_track_length": float(rec.compute_mean_track_length()),
                "mean_reprojection_error": float(rec.compute_mean_reprojection_error()),
                "registered": sorted(rec.images[i].name for i in rec.reg_image_ids()),
                "cameras": {
                    int(cid): {"model": cam.model.name, "params": [float(v) for v in cam.params]}
                    for cid, cam in rec.cameras.items()
                },
                "refined_intrinsics": bool(refine_intrinsics),
                "path": str(output / str(idx)),
            }
        )
    return sorted(rows, key=lambda r: -r["registered_images"])
