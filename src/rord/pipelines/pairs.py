"""Pair planning for matching many images: exhaustive, sequential (window k), or by position.

The position prior is the cheap stand-in for visual place recognition: two images are worth
matching when their cameras were near each other (GPS, or poses from odometry / a previous
reconstruction). Names are as in the feature store (paths relative to the image folder, '/'
separated); ``rord.io.pairs`` reads and writes the lists.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from scipy.spatial import cKDTree

from rord.errors import RordError
from rord.io.pairs import Pair


def exhaustive(names: Sequence[str]) -> list[Pair]:
    """Every unordered pair once, (i, j) with i < j in the given order."""
    return [(names[i], names[j]) for i in range(len(names)) for j in range(i + 1, len(names))]


def sequential(names: Sequence[str], window: int = 5) -> list[Pair]:
    """Each image with the ``window`` images that follow it (video, drive or walk order)."""
    if window < 1:
        raise RordError(f"--window must be at least 1 (got {window})")
    return [
        (names[i], names[j])
        for i in range(len(names))
        for j in range(i + 1, min(len(names), i + 1 + window))
    ]


def by_radius(
    names: Sequence[str],
    positions: dict[str, np.ndarray],
    radius: float,
    max_neighbours: int | None = None,
) -> list[Pair]:
    """Pairs whose camera positions lie within ``radius`` (metres, or the poses' unit).

    With ``max_neighbours``, each image keeps only its nearest ones (the union is returned, so an
    image can end up in a few more pairs). Images without a position are an error: silently
    leaving them unmatched would make them drop out of a reconstruction without notice.
    """
    if radius <= 0:
        raise RordError(f"--radius must be positive (got {radius})")
    missing = [n for n in names if n not in positions]
    if missing:
        raise RordError(f"{len(missing)} image(s) have no position, e.g. '{missing[0]}'")
    if len(names) < 2:
        return []
    xyz = np.stack([np.asarray(positions[n], np.float64) for n in names])
    tree = cKDTree(xyz)
    if max_neighbours is None:
        found = tree.query_pairs(radius, output_type="ndarray")
        keep = {(int(min(i, j)), int(max(i, j))) for i, j in found}
    else:
        if max_neighbours < 1:
            raise RordError(f"--max-neighbours must be at least 1 (got {max_neighbours})")
        k = min(max_neighbours + 1, len(names))
        dist, idx = tree.query(xyz, k=k, distance_upper_bound=radius)
        keep = set()
        for i in range(len(names)):
            for d, j in zip(np.atleast_1d(dist[i]), np.atleast_1d(idx[i])):
                if np.isfinite(d) and j != i and j < len(names):
                    keep.add((min(i, int(j)), max(i, int(j))))
    return [(names[i], names[j]) for i, j in sorted(keep)]


def connected_groups(names: Sequence[str], pairs: Sequence[Pair]) -> list[list[str]]:
    """The images of each connected group of ``pairs`` over ``names`` (an image in no pair is a
    group of its own), largest first, each in ``names`` order."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    index = {n: k for k, n in enumerate(names)}
    ij = np.array([(index[a], index[b]) for a, b in pairs if a in index and b in index], np.int64)
    ij = ij.reshape(-1, 2)
    n = len(names)
    graph = coo_matrix((np.ones(len(ij)), (ij[:, 0], ij[:, 1])), shape=(n, n))
    _, label = connected_components(graph, directed=False)
    groups: dict[int, list[str]] = {}
    for name, g in zip(names, label):
        groups.setdefault(int(g), []).append(name)
    return sorted(groups.values(), key=len, reverse=True)


def pair_graph(names: Sequence[str], pairs: Sequence[Pair]) -> dict:
    """What a pair plan connects: ``components`` (their sizes, largest first: a plan split in
    two can only give two models), ``isolated`` (names in no pair: never matched) and the
    ``degree`` (min, median, max pairs per image)."""
    index = {n: k for k, n in enumerate(names)}
    kept = [(a, b) for a, b in pairs if a in index and b in index]
    degree = np.bincount(
        np.array([index[x] for p in kept for x in p], np.int64), minlength=len(names)
    )
    isolated = [names[k] for k in np.flatnonzero(degree == 0)]
    alone = set(isolated)
    groups = [g for g in connected_groups(names, kept) if not (len(g) == 1 and g[0] in alone)]
    return {
        "components": [len(g) for g in groups],
        "isolated": isolated,
        "degree": [int(degree.min()), float(np.median(degree)), int(degree.max())]
        if len(names)
        else [],
    }


def graph_problems(graph: dict) -> list[str]:
    """One line each for a split plan and for images no pair holds (empty when connected)."""
    out = []
    if len(graph["components"]) > 1:
        sizes = ", ".join(map(str, graph["components"][:6]))
        more = " …" if len(graph["components"]) > 6 else ""
        out.append(
            f"the pair plan is split into {len(graph['components'])} groups of images "
            f"({sizes}{more}): they can only give separate models"
        )
    if graph["isolated"]:
        iso = graph["isolated"]
        out.append(
            f"{len(iso)} image(s) in no pair, never matched: {', '.join(iso[:5])}"
            + (" …" if len(iso) > 5 else "")
        )
    return out
