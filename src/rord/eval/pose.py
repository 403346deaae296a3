"""Relative pose on RGB-D / monocular sequences, the RoRD paper's DiverseView protocol.

N reference images, sampled evenly over the sequence, are each matched with M images spread
evenly across it; the relative pose (camera 0 → camera 1) is estimated from the matches — by
RGB-D registration when depth exists, else from the essential matrix — and compared with the
ground truth: rotation error ‖log(R̂ R_gtᵀ)‖_F / √2 in degrees, translation error (metres) or,
up to scale, the translation-direction error (degrees). Errors are averaged over pairs.

The sequences (DiverseView, TUM RGB-D, KITTI, slambook2) are read by ``rord.eval.sequences``.
All poses are T_world_cam.

``rotate180``: every second frame (odd index) is turned by 180°. Turning an image by 180° is
the same as turning its camera by 180° about the optical axis: the pose becomes
T_world_cam · diag(−1, −1, 1, 1) and the principal point moves to (W−1−cx, H−1−cy).
"""

from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

from rord.conf import atomic_write_bytes, atomic_write_json
from rord.errors import RordError
from rord.eval import report
from rord.eval.sequences import Frame, PoseSequence
from rord.eval.sources import FeatureSource
from rord.geometry.camera import lift, sample_depth
from rord.geometry.pose import (
    relative_pose_essential,
    rotation_error_deg,
    translation_direction_error_deg,
    translation_error,
)
from rord.io.camera import read_depth
from rord.io.images import read_image
from rord.matching import match_heads, verify
from rord.pipelines.rgbd import rigid_from_matches
from rord.progress import track

FLIP = np.diag([-1.0, -1.0, 1.0, 1.0])  # camera turned 180° about its optical axis


def protocol_pairs(n: int, num_ref: int = 10, num_db: int = 100) -> list[tuple[int, int]]:
    """N references and M images spread evenly over n frames; every (reference, other) pair."""
    if n < 2:
        raise RordError(f"a sequence needs at least 2 frames, got {n}")
    if num_ref < 1 or num_db < 1:
        raise RordError("--num-ref and --num-db must be at least 1")
    refs = np.unique(np.linspace(0, n - 1, min(num_ref, n)).round().astype(int))
    dbs = np.unique(np.linspace(0, n - 1, min(num_db, n)).round().astype(int))
    return [(int(r), int(d)) for r in refs for d in dbs if r != d]


def with_rotation(seq: PoseSequence) -> PoseSequence:
    """Every second frame (odd index) shown turned by 180°; poses follow (see module doc)."""
    frames = [replace(f, rotated=(i % 2 == 1)) for i, f in enumerate(seq.frames)]
    return replace(seq, frames=frames, name=seq.name)


def camera_pose(f: Frame) -> np.ndarray:
    """T_world_cam of the camera that sees the frame as shown (turned when rotated)."""
    return f.T_world_cam @ FLIP if f.rotated else f.T_world_cam


def intrinsics(K: np.ndarray, f: Frame, size: tuple[int, int]) -> np.ndarray:
    """K of the frame as shown: a 180° turn moves the principal point to (W−1−cx, H−1−cy)."""
    if not f.rotated:
        return K
    w, h = size
    K2 = K.copy()
    K2[0, 2] = w - 1 - K[0, 2]
    K2[1, 2] = h - 1 - K[1, 2]
    return K2


def relative_gt(f0: Frame, f1: Frame) -> np.ndarray:
    """T_cam1_cam0 (maps points from camera 0 to camera 1) from T_world_cam poses."""
    return np.linalg.inv(camera_pose(f1)) @ camera_pose(f0)


