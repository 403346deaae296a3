"""The `rord` command line. Every user error ends as one line on stderr and exit code 2."""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import json
import sys
import time
from pathlib import Path

from rord.errors import RordError

# Modules that add their own subcommands: each defines register_cli(subparsers).
PLUGIN_MODULES = ["rord.register", "rord.eval.cli", "rord.pairs", "rord.colmap"]


def _model_args(p: argparse.ArgumentParser) -> None:
    from rord.models import DEFAULT_MODEL

    p.add_argument(
        "--model",
        default=DEFAULT_MODEL,
        help=f"model name (see `rord models`; default {DEFAULT_MODEL})",
    )
    p.add_argument(
        "--weights",
        action="append",
        default=None,
        metavar="PATH",
        help="weights file; give twice for an ensemble of two original checkpoints",
    )
    p.add_argument("--device", default="auto", help="auto | cpu | cuda")
    p.add_argument(
        "--max-keypoints", type=int, default=None, help="keep the top-k keypoints by score"
    )
    p.add_argument(
        "--multiscale", action="store_true", help="D2-Net multi-scale extraction (0.5, 1, 2)"
    )
    p.add_argument(
        "--max-edge", type=int, default=1600, help="downscale images whose longer edge exceeds this"
    )


def _extract_conf(args) -> dict:
    from rord.models import REGISTRY

    conf = {"device": args.device, "max_keypoints": args.max_keypoints}
    if REGISTRY.get(args.model) is not None and REGISTRY[args.model].source != "opencv":
        conf |= {"multiscale": args.multiscale, "max_edge": args.max_edge}
    if conf["max_keypoints"] is None:
        del conf["max_keypoints"]
    return conf


def get_extractor(args):
    from rord.models import load_model

    return load_model(args.model, args.weights, _extract_conf(args))


# -- extract ---------------------------------------------------------------------------------
def cmd_extract(args) -> int:
    from tqdm import tqdm

    from rord.features import concat_heads
    from rord.image_io import read_image

    if args.out.endswith((".h5", ".hdf5")) or args.images:
        store = importlib.import_module("rord.store")
        return store.cli_extract(args)
    if not args.inputs:
        raise RordError("no images given")
    ex = get_extractor(args)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for path in tqdm(args.inputs, desc="extract", disable=len(args.inputs) < 2):
        feats = ex.extract(read_image(path))
        allf, head = concat_heads(feats)
        allf.save_npz(out / f"{Path(path).stem}.npz")
        if len(feats) > 1:  # one file per head too, for tools that expect a single descriptor set
            for name, f in feats.items():
                f.save_npz(out / f"{Path(path).stem}.{name}.npz")
    print(f"wrote {len(args.inputs)} feature file(s) to {out}")
    return 0


# -- match -----------------------------------------------------------------------------------
def cmd_match(args) -> int:
    if args.geometry is None:
        args.geometry = "fundamental" if args.pairs else "homography"
    if args.pairs:
        store = importlib.import_module("rord.store")
        return store.cli_match(args)
    if args.image0 is None or args.image1 is None:
        raise RordError("give two images: rord match A.jpg B.jpg")
    if args.ortho_a or args.ortho_b or args.ortho:
        ortho = importlib.import_module("rord.ortho")
        return ortho.cli_match_ortho(args)
    from rord.image_io import read_image
    from rord.pipeline import match_images

    img0, img1 = read_image(args.image0), read_image(args.image1)
    ex = get_extractor(args)
    res = match_images(
        img0,
        img1,
        ex,
        geometry=args.geometry,
        threshold=args.threshold,
        ensemble_conf={"keep_fraction": args.keep_fraction, "rule": args.ensemble_rule},
    )
    report(res, args, img0, img1)
    return 0


def report(res: dict, args, img0, img1, extra: dict | None = None) -> dict:
    from rord.pipeline import result_to_json
    from rord.utils import atomic_write_json

    m = res["matches"]
    data = result_to_json(res, args.model) | (extra or {})
    n0, n1 = len(res["keypoints0"]), len(res["keypoints1"])
    line = f"{n0} / {n1} keypoints, {len(m)} matches"
    if m.geometry != "none":
        line += f", {m.num_inliers} {m.geometry} inliers"
    if "verify" in m.info:
        line += f" ({m.info['verify']})"
    print(line)
    if args.json:
        atomic_write_json(args.json, data)
        print(f"wrote {args.json}")
    if args.viz:
        from rord.image_io import write_image
        from rord.viz import draw_matches

        pic = draw_matches(
            img0,
            img1,
            m.pts0,
            m.pts1,
            m.inliers,
            title=f"{args.model}: {m.num_inliers}/{len(m)} inliers",
        )
        write_image(args.viz, pic)
        print(f"wrote {args.viz}")
    return data


