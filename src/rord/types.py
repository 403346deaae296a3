"""The data types every layer passes around: an image's ``Features``, a pair's ``Matches``, and
``PointSet``, the one-keypoint-set form of an image's features that files and stores hold.

numpy only: no torch, no OpenCV. Extractors return ``{head_name: Features}`` (one set per head
or view); the matcher returns ``Matches``. ``PointSet.from_heads`` turns ``{head: Features}`` into
every distinct keypoint once with each set's descriptors beside it (and ``to_heads`` back,
exactly); ``point_matches`` re-indexes the matcher's ``Matches`` onto those keypoints.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class Features:
    """Local features of one image. keypoints: N×3 (x right, y down, scale), pixels."""

    keypoints: np.ndarray
    scores: np.ndarray
    descriptors: np.ndarray
    image_size: tuple[int, int] = (0, 0)  # (width, height)
    group: int = 1  # 4: descriptors are C×4 with a cyclic orientation axis (90°-equivariant nets)

    def __post_init__(self) -> None:
        self.keypoints = np.asarray(self.keypoints, np.float32).reshape(-1, 3)
        self.scores = np.asarray(self.scores, np.float32).reshape(-1)
        n = len(self.keypoints)
        d = np.asarray(self.descriptors, np.float32)
        self.descriptors = d if d.ndim == 2 and len(d) == n else d.reshape(n, -1)
        if len(self.scores) != n:
            raise ValueError("keypoints and scores differ in length")

    def __len__(self) -> int:
        return len(self.keypoints)

    @property
    def xy(self) -> np.ndarray:
        return self.keypoints[:, :2]

    def subset(self, idx: np.ndarray) -> Features:
        return Features(
            self.keypoints[idx],
            self.scores[idx],
            self.descriptors[idx],
            self.image_size,
            self.group,
        )

    def top_k(self, k: int | None) -> Features:
        if k is None or len(self) <= k:
            return self
        return self.subset(np.argsort(-self.scores, kind="stable")[:k])


@dataclass
class PointSet:
    """One image's features with every distinct keypoint once (what files, stores and ``--json``
    hold, so keypoint indices map one-to-one onto hloc / COLMAP keypoints).

    ``keypoints`` N×3 (x, y, scale) and ``scores`` N; for each named set (a head, or a view such as
    ``rord@45``), in the extractor's order: ``index[name]`` (K: the keypoints it describes, in its
    own row order) and ``descriptors[name]`` (K×D), ``groups[name]`` (4: cyclic orientation axis).
    Rows of different sets are one keypoint when x, y, scale and score are all equal (the
    default model's heads and views describe the same DoG points; heads that detect separately,
    as with D2 detection, give different points). The keypoints are ordered by first appearance:
    the first set's, then each later set's new ones.
    """

    keypoints: np.ndarray
    scores: np.ndarray
    image_size: tuple[int, int]
    index: dict[str, np.ndarray]
    descriptors: dict[str, np.ndarray]
    groups: dict[str, int]

    def __len__(self) -> int:
        return len(self.keypoints)

    @property
    def names(self) -> list[str]:
        return list(self.index)

    @classmethod
    def from_heads(cls, feats: dict[str, Features]) -> PointSet:
        names = list(feats)
        parts = [feats[n] for n in names]
        kp = (
            np.concatenate([p.keypoints for p in parts]).astype(np.float32)
            if parts
            else np.zeros((0, 3), np.float32)
        )
        sc = (
            np.concatenate([p.scores for p in parts]).astype(np.float32)
            if parts
            else np.zeros(0, np.float32)
        )
        bits = np.concatenate([kp, sc[:, None]], 1).view(np.int32)
        # the k-th repeat of a row within its own set is the k-th keypoint with those values:
        # equal rows of one set (SIFT's orientations of one point) stay separate keypoints
        occ = np.concatenate([_occurrence(bits[s : s + len(p)]) for s, p in _spans(parts)] or [[]])
        key = np.ascontiguousarray(np.concatenate([bits, occ.astype(np.int32)[:, None]], 1))
        _, first, inverse = np.unique(
            key.view(np.dtype((np.void, 20))).ravel(), return_index=True, return_inverse=True
        )
        order = np.argsort(first, kind="stable")  # unique rows by first appearance
        rank = np.empty(len(order), np.int64)
        rank[order] = np.arange(len(order))
        point = rank[inverse.ravel()]
        index, start = {}, 0
        for n, p in zip(names, parts):
            index[n] = point[start : start + len(p)]
            start += len(p)
        return cls(
            kp[first[order]],
            sc[first[order]].astype(np.float32),
            tuple(parts[0].image_size) if parts else (0, 0),
            index,
            {n: p.descriptors for n, p in zip(names, parts)},
            {n: int(p.group) for n, p in zip(names, parts)},
        )

    def to_heads(self) -> dict[str, Features]:
        """The matcher's ``{name: Features}`` (each set's rows in its own order, as extracted)."""
        return {
            n: Features(
                self.keypoints[i],
                self.scores[i],
                self.descriptors[n],
                self.image_size,
                self.groups[n],
            )
            for n, i in self.index.items()
        }

    @property
    def rows(self) -> np.ndarray:
        """Keypoint of each row of the sets' concatenation (``match_heads``' ``idx0``/``idx1``)."""
        parts = list(self.index.values())
        return np.concatenate(parts) if parts else np.zeros(0, np.int64)

    def dense(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """(N×D descriptors of set ``name`` with zero rows where it has none, N-bool mask)."""
        d = self.descriptors[name]
        out = np.zeros((len(self), d.shape[1] if d.ndim == 2 else 0), np.float32)
        mask = np.zeros(len(self), bool)
        out[self.index[name]] = d
        mask[self.index[name]] = True
        return out, mask

    def features(self) -> Features:
        """The keypoints as one Features, with the first set's descriptors (zero rows where that
        set has none): what a single-descriptor reader (D2-Net, hloc) gets."""
        first = self.names[0] if self.index else None
        if first is None:
            return Features(self.keypoints, self.scores, np.zeros((0, 0)), self.image_size)
        desc, _ = self.dense(first)
        return Features(self.keypoints, self.scores, desc, self.image_size, self.groups[first])


def _spans(parts: list[Features]) -> list[tuple[int, Features]]:
    out, start = [], 0
    for p in parts:
        out.append((start, p))
        start += len(p)
    return out


def _occurrence(rows: np.ndarray) -> np.ndarray:
    """For each row, how many equal rows come before it (0 for the first of its kind)."""
    if len(rows) == 0:
        return np.zeros(0, np.int64)
    rows = np.ascontiguousarray(rows)
    _, inv = np.unique(
        rows.view(np.dtype((np.void, rows.dtype.itemsize * rows.shape[1]))), return_inverse=True
    )
    inv = inv.ravel()
    order = np.argsort(inv, kind="stable")
    ranked = inv[order]
    starts = np.r_[0, np.flatnonzero(np.diff(ranked)) + 1]
    counts = np.diff(np.r_[starts, len(ranked)])
    occ = np.empty(len(rows), np.int64)
    occ[order] = np.arange(len(rows)) - np.repeat(starts, counts)
    return occ


def point_matches(m: Matches, points0: PointSet, points1: PointSet) -> Matches:
    """``match_heads``' matches with ``idx0``/``idx1`` re-indexed onto the two images' one keypoint
    sets. Where two matches share a keypoint (two heads pairing it differently, or the same pair
    found twice) the lowest-distance one is kept, so the result is one-to-one."""
    r0, r1 = points0.rows, points1.rows
    if len(m) == 0:
        out = m.subset(np.zeros(0, np.int64))
        out.info = dict(m.info)
        return out
    p0, p1 = r0[m.idx0], r1[m.idx1]
    order = np.argsort(m.distance, kind="stable")
    _, f0 = np.unique(p0[order], return_index=True)
    cand = order[np.sort(f0)]  # the best match of each keypoint of image 0 …
    _, f1 = np.unique(p1[cand], return_index=True)
    keep = np.sort(cand[np.sort(f1)])  # … that is also the best of its keypoint in image 1
    out = m.subset(keep)
    out.idx0, out.idx1 = p0[keep], p1[keep]
    out.info = dict(m.info)
    return out


@dataclass
class Matches:
    """Correspondences between image 0 and image 1.

    ``pts0``/``pts1``: M×2 pixel positions; ``idx0``/``idx1``: indices into each side's keypoints
    (from ``match_heads``: into the concatenation of the sets in head order; after
    ``point_matches``, and so in every file: into the image's ``PointSet`` keypoints);
    ``distance``: descriptor distance (‖d0 − d1‖, 0…2); ``head``: which head produced it.
    """

    pts0: np.ndarray
    pts1: np.ndarray
    idx0: np.ndarray
    idx1: np.ndarray
    distance: np.ndarray
    head: np.ndarray
    inliers: np.ndarray | None = None
    geometry_model: np.ndarray | None = None  # the verified homography or fundamental matrix
    geometry: str = "none"
    info: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.pts0)

    @classmethod
    def empty(cls) -> Matches:
        z2, zi = np.zeros((0, 2), np.float32), np.zeros(0, np.int64)
        return cls(z2, z2.copy(), zi, zi.copy(), np.zeros(0, np.float32), zi.copy())

    def subset(self, keep: np.ndarray) -> Matches:
        return Matches(
            self.pts0[keep],
            self.pts1[keep],
            self.idx0[keep],
            self.idx1[keep],
            self.distance[keep],
            self.head[keep],
        )

    @property
    def num_inliers(self) -> int:
        return int(self.inliers.sum()) if self.inliers is not None else 0
