"""Feature and match stores filled over many images, in one process (``rord.pipelines.distributed``
shards the same work over Dask workers).

Extraction writes ``{head: Features}`` per image into parts of ``features.h5``; dense single-scale
D2 models run in batches of same-shaped images (``DenseExtractor.extract_batch``), decoding and
resizing happen in loader processes. Matching reads each image's features once (an LRU cache)
and writes hloc ``matches0`` per pair. Both resume whatever an earlier, killed run left
(``rord.io.h5store``: whole parts, merged into the store).
"""

from __future__ import annotations

import os
import time
from collections import OrderedDict
from collections.abc import Callable, Iterable, Iterator, Sequence
from pathlib import Path
from typing import Any

import cv2
import h5py
import numpy as np
import torch
from torch.utils.data import DataLoader
from tqdm import tqdm

from rord.conf import merge_conf
from rord.errors import RordError
from rord.extractors.dense import DenseExtractor, network_input, resize_bounded
from rord.extractors.opencv import OpenCVExtractor
from rord.io import h5store
from rord.io.h5store import (
    FeatureStore,
    merge_parts,
    names_to_pair,
    part_name,
    parts_dir,
    scan_done,
    store_lock,
    write_match,
    write_part,
)
from rord.io.images import read_image
from rord.matching import match_heads, verify
from rord.matching.ensemble import ENSEMBLE_CONF, ensemble_conf
from rord.matching.verify import MIN_MATCHES
from rord.types import Features

FLUSH_SECONDS = 30.0  # a part is written at least this often, so a kill loses little work


# -- extraction ----------------------------------------------------------------------------
def extractor_meta(extractor: Any, model: str, weights: Sequence[str] | None, fp16: bool) -> dict:
    """What decides the features' values: a store resumes only with the same."""
    parts = getattr(extractor, "parts", [extractor])
    confs = []
    for p in parts:
        conf = {k: v for k, v in getattr(p, "conf", {}).items() if k != "device"}
        if isinstance(p, DenseExtractor):
            conf["precision"] = p.precision
            conf["net"] = type(p.net).__name__
        elif isinstance(p, OpenCVExtractor):
            conf["opencv"] = p.kind
        confs.append(conf)
    return {
        "kind": "features",
        "model": model,
        "weights": [Path(w).name for w in weights or []],
        "heads": list(extractor.heads),
        "extractor": confs,
        "fp16": bool(fp16),
    }


def _batchable(extractor: Any) -> bool:
    """Single-scale plain dense nets with D2 detection; the rest goes through ``extract``."""
    return isinstance(extractor, DenseExtractor) and extractor.batchable


class _ImageDataset:
    """Decoding (and, for dense single-scale nets, resizing + normalising) in loader workers."""

    def __init__(self, root: Path, names: Sequence[str], extractor: Any) -> None:
        self.root, self.names = Path(root), list(names)
        self.dense = _batchable(extractor)
        self.input_conf = extractor.input_conf if self.dense else None

    def __len__(self) -> int:
        return len(self.names)

    def __getitem__(self, i: int) -> dict:
        name = self.names[i]
        try:
            rgb = read_image(self.root / name)
        except RordError as e:
            return {"name": name, "error": str(e)}
        if not self.dense:
            return {"name": name, "rgb": rgb, "error": None}
        c = self.input_conf
        h0, w0 = rgb.shape[:2]
        small, f = resize_bounded(rgb, c["max_edge"], c["max_sum_edges"])  # as extract does
        return {
            "name": name,
            "x": network_input(small, c["preprocessing"], c["pad_to"]),
            "shape": small.shape[:2],
            "size": (w0, h0),
            "f": f,
            "error": None,
        }


def _identity(x: Any) -> Any:
    return x


def _loader_init(_: int) -> None:
    torch.set_num_threads(1)
    cv2.setNumThreads(1)


