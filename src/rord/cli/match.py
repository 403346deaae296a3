"""`rord match`: two images (as they are, in orthographic views, or rectified from depth), or the
pairs of a list from a feature store into an HDF5 match store."""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from rord.cli.common import (
    add_ensemble_args,
    add_model_args,
    get_ensemble_conf,
    get_extractor,
    report,
)
from rord.cli.extract import check_h5
from rord.conf import atomic_write_json
from rord.errors import RordError
from rord.io.camera import check_depth_shape, read_camera, read_depth
from rord.io.homography import load_homography
from rord.io.images import read_image, write_image
from rord.io.pairs import read_pairs
from rord.ortho.rectify import rectify_rgbd
from rord.pipelines.distributed import match_distributed
from rord.pipelines.pair import match_images, match_ortho
from rord.pipelines.store import match_conf, match_to_store, set_threads
from rord.pipelines.upright import UprightFrontEnd, load_upright_matcher, match_upright
from rord.pipelines.upright_store import match_upright_to_store
from rord.viz import draw_matches, stack_panels


def cmd_match(args: argparse.Namespace) -> int:
    if args.geometry is None:
        args.geometry = "fundamental" if args.pairs else "homography"
    if args.pairs:
        if args.upright_matcher:
            return match_store_upright(args)
        if args.images:
            raise RordError("--images is for --upright-matcher with --pairs (else --features)")
        return match_store(args)
    if args.image0 is None or args.image1 is None:
        raise RordError("give two images: rord match A.jpg B.jpg")
    ensemble = get_ensemble_conf(args)
    if args.ortho_a or args.ortho_b or args.ortho:
        return match_orthographic(args, ensemble)
    if args.upright_matcher:
        return match_upright_pair(args)
    if args.quarter_turns:
        raise RordError("--quarter-turns needs --upright-matcher")
    img0, img1 = read_image(args.image0), read_image(args.image1)
    ex = get_extractor(args)
    res = match_images(
        img0, img1, ex, geometry=args.geometry, threshold=args.threshold, ensemble_conf=ensemble
    )
    report(res, args, img0, img1)
    return 0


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
    if getattr(args, "ortho", None) == "auto":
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
            v = rectify_rgbd(img, depth, cam, "auto", size=args.ortho_size)
            Hs[i] = v.H
            info[i] = {"source": "auto", **v.info}
    if Hs[0] is None and Hs[1] is None:
        raise RordError("give --ortho-a/--ortho-b homography files, or --ortho auto with depth")
    return Hs, info


def match_orthographic(args: argparse.Namespace, ensemble: dict) -> int:
    """``rord match A B --ortho-a HA.npy --ortho-b HB.npy`` (or ``--ortho auto`` from depth)."""
    img0, img1 = read_image(args.image0), read_image(args.image1)
    Hs, info = ortho_homographies(args, img0, img1)
    ex = get_extractor(args)
    out = match_ortho(
        img0, img1, Hs[0], Hs[1], ex, args.ortho_size, args.geometry, args.threshold, ensemble
    )
    mo = out["ortho"]["matches"]
    print(f"orthographic views: {mo.num_inliers} {mo.geometry} inliers of {len(mo)} matches")
    extra = {
        "orthographic": {
            "homography0": out["H0"].tolist(),
            "homography1": out["H1"].tolist(),
            "size0": list(out["sizes"][0]),
            "size1": list(out["sizes"][1]),
            "homography_source": [info[0], info[1]],
            "num_matches": len(mo),
            "num_inliers": mo.num_inliers,
            "model": None if mo.model is None else np.asarray(mo.model).tolist(),
            "matches_inside_images": int(out["original"]["ortho_mask"].sum()),
        }
    }
    quiet = argparse.Namespace(**{**vars(args), "viz": None})
    report(out["original"], quiet, img0, img1, extra)
    if args.viz:
        m = out["original"]["matches"]
        top = draw_matches(
            out["views"][0],
            out["views"][1],
            mo.pts0,
            mo.pts1,
            mo.inliers,
            title=f"{args.model} orthographic: {mo.num_inliers}/{len(mo)} inliers",
        )
        bottom = draw_matches(
            img0,
            img1,
            m.pts0,
            m.pts1,
            m.inliers,
            title=f"original views: {m.num_inliers}/{len(m)} inliers",
        )
        write_image(args.viz, stack_panels(top, bottom))
        print(f"wrote {args.viz}")
    return 0


