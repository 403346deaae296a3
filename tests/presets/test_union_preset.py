"""The benchmarks' preset ``rord-ce-union`` (benchmarks/presets.json; union rule, per-head pooling, locality vote, scale views
[2] upright + 45°): the same configuration in every entry point, and store matching that gives
the matches of two-image matching."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest

import rord
from rord.cli import main
from rord.extractors.scale_views import ScaleViews
from rord.io.h5store import read_matches
from rord.pipelines.matchers.specs import load_pair_matcher
from rord.presets import load_model, matcher_conf
from tests.conftest import FREIBURG

PRESET = "rord-ce-union"
FRAMES = sorted(FREIBURG.glob("*.png"))
GRAFFITI = FREIBURG.parent / "hpatches" / "v_graffiti"
SETS = ["vanilla", "rord", "vanilla@45", "rord@45", "vanilla@s2", "rord@s2"]
SETS += ["vanilla@45s2", "rord@45s2"]
UNION = {"rule": "union", "union": {"mode": "heads", "vote": "locality", "vote_head": "rord"}}


def test_preset_configuration():
    ex = load_model(PRESET, conf={"device": "cpu"})
    assert isinstance(ex, ScaleViews) and ex.factors == [2.0] and ex.turns == [45]
    assert ex.heads == SETS
    assert _sub(matcher_conf(PRESET), UNION) == UNION
    half = matcher_conf(PRESET, {"keep_fraction": 0.5})
    assert _sub(half, UNION) == UNION and half["keep_fraction"] == 0.5
    # a rule given by the user wins; the plain ensemble keeps picking by the data ('auto')
    assert matcher_conf(PRESET, {"rule": "consensus"})["rule"] == "consensus"
    assert matcher_conf("rord-ce")["rule"] == "auto"
    # the pair-matcher spec of the same configuration, and options on top of the preset
    assert _sub(load_pair_matcher(PRESET).match_conf, UNION) == UNION
    m = load_pair_matcher(f"{PRESET},ratio=0.9,vote=count")
    want = {
        "rule": "union",
        "union": {"mode": "heads", "vote": "count", "vote_head": "rord", "ratio": 0.9},
    }
    assert _sub(m.match_conf, want) == want
    assert rord.Matcher(PRESET).conf["rule"] == "union"
    assert rord.Matcher(PRESET).conf["union"]["mode"] == "heads"


def _sub(conf: dict, keys: dict) -> dict:
    """``conf`` restricted to the keys of ``keys`` (nested dicts too)."""
    return {k: _sub(conf[k], v) if isinstance(v, dict) else conf[k] for k, v in keys.items()}


def _nearest(kp: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """Index in ``ref`` of each point of ``kp`` (the same points, maybe in float32)."""
    d = np.linalg.norm(kp[:, None, :2] - ref[None, :, :2], axis=2)
    assert d.min(1).max() < 1e-2
    return d.argmin(1)


def _two_image_pairs(path, k0: np.ndarray, k1: np.ndarray) -> set:
    """The matches of ``rord match A B --json`` as pairs of indices into the stored keypoints."""
    res = json.loads(path.read_text())
    j0 = _nearest(np.array(res["image0"]["keypoints"]), k0)
    j1 = _nearest(np.array(res["image1"]["keypoints"]), k1)
    return {(int(j0[i]), int(j1[j])) for i, j in np.array(res["matches"]).reshape(-1, 2)}


@pytest.mark.parametrize(
    "pair",
    [(FRAMES[0], FRAMES[2]), (GRAFFITI / "1.ppm", GRAFFITI / "2.jpg")],
    ids=["tum", "v_graffiti"],
)
def test_store_matching_gives_the_two_image_matches(tmp_path, capsys, pair):
    a, b = pair
    js = tmp_path / "m.json"
    argv = ["match", str(a), str(b), "--model", PRESET, "--geometry", "none"]
    assert main([*argv, "--json", str(js)]) == 0
    imgs = tmp_path / "imgs"
    imgs.mkdir()
    for p in pair:
        (imgs / p.name).write_bytes(p.read_bytes())
    out = tmp_path / "o"
    argv = ["match-folder", "--images", str(imgs), "--out", str(out), "--model", PRESET]
    assert main([*argv, "--geometry", "none"]) == 0
    capsys.readouterr()
    with h5py.File(out / "features.h5", "r") as f:
        assert list(f.attrs["heads"]) == SETS  # every view's descriptors, per stored keypoint
        assert all(f"descriptors.{s}" in f[a.name] for s in SETS[1:])
        k0, k1 = f[a.name]["keypoints"][()], f[b.name]["keypoints"][()]
    two = _two_image_pairs(js, k0, k1)
    k, _ = read_matches(out / "matches.h5", a.name, b.name)
    stored = {(int(i), int(j)) for i, j in k}
    assert len(two) > 100
    assert stored == two
    # the API with the model named gives them too
    ex = rord.Extractor(PRESET)
    res = rord.Matcher(PRESET)(
        {"image0": ex.extract(rord.read_image(a)), "image1": ex.extract(rord.read_image(b))}
    )
    assert res["num_matches"] >= len(two)  # before the one-match-per-keypoint step


def test_an_extractor_object_matches_with_its_models_rule():
    """match_images(load_model(NAME)) uses NAME's ensemble rule, as match_images(NAME) does."""
    from rord.io.images import read_image
    from rord.pipelines.pair import match_images
    from rord.presets import load_model as load

    a, b = read_image(FRAMES[0]), read_image(FRAMES[2])
    by_name = match_images(a, b, PRESET, geometry="none")["matches"]
    by_object = match_images(a, b, load(PRESET), geometry="none")["matches"]
    assert by_object.info["ensemble_rule"] == by_name.info["ensemble_rule"] == "union-heads"
    np.testing.assert_array_equal(by_object.idx0, by_name.idx0)
    plain = match_images(a, b, load("rord-ce"), geometry="none")["matches"]
    assert plain.info["ensemble_rule"] == "consensus"
