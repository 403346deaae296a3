"""HDF5 feature and match stores in hloc's layout, filled by rord over many images.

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
``rord.colmap``. The convention is also written to the file attribute ``keypoint_origin``.

matches.h5, one group ``name0/name1`` per pair (names with '/' replaced by '-', as hloc's
``names_to_pair``): ``matches0`` (N0 int32, index into image 1's keypoints or -1) and
``matching_scores0`` (N0 float32, cosine similarity of the matched descriptors, 0 elsewhere).
With geometric verification only the inliers are kept; attributes ``num_matches`` (before
verification), ``num_inliers`` and ``geometry``, and a ``model`` dataset when one was estimated.

Crash safety: results are written in small *parts* (``out.parts/*.h5``), each built under a
temporary name and renamed into place once complete, so a part is either whole or absent. The
final store is built as a temporary file from the previous store and the parts, then renamed over
``out``. A killed run therefore leaves a valid ``out`` (or none) plus whole parts; the next run
skips every image or pair already in either and merges them all. Dask workers
(``rord.distributed``) write the same parts, so the sharded and single-process paths share
the merge and give identical stores.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
import sys
import time
import uuid
from collections import OrderedDict
from collections.abc import Callable, Iterable, Iterator, Sequence
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from rord.errors import RordError
from rord.features import Features, concat_heads

KEYPOINT_ORIGIN = "pixel-centre-at-integer (OpenCV/hloc-h5); COLMAP = this + 0.5"
IMAGE_EXTS = {".jpg", ".jpeg", ".png", ".ppm", ".pgm", ".pnm", ".bmp", ".tif", ".tiff", ".webp"}
FLUSH_SECONDS = 30.0  # a part is written at least this often, so a kill loses little work
LEAF = {"features": "keypoints", "matches": "matches0"}


# -- image lists ---------------------------------------------------------------------------
def list_images(
    images: str | Path | None, inputs: Sequence[str] | None = None
) -> tuple[Path, list[str]]:
    """(root, names): the images of a folder (recursive), of a text list, or given as files.

    Names are paths relative to ``root`` with '/' separators; they become the store's keys. A
    list's relative lines are read from the list's folder.
    """
    if images is not None and inputs:
        raise RordError("give images either as files or with --images, not both")
    if images is None:
        if not inputs:
            raise RordError("no images given (--images DIR|LIST or image files)")
        paths = [Path(p).absolute() for p in inputs]
        for p in paths:
            if not p.is_file():
                raise RordError(f"image not found: {p}")
        root = Path(os.path.commonpath([str(p.parent) for p in paths]))
    else:
        src = Path(images)
        if src.is_dir():
            root = src.absolute()
            paths = sorted(
                p
                for p in root.rglob("*")
                if p.suffix.lower() in IMAGE_EXTS
                and p.is_file()
                and not any(part.startswith(".") for part in p.relative_to(root).parts)
            )
            if not paths:
                raise RordError(f"no images ({', '.join(sorted(IMAGE_EXTS))}) found in {src}")
        elif src.is_file():
            base = src.absolute().parent
            lines = [ln.strip() for ln in src.read_text().splitlines()]
            paths = [base / ln for ln in lines if ln and not ln.startswith("#")]
            if not paths:
                raise RordError(f"image list {src} is empty")
            missing = [p for p in paths if not p.is_file()]
            if missing:
                raise RordError(f"{len(missing)} image(s) of {src} not found, e.g. {missing[0]}")
            paths = [Path(os.path.normpath(p)) for p in paths]
            parents = [str(p.parent) for p in paths]
            root = (
                base
                if all(_is_under(p, base) for p in paths)
                else Path(os.path.commonpath(parents))
            )
        else:
            raise RordError(f"--images: no such folder or list file: {src}")
    names = [p.relative_to(root).as_posix() for p in paths]
    dup = _first_duplicate(names)
    if dup is not None:
        raise RordError(f"image '{dup}' is listed twice")
    return root, names


def _is_under(p: Path, base: Path) -> bool:
    try:
        p.relative_to(base)
        return True
    except ValueError:
        return False


def _first_duplicate(items: Iterable[str]) -> str | None:
    seen: set[str] = set()
    for x in items:
        if x in seen:
            return x
        seen.add(x)
    return None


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
    import fcntl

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


# -- extraction ----------------------------------------------------------------------------
def extractor_meta(extractor: Any, model: str, weights: Sequence[str] | None, fp16: bool) -> dict:
    """What decides the features' values: a store resumes only with the same."""
    from rord.features import DenseExtractor, OpenCVExtractor

    parts = getattr(extractor, "parts", [extractor])
    confs = []
    for p in parts:
        conf = {k: v for k, v in getattr(p, "conf", {}).items() if k != "device"}
        if isinstance(p, DenseExtractor):
            conf["precision"] = p.precision
            conf["net"] = type(p.net).__name__
        elif isinstance(p, OpenCVExtractor):
            conf["opencv"] = p.kind
        confs.append(conf)
    return {
        "kind": "features",
        "model": model,
        "weights": [Path(w).name for w in weights or []],
        "heads": list(extractor.heads),
        "extractor": confs,
        "fp16": bool(fp16),
    }


