"""A pose set (``pairs_with_gt.txt``) from a pose-annotated sequence, for the real-pairs benchmark.

The real-pairs benchmark scores relative pose on SuperGlue/LoFTR pair files; the sequences under
../shared/data (TUM fr2_desk: indoor, a desk, some low texture; KITTI 00: a street; slambook2: a
room) are as-shot, upright cameras with ground-truth poses (``rord.eval.sequences``). This writes
frames (i, i + gap) as such a set: images under OUT/images (undistorted when the sequence has a
distortion model, so K holds), ``T_0to1 = inv(T_world_cam1) · T_world_cam0``.

    python benchmarks/sequence_pairs.py ../shared/data/tum_fr2_desk --gap 10 --out /tmp/tum_pairs
    python benchmarks/real_pairs.py --pose-set /tmp/tum_pairs --rotate180 no \\
        --methods aliked+lightglue upright:aliked+lightglue
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np

from rord.errors import RordError
from rord.eval.sequences import load_pose_sequence
from rord.io.images import read_image


def write_pose_set(seq_dir: str, out: Path, gap: int, step: int, limit: int | None) -> int:
    """Writes OUT/pairs_with_gt.txt and OUT/images/; returns the number of pairs."""
    seq = load_pose_sequence(seq_dir)
    n = len(seq.frames)
    if gap < 1 or gap >= n:
        raise RordError(f"--gap must be between 1 and {n - 1} for {n} frames")
    pairs = [(i, i + gap) for i in range(0, n - gap, step)][:limit]
    (out / "images").mkdir(parents=True, exist_ok=True)
    K = np.asarray(seq.K, np.float64)
    names = {}
    for i in sorted({i for p in pairs for i in p}):
        img = read_image(seq.frames[i].image)
        if seq.dist is not None and np.any(seq.dist):
            img = cv2.undistort(img, K, np.asarray(seq.dist, np.float64))
        names[i] = f"{i:05d}.png"
        cv2.imwrite(str(out / "images" / names[i]), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    lines = []
    k = " ".join(f"{v:.10g}" for v in K.ravel())
    for i, j in pairs:
        T = np.linalg.inv(seq.frames[j].T_world_cam) @ seq.frames[i].T_world_cam
        t = " ".join(f"{v:.10g}" for v in T.ravel())
        lines.append(f"{names[i]} {names[j]} 0 0 {k} {k} {t}")
    tmp = out / "pairs_with_gt.txt.tmp"
    tmp.write_text(f"# {seq.name}: frames (i, i + {gap}), every {step}\n" + "\n".join(lines) + "\n")
    tmp.replace(out / "pairs_with_gt.txt")
    return len(pairs)


if __name__ == "__main__":
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("sequence", help="TUM / KITTI / slambook2 folder (rord.eval.sequences)")
    ap.add_argument("--out", required=True, help="folder for pairs_with_gt.txt and images/")
    ap.add_argument("--gap", type=int, default=10, help="frames between the two images")
    ap.add_argument("--step", type=int, default=1, help="first frames this far apart")
    ap.add_argument("--limit", type=int, default=None, help="at most this many pairs")
    args = ap.parse_args()
    try:
        n = write_pose_set(args.sequence, Path(args.out), args.gap, args.step, args.limit)
    except RordError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
    print(f"{args.out}/pairs_with_gt.txt: {n} pairs")
