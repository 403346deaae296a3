"""HDF5 feature and match stores in hloc's layout: the file format, parts and their merge.

The pipelines that fill them (single process or Dask) are ``rord.pipelines.store`` and
``rord.pipelines.distributed``.

features.h5, one group per image name (its path relative to the image folder; '/' makes nested
groups, as in hloc):
    keypoints    N×2 float32   x right, y down, in pixels of the original image
    scales       N   float32   rord's third keypoint column (hloc ignores it)
    scores       N   float32
    descriptors  D×N float32 (float16 with --fp16), L2-normalised columns, as hloc stores them
    image_size   2   int32     (width, height)
    heads        N   int8      only for models with several heads: which head found each keypoint;
                               the head names are the file attribute ``heads`` (e.g. vanilla, rord)
Keypoint convention: the centre of the top-left pixel is (0, 0), the OpenCV / rord / hloc-h5
convention. COLMAP puts it at (0.5, 0.5); hloc adds 0.5 when it imports into COLMAP and so does
``rord.pipelines.colmap``. The convention is also written to the file attribute ``keypoint_origin``.

matches.h5, one group ``name0/name1`` per pair (names with '/' replaced by '-', as hloc's
``names_to_pair``): ``matches0`` (N0 int32, index into image 1's keypoints or -1) and
``matching_scores0`` (N0 float32, cosine similarity of the matched descriptors, 0 elsewhere).
With geometric verification only the inliers are kept; attributes ``num_matches`` (before
verification), ``num_inliers`` and ``geometry``, and a ``model`` dataset when one was estimated.
Stores of upright matchers behind the rotation front-end (kind ``upright-matches``) hold each
pair's matched points instead (``rord.pipelines.upright_store``).

Crash safety: results are written in small *parts* (``out.parts/*.h5``), each built under a
temporary name and renamed into place once complete, so a part is either whole or absent. The
final store is built as a temporary file from the previous store and the parts, then renamed over
``out``. A killed run therefore leaves a valid ``out`` (or none) plus whole parts; the next run
skips every image or pair already in either and merges them all. Dask workers
(``rord.pipelines.distributed``) write the same parts, so the sharded and single-process paths share
the merge and give identical stores.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
import sys
import uuid
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from rord.errors import RordError
from rord.types import Features, concat_heads

KEYPOINT_ORIGIN = "pixel-centre-at-integer (OpenCV/hloc-h5); COLMAP = this + 0.5"
LEAF = {"features": "keypoints", "matches": "matches0", "upright-matches": "keypoints0"}


def names_to_pair(name0: str, name1: str) -> str:
    """hloc's key of a pair in matches.h5."""
    return "/".join((name0.replace("/", "-"), name1.replace("/", "-")))


# -- reading and writing one image's features --------------------------------------------------
def write_features(
    f: h5py.Group, name: str, feats: dict[str, Features], fp16: bool = False
) -> None:
    """One image's features (all heads) as an hloc group under ``f``."""
    allf, head = concat_heads(feats)
    if len(allf) and allf.descriptors.shape[1] == 0:
        raise RordError("the heads' descriptors differ in size; they cannot share one store")
    g = f.create_group(name)
    g.create_dataset("keypoints", data=allf.keypoints[:, :2].astype(np.float32))
    g.create_dataset("scales", data=allf.keypoints[:, 2].astype(np.float32))
    g.create_dataset("scores", data=allf.scores.astype(np.float32))
    desc = allf.descriptors.T.astype(np.float16 if fp16 else np.float32)
    d = g.create_dataset("descriptors", data=np.ascontiguousarray(desc))
    group = int(getattr(allf, "group", 1))
    if group != 1:  # rows are C×group (cyclic orientation axis of equivariant nets)
        d.attrs["group"] = group
    g.create_dataset("image_size", data=np.asarray(allf.image_size, np.int32))
    if len(feats) > 1:
        g.create_dataset("heads", data=head.astype(np.int8))


def read_features(g: h5py.Group, head_names: Sequence[str]) -> dict[str, Features]:
    """An image group back as ``{head: Features}`` (float32 descriptors), in head order."""
    kp = g["keypoints"][()].astype(np.float32)
    sc = g["scales"][()] if "scales" in g else np.ones(len(kp), np.float32)
    kp3 = np.concatenate([kp, sc.astype(np.float32)[:, None]], 1)
    scores = g["scores"][()].astype(np.float32)
    dset = g["descriptors"]
    desc = dset[()].astype(np.float32).T
    size = tuple(int(v) for v in g["image_size"][()])
    group = int(dset.attrs.get("group", 1))
    allf = Features(kp3, scores, desc, size, **({"group": group} if group != 1 else {}))
    if len(head_names) <= 1:
        return {head_names[0] if head_names else "default": allf}
    head = g["heads"][()]
    return {h: allf.subset(np.flatnonzero(head == i)) for i, h in enumerate(head_names)}


