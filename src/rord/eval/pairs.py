"""Real image pairs with ground truth: relative pose (SuperGlue/LoFTR protocol) and homographies.

Pose sets use the SuperGlue/LoFTR ``pairs_with_gt.txt`` format, one pair per line:
``name0 name1 rot0 rot1 K0(9) K1(9) T_0to1(16)`` — names relative to the image folder, K row-major
for the stored images, ``T_0to1`` row-major 4×4 with X_cam1 = R X_cam0 + t, and ``rot`` the number
of counter-clockwise quarter turns applied to the stored image before matching (``np.rot90(img,
rot)``, as SuperGlue's ``read_image``). Homography sets use the HPatches layout (``1.png … 6.png``
and ``H_1_k``, see ``rord.eval.hpatches``).

Every image is shown to the matcher as a *view*: the stored image, resized so its longer edge is at
most ``max_edge`` (pixel-centre convention: x' = (x + 0.5)·s − 0.5), then turned by quarter turns.
A view is a 3×3 pixel map ``M`` (stored pixels → shown pixels) and a camera rotation ``R_turn`` (a
roll about the optical axis: turning an image is turning its camera), so the ground truth follows
exactly: K' = M K R_turnᵀ, T' = R_turn1 T R_turn0ᵀ, H' = M1 H M0⁻¹.

Scoring (one fixed robust estimator for every method, so matchers are compared, not RANSAC
settings): the essential matrix from the raw matches on normalised coordinates with OpenCV
USAC_MAGSAC (threshold in pixels of the shown images / mean focal), then ``recoverPose``; the pose
error of a pair is max(rotation error, translation-direction error) in degrees (the direction error
is sign-free, min(e, 180° − e), as SuperGlue/LoFTR compute it), a failure counts as infinite, and
AUC@5/10/20° is the area under the cumulative error curve up to each threshold, divided by it
(SuperGlue's ``pose_auc``). Homographies: USAC_MAGSAC with a fixed pixel threshold; a pair is
correct at t px when the mean error of the four image corners is ≤ t; MMA@3 is the share of raw
matches within 3 px of the true mapping, averaged over pairs (no match: 0).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from rord.errors import RordError
from rord.geometry.homography import corner_error, warp_points
from rord.geometry.robust import (  # noqa: F401 - the benchmark's estimators, re-exported
    FUNDAMENTAL_ESTIMATOR,
    HOMOGRAPHY_ESTIMATOR,
    POSE_ESTIMATOR,
    estimate_pose,
    estimator_backend,
    normalize,
    ransac,
)

POSE_THRESHOLDS = (5.0, 10.0, 20.0)  # degrees, AUC
HOMOGRAPHY_THRESHOLDS = (3.0, 5.0, 10.0)  # pixels, mean corner error


# -- files -------------------------------------------------------------------------------------
@dataclass
class PosePair:
    name0: str
    name1: str
    rot0: int
    rot1: int
    K0: np.ndarray  # 3×3, for the stored image
    K1: np.ndarray
    T_0to1: np.ndarray  # 4×4, X_cam1 = R X_cam0 + t


def read_pairs_with_gt(path: str | Path) -> list[PosePair]:
    """Read a SuperGlue/LoFTR ``pairs_with_gt.txt`` (38 tokens a line; '#' comments allowed)."""
    p = Path(path)
    if not p.is_file():
        raise RordError(f"pair file not found: {p}")
    out = []
    for lineno, line in enumerate(p.read_text().splitlines(), 1):
        tok = line.split("#", 1)[0].split()
        if not tok:
            continue
        if len(tok) != 38:
            raise RordError(
                f"{p}:{lineno}: expected 'name0 name1 rot0 rot1 K0(9) K1(9) T_0to1(16)' "
                f"(38 fields), got {len(tok)}"
            )
        try:
            rot0, rot1 = int(tok[2]), int(tok[3])
            v = np.array([float(x) for x in tok[4:]], np.float64)
        except ValueError:
            raise RordError(f"{p}:{lineno}: rot0/rot1 must be integers and K/T numbers") from None
        if not np.all(np.isfinite(v)):
            raise RordError(f"{p}:{lineno}: non-finite number in K or T")
        K0, K1, T = v[:9].reshape(3, 3), v[9:18].reshape(3, 3), v[18:].reshape(4, 4)
        for name, K in (("K0", K0), ("K1", K1)):
            if abs(np.linalg.det(K)) < 1e-12 or not np.allclose(K[2], [0, 0, 1]):
                raise RordError(f"{p}:{lineno}: {name} is not an intrinsic matrix")
        R = T[:3, :3]
        if not np.allclose(T[3], [0, 0, 0, 1]) or not np.allclose(R @ R.T, np.eye(3), atol=1e-4):
            raise RordError(f"{p}:{lineno}: T_0to1 is not a rigid transform")
        out.append(PosePair(tok[0], tok[1], rot0 % 4, rot1 % 4, K0, K1, T))
    if not out:
        raise RordError(f"no pairs in {p}")
    return out


# -- views: resize + quarter turns, and the ground truth that follows ---------------------------
@dataclass
class View:
    """How an image is shown to the matcher: stored size → resized → turned by ``turns``×90°."""

    size: tuple[int, int]  # (w, h) stored
    scale: tuple[float, float] = (1.0, 1.0)
    turns: int = 0  # counter-clockwise quarter turns (np.rot90)
    M: np.ndarray = field(default_factory=lambda: np.eye(3))  # stored pixels → shown pixels
    R_turn: np.ndarray = field(default_factory=lambda: np.eye(3))  # X_shown_cam = R_turn X_cam
    shown_size: tuple[int, int] = (0, 0)


def make_view(size: tuple[int, int], max_edge: int | None, turns: int = 0) -> View:
    w, h = size
    f = min(1.0, max_edge / max(w, h)) if max_edge else 1.0
    nw, nh = (max(1, round(w * f)), max(1, round(h * f))) if f < 1 else (w, h)
    sx, sy = nw / w, nh / h
    M = np.array([[sx, 0, 0.5 * sx - 0.5], [0, sy, 0.5 * sy - 0.5], [0, 0, 1.0]])
    R = np.eye(3)
    cw, ch = nw, nh
    for _ in range(turns % 4):
        # np.rot90(img, 1): (x, y) → (y, w − 1 − x) on a (h × w)-sized canvas; the camera rolls
        A = np.array([[0, 1, 0], [-1, 0, cw - 1], [0, 0, 1.0]])
        M = A @ M
        R = np.array([[0, 1, 0], [-1, 0, 0], [0, 0, 1.0]]) @ R
        cw, ch = ch, cw
    return View((w, h), (sx, sy), turns % 4, M, R, (cw, ch))


def show_image(img: np.ndarray, view: View) -> np.ndarray:
    """The stored image as the view shows it."""
    if view.scale != (1.0, 1.0):
        w, h = view.size
        sw, sh = round(w * view.scale[0]), round(h * view.scale[1])
        img = cv2.resize(img, (sw, sh), interpolation=cv2.INTER_AREA)
    if view.turns:
        img = np.rot90(img, view.turns)
    return np.ascontiguousarray(img)


def view_points(pts: np.ndarray, view: View) -> np.ndarray:
    """Stored-image pixels → shown pixels."""
    p = np.asarray(pts, np.float64).reshape(-1, 2)
    q = np.concatenate([p, np.ones((len(p), 1))], 1) @ view.M.T
    return q[:, :2] / q[:, 2:]


def view_intrinsics(K: np.ndarray, view: View) -> np.ndarray:
    """K of the camera that sees the shown image (zero skew stays zero skew)."""
    return view.M @ np.asarray(K, np.float64) @ view.R_turn.T


def view_pose(T_0to1: np.ndarray, view0: View, view1: View) -> np.ndarray:
    """T (shown camera 0 → shown camera 1) from the stored cameras' T_0to1."""
    A, B = np.eye(4), np.eye(4)
    A[:3, :3], B[:3, :3] = view0.R_turn, view1.R_turn
    return B @ np.asarray(T_0to1, np.float64) @ A.T


