"""Guided matching: epipolar distances by hand, and a second pass that keeps correct matches."""

from __future__ import annotations

import numpy as np
import pytest

from rord.pipelines.matchers.guided import epipolar_distances
from rord.pipelines.matchers.specs import load_pair_matcher


def test_epipolar_distances_by_hand():
    # pure sideways translation: epipolar lines are the image rows (F = [t]x with t = x axis)
    F = np.array([[0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])
    d = epipolar_distances(
        F, np.array([[10.0, 5.0], [3.0, 0.0]]), np.array([[50.0, 5.0], [7, 8.0]])
    )
    np.testing.assert_allclose(d, [[0.0, 3.0], [5.0, 8.0]], atol=1e-12)


def test_guided_matching_on_a_turned_photo():
    import cv2
    from skimage import data

    from rord.geometry.homography import rotation_homography, warp_points

    img = np.ascontiguousarray(data.astronaut())
    H, size = rotation_homography(30.0, 512, 512)
    turned = cv2.warpPerspective(img, H, size)
    first = load_pair_matcher("rord-ce:union", {"device": "cpu", "max_keypoints": 1024})
    guided = load_pair_matcher(
        "guided:rord-ce:union,g.band=2", {"device": "cpu", "max_keypoints": 1024}
    )
    assert guided.name == "guided:rord-ce:union,g.band=2" and guided.conf["band"] == 2
    f0, f1 = first.extract(img), first.extract(turned)
    a, b = first.match_features(f0, f1), guided.match_features(f0, f1)
    assert b.info["guided"] is True and b.info["first_matches"] == len(a)
    ok = [np.linalg.norm(warp_points(H, m.pts0) - m.pts1, axis=1) <= 3 for m in (a, b)]
    assert ok[1].sum() >= ok[0].sum() and ok[1].mean() > 0.85, (ok[0].sum(), ok[1].sum())


def test_guided_falls_back_without_a_model():
    from rord.types import Features

    m = load_pair_matcher("guided:sift")
    z = {"sift": Features(np.zeros((0, 3)), np.zeros(0), np.zeros((0, 128)), (32, 32))}
    out = m.match_features(z, z)
    assert len(out) == 0 and out.info["guided"] is False
    with pytest.raises(Exception, match="unknown option"):
        load_pair_matcher("guided:rord-ce:union,g.nope=1")
