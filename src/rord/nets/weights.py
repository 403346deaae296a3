"""All weight loading in one place: original D2-Net/RoRD .pth checkpoints and rord safetensors.

Original checkpoints are pickles holding {'model': state_dict, 'args': argparse.Namespace,
'optimizer': ...}. They are read with torch's weights-only unpickler (no arbitrary code runs);
argparse.Namespace is the one extra class allowed, since the originals store their arguments so.
rord's own models are safetensors files (no pickle at all) with the network's config as JSON in
the metadata. Before any network is built, a file's format is identified from its first bytes,
its config is checked (known architecture, channel and head counts within ``MAX_CHANNELS`` /
``MAX_HEADS``), and the tensor names, shapes and dtypes its header lists are compared with those
the config implies (computed on torch's meta device: no memory); after loading, every floating
tensor must be finite. Each problem is a one-line ``RordError`` naming the tensor or the value.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
import warnings
from pathlib import Path
from typing import Any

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


# -- what kind of file is it? -------------------------------------------------------------------
SAFETENSORS, TORCH_ZIP, TORCH_LEGACY = "safetensors", "torch-zip", "torch-legacy"
MAX_SAFETENSORS_HEADER = 100 * 1024 * 1024  # the format's own limit on its JSON header


def sniff_weights(path: str | Path) -> str | None:
    """A weights file's format from its first bytes: 'safetensors', 'torch-zip' (torch.save),
    'torch-legacy' (a pickle, the pre-1.6 torch.save layout) or None (neither)."""
    with open(path, "rb") as f:
        head = f.read(9)
    if head[:4] == b"PK\x03\x04":
        return TORCH_ZIP
    if len(head) >= 2 and head[0] == 0x80 and 2 <= head[1] <= 5:
        return TORCH_LEGACY
    if len(head) == 9 and head[8:9] == b"{":
        n = int.from_bytes(head[:8], "little")
        if 0 < n <= MAX_SAFETENSORS_HEADER:
            return SAFETENSORS
    return None


def _not_weights(p: Path) -> RordError:
    with open(p, "rb") as f:
        head = f.read(12)
    return RordError(
        f"{p} is not a safetensors or PyTorch checkpoint file (it starts with {head!r})"
        if head
        else f"{p} is not a safetensors or PyTorch checkpoint file (it is empty)"
    )


def read_original_state_dict(path: str | Path) -> dict[str, torch.Tensor]:
    """The conv weights of an original D2-Net/RoRD checkpoint, keyed as in the file."""
    p = Path(path)
    if not p.is_file():
        raise RordError(f"weights file not found: {p}")
    kind = sniff_weights(p)
    if kind == SAFETENSORS:
        raise RordError(
            f"{p} is a rord safetensors model, not an original D2-Net/RoRD checkpoint "
            "(use it with --model rord-ce, vanilla, rord, … --weights FILE)"
        )
    if kind is None:
        raise _not_weights(p)
    try:
        with torch.serialization.safe_globals([argparse.Namespace]), warnings.catch_warnings():
            warnings.simplefilter("ignore")  # e.g. "Detected pickle protocol 4": we say what fails
            ckpt = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - pickle errors come in many types
        text = str(e).strip()
        if "Unsupported global" in text:
            msg = "it contains Python objects that cannot be loaded safely (nothing was run)"
        elif "Unsupported operand" in text:
            msg = "it is a pickle that torch's weights-only loader cannot read (not a torch.save file)"
        else:
            msg = _first_line(e).split(". ")[0]
        raise RordError(f"{p} is not a readable D2-Net/RoRD checkpoint: {msg}") from None
    if isinstance(ckpt, dict) and "model" in ckpt and isinstance(ckpt["model"], dict):
        sd = ckpt["model"]
    elif (
        isinstance(ckpt, dict) and ckpt and all(isinstance(v, torch.Tensor) for v in ckpt.values())
    ):
        sd = ckpt
    else:
        raise RordError(f"{p} is not a D2-Net/RoRD checkpoint: no 'model' state dict inside")
    return {k: v for k, v in sd.items() if isinstance(k, str) and isinstance(v, torch.Tensor)}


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
    for k in expected:
        check_tensor(sd[k], k, path)


def check_tensor(t: torch.Tensor, name: str, path: str | Path, floating: bool = True) -> None:
    """A weight must be a floating tensor with finite values (an integer / bool tensor would be
    cast silently, NaN or infinity would give empty feature maps and no matches)."""
    if floating:
        if not t.is_floating_point():
            raise RordError(
                f"{path}: tensor {name} has dtype {_dtype_name(t.dtype)}, expected float"
            )
        bad = int((~torch.isfinite(t)).sum())
        if bad:
            raise RordError(
                f"{path}: tensor {name} holds {bad} non-finite value(s) (NaN or infinity)"
            )
    elif t.is_floating_point() or t.dtype == torch.bool or t.is_complex():
        raise RordError(
            f"{path}: tensor {name} has dtype {_dtype_name(t.dtype)}, expected an integer"
        )


def _dtype_name(dtype: torch.dtype) -> str:
    return str(dtype).replace("torch.", "")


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
    print(
        "note: the two checkpoints differ outside conv4_3; running two full networks",
        file=sys.stderr,
    )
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
MAX_HEADS = 16
MAX_CHANNELS = 4096  # per layer; the shipped nets use 32…128 (VGG16: 512)
HEAD_NAME = re.compile(r"[A-Za-z0-9_-]{1,32}")
CONFIG_KEYS = {
    "compact": {"arch", "heads", "width", "descriptor_dim"},
    "c4": {"arch", "heads", "width", "descriptor_dim"},
    "d2net-vgg16": {"arch", "heads", "layout"},
}
SAFETENSORS_FLOAT = {"F16", "BF16", "F32", "F64"}
SAFETENSORS_INT = {"I8", "I16", "I32", "I64", "U8", "U16", "U32", "U64"}


def check_config(cfg: Any, where: str = "model config") -> dict:
    """A network config with known keys and sane values; a one-line error names the problem."""
    if not isinstance(cfg, dict):
        raise RordError(f"{where} must be a JSON object, got {type(cfg).__name__}")
    arch = cfg.get("arch")
    if arch not in CONFIG_KEYS:
        raise RordError(
            f"unknown architecture {arch!r} in {where} (known: {', '.join(CONFIG_KEYS)})"
        )
    missing = sorted(
        CONFIG_KEYS[arch] - set(cfg) - ({"layout"} if arch == "d2net-vgg16" else set())
    )
    unknown = sorted(set(cfg) - CONFIG_KEYS[arch])
    if missing:
        raise RordError(f"{where} ({arch}) lacks {', '.join(map(repr, missing))}")
    if unknown:
        raise RordError(f"{where} ({arch}) has unknown key(s) {', '.join(map(repr, unknown))}")
    heads = cfg["heads"]
    if (
        not isinstance(heads, list)
        or not 1 <= len(heads) <= MAX_HEADS
        or not all(isinstance(h, str) and HEAD_NAME.fullmatch(h) for h in heads)
        or len(set(heads)) != len(heads)
    ):
        raise RordError(
            f"{where}: 'heads' must be 1…{MAX_HEADS} distinct names (letters, digits, _ or -), "
            f"got {str(heads)[:60]}"
        )
    out = {"arch": arch, "heads": list(heads)}
    if arch == "d2net-vgg16":
        layout = cfg.get("layout", "test")
        if layout not in ("test", "train"):
            raise RordError(f"{where}: 'layout' must be 'test' or 'train', got {layout!r}")
        return out | {"layout": layout}
    width, dim = cfg["width"], cfg["descriptor_dim"]
    step = 4 if arch == "c4" else 1  # the 90°-equivariant net has 4 orientations per channel
    if not (isinstance(width, list) and len(width) == 4 and all(_channels(c, step) for c in width)):
        raise RordError(
            f"{where}: 'width' must be 4 channel counts in {step}…{MAX_CHANNELS}"
            + (" (multiples of 4)" if step == 4 else "")
            + f", got {str(width)[:60]}"
        )
    if not _channels(dim, step):
        raise RordError(
            f"{where}: 'descriptor_dim' must be in {step}…{MAX_CHANNELS}"
            + (" (a multiple of 4)" if step == 4 else "")
            + f", got {str(dim)[:30]}"
        )
    return out | {"width": list(width), "descriptor_dim": dim}


def _channels(c: Any, step: int) -> bool:
    return (
        isinstance(c, int)
        and not isinstance(c, bool)
        and step <= c <= MAX_CHANNELS
        and c % step == 0
    )


def build_from_config(cfg: dict) -> DenseNet:
    cfg = check_config(cfg)
    arch = cfg["arch"]
    if arch == "compact":
        return CompactNet(tuple(cfg["heads"]), tuple(cfg["width"]), cfg["descriptor_dim"])
    if arch == "c4":
        return EquivariantNet(tuple(cfg["heads"]), tuple(cfg["width"]), cfg["descriptor_dim"])
    return D2NetVGG(tuple(cfg["heads"]), cfg["layout"])


def expected_tensors(cfg: dict) -> dict[str, tuple[tuple[int, ...], torch.dtype]]:
    """The state dict's names, shapes and dtypes that ``cfg`` implies, without allocating it."""
    with torch.device("meta"):
        skeleton = build_from_config(cfg)
    return {k: (tuple(v.shape), v.dtype) for k, v in skeleton.state_dict().items()}


