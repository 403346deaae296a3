import argparse
import pickle

import pytest
import torch

from rord.errors import RordError
from rord.nets.vgg import D2NetVGG
from rord.nets.weights import (
    ORIGINAL_PREFIX,
    expected_original_shapes,
    load_d2net_vgg,
    read_original_state_dict,
)
from rord.presets import load_model


def write_original(path, seed=0, shared_from=None, extra=None, drop=None):
    """A checkpoint in exactly the layout of d2_tf.pth / rord.pth."""
    g = torch.Generator().manual_seed(seed)
    sd = {k: torch.randn(s, generator=g) * 0.01 for k, s in expected_original_shapes().items()}
    if shared_from is not None:
        for k, v in shared_from.items():
            if ".21." not in k:
                sd[k] = v.clone()
    if drop:
        del sd[drop]
    sd.update(extra or {})
    ckpt = {
        "model": sd,
        "optimizer": {"state": {}, "param_groups": [{"lr": 1e-3, "params": [0, 1]}]},
        "args": argparse.Namespace(lr=1e-3, model_file="models/d2_tf.pth", use_relu=True),
        "epoch": 3,
    }
    torch.save(ckpt, path)
    return sd


def test_original_checkpoint_round_trip(tmp_path):
    p = tmp_path / "d2_tf.pth"
    sd = write_original(p)
    net, second = load_d2net_vgg([p], ["vanilla"])
    assert second is None
    layers = {
        0: net.backbone._modules["0"],
        10: net.backbone._modules["10"],
        17: net.backbone._modules["17"],
        21: net.heads["vanilla"][0],
    }
    for idx, mod in layers.items():
        assert torch.equal(mod.weight, sd[f"{ORIGINAL_PREFIX}{idx}.weight"])
        assert torch.equal(mod.bias, sd[f"{ORIGINAL_PREFIX}{idx}.bias"])
    # the test-time layout: avg pool stride 1 at index 16, dilation 2 in conv4_x
    assert isinstance(net.backbone._modules["16"], torch.nn.AvgPool2d)
    assert net.backbone._modules["19"].dilation == (2, 2)
    assert net.heads["vanilla"][0].dilation == (2, 2)


def test_vgg_layouts_stride():
    x = torch.zeros(1, 3, 64, 96)
    with torch.no_grad():
        # pool3 is a 2×2 average with stride 1: one cell fewer, as in D2-Net
        assert D2NetVGG(layout="test")(x)["vanilla"].shape[2:] == (15, 23)
        assert D2NetVGG(layout="train")(x)["vanilla"].shape[2:] == (8, 12)


def test_missing_key_is_named(tmp_path):
    p = tmp_path / "broken.pth"
    write_original(p, drop=f"{ORIGINAL_PREFIX}12.weight")
    with pytest.raises(
        RordError, match=r"missing keys dense_feature_extraction\.model\.12\.weight"
    ):
        load_d2net_vgg([p], ["vanilla"])


def test_unexpected_key_and_wrong_shape(tmp_path):
    p = tmp_path / "extra.pth"
    write_original(p, extra={f"{ORIGINAL_PREFIX}23.weight": torch.zeros(1)})
    with pytest.raises(RordError, match="unexpected keys.*23.weight"):
        load_d2net_vgg([p], ["vanilla"])
    p2 = tmp_path / "shape.pth"
    write_original(p2, extra={f"{ORIGINAL_PREFIX}0.weight": torch.zeros(64, 1, 3, 3)})
    with pytest.raises(RordError, match=r"0\.weight has shape \(64, 1, 3, 3\)"):
        load_d2net_vgg([p2], ["vanilla"])


class Evil:
    def __reduce__(self):
        return (print, ("pwned",))


def test_arbitrary_pickle_is_refused(tmp_path, capsys):
    p = tmp_path / "evil.pth"
    torch.save({"model": {}, "payload": Evil()}, p)
    with pytest.raises(RordError, match="cannot be loaded safely"):
        read_original_state_dict(p)
    assert "pwned" not in capsys.readouterr().out


def test_not_a_checkpoint(tmp_path):
    p = tmp_path / "junk.pth"
    p.write_bytes(b"not a checkpoint at all")
    with pytest.raises(RordError, match="not a safetensors or PyTorch checkpoint file"):
        read_original_state_dict(p)
    p2 = tmp_path / "pickled_list.pth"
    p2.write_bytes(pickle.dumps([1, 2, 3]))
    with pytest.raises(RordError, match="not a torch.save file"):
        read_original_state_dict(p2)


def test_dual_head_shares_backbone_when_only_last_layer_differs(tmp_path, capsys):
    a, b = tmp_path / "d2.pth", tmp_path / "rord.pth"
    sd = write_original(a, seed=1)
    sd_b = write_original(b, seed=2, shared_from=sd)
    net, second = load_d2net_vgg([a, b], ["vanilla", "rord"])
    assert second is None and net.head_names == ["vanilla", "rord"]
    assert torch.equal(net.heads["rord"][0].weight, sd_b[f"{ORIGINAL_PREFIX}21.weight"])
    assert torch.equal(net.heads["vanilla"][0].weight, sd[f"{ORIGINAL_PREFIX}21.weight"])
    c = tmp_path / "other.pth"
    write_original(c, seed=3)
    net, second = load_d2net_vgg([a, c], ["vanilla", "rord"])
    assert second is not None
    assert "two full networks" in capsys.readouterr().err


def test_registry_needs_weights_for_vgg_models():
    with pytest.raises(RordError, match="needs 2 original checkpoint"):
        load_model("rord-ce-vgg16")
    with pytest.raises(RordError, match="unknown model"):
        load_model("nope")


def test_vgg_extraction_runs_on_loaded_weights(tmp_path):
    p = tmp_path / "d2_tf.pth"
    write_original(p)
    ex = load_model("d2net-vgg16", [str(p)], {"device": "cpu", "max_edge": 128})
    import numpy as np

    img = (np.random.default_rng(0).random((96, 128, 3)) * 255).astype(np.uint8)
    f = ex.extract(img)["vanilla"]
    assert f.descriptors.shape[1] == 512
    assert np.allclose(np.linalg.norm(f.descriptors, axis=1), 1, atol=1e-4)