def view_homography(H: np.ndarray, view0: View, view1: View) -> np.ndarray:
    """H between the shown images from H between the stored ones."""
    out = view1.M @ np.asarray(H, np.float64) @ np.linalg.inv(view0.M)
    return out / out[2, 2]


# -- errors -------------------------------------------------------------------------------------
def angle_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0))))


def pose_error(R: np.ndarray, t: np.ndarray, T_gt: np.ndarray) -> tuple[float, float]:
    """(rotation error, translation-direction error) in degrees; the direction is sign-free."""
    err_R = angle_deg(np.asarray(R) @ T_gt[:3, :3].T)
    a, b = np.ravel(t).astype(np.float64), T_gt[:3, 3].astype(np.float64)
    na, nb = np.linalg.norm(a), np.linalg.norm(b)
    if na < 1e-12 or nb < 1e-12:
        return err_R, float("inf")
    e = float(np.degrees(np.arccos(np.clip(a @ b / (na * nb), -1.0, 1.0))))
    return err_R, min(e, 180.0 - e)


def pose_auc(errors: np.ndarray | list[float], thresholds=POSE_THRESHOLDS) -> list[float]:
    """Area under the recall-vs-error curve up to each threshold, divided by it (SuperGlue's).

    Failures are infinite errors: they lower the recall of every threshold."""
    e = np.sort(np.asarray(errors, np.float64).ravel())
    n = len(e)
    if n == 0:
        return [0.0 for _ in thresholds]
    recall = np.arange(1, n + 1) / n
    e = np.concatenate([[0.0], e])
    recall = np.concatenate([[0.0], recall])
    out = []
    for t in thresholds:
        k = int(np.searchsorted(e, t, side="left"))
        x = np.concatenate([e[:k], [t]])
        y = np.concatenate([recall[:k], [recall[k - 1]]])
        out.append(float(np.sum(np.diff(x) * (y[1:] + y[:-1]) / 2) / t))  # trapezoid rule
    return out


