import numpy as np
import torch

from rord.extractors.dense import DenseExtractor
from rord.matching import cyclic_shift, match_heads
from rord.nets.equivariant import EquivariantNet, rotate_features, to_plain
from rord.nets.weights import build_from_config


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
    ex = DenseExtractor(
        trained_like_net(), {"device": "cpu", "precision": "fp32", "heads": ["rord"]}
    )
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


def test_rotated_view_is_paired_by_the_matcher():
    """A 45° view of image 1 lets the matcher absorb a 45° rotation with a net built for ±22.5°."""
    import cv2

    from rord.extractors.views import RotatedViews
    from rord.geometry.homography import rotation_homography, warp_points

    rng = np.random.default_rng(1)
    img = cv2.GaussianBlur((rng.random((161, 201)) * 255).astype(np.uint8), (0, 0), 2.0)
    img = np.repeat(img[:, :, None], 3, 2)
    H, (w, h) = rotation_homography(45, img.shape[1], img.shape[0])
    turned = cv2.warpPerspective(img, H, (w, h))
    base = DenseExtractor(
        trained_like_net(), {"device": "cpu", "precision": "fp32", "heads": ["rord"]}
    )
    ex = RotatedViews(base, [45])
    f0, f1 = ex.extract(img), ex.extract(turned)
    assert set(f1) == {"rord", "rord@45"}
    m = match_heads(f0, f1)
    # the winning pairing uses a 45° view, and the indices point into the concatenated sets
    assert m.info["orientation_step_deg"]["rord"] % 360 in (45, 315)
    all1 = np.concatenate([f.xy for f in f1.values()])
    np.testing.assert_allclose(all1[m.idx1], m.pts1)
    correct = np.linalg.norm(warp_points(H, m.pts0) - m.pts1, axis=1) < 2.0
    assert correct.mean() > 0.8


def test_checking_a_c4_files_shapes_stays_off_torchs_compiler(tmp_path):
    """Loading a C4 model file checks its shapes on a meta-device skeleton; an initialiser run
    there imported torch's compiler stack (1.6 s of every process that loads a rord model)."""
    import subprocess
    import sys

    from rord.nets.weights import save_model

    path = tmp_path / "c4.safetensors"
    save_model(EquivariantNet(width=(16, 16, 32, 32), descriptor_dim=32), path)
    code = (
        "import sys\nfrom rord.nets.weights import load_model_file\n"
        "net, _ = load_model_file(sys.argv[1])\n"
        "print(type(net).__name__, 'torch._dynamo' in sys.modules)\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code, str(path)], capture_output=True, text=True, check=True
    )
    assert out.stdout.split() == ["EquivariantNet", "False"], out.stdout + out.stderr
