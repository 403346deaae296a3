"""`rord models` (what is available, where the weights are) and `rord demo`."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from rord.cli.common import (
    Outputs,
    add_ensemble_args,
    add_model_args,
    add_viz_args,
    check_outputs,
    extractor_report,
    get_ensemble_conf,
    get_extractor,
    report,
    viz_conf,
    write_json_output,
)
from rord.geometry.homography import corner_error
from rord.pipelines.pair import match_images
from rord.presets import DEFAULT_MODEL, list_models
from rord.testing.pairs import demo_pair


def cmd_models(args: argparse.Namespace) -> int:
    rows = list_models()
    if args.json:
        check_outputs(args, json="json")
        write_json_output(args.json, rows, sys.stdout)
        return 0
    w = max(len(r["name"]) for r in rows)
    for r in rows:
        star = "*" if r["name"] == DEFAULT_MODEL else " "
        print(f"{star} {r['name']:<{w}}  {r['description']}\n  {'':<{w}}  weights: {r['weights']}")
    print("* default")
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    out = Path(args.out)
    ensemble = get_ensemble_conf(args)
    vconf = viz_conf(args)
    check_outputs(args, out="dir")
    out.mkdir(parents=True, exist_ok=True)
    img0, img1, H = demo_pair(args.angle)
    ex = get_extractor(args)
    t = time.perf_counter()
    res = match_images(
        img0, img1, ex, geometry="homography", threshold=args.threshold, ensemble_conf=ensemble
    )
    err = corner_error(res["matches"].geometry_model, H, img0.shape[1], img0.shape[0])
    extra = {"ground_truth_homography": H.tolist(), "corner_error_px": err}
    outputs = Outputs(str(out / "demo_matches.json"), None, str(out / "demo_matches.png"), vconf)
    report(extractor_report(res, args.model, extra), outputs, img0, img1)
    print(
        f"rotation {args.angle:g}°: mean corner error {err:.2f} px ({time.perf_counter() - t:.2f} s)"
    )
    return 0


def register_cli(sub: argparse._SubParsersAction) -> None:
    s = sub.add_parser("models", help="list the available models and where their weights are")
    s.add_argument(
        "--json",
        nargs="?",
        const="-",
        default=None,
        metavar="PATH",
        help="write the list as JSON to PATH ('-' or no PATH: stdout)",
    )
    s.set_defaults(func=cmd_models)

    d = sub.add_parser("demo", help="match a built-in photo against a rotated copy of itself")
    add_model_args(d)
    d.add_argument(
        "--angle",
        type=float,
        default=135.0,
        help="rotation of the copy (degrees, counter-clockwise)",
    )
    d.add_argument(
        "--threshold", type=float, default=3.0, help="RANSAC homography inlier threshold (px)"
    )
    add_ensemble_args(d)
    add_viz_args(d, flag=None)
    d.add_argument(
        "--out",
        default="rord_demo",
        help="output folder (demo_matches.png, demo_matches.json)",
    )
    d.set_defaults(func=cmd_demo)