def save_model(net: DenseNet, path: str | Path, meta: dict | None = None) -> None:
    """Save as safetensors (fp16 to keep the package small) with its config in the metadata."""
    p = Path(path)
    sd = {
        k: (v.half() if v.is_floating_point() else v).contiguous()
        for k, v in net.state_dict().items()
    }
    md = {"config": json.dumps(net.config()), "meta": json.dumps(meta or {})}
    atomic_write_bytes(p, save(sd, metadata=md))


def _metadata_json(md: dict, key: str, p: Path, default: Any) -> Any:
    if key not in md:
        return default
    try:
        return json.loads(md[key])
    except ValueError as e:
        raise RordError(f"{p}: the {key!r} metadata is not valid JSON ({e})") from None


def load_model_file(path: str | Path) -> tuple[DenseNet, dict]:
    """A rord network from a safetensors file, checked before and after reading its tensors."""
    p = Path(path)
    md, header = _header(p)
    cfg = _metadata_json(md, "config", p, None)
    if cfg is None:
        raise RordError(f"{p} has no model config in its metadata (not a rord model file)")
    cfg = check_config(cfg, f"{p}: model config")
    meta = _metadata_json(md, "meta", p, {})
    if not isinstance(meta, dict):
        raise RordError(f"{p}: the 'meta' metadata must be a JSON object")
    converted = _checked_tensors(p, header, expected_tensors(cfg))
    net = build_from_config(cfg)
    net.load_state_dict(converted)
    return net, meta


