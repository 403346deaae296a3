"""``localize(queries, model, out, conf)``: the loop over queries, one result file each, the
settings that a rerun must share, the camera of a query and the written poses."""

from __future__ import annotations

import hashlib
import json
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from rord.conf import atomic_write_bytes, atomic_write_json, merge_conf
from rord.errors import RordError
from rord.io.images import list_images, read_image
from rord.matching.mnn import mutual_nn
from rord.pipelines.colmap import _pycolmap, canvas_photo, parse_camera
from rord.pipelines.colmap.sift import sift_features
from rord.pipelines.localize.learned import LearnedMatcher
from rord.pipelines.localize.map import LocalizationMap, find_model
from rord.progress import track

LEARNED = ("aliked+lightglue", "disk+lightglue", "xfeat+lighterglue", "rord+lightglue")
SIFT = "sift"

default_conf: dict[str, Any] = {
    # 'sift' (COLMAP's features alone), 'sift+NAME' (the learned NAME where SIFT's pose is weak)
    # or NAME alone; 'auto': sift+aliked+lightglue with the peers installed, else sift
    "matcher": "auto",
    "orient": True,  # the learned matcher behind the rotation front-end (False: queries as shot)
    "candidates": 10,  # database images per query, nearest by VLAD of SIFT
    "learned_candidates": 5,  # of those (most SIFT correspondences first), for the learned matcher
    "enough_inliers": 50,  # SIFT's pose with this many inliers needs no learned matcher
    "stop_inliers": 200,  # SIFT's pose from the first half of the candidates with this many
    # inliers is kept without matching the rest (half the time on most queries)
    # fewer inliers, or a smaller share of the 2D-3D correspondences, and the query is left
    # unlocalized (COLMAP's own registration thresholds: a photo of another room reached 12
    # inliers of 158; every right pose of benchmarks/localize.py had ≥ 33, ≥ 30 %)
    "min_inliers": 30,
    "min_inlier_ratio": 0.25,
    "ransac_px": 12.0,  # absolute pose RANSAC threshold (hloc's for Aachen)
    "ratio": 0.8,  # SIFT's ratio test
    "lift_px": 4.0,  # a matched database pixel this close to a track observation gets 3D
    # 'auto': the model's camera for a query of its size (the median of its cameras of that size
    # and model; of the transposed size: a query turned a quarter; of the size of the photo inside
    # a black canvas: a query turned onto one, colmap.canvas_photo), else the EXIF focal length
    # refined, else the focal length estimated; 'estimate'; or
    # 'MODEL p1 p2 …' / a camera file (rord.pipelines.colmap.parse_camera) for every query
    "camera": "auto",
    "max_edge": None,  # SIFT: COLMAP's 3200; the learned matcher: its own default
    "max_keypoints": None,
    "codebook": 64,  # visual words of the VLAD codebook (trained on the model's images)
    "device": None,  # the learned matcher's: None / 'auto' (CUDA where torch sees it), 'cpu'
}
NOT_SETTINGS = ("device",)


def resolve_matcher(name: str) -> tuple[bool, str | None]:
    """(SIFT first?, the learned matcher or None)."""
    if name == "auto":
        from rord.pipelines.stores.glue import glue_missing

        return True, ("aliked+lightglue" if glue_missing("aliked+lightglue") is None else None)
    if name == SIFT:
        return True, None
    sift, learned = (True, name[len(SIFT) + 1 :]) if name.startswith(f"{SIFT}+") else (False, name)
    if learned not in LEARNED:
        known = ", ".join(["auto", SIFT, *LEARNED, "sift+ any of these"])
        raise RordError(f"unknown localization matcher '{name}' (known: {known})")
    return sift, learned


