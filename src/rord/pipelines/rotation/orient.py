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
   ``rord.pipelines.pairs.by_radius``); pairs that would join images no confident pair connects
   yet are estimated again at the estimator's retry resolution (``retry``);
3. angular synchronisation on the circle (``synchronise``): the spectral solution (leading
   eigenvector of the confidence-weighted Hermitian matrix of e^{iθ_ij}), then iteratively
   reweighted refinement (Cauchy weights, a scale shrinking to ``robust_deg``), dropping the pairs
   whose residual exceeds ``reject_deg`` and solving again, per connected component. Estimates
   below ``min_confidence`` never enter: measured on real collections, the low vote margins were
   the wrong (90–170° off) estimates;
4. each component's free offset puts the most images within ``offset_tol_deg`` of 0 (the circular
   mode; ties go to the circular median), so that images shot upright stay as shot.

Angles are degrees, counter-clockwise as seen on screen: ``angle`` is the turn that makes the
image upright (``rord.pipelines.rotation.frontend.turn_image(img, angle)``). ``turn_for`` applies the
"never worse" rule: angles the upright matchers tolerate are left unturned.
"""

from __future__ import annotations

import math
import os
import time
from collections import Counter
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from scipy.sparse import coo_matrix, csr_matrix
from scipy.sparse.csgraph import connected_components
from scipy.sparse.linalg import eigsh

from rord.conf import merge_conf
from rord.errors import RordError
from rord.io.images import list_images, read_image, to_rgb_uint8
from rord.io.orientation import write_orientation
from rord.pipelines.pairs import exhaustive, sequential
from rord.pipelines.rotation.estimate import (
    ESTIMATE_CONF,
    RotationEstimator,
    better_estimate,
    wrap_deg,
)
from rord.pipelines.rotation.frontend import turn_image
from rord.progress import progress_bar
from rord.viz import fit_size, title_bar

default_conf: dict[str, Any] = {
    "estimate": dict(ESTIMATE_CONF),  # RotationEstimator options (model, max_edge, retry ...)
    "pairs": "auto",  # 'auto' | 'exhaustive' | 'sequential' (when no pair list is given)
    "exhaustive_max": 30,  # auto: every pair up to this many images, sequential beyond
    "window": 5,  # sequential: each image with the next `window` (≤ 2·window estimates per image)
    # second pass at the estimator's retry_max_edge, for the pairs that are not confident:
    # 'bridges' (only those between images no confident pair connects yet), 'all', 'never'
    "retry": "bridges",
    "min_confidence": 0.3,  # an estimate enters the graph with at least this vote margin ...
    "min_inliers": 12,  # ... and at least this many similarity inliers
    "reject_deg": 20.0,  # pairs whose residual exceeds this are dropped and the rest re-solved
    "robust_deg": 10.0,  # scale of the Cauchy weights of the refinement (final value)
    "irls_iters": 50,
    "max_rounds": 100,  # solve / drop rounds at most
    # joining groups of images: the pairs between them must agree (see join_groups)
    "min_margin": 0.5,  # vote margin of the offset the pairs between two groups agree on
    "join_confidence": 0.7,  # a join resting on one pair needs this confidence
    "offset_tol_deg": 20.0,  # the offset puts the most images within this of 0
    "keep_deg": 25.0,  # never worse: |angle| ≤ this is left unturned (turn_for)
}

RETRY_MODES = ("bridges", "all", "never")
PAIR_MODES = ("auto", "exhaustive", "sequential")
TURN_MODES = ("quarter", "continuous")

ImageSource = str | Path | np.ndarray


# -- synchronisation on the circle (pure) ---------------------------------------------------------
@dataclass
class Sync:
    """A solution of angular synchronisation on ``n`` nodes.

    ``phi[k]``: node k shows the component's common frame turned by ``phi[k]`` degrees (nan:
    unsolved; defined up to one offset per component). ``component[k]``: -1 for unsolved nodes.
    ``kept``/``residual`` per edge: residual = wrap(θ_ij − (φ_j − φ_i)), nan for dropped edges.
    """

    phi: np.ndarray
    component: np.ndarray
    kept: np.ndarray
    residual: np.ndarray
    rounds: int = 0


def _rel(z: np.ndarray, ei: np.ndarray, ej: np.ndarray, t: np.ndarray) -> np.ndarray:
    """e^{i r} of each edge's residual r = θ_ij − (φ_j − φ_i)."""
    return t * z[ei] * np.conj(z[ej])


