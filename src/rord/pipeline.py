"""High-level API: match two images end to end (extract → MNN / ensemble → verify)."""

from __future__ import annotations

import time

import numpy as np

from rord.features import Features, concat_heads
from rord.matching import Matches, match_heads, verify
from rord.models import DEFAULT_MODEL, load_model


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

    ``model`` is a registry name or an extractor from ``load_model``.
    """
    extractor = load_model(model, weights, extract_conf) if isinstance(model, str) else model
    t0 = time.perf_counter()
    f0 = extractor.extract(img0)
    t1 = time.perf_counter()
    f1 = extractor.extract(img1)
    t2 = time.perf_counter()
    m = match_heads(f0, f1, ensemble_conf)
    t3 = time.perf_counter()
    m = verify(m, {"geometry": geometry, "threshold": threshold})
    t4 = time.perf_counter()
    all0, head0 = concat_heads(f0)
    all1, head1 = concat_heads(f1)
    return {
        "features0": f0,
        "features1": f1,
        "keypoints0": all0,
        "keypoints1": all1,
        "keypoint_head0": head0,
        "keypoint_head1": head1,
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
            "keypoint_head": res["keypoint_head0"].tolist(),
        },
        "image1": {
            "size": list(k1.image_size),
            "keypoints": k1.keypoints[:, :2].round(2).tolist(),
            "keypoint_head": res["keypoint_head1"].tolist(),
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
    if m.model is not None:
        out["fundamental" if m.geometry == "fundamental" else "homography"] = np.asarray(
            m.model
        ).tolist()
    else:
        out["homography" if m.geometry == "homography" else m.geometry] = None
    if "verify" in m.info:
        out["warning"] = m.info["verify"]
    return out
