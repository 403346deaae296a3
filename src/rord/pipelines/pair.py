"""Two-image matching end to end (extract → MNN / ensemble → verify), also in orthographic views.

``match_images`` is the high-level API; ``match_ortho`` matches in the rectified (orthographic)
views of two images and maps the matches back; ``result_to_json`` is ``rord match --json``.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from rord.errors import RordError
from rord.geometry.homography import check_homography, warp_points
from rord.matching import match_heads, verify
from rord.ortho.rectify import DEFAULT_SIZE, view_coverage, view_size, warp_to_ortho
from rord.presets import DEFAULT_MODEL, cached_model, matcher_conf
from rord.types import Features, Matches, PointSet, point_matches


def match_images(
    img0: np.ndarray,
    img1: np.ndarray,
    model: str | object = DEFAULT_MODEL,
    weights: list[str] | None = None,
    geometry: str = "homography",
    threshold: float = 3.0,
    extract_conf: dict | None = None,
    ensemble_conf: dict | None = None,
) -> dict:
    """Match two RGB/gray images; returns a dict with features, matches and timings.

    ``model`` is an extractor (``load_model``, ``Extractor(...).model``) or a registry name; a
    name is loaded once per (name, weights, options) and then taken from ``cached_model``'s
    cache, so repeated calls do not reload it.
    ``model`` is a registry name or an extractor from ``load_model``. ``features0/1`` are the
    extractor's ``{head: Features}``; ``points0/1`` the same as one keypoint set per image
    (``rord.types.PointSet``) and ``keypoints0/1`` its keypoints as ``Features``; the matches'
    ``idx0``/``idx1`` index those keypoints (one match per keypoint, see ``point_matches``).
    """
    extractor = cached_model(model, weights, extract_conf) if isinstance(model, str) else model
    t0 = time.perf_counter()
    f0 = extractor.extract(img0)
    t1 = time.perf_counter()
    f1 = extractor.extract(img1)
    t2 = time.perf_counter()
    p0, p1 = PointSet.from_heads(f0), PointSet.from_heads(f1)
    # the preset's own rule, the user's options over it (a name, or an extractor load_model built)
    ensemble_conf = matcher_conf(
        model if isinstance(model, str) else getattr(model, "preset", None), ensemble_conf
    )
    m = point_matches(match_heads(f0, f1, ensemble_conf), p0, p1)
    t3 = time.perf_counter()
    m = verify(m, {"geometry": geometry, "threshold": threshold})
    t4 = time.perf_counter()
    return {
        "features0": f0,
        "features1": f1,
        "points0": p0,
        "points1": p1,
        "keypoints0": p0.features(),
        "keypoints1": p1.features(),
        "matches": m,
        "timings": {
            "extract0": t1 - t0,
            "extract1": t2 - t1,
            "match": t3 - t2,
            "verify": t4 - t3,
        },
    }


def result_to_json(res: dict, model_name: str) -> dict:
    """The machine-readable form written by ``rord match --json``."""
    m: Matches = res["matches"]
    k0: Features = res["keypoints0"]
    k1: Features = res["keypoints1"]
    heads = list(res["features0"])
    out = {
        "model": model_name,
        "heads": heads,
        "image0": {
            "size": list(k0.image_size),
            "keypoints": k0.keypoints[:, :2].round(2).tolist(),
        },
        "image1": {
            "size": list(k1.image_size),
            "keypoints": k1.keypoints[:, :2].round(2).tolist(),
        },
        "matches": np.stack([m.idx0, m.idx1], 1).tolist() if len(m) else [],
        "match_distance": m.distance.round(4).tolist(),
        "match_head": m.head.tolist(),
        "inliers": m.inliers.tolist() if m.inliers is not None else [],
        "num_matches": len(m),
        "num_inliers": m.num_inliers,
        "geometry": m.geometry,
        "timings": {k: round(v, 4) for k, v in res["timings"].items()},
    }
    if m.geometry_model is not None:
        out["fundamental" if m.geometry == "fundamental" else "homography"] = np.asarray(
            m.geometry_model
        ).tolist()
    else:
        out["homography" if m.geometry == "homography" else m.geometry] = None
    if "verify" in m.info:
        out["warning"] = m.info["verify"]
    return out


def match_ortho(
    img0: np.ndarray,
    img1: np.ndarray,
    H0: np.ndarray | None,
    H1: np.ndarray | None,
    extractor: Any,
    size: int | tuple[int, int] = DEFAULT_SIZE,
    geometry: str = "homography",
    threshold: float = 3.0,
    ensemble_conf: dict | None = None,
) -> dict:
    """Match in the orthographic views, map matches back, verify in the original images.

    ``H0``/``H1`` None = that image is matched as it is. Returns {"ortho": match_images result in
    the views, "original": the same with keypoints and matches in original pixels, "views": the
    two rectified images, "H0"/"H1", "sizes"}. ``ensemble_conf``: options of the correspondence
    ensemble (``rord.matching.ENSEMBLE_CONF``), as for ``match_images``.
    """
    views, Hs, sizes = [], [], []
    for img, H, name in ((img0, H0, "A"), (img1, H1, "B")):
        if H is None:
            views.append(img)
            Hs.append(np.eye(3))
            sizes.append((img.shape[1], img.shape[0]))
            continue
        H = check_homography(H, f"homography of image {name}")
        cov = view_coverage(H, (img.shape[1], img.shape[0]), size)
        if cov < 0.01:
            raise RordError(
                f"the homography of image {name} maps it (almost) entirely outside the "
                f"{view_size(size)[0]}×{view_size(size)[1]} view ({cov:.1%} covered); wrong image or size?"
            )
        views.append(warp_to_ortho(img, H, size))
        Hs.append(H)
        sizes.append(view_size(size))
    res = match_images(
        views[0],
        views[1],
        extractor,
        geometry=geometry,
        threshold=threshold,
        ensemble_conf=ensemble_conf,
    )
    m = res["matches"]
    inv0, inv1 = np.linalg.inv(Hs[0]), np.linalg.inv(Hs[1])

    def back(f: Features, Hinv: np.ndarray, img: np.ndarray) -> Features:
        kp = f.keypoints.copy()
        kp[:, :2] = warp_points(Hinv, f.xy)
        return Features(kp, f.scores, f.descriptors, (img.shape[1], img.shape[0]))

    def back_points(ps: PointSet, Hinv: np.ndarray, img: np.ndarray) -> PointSet:
        kp = ps.keypoints.copy()
        kp[:, :2] = warp_points(Hinv, ps.keypoints[:, :2])
        size = (img.shape[1], img.shape[0])
        return PointSet(kp, ps.scores, size, ps.index, ps.descriptors, ps.groups)

    p0, p1 = warp_points(inv0, m.pts0), warp_points(inv1, m.pts1)
    h0, w0 = img0.shape[:2]
    h1, w1 = img1.shape[:2]
    ok = (
        np.isfinite(p0).all(1)
        & np.isfinite(p1).all(1)
        & (p0[:, 0] >= -0.5)
        & (p0[:, 0] <= w0 - 0.5)
        & (p0[:, 1] >= -0.5)
        & (p0[:, 1] <= h0 - 0.5)
        & (p1[:, 0] >= -0.5)
        & (p1[:, 0] <= w1 - 0.5)
        & (p1[:, 1] >= -0.5)
        & (p1[:, 1] <= h1 - 0.5)
    )
    mo = Matches(
        p0[ok].astype(np.float32),
        p1[ok].astype(np.float32),
        m.idx0[ok],
        m.idx1[ok],
        m.distance[ok],
        m.head[ok],
    )
    mo.info = {k: v for k, v in m.info.items() if k != "verify"}
    mo = verify(mo, {"geometry": geometry, "threshold": threshold})
    f0 = {k: back(v, inv0, img0) for k, v in res["features0"].items()}
    f1 = {k: back(v, inv1, img1) for k, v in res["features1"].items()}
    orig = dict(res)
    orig |= {
        "features0": f0,
        "features1": f1,
        "points0": back_points(res["points0"], inv0, img0),
        "points1": back_points(res["points1"], inv1, img1),
        "keypoints0": back(res["keypoints0"], inv0, img0),
        "keypoints1": back(res["keypoints1"], inv1, img1),
        "matches": mo,
        "ortho_mask": ok,
    }
    return {
        "ortho": res,
        "original": orig,
        "views": views,
        "H0": Hs[0],
        "H1": Hs[1],
        "sizes": sizes,
    }