def _matrix(n: int, ei: np.ndarray, ej: np.ndarray, t: np.ndarray, w: np.ndarray) -> csr_matrix:
    """The Hermitian matrix with w e^{iθ_ij} at (j, i) and its conjugate at (i, j): for the
    true phases z (z_j = e^{iφ_j}), (H z)_j = Σ_i w_ij z_j, every term in phase."""
    rows = np.r_[ej, ei]
    cols = np.r_[ei, ej]
    vals = np.r_[w * t, w * np.conj(t)]
    return coo_matrix((vals, (rows, cols)), shape=(n, n)).tocsr()


def _components(n: int, ei: np.ndarray, ej: np.ndarray) -> np.ndarray:
    """Connected-component label of each of ``n`` nodes under edges (ei, ej)."""
    A = coo_matrix((np.ones(len(ei)), (ei, ej)), shape=(n, n))
    return connected_components(A, directed=False)[1]


def _spectral(nodes: np.ndarray, H: csr_matrix) -> np.ndarray:
    """Unit phases of the leading eigenvector of H restricted to ``nodes``."""
    sub = H[nodes][:, nodes]
    if len(nodes) <= 1500:
        _, vec = np.linalg.eigh(sub.toarray())
        v = vec[:, -1]
    else:
        _, vec = eigsh(sub, k=1, which="LA")
        v = vec[:, 0]
    mag = np.abs(v)
    return np.where(mag > 1e-12, v / np.maximum(mag, 1e-300), 1.0 + 0j)


