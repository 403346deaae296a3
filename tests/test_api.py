"""The Python API: cached models, ``rord.Extractor`` / ``rord.Matcher`` / ``rord.verify`` /
``rord.match_pair`` (numpy or tensors), and the module's docstring examples."""

from __future__ import annotations

import os

import numpy as np
import pytest
import torch

import rord
from rord import api
from rord import presets as cache
from rord.errors import RordError
from rord.testing.pairs import rotated_pair


@pytest.fixture()
def fresh_cache():
    cache.clear_model_cache()
    yield
    cache.clear_model_cache()


@pytest.fixture(scope="module")
def pair(real_photo):
    rotated, _ = rotated_pair(real_photo, 120.0)
    return real_photo, rotated


def test_cache_returns_the_same_model_and_match_images_loads_once(fresh_cache, monkeypatch, pair):
    loads = []
    real = cache.load_model
    counted = lambda *a: loads.append(a) or real(*a)  # noqa: E731
    monkeypatch.setattr(cache, "load_model", counted)
    monkeypatch.setattr(api, "load_model", counted)
    a = cache.cached_model("sift", None, {"max_keypoints": 500})
    assert cache.cached_model("sift", None, {"max_keypoints": 500}) is a
    assert cache.cached_model("sift", [], {"max_keypoints": 500}) is a  # no weights = []
    b = cache.cached_model("sift", None, {"max_keypoints": 400})
    assert b is not a and len(loads) == 2
    # the Extractor and match_images take their named models from the cache
    assert rord.Extractor("sift", max_keypoints=500).model is a
    img0, img1 = pair
    r1 = rord.match_pair(img0, img1, "sift", extract_conf={"max_keypoints": 500})
    r2 = rord.match_pair(img0, img1, "sift", extract_conf={"max_keypoints": 500})
    assert len(loads) == 2  # no reload
    assert np.array_equal(r1["matches"].pts0, r2["matches"].pts0)
    rord.match_pair(img0, img1, "sift")
    assert len(loads) == 3 and loads[-1][0] == "sift"
    assert rord.Extractor("sift", max_keypoints=500, cache=False).model is not a
    assert len(loads) == 4


def test_cache_is_least_recently_used(fresh_cache, monkeypatch):
    monkeypatch.setattr(cache, "MODEL_CACHE_SIZE", 2)
    a = cache.cached_model("sift", None, {"max_keypoints": 100})
    b = cache.cached_model("sift", None, {"max_keypoints": 200})
    assert cache.cached_model("sift", None, {"max_keypoints": 100}) is a  # a is now the newest
    cache.cached_model("sift", None, {"max_keypoints": 300})  # evicts b
    assert cache.cached_model("sift", None, {"max_keypoints": 100}) is a
    assert cache.cached_model("sift", None, {"max_keypoints": 200}) is not b


