"""All weight loading in one place: original D2-Net/RoRD .pth checkpoints and rord safetensors.

Original checkpoints are pickles holding {'model': state_dict, 'args': argparse.Namespace,
'optimizer': ...}. They are read with torch's weights-only unpickler (no arbitrary code runs);
argparse.Namespace is the one extra class allowed, since the originals store their arguments so.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import load_file, save

from rord.conf import atomic_write_bytes
from rord.errors import RordError
from rord.nets.base import DenseNet
from rord.nets.compact import CompactNet
from rord.nets.equivariant import EquivariantNet
from rord.nets.vgg import HEAD_INDEX, VGG_CONVS, D2NetVGG

ORIGINAL_PREFIX = "dense_feature_extraction.model."


def read_original_state_dict(path: str | Path) -> dict[str, torch.Tensor]:
    """The conv weights of an original D2-Net/RoRD checkpoint, keyed as in the file."""
    p = Path(path)
    if not p.is_file():
        raise RordError(f"weights file not found: {p}")
    try:
        with torch.serialization.safe_globals([argparse.Namespace]):
            ckpt = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as e:  # pickle errors come in many types
        msg = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        if "Unsupported global" in str(e) or "weights_only" in str(e):
            msg = "it contains Python objects that cannot be loaded safely"
        raise RordError(f"{p} is not a readable D2-Net/RoRD checkpoint: {msg}") from None
    if isinstance(ckpt, dict) and "model" in ckpt and isinstance(ckpt["model"], dict):
        sd = ckpt["model"]
    elif isinstance(ckpt, dict) and all(isinstance(v, torch.Tensor) for v in ckpt.values()):
        sd = ckpt
    else:
        raise RordError(f"{p} is not a D2-Net/RoRD checkpoint: no 'model' state dict inside")
    return {k: v for k, v in sd.items() if isinstance(v, torch.Tensor)}


def expected_original_shapes() -> dict[str, tuple[int, ...]]:
    shapes = {}
    for idx, cin, cout in VGG_CONVS:
        shapes[f"{ORIGINAL_PREFIX}{idx}.weight"] = (cout, cin, 3, 3)
        shapes[f"{ORIGINAL_PREFIX}{idx}.bias"] = (cout,)
    return shapes


def check_original(sd: dict[str, torch.Tensor], path: str | Path) -> None:
    expected = expected_original_shapes()
    missing = [k for k in expected if k not in sd]
    if missing:
        raise RordError(
            f"{path}: missing keys {', '.join(missing[:4])}" + (" …" if len(missing) > 4 else "")
        )
    extra = [k for k in sd if k.startswith(ORIGINAL_PREFIX) and k not in expected]
    if extra:
        raise RordError(f"{path}: unexpected keys {', '.join(extra[:4])}")
    for k, shape in expected.items():
        if tuple(sd[k].shape) != shape:
            raise RordError(f"{path}: {k} has shape {tuple(sd[k].shape)}, expected {shape}")


def load_d2net_vgg(
    weights: list[str | Path], heads: list[str], layout: str = "test"
) -> tuple[D2NetVGG, D2NetVGG | None]:
    """Build a VGG D2-Net with one head per checkpoint.

    When the checkpoints share every layer but conv4_3 (RoRD fine-tunes only that), one backbone
    serves all heads. Otherwise a second network is returned, and the caller runs both.
    """
    if len(weights) != len(heads):
        raise RordError(
            f"this model needs {len(heads)} weight file(s) (--weights), got {len(weights)}"
        )
    sds = []
    for w in weights:
        sd = read_original_state_dict(w)
        check_original(sd, w)
        sds.append(sd)
    shared = all(
        torch.equal(sds[0][k], sd[k])
        for sd in sds[1:]
        for k in sds[0]
        if k.startswith(ORIGINAL_PREFIX) and f".{HEAD_INDEX}." not in k
    )
    if shared:
        net = D2NetVGG(tuple(heads), layout)
        for h, sd in zip(heads, sds):
            _assign_original(net, sd, h)
        return net, None
    print("note: the two checkpoints differ outside conv4_3; running two full networks")
    a, b = D2NetVGG((heads[0],), layout), D2NetVGG((heads[1],), layout)
    _assign_original(a, sds[0], heads[0])
    _assign_original(b, sds[1], heads[1])
    return a, b


def _assign_original(net: D2NetVGG, sd: dict[str, torch.Tensor], head: str) -> None:
    with torch.no_grad():
        for idx, _, _ in VGG_CONVS:
            for part in ("weight", "bias"):
                src = sd[f"{ORIGINAL_PREFIX}{idx}.{part}"]
                if idx == HEAD_INDEX:
                    getattr(net.heads[head][0], part).copy_(src)
                else:
                    getattr(net.backbone._modules[str(idx)], part).copy_(src)


def save_original_format(net: D2NetVGG, head: str, path: str | Path) -> None:
    """Write a checkpoint in the original layout (used by tests and for export to D2-Net tools)."""
    sd = {}
    for idx, _, _ in VGG_CONVS:
        m = net.heads[head][0] if idx == HEAD_INDEX else net.backbone._modules[str(idx)]
        sd[f"{ORIGINAL_PREFIX}{idx}.weight"] = m.weight.detach().clone()
        sd[f"{ORIGINAL_PREFIX}{idx}.bias"] = m.bias.detach().clone()
    torch.save({"model": sd, "args": argparse.Namespace(model="d2net")}, path)


# -- rord's own models: safetensors + JSON config -------------------------------------------
def build_from_config(cfg: dict) -> DenseNet:
    arch = cfg.get("arch")
    if arch == "compact":
        return CompactNet(tuple(cfg["heads"]), tuple(cfg["width"]), cfg["descriptor_dim"])
    if arch == "c4":
        return EquivariantNet(tuple(cfg["heads"]), tuple(cfg["width"]), cfg["descriptor_dim"])
    if arch == "d2net-vgg16":
        return D2NetVGG(tuple(cfg["heads"]), cfg.get("layout", "test"))
    raise RordError(f"unknown architecture {arch!r} in model config")


def save_model(net: DenseNet, path: str | Path, meta: dict | None = None) -> None:
    """Save as safetensors (fp16 to keep the package small) with its config in the metadata."""
    p = Path(path)
    sd = {
        k: (v.half() if v.is_floating_point() else v).contiguous()
        for k, v in net.state_dict().items()
    }
    md = {"config": json.dumps(net.config()), "meta": json.dumps(meta or {})}
    atomic_write_bytes(p, save(sd, metadata=md))


def load_model_file(path: str | Path) -> tuple[DenseNet, dict]:
    p = Path(path)
    if not p.is_file():
        raise RordError(f"weights file not found: {p}")
    try:
        with safe_open(str(p), framework="pt") as f:
            md = f.metadata() or {}
        sd = load_file(str(p))
    except (SafetensorError, OSError, ValueError) as e:
        raise RordError(f"{p} is not a rord safetensors model: {e}") from None
    if "config" not in md:
        raise RordError(f"{p} has no model config in its metadata")
    net = build_from_config(json.loads(md["config"]))
    own = net.state_dict()
    missing = [k for k in own if k not in sd]
    unexpected = [k for k in sd if k not in own]
    if missing or unexpected:
        raise RordError(f"{p}: missing keys {missing[:3]}, unexpected keys {unexpected[:3]}")
    for k, v in sd.items():
        if v.shape != own[k].shape:
            raise RordError(f"{p}: {k} has shape {tuple(v.shape)}, expected {tuple(own[k].shape)}")
    net.load_state_dict({k: v.to(own[k].dtype) for k, v in sd.items()})
    return net, json.loads(md.get("meta", "{}"))
