"""Photos to a COLMAP model in one call, hloc style: ``reconstruct(images, out, conf) -> Path``.

Two kinds of pipeline (``conf["matcher"]``):

* **COLMAP's SIFT under a learned matcher** (``sift+NAME``, the default ``auto``): COLMAP's own
  SIFT pipeline runs first (``sift``: extraction, matching of the planned pairs, verification
  into ``sift.db``; ``sift_map``: its incremental mapper into ``sparse_sift``). SIFT is rotation
  invariant, so this needs no orientation, and it is the floor: the result is never below
  COLMAP's own on the same images. Only where SIFT leaves images out of its largest model (or on
  every pair, with ``learned_pairs='all'``) do the learned stages run, on the pairs that touch
  those images: ``orient`` the collection, ``extract`` the learned features upright,
  ``match`` → ``matches.h5``, ``verify`` → ``database.db`` (SIFT's database with the learned
  keypoints appended and, per matched pair, the union of both matchers' matches, verified again
  by COLMAP), ``map`` → ``sparse_union``. The model that registers more images becomes
  ``sparse/``. Plain ``sift`` is COLMAP's pipeline alone.
* **a learned matcher alone** (``aliked+lightglue``, ``rord`` … of ``PIPELINES``): ``orient``,
  ``extract``, ``pairs``, ``match``, ``verify`` (``database.db``), ``map`` (``sparse/``).

Each stage's output is written atomically into ``out`` and recorded in ``out/reconstruct.json``:
a rerun skips the finished stages (a stage whose output is gone is redone, and every later stage
with it), and a rerun with other settings refuses. Image names are as in ``images`` (a folder's
names in natural order: img2 before img10), cameras in the pixels of the files as given.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import shutil
import sys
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

# --matcher: the learned pipelines (a registry model name also works: its features, rord's
# matcher); each also runs under COLMAP's SIFT as 'sift+NAME', and 'sift' is COLMAP's alone
PIPELINES: dict[str, dict[str, Any]] = {
    "aliked+lightglue": {"extractor": "aliked-n16", "matcher": "aliked+lightglue"},
    "disk+lightglue": {"extractor": "disk", "matcher": "disk+lightglue"},
    "rord+lightglue": {"extractor": UPRIGHT_FEATURES, "matcher": "rord+lightglue"},
    "xfeat+lighterglue": {"extractor": "xfeat", "matcher": "xfeat+lighterglue"},
    "rord": {"extractor": DEFAULT_MODEL, "matcher": None},
}
SIFT = "sift"
LEARNED_STAGES = ("pairs", "orient", "extract", "match", "verify", "map")
SIFT_STAGES = ("pairs", "sift", "sift_map", "orient", "extract", "match", "verify", "map")
LEARNED_PAIRS = ("failed", "all")
# each stage's outputs in OUT (the map stage of sift+NAME writes sparse_union)
OUTPUTS = {
    "pairs": ("pairs.txt",),
    "sift": ("sift.db",),
    "sift_map": ("sparse_sift",),
    "orient": ("orientation.txt",),
    "extract": ("features.h5",),
    "match": ("matches.h5",),
    "verify": ("database.db",),
    "map": ("sparse_union", "sparse"),
}

default_conf: dict[str, Any] = {
    "matcher": "auto",  # 'sift', 'sift+NAME', a PIPELINES key or a model name; see default_matcher
    # sift+NAME: the learned matcher on the pairs that touch an image SIFT's largest model left
    # out ('failed'), or on every planned pair ('all': slower, for accuracy)
    "learned_pairs": "failed",
    "orient": True,  # False: the learned features see the images as shot
    # 'auto': the nearest quarter turn (lossless) when it leaves ≤ keep_deg, else the angle on an
    # enlarged canvas; 'quarter' | 'continuous' (rord.pipelines.stores.oriented.image_turns)
    "turn": "auto",
    "keep_deg": ORIENT_CONF["keep_deg"],  # |angle| ≤ this stays unturned (never worse)
    "orientation": None,  # an orientation file to use instead of the orient stage
    "orient_conf": None,  # rord.pipelines.rotation.orient.default_conf options
    "max_edge": None,  # extraction: longer image edge (None: the extractor's default)
    "max_keypoints": None,
    "device": None,  # None / 'auto': CUDA where torch sees it, else the CPU; 'cpu' | 'cuda'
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
# how the work is done, not what it gives: a rerun may change these and still resume
NOT_SETTINGS = ("scheduler", "workers", "device")


def default_matcher() -> str:
    """COLMAP's SIFT under the most accurate learned matcher installed: ALIKED + LightGlue with
    the peers, else rord's own features."""
    return f"{SIFT}+" + ("aliked+lightglue" if glue_missing("aliked+lightglue") is None else "rord")


