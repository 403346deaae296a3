"""Feature and match stores filled over many images, in one process (``rord.pipelines.distributed``
shards the same work over Dask workers).

Extraction writes ``{head: Features}`` per image into parts of ``features.h5``; dense single-scale
D2 models run in batches of same-shaped images (``DenseExtractor.extract_batch``), decoding and
resizing happen in loader threads. Matching reads each image's features once (an LRU cache)
and writes hloc ``matches0`` per pair. Both resume whatever an earlier, killed run left
(``rord.io.h5store``: whole parts, merged into the store).
"""

from __future__ import annotations

import hashlib
import importlib.metadata
import itertools
import json
import os
import time
from collections import OrderedDict, deque
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import torch

from rord.conf import file_digest, merge_conf
from rord.errors import RordError
from rord.extractors.dense import DenseExtractor, network_input, resize_bounded
from rord.extractors.opencv import OpenCVExtractor
from rord.extractors.registry import REGISTRY, model_ensemble
from rord.extractors.scale_views import ScaleViews
from rord.extractors.views import RotatedViews
from rord.io import h5store
from rord.io.h5store import (
    FeatureStore,
    merge_parts,
    names_to_pair,
    part_name,
    parts_dir,
    scan,
    store_lock,
    write_match,
    write_part,
)
from rord.io.images import read_image
from rord.matching import match_heads, verify
from rord.matching.ensemble import ENSEMBLE_CONF, ensemble_conf
from rord.matching.verify import MIN_MATCHES, VERIFY_CONF
from rord.progress import progress_bar
from rord.types import Features, PointSet, point_matches

FLUSH_SECONDS = 30.0  # a part is written at least this often, so a kill loses little work


# -- extraction ----------------------------------------------------------------------------
def extractor_meta(extractor: Any, model: str, weights: Sequence[str] | None, fp16: bool) -> dict:
    """What decides the features' values: a store resumes only with the same.

    The extractor's complete options after the strict merge (nested for views and paired nets),
    each weights file's name and content SHA-256 (the bundled file when none is given), and a hash
    of the networks' parameters themselves."""
    files = [Path(w) for w in weights or []]
    spec = REGISTRY.get(model)
    if not files and spec is not None and spec.file is not None and spec.file.is_file():
        files = [spec.file]
    meta = {
        "kind": "features",
        "layout": "one keypoint set per image",
        "model": model,
        "weights": [{"file": f.name, "sha256": file_digest(f)} for f in files],
        "heads": list(extractor.heads),
        "extractor": describe_extractor(extractor),
        "fp16": bool(fp16),
    }
    if spec is not None and spec.requires:  # peers: their weights ship inside these packages
        meta["packages"] = {m: _package_version(m) for m in spec.requires}
    nets = _nets(extractor)
    if nets:
        h = hashlib.sha256()
        for net in nets:
            for k, v in net.state_dict().items():
                h.update(k.encode())
                h.update(v.detach().float().cpu().numpy().tobytes())
        meta["parameters_sha256"] = h.hexdigest()
    return meta


def _package_version(module: str) -> str | None:
    dists = importlib.metadata.packages_distributions().get(module, [module])
    try:
        return importlib.metadata.version(dists[0])
    except importlib.metadata.PackageNotFoundError:
        return None


def describe_extractor(ex: Any) -> dict:
    """An extractor's resolved options as JSON (the device, which does not change values, left out)."""
    if isinstance(ex, RotatedViews):
        return {
            "views": [float(a) for a in ex.angles],
            "view_crop": ex.crop,
            "view_border": ex.border,
            "base": describe_extractor(ex.base),
        }
    if isinstance(ex, ScaleViews):
        return {
            "scale_views": ex.factors,
            "scale_view_turns": [float(a) for a in ex.turns],
            "inner": describe_extractor(ex.inner),
        }
    if hasattr(ex, "parts"):
        return {"parts": [describe_extractor(p) for p in ex.parts]}
    conf = {k: v for k, v in getattr(ex, "conf", {}).items() if k != "device"}
    out: dict = {"class": type(ex).__name__, **json.loads(json.dumps(conf, default=str))}
    if isinstance(ex, DenseExtractor):
        out |= {"precision": ex.precision, "net": type(ex.net).__name__}
        out["point_sets"] = ex.point_sets
    elif isinstance(ex, OpenCVExtractor):
        out["opencv"] = ex.kind
    else:
        out["name"] = getattr(ex, "name", None)
    return out