def default_loader_workers(n_images: int) -> int:
    """Decoding processes: one on small machines, up to 4 on big ones (a GPU net outruns one).

    None below 100 images: starting one takes 1-5 s (it imports torch; 2 shared cores) and saves
    one decode per image (~10 ms for a 640×480 PNG, ~50 ms at 1600 px).
    """
    if n_images < 100:
        return 0
    ncpu = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return 1 if (ncpu or 1) <= 4 else min(4, (ncpu or 1) // 4)


def iter_extract(
    extractor: Any,
    root: Path,
    names: Sequence[str],
    batch_size: int | None = None,
    num_workers: int | None = None,
) -> Iterator[tuple[str, dict[str, Features] | None, str | None]]:
    """Yield (name, {head: Features} or None, error or None) for every image, in any order.

    Dense single-scale nets run in fixed-size batches of same-shaped images (default 8 on GPU;
    1 on CPU, where batching is no faster); everything else image by image. Results equal
    ``extractor.extract(read_image(path))`` (tested); on CPU they are bit-identical.
    """
    dense = _batchable(extractor)
    if batch_size is None:
        batch_size = 8 if dense and extractor.device.type == "cuda" else 1
    if num_workers is None:
        num_workers = default_loader_workers(len(names))
    ds = _ImageDataset(root, names, extractor)
    loader = DataLoader(
        ds,  # type: ignore[arg-type]
        batch_size=None,
        shuffle=False,
        num_workers=num_workers,
        collate_fn=_identity,
        worker_init_fn=_loader_init if num_workers else None,
        # not fork: a child forked after OpenCV's or OpenMP's thread pools ran can deadlock
        multiprocessing_context="forkserver" if num_workers else None,
        prefetch_factor=2 * batch_size if num_workers else None,
    )
    buckets: dict[tuple, list[dict]] = {}
    pending = 0
    for item in loader:
        if item["error"] is not None:
            yield item["name"], None, item["error"]
            continue
        if not dense:
            yield item["name"], extractor.extract(item["rgb"]), None
            continue
        key = tuple(item["x"].shape)
        buckets.setdefault(key, []).append(item)
        pending += 1
        if len(buckets[key]) >= batch_size:
            pending -= len(buckets[key])
            yield from _run_batch(extractor, buckets.pop(key))
        elif pending >= 4 * batch_size:  # many shapes: do not hold images back for long
            big = max(buckets, key=lambda k: len(buckets[k]))
            pending -= len(buckets[big])
            yield from _run_batch(extractor, buckets.pop(big))
    for key in list(buckets):
        yield from _run_batch(extractor, buckets.pop(key))


def _run_batch(extractor: DenseExtractor, items: list[dict]) -> Iterator[tuple[str, dict, None]]:
    """One forward pass for same-shaped images (``DenseExtractor.extract_batch``)."""
    x = np.stack([it["x"] for it in items])
    feats = extractor.extract_batch(
        x, [it["shape"] for it in items], [it["size"] for it in items], [it["f"] for it in items]
    )
    for it, f in zip(items, feats):
        yield it["name"], f, None


def extract_names(
    extractor: Any,
    root: Path,
    names: Sequence[str],
    out: Path,
    meta: dict,
    first_index: int = 0,
    part_size: int | None = 64,
    batch_size: int | None = None,
    num_workers: int | None = None,
    progress: Callable[[int], None] | None = None,
    part: str | None = None,
) -> tuple[int, list[str]]:
    """Extract ``names`` into parts of ``out`` (whole parts only); returns (#done, errors).

    A part is written every ``part_size`` images or ``FLUSH_SECONDS``, and on Ctrl-C, so an
    interrupted run loses at most the images since the last part. With ``part`` (a Dask shard)
    exactly one part of that name is written at the end, even an empty one: it marks the shard
    done.
    """
    if part is not None:
        part_size = None
    pd = parts_dir(out)
    fp16 = bool(meta["fp16"])
    buf: list[tuple[str, dict]] = []
    index = {n: i for i, n in enumerate(names)}
    errors: list[str] = []
    done = 0
    t_last = time.monotonic()

    def flush() -> None:
        nonlocal buf, t_last
        if not buf and part is None:
            return
        buf.sort(key=lambda nf: index[nf[0]])
        items = [n for n, _ in buf]
        chunk = buf

        def fill(f: h5py.File) -> None:
            for n, feats in chunk:
                h5store.write_features(f, n, feats, fp16)

        name = part or part_name("features", first_index + index[items[0]], items)
        write_part(pd, name, meta, fill)
        buf, t_last = [], time.monotonic()

    try:
        for name, feats, err in iter_extract(extractor, root, names, batch_size, num_workers):
            if err is not None:
                errors.append(err)
            else:
                buf.append((name, feats))
                done += 1
            if progress is not None:
                progress(1)
            full = part_size is not None and len(buf) >= part_size
            if full or (part_size is not None and time.monotonic() - t_last > FLUSH_SECONDS):
                flush()
    except KeyboardInterrupt:
        if part is None:
            flush()
        raise
    flush()
    return done, errors


def extract_to_store(
    extractor: Any,
    root: str | Path,
    names: Sequence[str],
    out: str | Path,
    meta: dict,
    part_size: int | None = 64,
    batch_size: int | None = None,
    num_workers: int | None = None,
    show_progress: bool = True,
) -> dict:
    """Single-process extraction into features.h5, resuming whatever an earlier run left."""
    out = Path(out)
    with store_lock(out):
        done_before = scan_done(out, meta)
        todo = [n for n in names if n not in done_before]
        t0 = time.perf_counter()
        errors: list[str] = []
        n_new = 0
        if todo:
            with tqdm(total=len(todo), desc="extract", disable=not show_progress) as bar:
                n_new, errors = extract_names(
                    extractor,
                    Path(root),
                    todo,
                    out,
                    meta,
                    0,
                    part_size,
                    batch_size,
                    num_workers,
                    bar.update,
                )
        seconds = time.perf_counter() - t0
        merge_parts(out, meta)
    return {"new": n_new, "skipped": len(names) - len(todo), "errors": errors, "seconds": seconds}


# -- matching ------------------------------------------------------------------------------
# verification off by default (COLMAP verifies itself); the ensemble's own defaults
MATCH_DEFAULTS = {
    "geometry": "none",
    "threshold": 3.0,
    "keep_fraction": ENSEMBLE_CONF["keep_fraction"],
    "rule": ENSEMBLE_CONF["rule"],
}


class FeatureCache:
    """LRU of images' features, so matching many pairs reads each image once (``loads`` counts)."""

    def __init__(self, store: FeatureStore, capacity: int = 4096) -> None:
        self.store, self.capacity = store, capacity
        self.items: OrderedDict[str, dict[str, Features]] = OrderedDict()
        self.loads = 0

    def get(self, name: str) -> dict[str, Features]:
        if name in self.items:
            self.items.move_to_end(name)
            return self.items[name]
        feats = self.store.read(name)
        self.loads += 1
        self.items[name] = feats
        if len(self.items) > self.capacity:
            self.items.popitem(last=False)
        return feats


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


def match_pair(f0: dict, f1: dict, conf: dict) -> dict[str, Any]:
    """One pair: MNN / correspondence ensemble, optional verification → hloc arrays."""
    m = match_heads(f0, f1, {"keep_fraction": conf["keep_fraction"], "rule": conf["rule"]})
    n0 = sum(len(f) for f in f0.values())
    raw = len(m)
    model = None
    if conf["geometry"] != "none":
        m = verify(m, {"geometry": conf["geometry"], "threshold": conf["threshold"]})
        model = m.model
        keep = m.inliers
    else:
        keep = np.ones(len(m), bool)
    if len(np.unique(m.idx0)) != len(m.idx0):  # cannot happen with MNN; matches0 needs it
        raise RuntimeError("a keypoint of image 0 is matched twice")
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
    feat = {k: v for k, v in store.meta.items() if k != "kind"}
    return {"kind": "matches", "features": feat, **{k: conf[k] for k in MATCH_DEFAULTS}}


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
) -> dict:
    """Match ``pairs`` into parts of ``out``; returns counts (pairs, feature loads).

    ``part``: write exactly one part of that name (a Dask shard), as ``extract_names``.
    """
    if part is not None:
        part_size = None
    pd = parts_dir(out)
    buf: list[tuple[str, dict]] = []
    t_last = time.monotonic()
    start = first_index

    def flush() -> None:
        nonlocal buf, t_last, start
        if not buf and part is None:
            return
        chunk = buf
        items = [k for k, _ in chunk]

        def fill(f: h5py.File) -> None:
            for k, res in chunk:
                write_match(f, k, res, conf["geometry"])

        write_part(pd, part or part_name("matches", start, items), meta, fill)
        start += len(chunk)
        buf, t_last = [], time.monotonic()

    with FeatureStore(features) as store:
        cache = FeatureCache(store)
        try:
            for a, b in pairs:
                res = match_pair(cache.get(a), cache.get(b), conf)
                buf.append((names_to_pair(a, b), res))
                if progress is not None:
                    progress(1)
                full = part_size is not None and len(buf) >= part_size
                if full or (part_size is not None and time.monotonic() - t_last > FLUSH_SECONDS):
                    flush()
        except KeyboardInterrupt:
            if part is None:
                flush()
            raise
        flush()
        return {"pairs": len(pairs), "loads": cache.loads}