def resolve_device(device: str | None) -> str:
    """'auto' / None → 'cuda' where torch sees a GPU, else 'cpu'."""
    if device in (None, "auto"):
        import torch

        return "cuda" if torch.cuda.is_available() else "cpu"
    if device not in ("cpu", "cuda") and not str(device).startswith("cuda:"):
        raise RordError(f"unknown device '{device}' (auto, cpu, cuda)")
    return str(device)


def pipeline(name: str) -> dict[str, Any]:
    """A ``matcher`` name → {name, sift (COLMAP's SIFT first), extractor and store matcher of
    the learned part (None, None for plain sift)}."""
    name = default_matcher() if name == "auto" else name
    if name == SIFT:
        return {"name": name, "sift": True, "extractor": None, "matcher": None}
    sift, learned = (True, name[len(SIFT) + 1 :]) if name.startswith(f"{SIFT}+") else (False, name)
    if learned in PIPELINES:
        return {"name": name, "sift": sift, **PIPELINES[learned]}
    if learned != SIFT and is_preset(learned) and learned not in GLUE_FEATURES.values():
        return {"name": name, "sift": sift, "extractor": learned, "matcher": None}
    known = ", ".join(
        ["auto", SIFT, *PIPELINES, "sift+ any of these", "or a model of `rord models`"]
    )
    raise RordError(f"unknown matcher '{name}' (known: {known})")


def settings(conf: dict, names: list[str], images_root: Path) -> dict:
    """What decides the result: the options (the matcher resolved) and the image set (names
    with each file's size and modification time, so a changed file is not taken as the same)."""
    s = json.loads(json.dumps(conf, default=str))
    for k in NOT_SETTINGS:
        s.pop(k, None)
    s["matcher"] = pipeline(conf["matcher"])["name"]
    for k in ("orientation", "camera", "pairs"):  # files: by content
        v = conf[k]
        if isinstance(v, str) and Path(v).is_file():
            s[k] = {"file": Path(v).name, "sha256": _digest(Path(v).read_bytes())}
    stamps = []
    for n in names:
        try:
            st = (images_root / n).stat()
            stamps.append(f"{n}\t{st.st_size}\t{st.st_mtime_ns}")
        except OSError:
            stamps.append(f"{n}\t-")
    s["images"] = {
        "root": str(images_root),
        "count": len(names),
        "sha256": _digest("\n".join(stamps).encode()),
    }
    return s


def _digest(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


class _State:
    """``out/reconstruct.json``: the settings and the finished stages (rewritten atomically).
    ``order`` is the pipeline's stages: finishing one drops every later one, whose output was
    made from the old one's."""

    def __init__(self, out: Path, s: dict, order: tuple[str, ...]) -> None:
        self.path, self.order = out / "reconstruct.json", order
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
        later = self.order[self.order.index(stage) + 1 :]
        for k in later:
            self.data["stages"].pop(k, None)
        self.data["stages"][stage] = info
        atomic_write_json(self.path, self.data)

    def info(self, stage: str) -> dict:
        return self.data["stages"].get(stage, {})


def _difference(a: Any, b: Any, path: str = "") -> str | None:
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b)):
            d = _difference(a.get(k), b.get(k), f"{path}.{k}" if path else k)
            if d:
                return d
        return None
    return None if a == b else f"{path}: {a!r} before, {b!r} now"


def _say(progress: bool, text: str) -> None:
    if progress:
        print(f"reconstruct: {text}", file=sys.stderr, flush=True)