def localize(
    queries: str | Path | list[str | Path],
    model: str | Path,
    out: str | Path,
    conf: dict | None = None,
    images: str | Path | None = None,
    progress: bool = True,
    viz: str | Path | None = None,
) -> Path:
    """Queries (a folder, an image list or files) to poses in ``out`` (see the package
    docstring). ``model``: a ``rord reconstruct`` output or a COLMAP model folder (then
    ``images``: its images folder). ``viz``: a folder for one picture per localized query (it
    beside its best candidate, the inlier matches drawn). Returns ``out``."""
    conf = merge_conf(default_conf, conf)
    sift_first, learned = resolve_matcher(conf["matcher"])
    if not sift_first and learned is None:
        raise RordError("no matcher: give sift, sift+NAME or NAME")
    for k in ("candidates", "learned_candidates", "min_inliers", "codebook"):
        if int(conf[k]) < 1:
            raise RordError(f"localize: {k} must be at least 1 (got {conf[k]})")
    if not 0.0 <= float(conf["min_inlier_ratio"]) <= 1.0:
        raise RordError(
            f"localize: min_inlier_ratio must lie in [0, 1] (got {conf['min_inlier_ratio']})"
        )
    out = Path(out)
    if out.suffix == ".json":
        raise RordError(f"--out {out}: the poses are text (the details go to a .json beside it)")
    if isinstance(queries, (list, tuple)):
        qroot, qnames = list_images(None, [str(q) for q in queries])
    else:
        qroot, qnames = list_images(queries)
    camera = None
    if conf["camera"] not in ("auto", "estimate"):
        camera = parse_camera(str(conf["camera"]))
        query_camera(Path("-"), 640, 480, None, camera)  # a camera that cannot be built: now
    model_dir, root = find_model(model, images)
    work = out.with_name(out.name + ".work")
    settings = _check_settings(work, conf, model_dir, root)
    lmap = LocalizationMap(model_dir, root, work, conf, progress)
    atomic_write_json(work / "localize.json", settings)  # once the model is known to be good
    front = None if learned is None else _learned_matcher(learned, conf, lmap)
    results = {}
    for name in track(qnames, "localize", "query", progress):
        part = work / "queries" / f"{hashlib.sha1(name.encode()).hexdigest()[:16]}.json"
        if part.is_file():
            try:
                r = json.loads(part.read_text())
                if r.get("name") == name:
                    results[name] = r
                    continue
            except ValueError:
                pass  # a part from a killed write is redone
        t0 = time.perf_counter()
        try:
            r = _localize_one(
                qroot / name, lmap, conf, sift_first, learned, front, camera, viz, name
            )
        except RordError as e:
            r = {"localized": False, "reason": str(e)}
        r = {"name": name, **r, "seconds": round(time.perf_counter() - t0, 3)}
        atomic_write_json(part, r)
        results[name] = r
    _write_outputs(out, [results[n] for n in qnames])
    return out


def _check_settings(work: Path, conf: dict, model_dir: Path, root: Path) -> dict:
    """The settings of this run; those of a run before in ``work`` must be the same."""
    s = {k: v for k, v in conf.items() if k not in NOT_SETTINGS}
    s["matcher"] = list(resolve_matcher(conf["matcher"]))
    digest = hashlib.sha256()
    for f in ("cameras", "images", "points3D"):
        p = model_dir / f"{f}.bin"
        p = p if p.is_file() else model_dir / f"{f}.txt"
        digest.update(p.read_bytes())
    s["model"] = {"path": str(model_dir.absolute()), "sha256": digest.hexdigest()}
    s["images"] = str(root.absolute())
    s = json.loads(json.dumps(s, default=str))
    path = work / "localize.json"
    if path.is_file():
        try:
            old = json.loads(path.read_text())
        except ValueError:
            old = None
        if old != s:
            diff = next(
                (k for k in sorted(set(s) | set(old or {})) if (old or {}).get(k) != s.get(k)),
                "?",
            )
            raise RordError(
                f"{work} holds a localization with other settings ({diff}): use another "
                "--out, or remove it to start again"
            )
    return s


def _learned_matcher(name: str, conf: dict, lmap: LocalizationMap) -> LearnedMatcher:
    from rord.pipelines.reconstruct.options import resolve_device
    from rord.pipelines.rotation.frontend import load_upright_matcher

    device = resolve_device(conf["device"])
    mconf = {"device": device}
    if conf["max_edge"]:
        mconf["max_edge"] = int(conf["max_edge"])
    if conf["max_keypoints"]:
        mconf["max_keypoints"] = int(conf["max_keypoints"])
    return LearnedMatcher(load_upright_matcher(name, mconf), lmap, conf["orient"], device)


