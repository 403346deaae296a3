"""`rord pairs`: a pair list of many images (exhaustive, sequential, or by camera position)."""

from __future__ import annotations

import argparse
import sys

from rord.cli.common import check_outputs, refuse, set_command
from rord.errors import RordError
from rord.io.h5store import FeatureStore
from rord.io.images import list_images
from rord.io.pairs import read_positions, write_pairs
from rord.pipelines.folder import PAIRS_MODES
from rord.pipelines.pairs import by_radius, exhaustive, graph_problems, pair_graph, sequential
from rord.pipelines.retrieval import collection_vectors, retrieval_pairs

RADIUS_ONLY = ("positions", "gps", "radius", "max_neighbours")


def check_pair_plan(args: argparse.Namespace) -> None:
    """Options of another --pairs-mode are errors; radius needs its two."""
    if args.pairs_mode != "sequential":
        refuse(args, ("window",), "applies only with --pairs-mode sequential")
    if args.pairs_mode != "retrieval":
        refuse(args, ("num_matched",), "applies only with --pairs-mode retrieval")
    if args.pairs_mode != "radius":
        refuse(args, RADIUS_ONLY, "applies only with --pairs-mode radius")
    elif args.positions is None or args.radius is None:
        raise RordError("--pairs-mode radius needs --positions FILE and --radius R")
    if args.window < 1:
        raise RordError(f"--window must be at least 1 (got {args.window})")


def cmd_pairs(args: argparse.Namespace) -> int:
    if (args.images is None) == (args.features is None):
        raise RordError("give exactly one of --images DIR|LIST or --features features.h5")
    check_pair_plan(args)
    check_outputs(args, inputs=(args.images, args.features, args.positions), out="file")
    if args.images is not None:
        _, names = list_images(args.images)
    else:
        with FeatureStore(args.features) as fs:
            names = fs.names()
    if args.pairs_mode == "retrieval":
        if args.images is None:
            raise RordError("--pairs-mode retrieval needs --images (it describes the images)")
        root, _ = list_images(args.images)
        ok, vectors, failed = collection_vectors(
            {n: root / n for n in names}, progress=not args.quiet
        )
        for n, why in failed.items():
            print(f"rord: skipped {n}: {why}", file=sys.stderr)
        pairs = retrieval_pairs(ok, vectors, args.num_matched)
    elif args.pairs_mode == "exhaustive":
        pairs = exhaustive(names)
    elif args.pairs_mode == "sequential":
        pairs = sequential(names, args.window)
    else:
        pos = read_positions(args.positions, gps=args.gps)
        pairs = by_radius(names, pos, args.radius, args.max_neighbours)
    write_pairs(args.out, pairs)
    graph = pair_graph(names, pairs)
    print(
        f"wrote {len(pairs)} pairs of {len(names)} images to {args.out}"
        + (f" ({graph['degree'][1]:g} per image, min {graph['degree'][0]})" if names else "")
    )
    for line in graph_problems(graph):
        print(f"rord: warning: {line}", file=sys.stderr)
    return 0


def add_pair_plan_args(p: argparse.ArgumentParser, retrieval: bool = False) -> None:
    """--pairs-mode and its options (``rord pairs`` with retrieval, ``rord match-folder``)."""
    p.add_argument(
        "--pairs-mode",
        choices=(*PAIRS_MODES, "retrieval") if retrieval else PAIRS_MODES,
        default="exhaustive",
        help="every pair; each image with the next --window; neighbours within --radius"
        + ("; or each image with its --num-matched nearest by VLAD of SIFT (any rotation)"
           if retrieval else ""),
    )  # fmt: skip
    p.add_argument("--window", type=int, default=5, help="sequential: images after each one")
    if retrieval:
        p.add_argument(
            "--num-matched", type=int, default=20, help="retrieval: neighbours of each image"
        )
        p.add_argument("--quiet", action="store_true", help="no progress lines")
    else:
        p.set_defaults(num_matched=None)
    p.add_argument("--positions", default=None, help="radius: file of 'name x y z' or poses")
    p.add_argument("--gps", action="store_true", help="radius: positions are 'name lat lon [alt]'")
    p.add_argument("--radius", type=float, default=None, help="radius: distance (m or pose unit)")
    p.add_argument("--max-neighbours", type=int, default=None, help="radius: keep the k nearest")


def register_cli(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "pairs", help="write a pair list (exhaustive, sequential, radius, retrieval)"
    )
    p.add_argument("--images", default=None, help="image folder or text list")
    p.add_argument("--features", default=None, help="or take the names from a features.h5")
    p.add_argument("--out", required=True, help="pairs.txt to write")
    add_pair_plan_args(p, retrieval=True)
    set_command(p, cmd_pairs)