def _nets(ex: Any) -> list:
    if isinstance(ex, ScaleViews):
        return _nets(ex.inner)
    if isinstance(ex, RotatedViews):
        return _nets(ex.base)
    if hasattr(ex, "parts"):
        return [n for p in ex.parts for n in _nets(p)]
    net = getattr(ex, "net", None)
    return [net] if isinstance(net, torch.nn.Module) else []


def _batchable(extractor: Any) -> bool:
    """Single-scale plain dense nets with D2 detection; the rest goes through ``extract``."""
    return isinstance(extractor, DenseExtractor) and extractor.batchable


class _ImageDataset:
    """Decoding (and, for dense single-scale nets, resizing + normalising) of one image."""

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
        except Exception as e:  # noqa: BLE001 - any image that cannot be read is recorded
            return {"name": name, "error": failure_reason(e)}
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


def default_loader_workers(n_images: int) -> int:
    """Decoding threads: one on small machines, up to 4 on big ones (a GPU net outruns one);
    none for a single image. Threads, not processes: OpenCV's decoding and resizing release the
    GIL, a thread starts at once (a process imports torch: 1-5 s here), and nothing outlives the
    command when it is killed (a forkserver-started worker did, with the fork server and the
    resource tracker, for minutes)."""
    if n_images < 2:
        return 0
    ncpu = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return 1 if (ncpu or 1) <= 4 else min(4, (ncpu or 1) // 4)


def prefetch(fn: Callable[[Any], Any], items: Sequence[Any], workers: int, depth: int) -> Iterator:
    """``map(fn, items)`` in order, with up to ``depth`` items computed ahead by ``workers``
    threads (0: in the calling thread)."""
    if workers <= 0:
        yield from map(fn, items)
        return
    pool = ThreadPoolExecutor(workers, thread_name_prefix="rord-decode")
    try:
        queue: deque = deque()
        it = iter(items)
        for x in itertools.islice(it, max(1, depth)):
            queue.append(pool.submit(fn, x))
        while queue:
            fut = queue.popleft()
            for x in itertools.islice(it, 1):
                queue.append(pool.submit(fn, x))
            yield fut.result()
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def iter_extract(
    extractor: Any,
    root: Path,
    names: Sequence[str],
    batch_size: int | None = None,
    num_workers: int | None = None,
) -> Iterator[tuple[str, dict[str, Features] | None, str | None]]:
    """Yield (name, {head: Features} or None, error or None) for every image, in any order.

    Dense single-scale nets run in fixed-size batches of same-shaped images (default 8 on GPU;
    1 on CPU, where batching is no faster); everything else image by image. Images are decoded
    (and, for dense nets, resized and normalised) ahead in ``num_workers`` threads. Results
    equal ``extractor.extract(read_image(path))`` (tested); on CPU they are bit-identical.
    """
    dense = _batchable(extractor)
    if batch_size is None:
        batch_size = 8 if dense and extractor.device.type == "cuda" else 1
    if num_workers is None:
        num_workers = default_loader_workers(len(names))
    ds = _ImageDataset(root, names, extractor)
    loader = prefetch(ds.__getitem__, range(len(ds)), num_workers, 2 * batch_size + num_workers)
    buckets: dict[tuple, list[dict]] = {}
    pending = 0
    for item in loader:
        if item["error"] is not None:
            yield item["name"], None, item["error"]
            continue
        if not dense:
            try:
                feats = extractor.extract(item["rgb"])
            except Exception as e:  # noqa: BLE001 - one bad image must not lose the run
                yield item["name"], None, failure_reason(e)
                continue
            yield item["name"], feats, None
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


def _run_batch(
    extractor: DenseExtractor, items: list[dict]
) -> Iterator[tuple[str, dict | None, str | None]]:
    """One forward pass for same-shaped images (``DenseExtractor.extract_batch``); when it fails,
    the images one by one, so only the ones that fail alone are recorded as failed."""
    x = np.stack([it["x"] for it in items])
    try:
        feats = extractor.extract_batch(
            x,
            [it["shape"] for it in items],
            [it["size"] for it in items],
            [it["f"] for it in items],
        )
    except Exception as e:  # noqa: BLE001
        if len(items) == 1:
            yield items[0]["name"], None, failure_reason(e)
            return
        for it in items:
            yield from _run_batch(extractor, [it])
        return
    for it, f in zip(items, feats):
        yield it["name"], f, None


def failure_reason(e: BaseException) -> str:
    """One line for the failure record: rord's own message, else the exception's type and text."""
    text = " ".join(str(e).split()) or "no message"
    return text if isinstance(e, RordError) else f"{type(e).__name__}: {text}"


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
) -> tuple[int, dict[str, str]]:
    """Extract ``names`` into parts of ``out`` (whole parts only); returns (#done, {name: reason}
    of the images that failed, which the parts record too).

    A part is written every ``part_size`` images or ``FLUSH_SECONDS``, and on Ctrl-C, so an
    interrupted run loses at most the images since the last part. With ``part`` (a Dask shard)
    exactly one part of that name is written at the end, even an empty one: it marks the shard
    done.
    """
    if part is not None:
        part_size = None
    pd = parts_dir(out)
    fp16 = bool(meta["fp16"])
    buf: list[tuple[str, dict | None, str | None]] = []
    index = {n: i for i, n in enumerate(names)}
    failed: dict[str, str] = {}
    done = 0
    t_last = time.monotonic()

    def flush() -> None:
        nonlocal buf, t_last
        if not buf and part is None:
            return
        buf.sort(key=lambda nf: index[nf[0]])
        items = [n for n, _, _ in buf]
        chunk = [(n, f) for n, f, err in buf if err is None]
        bad = {n: err for n, _, err in buf if err is not None}

        def fill(f: h5py.File) -> None:
            for n, feats in chunk:
                h5store.write_features(f, n, feats, fp16)

        name = part or part_name("features", first_index + index[items[0]], items)
        write_part(pd, name, meta, fill, bad)
        buf, t_last = [], time.monotonic()

    try:
        for name, feats, err in iter_extract(extractor, root, names, batch_size, num_workers):
            if err is not None:
                failed[name] = err
                buf.append((name, None, err))
            else:
                try:  # the one-keypoint-set form, checked here: a bad set fails its image only
                    points = PointSet.from_heads(feats)
                    _check_storable(points)
                except Exception as e:  # noqa: BLE001
                    failed[name] = failure_reason(e)
                    buf.append((name, None, failed[name]))
                else:
                    buf.append((name, points, None))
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
    return done, failed


