"""`rord ortho` (orthographic view of a plane from RGB-D), `rord ipm` (road bird's-eye views) and
`rord register` (rigid motion between two RGB-D frames)."""

from __future__ import annotations

import argparse
import sys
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
    refuse,
    set_command,
    viz_conf,
    write_json_output,
)
from rord.errors import RordError
from rord.geometry.camera import check_intrinsics
from rord.io.camera import DEFAULT_MAX_DEPTH, check_depth_shape, read_camera, read_depth
from rord.io.homography import load_homography, save_homography
from rord.io.images import image_header, read_image
from rord.ortho.ipm import ipm_from_camera, ipm_from_points, ipm_sequence
from rord.ortho.rectify import DEFAULT_SIZE, rectify_rgbd
from rord.ortho.regions import (
    POINTS_FORMAT,
    REGIONS_FORMAT,
    parse_points,
    parse_region,
    pick_region,
)
from rord.pipelines.rgbd import REGISTER_CONF, RESIDUAL_FACTOR, register_rgbd


def cmd_ortho(args: argparse.Namespace) -> int:
    check_outputs(args, inputs=(args.image, args.depth, args.camera, args.region), out="prefix")
    cam = read_camera(args.camera)
    region = pick_region(parse_region(args.region), args.image)
    rgb = read_image(args.image)
    check_intrinsics(cam, rgb.shape, str(args.camera))
    depth = read_depth(args.depth)
    view = rectify_rgbd(
        rgb,
        depth,
        cam,
        region,
        size=args.size,
        max_depth=args.max_depth,
        threshold=args.plane_threshold,
    )
    npy, png = view.save(args.out)
    i = view.info
    print(
        f"plane normal {i['normal']}, {i['distance_m']:.3f} m away, seen at "
        f"{i['view_angle_deg']:.1f}°, RMSE {i['plane_rmse_m'] * 1000:.1f} mm, "
        f"{i['inlier_fraction']:.0%} inliers"
    )
    print(f"wrote {npy} and {png}")
    return 0


def cmd_ipm(args: argparse.Namespace) -> int:
    size = (args.width, args.height_px)
    frames = [Path(p) for p in args.images]
    if frames and not args.out:
        raise RordError("--out DIR is needed to write the bird's-eye views")
    check_outputs(
        args, inputs=(*frames, args.load, args.points, args.camera), save="file", out="dir"
    )
    if frames:  # one <stem>.png per frame: refuse collisions and overwriting a frame
        dsts = [(Path(args.out) / f"{p.stem}.png").resolve() for p in frames]
        if len(set(dsts)) < len(dsts):
            dup = next(d for d in dsts if dsts.count(d) > 1)
            raise RordError(f"two frames would both be written to {dup} (same file stem)")
        ins = {p.resolve() for p in frames}
        hit = next((d for d in dsts if d in ins), None)
        if hit is not None:
            raise RordError(f"--out {args.out} would overwrite the input frame {hit}")
    if args.load:
        H = load_homography(args.load)
    elif args.points:
        H = ipm_from_points(np.array(parse_points(args.points), np.float64), size)
    elif args.cam_height is not None and args.pitch is not None and args.camera:
        cam = read_camera(args.camera)
        first = image_header(frames[0]) if frames else None
        if first is not None:
            check_intrinsics(cam, (first.height, first.width), str(args.camera))
        H = ipm_from_camera(
            cam.K,
            args.cam_height,
            args.pitch,
            size,
            tuple(args.x_range),
            tuple(args.z_range),
            args.roll,
        )
    else:
        raise RordError(
            "give --load H.npy, --points 'x,y x,y x,y x,y', or "
            "--camera with --cam-height and --pitch"
        )
    if args.save:
        save_homography(args.save, H)
        print(f"wrote {args.save}")
    if args.images:
        read_image(args.images[0])  # fail early on a bad first frame
        written = ipm_sequence(args.images, H, size, args.out)
        print(f"wrote {len(written)} bird's-eye view(s) to {args.out}")
    return 0