def match_precision(pts0: np.ndarray, pts1: np.ndarray, H: np.ndarray, t: float = 3.0) -> float:
    """Share of matches whose point 0, mapped by the true H, lands within t px of point 1."""
    if len(pts0) == 0:
        return 0.0
    err = np.linalg.norm(warp_points(H, pts0) - np.asarray(pts1, np.float64), axis=1)
    return float(np.mean(np.where(np.isfinite(err), err, np.inf) <= t))


# -- scoring one pair ---------------------------------------------------------------------------
def score_pose(
    pts0: np.ndarray,
    pts1: np.ndarray,
    K0: np.ndarray,
    K1: np.ndarray,
    T_gt: np.ndarray,
    conf: dict | None = None,
) -> dict:
    """The pair's record: matches, inliers, rotation / translation / pose error (inf: failed)."""
    rec: dict = {"matches": int(len(pts0))}
    est = estimate_pose(pts0, pts1, K0, K1, conf)
    if est is None:
        return rec | {"inliers": 0, "err_R": np.inf, "err_t": np.inf, "err": np.inf}
    R, t, inl = est
    err_R, err_t = pose_error(R, t, T_gt)
    return rec | {
        "inliers": int(inl.sum()),
        "err_R": err_R,
        "err_t": err_t,
        "err": max(err_R, err_t),
    }


def score_homography(
    pts0: np.ndarray,
    pts1: np.ndarray,
    H_gt: np.ndarray,
    size0: tuple[int, int],
    conf: dict | None = None,
) -> dict:
    """The pair's record: matches, inliers, mean corner error (inf: failed), MMA@3 of raw matches."""
    rec: dict = {"matches": int(len(pts0)), "mma3": match_precision(pts0, pts1, H_gt, 3.0)}
    est = ransac(pts0, pts1, "homography", conf)
    if est is None:
        return rec | {"inliers": 0, "corner_error": np.inf}
    H, inl = est
    return rec | {"inliers": int(inl.sum()), "corner_error": corner_error(H, H_gt, *size0)}


def score_fundamental(pts0: np.ndarray, pts1: np.ndarray, conf: dict | None = None) -> dict:
    """Fundamental-matrix inliers of the raw matches (no ground truth)."""
    est = ransac(pts0, pts1, "fundamental", conf)
    return {"matches": int(len(pts0)), "inliers": 0 if est is None else int(est[1].sum())}


def summarize_pose(recs: list[dict]) -> dict:
    errs = [r["err"] for r in recs]
    auc = pose_auc(errs)
    return {
        "pairs": len(recs),
        **{f"auc@{int(t)}": a for t, a in zip(POSE_THRESHOLDS, auc)},
        "failed": int(sum(not np.isfinite(e) for e in errs)),
        "rot_under_10": float(np.mean([r["err_R"] <= 10 for r in recs])) if recs else 0.0,
        "matches": float(np.mean([r["matches"] for r in recs])) if recs else 0.0,
        "inliers": float(np.mean([r["inliers"] for r in recs])) if recs else 0.0,
    }


def summarize_homography(recs: list[dict]) -> dict:
    ce = np.array([r["corner_error"] for r in recs], np.float64)
    return {
        "pairs": len(recs),
        **{
            f"acc@{int(t)}": float(np.mean(ce <= t)) if len(ce) else 0.0
            for t in HOMOGRAPHY_THRESHOLDS
        },
        "mma3": float(np.mean([r["mma3"] for r in recs])) if recs else 0.0,
        "matches": float(np.mean([r["matches"] for r in recs])) if recs else 0.0,
        "inliers": float(np.mean([r["inliers"] for r in recs])) if recs else 0.0,
    }
