"""Robust geometric verification of matches (OpenCV USAC MAGSAC++)."""

from __future__ import annotations

import cv2
import numpy as np

from rord.conf import merge_conf
from rord.errors import RordError
from rord.types import Matches

VERIFY_CONF = {"geometry": "homography", "threshold": 3.0, "confidence": 0.999, "max_iters": 10000}
MIN_MATCHES = {"homography": 4, "fundamental": 8, "none": 0}


def verify(m: Matches, conf: dict | None = None) -> Matches:
    """Robust geometric verification (OpenCV USAC MAGSAC++). Too few matches → no model, no inliers."""
    conf = merge_conf(VERIFY_CONF, conf)
    g = conf["geometry"]
    if g not in MIN_MATCHES:
        raise RordError(f"unknown geometry '{g}' (homography, fundamental or none)")
    m.geometry = g
    m.inliers = np.zeros(len(m), bool)
    m.model = None
    if g == "none":
        m.inliers[:] = True
        return m
    if len(m) < MIN_MATCHES[g]:
        m.info["verify"] = f"too few matches for {g} ({len(m)} < {MIN_MATCHES[g]})"
        return m
    p0 = m.pts0.astype(np.float64)
    p1 = m.pts1.astype(np.float64)
    if g == "homography":
        M, mask = cv2.findHomography(
            p0,
            p1,
            cv2.USAC_MAGSAC,
            conf["threshold"],
            maxIters=conf["max_iters"],
            confidence=conf["confidence"],
        )
    else:
        M, mask = cv2.findFundamentalMat(
            p0, p1, cv2.USAC_MAGSAC, conf["threshold"], conf["confidence"], conf["max_iters"]
        )
        if M is not None and M.shape != (3, 3):
            M = M[:3]
    if M is None or mask is None:
        m.info["verify"] = f"{g} estimation failed"
        return m
    m.model = M
    m.inliers = mask.ravel().astype(bool)
    return m
