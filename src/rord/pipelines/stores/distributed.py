"""Sharded extraction and matching on a Dask cluster (dask.distributed, an optional package).

Each task takes a contiguous shard of the image (or pair) list and writes one part file of the
store (``rord.io.h5store``: built under a temporary name, renamed when whole); ``merge_parts`` then
publishes the single store, as the single-process path does. Why this is safe against lost
workers: a part's name is a function of its shard, a task whose part already exists returns at
once, and the merge takes every item once. When a worker dies, the scheduler reruns its tasks
elsewhere; a half-written temporary file of the dead task is never renamed and is swept at the
merge. Nothing is lost or counted twice, and the store equals a single-process run's.

Workers need the images, the parts folder (next to ``--out``) and, for matching, features.h5 at
the same paths as the client: a local cluster, or a shared file system for ``tcp://`` ones.
"""

from __future__ import annotations

import contextlib
import json
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import h5py
import torch

from rord.errors import RordError
from rord.io.h5store import (
    list_items,
    merge_parts,
    names_to_pair,
    part_name,
    parts_dir,
    read_failed,
    scan,
    store_lock,
)
from rord.pipelines.cluster import (
    check_scheduler,
    get_client,
    run_tasks,
    shard_size,
    worker_threads,
)
from rord.pipelines.stores.extract import extract_names, extractor_meta
from rord.pipelines.stores.glue import pair_function, store_matcher
from rord.pipelines.stores.match import match_conf, match_names, plan_matching, resolve_rule
from rord.presets import build_from_spec

_EXTRACTORS: dict[str, Any] = {}  # per worker process: models are built once, not per shard
_METAS: dict[str, dict] = {}


def _extractor(spec: dict) -> Any:
    key = json.dumps(spec, sort_keys=True)
    if key not in _EXTRACTORS:
        _EXTRACTORS[key] = build_from_spec(spec)
    return _EXTRACTORS[key]


def meta_task(spec: dict, fp16: bool) -> dict:
    """The store's metadata as a worker's extractor sees it (its device decides the precision);
    computed once per worker and spec (it hashes the weights and parameters)."""
    key = json.dumps([spec, bool(fp16)], sort_keys=True)
    if key not in _METAS:
        _METAS[key] = extractor_meta(_extractor(spec), spec["model"], spec["weights"], fp16)
    return _METAS[key]


def _items_of_part(out: Path, part: str, kind: str) -> tuple[set[str], dict[str, str]] | None:
    """(items, failures) of a shard's part when an earlier attempt wrote it, else None."""
    path = parts_dir(out) / part
    if not path.exists():
        return None
    with h5py.File(path, "r") as f:
        return set(list_items(f, kind)), read_failed(f)


def _check_merged(added: int, results: list[dict], out: Path) -> None:
    expected = sum(r["n"] for r in results)
    if added < expected:
        raise RordError(
            f"workers reported {expected} new items but only {added} reached {out}: the workers "
            f"must write to {parts_dir(out)} on a file system the client shares"
        )


def extract_task(task: dict) -> dict:
    """Extract one shard into its own part; a no-op when that part already exists (a rerun)."""
    out = Path(task["out"])
    t0 = time.perf_counter()
    earlier = _items_of_part(out, task["part"], "features")
    if earlier is not None:  # an earlier attempt finished; its worker died before it reported
        done, failed = earlier
        return {"part": task["part"], "n": len(done), "failed": failed, "seconds": 0.0}
    torch.set_num_threads(worker_threads())
    ex = _extractor(task["spec"])
    meta = meta_task(task["spec"], task["meta"]["fp16"])
    given = {k: v for k, v in task["meta"].items() if k != "orientation"}
    if json.dumps(meta, sort_keys=True) != json.dumps(given, sort_keys=True):
        raise RordError("a worker builds a different extractor than the first one (device?)")
    turns = {n: tuple(t) for n, t in task.get("turns", {}).items()}
    n, failed = extract_names(
        ex,
        Path(task["root"]),
        task["names"],
        out,
        task["meta"],
        num_workers=0,
        part=task["part"],
        turns=turns or None,
    )
    return {"part": task["part"], "n": n, "failed": failed, "seconds": time.perf_counter() - t0}


def match_task(task: dict) -> dict:
    out = Path(task["out"])
    t0 = time.perf_counter()
    earlier = _items_of_part(out, task["part"], "matches")
    if earlier is not None:
        done, failed = earlier
        return {
            "part": task["part"], "n": len(done), "loads": 0, "fixed": 0, "failed": failed,
            "seconds": 0.0,
        }  # fmt: skip
    torch.set_num_threads(worker_threads())
    pairs = [tuple(p) for p in task["pairs"]]
    fn = pair_function(task["plan"], task["features"])
    stats = match_names(
        Path(task["features"]), pairs, out, task["meta"], task["conf"], part=task["part"],
        pair_fn=fn,
    )  # fmt: skip
    return {
        "part": task["part"],
        "n": stats["pairs"],
        "loads": stats["loads"],
        "fixed": getattr(fn, "fixed", 0),
        "failed": stats["failed"],
        "seconds": time.perf_counter() - t0,
    }


