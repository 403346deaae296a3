"""Training pairs from COLMAP models (rord.train.sfm) and the sparse-point loss.

Models are written by hand in COLMAP's text format, or synthesised by pycolmap (ground truth:
the 3D points' projections); images are synthetic, so every correspondence is known exactly.
"""

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from rord.errors import RordError
from rord.train.loss import PointMatches, d2_loss, point_loss, sample_map
from rord.train.sfm import SfmPairs, covisible_pairs, find_models, read_sfm_model
from rord.train.trainer import build_net, train, trainable_parameters

pycolmap = pytest.importorskip(
    "pycolmap", reason="rord.train.sfm reads COLMAP models with pycolmap"
)
torch.set_num_threads(1)


def write_text_model(folder: Path, views: list[tuple[str, tuple[int, int], dict[int, tuple]]]):
    """COLMAP text model: one PINHOLE camera per image, identity poses (unused by the reader),
    ``views``: (name, (w, h), {point id: (x, y) in rord's pixels}); COLMAP's keypoints are +0.5."""
    folder.mkdir(parents=True, exist_ok=True)
    cams, imgs, tracks = [], [], {}
    for k, (name, (w, h), obs) in enumerate(views, 1):
        cams.append(f"{k} PINHOLE {w} {h} {w} {w} {w / 2} {h / 2}")
        imgs.append(f"{k} 1 0 0 0 0 0 0 {k} {name}")
        row = []
        for idx, (pid, (x, y)) in enumerate(obs.items()):
            row += [f"{x + 0.5:.6f}", f"{y + 0.5:.6f}", str(pid)]
            tracks.setdefault(pid, []).append((k, idx))
        row += ["5.5", "6.5", "-1"]  # an observation without a 3D point
        imgs.append(" ".join(row))
    (folder / "cameras.txt").write_text("\n".join(cams) + "\n")
    (folder / "images.txt").write_text("\n".join(imgs) + "\n")
    pts = [
        f"{pid} 0 0 1 128 128 128 0.5 " + " ".join(f"{i} {j}" for i, j in tr)
        for pid, tr in tracks.items()
    ]
    (folder / "points3D.txt").write_text("\n".join(pts) + "\n")


def test_text_model_reader_gives_the_observations_in_rord_pixels(tmp_path):
    obs_a = {7: (10.0, 20.0), 8: (30.25, 40.5), 9: (50.0, 60.0)}
    obs_b = {8: (31.0, 41.0), 7: (11.0, 21.0)}
    obs_c = {9: (1.0, 2.0)}
    write_text_model(
        tmp_path / "sparse" / "0",
        [("a.png", (64, 48), obs_a), ("b.png", (64, 48), obs_b), ("c.png", (64, 48), obs_c)],
    )
    (tmp_path / "images").mkdir()
    model = read_sfm_model(tmp_path / "sparse" / "0")
    assert model.images == (tmp_path / "images").resolve()  # COLMAP's layout found
    by_name = {v.name: k for k, v in model.views.items()}
    a, b = by_name["a.png"], by_name["b.png"]
    xa, xb = model.shared(a, b)
    # the two shared points, in the same order in both images, 0.5 px less than COLMAP's
    got = {tuple(p): tuple(q) for p, q in zip(xa, xb)}
    assert got == {(10.0, 20.0): (11.0, 21.0), (30.25, 40.5): (31.0, 41.0)}
    assert covisible_pairs(model, 2) == [(a, b, 2)]
    assert covisible_pairs(model, 3) == []
    assert len(model.views[by_name["c.png"]].point_ids) == 1
    assert find_models(tmp_path) == [tmp_path / "sparse" / "0"]