class FeatureStore:
    """Read access to a features.h5 written by rord: names, and per image ``{head: Features}``."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise RordError(f"feature store not found: {self.path}")
        try:
            self.file = h5py.File(self.path, "r")
        except OSError as e:
            raise RordError(f"cannot open feature store {self.path}: {e}") from None
        self.meta = _read_meta(self.file)
        if self.meta.get("kind", "features") != "features":
            self.file.close()
            raise RordError(f"{self.path} is not a feature store")
        heads = self.file.attrs.get("heads")
        self.head_names = [str(h) for h in heads] if heads is not None else ["default"]
        self._names: list[str] | None = None

    def names(self) -> list[str]:
        if self._names is None:
            self._names = sorted(list_items(self.file, "features"))
        return self._names

    def __contains__(self, name: str) -> bool:
        return name in self.file and "keypoints" in self.file[name]

    def __len__(self) -> int:
        return len(self.names())

    def read(self, name: str) -> dict[str, Features]:
        if name not in self:
            raise RordError(f"image '{name}' is not in {self.path}")
        return read_features(self.file[name], self.head_names)

    def close(self) -> None:
        self.file.close()

    def __enter__(self) -> FeatureStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def read_matches(path: str | Path, name0: str, name1: str) -> tuple[np.ndarray, np.ndarray]:
    """(K×2 keypoint indices, K scores) of a pair, in either order, as hloc's get_matches."""
    with h5py.File(path, "r") as f:
        key, rev = names_to_pair(name0, name1), False
        if key not in f:
            key, rev = names_to_pair(name1, name0), True
            if key not in f:
                raise RordError(f"pair ({name0}, {name1}) is not in {path}")
        m0 = f[key]["matches0"][()]
        sc = f[key]["matching_scores0"][()]
    idx = np.flatnonzero(m0 >= 0)
    m = np.stack([idx, m0[idx]], -1)
    return (m[:, ::-1] if rev else m), sc[idx]


# -- parts and merging -------------------------------------------------------------------------
def list_items(f: h5py.Group, kind: str) -> list[str]:
    """Names of the image (or pair) groups in a file: groups holding the kind's leaf dataset."""
    leaf = LEAF[kind]
    out: list[str] = []

    def visit(name: str, obj: Any) -> None:
        if isinstance(obj, h5py.Dataset) and name.rsplit("/", 1)[-1] == leaf and "/" in name:
            out.append(name[: -len(leaf) - 1])

    f.visititems(visit)
    return out


def _read_meta(f: h5py.Group) -> dict:
    raw = f.attrs.get("rord_meta")
    return json.loads(raw) if raw is not None else {}


def _write_meta(f: h5py.File, meta: dict) -> None:
    f.attrs["rord_meta"] = json.dumps(meta, sort_keys=True)
    f.attrs["rord_kind"] = meta["kind"]
    if meta["kind"] == "features":
        f.attrs["heads"] = list(meta["heads"])
        f.attrs["keypoint_origin"] = KEYPOINT_ORIGIN
        f.attrs["descriptor_layout"] = "D x N"


def parts_dir(out: str | Path) -> Path:
    out = Path(out)
    return out.with_name(out.name + ".parts")


def part_name(kind: str, first: int, items: Sequence[str]) -> str:
    """Deterministic name of the part holding ``items`` (first = index in the full list)."""
    digest = hashlib.sha1("\n".join(items).encode()).hexdigest()[:10]
    return f"{kind[0]}{first:08d}-{len(items)}-{digest}.h5"


def _fsync_path(path: Path) -> None:
    with open(path, "rb") as fh:
        os.fsync(fh.fileno())


