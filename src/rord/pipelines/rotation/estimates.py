"""The pairwise rotation estimates of a collection, the cost of orienting it: each image described
once per pass, in one process or sharded over Dask workers, and logged as they come.

The log (``EstimateLog``) is an append-only file of JSON lines: a header with the estimator's
settings, then one line per estimate with the two images' fingerprints (size and modification
time, or a hash of an array). A rerun takes every logged estimate whose images are unchanged and
estimates only the rest; other estimator settings refuse (the device is not a setting: the same
network gives the same angles on either); a line cut short by a kill is dropped. On Dask each task
is a contiguous shard of the pair list (neighbouring pairs share images, so a shard describes
each of its images once); its estimates reach the log as each shard finishes, so a killed run
loses at most the shards in flight.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import time
from collections import Counter
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from rord.errors import RordError
from rord.io.images import read_image, to_rgb_uint8
from rord.pipelines.cluster import get_client, run_tasks, shard_size, worker_threads
from rord.pipelines.rotation.estimate import RotationEstimator
from rord.progress import progress_bar

Estimate = tuple[float, float, dict]  # (angle, confidence, info)
HEADER = "rord-orient-estimates"
_ESTIMATORS: dict[str, RotationEstimator] = {}  # per Dask worker process: built once


def load_source(src: str | Path | np.ndarray) -> np.ndarray:
    return to_rgb_uint8(src) if isinstance(src, np.ndarray) else read_image(src)


def fingerprint(src: str | Path | np.ndarray) -> str:
    """What tells a changed image from the same one: a file's size and modification time, an
    array's content hash."""
    if isinstance(src, np.ndarray):
        return "array:" + hashlib.sha1(np.ascontiguousarray(src).tobytes()).hexdigest()[:20]
    try:
        st = Path(src).stat()
    except OSError:
        return "missing"
    return f"{st.st_size}:{st.st_mtime_ns}"


def estimator_settings(estimator: RotationEstimator) -> dict:
    """The settings that decide an estimate (the estimator's conf but its device)."""
    return json.loads(json.dumps({k: v for k, v in estimator.conf.items() if k != "device"}))


class EstimateLog:
    """The resume file of ``orient_collection`` (see module docstring)."""

    def __init__(self, path: str | Path, settings: dict, sources: dict) -> None:
        self.path = Path(path)
        self.now = {n: fingerprint(s) for n, s in sources.items()}
        self.done: dict[tuple[int, str, str], Estimate] = {}
        lines: list[str] = []
        if self.path.exists():
            raw = self.path.read_bytes()
            whole = raw[: raw.rfind(b"\n") + 1]
            if len(whole) < len(raw):  # the last line was cut by a kill
                with self.path.open("r+b") as f:
                    f.truncate(len(whole))
            try:
                lines = whole.decode("utf-8").splitlines()
                head = json.loads(lines[0]) if lines else None
                rows = [json.loads(x) for x in lines[1:]]
            except (UnicodeDecodeError, ValueError):
                raise RordError(f"{self.path} is not an orientation estimates log") from None
            if head is not None and (not isinstance(head, dict) or HEADER not in head):
                raise RordError(f"{self.path} is not an orientation estimates log")
            if head is not None and head[HEADER] != settings:
                diff = sorted(k for k in set(head[HEADER]) | set(settings)
                              if head[HEADER].get(k) != settings.get(k))  # fmt: skip
                raise RordError(
                    f"{self.path} holds estimates made with other settings ({', '.join(diff)}): "
                    "use those, or delete it to start again"
                )
            for r in rows:
                a, b = r["pair"]
                if [self.now.get(a), self.now.get(b)] == r["fp"]:
                    self.done[(r["pass"], a, b)] = (r["angle"], r["confidence"], r["info"])
        self.file = self.path.open("a", encoding="utf-8")
        if not lines:
            self._write({HEADER: settings})

    def _write(self, row: dict) -> None:
        self.file.write(json.dumps(row) + "\n")
        self.file.flush()

    def get(self, pass_: int, a: str, b: str) -> Estimate | None:
        return self.done.get((pass_, a, b))

    def add(self, pass_: int, a: str, b: str, res: Estimate) -> None:
        angle, conf, info = res
        self.done[(pass_, a, b)] = res
        fp = [self.now[a], self.now[b]]
        self._write({"pass": pass_, "pair": [a, b], "fp": fp, "angle": angle,
                     "confidence": conf, "info": info})  # fmt: skip

    def close(self) -> None:
        self.file.close()


class _Features:
    """Each image described once per pass, kept only while a planned pair still needs it."""

    def __init__(self, estimator: RotationEstimator, sources: dict, pairs: list, bad: dict):
        self.estimator, self.sources, self.bad = estimator, sources, bad
        self.left = Counter(x for p in pairs for x in p)
        self.feats: dict[str, dict] = {}
        self.seconds = 0.0

    def get(self, name: str) -> dict | None:
        if name in self.bad:
            return None
        if name not in self.feats:
            t0 = time.perf_counter()
            try:
                self.feats[name] = self.estimator.features(load_source(self.sources[name]))
            except RordError as e:
                msg = str(e)
                self.bad[name] = msg if name in msg else f"{name}: {msg}"
                return None
            finally:
                self.seconds += time.perf_counter() - t0
        return self.feats[name]

    def done(self, name: str) -> None:
        self.left[name] -= 1
        if self.left[name] <= 0:
            self.feats.pop(name, None)


