"""Depth/pose training pairs on a synthetic scene rendered analytically in D2-Net's layout.

The scene: a textured background plane z = 10 and a square occluder at z = 6, seen by two cameras
(b is moved and turned). Images and depth come from exact ray/plane intersections, so every
correspondence and every occlusion is known in closed form.
"""

import json

import cv2
import h5py
import numpy as np
import pytest
import torch

from rord.errors import RordError
from rord.train.loss import correspondences, d2_loss
from rord.train.megadepth import (
    MegaDepthPairs,
    correspondences_from_points,
    pair_target,
    warp_with_depth,
)
from rord.train.scene_info import convert_scene_info
from rord.train.trainer import build_net, train

torch.set_num_threads(1)

W, H = 256, 192
K = np.array([[200.0, 0, W / 2], [0, 200.0, H / 2], [0, 0, 1]])
Z_BACK, Z_OCC, OCC_HALF = 10.0, 6.0, 1.0


def rot(ax: float, ay: float) -> np.ndarray:
    cx, sx, cy, sy = np.cos(ax), np.sin(ax), np.cos(ay), np.sin(ay)
    Rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    return Rx @ Ry


# world→camera: X_cam = R (X - C)
CAMS = [(np.eye(3), np.zeros(3)), (rot(0.03, -0.08), np.array([1.0, 0.1, 0.0]))]


