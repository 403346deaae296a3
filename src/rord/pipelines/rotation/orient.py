"""Orientation of a whole collection: one in-plane angle per image that turns it upright in the
collection's common frame (issue #21).

The in-plane rotation is a property of each image (a drone survey at every yaw, a phone walk-around
held sideways, a robot's rear camera), so it is solved for the collection at once rather than per
pair:

1. every image is described once with the rotation estimator's features (the cost: on strecha at
   1536×1024 a describe is seconds on 2 cores, a pair's fit a few hundredths of one), and the
   estimator fits each planned pair from the two feature sets (``estimate_features``);
2. pairs: all of them for small collections (``exhaustive_max``), else each image with the next
   ``window`` ones (at most 2·window estimates per image), or the caller's own list (e.g.
   ``rord.pipelines.pairs.by_radius``); the best few pairs of each image the first pass left
   unoriented are estimated again at the estimator's retry resolution (``retry``);
3. angular synchronisation of the confident estimates (``rord.pipelines.rotation.sync``), with
   outlier rejection, per group of images that really share a frame; each group's free offset
   keeps the most images as shot.

Angles are degrees, counter-clockwise as seen on screen: ``angle`` is the turn that makes the
image upright (``rord.pipelines.rotation.frontend.turn_image(img, angle)``); ``turn_for`` applies
the "never worse" rule: angles the upright matchers tolerate are left unturned.
"""

from __future__ import annotations

import math
import os
import sys
import time
from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from rord.conf import merge_conf
from rord.errors import RordError
from rord.io.images import list_images
from rord.io.orientation import write_orientation
from rord.pipelines.pairs import exhaustive, sequential

# the rotation estimator, imported here only
from rord.pipelines.rotation.estimate import (
    ESTIMATE_CONF,
    RotationEstimator,
    better_estimate,
    wrap_deg,
)
from rord.pipelines.rotation.estimates import (
    EstimateLog,
    estimate_client,
    estimate_pairs,
    estimator_settings,
    load_source,
)
from rord.pipelines.rotation.sync import SYNC_CONF, choose_offset, synchronise, turn_for

default_conf: dict[str, Any] = {
    "estimate": dict(ESTIMATE_CONF),  # RotationEstimator options (model, max_edge, retry ...)
    "pairs": "auto",  # 'auto' | 'exhaustive' | 'sequential' (when no pair list is given)
    "exhaustive_max": 30,  # auto: every pair up to this many images, sequential beyond
    "window": 5,  # sequential: each image with the next `window` (≤ 2·window estimates per image)
    # second pass at the estimator's retry_max_edge: 'bridges' (the pairs of the images the first
    # pass left unoriented, `retry_partners` each), 'all' (every pair not used), 'never'
    "retry": "bridges",
    "retry_partners": 3,
    "min_confidence": 0.3,  # an estimate enters the graph with at least this vote margin ...
    "min_inliers": 12,  # ... and at least this many similarity inliers
    **SYNC_CONF,  # reject_deg, robust_deg, irls_iters, max_rounds, min_margin, join_confidence,
    # offset_tol_deg, keep_deg (rord.pipelines.rotation.sync)
}

RETRY_MODES = ("bridges", "all", "never")
PAIR_MODES = ("auto", "exhaustive", "sequential")

ImageSource = str | Path | np.ndarray


# -- the collection -------------------------------------------------------------------------------
@dataclass
class ImageOrientation:
    """One image's row: ``angle`` (degrees, counter-clockwise turn that makes it upright in its
    component's frame; nan when not oriented), ``confidence`` 1 − Π(1 − c) over its kept pairs,
    ``residual`` (confidence-weighted RMS of those pairs' residuals, degrees), ``component`` (-1
    when not oriented), ``pairs`` kept, and why it is not oriented (``reason``)."""

    name: str
    angle: float = math.nan
    confidence: float = 0.0
    residual: float = math.nan
    component: int = -1
    pairs: int = 0
    reason: str = ""

    @property
    def oriented(self) -> bool:
        return math.isfinite(self.angle)

    @property
    def quarter(self) -> int | None:
        """The nearest quarter turn, 0..3 counter-clockwise (None when not oriented)."""
        return int(round(self.angle / 90.0)) % 4 if self.oriented else None

    def turn(self, mode: str = "quarter", keep_deg: float = default_conf["keep_deg"]) -> float:
        return turn_for(self.angle, mode, keep_deg)


