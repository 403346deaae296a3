"""`rord match A B`: two images, matched as they are, in orthographic views (``--ortho-a``/
``--ortho-b`` homographies or ``--ortho auto`` from depth), or by an upright matcher behind the
rotation front-end (``--upright-matcher``). One report for the three (``common.report``): the
summary lines, ``--json``, ``--out`` (.npz) and ``--viz``. An option of another mode is an error.

Collections have their own commands: ``rord match-store`` (``rord.cli.store``) and ``rord
match-folder`` (``rord.cli.folder``)."""

from __future__ import annotations

import argparse
import time

import numpy as np

from rord.cli.common import (
    Outputs,
    PairReport,
    add_ensemble_args,
    add_model_args,
    add_viz_args,
    check_npz,
    check_outputs,
    extractor_report,
    get_ensemble_conf,
    get_extractor,
    match_summary,
    refuse,
    report,
    set_command,
    viz_conf,
)
from rord.errors import RordError
from rord.io.camera import check_depth_shape, read_camera, read_depth
from rord.io.homography import load_homography
from rord.io.images import image_header, read_image
from rord.ortho.rectify import rectify_rgbd
from rord.pipelines.pair import match_images, match_ortho
from rord.pipelines.rotation.frontend import (
    UPRIGHT_MATCHERS,
    UprightFrontEnd,
    load_upright_matcher,
    match_upright,
)
from rord.presets import DEFAULT_MODEL

ORTHO_SIZE = 400  # px, --ortho-size
ORTHO_AUTO = ("depth_a", "depth_b", "camera")
# what the upright matcher does not use: it describes the images itself, --model only estimates
UPRIGHT_UNUSED = ("weights", "multiscale", "max_edge", "keep_fraction", "ensemble_rule")


def match_mode(args: argparse.Namespace) -> str:
    """'plain', 'ortho' or 'upright' from the options given; an option of another mode is an
    error (one line, exit 2), checked before any work."""
    ortho = bool(args.ortho_a or args.ortho_b or args.ortho)
    if ortho and args.upright_matcher:
        raise RordError("--upright-matcher and --ortho-a/--ortho-b/--ortho: choose one")
    if args.ortho != "auto":
        refuse(args, ORTHO_AUTO, "applies only with --ortho auto (rectification from depth)")
    if not ortho:
        refuse(args, ("ortho_size",), "applies only with --ortho-a, --ortho-b or --ortho auto")
    if not args.upright_matcher:
        refuse(args, ("quarter_turns", "min_confidence"), "applies only with --upright-matcher")
        return "ortho" if ortho else "plain"
    refuse(args, UPRIGHT_UNUSED, "does not apply with --upright-matcher (it describes the images)")
    if args.quarter_turns:
        refuse(args, ("min_confidence",), "does not apply with --quarter-turns (no estimate)")
    return "upright"


def cmd_match(args: argparse.Namespace) -> int:
    mode = match_mode(args)
    ensemble = get_ensemble_conf(args) if mode != "upright" else None
    outputs = Outputs(args.json, args.out, args.viz, viz_conf(args))
    check_npz(args.out)
    inputs = (args.image0, args.image1, args.depth_a, args.depth_b, args.camera)
    check_outputs(args, inputs=inputs, json="json", viz="image", out="file")
    img0, img1 = read_image(args.image0), read_image(args.image1)
    if mode == "upright":
        r = upright_report(args, img0, img1)
    elif mode == "ortho":
        r = ortho_report(args, img0, img1, ensemble)
    else:
        res = match_images(
            img0, img1, get_extractor(args), geometry=args.geometry, threshold=args.threshold,
            ensemble_conf=ensemble,
        )  # fmt: skip
        r = extractor_report(res, args.model)
    r.data |= exif_orientations(args.image0, args.image1)
    report(r, outputs, img0, img1)
    return 0


def exif_orientations(*paths: str) -> dict:
    """The images' EXIF orientation tags, for the JSON: rord does not apply them (coordinates
    are in stored-pixel order, as COLMAP's), so a 6 or 8 means the viewer shows it turned."""
    tags = []
    for p in paths:
        h = image_header(p)
        tags.append(1 if h is None else h.orientation)
    return {"exif_orientation": tags}


