"""Photos to a COLMAP model in one call (issue #21 part 4), hloc style: ``reconstruct(images, out,
conf) -> Path``.

Stages, each writing its output atomically into ``out`` and recorded in ``out/reconstruct.json``
(a rerun skips the finished ones; a rerun with other settings refuses, as the stores do):

1. ``orient``  → ``orientation.txt`` (``rord.pipelines.rotation.orient``; skipped with
   ``orient=False``, the plain upright pipeline);
2. ``extract`` → ``features.h5``, each image turned upright by its orientation, keypoints in the
   original pixels (``rord.pipelines.stores.oriented``; resumes by parts; on Dask workers with
   ``scheduler`` / ``workers``);
3. ``pairs``   → ``pairs.txt``: exhaustive up to ``exhaustive_max`` images, else sequential;
4. ``match``   → ``matches.h5``: LightGlue / LighterGlue on the store, or rord's own store matcher
   at the rotation the orientation implies (``rord.pipelines.stores.glue``);
5. ``verify``  → ``database.db`` (COLMAP's two-view geometry, ``rord.pipelines.colmap``);
6. ``map``     → ``sparse/`` (one model) or ``sparse/0``, ``sparse/1`` … (the collection split),
   COLMAP's incremental mapper; then ``summary.json`` and the one-screen ``summary.txt``.

Image names are as in ``images``, cameras in the pixels of the files as given (the keypoints are
in the original pixels, whatever turn the extractor saw).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import shutil
import time
import uuid
from pathlib import Path
from typing import Any

from rord.conf import atomic_write_bytes, atomic_write_json, merge_conf
from rord.errors import RordError
from rord.io.images import list_images
from rord.io.pairs import read_pairs, write_pairs
from rord.pipelines import colmap
from rord.pipelines.pairs import exhaustive, sequential
from rord.pipelines.rotation.orient import default_conf as ORIENT_CONF
from rord.pipelines.rotation.orient import orient_collection
from rord.pipelines.stores.distributed import check_scheduler, extract_distributed
from rord.pipelines.stores.extract import extract_to_store, extractor_meta
from rord.pipelines.stores.glue import GLUE_FEATURES, glue_missing, match_store
from rord.pipelines.stores.oriented import MODES, orientation_meta, read_turns
from rord.presets import (
    DEFAULT_MODEL,
    UPRIGHT_FEATURES,
    extraction_conf,
    is_preset,
    load_model,
)

# --matcher: the pipelines (a registry model name also works: its features, rord's matcher)
PIPELINES: dict[str, dict[str, Any]] = {
    "aliked+lightglue": {"extractor": "aliked-n16", "matcher": "aliked+lightglue"},
    "disk+lightglue": {"extractor": "disk", "matcher": "disk+lightglue"},
    "rord+lightglue": {"extractor": UPRIGHT_FEATURES, "matcher": "rord+lightglue"},
    "xfeat+lighterglue": {"extractor": "xfeat", "matcher": "xfeat+lighterglue"},
    "rord": {"extractor": DEFAULT_MODEL, "matcher": None},
    "sift": {"extractor": "sift", "matcher": None},
}
STAGES = ("orient", "extract", "pairs", "match", "verify", "map")

default_conf: dict[str, Any] = {
    "matcher": "auto",  # a PIPELINES key or a model name; 'auto': the most accurate installed
    "orient": True,  # False: the plain upright pipeline
    # 'auto': the nearest quarter turn (lossless) when it leaves ≤ keep_deg, else the angle on an
    # enlarged canvas; 'quarter' | 'continuous' (rord.pipelines.stores.oriented.image_turns)
    "turn": "auto",
    "keep_deg": ORIENT_CONF["keep_deg"],  # |angle| ≤ this stays unturned (never worse)
    "orientation": None,  # an orientation file to use instead of the orient stage
    "orient_conf": None,  # rord.pipelines.rotation.orient.default_conf options
    "max_edge": None,  # extraction: longer image edge (None: the extractor's default)
    "max_keypoints": None,
    "device": None,
    "pairs": "auto",  # 'auto' | 'exhaustive' | 'sequential' | a pair list file
    "exhaustive_max": 40,
    "window": 10,
    "camera": None,  # 'MODEL p1 p2 …' or a camera file (rord.pipelines.colmap.parse_camera)
    "single_camera": "auto",  # 'auto': one camera per image size (COLMAP's AUTO); True / False
    "min_matches": 15,
    "mapper": None,  # pycolmap.IncrementalPipelineOptions fields
    # the extract stage on Dask workers (rord.pipelines.stores.distributed): a scheduler address
    # or 'local', and/or a local cluster's worker count; how the work is spread is not a setting
    "scheduler": None,
    "workers": None,
}
NOT_SETTINGS = ("scheduler", "workers")


def default_matcher() -> str:
    """The most accurate pipeline installed: ALIKED + LightGlue with the peers, else rord's own."""
    return "aliked+lightglue" if glue_missing("aliked+lightglue") is None else "rord"


