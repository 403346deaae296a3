"""`rord orient`: the in-plane orientation of every image of a collection, into a text file."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from rord.cli.common import check_outputs, refuse, set_command
from rord.errors import RordError
from rord.io.images import write_image
from rord.io.pairs import read_pairs, read_positions
from rord.pipelines.cluster import check_scheduler
from rord.pipelines.pairs import by_radius
from rord.pipelines.retrieval import collection_vectors, retrieval_pairs
from rord.pipelines.rotation.orient import (
    RETRY_MODES,
    collect_images,
    default_conf,
    orient_collection,
)
from rord.pipelines.rotation.sheet import orientation_sheet

ESTIMATE_CONF = default_conf["estimate"]

PAIRS_MODES = ("auto", "exhaustive", "sequential", "radius", "retrieval")
RADIUS_ONLY = ("positions", "gps", "radius", "max_neighbours")


def _pairs(args: argparse.Namespace, sources: dict):
    """A pair mode for orient_collection, or the list (radius, a pair-list file); the options of
    another mode are one-line errors, as in ``rord pairs``."""
    if args.pairs is not None:
        refuse(
            args,
            ("pairs_mode", "window", "num_matched", *RADIUS_ONLY),
            "does not apply with --pairs FILE",
        )
        return read_pairs(args.pairs)
    if args.pairs_mode not in ("auto", "sequential"):
        refuse(args, ("window",), "applies only with --pairs-mode sequential or auto")
    if args.pairs_mode != "retrieval":
        refuse(args, ("num_matched",), "applies only with --pairs-mode retrieval")
    else:
        ok, vectors, _ = collection_vectors(sources, progress=not args.quiet)
        return retrieval_pairs(ok, vectors, args.num_matched)
    if args.pairs_mode != "radius":
        refuse(args, RADIUS_ONLY, "applies only with --pairs-mode radius")
        return args.pairs_mode
    if args.positions is None or args.radius is None:
        raise RordError("--pairs-mode radius needs --positions FILE and --radius R")
    pos = read_positions(args.positions, gps=args.gps)
    return by_radius(list(sources), pos, args.radius, args.max_neighbours)


def cmd_orient(args: argparse.Namespace) -> int:
    check_outputs(args, inputs=(*args.images, args.pairs, args.positions), out="file", viz="image")
    if args.window < 1:
        raise RordError(f"--window must be at least 1 (got {args.window})")
    sources, problems = collect_images(args.images)
    for line in problems:
        print(f"rord: warning: {line}", file=sys.stderr)
    conf = {
        "window": args.window,
        "retry": args.retry,
        "min_confidence": args.min_confidence,
        "estimate": {"model": args.model, "max_edge": args.max_edge, "device": args.device},
    }
    check_scheduler(args.scheduler, args.workers)
    log = Path(f"{args.out}.estimates.jsonl")  # a killed run resumes from it; gone when done
    o = orient_collection(
        sources, _pairs(args, sources), conf, progress=not args.quiet, resume=log,
        scheduler=args.scheduler, workers=args.workers,
    )  # fmt: skip
    for line in o.problems:
        print(f"rord: warning: {line}", file=sys.stderr)
    if not o.oriented:
        raise RordError(f"no image could be oriented ({o.summary()})")
    o.write(args.out)
    log.unlink(missing_ok=True)
    print(o.summary())
    print(f"wrote {args.out}")
    if args.viz:
        write_image(args.viz, orientation_sheet(o))
        print(f"wrote {args.viz}")
    return 0


def register_cli(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "orient",
        help="the in-plane orientation of every image of a collection",
        description="Estimate the rotation of image pairs, solve for one angle per image "
        "(angular synchronisation with outlier rejection) and write 'name angle confidence' "
        "lines: angle = the counter-clockwise turn (degrees, on screen) that makes the image "
        "upright in the collection's common frame (the one most images were shot in); nan = "
        "not oriented.",
    )
    p.add_argument("images", nargs="+", metavar="IMAGES", help="image files and/or folders")
    p.add_argument("--out", required=True, help="orientation file to write")
    p.add_argument("--viz", default=None, metavar="PNG", help="contact sheet: as found / turned")
    p.add_argument(
        "--pairs-mode",
        choices=PAIRS_MODES,
        default="auto",
        help=f"auto: exhaustive up to {default_conf['exhaustive_max']} images, else sequential",
    )
    p.add_argument("--pairs", default=None, metavar="FILE", help="or the pairs of this list")
    p.add_argument("--window", type=int, default=default_conf["window"], help="sequential: K")
    p.add_argument(
        "--num-matched",
        type=int,
        default=20,
        metavar="K",
        help="retrieval: each image with its K nearest by VLAD of SIFT (rotation invariant)",
    )
    p.add_argument("--positions", default=None, help="radius: file of 'name x y z' or poses")
    p.add_argument("--gps", action="store_true", help="positions are 'name lat lon [alt]'")
    p.add_argument("--radius", type=float, default=None, help="radius: distance (m or pose unit)")
    p.add_argument("--max-neighbours", type=int, default=None, help="radius: keep the k nearest")
    p.add_argument("--model", default=ESTIMATE_CONF["model"], help="the estimator's rord model")
    p.add_argument(
        "--max-edge", type=int, default=ESTIMATE_CONF["max_edge"], help="estimate at this edge"
    )
    p.add_argument("--device", default=ESTIMATE_CONF["device"], help="cpu | cuda | auto")
    p.add_argument(
        "--min-confidence",
        type=float,
        default=default_conf["min_confidence"],
        help="estimates below this vote margin are not used",
    )
    p.add_argument(
        "--retry",
        choices=RETRY_MODES,
        default=default_conf["retry"],
        help="second pass at a higher resolution: for the best pairs of each image the first "
        "pass left unoriented, for every pair not used, or never",
    )
    p.add_argument(
        "--scheduler",
        default=None,
        help="the pairwise estimates on Dask: a scheduler address (tcp://host:8786) or 'local'",
    )
    p.add_argument(
        "--workers",
        type=int,
        default=None,
        help="the pairwise estimates on a local Dask cluster of N workers (the scale extra)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    set_command(p, cmd_orient)