def _check_storable(points: PointSet) -> None:
    dims = {d.shape[1] for d in points.descriptors.values() if len(d)}
    if len(dims) > 1:
        raise RordError("the heads' descriptors differ in size; they cannot share one store")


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
    retry_failed: bool = False,
) -> dict:
    """Single-process extraction into features.h5, resuming whatever an earlier run left.

    Returns counts and ``failed`` ({name: reason} of this list's images that failed, now or in an
    earlier run: those are recorded in the store and skipped unless ``retry_failed``)."""
    out = Path(out)
    with store_lock(out):
        done_before, failed_before = scan(out, meta)
        wanted = set(names)
        old = {} if retry_failed else {n: r for n, r in failed_before.items() if n in wanted}
        todo = [n for n in names if n not in done_before and n not in old]
        t0 = time.perf_counter()
        failed: dict[str, str] = {}
        n_new = 0
        if todo:
            with progress_bar(len(todo), "extract", "img", show_progress) as bar:
                n_new, failed = extract_names(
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
    skipped = len(names) - len(todo)
    return {
        "new": n_new,
        "skipped": skipped,
        "failed": {**old, **failed},
        "failed_now": len(failed),
        "seconds": seconds,
    }


# -- matching ------------------------------------------------------------------------------
# verification off by default (COLMAP verifies itself); the ensemble's own defaults
MATCH_DEFAULTS = {
    "geometry": "none",
    "threshold": 3.0,
    "keep_fraction": ENSEMBLE_CONF["keep_fraction"],
    "rule": ENSEMBLE_CONF["rule"],
}


class FeatureCache:
    """LRU of images' features, so matching many pairs reads each image once (``loads`` counts).

    ``get`` gives ``(PointSet, {head: Features})``: the stored keypoint set and the matcher's view
    of it."""

    def __init__(self, store: FeatureStore, capacity: int = 4096) -> None:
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
        model = m.model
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
) -> dict:
    """Match ``pairs`` into parts of ``out``; returns counts (pairs, feature loads) and
    ``failed`` ({pair key: reason} of the pairs that failed, which the parts record too).

    ``part``: write exactly one part of that name (a Dask shard), as ``extract_names``.
    """
    if part is not None:
        part_size = None
    pd = parts_dir(out)
    buf: list[tuple[str, dict | None, str | None]] = []
    failed: dict[str, str] = {}
    t_last = time.monotonic()
    start = first_index

    def flush() -> None:
        nonlocal buf, t_last, start
        if not buf and part is None:
            return
        chunk = buf
        items = [k for k, _, _ in chunk]
        bad = {k: err for k, _, err in chunk if err is not None}

        def fill(f: h5py.File) -> None:
            for k, res, err in chunk:
                if err is None:
                    write_match(f, k, res, conf["geometry"])

        write_part(pd, part or part_name("matches", start, items), meta, fill, bad)
        start += len(chunk)
        buf, t_last = [], time.monotonic()

    with FeatureStore(features) as store:
        cache = FeatureCache(store)
        try:
            for a, b in pairs:
                key = names_to_pair(a, b)
                try:  # one bad pair (unreadable features, a matcher error) must not lose the run
                    res = match_pair(cache.get(a), cache.get(b), conf)
                except Exception as e:  # noqa: BLE001
                    failed[key] = f"{a} {b}: {failure_reason(e)}"
                    buf.append((key, None, failed[key]))
                else:
                    buf.append((key, res, None))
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
        return {"pairs": len(pairs) - len(failed), "loads": cache.loads, "failed": failed}


