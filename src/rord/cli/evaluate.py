"""`rord eval hpatches | rotate-hpatches | pose | pairs | vpr`: the benchmarks, with tables and
plots."""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

from rord.cli.common import (
    add_ensemble_args,
    add_extraction_args,
    check_outputs,
    get_ensemble_conf,
    refuse,
    set_command,
)
from rord.errors import RordError
from rord.eval import hpatches as hp
from rord.eval import pose, real_pairs, vpr
from rord.eval.report import hpatches_markdown, pose_markdown, vpr_markdown
from rord.eval.sequences import load_pose_sequence
from rord.eval.sources import FeatureSource, make_sources


def _method_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("methods")
    g.add_argument(
        "--methods",
        action="append",
        default=None,
        metavar="A,B",
        help="registry models to evaluate, comma separated (default: sift); see `rord models`",
    )
    g.add_argument(
        "--weights",
        action="append",
        default=None,
        metavar="METHOD=PATH",
        help="weights of a method (repeat for a two-checkpoint ensemble)",
    )
    g.add_argument(
        "--features",
        action="append",
        default=None,
        metavar="[LABEL=]DIR",
        help="precomputed D2-Net .npz features (<image key>.npz or <image key>.<LABEL>)",
    )
    g.add_argument(
        "--features-cmd",
        action="append",
        default=None,
        metavar="[LABEL=]CMD",
        help="shell command writing D2-Net .npz features, with {image} and {output}",
    )
    g.add_argument(
        "--cache", default=None, help="feature cache folder (default: OUT/feature_cache)"
    )
    g.add_argument("--no-cache", action="store_true", help="do not read or write the feature cache")
    g.add_argument(
        "--top-k", type=int, default=None, help="evaluate only the top-k keypoints per head"
    )
    add_extraction_args(g)
    add_ensemble_args(g)
    g.add_argument("--threads", type=int, default=None, help="torch CPU threads")


def _sources(args: argparse.Namespace) -> list[FeatureSource]:
    if args.threads:
        torch.set_num_threads(args.threads)
    methods = args.methods or ([] if args.features or args.features_cmd else ["sift"])
    cache = None if args.no_cache else args.cache or str(Path(args.out) / "feature_cache")
    return make_sources(
        methods,
        args.weights,
        args.features,
        args.features_cmd,
        cache,
        args.top_k,
        args.device,
        args.max_keypoints,
        args.max_edge,
        args.multiscale,
    )


# -- hpatches ----------------------------------------------------------------------------------
def cmd_hpatches(args: argparse.Namespace) -> int:
    if not args.ransac:
        refuse(args, ("threshold",), "applies only with --ransac")
    ensemble = get_ensemble_conf(args)
    check_outputs(args, out="dir", cache="dir")
    seqs_arg = [s for spec in (args.sequences or []) for s in spec.split(",") if s]
    exclude = frozenset() if args.all_sequences else hp.D2NET_EXCLUDE
    datasets = {args.name: hp.load_dataset(args.root, seqs_arg or None, exclude, args.kind)}
    if args.rotated:
        datasets["rotated"] = hp.load_dataset(args.rotated, seqs_arg or None, exclude, args.kind)
    elif args.rotate_seed is not None:
        dst = Path(args.out) / f"rotated_seed{args.rotate_seed}"
        datasets["rotated"] = hp.rotate_dataset(datasets[args.name], dst, args.rotate_seed)
        print(f"wrote the rotated variant to {dst}")
    sources = _sources(args)
    results = hp.evaluate_methods(
        datasets, sources, match_conf=ensemble,
        ransac_threshold=args.threshold if args.ransac else None, progress=True,
    )  # fmt: skip
    files = hp.write_outputs(results, args.out, datasets)
    print(hpatches_markdown(results, list(datasets)))
    for s in sources:
        if s.num_extracted:
            print(f"{s.label}: extracted {s.num_extracted} image(s) in {s.extract_seconds:.1f} s")
    for v in files.values():
        print(f"wrote {v}")
    return 0


def cmd_rotate_hpatches(args: argparse.Namespace) -> int:
    seqs_arg = [s for spec in (args.sequences or []) for s in spec.split(",") if s]
    exclude = frozenset() if args.all_sequences else hp.D2NET_EXCLUDE
    src = Path(args.src).resolve()
    dst = Path(args.dst).resolve()
    if src == dst or src in dst.parents:
        raise RordError("DST must not be SRC or inside it")
    check_outputs(args, labels={"dst": "DST"}, dst="dir")
    seqs = hp.load_dataset(src, seqs_arg or None, exclude)
    out = hp.rotate_dataset(seqs, dst, args.seed)
    n = sum(len(s.targets) for s in out)
    print(f"wrote {len(out)} sequence(s), {n} rotated image(s) (seed {args.seed}) to {dst}")
    return 0