def test_synthetic_binary_model_matches_projections(tmp_path):
    opts = pycolmap.SyntheticDatasetOptions()
    opts.num_rigs, opts.num_frames_per_rig, opts.num_points3D = 1, 4, 80
    opts.camera_model_id = pycolmap.CameraModelId.PINHOLE
    opts.camera_params = [800.0, 800.0, 512.0, 384.0]
    rec = pycolmap.synthesize_dataset(opts)
    (tmp_path / "m").mkdir()
    rec.write(str(tmp_path / "m"))
    model = read_sfm_model(tmp_path / "m", images=tmp_path, max_error=None)
    assert len(model.views) == 4
    ids = sorted(model.views)
    checked = 0
    for i in ids:
        for j in ids:
            if i >= j:
                continue
            xi, xj = model.shared(i, j)
            # independently: every 3D point seen by both, projected into each camera
            want_i, want_j = [], []
            for p in rec.points3D.values():
                seen = {e.image_id for e in p.track.elements}
                if {i, j} <= seen:
                    want_i.append(np.asarray(rec.images[i].project_point(p.xyz)) - 0.5)
                    want_j.append(np.asarray(rec.images[j].project_point(p.xyz)) - 0.5)
            assert len(xi) == len(want_i) > 0
            order_got = np.lexsort((xi[:, 1], xi[:, 0]))
            want_i, want_j = np.array(want_i), np.array(want_j)
            order_want = np.lexsort((want_i[:, 1], want_i[:, 0]))
            np.testing.assert_allclose(xi[order_got], want_i[order_want], atol=1e-6)
            np.testing.assert_allclose(xj[order_got], want_j[order_want], atol=1e-6)
            checked += 1
    assert checked == 6