def _size(seq: PoseSequence, i: int) -> tuple[int, int]:
    if i not in seq.image_sizes:
        img = cv2.imread(str(seq.frames[i].image), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise RordError(f"cannot read image {seq.frames[i].image}")
        seq.image_sizes[i] = (img.shape[1], img.shape[0])
    return seq.image_sizes[i]


def _shown_image(f: Frame):
    def load():
        img = read_image(f.image)
        return np.ascontiguousarray(img[::-1, ::-1]) if f.rotated else img

    return load


def undistort(pts: np.ndarray, K: np.ndarray, dist: np.ndarray | None) -> np.ndarray:
    """Pixel positions as an ideal pinhole camera with the same K would see them."""
    if dist is None or len(pts) == 0:
        return np.asarray(pts, np.float64)
    p = cv2.undistortPoints(np.asarray(pts, np.float64).reshape(-1, 1, 2), K, dist, P=K)
    return p.reshape(-1, 2)


def _unturn(pts: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    w, h = size
    return np.stack([w - 1 - pts[:, 0], h - 1 - pts[:, 1]], 1) if len(pts) else pts


def ideal_points(seq: PoseSequence, i: int, pts: np.ndarray) -> np.ndarray:
    """Undistorted pixels in the frame as shown (distortion lives in the unturned sensor frame)."""
    f, size = seq.frames[i], _size(seq, i)
    if not f.rotated:
        return undistort(pts, seq.K, seq.dist)
    return _unturn(undistort(_unturn(np.asarray(pts, np.float64), size), seq.K, seq.dist), size)


def estimate_pair(
    seq: PoseSequence,
    i: int,
    j: int,
    source: FeatureSource,
    mode: str,
    match_conf: dict | None = None,
    threshold: float | None = None,
    prefilter: str = "none",
    prefilter_threshold: float = 3.0,
) -> dict:
    """Match frames i and j, estimate their relative pose, and score it against the truth.

    ``mode``: 'rgbd' (3D–3D registration, ``rord.pipelines.rgbd.rigid_from_matches``), 'pnp' (image 0's
    depth lifted to 3D, then PnP + RANSAC on image 1's pixels: robust to depth maps that are
    poorly registered to the colour image) or 'essential'. ``prefilter``: 'fundamental' runs a 2D
    RANSAC on the matches first (the RoRD flow filters in 2D before the 3D fit).
    """
    fi, fj = seq.frames[i], seq.frames[j]
    feats = [
        source.features(f.image, _key(seq, f), *((_shown_image(f), "rot180") if f.rotated else ()))
        for f in (fi, fj)
    ]
    m = match_heads(feats[0], feats[1], source.ensemble(match_conf))
    T_gt = relative_gt(fi, fj)
    rec: dict = {"i": i, "j": j, "rotated_pair": fi.rotated != fj.rotated, "matches": len(m)}
    rec["gt_rotation_deg"] = float(rotation_error_deg(T_gt[:3, :3], np.eye(3)))
    if prefilter != "none":
        v = verify(  # the protocol keeps every inlier (no minimum beyond the minimal sample)
            m, {"geometry": prefilter, "threshold": prefilter_threshold, "min_inliers": 0}
        )
        m = m.subset(v.inliers)
        rec["prefilter_inliers"] = len(m)
    try:
        if mode in ("rgbd", "pnp"):
            # registration runs in each sensor's own (unturned) frame, where the depth map and K
            # belong; the estimate is then expressed in the turned cameras like the truth
            p0 = _unturn(m.pts0.astype(np.float64), _size(seq, i)) if fi.rotated else m.pts0
            p1 = _unturn(m.pts1.astype(np.float64), _size(seq, j)) if fj.rotated else m.pts1
            if mode == "rgbd":
                kw = {} if threshold is None else {"inlier_threshold": threshold}  # metres
                d0, d1 = read_depth(fi.depth), read_depth(fj.depth)
                out = rigid_from_matches(p0, p1, d0, d1, seq.K, seq.depth_scale, **kw)
                T0, n_inl = out["T"], int(out["num_inliers"])
            else:
                T0, n_inl = pnp_from_matches(seq, i, p0, p1, threshold or 3.0)
            F0, F1 = (FLIP if fi.rotated else np.eye(4)), (FLIP if fj.rotated else np.eye(4))
            T = F1 @ T0 @ F0
            rec["inliers"] = n_inl
            rec["rotation_error"] = float(rotation_error_deg(T[:3, :3], T_gt[:3, :3]))
            rec["translation_error"] = float(translation_error(T[:3, 3], T_gt[:3, 3]))
        else:
            K0 = intrinsics(seq.K, fi, _size(seq, i))
            K1 = intrinsics(seq.K, fj, _size(seq, j))
            p0, p1 = ideal_points(seq, i, m.pts0), ideal_points(seq, j, m.pts1)
            kw = {} if threshold is None else {"threshold": threshold}  # pixels
            R, t, mask = relative_pose_essential(p0, p1, K0, K1, **kw)
            if R is None:
                raise RordError("essential matrix estimation failed")
            rec["inliers"] = int(np.sum(mask)) if mask is not None else None
            rec["rotation_error"] = float(rotation_error_deg(R, T_gt[:3, :3]))
            if np.linalg.norm(T_gt[:3, 3]) < 1e-9:
                rec["translation_error"] = None  # pure rotation: direction undefined
            else:
                rec["translation_error"] = float(
                    translation_direction_error_deg(np.ravel(t), T_gt[:3, 3])
                )
        rec["ok"] = True
    except RordError as e:
        rec["ok"] = False
        rec["error"] = str(e)
    return rec


def pnp_from_matches(
    seq: PoseSequence, i: int, pts0: np.ndarray, pts1: np.ndarray, threshold: float = 3.0
) -> tuple[np.ndarray, int]:
    """T (camera 0 → camera 1) from image 0's depth and image 1's pixels (unturned frames)."""
    f = seq.frames[i]
    z = sample_depth(
        np.where(read_depth(f.depth) > 0, read_depth(f.depth) / seq.depth_scale, np.nan), pts0
    )
    ok = np.isfinite(z)
    if ok.sum() < 6:
        raise RordError(f"too few matches with valid depth for PnP ({int(ok.sum())} < 6)")
    X = lift(pts0[ok], z[ok], seq.K)
    p1 = undistort(np.asarray(pts1, np.float64)[ok], seq.K, seq.dist)
    good, rvec, tvec, inl = cv2.solvePnPRansac(
        X, p1, seq.K, None, reprojectionError=threshold, iterationsCount=2000, confidence=0.999
    )
    if not good or inl is None or len(inl) < 6:
        raise RordError("PnP found no consistent pose")
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(rvec)[0]
    T[:3, 3] = tvec.ravel()
    return T, int(len(inl))


def _key(seq: PoseSequence, f: Frame) -> str:
    try:
        rel = f.image.resolve().relative_to(seq.root.resolve())
    except ValueError:
        rel = Path(f.image.name)
    return f"{seq.name}/{rel.as_posix()}"


def summarize(recs: list[dict], mode: str) -> dict:
    def stats(sel: list[dict]) -> dict:
        ok = [r for r in sel if r["ok"]]
        re = np.array([r["rotation_error"] for r in ok], np.float64)
        te = np.array([r["translation_error"] for r in ok if r["translation_error"] is not None])
        return {
            "pairs": len(sel),
            "failed": len(sel) - len(ok),
            "rotation_error_mean": float(re.mean()) if len(re) else None,
            "rotation_error_median": float(np.median(re)) if len(re) else None,
            "translation_error_mean": float(te.mean()) if len(te) else None,
            "translation_error_median": float(np.median(te)) if len(te) else None,
            # over all pairs, a failure counts as wrong
            "rotation_within_5deg": float(np.sum(re <= 5.0) / len(sel)) if sel else None,
            "mean_matches": float(np.mean([r["matches"] for r in sel])) if sel else None,
        }

    out = stats(recs)
    out["translation_unit"] = "deg" if mode == "essential" else "m"
    hard = [r for r in recs if r["rotated_pair"]]
    if hard:
        out["rotated_pairs"] = stats(hard)
        out["plain_pairs"] = stats([r for r in recs if not r["rotated_pair"]])
    return out


def evaluate_sequence(
    seq: PoseSequence,
    source: FeatureSource,
    mode: str = "auto",
    num_ref: int = 10,
    num_db: int = 100,
    rotate180: bool = False,
    match_conf: dict | None = None,
    threshold: float | None = None,
    prefilter: str = "auto",
    prefilter_threshold: float = 3.0,
    progress: bool = False,
) -> dict:
    """The protocol on one sequence for one method: per-pair records and their summary.

    Pairs: N references × M images spread evenly (``protocol_pairs``), or the sequence's own
    pair list (DiverseView CSV). Mode 'auto': 'rgbd' with depth, else 'essential'.
    """
    if mode == "auto":
        mode = "rgbd" if seq.has_depth else "essential"
    if mode not in ("rgbd", "pnp", "essential"):
        raise RordError(f"unknown pose mode '{mode}' (rgbd, pnp or essential)")
    if mode in ("rgbd", "pnp") and not seq.has_depth:
        raise RordError(f"{seq.name}: --mode {mode} needs depth maps and a depth scale")
    if prefilter == "auto":
        prefilter = "none" if mode == "essential" else "fundamental"
    if rotate180:
        seq = with_rotation(seq)
    pairs = seq.pairs if seq.pairs is not None else protocol_pairs(len(seq.frames), num_ref, num_db)
    t0 = time.perf_counter()
    recs = [
        estimate_pair(
            seq, i, j, source, mode, match_conf, threshold, prefilter, prefilter_threshold
        )
        for i, j in track(pairs, f"pose {seq.name} {source.label}", "pairs", progress)
    ]
    return {
        "sequence": seq.name, "format": seq.fmt, "method": source.label, "backend": source.backend,
        "mode": mode, "rotate180": rotate180, "num_ref": num_ref, "num_db": num_db,
        "prefilter": prefilter,
        "summary": summarize(recs, mode), "seconds": round(time.perf_counter() - t0, 2),
        "pairs": recs,
    }  # fmt: skip


def write_outputs(rows: list[dict], out: str | Path) -> dict[str, str]:
    """pose_results.json and pose_results.md (``rord.eval.report.pose_markdown``)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    files = {"json": str(out / "pose_results.json"), "markdown": str(out / "pose_results.md")}
    atomic_write_json(files["json"], rows)
    atomic_write_bytes(files["markdown"], report.pose_markdown(rows).encode())
    return files
