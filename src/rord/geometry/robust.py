"""Robust two-view estimators: relative pose (essential matrix), homography, fundamental matrix.

Two backends, one interface: 'poselib' (PoseLib's LO-RANSAC with non-linear refinement; optional,
``pip install poselib``) and 'opencv' (USAC_MAGSAC); 'auto' picks poselib when it is installed.
Thresholds are in pixels. Used by the real-pairs benchmark (one estimator for every method) and by
guided matching (``rord.pipelines.matchers.guided``).
"""

from __future__ import annotations

import cv2
import numpy as np

from rord.errors import RordError

# One estimator for every method. 'poselib': LO-RANSAC with non-linear refinement (PoseLib, the
# ``eval`` extra); 'opencv': USAC_MAGSAC. 'auto': poselib when it is installed.
POSE_ESTIMATOR = {"backend": "auto", "threshold": 1.0, "confidence": 0.99999, "max_iters": 10000}
HOMOGRAPHY_ESTIMATOR = {
    "backend": "auto",
    "threshold": 3.0,
    "confidence": 0.99999,
    "max_iters": 10000,
}
FUNDAMENTAL_ESTIMATOR = {
    "backend": "auto",
    "threshold": 3.0,
    "confidence": 0.999,
    "max_iters": 10000,
}


def estimator_backend(name: str = "auto") -> str:
    """'poselib' or 'opencv' ('auto': poselib when importable)."""
    if name == "auto":
        import importlib.util

        return "poselib" if importlib.util.find_spec("poselib") is not None else "opencv"
    if name not in ("poselib", "opencv"):
        raise RordError(f"unknown estimator '{name}' (auto, poselib or opencv)")
    if name == "poselib":
        import importlib.util

        if importlib.util.find_spec("poselib") is None:
            raise RordError("estimator 'poselib' needs `pip install poselib` (or rord[eval])")
    return name


def _ransac_opt(c: dict, key: str) -> dict:
    return {
        key: float(c["threshold"]),
        "success_prob": float(c["confidence"]),
        "max_iterations": int(c["max_iters"]),
        "min_iterations": min(1000, int(c["max_iters"])),
    }


def normalize(pts: np.ndarray, K: np.ndarray) -> np.ndarray:
    p = np.asarray(pts, np.float64).reshape(-1, 2)
    q = np.concatenate([p, np.ones((len(p), 1))], 1) @ np.linalg.inv(K).T
    return q[:, :2] / q[:, 2:]


