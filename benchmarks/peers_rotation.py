"""Rotation robustness of peer extractors vs SIFT: MMA@3 by rotation bin, ms per 640×480 image.

For each of N real photos from ../shared/data (not train_pool), centre-cropped to 4:3 and resized
to 640×480, one seeded homography per rotation bin (0–45°, 45–90°, 90–135°, 135–180°): a rotation
drawn uniformly in the bin (random sign) composed with a mild random scale/shear/perspective, on a
canvas large enough that nothing is cut. Matches are rord's mutual nearest neighbours; MMA@3 is the
fraction of them within 3 px of the true position, averaged over the pairs of a bin.

    python benchmarks/peers_rotation.py                # sift + all installed packaged peers
    python benchmarks/peers_rotation.py --models sift xfeat --images 4 --out mma.json
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import torch

from rord.conf import atomic_write_json
from rord.geometry.homography import random_homography, warp_points
from rord.io.images import read_image
from rord.matching import match_heads
from rord.testing.pairs import rotated_pair

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
BINS = [(0, 45), (45, 90), (90, 135), (135, 180)]
CANDIDATES = [
    *sorted(
        f"phototourism_samples/{p.name}" for p in (DATA / "phototourism_samples").glob("*.jpg")
    ),
    "oxford_graf/graf1.png",
    "hpatches_subset/v_graffiti/1.ppm",
    "diverseview_demo/rgb/rgb1_1.jpg",
    "diverseview_demo/rgb/rgb3_1.jpg",
    *sorted(f"freiburg_samples/{p.name}" for p in (DATA / "freiburg_samples").glob("*.png"))[:1],
]


def to_640x480(img: np.ndarray) -> np.ndarray:
    h, w = img.shape[:2]
    if w * 3 > h * 4:  # too wide: crop width
        cw, ch = h * 4 // 3, h
    else:
        cw, ch = w, w * 3 // 4
    x0, y0 = (w - cw) // 2, (h - ch) // 2
    return cv2.resize(img[y0 : y0 + ch, x0 : x0 + cw], (640, 480), interpolation=cv2.INTER_AREA)


def make_pair(img: np.ndarray, angle: float, rng: np.random.Generator):
    """A mild random homography, then the rotation about the centre, on a canvas that holds it."""
    h, w = img.shape[:2]
    mild = random_homography(rng, w, h, scale=(0.9, 1.1), shear=0.05, perspective=1e-4)
    return rotated_pair(img, angle, mild, fit=True)


def build(name: str, max_kp: int):
    from rord.extractors.registry import PEERS, load_peer, peer_requirement

    if name in PEERS:
        why = peer_requirement(name)
        if why:
            print(f"skip {name}: {why}", file=sys.stderr)
            return None
        return load_peer(name, {"max_keypoints": max_kp})
    from rord.presets import load_model

    return load_model(name, conf={"max_keypoints": max_kp})


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--models", nargs="+", default=["sift", "aliked-n16", "aliked-n16rot", "disk", "xfeat"]
    )
    ap.add_argument("--images", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--max-keypoints", type=int, default=2048)
    ap.add_argument("--px", type=float, default=3.0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", default=None, help="write the numbers as JSON")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)

    rng = np.random.default_rng(args.seed)
    names = [CANDIDATES[i] for i in sorted(rng.choice(len(CANDIDATES), args.images, replace=False))]
    pairs = []  # (image index, bin index, angle, warped image, H)
    images = [to_640x480(read_image(DATA / n)) for n in names]
    for i, img in enumerate(images):
        for b, (lo, hi) in enumerate(BINS):
            angle = float(rng.uniform(lo, hi) * rng.choice([-1, 1]))
            warped, H = make_pair(img, angle, rng)
            pairs.append((i, b, angle, warped, H))

    results = {}
    for model in args.models:
        ex = build(model, args.max_keypoints)
        if ex is None:
            continue
        ex.extract(images[0])  # warm-up
        feats0, ms = [], []
        for img in images:
            t = time.perf_counter()
            feats0.append(ex.extract(img))
            ms.append((time.perf_counter() - t) * 1000)
        per_bin: dict[int, list] = {b: [] for b in range(len(BINS))}
        nmatch: dict[int, list] = {b: [] for b in range(len(BINS))}
        for i, b, _angle, warped, H in pairs:
            m = match_heads(feats0[i], ex.extract(warped))
            if len(m) == 0:
                per_bin[b].append(0.0)
                nmatch[b].append(0)
                continue
            err = np.linalg.norm(warp_points(H, m.pts0) - m.pts1, axis=1)
            per_bin[b].append(float(np.mean(err < args.px)))
            nmatch[b].append(len(m))
        results[model] = {
            "mma": [float(np.mean(per_bin[b])) for b in range(len(BINS))],
            "matches": [float(np.mean(nmatch[b])) for b in range(len(BINS))],
            "ms_per_image": float(statistics.median(ms)),
        }
        r = results[model]
        print(
            f"{model}: MMA {' '.join(f'{v:.3f}' for v in r['mma'])} ms {r['ms_per_image']:.0f}",
            file=sys.stderr,
        )

    head = " | ".join(f"{lo}–{hi}°" for lo, hi in BINS)
    print(
        f"\nMMA@{args.px:g} by |rotation| ({args.images} images × {len(BINS)} bins, seed "
        f"{args.seed}, ≤{args.max_keypoints} kp, mutual NN, {args.threads} thread(s))\n"
    )
    print(f"| model | {head} | mean | matches/pair | ms per 640×480 |")
    print("|---" * (len(BINS) + 4) + "|")
    for model, r in results.items():
        cells = " | ".join(f"{v:.3f}" for v in r["mma"])
        print(
            f"| {model} | {cells} | {np.mean(r['mma']):.3f} | {np.mean(r['matches']):.0f} | "
            f"{r['ms_per_image']:.0f} |"
        )
    if args.out:
        atomic_write_json(
            args.out,
            {"images": names, "seed": args.seed, "px": args.px, "bins": BINS, "results": results},
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
