"""The 'union' ensemble rule: a match may come from either head (not only from both).

For heads that describe the same keypoints (the DoG detector), every head h gives a similarity
matrix S_h between image 0's and image 1's keypoints at its best view pairing (upright / 45° view)
and 90° shift (the orientation vote of ``rord.matching.mnn.mutual_nn_oriented``). Two ways to combine:

* ``mode='max'``: S = max_h S_h; mutual nearest neighbours on S and a ratio test on S's distances
  (a keypoint pair is matched when its best similarity, over heads, views and quarter turns, is
  mutual and distinctive);
* ``mode='heads'``: each head's own MNN matches with its own ratio test, pooled; then a mutual check
  on the pooled candidates: a candidate (i, j) survives when no other candidate of i or of j has a
  higher similarity (so two heads that disagree about i keep the more similar partner).

Heads with different keypoints (D2 detection) fall back to pooling every head's ratio-tested MNN
matches, deduplicated by pixel position, with the same mutual check.
"""

from __future__ import annotations

import numpy as np

from rord.conf import merge_conf
from rord.matching.locality import locality_scores
from rord.matching.mnn import cyclic_shift, mutual_nn
from rord.matching.sets import VIEW_SEP, offsets, shared_keypoints, view_angle, view_pairs
from rord.types import Features, Matches

UNION_CONF = {
    "mode": "heads",  # 'heads': per-head MNN pooled + mutual check; 'max': MNN on the best similarity
    "ratio": 0.95,  # each head's (or the max similarity's) Lowe ratio on distances (None: off)
    "vote_ratio": 0.95,  # ratio used when voting for each head's view pairing and 90° shift
    "vote_keypoints": None,  # vote on the top-k keypoints only (None: all)
    "vote_recheck": 3,  # with vote_keypoints: the best few candidates counted again on all points
    # the plain pairing (no view) at its best 90° shift wins at once with this many votes
    # (None: off; counted by vote_head, else the first head)
    "vote_enough": None,
    "vote": "locality",  # 'count': most mutual matches; 'locality': most that move together
    "vote_head": None,  # None: each head votes for its own pairing; a head name: that head's vote
    # sets the pairing of every head (half the voting cost with two heads)
    "max_distance": None,
    # the known rotation of image 1 w.r.t. image 0 (counter-clockwise degrees, e.g. from a
    # collection's orientation): only the view pairing and 90° shift it implies are tried, no vote
    # (None: the vote)
    "rotation_deg": None,
}


def _index_map(base: Features, sub: Features) -> np.ndarray:
    """Index in ``base`` of each keypoint of ``sub`` (a subset with identical coordinates)."""
    key = {(float(x), float(y)): i for i, (x, y) in enumerate(base.xy)}
    return np.array([key.get((float(x), float(y)), -1) for x, y in sub.xy], np.int64)


def _best_pairing(
    h: str,
    f0: dict,
    f1: dict,
    ratio,
    max_distance,
    vote_keypoints: int | None,
    vote: str = "locality",
    recheck: int = 3,
) -> tuple[str, str, int]:
    """(set in image 0, set in image 1, 90° shift) that wins the vote, counted on each set's
    ``vote_keypoints`` best-scored keypoints (None: all; else the ``recheck`` best candidates are
    counted again on all keypoints). ``vote='count'``: most ratio-tested
    mutual matches; ``'locality'``: most such matches whose neighbours agree
    (``rord.matching.locality.locality_scores`` ≥ 2 of 8) — random matches on repeated texture
    (Oxford bark) outnumber the true ones, but they do not move together."""

    def score(a: Features, b: Features, k: int, group: int) -> int:
        return _vote_score(a, b, k, group, ratio, max_distance, vote)

    scored = []  # (score, order, n0, n1, k, group)
    for n0, n1 in view_pairs(h, f0, f1):
        a, b = f0[n0].top_k(vote_keypoints), f1[n1].top_k(vote_keypoints)
        group = a.group if a.group > 1 and a.group == b.group else 1
        for k in range(group):
            scored.append((score(a, b, k, group), -len(scored), n0, n1, k, group))
    scored.sort(reverse=True)  # ties: the first candidate, as a plain argmax
    if vote_keypoints is not None and recheck > 1:
        # the subsample ranks; its best few are scored again on all points: valid pairings
        # differ little (upright vs. the half-size view at a small zoom) and the subsample's
        # noise would pick among them at random
        top = scored[:recheck]
        scored = sorted(
            ((score(f0[n0], f1[n1], k, g), o, n0, n1, k, g) for _, o, n0, n1, k, g in top),
            reverse=True,
        )
    _, _, n0, n1, k, _ = scored[0]
    return n0, n1, k


