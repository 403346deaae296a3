"""The correspondence ensemble: every head's mutual nearest neighbours, combined.

Rules: 'distance' (the paper's): pool every head's MNN matches, merge duplicates, keep the
``keep_fraction`` with the lowest descriptor distance; 'consensus' (heads that describe the same
keypoints): a match is kept when at least two heads found it; 'union' (``rord.matching.union``):
a match found by either head, mutual over both; 'auto' picks consensus when the heads share
keypoints, else distance (the one meaning of 'auto'). ``ENSEMBLE_CONF`` holds the defaults; each
preset names its own rule and options (``rord.presets``: the default's is the union rule).
"""

from __future__ import annotations

import numpy as np

from rord.conf import merge_conf
from rord.errors import RordError
from rord.matching.mnn import mutual_nn, mutual_nn_oriented
from rord.matching.sets import VIEW_SEP, offsets, shared_keypoints, view_angle, view_pairs
from rord.matching.union import UNION_CONF, match_union
from rord.types import Features, Matches

# what 'auto' picks for heads that describe the same keypoints
AUTO_SHARED = "consensus"
ENSEMBLE_CONF = {
    "rule": "auto",  # 'distance' (the paper's), 'consensus', 'auto' (see match_heads)
    "ratio": None,
    "max_distance": None,
    "keep_fraction": 0.5,  # rule 'distance'
    "dedup": True,  # rule 'distance'
    "consensus_ratio": 0.95,  # rule 'consensus': each head's ratio test
    "union": UNION_CONF,  # rule 'union' (rord.matching.union): a match from either head
}
RULES = ("auto", "distance", "consensus", "union")


def ensemble_conf(conf: dict | None = None) -> dict:
    """``ENSEMBLE_CONF`` with the user's options, checked (a one-line RordError when wrong)."""
    conf = merge_conf(ENSEMBLE_CONF, conf)
    if conf["rule"] not in RULES:
        raise RordError(
            f"unknown ensemble rule '{conf['rule']}' (auto, distance, consensus or union)"
        )
    kf = conf["keep_fraction"]
    if not 0 < float(kf) <= 1:
        raise RordError(f"--keep-fraction must be in (0, 1] (got {kf})")
    return conf


def match_heads(
    f0: dict[str, Features], f1: dict[str, Features], conf: dict | None = None
) -> Matches:
    """MNN per head; with several heads, the correspondence ensemble.

    Ensemble rule 'distance' (the paper's): pool every head's MNN matches and keep the
    ``keep_fraction`` with the lowest descriptor distance. Duplicate correspondences (the same
    pixel pair found by two heads, within 1 px) are merged first.
    Rule 'consensus' (heads that describe the same keypoints): each head's MNN matches pass a
    ratio test (``consensus_ratio``) and a match is kept when at least two heads found it.
    'auto' picks consensus when the heads share keypoints, else the paper's rule.
    """
    conf = ensemble_conf(conf)
    heads = [h for h in f0 if h in f1 and VIEW_SEP not in h]
    rule = conf["rule"]
    if rule == "auto":
        rule = (
            AUTO_SHARED
            if len(heads) > 1 and _shared(f0, heads) and _shared(f1, heads)
            else "distance"
        )
    if rule == "union":
        return match_union(f0, f1, conf["union"])
    ratio = conf["consensus_ratio"] if rule == "consensus" and len(heads) > 1 else conf["ratio"]
    off0, off1 = _offsets(f0), _offsets(f1)
    parts = []
    orientation: dict[str, int] = {}
    for hi, h in enumerate(heads):
        # a head's features may come with extra views (the image turned by 45°, see
        # rord.extractors.views.RotatedViews); the view pairing with the most matches wins
        best = None
        for n0, n1 in _view_pairs(h, f0, f1):
            a, b = f0[n0], f1[n1]
            if a.group > 1 and a.group == b.group:
                i0, i1, dist, k = mutual_nn_oriented(
                    a.descriptors, b.descriptors, a.group, ratio, conf["max_distance"]
                )
            else:
                (i0, i1, dist), k = (
                    mutual_nn(a.descriptors, b.descriptors, ratio, conf["max_distance"]),
                    0,
                )
            if best is None or len(i0) > len(best[2]):
                best = (n0, n1, i0, i1, dist, k * 360 // max(a.group, 1))
        n0, n1, i0, i1, dist, angle = best
        if f0[h].group > 1 or n0 != h or n1 != h:
            orientation[h] = angle + _view_angle(n1) - _view_angle(n0)
        a, b = f0[n0], f1[n1]
        parts.append(
            Matches(
                a.xy[i0],
                b.xy[i1],
                i0 + off0[n0],
                i1 + off1[n1],
                dist,
                np.full(len(i0), hi, np.int64),
            )
        )
    if not parts:
        return Matches.empty()
    m = Matches(
        *[
            np.concatenate([getattr(p, k) for p in parts])
            for k in ("pts0", "pts1", "idx0", "idx1", "distance", "head")
        ]
    )
    if rule == "consensus" and len(m) > 0:
        m = m.subset(np.argsort(m.distance, kind="stable"))
        key = np.ascontiguousarray(np.concatenate([m.pts0, m.pts1], 1).astype(np.float32))
        _, first, votes = np.unique(
            key.view(np.dtype((np.void, 16))).ravel(), return_index=True, return_counts=True
        )
        m = m.subset(np.sort(first[votes >= 2]))  # the lowest-distance record of each
    elif len(heads) > 1 and len(m) > 0:
        m = m.subset(np.argsort(m.distance, kind="stable"))
        if conf["dedup"]:
            key = np.round(np.concatenate([m.pts0, m.pts1], 1)).astype(np.int64)
            _, first = np.unique(key, axis=0, return_index=True)
            m = m.subset(np.sort(first))
        n_keep = int(np.ceil(conf["keep_fraction"] * len(m)))
        m = m.subset(np.arange(n_keep))
    m.info["heads"] = heads
    m.info["ensemble_rule"] = rule if len(heads) > 1 else "none"
    if orientation:
        m.info["orientation_step_deg"] = orientation
    return m


# the named-set helpers live in rord.matching.sets (shared with the union rule)
_view_angle = view_angle
_view_pairs = view_pairs
_shared = shared_keypoints
_offsets = offsets