def plane_scene(tmp_path: Path, seed: int = 0) -> tuple[Path, np.ndarray]:
    """Two posed pinhole views (400×300, f = 400) of a textured plane z = 5 in a's camera
    frame, in COLMAP's layout: b is turned 8° about y and moved 0.6 sideways, so b's image is a's
    warped by the plane's homography H (returned, a's pixels → b's). Tracks on a jittered grid;
    a third of a's points are in no track of b (seen by a and a phantom view c)."""
    rng = np.random.default_rng(seed)
    K = np.array([[400.0, 0, 200], [0, 400, 150], [0, 0, 1]])
    th = np.deg2rad(8.0)
    R = np.array([[np.cos(th), 0, np.sin(th)], [0, 1, 0], [-np.sin(th), 0, np.cos(th)]])
    t = np.array([-0.6, 0.05, 0.2])
    # in COLMAP's pixels (top-left pixel's centre at 0.5), then in rord's
    half = np.array([[1, 0, 0.5], [0, 1, 0.5], [0, 0, 1.0]])
    H = np.linalg.inv(half) @ K @ (R + np.outer(t, [0, 0, 1.0]) / 5.0) @ np.linalg.inv(K) @ half
    base = cv2.GaussianBlur(rng.uniform(0, 255, (300, 400)).astype(np.float32), (0, 0), 2.0)
    base = cv2.normalize(base, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    img = tmp_path / "proj" / "images"
    img.mkdir(parents=True)
    cv2.imwrite(str(img / "a.png"), base)
    cv2.imwrite(str(img / "b.png"), cv2.warpPerspective(base, H, (400, 300)))
    cv2.imwrite(str(img / "c.png"), base)
    gy, gx = np.mgrid[10:290:7, 10:390:7]
    pa = np.c_[gx.ravel(), gy.ravel()] + rng.uniform(-2, 2, (gx.size, 2))
    q = np.c_[pa, np.ones(len(pa))] @ H.T
    pb = q[:, :2] / q[:, 2:]
    inb = np.all((pb > 2) & (pb < [397, 297]), axis=1) & (rng.random(len(pa)) < 2 / 3)
    xyz = 5.0 * (np.c_[pa + 0.5, np.ones(len(pa))] @ np.linalg.inv(K).T)  # on z = 5
    qw, qy = np.cos(th / 2), np.sin(th / 2)  # R as a quaternion (about y)
    rows = {1: [], 2: [], 3: []}
    tracks = []
    for k in range(len(pa)):
        seen = [(1, pa[k]), (2, pb[k])] if inb[k] else [(1, pa[k]), (3, pa[k])]
        el = []
        for im, xy in seen:
            el += [im, len(rows[im]) // 3]
            rows[im] += [f"{xy[0] + 0.5:.6f}", f"{xy[1] + 0.5:.6f}", str(k + 1)]
        tracks.append(f"{k + 1} {xyz[k, 0]:.9f} {xyz[k, 1]:.9f} {xyz[k, 2]:.9f} 128 128 128 0.5 "
                      + " ".join(map(str, el)))  # fmt: skip
    sparse = tmp_path / "proj" / "sparse" / "0"
    sparse.mkdir(parents=True)
    (sparse / "cameras.txt").write_text("1 PINHOLE 400 300 400 400 200 150\n")
    poses = {1: "1 0 0 0 0 0 0", 2: f"{qw} 0 {qy} 0 {t[0]} {t[1]} {t[2]}", 3: "1 0 0 0 0 0 0"}
    (sparse / "images.txt").write_text(
        "".join(f"{i} {poses[i]} 1 {'abc'[i - 1]}.png\n{' '.join(rows[i])}\n" for i in (1, 2, 3))
    )
    (sparse / "points3D.txt").write_text("\n".join(tracks) + "\n")
    return tmp_path / "proj", H


def test_points_project_into_the_other_camera_whether_it_saw_them_or_not(tmp_path):
    proj, H = plane_scene(tmp_path)
    model = read_sfm_model(proj / "sparse" / "0")
    by_name = {v.name: k for k, v in model.views.items()}
    a, b = by_name["a.png"], by_name["b.png"]
    xy_a, in_b = model.projected(a, b)
    seen_by_b = np.isin(model.views[a].point_ids, model.views[b].point_ids)
    assert 0.2 < 1 - seen_by_b.mean() < 0.5  # some of a's points are in no track of b
    q = np.c_[xy_a, np.ones(len(xy_a))] @ H.T
    np.testing.assert_allclose(in_b, q[:, :2] / q[:, 2:], atol=1e-4)  # the plane's homography
    xy_b, in_a = model.projected(b, a)
    q = np.c_[xy_b, np.ones(len(xy_b))] @ np.linalg.inv(H).T
    np.testing.assert_allclose(in_a, q[:, :2] / q[:, 2:], atol=1e-4)


def test_bad_model_folders_are_one_line_errors(tmp_path):
    with pytest.raises(RordError, match="no COLMAP sparse model"):
        find_models(tmp_path)
    write_text_model(tmp_path / "m", [("a.png", (64, 48), {1: (1.0, 2.0)})])
    with pytest.raises(RordError, match="no images folder"):
        read_sfm_model(tmp_path / "m")
    (tmp_path / "m" / "points3D.txt").write_text("1 0 0 1 1 1 1 zero 1 0\n")
    with pytest.raises(RordError, match="cannot read the COLMAP model"):
        read_sfm_model(tmp_path / "m", images=tmp_path)


# -- crops ---------------------------------------------------------------------------------------


def blob_image(size: tuple[int, int], pts: np.ndarray, sigma: float = 2.5) -> np.ndarray:
    w, h = size
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    img = np.zeros((h, w))
    for x, y in pts:
        img = np.maximum(img, np.exp(-((xx - x) ** 2 + (yy - y) ** 2) / (2 * sigma**2)))
    return np.clip(img * 255, 0, 255).astype(np.uint8)


def blob_scene(tmp_path: Path, seed: int = 0) -> tuple[Path, np.ndarray, np.ndarray]:
    """Two 400×300 images of isolated bright dots; b's dots are a's moved by a non-similarity
    warp (perspective + a bend, like parallax), so only the track bookkeeping can place them."""
    rng = np.random.default_rng(seed)
    pts = []
    while len(pts) < 60:  # dots ≥ 24 px apart, ≥ 30 px from the borders
        p = rng.uniform([30, 30], [370, 270])
        if all(np.hypot(*(p - q)) >= 24 for q in pts):
            pts.append(p)
    pa = np.array(pts)
    H = np.array([[0.9, 0.12, 30], [-0.1, 0.95, 10], [1e-4, -2e-4, 1.0]])
    q = np.c_[pa, np.ones(len(pa))] @ H.T
    pb = q[:, :2] / q[:, 2:] + np.c_[3 * np.sin(pa[:, 1] / 40), 2 * np.cos(pa[:, 0] / 50)]
    keep = np.all((pb > 20) & (pb < [380, 280]), axis=1)
    pa, pb = pa[keep], pb[keep]
    img = tmp_path / "images"
    img.mkdir()
    cv2.imwrite(str(img / "a.png"), blob_image((400, 300), pa))
    cv2.imwrite(str(img / "b.png"), blob_image((400, 300), pb))
    obs_a = {k + 1: tuple(p) for k, p in enumerate(pa)}
    obs_b = {k + 1: tuple(p) for k, p in enumerate(pb)}
    write_text_model(
        tmp_path / "sparse" / "0", [("a.png", (400, 300), obs_a), ("b.png", (400, 300), obs_b)]
    )
    return tmp_path, pa, pb


def centroid(img: np.ndarray, p: np.ndarray, r: int = 5) -> np.ndarray:
    x0, y0 = int(round(p[0])), int(round(p[1]))
    win = img[y0 - r : y0 + r + 1, x0 - r : x0 + r + 1].astype(np.float64)
    win = np.clip(win - 0.1 * win.max(), 0, None)
    yy, xx = np.mgrid[-r : r + 1, -r : r + 1]
    return np.array([x0 + (win * xx).sum() / win.sum(), y0 + (win * yy).sum() / win.sum()])


@pytest.mark.parametrize("mode,rot90", [("standard", False), ("rot45", True), ("rord", True)])
def test_crops_keep_the_correspondences_within_a_tenth_of_a_pixel(tmp_path, mode, rot90):
    root, pa, pb = blob_scene(tmp_path)
    src = SfmPairs(root, crop=128, min_shared=16, min_matches=4)
    assert len(src) == 1
    rng = np.random.default_rng(1)
    checked = 0
    for _ in range(12):
        pair = src.make(src.pairs[0], rng, mode, rot90, jitter=False)
        assert pair is not None and len(pair.pts_a) >= 3
        for crop, pts in ((pair.a, pair.pts_a), (pair.b, pair.pts_b)):
            for p in pts:
                if np.any(p < 8) or np.any(p > 128 - 9):
                    continue  # dots cut by the crop's border
                # well within 0.5 px: 0.1 px catches a resize that forgets pixel centres (0.2–0.4)
                err = np.linalg.norm(centroid(crop, p) - p)
                assert err < 0.1, (mode, err)
                checked += 1
        # the recorded image → crop maps say the same
        full = np.vstack([pa, pb])
        for to, pts in ((pair.to_a, pair.pts_a), (pair.to_b, pair.pts_b)):
            moved = full @ to[:2, :2].T + to[:2, 2]
            d = np.min(np.linalg.norm(moved[None] - pts[:, None], axis=2), axis=1)
            assert np.all(d < 1e-3)
    assert checked > 40


def test_crops_undo_the_views_similarity_and_apply_the_modes(tmp_path):
    """b's crop relative to a's: the mode's rotation (±20° standard; any angle for 'rord')."""
    root, _, _ = blob_scene(tmp_path)
    src = SfmPairs(root, crop=128, min_shared=16, min_matches=4)
    for mode, limit in (("standard", 20 + 8), ("rot45", 45 + 8)):
        rng = np.random.default_rng(2)
        angles = []
        for _ in range(30):
            pair = src.make(src.pairs[0], rng, mode, False, jitter=False)
            M, _ = cv2.estimateAffinePartial2D(pair.pts_a, pair.pts_b)
            angles.append(np.degrees(np.arctan2(M[1, 0], M[0, 0])))
        assert np.max(np.abs(angles)) < limit
        assert np.max(np.abs(angles)) > limit - 8 - 15  # and they do spread over the range


def test_image_size_must_fit_its_camera(tmp_path):
    root, _, _ = blob_scene(tmp_path)
    cv2.imwrite(str(root / "images" / "b.png"), np.zeros((100, 400), np.uint8))
    src = SfmPairs(root, crop=128, min_shared=16)
    with pytest.raises(RordError, match="does not fit its camera"):
        for _ in range(4):
            src.make(src.pairs[0], np.random.default_rng(0), "standard", False)


# -- the sparse loss ------------------------------------------------------------------------------


def test_sample_map_is_bilinear_at_cells():
    fmap = torch.arange(2 * 3 * 4, dtype=torch.float32).reshape(2, 3, 4)
    ij = torch.tensor([[0.0, 0.0], [2.0, 3.0], [1.0, 1.5], [0.5, 2.0]])
    got = sample_map(fmap, ij)
    want = torch.stack(
        [
            fmap[:, 0, 0],
            fmap[:, 2, 3],
            (fmap[:, 1, 1] + fmap[:, 1, 2]) / 2,
            (fmap[:, 0, 2] + fmap[:, 1, 2]) / 2,
        ]
    )
    torch.testing.assert_close(got, want)


def test_point_loss_prefers_matching_descriptors():
    rng = np.random.default_rng(0)
    fa = torch.randn(16, 24, 24)
    shift = 2  # b is a shifted by 2 cells (8 px)
    fb = torch.roll(fa, shifts=(shift, shift), dims=(1, 2))
    pts_a = rng.uniform(12, 70, (64, 2)).astype(np.float32)
    good = PointMatches(pts_a, pts_a + 4 * shift)
    bad = PointMatches(pts_a, rng.uniform(0, 92, (64, 2)).astype(np.float32))
    lg, acc_g = point_loss(fa, fb, good, 4, 0.0, rng)
    lb, acc_b = point_loss(fa, fb, bad, 4, 0.0, rng)
    assert float(acc_g) > 0.95 and float(acc_b) < 0.3
    assert float(lg) < 0.5 < float(lb)
    # fewer than 16 points on the map: no loss from this pair
    assert point_loss(fa, fb, PointMatches(pts_a[:10], pts_a[:10]), 4, 0.0, rng) is None
    loss, stats = d2_loss(fa[None], fb[None], [good], 4, 0.0, rng)
    assert stats["pairs"] == 1 and abs(float(loss) - float(lg)) < 0.05


# -- training -------------------------------------------------------------------------------------


def textured_scene(tmp_path: Path) -> Path:
    """Two views of a textured plane (a homography apart, plus a gain change) and their tracks on
    a jittered grid: a tiny SfM 'reconstruction' in COLMAP's layout."""
    rng = np.random.default_rng(0)
    base = cv2.GaussianBlur(rng.uniform(0, 255, (300, 400)).astype(np.float32), (0, 0), 2.0)
    base = cv2.normalize(base, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    H = np.array([[0.95, 0.15, 20], [-0.12, 0.9, 25], [1e-4, 5e-5, 1.0]])
    b = cv2.warpPerspective(base, H, (400, 300))
    b = np.clip(b.astype(np.float32) * 0.8 + 20, 0, 255).astype(np.uint8)
    img = tmp_path / "images"
    img.mkdir()
    cv2.imwrite(str(img / "a.png"), base)
    cv2.imwrite(str(img / "b.png"), b)
    gy, gx = np.mgrid[8:292:6, 8:392:6]
    pa = np.c_[gx.ravel(), gy.ravel()] + rng.uniform(-2, 2, (gx.size, 2))
    q = np.c_[pa, np.ones(len(pa))] @ H.T
    pb = q[:, :2] / q[:, 2:]
    keep = np.all((pb > 4) & (pb < [395, 295]), axis=1)
    obs_a = {k + 1: tuple(p) for k, p in enumerate(pa) if keep[k]}
    obs_b = {k + 1: tuple(p) for k, p in enumerate(pb) if keep[k]}
    write_text_model(
        tmp_path / "proj" / "sparse" / "0",
        [("a.png", (400, 300), obs_a), ("b.png", (400, 300), obs_b)],
    )
    (tmp_path / "proj" / "images").symlink_to(img)
    return tmp_path / "proj"


def test_short_sfm_run_lowers_the_loss(tmp_path):
    proj = textured_scene(tmp_path)
    out = tmp_path / "run"
    conf = {
        "sfm": str(proj),
        "out": str(out),
        "arch": "c4",
        "width": [8, 16, 32, 32],
        "descriptor_dim": 32,
        "steps": 100,
        "batch": 2,
        "crop": 96,
        "lr": 3e-3,
        "warmup": 5,
        "val_every": 0,
        "ckpt_every": 30,
        "mode": "rot45",
        "holdout_every": 0,
        "threads": 1,
    }
    path = train(conf, progress=False)
    assert path is not None and path.is_file()
    log = [json.loads(x) for x in (out / "log.jsonl").read_text().splitlines()]
    assert len(log) == 100
    first = np.mean([r["loss"] for r in log[:10]])
    last = np.mean([r["loss"] for r in log[-10:]])
    assert last < 0.8 * first, (first, last)
    assert np.mean([r["acc"] for r in log[-10:]]) > np.mean([r["acc"] for r in log[:10]])


def test_both_heads_and_last_block(tmp_path):
    """--train-head both trains the two heads together; --train-blocks 1 only the last block."""
    proj = textured_scene(tmp_path)
    conf = {
        "arch": "c4",
        "width": [8, 16, 32, 32],
        "descriptor_dim": 32,
        "train_head": "both",
        "train_blocks": 1,
        "copy_head_from": None,
    }
    net = build_net(
        {
            **conf,
            "init": None,
            "train_head": "vanilla",
            "copy_head_from": None,
        }
    )
    params = trainable_parameters(net, {**conf, "freeze_backbone": False})
    n_heads = sum(p.numel() for h in net.heads.values() for p in h.parameters())
    n_last = sum(p.numel() for p in list(net.backbone.children())[-1].parameters())
    assert sum(p.numel() for p in params) == n_heads + n_last

    out = tmp_path / "run"
    path = train(
        {
            **conf,
            "sfm": str(proj),
            "data": [str(proj / "images")],
            "out": str(out),
            "steps": 4,
            "batch": 2,
            "crop": 96,
            "val_every": 2,
            "val_pairs": 2,
            "holdout_every": 0,
            "threads": 1,
            "mode": "rot45",
        },
        progress=False,
    )
    assert path is not None
    torch.manual_seed(0)  # the run's initial weights (seed 0)
    before = build_net({**conf, "init": None, "train_head": "vanilla"}).state_dict()
    after = torch.load(out / "checkpoint.pt", weights_only=True)["model"]
    diff = {k for k in after if not torch.equal(before[k], after[k])}
    assert any(k.startswith("heads.vanilla") for k in diff)
    assert any(k.startswith("heads.rord") for k in diff)
    assert any(k.startswith("backbone.5.") for k in diff)
    assert not any(k.startswith(tuple(f"backbone.{b}." for b in range(5))) for k in diff)
    log = [json.loads(x) for x in (out / "log.jsonl").read_text().splitlines()]
    assert {"loss_vanilla", "loss_rord", "val_sfm_vanilla", "val_mma3_rord"} <= set(log[1])


# -- command line ---------------------------------------------------------------------------------


def run_cli(capsys, *args):
    from rord.cli import main

    rc = main([str(a) for a in args])
    out, err = capsys.readouterr()
    return rc, out, err


@pytest.mark.parametrize(
    "extra,needle",
    [
        (["--sfm", "{tmp}/nowhere"], "no such folder"),
        (["--sfm", "{tmp}/empty"], "no COLMAP sparse model"),
        (["--sfm", "{proj}", "--sfm-images", "{tmp}/nowhere"], "--sfm-images"),
        (["--sfm", "{proj}", "--train-blocks", "-1"], "--train-blocks"),
        (["--sfm", "{proj}", "--sfm-share", "1.5"], "--sfm-share"),
        (["--sfm", "{proj}", "--train-head", "both", "--copy-head-from", "vanilla"], "both"),
    ],
)
def test_bad_sfm_settings_are_one_line_errors(tmp_path, capsys, extra, needle):
    proj = textured_scene(tmp_path)
    (tmp_path / "empty").mkdir()
    args = [a.format(tmp=tmp_path, proj=proj) for a in extra]
    out = tmp_path / "run"
    rc, _, err = run_cli(capsys, "train", *args, "--out", out, "--steps", "2", "--crop", "64")
    assert rc == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("rord: error:"), err
    assert needle in lines[0] and "Traceback" not in err
    assert not (out / "checkpoint.pt").exists()


def test_sfm_run_resumes_exactly(tmp_path):
    """Killed after step 2 and resumed: the same weights as a run that went straight through."""
    proj = textured_scene(tmp_path)
    conf = {
        "sfm": str(proj),
        "data": [str(proj / "images")],
        "arch": "c4",
        "width": [8, 8, 16, 16],
        "descriptor_dim": 16,
        "train_head": "both",
        "steps": 4,
        "batch": 2,
        "crop": 64,
        "ckpt_every": 1,
        "val_every": 0,
        "holdout_every": 0,
        "bf16": False,
        "threads": 1,
    }
    a, b = tmp_path / "a", tmp_path / "b"
    train({**conf, "out": str(a)}, progress=False)
    assert train({**conf, "out": str(b)}, progress=False, stop_at=2) is None
    train({**conf, "out": str(b)}, progress=False)
    wa = torch.load(a / "checkpoint.pt", weights_only=True)["model"]
    wb = torch.load(b / "checkpoint.pt", weights_only=True)["model"]
    assert all(torch.equal(wa[k], wb[k]) for k in wa)