def _vote_score(a: Features, b: Features, k: int, group: int, ratio, max_distance, vote) -> int:
    d1 = cyclic_shift(b.descriptors, k, group) if k else b.descriptors
    i0, i1, _ = mutual_nn(a.descriptors, d1, ratio, max_distance)
    if vote == "locality":
        return int(np.sum(locality_scores(a.xy[i0], b.xy[i1], 8) >= 2))
    return len(i0)


def _plain_pairing(f0: dict, f1: dict, h: str, conf: dict) -> int | None:
    """The 90° shift of head ``h``'s plain pairing (no 45° or half-size view) when its best shift
    has ``vote_enough`` votes, else None. Most pairs of a sequence or a photo collection need no
    view: 4 products (one per shift) decide them instead of 28; the others get the full vote."""
    if conf["vote_enough"] is None or conf["vote_keypoints"] is not None:
        return None
    a, b = f0[h], f1[h]
    group = a.group if a.group > 1 and a.group == b.group else 1
    args = (conf["vote_ratio"], conf["max_distance"], conf["vote"])
    scores = [_vote_score(a, b, k, group, *args) for k in range(group)]
    k = int(np.argmax(scores))
    return k if scores[k] >= conf["vote_enough"] else None


def _mutual_on_candidates(i0: np.ndarray, i1: np.ndarray, sim: np.ndarray) -> np.ndarray:
    """Keep candidates whose similarity is the highest among all candidates of keypoint i0 and
    among all candidates of keypoint i1 (the same pair found twice is kept once)."""
    if len(i0) == 0:
        return np.zeros(0, bool)
    _, inv0 = np.unique(i0, return_inverse=True)
    _, inv1 = np.unique(i1, return_inverse=True)
    best0 = np.full(inv0.max() + 1, -np.inf)
    best1 = np.full(inv1.max() + 1, -np.inf)
    np.maximum.at(best0, inv0, sim)
    np.maximum.at(best1, inv1, sim)
    keep = (sim >= best0[inv0]) & (sim >= best1[inv1])
    # one record per (i0, i1)
    pair = inv0.astype(np.int64) * (inv1.max() + 1) + inv1
    _, first = np.unique(np.where(keep, pair, -1 - np.arange(len(pair))), return_index=True)
    out = np.zeros(len(i0), bool)
    out[first] = True
    return out & keep


def implied_pairing(h: str, f0: dict, f1: dict, rotation_deg: float) -> tuple[str, str, int]:
    """(set in image 0, set in image 1, 90° shift) of head ``h`` whose rotation is nearest
    ``rotation_deg`` (image 1 shows image 0 turned by it); ties go to the plain pairing."""
    best, best_err = (h, h, 0), np.inf
    for n0, n1 in view_pairs(h, f0, f1):
        g = f0[n0].group if f0[n0].group > 1 and f0[n0].group == f1[n1].group else 1
        for k in range(g):
            # the pairing's rotation as ``head_pairings`` reports it is clockwise on screen
            angle = k * 360 / g + view_angle(n1) - view_angle(n0)
            err = abs((angle + rotation_deg + 180.0) % 360.0 - 180.0)
            if err < best_err - 1e-9:
                best, best_err = (n0, n1, k), err
    return best