# -- models ----------------------------------------------------------------------------------
def cmd_models(args) -> int:
    from rord.models import DEFAULT_MODEL, list_models

    rows = list_models()
    if args.json:
        print(json.dumps(rows, indent=2))
        return 0
    w = max(len(r["name"]) for r in rows)
    for r in rows:
        star = "*" if r["name"] == DEFAULT_MODEL else " "
        print(f"{star} {r['name']:<{w}}  {r['description']}\n  {'':<{w}}  weights: {r['weights']}")
    print("* default")
    return 0


# -- demo ------------------------------------------------------------------------------------
def make_demo_pair(angle: float = 135.0):
    """A photo shipped with scikit-image and a copy rotated by ``angle`` with mild perspective."""
    import cv2
    import numpy as np
    import skimage.data

    from rord.geometry import rotation_homography

    img = np.ascontiguousarray(skimage.data.astronaut())
    h, w = img.shape[:2]
    R, (nw, nh) = rotation_homography(angle, w, h)
    P = np.array([[1, 0.03, 0], [0.02, 1, 0], [2e-5, -3e-5, 1.0]])
    c = np.array([[1, 0, -w / 2], [0, 1, -h / 2], [0, 0, 1]])
    H = R @ np.linalg.inv(c) @ P @ c
    H /= H[2, 2]
    warped = cv2.warpPerspective(img, H, (nw, nh), flags=cv2.INTER_LINEAR)
    return img, warped, H


def cmd_demo(args) -> int:
    from rord.geometry import corner_error
    from rord.pipeline import match_images

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    img0, img1, H = make_demo_pair(args.angle)
    ex = get_extractor(args)
    t = time.perf_counter()
    res = match_images(
        img0,
        img1,
        ex,
        geometry="homography",
        threshold=args.threshold,
        ensemble_conf={"keep_fraction": args.keep_fraction, "rule": args.ensemble_rule},
    )
    err = corner_error(res["matches"].model, H, img0.shape[1], img0.shape[0])
    args.json = str(out / "demo_matches.json")
    args.viz = str(out / "demo_matches.png")
    report(res, args, img0, img1, {"ground_truth_homography": H.tolist(), "corner_error_px": err})
    print(
        f"rotation {args.angle:g}°: mean corner error {err:.2f} px ({time.perf_counter() - t:.2f} s)"
    )
    return 0


# -- train / export --------------------------------------------------------------------------
def cmd_train(args) -> int:
    from rord.train.trainer import train

    conf = {
        k: v
        for k, v in {
            "data": args.data,
            "megadepth": args.megadepth,
            "out": args.out,
            "arch": args.arch,
            "mode": args.mode,
            "train_head": args.train_head,
            "freeze_backbone": args.freeze_backbone or None,
            "copy_head_from": args.copy_head_from,
            "init": args.init,
            "steps": args.steps,
            "batch": args.batch,
            "crop": args.crop,
            "lr": args.lr,
            "seed": args.seed,
            "threads": args.threads,
            "ckpt_every": args.ckpt_every,
            "val_every": args.val_every,
            "plot_every": args.plot_every,
        }.items()
        if v is not None
    }
    path = train(conf)
    print(f"exported {path}")
    return 0