@dataclass
class Orientation:
    """The orientation of a collection: ``rows`` in the images' order, the pairs estimated
    (``pairs``: dicts of name0, name1, angle, confidence, inliers, pass, kept, residual),
    ``problems`` (one line each: unreadable images, several components, images not oriented) and
    ``timings`` (seconds)."""

    rows: list[ImageOrientation]
    pairs: list[dict] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)
    timings: dict[str, float] = field(default_factory=dict)
    conf: dict = field(default_factory=dict)
    sources: dict[str, ImageSource] = field(default_factory=dict, repr=False)

    def __getitem__(self, name: str) -> ImageOrientation:
        for r in self.rows:
            if r.name == name:
                return r
        raise KeyError(name)

    @property
    def angles(self) -> dict[str, float]:
        return {r.name: r.angle for r in self.rows}

    @property
    def oriented(self) -> list[str]:
        return [r.name for r in self.rows if r.oriented]

    @property
    def not_oriented(self) -> list[str]:
        return [r.name for r in self.rows if not r.oriented]

    @property
    def components(self) -> int:
        return len({r.component for r in self.rows if r.component >= 0})

    def summary(self) -> str:
        est = len(self.pairs)
        kept = sum(1 for p in self.pairs if p["kept"])
        groups = f" in {self.components} groups" if self.components > 1 else ""
        return (
            f"oriented {len(self.oriented)} of {len(self.rows)} images{groups} "
            f"({est} pairs estimated, {kept} kept), {self.timings.get('total', 0.0):.1f} s"
        )

    def write(self, path: str | Path) -> None:
        """The orientation file (``rord.io.orientation``), with the summary as a comment."""
        write_orientation(
            path,
            [(r.name, r.angle, r.confidence) for r in self.rows],
            [self.summary(), *self.problems],
        )


def collect_images(
    images: ImageSource | Sequence[ImageSource] | Mapping[str, ImageSource],
) -> tuple[dict[str, ImageSource], list[str]]:
    """name → source, and one problem line per input that gave nothing. A mapping is taken as it
    is (names → paths or arrays); folders (recursive) and files get names relative to their
    common folder, as in the feature store."""
    if isinstance(images, Mapping):
        return dict(images), []
    if isinstance(images, str | Path | np.ndarray):
        images = [images]
    arrays: dict[str, ImageSource] = {}
    paths: list[Path] = []
    problems: list[str] = []
    for k, x in enumerate(images):
        if isinstance(x, np.ndarray):
            arrays[f"image{k:04d}"] = x
            continue
        p = Path(x)
        if p.is_dir():
            try:
                root, names = list_images(p)
            except RordError as e:
                problems.append(str(e))
                continue
            paths += [root / n for n in names]
        elif p.exists():
            paths.append(p.absolute())
        else:
            problems.append(f"image not found: {p}")
    seen: set[Path] = set()
    unique = []
    for p in paths:
        if p.resolve() in seen:
            problems.append(f"image given twice (used once): {p}")
            continue
        seen.add(p.resolve())
        unique.append(p)
    out: dict[str, ImageSource] = dict(arrays)
    if unique:
        root = Path(os.path.commonpath([str(p.parent) for p in unique]))
        out |= {p.relative_to(root).as_posix(): p for p in unique}
    if not out:
        raise RordError("; ".join(problems) if problems else "no images given")
    return out, problems


def plan_pairs(
    names: Sequence[str], pairs: str | Sequence[tuple[str, str]] | None, conf: dict
) -> list[tuple[str, str]]:
    """The pairs to estimate: a mode ('auto', 'exhaustive', 'sequential'; None: ``conf["pairs"]``)
    or the caller's list of name pairs (each unordered pair once, self-pairs dropped)."""
    if pairs is None or isinstance(pairs, str):
        mode = pairs or conf["pairs"]
        if mode not in PAIR_MODES:
            raise RordError(f"unknown pair mode '{mode}' (known: {', '.join(PAIR_MODES)})")
        if mode == "auto":
            mode = "exhaustive" if len(names) <= conf["exhaustive_max"] else "sequential"
        return exhaustive(names) if mode == "exhaustive" else sequential(names, conf["window"])
    known = set(names)
    out, seen = [], set()
    for a, b in pairs:
        for x in (a, b):
            if x not in known:
                raise RordError(f"pair ({a}, {b}) names an image that is not in the collection")
        key = frozenset((a, b))
        if a != b and key not in seen:
            seen.add(key)
            out.append((a, b))
    return out


def _accepted(res: tuple, conf: dict) -> bool:
    angle, c, info = res
    if info.get("given"):
        return True
    return c >= conf["min_confidence"] and info["inliers"] >= conf["min_inliers"]


