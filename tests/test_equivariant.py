import numpy as np
import torch

from rord.features import DenseExtractor
from rord.matching import cyclic_shift, match_heads
from rord.models.equivariant import EquivariantNet, rotate_features, to_plain
from rord.models.weights import build_from_config


def trained_like_net() -> EquivariantNet:
    torch.manual_seed(0)
    net = EquivariantNet(width=(16, 32, 32, 32), descriptor_dim=32)
    net.train()
    with torch.no_grad():
        net(torch.randn(4, 1, 65, 65))  # non-trivial BatchNorm statistics
    return net.eval()


def test_network_is_exactly_equivariant_to_90_degree_rotations():
    net = trained_like_net()
    x = torch.randn(1, 1, 65, 81)  # sides 1 mod 4: strided sampling commutes with rotation
    with torch.no_grad():
        f = net(x)
        for k in (1, 2, 3):
            fr = net(torch.rot90(x, k, dims=(2, 3)))
            for h in f:
                err = (rotate_features(f[h], k) - fr[h]).abs().max()
                assert err < 1e-4 * f[h].abs().max(), (k, h, float(err))


def test_plain_copy_computes_the_same_function():
    net = trained_like_net()
    x = torch.randn(1, 1, 49, 57)
    with torch.no_grad():
        a, b = net(x), to_plain(net)(x)
    for h in a:
        assert torch.allclose(a[h], b[h], atol=1e-5)


def test_config_round_trip():
    net = trained_like_net()
    again = build_from_config(net.config())
    again.load_state_dict(net.state_dict())
    assert isinstance(again, EquivariantNet)


def test_oriented_matching_recovers_a_quarter_turn():
    """Extraction on an image and on its 90° rotation: keypoints map exactly, and the matcher's
    orientation vote finds the quarter turn, so nearly all mutual matches are correct."""
    rng = np.random.default_rng(0)
    import cv2

    img = cv2.GaussianBlur((rng.random((161, 201)) * 255).astype(np.uint8), (0, 0), 2.0)
    img = np.repeat(img[:, :, None], 3, 2)
    ex = DenseExtractor(trained_like_net(), {"device": "cpu", "precision": "fp32", "heads": ["rord"]})
    f0 = ex.extract(img)["rord"]
    f1 = ex.extract(np.ascontiguousarray(np.rot90(img, 1)))["rord"]
    assert f0.group == 4 and len(f0) > 50
    m = match_heads({"rord": f0}, {"rord": f1})
    w = img.shape[1]
    expected = np.stack([m.pts0[:, 1], w - 1 - m.pts0[:, 0]], 1)  # np.rot90: (x, y) → (y, w-1-x)
    correct = np.linalg.norm(expected - m.pts1, axis=1) < 0.5
    assert len(m) > 0.5 * len(f0) and correct.mean() > 0.95
    assert m.info["orientation_step_deg"]["rord"] in (90, 270)


def test_cyclic_shift_is_a_group_action():
    d = np.arange(24, dtype=np.float32).reshape(2, 12)
    assert np.array_equal(cyclic_shift(cyclic_shift(d, 1, 4), 3, 4), d)
    assert np.array_equal(cyclic_shift(d, 1, 4)[0, :4], [3, 0, 1, 2])