def cmd_export(args) -> int:
    from rord.train.trainer import export

    print(f"exported {export(args.run, args.out)}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="rord", description="Rotation-robust local feature matching (RoRD)."
    )
    sub = p.add_subparsers(dest="command", required=True)

    e = sub.add_parser(
        "extract", help="extract features: one DIR/<stem>.npz per image, or an HDF5 store"
    )
    e.add_argument("inputs", nargs="*", help="image files")
    e.add_argument("--images", default=None, help="folder or text list of images (HDF5 store mode)")
    e.add_argument("--out", required=True, help="output folder for .npz, or features.h5")
    e.add_argument("--fp16", action="store_true", help="store descriptors as float16 (HDF5)")
    e.add_argument(
        "--scheduler", default=None, help="Dask scheduler address, or 'local' (HDF5 mode)"
    )
    e.add_argument(
        "--workers", type=int, default=None, help="number of Dask workers (local cluster)"
    )
    _model_args(e)
    e.set_defaults(func=cmd_extract)

    m = sub.add_parser("match", help="match two images (or pairs from a feature store)")
    m.add_argument("image0", nargs="?")
    m.add_argument("image1", nargs="?")
    _model_args(m)
    m.add_argument(
        "--geometry",
        default=None,
        choices=["homography", "fundamental", "none"],
        help="verification (default: homography for two images, fundamental with --pairs)",
    )
    m.add_argument("--threshold", type=float, default=3.0, help="RANSAC inlier threshold (px)")
    m.add_argument(
        "--keep-fraction",
        type=float,
        default=0.5,
        help="ensemble rule 'distance': fraction of pooled matches kept (paper: 0.5)",
    )
    m.add_argument(
        "--ensemble-rule",
        default="auto",
        choices=["auto", "distance", "consensus"],
        help="how two heads' matches combine: the paper's 'distance' (pooled, best "
        "--keep-fraction), 'consensus' (found by both heads; needs shared keypoints); "
        "auto: consensus when the heads share keypoints",
    )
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
    m.add_argument("--pairs", default=None, help="pair list (store mode)")
    m.add_argument("--features", default=None, help="features.h5 (store mode)")
    m.add_argument("--out", default=None, help="matches.h5 (store mode)")
    m.add_argument(
        "--scheduler", default=None, help="Dask scheduler address, or 'local' (store mode)"
    )
    m.add_argument("--workers", type=int, default=None)
    m.set_defaults(func=cmd_match)

    s = sub.add_parser("models", help="list the available models and where their weights are")
    s.add_argument("--json", action="store_true")
    s.set_defaults(func=cmd_models)

    d = sub.add_parser("demo", help="match a built-in photo against a rotated copy of itself")
    _model_args(d)
    d.add_argument("--angle", type=float, default=135.0)
    d.add_argument("--threshold", type=float, default=3.0)
    d.add_argument("--keep-fraction", type=float, default=0.5)
    d.add_argument("--ensemble-rule", default="auto", choices=["auto", "distance", "consensus"])
    d.add_argument("--out", default="rord_demo")
    d.set_defaults(func=cmd_demo)

    t = sub.add_parser(
        "train", help="train or fine-tune the compact model (resumes an existing run)"
    )
    t.add_argument("--data", action="append", default=None, help="image folder (repeatable)")
    t.add_argument(
        "--megadepth",
        default=None,
        help="D2-Net MegaDepth root (scene_info/*.npz): depth/pose pairs",
    )
    t.add_argument("--out", required=True, help="run folder (checkpoints, log, model)")
    t.add_argument("--mode", choices=["standard", "rord", "rot45", "combined"], default=None)
    t.add_argument("--arch", choices=["compact", "c4"], default=None)
    t.add_argument("--train-head", choices=["vanilla", "rord"], default=None)
    t.add_argument(
        "--freeze-backbone", action="store_true", help="train the head only (the RoRD recipe)"
    )
    t.add_argument("--copy-head-from", choices=["vanilla", "rord"], default=None)
    t.add_argument(
        "--init", default=None, help="start from a rord model (.safetensors) or run folder"
    )
    for name, typ in [
        ("steps", int),
        ("batch", int),
        ("crop", int),
        ("lr", float),
        ("seed", int),
        ("threads", int),
        ("ckpt-every", int),
        ("val-every", int),
        ("plot-every", int),
    ]:
        t.add_argument(f"--{name}", type=typ, default=None)
    t.set_defaults(func=cmd_train)

    x = sub.add_parser("export", help="turn a training run into a model file")
    x.add_argument("run")
    x.add_argument("--out", default=None)
    x.set_defaults(func=cmd_export)

    for mod in PLUGIN_MODULES:
        if importlib.util.find_spec(mod) is not None:
            importlib.import_module(mod).register_cli(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except RordError as e:
        print(f"rord: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("rord: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
