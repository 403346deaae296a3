"""RGB-D registration and relative pose: matched keypoints + depth → rigid transform.

The RoRD demo registers two RGB-D frames from feature matches (optionally found in orthographic
views) lifted to 3D with the depth maps. Here the 3D–3D correspondences go through RANSAC with
a closed-form Kabsch/Umeyama fit (outliers are common: a single wrong match would bias a plain
least-squares fit), then optional point-to-plane ICP on the full clouds. All in numpy/scipy:
Open3D does not install from pip alone on this platform (needs system libusb).

Conventions: T (4×4) maps points of camera 0 into camera 1 (X1 = R X0 + t); pixels x right,
y down; depth raw / depth_scale = metres.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from rord.errors import RordError
from rord.ortho import (
    DEFAULT_MAX_DEPTH,
    as_intrinsics,
    backproject,
    check_depth_shape,
    depth_to_metres,
)
from rord.utils import merge_conf

# -- pose errors -----------------------------------------------------------------------------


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


def to_matrix(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.ravel(t)
    return T


# -- rigid fits ------------------------------------------------------------------------------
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


# -- ICP -------------------------------------------------------------------------------------
def depth_normals(points_img: np.ndarray, step: int = 2) -> np.ndarray:
    """Normals of an organised H×W×3 cloud from central differences ``step`` pixels apart.

    A step of a few pixels keeps depth quantisation from dominating the normal (NaN where
    undefined, e.g. next to holes).
    """
    k = max(int(step), 1)
    dx = np.full_like(points_img, np.nan)
    dy = np.full_like(points_img, np.nan)
    dx[:, k:-k] = points_img[:, 2 * k :] - points_img[:, : -2 * k]
    dy[k:-k] = points_img[2 * k :] - points_img[: -2 * k]
    n = np.cross(dx, dy)
    ln = np.linalg.norm(n, axis=-1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        n = n / ln
    n[~np.isfinite(n).all(-1)] = np.nan
    return n


def organised_cloud(depth_m: np.ndarray, K: np.ndarray) -> np.ndarray:
    h, w = depth_m.shape
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    return np.stack(
        [(xs - K[0, 2]) * depth_m / K[0, 0], (ys - K[1, 2]) * depth_m / K[1, 1], depth_m], -1
    )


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
    from scipy.spatial import cKDTree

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


# -- registration from matches ---------------------------------------------------------------
REGISTER_CONF: dict[str, Any] = {
    "max_depth": DEFAULT_MAX_DEPTH,  # metres; farther depth is ignored
    "inlier_threshold": 0.05,  # metres, 3D RANSAC
    "ransac_iterations": 5000,
    "confidence": 0.999,
    "min_matches": 6,  # correspondences with valid depth needed at all
    "edge_threshold": 0.1,  # metres: skip keypoints on depth discontinuities (3×3 range)
    "seed": 0,
    "icp": False,
    "icp_max_distance": 0.05,
    "icp_iterations": 30,
    "icp_stride": 4,
    "geometry": "none",  # 2D pre-filter: none | fundamental | homography
    "threshold": 3.0,  # px, for the 2D pre-filter
    "keep_fraction": 0.5,
    "homographies": None,  # (H0, H1): match in orthographic views (RoRD demo flow)
    "ortho_size": 400,
    "ply": None,
    "viz": None,
}


def sample_depth(
    depth_m: np.ndarray, pts: np.ndarray, edge_threshold: float | None = None
) -> np.ndarray:
    """Depth at the nearest pixel of each point (NaN outside, invalid or on a depth edge)."""
    h, w = depth_m.shape
    pts = np.asarray(pts, np.float64).reshape(-1, 2)
    z = np.full(len(pts), np.nan)
    fin = np.isfinite(pts).all(1)
    u = np.full(len(pts), -1)
    v = np.full(len(pts), -1)
    u[fin] = np.round(pts[fin, 0]).astype(int)
    v[fin] = np.round(pts[fin, 1]).astype(int)
    ok = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    z[ok] = depth_m[v[ok], u[ok]]
    if edge_threshold is not None:
        pad = np.pad(depth_m, 1, constant_values=np.nan)
        win = np.stack(
            [pad[v[ok] + 1 + dy, u[ok] + 1 + dx] for dy in (-1, 0, 1) for dx in (-1, 0, 1)]
        )
        spread = np.fmax.reduce(win, 0) - np.fmin.reduce(win, 0)  # fmax/fmin skip NaN
        zz = z[ok]
        zz[~(spread <= edge_threshold)] = np.nan
        z[ok] = zz
    return z


def lift(pts: np.ndarray, z: np.ndarray, K: np.ndarray) -> np.ndarray:
    pts = np.asarray(pts, np.float64).reshape(-1, 2)
    return np.c_[(pts[:, 0] - K[0, 2]) * z / K[0, 0], (pts[:, 1] - K[1, 2]) * z / K[1, 1], z]


def _prepare_depth(
    depth: np.ndarray, depth_scale: float, max_depth: float, name: str
) -> np.ndarray:
    d = np.asarray(depth)
    if d.ndim != 2:
        raise RordError(f"{name} must be a single-channel H×W array, got shape {d.shape}")
    z = depth_to_metres(d, depth_scale, max_depth)
    if not np.isfinite(z).any():
        raise RordError(f"{name} has no valid pixels (all zero, NaN or beyond {max_depth:g} m)")
    return z


def rigid_from_matches(
    pts0: np.ndarray,
    pts1: np.ndarray,
    depth0: np.ndarray,
    depth1: np.ndarray,
    K: Any,
    depth_scale: float = 1000.0,
    conf: dict | None = None,
    **kwargs: Any,
) -> dict:
    """Rigid transform (camera 0 → camera 1) from 2D matches and the two depth maps.

    Returns T, R, t, inliers (mask over the input matches), num_inliers, residual_rmse (m, over the
    3D inliers), valid (matches with usable depth), points0/points1 (3D, NaN where invalid).
    Options are REGISTER_CONF's keys, as ``conf`` or keyword arguments.
    """
    conf = merge_conf(REGISTER_CONF, {**(conf or {}), **kwargs})
    K = as_intrinsics(K)
    pts0 = np.asarray(pts0, np.float64).reshape(-1, 2)
    pts1 = np.asarray(pts1, np.float64).reshape(-1, 2)
    if len(pts0) != len(pts1):
        raise RordError(f"match arrays differ in length ({len(pts0)} vs {len(pts1)})")
    z0 = _prepare_depth(depth0, depth_scale, conf["max_depth"], "depth 0")
    z1 = _prepare_depth(depth1, depth_scale, conf["max_depth"], "depth 1")
    a = sample_depth(z0, pts0, conf["edge_threshold"])
    b = sample_depth(z1, pts1, conf["edge_threshold"])
    X0, X1 = lift(pts0, a, K), lift(pts1, b, K)
    valid = np.isfinite(X0).all(1) & np.isfinite(X1).all(1)
    nv = int(valid.sum())
    if nv < max(3, conf["min_matches"]):
        raise RordError(
            f"too few matches with valid depth for a rigid transform ({nv} of {len(pts0)}; "
            f"need {max(3, conf['min_matches'])})"
        )
    R, t, inl_v = ransac_rigid(
        X0[valid],
        X1[valid],
        conf["inlier_threshold"],
        conf["ransac_iterations"],
        conf["confidence"],
        conf["seed"],
    )
    inliers = np.zeros(len(pts0), bool)
    inliers[np.flatnonzero(valid)[inl_v]] = True
    res = np.linalg.norm(X0[inliers] @ R.T + t - X1[inliers], axis=1)
    return {
        "T": to_matrix(R, t),
        "R": R,
        "t": t,
        "inliers": inliers,
        "num_inliers": int(inliers.sum()),
        "num_valid": nv,
        "valid": valid,
        "residual_rmse": float(np.sqrt(np.mean(res**2))),
        "points0": X0,
        "points1": X1,
    }


def _cloud(depth_m: np.ndarray, rgb: np.ndarray | None, K: np.ndarray, stride: int):
    pts, uv = backproject(depth_m, K, stride=stride)
    cols = None
    if rgb is not None:
        cols = rgb[uv[:, 1].astype(int), uv[:, 0].astype(int)]
    return pts, cols, uv


def write_ply(path: str | Path, points: np.ndarray, colors: np.ndarray | None = None) -> None:
    """Binary little-endian PLY (x, y, z float32 [+ red, green, blue uchar]), written atomically."""
    from rord.utils import atomic_write_bytes

    pts = np.asarray(points, np.float32).reshape(-1, 3)
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if colors is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    arr = np.zeros(len(pts), dtype=fields)
    arr["x"], arr["y"], arr["z"] = pts.T
    if colors is not None:
        c = np.asarray(colors, np.uint8).reshape(-1, 3)
        arr["red"], arr["green"], arr["blue"] = c.T
    props = "".join(f"property {'float' if t == '<f4' else 'uchar'} {n}\n" for n, t in fields)
    header = f"ply\nformat binary_little_endian 1.0\nelement vertex {len(pts)}\n{props}end_header\n"
    atomic_write_bytes(path, header.encode() + arr.tobytes())


def register_rgbd(
    rgb0: np.ndarray,
    depth0: np.ndarray,
    rgb1: np.ndarray,
    depth1: np.ndarray,
    K: Any,
    depth_scale: float,
    extractor: Any,
    conf: dict | None = None,
) -> dict:
    """Register two RGB-D frames: match features, lift to 3D, RANSAC + Kabsch, optional ICP.

    Returns rigid_from_matches' dict plus "matches" (2D, rord.matching.Matches), "match_result"
    (the pipeline result), "icp" (when run) and the paths written ("ply", "viz").
    """
    from rord.pipeline import match_images

    conf = merge_conf(REGISTER_CONF, conf)
    K = as_intrinsics(K)
    for d, img, name in ((depth0, rgb0, "depth 0"), (depth1, rgb1, "depth 1")):
        check_depth_shape(np.asarray(d), np.asarray(img).shape, name)
    if conf["homographies"] is not None:
        from rord.ortho import match_ortho

        H0, H1 = conf["homographies"]
        mo = match_ortho(
            rgb0,
            rgb1,
            H0,
            H1,
            extractor,
            conf["ortho_size"],
            conf["geometry"],
            conf["threshold"],
            conf["keep_fraction"],
        )
        res = mo["original"]
    else:
        res = match_images(
            rgb0,
            rgb1,
            extractor,
            geometry=conf["geometry"],
            threshold=conf["threshold"],
            ensemble_conf={"keep_fraction": conf["keep_fraction"]},
        )
    m = res["matches"]
    keep = (
        m.inliers if conf["geometry"] != "none" and m.inliers is not None else np.ones(len(m), bool)
    )
    if m.geometry != "none" and m.model is None:
        keep = np.ones(len(m), bool)  # the 2D pre-filter failed; let 3D RANSAC decide
    if keep.sum() < 3:
        raise RordError(f"too few matches for a rigid transform ({int(keep.sum())} < 3)")
    out = rigid_from_matches(m.pts0[keep], m.pts1[keep], depth0, depth1, K, depth_scale, conf)
    inl = np.zeros(len(m), bool)
    inl[np.flatnonzero(keep)[out["inliers"]]] = True
    out["match_inliers"] = inl
    out["matches"] = m
    out["match_result"] = res
    z0 = depth_to_metres(np.asarray(depth0), depth_scale, conf["max_depth"])
    z1 = depth_to_metres(np.asarray(depth1), depth_scale, conf["max_depth"])
    if conf["icp"]:
        org1 = organised_cloud(z1, K)
        nrm = depth_normals(org1)
        s = conf["icp_stride"]
        src, _ = backproject(z0, K, stride=s)
        dst = org1[::s, ::s].reshape(-1, 3)
        dn = nrm[::s, ::s].reshape(-1, 3)
        good = np.isfinite(dst).all(1) & np.isfinite(dn).all(1)
        dst, dn = dst[good], dn[good]
        dn = np.where((np.einsum("ij,ij->i", dn, dst) > 0)[:, None], -dn, dn)  # face the camera
        if len(src) < 6 or len(dst) < 6:
            raise RordError("too few valid depth pixels for ICP")
        icp = icp_point_to_plane(
            src, dst, dn, out["T"], conf["icp_max_distance"], conf["icp_iterations"]
        )
        out["T_ransac"] = out["T"]
        out["T"], out["R"], out["t"] = icp["T"], icp["T"][:3, :3], icp["T"][:3, 3]
        X0, X1 = out["points0"], out["points1"]
        r = np.linalg.norm(X0[out["inliers"]] @ out["R"].T + out["t"] - X1[out["inliers"]], axis=1)
        out["residual_rmse_icp"] = float(np.sqrt(np.mean(r**2)))
        out["icp"] = {"fitness": icp["fitness"], "rmse": icp["rmse"]}
    if conf["ply"]:
        p0, c0, _ = _cloud(z0, np.asarray(rgb0), K, 2)
        p1, c1, _ = _cloud(z1, np.asarray(rgb1), K, 2)
        p0 = p0 @ out["T"][:3, :3].T + out["T"][:3, 3]
        write_ply(conf["ply"], np.r_[p0, p1], np.r_[c0, c1])
        out["ply"] = str(conf["ply"])
    if conf["viz"]:
        from rord.image_io import write_image
        from rord.viz import draw_matches

        sel = keep
        pic = draw_matches(
            rgb0,
            rgb1,
            m.pts0[sel],
            m.pts1[sel],
            out["inliers"],
            title=f"{out['num_inliers']}/{int(sel.sum())} 3D inliers, "
            f"RMSE {out['residual_rmse'] * 100:.1f} cm",
        )
        write_image(conf["viz"], pic)
        out["viz"] = str(conf["viz"])
    return out


# -- relative pose from the essential matrix -------------------------------------------------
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


# -- command line ----------------------------------------------------------------------------
def cmd_register(args) -> int:
    from rord.cli import get_extractor
    from rord.image_io import read_image
    from rord.ortho import load_homography, read_camera, read_depth
    from rord.utils import atomic_write_json

    cam = read_camera(args.camera)
    rgb0, rgb1 = read_image(args.rgb1), read_image(args.rgb2)
    d0, d1 = read_depth(args.depth1), read_depth(args.depth2)
    check_depth_shape(d0, rgb0.shape, f"depth {args.depth1}")
    check_depth_shape(d1, rgb1.shape, f"depth {args.depth2}")
    conf = {
        "icp": args.icp,
        "ply": args.ply,
        "viz": args.viz,
        "inlier_threshold": args.inlier_threshold,
        "max_depth": args.max_depth,
        "geometry": args.geometry,
        "ortho_size": args.ortho_size,
    }
    if args.ortho_a or args.ortho_b:
        conf["homographies"] = (
            load_homography(args.ortho_a) if args.ortho_a else None,
            load_homography(args.ortho_b) if args.ortho_b else None,
        )
    out = register_rgbd(rgb0, d0, rgb1, d1, cam.K, cam.depth_scale, get_extractor(args), conf)
    np.set_printoptions(precision=5, suppress=True)
    print("transform (maps camera-1 points into camera 2):")
    print(out["T"])
    print(
        f"{len(out['matches'])} matches, {out['num_valid']} with valid depth, "
        f"{out['num_inliers']} 3D inliers; 3D inlier residual RMSE {out['residual_rmse']:.4f} m"
    )
    if "icp" in out:
        print(
            f"ICP: fitness {out['icp']['fitness']:.3f}, point-to-plane RMSE {out['icp']['rmse']:.4f} m, "
            f"match residual after ICP {out['residual_rmse_icp']:.4f} m"
        )
    for key in ("ply", "viz"):
        if key in out:
            print(f"wrote {out[key]}")
    if args.json:
        data = {
            "model": args.model,
            "transform": out["T"].tolist(),
            "num_matches": len(out["matches"]),
            "num_valid_depth": out["num_valid"],
            "num_inliers": out["num_inliers"],
            "residual_rmse_m": out["residual_rmse"],
            "inlier_threshold_m": args.inlier_threshold,
            "inliers": out["match_inliers"].tolist(),
            "pts0": out["matches"].pts0.round(2).tolist(),
            "pts1": out["matches"].pts1.round(2).tolist(),
        }
        if "icp" in out:
            data |= {
                "transform_ransac": out["T_ransac"].tolist(),
                "icp": out["icp"],
                "residual_rmse_icp_m": out["residual_rmse_icp"],
            }
        atomic_write_json(args.json, data)
        print(f"wrote {args.json}")
    return 0


def register_cli(subparsers) -> None:
    """Add ``rord register`` (and ``rord ortho`` unless rord.cli loads rord.ortho itself)."""
    from rord.cli import PLUGIN_MODULES, _model_args

    r = subparsers.add_parser(
        "register", help="register two RGB-D frames (3D transform from matches)"
    )
    r.add_argument("--rgb1", required=True)
    r.add_argument("--depth1", required=True, help="16-bit depth registered to --rgb1")
    r.add_argument("--rgb2", required=True)
    r.add_argument("--depth2", required=True)
    r.add_argument("--camera", required=True, help="camera file: fx fy cx cy [depth_scale]")
    _model_args(r)
    r.add_argument("--icp", action="store_true", help="refine with point-to-plane ICP")
    r.add_argument("--ply", default=None, help="write both clouds, registered, as PLY")
    r.add_argument("--viz", default=None, help="write a picture of the matches (PNG)")
    r.add_argument("--json", default=None, help="write the result as JSON")
    r.add_argument("--inlier-threshold", type=float, default=0.05, help="3D RANSAC threshold (m)")
    r.add_argument(
        "--max-depth", type=float, default=DEFAULT_MAX_DEPTH, help="ignore depth beyond (m)"
    )
    r.add_argument(
        "--geometry",
        default="none",
        choices=["none", "fundamental", "homography"],
        help="2D pre-filter of the matches before 3D RANSAC",
    )
    r.add_argument(
        "--ortho-a", default=None, help="match in orthographic views: homography of rgb1"
    )
    r.add_argument("--ortho-b", default=None, help="homography of rgb2 (.npy)")
    r.add_argument("--ortho-size", type=int, default=400)
    r.set_defaults(func=cmd_register)
    if "rord.ortho" not in PLUGIN_MODULES:
        from rord.ortho import register_cli as ortho_cli

        ortho_cli(subparsers)


if __name__ == "__main__":  # pragma: no cover
    from rord.cli import main

    sys.exit(main(["register", *sys.argv[1:]]))