class _Run:
    """One ``reconstruct`` call: the merged conf, the state file and what the stages report."""

    def __init__(self, images, out: Path, c: dict, progress: bool) -> None:
        self.c, self.out, self.progress = c, out, progress
        self.pipe = pipeline(c["matcher"])
        self.device = resolve_device(c["device"])
        self.dask = c["scheduler"] is not None or c["workers"] is not None
        if self.dask:
            check_scheduler(c["scheduler"], c["workers"])
        self.root, self.names = list_images(images)
        self.given = (
            read_turns(c["orientation"], self.names, c["turn"], c["keep_deg"])
            if c["orientation"]
            else None
        )
        out.mkdir(parents=True, exist_ok=True)
        order = SIFT_STAGES if self.pipe["sift"] else LEARNED_STAGES
        self.state = _State(out, settings(c, self.names, self.root), order)
        self.timings: dict[str, float] = {}
        self.problems: list[str] = []
        self.failed: dict[str, str] = {}
        self.not_oriented: list[str] = []
        self.turns: dict[str, tuple[float, float]] = {}

    def stage(self, name: str, outputs: tuple[Path, ...], fn) -> dict:
        """Run ``fn() -> info`` unless the stage is done with its outputs in place. A stage that
        runs removes every later stage's output first: those were made from its old output (its
        own partial output stays, for the stores to resume from)."""
        if not self.state.done(name, *outputs):
            order = self.state.order
            for later in order[order.index(name) + 1 :]:
                for f in OUTPUTS[later]:
                    p = self.out / f
                    if p.is_dir():
                        shutil.rmtree(p)
                    elif p.exists():
                        p.unlink()
            _say(self.progress, f"{name} …")
            t0 = time.perf_counter()
            info = fn()
            self.state.finish(name, {"seconds": time.perf_counter() - t0, **info})
        info = self.state.info(name)
        self.timings[name] = info["seconds"]
        return info

    # -- the stages ------------------------------------------------------------------------------
    def plan(self, good: list[str]) -> list[tuple[str, str]]:
        pairs_file = self.out / "pairs.txt"

        def run() -> dict:
            mode = self.c["pairs"]
            if mode not in ("auto", "exhaustive", "sequential"):
                keep = set(good)
                pairs = [(a, b) for a, b in read_pairs(mode) if a in keep and b in keep]
            else:
                if mode == "auto":
                    mode = "exhaustive" if len(good) <= self.c["exhaustive_max"] else "sequential"
                pairs = (
                    exhaustive(good) if mode == "exhaustive" else sequential(good, self.c["window"])
                )
            write_pairs(pairs_file, pairs)
            return {"pairs": len(pairs)}

        self.stage("pairs", (pairs_file,), run)
        return read_pairs(pairs_file)

    def orient(self, pairs: list[tuple[str, str]]) -> None:
        """The ``orient`` stage (unless given a file or turned off): the turns of ``self.turns``."""
        c = self.c
        if self.given is not None:
            self.turns = self.given
            return
        if not c["orient"]:
            return
        orient_file = self.out / "orientation.txt"

        def run() -> dict:
            oc = merge_conf(ORIENT_CONF, c["orient_conf"])
            oc["estimate"] = dict(oc["estimate"]) | {"device": self.device}
            o = orient_collection(
                {n: self.root / n for n in self.names if n not in self.failed},
                pairs, oc, self.progress,
            )  # fmt: skip
            o.write(orient_file)
            return {"not_oriented": o.not_oriented, "problems": o.problems}

        info = self.stage("orient", (orient_file,), run)
        self.turns = read_turns(orient_file, self.names, c["turn"], c["keep_deg"])
        self.not_oriented = info["not_oriented"]
        self.problems += info["problems"]

    def extract(self, names: list[str]) -> Path:
        c, features = self.c, self.out / "features.h5"

        def run() -> dict:
            model = self.pipe["extractor"]
            turns = {n: t for n, t in self.turns.items() if n in set(names)}
            ori = orientation_meta(turns, c["turn"], c["keep_deg"]) if turns else None
            if self.dask:
                spec = {
                    "model": model,
                    "weights": None,
                    "device": self.device,
                    "max_keypoints": c["max_keypoints"],
                    "multiscale": None,
                    "max_edge": c["max_edge"],
                }
                res = extract_distributed(
                    self.root, names, features, spec, False, c["scheduler"], c["workers"],
                    turns=turns or None, orientation=ori,
                )  # fmt: skip
            else:
                ex_conf = extraction_conf(model, self.device, c["max_keypoints"], c["max_edge"])
                ex = load_model(model, None, ex_conf)
                meta = extractor_meta(ex, model, None, False)
                meta.pop("device", None)  # where it ran is not what it gives: resumable anywhere
                if turns:
                    meta["orientation"] = ori
                res = extract_to_store(
                    ex, self.root, names, features, meta, show_progress=self.progress,
                    turns=turns or None,
                )  # fmt: skip
            return {
                "failed": res["failed"],
                "turned": sum(1 for t, _ in turns.values() if t),
                "images": len(names),
            }

        info = self.stage("extract", (features,), run)
        self.failed.update(info["failed"])
        return features

    def match(self, features: Path, pairs: list[tuple[str, str]]) -> Path:
        matches = self.out / "matches.h5"

        def run() -> dict:
            glue_conf = {"device": self.device}
            res = match_store(
                features, pairs, matches, self.pipe["matcher"], None,
                glue_conf if self.pipe["matcher"] else None, show_progress=self.progress,
            )  # fmt: skip
            return {"failed": res["failed"], "pairs": len(pairs)}

        info = self.stage("match", (matches,), run)
        self.problems += list(info["failed"].values())
        return matches

    def map(self, stage: str, database: Path, sparse: Path) -> list[dict]:
        def run() -> dict:
            return {"models": _map(database, self.root, sparse, self.c["mapper"])}

        return self.stage(stage, (sparse,), run)["models"]


