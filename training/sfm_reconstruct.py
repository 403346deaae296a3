"""Reconstruct the multi-view folders of the train pool once with COLMAP (pycolmap), offline.

Each folder gets <out>/<folder>/database.db, <out>/<folder>/sparse/<k>/ (cameras, images,
points3D .bin) and <out>/<folder>/images, a link to the photos: COLMAP's own SIFT, exhaustive matching, incremental mapping, one thread, fixed
seed. `rord train --sfm <out>` then reads the sparse models for real multi-view correspondences.

strecha_epfl is never reconstructed: its scenes are the strecha_mvs benchmark's. openmvg_360
(equirectangular) and the single-photo folders (urban100, sunhays80) are not multi-view sets.

    python training/sfm_reconstruct.py --pool ../shared/data/train_pool --out /work/sfm_cache
"""

from __future__ import annotations

import argparse
import json
import shutil
import time
from pathlib import Path

import pycolmap

FOLDERS = [
    "opensfm_berlin",
    "alicevision_buddha",
    "openmvg_sceaux",
    "hloc_sacre_coeur",
    "alicevision_monstree",
    "opensfm_lund",
    "ngp_fox",
    "openmvg_drone",
]
EXCLUDED = {"strecha_epfl"}  # same scenes as the strecha_mvs benchmark
# short-baseline or sparse sets that COLMAP's default initialisation (16° triangulation angle,
# 100 inliers) leaves at 2–3 images: one camera for the set and a looser start
RELAXED = {"opensfm_lund", "alicevision_buddha"}


def reconstruct(images: Path, out: Path, threads: int, seed: int, relaxed: bool = False) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    db = out / "database.db"
    if db.exists():
        db.unlink()
    sparse = out / "sparse"
    if sparse.exists():
        shutil.rmtree(sparse)
    sparse.mkdir()
    link = out / "images"  # COLMAP's layout, so `rord train --sfm` finds the photos
    if link.is_symlink() or link.exists():
        link.unlink()
    link.symlink_to(images.resolve(), target_is_directory=True)
    t0 = time.time()
    ex = pycolmap.FeatureExtractionOptions()
    ex.num_threads = threads
    ex.sift.max_num_features = 8192
    mode = pycolmap.CameraMode.SINGLE if relaxed else pycolmap.CameraMode.AUTO
    pycolmap.extract_features(db, images, camera_mode=mode, extraction_options=ex)
    mo = pycolmap.FeatureMatchingOptions()
    mo.num_threads = threads
    pycolmap.match_exhaustive(db, matching_options=mo)
    po = pycolmap.IncrementalPipelineOptions()
    po.num_threads = threads
    po.random_seed = seed
    po.min_model_size = 3
    po.mapper.random_seed = seed
    po.triangulation.random_seed = seed
    if relaxed:
        po.mapper.init_min_tri_angle = 4.0
        po.mapper.init_min_num_inliers = 50
        po.mapper.abs_pose_min_num_inliers = 15
    models = pycolmap.incremental_mapping(db, images, sparse, po)
    summary = {
        "images": len(list(images.glob("*.jpg"))),
        "relaxed": relaxed,
        "seconds": round(time.time() - t0, 1),
        "models": {
            str(k): {
                "registered": r.num_reg_images(),
                "points3D": r.num_points3D(),
                "mean_track_length": round(r.compute_mean_track_length(), 2),
                "mean_reprojection_error": round(r.compute_mean_reprojection_error(), 3),
            }
            for k, r in models.items()
        },
    }
    return summary


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--pool", type=Path, default=Path("../shared/data/train_pool"))
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--folders", nargs="*", default=FOLDERS)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    bad = EXCLUDED.intersection(args.folders)
    if bad:
        raise SystemExit(f"refusing {sorted(bad)}: benchmark scenes")
    report = {}
    log = args.out / "reconstruction.json"
    if log.is_file():
        report = json.loads(log.read_text())
    for f in args.folders:
        if f in report and (args.out / f / "sparse" / "0").is_dir():
            continue  # done in an earlier run (delete its folder to redo it)
        s = reconstruct(args.pool / f, args.out / f, args.threads, args.seed, f in RELAXED)
        report[f] = s
        print(f, json.dumps(s), flush=True)
        args.out.mkdir(parents=True, exist_ok=True)
        log.write_text(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