def register_cli(subparsers: argparse._SubParsersAction) -> None:
    """``rord ortho`` (rectify one RGB-D image), ``rord ipm`` (road bird's-eye views) and
    ``rord register`` (the rigid motion between two RGB-D frames)."""
    o = subparsers.add_parser("ortho", help="orthographic view of a plane from RGB-D (.npy + .png)")
    o.add_argument("image", help="RGB image")
    o.add_argument("--depth", required=True, help="16-bit depth registered to the image")
    o.add_argument("--camera", required=True, help="camera file: fx fy cx cy [depth_scale]")
    o.add_argument(
        "--region",
        default="auto",
        help="auto | regions.json | mask.png | 'x0,y0,x1,y1' | 'x,y x,y x,y …' (pixels). "
        + REGIONS_FORMAT,
    )
    o.add_argument(
        "--size", type=int, default=DEFAULT_SIZE, help="side of the square orthographic view (px)"
    )
    o.add_argument(
        "--max-depth", type=float, default=DEFAULT_MAX_DEPTH, help="ignore depth beyond (m)"
    )
    o.add_argument("--plane-threshold", type=float, default=None, help="RANSAC distance (m)")
    o.add_argument("--out", required=True, help="output prefix: writes PREFIX.npy and PREFIX.png")
    o.set_defaults(func=cmd_ortho)

    p = subparsers.add_parser(
        "ipm", help="inverse perspective mapping (bird's-eye view) of a camera"
    )
    p.add_argument("images", nargs="*", help="frames of one camera to warp")
    p.add_argument(
        "--points",
        default=None,
        help=POINTS_FORMAT,
    )
    p.add_argument("--camera", default=None, help="camera file (with --cam-height, --pitch)")
    p.add_argument("--cam-height", type=float, default=None, help="camera height above ground (m)")
    p.add_argument("--pitch", type=float, default=None, help="downward pitch (degrees)")
    p.add_argument("--roll", type=float, default=0.0, help="camera roll (degrees)")
    p.add_argument(
        "--x-range",
        type=float,
        nargs=2,
        default=[-10.0, 10.0],
        metavar=("LEFT", "RIGHT"),
        help="ground covered sideways (m, left to right)",
    )
    p.add_argument(
        "--z-range",
        type=float,
        nargs=2,
        default=[3.0, 40.0],
        metavar=("NEAR", "FAR"),
        help="ground covered ahead (m)",
    )
    p.add_argument("--width", type=int, default=DEFAULT_SIZE, help="width of the view (px)")
    p.add_argument("--height-px", type=int, default=DEFAULT_SIZE, help="height of the view (px)")
    p.add_argument("--save", default=None, help="save the homography (.npy) for the sequence")
    p.add_argument("--load", default=None, help="reuse a saved homography")
    p.add_argument("--out", default=None, help="folder for the warped frames")
    p.set_defaults(func=cmd_ipm)
    r = subparsers.add_parser(
        "register",
        help="register two RGB-D frames (3D transform from matches)",
        description="The rigid transform between two RGB-D frames from feature matches lifted "
        "to 3D (RANSAC + Kabsch, optional ICP). The output reports its support: 3D inliers, the "
        "inlier ratio (3D inliers / matches with valid depth) and the RMS residual of the "
        "inliers. Below --min-inliers or --min-inlier-ratio, or above --max-residual, a warning "
        "goes to stderr and into the JSON ('warning'): a transform fitted to a handful of "
        "matches is often wrong. The exit code stays 0.",
    )
    r.add_argument("--rgb-a", required=True, help="first RGB image")
    r.add_argument("--depth-a", required=True, help="16-bit depth registered to --rgb-a")
    r.add_argument("--rgb-b", required=True, help="second RGB image")
    r.add_argument("--depth-b", required=True, help="16-bit depth registered to --rgb-b")
    r.add_argument("--camera", required=True, help="camera file: fx fy cx cy [depth_scale]")
    add_model_args(r)
    add_ensemble_args(r)
    r.add_argument("--icp", action="store_true", help="refine with point-to-plane ICP")
    r.add_argument("--ply", default=None, help="write both clouds, registered, as PLY")
    add_viz_args(r)
    r.add_argument("--json", default=None, help="write the result as JSON ('-': stdout)")
    r.add_argument("--inlier-threshold", type=float, default=0.05, help="3D RANSAC threshold (m)")
    r.add_argument(
        "--max-depth", type=float, default=DEFAULT_MAX_DEPTH, help="ignore depth beyond (m)"
    )
    r.add_argument(
        "--min-inliers",
        type=int,
        default=REGISTER_CONF["min_inliers"],
        help="warn below this many 3D inliers",
    )
    r.add_argument(
        "--min-inlier-ratio",
        type=float,
        default=REGISTER_CONF["min_inlier_ratio"],
        help="warn below this ratio of 3D inliers to matches with valid depth",
    )
    r.add_argument(
        "--max-residual",
        type=float,
        default=None,
        metavar="M",
        help="warn above this RMS residual of the 3D inliers (m; default: "
        f"{RESIDUAL_FACTOR:g} × --inlier-threshold, "
        f"{RESIDUAL_FACTOR * REGISTER_CONF['inlier_threshold'] * 100:g} cm at its default)",
    )
    r.add_argument(
        "--geometry",
        default="none",
        choices=["none", "fundamental", "homography"],
        help="2D pre-filter of the matches before 3D RANSAC",
    )
    r.add_argument(
        "--ortho-a", default=None, help="match in orthographic views: homography of --rgb-a (.npy)"
    )
    r.add_argument("--ortho-b", default=None, help="homography of --rgb-b (.npy)")
    r.add_argument(
        "--ortho-size", type=int, default=400, help="size of the orthographic views (px)"
    )
    set_command(r, cmd_register)


