"""Matching per-image feature stores with learned matchers, and with rord's own matcher at the
rotation a collection's orientation implies (issue #21 part 3). Both write the same ``matches.h5``
layout as ``rord.pipelines.stores.match.match_to_store`` (they run its loop, with their own
``pair_fn``), so COLMAP export and resume work unchanged.

* ``aliked+lightglue`` / ``disk+lightglue`` / ``rord+lightglue`` (stores of ``aliked-n16`` /
  ``disk`` / ``rord-upright-sfm``) and
  ``xfeat+lighterglue`` (stores of ``xfeat``): LightGlue sees keypoint positions, so in an
  oriented store (``rord.pipelines.stores.oriented``) each image's keypoints are put back into
  the turned frame the extractor saw (``to_turned_frame``) before the network runs; the matches
  index the stored keypoints as always.
* rord's own features (any store of a rord model, SIFT …): with an orientation in the store, each
  pair is matched at the residual rotation its two images are left with (``residual_rotation``:
  0 for two images turned upright), so the union rule tries one 90° shift and view pairing
  (``rord.matching.union.UNION_CONF['rotation_deg']``) instead of voting over all of them.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from rord.errors import RordError
from rord.io.h5store import FeatureStore
from rord.pipelines.matchers.glue import LightGlueMatcher, RordGlueMatcher
from rord.pipelines.matchers.glue import missing_requirement as lightglue_missing
from rord.pipelines.matchers.lighterglue import LighterGlueMatcher
from rord.pipelines.matchers.lighterglue import missing_requirement as lighterglue_missing
from rord.pipelines.stores.match import match_pair, match_to_store
from rord.pipelines.stores.oriented import features_to_turned, residual_rotation, store_turns
from rord.presets import UPRIGHT_FEATURES
from rord.types import Features, PointSet

# learned store matcher -> the store model its features must come from
GLUE_FEATURES = {
    "aliked+lightglue": "aliked-n16",
    "disk+lightglue": "disk",
    "rord+lightglue": UPRIGHT_FEATURES,
    "xfeat+lighterglue": "xfeat",
}
GLUE_CONF = {"device": "cpu"}
# a collection matches many pairs: ALIKED + LightGlue prunes points a little sooner than its
# published 0.99 (30 duck-queen and 30 castle-P19 pairs: 18–19 % less time, 1–2 % fewer inliers,
# the same pairs with 100 or more; docs/results.md)
STORE_GLUE_CONF = {"aliked+lightglue": {"width_confidence": 0.95}}


def glue_missing(name: str) -> str | None:
    """Why the learned store matcher ``name`` cannot be built here, or None."""
    return lighterglue_missing() if name == "xfeat+lighterglue" else lightglue_missing()


def build_glue(name: str, conf: dict | None = None) -> Any:
    """The LightGlue / LighterGlue matcher ``name`` (its network is what matches the stores)."""
    if name not in GLUE_FEATURES:
        raise RordError(f"unknown learned matcher '{name}' (known: {', '.join(GLUE_FEATURES)})")
    why = glue_missing(name)
    if why:
        raise RordError(f"'{name}' needs `pip install rord[peers]`: {why}")
    c = _store_conf(name, conf)  # each matcher's own conf fills in the rest
    if name == "xfeat+lighterglue":
        return LighterGlueMatcher(c)
    if name == "rord+lightglue":
        return RordGlueMatcher(c)
    return LightGlueMatcher(name.split("+")[0], c)


def _store_conf(name: str, conf: dict | None) -> dict:
    return GLUE_CONF | STORE_GLUE_CONF.get(name, {}) | dict(conf or {})


class GluePairs:
    """``pair_fn`` for ``match_to_store``: one pair of stored images through a glue network,
    keypoints in each image's turned frame (``turns``: name → (turn, angle))."""

    def __init__(self, matcher: Any, turns: dict[str, tuple[float, float]]) -> None:
        self.matcher, self.turns = matcher, turns

    def side(self, name: str, points: PointSet) -> dict[str, Features]:
        turn = self.turns.get(name, (0.0, math.nan))[0]
        return {"glue": features_to_turned(points.features(), turn)}

    def __call__(self, a: str, b: str, ea: tuple, eb: tuple, conf: dict) -> dict:
        (p0, _), (p1, _) = ea, eb
        if len(p0.names) != 1 or len(p1.names) != 1:
            raise RordError("a learned matcher needs stores with one descriptor set per image")
        m = self.matcher.match_features(self.side(a, p0), self.side(b, p1))
        rows0 = p0.index[p0.names[0]]
        rows1 = p1.index[p1.names[0]]
        m0 = np.full(len(p0), -1, np.int32)
        s0 = np.zeros(len(p0), np.float32)
        m0[rows0[m.idx0]] = rows1[m.idx1]
        s0[rows0[m.idx0]] = m.info.get("scores", 1.0 - m.distance)
        return {
            "matches0": m0,
            "matching_scores0": s0,
            "num_matches": len(m),
            "num_inliers": len(m),
            "model": None,
        }


