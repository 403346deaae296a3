"""RGB-D registration: matched keypoints + depth → the rigid transform between two frames.

The RoRD demo registers two RGB-D frames from feature matches (optionally found in orthographic
views) lifted to 3D with the depth maps; the 3D–3D correspondences go through RANSAC with a
closed-form Kabsch fit, then optional point-to-plane ICP on the full clouds (``rord.geometry``).
Conventions: T (4×4) maps points of camera 0 into camera 1 (X1 = R X0 + t); pixels x right,
y down; depth raw / depth_scale = metres.

Every result carries its support (3D inliers, inlier ratio among the matches with valid depth,
RMS residual of the inliers) and a warning when the support is below ``REGISTER_CONF``'s
``min_inliers`` / ``min_inlier_ratio`` / ``max_residual`` (``support``): a transform from a
handful of inliers is often a wrong one that happens to fit them.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from rord.conf import merge_conf
from rord.errors import RordError
from rord.geometry.camera import (
    backproject,
    check_intrinsics,
    depth_normals,
    lift,
    organised_cloud,
    sample_depth,
)
from rord.geometry.rigid import icp_point_to_plane, ransac_rigid, to_matrix
from rord.io.camera import DEFAULT_MAX_DEPTH, check_depth_shape, depth_to_metres
from rord.io.images import write_image
from rord.io.ply import write_ply
from rord.matching.ensemble import ENSEMBLE_CONF
from rord.pipelines.pair import match_images, match_ortho
from rord.viz import VIZ_CONF, draw_matches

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
    "ensemble": dict(ENSEMBLE_CONF),  # the correspondence ensemble (rule, keep_fraction, ...)
    "homographies": None,  # (H0, H1): match in orthographic views (RoRD demo flow)
    "ortho_size": 400,
    "ply": None,
    "viz": None,
    "viz_options": dict(VIZ_CONF),  # rord.viz.draw_matches options
    # weak support → a warning (the transform may be wrong), see ``support``
    "min_inliers": 20,  # 3D inliers at least
    "min_inlier_ratio": 0.3,  # 3D inliers / matches with valid depth, at least
    "max_residual": None,  # RMS residual of the inliers at most (m); None = 0.6 × inlier_threshold
}
RESIDUAL_FACTOR = 0.6  # inliers spread evenly in the threshold ball have RMS ≈ 0.77 × threshold


def support(
    num_inliers: int, num_valid: int, residual_rmse: float, conf: dict | None = None
) -> dict:
    """How well the matches support a rigid transform, and a warning when it is weak.

    Returns {"num_inliers", "num_valid_depth", "inlier_ratio", "residual_rmse_m", "thresholds",
    "warning"}; warning is None, or one sentence naming each failed threshold.
    """
    conf = merge_conf(REGISTER_CONF, conf)
    max_res = conf["max_residual"]
    if max_res is None:
        max_res = RESIDUAL_FACTOR * conf["inlier_threshold"]
    ratio = num_inliers / num_valid if num_valid else 0.0
    weak = []
    if num_inliers < conf["min_inliers"]:
        weak.append(f"{num_inliers} 3D inliers < {conf['min_inliers']}")
    if ratio < conf["min_inlier_ratio"]:
        weak.append(f"inlier ratio {ratio:.2f} < {conf['min_inlier_ratio']:g}")
    if not residual_rmse <= max_res:  # NaN counts as weak
        weak.append(f"RMS residual {residual_rmse * 100:.1f} cm > {max_res * 100:.1f} cm")
    warning = None
    if weak:
        warning = (
            f"weak support ({', '.join(weak)}): the transform may be wrong; try orthographic "
            "views (--ortho-a/--ortho-b), another --model, or check the depth maps"
        )
    return {
        "num_inliers": int(num_inliers),
        "num_valid_depth": int(num_valid),
        "inlier_ratio": round(float(ratio), 4),
        "residual_rmse_m": float(residual_rmse),
        "thresholds": {
            "min_inliers": int(conf["min_inliers"]),
            "min_inlier_ratio": float(conf["min_inlier_ratio"]),
            "max_residual_m": float(max_res),
        },
        "warning": warning,
    }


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
    3D inliers), valid (matches with usable depth), points0/points1 (3D, NaN where invalid),
    support (``support``: inliers, inlier ratio, residual, thresholds) and warning (None, or why
    the support is weak). Options are REGISTER_CONF's keys, as ``conf`` or keyword arguments.
    """
    conf = merge_conf(REGISTER_CONF, {**(conf or {}), **kwargs})
    K = check_intrinsics(K, np.asarray(depth0).shape)  # a focal length of 1e-300 would overflow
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
    rmse = float(np.sqrt(np.mean(res**2))) if len(res) else float("nan")
    sup = support(int(inliers.sum()), nv, rmse, conf)
    return {
        "T": to_matrix(R, t),
        "R": R,
        "t": t,
        "inliers": inliers,
        "num_inliers": int(inliers.sum()),
        "num_valid": nv,
        "valid": valid,
        "residual_rmse": rmse,
        "points0": X0,
        "points1": X1,
        "support": sup,
        "warning": sup["warning"],
    }


def _cloud(depth_m: np.ndarray, rgb: np.ndarray | None, K: np.ndarray, stride: int):
    pts, uv = backproject(depth_m, K, stride=stride)
    cols = None
    if rgb is not None:
        cols = rgb[uv[:, 1].astype(int), uv[:, 0].astype(int)]
    return pts, cols, uv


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
    conf = merge_conf(REGISTER_CONF, conf)
    K = check_intrinsics(K, np.asarray(rgb0).shape)
    for d, img, name in ((depth0, rgb0, "depth 0"), (depth1, rgb1, "depth 1")):
        check_depth_shape(np.asarray(d), np.asarray(img).shape, name)
    if conf["homographies"] is not None:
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
            conf["ensemble"],
        )
        res = mo["original"]
    else:
        res = match_images(
            rgb0,
            rgb1,
            extractor,
            geometry=conf["geometry"],
            threshold=conf["threshold"],
            ensemble_conf=conf["ensemble"],
        )
    m = res["matches"]
    keep = (
        m.inliers if conf["geometry"] != "none" and m.inliers is not None else np.ones(len(m), bool)
    )
    if m.geometry != "none" and m.geometry_model is None:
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
        sup = out["support"]
        title = (
            f"{sup['num_inliers']} 3D inliers of {sup['num_valid_depth']} matches with depth "
            f"({sup['inlier_ratio']:.0%}), RMS residual {sup['residual_rmse_m'] * 100:.1f} cm"
        )
        pic = draw_matches(
            rgb0,
            rgb1,
            m.pts0[keep],
            m.pts1[keep],
            out["inliers"],
            title=title + (" - WEAK SUPPORT" if sup["warning"] else ""),
            **conf["viz_options"],
        )
        write_image(conf["viz"], pic)
        out["viz"] = str(conf["viz"])
    return out