def camera_pair_angles(
    rotations: Mapping[str, np.ndarray], pairs: Sequence[tuple[str, str]]
) -> dict[tuple[str, str], float]:
    """The relative in-plane angle of each pair of cameras with known rotations (world → camera
    3×3, e.g. a COLMAP model's), as the estimator defines it (image b shows image a's content
    turned counter-clockwise by the angle): minus the twist about the optical axis of R_b R_aᵀ
    (its swing-twist decomposition: a camera that orbits an object upright has no twist, one that
    rolls has its roll). Pairs with a camera not in ``rotations`` are left out."""
    out = {}
    for a, b in pairs:
        if a in rotations and b in rotations:
            R = np.asarray(rotations[b], np.float64) @ np.asarray(rotations[a], np.float64).T
            x, y, z, w = Rotation.from_matrix(R).as_quat()  # the twist about z: 2·atan2(z, w)
            out[(a, b)] = float(wrap_deg(-math.degrees(2.0 * math.atan2(z, w))))
    return out


def _bridges(
    names: list[str], results: dict, plan: list[tuple[str, str]], known: list, c: dict
) -> list[tuple[str, str]]:
    """The pairs worth a second pass: those of each image the first pass left unoriented, its
    ``retry_partners`` best by first-pass confidence (bounded: each of those images is described
    again at the higher resolution). Groups left apart stay apart: the pairs between a front and
    a rear camera's images are not worth it."""
    o = _solve(names, plan + known, results, {}, c)
    lost = set(o.not_oriented)
    todo: set[tuple[str, str]] = set()
    for name in lost:
        mine = [p for p in plan if p in results and name in p]
        mine.sort(key=lambda p: -results[p][1])
        todo |= set(mine[: c["retry_partners"]])
    return [p for p in plan if p in todo]


def orient_collection(
    images: ImageSource | Sequence[ImageSource] | Mapping[str, ImageSource],
    pairs: str | Sequence[tuple[str, str]] | None = None,
    conf: dict | None = None,
    progress: bool = True,
    estimator: RotationEstimator | None = None,
    resume: str | Path | None = None,
    scheduler: str | None = None,
    workers: int | None = None,
    client: Any = None,
    given: Mapping[tuple[str, str], float] | None = None,
) -> Orientation:
    """Orient a collection (see module docstring).

    ``images``: a folder, files / folders, arrays, or a mapping name → path or array.
    ``pairs``: a mode ('auto', 'exhaustive', 'sequential') or a list of (name0, name1).
    ``conf``: ``default_conf`` keys (strict). ``progress``: lines on stderr for long runs.
    ``estimator``: a built ``RotationEstimator`` to reuse (then ``conf["estimate"]`` is its own).
    ``resume``: a log of the pairwise estimates (``rord.pipelines.rotation.estimates``), read
    and appended to: a rerun estimates only what it lacks. ``scheduler`` / ``workers`` (or a
    ``client``): the estimates sharded over Dask workers, the same result as one process.
    ``given``: pairs whose relative angle is known already (``camera_pair_angles`` of a model's
    cameras): they join the synchronisation as certain and are not estimated.
    Images that cannot be read or oriented are rows with a nan angle and a ``reason``; an error
    only when no image could be read.
    """
    t_start = time.perf_counter()
    c = merge_conf(default_conf, conf)
    if c["retry"] not in RETRY_MODES:
        raise RordError(f"unknown retry mode '{c['retry']}' (known: {', '.join(RETRY_MODES)})")
    sources, problems = collect_images(images)
    names = list(sources)
    known = {p: float(a) for p, a in plan_given(names, given).items()}
    plan = [p for p in plan_pairs(names, pairs, c) if p not in known and p[::-1] not in known]
    est = estimator
    if est is None and plan:  # nothing to estimate (every pair given): no network to load
        est = RotationEstimator(c["estimate"])
    bad: dict[str, str] = {}
    log = None
    if resume is not None and est is not None:
        log = EstimateLog(resume, estimator_settings(est), sources)
    if log is not None and log.done and progress:
        print(f"orient: resuming from {resume} ({len(log.done)} estimates)", file=sys.stderr)
    timings: dict[str, float] = {}
    try:
        with estimate_client(sources, scheduler, workers, client) as cl:
            results, t_desc, t_fit = estimate_pairs(
                est, plan, sources, bad, "orient: estimating pairs", progress, log, 1, cl
            )
            for r in results.values():
                r[2]["pass"] = 1
            for p, a in known.items():
                results[p] = (a, 1.0, {"inliers": 0, "second": 0, "confident": True,
                                       "given": True, "pass": 0})  # fmt: skip
            timings |= {"describe": t_desc, "fit": t_fit}
            retry_est = est.retry_estimator if c["retry"] != "never" and est else None
            todo = []
            if retry_est is not None:
                todo = (
                    _bridges(names, results, plan, list(known), c)
                    if c["retry"] == "bridges"
                    else [p for p in plan if p in results and not _accepted(results[p], c)]
                )
            if todo:
                again, t_desc2, t_fit2 = estimate_pairs(
                    retry_est, todo, sources, bad, "orient: second pass", progress, log, 2, cl
                )
                for p, r in again.items():
                    r[2]["pass"] = 2
                    results[p] = better_estimate(results[p], r)
                timings |= {"describe_retry": t_desc2, "fit_retry": t_fit2}
    finally:
        if log is not None:
            log.close()
    planned = {x for p in plan for x in p}
    for name in names:  # images no pair was planned for are still read (named when unreadable)
        if name not in bad and name not in planned:
            try:
                load_source(sources[name])
            except RordError as e:
                bad[name] = str(e)
    t0 = time.perf_counter()
    out = _solve(names, plan + list(known), results, bad, c)
    timings["solve"] = time.perf_counter() - t0
    timings["total"] = time.perf_counter() - t_start
    out.problems = problems + out.problems
    out.timings, out.conf, out.sources = timings, c, sources
    return out