def query_camera(
    path: Path, width: int, height: int, lmap: LocalizationMap | None, given: Any
) -> tuple:
    """(pycolmap.Camera, refine the focal length?, how it was chosen)."""
    pycolmap = _pycolmap()
    if given is not None:
        try:
            cam = pycolmap.Camera.create_from_model_name(0, given[0], 1.0, width, height)
        except (ValueError, RuntimeError):
            raise RordError(f"unknown camera model {given[0]!r}") from None
        if len(cam.params) != len(given[1]):
            raise RordError(
                f"camera {given[0]} takes {len(cam.params)} parameters, not {len(given[1])}"
            )
        cam.params = given[1]
        return cam, False, "given"
    if lmap.conf["camera"] == "auto":

        def sizes():  # (size, how, the photo on a canvas)
            yield (width, height), "model", None
            yield (height, width), "model, turned", None
            photo = canvas_photo(path, width, height)  # decoded only when neither size fits
            if photo is not None:  # a photo turned onto a canvas: the camera of a photo its size
                pw, ph = (int(round(v)) for v in photo[2:])
                yield (pw, ph), "model, canvas", photo
                yield (ph, pw), "model, canvas", photo

        for size, how, photo in sizes():
            same = [c for c in lmap.rec.cameras.values() if _near(c.width, c.height, *size, how)]
            if len({c.model.name for c in same}) != 1:
                continue
            # one camera, or one per image (COLMAP without EXIF): their median
            cam = pycolmap.Camera(same[0].todict())
            cam.params = np.median(np.stack([c.params for c in same]), 0)
            if how != "model":  # a query turned (portrait against landscape, or on a canvas):
                # the lens is the same, the principal point at the photo's centre
                fx, fy = cam.focal_length_x, cam.focal_length_y
                cam.width, cam.height = width, height
                if len(cam.focal_length_idxs()) == 2:  # axes swapped, or mixed on a canvas
                    swap = how == "model, turned"
                    cam.focal_length_x, cam.focal_length_y = (
                        (fy, fx) if swap else ((fx + fy) / 2, (fx + fy) / 2)
                    )
                cx, cy = (width / 2, height / 2) if how == "model, turned" else photo[:2]
                cam.principal_point_x, cam.principal_point_y = cx, cy
            return cam, False, how
        focal = _exif_focal(path, width, height)
        if focal is not None:
            cam = pycolmap.Camera.create_from_model_name(0, "SIMPLE_RADIAL", focal, width, height)
            return cam, True, "exif"
    focal = 1.2 * max(width, height)  # COLMAP's prior without EXIF
    cam = pycolmap.Camera.create_from_model_name(0, "SIMPLE_RADIAL", focal, width, height)
    return cam, True, "estimated"


def _near(w: int, h: int, qw: int, qh: int, how: str) -> bool:
    """A model camera of size (w, h) fits a query of (qw, qh): exactly, or within 1 % for the
    photo found inside a canvas (its size is measured on the pixels, to a pixel or so)."""
    if how != "model, canvas":
        return (w, h) == (qw, qh)
    return abs(w - qw) <= 0.01 * w + 2 and abs(h - qh) <= 0.01 * h + 2


def _exif_focal(path: Path, width: int, height: int) -> float | None:
    pycolmap = _pycolmap()
    bitmap = pycolmap.Bitmap.read(str(path), False)
    f = bitmap.exif_focal_length() if bitmap is not None else None
    return float(f) if f else None


def _pose(p2: list, p3: list, cam: Any, refine_focal: bool, conf: dict) -> dict | None:
    pycolmap = _pycolmap()
    if not p2 or sum(len(a) for a in p2) < 4:
        return None
    est = pycolmap.AbsolutePoseEstimationOptions()
    est.ransac.max_error = float(conf["ransac_px"])
    est.ransac.random_seed = 0  # the same pose on every run
    est.estimate_focal_length = refine_focal
    ref = pycolmap.AbsolutePoseRefinementOptions()
    ref.refine_focal_length = refine_focal
    cam = pycolmap.Camera(cam.todict())  # estimation may change the focal length
    a, b = np.vstack(p2).astype(np.float64), np.vstack(p3).astype(np.float64)
    r = pycolmap.estimate_and_refine_absolute_pose(a, b, cam, est, ref)
    if r is None:
        return None
    return {"pose": r["cam_from_world"], "inliers": int(r["num_inliers"]), "camera": cam,
            "mask": np.asarray(r["inlier_mask"], bool), "correspondences": len(a)}  # fmt: skip