# -- pose ------------------------------------------------------------------------------------
def cmd_pose(args: argparse.Namespace) -> int:
    ensemble = get_ensemble_conf(args)
    check_outputs(args, out="dir", cache="dir")
    sources = _sources(args)
    rot = {"no": [False], "yes": [True], "both": [False, True]}[args.rotate180]
    rows = []
    for path in args.sequences:
        seq = load_pose_sequence(path, args.format)
        for r in rot:
            for s in sources:
                res = pose.evaluate_sequence(
                    seq, s, args.mode, args.num_ref, args.num_db, r, ensemble, args.threshold,
                    args.prefilter, args.prefilter_threshold, progress=True,
                )  # fmt: skip
                sm = res["summary"]
                print(f"{seq.name} {s.label} {res['mode']}{' rot180' if r else ''}: {sm['pairs']} pairs, "
                      f"{sm['failed']} failed, R err {_f(sm['rotation_error_mean'])}°, "
                      f"t err {_f(sm['translation_error_mean'])} {sm['translation_unit']} "
                      f"({res['seconds']} s)")  # fmt: skip
                rows.append(res)
    files = pose.write_outputs(rows, args.out)
    print(pose_markdown(rows))
    print(f"wrote {files['json']}\nwrote {files['markdown']}")
    return 0 if rows else 1


def _f(v) -> str:
    return "–" if v is None else f"{v:.3f}"


# -- vpr -------------------------------------------------------------------------------------
def cmd_vpr(args: argparse.Namespace) -> int:
    ensemble = get_ensemble_conf(args)
    check_outputs(args, out="dir", cache="dir")
    sources = _sources(args)
    for name in ("radius", "tolerance", "threshold"):
        if getattr(args, name) <= 0:
            raise RordError(f"--{name} must be positive")
    size = vpr.parse_size(args.ipm_size)
    qview = vpr.View(args.query_camera, args.debayer, vpr.read_ipm(args.query_ipm), size)
    dview = vpr.View(args.database_camera, args.debayer, vpr.read_ipm(args.database_ipm), size)
    queries = vpr.load_camera(args.root, args.query_camera, args.query_step)
    if args.max_queries:
        queries = queries[: args.max_queries]
    database = vpr.load_camera(
        args.database_root or args.root, args.database_camera, args.database_step
    )
    rows = []
    for s in sources:
        r = vpr.evaluate(queries, database, s, qview, dview, args.radius, args.tolerance,
                         args.geometry, args.threshold, args.min_inliers, ensemble, progress=True)  # fmt: skip
        print(f"{s.label}: recall {r['recall']:.3f} ({r['correct']}/{r['queries']}), "
              f"upper bound {r['recall_upper_bound']:.3f}")  # fmt: skip
        rows.append(r)
    files = vpr.write_outputs(rows, args.out)
    print(vpr_markdown(rows))
    print(f"wrote {files['json']}\nwrote {files['markdown']}")
    return 0


# -- real pairs ------------------------------------------------------------------------------
def cmd_pairs(args: argparse.Namespace) -> int:
    real_pairs.main(args)
    return 0