def cmd_register(args: argparse.Namespace) -> int:
    if not (args.ortho_a or args.ortho_b):
        refuse(args, ("ortho_size",), "applies only with --ortho-a or --ortho-b")
    ensemble = get_ensemble_conf(args)
    vconf = viz_conf(args)
    if not 0 <= args.min_inlier_ratio <= 1:
        raise RordError(f"--min-inlier-ratio must be in [0, 1], got {args.min_inlier_ratio:g}")
    if args.max_residual is not None and not args.max_residual > 0:
        raise RordError(f"--max-residual must be > 0 (m), got {args.max_residual:g}")
    inputs = (args.rgb_a, args.depth_a, args.rgb_b, args.depth_b, args.camera)
    check_outputs(args, inputs=inputs, json="json", viz="image", ply="file")
    cam = read_camera(args.camera)
    rgb0, rgb1 = read_image(args.rgb_a), read_image(args.rgb_b)
    for img, name in ((rgb0, args.rgb_a), (rgb1, args.rgb_b)):
        check_intrinsics(cam, img.shape, f"{args.camera} (for {name})")
    d0, d1 = read_depth(args.depth_a), read_depth(args.depth_b)
    check_depth_shape(d0, rgb0.shape, f"depth {args.depth_a}")
    check_depth_shape(d1, rgb1.shape, f"depth {args.depth_b}")
    conf = {
        "icp": args.icp,
        "ply": args.ply,
        "viz": args.viz,
        "inlier_threshold": args.inlier_threshold,
        "max_depth": args.max_depth,
        "geometry": args.geometry,
        "ortho_size": args.ortho_size,
        "ensemble": ensemble,
        "viz_options": vconf,
        "min_inliers": args.min_inliers,
        "min_inlier_ratio": args.min_inlier_ratio,
        "max_residual": args.max_residual,
    }
    if args.ortho_a or args.ortho_b:
        conf["homographies"] = (
            load_homography(args.ortho_a) if args.ortho_a else None,
            load_homography(args.ortho_b) if args.ortho_b else None,
        )
    out = register_rgbd(rgb0, d0, rgb1, d1, cam.K, cam.depth_scale, get_extractor(args), conf)
    np.set_printoptions(precision=5, suppress=True)
    say = human_out(args)
    print("transform (maps camera-1 points into camera 2):", file=say)
    print(out["T"], file=say)
    sup = out["support"]
    print(
        f"{len(out['matches'])} matches, {out['num_valid']} with valid depth, "
        f"{out['num_inliers']} 3D inliers; 3D inlier residual RMSE {out['residual_rmse']:.4f} m",
        file=say,
    )
    print(
        f"support: {sup['num_inliers']} 3D inliers, inlier ratio {sup['inlier_ratio']:.2f} "
        f"(of {sup['num_valid_depth']} with valid depth), RMS residual "
        f"{sup['residual_rmse_m'] * 100:.1f} cm",
        file=say,
    )
    if sup["warning"]:
        print(f"rord: warning: {sup['warning']}", file=sys.stderr)
    if "icp" in out:
        print(
            f"ICP: fitness {out['icp']['fitness']:.3f}, point-to-plane RMSE {out['icp']['rmse']:.4f} m, "
            f"match residual after ICP {out['residual_rmse_icp']:.4f} m",
            file=say,
        )
    for key in ("ply", "viz"):
        if key in out:
            print(f"wrote {out[key]}", file=say)
    if args.json:
        data = {
            "model": args.model,
            "transform": out["T"].tolist(),
            "num_matches": len(out["matches"]),
            "num_valid_depth": out["num_valid"],
            "num_inliers": out["num_inliers"],
            "residual_rmse_m": out["residual_rmse"],
            "inlier_threshold_m": args.inlier_threshold,
            "support": {k: v for k, v in sup.items() if k != "warning"},
            "warning": sup["warning"],
            "inliers": out["match_inliers"].tolist(),
            "pts0": out["matches"].pts0.round(2).tolist(),
            "pts1": out["matches"].pts1.round(2).tolist(),
        }
        if "icp" in out:
            data |= {
                "transform_ransac": out["T_ransac"].tolist(),
                "icp": out["icp"],
                "residual_rmse_icp_m": out["residual_rmse_icp"],
            }
        write_json_output(args.json, data, args)
    return 0