def match_upright_pair(args: argparse.Namespace) -> int:
    """``rord match A B --upright-matcher NAME``: one line of results, optional JSON / picture."""
    img0, img1 = read_image(args.image0), read_image(args.image1)
    t0 = time.perf_counter()
    m = match_upright(
        img0, img1, upright_frontend(args), geometry=args.geometry, threshold=args.threshold
    )
    seconds = time.perf_counter() - t0
    info = m.info
    how = info["path"]
    if how == "estimate":
        how += f", confidence {info['confidence']:.2f}"
    line = f"rotation {info['rotation_deg']:.1f}° ({how}): {len(m)} matches"
    if m.geometry != "none":
        line += f", {m.num_inliers} {m.geometry} inliers"
    if "verify" in info:
        line += f" ({info['verify']})"
    print(line + f" [{args.upright_matcher}, {seconds:.2f} s]")
    if args.json:
        data = {
            "matcher": f"{'quarter-turns' if args.quarter_turns else 'upright'}:"
            f"{args.upright_matcher}",
            "rotation_deg": info["rotation_deg"],
            "path": info["path"],
            "estimate_deg": info.get("estimate_deg"),
            "confidence": info.get("confidence"),
            "quarter_turn_inliers": info.get("quarter_turn_inliers"),
            "image0": {"size": [img0.shape[1], img0.shape[0]]},
            "image1": {"size": [img1.shape[1], img1.shape[0]]},
            "points0": m.pts0.round(2).tolist(),
            "points1": m.pts1.round(2).tolist(),
            "inliers": m.inliers.tolist() if m.inliers is not None else [],
            "num_matches": len(m),
            "num_inliers": m.num_inliers,
            "geometry": m.geometry,
            m.geometry if m.geometry != "none" else "model": (
                np.asarray(m.model).tolist() if m.model is not None else None
            ),
            "seconds": round(seconds, 3),
        }
        atomic_write_json(args.json, data)
        print(f"wrote {args.json}")
    if args.viz:
        title = f"{args.upright_matcher} @ {info['rotation_deg']:.0f}°: {m.num_inliers}/{len(m)}"
        write_image(args.viz, draw_matches(img0, img1, m.pts0, m.pts1, m.inliers, title=title))
        print(f"wrote {args.viz}")
    return 0


def upright_frontend(args: argparse.Namespace) -> UprightFrontEnd:
    """The front-end the --upright-matcher flags describe (matcher, estimator, fallback)."""
    est_conf: dict = {"device": args.device}
    if args.model != "rord-ce":
        est_conf["model"] = args.model
    if args.min_confidence is not None:
        est_conf["min_confidence"] = args.min_confidence
    matcher_conf: dict = {"device": est_conf["device"]}
    if args.max_keypoints is not None:
        matcher_conf["max_keypoints"] = args.max_keypoints
    matcher = load_upright_matcher(args.upright_matcher, matcher_conf)
    return UprightFrontEnd(matcher, {"estimate": est_conf}, always_quarter_turns=args.quarter_turns)


def match_store_upright(args: argparse.Namespace) -> int:
    """``rord match --pairs pairs.txt --images DIR --out matches.h5 --upright-matcher NAME``."""
    if not args.images:
        raise RordError("--upright-matcher with --pairs reads the images: give --images DIR")
    if args.features:
        raise RordError("--upright-matcher describes the images itself: drop --features")
    if args.scheduler is not None or args.workers is not None:
        raise RordError(
            "--upright-matcher store mode runs in one process (no --scheduler/--workers)"
        )
    out = check_h5(args.out, "--out")
    pairs = read_pairs(args.pairs)
    set_threads()
    res = match_upright_to_store(
        args.images,
        pairs,
        out,
        upright_frontend(args),
        args.geometry,
        args.threshold,
        show_progress=sys.stderr.isatty(),
    )
    rate = res["new"] / res["seconds"] if res["seconds"] > 0 and res["new"] else 0.0
    print(
        f"{out}: {res['new']} pair(s) matched ({rate:.2f} pairs/s; rotation from the estimate "
        f"{res['estimate']}, from quarter turns {res['quarter-turns']}), {res['skipped']} "
        "already there"
    )
    return 0