def _batchable(extractor: Any) -> bool:
    """Single-scale plain dense nets with D2 detection; the rest goes through ``extract``."""
    from rord.features import DenseExtractor

    return (
        isinstance(extractor, DenseExtractor)
        and not extractor.conf["multiscale"]
        and extractor.conf["detector"] == "d2"
        and not getattr(extractor, "pad_to", 0)
        and getattr(extractor, "group", 1) == 1
    )


class _ImageDataset:
    """Decoding (and, for dense single-scale nets, resizing + normalising) in loader workers."""

    def __init__(self, root: Path, names: Sequence[str], extractor: Any) -> None:
        self.root, self.names = Path(root), list(names)
        self.dense = _batchable(extractor)
        if self.dense:
            c = extractor.conf
            self.max_edge, self.max_sum = c["max_edge"], c["max_sum_edges"]
            self.mode = c["preprocessing"] or extractor.net.preprocessing

    def __len__(self) -> int:
        return len(self.names)

    def __getitem__(self, i: int) -> dict:
        import cv2

        from rord.features import bounded_size, preprocess
        from rord.image_io import read_image

        name = self.names[i]
        try:
            rgb = read_image(self.root / name)
        except RordError as e:
            return {"name": name, "error": str(e)}
        if not self.dense:
            return {"name": name, "rgb": rgb, "error": None}
        h0, w0 = rgb.shape[:2]
        f = bounded_size(w0, h0, self.max_edge, self.max_sum)
        if f < 1.0:  # as DenseExtractor.extract does
            rgb = cv2.resize(rgb, (round(w0 * f), round(h0 * f)), interpolation=cv2.INTER_AREA)
        return {
            "name": name,
            "x": preprocess(rgb, self.mode),
            "size": (w0, h0),
            "f": f,
            "error": None,
        }


def _identity(x: Any) -> Any:
    return x


def _loader_init(_: int) -> None:
    import cv2
    import torch

    torch.set_num_threads(1)
    cv2.setNumThreads(1)