def register_cli(subparsers: argparse._SubParsersAction) -> None:
    ev = subparsers.add_parser(
        "eval", help="benchmarks: HPatches MMA, relative pose, place recognition"
    )
    sub = ev.add_subparsers(dest="eval_command", required=True)

    h = sub.add_parser("hpatches", help="mean matching accuracy on HPatches (and Rotated HPatches)")
    h.add_argument(
        "root", help="hpatches-sequences-release folder, one sequence, or an Oxford folder"
    )
    h.add_argument(
        "--rotated", default=None, help="a rotated variant (from `rord eval rotate-hpatches`)"
    )
    h.add_argument(
        "--rotate-seed",
        type=int,
        default=None,
        help="make the rotated variant on the fly (into OUT/rotated_seedN) and evaluate it",
    )
    h.add_argument("--name", default="standard", help="name of the ROOT dataset in the tables")
    h.add_argument("--sequences", action="append", default=None, help="only these sequences")
    h.add_argument(
        "--all-sequences", action="store_true", help="keep the 8 sequences D2-Net leaves out"
    )
    h.add_argument(
        "--kind",
        choices=["i", "v"],
        default=None,
        help="split of sequences whose name has no i_/v_ prefix",
    )
    h.add_argument(
        "--ransac",
        action="store_true",
        help="also RANSAC homography accuracy (mean corner error <= t)",
    )
    h.add_argument(
        "--threshold", type=float, default=3.0, help="--ransac: RANSAC inlier threshold (px)"
    )
    h.add_argument("--out", default="rord_eval_hpatches", help="output folder")
    _method_args(h)
    set_command(h, cmd_hpatches)

    r = sub.add_parser("rotate-hpatches", help="write Rotated HPatches (random in-plane rotations)")
    r.add_argument("src", help="hpatches-sequences-release folder (or one sequence)")
    r.add_argument("dst", help="folder to write the rotated sequences to (not inside SRC)")
    r.add_argument("--seed", type=int, default=0, help="seed of the random rotations")
    r.add_argument(
        "--sequences", action="append", default=None, help="only these sequences (A,B or repeat)"
    )
    r.add_argument(
        "--all-sequences", action="store_true", help="keep the 8 sequences D2-Net leaves out"
    )
    r.set_defaults(func=cmd_rotate_hpatches)

    p = sub.add_parser(
        "pose", help="relative pose on RGB-D / monocular sequences (DiverseView protocol)"
    )
    p.add_argument(
        "sequences", nargs="+", help="sequence folders (TUM, KITTI, slambook2, DiverseView)"
    )
    p.add_argument(
        "--format",
        choices=["auto", "tum", "kitti", "slambook", "diverseview"],
        default="auto",
        help="layout of the sequence folders (auto: detected from the files)",
    )
    p.add_argument(
        "--mode",
        choices=["auto", "rgbd", "pnp", "essential"],
        default="auto",
        help="rgbd: 3D-3D registration with both depth maps; pnp: image 0's depth + PnP; "
        "essential: 5-point (default: rgbd with depth, else essential)",
    )
    p.add_argument(
        "--prefilter",
        choices=["auto", "none", "fundamental"],
        default="auto",
        help="2D RANSAC on the matches before the fit (auto: fundamental for rgbd/pnp, as the "
        "RoRD flow filters in 2D first; none for essential)",
    )
    p.add_argument("--prefilter-threshold", type=float, default=3.0, help="px")
    p.add_argument("--num-ref", type=int, default=10, help="reference images N (paper: 10)")
    p.add_argument("--num-db", type=int, default=100, help="images matched with each reference M")
    p.add_argument(
        "--rotate180",
        choices=["no", "yes", "both"],
        default="no",
        help="rotate every second image by 180° (both: run plain and rotated)",
    )
    p.add_argument(
        "--threshold",
        type=float,
        default=None,
        help="RANSAC threshold (px for essential/pnp, m for rgbd; default: the library's / 3 px)",
    )
    p.add_argument("--out", default="rord_eval_pose", help="output folder")
    _method_args(p)
    p.set_defaults(func=cmd_pose)

    rp = sub.add_parser(
        "pairs",
        help="real pairs: pose AUC (pairs_with_gt.txt, upright and 180°), homography accuracy, "
        "fundamental inliers; one fixed robust estimator for every method",
    )
    real_pairs.add_arguments(rp)
    rp.set_defaults(func=cmd_pairs)

    v = sub.add_parser("vpr", help="front-vs-rear place recognition (RobotCar layout)")
    v.add_argument("root", help="RobotCar folder (stereo/centre, mono_rear, gps/ins.csv)")
    v.add_argument("--database-root", default=None, help="another traversal for the database")
    v.add_argument("--query-camera", default="mono_rear", help="camera folder of the queries")
    v.add_argument(
        "--database-camera", default="stereo/centre", help="camera folder of the database"
    )
    v.add_argument("--query-ipm", default=None, help="3×3 .npy homography to the query top view")
    v.add_argument(
        "--database-ipm", default=None, help="3×3 .npy homography to the database top view"
    )
    v.add_argument("--ipm-size", default=None, metavar="WxH", help="size of the top views")
    v.add_argument(
        "--radius", type=float, default=52.0, help="candidate radius around the prior [m]"
    )
    v.add_argument("--tolerance", type=float, default=7.0, help="correct within this distance [m]")
    v.add_argument(
        "--geometry",
        choices=["homography", "fundamental"],
        default="homography",
        help="RANSAC model that counts the inliers",
    )
    v.add_argument("--threshold", type=float, default=3.0, help="RANSAC threshold [px]")
    v.add_argument(
        "--min-inliers",
        type=int,
        default=0,
        help="no retrieval when the best candidate has fewer inliers than this",
    )
    v.add_argument("--query-step", type=int, default=1, help="use every k-th query image")
    v.add_argument("--database-step", type=int, default=1, help="use every k-th database image")
    v.add_argument(
        "--max-queries", type=int, default=None, help="only the first N queries (default: all)"
    )
    v.add_argument(
        "--debayer",
        choices=["auto", "none", "gbrg", "rggb", "bggr", "grbg"],
        default="auto",
        help="demosaic raw Bayer images (auto: RobotCar's patterns)",
    )
    v.add_argument("--out", default="rord_eval_vpr", help="output folder")
    _method_args(v)
    v.set_defaults(func=cmd_vpr)