def _localize_one(
    path: Path,
    lmap: LocalizationMap,
    conf: dict,
    sift_first: bool,
    learned: str | None,
    front: LearnedMatcher | None,
    given: Any,
    viz: str | Path | None,
    key: str,
) -> dict:
    rgb = read_image(path)
    h, w = rgb.shape[:2]
    cam, refine, cam_from = query_camera(path, w, h, lmap, given)
    gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    xy, desc = sift_features(gray, conf["max_edge"], conf["max_keypoints"])
    if len(desc) < 8:
        return {"localized": False, "reason": "the query has no SIFT features (blank image?)"}
    cands = lmap.candidates(desc, int(conf["candidates"]))
    p2, p3, owner, counts = [], [], [], {}
    best, half = None, (len(cands) + 1) // 2
    if sift_first:
        for j, c in enumerate(cands):
            cdesc, cxyz, cxy = lmap.points(c)
            i0, i1, _ = mutual_nn(desc, cdesc, ratio=conf["ratio"])
            p2.append(xy[i0])
            p3.append(cxyz[i1])
            owner.append((c, cxy[i1]))
            counts[c] = len(i0)
            if j + 1 == half < len(cands):  # matching is the query's largest cost
                best = _pose(p2, p3, cam, refine, conf)
                if best is not None and best["inliers"] >= conf["stop_inliers"]:
                    break
                best = None
        best = best or _pose(p2, p3, cam, refine, conf)
    used, turn_info = SIFT, None
    if front is not None and (best is None or best["inliers"] < conf["enough_inliers"]):
        rank = {c: r for r, c in enumerate(cands)}
        order = sorted(cands, key=lambda c: (-counts.get(c, 0), rank[c]))
        l2, l3, lown = [], [], []
        top = order[: int(conf["learned_candidates"])]
        described, turn_info = front.query(rgb, top[0])
        for c in top:
            m = front.match(described, c)
            if not len(m):
                continue
            db = np.asarray(m.pts1, np.float64) + 0.5  # rord's pixels → COLMAP's
            ok, xyz = lmap.lift(c, db)
            l2.append(np.asarray(m.pts0, np.float64)[ok] + 0.5)
            l3.append(xyz[ok])
            lown.append((c, db[ok]))
        both = _pose(p2 + l2, p3 + l3, cam, refine, conf)
        if both is not None and (best is None or both["inliers"] > best["inliers"]):
            best, used = both, (f"{SIFT}+{learned}" if sift_first else learned)
            p2, owner = p2 + l2, owner + lown
    n = 0 if best is None else best["inliers"]
    m = sum(len(a) for a in p2) if best is None else best["correspondences"]
    if n < conf["min_inliers"] or n < conf["min_inlier_ratio"] * m:
        return {"localized": False, "candidates": cands, "inliers": n, "camera": cam_from,
                "reason": f"no pose: {n} inliers of {m} 2D-3D correspondences from "
                f"{len(cands)} candidates (at least {conf['min_inliers']} and "
                f"{100 * conf['min_inlier_ratio']:.0f} % needed)"}  # fmt: skip
    pose = best["pose"]
    qx, qy, qz, qw = (float(v) for v in pose.rotation.quat)
    res = {
        "localized": True,
        "qvec": [qw, qx, qy, qz],
        "tvec": [float(v) for v in pose.translation],
        "inliers": best["inliers"],
        "correspondences": best["correspondences"],
        "candidates": cands,
        "matcher": used,
        "camera": cam_from,
        "camera_params": [cam.model.name, *[float(v) for v in best["camera"].params]],
        "width": w,
        "height": h,
    }
    if turn_info is not None:  # the query's rotation w.r.t. its first learned candidate
        res |= {k: round(v, 2) if isinstance(v, float) else v for k, v in turn_info.items()}
    if viz is not None:
        _draw(Path(viz), key, path, rgb, lmap, p2, owner, best["mask"], res)
    return res


def _draw(folder, key, path, rgb, lmap, p2, owner, mask, res) -> None:
    """The query beside the candidate with most inliers, its inlier matches drawn."""
    from rord.viz import draw_matches

    per: dict[str, list] = {}
    start = 0
    for q, (c, db) in zip(p2, owner):
        sel = mask[start : start + len(q)]
        per.setdefault(c, []).append((q[sel], db[sel]))
        start += len(q)
    c, parts = max(per.items(), key=lambda kv: sum(len(a) for a, _ in kv[1]))
    q = np.vstack([a for a, _ in parts]) - 0.5
    d = np.vstack([b for _, b in parts]) - 0.5
    title = f"{path.name} → {c}: {len(q)} inliers here, {res['inliers']} in all ({res['matcher']})"
    pic = draw_matches(rgb, lmap.read(c), q, d, np.ones(len(q), bool), title=title)
    ok, data = cv2.imencode(".jpg", cv2.cvtColor(pic, cv2.COLOR_RGB2BGR))
    if ok:
        atomic_write_bytes(
            Path(folder) / f"{Path(key).with_suffix('').as_posix().replace('/', '-')}.jpg",
            data.tobytes(),
        )


def _write_outputs(out: Path, results: list[dict]) -> None:
    lines = []
    for r in results:
        if r.get("localized"):
            vals = [*r["qvec"], *r["tvec"]]
            lines.append(r["name"] + " " + " ".join(f"{v:.10g}" for v in vals))
    atomic_write_bytes(out, "".join(f"{ln}\n" for ln in lines).encode())
    summary = {
        "queries": len(results),
        "localized": sum(1 for r in results if r.get("localized")),
        "results": results,
    }
    atomic_write_json(out.with_suffix(".json"), summary)


def summary_text(out: Path) -> str:
    """A few lines for the terminal: how many were localized, and why the others were not."""
    s = json.loads(out.with_suffix(".json").read_text())
    lines = [f"localized {s['localized']} of {s['queries']} queries → {out}"]
    for r in s["results"]:
        if not r.get("localized"):
            lines.append(f"  {r['name']}: {r['reason']}")
    return "\n".join(lines)
