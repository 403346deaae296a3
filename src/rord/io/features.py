"""Features as ``.npz`` files: D2-Net's ``extract_features.py`` layout, one keypoint set per image.

One writer for every ``.npz`` rord makes (``rord extract``, the evaluation cache). Every distinct
keypoint is stored once (``rord.types.PointSet``):

* always D2-Net's fields: ``keypoints`` (N×3 x, y, scale), ``scores`` (N), ``descriptors`` (N×D,
  the first head's; zero rows for keypoints that head does not describe), plus ``image_size``
  (width, height) and ``group`` (4: descriptors with a cyclic orientation axis);
* with several named sets (heads, views such as ``rord@45``): ``head_names``, ``head_groups``, and
  per set ``index.<name>`` (K: the keypoints it describes, in its row order) and, for every set
  but the first, ``descriptors.<name>`` (K×D).

Readers take any D2-Net-style file (missing fields get defaults; 2-column keypoints get scale 1),
and rord's earlier layout that concatenated the sets (``head_index``). Nothing is unpickled.
"""

from __future__ import annotations

import io
import zipfile
from pathlib import Path

import numpy as np

from rord.conf import atomic_write_bytes
from rord.errors import RordError
from rord.types import Features, PointSet


def save_npz(path: str | Path, feats: Features | dict[str, Features] | PointSet) -> None:
    """Write one feature set, or several named ones (heads, views) over one keypoint set."""
    if isinstance(feats, Features):
        ps, named = PointSet.from_heads({"default": feats}), False
    elif isinstance(feats, PointSet):
        ps, named = feats, True
    else:
        ps, named = PointSet.from_heads(feats), True
    names = ps.names
    dims = {d.shape[1] for d in ps.descriptors.values() if len(d)}
    if len(dims) > 1:
        raise RordError(f"heads {names} have different descriptor sizes {sorted(dims)}")
    first = ps.features()
    fields = {
        "keypoints": ps.keypoints.astype(np.float32),
        "scores": ps.scores.astype(np.float32),
        "descriptors": first.descriptors.astype(np.float32),
        "image_size": np.array(ps.image_size, np.int32),
        "group": np.array(ps.groups[names[0]] if names else 1, np.int32),
    }
    if named and len(names) > 1:
        fields["head_names"] = np.array(names)
        fields["head_groups"] = np.array([ps.groups[n] for n in names], np.int32)
        for i, n in enumerate(names):
            fields[f"index.{n}"] = ps.index[n].astype(np.int32)
            if i:
                fields[f"descriptors.{n}"] = ps.descriptors[n].astype(np.float32)
    buf = io.BytesIO()
    np.savez(buf, **fields)
    atomic_write_bytes(path, buf.getvalue())


def _read(path: str | Path) -> dict[str, np.ndarray]:
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as e:
        raise RordError(f"cannot read features from {path}: {e}") from None


def _bad(path: str | Path, what: str) -> RordError:
    return RordError(f"cannot read features from {path}: {what}")


def _base(path: str | Path, z: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray, tuple]:
    """(keypoints N×3, scores N, image size) of a D2-Net-style file, checked."""
    if "keypoints" not in z or "descriptors" not in z:
        raise _bad(path, "no 'keypoints' or 'descriptors' array")
    kp = z["keypoints"]
    if kp.ndim != 2 or kp.shape[1] not in (2, 3, 4) or not np.issubdtype(kp.dtype, np.number):
        raise _bad(path, f"keypoints of shape {kp.shape} (expected N×2 or N×3)")
    if kp.shape[1] == 2:
        kp = np.concatenate([kp, np.ones((len(kp), 1), kp.dtype)], 1)
    scores = z["scores"] if "scores" in z else np.ones(len(kp), np.float32)
    if scores.shape != (len(kp),):
        raise _bad(path, f"scores of shape {scores.shape} for {len(kp)} keypoints")
    size = tuple(int(v) for v in np.ravel(z["image_size"])[:2]) if "image_size" in z else (0, 0)
    return kp[:, :3], scores, size


def _descriptors(path: str | Path, d: np.ndarray, n: int, what: str) -> np.ndarray:
    if d.ndim != 2 or len(d) != n or not np.issubdtype(d.dtype, np.number):
        raise _bad(path, f"{what} of shape {d.shape} for {n} keypoints (expected {n}×D)")
    return d


def load_npz(path: str | Path) -> Features:
    """The keypoints of a file as one feature set with its (first set's) descriptors."""
    z = _read(path)
    kp, scores, size = _base(path, z)
    desc = _descriptors(path, z["descriptors"], len(kp), "descriptors")
    group = int(z["group"]) if "group" in z and z["group"].size == 1 else 1
    return Features(kp, scores, desc, size, group)


def load_points(path: str | Path, default_head: str) -> PointSet:
    """A file as a ``PointSet``; a file without head names is one set called ``default_head``."""
    z = _read(path)
    if "head_names" not in z:
        return PointSet.from_heads({default_head: load_npz(path)})
    kp, scores, size = _base(path, z)
    names = [str(n) for n in z["head_names"].ravel()]
    groups = z["head_groups"].ravel().tolist() if "head_groups" in z else [1] * len(names)
    if len(groups) != len(names):
        raise _bad(path, f"{len(groups)} head_groups for {len(names)} head_names")
    if "head_index" in z:  # the earlier layout: the sets' rows concatenated
        allf = load_npz(path)
        hi = z["head_index"]
        if hi.shape != (len(kp),):
            raise _bad(path, f"head_index of shape {hi.shape} for {len(kp)} keypoints")
        return PointSet.from_heads(
            {
                n: Features(
                    allf.keypoints[hi == i],
                    allf.scores[hi == i],
                    allf.descriptors[hi == i],
                    size,
                    int(groups[i]),
                )
                for i, n in enumerate(names)
            }
        )
    first = _descriptors(path, z["descriptors"], len(kp), "descriptors")
    index, desc = {}, {}
    for i, n in enumerate(names):
        if f"index.{n}" not in z or (i and f"descriptors.{n}" not in z):
            raise _bad(path, f"no index.{n} / descriptors.{n} for head '{n}'")
        idx = z[f"index.{n}"].astype(np.int64)
        if idx.ndim != 1 or (len(idx) and (idx.min() < 0 or idx.max() >= len(kp))):
            raise _bad(path, f"index.{n} does not index the {len(kp)} keypoints")
        index[n] = idx
        desc[n] = first[idx] if i == 0 else _descriptors(path, z[f"descriptors.{n}"], len(idx), n)
    return PointSet(
        kp.astype(np.float32),
        scores.astype(np.float32),
        size,
        index,
        {n: d.astype(np.float32) for n, d in desc.items()},
        {n: int(g) for n, g in zip(names, groups)},
    )


def load_heads(path: str | Path, default_head: str) -> dict[str, Features]:
    """The named sets of a file as the matcher's ``{head: Features}``."""
    return load_points(path, default_head).to_heads()