def test_weights_file_changes_reload(fresh_cache, tmp_path):
    from rord.presets import bundled_file

    w = tmp_path / "w.safetensors"
    w.write_bytes(bundled_file("rord").read_bytes())
    a = cache.cached_model("rord", [str(w)])
    assert cache.cached_model("rord", [str(w)]) is a
    st = w.stat()  # rewritten: a new modification time
    os.utime(w, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    assert cache.cached_model("rord", [str(w)]) is not a


def test_object_api_gives_the_matches_of_match_images(fresh_cache, pair):
    img0, img1 = pair
    extractor = rord.Extractor("rord-ce")
    matcher = rord.Matcher()
    f0, f1 = extractor.extract(img0), extractor(img1)
    # one keypoint set per image: the four heads describe the same (or a subset of the) points
    assert set(f0["heads"]) == {"vanilla", "rord", "vanilla@45", "rord@45"}
    n = len(f0["keypoints"])
    assert f0["descriptors"].shape[0] == n == len(f0["scores"]) and n > 300
    for h in f0["heads"].values():
        np.testing.assert_array_equal(f0["keypoints"][h["index"]], h["keypoints"])
    assert list(f0["image_size"]) == [img0.shape[1], img0.shape[0]]
    raw = matcher({"image0": f0, "image1": f1})
    geo = rord.verify(raw, f0, f1, geometry="homography")
    res = rord.match_pair(img0, img1, extractor.model, geometry="homography")
    m = res["matches"]
    assert raw["num_matches"] == len(m) and geo["num_inliers"] == m.num_inliers > 100
    np.testing.assert_array_equal(raw["pts0"][geo["inliers"]], m.pts0[m.inliers])
    np.testing.assert_array_equal(raw["pts1"][geo["inliers"]], m.pts1[m.inliers])
    np.testing.assert_allclose(geo["geometry_model"], m.geometry_model)
    # the points from the features and the index form verify the same
    by_index = rord.verify({"matches": raw["matches"]}, f0, f1, geometry="homography")
    np.testing.assert_array_equal(by_index["inliers"], geo["inliers"])
    # the Matcher keeps every match (no RANSAC inside): verification is rord.verify's alone
    keep = geo["inliers"]
    out = {k: raw[k][keep] for k in ("matches", "pts0", "pts1")}
    m0 = raw["matches0"]
    assert len(raw["matches"]) == raw["num_matches"] > geo["num_inliers"]
    # index form: matches (K×2) and matches0 point into the keypoints
    np.testing.assert_array_equal(f0["keypoints"][out["matches"][:, 0]], out["pts0"])
    np.testing.assert_array_equal(f1["keypoints"][out["matches"][:, 1]], out["pts1"])
    assert m0.shape == (n,) and (m0 >= 0).sum() == len(np.unique(raw["matches"][:, 0]))
    i = np.flatnonzero(m0 >= 0)
    assert np.isin(np.stack([i, m0[i]], 1).view("i8,i8"), raw["matches"].view("i8,i8")).all()
    assert ((raw["matching_scores0"] > 0) == (m0 >= 0)).all()
    # fundamental and (with intrinsics) essential verification of the same matches
    fund = rord.verify(raw, f0, f1, geometry="fundamental")
    assert fund["geometry_model"].shape == (3, 3) and fund["num_inliers"] > 100
    K = np.array([[500.0, 0, img0.shape[1] / 2], [0, 500.0, img0.shape[0] / 2], [0, 0, 1]])
    ess = rord.verify(raw, f0, f1, geometry="essential", K0=K, K1=K)
    assert ess["R"].shape == (3, 3) and ess["inliers"].shape == (raw["num_matches"],)


def test_tensors_in_tensors_out(fresh_cache, pair):
    img0, img1 = pair
    extractor = rord.Extractor("rord-ce")
    ref0 = extractor(img0)
    t0 = torch.from_numpy(img0).permute(2, 0, 1).float() / 255  # C×H×W in [0, 1], kornia style
    f0 = extractor(t0)
    assert isinstance(f0["keypoints"], torch.Tensor) and f0["keypoints"].dtype == torch.float32
    assert isinstance(f0["heads"]["rord"]["descriptors"], torch.Tensor)
    np.testing.assert_array_equal(f0["keypoints"].numpy(), ref0["keypoints"])
    np.testing.assert_array_equal(f0["descriptors"].numpy(), ref0["descriptors"])
    batch = torch.stack([t0, t0])  # B×C×H×W: one dict per image
    fb = extractor(batch)
    assert isinstance(fb, list) and len(fb) == 2
    np.testing.assert_array_equal(fb[1]["keypoints"].numpy(), ref0["keypoints"])
    gray = extractor(torch.from_numpy(img0.mean(2).astype(np.float32) / 255))  # H×W
    assert isinstance(gray["keypoints"], torch.Tensor) and len(gray["keypoints"]) > 100
    f1 = extractor(torch.from_numpy(img1).permute(2, 0, 1)[None].float() / 255)[0]
    out = rord.Matcher()({"image0": f0, "image1": f1})
    ref = rord.Matcher()({"image0": ref0, "image1": extractor(img1)})
    assert isinstance(out["matches0"], torch.Tensor) and isinstance(out["pts0"], torch.Tensor)
    np.testing.assert_array_equal(out["matches"].numpy(), ref["matches"])
    np.testing.assert_array_equal(out["matches0"].numpy(), ref["matches0"])
    geo = rord.verify(out, f0, f1)  # tensors in, tensors out
    assert isinstance(geo["inliers"], torch.Tensor)
    np.testing.assert_array_equal(geo["inliers"].numpy(), rord.verify(ref)["inliers"])


def test_matcher_takes_lightglue_style_dicts(fresh_cache, pair):
    """Batched keypoints / descriptors of one head, as LightGlue's extractors return them."""
    img0, img1 = pair
    extractor = rord.Extractor("sift", max_keypoints=1000)
    f0, f1 = extractor(img0), extractor(img1)
    lg = [
        {"keypoints": torch.from_numpy(f["keypoints"])[None], "descriptors": torch.from_numpy(f["descriptors"])[None]}
        for f in (f0, f1)
    ]  # fmt: skip
    out = rord.Matcher()({"image0": lg[0], "image1": lg[1]})
    ref = rord.Matcher()({"image0": f0, "image1": f1})
    np.testing.assert_array_equal(out["matches"].numpy(), ref["matches"])
    assert rord.verify(ref)["num_inliers"] > 50
    # rord's own {head: Features} works too
    feats = [extractor.features(img) for img in (img0, img1)]
    both = {"image0": feats[0], "image1": feats[1]}
    np.testing.assert_array_equal(rord.Matcher()(both)["matches"], ref["matches"])


def test_bad_inputs_are_one_line_errors(fresh_cache):
    extractor = rord.Extractor("sift")
    for bad in ([[1, 2]], torch.zeros(1, 1, 3, 64, 64), torch.zeros(2, 5, 64, 64)):
        with pytest.raises(RordError):
            extractor(bad)
    with pytest.raises(RordError, match="geometry"):
        rord.verify({"pts0": np.zeros((9, 2)), "pts1": np.zeros((9, 2))}, geometry="affine")
    with pytest.raises(RordError, match="geometry"):
        rord.match_pair(np.zeros((9, 9)), np.zeros((9, 9)), "sift", geometry="affine")
    with pytest.raises(RordError, match="keep-fraction"):
        rord.Matcher(conf={"keep_fraction": 0})
    with pytest.raises(RordError, match="unknown model"):
        rord.Matcher("no-such-preset")
    with pytest.raises(RordError, match="image0"):
        rord.Matcher()(extractor(np.zeros((64, 64), np.uint8)))
    with pytest.raises(RordError, match="keypoints"):
        bad = {"descriptors": np.zeros((3, 8))}
        rord.Matcher()({"image0": bad, "image1": bad})
    with pytest.raises(RordError):
        rord.Extractor(extractor.model, max_keypoints=10)


def test_matcher_takes_the_rule_of_the_model_the_features_name(fresh_cache, pair):
    """Extractor() + Matcher() give the default model's matches (its union rule), and
    Extractor("rord-ce") + Matcher() rord-ce's (consensus), as match_pair does."""
    img0, img1 = pair
    for name in (rord.DEFAULT_MODEL, "rord-ce"):
        ex = rord.Extractor(name)
        f0, f1 = ex(img0), ex(img1)
        assert f0["preset"] == name
        out = rord.Matcher()({"image0": f0, "image1": f1})
        m = rord.match_pair(img0, img1, name, geometry="none")["matches"]
        assert out["num_matches"] == len(m) > 100
        np.testing.assert_array_equal(out["pts0"], m.pts0)


def test_docstring_examples_run():
    """The examples in ``rord.api``'s docstrings (doctest: SIFT on a tiny array, no download)."""
    import doctest

    res = doctest.testmod(api, optionflags=doctest.NORMALIZE_WHITESPACE)
    assert res.attempted >= 6 and res.failed == 0


def test_public_names():
    public = ("Extractor", "Matcher", "verify", "match_pair", "match_upright", "list_presets")
    for name in (*public, "orient_collection", "read_orientation"):
        assert callable(getattr(rord, name)), name
    assert rord.list_models is rord.list_presets and rord.DEFAULT_MODEL == "rord-ce-union-sfm"
    assert rord.read_image and issubclass(rord.RordError, Exception)