def match_conf(conf: dict | None) -> dict:
    """The store matcher's options, checked: geometry and threshold of the verification, and the
    ensemble's rule and keep fraction (``rord.matching.ENSEMBLE_CONF``'s checks)."""
    c = merge_conf(MATCH_DEFAULTS, conf)
    if c["geometry"] not in MIN_MATCHES:
        raise RordError(f"unknown geometry '{c['geometry']}' (homography, fundamental or none)")
    ensemble_conf({"keep_fraction": c["keep_fraction"], "rule": c["rule"]})
    return c


def pair_ensemble(conf: dict) -> dict:
    """The ensemble options of a store matcher's ``conf`` (``match_conf`` + ``resolve_rule``)."""
    ens = {"keep_fraction": conf["keep_fraction"], "rule": conf["rule"]}
    if conf.get("union"):
        ens["union"] = conf["union"]
    return ens


def resolve_rule(features: str | Path, conf: dict) -> dict:
    """A rule left at 'auto' becomes the feature store's model's own (``ModelSpec.ensemble``:
    'rord-ce-union' matches with the union rule and its options, as two-image matching does)."""
    if conf["rule"] != "auto":
        return conf
    with FeatureStore(features) as store:
        model = store.meta.get("model")
    own = model_ensemble(model, {"rule": "auto"})
    return conf | {k: v for k, v in own.items() if k in ("rule", "union")}


def plan_matching(
    features: Path,
    pairs: Sequence[tuple[str, str]],
    out: Path,
    conf: dict,
    retry_failed: bool = False,
) -> tuple[dict, list[tuple[str, str]], int, dict[str, str]]:
    """(meta, pairs still to match, #skipped, {pair key: reason} of this list's pairs that failed
    in an earlier run and are not retried) for a matching run."""
    with FeatureStore(features) as store:
        meta = match_meta(store, conf)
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
) -> dict:
    """Single-process matching of a pair list into matches.h5 (resumes like extraction).

    ``failed``: {pair key: reason} of the list's pairs that failed (now, or earlier and not
    retried); they are recorded in the store."""
    features, out = Path(features), Path(out)
    conf = resolve_rule(features, match_conf(conf))
    if not features.is_file():
        raise RordError(f"feature store not found: {features}")
    with store_lock(out):
        meta, todo, skipped, old = plan_matching(features, pairs, out, conf, retry_failed)
        t0 = time.perf_counter()
        stats: dict = {"pairs": 0, "loads": 0, "failed": {}}
        if todo:
            with progress_bar(len(todo), "match", "pairs", show_progress) as bar:
                stats = match_names(features, todo, out, meta, conf, 0, part_size, bar.update)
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