def pipeline(name: str) -> dict[str, Any]:
    """(extractor model, store matcher or None for rord's own) of a ``matcher`` name."""
    name = default_matcher() if name == "auto" else name
    if name in PIPELINES:
        return {"name": name, **PIPELINES[name]}
    if is_preset(name) and name not in GLUE_FEATURES.values():
        return {"name": name, "extractor": name, "matcher": None}
    known = ", ".join([*PIPELINES, "or a model of `rord models`"])
    raise RordError(f"unknown matcher '{name}' (known: {known})")


def settings(conf: dict, names: list[str], images_root: Path) -> dict:
    """What decides the result: the options (the matcher resolved) and the image set."""
    s = json.loads(json.dumps(conf, default=str))
    for k in NOT_SETTINGS:
        s.pop(k, None)
    s["matcher"] = pipeline(conf["matcher"])["name"]
    for k in ("orientation", "camera", "pairs"):  # files: by content
        v = conf[k]
        if isinstance(v, str) and Path(v).is_file():
            s[k] = {"file": Path(v).name, "sha256": _digest(Path(v).read_bytes())}
    s["images"] = {
        "root": str(images_root),
        "count": len(names),
        "sha256": _digest("\n".join(names).encode()),
    }
    return s


def _digest(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


class _State:
    """``out/reconstruct.json``: the settings and the finished stages (rewritten atomically)."""

    def __init__(self, out: Path, s: dict) -> None:
        self.path = out / "reconstruct.json"
        self.data: dict[str, Any] = {"settings": s, "stages": {}}
        if self.path.is_file():
            try:
                old = json.loads(self.path.read_text())
            except (OSError, ValueError) as e:
                raise RordError(
                    f"{self.path} cannot be read ({e}); remove it or use a new --out"
                ) from None
            diff = _difference(old.get("settings", {}), s)
            if diff:
                raise RordError(
                    f"{out} holds a reconstruction with other settings ({diff}): use a new --out, "
                    "or remove it to start again"
                )
            self.data["stages"] = old.get("stages", {})

    def done(self, stage: str, *outputs: Path) -> bool:
        return stage in self.data["stages"] and all(p.exists() for p in outputs)

    def finish(self, stage: str, info: dict) -> None:
        self.data["stages"][stage] = info
        atomic_write_json(self.path, self.data)


def _difference(a: Any, b: Any, path: str = "") -> str | None:
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b)):
            d = _difference(a.get(k), b.get(k), f"{path}.{k}" if path else k)
            if d:
                return d
        return None
    return None if a == b else f"{path}: {a!r} before, {b!r} now"


