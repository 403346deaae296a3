"""HDF5 feature and match stores in hloc's layout: the file format, parts and their merge.

The pipelines that fill them (single process or Dask) are ``rord.pipelines.stores``.

This module is one piece: the file format — datasets, metadata and its check, the parts and their merge, the
lock — is read and written by the same layout constants and checks; a reader apart from its
writer could drift from it unnoticed.

features.h5, one group per image name (its path relative to the image folder; '/' makes nested
groups, as in hloc). Every distinct keypoint is stored once (``rord.types.PointSet``), so
keypoint indices map one-to-one onto hloc's and COLMAP's:
    keypoints    N×2 float32   x right, y down, in pixels of the original image
    scales       N   float32   rord's third keypoint column (hloc ignores it)
    scores       N   float32
    descriptors  D×N float32 (float16 with --fp16), L2-normalised columns, as hloc stores them:
                               the first head's (zero columns for keypoints it does not describe;
                               then gzip-compressed, HDF5's standard filter)
    image_size   2   int32     (width, height)
  only for models with several heads or views (their names, in order: the file attribute
  ``heads``, e.g. vanilla, rord, vanilla@45, rord@45):
    index.<name>        K int32      the keypoints set <name> describes, in its row order
    descriptors.<name>  D×K          that set's descriptors (every set but the first)
  The default model's heads and views describe the same DoG points (its 45° views only the K < N
  inside the turned, cropped canvas); with D2 detection each set finds its own points.
Keypoint convention: the centre of the top-left pixel is (0, 0), the OpenCV / rord / hloc-h5
convention. COLMAP puts it at (0.5, 0.5); hloc adds 0.5 when it imports into COLMAP and so does
``rord.pipelines.colmap``. The convention is also written to the file attribute ``keypoint_origin``.

matches.h5, one group ``name0/name1`` per pair (names with '/' replaced by '-', as hloc's
``names_to_pair``): ``matches0`` (N0 int32, index into image 1's keypoints or -1) and
``matching_scores0`` (N0 float32, cosine similarity of the matched descriptors, 0 elsewhere).
With geometric verification only the inliers are kept; attributes ``num_matches`` (before
verification), ``num_inliers`` and ``geometry``, and a ``model`` dataset when one was estimated.
A matcher may add its own per-pair datasets and attributes (``write_match``: ``res["datasets"]``,
``res["attrs"]``).

Both files carry the attribute ``rord_meta``: JSON of everything that decides their content (the
extractor's resolved options, each weights file's SHA-256 and the parameters' hash; the
matcher's ensemble and verification options). A run resumes a store only with the same; else it
stops with a one-line error naming the first differences.

Failures: an image (or pair) that could not be processed is recorded with its reason in the
group ``.rord_failed`` (attributes only, no datasets, so hloc's readers never see it; no image
name starts with '.'), and not retried by a resumed run unless asked (``--retry-failed``).

Stores of upright matchers behind the rotation front-end (kind ``upright-matches``) hold each
pair's matched points instead (``rord.pipelines.stores.upright``).

Crash safety: results are written in small *parts* (``out.parts/*.h5``), each built under a
temporary name and renamed into place once complete, so a part is either whole or absent. The
final store is built as a temporary file from the previous store and the parts, then renamed over
``out``. A killed run therefore leaves a valid ``out`` (or none) plus whole parts; the next run
skips every image or pair already in either and merges them all. Dask workers
(``rord.pipelines.stores.distributed``) write the same parts, so the sharded and single-process paths share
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
from rord.types import Features, PointSet

KEYPOINT_ORIGIN = "pixel-centre-at-integer (OpenCV/hloc-h5); COLMAP = this + 0.5"
LEAF = {"features": "keypoints", "matches": "matches0", "upright-matches": "keypoints0"}
FAILED = ".rord_failed"  # group of attributes: JSON lists of [item, reason]
_FAILED_CHUNK = 32_000  # bytes of JSON per attribute (HDF5 attributes stay below 64 KiB)
_REASON_CHARS = 300


def names_to_pair(name0: str, name1: str) -> str:
    """hloc's key of a pair in matches.h5."""
    return "/".join((name0.replace("/", "-"), name1.replace("/", "-")))


