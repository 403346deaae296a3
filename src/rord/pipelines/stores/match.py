"""Match stores: the pairs of a list matched from a feature store into hloc's ``matches.h5``
(each image's features read once through an LRU cache; resumes what a killed run left)."""

from __future__ import annotations

import os
import time
from collections import OrderedDict
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import torch

from rord.conf import merge_conf
from rord.errors import RordError
from rord.io.h5store import (
    FeatureStore,
    merge_parts,
    names_to_pair,
    scan,
    store_lock,
    write_match,
)
from rord.matching import match_heads, verify
from rord.matching.ensemble import ENSEMBLE_CONF, ensemble_conf
from rord.matching.verify import MIN_MATCHES, VERIFY_CONF
from rord.pipelines.stores.parts import PartWriter, failure_reason
from rord.presets import matcher_conf
from rord.progress import progress_bar
from rord.types import Features, PointSet, point_matches

MATCH_DEFAULTS = {
    "geometry": "none",
    "threshold": 3.0,
    "keep_fraction": ENSEMBLE_CONF["keep_fraction"],
    "rule": None,  # None: the feature store's preset's own rule (resolve_rule)
}


class FeatureCache:
    """LRU of images' features, so matching many pairs reads each image once (``loads`` counts).

    ``get`` gives ``(PointSet, {head: Features})``: the stored keypoint set and the matcher's view
    of it. ``capacity`` bounds the memory whatever the collection (512 images of 2048 keypoints
    with 128-d descriptors: about 0.5 GB); pair lists in image order (sequential, retrieval) reuse
    each image within a few hundred pairs."""

    def __init__(self, store: FeatureStore, capacity: int = 512) -> None:
        self.store, self.capacity = store, capacity
        self.items: OrderedDict[str, tuple[PointSet, dict[str, Features]]] = OrderedDict()
        self.loads = 0

    def get(self, name: str) -> tuple[PointSet, dict[str, Features]]:
        if name in self.items:
            self.items.move_to_end(name)
            return self.items[name]
        points = self.store.read_points(name)
        self.loads += 1
        self.items[name] = (points, points.to_heads())
        if len(self.items) > self.capacity:
            self.items.popitem(last=False)
        return self.items[name]


def plan_pairs(pairs: Sequence[tuple[str, str]], names: Iterable[str]) -> list[tuple[str, str]]:
    """Check a pair list against the store and drop repeats ((a, b) after (a, b) or (b, a))."""
    have = set(names)
    seen: dict[str, tuple[str, str]] = {}
    out = []
    for a, b in pairs:
        for n in (a, b):
            if n not in have:
                raise RordError(f"pair ({a}, {b}): image '{n}' is not in the feature store")
        key, rkey = names_to_pair(a, b), names_to_pair(b, a)
        if key in seen or rkey in seen:
            prev = seen.get(key) or seen[rkey]
            if prev not in ((a, b), (b, a)):
                raise RordError(
                    f"pairs ({prev[0]}, {prev[1]}) and ({a}, {b}) get the same hloc key '{key}' "
                    "('/' becomes '-'); rename one of the images"
                )
            continue
        seen[key] = (a, b)
        out.append((a, b))
    return out


def match_pair(
    a: tuple[PointSet, dict[str, Features]], b: tuple[PointSet, dict[str, Features]], conf: dict
) -> dict[str, Any]:
    """One pair (each side ``FeatureCache.get``'s pair): MNN / correspondence ensemble, optional
    verification → hloc arrays indexing the stored keypoints."""
    (p0, f0), (p1, f1) = a, b
    m = match_heads(f0, f1, pair_ensemble(conf))
    m = point_matches(m, p0, p1)  # one match per keypoint, as matches0 needs
    raw = len(m)
    model = None
    if conf["geometry"] != "none":
        m = verify(m, {"geometry": conf["geometry"], "threshold": conf["threshold"]})
        model = m.geometry_model
        keep = m.inliers
    else:
        keep = np.ones(len(m), bool)
    n0 = len(p0)
    m0 = np.full(n0, -1, np.int32)
    s0 = np.zeros(n0, np.float32)
    m0[m.idx0[keep]] = m.idx1[keep]
    s0[m.idx0[keep]] = np.clip(1.0 - 0.5 * m.distance[keep] ** 2, 0.0, 1.0)
    return {
        "matches0": m0,
        "matching_scores0": s0,
        "num_matches": raw,
        "num_inliers": int(keep.sum()),
        "model": model,
    }