def extract_distributed(
    root: str | Path,
    names: Sequence[str],
    out: str | Path,
    spec: dict,
    fp16: bool = False,
    scheduler: str | None = None,
    workers: int | None = None,
    client: Any = None,
    shard: int | None = None,
    on_done: Callable[[dict, Any], None] | None = None,
    retry_failed: bool = False,
    turns: dict[str, tuple[float, float]] | None = None,
    orientation: dict | None = None,
) -> dict:
    """Extraction sharded over Dask workers into ``out`` (resumes like the single-process path).

    ``spec`` holds the command-line model options (``rord.presets.SPEC_KEYS``); ``on_done(result,
    client)`` is called as each shard finishes (progress, tests). ``turns`` (name → (turn,
    angle)) and ``orientation`` (its ``rord.pipelines.stores.oriented.orientation_meta``): each
    image extracted upright, as ``extract_to_store`` does with them.
    """
    out = Path(out).absolute()
    if client is None:
        check_scheduler(scheduler, workers)
    with store_lock(out), contextlib.ExitStack() as stack:
        if client is None:
            client = stack.enter_context(get_client(scheduler, workers))
        meta = client.submit(meta_task, spec, fp16, pure=False).result()
        if turns:
            meta = meta | {"orientation": orientation}
        done, failed_before = scan(out, meta)
        wanted = set(names)
        old = {} if retry_failed else {n: r for n, r in failed_before.items() if n in wanted}
        todo = [(i, n) for i, n in enumerate(names) if n not in done and n not in old]
        n_workers = len(client.scheduler_info()["workers"]) or 1
        size = shard or shard_size(len(todo), n_workers, 64)
        tasks = []
        for s in range(0, len(todo), size):
            chunk = todo[s : s + size]
            items = [n for _, n in chunk]
            tasks.append(
                {
                    "root": str(Path(root).absolute()),
                    "names": items,
                    "out": str(out),
                    "part": part_name("features", chunk[0][0], items),
                    "meta": meta,
                    "spec": spec,
                    "turns": {n: list(turns[n]) for n in items if turns and n in turns},
                }
            )
        t0 = time.perf_counter()
        results = run_tasks(client, extract_task, tasks, "extract", on_done)
        seconds = time.perf_counter() - t0
        stack.close()  # a local cluster's memory back before the merge
        _check_merged(merge_parts(out, meta), results, out)
    failed = {n: e for r in results for n, e in r["failed"].items()}
    return {
        "new": sum(r["n"] for r in results),
        "skipped": len(names) - len(todo),
        "failed": {**old, **failed},
        "failed_now": len(failed),
        "seconds": seconds,
        "shards": len(tasks),
        "workers": n_workers,
    }


def match_distributed(
    features: str | Path,
    pairs: Sequence[tuple[str, str]],
    out: str | Path,
    conf: dict | None = None,
    scheduler: str | None = None,
    workers: int | None = None,
    client: Any = None,
    shard: int | None = None,
    on_done: Callable[[dict, Any], None] | None = None,
    retry_failed: bool = False,
    matcher: str | None = None,
    glue_conf: dict | None = None,
    use_orientation: bool = True,
) -> dict:
    """Matching sharded over Dask workers, with any store matcher (``matcher``, ``glue_conf`` and
    ``use_orientation`` as ``rord.pipelines.stores.glue.match_store``, which gives the same store
    in one process); each shard reads its images' features once, so a worker holds at most one
    shard's images whatever the collection's size."""
    features, out = Path(features).absolute(), Path(out).absolute()
    if client is None:
        check_scheduler(scheduler, workers)
    plan = store_matcher(features, matcher, conf, glue_conf, use_orientation)
    conf = resolve_rule(features, match_conf(plan["conf"]))
    with store_lock(out), contextlib.ExitStack() as stack:
        meta, todo, skipped, old = plan_matching(
            features, pairs, out, conf, retry_failed, plan["extra_meta"]
        )
        if client is None:
            client = stack.enter_context(get_client(scheduler, workers))
        n_workers = len(client.scheduler_info()["workers"]) or 1
        size = shard or shard_size(len(todo), n_workers, 2048)
        tasks = []
        for s in range(0, len(todo), size):
            chunk = todo[s : s + size]
            keys = [names_to_pair(a, b) for a, b in chunk]
            tasks.append(
                {
                    "features": str(features),
                    "pairs": [list(p) for p in chunk],
                    "out": str(out),
                    "part": part_name("matches", s, keys),
                    "meta": meta,
                    "conf": conf,
                    "plan": plan,
                }
            )
        t0 = time.perf_counter()
        results = run_tasks(client, match_task, tasks, "match", on_done)
        seconds = time.perf_counter() - t0
        stack.close()
        _check_merged(merge_parts(out, meta), results, out)
    failed = {k: e for r in results for k, e in r["failed"].items()}
    return {
        "new": sum(r["n"] for r in results),
        "skipped": skipped,
        "failed": {**old, **failed},
        "failed_now": len(failed),
        "loads": sum(r["loads"] for r in results),
        **(
            {"fixed_rotation_pairs": sum(r["fixed"] for r in results)}
            if plan["kind"] == "oriented"
            else {}
        ),
        "seconds": seconds,
        "shards": len(tasks),
        "workers": n_workers,
    }