def default_loader_workers(n_images: int) -> int:
    """Decoding processes: one on small machines, up to 4 on big ones (a GPU net outruns one).

    None below 100 images: starting one takes 1-5 s (it imports torch; 2 shared cores) and saves
    one decode per image (~10 ms for a 640×480 PNG, ~50 ms at 1600 px).
    """
    if n_images < 100:
        return 0
    ncpu = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return 1 if (ncpu or 1) <= 4 else min(4, (ncpu or 1) // 4)


def iter_extract(
    extractor: Any,
    root: Path,
    names: Sequence[str],
    batch_size: int | None = None,
    num_workers: int | None = None,
) -> Iterator[tuple[str, dict[str, Features] | None, str | None]]:
    """Yield (name, {head: Features} or None, error or None) for every image, in any order.

    Dense single-scale nets run in fixed-size batches of same-shaped images (default 8 on GPU;
    1 on CPU, where batching is no faster); everything else image by image. Results equal
    ``extractor.extract(read_image(path))`` (tested); on CPU they are bit-identical.
    """
    from torch.utils.data import DataLoader

    dense = _batchable(extractor)
    if batch_size is None:
        batch_size = 8 if dense and extractor.device.type == "cuda" else 1
    if num_workers is None:
        num_workers = default_loader_workers(len(names))
    ds = _ImageDataset(root, names, extractor)
    loader = DataLoader(
        ds,  # type: ignore[arg-type]
        batch_size=None,
        shuffle=False,
        num_workers=num_workers,
        collate_fn=_identity,
        worker_init_fn=_loader_init if num_workers else None,
        # not fork: a child forked after OpenCV's or OpenMP's thread pools ran can deadlock
        multiprocessing_context="forkserver" if num_workers else None,
        prefetch_factor=2 * batch_size if num_workers else None,
    )
    buckets: dict[tuple, list[dict]] = {}
    pending = 0
    for item in loader:
        if item["error"] is not None:
            yield item["name"], None, item["error"]
            continue
        if not dense:
            yield item["name"], extractor.extract(item["rgb"]), None
            continue
        key = tuple(item["x"].shape)
        buckets.setdefault(key, []).append(item)
        pending += 1
        if len(buckets[key]) >= batch_size:
            pending -= len(buckets[key])
            yield from _run_batch(extractor, buckets.pop(key))
        elif pending >= 4 * batch_size:  # many shapes: do not hold images back for long
            big = max(buckets, key=lambda k: len(buckets[k]))
            pending -= len(buckets[big])
            yield from _run_batch(extractor, buckets.pop(big))
    for key in list(buckets):
        yield from _run_batch(extractor, buckets.pop(key))


def _run_batch(extractor: Any, items: list[dict]) -> Iterator[tuple[str, dict, None]]:
    """One forward pass for same-shaped images, then D2-Net detection per image.

    Mirrors the single-scale path of ``DenseExtractor.extract`` (level 0: no accumulation, no
    banned mask, scores divided by 1); ``tests/test_store.py`` checks the two agree.
    """
    import torch

    from rord.detection import hard_detection, refine, sample_descriptors

    ex = extractor
    net, dev = ex.net, ex.device
    x = torch.from_numpy(np.stack([it["x"] for it in items]))
    if dev.type == "cuda":
        x = x.pin_memory().to(dev, non_blocking=True)
    else:
        x = x.contiguous(memory_format=torch.channels_last)
    dtype = {"bf16": torch.bfloat16, "fp16": torch.float16}.get(ex.precision)
    with torch.inference_mode():
        if dtype is not None:
            with torch.autocast(dev.type, dtype=dtype):
                out = net(x, ex.heads)
        else:
            out = net(x, ex.heads)
        hs, ws = items[0]["x"].shape[1:]
        small = min(hs, ws) < 2 * net.stride + 1
        for b, it in enumerate(items):
            w0, h0 = it["size"]
            feats = {}
            for name in ex.heads:
                if small:
                    dim = getattr(net, "descriptor_dim", 0)
                    feats[name] = Features(
                        np.zeros((0, 3)), np.zeros(0), np.zeros((0, dim)), (w0, h0)
                    )
                    continue
                fmap = out[name][b].permute(1, 2, 0)
                det = hard_detection(fmap, ex.conf["edge_threshold"])
                ij = det.nonzero()
                pos, keep = refine(fmap, ij)
                px = pos[:, 1] * net.stride + net.offset
                py = pos[:, 0] * net.stride + net.offset
                keep &= (px <= ws - 1) & (py <= hs - 1)
                pos, ij = pos[keep], ij[keep]
                desc = sample_descriptors(fmap, pos)
                score = fmap[ij[:, 0], ij[:, 1]].float().max(dim=1).values
                px = px[keep] * (w0 / ws)
                py = py[keep] * (h0 / hs)
                kp = torch.stack([px, py, torch.full_like(px, 1.0 / it["f"])], dim=1)
                feats[name] = Features(
                    kp.cpu().numpy(), score.cpu().numpy(), desc.cpu().numpy(), (w0, h0)
                ).top_k(ex.conf["max_keypoints"])
            yield it["name"], feats, None


def extract_names(
    extractor: Any,
    root: Path,
    names: Sequence[str],
    out: Path,
    meta: dict,
    first_index: int = 0,
    part_size: int | None = 64,
    batch_size: int | None = None,
    num_workers: int | None = None,
    progress: Callable[[int], None] | None = None,
    part: str | None = None,
) -> tuple[int, list[str]]:
    """Extract ``names`` into parts of ``out`` (whole parts only); returns (#done, errors).

    A part is written every ``part_size`` images or ``FLUSH_SECONDS``, and on Ctrl-C, so an
    interrupted run loses at most the images since the last part. With ``part`` (a Dask shard)
    exactly one part of that name is written at the end, even an empty one: it marks the shard
    done.
    """
    if part is not None:
        part_size = None
    pd = parts_dir(out)
    fp16 = bool(meta["fp16"])
    buf: list[tuple[str, dict]] = []
    index = {n: i for i, n in enumerate(names)}
    errors: list[str] = []
    done = 0
    t_last = time.monotonic()

    def flush() -> None:
        nonlocal buf, t_last
        if not buf and part is None:
            return
        buf.sort(key=lambda nf: index[nf[0]])
        items = [n for n, _ in buf]
        chunk = buf

        def fill(f: h5py.File) -> None:
            for n, feats in chunk:
                write_features(f, n, feats, fp16)

        name = part or part_name("features", first_index + index[items[0]], items)
        write_part(pd, name, meta, fill)
        buf, t_last = [], time.monotonic()

    try:
        for name, feats, err in iter_extract(extractor, root, names, batch_size, num_workers):
            if err is not None:
                errors.append(err)
            else:
                buf.append((name, feats))
                done += 1
            if progress is not None:
                progress(1)
            full = part_size is not None and len(buf) >= part_size
            if full or (part_size is not None and time.monotonic() - t_last > FLUSH_SECONDS):
                flush()
    except KeyboardInterrupt:
        if part is None:
            flush()
        raise
    flush()
    return done, errors


def extract_to_store(
    extractor: Any,
    root: str | Path,
    names: Sequence[str],
    out: str | Path,
    meta: dict,
    part_size: int | None = 64,
    batch_size: int | None = None,
    num_workers: int | None = None,
    show_progress: bool = True,
) -> dict:
    """Single-process extraction into features.h5, resuming whatever an earlier run left."""
    from tqdm import tqdm

    out = Path(out)
    with store_lock(out):
        done_before = scan_done(out, meta)
        todo = [n for n in names if n not in done_before]
        t0 = time.perf_counter()
        errors: list[str] = []
        n_new = 0
        if todo:
            with tqdm(total=len(todo), desc="extract", disable=not show_progress) as bar:
                n_new, errors = extract_names(
                    extractor,
                    Path(root),
                    todo,
                    out,
                    meta,
                    0,
                    part_size,
                    batch_size,
                    num_workers,
                    bar.update,
                )
        seconds = time.perf_counter() - t0
        merge_parts(out, meta)
    return {"new": n_new, "skipped": len(names) - len(todo), "errors": errors, "seconds": seconds}


# -- matching ------------------------------------------------------------------------------
MATCH_DEFAULTS = {"geometry": "none", "threshold": 3.0, "keep_fraction": 0.5, "rule": "auto"}


class FeatureCache:
    """LRU of images' features, so matching many pairs reads each image once (``loads`` counts)."""

    def __init__(self, store: FeatureStore, capacity: int = 4096) -> None:
        self.store, self.capacity = store, capacity
        self.items: OrderedDict[str, dict[str, Features]] = OrderedDict()
        self.loads = 0

    def get(self, name: str) -> dict[str, Features]:
        if name in self.items:
            self.items.move_to_end(name)
            return self.items[name]
        feats = self.store.read(name)
        self.loads += 1
        self.items[name] = feats
        if len(self.items) > self.capacity:
            self.items.popitem(last=False)
        return feats


def plan_pairs(pairs: Sequence[tuple[str, str]], names: Iterable[str]) -> list[tuple[str, str]]:
    """Check a pair list against the store and drop repeats ((a, b) after (a, b) or (b, a))."""
    have = set(names)
    seen: dict[str, tuple[str, str]] = {}
    out = []
    for a, b in pairs:
        for n in (a, b):
            if n not in have:
                raise RordError(f"pair ({a}, {b}): image '{n}' is not in the feature store")
        key, rkey = names_to_pair(a, b), names_to_pair(b, a)
        if key in seen or rkey in seen:
            prev = seen.get(key) or seen[rkey]
            if prev not in ((a, b), (b, a)):
                raise RordError(
                    f"pairs ({prev[0]}, {prev[1]}) and ({a}, {b}) get the same hloc key '{key}' "
                    "('/' becomes '-'); rename one of the images"
                )
            continue
        seen[key] = (a, b)
        out.append((a, b))
    return out


def match_pair(f0: dict, f1: dict, conf: dict) -> dict[str, Any]:
    """One pair: MNN / correspondence ensemble, optional verification → hloc arrays."""
    from rord.matching import match_heads, verify

    m = match_heads(f0, f1, {"keep_fraction": conf["keep_fraction"], "rule": conf["rule"]})
    n0 = sum(len(f) for f in f0.values())
    raw = len(m)
    model = None
    if conf["geometry"] != "none":
        m = verify(m, {"geometry": conf["geometry"], "threshold": conf["threshold"]})
        model = m.model
        keep = m.inliers
    else:
        keep = np.ones(len(m), bool)
    if len(np.unique(m.idx0)) != len(m.idx0):  # cannot happen with MNN; matches0 needs it
        raise RuntimeError("a keypoint of image 0 is matched twice")
    m0 = np.full(n0, -1, np.int32)
    s0 = np.zeros(n0, np.float32)
    m0[m.idx0[keep]] = m.idx1[keep]
    s0[m.idx0[keep]] = np.clip(1.0 - 0.5 * m.distance[keep] ** 2, 0.0, 1.0)
    return {
        "matches0": m0,
        "matching_scores0": s0,
        "num_matches": raw,
        "num_inliers": int(keep.sum()),
        "model": model,
    }


def write_match(f: h5py.Group, key: str, res: dict, geometry: str) -> None:
    g = f.create_group(key)
    g.create_dataset("matches0", data=res["matches0"])
    g.create_dataset("matching_scores0", data=res["matching_scores0"])
    g.attrs["num_matches"] = res["num_matches"]
    g.attrs["num_inliers"] = res["num_inliers"]
    g.attrs["geometry"] = geometry
    if res["model"] is not None:
        g.create_dataset("model", data=np.asarray(res["model"], np.float64))


def match_meta(store: FeatureStore, conf: dict) -> dict:
    feat = {k: v for k, v in store.meta.items() if k != "kind"}
    return {"kind": "matches", "features": feat, **{k: conf[k] for k in MATCH_DEFAULTS}}


def match_names(
    features: Path,
    pairs: Sequence[tuple[str, str]],
    out: Path,
    meta: dict,
    conf: dict,
    first_index: int = 0,
    part_size: int | None = 256,
    progress: Callable[[int], None] | None = None,
    part: str | None = None,
) -> dict:
    """Match ``pairs`` into parts of ``out``; returns counts (pairs, feature loads).

    ``part``: write exactly one part of that name (a Dask shard), as ``extract_names``.
    """
    if part is not None:
        part_size = None
    pd = parts_dir(out)
    buf: list[tuple[str, dict]] = []
    t_last = time.monotonic()
    start = first_index

    def flush() -> None:
        nonlocal buf, t_last, start
        if not buf and part is None:
            return
        chunk = buf
        items = [k for k, _ in chunk]

        def fill(f: h5py.File) -> None:
            for k, res in chunk:
                write_match(f, k, res, conf["geometry"])

        write_part(pd, part or part_name("matches", start, items), meta, fill)
        start += len(chunk)
        buf, t_last = [], time.monotonic()

    with FeatureStore(features) as store:
        cache = FeatureCache(store)
        try:
            for a, b in pairs:
                res = match_pair(cache.get(a), cache.get(b), conf)
                buf.append((names_to_pair(a, b), res))
                if progress is not None:
                    progress(1)
                full = part_size is not None and len(buf) >= part_size
                if full or (part_size is not None and time.monotonic() - t_last > FLUSH_SECONDS):
                    flush()
        except KeyboardInterrupt:
            if part is None:
                flush()
            raise
        flush()
        return {"pairs": len(pairs), "loads": cache.loads}


def match_conf(conf: dict | None) -> dict:
    from rord.utils import merge_conf

    c = merge_conf(MATCH_DEFAULTS, conf)
    if c["geometry"] not in ("none", "homography", "fundamental"):
        raise RordError(f"unknown geometry '{c['geometry']}' (homography, fundamental or none)")
    if not 0 < c["keep_fraction"] <= 1:
        raise RordError(f"--keep-fraction must be in (0, 1] (got {c['keep_fraction']})")
    return c


def plan_matching(
    features: Path, pairs: Sequence[tuple[str, str]], out: Path, conf: dict
) -> tuple[dict, list[tuple[str, str]], int]:
    """(meta, pairs still to match, #already done) for a matching run."""
    with FeatureStore(features) as store:
        meta = match_meta(store, conf)
        plan = plan_pairs(pairs, store.names())
    done = scan_done(out, meta)
    todo = [(a, b) for a, b in plan if names_to_pair(a, b) not in done]
    return meta, todo, len(plan) - len(todo)


def match_to_store(
    features: str | Path,
    pairs: Sequence[tuple[str, str]],
    out: str | Path,
    conf: dict | None = None,
    part_size: int | None = 256,
    show_progress: bool = True,
) -> dict:
    """Single-process matching of a pair list into matches.h5 (resumes like extraction)."""
    from tqdm import tqdm

    features, out = Path(features), Path(out)
    conf = match_conf(conf)
    if not features.is_file():
        raise RordError(f"feature store not found: {features}")
    with store_lock(out):
        meta, todo, skipped = plan_matching(features, pairs, out, conf)
        t0 = time.perf_counter()
        stats = {"pairs": 0, "loads": 0}
        if todo:
            with tqdm(total=len(todo), desc="match", disable=not show_progress) as bar:
                stats = match_names(features, todo, out, meta, conf, 0, part_size, bar.update)
        seconds = time.perf_counter() - t0
        merge_parts(out, meta)
    return {"new": stats["pairs"], "skipped": skipped, "loads": stats["loads"], "seconds": seconds}


# -- CLI entry points (routed from rord.cli) --------------------------------------------------
def _check_h5(path: str | None, flag: str) -> Path:
    if not path:
        raise RordError(f"{flag} is required")
    if not path.endswith((".h5", ".hdf5")):
        raise RordError(f"{flag} must name an HDF5 file (.h5), got {path}")
    return Path(path)


def set_threads() -> int:
    """Torch threads = the cores not already busy (OMP_NUM_THREADS, if set, wins).

    OpenMP threads that share a core with other work wait at every barrier: on the 2-core
    machine with a training run beside it, 2 threads extracted 4.6× slower than 1 (16 images,
    ``benchmarks/throughput.py --only --dask``). The loader process is not counted: decoding is
    ~5 % of a dense net's work.
    """
    import torch

    if os.environ.get("OMP_NUM_THREADS"):
        return torch.get_num_threads()
    n = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    n = max(1, n or 1)
    busy = os.getloadavg()[0] if hasattr(os, "getloadavg") else 0.0
    free = max(1, min(n, int(n - busy + 0.5)))
    torch.set_num_threads(free)
    return free


def model_spec(args: Any) -> dict:
    """The CLI options that build the extractor (sent to Dask workers)."""
    keys = ("model", "weights", "device", "max_keypoints", "multiscale", "max_edge")
    return {k: getattr(args, k, None) for k in keys}


def cli_extract(args: Any) -> int:
    from rord.cli import get_extractor

    out = _check_h5(args.out, "--out")
    root, names = list_images(args.images, args.inputs)
    distributed = args.scheduler is not None or args.workers is not None
    t0 = time.perf_counter()
    if distributed:
        from rord.distributed import extract_distributed

        res = extract_distributed(
            root, names, out, model_spec(args), args.fp16, args.scheduler, args.workers
        )
    else:
        set_threads()
        ex = get_extractor(args)
        meta = extractor_meta(ex, args.model, args.weights, args.fp16)
        res = extract_to_store(ex, root, names, out, meta, show_progress=sys.stderr.isatty())
    wall = time.perf_counter() - t0
    rate = res["new"] / res["seconds"] if res["seconds"] > 0 and res["new"] else 0.0
    print(
        f"{out}: {res['new']} image(s) extracted ({rate:.2f} img/s), {res['skipped']} already "
        f"there, {wall:.1f} s"
    )
    if res["errors"]:
        raise RordError(
            f"{len(res['errors'])} image(s) could not be read, e.g. "
            f"{res['errors'][0]} (the others are in {out})"
        )
    return 0


def cli_match(args: Any) -> int:
    from rord.pairs import read_pairs

    features = _check_h5(args.features, "--features")
    out = _check_h5(args.out, "--out")
    if out.resolve() == features.resolve():
        raise RordError("--out must differ from --features")
    pairs = read_pairs(args.pairs)
    conf = match_conf(
        {
            "geometry": args.geometry,
            "threshold": args.threshold,
            "keep_fraction": args.keep_fraction,
            "rule": args.ensemble_rule,
        }
    )
    t0 = time.perf_counter()
    if args.scheduler is not None or args.workers is not None:
        from rord.distributed import match_distributed

        res = match_distributed(features, pairs, out, conf, args.scheduler, args.workers)
    else:
        set_threads()
        res = match_to_store(features, pairs, out, conf, show_progress=sys.stderr.isatty())
    rate = res["new"] / res["seconds"] if res["seconds"] > 0 and res["new"] else 0.0
    print(
        f"{out}: {res['new']} pair(s) matched ({rate:.1f} pairs/s), {res['skipped']} already "
        f"there, {time.perf_counter() - t0:.1f} s"
    )
    return 0
