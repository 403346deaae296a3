"""Angles on the circle for a collection: angular synchronisation of pairwise rotation estimates
(``synchronise``), the check that groups of images really share a frame (``join_groups``), the
free offset of a group (``choose_offset``) and the "never worse" turn (``turn_for``). Pure
numpy/scipy: no images, so tested on synthetic graphs. Angles in degrees, counter-clockwise.

- ``synchronise``: the spectral solution (leading eigenvector of the confidence-weighted Hermitian
  matrix of e^{iθ_ij}), then iteratively reweighted refinement (Cauchy weights, a scale shrinking
  to ``robust_deg``), dropping the pairs whose residual exceeds ``reject_deg`` and solving again,
  per connected component. Estimates below a confidence never enter (the caller's
  ``min_confidence``): measured on real collections, the low vote margins were the wrong
  (90–170° off) estimates.
- ``join_groups``: wrong estimates between unrelated images (front and rear cameras, an image that
  overlaps nothing) reach vote margins of 0.65 (measured between two strecha scenes at 480 px)
  and, alone or agreeing by chance, would tie unrelated groups into one frame; two groups share
  a frame only when the pairs between them agree on one offset by a clear margin.
- ``choose_offset``: each group's free offset puts the most images within ``offset_tol_deg`` of 0
  (the circular mode; ties go to the circular median), so that images shot upright stay as shot.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.sparse import coo_matrix, csr_matrix
from scipy.sparse.csgraph import connected_components
from scipy.sparse.linalg import eigsh

from rord.errors import RordError
from rord.pipelines.rotation.estimate import wrap_deg

SYNC_CONF: dict[str, Any] = {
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
TURN_MODES = ("quarter", "continuous", "auto")


# -- synchronisation ---------------------------------------------------------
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
    reject_deg: float = SYNC_CONF["reject_deg"],
    robust_deg: float = SYNC_CONF["robust_deg"],
    irls_iters: int = SYNC_CONF["irls_iters"],
    max_rounds: int = SYNC_CONF["max_rounds"],
    min_margin: float | None = SYNC_CONF["min_margin"],
    join_confidence: float = SYNC_CONF["join_confidence"],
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
    tol_deg: float = SYNC_CONF["reject_deg"],
    min_margin: float = SYNC_CONF["min_margin"],
    join_confidence: float = SYNC_CONF["join_confidence"],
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


def choose_offset(phi_deg: np.ndarray, tol_deg: float = SYNC_CONF["offset_tol_deg"]) -> float:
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
    angle: float | None, mode: str = "quarter", keep_deg: float = SYNC_CONF["keep_deg"]
) -> float:
    """The turn to apply to an image oriented by ``angle`` (degrees, counter-clockwise), never
    worse than leaving it: 'quarter' the nearest multiple of 90 (lossless), 'continuous' the
    angle itself, 'auto' the nearest quarter turn when it leaves at most ``keep_deg`` (what the
    matcher tolerates), else the angle itself — lossless where that is enough, upright where it
    is not. An angle within ``keep_deg`` of 0 (what upright matchers tolerate) or no angle at
    all gives 0."""
    if mode not in TURN_MODES:
        raise RordError(f"unknown turn mode '{mode}' (known: {', '.join(TURN_MODES)})")
    if angle is None or not math.isfinite(angle):
        return 0.0
    a = float(wrap_deg(angle))
    if abs(a) <= keep_deg:
        return 0.0
    if mode == "continuous":
        return a
    q = float(wrap_deg(90.0 * round(a / 90.0)))
    if mode == "auto" and abs(wrap_deg(a - q)) > keep_deg:
        return a
    return q
