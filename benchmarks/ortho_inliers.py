"""Inliers in perspective vs orthographic views on the RoRD DiverseView demo pairs.

For each of the 4 pairs and each model: match the two photos as they are, and match their
orthographic views (the authors' rectifying homographies rgbX_Y.npy, or our own from depth and the
hand-picked regions in tests/data/diverseview_regions.json), then count homography inliers
(OpenCV MAGSAC++, ``--threshold`` px). Orthographic matches are counted in the views and again
after mapping them back to the original pixels and re-verifying there, so both columns are
comparable with the perspective one. Prints a markdown table.

    python benchmarks/ortho_inliers.py                                  # sift and rord-ce
    python benchmarks/ortho_inliers.py --models sift rord-ce=path/to/model.safetensors
    python benchmarks/ortho_inliers.py --homographies ours --json out.json

A bundled model whose weights are missing from the install is an error (reinstall rord).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import _presets  # noqa: F401  (the ablation names: benchmarks/presets.json)
import numpy as np

REPO = Path(__file__).resolve().parents[1]
DATA = REPO.parent / "shared" / "data" / "diverseview_demo"
REGIONS = REPO / "tests" / "data" / "diverseview_regions.json"


def homographies(
    kind: str, scene: int, data: Path, size: int
) -> tuple[np.ndarray, np.ndarray, str]:
    from rord.io.camera import read_camera, read_depth
    from rord.io.homography import load_homography
    from rord.io.images import read_image
    from rord.ortho.rectify import rectify_rgbd

    authors = [load_homography(data / "rgb" / f"rgb{scene}_{k}.npy") for k in (1, 2)]
    has_depth = all((data / "depth" / f"depth{scene}_{k}.png").is_file() for k in (1, 2))
    if kind == "authors" or not has_depth:
        return authors[0], authors[1], "authors"
    cam = read_camera(data / "camera.txt")
    regions = json.loads(REGIONS.read_text())
    Hs = []
    for k in (1, 2):
        name = f"rgb{scene}_{k}"
        region = regions[name] if kind == "ours" else "auto"
        v = rectify_rgbd(
            read_image(data / "rgb" / f"{name}.jpg"),
            read_depth(data / "depth" / f"depth{scene}_{k}.png"),
            cam,
            region,
            size=size,
        )
        Hs.append(v.H)
    return Hs[0], Hs[1], kind


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument(
        "--models",
        nargs="+",
        default=["sift", "rord-ce"],
        help="model names, optionally NAME=WEIGHTS (e.g. rord-ce=run/model.safetensors)",
    )
    ap.add_argument(
        "--homographies",
        choices=["authors", "ours", "auto"],
        default="authors",
        help="authors' .npy files, ours from the hand-picked regions, or auto plane",
    )
    ap.add_argument("--threshold", type=float, default=3.0, help="homography inlier threshold (px)")
    ap.add_argument("--size", type=int, default=400, help="orthographic view size (px)")
    ap.add_argument("--max-keypoints", type=int, default=None)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--data", type=Path, default=DATA)
    ap.add_argument("--json", default=None, help="also write the rows as JSON")
    args = ap.parse_args(argv)

    import torch

    torch.set_num_threads(1)
    from rord.io.images import read_image
    from rord.pipelines.pair import match_images, match_ortho
    from rord.presets import load_model

    if not args.data.is_dir():
        print(f"data folder not found: {args.data}", file=sys.stderr)
        return 2
    extractors = []
    for spec in args.models:
        name, _, weights = spec.partition("=")
        conf = {"device": args.device}
        if args.max_keypoints:
            conf["max_keypoints"] = args.max_keypoints
        ex = load_model(name, [weights] if weights else None, conf)
        label = name
        if weights:
            label += f" ({Path(weights).name})"
        extractors.append((label, ex))

    rows = []
    t0 = time.perf_counter()
    for scene in range(1, 5):
        img0 = read_image(args.data / "rgb" / f"rgb{scene}_1.jpg")
        img1 = read_image(args.data / "rgb" / f"rgb{scene}_2.jpg")
        H0, H1, src = homographies(args.homographies, scene, args.data, args.size)
        for label, ex in extractors:
            p = match_images(img0, img1, ex, geometry="homography", threshold=args.threshold)
            o = match_ortho(img0, img1, H0, H1, ex, args.size, "homography", args.threshold)
            mp, mo, mb = p["matches"], o["ortho"]["matches"], o["original"]["matches"]
            rows.append(
                {
                    "pair": scene,
                    "model": label,
                    "homographies": src,
                    "persp_matches": len(mp),
                    "persp_inliers": mp.num_inliers,
                    "ortho_matches": len(mo),
                    "ortho_inliers": mo.num_inliers,
                    "ortho_inliers_in_original": mb.num_inliers,
                }
            )
    elapsed = time.perf_counter() - t0

    print(
        f"Homography inliers (MAGSAC++, {args.threshold:g} px), orthographic views "
        f"{args.size}×{args.size}, homographies: {args.homographies}\n"
    )
    print(
        "| pair | model | H | perspective matches | perspective inliers | ortho matches "
        "| ortho inliers (view) | ortho inliers (re-verified in original) |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['pair']} | {r['model']} | {r['homographies']} | {r['persp_matches']} | "
            f"{r['persp_inliers']} | {r['ortho_matches']} | {r['ortho_inliers']} | "
            f"{r['ortho_inliers_in_original']} |"
        )
    print(f"\n({elapsed:.1f} s)")
    if args.json:
        from rord.conf import atomic_write_json

        atomic_write_json(args.json, {"threshold": args.threshold, "size": args.size, "rows": rows})
    return 0


if __name__ == "__main__":
    sys.exit(main())
