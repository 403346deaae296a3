"""Image retrieval that does not change when an image is turned: VLAD of rotation-invariant
local descriptors (COLMAP's SIFT) over a codebook trained on the collection itself, offline.

An aggregation without spatial order is as rotation invariant as the descriptors fed to it, so a
turned photo finds the same neighbours as the upright one; nothing is downloaded or pretrained.
"""

from __future__ import annotations

import cv2
import numpy as np

from rord.errors import RordError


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
