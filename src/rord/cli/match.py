"""`rord match`: two images (as they are, in orthographic views, or rectified from depth), or the
pairs of a list from a feature store into an HDF5 match store."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from rord.cli.common import (
    add_ensemble_args,
    add_model_args,
    add_viz_args,
    check_outputs,
    get_ensemble_conf,
    get_extractor,
    human_out,
    report,
    viz_conf,
)
from rord.cli.extract import check_h5, extract_store, report_failures
from rord.conf import atomic_write_json
from rord.errors import RordError
from rord.io.camera import check_depth_shape, read_camera, read_depth
from rord.io.h5store import FeatureStore
from rord.io.homography import load_homography
from rord.io.images import image_header, read_image, write_image
from rord.io.pairs import read_pairs, read_positions, write_pairs
from rord.ortho.rectify import rectify_rgbd
from rord.pipelines.pair import match_images, match_ortho
from rord.pipelines.pairs import by_radius, exhaustive, sequential
from rord.pipelines.rotation.frontend import (
    UPRIGHT_MATCHERS,
    UprightFrontEnd,
    load_upright_matcher,
    match_upright,
)
from rord.pipelines.stores.distributed import match_distributed
from rord.pipelines.stores.match import match_conf, match_to_store, set_threads
from rord.pipelines.stores.upright import match_upright_to_store
from rord.presets import DEFAULT_MODEL
from rord.viz import draw_matches, fit_size, stack_panels


def cmd_match(args: argparse.Namespace) -> int:
    if args.geometry is None:
        args.geometry = "fundamental" if args.pairs or args.images else "homography"
    if args.upright_matcher and args.pairs:
        return match_store_upright(args)
    if args.images:
        if args.upright_matcher:
            raise RordError(
                "--upright-matcher with --images needs --pairs LIST and --out matches.h5"
            )
        return match_folder(args)
    if args.pairs:
        return match_store(args)
    if args.image0 is None or args.image1 is None:
        raise RordError("give two images: rord match A.jpg B.jpg")
    check_outputs(args, inputs=(args.image0, args.image1), json="json", viz="image")
    ensemble = get_ensemble_conf(args)
    viz_conf(args)  # bad picture options fail before any work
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
    report(res, args, img0, img1, exif_orientations(args.image0, args.image1))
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
    vconf = viz_conf(args)
    Hs, info = ortho_homographies(args, img0, img1)
    ex = get_extractor(args)
    out = match_ortho(
        img0, img1, Hs[0], Hs[1], ex, args.ortho_size, args.geometry, args.threshold, ensemble
    )
    mo = out["ortho"]["matches"]
    print(
        f"orthographic views: {mo.num_inliers} {mo.geometry} inliers of {len(mo)} matches",
        file=human_out(args),
    )
    extra = {
        "orthographic": {
            "homography0": out["H0"].tolist(),
            "homography1": out["H1"].tolist(),
            "size0": list(out["sizes"][0]),
            "size1": list(out["sizes"][1]),
            "homography_source": [info[0], info[1]],
            "num_matches": len(mo),
            "num_inliers": mo.num_inliers,
            "model": None if mo.geometry_model is None else np.asarray(mo.geometry_model).tolist(),
            "matches_inside_images": int(out["original"]["ortho_mask"].sum()),
        },
        **exif_orientations(args.image0, args.image1),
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
            mo.inliers if mo.geometry != "none" else None,
            title=f"{args.model}, orthographic views: {mo.num_inliers} {mo.geometry} inliers "
            f"of {len(mo)} matches",
            **vconf,
        )
        bottom = draw_matches(
            img0,
            img1,
            m.pts0,
            m.pts1,
            m.inliers if m.geometry != "none" else None,
            title=f"mapped back, original views: {m.num_inliers} {m.geometry} inliers "
            f"of {len(m)} matches",
            **vconf,
        )
        write_image(args.viz, fit_size(stack_panels(top, bottom), vconf["max_size"]))
        print(f"wrote {args.viz}", file=human_out(args))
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
                np.asarray(m.geometry_model).tolist() if m.geometry_model is not None else None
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
    if args.model != DEFAULT_MODEL:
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
    check_outputs(args, inputs=(args.pairs,), out="file")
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
        retry_failed=args.retry_failed,
    )
    rate = res["new"] / res["seconds"] if res["seconds"] > 0 and res["new"] else 0.0
    print(
        f"{out}: {res['new']} pair(s) matched"
        + (f" ({rate:.2f} pairs/s)" if rate else "")
        + f"; rotation from the estimate {res['estimate']}, from quarter turns "
        f"{res['quarter-turns']}; {res['skipped']} already there"
    )
    return report_failures(
        res["failed"], res["new"] + res["skipped"] + res["failed_now"], "pair(s)", out
    )


def match_store(
    args: argparse.Namespace, features: Path | None = None, out: Path | None = None
) -> int:
    """``rord match --pairs pairs.txt --features features.h5 --out matches.h5``.

    Exit 0, or 1 when some pairs failed (each recorded in the store with its reason)."""
    if out is None:  # store mode (the folder pipeline checked its OUTDIR already)
        check_outputs(args, inputs=(args.pairs,), out="file")
    features = features or check_h5(args.features, "--features")
    out = out or check_h5(args.out, "--out")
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
    retry = bool(getattr(args, "retry_failed", False))
    t0 = time.perf_counter()
    if args.scheduler is not None or args.workers is not None:
        res = match_distributed(
            features, pairs, out, conf, args.scheduler, args.workers, retry_failed=retry
        )
    else:
        set_threads()
        res = match_to_store(features, pairs, out, conf, retry_failed=retry)
    rate = res["new"] / res["seconds"] if res["seconds"] > 0 and res["new"] else 0.0
    earlier = len(res["failed"]) - res["failed_now"]
    print(
        f"{out}: {res['new']} pair(s) matched"
        + (f" ({rate:.1f} pairs/s)" if res["new"] else "")
        + ", "
        f"{res['skipped'] - earlier} already there, "
        + (f"{earlier} failed earlier, " if earlier else "")
        + f"{time.perf_counter() - t0:.1f} s"
    )
    return report_failures(
        res["failed"], res["new"] + res["skipped"] + res["failed_now"], "pair(s)", out
    )


PAIRS_MODES = ("exhaustive", "sequential", "radius")


def match_folder(args: argparse.Namespace) -> int:
    """``rord match --images DIR --out OUTDIR/``: OUTDIR/features.h5, pairs.txt and matches.h5,
    as hloc's pipelines do; each stage resumes (``rord extract``, ``rord pairs``, ``rord match
    --pairs`` run one after the other). Pairs are made from the images whose features exist."""
    if args.image0 or args.image1 or args.pairs or args.features:
        raise RordError("--images takes no image files, --pairs or --features (it makes them)")
    if args.out is None:
        raise RordError("--images needs --out OUTDIR (features.h5, pairs.txt, matches.h5 go there)")
    outdir = Path(args.out)
    if outdir.suffix in (".h5", ".hdf5", ".txt") or outdir.is_file():
        raise RordError(f"--out must be a folder with --images, got {outdir}")
    if args.pairs_mode == "radius" and (args.positions is None or args.radius is None):
        raise RordError("--pairs-mode radius needs --positions FILE and --radius R")
    if args.window < 1:
        raise RordError(f"--window must be at least 1 (got {args.window})")
    get_ensemble_conf(args)  # bad options fail before any work
    check_outputs(args, inputs=(args.images,), out="dir")
    features, pairs_txt, matches = (
        outdir / "features.h5",
        outdir / "pairs.txt",
        outdir / "matches.h5",
    )
    outdir.mkdir(parents=True, exist_ok=True)
    rc_extract = extract_store(args, features)
    with FeatureStore(features) as fs:
        names = fs.names()
    if args.pairs_mode == "exhaustive":
        pairs = exhaustive(names)
    elif args.pairs_mode == "sequential":
        pairs = sequential(names, args.window)
    else:
        pos = read_positions(args.positions, gps=args.gps)
        pairs = by_radius(names, pos, args.radius, args.max_neighbours)
    if not pairs:
        raise RordError(f"no pairs from {len(names)} image(s) with --pairs-mode {args.pairs_mode}")
    write_pairs(pairs_txt, pairs)
    print(f"{pairs_txt}: {len(pairs)} pairs ({args.pairs_mode}) of {len(names)} images")
    args.pairs = str(pairs_txt)
    rc_match = match_store(args, features, matches)
    return max(rc_extract, rc_match)


def register_cli(sub: argparse._SubParsersAction) -> None:
    m = sub.add_parser(
        "match",
        help="match two images, a folder (--images DIR --out OUTDIR/), or a pair list of a store",
    )
    m.add_argument("image0", nargs="?", help="first image (two-image mode)")
    m.add_argument("image1", nargs="?", help="second image (two-image mode)")
    add_model_args(m)
    m.add_argument(
        "--geometry",
        default=None,
        choices=["homography", "fundamental", "none"],
        help="verification (default: homography for two images, fundamental with --pairs)",
    )
    m.add_argument("--threshold", type=float, default=3.0, help="RANSAC inlier threshold (px)")
    add_ensemble_args(m)
    add_viz_args(m)
    m.add_argument("--json", default=None, help="write the result as JSON ('-': stdout)")
    m.add_argument("--ortho-a", default=None, help="rectifying homography (.npy) of image A")
    m.add_argument("--ortho-b", default=None, help="rectifying homography (.npy) of image B")
    m.add_argument(
        "--ortho", default=None, choices=["auto"], help="rectify from depth (needs --depth-a/b)"
    )
    m.add_argument(
        "--depth-a", default=None, help="16-bit depth registered to image0 (with --ortho auto)"
    )
    m.add_argument(
        "--depth-b", default=None, help="16-bit depth registered to image1 (with --ortho auto)"
    )
    m.add_argument("--camera", default=None, help="camera file: fx fy cx cy [depth_scale]")
    m.add_argument(
        "--ortho-size", type=int, default=400, help="size of the orthographic views (px)"
    )
    m.add_argument(
        "--upright-matcher",
        default=None,
        metavar="NAME",
        help=f"match with an upright matcher ({', '.join(UPRIGHT_MATCHERS)} …) behind rord's "
        "rotation front-end: image B is turned upright by the "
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
    st = m.add_argument_group(
        "many images",
        "--images DIR --out OUTDIR/ writes OUTDIR/features.h5, pairs.txt and matches.h5 (each "
        "resumes); --pairs --features --out matches.h5 matches a pair list from a feature store. "
        "Exit status 1: completed, but some images or pairs failed (recorded in the store with "
        "their reasons, summarised in one line on stderr; --retry-failed tries them again).",
    )
    st.add_argument(
        "--images",
        default=None,
        help="image folder or text list (folder pipeline); with --pairs and "
        "--upright-matcher: the folder the pair names are relative to",
    )
    st.add_argument(
        "--pairs-mode",
        choices=PAIRS_MODES,
        default="exhaustive",
        help="--images: which pairs to match (default exhaustive)",
    )
    st.add_argument("--window", type=int, default=5, help="sequential: images after each one")
    st.add_argument("--positions", default=None, help="radius: file of 'name x y z' or poses")
    st.add_argument("--gps", action="store_true", help="radius: positions are 'name lat lon [alt]'")
    st.add_argument("--radius", type=float, default=None, help="radius: distance (m or pose unit)")
    st.add_argument("--max-neighbours", type=int, default=None, help="radius: keep the k nearest")
    st.add_argument("--fp16", action="store_true", help="--images: float16 descriptors")
    st.add_argument("--pairs", default=None, help="pair list (store mode)")
    st.add_argument("--features", default=None, help="features.h5 (store mode)")
    st.add_argument("--out", default=None, help="matches.h5 (store mode), or OUTDIR with --images")
    st.add_argument(
        "--retry-failed",
        action="store_true",
        help="try again the images / pairs an earlier run recorded as failed",
    )
    st.add_argument(
        "--scheduler", default=None, help="Dask scheduler address, or 'local' (store mode)"
    )
    st.add_argument(
        "--workers",
        type=int,
        default=None,
        help="Dask workers of a local cluster (store mode; default: match in this process)",
    )
    m.set_defaults(func=cmd_match)
