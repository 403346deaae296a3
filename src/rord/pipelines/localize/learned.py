"""The learned matcher of ``localize`` in the model's upright frame.

The model's cameras say where "up" is in every database image (the mean of their up axes, seen
in each image), so each database image is turned once so that up is up and described once, for
every query. A query is turned once: by its rotation to its first candidate (the rotation
estimator, once per query; the four quarter turns tried against that candidate when the estimate
is not confident) plus that candidate's own turn. An upright matcher (ALIKED + LightGlue …) then
sees every pair upright, and its keypoints go back to each image's own pixels.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from rord.geometry.homography import warp_points
from rord.pipelines.localize.map import LocalizationMap
from rord.pipelines.rotation.estimate import RotationEstimator, wrap_deg
from rord.pipelines.rotation.frontend import turn_homography
from rord.pipelines.rotation.sync import turn_for
from rord.pipelines.stores.oriented import (
    features_to_original,
    features_to_turned,
    turn_for_extraction,
)
from rord.types import Matches

KEEP_DEG = 25.0  # a roll an upright matcher tolerates: no turn (and quarter turns within it)


def model_rolls(lmap: LocalizationMap) -> dict[str, float]:
    """Database image → the counter-clockwise turn that puts the model's up straight up on it
    (the up axis: the mean of the cameras' up axes, -y)."""
    rots = {n: im.cam_from_world().rotation.matrix() for n, im in lmap.images.items()}
    up = np.mean([-np.asarray(R)[1] for R in rots.values()], 0)
    up /= max(float(np.linalg.norm(up)), 1e-12)
    out = {}
    for n, R in rots.items():
        u = np.asarray(R) @ up
        out[n] = float(wrap_deg(90.0 - math.degrees(math.atan2(-u[1], u[0]))))
    return out


class LearnedMatcher:
    """``matcher``: an upright matcher with ``extract`` and ``match_features`` (the glue
    matchers); ``orient`` False: every image as stored (the plain hloc-style recipe)."""

    def __init__(self, matcher: Any, lmap: LocalizationMap, orient: bool, device: str) -> None:
        self.matcher, self.lmap, self.orient = matcher, lmap, orient
        self.rolls = model_rolls(lmap) if orient else {}
        self.estimator = RotationEstimator({"device": device}) if orient else None
        self._db: dict[str, tuple[dict, float, tuple[int, int]]] = {}

    def _turn(self, roll: float) -> float:
        return turn_for(roll, "auto", KEEP_DEG) if self.orient else 0.0

    def _describe(self, image: np.ndarray, turn: float) -> tuple[dict, float, tuple[int, int]]:
        h, w = image.shape[:2]
        seen, H = turn_for_extraction(image, turn)
        feats = self.matcher.extract(seen)
        if H is not None:
            feats = features_to_original(feats, H, (w, h))
        return feats, turn, (w, h)

    def database(self, name: str) -> tuple[dict, float, tuple[int, int]]:
        """A database image's features in its own pixels, its turn and size (cached)."""
        if name not in self._db:
            self._db[name] = self._describe(
                self.lmap.read(name), self._turn(self.rolls.get(name, 0.0))
            )
        return self._db[name]

    def query(self, image: np.ndarray, first: str) -> tuple[tuple, dict]:
        """The query described once, turned into the model's upright frame; info: its rotation
        w.r.t. ``first`` (counter-clockwise degrees), the turn applied, how it was found."""
        if not self.orient:
            return self._describe(image, 0.0), {"turn_deg": 0.0, "how": "as shot"}
        roll = self.rolls.get(first, 0.0)
        angle, confidence, est = self.estimator.estimate(
            self.lmap.read(first), image, (first, None)
        )
        if est["confident"]:
            q = self._describe(image, self._turn(roll - angle))
            return q, {"rotation_deg": float(angle), "turn_deg": q[1], "how": "estimate"}
        best = None
        for k in range(4):  # the estimate is weak: the quarter turn with most matches wins
            a = 90.0 * k
            q = self._describe(image, self._turn(roll - a))
            n = len(self.match(q, first))
            if best is None or n > best[0]:
                best = (n, q, a)
        _, q, a = best
        return q, {"rotation_deg": float(wrap_deg(a)), "turn_deg": q[1], "how": "quarter turns"}

    def match(self, query: tuple, name: str) -> Matches:
        """The described query against a database image: points in each one's own pixels."""
        fq, tq, sq = query
        fd, td, sd = self.database(name)
        m = self.matcher.match_features(_turned(fq, tq), _turned(fd, td))
        if not len(m):
            return m
        p0 = _back(m.pts0, tq, sq)
        p1 = _back(m.pts1, td, sd)
        return Matches(p0, p1, m.idx0, m.idx1, m.distance, m.head)


def _turned(feats: dict, turn: float) -> dict:
    return {k: features_to_turned(f, turn) for k, f in feats.items()} if turn else feats


def _back(pts: np.ndarray, turn: float, size: tuple[int, int]) -> np.ndarray:
    if not turn:
        return np.asarray(pts, np.float32)
    H, _ = turn_homography(turn, int(size[0]), int(size[1]))
    return warp_points(np.linalg.inv(H), np.asarray(pts, np.float64)).astype(np.float32)
