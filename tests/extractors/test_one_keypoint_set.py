"""One keypoint set per image in every file (issue 14, item 3): `.npz`, features.h5, matches.h5
and `rord match --json` index the same distinct keypoints, hloc-readable; --max-keypoints caps
the points of an image."""

from __future__ import annotations

import json
import re

import h5py
import numpy as np
import pytest

from rord.cli import main
from rord.io.features import load_heads, load_npz, load_points, save_npz
from rord.io.h5store import FeatureStore, read_matches
from rord.io.images import read_image
from rord.matching import match_heads
from rord.presets import DEFAULT_MODEL, load_model, matcher_conf
from rord.types import Features, PointSet, point_matches
from tests.conftest import FREIBURG

FRAMES = sorted(FREIBURG.glob("*.png"))


def distinct(xy: np.ndarray) -> int:
    return len(np.unique(np.asarray(xy), axis=0))


@pytest.fixture(scope="module")
def default_model():
    return load_model(DEFAULT_MODEL)


def test_point_set_round_trip_and_match_indices(default_model):
    f = default_model.extract(read_image(FRAMES[0]))
    g = default_model.extract(read_image(FRAMES[1]))
    assert list(f) == [
        "vanilla", "rord", "vanilla@45", "rord@45",
        "vanilla@s2", "rord@s2", "vanilla@45s2", "rord@45s2",
    ]  # fmt: skip
    ps, pg = PointSet.from_heads(f), PointSet.from_heads(g)
    assert len(ps) == len(f["vanilla"]) == distinct(ps.keypoints[:, :2])  # the DoG points, once
    assert sum(len(v) for v in f.values()) > 3 * len(ps)
    back = ps.to_heads()
    for h in f:
        np.testing.assert_array_equal(back[h].keypoints, f[h].keypoints)
        np.testing.assert_array_equal(back[h].descriptors, f[h].descriptors)
        assert back[h].group == f[h].group
    assert len(ps.index["rord@45"]) < len(ps)  # the cropped 45° view misses the corners
    m = match_heads(f, g, {"rule": "distance"})  # two heads may pair one point differently
    pm = point_matches(m, ps, pg)
    assert 0 < len(pm) <= len(m)
    assert len(np.unique(pm.idx0)) == len(np.unique(pm.idx1)) == len(pm)  # one-to-one
    np.testing.assert_array_equal(ps.keypoints[pm.idx0, :2], pm.pts0)
    np.testing.assert_array_equal(pg.keypoints[pm.idx1, :2], pm.pts1)


def test_repeated_rows_of_one_set_stay_separate_points():
    """SIFT gives one point several orientations: equal rows of one set are distinct keypoints."""
    kp = np.array([[10, 10, 2], [10, 10, 2], [30, 5, 1]], np.float32)
    desc = np.eye(3, 8, dtype=np.float32)
    f = Features(kp, np.ones(3), desc, (40, 40))
    ps = PointSet.from_heads({"a": f, "b": f})
    assert len(ps) == 3 and list(ps.index["b"]) == [0, 1, 2]
    np.testing.assert_array_equal(ps.to_heads()["b"].descriptors, desc)


def test_extract_writes_one_npz_with_one_keypoint_set(tmp_path, default_model, capsys):
    out = tmp_path / "f"
    assert main(["extract", str(FRAMES[0]), "--out", str(out)]) == 0
    assert [p.name for p in out.iterdir()] == [f"{FRAMES[0].stem}.npz"]  # no per-head files
    path = out / f"{FRAMES[0].stem}.npz"
    direct = default_model.extract(read_image(FRAMES[0]))
    with np.load(path) as z:  # D2-Net's reader
        kp, desc = z["keypoints"], z["descriptors"]
        assert kp.shape[1] == 3 and len(kp) == distinct(kp[:, :2]) == len(direct["vanilla"])
        assert desc.shape == (len(kp), 128) and z["scores"].shape == (len(kp),)
        assert {"index.rord@45", "descriptors.rord@45", "head_names"} <= set(z.files)
    heads = load_heads(path, "x")
    for h in direct:
        np.testing.assert_array_equal(heads[h].keypoints, direct[h].keypoints)
        np.testing.assert_array_equal(heads[h].descriptors, direct[h].descriptors)
    assert f"{len(kp)} keypoints per image" in capsys.readouterr().out


def test_legacy_concatenated_npz_is_still_read(tmp_path):
    kp = np.array([[1, 2, 1], [3, 4, 1], [1, 2, 1]], np.float32)
    np.savez(
        tmp_path / "old.npz",
        keypoints=kp,
        scores=np.ones(3, np.float32),
        descriptors=np.eye(3, 4, dtype=np.float32),
        head_index=np.array([0, 0, 1], np.int16),
        head_names=np.array(["a", "b"]),
        head_groups=np.array([1, 1], np.int32),
    )
    ps = load_points(tmp_path / "old.npz", "x")
    assert ps.names == ["a", "b"] and len(ps) == 2  # b's row is a's first point
    assert list(ps.index["b"]) == [0]
    np.testing.assert_array_equal(ps.descriptors["b"], np.eye(3, 4)[2:])


def test_single_set_npz_is_plain_d2net(tmp_path):
    f = Features(np.array([[1, 2, 1.5]]), np.ones(1), np.ones((1, 4)) / 2, (9, 9))
    save_npz(tmp_path / "a.npz", f)
    with np.load(tmp_path / "a.npz") as z:
        assert set(z.files) == {"keypoints", "scores", "descriptors", "image_size", "group"}
    np.testing.assert_array_equal(load_npz(tmp_path / "a.npz").keypoints, f.keypoints)