# -- reading and writing one image's features --------------------------------------------------
def write_features(
    f: h5py.Group, name: str, feats: dict[str, Features] | PointSet, fp16: bool = False
) -> None:
    """One image's features (all heads and views, over one keypoint set) as an hloc group."""
    ps = feats if isinstance(feats, PointSet) else PointSet.from_heads(feats)
    names = ps.names
    dims = {d.shape[1] for d in ps.descriptors.values() if len(d)}
    if len(dims) > 1:
        raise RordError("the heads' descriptors differ in size; they cannot share one store")
    dtype = np.float16 if fp16 else np.float32
    g = f.create_group(name)
    g.create_dataset("keypoints", data=ps.keypoints[:, :2].astype(np.float32))
    g.create_dataset("scales", data=ps.keypoints[:, 2].astype(np.float32))
    g.create_dataset("scores", data=ps.scores.astype(np.float32))
    first = ps.features()
    # where the first set misses keypoints (heads detecting separately, as with D2 detection) its
    # D×N descriptors are mostly zero columns: gzip (HDF5's standard filter) stores them in ~1/5
    sparse = len(names) > 1 and len(np.unique(ps.index[names[0]])) < len(ps)
    packed = {"compression": "gzip", "compression_opts": 1, "shuffle": True} if sparse else {}
    d = g.create_dataset(
        "descriptors", data=np.ascontiguousarray(first.descriptors.T.astype(dtype)), **packed
    )
    if first.group != 1:  # rows are C×group (cyclic orientation axis of equivariant nets)
        d.attrs["group"] = first.group
    g.create_dataset("image_size", data=np.asarray(ps.image_size, np.int32))
    if len(names) > 1:
        for i, n in enumerate(names):
            g.create_dataset(f"index.{n}", data=ps.index[n].astype(np.int32))
            if i == 0:
                continue
            dn = g.create_dataset(
                f"descriptors.{n}", data=np.ascontiguousarray(ps.descriptors[n].T.astype(dtype))
            )
            if ps.groups[n] != 1:
                dn.attrs["group"] = ps.groups[n]


def _dataset(g: h5py.Group, key: str, where: str) -> np.ndarray:
    obj = g.get(key)
    if not isinstance(obj, h5py.Dataset):
        raise RordError(f"{where}: no '{key}' dataset")
    value = obj[()]
    if not isinstance(value, np.ndarray) or not np.issubdtype(value.dtype, np.number):
        raise RordError(f"{where}: '{key}' is not a numeric array")
    return value


def _shape(value: np.ndarray, shape: tuple, key: str, where: str) -> np.ndarray:
    """``value`` when its shape matches ``shape`` (None: any size), else a one-line error."""
    ok = value.ndim == len(shape) and all(s is None or s == v for s, v in zip(shape, value.shape))
    if not ok:
        want = "×".join("?" if s is None else str(s) for s in shape)
        raise RordError(f"{where}: '{key}' has shape {value.shape}, expected {want}")
    return value


