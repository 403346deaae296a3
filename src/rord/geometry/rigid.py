"""Rigid motions: closed-form Kabsch fits, RANSAC over 3D correspondences, point-to-plane ICP.

Why RANSAC + Kabsch: outliers are common among 3D matches, and a single wrong one would bias a
plain least-squares fit. Numpy/scipy only (Open3D does not install from pip alone here: it needs
the system's libusb). Convention: T (4×4) maps points of camera 0 into camera 1 (X1 = R X0 + t).
"""

from __future__ import annotations

import cv2
import numpy as np
from scipy.spatial import cKDTree

from rord.errors import RordError


def to_matrix(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.ravel(t)
    return T


def kabsch(
    P: np.ndarray, Q: np.ndarray, weights: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares rotation and translation with R P + t ≈ Q (Kabsch/Umeyama, no scale)."""
    P, Q = np.asarray(P, np.float64), np.asarray(Q, np.float64)
    w = np.ones(len(P)) if weights is None else np.asarray(weights, np.float64)
    w = w / w.sum()
    mp, mq = w @ P, w @ Q
    C = ((Q - mq) * w[:, None]).T @ (P - mp)
    U, _, Vt = np.linalg.svd(C)
    S = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt)) or 1.0])
    R = U @ S @ Vt
    return R, mq - R @ mp


def ransac_rigid(
    P: np.ndarray,
    Q: np.ndarray,
    threshold: float = 0.05,
    iterations: int = 2000,
    confidence: float = 0.999,
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """RANSAC over 3-point Kabsch fits, then refits on the inliers; returns (R, t, inliers)."""
    P, Q = np.asarray(P, np.float64), np.asarray(Q, np.float64)
    n = len(P)
    if n < 3:
        raise RordError(f"too few 3D correspondences for a rigid transform ({n} < 3)")
    rng = np.random.default_rng(seed)
    best, best_count = None, -1
    max_it, i = iterations, 0
    while i < max_it:
        i += 1
        idx = rng.choice(n, 3, replace=False)
        a, b, c = P[idx]
        if np.linalg.norm(np.cross(b - a, c - a)) < 1e-8:  # collinear sample
            continue
        # distances are preserved by rigid motions: skip samples that cannot be consistent
        dP = np.linalg.norm(P[idx] - P[np.roll(idx, 1)], axis=1)
        dQ = np.linalg.norm(Q[idx] - Q[np.roll(idx, 1)], axis=1)
        if np.any(np.abs(dP - dQ) > 2 * threshold):
            continue
        R, t = kabsch(P[idx], Q[idx])
        inl = np.linalg.norm(P @ R.T + t - Q, axis=1) < threshold
        cnt = int(inl.sum())
        if cnt > best_count:
            best, best_count = inl, cnt
            frac = cnt / n
            need = np.log(1 - confidence) / np.log(max(1 - frac**3, 1e-12)) if frac < 1 else 0
            max_it = min(iterations, max(int(np.ceil(need)), 10))
    if best is None or best_count < 3:
        raise RordError("no consistent rigid motion found among the 3D correspondences")
    inl = best
    for _ in range(5):  # refit on inliers until the set is stable
        R, t = kabsch(P[inl], Q[inl])
        new = np.linalg.norm(P @ R.T + t - Q, axis=1) < threshold
        if new.sum() < 3 or np.array_equal(new, inl):
            break
        inl = new
    R, t = kabsch(P[inl], Q[inl])
    return R, t, inl


def icp_point_to_plane(
    src: np.ndarray,
    dst: np.ndarray,
    dst_normals: np.ndarray,
    T_init: np.ndarray,
    max_distance: float = 0.05,
    iterations: int = 30,
    tol: float = 1e-6,
) -> dict:
    """Point-to-plane ICP (linearised Gauss-Newton steps); returns T, fitness and inlier RMSE."""
    tree = cKDTree(dst)
    T = np.asarray(T_init, np.float64).copy()
    fitness, rmse = 0.0, float("nan")
    for _ in range(iterations):
        p = src @ T[:3, :3].T + T[:3, 3]
        d, j = tree.query(p, distance_upper_bound=max_distance)
        ok = np.isfinite(d)
        if ok.sum() < 6:
            break
        p, q, nq = p[ok], dst[j[ok]], dst_normals[j[ok]]
        r = np.einsum("ij,ij->i", q - p, nq)
        A = np.c_[np.cross(p, nq), nq]
        x, *_ = np.linalg.lstsq(A, r, rcond=None)
        w, v = x[:3], x[3:]
        th = np.linalg.norm(w)
        dR = cv2.Rodrigues(w.reshape(3, 1))[0] if th > 0 else np.eye(3)
        T = to_matrix(dR, v) @ T
        fitness, rmse = float(ok.mean()), float(np.sqrt(np.mean(r**2)))
        if np.linalg.norm(x) < tol:
            break
    p = src @ T[:3, :3].T + T[:3, 3]
    d, j = tree.query(p, distance_upper_bound=max_distance)
    ok = np.isfinite(d)
    if ok.any():
        r = np.einsum("ij,ij->i", dst[j[ok]] - p[ok], dst_normals[j[ok]])
        fitness, rmse = float(ok.mean()), float(np.sqrt(np.mean(r**2)))
    return {"T": T, "fitness": fitness, "rmse": rmse}