def _largest(models: list[dict]) -> set[str]:
    return set(models[0]["registered"]) if models else set()


def _score(models: list[dict]) -> tuple[int, int]:
    """(images in the largest model, images registered in any): the larger, the better."""
    return len(_largest(models)), len({n for m in models for n in m["registered"]})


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
    if c["learned_pairs"] not in LEARNED_PAIRS:
        raise RordError(
            f"unknown learned_pairs '{c['learned_pairs']}' ({', '.join(LEARNED_PAIRS)})"
        )
    out = Path(out)
    run = _Run(images, out, c, progress)
    if run.pipe["sift"]:
        models, chosen = _sift_first(run)
    else:
        models, chosen = _learned_only(run)
    run.timings["total_this_run"] = time.perf_counter() - t_all
    problems = list(dict.fromkeys(run.problems))  # a file both stages could not read: once
    summary = _summary(run, models, problems, chosen)
    atomic_write_json(out / "summary.json", summary)
    atomic_write_bytes(out / "summary.txt", (summary_text(summary) + "\n").encode())
    return out / "sparse"


def _readable(run: _Run, images) -> list[str]:
    good = [n for n in run.names if n not in run.failed]
    for n, r in run.failed.items():
        run.problems.append(r if r.startswith(n) else f"{n}: {r}")
    if len(good) < 2:
        raise RordError(
            f"fewer than two readable images in {images}"
            + (f": {run.problems[0]}" if run.problems else "")
        )
    return good


def _learned_only(run: _Run) -> tuple[list[dict], str]:
    c, out = run.c, run.out
    pairs = run.plan(list(run.names))
    run.orient(pairs)
    features = run.extract(run.names)
    good = set(_readable(run, run.root))
    matches = run.match(features, [(a, b) for a, b in pairs if a in good and b in good])
    database = out / "database.db"

    def verify() -> dict:
        camera = colmap.parse_camera(c["camera"]) if c["camera"] else None
        single = c["single_camera"]
        return colmap.export_colmap(
            features, matches, database, camera, single is True, True, c["min_matches"],
            camera_per_size=single == "auto",
        )  # fmt: skip

    run.stage("verify", (database,), verify)
    return run.map("map", database, out / "sparse"), "learned"


