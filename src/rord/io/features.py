"""Features as ``.npz`` files: D2-Net's ``extract_features.py`` layout, with several heads in one.

One writer for every ``.npz`` rord makes (``rord extract``, the evaluation cache):

* always D2-Net's fields: ``keypoints`` (N×3 x, y, scale), ``scores`` (N), ``descriptors`` (N×D),
  plus ``image_size`` (width, height) and ``group`` (4: descriptors with a cyclic orientation axis);
* given several named sets (``{head: Features}``): all of them concatenated in head order, and
  ``head_index`` (N, which set each row is), ``head_names``, ``head_groups``.

Readers take any D2-Net-style file (missing fields get defaults; 2-column keypoints get scale 1).
Nothing is unpickled.
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from rord.conf import atomic_write_bytes
from rord.errors import RordError
from rord.types import Features


def save_npz(path: str | Path, feats: Features | dict[str, Features]) -> None:
    """Write one feature set, or several named ones (heads, views) into one file, atomically."""
    if isinstance(feats, Features):
        parts, names = [feats], None
    else:
        names = list(feats)
        parts = [feats[n] for n in names]
    dims = {p.descriptors.shape[1] for p in parts if len(p)}
    if len(dims) > 1:
        raise RordError(f"heads {names} have different descriptor sizes {sorted(dims)}")
    dim = dims.pop() if dims else (parts[0].descriptors.shape[1] if parts else 0)
    groups = [int(getattr(p, "group", 1)) for p in parts]
    fields = {
        "keypoints": np.concatenate([p.keypoints for p in parts]).astype(np.float32),
        "scores": np.concatenate([p.scores for p in parts]).astype(np.float32),
        "descriptors": np.concatenate([p.descriptors.reshape(-1, dim) for p in parts]).astype(
            np.float32
        ),
        "image_size": np.array(parts[0].image_size if parts else (0, 0), np.int32),
        "group": np.array(groups[0] if parts else 1, np.int32),
    }
    if names is not None:
        fields |= {
            "head_index": np.concatenate(
                [np.full(len(p), i, np.int16) for i, p in enumerate(parts)]
            ),
            "head_names": np.array(names),
            "head_groups": np.array(groups, np.int32),
        }
    buf = io.BytesIO()
    np.savez(buf, **fields)
    atomic_write_bytes(path, buf.getvalue())


def load_npz(path: str | Path) -> Features:
    """All rows of a file as one feature set (any D2-Net-style ``.npz``)."""
    try:
        with np.load(path, allow_pickle=False) as z:
            kp = z["keypoints"]
            if kp.ndim == 2 and kp.shape[1] == 2:
                kp = np.concatenate([kp, np.ones((len(kp), 1), kp.dtype)], 1)
            scores = z["scores"] if "scores" in z else np.ones(len(kp), np.float32)
            size = tuple(int(v) for v in z["image_size"]) if "image_size" in z else (0, 0)
            group = int(z["group"]) if "group" in z else 1
            return Features(kp[:, :3], scores, z["descriptors"], size, group)
    except (OSError, KeyError, ValueError) as e:
        raise RordError(f"cannot read features from {path}: {e}") from None


def load_heads(path: str | Path, default_head: str) -> dict[str, Features]:
    """The named sets of a file; a file without head names is one set called ``default_head``."""
    try:
        with np.load(path, allow_pickle=False) as z:
            if "head_names" not in z:
                return {default_head: load_npz(path)}
            names = [str(n) for n in z["head_names"]]
            hi = z["head_index"]
            groups = z["head_groups"].tolist() if "head_groups" in z else [1] * len(names)
    except (OSError, KeyError, ValueError) as e:
        raise RordError(f"cannot read features from {path}: {e}") from None
    allf = load_npz(path)
    return {
        n: Features(
            allf.keypoints[hi == i],
            allf.scores[hi == i],
            allf.descriptors[hi == i],
            allf.image_size,
            int(groups[i]),  # 4: descriptors with a cyclic orientation axis
        )
        for i, n in enumerate(names)
    }
