"""Extraction time per 640×480 image on this machine: rord's nets, D2-Net VGG16, OpenCV SIFT.

Network weights do not change the cost, so D2-Net VGG16 runs with random weights unless
--weights is given; the compact nets use the bundled model when it exists.

    python benchmarks/extraction_time.py --runs 10 --threads 2
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch

from rord.extractors.dense import DenseExtractor
from rord.extractors.registry import BUNDLED_WEIGHTS, load_model
from rord.io.images import read_image
from rord.nets.compact import CompactNet
from rord.nets.equivariant import EquivariantNet
from rord.nets.vgg import D2NetVGG

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def median_ms(extractor, img: np.ndarray, runs: int) -> tuple[float, int]:
    extractor.extract(img)  # warm-up: oneDNN builds its kernels on the first call
    extractor.extract(img)
    ts = []
    for _ in range(runs):
        t = time.perf_counter()
        out = extractor.extract(img)
        ts.append(time.perf_counter() - t)
    return 1000 * float(np.median(ts)), sum(len(f) for f in out.values())


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--vgg", action="store_true", help="include D2-Net VGG16 (slow on CPU)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    img = read_image(sorted((SHARED / "freiburg_samples").glob("*.png"))[0])
    assert img.shape[:2] == (480, 640)
    rows = [("OpenCV SIFT", load_model("sift"))]
    if BUNDLED_WEIGHTS.is_file():
        for name in ("vanilla", "rord", "rord-ce", "rord-ce-d2"):
            rows.append((f"{name} (bundled, bf16)", load_model(name, conf={"device": "cpu"})))
    cpu = {"device": "cpu", "max_keypoints": 2048}
    rows += [
        ("compact, 1 head (bf16)", DenseExtractor(CompactNet(("vanilla",)), cpu)),
        ("compact, 2 heads (bf16)", DenseExtractor(CompactNet(), cpu)),
        ("c4-equivariant, 1 head (bf16)", DenseExtractor(EquivariantNet(("vanilla",)), cpu)),
        ("c4-equivariant, 2 heads (bf16)", DenseExtractor(EquivariantNet(), cpu)),
        (
            "compact, 1 head (fp32)",
            DenseExtractor(CompactNet(("vanilla",)), cpu | {"precision": "fp32"}),
        ),
    ]
    if args.vgg:
        vgg = D2NetVGG(("vanilla",))
        rows += [
            (
                "D2-Net VGG16 single-scale (fp32)",
                DenseExtractor(vgg, {"device": "cpu", "precision": "fp32"}),
            ),
            ("D2-Net VGG16 single-scale (bf16)", DenseExtractor(vgg, {"device": "cpu"})),
            (
                "D2-Net VGG16 multi-scale (bf16)",
                DenseExtractor(vgg, {"device": "cpu", "multiscale": True}),
            ),
        ]
    print(f"\n640×480 image, {args.threads} threads, median of {args.runs} runs\n")
    print("| extractor | ms / image | keypoints |")
    print("|---|---|---|")
    for name, ex in rows:
        ms, n = median_ms(ex, img, args.runs)
        print(f"| {name} | {ms:.0f} | {n} |", flush=True)


if __name__ == "__main__":
    main()