def match_meta(store: FeatureStore, conf: dict) -> dict:
    """What decides a match store's content: the feature store's own metadata, the matcher's
    options (``conf``, every key), and the complete ensemble and verification options they
    resolve to (``ENSEMBLE_CONF``, ``VERIFY_CONF``)."""
    feat = {k: v for k, v in store.meta.items() if k != "kind"}
    ens = ensemble_conf(pair_ensemble(conf))
    if ens["rule"] != "union":  # the union rule's options matter to it alone
        ens.pop("union")
    ver = merge_conf(VERIFY_CONF, {"geometry": conf["geometry"], "threshold": conf["threshold"]})
    return {
        "kind": "matches",
        "features": feat,
        **conf,
        "ensemble": {k: v for k, v in ens.items() if k not in conf},
        "verify": {k: v for k, v in ver.items() if k not in conf},
    }


def match_names(
    features: Path,
    pairs: Sequence[tuple[str, str]],
    out: Path,
    meta: dict,
    conf: dict,
    first_index: int = 0,
    part_size: int | None = 256,
    progress: Callable[[int], None] | None = None,
    part: str | None = None,
    pair_fn: Callable[..., dict] | None = None,
) -> dict:
    """Match ``pairs`` into parts of ``out``; returns counts (pairs, feature loads) and
    ``failed`` ({pair key: reason} of the pairs that failed, which the parts record too).

    ``part``: write exactly one part of that name (a Dask shard), as ``extract_names``.
    ``pair_fn(name0, name1, entry0, entry1, conf)``: matches one pair instead of ``match_pair``
    (entries as ``FeatureCache.get``; ``rord.pipelines.stores.glue``).
    """
    keys = [names_to_pair(a, b) for a, b in pairs]

    def write(f: h5py.File, key: str, res: dict) -> None:
        write_match(f, key, res, conf["geometry"])

    with FeatureStore(features) as store:
        cache = FeatureCache(store)
        with PartWriter(out, meta, "matches", keys, write, part_size, first_index, part) as parts:
            for (a, b), key in zip(pairs, keys, strict=True):
                try:  # one bad pair (unreadable features, a matcher error) must not lose the run
                    if pair_fn is None:
                        res = match_pair(cache.get(a), cache.get(b), conf)
                    else:
                        res = pair_fn(a, b, cache.get(a), cache.get(b), conf)
                except Exception as e:  # noqa: BLE001
                    parts.add(key, error=f"{a} {b}: {failure_reason(e)}")
                else:
                    parts.add(key, res)
                if progress is not None:
                    progress(1)
        return {
            "pairs": len(pairs) - len(parts.failed),
            "loads": cache.loads,
            "failed": parts.failed,
        }


def match_conf(conf: dict | None) -> dict:
    """The store matcher's options, checked: geometry and threshold of the verification, and the
    ensemble's rule and keep fraction (``rord.matching.ENSEMBLE_CONF``'s checks)."""
    c = merge_conf(MATCH_DEFAULTS, conf)
    if c["geometry"] not in MIN_MATCHES:
        raise RordError(f"unknown geometry '{c['geometry']}' (homography, fundamental or none)")
    ensemble_conf({"keep_fraction": c["keep_fraction"], "rule": c["rule"] or "auto"})
    return c


def pair_ensemble(conf: dict) -> dict:
    """The ensemble options of a store matcher's ``conf`` (``match_conf`` + ``resolve_rule``)."""
    ens = {"keep_fraction": conf["keep_fraction"], "rule": conf["rule"]}
    if conf.get("union"):
        ens["union"] = conf["union"]
    return ens