def reconstruct(
    images: str | Path,
    out: str | Path,
    conf: dict | None = None,
    progress: bool = True,
) -> Path:
    """Photos (a folder or an image list) to a COLMAP model in ``out/sparse``; see module
    docstring. Returns ``out/sparse``. Images that cannot be read, oriented or registered are
    named in ``out/summary.txt``; an error only when nothing could be reconstructed at all."""
    t_all = time.perf_counter()
    c = merge_conf(default_conf, conf)
    if c["turn"] not in MODES:
        raise RordError(f"unknown turn '{c['turn']}' ({', '.join(MODES)})")
    pipe = pipeline(c["matcher"])
    dask = c["scheduler"] is not None or c["workers"] is not None
    if dask:
        check_scheduler(c["scheduler"], c["workers"])
    root, names = list_images(images)
    given = (
        read_turns(c["orientation"], names, c["turn"], c["keep_deg"]) if c["orientation"] else None
    )
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    state = _State(out, settings(c, names, root))
    timings: dict[str, float] = {}
    problems: list[str] = []

    # 1. orientation
    orient_file = out / "orientation.txt"
    turns: dict[str, tuple[float, float]] = {}
    not_oriented: list[str] = []
    if given is not None:
        turns = given
    elif c["orient"]:
        if not state.done("orient", orient_file):
            t0 = time.perf_counter()
            o = orient_collection({n: root / n for n in names}, None, c["orient_conf"], progress)
            o.write(orient_file)
            state.finish(
                "orient",
                {
                    "seconds": time.perf_counter() - t0,
                    "not_oriented": o.not_oriented,
                    "problems": o.problems,
                },
            )
        turns = read_turns(orient_file, names, c["turn"], c["keep_deg"])
    if "orient" in state.data["stages"]:
        timings["orient"] = state.data["stages"]["orient"]["seconds"]
        not_oriented = state.data["stages"]["orient"]["not_oriented"]
        problems += state.data["stages"]["orient"]["problems"]

    # 2. extraction, upright by the orientation
    features = out / "features.h5"
    if not state.done("extract", features):
        t0 = time.perf_counter()
        model = pipe["extractor"]
        ori = orientation_meta(turns, c["turn"], c["keep_deg"]) if turns else None
        if dask:
            spec = {
                "model": model,
                "weights": None,
                "device": c["device"],
                "max_keypoints": c["max_keypoints"],
                "multiscale": None,
                "max_edge": c["max_edge"],
            }
            res = extract_distributed(
                root, names, features, spec, False, c["scheduler"], c["workers"],
                turns=turns or None, orientation=ori,
            )  # fmt: skip
        else:
            ex_conf = extraction_conf(model, c["device"], c["max_keypoints"], c["max_edge"])
            ex = load_model(model, None, ex_conf)
            meta = extractor_meta(ex, model, None, False)
            if turns:
                meta["orientation"] = ori
            res = extract_to_store(
                ex, root, names, features, meta, show_progress=progress, turns=turns or None
            )
        state.finish(
            "extract",
            {
                "seconds": time.perf_counter() - t0,
                "failed": res["failed"],
                "turned": sum(1 for t, _ in turns.values() if t),
            },
        )
    ext = state.data["stages"]["extract"]
    timings["extract"] = ext["seconds"]
    failed = dict(ext["failed"])
    problems += [r if r.startswith(n) else f"{n}: {r}" for n, r in failed.items()]
    good = [n for n in names if n not in failed]
    if len(good) < 2:
        raise RordError(
            f"fewer than two readable images in {images}" + (f": {problems[0]}" if problems else "")
        )

    # 3. pairs
    pairs_file = out / "pairs.txt"
    if not state.done("pairs", pairs_file):
        t0 = time.perf_counter()
        mode = c["pairs"]
        if mode not in ("auto", "exhaustive", "sequential"):
            pairs = [(a, b) for a, b in read_pairs(mode) if a in set(good) and b in set(good)]
        else:
            if mode == "auto":
                mode = "exhaustive" if len(good) <= c["exhaustive_max"] else "sequential"
            pairs = exhaustive(good) if mode == "exhaustive" else sequential(good, c["window"])
        write_pairs(pairs_file, pairs)
        state.finish("pairs", {"seconds": time.perf_counter() - t0, "pairs": len(pairs)})
    timings["pairs"] = state.data["stages"]["pairs"]["seconds"]
    pairs = read_pairs(pairs_file)

    # 4. matching
    matches = out / "matches.h5"
    if not state.done("match", matches):
        t0 = time.perf_counter()
        glue_conf = {"device": c["device"]} if c["device"] else None
        res = match_store(
            features, pairs, matches, pipe["matcher"], None, glue_conf, show_progress=progress
        )
        state.finish(
            "match",
            {"seconds": time.perf_counter() - t0, "failed": res["failed"], "pairs": len(pairs)},
        )
    timings["match"] = state.data["stages"]["match"]["seconds"]
    problems += list(state.data["stages"]["match"]["failed"].values())

    # 5. verification into a COLMAP database
    database = out / "database.db"
    if not state.done("verify", database):
        t0 = time.perf_counter()
        camera = colmap.parse_camera(c["camera"]) if c["camera"] else None
        single = c["single_camera"]
        stats = colmap.export_colmap(
            features,
            matches,
            database,
            camera,
            single is True,
            True,
            c["min_matches"],
            camera_per_size=single == "auto",
        )
        state.finish("verify", {"seconds": time.perf_counter() - t0, **stats})
    timings["verify"] = state.data["stages"]["verify"]["seconds"]

    # 6. mapping
    sparse = out / "sparse"
    if not state.done("map", sparse):
        t0 = time.perf_counter()
        models = _map(database, root, sparse, c["mapper"])
        state.finish("map", {"seconds": time.perf_counter() - t0, "models": models})
    timings["map"] = state.data["stages"]["map"]["seconds"]
    models = state.data["stages"]["map"]["models"]
    timings["total_this_run"] = time.perf_counter() - t_all

    problems = list(dict.fromkeys(problems))  # a file both stages could not read: once
    summary = _summary(names, failed, not_oriented, models, timings, problems, pipe["name"], turns)
    atomic_write_json(out / "summary.json", summary)
    atomic_write_bytes(out / "summary.txt", (summary_text(summary) + "\n").encode())
    return sparse