def head_pairings(
    f0: dict[str, Features], f1: dict[str, Features], conf: dict | None = None
) -> tuple[list[str], dict, dict[str, int]]:
    """The heads, each head's (set 0, set 1, 90° shift) from the vote, and its rotation (deg)."""
    conf = merge_conf(UNION_CONF, conf)
    heads = [h for h in f0 if h in f1 and VIEW_SEP not in h]
    pairings, orientation = {}, {}
    voter = conf["vote_head"]
    if voter is not None and voter not in heads:
        voter = None  # a model without that head: every head votes
    known = conf.get("rotation_deg")
    shift = _plain_pairing(f0, f1, voter or heads[0], conf) if heads and known is None else None
    if known is not None:  # the rotation is known: its pairing, nothing voted
        heads_to_vote, voter = [], None
        pairings = {h: implied_pairing(h, f0, f1, float(known)) for h in heads}
    elif shift is not None:  # the plain pairing suffices: every head there, at that shift
        heads_to_vote, voter = [], None
        pairings = {h: (h, h, shift) for h in heads}
    else:
        heads_to_vote = heads
    for h in heads_to_vote:
        if voter is not None and h != voter:
            continue
        n0, n1, k = _best_pairing(
            h,
            f0,
            f1,
            conf["vote_ratio"],
            conf["max_distance"],
            conf["vote_keypoints"],
            conf["vote"],
            conf["vote_recheck"],
        )
        pairings[h] = (n0, n1, k)
    if voter is not None:  # one vote for the pair: the same view pairing and shift for every head
        n0, n1, k = pairings[voter]
        tag = lambda n: n[len(voter) :]  # noqa: E731 - '' or '@45', '@s2' …
        pairings = {
            h: (
                h + tag(n0) if h + tag(n0) in f0 else h,
                h + tag(n1) if h + tag(n1) in f1 else h,
                k,
            )
            for h in heads
        }
    for h, (n0, n1, k) in pairings.items():
        g = max(f0[h].group, 1)
        orientation[h] = k * 360 // g + view_angle(n1) - view_angle(n0)
    return heads, pairings, orientation


def match_union(
    f0: dict[str, Features], f1: dict[str, Features], conf: dict | None = None
) -> Matches:
    conf = merge_conf(UNION_CONF, conf)
    heads, pairings, orientation = head_pairings(f0, f1, conf)
    if not heads:
        return Matches.empty()
    ratio, md = conf["ratio"], conf["max_distance"]
    shared = shared_keypoints(f0, heads) and shared_keypoints(f1, heads)
    off0, off1 = offsets(f0), offsets(f1)
    if shared and conf["mode"] == "max":
        m = union_max(f0, f1, heads, pairings, ratio, md, off0, off1)
    else:
        m = _union_heads(f0, f1, heads, pairings, ratio, md, shared, off0, off1)
    m.info["heads"] = heads
    m.info["ensemble_rule"] = f"union-{conf['mode']}" if shared else "union-pooled"
    m.info["orientation_step_deg"] = orientation
    return m


def _sets(f0, f1, h, pairings):
    n0, n1, k = pairings[h]
    a, b = f0[n0], f1[n1]
    d1 = cyclic_shift(b.descriptors, k, b.group) if k else b.descriptors
    return n0, n1, a, b, d1


def max_similarity(f0, f1, heads, pairings) -> tuple[np.ndarray, np.ndarray]:
    """S[i, j] = the best similarity of upright keypoints i, j over heads (each at its pairing and
    90° shift), −2 where no set holds both; ``who``: the head that gave it (−1: none)."""
    base0, base1 = f0[heads[0]], f1[heads[0]]
    S = np.full((len(base0), len(base1)), -2.0, np.float32)
    who = np.full(S.shape, -1, np.int8)
    for hi, h in enumerate(heads):
        n0, n1, a, b, d1 = _sets(f0, f1, h, pairings)
        r0 = np.arange(len(a)) if n0 == h else _index_map(base0, a)
        r1 = np.arange(len(b)) if n1 == h else _index_map(base1, b)
        ok0, ok1 = r0 >= 0, r1 >= 0
        sim = np.asarray(a.descriptors[ok0], np.float32) @ np.asarray(d1[ok1], np.float32).T
        ix = np.ix_(r0[ok0], r1[ok1])
        block = S[ix]
        better = sim > block
        S[ix] = np.where(better, sim, block)
        who[ix] = np.where(better, hi, who[ix])
    return S, who


