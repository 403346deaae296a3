"""Feature and match stores filled over many images, in one process (``rord.pipelines.stores.distributed``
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
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import torch

from rord.conf import file_digest
from rord.errors import RordError
from rord.extractors.dense import DenseExtractor, network_input, resize_bounded
from rord.extractors.opencv import OpenCVExtractor
from rord.extractors.scale_views import ScaleViews
from rord.extractors.views import RotatedViews
from rord.io import h5store
from rord.io.h5store import (
    merge_parts,
    scan,
    store_lock,
)
from rord.io.images import read_image
from rord.pipelines.stores.oriented import features_to_original, turn_for_extraction, write_turn
from rord.pipelines.stores.parts import PartWriter, failure_reason
from rord.presets import bundled_file, requires
from rord.progress import progress_bar
from rord.types import Features, PointSet


# -- extraction ----------------------------------------------------------------------------
def extractor_meta(extractor: Any, model: str, weights: Sequence[str] | None, fp16: bool) -> dict:
    """What decides the features' values: a store resumes only with the same.

    The extractor's complete options after the strict merge (nested for views and paired nets),
    each weights file's name and content SHA-256 (the bundled file when none is given), and a hash
    of the networks' parameters themselves."""
    files = [Path(w) for w in weights or []]
    bundled = bundled_file(model)
    if not files and bundled is not None and bundled.is_file():
        files = [bundled]
    meta = {
        "kind": "features",
        "layout": "one keypoint set per image",
        "model": model,
        "weights": [{"file": f.name, "sha256": file_digest(f)} for f in files],
        "heads": list(extractor.heads),
        "extractor": describe_extractor(extractor),
        "fp16": bool(fp16),
    }
    packages = requires(model)
    if packages:  # peers: their weights ship inside these packages
        meta["packages"] = {m: _package_version(m) for m in packages}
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

    def __init__(
        self, root: Path, names: Sequence[str], extractor: Any, turns: dict | None = None
    ) -> None:
        self.root, self.names = Path(root), list(names)
        self.dense = _batchable(extractor)
        self.input_conf = extractor.input_conf if self.dense else None
        self.turns = turns or {}  # name -> (turn, angle): rord.pipelines.stores.oriented

    def __len__(self) -> int:
        return len(self.names)

    def __getitem__(self, i: int) -> dict:
        name = self.names[i]
        try:
            rgb = read_image(self.root / name)
        except Exception as e:  # noqa: BLE001 - any image that cannot be read is recorded
            return {"name": name, "error": failure_reason(e)}
        size0 = (rgb.shape[1], rgb.shape[0])
        rgb, H = turn_for_extraction(rgb, self.turns.get(name, (0.0, 0.0))[0])
        back = None if H is None else (H, size0)  # features go back to the original's pixels
        if not self.dense:
            return {"name": name, "rgb": rgb, "error": None, "back": back}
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
            "back": back,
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
    turns: dict | None = None,
) -> Iterator[tuple[str, dict[str, Features] | None, str | None]]:
    """Yield (name, {head: Features} or None, error or None) for every image, in any order.

    Dense single-scale nets run in fixed-size batches of same-shaped images (default 8 on GPU;
    1 on CPU, where batching is no faster); everything else image by image. Images are decoded
    (and, for dense nets, resized and normalised) ahead in ``num_workers`` threads. Results
    equal ``extractor.extract(read_image(path))`` (tested); on CPU they are bit-identical.
    ``turns`` (name → (turn, angle), ``rord.pipelines.stores.oriented``): each image is turned
    before extraction and its keypoints come back in the original image's pixels.
    """
    dense = _batchable(extractor)
    if batch_size is None:
        batch_size = 8 if dense and extractor.device.type == "cuda" else 1
    if num_workers is None:
        num_workers = default_loader_workers(len(names))
    ds = _ImageDataset(root, names, extractor, turns)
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
            yield item["name"], _back(feats, item["back"]), None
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
        yield it["name"], _back(f, it["back"]), None


def _back(feats: dict[str, Features], back: tuple | None) -> dict[str, Features]:
    return feats if back is None else features_to_original(feats, *back)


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
    turns: dict | None = None,
) -> tuple[int, dict[str, str]]:
    """Extract ``names`` into parts of ``out`` (whole parts only); returns (#done, {name: reason}
    of the images that failed, which the parts record too).

    Parts are written as ``rord.pipelines.stores.parts.PartWriter`` says (every ``part_size``
    images, ``FLUSH_SECONDS`` and on Ctrl-C; one part named ``part`` for a Dask shard).
    """
    fp16 = bool(meta["fp16"])

    def write(f: h5py.File, name: str, points: PointSet) -> None:
        h5store.write_features(f, name, points, fp16)
        if turns and name in turns:  # the turn that made it upright (keypoints: original pixels)
            write_turn(f[name], *turns[name])

    with PartWriter(out, meta, "features", names, write, part_size, first_index, part) as parts:
        for name, feats, err in iter_extract(
            extractor, root, names, batch_size, num_workers, turns
        ):
            if err is not None:
                parts.add(name, error=err)
            else:
                _add_points(parts, name, feats)
            if progress is not None:
                progress(1)
    return parts.done, parts.failed


def _add_points(parts: PartWriter, name: str, feats: dict) -> None:
    try:  # the one-keypoint-set form, checked here: a bad set fails its image only
        points = PointSet.from_heads(feats)
        _check_storable(points)
    except Exception as e:  # noqa: BLE001
        parts.add(name, error=failure_reason(e))
    else:
        parts.add(name, points)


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
    turns: dict | None = None,
) -> dict:
    """Single-process extraction into features.h5, resuming whatever an earlier run left.
    ``turns``: upright by an orientation (``rord.pipelines.stores.oriented``; its
    ``orientation_meta`` belongs in ``meta``).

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
                    turns=turns,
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