def read_points(g: h5py.Group, head_names: Sequence[str], where: str = "") -> PointSet:
    """An image group back as a ``PointSet`` (float32 descriptors), shapes checked."""
    where = where or g.name
    kp = _shape(_dataset(g, "keypoints", where), (None, 2), "keypoints", where)
    n = len(kp)
    sc = (
        _shape(_dataset(g, "scales", where), (n,), "scales", where)
        if "scales" in g
        else np.ones(n, np.float32)
    )
    kp3 = np.concatenate([kp.astype(np.float32), sc.astype(np.float32)[:, None]], 1)
    scores = _shape(_dataset(g, "scores", where), (n,), "scores", where).astype(np.float32)
    desc = _shape(_dataset(g, "descriptors", where), (None, n), "descriptors", where)
    desc = desc.astype(np.float32).T
    size = tuple(
        int(v) for v in _shape(_dataset(g, "image_size", where), (2,), "image_size", where)
    )
    group = int(g["descriptors"].attrs.get("group", 1))
    names = list(head_names) or ["default"]
    if len(names) == 1:
        return PointSet.from_heads({names[0]: Features(kp3, scores, desc, size, group)})
    if "heads" in g:  # the earlier layout: the sets' rows concatenated, ``heads`` per row;
        # its rows stay the keypoints (matches index the file's own ``keypoints``)
        head = _shape(_dataset(g, "heads", where), (n,), "heads", where)
        index = {h: np.flatnonzero(head == i) for i, h in enumerate(names)}
        return PointSet(
            kp3,
            scores,
            size,
            index,
            {h: desc[i] for h, i in index.items()},
            dict.fromkeys(names, group),
        )
    index, descs, groups = {}, {}, {}
    for i, h in enumerate(names):
        idx = _shape(_dataset(g, f"index.{h}", where), (None,), f"index.{h}", where)
        idx = idx.astype(np.int64)
        if len(idx) and (idx.min() < 0 or idx.max() >= n):
            raise RordError(f"{where}: 'index.{h}' does not index the {n} keypoints")
        index[h] = idx
        if i == 0:
            descs[h], groups[h] = desc[idx], group
            continue
        key = f"descriptors.{h}"
        dh = _shape(_dataset(g, key, where), (desc.shape[1], len(idx)), key, where)
        descs[h] = dh.astype(np.float32).T
        groups[h] = int(g[key].attrs.get("group", 1))
    return PointSet(kp3, scores, size, index, descs, groups)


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
        try:
            self.meta = _read_meta(self.file, self.path)
        except RordError:
            self.file.close()
            raise
        if self.meta.get("kind", "features") != "features":
            self.file.close()
            raise RordError(f"{self.path} is not a feature store")
        heads = self.file.attrs.get("heads")
        if heads is not None and (np.ndim(heads) != 1 or len(heads) == 0):
            self.file.close()
            raise RordError(f"{self.path}: its 'heads' attribute is not a list of head names")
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
        return self.read_points(name).to_heads()

    def read_points(self, name: str) -> PointSet:
        if name not in self:
            raise RordError(f"image '{name}' is not in {self.path}")
        return read_points(self.file[name], self.head_names, f"{self.path}: image '{name}'")

    def close(self) -> None:
        self.file.close()

    def __enter__(self) -> FeatureStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def read_matches(path: str | Path, name0: str, name1: str) -> tuple[np.ndarray, np.ndarray]:
    """(K×2 keypoint indices, K scores) of a pair, in either order, as hloc's get_matches."""
    try:
        f = h5py.File(path, "r")
    except OSError as e:
        raise RordError(f"cannot open match store {path}: {e}") from None
    with f:
        key, rev = names_to_pair(name0, name1), False
        if key not in f:
            key, rev = names_to_pair(name1, name0), True
            if key not in f:
                raise RordError(f"pair ({name0}, {name1}) is not in {path}")
        where = f"{path}: pair '{key}'"
        m0 = _shape(_dataset(f[key], "matches0", where), (None,), "matches0", where)
        sc = _shape(
            _dataset(f[key], "matching_scores0", where), (len(m0),), "matching_scores0", where
        )
    if not np.issubdtype(m0.dtype, np.integer):
        raise RordError(f"{path}: pair '{key}': 'matches0' is not an integer array")
    idx = np.flatnonzero(m0 >= 0)
    m = np.stack([idx, m0[idx]], -1)
    return (m[:, ::-1] if rev else m), sc[idx]


def match_counts(path: str | Path, pairs: Sequence[tuple[str, str]]) -> dict[frozenset, int]:
    """{name0, name1} → how many matches the store holds for each of ``pairs`` it has (its
    ``num_matches``; pairs not in it are left out)."""
    out: dict[frozenset, int] = {}
    with h5py.File(path, "r") as f:
        for a, b in pairs:
            for key in (names_to_pair(a, b), names_to_pair(b, a)):
                if key in f and "matches0" in f[key]:
                    g = f[key]
                    n = g.attrs.get("num_matches")
                    out[frozenset((a, b))] = (
                        int((g["matches0"][()] >= 0).sum()) if n is None else int(n)
                    )
                    break
    return out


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