def plan_given(
    names: Sequence[str], given: Mapping[tuple[str, str], float] | None
) -> dict[tuple[str, str], float]:
    """``given`` checked against the collection (each unordered pair once)."""
    if not given:
        return {}
    return {p: given[p] for p in plan_pairs(names, list(given), {})}


def _solve(
    names: list[str], plan: list, results: dict, bad: dict[str, str], c: dict
) -> Orientation:
    index = {n: i for i, n in enumerate(names)}
    keys = [p for p in plan if p in results]
    e = np.array([(index[a], index[b]) for a, b in keys], np.int64).reshape(-1, 2)
    theta = np.array([results[p][0] for p in keys], np.float64)
    conf = np.array([results[p][1] for p in keys], np.float64)
    use = np.array([_accepted(results[p], c) for p in keys], bool)
    sync = synchronise(
        len(names),
        e,
        theta,
        np.where(use, conf, 0.0),
        c["reject_deg"],
        c["robust_deg"],
        c["irls_iters"],
        c["max_rounds"],
        c["min_margin"],
        c["join_confidence"],
    )
    rows = [ImageOrientation(n) for n in names]
    for comp in range(int(sync.component.max(initial=-1)) + 1):
        nodes = np.flatnonzero(sync.component == comp)
        offset = choose_offset(sync.phi[nodes], c["offset_tol_deg"])
        for k in nodes:
            rows[k].angle = float(wrap_deg(offset - sync.phi[k]))
            rows[k].component = comp
    for k, row in enumerate(rows):
        inc = sync.kept & ((e[:, 0] == k) | (e[:, 1] == k)) if len(e) else np.zeros(0, bool)
        if row.oriented:
            cs = np.clip(conf[inc], 0.0, 1.0)
            row.confidence = float(1.0 - np.prod(1.0 - cs))
            row.residual = float(np.sqrt(np.sum(cs * sync.residual[inc] ** 2) / np.sum(cs)))
            row.pairs = int(inc.sum())
        elif row.name in bad:
            row.reason = "unreadable"
        else:
            planned = (e[:, 0] == k) | (e[:, 1] == k) if len(e) else np.zeros(0, bool)
            if not (planned & use).any():
                row.reason = "no confident pair (overlaps nothing?)"
            else:
                row.reason = "its pairs are too weak or disagree with the others"
    pair_rows = []
    for m, (a, b) in enumerate(keys):
        angle, cf, info = results[(a, b)]
        pair_rows.append(
            {
                "name0": a,
                "name1": b,
                "angle": angle,
                "confidence": cf,
                "inliers": int(info["inliers"]),
                "pass": info.get("pass", 1),
                "kept": bool(sync.kept[m]),
                "residual": None if not sync.kept[m] else float(sync.residual[m]),
            }
        )
    problems = [bad[n] for n in names if n in bad]
    if sync.component.max(initial=-1) >= 1:
        sizes = Counter(int(x) for x in sync.component if x >= 0)
        problems.append(
            f"{len(sizes)} groups of images share no confident pair (sizes "
            f"{', '.join(str(sizes[k]) for k in sorted(sizes))}); each group has its own frame"
        )
    for r in rows:
        if not r.oriented and r.reason != "unreadable":
            problems.append(f"not oriented: {r.name} ({r.reason})")
    return Orientation(rows, pair_rows, problems)
