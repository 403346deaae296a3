"""COLMAP's mapper into a model folder for ``reconstruct``: seeded attempts, the other mapper
after a bad start, the best attempt kept; the chosen model placed as ``OUT/sparse``, with the
collection's byte-identical copies posed as their originals."""

from __future__ import annotations

import os
import shutil
import uuid
from pathlib import Path

import numpy as np

from rord.conf import merge_conf
from rord.geometry.pose import rotation_error_deg
from rord.pipelines import colmap
from rord.pipelines.pairs import connected_groups

# a bad mapper start leaves most images out (KITTI 01: 2–4 of 26); a model missing a few (an
# image of another scene, a view SIFT cannot match: duck-queen's 10 of 14, KITTI's 25 of 26) is
# what a new start rarely changes, and one more mapping costs 315 s at 500 images
RETRY_BELOW = 2 / 3
MIN_GROUP = 10  # COLMAP's min_model_size: a smaller group gives no model of its own anyway
# below colmap.LARGE_COLLECTION images a mapping takes seconds and is worth another start
# whenever images are left out; larger ones start again only after a bad start. (It was a time,
# 30 s: on a loaded machine SIFT's mapping of KITTI 01 with quarter turns took 42 s, was not
# repeated, and its 22 of 26 images at AUC@10 0.119 were kept, where COLMAP had 26 at 0.824.)
# a model with the learned matches may disagree with SIFT's own on the images both register by
# this much (median relative rotation) at most: runs that kept SIFT's poses agreed to 0.01–0.9°;
# one whose weak learned links (15–19 inliers) bent it, 14/14 registered at AUC@10 0.232
# against SIFT's 10/14 at 0.442 (duck-queen as shot), by 5.2°
AGREE_DEG = 2.0
# an attempt whose largest model has more than this share of its cameras bogus (COLMAP's own
# test: colmap.camera_faults) traded the intrinsics for structure: on 6 TUM frames 2 cm apart
# 4 of 6 seeds gave 3–6 bogus cameras of 6 at 50–75° median pose error, the other 2 none at 2.2°
BOGUS_SHARE = 0.1
# so did one whose focal lengths of one lens spread more than this (colmap.camera_faults): KITTI
# 01 with quarter turns, SIFT's incremental starts on one database: spread 1.22–1.40 at AUC@10
# 0.119–0.286, where COLMAP's global mapper on it gave 0.80 at 1.02; good models within 1.023
FOCAL_SPREAD = 1.1
# the incremental mapper's attempts after its first: an image is registered on 15 2D–3D inliers
# (COLMAP's own 30 on the first). Each seed of COLMAP's options ended duck-queen with uniform
# turns at the same 6 of 14 images (6 of 6 seeds; COLMAP's unseeded runs 6, 7, rarely 10); 15
# gave 10 of 14 with each of 3 seeds. The first attempt stays COLMAP's, so a collection it maps whole
# is mapped as COLMAP maps it
RETRY_INCREMENTAL_CONF: dict = {"mapper": {"abs_pose_min_num_inliers": 15}}


def disagreement_deg(
    rotations: dict[str, np.ndarray], reference: dict[str, np.ndarray]
) -> float | None:
    """The median angle between two models' relative rotations over every pair of images both
    register (name → world-to-camera rotation each); None under three shared images."""
    common = sorted(set(rotations) & set(reference))
    if len(common) < 3:
        return None
    errs = [
        rotation_error_deg(rotations[b] @ rotations[a].T, reference[b] @ reference[a].T)
        for i, a in enumerate(common)
        for b in common[i + 1 :]
    ]
    return float(np.median(errs))


def other_mapper(kind: str) -> str:
    """incremental ↔ global."""
    return "global" if kind == "incremental" else "incremental"