def resolve_rule(features: str | Path, conf: dict) -> dict:
    """A rule left out (None) becomes the feature store's preset's own (``rord.presets``: the
    default matches with the union rule and its options, as two-image matching does)."""
    if conf["rule"] is not None:
        return conf
    with FeatureStore(features) as store:
        model = store.meta.get("model")
    own = matcher_conf(model)
    return (
        conf | {"rule": own["rule"]} | ({"union": own["union"]} if own["rule"] == "union" else {})
    )


def plan_matching(
    features: Path,
    pairs: Sequence[tuple[str, str]],
    out: Path,
    conf: dict,
    retry_failed: bool = False,
    extra_meta: dict | None = None,
) -> tuple[dict, list[tuple[str, str]], int, dict[str, str]]:
    """(meta, pairs still to match, #skipped, {pair key: reason} of this list's pairs that failed
    in an earlier run and are not retried) for a matching run."""
    with FeatureStore(features) as store:
        meta = match_meta(store, conf) | (extra_meta or {})
        plan = plan_pairs(pairs, store.names())
    done, failed = scan(out, meta)
    keys = {names_to_pair(a, b) for a, b in plan}
    old = {} if retry_failed else {k: r for k, r in failed.items() if k in keys}
    todo = [(a, b) for a, b in plan if (k := names_to_pair(a, b)) not in done and k not in old]
    return meta, todo, len(plan) - len(todo), old


def match_to_store(
    features: str | Path,
    pairs: Sequence[tuple[str, str]],
    out: str | Path,
    conf: dict | None = None,
    part_size: int | None = 256,
    show_progress: bool = True,
    retry_failed: bool = False,
    pair_fn: Callable[..., dict] | None = None,
    extra_meta: dict | None = None,
) -> dict:
    """Single-process matching of a pair list into matches.h5 (resumes like extraction).
    ``pair_fn`` (see ``match_names``) with ``extra_meta`` (its settings, in the store's meta):
    another matcher over the same store loop (``rord.pipelines.stores.glue``).

    ``failed``: {pair key: reason} of the list's pairs that failed (now, or earlier and not
    retried); they are recorded in the store."""
    features, out = Path(features), Path(out)
    conf = resolve_rule(features, match_conf(conf))
    if not features.is_file():
        raise RordError(f"feature store not found: {features}")
    with store_lock(out):
        meta, todo, skipped, old = plan_matching(
            features, pairs, out, conf, retry_failed, extra_meta
        )
        t0 = time.perf_counter()
        stats: dict = {"pairs": 0, "loads": 0, "failed": {}}
        if todo:
            with progress_bar(len(todo), "match", "pairs", show_progress) as bar:
                stats = match_names(
                    features, todo, out, meta, conf, 0, part_size, bar.update, pair_fn=pair_fn
                )
        seconds = time.perf_counter() - t0
        merge_parts(out, meta)
    return {
        "new": stats["pairs"],
        "skipped": skipped,
        "loads": stats["loads"],
        "failed": {**old, **stats["failed"]},
        "failed_now": len(stats["failed"]),
        "seconds": seconds,
    }


def set_threads() -> int:
    """Torch threads = the cores not already busy (OMP_NUM_THREADS, if set, wins).

    OpenMP threads that share a core with other work wait at every barrier: on the 2-core
    machine with a training run beside it, 2 threads extracted 4.6× slower than 1 (16 images,
    ``benchmarks/throughput.py --only --dask``). The loader process is not counted: decoding is
    ~5 % of a dense net's work.
    """
    if os.environ.get("OMP_NUM_THREADS"):
        return torch.get_num_threads()
    n = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    n = max(1, n or 1)
    busy = os.getloadavg()[0] if hasattr(os, "getloadavg") else 0.0
    free = max(1, min(n, int(n - busy + 0.5)))
    torch.set_num_threads(free)
    return free