def _sift_first(run: _Run) -> tuple[list[dict], str]:
    """COLMAP's SIFT, then the learned matcher where SIFT left images out (module docstring)."""
    c, out = run.c, run.out
    pairs = run.plan(list(run.names))
    sift_db = out / "sift.db"

    def sift() -> dict:
        camera = colmap.parse_camera(c["camera"]) if c["camera"] else None
        return colmap.sift_database(
            run.root, run.names, pairs, sift_db, camera, c["single_camera"], c["max_edge"],
            c["max_keypoints"], run.device,
        )  # fmt: skip

    info = run.stage("sift", (sift_db,), sift)
    run.failed.update({n: f"{n}: COLMAP cannot read it" for n in info["unread"]})
    good = _readable(run, run.root)
    sift_models = run.map("sift_map", sift_db, out / "sparse_sift")
    keep = _largest(sift_models)
    if run.pipe["extractor"] is None:
        todo = []
    elif c["learned_pairs"] == "all":
        todo = [(a, b) for a, b in pairs if a in good and b in good]
    else:
        todo = [(a, b) for a, b in pairs if a in good and b in good and not {a, b} <= keep]
    chosen, models = "sift", sift_models
    if todo:
        _say(run.progress, f"the learned matcher on {len(todo)} of {len(pairs)} pairs")
        run.orient(pairs)
        features = run.extract(sorted({n for p in todo for n in p}, key=good.index))
        matches = run.match(features, todo)
        database = out / "database.db"

        def verify() -> dict:
            return colmap.add_store_matches(sift_db, features, matches, database, c["min_matches"])

        run.stage("verify", (database,), verify)
        union = run.map("map", database, out / "sparse_union")
        better = _score(union) > _score(sift_models)
        if better or (c["learned_pairs"] == "all" and _score(union) == _score(sift_models)):
            chosen, models = "union", union
    run.timings["learned_pairs"] = len(todo)
    _place(out / ("sparse_union" if chosen == "union" else "sparse_sift"), out / "sparse", models)
    return models, chosen


def _place(src: Path, dst: Path, models: list[dict]) -> None:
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


def _map(database: Path, root: Path, sparse: Path, mapper: dict) -> list[dict]:
    """COLMAP's mapper into a temporary folder; one model's files go straight into ``sparse``,
    several into ``sparse/0``, ``sparse/1`` … (largest first); then moved into place. A model
    whose images all lie in a larger one (COLMAP keeps such a failed start) is dropped."""
    tmp = sparse.with_name(f".{sparse.name}.{uuid.uuid4().hex[:8]}.tmp")
    try:
        rows, seen = [], set()
        for r in colmap.reconstruct(database, root, tmp, mapper or None):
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


def _registered(models: list[dict] | None) -> int | None:
    return None if models is None else len({n for m in models for n in m["registered"]})


def _summary(run: _Run, models: list[dict], problems: list[str], chosen: str) -> dict:
    names, failed = run.names, run.failed
    registered = sorted({n for m in models for n in m["registered"]})
    best = models[0] if models else None
    sift = run.state.info("sift_map").get("models")
    return {
        "matcher": run.pipe["name"],
        "model_from": chosen,  # 'sift' (COLMAP's SIFT alone), 'union' (with the learned), 'learned'
        "images": len(names),
        "registered": len(registered),
        "sift_registered": _registered(sift),
        "learned_pairs": run.timings.get("learned_pairs", 0),
        "union_registered": _registered(run.state.info("map").get("models"))
        if run.pipe["sift"]
        else None,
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
        "not_oriented": list(run.not_oriented),
        "turned": {n: t for n, (t, _) in run.turns.items() if t},
        "timings": run.timings,
        "problems": problems,
    }


def summary_text(s: dict) -> str:
    """The one-screen summary of a reconstruction."""
    lines = [f"{s['matcher']}: registered {s['registered']} of {s['images']} images"]
    if s.get("learned_pairs"):
        kept = "kept" if s["model_from"] == "union" else "not better: COLMAP's SIFT model kept"
        lines.append(
            f"  COLMAP's SIFT alone registered {s['sift_registered']}; the learned matcher on "
            f"{s['learned_pairs']} pairs: {s['union_registered']} ({kept})"
        )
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
        + ", ".join(
            f"{k} {v:.1f} s" for k, v in t.items() if k not in ("total_this_run", "learned_pairs")
        )
        + f" (this run {t.get('total_this_run', 0.0):.1f} s)"
    )
    return "\n".join(lines)
