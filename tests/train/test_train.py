import json

import numpy as np
import pytest
import torch

from rord.geometry.homography import warp_points
from rord.train.loss import correspondences, d2_loss, soft_detection_scores
from rord.train.pairs import make_pair
from rord.train.trainer import build_net, export, train, trainable_parameters
from tests.train.test_train_runs import tiny_conf


def test_soft_scores_sum_to_one():
    s = soft_detection_scores(torch.rand(2, 8, 10, 12))
    assert torch.allclose(s.sum(dim=(1, 2)), torch.ones(2), atol=1e-5)


def test_loss_is_zero_for_identical_descriptors_with_far_negatives():
    """Orthogonal one-hot descriptors per cell: positives at distance 0, negatives at 2."""
    h = w = 8
    c = h * w
    f = torch.zeros(1, c, h, w)
    for k in range(c):
        f[0, k, k // w, k % w] = 1.0
    loss, stats = d2_loss(
        f, f.clone(), [np.eye(3)], 4, 0.0, np.random.default_rng(0), safe_radius=1
    )
    assert float(loss) < 1e-6 and stats["acc"] == 1.0
    # the same map against a shifted copy: positives no longer match → loss near the margin or more
    shifted = torch.roll(f, 3, dims=3)
    loss2, _ = d2_loss(f, shifted, [np.eye(3)], 4, 0.0, np.random.default_rng(0), safe_radius=1)
    assert float(loss2) > 0.9


def test_correspondences_follow_the_homography():
    H = np.array([[1, 0, 8.0], [0, 1, -4.0], [0, 0, 1]])  # +2 cells in j, -1 cell in i at stride 4
    src, dst = correspondences(H, (10, 10), (10, 10), 4, 0.0)
    si, sj = np.divmod(src, 10)
    di, dj = np.divmod(dst, 10)
    assert np.all(dj == sj + 2) and np.all(di == si - 1)
    assert len(src) == 8 * 9


def test_pairs_are_consistent_with_their_homography(real_photo):
    import cv2

    gray = cv2.cvtColor(real_photo, cv2.COLOR_RGB2GRAY)
    for mode in ("standard", "rord"):
        p = make_pair(gray, np.random.default_rng(3), 128, mode)
        # warp a's centre region into b with H and compare intensities (photometric jitter aside)
        back = cv2.warpPerspective(p.b, np.linalg.inv(p.H), (128, 128))
        mask = cv2.warpPerspective(np.ones_like(p.b), np.linalg.inv(p.H), (128, 128)) > 0
        a = p.a.astype(np.float32)[mask]
        b = back.astype(np.float32)[mask]
        assert np.corrcoef(a, b)[0, 1] > 0.8
        assert np.all(np.isfinite(warp_points(p.H, [[64, 64]])))


def test_gradient_flows_only_into_unfrozen_layers():
    conf = {
        "width": [8, 8, 16, 16],
        "descriptor_dim": 16,
        "init": None,
        "copy_head_from": "vanilla",
        "train_head": "rord",
        "freeze_backbone": True,
    }
    net = build_net(conf)
    params = trainable_parameters(net, conf)
    assert {id(p) for p in params} == {id(p) for p in net.heads["rord"].parameters()}
    x = torch.randn(2, 1, 64, 64)
    f = net.heads["rord"](net.backbone(x))
    H = np.array([[0.0, -1, 63], [1, 0, 0], [0, 0, 1]])  # 90° rotation of a 64 px crop
    loss, _ = d2_loss(f[:1], f[1:], [H], 4, 0.0, np.random.default_rng(0))
    loss.backward()
    assert all(p.grad is None for p in net.backbone.parameters())
    assert all(p.grad is None for p in net.heads["vanilla"].parameters())
    assert any(
        p.grad is not None and p.grad.abs().sum() > 0 for p in net.heads["rord"].parameters()
    )


@pytest.fixture
def tiny_data(tmp_path, real_photo):
    import cv2

    d = tmp_path / "data"
    d.mkdir()
    for k in range(3):
        crop = real_photo[k * 40 : k * 40 + 300, k * 60 : k * 60 + 400]
        cv2.imwrite(str(d / f"{k}.jpg"), crop[:, :, ::-1])
    return d


def test_killed_run_resumes_to_the_same_weights(tiny_data, tmp_path):
    full = tmp_path / "full"
    train(tiny_conf(tiny_data, full, 6), progress=False)
    part = tmp_path / "part"
    train(tiny_conf(tiny_data, part, 6), progress=False, stop_at=5)  # "killed" during step 5
    log = [json.loads(line) for line in (part / "log.jsonl").read_text().splitlines()]
    assert log[-1]["step"] == 5  # step 5 was done but not checkpointed: it is redone
    train(tiny_conf(tiny_data, part, 6), progress=False)  # resumed
    a = torch.load(full / "checkpoint.pt", weights_only=True)["model"]
    b = torch.load(part / "checkpoint.pt", weights_only=True)["model"]
    for k in a:
        assert torch.allclose(a[k].float(), b[k].float(), atol=1e-6), k
    assert (part / "model.safetensors").is_file()


def test_export_is_loadable_by_the_registry(tiny_data, tmp_path):
    from rord.presets import load_model

    run = tmp_path / "run"
    train(tiny_conf(tiny_data, run, 2), progress=False)
    path = export(run, tmp_path / "m.safetensors")
    ex = load_model("rord-ce", [str(path)], {"device": "cpu"})
    out = ex.extract(np.zeros((64, 64, 3), np.uint8) + 10)
    assert set(out) == {"vanilla", "rord"}