def _fsync_dir(path: Path) -> None:
    with contextlib.suppress(OSError):
        fd = os.open(path, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def write_part(directory: Path, name: str, meta: dict, fill: Callable[[h5py.File], None]) -> Path:
    """Build a part under a temporary name, fsync it, then rename it into place (all or nothing)."""
    directory.mkdir(parents=True, exist_ok=True)
    final = directory / name
    tmp = directory / f".{name}.{os.getpid()}.{uuid.uuid4().hex[:8]}.tmp"
    try:
        with h5py.File(tmp, "w") as f:
            _write_meta(f, meta)
            fill(f)
        _fsync_path(tmp)
        os.replace(tmp, final)
        _fsync_dir(directory)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise
    return final


@contextlib.contextmanager
def store_lock(out: str | Path) -> Iterator[None]:
    """One writer per store: an advisory lock (released by the OS even if the process is killed).

    Under it, temporary files of a merge that was killed are swept. The small lock file stays
    (removing it would let two later runs lock different files).
    """
    import fcntl  # POSIX only: imported where stores are written, not wherever they are read

    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fh = open(out.with_name(f".{out.name}.lock"), "a")  # held for the whole block
    try:
        try:
            fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            raise RordError(f"another rord process is writing {out}") from None
        for t in out.parent.glob(f".{out.name}.*.tmp"):
            with contextlib.suppress(OSError):
                t.unlink()
        yield
    finally:
        fh.close()


def scan_done(out: Path, meta: dict) -> set[str]:
    """Items already in ``out`` or in its whole parts; options must match the earlier run's."""
    kind = meta["kind"]
    done: set[str] = set()
    if out.exists():
        try:
            with h5py.File(out, "r") as f:
                _check_meta(_read_meta(f), meta, out)
                done.update(list_items(f, kind))
        except OSError as e:
            raise RordError(f"cannot open existing {out} to resume ({e}); remove it") from None
    pd = parts_dir(out)
    if pd.is_dir():
        for p in sorted(pd.glob("*.h5")):
            try:
                with h5py.File(p, "r") as f:
                    _check_meta(_read_meta(f), meta, out)
                    done.update(list_items(f, kind))
            except OSError:  # cannot happen to a renamed part, unless the disk lost it
                print(f"warning: unreadable part {p} removed; its work is redone", file=sys.stderr)
                p.unlink()
    return done


def _check_meta(found: dict, meta: dict, out: Path) -> None:
    if json.dumps(found, sort_keys=True) != json.dumps(meta, sort_keys=True):
        meta = json.loads(json.dumps(meta))
        diff = sorted(k for k in set(found) | set(meta) if found.get(k) != meta.get(k))
        raise RordError(
            f"{out} (or {parts_dir(out).name}) was written with other options ({', '.join(diff)}); "
            "use the same options or another --out"
        )


def merge_parts(out: Path, meta: dict) -> int:
    """Publish ``out`` = previous ``out`` + every whole part, each item once; returns #items added.

    Items are inserted in sorted order whatever part they come from, so a sharded run and a
    single-process run (or a resumed one) build the same file.
    """
    out = Path(out)
    kind = meta["kind"]
    pd = parts_dir(out)
    parts = sorted(pd.glob("*.h5")) if pd.is_dir() else []
    if not parts and out.exists():
        _cleanup_parts(pd)
        return 0
    tmp = out.with_name(f".{out.name}.{os.getpid()}.{uuid.uuid4().hex[:8]}.tmp")
    added = 0
    try:
        if out.exists():
            shutil.copyfile(out, tmp)
            dst = h5py.File(tmp, "a")
            have = set(list_items(dst, kind))
        else:
            dst = h5py.File(tmp, "w")
            _write_meta(dst, meta)
            have = set()
        with dst:
            source: dict[str, Path] = {}
            for p in parts:
                with h5py.File(p, "r") as f:
                    _check_meta(_read_meta(f), meta, out)
                    for item in list_items(f, kind):
                        if item not in have and item not in source:
                            source[item] = p
            cur_path, cur = None, None
            try:
                for item in sorted(source):
                    if source[item] != cur_path:
                        if cur is not None:
                            cur.close()
                        cur_path, cur = source[item], h5py.File(source[item], "r")
                    _copy_group(cur[item], dst.create_group(item))
                    added += 1
            finally:
                if cur is not None:
                    cur.close()
        _fsync_path(tmp)
        os.replace(tmp, out)
        _fsync_dir(out.parent)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise
    for p in parts:
        p.unlink()
    _cleanup_parts(pd)
    return added


def _copy_group(src: h5py.Group, dst: h5py.Group) -> None:
    """Rewrite a group's content (not H5Ocopy, whose result depends on how the source was built),
    so the merged file depends only on what is stored and in which order."""
    for k, v in src.attrs.items():
        dst.attrs[k] = v
    for k, obj in src.items():
        if isinstance(obj, h5py.Group):
            _copy_group(obj, dst.create_group(k))
        else:
            d = dst.create_dataset(k, data=obj[()])
            for a, v in obj.attrs.items():
                d.attrs[a] = v


def _cleanup_parts(pd: Path) -> None:
    if not pd.is_dir():
        return
    for t in pd.glob(".*.tmp"):  # left by a writer that was killed mid-part
        with contextlib.suppress(OSError):
            t.unlink()
    with contextlib.suppress(OSError):
        pd.rmdir()


def write_match(f: h5py.Group, key: str, res: dict, geometry: str) -> None:
    g = f.create_group(key)
    g.create_dataset("matches0", data=res["matches0"])
    g.create_dataset("matching_scores0", data=res["matching_scores0"])
    g.attrs["num_matches"] = res["num_matches"]
    g.attrs["num_inliers"] = res["num_inliers"]
    g.attrs["geometry"] = geometry
    if res["model"] is not None:
        g.create_dataset("model", data=np.asarray(res["model"], np.float64))
