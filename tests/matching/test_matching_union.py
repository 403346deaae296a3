"""The 'union' ensemble rule: matches from either head, a mutual check over heads and views."""

from __future__ import annotations

import numpy as np
import pytest

from rord.errors import RordError
from rord.matching import match_heads
from rord.matching.union import _mutual_on_candidates
from rord.pipelines.matchers.specs import load_pair_matcher, split_spec
from rord.types import Features


def _unit(x: np.ndarray) -> np.ndarray:
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def _two_heads(seed: int = 0, n: int = 40):
    """Shared keypoints; head 'a' describes points 0–19 well (the rest is noise), head 'b' 20–39."""
    rng = np.random.default_rng(seed)
    kp0 = np.c_[rng.uniform(0, 300, (n, 2)), np.ones(n)]
    perm = rng.permutation(n)  # image 1 lists the same points in another order
    kp1 = kp0[perm] + [5.0, -3.0, 0.0]
    inv = np.argsort(perm)  # point i of image 0 is point inv[i] of image 1
    f0, f1 = {}, {}
    for h, good in (("a", slice(0, 20)), ("b", slice(20, 40))):
        d0 = rng.normal(size=(n, 32))
        d1 = rng.normal(size=(n, 32))  # unrelated, except for the head's good points
        d1[inv[good]] = d0[good] + 0.05 * rng.normal(size=(20, 32))
        f0[h] = Features(kp0, np.ones(n), _unit(d0), (320, 320))
        f1[h] = Features(kp1, np.ones(n), _unit(d1), (320, 320))
    return f0, f1, inv


@pytest.mark.parametrize("mode", ["max", "heads"])
def test_union_keeps_matches_that_only_one_head_finds(mode):
    f0, f1, inv = _two_heads()
    conf = {"rule": "union", "union": {"mode": mode, "ratio": 0.9}}
    m = match_heads(f0, f1, conf)
    good = {(i, int(inv[i])) for i in range(40)}
    found = set(zip(m.idx0.tolist(), m.idx1.tolist()))
    assert found >= good, good - found
    assert len(found - good) <= 2  # noise descriptors rarely pass the ratio test and the MNN
    assert set(m.head[np.isin(m.idx0, np.arange(20))].tolist()) == {0}
    assert set(m.head[np.isin(m.idx0, np.arange(20, 40))].tolist()) == {1}
    np.testing.assert_allclose(m.pts1 - m.pts0, np.tile([5.0, -3.0], (len(m), 1)), atol=1e-4)
    assert m.info["ensemble_rule"] == f"union-{mode}"
    # both-must-agree finds (almost) none of them
    assert len(match_heads(f0, f1, {"rule": "consensus"})) <= 2


def test_mutual_check_on_candidates_by_hand():
    i0 = np.array([0, 0, 1, 2, 2, 3])
    i1 = np.array([5, 6, 6, 7, 7, 8])
    sim = np.array([0.9, 0.8, 0.95, 0.7, 0.7, 0.6])
    # (0,5) best of 0 and of 5; (0,6) loses to (0,5); (1,6) best of 1 and 6; (2,7) twice: once
    keep = _mutual_on_candidates(i0, i1, sim)
    assert keep.tolist() == [True, False, True, True, False, True]
    assert _mutual_on_candidates(np.zeros(0), np.zeros(0), np.zeros(0)).tolist() == []


def test_union_with_the_bundled_model_on_a_rotated_photo():
    from skimage import data

    from rord.geometry.homography import rotation_homography, warp_points

    img = np.ascontiguousarray(data.astronaut())
    H, size = rotation_homography(100.0, 512, 512)
    import cv2

    turned = cv2.warpPerspective(img, H, size)
    out = {}
    for spec in ("rord-ce:consensus", "rord-ce:union", "rord-ce:union,mode=heads"):
        m = load_pair_matcher(spec, {"device": "cpu", "max_keypoints": 1024})
        res = m.match(img, turned)
        err = np.linalg.norm(warp_points(H, res.pts0) - res.pts1, axis=1)
        out[spec] = (len(res), float(np.mean(err <= 3)))
    assert out["rord-ce:union"][0] > out["rord-ce:consensus"][0], out
    assert out["rord-ce:union,mode=heads"][0] > out["rord-ce:consensus"][0], out
    for spec, (_, prec) in out.items():
        assert prec > 0.85, (spec, out)