def _first_line(e: BaseException) -> str:
    text = str(e).strip()
    return text.splitlines()[0] if text else type(e).__name__


def _header(p: Path) -> tuple[dict, dict]:
    """A safetensors file's metadata and {name: (dtype, shape)}, without reading its tensors."""
    if not p.is_file():
        raise RordError(f"weights file not found: {p}")
    kind = sniff_weights(p)
    if kind in (TORCH_ZIP, TORCH_LEGACY):
        raise RordError(
            f"{p} is a PyTorch checkpoint, not a rord safetensors model (original D2-Net/RoRD "
            "checkpoints load with --model d2net-vgg16, rord-vgg16 or rord-ce-vgg16)"
        )
    if kind is None:
        raise _not_weights(p)
    try:
        with safe_open(str(p), framework="pt") as f:
            md = f.metadata() or {}
            header = {
                k: (f.get_slice(k).get_dtype(), tuple(f.get_slice(k).get_shape())) for k in f.keys()
            }
    except (SafetensorError, OSError, ValueError, RuntimeError) as e:
        raise RordError(f"{p} is not a readable safetensors file: {_first_line(e)}") from None
    return md, header


def _checked_tensors(
    p: Path, header: dict, expected: dict[str, tuple[tuple[int, ...], torch.dtype]]
) -> dict[str, torch.Tensor]:
    """The file's tensors when they are exactly the expected names and shapes (any float width),
    converted to the expected dtypes and checked finite; otherwise a one-line error."""
    missing = [k for k in expected if k not in header]
    unexpected = [k for k in header if k not in expected]
    if missing or unexpected:
        raise RordError(f"{p}: missing keys {missing[:3]}, unexpected keys {unexpected[:3]}")
    for k, (shape, dtype) in expected.items():
        got_dtype, got_shape = header[k]
        if got_shape != shape:
            raise RordError(f"{p}: {k} has shape {got_shape}, expected {shape}")
        allowed = SAFETENSORS_FLOAT if dtype.is_floating_point else SAFETENSORS_INT
        if got_dtype not in allowed:
            want = "float" if dtype.is_floating_point else "an integer"
            raise RordError(f"{p}: tensor {k} has dtype {got_dtype}, expected {want}")
    try:
        sd = load_file(str(p))
    except (SafetensorError, OSError, ValueError, RuntimeError) as e:
        raise RordError(f"{p} is not a readable safetensors file: {_first_line(e)}") from None
    converted = {}
    for k, (_, dtype) in expected.items():
        converted[k] = sd[k].to(dtype)  # fp16 → fp32 (a float64 beyond fp32's range → inf)
        check_tensor(converted[k], k, p, floating=dtype.is_floating_point)
    return converted


def save_state_file(sd: dict[str, torch.Tensor], path: str | Path, config: dict) -> None:
    """Any module's state dict as fp16 safetensors, with the config that rebuilds the module
    (the learned matcher's: ``rord.pipelines.matchers.glue``)."""
    sd = {k: (v.half() if v.is_floating_point() else v).contiguous() for k, v in sd.items()}
    atomic_write_bytes(Path(path), save(sd, metadata={"config": json.dumps(config)}))


def read_state_config(path: str | Path) -> dict:
    """The config saved by ``save_state_file`` (a one-line error when there is none)."""
    p = Path(path)
    md, _ = _header(p)
    cfg = _metadata_json(md, "config", p, None)
    if not isinstance(cfg, dict):
        raise RordError(f"{p} has no config in its metadata (not a rord weights file)")
    return cfg


def load_state_file(
    path: str | Path, expected: dict[str, tuple[tuple[int, ...], torch.dtype]]
) -> dict[str, torch.Tensor]:
    """A state dict saved by ``save_state_file``, checked against the module's own shapes."""
    p = Path(path)
    _, header = _header(p)
    return _checked_tensors(p, header, expected)