def ortho_homographies(
    args: argparse.Namespace, img0: np.ndarray, img1: np.ndarray
) -> tuple[list, list[dict]]:
    """H for each image from --ortho-a/--ortho-b files or from depth (--ortho auto)."""
    Hs: list[np.ndarray | None] = [None, None]
    info: list[dict] = [{"source": "none"}, {"source": "none"}]
    for i, hfile in enumerate((args.ortho_a, args.ortho_b)):
        if hfile:
            Hs[i] = load_homography(hfile)
            info[i] = {"source": str(hfile)}
    if args.ortho == "auto":
        need = [i for i in (0, 1) if Hs[i] is None]
        depths = (args.depth_a, args.depth_b)
        if any(not depths[i] for i in need):
            raise RordError("--ortho auto needs --depth-a and --depth-b (16-bit depth images)")
        if not args.camera:
            raise RordError("--ortho auto needs --camera (file with fx fy cx cy [depth_scale])")
        cam = read_camera(args.camera)
        for i in need:
            img = (img0, img1)[i]
            depth = read_depth(depths[i])
            check_depth_shape(depth, img.shape, f"depth of image {'AB'[i]}")
            v = rectify_rgbd(img, depth, cam, "auto", size=_ortho_size(args))
            Hs[i] = v.H
            info[i] = {"source": "auto", **v.info}
    return Hs, info


def _ortho_size(args: argparse.Namespace) -> int:
    return ORTHO_SIZE if args.ortho_size is None else args.ortho_size


def ortho_report(
    args: argparse.Namespace, img0: np.ndarray, img1: np.ndarray, ensemble: dict
) -> PairReport:
    """``rord match A B --ortho-a HA.npy --ortho-b HB.npy`` (or ``--ortho auto`` from depth):
    matched in the views, reported in the original images; the picture shows both."""
    Hs, info = ortho_homographies(args, img0, img1)
    out = match_ortho(
        img0, img1, Hs[0], Hs[1], get_extractor(args), _ortho_size(args), args.geometry,
        args.threshold, ensemble,
    )  # fmt: skip
    mo = out["ortho"]["matches"]
    r = extractor_report(out["original"], args.model)
    r.lines.insert(
        0, f"orthographic views: {mo.num_inliers} {mo.geometry} inliers of {len(mo)} matches"
    )
    r.data["orthographic"] = {
        "homography0": out["H0"].tolist(),
        "homography1": out["H1"].tolist(),
        "size0": list(out["sizes"][0]),
        "size1": list(out["sizes"][1]),
        "homography_source": [info[0], info[1]],
        "num_matches": len(mo),
        "num_inliers": mo.num_inliers,
        "model": None if mo.geometry_model is None else np.asarray(mo.geometry_model).tolist(),
        "matches_inside_images": int(out["original"]["ortho_mask"].sum()),
    }
    m = r.matches
    r.title = (
        f"mapped back, original views: {m.num_inliers} {m.geometry} inliers of {len(m)} matches"
    )
    r.top = (
        out["views"][0],
        out["views"][1],
        mo,
        f"{args.model}, orthographic views: {mo.num_inliers} {mo.geometry} inliers "
        f"of {len(mo)} matches",
    )
    return r


def upright_report(args: argparse.Namespace, img0: np.ndarray, img1: np.ndarray) -> PairReport:
    """``rord match A B --upright-matcher NAME``: B turned upright by the estimated rotation (or
    the best quarter turn), matched, mapped back."""
    t0 = time.perf_counter()
    m = match_upright(
        img0, img1, upright_frontend(args), geometry=args.geometry, threshold=args.threshold
    )
    seconds = time.perf_counter() - t0
    info = m.info
    how = info["path"]
    if how in ("estimate", "checked-unturned"):
        how += f", confidence {info['confidence']:.2f}"
    line = f"rotation {info['rotation_deg']:.1f}° ({how}): {match_summary(m)}"
    data = {
        "matcher": f"{'quarter-turns' if args.quarter_turns else 'upright'}:{args.upright_matcher}",
        "rotation_deg": info["rotation_deg"],
        "path": info["path"],
        "estimate_deg": info.get("estimate_deg"),
        "confidence": info.get("confidence"),
        "quarter_turn_inliers": info.get("quarter_turn_inliers"),
        "checked_inliers": info.get("checked_inliers"),
        "image0": {"size": [img0.shape[1], img0.shape[0]]},
        "image1": {"size": [img1.shape[1], img1.shape[0]]},
        "points0": m.pts0.round(2).tolist(),
        "points1": m.pts1.round(2).tolist(),
        "inliers": m.inliers.tolist() if m.inliers is not None else [],
        "num_matches": len(m),
        "num_inliers": m.num_inliers,
        "geometry": m.geometry,
        m.geometry if m.geometry != "none" else "model": (
            np.asarray(m.geometry_model).tolist() if m.geometry_model is not None else None
        ),
        "seconds": round(seconds, 3),
    }
    title = f"{args.upright_matcher} @ {info['rotation_deg']:.0f}°: {m.num_inliers}/{len(m)}"
    return PairReport([line + f" [{args.upright_matcher}, {seconds:.2f} s]"], data, m, title)