def estimate_pose(
    pts0: np.ndarray, pts1: np.ndarray, K0: np.ndarray, K1: np.ndarray, conf: dict | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """(R, t unit, inlier mask) with X1 = R X0 + t·s, or None (< 5 matches or no solution).

    'poselib': ``estimate_relative_pose`` (5-point LO-RANSAC, Sampson error ≤ threshold px, then
    refinement on the inliers). 'opencv': USAC_MAGSAC on the essential matrix of normalised
    coordinates (threshold px / mean focal), then ``recoverPose`` on every returned solution."""
    c = POSE_ESTIMATOR | (conf or {})
    pts0 = np.asarray(pts0, np.float64).reshape(-1, 2)
    pts1 = np.asarray(pts1, np.float64).reshape(-1, 2)
    if len(pts0) < 5 or len(pts1) != len(pts0):
        return None
    if estimator_backend(c["backend"]) == "poselib":
        import poselib

        def cam(K: np.ndarray) -> dict:
            if abs(K[0, 1]) > 1e-9 * abs(K[0, 0]):
                raise RordError("the poselib estimator needs zero-skew intrinsics")
            w, h = 2 * K[0, 2] + 1, 2 * K[1, 2] + 1
            return {"model": "PINHOLE", "width": int(w), "height": int(h),
                    "params": [K[0, 0], K[1, 1], K[0, 2], K[1, 2]]}  # fmt: skip

        pose, info = poselib.estimate_relative_pose(
            pts0, pts1, cam(K0), cam(K1), _ransac_opt(c, "max_epipolar_error"), {}
        )
        inl = np.asarray(info.get("inliers", []), bool)
        t = np.asarray(pose.t, np.float64)
        if inl.sum() < 5 or np.linalg.norm(t) < 1e-12:
            return None
        return np.asarray(pose.R, np.float64), t / np.linalg.norm(t), inl
    n0, n1 = normalize(pts0, K0), normalize(pts1, K1)
    f = np.mean([K0[0, 0], K0[1, 1], K1[0, 0], K1[1, 1]])
    E, mask = cv2.findEssentialMat(
        n0,
        n1,
        np.eye(3),
        method=cv2.USAC_MAGSAC,
        prob=c["confidence"],
        threshold=c["threshold"] / f,
        maxIters=c["max_iters"],
    )
    if E is None or mask is None or E.ndim != 2 or E.shape[1] != 3:
        return None
    best = None
    for i in range(0, E.shape[0] // 3 * 3, 3):
        n, R, t, m2 = cv2.recoverPose(E[i : i + 3], n0, n1, np.eye(3), 1e9, mask=mask.copy())
        if best is None or n > best[0]:
            best = (n, R, t, m2)
    if best is None or best[0] < 5:
        return None
    _, R, t, m2 = best
    return R, t.ravel() / np.linalg.norm(t), m2.ravel() > 0


MIN_POINTS = {"homography": 4, "fundamental": 8}
ESTIMATORS = {"homography": HOMOGRAPHY_ESTIMATOR, "fundamental": FUNDAMENTAL_ESTIMATOR}


def ransac(
    pts0: np.ndarray, pts1: np.ndarray, geometry: str, conf: dict | None = None
) -> tuple[np.ndarray, np.ndarray] | None:
    """The one robust estimator of a homography or a fundamental matrix: (model, inlier mask)
    with a fixed pixel threshold, or None (fewer than 4 / 8 matches, or no model). ``conf``:
    ``backend`` ('poselib': LO-RANSAC + refinement; 'opencv': USAC_MAGSAC; 'auto'),
    ``threshold``, ``confidence``, ``max_iters`` over ``ESTIMATORS[geometry]``; every caller
    (verification, the benchmarks, guided matching, the front-end's quarter turns) says its own."""
    if geometry not in ESTIMATORS:
        raise RordError(f"unknown geometry '{geometry}' (homography or fundamental)")
    c = ESTIMATORS[geometry] | (conf or {})
    p0 = np.asarray(pts0, np.float64).reshape(-1, 2)
    p1 = np.asarray(pts1, np.float64).reshape(-1, 2)
    n_min = MIN_POINTS[geometry]
    if len(p0) < n_min:
        return None
    if estimator_backend(c["backend"]) == "poselib":
        import poselib

        if geometry == "homography":
            H, info = poselib.estimate_homography(p0, p1, _ransac_opt(c, "max_reproj_error"), {})
            inl = np.asarray(info.get("inliers", []), bool)
            H = np.asarray(H, np.float64)
            if inl.sum() < 4 or not np.all(np.isfinite(H)) or abs(H[2, 2]) < 1e-12:
                return None
            return H / H[2, 2], inl
        F, info = poselib.estimate_fundamental(p0, p1, _ransac_opt(c, "max_epipolar_error"), {})
        inl = np.asarray(info.get("inliers", []), bool)
        return (np.asarray(F, np.float64), inl) if inl.sum() >= 8 else None
    if geometry == "homography":
        M, mask = cv2.findHomography(
            p0, p1, cv2.USAC_MAGSAC, c["threshold"], maxIters=c["max_iters"],
            confidence=c["confidence"],
        )  # fmt: skip
    else:
        M, mask = cv2.findFundamentalMat(
            p0, p1, cv2.USAC_MAGSAC, c["threshold"], c["confidence"], c["max_iters"]
        )
    if M is None or mask is None:
        return None
    return M[:3], mask.ravel().astype(bool)