def pose(R: np.ndarray, C: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, -R @ C
    return T


def first_hit(R, C, xy):
    """Camera depth, world point and surface id (0 back, 1 occluder) of pixel rays at xy."""
    xy = np.asarray(xy, np.float64).reshape(-1, 2)
    d_cam = np.linalg.inv(K) @ np.stack([xy[:, 0] + 0.5, xy[:, 1] + 0.5, np.ones(len(xy))])
    d = (R.T @ d_cam).T  # world direction; camera depth = t (d_cam z = 1)
    t_back = (Z_BACK - C[2]) / d[:, 2]
    t_occ = (Z_OCC - C[2]) / d[:, 2]
    p_occ = C + t_occ[:, None] * d
    on_occ = np.all(np.abs(p_occ[:, :2]) <= OCC_HALF, axis=1)
    t = np.where(on_occ, t_occ, t_back)
    return t, C + t[:, None] * d, on_occ.astype(int)


def texture(P: np.ndarray, surf: np.ndarray) -> np.ndarray:
    x, y = P[:, 0], P[:, 1]
    back = 128 + 55 * np.sin(3.1 * x + 1.3 * y) + 45 * np.sin(2.3 * y - 1.7 * x + 0.5)
    occ = 128 + 90 * np.sin(5.0 * x) * np.cos(4.0 * y + 0.3)
    return np.where(surf == 1, occ, back)


def render(R, C):
    yy, xx = np.mgrid[0:H, 0:W]
    t, P, surf = first_hit(R, C, np.stack([xx.ravel(), yy.ravel()], 1))
    img = np.clip(texture(P, surf), 0, 255).astype(np.uint8).reshape(H, W)
    return img, t.reshape(H, W).astype(np.float32)


def project(R, C, P):
    X = R @ (P - C).T
    p = K @ X
    return np.stack([p[0] / p[2], p[1] / p[2]], 1) - 0.5, X[2]


def ground_truth(xy_a):
    """Analytic match in b of integer pixels of a, and whether the point is visible in b."""
    (Ra, Ca), (Rb, Cb) = CAMS
    _, P, _ = first_hit(Ra, Ca, xy_a)
    q, z = project(Rb, Cb, P)
    t_b, _, _ = first_hit(Rb, Cb, q)
    inside = (q[:, 0] >= 0) & (q[:, 0] <= W - 1) & (q[:, 1] >= 0) & (q[:, 1] <= H - 1)
    return q, inside & np.isclose(t_b, z, rtol=1e-6)


HOLE_A = (slice(20, 40), slice(30, 70))  # rows, cols of invalid depth in a
HOLE_B = (slice(120, 150), slice(180, 220))


def write_scene(root, name="synth", overlap=0.8, keys=None):
    """The scene in D2-Net's layout (object arrays) under d2net_scene_info/, converted into
    rord's pickle-free scene_info/ (as a user runs ``rord convert-megadepth`` once)."""
    (root / "d2net_scene_info").mkdir(parents=True, exist_ok=True)
    (root / "images").mkdir(exist_ok=True)
    (root / "depths").mkdir(exist_ok=True)
    for k, (R, C) in enumerate(CAMS):
        img, depth = render(R, C)
        depth[HOLE_A if k == 0 else HOLE_B] = 0
        cv2.imwrite(str(root / "images" / f"{k}.png"), img)
        with h5py.File(root / "depths" / f"{k}.h5", "w") as f:
            f.create_dataset("depth", data=depth)
    info = {
        "image_paths": np.array(["images/0.png", "images/1.png"], dtype=object),
        "depth_paths": np.array(["depths/0.h5", "depths/1.h5"], dtype=object),
        "intrinsics": np.stack([K, K]),
        "poses": np.stack([pose(R, C) for R, C in CAMS]),
        "overlap_matrix": np.array([[-1, overlap], [overlap, -1.0]]),
        "scale_ratio_matrix": np.array([[1, 1.1], [1.1, 1.0]]),
    }
    d2 = root / "d2net_scene_info" / f"{name}.npz"
    np.savez(d2, **{k: info[k] for k in keys or info})
    if keys is None:
        convert_scene_info(d2, root / "scene_info")
    return d2


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    root = tmp_path_factory.mktemp("megadepth")
    write_scene(root)
    return root


def full_image_warp(ds):
    ia, da = ds.load_view("synth", 0)
    ib, db = ds.load_view("synth", 1)
    info = ds.scenes["synth"]
    yy, xx = np.mgrid[0:H, 0:W]
    xy = np.stack([xx.ravel(), yy.ravel()], 1)
    q, ok = warp_with_depth(
        xy, da, info["intrinsics"][0], info["poses"][0], db, info["intrinsics"][1],
        info["poses"][1], 0.05,
    )  # fmt: skip
    return xy, q, ok


def test_depth_warp_matches_the_analytic_geometry_and_drops_occlusions(scene):
    ds = MegaDepthPairs(scene)
    xy, q, ok = full_image_warp(ds)
    gt, visible = ground_truth(xy)
    assert ok.sum() > 0.5 * len(xy)
    assert np.abs(q[ok] - gt[ok]).max() < 0.1
    # every kept match is really visible in b; occluded points exist in this scene and are all gone
    assert not np.any(ok & ~visible)
    _, P, surf = first_hit(*CAMS[0], xy)
    occluded = (surf == 0) & ~visible & (q[:, 0] > 5) & (q[:, 0] < W - 5)
    occluded &= (q[:, 1] > 5) & (q[:, 1] < H - 5)
    assert occluded.sum() > 300 and not np.any(ok[occluded])
    # invalid depth in a, or where the match lands in b's hole: dropped
    in_hole_a = np.zeros((H, W), bool)
    in_hole_a[HOLE_A] = True
    assert in_hole_a.ravel().sum() > 0 and not np.any(ok[in_hole_a.ravel()])
    in_hole_b = (q[:, 1] >= 119) & (q[:, 1] < 150) & (q[:, 0] >= 179) & (q[:, 0] < 220)
    assert in_hole_b.sum() > 300 and not np.any(ok[in_hole_b])
    # ... and little else is lost: most visible, valid points away from edges are kept
    good = visible & ~in_hole_a.ravel() & ~in_hole_b
    assert ok[good].mean() > 0.9


def test_crops_are_centred_on_matches_and_carry_exact_points(scene):
    ds = MegaDepthPairs(scene, crop=128)
    for seed in range(3):
        p = ds.make(0, np.random.default_rng(seed))
        assert p.a.shape == p.b.shape == (128, 128) and p.a.dtype == np.uint8
        assert len(p.pts_a) > 2000
        full_a = p.pts_a + p.origin_a
        gt, visible = ground_truth(np.round(full_a))
        assert np.all(visible)
        assert np.abs(p.pts_b + p.origin_b - gt).max() < 0.1
        assert p.pts_b.min() >= 0 and p.pts_b.max() <= 127
        # the crops' pixels agree at the matches (texture is smooth: bilinear sampling suffices)
        xa, ya = p.pts_a.T.astype(int)
        vb = cv2.remap(p.b.astype(np.float32), p.pts_b[:, :1], p.pts_b[:, 1:], cv2.INTER_LINEAR)
        assert np.corrcoef(p.a[ya, xa].astype(np.float32), vb.ravel())[0, 1] > 0.95


def test_pair_selection_follows_overlap_and_scale_ratio(tmp_path):
    n = 4
    ov = np.full((n, n), -1.0)
    sr = np.ones((n, n))
    for (i, j), o, s in [
        ((0, 1), 0.8, 1.2),
        ((0, 2), 0.3, 1.0),
        ((1, 2), 0.6, 3.0),
        ((2, 3), 1.0, 1),
    ]:
        ov[i, j] = ov[j, i] = o
        sr[i, j] = sr[j, i] = s
    paths = np.array(["a.png", "b.png", "c.png", None], dtype=object)  # 3: not registered
    np.savez(
        tmp_path / "d2.npz",
        image_paths=paths,
        depth_paths=paths,
        intrinsics=np.array([K, K, K, None], dtype=object),
        poses=np.array([np.eye(4)] * 3 + [None], dtype=object),
        overlap_matrix=ov,
        scale_ratio_matrix=sr,
    )
    convert_scene_info(tmp_path / "d2.npz", tmp_path / "scene_info")
    assert (tmp_path / "scene_info" / "d2.npz").is_file()
    got = {(i, j) for _, i, j in MegaDepthPairs(tmp_path).pairs}
    assert got == {(0, 1), (1, 0), (1, 2), (2, 1)}
    got = {(i, j) for _, i, j in MegaDepthPairs(tmp_path, max_scale_ratio=2).pairs}
    assert got == {(0, 1), (1, 0)}
    got = {(i, j) for _, i, j in MegaDepthPairs(tmp_path, min_overlap_ratio=0.2).pairs}
    assert (0, 2) in got and len(got) == 6
    with pytest.raises(RordError, match="no image pairs"):
        MegaDepthPairs(tmp_path, min_overlap_ratio=0.9)


def test_correspondences_from_points_agree_with_the_homography_version():
    yy, xx = np.mgrid[0:40, 0:40]
    pts = np.stack([xx.ravel(), yy.ravel()], 1).astype(np.float64)
    Ht = np.array([[1, 0, 8.0], [0, 1, -4.0], [0, 0, 1]])
    src, dst = correspondences_from_points(pts, pts + (8, -4), (10, 10), (10, 10), 4, 0.0)
    s2, d2 = correspondences(Ht, (10, 10), (10, 10), 4, 0.0)
    assert np.array_equal(src, s2) and np.array_equal(dst, d2)


def test_d2_loss_on_a_depth_pair_is_finite_with_gradients(scene):
    ds = MegaDepthPairs(scene, crop=128)
    pair = ds.batch(0, 0, 1)[0]
    conf = {"width": [8, 8, 16, 16], "descriptor_dim": 16, "init": None, "copy_head_from": None}
    torch.manual_seed(0)
    net = build_net(conf)
    x = np.stack([pair.a, pair.b]).astype(np.float32)
    x = (x - x.mean(axis=(1, 2), keepdims=True)) / x.std(axis=(1, 2), keepdims=True)
    f = net.heads["vanilla"](net.backbone(torch.from_numpy(x)[:, None]))
    target = pair_target(pair)
    assert isinstance(target, tuple)
    loss, stats = d2_loss(f[:1], f[1:], [target], net.stride, net.offset, np.random.default_rng(0))
    assert torch.isfinite(loss) and float(loss.detach()) > 0 and stats["pairs"] == 1
    loss.backward()
    grads = [p.grad.abs().sum() for p in net.backbone.parameters() if p.grad is not None]
    assert grads and float(sum(grads)) > 0


def test_trainer_runs_on_depth_pairs(scene, tmp_path):
    conf = {
        "megadepth": str(scene),
        "out": str(tmp_path / "run"),
        "width": [8, 8, 16, 16],
        "descriptor_dim": 16,
        "steps": 2,
        "batch": 2,
        "crop": 64,
        "ckpt_every": 2,
        "val_every": 0,
        "warmup": 1,
        "bf16": False,
    }
    assert train(conf, progress=False).is_file()
    log = [json.loads(line) for line in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    assert len(log) == 2 and all(np.isfinite(r["loss"]) and r["loss"] > 0 for r in log)


def test_bad_scene_info_and_missing_depth_raise(tmp_path):
    d2 = write_scene(tmp_path / "a", keys=["image_paths", "depth_paths", "intrinsics", "poses"])
    with pytest.raises(RordError, match="lacks overlap_matrix, scale_ratio_matrix"):
        convert_scene_info(d2, tmp_path / "a" / "scene_info")
    assert not (tmp_path / "a" / "scene_info").exists()
    (tmp_path / "a" / "scene_info").mkdir()
    np.savez(tmp_path / "a" / "scene_info" / "s.npz", intrinsics=np.stack([K, K]))
    with pytest.raises(RordError, match="lacks image_paths, depth_paths, poses, overlap"):
        MegaDepthPairs(tmp_path / "a")
    with pytest.raises(RordError, match="MegaDepth root not found"):
        MegaDepthPairs(tmp_path / "nothing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(RordError, match="no scene_info folder"):
        MegaDepthPairs(tmp_path / "empty")
    write_scene(tmp_path / "b")
    (tmp_path / "b" / "depths" / "1.h5").unlink()
    ds = MegaDepthPairs(tmp_path / "b")
    with pytest.raises(RordError, match="depth map not found: .*1.h5"):
        ds.make(0, np.random.default_rng(0))