class OrientedPairs:
    """``pair_fn`` for rord's own store matching: the union rule at the pair's residual rotation
    (``residual_rotation``); pairs without one (an image not oriented) vote as usual."""

    def __init__(self, turns: dict[str, tuple[float, float]]) -> None:
        self.turns = turns
        self.fixed = 0

    def __call__(self, a: str, b: str, ea: tuple, eb: tuple, conf: dict) -> dict:
        nan = (0.0, math.nan)
        r = residual_rotation(self.turns.get(a, nan), self.turns.get(b, nan))
        if r is not None and conf.get("rule") == "union":
            conf = conf | {"union": {**(conf.get("union") or {}), "rotation_deg": r}}
            self.fixed += 1
        res = match_pair(ea, eb, conf)
        if r is not None:
            res["attrs"] = {"rotation_deg": r}
        return res


def store_matcher(
    features: str | Path,
    matcher: str | None = None,
    conf: dict | None = None,
    glue_conf: dict | None = None,
    use_orientation: bool = True,
) -> dict:
    """What matches a feature store, checked and as plain data (one process and Dask workers build
    the same pair function from it, ``pair_function``): ``kind`` 'plain' | 'oriented' | 'glue',
    ``conf`` (``match_to_store``'s options), ``extra_meta`` (the matcher's settings in the match
    store), ``matcher`` and ``glue_conf`` for 'glue'."""
    features = Path(features)
    if not features.is_file():
        raise RordError(f"feature store not found: {features}")
    with FeatureStore(features) as store:
        model = store.meta.get("model")
        oriented = "orientation" in store.meta
    if matcher is None:
        if use_orientation and oriented:
            return {"kind": "oriented", "conf": conf, "extra_meta": {"pairing": "orientation"}}
        return {"kind": "plain", "conf": conf, "extra_meta": None}
    want = GLUE_FEATURES.get(matcher)
    if want is None:
        raise RordError(
            f"unknown store matcher '{matcher}' (known: rord, {', '.join(GLUE_FEATURES)})"
        )
    if model != want:
        raise RordError(
            f"'{matcher}' matches stores of '{want}' features; {features} holds '{model}'"
        )
    glue = _glue(matcher, glue_conf)  # built here too: a missing peer fails before any work
    settings = {"filter_threshold": glue.conf["filter_threshold"]} | _store_conf(matcher, glue_conf)
    settings.pop("device", None)  # where it runs is not what it gives: resumable on any device
    return {
        "kind": "glue",
        "conf": conf,
        "matcher": matcher,
        "glue_conf": dict(glue_conf or {}),
        "extra_meta": {"matcher": matcher, "glue": settings, "frame": "turned"},
    }


_GLUES: dict[str, Any] = {}  # per process (a Dask worker's too): each network is built once


def _glue(matcher: str, glue_conf: dict | None) -> Any:
    key = json.dumps([matcher, glue_conf or {}], sort_keys=True)
    if key not in _GLUES:
        _GLUES[key] = build_glue(matcher, glue_conf)
    return _GLUES[key]


def pair_function(plan: dict, features: str | Path) -> Callable[..., dict] | None:
    """The ``pair_fn`` of ``match_names`` for a ``store_matcher`` plan (None: the plain loop)."""
    if plan["kind"] == "plain":
        return None
    turns = store_turns(features) if _oriented(features) else {}
    if plan["kind"] == "oriented":
        return OrientedPairs(turns)
    return GluePairs(_glue(plan["matcher"], plan["glue_conf"]), turns)


def _oriented(features: str | Path) -> bool:
    with FeatureStore(features) as store:
        return "orientation" in store.meta


def match_store(
    features: str | Path,
    pairs: list[tuple[str, str]],
    out: str | Path,
    matcher: str | None = None,
    conf: dict | None = None,
    glue_conf: dict | None = None,
    use_orientation: bool = True,
    show_progress: bool = True,
    retry_failed: bool = False,
) -> dict:
    """Match ``pairs`` of a feature store into ``out`` (hloc ``matches.h5``, resumable).

    ``matcher``: None for rord's own store matcher (``conf``: ``match_to_store``'s options), with
    the store's orientation used to fix each pair's rotation unless ``use_orientation`` is off;
    or a learned one of ``GLUE_FEATURES`` (``glue_conf``: device, filter_threshold), which needs
    a store of its features. Returns ``match_to_store``'s counts; on Dask workers the same is
    ``rord.pipelines.stores.distributed.match_distributed``."""
    plan = store_matcher(features, matcher, conf, glue_conf, use_orientation)
    fn = pair_function(plan, features)
    res = match_to_store(
        features,
        pairs,
        out,
        plan["conf"],
        show_progress=show_progress,
        retry_failed=retry_failed,
        pair_fn=fn,
        extra_meta=plan["extra_meta"],
    )
    if isinstance(fn, OrientedPairs):
        res["fixed_rotation_pairs"] = fn.fixed
    return res
