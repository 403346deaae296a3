"""`rord colmap`: a feature + match store into a COLMAP database, and COLMAP's mapper on it."""

from __future__ import annotations

import argparse

from rord.cli.common import check_outputs
from rord.errors import RordError
from rord.pipelines.colmap import export_colmap, parse_camera, reconstruct


def cmd_colmap(args: argparse.Namespace) -> int:
    check_outputs(args, inputs=(args.features, args.matches), database="file", reconstruct="dir")
    camera = parse_camera(args.camera) if args.camera else None
    stats = export_colmap(
        args.features,
        args.matches,
        args.database,
        camera,
        args.single_camera,
        verify=not args.no_verify,
        images=args.images,
    )
    print(
        f"{args.database}: {stats['images']} images, {stats['pairs']} matched pairs, "
        f"{stats['verified_pairs']} verified"
    )
    if args.reconstruct:
        if not args.images:
            raise RordError("--reconstruct needs --images DIR (for the points' colours)")
        refine = True if args.refine_intrinsics else None  # None: fixed when given (--camera)
        rows = reconstruct(args.database, args.images, args.reconstruct, refine_intrinsics=refine)
        if not rows:
            raise RordError("the mapper found no model (too few verified matches?)")
        for r in rows:
            print(
                f"model {r['model']}: {r['registered_images']}/{stats['images']} images, "
                f"{r['points3D']} points, reprojection error "
                f"{r['mean_reprojection_error']:.2f} px -> {r['path']}"
            )
            for cid, cam in r["cameras"].items():
                params = " ".join(f"{v:.6g}" for v in cam["params"])
                how = "refined" if r["refined_intrinsics"] else "fixed, as given"
                print(f"  camera {cid}: {cam['model']} {params} ({how})")
    return 0


def register_cli(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("colmap", help="export features.h5 + matches.h5 to COLMAP (pycolmap)")
    p.add_argument("--features", required=True, help="features.h5 (from `rord extract`)")
    p.add_argument(
        "--matches",
        required=True,
        help="matches.h5 (from `rord match-store` or `rord match-folder`)",
    )
    p.add_argument("--database", required=True, help="database.db to write (replaced)")
    p.add_argument(
        "--camera", default=None, help="shared intrinsics: 'MODEL p1 p2 …' or a file (fx fy cx cy)"
    )
    p.add_argument("--single-camera", action="store_true", help="one camera for all images")
    p.add_argument(
        "--no-verify",
        action="store_true",
        help="take the matches as verified (skip COLMAP's two-view geometry)",
    )
    p.add_argument(
        "--refine-intrinsics",
        action="store_true",
        help="let bundle adjustment refine the --camera intrinsics (default: they stay as "
        "given; without --camera COLMAP's guess is always refined)",
    )
    p.add_argument("--reconstruct", default=None, metavar="DIR", help="run the incremental mapper")
    p.add_argument("--images", default=None, help="image folder (with --reconstruct)")
    p.set_defaults(func=cmd_colmap)
