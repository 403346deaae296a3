"""Pose errors and the relative pose of two calibrated views from the essential matrix."""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np

from rord.geometry.camera import as_intrinsics


def rotation_error_deg(R_est: np.ndarray, R_gt: np.ndarray) -> float:
    """Geodesic rotation error ‖log(R̂ R_gtᵀ)‖_F/√2 in degrees (the angle of R̂ R_gtᵀ)."""
    R = np.asarray(R_est, np.float64)[:3, :3] @ np.asarray(R_gt, np.float64)[:3, :3].T
    c = (np.trace(R) - 1) / 2
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def translation_error(t_est: np.ndarray, t_gt: np.ndarray) -> float:
    """Euclidean distance between translations (same units as the inputs)."""
    return float(np.linalg.norm(np.ravel(t_est) - np.ravel(t_gt)))


def translation_direction_error_deg(t_est: np.ndarray, t_gt: np.ndarray) -> float:
    """Angle between translation directions (for scale-free essential-matrix poses)."""
    a, b = np.ravel(t_est).astype(np.float64), np.ravel(t_gt).astype(np.float64)
    na, nb = np.linalg.norm(a), np.linalg.norm(b)
    if na < 1e-12 or nb < 1e-12:
        return float("nan")
    return float(np.degrees(np.arccos(np.clip(a @ b / (na * nb), -1.0, 1.0))))


def relative_pose_essential(
    pts0: np.ndarray,
    pts1: np.ndarray,
    K0: Any,
    K1: Any,
    threshold: float = 1.0,
    confidence: float = 0.9999,
) -> tuple[np.ndarray | None, np.ndarray | None, np.ndarray]:
    """(R, t_unit, inlier_mask) with X1 = R X0 + t·s; (None, None, empty mask) when < 5 matches.

    Points are normalised with each camera's intrinsics, so the two cameras may differ;
    ``threshold`` is in pixels (converted with the mean focal length).
    """
    pts0 = np.asarray(pts0, np.float64).reshape(-1, 2)
    pts1 = np.asarray(pts1, np.float64).reshape(-1, 2)
    n = len(pts0)
    none = (None, None, np.zeros(n, bool))
    if n < 5 or len(pts1) != n:
        return none
    K0, K1 = as_intrinsics(K0), as_intrinsics(K1)
    n0 = cv2.undistortPoints(pts0.reshape(-1, 1, 2), K0, None).reshape(-1, 2)
    n1 = cv2.undistortPoints(pts1.reshape(-1, 1, 2), K1, None).reshape(-1, 2)
    f = np.mean([K0[0, 0], K0[1, 1], K1[0, 0], K1[1, 1]])
    E, mask = cv2.findEssentialMat(
        n0, n1, np.eye(3), method=cv2.RANSAC, prob=confidence, threshold=threshold / f
    )
    if E is None or mask is None:
        return none
    if E.shape[0] > 3:  # several solutions: keep the one with the most cheirality inliers
        cands = [E[i : i + 3] for i in range(0, E.shape[0], 3)]
    else:
        cands = [E]
    best = None
    for Ei in cands:
        cnt, R, t, m2 = cv2.recoverPose(Ei, n0, n1, np.eye(3), mask=mask.copy())
        if best is None or cnt > best[0]:
            best = (cnt, R, t, m2)
    cnt, R, t, m2 = best
    if cnt < 5:
        return none
    return R, t.ravel() / np.linalg.norm(t), m2.ravel() > 0