HLOC_READER = r"""
import json, sys
import h5py, numpy as np
feats, matches, a, b = sys.argv[1:]
with h5py.File(feats, "r") as f:
    kp0, kp1 = f[a]["keypoints"][()], f[b]["keypoints"][()]
    d0, s0 = f[a]["descriptors"][()], f[a]["scores"][()]
with h5py.File(matches, "r") as f:
    m0 = f["/".join((a, b))]["matches0"][()]
i = np.flatnonzero(m0 >= 0)
print(json.dumps({"n0": len(kp0), "distinct0": len(np.unique(kp0, axis=0)), "d0": list(d0.shape),
                  "s0": list(s0.shape), "m0": len(m0), "pts0": kp0[i].tolist(),
                  "pts1": kp1[m0[i]].tolist()}))
"""


def test_default_model_store_indexes_one_keypoint_set(tmp_path, default_model):
    import subprocess
    import sys

    imgs = tmp_path / "imgs"
    imgs.mkdir()
    for p in FRAMES[:2]:
        (imgs / p.name).write_bytes(p.read_bytes())
    out = tmp_path / "o"
    argv = ["match-folder", "--images", str(imgs), "--out", str(out), "--geometry", "none"]
    assert main(argv) == 0
    a, b = FRAMES[0].name, FRAMES[1].name
    r = subprocess.run(
        [
            sys.executable,
            "-c",
            HLOC_READER,
            str(out / "features.h5"),
            str(out / "matches.h5"),
            a,
            b,
        ],
        capture_output=True,
        text=True,
        check=True,
    )
    got = json.loads(r.stdout)
    fa = default_model.extract(read_image(FRAMES[0]))
    fb = default_model.extract(read_image(FRAMES[1]))
    n0 = len(fa["vanilla"])
    assert got["n0"] == got["distinct0"] == got["m0"] == n0  # one row per distinct point
    assert got["d0"] == [128, n0] and got["s0"] == [n0]
    m = match_heads(fa, fb, matcher_conf(DEFAULT_MODEL))  # the default model's own rule
    pm = point_matches(m, PointSet.from_heads(fa), PointSet.from_heads(fb))
    order = np.argsort(pm.idx0)
    np.testing.assert_allclose(got["pts0"], pm.pts0[order], atol=1e-3)
    np.testing.assert_allclose(got["pts1"], pm.pts1[order], atol=1e-3)
    with FeatureStore(out / "features.h5") as fs:
        heads = fs.read(a)
    for h in fa:
        np.testing.assert_allclose(heads[h].keypoints, fa[h].keypoints, atol=1e-4)
        np.testing.assert_allclose(heads[h].descriptors, fa[h].descriptors, atol=1e-6)
    k, _ = read_matches(out / "matches.h5", a, b)
    assert len(k) == len(pm)
    with h5py.File(out / "features.h5", "r") as f:
        assert list(f.attrs["heads"]) == list(fa)


def test_match_json_indexes_the_keypoints(tmp_path):
    out = tmp_path / "m.json"
    assert main(["match", str(FRAMES[0]), str(FRAMES[1]), "--json", str(out)]) == 0
    res = json.loads(out.read_text())
    k0 = np.array(res["image0"]["keypoints"])
    k1 = np.array(res["image1"]["keypoints"])
    assert len(k0) == distinct(k0) and len(k1) == distinct(k1)
    idx = np.array(res["matches"])
    assert len(idx) == res["num_matches"] > 100
    assert len(np.unique(idx[:, 0])) == len(np.unique(idx[:, 1])) == len(idx)
    assert idx[:, 0].max() < len(k0) and idx[:, 1].max() < len(k1)


@pytest.mark.parametrize("model", ["rord-ce", "rord-ce-d2"])
def test_max_keypoints_caps_the_points_of_an_image(tmp_path, capsys, model):
    out = tmp_path / "f"
    argv = ["extract", str(FRAMES[0]), "--model", model, "--max-keypoints", "500", "--out"]
    assert main([*argv, str(out)]) == 0
    with np.load(out / f"{FRAMES[0].stem}.npz") as z:
        assert 300 < len(z["keypoints"]) <= 500
    n = int(re.search(r"(\d+) keypoints per image", capsys.readouterr().out).group(1))
    assert 300 < n <= 500
    m = tmp_path / "m.json"
    argv = ["match", str(FRAMES[0]), str(FRAMES[1]), "--model", model, "--max-keypoints", "500"]
    assert main([*argv, "--json", str(m)]) == 0
    res = json.loads(m.read_text())
    assert len(res["image0"]["keypoints"]) <= 500 and len(res["image1"]["keypoints"]) <= 500


def test_legacy_concatenated_store_keeps_its_rows(tmp_path):
    """A features.h5 of the earlier layout (heads' rows concatenated) is still read, and its
    rows stay the keypoints, so new matches index the file's own `keypoints`."""
    path = tmp_path / "old.h5"
    kp = np.array([[1, 2], [3, 4], [1, 2]], np.float32)
    with h5py.File(path, "w") as f:
        f.attrs["heads"] = ["a", "b"]
        g = f.create_group("x.png")
        g["keypoints"] = kp
        g["scales"] = np.ones(3, np.float32)
        g["scores"] = np.ones(3, np.float32)
        g["descriptors"] = np.eye(4, 3, dtype=np.float32)
        g["image_size"] = np.array([8, 8], np.int32)
        g["heads"] = np.array([0, 0, 1], np.int8)
    with FeatureStore(path) as fs:
        ps = fs.read_points("x.png")
        heads = fs.read("x.png")
    assert len(ps) == 3 and list(ps.rows) == [0, 1, 2]
    np.testing.assert_array_equal(heads["b"].xy, kp[2:])
    np.testing.assert_array_equal(heads["a"].descriptors, np.eye(4, 3)[:, :2].T)
