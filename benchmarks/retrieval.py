"""Retrieval at any rotation (issue #30): recall of the truly overlapping pairs.

Per scene (the collections of ``benchmarks/reconstruct.py``), resized to ``--max-edge``: the
truth is every pair COLMAP's own exhaustive pipeline verifies with at least ``--min-inliers``
inliers on the images as shot. Retrieval (``rord.pipelines.retrieval``: VLAD of COLMAP's SIFT
over a codebook trained on the collection) proposes each image's K nearest; recall@K is the
share of true pairs among the union of those proposals ("per image": each image's true partners
among its own K nearest, out of min(K, its partners)), as shot and with every image turned by a
seeded uniform angle, beside the share of all pairs proposed (what matching then costs).

    python benchmarks/retrieval.py --collections /work/collections --work /tmp/ret --k 5 10 20
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import localize as lb  # noqa: E402  (writing resized and turned copies)
import reconstruct as rb  # noqa: E402  (the collections)

from rord.pipelines.colmap import quiet  # noqa: E402
from rord.pipelines.retrieval import collection_vectors, retrieval_pairs  # noqa: E402


def true_pairs(images: Path, work: Path, min_inliers: int) -> set[frozenset]:
    import pycolmap

    db = work / "exhaustive.db"
    if not db.is_file():
        tmp = work / "exhaustive.db.tmp"
        tmp.unlink(missing_ok=True)
        with quiet(pycolmap):
            pycolmap.extract_features(tmp, images, camera_mode=pycolmap.CameraMode.AUTO)
            pycolmap.match_exhaustive(tmp)
        tmp.rename(db)
    return verified_pairs(db, min_inliers)


def verified_pairs(db: Path, min_inliers: int) -> set[frozenset]:
    """The pairs of a COLMAP database verified with at least ``min_inliers`` inliers (0: every
    pair it matched)."""
    from rord.pipelines.colmap.sift import verified_counts

    return {k for k, n in verified_counts(db).items() if n >= min_inliers}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--collections", type=Path, default=None)
    ap.add_argument("--scenes", nargs="*", default=None)
    ap.add_argument("--work", type=Path, required=True)
    ap.add_argument("--k", type=int, nargs="*", default=[5, 10, 20])
    ap.add_argument("--max-edge", type=int, default=1024)
    ap.add_argument("--min-inliers", type=int, default=30)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    scenes = args.scenes or rb.list_scenes(args.collections)
    head = " | ".join(f"recall@{k} | per image@{k} | pairs@{k}" for k in args.k)
    print(f"| scene | images | true pairs | setting | {head} | s/image |")
    print("|---|---|---|---|" + "---|---|---|" * len(args.k) + "---|")
    for scene in scenes:
        src = {rb.jpg_name(p.name): p for p in rb.scene_images(scene, args.collections)}
        w = args.work / scene
        shot = lb.write_images(src, w / "asshot", args.max_edge, {})
        truth = true_pairs(shot, w, args.min_inliers)
        rng = np.random.default_rng([args.seed, scenes.index(scene)])
        turns = {n: float(rng.uniform(0, 360)) for n in src}
        turned = lb.write_images(src, w / "uniform", args.max_edge, turns)
        n_all = len(src) * (len(src) - 1) // 2
        for setting, folder in (("asshot", shot), ("uniform", turned)):
            t0 = time.perf_counter()
            names, vecs, _ = collection_vectors({n: folder / n for n in src}, progress=False)
            secs = (time.perf_counter() - t0) / len(names)
            cells = []
            sim = vecs @ vecs.T
            np.fill_diagonal(sim, -np.inf)
            for k in args.k:
                got = {frozenset(p) for p in retrieval_pairs(names, vecs, k)}
                rec = len(got & truth) / max(1, len(truth))
                # per image: its true partners among its own K nearest, out of min(K, partners)
                hits = []
                for i, n in enumerate(names):
                    part = {m for m in names if frozenset((n, m)) in truth}
                    if part:
                        top = {names[j] for j in np.argsort(-sim[i])[:k]}
                        hits.append(len(top & part) / min(k, len(part)))
                cells.append(f"{rec:.3f} | {np.mean(hits):.3f} | {len(got) / n_all:.2f}")
            print(f"| {scene} | {len(src)} | {len(truth)} | {setting} | {' | '.join(cells)} "
                  f"| {secs:.2f} |", flush=True)  # fmt: skip


if __name__ == "__main__":
    main()