def _read_meta(f: h5py.Group, where: str | Path | None = None) -> dict:
    raw = f.attrs.get("rord_meta")
    if raw is None:
        return {}
    try:
        meta = json.loads(raw.decode() if isinstance(raw, bytes) else raw)
    except (TypeError, ValueError, UnicodeDecodeError):
        meta = None
    if not isinstance(meta, dict):
        raise RordError(
            f"{where or f.filename}: its rord_meta attribute is not rord's JSON (a damaged or "
            "foreign file); use a new --out"
        )
    return meta


def read_failed(f: h5py.Group) -> dict[str, str]:
    """The failures recorded in a store or part: {item: reason}."""
    g = f.get(FAILED)
    out: dict[str, str] = {}
    if not isinstance(g, h5py.Group):
        return out
    for k in sorted(g.attrs):
        try:
            raw = g.attrs[k]
            rows = json.loads(raw.decode() if isinstance(raw, bytes) else raw)
            out.update({str(n): str(r) for n, r in rows})
        except (TypeError, ValueError, UnicodeDecodeError):
            raise RordError(f"{f.file.filename}: damaged failure record ({FAILED}/{k})") from None
    return out


def write_failed(f: h5py.Group, failed: dict[str, str]) -> None:
    """Replace the failure record by ``failed`` (sorted, in attribute chunks below 64 KiB)."""
    if FAILED in f:
        del f[FAILED]
    if not failed:
        return
    g = f.create_group(FAILED)
    chunk: list[list[str]] = []
    size, k = 0, 0
    for name in sorted(failed):
        row = [name, str(failed[name])[:_REASON_CHARS]]
        n = len(json.dumps(row).encode())
        if chunk and size + n > _FAILED_CHUNK:
            g.attrs[f"{k:06d}"] = json.dumps(chunk)
            chunk, size, k = [], 0, k + 1
        chunk.append(row)
        size += n
    g.attrs[f"{k:06d}"] = json.dumps(chunk)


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


def write_part(
    directory: Path,
    name: str,
    meta: dict,
    fill: Callable[[h5py.File], None],
    failed: dict[str, str] | None = None,
) -> Path:
    """Build a part under a temporary name, fsync it, then rename it into place (all or nothing).

    ``failed``: items of this part that could not be processed, with their reasons."""
    directory.mkdir(parents=True, exist_ok=True)
    final = directory / name
    tmp = directory / f".{name}.{os.getpid()}.{uuid.uuid4().hex[:8]}.tmp"
    try:
        with h5py.File(tmp, "w") as f:
            _write_meta(f, meta)
            fill(f)
            write_failed(f, failed or {})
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


def scan(out: Path, meta: dict) -> tuple[set[str], dict[str, str]]:
    """(items done, {item: reason} of items that failed) in ``out`` and its whole parts; the
    options must match the earlier run's. An item done in one place is not a failure."""
    kind = meta["kind"]
    done: set[str] = set()
    failed: dict[str, str] = {}
    if out.exists():
        try:
            with h5py.File(out, "r") as f:
                _check_meta(_read_meta(f, out), meta, out)
                done.update(list_items(f, kind))
                failed.update(read_failed(f))
        except OSError as e:
            raise RordError(f"cannot open existing {out} to resume ({e}); remove it") from None
    pd = parts_dir(out)
    if pd.is_dir():
        for p in sorted(pd.glob("*.h5")):
            try:
                with h5py.File(p, "r") as f:
                    _check_meta(_read_meta(f, p), meta, out)
                    done.update(list_items(f, kind))
                    failed.update(read_failed(f))
            except OSError:  # cannot happen to a renamed part, unless the disk lost it
                print(f"warning: unreadable part {p} removed; its work is redone", file=sys.stderr)
                p.unlink()
    return done, {k: v for k, v in failed.items() if k not in done}