def test_union_options_reach_the_union_rule():
    m = load_pair_matcher("rord-ce:union,ratio=0.9,mode=heads,keep_fraction=0.7")
    want = {"rule": "union", "union": {"ratio": 0.9, "mode": "heads"}, "keep_fraction": 0.7}
    assert _sub(m.match_conf, want) == want  # the resolved conf (ENSEMBLE_CONF's keys, all)
    assert m.match_conf["ratio"] is None  # the union rule's ratio, not the ensemble's
    want = {"rule": "distance", "ratio": 0.8}
    assert _sub(load_pair_matcher("rord-ce:distance,ratio=0.8").match_conf, want) == want
    with pytest.raises(RordError, match="unknown option 'nope'"):
        load_pair_matcher("rord-ce:union,nope=1")
    with pytest.raises(RordError, match="key=value"):
        load_pair_matcher("rord-ce:union,heads")


def test_spec_lists_keep_their_commas():
    assert split_spec("rord-ce:union,x.scale_views=[2,4],mode=heads") == [
        "rord-ce:union",
        "x.scale_views=[2,4]",
        "mode=heads",
    ]


def test_subsample_vote_with_recheck_picks_the_full_votes_pairing():
    """vote_keypoints ranks the view pairings / 90° shifts on a subsample; its best 3 are counted
    again on all points, so the pairing (and then the matches) equal the full vote's."""
    import cv2
    from skimage import data

    from rord.geometry.homography import rotation_homography, warp_points

    img = np.ascontiguousarray(data.astronaut())
    H, size = rotation_homography(200.0, 512, 512)
    turned = cv2.warpPerspective(img, H, size)
    spec = "rord-ce-union,vote_enough=null"  # the full vote on every candidate
    full = load_pair_matcher(spec, {"device": "cpu", "max_keypoints": 1024})
    f0, f1 = full.extract(img), full.extract(turned)
    ref = full.match_features(f0, f1)
    fast = load_pair_matcher("rord-ce-union,vote_keypoints=128,vote_head=rord", {"device": "cpu"})
    res = fast.match_features(f0, f1)
    assert res.info["orientation_step_deg"] == ref.info["orientation_step_deg"]
    o = ref.info["orientation_step_deg"]["rord"]  # a multiple of 45° near the turn (either sign)
    assert min(abs((o - s * 200 + 180) % 360 - 180) for s in (1, -1)) <= 45, o
    err = np.linalg.norm(warp_points(H, res.pts0) - res.pts1, axis=1)
    assert len(res) > 100 and np.mean(err <= 3) > 0.8
    assert abs(len(res) - len(ref)) <= 0.1 * len(ref)  # vote_head: both heads at one pairing


def test_plain_pairing_decides_clear_pairs_as_the_full_vote():
    """vote_enough: the plain pairing's 4 shifts alone decide a clear pair (1 product per shift
    instead of 28); its shift and matches equal the full vote's, and a pair that needs a view
    (a 45° turn) still gets the full vote."""
    import cv2
    from skimage import data

    from rord.geometry.homography import rotation_homography

    img = np.ascontiguousarray(data.astronaut())
    m_full = load_pair_matcher("rord-ce-union,vote_enough=null", {"device": "cpu"})
    m_fast = load_pair_matcher("rord-ce-union,vote_enough=100", {"device": "cpu"})
    f0 = m_full.extract(img)
    for angle in (180.0, 45.0):
        H, size = rotation_homography(angle, 512, 512)
        f1 = m_full.extract(cv2.warpPerspective(img, H, size))
        ref, res = m_full.match_features(f0, f1), m_fast.match_features(f0, f1)
        assert res.info["orientation_step_deg"] == ref.info["orientation_step_deg"], angle
        np.testing.assert_array_equal(res.idx0, ref.idx0)
        assert len(res) > 100


def _sub(conf: dict, keys: dict) -> dict:
    """``conf`` restricted to the keys of ``keys`` (nested dicts too)."""
    return {k: _sub(conf[k], v) if isinstance(v, dict) else conf[k] for k, v in keys.items()}
