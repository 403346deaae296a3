"""Scale views: the DoG keypoints described again at half resolution recover a 2× zoom."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from rord.errors import RordError
from rord.geometry.homography import rotation_homography, warp_points
from rord.matching.sets import view_angle
from rord.pipelines.matchers.specs import load_pair_matcher


def _zoomed_out(angle: float = 0.0):
    """scikit-image's astronaut and a copy shrunk by 2 (area-averaged) and turned by ``angle``."""
    from skimage import data

    img = np.ascontiguousarray(data.astronaut())
    small = cv2.resize(img, (256, 256), interpolation=cv2.INTER_AREA)
    R, size = rotation_homography(angle, 256, 256)
    out = cv2.warpPerspective(small, R, size)
    S = np.array([[0.5, 0, -0.25], [0, 0.5, -0.25], [0, 0, 1.0]])  # pixel-centre convention
    return img, out, R @ S


@pytest.mark.parametrize("angle", [0.0, 150.0])
def test_scale_views_recover_a_2x_zoom(angle):
    img, small, H = _zoomed_out(angle)
    out = {}
    for spec in ("rord-ce:union", "rord-ce-union"):
        m = load_pair_matcher(spec, {"device": "cpu", "max_keypoints": 1024})
        res = m.match(img, small)
        err = np.linalg.norm(warp_points(H, res.pts0) - res.pts1, axis=1)
        out[spec] = (int(np.sum(err <= 3)), float(np.mean(err <= 3)) if len(res) else 0.0)
    plain, scaled = out["rord-ce:union"], out["rord-ce-union"]
    assert scaled[1] > 0.8 and scaled[0] > 100 and scaled[0] > 2 * plain[0], out


def test_scale_view_sets_share_the_upright_keypoints():
    img, _, _ = _zoomed_out()
    f = load_pair_matcher("rord-ce-union", {"device": "cpu", "max_keypoints": 512}).extract(img)
    assert set(f) == {
        "vanilla", "rord", "vanilla@45", "rord@45",
        "vanilla@s2", "rord@s2", "vanilla@45s2", "rord@45s2",
    }  # fmt: skip
    np.testing.assert_array_equal(f["rord@s2"].keypoints, f["rord"].keypoints)
    assert not np.allclose(f["rord@s2"].descriptors, f["rord"].descriptors)
    assert len(f["rord@45s2"]) <= len(f["rord"])
    assert [view_angle(n) for n in ("rord", "rord@s2", "rord@45", "rord@45s2")] == [0, 0, 45, 45]
    plain = load_pair_matcher("rord-ce", {"device": "cpu", "max_keypoints": 512})
    assert set(plain.extract(img)) == {"vanilla", "rord", "vanilla@45", "rord@45"}


def test_scale_views_need_dog():
    with pytest.raises(RordError, match="DoG"):
        load_pair_matcher("rord-ce-d2,x.scale_views=[2]", {"device": "cpu"})