def _flatten(obj: Any, path: str = "") -> dict[str, Any]:
    if isinstance(obj, dict):
        out: dict[str, Any] = {}
        for k in sorted(obj):
            out.update(_flatten(obj[k], f"{path}.{k}" if path else str(k)))
        return out or {path: {}}
    if path.rsplit(".", 1)[-1] == "weights":  # files are shown whole: name (sha256 …)
        return {path: obj}
    if isinstance(obj, list) and any(isinstance(v, (dict, list)) for v in obj):
        out = {}
        for i, v in enumerate(obj):
            out.update(_flatten(v, f"{path}[{i}]"))
        return out or {path: []}
    return {path: obj}


def _show(v: Any) -> str:
    if v is None:
        return "none"
    if isinstance(v, list) and v and all(isinstance(w, dict) and "sha256" in w for w in v):
        return " + ".join(f"{w.get('file')} (sha256 {str(w['sha256'])[:12]}…)" for w in v)
    if isinstance(v, str) and len(v) > 16 and all(c in "0123456789abcdef" for c in v):
        return v[:12] + "…"  # a hash
    return json.dumps(v) if not isinstance(v, str) else v


def meta_difference(found: dict, meta: dict, limit: int = 3) -> str | None:
    """'max_keypoints=100, this run has 2048' for the first differing options, or None."""
    a, b = _flatten(found), _flatten(json.loads(json.dumps(meta)))
    keys = [
        k
        for k in sorted(set(a) | set(b), key=lambda k: (k.count("."), k))
        if a.get(k, "∅") != b.get(k, "∅")
    ]
    if not keys:
        return None
    if "weights" in keys:  # other files: that the parameters differ too says nothing more
        keys = [k for k in keys if k != "parameters_sha256"]
    last = [k.rsplit(".", 1)[-1] for k in keys]

    def label(k: str, short: str) -> str:
        return short if last.count(short) == 1 and "[" not in short else k

    shown = keys[:limit]
    was = ", ".join(f"{label(k, s)}={_show(a.get(k))}" for k, s in zip(shown, last))
    now = ", ".join(
        (_show(b.get(k)) if len(shown) == 1 else f"{label(k, s)}={_show(b.get(k))}")
        for k, s in zip(shown, last)
    )
    more = f" (and {len(keys) - limit} more)" if len(keys) > limit else ""
    return f"was written with {was}{more}, this run has {now}"


def _check_meta(found: dict, meta: dict, out: Path) -> None:
    diff = meta_difference(found, meta)
    if diff is not None:
        raise RordError(f"{out.name} {diff}; use a new --out or the same options")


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
            failed = read_failed(dst)
            source: dict[str, Path] = {}
            for p in parts:
                with h5py.File(p, "r") as f:
                    _check_meta(_read_meta(f, p), meta, out)
                    failed.update(read_failed(f))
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
            done = have | set(source)
            failed = {k: v for k, v in failed.items() if k not in done}
            if failed or FAILED in dst:
                write_failed(dst, failed)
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
            filters = {}
            if obj.compression is not None:  # keep a compressed dataset compressed
                filters = {
                    "compression": obj.compression,
                    "compression_opts": obj.compression_opts,
                    "shuffle": obj.shuffle,
                    "chunks": obj.chunks,
                }
            d = dst.create_dataset(k, data=obj[()], **filters)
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
    """One pair's group: ``matches0``, ``matching_scores0``, the counts, the model, and whatever
    per-pair ``res["datasets"]`` (name → array) and ``res["attrs"]`` (name → value) a matcher
    adds (e.g. an estimated rotation)."""
    g = f.create_group(key)
    g.create_dataset("matches0", data=res["matches0"])
    g.create_dataset("matching_scores0", data=res["matching_scores0"])
    g.attrs["num_matches"] = res["num_matches"]
    g.attrs["num_inliers"] = res["num_inliers"]
    g.attrs["geometry"] = geometry
    if res["model"] is not None:
        g.create_dataset("model", data=np.asarray(res["model"], np.float64))
    for k, v in (res.get("datasets") or {}).items():
        g.create_dataset(k, data=np.asarray(v))
    for k, v in (res.get("attrs") or {}).items():
        g.attrs[k] = v
