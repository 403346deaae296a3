"""Image retrieval that does not change when an image is turned: VLAD of rotation-invariant
local descriptors (COLMAP's SIFT) over a codebook trained on the collection itself, offline.

An aggregation without spatial order is as rotation invariant as the descriptors fed to it, so a
turned photo finds the same neighbours as the upright one; nothing is downloaded or pretrained.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping
from pathlib import Path

import cv2
import numpy as np

from rord.errors import RordError
from rord.io.images import read_image, to_rgb_uint8
from rord.io.pairs import Pair
from rord.progress import track

RETRIEVAL_EDGE = 1024  # SIFT for retrieval: the longer image edge (px)
RETRIEVAL_KEYPOINTS = 4096


def train_codebook(
    descriptors: list[np.ndarray], k: int = 64, sample: int = 100_000, seed: int = 0
) -> np.ndarray:
    """k-means centres (k, D) float32 of a sample of the collection's descriptors (each (Ni, D),
    rows of unit norm); fewer descriptors than ``k`` is an error."""
    rows = [d for d in descriptors if len(d)]
    if not rows:
        raise RordError("retrieval: no descriptors to train a codebook on")
    data = np.vstack(rows).astype(np.float32)
    if len(data) < k:
        raise RordError(f"retrieval: {len(data)} descriptors cannot train {k} visual words")
    rng = np.random.default_rng(seed)
    if len(data) > sample:
        data = data[rng.choice(len(data), sample, replace=False)]
    cv2.setRNGSeed(seed)
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 25, 1e-4)
    _, _, centres = cv2.kmeans(data, k, None, crit, 1, cv2.KMEANS_PP_CENTERS)
    return centres.astype(np.float32)


def vlad(descriptors: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """One image's VLAD vector (k·D,) float32, unit norm: per visual word the sum of residuals,
    each word's block normalised (intra-normalisation), then signed square root and L2."""
    k, dim = centres.shape
    out = np.zeros((k, dim), np.float32)
    if len(descriptors):
        d = np.asarray(descriptors, np.float32)
        words = np.argmin(
            (centres**2).sum(1)[None] - 2 * d @ centres.T, axis=1
        )  # nearest centre (|d|² is the same for every centre)
        np.add.at(out, words, d - centres[words])
    out /= np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-12)
    out = np.sign(out) * np.sqrt(np.abs(out))
    v = out.ravel()
    return v / max(float(np.linalg.norm(v)), 1e-12)


def nearest(query: np.ndarray, database: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """The ``k`` database rows (N, k·D) most similar to ``query`` (k·D,): (indices, cosine
    similarities), best first."""
    sim = database @ query
    order = np.argsort(-sim, kind="stable")[: max(0, k)]
    return order, sim[order]


def collection_vectors(
    images: Mapping[str, Path | np.ndarray],
    words: int = 64,
    max_edge: int = RETRIEVAL_EDGE,
    progress: bool = True,
) -> tuple[list[str], np.ndarray, dict[str, str]]:
    """(the names that could be read, their VLAD vectors (N, words·128), name → why not) of a
    collection (name → path or RGB array): COLMAP's SIFT of each image at ``max_edge`` (retrieval
    needs no more), a codebook trained on them."""
    from rord.pipelines.colmap.sift import sift_features

    descs, failed = {}, {}
    for n, src in track(list(images.items()), "pairs: retrieval (SIFT)", "img", progress):
        try:
            rgb = src if isinstance(src, np.ndarray) else read_image(src)
        except RordError as e:
            failed[n] = str(e)
            continue
        grey = cv2.cvtColor(to_rgb_uint8(rgb), cv2.COLOR_RGB2GRAY)
        descs[n] = sift_features(grey, max_edge, RETRIEVAL_KEYPOINTS)[1]
    ok, vectors = descriptor_vectors(lambda: ((n, descs[n]) for n in images if n in descs), words)
    return ok, vectors, failed


def descriptor_vectors(
    descriptors: Callable[[], Iterable[tuple[str, np.ndarray]]],
    words: int = 64,
    sample: int = 100_000,
    seed: int = 0,
    counts: Mapping[str, int] | None = None,
) -> tuple[list[str], np.ndarray]:
    """(names, VLAD vectors (N, words·D)) of images' local descriptors: ``descriptors()`` gives
    (name, (Ni, D) rows of unit norm) one image at a time, and is read twice (a sample of about
    ``sample`` rows trains the codebook, then each image's VLAD), so memory holds one image's
    descriptors and the vectors, whatever the collection's size (e.g. those COLMAP's extraction
    stored, ``colmap.sift.database_descriptors``). ``counts`` (name → rows, e.g.
    ``colmap.sift.database_images``) spares a third read that counts them."""
    if counts is None:
        counts = {n: len(d) for n, d in descriptors()}
    if len(counts) < 2:
        return list(counts), np.zeros((len(counts), words * 128), np.float32)
    rng = np.random.default_rng(seed)
    share = min(1.0, sample / max(1, sum(counts.values())))
    parts = [d[rng.random(len(d)) < share] for _, d in descriptors()]
    centres = train_codebook(parts, words, sample, seed)
    names, vectors = [], []
    for n, d in descriptors():
        names.append(n)
        vectors.append(vlad(d, centres))
    return names, np.stack(vectors)


def retrieval_pairs(names: list[str], vectors: np.ndarray, num_matched: int) -> list[Pair]:
    """Each image with its ``num_matched`` nearest others by VLAD (the union: an image can be in
    more pairs), each pair once, in the names' order."""
    if num_matched < 1:
        raise RordError(f"--num-matched must be at least 1 (got {num_matched})")
    keep = set()
    sim = vectors @ vectors.T
    np.fill_diagonal(sim, -np.inf)
    k = min(num_matched, len(names) - 1)
    if k < 1:
        return []
    nn = np.argpartition(-sim, k - 1, axis=1)[:, :k]
    for i, row in enumerate(nn):
        for j in row:
            keep.add((min(i, int(j)), max(i, int(j))))
    return [(names[i], names[j]) for i, j in sorted(keep)]


def is_ordered(vectors: np.ndarray) -> tuple[bool, float]:
    """(the collection looks like a sequence, the share of consecutive images of which one is
    among the other's two nearest by VLAD): nearly all in a video or a walk in file order,
    about 4 / (N − 1) in a shuffled folder."""
    n = len(vectors)
    if n < 4:
        return True, 1.0
    sim = vectors @ vectors.T
    np.fill_diagonal(sim, -np.inf)
    top = [set(r.tolist()) for r in np.argpartition(-sim, 1, axis=1)[:, :2]]
    hits = [(i + 1) in top[i] or i in top[i + 1] for i in range(n - 1)]
    share = float(np.mean(hits))
    return share >= 0.5, share
