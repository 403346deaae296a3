"""Images without keypoints give zero matches (never a crash), and degenerate estimates count no
inliers (issue 12, item 4)."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from rord.cli import main
from rord.matching import cyclic_shift, match_heads, mutual_nn_oriented, verify
from rord.types import Features, Matches
from tests.conftest import FREIBURG

PHOTO = sorted(FREIBURG.glob("*.png"))[0]


@pytest.fixture(scope="module")
def blanks(tmp_path_factory):
    d = tmp_path_factory.mktemp("blank")
    cv2.imwrite(str(d / "flat.png"), np.full((240, 320), 128, np.uint8))
    cv2.imwrite(str(d / "tiny.png"), np.full((16, 16), 128, np.uint8))
    noise = np.random.default_rng(0).integers(0, 255, (240, 320), dtype=np.uint8)
    cv2.imwrite(str(d / "noise.png"), noise)
    cv2.imwrite(str(d / "depth.png"), np.full((240, 320), 1500, np.uint16))
    return d


def test_empty_sets_match_to_nothing():
    d = np.zeros((0, 32), np.float32)
    assert cyclic_shift(d, 1, 4).shape == (0, 32)
    full = np.eye(32, dtype=np.float32)[:8]
    for a, b in ((d, full), (full, d), (d, d)):
        i0, i1, dist, k = mutual_nn_oriented(a, b, 4)
        assert len(i0) == len(i1) == len(dist) == 0 and k == 0
    empty = Features(np.zeros((0, 3)), np.zeros(0), np.zeros((0, 32)), (10, 10), 4)
    some = Features(np.ones((8, 3)), np.ones(8), full, (10, 10), 4)
    for rule in ("auto", "distance", "consensus", "union"):
        m = match_heads({"a": empty, "a@45": empty}, {"a": some}, {"rule": rule})
        assert len(m) == 0


@pytest.mark.parametrize(
    "args",
    [
        ["{photo}", "{d}/flat.png"],
        ["{photo}", "{d}/tiny.png"],
        ["{d}/noise.png", "{d}/flat.png"],
        ["{photo}", "{d}/flat.png", "--model", "vanilla"],
        ["{photo}", "{d}/flat.png", "--ensemble-rule", "distance"],
    ],
)
def test_match_with_an_empty_image_is_a_zero_match_result(blanks, tmp_path, capsys, args):
    out = tmp_path / "r.json"
    argv = ["match", *[a.format(photo=PHOTO, d=blanks) for a in args], "--json", str(out)]
    assert main(argv) == 0
    res = json.loads(out.read_text())
    assert res["num_matches"] == 0 and res["num_inliers"] == 0 and res["matches"] == []
    assert res["homography"] is None and "too few" in res["warning"]
    assert len(res["image1"]["keypoints"]) == 0 or "noise" in args[0]


def test_register_on_flat_images_is_one_line(blanks, capsys):
    cam = FREIBURG / "camera.txt"
    flat, depth = str(blanks / "flat.png"), str(blanks / "depth.png")
    argv = ["register", "--rgb-a", flat, "--depth-a", depth, "--rgb-b", flat, "--depth-b", depth]
    assert main([*argv, "--camera", str(cam)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("rord: error:") and len(err.strip().splitlines()) == 1
    assert "too few matches" in err


def test_flat_vs_flat_d2_counts_no_inliers(blanks, tmp_path):
    """D2 detection finds padding artefacts on a flat image; their 10 'matches' fit the identity
    exactly, which is no evidence of anything: too few inliers beyond the minimal sample."""
    out = tmp_path / "r.json"
    flat = str(blanks / "flat.png")
    assert main(["match", flat, flat, "--model", "rord-ce-d2", "--json", str(out)]) == 0
    res = json.loads(out.read_text())
    assert 0 < res["num_matches"] < 15
    assert res["num_inliers"] == 0 and res["homography"] is None
    assert "inliers" in res["warning"]


def _matches(p0, p1) -> Matches:
    n = len(p0)
    z = np.arange(n)
    return Matches(np.asarray(p0, np.float32), np.asarray(p1, np.float32), z, z, np.zeros(n), z * 0)


def test_verify_rejects_degenerate_estimates():
    rng = np.random.default_rng(3)
    H = np.array([[0.9, -0.3, 20], [0.3, 0.9, -5], [1e-4, 0, 1]])

    def warp(p):
        q = np.c_[p, np.ones(len(p))] @ H.T
        return q[:, :2] / q[:, 2:]

    good = rng.uniform(0, 400, (100, 2))
    m = verify(_matches(good, warp(good)))
    assert m.num_inliers == 100 and m.geometry_model is not None
    # a minimal sample and a few more fit exactly: not enough support
    few = verify(_matches(good[:10], warp(good[:10])))
    assert few.geometry_model is None and few.num_inliers == 0 and "only 10" in few.info["verify"]
    assert verify(_matches(good[:10], warp(good[:10])), {"min_inliers": 0}).num_inliers == 10
    # points on one line determine no homography
    t = np.linspace(0, 300, 60)[:, None]
    line = np.c_[t, 0.5 * t + 10] + rng.normal(0, 0.01, (60, 2))
    col = verify(_matches(line, warp(line)))
    assert col.geometry_model is None and col.num_inliers == 0 and "line" in col.info["verify"]
    fund = verify(_matches(line, warp(line)), {"geometry": "fundamental"})
    assert fund.geometry_model is None and fund.num_inliers == 0
    # a real 3D pair: a rank-2 fundamental matrix is accepted
    X = np.c_[rng.uniform(-1, 1, (80, 2)), rng.uniform(4, 8, 80)]
    K = np.array([[500, 0, 320], [0, 500, 240], [0, 0, 1.0]])
    a = 0.2
    R = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    x0 = (X / X[:, 2:]) @ K.T
    Y = X @ R.T + [0.5, 0, 0]
    x1 = (Y / Y[:, 2:]) @ K.T
    f = verify(_matches(x0[:, :2], x1[:, :2]), {"geometry": "fundamental", "threshold": 1.0})
    assert f.geometry_model is not None and f.num_inliers >= 75
    assert np.linalg.matrix_rank(f.geometry_model, tol=1e-6 * np.abs(f.geometry_model).max()) == 2
