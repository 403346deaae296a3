"""Real image pairs with ground truth: pose AUC (upright and second image turned 180°), homography
accuracy and MMA@3, fundamental inliers on pairs without ground truth — every method's raw matches
through one fixed robust estimator (PoseLib LO-RANSAC when installed, the ``eval`` extra; else
OpenCV USAC_MAGSAC, with a note). Prints markdown tables (see rord.eval.real_pairs).

    python benchmarks/real_pairs.py                     # the five methods on all default sets
    python benchmarks/real_pairs.py --methods sift rord-ce-union --rotate180 no --limit 10

Default sets (from ../shared/data): strecha_mvs (pose), oxford_affine + hpatches_subset/v_graffiti
(homography), phototourism_samples (fundamental inliers). Giving any --pose-set /
--homography-set / --fundamental-pairs replaces all defaults. Features are cached under --cache.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import _presets  # noqa: F401  (the ablation names: benchmarks/presets.json)

from rord.errors import RordError
from rord.eval.real_pairs import add_arguments, main

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data"

if __name__ == "__main__":
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    add_arguments(ap, SHARED)
    try:
        main(ap.parse_args())
    except RordError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
