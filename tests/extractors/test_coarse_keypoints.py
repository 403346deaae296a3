"""Coarse keypoints: DoG keypoints found and described on the image at half size, mapped back to
the original's pixels (``coarse_share``, rord+lightglue's features)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from rord.errors import RordError
from rord.extractors.registry import build_extractor


def _extractor(**options):
    conf = {"kind": "bundled", "network": "sfm", "heads": ["vanilla"], "detector": "dog"}
    return build_extractor(conf | {"views": [], "device": "cpu", **options}, label="test")


def test_coarse_keypoints_land_where_the_half_image_has_them(real_photo):
    """On a 2× upscale J of a photo I, the coarse keypoints are found on J at half size (≈ I):
    mapped back to J's pixels they sit at 2× I's own DoG keypoints, with I's descriptors."""
    img = real_photo
    big = cv2.resize(img, None, fx=2, fy=2, interpolation=cv2.INTER_CUBIC)
    h, w = big.shape[:2]
    plain = _extractor(max_keypoints=1024, max_edge=2000, max_sum_edges=4000)
    coarse = _extractor(max_keypoints=1024, coarse_share=0.5, max_edge=2000, max_sum_edges=4000)
    ref = plain.extract(img)["vanilla"]
    fb = coarse.extract(big)["vanilla"]
    n_fine = len(plain.extract(big)["vanilla"])
    extra = fb.keypoints[n_fine:]
    assert 300 <= len(extra) <= 512 and fb.image_size == (w, h)
    # where the half-size image has them: 2× (I's keypoints + ½) − ½ in J's pixel-centre convention
    expect = 2 * (ref.xy + 0.5) - 0.5
    d = np.linalg.norm(extra[:, None, :2] - expect[None], axis=2)
    near = d.min(1)
    assert np.mean(near < 1.5) > 0.8, np.percentile(near, [50, 80])
    # measured 0.06 px; mapping back without the pixel-centre convention (2·x) gives 0.71
    assert np.median(near) < 0.25, np.median(near)
    assert np.all(extra[:, 2] > 0)
    nn = d.argmin(1)[near < 1.5]
    cos = np.sum(fb.descriptors[n_fine:][near < 1.5] * ref.descriptors[nn], axis=1)
    assert np.median(cos) > 0.9


def test_coarse_keypoints_need_dog():
    with pytest.raises(RordError, match="DoG"):
        _extractor(detector="d2", coarse_share=0.5)
