"""Named feature sets of one image: heads (``rord``), views (``rord@45`` turned by 45°,
``rord@s2`` scaled by 1/2, ``rord@45s2`` both), and how two images' sets pair up."""

from __future__ import annotations

import re

import numpy as np

from rord.types import Features

VIEW_SEP = "@"


def view_angle(name: str) -> int:
    """The turn of a view set: 45 for 'head@45' and 'head@45s2'; 0 for 'head' and 'head@s2'."""
    hit = re.match(r"-?\d+", name.split(VIEW_SEP)[1]) if VIEW_SEP in name else None
    return int(hit.group()) if hit else 0


def view_pairs(h: str, f0: dict, f1: dict) -> list[tuple[str, str]]:
    """Head ``h`` upright in both images, then upright against each view of the other image."""
    pairs = [(h, h)]
    for n in f1:
        if n.startswith(h + VIEW_SEP):
            pairs.append((h, n))
    for n in f0:
        if n.startswith(h + VIEW_SEP):
            pairs.append((n, h))
    return pairs


def shared_keypoints(feats: dict[str, Features], heads: list[str]) -> bool:
    """Whether all heads describe the same keypoints (a shared detector)."""
    ref = feats[heads[0]].keypoints
    return all(np.array_equal(feats[h].keypoints, ref) for h in heads[1:])


def offsets(feats: dict[str, Features]) -> dict[str, int]:
    """Start of each named set in the concatenation of all sets (the heads in order)."""
    out, total = {}, 0
    for name, f in feats.items():
        out[name] = total
        total += len(f)
    return out