def _map(database: Path, root: Path, sparse: Path, mapper: dict) -> list[dict]:
    """COLMAP's mapper into a temporary folder; one model's files go straight into ``sparse``,
    several into ``sparse/0``, ``sparse/1`` … (largest first); then moved into place."""
    tmp = sparse.with_name(f".{sparse.name}.{uuid.uuid4().hex[:8]}.tmp")
    try:
        rows = colmap.reconstruct(database, root, tmp, mapper or None)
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


def _summary(names, failed, not_oriented, models, timings, problems, matcher, turns) -> dict:
    registered = sorted({n for m in models for n in m["registered"]})
    best = models[0] if models else None
    return {
        "matcher": matcher,
        "images": len(names),
        "registered": len(registered),
        "models": [
            {
                k: m[k]
                for k in (
                    "model",
                    "registered_images",
                    "points3D",
                    "mean_reprojection_error",
                    "path",
                )
            }
            for m in models
        ],
        "points3D": best["points3D"] if best else 0,
        "mean_reprojection_error": best["mean_reprojection_error"] if best else math.nan,
        "not_registered": [n for n in names if n not in registered and n not in failed],
        "unreadable": sorted(failed),
        "not_oriented": list(not_oriented),
        "turned": {n: t for n, (t, _) in turns.items() if t},
        "timings": timings,
        "problems": problems,
    }


def summary_text(s: dict) -> str:
    """The one-screen summary of a reconstruction."""
    lines = [f"{s['matcher']}: registered {s['registered']} of {s['images']} images"]
    for m in s["models"]:
        lines.append(
            f"  model {m['model']}: {m['registered_images']} images, {m['points3D']} points, "
            f"mean reprojection error {m['mean_reprojection_error']:.2f} px → {m['path']}"
        )
    if not s["models"]:
        lines.append("  no model: the images share too few verified matches")
    if s["turned"]:
        lines.append(f"  turned upright before extraction: {len(s['turned'])} image(s)")
    for key, label in (
        ("unreadable", "unreadable"),
        ("not_oriented", "not oriented"),
        ("not_registered", "not registered"),
    ):
        if s[key]:
            more = f" … ({len(s[key])})" if len(s[key]) > 8 else ""
            lines.append(f"  {label}: {', '.join(s[key][:8])}{more}")
    t = s["timings"]
    lines.append(
        "  time: "
        + ", ".join(f"{k} {v:.1f} s" for k, v in t.items() if k != "total_this_run")
        + f" (this run {t.get('total_this_run', 0.0):.1f} s)"
    )
    return "\n".join(lines)