def mapper_for(mapper: str, expected: int) -> str:
    """The mapper a ``mapper`` setting runs for ``expected`` images: 'auto' is COLMAP's global
    mapper from ``colmap.GLOBAL_FROM`` images, its incremental one below."""
    if mapper != "auto":
        return mapper
    return "global" if expected >= colmap.GLOBAL_FROM else "incremental"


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
    reference: dict[str, np.ndarray] | None = None,
) -> dict:
    """COLMAP's ``mapper`` on ``database`` into ``sparse``, each attempt with its own random
    seed (a rerun maps alike) → {models, attempts, mapper used}. While images are left out it
    runs again, up to ``attempts`` times, if the collection is small (under
    ``colmap.LARGE_COLLECTION`` images) or its largest model holds less than ``RETRY_BELOW`` of
    the ``expected`` images (a bad start);
    after a bad start the next attempt is the other mapper (incremental ↔ global) unless
    ``fallback`` is off and the cameras are sane. The best attempt is kept: most images in the
    largest model, then in all, then the most points. The start decides whole collections: on
    KITTI 01 (forward motion, 26 frames) 3 of 5 incremental seeds registered 0–4 images (one
    database), where the global mapper registered all 26 with every seed (AUC@10 0.83, against
    0.84 for the incremental runs that worked). ``mapper_options`` are the named mapper's,
    merged over what a large collection (``colmap.LARGE_COLLECTION`` images) takes:
    ``colmap.INCREMENTAL_CONF`` for the incremental mapper, ``colmap.GLOBAL_CONF`` for the
    global one; a global attempt under ``GLOBAL_CONF`` whose cameras come out faulty is followed
    by the global mapper with COLMAP's own options (1,000 video frames: 187 bogus cameras capped,
    45 not). ``reference`` (the rotations of SIFT's own model): an attempt whose largest
    model disagrees with it by more than ``AGREE_DEG`` ranks below every one that agrees and
    counts as a bad start; the result says whether the kept one agrees (``agrees``). So does
    one whose cameras are bogus (more than ``BOGUS_SHARE`` of them) or whose focal lengths
    drift (``FOCAL_SPREAD``); the result holds the kept one's (``bogus_cameras``,
    ``focal_spread``)."""
    best, tries, kind, seeds = None, 0, mapper, {}
    large = capped = expected >= colmap.LARGE_COLLECTION
    for tries in range(1, attempts + 1):
        tmp = sparse.with_name(f"{sparse.name}.try{tries}")
        seed = seeds[kind] = seeds.get(kind, -1) + 1
        options = {"random_seed": seed}
        if large:
            global_conf = colmap.GLOBAL_CONF if capped else {}  # {}: a capped start was faulty
            large_conf = colmap.INCREMENTAL_CONF if kind == "incremental" else global_conf
            options = merge_conf(options, large_conf, strict=False)
        if kind == "incremental" and seed > 0:
            options = merge_conf(options, RETRY_INCREMENTAL_CONF, strict=False)
        if kind == mapper:  # the user's options are for the mapper named
            options = merge_conf(options, mapper_options, strict=False)
        models = map_models(database, root, tmp, kind, options, refine=refine)
        largest = len(models[0]["registered"]) if models else 0
        off = None
        if reference is not None and models:
            off = disagreement_deg(colmap.model_rotations(models[0]["path"]), reference)
        agrees = off is None or off <= AGREE_DEG
        bogus, spread = colmap.camera_faults(models[0]["path"], database) if models else (0, 1.0)
        sane = bogus <= BOGUS_SHARE * largest and spread <= FOCAL_SPREAD
        score = (
            agrees and sane,
            largest,
            len({n for m in models for n in m["registered"]}),
            -bogus,
            0.0 if sane else -spread,  # among sane attempts a spread of 1.004 or 1.011 is noise
            models[0]["points3D"] if models else 0,
        )
        if best is None or score > best[0]:
            if best is not None:
                shutil.rmtree(best[1], ignore_errors=True)
            best = (score, tmp, models, kind, off, agrees, (bogus, spread))
        else:
            shutil.rmtree(tmp, ignore_errors=True)
        bad = largest < RETRY_BELOW * expected or not agrees or not sane
        if not bad and (largest >= expected or large):
            break
        if kind == "global" and capped and not sane:
            capped = False  # the track cap's failure: the global mapper again, COLMAP's options
            continue
        # faulty cameras send even SIFT's mapping under a learned matcher to the other mapper
        # (fallback off): there the learned matcher cannot help, SIFT registered the images
        if bad and (fallback or not sane) and other_mapper(kind) not in seeds:
            kind = other_mapper(kind)
        elif kind != mapper:
            kind = mapper
    _, tmp, models, used, off, agrees, (bogus, spread) = best
    models, rescued = _map_groups(
        database, root, tmp, models, mapper, mapper_options, expected, refine, fallback
    )
    if sparse.exists():
        shutil.rmtree(sparse)
    os.replace(tmp, sparse)
    for m in models:
        m["path"] = m["path"].replace(str(tmp), str(sparse), 1)
    info = {"models": models, "attempts": tries, "mapper": used, "groups_mapped": rescued}
    info["uncapped"] = large and not capped  # the global mapper ran again without the cap
    info |= {"bogus_cameras": bogus, "focal_spread": round(spread, 4)}  # of the kept attempt
    if reference is not None:
        info |= {"agrees": agrees, "disagreement_deg": off}
    return info