def _estimate_here(
    estimator: RotationEstimator,
    pairs: list[tuple[str, str]],
    sources: dict,
    bad: dict,
    on_result: Callable[[tuple[str, str], Estimate | None], None],
) -> tuple[float, float]:
    """Estimates of ``pairs`` in this process, each reported to ``on_result`` (None: an image
    could not be read); returns (seconds describing, seconds fitting)."""
    feats = _Features(estimator, sources, pairs, bad)
    fit = 0.0
    for a, b in pairs:
        fa, fb = feats.get(a), feats.get(b)
        res = None
        if fa is not None and fb is not None:
            t0 = time.perf_counter()
            angle, conf, info = estimator.estimate_features(fa, fb)
            fit += time.perf_counter() - t0
            info = {k: info[k] for k in ("inliers", "second", "confident") if k in info}
            info["max_edge"] = estimator.conf["max_edge"]
            res = (float(angle), float(conf), info)
        feats.done(a)
        feats.done(b)
        on_result((a, b), res)
    return feats.seconds, fit


def estimate_task(task: dict) -> dict:
    """One shard on a Dask worker: its estimates, the images it could not read, its times."""
    import torch

    torch.set_num_threads(worker_threads())
    key = json.dumps(task["estimate"], sort_keys=True)
    if key not in _ESTIMATORS:
        _ESTIMATORS[key] = RotationEstimator(task["estimate"])
    found: list = []
    bad: dict[str, str] = {}
    pairs = [tuple(p) for p in task["pairs"]]
    desc, fit = _estimate_here(
        _ESTIMATORS[key], pairs, task["sources"], bad, lambda p, r: found.append([*p, r])
    )
    return {"part": task["part"], "results": found, "bad": bad, "describe": desc, "fit": fit,
            "n": len(pairs)}  # fmt: skip


@contextlib.contextmanager
def estimate_client(
    sources: dict, scheduler: str | None, workers: int | None, client: Any = None
) -> Iterator[Any]:
    """A Dask client when one is asked for (None otherwise); Dask workers read image files."""
    if client is not None or (scheduler is None and workers is None):
        yield client
        return
    arrays = [n for n, s in sources.items() if isinstance(s, np.ndarray)]
    if arrays:
        raise RordError(f"orientation on Dask workers reads image files; {arrays[0]} is an array")
    with get_client(scheduler, workers) as c:
        yield c


def estimate_pairs(
    estimator: RotationEstimator,
    pairs: list[tuple[str, str]],
    sources: dict,
    bad: dict,
    desc: str,
    progress: bool,
    log: EstimateLog | None = None,
    pass_: int = 1,
    client: Any = None,
) -> tuple[dict[tuple[str, str], Estimate], float, float]:
    """Estimates of ``pairs``: those in ``log`` as they are, the rest here or on ``client``'s
    workers (added to ``log`` as they come). Returns (results, seconds describing, fitting)."""
    results: dict[tuple[str, str], Estimate] = {}
    todo = []
    for p in pairs:
        r = log.get(pass_, *p) if log is not None else None
        if r is None:
            todo.append(p)
        else:
            results[p] = r
    with progress_bar(len(todo), desc, "pair", progress) as bar:

        def take(p: tuple[str, str], r: Estimate | None) -> None:
            if r is not None:
                results[p] = r
                if log is not None:
                    log.add(pass_, *p, r)

        if client is None:

            def one(p: tuple[str, str], r: Estimate | None) -> None:
                take(p, r)
                bar.update(1)

            return results, *_estimate_here(estimator, todo, sources, bad, one)
        n_workers = len(client.scheduler_info()["workers"]) or 1
        size = shard_size(len(todo), n_workers, 256)
        tasks = []
        for s in range(0, len(todo), size):
            chunk = todo[s : s + size]
            names = sorted({x for p in chunk for x in p})
            tasks.append(
                {
                    "estimate": estimator.conf,
                    "pairs": [list(p) for p in chunk],
                    "sources": {n: str(Path(sources[n]).absolute()) for n in names},
                    "part": f"orient{pass_}-{s}",
                }
            )
        times = [0.0, 0.0]

        def done(res: dict, _client: Any) -> None:
            for a, b, r in res["results"]:
                take((a, b), None if r is None else (r[0], r[1], r[2]))
            bad.update(res["bad"])
            times[0] += res["describe"]
            times[1] += res["fit"]
            bar.update(res["n"])

        run_tasks(client, estimate_task, tasks, "orient", done)
    return results, times[0], times[1]
