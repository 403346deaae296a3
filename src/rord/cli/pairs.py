"""`rord pairs`: a pair list of many images (exhaustive, sequential, or by camera position)."""

from __future__ import annotations

import argparse

from rord.cli.common import check_outputs
from rord.errors import RordError
from rord.io.h5store import FeatureStore
from rord.io.images import list_images
from rord.io.pairs import read_positions, write_pairs
from rord.pipelines.pairs import by_radius, exhaustive, sequential


def cmd_pairs(args: argparse.Namespace) -> int:
    if (args.images is None) == (args.features is None):
        raise RordError("give exactly one of --images DIR|LIST or --features features.h5")
    check_outputs(args, inputs=(args.images, args.features, args.positions), out="file")
    if args.images is not None:
        _, names = list_images(args.images)
    else:
        with FeatureStore(args.features) as fs:
            names = fs.names()
    if args.mode == "exhaustive":
        pairs = exhaustive(names)
    elif args.mode == "sequential":
        pairs = sequential(names, args.window)
    else:
        if args.positions is None or args.radius is None:
            raise RordError("--mode radius needs --positions FILE and --radius R")
        pos = read_positions(args.positions, gps=args.gps)
        pairs = by_radius(names, pos, args.radius, args.max_neighbours)
    write_pairs(args.out, pairs)
    print(f"wrote {len(pairs)} pairs of {len(names)} images to {args.out}")
    return 0


def register_cli(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("pairs", help="write a pair list (exhaustive, sequential, radius)")
    p.add_argument("--images", default=None, help="image folder or text list")
    p.add_argument("--features", default=None, help="or take the names from a features.h5")
    p.add_argument("--out", required=True, help="pairs.txt to write")
    p.add_argument(
        "--mode",
        choices=["exhaustive", "sequential", "radius"],
        default="exhaustive",
        help="every pair; each image with the next --window; or neighbours within --radius",
    )
    p.add_argument("--window", type=int, default=5, help="sequential: images after each one")
    p.add_argument("--positions", default=None, help="radius: file of 'name x y z' or poses")
    p.add_argument("--gps", action="store_true", help="positions are 'name lat lon [alt]'")
    p.add_argument("--radius", type=float, default=None, help="radius: distance (m or pose unit)")
    p.add_argument("--max-neighbours", type=int, default=None, help="radius: keep the k nearest")
    p.set_defaults(func=cmd_pairs)