def verified_groups(database: Path, min_inliers: int = 30) -> list[list[str]]:
    """The images of each connected group of verified pairs (≥ ``min_inliers``, the inliers
    COLMAP needs to register an image), largest first: the scenes of a folder that holds
    several. At 15, two false learned pairs (15 and 16 inliers) joined KITTI 01's 26 frames to
    7-Scenes and duck-queen in one group."""
    from rord.pipelines.colmap.sift import verified_counts

    edges = [tuple(k) for k, n in verified_counts(database).items() if n >= min_inliers]
    return connected_groups(sorted({n for e in edges for n in e}), edges)


def _map_groups(
    database: Path,
    root: Path,
    folder: Path,
    models: list[dict],
    mapper: str,
    mapper_options: dict | None,
    expected: int,
    refine: bool,
    fallback: bool,
) -> tuple[list[dict], int]:
    """Each group of verified pairs (a scene of the folder) of at least ``MIN_GROUP`` images
    that the models leave mostly out, mapped alone: COLMAP maps a second scene only after the
    first, and one failed start there loses it whole (KITTI 01's 26 frames beside 100 of
    7-Scenes and duck-queen's 14: 0 of 26 registered). Its models join ``models`` in
    ``folder`` (renumbered largest first). Returns (models, groups mapped)."""
    done = {n for m in models for n in m["registered"]}
    todo = [
        g
        for g in verified_groups(database)
        if len(g) >= MIN_GROUP and len(done & set(g)) < RETRY_BELOW * len(g)
    ]
    if not todo:
        return models, 0
    parts = [(folder, models)]
    for k, group in enumerate(todo):
        kinds = [mapper, other_mapper(mapper)] if fallback else [mapper]
        best = None
        for kind in kinds:
            sub = folder.with_name(f"{folder.name}.group{k}.{kind}")
            options = {"random_seed": 0, "image_names": list(group)}
            if kind == mapper:
                options |= dict(mapper_options or {})
            got = map_models(database, root, sub, kind, options, refine=refine)
            largest = len(got[0]["registered"]) if got else 0
            if best is None or largest > best[0]:
                if best is not None:
                    shutil.rmtree(best[1], ignore_errors=True)
                best = (largest, sub, got)
            else:
                shutil.rmtree(sub, ignore_errors=True)
            if largest >= RETRY_BELOW * len(group):
                break
        if best[2]:
            parts.append((best[1], best[2]))
        else:
            shutil.rmtree(best[1], ignore_errors=True)
    return _gather(parts, folder), len(todo)


def _gather(parts: list[tuple[Path, list[dict]]], folder: Path) -> list[dict]:
    """The models of several mapper outputs as one folder's ``0``, ``1`` … (largest first)."""
    staging = folder.with_name(f".{folder.name}.{uuid.uuid4().hex[:8]}.gather")
    staging.mkdir()
    rows = sorted((m for _, ms in parts for m in ms), key=lambda m: -len(m["registered"]))
    for k, m in enumerate(rows):
        os.replace(m["path"], staging / str(k))
        m["model"], m["path"] = k, str(folder / str(k))
    for p, _ in parts:
        shutil.rmtree(p, ignore_errors=True)
    os.replace(staging, folder)
    return rows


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


def add_copies(path: str | Path, copies: dict[str, str]) -> list[str]:
    """Byte-identical copies (copy → the file it repeats) into a model folder, each with its
    original's camera and pose, where the model registers the original; they observe no
    points. The folder (one model's files) is written beside itself and moved into place.
    Returns the copies the model holds (ones already there included: a second call changes
    nothing)."""
    import pycolmap  # present: the model was mapped with it

    path = Path(path)
    rec = pycolmap.Reconstruction(str(path))
    posed = {im.name: im for im in rec.images.values() if im.has_pose}
    held = [c for c in copies if c in posed]
    todo = [(c, posed[o]) for c, o in copies.items() if c not in posed and o in posed]
    if not todo:
        return held
    next_id = max(rec.images, default=0) + 1
    for k, (name, src) in enumerate(todo):
        image = pycolmap.Image(name=name, camera_id=src.camera_id, image_id=next_id + k)
        rec.add_image_with_trivial_frame(image, src.cam_from_world())
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.tmp")
    try:
        tmp.mkdir()
        rec.write(str(tmp))
        shutil.rmtree(path)
        os.replace(tmp, path)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return held + [c for c, _ in todo]


def pose_copies(models: list[dict], copies: dict[str, str]) -> None:
    """Each byte-identical copy (copy → the file it repeats) into the model that registered its
    original, at the original's pose: the mapping leaves copies out (a pair of zero baseline, a
    retrieval neighbour of no use), but a user asks for a pose per file, and COLMAP's own
    pipeline registers both. ``models``' rows are updated."""
    for m in models:
        inside = set(m["registered"])
        mine = {c: o for c, o in copies.items() if o in inside}
        if mine:
            m["registered"] = sorted(inside | set(add_copies(m["path"], mine)))
            m["registered_images"] = len(m["registered"])
