import numpy as np
import torch

from rord.matching import match_heads, mutual_nn, verify
from rord.types import Features


def unit(x):
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def test_mutual_nn_finds_permutation_and_rejects_non_mutual():
    rng = np.random.default_rng(0)
    d0 = unit(rng.normal(size=(50, 32)))
    perm = rng.permutation(50)
    d1 = d0[perm] + 0.01 * rng.normal(size=(50, 32))
    i0, i1, dist = mutual_nn(d0, unit(d1))
    assert len(i0) == 50
    assert np.all(perm[i1] == i0)
    assert np.all(dist < 0.1)
    # two descriptors in image 0 closest to the same one in image 1: only one survives
    a = unit(np.array([[1.0, 0.0], [0.9, 0.1]]))
    b = unit(np.array([[1.0, 0.02], [-1.0, 0.0]]))
    i0, i1, _ = mutual_nn(a, b)
    assert list(zip(i0, i1)) == [(0, 0)]


def test_mutual_nn_on_tensors_and_empty():
    d = torch.nn.functional.normalize(torch.randn(10, 8), dim=1)
    i0, i1, _ = mutual_nn(d, d)
    assert np.array_equal(i0, i1) and len(i0) == 10
    i0, _, _ = mutual_nn(np.zeros((0, 8)), d.numpy())
    assert len(i0) == 0


def feats(xy, desc):
    xy = np.asarray(xy, np.float32)
    return Features(
        np.c_[xy, np.ones(len(xy))], np.ones(len(xy)), unit(np.asarray(desc, np.float64))
    )


def test_ensemble_pools_heads_and_keeps_the_closest_half():
    rng = np.random.default_rng(1)
    n = 40
    xy = rng.uniform(0, 100, (n, 2))
    da = unit(rng.normal(size=(n, 16)))
    db = unit(rng.normal(size=(n, 16)))
    noise_a = np.linspace(0.0, 0.5, n)[:, None] * unit(rng.normal(size=(n, 16)))
    noise_b = np.linspace(0.01, 0.51, n)[:, None] * unit(rng.normal(size=(n, 16)))
    f0 = {"vanilla": feats(xy, da), "rord": feats(xy + 1000, db)}
    f1 = {"vanilla": feats(xy + 5, da + noise_a), "rord": feats(xy + 1005, db + noise_b)}
    single = match_heads({"vanilla": f0["vanilla"]}, {"vanilla": f1["vanilla"]})
    m = match_heads(f0, f1, {"keep_fraction": 0.5})
    assert len(single) == n
    assert len(m) == n  # half of 2n pooled matches
    assert np.all(np.diff(m.distance) >= 0)
    # the kept ones are the globally smallest distances of the pool
    pooled = np.sort(
        np.concatenate(
            [single.distance, match_heads({"rord": f0["rord"]}, {"rord": f1["rord"]}).distance]
        )
    )
    np.testing.assert_allclose(np.sort(m.distance), pooled[:n], atol=1e-5)
    # indices point into the concatenation of the heads' keypoints
    rord_rows = m.head == 1
    assert np.all(m.idx0[rord_rows] >= n)
    assert np.allclose(m.pts0[rord_rows], xy[m.idx0[rord_rows] - n] + 1000)


def test_verify_homography_and_too_few_matches():
    rng = np.random.default_rng(2)
    H = np.array([[0.9, -0.3, 20], [0.3, 0.9, -5], [1e-4, 0, 1]])
    p0 = rng.uniform(0, 400, (200, 2))
    ph = np.c_[p0, np.ones(200)] @ H.T
    p1 = ph[:, :2] / ph[:, 2:]
    p1[:40] += rng.uniform(20, 60, (40, 2))  # outliers
    f0 = {"x": feats(p0, np.eye(200))}
    f1 = {"x": feats(p1, np.eye(200))}
    m = verify(match_heads(f0, f1), {"threshold": 2.0})
    assert m.num_inliers >= 155 and not m.inliers[:40].any()
    np.testing.assert_allclose(m.geometry_model / m.geometry_model[2, 2], H, atol=1e-3)
    few = verify(match_heads({"x": feats(p0[:3], np.eye(3))}, {"x": feats(p1[:3], np.eye(3))}))
    assert few.geometry_model is None and few.num_inliers == 0 and "too few" in few.info["verify"]
    fund = verify(
        match_heads({"x": feats(p0[:5], np.eye(5))}, {"x": feats(p1[:5], np.eye(5))}),
        {"geometry": "fundamental"},
    )
    assert fund.geometry_model is None
