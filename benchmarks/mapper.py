"""COLMAP's mappers on one database under option variants and random seeds: time, registered
images and pose AUC, so the mapper's own spread is measured apart from the matches.

The database is one a benchmark run wrote (``sift.db`` or ``database.db`` under
``WORK/runs/…``); its images and ground truth come from that benchmark's own preparation,
so the turned copies and their names are the run's:

    # a collection of benchmarks/reconstruct.py
    python benchmarks/mapper.py --database W/runs/duck-queen-uniform-1024-0/default/database.db \\
        --benchmark reconstruct --collections DIR --scene duck-queen --setting uniform --work W
    # N frames of benchmarks/scale.py
    python benchmarks/mapper.py --database W/runs/200-asshot/default/sift.db --seeds 0 1 2 \\
        --variants colmap ratio1.4 --benchmark scale --collection DIR/scale-7scenes --n 200 \\
        --setting asshot --work W --stride 2

Variants (``--variants``), the incremental mapper's: ``colmap`` (COLMAP's options),
``ratio1.4`` (global bundle adjustment after 40 % growth: rord's ``INCREMENTAL_CONF``),
``ratio2``, ``redundant`` (``ba_global_ignore_redundant_points3D``), ``ratio1.4+redundant``,
``tri8`` / ``fwd0.99`` (initial pair: ``init_min_tri_angle`` 8°, ``init_max_forward_motion``
0.99). COLMAP 4's global mapper: ``global`` (its options) and ``global-`` with parts joined by
``+``: ``ba1`` (one round of bundle adjustment and retriangulation, not three), ``tracks``
(tracks chosen until each image has 300, not all: rord's ``GLOBAL_CONF``), ``iterative``
(bundle adjustment by iterative Schur with a Schur-Jacobi preconditioner, not sparse
Cholesky), ``calibrated`` (COLMAP's view-graph calibration first: focal lengths from the
fundamental matrices, as COLMAP advises where no camera has a focal-length prior). Each run is
timed alone, on ``--threads`` threads.
"""

from __future__ import annotations

import argparse
import functools
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from rord.conf import merge_conf  # noqa: E402

VARIANTS = {
    "colmap": {},
    "ratio1.4": {"ba_global_frames_ratio": 1.4, "ba_global_points_ratio": 1.4},
    "ratio2": {"ba_global_frames_ratio": 2.0, "ba_global_points_ratio": 2.0},
    "redundant": {"mapper": {"ba_global_ignore_redundant_points3D": True}},
    "ratio1.4+redundant": {
        "ba_global_frames_ratio": 1.4,
        "ba_global_points_ratio": 1.4,
        "mapper": {"ba_global_ignore_redundant_points3D": True},
    },
    "tri8": {"mapper": {"init_min_tri_angle": 8.0}},
    "fwd0.99": {"mapper": {"init_max_forward_motion": 0.99}},
    "pose15": {"mapper": {"abs_pose_min_num_inliers": 15}},
    "structless": {"structure_less_registration_fallback": True},
    "pose15+structless": {
        "structure_less_registration_fallback": True,
        "mapper": {"abs_pose_min_num_inliers": 15},
    },
}
# COLMAP 4's global mapper (GlobalPipelineOptions fields; ``mapper`` = GlobalMapperOptions),
# each variant the union of its parts
GLOBAL_PARTS = {
    "ba1": {"mapper": {"ba_num_iterations": 1}},
    "tracks": {"mapper": {"track_required_tracks_per_view": 300}},
    "iterative": {"mapper": {"bundle_adjustment": {"ceres": {"solver_options": {
        "linear_solver_type": "ITERATIVE_SCHUR", "preconditioner_type": "SCHUR_JACOBI"}}}}},
    "calibrated": {"calibrate": True},
}  # fmt: skip
GLOBAL_VARIANTS = {
    name: functools.reduce(
        lambda a, b: merge_conf(a, b, strict=False), (GLOBAL_PARTS[k] for k in parts), {}
    )
    for name, parts in {
        "global": (),
        "global-ba1": ("ba1",),
        "global-tracks": ("tracks",),
        "global-tracks+ba1": ("tracks", "ba1"),
        "global-iterative": ("iterative",),
        "global-tracks+iterative": ("tracks", "iterative"),
        "global-calibrated": ("calibrated",),
        "global-calibrated+iterative": ("calibrated", "iterative"),
        "global-tracks+calibrated+iterative": ("tracks", "calibrated", "iterative"),
    }.items()
}