def upright_frontend(args: argparse.Namespace) -> UprightFrontEnd:
    """The front-end the --upright-matcher flags describe (matcher, estimator, fallback); also
    ``rord match-store --upright-matcher``'s."""
    est_conf: dict = {"device": args.device}
    if args.model != DEFAULT_MODEL:
        est_conf["model"] = args.model
    if args.min_confidence is not None:
        est_conf["min_confidence"] = args.min_confidence
    matcher_conf: dict = {"device": est_conf["device"]}
    if args.max_keypoints is not None:
        matcher_conf["max_keypoints"] = args.max_keypoints
    matcher = load_upright_matcher(args.upright_matcher, matcher_conf)
    return UprightFrontEnd(matcher, {"estimate": est_conf}, always_quarter_turns=args.quarter_turns)


def add_upright_args(p: argparse.ArgumentParser | argparse._ArgumentGroup) -> None:
    """--upright-matcher, --quarter-turns, --min-confidence (``rord match``, ``match-store``)."""
    p.add_argument(
        "--upright-matcher",
        default=None,
        metavar="NAME",
        help=f"match with an upright matcher ({', '.join(UPRIGHT_MATCHERS)} …) behind rord's "
        "rotation front-end: image B is turned upright by the "
        "rotation --model estimates, matched, and mapped back",
    )
    p.add_argument(
        "--quarter-turns",
        action="store_true",
        help="with --upright-matcher: try all 4 quarter turns of B and keep the one with most "
        "inliers, instead of estimating the rotation (brute force, ~4x the matcher's time)",
    )
    p.add_argument(
        "--min-confidence",
        type=float,
        default=None,
        help="with --upright-matcher: below this vote margin (0-1, default 0.5) the rotation "
        "estimate is not trusted and the 4 quarter turns are tried",
    )


def add_verify_args(p: argparse.ArgumentParser | argparse._ArgumentGroup, geometry: str) -> None:
    """--geometry (``geometry`` its default) and --threshold."""
    p.add_argument(
        "--geometry",
        default=geometry,
        choices=["homography", "fundamental", "none"],
        help="verification: RANSAC homography, fundamental matrix, or none",
    )
    p.add_argument("--threshold", type=float, default=3.0, help="RANSAC inlier threshold (px)")


def register_cli(sub: argparse._SubParsersAction) -> None:
    m = sub.add_parser(
        "match",
        help="match two images (as they are, in orthographic views, or by an upright matcher)",
        description="Match two images and report the matches: a summary line, --json, --out "
        "(.npz arrays) and --viz, the same for the three ways of matching. Collections: "
        "`rord match-store` (a pair list of a feature store), `rord match-folder` (a folder "
        "end to end). An option that does not apply to the way chosen is an error.",
    )
    m.add_argument("image0", help="first image (A)")
    m.add_argument("image1", help="second image (B)")
    add_model_args(m)
    add_verify_args(m, "homography")
    add_ensemble_args(m)
    out = m.add_argument_group("outputs")
    out.add_argument("--json", default=None, help="write the result as JSON ('-': stdout)")
    out.add_argument(
        "--out",
        default=None,
        metavar="NPZ",
        help="write the matches as .npz arrays: points0, points1, inliers, geometry, model; "
        "keypoints0/1 and matches (index pairs) when the matcher has keypoint lists",
    )
    add_viz_args(out)
    o = m.add_argument_group("orthographic views", "match in rectified views of a plane")
    o.add_argument("--ortho-a", default=None, help="rectifying homography (.npy) of image A")
    o.add_argument("--ortho-b", default=None, help="rectifying homography (.npy) of image B")
    o.add_argument(
        "--ortho", default=None, choices=["auto"], help="rectify from depth (needs --depth-a/b)"
    )
    o.add_argument("--depth-a", default=None, help="16-bit depth registered to A (--ortho auto)")
    o.add_argument("--depth-b", default=None, help="16-bit depth registered to B (--ortho auto)")
    o.add_argument(
        "--camera", default=None, help="--ortho auto: camera file: fx fy cx cy [depth_scale]"
    )
    o.add_argument(
        "--ortho-size",
        type=int,
        default=None,
        help=f"size of the orthographic views (px; default {ORTHO_SIZE})",
    )
    add_upright_args(m.add_argument_group("rotation front-end"))
    set_command(m, cmd_match)