def match_conf(conf: dict | None) -> dict:
    """The store matcher's options, checked: geometry and threshold of the verification, and the
    ensemble's rule and keep fraction (``rord.matching.ENSEMBLE_CONF``'s checks)."""
    c = merge_conf(MATCH_DEFAULTS, conf)
    if c["geometry"] not in MIN_MATCHES:
        raise RordError(f"unknown geometry '{c['geometry']}' (homography, fundamental or none)")
    ensemble_conf({"keep_fraction": c["keep_fraction"], "rule": c["rule"]})
    return c


def plan_matching(
    features: Path, pairs: Sequence[tuple[str, str]], out: Path, conf: dict
) -> tuple[dict, list[tuple[str, str]], int]:
    """(meta, pairs still to match, #already done) for a matching run."""
    with FeatureStore(features) as store:
        meta = match_meta(store, conf)
        plan = plan_pairs(pairs, store.names())
    done = scan_done(out, meta)
    todo = [(a, b) for a, b in plan if names_to_pair(a, b) not in done]
    return meta, todo, len(plan) - len(todo)


def match_to_store(
    features: str | Path,
    pairs: Sequence[tuple[str, str]],
    out: str | Path,
    conf: dict | None = None,
    part_size: int | None = 256,
    show_progress: bool = True,
) -> dict:
    """Single-process matching of a pair list into matches.h5 (resumes like extraction)."""
    features, out = Path(features), Path(out)
    conf = match_conf(conf)
    if not features.is_file():
        raise RordError(f"feature store not found: {features}")
    with store_lock(out):
        meta, todo, skipped = plan_matching(features, pairs, out, conf)
        t0 = time.perf_counter()
        stats = {"pairs": 0, "loads": 0}
        if todo:
            with tqdm(total=len(todo), desc="match", disable=not show_progress) as bar:
                stats = match_names(features, todo, out, meta, conf, 0, part_size, bar.update)
        seconds = time.perf_counter() - t0
        merge_parts(out, meta)
    return {"new": stats["pairs"], "skipped": skipped, "loads": stats["loads"], "seconds": seconds}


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
