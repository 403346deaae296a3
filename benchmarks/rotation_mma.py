"""HPatches-style MMA on real photos that are not in the training pool, upright and rotated.

Pairs are made with seeded homographies from photos in ../shared/data (never train_pool):
'standard' = mild viewpoint change + photometric change; 'rotated' = the same followed by a uniform
random in-plane rotation in [0°, 360°) (as the paper's Rotated HPatches). Mutual-NN matching
(two-head models: the correspondence ensemble's matches, before RANSAC; any pair-matcher spec of
rord.pipelines.matchers, e.g. rord-ce:distance for the paper's rule, rord-ce-union for the union
preset, aliked+lightglue; and upright:NAME, NAME behind the rotation front-end); a match is
correct when its reprojection error under the true H is within t px. Also times each model on one
640×480 photo. Prints markdown tables.

    python benchmarks/rotation_mma.py --models sift rord-ce rord-ce:distance rord-ce-d2 --pairs 100
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import _presets  # noqa: F401  (the ablation names: benchmarks/presets.json)
import cv2
import numpy as np
import torch

from rord.conf import atomic_write_json
from rord.geometry.homography import warp_points
from rord.io.images import read_image
from rord.matching import match_heads
from rord.pipelines.matchers.specs import load_pair_matcher
from rord.pipelines.rotation.frontend import load_matcher
from rord.presets import is_preset, kind
from rord.testing.pairs import centred, rotated_pair

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data"
SOURCES = [
    ("phototourism_samples", "*.jpg"),
    ("freiburg_samples", "*.png"),
    ("diverseview_demo", "*.jpg"),
    ("tum_fr2_desk", "*.png"),
    ("slambook2_rgbd/color", "*.png"),
    ("kitti_odometry_00", "*.png"),
    ("hpatches_subset/v_graffiti", "1.ppm"),
]
THRESHOLDS = list(range(1, 11))
BINS = [(0, 45), (45, 90), (90, 135), (135, 180)]


def source_images(max_side: int = 640) -> list[np.ndarray]:
    imgs = []
    for folder, pattern in SOURCES:
        paths = sorted((SHARED / folder).glob(pattern))
        if folder in ("tum_fr2_desk", "kitti_odometry_00"):
            paths = paths[::5]  # consecutive video frames: keep a few
        for p in paths:
            img = read_image(p)
            s = max_side / max(img.shape[:2])
            if s < 1:
                img = cv2.resize(img, None, fx=s, fy=s, interpolation=cv2.INTER_AREA)
            imgs.append(img)
    if not imgs:
        sys.exit(f"no images found under {SHARED}")
    return imgs


def photometric(img: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    x = img.astype(np.float32) / 255
    x = np.clip(x * rng.uniform(0.75, 1.25) + rng.uniform(-0.1, 0.1), 0, 1) ** rng.uniform(
        0.8, 1.25
    )
    x = x * 255 + rng.normal(0, 2.0, x.shape)
    return np.clip(x, 0, 255).astype(np.uint8)


def make_pair(img: np.ndarray, rng: np.random.Generator, rotate: bool):
    """Target = image warped by H, on a canvas that holds the whole warped image."""
    h, w = img.shape[:2]
    a = np.deg2rad(rng.uniform(-15, 15))
    s = np.exp(rng.uniform(np.log(0.8), np.log(1.25)))
    A = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]]) * [
        [s],
        [s],
        [1],
    ]
    P = np.array(
        [
            [1, rng.uniform(-0.1, 0.1), 0],
            [rng.uniform(-0.1, 0.1), 1, 0],
            [rng.uniform(-4e-4, 4e-4), rng.uniform(-4e-4, 4e-4), 1],
        ]
    )
    theta = rng.uniform(0, 360) if rotate else 0.0
    # A·P about the centre, then turned by theta clockwise on screen (x right, y down)
    target, H = rotated_pair(img, -theta, centred(A @ P, w, h), fit=True)
    angle = theta if theta <= 180 else 360 - theta
    return photometric(target, rng), H, angle


def build_pairs(n: int, seed: int, rotate: bool):
    imgs = source_images()
    rng = np.random.default_rng([seed, int(rotate)])
    pairs = []
    for k in range(n):
        img = imgs[k % len(imgs)]
        target, H, angle = make_pair(img, rng, rotate)
        pairs.append((photometric(img, rng), target, H, angle))
    return pairs


def evaluate(extractor, pairs, ensemble: dict | None = None) -> dict:
    """``extractor``: a pair matcher (``extract`` + ``match_features``), a model's extractor
    (matched by ``match_heads`` with ``ensemble``) or a front-end (``match`` only: no
    extraction time)."""
    prec = np.zeros((len(pairs), len(THRESHOLDS)))
    n_matches, n_feats, times, angles = [], [], [], []
    for k, (a, b, H, angle) in enumerate(pairs):
        if not hasattr(extractor, "extract"):  # the rotation front-end: upright:NAME
            m = extractor.match(a, b)
            n_feats.append(np.nan)
        else:
            t0 = time.perf_counter()
            fa = extractor.extract(a)
            t1 = time.perf_counter()
            fb = extractor.extract(b)
            times += [t1 - t0, time.perf_counter() - t1]
            if hasattr(extractor, "match_features"):  # a pair matcher
                m = extractor.match_features(fa, fb)
            else:
                m = match_heads(fa, fb, ensemble)
            n_feats.append(sum(len(f) for f in fa.values()))
        n_matches.append(len(m))
        angles.append(angle)
        if len(m):
            err = np.linalg.norm(warp_points(H, m.pts0) - m.pts1, axis=1)
            err = np.where(np.isfinite(err), err, np.inf)
            prec[k] = [(err <= t).mean() for t in THRESHOLDS]
    angles = np.array(angles)
    by_bin = {}
    for lo, hi in BINS:
        sel = (angles >= lo) & (angles < hi) if hi < 180 else (angles >= lo)
        by_bin[f"{lo}-{hi}"] = float(prec[sel, 2].mean()) if sel.any() else float("nan")
    return {
        "mma": prec.mean(0).tolist(),
        "matches": float(np.mean(n_matches)),
        "features": float(np.mean(n_feats)),
        "ms_per_image": 1000 * float(np.median(times)) if times else float("nan"),
        "mma3_by_angle": by_bin,
    }


def time_640x480(extractors: dict, rounds: int = 15) -> dict[str, float]:
    """Median extraction time (ms) of each model on one 640×480 photo, measured round-robin
    (one image per model per round) so that load from other processes hits every model alike."""
    img = read_image(sorted((SHARED / "freiburg_samples").glob("*.png"))[0])
    assert img.shape[:2] == (480, 640)
    extractors = {k: v for k, v in extractors.items() if hasattr(v, "extract")}
    times: dict[str, list[float]] = {k: [] for k in extractors}
    for r in range(rounds + 2):  # two warm-up rounds: oneDNN builds its kernels first
        for name, ex in extractors.items():
            t0 = time.perf_counter()
            ex.extract(img)
            if r >= 2:
                times[name].append(time.perf_counter() - t0)
    return {k: 1000 * float(np.median(v)) for k, v in times.items()}


def _ms(t: float) -> str:
    return f"{t:.0f}" if np.isfinite(t) else "–"  # front-ends: no extraction of their own


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--models", nargs="+", default=["sift", "vanilla", "rord", "rord-ce"])
    ap.add_argument(
        "--weights", action="append", default=None, help="for d2net-vgg16 / *-vgg16 models"
    )
    ap.add_argument(
        "--model-weights", default=None, help="bundled-model weights file to use instead"
    )
    ap.add_argument("--pairs", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", default=None)
    ap.add_argument(
        "--keep-fraction", type=float, default=0.5, help="ensemble selection (paper: 0.5)"
    )
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    sets = {
        "standard": build_pairs(args.pairs, args.seed, False),
        "rotated": build_pairs(args.pairs, args.seed, True),
    }
    results: dict = {}
    extractors: dict = {}
    for label in args.models:  # every matcher first: a typo in the last fails before the work
        name = label.split(",")[0].partition(":")[0]
        weights = (
            args.weights
            if name.endswith("vgg16")
            else (
                [args.model_weights]
                if args.model_weights and is_preset(name) and kind(name) == "bundled"
                else None
            )
        )
        # any pair-matcher spec (rord.pipelines.matchers): 'rord-ce:union,mode=max',
        # 'rord-ce-union', 'aliked+lightglue' …; and the front-end's 'upright:NAME'
        if weights is None:
            ex = load_matcher(label, {"device": "cpu"})
        else:
            ex = load_pair_matcher(label, {"device": "cpu"}, weights)
        if hasattr(ex, "match_conf"):
            ex.match_conf.setdefault("keep_fraction", args.keep_fraction)
        extractors[label] = ex
    for label, ex in extractors.items():
        results[label] = {s: evaluate(ex, p) for s, p in sets.items()}
        print(f"done {label}", file=sys.stderr)
        if args.json:  # after each model, so a cut-off run keeps what it finished
            atomic_write_json(args.json, results)
    print("timing at 640×480", file=sys.stderr)
    timed = time_640x480(extractors)
    for label in results:
        results[label]["ms_640x480"] = timed.get(label, float("nan"))
    print(f"\n{args.pairs} pairs per set, seed {args.seed}; MMA at 1/3/6/10 px\n")
    print(
        "| method | standard @1/@3/@6/@10 | rotated @1/@3/@6/@10 | average @6/@8/@10 "
        "| matches std/rot | ms/img | ms at 640×480 |"
    )
    print("|---|---|---|---|---|---|---|")
    for name, r in results.items():
        s, t = r["standard"]["mma"], r["rotated"]["mma"]
        av = [(s[i] + t[i]) / 2 for i in (5, 7, 9)]
        print(
            f"| {name} | {s[0]:.3f} / {s[2]:.3f} / {s[5]:.3f} / {s[9]:.3f} | "
            f"{t[0]:.3f} / {t[2]:.3f} / {t[5]:.3f} / {t[9]:.3f} | "
            f"{av[0]:.3f} / {av[1]:.3f} / {av[2]:.3f} | "
            f"{r['standard']['matches']:.0f} / {r['rotated']['matches']:.0f} | "
            f"{_ms(r['standard']['ms_per_image'])} | {_ms(r['ms_640x480'])} |"
        )
    print("\nRotated set, MMA@3 by rotation angle\n")
    print(
        "| method | "
        + " | ".join(f"{lo}–{hi}°" for lo, hi in BINS)
        + " | standard MMA@3 | ms at 640×480 (× SIFT) |"
    )
    print("|---|" + "---|" * (len(BINS) + 2))
    ref = results.get("sift", {}).get("ms_640x480")
    for name, r in results.items():
        b = r["rotated"]["mma3_by_angle"]
        t = r["ms_640x480"]
        ratio = f" ({t / ref:.2f}×)" if ref and np.isfinite(t) else ""
        print(
            f"| {name} | "
            + " | ".join(f"{b[f'{lo}-{hi}']:.3f}" for lo, hi in BINS)
            + f" | {r['standard']['mma'][2]:.3f} | {_ms(t)}{ratio} |"
        )
    if args.json:
        atomic_write_json(args.json, results)


if __name__ == "__main__":
    main()
