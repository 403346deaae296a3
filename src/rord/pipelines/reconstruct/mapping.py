"""COLMAP's mapper into a model folder for ``reconstruct``: seeded attempts, the other mapper
after a bad start, the best attempt kept; and the chosen model placed as ``OUT/sparse``."""

from __future__ import annotations

import os
import shutil
import time
import uuid
from pathlib import Path

from rord.pipelines import colmap

# a bad mapper start leaves most images out (KITTI 01: 2–4 of 26); a model missing a few (an
# image of another scene, a view SIFT cannot match: duck-queen's 10 of 14, KITTI's 25 of 26) is
# what a new start rarely changes, and one more mapping costs 315 s at 500 images
RETRY_BELOW = 2 / 3
CHEAP_MAP_S = 30.0  # a mapping this quick is worth another start whenever images are left out


def map_attempts(
    database: Path,
    root: Path,
    sparse: Path,
    expected: int,
    mapper: str,
    mapper_options: dict | None,
    attempts: int,
    refine: bool,
    fallback: bool = True,
) -> dict:
    """COLMAP's ``mapper`` on ``database`` into ``sparse``, each attempt with its own random
    seed (a rerun maps alike) → {models, attempts, mapper used}. While images are left out it
    runs again, up to ``attempts`` times, if the attempt was cheap (under ``CHEAP_MAP_S``) or
    its largest model holds less than ``RETRY_BELOW`` of the ``expected`` images (a bad start);
    after a bad start the next attempt is the other mapper (incremental ↔ global) unless
    ``fallback`` is off. The best attempt is kept: most images in the largest model, then in
    all, then the most points. The start decides whole collections: on KITTI 01 (forward motion,
    26 frames) 3 of 5 incremental seeds registered 0–4 images (one database), where the global
    mapper registered all 26 with every seed (AUC@10 0.83, against 0.84 for the incremental runs
    that worked). ``mapper_options`` are the named mapper's; from ``colmap.LARGE_COLLECTION``
    images the incremental one also takes ``colmap.INCREMENTAL_CONF``."""
    other = {"incremental": "global", "global": "incremental"}
    best, tries, kind, seeds = None, 0, mapper, {}
    for tries in range(1, attempts + 1):
        tmp = sparse.with_name(f"{sparse.name}.try{tries}")
        seed = seeds[kind] = seeds.get(kind, -1) + 1
        options = {"random_seed": seed}
        if kind == "incremental" and expected >= colmap.LARGE_COLLECTION:
            options |= colmap.INCREMENTAL_CONF
        if kind == mapper:  # the user's options are for the mapper named
            options |= dict(mapper_options or {})
        t0 = time.perf_counter()
        models = map_models(database, root, tmp, kind, options, refine=refine)
        took = time.perf_counter() - t0
        largest = len(models[0]["registered"]) if models else 0
        score = (
            largest,
            len({n for m in models for n in m["registered"]}),
            models[0]["points3D"] if models else 0,
        )
        if best is None or score > best[0]:
            if best is not None:
                shutil.rmtree(best[1], ignore_errors=True)
            best = (score, tmp, models, kind)
        else:
            shutil.rmtree(tmp, ignore_errors=True)
        bad = largest < RETRY_BELOW * expected
        if largest >= expected or (not bad and took >= CHEAP_MAP_S):
            break
        if bad and fallback and other[kind] not in seeds:
            kind = other[kind]
        elif kind != mapper:
            kind = mapper
    _, tmp, models, used = best
    if sparse.exists():
        shutil.rmtree(sparse)
    os.replace(tmp, sparse)
    for m in models:
        m["path"] = m["path"].replace(str(tmp), str(sparse), 1)
    return {"models": models, "attempts": tries, "mapper": used}


def place(src: Path, dst: Path, models: list[dict]) -> None:
    """The chosen model folder as ``dst`` (a copy, replaced atomically); ``models``' paths too."""
    tmp = dst.with_name(f".{dst.name}.{uuid.uuid4().hex[:8]}.tmp")
    try:
        shutil.copytree(src, tmp)
        if dst.exists():
            shutil.rmtree(dst)
        os.replace(tmp, dst)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    for m in models:
        m["path"] = (
            str(dst / Path(m["path"]).relative_to(src)) if m["path"] != str(src) else str(dst)
        )


def map_models(
    database: Path, root: Path, sparse: Path, kind: str, options: dict | None, refine: bool
) -> list[dict]:
    """COLMAP's mapper into a temporary folder; one model's files go straight into ``sparse``,
    several into ``sparse/0``, ``sparse/1`` … (largest first); then moved into place. Intrinsics
    are refined (``refine``) unless they were given: EXIF focal lengths are a prior. A model
    whose images all lie in a larger one (COLMAP keeps such a failed start) is dropped."""
    tmp = sparse.with_name(f".{sparse.name}.{uuid.uuid4().hex[:8]}.tmp")
    try:
        rows, seen = [], set()
        for r in colmap.reconstruct(database, root, tmp, options or None, refine, kind):
            if set(r["registered"]) <= seen:
                shutil.rmtree(tmp / str(r["model"]))
                continue
            seen |= set(r["registered"])
            rows.append(r)
        if len(rows) == 1:
            only = tmp / str(rows[0]["model"])
            for p in only.iterdir():
                os.replace(p, tmp / p.name)
            only.rmdir()
            rows[0]["path"] = str(sparse)
        else:
            staging = tmp / ".order"
            staging.mkdir()
            for k, r in enumerate(rows):  # renumber largest first
                os.replace(tmp / str(r["model"]), staging / str(k))
            for p in staging.iterdir():
                os.replace(p, tmp / p.name)
            staging.rmdir()
            for k, r in enumerate(rows):
                r["model"], r["path"] = k, str(sparse / str(k))
        if sparse.exists():
            shutil.rmtree(sparse)
        os.replace(tmp, sparse)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return rows
