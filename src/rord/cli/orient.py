"""`rord orient`: the in-plane orientation of every image of a collection, into a text file."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from rord.cli.common import check_outputs
from rord.errors import RordError
from rord.io.images import write_image
from rord.io.pairs import read_pairs, read_positions
from rord.pipelines.pairs import by_radius
from rord.pipelines.rotation.estimate import ESTIMATE_CONF
from rord.pipelines.rotation.orient import (
    RETRY_MODES,
    collect_images,
    default_conf,
    orient_collection,
    orientation_sheet,
)

PAIR_CHOICES = ("auto", "exhaustive", "sequential", "radius")


def _pairs(args: argparse.Namespace, names: list[str]):
    """A pair mode for orient_collection, or the list (radius, a pair-list file)."""
    if args.pairs in ("auto", "exhaustive", "sequential"):
        return args.pairs
    if args.pairs == "radius":
        if args.positions is None or args.radius is None:
            raise RordError("--pairs radius needs --positions FILE and --radius R")
        pos = read_positions(args.positions, gps=args.gps)
        return by_radius(names, pos, args.radius, args.max_neighbours)
    if not Path(args.pairs).is_file():
        raise RordError(
            f"--pairs {args.pairs}: neither a mode ({', '.join(PAIR_CHOICES)}) nor a pair list"
        )
    return read_pairs(args.pairs)


def cmd_orient(args: argparse.Namespace) -> int:
    check_outputs(args, inputs=tuple(args.images), out="file", viz="image")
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
    o = orient_collection(sources, _pairs(args, list(sources)), conf, progress=not args.quiet)
    for line in o.problems:
        print(f"rord: warning: {line}", file=sys.stderr)
    if not o.oriented:
        raise RordError(f"no image could be oriented ({o.summary()})")
    o.write(args.out)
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
        "--pairs",
        default="auto",
        metavar="MODE",
        help="auto (exhaustive up to "
        f"{default_conf['exhaustive_max']} images, else sequential), exhaustive, sequential, "
        "radius, or a pair-list file",
    )
    p.add_argument("--window", type=int, default=default_conf["window"], help="sequential: K")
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
        help="second pass at a higher resolution: for pairs that would join unconnected "
        "images, for every unconfident pair, or never",
    )
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.set_defaults(func=cmd_orient)