def mnn_on_similarity(
    S: np.ndarray, ratio: float | None = None, max_distance: float | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(i0, i1, distance) of mutual nearest neighbours on a similarity matrix (−2: not allowed),
    with a ratio test on the distances of each row's best two allowed entries."""
    n0, n1 = S.shape
    if n0 == 0 or n1 == 0:
        z = np.zeros(0, np.int64)
        return z, z.copy(), np.zeros(0, np.float32)
    nn01 = S.argmax(1)
    nn10 = np.ascontiguousarray(S.T).argmax(1)
    ids = np.arange(n0)
    best = S[ids, nn01]
    keep = (nn10[nn01] == ids) & (best > -1.5)
    dist = np.sqrt(np.clip(2 - 2 * best, 0, None))
    if ratio is not None and n1 > 1:
        rows = np.flatnonzero(keep)
        top2 = -np.partition(-S[rows], 1, axis=1)[:, :2]
        d2 = np.sqrt(np.clip(2 - 2 * top2, 0, None))
        # a row with one allowed entry (second = −2: distance 2 … ) passes when its best is close
        keep[rows] = d2[:, 0] < ratio * d2[:, 1]
    if max_distance is not None:
        keep &= dist <= max_distance
    return ids[keep], nn01[keep], dist[keep].astype(np.float32)


def union_max(
    f0, f1, heads, pairings, ratio, md, off0, off1, excluded: np.ndarray | None = None
) -> Matches:
    """Mode 'max': MNN on the best similarity over heads (``excluded``: keypoint pairs, N0×N1
    bool, that may not match — guided matching's epipolar band)."""
    base0, base1 = f0[heads[0]], f1[heads[0]]
    if len(base0) == 0 or len(base1) == 0:
        return Matches.empty()
    S, who = max_similarity(f0, f1, heads, pairings)
    if excluded is not None:
        S[excluded] = -2.0
    i0, i1, dist = mnn_on_similarity(S, ratio, md)
    return Matches(
        base0.xy[i0],
        base1.xy[i1],
        i0 + off0[heads[0]],
        i1 + off1[heads[0]],
        dist,
        who[i0, i1].astype(np.int64),
    )


def _union_heads(f0, f1, heads, pairings, ratio, md, shared, off0, off1) -> Matches:
    base0, base1 = f0[heads[0]], f1[heads[0]]
    rows = []  # (key0, key1, pts0, pts1, idx0, idx1, sim, head)
    for hi, h in enumerate(heads):
        n0, n1, a, b, d1 = _sets(f0, f1, h, pairings)
        i0, i1, dist = mutual_nn(a.descriptors, d1, ratio, md)
        if len(i0) == 0:
            continue
        sim = 1 - dist.astype(np.float64) ** 2 / 2
        if shared:
            k0 = i0 if n0 == h else _index_map(base0, a.subset(i0))
            k1 = i1 if n1 == h else _index_map(base1, b.subset(i1))
            idx0, idx1 = k0 + off0[heads[0]], k1 + off1[heads[0]]
        else:
            # keypoints differ per head: identify them by rounded pixel position
            k0 = _pixel_keys(a.xy[i0])
            k1 = _pixel_keys(b.xy[i1])
            idx0, idx1 = i0 + off0[n0], i1 + off1[n1]
        rows.append((k0, k1, a.xy[i0], b.xy[i1], idx0, idx1, sim, np.full(len(i0), hi)))
    if not rows:
        return Matches.empty()
    cat = [np.concatenate([r[c] for r in rows]) for c in range(8)]
    k0, k1, p0, p1, idx0, idx1, sim, head = cat
    keep = _mutual_on_candidates(k0, k1, sim)
    order = np.flatnonzero(keep)
    order = order[np.argsort(-sim[order], kind="stable")]
    return Matches(
        p0[order],
        p1[order],
        idx0[order],
        idx1[order],
        np.sqrt(np.clip(2 - 2 * sim[order], 0, None)).astype(np.float32),
        head[order].astype(np.int64),
    )


def _pixel_keys(xy: np.ndarray) -> np.ndarray:
    r = np.round(np.asarray(xy, np.float64)).astype(np.int64)
    return r[:, 0] * 1_000_003 + r[:, 1]