def _refine(
    z: np.ndarray,
    ei: np.ndarray,
    ej: np.ndarray,
    t: np.ndarray,
    w: np.ndarray,
    robust_deg: float,
    iters: int,
) -> np.ndarray:
    """Iteratively reweighted phase averaging: each node takes the phase of the weighted sum of
    what its neighbours say (a generalised power step), with Cauchy weights of the residuals whose
    scale shrinks from 60° to ``robust_deg`` (so that early, spoilt residuals do not decide)."""
    n = len(z)
    deg = np.bincount(ei, w, n) + np.bincount(ej, w, n)
    start = max(60.0, robust_deg)
    for it in range(iters):
        frac = min(1.0, it / max(1, iters // 2))
        c = math.radians(start * (robust_deg / start) ** frac)
        r = np.angle(_rel(z, ei, ej, t))
        rw = w / (1.0 + (r / c) ** 2)
        H = _matrix(n, ei, ej, t, rw)
        y = H @ z + 0.1 * deg * z  # a little of its own phase: no oscillation on bipartite graphs
        mag = np.abs(y)
        z_new = np.where(mag > 1e-12, y / np.maximum(mag, 1e-300), z)
        step = np.abs(np.angle(z_new * np.conj(z))).max() if n else 0.0
        z = z_new
        if frac >= 1.0 and step < 1e-9:
            break
    return z


def _robust(
    n: int,
    ei: np.ndarray,
    ej: np.ndarray,
    t: np.ndarray,
    w: np.ndarray,
    active: np.ndarray,
    reject_deg: float,
    robust_deg: float,
    irls_iters: int,
    max_rounds: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """Spectral start and robust refinement per component, then rounds of dropping the pairs
    whose residual exceeds ``reject_deg``: (phases, kept mask, residuals in degrees, rounds)."""
    rounds = 0
    r = np.zeros(len(ei))
    z = np.ones(n, complex)
    for _ in range(max_rounds):
        rounds += 1
        a = np.flatnonzero(active)
        H = _matrix(n, ei[a], ej[a], t[a], w[a])
        labels = _components(n, ei[a], ej[a])
        for lab in np.unique(labels):  # the spectral start, again after every drop
            nodes = np.flatnonzero(labels == lab)
            if len(nodes) > 1:
                z[nodes] = _spectral(nodes, H)
        z = _refine(z, ei[a], ej[a], t[a], w[a], robust_deg, irls_iters)
        r = np.degrees(np.angle(_rel(z, ei, ej, t)))
        bad = active & (np.abs(r) > reject_deg)
        if not bad.any():
            break
        worst = np.abs(r[bad]).max()
        active &= ~(bad & (np.abs(r) >= max(reject_deg, 0.5 * worst)))
    return z, active, r, rounds


def synchronise(
    n: int,
    edges: np.ndarray | Sequence[tuple[int, int]],
    theta_deg: np.ndarray | Sequence[float],
    weight: np.ndarray | Sequence[float] | None = None,
    reject_deg: float = default_conf["reject_deg"],
    robust_deg: float = default_conf["robust_deg"],
    irls_iters: int = default_conf["irls_iters"],
    max_rounds: int = default_conf["max_rounds"],
    min_margin: float | None = default_conf["min_margin"],
    join_confidence: float = default_conf["join_confidence"],
) -> Sync:
    """Angles φ of ``n`` nodes from relative angles θ_ij ≈ φ_j − φ_i (degrees) on ``edges``
    (i, j), with weights (the estimates' confidences; 0 = not used): spectral solution, robust
    refinement, then rounds of dropping the edges whose residual exceeds ``reject_deg`` (those at
    least half the worst one's, so a spoilt neighbour of an outlier gets another chance) and
    solving again from the last solution, per connected component. Nodes left without an edge are
    unsolved. Then, unless ``min_margin`` is None, the components are checked: groups are grown
    from the kept pairs (``join_groups``), and when the pairs between two parts disagree too much
    to join them, the parts are solved apart (each its own frame)."""
    e = np.asarray(edges, np.int64).reshape(-1, 2)
    th = np.radians(np.asarray(theta_deg, np.float64).reshape(-1))
    w = np.ones(len(e)) if weight is None else np.asarray(weight, np.float64).reshape(-1)
    if len(th) != len(e) or len(w) != len(e):
        raise RordError(f"{len(e)} edges, {len(th)} angles and {len(w)} weights do not match")
    if len(e) and (e.min() < 0 or e.max() >= n):
        raise RordError(f"an edge names a node outside 0..{n - 1}")
    active = (w > 0) & np.isfinite(w) & np.isfinite(th) & (e[:, 0] != e[:, 1])
    t = np.exp(1j * th)
    ei, ej = e[:, 0], e[:, 1]
    opts = (reject_deg, robust_deg, irls_iters, max_rounds)
    z, kept, r, rounds = _robust(n, ei, ej, t, w, active.copy(), *opts)
    if min_margin is not None:
        a = np.flatnonzero(active)
        groups = join_groups(
            n,
            e[a],
            np.degrees(th[a]),
            w[a],
            reject_deg,
            min_margin,
            join_confidence,
            support=kept[a],
        )
        same = groups[ei] == groups[ej]
        if (kept & ~same).any():  # groups the solution had joined are apart: solve again
            z, kept, r, more = _robust(n, ei, ej, t, w, active & same, *opts)
            rounds += more
    active = kept
    a = np.flatnonzero(active)
    labels = _components(n, ei[a], ej[a])
    has_edge = np.zeros(n, bool)
    has_edge[ei[a]] = has_edge[ej[a]] = True
    # components numbered by their first node, unsolved nodes -1
    comp = np.full(n, -1, np.int64)
    next_id = 0
    for k in range(n):
        if has_edge[k] and comp[k] < 0:
            comp[labels == labels[k]] = next_id
            next_id += 1
    phi = np.where(has_edge, np.degrees(np.angle(z)), np.nan)
    residual = np.where(active, r, np.nan)
    return Sync(phi, comp, active, residual, rounds)


def join_groups(
    n: int,
    edges: np.ndarray,
    theta_deg: np.ndarray,
    weight: np.ndarray,
    tol_deg: float = default_conf["reject_deg"],
    min_margin: float = default_conf["min_margin"],
    join_confidence: float = default_conf["join_confidence"],
    support: np.ndarray | None = None,
) -> np.ndarray:
    """Group label per node: which images share one frame, grown greedily from single images.

    Why: a wrong estimate that alone links two groups (a front and a rear camera, an image that
    overlaps nothing) has no cycle to contradict it, and measured wrong estimates reach vote
    margins of 0.65; but wrong estimates are random, so the pairs between two unrelated groups
    disagree with each other. Two groups are joined when the weight w₁ of the pairs between them
    that agree (within ``tol_deg``) on one offset beats the weight w₂ of those agreeing on any
    other by a vote margin 1 − w₂/w₁ of at least ``min_margin`` (as the pair estimate's own
    confidence), and rests on two pairs or on one of at least ``join_confidence``; the best
    supported join first, the bundles of pairs recomputed after each. ``support``: the pairs that
    may agree (those a robust solution kept; so that a wrong pair does not seed a group); the
    others count against a join only.
    """
    e = np.asarray(edges, np.int64).reshape(-1, 2)
    th = np.asarray(theta_deg, np.float64).reshape(-1)
    w = np.asarray(weight, np.float64).reshape(-1)
    sup = np.ones(len(e), bool) if support is None else np.asarray(support, bool).reshape(-1)
    group = np.arange(n)
    members: dict[int, list[int]] = {k: [k] for k in range(n)}
    phi = np.zeros(n)  # each node's angle in its group's frame
    bundles: dict[tuple[int, int], list[int]] = {}
    for m, (i, j) in enumerate(e):
        if i != j:
            bundles.setdefault((min(i, j), max(i, j)), []).append(m)

    def score(key: tuple[int, int]) -> tuple[float, bool, float]:
        """(agreeing weight, joinable, offset of key[1]'s frame in key[0]'s)."""
        every = np.array(bundles[key])
        i, j = e[every, 0], e[every, 1]
        d = wrap_deg(th[every] - (phi[j] - phi[i]))
        d = np.where(group[i] == key[0], d, -d)  # key[1]'s frame in key[0]'s, by each pair
        we = w[every]
        agree = np.abs(wrap_deg(d[:, None] - d[None, :])) <= tol_deg
        s_ok = sup[every]
        if not s_ok.any():
            return 0.0, False, 0.0
        support = agree @ (we * s_ok)
        best = int(np.argmax(np.where(s_ok, support, -1.0)))
        ok = agree[best] & s_ok
        s1 = float(support[best])
        # the best offset the other pairs agree on (kept or not): the competitor
        rest = ~agree[best]
        s2 = float((agree[np.ix_(rest, rest)] @ we[rest]).max()) if rest.any() else 0.0
        joinable = s1 * (1.0 - min_margin) >= s2 and (ok.sum() >= 2 or s1 >= join_confidence)
        ang = np.radians(wrap_deg(d[ok] - d[best]))
        off = d[best] + np.degrees(np.arctan2((we[ok] * np.sin(ang)).sum(), we[ok] @ np.cos(ang)))
        return s1, joinable, float(off)

    scores = {k: score(k) for k in bundles}
    while True:
        best_key = max(
            (k for k, v in scores.items() if v[1]), key=lambda k: scores[k][0], default=None
        )
        if best_key is None:
            break
        a, b = best_key
        off = scores[best_key][2]
        for k in members[b]:
            phi[k] = wrap_deg(phi[k] + off)
            group[k] = a
        members[a] += members.pop(b)
        del bundles[best_key], scores[best_key]
        touched = set()
        for key in [k for k in bundles if b in k]:
            other = key[0] if key[1] == b else key[1]
            new = (min(a, other), max(a, other))
            bundles.setdefault(new, []).extend(bundles.pop(key))
            scores.pop(key)
            touched.add(new)
        touched |= {k for k in bundles if a in k}
        for key in touched:
            scores[key] = score(key)
    return group


def choose_offset(phi_deg: np.ndarray, tol_deg: float = default_conf["offset_tol_deg"]) -> float:
    """The offset o of one component (its images' upright angles are wrap(o − φ)) that leaves the
    most images within ``tol_deg`` of 0 (the images shot upright stay as shot); among equally
    good ones the circular median of all; then the median of the images it leaves near 0, so
    those land on 0 on average rather than on one of them."""
    phi = np.asarray(phi_deg, np.float64)
    phi = phi[np.isfinite(phi)]
    if len(phi) == 0:
        return 0.0
    diff = np.abs(wrap_deg(phi[:, None] - phi[None, :]))  # |wrap(candidate_i − φ_j)|
    count = (diff <= tol_deg).sum(1)
    spread = diff.sum(1)
    best = np.lexsort((spread, -count))[0]
    c = phi[best]
    near = diff[best] <= tol_deg
    return float(wrap_deg(c + np.median(wrap_deg(phi[near] - c))))


def turn_for(
    angle: float | None, mode: str = "quarter", keep_deg: float = default_conf["keep_deg"]
) -> float:
    """The turn to apply to an image oriented by ``angle`` (degrees, counter-clockwise), never
    worse than leaving it: 'quarter' the nearest multiple of 90 (lossless), 'continuous' the
    angle itself; an angle within ``keep_deg`` of 0 (what upright matchers tolerate) or no angle
    at all gives 0."""
    if mode not in TURN_MODES:
        raise RordError(f"unknown turn mode '{mode}' (known: {', '.join(TURN_MODES)})")
    if angle is None or not math.isfinite(angle):
        return 0.0
    a = float(wrap_deg(angle))
    if abs(a) <= keep_deg:
        return 0.0
    if mode == "continuous":
        return a
    return float(wrap_deg(90.0 * round(a / 90.0)))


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


def _load(src: ImageSource) -> np.ndarray:
    return to_rgb_uint8(src) if isinstance(src, np.ndarray) else read_image(src)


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
                self.feats[name] = self.estimator.features(_load(self.sources[name]))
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


def _estimate_all(
    estimator: RotationEstimator,
    pairs: list[tuple[str, str]],
    sources: dict,
    bad: dict,
    desc: str,
    progress: bool,
) -> tuple[dict[tuple[str, str], tuple], float, float]:
    """Estimates of ``pairs`` from features described once per image: results, seconds spent
    describing, seconds fitting."""
    feats = _Features(estimator, sources, pairs, bad)
    out: dict[tuple[str, str], tuple] = {}
    fit = 0.0
    with progress_bar(len(pairs), desc, "pair", progress) as bar:
        for a, b in pairs:
            fa, fb = feats.get(a), feats.get(b)
            if fa is not None and fb is not None:
                t0 = time.perf_counter()
                angle, conf, info = estimator.estimate_features(fa, fb)
                fit += time.perf_counter() - t0
                info = {k: info[k] for k in ("inliers", "second", "confident") if k in info}
                info["max_edge"] = estimator.conf["max_edge"]
                out[(a, b)] = (angle, conf, info)
            feats.done(a)
            feats.done(b)
            bar.update(1)
    return out, feats.seconds, fit


def _accepted(res: tuple, conf: dict) -> bool:
    angle, c, info = res
    return c >= conf["min_confidence"] and info["inliers"] >= conf["min_inliers"]


def _bridges(
    names: list[str], results: dict, pairs: list[tuple[str, str]], conf: dict
) -> list[tuple[str, str]]:
    """Planned pairs not accepted whose images no accepted pair connects (yet)."""
    index = {n: i for i, n in enumerate(names)}
    acc = [(index[a], index[b]) for (a, b), r in results.items() if _accepted(r, conf)]
    e = np.array(acc, np.int64).reshape(-1, 2)
    lab = _components(len(names), e[:, 0], e[:, 1])
    return [
        p
        for p in pairs
        if p in results and not _accepted(results[p], conf) and lab[index[p[0]]] != lab[index[p[1]]]
    ]


def orient_collection(
    images: ImageSource | Sequence[ImageSource] | Mapping[str, ImageSource],
    pairs: str | Sequence[tuple[str, str]] | None = None,
    conf: dict | None = None,
    progress: bool = True,
    estimator: RotationEstimator | None = None,
) -> Orientation:
    """Orient a collection (see module docstring).

    ``images``: a folder, files / folders, arrays, or a mapping name → path or array.
    ``pairs``: a mode ('auto', 'exhaustive', 'sequential') or a list of (name0, name1).
    ``conf``: ``default_conf`` keys (strict). ``progress``: lines on stderr for long runs.
    ``estimator``: a built ``RotationEstimator`` to reuse (then ``conf["estimate"]`` is its own).
    Images that cannot be read or oriented are rows with a nan angle and a ``reason``; an error
    only when no image could be read.
    """
    t_start = time.perf_counter()
    c = merge_conf(default_conf, conf)
    if c["retry"] not in RETRY_MODES:
        raise RordError(f"unknown retry mode '{c['retry']}' (known: {', '.join(RETRY_MODES)})")
    sources, problems = collect_images(images)
    names = list(sources)
    plan = plan_pairs(names, pairs, c)
    est = estimator if estimator is not None else RotationEstimator(c["estimate"])
    bad: dict[str, str] = {}
    results, t_desc, t_fit = _estimate_all(
        est, plan, sources, bad, "orient: estimating pairs", progress
    )
    for r in results.values():
        r[2]["pass"] = 1
    timings = {"describe": t_desc, "fit": t_fit}
    retry_est = est.retry_estimator if c["retry"] != "never" else None
    if retry_est is not None:
        todo = (
            _bridges(names, results, plan, c)
            if c["retry"] == "bridges"
            else [p for p in plan if p in results and not _accepted(results[p], c)]
        )
        if todo:
            again, t_desc2, t_fit2 = _estimate_all(
                retry_est, todo, sources, bad, "orient: second pass", progress
            )
            for p, r in again.items():
                r[2]["pass"] = 2
                results[p] = better_estimate(results[p], r)
            timings |= {"describe_retry": t_desc2, "fit_retry": t_fit2}
    planned = {x for p in plan for x in p}
    for name in names:  # images no pair was planned for are still read (named when unreadable)
        if name not in bad and name not in planned:
            try:
                _load(sources[name])
            except RordError as e:
                bad[name] = str(e)
    t0 = time.perf_counter()
    out = _solve(names, plan, results, bad, c)
    timings["solve"] = time.perf_counter() - t0
    timings["total"] = time.perf_counter() - t_start
    out.problems = problems + out.problems
    out.timings, out.conf, out.sources = timings, c, sources
    return out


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
                row.reason = "its confident pairs disagree with the others"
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


# -- the contact sheet ----------------------------------------------------------------------------
def orientation_sheet(
    orientation: Orientation,
    thumb: int = 200,
    columns: int | None = None,
    load: Callable[[ImageSource], np.ndarray] = _load,
) -> np.ndarray:
    """A contact sheet: each image as found and as turned by its angle, under its name, angle,
    quarter turn and confidence (RGB uint8)."""
    cells = []
    for r in orientation.rows:
        src = orientation.sources.get(r.name)
        try:
            img = fit_size(load(src), thumb) if src is not None else None
        except RordError:
            img = None
        found = _boxed(img, thumb)
        if img is not None and r.oriented:
            turned = _boxed(fit_size(turn_image(img, r.angle)[0], thumb), thumb)
            label = f"{r.angle:+.1f} deg (q{r.quarter}), conf {r.confidence:.2f}"
        else:
            turned = _boxed(None, thumb)
            label = r.reason or "not oriented"
        pic = np.concatenate([found, np.full((thumb, 4, 3), 24, np.uint8), turned], 1)
        cells.append(np.concatenate([title_bar([r.name, label], pic.shape[1]), pic], 0))
    if not cells:
        raise RordError("nothing to draw")
    cols = columns or max(1, min(4, math.ceil(math.sqrt(len(cells)))))
    h, w = cells[0].shape[:2]
    rows_n = math.ceil(len(cells) / cols)
    sheet = np.full((rows_n * (h + 8), cols * (w + 8), 3), 255, np.uint8)
    for k, cell in enumerate(cells):
        y, x = (k // cols) * (h + 8) + 4, (k % cols) * (w + 8) + 4
        sheet[y : y + h, x : x + w] = cell
    return sheet


def _boxed(img: np.ndarray | None, size: int) -> np.ndarray:
    """``img`` centred in a size×size dark box (an empty box for None)."""
    box = np.full((size, size, 3), 48, np.uint8)
    if img is None:
        cv2.line(box, (0, 0), (size - 1, size - 1), (90, 90, 90), 1)
        return box
    h, w = img.shape[:2]
    y, x = (size - h) // 2, (size - w) // 2
    box[y : y + h, x : x + w] = img
    return box
