"""The default model's detector and ensemble rule: DoG keypoints shared by both heads, consensus."""

import numpy as np
import pytest
import torch

from rord.geometry.homography import warp_points
from rord.matching import match_heads
from rord.nets.base import fold_batchnorm
from rord.nets.compact import CompactNet
from rord.nets.equivariant import EquivariantNet, to_plain
from rord.presets import load_model
from rord.testing.pairs import centred, rotated_pair
from rord.types import Features


def _with_statistics(net):
    torch.manual_seed(0)
    net.train()
    with torch.no_grad():
        net(torch.randn(4, 1, 65, 65) * 2 + 0.5)  # non-trivial running statistics
    return net.eval()


def _c4_plain():
    net = _with_statistics(EquivariantNet(width=(16, 32, 32, 32), descriptor_dim=32))
    return to_plain(net)


@pytest.mark.parametrize("make", [lambda: _with_statistics(CompactNet()), _c4_plain])
def test_folded_batchnorm_computes_the_same_function(make):
    net = make()
    folded = fold_batchnorm(net)
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in folded.modules())
    x = torch.randn(1, 1, 49, 57)
    with torch.no_grad():
        a, b = net(x), folded(x)
    for h in a:
        assert torch.allclose(a[h], b[h], atol=1e-4 * float(a[h].abs().max())), h


def _warped(img, angle):
    h, w = img.shape[:2]
    P = np.array([[1.1, 0.03, 0], [0.02, 1.05, 0], [1e-4, -1e-4, 1]])
    return rotated_pair(img, angle, centred(P, w, h), fit=True)


def test_default_model_shares_dog_keypoints_across_heads_and_views(real_photo):
    feats = load_model("rord-ce", conf={"device": "cpu"}).extract(real_photo)
    up = feats["vanilla"]
    assert len(up) > 500 and np.array_equal(up.keypoints, feats["rord"].keypoints)
    assert (up.keypoints[:, 2] > 0).all()  # DoG size
    # the 45° view describes a subset of the same points (its canvas is cropped)
    view = feats["rord@45"]
    rows = {tuple(r) for r in up.keypoints}
    assert 0.8 * len(up) < len(view) < len(up)
    assert all(tuple(r) in rows for r in view.keypoints)
    assert not np.allclose(view.descriptors, feats["rord"].descriptors[: len(view)])


@pytest.mark.parametrize("angle", [30, 100])
def test_default_model_localises_matches_to_about_a_pixel(real_photo, angle):
    """MNN matches before RANSAC: most within 1 px of the truth (the D2 grid gives ~2-3 px)."""
    target, H = _warped(real_photo, angle)
    result = {}
    for name in ("rord-ce", "rord-ce-d2"):
        ex = load_model(name, conf={"device": "cpu"})
        m = match_heads(ex.extract(real_photo), ex.extract(target))
        err = np.linalg.norm(warp_points(H, m.pts0) - m.pts1, axis=1)
        result[name] = (len(m), (err <= 1).mean(), (err <= 3).mean())
        if name == "rord-ce":
            assert m.info["ensemble_rule"] == "consensus"
    n, mma1, mma3 = result["rord-ce"]
    assert n >= 300 and mma3 >= 0.88 and mma1 >= 0.8, result
    assert mma1 > result["rord-ce-d2"][1] + 0.4, result  # the gain over D2 detection


def _feats(kp, desc):
    return Features(np.c_[kp, np.ones(len(kp))], np.ones(len(kp)), desc, (100, 100))


def test_consensus_keeps_matches_both_heads_found():
    kp = np.array([[10, 10], [50, 20], [30, 70], [80, 80]], float)
    eye = np.eye(4, dtype=np.float32)
    # head A matches 0-0, 1-1, 2-2, 3-3; head B matches 0-0, 1-1 and swaps 2 and 3
    a0, a1 = _feats(kp, eye), _feats(kp + 1, eye)
    b0, b1 = _feats(kp, eye), _feats(kp + 1, eye[[0, 1, 3, 2]])
    m = match_heads({"A": a0, "B": b0}, {"A": a1, "B": b1})
    assert m.info["ensemble_rule"] == "consensus"
    assert sorted(map(tuple, m.pts0.astype(int))) == [(10, 10), (50, 20)]
    # the paper's rule pools all 8 (6 distinct pixel pairs) and keeps the best half
    m = match_heads({"A": a0, "B": b0}, {"A": a1, "B": b1}, {"rule": "distance"})
    assert m.info["ensemble_rule"] == "distance" and len(m) == 3


def test_auto_rule_uses_the_paper_rule_when_heads_have_their_own_keypoints():
    kp = np.array([[10, 10], [50, 20], [30, 70]], float)
    eye = np.eye(3, dtype=np.float32)
    f0 = {"A": _feats(kp, eye), "B": _feats(kp + 5, eye)}
    f1 = {"A": _feats(kp + 1, eye), "B": _feats(kp + 6, eye)}
    m = match_heads(f0, f1)
    assert m.info["ensemble_rule"] == "distance" and len(m) == 3


def test_consensus_ratio_test_drops_ambiguous_matches():
    kp = np.array([[10, 10], [50, 20], [30, 70]], float)
    d = np.eye(3, dtype=np.float32)
    amb = d.copy()
    amb[2] = [0, 0.70, 0.714]  # nearly as close to point 1 as to point 2 of the other image
    amb /= np.linalg.norm(amb, axis=1, keepdims=True)
    f0 = {"A": _feats(kp, d), "B": _feats(kp, amb)}
    f1 = {"A": _feats(kp + 1, d), "B": _feats(kp + 1, d)}
    assert len(match_heads(f0, f1, {"consensus_ratio": None})) == 3
    m = match_heads(f0, f1, {"consensus_ratio": 0.95})
    assert sorted(map(tuple, m.pts0.astype(int))) == [(10, 10), (50, 20)]


def test_heads_evaluated_at_points_equal_dense_sampling(real_photo):
    """describe() runs the heads only at the cells bilinear sampling reads: same descriptors."""
    from rord.extractors.dense import DenseExtractor
    from rord.extractors.detection import sample_descriptors

    ex = DenseExtractor(_with_statistics(CompactNet()), {"device": "cpu", "precision": "fp32"})
    assert ex.point_heads is not None
    rng = np.random.default_rng(0)
    xy = rng.uniform([0, 0], [639, 479], (500, 2)).astype(np.float32)
    xy[:4] = [[0, 0], [639, 479], [0, 479], [3.5, 2.25]]  # borders and a shared cell
    got = ex.describe(real_photo, xy)
    maps = ex.dense_maps(real_photo)
    pos = torch.from_numpy((xy - ex.net.offset) / ex.net.stride).flip(1)
    for name, d in got.items():
        want = sample_descriptors(maps[name], pos).numpy()
        assert np.abs(d - want).max() < 1e-5, name
