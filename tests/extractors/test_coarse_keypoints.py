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


def test_coarse_keypoints_let_rord_lightglue_match_a_zoom(real_photo, offline):
    """A photo against itself shrunk 2.5×: with coarse keypoints (the shipped default) nearly
    every match is right; on one scale a third are wrong (measured: 194 of 196 against 110 of
    164 within 3 px)."""
    from rord.pipelines.matchers import glue as lg
    from rord.pipelines.matchers.specs import load_pair_matcher

    why = lg.missing_requirement()
    if why:
        pytest.skip(f"LightGlue not available: {why}")
    h, w = real_photo.shape[:2]
    sw, sh = round(w / 2.5), round(h / 2.5)
    small = cv2.resize(real_photo, (sw, sh), interpolation=cv2.INTER_AREA)
    out = {}
    for share in (None, 0.0):
        m = load_pair_matcher("rord+lightglue", {"max_keypoints": 1024, "coarse_share": share})
        r = m.match(real_photo, small)
        truth = (r.pts0 + 0.5) * np.array([sw / w, sh / h]) - 0.5
        ok = np.linalg.norm(truth - r.pts1, axis=1) <= 3
        out[share] = (int(ok.sum()), float(ok.mean()))
    coarse, one_scale = out[None], out[0.0]
    assert coarse[1] > 0.95 and coarse[0] > 150, out
    assert coarse[0] > 1.4 * one_scale[0] and one_scale[1] < 0.85, out


def test_coarse_keypoints_need_dog():
    with pytest.raises(RordError, match="DoG"):
        _extractor(detector="d2", coarse_share=0.5)