def match_store(args: argparse.Namespace) -> int:
    """``rord match --pairs pairs.txt --features features.h5 --out matches.h5``."""
    features = check_h5(args.features, "--features")
    out = check_h5(args.out, "--out")
    if out.resolve() == features.resolve():
        raise RordError("--out must differ from --features")
    pairs = read_pairs(args.pairs)
    conf = match_conf(
        {
            "geometry": args.geometry,
            "threshold": args.threshold,
            "keep_fraction": args.keep_fraction,
            "rule": args.ensemble_rule,
        }
    )
    t0 = time.perf_counter()
    if args.scheduler is not None or args.workers is not None:
        res = match_distributed(features, pairs, out, conf, args.scheduler, args.workers)
    else:
        set_threads()
        res = match_to_store(features, pairs, out, conf, show_progress=sys.stderr.isatty())
    rate = res["new"] / res["seconds"] if res["seconds"] > 0 and res["new"] else 0.0
    print(
        f"{out}: {res['new']} pair(s) matched ({rate:.1f} pairs/s), {res['skipped']} already "
        f"there, {time.perf_counter() - t0:.1f} s"
    )
    return 0


def register_cli(sub: argparse._SubParsersAction) -> None:
    m = sub.add_parser("match", help="match two images (or pairs from a feature store)")
    m.add_argument("image0", nargs="?")
    m.add_argument("image1", nargs="?")
    add_model_args(m)
    m.add_argument(
        "--geometry",
        default=None,
        choices=["homography", "fundamental", "none"],
        help="verification (default: homography for two images, fundamental with --pairs)",
    )
    m.add_argument("--threshold", type=float, default=3.0, help="RANSAC inlier threshold (px)")
    add_ensemble_args(m)
    m.add_argument("--viz", default=None, help="write a picture of the matches (PNG)")
    m.add_argument("--json", default=None, help="write the result as JSON")
    m.add_argument("--ortho-a", default=None, help="rectifying homography (.npy) of image A")
    m.add_argument("--ortho-b", default=None, help="rectifying homography (.npy) of image B")
    m.add_argument(
        "--ortho", default=None, choices=["auto"], help="rectify from depth (needs --depth-a/b)"
    )
    m.add_argument("--depth-a", default=None)
    m.add_argument("--depth-b", default=None)
    m.add_argument("--camera", default=None, help="camera file: fx fy cx cy [depth_scale]")
    m.add_argument(
        "--ortho-size", type=int, default=400, help="size of the orthographic views (px)"
    )
    m.add_argument(
        "--upright-matcher",
        default=None,
        metavar="NAME",
        help="match with an upright matcher (aliked+lightglue, disk+lightglue, xfeat+lighterglue, "
        "sift, xfeat …) behind rord's rotation front-end: image B is turned upright by the "
        "rotation --model estimates, matched, and mapped back",
    )
    m.add_argument(
        "--quarter-turns",
        action="store_true",
        help="with --upright-matcher: try all 4 quarter turns of B and keep the one with most "
        "inliers, instead of estimating the rotation (brute force, ~4x the matcher's time)",
    )
    m.add_argument(
        "--min-confidence",
        type=float,
        default=None,
        help="with --upright-matcher: below this vote margin (0-1, default 0.5) the rotation "
        "estimate is not trusted and the 4 quarter turns are tried",
    )
    m.add_argument("--pairs", default=None, help="pair list (store mode)")
    m.add_argument("--features", default=None, help="features.h5 (store mode)")
    m.add_argument(
        "--images",
        default=None,
        help="image folder the pair names are relative to (store mode with --upright-matcher)",
    )
    m.add_argument("--out", default=None, help="matches.h5 (store mode)")
    m.add_argument(
        "--scheduler", default=None, help="Dask scheduler address, or 'local' (store mode)"
    )
    m.add_argument("--workers", type=int, default=None)
    m.set_defaults(func=cmd_match)