def prepared(args: argparse.Namespace) -> tuple[Path, dict, dict, tuple]:
    """(images, ground truth, turns, AUC thresholds) of the run the database belongs to."""
    if args.benchmark == "reconstruct":
        import reconstruct as rb

        coll = Path(args.collections) if args.collections else None
        rb.SCENE_ORDER[:] = rb.list_scenes(coll)
        gt = {rb.jpg_name(k): v for k, v in rb.read_gt(args.scene, coll).items()}
        images, turns = rb.prepare(
            args.scene, args.setting, args.max_edge, args.seed, Path(args.work), coll
        )
        return images, gt, turns, rb.THRESHOLDS
    import scale as sb

    images, gt, turns = sb.prepare(
        Path(args.collection), args.n, args.setting, args.max_edge, args.seed,
        Path(args.work), args.stride,
    )  # fmt: skip
    return images, gt, turns, sb.THRESHOLDS


def map_once(db: Path, images: Path, variant: str, seed: int, threads: int) -> tuple[Path, float]:
    import pycolmap

    from rord.pipelines.colmap import quiet

    out = Path(tempfile.mkdtemp(prefix="mapper-"))
    glob = variant in GLOBAL_VARIANTS
    conf = dict(GLOBAL_VARIANTS[variant] if glob else VARIANTS[variant])
    Options = pycolmap.GlobalPipelineOptions if glob else pycolmap.IncrementalPipelineOptions
    calibrate = conf.pop("calibrate", False)
    opts = Options(conf)
    opts.random_seed, opts.num_threads = seed, threads
    t0 = time.perf_counter()
    scratch = Path(tempfile.mkdtemp(prefix="mapper-db-"))
    try:
        with quiet(pycolmap):
            if calibrate:  # COLMAP's focal lengths from the fundamental matrices, on a copy
                db = Path(shutil.copy(db, scratch / "calibrated.db"))
                cal = pycolmap.ViewGraphCalibrationOptions()
                cal.random_seed = seed
                pycolmap.calibrate_view_graph(str(db), cal)
            run = pycolmap.global_mapping if glob else pycolmap.incremental_mapping
            run(str(db), str(images), str(out), options=opts)
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    return out, time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--database", required=True, help="a run's sift.db or database.db")
    ap.add_argument(
        "--variants",
        nargs="+",
        default=["colmap", "ratio1.4"],
        choices=[*VARIANTS, *GLOBAL_VARIANTS],
    )
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2, 3, 4])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--max-edge", type=int, default=1024)
    ap.add_argument("--seed", type=int, default=0, help="the benchmark run's turn seed")
    ap.add_argument("--benchmark", choices=("reconstruct", "scale"), required=True)
    ap.add_argument("--work", required=True, help="the benchmark run's work folder")
    ap.add_argument("--setting", required=True)
    ap.add_argument("--collections", default=None, help="reconstruct: the collections folder")
    ap.add_argument("--scene", default=None, help="reconstruct: the collection")
    ap.add_argument("--collection", default=None, help="scale: the collection folder")
    ap.add_argument("--n", type=int, default=None, help="scale: the number of frames")
    ap.add_argument("--stride", type=int, default=1, help="scale: every k-th frame")
    args = ap.parse_args()
    from rord.eval.collections import collection_auc, read_models

    if args.benchmark == "reconstruct" and args.scene is None:
        raise SystemExit("--benchmark reconstruct needs --scene")
    if args.benchmark == "scale" and (args.collection is None or args.n is None):
        raise SystemExit("--benchmark scale needs --collection and --n")
    db = Path(args.database)
    if not db.is_file():
        raise SystemExit(f"no database {db}")
    images, gt, turns, thresholds = prepared(args)
    print("| variant | seed | registered | largest | AUC@5 | AUC@10 | AUC@20 | mapping s |")
    print("|---|---|---|---|---|---|---|---|")
    for variant in args.variants:
        aucs = []
        for seed in args.seeds:
            out, took = map_once(db, images, variant, seed, args.threads)
            try:
                models = read_models(out)
                ev = collection_auc(models, gt, turns, thresholds)
            finally:
                shutil.rmtree(out, ignore_errors=True)
            largest = models[0].num_reg_images() if models else 0
            auc = " | ".join(f"{a:.3f}" for a in ev["auc"])
            print(f"| {variant} | {seed} | {ev['registered']} | {largest} | {auc} | {took:.1f} |")
            aucs.append(ev["auc"][1])
        print(f"| {variant} | mean | | | | {np.mean(aucs):.3f} | | |", flush=True)


if __name__ == "__main__":
    main()
