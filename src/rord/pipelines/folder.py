"""A folder of images matched end to end, as hloc's pipelines: ``OUT/features.h5`` (extraction),
``OUT/pairs.txt`` (pair planning) and ``OUT/matches.h5`` (matching), each stage resuming what an
earlier run left. ``match_folder(images, out, conf) -> matches.h5``; ``rord match-folder`` is
its command line. Pairs are made from the images whose features exist.

Stages report through ``on_stage(name, result)`` ('extract', 'pairs', 'match'; the results of
``extract_to_store``, ``{"pairs", "images", "path", "mode"}`` and ``match_to_store``), so that a
caller prints or logs them and sees the failures recorded in the stores."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

from rord.conf import merge_conf
from rord.errors import RordError
from rord.io.h5store import FeatureStore
from rord.io.images import list_images
from rord.io.pairs import read_positions, write_pairs
from rord.pipelines.pairs import by_radius, exhaustive, sequential
from rord.pipelines.stores.distributed import extract_distributed, match_distributed
from rord.pipelines.stores.extract import extract_to_store, extractor_meta
from rord.pipelines.stores.match import MATCH_DEFAULTS, match_conf, match_to_store, set_threads
from rord.presets import DEFAULT_MODEL, build_from_spec

PAIRS_MODES = ("exhaustive", "sequential", "radius")
FOLDER_CONF: dict[str, Any] = {
    # build_extractor's spec (rord.presets.SPEC_KEYS; None: the model's default)
    "extractor": {
        "model": DEFAULT_MODEL,
        "weights": None,
        "device": "auto",
        "max_keypoints": None,
        "multiscale": False,
        "max_edge": 1600,
    },
    "fp16": False,  # float16 descriptors in features.h5
    "pairs": {
        "mode": "exhaustive",  # PAIRS_MODES
        "window": 5,  # sequential: images after each one
        "positions": None,  # radius: file of 'name x y z' or poses
        "gps": False,  # radius: positions are 'name lat lon [alt]'
        "radius": None,  # radius: distance (m or pose unit)
        "max_neighbours": None,  # radius: keep the k nearest
    },
    "match": dict(MATCH_DEFAULTS),  # rord.pipelines.stores.match.match_conf
    "retry_failed": False,  # try again the images / pairs recorded as failed
    "scheduler": None,  # Dask scheduler address or 'local' (both stages)
    "workers": None,  # Dask workers of a local cluster (None with no scheduler: this process)
}
FILES = ("features.h5", "pairs.txt", "matches.h5")


def folder_conf(conf: dict | None) -> dict:
    """``FOLDER_CONF`` with ``conf`` merged over it, checked before any work."""
    c = merge_conf(FOLDER_CONF, conf)
    p = c["pairs"]
    if p["mode"] not in PAIRS_MODES:
        raise RordError(f"unknown pairs mode {p['mode']!r} ({', '.join(PAIRS_MODES)})")
    if p["mode"] == "radius" and (p["positions"] is None or p["radius"] is None):
        raise RordError("--pairs-mode radius needs --positions FILE and --radius R")
    if p["window"] < 1:
        raise RordError(f"--window must be at least 1 (got {p['window']})")
    c["match"] = match_conf(c["match"])
    return c


def plan_pairs(names: list[str], conf: dict) -> list[tuple[str, str]]:
    """The pairs of ``names`` that ``conf['pairs']`` asks for."""
    p = conf["pairs"]
    if p["mode"] == "exhaustive":
        return exhaustive(names)
    if p["mode"] == "sequential":
        return sequential(names, p["window"])
    pos = read_positions(p["positions"], gps=p["gps"])
    return by_radius(names, pos, p["radius"], p["max_neighbours"])


def match_folder(
    images: str | Path,
    out: str | Path,
    conf: dict | None = None,
    on_stage: Callable[[str, dict], None] | None = None,
) -> Path:
    """Extract, plan pairs, match: ``out/features.h5``, ``out/pairs.txt``, ``out/matches.h5``
    (returned). ``images``: a folder or a text list; ``conf``: ``FOLDER_CONF`` keys."""
    c = folder_conf(conf)
    outdir = Path(out)
    if outdir.suffix in (".h5", ".hdf5", ".txt") or outdir.is_file():
        raise RordError(
            f"--out must be a folder (features.h5, pairs.txt, matches.h5 go there), got {outdir}"
        )
    say = on_stage or (lambda stage, result: None)
    features, pairs_txt, matches = (outdir / f for f in FILES)
    root, names = list_images(images)
    outdir.mkdir(parents=True, exist_ok=True)
    distributed = c["scheduler"] is not None or c["workers"] is not None
    retry = c["retry_failed"]
    if distributed:
        res = extract_distributed(
            root, names, features, c["extractor"], c["fp16"], c["scheduler"], c["workers"],
            retry_failed=retry,
        )  # fmt: skip
    else:
        set_threads()
        ex = build_from_spec(c["extractor"])
        meta = extractor_meta(ex, c["extractor"]["model"], c["extractor"]["weights"], c["fp16"])
        res = extract_to_store(ex, root, names, features, meta, retry_failed=retry)
    say("extract", {**res, "path": features, "images": len(names)})
    with FeatureStore(features) as fs:
        stored = fs.names()
    pairs = plan_pairs(stored, c)
    mode = c["pairs"]["mode"]
    if not pairs:
        raise RordError(f"no pairs from {len(stored)} image(s) with --pairs-mode {mode}")
    write_pairs(pairs_txt, pairs)
    say("pairs", {"pairs": len(pairs), "images": len(stored), "path": pairs_txt, "mode": mode})
    if distributed:
        res = match_distributed(
            features, pairs, matches, c["match"], c["scheduler"], c["workers"], retry_failed=retry
        )
    else:
        res = match_to_store(features, pairs, matches, c["match"], retry_failed=retry)
    say("match", {**res, "path": matches})
    return matches
